//! The two attention cores of an STT layer, forward and backward, on the ragged layout
//! (`anytop-reference.md` §3.4–3.5):
//!
//! - skeletal attention, per frame over the J joints of one sample, with the GRPE topology bias
//!   `score_ij = (q_i·k_j + c_i[d_ij] + c_i[d_max + 1 + r_ij]) / sqrt(dh)` where
//!   `c_i[a] = q_i·E_q[a] + k_i·E_k[a]` are the per-token topology coefficients (computed beforehand as
//!   one product with the embedding tables) gathered by the distance and relation codes;
//! - temporal attention, per joint over the tokens of one sample, within the window: token i sees the
//!   rest-pose token 0 and tokens `[i - half, i + half + 2)` (15 back, 16 forward for W = 31, as the
//!   reference) — only that band is ever computed.
//!
//! Padding never exists here (the batch is ragged), so no additive masks are needed. Softmax weights are
//! stored for the backward pass; dropout masks are recomputed from their counter-based keys. The kernels
//! score groups of query rows against a transposed, zero-padded key block and sum the weighted value
//! rows in registers; the backward passes run as blocked products over dense weight rows
//! ([`dense_bwd_head`]: the skeletal core's rows are dense, the temporal band is unpacked for training
//! crops). They are specialised for the usual head widths and compiled with AVX-512 when the CPU has it.

use super::kernels::{self, multiversion, row_key, Isa};

/// Widest head the kernels take.
pub const MAX_HEAD_DIM: usize = 128;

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

impl AttnDims {
    /// Band columns of a temporal query besides token 0: `2 half + 2`.
    pub fn band(&self) -> usize {
        2 * self.half + 2
    }
}

/// Dropout of attention weights at one site of one layer.
#[derive(Clone, Copy, Debug)]
pub struct AttnDrop {
    pub key: u64,
    pub threshold: u32,
    pub scale: f32,
}

/// `n` rounded up to a multiple of 16 (the padded width of score rows).
#[inline(always)]
pub fn round16(n: usize) -> usize {
    n.div_ceil(16) * 16
}

/// Stored softmax entries per (sequence, head) of the temporal core for `t` tokens: one row per query of
/// `round16(1 + band)` entries (token 0, then the band starting at `max(i - half, 1)`, then zeros).
pub fn band_len(a: &AttnDims, t: usize) -> usize {
    t * round16(1 + a.band())
}

/// Scratch floats one task of the cores needs.
pub fn scratch_len(a: &AttnDims, max_joints: usize, max_tokens: usize) -> usize {
    let jp = round16(max_joints);
    let sp = a.dh * jp + (3 * jp + 2 * max_joints * a.dh).max(MAX_GROUP * jp).max((2 * max_joints + 1) * jp);
    let rw = round16(1 + a.band());
    let tm = a.dh * (max_tokens + rw) + (3 * MAX_GROUP * rw).max(4 * rw);
    let (td, tdp) = (max_tokens.min(DENSE_TOKENS), round16(max_tokens.min(DENSE_TOKENS)));
    let dense = td * tdp + DenseBufs::len(a.dh, td, tdp);
    sp.max(tm).max(dense)
}

/// The band of temporal query `i` of `t` tokens: tokens `[lo, hi)`, `lo >= 1` (token 0 is separate).
#[inline(always)]
pub fn band_of(i: usize, half: usize, t: usize) -> (usize, usize) {
    let lo = i.saturating_sub(half).max(1);
    let hi = (i + half + 2).min(t).max(lo);
    (lo, hi)
}

/// `s[k] = Σ_c q[c] kt[c * stride + k] + Σ_a cf[a] oh[a * stride + k]` for `k < s.len()` (a multiple of
/// 16), 16 columns at a time in registers. `oh` may be empty (no extra rows).
#[inline(always)]
fn row_scores<I: Isa, const DH: usize>(dh: usize, q: &[f32], kt: &[f32], stride: usize, cf: &[f32], oh: &[f32], s: &mut [f32]) {
    let dh = if DH == 0 { dh } else { DH };
    let w = s.len();
    let na = cf.len();
    assert!(w.is_multiple_of(16) && q.len() >= dh && (dh == 0 || (dh - 1) * stride + w <= kt.len()) && (na == 0 || (na - 1) * stride + w <= oh.len()));
    for (blk, out) in s.chunks_exact_mut(16).enumerate() {
        let b = blk * 16;
        let (mut a0, mut a1) = ([0f32; 16], [0f32; 16]);
        let mut c = 0;
        while c + 2 <= dh {
            // SAFETY: c + 1 < dh <= q.len(), and (c + 1) * stride + b + 16 <= (dh - 1) * stride + w <= kt.len().
            let (q0, q1) = unsafe { (*q.get_unchecked(c), *q.get_unchecked(c + 1)) };
            let k0 = unsafe { kt.get_unchecked(c * stride + b..c * stride + b + 16) };
            let k1 = unsafe { kt.get_unchecked((c + 1) * stride + b..(c + 1) * stride + b + 16) };
            for l in 0..16 {
                a0[l] = I::madd(q0, k0[l], a0[l]);
                a1[l] = I::madd(q1, k1[l], a1[l]);
            }
            c += 2;
        }
        if c < dh {
            let kr = &kt[c * stride + b..c * stride + b + 16];
            for l in 0..16 {
                a0[l] = I::madd(q[c], kr[l], a0[l]);
            }
        }
        for (a, &cv) in cf.iter().enumerate() {
            // SAFETY: a < na, so a * stride + b + 16 <= (na - 1) * stride + w <= oh.len().
            let r = unsafe { oh.get_unchecked(a * stride + b..a * stride + b + 16) };
            for l in 0..16 {
                a1[l] = I::madd(cv, r[l], a1[l]);
            }
        }
        for l in 0..16 {
            out[l] = a0[l] + a1[l];
        }
    }
}

/// `out[..dh] = Σ_k w[k] rows[k * rs ..][..dh]`, the sum kept in registers for the usual widths.
#[inline(always)]
fn weighted_rows<I: Isa, const DH: usize>(dh: usize, w: &[f32], rows: &[f32], rs: usize, out: &mut [f32]) {
    if DH == 0 {
        let out = &mut out[..dh];
        out.fill(0.0);
        for (k, &wk) in w.iter().enumerate() {
            for (a, &v) in out.iter_mut().zip(&rows[k * rs..k * rs + dh]) {
                *a = I::madd(wk, v, *a);
            }
        }
        return;
    }
    let n = w.len();
    assert!(n == 0 || (n - 1) * rs + DH <= rows.len());
    let (mut a0, mut a1) = ([0f32; DH], [0f32; DH]);
    let mut k = 0;
    while k + 2 <= n {
        // SAFETY: k + 1 < n = w.len(), so (k + 1) * rs + DH <= rows.len() (asserted above).
        let (r0, r1) = unsafe { (rows.get_unchecked(k * rs..k * rs + DH), rows.get_unchecked((k + 1) * rs..(k + 1) * rs + DH)) };
        let (w0, w1) = unsafe { (*w.get_unchecked(k), *w.get_unchecked(k + 1)) };
        for c in 0..DH {
            a0[c] = I::madd(w0, r0[c], a0[c]);
            a1[c] = I::madd(w1, r1[c], a1[c]);
        }
        k += 2;
    }
    if k < n {
        let r = &rows[k * rs..k * rs + DH];
        for c in 0..DH {
            a0[c] = I::madd(w[k], r[c], a0[c]);
        }
    }
    let out = &mut out[..DH];
    for c in 0..DH {
        out[c] = a0[c] + a1[c];
    }
}

