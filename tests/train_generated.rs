//! Training and sampling on a generated dataset (no shared data needed): gradients reach every parameter,
//! finite differences agree with backprop, the loss falls, `--resume` reproduces an uninterrupted run, and
//! sampling writes BVHs that parse and move.

mod common;
use anytop::candle_core::{Device, Tensor};
use anytop::diffusion::{geodesic_loss, masked_mse, valid_mask, Diffusion};
use anytop::text::TextEncoder;
use anytop::train::{self, TrainOptions};
use std::path::{Path, PathBuf};

fn dataset(dir: &Path) -> PathBuf {
    let bvh = dir.join("bvh");
    anytop::synth::write_corpus(&bvh).unwrap();
    let ds = dir.join("ds");
    anytop::dataset::preprocess(&anytop::dataset::PreprocessOptions::new(vec![bvh], ds.clone())).unwrap();
    ds
}

/// A BVH clip written by [`dataset`] under `dir`.
fn first_bvh(dir: &Path) -> std::path::PathBuf {
    std::fs::read_dir(dir.join("bvh")).unwrap().map(|e| e.unwrap().path()).find(|p| p.extension().is_some_and(|e| e == "bvh")).unwrap()
}

fn opts(data: &Path, out: &Path, preset: &str, steps: u64) -> TrainOptions {
    TrainOptions {
        data: data.to_path_buf(),
        out: out.to_path_buf(),
        preset: preset.into(),
        steps: Some(steps),
        batch_size: None,
        seed: Some(3),
        save_every: None,
        lr: None,
        frame_positions: None,
        loop_crops: false,
        chain_clips: false,
        dropout: None,
        clip_sampling: None,
        root_std: None,
        diffusion_steps: None,
        augment: None,
        temporal_relative_bias: false,
        self_condition: false,
        x0_skip: false,
        loss_weighting: None,
        text_encoder: TextEncoder::HashNgram { dim: 32 },
        resume: false,
        progress: anytop::progress::Progress::none(),
        stop: Default::default(),
        device: Device::Cpu,
        engine: anytop::model::Engine::default(),
        hold_out: vec![],
    }
}

/// Two 24-frame samples in 5 deterministic DDIM steps, seed 7.
fn two_short_ddim_samples() -> anytop::sample::Generation {
    anytop::sample::Generation {
        frames: 24,
        num: 2,
        seed: 7,
        steps: Some(5),
        sampler: anytop::diffusion::Sampler::Ddim { eta: 0.0 },
        spacing: Default::default(),
        progress: anytop::progress::Progress::none(),
        guide: None,
    }
}

/// Loss without dropout for a fixed batch (for gradient checks).
fn fixed_loss(model: &anytop::model::AnyTop, batch: &train::Batch, t: &[usize], noise: &Tensor) -> Tensor {
    let diff = Diffusion::cosine(100);
    let x_t = diff.q_sample(&batch.x0, t, noise).unwrap();
    let ts: Vec<u32> = t.iter().map(|&v| v as u32).collect();
    let out = model.forward(&x_t, &ts, &batch.cond, None, false).unwrap();
    let (b, f, j, _) = batch.x0.dims4().unwrap();
    let c = &batch.cond;
    let mask = valid_mask(b, f, j, &c.lengths, &c.n_joints, &Device::Cpu).unwrap();
    let mse = masked_mse(&batch.x0, &out.x0, &mask, &c.lengths, &c.n_joints).unwrap();
    let geo = geodesic_loss(&batch.x0, &out.x0, &batch.mean, &batch.std, &mask, &c.lengths, &c.n_joints).unwrap();
    (mse + geo).unwrap().mean_all().unwrap()
}

#[allow(clippy::type_complexity)]
fn tiny_setup() -> (tempfile::TempDir, anytop::model::AnyTop, anytop::candle_core::Device, Vec<(String, anytop::candle_core::Var)>, train::Batch, Vec<usize>, Tensor) {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let enc = TextEncoder::HashNgram { dim: 16 };
    let (_, data) = train::load_training_data(&ds, &enc).unwrap();
    let (mcfg, tcfg) = train::preset("tiny", 16).unwrap();
    let (model, vm) = train::build_model(&mcfg, &Device::Cpu).unwrap();
    let diff = Diffusion::cosine(100);
    let (batch, t, noise, _) = train::step_inputs(&data, &tcfg, &mcfg, &diff, 0, &Device::Cpu).unwrap();
    let mut vars: Vec<(String, anytop::candle_core::Var)> = vm.data().lock().unwrap().iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    std::mem::forget(vm);
    (tmp, model, Device::Cpu, vars, batch, t, noise)
}

#[test]
fn every_parameter_gets_a_gradient() {
    let (_t, model, _d, vars, batch, t, noise) = tiny_setup();
    let loss = fixed_loss(&model, &batch, &t, &noise);
    let grads = loss.backward().unwrap();
    let mut missing = Vec::new();
    for (name, v) in &vars {
        match grads.get(v.as_tensor()) {
            Some(g) if g.abs().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() > 0.0 => {}
            _ => missing.push(name.clone()),
        }
    }
    assert!(missing.is_empty(), "no gradient for {missing:?}");
    assert!(vars.len() > 30);
}

#[test]
fn finite_differences_match_backprop() {
    let (_t, model, _d, vars, batch, t, noise) = tiny_setup();
    let loss = fixed_loss(&model, &batch, &t, &noise);
    let grads = loss.backward().unwrap();
    let mut checked = 0;
    for (name, v) in vars.iter().filter(|(n, _)| {
        n.contains("norm2.weight")
            || n.contains("linear_q.weight")
            || n.contains("in_proj_weight")
            || n.contains("topology_key")
            || n.contains("text_embedding.weight")
            || n.contains("root_dembedding.bias")
    }) {
        let g: Vec<f32> = grads.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1().unwrap();
        let base: Vec<f32> = v.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        // the coordinate with the largest gradient
        let i = g.iter().enumerate().max_by(|a, b| a.1.abs().partial_cmp(&b.1.abs()).unwrap()).unwrap().0;
        let eps = 1e-2f32;
        let eval = |delta: f32| -> f32 {
            let mut p = base.clone();
            p[i] += delta;
            v.set(&Tensor::from_vec(p, v.shape(), &Device::Cpu).unwrap()).unwrap();
            fixed_loss(&model, &batch, &t, &noise).to_scalar::<f32>().unwrap()
        };
        let fd = (eval(eps) - eval(-eps)) / (2.0 * eps);
        v.set(&Tensor::from_vec(base.clone(), v.shape(), &Device::Cpu).unwrap()).unwrap();
        let rel = (fd - g[i]).abs() / g[i].abs().max(1e-3);
        assert!(rel < 0.05, "{name}[{i}]: finite difference {fd} vs backprop {}", g[i]);
        checked += 1;
    }
    assert!(checked >= 6, "checked {checked}");
}

