//! `eval`'s quality figures (coverage at a rig-relative threshold, per-clip coverage, energy, root-speed
//! ratio, skating, floor and ceiling rows) on generated data: the real corpus against itself, a held pose,
//! hand-built clips with known speeds, and bad inputs.

use anytop::eval::quality::QualityOptions;
use anytop::eval::{evaluate, evaluate_with, metrics::Mode, EvalOptions};
use ndarray::{s, Array2, Array3};
use std::path::{Path, PathBuf};

fn opts(gt: &Path, gen: &Path) -> EvalOptions {
    EvalOptions { gt: gt.into(), gen: gen.into(), skeletons: None, mode: Mode::Loc, seed: 10, repetitions: 10, draws: None }
}

fn write(dir: &Path, name: &str, a: &Array3<f32>) {
    std::fs::create_dir_all(dir).unwrap();
    anytop::io::write_npy(&dir.join(name), a).unwrap();
}

/// The generated biped as a processed dataset: (dataset dir, its biped clips).
fn biped_dataset(dir: &Path) -> (PathBuf, Vec<Array3<f32>>) {
    let bvh = dir.join("bvh");
    anytop::synth::write_corpus(&bvh).unwrap();
    let ds = dir.join("ds");
    anytop::dataset::preprocess(&anytop::dataset::PreprocessOptions::new(vec![bvh], ds.clone())).unwrap();
    let d = anytop::dataset::Dataset::load(&ds).unwrap();
    assert_eq!(d.manifest.skeletons[0].name, "biped");
    (ds, d.motions[0].clone()) // Idle 89, Run 89, Walk 119, WalkTurn 149 frames
}

fn close(a: f64, b: f64, tol: f64, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b}");
}

