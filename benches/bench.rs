//! `make bench`: timings of the foundation's hot paths, printed next to the official implementation's
//! numbers measured on this machine kind (`../shared/reference/README.md`). Ratios, not absolute claims.

#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

use anytop::dataset::{preprocess, PreprocessOptions, Recipe};
use std::path::{Path, PathBuf};
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn time<F: FnMut()>(reps: usize, mut f: F) -> f64 {
    f(); // warm-up
    median(
        (0..reps)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect(),
    )
}

fn fmt(s: f64) -> String {
    if s < 1e-3 {
        format!("{:.1} us", s * 1e6)
    } else if s < 1.0 {
        format!("{:.1} ms", s * 1e3)
    } else {
        format!("{s:.2} s")
    }
}

fn row(what: &str, ours: f64, official: Option<f64>) {
    match official {
        Some(o) => println!("{what:<62} {:>10}   official {:>9}   {:>6.1}x faster", fmt(ours), fmt(o), o / ours),
        None => println!("{what:<62} {:>10}", fmt(ours)),
    }
}

fn bvh_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p)
            } else if p.extension().is_some_and(|e| e == "bvh") {
                out.push(p)
            }
        }
    }
    out
}

fn main() {
    unsafe {
        libmimalloc_sys::mi_option_set(15 /* mi_option_purge_delay */, -1);
    }
    // the binary's kernel knobs: time the AVX2 / baseline variants on a wider CPU
    use anytop::model::fast::kernels::{limit_kernels, KernelLevel};
    if std::env::var_os("ANYTOP_NO_AVX2").is_some() {
        limit_kernels(KernelLevel::Baseline);
    } else if std::env::var_os("ANYTOP_NO_AVX512").is_some() {
        limit_kernels(KernelLevel::Avx2);
    }
    if std::env::args().nth(1).as_deref() == Some("model") {
        if std::env::args().any(|a| a == "--cuda") {
            return cuda_model_bench();
        }
        return model_bench();
    }
    if std::env::args().nth(1).as_deref() == Some("attention") {
        return attention_bench();
    }
    if std::env::args().nth(1).as_deref() == Some("gemm") {
        return gemm_bench();
    }
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared");
    let tmp = std::env::temp_dir().join(format!("anytop-bench-{}", std::process::id()));
    println!("threads: {}", rayon::current_num_threads());
    // topology of a 143-joint random tree (the reference's random143 recipe: parents[j] in 0..j)
    let mut state = 143u64;
    let parents: Vec<i64> = (0..143)
        .map(|j| {
            if j == 0 {
                return -1;
            }
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((state >> 33) % j as u64) as i64
        })
        .collect();
    let t = time(2000, || {
        std::hint::black_box(anytop::skeleton::joint_relations(&parents));
        std::hint::black_box(anytop::skeleton::graph_distances(&parents, 5));
    });
    row("relations + graph distances, 143-joint tree", t, Some(0.0078));
    let tr = time(2000, || {
        std::hint::black_box(anytop::skeleton::joint_relations(&parents));
    });
    row("  of which relations", tr, None);
    let sample = anytop::augment::Sample {
        name: "r".into(),
        joint_names: (0..143).map(|j| format!("j{j}")).collect(),
        parents: parents.clone(),
        motion: ndarray::Array3::zeros((40, 143, 13)),
        tpos: ndarray::Array2::zeros((143, 13)),
        offsets: ndarray::Array2::ones((143, 3)),
        mean: ndarray::Array2::zeros((143, 13)),
        std: ndarray::Array2::ones((143, 13)),
        name_embeddings: Some(ndarray::Array2::zeros((143, 384))),
        foot_joints: vec![],
    };
    let cand = anytop::augment::insertion_candidates(&parents);
    let t = time(500, || {
        let s = anytop::augment::insert_joint(&sample, cand[0]).unwrap();
        std::hint::black_box(anytop::augment::topology(&s.parents, 5));
    });
    row("one insertion augmentation + topology, 143 joints, 40 frames", t, None);

    if shared.join("data").is_dir() {
        let files = bvh_files(&shared.join("data"));
        let bytes: u64 = files.iter().map(|f| std::fs::metadata(f).unwrap().len()).sum();
        let t = time(3, || {
            for f in &files {
                std::hint::black_box(anytop::bvh::read_bvh(f).unwrap());
            }
        });
        row(&format!("parse {} BVH files ({:.1} MB)", files.len(), bytes as f64 / 1e6), t, None);
        let chicken = shared.join("reference/chicken/input_bvh");
        let t = time(5, || {
            let mut o = PreprocessOptions::new(vec![chicken.clone()], tmp.join("chicken"));
            o.rest_pose = Some(chicken.join("Chicken_TPOSE.bvh"));
            o.face_joints = Some(["Bip01_R_Thigh", "Bip01_L_Thigh", "BN_Finger_R_01", "BN_Finger_L_01"].map(String::from));
            preprocess(&o).unwrap();
        });
        row("preprocess the 4 chicken files (incl. writing)", t, Some(1.5));
        let crab = shared.join("data/truebones/crab");
        let t = time(5, || {
            let mut o = PreprocessOptions::new(vec![crab.clone()], tmp.join("crab"));
            o.face_joints = Some(["DEF_BN_Leg_R_11", "DEF_BN_Leg_L_11", "DEF_BN_Arm_R_01", "DEF_BN_Arm_L_01"].map(String::from));
            preprocess(&o).unwrap();
        });
        row("preprocess the crab", t, Some(0.7));
        let recipes = Path::new(env!("CARGO_MANIFEST_DIR")).join("data-recipes");
        let t = time(3, || {
            for c in ["truebones", "quaternius", "zeroad", "human"] {
                let mut o = PreprocessOptions::new(vec![shared.join("data").join(c)], tmp.join(c));
                o.recipe = Some(Recipe::load(&recipes.join(format!("{c}.json"))).unwrap());
                preprocess(&o).unwrap();
            }
        });
        row(&format!("preprocess the whole shared corpus ({} files)", files.len()), t, None);
        let eo = anytop::eval::EvalOptions {
            gt: shared.join("reference/chicken/motions"),
            gen: shared.join("reference/eval/generated"),
            skeletons: None,
            mode: anytop::eval::metrics::Mode::Loc,
            seed: 10,
            repetitions: 10,
            draws: None,
        };
        let t = time(5, || {
            anytop::eval::evaluate(&eo).unwrap();
        });
        row("eval, 20 x 120 generated vs 489 GT frames (1 skeleton)", t, Some(4.7));
        // the 30-skeleton protocol: the same material under 30 names
        let (gt30, gen30) = (tmp.join("gt30"), tmp.join("gen30"));
        std::fs::create_dir_all(&gt30).unwrap();
        std::fs::create_dir_all(&gen30).unwrap();
        for k in 0..30 {
            for f in std::fs::read_dir(&eo.gt).unwrap().flatten() {
                let n = f.file_name().to_string_lossy().replacen("Chicken", &format!("Skel{k}"), 1);
                std::fs::copy(f.path(), gt30.join(n)).unwrap();
            }
            for f in std::fs::read_dir(&eo.gen).unwrap().flatten() {
                let n = f.file_name().to_string_lossy().replacen("Chicken", &format!("Skel{k}"), 1);
                std::fs::copy(f.path(), gen30.join(n)).unwrap();
            }
        }
        let eo30 = anytop::eval::EvalOptions { gt: gt30, gen: gen30, ..eo };
        let t = time(1, || {
            anytop::eval::evaluate(&eo30).unwrap();
        });
        row("eval, 30 skeletons of that size (the full protocol)", t, Some(30.0 * 4.7));
    } else {
        println!("(../shared not found: corpus timings skipped)");
        let dir = tmp.join("synth");
        anytop::synth::write_corpus(&dir).unwrap();
        let t = time(5, || {
            preprocess(&PreprocessOptions::new(vec![dir.clone()], tmp.join("synth-ds"))).unwrap();
        });
        row("preprocess the generated corpus (8 files)", t, None);
    }
    let _ = std::fs::remove_dir_all(&tmp);
}