#[test]
fn cpu_small_loss_falls_and_sampling_works() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let run = tmp.path().join("run");
    let o = opts(&ds, &run, "cpu-small", 300);
    // validation loss of the freshly initialised model
    let (_, data) = train::load_training_data(&ds, &o.text_encoder).unwrap();
    let (mcfg, tcfg) = train::preset("cpu-small", o.text_encoder.dim()).unwrap();
    let tcfg = train::TrainConfig { seed: 3, ..tcfg };
    let (m0, vm0) = train::build_model(&mcfg, &Device::Cpu).unwrap();
    let _ = vm0;
    let m0 = anytop::model::Denoiser::Candle(m0);
    let before = train::validation_loss(&m0, &data, &tcfg, &mcfg, 1, 4, &Device::Cpu).unwrap();
    let r = train::train(&o).unwrap();
    assert_eq!(r.step, 300);
    let mut ck = anytop::inference::Checkpoint::load(&run, &Device::Cpu).unwrap();
    let after = train::validation_loss(&ck.model, &data, &tcfg, &mcfg, 1, 4, &Device::Cpu).unwrap();
    assert!(after < 0.6 * before, "validation loss {before} -> {after}");

    // the loss per skeleton (`anytop loss`): every skeleton of the dataset in its order, each the validation
    // loss of that skeleton alone, below the untrained model's; a rig the run did not train on is marked so
    let names: Vec<String> = data.iter().map(|s| s.cond.name.clone()).collect();
    ck.config.skeletons.retain(|n| n != &names[1]);
    let rows = train::skeleton_losses(&ck, &ds, 3, 1, &Device::Cpu, &anytop::progress::Progress::none()).unwrap();
    assert_eq!(rows.iter().map(|r| r.name.clone()).collect::<Vec<_>>(), names);
    assert_eq!(rows.iter().map(|r| r.seen).collect::<Vec<_>>(), (0..names.len()).map(|i| i != 1).collect::<Vec<_>>());
    let ccfg = &train::loss_protocol(&ck.config.train);
    for (i, r) in rows.iter().enumerate() {
        let alone = train::validation_loss(&ck.model, &data[i..i + 1], ccfg, &ck.config.model, 1, 3, &Device::Cpu).unwrap();
        assert!((r.loss - alone).abs() <= 1e-5 * alone, "{}: {} vs validation loss {alone}", r.name, r.loss);
        assert!((r.loss - (r.mse + ccfg.lambda_geo * r.geodesic)).abs() < 1e-9 && r.mse > 0.0 && r.geodesic > 0.0);
        let untrained = train::validation_loss(&m0, &data[i..i + 1], ccfg, &mcfg, 1, 3, &Device::Cpu).unwrap();
        assert!(r.loss < 0.8 * untrained, "{}: {} vs untrained {untrained}", r.name, r.loss);
        // a trained model beats predicting the rig's mean pose on the same crops
        assert!(r.mean_baseline > r.loss && r.vs_mean().is_some_and(|v| v > 0.0 && v < 1.0), "{}: {} vs mean pose {}", r.name, r.loss, r.mean_baseline);
        // per fifth of the schedule: the bands cover it, their crops average to the whole, and the model,
        // which uses its noisy input, does better against the mean pose at low noise than at high noise
        let bands = &r.by_noise;
        assert_eq!(bands.iter().map(|b| b.steps).collect::<Vec<_>>(), vec![(0, 19), (20, 39), (40, 59), (60, 79), (80, 99)]);
        let crops = 3 * train::LOSS_BATCH;
        assert!(bands.iter().map(|b| b.crops).sum::<usize>() == crops && bands.iter().all(|b| b.crops.abs_diff(crops / 5) <= 1), "{bands:?}");
        let mean_of = |f: fn(&train::NoiseBand) -> f64| bands.iter().map(|b| f(b) * b.crops as f64).sum::<f64>() / crops as f64;
        assert!((mean_of(|b| b.loss) - r.loss).abs() < 1e-6 * r.loss && (mean_of(|b| b.mean_baseline) - r.mean_baseline).abs() < 1e-6 * r.mean_baseline, "{}: {bands:?}", r.name);
        assert!(bands[0].loss / bands[0].mean_baseline < bands[4].loss / bands[4].mean_baseline, "{}: {bands:?}", r.name);
        // blind (pure noise in) it does worse than with the noisy crop and keeps above a tenth of the mean
        // pose's loss: these rigs' clips are longer than the crops, so their conditions do not give a crop away
        assert!(r.blind > r.loss && r.blind_vs_mean().is_some_and(|v| v > 0.1), "{}: blind {} vs loss {} and mean pose {}", r.name, r.blind, r.loss, r.mean_baseline);
    }
    // the mean-pose baseline does not depend on the model: an untrained one gets the same, and a larger ratio
    let trained = std::mem::replace(&mut ck.model, anytop::model::Denoiser::Candle(train::build_model(&mcfg, &Device::Cpu).unwrap().0));
    let fresh = train::skeleton_losses(&ck, &ds, 3, 1, &Device::Cpu, &anytop::progress::Progress::none()).unwrap();
    for (a, b) in rows.iter().zip(&fresh) {
        assert!((a.mean_baseline - b.mean_baseline).abs() <= 1e-9 * a.mean_baseline && b.vs_mean() > a.vs_mean() && a.vs_mean().is_some(), "{}: {a:?} vs {b:?}", a.name);
    }
    ck.model = trained;
    // scored on the same draws whatever the run's crop sampling: another run's figures pair with these
    ck.config.train.clip_sampling = train::ClipSampling::Frames;
    ck.config.train.frame_positions = train::FramePositions::Random;
    assert_eq!(train::skeleton_losses(&ck, &ds, 3, 1, &Device::Cpu, &anytop::progress::Progress::none()).unwrap(), rows);
    // ... unless asked for the run's own crops: those of a reference-recipe run are the reference's, those of
    // one that samples its crops otherwise are not
    let own = |ck: &anytop::inference::Checkpoint| train::skeleton_losses_with(ck, &ds, 3, 1, train::LossCrops::Run, &Device::Cpu, &anytop::progress::Progress::none()).unwrap();
    assert_ne!(own(&ck), rows);
    (ck.config.train.clip_sampling, ck.config.train.frame_positions) = (train::ClipSampling::Uniform, train::FramePositions::Crop);
    assert_eq!(own(&ck), rows);
    let table = train::format_skeleton_losses(&rows);
    assert!(table.contains(&format!("{:<24} held out", names[1])) && table.contains("seen: mean loss") && table.contains("vs mean"), "{table}");
    // a rig that never leaves its mean pose has no ratio: printed as "-", left out of the mean, never NaN
    let still = train::SkeletonLoss { name: "still".into(), seen: true, loss: 0.01, mse: 0.01, geodesic: 0.0, mean_baseline: 0.0, blind: 0.02, by_noise: rows[0].by_noise.clone() };
    assert_eq!((still.vs_mean(), still.blind_vs_mean()), (None, None));
    let table = train::format_skeleton_losses(&[rows[0].clone(), still]);
    assert!(!table.contains("NaN") && !table.contains("inf"), "{table}");
    let still_row: Vec<&str> = table.lines().nth(2).unwrap().split_whitespace().collect();
    assert_eq!(still_row[6..8], ["-", "-"], "{table}");
    assert!(table.contains(&format!("mean vs mean pose {:.3}", rows[0].vs_mean().unwrap())), "{table}");
    assert!(train::skeleton_losses(&ck, &ds, 0, 1, &Device::Cpu, &anytop::progress::Progress::none()).is_err());
    assert!(std::fs::read_to_string(run.join("train.jsonl")).unwrap().lines().count() >= 30);

    // sample a seen skeleton and an unseen rig given as a BVH, at 120 fps: resampled to the model's 30, and
    // written at 30 (the model's motion, at its pace)
    let unseen = tmp.path().join("unseen.bvh");
    std::fs::write(&unseen, common::synthetic_bvh(160, 1.0 / 120.0)).unwrap();
    // a further BVH clip of a rig given as a file is read at the model's rate too (what inpaint, dift and
    // segment load), each resampling said
    let again = tmp.path().join("unseen_again.bvh");
    std::fs::copy(&unseen, &again).unwrap();
    let two = anytop::inference::load_clip(&ck, &[unseen.clone(), again], &Default::default()).unwrap();
    assert_eq!(two.starts, vec![0, two.motion.dim().0 / 2]);
    assert!(two.motion.dim().0 < 100, "160 frames at 120 fps read as {} at 30", two.motion.dim().0);
    let said = two.target.warnings.iter().filter(|w| w.contains("at 120.000 fps, resampled to the model's 30.000")).count();
    assert_eq!(said, 2, "{:?}", two.target.warnings);
    for skeleton in ["biped".to_string(), unseen.display().to_string()] {
        let out = tmp.path().join(format!("samples-{}", skeleton.len()));
        let so = anytop::sample::SampleOptions {
            frames: 60,
            num: 2,
            seed: 1,
            steps: Some(20),
            // the unseen rig sampled with DDIM
            sampler: if skeleton == "biped" { anytop::diffusion::Sampler::Ddpm } else { anytop::diffusion::Sampler::Ddim { eta: 0.0 } },
            preview: skeleton == "biped",
            original_units: skeleton != "biped",
            ..anytop::sample::SampleOptions::new(&run, skeleton.as_str(), &out)
        };
        let rep = anytop::sample::sample(&so).unwrap();
        let resampled = rep.warnings.iter().any(|w| w.contains("at 120.000 fps, resampled to the model's 30.000"));
        assert_eq!(resampled, skeleton != "biped", "{:?}", rep.warnings);
        let bvhs: Vec<&PathBuf> = rep.files.iter().filter(|p| p.extension().unwrap() == "bvh").collect();
        // the unseen rig also gets its clips on the original rig (`_on_rig.bvh`)
        let on_rig = bvhs.iter().filter(|p| p.to_string_lossy().ends_with("_on_rig.bvh")).count();
        assert_eq!((bvhs.len(), on_rig), if skeleton == "biped" { (2, 0) } else { (4, 2) });
        for b in bvhs {
            let ours = anytop::bvh::read_bvh(b).unwrap();
            assert!((ours.frame_time - 1.0 / 30.0).abs() < 1e-9);
            assert_eq!(ours.num_frames, 60);
            let theirs = bvh_anim::from_bytes(std::fs::read(b).unwrap()).unwrap();
            assert_eq!(theirs.frames().len(), 60);
            let pose = ours.to_animation();
            let expected = if skeleton == "biped" { 19 } else { 16 };
            assert_eq!(pose.names.len(), expected, "{skeleton}");
            // non-static: joint rotations vary over time
            let nj = pose.names.len();
            let var: f64 = (1..nj)
                .map(|j| {
                    let qs: Vec<_> = (0..60).map(|f| pose.rotations[f * nj + j]).collect();
                    qs.iter().map(|q| (*q - qs[0]).norm()).fold(0.0, f64::max)
                })
                .sum::<f64>();
            assert!(var > 0.1, "{skeleton}: static output");
        }
        // a rig given as a file: the conditions its clips were generated for, beside them (what `eval` poses
        // them on), and not among the clips of the report
        let rig = out.join("skeletons").join("unseen");
        assert_eq!(rig.join("skeleton.json").is_file(), skeleton != "biped", "{skeleton}");
        assert!(rep.files.iter().all(|f| !f.starts_with(out.join("skeletons"))), "{:?}", rep.files);
        if skeleton != "biped" {
            let c = anytop::dataset::SkeletonCond::read(&rig).unwrap();
            assert_eq!(c.num_joints(), 16);
            assert!(rep.notes.iter().any(|n| n.contains("rig conditions")), "{:?}", rep.notes);
        }
        let npy = anytop::io::read_npy_f32(&rep.files[0]).unwrap();
        assert_eq!(npy.shape()[0], 60);
        assert!(npy.iter().all(|v| v.is_finite()));
        // the .npy and the BVH are the same motion: its position channels are the BVH's pose
        let (nf, nj) = (npy.shape()[0], npy.shape()[1]);
        let flat: Vec<f64> = npy.iter().map(|&v| v as f64).collect();
        let from_npy = anytop::motion::recover::positions_from_features(&flat, nj).unwrap();
        let bvh = anytop::bvh::read_bvh(&rep.files[1]).unwrap().to_animation().without_redundant_root();
        assert_eq!(bvh.names.len(), nj, "{skeleton}");
        let from_bvh = bvh.global_positions();
        let ys: Vec<f64> = from_bvh.iter().map(|p| p[1]).collect();
        let height = ys.iter().cloned().fold(f64::MIN, f64::max) - ys.iter().cloned().fold(f64::MAX, f64::min);
        let worst = from_npy.iter().zip(&from_bvh).map(|(a, b)| anytop::math::norm(anytop::math::sub(*a, *b))).fold(0.0, f64::max);
        assert!(worst < 1e-4 * height, "{skeleton}: .npy positions {worst} from the BVH's (height {height}) over {nf} frames");
    }

    // the unseen rig as a folder of its clips: the statistics of all of them, the folder's `<rig>__` name
    let folder = tmp.path().join("my-rig");
    std::fs::create_dir_all(&folder).unwrap();
    std::fs::write(folder.join("critter__Walk.bvh"), common::synthetic_bvh(40, 1.0 / 30.0)).unwrap();
    std::fs::write(folder.join("critter__Long.bvh"), common::synthetic_bvh(90, 1.0 / 30.0)).unwrap();
    std::fs::write(folder.join("notes.txt"), "not a clip").unwrap();
    let out = tmp.path().join("samples-folder");
    let mut so = anytop::sample::SampleOptions::new(run.clone(), folder.display().to_string(), out.clone());
    so.frames = 40;
    so.num = 1;
    so.steps = Some(5);
    let rep = anytop::sample::sample(&so).unwrap();
    assert!(rep.stats_source.contains("2 clips"), "{}", rep.stats_source);
    assert!(rep.files.iter().any(|f| f.file_name().unwrap().to_string_lossy().starts_with("critter_sample00")), "{:?}", rep.files);
    let both = anytop::dataset::SkeletonCond::read(&out.join("skeletons").join("critter")).unwrap();
    assert_eq!(both.num_joints(), 16);
    let po = anytop::dataset::PreprocessOptions::new(vec![], tmp.path().join("unused"));
    let one = anytop::dataset::preprocess::process_files("critter", &[folder.join("critter__Walk.bvh")], &po).unwrap();
    assert!(one.cond.mean != both.mean, "the folder's statistics are those of both clips");
    std::fs::remove_file(folder.join("critter__Walk.bvh")).unwrap();
    std::fs::remove_file(folder.join("critter__Long.bvh")).unwrap();
    let e = anytop::sample::sample(&so).err().expect("a folder without clips").to_string();
    assert!(e.contains("my-rig") && e.contains("without BVH files"), "{e}");
}

