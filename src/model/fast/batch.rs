//! The ragged batch of the fast path: samples are not padded to a common joint or frame count; their
//! tokens are concatenated. Token rows of sample b are `row0 + t * J_b + j` (t = 0 the rest pose, t = f + 1
//! frame f), so the J_b tokens of one frame are contiguous (skeletal attention) and the tokens of one
//! joint are J_b rows apart (temporal attention).

use crate::model::Conditions;
use candle_core::{Device, Result, Tensor};

/// Where one sample lives in the ragged arrays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleDims {
    pub joints: usize,
    /// Valid frames F (tokens = F + 1).
    pub frames: usize,
    /// Frame offset of the crop (positional encoding).
    pub crop_start: usize,
    /// First token row.
    pub row0: usize,
    /// First frame row (`frames * joints` rows of 13 features).
    pub frow0: usize,
    /// First joint row (`joints` rows: rest pose, names).
    pub jrow0: usize,
    /// First entry of the sample's one-hot topology table (`joints x (codes + 1) x padded_joints()`).
    pub oh0: usize,
}

impl SampleDims {
    pub fn tokens(&self) -> usize {
        self.frames + 1
    }
    /// Joints rounded up to 16: the row width of the one-hot topology table and the skeletal softmax rows.
    pub fn padded_joints(&self) -> usize {
        self.joints.div_ceil(16) * 16
    }
}

/// One sample's inputs.
pub struct SampleInput<'a> {
    pub joints: usize,
    pub frames: usize,
    pub crop_start: usize,
    pub timestep: u32,
    /// `(F, J, 13)` noisy motion, row-major.
    pub x: &'a [f32],
    /// `(J, 13)` normalised rest pose.
    pub tpos: &'a [f32],
    /// `(J, E)` joint-name embeddings.
    pub names: &'a [f32],
    /// `(J, J)` graph distances (clipped by the model to `d_max`) and relation codes.
    pub dist: &'a [u32],
    pub rel: &'a [u32],
}

/// A batch of samples of any sizes.
#[derive(Clone, Debug, Default)]
pub struct Batch {
    pub samples: Vec<SampleDims>,
    /// Total token rows N.
    pub tokens: usize,
    /// Total frame rows (Σ F_b J_b).
    pub frame_rows: usize,
    /// Total joint rows (Σ J_b).
    pub joint_rows: usize,
    pub feature_len: usize,
    pub text_dim: usize,
    /// `(frame_rows, 13)` noisy motion.
    pub x: Vec<f32>,
    /// `(frame_rows, 13)` the previous x0 estimate of a self-conditioned model; empty reads as zeros.
    pub x_self: Vec<f32>,
    pub timesteps: Vec<u32>,
    /// `(joint_rows, 13)`, `(joint_rows, E)`.
    pub tpos: Vec<f32>,
    pub names: Vec<f32>,
    /// Per sample and query joint i, per code a, per key joint k (padded to 16): 1 where the graph
    /// distance of (i, k) clipped to `d_max` is a (`a <= d_max`), where their relation is
    /// `a - d_max - 1` (the next `num_relations` rows), and in the last row where k is padding. The
    /// skeletal attention's topology bias is this table times the per-token coefficients.
    pub onehot: Vec<f32>,
    /// `(b, t, j)` of every token row.
    pub coords: Vec<[u32; 3]>,
}

