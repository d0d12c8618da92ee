//! Training on the CPU fast path ([`crate::model::fast`]): the loss gradient with respect to the
//! predicted x0 (the loss itself stays the candle code that matches the reference), and AdamW on the
//! flat parameter buffer.

use super::Batch;
use crate::diffusion::{geodesic_loss, masked_mse, valid_mask};
use crate::error::{Error, Result};
use crate::model::fast::{self, FastModel};
use candle_core::{Tensor, Var};
use rayon::prelude::*;
use std::collections::HashMap;

/// Loss terms of one step: (total, mse, geodesic) batch means.
pub type LossValues = (f64, f64, f64);

/// The training loss of predicted x0 rows `pred` (ragged, `fb`'s layout) against the batch, and its
/// gradient with respect to `pred`.
pub fn loss_grad(fb: &fast::Batch, pred: &[f32], batch: &Batch, lambda_geo: f64, mse_weights: Option<&[f64]>) -> Result<(LossValues, Vec<f32>)> {
    let ce = |e: candle_core::Error| Error::compute("training loss failed", e);
    let (b, nf, nj, _) = batch.x0.dims4().map_err(ce)?;
    let dev = batch.x0.device();
    let p = Var::from_tensor(&fb.frames_to_padded(pred, nf, nj, dev).map_err(ce)?).map_err(ce)?;
    let c = &batch.cond;
    let mask = valid_mask(b, nf, nj, &c.lengths, &c.n_joints, dev).map_err(ce)?;
    let mse = masked_mse(&batch.x0, p.as_tensor(), &mask, &c.lengths, &c.n_joints).map_err(ce)?;
    let geo = geodesic_loss(&batch.x0, p.as_tensor(), &batch.mean, &batch.std, &mask, &c.lengths, &c.n_joints).map_err(ce)?;
    let weighted = crate::diffusion::weighted_mse(&mse, mse_weights).map_err(ce)?;
    let loss = (&weighted + (&geo * lambda_geo).map_err(ce)?).map_err(ce)?.mean_all().map_err(ce)?;
    let grads = loss.backward().map_err(ce)?;
    let g = grads.get(p.as_tensor()).ok_or_else(|| Error::invalid("training loss: no gradient for the prediction"))?;
    let g: Vec<f32> = g.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?;
    let s = |t: &Tensor| -> Result<f64> { Ok(t.mean_all().and_then(|v| v.to_scalar::<f32>()).map_err(ce)? as f64) };
    Ok(((s(&loss)?, s(&mse)?, s(&geo)?), fb.padded_to_frames(&g, nf, nj)))
}