/// Query rows scored together by the blocked kernels (enough independent accumulators to hide the FMA
/// latency: `R` rows × up to 3 column blocks, or `R` rows × `DH / 16` value blocks).
#[inline(always)]
const fn group_rows(dh: usize) -> usize {
    if dh == 0 {
        1
    } else {
        4
    }
}

/// Scores of `R` query rows against one transposed key block, `NB` 16-column blocks from column `b0`:
/// `s[r s_rs + b0 + x] = Σ_c q[r q_rs + c] kt[c stride + b0 + x] + Σ_a cf[r cf_rs + a] oh[r oh_rs + a stride + b0 + x]`
/// for `a < ncf`. The `R × NB` accumulators stay in registers; the key loads are shared by the rows.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn block_scores<I: Isa, const DH: usize, const R: usize, const NB: usize>(
    q: &[f32],
    q_rs: usize,
    kt: &[f32],
    stride: usize,
    b0: usize,
    cf: &[f32],
    ncf: usize,
    cf_rs: usize,
    oh: &[f32],
    oh_rs: usize,
    s: &mut [f32],
    s_rs: usize,
) {
    let w = b0 + NB * 16;
    assert!(DH > 0 && (R - 1) * q_rs + DH <= q.len() && (DH - 1) * stride + w <= kt.len() && (R - 1) * s_rs + w <= s.len());
    assert!(ncf == 0 || ((R - 1) * cf_rs + ncf <= cf.len() && (R - 1) * oh_rs + (ncf - 1) * stride + w <= oh.len()));
    let mut acc = [[[0f32; 16]; NB]; R];
    for c in 0..DH {
        for nb in 0..NB {
            // SAFETY: c < DH and b0 + nb * 16 + 16 <= w, so the block is inside kt (asserted above).
            let k: &[f32; 16] = unsafe { &*(kt.as_ptr().add(c * stride + b0 + nb * 16) as *const [f32; 16]) };
            for r in 0..R {
                // SAFETY: r < R and c < DH (asserted above).
                let qv = unsafe { *q.get_unchecked(r * q_rs + c) };
                for l in 0..16 {
                    acc[r][nb][l] = I::madd(qv, k[l], acc[r][nb][l]);
                }
            }
        }
    }
    for r in 0..R {
        for a in 0..ncf {
            // SAFETY: r < R, a < ncf (asserted above).
            let cv = unsafe { *cf.get_unchecked(r * cf_rs + a) };
            for nb in 0..NB {
                // SAFETY: as above, the block lies inside oh.
                let row: &[f32; 16] = unsafe { &*(oh.as_ptr().add(r * oh_rs + a * stride + b0 + nb * 16) as *const [f32; 16]) };
                for l in 0..16 {
                    acc[r][nb][l] = I::madd(cv, row[l], acc[r][nb][l]);
                }
            }
        }
        for nb in 0..NB {
            s[r * s_rs + b0 + nb * 16..r * s_rs + b0 + nb * 16 + 16].copy_from_slice(&acc[r][nb]);
        }
    }
}

/// [`block_scores`] over all `w / 16` column blocks (at most 3 per pass).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn group_scores<I: Isa, const DH: usize, const R: usize>(
    q: &[f32],
    q_rs: usize,
    kt: &[f32],
    stride: usize,
    w: usize,
    cf: &[f32],
    ncf: usize,
    cf_rs: usize,
    oh: &[f32],
    oh_rs: usize,
    s: &mut [f32],
    s_rs: usize,
) {
    // R x NB accumulator blocks: 12 of the 32 AVX-512 registers; with 16 AVX2 registers (two per
    // block) more than one column block per pass spilled the accumulators to the stack.
    let max_nb = if I::AVX512 { 3 } else { 1 };
    let mut b0 = 0;
    while b0 < w {
        match ((w - b0) / 16).min(max_nb) {
            1 => block_scores::<I, DH, R, 1>(q, q_rs, kt, stride, b0, cf, ncf, cf_rs, oh, oh_rs, s, s_rs),
            2 => block_scores::<I, DH, R, 2>(q, q_rs, kt, stride, b0, cf, ncf, cf_rs, oh, oh_rs, s, s_rs),
            _ => block_scores::<I, DH, R, 3>(q, q_rs, kt, stride, b0, cf, ncf, cf_rs, oh, oh_rs, s, s_rs),
        }
        b0 += (16 * max_nb).min(w - b0);
    }
}

/// `out[r out_rs ..][..DH] = Σ_{k < n} w[r w_rs + k w_cs] v[k rs ..][..DH]` for `R` rows at once (the
/// value loads shared by the rows, the sums in registers). `w_cs = 1` reads weight rows, `w_rs = 1` weight
/// columns (a transposed product).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn block_weighted<I: Isa, const DH: usize, const R: usize>(w: &[f32], w_rs: usize, w_cs: usize, n: usize, v: &[f32], rs: usize, out: &mut [f32], out_rs: usize) {
    assert!(DH > 0 && (R - 1) * out_rs + DH <= out.len());
    assert!(n == 0 || ((R - 1) * w_rs + (n - 1) * w_cs < w.len() && (n - 1) * rs + DH <= v.len()));
    let mut acc = [[0f32; DH]; R];
    // Heads of one vector or less give only R accumulator chains, too few to hide the FMA latency: sum
    // the even and the odd keys apart then (not wider heads: with AVX2, twice 16 lanes x R rows spilled).
    let mut odd = [[0f32; DH]; R];
    let mut k = 0;
    if DH <= if I::AVX512 { 16 } else { 8 } {
        while k + 2 <= n {
            // SAFETY: k + 1 < n, so both rows lie inside v (asserted above).
            let (v0, v1): (&[f32; DH], &[f32; DH]) = unsafe { (&*(v.as_ptr().add(k * rs) as *const [f32; DH]), &*(v.as_ptr().add((k + 1) * rs) as *const [f32; DH])) };
            for r in 0..R {
                // SAFETY: r < R, k + 1 < n (asserted above).
                let (w0, w1) = unsafe { (*w.get_unchecked(r * w_rs + k * w_cs), *w.get_unchecked(r * w_rs + (k + 1) * w_cs)) };
                for c in 0..DH {
                    acc[r][c] = I::madd(w0, v0[c], acc[r][c]);
                    odd[r][c] = I::madd(w1, v1[c], odd[r][c]);
                }
            }
            k += 2;
        }
    }
    while k < n {
        // SAFETY: k < n, so the row lies inside v (asserted above).
        let vr: &[f32; DH] = unsafe { &*(v.as_ptr().add(k * rs) as *const [f32; DH]) };
        for r in 0..R {
            // SAFETY: r < R, k < n (asserted above).
            let wk = unsafe { *w.get_unchecked(r * w_rs + k * w_cs) };
            for c in 0..DH {
                acc[r][c] = I::madd(wk, vr[c], acc[r][c]);
            }
        }
        k += 1;
    }
    for r in 0..R {
        for c in 0..DH {
            acc[r][c] += odd[r][c];
        }
        out[r * out_rs..r * out_rs + DH].copy_from_slice(&acc[r]);
    }
}