/// Peak resident memory of this process so far, bytes.
fn peak_rss() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/status").ok()?;
    let l = s.lines().find(|l| l.starts_with("VmHWM:"))?;
    Some(l.split_whitespace().nth(1)?.parse::<u64>().ok()? * 1024)
}

/// sgemm throughput of this machine (2048^3, all threads), GFLOP/s: the yardstick for the model rows.
fn sgemm_gflops() -> f64 {
    let n = 2048;
    let a = vec![0.5f32; n * n];
    let b = vec![0.25f32; n * n];
    let mut c = vec![0f32; n * n];
    let threads = rayon::current_num_threads();
    let t = time(3, || {
        use anytop::model::fast::gemm::{matmul, View};
        matmul(&mut c, n, false, View::rows(&a, n, n, n), View::rows(&b, n, n, n), threads);
    });
    2.0 * (n * n * n) as f64 / t / 1e9
}

fn model_row(what: &str, secs: f64, flops: f64, official: Option<f64>) {
    let extra = official.map(|o| format!("   official {:>8}  {:>5.1}x", fmt(o), o / secs)).unwrap_or_default();
    println!("{what:<58} {:>9}  {:>7.1} GFLOP  {:>6.1} GFLOP/s{extra}", fmt(secs), flops / 1e9, flops / secs / 1e9);
}

