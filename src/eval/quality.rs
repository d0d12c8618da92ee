//! Quality figures beside the paper's metrics (issue 11, part 1): figures that separate motion that moves
//! like the data from a held pose. Exact formulas in `docs/eval.md`.
//!
//! - **coverage @ rel**: share of the real clips' 15-frame windows that some 15-frame window of the generated
//!   clips (all pooled, never straddling two clips) matches with a mean per-joint distance below
//!   `threshold_rel x rig height` (loc-mode positions: root dropped, y relative to the root height);
//! - **per-clip coverage**: share of real clips with at least half of their windows covered;
//! - **energy** / **root-speed ratio**: mean root-relative joint speed (root horizontal speed) of the clips
//!   over that of the real clips; **energy by thirds**: the same ratio over the first, middle and last third
//!   of each clip's frames (a model that moves at first and then holds a pose shows it there);
//! - **peak step**: each clip's largest single-frame step, averaged over the clips, over the real clips' mean
//!   step (a model whose motion jumps from one frame to the next shows it there, not in the energy);
//! - **jitter**: the share of the joint speed that a `[1, 2, 1] / 4` smoothing of the positions over
//!   time removes (`1 − Σ|Δ smoothed| / Σ|Δ raw|` over the transitions whose both ends have neighbours in the
//!   clip): frame-to-frame noise on top of the motion counts in the energy as motion, and shows here (real
//!   clips 0.04–0.07);
//! - **skating**: mean horizontal speed of joints marked in contact, in rig heights per frame;
//! - the same figures for two baselines built from the real clips: the first real frame held (floor) and the
//!   real clips tiled end to end, cut to the generated lengths (ceiling);
//! - and for a third, what a perfect sampler of single actions reaches with as many clips as were generated
//!   (drawn): each generated clip replaced by a real clip drawn at random (every clip alike), looped from a
//!   random frame to the generated length; the coverage figures averaged over [`DRAWN_DRAWS`] draws.
//!
//! When the skeleton is known, every clip's positions and speeds are those of the pose its BVH shows (the
//! forward kinematics of its rotation channels, `motion::recover::posed_features`): a generated clip's
//! position and velocity channels are separate outputs of the model and need not agree with it.

use super::metrics::{self, Clip, Mode};
use super::TMIN;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Default `--threshold-rel`: 4 % of the rig's rest-pose height.
pub const DEFAULT_THRESHOLD_REL: f64 = 0.04;
/// A joint is in contact where its contact channel (12) exceeds this.
pub const CONTACT_THRESHOLD: f32 = 0.5;
/// A real clip counts as reached when at least this share of its windows is covered.
pub const CLIP_COVERED_SHARE: f64 = 0.5;
/// Draws of the drawn row, whose coverage figures are their mean.
pub const DRAWN_DRAWS: usize = 4;
/// Seed of the drawn row's draws (the same for every skeleton and run: `eval` is deterministic).
const DRAWN_SEED: u64 = 11;

/// Options of the quality figures.
#[derive(Clone, Debug, PartialEq)]
pub struct QualityOptions {
    /// Coverage threshold as a fraction of the rig's rest-pose height.
    pub threshold_rel: f64,
}

impl Default for QualityOptions {
    fn default() -> Self {
        QualityOptions { threshold_rel: DEFAULT_THRESHOLD_REL }
    }
}

/// What the figures need of one clip, whatever the paper metrics' mode.
#[derive(Clone, Debug)]
pub struct Kinematics {
    /// Loc-mode positions: root dropped, `(x, y - root_y, z)` from channels 0:3, f64.
    pub loc: Clip,
    /// Per frame: root horizontal speed `|(ch 9, ch 11)|` of joint 0.
    pub root_speed: Vec<f64>,
    /// Per frame: sum over the joints with contact (ch 12) > 0.5 of their horizontal speed: `|(ch 9, ch 11)|`,
    /// or from the joint positions ([`Kinematics::from_features_and_positions`]).
    pub contact_speed: Vec<f64>,
    /// Per frame: number of joints in contact.
    pub contacts: Vec<u32>,
    /// Per frame: true where the frame does not follow the previous one in time (a seam between two real
    /// clips in the ceiling's pieces); the transition into it is not counted as motion.
    pub seam: Vec<bool>,
}

impl Kinematics {
    /// From `(F, J, 13)` features (f32, row-major).
    pub fn from_features(f: &[f32], frames: usize, joints: usize) -> Kinematics {
        let horizontal = |b: usize| ((f[b + 9] as f64).powi(2) + (f[b + 11] as f64).powi(2)).sqrt();
        let mut root_speed = Vec::with_capacity(frames);
        let mut contact_speed = Vec::with_capacity(frames);
        let mut contacts = Vec::with_capacity(frames);
        for t in 0..frames {
            root_speed.push(horizontal(t * joints * crate::motion::FEATURE_LEN));
            let (mut s, mut n) = (0.0, 0);
            for j in 0..joints {
                let b = (t * joints + j) * crate::motion::FEATURE_LEN;
                if f[b + 12] > CONTACT_THRESHOLD {
                    s += horizontal(b);
                    n += 1;
                }
            }
            contact_speed.push(s);
            contacts.push(n);
        }
        Kinematics { loc: Clip::from_features(f, frames, joints, Mode::Loc), root_speed, contact_speed, contacts, seam: vec![false; frames] }
    }

