//! The CPU fast path (`model::fast`) against the candle model (its reference implementation) and the
//! official goldens: forward outputs, every layer, and every parameter's gradient — without dropout and
//! with dropout drawing the same masks.

mod common;
use anytop::model::fast::{self, DropSpec, FastModel, Pass, SampleInput, Workspace};
use anytop::model::{AnyTop, Conditions, Dropper, ModelConfig};
use anytop::train::{self, fast::loss_grad, Batch};
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use std::path::Path;
use std::sync::{Mutex, MutexGuard};

/// The kernel variant is process-wide: tests that run the fast path hold this while they do, so that
/// the fallback test's limit never leaks into them.
static KERNELS: Mutex<()> = Mutex::new(());

fn kernels_lock() -> MutexGuard<'static, ()> {
    KERNELS.lock().unwrap_or_else(|e| e.into_inner())
}

fn tensor(p: &Path) -> Tensor {
    let a = anytop::io::read_npy_f32(p).unwrap();
    Tensor::from_vec(a.iter().copied().collect::<Vec<_>>(), a.shape(), &Device::Cpu).unwrap()
}

fn rel_err(ours: &[f32], gold: &[f32]) -> f32 {
    assert_eq!(ours.len(), gold.len());
    let d = ours.iter().zip(gold).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
    let s = gold.iter().map(|v| v.abs()).fold(0f32, f32::max);
    d / s.max(1e-12)
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1().unwrap()
}

/// The official chicken batch (`reference/model/caseA`, or caseB's lengths and crop offsets).
fn official_case(shared: &Path, case: &str) -> (Tensor, Vec<u32>, Conditions) {
    let a = shared.join("reference/model/caseA");
    let dir = shared.join("reference/model").join(case);
    let pick = |name: &str| if dir.join(name).exists() { dir.join(name) } else { a.join(name) };
    let nj = 40;
    let ints = |name: &str| common::npy_i64(&pick(name));
    let x = tensor(&pick("x_t.npy")).narrow(1, 0, nj).unwrap().permute((0, 3, 1, 2)).unwrap().contiguous().unwrap();
    let jj = |name: &str| tensor(&pick(name)).narrow(1, 0, nj).unwrap().narrow(2, 0, nj).unwrap().to_dtype(DType::U32).unwrap();
    let c = Conditions {
        tpos: tensor(&pick("y_tpos_first_frame.npy")).narrow(1, 0, nj).unwrap(),
        names: tensor(&pick("y_joints_names_embs.npy")).narrow(1, 0, nj).unwrap(),
        graph_dist: jj("y_graph_dist.npy"),
        relations: jj("y_joints_relations.npy"),
        n_joints: ints("y_n_joints.npy").iter().map(|&v| v as usize).collect(),
        lengths: ints("y_lengths.npy").iter().map(|&v| v as usize).collect(),
        crop_start: ints("y_crop_start_ind.npy").iter().map(|&v| v as usize).collect(),
        x_self: None,
    };
    (x, ints("timesteps.npy").iter().map(|&v| v as u32).collect(), c)
}

#[test]
fn fast_forward_matches_the_official_model() {
    let _k = kernels_lock();
    let Some(shared) = common::shared() else { return };
    let cfg = ModelConfig::default();
    let m = FastModel::load(&cfg, &shared.join("reference/model/anytop_init.safetensors")).unwrap();
    let (x, t, c) = official_case(&shared, "caseA");
    let b = fast::Batch::from_padded(&x, &t, &c, cfg.d_max, cfg.num_relations).unwrap();
    let mut ws = Workspace::new();
    m.forward(&mut ws, &b, Pass { keep_layers: true, ..Default::default() }).unwrap();
    let dir = shared.join("reference/model/caseA");
    let input = b.tokens_to_padded(ws.input_tokens(), cfg.latent_dim, &Device::Cpu).unwrap();
    let e = rel_err(&flat(&input.get(0).unwrap()), &flat(&tensor(&dir.join("input_process_out_sample0_validjoints.npy"))));
    assert!(e < 1e-5, "input tokens rel err {e}");
    for l in 0..4 {
        let ours = b.tokens_to_padded(&ws.kept[l], cfg.latent_dim, &Device::Cpu).unwrap();
        let gold = tensor(&dir.join(format!("layer{l}_out_validjoints.npy"))).permute((1, 0, 2, 3)).unwrap();
        let e = rel_err(&flat(&ours), &flat(&gold));
        assert!(e < 1e-4, "layer {l} rel err {e}");
    }
    let gold = tensor(&dir.join("x0_pred.npy")).narrow(1, 0, 40).unwrap().permute((0, 3, 1, 2)).unwrap();
    let ours = b.frames_to_padded(ws.x0(), 40, 40, &Device::Cpu).unwrap();
    let e = rel_err(&flat(&ours), &flat(&gold));
    assert!(e < 1e-4, "x0 rel err {e}");
    // caseB: different lengths and crop offsets; sample 0 is unaffected by the reference's offset bug
    let (x, t, c) = official_case(&shared, "caseB");
    let b = fast::Batch::from_padded(&x, &t, &c, cfg.d_max, cfg.num_relations).unwrap();
    m.forward(&mut ws, &b, Pass::default()).unwrap();
    let gold = tensor(&shared.join("reference/model/caseB/x0_pred.npy")).narrow(1, 0, 40).unwrap().permute((0, 3, 1, 2)).unwrap();
    let ours = b.frames_to_padded(ws.x0(), 40, 40, &Device::Cpu).unwrap();
    let e = rel_err(&flat(&ours.get(0).unwrap()), &flat(&gold.get(0).unwrap()));
    assert!(e < 1e-4, "caseB sample 0 rel err {e}");
}

