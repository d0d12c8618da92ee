//! Element-wise kernels of the fast path: exp, GELU (erf), row softmax, layer normalisation and the
//! counter-based dropout masks. Plain loops written so that LLVM vectorises them; every public kernel is
//! compiled twice (AVX-512 and the baseline target) and picks one at runtime.

use std::sync::atomic::{AtomicU8, Ordering};

/// The widest kernel variant the fast path may pick; lower it to check the fallbacks on a CPU that has more.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum KernelLevel {
    Baseline = 1,
    Avx2 = 2,
    Avx512 = 3,
}

static LIMIT: AtomicU8 = AtomicU8::new(KernelLevel::Avx512 as u8);

/// Use no kernel variant wider than `level` from now on (e.g. the binary's `ANYTOP_NO_AVX512`).
pub fn limit_kernels(level: KernelLevel) {
    LIMIT.store(level as u8, Ordering::Relaxed);
}

/// Whether the AVX-512 versions run: the CPU has them (detected once) and they are not limited away.
#[inline]
pub fn has_avx512() -> bool {
    static STATE: AtomicU8 = AtomicU8::new(0);
    if LIMIT.load(Ordering::Relaxed) < KernelLevel::Avx512 as u8 {
        return false;
    }
    match STATE.load(Ordering::Relaxed) {
        1 => false,
        2 => true,
        _ => {
            let yes = detect_avx512();
            STATE.store(if yes { 2 } else { 1 }, Ordering::Relaxed);
            yes
        }
    }
}

fn detect_avx512() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx512dq")
            && std::is_x86_feature_detected!("avx512bw")
            && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Sum with 16 independent lanes (vectorises; the order differs from a sequential sum).
#[inline(always)]
pub fn sum_lanes(x: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let mut it = x.chunks_exact(16);
    for c in &mut it {
        for k in 0..16 {
            acc[k] += c[k];
        }
    }
    let mut s = 0.0;
    for &v in it.remainder() {
        s += v;
    }
    for k in 0..8 {
        acc[k] += acc[k + 8];
    }
    for k in 0..4 {
        acc[k] += acc[k + 4];
    }
    s + (acc[0] + acc[2]) + (acc[1] + acc[3])
}

/// Maximum with 16 lanes.
#[inline(always)]
pub fn max_lanes(x: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; 16];
    let mut it = x.chunks_exact(16);
    for c in &mut it {
        for k in 0..16 {
            acc[k] = if c[k] > acc[k] { c[k] } else { acc[k] };
        }
    }
    let mut m = f32::NEG_INFINITY;
    for &v in it.remainder() {
        m = if v > m { v } else { m };
    }
    for k in 0..8 {
        acc[k] = if acc[k + 8] > acc[k] { acc[k + 8] } else { acc[k] };
    }
    for &v in &acc[..8] {
        m = if v > m { v } else { m };
    }
    m
}

/// Dot product with 16 lanes.
#[inline(always)]
pub fn dot_lanes<I: Isa>(a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if I::AVX512 {
        // SAFETY: only the AVX-512 variant of a kernel has `I::AVX512` (the CPU was checked for it).
        return unsafe { dot_avx512(a, b) };
    }
    #[cfg(target_arch = "x86_64")]
    if I::AVX2 {
        // SAFETY: only the AVX2 variants of a kernel have `I::AVX2` (the CPU was checked for it).
        return unsafe { dot_avx2(a, b) };
    }
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let mut acc = [0f32; 16];
    let (mut ia, mut ib) = (a.chunks_exact(16), b.chunks_exact(16));
    for (x, y) in (&mut ia).zip(&mut ib) {
        for k in 0..16 {
            acc[k] = I::madd(x[k], y[k], acc[k]);
        }
    }
    let mut s = 0.0;
    for (&x, &y) in ia.remainder().iter().zip(ib.remainder()) {
        s = I::madd(x, y, s);
    }
    s + sum_lanes(&acc)
}