/// [`loss_grad`] written out: the same loss (masked MSE over all 13 channels, times the sample's weight
/// when given, plus `lambda_geo` times the geodesic angle between de-normalised 6D rotations,
/// `anytop-reference.md` §4.2) and its gradient with respect to `pred`, computed per element in f64
/// without building a graph. The reported MSE is unweighted; the loss is weighted.
pub fn loss_grad_direct(fb: &fast::Batch, pred: &[f32], batch: &Batch, lambda_geo: f64, mse_weights: Option<&[f64]>) -> Result<(LossValues, Vec<f32>)> {
    let ce = |e: candle_core::Error| Error::compute("training loss failed", e);
    let (nb, nf, nj, fl) = batch.x0.dims4().map_err(ce)?;
    let x0: Vec<f32> = batch.x0.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?;
    let mean: Vec<f32> = batch.mean.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?;
    let std: Vec<f32> = batch.std.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?;
    if fb.samples.len() != nb || fl != fb.feature_len || pred.len() != fb.frame_rows * fl {
        return Err(Error::invalid("training loss: prediction and batch do not match"));
    }
    let mut grad = vec![0f32; pred.len()];
    if mse_weights.is_some_and(|w| w.len() != nb) {
        return Err(Error::invalid("training loss: one MSE weight per sample expected"));
    }
    let (mut mse_sum, mut weighted_sum, mut geo_sum) = (0f64, 0f64, 0f64);
    let inv_b = 1.0 / nb as f64;
    for (b, s) in fb.samples.iter().enumerate() {
        let (len, n) = (s.frames.min(nf), s.joints.min(nj));
        let weight = mse_weights.map_or(1.0, |w| w[b]);
        let (wm, wg) = (1.0 / (len * n * fl) as f64, 1.0 / (len * n) as f64);
        let (mut mse, mut geo) = (0f64, 0f64);
        for f in 0..len {
            for j in 0..n {
                let pr = (s.frow0 + f * s.joints + j) * fl;
                let xr = ((b * nf + f) * nj + j) * fl;
                let sr = (b * nj + j) * fl;
                let p = &pred[pr..pr + fl];
                let g = &mut grad[pr..pr + fl];
                for c in 0..fl {
                    let e = p[c] as f64 - x0[xr + c] as f64;
                    mse += e * e;
                    g[c] = (2.0 * e * wm * weight * inv_b) as f32;
                }
                if fl >= 9 {
                    let de = |v: &[f32], c: usize| v[c] as f64 * std[sr + c] as f64 + mean[sr + c] as f64;
                    let rp: [f64; 6] = std::array::from_fn(|k| de(p, 3 + k));
                    let rg: [f64; 6] = std::array::from_fn(|k| de(&x0[xr..], 3 + k));
                    let (theta, d6) = geodesic_and_grad(&rp, &rg);
                    geo += theta;
                    let up = lambda_geo * wg * inv_b;
                    for k in 0..6 {
                        g[3 + k] += (up * d6[k] * std[sr + 3 + k] as f64) as f32;
                    }
                }
            }
        }
        mse_sum += mse * wm;
        weighted_sum += mse * wm * weight;
        geo_sum += geo * wg;
    }
    let (mse, weighted, geo) = (mse_sum * inv_b, weighted_sum * inv_b, geo_sum * inv_b);
    Ok(((weighted + lambda_geo * geo, mse, geo), grad))
}

