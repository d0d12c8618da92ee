//! Fused CPU kernels with analytic backward passes for the hot element-wise ops: row softmax, layer
//! normalisation (without the affine part) and exact (erf) GELU. candle's own fused versions have no
//! backward (`rust-stack.md`) and its composed versions are single-threaded chains of temporaries; these are
//! rayon-parallel over rows. On other devices the composed (differentiable) candle ops are used.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

const CHUNK: usize = 1 << 14;

fn cpu_f32<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let v = match s {
        CpuStorage::F32(v) => v,
        _ => candle_core::bail!("fused op: f32 only"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("fused op: contiguous input only"),
    }
}

fn to_vec(t: &Tensor) -> Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

/// Softmax over the last dimension.
struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "anytop-softmax"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l)?;
        let n = *l.shape().dims().last().unwrap_or(&1);
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(n * (CHUNK / n).max(1)).zip(x.par_chunks(n * (CHUNK / n).max(1))).for_each(|(o, x)| {
            for (o, x) in o.chunks_mut(n).zip(x.chunks(n)) {
                let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0f32;
                for (o, &v) in o.iter_mut().zip(x) {
                    *o = (v - m).exp();
                    sum += *o;
                }
                let inv = 1.0 / sum;
                o.iter_mut().for_each(|v| *v *= inv);
            }
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
    fn bwd(&self, _arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let n = res.dim(D::Minus1)?;
        let (y, g) = (to_vec(res)?, to_vec(grad)?);
        let mut dx = vec![0f32; y.len()];
        let c = n * (CHUNK / n).max(1);
        dx.par_chunks_mut(c).zip(y.par_chunks(c).zip(g.par_chunks(c))).for_each(|(d, (y, g))| {
            for (d, (y, g)) in d.chunks_mut(n).zip(y.chunks(n).zip(g.chunks(n))) {
                let dot: f32 = y.iter().zip(g).map(|(a, b)| a * b).sum();
                for ((d, &y), &g) in d.iter_mut().zip(y).zip(g) {
                    *d = y * (g - dot);
                }
            }
        });
        Ok(Some(Tensor::from_vec(dx, res.shape(), res.device())?))
    }
}

/// `(x - mean) / sqrt(var + eps)` over the last dimension.
struct Normalize(f32);

impl CustomOp1 for Normalize {
    fn name(&self) -> &'static str {
        "anytop-normalize"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l)?;
        let n = *l.shape().dims().last().unwrap_or(&1);
        let eps = self.0;
        let mut out = vec![0f32; x.len()];
        let c = n * (CHUNK / n).max(1);
        out.par_chunks_mut(c).zip(x.par_chunks(c)).for_each(|(o, x)| {
            for (o, x) in o.chunks_mut(n).zip(x.chunks(n)) {
                let mean = x.iter().sum::<f32>() / n as f32;
                let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n as f32;
                let inv = 1.0 / (var + eps).sqrt();
                for (o, &v) in o.iter_mut().zip(x) {
                    *o = (v - mean) * inv;
                }
            }
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
    fn bwd(&self, arg: &Tensor, res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let n = res.dim(D::Minus1)?;
        let (x, y, g) = (to_vec(arg)?, to_vec(res)?, to_vec(grad)?);
        let eps = self.0;
        let mut dx = vec![0f32; y.len()];
        let c = n * (CHUNK / n).max(1);
        dx.par_chunks_mut(c).zip(x.par_chunks(c).zip(y.par_chunks(c).zip(g.par_chunks(c)))).for_each(|(d, (x, (y, g)))| {
            for (d, (x, (y, g))) in d.chunks_mut(n).zip(x.chunks(n).zip(y.chunks(n).zip(g.chunks(n)))) {
                let mean = x.iter().sum::<f32>() / n as f32;
                let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n as f32;
                let inv = 1.0 / (var + eps).sqrt();
                let gm = g.iter().sum::<f32>() / n as f32;
                let gy = g.iter().zip(y).map(|(a, b)| a * b).sum::<f32>() / n as f32;
                for ((d, &y), &g) in d.iter_mut().zip(y).zip(g) {
                    *d = inv * (g - gm - y * gy);
                }
            }
        });
        Ok(Some(Tensor::from_vec(dx, res.shape(), res.device())?))
    }
}

/// erf from Numerical Recipes' `erfcc` (fractional error < 1.2e-7), evaluated in f32.
#[inline]
fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.5 * a);
    let p = -1.265_512_2
        + t * (1.000_023_7
            + t * (0.374_091_96 + t * (0.096_784_18 + t * (-0.186_288_06 + t * (0.278_868_07 + t * (-1.135_204 + t * (1.488_515_9 + t * (-0.822_152_23 + t * 0.170_872_77))))))));
    let y = t * (-a * a + p).exp();
    (1.0 - y).copysign(x)
}

