//! `preprocess` and `augment` end to end on generated BVH files (no shared data needed).

mod common;
use anytop::dataset::{preprocess, Dataset, PreprocessOptions};
use std::path::Path;

fn write_corpus(dir: &Path) {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("biped__Walk.bvh"), common::synthetic_bvh(70, 1.0 / 30.0)).unwrap();
    std::fs::write(dir.join("biped__Idle.bvh"), common::synthetic_bvh(30, 1.0 / 30.0)).unwrap();
    std::fs::write(dir.join("biped__Long.bvh"), common::synthetic_bvh(500, 1.0 / 30.0)).unwrap();
}

fn read_tree(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.strip_prefix(dir).unwrap().display().to_string(), std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn preprocess_writes_a_complete_deterministic_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("bvh");
    write_corpus(&input);
    let out = tmp.path().join("ds");
    let s = preprocess(&PreprocessOptions::new(vec![input.clone()], out.clone())).unwrap();
    assert_eq!(s.skeletons.len(), 1);
    let k = &s.skeletons[0];
    assert_eq!((k.name.as_str(), k.joints), ("biped", 16)); // 13 joints + 3 non-zero End Sites
                                                            // Idle is the rest pose (idle-clip rule) and stays in training; Long (500 frames) is cut 200 + 200 + 100
    assert_eq!(k.clips, 5);
    assert_eq!(k.frames, 69 + 29 + 199 + 199 + 99);
    assert!((k.fps - 30.0).abs() < 1e-9);
    let ds = Dataset::load(&out).unwrap();
    let e = &ds.manifest.skeletons[0];
    assert_eq!(e.rest_pose_rule, "idle-clip");
    assert_eq!(e.clips.iter().map(|c| c.source_frames).filter(|f| f[1] - f[0] == 200).count(), 2);
    let c = &ds.skeletons[0];
    assert_eq!(c.joint_relations.dim(), (16, 16));
    assert!(c.foot_joints.len() >= 2);
    assert!(c.std.iter().all(|&v| v > 0.0));
    // byte-identical re-run, replacing the existing dataset
    let first = read_tree(&out);
    preprocess(&PreprocessOptions::new(vec![input], out.clone())).unwrap();
    assert_eq!(first, read_tree(&out));
    // no staging directories left behind
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 2);
}

#[test]
fn name_embeddings_are_cached_at_preprocess_time() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("bvh");
    write_corpus(&input);
    let mut o = PreprocessOptions::new(vec![input], tmp.path().join("ds"));
    let enc = anytop::text::TextEncoder::HashNgram { dim: 24 };
    o.text_encoder = Some(enc.clone());
    preprocess(&o).unwrap();
    let cache = tmp.path().join("ds/skeletons/biped/name_embeddings.npy");
    let a = anytop::io::read_npy_f32(&cache).unwrap();
    assert_eq!(a.shape(), &[16, 24]);
    // train's loader uses the cache for the same encoder (a doctored cache proves it is read)
    anytop::io::write_npy(&cache, &ndarray::Array2::<f32>::from_elem((16, 24), 0.5)).unwrap();
    let (_, data) = anytop::train::load_training_data(&tmp.path().join("ds"), &enc).unwrap();
    assert!(data[0].names.iter().all(|&v| v == 0.5));
    // and recomputes for another encoder
    let (_, data) = anytop::train::load_training_data(&tmp.path().join("ds"), &anytop::text::TextEncoder::HashNgram { dim: 8 }).unwrap();
    assert_eq!(data[0].names.ncols(), 8);
}

#[test]
fn resampling_changes_frame_counts_and_records_fps() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("bvh");
    std::fs::create_dir_all(&input).unwrap();
    std::fs::write(input.join("rig__Walk.bvh"), common::synthetic_bvh(121, 1.0 / 60.0)).unwrap();
    let mut o = PreprocessOptions::new(vec![input], tmp.path().join("ds"));
    o.fps = Some(20.0);
    let s = preprocess(&o).unwrap();
    assert_eq!(s.skeletons[0].frames, 40); // 121 frames at 60 fps = 2 s -> 41 frames at 20 fps -> 40 features
    let ds = Dataset::load(&tmp.path().join("ds")).unwrap();
    assert_eq!(ds.manifest.skeletons[0].fps, 20.0);
    assert!((ds.manifest.skeletons[0].source_fps - 60.0).abs() < 1e-9);
}

