//! Foot-contact clean-up of generated clips: the contact channel (feature 12) marks the frames where a foot
//! is planted; each run of such frames is pinned at the foot's average position by an IK solve on the leg
//! chain above it, with short blends into and out of the pin, never pushing a joint below the ground.
//!
//! - **Feet.** A foot is a topmost foot joint (`cond.foot_joints`: e.g. a hoof, whose End Site is a foot
//!   joint too) with everything below it. It is in contact in a frame when any of its foot joints is
//!   (channel 12 > 0.5); runs of contact frames with gaps of at most [`FootCleanup::bridge_gap`] frames
//!   bridged.
//! - **Plants.** A run is pinned as one *plant* while the foot stays within [`FootCleanup::wander`] × the
//!   rig's rest height of its mean position and the pin, and where it holds the foot, stay within the leg's
//!   reach; a run over which the foot travels further (the model says "contact" while the foot moves) is
//!   split into plants with a [`FootCleanup::blend`]-frame step from one pin to the next. Where no plant of
//!   [`FootCleanup::min_frames`] frames can start within that bound (the foot travels faster, the data's
//!   absolute contact rule still passing it on a small rig), one within [`FootCleanup::loose_wander`] is
//!   tried. A plant holds the foot at its mean position and its mean orientation (so the joints below it, a
//!   toe or a hoof tip, stay put too), raised to the lowest height the foot may have in every frame of the
//!   plant (see the ground rule). Vertically the foot keeps the model's own height where that stays within
//!   [`FootCleanup::vertical_give`] × the rig height of the pin's (clamped to that band elsewhere): skating
//!   is horizontal, and holding the small vertical motion flat bent the legs away from the model's pose
//!   for nothing the feet gained.
//! - **Root.** Where the model slides the whole body (the feet "in contact" drift with it), pinning the feet
//!   alone would bend the legs against the drift. So first ([`FootCleanup::slide_root`]) the plants are
//!   found on the clip as it is, and per frame the mean of the planted feet's steady slide (the slope of a
//!   least-squares line through each foot's horizontal positions over its plant) is taken off the root's
//!   horizontal path: with the body-relative pose kept, the root displacement that leaves the least squared
//!   slide on those feet. Only the horizontal velocity channels change (9 and 11 of every joint, the root's
//!   path being their integral); the plants are then found again and pinned on the moved clip. Feet that do
//!   not slide leave the root's path as it was; a body whose legs sweep back under it now travels as its
//!   legs say (the root speed follows the legs: on the shipped model, horse 0.79 → 1.31 × the real clips').
//! - **Blends.** Before and after a plant the target is `p + w (pin − p)` (and the orientation likewise),
//!   `w` easing from 0 to 1 over [`FootCleanup::blend`] frames; between two plants of one foot the weights
//!   sum to 1, a step from pin to pin, lifted on an arc (`4 w (1 − w)` × half the step's horizontal length,
//!   at most a quarter of the leg's reach) so that the foot steps rather than slides.
//! - **Solve.** The leg chain is the joints above the foot with a single child each, at most
//!   [`FootCleanup::chain_bones`] of them, below the root. [`super::ik::fabrik`] places the chain on the
//!   target (bone lengths kept, the chain's top fixed) and the foot's subtree follows rigidly; the
//!   project's basic IK ([`super::ik::basic_ik`]) turns these positions into rotations. Only the chains'
//!   and feet's rotations are taken from it.
//! - **Ground.** No joint the clean-up moves ends lower than `min(0, its own height in that frame)`: a
//!   frame whose solve breaks that is solved again with the foot raised.
//! - **Features.** The rotation slots of the moved joints change, and the moved joints' position and
//!   velocity channels become those of the cleaned pose, blended with the clip's own with the same `w`:
//!   frames away from the contacts keep their features bit for bit (the root's moved path changes only the
//!   velocity channels of frames inside a plant).
//! - **Labels.** A foot joint's contact channel stays 1 only where the cleaned pose passes the rule that
//!   labelled the training data (`process::features`: squared speed ≤ `FOOT_CONTACT_VEL_THRESH`, height ≤
//!   `FOOT_CONTACT_HEIGHT_THRESH`) and the foot is not stepping from one plant to the next; the model's
//!   "contact" where the foot still travels (a step between two plants, a run too short or too loose to
//!   pin) is cleared, so the label describes the clip it ships
//!   with and `eval`'s skating measures generated and real feet by the same rule. Labels are never set.