impl Batch {
    /// Build from per-sample inputs; `d_max` clips the distances, `num_relations` bounds the codes.
    pub fn new(inputs: &[SampleInput], feature_len: usize, text_dim: usize, d_max: usize, num_relations: usize) -> crate::Result<Batch> {
        let mut b = Batch { feature_len, text_dim, ..Default::default() };
        for (k, s) in inputs.iter().enumerate() {
            let (nj, nf) = (s.joints, s.frames);
            if nj == 0 || nf == 0 {
                return Err(crate::Error::invalid(format!("sample {k}: {nj} joints, {nf} frames")));
            }
            if s.x.len() != nf * nj * feature_len || s.tpos.len() != nj * feature_len || s.names.len() != nj * text_dim || s.dist.len() != nj * nj || s.rel.len() != nj * nj {
                return Err(crate::Error::invalid(format!("sample {k}: input sizes do not match {nj} joints x {nf} frames")));
            }
            if let Some(&r) = s.rel.iter().find(|&&r| r as usize >= num_relations) {
                return Err(crate::Error::invalid(format!("sample {k}: relation code {r} >= {num_relations}")));
            }
            if d_max + 1 + num_relations > 31 {
                return Err(crate::Error::invalid(format!("d_max {d_max} and {num_relations} relations: the fast path takes at most 31 codes")));
            }
            let dims = SampleDims { joints: nj, frames: nf, crop_start: s.crop_start, row0: b.tokens, frow0: b.frame_rows, jrow0: b.joint_rows, oh0: b.onehot.len() };
            for t in 0..=nf {
                for j in 0..nj {
                    b.coords.push([k as u32, t as u32, j as u32]);
                }
            }
            b.tokens += (nf + 1) * nj;
            b.frame_rows += nf * nj;
            b.joint_rows += nj;
            b.x.extend_from_slice(s.x);
            b.tpos.extend_from_slice(s.tpos);
            b.names.extend_from_slice(s.names);
            let jp = dims.padded_joints();
            let (nd, na) = (d_max + 1, d_max + 1 + num_relations);
            let base = b.onehot.len();
            b.onehot.resize(base + nj * (na + 1) * jp, 0.0);
            for i in 0..nj {
                let t = &mut b.onehot[base + i * (na + 1) * jp..base + (i + 1) * (na + 1) * jp];
                for k in 0..nj {
                    let dcode = (s.dist[i * nj + k] as usize).min(d_max);
                    t[dcode * jp + k] = 1.0;
                    t[(nd + s.rel[i * nj + k] as usize) * jp + k] = 1.0;
                }
                for k in nj..jp {
                    t[na * jp + k] = 1.0;
                }
            }
            b.timesteps.push(s.timestep);
            b.samples.push(dims);
        }
        Ok(b)
    }

    /// From the candle model's padded inputs: `x (B, F, J, 13)`, per-sample valid joints and frames.
    pub fn from_padded(x: &Tensor, timesteps: &[u32], c: &Conditions, d_max: usize, num_relations: usize) -> crate::Result<Batch> {
        let ce = |e: candle_core::Error| crate::Error::compute("fast path inputs", e);
        let (nb, nf, nj, fl) = x.dims4().map_err(ce)?;
        let e = c.names.dim(2).map_err(ce)?;
        let xv: Vec<f32> = x.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?;
        let tp: Vec<f32> = c.tpos.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?;
        let nm: Vec<f32> = c.names.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?;
        let dist: Vec<u32> = c.graph_dist.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?;
        let rel: Vec<u32> = c.relations.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?;
        let mut per = Vec::new();
        for s in 0..nb {
            let (j, f) = (c.n_joints[s].min(nj), c.lengths[s].min(nf));
            let mut xs = Vec::with_capacity(f * j * fl);
            for fr in 0..f {
                let base = ((s * nf + fr) * nj) * fl;
                xs.extend_from_slice(&xv[base..base + j * fl]);
            }
            let tps = tp[s * nj * fl..(s * nj + j) * fl].to_vec();
            let nms = nm[s * nj * e..(s * nj + j) * e].to_vec();
            let mut ds = Vec::with_capacity(j * j);
            let mut rs = Vec::with_capacity(j * j);
            for a in 0..j {
                ds.extend_from_slice(&dist[(s * nj + a) * nj..(s * nj + a) * nj + j]);
                rs.extend_from_slice(&rel[(s * nj + a) * nj..(s * nj + a) * nj + j]);
            }
            per.push((j, f, c.crop_start.get(s).copied().unwrap_or(0), timesteps[s], xs, tps, nms, ds, rs));
        }
        let inputs: Vec<SampleInput> = per
            .iter()
            .map(|(j, f, cs, t, xs, tps, nms, ds, rs)| SampleInput { joints: *j, frames: *f, crop_start: *cs, timestep: *t, x: xs, tpos: tps, names: nms, dist: ds, rel: rs })
            .collect();
        let mut b = Batch::new(&inputs, fl, e, d_max, num_relations)?;
        if let Some(prev) = &c.x_self {
            if prev.dims() != x.dims() {
                return Err(crate::Error::invalid(format!("the previous x0 estimate has shape {:?}, the motion {:?}", prev.dims(), x.dims())));
            }
            b.x_self = b.padded_to_frames(&prev.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?, nf, nj);
        }
        Ok(b)
    }

