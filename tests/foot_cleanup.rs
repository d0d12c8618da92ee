//! Foot-contact clean-up (`motion::feet`, `sample --clean-feet`) on generated clips with known contacts: the
//! synthetic biped walk and quadruped clips (`anytop synth`), made to skate, with contact windows set by hand.

use anytop::motion::feet::{clean_feet, fk_positions, rest_height, FootCleanup, FootReport};
use ndarray::Array3;
use std::path::PathBuf;

struct Rig {
    names: Vec<String>,
    parents: Vec<i64>,
    offsets: Vec<[f64; 3]>,
    foot: Vec<usize>,
    clip: Array3<f32>,
}

/// A processed synthetic clip (`<rig>__<clip>.bvh` of the generated corpus).
fn rig(file: &str) -> Rig {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("bvh");
    let files = anytop::synth::write_corpus(&dir).unwrap();
    let unseen = tmp.path().join("quadruped__Walk.bvh");
    anytop::bvh::write_bvh(&anytop::synth::unseen_rig_clip(), &unseen).unwrap();
    let rig = file.split("__").next().unwrap();
    let mut mine: Vec<PathBuf> = files.into_iter().chain([unseen]).filter(|f| f.file_name().unwrap().to_string_lossy().starts_with(&format!("{rig}__"))).collect();
    mine.sort();
    let po = anytop::dataset::PreprocessOptions::new(vec![], PathBuf::new());
    let p = anytop::dataset::preprocess::process_files(rig, &mine, &po).unwrap();
    let k = p.entry.clips.iter().position(|c| c.source.ends_with(file)).unwrap_or_else(|| panic!("{file} not among {:?}", p.entry.clips));
    let c = p.cond;
    Rig {
        names: c.joint_names.clone(),
        parents: c.parents.clone(),
        offsets: c.offsets.rows().into_iter().map(|r| [r[0] as f64, r[1] as f64, r[2] as f64]).collect(),
        foot: c.foot_joints.clone(),
        clip: p.clips[k].clone(),
    }
}

fn skating(clip: &Array3<f32>, h: f64) -> f64 {
    let (f, j, _) = clip.dim();
    let k = anytop::eval::quality::Kinematics::from_features(clip.as_standard_layout().as_slice().unwrap(), f, j);
    k.contact_speed.iter().sum::<f64>() / k.contacts.iter().sum::<u32>().max(1) as f64 / h
}

/// The foot groups' top joints (foot joints without a foot ancestor).
fn tops(r: &Rig) -> Vec<usize> {
    r.foot
        .iter()
        .copied()
        .filter(|&j| {
            let mut a = r.parents[j];
            while a >= 0 {
                if r.foot.contains(&(a as usize)) {
                    return false;
                }
                a = r.parents[a as usize];
            }
            true
        })
        .collect()
}

/// Make the clip skate (the body drifts sideways, the feet with it: `drift` rig heights per frame), bend
/// every leg (hip / knee / foot by ±20°, so that a pin has room to move), recompute the non-root position
/// and velocity channels from the resulting pose (the clip is self-consistent), and set the contacts: foot
/// group `g` in contact on the windows `windows[g % len]`, nowhere else.
fn skate(r: &mut Rig, drift: f32, windows: &[Vec<(usize, usize)>]) {
    skate_bent(r, drift, windows, 1.0)
}