#[test]
fn resume_reproduces_an_uninterrupted_run() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    train::train(&opts(&ds, &a, "tiny", 12)).unwrap();
    train::train(&opts(&ds, &b, "tiny", 5)).unwrap(); // "interrupted" at step 5
    let mut o = opts(&ds, &b, "tiny", 12);
    o.resume = true;
    let r = train::train(&o).unwrap();
    assert_eq!(r.step, 12);
    let wa = anytop::candle_core::safetensors::load(a.join("model.safetensors"), &Device::Cpu).unwrap();
    let wb = anytop::candle_core::safetensors::load(b.join("model.safetensors"), &Device::Cpu).unwrap();
    assert_eq!(wa.len(), wb.len());
    for (k, ta) in &wa {
        let d = (ta - &wb[k]).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d <= 1e-6, "{k} differs by {d} after resume");
    }
    // a second run into the same folder without --resume is refused
    let e = train::train(&opts(&ds, &a, "tiny", 12)).unwrap_err().to_string();
    assert!(e.contains("--resume"), "{e}");
    // a corrupted checkpoint is a clear error
    std::fs::write(b.join("model.safetensors"), b"garbage").unwrap();
    let mut o = opts(&ds, &b, "tiny", 20);
    o.resume = true;
    let e = train::train(&o).err().unwrap().to_string();
    assert!(e.contains("model.safetensors"), "{e}");
}

/// The topology comes from the dataset: `preprocess --d-max 2` clips the graph distances the model sees
/// (the model's own `d_max` is 5), where a default dataset's reach further.
#[test]
fn preprocess_d_max_reaches_the_training_batches() {
    let max_distance = |d_max: Option<usize>| -> u32 {
        let tmp = tempfile::tempdir().unwrap();
        let bvh = tmp.path().join("bvh");
        anytop::synth::write_corpus(&bvh).unwrap();
        let ds = tmp.path().join("ds");
        let mut po = anytop::dataset::PreprocessOptions::new(vec![bvh], ds.clone());
        if let Some(d) = d_max {
            po.d_max = d;
        }
        anytop::dataset::preprocess(&po).unwrap();
        let (_, data) = train::load_training_data(&ds, &TextEncoder::HashNgram { dim: 16 }).unwrap();
        let (mcfg, tcfg) = train::preset("tiny", 16).unwrap();
        assert_eq!(mcfg.d_max, 5);
        let cfg = train::TrainConfig { augment: false, batch_size: 8, ..tcfg };
        let (batch, ..) = train::step_inputs(&data, &cfg, &mcfg, &Diffusion::cosine(100), 0, &Device::Cpu).unwrap();
        batch.cond.graph_dist.flatten_all().unwrap().to_vec1::<u32>().unwrap().into_iter().max().unwrap()
    };
    assert_eq!(max_distance(Some(2)), 2);
    assert_eq!(max_distance(None), 5);
}

/// Looping clips (`--loop-crops`): the generated gaits are whole cycles, so they loop and give full crops from
/// any start; half a cycle does not loop. A crop that wraps past the end of the turning walk carries its
/// heading on: decoded to world positions, the step across the seam is an ordinary step, where the same
/// frames joined without the turn jump (the walk turns 45°/s, ~220° over the clip).
#[test]
fn looping_clips_give_full_crops_that_carry_the_heading_on() {
    use anytop::motion::cycle::{is_loop, wrapped_crop};
    use ndarray::{concatenate, s, Axis};
    use rand::SeedableRng;
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let (_, data) = train::load_training_data(&ds, &TextEncoder::HashNgram { dim: 16 }).unwrap();
    let biped = data.iter().find(|d| d.cond.name == "biped").unwrap();
    let lens: Vec<usize> = biped.clips().iter().map(|c| c.shape()[0]).collect();
    let looped = |n: usize| biped.clips().iter().zip(biped.loops()).filter(|(c, _)| c.shape()[0] == n).map(|(_, &l)| l).collect::<Vec<_>>();
    // walk (119 frames), turning walk (149), run (89, beside the 89-frame idle): whole gait cycles
    assert_eq!((looped(119), looped(149)), (vec![true], vec![true]), "clip lengths {lens:?}");
    assert!(looped(89).contains(&true));
    for clip in biped.clips().iter().filter(|c| c.shape()[0] >= 119) {
        assert!(!is_loop(clip.slice(s![..15, .., ..])), "half a walk cycle does not loop");
    }
    let turning = biped.clips().iter().max_by_key(|c| c.shape()[0]).unwrap();
    let nf = turning.shape()[0];
    assert_eq!(nf, 149);
    let nj = turning.shape()[1];
    let step_lengths = |clip: &ndarray::Array3<f32>| -> Vec<f64> {
        let feats: Vec<f64> = clip.iter().map(|&v| v as f64).collect();
        let p = anytop::motion::recover::positions_from_features(&feats, nj).unwrap();
        (1..clip.shape()[0]).map(|f| (0..nj).map(|j| anytop::math::norm(anytop::math::sub(p[f * nj + j], p[(f - 1) * nj + j]))).sum::<f64>() / nj as f64).collect()
    };
    let mut typical = step_lengths(turning);
    typical.sort_by(f64::total_cmp);
    let typical = typical[typical.len() / 2];
    let start = nf - 10;
    let crop = wrapped_crop(turning.view(), &biped.cond.parents, start, 40);
    assert_eq!(crop.slice(s![..10, .., ..]), turning.slice(s![start.., .., ..]));
    let seam = step_lengths(&crop)[9];
    assert!(seam <= 2.0 * typical, "seam step {seam} vs typical {typical}");
    let joined = concatenate(Axis(0), &[turning.slice(s![start.., .., ..]), turning.slice(s![..30, .., ..])]).unwrap();
    let jump = step_lengths(&joined)[9];
    assert!(jump > 5.0 * typical, "joined without the turn: {jump} vs typical {typical}");
    // drawn crops: full length from looping clips, from any start, only with wrap_loops
    let draws = |wrap_loops: bool| {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        (0..300)
            .map(|_| {
                train::draw(
                    &data,
                    train::Crops { frames: 140, positions: train::FramePositions::Crop, wrap_loops, clips: train::ClipSampling::Uniform, chain: false },
                    false,
                    &mut rng,
                )
                .unwrap()
            })
            .collect::<Vec<_>>()
    };
    let wrapped = draws(true);
    assert!(wrapped.iter().filter(|d| d.sample.name == "biped" && d.sample.motion.shape()[0] < 140).count() <= wrapped.iter().filter(|d| d.sample.name == "biped").count() / 3);
    assert!(wrapped.iter().any(|d| d.len == 140 && d.start + 140 > 149));
    assert!(draws(false).iter().all(|d| d.start + d.len <= 149 && d.len <= 140));
    // chained crops: a looping clip runs on into further clips, so 100-frame crops reach past the shorter
    // clips and sit anywhere in the sampled window, at their frames in the sequence
    let window = anytop::sample::WINDOW_FRAMES;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
    let crops = train::Crops { frames: 100, positions: train::FramePositions::Crop, wrap_loops: false, clips: train::ClipSampling::Uniform, chain: true };
    let chained: Vec<_> = (0..300).map(|_| train::draw(&data, crops, false, &mut rng).unwrap()).filter(|d| d.sample.name == "biped").collect();
    assert!(chained.iter().all(|d| d.position == d.start && d.start + 100 <= window.max(100)));
    assert!(chained.iter().filter(|d| d.len == 100).count() >= chained.len() * 2 / 3, "most crops are full");
    assert!(chained.iter().any(|d| d.len == 100 && d.start > 0), "crops start after the first clip's frame 0");
}