/// Transpose the 8 x 8 block at `src` (rows `rs` apart) into `dst` (rows `ds` apart): `dst[c ds + r] =
/// src[r rs + c]`.
///
/// # Safety
/// The CPU supports AVX2; both blocks lie inside their allocations.
#[cfg(target_arch = "x86_64")]
#[inline]
#[target_feature(enable = "avx2")]
pub unsafe fn transpose8x8(src: *const f32, rs: usize, dst: *mut f32, ds: usize) {
    use std::arch::x86_64::*;
    // SAFETY: the caller guarantees the 8 rows of 8 lanes.
    let r = unsafe {
        [
            _mm256_loadu_ps(src),
            _mm256_loadu_ps(src.add(rs)),
            _mm256_loadu_ps(src.add(2 * rs)),
            _mm256_loadu_ps(src.add(3 * rs)),
            _mm256_loadu_ps(src.add(4 * rs)),
            _mm256_loadu_ps(src.add(5 * rs)),
            _mm256_loadu_ps(src.add(6 * rs)),
            _mm256_loadu_ps(src.add(7 * rs)),
        ]
    };
    // pairs of rows interleaved, then quadruples, then the 128-bit halves exchanged
    let t = [
        _mm256_unpacklo_ps(r[0], r[1]),
        _mm256_unpackhi_ps(r[0], r[1]),
        _mm256_unpacklo_ps(r[2], r[3]),
        _mm256_unpackhi_ps(r[2], r[3]),
        _mm256_unpacklo_ps(r[4], r[5]),
        _mm256_unpackhi_ps(r[4], r[5]),
        _mm256_unpacklo_ps(r[6], r[7]),
        _mm256_unpackhi_ps(r[6], r[7]),
    ];
    let q = [
        _mm256_shuffle_ps::<0x44>(t[0], t[2]),
        _mm256_shuffle_ps::<0xEE>(t[0], t[2]),
        _mm256_shuffle_ps::<0x44>(t[1], t[3]),
        _mm256_shuffle_ps::<0xEE>(t[1], t[3]),
        _mm256_shuffle_ps::<0x44>(t[4], t[6]),
        _mm256_shuffle_ps::<0xEE>(t[4], t[6]),
        _mm256_shuffle_ps::<0x44>(t[5], t[7]),
        _mm256_shuffle_ps::<0xEE>(t[5], t[7]),
    ];
    for c in 0..4 {
        // SAFETY: as above.
        unsafe {
            _mm256_storeu_ps(dst.add(c * ds), _mm256_permute2f128_ps::<0x20>(q[c], q[c + 4]));
            _mm256_storeu_ps(dst.add((c + 4) * ds), _mm256_permute2f128_ps::<0x31>(q[c], q[c + 4]));
        }
    }
}

/// The sum of one 16-lane block (one AVX-512 reduction in that variant).
#[inline(always)]
pub fn hsum16<I: Isa>(acc: &[f32; 16]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if I::AVX512 {
        // SAFETY: only the AVX-512 variant of a kernel has `I::AVX512` (the CPU was checked for it).
        return unsafe { std::arch::x86_64::_mm512_reduce_add_ps(std::arch::x86_64::_mm512_loadu_ps(acc.as_ptr())) };
    }
    #[cfg(target_arch = "x86_64")]
    if I::AVX2 {
        // SAFETY: only the AVX2 variants of a kernel have `I::AVX2`.
        return unsafe { hsum16_avx(acc) };
    }
    sum_lanes(acc)
}

/// The maximum of one 16-lane block (one AVX-512 reduction in that variant).
#[inline(always)]
pub fn hmax16<I: Isa>(acc: &[f32; 16]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if I::AVX512 {
        // SAFETY: as in `hsum16`.
        return unsafe { std::arch::x86_64::_mm512_reduce_max_ps(std::arch::x86_64::_mm512_loadu_ps(acc.as_ptr())) };
    }
    #[cfg(target_arch = "x86_64")]
    if I::AVX2 {
        // SAFETY: as in `hsum16`.
        return unsafe { hmax16_avx(acc) };
    }
    max_lanes(acc)
}

/// `N` sums over the 16-lane blocks of `x` (its length a multiple of 16): `f(block, acc)` adds one block
/// into `N` lane accumulators, each reduced by [`hsum16`] at the end. Blocks are passed as arrays:
/// indexing slices in place, LLVM assembled such loops lane by lane.
#[inline(always)]
pub fn block_sums<I: Isa, const N: usize>(x: &[f32], mut f: impl FnMut(&[f32; 16], &mut [[f32; 16]; N])) -> [f32; N] {
    let mut acc = [[0f32; 16]; N];
    for b in x.chunks_exact(16) {
        f(b.try_into().unwrap(), &mut acc);
    }
    let mut out = [0f32; N];
    for (o, a) in out.iter_mut().zip(&acc) {
        *o = hsum16::<I>(a);
    }
    out
}

