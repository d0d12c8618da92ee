//! Face and foot joints for any rig, without flags: every shared rig (one BVH per rig, as `sample --skeleton
//! rig.bvh` preprocesses it), names with the left/right marker in odd positions, rigs without names (the
//! mirror symmetry of the rest pose), a rig without left/right structure, mirrored side names, and the feet of
//! rigs whose names do not say (the Quaternius wolf).

mod common;
use anytop::dataset::preprocess::{process_files, Processed};
use anytop::dataset::PreprocessOptions;
use anytop::skeleton::{find_face_joints, find_foot_joints, mirrored_name_pairs, FaceRule, FootRule};
use std::path::{Path, PathBuf};

/// Preprocess one BVH as `sample --skeleton FILE` does (no recipe, no flags).
fn process(file: &Path) -> anytop::Result<Processed> {
    let mut o = PreprocessOptions::new(vec![], PathBuf::new());
    o.allow_no_motion = true;
    let stem = file.file_stem().unwrap().to_string_lossy().into_owned();
    process_files(stem.split("__").next().unwrap(), &[file.to_path_buf()], &o)
}

/// The rest pose's joint positions after preprocessing: facing +z (right = -x), root-relative x/z.
fn rest_xyz(p: &Processed, j: usize) -> [f64; 3] {
    let t = &p.cond.tpos_first_frame;
    [t[[j, 0]] as f64, t[[j, 1]] as f64, t[[j, 2]] as f64]
}

fn rest_of(p: &Processed, name: &str) -> [f64; 3] {
    rest_xyz(p, p.cond.joint_names.iter().position(|n| n == name).unwrap_or_else(|| panic!("no joint {name}")))
}

fn names_of(p: &Processed, js: &[usize]) -> Vec<String> {
    js.iter().map(|&j| p.cond.joint_names[j].clone()).collect()
}

/// One BVH per rig of each shared corpus: `(corpus, rig, file)`.
fn one_per_rig(shared: &Path) -> Vec<(String, String, PathBuf)> {
    let mut out = Vec::new();
    for corpus in ["truebones", "quaternius", "zeroad", "human"] {
        let dir = shared.join("data").join(corpus);
        let mut files: Vec<PathBuf> = Vec::new();
        let mut stack = vec![dir];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).unwrap() {
                let p = e.unwrap().path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.extension().is_some_and(|e| e == "bvh") {
                    files.push(p);
                }
            }
        }
        files.sort();
        let mut seen = std::collections::BTreeSet::new();
        for f in files {
            let stem = f.file_stem().unwrap().to_string_lossy().into_owned();
            let rig = match corpus {
                "truebones" => f.parent().unwrap().file_name().unwrap().to_string_lossy().into_owned(),
                "human" => stem.clone(),
                _ => stem.split("__").next().unwrap().to_string(),
            };
            if seen.insert(rig.clone()) {
                out.push((corpus.to_string(), rig, f));
            }
        }
    }
    out
}

/// Two joint names that differ only by a left/right marker (the 0 A.D. fox spells one of its legs
/// `Fox_Fox_BackLeg1_R`).
fn mirrored(a: &str, b: &str) -> bool {
    let pair = |a: &str, b: &str| !mirrored_name_pairs(&[a.to_string(), b.to_string()]).is_empty();
    pair(a, b) || pair(&a.replacen("Fox_Fox_", "Fox_", 1), b) || pair(a, &b.replacen("Fox_Fox_", "Fox_", 1))
}

fn has_word(name: &str, word: &str) -> bool {
    name.to_lowercase().split(|c: char| !c.is_ascii_alphabetic()).any(|w| w == word)
}

