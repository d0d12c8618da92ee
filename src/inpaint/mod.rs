//! `inpaint`: motion editing by inpainting (§4.1, §6.2 of the paper) — in-betweening (the first and last
//! part of a clip are kept, the middle generated) and body-part editing (one joint's subtree generated, the
//! rest of the body kept). At every denoising step the predicted x0 is replaced by the known motion where
//! it is kept; the output's kept frames / joints are copied from the input, so they equal it exactly, and an
//! in-between's generated frames are eased onto the kept motion at the seams ([`crate::sample::ease_seams`]).
//! A clip longer than one window ([`crate::sample::WINDOW_FRAMES`]) is edited window by window, as `sample`
//! makes long clips.
//!
//! Deviation from the reference (`sample/edit.py`): it feeds an all-zero "known" motion (the per-joint
//! mean pose after de-normalisation) instead of the input clip; here the real, normalised input is used.

use crate::error::{Error, Result};
use crate::inference::{Checkpoint, ClipInput};
use crate::sample::{generate_long, Constraint};
use candle_core::Device;
use ndarray::{Array2, Array3};

/// What is generated.
#[derive(Clone, Debug)]
pub enum Mode {
    /// Keep frames `[0, floor(prefix·F))` and `[floor(suffix·F), F)`; generate the rest, eased onto the kept
    /// motion over `ease_frames` frames at each seam ([`crate::sample::ease_seams`]; 0 = as the model gives it).
    /// With `anchor_end`, the kept end stays where the input has it ([`anchor_end`]); without, it follows the
    /// root path the model generated for the middle.
    Inbetween { keep_prefix: f64, keep_suffix: f64, ease_frames: usize, anchor_end: bool },
    /// Generate the subtrees of these joints (by name), keep every other joint.
    BodyPart { joints: Vec<String> },
}

/// `(F, J)`: true where the input is kept.
pub fn keep_mask(joint_names: &[String], parents: &[i64], frames: usize, mode: &Mode) -> Result<Array2<bool>> {
    let nj = joint_names.len();
    let mask = match mode {
        Mode::Inbetween { keep_prefix, keep_suffix, .. } => {
            if !(0.0..=1.0).contains(keep_prefix) || !(0.0..=1.0).contains(keep_suffix) || keep_prefix >= keep_suffix {
                return Err(Error::invalid(format!("--keep-prefix {keep_prefix} and --keep-suffix {keep_suffix} must satisfy 0 <= prefix < suffix <= 1")));
            }
            let a = (keep_prefix * frames as f64).floor() as usize;
            let b = (keep_suffix * frames as f64).floor() as usize;
            Array2::from_shape_fn((frames, nj), |(f, _)| f < a || f >= b)
        }
        Mode::BodyPart { joints } => {
            if joints.is_empty() {
                return Err(Error::invalid("--joints needs at least one joint name"));
            }
            let mut generated = vec![false; nj];
            for name in joints {
                let j = joint_names
                    .iter()
                    .position(|n| n == name)
                    .ok_or_else(|| Error::invalid(format!("joint '{name}' is not in the skeleton; its joints are: {}", joint_names.join(", "))))?;
                for k in crate::skeleton::subtree(parents, j) {
                    generated[k] = true;
                }
            }
            Array2::from_shape_fn((frames, nj), |(_, j)| !generated[j])
        }
    };
    let kept = mask.iter().filter(|&&k| k).count();
    if kept == 0 {
        return Err(Error::invalid("the edit keeps nothing of the input (use `anytop sample` to generate freely)"));
    }
    if kept == mask.len() {
        return Err(Error::invalid("the edit generates nothing: the kept part covers the whole clip"));
    }
    Ok(mask)
}

/// How many edits to draw and how: `num` clips from `seed`, over the full schedule or `steps` respaced
/// steps, autoguided by `guide` when given, the denoising steps reported to `progress`.
#[derive(Clone, Debug)]
pub struct Draws {
    pub num: usize,
    pub seed: u64,
    pub steps: Option<usize>,
    pub sampler: crate::diffusion::Sampler,
    pub spacing: crate::diffusion::Spacing,
    pub progress: crate::progress::Progress,
    pub guide: Option<crate::sample::Guidance>,
}