/// [`dot_lanes`] in AVX-512 registers: left to itself, LLVM split the 16-lane loop into 2- to 8-lane
/// pieces around the final horizontal sum.
///
/// # Safety
/// The CPU must have AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn dot_avx512(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let mut acc = _mm512_setzero_ps();
    let mut k = 0;
    while k + 16 <= n {
        // SAFETY: k + 16 <= n, inside both slices
        acc = unsafe { _mm512_fmadd_ps(_mm512_loadu_ps(a.as_ptr().add(k)), _mm512_loadu_ps(b.as_ptr().add(k)), acc) };
        k += 16;
    }
    let mut s = 0.0;
    while k < n {
        s += a[k] * b[k];
        k += 1;
    }
    s + _mm512_reduce_add_ps(acc)
}

/// [`dot_lanes`] in AVX2 registers (two 8-lane accumulators, one reduction): without it LLVM kept
/// the 16 lanes as eight 2-lane pieces on AVX2 as well.
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn dot_avx2(a: &[f32], b: &[f32]) -> f32 {
    use std::arch::x86_64::*;
    let n = a.len().min(b.len());
    let (mut a0, mut a1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    let mut k = 0;
    while k + 16 <= n {
        // SAFETY: k + 16 <= n, inside both slices
        unsafe {
            a0 = _mm256_fmadd_ps(_mm256_loadu_ps(a.as_ptr().add(k)), _mm256_loadu_ps(b.as_ptr().add(k)), a0);
            a1 = _mm256_fmadd_ps(_mm256_loadu_ps(a.as_ptr().add(k + 8)), _mm256_loadu_ps(b.as_ptr().add(k + 8)), a1);
        }
        k += 16;
    }
    let mut s = 0.0;
    while k < n {
        s = a[k].mul_add(b[k], s);
        k += 1;
    }
    s + hsum8_avx(_mm256_add_ps(a0, a1))
}

/// The sum of the 8 lanes of `v`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
fn hsum8_avx(v: std::arch::x86_64::__m256) -> f32 {
    use std::arch::x86_64::*;
    let q = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let h = _mm_add_ps(q, _mm_movehl_ps(q, q));
    _mm_cvtss_f32(_mm_add_ss(h, _mm_movehdup_ps(h)))
}

/// [`hsum16`] with AVX.
///
/// # Safety
/// The CPU must have AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
unsafe fn hsum16_avx(acc: &[f32; 16]) -> f32 {
    use std::arch::x86_64::*;
    // SAFETY: 16 lanes, two loads of 8.
    let (lo, hi) = unsafe { (_mm256_loadu_ps(acc.as_ptr()), _mm256_loadu_ps(acc.as_ptr().add(8))) };
    hsum8_avx(_mm256_add_ps(lo, hi))
}

/// [`hmax16`] with AVX (the lanes hold no NaN: `max` then picks either).
///
/// # Safety
/// The CPU must have AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
#[inline]
unsafe fn hmax16_avx(acc: &[f32; 16]) -> f32 {
    use std::arch::x86_64::*;
    // SAFETY: as above.
    let (lo, hi) = unsafe { (_mm256_loadu_ps(acc.as_ptr()), _mm256_loadu_ps(acc.as_ptr().add(8))) };
    let v = _mm256_max_ps(lo, hi);
    let q = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let h = _mm_max_ps(q, _mm_movehl_ps(q, q));
    _mm_cvtss_f32(_mm_max_ss(h, _mm_movehdup_ps(h)))
}

/// How a kernel variant multiplies and adds: with the fused instruction where the variant is compiled
/// for it (`a.mul_add(b, c)` would call the slow libm `fmaf` elsewhere).
pub trait Isa {
    /// Whether the variant is compiled with AVX-512 (and may call AVX-512 intrinsics).
    const AVX512: bool = false;
    /// Whether the variant is compiled with AVX2 (and may call AVX2 intrinsics).
    const AVX2: bool = false;
    fn madd(a: f32, b: f32, c: f32) -> f32;
}

/// The AVX-512 variants. Crate-private: only the AVX-512 body of [`multiversion!`], which runs after the
/// CPU check, may name it (its `AVX512` lets generic kernels call AVX-512 intrinsics).
pub(crate) struct WithAvx512;
/// Variants compiled with AVX2 and FMA. Crate-private for the same reason as [`WithAvx512`].
pub(crate) struct WithFma;
/// The baseline variant.
pub struct NoFma;

impl Isa for WithAvx512 {
    const AVX512: bool = true;
    const AVX2: bool = true;
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

impl Isa for WithFma {
    const AVX2: bool = true;
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

impl Isa for NoFma {
    #[inline(always)]
    fn madd(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// Whether this CPU runs the AVX2 + FMA versions.
#[inline]
pub fn has_avx2_fma() -> bool {
    static STATE: AtomicU8 = AtomicU8::new(0);
    if LIMIT.load(Ordering::Relaxed) < KernelLevel::Avx2 as u8 {
        return false;
    }
    match STATE.load(Ordering::Relaxed) {
        1 => false,
        2 => true,
        _ => {
            #[cfg(target_arch = "x86_64")]
            let yes = std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
            #[cfg(not(target_arch = "x86_64"))]
            let yes = false;
            STATE.store(if yes { 2 } else { 1 }, Ordering::Relaxed);
            yes
        }
    }
}

/// Define a function compiled three times — with AVX-512, with AVX2 + FMA, and for the baseline target —
/// that picks one at runtime. Inside the body, `Isa` names the variant ([`WithAvx512`], [`WithFma`] or
/// [`NoFma`]: its multiply-add, and whether AVX-512 intrinsics may be called). The body must not use
/// anything that stops inlining (closures passed in, trait objects).
macro_rules! multiversion {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$m])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx512vl,avx512bw,avx512dq,avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn fast($($arg: $ty),*) $(-> $ret)? {
                    #[allow(dead_code)]
                    type Isa = $crate::model::fast::kernels::WithAvx512;
                    $body
                }
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                    #[allow(dead_code)]
                    type Isa = $crate::model::fast::kernels::WithFma;
                    $body
                }
                if $crate::model::fast::kernels::has_avx512() {
                    // SAFETY: the CPU supports the enabled features (checked just above).
                    return unsafe { fast($($arg),*) };
                }
                if $crate::model::fast::kernels::has_avx2_fma() {
                    // SAFETY: as above.
                    return unsafe { avx2($($arg),*) };
                }
            }
            #[allow(clippy::too_many_arguments)]
            fn base($($arg: $ty),*) $(-> $ret)? {
                #[allow(dead_code)]
                type Isa = $crate::model::fast::kernels::NoFma;
                $body
            }
            base($($arg),*)
        }
    };
}
pub(crate) use multiversion;