#[test]
fn every_shared_rig_gets_plausible_face_and_foot_joints_without_flags() {
    let Some(shared) = common::shared() else { return };
    let rigs = one_per_rig(&shared);
    assert!(rigs.len() >= 40, "{} rigs", rigs.len());
    let mut table = String::from("| corpus | rig | face joints (RH, LH, RS, LS) | rule | foot joints (rule) |\n|---|---|---|---|---|\n");
    for (corpus, rig, file) in &rigs {
        let r = process(file);
        if corpus == "zeroad" && rig.starts_with("fish_") {
            // no left/right structure: the joints of fish_generic lie on the body axis, fish_single's fins coincide
            let e = r.err().unwrap_or_else(|| panic!("{rig}: expected an error")).to_string();
            assert!(e.contains("no left/right structure") && e.contains("--face-joints"), "{rig}: {e}");
            assert!(e.contains(&file.display().to_string()), "{rig}: the error names the file: {e}");
            table += &format!("| {corpus} | {rig} | error: no left/right structure | | |\n");
            continue;
        }
        let p = r.unwrap_or_else(|e| panic!("{corpus}/{rig}: {e}"));
        let f = p.cond.face_joints;
        let n = |j: usize| p.cond.joint_names[j].as_str();
        for (k, what) in [(0, "hips"), (2, "shoulders")] {
            assert_ne!(f[k], f[k + 1], "{rig}: {what}");
            assert!(mirrored(n(f[k]), n(f[k + 1])), "{rig}: {what} {} / {} are not a mirrored pair", n(f[k]), n(f[k + 1]));
            // the right one is on the right (-x) once the rig faces +z (unless the two sit at one point, as the
            // 0 A.D. boar's shoulders do)
            let (xr, xl) = (rest_xyz(&p, f[k])[0], rest_xyz(&p, f[k + 1])[0]);
            assert!(xr < xl || (xr - xl).abs() < 1e-4, "{rig}: {what} {} is not right of {}", n(f[k]), n(f[k + 1]));
        }
        // the rig faces its head: shoulders in front of the hips (quadrupeds), head in front of the tail
        let height = (0..p.cond.num_joints()).map(|j| rest_xyz(&p, j)[1]).fold(0.0, f64::max);
        let mid_z = |a: usize, b: usize| 0.5 * (rest_xyz(&p, a)[2] + rest_xyz(&p, b)[2]);
        let (hz, sz) = (mid_z(f[0], f[1]), mid_z(f[2], f[3]));
        if (sz - hz).abs() > 0.1 * height {
            assert!(sz > hz, "{rig}: shoulders {} behind the hips {}", n(f[2]), n(f[0]));
        }
        let find = |w: &str| (0..p.cond.num_joints()).find(|&j| has_word(n(j), w) && !has_word(n(j), "l") && !has_word(n(j), "r"));
        if let (Some(h), Some(t)) = (find("head"), find("tail").or_else(|| find("tail1"))) {
            assert!(rest_xyz(&p, h)[2] > rest_xyz(&p, t)[2], "{rig}: faces its tail ({} behind {})", n(h), n(t));
        }
        // feet: by name, else limb ends on the ground; never a wing or a fin
        let foot = names_of(&p, &p.cond.foot_joints);
        assert!(foot.iter().all(|x| !has_word(x, "wing") && !has_word(x, "fin") && !x.contains("Digit")), "{rig}: feet {foot:?}");
        let by_name = anytop::skeleton::foot_joints(&p.cond.joint_names, &p.cond.parents);
        if !by_name.is_empty() {
            assert_eq!(p.cond.foot_joints, by_name, "{rig}: the name rule decides when it finds feet");
        }
        let rule = if p.warnings.iter().any(|w| w.contains("found by mirrored-names")) {
            "mirrored names"
        } else if p.warnings.iter().any(|w| w.contains("found by geometry")) {
            "geometry"
        } else {
            "names"
        };
        let swapped = if p.warnings.iter().any(|w| w.contains("left/right names are mirrored")) { ", sides swapped" } else { "" };
        // only the 0 A.D. conversions have mirrored side names
        assert!(swapped.is_empty() || corpus == "zeroad", "{rig}: sides swapped");
        let foot_rule = if foot.is_empty() {
            "none"
        } else if by_name.is_empty() {
            "ground"
        } else {
            "names"
        };
        let roots: Vec<&String> = foot.iter().filter(|x| !x.ends_with("_end_site")).collect();
        table += &format!("| {corpus} | {rig} | {} | {rule}{swapped} | {roots:?} ({foot_rule}) |\n", names_of(&p, &f).join(", "));
    }
    println!("{table}");
}

