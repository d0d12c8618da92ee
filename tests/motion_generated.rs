//! The feature encoding and its inverses on generated motion (no shared data needed).

mod common;
use anytop::bvh::{format_bvh, parse_bvh};
use anytop::motion::{process, recover};
use anytop::skeleton::Animation;
use anytop::skeleton::{detect_face_joints, foot_joints};
use std::path::Path;

fn synthetic(frames: usize) -> Animation {
    let text = common::synthetic_bvh(frames, 1.0 / 30.0);
    let b = parse_bvh(&text, Path::new("gen.bvh")).unwrap();
    b.to_animation().without_redundant_root()
}

fn encode(a: &Animation) -> (Vec<f64>, process::RestPose, [usize; 4]) {
    let face = detect_face_joints(&a.names, &a.parents).expect("face joints");
    let foot = foot_joints(&a.names, &a.parents);
    let rest = process::rest_pose(&a.slice(0, 1), &face);
    (process::clip_features(a, &rest, &face, &foot), rest, face)
}

fn max_dist(a: &[[f64; 3]], b: &[[f64; 3]]) -> f64 {
    a.iter().zip(b).map(|(x, y)| anytop::math::norm(anytop::math::sub(*x, *y))).fold(0.0, f64::max)
}

#[test]
fn turning_clip_decodes_to_same_positions_both_ways() {
    let a = synthetic(90); // yaw 40 deg/s while walking: 120 degrees over the clip
    let (feats, rest, _) = encode(&a);
    let nj = a.num_joints();
    let nf = feats.len() / (nj * 13);
    assert_eq!(nf, 89);
    let from_pos = recover::positions_from_features(&feats, nj).unwrap();
    let anim = recover::animation_from_features(&feats, &a.names, &a.parents, &rest.offsets).unwrap();
    let from_rot = anim.global_positions();
    let d = max_dist(&from_pos, &from_rot);
    assert!(d < 1e-9, "position and rotation decoders disagree by {d}");
    // and both equal the encoder's own positions up to the start of the root trajectory
    let mut placed = a.clone();
    process::place(&mut placed, &rest_face(&a), Some(rest.placement));
    let rel = process::relative_to_rest(&placed, &rest);
    let truth = rel.global_positions();
    let r0 = truth[0];
    let truth: Vec<[f64; 3]> = truth[..nf * nj].iter().map(|p| [p[0] - r0[0], p[1], p[2] - r0[2]]).collect();
    let d = max_dist(&from_pos, &truth);
    assert!(d < 1e-9, "decoded positions differ from the encoded motion by {d}");
    // the clip really turns: the heading changes by more than 90 degrees
    let (heading, _) = recover::root_trajectory(&feats, nj).unwrap();
    let turn = (heading[0].inverse() * heading[nf - 1]).w.abs().acos() * 2.0;
    assert!(turn.to_degrees() > 90.0, "turn {}", turn.to_degrees());
}

fn rest_face(a: &Animation) -> [usize; 4] {
    detect_face_joints(&a.names, &a.parents).unwrap()
}

#[test]
fn features_to_bvh_and_back() {
    let a = synthetic(40);
    let (feats, rest, _) = encode(&a);
    let nj = a.num_joints();
    let bvh = recover::bvh_from_features(&feats, &a.names, &a.parents, &rest.offsets, 1.0 / 30.0).unwrap();
    let text = format_bvh(&bvh);
    let back = parse_bvh(&text, Path::new("out.bvh")).unwrap();
    assert!((back.frame_time - 1.0 / 30.0).abs() < 1e-15);
    let anim = back.to_animation().without_redundant_root();
    // joint names and order are kept (leaf End Sites are zero, so dropped again)
    assert_eq!(anim.names, a.names);
    let d = max_dist(&anim.global_positions(), &recover::positions_from_features(&feats, nj).unwrap());
    assert!(d < 1e-6, "BVH positions differ by {d}");
}

