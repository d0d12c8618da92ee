//! `sample`: generate motion for a skeleton — one the model was trained on (by name) or any rig given as a
//! BVH. DDIM over 25 respaced steps by default (`anytop sample`; the paper's ancestral DDPM over the 100 steps with
//! `--sampler ddpm`, [`crate::diffusion::Sampler`]), all samples
//! in one batch; writes de-normalised features (`.npy`, the format `eval` reads) and a BVH per sample with
//! the skeleton's joint names, hierarchy and rest offsets, at the dataset's frame rate. Clips longer than one
//! window come from overlapping windows ([`generate_long`]). Checkpoints, skeletons and statistics:
//! [`crate::inference`].

use crate::diffusion::{Diffusion, Sampler, Spacing};
use crate::error::{Error, Result};
use crate::inference::{conditions, denormalise, normalise, resolve_skeleton, skeleton_inputs, Checkpoint, SkeletonSpec, Target};
use crate::model::fast;
use crate::model::Denoiser;
use crate::progress::Progress;
use candle_core::{Device, Tensor};
use ndarray::{Array2, Array3};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use std::path::{Path, PathBuf};

/// Options of `anytop sample`.
#[derive(Clone, Debug)]
pub struct SampleOptions {
    pub model: PathBuf,
    /// A skeleton name known to the checkpoint, or a BVH file.
    pub skeleton: String,
    pub frames: usize,
    pub num: usize,
    pub seed: u64,
    /// Respaced sampling with this many steps (default: the full schedule).
    pub steps: Option<usize>,
    /// Ancestral DDPM (the paper's, the default) or DDIM.
    pub sampler: Sampler,
    /// Which timesteps a respaced schedule keeps (evenly spaced by default, as the reference).
    pub spacing: Spacing,
    pub out: PathBuf,
    pub stats_from: Option<String>,
    pub face_joints: Option<[String; 4]>,
    /// Also write `<stem>.gif` stick-figure previews.
    pub preview: bool,
    /// Also write `<stem>_on_rig.bvh`: the clip on the original rig's header, units and facing (needs a BVH
    /// `skeleton`).
    pub original_units: bool,
    pub progress: Progress,
    pub device: Device,
    /// The denoiser implementation and weights (the fast path on the CPU and the averaged weights unless
    /// asked otherwise).
    pub inference: crate::model::Inference,
    /// Pin the feet where the generated contact channel says they are planted ([`crate::motion::feet`])
    /// before writing.
    pub clean_feet: bool,
    /// With `clean_feet`, keep the body's path as generated: the feet are held by IK on the legs alone
    /// ([`crate::motion::feet::FootCleanup::slide_root`] off), for users who author the root motion.
    pub keep_root_path: bool,
    /// Autoguidance: a weaker model of the same data (`--guide-model`) and the weight of the step away from
    /// it (`--guide-weight`; [`Guidance`]).
    pub guide: Option<(PathBuf, f32)>,
}

/// Longest clip `sample` generates, most samples per call, and most frames in one batch (`frames × num`).
pub const MAX_FRAMES: usize = 10_000;
pub const MAX_SAMPLES: usize = 1_000;
pub const MAX_BATCH_FRAMES: usize = 200_000;
/// Largest `--guide-weight`.
pub const MAX_GUIDE_WEIGHT: f32 = 20.0;

impl SampleOptions {
    /// The options of `anytop sample --model MODEL --skeleton SKELETON --out OUT --sampler ddpm` with every
    /// other flag at its default (120 frames, 3 samples, seed 10, the paper's DDPM over the full schedule,
    /// foot clean-up on, the CPU). The command's own default sampler is DDIM with
    /// [`crate::diffusion::DDIM_DEFAULT_STEPS`] steps.
    pub fn new(model: impl Into<PathBuf>, skeleton: impl Into<String>, out: impl Into<PathBuf>) -> SampleOptions {
        SampleOptions {
            model: model.into(),
            skeleton: skeleton.into(),
            frames: 120,
            num: 3,
            seed: 10,
            steps: None,
            sampler: Sampler::Ddpm,
            spacing: Spacing::default(),
            out: out.into(),
            stats_from: None,
            face_joints: None,
            preview: false,
            original_units: false,
            progress: Progress::none(),
            device: Device::Cpu,
            inference: Default::default(),
            clean_feet: true,
            keep_root_path: false,
            guide: None,
        }
    }

    /// The foot clean-up these options ask for (`keep_root_path`: without the root slide).
    pub fn foot_cleanup(&self) -> crate::motion::feet::FootCleanup {
        crate::motion::feet::FootCleanup { slide_root: !self.keep_root_path, ..Default::default() }
    }

    /// The numeric options (`--frames`, `--num`, `--steps`); errors name the option.
    pub fn validate(&self) -> Result<()> {
        if self.frames < 2 {
            return Err(Error::invalid(format!("--frames must be at least 2, not {}", self.frames)));
        }
        crate::error::check_count("--frames", self.frames as u64, MAX_FRAMES as u64)?;
        crate::error::check_count("--num", self.num as u64, MAX_SAMPLES as u64)?;
        if self.frames * self.num > MAX_BATCH_FRAMES {
            return Err(Error::invalid(format!("--frames {} x --num {} is absurdly large: at most {MAX_BATCH_FRAMES} frames in one call", self.frames, self.num)));
        }
        if let Some(s) = self.steps {
            crate::error::check_count("--steps", s as u64, 100_000)?;
        }
        if let Some((_, w)) = &self.guide {
            check_guide_weight(*w)?;
        }
        self.sampler.validate()
    }
}