#[test]
fn quaternius_feet_from_the_ground_match_the_recipe() {
    let Some(shared) = common::shared() else { return };
    let recipe = anytop::dataset::Recipe::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("data-recipes/quaternius.json")).unwrap();
    let listed = recipe.for_skeleton("wolf").foot_joints.unwrap();
    for rig in ["wolf", "horse", "deer"] {
        for clip in ["Walk", "Gallop", "Idle"] {
            let file = shared.join("data/quaternius").join(format!("{rig}__{clip}.bvh"));
            let p = process(&file).unwrap();
            let mut want: Vec<usize> = listed.iter().flat_map(|n| anytop::skeleton::subtree(&p.cond.parents, p.cond.joint_names.iter().position(|x| x == n).unwrap())).collect();
            want.sort_unstable();
            assert_eq!(names_of(&p, &p.cond.foot_joints), names_of(&p, &want), "{rig} {clip}");
            assert!(p.warnings.iter().any(|w| w.contains("limb ends on the ground")), "{:?}", p.warnings);
            // the contact channel is no longer all zeros: every hoof stands at some frame of a walk or an idle
            for &j in p.cond.foot_joints.iter().filter(|_| clip != "Gallop") {
                if p.cond.joint_names[j].ends_with("_end_site") {
                    continue;
                }
                let contacts: f32 = p.clips.iter().map(|c| c.slice(ndarray::s![.., j, 12]).sum()).sum();
                assert!(contacts > 0.0, "{rig} {clip}: {} never in contact", p.cond.joint_names[j]);
            }
        }
    }
}

// ---- generated rigs ------------------------------------------------------------------------------------

/// A quadruped facing +z: root, spine, head, tail; hind legs on the root, front legs on the spine, three joints
/// each (right leg at -x). `flip`: the names' sides are on the other side of the body (mirrored labels).
const PARENTS: [i64; 16] = [-1, 0, 1, 0, 0, 4, 5, 0, 7, 8, 1, 10, 11, 1, 13, 14];

fn quadruped_bvh(names: &[&str; 16], flip: bool) -> String {
    let x = if flip { 0.1 } else { -0.1 };
    let offsets: [[f64; 3]; 16] = [
        [0.0, 0.5, 0.0],
        [0.0, 0.0, 0.4],
        [0.0, 0.2, 0.2],
        [0.0, 0.05, -0.3],
        [x, 0.0, 0.0],
        [0.0, -0.25, 0.0],
        [0.0, -0.25, 0.03],
        [-x, 0.0, 0.0],
        [0.0, -0.25, 0.0],
        [0.0, -0.25, 0.03],
        [x, 0.0, 0.0],
        [0.0, -0.25, 0.0],
        [0.0, -0.25, 0.03],
        [-x, 0.0, 0.0],
        [0.0, -0.25, 0.0],
        [0.0, -0.25, 0.03],
    ];
    bvh_text(names, &PARENTS, &offsets)
}

/// A BVH file: rotation channels on every joint, positions on the root, 4 frames of a slow walk forward.
fn bvh_text(names: &[&str], parents: &[i64], offsets: &[[f64; 3]]) -> String {
    fn joint(j: usize, depth: usize, names: &[&str], parents: &[i64], offsets: &[[f64; 3]], out: &mut String) {
        let pad = "  ".repeat(depth);
        let o = offsets[j];
        if j == 0 {
            *out += &format!("ROOT {}\n{{\n  OFFSET {} {} {}\n  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n", names[j], o[0], o[1], o[2]);
        } else {
            *out += &format!("{pad}JOINT {}\n{pad}{{\n{pad}  OFFSET {} {} {}\n{pad}  CHANNELS 3 Zrotation Xrotation Yrotation\n", names[j], o[0], o[1], o[2]);
        }
        let children: Vec<usize> = (0..parents.len()).filter(|&c| parents[c] == j as i64).collect();
        for &c in &children {
            joint(c, depth + 1, names, parents, offsets, out);
        }
        if children.is_empty() {
            // the bone goes on a tenth of its length
            *out += &format!("{pad}  End Site\n{pad}  {{\n{pad}    OFFSET {} {} {}\n{pad}  }}\n", 0.1 * o[0], 0.1 * o[1], 0.1 * o[2]);
        }
        *out += &format!("{pad}}}\n");
    }
    let mut s = String::from("HIERARCHY\n");
    joint(0, 0, names, parents, offsets, &mut s);
    let frames = 4;
    s += &format!("MOTION\nFrames: {frames}\nFrame Time: 0.0333333\n");
    for f in 0..frames {
        let mut row = vec![format!("{}", offsets[0][0]), format!("{}", offsets[0][1]), format!("{}", 0.01 * f as f64)];
        row.extend((0..3 * names.len()).map(|_| "0".to_string()));
        s += &row.join(" ");
        s += "\n";
    }
    s
}

fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

/// What the automatic rules find for a BVH: its joint names, the face joints, the foot joints.
type Detected = (Vec<String>, Result<anytop::skeleton::FoundFace, String>, (Vec<usize>, FootRule));

fn detect(file: &Path) -> Detected {
    let a = anytop::bvh::read_bvh(file).unwrap().to_animation().without_redundant_root();
    let nj = a.num_joints();
    let p0 = a.slice(0, 1).global_positions();
    let face = find_face_joints(&a.names, &a.parents, &p0, &a.positions[..nj]);
    let foot = find_foot_joints(&a.names, &a.parents, &p0, &a.positions[..nj]);
    (a.names, face, foot)
}

#[test]
fn left_right_markers_in_any_position() {
    let tmp = tempfile::tempdir().unwrap();
    let rigs: [(&str, [&str; 16], FaceRule); 7] = [
        (
            "front_l_knee",
            [
                "Root",
                "Spine",
                "Head",
                "Tail",
                "BackRUpper",
                "BackRKnee",
                "BackRPaw",
                "BackLUpper",
                "BackLKnee",
                "BackLPaw",
                "FrontRUpper",
                "FrontRKnee",
                "FrontRPaw",
                "FrontLUpper",
                "FrontLKnee",
                "FrontLPaw",
            ],
            FaceRule::MirroredNames,
        ),
        (
            "bip01",
            [
                "Bip01",
                "Bip01_Spine",
                "Bip01_Head",
                "Bip01_Tail",
                "Bip01_R_Thigh",
                "Bip01_R_Calf",
                "Bip01_R_HorseLink",
                "Bip01_L_Thigh",
                "Bip01_L_Calf",
                "Bip01_L_HorseLink",
                "Bip01_R_UpperArm",
                "Bip01_R_Forearm",
                "Bip01_R_Hand",
                "Bip01_L_UpperArm",
                "Bip01_L_Forearm",
                "Bip01_L_Hand",
            ],
            FaceRule::Names,
        ),
        (
            "blender",
            [
                "root",
                "spine",
                "head",
                "tail",
                "thigh.R",
                "shin.R",
                "paw.R",
                "thigh.L",
                "shin.L",
                "paw.L",
                "upper_arm.R",
                "forearm.R",
                "hand.R",
                "upper_arm.L",
                "forearm.L",
                "hand.L",
            ],
            FaceRule::Names,
        ),
        (
            "mixamo",
            [
                "mixamorig:Hips",
                "mixamorig:Spine",
                "mixamorig:Head",
                "mixamorig:Tail",
                "mixamorig:RightUpLeg",
                "mixamorig:RightLeg",
                "mixamorig:RightPaw",
                "mixamorig:LeftUpLeg",
                "mixamorig:LeftLeg",
                "mixamorig:LeftPaw",
                "mixamorig:RightArm",
                "mixamorig:RightForeArm",
                "mixamorig:RightHand",
                "mixamorig:LeftArm",
                "mixamorig:LeftForeArm",
                "mixamorig:LeftHand",
            ],
            FaceRule::Names,
        ),
        (
            "suffix",
            [
                "body",
                "chest",
                "skull",
                "tail_base",
                "hindleg_top_r",
                "hindleg_mid_r",
                "hindleg_end_r",
                "hindleg_top_l",
                "hindleg_mid_l",
                "hindleg_end_l",
                "foreleg_top_r",
                "foreleg_mid_r",
                "foreleg_end_r",
                "foreleg_top_l",
                "foreleg_mid_l",
                "foreleg_end_l",
            ],
            FaceRule::MirroredNames,
        ),
        (
            "middle_word",
            [
                "Pelvis",
                "Chest",
                "Head",
                "Tail",
                "HindRightUpper",
                "HindRightLower",
                "HindRightPaw",
                "HindLeftUpper",
                "HindLeftLower",
                "HindLeftPaw",
                "ForeRightUpper",
                "ForeRightLower",
                "ForeRightPaw",
                "ForeLeftUpper",
                "ForeLeftLower",
                "ForeLeftPaw",
            ],
            FaceRule::MirroredNames,
        ),
        (
            "glued",
            [
                "base",
                "spine",
                "head",
                "tail",
                "rbackupper",
                "rbacklower",
                "rbackpaw",
                "lbackupper",
                "lbacklower",
                "lbackpaw",
                "rfrontupper",
                "rfrontlower",
                "rfrontpaw",
                "lfrontupper",
                "lfrontlower",
                "lfrontpaw",
            ],
            FaceRule::MirroredNames,
        ),
    ];
    for (rig, names, rule) in rigs {
        let file = write(tmp.path(), &format!("{rig}.bvh"), &quadruped_bvh(&names, false));
        let (_, face, _) = detect(&file);
        let face = face.unwrap_or_else(|e| panic!("{rig}: {e}"));
        assert_eq!(face.rule, rule, "{rig}");
        assert!(face.note.is_none(), "{rig}: {:?}", face.note);
        let p = process(&file).unwrap_or_else(|e| panic!("{rig}: {e}"));
        assert_eq!(names_of(&p, &p.cond.face_joints), [names[4], names[7], names[10], names[13]], "{rig}");
        // no foot names: the paws stand on the ground
        assert_eq!(names_of(&p, &p.cond.foot_joints), foot_names(&p, &names), "{rig}");
        let contacts: f32 = p.clips.iter().map(|c| c.slice(ndarray::s![.., .., 12]).sum()).sum();
        assert!(contacts > 0.0, "{rig}: no contacts");
    }
}

