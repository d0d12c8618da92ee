//! Training demonstrably learns: the `cpu-small` model overfits two clips of one generated rig (the biped's
//! Walk and Run) and samples them back, judged by the body-relative figures of `eval` — coverage @ 4 % of the
//! rig's height ≥ 80 % and energy 0.7–1.3 (a held pose scores 0 energy; the paper's coverage cannot tell).
//! If this fails, look for a bug in normalisation, masks, the loss, the crops or the sampler first.

use anytop::candle_core::Device;
use anytop::eval::{evaluate, metrics::Mode, EvalOptions};
use anytop::model::{Engine, Inference, WeightSet};
use anytop::text::TextEncoder;
use std::path::Path;

fn sample(run: &Path, out: &Path, weights: WeightSet) {
    let so = anytop::sample::SampleOptions {
        num: 4,
        seed: 7,
        inference: Inference { engine: Engine::Fast, weights },
        clean_feet: false,
        ..anytop::sample::SampleOptions::new(run, "biped", out)
    };
    anytop::sample::sample(&so).unwrap();
}

#[test]
fn cpu_small_overfits_two_clips_and_samples_them_back() {
    let tmp = tempfile::tempdir().unwrap();
    let bvh = tmp.path().join("bvh");
    let files = anytop::synth::write_corpus(&bvh).unwrap();
    let two: Vec<_> = files.into_iter().filter(|p| p.ends_with("biped__Walk.bvh") || p.ends_with("biped__Run.bvh")).collect();
    assert_eq!(two.len(), 2);
    let ds = tmp.path().join("ds");
    anytop::dataset::preprocess(&anytop::dataset::PreprocessOptions::new(two, ds.clone())).unwrap();
    let run = tmp.path().join("run");
    let opts = anytop::train::TrainOptions {
        data: ds.clone(),
        out: run.clone(),
        preset: "cpu-small".into(),
        steps: Some(3000),
        batch_size: None,
        seed: Some(1),
        save_every: Some(1000),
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
        engine: Engine::Fast,
        hold_out: vec![],
    };
    anytop::train::train(&opts).unwrap();
    assert!(run.join(anytop::train::EMA_FILE).exists(), "the run keeps its averaged weights");
    let mut figures = Vec::new();
    for (name, weights) in [("ema", WeightSet::Ema), ("raw", WeightSet::Raw)] {
        let gen = tmp.path().join(name);
        sample(&run, &gen, weights);
        let r = evaluate(&EvalOptions { gt: ds.clone(), gen, skeletons: None, mode: Mode::Loc, seed: 10, repetitions: 10, draws: None }).unwrap();
        let q = &r.quality["biped"];
        let g = &q.generated;
        println!(
            "{name}: coverage@4% {:?}, per-clip {:?}, energy {:?}, root speed {:?}, floor coverage {:?}",
            g.coverage_rel, g.per_clip_coverage, g.energy, g.root_speed_ratio, q.floor.coverage_rel
        );
        figures.push((g.coverage_rel.unwrap(), g.energy.unwrap(), q.floor.coverage_rel.unwrap()));
    }
    // the default (averaged) weights must meet the bar; the raw ones are printed for comparison
    let (coverage, energy, floor) = figures[0];
    assert!(coverage >= 80.0, "coverage @ 4 % {coverage:.1} % < 80 % (held pose: {floor:.1} %)");
    assert!((0.7..=1.3).contains(&energy), "energy {energy:.3} outside 0.7-1.3");
    long_clip_has_no_visible_seams(&run, &tmp.path().join("long"));
}

/// Mean per-joint displacement from each frame to the next (world positions, root trajectory included),
/// and the root's own.
fn displacements(clip: &ndarray::Array3<f32>) -> (Vec<f64>, Vec<f64>) {
    let nj = clip.shape()[1];
    let feats: Vec<f64> = clip.iter().map(|&v| v as f64).collect();
    let pos = anytop::motion::recover::positions_from_features(&feats, nj).unwrap();
    let frames = pos.len() / nj;
    let step = |f: usize, j: usize| anytop::math::norm(anytop::math::sub(pos[(f + 1) * nj + j], pos[f * nj + j]));
    let all = (0..frames - 1).map(|f| (0..nj).map(|j| step(f, j)).sum::<f64>() / nj as f64).collect();
    let root = (0..frames - 1).map(|f| step(f, 0)).collect();
    (all, root)
}

/// `sample --frames 600` (20 s at 30 fps) from overlapping windows: the step from each seam's last kept frame
/// into the new window is at most 2x the clip's typical (median) per-frame displacement or, where the kept
/// motion itself moves faster there, its own last step; the root likewise (no jump in the trajectory).
fn long_clip_has_no_visible_seams(run: &Path, out: &Path) {
    let so = anytop::sample::SampleOptions { frames: 600, num: 2, seed: 11, steps: Some(25), clean_feet: false, ..anytop::sample::SampleOptions::new(run, "biped", out) };
    let rep = anytop::sample::sample(&so).unwrap();
    let spans = anytop::sample::windows(600);
    assert!(spans.len() >= 6, "{spans:?}");
    let median = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        s[s.len() / 2]
    };
    for npy in rep.files.iter().filter(|p| p.extension().unwrap() == "npy") {
        let clip: ndarray::Array3<f32> = anytop::io::read_npy_f32(npy).unwrap().into_dimensionality().unwrap();
        assert_eq!(clip.shape()[0], 600);
        let (all, root) = displacements(&clip);
        let (typical, typical_root) = (median(&all), median(&root));
        assert!(typical > 0.0, "the clip moves");
        for w in spans.windows(2) {
            // frame `end - 1` is the last of the previous window's frames (kept exactly), `end` the first new one
            let end = w[0].1;
            let (seam, before) = (all[end - 1], all[end - 2]);
            let (seam_root, before_root) = (root[end - 1], root[end - 2]);
            println!(
                "{}: seam at {end}: {:.2}x typical displacement (kept step before it {:.2}x), root {:.2}x",
                npy.display(),
                seam / typical,
                before / typical,
                seam_root / typical_root.max(1e-9)
            );
            assert!(
                seam <= 2.0 * typical.max(before),
                "{}: displacement {seam:.4} at the seam at frame {end} > 2x the typical {typical:.4} and the step before {before:.4}",
                npy.display()
            );
            let root_bound = 2.0 * typical_root.max(before_root).max(1e-3 * typical);
            assert!(seam_root <= root_bound, "{}: root jumps {seam_root:.4} at frame {end} (typical {typical_root:.4}, step before {before_root:.4})", npy.display());
        }
    }
}
