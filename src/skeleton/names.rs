//! Joint names: the reference's cleanup into readable text (for the joint-name encoder), foot joints by name,
//! and detection of the four face joints (right hip, left hip, right shoulder, left shoulder) that define
//! a character's facing direction.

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
enum Side {
    Right,
    Left,
}

/// Lower-case words of a joint name (split on separators, case changes and digits), without rig prefixes.
fn words(name: &str) -> Vec<String> {
    let base = name.rsplit(':').next().unwrap_or(name); // `mixamorig:LeftArm`
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut prev_lower = false;
    for c in base.chars() {
        if !c.is_ascii_alphabetic() {
            if !cur.is_empty() {
                out.push(std::mem::take(&mut cur));
            }
            prev_lower = false;
            continue;
        }
        if c.is_ascii_uppercase() && prev_lower && !cur.is_empty() {
            out.push(std::mem::take(&mut cur));
        }
        prev_lower = c.is_ascii_lowercase();
        cur.push(c.to_ascii_lowercase());
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

fn side_of(words: &[String]) -> Option<Side> {
    let r = words.iter().any(|w| w == "r" || w == "right" || w == "rt");
    let l = words.iter().any(|w| w == "l" || w == "left" || w == "lt");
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
}