/// A chicken-sized batch (40 joints) of `b` crops of `f` frames for `preset`.
fn bench_batch(b: usize, f: usize, j: usize, text_dim: usize) -> anytop::train::Batch {
    bench_batch_on(b, f, j, text_dim, &anytop::candle_core::Device::Cpu)
}

/// [`bench_batch`] on `dev`.
fn bench_batch_on(b: usize, f: usize, j: usize, text_dim: usize, dev: &anytop::candle_core::Device) -> anytop::train::Batch {
    use anytop::candle_core::{DType, Tensor};
    use anytop::model::Conditions;
    let parents: Vec<i64> = (0..j as i64).map(|k| if k == 0 { -1 } else { (k - 1) / 2 }).collect();
    let topo = anytop::augment::topology(&parents, 5);
    let rep = |v: &[u16]| -> Vec<u32> { (0..b).flat_map(|_| v.iter().map(|&x| x as u32)).collect() };
    let rel: Vec<u16> = topo.relations.iter().map(|&r| r as u16).collect();
    let cond = Conditions {
        tpos: Tensor::randn(0f32, 1f32, (b, j, 13), dev).unwrap(),
        names: Tensor::randn(0f32, 0.1f32, (b, j, text_dim), dev).unwrap(),
        graph_dist: Tensor::from_vec(rep(&topo.distances), (b, j, j), dev).unwrap(),
        relations: Tensor::from_vec(rep(&rel), (b, j, j), dev).unwrap(),
        n_joints: vec![j; b],
        lengths: vec![f; b],
        crop_start: vec![0; b],
        x_self: None,
    };
    anytop::train::Batch {
        x0: Tensor::randn(0f32, 1f32, (b, f, j, 13), dev).unwrap(),
        cond,
        mean: Tensor::zeros((b, 1, j, 13), DType::F32, dev).unwrap(),
        std: Tensor::ones((b, 1, j, 13), DType::F32, dev).unwrap(),
    }
}

/// A preset's model on `dev`, seeded: its config, batch size, candle model and variables.
fn preset_model(preset: &str, dev: &anytop::candle_core::Device) -> (anytop::model::ModelConfig, usize, anytop::model::AnyTop, candle_nn::VarMap) {
    let (mut mcfg, tcfg) = anytop::train::preset(preset, 384).unwrap();
    // `--temporal-relative-bias`: the model with the temporal attention's relative biases
    mcfg.temporal_relative_bias = std::env::args().any(|a| a == "--temporal-relative-bias");
    let (model, vm) = anytop::train::build_model(&mcfg, dev).unwrap();
    anytop::train::seeded_init(&vm, 1).unwrap();
    (mcfg, tcfg.batch_size, model, vm)
}