    /// [`Kinematics::from_features`] with the contact speeds taken from the clip's world joint positions
    /// `pos` (`frames x joints`: the forward kinematics of its rotation channels and root trajectory, what
    /// its BVH shows, [`crate::motion::feet::fk_positions`]) instead of its velocity channel: the horizontal
    /// displacement to the next frame (the last frame: from the previous one), as the data's velocity
    /// channel is defined. A generated clip's velocity channel is a separate prediction of the model and
    /// need not agree with its pose (uncleaned samples' feet move several times faster than it says).
    pub fn from_features_and_positions(f: &[f32], frames: usize, joints: usize, pos: &[crate::math::Vec3]) -> Kinematics {
        assert_eq!(pos.len(), frames * joints, "positions do not fit the clip");
        let mut k = Kinematics::from_features(f, frames, joints);
        let horizontal = |t: usize, j: usize| -> f64 {
            let (a, b) = if t + 1 < frames { (t, t + 1) } else { (t.saturating_sub(1), t) };
            let (p, q) = (pos[a * joints + j], pos[b * joints + j]);
            ((q[0] - p[0]).powi(2) + (q[2] - p[2]).powi(2)).sqrt()
        };
        for t in 0..frames {
            k.contact_speed[t] = (0..joints).filter(|&j| f[(t * joints + j) * crate::motion::FEATURE_LEN + 12] > CONTACT_THRESHOLD).map(|j| horizontal(t, j)).sum();
        }
        k
    }

    fn frames(&self) -> usize {
        self.loc.frames
    }

    /// Frames `idx` (any order, repeats allowed) as a new clip; a frame that does not follow its predecessor
    /// in `self` starts a seam.
    fn gather(&self, idx: impl Iterator<Item = usize>) -> Kinematics {
        let w = self.loc.joints * self.loc.dims;
        let (mut data, mut root_speed, mut contact_speed, mut contacts, mut seam) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut prev: Option<usize> = None;
        for t in idx {
            data.extend_from_slice(&self.loc.data[t * w..(t + 1) * w]);
            root_speed.push(self.root_speed[t]);
            contact_speed.push(self.contact_speed[t]);
            contacts.push(self.contacts[t]);
            seam.push(prev.is_some_and(|p| self.seam[t] || p + 1 != t));
            prev = Some(t);
        }
        let loc = Clip { frames: root_speed.len(), joints: self.loc.joints, dims: self.loc.dims, data };
        Kinematics { loc, root_speed, contact_speed, contacts, seam }
    }

    /// Clips end to end, with a seam at the start of each but the first.
    fn concat(clips: &[&Kinematics]) -> Kinematics {
        let locs: Vec<&Clip> = clips.iter().map(|k| &k.loc).collect();
        let seam = clips.iter().enumerate().flat_map(|(i, k)| k.seam.iter().enumerate().map(move |(t, &s)| s || (t == 0 && i > 0))).collect();
        Kinematics {
            loc: Clip::concat(&locs),
            root_speed: clips.iter().flat_map(|k| k.root_speed.iter().copied()).collect(),
            contact_speed: clips.iter().flat_map(|k| k.contact_speed.iter().copied()).collect(),
            contacts: clips.iter().flat_map(|k| k.contacts.iter().copied()).collect(),
            seam,
        }
    }
}

/// Sums over a set of clips, before normalisation.
#[derive(Clone, Copy, Debug, Default)]
struct Sums {
    /// Σ over clips and transitions t -> t+1 inside a clip (not into a seam) of the mean over non-root
    /// joints of |Δ loc|.
    joint: f64,
    transitions: usize,
    /// The same per third of each clip's transitions (`t` of `n = frames - 1` in third `min(3 t / n, 2)`).
    joint_thirds: [f64; 3],
    transitions_thirds: [usize; 3],
    /// Σ over frames of the root horizontal speed.
    root: f64,
    frames: usize,
    /// Σ over (frame, joint) in contact of the horizontal speed, and their number.
    skate: f64,
    contacts: usize,
    clips: usize,
    /// Σ over clips with a transition of the clip's largest step (the summand of `joint`), and their number.
    peak: f64,
    peak_clips: usize,
    /// Over the transitions t -> t+1 whose frames t-1 and t+2 are in the same clip piece: Σ of the step of
    /// the raw positions and of the `[1, 2, 1] / 4`-smoothed positions (mean over non-root joints).
    raw_inner: f64,
    smoothed_inner: f64,
}