/// Where the training crops sit on the positional encoding's frame axis: `crop` (the reference, the
/// default) gives a crop its frames in the clip, `random` spreads every crop over the window `sample`
/// generates, so that a clip shorter than the crop is not seen at its first positions only. A run written
/// before the choice existed reads as `crop`, and `--resume --frame-positions` switches a run.
#[test]
fn frame_positions_of_the_crops() {
    use anytop::train::FramePositions;
    use rand::SeedableRng;
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let (_, data) = train::load_training_data(&ds, &TextEncoder::HashNgram { dim: 16 }).unwrap();
    let window = anytop::sample::WINDOW_FRAMES;
    // crops of 100 frames: the 89-frame clips are shorter than the crop and always start at frame 0
    let draws = |p: FramePositions| {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        (0..400)
            .map(|_| train::draw(&data, train::Crops { frames: 100, positions: p, wrap_loops: false, clips: train::ClipSampling::Uniform, chain: false }, false, &mut rng).unwrap())
            .collect::<Vec<_>>()
    };
    let crop = draws(FramePositions::Crop);
    assert!(crop.iter().all(|d| d.position == d.start));
    assert!(crop.iter().filter(|d| d.len == 89).all(|d| d.position == 0));
    let random = draws(FramePositions::Random);
    assert!(random.iter().all(|d| d.position + d.len <= window), "every crop lies inside the sampled window");
    let short: std::collections::BTreeSet<usize> = random.iter().filter(|d| d.len == 89).map(|d| d.position).collect();
    assert!(short.len() >= 10 && *short.last().unwrap() > 20, "short clips spread over the window: {short:?}");
    // the batch carries the positions to the model
    let batch = train::collate(&random[..4], 100, 5, &Device::Cpu).unwrap();
    assert_eq!(batch.cond.crop_start, random[..4].iter().map(|d| d.position).collect::<Vec<_>>());

    // presets default to crop, recorded in the run; an older run's config (no such field) reads as crop
    assert_eq!(train::preset("cpu-small", 16).unwrap().1.frame_positions, FramePositions::Crop);
    let run = tmp.path().join("run");
    let mut o = opts(&ds, &run, "tiny", 3);
    o.frame_positions = Some(FramePositions::Random);
    train::train(&o).unwrap();
    let cfg_path = run.join("config.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&cfg_path).unwrap()).unwrap();
    assert_eq!(v["train"]["frame_positions"], "random");
    v["train"].as_object_mut().unwrap().remove("frame_positions");
    std::fs::write(&cfg_path, serde_json::to_string(&v).unwrap()).unwrap();
    assert_eq!(train::RunConfig::read(&run).unwrap().train.frame_positions, FramePositions::Crop);
    // --resume --frame-positions random switches the run and records it
    let mut o = opts(&ds, &run, "tiny", 5);
    o.resume = true;
    o.frame_positions = Some(FramePositions::Random);
    assert_eq!(train::train(&o).unwrap().step, 5);
    assert_eq!(train::RunConfig::read(&run).unwrap().train.frame_positions, FramePositions::Random);
}

/// `--clip-sampling`: the balanced sampler keeps every skeleton equally likely and picks its clip uniformly
/// (the reference), in proportion to the clip's frames or to their square root; the choice is recorded in the
/// run (absent, as in older runs, it reads as uniform) and `--resume --clip-sampling` switches a run.
#[test]
fn clip_sampling_weights_clips_by_their_frames() {
    use anytop::train::ClipSampling;
    use rand::SeedableRng;
    /// Largest allowed difference between a drawn share and its expectation (24,000 draws over 3
    /// skeletons: a clip share's s.d. is ~0.004).
    const TOL: f64 = 0.015;
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let (_, data) = train::load_training_data(&ds, &TextEncoder::HashNgram { dim: 16 }).unwrap();
    let n = 24_000;
    // crops longer than every clip: each draw is a whole clip, found again by its frames
    let shares = |clips: ClipSampling| {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut count: Vec<Vec<usize>> = data.iter().map(|s| vec![0; s.clips().len()]).collect();
        for _ in 0..n {
            let d = train::draw(&data, train::Crops { frames: 100_000, positions: train::FramePositions::Crop, wrap_loops: false, clips, chain: false }, false, &mut rng).unwrap();
            let si = data.iter().position(|s| s.cond.name == d.sample.name).unwrap();
            let ci = data[si].clips().iter().position(|c| *c == d.sample.motion).unwrap();
            count[si][ci] += 1;
        }
        count
    };
    let lengths: Vec<Vec<usize>> = data.iter().map(|s| s.clips().iter().map(|c| c.shape()[0]).collect()).collect();
    let weighted = |w: fn(usize) -> f64| -> Vec<Vec<f64>> { lengths.iter().map(|l| l.iter().map(|&f| w(f) / l.iter().map(|&g| w(g)).sum::<f64>()).collect()).collect() };
    let modes = [(ClipSampling::Uniform, weighted(|_| 1.0)), (ClipSampling::Frames, weighted(|f| f as f64)), (ClipSampling::SqrtFrames, weighted(|f| (f as f64).sqrt()))];
    // every two modes' expected shares must differ by more than twice the tolerance somewhere, or the check
    // could not tell them apart
    for (i, (a, ea)) in modes.iter().enumerate() {
        for (b, eb) in &modes[i + 1..] {
            let gap = ea.iter().flatten().zip(eb.iter().flatten()).map(|(u, f)| (u - f).abs()).fold(0.0, f64::max);
            assert!(gap > 2.0 * TOL, "the generated corpus's clip lengths {lengths:?} give {a:?} and {b:?} shares too alike to tell apart ({gap:.3})");
        }
    }
    for (mode, expected) in &modes {
        let count = shares(*mode);
        for (si, (c, e)) in count.iter().zip(expected).enumerate() {
            let drawn: usize = c.iter().sum();
            let sk_share = drawn as f64 / n as f64;
            assert!((sk_share - 1.0 / data.len() as f64).abs() < TOL, "{mode:?}: skeleton {si} drawn {sk_share}");
            for (ci, (&k, &p)) in c.iter().zip(e).enumerate() {
                let share = k as f64 / drawn as f64;
                assert!((share - p).abs() < TOL, "{mode:?}: skeleton {si} clip {ci} ({} frames): share {share:.3}, expected {p:.3}", lengths[si][ci]);
            }
        }
    }

    assert_eq!(train::preset("cpu-small", 16).unwrap().1.clip_sampling, ClipSampling::Uniform);
    let run = tmp.path().join("run");
    train::train(&opts(&ds, &run, "tiny", 2)).unwrap();
    let text = std::fs::read_to_string(run.join("config.json")).unwrap();
    assert!(!text.contains("clip_sampling"), "a uniform run's record is as before the option");
    assert_eq!(train::RunConfig::read(&run).unwrap().train.clip_sampling, ClipSampling::Uniform);
    // a new --steps target alone leaves the record as it was
    train::train(&TrainOptions { resume: true, ..opts(&ds, &run, "tiny", 3) }).unwrap();
    assert_eq!(std::fs::read_to_string(run.join("config.json")).unwrap(), text);
    let resumed = train::train(&TrainOptions { resume: true, clip_sampling: Some(ClipSampling::Frames), ..opts(&ds, &run, "tiny", 4) }).unwrap();
    assert_eq!(resumed.step, 4);
    assert_eq!(train::RunConfig::read(&run).unwrap().train.clip_sampling, ClipSampling::Frames);
    train::train(&TrainOptions { resume: true, clip_sampling: Some(ClipSampling::SqrtFrames), ..opts(&ds, &run, "tiny", 5) }).unwrap();
    assert!(std::fs::read_to_string(run.join("config.json")).unwrap().contains("\"sqrt-frames\""), "the record names the mode as the flag does");
    assert_eq!(train::RunConfig::read(&run).unwrap().train.clip_sampling, ClipSampling::SqrtFrames);
}

/// `--dropout` reaches the network and the run's record: a new run keeps the probability it was given;
/// resuming with the run's own probability (0.1, the preset's) repeats the step bit for bit, with 0 the
/// step's loss differs (nothing is dropped) and the run records the change; out-of-range values are refused
/// with an error naming the option.
#[test]
fn dropout_option_is_recorded_and_reaches_the_network() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let fresh = tmp.path().join("fresh");
    train::train(&TrainOptions { dropout: Some(0.0), ..opts(&ds, &fresh, "tiny", 2) }).unwrap();
    assert_eq!(train::RunConfig::read(&fresh).unwrap().model.dropout, 0.0);
    let base = tmp.path().join("base");
    train::train(&opts(&ds, &base, "tiny", 3)).unwrap();
    assert_eq!(train::RunConfig::read(&base).unwrap().model.dropout, 0.1);
    // every preset keeps the reference's 0.1 (0 loses the unseen rigs, docs/deviations.md)
    for preset in ["cpu-small", "cpu-medium", "paper", "tiny"] {
        assert_eq!(train::preset(preset, 16).unwrap().0.dropout, 0.1, "{preset}");
    }
    let (same, off, plain) = (tmp.path().join("same"), tmp.path().join("off"), tmp.path().join("plain"));
    for d in [&same, &off, &plain] {
        common::copy_dir(&base, d);
    }
    let resume = |run: &Path, dropout: Option<f32>| train::train(&TrainOptions { resume: true, dropout, ..opts(&ds, run, "tiny", 4) }).unwrap();
    let (p, s, o) = (resume(&plain, None), resume(&same, Some(0.1)), resume(&off, Some(0.0)));
    assert_eq!(p.last_loss, s.last_loss, "the run's own dropout changed the step");
    assert_ne!(p.last_loss, o.last_loss, "dropout 0 did not reach the network");
    assert_eq!(train::RunConfig::read(&off).unwrap().model.dropout, 0.0);
    assert_eq!(train::RunConfig::read(&plain).unwrap().model.dropout, 0.1);
    for bad in [1.0, -0.1, f32::NAN] {
        let e = train::train(&TrainOptions { dropout: Some(bad), ..opts(&ds, &tmp.path().join("bad"), "tiny", 1) }).unwrap_err().to_string();
        assert!(e.contains("--dropout"), "{bad}: {e}");
    }
}

