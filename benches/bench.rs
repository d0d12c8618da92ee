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
    median((0..reps).map(|_| {
        let t = Instant::now();
        f();
        t.elapsed().as_secs_f64()
    }).collect())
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
    if std::env::args().nth(1).as_deref() == Some("model") {
        return model_bench();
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

/// Training step and sampling timings (chicken-sized batches), run with `bench model`.
pub fn model_bench() {
    use anytop::candle_core::{Device, Tensor};
    use anytop::model::{Conditions, Dropper};
    let dev = Device::Cpu;
    let (mcfg, _) = anytop::train::preset("paper", 384).unwrap();
    let (model, vm) = anytop::train::build_model(&mcfg, &dev).unwrap();
    let diff = anytop::diffusion::Diffusion::cosine(100);
    let (b, f, j) = (16usize, 40usize, 40usize);
    let parents: Vec<i64> = (0..j as i64).map(|k| if k == 0 { -1 } else { (k - 1) / 2 }).collect();
    let topo = anytop::augment::topology(&parents, 5);
    let cond = |b: usize, f: usize| Conditions {
        tpos: Tensor::zeros((b, j, 13), anytop::candle_core::DType::F32, &dev).unwrap(),
        names: Tensor::zeros((b, j, 384), anytop::candle_core::DType::F32, &dev).unwrap(),
        graph_dist: Tensor::from_vec((0..b).flat_map(|_| topo.distances.iter().map(|&v| v as u32)).collect::<Vec<_>>(), (b, j, j), &dev).unwrap(),
        relations: Tensor::from_vec((0..b).flat_map(|_| topo.relations.iter().map(|&v| v as u32)).collect::<Vec<_>>(), (b, j, j), &dev).unwrap(),
        n_joints: vec![j; b],
        lengths: vec![f; b],
        crop_start: vec![0; b],
    };
    let c = cond(b, f);
    let x0 = Tensor::randn(0f32, 1f32, (b, f, j, 13), &dev).unwrap();
    let noise = Tensor::randn(0f32, 1f32, (b, f, j, 13), &dev).unwrap();
    let batch = anytop::train::Batch { x0, cond: c, mean: Tensor::zeros((b, 1, j, 13), anytop::candle_core::DType::F32, &dev).unwrap(), std: Tensor::ones((b, 1, j, 13), anytop::candle_core::DType::F32, &dev).unwrap() };
    let data = vm.data().lock().unwrap();
    #[allow(clippy::let_and_return)]
    let mut vars: Vec<(String, anytop::candle_core::Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    drop(data);
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    let mut opt = anytop::train::AdamW::new(1e-4, 0.0);
    let t: Vec<usize> = (0..b).map(|i| (i * 7) % 100).collect();
    let drop = Dropper::new(1);
    let step = time(3, || {
        anytop::train::train_step(&model, &vars, &mut opt, &diff, &batch, &t, &noise, 1.0, &drop).unwrap();
    });
    row("training step, paper sizes, B=16, 40 frames, 40 joints", step, Some(4.8));
    let c1 = cond(1, 120);
    let x = Tensor::randn(0f32, 1f32, (1, 120, j, 13), &dev).unwrap();
    // inference as `sample` runs it: weights as plain tensors, no autograd graph
    let wpath = std::env::temp_dir().join(format!("anytop-bench-{}.safetensors", std::process::id()));
    vm.save(&wpath).unwrap();
    let vb = unsafe { candle_nn::VarBuilder::from_mmaped_safetensors(&[wpath.clone()], anytop::candle_core::DType::F32, &dev).unwrap() };
    let infer = anytop::model::AnyTop::new(&mcfg, vb).unwrap();
    let fwd = time(3, || {
        std::hint::black_box(infer.forward(&x, &[50], &c1, None, false).unwrap());
    });
    let _ = std::fs::remove_file(&wpath);
    row("one forward, 1 x 120 frames, 40 joints", fwd, Some(0.138));
    row("  => a 100-step sample (100 forwards)", fwd * 100.0, Some(16.0));
}
