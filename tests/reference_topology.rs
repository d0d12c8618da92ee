//! Topology conditions and augmentations against `../shared/reference/topology` (chicken, random143, chain10),
//! with the recorded random choices injected.

mod common;
use anytop::augment::{insert_joint, insertion_candidates, removal_candidates, remove_joints, Sample};
use anytop::skeleton::{graph_distances, joint_relations, kinematic_chains, ChainPolicy};
use common::*;
use ndarray::{Array2, Array3};
use std::path::Path;

fn json(p: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn arr2(p: &Path, cols: usize) -> Array2<f32> {
    let v = npy_f32(p);
    Array2::from_shape_vec((v.len() / cols, cols), v).unwrap()
}

#[test]
fn relations_distances_chains_match() {
    let Some(shared) = shared() else { return };
    for skel in ["chicken", "random143", "chain10"] {
        let d = shared.join("reference/topology").join(skel);
        let parents = npy_i64(&d.join("parents.npy"));
        let rel: Vec<f32> = joint_relations(&parents).iter().map(|&v| v as f32).collect();
        assert_eq!(rel, npy_f32(&d.join("joint_relations.npy")), "{skel} relations");
        let dist: Vec<f32> = graph_distances(&parents, 5).iter().map(|&v| v as f32).collect();
        assert_eq!(dist, npy_f32(&d.join("joints_graph_dist.npy")), "{skel} distances");
        let unclipped: Vec<f32> = graph_distances(&parents, usize::MAX).iter().map(|&v| v as f32).collect();
        assert_eq!(unclipped, npy_f32(&d.join("joints_graph_dist_unclipped.npy")), "{skel} unclipped distances");
        for (policy, file) in [(ChainPolicy::HFirst, "kinematic_chains_h_first.json"), (ChainPolicy::LFirst, "kinematic_chains_l_first.json")] {
            let gold: Vec<Vec<usize>> = serde_json::from_value(json(&d.join(file))).unwrap();
            assert_eq!(kinematic_chains(&parents, policy), gold, "{skel} {file}");
        }
    }
}

fn input_sample(d: &Path) -> Sample {
    let parents = npy_i64(&d.join("parents.npy"));
    let nj = parents.len();
    let i = d.join("aug_input");
    let m = npy_f32(&i.join("motion.npy"));
    let embs = npy_f32(&i.join("joints_names_embs.npy"));
    Sample {
        name: "x".into(),
        joint_names: (0..nj).map(|j| format!("j{j}")).collect(),
        parents,
        motion: Array3::from_shape_vec((m.len() / (nj * 13), nj, 13), m).unwrap(),
        tpos: arr2(&i.join("tpos_first_frame.npy"), 13),
        offsets: arr2(&i.join("offsets.npy"), 3),
        mean: arr2(&i.join("mean.npy"), 13),
        std: arr2(&i.join("std.npy"), 13),
        name_embeddings: Some(Array2::from_shape_vec((nj, embs.len() / nj), embs).unwrap()),
        foot_joints: vec![],
    }
}

/// `inserted`: the index of an inserted joint. The reference's `add_joint_augmentation` gives the inserted
/// joint itself as parent and hangs the old joint directly on the grandparent (a self-loop); its relations
/// and distances are computed on that broken tree. We check that this is the only difference, and compare
/// topology only between joints outside the inserted joint's subtree.
fn check_output(case_dir: &Path, out: &Sample, expect_reference_relations: bool, inserted: Option<usize>) {
    let gold_parents = npy_i64(&case_dir.join("parents.npy"));
    let mut skip = vec![false; out.parents.len()];
    match inserted {
        None => assert_eq!(out.parents, gold_parents, "{case_dir:?} parents"),
        Some(j) => {
            let p = out.parents[j];
            assert_eq!(out.parents[j + 1], j as i64);
            assert_eq!((gold_parents[j], gold_parents[j + 1]), (j as i64, p), "{case_dir:?}: reference bug pattern changed");
            for (k, (a, b)) in out.parents.iter().zip(&gold_parents).enumerate() {
                if k != j && k != j + 1 {
                    assert_eq!(a, b, "{case_dir:?} parent of {k}");
                }
            }
            anytop::skeleton::subtree(&out.parents, j).into_iter().for_each(|k| skip[k] = true);
        }
    }
    for (name, ours) in [
        ("motion.npy", out.motion.iter().copied().collect::<Vec<f32>>()),
        ("tpos_first_frame.npy", out.tpos.iter().copied().collect()),
        ("offsets.npy", out.offsets.iter().copied().collect()),
        ("mean.npy", out.mean.iter().copied().collect()),
        ("std.npy", out.std.iter().copied().collect()),
        ("joints_names_embs.npy", out.name_embeddings.as_ref().unwrap().iter().copied().collect()),
    ] {
        assert_close(&format!("{case_dir:?} {name}"), &ours, &npy_f32(&case_dir.join(name)), 1e-5);
    }
    let topo = anytop::augment::topology(&out.parents, 5);
    let nj = out.parents.len();
    let mut dist: Vec<f32> = topo.distances.iter().map(|&v| v as f32).collect();
    let mut rel: Vec<f32> = topo.relations.iter().map(|&v| v as f32).collect();
    let mut gold_dist = npy_f32(&case_dir.join("joints_graph_dist.npy"));
    let mut gold = npy_f32(&case_dir.join("joints_relations.npy"));
    for a in 0..nj {
        for b in 0..nj {
            if skip[a] || skip[b] {
                for v in [&mut dist, &mut rel, &mut gold_dist, &mut gold] {
                    v[a * nj + b] = -1.0;
                }
            }
        }
    }
    assert_eq!(dist, gold_dist, "{case_dir:?} distances");
    if expect_reference_relations {
        assert_eq!(rel, gold, "{case_dir:?} relations");
    } else {
        // The reference misses end effectors whose children were all removed; everywhere else it agrees.
        for i in 0..nj {
            for j in 0..nj {
                let (a, b) = (rel[i * nj + j], gold[i * nj + j]);
                if a != b {
                    assert!(i == j && a == 5.0 && b == 0.0, "{case_dir:?} relation ({i},{j}) ours {a} ref {b}");
                }
            }
        }
    }
}

#[test]
fn augmentations_match_with_injected_choices() {
    let Some(shared) = shared() else { return };
    let m = json(&shared.join("reference/topology/manifest.json"));
    let mut checked = 0;
    for skel in ["chicken", "random143", "chain10"] {
        let d = shared.join("reference/topology").join(skel);
        let input = input_sample(&d);
        let before = input.clone();
        for case in m["skeletons"][skel]["augmentations"].as_array().unwrap() {
            let name = case["case"].as_str().unwrap();
            let cdir = d.join("aug").join(name);
            if name.starts_with("remove") {
                let opts: Vec<usize> = serde_json::from_value(case["removal_options(ee not in contact)"].clone()).unwrap();
                assert_eq!(removal_candidates(&input), opts, "{skel} {name} candidates");
                let removed: Vec<usize> = serde_json::from_value(case["removed_joints(desc order)"].clone()).unwrap();
                let out = remove_joints(&input, &removed).unwrap();
                // Our topology differs from the reference only where its removal skips the end-effector mark.
                let ch = anytop::skeleton::children_of(&input.parents);
                let orphaned = input.parents.iter().enumerate().any(|(p, _)| ch[p].len() > 1 && ch[p].iter().all(|c| removed.contains(c)));
                check_output(&cdir, &out, !orphaned, None);
            } else {
                let cands: Vec<usize> = serde_json::from_value(case["candidates"].clone()).unwrap();
                assert_eq!(insertion_candidates(&input.parents), cands, "{skel} {name} candidates");
                let at = case["added_at"].as_u64().unwrap() as usize;
                check_output(&cdir, &insert_joint(&input, at).unwrap(), true, Some(at));
            }
            checked += 1;
        }
        assert_eq!(input, before, "augmentations must not mutate their input");
    }
    assert_eq!(checked, 20);
}