#[test]
fn bad_input_gives_clear_errors_and_no_output() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("bvh");
    write_corpus(&input);
    let bad = common::synthetic_bvh(20, 0.1).replace("Frames: 20", "Frames: 25");
    std::fs::write(input.join("biped__Broken.bvh"), bad).unwrap();
    let out = tmp.path().join("ds");
    let e = preprocess(&PreprocessOptions::new(vec![input.clone()], out.clone())).unwrap_err().to_string();
    assert!(e.contains("biped__Broken.bvh") && e.contains("only 20 rows"), "{e}");
    assert!(!out.exists());
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 1, "staging left behind");
    // unknown face joint
    std::fs::remove_file(input.join("biped__Broken.bvh")).unwrap();
    let mut o = PreprocessOptions::new(vec![input.clone()], out.clone());
    o.face_joints = Some(["RightUpLeg", "LeftUpLeg", "RightShoulder", "NoSuchJoint"].map(String::from));
    let e = preprocess(&o).unwrap_err().to_string();
    assert!(e.contains("'NoSuchJoint' is not in the skeleton"), "{e}");
    // an existing folder that is not a dataset is never overwritten
    std::fs::create_dir_all(&out).unwrap();
    std::fs::write(out.join("precious.txt"), "keep").unwrap();
    let e = preprocess(&PreprocessOptions::new(vec![input.clone()], out.clone())).unwrap_err().to_string();
    assert!(e.contains("not an anytop dataset"), "{e}");
    assert!(out.join("precious.txt").exists());
    // too many joints
    let mut o = PreprocessOptions::new(vec![input.clone()], tmp.path().join("ds2"));
    o.max_joints = 10;
    let e = preprocess(&o).unwrap_err().to_string();
    assert!(e.contains("16 joints: more than the model maximum of 10"), "{e}");
    // mixed hierarchies under one rig prefix
    let other = "HIERARCHY\nROOT A\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\nJOINT B\n{\nOFFSET 0 1 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nEnd Site\n{\nOFFSET 0 1 0\n}\n}\n}\nMOTION\nFrames: 2\nFrame Time: 0.1\n0 0 0 0 0 0 0 0 0\n0 0 0 0 0 0 0 0 0\n";
    std::fs::write(input.join("biped__Other.bvh"), other).unwrap();
    let e = preprocess(&PreprocessOptions::new(vec![input], tmp.path().join("ds3"))).unwrap_err().to_string();
    assert!(e.contains("biped__Other.bvh") && e.contains("hierarchy differs"), "{e}");
}

#[test]
fn static_motion_is_flagged_zero_variance() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("still");
    std::fs::create_dir_all(&input).unwrap();
    // every frame identical to frame 0
    let text = common::synthetic_bvh(10, 0.1);
    let (head, motion) = text.split_at(text.find("MOTION").unwrap());
    let lines: Vec<&str> = motion.lines().collect();
    let frozen = format!("{head}MOTION\nFrames: 10\nFrame Time: 0.1\n{}", (0..10).map(|_| format!("{}\n", lines[3])).collect::<String>());
    std::fs::write(input.join("a.bvh"), &frozen).unwrap();
    std::fs::write(input.join("b.bvh"), &frozen).unwrap();
    let s = preprocess(&PreprocessOptions::new(vec![input], tmp.path().join("ds"))).unwrap();
    assert!(s.warnings.iter().any(|w| w.contains("zero variance")), "{:?}", s.warnings);
}

