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
    let (nf, nj, nc) = clip.dim();
    if nf < MIN_LOOP_FRAMES || nj < 2 || nc != FEATURE_LEN {
        return None;
    }
    let rel = |f: usize, j: usize| [clip[[f, j, 0]] as f64, clip[[f, j, 1]] as f64, clip[[f, j, 2]] as f64];
    let dist = |a: [f64; 3], b: [f64; 3]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    let mut steps: Vec<f64> = (0..nf - 1).map(|f| (1..nj).map(|j| dist(rel(f + 1, j), rel(f, j))).sum::<f64>() / (nj - 1) as f64).collect();
    steps.sort_by(f64::total_cmp);
    let median = steps[steps.len() / 2];
    let last = nf - 1;
    let (rvx, rvz) = (clip[[last, 0, 9]] as f64, clip[[last, 0, 11]] as f64);
    let seam = (1..nj)
        .map(|j| {
            let p = rel(last, j);
            let v = [clip[[last, j, 9]] as f64 - rvx, clip[[last, j, 10]] as f64, clip[[last, j, 11]] as f64 - rvz];
            dist([p[0] + v[0], p[1] + v[1], p[2] + v[2]], rel(0, j))
        })
        .sum::<f64>()
        / (nj - 1) as f64;
    Some((seam, median))
}

/// Whether the clip loops ([`LOOP_SEAM_STEPS`]).
pub fn is_loop(clip: ArrayView3<f32>) -> bool {
    loop_seam(clip).is_some_and(|(seam, median)| seam <= LOOP_SEAM_STEPS * median + LOOP_SEAM_FLOOR)
}

/// `len` frames of a looping clip from frame `start`, wrapping past its end. Pass `k` of the clip is the
/// clip's motion turned by `W^k` about the vertical, `W = H_L⁻¹ H_0`, where `H_t` is frame `t`'s heading
/// (the root's rotation channels) and `H_L = H_{L−1} H_{L−2}⁻¹ H_{L−1}` the heading one step past the end:
/// the turned pass starts where the previous one would have gone on. A turn of the world by `W` leaves every
/// heading-relative channel as it is and changes two: the heading, `H ← H W⁻¹`, and the root's world
/// rotation held by the root's children, `R ← W R`.
pub fn wrapped_crop(clip: ArrayView3<f32>, parents: &[i64], start: usize, len: usize) -> Array3<f32> {
    let (nf, nj, nc) = clip.dim();
    let heading = |f: usize| Quat::from_cont6d(six(clip, f, 0));
    let turn = if nf >= 2 {
        let (h0, h1, h2) = (heading(0), heading(nf - 1), heading(nf - 2));
        let past_end = h1 * (h2.inverse() * h1);
        (past_end.inverse() * h0).normalized()
    } else {
        Quat::IDENTITY
    };
    let root_children: Vec<usize> = (0..nj).filter(|&j| parents.get(j) == Some(&0)).collect();
    let mut out = Array3::<f32>::zeros((len, nj, nc));
    let mut pass_turn = Quat::IDENTITY;
    let mut pass = usize::MAX;
    for i in 0..len {
        let f = (start + i) % nf;
        let k = (start + i) / nf;
        if k != pass {
            pass_turn = (0..k).fold(Quat::IDENTITY, |q, _| turn * q).normalized();
            pass = k;
        }
        out.slice_mut(s![i, .., ..]).assign(&clip.slice(s![f, .., ..]));
        if k == 0 {
            continue;
        }
        put_six(&mut out, i, 0, (heading(f) * pass_turn.inverse()).to_cont6d());
        for &j in &root_children {
            put_six(&mut out, i, j, (pass_turn * Quat::from_cont6d(six(clip, f, j))).to_cont6d());
        }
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
}