/// The model's variables by name (the order the candle training step takes them in).
fn sorted_vars(vm: &candle_nn::VarMap) -> Vec<(String, anytop::candle_core::Var)> {
    let data = vm.data().lock().unwrap();
    let mut vars: Vec<(String, anytop::candle_core::Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

fn print_profile(total: f64, reps: f64) {
    let rows = anytop::model::fast::profile::report();
    let staged: f64 = rows.iter().map(|r| r.1).sum::<f64>() / reps;
    for (name, s) in rows {
        if s > 0.0 {
            println!("    {name:<48} {:>9} {:>5.1} %", fmt(s / reps), 100.0 * s / reps / total);
        }
    }
    println!("    {:<48} {:>9} {:>5.1} %", "outside the model (batch, loss, optimizer)", fmt(total - staged), 100.0 * (total - staged) / total);
    anytop::model::fast::profile::enable(false);
}

/// The inputs of one benchmarked training step (the reference loss: geodesic weight 1, uniform MSE).
fn step_inputs<'a>(
    diff: &'a anytop::diffusion::Diffusion,
    batch: &'a anytop::train::Batch,
    t: &'a [usize],
    noise: &'a anytop::candle_core::Tensor,
) -> anytop::train::StepInputs<'a> {
    anytop::train::StepInputs { diff, batch, t, noise, lambda_geo: 1.0, mse_weights: None }
}

/// Training-step and sampling timings (chicken-sized batches), run with `bench model [--candle]`: the
/// FLOPs of each row and the achieved rate beside this machine's sgemm rate measured in the same run.
pub fn model_bench() {
    use anytop::candle_core::{Device, Tensor};
    use anytop::model::fast::{self, FastModel, Pass, Workspace};
    let with_candle = std::env::args().any(|a| a == "--candle");
    let profile = std::env::args().any(|a| a == "--profile");
    let args: Vec<String> = std::env::args().collect();
    let only = args.iter().position(|a| a == "--only").and_then(|i| args.get(i + 1)).cloned();
    let (train_rows, sample_rows) = (!args.iter().any(|a| a == "--sample-only"), !args.iter().any(|a| a == "--train-only"));
    let dev = Device::Cpu;
    let diff = anytop::diffusion::Diffusion::cosine(100);
    let j = 40;
    println!("threads: {}, AVX-512 kernels: {}", rayon::current_num_threads(), fast::kernels::has_avx512());
    let mut rss = None;
    for preset in ["paper", "cpu-small"] {
        if only.as_deref().is_some_and(|o| o != preset) {
            continue;
        }
        let (mcfg, b, model, vm) = preset_model(preset, &dev);
        let batch = bench_batch(b, 40, j, 384);
        let noise = Tensor::randn(0f32, 1f32, batch.x0.shape(), &dev).unwrap();
        let t: Vec<usize> = (0..b).map(|i| (i * 7) % 100).collect();
        let fm = FastModel::from_varmap(&mcfg, &vm).unwrap();
        let x_t = diff.q_sample(&batch.x0, &t, &noise).unwrap();
        let ts: Vec<u32> = t.iter().map(|&i| i as u32).collect();
        let fb = fast::Batch::from_padded(&x_t, &ts, &batch.cond, mcfg.d_max, mcfg.num_relations).unwrap();
        let step_flops = 3.0 * fm.forward_flops(&fb);
        let mut trainer = anytop::train::fast::FastTrainer::new(fm.clone(), 1e-4, 0.0);
        let mut seed = 0;
        if train_rows {
            let step = time(5, || {
                seed += 1;
                trainer.step(&step_inputs(&diff, &batch, &t, &noise), seed).unwrap();
            });
            let official = (preset == "paper").then_some(4.8);
            model_row(&format!("training step, {preset}, B={b}, 40 frames, 40 joints"), step, step_flops, official);
            if profile {
                fast::profile::enable(true);
                let t0 = Instant::now();
                for _ in 0..3 {
                    seed += 1;
                    trainer.step(&step_inputs(&diff, &batch, &t, &noise), seed).unwrap();
                }
                print_profile(t0.elapsed().as_secs_f64() / 3.0, 3.0);
            }
            if preset == "paper" {
                rss = peak_rss();
                println!("  workspace {:.0} MB, peak RSS so far {:.0} MB", trainer.ws.bytes() as f64 / 1e6, rss.unwrap_or(0) as f64 / 1e6);
            }
            if with_candle {
                let vars = sorted_vars(&vm);
                let mut opt = anytop::train::AdamW::new(1e-4, 0.0);
                let dr = anytop::model::Dropper::new(1);
                let s = time(1, || {
                    anytop::train::train_step(&model, &vars, &mut opt, &step_inputs(&diff, &batch, &t, &noise), &dr).unwrap();
                });
                model_row("  same step, candle autograd path", s, step_flops, None);
            }
        }
        if !sample_rows {
            continue;
        }
        // sampling: 100 denoising forwards of one 120-frame clip
        let sb = bench_batch(1, 120, j, 384);
        let x = Tensor::randn(0f32, 1f32, (1, 120, j, 13), &dev).unwrap();
        let mut fb = fast::Batch::from_padded(&x, &[50], &sb.cond, mcfg.d_max, mcfg.num_relations).unwrap();
        let mut ws = Workspace::new();
        let fwd_flops = fm.forward_flops(&fb);
        let xs = fb.x.clone();
        let sample = time(2, || {
            for k in (0..100u32).rev() {
                fb.set_motion(&xs, &[k]);
                fm.forward(&mut ws, &fb, Pass::default()).unwrap();
            }
        });
        if profile {
            fast::profile::enable(true);
            let t0 = Instant::now();
            for k in (0..100u32).rev() {
                fb.set_motion(&xs, &[k]);
                fm.forward(&mut ws, &fb, Pass::default()).unwrap();
            }
            print_profile(t0.elapsed().as_secs_f64(), 1.0);
        }
        let official = (preset == "paper").then_some(16.0);
        model_row(&format!("100-step sample, {preset}, 1 x 120 frames, 40 joints"), sample, 100.0 * fwd_flops, official);
        if with_candle {
            let f = time(1, || {
                std::hint::black_box(model.forward(&x, &[50], &sb.cond, None, false).unwrap());
            });
            model_row("  one forward of it, candle path", f, fwd_flops, None);
        }
    }
    println!("sgemm 2048^3 on this machine: {:.0} GFLOP/s (the model rows' yardstick)", sgemm_gflops());
    if let Some(r) = rss {
        println!("peak RSS after the paper training steps: {:.0} MB", r as f64 / 1e6);
    }
}