const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_145_75;
const LN2_LO: f32 = 1.428_606_8e-6;
/// 1.5 * 2^23: adding it rounds an f32 of magnitude < 2^22 to an integer kept in the low mantissa bits.
const ROUND_MAGIC: f32 = 12_582_912.0;

/// `e^x` to ~2 ulp for x in [-87, 88] (clamped outside; no NaN handling beyond propagation), branch-free.
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    exp_with::<NoFma>(x)
}

/// [`exp`] with the variant's multiply-add (fused where the variant has FMA: half the instructions).
#[inline(always)]
pub fn exp_with<I: Isa>(x: f32) -> f32 {
    let x = x.clamp(-87.0, 88.0);
    let t = I::madd(x, LOG2E, ROUND_MAGIC);
    let n = t - ROUND_MAGIC;
    let r = I::madd(-n, LN2_LO, I::madd(-n, LN2_HI, x));
    // degree-5 polynomial for e^r on [-ln2/2, ln2/2], interpolating at the Chebyshev nodes (relative
    // error 2.1e-7 with fused multiply-adds; Cephes' degree 7 took three more operations per vector, and
    // the softmax of every attention core spends a large share of its time here)
    let p = 8.369_149e-3;
    let p = I::madd(p, r, 4.191_750_7e-2);
    let p = I::madd(p, r, 1.666_650_5e-1);
    let p = I::madd(p, r, 4.999_887e-1);
    let p = I::madd(p, r, 1.0);
    let e = I::madd(p, r, 1.000_000_1);
    let bits = (t.to_bits() as i32).wrapping_sub(0x4B40_0000).wrapping_add(127) << 23;
    e * f32::from_bits(bits as u32)
}

/// erf(x) as a rational function of x on [-4, 4] (Eigen's / XLA's float erf; 1 outside), no exp.
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    erf_with::<NoFma>(x)
}

/// [`erf`] with the variant's multiply-add.
#[inline(always)]
pub fn erf_with<I: Isa>(x: f32) -> f32 {
    let x = x.clamp(-4.0, 4.0);
    let x2 = x * x;
    let p = -2.726_142_3e-10;
    let p = I::madd(p, x2, 2.770_681_4e-8);
    let p = I::madd(p, x2, -2.101_024e-6);
    let p = I::madd(p, x2, -5.692_506_4e-5);
    let p = I::madd(p, x2, -7.349_906_3e-4);
    let p = I::madd(p, x2, -2.954_6e-3);
    let p = I::madd(p, x2, -1.609_603_3e-2);
    let q = -1.456_607_2e-5;
    let q = I::madd(q, x2, -2.133_740_6e-4);
    let q = I::madd(q, x2, -1.682_827e-3);
    let q = I::madd(q, x2, -7.373_329_2e-3);
    let q = I::madd(q, x2, -1.426_474e-2);
    x * p / q
}