/// `--no-augment` reaches the batches and the run's record: without it about two draws in three are
/// augmented (none / remove / add, uniformly, as the reference), with it none is; a resumed run trains on
/// from it (its next step's loss differs from the run resumed as it was) and keeps it until `--augment`.
#[test]
fn augment_option_is_recorded_and_reaches_the_batches() {
    use rand::SeedableRng;
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let (_, data) = train::load_training_data(&ds, &TextEncoder::HashNgram { dim: 16 }).unwrap();
    let crops = train::Crops { frames: 40, positions: train::FramePositions::Crop, wrap_loops: false, clips: train::ClipSampling::Uniform, chain: false };
    let augmented = |on: bool| {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        (0..300).filter(|_| train::draw(&data, crops, on, &mut rng).unwrap().stored_topology.is_none()).count()
    };
    assert_eq!(augmented(false), 0);
    let on = augmented(true);
    assert!((150..250).contains(&on), "{on} of 300 draws augmented");

    let base = tmp.path().join("base");
    train::train(&opts(&ds, &base, "tiny", 3)).unwrap();
    assert!(train::RunConfig::read(&base).unwrap().train.augment);
    let (plain, off) = (tmp.path().join("plain"), tmp.path().join("off"));
    common::copy_dir(&base, &plain);
    common::copy_dir(&base, &off);
    let resume = |run: &Path, augment: Option<bool>, steps: u64| train::train(&TrainOptions { resume: true, augment, ..opts(&ds, run, "tiny", steps) }).unwrap();
    let (p, o) = (resume(&plain, None, 4), resume(&off, Some(false), 4));
    assert_ne!(p.last_loss, o.last_loss, "--no-augment did not change the batch");
    assert!(train::RunConfig::read(&plain).unwrap().train.augment);
    assert!(!train::RunConfig::read(&off).unwrap().train.augment);
    resume(&off, None, 5);
    assert!(!train::RunConfig::read(&off).unwrap().train.augment, "a plain resume turned augmentation back on");
    resume(&off, Some(true), 6);
    assert!(train::RunConfig::read(&off).unwrap().train.augment);
    let fresh = tmp.path().join("fresh");
    train::train(&TrainOptions { augment: Some(false), ..opts(&ds, &fresh, "tiny", 1) }).unwrap();
    assert!(!train::RunConfig::read(&fresh).unwrap().train.augment);
}

/// `--resume --temporal-relative-bias` turns the temporal relative biases on for a run that has none: they
/// start at zero, so the next step's loss and every other weight after it are those of the run resumed
/// without them (bit for bit: the fast path is deterministic); the biases then train, and the run records
/// the switch.
#[test]
fn resume_turns_on_the_temporal_relative_bias() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let (plain, with) = (tmp.path().join("plain"), tmp.path().join("with"));
    train::train(&opts(&ds, &plain, "tiny", 3)).unwrap();
    common::copy_dir(&plain, &with);
    let resume = |run: &Path, bias: bool| {
        let mut o = opts(&ds, run, "tiny", 4);
        o.resume = true;
        o.temporal_relative_bias = bias;
        train::train(&o).unwrap()
    };
    let (a, b) = (resume(&plain, false), resume(&with, true));
    assert_eq!(a.step, 4);
    assert_eq!(a.last_loss, b.last_loss, "zero biases change the loss");
    assert!(!train::RunConfig::read(&plain).unwrap().model.temporal_relative_bias);
    assert!(train::RunConfig::read(&with).unwrap().model.temporal_relative_bias);
    let load = |run: &Path| anytop::candle_core::safetensors::load(run.join("model.safetensors"), &Device::Cpu).unwrap();
    let (wa, wb) = (load(&plain), load(&with));
    let rel: Vec<&String> = wb.keys().filter(|k| k.ends_with(anytop::model::RELATIVE_BIAS)).collect();
    assert_eq!(rel.len(), train::preset("tiny", 32).unwrap().0.num_layers);
    for k in &rel {
        let v: Vec<f32> = wb[*k].flatten_all().unwrap().to_vec1().unwrap();
        assert!(v.iter().any(|x| *x != 0.0), "{k} did not train");
    }
    assert_eq!(wa.len() + rel.len(), wb.len());
    for (k, t) in &wa {
        let (x, y): (Vec<f32>, Vec<f32>) = (t.flatten_all().unwrap().to_vec1().unwrap(), wb[k].flatten_all().unwrap().to_vec1().unwrap());
        assert!(x == y, "{k} differs between the runs");
    }
    // the run goes on with them (its checkpoint now has them)
    let mut o = opts(&ds, &with, "tiny", 5);
    o.resume = true;
    assert_eq!(train::train(&o).unwrap().step, 5);
}

/// Self-conditioning: `--resume --self-condition` turns it on for a run that has none (its maps start at
/// zero, so the next step's loss is the run's without it, bit for bit) on either engine: a step that feeds
/// zeros leaves the maps at zero, a step that feeds the network's own estimate trains them; the run records
/// the switch. A new self-conditioned run samples alike on both engines (the previous step's estimate fed
/// on each), and the estimate changes the samples (the same weights read as a model without it).
#[test]
fn self_conditioning_resumes_trains_and_samples() {
    use anytop::sample::{generate, resolve_target, SampleOptions};
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    // the steps whose coin feeds the own estimate, as the run draws them
    let (_, data) = train::load_training_data(&ds, &TextEncoder::HashNgram { dim: 32 }).unwrap();
    let (mcfg, tcfg) = train::preset("tiny", 32).unwrap();
    let tcfg = train::TrainConfig { seed: 3, ..tcfg };
    let diff = anytop::diffusion::Diffusion::cosine(tcfg.diffusion_steps);
    let own_estimate = |step: u64| train::self_conditioned_step(train::step_inputs(&data, &tcfg, &mcfg, &diff, step, &Device::Cpu).unwrap().3);
    let zeros_step = (2..64).find(|&s| !own_estimate(s)).unwrap();
    let own_step = (2..64).find(|&s| own_estimate(s)).unwrap();
    let maps = |run: &Path| -> Vec<f32> {
        let w = anytop::candle_core::safetensors::load(run.join("model.safetensors"), &Device::Cpu).unwrap();
        let names: Vec<&String> = w.keys().filter(|k| k.contains(anytop::model::SELF_COND)).collect();
        assert_eq!(names.len(), 2, "{names:?}");
        names.iter().flat_map(|k| w[*k].flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect()
    };
    for engine in [anytop::model::Engine::Fast, anytop::model::Engine::Candle] {
        for (step, trains) in [(zeros_step, false), (own_step, true)] {
            let (plain, with) = (tmp.path().join(format!("plain-{engine:?}-{step}")), tmp.path().join(format!("with-{engine:?}-{step}")));
            train::train(&TrainOptions { engine, ..opts(&ds, &plain, "tiny", step) }).unwrap();
            common::copy_dir(&plain, &with);
            let resume = |run: &Path, on: bool| train::train(&TrainOptions { engine, resume: true, self_condition: on, ..opts(&ds, run, "tiny", step + 1) }).unwrap();
            let (a, b) = (resume(&plain, false), resume(&with, true));
            assert_eq!(a.last_loss, b.last_loss, "{engine:?}, step {step}: zero self-conditioning maps change the loss");
            assert!(!train::RunConfig::read(&plain).unwrap().model.self_condition);
            assert!(train::RunConfig::read(&with).unwrap().model.self_condition);
            let trained = maps(&with).iter().any(|x| *x != 0.0);
            assert_eq!(trained, trains, "{engine:?}, step {step}: the maps trained: {trained}");
        }
    }

    let fresh = tmp.path().join("fresh");
    train::train(&TrainOptions { self_condition: true, ..opts(&ds, &fresh, "tiny", 6) }).unwrap();
    let without = tmp.path().join("without");
    common::copy_dir(&fresh, &without);
    let cfg = std::fs::read_to_string(without.join("config.json")).unwrap();
    assert!(cfg.contains("\"self_condition\": true"), "{cfg}");
    std::fs::write(without.join("config.json"), cfg.replace("\"self_condition\": true", "\"self_condition\": false")).unwrap();
    let g = two_short_ddim_samples();
    let run = |dir: &Path, engine: anytop::model::Engine| -> Vec<f32> {
        let ck = anytop::inference::Checkpoint::load_with(dir, &Device::Cpu, engine).unwrap();
        let name = ck.config.skeletons[0].clone();
        let target = resolve_target(&ck, &SampleOptions::new(dir, name.as_str(), tmp.path().join("unused"))).unwrap();
        generate(&ck, &target, &g, &Device::Cpu).unwrap().iter().flat_map(|c| c.iter().copied()).collect()
    };
    let max_diff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    let scale = |a: &[f32]| a.iter().fold(0f32, |m, x| m.max(x.abs()));
    let (fast, candle) = (run(&fresh, anytop::model::Engine::Fast), run(&fresh, anytop::model::Engine::Candle));
    assert!(max_diff(&fast, &candle) < 1e-3 * scale(&fast).max(1.0), "the engines disagree: {}", max_diff(&fast, &candle));
    let ignored = run(&without, anytop::model::Engine::Fast);
    assert!(max_diff(&fast, &ignored) > 1e-3 * scale(&fast), "the previous estimate does not reach the samples");
}

/// A tensor whose optimizer moments start on a resume (the temporal relative bias turned on at step 5,000)
/// gets Adam's bias correction for its own step count, as a fresh Adam: its first update is at most the
/// learning rate per weight (with the run's count it was ~3.2x), for either engine; the start is saved, so a
/// later resume keeps counting from it.
#[test]
fn late_moments_count_their_own_steps() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let lr = train::preset("tiny", 32).unwrap().1.lr as f32;
    for engine in [anytop::model::Engine::Fast, anytop::model::Engine::Candle] {
        let run = tmp.path().join(format!("{engine:?}"));
        train::train(&TrainOptions { engine, ..opts(&ds, &run, "tiny", 3) }).unwrap();
        // as if the run had gone on to step 5,000 (Adam's bias correction has faded by then)
        let state = std::fs::read_to_string(run.join("state.json")).unwrap().replace("\"step\": 3", "\"step\": 5000");
        std::fs::write(run.join("state.json"), state).unwrap();
        let mut opt = anytop::candle_core::safetensors::load(run.join("optimizer.safetensors"), &Device::Cpu).unwrap();
        opt.insert("step".into(), anytop::candle_core::Tensor::new(&[5000u32], &Device::Cpu).unwrap());
        anytop::candle_core::safetensors::save(&opt, run.join("optimizer.safetensors")).unwrap();
        let resume = |steps: u64| {
            let o = TrainOptions { engine, resume: true, temporal_relative_bias: true, ..opts(&ds, &run, "tiny", steps) };
            train::train(&o).unwrap()
        };
        resume(5001);
        let load = |f: &str| anytop::candle_core::safetensors::load(run.join(f), &Device::Cpu).unwrap();
        let (w, opt) = (load("model.safetensors"), load("optimizer.safetensors"));
        let mut largest = 0f32;
        for (k, t) in w.iter().filter(|(k, _)| k.ends_with(anytop::model::RELATIVE_BIAS)) {
            let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
            largest = v.iter().fold(largest, |m, x| m.max(x.abs()));
            let t0: Vec<u32> = opt[&format!("t0.{k}")].to_vec1().unwrap();
            assert_eq!(t0, vec![5000], "{engine:?}: {k}'s start step");
        }
        assert!(largest <= 1.001 * lr && largest > 0.5 * lr, "{engine:?}: the biases' first update reached {largest} (lr {lr})");
        // a later resume keeps the start; tensors that started with the run have none
        resume(5002);
        let opt = load("optimizer.safetensors");
        assert!(opt.keys().filter(|k| k.starts_with("t0.")).all(|k| k.ends_with(anytop::model::RELATIVE_BIAS)));
        assert_eq!(opt.keys().filter(|k| k.starts_with("t0.")).count(), train::preset("tiny", 32).unwrap().0.num_layers, "{engine:?}");
        for (k, t) in opt.iter().filter(|(k, _)| k.starts_with("t0.")) {
            assert_eq!(t.to_vec1::<u32>().unwrap(), vec![5000], "{engine:?}: {k} after a second resume");
        }
        // a damaged start step is refused, naming the file and the tensor
        let mut bad = opt.clone();
        let key = bad.keys().find(|k| k.starts_with("t0.")).unwrap().clone();
        bad.insert(key.clone(), anytop::candle_core::Tensor::new(&[1u32, 2], &Device::Cpu).unwrap());
        anytop::candle_core::safetensors::save(&bad, run.join("optimizer.safetensors")).unwrap();
        let Err(e) = train::train(&TrainOptions { engine, resume: true, ..opts(&ds, &run, "tiny", 5003) }) else { panic!("{engine:?}: a damaged start step was accepted") };
        let e = e.to_string();
        assert!(e.contains("optimizer.safetensors") && e.contains(&key), "{engine:?}: {e}");
    }
}