/// Resolve `--skeleton`: a known name, or a BVH processed on the fly.
pub fn resolve_target(ck: &Checkpoint, opts: &SampleOptions) -> Result<Target> {
    let spec = SkeletonSpec { skeleton: opts.skeleton.clone(), stats_from: opts.stats_from.clone(), face_joints: opts.face_joints.clone(), ..Default::default() };
    Ok(resolve_skeleton(ck, &spec)?.0)
}

/// Inpainting constraints (§4.1 of the paper): at every step the predicted x0 is replaced by the known
/// motion where `keep` is true.
pub struct Inpainting {
    /// `(F, J, 13)` normalised known motion.
    pub known: Array3<f32>,
    /// `(F, J)`: true where the motion is kept.
    pub keep: Array2<bool>,
    /// `(F, J)` weights in `[0, 1]` of the known motion where it is kept (`x0 ← w·known + (1 − w)·x0`);
    /// `None` = 1 everywhere (the kept entries come out exactly equal to the known motion).
    pub blend: Option<Array2<f32>>,
}

/// Feature channels a seam eases: the pose (positions and rotations, continued by their last step) and the
/// velocities (continued at their last value); the contact flag (channel 12) is left as generated.
const EASED_POSE: std::ops::Range<usize> = 0..9;
const EASED_VELOCITY: std::ops::Range<usize> = 9..12;

/// Ease the generated frames of one clip (`(F, J, 13)`, `x`) onto the kept ones at every temporal seam of
/// `keep` (per joint, a kept frame beside a generated one): the generated side is offset by `d` so that its
/// frame at the seam continues the kept motion, and the offset fades out over `ease` frames (at most half
/// of a generated run between two kept parts) as `d · w(i / L)`, `w(s) = 1 − 3s² + 2s³`, i.e. offset-decay
/// blending ("inertialisation") as game engines use between animations. Kept entries are not touched.
/// Linear per channel, so it may run on normalised or de-normalised features alike. Applied to the finished
/// clip: easing every denoising step's x0 instead was measured to make the model's middle jerkier (largest
/// step 6.1x the input's typical step against 4.4x on the horse walk).
pub fn ease_seams(x: &mut Array3<f32>, keep: &Array2<bool>, ease: usize) -> Result<()> {
    let (nf, nj) = keep.dim();
    if x.dim() != (nf, nj, crate::motion::FEATURE_LEN) {
        return Err(Error::invalid(format!("easing the seams: features {:?} do not fit the ({nf}, {nj}) keep mask", x.shape())));
    }
    if ease == 0 || nf < 2 {
        return Ok(());
    }
    let w = |i: usize, len: usize| {
        let s = i as f32 / len as f32;
        1.0 - 3.0 * s * s + 2.0 * s * s * s
    };
    for j in 0..nj {
        let mut f = 0;
        while f < nf {
            if keep[[f, j]] {
                f += 1;
                continue;
            }
            // a generated run [start, end) of joint j
            let (start, mut end) = (f, f);
            while end < nf && !keep[[end, j]] {
                end += 1;
            }
            f = end;
            let (before, after) = (start > 0, end < nf);
            let run = end - start;
            let len = ease.min(if before && after { run / 2 } else { run });
            if len == 0 {
                continue;
            }
            // kept frame `edge` beside the run, its kept neighbour away from the run (if kept), the run's frame at the seam
            let mut seam = |edge: usize, beyond: Option<usize>, first: usize, towards: isize| {
                for k in EASED_POSE.chain(EASED_VELOCITY) {
                    let last = x[[edge, j, k]];
                    let step = match beyond {
                        Some(b) if EASED_POSE.contains(&k) => last - x[[b, j, k]],
                        _ => 0.0,
                    };
                    let d = last + step - x[[first, j, k]];
                    for i in 0..len {
                        let g = (first as isize + towards * i as isize) as usize;
                        x[[g, j, k]] += d * w(i, len);
                    }
                }
            };
            if before {
                let beyond = start.checked_sub(2).filter(|&b| keep[[b, j]]);
                seam(start - 1, beyond, start, 1);
            }
            if after {
                let beyond = Some(end + 1).filter(|&b| b < nf && keep[[b, j]]);
                seam(end, beyond, end - 1, -1);
            }
        }
    }
    Ok(())
}

/// Longest window one denoising pass generates (the reference's 120 frames); longer clips are built from
/// overlapping windows ([`generate_long`]).
pub const WINDOW_FRAMES: usize = 120;
/// Frames each window shares with the one before it.
pub const WINDOW_OVERLAP: usize = 30;
/// Of the overlap, the last frames over which the previous window's motion fades out of the denoising (the
/// rest is kept exactly).
pub const SEAM_BLEND: usize = 12;
/// Frames after the overlap over which a new window's motion is eased onto the overlap ([`ease_seams`]).
pub const SEAM_EASE: usize = 24;