/// `y[..dh] += a x[..dh]`.
#[inline(always)]
fn axpy_dh<I: Isa, const DH: usize>(dh: usize, y: &mut [f32], a: f32, x: &[f32]) {
    let dh = if DH == 0 { dh } else { DH };
    let (y, x) = (&mut y[..dh], &x[..dh]);
    for (y, &x) in y.iter_mut().zip(x) {
        *y = I::madd(a, x, *y);
    }
}

#[inline(always)]
fn dot_dh<I: Isa, const DH: usize>(dh: usize, a: &[f32], b: &[f32]) -> f32 {
    let dh = if DH == 0 { dh } else { DH };
    kernels::dot_lanes::<I>(&a[..dh], &b[..dh])
}

/// Softmax of `row[..valid]` (after `row *= scale`) over a row whose length is a multiple of 16; the
/// entries from `valid` on become 0. Every step runs on whole 16-lane blocks; only the block that
/// straddles `valid` is masked, the scale rides in the exponent's multiply-add (`exp(s x - s max x)`,
/// `s > 0`), and blocks past `valid` are zeroed without an exponential.
#[inline(always)]
fn softmax_masked<I: Isa>(row: &mut [f32], valid: usize, scale: f32) {
    // each block through a local copy: written in place, LLVM assembled these loops lane by lane
    let (full, tail) = (valid / 16, (valid % 16) as u32);
    let used = full + (tail > 0) as usize;
    let (head, rest) = row.split_at_mut(16 * full);
    let mut mx = [f32::NEG_INFINITY; 16];
    for blk in head.chunks_exact(16) {
        let v: &[f32; 16] = blk.try_into().unwrap();
        for l in 0..16 {
            mx[l] = if v[l] > mx[l] { v[l] } else { mx[l] };
        }
    }
    if tail > 0 {
        let v: &[f32; 16] = rest[..16].try_into().unwrap();
        for l in 0..16 {
            let x = if (l as u32) < tail { v[l] } else { f32::NEG_INFINITY };
            mx[l] = if x > mx[l] { x } else { mx[l] };
        }
    }
    let neg_m = -kernels::hmax16::<I>(&mx) * scale;
    let mut sm = [0f32; 16];
    for blk in head.chunks_exact_mut(16) {
        let blk: &mut [f32; 16] = blk.try_into().unwrap();
        let mut v = *blk;
        for l in 0..16 {
            v[l] = kernels::exp_with::<I>(I::madd(v[l], scale, neg_m));
            sm[l] += v[l];
        }
        *blk = v;
    }
    if tail > 0 {
        let blk: &mut [f32; 16] = (&mut rest[..16]).try_into().unwrap();
        let mut v = *blk;
        for l in 0..16 {
            v[l] = if (l as u32) < tail { kernels::exp_with::<I>(I::madd(v[l], scale, neg_m)) } else { 0.0 };
            sm[l] += v[l];
        }
        *blk = v;
    }
    row[16 * used..].fill(0.0);
    let inv = 1.0 / kernels::hsum16::<I>(&sm);
    for blk in row[..16 * used].chunks_exact_mut(16) {
        let blk: &mut [f32; 16] = blk.try_into().unwrap();
        let mut v = *blk;
        for x in &mut v {
            *x *= inv;
        }
        *blk = v;
    }
}

/// `dp = p (dp - Σ p dp) scale` over a row whose length is a multiple of 16.
#[inline(always)]
fn softmax_backward_row<I: Isa>(p: &[f32], dp: &mut [f32], scale: f32) {
    let mut acc = [0f32; 16];
    for (pb, db) in p.chunks_exact(16).zip(dp.chunks_exact(16)) {
        for l in 0..16 {
            acc[l] = I::madd(pb[l], db[l], acc[l]);
        }
    }
    let dot = kernels::hsum16::<I>(&acc);
    // through a local block: written in place, LLVM kept this loop scalar
    for (pb, db) in p.chunks_exact(16).zip(dp.chunks_exact_mut(16)) {
        let (pb, db): (&[f32; 16], &mut [f32; 16]) = (pb.try_into().unwrap(), db.try_into().unwrap());
        let mut x = *db;
        for l in 0..16 {
            x[l] = pb[l] * (x[l] - dot) * scale;
        }
        *db = x;
    }
}

/// `x *= m` and `y = p * m` over whole 16-lane blocks.
#[inline(always)]
fn mask_mul(m: &[f32], x: &mut [f32]) {
    for (mb, xb) in m.chunks_exact(16).zip(x.chunks_exact_mut(16)) {
        let (mb, xb): (&[f32; 16], &mut [f32; 16]) = (mb.try_into().unwrap(), xb.try_into().unwrap());
        let mut v = *xb;
        for l in 0..16 {
            v[l] *= mb[l];
        }
        *xb = v;
    }
}

/// The mask row (`scale` or 0) of one dropout row; column `c` has counter `col(c)`.
#[inline(always)]
fn mask_row(m: &mut [f32], drop: &AttnDrop, rk: u32, col: impl Fn(usize) -> u32) {
    for (c, v) in m.iter_mut().enumerate() {
        *v = if kernels::keep(rk, col(c), drop.threshold) { drop.scale } else { 0.0 };
    }
}

/// Gather columns `[off, off + dh)` of `n` rows of width `rs` into a transposed `(dh, stride)` block,
/// zero beyond `n`. The AVX2 variants transpose 8 x 8 blocks in registers: element by element, the
/// strided stores took 13-16 % of the attention cores on an AVX2 CPU.
#[inline(always)]
fn gather_t<I: Isa>(dh: usize, src: &[f32], rs: usize, off: usize, n: usize, stride: usize, dst: &mut [f32]) {
    for c in 0..dh {
        for v in &mut dst[c * stride + n..(c + 1) * stride] {
            *v = 0.0;
        }
    }
    let mut r0 = 0;
    #[cfg(target_arch = "x86_64")]
    if I::AVX2 && dh.is_multiple_of(8) && n >= 8 {
        assert!((n - 1) * rs + off + dh <= src.len() && dh * stride <= dst.len() && n <= stride);
        while r0 + 8 <= n {
            for c0 in (0..dh).step_by(8) {
                // SAFETY: rows r0..r0+8 hold columns off+c0..off+c0+8 and the block's destination rows
                // c0..c0+8 hold columns r0..r0+8 (both checked by the assertion above); the variant
                // with `I::AVX2` runs only on a CPU with AVX2.
                unsafe { kernels::transpose8x8(src.as_ptr().add(r0 * rs + off + c0), rs, dst.as_mut_ptr().add(c0 * stride + r0), stride) };
            }
            r0 += 8;
        }
    }
    for r in r0..n {
        let row = &src[r * rs + off..r * rs + off + dh];
        for (c, &v) in row.iter().enumerate() {
            dst[c * stride + r] = v;
        }
    }
}

/// Rows of the one-hot topology table per query joint: `na` code rows (distance codes, then relation
/// codes) and one padding row.
pub fn onehot_rows(a: &AttnDims) -> usize {
    a.na + 1
}

/// The coefficient that sends padding columns to `-inf` before the softmax.
const PAD_COEF: f32 = -1e30;