const INV_SQRT2: f32 = std::f32::consts::FRAC_1_SQRT_2;
/// 1 / sqrt(2 pi)
const INV_SQRT_2PI: f32 = 0.398_942_3;

/// Exact (erf) GELU `x Φ(x)`.
#[inline(always)]
pub fn gelu(x: f32) -> f32 {
    gelu_with::<NoFma>(x)
}

/// [`gelu`] with the variant's multiply-add.
#[inline(always)]
pub fn gelu_with<I: Isa>(x: f32) -> f32 {
    let hx = 0.5 * x;
    I::madd(hx, erf_with::<I>(x * INV_SQRT2), hx)
}

/// d/dx of [`gelu`]: `Φ(x) + x φ(x)`.
#[inline(always)]
pub fn gelu_grad(x: f32) -> f32 {
    gelu_grad_with::<NoFma>(x)
}

/// [`gelu_grad`] with the variant's multiply-add.
#[inline(always)]
pub fn gelu_grad_with<I: Isa>(x: f32) -> f32 {
    let phi = 0.5 * (1.0 + erf_with::<I>(x * INV_SQRT2));
    I::madd(x * INV_SQRT_2PI, exp_with::<I>(-0.5 * x * x), phi)
}

// ---------------------------------------------------------------------------------------------------
// Dropout: a counter-based generator, so that masks can be drawn in parallel, in any order, and
// recomputed in the backward pass instead of stored. An element is addressed by its site (which dropout
// of which layer), its logical row (e.g. batch b, frame t, joint j) and its column; the candle model
// draws the same masks from the same addresses (`model::Dropper`).

/// splitmix64 finaliser.
#[inline(always)]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// 32-bit integer hash (Wellons' lowbias32), a bijection.
#[inline(always)]
pub fn hash32(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^= x >> 16;
    x
}

/// Where a dropout is applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u64)]
pub enum Site {
    /// Joint-name embeddings before `text_embedding`; row (b, j).
    Names = 1,
    /// Skeletal attention weights; row (b, t, h, i query joint), column key joint.
    SpatialAttn = 2,
    /// Skeletal attention output (`dropout1`); row (b, t, j).
    SpatialOut = 3,
    /// Temporal attention weights; row (b, j, h, i query token), column key token.
    TemporalAttn = 4,
    /// Temporal attention output (`dropout2`); row (b, t, j).
    TemporalOut = 5,
    /// Inside the feed-forward block, after GELU; row (b, t, j).
    FfnInner = 6,
    /// Feed-forward output (`dropout3`); row (b, t, j).
    FfnOut = 7,
}

/// The dropout of one step: probability and seed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DropSpec {
    pub p: f32,
    pub seed: u64,
}

impl DropSpec {
    /// Key of one site of one layer.
    #[inline]
    pub fn key(&self, site: Site, layer: usize) -> u64 {
        mix64(self.seed ^ mix64(((site as u64) << 32) | layer as u64))
    }
    /// Threshold: an element is kept when its hash is at least this.
    #[inline]
    pub fn threshold(&self) -> u32 {
        (self.p.clamp(0.0, 1.0) as f64 * 4_294_967_296.0).min(4_294_967_295.0) as u32
    }
    /// The multiplier of kept elements, `1 / (1 - p)`.
    #[inline]
    pub fn scale(&self) -> f32 {
        1.0 / (1.0 - self.p)
    }
}

/// The row key of a logical row address (up to four coordinates).
#[inline]
pub fn row_key(site_key: u64, coords: [u32; 4]) -> u32 {
    let mut z = site_key;
    for c in coords {
        z = mix64(z ^ c as u64);
    }
    (z >> 32) as u32
}

/// Whether column `col` of the row with key `rk` is kept.
#[inline(always)]
pub fn keep(rk: u32, col: u32, threshold: u32) -> bool {
    hash32(rk ^ col.wrapping_mul(0x9E37_79B9)) >= threshold
}

multiversion! {
    /// `x[c] *= mask(rk, col0 + c)` with kept elements scaled by `scale`.
    pub fn dropout_row(x: &mut [f32], rk: u32, col0: u32, threshold: u32, scale: f32) {
        for (c, v) in x.iter_mut().enumerate() {
            let k = keep(rk, col0.wrapping_add(c as u32), threshold);
            *v = if k { *v * scale } else { 0.0 };
        }
    }
}

