//! The two attention cores of an STT layer, forward and backward, on the ragged layout
//! (`anytop-reference.md` §3.4–3.5):
//!
//! - skeletal attention, per frame over the J joints of one sample, with the GRPE topology bias
//!   `score_ij = (q_i·k_j + c_i[d_ij] + c_i[d_max + 1 + r_ij]) / sqrt(dh)` where
//!   `c_i[a] = q_i·E_q[a] + k_i·E_k[a]` are the per-token topology coefficients (computed beforehand as
//!   one product with the embedding tables) gathered by the distance and relation codes;
//! - temporal attention, per joint over the tokens of one sample, within the window: token i sees the
//!   rest-pose token 0 and tokens `[i - half, i + half + 2)` (15 back, 16 forward for W = 31, as the
//!   reference). Queries are processed in blocks; a block touches only the keys of its band.
//!
//! Padding never exists here (the batch is ragged), so no additive masks are needed. Softmax weights are
//! stored for the backward pass; dropout masks are recomputed from their counter-based keys.

use super::gemm::{matmul, View};
use super::kernels::{self, row_key};

/// Shapes shared by both cores.
#[derive(Clone, Copy, Debug)]
pub struct AttnDims {
    pub d: usize,
    pub heads: usize,
    pub dh: usize,
    /// Distance codes `d_max + 1`; coefficient columns per head `na = nd + num_relations`.
    pub nd: usize,
    pub na: usize,
    /// Temporal half window `(W - 1) / 2`.
    pub half: usize,
}

/// Dropout of attention weights at one site of one layer.
#[derive(Clone, Copy, Debug)]
pub struct AttnDrop {
    pub key: u64,
    pub threshold: u32,
    pub scale: f32,
}

fn mask_into(m: &mut [f32], drop: &AttnDrop, rk: u32, cols: impl Fn(usize) -> u32) {
    for (c, v) in m.iter_mut().enumerate() {
        *v = if kernels::keep(rk, cols(c), drop.threshold) { drop.scale } else { 0.0 };
    }
}

/// Skeletal attention forward for one frame of one sample (`j` joints, rows contiguous).
/// `qkv: (j, 3D)`, `coef: (j, H * na)`, `dist`/`rel: (j, j)`; writes `p: (H, j, j)` (softmax, before
/// dropout) and `o: (j, D)`. `coords = [b, t]` address the dropout masks.
#[allow(clippy::too_many_arguments)]
pub fn spatial_forward(a: &AttnDims, j: usize, qkv: &[f32], coef: &[f32], dist: &[u8], rel: &[u8], drop: Option<&AttnDrop>, coords: [u32; 2], p: &mut [f32], scratch: &mut [f32], o: &mut [f32]) {
    let (d, dh, na) = (a.d, a.dh, a.na);
    let scale = (dh as f32).powf(-0.5);
    let hna = a.heads * na;
    for h in 0..a.heads {
        let ph = &mut p[h * j * j..(h + 1) * j * j];
        let q = View::rows(&qkv[h * dh..], j, dh, 3 * d);
        let kt = View::transposed(&qkv[d + h * dh..], dh, j, 3 * d);
        matmul(ph, j, false, q, kt, 1);
        for i in 0..j {
            let row = &mut ph[i * j..(i + 1) * j];
            let ci = &coef[i * hna + h * na..i * hna + (h + 1) * na];
            let (di, ri) = (&dist[i * j..(i + 1) * j], &rel[i * j..(i + 1) * j]);
            for k in 0..j {
                row[k] = (row[k] + ci[di[k] as usize] + ci[a.nd + ri[k] as usize]) * scale;
            }
            kernels::softmax(row);
        }
        let pd: &[f32] = match drop {
            Some(dr) => {
                let s = &mut scratch[..j * j];
                for i in 0..j {
                    let rk = row_key(dr.key, [coords[0], coords[1], h as u32, i as u32]);
                    mask_into(&mut s[i * j..(i + 1) * j], dr, rk, |c| c as u32);
                    for (m, &pv) in s[i * j..(i + 1) * j].iter_mut().zip(&ph[i * j..(i + 1) * j]) {
                        *m *= pv;
                    }
                }
                s
            }
            None => ph,
        };
        let v = View::rows(&qkv[2 * d + h * dh..], j, dh, 3 * d);
        matmul(&mut o[h * dh..], d, false, View::rows(pd, j, j, j), v, 1);
    }
}