#[test]
fn real_clips_against_themselves_and_a_held_pose() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, clips) = biped_dataset(tmp.path());
    let same = tmp.path().join("same");
    for (k, c) in clips.iter().enumerate() {
        write(&same, &format!("biped_gen_{k}.npy"), c);
    }
    let r = evaluate(&opts(&ds, &same)).unwrap();
    let q = &r.quality["biped"];
    assert!(q.rig_height.source.ends_with("tpos_first_frame.npy"), "{}", q.rig_height.source);
    assert!(q.rig_height.value > 0.5, "rig height {}", q.rig_height.value);
    close(q.threshold, 0.04 * q.rig_height.value, 1e-12, "threshold");
    let g = &q.generated;
    assert_eq!(g.coverage_rel, Some(100.0));
    assert_eq!(g.per_clip_coverage, Some(100.0));
    assert_eq!((g.windows, g.real_clips), (clips.iter().map(|c| c.shape()[0] - 14).sum(), 4));
    close(g.energy.unwrap(), 1.0, 1e-12, "energy");
    close(g.root_speed_ratio.unwrap(), 1.0, 1e-12, "root-speed ratio");
    assert!(g.contacts > 0);
    close(g.skating.unwrap(), q.real.skating.unwrap(), 1e-12, "skating");
    assert!(g.joint_speed.unwrap() > 0.0 && g.root_speed.unwrap() > 0.0);
    // the baselines: the held pose has no motion, the tiled real clips all of it
    assert_eq!((q.floor.energy, q.floor.root_speed_ratio), (Some(0.0), Some(0.0)));
    assert!(q.floor.coverage_rel.unwrap() < q.ceiling.coverage_rel.unwrap());
    assert_eq!(q.ceiling.frames, clips.iter().map(|c| c.shape()[0]).sum::<usize>());
    close(q.ceiling.root_speed_ratio.unwrap(), 1.0, 1e-12, "ceiling root-speed ratio");
    close(q.ceiling.energy.unwrap(), 1.0, 0.05, "ceiling energy");
    assert!(q.ceiling.coverage_rel.unwrap() > 80.0);
    // the paper's metrics are untouched by the new figures
    assert!((r.metrics["biped"]["coverage"].mean - 100.0).abs() < 1e-9);
    // the tables and the JSON
    let t = anytop::eval::format_quality_table(&r);
    for w in ["generated", "floor", "ceiling", "real", "cov@rel %", "4.0 %"] {
        assert!(t.contains(w), "{w} missing from\n{t}");
    }
    let j = anytop::eval::to_json(&r);
    assert_eq!(j["quality"]["threshold_rel"], 0.04);
    assert_eq!(j["quality"]["skeletons"]["biped"]["generated"]["coverage_rel"], 100.0);
    assert!(j["quality"]["skeletons"]["biped"]["real"]["coverage_rel"].is_null());
    assert!(j["quality"]["FINAL"]["floor"]["energy"].is_number());
    assert!(j["biped"]["coverage"]["mean"].is_number(), "the official layout is kept");
    // per real clip, by name: all of it covered, at distance 0
    assert_eq!(q.real_clips.len(), 4);
    assert!(q.real_clips.iter().all(|n| n.starts_with("biped_")), "{:?}", q.real_clips);
    assert_eq!(g.clip_coverage, vec![100.0; 4]);
    assert!(g.clip_distance.iter().all(|d| d.is_some_and(|d| d.abs() < 1e-9)), "{:?}", g.clip_distance);
    assert_eq!(j["quality"]["skeletons"]["biped"]["generated"]["clip_coverage"].as_array().map(|a| a.len()), Some(4));
    assert!(j["quality"]["FINAL"]["generated"]["clip_coverage"].is_null(), "no per-clip lists in FINAL");
    let t = anytop::eval::format_per_clip_table(&r);
    assert_eq!(t.lines().count(), 5, "a header and a line per real clip:\n{t}");
    assert!(q.real_clips.iter().all(|c| t.contains(c.as_str())) && t.lines().nth(1).is_some_and(|l| l.contains("100.0")), "{t}");
    // every row's cells, the drawn row's beside floor and ceiling: its coverage of the first clip is the drawn row's own
    let first_line: Vec<&str> = t.lines().nth(1).unwrap().split_whitespace().collect();
    assert_eq!(first_line.len(), 10, "{t}");
    // columns: skeleton, clip, then coverage and distance of generated, floor, drawn, ceiling
    assert!(t.lines().next().is_some_and(|h| h.contains("floor dst drawn cov drawn dst  ceil cov")), "{t}");
    assert_eq!(first_line[6], format!("{:.1}", q.drawn.clip_coverage[0]), "{t}");

    // a held pose: the first real frame for 120 frames, no velocity
    let first = &clips[0];
    let held = Array3::from_shape_fn((120, first.shape()[1], 13), |(_, j, c)| if (9..12).contains(&c) { 0.0 } else { first[[0, j, c]] });
    let still = tmp.path().join("still");
    for k in 0..4 {
        write(&still, &format!("biped_{k}.npy"), &held);
    }
    let r = evaluate(&opts(&ds, &still)).unwrap();
    let q = &r.quality["biped"];
    assert_eq!((q.generated.energy, q.generated.root_speed_ratio), (Some(0.0), Some(0.0)));
    assert_eq!(q.generated.coverage_rel, q.floor.coverage_rel, "a held first frame is the floor");
    assert_eq!(q.generated.per_clip_coverage, q.floor.per_clip_coverage);
    assert!(q.generated.coverage_rel.unwrap() < 100.0);
    // per clip: the covered clips are those with at least half their windows covered, and a clip's windows
    // are covered where its median distance to the held pose lies below the threshold
    let fl = &q.generated;
    assert_eq!(fl.clip_coverage.iter().filter(|&&c| c >= 50.0).count(), fl.covered_clips);
    for (c, d) in fl.clip_coverage.iter().zip(&fl.clip_distance) {
        let d = d.expect("a distance");
        assert!(d >= 0.0 && (*c >= 50.0) == (d < 4.0), "coverage {c} % at median distance {d} %");
    }
    for (a, b) in fl.clip_distance.iter().zip(&q.floor.clip_distance) {
        close(a.unwrap(), b.unwrap(), 1e-9, "the floor row is the held first frame");
    }
    // a stricter threshold covers less, a looser one at least as much
    let strict = evaluate_with(&opts(&ds, &still), &QualityOptions { threshold_rel: 0.01 }).unwrap();
    let loose = evaluate_with(&opts(&ds, &still), &QualityOptions { threshold_rel: 0.2 }).unwrap();
    let cov = |r: &anytop::eval::EvalReport| r.quality["biped"].generated.coverage_rel.unwrap();
    assert!(cov(&strict) <= cov(&r) && cov(&r) <= cov(&loose), "{} {} {}", cov(&strict), cov(&r), cov(&loose));
    assert!(cov(&strict) < cov(&loose));
}