/// The third (0, 1, 2) of a clip's `n` transitions that transition `t < n` falls in.
fn third_of(t: usize, n: usize) -> usize {
    (3 * t / n).min(2)
}

/// Mean over joints of the distance between two frames of 3-D positions.
fn mean_joint_distance(a: &[f64], b: &[f64]) -> f64 {
    let d: f64 = a.chunks_exact(3).zip(b.chunks_exact(3)).map(|(p, q)| ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2)).sqrt()).sum();
    d / (a.len() / 3) as f64
}

fn sums(set: &[&Kinematics]) -> Sums {
    let mut s = Sums { clips: set.len(), ..Default::default() };
    for k in set {
        let c = &k.loc;
        let n = c.frames.saturating_sub(1);
        let mut peak: Option<f64> = None;
        // step[t] of each transition t -> t+1 inside a piece
        let mut steps = vec![None; n];
        for t in (0..n).filter(|&t| !k.seam[t + 1]) {
            let step = mean_joint_distance(c.frame(t), c.frame(t + 1));
            steps[t] = Some(step);
            peak = Some(peak.map_or(step, |p: f64| p.max(step)));
            s.joint += step;
            s.transitions += 1;
            s.joint_thirds[third_of(t, n)] += step;
            s.transitions_thirds[third_of(t, n)] += 1;
        }
        if let Some(p) = peak {
            s.peak += p;
            s.peak_clips += 1;
        }
        // transitions t -> t+1 with frames t-1 .. t+2 in one piece (no seam starts at t, t+1 or t+2)
        let smoothed = |u: usize| -> Vec<f64> { (0..c.joints * 3).map(|d| 0.25 * c.frame(u - 1)[d] + 0.5 * c.frame(u)[d] + 0.25 * c.frame(u + 1)[d]).collect() };
        let mut prev: Option<(usize, Vec<f64>)> = None;
        for t in (1..n.saturating_sub(1)).filter(|&t| !k.seam[t] && !k.seam[t + 1] && !k.seam[t + 2]) {
            let here = match prev.take() {
                Some((u, p)) if u == t => p,
                _ => smoothed(t),
            };
            let next = smoothed(t + 1);
            s.raw_inner += steps[t].expect("no seam at t + 1");
            s.smoothed_inner += mean_joint_distance(&here, &next);
            prev = Some((t + 1, next));
        }
        s.root += k.root_speed.iter().sum::<f64>();
        s.frames += c.frames;
        s.skate += k.contact_speed.iter().sum::<f64>();
        s.contacts += k.contacts.iter().map(|&n| n as usize).sum::<usize>();
    }
    s
}

/// The rig's rest-pose height and where it comes from.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RigHeight {
    /// max - min of the y channel (1) over all joints of the rest pose's features, in the clips' units.
    pub value: f64,
    /// The file it was read from (`.../tpos_first_frame.npy`), or `first frame of <GT clip>`.
    pub source: String,
}

/// One row of figures (a set of clips compared with the real clips).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct Row {
    /// % of the real clips' windows covered (`null` for the real row).
    pub coverage_rel: Option<f64>,
    /// % of the real clips with at least half of their windows covered (`null` for the real row).
    pub per_clip_coverage: Option<f64>,
    /// Mean root-relative joint speed, rig heights per frame.
    pub joint_speed: Option<f64>,
    /// Mean root horizontal speed (velocity channels), rig heights per frame.
    pub root_speed: Option<f64>,
    /// joint_speed / the real clips' joint_speed.
    pub energy: Option<f64>,
    /// The joint speed over the first, middle and last third of each clip's transitions / the real clips'
    /// joint_speed (all of theirs); `null` when a third has no transitions or the real clips do not move.
    #[serde(default)]
    pub energy_thirds: Option<[f64; 3]>,
    /// root_speed / the real clips' root_speed.
    pub root_speed_ratio: Option<f64>,
    /// The largest single-frame step of a clip (mean over non-root joints of |Δ loc|), averaged over the
    /// clips, / the real clips' joint_speed (their mean step): how jerky the motion is at its worst.
    #[serde(default)]
    pub peak_step: Option<f64>,
    /// Share of the joint speed that a `[1, 2, 1] / 4` temporal smoothing of the positions removes
    /// (`null`: no transition with neighbours, or no motion).
    #[serde(default)]
    pub jitter: Option<f64>,
    /// Mean horizontal speed of joints in contact, rig heights per frame (`null`: no joint ever in contact).
    pub skating: Option<f64>,
    /// Real windows covered / evaluated, real clips reached / evaluated.
    pub covered_windows: usize,
    pub windows: usize,
    pub covered_clips: usize,
    pub real_clips: usize,
    /// Per real clip (in [`SkeletonQuality::real_clips`]' order): % of its windows covered, so that one can
    /// see which actions are reached (empty for the real row and in FINAL).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub clip_coverage: Vec<f64>,
    /// Per real clip: the (lower) median over its windows of the distance to the nearest window of this
    /// row's clips (mean per-joint distance, % of the rig height): how near the row comes to each action.
    /// Below `threshold_rel` exactly when the clip counts as covered. Empty for the real row and in FINAL.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub clip_distance: Vec<Option<f64>>,
    /// This row's clips, frames and (frame, joint) pairs in contact.
    pub clips: usize,
    pub frames: usize,
    pub contacts: usize,
}