/// [`skate`] with the legs' bend scaled by `bend` (0: as straight as the clip has them).
fn skate_bent(r: &mut Rig, drift: f32, windows: &[Vec<(usize, usize)>], bend: f64) {
    use anytop::math::Quat;
    let nf = r.clip.shape()[0];
    let nj = r.names.len();
    let h = rest_height(&r.parents, &r.offsets) as f32;
    for f in 0..nf {
        r.clip[[f, 0, 9]] += drift * h * ((f as f32) * 0.05).cos();
        r.clip[[f, 0, 11]] += 0.7 * drift * h;
    }
    let children = anytop::skeleton::children_of(&r.parents);
    let tops = tops(r);
    for &t in &tops {
        let k1 = r.parents[t];
        let k0 = if k1 > 0 { r.parents[k1 as usize] } else { -1 };
        for (j, deg) in [(k0, -20.0f64), (k1, 40.0), (t as i64, -20.0)] {
            if j <= 0 {
                continue;
            }
            let bend = Quat::from_angle_axis((bend * deg).to_radians(), [1.0, 0.0, 0.0]);
            for &c in &children[j as usize] {
                for f in 0..nf {
                    let d: Vec<f64> = (3..9).map(|k| r.clip[[f, c, k]] as f64).collect();
                    let q = Quat::from_cont6d([d[0], d[1], d[2], d[3], d[4], d[5]]) * bend;
                    for (k, v) in q.to_cont6d().iter().enumerate() {
                        r.clip[[f, c, 3 + k]] = *v as f32;
                    }
                }
            }
        }
    }
    // position and velocity channels of the bent, drifting pose
    let flat: Vec<f64> = r.clip.iter().map(|&v| v as f64).collect();
    let (heading, root) = anytop::motion::recover::root_trajectory(&flat, nj).unwrap();
    let p = fk_positions(r.clip.view(), &r.names, &r.parents, &r.offsets).unwrap();
    for f in 0..nf {
        for j in 1..nj {
            let x = p[f * nj + j];
            let rel = heading[f].rotate([x[0] - root[f][0], x[1], x[2] - root[f][2]]);
            let g = if f + 1 < nf { f + 1 } else { f };
            let v = heading[g].rotate(anytop::math::sub(p[g * nj + j], p[(g.max(1) - 1) * nj + j]));
            for k in 0..3 {
                r.clip[[f, j, k]] = rel[k] as f32;
                r.clip[[f, j, 9 + k]] = v[k] as f32;
            }
        }
        for j in 0..nj {
            r.clip[[f, j, 12]] = 0.0;
        }
    }
    for (g, &t) in tops.iter().enumerate() {
        for &(s, e) in &windows[g % windows.len()] {
            for f in s..e.min(nf) {
                for d in anytop::skeleton::subtree(&r.parents, t).into_iter().filter(|d| r.foot.contains(d)) {
                    r.clip[[f, d, 12]] = 1.0;
                }
            }
        }
    }
}

/// Whether joint `j` is on a leg: a foot joint lies below it or below one of its `chain_bones + 1` ancestors.
fn leg_joint(r: &Rig, opts: &FootCleanup, j: usize) -> bool {
    let mut a = j as i64;
    for _ in 0..=opts.chain_bones + 1 {
        if a < 0 {
            return false;
        }
        if anytop::skeleton::subtree(&r.parents, a as usize).iter().any(|d| r.foot.contains(d)) {
            return true;
        }
        a = r.parents[a as usize];
    }
    false
}