/// The windows `[start, end)` that cover `frames` frames: [`WINDOW_FRAMES`] long, each overlapping the
/// previous one by at least [`WINDOW_OVERLAP`] (the last one is moved back so that it ends at `frames`).
pub fn windows(frames: usize) -> Vec<(usize, usize)> {
    if frames <= WINDOW_FRAMES {
        return vec![(0, frames)];
    }
    let hop = WINDOW_FRAMES - WINDOW_OVERLAP;
    let mut out = vec![(0, WINDOW_FRAMES)];
    while out.last().expect("one window").1 < frames {
        let start = (out.last().expect("one window").0 + hop).min(frames - WINDOW_FRAMES);
        out.push((start, start + WINDOW_FRAMES));
    }
    out
}

/// Motion a windowed generation keeps ([`generate_long`]): de-normalised `(F, J, 13)` and where `(F, J)`.
pub struct Constraint<'a> {
    pub motion: &'a Array3<f32>,
    pub keep: &'a Array2<bool>,
}

/// Clips of any length: one window of at most [`WINDOW_FRAMES`] frames at a time, each new window inpainted
/// on its overlap with the previous one (kept exactly, then faded out over the last [`SEAM_BLEND`] frames
/// of the overlap), so memory stays that of one window whatever the length. Its overlap then takes the
/// previous window's frames exactly and its new frames are eased onto them over [`SEAM_EASE`] frames
/// ([`ease_seams`]): written as it came, the blended overlap itself held the seam (steps of 1.7–36× the
/// clip's median per-frame displacement with the shipped model, 0.6–1.3× now). The features are stitched
/// before positions are recovered, so the root trajectory (integrated from the root's velocity and
/// heading) runs on continuously across the seams.
///
/// With a constraint (`inpaint`), each window also keeps the constraint's kept entries, the overlap carries
/// the previous window's output only where the constraint keeps nothing, and a window the two cover whole is
/// skipped (its frames are the constraint's). A clip of one window is one denoising pass (its steps reported
/// to `g.progress`; longer ones report windows). De-normalised `(F, J, 13)` per clip, the constraint's kept
/// entries as they came out of the denoiser (the caller copies them if it must).
pub fn generate_long(ck: &Checkpoint, target: &Target, g: &Generation, constraint: Option<Constraint<'_>>, device: &Device) -> Result<Vec<Array3<f32>>> {
    let c = &target.cond;
    let (nf, nj, fl) = (g.frames, c.num_joints(), crate::motion::FEATURE_LEN);
    let none = Array2::from_elem((nf, nj), false);
    let (start_motion, keep) = match &constraint {
        Some(k) if k.motion.dim() != (nf, nj, fl) || k.keep.dim() != (nf, nj) => {
            return Err(Error::invalid(format!("windowed generation of {nf} frames x {nj} joints: constraint of shape {:?} / {:?}", k.motion.shape(), k.keep.shape())))
        }
        Some(k) => (k.motion.clone(), k.keep),
        None => (Array3::zeros((nf, nj, fl)), &none),
    };
    let spans = windows(nf);
    let mut outs = vec![start_motion; g.num];
    // one window: its denoising steps are the progress; several: the windows are
    let (bar, step_progress) = match spans.len() {
        1 => (Progress::none().begin("windows", 1), g.progress.clone()),
        n => (g.progress.begin("windows", n as u64), Progress::none()),
    };
    let mut prev_end = 0usize;
    for (k, &(start, end)) in spans.iter().enumerate() {
        let len = end - start;
        let mut wkeep = keep.slice(ndarray::s![start..end, ..]).to_owned();
        // the overlap's entries the constraint does not keep: the previous window's, faded out at its end
        let overlap = prev_end.saturating_sub(start);
        let fade = SEAM_BLEND.min(overlap);
        let (mut carried, mut blend) = (Array2::from_elem((len, nj), false), Array2::<f32>::ones((len, nj)));
        for f in 0..overlap {
            let w = if f + fade < overlap { 1.0 } else { (overlap - f) as f32 / (fade + 1) as f32 };
            for j in 0..nj {
                if !wkeep[[f, j]] {
                    (carried[[f, j]], blend[[f, j]], wkeep[[f, j]]) = (true, w, true);
                }
            }
        }
        if wkeep.iter().all(|&v| v) {
            // nothing left to generate here
            prev_end = end;
            bar.inc(1);
            continue;
        }
        let continues = carried.iter().any(|&v| v);
        let wseed = if k == 0 { g.seed } else { crate::train::mix(g.seed, k as u64) };
        // one call for all clips while they share the known motion, one per clip once each continues its own
        let calls: Vec<Vec<usize>> = if continues { (0..g.num).map(|i| vec![i]).collect() } else { vec![(0..g.num).collect()] };
        for (ci, clips) in calls.iter().enumerate() {
            let known = outs[clips[0]].slice(ndarray::s![start..end, .., ..]).to_owned();
            let ip = wkeep.iter().any(|&v| v).then(|| Inpainting { known: normalise(c, &known), keep: wkeep.clone(), blend: continues.then(|| blend.clone()) });
            let seed = if continues { crate::train::mix(wseed, ci as u64) } else { wseed };
            let one = Generation { frames: len, num: clips.len(), seed, progress: step_progress.clone(), ..g.clone() };
            for (&i, mut w) in clips.iter().zip(generate_with(ck, target, &one, ip.as_ref(), device)?) {
                // the carried entries exactly as the previous window left them, the new frames eased onto them
                for ((f, j), _) in carried.indexed_iter().filter(|(_, &v)| v) {
                    w.slice_mut(ndarray::s![f, j, ..]).assign(&known.slice(ndarray::s![f, j, ..]));
                }
                ease_seams(&mut w, &carried, SEAM_EASE)?;
                outs[i].slice_mut(ndarray::s![start..end, .., ..]).assign(&w);
            }
        }
        prev_end = end;
        bar.inc(1);
    }
    bar.finish();
    Ok(outs)
}

