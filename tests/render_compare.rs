//! `render --compare`: several clips side by side in one GIF, one camera scale (each its own when their units
//! differ), labelled.

use anytop::render::{render_frames, render_panels, write_gif_panels, RenderOptions, StickClip, BACKGROUND, GRID, JOINT};

/// A vertical pole of `len` units walking along +x.
fn pole(frames: usize, len: f64, fps: f64) -> StickClip {
    let mut positions = Vec::new();
    for f in 0..frames {
        let x = f as f64 * 0.01 * len;
        positions.push([x, 0.0, 0.0]);
        positions.push([x, len, 0.0]);
    }
    StickClip { parents: vec![-1, 0], positions, num_frames: frames, fps, contacts: None, bone_colour: vec![0, 0] }
}

/// Rows (top, bottom) of the pixels that are neither background nor grid in columns `x0..x1` of a frame.
fn drawn_rows(px: &[u8], width: usize, x0: usize, x1: usize) -> (usize, usize) {
    let rows: Vec<usize> = (0..px.len() / width).filter(|&y| (x0..x1).any(|x| ![BACKGROUND, GRID, JOINT].contains(&px[y * width + x]))).collect();
    (*rows.first().unwrap(), *rows.last().unwrap())
}

#[test]
fn one_clip_renders_as_before_and_panels_share_the_scale() {
    let opts = RenderOptions { width: 160, height: 120, ..Default::default() };
    let a = pole(20, 1.0, 30.0);
    let (single, d1) = render_frames(&a, &opts).unwrap();
    let (alone, d2) = render_panels(&[&a], &[], &opts).unwrap();
    assert_eq!((single.clone(), d1), (alone, d2));
    // a pole half as tall beside it is drawn half as tall: one scale for both panels
    let b = pole(20, 0.5, 30.0);
    let (frames, _) = render_panels(&[&a, &b], &[], &opts).unwrap();
    assert_eq!(frames.len(), single.len());
    assert_eq!(frames[0].len(), 2 * 160 * 120);
    let (t0, b0) = drawn_rows(&frames[0], 320, 0, 160);
    let (t1, b1) = drawn_rows(&frames[0], 320, 160, 320);
    let (ha, hb) = ((b0 - t0) as f64, (b1 - t1) as f64);
    assert!((hb / ha - 0.5).abs() < 0.1, "heights {ha} and {hb} px");
    // alone, the short pole fills its panel
    let (own, _) = render_frames(&b, &opts).unwrap();
    let (t2, b2) = drawn_rows(&own[0], 160, 0, 160);
    assert!((b2 - t2) as f64 > 1.5 * hb);
    assert!(anytop::render::shares_scale(&[&a, &b]));
}

/// A generated clip in the model's units beside the user's centimetre BVH: one shared scale would draw the
/// small one as a dot, so each panel is framed on its own clip (and the CLI warns).
#[test]
fn clips_in_different_units_are_each_framed_on_their_own() {
    let opts = RenderOptions { width: 160, height: 120, ..Default::default() };
    let (small, large) = (pole(20, 1.8, 30.0), pole(20, 180.0, 30.0));
    assert!(!anytop::render::shares_scale(&[&small, &large]));
    let (frames, _) = render_panels(&[&small, &large], &[], &opts).unwrap();
    let (t0, b0) = drawn_rows(&frames[0], 320, 0, 160);
    let (t1, b1) = drawn_rows(&frames[0], 320, 160, 320);
    let (hs, hl) = ((b0 - t0) as f64, (b1 - t1) as f64);
    assert!(hs > 0.8 * hl && hs < 1.25 * hl, "heights {hs} and {hl} px: the small clip is not framed on its own");
    let (own, _) = render_frames(&small, &opts).unwrap();
    let (t2, b2) = drawn_rows(&own[0], 160, 0, 160);
    assert!(((b2 - t2) as f64 - hs).abs() <= 2.0, "alone {} px, beside the large clip {hs} px", b2 - t2);
}