multiversion! {
    /// The mask row itself: `m[c] = scale` or 0.
    pub fn mask_row(m: &mut [f32], rk: u32, col0: u32, threshold: u32, scale: f32) {
        for (c, v) in m.iter_mut().enumerate() {
            *v = if keep(rk, col0.wrapping_add(c as u32), threshold) { scale } else { 0.0 };
        }
    }
}

// ---------------------------------------------------------------------------------------------------

multiversion! {
    /// In-place softmax of `x` over the entries `[lo, hi)` and the always-allowed column `extra` (or
    /// `usize::MAX` for none); every other entry becomes 0.
    pub fn softmax_range(x: &mut [f32], lo: usize, hi: usize, extra: usize) {
        let n = x.len();
        let has_extra = extra < n && !(lo..hi).contains(&extra);
        let mut m = max_lanes(&x[lo..hi]);
        if has_extra {
            m = m.max(x[extra]);
        }
        let ex = if has_extra { exp_with::<Isa>(x[extra] - m) } else { 0.0 };
        for v in &mut x[lo..hi] {
            *v = exp_with::<Isa>(*v - m);
        }
        let inv = 1.0 / (sum_lanes(&x[lo..hi]) + ex);
        x[..lo].fill(0.0);
        x[hi..].fill(0.0);
        for v in &mut x[lo..hi] {
            *v *= inv;
        }
        if has_extra {
            x[extra] = ex * inv;
        }
    }
}

multiversion! {
    /// Softmax over the whole row.
    pub fn softmax(x: &mut [f32]) {
        let m = max_lanes(x);
        for v in x.iter_mut() {
            *v = exp_with::<Isa>(*v - m);
        }
        let inv = 1.0 / sum_lanes(x);
        for v in x.iter_mut() {
            *v *= inv;
        }
    }
}

multiversion! {
    /// Softmax backward on one row: `ds = p * (dp - sum(p * dp))`, written into `dp`, times `scale`.
    pub fn softmax_backward(p: &[f32], dp: &mut [f32], scale: f32) {
        let dot = dot_lanes::<Isa>(p, dp);
        for (d, &a) in dp.iter_mut().zip(p) {
            *d = a * (*d - dot) * scale;
        }
    }
}

multiversion! {
    /// Layer normalisation of rows of width `d`: `xhat = (x - mean) / sqrt(var + eps)`, `y = xhat g + b`.
    /// Writes `xhat` and `rstd` per row when they are non-empty, and `y`.
    pub fn layer_norm_rows(x: &[f32], d: usize, g: &[f32], b: &[f32], eps: f32, xhat: &mut [f32], rstd: &mut [f32], y: &mut [f32]) {
        let store = !xhat.is_empty();
        let (g, b) = (&g[..d], &b[..d]);
        for (r, xr) in x.chunks_exact(d).enumerate() {
            // the sums over whole 16-lane blocks (see `block_sums`), the tail apart
            let (blocks, tail) = xr.split_at(d / 16 * 16);
            let s = block_sums::<Isa, 1>(blocks, |b, acc| {
                for k in 0..16 {
                    acc[0][k] += b[k];
                }
            });
            let mean = (s[0] + tail.iter().sum::<f32>()) / d as f32;
            let sq = block_sums::<Isa, 1>(blocks, |b, acc| {
                for k in 0..16 {
                    acc[0][k] += (b[k] - mean) * (b[k] - mean);
                }
            });
            let q = sq[0] + tail.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>();
            let inv = 1.0 / (q / d as f32 + eps).sqrt();
            if !rstd.is_empty() {
                rstd[r] = inv;
            }
            let yr = &mut y[r * d..(r + 1) * d];
            if store {
                let hr = &mut xhat[r * d..(r + 1) * d];
                for c in 0..d {
                    let h = (xr[c] - mean) * inv;
                    hr[c] = h;
                    yr[c] = h * g[c] + b[c];
                }
            } else {
                for c in 0..d {
                    yr[c] = (xr[c] - mean) * inv * g[c] + b[c];
                }
            }
        }
    }
}