/// The checks of the issue: every plant holds its foot within 1 % of the rig height, no joint ends below
/// min(0, its height before), frames away from every contact (more than the blend) are unchanged, joints off
/// the legs move only with the root; at least `min_planted` of the contact frames are planted. Returns the skating before and after, the report and the cleaned clip.
fn check(r: &Rig, opts: &FootCleanup, min_planted: f64) -> (f64, f64, FootReport, Array3<f32>) {
    let h = rest_height(&r.parents, &r.offsets);
    let (out, rep) = clean_feet(&r.clip, &r.names, &r.parents, &r.offsets, &r.foot, opts).unwrap();
    let nf = r.clip.shape()[0];
    let nj = r.names.len();
    assert!(!rep.segments.is_empty(), "nothing planted");
    assert!(rep.planted_frames as f64 >= min_planted * rep.contact_frames as f64, "only {} of {} contact frames planted", rep.planted_frames, rep.contact_frames);
    let before = fk_positions(r.clip.view(), &r.names, &r.parents, &r.offsets).unwrap();
    let after = fk_positions(out.view(), &r.names, &r.parents, &r.offsets).unwrap();
    for s in &rep.segments {
        for d in anytop::skeleton::subtree(&r.parents, s.joint).into_iter().filter(|d| r.foot.contains(d)) {
            let m = (s.start..s.end).fold([0.0; 3], |m, f| anytop::math::add(m, after[f * nj + d]));
            let m = anytop::math::scale(m, 1.0 / (s.end - s.start) as f64);
            for f in s.start..s.end {
                let e = anytop::math::norm(anytop::math::sub(after[f * nj + d], m));
                assert!(e <= 0.01 * h, "{} frame {f} (plant {}..{}) moves {:.4} rig heights from its pin", r.names[d], s.start, s.end, e / h);
            }
        }
    }
    for i in 0..nf * nj {
        let floor = before[i][1].min(0.0) - 1e-6 * h;
        assert!(after[i][1] >= floor, "{} frame {} pushed below the ground: {} < {}", r.names[i % nj], i / nj, after[i][1], before[i][1].min(0.0));
    }
    // frames with no contact and further than the blend from every plant keep their features exactly
    let near_contact = |f: usize| {
        let lo = f.saturating_sub(opts.blend + 1);
        let hi = (f + opts.blend + 2).min(nf);
        (lo..hi).any(|g| (0..nj).any(|j| r.clip[[g, j, 12]] > 0.5))
    };
    let mut untouched = 0;
    for f in 0..nf {
        if near_contact(f) {
            continue;
        }
        untouched += 1;
        for j in 0..nj {
            for c in 0..13 {
                assert_eq!(out[[f, j, c]].to_bits(), r.clip[[f, j, c]].to_bits(), "frame {f} joint {} channel {c} changed outside the contacts", r.names[j]);
            }
        }
    }
    assert!(untouched > 0, "the test needs frames without contact");
    // contact labels are only ever cleared, and only where the cleaned foot moves (the data's labelling rule)
    // or steps from one plant to the next (the blends of two plants of its foot overlap there)
    let stepping = |f: usize, j: usize| {
        let mine: Vec<&anytop::motion::feet::Segment> = rep.segments.iter().filter(|s| anytop::skeleton::subtree(&r.parents, s.joint).contains(&j)).collect();
        mine.iter().any(|a| mine.iter().any(|b| a.end <= f && f < a.end + opts.blend && b.start > f && b.start <= f + opts.blend))
    };
    let mut cleared = 0;
    for f in 0..nf {
        for j in 0..nj {
            let (a, b) = (r.clip[[f, j, 12]], out[[f, j, 12]]);
            assert!(b <= a, "frame {f} joint {}: contact label set by the clean-up", r.names[j]);
            if b < a {
                cleared += 1;
                let (p, q) = if f + 1 < nf { (f, f + 1) } else { (f - 1, f) };
                let d = anytop::math::sub(after[q * nj + j], after[p * nj + j]);
                let still = anytop::math::dot(d, d) <= anytop::motion::process::FOOT_CONTACT_VEL_THRESH
                    && after[q * nj + j][1].abs() <= anytop::motion::process::FOOT_CONTACT_HEIGHT_THRESH;
                assert!(!still || stepping(f, j), "frame {f} joint {}: label cleared although the cleaned foot rests", r.names[j]);
            }
        }
    }
    assert_eq!(cleared, rep.labels_cleared);
    // joints that are no leg or foot keep their pose: only their horizontal velocity channels change, by what
    // the root's does (the slide taken off the root's path moves every joint with it)
    for f in 0..nf {
        let dx = [out[[f, 0, 9]] - r.clip[[f, 0, 9]], out[[f, 0, 11]] - r.clip[[f, 0, 11]]];
        for j in 1..nj {
            if leg_joint(r, opts, j) {
                continue;
            }
            for c in (0..13).filter(|&c| c != 9 && c != 11) {
                assert_eq!(out[[f, j, c]].to_bits(), r.clip[[f, j, c]].to_bits(), "{} frame {f} channel {c} changed but is no leg joint", r.names[j]);
            }
            for (k, c) in [9, 11].into_iter().enumerate() {
                let d = out[[f, j, c]] - r.clip[[f, j, c]];
                assert!((d - dx[k]).abs() <= 1e-6 * (1.0 + r.clip[[f, j, c]].abs()), "{} frame {f} channel {c} changed by {d}, the root's by {}", r.names[j], dx[k]);
            }
        }
    }
    if !opts.slide_root {
        // the body's path as it was: the root's horizontal velocity channels untouched
        assert_eq!(rep.root_shift, 0.0);
        for f in 0..nf {
            for c in [9, 11] {
                assert_eq!(out[[f, 0, c]].to_bits(), r.clip[[f, 0, c]].to_bits(), "frame {f}: root channel {c} changed with slide_root off");
            }
        }
    }
    (skating(&r.clip, h), skating(&out, h), rep, out)
}