/// Gram–Schmidt columns of a 6D rotation (`rotation_6d_to_matrix_safe`: norms with +1e-8).
#[allow(clippy::type_complexity)]
fn gram_schmidt(x: &[f64; 6]) -> ([f64; 3], [f64; 3], [f64; 3], f64, f64, f64, [f64; 3]) {
    let dot = |a: &[f64; 3], b: &[f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let a1 = [x[0], x[1], x[2]];
    let a2 = [x[3], x[4], x[5]];
    let n1 = (dot(&a1, &a1) + 1e-8).sqrt();
    let b1 = a1.map(|v| v / n1);
    let proj = dot(&b1, &a2);
    let u = [a2[0] - b1[0] * proj, a2[1] - b1[1] * proj, a2[2] - b1[2] * proj];
    let n2 = (dot(&u, &u) + 1e-8).sqrt();
    let b2 = u.map(|v| v / n2);
    (b1, b2, cross(&b1, &b2), n1, n2, proj, a2)
}

fn cross(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// The geodesic angle between the rotations of two 6D vectors and its gradient with respect to the first:
/// `theta = acos(clamp((tr(Rp^T Rg) - 1) / 2, -1 + 1e-6, 1 - 1e-6))`.
fn geodesic_and_grad(p: &[f64; 6], q: &[f64; 6]) -> (f64, [f64; 6]) {
    let dot = |a: &[f64; 3], b: &[f64; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let (b1, b2, b3, n1, n2, proj, a2) = gram_schmidt(p);
    let (g1, g2, g3, ..) = gram_schmidt(q);
    let tr = dot(&b1, &g1) + dot(&b2, &g2) + dot(&b3, &g3);
    let cos = (tr - 1.0) / 2.0;
    let lim = 1.0 - 1e-6;
    let clamped = cos.clamp(-lim, lim);
    let theta = (clamped as f32).acos() as f64;
    if cos <= -lim || cos >= lim {
        return (theta, [0.0; 6]);
    }
    let u = -1.0 / (1.0 - clamped * clamped).sqrt() * 0.5; // d theta / d tr
    let s3 = g3.map(|v| v * u);
    // tr = b1·g1 + b2·g2 + (b1 x b2)·g3
    let c1 = cross(&b2, &s3);
    let c2 = cross(&s3, &b1);
    let gb1: [f64; 3] = std::array::from_fn(|k| u * g1[k] + c1[k]);
    let gb2: [f64; 3] = std::array::from_fn(|k| u * g2[k] + c2[k]);
    // b2 = u2 / n2, u2 = a2 - b1 (b1·a2)
    let yg = dot(&b2, &gb2);
    let gu: [f64; 3] = std::array::from_fn(|k| (gb2[k] - b2[k] * yg) / n2);
    let b1gu = dot(&b1, &gu);
    let da2: [f64; 3] = std::array::from_fn(|k| gu[k] - b1[k] * b1gu);
    let gb1t: [f64; 3] = std::array::from_fn(|k| gb1[k] - proj * gu[k] - a2[k] * b1gu);
    // b1 = a1 / n1
    let yg1 = dot(&b1, &gb1t);
    let da1: [f64; 3] = std::array::from_fn(|k| (gb1t[k] - b1[k] * yg1) / n1);
    (theta, [da1[0], da1[1], da1[2], da2[0], da2[1], da2[2]])
}

/// AdamW over a flat parameter buffer (the same update as [`super::AdamW`], fused and parallel), with
/// its moments saved under the same names (`m.<param>`, `v.<param>`).
pub struct FlatAdamW {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub t: u64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
    /// Tensors whose moments started after the run's first step (turned on by a resume), in the layout's
    /// order: their bias correction counts their own steps, `t − start`, as a fresh Adam would. Saved as
    /// `t0.<param>`.
    pub late: Vec<LateStart>,
}

/// A tensor of the flat buffer, `[offset, offset + len)`, whose moments started at step `start`.
#[derive(Clone, Debug, PartialEq)]
pub struct LateStart {
    pub name: String,
    pub offset: usize,
    pub len: usize,
    pub start: u64,
}

impl FlatAdamW {
    pub fn new(lr: f64, weight_decay: f64, len: usize) -> Self {
        FlatAdamW { lr, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay, t: 0, m: vec![0.0; len], v: vec![0.0; len], late: Vec::new() }
    }

    pub fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        self.t += 1;
        // the buffer in spans of one step count each: the late tensors' own, the run's between them (`late`
        // is in the layout's order, by offset)
        let mut spans = Vec::with_capacity(2 * self.late.len() + 1);
        let mut at = 0;
        for l in &self.late {
            spans.push((at, l.offset, self.t));
            spans.push((l.offset, l.offset + l.len, self.t - l.start.min(self.t - 1)));
            at = l.offset + l.len;
        }
        spans.push((at, params.len(), self.t));
        for (a, b, t) in spans.into_iter().filter(|(a, b, _)| a < b) {
            self.update(&mut params[a..b], &grads[a..b], a, t);
        }
    }

    /// The AdamW update of `params` (the flat buffer from `offset` on) with bias correction for step `t`.
    fn update(&mut self, params: &mut [f32], grads: &[f32], offset: usize, t: u64) {
        let (b1, b2) = (self.beta1 as f32, self.beta2 as f32);
        let c1 = (1.0 - self.beta1.powi(t as i32)) as f32;
        let c2 = (1.0 - self.beta2.powi(t as i32)) as f32;
        let (lr, eps) = (self.lr as f32, self.eps as f32);
        let decay = (1.0 - self.lr * self.weight_decay) as f32;
        let n = params.len();
        let (m, v) = (&mut self.m[offset..offset + n], &mut self.v[offset..offset + n]);
        const CH: usize = 1 << 14;
        params.par_chunks_mut(CH).zip(grads.par_chunks(CH)).zip(m.par_chunks_mut(CH).zip(v.par_chunks_mut(CH))).for_each(|((p, g), (m, v))| {
            for i in 0..p.len() {
                let gi = g[i];
                m[i] = b1 * m[i] + (1.0 - b1) * gi;
                v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
                let update = (m[i] / c1) / ((v[i] / c2).sqrt() + eps);
                p[i] = p[i] * decay - lr * update;
            }
        });
    }

    /// Moments as named tensors, and the late tensors' start steps (`t0.<param>`, u32).
    pub fn tensors(&self, model: &FastModel) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (k, t) in model.named_tensors(&self.m)? {
            out.insert(format!("m.{k}"), t);
        }
        for (k, t) in model.named_tensors(&self.v)? {
            out.insert(format!("v.{k}"), t);
        }
        for l in &self.late {
            let t = Tensor::new(&[l.start as u32], &candle_core::Device::Cpu).map_err(|e| Error::compute("an optimizer start step", e))?;
            out.insert(format!("t0.{}", l.name), t);
        }
        Ok(out)
    }

    /// Restore the moments saved by [`FlatAdamW::tensors`] (or by the candle [`super::AdamW`]).
    pub fn restore(&mut self, model: &FastModel, tensors: &HashMap<String, Tensor>, t: u64, what: &std::path::Path) -> Result<()> {
        let w = what.display().to_string();
        let mut moments = Vec::new();
        for prefix in ["m", "v"] {
            let mut get = |name: &str| -> Option<(Vec<usize>, Vec<f32>)> {
                let x = tensors.get(&format!("{prefix}.{name}"))?;
                Some((x.dims().to_vec(), x.flatten_all().and_then(|x| x.to_vec1::<f32>()).ok()?))
            };
            moments.push(model.layout.gather(&mut get, &w).map_err(|e| e.in_file(what))?);
        }
        self.v = moments.pop().unwrap_or_default();
        self.m = moments.pop().unwrap_or_default();
        self.t = t;
        // tensors the file has no moments for start now; those that started late earlier keep their start
        self.late.clear();
        for e in &model.layout.entries {
            let start = match (tensors.contains_key(&format!("m.{}", e.name)), tensors.get(&format!("t0.{}", e.name))) {
                (false, _) => Some(t),
                (true, Some(s)) => {
                    Some(s.to_vec1::<u32>().ok().filter(|v| v.len() == 1).map(|v| v[0]).ok_or_else(|| Error::file(what, format!("t0.{} is not one u32 step", e.name)))? as u64)
                }
                (true, None) => None,
            };
            if let Some(start) = start.filter(|&s| s > 0) {
                self.late.push(LateStart { name: e.name.clone(), offset: e.offset, len: e.len, start });
            }
        }
        Ok(())
    }
}

/// Everything one fast training run keeps across steps.
pub struct FastTrainer {
    pub model: FastModel,
    pub opt: FlatAdamW,
    pub ws: fast::Workspace,
    grads: Vec<f32>,
}

impl FastTrainer {
    pub fn new(model: FastModel, lr: f64, weight_decay: f64) -> Self {
        let n = model.layout.len;
        FastTrainer { model, opt: FlatAdamW::new(lr, weight_decay, n), ws: fast::Workspace::new(), grads: vec![0.0; n] }
    }

    /// One optimisation step (the fast counterpart of [`super::train_step`]), dropout drawn from `drop_seed`.
    pub fn step(&mut self, step: &super::StepInputs, drop_seed: u64) -> Result<LossValues> {
        let super::StepInputs { diff, batch, t, noise, lambda_geo, mse_weights } = *step;
        let ce = |e: candle_core::Error| Error::compute("training step failed", e);
        let cfg = &self.model.config;
        let mut fb = fast::profile::timed(14, || {
            let x_t = diff.q_sample(&batch.x0, t, noise).map_err(ce)?;
            let ts: Vec<u32> = t.iter().map(|&i| diff.timestep_map[i]).collect();
            fast::Batch::from_padded(&x_t, &ts, &batch.cond, cfg.d_max, cfg.num_relations)
        })?;
        if cfg.self_condition && super::self_conditioned_step(drop_seed) {
            // the network's own estimate from the same input, without gradient, becomes its condition
            self.model.forward(&mut self.ws, &fb, fast::Pass::default())?;
            fb.set_self_condition(self.ws.x0().to_vec());
        }
        let drop = (cfg.dropout > 0.0).then_some(fast::DropSpec { p: cfg.dropout, seed: drop_seed });
        self.model.forward(&mut self.ws, &fb, fast::Pass { drop, store: true, ..Default::default() })?;
        let (losses, dx0) = fast::profile::timed(15, || loss_grad_direct(&fb, self.ws.x0(), batch, lambda_geo, mse_weights))?;
        self.model.backward(&mut self.ws, &fb, drop, &dx0, &mut self.grads)?;
        fast::profile::timed(16, || self.opt.step(&mut self.model.params, &self.grads));
        Ok(losses)
    }
}
