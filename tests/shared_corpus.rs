//! Every BVH in `../shared/data` parses, agrees with `bvh_anim` on hierarchy and channels, round-trips
//! exactly through our writer, and every corpus preprocesses with its recipe.

mod common;
use anytop::bvh::{format_bvh, parse_bvh, read_bvh, Channel};
use std::path::{Path, PathBuf};

fn all_bvh(root: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().map(|e| e == "bvh").unwrap_or(false) {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

fn channel_name(c: &bvh_anim::Channel) -> &'static str {
    c.channel_type().as_str()
}

#[test]
fn corpus_parses_matches_bvh_anim_and_round_trips() {
    let Some(shared) = common::shared() else { return };
    let files = all_bvh(&shared.join("data"));
    assert!(files.len() > 290, "expected the whole shared corpus, found {}", files.len());
    let mut cross_checked = 0;
    for f in &files {
        let ours = read_bvh(f).unwrap_or_else(|e| panic!("{e}"));
        // exact round trip through our writer
        let back = parse_bvh(&format_bvh(&ours), f).unwrap();
        assert_eq!(ours.joints, back.joints, "{f:?}: hierarchy changed in round trip");
        assert_eq!(ours.motion, back.motion, "{f:?}: motion changed in round trip");
        assert_eq!(ours.frame_time, back.frame_time);
        // bvh_anim rejects some valid files (e.g. extra motion rows); compare where it parses
        let Ok(theirs) = bvh_anim::from_bytes(std::fs::read(f).unwrap()) else { continue };
        let joints: Vec<_> = ours.joints.iter().filter(|j| !j.end_site).collect();
        let their: Vec<_> = theirs.joints().collect();
        assert_eq!(joints.len(), their.len(), "{f:?}: joint count");
        for (a, b) in joints.iter().zip(&their) {
            let d = b.data();
            // bvh_anim cuts names at ':' (`mixamorig:Hips` -> `mixamorig`)
            let tn = d.name().to_string();
            assert!(a.name == tn || (a.name.contains(':') && a.name.starts_with(&tn)), "{f:?}: name {} vs {tn}", a.name);
            let their_parent = d.parent_index();
            let our_parent = a.parent.map(|p| ours.joints[..p].iter().filter(|j| !j.end_site).count());
            assert_eq!(our_parent, their_parent, "{f:?}: parent of {}", a.name);
            let ch: Vec<String> = a.channels.iter().map(|c: &Channel| c.name()).collect();
            let th: Vec<String> = d.channels().iter().map(|c| channel_name(c).to_string()).collect();
            assert_eq!(ch, th, "{f:?}: channels of {}", a.name);
        }
        assert_eq!(ours.num_frames, theirs.frames().len(), "{f:?}: frame count");
        cross_checked += 1;
    }
    assert!(cross_checked >= files.len() - 2, "bvh_anim cross-checked only {cross_checked} of {}", files.len());
}

#[test]
fn every_corpus_preprocesses_with_its_recipe() {
    let Some(shared) = common::shared() else { return };
    let recipes = Path::new(env!("CARGO_MANIFEST_DIR")).join("data-recipes");
    for (corpus, min_skeletons) in [("truebones", 3), ("quaternius", 9), ("zeroad", 28), ("human", 3)] {
        let tmp = tempfile::tempdir().unwrap();
        let mut o = anytop::dataset::PreprocessOptions::new(vec![shared.join("data").join(corpus)], tmp.path().join("ds"));
        let rp = recipes.join(format!("{corpus}.json"));
        o.recipe = Some(anytop::dataset::Recipe::load(&rp).unwrap());
        let s = anytop::dataset::preprocess(&o).unwrap_or_else(|e| panic!("{corpus}: {e}"));
        assert!(s.skeletons.len() >= min_skeletons, "{corpus}: {} skeletons", s.skeletons.len());
        let ds = anytop::dataset::Dataset::load(&tmp.path().join("ds")).unwrap();
        for (cond, clips) in ds.skeletons.iter().zip(&ds.motions) {
            assert!(!clips.is_empty(), "{corpus}/{}", cond.name);
            for c in clips {
                assert!(c.iter().all(|v| v.is_finite()), "{corpus}/{}: non-finite features", cond.name);
                // root x/z always exactly zero
                assert!(c.slice(ndarray::s![.., 0, 0]).iter().all(|&v| v == 0.0));
            }
        }
    }
}