/// What to generate: `num` clips of `frames` frames, drawn with `seed`, over the full schedule or `steps`
/// respaced steps, its denoising steps (or windows) reported to `progress`.
#[derive(Clone, Debug)]
pub struct Generation {
    pub frames: usize,
    pub num: usize,
    pub seed: u64,
    pub steps: Option<usize>,
    /// How each step goes from `x_t` to `x_{t-1}` (ancestral DDPM, the paper's, by default).
    pub sampler: Sampler,
    /// Which timesteps `steps` keeps ([`Spacing`]).
    pub spacing: Spacing,
    pub progress: Progress,
    /// Autoguidance by a weaker model ([`Guidance`]); none by default.
    pub guide: Option<Guidance>,
}

/// Generate `(num, frames, J, 13)` de-normalised features for a target, in one denoising pass.
pub fn generate(ck: &Checkpoint, target: &Target, g: &Generation, device: &Device) -> Result<Vec<Array3<f32>>> {
    generate_with(ck, target, g, None, device)
}

/// [`generate`] with inpainting constraints: `g.frames` must be their length, and the kept entries come out
/// equal to the known motion (weighted by `blend` where given).
pub fn generate_with(ck: &Checkpoint, target: &Target, g: &Generation, inpaint: Option<&Inpainting>, device: &Device) -> Result<Vec<Array3<f32>>> {
    let (frames, num, seed, steps, progress) = (g.frames, g.num, g.seed, g.steps, &g.progress);
    let c = &target.cond;
    let nj = c.num_joints();
    let diff = match steps {
        Some(s) => Diffusion::respaced_by(ck.config.train.diffusion_steps, s, g.spacing),
        None => Diffusion::cosine(ck.config.train.diffusion_steps),
    };
    let fl = crate::motion::FEATURE_LEN;
    let per = frames * nj * fl;
    let n = num * per;
    // kept entries (inpainting): known values and a per-entry mask, repeated for every sample
    // (known value, weight) per entry, 0 weight where nothing is kept, repeated for every sample
    let known: Option<(Vec<f32>, Vec<f32>)> = match inpaint {
        Some(ip) => {
            if ip.known.shape() != [frames, nj, fl] || ip.keep.shape() != [frames, nj] || ip.blend.as_ref().is_some_and(|b| b.shape() != [frames, nj]) {
                return Err(Error::invalid(format!("inpainting constraints have shape {:?}, expected ({frames}, {nj}, {fl})", ip.known.shape())));
            }
            let weight = |(f, j): (usize, usize)| -> f32 {
                match (&ip.blend, ip.keep[[f, j]]) {
                    (_, false) => 0.0,
                    (Some(b), true) => b[[f, j]].clamp(0.0, 1.0),
                    (None, true) => 1.0,
                }
            };
            let per_sample: Vec<f32> = (0..frames).flat_map(|f| (0..nj).flat_map(move |j| std::iter::repeat_n((f, j), fl))).map(weight).collect();
            let k: Vec<f32> = (0..num).flat_map(|_| ip.known.iter().copied()).collect();
            let m: Vec<f32> = (0..num).flat_map(|_| per_sample.iter().copied()).collect();
            Some((k, m))
        }
        None => None,
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut randn = |n: usize| -> Vec<f32> { (0..n).map(|_| StandardNormal.sample(&mut rng)).collect() };
    let mut predict = denoiser(ck, target, num, frames, device)?;
    let mut guide = match &g.guide {
        Some(gd) => {
            gd.check_against(ck)?;
            Some((denoiser(&gd.model, target, num, frames, device)?, gd.weight))
        }
        None => None,
    };
    let mut x = randn(n);
    // the noise of the steps that add none (DDIM eta 0: every step; DDPM: the last) is not drawn, and the
    // zeros that stand in for it are allocated only when such a step comes
    let mut silence: Vec<f32> = Vec::new();
    let bar = progress.begin("sample", diff.num_steps() as u64);
    for i in (0..diff.num_steps()).rev() {
        let t = diff.timestep_map[i];
        let mut x0 = predict(&x, t)?;
        if let Some((weak, w)) = &mut guide {
            // autoguidance: D = D_weak + w (D - D_weak), away from the errors the weaker model makes
            let x0_weak = weak(&x, t)?;
            for (v, &b) in x0.iter_mut().zip(&x0_weak) {
                *v = b + *w * (*v - b);
            }
        }
        if let Some((k, m)) = &known {
            for ((v, &kv), &w) in x0.iter_mut().zip(k).zip(m) {
                if w == 1.0 {
                    *v = kv;
                } else if w > 0.0 {
                    *v = w * kv + (1.0 - w) * *v;
                }
            }
        }
        let fresh;
        let z: &[f32] = if diff.draws_noise(g.sampler, i) {
            fresh = randn(n);
            &fresh
        } else {
            if silence.is_empty() {
                silence = vec![0f32; n];
            }
            &silence
        };
        diff.step_slice(g.sampler, &x0, &mut x, i, z);
        bar.inc(1);
    }
    bar.finish();
    let mut outs = Vec::new();
    for s in 0..num {
        let a = Array3::from_shape_vec((frames, nj, fl), x[s * per..(s + 1) * per].to_vec()).expect("shape");
        outs.push(denormalise(c, &a));
    }
    Ok(outs)
}

/// The model's x0 for the current normalised `x_t` of `num` samples of `target`, on either engine.
type Predict<'a> = Box<dyn FnMut(&[f32], u32) -> Result<Vec<f32>> + 'a>;

fn denoiser<'a>(ck: &'a Checkpoint, target: &Target, num: usize, frames: usize, device: &'a Device) -> Result<Predict<'a>> {
    let ce = |e: candle_core::Error| Error::compute("sampling failed", e);
    let nj = target.cond.num_joints();
    let fl = crate::motion::FEATURE_LEN;
    Ok(match &ck.model {
        Denoiser::Fast(fm) => {
            let si = skeleton_inputs(ck, target);
            let zeros = vec![0f32; frames * nj * fl];
            let inputs: Vec<fast::SampleInput> = (0..num)
                .map(|_| fast::SampleInput { joints: nj, frames, crop_start: 0, timestep: 0, x: &zeros, tpos: &si.tpos, names: &si.names, dist: &si.dist, rel: &si.rel })
                .collect();
            let cfg = &fm.config;
            let mut batch = fast::Batch::new(&inputs, fl, cfg.text_dim, cfg.d_max, cfg.num_relations)?;
            let mut ws = fast::Workspace::new();
            let mut first = true;
            let self_condition = cfg.self_condition;
            Box::new(move |x: &[f32], t: u32| {
                batch.set_motion(x, &vec![t; num]);
                fm.forward(&mut ws, &batch, fast::Pass { reuse_constants: !first, ..Default::default() })?;
                first = false;
                let x0 = ws.x0().to_vec();
                if self_condition {
                    // the next step sees this estimate (ModelConfig::self_condition)
                    batch.set_self_condition(x0.clone());
                }
                Ok(x0)
            })
        }
        Denoiser::Candle(m) => {
            let mut cond = conditions(ck, target, num, frames, device)?;
            Box::new(move |x: &[f32], t: u32| {
                let xt = Tensor::from_slice(x, (num, frames, nj, fl), device).map_err(ce)?;
                let out = m.forward(&xt, &vec![t; num], &cond, None, false).map_err(ce)?;
                if m.config.self_condition {
                    cond.x_self = Some(out.x0.clone());
                }
                out.x0.flatten_all().and_then(|v| v.to_vec1::<f32>()).map_err(ce)
            })
        }
    })
}

/// Autoguidance (Karras et al. 2024, "Guiding a diffusion model with a bad version of itself"; not in the
/// AnyTop paper): each denoising step takes `x0_weak + weight · (x0 − x0_weak)`, where `x0_weak` is the
/// prediction of a weaker model of the same data and units (the same run earlier in its training, or a
/// smaller preset). Where the weaker model's errors are the stronger one's in larger measure (damped,
/// averaged motion), the step moves away from them; `weight` 1 is the model alone.
#[derive(Clone)]
pub struct Guidance {
    pub model: std::sync::Arc<Checkpoint>,
    pub weight: f32,
}

impl std::fmt::Debug for Guidance {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Guidance").field("model", &self.model.dir).field("weight", &self.weight).finish()
    }
}