#[test]
fn pinned_feet_stay_put_on_a_skating_biped() {
    let mut r = rig("biped__Idle.bvh");
    let nf = r.clip.shape()[0];
    assert!(nf >= 60, "{nf} frames");
    assert!(!r.foot.is_empty());
    // left and right feet with long and short contacts, and frames with none
    skate(&mut r, 0.0015, &[vec![(5, 25), (40, 43), (50, nf - 20)], vec![(0, 12), (30, 45)]]);
    let (before, after, ..) = check(&r, &FootCleanup::default(), 0.5);
    eprintln!("biped skating {before:.5} -> {after:.5} rig heights/frame");
    assert!(after < 0.5 * before, "skating {before} -> {after}");
}

#[test]
fn pinned_feet_stay_put_on_a_hexapod() {
    let mut r = rig("hexapod__Idle.bvh");
    let nf = r.clip.shape()[0];
    assert!(nf > 60, "{nf} frames");
    assert_eq!(tops(&r).len(), 6);
    skate(&mut r, 0.0015, &[vec![(5, 20)], vec![(10, 30)], vec![(0, 8), (25, 45)], vec![(30, 48)]]);
    let (before, after, ..) = check(&r, &FootCleanup::default(), 0.5);
    eprintln!("hexapod skating {before:.5} -> {after:.5} rig heights/frame");
    // the hexapod's idle swings its feet (~1.6 % of its low height per frame): only the slow stretches of
    // the contact windows become plants (the wander rule), the rest keeps its motion
    assert!(after < 0.8 * before, "skating {before} -> {after}");
    // no contacts: nothing changes
    let mut still = rig("hexapod__Idle.bvh");
    for f in 0..nf {
        for j in 0..still.names.len() {
            still.clip[[f, j, 12]] = 0.0;
        }
    }
    let (out, rep) = clean_feet(&still.clip, &still.names, &still.parents, &still.offsets, &still.foot, &FootCleanup::default()).unwrap();
    assert!(rep.segments.is_empty());
    assert_eq!(out, still.clip);
}

#[test]
fn bad_inputs_are_errors() {
    let r = rig("biped__Idle.bvh");
    let short = r.clip.slice(ndarray::s![.., ..3, ..]).to_owned();
    assert!(clean_feet(&short, &r.names, &r.parents, &r.offsets, &r.foot, &FootCleanup::default()).is_err());
    assert!(clean_feet(&r.clip, &r.names, &r.parents, &r.offsets, &[999], &FootCleanup::default()).is_err());
    // a one-frame clip and an empty foot list are fine
    let one = r.clip.slice(ndarray::s![..1, .., ..]).to_owned();
    assert!(clean_feet(&one, &r.names, &r.parents, &r.offsets, &r.foot, &FootCleanup::default()).is_ok());
    let (out, _) = clean_feet(&r.clip, &r.names, &r.parents, &r.offsets, &[], &FootCleanup::default()).unwrap();
    assert_eq!(out, r.clip);
}

