//! Face and foot joints of any rig, from its names where they say enough and from its rest pose where they
//! do not: mirrored joint names (`FrontLKnee` / `FrontRKnee`), mirror-symmetric limbs of the rest pose, the
//! front/back of the body along its spine, and the chain ends that stand on the ground.
//!
//! Face joints, the first rule that gives a horizontal right-left direction in the rest pose (the rules are
//! spelled out in `docs/formats.md`, *Face and foot joints*):
//! 1. the name rule of [`detect_face_joints`](super::detect_face_joints) (thigh / up-leg / hip / rear leg,
//!    upper arm / shoulder / front leg / ..., each with a side marker), as it picks them; pairs that sit at one
//!    point are followed down their limbs; when it finds one pair only, the mirrored names may give the other;
//! 2. the limbs of [`mirrored_name_pairs`](super::mirrored_name_pairs) (names that differ only by a
//!    left/right token, in any position), sides from the names;
//!
//!    with sides from names, the body is checked: a rig that would face its tail (its names are mirrored, as in
//!    the 0 A.D. conversions) gets its sides swapped;
//! 3. the mirror-symmetric limbs of the rest pose, sides from the front/back of the body;
//! 4. else an error: the rig has no left/right structure.
//!
//! Foot joints: the name rule of [`foot_joints`](super::foot_joints), else the ends of mirrored limbs that
//! hang down to the ground in the rest pose or the bind pose, with their mirror images.

use super::children_of;
use super::names::{detect_face_joints, foot_joints, head_tail_hint, limb_hint, mirrored_name_pairs};
use crate::math::{add, cross, dot, norm, scale, sub, Vec3};

const UP: Vec3 = [0.0, 1.0, 0.0];
/// Limbs chosen by mirrored names or geometry are followed down to a pair at least this share of the rig's size
/// apart (horizontally), for a stable facing direction.
const MIN_SEPARATION: f64 = 0.02;
/// A pair of joints closer than this share of the rig's size (horizontally) sits at one point: no direction.
const COINCIDENT: f64 = 1e-3;
/// Limbs shorter than this share of the longest limb (ears, eyes, fingers) are not used as face joints.
const MAJOR_LIMB: f64 = 0.5;
/// A chain end this close to the lowest joint (share of the rest pose's height) touches the ground (a hoof tip
/// that points down in a walking frame sits 6 % of the height below the other hooves).
const GROUND_TOLERANCE: f64 = 0.1;

/// Which rule gave a rig's face joints.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FaceRule {
    /// The name rule (limb words and side markers).
    Names,
    /// Joint names that differ only by a left/right token.
    MirroredNames,
    /// Mirror-symmetric limbs of the rest pose.
    Geometry,
}

impl FaceRule {
    pub fn as_str(self) -> &'static str {
        match self {
            FaceRule::Names => "names",
            FaceRule::MirroredNames => "mirrored-names",
            FaceRule::Geometry => "geometry",
        }
    }
}

/// Which rule gave a rig's foot joints.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FootRule {
    /// Names with toe / foot / phalanx / hoof / ashi (the reference's rule).
    Names,
    /// Ends of mirrored limbs that hang down to the ground in the rest pose.
    Ground,
    /// Nothing found: foot contact is always 0.
    Nothing,
}

impl FootRule {
    pub fn as_str(self) -> &'static str {
        match self {
            FootRule::Names => "names",
            FootRule::Ground => "ground",
            FootRule::Nothing => "none",
        }
    }
}

/// Face joints found by [`find_face_joints`].
#[derive(Clone, Debug, PartialEq)]
pub struct FoundFace {
    /// `[right hip, left hip, right shoulder, left shoulder]`.
    pub joints: [usize; 4],
    pub rule: FaceRule,
    /// What the user should know: the sides of the names were swapped (mirrored names), or the front of the
    /// body could only be guessed (geometry without a head, tail or toe cue).
    pub note: Option<String>,
}

/// The rest pose as the detection sees it.
struct Geometry<'a> {
    parents: &'a [i64],
    children: Vec<Vec<usize>>,
    /// Global positions of the rest pose (y up).
    rest: &'a [Vec3],
    /// Global positions with every local rotation the identity (the hierarchy's own offsets).
    bind: Vec<Vec3>,
    /// Bone lengths (local translation lengths).
    bone: Vec<f64>,
    /// Bounding-box diagonal of the rest pose.
    size: f64,
    ground: f64,
    height: f64,
}