use super::{ik, recover, FEATURE_LEN};
use crate::error::{Error, Result};
use crate::math::{add, norm, scale, sub, Quat, Vec3};
use crate::skeleton::Animation;
use ndarray::{Array3, ArrayView3};

/// Settings of the clean-up.
#[derive(Clone, Debug, PartialEq)]
pub struct FootCleanup {
    /// Frames of blend before and after each plant.
    pub blend: usize,
    /// Bones of the leg chain moved by the IK (hip, knee, ankle: 3).
    pub chain_bones: usize,
    /// Gaps of at most this many frames between two contacts of a foot are bridged.
    pub bridge_gap: usize,
    /// Plants shorter than this are left alone.
    pub min_frames: usize,
    /// A plant lasts while the foot stays within this fraction of the rig's rest height of its mean. At 10 %
    /// the skating of 15 seen rigs was at or below the real clips' on all 15 (5 %: 14), but the longer
    /// plants bent the legs further from the model's pose and cost up to 7 points of coverage @ 4 % (cow);
    /// at 5 % coverage stays within about 2 points of the uncleaned clips' on the Quaternius rigs (measured on
    /// the pose the BVH shows; not on every rig: the model card lists the boar's loss).
    pub wander: f64,
    /// Where no plant within [`FootCleanup::wander`] can start (the foot travels further over the next
    /// [`FootCleanup::min_frames`] frames while the contact label still passes the data's rule), a plant is
    /// tried within this looser bound instead; 0 turns this off. Such feet slide visibly if left alone; the
    /// looser bound is used only where the strict one cannot start a plant, so clips whose contacts all fit
    /// the strict bound are cleaned exactly as without it (15 %: the wolfhound's skating 0.0044 → 0.0027 rig
    /// heights / frame, real 0.0029; no seen rig's coverage @ 4 % moved by more than 0.3 points).
    pub loose_wander: f64,
    /// Iterations of the basic IK that turns the pinned positions into rotations.
    pub ik_iterations: usize,
    /// Take the slide the planted feet share off the root's path before pinning them (see the module doc).
    pub slide_root: bool,
    /// How far (a fraction of the rig's rest height, either way) a planted foot may follow the model's own
    /// height around its pin's; 0 holds it at the pin's height. At 0.5 % a pinned foot stays within 1 % of
    /// the rig height of its mean position, and over the shipped model's 38 seen rigs (DDIM 25, 10 × 120
    /// frames, seeds 10 / 1) the clean-up lowers the mean coverage @ 4 % by 0.05 / 0.38 points instead of
    /// 0.10 / 0.58 (coverage up on 9 / 8 rigs, down on 3 / 1; the rhino of seed 1, whose feet bob while
    /// marked planted, 19.4 → 9.0 % instead of 3.8 %), its skating 0.90–1.05× the flat pins' (within 1 % on
    /// 45 of 74 rig-seed pairs), at or below the real clips' on 32 of 33 either way. Negative or NaN: 0.
    pub vertical_give: f64,
}

impl Default for FootCleanup {
    fn default() -> Self {
        FootCleanup { blend: 4, chain_bones: 3, bridge_gap: 1, min_frames: 3, wander: 0.05, loose_wander: 0.15, ik_iterations: 4, slide_root: true, vertical_give: 0.005 }
    }
}

/// One plant of a foot: frames `[start, end)`, the foot (its topmost joint `joint`) held at `pin`.
#[derive(Clone, Debug, PartialEq)]
pub struct Segment {
    pub joint: usize,
    pub start: usize,
    pub end: usize,
    pub pin: Vec3,
    /// Largest distance of a foot joint of this foot from its mean position over the plant, after the
    /// clean-up (0: planted).
    pub drift: f64,
}