multiversion! {
    /// Layer-norm backward for rows of width `d`: from `dy`, `xhat`, `rstd`, `g` write `dx`, and add the
    /// parameter gradients into `dg`, `db`.
    pub fn layer_norm_backward_rows(dy: &[f32], xhat: &[f32], rstd: &[f32], d: usize, g: &[f32], dx: &mut [f32], dg: &mut [f32], db: &mut [f32]) {
        let inv_d = 1.0 / d as f32;
        let (g, dg, db) = (&g[..d], &mut dg[..d], &mut db[..d]);
        for r in 0..rstd.len() {
            let dyr = &dy[r * d..(r + 1) * d];
            let hr = &xhat[r * d..(r + 1) * d];
            let c0 = d / 16 * 16;
            let (mut s1, mut s2) = (0f32, 0f32);
            if c0 > 0 {
                let mut acc = [[0f32; 16]; 2];
                for ((dyb, gb), hb) in dyr[..c0].chunks_exact(16).zip(g[..c0].chunks_exact(16)).zip(hr[..c0].chunks_exact(16)) {
                    let (dyb, gb, hb): (&[f32; 16], &[f32; 16], &[f32; 16]) = (dyb.try_into().unwrap(), gb.try_into().unwrap(), hb.try_into().unwrap());
                    for k in 0..16 {
                        let dh = dyb[k] * gb[k];
                        acc[0][k] += dh;
                        acc[1][k] += dh * hb[k];
                    }
                }
                (s1, s2) = (hsum16::<Isa>(&acc[0]), hsum16::<Isa>(&acc[1]));
            }
            for c in c0..d {
                let dh = dyr[c] * g[c];
                s1 += dh;
                s2 += dh * hr[c];
            }
            for c in 0..d {
                dg[c] += dyr[c] * hr[c];
                db[c] += dyr[c];
            }
            let (m1, m2) = (s1 * inv_d, s2 * inv_d);
            let dxr = &mut dx[r * d..(r + 1) * d];
            for c in 0..d {
                dxr[c] = rstd[r] * (dyr[c] * g[c] - m1 - hr[c] * m2);
            }
        }
    }
}

multiversion! {
    /// `a = gelu(h) * mask` over rows of width `w`, the mask drawn per row from `row_keys`
    /// (`threshold` 0 and `scale` 1 for no dropout).
    pub fn gelu_dropout_rows(h: &[f32], w: usize, row_keys: &[u32], threshold: u32, scale: f32, a: &mut [f32]) {
        let drop = threshold > 0;
        for r in 0..h.len() / w {
            let hr = &h[r * w..(r + 1) * w];
            let ar = &mut a[r * w..(r + 1) * w];
            if drop {
                let rk = row_keys[r];
                for c in 0..w {
                    let g = gelu_with::<Isa>(hr[c]);
                    ar[c] = if keep(rk, c as u32, threshold) { g * scale } else { 0.0 };
                }
            } else {
                for c in 0..w {
                    ar[c] = gelu_with::<Isa>(hr[c]);
                }
            }
        }
    }
}

multiversion! {
    /// `h += bias` (the first linear's output completed in place), then [`gelu_dropout_rows`] of it.
    pub fn bias_gelu_dropout_rows(h: &mut [f32], bias: &[f32], w: usize, row_keys: &[u32], threshold: u32, scale: f32, a: &mut [f32]) {
        for hr in h.chunks_exact_mut(w) {
            for (x, &b) in hr.iter_mut().zip(&bias[..w]) {
                *x += b;
            }
        }
        gelu_dropout_rows(h, w, row_keys, threshold, scale, a);
    }
}

multiversion! {
    /// In place `da = da * mask * gelu'(h)` over rows of width `w`.
    pub fn gelu_dropout_backward_rows(h: &[f32], w: usize, row_keys: &[u32], threshold: u32, scale: f32, da: &mut [f32]) {
        let drop = threshold > 0;
        for r in 0..h.len() / w {
            let hr = &h[r * w..(r + 1) * w];
            let dr = &mut da[r * w..(r + 1) * w];
            if drop {
                let rk = row_keys[r];
                for c in 0..w {
                    let k = keep(rk, c as u32, threshold);
                    dr[c] = if k { dr[c] * scale * gelu_grad_with::<Isa>(hr[c]) } else { 0.0 };
                }
            } else {
                for c in 0..w {
                    dr[c] *= gelu_grad_with::<Isa>(hr[c]);
                }
            }
        }
    }
}

multiversion! {
    /// `y[c] += a * x[c]`.
    pub fn axpy(y: &mut [f32], a: f32, x: &[f32]) {
        for (y, &x) in y.iter_mut().zip(x) {
            *y = Isa::madd(a, x, *y);
        }
    }
}

multiversion! {
    /// `y[c] += x[c]`.
    pub fn add_to(y: &mut [f32], x: &[f32]) {
        for (y, &x) in y.iter_mut().zip(x) {
            *y += x;
        }
    }
}