/// A random batch of skeletons of different sizes, lengths and crop offsets, in both layouts.
struct Case {
    batch: Batch,
    x_t: Tensor,
    t: Vec<u32>,
}

fn random_case(cfg: &ModelConfig, joints: &[usize], lengths: &[usize], crop: usize, seed: u64) -> Case {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (b, nj, e, fl) = (joints.len(), *joints.iter().max().unwrap(), cfg.text_dim, cfg.feature_len);
    let mut randn = |n: usize, s: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(-1.0f32..1.0) * s).collect() };
    let mut tpos = randn(b * nj * fl, 1.0);
    let mut names = randn(b * nj * e, 1.0);
    let mut x0 = randn(b * crop * nj * fl, 1.0);
    let mut x_t = randn(b * crop * nj * fl, 1.0);
    let mean = randn(b * nj * fl, 0.5);
    let std: Vec<f32> = randn(b * nj * fl, 0.4).into_iter().map(|v| v + 1.0).collect();
    let mut dist = vec![0u32; b * nj * nj];
    let mut rel = vec![0u32; b * nj * nj];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 99);
    for (s, &j) in joints.iter().enumerate() {
        let parents: Vec<i64> = (0..j as i64).map(|k| if k == 0 { -1 } else { rng.random_range(0..k) }).collect();
        let topo = anytop::augment::topology(&parents, cfg.d_max);
        for a in 0..j {
            for c in 0..j {
                dist[(s * nj + a) * nj + c] = topo.distances[a * j + c] as u32;
                rel[(s * nj + a) * nj + c] = topo.relations[a * j + c] as u32;
            }
        }
        // zero the padding as collate does
        for jj in j..nj {
            tpos[(s * nj + jj) * fl..(s * nj + jj + 1) * fl].fill(0.0);
            names[(s * nj + jj) * e..(s * nj + jj + 1) * e].fill(0.0);
        }
        for f in 0..crop {
            for jj in 0..nj {
                if f >= lengths[s] || jj >= j {
                    x0[((s * crop + f) * nj + jj) * fl..((s * crop + f) * nj + jj + 1) * fl].fill(0.0);
                    x_t[((s * crop + f) * nj + jj) * fl..((s * crop + f) * nj + jj + 1) * fl].fill(0.0);
                }
            }
        }
    }
    let dev = Device::Cpu;
    let cond = Conditions {
        tpos: Tensor::from_vec(tpos, (b, nj, fl), &dev).unwrap(),
        names: Tensor::from_vec(names, (b, nj, e), &dev).unwrap(),
        graph_dist: Tensor::from_vec(dist, (b, nj, nj), &dev).unwrap(),
        relations: Tensor::from_vec(rel, (b, nj, nj), &dev).unwrap(),
        n_joints: joints.to_vec(),
        lengths: lengths.to_vec(),
        crop_start: (0..b).map(|s| s * 3).collect(),
        x_self: None,
    };
    let batch = Batch {
        x0: Tensor::from_vec(x0, (b, crop, nj, fl), &dev).unwrap(),
        cond,
        mean: Tensor::from_vec(mean, (b, 1, nj, fl), &dev).unwrap(),
        std: Tensor::from_vec(std, (b, 1, nj, fl), &dev).unwrap(),
    };
    let t = (0..b).map(|s| (s * 37 % 100) as u32).collect();
    Case { batch, x_t: Tensor::from_vec(x_t, (b, crop, nj, fl), &dev).unwrap(), t }
}