/// `bench model --cuda`: the same rows on the first CUDA GPU (the candle model with autograd: the fast path
/// is CPU-only), with the GPU's own sgemm rate as the yardstick. Needs a build with `--features cuda`.
fn cuda_model_bench() {
    use anytop::candle_core::{Device, Tensor};
    let dev = match Device::new_cuda(0) {
        Ok(d) => d,
        Err(e) => {
            eprintln!("bench model --cuda: no CUDA device ({e}); build with `--features cuda` and run on a machine with an NVIDIA GPU");
            std::process::exit(2);
        }
    };
    let sync = |d: &Device| d.synchronize().expect("CUDA synchronize");
    let args: Vec<String> = std::env::args().collect();
    let only = args.iter().position(|a| a == "--only").and_then(|i| args.get(i + 1)).cloned();
    let diff = anytop::diffusion::Diffusion::cosine(100);
    let j = 40;
    println!("device: CUDA GPU 0 (candle engine)");
    for preset in ["paper", "cpu-small"] {
        if only.as_deref().is_some_and(|o| o != preset) {
            continue;
        }
        let (mcfg, b, model, vm) = preset_model(preset, &dev);
        let batch = bench_batch_on(b, 40, j, 384, &dev);
        let noise = Tensor::randn(0f32, 1f32, batch.x0.shape(), &dev).unwrap();
        let t: Vec<usize> = (0..b).map(|i| (i * 7) % 100).collect();
        // the FLOPs of the work, counted on the CPU model of the same shapes
        let cpu_batch = bench_batch(b, 40, j, 384);
        let fm = anytop::model::fast::FastModel::from_varmap(&mcfg, &vm).unwrap();
        let x_t = diff.q_sample(&cpu_batch.x0, &t, &cpu_batch.x0.zeros_like().unwrap()).unwrap();
        let ts: Vec<u32> = t.iter().map(|&i| i as u32).collect();
        let fb = anytop::model::fast::Batch::from_padded(&x_t, &ts, &cpu_batch.cond, mcfg.d_max, mcfg.num_relations).unwrap();
        let step_flops = 3.0 * fm.forward_flops(&fb);
        let vars = sorted_vars(&vm);
        let mut opt = anytop::train::AdamW::new(1e-4, 0.0);
        let dr = anytop::model::Dropper::new(1);
        let step = time(5, || {
            anytop::train::train_step(&model, &vars, &mut opt, &step_inputs(&diff, &batch, &t, &noise), &dr).unwrap();
            sync(&dev);
        });
        model_row(&format!("training step, {preset}, B={b}, 40 frames, 40 joints"), step, step_flops, (preset == "paper").then_some(4.8));
        let sb = bench_batch_on(1, 120, j, 384, &dev);
        let x = Tensor::randn(0f32, 1f32, (1, 120, j, 13), &dev).unwrap();
        let cpu_sb = bench_batch(1, 120, j, 384);
        let sfb = anytop::model::fast::Batch::from_padded(&x.to_device(&Device::Cpu).unwrap(), &[50], &cpu_sb.cond, mcfg.d_max, mcfg.num_relations).unwrap();
        let fwd_flops = fm.forward_flops(&sfb);
        let sample = time(2, || {
            for k in (0..100u32).rev() {
                std::hint::black_box(model.forward(&x, &[k], &sb.cond, None, false).unwrap());
            }
            sync(&dev);
        });
        model_row(&format!("100-step sample, {preset}, 1 x 120 frames, 40 joints"), sample, 100.0 * fwd_flops, (preset == "paper").then_some(16.0));
    }
    let n = 4096;
    let a = Tensor::randn(0f32, 1f32, (n, n), &dev).unwrap();
    let bm = Tensor::randn(0f32, 1f32, (n, n), &dev).unwrap();
    let t = time(5, || {
        std::hint::black_box(a.matmul(&bm).unwrap());
        sync(&dev);
    });
    println!("sgemm {n}^3 on this GPU (fp32, candle / cuBLAS): {:.0} GFLOP/s (the model rows' yardstick)", 2.0 * (n * n * n) as f64 / t / 1e9);
}