multiversion! {
    /// Dot product.
    pub fn dot(a: &[f32], b: &[f32]) -> f32 {
        dot_lanes::<Isa>(a, b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_and_erf_are_accurate() {
        let mut worst = 0f64;
        for k in -8700..8800 {
            let x = k as f32 * 0.01;
            let e = (x as f64).exp();
            worst = worst.max(((exp(x) as f64 - e) / e).abs());
            worst = worst.max(((exp_with::<WithFma>(x) as f64 - e) / e).abs());
        }
        assert!(worst < 5e-7, "exp rel err {worst}");
        // erf by its Taylor series in f64 (well conditioned for |x| <= 3)
        let erf64 = |x: f64| {
            let (mut term, mut sum) = (x, x);
            for n in 1..200 {
                term *= -x * x / n as f64;
                sum += term / (2 * n + 1) as f64;
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        };
        for k in -300..300 {
            let x = k as f32 * 0.01;
            assert!((erf(x) as f64 - erf64(x as f64)).abs() < 5e-7, "erf({x}) = {} vs {}", erf(x), erf64(x as f64));
            assert!((erf_with::<WithFma>(x) as f64 - erf64(x as f64)).abs() < 5e-7, "fused erf({x})");
        }
    }

    #[test]
    fn gelu_grad_matches_finite_differences() {
        for k in -50..50 {
            let x = k as f32 * 0.13;
            let h = 1e-2f64;
            let fd = (gelu((x as f64 + h) as f32) as f64 - gelu((x as f64 - h) as f32) as f64) / (2.0 * h);
            assert!((gelu_grad(x) as f64 - fd).abs() < 2e-3, "gelu'({x}) = {} vs {fd}", gelu_grad(x));
            assert!((gelu_grad_with::<WithFma>(x) - gelu_grad(x)).abs() < 1e-6, "fused gelu'({x})");
            assert!((gelu_with::<WithFma>(x) - gelu(x)).abs() < 1e-6, "fused gelu({x})");
        }
    }

    #[test]
    fn reductions_and_transpose_agree_across_variants() {
        let x: Vec<f32> = (0..77).map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.03).collect();
        let y: Vec<f32> = (0..77).map(|i| ((i * 53 % 89) as f32 - 44.0) * 0.02).collect();
        let block: [f32; 16] = std::array::from_fn(|i| x[i * 3]);
        let exact_sum: f64 = block.iter().map(|&v| v as f64).sum();
        let exact_max = block.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let check = |dot: &dyn Fn(&[f32], &[f32]) -> f32, sum: f32, max: f32, what: &str| {
            for n in 0..x.len() {
                let exact: f64 = x[..n].iter().zip(&y[..n]).map(|(&a, &b)| a as f64 * b as f64).sum();
                assert!((dot(&x[..n], &y[..n]) as f64 - exact).abs() < 1e-5, "{what} dot of {n}");
            }
            assert!((sum as f64 - exact_sum).abs() < 1e-5, "{what} hsum16");
            assert_eq!(max, exact_max, "{what} hmax16");
        };
        check(&|a, b| dot_lanes::<NoFma>(a, b), hsum16::<NoFma>(&block), hmax16::<NoFma>(&block), "baseline");
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            // the AVX2 variants' intrinsic paths (`WithFma::AVX2`), here called outside a compiled variant
            check(&|a, b| dot_lanes::<WithFma>(a, b), hsum16::<WithFma>(&block), hmax16::<WithFma>(&block), "AVX2");
            let src: Vec<f32> = (0..8 * 11).map(|i| i as f32).collect();
            let mut dst = vec![-1f32; 8 * 13];
            // SAFETY: AVX2 is present; rows of 11 and 13 floats hold 8 lanes from the offsets used.
            unsafe { transpose8x8(src.as_ptr().add(2), 11, dst.as_mut_ptr().add(1), 13) };
            for r in 0..8 {
                for c in 0..8 {
                    assert_eq!(dst[c * 13 + 1 + r], src[r * 11 + 2 + c], "transpose ({r}, {c})");
                }
                assert_eq!(dst[r * 13], -1.0, "column 0 of row {r} is not written");
            }
        }
    }

    #[test]
    fn dropout_keeps_the_expected_share() {
        let spec = DropSpec { p: 0.1, seed: 7 };
        let rk = row_key(spec.key(Site::FfnInner, 0), [1, 2, 3, 0]);
        let kept = (0..100_000u32).filter(|&c| keep(rk, c, spec.threshold())).count();
        assert!((kept as f64 / 1e5 - 0.9).abs() < 0.005, "{kept}");
        // different rows give different masks
        let rk2 = row_key(spec.key(Site::FfnInner, 0), [1, 2, 4, 0]);
        let same = (0..10_000u32).filter(|&c| keep(rk, c, spec.threshold()) == keep(rk2, c, spec.threshold())).count();
        assert!(same < 8700, "rows too correlated: {same}");
    }
}
