//! Joint names: the reference's cleanup into readable text (for the joint-name encoder), foot joints by name,
//! detection of the four face joints (right hip, left hip, right shoulder, left shoulder) that define a
//! character's facing direction by name, and joint pairs whose names differ only by a left/right marker.

use super::children_of;

const PREFIXES: [&str; 7] = ["BN_Bip01", "Bip01", "BN", "NPC", "jt", "Sabrecat", "Elk"];
const JAPANESE: [(&str, &str); 13] = [
    ("momo", "Thigh"),
    ("sippo", "Tail"),
    ("mune", "Chest"),
    ("hiza", "Knee"),
    ("hara", "Stomach"),
    ("ashi", "Leg"),
    ("hiji", "Elbow"),
    ("koshi", "Hips"),
    ("te", "Hand"),
    ("kubi", "Neck"),
    ("atama", "Head"),
    ("ago", "Jaw"),
    ("kata", "Shoulder"),
];

/// The reference's joint-name cleanup (`T5Conditioner._remove_prefix` + `_split_and_replace`):
/// `Bip01_R_Thigh` → `Right Thigh`, `jt_momo_L` → `Thigh Left`.
pub fn clean_joint_name(name: &str) -> String {
    let mut s: &str = name;
    let owned;
    if s.starts_with("Sabrecat") {
        let cut = s.char_indices().rev().nth(5).map(|(i, _)| i).unwrap_or(0);
        owned = s[..cut].to_string();
        s = &owned;
    }
    for p in PREFIXES {
        if let Some(rest) = s.strip_prefix(p) {
            s = rest;
        }
    }
    // split before every ASCII uppercase letter or underscore
    let mut parts = Vec::new();
    let mut start = 0;
    for (i, c) in s.char_indices() {
        if i > 0 && (c.is_ascii_uppercase() || c == '_') {
            parts.push(&s[start..i]);
            start = i;
        }
    }
    parts.push(&s[start..]);
    let mut words: Vec<String> = Vec::new();
    for part in parts {
        let w: String = part.chars().filter(|c| !(c.is_ascii_digit() || *c == '_')).collect();
        if w.is_empty() {
            continue;
        }
        let w = match w.as_str() {
            "L" | "l" => "Left".to_string(),
            "R" | "r" => "Right".to_string(),
            "Tai" => "Tail".to_string(),
            _ if w.chars().count() == 1 => continue,
            _ => JAPANESE.iter().find(|(k, _)| *k == w).map(|(_, v)| v.to_string()).unwrap_or(w),
        };
        words.push(w);
    }
    words.join(" ")
}

