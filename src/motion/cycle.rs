//! Looping clips: whether a feature clip ends where it starts (a game animation's walk, gallop or idle
//! cycle, an attack that returns to its stance), and crops that wrap around such a clip, each pass turned
//! about the vertical so that it carries on the previous pass's heading.
//!
//! Most clips of the Quaternius and 0 A.D. rigs are such cycles, and many are shorter than a training crop
//! (the horse's gallop is 18 frames, its walk 35): cropped as they are, they teach the denoiser motion that
//! never fills its 31-frame temporal window, so a 120-frame sample has nothing but the long idles to continue.

use super::FEATURE_LEN;
use crate::math::Quat;
use ndarray::{s, Array3, ArrayView3};

/// A clip loops when the pose one step past its last frame lies within this many of its median per-frame
/// steps of its first frame (the mean over the non-root joints of the root-relative position channels).
/// Quaternius horse and fox: walks 0.6–0.75 steps, gallops 1.1–2.0, idles, eating, attacks and hit
/// reactions 0–0.6; their deaths 18.7, their jumps into an idle 4.7–4.8.
pub const LOOP_SEAM_STEPS: f64 = 2.5;

/// Seams below this (feature units: the mean bone is 0.209) count as closed even when the clip hardly moves.
const LOOP_SEAM_FLOOR: f64 = 1e-3;

/// Shortest clip taken for a loop.
const MIN_LOOP_FRAMES: usize = 8;

/// How far the pose one step past the clip's end lies from its first frame, in median per-frame steps
/// (`None`: too short, or no joint besides the root). Channels as `docs/formats.md`: 0:3 root-relative
/// positions in the heading frame (y absolute), 9:12 the step to the next frame.
pub fn loop_seam(clip: ArrayView3<f32>) -> Option<(f64, f64)> {
    seam_between(clip, clip)
}

/// How far the pose one step past `from`'s end lies from `to`'s first frame, and `from`'s median per-frame
/// step (`None`: `from` too short, no joint besides the root, or the clips of different rigs).
pub fn seam_between(from: ArrayView3<f32>, to: ArrayView3<f32>) -> Option<(f64, f64)> {
    let median = median_step(from)?;
    Some((seam_distance(from, to)?, median))
}

/// The median over `clip`'s transitions of the mean step of its non-root joints (`None`: too short for a
/// loop, no joint besides the root, or not a feature clip).
fn median_step(clip: ArrayView3<f32>) -> Option<f64> {
    let (nf, nj, nc) = clip.dim();
    if nf < MIN_LOOP_FRAMES || nj < 2 || nc != FEATURE_LEN {
        return None;
    }
    let mut steps: Vec<f64> = (0..nf - 1).map(|f| (1..nj).map(|j| dist(rel(clip, f + 1, j), rel(clip, f, j))).sum::<f64>() / (nj - 1) as f64).collect();
    steps.sort_by(f64::total_cmp);
    Some(steps[steps.len() / 2])
}

/// The mean over the non-root joints of the distance between the pose one step past `from`'s last frame
/// and `to`'s first frame (`None` when they are not clips of one rig).
fn seam_distance(from: ArrayView3<f32>, to: ArrayView3<f32>) -> Option<f64> {
    let (nf, nj, nc) = from.dim();
    if nf == 0 || nj < 2 || to.dim().0 == 0 || to.dim().1 != nj || to.dim().2 != nc || nc != FEATURE_LEN {
        return None;
    }
    let last = nf - 1;
    let (rvx, rvz) = (from[[last, 0, 9]] as f64, from[[last, 0, 11]] as f64);
    let seam = (1..nj)
        .map(|j| {
            let p = rel(from, last, j);
            let v = [from[[last, j, 9]] as f64 - rvx, from[[last, j, 10]] as f64, from[[last, j, 11]] as f64 - rvz];
            dist([p[0] + v[0], p[1] + v[1], p[2] + v[2]], rel(to, 0, j))
        })
        .sum::<f64>()
        / (nj - 1) as f64;
    Some(seam)
}