#[test]
fn the_ceiling_row_equals_the_tiled_real_clips_given_as_generated_clips() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, clips) = biped_dataset(tmp.path());
    // the real clips end to end, cut into 120-frame pieces (the last one shorter), written as generated clips
    let tiled = ndarray::concatenate(ndarray::Axis(0), &clips.iter().map(|c| c.view()).collect::<Vec<_>>()).unwrap();
    let gen = tmp.path().join("tiled");
    let total = tiled.shape()[0];
    for (k, p) in (0..total).step_by(120).enumerate() {
        write(&gen, &format!("biped_{k:02}.npy"), &tiled.slice(s![p..(p + 120).min(total), .., ..]).to_owned());
    }
    assert!(total % 120 >= 30, "the last piece must be long enough to be a generated clip");
    for rel in [0.002, 0.01, 0.04] {
        let r = evaluate_with(&opts(&ds, &gen), &QualityOptions { threshold_rel: rel }).unwrap();
        let q = &r.quality["biped"];
        assert_eq!(q.ceiling.clips, q.generated.clips);
        assert_eq!(q.ceiling.frames, q.generated.frames);
        assert_eq!((q.ceiling.covered_windows, q.ceiling.windows), (q.generated.covered_windows, q.generated.windows), "threshold {rel}");
        assert_eq!(q.ceiling.covered_clips, q.generated.covered_clips);
        close(q.ceiling.root_speed_ratio.unwrap(), q.generated.root_speed_ratio.unwrap(), 1e-12, "root-speed ratio");
        // the ceiling holds every real frame once: the real clips' skating
        close(q.ceiling.skating.unwrap(), q.real.skating.unwrap(), 1e-12, "skating");
        // the generated files carry the jumps between real clips, the ceiling does not count them as motion
        // (nor as sliding: skating is measured on the pose, where a planted foot jumps at a seam)
        assert!(q.generated.energy.unwrap() > q.ceiling.energy.unwrap());
        assert!(q.generated.skating.unwrap() > q.ceiling.skating.unwrap());
        if rel == 0.002 {
            // windows across the cuts at 120, 240, 360 are only covered where similar motion exists elsewhere
            assert!(q.ceiling.coverage_rel.unwrap() < 100.0, "{:?}", q.ceiling.coverage_rel);
        }
    }
}

#[test]
fn the_drawn_row_is_real_clips_drawn_one_per_generated_clip() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, clips) = biped_dataset(tmp.path());
    // the drawn row depends on the generated clips' number and lengths only: a held pose and real motion of
    // the same lengths get the same row
    let (held, moving) = (tmp.path().join("held"), tmp.path().join("moving"));
    for k in 0..4 {
        let first = clips[0].slice(s![0..1, .., ..]).to_owned();
        write(&held, &format!("biped_{k}.npy"), &ndarray::concatenate(ndarray::Axis(0), &vec![first.view(); 120]).unwrap());
        write(&moving, &format!("biped_{k}.npy"), &clips[3].slice(s![k..k + 120, .., ..]).to_owned());
    }
    let (a, b) = (evaluate(&opts(&ds, &held)).unwrap(), evaluate(&opts(&ds, &moving)).unwrap());
    let (qa, qb) = (&a.quality["biped"], &b.quality["biped"]);
    assert_eq!(qa.drawn, qb.drawn);
    assert_ne!(qa.generated, qb.generated);
    // and the same again: the draws are seeded
    assert_eq!(evaluate(&opts(&ds, &held)).unwrap().quality["biped"].drawn, qa.drawn);
    let d = &qa.drawn;
    assert_eq!((d.clips, d.frames), (4, 480));
    assert_eq!((d.windows, d.real_clips), (qa.generated.windows, 4));
    assert_eq!(d.clip_coverage.len(), 4);
    // real motion looped: it covers far more than the held pose, moves like the real clips (their speeds
    // weighted by clip, not by frame), and its foot contacts slide as little as theirs
    assert!(d.coverage_rel.unwrap() > qa.floor.coverage_rel.unwrap() + 20.0, "{:?} vs {:?}", d.coverage_rel, qa.floor.coverage_rel);
    assert!((0.5..2.0).contains(&d.energy.unwrap()), "{:?}", d.energy);
    assert!(d.skating.unwrap() < 1.5 * qa.real.skating.unwrap() + 1e-6, "{:?} vs {:?}", d.skating, qa.real.skating);
    // one generated clip: each draw loops one real clip, which reaches its own windows and few of the others'
    let one = tmp.path().join("one");
    write(&one, "biped_0.npy", &clips[0]);
    let q1 = &evaluate(&opts(&ds, &one)).unwrap().quality["biped"];
    let p = q1.drawn.per_clip_coverage.unwrap();
    assert!((25.0..100.0).contains(&p), "per-clip {p}");
    assert!(q1.drawn.coverage_rel.unwrap() < d.coverage_rel.unwrap());
    assert_eq!((q1.drawn.clips, q1.drawn.frames), (1, clips[0].shape()[0]));
    // the tables name the row
    assert!(anytop::eval::format_quality_table(&a).contains("drawn"));
    assert!(anytop::eval::to_json(&a)["quality"]["skeletons"]["biped"]["drawn"]["coverage_rel"].is_number());
}