fn diagonal(p: &[Vec3]) -> f64 {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for q in p {
        for k in 0..3 {
            lo[k] = lo[k].min(q[k]);
            hi[k] = hi[k].max(q[k]);
        }
    }
    let d = norm(sub(hi, lo));
    if d.is_finite() {
        d
    } else {
        0.0
    }
}

fn horizontal(v: Vec3) -> Vec3 {
    [v[0], 0.0, v[2]]
}

fn unit(v: Vec3) -> Vec3 {
    scale(v, 1.0 / norm(v))
}

impl<'a> Geometry<'a> {
    fn new(parents: &'a [i64], rest: &'a [Vec3], translations: &[Vec3]) -> Self {
        let n = parents.len();
        let mut bind = vec![[0.0; 3]; n];
        for j in 0..n {
            let t = translations.get(j).copied().unwrap_or([0.0; 3]);
            bind[j] = match parents[j] {
                p if p >= 0 && (p as usize) < j => add(bind[p as usize], t),
                _ => t,
            };
        }
        let bone = (0..n).map(|j| if parents[j] < 0 { 0.0 } else { translations.get(j).map(|t| norm(*t)).unwrap_or(0.0) }).collect();
        let ground = rest.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min);
        let top = rest.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max);
        Geometry { parents, children: children_of(parents), rest, bind, bone, size: diagonal(rest), ground, height: (top - ground).max(0.0) }
    }

    fn parent(&self, j: usize) -> Option<usize> {
        (self.parents[j] >= 0).then(|| self.parents[j] as usize)
    }

    /// Horizontal right-left vector of a pair in the rest pose.
    fn across(&self, a: usize, b: usize) -> Vec3 {
        horizontal(sub(self.rest[a], self.rest[b]))
    }

    /// Longest path (sum of bone lengths) from `j` down to a chain end.
    fn reach(&self, j: usize) -> f64 {
        self.children[j].iter().map(|&c| self.bone[c] + self.reach(c)).fold(0.0, f64::max)
    }

    fn is_ancestor(&self, a: usize, mut j: usize) -> bool {
        loop {
            if j == a {
                return true;
            }
            match self.parent(j) {
                Some(p) => j = p,
                None => return false,
            }
        }
    }
}

/// Mirrored joints: `(a, b)` pairs (a is the right one when the pairs come from names) and each joint's mirror.
#[derive(Clone, Debug, Default)]
struct Pairs {
    list: Vec<(usize, usize)>,
    mirror: Vec<Option<usize>>,
}

impl Pairs {
    fn new(n: usize, list: Vec<(usize, usize)>) -> Self {
        let mut mirror = vec![None; n];
        for &(a, b) in &list {
            mirror[a] = Some(b);
            mirror[b] = Some(a);
        }
        Pairs { list, mirror }
    }
}

