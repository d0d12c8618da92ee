//! Training batches: the balanced sampler (every skeleton equally likely, its clips uniform or in proportion
//! to their frames or to the square root of their frames), random crops, online topology augmentation,
//! normalisation, and padding to the batch's joint maximum.

use super::{ClipSampling, FramePositions};
use crate::augment::{self, Kind, Sample};
use crate::dataset::SkeletonCond;
use crate::model::Conditions;
use candle_core::{Device, Result, Tensor};
use ndarray::{s, Array2, Array3};
use rand::distr::weighted::WeightedIndex;
use rand::Rng;

/// One skeleton's training material. The clips are fixed at [`SkeletonData::new`] (read them with
/// [`SkeletonData::clips`]): their loop flags and draw weights are derived from them there.
pub struct SkeletonData {
    pub cond: SkeletonCond,
    clips: Vec<Array3<f32>>,
    /// Per clip: whether it loops ([`crate::motion::cycle::is_loop`]).
    loops: Vec<bool>,
    /// Per clip: the clips that can follow it ([`crate::motion::cycle::continues`]).
    successors: Vec<Vec<usize>>,
    /// `J x E` joint-name embeddings.
    pub names: Array2<f32>,
    /// Clip indices weighted by frames and by their square root ([`ClipSampling`]), built once.
    by_frames: WeightedIndex<usize>,
    by_sqrt_frames: WeightedIndex<f64>,
}

impl SkeletonData {
    /// Fails when the clips have no frames at all (the dataset loader rejects empty clips).
    pub fn new(cond: SkeletonCond, clips: Vec<Array3<f32>>, names: Array2<f32>) -> std::result::Result<Self, rand::distr::weighted::Error> {
        let successors = crate::motion::cycle::successors(&clips.iter().map(|c| c.view()).collect::<Vec<_>>());
        // a clip loops when it can follow itself (`is_loop`)
        let loops = successors.iter().enumerate().map(|(i, next)| next.contains(&i)).collect();
        let frames = || clips.iter().map(|c| c.shape()[0]);
        let by_frames = WeightedIndex::new(frames())?;
        let by_sqrt_frames = WeightedIndex::new(frames().map(|f| (f as f64).sqrt()))?;
        Ok(SkeletonData { cond, clips, loops, successors, names, by_frames, by_sqrt_frames })
    }

    /// The skeleton's clips, `(frames, J, 13)` each.
    pub fn clips(&self) -> &[Array3<f32>] {
        &self.clips
    }

    /// Per clip: whether it loops ([`crate::motion::cycle::is_loop`]).
    pub fn loops(&self) -> &[bool] {
        &self.loops
    }

    /// Per clip: the clips that can follow it without a jump ([`crate::motion::cycle::continues`]).
    pub fn successors(&self) -> &[Vec<usize>] {
        &self.successors
    }