// ------------------------------------------------------------------------------------------------
// skeletal attention

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn spatial_fwd<I: Isa, const DH: usize>(
    a: &AttnDims,
    j: usize,
    qkv: &[f32],
    coef: &[f32],
    oh: &[f32],
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    p: &mut [f32],
    scratch: &mut [f32],
    o: &mut [f32],
) {
    let dh = a.dh;
    let jp = round16(j);
    let (kt, rest) = scratch.split_at_mut(dh * jp);
    for h in 0..a.heads {
        gather_t::<I>(dh, qkv, 3 * a.d, a.d + h * dh, j, jp, kt);
        let mut i = 0;
        while i < j {
            const { assert!(group_rows(DH) <= MAX_GROUP) };
            i += if DH > 0 && j - i >= group_rows(DH) {
                spatial_group::<I, DH, 4>(a, j, h, i, qkv, coef, oh, drop, coords, p, kt, rest, o)
            } else {
                spatial_row::<I, DH>(a, j, h, i, qkv, coef, oh, drop, coords, p, kt, rest, o)
            };
        }
    }
}

/// Most query rows one blocked group takes.
const MAX_GROUP: usize = 8;

/// Skeletal attention of query rows `i0 .. i0 + R` of head `h` (keys already gathered in `kt`); returns `R`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn spatial_group<I: Isa, const DH: usize, const R: usize>(
    a: &AttnDims,
    j: usize,
    h: usize,
    i0: usize,
    qkv: &[f32],
    coef: &[f32],
    oh: &[f32],
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    p: &mut [f32],
    kt: &[f32],
    m: &mut [f32],
    o: &mut [f32],
) -> usize {
    let (d, dh, na) = (a.d, a.dh, a.na);
    let scale = (dh as f32).powf(-0.5);
    let hna = a.heads * na;
    let jp = round16(j);
    let nr = onehot_rows(a);
    let mut cf = [0f32; 32 * MAX_GROUP];
    for r in 0..R {
        let i = i0 + r;
        cf[r * 32..r * 32 + na].copy_from_slice(&coef[i * hna + h * na..i * hna + (h + 1) * na]);
        cf[r * 32 + na] = PAD_COEF;
    }
    let rows = &mut p[(h * j + i0) * jp..(h * j + i0 + R) * jp];
    group_scores::<I, DH, R>(&qkv[i0 * 3 * d + h * dh..], 3 * d, kt, jp, jp, &cf, nr, 32, &oh[i0 * nr * jp..], nr * jp, rows, jp);
    for r in 0..R {
        softmax_masked::<I>(&mut rows[r * jp..(r + 1) * jp], j, scale);
    }
    let w: &[f32] = match drop {
        Some(dr) => {
            let m = &mut m[..R * jp];
            for r in 0..R {
                let mr = &mut m[r * jp..(r + 1) * jp];
                mask_row(mr, dr, row_key(dr.key, [coords[0], coords[1], h as u32, (i0 + r) as u32]), |c| c as u32);
                for (mv, &pv) in mr.iter_mut().zip(&rows[r * jp..(r + 1) * jp]) {
                    *mv *= pv;
                }
            }
            m
        }
        None => rows,
    };
    block_weighted::<I, DH, R>(w, jp, 1, j, &qkv[2 * d + h * dh..], 3 * d, &mut o[i0 * d + h * dh..], d);
    R
}

/// Skeletal attention of query row `i` alone (the rows a group does not fill); returns 1.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn spatial_row<I: Isa, const DH: usize>(
    a: &AttnDims,
    j: usize,
    h: usize,
    i: usize,
    qkv: &[f32],
    coef: &[f32],
    oh: &[f32],
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    p: &mut [f32],
    kt: &[f32],
    m: &mut [f32],
    o: &mut [f32],
) -> usize {
    let (d, dh, na) = (a.d, a.dh, a.na);
    let scale = (dh as f32).powf(-0.5);
    let hna = a.heads * na;
    let jp = round16(j);
    let nr = onehot_rows(a);
    let m = &mut m[..jp];
    let mut cf = [0f32; 32];
    cf[na] = PAD_COEF;
    cf[..na].copy_from_slice(&coef[i * hna + h * na..i * hna + (h + 1) * na]);
    let row = &mut p[(h * j + i) * jp..(h * j + i + 1) * jp];
    row_scores::<I, DH>(dh, &qkv[i * 3 * d + h * dh..], kt, jp, &cf[..nr], &oh[i * nr * jp..(i + 1) * nr * jp], row);
    softmax_masked::<I>(row, j, scale);
    let w: &[f32] = match drop {
        Some(dr) => {
            mask_row(m, dr, row_key(dr.key, [coords[0], coords[1], h as u32, i as u32]), |c| c as u32);
            for (mv, &pv) in m.iter_mut().zip(row.iter()) {
                *mv *= pv;
            }
            &m[..j]
        }
        None => &row[..j],
    };
    weighted_rows::<I, DH>(dh, w, &qkv[2 * d + h * dh..], 3 * d, &mut o[i * d + h * dh..]);
    1
}

/// Backward of the skeletal core: with a known head width, [`dense_bwd_head`] per head over the whole
/// frame (its softmax rows are dense already), else row by row.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn spatial_bwd<I: Isa, const DH: usize>(
    a: &AttnDims,
    j: usize,
    qkv: &[f32],
    p: &[f32],
    oh: &[f32],
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    dout: &[f32],
    scratch: &mut [f32],
    dqkv: &mut [f32],
    dcoef: &mut [f32],
) {
    if DH == 0 {
        return spatial_bwd_rows::<I, DH>(a, j, qkv, p, oh, drop, coords, dout, scratch, dqkv, dcoef);
    }
    let (dh, na) = (a.dh, a.na);
    let jp = round16(j);
    let nr = onehot_rows(a);
    let (mut bufs, _) = DenseBufs::split(scratch, dh, j, jp);
    for h in 0..a.heads {
        let topo = Topology { oh, nr, dcoef: &mut *dcoef, stride: a.heads * na, off: h * na, na };
        dense_bwd_head::<I, DH>(a, j, h, qkv, &p[h * j * jp..(h + 1) * j * jp], drop, coords, dout, bufs.reborrow(), dqkv, Some(topo));
    }
}

/// Scratch of [`dense_bwd_head`]: `V^T` of the head, `dS`, `P'` (rows of `np` columns) and a mask row.
struct DenseBufs<'a> {
    vt: &'a mut [f32],
    ds: &'a mut [f32],
    pd: &'a mut [f32],
    m: &'a mut [f32],
}

impl<'a> DenseBufs<'a> {
    /// Cut the buffers for `n` rows of `np` columns from the front of `scratch`; returns the rest too.
    fn split(scratch: &'a mut [f32], dh: usize, n: usize, np: usize) -> (Self, &'a mut [f32]) {
        let (vt, rest) = scratch.split_at_mut(dh * np);
        let (ds, rest) = rest.split_at_mut(n * np);
        let (pd, rest) = rest.split_at_mut(n * np);
        let (m, rest) = rest.split_at_mut(np);
        (DenseBufs { vt, ds, pd, m }, rest)
    }

    fn len(dh: usize, n: usize, np: usize) -> usize {
        dh * np + 2 * n * np + np
    }