/// Exact GELU `x * Phi(x)`.
struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "anytop-gelu"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = cpu_f32(s, l)?;
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK)).for_each(|(o, x)| {
            for (o, &v) in o.iter_mut().zip(x) {
                *o = 0.5 * v * (1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2));
            }
        });
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        let (x, g) = (to_vec(arg)?, to_vec(grad)?);
        let mut dx = vec![0f32; x.len()];
        let k = 1.0 / (2.0 * std::f32::consts::PI).sqrt();
        dx.par_chunks_mut(CHUNK).zip(x.par_chunks(CHUNK).zip(g.par_chunks(CHUNK))).for_each(|(d, (x, g))| {
            for ((d, &v), &g) in d.iter_mut().zip(x).zip(g) {
                let cdf = 0.5 * (1.0 + erf(v * std::f32::consts::FRAC_1_SQRT_2));
                *d = g * (cdf + v * k * (-0.5 * v * v).exp());
            }
        });
        Ok(Some(Tensor::from_vec(dx, arg.shape(), arg.device())?))
    }
}

pub fn softmax_last(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(Softmax)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

pub fn layer_norm(x: &Tensor, w: &Tensor, b: &Tensor, eps: f32) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(Normalize(eps))?.broadcast_mul(w)?.broadcast_add(b)
    } else {
        candle_nn::ops::layer_norm_slow(x, w, b, eps)
    }
}

pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if x.device().is_cpu() && x.dtype() == candle_core::DType::F32 {
        x.contiguous()?.apply_op1(Gelu)
    } else {
        x.gelu_erf()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn fd_check(f: impl Fn(&Tensor) -> Result<Tensor>, g: impl Fn(&Tensor) -> Result<Tensor>) {
        // forward equals the composed reference, and gradients of sum(f(x) * r) match
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (7, 33), &dev).unwrap()).unwrap();
        let r = Tensor::randn(0f32, 1., (7, 33), &dev).unwrap();
        let a = f(x.as_tensor()).unwrap();
        let b = g(x.as_tensor()).unwrap();
        let fwd = (&a - &b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(fwd < 1e-5, "forward differs by {fwd}");
        let ga = (a * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = (b * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let (ga, gb) = (ga.get(x.as_tensor()).unwrap(), gb.get(x.as_tensor()).unwrap());
        let d = (ga - gb).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(d < 1e-4, "backward differs by {d}");
    }

    #[test]
    fn fused_ops_match_composed_candle_ops() {
        fd_check(softmax_last, |x| candle_nn::ops::softmax(x, D::Minus1));
        let w = Tensor::ones(33, candle_core::DType::F32, &Device::Cpu).unwrap();
        let b = Tensor::zeros(33, candle_core::DType::F32, &Device::Cpu).unwrap();
        fd_check(|x| layer_norm(x, &w, &b, 1e-5), |x| candle_nn::ops::layer_norm_slow(x, &w, &b, 1e-5));
        fd_check(gelu, |x| x.gelu_erf());
    }
}