/// Find `[right hip, left hip, right shoulder, left shoulder]` for a rig: by name, by mirrored names, or by
/// the mirror symmetry of its rest pose (see the module documentation). `rest`: global joint positions of the
/// rest pose, y up; `translations`: the rest pose's local joint translations (its offsets). The error says
/// why nothing was found (no left/right structure, or left and right joints that coincide).
pub fn find_face_joints(names: &[String], parents: &[i64], rest: &[Vec3], translations: &[Vec3]) -> Result<FoundFace, String> {
    let n = parents.len();
    if names.len() != n || rest.len() != n || n < 2 {
        return Err(format!("{} names, {} parents and {} rest positions: cannot look for face joints", names.len(), n, rest.len()));
    }
    super::validate_parents(parents).map_err(|e| e.to_string())?;
    let g = Geometry::new(parents, rest, translations);
    if g.size <= 0.0 || !g.size.is_finite() {
        return Err("no left/right structure: every joint of the rest pose is at one point".into());
    }
    let mut why = Vec::new();
    let by_mirrored_names = Pairs::new(n, mirrored_name_pairs(names));
    let mirrored = choose(names, &g, &by_mirrored_names, true);
    let mut named = None;
    if let Some(f) = detect_face_joints(names, parents) {
        named = if norm(add(g.across(f[0], f[1]), g.across(f[2], f[3]))) >= COINCIDENT * g.size {
            Some(f)
        } else {
            // pairs at one point in the rest pose (hip joints on the pelvis) are followed down their limbs
            let hips = settle(&g, &by_mirrored_names, f[0], f[1], COINCIDENT);
            let shoulders = settle(&g, &by_mirrored_names, f[2], f[3], COINCIDENT);
            match (hips, shoulders) {
                (Some(h), Some(s)) => Some([h.0, h.1, s.0, s.1]),
                (Some(p), None) | (None, Some(p)) => Some([p.0, p.1, p.0, p.1]),
                (None, None) => None,
            }
        };
        if let (Some(f), Some((m, _))) = (named.as_mut(), &mirrored) {
            // one pair by name (a bird's legs, a fish's fins): mirrored names may give the other
            let (h, s) = ((m[0], m[1]), (m[2], m[3]));
            if f[0] == f[2] && f[1] == f[3] && h != s {
                if g.is_ancestor(h.0, f[0]) && g.is_ancestor(h.1, f[1]) {
                    *f = [f[0], f[1], s.0, s.1];
                } else if g.is_ancestor(s.0, f[0]) && g.is_ancestor(s.1, f[1]) {
                    *f = [h.0, h.1, f[0], f[1]];
                }
            }
        }
        if named.is_none() {
            why.push(format!(
                "the joints named as its sides ({} / {}{}) coincide in the rest pose",
                names[f[0]],
                names[f[1]],
                if f[0] != f[2] { format!(", {} / {}", names[f[2]], names[f[3]]) } else { String::new() }
            ));
        }
    }
    let by_names = named.map(|f| (f, FaceRule::Names)).or_else(|| mirrored.map(|(f, _)| (f, FaceRule::MirroredNames)));
    if let Some((f, rule)) = by_names {
        // sides from names, checked against the body: mirrored names (the rig faces its tail) are swapped
        if facing_reversed(names, &g, &f) {
            let note = format!("its left/right names are mirrored in the rest pose (with {} as its right side it would face its tail): its sides are swapped", names[f[0]]);
            let mut joints = [f[1], f[0], f[3], f[2]];
            if rule == FaceRule::MirroredNames {
                // front and back were told by the names' facing: tell them again with the sides swapped
                let swapped = Pairs::new(n, by_mirrored_names.list.iter().map(|&(a, b)| (b, a)).collect());
                if let Some((m, _)) = choose(names, &g, &swapped, true) {
                    joints = m;
                }
            }
            return Ok(FoundFace { joints, rule, note: Some(note) });
        }
        return Ok(FoundFace { joints: f, rule, note: None });
    }
    let geometric = geometric_pairs(&g);
    if let Some((joints, note)) = choose(names, &g, &geometric, false) {
        return Ok(FoundFace { joints, rule: FaceRule::Geometry, note });
    }
    if why.is_empty() {
        why.push(if by_mirrored_names.list.is_empty() {
            "no joint pair whose names differ only by a left/right marker".to_string()
        } else {
            format!("its {} pairs of mirrored names give no right-left direction in the rest pose", by_mirrored_names.list.len())
        });
    }
    why.push(if geometric.list.is_empty() {
        "no mirror-symmetric pair of limbs in the rest pose".to_string()
    } else {
        "its mirror-symmetric limbs give no horizontal right-left direction in the rest pose".to_string()
    });
    Err(format!("no left/right structure: {}", why.join("; ")))
}