    fn reborrow(&mut self) -> DenseBufs<'_> {
        DenseBufs { vt: &mut *self.vt, ds: &mut *self.ds, pd: &mut *self.pd, m: &mut *self.m }
    }
}

/// The skeletal core's topology coefficients: per query row `i`, the one-hot rows `oh[i nr ..]` and the
/// gradient slots `dcoef[i stride + off ..][..na]`.
struct Topology<'a> {
    oh: &'a [f32],
    nr: usize,
    dcoef: &'a mut [f32],
    stride: usize,
    off: usize,
    na: usize,
}

/// Backward of head `h` of an attention of `n` query rows over the same `n` key rows (`qkv: (n, 3D)`),
/// from its softmax weights `p` stored densely (`n` rows of `round16(n)` columns, zero where a row sees
/// no key): `dP' = dO V^T`, `dS = softmax'(dP)`, `dQ = dS K`, `dK = dS^T Q`, `dV = P'^T dO` (`P'` the
/// weights after dropout, whose mask counter is the key's index), each as [`block_scores`] /
/// [`block_weighted`] over groups of rows; with `topo`, also the topology coefficients' gradient.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn dense_bwd_head<I: Isa, const DH: usize>(
    a: &AttnDims,
    n: usize,
    h: usize,
    qkv: &[f32],
    p: &[f32],
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    dout: &[f32],
    bufs: DenseBufs,
    dqkv: &mut [f32],
    mut topo: Option<Topology>,
) {
    let (d, dh) = (a.d, a.dh);
    let scale = (dh as f32).powf(-0.5);
    let np = round16(n);
    const R: usize = 4;
    let DenseBufs { vt, ds, pd, m } = bufs;
    let (qo, ko, vo) = (h * dh, d + h * dh, 2 * d + h * dh);
    gather_t::<I>(dh, qkv, 3 * d, vo, n, np, vt);
    // dP' = dO V^T, all rows
    let mut i = 0;
    while i < n {
        if n - i >= R {
            group_scores::<I, DH, R>(&dout[i * d + qo..], d, vt, np, np, &[], 0, 0, &[], 0, &mut ds[i * np..], np);
            i += R;
        } else {
            group_scores::<I, DH, 1>(&dout[i * d + qo..], d, vt, np, np, &[], 0, 0, &[], 0, &mut ds[i * np..], np);
            i += 1;
        }
    }
    for i in 0..n {
        let pr = &p[i * np..(i + 1) * np];
        let (dr, pdr) = (&mut ds[i * np..(i + 1) * np], &mut pd[i * np..(i + 1) * np]);
        pdr.copy_from_slice(pr);
        if let Some(dq) = drop {
            mask_row(m, dq, row_key(dq.key, [coords[0], coords[1], h as u32, i as u32]), |c| c as u32);
            mask_mul(m, pdr);
            mask_mul(m, dr);
        }
        // dS = P (dP - Σ P dP) / sqrt(dh); P = 0 where the row sees no key
        softmax_backward_row::<I>(pr, dr, scale);
        // topology coefficients: dC[a] = Σ_k dS_k onehot[a][k]
        if let Some(t) = topo.as_mut() {
            let ohi = &t.oh[i * t.nr * np..(i + 1) * t.nr * np];
            let ci = &mut t.dcoef[i * t.stride + t.off..i * t.stride + t.off + t.na];
            for (a_, cv) in ci.iter_mut().enumerate() {
                *cv = kernels::dot_lanes::<I>(dr, &ohi[a_ * np..(a_ + 1) * np]);
            }
        }
    }
    // dQ = dS K ; dK = dS^T Q ; dV = P'^T dO
    let mut i = 0;
    while i < n {
        if n - i >= R {
            block_weighted::<I, DH, R>(&ds[i * np..], np, 1, n, &qkv[ko..], 3 * d, &mut dqkv[i * 3 * d + qo..], 3 * d);
            block_weighted::<I, DH, R>(&ds[i..], 1, np, n, &qkv[qo..], 3 * d, &mut dqkv[i * 3 * d + ko..], 3 * d);
            block_weighted::<I, DH, R>(&pd[i..], 1, np, n, &dout[qo..], d, &mut dqkv[i * 3 * d + vo..], 3 * d);
            i += R;
        } else {
            block_weighted::<I, DH, 1>(&ds[i * np..], np, 1, n, &qkv[ko..], 3 * d, &mut dqkv[i * 3 * d + qo..], 3 * d);
            block_weighted::<I, DH, 1>(&ds[i..], 1, np, n, &qkv[qo..], 3 * d, &mut dqkv[i * 3 * d + ko..], 3 * d);
            block_weighted::<I, DH, 1>(&pd[i..], 1, np, n, &dout[qo..], d, &mut dqkv[i * 3 * d + vo..], 3 * d);
            i += 1;
        }
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn spatial_bwd_rows<I: Isa, const DH: usize>(
    a: &AttnDims,
    j: usize,
    qkv: &[f32],
    p: &[f32],
    oh: &[f32],
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    dout: &[f32],
    scratch: &mut [f32],
    dqkv: &mut [f32],
    dcoef: &mut [f32],
) {
    let (d, dh, na) = (a.d, a.dh, a.na);
    let scale = (dh as f32).powf(-0.5);
    let hna = a.heads * na;
    let jp = round16(j);
    let nr = onehot_rows(a);
    let (vt, rest) = scratch.split_at_mut(dh * jp);
    let (dr, rest) = rest.split_at_mut(jp);
    let (pd, rest) = rest.split_at_mut(jp);
    let (m, rest) = rest.split_at_mut(jp);
    let (dk, rest) = rest.split_at_mut(j * dh);
    let dv = &mut rest[..j * dh];
    for h in 0..a.heads {
        gather_t::<I>(dh, qkv, 3 * d, 2 * d + h * dh, j, jp, vt);
        dk.fill(0.0);
        dv.fill(0.0);
        for i in 0..j {
            let pr = &p[(h * j + i) * jp..(h * j + i + 1) * jp];
            let doi = &dout[i * d + h * dh..i * d + (h + 1) * dh];
            // dP' = dO V^T
            row_scores::<I, DH>(dh, doi, vt, jp, &[], &[], dr);
            match drop {
                Some(dq) => {
                    mask_row(m, dq, row_key(dq.key, [coords[0], coords[1], h as u32, i as u32]), |c| c as u32);
                    pd.copy_from_slice(pr);
                    mask_mul(m, pd);
                    mask_mul(m, dr);
                }
                None => pd.copy_from_slice(pr),
            }
            // dS = P (dP - Σ P dP) / sqrt(dh); the padding has P = 0
            softmax_backward_row::<I>(pr, dr, scale);
            // topology coefficients: dC[a] = Σ_k dS_k onehot[a][k]
            let ohi = &oh[i * nr * jp..(i + 1) * nr * jp];
            let ci = &mut dcoef[i * hna + h * na..i * hna + (h + 1) * na];
            for (a_, cv) in ci.iter_mut().enumerate() {
                *cv = kernels::dot_lanes::<I>(dr, &ohi[a_ * jp..(a_ + 1) * jp]);
            }
            // dQ_i = Σ_k dS_ik K_k ; dK_k += dS_ik Q_i ; dV_k += P'_ik dO_i
            weighted_rows::<I, DH>(dh, &dr[..j], &qkv[d + h * dh..], 3 * d, &mut dqkv[i * 3 * d + h * dh..]);
            let qi = &qkv[i * 3 * d + h * dh..i * 3 * d + (h + 1) * dh];
            for k in 0..j {
                axpy_dh::<I, DH>(dh, &mut dk[k * dh..], dr[k], qi);
                axpy_dh::<I, DH>(dh, &mut dv[k * dh..], pd[k], doi);
            }
        }
        for k in 0..j {
            dqkv[k * 3 * d + d + h * dh..k * 3 * d + d + (h + 1) * dh].copy_from_slice(&dk[k * dh..(k + 1) * dh]);
            dqkv[k * 3 * d + 2 * d + h * dh..k * 3 * d + 2 * d + (h + 1) * dh].copy_from_slice(&dv[k * dh..(k + 1) * dh]);
        }
    }
}

multiversion! {
    /// Skeletal attention forward for one frame of one sample (`j` joints, rows contiguous).
    /// `qkv: (j, 3D)`, `coef: (j, H * na)`, `oh`: the sample's one-hot topology table
    /// (`j x (na + 1) x jp`, `jp = round16(j)`); writes `p: (H, j, jp)` (softmax, before dropout; 0 in
    /// the padding) and `o: (j, D)`. `coords = [b, t]` address the dropout masks.
    pub fn spatial_forward(a: &AttnDims, j: usize, qkv: &[f32], coef: &[f32], oh: &[f32], drop: Option<&AttnDrop>, coords: [u32; 2], p: &mut [f32], scratch: &mut [f32], o: &mut [f32]) {
        match a.dh {
            8 => spatial_fwd::<Isa, 8>(a, j, qkv, coef, oh, drop, coords, p, scratch, o),
            16 => spatial_fwd::<Isa, 16>(a, j, qkv, coef, oh, drop, coords, p, scratch, o),
            32 => spatial_fwd::<Isa, 32>(a, j, qkv, coef, oh, drop, coords, p, scratch, o),
            64 => spatial_fwd::<Isa, 64>(a, j, qkv, coef, oh, drop, coords, p, scratch, o),
            _ => spatial_fwd::<Isa, 0>(a, j, qkv, coef, oh, drop, coords, p, scratch, o),
        }
    }
}

multiversion! {
    /// Backward of [`spatial_forward`]: from `dout: (j, D)` write `dqkv: (j, 3D)` and `dcoef: (j, H * na)`.
    pub fn spatial_backward(a: &AttnDims, j: usize, qkv: &[f32], p: &[f32], oh: &[f32], drop: Option<&AttnDrop>, coords: [u32; 2], dout: &[f32], scratch: &mut [f32], dqkv: &mut [f32], dcoef: &mut [f32]) {
        match a.dh {
            8 => spatial_bwd::<Isa, 8>(a, j, qkv, p, oh, drop, coords, dout, scratch, dqkv, dcoef),
            16 => spatial_bwd::<Isa, 16>(a, j, qkv, p, oh, drop, coords, dout, scratch, dqkv, dcoef),
            32 => spatial_bwd::<Isa, 32>(a, j, qkv, p, oh, drop, coords, dout, scratch, dqkv, dcoef),
            64 => spatial_bwd::<Isa, 64>(a, j, qkv, p, oh, drop, coords, dout, scratch, dqkv, dcoef),
            _ => spatial_bwd::<Isa, 0>(a, j, qkv, p, oh, drop, coords, dout, scratch, dqkv, dcoef),
        }
    }
}

// ------------------------------------------------------------------------------------------------
// temporal attention

/// Width of a stored temporal softmax row: token 0, then the band, rounded up to 16.
#[inline(always)]
fn row_width(a: &AttnDims) -> usize {
    round16(1 + a.band())
}

/// The slice of head `h`'s relative biases (`band` per head, offsets `-half ..= half + 1`) that query `i`'s
/// band columns, starting at token `lo`, take.
#[inline(always)]
fn relative_slots(a: &AttnDims, h: usize, i: usize, lo: usize, n: usize) -> std::ops::Range<usize> {
    let s = h * a.band() + lo + a.half - i;
    s..s + n
}

/// Add the relative biases (unscaled: `β sqrt(dh)`) to query `i`'s band scores.
#[inline(always)]
fn add_relative(row: &mut [f32], rel: Option<&[f32]>, a: &AttnDims, h: usize, i: usize, lo: usize) {
    if let Some(rb) = rel {
        let slots = relative_slots(a, h, i, lo, row.len());
        for (v, &b) in row.iter_mut().zip(&rb[slots]) {
            *v += b;
        }
    }
}

/// Accumulate the band's score gradients into the relative biases' gradient.
#[inline(always)]
fn add_relative_grad(ds: &[f32], drel: &mut Option<&mut [f32]>, a: &AttnDims, h: usize, i: usize, lo: usize) {
    if let Some(g) = drel {
        for (gv, &v) in g[relative_slots(a, h, i, lo, ds.len())].iter_mut().zip(ds) {
            *gv += v;
        }
    }
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn temporal_fwd<I: Isa, const DH: usize>(
    a: &AttnDims,
    t: usize,
    qkv: &[f32],
    qs: usize,
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    rel: Option<&[f32]>,
    p: &mut [f32],
    scratch: &mut [f32],
    o: &mut [f32],
) {
    let (d, dh) = (a.d, a.dh);
    let rw = row_width(a);
    let ts = t + rw;
    let (kt, rest) = scratch.split_at_mut(dh * ts);
    const R: usize = 4;
    for h in 0..a.heads {
        gather_t::<I>(dh, qkv, qs, d + h * dh, t, ts, kt);
        let mut i = 0;
        while i < t {
            // a group scores the union of its rows' bands (one key block shared by the rows)
            let union = (i + R <= t).then(|| (band_of(i, a.half, t).0, band_of(i + R - 1, a.half, t).1));
            match union {
                Some((lo, hi)) if DH > 0 && round16(hi - lo) <= rw => {
                    temporal_group::<I, DH, R>(a, t, h, i, (lo, hi), qkv, qs, drop, coords, rel, p, kt, rest, o);
                    i += R;
                }
                _ => {
                    temporal_row::<I, DH>(a, t, h, i, qkv, qs, drop, coords, rel, p, kt, rest, o);
                    i += 1;
                }
            }
        }
    }
}

/// Temporal attention of query rows `i0 .. i0 + R` of head `h`, whose bands lie in `union`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn temporal_group<I: Isa, const DH: usize, const R: usize>(
    a: &AttnDims,
    t: usize,
    h: usize,
    i0: usize,
    union: (usize, usize),
    qkv: &[f32],
    qs: usize,
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    rel: Option<&[f32]>,
    p: &mut [f32],
    kt: &[f32],
    scratch: &mut [f32],
    o: &mut [f32],
) {
    let (d, dh) = (a.d, a.dh);
    let scale = (dh as f32).powf(-0.5);
    let rw = row_width(a);
    let ts = t + rw;
    let (ko, vo) = (d + h * dh, 2 * d + h * dh);
    let (lo_u, hi_u) = union;
    let nu = hi_u - lo_u;
    let (su, rest) = scratch.split_at_mut(R * rw);
    let (wb, rest) = rest.split_at_mut(R * rw);
    let m = &mut rest[..R * rw];
    group_scores::<I, DH, R>(&qkv[i0 * qs + h * dh..], qs, &kt[lo_u..], ts, round16(nu), &[], 0, 0, &[], 0, su, rw);
    for r in 0..R {
        let i = i0 + r;
        let (lo, hi) = band_of(i, a.half, t);
        let n = hi - lo;
        let row = &mut p[(h * t + i) * rw..(h * t + i + 1) * rw];
        row[0] = dot_dh::<I, DH>(dh, &qkv[i * qs + h * dh..], &qkv[ko..]);
        row[1..1 + n].copy_from_slice(&su[r * rw + lo - lo_u..r * rw + lo - lo_u + n]);
        add_relative(&mut row[1..1 + n], rel, a, h, i, lo);
        softmax_masked::<I>(row, 1 + n, scale);
        let w: &[f32] = match drop {
            Some(dr) => {
                let mr = &mut m[r * rw..r * rw + 1 + n];
                mask_row(mr, dr, row_key(dr.key, [coords[0], coords[1], h as u32, i as u32]), |c| if c == 0 { 0 } else { (lo + c - 1) as u32 });
                for (mv, &pv) in mr.iter_mut().zip(row.iter()) {
                    *mv *= pv;
                }
                mr
            }
            None => &row[..1 + n],
        };
        // the row's band weights at their place in the union, zero elsewhere; token 0's weight aside
        let wr = &mut wb[r * rw..r * rw + nu];
        wr.fill(0.0);
        wr[lo - lo_u..lo - lo_u + n].copy_from_slice(&w[1..1 + n]);
        su[r * rw] = w[0];
    }
    block_weighted::<I, DH, R>(wb, rw, 1, nu, &qkv[lo_u * qs + vo..], qs, &mut o[i0 * d + h * dh..], d);
    for r in 0..R {
        let i = i0 + r;
        axpy_dh::<I, DH>(dh, &mut o[i * d + h * dh..], su[r * rw], &qkv[vo..]);
    }
}

/// Temporal attention of query row `i` alone.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn temporal_row<I: Isa, const DH: usize>(
    a: &AttnDims,
    t: usize,
    h: usize,
    i: usize,
    qkv: &[f32],
    qs: usize,
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    rel: Option<&[f32]>,
    p: &mut [f32],
    kt: &[f32],
    scratch: &mut [f32],
    o: &mut [f32],
) {
    let (d, dh) = (a.d, a.dh);
    let scale = (dh as f32).powf(-0.5);
    let rw = row_width(a);
    let wb = rw - 16; // band columns scored (a multiple of 16, at least the band)
    let ts = t + rw;
    let (s, rest) = scratch.split_at_mut(rw);
    let m = &mut rest[..rw];
    let mut acc = [0f32; MAX_HEAD_DIM];
    let (ko, vo) = (d + h * dh, 2 * d + h * dh);
    let (lo, hi) = band_of(i, a.half, t);
    let n = hi - lo;
    let q = &qkv[i * qs + h * dh..i * qs + (h + 1) * dh];
    let bandw = if wb >= a.band() { wb } else { rw };
    row_scores::<I, DH>(dh, q, &kt[lo..], ts, &[], &[], &mut s[..bandw]);
    let row = &mut p[(h * t + i) * rw..(h * t + i + 1) * rw];
    row[0] = dot_dh::<I, DH>(dh, q, &qkv[ko..]);
    row[1..1 + n].copy_from_slice(&s[..n]);
    add_relative(&mut row[1..1 + n], rel, a, h, i, lo);
    softmax_masked::<I>(row, 1 + n, scale);
    let w: &[f32] = match drop {
        Some(dr) => {
            mask_row(&mut m[..1 + n], dr, row_key(dr.key, [coords[0], coords[1], h as u32, i as u32]), |c| if c == 0 { 0 } else { (lo + c - 1) as u32 });
            for (mv, &pv) in m[..1 + n].iter_mut().zip(row.iter()) {
                *mv *= pv;
            }
            &m[..1 + n]
        }
        None => &row[..1 + n],
    };
    weighted_rows::<I, DH>(dh, &w[1..], &qkv[lo * qs + vo..], qs, &mut acc);
    axpy_dh::<I, DH>(dh, &mut acc, w[0], &qkv[vo..]);
    o[i * d + h * dh..i * d + (h + 1) * dh].copy_from_slice(&acc[..dh]);
}

#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn temporal_bwd<I: Isa, const DH: usize>(
    a: &AttnDims,
    t: usize,
    qkv: &[f32],
    p: &[f32],
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    dout: &[f32],
    scratch: &mut [f32],
    dqkv: &mut [f32],
    mut drel: Option<&mut [f32]>,
) {
    let (d, dh) = (a.d, a.dh);
    let scale = (dh as f32).powf(-0.5);
    let rw = row_width(a);
    if DH > 0 && t <= DENSE_TOKENS {
        return temporal_bwd_dense::<I, DH>(a, t, qkv, p, drop, coords, dout, scratch, dqkv, drel);
    }
    let wb = rw - 16;
    let ts = t + rw;
    dqkv[..t * 3 * d].fill(0.0);
    let (vt, rest) = scratch.split_at_mut(dh * ts);
    let (s, rest) = rest.split_at_mut(rw);
    let (dp, rest) = rest.split_at_mut(rw);
    let (pd, rest) = rest.split_at_mut(rw);
    let m = &mut rest[..rw];
    let mut acc = [0f32; MAX_HEAD_DIM];
    for h in 0..a.heads {
        gather_t::<I>(dh, qkv, 3 * d, 2 * d + h * dh, t, ts, vt);
        let (qo, ko, vo) = (h * dh, d + h * dh, 2 * d + h * dh);
        for i in 0..t {
            let (lo, hi) = band_of(i, a.half, t);
            let n = hi - lo;
            let row = &p[(h * t + i) * rw..(h * t + i + 1) * rw];
            let doi = &dout[i * d + h * dh..i * d + (h + 1) * dh];
            // dP' = dO [v0 | V_band]^T
            let bandw = if wb >= a.band() { wb } else { rw };
            row_scores::<I, DH>(dh, doi, &vt[lo..], ts, &[], &[], &mut s[..bandw]);
            dp[0] = dot_dh::<I, DH>(dh, doi, &qkv[vo..]);
            dp[1..1 + n].copy_from_slice(&s[..n]);
            for v in &mut dp[1 + n..] {
                *v = 0.0;
            }
            match drop {
                Some(dr) => {
                    for v in m.iter_mut() {
                        *v = 0.0;
                    }
                    mask_row(&mut m[..1 + n], dr, row_key(dr.key, [coords[0], coords[1], h as u32, i as u32]), |c| if c == 0 { 0 } else { (lo + c - 1) as u32 });
                    pd.copy_from_slice(row);
                    mask_mul(m, pd);
                    mask_mul(m, dp);
                }
                None => pd.copy_from_slice(row),
            }
            softmax_backward_row::<I>(row, dp, scale);
            add_relative_grad(&dp[1..1 + n], &mut drel, a, h, i, lo);
            // dq_i = dS [k0 | K_band] ; dK += dS^T q_i ; dV += P'^T dO_i
            weighted_rows::<I, DH>(dh, &dp[1..1 + n], &qkv[lo * 3 * d + ko..], 3 * d, &mut acc);
            axpy_dh::<I, DH>(dh, &mut acc, dp[0], &qkv[ko..]);
            kernels::add_to(&mut dqkv[i * 3 * d + qo..i * 3 * d + qo + dh], &acc[..dh]);
            let qi: &[f32] = &qkv[i * 3 * d + qo..i * 3 * d + qo + dh];
            axpy_dh::<I, DH>(dh, &mut dqkv[ko..], dp[0], qi);
            axpy_dh::<I, DH>(dh, &mut dqkv[vo..], pd[0], doi);
            for k in 0..n {
                let r = (lo + k) * 3 * d;
                axpy_dh::<I, DH>(dh, &mut dqkv[r + ko..], dp[1 + k], qi);
                axpy_dh::<I, DH>(dh, &mut dqkv[r + vo..], pd[1 + k], doi);
            }
        }
    }
}

