//! Parity of `preprocess` with the official AnyTop preprocessing (`../shared/reference/{chicken,crab,elephant}`).

mod common;
use anytop::dataset::{preprocess, Dataset, PreprocessOptions};
use common::*;
use std::path::{Path, PathBuf};

fn run(name: &str, object: &str, face: [&str; 4], rest: Option<&str>) -> Option<(PathBuf, Dataset, tempfile::TempDir)> {
    let shared = shared()?;
    let refdir = shared.join("reference").join(name);
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("ds");
    let mut o = PreprocessOptions::new(vec![refdir.join("input_bvh")], out.clone());
    o.face_joints = Some(face.map(String::from));
    o.rest_pose = rest.map(|r| refdir.join("input_bvh").join(r));
    o.name = Some(object.into());
    preprocess(&o).unwrap();
    let ds = Dataset::load(&out).unwrap();
    Some((refdir, ds, tmp))
}

fn check_skeleton(refdir: &Path, ds: &Dataset) {
    let c = &ds.skeletons[0];
    assert_eq!(c.parents, npy_i64(&refdir.join("parents.npy")));
    let names: Vec<String> = serde_json::from_str(&std::fs::read_to_string(refdir.join("joints_names.json")).unwrap()).unwrap();
    assert_eq!(c.joint_names, names);
    let chains: Vec<Vec<usize>> = serde_json::from_str(&std::fs::read_to_string(refdir.join("kinematic_chains.json")).unwrap()).unwrap();
    assert_eq!(c.kinematic_chains, chains);
    assert_eq!(c.joint_relations.as_slice().unwrap(), &npy_f32(&refdir.join("joint_relations.npy"))[..]);
    assert_eq!(c.graph_distances.as_slice().unwrap(), &npy_f32(&refdir.join("joints_graph_dist.npy"))[..]);
    assert_close("offsets", c.offsets.as_slice().unwrap(), &npy_f32(&refdir.join("offsets.npy")), 1e-5);
    assert_close("tpos_first_frame", c.tpos_first_frame.as_slice().unwrap(), &npy_f32(&refdir.join("tpos_first_frame.npy")), 1e-5);
    assert_close("mean", c.mean.as_slice().unwrap(), &npy_f32(&refdir.join("mean.npy")), 1e-5);
    assert_close("std", c.std.as_slice().unwrap(), &npy_f32(&refdir.join("std.npy")), 1e-5);
    let entry = &ds.manifest.skeletons[0];
    assert_eq!(ds.motions[0].len(), std::fs::read_dir(refdir.join("motions")).unwrap().count());
    for (clip, e) in ds.motions[0].iter().zip(&entry.clips) {
        let fname = Path::new(&e.file).file_name().unwrap().to_owned();
        let gold = npy_f32(&refdir.join("motions").join(&fname));
        let ours = clip.as_slice().unwrap();
        let d = max_diff_per_channel(ours, &gold, 13);
        let pos = d[0..3].iter().chain(&d[9..12]).fold(0f32, |a, &b| a.max(b));
        let rot = d[3..9].iter().fold(0f32, |a, &b| a.max(b));
        assert!(pos <= 1e-4, "{fname:?}: positions/velocities differ by {pos}");
        assert!(rot <= 1e-3, "{fname:?}: rotations differ by {rot}");
        assert_eq!(d[12], 0.0, "{fname:?}: contacts differ");
    }
}

#[test]
fn chicken_matches_reference() {
    let Some((refdir, ds, _t)) = run("chicken", "Chicken", ["Bip01_R_Thigh", "Bip01_L_Thigh", "BN_Finger_R_01", "BN_Finger_L_01"], Some("Chicken_TPOSE.bvh")) else { return };
    check_skeleton(&refdir, &ds);
    let e = &ds.manifest.skeletons[0];
    assert_eq!(e.ik_iterations, 150, "the chicken's rest-pose IK does not converge in the reference");
    assert!((e.ik_final_error - 0.317131).abs() < 1e-5, "IK final error {}", e.ik_final_error);
    assert!((e.scale - 0.06304438895361798).abs() < 1e-12);
    // the f64 golden of one clip, at much tighter tolerance
    let gold = npy_f64(&refdir.join("f64/motions/Chicken_Chicken_Walk_3.npy"));
    let ours: Vec<f64> = ds.motions[0][2].iter().map(|&v| v as f64).collect();
    let worst = ours.iter().zip(&gold).map(|(a, b)| (a - b).abs()).fold(0f64, f64::max);
    assert!(worst < 1e-6, "Walk f64 max diff {worst}");
}

#[test]
fn chicken_ik_intermediates_match() {
    let Some(shared) = shared() else { return };
    let r = shared.join("reference/chicken");
    let bvh = anytop::bvh::read_bvh(r.join("input_bvh/Chicken_TPOSE.bvh")).unwrap();
    let raw = bvh.to_animation().without_redundant_root();
    let target = npy_f64(&r.join("intermediate/tpose_positions_global_raw.npy"));
    let fk: Vec<f64> = raw.global_positions().into_iter().flatten().collect();
    let d = fk.iter().zip(&target).map(|(a, b)| (a - b).abs()).fold(0f64, f64::max);
    assert!(d < 1e-6, "raw FK differs by {d}");
    let rest = anytop::motion::process::rest_pose(&raw, &[5, 17, 30, 32]);
    let gq = npy_f64(&r.join("intermediate/tpose_ik_processed_quats_wxyz.npy"));
    for (i, q) in rest.anim.rotations.iter().enumerate() {
        let a = q.to_array();
        let same: f64 = (0..4).map(|k| (a[k] - gq[i * 4 + k]).abs()).fold(0.0, f64::max);
        let flip: f64 = (0..4).map(|k| (a[k] + gq[i * 4 + k]).abs()).fold(0.0, f64::max);
        assert!(same.min(flip) < 1e-6, "IK quaternion {i} differs by {}", same.min(flip));
    }
    let roots = npy_f64(&r.join("intermediate/tpose_processed_root_positions.npy"));
    let nj = rest.anim.num_joints();
    for f in 0..rest.anim.num_frames {
        for k in 0..3 {
            assert!((rest.anim.positions[f * nj][k] - roots[f * 3 + k]).abs() < 1e-6);
        }
    }
}

#[test]
fn crab_matches_reference() {
    let Some((refdir, ds, _t)) = run("crab", "Crab", ["DEF_BN_Leg_R_11", "DEF_BN_Leg_L_11", "DEF_BN_Arm_R_01", "DEF_BN_Arm_L_01"], None) else { return };
    check_skeleton(&refdir, &ds);
    assert_eq!(ds.manifest.skeletons[0].rest_pose_rule, "first-file");
    assert!(ds.manifest.skeletons[0].foot_joints.is_empty());
}

#[test]
fn elephant_matches_reference() {
    let Some((refdir, ds, _t)) = run("elephant", "Elephant", ["Bip01_R_Thigh", "Bip01_L_Thigh", "Bip01_R_UpperArm", "Bip01_L_UpperArm"], None) else { return };
    check_skeleton(&refdir, &ds);
    assert_eq!(ds.manifest.skeletons[0].rest_pose_rule, "idle-clip");
    assert_eq!(ds.manifest.skeletons[0].ik_iterations, 5);
}