/// The figures of one skeleton.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SkeletonQuality {
    pub rig_height: RigHeight,
    pub threshold_rel: f64,
    /// threshold_rel x rig height, in the clips' units (mean per-joint distance).
    pub threshold: f64,
    pub generated: Row,
    /// The first real frame held, one held clip per generated clip, of its length.
    pub floor: Row,
    /// The real clips tiled end to end, cut into clips of the generated lengths.
    pub ceiling: Row,
    /// One real clip per generated clip, drawn at random (clips alike) and looped from a random frame to
    /// its length: a perfect sampler of single actions. Coverage figures: the mean of [`DRAWN_DRAWS`]
    /// draws; the others over all the draws' clips. Absent in JSON written before it existed.
    #[serde(default)]
    pub drawn: Row,
    /// The real clips themselves (the reference of the ratios).
    pub real: Row,
    /// The real clips' names (file stems), in the order of [`Row::clip_coverage`].
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub real_clips: Vec<String>,
}

impl SkeletonQuality {
    /// `(name, row)` in print order.
    pub fn rows(&self) -> [(&'static str, &Row); 5] {
        let [g, f, c, d, r] = ROW_NAMES;
        [(g, &self.generated), (f, &self.floor), (c, &self.ceiling), (d, &self.drawn), (r, &self.real)]
    }
}

/// Coverage of the real windows from `best[i]` = the smallest window-cost sum at start `i` of the real clips
/// concatenated (windows straddling two real clips are not evaluated).
fn fill_coverage(row: &mut Row, best: &[f64], real: &[&Kinematics], threshold: f64, h: f64) {
    let mut o = 0;
    for r in real {
        let f = r.frames();
        let n = (f + 1).saturating_sub(TMIN);
        let hits = (o..o + n).filter(|&i| best[i] / (TMIN as f64) < threshold).count();
        row.covered_windows += hits;
        row.windows += n;
        row.real_clips += 1;
        row.clip_coverage.push(100.0 * hits as f64 / n.max(1) as f64);
        // a rig height of 0 gives no finite distance: none
        row.clip_distance.push(lower_median(best[o..o + n].iter().map(|b| 100.0 * b / TMIN as f64 / h).collect()).filter(|v| v.is_finite()));
        if n > 0 && hits as f64 >= CLIP_COVERED_SHARE * n as f64 {
            row.covered_clips += 1;
        }
        o += f;
    }
    row.coverage_rel = Some(100.0 * row.covered_windows as f64 / row.windows.max(1) as f64);
    row.per_clip_coverage = Some(100.0 * row.covered_clips as f64 / row.real_clips.max(1) as f64);
}

/// The lower median of `v` (`None` when empty).
fn lower_median(mut v: Vec<f64>) -> Option<f64> {
    v.sort_by(f64::total_cmp);
    v.get(v.len().saturating_sub(1) / 2).copied()
}

fn ratio(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) if b > 0.0 => Some(a / b),
        _ => None,
    }
}

/// Speeds and skating of a set (`s`), normalised by the rig height `h`, with ratios to the real set.
fn fill_motion(row: &mut Row, s: &Sums, real: &Sums, h: f64) {
    let per = |x: f64, n: usize| (n > 0).then(|| x / n as f64 / h);
    row.joint_speed = per(s.joint, s.transitions);
    row.root_speed = per(s.root, s.frames);
    row.energy = ratio(row.joint_speed, per(real.joint, real.transitions));
    let thirds = [0, 1, 2].map(|k| ratio(per(s.joint_thirds[k], s.transitions_thirds[k]), per(real.joint, real.transitions)));
    row.energy_thirds = thirds.iter().all(Option::is_some).then(|| thirds.map(Option::unwrap_or_default));
    row.root_speed_ratio = ratio(row.root_speed, per(real.root, real.frames));
    row.peak_step = ratio(per(s.peak, s.peak_clips), per(real.joint, real.transitions));
    row.jitter = (s.raw_inner > 0.0).then(|| 1.0 - s.smoothed_inner / s.raw_inner);
    row.skating = per(s.skate, s.contacts);
    row.clips = s.clips;
    row.frames = s.frames;
    row.contacts = s.contacts;
}

/// Element-wise minimum of the best window sums of each candidate clip against the real clips concatenated.
fn best_of(cands: &[&Kinematics], real_cat: &Clip) -> Vec<f64> {
    let lt = real_cat.frames;
    cands
        .par_iter()
        .map(|c| metrics::best_target_windows(&metrics::cost_matrix(&c.loc, real_cat), c.frames(), lt, TMIN))
        .reduce_with(min_elementwise)
        .unwrap_or_else(|| vec![f64::INFINITY; (lt + 1).saturating_sub(TMIN)])
}