/// A 3-joint rig (root, two joints) as `(F, 3, 13)` features: `pos(t, j)` gives non-root positions (x, y, z)
/// (y absolute, root at height 1), `vel(t, j)` the velocity channels, `contact(t, j)` the contact channel.
fn rig_clip(frames: usize, pos: impl Fn(usize, usize) -> [f32; 3], vel: impl Fn(usize, usize) -> [f32; 3], contact: impl Fn(usize, usize) -> f32) -> Array3<f32> {
    let mut a = Array3::<f32>::zeros((frames, 3, 13));
    for t in 0..frames {
        a[[t, 0, 1]] = 1.0;
        for j in 0..3 {
            if j > 0 {
                let p = pos(t, j);
                for c in 0..3 {
                    a[[t, j, c]] = p[c];
                }
            }
            let v = vel(t, j);
            for c in 0..3 {
                a[[t, j, 9 + c]] = v[c];
            }
            a[[t, j, 12]] = contact(t, j);
        }
        // identity 6D rotations
        for j in 0..3 {
            a[[t, j, 3]] = 1.0;
            a[[t, j, 7]] = 1.0;
        }
    }
    a
}

/// The reference's per-skeleton layout: `<dir>/rig/motions/*.npy` beside `<dir>/rig/tpos_first_frame.npy`,
/// a rest pose 2 units high (y from 0 to 2).
fn rig_folder(dir: &Path) -> PathBuf {
    let root = dir.join("rig");
    let motions = root.join("motions");
    std::fs::create_dir_all(&motions).unwrap();
    let mut tpos = Array2::<f32>::zeros((3, 13));
    tpos[[0, 1]] = 1.0;
    tpos[[1, 1]] = 2.0;
    tpos[[2, 1]] = 0.0;
    anytop::io::write_npy(&root.join("tpos_first_frame.npy"), &tpos).unwrap();
    motions
}

