//! The metric kernels: per-frame costs, and the GANimator patch-matching costs computed with diagonal prefix
//! sums instead of the reference's `L x (L+1) x Lt` group-cost tensor (memory O(L·Lt)).

use rayon::prelude::*;

/// Per-frame features: `frames x joints x dims` (loc: 3, rot: 6), f64.
#[derive(Clone, Debug)]
pub struct Clip {
    pub frames: usize,
    pub joints: usize,
    pub dims: usize,
    pub data: Vec<f64>,
}

/// Which features the distances use.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Root-relative joint positions (root height subtracted), root dropped; cost = mean joint L2.
    Loc,
    /// 6D rotations, root dropped; cost = mean geodesic angle.
    Rot,
}

impl Clip {
    /// From `(F, J, 13)` features: drop the root, take channels 0:3 with `y -= root_y` (loc) or 3:9 (rot).
    pub fn from_features(f: &[f32], frames: usize, joints: usize, mode: Mode) -> Clip {
        let nj = joints - 1;
        let dims = if mode == Mode::Loc { 3 } else { 6 };
        let mut data = Vec::with_capacity(frames * nj * dims);
        for t in 0..frames {
            // the reference subtracts the root height in the file's precision, then casts to f64
            let root_y = f[(t * joints) * crate::motion::FEATURE_LEN + 1];
            for j in 1..joints {
                let b = (t * joints + j) * crate::motion::FEATURE_LEN;
                match mode {
                    Mode::Loc => {
                        data.push(f[b] as f64);
                        data.push((f[b + 1] - root_y) as f64);
                        data.push(f[b + 2] as f64);
                    }
                    Mode::Rot => {
                        // the 6D stored as two rotation-matrix columns -> orthonormal frame (b1, b2, b3)
                        let a1 = [f[b + 3] as f64, f[b + 4] as f64, f[b + 5] as f64];
                        let a2 = [f[b + 6] as f64, f[b + 7] as f64, f[b + 8] as f64];
                        let n1 = crate::math::norm(a1);
                        let b1 = crate::math::scale(a1, 1.0 / n1);
                        let p = crate::math::sub(a2, crate::math::scale(b1, crate::math::dot(b1, a2)));
                        let b2 = crate::math::scale(p, 1.0 / crate::math::norm(p));
                        data.extend_from_slice(&b1);
                        data.extend_from_slice(&b2);
                    }
                }
            }
        }
        Clip { frames, joints: nj, dims, data }
    }

    pub fn frame(&self, t: usize) -> &[f64] {
        let w = self.joints * self.dims;
        &self.data[t * w..(t + 1) * w]
    }

    pub fn slice(&self, begin: usize, end: usize) -> Clip {
        let w = self.joints * self.dims;
        Clip { frames: end - begin, joints: self.joints, dims: self.dims, data: self.data[begin * w..end * w].to_vec() }
    }

    pub fn concat(clips: &[&Clip]) -> Clip {
        let mut data = Vec::new();
        for c in clips {
            data.extend_from_slice(&c.data);
        }
        Clip { frames: clips.iter().map(|c| c.frames).sum(), joints: clips[0].joints, dims: clips[0].dims, data }
    }
}