/// Backward of [`spatial_forward`]: from `dout: (j, D)` write `dqkv: (j, 3D)` and `dcoef: (j, H * na)`.
#[allow(clippy::too_many_arguments)]
pub fn spatial_backward(a: &AttnDims, j: usize, qkv: &[f32], p: &[f32], dist: &[u8], rel: &[u8], drop: Option<&AttnDrop>, coords: [u32; 2], dout: &[f32], scratch: &mut [f32], dqkv: &mut [f32], dcoef: &mut [f32]) {
    let (d, dh, na) = (a.d, a.dh, a.na);
    let scale = (dh as f32).powf(-0.5);
    let hna = a.heads * na;
    dcoef[..j * hna].fill(0.0);
    let (mbuf, rest) = scratch.split_at_mut(j * j);
    let (pdbuf, rest) = rest.split_at_mut(j * j);
    let dp = &mut rest[..j * j];
    for h in 0..a.heads {
        let ph = &p[h * j * j..(h + 1) * j * j];
        if let Some(dr) = drop {
            for i in 0..j {
                let rk = row_key(dr.key, [coords[0], coords[1], h as u32, i as u32]);
                mask_into(&mut mbuf[i * j..(i + 1) * j], dr, rk, |c| c as u32);
            }
            for ((x, &m), &pv) in pdbuf.iter_mut().zip(mbuf.iter()).zip(ph) {
                *x = m * pv;
            }
        }
        let pd: &[f32] = if drop.is_some() { pdbuf } else { ph };
        // dP' = dO V^T ; dV = P'^T dO
        let dout_h = View::rows(&dout[h * dh..], j, dh, d);
        matmul(dp, j, false, dout_h, View::transposed(&qkv[2 * d + h * dh..], dh, j, 3 * d), 1);
        matmul(&mut dqkv[2 * d + h * dh..], 3 * d, false, View::transposed(pd, j, j, j), dout_h, 1);
        if drop.is_some() {
            for (x, &m) in dp.iter_mut().zip(mbuf.iter()) {
                *x *= m;
            }
        }
        for i in 0..j {
            let row = &mut dp[i * j..(i + 1) * j];
            kernels::softmax_backward(&ph[i * j..(i + 1) * j], row, scale);
            let ci = &mut dcoef[i * hna + h * na..i * hna + (h + 1) * na];
            let (di, ri) = (&dist[i * j..(i + 1) * j], &rel[i * j..(i + 1) * j]);
            for k in 0..j {
                ci[di[k] as usize] += row[k];
                ci[a.nd + ri[k] as usize] += row[k];
            }
        }
        // dQ = dS K ; dK = dS^T Q
        matmul(&mut dqkv[h * dh..], 3 * d, false, View::rows(dp, j, j, j), View::rows(&qkv[d + h * dh..], j, dh, 3 * d), 1);
        matmul(&mut dqkv[d + h * dh..], 3 * d, false, View::transposed(dp, j, j, j), View::rows(&qkv[h * dh..], j, dh, 3 * d), 1);
    }
}

/// One query block of the temporal band: queries `[i0, i1)`, key columns: token 0, then tokens `[b0, hi)`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Block {
    pub i0: usize,
    pub i1: usize,
    pub b0: usize,
    pub hi: usize,
}

impl Block {
    pub fn cols(&self) -> usize {
        1 + self.hi - self.b0
    }
    /// The allowed band columns of query `i` (column 0, token 0, is always allowed).
    pub fn row_cols(&self, i: usize, half: usize, t: usize) -> (usize, usize) {
        let lo = i.saturating_sub(half).max(1);
        let hi = (i + half + 2).min(t);
        (1 + lo - self.b0, 1 + hi - self.b0)
    }
    pub fn token(&self, col: usize) -> usize {
        if col == 0 {
            0
        } else {
            self.b0 + col - 1
        }
    }
}

/// The query blocks of a sequence of `t` tokens (one block when short, else blocks of 32 queries).
pub fn blocks(t: usize, half: usize) -> Vec<Block> {
    let bq = if t <= 64 { t } else { 32 };
    let mut out = Vec::new();
    let mut i0 = 0;
    while i0 < t {
        let i1 = (i0 + bq).min(t);
        let b0 = i0.saturating_sub(half).max(1).min(t);
        let hi = (i1 - 1 + half + 2).min(t).max(b0);
        out.push(Block { i0, i1, b0, hi });
        i0 = i1;
    }
    out
}

/// Stored softmax entries per (sequence, head) for `t` tokens.
pub fn band_len(t: usize, half: usize) -> usize {
    blocks(t, half).iter().map(|b| (b.i1 - b.i0) * b.cols()).sum()
}