/// A foot the model keeps "in contact" while the body carries it far: several plants, and between two of
/// them the foot steps on an arc (higher than both pins mid-step) with its contact labels cleared, instead
/// of sliding along the ground from pin to pin.
#[test]
fn a_long_sliding_contact_becomes_plants_and_lifted_steps() {
    let mut r = rig("biped__Idle.bvh");
    let nf = r.clip.shape()[0];
    skate(&mut r, 0.01, &[vec![(5, nf - 5)], vec![(5, nf - 5)]]);
    // the pins alone: with the root's slide taken off first, both feet would stand still on one plant each
    let opts = FootCleanup { slide_root: false, ..FootCleanup::default() };
    let (out, rep) = clean_feet(&r.clip, &r.names, &r.parents, &r.offsets, &r.foot, &opts).unwrap();
    let nj = r.names.len();
    let after = fk_positions(out.view(), &r.names, &r.parents, &r.offsets).unwrap();
    let mut steps = 0;
    for a in &rep.segments {
        let Some(b) = rep.segments.iter().find(|b| b.joint == a.joint && b.start == a.end + opts.blend) else { continue };
        steps += 1;
        let mid = a.end + opts.blend / 2;
        let y = after[mid * nj + a.joint][1];
        assert!(y > a.pin[1].max(b.pin[1]), "{} mid-step at {y}, pins at {} and {}", r.names[a.joint], a.pin[1], b.pin[1]);
        for f in a.end..b.start {
            for d in anytop::skeleton::subtree(&r.parents, a.joint).into_iter().filter(|d| r.foot.contains(d)) {
                assert_eq!(out[[f, d, 12]], 0.0, "frame {f} joint {}: still in contact mid-step", r.names[d]);
            }
        }
    }
    assert!(steps >= 2, "expected steps between plants, found {steps} ({} plants)", rep.segments.len());
}

/// A contact the body carries faster than the strict plant bound allows (the data's absolute contact rule
/// still passes it): no plant fits `wander`, so without the loose bound the foot slides on, labelled in
/// contact; with it the foot is planted in short plants that hold, and skates less.
#[test]
fn a_fast_sliding_contact_is_planted_within_the_loose_bound() {
    let mut r = rig("biped__Idle.bvh");
    let nf = r.clip.shape()[0];
    let h = rest_height(&r.parents, &r.offsets);
    skate(&mut r, 0.05, &[vec![(12, nf - 12)], vec![(12, nf - 12)]]);
    // the pins alone (the body's path kept), so that the feet travel as the body carries them
    let strict = FootCleanup { loose_wander: 0.0, slide_root: false, ..FootCleanup::default() };
    let (_, rs) = clean_feet(&r.clip, &r.names, &r.parents, &r.offsets, &r.foot, &strict).unwrap();
    let loose = FootCleanup { slide_root: false, ..FootCleanup::default() };
    assert!(loose.loose_wander > loose.wander);
    // short plants with a step between each two: about half the frames can be planted
    let (before, after, rl, _) = check(&r, &loose, 0.4);
    eprintln!("fast slide: planted {} (strict) vs {} (loose) of {} contact frames; skating {before:.5} -> {after:.5}", rs.planted_frames, rl.planted_frames, rl.contact_frames);
    assert!(rl.planted_frames >= rs.planted_frames + rl.contact_frames / 4, "the loose bound planted {} frames, the strict {}", rl.planted_frames, rs.planted_frames);
    assert!(after < 0.5 * before, "skating {before} -> {after} ({h} rig height)");
}