/// Do face joints whose sides come from names make the rig face backwards? Yes when the body says so clearly
/// and nothing says otherwise: joints named head / neck / jaw lie behind joints named tail (by 15 % of the
/// rig's size along the facing direction), or the shoulders lie behind the hips (by 10 %). A biped (head
/// above the hips, shoulders above the hips) never gives such evidence, so its names are always kept.
fn facing_reversed(names: &[String], g: &Geometry, f: &[usize; 4]) -> bool {
    let across = add(g.across(f[0], f[1]), g.across(f[2], f[3]));
    if norm(across) <= 0.0 {
        return false;
    }
    let forward = unit(cross(UP, across));
    let n = g.parents.len();
    let unsided = |j: &usize| super::names::tokens(&names[*j]).iter().all(|w| super::names::side_token(w).is_none());
    let heads: Vec<usize> = (0..n).filter(unsided).filter(|&j| head_tail_hint(&names[j]) > 0).collect();
    let tails: Vec<usize> = (0..n).filter(unsided).filter(|&j| head_tail_hint(&names[j]) < 0).collect();
    let mean = |js: &[usize]| scale(js.iter().fold([0.0; 3], |a, &j| add(a, g.rest[j])), 1.0 / js.len() as f64);
    let mut votes = Vec::new();
    if !heads.is_empty() && !tails.is_empty() {
        let d = dot(sub(mean(&heads), mean(&tails)), forward) / g.size;
        if d.abs() > 0.15 {
            votes.push(d);
        }
    }
    if f[0] != f[2] || f[1] != f[3] {
        let d = dot(sub(mean(&[f[2], f[3]]), mean(&[f[0], f[1]])), forward) / g.size;
        if d.abs() > 0.1 {
            votes.push(d);
        }
    }
    !votes.is_empty() && votes.iter().all(|&d| d < 0.0)
}

/// Foot-contact joints: the name rule, else the ends of mirrored limbs that hang down to the ground in the rest
/// pose (and their mirror images), each with its joints on the ground above it and all their descendants.
/// Sorted ascending.
pub fn find_foot_joints(names: &[String], parents: &[i64], rest: &[Vec3], translations: &[Vec3]) -> (Vec<usize>, FootRule) {
    if names.len() != parents.len() || super::validate_parents(parents).is_err() {
        return (vec![], FootRule::Nothing);
    }
    let by_name = foot_joints(names, parents);
    if !by_name.is_empty() {
        return (by_name, FootRule::Names);
    }
    let n = parents.len();
    if rest.len() != n || n < 2 {
        return (vec![], FootRule::Nothing);
    }
    let g = Geometry::new(parents, rest, translations);
    let mut pairs = Pairs::new(n, mirrored_name_pairs(names));
    if pairs.list.is_empty() {
        pairs = geometric_pairs(&g);
    }
    let feet = ground_feet(names, &g, &pairs);
    if feet.is_empty() {
        (feet, FootRule::Nothing)
    } else {
        (feet, FootRule::Ground)
    }
}

/// The ends of major mirrored limbs that hang down to the ground, in the rest pose or in the bind pose (the rig
/// as modelled, where a walking or galloping rest frame has its feet in the air). A rig needs two such limb
/// pairs or more (legs and arms, four legs, ...): a bird whose only limbs are its wings, or a fish with its
/// fins, gets none; limbs named wing / fin never count.
fn ground_feet(names: &[String], g: &Geometry, pairs: &Pairs) -> Vec<usize> {
    let n = g.parents.len();
    let limbs = limbs(g, pairs);
    if limbs.len() < 2 {
        return vec![];
    }
    let not_leg = |j: usize| super::names::tokens(&names[j]).iter().any(|w| ["wing", "fin", "feather", "pectoral", "flipper"].contains(&w.as_str()));
    let mut roots = Vec::new();
    for pose in [g.rest, &g.bind[..]] {
        let ground = pose.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min);
        let height = pose.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max) - ground;
        if height <= 0.0 || !height.is_finite() {
            continue;
        }
        let low = |j: usize| pose[j][1] - ground <= GROUND_TOLERANCE * height;
        for limb in &limbs {
            for top in [limb.top, pairs.mirror[limb.top].unwrap_or(limb.top)] {
                if not_leg(top) {
                    continue;
                }
                for leaf in super::subtree(g.parents, top) {
                    if !g.children[leaf].is_empty() || !low(leaf) || not_leg(leaf) {
                        continue;
                    }
                    // the limb hangs down to its end: it rises a quarter of the height, more than it reaches sideways
                    let d = sub(pose[top], pose[leaf]);
                    if d[1] < 0.25 * height || d[1] < 0.5 * norm(horizontal(d)) {
                        continue;
                    }
                    // the foot: the chain's last joint (an End Site only marks where its bone ends), and the joints
                    // above it that are on the ground too
                    let mut foot = match g.parent(leaf) {
                        Some(p) if p != top && names[leaf].ends_with("_end_site") => p,
                        _ => leaf,
                    };
                    while let Some(p) = g.parent(foot) {
                        if p == top || !low(p) {
                            break;
                        }
                        foot = p;
                    }
                    roots.push(foot);
                    if let Some(m) = pairs.mirror[foot] {
                        roots.push(m);
                    }
                }
            }
        }
    }
    let mut mark = vec![false; n];
    let mut stack = roots;
    while let Some(j) = stack.pop() {
        if !mark[j] {
            mark[j] = true;
            stack.extend_from_slice(&g.children[j]);
        }
    }
    (0..n).filter(|&j| mark[j]).collect()
}