/// What the clean-up did.
#[derive(Clone, Debug, Default)]
pub struct FootReport {
    pub segments: Vec<Segment>,
    /// Largest [`Segment::drift`], in the clip's units.
    pub max_drift: f64,
    /// Largest distance of a planted foot from its target (out of reach despite the plant rule), in the
    /// clip's units.
    pub max_pin_error: f64,
    /// Largest distance between the positions the chains were solved for and the cleaned pose's (how well
    /// the basic IK turned them into rotations), in the clip's units.
    pub ik_error: f64,
    /// Feet left alone: no single-child joint above them to move.
    pub unpinnable: Vec<usize>,
    /// (frame, joint) pairs whose features changed, `F x J`.
    pub changed: Vec<bool>,
    /// Contact frames of the feet, and how many of them are in a plant.
    pub contact_frames: usize,
    pub planted_frames: usize,
    /// (frame, foot joint) contact labels cleared because the cleaned foot moves or is lifted there.
    pub labels_cleared: usize,
    /// Largest horizontal distance the root's path moved ([`FootCleanup::slide_root`]), in the clip's units.
    pub root_shift: f64,
}

/// Runs of contact frames `(start, end)` of the joints `joints` taken together (any of them with channel 12
/// > 0.5), gaps of at most `bridge_gap` frames bridged.
pub fn contact_runs(feats: &Array3<f32>, joints: &[usize], bridge_gap: usize) -> Vec<(usize, usize)> {
    let nf = feats.shape()[0];
    let contact = |f: usize| joints.iter().any(|&j| feats[[f, j, 12]] > 0.5);
    let mut runs: Vec<(usize, usize)> = Vec::new();
    let mut f = 0;
    while f < nf {
        if contact(f) {
            let s = f;
            while f < nf && contact(f) {
                f += 1;
            }
            match runs.last_mut() {
                Some(last) if s - last.1 <= bridge_gap => last.1 = f,
                _ => runs.push((s, f)),
            }
        } else {
            f += 1;
        }
    }
    runs
}

/// Height of the rest pose (max − min joint height of the rest offsets' FK; the root entry is its position).
pub fn rest_height(parents: &[i64], offsets: &[Vec3]) -> f64 {
    let mut p: Vec<Vec3> = Vec::with_capacity(offsets.len());
    for (j, o) in offsets.iter().enumerate() {
        let q = if parents[j] < 0 { [0.0; 3] } else { p.get(parents[j] as usize).copied().unwrap_or([0.0; 3]) };
        p.push(add(q, *o));
    }
    let ys = p.iter().map(|v| v[1]);
    (ys.clone().fold(f64::NEG_INFINITY, f64::max) - ys.fold(f64::INFINITY, f64::min)).max(1e-9)
}

fn smooth(x: f64) -> f64 {
    let x = x.clamp(0.0, 1.0);
    x * x * (3.0 - 2.0 * x)
}

fn mean_position(pos: &[Vec3], nj: usize, j: usize, a: usize, b: usize) -> Vec3 {
    let sum = (a..b).fold([0.0; 3], |m, f| add(m, pos[f * nj + j]));
    scale(sum, 1.0 / (b - a).max(1) as f64)
}

/// `a` flipped onto `b`'s hemisphere.
fn aligned(a: Quat, b: Quat) -> Quat {
    if a.w * b.w + a.x * b.x + a.y * b.y + a.z * b.z < 0.0 {
        -a
    } else {
        a
    }
}

fn qscale(q: Quat, s: f64) -> Quat {
    Quat::new(q.w * s, q.x * s, q.y * s, q.z * s)
}

/// A foot: its topmost joint, the leg chain above it (top first) and the chain's length.
struct Foot {
    joint: usize,
    chain: Vec<usize>,
    reach: f64,
}

/// A plant's pin: weight, position and orientation.
type Pin = (f64, Vec3, Quat);

/// What the clean-up works on: the clip's animation and world pose (`F x J`), its root path, and its feet
/// with their leg chains.
struct Pose {
    anim: Animation,
    heading: Vec<Quat>,
    root: Vec<Vec3>,
    rotations: Vec<Quat>,
    grot: Vec<Quat>,
    pos: Vec<Vec3>,
    children: Vec<Vec<usize>>,
    subtrees: Vec<Vec<usize>>,
    is_foot: Vec<bool>,
    height: f64,
    feet: Vec<Foot>,
    unpinnable: Vec<usize>,
}