/// Mean distance, over frames and foot joints, between the root-relative positions of two clips of one rig,
/// in rig heights: how far the feet moved on the body, whatever the root's path did.
fn feet_moved(r: &Rig, a: &Array3<f32>, b: &Array3<f32>) -> f64 {
    let nj = r.names.len();
    let pa = fk_positions(a.view(), &r.names, &r.parents, &r.offsets).unwrap();
    let pb = fk_positions(b.view(), &r.names, &r.parents, &r.offsets).unwrap();
    let rel = |p: &[[f64; 3]], i: usize| anytop::math::sub(p[i], p[i - i % nj]);
    let feet: Vec<usize> = (0..pa.len()).filter(|i| r.foot.contains(&(i % nj))).collect();
    let sum: f64 = feet.iter().map(|&i| anytop::math::norm(anytop::math::sub(rel(&pa, i), rel(&pb, i)))).sum();
    sum / feet.len() as f64 / rest_height(&r.parents, &r.offsets)
}

/// The body slides with its feet (the model's ice skating): the slide the planted feet share is taken off
/// the root's path, so the feet stand still while the legs keep the model's pose, where the pins alone
/// bend the legs to hold the feet against the body's drift. Feet that do not slide leave the root alone.
#[test]
fn a_shared_slide_moves_the_root_not_the_legs() {
    let mut r = rig("biped__Idle.bvh");
    let h = rest_height(&r.parents, &r.offsets);
    let drift = 0.01;
    let windows = [vec![(5, 45)], vec![(5, 45)]];
    skate(&mut r, drift, &windows);
    let (before, after, rep, out_s) = check(&r, &FootCleanup::default(), 0.8);
    let pins = FootCleanup { slide_root: false, ..FootCleanup::default() };
    let (out_p, rep_p) = clean_feet(&r.clip, &r.names, &r.parents, &r.offsets, &r.foot, &pins).unwrap();
    let (moved_s, moved_p) = (feet_moved(&r, &r.clip, &out_s), feet_moved(&r, &r.clip, &out_p));
    // the drift `skate` adds over the contact window's frames: the most the root's path can move
    let carried: f64 = (6..45).map(|f| drift as f64 * (((f as f64) * 0.05).cos().powi(2) + 0.49).sqrt()).sum::<f64>();
    eprintln!(
        "shared slide: skating {before:.5} -> {after:.5} (pins alone {:.5}); feet moved on the body {moved_s:.4} vs {moved_p:.4} rig heights; root path moved {:.3} of at most {carried:.3} rig heights ({} plants vs {})",
        skating(&out_p, h),
        rep.root_shift / h,
        rep.segments.len(),
        rep_p.segments.len()
    );
    assert!(after < 0.2 * before, "skating {before} -> {after}");
    assert!(after < skating(&out_p, h), "skating {after} with the root's slide taken off, {} with the pins alone", skating(&out_p, h));
    assert!(rep.root_shift > 0.5 * carried * h && rep.root_shift < 1.2 * carried * h, "root path moved {} rig heights, the feet were carried {carried}", rep.root_shift / h);
    assert_eq!(rep_p.root_shift, 0.0);
    // the same contacts on feet that stay where they are: the root keeps its path
    let mut still = rig("biped__Idle.bvh");
    skate(&mut still, 0.0, &windows);
    let (out0, rep0) = clean_feet(&still.clip, &still.names, &still.parents, &still.offsets, &still.foot, &FootCleanup::default()).unwrap();
    let moved_0 = feet_moved(&still, &still.clip, &out0);
    eprintln!("standing: feet moved {moved_0:.4}, root path {:.4} rig heights", rep0.root_shift / h);
    assert!(
        moved_s - moved_0 < 0.5 * (moved_p - moved_0),
        "the feet moved {moved_s} rig heights on the body with the root's slide taken off, {moved_p} with the pins alone ({moved_0} standing)"
    );
    assert!(rep0.root_shift < 0.2 * rep.root_shift, "standing feet moved the root's path by {} rig heights", rep0.root_shift / h);
}

