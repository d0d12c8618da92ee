//! Training batches: the balanced sampler (every skeleton equally likely, clips uniform within it), random
//! crops, online topology augmentation, normalisation, and padding to the batch's joint maximum.

use crate::augment::{self, Kind, Sample};
use crate::dataset::SkeletonCond;
use crate::model::Conditions;
use candle_core::{Device, Result, Tensor};
use ndarray::{s, Array2, Array3};
use rand::Rng;

/// One skeleton's training material.
pub struct SkeletonData {
    pub cond: SkeletonCond,
    pub clips: Vec<Array3<f32>>,
    /// `J x E` joint-name embeddings.
    pub names: Array2<f32>,
}

/// A collated batch.
pub struct Batch {
    /// `(B, F, J, 13)` normalised clean motion, zero-padded.
    pub x0: Tensor,
    pub cond: Conditions,
    /// `(B, 1, J, 13)` mean and std (+1e-6) for de-normalising (padding: mean 0, std 1).
    pub mean: Tensor,
    pub std: Tensor,
}

/// Draw one training sample: skeleton, clip, crop, augmentation. Returns the (possibly augmented) sample,
/// its valid length, crop start.
pub fn draw<R: Rng>(data: &[SkeletonData], crop: usize, augment_on: bool, rng: &mut R) -> crate::Result<(Sample, usize, usize)> {
    let sk = &data[rng.random_range(0..data.len())];
    let clip = &sk.clips[rng.random_range(0..sk.clips.len())];
    let nf = clip.shape()[0];
    let start = if nf > crop { rng.random_range(0..=nf - crop) } else { 0 };
    let len = crop.min(nf);
    let c = &sk.cond;
    let sample = Sample {
        name: c.name.clone(),
        joint_names: c.joint_names.clone(),
        parents: c.parents.clone(),
        motion: clip.slice(s![start..start + len, .., ..]).to_owned(),
        tpos: c.tpos_first_frame.clone(),
        offsets: c.offsets.clone(),
        mean: c.mean.clone(),
        std: c.std.clone(),
        name_embeddings: Some(sk.names.clone()),
        foot_joints: c.foot_joints.clone(),
    };
    let sample = if augment_on {
        // none / remove / add, uniformly, as the reference
        augment::random_augment(&sample, &[Kind::Remove, Kind::Add], true, false, rng)?.0
    } else {
        sample
    };
    Ok((sample, len, start))
}

/// Normalise and pad samples into a batch of `crop` frames and the batch's maximum joint count.
pub fn collate(samples: &[(Sample, usize, usize)], crop: usize, d_max: usize, device: &Device) -> Result<Batch> {
    let b = samples.len();
    let nj = samples.iter().map(|s| s.0.parents.len()).max().unwrap_or(1);
    let e = samples[0].0.name_embeddings.as_ref().map(|n| n.ncols()).unwrap_or(0);
    let mut x0 = vec![0f32; b * crop * nj * 13];
    let mut tpos = vec![0f32; b * nj * 13];
    let mut names = vec![0f32; b * nj * e];
    let mut dist = vec![0u32; b * nj * nj];
    let mut rel = vec![0u32; b * nj * nj];
    let mut mean = vec![0f32; b * nj * 13];
    let mut std = vec![1f32; b * nj * 13];
    let (mut n_joints, mut lengths, mut crop_start) = (Vec::new(), Vec::new(), Vec::new());
    for (k, (s, len, start)) in samples.iter().enumerate() {
        let j = s.parents.len();
        for jj in 0..j {
            for c in 0..13 {
                let (m, sd) = (s.mean[[jj, c]], s.std[[jj, c]] + 1e-6);
                mean[(k * nj + jj) * 13 + c] = m;
                std[(k * nj + jj) * 13 + c] = sd;
                let v = (s.tpos[[jj, c]] - m) / sd;
                tpos[(k * nj + jj) * 13 + c] = if v.is_finite() { v } else { 0.0 };
                for f in 0..*len {
                    let v = (s.motion[[f, jj, c]] - m) / sd;
                    x0[((k * crop + f) * nj + jj) * 13 + c] = if v.is_finite() { v } else { 0.0 };
                }
            }
            if let Some(ne) = &s.name_embeddings {
                for c in 0..e {
                    names[(k * nj + jj) * e + c] = ne[[jj, c]];
                }
            }
        }
        let topo = augment::topology(&s.parents, d_max);
        for a in 0..j {
            for bb in 0..j {
                dist[(k * nj + a) * nj + bb] = topo.distances[a * j + bb] as u32;
                rel[(k * nj + a) * nj + bb] = topo.relations[a * j + bb] as u32;
            }
        }
        n_joints.push(j);
        lengths.push(*len);
        crop_start.push(*start);
    }
    let cond = Conditions {
        tpos: Tensor::from_vec(tpos, (b, nj, 13), device)?,
        names: Tensor::from_vec(names, (b, nj, e), device)?,
        graph_dist: Tensor::from_vec(dist, (b, nj, nj), device)?,
        relations: Tensor::from_vec(rel, (b, nj, nj), device)?,
        n_joints,
        lengths,
        crop_start,
    };
    Ok(Batch {
        x0: Tensor::from_vec(x0, (b, crop, nj, 13), device)?,
        cond,
        mean: Tensor::from_vec(mean, (b, 1, nj, 13), device)?,
        std: Tensor::from_vec(std, (b, 1, nj, 13), device)?,
    })
}