impl Pose {
    fn new(feats: &Array3<f32>, names: &[String], parents: &[i64], offsets: &[Vec3], foot: &[usize], opts: &FootCleanup) -> Result<Pose> {
        let nj = parents.len();
        let flat: Vec<f64> = feats.iter().map(|&v| v as f64).collect();
        let anim = recover::animation_from_features(&flat, names, parents, offsets)?;
        anim.check_order()?;
        let (heading, root) = recover::root_trajectory(&flat, nj)?;
        let rotations = anim.rotations.clone();
        let (grot, pos) = anim.global();
        let children = crate::skeleton::children_of(parents);
        let subtrees: Vec<Vec<usize>> = (0..nj).map(|j| crate::skeleton::subtree(parents, j)).collect();
        let is_foot: Vec<bool> = (0..nj).map(|j| foot.contains(&j)).collect();
        // the feet: topmost foot joints (not the root) and their leg chains
        let (mut feet, mut unpinnable) = (Vec::new(), Vec::new());
        for j in 1..nj {
            let mut a = parents[j];
            while a >= 0 && !is_foot[a as usize] {
                a = parents[a as usize];
            }
            if !is_foot[j] || a >= 0 {
                continue;
            }
            let mut chain = Vec::new();
            let mut k = parents[j];
            while k > 0 && chain.len() < opts.chain_bones && children[k as usize].len() == 1 {
                chain.push(k as usize);
                k = parents[k as usize];
            }
            chain.reverse();
            if chain.is_empty() {
                unpinnable.push(j);
                continue;
            }
            let pts: Vec<usize> = chain.iter().copied().chain(std::iter::once(j)).collect();
            let reach = pts.windows(2).map(|w| norm(sub(pos[w[1]], pos[w[0]]))).sum();
            feet.push(Foot { joint: j, chain, reach });
        }
        let height = rest_height(parents, offsets);
        Ok(Pose { anim, heading, root, rotations, grot, pos, children, subtrees, is_foot, height, feet, unpinnable })
    }
}

/// A plant: the foot (an index into [`Pose::feet`]), its frames `[start, end)`, pin and orientation.
struct Plant {
    foot: usize,
    start: usize,
    end: usize,
    pin: Vec3,
    orient: Quat,
}

/// The plants of every foot (the plant rule of the module doc), and the number of contact frames of the feet.
fn find_plants(feats: &Array3<f32>, p: &Pose, opts: &FootCleanup) -> (Vec<Plant>, usize) {
    let nj = p.is_foot.len();
    let (orig, orig_grot, subtrees, height) = (&p.pos, &p.grot, &p.subtrees, p.height);
    let (mut plants, mut contact_frames) = (Vec::new(), 0);
    let give = vertical_give(opts, height);
    for (k, ft) in p.feet.iter().enumerate() {
        let j = ft.joint;
        let members: Vec<usize> = subtrees[j].iter().copied().filter(|&d| p.is_foot[d]).collect();
        let runs = contact_runs(feats, &members, opts.bridge_gap);
        contact_frames += runs.iter().map(|(s, e)| e - s).sum::<usize>();
        // the pin of frames [a, b): the mean position and orientation, raised so that no joint of the foot
        // is lower than it may be in any of the frames
        let pin_of = |a: usize, b: usize| -> (Vec3, Quat) {
            let mut pin = mean_position(orig, nj, j, a, b);
            let q0 = orig_grot[a * nj + j];
            let orient = (a..b).map(|f| aligned(orig_grot[f * nj + j], q0)).fold(Quat::new(0.0, 0.0, 0.0, 0.0), |m, q| m + q).normalized();
            for &d in &subtrees[j] {
                let floor = (a..b).map(|f| orig[f * nj + d][1].min(0.0)).fold(f64::NEG_INFINITY, f64::max);
                for f in a..b {
                    let held = (orient * orig_grot[f * nj + j].inverse()).rotate(sub(orig[f * nj + d], orig[f * nj + j]));
                    pin[1] = pin[1].max(floor - held[1]);
                }
            }
            (pin, orient)
        };
        // from each start, the longest stretch the foot stays near its mean, the pin within reach
        let fits = |a: usize, b: usize, wander: f64| {
            let m = mean_position(orig, nj, j, a, b);
            if !(a..b).all(|f| norm(sub(orig[f * nj + j], m)) <= wander * height) {
                return false;
            }
            let (pin, _) = pin_of(a, b);
            // both the pin and where it holds the foot (its own height within the give): the first alone
            // would let FABRIK miss a held target past the reach, the second alone plants more often
            // where the model's feet fly (measured: coverage down on the rhino)
            let within = |x: Vec3, f: usize| norm(sub(orig[f * nj + ft.chain[0]], x)) <= 0.999 * ft.reach;
            (a..b).all(|f| within(pin, f) && within(held_at(&pin, orig[f * nj + j][1], give), f))
        };
        for (s, e) in runs {
            let mut a = s;
            while a < e {
                // the stretch [a, b) grown from `b` while it fits `wander`
                let grow = |mut b: usize, wander: f64| {
                    while b < e && fits(a, b + 1, wander) {
                        b += 1;
                    }
                    b
                };
                let mut b = grow(a, opts.wander);
                if b - a < opts.min_frames.max(1) && opts.loose_wander > opts.wander {
                    // what fits the strict bound fits the loose one: go on from there
                    b = grow(b, opts.loose_wander);
                }
                if b - a < opts.min_frames.max(1) {
                    a += 1;
                    continue;
                }
                let (pin, orient) = pin_of(a, b);
                plants.push(Plant { foot: k, start: a, end: b, pin, orient });
                a = b + opts.blend;
            }
        }
    }
    (plants, contact_frames)
}