/// The paws (leg ends) and their End Sites, in joint order.
fn foot_names(p: &Processed, names: &[&str; 16]) -> Vec<String> {
    let paws = [names[6], names[9], names[12], names[15]];
    p.cond.joint_names.iter().filter(|n| paws.iter().any(|paw| n.as_str() == *paw || **n == format!("{paw}_end_site"))).cloned().collect()
}

#[test]
fn mirrored_side_names_are_swapped_so_the_rig_faces_its_head() {
    let tmp = tempfile::tempdir().unwrap();
    let names =
        ["root", "spine", "head", "tail", "r_thigh", "r_calf", "r_paw", "l_thigh", "l_calf", "l_paw", "r_upperarm", "r_forearm", "r_hand", "l_upperarm", "l_forearm", "l_hand"];
    let file = write(tmp.path(), "mirror.bvh", &quadruped_bvh(&names, true));
    let p = process(&file).unwrap();
    assert_eq!(names_of(&p, &p.cond.face_joints), ["l_thigh", "r_thigh", "l_upperarm", "r_upperarm"]);
    assert!(p.warnings.iter().any(|w| w.contains("left/right names are mirrored")), "{:?}", p.warnings);
    assert!(rest_of(&p, "head")[2] > rest_of(&p, "tail")[2], "the head is in front");
    // the same rig with its sides where the names say keeps them
    let file = write(tmp.path(), "plain.bvh", &quadruped_bvh(&names, false));
    let p = process(&file).unwrap();
    assert_eq!(names_of(&p, &p.cond.face_joints), ["r_thigh", "l_thigh", "r_upperarm", "l_upperarm"]);
    assert!(!p.warnings.iter().any(|w| w.contains("mirrored")), "{:?}", p.warnings);
    assert!(rest_of(&p, "head")[2] > rest_of(&p, "tail")[2], "the head is in front");
    assert_eq!(names_of(&p, &p.cond.foot_joints), foot_names(&p, &names));
    // given face joints are used as given, and keep the reference's foot rule (names only: here none)
    let mut o = PreprocessOptions::new(vec![], PathBuf::new());
    o.face_joints = Some(["l_thigh", "r_thigh", "l_upperarm", "r_upperarm"].map(String::from));
    let p = process_files("plain", &[file], &o).unwrap();
    assert_eq!(names_of(&p, &p.cond.face_joints), ["l_thigh", "r_thigh", "l_upperarm", "r_upperarm"]);
    assert!(p.cond.foot_joints.is_empty());
    assert!(p.clips.iter().all(|c| c.slice(ndarray::s![.., .., 12]).iter().all(|&v| v == 0.0)));
}