fn rel(c: ArrayView3<f32>, f: usize, j: usize) -> [f64; 3] {
    [c[[f, j, 0]] as f64, c[[f, j, 1]] as f64, c[[f, j, 2]] as f64]
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn within_seam(seam: f64, median: f64) -> bool {
    seam <= LOOP_SEAM_STEPS * median + LOOP_SEAM_FLOOR
}

/// Per clip, the clips that [`continues`] it, each clip's median step computed once.
pub fn successors(clips: &[ArrayView3<f32>]) -> Vec<Vec<usize>> {
    clips
        .iter()
        .map(|a| match median_step(*a) {
            Some(median) => (0..clips.len()).filter(|&b| seam_distance(*a, clips[b]).is_some_and(|s| within_seam(s, median))).collect(),
            None => Vec::new(),
        })
        .collect()
}

/// Whether the clip loops ([`LOOP_SEAM_STEPS`]).
pub fn is_loop(clip: ArrayView3<f32>) -> bool {
    continues(clip, clip)
}

/// Whether `to` can follow `from` without a visible jump: `to` starts where `from` would go on, within
/// [`LOOP_SEAM_STEPS`] of `from`'s median steps (a game rig's attack that ends in the stance its idles
/// start from; not its gallop, which starts mid-stride).
pub fn continues(from: ArrayView3<f32>, to: ArrayView3<f32>) -> bool {
    seam_between(from, to).is_some_and(|(seam, median)| within_seam(seam, median))
}

/// `len` frames of a looping clip from frame `start`, wrapping past its end. Pass `k` of the clip is the
/// clip's motion turned by `W^k` about the vertical, `W = H_L⁻¹ H_0`, where `H_t` is frame `t`'s heading
/// (the root's rotation channels) and `H_L = H_{L−1} H_{L−2}⁻¹ H_{L−1}` the heading one step past the end:
/// the turned pass starts where the previous one would have gone on. A turn of the world by `W` leaves every
/// heading-relative channel as it is and changes two: the heading, `H ← H W⁻¹`, and the root's world
/// rotation held by the root's children, `R ← W R`.
pub fn wrapped_crop(clip: ArrayView3<f32>, parents: &[i64], start: usize, len: usize) -> Array3<f32> {
    // for turns about the vertical, chaining the clip onto itself turns pass k by W^k
    let passes = (start + len).div_ceil(clip.dim().0.max(1)).max(1);
    chained_crop(&vec![clip; passes], parents, start, len)
}

/// Clips played one after another, each turned about the vertical so that it starts where the one before
/// would have gone on (the turn of [`wrapped_crop`]: clip `k`'s first heading becomes the previous clip's
/// heading one step past its end), `len` frames from frame `start` of the whole sequence (`len` is cut
/// short where the clips end first). For clips that start and end in the rig's stance (a game rig's
/// attacks, hit reactions, idles and gaits) the sequence is a plausible string of actions.
pub fn chained_crop(clips: &[ArrayView3<f32>], parents: &[i64], start: usize, len: usize) -> Array3<f32> {
    let nj = clips.first().map_or(0, |c| c.dim().1);
    let nc = clips.first().map_or(FEATURE_LEN, |c| c.dim().2);
    let total: usize = clips.iter().map(|c| c.dim().0).sum();
    let len = len.min(total.saturating_sub(start));
    let root_children: Vec<usize> = (0..nj).filter(|&j| parents.get(j) == Some(&0)).collect();
    let mut out = Array3::<f32>::zeros((len, nj, nc));
    // the last two headings written so far (in the sequence's frame), and the sequence frame reached
    let (mut last, mut before_last): (Option<Quat>, Option<Quat>) = (None, None);
    let mut at = 0;
    for (k, clip) in clips.iter().enumerate() {
        let nf = clip.dim().0;
        if at >= start + len {
            break;
        }
        let heading = |f: usize| Quat::from_cont6d(six(*clip, f, 0));
        // the turn W with H_0 W⁻¹ = the heading one step past the sequence so far
        let turn = match (last, before_last) {
            (Some(h1), Some(h2)) => (h1 * (h2.inverse() * h1)).inverse() * heading(0),
            (Some(h1), None) => h1.inverse() * heading(0),
            _ => Quat::IDENTITY,
        }
        .normalized();
        for f in 0..nf {
            let h = (heading(f) * turn.inverse()).normalized();
            (before_last, last) = (last, Some(h));
            let i = at + f;
            if i < start || i >= start + len {
                continue;
            }
            let o = i - start;
            out.slice_mut(s![o, .., ..]).assign(&clip.slice(s![f, .., ..]));
            if k == 0 {
                continue; // the first clip as it is
            }
            put_six(&mut out, o, 0, h.to_cont6d());
            for &j in &root_children {
                put_six(&mut out, o, j, (turn * Quat::from_cont6d(six(*clip, f, j))).to_cont6d());
            }
        }
        at += nf;
    }
    out
}

fn six(clip: ArrayView3<f32>, f: usize, j: usize) -> [f64; 6] {
    std::array::from_fn(|c| clip[[f, j, 3 + c]] as f64)
}

fn put_six(out: &mut Array3<f32>, f: usize, j: usize, d: [f64; 6]) {
    for (c, v) in d.iter().enumerate() {
        out[[f, j, 3 + c]] = *v as f32;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2-joint clip: the child circles the root once over `nf` frames (a closed cycle), the root turning
    /// by `yaw_per_frame` about the vertical.
    fn circling(nf: usize, yaw_per_frame: f64) -> Array3<f32> {
        let mut a = Array3::<f32>::zeros((nf, 2, FEATURE_LEN));
        let pos = |f: usize| {
            let ph = std::f64::consts::TAU * f as f64 / nf as f64;
            [0.3 * ph.cos(), 0.5 + 0.1 * ph.sin(), 0.3 * ph.sin()]
        };
        for f in 0..nf {
            let h = Quat::from_angle_axis(-yaw_per_frame * f as f64, [0.0, 1.0, 0.0]);
            let r = h.inverse();
            let (p, q) = (pos(f), pos(f + 1));
            let d6h = h.to_cont6d();
            let d6r = r.to_cont6d();
            for c in 0..3 {
                a[[f, 1, c]] = p[c] as f32;
                a[[f, 1, 9 + c]] = (q[c] - p[c]) as f32;
            }
            for c in 0..6 {
                a[[f, 0, 3 + c]] = d6h[c] as f32;
                a[[f, 1, 3 + c]] = d6r[c] as f32;
            }
            a[[f, 0, 1]] = 0.5;
        }
        a
    }

    #[test]
    fn a_closed_cycle_loops_and_a_clip_that_goes_elsewhere_does_not() {
        let cycle = circling(24, 0.0);
        assert!(is_loop(cycle.view()));
        // half the circle: it ends opposite where it starts
        let half = cycle.slice(s![..12, .., ..]).to_owned();
        let (seam, median) = loop_seam(half.view()).expect("long enough");
        assert!(seam > 5.0 * median, "seam {seam} median {median}");
        assert!(!is_loop(half.view()));
        assert!(loop_seam(cycle.slice(s![..4, .., ..])).is_none());
        // successors: the same pairwise test, each clip's median step computed once
        let clips = [cycle.view(), half.view(), cycle.slice(s![..4, .., ..])];
        let want: Vec<Vec<usize>> = clips.iter().map(|a| (0..3).filter(|&b| continues(*a, clips[b])).collect()).collect();
        assert_eq!(successors(&clips), want);
        assert!(want[0].contains(&0) && !want[1].contains(&1) && want[2].is_empty(), "{want:?}");
    }

    #[test]
    fn a_wrapped_crop_repeats_the_cycle_and_carries_the_heading_on() {
        let nf = 20;
        let yaw = 0.05;
        let clip = circling(nf, yaw);
        let parents = [-1i64, 0];
        let crop = wrapped_crop(clip.view(), &parents, 15, 30);
        assert_eq!(crop.dim(), (30, 2, FEATURE_LEN));
        // the first pass is the clip itself
        assert_eq!(crop.slice(s![0..5, .., ..]), clip.slice(s![15..20, .., ..]));
        // the second pass: heading-relative channels repeat; the heading keeps turning at the same rate
        for i in 5..30 {
            let f = (15 + i) % nf;
            for c in (0..3).chain(9..FEATURE_LEN) {
                assert_eq!(crop[[i, 1, c]], clip[[f, 1, c]]);
            }
            let h = Quat::from_cont6d(six(crop.view(), i, 0));
            let want = Quat::from_angle_axis(-yaw * (15 + i) as f64, [0.0, 1.0, 0.0]);
            let err = (h.inverse() * want).normalized().log();
            assert!(crate::math::norm(err) < 1e-5, "frame {i}: heading off by {err:?}");
            let r = Quat::from_cont6d(six(crop.view(), i, 1));
            let err = (r.inverse() * want.inverse()).normalized().log();
            assert!(crate::math::norm(err) < 1e-5, "frame {i}: root rotation off by {err:?}");
        }
    }

    #[test]
    fn a_chained_crop_plays_the_clips_in_turn_and_carries_the_heading_on() {
        let (yaw_a, yaw_b) = (0.05, -0.02);
        let (a, b) = (circling(20, yaw_a), circling(14, yaw_b));
        let parents = [-1i64, 0];
        let views = [a.view(), b.view(), a.view()];
        let crop = chained_crop(&views, &parents, 12, 30);
        assert_eq!(crop.dim(), (30, 2, FEATURE_LEN));
        // the first clip as it is, the later ones' heading-relative channels unchanged
        assert_eq!(crop.slice(s![0..8, .., ..]), a.slice(s![12..20, .., ..]));
        for i in 8..30 {
            let (clip, f) = if i < 22 { (&b, i - 8) } else { (&a, i - 22) };
            for c in (0..3).chain(9..FEATURE_LEN) {
                assert_eq!(crop[[i, 1, c]], clip[[f, 1, c]]);
            }
        }
        // the heading turns at each clip's own rate and never jumps at a seam: clip A turns by yaw_a per
        // frame up to its end and one step past it (where B starts), then B by yaw_b, then A again
        let angle = |i: usize| -> f64 {
            let k = 12 + i; // the sequence's frame
            if k < 20 {
                -yaw_a * k as f64
            } else if k < 34 {
                -yaw_a * 20.0 - yaw_b * (k - 20) as f64
            } else {
                -yaw_a * 20.0 - yaw_b * 14.0 - yaw_a * (k - 34) as f64
            }
        };
        for i in 0..30 {
            let want = Quat::from_angle_axis(angle(i), [0.0, 1.0, 0.0]);
            let h = Quat::from_cont6d(six(crop.view(), i, 0));
            let err = (h.inverse() * want).normalized().log();
            assert!(crate::math::norm(err) < 1e-5, "frame {i}: heading off by {err:?}");
            let r = Quat::from_cont6d(six(crop.view(), i, 1));
            let err = (r.inverse() * want.inverse()).normalized().log();
            assert!(crate::math::norm(err) < 1e-5, "frame {i}: root rotation off by {err:?}");
        }
        // cut short where the clips end
        assert_eq!(chained_crop(&views, &parents, 50, 30).dim().0, 4);
    }
}