/// Per frame `f`, the horizontal displacement from frame `f − 1` to take off the root's path: the mean over
/// the feet planted over both frames of their steady slide, the slope of a least-squares line through the
/// foot's horizontal positions over its plant (zero where no foot is planted). The frame-to-frame jitter of
/// a foot is left to its pin: taken off the root it would shake the whole body.
fn root_slide(plants: &[Plant], p: &Pose, nf: usize) -> Vec<Vec3> {
    let nj = p.is_foot.len();
    let mut sum = vec![[0.0; 3]; nf];
    let mut n = vec![0usize; nf];
    for pl in plants {
        let j = p.feet[pl.foot].joint;
        let (a, b) = (pl.start, pl.end);
        let t_mean = (a + b - 1) as f64 / 2.0;
        let x_mean = mean_position(&p.pos, nj, j, a, b);
        let (mut num, mut den) = ([0.0; 3], 0.0);
        for f in a..b {
            let t = f as f64 - t_mean;
            let x = sub(p.pos[f * nj + j], x_mean);
            num = add(num, scale([x[0], 0.0, x[2]], t));
            den += t * t;
        }
        if den <= 0.0 {
            continue;
        }
        let slope = scale(num, 1.0 / den);
        for f in a + 1..b {
            sum[f] = add(sum[f], slope);
            n[f] += 1;
        }
    }
    sum.iter().zip(&n).map(|(s, &k)| if k > 0 { scale(*s, 1.0 / k as f64) } else { [0.0; 3] }).collect()
}

/// Takes `slide[f]` off every joint's displacement from frame `f − 1` to `f`: the horizontal velocity channels
/// (9 and 11, in frame `f`'s heading) of frame `f − 1`, from which the root's path is integrated; the position
/// channels are root-relative and stay. Returns the largest distance the root's path moved.
fn remove_slide(feats: &mut Array3<f32>, heading: &[Quat], slide: &[Vec3], changed: &mut [bool]) -> f64 {
    let (nf, nj, _) = feats.dim();
    let (mut shift, mut most) = ([0.0; 3], 0.0f64);
    for f in 1..nf {
        if slide[f] == [0.0; 3] {
            continue;
        }
        shift = sub(shift, slide[f]);
        most = most.max(norm(shift));
        let v = heading[f].rotate(slide[f]);
        for j in 0..nj {
            feats[[f - 1, j, 9]] -= v[0] as f32;
            feats[[f - 1, j, 11]] -= v[2] as f32;
            changed[(f - 1) * nj + j] = true;
        }
    }
    most
}