/// A mirrored pair of limbs: `a` / `b` the first pair down the limb that is apart in the rest pose.
struct Limb {
    a: usize,
    b: usize,
    /// The limb root (top of the mirrored chain) on `a`'s side.
    top: usize,
    /// Longest chain from the limb root down (bone lengths).
    reach: f64,
}

/// Follow a mirrored pair down its limb to the first pair that is apart in the rest pose (hip joints that sit
/// at one point have legs that are not).
fn settle(g: &Geometry, pairs: &Pairs, mut a: usize, mut b: usize, min: f64) -> Option<(usize, usize)> {
    while norm(g.across(a, b)) < min * g.size {
        let next = g.children[a]
            .iter()
            .filter_map(|&c| pairs.mirror[c].filter(|&d| g.parent(d) == Some(b)).map(|d| (c, d)))
            .max_by_key(|&(c, _)| (super::subtree(g.parents, c).len(), std::cmp::Reverse(c)));
        (a, b) = next?;
    }
    Some((a, b))
}

/// The major mirrored limbs: the topmost mirrored pairs, settled, at least half as long as the longest;
/// longest first.
fn limbs(g: &Geometry, pairs: &Pairs) -> Vec<Limb> {
    let mut out: Vec<Limb> = Vec::new();
    for &(a0, b0) in &pairs.list {
        let top = match (g.parent(a0), g.parent(b0)) {
            (Some(pa), Some(pb)) => pairs.mirror[pa] != Some(pb),
            _ => false,
        };
        if !top {
            continue;
        }
        let reach = g.reach(a0).max(g.reach(b0));
        if let Some((a, b)) = settle(g, pairs, a0, b0, MIN_SEPARATION) {
            out.push(Limb { a, b, top: a0, reach });
        }
    }
    let longest = out.iter().map(|l| l.reach).fold(0.0, f64::max);
    out.retain(|l| l.reach >= MAJOR_LIMB * longest && l.reach > 0.0);
    out.sort_by(|x, y| y.reach.total_cmp(&x.reach).then(x.a.cmp(&y.a)));
    out
}

/// Choose the face joints among mirrored pairs: the major limbs ([`limbs`]), then hips = the rearmost /
/// lowest, shoulders = the frontmost / highest (names like `front`, `hind`, `arm`, `thigh` first).
/// `labelled`: the first joint of each pair is the right one; else the sides come from the front of the body.
/// Returns the joints and, when the front was guessed, a note.
fn choose(names: &[String], g: &Geometry, pairs: &Pairs, labelled: bool) -> Option<([usize; 4], Option<String>)> {
    if g.size <= 0.0 || !g.size.is_finite() {
        return None;
    }
    let mut limbs = limbs(g, pairs);
    let first = limbs.first()?;
    let mut note = None;
    let forward = if labelled {
        let across = limbs.iter().fold([0.0; 3], |s, l| add(s, g.across(l.a, l.b)));
        if norm(across) < MIN_SEPARATION * g.size {
            return None;
        }
        unit(cross(UP, across))
    } else {
        let reference = g.across(first.a, first.b);
        let across = limbs.iter().fold([0.0; 3], |s, l| {
            let v = g.across(l.a, l.b);
            add(s, if dot(v, reference) < 0.0 { scale(v, -1.0) } else { v })
        });
        let s = unit(cross(UP, across));
        let sign = match front_sign(names, g, pairs, s) {
            Some(v) => v,
            None => {
                note = Some(
                    "the front of the body could not be told from the rest pose (no head, tail or toe cue): the facing direction may be reversed; pass --face-joints to fix it"
                        .to_string(),
                );
                1.0
            }
        };
        let f = scale(s, sign);
        let right = cross(f, UP);
        for l in limbs.iter_mut() {
            if dot(sub(g.rest[l.a], g.rest[l.b]), right) < 0.0 {
                std::mem::swap(&mut l.a, &mut l.b);
            }
        }
        f
    };
    let key = |l: &Limb| {
        let mid = scale(add(g.rest[l.a], g.rest[l.b]), 0.5);
        (limb_hint(&names[l.a]), dot(mid, forward) + mid[1])
    };
    let cmp = |x: &&Limb, y: &&Limb| {
        let (kx, ky) = (key(x), key(y));
        kx.0.cmp(&ky.0).then(kx.1.total_cmp(&ky.1))
    };
    let hips = limbs.iter().min_by(cmp)?;
    let shoulders = limbs.iter().max_by(cmp)?;
    Some(([hips.a, hips.b, shoulders.a, shoulders.b], note))
}