/// Temporal attention forward for one (sample, joint) sequence of `t` tokens, gathered contiguously:
/// `qkv: (t, 3D)` (q not yet scaled); writes `p` (`H * band_len` softmax entries) and `o: (t, D)`.
/// `coords = [b, j]` address the dropout masks.
#[allow(clippy::too_many_arguments)]
pub fn temporal_forward(a: &AttnDims, t: usize, qkv: &[f32], drop: Option<&AttnDrop>, coords: [u32; 2], p: &mut [f32], scratch: &mut [f32], o: &mut [f32]) {
    let (d, dh) = (a.d, a.dh);
    let scale = (dh as f32).powf(-0.5);
    let blocks = blocks(t, a.half);
    let per_head: usize = blocks.iter().map(|b| (b.i1 - b.i0) * b.cols()).sum();
    let k0 = &qkv[d..2 * d];
    let v0 = &qkv[2 * d..3 * d];
    for h in 0..a.heads {
        let mut off = h * per_head;
        for bl in &blocks {
            let (nb, nc) = (bl.i1 - bl.i0, bl.cols());
            let pb = &mut p[off..off + nb * nc];
            off += nb * nc;
            let nband = bl.hi - bl.b0;
            if nband > 0 {
                let q = View::rows(&qkv[bl.i0 * 3 * d + h * dh..], nb, dh, 3 * d);
                let kt = View::transposed(&qkv[bl.b0 * 3 * d + d + h * dh..], dh, nband, 3 * d);
                matmul(&mut pb[1..], nc, false, q, kt, 1);
            }
            for r in 0..nb {
                let i = bl.i0 + r;
                let row = &mut pb[r * nc..(r + 1) * nc];
                row[0] = kernels::dot(&qkv[i * 3 * d + h * dh..i * 3 * d + (h + 1) * dh], &k0[h * dh..(h + 1) * dh]);
                for v in row.iter_mut() {
                    *v *= scale;
                }
                let (lo, hi) = bl.row_cols(i, a.half, t);
                kernels::softmax_range(row, lo, hi, 0);
            }
            let pd: &[f32] = match drop {
                Some(dr) => {
                    let s = &mut scratch[..nb * nc];
                    for r in 0..nb {
                        let rk = row_key(dr.key, [coords[0], coords[1], h as u32, (bl.i0 + r) as u32]);
                        mask_into(&mut s[r * nc..(r + 1) * nc], dr, rk, |c| bl.token(c) as u32);
                        for (m, &pv) in s[r * nc..(r + 1) * nc].iter_mut().zip(&pb[r * nc..(r + 1) * nc]) {
                            *m *= pv;
                        }
                    }
                    s
                }
                None => pb,
            };
            let ob = &mut o[bl.i0 * d..];
            if nband > 0 {
                matmul(&mut ob[h * dh..], d, false, View { data: &pd[1..], rows: nb, cols: nband, rs: nc, cs: 1 }, View::rows(&qkv[bl.b0 * 3 * d + 2 * d + h * dh..], nband, dh, 3 * d), 1);
            } else {
                for r in 0..nb {
                    ob[r * d + h * dh..r * d + (h + 1) * dh].fill(0.0);
                }
            }
            for r in 0..nb {
                kernels::axpy(&mut ob[r * d + h * dh..r * d + (h + 1) * dh], pd[r * nc], &v0[h * dh..(h + 1) * dh]);
            }
        }
    }
}