/// Clean the feet of one clip: `feats` `(F, J, 13)` de-normalised features, the skeleton's joint names,
/// parents and rest offsets (`cond.offsets`), `foot` its foot joints (`cond.foot_joints`).
pub fn clean_feet(feats: &Array3<f32>, names: &[String], parents: &[i64], offsets: &[Vec3], foot: &[usize], opts: &FootCleanup) -> Result<(Array3<f32>, FootReport)> {
    let (nf, nj, nc) = feats.dim();
    if nc != FEATURE_LEN || nj != parents.len() || nj != offsets.len() || nj != names.len() {
        return Err(Error::invalid(format!("foot clean-up: features {:?} do not fit the {}-joint skeleton", feats.shape(), parents.len())));
    }
    if let Some(&j) = foot.iter().find(|&&j| j >= nj) {
        return Err(Error::invalid(format!("foot clean-up: foot joint {j} is not in the {nj}-joint skeleton")));
    }
    let mut report = FootReport { changed: vec![false; nf * nj], ..Default::default() };
    // the slide the planted feet share is the root's: taken off its path first, so that the pins bend the
    // legs only for what is left
    let slid;
    let feats = if opts.slide_root {
        let pose = Pose::new(feats, names, parents, offsets, foot, opts)?;
        let (plants, _) = find_plants(feats, &pose, opts);
        let slide = root_slide(&plants, &pose, nf);
        let mut out = feats.clone();
        report.root_shift = remove_slide(&mut out, &pose.heading, &slide, &mut report.changed);
        slid = out;
        &slid
    } else {
        feats
    };
    let pose = Pose::new(feats, names, parents, offsets, foot, opts)?;
    let (plants, contact_frames) = find_plants(feats, &pose, opts);
    let Pose { mut anim, heading, root, rotations: orig_rot, grot: orig_grot, pos: orig, children, subtrees, is_foot, height, feet, unpinnable } = pose;
    report.contact_frames = contact_frames;
    report.unpinnable = unpinnable;

    // per (frame, foot) the pins around it
    let mut near: Vec<Vec<Pin>> = vec![Vec::new(); nf * nj];
    for pl in &plants {
        let j = feet[pl.foot].joint;
        let (a, b) = (pl.start, pl.end);
        for f in a..b {
            near[f * nj + j].push((1.0, pl.pin, pl.orient));
        }
        for d in 1..=opts.blend {
            let w = smooth(1.0 - d as f64 / (opts.blend + 1) as f64);
            for f in [a.checked_sub(d), Some(b - 1 + d).filter(|&f| f < nf)].into_iter().flatten() {
                near[f * nj + j].push((w, pl.pin, pl.orient));
            }
        }
        report.planted_frames += b - a;
        report.segments.push(Segment { joint: j, start: a, end: b, pin: pl.pin, drift: 0.0 });
    }

    // the foot (its topmost joint) of each foot joint that is pinned
    let mut top_of = vec![None; nj];
    for ft in &feet {
        for &d in subtrees[ft.joint].iter().filter(|&&d| is_foot[d]) {
            top_of[d] = Some(ft.joint);
        }
    }

    // per frame: solve the feet, again with a foot raised where a joint would go under the ground
    let mut targets = orig.clone();
    let mut w_pos = vec![0.0f64; nf * nj];
    let mut rot_changed = vec![false; nf * nj];
    let mut inside = vec![None; nf * nj];
    let eps = 1e-9 * height;
    let give = vertical_give(opts, height);
    for f in 0..nf {
        let b = f * nj;
        let mut raise = vec![0.0f64; nj];
        for pass in 0..4 {
            let fs = solve_frame(b, &feet, &near, &subtrees, &orig, &orig_grot, &raise, give);
            let mut again = false;
            for (k, ft) in feet.iter().enumerate() {
                let Some((_, _, _, moved)) = &fs.pins[k] else { continue };
                let v = moved.iter().map(|&d| orig[b + d][1].min(0.0) - fs.targets[d][1]).fold(0.0, f64::max);
                if v > eps {
                    raise[ft.joint] += v + eps;
                    again = true;
                }
            }
            if again && pass < 3 {
                continue;
            }
            for (k, ft) in feet.iter().enumerate() {
                let Some((w, target, miss, moved)) = &fs.pins[k] else { continue };
                for &d in moved {
                    w_pos[b + d] = w_pos[b + d].max(*w);
                }
                for &c in ft.chain.iter().chain(std::iter::once(&ft.joint)) {
                    rot_changed[b + c] = true;
                }
                if *w >= 1.0 {
                    inside[b + ft.joint] = Some(*target);
                    report.max_pin_error = report.max_pin_error.max(*miss);
                }
            }
            targets[b..b + nj].copy_from_slice(&fs.targets);
            break;
        }
    }

    // rotations from the pinned positions (the project's IK), kept only where a chain moved
    if rot_changed.iter().any(|&c| c) {
        ik::basic_ik(&mut anim, &targets, opts.ik_iterations, 0.0);
    }
    for ((r, o), c) in anim.rotations.iter_mut().zip(&orig_rot).zip(&rot_changed) {
        if !c {
            *r = *o;
        }
    }
    let (_, new_pos) = anim.global();
    for (i, w) in w_pos.iter().enumerate() {
        if *w > 0.0 {
            report.ik_error = report.ik_error.max(norm(sub(new_pos[i], targets[i])));
        }
    }
    for (i, t) in inside.iter().enumerate() {
        if let Some(t) = t {
            report.max_pin_error = report.max_pin_error.max(norm(sub(new_pos[i], *t)));
        }
    }
    for s in report.segments.iter_mut() {
        for &d in subtrees[s.joint].iter().filter(|&&d| is_foot[d]) {
            let mean = mean_position(&new_pos, nj, d, s.start, s.end);
            s.drift = (s.start..s.end).map(|f| norm(sub(new_pos[f * nj + d], mean))).fold(s.drift, f64::max);
        }
        report.max_drift = report.max_drift.max(s.drift);
    }

    // features: rotation slots of the moved joints' children, blended position and velocity channels
    let mut out = feats.clone();
    let rel = |f: usize, p: Vec3| -> Vec3 { heading[f].rotate([p[0] - root[f][0], p[1], p[2] - root[f][2]]) };
    for f in 0..nf {
        for k in 0..nj {
            let i = f * nj + k;
            if rot_changed[i] {
                let d6 = anim.rotations[i].to_cont6d();
                for &c in &children[k] {
                    for (a, v) in d6.iter().enumerate() {
                        out[[f, c, 3 + a]] = *v as f32;
                    }
                    report.changed[f * nj + c] = true;
                }
            }
            let w = w_pos[i];
            if w > 0.0 {
                let ch = rel(f, new_pos[i]);
                for a in 0..3 {
                    let old = feats[[f, k, a]] as f64;
                    out[[f, k, a]] = (old + w * (ch[a] - old)) as f32;
                }
                report.changed[i] = true;
            }
            let stepping = top_of[k].is_some_and(|t| in_transit(&near[f * nj + t]));
            if is_foot[k] && feats[[f, k, 12]] > 0.5 && (stepping || !rule_contact(&new_pos, nj, f, k)) {
                out[[f, k, 12]] = 0.0;
                report.labels_cleared += 1;
                report.changed[i] = true;
            }
            let wv = w.max(if f + 1 < nf { w_pos[i + nj] } else { 0.0 });
            if wv > 0.0 && nf >= 2 {
                let v = if f + 1 < nf { heading[f + 1].rotate(sub(new_pos[i + nj], new_pos[i])) } else { heading[f].rotate(sub(new_pos[i], new_pos[i - nj])) };
                for a in 0..3 {
                    let old = feats[[f, k, 9 + a]] as f64;
                    out[[f, k, 9 + a]] = (old + wv * (v[a] - old)) as f32;
                }
                report.changed[i] = true;
            }
        }
    }
    Ok((out, report))
}