/// Longest sequence whose temporal backward runs on dense `t x round16(t)` weight rows (the training crops,
/// 40 frames + the rest-pose token): a few more products than the band alone, all of them blocked.
const DENSE_TOKENS: usize = 64;

/// [`temporal_bwd`] through [`dense_bwd_head`]: each head's band rows unpacked into dense rows (token 0
/// in column 0, the band at its tokens, zeros elsewhere), whose dropout counters are then the key
/// indices the band rows use.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn temporal_bwd_dense<I: Isa, const DH: usize>(
    a: &AttnDims,
    t: usize,
    qkv: &[f32],
    p: &[f32],
    drop: Option<&AttnDrop>,
    coords: [u32; 2],
    dout: &[f32],
    scratch: &mut [f32],
    dqkv: &mut [f32],
    mut drel: Option<&mut [f32]>,
) {
    let rw = row_width(a);
    let tp = round16(t);
    let (dense, rest) = scratch.split_at_mut(t * tp);
    let (mut bufs, _) = DenseBufs::split(rest, a.dh, t, tp);
    for h in 0..a.heads {
        for i in 0..t {
            let (lo, hi) = band_of(i, a.half, t);
            let row = &p[(h * t + i) * rw..(h * t + i + 1) * rw];
            let dst = &mut dense[i * tp..(i + 1) * tp];
            dst.fill(0.0);
            dst[0] = row[0];
            dst[lo..hi].copy_from_slice(&row[1..1 + hi - lo]);
        }
        dense_bwd_head::<I, DH>(a, t, h, qkv, dense, drop, coords, dout, bufs.reborrow(), dqkv, None);
        if drel.is_some() {
            for i in 0..t {
                let (lo, hi) = band_of(i, a.half, t);
                add_relative_grad(&bufs.ds[i * tp + lo..i * tp + hi], &mut drel, a, h, i, lo);
            }
        }
    }
}