#[test]
fn rigs_without_names_by_the_symmetry_of_the_rest_pose() {
    let tmp = tempfile::tempdir().unwrap();
    let mut clips: Vec<(String, anytop::bvh::Bvh)> =
        anytop::synth::corpus().into_iter().filter(|(n, _)| n.ends_with("__Walk.bvh")).map(|(n, b)| (n.replace("__Walk.bvh", ""), b)).collect();
    clips.push(("quadruped".into(), anytop::synth::unseen_rig_clip()));
    let expect = |rig: &str| match rig {
        "biped" => ["RightUpLeg", "LeftUpLeg", "RightShoulder", "LeftShoulder"],
        "hexapod" => ["BackUpperLeg.R", "BackUpperLeg.L", "FrontShoulder.R", "FrontShoulder.L"],
        _ => ["RightThigh", "LeftThigh", "RightShoulder", "LeftShoulder"],
    };
    for (rig, bvh) in clips {
        let real: Vec<String> = bvh.joints.iter().map(|j| j.name.clone()).collect();
        let real_of = |anon: &str| real[anon[1..].parse::<usize>().unwrap()].clone();
        // with its names
        let file = tmp.path().join(format!("{rig}.bvh"));
        anytop::bvh::write_bvh(&bvh, &file).unwrap();
        let p_named = process(&file).unwrap();
        assert_eq!(names_of(&p_named, &p_named.cond.face_joints), expect(&rig), "{rig}");
        let named_feet = p_named.cond.foot_joints.clone();
        // without: J0, J1, ...
        let mut anon = bvh.clone();
        for (k, j) in anon.joints.iter_mut().enumerate() {
            j.name = format!("J{k}");
        }
        let file = tmp.path().join(format!("{rig}_anon.bvh"));
        anytop::bvh::write_bvh(&anon, &file).unwrap();
        let (anon_names, face, (feet, foot_rule)) = detect(&file);
        let face = face.unwrap_or_else(|e| panic!("{rig}: {e}"));
        assert_eq!(face.rule, FaceRule::Geometry, "{rig}");
        assert!(face.note.is_none(), "{rig}: {:?}", face.note);
        assert_eq!(face.joints.map(|j| real_of(&anon_names[j])), expect(&rig), "{rig}");
        assert_eq!(foot_rule, FootRule::Ground, "{rig}");
        assert_eq!(feet.iter().map(|&j| real_of(&anon_names[j])).collect::<Vec<_>>(), names_of(&p_named, &named_feet), "{rig}: feet from the ground = feet by name");
        let p = process(&file).unwrap();
        assert!(p.warnings.iter().any(|w| w.contains("found by geometry")), "{rig}: {:?}", p.warnings);
    }
}

#[test]
fn a_rig_without_left_right_structure_gets_a_clear_error() {
    let tmp = tempfile::tempdir().unwrap();
    // an eel: one chain, and a dorsal and a ventral fin (mirror images, but one above the other)
    let names = ["Root", "Seg1", "Seg2", "Seg3", "Head", "FinA", "FinB"];
    let parents = [-1, 0, 1, 2, 3, 0, 0];
    let offsets = [[0.0, 0.3, 0.0], [0.0, 0.0, 0.3], [0.0, 0.0, 0.3], [0.0, 0.0, 0.3], [0.0, 0.05, 0.2], [0.0, 0.1, -0.1], [0.0, -0.1, -0.1]];
    let file = write(tmp.path(), "eel.bvh", &bvh_text(&names, &parents, &offsets));
    let e = process(&file).err().expect("an error").to_string();
    assert!(e.contains("eel.bvh"), "{e}");
    assert!(e.contains("cannot detect the face joints") && e.contains("no left/right structure"), "{e}");
    assert!(e.contains("mirror-symmetric limbs give no horizontal right-left direction"), "{e}");
    assert!(e.contains("--face-joints"), "{e}");
    // given face joints are checked the same way
    let mut o = PreprocessOptions::new(vec![], PathBuf::new());
    o.face_joints = Some(["FinA", "FinB", "FinA", "FinB"].map(String::from));
    let e = process_files("eel", std::slice::from_ref(&file), &o).err().expect("an error").to_string();
    assert!(e.contains("give no horizontal right-left direction"), "{e}");
    // a chain alone
    let file = write(tmp.path(), "worm.bvh", &bvh_text(&names[..5], &parents[..5], &offsets[..5]));
    let e = process(&file).err().expect("an error").to_string();
    assert!(e.contains("no joint pair whose names differ only by a left/right marker; no mirror-symmetric pair of limbs"), "{e}");
}
