//! Training losses (`anytop-reference.md` §4.2): masked MSE on x0 in normalised space over all 13 channels,
//! plus the geodesic rotation loss on de-normalised 6D rotations (weight `lambda_geo`, 1.0 in the paper).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor, D};

/// Per-sample loss terms `(B,)`.
pub struct LossTerms {
    pub mse: Tensor,
    pub geodesic: Tensor,
}

/// `(B, F, J, 1)` mask of valid frames and joints.
pub fn valid_mask(b: usize, nf: usize, nj: usize, lengths: &[usize], n_joints: &[usize], dev: &candle_core::Device) -> Result<Tensor> {
    let mut m = vec![0f32; b * nf * nj];
    for s in 0..b {
        for f in 0..lengths[s].min(nf) {
            for j in 0..n_joints[s].min(nj) {
                m[(s * nf + f) * nj + j] = 1.0;
            }
        }
    }
    Tensor::from_vec(m, (b, nf, nj, 1), dev)
}

/// `sum((x0 - pred)^2 * mask) / (length * n_joints * 13)` per sample.
pub fn masked_mse(x0: &Tensor, pred: &Tensor, mask: &Tensor, lengths: &[usize], n_joints: &[usize]) -> Result<Tensor> {
    let c = x0.dim(3)?;
    let se = (x0 - pred)?.sqr()?.broadcast_mul(mask)?.sum(D::Minus1)?.sum(D::Minus1)?.sum(D::Minus1)?;
    let denom: Vec<f32> = lengths.iter().zip(n_joints).map(|(&l, &n)| (l * n * c) as f32).collect();
    se / Tensor::from_vec(denom, x0.dim(0)?, x0.device())?
}

/// Each sample's MSE `(B,)` times its weight (`None`: unchanged), e.g. [`crate::train::LossWeighting::weights`].
pub fn weighted_mse(mse: &Tensor, weights: Option<&[f64]>) -> Result<Tensor> {
    match weights {
        Some(w) => mse * Tensor::from_vec(w.iter().map(|&v| v as f32).collect::<Vec<_>>(), mse.dim(0)?, mse.device())?,
        None => Ok(mse.clone()),
    }
}

/// 6D (two columns) → rotation matrix columns `(…, 3, 3)` by Gram–Schmidt (`rotation_6d_to_matrix_safe`).
fn rot6d_to_matrix(x: &Tensor) -> Result<Tensor> {
    let a1 = x.narrow(D::Minus1, 0, 3)?;
    let a2 = x.narrow(D::Minus1, 3, 3)?;
    let norm = |v: &Tensor| -> Result<Tensor> { (v.sqr()?.sum_keepdim(D::Minus1)? + 1e-8)?.sqrt() };
    let b1 = a1.broadcast_div(&norm(&a1)?)?;
    let proj = (&b1 * &a2)?.sum_keepdim(D::Minus1)?;
    let b2 = (a2 - b1.broadcast_mul(&proj)?)?;
    let b2 = b2.broadcast_div(&norm(&b2)?)?;
    let cross = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
        let (ax, ay, az) = (a.narrow(D::Minus1, 0, 1)?, a.narrow(D::Minus1, 1, 1)?, a.narrow(D::Minus1, 2, 1)?);
        let (bx, by, bz) = (b.narrow(D::Minus1, 0, 1)?, b.narrow(D::Minus1, 1, 1)?, b.narrow(D::Minus1, 2, 1)?);
        Tensor::cat(&[((&ay * &bz)? - (&az * &by)?)?, ((&az * &bx)? - (&ax * &bz)?)?, ((&ax * &by)? - (&ay * &bx)?)?], D::Minus1)
    };
    let b3 = cross(&b1, &b2)?;
    Tensor::stack(&[b1, b2, b3], D::Minus1) // columns
}

/// `acos` with an analytic backward (candle has none).
struct Acos;

impl CustomOp1 for Acos {
    fn name(&self) -> &'static str {
        "acos"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let v = match s {
            CpuStorage::F32(v) => v,
            _ => candle_core::bail!("acos: f32 only"),
        };
        let out: Vec<f32> = match l.contiguous_offsets() {
            Some((a, b)) => v[a..b].iter().map(|x| x.acos()).collect(),
            None => candle_core::bail!("acos: contiguous input only"),
        };
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
    fn bwd(&self, arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        // d/dx acos(x) = -1 / sqrt(1 - x^2)
        let d = (1.0 - arg.sqr()?)?.sqrt()?.recip()?.neg()?;
        Ok(Some((grad * d)?))
    }
}

/// Geodesic angle between de-normalised predicted and true rotations (channels 3:9 of every joint),
/// masked, `/ (length * n_joints)` per sample. `mean`, `std`: `(B, 1, J, 13)` (std including the +1e-6).
pub fn geodesic_loss(x0: &Tensor, pred: &Tensor, mean: &Tensor, std: &Tensor, mask: &Tensor, lengths: &[usize], n_joints: &[usize]) -> Result<Tensor> {
    let de = |x: &Tensor| -> Result<Tensor> { x.broadcast_mul(std)?.broadcast_add(mean)?.narrow(D::Minus1, 3, 6) };
    let rg = rot6d_to_matrix(&de(x0)?)?;
    let rp = rot6d_to_matrix(&de(pred)?)?;
    // tr(Rp^T Rg) = sum of element-wise products
    let tr = (rp * rg)?.sum(D::Minus1)?.sum(D::Minus1)?; // (B, F, J)
    let cos = ((tr - 1.0)? / 2.0)?.clamp(-1.0 + 1e-6, 1.0 - 1e-6)?.contiguous()?;
    let theta = cos.apply_op1(Acos)?.unsqueeze(D::Minus1)?.broadcast_mul(mask)?;
    let s = theta.sum(D::Minus1)?.sum(D::Minus1)?.sum(D::Minus1)?;
    let denom: Vec<f32> = lengths.iter().zip(n_joints).map(|(&l, &n)| (l * n) as f32).collect();
    s / Tensor::from_vec(denom, x0.dim(0)?, x0.device())?
}