fn min_elementwise(mut a: Vec<f64>, b: Vec<f64>) -> Vec<f64> {
    for (x, y) in a.iter_mut().zip(b) {
        *x = x.min(y);
    }
    a
}

/// The ceiling's clips as `(start, len)` in the real clips concatenated in order: consecutive pieces whose
/// lengths cycle through the generated clips' lengths; the last piece holds what is left. Every real frame is
/// in exactly one piece.
fn ceiling_pieces(total: usize, gen_lengths: &[usize]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut p = 0;
    while p < total && !gen_lengths.is_empty() {
        let len = gen_lengths[out.len() % gen_lengths.len()].max(1).min(total - p);
        out.push((p, len));
        p += len;
    }
    out
}

/// `best` (as [`best_of`]) for the ceiling's pieces, cheaply: a real window inside one piece is matched by
/// itself at cost 0 exactly; only the windows across a cut between two pieces are searched, against every
/// piece window (the frames around each cut against all pieces: O(cuts x 28 x real frames) frame costs instead
/// of O(real frames²)). Windows across two real clips are left at `+inf` (never evaluated).
fn ceiling_best(real_cat: &Clip, real: &[&Kinematics], pieces: &[(usize, usize)]) -> Vec<f64> {
    let lt = real_cat.frames;
    let mut best = vec![f64::INFINITY; (lt + 1).saturating_sub(TMIN)];
    for &(p, len) in pieces {
        for b in best.iter_mut().skip(p).take((len + 1).saturating_sub(TMIN)) {
            *b = 0.0;
        }
    }
    let mut blocks = Vec::new(); // (first frame, end frame) of the real frames the windows across a cut use
    let mut o = 0;
    for r in real {
        let end = o + r.frames();
        for &(c, _) in pieces.iter().skip(1).filter(|&&(c, _)| c > o && c < end) {
            let (lo, hi) = (c.saturating_sub(TMIN - 1).max(o), (c + TMIN - 1).min(end));
            if hi - lo >= TMIN {
                blocks.push((lo, hi));
            }
        }
        o = end;
    }
    let cands: Vec<Clip> = pieces.iter().map(|&(p, len)| real_cat.slice(p, p + len)).collect();
    let found: Vec<(usize, Vec<f64>)> = blocks
        .par_iter()
        .map(|&(lo, hi)| {
            let block = real_cat.slice(lo, hi);
            let b = cands.iter().map(|c| metrics::best_target_windows(&metrics::cost_matrix(c, &block), c.frames, hi - lo, TMIN)).reduce(min_elementwise).unwrap_or_default();
            (lo, b)
        })
        .collect();
    for (lo, b) in found {
        for (i, v) in b.into_iter().enumerate() {
            best[lo + i] = best[lo + i].min(v);
        }
    }
    best
}

/// The figures of one skeleton. `gen_loc_costs`: the paper's loc-mode cost matrices (generated clip x real
/// clips concatenated, row-major), reused when the paper metrics ran in loc mode.
pub fn skeleton_quality(real: &[&Kinematics], gen: &[&Kinematics], rig_height: RigHeight, gen_loc_costs: Option<&[Vec<f64>]>, opts: &QualityOptions) -> SkeletonQuality {
    let h = rig_height.value;
    let threshold = opts.threshold_rel * h;
    let real_cat = Kinematics::concat(real);
    let lt = real_cat.frames();
    let real_sums = sums(real);

    // generated
    let mut generated = Row::default();
    let best = match gen_loc_costs {
        Some(costs) => costs
            .par_iter()
            .zip(gen)
            .map(|(c, k)| metrics::best_target_windows(c, k.frames(), lt, TMIN))
            .reduce_with(min_elementwise)
            .unwrap_or_else(|| vec![f64::INFINITY; (lt + 1).saturating_sub(TMIN)]),
        None => best_of(gen, &real_cat.loc),
    };
    fill_coverage(&mut generated, &best, real, threshold, h);
    fill_motion(&mut generated, &sums(gen), &real_sums, h);

    // floor: the first real frame held, zero velocity, its contacts kept. Every held clip is the same
    // constant pose, so one held clip of TMIN frames gives the same window costs as all of them.
    let mut floor = Row::default();
    let first = &real[0];
    let held = first.gather((0..TMIN).map(|_| 0));
    fill_coverage(&mut floor, &best_of(&[&held], &real_cat.loc), real, threshold, h);
    let gen_frames: usize = gen.iter().map(|k| k.frames()).sum();
    let floor_sums = Sums {
        joint: 0.0,
        transitions: gen.iter().map(|k| k.frames().saturating_sub(1)).sum(),
        joint_thirds: [0.0; 3],
        transitions_thirds: gen.iter().fold([0; 3], |mut acc, k| {
            let n = k.frames().saturating_sub(1);
            for t in 0..n {
                acc[third_of(t, n)] += 1;
            }
            acc
        }),
        root: 0.0,
        frames: gen_frames,
        skate: 0.0,
        contacts: first.contacts[0] as usize * gen_frames,
        clips: gen.len(),
        peak: 0.0,
        peak_clips: gen.iter().filter(|k| k.frames() > 1).count(),
        raw_inner: 0.0,
        smoothed_inner: 0.0,
    };
    fill_motion(&mut floor, &floor_sums, &real_sums, h);

    // ceiling
    let mut ceiling = Row::default();
    let ranges = ceiling_pieces(lt, &gen.iter().map(|k| k.frames()).collect::<Vec<_>>());
    fill_coverage(&mut ceiling, &ceiling_best(&real_cat.loc, real, &ranges), real, threshold, h);
    let pieces: Vec<Kinematics> = ranges.iter().map(|&(p, len)| real_cat.gather(p..p + len)).collect();
    fill_motion(&mut ceiling, &sums(&pieces.iter().collect::<Vec<_>>()), &real_sums, h);

    let drawn = drawn_row(real, &real_cat, &gen.iter().map(|k| k.frames()).collect::<Vec<_>>(), &real_sums, threshold, h);

    let mut real_row = Row::default();
    fill_motion(&mut real_row, &real_sums, &real_sums, h);

    SkeletonQuality { rig_height, threshold_rel: opts.threshold_rel, threshold, generated, floor, ceiling, drawn, real: real_row, real_clips: Vec::new() }
}