#[test]
fn known_speeds_and_a_sliding_foot() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = rig_folder(tmp.path());
    // real: joint 1 moves 0.01 per frame along x, joint 2 stands; root velocity (0.3, 0.4) horizontal; joint 2
    // in contact the whole clip with a horizontal drift of 0.1 per frame; joint 1's velocity is ignored (no
    // contact)
    let real = rig_clip(
        60,
        |t, j| if j == 1 { [0.01 * t as f32, 1.5, 0.0] } else { [0.2, 0.0, 0.0] },
        |_, j| match j {
            0 => [0.3, 0.0, 0.4],
            1 => [5.0, 0.0, 5.0],
            _ => [0.06, 0.5, 0.08],
        },
        |_, j| if j == 2 { 1.0 } else { 0.0 },
    );
    write(&gt, "rig_real_1.npy", &real);
    // generated: twice the joint speed and root speed; the foot slides at 0.5 per frame for half the clip and
    // is lifted (contact 0) while moving fast for the other half
    let gen_clip = rig_clip(
        60,
        |t, j| if j == 1 { [0.02 * t as f32, 1.5, 0.0] } else { [0.2, 0.0, 0.0] },
        |t, j| match j {
            0 => [0.6, 0.0, 0.8],
            1 => [9.0, 0.0, 0.0],
            _ if t < 30 => [0.3, 0.0, 0.4],
            _ => [3.0, 0.0, 4.0],
        },
        |t, j| if j == 2 && t < 30 { 0.9 } else { 0.2 },
    );
    let gen = tmp.path().join("gen");
    write(&gen, "rig_sample00.npy", &gen_clip);
    let r = evaluate(&opts(&gt, &gen)).unwrap();
    let q = &r.quality["rig"];
    assert!(q.rig_height.source.ends_with("tpos_first_frame.npy"), "{}", q.rig_height.source);
    close(q.rig_height.value, 2.0, 0.0, "rig height");
    // joint speed: mean over the two non-root joints, in rig heights per frame
    close(q.real.joint_speed.unwrap(), 0.01 / 2.0 / 2.0, 1e-7, "real joint speed");
    close(q.generated.joint_speed.unwrap(), 0.02 / 2.0 / 2.0, 1e-7, "generated joint speed");
    close(q.generated.energy.unwrap(), 2.0, 1e-5, "energy");
    for e in q.generated.energy_thirds.unwrap() {
        close(e, 2.0, 1e-5, "energy by thirds of a clip that moves throughout");
    }
    close(q.real.root_speed.unwrap(), 0.5 / 2.0, 1e-7, "real root speed");
    close(q.generated.root_speed_ratio.unwrap(), 2.0, 1e-6, "root-speed ratio");
    // skating: |(0.06, 0.08)| = 0.1 and |(0.3, 0.4)| = 0.5 units per frame, over a rig height of 2
    close(q.real.skating.unwrap(), 0.05, 1e-7, "real skating");
    close(q.generated.skating.unwrap(), 0.25, 1e-7, "generated skating");
    assert_eq!((q.real.contacts, q.generated.contacts), (60, 30));
    // the floor holds joint 2 in contact without moving
    assert_eq!(q.floor.skating, Some(0.0));
    assert_eq!(q.floor.contacts, 60);
    // the ceiling is the real clip itself
    close(q.ceiling.skating.unwrap(), 0.05, 1e-7, "ceiling skating");
    close(q.ceiling.energy.unwrap(), 1.0, 1e-12, "ceiling energy");
    assert_eq!(q.ceiling.coverage_rel, Some(100.0));
    // the drawn row loops the one real clip from a random frame: the jump where it wraps is not motion, so
    // its speeds are the real clip's; its foot drifts in contact as the real one does
    close(q.drawn.energy.unwrap(), 1.0, 1e-6, "drawn energy");
    close(q.drawn.skating.unwrap(), 0.05, 1e-7, "drawn skating");
    assert_eq!((q.drawn.coverage_rel, q.drawn.per_clip_coverage), (Some(100.0), Some(100.0)));
    assert_eq!((q.drawn.clips, q.drawn.frames, q.drawn.contacts), (1, 60, 60));

    // a clip that moves as fast as the generated one for its first 40 frames, then holds its pose: its
    // energy stays above the real clip's, its last third (transitions 40..59 of 59) does not move
    let stops = rig_clip(60, |t, j| if j == 1 { [0.02 * t.min(39) as f32, 1.5, 0.0] } else { [0.2, 0.0, 0.0] }, |_, j| if j == 0 { [0.6, 0.0, 0.8] } else { [0.0; 3] }, |_, _| 0.0);
    let gen3 = tmp.path().join("gen3");
    write(&gen3, "rig_sample00.npy", &stops);
    let q3 = &evaluate(&opts(&gt, &gen3)).unwrap().quality["rig"];
    close(q3.generated.energy.unwrap(), 2.0 * 39.0 / 59.0, 1e-5, "energy of a clip that stops");
    let t = q3.generated.energy_thirds.unwrap();
    close(t[0], 2.0, 1e-5, "first third");
    close(t[1], 2.0 * 19.0 / 20.0, 1e-5, "middle third: transitions 20..39, the last of them still");
    assert_eq!(t[2], 0.0);
    assert_eq!(q.floor.energy_thirds, Some([0.0; 3]));
    for e in q.ceiling.energy_thirds.unwrap() {
        close(e, 1.0, 1e-5, "ceiling energy by thirds");
    }

    // peak step: a clip that moves at a constant speed peaks at its mean step; one that then holds still too
    close(q.generated.peak_step.unwrap(), 2.0, 1e-4, "peak step of a constant-speed clip");
    close(q.real.peak_step.unwrap(), 1.0, 1e-4, "real peak step");
    close(q.ceiling.peak_step.unwrap(), 1.0, 1e-4, "ceiling peak step");
    assert_eq!(q.floor.peak_step, Some(0.0));
    close(q3.generated.peak_step.unwrap(), 2.0, 1e-4, "peak step of a clip that stops");
    // a clip that moves like the real one but jumps by 0.3 once (frame 29 -> 30): its energy barely rises,
    // its peak step is that jump, (0.01 + 0.3) / 2 joints against the real mean step 0.01 / 2
    let jumps = rig_clip(
        60,
        |t, j| if j == 1 { [0.01 * t as f32 + if t >= 30 { 0.3 } else { 0.0 }, 1.5, 0.0] } else { [0.2, 0.0, 0.0] },
        |_, j| if j == 0 { [0.3, 0.0, 0.4] } else { [0.0; 3] },
        |_, _| 0.0,
    );
    let gen4 = tmp.path().join("gen4");
    write(&gen4, "rig_sample00.npy", &jumps);
    let q4 = &evaluate(&opts(&gt, &gen4)).unwrap().quality["rig"];
    close(q4.generated.energy.unwrap(), (58.0 * 0.01 + 0.31) / 59.0 / 0.01, 1e-4, "energy of a clip with one jump");
    close(q4.generated.peak_step.unwrap(), 31.0, 1e-3, "peak step of a clip with one jump");

    // no joint ever in contact: skating is undefined, not zero
    let gen2 = tmp.path().join("gen2");
    write(&gen2, "rig_sample00.npy", &rig_clip(60, |t, _| [0.0, 1.0 + 0.01 * t as f32, 0.0], |_, _| [0.0; 3], |_, _| 0.0));
    let r = evaluate(&opts(&gt, &gen2)).unwrap();
    assert_eq!(r.quality["rig"].generated.skating, None);
    assert_eq!(r.quality["rig"].generated.root_speed_ratio, Some(0.0));
    assert!(anytop::eval::to_json(&r)["quality"]["skeletons"]["rig"]["generated"]["skating"].is_null());
}