    /// The index of the clip a crop is cut from.
    fn draw_clip<R: Rng>(&self, clips: ClipSampling, rng: &mut R) -> usize {
        match clips {
            ClipSampling::Uniform => rng.random_range(0..self.clips.len()),
            ClipSampling::Frames => rng.sample(&self.by_frames),
            ClipSampling::SqrtFrames => rng.sample(&self.by_sqrt_frames),
        }
    }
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

/// One drawn training sample.
pub struct Drawn {
    /// The (possibly augmented) sample.
    pub sample: Sample,
    /// Valid frames and crop start.
    pub len: usize,
    pub start: usize,
    /// Position of the crop's first frame in the temporal positional encoding ([`FramePositions`]).
    pub position: usize,
    /// The skeleton's stored `(graph distances, relations)` (`J x J`, from the dataset) when the sample was
    /// not augmented; an augmented sample's topology is recomputed.
    pub stored_topology: Option<(Array2<f32>, Array2<f32>)>,
}

/// How training crops are cut.
#[derive(Clone, Copy, Debug)]
pub struct Crops {
    /// Frames of a crop (shorter clips give shorter crops unless they loop and `wrap_loops` is on).
    pub frames: usize,
    pub positions: FramePositions,
    /// A looping clip gives full crops from any start, wrapping past its end
    /// ([`crate::motion::cycle::wrapped_crop`]).
    pub wrap_loops: bool,
    /// How the skeleton's clip is chosen.
    pub clips: ClipSampling,
    /// A clip that another can follow is followed by such clips of its skeleton (each drawn uniformly among
    /// those that start where it ends, [`SkeletonData::successors`]) until the sequence fills the window
    /// `sample` generates or a clip that none can follow ends it, and the crop is cut from the sequence
    /// ([`crate::motion::cycle::chained_crop`]). With `wrap_loops` too, chaining wins for the clips it
    /// applies to (a looping clip is its own successor).
    pub chain: bool,
}

/// Draw one training sample: skeleton, clip, crop, its frame positions, augmentation.
pub fn draw<R: Rng>(data: &[SkeletonData], crops: Crops, augment_on: bool, rng: &mut R) -> crate::Result<Drawn> {
    let Crops { frames: crop, positions, wrap_loops, clips, chain } = crops;
    let sk = &data[rng.random_range(0..data.len())];
    let ci = sk.draw_clip(clips, rng);
    if chain && !sk.successors[ci].is_empty() {
        return chained(sk, ci, crops, augment_on, rng);
    }
    let clip = &sk.clips[ci];
    let nf = clip.shape()[0];
    let wrap = wrap_loops && sk.loops[ci];
    let start = if wrap {
        rng.random_range(0..nf)
    } else if nf > crop {
        rng.random_range(0..=nf - crop)
    } else {
        0
    };
    let len = if wrap { crop } else { crop.min(nf) };
    let motion = if wrap { crate::motion::cycle::wrapped_crop(clip.view(), &sk.cond.parents, start, len) } else { clip.slice(s![start..start + len, .., ..]).to_owned() };
    let position = position(positions, start, len, rng);
    finish(sk, motion, len, start, position, augment_on, rng)
}

/// Where a crop of `len` frames cut at `start` sits on the positional encoding's frame axis.
fn position<R: Rng>(positions: FramePositions, start: usize, len: usize, rng: &mut R) -> usize {
    match positions {
        FramePositions::Crop => start,
        FramePositions::Random => rng.random_range(0..=crate::sample::WINDOW_FRAMES.saturating_sub(len)),
    }
}

/// [`draw`] for a chain of clips that starts with `first` ([`Crops::chain`]): the crop
/// starts anywhere in the sequence's first [`crate::sample::WINDOW_FRAMES`] frames, at that position.
fn chained<R: Rng>(sk: &SkeletonData, first: usize, crops: Crops, augment_on: bool, rng: &mut R) -> crate::Result<Drawn> {
    let window = crate::sample::WINDOW_FRAMES.max(crops.frames);
    let mut order = vec![first];
    let mut total = sk.clips[first].shape()[0];
    while total < window {
        let after = &sk.successors[*order.last().expect("one clip")];
        if after.is_empty() {
            break;
        }
        let next = after[rng.random_range(0..after.len())];
        total += sk.clips[next].shape()[0];
        order.push(next);
    }
    let reach = total.min(window);
    let start = if reach > crops.frames { rng.random_range(0..=reach - crops.frames) } else { 0 };
    let views: Vec<_> = order.iter().map(|&i| sk.clips[i].view()).collect();
    let motion = crate::motion::cycle::chained_crop(&views, &sk.cond.parents, start, crops.frames);
    let len = motion.shape()[0];
    let position = position(crops.positions, start, len, rng);
    finish(sk, motion, len, start, position, augment_on, rng)
}

/// The drawn sample of `motion` (a crop of `sk`'s clips), augmented when `augment_on`.
fn finish<R: Rng>(sk: &SkeletonData, motion: Array3<f32>, len: usize, start: usize, position: usize, augment_on: bool, rng: &mut R) -> crate::Result<Drawn> {
    let c = &sk.cond;
    let sample = Sample {
        name: c.name.clone(),
        joint_names: c.joint_names.clone(),
        parents: c.parents.clone(),
        motion,
        tpos: c.tpos_first_frame.clone(),
        offsets: c.offsets.clone(),
        mean: c.mean.clone(),
        std: c.std.clone(),
        name_embeddings: Some(sk.names.clone()),
        foot_joints: c.foot_joints.clone(),
    };
    let (sample, augmented) = if augment_on {
        // none / remove / add, uniformly, as the reference
        let (s, kind) = augment::random_augment(&sample, &[Kind::Remove, Kind::Add], true, false, rng)?;
        (s, kind != "none")
    } else {
        (sample, false)
    };
    let stored_topology = (!augmented).then(|| (c.graph_distances.clone(), c.joint_relations.clone()));
    Ok(Drawn { sample, len, start, position, stored_topology })
}

/// Normalise and pad samples into a batch of `crop` frames and the batch's maximum joint count.
/// Features per joint and frame.
const FL: usize = crate::motion::FEATURE_LEN;

/// Graph distances are clipped at the model's `d_max` (the dataset's are clipped at `preprocess --d-max`).
pub fn collate(samples: &[Drawn], crop: usize, d_max: usize, device: &Device) -> Result<Batch> {
    let b = samples.len();
    let nj = samples.iter().map(|s| s.sample.parents.len()).max().unwrap_or(1);
    let e = samples[0].sample.name_embeddings.as_ref().map(|n| n.ncols()).unwrap_or(0);
    let mut x0 = vec![0f32; b * crop * nj * FL];
    let mut tpos = vec![0f32; b * nj * FL];
    let mut names = vec![0f32; b * nj * e];
    let mut dist = vec![0u32; b * nj * nj];
    let mut rel = vec![0u32; b * nj * nj];
    let mut mean = vec![0f32; b * nj * FL];
    let mut std = vec![1f32; b * nj * FL];
    let (mut n_joints, mut lengths, mut crop_start) = (Vec::new(), Vec::new(), Vec::new());
    for (k, d) in samples.iter().enumerate() {
        let (s, len) = (&d.sample, &d.len);
        let j = s.parents.len();
        for jj in 0..j {
            for c in 0..FL {
                let (m, sd) = (s.mean[[jj, c]], s.std[[jj, c]]);
                mean[(k * nj + jj) * FL + c] = m;
                std[(k * nj + jj) * FL + c] = sd + crate::motion::STD_EPS;
                tpos[(k * nj + jj) * FL + c] = crate::motion::normalise_value(s.tpos[[jj, c]], m, sd);
                for f in 0..*len {
                    x0[((k * crop + f) * nj + jj) * FL + c] = crate::motion::normalise_value(s.motion[[f, jj, c]], m, sd);
                }
            }
            if let Some(ne) = &s.name_embeddings {
                for c in 0..e {
                    names[(k * nj + jj) * e + c] = ne[[jj, c]];
                }
            }
        }
        let (distances, relations): (Vec<u32>, Vec<u32>) = match &d.stored_topology {
            Some((gd, jr)) => (gd.iter().map(|&v| (v as u32).min(d_max as u32)).collect(), jr.iter().map(|&v| v as u32).collect()),
            None => {
                let topo = augment::topology(&s.parents, d_max);
                (topo.distances.iter().map(|&v| v as u32).collect(), topo.relations.iter().map(|&v| v as u32).collect())
            }
        };
        for a in 0..j {
            for bb in 0..j {
                dist[(k * nj + a) * nj + bb] = distances[a * j + bb];
                rel[(k * nj + a) * nj + bb] = relations[a * j + bb];
            }
        }
        n_joints.push(j);
        lengths.push(*len);
        crop_start.push(d.position);
    }
    let cond = Conditions {
        tpos: Tensor::from_vec(tpos, (b, nj, FL), device)?,
        names: Tensor::from_vec(names, (b, nj, e), device)?,
        graph_dist: Tensor::from_vec(dist, (b, nj, nj), device)?,
        relations: Tensor::from_vec(rel, (b, nj, nj), device)?,
        n_joints,
        lengths,
        crop_start,
        x_self: None,
    };
    Ok(Batch {
        x0: Tensor::from_vec(x0, (b, crop, nj, FL), device)?,
        cond,
        mean: Tensor::from_vec(mean, (b, 1, nj, FL), device)?,
        std: Tensor::from_vec(std, (b, 1, nj, FL), device)?,
    })
}