/// One looped clip of the drawn row: real clip `clip`, from frame `start`, `len` frames.
#[derive(Clone, Copy)]
struct Pick {
    clip: usize,
    start: usize,
    len: usize,
}

impl Pick {
    /// Its frames in the real clip: from `start`, wrapping to the first frame at the end (a seam there).
    fn frames(&self, n: usize) -> impl Iterator<Item = usize> + '_ {
        let (s, n) = (self.start, n.max(1));
        (0..self.len).map(move |t| (s + t) % n)
    }
}

/// The picks of one draw: for each generated length a real clip drawn uniformly and a start frame.
fn draw_picks(real: &[&Kinematics], gen_lengths: &[usize], rng: &mut impl rand::Rng) -> Vec<Pick> {
    gen_lengths
        .iter()
        .map(|&len| {
            let clip = rng.random_range(0..real.len());
            Pick { clip, start: rng.random_range(0..real[clip].frames().max(1)), len }
        })
        .collect()
}

/// `best` (as [`best_of`]) of every draw. A looped clip's frames are real frames, so where a real clip is
/// drawn for at least as many frames as it has, its frame costs against the real clips are computed once and
/// gathered for each of its picks; otherwise each pick's own.
fn drawn_best(real: &[&Kinematics], real_cat: &Clip, draws: &[Vec<Pick>]) -> Vec<Vec<f64>> {
    let lt = real_cat.frames;
    let mut best = vec![vec![f64::INFINITY; (lt + 1).saturating_sub(TMIN)]; draws.len()];
    for (c, clip) in real.iter().enumerate() {
        let uses: Vec<(usize, Pick)> = draws.iter().enumerate().flat_map(|(d, p)| p.iter().filter(|p| p.clip == c).map(move |p| (d, *p))).collect();
        let n = clip.frames();
        let shared = (n <= uses.iter().map(|(_, p)| p.len).sum::<usize>()).then(|| metrics::cost_matrix(&clip.loc, real_cat));
        let found: Vec<(usize, Vec<f64>)> = uses
            .par_iter()
            .map(|&(d, p)| {
                let costs = match &shared {
                    Some(m) => p.frames(n).flat_map(|f| m[f * lt..(f + 1) * lt].iter().copied()).collect(),
                    None => metrics::cost_matrix(&clip.gather(p.frames(n)).loc, real_cat),
                };
                (d, metrics::best_target_windows(&costs, p.len, lt, TMIN))
            })
            .collect();
        for (d, b) in found {
            best[d] = min_elementwise(std::mem::take(&mut best[d]), b);
        }
    }
    best
}