/// A 3-joint pose sequence moving in the horizontal plane, lifted by `lift`: two such sequences are at least
/// `|lift difference|` apart at every joint, exactly that where they are aligned.
fn wander(frames: usize, phase: f32, lift: f32) -> Array3<f32> {
    rig_clip(
        frames,
        move |t, j| {
            let u = t as f32 * 0.3 + phase;
            [(u + j as f32).sin() * 0.5, 1.0 + lift, (u * 1.3 + j as f32).sin() * 0.4]
        },
        |_, _| [0.0; 3],
        |_, _| 0.0,
    )
}

#[test]
fn coverage_threshold_is_relative_to_the_rig_height_and_windows_never_straddle_generated_clips() {
    let tmp = tempfile::tempdir().unwrap();
    let gt = rig_folder(tmp.path());
    let real = wander(40, 0.0, 0.0);
    write(&gt, "rig_a_1.npy", &real);
    // every generated joint 0.1 units higher: mean per-joint distance 0.1 = 5 % of the 2-unit rig
    let gen = tmp.path().join("gen");
    write(&gen, "rig_sample00.npy", &wander(40, 0.0, 0.1));
    let cov = |rel: f64| evaluate_with(&opts(&gt, &gen), &QualityOptions { threshold_rel: rel }).unwrap().quality["rig"].generated.coverage_rel.unwrap();
    assert_eq!(cov(0.051), 100.0);
    assert_eq!(cov(0.049), 0.0);

    // a real clip that is A then B, B far away; the generated clips are A and B separately: the real windows
    // across the A|B junction (starts 16..=29) find no generated window (they would if generated windows could
    // straddle the two generated clips)
    let tmp2 = tempfile::tempdir().unwrap();
    let gt2 = rig_folder(tmp2.path());
    let (a, b) = (wander(30, 0.0, 0.0), wander(30, 2.0, 10.0));
    let ab = ndarray::concatenate(ndarray::Axis(0), &[a.view(), b.view()]).unwrap();
    write(&gt2, "rig_ab_1.npy", &ab);
    let gen2 = tmp2.path().join("gen");
    write(&gen2, "rig_sample00.npy", &a);
    write(&gen2, "rig_sample01.npy", &b);
    let r = evaluate(&opts(&gt2, &gen2)).unwrap();
    let g = &r.quality["rig"].generated;
    assert_eq!((g.covered_windows, g.windows), (32, 46));
    assert_eq!((g.covered_clips, g.real_clips), (1, 1));
    // the ceiling cuts the real clip into pieces of the generated lengths (30 + 30): the same windows are lost
    let c = &r.quality["rig"].ceiling;
    assert_eq!((c.covered_windows, c.windows, c.clips), (32, 46, 2));
    // the same in rot mode (the figures always use positions)
    let mut o = opts(&gt2, &gen2);
    o.mode = Mode::Rot;
    let rr = evaluate(&o).unwrap();
    assert_eq!(rr.quality["rig"], r.quality["rig"]);
}

#[test]
fn best_target_windows_matches_brute_force() {
    use anytop::eval::metrics::best_target_windows;
    let (l, lt, w) = (23, 31, 5);
    let mut x = 12345u64;
    let c: Vec<f64> = (0..l * lt)
        .map(|_| {
            x = x.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (x >> 11) as f64 / (1u64 << 53) as f64
        })
        .collect();
    let best = best_target_windows(&c, l, lt, w);
    assert_eq!(best.len(), lt - w + 1);
    for (i, b) in best.iter().enumerate() {
        let brute = (0..=l - w).map(|k| (0..w).map(|s| c[(k + s) * lt + i + s]).sum::<f64>()).fold(f64::INFINITY, f64::min);
        assert!((b - brute).abs() < 1e-12, "start {i}: {b} vs {brute}");
    }
    // a source shorter than the window matches nothing
    assert!(best_target_windows(&c[..3 * lt], 3, lt, w).iter().all(|v| v.is_infinite()));
}