/// The attention cores alone, one thread: `bench attention`.
fn attention_bench() {
    use anytop::model::fast::attention::{self, AttnDims};
    let only = std::env::args().nth(2);
    for (name, d, heads, j, t) in [("paper", 128usize, 4usize, 40usize, 41usize), ("cpu-small", 64, 4, 40, 41), ("paper, 121 tokens", 128, 4, 40, 121)] {
        if only.as_deref().is_some_and(|o| o != name) {
            continue;
        }
        let a = AttnDims { d, heads, dh: d / heads, nd: 6, na: 12, half: 15 };
        let hna = heads * 12;
        let qkv: Vec<f32> = (0..j.max(t) * 3 * d).map(|i| ((i * 7919) % 1000) as f32 / 1000.0 - 0.5).collect();
        let coef = vec![0.1f32; j * hna];
        let jp = j.div_ceil(16) * 16;
        let mut oh = vec![0f32; j * 13 * jp];
        for i in 0..j {
            for k in 0..jp {
                let a = if k < j { (i + k) % 6 } else { 12 };
                oh[(i * 13 + a) * jp + k] = 1.0;
                if k < j {
                    oh[(i * 13 + 6 + (i * k) % 6) * jp + k] = 1.0;
                }
            }
        }
        let mut p = vec![0f32; heads * j * jp];
        let mut o = vec![0f32; j * d];
        let mut scratch = vec![0f32; attention::scratch_len(&a, j, t)];
        let mut dq = vec![0f32; j.max(t) * 3 * d];
        let mut dc = vec![0f32; j * hna];
        let reps = 2000;
        let flops = 4.0 * (j * j * d) as f64;
        let f = time(3, || {
            for _ in 0..reps {
                attention::spatial_forward(&a, j, &qkv, &coef, &oh, None, [0, 0], &mut p, &mut scratch, &mut o);
            }
        }) / reps as f64;
        let b = time(3, || {
            for _ in 0..reps {
                attention::spatial_backward(&a, j, &qkv, &p, &oh, None, [0, 0], &o, &mut scratch, &mut dq, &mut dc);
            }
        }) / reps as f64;
        println!("{name:<20} skeletal  per frame  fwd {:>9} {:>6.1} GFLOP/s   bwd {:>9} {:>6.1} GFLOP/s", fmt(f), flops / f / 1e9, fmt(b), 2.0 * flops / b / 1e9);
        let bl = attention::band_len(&a, t);
        let mut pt = vec![0f32; heads * bl];
        let mut ot = vec![0f32; t * d];
        let tflops = 4.0 * (bl * d) as f64;
        let f = time(3, || {
            for _ in 0..reps / 4 {
                attention::temporal_forward(&a, t, &qkv, 3 * d, None, [0, 0], None, &mut pt, &mut scratch, &mut ot);
            }
        }) / (reps / 4) as f64;
        let b = time(3, || {
            for _ in 0..reps / 4 {
                attention::temporal_backward(&a, t, &qkv, &pt, None, [0, 0], &ot, &mut scratch, &mut dq, None);
            }
        }) / (reps / 4) as f64;
        println!("{name:<20} temporal  per joint  fwd {:>9} {:>6.1} GFLOP/s   bwd {:>9} {:>6.1} GFLOP/s", fmt(f), tflops / f / 1e9, fmt(b), 2.0 * tflops / b / 1e9);
    }
}