/// The drawn row ([`SkeletonQuality::drawn`]).
fn drawn_row(real: &[&Kinematics], real_cat: &Kinematics, gen_lengths: &[usize], real_sums: &Sums, threshold: f64, h: f64) -> Row {
    use rand::SeedableRng;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(DRAWN_SEED);
    let draws: Vec<Vec<Pick>> = (0..DRAWN_DRAWS).map(|_| draw_picks(real, gen_lengths, &mut rng)).collect();
    let rows: Vec<Row> = drawn_best(real, &real_cat.loc, &draws)
        .iter()
        .map(|b| {
            let mut r = Row::default();
            fill_coverage(&mut r, b, real, threshold, h);
            r
        })
        .collect();
    let looped: Vec<Kinematics> = draws.iter().flatten().map(|p| real[p.clip].gather(p.frames(real[p.clip].frames()))).collect();
    let mut row = Row::default();
    fill_motion(&mut row, &sums(&looped.iter().collect::<Vec<_>>()), real_sums, h);
    let n = DRAWN_DRAWS as f64;
    let mean = |f: fn(&Row) -> Option<f64>| rows.iter().map(f).sum::<Option<f64>>().map(|v| v / n);
    let count = |f: fn(&Row) -> usize| (rows.iter().map(f).sum::<usize>() as f64 / n).round() as usize;
    row.coverage_rel = mean(|r| r.coverage_rel);
    row.per_clip_coverage = mean(|r| r.per_clip_coverage);
    row.covered_windows = count(|r| r.covered_windows);
    row.windows = count(|r| r.windows);
    row.covered_clips = count(|r| r.covered_clips);
    row.real_clips = count(|r| r.real_clips);
    row.clip_coverage = (0..real.len()).map(|c| rows.iter().map(|r| r.clip_coverage[c]).sum::<f64>() / n).collect();
    // the median over the draws of each clip's distance (a mean would let one far draw dominate)
    row.clip_distance = (0..real.len()).map(|c| lower_median(rows.iter().filter_map(|r| r.clip_distance[c]).collect())).collect();
    // per clip and frame counts of one draw (every draw has the generated lengths)
    row.clips /= DRAWN_DRAWS;
    row.frames /= DRAWN_DRAWS;
    row.contacts /= DRAWN_DRAWS;
    row
}

/// The rows of [`SkeletonQuality::rows`] by name, in print order.
pub const ROW_NAMES: [&str; 5] = ["generated", "floor", "ceiling", "drawn", "real"];