    /// Set the previous x0 estimate a self-conditioned model sees, `(frame_rows, 13)` rows (an empty vector
    /// reads as zeros); the forward pass refuses rows that do not match the motion's.
    pub fn set_self_condition(&mut self, rows: Vec<f32>) {
        self.x_self = rows;
    }

    /// Replace the noisy motion (same shapes), e.g. at every denoising step.
    pub fn set_motion(&mut self, x: &[f32], timesteps: &[u32]) {
        self.x.copy_from_slice(x);
        self.timesteps.copy_from_slice(timesteps);
    }

    /// Frame rows `(frame_rows, 13)` as a padded `(B, nf, nj, 13)` tensor (zeros in padding); `nf`, `nj`
    /// at least the batch's largest sample.
    pub fn frames_to_padded(&self, rows: &[f32], nf: usize, nj: usize, device: &Device) -> Result<Tensor> {
        let fl = self.feature_len;
        let mut out = vec![0f32; self.samples.len() * nf * nj * fl];
        for (k, s) in self.samples.iter().enumerate() {
            for f in 0..s.frames {
                let src = (s.frow0 + f * s.joints) * fl;
                let dst = ((k * nf + f) * nj) * fl;
                out[dst..dst + s.joints * fl].copy_from_slice(&rows[src..src + s.joints * fl]);
            }
        }
        Tensor::from_vec(out, (self.samples.len(), nf, nj, fl), device)
    }

    /// The largest sample's frames and joints.
    pub fn max_dims(&self) -> (usize, usize) {
        (self.samples.iter().map(|s| s.frames).max().unwrap_or(0), self.samples.iter().map(|s| s.joints).max().unwrap_or(0))
    }

    /// Token rows `(tokens, D)` as a padded `(B, T_max, J_max, D)` tensor.
    pub fn tokens_to_padded(&self, rows: &[f32], d: usize, device: &Device) -> Result<Tensor> {
        let nt = self.samples.iter().map(|s| s.tokens()).max().unwrap_or(0);
        let nj = self.samples.iter().map(|s| s.joints).max().unwrap_or(0);
        let mut out = vec![0f32; self.samples.len() * nt * nj * d];
        for (k, s) in self.samples.iter().enumerate() {
            for t in 0..s.tokens() {
                let src = (s.row0 + t * s.joints) * d;
                let dst = ((k * nt + t) * nj) * d;
                out[dst..dst + s.joints * d].copy_from_slice(&rows[src..src + s.joints * d]);
            }
        }
        Tensor::from_vec(out, (self.samples.len(), nt, nj, d), device)
    }

    /// The frame rows of a padded `(B, nf, nj, 13)` array (the inverse of [`Batch::frames_to_padded`]).
    pub fn padded_to_frames(&self, padded: &[f32], nf: usize, nj: usize) -> Vec<f32> {
        let fl = self.feature_len;
        let mut out = vec![0f32; self.frame_rows * fl];
        for (k, s) in self.samples.iter().enumerate() {
            for f in 0..s.frames {
                let dst = (s.frow0 + f * s.joints) * fl;
                let src = ((k * nf + f) * nj) * fl;
                out[dst..dst + s.joints * fl].copy_from_slice(&padded[src..src + s.joints * fl]);
            }
        }
        out
    }
}