/// Backward of [`temporal_forward`]: from `dout: (t, D)` write `dqkv: (t, 3D)` (gradient of the unscaled
/// projections).
#[allow(clippy::too_many_arguments)]
pub fn temporal_backward(a: &AttnDims, t: usize, qkv: &[f32], p: &[f32], drop: Option<&AttnDrop>, coords: [u32; 2], dout: &[f32], scratch: &mut [f32], dqkv: &mut [f32]) {
    let (d, dh) = (a.d, a.dh);
    let scale = (dh as f32).powf(-0.5);
    let blocks = blocks(t, a.half);
    let per_head: usize = blocks.iter().map(|b| (b.i1 - b.i0) * b.cols()).sum();
    dqkv[..t * 3 * d].fill(0.0);
    let cap = blocks.iter().map(|b| (b.i1 - b.i0) * b.cols()).max().unwrap_or(0);
    let (mbuf, rest) = scratch.split_at_mut(cap);
    let (pdbuf, rest) = rest.split_at_mut(cap);
    let dp = &mut rest[..cap];
    for h in 0..a.heads {
        let mut off = h * per_head;
        let hs = h * dh..(h + 1) * dh;
        for bl in &blocks {
            let (nb, nc) = (bl.i1 - bl.i0, bl.cols());
            let pb = &p[off..off + nb * nc];
            off += nb * nc;
            let nband = bl.hi - bl.b0;
            let (m, pdd, dpb) = (&mut mbuf[..nb * nc], &mut pdbuf[..nb * nc], &mut dp[..nb * nc]);
            if let Some(dr) = drop {
                for r in 0..nb {
                    let rk = row_key(dr.key, [coords[0], coords[1], h as u32, (bl.i0 + r) as u32]);
                    mask_into(&mut m[r * nc..(r + 1) * nc], dr, rk, |c| bl.token(c) as u32);
                }
                for ((x, &mv), &pv) in pdd.iter_mut().zip(m.iter()).zip(pb) {
                    *x = mv * pv;
                }
            }
            let pd: &[f32] = if drop.is_some() { pdd } else { pb };
            let dob = View::rows(&dout[bl.i0 * d + h * dh..], nb, dh, d);
            // dP' = dO [v0 | V_band]^T
            if nband > 0 {
                matmul(&mut dpb[1..], nc, false, dob, View::transposed(&qkv[bl.b0 * 3 * d + 2 * d + h * dh..], dh, nband, 3 * d), 1);
                // dV_band += P'^T dO
                matmul(&mut dqkv[bl.b0 * 3 * d + 2 * d + h * dh..], 3 * d, true, View { data: &pd[1..], rows: nband, cols: nb, rs: 1, cs: nc }, dob, 1);
            }
            for r in 0..nb {
                let i = bl.i0 + r;
                let dor = &dout[i * d + h * dh..i * d + (h + 1) * dh];
                dpb[r * nc] = kernels::dot(dor, &qkv[2 * d + h * dh..2 * d + (h + 1) * dh]);
                let pv0 = pd[r * nc];
                kernels::axpy(&mut dqkv[2 * d + h * dh..2 * d + (h + 1) * dh], pv0, dor);
            }
            if drop.is_some() {
                for (x, &mv) in dpb.iter_mut().zip(m.iter()) {
                    *x *= mv;
                }
            }
            for r in 0..nb {
                kernels::softmax_backward(&pb[r * nc..(r + 1) * nc], &mut dpb[r * nc..(r + 1) * nc], scale);
            }
            // dQ = dS [k0 | K_band] ; dK_band += dS^T Q ; dk0 += dS_0^T Q
            if nband > 0 {
                matmul(&mut dqkv[bl.i0 * 3 * d + h * dh..], 3 * d, true, View { data: &dpb[1..], rows: nb, cols: nband, rs: nc, cs: 1 }, View::rows(&qkv[bl.b0 * 3 * d + d + h * dh..], nband, dh, 3 * d), 1);
                matmul(&mut dqkv[bl.b0 * 3 * d + d + h * dh..], 3 * d, true, View { data: &dpb[1..], rows: nband, cols: nb, rs: 1, cs: nc }, View::rows(&qkv[bl.i0 * 3 * d + h * dh..], nb, dh, 3 * d), 1);
            }
            for r in 0..nb {
                let i = bl.i0 + r;
                let ds0 = dpb[r * nc];
                let (qs, ks) = (i * 3 * d + hs.start, d + hs.start);
                // dq_i += ds0 k0 ; dk0 += ds0 q_i
                kernels::axpy(&mut dqkv[qs..qs + dh], ds0, &qkv[ks..ks + dh]);
                kernels::axpy(&mut dqkv[ks..ks + dh], ds0, &qkv[qs..qs + dh]);
            }
        }
    }
}

/// Scratch floats the cores need per task.
pub fn scratch_len(max_joints: usize, max_tokens: usize, half: usize) -> usize {
    let sp = 3 * max_joints * max_joints;
    let cap = blocks(max_tokens.max(1), half).iter().map(|b| (b.i1 - b.i0) * b.cols()).max().unwrap_or(0);
    sp.max(3 * cap)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocks_cover_the_window() {
        for t in [2usize, 3, 17, 41, 64, 65, 121, 300] {
            let half = 15;
            let bl = blocks(t, half);
            assert_eq!(bl.first().unwrap().i0, 0);
            assert_eq!(bl.last().unwrap().i1, t);
            for b in &bl {
                for i in b.i0..b.i1 {
                    let (lo, hi) = b.row_cols(i, half, t);
                    // the allowed tokens are exactly {0} ∪ [i-half, i+half+2) ∩ [0, t)
                    let mut want: Vec<usize> = (i.saturating_sub(half)..(i + half + 2).min(t)).collect();
                    if !want.contains(&0) {
                        want.insert(0, 0);
                    }
                    let mut got = vec![0usize];
                    got.extend((lo..hi).map(|c| b.token(c)));
                    assert_eq!(got, want, "t {t} i {i}");
                    assert!(hi <= b.cols());
                }
            }
        }
    }
}