multiversion! {
    /// Temporal attention forward for one (sample, joint) sequence of `t` tokens: token `i`'s `[q | k | v]`
    /// (q not yet scaled) at `qkv[i qs ..][..3D]` (`qs = 3D` for contiguous rows; the batch's token rows
    /// of one joint are `joints * 3D` apart, read in place); writes `p` (`H * band_len` softmax entries)
    /// and `o: (t, D)`. `coords = [b, j]` address the dropout masks. `rel`: the relative biases `(H, band)`
    /// in units of the unscaled scores (`β sqrt(dh)`), when the model has them.
    pub fn temporal_forward(a: &AttnDims, t: usize, qkv: &[f32], qs: usize, drop: Option<&AttnDrop>, coords: [u32; 2], rel: Option<&[f32]>, p: &mut [f32], scratch: &mut [f32], o: &mut [f32]) {
        match a.dh {
            8 => temporal_fwd::<Isa, 8>(a, t, qkv, qs, drop, coords, rel, p, scratch, o),
            16 => temporal_fwd::<Isa, 16>(a, t, qkv, qs, drop, coords, rel, p, scratch, o),
            32 => temporal_fwd::<Isa, 32>(a, t, qkv, qs, drop, coords, rel, p, scratch, o),
            64 => temporal_fwd::<Isa, 64>(a, t, qkv, qs, drop, coords, rel, p, scratch, o),
            _ => temporal_fwd::<Isa, 0>(a, t, qkv, qs, drop, coords, rel, p, scratch, o),
        }
    }
}