/// The training data's contact rule (`process::features`) on world positions `F x J`: joint `k` moves at most
/// `sqrt(FOOT_CONTACT_VEL_THRESH)` from frame `f` to the next and is that low there (the last frame looks back).
fn rule_contact(pos: &[Vec3], nj: usize, f: usize, k: usize) -> bool {
    let nf = pos.len() / nj;
    let (a, b) = if f + 1 < nf {
        (f, f + 1)
    } else if f > 0 {
        (f - 1, f)
    } else {
        return true;
    };
    super::process::is_contact(sub(pos[b * nj + k], pos[a * nj + k]), pos[b * nj + k][1])
}

/// Whether a foot with these pins in a frame is stepping from one plant to the next (two pins overlap, none
/// holds it).
fn in_transit(pins: &[Pin]) -> bool {
    pins.len() >= 2 && pins.iter().all(|(w, _, _)| *w < 1.0)
}

/// One frame's solve: the target positions (`J`) and per foot, if pinned in this frame, its weight, target,
/// the distance left to it and the joints it moved.
struct FrameSolve {
    targets: Vec<Vec3>,
    #[allow(clippy::type_complexity)]
    pins: Vec<Option<(f64, Vec3, f64, Vec<usize>)>>,
}

/// How far a planted foot may keep its own height from its pin's, in the clip's units: a negative or NaN
/// [`FootCleanup::vertical_give`] holds the feet at the pin's height.
fn vertical_give(opts: &FootCleanup, height: f64) -> f64 {
    (opts.vertical_give * height).max(0.0)
}