fn candle_model(cfg: &ModelConfig, seed: u64) -> (AnyTop, VarMap) {
    let vm = VarMap::new();
    let m = AnyTop::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu)).unwrap();
    train::seeded_init(&vm, seed).unwrap();
    // make norms and biases non-trivial so that their gradients are tested on general values
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed + 1);
    let data = vm.data().lock().unwrap();
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let v = &data[name];
        if name.ends_with("bias") || name.contains("norm") {
            let n = v.elem_count();
            let base = if name.contains("norm") && name.ends_with("weight") { 1.0 } else { 0.0 };
            let vals: Vec<f32> = (0..n).map(|_| base + rng.random_range(-0.2f32..0.2)).collect();
            v.set(&Tensor::from_vec(vals, v.shape(), &Device::Cpu).unwrap()).unwrap();
        }
    }
    drop(data);
    (m, vm)
}

/// The tiny and cpu-small presets, as [`check_tiny_and_small`] takes them.
fn tiny_and_small() -> (ModelConfig, ModelConfig) {
    (train::preset("tiny", 24).unwrap().0, train::preset("cpu-small", 32).unwrap().0)
}

/// [`check_against_candle`] on a tiny config (three skeletons, a short clip with padding frames and a long
/// one: several temporal query blocks, the band temporal backward at 71 tokens) and a cpu-small one (the
/// dense temporal backward at 41 tokens).
fn check_tiny_and_small(tiny: &ModelConfig, small: &ModelConfig) {
    check_against_candle(tiny, &[7, 12, 5], &[70, 31, 9], 70);
    check_against_candle(small, &[9, 14], &[40, 25], 40);
}