/// Default of `Mode::Inbetween::ease_frames` (a third of a second at 30 fps).
pub const DEFAULT_EASE_FRAMES: usize = 10;

/// Generate `draws.num` edits of `clip`; de-normalised `(F, J, 13)` each, kept entries copied from the input.
pub fn inpaint(ck: &Checkpoint, clip: &ClipInput, mode: &Mode, draws: &Draws, device: &Device) -> Result<Vec<Array3<f32>>> {
    let c = &clip.target.cond;
    let (nf, nj, _) = clip.motion.dim();
    if nf < 2 {
        return Err(Error::invalid("the input clip needs at least 2 frames"));
    }
    let keep = keep_mask(&c.joint_names, &c.parents, nf, mode)?;
    let g = crate::sample::Generation {
        frames: nf,
        num: draws.num,
        seed: draws.seed,
        steps: draws.steps,
        sampler: draws.sampler,
        spacing: draws.spacing,
        progress: draws.progress.clone(),
        guide: draws.guide.clone(),
    };
    let mut outs = generate_long(ck, &clip.target, &g, Some(Constraint { motion: &clip.motion, keep: &keep }), device)?;
    let generated: Vec<usize> = (0..nf).filter(|&f| !keep[[f, 0]]).collect();
    for out in outs.iter_mut() {
        if let Mode::Inbetween { ease_frames, .. } = mode {
            crate::sample::ease_seams(out, &keep, *ease_frames)?;
        }
        for f in 0..nf {
            for j in 0..nj {
                if keep[[f, j]] {
                    for k in 0..crate::motion::FEATURE_LEN {
                        out[[f, j, k]] = clip.motion[[f, j, k]];
                    }
                }
            }
        }
        if let (Mode::Inbetween { anchor_end: true, .. }, Some(&a), Some(&last)) = (mode, generated.first(), generated.last()) {
            anchor_end(out, &clip.motion, a, last + 1)?;
        }
    }
    Ok(outs)
}

/// In-betweening on a root-velocity representation: the root's path is the integral of its velocity channels,
/// so a generated middle that travels farther or less far than the input's moves the whole kept end with it
/// (the drift MDM users report for in-betweening, MDM issue 108). This bends the middle's path so that the
/// kept end starts exactly where the input has it: the world displacement `δ = p_input(b) − p_out(b)` of the
/// root at frame `b` (the first kept frame after the middle) is spread over the middle's steps `f → f + 1`,
/// `f ∈ [a, b)`, with weights `w ∝ sin²(π (f − a + ½) / (b − a))` (zero slope at both seams, so the seams'
/// speeds are kept), each step's share rotated into frame `f + 1`'s heading and added to the root's horizontal
/// velocity channels (9, 11) of frame `f`. Nothing else changes; returns `|δ|`. No-op without a kept end.
pub fn anchor_end(out: &mut Array3<f32>, input: &Array3<f32>, a: usize, b: usize) -> Result<f64> {
    let (nf, nj, fl) = out.dim();
    if input.dim() != (nf, nj, fl) {
        return Err(Error::invalid(format!("anchor_end: clip of shape {:?} against an input of {:?}", out.dim(), input.dim())));
    }
    if a >= b || b >= nf {
        return Ok(0.0);
    }
    let flat = |x: &Array3<f32>| -> Vec<f64> { x.iter().map(|&v| v as f64).collect() };
    let (heading, path) = crate::motion::recover::root_trajectory(&flat(out), nj)?;
    let (_, want) = crate::motion::recover::root_trajectory(&flat(input), nj)?;
    let delta = [want[b][0] - path[b][0], 0.0, want[b][2] - path[b][2]];
    let n = b - a;
    let w: Vec<f64> = (0..n).map(|i| (std::f64::consts::PI * (i as f64 + 0.5) / n as f64).sin().powi(2)).collect();
    let total: f64 = w.iter().sum();
    for (i, f) in (a..b).enumerate() {
        let share = w[i] / total;
        let v = heading[f + 1].rotate([delta[0] * share, 0.0, delta[2] * share]);
        out[[f, 0, 9]] += v[0] as f32;
        out[[f, 0, 11]] += v[2] as f32;
    }
    Ok((delta[0] * delta[0] + delta[2] * delta[2]).sqrt())
}