/// Which way along `s` (a horizontal direction across the right-left axis) the body faces: `+1` or `-1`,
/// from (1) joints named head / neck / jaw or tail, (2) the ends of the body's midline (the joints without a
/// mirror image), the higher one being the head, (3) the toes (the last bones of the limbs on the ground
/// point forward), (4) the midline's ends again, the one at the end of the longer unbranched chain being the
/// tail. `None` when no cue says.
fn front_sign(names: &[String], g: &Geometry, pairs: &Pairs, s: Vec3) -> Option<f64> {
    let n = g.parents.len();
    let mean = |js: &[usize]| scale(js.iter().fold([0.0; 3], |a, &j| add(a, g.rest[j])), 1.0 / js.len() as f64);
    let midline: Vec<usize> = (0..n).filter(|&j| pairs.mirror[j].is_none()).collect();
    let decide = |d: f64, min: f64| (d.abs() > min).then_some(d.signum());
    // 1. head / tail names
    let heads: Vec<usize> = midline.iter().copied().filter(|&j| head_tail_hint(&names[j]) > 0).collect();
    let tails: Vec<usize> = midline.iter().copied().filter(|&j| head_tail_hint(&names[j]) < 0).collect();
    let all: Vec<usize> = (0..n).collect();
    let d = match (heads.is_empty(), tails.is_empty()) {
        (false, false) => Some(dot(sub(mean(&heads), mean(&tails)), s)),
        (false, true) => Some(dot(sub(mean(&heads), mean(&all)), s)),
        (true, false) => Some(dot(sub(mean(&all), mean(&tails)), s)),
        (true, true) => None,
    };
    if let Some(v) = d.and_then(|d| decide(d, 0.05 * g.size)) {
        return Some(v);
    }
    // the midline's ends along s
    let proj = |j: &usize| dot(g.rest[*j], s);
    let ends = match (midline.iter().max_by(|a, b| proj(a).total_cmp(&proj(b))), midline.iter().min_by(|a, b| proj(a).total_cmp(&proj(b)))) {
        (Some(&hi), Some(&lo)) if proj(&hi) - proj(&lo) > 0.25 * g.size => Some((hi, lo)),
        _ => None,
    };
    // 2. the higher end is the head
    if let Some((hi, lo)) = ends {
        if let Some(v) = decide(g.rest[hi][1] - g.rest[lo][1], 0.02 * g.size) {
            return Some(v);
        }
    }
    // 3. toes: the last bones of the mirrored chain ends on the ground
    let tol = GROUND_TOLERANCE * g.height;
    let toes = (1..n)
        .filter(|&j| g.children[j].is_empty() && pairs.mirror[j].is_some() && g.rest[j][1] - g.ground <= tol)
        .filter_map(|j| g.parent(j).map(|p| dot(sub(g.rest[j], g.rest[p]), s)))
        .sum::<f64>();
    if let Some(v) = decide(toes, 1e-3 * g.size) {
        return Some(v);
    }
    // 4. the tail is the longer unbranched chain
    let (hi, lo) = ends?;
    let chain = |mut j: usize| {
        let mut k = 1;
        while let Some(p) = g.parent(j) {
            if g.children[p].len() != 1 {
                break;
            }
            j = p;
            k += 1;
        }
        k as f64
    };
    decide(chain(lo) - chain(hi), 0.5)
}