/// The units are judged by the body's size, not by the clip's vertical extent: a pole lying on the ground
/// and crawling 20 of its lengths away shares the scale of a standing one of the same length (by their
/// vertical extents they differ ~1000x), and not of one 100x longer.
#[test]
fn a_lying_travelling_clip_shares_the_scale_of_a_standing_one() {
    let frames = 40;
    let mut positions = Vec::new();
    for f in 0..frames {
        let x = f as f64 * 0.5 * 1.8;
        positions.push([x, 0.0, 0.0]);
        positions.push([x + 1.8, 0.001, 0.0]);
    }
    let lying = StickClip { parents: vec![-1, 0], positions, num_frames: frames, fps: 30.0, contacts: None, bone_colour: vec![0, 0] };
    let standing = pole(frames, 1.8, 30.0);
    assert!(anytop::render::shares_scale(&[&lying, &standing]));
    assert!((anytop::render::size_ratio(&[&lying, &standing]) - 1.0).abs() < 0.01);
    assert!(!anytop::render::shares_scale(&[&lying, &pole(frames, 180.0, 30.0)]));
}

#[test]
fn clips_of_different_lengths_and_rates_play_in_step_and_get_labels() {
    let opts = RenderOptions { width: 160, height: 120, ..Default::default() };
    // 2 s at 30 fps beside 3 s at 60 fps: 3 s of GIF at the first clip's rate
    let (a, b) = (pole(60, 1.0, 30.0), pole(180, 1.0, 60.0));
    let (frames, delay) = render_panels(&[&a, &b], &["gen".into(), "REAL 1".into()], &opts).unwrap();
    assert_eq!(delay, 7); // 30 fps capped at 25: every other frame, 1/15 s
    assert_eq!(frames.len(), 45);
    // the label is drawn in the top-left corner of each panel
    for x0 in [0, 160] {
        assert!((4..11).any(|y| (x0 + 4..x0 + 40).any(|x| frames[0][y * 320 + x] == JOINT)), "no label in panel at {x0}");
    }
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("cmp.gif");
    write_gif_panels(&[&a, &b], &[], &opts, &p).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    assert_eq!(u16::from_le_bytes([bytes[6], bytes[7]]), 320);
    assert!(render_panels(&[], &[], &opts).is_err());
}

#[test]
fn render_files_finds_a_dataset_clips_skeleton() {
    let tmp = tempfile::tempdir().unwrap();
    let bvh = tmp.path().join("bvh");
    anytop::synth::write_corpus(&bvh).unwrap();
    let data = tmp.path().join("data");
    let mut po = anytop::dataset::PreprocessOptions::new(vec![bvh.clone()], data.clone());
    po.progress = anytop::progress::Progress::none();
    anytop::dataset::preprocess(&po).unwrap();
    let m = anytop::dataset::Manifest::read(&data).unwrap();
    let clip = data.join(&m.skeletons[0].clips[0].file);
    let out = tmp.path().join("cmp.gif");
    let opts = RenderOptions::default();
    let warnings = anytop::render::render_files(&[clip.clone(), bvh.join("biped__Walk.bvh")], None, None, &[], &opts, &out).unwrap();
    assert!(out.exists());
    // a processed clip (normalised units) beside its source BVH (its own units, within 4x): no warning
    assert!(warnings.is_empty(), "{warnings:?}");
    // the same BVH in units 100x larger: each panel at its own scale, and the warning says so
    let mut big = anytop::bvh::read_bvh(bvh.join("biped__Walk.bvh")).unwrap();
    let nc = big.num_channels();
    for j in big.joints.clone() {
        big.joints.iter_mut().find(|k| k.name == j.name).unwrap().offset = anytop::math::scale(j.offset, 100.0);
        for (c, ch) in j.channels.iter().enumerate() {
            if matches!(ch, anytop::bvh::Channel::Position(_)) {
                big.motion.iter_mut().skip(j.first_channel + c).step_by(nc).for_each(|v| *v *= 100.0);
            }
        }
    }
    let big_path = tmp.path().join("biped_cm.bvh");
    anytop::bvh::write_bvh(&big, &big_path).unwrap();
    let warnings = anytop::render::render_files(&[clip.clone(), big_path], None, None, &[], &opts, &out).unwrap();
    assert!(warnings.len() == 1 && warnings[0].contains("own scale"), "{warnings:?}");
    // a .npy outside a dataset needs --skeleton
    let lone = tmp.path().join("lone.npy");
    std::fs::copy(&clip, &lone).unwrap();
    let e = anytop::render::render_files(&[lone], None, None, &[], &opts, &out).unwrap_err().to_string();
    assert!(e.contains("needs --skeleton"), "{e}");
}