#[test]
fn rig_height_sources_and_bad_inputs() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, clips) = biped_dataset(tmp.path());
    let gen = tmp.path().join("gen");
    write(&gen, "biped_0.npy", &clips[2]);
    // a bad relative threshold
    for bad in [0.0, -0.1, f64::NAN, f64::INFINITY] {
        let e = evaluate_with(&opts(&ds, &gen), &QualityOptions { threshold_rel: bad }).err().unwrap().to_string();
        assert!(e.contains("relative coverage threshold"), "{e}");
    }
    // a dataset whose rest pose does not fit its clips: the file is named
    let m = anytop::dataset::Manifest::read(&ds).unwrap();
    let tpos = ds.join(&m.skeletons[0].dir).join("tpos_first_frame.npy");
    let good = std::fs::read(&tpos).unwrap();
    anytop::io::write_npy(&tpos, &Array2::<f32>::zeros((3, 13))).unwrap();
    let e = evaluate(&opts(&ds, &gen)).err().unwrap().to_string();
    // (the skeleton's condition files are read for the forward kinematics of the quality figures: their
    // reader or the rig height's names the shape)
    assert!(e.contains("tpos_first_frame.npy") && e.contains(&format!("({}, 13)", clips[0].shape()[1])), "{e}");
    // flat rest pose
    let j = clips[0].shape()[1];
    anytop::io::write_npy(&tpos, &Array2::<f32>::zeros((j, 13))).unwrap();
    let e = evaluate(&opts(&ds, &gen)).err().unwrap().to_string();
    assert!(e.contains("tpos_first_frame.npy") && e.contains("zero height"), "{e}");
    std::fs::write(&tpos, good).unwrap();
    // a plain folder of clips without a rest pose: a warning, and the first real frame's height
    let flat = tmp.path().join("flat");
    write(&flat, "biped_a.npy", &clips[0]);
    write(&flat, "biped_b.npy", &clips[2]);
    let r = evaluate(&opts(&flat, &gen)).unwrap();
    assert!(r.warnings.iter().any(|w| w.contains("tpos_first_frame.npy") && w.contains("first frame of biped_a.npy")), "{:?}", r.warnings);
    assert!(r.quality["biped"].rig_height.source.starts_with("first frame of"));
    assert!(r.quality["biped"].rig_height.value > 0.5);
    // a guessed rest pose beside the folder that does not fit: a warning, not an error
    anytop::io::write_npy(&tmp.path().join("tpos_first_frame.npy"), &Array2::<f32>::zeros((2, 13))).unwrap();
    let r = evaluate(&opts(&flat, &gen)).unwrap();
    assert!(r.warnings.iter().any(|w| w.contains("tpos_first_frame.npy") && w.contains("first ground-truth frame")), "{:?}", r.warnings);
    // the paper metrics' checks still come first and still name the file
    write(&gen, "biped_0.npy", &clips[2].slice(s![.., ..10, ..]).to_owned());
    let e = evaluate(&opts(&ds, &gen)).err().unwrap().to_string();
    assert!(e.contains("biped_0.npy") && e.contains("10 joints"), "{e}");
}

/// With a processed dataset (the skeleton known), the quality figures judge the pose the clip's BVH shows
/// (forward kinematics of its rotations and root trajectory), not its position and velocity channels: a
/// generated clip's channels are separate predictions and may say "still" while the pose slides.
#[test]
fn quality_figures_follow_the_pose_not_the_position_and_velocity_channels() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, clips) = biped_dataset(tmp.path());
    let walk = &clips[2];
    let (frames, joints, _) = walk.dim();
    // a variant of a clip, evaluated as the generated clip
    let evaluated = |clip: &Array3<f32>, dir: &str| {
        let d = tmp.path().join(dir);
        write(&d, "biped_gen_0.npy", clip);
        evaluate(&opts(&ds, &d)).unwrap()
    };
    let r0 = evaluated(walk, "same");
    let real = r0.quality["biped"].real.skating.unwrap();
    assert!(real > 0.0 && real < 0.02, "real skating {real}");

    // a clip with channels `cs` of the non-root joints zeroed, evaluated
    let zeroed = |clip: &Array3<f32>, cs: std::ops::Range<usize>, dir: &str| {
        let mut z = clip.clone();
        z.slice_mut(s![.., 1.., cs]).fill(0.0);
        let r = evaluated(&z, dir);
        (z, r)
    };
    // the feet's velocity channels zeroed: the pose is unchanged, and so is the skating
    let (quiet, r1) = zeroed(walk, 9..12, "quiet");
    close(r1.quality["biped"].generated.skating.unwrap(), r0.quality["biped"].generated.skating.unwrap(), 1e-9, "skating of the zeroed velocity channels");

    // the non-root position channels zeroed as well: the quality figures judge the pose the rotations show,
    // so coverage and energy are those of the walk itself; the paper's metrics read the channels, as the
    // official code does, and see a body collapsed onto its root
    let (_, r3) = zeroed(&quiet, 0..3, "flat");
    let (q0, q3) = (&r0.quality["biped"].generated, &r3.quality["biped"].generated);
    assert_eq!(q3.covered_windows, q0.covered_windows);
    assert!(q0.covered_windows > 0);
    close(q3.energy.unwrap(), q0.energy.unwrap(), 1e-6, "energy of the pose");
    assert!(r3.metrics["biped"]["coverage"].mean < r0.metrics["biped"]["coverage"].mean, "{} vs {}", r3.metrics["biped"]["coverage"].mean, r0.metrics["biped"]["coverage"].mean);

    // the whole body drifts sideways (root velocity channel): every planted foot slides with it, although
    // the feet's velocity channels still say they are still
    let h = r0.quality["biped"].rig_height.value;
    let mut sliding = quiet.clone();
    sliding.slice_mut(s![.., 0, 9]).mapv_inplace(|v| v + (0.2 * h) as f32);
    let r2 = evaluated(&sliding, "sliding");
    let s2 = r2.quality["biped"].generated.skating.unwrap();
    assert!(s2 > 0.15 && s2 < 0.25, "sliding skating {s2} rig heights/frame (drift 0.2)");
    assert_eq!(r2.quality["biped"].generated.contacts, r0.quality["biped"].generated.contacts);
    // the velocity channels alone would not see it
    let k = anytop::eval::quality::Kinematics::from_features(sliding.as_slice().unwrap(), frames, joints);
    let by_channel = k.contact_speed.iter().sum::<f64>();
    assert!(by_channel < 1e-9, "velocity-channel skating {by_channel}");
}