/// The fast path's per-tile matrix products (one thread, 128-row tiles) at the cpu-small and paper
/// widths, against the same machine's large square sgemm: where the small products lose efficiency.
fn gemm_bench() {
    use anytop::model::fast::gemm::{matmul, View};
    let big = 1024;
    let (a, b) = (vec![0.5f32; big * big], vec![0.25f32; big * big]);
    let mut c = vec![0f32; big * big];
    let t = time(3, || matmul(&mut c, big, false, View::rows(&a, big, big, big), View::rows(&b, big, big, big), 1));
    println!("sgemm {big}^3, one thread: {:.1} GFLOP/s", 2.0 * (big as f64).powi(3) / t / 1e9);
    let nr = 128;
    for (name, d, ff) in [("cpu-small", 64usize, 256usize), ("paper", 128, 1024)] {
        let x = vec![0.1f32; nr * ff.max(3 * d)];
        let w = vec![0.2f32; ff.max(3 * d) * ff.max(3 * d)];
        let mut out = vec![0f32; ff.max(3 * d) * ff.max(3 * d)];
        // (label, accumulate, a, b): the product's sizes are the views' (m = a.rows, k = a.cols, n = b.cols)
        let cases = [
            ("x W^T", true, View::rows(&x, nr, d, d), View::rows(&w, d, 3 * d, 3 * d)),
            ("x W1^T", false, View::rows(&x, nr, d, d), View::rows(&w, d, ff, ff)),
            ("h W2^T", true, View::rows(&x, nr, ff, ff), View::rows(&w, ff, d, d)),
            ("dW += dy^T h", true, View::transposed(&x, d, nr, d), View::rows(&w, nr, ff, ff)),
            ("dW += dh^T y", true, View::transposed(&x, ff, nr, ff), View::rows(&w, nr, d, d)),
        ];
        for (label, accumulate, a, b) in cases {
            let (m, k, n) = (a.rows, a.cols, b.cols);
            let reps = 200;
            let t = time(3, || {
                for _ in 0..reps {
                    matmul(&mut out, n, accumulate, a, b, 1);
                }
            }) / reps as f64;
            let shape = format!("{label}  ({m}x{k}) ({k}x{n})");
            println!("{name:<10} {shape:<34} {:>9} {:>6.1} GFLOP/s", fmt(t), 2.0 * (m * k * n) as f64 / t / 1e9);
        }
    }
}