/// FINAL: per row, each figure averaged over the skeletons where it is defined; counts summed.
pub fn final_rows(skeletons: &BTreeMap<String, SkeletonQuality>) -> BTreeMap<String, Row> {
    let mut out = BTreeMap::new();
    for which in ROW_NAMES {
        let rows: Vec<&Row> = skeletons.values().map(|q| q.rows().into_iter().find(|r| r.0 == which).map(|r| r.1).expect("row")).collect();
        let mean = |f: fn(&Row) -> Option<f64>| {
            let v: Vec<f64> = rows.iter().filter_map(|r| f(r)).collect();
            (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
        };
        let sum = |f: fn(&Row) -> usize| rows.iter().map(|r| f(r)).sum::<usize>();
        out.insert(
            which.to_string(),
            Row {
                coverage_rel: mean(|r| r.coverage_rel),
                per_clip_coverage: mean(|r| r.per_clip_coverage),
                joint_speed: mean(|r| r.joint_speed),
                root_speed: mean(|r| r.root_speed),
                energy: mean(|r| r.energy),
                energy_thirds: {
                    let v: Vec<[f64; 3]> = rows.iter().filter_map(|r| r.energy_thirds).collect();
                    (!v.is_empty()).then(|| [0, 1, 2].map(|k| v.iter().map(|t| t[k]).sum::<f64>() / v.len() as f64))
                },
                root_speed_ratio: mean(|r| r.root_speed_ratio),
                peak_step: mean(|r| r.peak_step),
                jitter: mean(|r| r.jitter),
                skating: mean(|r| r.skating),
                covered_windows: sum(|r| r.covered_windows),
                windows: sum(|r| r.windows),
                covered_clips: sum(|r| r.covered_clips),
                real_clips: sum(|r| r.real_clips),
                clip_coverage: Vec::new(),
                clip_distance: Vec::new(),
                clips: sum(|r| r.clips),
                frames: sum(|r| r.frames),
                contacts: sum(|r| r.contacts),
            },
        );
    }
    out
}

/// Per skeleton and real clip: the share of its windows each row covers and the row's (lower) median
/// distance to them, % of the rig height ([`Row::clip_coverage`], [`Row::clip_distance`]): which actions
/// the generated clips reach, and how far they stay from the rest.
pub fn format_per_clip(order: &[String], q: &BTreeMap<String, SkeletonQuality>) -> String {
    let f = |v: Option<&f64>| figure(v.copied(), 1);
    let g = |v: Option<&Option<f64>>| figure(v.copied().flatten(), 1);
    let mut s = format!(
        "{:<20} {:<32} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
        "skeleton", "real clip", "gen cov%", "gen dist", "floor cov", "floor dst", "drawn cov", "drawn dst", "ceil cov", "ceil dist"
    );
    for name in order {
        let Some(k) = q.get(name) else { continue };
        for (i, clip) in k.real_clips.iter().enumerate() {
            let (gr, fl, dr, ce) = (&k.generated, &k.floor, &k.drawn, &k.ceiling);
            s += &format!(
                "{:<20} {:<32} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}\n",
                name,
                clip,
                f(gr.clip_coverage.get(i)),
                g(gr.clip_distance.get(i)),
                f(fl.clip_coverage.get(i)),
                g(fl.clip_distance.get(i)),
                f(dr.clip_coverage.get(i)),
                g(dr.clip_distance.get(i)),
                f(ce.clip_coverage.get(i)),
                g(ce.clip_distance.get(i))
            );
        }
    }
    s
}

/// A table cell: the figure with `prec` decimals, "-" where there is none.
fn figure(v: Option<f64>, prec: usize) -> String {
    v.map(|x| format!("{x:.prec$}")).unwrap_or_else(|| "-".into())
}

/// The quality table `anytop eval` prints after the paper's.
pub fn format_quality(order: &[String], q: &BTreeMap<String, SkeletonQuality>, fin: &BTreeMap<String, Row>, threshold_rel: f64) -> String {
    let mut s = format!(
        "quality: {TMIN}-frame windows of the real clips, coverage threshold {:.1} % of the rig's rest-pose height; speeds and skating in rig heights per frame\n",
        100.0 * threshold_rel
    );
    s += &format!(
        "{:<20} {:<10} {:>9} {:>10} {:>10} {:>8} {:>15} {:>10} {:>7} {:>10} {:>10} {:>10} {:>10}\n",
        "skeleton", "row", "rig h", "cov@rel %", "per-clip %", "energy", "energy thirds", "peak step", "jitter", "root ratio", "joint spd", "root spd", "skating"
    );
    let line = |name: &str, which: &str, h: Option<f64>, r: &Row| {
        format!(
            "{:<20} {:<10} {:>9} {:>10} {:>10} {:>8} {:>15} {:>10} {:>7} {:>10} {:>10} {:>10} {:>10}\n",
            name,
            which,
            figure(h, 4),
            figure(r.coverage_rel, 2),
            figure(r.per_clip_coverage, 1),
            figure(r.energy, 3),
            r.energy_thirds.map(|t| format!("{:.2}/{:.2}/{:.2}", t[0], t[1], t[2])).unwrap_or_else(|| "-".into()),
            figure(r.peak_step, 2),
            figure(r.jitter, 3),
            figure(r.root_speed_ratio, 3),
            figure(r.joint_speed, 5),
            figure(r.root_speed, 5),
            figure(r.skating, 5)
        )
    };
    for name in order {
        let Some(k) = q.get(name) else { continue };
        for (i, (which, r)) in k.rows().into_iter().enumerate() {
            s += &line(if i == 0 { name } else { "" }, which, (i == 0).then_some(k.rig_height.value), r);
        }
    }
    if q.len() > 1 {
        for (i, which) in ROW_NAMES.into_iter().enumerate() {
            s += &line(if i == 0 { "FINAL" } else { "" }, which, None, &fin[which]);
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A clip of `frames` frames of 3 joints wandering on distinct paths (`phase` tells clips apart).
    fn wander(frames: usize, phase: f64) -> Kinematics {
        let f: Vec<f32> = (0..frames)
            .flat_map(|t| {
                (0..3).flat_map(move |j| {
                    let a = 0.2 * t as f64 + phase + j as f64;
                    let mut v = [0f32; crate::motion::FEATURE_LEN];
                    v[0] = a.sin() as f32;
                    v[1] = 1.0 + 0.3 * (0.7 * a).cos() as f32;
                    v[2] = (0.5 * a).sin() as f32;
                    v
                })
            })
            .collect();
        Kinematics::from_features(&f, frames, 3)
    }

    #[test]
    fn drawn_costs_shared_by_a_clips_picks_equal_each_picks_own() {
        // clip 0 is drawn for more frames than it has (its costs computed once), clip 1 for fewer (each
        // pick's own); both must give what the looped clips give matched on their own
        let real = [wander(30, 0.0), wander(200, 2.0)];
        let refs: Vec<&Kinematics> = real.iter().collect();
        let cat = Kinematics::concat(&refs);
        let draws =
            vec![vec![Pick { clip: 0, start: 7, len: 40 }, Pick { clip: 1, start: 150, len: 60 }], vec![Pick { clip: 0, start: 29, len: 25 }, Pick { clip: 0, start: 0, len: 16 }]];
        let got = drawn_best(&refs, &cat.loc, &draws);
        for (d, picks) in draws.iter().enumerate() {
            let looped: Vec<Kinematics> = picks.iter().map(|p| real[p.clip].gather(p.frames(real[p.clip].frames()))).collect();
            let want = best_of(&looped.iter().collect::<Vec<_>>(), &cat.loc);
            assert_eq!(got[d].len(), want.len());
            for (a, b) in got[d].iter().zip(&want) {
                assert!((a - b).abs() <= 1e-9 * b.abs().max(1.0) || (a.is_infinite() && b.is_infinite()), "draw {d}: {a} vs {b}");
            }
        }
        // the pick across clip 1's end wraps to its first frame
        let p = draws[0][1];
        assert_eq!(p.frames(200).take(52).last(), Some(1));
    }
}
