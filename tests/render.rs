//! Stick-figure previews: pixels where the skeleton must be, the GIF container, and bad input.

use anytop::render::{render_frames, write_gif, RenderOptions, StickClip, BACKGROUND, CONTACT, FIRST_CHAIN, GRID};

/// A vertical two-bone rig standing on the ground, its foot in contact, `frames` static frames.
fn pole(frames: usize) -> StickClip {
    let pose = [[0.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 2.0, 0.0]];
    StickClip {
        parents: vec![-1, 0, 1],
        positions: (0..frames).flat_map(|_| pose).collect(),
        num_frames: frames,
        fps: 30.0,
        contacts: Some((0..frames).flat_map(|_| [true, false, false]).collect()),
        bone_colour: vec![0, 0, 1],
    }
}

#[test]
fn skeleton_pixels_are_where_the_bones_project() {
    let opts = RenderOptions { width: 200, height: 160, azimuth: 30.0, elevation: 20.0, max_fps: 25.0 };
    let (frames, delay) = render_frames(&pole(4), &opts).unwrap();
    // 30 fps source, at most 25 fps: every second frame, 2/30 s per GIF frame
    assert_eq!(frames.len(), 2);
    assert_eq!(delay, 7);
    let px = &frames[0];
    let at = |x: usize, y: usize| px[y * 200 + x];
    // the pole is vertical, so it projects onto a vertical line through the image centre (the framing is
    // symmetric about it); its two bones have two colours, lower bone below the centre
    let column: Vec<u8> = (0..160).map(|y| at(100, y)).collect();
    let lower = column.iter().position(|&c| c == FIRST_CHAIN).expect("lower bone drawn in the centre column");
    let upper = column.iter().position(|&c| c == FIRST_CHAIN + 1).expect("upper bone drawn in the centre column");
    assert!(upper < lower, "upper bone above the lower one on screen");
    // the foot joint (in contact) is a red dot at the bottom end of the pole
    let lowest_bone = column.iter().rposition(|&c| c == FIRST_CHAIN || c == CONTACT).unwrap();
    assert_eq!(column[lowest_bone], CONTACT, "foot contact drawn at the pole's foot: {column:?}");
    // away from the pole there is no bone colour, only background and the ground grid
    for x in [5, 40, 160, 195] {
        for y in 0..160 {
            assert!(matches!(at(x, y), BACKGROUND | GRID), "unexpected colour {} at ({x},{y})", at(x, y));
        }
    }
    assert!(px.contains(&GRID), "the ground grid is drawn");
}

#[test]
fn gif_file_has_the_frames_and_size() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("pole.gif");
    write_gif(&pole(10), &RenderOptions::default(), &p).unwrap();
    let mut d = gif::DecodeOptions::new();
    d.set_color_output(gif::ColorOutput::Indexed);
    let mut dec = d.read_info(std::fs::File::open(&p).unwrap()).unwrap();
    assert_eq!((dec.width(), dec.height()), (360, 270));
    let mut n = 0;
    while let Some(f) = dec.read_next_frame().unwrap() {
        assert!(f.buffer.iter().any(|&c| c >= FIRST_CHAIN));
        n += 1;
    }
    assert_eq!(n, 5);
}

#[test]
fn rendering_a_bvh_and_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    let bvh = tmp.path().join("walk.bvh");
    std::fs::write(&bvh, include_str!("data/two_bone.bvh")).unwrap();
    let gif = tmp.path().join("walk.gif");
    anytop::render::render_file(&bvh, None, None, &RenderOptions::default(), &gif).unwrap();
    assert!(std::fs::metadata(&gif).unwrap().len() > 100);
    // a .npy without its skeleton, and non-finite positions, are refused without writing a file
    let npy = tmp.path().join("clip.npy");
    anytop::io::write_npy(&npy, &ndarray::Array3::<f32>::zeros((5, 3, 13))).unwrap();
    let e = anytop::render::render_file(&npy, None, None, &RenderOptions::default(), &tmp.path().join("x.gif")).unwrap_err();
    assert!(e.to_string().contains("--skeleton"), "{e}");
    let mut c = pole(3);
    c.positions[4][1] = f64::NAN;
    let out = tmp.path().join("nan.gif");
    assert!(write_gif(&c, &RenderOptions::default(), &out).is_err());
    assert!(!out.exists());
}