/// `--x0-skip` is chosen when a run starts: the run records it, resumes with it (with or without the flag),
/// and a run without it refuses it on `--resume`, naming the run's config.
#[test]
fn the_input_skip_is_fixed_for_a_run() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let (plain, skip) = (tmp.path().join("plain"), tmp.path().join("skip"));
    train::train(&opts(&ds, &plain, "tiny", 2)).unwrap();
    train::train(&TrainOptions { x0_skip: true, ..opts(&ds, &skip, "tiny", 2) }).unwrap();
    assert_eq!(train::RunConfig::read(&plain).unwrap().model.x0_skip_schedule, None);
    assert_eq!(train::RunConfig::read(&skip).unwrap().model.x0_skip_schedule, Some(100));
    for flag in [false, true] {
        let r = train::train(&TrainOptions { resume: true, x0_skip: flag, ..opts(&ds, &skip, "tiny", 3 + flag as u64) }).unwrap();
        assert_eq!(r.step, 3 + flag as u64);
    }
    let e = train::train(&TrainOptions { resume: true, x0_skip: true, ..opts(&ds, &plain, "tiny", 3) }).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("--x0-skip"), "{e}");
}

/// `--root-std own` divides the root's height and heading by their own spread: a run records it, writes its
/// skeletons' std in those units (3x the stored root groups, every other channel as stored), normalises the
/// root height of its data to unit spread (the reference's pooled std leaves it at 3), gives a rig from a BVH
/// the same units, and refuses another choice on `--resume`.
#[test]
fn the_root_std_is_fixed_for_a_run_and_reaches_every_use() {
    use anytop::train::RootStd;
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let (plain, own) = (tmp.path().join("plain"), tmp.path().join("own"));
    train::train(&opts(&ds, &plain, "tiny", 2)).unwrap();
    train::train(&TrainOptions { root_std: Some(RootStd::Own), ..opts(&ds, &own, "tiny", 2) }).unwrap();
    assert_eq!(train::RunConfig::read(&plain).unwrap().train.root_std, RootStd::Pooled);
    assert_eq!(train::RunConfig::read(&own).unwrap().train.root_std, RootStd::Own);
    assert!(!std::fs::read_to_string(plain.join("config.json")).unwrap().contains("root_std"));
    let data = anytop::dataset::Dataset::load(&ds).unwrap();
    let mut checked = 0;
    for (cond, clips) in data.skeletons.iter().zip(&data.motions) {
        let run_std = |run: &Path| anytop::io::read_npy_f32(&run.join("skeletons").join(&cond.name).join("std.npy")).unwrap();
        let (p, o) = (run_std(&plain), run_std(&own));
        for ((idx, &stored), (&pv, &ov)) in cond.std.indexed_iter().zip(p.iter().zip(o.iter())) {
            let factor = if idx.0 == 0 && idx.1 < 9 { 3.0 } else { 1.0 };
            assert_eq!(pv, stored, "{} {idx:?}", cond.name);
            assert!((ov - factor * stored).abs() <= 1e-6 * ov.abs(), "{} {idx:?}: {ov} vs {factor} x {stored}", cond.name);
        }
        // the spread of the normalised root height: 3 pooled, 1 with its own std
        let h: Vec<f64> = clips.iter().flat_map(|c| c.slice(ndarray::s![.., 0, 1]).to_vec()).map(|v| v as f64).collect();
        let mean = h.iter().sum::<f64>() / h.len() as f64;
        let sd = (h.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / h.len() as f64).sqrt();
        if sd > 1e-4 {
            let spread = |s: f32| sd / (s as f64 + 1e-6);
            assert!((spread(cond.std[[0, 1]]) - 3.0).abs() < 1e-2 && (spread(o[[0, 1]]) - 1.0).abs() < 1e-2, "{}: {sd}", cond.name);
            checked += 1;
        }
    }
    assert!(checked > 0, "no skeleton whose root height moves");
    // a rig given as a BVH gets the run's units too
    let bvh = first_bvh(tmp.path());
    let spec = anytop::inference::SkeletonSpec { skeleton: bvh.display().to_string(), ..Default::default() };
    let resolve = |run: &Path| anytop::inference::resolve_skeleton(&anytop::inference::Checkpoint::load(run, &Device::Cpu).unwrap(), &spec).unwrap().0.cond.std;
    let (p, o) = (resolve(&plain), resolve(&own));
    for ((idx, &pv), &ov) in p.indexed_iter().zip(o.iter()) {
        let factor = if idx.0 == 0 && idx.1 < 9 { 3.0 } else { 1.0 };
        assert!((ov - factor * pv).abs() <= 1e-6 * ov.abs().max(1e-6), "{} {idx:?}: {ov} vs {factor} x {pv}", bvh.display());
    }
    // and `sample` writes that rig's conditions beside its clips in the stored units, whatever the model's
    let written = |run: &Path| {
        let out = tmp.path().join(format!("s-{}", run.file_name().unwrap().to_string_lossy()));
        let so = anytop::sample::SampleOptions {
            frames: 20,
            num: 1,
            seed: 1,
            steps: Some(2),
            sampler: anytop::diffusion::Sampler::Ddim { eta: 0.0 },
            clean_feet: false,
            ..anytop::sample::SampleOptions::new(run, bvh.display().to_string(), &out)
        };
        anytop::sample::sample(&so).unwrap();
        let dir = std::fs::read_dir(out.join("skeletons")).unwrap().next().unwrap().unwrap().path();
        anytop::io::read_npy_f32(&dir.join("std.npy")).unwrap()
    };
    let (wp, wo) = (written(&plain), written(&own));
    assert_eq!(wp.iter().copied().collect::<Vec<f32>>(), p.iter().copied().collect::<Vec<f32>>());
    assert!(wp.iter().zip(wo.iter()).all(|(a, b)| (a - b).abs() <= 1e-6 * a.abs().max(1e-6)));
    // fixed for the run: the same choice (or none) resumes, another is refused naming the run's config
    train::train(&TrainOptions { resume: true, ..opts(&ds, &own, "tiny", 3) }).unwrap();
    train::train(&TrainOptions { resume: true, root_std: Some(RootStd::Own), ..opts(&ds, &own, "tiny", 4) }).unwrap();
    let e = train::train(&TrainOptions { resume: true, root_std: Some(RootStd::Pooled), ..opts(&ds, &own, "tiny", 5) }).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("--root-std own"), "{e}");
}