/// A body that bobs a little while its feet are planted: the pins hold the feet horizontally, and vertically
/// each foot keeps the model's own height within `vertical_give` of its pin's (held flat with a give of 0).
#[test]
fn a_planted_foot_keeps_its_own_small_vertical_motion() {
    let mut r = rig("biped__Idle.bvh");
    let nf = r.clip.shape()[0];
    let h = rest_height(&r.parents, &r.offsets);
    // the root rises and falls by 0.3 % of the rig height, the feet with it (`skate` recomputes the channels),
    // 5 % above the ground so that no pin is raised by the ground rule
    for f in 0..nf {
        r.clip[[f, 0, 1]] += (h * (0.05 + 0.003 * (0.6 * f as f64).sin())) as f32;
    }
    skate(&mut r, 0.0015, &[vec![(5, 25), (40, nf - 20)], vec![(0, 20), (30, nf - 20)]]);
    let (before, after, rep, out) = check(&r, &FootCleanup::default(), 0.5);
    assert!(after < 0.5 * before, "skating {before} -> {after}");
    let flat_opts = FootCleanup { vertical_give: 0.0, ..FootCleanup::default() };
    let (flat, rep_flat) = clean_feet(&r.clip, &r.names, &r.parents, &r.offsets, &r.foot, &flat_opts).unwrap();
    // a negative or NaN give holds the feet flat, as 0 does (no panic)
    for give in [-1.0, f64::NAN] {
        let (out_g, _) = clean_feet(&r.clip, &r.names, &r.parents, &r.offsets, &r.foot, &FootCleanup { vertical_give: give, ..FootCleanup::default() }).unwrap();
        assert_eq!(out_g, flat, "give {give}");
    }
    let spans = |rep: &FootReport| rep.segments.iter().map(|s| (s.joint, s.start, s.end)).collect::<Vec<_>>();
    assert_eq!(spans(&rep), spans(&rep_flat), "the give changed the plants");
    let nj = r.names.len();
    let give = FootCleanup::default().vertical_give * h;
    let [raw, own, held] = [&r.clip, &out, &flat].map(|c| fk_positions(c.view(), &r.names, &r.parents, &r.offsets).unwrap());
    let (mut kept, mut clamped, mut frames, mut own_range, mut flat_range) = (0, 0, 0, 0.0f64, 0.0f64);
    for s in &rep.segments {
        let range = |p: &[[f64; 3]]| {
            let ys = (s.start..s.end).map(|f| p[f * nj + s.joint][1]);
            ys.clone().fold(f64::NEG_INFINITY, f64::max) - ys.fold(f64::INFINITY, f64::min)
        };
        own_range = own_range.max(range(&own) / h);
        flat_range = flat_range.max(range(&held) / h);
        for f in s.start..s.end {
            let i = f * nj + s.joint;
            // held flat the foot sits at the pin's height; with the give it keeps its own within `give` of it
            let (flat_change, own_change) = ((held[i][1] - raw[i][1]).abs(), (own[i][1] - raw[i][1]).abs());
            assert!(
                own_change <= (flat_change - give).max(0.0) + 1e-4 * h,
                "{} frame {f}: height changed by {own_change}, held flat by {flat_change} (give {give})",
                r.names[s.joint]
            );
            // and never further than the give from the pin's height (the flat pin's)
            assert!((own[i][1] - held[i][1]).abs() <= give + 1e-4 * h, "{} frame {f}: {} from the pin's height (give {give})", r.names[s.joint], own[i][1] - held[i][1]);
            kept += (own_change < 1e-4 * h && flat_change > 0.2 * give) as usize;
            clamped += (flat_change > give + 1e-3 * h && own_change > 0.5 * (flat_change - give)) as usize;
            frames += 1;
        }
    }
    eprintln!("bobbing body: {kept} of {frames} planted frames keep their own height where held flat they would not, {clamped} clamped to the band; height range over a plant {own_range:.4} vs {flat_range:.4} rig heights");
    assert!(flat_range < 0.0005, "held flat, a planted foot's height still ranges over {flat_range} rig heights");
    assert!(own_range > 0.004, "with the give the planted feet's height ranges over {own_range} rig heights only");
    assert!(kept * 4 >= frames, "only {kept} of {frames} planted frames keep the foot's own height");
    assert!(clamped > 0, "no planted frame was clamped to the band: the test does not reach the give's edge");
}