/// `--guide-weight` between 0 and [`MAX_GUIDE_WEIGHT`]; the error names the option.
pub fn check_guide_weight(w: f32) -> Result<()> {
    match w.is_finite() && (0.0..=MAX_GUIDE_WEIGHT).contains(&w) {
        true => Ok(()),
        false => Err(Error::invalid(format!("--guide-weight must be between 0 and {MAX_GUIDE_WEIGHT}, not {w}"))),
    }
}

/// The [`Guidance`] of `--guide-model DIR --guide-weight W` (`sample`, `inpaint`): the weight checked, the
/// run loaded; whether it fits the model is checked when the two meet ([`Guidance::check_against`]).
pub fn load_guide(spec: Option<&(PathBuf, f32)>, device: &Device, inference: crate::model::Inference) -> Result<Option<Guidance>> {
    let Some((dir, weight)) = spec else { return Ok(None) };
    check_guide_weight(*weight)?;
    Ok(Some(Guidance { model: std::sync::Arc::new(Checkpoint::load_with(dir, device, inference)?), weight: *weight }))
}

impl Guidance {
    /// The guide must read and write the same numbers as the model: the same features, joint-name
    /// embeddings, root units and noise schedule.
    pub fn check_against(&self, ck: &Checkpoint) -> Result<()> {
        let (a, b) = (&ck.config, &self.model.config);
        let file = self.model.dir.join("config.json");
        let differs = |what: &str, x: String, y: String| {
            Error::file(&file, format!("the guide model's {what} is {y} but the model's {x}: a guide must be trained on the same data and units"))
        };
        if a.feature_layout_version != b.feature_layout_version || a.model.feature_len != b.model.feature_len {
            return Err(differs("feature layout", format!("{}", a.feature_layout_version), format!("{}", b.feature_layout_version)));
        }
        if a.text_encoder.kind() != b.text_encoder.kind() || a.model.text_dim != b.model.text_dim {
            let encoder = |e: &crate::text::TextEncoder, dim: usize| format!("{} ({dim} dims)", e.kind());
            return Err(differs("joint-name encoder", encoder(&a.text_encoder, a.model.text_dim), encoder(&b.text_encoder, b.model.text_dim)));
        }
        if a.train.root_std != b.train.root_std {
            return Err(differs("--root-std", a.train.root_std.name().into(), b.train.root_std.name().into()));
        }
        if a.train.diffusion_steps != b.train.diffusion_steps || a.model.x0_skip_schedule != b.model.x0_skip_schedule {
            return Err(differs("noise schedule", format!("{} steps", a.train.diffusion_steps), format!("{} steps", b.train.diffusion_steps)));
        }
        Ok(())
    }
}