#[test]
fn autoguidance_steps_from_the_weak_model_towards_the_strong_one() {
    use anytop::sample::{generate, resolve_target, Generation, Guidance, SampleOptions};
    use std::sync::Arc;
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let (strong, weak, other) = (tmp.path().join("strong"), tmp.path().join("weak"), tmp.path().join("other"));
    train::train(&opts(&ds, &strong, "tiny", 6)).unwrap();
    train::train(&TrainOptions { seed: Some(4), ..opts(&ds, &weak, "tiny", 2) }).unwrap();
    train::train(&TrainOptions { root_std: Some(train::RootStd::Own), ..opts(&ds, &other, "tiny", 2) }).unwrap();
    let load = |run: &Path| Arc::new(anytop::inference::Checkpoint::load(run, &Device::Cpu).unwrap());
    let (s, w) = (load(&strong), load(&weak));
    let name = s.config.skeletons[0].clone();
    let target = resolve_target(&s, &SampleOptions::new(&strong, name.as_str(), tmp.path().join("unused"))).unwrap();
    let g = two_short_ddim_samples();
    let run = |ck: &anytop::inference::Checkpoint, guide: Option<(Arc<anytop::inference::Checkpoint>, f32)>| -> Vec<f32> {
        let g = Generation { guide: guide.map(|(model, weight)| Guidance { model, weight }), ..g.clone() };
        generate(ck, &target, &g, &Device::Cpu).unwrap().iter().flat_map(|c| c.iter().copied()).collect()
    };
    let (alone, weak_alone) = (run(&s, None), run(&w, None));
    let max_diff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(max_diff(&alone, &weak_alone) > 1e-3, "the two models should differ");
    // weight 1 is the strong model alone, weight 0 the weak one, anything else neither
    assert!(max_diff(&run(&s, Some((w.clone(), 1.0))), &alone) < 1e-4);
    assert_eq!(run(&s, Some((w.clone(), 0.0))), weak_alone);
    let guided = run(&s, Some((w.clone(), 2.5)));
    assert!(guided.iter().all(|v| v.is_finite()));
    assert!(max_diff(&guided, &alone) > 1e-3 && max_diff(&guided, &weak_alone) > 1e-3);
    // an absurd weight is refused before anything is loaded, naming the option
    for bad in [f32::NAN, -1.0, 100.0] {
        let e = SampleOptions { guide: Some((weak.clone(), bad)), ..SampleOptions::new(&strong, name.as_str(), tmp.path().join("unused")) }.validate().unwrap_err().to_string();
        assert!(e.contains("--guide-weight"), "{bad}: {e}");
    }
    // a guide in other units is refused, naming its config
    let g2 = Generation { guide: Some(Guidance { model: load(&other), weight: 2.0 }), ..g.clone() };
    let e = generate(&s, &target, &g2, &Device::Cpu).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("--root-std"), "{e}");

    // inpaint takes the same guide: weight 1 is the model alone, 2.5 another in-between; a bad weight is
    // refused, naming the option
    let clip = first_bvh(tmp.path());
    let inpaint = |guide: Option<(PathBuf, f32)>, out: &str| {
        let req = anytop::inpaint::InpaintRequest {
            model: strong.clone(),
            inputs: vec![clip.clone()],
            skeleton: Default::default(),
            mode: anytop::inpaint::Mode::Inbetween { keep_prefix: 0.25, keep_suffix: 0.75, ease_frames: 0, anchor_end: false },
            num: 1,
            seed: 3,
            steps: Some(5),
            sampler: anytop::diffusion::Sampler::Ddim { eta: 0.0 },
            spacing: Default::default(),
            out: tmp.path().join(out),
            progress: anytop::progress::Progress::none(),
            device: Device::Cpu,
            inference: Default::default(),
            guide,
        };
        anytop::inpaint::run(&req).map(|r| {
            let files = r.files;
            let npy = files.iter().find(|p| p.extension().is_some_and(|e| e == "npy")).unwrap();
            anytop::io::read_npy_f32(npy).unwrap().iter().copied().collect::<Vec<f32>>()
        })
    };
    let edit = inpaint(None, "edit").unwrap();
    assert!(max_diff(&inpaint(Some((weak.clone(), 1.0)), "edit1").unwrap(), &edit) < 1e-3);
    assert!(max_diff(&inpaint(Some((weak.clone(), 2.5)), "edit2").unwrap(), &edit) > 1e-3);
    let e = inpaint(Some((weak.clone(), f32::NAN)), "edit3").unwrap_err().to_string();
    assert!(e.contains("--guide-weight") && !tmp.path().join("edit3").exists(), "{e}");
}

/// `--batch-size` with `--resume` continues the run with that batch (it was once ignored there) and the
/// run's record says so; without it the run keeps its own.
#[test]
fn resume_takes_a_new_batch_size() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let base = tmp.path().join("base");
    train::train(&opts(&ds, &base, "tiny", 2)).unwrap();
    let preset_batch = train::RunConfig::read(&base).unwrap().train.batch_size;
    let (plain, wider) = (tmp.path().join("plain"), tmp.path().join("wider"));
    common::copy_dir(&base, &plain);
    common::copy_dir(&base, &wider);
    let p = train::train(&TrainOptions { resume: true, ..opts(&ds, &plain, "tiny", 3) }).unwrap();
    let w = train::train(&TrainOptions { resume: true, batch_size: Some(preset_batch * 2), ..opts(&ds, &wider, "tiny", 3) }).unwrap();
    assert_eq!(train::RunConfig::read(&plain).unwrap().train.batch_size, preset_batch);
    assert_eq!(train::RunConfig::read(&wider).unwrap().train.batch_size, preset_batch * 2);
    assert_ne!(p.last_loss, w.last_loss, "the new batch size did not reach the step");
}

/// A rig given as one clip borrows the statistics of a training rig with its joint names and nearly its rest
/// pose (its own clip has a fraction of their spread); a joint without a namesake keeps its own mean, and a
/// rig of other proportions keeps its own statistics with the hint that a folder of its clips gives better ones.
#[test]
fn one_clip_rigs_borrow_the_statistics_of_a_training_rig_like_them() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let run = tmp.path().join("run");
    train::train(&opts(&ds, &run, "tiny", 2)).unwrap();
    let ck = anytop::inference::Checkpoint::load(&run, &Device::Cpu).unwrap();
    let (biped, _) = ck.skeleton("biped").unwrap();
    let walk = std::fs::read_to_string(tmp.path().join("bvh").join("biped__Walk.bvh")).unwrap();
    let resolve = |name: &str, text: &str| {
        let p = tmp.path().join(name);
        std::fs::write(&p, text).unwrap();
        let spec = anytop::inference::SkeletonSpec { skeleton: p.display().to_string(), ..Default::default() };
        anytop::inference::resolve_skeleton(&ck, &spec).unwrap().0
    };
    // the same rig: every joint matches, the training statistics come back whole
    let same = resolve("mine__Walk.bvh", &walk);
    assert!(same.stats_source.contains("borrowed from biped"), "{}", same.stats_source);
    assert_eq!((&same.cond.mean, &same.cond.std), (&biped.mean, &biped.std));
    assert!(same.warnings.iter().all(|w| !w.contains("one clip")), "{:?}", same.warnings);
    // one joint renamed: it keeps its own mean (the clip's), the others are borrowed
    let renamed = resolve("paw__Walk.bvh", &walk.replace("JOINT LeftHand", "JOINT LeftPaw"));
    let mut po = anytop::dataset::PreprocessOptions::new(vec![], tmp.path().join("unused"));
    (po.d_max, po.bind_rest, po.allow_no_motion) = (ck.config.model.d_max, true, true);
    let own = anytop::dataset::preprocess::process_files("paw", &[tmp.path().join("paw__Walk.bvh")], &po).unwrap().cond;
    let paw = renamed.cond.joint_names.iter().position(|n| n == "LeftPaw").unwrap();
    let hand = biped.joint_names.iter().position(|n| n == "LeftHand").unwrap();
    assert!(renamed.stats_source.contains("borrowed from biped"), "{}", renamed.stats_source);
    assert_eq!(renamed.cond.mean.row(paw), own.mean.row(paw));
    assert_ne!(renamed.cond.mean.row(paw), biped.mean.row(hand));
    assert_eq!(renamed.cond.mean.row(0), biped.mean.row(0));
    // four times as wide and as deep for its height: not this rig's proportions (a rig's size alone is
    // normalised away), its own statistics and the hint
    let scaled: String = walk
        .lines()
        .map(|l| match l.trim_start().strip_prefix("OFFSET ") {
            Some(v) => format!(
                "OFFSET {}",
                v.split_whitespace().enumerate().map(|(i, x)| format!("{}", if i == 1 { 1.0 } else { 4.0 } * x.parse::<f64>().unwrap())).collect::<Vec<_>>().join(" ")
            ),
            None => l.to_string(),
        })
        .collect::<Vec<_>>()
        .join("\n");
    let large = resolve("wide__Walk.bvh", &scaled);
    assert!(large.stats_source.contains("its own motion"), "{}", large.stats_source);
    assert!(large.warnings.iter().any(|w| w.contains("one clip")), "{:?}", large.warnings);
    // the rest pose alone (one frame, no motion): the joints without a namesake keep the training prior
    let (head, motion) = walk.split_once("MOTION").unwrap();
    let first = motion.lines().find(|l| l.trim_start().starts_with(|c: char| c == '-' || c.is_ascii_digit())).unwrap();
    let still = resolve("still__Rest.bvh", &format!("{}MOTION\nFrames: 1\nFrame Time: 0.0333333\n{first}\n", head.replace("JOINT LeftHand", "JOINT LeftPaw")));
    assert!(still.stats_source.contains("borrowed from biped") && still.stats_source.contains("no motion"), "{}", still.stats_source);
    let paw = still.cond.joint_names.iter().position(|n| n == "LeftPaw").unwrap();
    assert!(still.cond.std.row(paw).iter().take(12).all(|&s| s > 1e-4), "{:?}", still.cond.std.row(paw));
    assert_eq!(still.cond.std.row(0), biped.std.row(0));
}

