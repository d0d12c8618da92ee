//! `eval` sanity checks on generated data (no shared data needed).

use anytop::eval::{evaluate, metrics::Mode, EvalOptions};
use ndarray::{s, Array3};
use std::path::Path;

fn gt_clips(dir: &Path) -> Vec<Array3<f32>> {
    let bvh = dir.join("bvh");
    anytop::synth::write_corpus(&bvh).unwrap();
    let ds = dir.join("ds");
    anytop::dataset::preprocess(&anytop::dataset::PreprocessOptions::new(vec![bvh], ds.clone())).unwrap();
    let d = anytop::dataset::Dataset::load(&ds).unwrap();
    d.motions[0].clone() // biped: Idle 89, Run 89, Walk 119, WalkTurn 149 frames
}

fn write(dir: &Path, name: &str, a: &Array3<f32>) {
    std::fs::create_dir_all(dir).unwrap();
    anytop::io::write_npy(&dir.join(name), a).unwrap();
}

fn opts(gt: &Path, gen: &Path) -> EvalOptions {
    EvalOptions { gt: gt.into(), gen: gen.into(), skeletons: None, mode: Mode::Loc, seed: 10, repetitions: 10, draws: None }
}

#[test]
fn ground_truth_against_itself_is_fully_covered() {
    let tmp = tempfile::tempdir().unwrap();
    let clips = gt_clips(tmp.path());
    let (gt, gen) = (tmp.path().join("gt"), tmp.path().join("gen"));
    for (k, c) in clips.iter().enumerate() {
        write(&gt, &format!("biped_gt_{k}.npy"), c);
        write(&gen, &format!("biped_gen_{k}.npy"), c);
    }
    let r = evaluate(&opts(&gt, &gen)).unwrap();
    let m = &r.metrics["biped"];
    assert!((m["coverage"].mean - 100.0).abs() < 1e-9, "coverage {}", m["coverage"].mean);
    assert!(m["local_diversity"].mean.abs() < 1e-12);
    assert!(m["global_diversity"].mean.abs() < 1e-12);
    assert!(r.warnings.iter().any(|w| w.contains("official protocol")));
    // rot mode too
    let mut o = opts(&gt, &gen);
    o.mode = Mode::Rot;
    let r = evaluate(&o).unwrap();
    assert!((r.metrics["biped"]["coverage"].mean - 100.0).abs() < 1e-9);
    assert!(r.metrics["biped"]["local_diversity"].mean.abs() < 1e-6);
}

#[test]
fn a_constant_pose_covers_almost_nothing_and_order_only_moves_inter_diversity() {
    let tmp = tempfile::tempdir().unwrap();
    // large motions (the coverage threshold is 0.35 units of mean joint distance): joints swing by 1 unit
    let clips: Vec<Array3<f32>> = gt_clips(tmp.path())
        .into_iter()
        .map(|mut c| {
            let f = c.shape()[0];
            for t in 0..f {
                for j in 1..c.shape()[1] {
                    c[[t, j, 0]] += (t as f32 / 6.0 + j as f32).sin();
                    c[[t, j, 2]] += (t as f32 / 9.0).cos();
                }
            }
            c
        })
        .collect();
    let gt = tmp.path().join("gt");
    for (k, c) in clips.iter().enumerate() {
        write(&gt, &format!("biped_gt_{k}.npy"), c);
    }
    // constant pose: the walk's first frame held for 120 frames
    let walk = &clips[2];
    let still = Array3::from_shape_fn((120, walk.shape()[1], 13), |(_, j, c)| walk[[0, j, c]]);
    let gen = tmp.path().join("still");
    for k in 0..20 {
        write(&gen, &format!("biped_{k:02}.npy"), &still);
    }
    let r = evaluate(&opts(&gt, &gen)).unwrap();
    assert!(r.metrics["biped"]["coverage"].mean < 25.0, "coverage {}", r.metrics["biped"]["coverage"].mean);
    assert!(r.metrics["biped"]["inter_diversity_dist"].mean.abs() < 1e-12);
    // 20 different 120-frame pieces, in two file orders
    let long = ndarray::concatenate(ndarray::Axis(0), &clips.iter().map(|c| c.view()).collect::<Vec<_>>()).unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    for k in 0..20 {
        let start = (k * 17) % (long.shape()[0] - 120);
        let piece = long.slice(s![start..start + 120, .., ..]).to_owned();
        write(&a, &format!("biped_{k:02}.npy"), &piece);
        write(&b, &format!("biped_{:02}.npy", (k * 7) % 20), &piece);
    }
    let (ra, rb) = (evaluate(&opts(&gt, &a)).unwrap(), evaluate(&opts(&gt, &b)).unwrap());
    let (ma, mb) = (&ra.metrics["biped"], &rb.metrics["biped"]);
    for k in ["local_diversity", "global_diversity"] {
        assert!((ma[k].mean - mb[k].mean).abs() < 1e-12, "{k} changed with file order");
    }
    assert!((ma["inter_diversity_dist"].mean - mb["inter_diversity_dist"].mean).abs() > 1e-6);
}

#[test]
fn bad_inputs_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let clips = gt_clips(tmp.path());
    let (gt, gen) = (tmp.path().join("gt"), tmp.path().join("gen"));
    write(&gt, "biped_gt.npy", &clips[2]);
    std::fs::create_dir_all(&gen).unwrap();
    let e = evaluate(&opts(&gt, &gen)).err().unwrap().to_string();
    assert!(e.contains("no generated .npy files"), "{e}");
    // joint count mismatch
    let fewer = clips[2].slice(s![.., ..10, ..]).to_owned();
    write(&gen, "biped_0.npy", &fewer);
    let e = evaluate(&opts(&gt, &gen)).err().unwrap().to_string();
    assert!(e.contains("biped_0.npy") && e.contains("10 joints"), "{e}");
    // NaN
    let mut nan = clips[2].clone();
    nan[[3, 2, 1]] = f32::NAN;
    write(&gen, "biped_0.npy", &nan);
    let e = evaluate(&opts(&gt, &gen)).err().unwrap().to_string();
    assert!(e.contains("biped_0.npy") && e.contains("non-finite"), "{e}");
    // shorter than the global-diversity window
    write(&gen, "biped_0.npy", &clips[2].slice(s![..25, .., ..]).to_owned());
    let e = evaluate(&opts(&gt, &gen)).err().unwrap().to_string();
    assert!(e.contains("25 frames"), "{e}");
    // wrong array rank
    anytop::io::write_npy(&gen.join("biped_0.npy"), &ndarray::Array2::<f32>::zeros((5, 5))).unwrap();
    let e = evaluate(&opts(&gt, &gen)).err().unwrap().to_string();
    assert!(e.contains("(frames, joints, 13)"), "{e}");
}