/// The clip with its position and velocity channels made those of the pose its rotations show
/// ([`crate::motion::recover::posed_features`]), so that its `.npy` and its BVH / GLB are the same motion:
/// the model predicts the two separately and they disagree by 7–12 % of the rig height per joint. A
/// deviation from the reference, which writes the model's position channels as they come (`docs/deviations.md`).
pub fn posed_clip(target: &Target, clip: &Array3<f32>) -> Result<Array3<f32>> {
    let c = &target.cond;
    let offsets = c.rest_offsets();
    let feats: Vec<f64> = clip.iter().map(|&v| v as f64).collect();
    let (posed, _) = crate::motion::recover::posed_features(&feats, &c.joint_names, &c.parents, &offsets)?;
    Array3::from_shape_vec(clip.raw_dim(), posed.iter().map(|&v| v as f32).collect()).map_err(|e| Error::invalid(format!("posed clip: {e}")))
}

/// Write de-normalised features as `<dir>/<stem>.npy` and a BVH (rest-relative rotations on the rest
/// offsets) at the target's frame rate, and for a glTF rig `<stem>_animated.glb` (the user's file with the
/// clip added as an animation); returns the paths.
pub fn write_clip(target: &Target, clip: &Array3<f32>, dir: &Path, stem: &str) -> Result<Vec<PathBuf>> {
    let c = &target.cond;
    // f32 data written with f32 precision (shortest decimal of the f32), still read back exactly
    let clean = |v: f32| -> f64 { v.to_string().parse().unwrap_or(v as f64) };
    let offsets: Vec<[f64; 3]> = c.offsets.rows().into_iter().map(|r| [clean(r[0]), clean(r[1]), clean(r[2])]).collect();
    let npy = dir.join(format!("{stem}.npy"));
    crate::io::write_npy(&npy, clip)?;
    let feats: Vec<f64> = clip.iter().map(|&v| v as f64).collect();
    let mut bvh = crate::motion::recover::bvh_from_features(&feats, &c.joint_names, &c.parents, &offsets, 1.0 / target.fps)?;
    bvh.motion.iter_mut().for_each(|v| *v = clean(*v as f32));
    let path = dir.join(format!("{stem}.bvh"));
    crate::bvh::write_bvh(&bvh, &path)?;
    let mut files = vec![npy, path];
    if let Some(rig) = &target.gltf {
        let anim = crate::motion::recover::animation_from_features(&feats, &c.joint_names, &c.parents, &offsets)?;
        let glb = dir.join(format!("{stem}_animated.glb"));
        rig.write_animated(&anim, target.fps, stem, &glb)?;
        files.push(glb);
    }
    Ok(files)
}

/// Result of one `sample` call.
pub struct SampleReport {
    pub files: Vec<PathBuf>,
    pub stats_source: String,
    pub warnings: Vec<String>,
    /// What was done besides generating (the foot clean-up's figures).
    pub notes: Vec<String>,
}