#[test]
fn augment_writes_consistent_variants() {
    let tmp = tempfile::tempdir().unwrap();
    let input = tmp.path().join("bvh");
    write_corpus(&input);
    let ds_dir = tmp.path().join("ds");
    preprocess(&PreprocessOptions::new(vec![input], ds_dir.clone())).unwrap();
    let out = tmp.path().join("aug");
    let report = anytop::augment::augment_dataset(&ds_dir, &out, 4, &[anytop::augment::Kind::Remove, anytop::augment::Kind::Add], 3).unwrap();
    assert!(!report.is_empty());
    let ds = Dataset::load(&out).unwrap();
    assert!(ds.skeletons.len() >= 2);
    let orig = &ds.skeletons[0];
    for (c, e) in ds.skeletons.iter().zip(&ds.manifest.skeletons).skip(1) {
        assert!(e.augmentation.is_some());
        let nj = c.num_joints();
        assert_ne!(nj, orig.num_joints());
        anytop::skeleton::validate_parents(&c.parents).unwrap();
        let rel: Vec<f32> = anytop::skeleton::joint_relations(&c.parents).iter().map(|&v| v as f32).collect();
        assert_eq!(c.joint_relations.as_slice().unwrap(), &rel[..]);
        // every clip keeps its frame count, with the new joint count
        for (clip, oclip) in ds.motions[ds.skeletons.iter().position(|x| x.name == c.name).unwrap()].iter().zip(&ds.motions[0]) {
            assert_eq!(clip.shape(), &[oclip.shape()[0], nj, 13]);
        }
        // foot joints are never removed
        assert_eq!(c.foot_joints.len(), orig.foot_joints.len(), "{}", c.name);
    }
}

/// The angle in degrees between two bone vectors.
fn angle(a: [f64; 3], b: [f64; 3]) -> f64 {
    let dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let n = (a.iter().map(|v| v * v).sum::<f64>() * b.iter().map(|v| v * v).sum::<f64>()).sqrt();
    (dot / n).clamp(-1.0, 1.0).acos().to_degrees()
}

#[test]
fn a_rig_given_as_one_clip_rests_in_its_bind_pose() {
    // a walk starts mid-stride (legs swung by up to 30°): its frame 0 is no neutral pose, its header's is
    let tmp = tempfile::tempdir().unwrap();
    let (name, walk) = anytop::synth::corpus().into_iter().find(|(n, _)| n == "biped__Walk.bvh").unwrap();
    let file = tmp.path().join(&name);
    anytop::bvh::write_bvh(&walk, &file).unwrap();
    let header: Vec<[f64; 3]> = walk.joints.iter().map(|j| j.offset).collect();
    let mut o = PreprocessOptions::new(vec![], tmp.path().join("unused"));
    let first = anytop::dataset::preprocess::process_files("biped", std::slice::from_ref(&file), &o).unwrap();
    o.bind_rest = true;
    let bind = anytop::dataset::preprocess::process_files("biped", std::slice::from_ref(&file), &o).unwrap();
    assert_eq!((first.entry.rest_pose_rule.as_str(), bind.entry.rest_pose_rule.as_str()), ("first-file", "bind-pose"));
    assert!(bind.warnings.iter().any(|w| w.contains("bind pose")), "{:?}", bind.warnings);
    // the rest pose's bones point as the header's offsets do (the rig faces +z, so no turn), and the first
    // frame's do not
    let bones = |p: &anytop::dataset::preprocess::Processed| -> Vec<f64> {
        (1..header.len()).map(|j| angle(header[j], [p.cond.offsets[[j, 0]] as f64, p.cond.offsets[[j, 1]] as f64, p.cond.offsets[[j, 2]] as f64])).collect()
    };
    let (b, f) = (bones(&bind), bones(&first));
    assert!(b.iter().all(|&a| a < 0.1), "bind-pose bones off the header's by {b:?}°");
    assert!(f.iter().cloned().fold(0.0, f64::max) > 10.0, "frame 0 should be mid-stride: {f:?}°");
    // the clip itself is the same motion either way: it is all training frames in both (no rest frame dropped)
    assert_eq!(first.clips.iter().map(|c| c.shape()[0]).sum::<usize>(), bind.clips.iter().map(|c| c.shape()[0]).sum::<usize>());
}