/// Forward and every gradient of the fast path equal the candle model's, with and without dropout.
fn check_against_candle(cfg: &ModelConfig, joints: &[usize], lengths: &[usize], crop: usize) {
    let (model, vm) = candle_model(cfg, 3);
    let fm = FastModel::from_varmap(cfg, &vm).unwrap();
    let mut case = random_case(cfg, joints, lengths, crop, 5);
    if cfg.self_condition {
        // a previous estimate: random on the valid entries, zero in the padding (as the sampler's)
        let (b, nf, nj) = (joints.len(), crop, *joints.iter().max().unwrap());
        let valid = anytop::diffusion::valid_mask(b, nf, nj, &case.batch.cond.lengths, &case.batch.cond.n_joints, &Device::Cpu).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let v: Vec<f32> = (0..case.x_t.elem_count()).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        case.batch.cond.x_self = Some(Tensor::from_vec(v, case.x_t.shape(), &Device::Cpu).unwrap().broadcast_mul(&valid).unwrap());
    }
    let c = &case.batch.cond;
    let fb = fast::Batch::from_padded(&case.x_t, &case.t, c, cfg.d_max, cfg.num_relations).unwrap();
    let mut ws = Workspace::new();
    let mut undropped = None;
    for drop_seed in [None, Some(1234u64)] {
        let dropper = drop_seed.map(Dropper::new);
        let spec = drop_seed.map(|seed| DropSpec { p: cfg.dropout, seed });
        // candle: forward, loss, autograd
        let out = model.forward(&case.x_t, &case.t, c, dropper.as_ref(), false).unwrap();
        let (nf, nj) = (crop, *joints.iter().max().unwrap());
        // fast forward
        fm.forward(&mut ws, &fb, Pass { drop: spec, store: true, ..Default::default() }).unwrap();
        let ours = fb.frames_to_padded(ws.x0(), nf, nj, &Device::Cpu).unwrap();
        let valid = anytop::diffusion::valid_mask(joints.len(), nf, nj, &c.lengths, &c.n_joints, &Device::Cpu).unwrap();
        let gold = flat(&out.x0.broadcast_mul(&valid).unwrap());
        let e = rel_err(&flat(&ours), &gold);
        assert!(e < 1e-4, "x0 rel err {e} (dropout {drop_seed:?})");
        match &undropped {
            None => undropped = Some(gold.clone()),
            Some(u) => assert!(rel_err(&gold, u) > 1e-2, "dropout does not change the output"),
        }
        // the real training loss agrees ...
        let ((loss, _, _), _) = loss_grad(&fb, ws.x0(), &case.batch, 1.0, None).unwrap();
        let mse = anytop::diffusion::masked_mse(&case.batch.x0, &out.x0, &valid, &c.lengths, &c.n_joints).unwrap();
        let geo = anytop::diffusion::geodesic_loss(&case.batch.x0, &out.x0, &case.batch.mean, &case.batch.std, &valid, &c.lengths, &c.n_joints).unwrap();
        let lc = (mse + geo).unwrap().mean_all().unwrap().to_scalar::<f32>().unwrap() as f64;
        assert!((lc - loss).abs() / lc.abs() < 1e-4, "loss {loss} vs candle {lc}");
        // ... and every parameter's gradient of L = sum(x0 * R) (R random on the valid entries) does too:
        // the same upstream gradient for both, so that the loss's own conditioning (the geodesic term's
        // arccos is steep near 0 and pi) does not blur the comparison of the networks' backward passes
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
        let r: Vec<f32> = (0..out.x0.elem_count()).map(|_| rng.random_range(-1.0f32..1.0)).collect();
        let r = Tensor::from_vec(r, out.x0.shape(), &Device::Cpu).unwrap().broadcast_mul(&valid).unwrap();
        let grads = (&out.x0 * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let dx0 = fb.padded_to_frames(&flat(&r), nf, nj);
        let mut g = vec![0f32; fm.layout.len];
        fm.backward(&mut ws, &fb, spec, &dx0, &mut g).unwrap();
        let data = vm.data().lock().unwrap();
        let mut worst = (0f32, String::new());
        for (e, ours) in fm.layout.split(&g) {
            let var = data.get(&e.name).unwrap_or_else(|| panic!("no variable {}", e.name));
            let theirs = grads.get(var.as_tensor()).map(flat).unwrap_or_else(|| vec![0.0; e.len]);
            let scale = theirs.iter().map(|v| v.abs()).fold(0f32, f32::max);
            assert!(scale > 0.0, "{}: candle gradient is zero", e.name);
            let r = rel_err(ours, &theirs);
            if r > worst.0 {
                worst = (r, e.name.clone());
            }
            assert!(r < 1e-3, "{}: gradient rel err {r} (dropout {drop_seed:?})", e.name);
        }
        eprintln!("config {} layers d {}: dropout {drop_seed:?}: worst gradient rel err {:.2e} ({})", cfg.num_layers, cfg.latent_dim, worst.0, worst.1);
    }
}

#[test]
fn fast_gradients_match_candle_tiny() {
    let _k = kernels_lock();
    let (cfg, _) = train::preset("tiny", 24).unwrap();
    // three skeletons, a short clip (padding frames) and a long one (several temporal query blocks)
    check_against_candle(&cfg, &[7, 12, 5], &[70, 31, 9], 70);
}

#[test]
fn fast_gradients_match_candle_cpu_small() {
    let _k = kernels_lock();
    let (cfg, _) = train::preset("cpu-small", 32).unwrap();
    check_against_candle(&cfg, &[9, 14], &[40, 25], 40);
}

/// With the temporal relative biases (random values, not zero): forward and every gradient, the bias
/// tables' included, on the band (tiny, 71 tokens) and the dense (cpu-small, 41 tokens) temporal backward.
#[test]
fn fast_gradients_match_candle_with_temporal_relative_bias() {
    let _k = kernels_lock();
    let (mut tiny, mut small) = tiny_and_small();
    tiny.temporal_relative_bias = true;
    small.temporal_relative_bias = true;
    check_tiny_and_small(&tiny, &small);
}

/// Self-conditioned (a random previous estimate): forward and every gradient, the self-conditioning maps'
/// included; and the estimate changes the prediction.
#[test]
fn fast_gradients_match_candle_with_self_condition() {
    let _k = kernels_lock();
    let (mut tiny, mut small) = tiny_and_small();
    tiny.self_condition = true;
    small.self_condition = true;
    small.temporal_relative_bias = true;
    check_tiny_and_small(&tiny, &small);

    let (model, vm) = candle_model(&small, 3);
    let fm = FastModel::from_varmap(&small, &vm).unwrap();
    let mut case = random_case(&small, &[9, 14], &[40, 25], 40, 5);
    let zeros = flat(&model.forward(&case.x_t, &case.t, &case.batch.cond, None, false).unwrap().x0);
    case.batch.cond.x_self = Some(case.x_t.zeros_like().unwrap());
    let explicit_zeros = flat(&model.forward(&case.x_t, &case.t, &case.batch.cond, None, false).unwrap().x0);
    assert!(rel_err(&explicit_zeros, &zeros) < 1e-6, "no estimate reads as zeros");
    case.batch.cond.x_self = Some(case.batch.x0.clone());
    let with = flat(&model.forward(&case.x_t, &case.t, &case.batch.cond, None, false).unwrap().x0);
    assert!(rel_err(&with, &zeros) > 1e-2, "the previous estimate does not change the prediction");
    // the fast path without an estimate (empty rows) computes the zeros' prediction
    case.batch.cond.x_self = None;
    let fb = fast::Batch::from_padded(&case.x_t, &case.t, &case.batch.cond, small.d_max, small.num_relations).unwrap();
    let mut ws = Workspace::new();
    fm.forward(&mut ws, &fb, Pass::default()).unwrap();
    let valid = anytop::diffusion::valid_mask(2, 40, 14, &case.batch.cond.lengths, &case.batch.cond.n_joints, &Device::Cpu).unwrap();
    let gold = flat(&Tensor::from_vec(zeros, (2, 40, 14, 13), &Device::Cpu).unwrap().broadcast_mul(&valid).unwrap());
    assert!(rel_err(&flat(&fb.frames_to_padded(ws.x0(), 40, 14, &Device::Cpu).unwrap()), &gold) < 1e-4);
    // the FLOP count includes the maps' products (2 · D · 13 per frame token) only when an estimate is fed
    case.batch.cond.x_self = Some(case.batch.x0.clone());
    let fb_self = fast::Batch::from_padded(&case.x_t, &case.t, &case.batch.cond, small.d_max, small.num_relations).unwrap();
    let frame_tokens = (9 * 40 + 14 * 25) as f64;
    let extra = fm.forward_flops(&fb_self) - fm.forward_flops(&fb);
    assert_eq!(extra, frame_tokens * 2.0 * small.latent_dim as f64 * 13.0, "the self-conditioning maps' FLOPs");
}

/// With the noisy input's skip (`x0 = sqrt(ᾱ_t) x_t + sqrt(1 − ᾱ_t) F`): the fast forward and every
/// gradient equal candle's, and candle's output is exactly that combination of the same network without the
/// skip (timesteps 0, 37 and 74 of the 100-step cosine schedule).
#[test]
fn fast_gradients_match_candle_with_the_input_skip() {
    let _k = kernels_lock();
    let (mut tiny, mut small) = tiny_and_small();
    tiny.x0_skip_schedule = Some(100);
    small.x0_skip_schedule = Some(100);
    small.temporal_relative_bias = true;
    check_tiny_and_small(&tiny, &small);

    let plain = ModelConfig { x0_skip_schedule: None, ..tiny.clone() };
    let (with, _) = candle_model(&tiny, 3);
    let (without, _) = candle_model(&plain, 3);
    let case = random_case(&tiny, &[7, 12, 5], &[70, 31, 9], 70, 5);
    let c = &case.batch.cond;
    let a = flat(&with.forward(&case.x_t, &case.t, c, None, false).unwrap().x0);
    let f = flat(&without.forward(&case.x_t, &case.t, c, None, false).unwrap().x0);
    let x = flat(&case.x_t);
    let diff = anytop::diffusion::Diffusion::cosine(100);
    let per = a.len() / case.t.len();
    for (i, ((&ai, &fi), &xi)) in a.iter().zip(&f).zip(&x).enumerate() {
        let t = case.t[i / per] as usize;
        let want = diff.sqrt_alphas_cumprod[t] as f32 * xi + diff.sqrt_one_minus_alphas_cumprod[t] as f32 * fi;
        assert!((ai - want).abs() <= 1e-5 * (1.0 + want.abs()), "entry {i} (t = {t}): {ai} vs {want}");
    }
    assert!(rel_err(&a, &f) > 0.1, "the skip changes the prediction");
}

/// A checkpoint without relative biases loads into a model that has them (at zero) on both engines, and
/// both compute what the model without them computes; non-zero biases change the output.
#[test]
fn weights_without_relative_bias_load_at_zero() {
    let _k = kernels_lock();
    let (cfg, _) = train::preset("cpu-small", 32).unwrap();
    let mut with = cfg.clone();
    with.temporal_relative_bias = true;
    let (plain, vm) = candle_model(&cfg, 3);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("model.safetensors");
    vm.save(&file).unwrap();
    let case = random_case(&cfg, &[9, 14], &[40, 25], 40, 5);
    let c = &case.batch.cond;
    let gold = flat(&plain.forward(&case.x_t, &case.t, c, None, false).unwrap().x0);
    // candle
    let mut vm2 = VarMap::new();
    let m2 = AnyTop::new(&with, VarBuilder::from_varmap(&vm2, DType::F32, &Device::Cpu)).unwrap();
    train::seeded_init(&vm2, 99).unwrap();
    for (k, v) in vm2.data().lock().unwrap().iter() {
        if k.ends_with(anytop::model::RELATIVE_BIAS) {
            v.set(&v.ones_like().unwrap()).unwrap(); // whatever the variables held, the load zeroes them
        }
    }
    AnyTop::load_weights(&mut vm2, &file).unwrap();
    let rel_names: Vec<String> = vm2.data().lock().unwrap().keys().filter(|k| k.ends_with(anytop::model::RELATIVE_BIAS)).cloned().collect();
    assert_eq!(rel_names.len(), cfg.num_layers);
    let out = flat(&m2.forward(&case.x_t, &case.t, c, None, false).unwrap().x0);
    assert!(rel_err(&out, &gold) < 1e-6, "candle: zero biases change the output");
    // fast
    let fm = FastModel::load(&with, &file).unwrap();
    let fb = fast::Batch::from_padded(&case.x_t, &case.t, c, cfg.d_max, cfg.num_relations).unwrap();
    let mut ws = Workspace::new();
    fm.forward(&mut ws, &fb, Pass::default()).unwrap();
    let valid = anytop::diffusion::valid_mask(2, 40, 14, &c.lengths, &c.n_joints, &Device::Cpu).unwrap();
    let gold_valid = flat(&plain.forward(&case.x_t, &case.t, c, None, false).unwrap().x0.broadcast_mul(&valid).unwrap());
    let ours = flat(&fb.frames_to_padded(ws.x0(), 40, 14, &Device::Cpu).unwrap());
    assert!(rel_err(&ours, &gold_valid) < 1e-4, "fast: zero biases change the output");
    // a bias that favours the frame itself changes the output
    let data = vm2.data().lock().unwrap();
    let half = (with.temporal_window - 1) / 2;
    let v = &data[&rel_names[0]];
    let mut vals = vec![0f32; v.elem_count()];
    for h in 0..with.num_heads {
        vals[h * (2 * half + 2) + half] = 3.0;
    }
    v.set(&Tensor::from_vec(vals, v.shape(), &Device::Cpu).unwrap()).unwrap();
    drop(data);
    let moved = flat(&m2.forward(&case.x_t, &case.t, c, None, false).unwrap().x0);
    assert!(rel_err(&moved, &gold) > 1e-2, "a non-zero bias does not change the output");
    // a checkpoint with one layer's bias and not the other's is damaged: both loaders say which tensor
    let data = vm2.data().lock().unwrap();
    let partial: std::collections::HashMap<String, Tensor> = data.iter().filter(|(k, _)| **k != rel_names[1]).map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
    drop(data);
    let damaged = dir.path().join("damaged.safetensors");
    candle_core::safetensors::save(&partial, &damaged).unwrap();
    let err = AnyTop::load_weights(&mut vm2, &damaged).unwrap_err().to_string();
    assert!(err.contains("damaged.safetensors"), "{err}");
    let Err(err) = FastModel::load(&with, &damaged) else { panic!("the fast loader took a damaged checkpoint") };
    let err = err.to_string();
    assert!(err.contains(&rel_names[1]), "{err}");
}

/// A checkpoint without self-conditioning (one with temporal relative biases: the groups are independent)
/// loads into a model that has it, at zero, on both engines: any previous estimate then leaves the output
/// as it was. A checkpoint with one of the two maps and not the other is damaged.
#[test]
fn weights_without_self_condition_load_at_zero() {
    let _k = kernels_lock();
    let (mut cfg, _) = train::preset("cpu-small", 32).unwrap();
    cfg.temporal_relative_bias = true;
    let with = ModelConfig { self_condition: true, ..cfg.clone() };
    let (plain, vm) = candle_model(&cfg, 3);
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("model.safetensors");
    vm.save(&file).unwrap();
    let mut case = random_case(&cfg, &[9, 14], &[40, 25], 40, 5);
    let gold = flat(&plain.forward(&case.x_t, &case.t, &case.batch.cond, None, false).unwrap().x0);
    case.batch.cond.x_self = Some(case.batch.x0.clone());
    let c = &case.batch.cond;
    let mut vm2 = VarMap::new();
    let m2 = AnyTop::new(&with, VarBuilder::from_varmap(&vm2, DType::F32, &Device::Cpu)).unwrap();
    train::seeded_init(&vm2, 99).unwrap(); // the self-conditioning maps random until the load
    AnyTop::load_weights(&mut vm2, &file).unwrap();
    let out = flat(&m2.forward(&case.x_t, &case.t, c, None, false).unwrap().x0);
    assert!(rel_err(&out, &gold) < 1e-6, "candle: zero self-conditioning maps change the output");
    let fm = FastModel::load(&with, &file).unwrap();
    let fb = fast::Batch::from_padded(&case.x_t, &case.t, c, cfg.d_max, cfg.num_relations).unwrap();
    assert!(!fb.x_self.is_empty());
    let mut ws = Workspace::new();
    fm.forward(&mut ws, &fb, Pass::default()).unwrap();
    let valid = anytop::diffusion::valid_mask(2, 40, 14, &c.lengths, &c.n_joints, &Device::Cpu).unwrap();
    let gold_valid = flat(&Tensor::from_vec(gold, (2, 40, 14, 13), &Device::Cpu).unwrap().broadcast_mul(&valid).unwrap());
    assert!(rel_err(&flat(&fb.frames_to_padded(ws.x0(), 40, 14, &Device::Cpu).unwrap()), &gold_valid) < 1e-4, "fast: zero maps change the output");
    // one map without the other
    let names: Vec<String> = vm2.data().lock().unwrap().keys().filter(|k| k.contains(anytop::model::SELF_COND)).cloned().collect();
    assert_eq!(names.len(), 2, "{names:?}");
    let mut partial = candle_core::safetensors::load(&file, &Device::Cpu).unwrap();
    partial.insert(names[0].clone(), Tensor::zeros((cfg.latent_dim, cfg.feature_len), DType::F32, &Device::Cpu).unwrap());
    let damaged = dir.path().join("damaged.safetensors");
    candle_core::safetensors::save(&partial, &damaged).unwrap();
    let err = AnyTop::load_weights(&mut vm2, &damaged).unwrap_err().to_string();
    assert!(err.contains("damaged.safetensors") && err.contains(&names[1]), "{err}");
    let Err(err) = FastModel::load(&with, &damaged) else { panic!("the fast loader took a damaged checkpoint") };
    assert!(err.to_string().contains(&names[1]), "{err}");
    // an estimate of another shape is refused, not read out of bounds
    case.batch.cond.x_self = Some(Tensor::zeros((2, 39, 14, 13), DType::F32, &Device::Cpu).unwrap());
    let err = fast::Batch::from_padded(&case.x_t, &case.t, &case.batch.cond, cfg.d_max, cfg.num_relations).unwrap_err().to_string();
    assert!(err.contains("previous x0 estimate"), "{err}");
    let without = Conditions { x_self: None, ..case.batch.cond.clone() };
    let mut short = fast::Batch::from_padded(&case.x_t, &case.t, &without, cfg.d_max, cfg.num_relations).unwrap();
    short.set_self_condition(vec![0.0; 13]);
    let Err(err) = fm.forward(&mut ws, &short, Pass::default()) else { panic!("a short estimate was taken") };
    assert!(err.to_string().contains("previous x0 estimate"), "{err}");
}

#[test]
fn sample_inputs_are_validated() {
    let cfg = train::preset("tiny", 4).unwrap().0;
    let x = vec![0f32; 2 * 3 * 13];
    let bad = SampleInput { joints: 3, frames: 2, crop_start: 0, timestep: 0, x: &x, tpos: &[0.0; 39], names: &[0.0; 11], dist: &[0; 9], rel: &[0; 9] };
    assert!(fast::Batch::new(&[bad], 13, cfg.text_dim, cfg.d_max, cfg.num_relations).is_err());
    let bad_rel = SampleInput { joints: 3, frames: 2, crop_start: 0, timestep: 0, x: &x, tpos: &[0.0; 39], names: &[0.0; 12], dist: &[0; 9], rel: &[9; 9] };
    assert!(fast::Batch::new(&[bad_rel], 13, cfg.text_dim, cfg.d_max, cfg.num_relations).is_err());
}

#[test]
fn fast_path_is_deterministic() {
    let _k = kernels_lock();
    for bias in [false, true] {
        let (mut cfg, _) = train::preset("cpu-small", 32).unwrap();
        cfg.temporal_relative_bias = bias;
        deterministic(&cfg);
    }
}

fn deterministic(cfg: &ModelConfig) {
    let cfg = cfg.clone();
    let (_, vm) = candle_model(&cfg, 3);
    let fm = FastModel::from_varmap(&cfg, &vm).unwrap();
    let case = random_case(&cfg, &[9, 14, 6], &[40, 25, 33], 40, 5);
    let fb = fast::Batch::from_padded(&case.x_t, &case.t, &case.batch.cond, cfg.d_max, cfg.num_relations).unwrap();
    let spec = Some(DropSpec { p: cfg.dropout, seed: 77 });
    let run = |ws: &mut Workspace| {
        fm.forward(ws, &fb, Pass { drop: spec, store: true, ..Default::default() }).unwrap();
        let x0 = ws.x0().to_vec();
        let ((_, _, _), dx0) = loss_grad(&fb, &x0, &case.batch, 1.0, None).unwrap();
        let mut g = vec![0f32; fm.layout.len];
        fm.backward(ws, &fb, spec, &dx0, &mut g).unwrap();
        (x0, dx0, g)
    };
    let mut ws = Workspace::new();
    let a = run(&mut ws);
    for _ in 0..3 {
        let b = run(&mut Workspace::new());
        assert!(a.0 == b.0, "forward differs between runs");
        assert!(a.1 == b.1, "loss gradient differs between runs");
        assert!(a.2 == b.2, "parameter gradients differ between runs");
        let c = run(&mut ws);
        assert!(a.2 == c.2, "a reused workspace changes the gradients");
    }
}

#[test]
fn direct_loss_gradient_equals_candle_autograd() {
    let _k = kernels_lock();
    let (cfg, _) = train::preset("cpu-small", 32).unwrap();
    let case = random_case(&cfg, &[9, 14, 6], &[40, 25, 33], 40, 11);
    let fb = fast::Batch::from_padded(&case.x_t, &case.t, &case.batch.cond, cfg.d_max, cfg.num_relations).unwrap();
    // a prediction near the target (as late in training) and one far from it
    for (k, noise) in [0.05f32, 1.0].into_iter().enumerate() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(k as u64);
        let x0 = fb.padded_to_frames(&flat(&case.batch.x0), 40, 14);
        let pred: Vec<f32> = x0.iter().map(|v| v + noise * rng.random_range(-1.0f32..1.0)).collect();
        // uniform, and per-sample MSE weights (the `v` weighting's 1 / (1 - abar_t) spans 1 to ~1600)
        let mut unweighted = None;
        for weights in [None, Some(vec![0.5, 3.0, 40.0])] {
            let w = weights.as_deref();
            let ((l1, m1, g1), d1) = train::fast::loss_grad(&fb, &pred, &case.batch, 1.0, w).unwrap();
            let ((l2, m2, g2), d2) = train::fast::loss_grad_direct(&fb, &pred, &case.batch, 1.0, w).unwrap();
            for (a, b, what) in [(l1, l2, "loss"), (m1, m2, "mse"), (g1, g2, "geodesic")] {
                assert!((a - b).abs() <= 1e-5 * a.abs().max(1e-3), "{what}: candle {a} direct {b} (weights {w:?})");
            }
            let e = rel_err(&d2, &d1);
            assert!(e < 1e-3, "loss gradient rel err {e} (noise {noise}, weights {w:?})");
            match unweighted {
                None => unweighted = Some((l1, m1)),
                Some((l, m)) => {
                    assert_eq!(m, m1, "the reported MSE is unweighted");
                    assert!((l1 - l).abs() > 0.1 * l, "the weights change the loss: {l} vs {l1}");
                }
            }
        }
    }
}