/// Foot-contact candidates: joints whose lower-case name contains `toe`, `foot`, `phalanx`, `hoof` or `ashi`,
/// plus all their descendants (reference §2.3 step 5). Sorted ascending.
pub fn foot_joints(names: &[String], parents: &[i64]) -> Vec<usize> {
    let keys = ["toe", "foot", "phalanx", "hoof", "ashi"];
    let ch = children_of(parents);
    let mut mark = vec![false; names.len()];
    let mut stack: Vec<usize> = names
        .iter()
        .enumerate()
        .filter(|(_, n)| {
            let l = n.to_lowercase();
            keys.iter().any(|k| l.contains(k))
        })
        .map(|(i, _)| i)
        .collect();
    while let Some(j) = stack.pop() {
        if !mark[j] {
            mark[j] = true;
            stack.extend_from_slice(&ch[j]);
        }
    }
    (0..names.len()).filter(|&j| mark[j]).collect()
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
pub(crate) enum Side {
    Right,
    Left,
}

/// Lower-case tokens of a joint name, without a `namespace:` prefix (`mixamorig:LeftArm`): letter runs split at
/// separators, digits and case changes (`FrontLKnee` → `front l knee`, `HeadTop_End` → `head top end`), digit
/// runs as tokens of their own (`Leg_L_11` → `leg l 11`), and a glued `left`/`right` split off a longer
/// lower-case word (`leftarm` → `left arm`).
pub(crate) fn tokens(name: &str) -> Vec<String> {
    let base = name.rsplit(':').next().unwrap_or(name);
    let chars: Vec<char> = base.chars().collect();
    let mut out = Vec::new();
    let mut cur = String::new();
    let flush = |cur: &mut String, out: &mut Vec<String>| {
        if !cur.is_empty() {
            out.push(std::mem::take(cur));
        }
    };
    for (i, &c) in chars.iter().enumerate() {
        let digit = c.is_ascii_digit();
        if !(c.is_ascii_alphabetic() || digit) {
            flush(&mut cur, &mut out);
            continue;
        }
        if let Some(&prev) = i.checked_sub(1).and_then(|k| chars.get(k)) {
            let next_lower = chars.get(i + 1).is_some_and(|n| n.is_ascii_lowercase());
            let boundary = prev.is_ascii_digit() != digit || (c.is_ascii_uppercase() && (prev.is_ascii_lowercase() || (prev.is_ascii_uppercase() && next_lower)));
            if boundary {
                flush(&mut cur, &mut out);
            }
        }
        cur.push(c.to_ascii_lowercase());
    }
    flush(&mut cur, &mut out);
    let mut split = Vec::with_capacity(out.len());
    for t in out {
        let glued = ["left", "right"].iter().find_map(|s| {
            if t.len() > s.len() + 1 && t.starts_with(s) {
                Some((s.to_string(), t[s.len()..].to_string()))
            } else if t.len() > s.len() + 1 && t.ends_with(s) {
                Some((t[..t.len() - s.len()].to_string(), s.to_string()))
            } else {
                None
            }
        });
        match glued {
            Some((a, b)) => {
                split.push(a);
                split.push(b);
            }
            None => split.push(t),
        }
    }
    split
}

/// Lower-case words of a joint name: its [`tokens`] without the digit runs.
fn words(name: &str) -> Vec<String> {
    tokens(name).into_iter().filter(|t| !t.starts_with(|c: char| c.is_ascii_digit())).collect()
}

pub(crate) fn side_token(w: &str) -> Option<Side> {
    match w {
        "r" | "right" | "rt" => Some(Side::Right),
        "l" | "left" | "lt" => Some(Side::Left),
        _ => None,
    }
}

fn side_of(words: &[String]) -> Option<Side> {
    let r = words.iter().any(|w| side_token(w) == Some(Side::Right));
    let l = words.iter().any(|w| side_token(w) == Some(Side::Left));
    match (r, l) {
        (true, false) => Some(Side::Right),
        (false, true) => Some(Side::Left),
        _ => None,
    }
}

fn has(words: &[String], key: &str) -> bool {
    words.iter().any(|w| w == key)
}

/// Rank of a name as a hip (rear limb root); lower is better.
fn hip_rank(w: &[String]) -> Option<u8> {
    let front = has(w, "front") || has(w, "fore") || has(w, "arm");
    if front {
        return None;
    }
    if has(w, "thigh") {
        return Some(0);
    }
    if has(w, "up") && has(w, "leg") || has(w, "upleg") {
        return Some(1);
    }
    if has(w, "hip") {
        return Some(2);
    }
    let rear = has(w, "back") || has(w, "hind") || has(w, "rear");
    if rear && has(w, "upper") && has(w, "leg") {
        return Some(3);
    }
    if rear && has(w, "leg") {
        return Some(4);
    }
    if has(w, "leg") && !has(w, "foreleg") {
        return Some(5);
    }
    None
}

/// Rank of a name as a shoulder (front limb root); lower is better.
fn shoulder_rank(w: &[String]) -> Option<u8> {
    let rear = has(w, "back") || has(w, "hind") || has(w, "rear");
    if rear {
        return None;
    }
    if has(w, "upper") && has(w, "arm") || has(w, "upperarm") {
        return Some(0);
    }
    if has(w, "shoulder") {
        return Some(1);
    }
    if has(w, "front") && has(w, "leg") {
        return Some(2);
    }
    if has(w, "humerus") || has(w, "arm") {
        return Some(3);
    }
    if has(w, "clavicle") || has(w, "collar") {
        return Some(4);
    }
    if has(w, "wing") {
        return Some(5);
    }
    if has(w, "fin") || has(w, "pectoral") {
        return Some(6);
    }
    None
}

fn depth(parents: &[i64], mut j: usize) -> usize {
    let mut d = 0;
    while parents[j] >= 0 {
        j = parents[j] as usize;
        d += 1;
    }
    d
}

/// Best (right, left) pair for a ranking: the best rank present on both sides, then the joint nearest the root.
fn best_pair(names: &[String], parents: &[i64], rank: fn(&[String]) -> Option<u8>) -> Option<(usize, usize)> {
    let mut cands: Vec<(u8, usize, Side, usize)> = Vec::new();
    for (j, n) in names.iter().enumerate() {
        let w = words(n);
        if let (Some(r), Some(s)) = (rank(&w), side_of(&w)) {
            cands.push((r, depth(parents, j), s, j));
        }
    }
    for r in 0..=6u8 {
        let pick = |side: Side| cands.iter().filter(|c| c.0 == r && c.2 == side).min_by_key(|c| (c.1, c.3)).map(|c| c.3);
        if let (Some(a), Some(b)) = (pick(Side::Right), pick(Side::Left)) {
            return Some((a, b));
        }
    }
    None
}

/// Detect `[right hip, left hip, right shoulder, left shoulder]` by name. Hips: thigh / up-leg / hip / rear
/// leg; shoulders: upper arm / shoulder / front leg / humerus / clavicle / wing, each with a right/left
/// marker (`R`, `Right`, `.R`, `_r`, ...). If only one pair is found (a bird without legs, a snake with
/// arms...), it is used for both, which gives the same facing direction. `None` when nothing matches.
/// This is rule 1 of [`find_face_joints`](super::find_face_joints), which preprocessing uses.
pub fn detect_face_joints(names: &[String], parents: &[i64]) -> Option<[usize; 4]> {
    let hips = best_pair(names, parents, hip_rank);
    let shoulders = best_pair(names, parents, shoulder_rank);
    match (hips, shoulders) {
        (Some(h), Some(s)) => Some([h.0, h.1, s.0, s.1]),
        (Some(h), None) => Some([h.0, h.1, h.0, h.1]),
        (None, Some(s)) => Some([s.0, s.1, s.0, s.1]),
        (None, None) => None,
    }
}

/// Joint pairs whose names differ only by a left/right marker, `(right, left)`, in joint order of the right one:
/// the same [`tokens`] with one side token swapped in any position (`FrontLKnee`/`FrontRKnee`,
/// `Bip01_L_Thigh`, `LeftUpLeg`, `upper_arm.L`, `mixamorig:LeftUpLeg`, `Leg_L_11`), or, for names the tokens
/// do not split (four characters or more), the same name but one `l`/`r` at its start or end or beside a
/// separator (`lthigh`/`rthigh`).
pub fn mirrored_name_pairs(names: &[String]) -> Vec<(usize, usize)> {
    use std::collections::BTreeMap;
    let mut by_key: BTreeMap<String, (Vec<usize>, Vec<usize>)> = BTreeMap::new();
    for (j, n) in names.iter().enumerate() {
        let t = tokens(n);
        let sides: Vec<Side> = t.iter().filter_map(|w| side_token(w)).collect();
        let Some(&side) = sides.first() else { continue };
        if sides.iter().any(|&s| s != side) {
            continue;
        }
        let key: Vec<&str> = t.iter().map(|w| if side_token(w).is_some() { "*" } else { w.as_str() }).collect();
        let e = by_key.entry(key.join(" ")).or_default();
        if side == Side::Right {
            e.0.push(j);
        } else {
            e.1.push(j);
        }
    }
    let mut paired = vec![false; names.len()];
    let mut out = Vec::new();
    for (r, l) in by_key.values() {
        for (&a, &b) in r.iter().zip(l) {
            paired[a] = true;
            paired[b] = true;
            out.push((a, b));
        }
    }
    // glued single letters: `lthigh` / `rthigh`
    let base = |n: &str| n.rsplit(':').next().unwrap_or(n).chars().collect::<Vec<char>>();
    let bases: Vec<Vec<char>> = names.iter().map(|n| base(n)).collect();
    for a in 0..names.len() {
        for b in 0..names.len() {
            if paired[a] || paired[b] || a == b || bases[a].len() != bases[b].len() || bases[a].len() < 4 {
                continue;
            }
            let diff: Vec<usize> = (0..bases[a].len()).filter(|&i| bases[a][i] != bases[b][i]).collect();
            let &[i] = diff.as_slice() else { continue };
            let (x, y) = (bases[a][i], bases[b][i]);
            let same_case = x.is_ascii_uppercase() == y.is_ascii_uppercase();
            if !(same_case && x.eq_ignore_ascii_case(&'r') && y.eq_ignore_ascii_case(&'l')) {
                continue;
            }
            let edge = |k: Option<usize>| k.and_then(|k| bases[a].get(k)).is_none_or(|c| !c.is_ascii_alphanumeric());
            if edge(i.checked_sub(1)) || edge(Some(i + 1)) {
                paired[a] = true;
                paired[b] = true;
                out.push((a, b));
            }
        }
    }
    out.sort_unstable();
    out
}

/// Where a limb sits along the body by its name: `1` front (`front`, `fore`, arm, shoulder, wing, ...), `-1`
/// back (`back`, `hind`, `rear`, thigh, hip, ...), `0` unknown. Position words beat limb words, so that
/// `BackShoulder` (the Quaternius hind hip) is a back limb.
pub(crate) fn limb_hint(name: &str) -> i8 {
    let w = words(name);
    let any = |keys: &[&str]| w.iter().any(|x| keys.contains(&x.as_str()));
    if any(&["front", "fore", "frontal", "anterior"]) {
        1
    } else if any(&["back", "hind", "rear", "posterior"]) {
        -1
    } else if any(&["arm", "upperarm", "forearm", "shoulder", "clavicle", "collar", "humerus", "wing", "hand", "elbow", "finger", "foreleg", "pectoral"]) {
        1
    } else if any(&["thigh", "hip", "upleg", "femur", "pelvis", "hindleg"]) {
        -1
    } else {
        0
    }
}

/// `1` for a joint named like a head end (head, neck, jaw, skull, beak, ...), `-1` like a tail, else `0`.
pub(crate) fn head_tail_hint(name: &str) -> i8 {
    let w = words(name);
    let any = |keys: &[&str]| w.iter().any(|x| keys.contains(&x.as_str()));
    if any(&["head", "neck", "jaw", "skull", "beak", "snout", "muzzle", "nose", "mouth", "face", "eye", "horn", "trunk", "kubi", "atama", "ago"]) {
        1
    } else if any(&["tail", "tai", "sippo", "tailtip"]) {
        -1
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cleanup_matches_reference_examples() {
        assert_eq!(clean_joint_name("Bip01_R_Thigh"), "Right Thigh");
        assert_eq!(clean_joint_name("BN_Bip01_Pelvis"), "Pelvis");
        assert_eq!(clean_joint_name("BN_Finger_R_01_end_site"), "Finger Right end site");
        assert_eq!(clean_joint_name("NPC_LLeg1"), "Left Leg");
        assert_eq!(clean_joint_name("jt_momo_L"), "Thigh Left");
        assert_eq!(clean_joint_name("Bip01_L_Toe0Nub"), "Left Toe Nub");
    }

    #[test]
    fn face_joints_on_common_rigs() {
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        let names = s(&["Hips", "LeftUpLeg", "RightUpLeg", "Spine", "LeftShoulder", "LeftArm", "RightShoulder", "RightArm"]);
        let parents = [-1, 0, 0, 0, 3, 4, 3, 6];
        assert_eq!(detect_face_joints(&names, &parents), Some([2, 1, 6, 4]));
        let q = s(&["Body", "BackUpperLeg.L", "BackUpperLeg.R", "FrontShoulder.L", "FrontShoulder.R"]);
        assert_eq!(detect_face_joints(&q, &[-1, 0, 0, 0, 0]), Some([2, 1, 4, 3]));
        let bird = s(&["Body", "Humerus_R", "Humerus_L"]);
        assert_eq!(detect_face_joints(&bird, &[-1, 0, 0]), Some([1, 2, 1, 2]));
        assert_eq!(detect_face_joints(&s(&["Root", "A", "B"]), &[-1, 0, 1]), None);
    }

    #[test]
    fn tokens_split_sides_anywhere() {
        assert_eq!(tokens("FrontLKnee"), ["front", "l", "knee"]);
        assert_eq!(tokens("mixamorig:LeftUpLeg"), ["left", "up", "leg"]);
        assert_eq!(tokens("DEF_BN_Leg_L_11"), ["def", "bn", "leg", "l", "11"]);
        assert_eq!(tokens("upper_arm.L"), ["upper", "arm", "l"]);
        assert_eq!(tokens("LHipJoint"), ["l", "hip", "joint"]);
        assert_eq!(tokens("HeadTop_End"), ["head", "top", "end"]);
        assert_eq!(tokens("FFB.R"), ["ffb", "r"]);
        assert_eq!(tokens("rightarm"), ["right", "arm"]);
    }

    #[test]
    fn mirrored_names_in_any_position() {
        let s = |v: &[&str]| v.iter().map(|x| x.to_string()).collect::<Vec<_>>();
        let names = s(&[
            "Root",
            "FrontLKnee",
            "FrontRKnee",
            "Bip01_L_Thigh",
            "Bip01_R_Thigh",
            "upper_arm.L",
            "upper_arm.R",
            "mixamorig:LeftUpLeg",
            "mixamorig:RightUpLeg",
            "toe_l",
            "toe_r",
            "lthigh",
            "rthigh",
            "Leg_L_11",
            "Leg_R_11",
            "Leg_L_12",
            "Leg_R_12",
            "Tail",
            "Ear",
            "Eal",
        ]);
        assert_eq!(mirrored_name_pairs(&names), vec![(2, 1), (4, 3), (6, 5), (8, 7), (10, 9), (12, 11), (14, 13), (16, 15)], "(right, left); Ear / Eal is too short to tell");
    }
}