/// Where a foot at height `own` is held by `pin`: the pin, at the foot's own height where that is within
/// `give` of the pin's (clamped to that band elsewhere).
fn held_at(pin: &Vec3, own: f64, give: f64) -> Vec3 {
    [pin[0], own.clamp(pin[1] - give, pin[1] + give), pin[2]]
}

/// `give`: how far (in the clip's units, ≥ 0) a pinned foot may keep its own height around its pin's.
#[allow(clippy::too_many_arguments)]
fn solve_frame(b: usize, feet: &[Foot], near: &[Vec<Pin>], subtrees: &[Vec<usize>], orig: &[Vec3], orig_grot: &[Quat], raise: &[f64], give: f64) -> FrameSolve {
    let nj = subtrees.len();
    let mut fs = FrameSolve { targets: orig[b..b + nj].to_vec(), pins: vec![None; feet.len()] };
    for (k, ft) in feet.iter().enumerate() {
        let j = ft.joint;
        let pins = &near[b + j];
        if pins.is_empty() {
            continue;
        }
        let (p, q) = (orig[b + j], orig_grot[b + j]);
        let held = |pin: &Vec3| held_at(pin, p[1], give);
        let (w, mut target, orient) = match pins.iter().find(|(w, _, _)| *w >= 1.0) {
            Some((_, pin, o)) => (1.0, held(pin), *o),
            None => {
                let total: f64 = pins.iter().map(|(w, _, _)| w).sum();
                let k = if total > 1.0 { 1.0 / total } else { 1.0 };
                let (mut t, mut o) = (p, qscale(q, 1.0 - total.min(1.0)));
                for (w, pin, r) in pins {
                    t = add(t, scale(sub(held(pin), p), w * k));
                    o = o + qscale(aligned(*r, q), w * k);
                }
                if in_transit(pins) {
                    // a step between two plants: the foot goes on an arc (apex half the step's horizontal
                    // length, at most a quarter of the leg's reach) instead of sliding along the ground
                    let (a, z) = (&pins[0], &pins[pins.len() - 1]);
                    let span = ((a.1[0] - z.1[0]).powi(2) + (a.1[2] - z.1[2]).powi(2)).sqrt();
                    t[1] += 4.0 * (a.0 * k) * (z.0 * k) * (0.5 * span).min(0.25 * ft.reach);
                }
                (total.min(1.0), t, o.normalized())
            }
        };
        target[1] += raise[j];
        let mut pts: Vec<Vec3> = ft.chain.iter().chain(std::iter::once(&j)).map(|&c| fs.targets[c]).collect();
        let tol = 1e-9 * (1.0 + norm(sub(pts[0], target)));
        let miss = ik::fabrik(&mut pts, target, 100, tol);
        for (&c, x) in ft.chain.iter().zip(&pts).skip(1) {
            fs.targets[c] = *x;
        }
        // the foot's subtree follows rigidly, turned to the plant's orientation
        let reached = pts[pts.len() - 1];
        let turn = orient * q.inverse();
        for &d in &subtrees[j] {
            fs.targets[d] = add(reached, turn.rotate(sub(orig[b + d], p)));
        }
        let moved = ft.chain.iter().skip(1).chain(subtrees[j].iter()).copied().collect();
        fs.pins[k] = Some((w, target, miss, moved));
    }
    fs
}

/// The clip's joint positions as the BVH shows them (FK of the rotations on the rest offsets), `F x J`.
pub fn fk_positions(feats: ArrayView3<f32>, names: &[String], parents: &[i64], offsets: &[Vec3]) -> Result<Vec<Vec3>> {
    let flat: Vec<f64> = feats.iter().map(|&v| v as f64).collect();
    let anim: Animation = recover::animation_from_features(&flat, names, parents, offsets)?;
    Ok(anim.global_positions())
}