/// The AVX2 + FMA and the baseline variants of the kernels (which a CPU with AVX-512 never picks by
/// itself) agree with candle too: forward and every gradient, with and without dropout, on the band
/// (tiny, 71 tokens) and the dense (cpu-small, 41 tokens) temporal backward.
#[test]
fn fallback_kernels_match_candle() {
    use anytop::model::fast::kernels::{limit_kernels, KernelLevel};
    let _k = kernels_lock();
    for level in [KernelLevel::Avx2, KernelLevel::Baseline] {
        limit_kernels(level);
        let run = std::panic::catch_unwind(|| {
            let (tiny, small) = tiny_and_small();
            check_tiny_and_small(&tiny, &small);
        });
        limit_kernels(KernelLevel::Avx512);
        if let Err(e) = run {
            eprintln!("kernel level {level:?}");
            std::panic::resume_unwind(e);
        }
    }
}

/// A refined schedule (`timestep_scale` 0.1: a 100-step run resumed on 1,000 steps) shows the network step
/// `10 t + 9` as the coarse step `t`, which has the same noise level; both engines agree at the fractional
/// timesteps in between, forward and gradients.
#[test]
fn a_refined_schedule_shows_the_network_the_coarse_timesteps() {
    let _k = kernels_lock();
    let (tiny, mut small) = tiny_and_small();
    let refined = ModelConfig { timestep_scale: 0.1, ..tiny.clone() };
    small.timestep_scale = 0.1;
    // the fast path against candle at fractional network timesteps ((t + 1) 0.1 - 1 for t = 0, 37, 74)
    check_tiny_and_small(&refined, &small);

    let (coarse_model, _) = candle_model(&tiny, 3);
    let (refined_model, _) = candle_model(&refined, 3);
    let case = random_case(&tiny, &[7, 12, 5], &[70, 31, 9], 70, 5);
    let c = &case.batch.cond;
    let fine_t: Vec<u32> = case.t.iter().map(|&t| 10 * t + 9).collect();
    let coarse = flat(&coarse_model.forward(&case.x_t, &case.t, c, None, false).unwrap().x0);
    let fine = flat(&refined_model.forward(&case.x_t, &fine_t, c, None, false).unwrap().x0);
    assert!(rel_err(&fine, &coarse) < 1e-6, "{}", rel_err(&fine, &coarse));
    let unscaled = flat(&coarse_model.forward(&case.x_t, &fine_t, c, None, false).unwrap().x0);
    assert!(rel_err(&unscaled, &coarse) > 1e-2, "the timestep changes the prediction");
    // ... and those steps have the same noise level (below the top step, whose beta both schedules clip)
    let (d100, d1000) = (anytop::diffusion::Diffusion::cosine(100), anytop::diffusion::Diffusion::cosine(1000));
    for t in 0..99 {
        let (a, b) = (d100.alphas_cumprod[t], d1000.alphas_cumprod[10 * t + 9]);
        assert!((a - b).abs() <= 1e-9 * a, "step {t}: {a} vs {b}");
    }
    assert_eq!(refined.network_timestep(999), 99.0);
}