/// An edit as written: the generated entries' position and velocity channels those of the pose their
/// rotations show ([`crate::sample::posed_clip`], so the `.npy` and the BVH are one motion), the kept
/// entries the input's bit for bit.
fn posed_edit(clip: &ClipInput, out: &Array3<f32>, mode: &Mode) -> Result<Array3<f32>> {
    let c = &clip.target.cond;
    let keep = keep_mask(&c.joint_names, &c.parents, out.dim().0, mode)?;
    let mut posed = crate::sample::posed_clip(&clip.target, out)?;
    for ((f, j), &kept) in keep.indexed_iter() {
        if kept {
            posed.slice_mut(ndarray::s![f, j, ..]).assign(&clip.motion.slice(ndarray::s![f, j, ..]));
        }
    }
    Ok(posed)
}

/// One `anytop inpaint` call.
pub struct InpaintRequest {
    pub model: std::path::PathBuf,
    pub inputs: Vec<std::path::PathBuf>,
    pub skeleton: crate::inference::SkeletonSpec,
    pub mode: Mode,
    pub num: usize,
    pub seed: u64,
    pub steps: Option<usize>,
    /// Ancestral DDPM (the paper's) or DDIM.
    pub sampler: crate::diffusion::Sampler,
    pub spacing: crate::diffusion::Spacing,
    pub out: std::path::PathBuf,
    pub progress: crate::progress::Progress,
    pub device: Device,
    /// The denoiser implementation (the fast path on the CPU unless `Engine::Candle`).
    pub inference: crate::model::Inference,
    /// Autoguidance (`--guide-model DIR --guide-weight W`, [`crate::sample::Guidance`]); none by default.
    pub guide: Option<(std::path::PathBuf, f32)>,
}

/// What `anytop inpaint` wrote, and what the caller should hear about its input (e.g. resampled to the
/// model's frame rate).
pub struct InpaintReport {
    pub files: Vec<std::path::PathBuf>,
    pub warnings: Vec<String>,
}

/// `anytop inpaint`: `<stem>_inpaintNN.npy` + `.bvh` per edit.
pub fn run(req: &InpaintRequest) -> Result<InpaintReport> {
    crate::error::check_count("--num", req.num as u64, crate::sample::MAX_SAMPLES as u64)?;
    if let Some(s) = req.steps {
        crate::error::check_count("--steps", s as u64, 100_000)?;
    }
    req.sampler.validate()?;
    if let Some((_, w)) = &req.guide {
        crate::sample::check_guide_weight(*w)?;
    }
    let ck = Checkpoint::load_with(&req.model, &req.device, req.inference)?;
    let clip = crate::inference::load_clip(&ck, &req.inputs, &req.skeleton)?;
    let guide = crate::sample::load_guide(req.guide.as_ref(), &req.device, req.inference)?;
    let draws = Draws { num: req.num, seed: req.seed, steps: req.steps, sampler: req.sampler, spacing: req.spacing, progress: req.progress.clone(), guide };
    let outs = inpaint(&ck, &clip, &req.mode, &draws, &req.device)?;
    // written into a staging folder, moved into --out once complete
    let staging = crate::io::Staging::new(&req.out)?;
    let stem = req.inputs[0].file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "clip".into());
    let mut files = Vec::new();
    for (k, o) in outs.iter().enumerate() {
        let o = posed_edit(&clip, o, &req.mode)?;
        files.extend(crate::sample::write_clip(&clip.target, &o, staging.path(), &format!("{stem}_inpaint{k:02}"))?);
    }
    Ok(InpaintReport { files: staging.commit(&files)?, warnings: clip.target.warnings.clone() })
}