/// `anytop sample`: generate and write `.npy` + `.bvh` per sample.
pub fn sample(opts: &SampleOptions) -> Result<SampleReport> {
    opts.validate()?;
    let ck = Checkpoint::load_with(&opts.model, &opts.device, opts.inference)?;
    let target = resolve_target(&ck, opts)?;
    let guide = load_guide(opts.guide.as_ref(), &opts.device, opts.inference)?;
    let g =
        Generation { frames: opts.frames, num: opts.num, seed: opts.seed, steps: opts.steps, sampler: opts.sampler, spacing: opts.spacing, progress: opts.progress.clone(), guide };
    let mut clips = generate_long(&ck, &target, &g, None, &opts.device)?;
    if clips.iter().any(|c| c.iter().any(|v| !v.is_finite())) {
        // the rig's own file when it was given as one (absurd values there are the likely cause), else the weights
        let weights = opts.model.join("model.safetensors");
        let rig = Path::new(&opts.skeleton);
        let (file, other) = if rig.is_file() { (rig.to_path_buf(), weights) } else { (weights, opts.model.join("skeletons").join(&opts.skeleton)) };
        return Err(Error::file(
            file,
            format!("the model generated non-finite values for '{}' (statistics: {}; see also {}): nothing written", target.cond.name, target.stats_source, other.display()),
        ));
    }
    let mut notes = Vec::new();
    let mut warnings = target.warnings.clone();
    if opts.clean_feet {
        let (cleaned, note) = clean_clips(&target, &clips, &opts.foot_cleanup())?;
        clips = cleaned;
        notes.push(note);
    }
    let clips: Vec<Array3<f32>> = clips.iter().map(|c| posed_clip(&target, c)).collect::<Result<_>>()?;
    let rig = match (&target.origin, opts.original_units) {
        (_, false) => None,
        (Some(o), true) => Some(crate::motion::retarget::OriginalRig::load(&o.rest_file, &target.cond.joint_names, &target.cond.face_joints, o.placement, o.bind_rest)?),
        (None, true) if target.gltf.is_some() => {
            warnings.push("--original-units: for a glTF rig the clip on the original rig is <stem>_animated.glb".into());
            None
        }
        (None, true) => return Err(Error::invalid("--original-units needs --skeleton to be a BVH or glTF file of the rig")),
    };
    // every file is written into a staging folder and moved into --out once all are complete
    let staging = crate::io::Staging::new(&opts.out)?;
    let dir = staging.path();
    let mut files = Vec::new();
    for (k, clip) in clips.iter().enumerate() {
        let stem = format!("{}_sample{:02}", target.cond.name, k);
        files.extend(write_clip(&target, clip, dir, &stem)?);
        if let Some(rig) = &rig {
            let feats: Vec<f64> = clip.iter().map(|&v| v as f64).collect();
            let c = &target.cond;
            let offsets = c.rest_offsets();
            let anim = crate::motion::recover::animation_from_features(&feats, &c.joint_names, &c.parents, &offsets)?;
            let p = dir.join(format!("{stem}_on_rig.bvh"));
            let pos = crate::motion::recover::positions_from_features(&feats, c.num_joints())?;
            crate::bvh::write_bvh(&rig.write(&anim, Some(&pos), 1.0 / target.fps)?, &p)?;
            files.push(p);
        }
        if opts.preview {
            let gif = dir.join(format!("{stem}.gif"));
            let bvh = crate::bvh::read_bvh(dir.join(format!("{stem}.bvh")))?;
            crate::render::write_gif(&crate::render::StickClip::from_bvh(&bvh), &crate::render::RenderOptions::default(), &gif)?;
            files.push(gif);
        }
    }
    // a rig given as a file: the conditions its clips were generated for (its own rest pose and statistics),
    // so that `eval --gen` poses them as their BVH does (docs/eval.md)
    let mut rig_files = Vec::new();
    if target.origin.is_some() || target.gltf.is_some() {
        let sk = dir.join(crate::eval::GEN_SKELETONS_DIR).join(&target.cond.name);
        std::fs::create_dir_all(&sk).map_err(|e| Error::io(&sk, e))?;
        // in the stored units of a dataset's statistics, whatever the model normalises with
        let mut cond = target.cond.clone();
        ck.config.train.root_std.unapply(&mut cond.std);
        rig_files = cond.write(&sk)?;
        notes.push(format!("rig conditions: {} (`anytop eval --gen` poses the clips on them)", staging.final_path(&sk).display()));
    }
    let n = files.len();
    files.extend(rig_files);
    let mut files = staging.commit(&files)?;
    files.truncate(n); // the report lists the clips
    Ok(SampleReport { files, stats_source: target.stats_source, warnings, notes })
}