/// `train --diffusion-steps N` trains on an N-step cosine schedule: the run records it, `anytop loss` spreads
/// its crops over those N steps, `sample` respaces them (either spacing) and DDPM runs all of them, and
/// `--resume` refuses another schedule, naming the run's config.
#[test]
fn a_run_keeps_its_own_noise_schedule() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let run = tmp.path().join("t400");
    train::train(&TrainOptions { diffusion_steps: Some(400), ..opts(&ds, &run, "tiny", 2) }).unwrap();
    let ck = anytop::inference::Checkpoint::load(&run, &Device::Cpu).unwrap();
    assert_eq!(ck.config.train.diffusion_steps, 400);
    let rows = train::skeleton_losses(&ck, &ds, 1, 1, &Device::Cpu, &anytop::progress::Progress::none()).unwrap();
    assert_eq!(rows[0].by_noise.iter().map(|b| b.steps).collect::<Vec<_>>(), vec![(0, 79), (80, 159), (160, 239), (240, 319), (320, 399)]);
    let bvh = first_bvh(tmp.path());
    for (i, (sampler, steps, spacing)) in [
        (anytop::diffusion::Sampler::Ddim { eta: 0.0 }, Some(6), anytop::diffusion::Spacing::Uniform),
        (anytop::diffusion::Sampler::Ddim { eta: 0.0 }, Some(6), anytop::diffusion::Spacing::LogSnr),
        (anytop::diffusion::Sampler::Ddpm, None, anytop::diffusion::Spacing::Uniform),
    ]
    .into_iter()
    .enumerate()
    {
        let out = tmp.path().join(format!("s{i}"));
        let denoising = std::sync::Arc::new(StepCount::default());
        let so = anytop::sample::SampleOptions {
            frames: 12,
            num: 1,
            seed: 1,
            steps,
            sampler,
            spacing,
            clean_feet: false,
            progress: anytop::progress::Progress::to(denoising.clone()),
            ..anytop::sample::SampleOptions::new(&run, bvh.display().to_string(), &out)
        };
        let files = anytop::sample::sample(&so).unwrap().files;
        // DDPM without --steps denoises over all 400 steps, a respaced schedule over the steps asked for
        assert_eq!(*denoising.0.lock().unwrap(), Some(steps.unwrap_or(400) as u64), "{sampler:?} {spacing:?}");
        let npy = files.iter().find(|f| f.extension().is_some_and(|e| e == "npy")).expect("a sample .npy");
        let x = anytop::io::read_npy_f32(npy).unwrap();
        assert!(x.shape()[0] == 12 && x.iter().all(|v| v.is_finite()), "{}: {:?}", npy.display(), x.shape());
    }
    train::train(&TrainOptions { resume: true, ..opts(&ds, &run, "tiny", 3) }).unwrap();
    let e = train::train(&TrainOptions { resume: true, diffusion_steps: Some(100), ..opts(&ds, &run, "tiny", 4) }).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("400 steps"), "{e}");
}

/// `train --resume --diffusion-steps N` with more steps than the run's refines its schedule: the run
/// records the finer schedule and the timestep scale that keeps each step's noise level, trains on, samples
/// over all of the new steps, refines again (the scales multiply), and refuses a coarser schedule.
#[test]
fn a_resumed_run_refines_its_noise_schedule() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let run = tmp.path().join("refined");
    train::train(&opts(&ds, &run, "tiny", 2)).unwrap();
    let before = std::fs::read_to_string(run.join("config.json")).unwrap();
    assert!(!before.contains("timestep_scale"), "a run on one schedule records no scale");
    let r = train::train(&TrainOptions { resume: true, diffusion_steps: Some(1000), ..opts(&ds, &run, "tiny", 4) }).unwrap();
    assert_eq!((r.step, r.steps_trained), (4, 2));
    let rc = train::RunConfig::read(&run).unwrap();
    assert_eq!((rc.train.diffusion_steps, rc.model.timestep_scale), (1000, 0.1));
    let r = train::train(&TrainOptions { resume: true, ..opts(&ds, &run, "tiny", 4) }).unwrap();
    assert_eq!((r.step, r.steps_trained), (4, 0), "a run at its --steps trains nothing");
    // sampling follows the run's schedule: DDPM without --steps runs all 1,000 steps
    let out = tmp.path().join("s");
    let denoising = std::sync::Arc::new(StepCount::default());
    let so = anytop::sample::SampleOptions {
        frames: 12,
        num: 1,
        seed: 1,
        steps: None,
        sampler: anytop::diffusion::Sampler::Ddpm,
        clean_feet: false,
        progress: anytop::progress::Progress::to(denoising.clone()),
        ..anytop::sample::SampleOptions::new(&run, first_bvh(tmp.path()).display().to_string(), &out)
    };
    let files = anytop::sample::sample(&so).unwrap().files;
    assert_eq!(*denoising.0.lock().unwrap(), Some(1000));
    let npy = files.iter().find(|f| f.extension().is_some_and(|e| e == "npy")).expect("a sample .npy");
    assert!(anytop::io::read_npy_f32(npy).unwrap().iter().all(|v| v.is_finite()));
    // the same schedule again changes nothing; a finer one multiplies the scale; a coarser one is refused
    train::train(&TrainOptions { resume: true, diffusion_steps: Some(1000), ..opts(&ds, &run, "tiny", 5) }).unwrap();
    assert_eq!(train::RunConfig::read(&run).unwrap().model.timestep_scale, 0.1);
    train::train(&TrainOptions { resume: true, diffusion_steps: Some(2000), ..opts(&ds, &run, "tiny", 6) }).unwrap();
    let rc = train::RunConfig::read(&run).unwrap();
    assert_eq!(rc.train.diffusion_steps, 2000);
    assert!((rc.model.timestep_scale - 0.05).abs() < 1e-15, "{}", rc.model.timestep_scale);
    let e = train::train(&TrainOptions { resume: true, diffusion_steps: Some(1000), ..opts(&ds, &run, "tiny", 7) }).unwrap_err().to_string();
    assert!(e.contains("config.json") && e.contains("2000 steps") && e.contains("refine"), "{e}");
}

/// `--save-every` on `--resume` sets the checkpoint interval from then on (a run's own interval stays in its
/// record): a run started with the preset's interval (100 steps) and resumed with 2 writes its checkpoint
/// while it trains, seen by a reporter that reads `state.json` at each step.
#[test]
fn save_every_applies_on_resume() {
    struct SavedSteps(std::path::PathBuf, std::sync::Arc<std::sync::Mutex<Vec<u64>>>);
    impl anytop::progress::Task for SavedSteps {
        fn set_position(&self, _: u64) {
            let s: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(self.0.join("state.json")).unwrap()).unwrap();
            self.1.lock().unwrap().push(s["step"].as_u64().unwrap());
        }
        fn inc(&self, _: u64) {}
        fn set_message(&self, _: String) {}
        fn finish(&self) {}
    }
    struct Watch(std::path::PathBuf, std::sync::Arc<std::sync::Mutex<Vec<u64>>>);
    impl anytop::progress::Reporter for Watch {
        fn begin(&self, what: &str, total: u64) -> Box<dyn anytop::progress::Task> {
            match what {
                "train" => Box::new(SavedSteps(self.0.clone(), self.1.clone())),
                _ => anytop::progress::Progress::none().begin(what, total),
            }
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    let ds = dataset(tmp.path());
    let run = tmp.path().join("run");
    train::train(&opts(&ds, &run, "tiny", 2)).unwrap();
    let seen = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let progress = anytop::progress::Progress::to(std::sync::Arc::new(Watch(run.clone(), seen.clone())));
    train::train(&TrainOptions { resume: true, save_every: Some(2), progress, ..opts(&ds, &run, "tiny", 8) }).unwrap();
    let seen = seen.lock().unwrap().clone();
    assert!(seen.contains(&4) && seen.contains(&6), "checkpoints seen while training: {seen:?}");
    assert_eq!(train::RunConfig::read(&run).unwrap().train.save_every, train::preset("tiny", 32).unwrap().1.save_every);
}

/// Records how many denoising steps `sample` announces.
#[derive(Default)]
struct StepCount(std::sync::Mutex<Option<u64>>);

impl anytop::progress::Reporter for StepCount {
    fn begin(&self, what: &str, total: u64) -> Box<dyn anytop::progress::Task> {
        if what == "sample" {
            *self.0.lock().unwrap() = Some(total);
        }
        anytop::progress::Progress::none().begin(what, total)
    }
}