/// Cost of frame `a` vs frame `b`: mean over joints of the L2 distance (loc) or the geodesic angle (rot).
#[inline]
pub fn frame_cost(a: &[f64], b: &[f64], joints: usize, dims: usize) -> f64 {
    let mut s = 0.0;
    if dims == 3 {
        for j in 0..joints {
            let (x, y) = (&a[j * 3..j * 3 + 3], &b[j * 3..j * 3 + 3]);
            let d = [x[0] - y[0], x[1] - y[1], x[2] - y[2]];
            s += (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
        }
    } else {
        for j in 0..joints {
            let (x, y) = (&a[j * 6..j * 6 + 6], &b[j * 6..j * 6 + 6]);
            let b3 = |v: &[f64]| crate::math::cross([v[0], v[1], v[2]], [v[3], v[4], v[5]]);
            let (c1, c2) = (b3(x), b3(y));
            let tr = x.iter().zip(y).map(|(p, q)| p * q).sum::<f64>() + crate::math::dot(c1, c2);
            s += ((tr - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
        }
    }
    s / joints as f64
}

/// `avg_per_frame_dist`: both truncated to the shorter, mean frame cost of aligned frames.
pub fn avg_per_frame_dist(a: &Clip, b: &Clip) -> f64 {
    let n = a.frames.min(b.frames);
    (0..n).map(|t| frame_cost(a.frame(t), b.frame(t), a.joints, a.dims)).sum::<f64>() / n as f64
}

/// Diagonal prefix sums of the cost matrix of `src` (L) vs `tgt` (Lt): `S[a][b] = C[a][b] + S[a-1][b-1]`,
/// so the cost of matching `src[i..j]` with `tgt[k..k+j-i]` is `S[j-1][k+j-i-1] - S[i-1][k-1]`.
pub struct DiagonalCost {
    l: usize,
    lt: usize,
    s: Vec<f64>,
}

impl DiagonalCost {
    pub fn new(src: &Clip, tgt: &Clip) -> Self {
        Self::from_costs(cost_matrix(src, tgt), src.frames, tgt.frames)
    }

    /// From a row-major `l x lt` frame-cost matrix.
    pub fn from_costs(mut c: Vec<f64>, l: usize, lt: usize) -> Self {
        for a in 1..l {
            for b in (1..lt).rev() {
                c[a * lt + b] += c[(a - 1) * lt + b - 1];
            }
        }
        DiagonalCost { l, lt, s: c }
    }

    #[inline]
    fn at(&self, a: isize, b: isize) -> f64 {
        if a < 0 || b < 0 {
            0.0
        } else {
            self.s[a as usize * self.lt + b as usize]
        }
    }

    /// Cost of `src[i..j]` against `tgt[k..k + (j - i)]`.
    #[inline]
    pub fn segment(&self, i: usize, j: usize, k: usize) -> f64 {
        let len = (j - i) as isize;
        self.at(j as isize - 1, k as isize + len - 1) - self.at(i as isize - 1, k as isize - 1)
    }

    /// `min_k cost(src[i..j], tgt[k..k+j-i])`, vectorisable: row `j-1` of S shifted by the length minus
    /// row `i-1` (zero before the first row or column).
    #[inline]
    fn best_segment(&self, i: usize, j: usize) -> f64 {
        let len = j - i;
        if len > self.lt || len == 0 {
            return f64::INFINITY;
        }
        let lt = self.lt;
        let end_row = &self.s[(j - 1) * lt..j * lt];
        let n = lt - len + 1; // k = 0..n
        let mut best = end_row[len - 1]; // k = 0: S[i-1][-1] = 0
        if i == 0 {
            for &v in &end_row[len..len - 1 + n] {
                best = best.min(v);
            }
        } else {
            let start_row = &self.s[(i - 1) * lt..i * lt];
            for (e, s) in end_row[len..len - 1 + n].iter().zip(&start_row[..n - 1]) {
                best = best.min(e - s);
            }
        }
        best
    }

    /// `min_k cost(src[i..i+w], tgt[k..k+w]) / w`.
    pub fn best_window(&self, i: usize, w: usize) -> f64 {
        self.best_segment(i, i + w) / w as f64
    }

    /// Per-window nearest neighbour: mean over window starts `0..L-w` (the last start excluded, as the
    /// reference's `range(L - tmin)`).
    pub fn perwindow(&self, w: usize) -> f64 {
        let n = self.l.saturating_sub(w);
        (0..n).map(|i| self.best_window(i, w)).sum::<f64>() / n as f64
    }

    /// Patched nearest neighbour (`nn_dp`): cover `src` with segments of at least `tmin` frames, each matched
    /// to a contiguous piece of `tgt`; `G[L] / L`.
    pub fn patched(&self, tmin: usize) -> f64 {
        let l = self.l;
        let mut g = vec![f64::INFINITY; l + 1];
        g[0] = 0.0;
        for i in tmin..=l {
            let mut best = f64::INFINITY;
            for start in 0..=i - tmin {
                if !g[start].is_finite() {
                    continue;
                }
                let v = g[start] + self.best_segment(start, i);
                if v < best {
                    best = v;
                }
            }
            g[i] = best;
        }
        g[l] / l as f64
    }
}

/// Best match of every `w`-frame window of the target among the `w`-frame windows of one source clip, from
/// the `l x lt` frame-cost matrix `c` (source rows, target columns, row-major): for each target start
/// `i in 0..=lt-w`, `min over k in 0..=l-w of sum_{s<w} c[k+s][i+s]` (`+inf` where the source is shorter than
/// `w`). Windows of one source clip never straddle into another clip: call it once per clip and take the
/// element-wise minimum. O(l·lt) with rolling diagonal sums (`R_k[i] = R_{k-1}[i-1] - c[k-1][i-1] +
/// c[k+w-1][i+w-1]`), row-contiguous, no copy of `c`.
pub fn best_target_windows(c: &[f64], l: usize, lt: usize, w: usize) -> Vec<f64> {
    if lt < w || w == 0 {
        return Vec::new();
    }
    let n = lt + 1 - w;
    if l < w {
        return vec![f64::INFINITY; n];
    }
    let fresh = |k: usize| (0..w).map(|s| c[(k + s) * lt + s]).sum::<f64>();
    let mut r = vec![0.0; n];
    for s in 0..w {
        for (x, v) in r.iter_mut().zip(&c[s * lt + s..s * lt + s + n]) {
            *x += v;
        }
    }
    let mut best = r.clone();
    let mut next = vec![0.0; n];
    for k in 1..=l - w {
        let (gone, come) = (&c[(k - 1) * lt..(k - 1) * lt + n - 1], &c[(k + w - 1) * lt + w..(k + w - 1) * lt + w + n - 1]);
        next[0] = fresh(k);
        for (((x, p), g), a) in next[1..].iter_mut().zip(&r[..n - 1]).zip(gone).zip(come) {
            *x = p - g + a;
        }
        std::mem::swap(&mut r, &mut next);
        for (b, x) in best.iter_mut().zip(&r) {
            *b = b.min(*x);
        }
    }
    best
}

/// Frame-cost matrix `src.frames x tgt.frames`, row-major.
pub fn cost_matrix(src: &Clip, tgt: &Clip) -> Vec<f64> {
    let lt = tgt.frames;
    let mut c = vec![0.0; src.frames * lt];
    c.par_chunks_mut(lt).enumerate().for_each(|(a, row)| {
        let fa = src.frame(a);
        for (b, v) in row.iter_mut().enumerate() {
            *v = frame_cost(fa, tgt.frame(b), src.joints, src.dims);
        }
    });
    c
}
