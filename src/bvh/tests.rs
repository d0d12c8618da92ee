use super::*;
use std::path::Path;

const SMALL: &str = "HIERARCHY\nROOT Hips\n{\n\tOFFSET 0 0 0\n\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n\tJOINT Spine\n\t{\n\t\tOFFSET 0 1 0\n\t\tCHANNELS 3 Xrotation Yrotation Zrotation\n\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0 0.5 0\n\t\t}\n\t}\n\tJOINT Tail\n\t{\n\t\tOFFSET 0 0 -1\n\t\tCHANNELS 6 Xposition Yposition Zposition Yrotation Xrotation Zrotation\n\t\tEnd Site\n\t\t{\n\t\t\tOFFSET 0 0 0\n\t\t}\n\t}\n}\nMOTION\nFrames: 2\nFrame Time: 0.0333333\n1 2 3 10 20 30 5 6 7 0.1 0.2 0.3 40 50 60\n1.5 2 3 10 20 30 5 6 7 0.1 0.2 0.3 40 50 60\n";

fn parse(s: &str) -> crate::Result<Bvh> {
    parse_bvh(s, Path::new("test.bvh"))
}

fn err(s: &str) -> String {
    parse(s).unwrap_err().to_string()
}

#[test]
fn parses_channels_end_sites_and_positions() {
    let b = parse(SMALL).unwrap();
    assert_eq!(b.joints.len(), 5);
    assert_eq!(b.num_channels(), 15);
    assert_eq!(b.num_frames, 2);
    assert!((b.frame_time - 0.0333333).abs() < 1e-12);
    assert_eq!(b.joints[2].name, "Spine_end_site");
    assert!(b.joints[2].end_site);
    assert_eq!(b.joints[3].euler_order(), Some([Axis::Y, Axis::X, Axis::Z]));
    let pose = b.to_animation();
    // zero-offset End Site dropped, the non-zero one kept as a joint
    assert_eq!(pose.names, vec!["Hips", "Spine", "Spine_end_site", "Tail"]);
    assert_eq!(pose.parents, vec![-1, 0, 1, 0]);
    // position channels of a non-root joint replace its offset
    assert_eq!(pose.positions[3], [0.1, 0.2, 0.3]);
    assert_eq!(pose.positions[1], [0.0, 1.0, 0.0]);
    assert_eq!(pose.positions[4], [1.5, 2.0, 3.0]);
    // per-joint Euler order: Spine is X Y Z
    let q = pose.rotations[1];
    let e = crate::math::euler_to_quat(&[Axis::X, Axis::Y, Axis::Z], [5.0, 6.0, 7.0]);
    assert!((q - e).norm() < 1e-12);
}

#[test]
fn crlf_tabs_and_compact_headers() {
    let s = SMALL.replace('\n', "\r\n").replace("Frame Time: 0.0333333", "Frame Time:.0083333").replace("Frames: 2", "Frames:2");
    let b = parse(&s).unwrap();
    assert!((b.frame_time - 0.0083333).abs() < 1e-12);
    assert_eq!(b.num_frames, 2);
    let s = SMALL.replace("Frame Time: 0.0333333", "Frame Time:0.1");
    assert!((parse(&s).unwrap().frame_time - 0.1).abs() < 1e-12);
}

#[test]
fn leaf_joint_without_end_site_keeps_sibling_parent() {
    let s = "HIERARCHY\nROOT R\n{\nOFFSET 0 0 0\nCHANNELS 3 Xposition Yposition Zposition\nJOINT A\n{\nOFFSET 1 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n}\nJOINT B\n{\nOFFSET -1 0 0\nCHANNELS 0\n}\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0 1 2 3\n";
    let b = parse(s).unwrap();
    assert_eq!(b.joints.iter().map(|j| j.parent).collect::<Vec<_>>(), vec![None, Some(0), Some(0)]);
    assert_eq!(b.num_channels(), 6);
}