/// Legs almost straight while the body carries the feet along (no root slide taken off) and bobs: a plant
/// whose pin is past the leg's reach on one of its frames would leave the foot short of its target there
/// (0.0038 rig heights with the reach rule taken out). The plant rule keeps every plant within reach, so
/// every planted foot meets its target, and the stretched legs plant for fewer frames than bent ones. (Its
/// second half, where the pin holds the foot, differs from the pin by at most the vertical give and does
/// not bind here: with the foot moving rigidly with the hip the pin is the farther of the two; the next test
/// makes it bind.)
#[test]
fn plants_of_stretched_legs_stay_within_reach() {
    let opts = FootCleanup { slide_root: false, ..FootCleanup::default() };
    let planted = |bend: f64| {
        let mut r = rig("biped__Idle.bvh");
        let nf = r.clip.shape()[0];
        let h = rest_height(&r.parents, &r.offsets);
        for f in 0..nf {
            r.clip[[f, 0, 1]] += (h * (0.05 + 0.004 * (0.6 * f as f64).sin())) as f32;
        }
        skate_bent(&mut r, 0.004, &[vec![(5, nf - 5)], vec![(8, nf - 8)]], bend);
        let (_, rep) = clean_feet(&r.clip, &r.names, &r.parents, &r.offsets, &r.foot, &opts).unwrap();
        eprintln!("bend {bend}: planted {} of {} contact frames, largest miss {:.6} rig heights", rep.planted_frames, rep.contact_frames, rep.max_pin_error / h);
        assert!(rep.planted_frames > 0, "bend {bend}: nothing planted");
        assert!(rep.max_pin_error <= 1e-3 * h, "bend {bend}: a planted foot is {:.4} rig heights short of its target", rep.max_pin_error / h);
        rep.planted_frames
    };
    let (stretched, bent) = (planted(0.15), planted(1.0));
    eprintln!("planted frames: stretched legs {stretched}, bent {bent}");
    assert!(stretched < bent, "stretched legs planted {stretched} frames, bent ones {bent}: the reach rule did not act");
}

/// The reach rule's second half: where the pin holds the foot (the pin at the foot's own height, within the
/// vertical give) must be within reach too. A body that sinks steadily while it carries its stretched legs
/// along: over a plant, the last frames have the hip lowest and furthest from the pin horizontally, and the
/// foot below the pin's height, so the held target is further from the hip than the pin itself. Every
/// planted foot must still meet its target (with the second half taken out, the plants grow over those
/// frames: 78 planted frames instead of 59 at the slowest sink, a foot 0.0037 rig heights short).
#[test]
fn plants_of_a_sinking_body_stay_within_reach_where_the_pin_holds_the_foot() {
    let opts = FootCleanup { slide_root: false, ..FootCleanup::default() };
    for sink in [0.0003, 0.0006, 0.001] {
        let mut r = rig("biped__Idle.bvh");
        let nf = r.clip.shape()[0];
        let h = rest_height(&r.parents, &r.offsets);
        for f in 0..nf {
            r.clip[[f, 0, 1]] += (h * (0.05 + sink * (nf - f) as f64)) as f32;
        }
        skate_bent(&mut r, 0.004, &[vec![(5, nf - 5)], vec![(8, nf - 8)]], 0.15);
        let (_, rep) = clean_feet(&r.clip, &r.names, &r.parents, &r.offsets, &r.foot, &opts).unwrap();
        eprintln!("sink {sink}: planted {} of {} contact frames, largest miss {:.6} rig heights", rep.planted_frames, rep.contact_frames, rep.max_pin_error / h);
        assert!(rep.planted_frames > 0, "sink {sink}: nothing planted");
        assert!(rep.max_pin_error <= 1e-3 * h, "sink {sink}: a planted foot is {:.4} rig heights short of its target", rep.max_pin_error / h);
    }
}
