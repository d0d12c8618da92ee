//! Undoing the normalisation: a clip's features written back on its own rig (`sample --original-units`)
//! reproduce the clip's joint positions in the rig's units and facing, with the file's own header.

mod common;
use anytop::motion::retarget::OriginalRig;
use std::path::Path;

fn positions(b: &anytop::bvh::Bvh) -> (Vec<String>, Vec<[f64; 3]>) {
    let pose = b.to_animation();
    let a = pose.clone();
    (pose.names, a.global_positions())
}

fn round_trip(path: &Path, exact_source: bool, bind_rest: bool) {
    let mut po = anytop::dataset::PreprocessOptions::new(vec![], Default::default());
    po.allow_no_motion = true;
    po.bind_rest = bind_rest;
    let p = anytop::dataset::preprocess::process_files("rig", &[path.to_path_buf()], &po).unwrap();
    let c = &p.cond;
    let placement = anytop::motion::Placement { root_xz: p.entry.root_xz, scale: p.entry.scale, ground_height: p.entry.ground_height };
    let bind = p.entry.rest_pose_rule == anytop::dataset::preprocess::BIND_POSE_RULE;
    assert_eq!(bind, bind_rest, "{}", path.display());
    let rig = OriginalRig::load(Path::new(&p.entry.rest_pose), &c.joint_names, &c.face_joints, placement, bind).unwrap();
    let feats: Vec<f64> = p.clips[0].iter().map(|&v| v as f64).collect();
    let offsets: Vec<[f64; 3]> = c.offsets.rows().into_iter().map(|r| [r[0] as f64, r[1] as f64, r[2] as f64]).collect();
    let anim = anytop::motion::recover::animation_from_features(&feats, &c.joint_names, &c.parents, &offsets).unwrap();
    let pos = anytop::motion::recover::positions_from_features(&feats, c.num_joints()).unwrap();
    let out = rig.write(&anim, Some(&pos), 1.0 / 30.0).unwrap();
    let original = anytop::bvh::read_bvh(path).unwrap();
    // the user's own header: same joints, channels, OFFSETs
    assert_eq!(out.joints, original.joints);
    let text = anytop::bvh::format_bvh(&out);
    let back = anytop::bvh::parse_bvh(&text, path).unwrap();
    let (names, ours) = positions(&back);
    // the generated rig's own FK (what the normalised BVH shows), in the rig's units and facing; for the
    // generated rig also the source clip itself
    let theirs: Vec<[f64; 3]> = anim.global_positions().iter().map(|&p| rig.to_raw(p)).collect();
    let nj = names.len();
    let size = theirs.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max) - theirs.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min);
    if exact_source {
        // and the source clip itself, up to the rest-pose IK refit's tolerance
        let src = positions(&original).1;
        let e = ours.iter().zip(&src).map(|(a, b)| anytop::math::norm(anytop::math::sub(*a, *b))).fold(0.0, f64::max);
        assert!(e < 1e-2 * size, "source clip: max error {e}");
    }
    // feature frame k is source frame k (the last source frame only supplies the last velocity)
    let (mut worst, mut at) = (0f64, 0);
    for f in 0..out.num_frames {
        for j in 0..nj {
            let e = anytop::math::norm(anytop::math::sub(ours[f * nj + j], theirs[f * nj + j]));
            if e > worst {
                (worst, at) = (e, f * nj + j);
            }
        }
    }
    assert!(worst < 1e-3 * size, "{}: max joint position error {worst} (rig height {size}) at {} frame {}", path.display(), names[at % nj], at / nj);
}

#[test]
fn a_generated_rig_round_trips_onto_itself() {
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("walker.bvh");
    std::fs::write(&p, common::synthetic_bvh(40, 1.0 / 30.0)).unwrap();
    round_trip(&p, true, false);
    // as `sample --skeleton walker.bvh` processes it: resting in its bind pose, not its first frame
    round_trip(&p, true, true);
}

#[test]
fn real_rigs_round_trip_onto_themselves() {
    let Some(shared) = common::shared() else { return };
    for f in ["data/quaternius/horse__Walk.bvh", "data/human/01_01.bvh", "data/truebones/crab/Crab-dance-long.bvh", "data/zeroad/bear__bear_walk.bvh"] {
        let p = shared.join(f);
        if p.exists() {
            round_trip(&p, false, false);
            round_trip(&p, false, true);
        } else {
            eprintln!("note: {} missing", p.display());
        }
    }
}