/// The foot clean-up of every sample, and a line with its figures: skating (the mean horizontal speed of
/// the joints in contact, `eval`'s formula) before and after, in rig heights per frame.
fn clean_clips(target: &Target, clips: &[Array3<f32>], opts: &crate::motion::feet::FootCleanup) -> Result<(Vec<Array3<f32>>, String)> {
    let c = &target.cond;
    let offsets = c.rest_offsets();
    let ys = c.tpos_first_frame.column(1);
    let height = (ys.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) - ys.iter().fold(f32::INFINITY, |m, &v| m.min(v))).max(1e-6) as f64;
    // the feet's speed in the pose the BVH shows (the model's velocity channel need not agree with it)
    let skating = |clips: &[Array3<f32>]| -> Result<Option<f64>> {
        let (mut speed, mut n) = (0.0, 0usize);
        for a in clips {
            let (f, j, _) = a.dim();
            let a = a.as_standard_layout();
            let pos = crate::motion::feet::fk_positions(a.view(), &c.joint_names, &c.parents, &offsets)?;
            let k = crate::eval::quality::Kinematics::from_features_and_positions(a.as_slice().unwrap_or(&[]), f, j, &pos);
            speed += k.contact_speed.iter().sum::<f64>();
            n += k.contacts.iter().map(|&x| x as usize).sum::<usize>();
        }
        Ok((n > 0).then(|| speed / n as f64 / height))
    };
    let mut out = Vec::with_capacity(clips.len());
    let (mut segments, mut drift, mut unpinnable, mut cleared, mut shift) = (0, 0.0f64, 0, 0, 0.0f64);
    for clip in clips {
        let clip = clip.as_standard_layout().to_owned();
        let (cleaned, rep) = crate::motion::feet::clean_feet(&clip, &c.joint_names, &c.parents, &offsets, &c.foot_joints, opts)?;
        segments += rep.segments.len();
        unpinnable += rep.unpinnable.len();
        drift = drift.max(rep.max_drift);
        cleared += rep.labels_cleared;
        shift = shift.max(rep.root_shift);
        out.push(cleaned);
    }
    let fmt = |v: Option<f64>| v.map(|x| format!("{x:.5}")).unwrap_or_else(|| "-".into());
    let mut note = format!(
        "foot clean-up: {segments} plants (largest drift {:.2} % of the rig height), {}, {cleared} contact labels cleared where the cleaned foot moves; skating {} -> {} rig heights/frame",
        100.0 * drift / height,
        match opts.slide_root {
            true => format!("root path moved up to {:.1} % of the rig height by the feet's shared slide", 100.0 * shift / height),
            false => "root path kept as generated".to_string(),
        },
        fmt(skating(clips)?),
        fmt(skating(&out)?)
    );
    if unpinnable > 0 {
        note += &format!(" ({unpinnable} feet left alone: no single-child leg chain above them)");
    }
    if c.foot_joints.is_empty() {
        note = "foot clean-up: the skeleton has no foot joints, nothing to pin".into();
    }
    Ok((out, note))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A clip of 2 joints moving at a constant step per frame, its middle replaced by motion that jumps away.
    fn jumpy(nf: usize, a: usize, b: usize) -> (Array3<f32>, Array2<bool>) {
        let fl = crate::motion::FEATURE_LEN;
        let nj = 2;
        let mut x = vec![0f32; nf * nj * fl];
        for f in 0..nf {
            for j in 0..nj {
                for k in 0..fl {
                    let kept = 0.1 * f as f32 + k as f32;
                    x[(f * nj + j) * fl + k] = if (a..b).contains(&f) { kept + 5.0 + 0.3 * (f - a) as f32 } else { kept };
                }
            }
        }
        (Array3::from_shape_vec((nf, nj, fl), x).expect("shape"), Array2::from_shape_fn((nf, nj), |(f, _)| !(a..b).contains(&f)))
    }

    #[test]
    fn keep_root_path_turns_the_root_slide_off() {
        let o = SampleOptions::new("m", "horse", "out");
        assert!(o.foot_cleanup().slide_root);
        assert!(!SampleOptions { keep_root_path: true, ..o }.foot_cleanup().slide_root);
    }

    #[test]
    fn easing_continues_the_kept_motion_at_both_seams_and_fades_out() {
        let fl = crate::motion::FEATURE_LEN;
        let (nf, a, b, ease) = (60, 15, 45, 8);
        let (raw, keep) = jumpy(nf, a, b);
        let mut x = raw.clone();
        ease_seams(&mut x, &keep, ease).unwrap();
        let v = |x: &Array3<f32>, f: usize, k: usize| x[[f, 1, k]];
        for k in 0..fl {
            for f in (0..a).chain(b..nf) {
                assert_eq!(v(&x, f, k), v(&raw, f, k), "kept frame {f} channel {k} changed");
            }
            for f in a + ease..b - ease {
                assert_eq!(v(&x, f, k), v(&raw, f, k), "frame {f} beyond the ease changed");
            }
            if k == 12 {
                assert_eq!(v(&x, a, k), v(&raw, a, k), "the contact flag is not eased");
                continue;
            }
            // the pose continues the kept step (0.1 per frame), the velocity holds its last value
            let want_in = if k < 9 { v(&raw, a - 1, k) + 0.1 } else { v(&raw, a - 1, k) };
            let want_out = if k < 9 { v(&raw, b, k) - 0.1 } else { v(&raw, b, k) };
            assert!((v(&x, a, k) - want_in).abs() < 1e-4, "channel {k}: {} at the first seam, want {want_in}", v(&x, a, k));
            assert!((v(&x, b - 1, k) - want_out).abs() < 1e-4, "channel {k}: {} at the second seam, want {want_out}", v(&x, b - 1, k));
            // no step inside the run is larger than its own step plus the larger jump spread over the ease
            // (the fade's steepest slope is 1.5 / ease)
            let jump = (v(&raw, b, k) - v(&raw, b - 1, k)).abs().max((v(&raw, a, k) - v(&raw, a - 1, k)).abs());
            for f in a..b {
                let step = (v(&x, f + 1, k) - v(&x, f, k)).abs();
                assert!(step <= 0.4 + jump * 1.5 / ease as f32 + 1e-4, "channel {k}: step {step} at frame {f} (jump {jump})");
            }
        }
        // a short run is eased over at most half of it from each side: frames 8 and 10 of the run 8..11
        // move, its middle frame 9 does not; ease 0 is the identity
        let (raw, keep) = jumpy(20, 8, 11);
        let mut x = raw.clone();
        ease_seams(&mut x, &keep, 10).unwrap();
        for k in 0..12 {
            assert_ne!(v(&x, 8, k), v(&raw, 8, k), "channel {k}: frame 8 eased");
            assert_ne!(v(&x, 10, k), v(&raw, 10, k), "channel {k}: frame 10 eased");
            assert_eq!(v(&x, 9, k), v(&raw, 9, k), "channel {k}: frame 9 is beyond both eases");
        }
        let mut y = raw.clone();
        ease_seams(&mut y, &keep, 0).unwrap();
        assert_eq!(y, raw);
        // features that do not fit the mask are an error, not a silent no-op
        let mut short = raw.slice(ndarray::s![..19, .., ..]).to_owned();
        let err = ease_seams(&mut short, &keep, 10).unwrap_err().to_string();
        assert!(err.contains("keep mask"), "{err}");
        assert_eq!(short, raw.slice(ndarray::s![..19, .., ..]));
    }
}