#[test]
fn more_rows_than_frames_warns_and_uses_header() {
    let s = SMALL.replace("Frames: 2", "Frames: 1");
    let b = parse(&s).unwrap();
    assert_eq!(b.num_frames, 1);
    assert_eq!(b.motion.len(), 15);
    assert!(b.warnings[0].contains("1 motion row(s) beyond"), "{:?}", b.warnings);
}

#[test]
fn malformed_inputs_name_line_and_problem() {
    // truncated hierarchy
    let cut = &SMALL[..SMALL.find("JOINT Tail").unwrap()];
    assert!(err(cut).contains("never closed"), "{}", err(cut));
    // unbalanced braces
    let e = err(&SMALL.replace("}\nMOTION", "}\n}\nMOTION"));
    assert!(e.contains("unbalanced braces"), "{e}");
    // non-numeric value, with its line
    let e = err(&SMALL.replace("1.5 2 3", "1.5 abc 3"));
    assert!(e.starts_with("test.bvh:29:") && e.contains("'abc' is not a number"), "{e}");
    // NaN / inf
    assert!(err(&SMALL.replace("1.5 2 3", "1.5 nan 3")).contains("not finite"));
    assert!(err(&SMALL.replace("OFFSET 0 1 0", "OFFSET 0 inf 0")).contains("not finite"));
    // fewer rows than Frames
    let e = err(&SMALL.replace("Frames: 2", "Frames: 5"));
    assert!(e.contains("'Frames: 5' but only 2 rows"), "{e}");
    // zero frames
    assert!(err(&SMALL.replace("Frames: 2", "Frames: 0")).contains("zero frames"));
    // several roots
    let two = SMALL.replace("MOTION", "ROOT Other\n{\nOFFSET 0 0 0\n}\nMOTION");
    assert!(err(&two).contains("several ROOT"), "{}", err(&two));
    // wrong number of values in a row
    let e = err(&SMALL.replace("1.5 2 3 10", "1.5 2 3"));
    assert!(e.contains("has 14 values") && e.contains("15 channels"), "{e}");
    // bad channel names / counts
    assert!(err(&SMALL.replace("Xrotation Yrotation Zrotation", "Xrotation Yrotation Wrotation")).contains("unknown channel"));
    assert!(err(&SMALL.replace("CHANNELS 3 Xrotation Yrotation Zrotation", "CHANNELS 2 Xrotation Yrotation")).contains("2 rotation channels"));
    // no MOTION / empty / garbage
    assert!(err(&SMALL[..SMALL.find("MOTION").unwrap()]).contains("no MOTION"));
    assert!(err("").contains("empty file"));
    assert!(err("hello").contains("expected HIERARCHY"));
    assert!(err(&SMALL.replace("Frame Time: 0.0333333", "Frame Time: -1")).contains("positive"));
}

#[test]
fn write_read_round_trip_is_exact() {
    let b = parse(SMALL).unwrap();
    let text = format_bvh(&b);
    let b2 = parse(&text).unwrap();
    assert_eq!(b, b2);
    // awkward values survive exactly
    let mut b3 = b.clone();
    b3.motion[0] = 1.0 / 3.0;
    b3.motion[1] = -2.84217e-14;
    b3.motion[2] = 123456789.123;
    b3.frame_time = 1.0 / 120.0;
    let b4 = parse(&format_bvh(&b3)).unwrap();
    assert_eq!(b3, b4);
}

#[test]
fn from_animation_round_trips_rotations() {
    let b = parse(SMALL).unwrap();
    let pose = b.to_animation();
    let out = Bvh::from_animation(&pose, b.frame_time, [Axis::Z, Axis::Y, Axis::X], true);
    let back = parse(&format_bvh(&out)).unwrap().to_animation();
    assert_eq!(back.names[..4], pose.names[..]);
    for (a, c) in pose.rotations.iter().zip(&back.rotations) {
        assert!((*a - *c).norm().min((*a + *c).norm()) < 1e-9);
    }
    for (a, c) in pose.positions.iter().zip(&back.positions) {
        assert!(crate::math::norm(crate::math::sub(*a, *c)) < 1e-12);
    }
}