/// Jitter: the share of the joint speed a `[1, 2, 1] / 4` smoothing removes. The real clips score it low,
/// a held pose has none to measure, and the same clips with frame-to-frame noise on their rotations (which the
/// energy counts as more motion) score it high.
#[test]
fn jitter_tells_frame_to_frame_noise_from_motion() {
    let tmp = tempfile::tempdir().unwrap();
    let (ds, clips) = biped_dataset(tmp.path());
    let (same, noisy) = (tmp.path().join("same"), tmp.path().join("noisy"));
    for (k, c) in clips.iter().enumerate() {
        write(&same, &format!("biped_gen_{k}.npy"), c);
        let mut n = c.clone();
        for ((f, j, ch), v) in n.indexed_iter_mut() {
            if j > 0 && (3..9).contains(&ch) {
                *v += if (f + ch) % 2 == 0 { 0.03 } else { -0.03 };
            }
        }
        write(&noisy, &format!("biped_gen_{k}.npy"), &n);
    }
    let q = &evaluate(&opts(&ds, &same)).unwrap().quality["biped"];
    let real = q.real.jitter.unwrap();
    assert!(real > 0.0 && real < 0.25, "real clips' jitter {real}");
    close(q.generated.jitter.unwrap(), real, 1e-12, "the real clips as generated");
    assert_eq!(q.floor.jitter, None, "a held pose has no speed to smooth");
    let qn = &evaluate(&opts(&ds, &noisy)).unwrap().quality["biped"];
    let (j, e) = (qn.generated.jitter.unwrap(), qn.generated.energy.unwrap());
    assert!(j > 0.5 && j > 3.0 * real, "noisy clips' jitter {j} (real {real})");
    assert!(e > 1.2, "the energy counts the noise as motion: {e}");
}

#[test]
fn generated_clips_are_posed_on_the_rig_they_were_sampled_for() {
    // the biped's walk as `sample --skeleton walk.bvh` sees it: its own rest pose (the bind pose), so its
    // rotations are relative to other bones than the dataset's (whose rest pose is the idle clip)
    let tmp = tempfile::tempdir().unwrap();
    let (ds, clips) = biped_dataset(tmp.path());
    let walk = tmp.path().join("bvh").join("biped__Walk.bvh");
    let mut o = anytop::dataset::PreprocessOptions::new(vec![], tmp.path().join("unused"));
    o.bind_rest = true;
    let own = anytop::dataset::preprocess::process_files("biped", std::slice::from_ref(&walk), &o).unwrap();
    assert_eq!(own.clips[0].shape(), clips[2].shape(), "the dataset's walk");
    let gen = tmp.path().join("gen");
    write(&gen, "biped_walk.npy", &own.clips[0]);
    let reference = tmp.path().join("reference");
    write(&reference, "biped_walk.npy", &clips[2]);
    let cov = |dir: &Path| evaluate(&opts(&ds, dir)).unwrap().quality["biped"].generated.coverage_rel.unwrap();
    let exact = cov(&reference);
    assert!(exact > 20.0, "the walk covers its own windows: {exact}");
    // posed on the dataset's bones it is another motion; on its own (`gen/skeletons/biped/`), the same one
    let misposed = cov(&gen);
    assert!(misposed < exact - 10.0, "posed on the dataset's rest pose: {misposed} vs {exact}");
    let sk = gen.join(anytop::eval::GEN_SKELETONS_DIR).join("biped");
    std::fs::create_dir_all(&sk).unwrap();
    own.cond.write(&sk).unwrap();
    close(cov(&gen), exact, 1e-9, "posed on its own rig");
    // another rig's conditions there are an error naming the folder
    let hexapod = anytop::dataset::Dataset::load(&ds).unwrap().skeletons.into_iter().find(|c| c.name == "hexapod").unwrap();
    hexapod.write(&sk).unwrap();
    let e = match evaluate(&opts(&ds, &gen)) {
        Ok(_) => panic!("another rig's conditions were accepted"),
        Err(e) => e.to_string(),
    };
    assert!(e.contains("skeletons/biped") && e.contains("not the rig"), "{e}");
}