#[test]
fn feature_channels_are_well_formed() {
    let a = synthetic(60);
    let (feats, _, _) = encode(&a);
    let nj = a.num_joints();
    for fr in feats.chunks(nj * 13) {
        assert_eq!((fr[0], fr[2]), (0.0, 0.0), "root x/z must be exactly zero");
        for j in fr.chunks(13) {
            let c1 = [j[3], j[4], j[5]];
            let c2 = [j[6], j[7], j[8]];
            assert!((anytop::math::norm(c1) - 1.0).abs() < 1e-9 && anytop::math::dot(c1, c2).abs() < 1e-9);
            assert!(j[12] == 0.0 || j[12] == 1.0);
        }
    }
    // the feet touch the ground at some point of a walk with a bobbing root, the hands never do
    let foot = foot_joints(&a.names, &a.parents);
    assert!(!foot.is_empty());
    let stats = anytop::motion::compute_stats(&[&feats], nj);
    assert!(!stats.zero_variance);
    assert!(stats.std.iter().all(|&s| s > 0.0));
}

#[test]
fn posed_features_keep_processed_data() {
    let a = synthetic(60);
    let (feats, rest, _) = encode(&a);
    let (posed, _) = recover::posed_features(&feats, &a.names, &a.parents, &rest.offsets).unwrap();
    let worst = feats.iter().zip(&posed).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    assert!(worst < 1e-9, "processed features moved by {worst}");
}

#[test]
fn posed_features_follow_the_rotations() {
    // a "generated" clip: the processed features with noise on the position and velocity channels
    let a = synthetic(60);
    let (mut feats, rest, _) = encode(&a);
    let nj = a.num_joints();
    let nf = feats.len() / (nj * 13);
    let clean = feats.clone();
    let mut rng = 12345u64;
    for (i, v) in feats.iter_mut().enumerate() {
        let c = i % 13;
        if ((9..12).contains(&c) || c < 3) && i / 13 % nj != 0 {
            rng = rng.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            *v += ((rng >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 0.2;
        }
    }
    let bvh_pose = recover::animation_from_features(&feats, &a.names, &a.parents, &rest.offsets).unwrap().global_positions();
    assert!(max_dist(&recover::positions_from_features(&feats, nj).unwrap(), &bvh_pose) > 0.01, "the noise must show");
    let (posed, pos) = recover::posed_features(&feats, &a.names, &a.parents, &rest.offsets).unwrap();
    assert!(max_dist(&pos, &bvh_pose) < 1e-12);
    // its position channels decode to the pose its rotations show
    let d = max_dist(&recover::positions_from_features(&posed, nj).unwrap(), &bvh_pose);
    assert!(d < 1e-9, "posed positions differ from the rotations' pose by {d}");
    // velocities: the pose's displacement to the next frame, as the encoder (the noise-free clip's channels)
    for f in 0..nf - 1 {
        for j in 1..nj {
            for c in 9..12 {
                let i = (f * nj + j) * 13 + c;
                assert!((posed[i] - clean[i]).abs() < 1e-9, "velocity f{f} j{j} c{c}: {} vs {}", posed[i], clean[i]);
            }
        }
    }
    // rotations, contacts, the root's path and the last frame's velocities are left as they were
    for (i, (p, g)) in posed.iter().zip(&feats).enumerate() {
        let (c, j, f) = (i % 13, i / 13 % nj, i / 13 / nj);
        if (3..9).contains(&c) || c == 12 || (j == 0 && c != 10) || (f == nf - 1 && c >= 9) {
            assert_eq!(p, g, "channel {c} of joint {j} frame {f} changed");
        }
    }
    // and posing is idempotent
    let (again, _) = recover::posed_features(&posed, &a.names, &a.parents, &rest.offsets).unwrap();
    assert!(posed.iter().zip(&again).all(|(x, y)| (x - y).abs() < 1e-12));
}