/// Canonical shape of each joint's subtree (children's shapes sorted), for matching limbs.
fn shapes(children: &[Vec<usize>]) -> Vec<String> {
    let n = children.len();
    let mut out = vec![String::new(); n];
    for j in (0..n).rev() {
        let mut c: Vec<&str> = children[j].iter().map(|&k| out[k].as_str()).collect();
        c.sort_unstable();
        out[j] = format!("({})", c.concat());
    }
    out
}

/// Joint-to-joint correspondence of two subtrees of the same shape (children in shape order, then index order).
fn correspond(children: &[Vec<usize>], shape: &[String], a: usize, b: usize, out: &mut Vec<(usize, usize)>) {
    out.push((a, b));
    let sorted = |j: usize| {
        let mut c = children[j].clone();
        c.sort_by(|x, y| shape[*x].cmp(&shape[*y]).then(x.cmp(y)));
        c
    };
    for (x, y) in sorted(a).into_iter().zip(sorted(b)) {
        correspond(children, shape, x, y, out);
    }
}

/// Mirror-symmetric sibling limbs: same shape, same bone lengths, and one the reflection of the other through a
/// plane, the plane shared by as many limbs (and midline joints on it) as possible. Tried on the bind pose
/// (identity rotations: the rig as modelled) and on the rest pose; the one where more joints are mirrored wins.
fn geometric_pairs(g: &Geometry) -> Pairs {
    let n = g.parents.len();
    let shape = shapes(&g.children);
    let mut found: Option<(usize, Vec<(usize, usize)>)> = None;
    for pose in [&g.bind[..], g.rest] {
        let size = diagonal(pose);
        if size <= 0.0 {
            continue;
        }
        struct Cand {
            corr: Vec<(usize, usize)>,
            normal: Vec3,
            offset: f64,
            error: f64,
        }
        let mut cands = Vec::new();
        for p in 0..n {
            let ch = &g.children[p];
            for (i, &c1) in ch.iter().enumerate() {
                for &c2 in &ch[i + 1..] {
                    // limbs of one joint (a star of end sites) say nothing about left and right
                    if shape[c1] != shape[c2] || g.children[c1].is_empty() {
                        continue;
                    }
                    let mut corr = Vec::new();
                    correspond(&g.children, &shape, c1, c2, &mut corr);
                    let same_bones = corr.iter().all(|&(x, y)| (g.bone[x] - g.bone[y]).abs() <= 0.05 * g.bone[x].max(g.bone[y]) + 1e-9 * size);
                    if !same_bones {
                        continue;
                    }
                    let diff = corr.iter().fold([0.0; 3], |s, &(x, y)| add(s, sub(pose[x], pose[y])));
                    if norm(diff) < 1e-3 * size * corr.len() as f64 {
                        continue;
                    }
                    let normal = unit(diff);
                    let offset = corr.iter().map(|&(x, y)| dot(scale(add(pose[x], pose[y]), 0.5), normal)).sum::<f64>() / corr.len() as f64;
                    let extent = corr.iter().map(|&(x, y)| norm(sub(pose[x], pose[c1])).max(norm(sub(pose[y], pose[c2])))).fold(0.0, f64::max) + norm(sub(pose[c1], pose[c2]));
                    let error = corr
                        .iter()
                        .map(|&(x, y)| {
                            let q = pose[x];
                            norm(sub(sub(q, scale(normal, 2.0 * (dot(q, normal) - offset))), pose[y]))
                        })
                        .fold(0.0, f64::max);
                    if error <= 0.05 * extent + 1e-9 * size {
                        cands.push(Cand { corr, normal, offset, error });
                    }
                }
            }
        }
        // the plane most limbs share; disjoint limbs, largest first
        let mut best: Option<(usize, Vec<usize>)> = None;
        for seed in &cands {
            let mut members: Vec<usize> = (0..cands.len())
                .filter(|&k| {
                    let c = &cands[k];
                    let d = dot(c.normal, seed.normal);
                    let off = if d < 0.0 { -c.offset } else { c.offset };
                    d.abs() >= 0.985 && (off - seed.offset).abs() <= 0.05 * size
                })
                .collect();
            members.sort_by(|&x, &y| cands[y].corr.len().cmp(&cands[x].corr.len()).then(cands[x].error.total_cmp(&cands[y].error)));
            let mut used = vec![false; n];
            let mut chosen = Vec::new();
            let mut score = 0;
            for k in members {
                if cands[k].corr.iter().any(|&(x, y)| used[x] || used[y]) {
                    continue;
                }
                for &(x, y) in &cands[k].corr {
                    used[x] = true;
                    used[y] = true;
                }
                score += 2 * cands[k].corr.len();
                chosen.push(k);
            }
            score += (0..n).filter(|&j| !used[j] && (dot(pose[j], seed.normal) - seed.offset).abs() <= 0.02 * size).count();
            if best.as_ref().is_none_or(|(s, _)| score > *s) {
                best = Some((score, chosen));
            }
        }
        if let Some((score, chosen)) = best {
            if found.as_ref().is_none_or(|(s, _)| score > *s) {
                found = Some((score, chosen.iter().flat_map(|&k| cands[k].corr.iter().copied()).collect()));
            }
        }
    }
    Pairs::new(n, found.map(|(_, list)| list).unwrap_or_default())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(v: &[&str]) -> Vec<String> {
        v.iter().map(|x| x.to_string()).collect()
    }

    /// Global positions from local offsets (identity rotations).
    fn fk(parents: &[i64], t: &[Vec3]) -> Vec<Vec3> {
        let mut p = vec![[0.0; 3]; t.len()];
        for j in 0..t.len() {
            p[j] = if parents[j] < 0 { t[j] } else { add(p[parents[j] as usize], t[j]) };
        }
        p
    }

    /// A quadruped facing +z (right = -x): root, spine, head, tail, 4 legs of 3 joints.
    fn quadruped(names: &[&str]) -> (Vec<String>, Vec<i64>, Vec<Vec3>) {
        let parents = vec![-1, 0, 1, 0, 0, 4, 5, 0, 7, 8, 1, 10, 11, 1, 13, 14];
        let t = vec![
            [0.0, 0.5, 0.0],
            [0.0, 0.0, 0.4],
            [0.0, 0.2, 0.2],
            [0.0, 0.0, -0.3],
            [-0.1, 0.0, 0.0],
            [0.0, -0.25, 0.0],
            [0.0, -0.25, 0.02],
            [0.1, 0.0, 0.0],
            [0.0, -0.25, 0.0],
            [0.0, -0.25, 0.02],
            [-0.1, 0.0, 0.0],
            [0.0, -0.25, 0.0],
            [0.0, -0.25, 0.02],
            [0.1, 0.0, 0.0],
            [0.0, -0.25, 0.0],
            [0.0, -0.25, 0.02],
        ];
        (s(names), parents, t)
    }

    #[test]
    fn mirrored_names_in_any_position() {
        let (names, parents, t) = quadruped(&[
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
        ]);
        let p = fk(&parents, &t);
        let f = find_face_joints(&names, &parents, &p, &t).unwrap();
        assert_eq!(f.joints, [4, 7, 10, 13]);
        assert_eq!(f.rule, FaceRule::MirroredNames);
        let (feet, rule) = find_foot_joints(&names, &parents, &p, &t);
        assert_eq!(rule, FootRule::Ground);
        assert_eq!(feet, vec![6, 9, 12, 15]);
    }

    #[test]
    fn geometry_without_names() {
        let names: Vec<String> = (0..16).map(|j| format!("J{j}")).collect();
        let (_, parents, t) = quadruped(&[]);
        let p = fk(&parents, &t);
        let f = find_face_joints(&names, &parents, &p, &t).unwrap();
        assert_eq!(f.rule, FaceRule::Geometry);
        assert_eq!(f.joints, [4, 7, 10, 13], "{:?}", f);
        assert!(f.note.is_none());
    }

    #[test]
    fn no_left_right_structure() {
        let names = s(&["Root", "A", "B", "C"]);
        let parents = [-1, 0, 1, 2];
        let t = [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.5, 1.0]];
        let p = fk(&parents, &t);
        let e = find_face_joints(&names, &parents, &p, &t).unwrap_err();
        assert!(e.contains("no left/right structure"), "{e}");
    }
}