multiversion! {
    /// Backward of [`temporal_forward`]: from `dout: (t, D)` write `dqkv: (t, 3D)` (gradient of the
    /// unscaled projections); with `drel`, add the gradient of the unscaled relative biases to it.
    pub fn temporal_backward(a: &AttnDims, t: usize, qkv: &[f32], p: &[f32], drop: Option<&AttnDrop>, coords: [u32; 2], dout: &[f32], scratch: &mut [f32], dqkv: &mut [f32], drel: Option<&mut [f32]>) {
        match a.dh {
            8 => temporal_bwd::<Isa, 8>(a, t, qkv, p, drop, coords, dout, scratch, dqkv, drel),
            16 => temporal_bwd::<Isa, 16>(a, t, qkv, p, drop, coords, dout, scratch, dqkv, drel),
            32 => temporal_bwd::<Isa, 32>(a, t, qkv, p, drop, coords, dout, scratch, dqkv, drel),
            64 => temporal_bwd::<Isa, 64>(a, t, qkv, p, drop, coords, dout, scratch, dqkv, drel),
            _ => temporal_bwd::<Isa, 0>(a, t, qkv, p, drop, coords, dout, scratch, dqkv, drel),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_band_is_the_window() {
        let half = 15;
        for t in [2usize, 3, 17, 41, 121] {
            for i in 0..t {
                let (lo, hi) = band_of(i, half, t);
                let mut want: Vec<usize> = (i.saturating_sub(half)..(i + half + 2).min(t)).collect();
                if !want.contains(&0) {
                    want.insert(0, 0);
                }
                let mut got = vec![0usize];
                got.extend(lo..hi);
                assert_eq!(got, want, "t {t} i {i}");
                assert!(hi - lo <= 2 * half + 2);
            }
        }
    }

    /// The band cores' relative-bias slots are the candle model's: offset `j - i + half` inside the band,
    /// each slot at most once per query, none for token 0 or outside the window.
    #[test]
    fn relative_slots_are_the_offsets() {
        use crate::model::layers::relative_bias_index;
        let half = 15;
        let a = AttnDims { d: 8, heads: 2, dh: 4, nd: 6, na: 12, half };
        for t in [2usize, 17, 41, 121] {
            for i in 0..t {
                let (lo, hi) = band_of(i, half, t);
                for h in 0..2 {
                    let slots: Vec<usize> = relative_slots(&a, h, i, lo, hi - lo).collect();
                    for (k, j) in (lo..hi).enumerate() {
                        assert_eq!(slots[k], h * a.band() + relative_bias_index(i, j, half), "t {t} i {i} j {j}");
                        assert!(relative_bias_index(i, j, half) < a.band());
                    }
                }
                for j in (0..t).filter(|&j| j == 0 || j < lo || j >= hi) {
                    assert_eq!(relative_bias_index(i, j, half), a.band(), "t {t} i {i} j {j}: outside the band");
                }
            }
        }
    }
}
