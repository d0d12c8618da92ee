//! `train`: fit the denoiser on a processed dataset (`anytop-reference.md` §4.2–4.3): balanced sampler,
//! 40-frame crops, online augmentation, x0 loss (masked MSE + geodesic), AdamW with step decay.
//!
//! A run directory holds everything `sample` needs (see `docs/formats.md`): `config.json`,
//! `model.safetensors`, `optimizer.safetensors`, `state.json`, the skeletons' conditions and name embeddings,
//! and `train.jsonl`. Every step draws its randomness from `(seed, step)`, so `--resume` continues the exact
//! same run. Ctrl-C saves a checkpoint before exiting.

mod batch;
mod checks;
pub use checks::{MAX_BATCH, MAX_STEPS};
pub mod fast;
mod optim;

pub use batch::{collate, draw, Batch, Crops, Drawn, SkeletonData};
pub use optim::AdamW;

use crate::dataset::{Dataset, SkeletonCond};
use crate::diffusion::{geodesic_loss, masked_mse, valid_mask, weighted_mse, Diffusion};
use crate::error::{Error, Result};
use crate::model::{AnyTop, Denoiser, Dropper, Engine, ModelConfig};
pub use crate::motion::stats::RootStd;
use crate::text::TextEncoder;
use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Training hyper-parameters.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    pub preset: String,
    pub batch_size: usize,
    pub crop_frames: usize,
    pub steps: u64,
    pub lr: f64,
    /// The learning rate is multiplied by `lr_decay` every `lr_decay_every` steps (the reference's StepLR).
    pub lr_decay: f64,
    pub lr_decay_every: u64,
    pub weight_decay: f64,
    pub lambda_geo: f64,
    pub diffusion_steps: usize,
    pub augment: bool,
    pub seed: u64,
    pub save_every: u64,
    pub log_every: u64,
    /// Decay of the exponential moving average of the weights ([`Ema`]; 0 keeps the raw weights). Runs
    /// written before the average existed read as 0.999.
    #[serde(default = "default_ema_decay")]
    pub ema_decay: f64,
    /// Where a crop sits on the positional encoding's frame axis ([`FramePositions`]). Runs written before
    /// the choice existed read as `crop` (what they were trained with, and the default).
    #[serde(default)]
    pub frame_positions: FramePositions,
    /// Weight of each sample's x0 MSE by its timestep ([`LossWeighting`]). Runs written before the choice
    /// existed read as `uniform` (the reference).
    #[serde(default, skip_serializing_if = "LossWeighting::is_uniform")]
    pub loss_weighting: LossWeighting,
    /// Looping clips give full crops that wrap past their end ([`Crops::wrap_loops`]; not in the reference,
    /// `docs/deviations.md`). Runs written before the choice existed read as off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub loop_crops: bool,
    /// A crop from a looping clip runs on into further clips of its skeleton ([`Crops::chain`]; not in the
    /// reference, `docs/deviations.md`). Runs written before the choice existed read as off.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub chain_clips: bool,
    /// How a skeleton's clip is chosen for a crop ([`ClipSampling`]). Runs written before the choice existed
    /// read as `uniform` (the reference).
    #[serde(default, skip_serializing_if = "ClipSampling::is_uniform")]
    pub clip_sampling: ClipSampling,
    /// How the root's height and heading are normalised ([`RootStd`]; not in the reference: `own` divides
    /// them by their own spread, `docs/deviations.md`). It fixes what the model's units mean, so a run keeps
    /// it for life; its `skeletons/*/std.npy` are written in these units. Runs written before the choice
    /// existed read as `pooled` (the reference).
    #[serde(default, skip_serializing_if = "RootStd::is_pooled")]
    pub root_std: RootStd,
}

/// How the balanced sampler picks a clip once it has picked a skeleton (every skeleton stays equally likely).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ClipSampling {
    /// Every clip of the skeleton alike (the reference's `TruebonesSampler`), so an 18-frame gallop is cropped
    /// as often as a 180-frame eating clip.
    #[default]
    Uniform,
    /// A clip in proportion to its frames, so every frame of a skeleton's motion is trained on alike — what
    /// coverage counts (the real clips' 15-frame windows, `docs/eval.md`).
    Frames,
    /// A clip in proportion to the square root of its frames: between the two (a 180-frame clip is drawn
    /// ~3.2x as often as an 18-frame one, against 10x by frames and 1x uniformly), since long clips are mostly
    /// idles and eating, and frames sampling trains the model to stand.
    #[serde(rename = "sqrt-frames")]
    SqrtFrames,
}

impl ClipSampling {
    pub fn is_uniform(&self) -> bool {
        *self == ClipSampling::Uniform
    }
}

/// How the x0 MSE of a training sample is weighted by its timestep (the geodesic term is never weighted).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LossWeighting {
    /// Every timestep alike (the reference).
    #[default]
    Uniform,
    /// `1 / (1 − ᾱ_t)` = SNR + 1: with the input skip ([`ModelConfig::x0_skip_schedule`],
    /// `x0 = sqrt(ᾱ_t) x_t + sqrt(1 − ᾱ_t) F`) this is the MSE of the network's own output F against its
    /// target (−v of Salimans & Ho 2022), so every noise level counts alike in what the network learns.
    /// Without it the skip's network is hardly asked to remove the last noise (its x0 error there is
    /// `(1 − ᾱ_t)` times smaller), and samples keep that noise as frame-to-frame jitter.
    V,
}

impl LossWeighting {
    pub fn is_uniform(&self) -> bool {
        *self == LossWeighting::Uniform
    }

    /// Per-sample MSE weights for training timesteps `t` (indices of `diff`); `None` when uniform.
    pub fn weights(&self, diff: &Diffusion, t: &[usize]) -> Option<Vec<f64>> {
        match self {
            LossWeighting::Uniform => None,
            LossWeighting::V => Some(t.iter().map(|&i| 1.0 / (1.0 - diff.alphas_cumprod[i])).collect()),
        }
    }
}

fn default_ema_decay() -> f64 {
    0.999
}

/// The frame positions a training crop gets in the temporal positional encoding.
///
/// The reference gives a crop the positions it has in its clip (`crop_start_ind`), and so do we by default.
/// Our corpora's long clips are nearly all idles and eating, so the later positions of a 120-frame sample are
/// seen in training with little motion: the 69,471-step default model moves over the first ~40 frames of a
/// sample and then nearly holds its pose (Quaternius horse / alpaca / deer, 30-frame slices of 10 samples:
/// energy 1.05, 0.60, 0.28, 0.32 — `docs/eval.md`, energy by thirds). `Random` places every crop uniformly
/// within the window `sample` generates ([`crate::sample::WINDOW_FRAMES`] frames) so that no position is tied
/// to a kind of motion. Measured, it is worse: with absolute sinusoidal positions the model then has to
/// keep the phase of a gait coherent from frame to frame by itself, and does not learn to in our budgets
/// (two generated clips, 3,000 and 6,000 steps: coverage @ 4 % 0 %, energy 4.5, the legs jump between
/// phases from one frame to the next — 100 % / 1.19 with `Crop`; the default model fine-tuned 9,000 steps
/// so: the energy evens out over the clip, 0.6–0.8, but coverage falls from 51.2 to 39.7 %). Kept as an
/// option for models with a relative temporal position.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FramePositions {
    /// The crop's own frames in its clip (the reference, the default).
    #[default]
    Crop,
    /// A uniform random start in `[0, WINDOW_FRAMES - crop length]`.
    Random,
}

/// File of a run's averaged weights, beside the raw `model.safetensors`; `sample` uses it by default.
pub const EMA_FILE: &str = "ema.safetensors";

/// Exponential moving average of the weights, in the flat layout of the fast model:
/// `ema ← d·ema + (1 − d)·w` after every step, with `d = min(decay, (1 + t) / (10 + t))` at step `t`
/// (the usual warm-up, so that the early average is not dominated by the random initialisation).
#[derive(Clone, Debug)]
pub struct Ema {
    pub decay: f64,
    pub values: Vec<f32>,
}

impl Ema {
    pub fn rate(&self, step: u64) -> f32 {
        self.decay.min((1.0 + step as f64) / (10.0 + step as f64)) as f32
    }

    /// Fold in the weights after step `step` (0-based).
    pub fn update(&mut self, params: &[f32], step: u64) {
        use rayon::prelude::*;
        let d = self.rate(step);
        self.values.par_chunks_mut(1 << 14).zip(params.par_chunks(1 << 14)).for_each(|(e, p)| {
            for (e, &p) in e.iter_mut().zip(p) {
                *e = d * *e + (1.0 - d) * p;
            }
        });
    }
}

/// `paper`: the official sizes (latent 128, 4 layers, FFN 1024, batch 16, lr 1e-4). `cpu-small`: latent 64,
/// 2 layers, FFN 256, batch 8, lr 5e-4, 1000 steps — about 7–9 steps/s on two cores with the fast path.
/// `cpu-medium`: cpu-small twice as deep with twice the FFN (latent 64, 4 layers, FFN 512, batch 8), ~0.4x its
/// speed. `tiny`: for demos and tests (seconds). Every preset keeps the reference's dropout 0.1: 0 gives the
/// seen rigs a little more coverage but loses the unseen ones (`docs/deviations.md`, dropout probability).
pub fn preset(name: &str, text_dim: usize) -> Result<(ModelConfig, TrainConfig)> {
    let base = TrainConfig {
        preset: name.to_string(),
        batch_size: 16,
        crop_frames: 40,
        steps: 600_000,
        lr: 1e-4,
        lr_decay: 0.99,
        lr_decay_every: 10_000,
        weight_decay: 0.0,
        lambda_geo: 1.0,
        diffusion_steps: 100,
        augment: true,
        seed: 10,
        save_every: 10_000,
        log_every: 50,
        ema_decay: 0.999,
        frame_positions: FramePositions::Crop,
        loss_weighting: LossWeighting::Uniform,
        loop_crops: false,
        chain_clips: false,
        clip_sampling: ClipSampling::Uniform,
        root_std: RootStd::Pooled,
    };
    match name {
        "paper" => Ok((ModelConfig { text_dim, ..ModelConfig::default() }, base)),
        "cpu-small" => Ok((
            ModelConfig { latent_dim: 64, ff_size: 256, num_layers: 2, num_heads: 4, text_dim, ..ModelConfig::default() },
            TrainConfig { batch_size: 8, steps: 1000, lr: 5e-4, save_every: 250, log_every: 10, ..base },
        )),
        "cpu-medium" => Ok((
            ModelConfig { latent_dim: 64, ff_size: 512, num_layers: 4, num_heads: 4, text_dim, ..ModelConfig::default() },
            TrainConfig { batch_size: 8, steps: 1000, lr: 5e-4, save_every: 250, log_every: 10, ..base },
        )),
        "tiny" => Ok((
            ModelConfig { latent_dim: 32, ff_size: 64, num_layers: 1, num_heads: 2, text_dim, ..ModelConfig::default() },
            TrainConfig { batch_size: 4, crop_frames: 16, steps: 200, lr: 1e-3, save_every: 100, log_every: 10, ..base },
        )),
        other => Err(Error::invalid(format!("unknown preset '{other}' (paper, cpu-medium, cpu-small, tiny)"))),
    }
}

/// `config.json` of a run.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RunConfig {
    pub format: String,
    pub feature_layout_version: u32,
    pub code_version: String,
    pub model: ModelConfig,
    pub train: TrainConfig,
    pub text_encoder: TextEncoder,
    pub dataset: String,
    /// Frame rate of the first training skeleton (kept for older readers; see `skeleton_fps`).
    pub fps: f64,
    pub skeletons: Vec<String>,
    /// Frame rate of each training skeleton (datasets may mix rates, e.g. Quaternius' alpaca is 24 fps).
    #[serde(default)]
    pub skeleton_fps: BTreeMap<String, f64>,
    /// Per-channel-group std prior for skeletons without motion: `[root pos, root rot, root vel, joint pos,
    /// joint rot, joint vel]`, the mean over the training skeletons.
    pub prior_std: [f32; 6],
}

/// `state.json`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RunState {
    pub step: u64,
    pub lr: f64,
}

impl RunConfig {
    pub fn read(dir: &Path) -> Result<RunConfig> {
        let p = dir.join("config.json");
        let t = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
        let c: RunConfig = serde_json::from_str(&t).map_err(|e| Error::codec(&p, "invalid run config", e))?;
        if c.feature_layout_version != crate::FEATURE_LAYOUT_VERSION {
            return Err(Error::file(&p, format!("feature layout {} (this build: {})", c.feature_layout_version, crate::FEATURE_LAYOUT_VERSION)));
        }
        c.model.validate().and_then(|_| c.train.validate()).map_err(|e| e.in_file(&p))?;
        if c.text_encoder.dim() != c.model.text_dim {
            return Err(Error::file(&p, format!("the text encoder gives {}-wide name embeddings, the model takes {} (model.text_dim)", c.text_encoder.dim(), c.model.text_dim)));
        }
        Ok(c)
    }
}

/// Options of `anytop train`.
#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub data: PathBuf,
    pub out: PathBuf,
    pub preset: String,
    pub steps: Option<u64>,
    pub batch_size: Option<usize>,
    pub seed: Option<u64>,
    pub save_every: Option<u64>,
    /// Base learning rate (default: the preset's); with `resume`, replaces the run's from the current step on
    /// (recorded in `config.json`).
    pub lr: Option<f64>,
    /// Frame positions of the crops (default: the preset's); with `resume`, replaces the run's from the
    /// current step on (recorded in `config.json`).
    pub frame_positions: Option<FramePositions>,
    /// Turn on the temporal relative biases ([`ModelConfig::temporal_relative_bias`]); with `resume`, for a
    /// run that has none (they start at zero, so the run's function is unchanged; recorded in `config.json`).
    pub temporal_relative_bias: bool,
    /// Turn on self-conditioning ([`ModelConfig::self_condition`]); with `resume`, for a run that has none
    /// (its embeddings start at zero, so the run's function is unchanged; recorded in `config.json`).
    pub self_condition: bool,
    /// A new run's network predicts through the noisy input's skip ([`ModelConfig::x0_skip_schedule`],
    /// over the run's diffusion steps). Fixed for the life of a run: with `resume` it must match the run.
    pub x0_skip: bool,
    /// Timestep weighting of the x0 MSE (default: the preset's, uniform); with `resume`, replaces the run's
    /// from the current step on (recorded in `config.json`).
    pub loss_weighting: Option<LossWeighting>,
    /// Wrap crops around looping clips ([`TrainConfig::loop_crops`]); with `resume`, turns it on for a run
    /// that has it off (recorded in `config.json`).
    pub loop_crops: bool,
    /// Chain crops of looping clips into further clips ([`TrainConfig::chain_clips`]); with `resume`, turns it
    /// on for a run that has it off (recorded in `config.json`).
    pub chain_clips: bool,
    /// Dropout probability of the network's dropout sites (default: the preset's, 0.1 as the reference);
    /// with `resume`, replaces the run's from the current step on (recorded in `config.json`). Training
    /// only: sampling never drops.
    pub dropout: Option<f32>,
    /// How a skeleton's clip is chosen for a crop (default: the preset's, uniform as the reference); with
    /// `resume`, replaces the run's from the current step on (recorded in `config.json`).
    pub clip_sampling: Option<ClipSampling>,
    /// Online topology augmentation of the training crops (joint removal / insertion, default: the preset's,
    /// on as the reference); with `resume`, replaces the run's from the current step on (recorded in
    /// `config.json`).
    pub augment: Option<bool>,
    /// How a new run normalises the root's height and heading ([`TrainConfig::root_std`], default: the
    /// preset's, pooled as the reference). Fixed for the life of a run: with `resume` it must match the run.
    pub root_std: Option<RootStd>,
    /// Steps of a new run's cosine noise schedule ([`TrainConfig::diffusion_steps`], default: the preset's,
    /// 100 as the reference). With `resume`, more steps than the run's refine its schedule
    /// ([`refine_schedule`]); fewer are refused.
    pub diffusion_steps: Option<usize>,
    pub text_encoder: TextEncoder,
    pub resume: bool,
    /// Where the step counter, loss and speed are reported.
    pub progress: crate::progress::Progress,
    /// Set it to save a checkpoint and stop at the end of the current step.
    pub stop: crate::progress::StopFlag,
    pub device: Device,
    /// The implementation that trains (the fast path on the CPU unless `Engine::Candle`).
    pub engine: Engine,
    /// Skeletons of the dataset to leave out of training (e.g. to test generalisation to an unseen rig).
    pub hold_out: Vec<String>,
}

/// What a finished (or interrupted) run reports.
#[derive(Clone, Debug)]
pub struct TrainReport {
    pub step: u64,
    /// Steps this call trained (0 when a resumed run was already at its `--steps`).
    pub steps_trained: u64,
    pub first_loss: f64,
    pub last_loss: f64,
    pub interrupted: bool,
    pub steps_per_second: f64,
}

/// A 64-bit mix of `seed` and `step` (splitmix64): independent per-step seeds from one seed.
pub fn mix(seed: u64, step: u64) -> u64 {
    let mut z = seed ^ step.wrapping_mul(0x9E3779B97F4A7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
    z ^ (z >> 31)
}

fn prior_std(skels: &[SkeletonCond]) -> [f32; 6] {
    let mut acc = [0f32; 6];
    for c in skels {
        let nj = c.num_joints();
        for (g, (a, _)) in [(0usize, 3usize), (3, 9), (9, 12)].iter().enumerate() {
            acc[g] += c.std[[0, *a]];
            acc[3 + g] += if nj > 1 { c.std[[1, *a]] } else { c.std[[0, *a]] };
        }
    }
    acc.map(|v| v / skels.len().max(1) as f32)
}

/// Write the skeleton conditions and embeddings a run needs into `run/skeletons/`.
fn write_run_skeletons(run: &Path, data: &[SkeletonData]) -> Result<()> {
    for d in data {
        let dir = run.join("skeletons").join(&d.cond.name);
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        d.cond.write(&dir)?;
        crate::io::write_npy(&dir.join("name_embeddings.npy"), &d.names)?;
    }
    Ok(())
}

/// Write named tensors as safetensors through a temporary file (never a partial file).
fn save_tensors(path: &Path, tensors: &std::collections::HashMap<String, Tensor>) -> Result<()> {
    let tmp = path.with_file_name(format!(".{}.tmp", path.file_name().map(|f| f.to_string_lossy().into_owned()).unwrap_or_default()));
    let t: std::collections::HashMap<String, Tensor> = tensors
        .iter()
        .map(|(k, v)| Ok((k.clone(), v.to_device(&Device::Cpu).map_err(|e| Error::compute(format!("{}: copying {k} to the CPU", path.display()), e))?)))
        .collect::<Result<_>>()?;
    candle_core::safetensors::save(&t, &tmp).map_err(|e| Error::compute(format!("{}: writing the tensors", tmp.display()), e))?;
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// The trainer of one run, on either engine (one per run: the size of the variants does not matter).
#[allow(clippy::large_enum_variant)]
enum Trainer {
    Fast(fast::FastTrainer),
    Candle { model: AnyTop, vm: VarMap, vars: Vec<(String, candle_core::Var)>, opt: AdamW, config: ModelConfig },
}

impl Trainer {
    fn set_lr(&mut self, lr: f64) {
        match self {
            Trainer::Fast(t) => t.opt.lr = lr,
            Trainer::Candle { opt, .. } => opt.lr = lr,
        }
    }

    fn step(&mut self, step: &StepInputs, drop_seed: u64) -> Result<(f64, f64, f64)> {
        match self {
            Trainer::Fast(tr) => tr.step(step, drop_seed),
            Trainer::Candle { model, vars, opt, .. } => train_step(model, vars, opt, step, &Dropper::new(drop_seed)),
        }
    }

    /// Fold the current weights into the average.
    fn update_ema(&self, ema: &mut Ema, step: u64) -> Result<()> {
        match self {
            Trainer::Fast(tr) => ema.update(&tr.model.params, step),
            Trainer::Candle { vm, config, .. } => ema.update(&crate::model::fast::FastModel::from_varmap(config, vm)?.params, step),
        }
        Ok(())
    }

    /// The current weights in the flat layout (the start of the average).
    fn flat_weights(&self) -> Result<Vec<f32>> {
        match self {
            Trainer::Fast(tr) => Ok(tr.model.params.clone()),
            Trainer::Candle { vm, config, .. } => Ok(crate::model::fast::FastModel::from_varmap(config, vm)?.params),
        }
    }

    fn save_ema(&self, run: &Path, ema: &Ema) -> Result<()> {
        let named = match self {
            Trainer::Fast(tr) => tr.model.named_tensors(&ema.values)?,
            Trainer::Candle { vm, config, .. } => crate::model::fast::FastModel::from_varmap(config, vm)?.named_tensors(&ema.values)?,
        };
        save_tensors(&run.join(EMA_FILE), &named.into_iter().collect())
    }

    fn save(&self, run: &Path, state: &RunState) -> Result<()> {
        let (weights, mut moments, t) = match self {
            Trainer::Fast(tr) => (tr.model.named_tensors(&tr.model.params)?.into_iter().collect(), tr.opt.tensors(&tr.model)?, tr.opt.t),
            Trainer::Candle { vm, opt, .. } => {
                let w = vm.data().lock().map_err(|_| Error::invalid("variable map poisoned"))?.iter().map(|(k, v)| (k.clone(), v.as_tensor().clone())).collect();
                (w, opt.tensors(), opt.t)
            }
        };
        save_tensors(&run.join("model.safetensors"), &weights)?;
        moments.insert("step".into(), Tensor::new(&[t as u32], &Device::Cpu).map_err(|e| Error::compute("the optimizer step tensor", e))?);
        save_tensors(&run.join("optimizer.safetensors"), &moments)?;
        crate::io::write_atomic(&run.join("state.json"), serde_json::to_string_pretty(state).expect("json").as_bytes())
    }
}

fn append_log(run: &Path, line: &serde_json::Value) {
    use std::io::Write;
    if let Ok(mut f) = std::fs::OpenOptions::new().create(true).append(true).open(run.join("train.jsonl")) {
        let _ = writeln!(f, "{line}");
    }
}

/// Load the training material of a dataset with the given encoder.
pub fn load_training_data(data: &Path, enc: &TextEncoder) -> Result<(Dataset, Vec<SkeletonData>)> {
    load_training_data_except(data, enc, &[], RootStd::Pooled)
}

/// As [`load_training_data`], leaving out the named skeletons, with each skeleton's std in the units of a run
/// that normalises its root by `root_std` ([`RootStd::apply`]).
pub fn load_training_data_except(data: &Path, enc: &TextEncoder, hold_out: &[String], root_std: RootStd) -> Result<(Dataset, Vec<SkeletonData>)> {
    let ds = Dataset::load(data)?;
    for h in hold_out {
        if !ds.skeletons.iter().any(|c| &c.name == h) {
            return Err(Error::file(data, format!("--hold-out {h}: no such skeleton in the dataset")));
        }
    }
    // embeddings cached by `preprocess --text-encoder` are used when they come from the same encoder
    let cached = ds.manifest.parameters.get("text_encoder").and_then(|v| serde_json::from_value::<TextEncoder>(v.clone()).ok()).is_some_and(|e| &e == enc);
    let mut out = Vec::new();
    for ((cond, clips), entry) in ds.skeletons.iter().zip(&ds.motions).zip(&ds.manifest.skeletons) {
        if clips.is_empty() || hold_out.contains(&cond.name) {
            continue;
        }
        let cache = data.join(&entry.dir).join("name_embeddings.npy");
        let names = if cached && cache.exists() {
            let a = crate::io::read_npy_f32(&cache)?;
            crate::io::check_shape(&cache, a.shape(), &[Some(cond.num_joints()), Some(enc.dim())], "name embeddings")?;
            crate::io::check_finite(&cache, a.as_slice().unwrap_or(&[]))?;
            a.into_dimensionality().expect("checked")
        } else {
            crate::text::name_embeddings(&cond.joint_names, enc)?
        };
        let mut run_cond = cond.clone();
        root_std.apply(&mut run_cond.std);
        let sk = SkeletonData::new(run_cond, clips.clone(), names).map_err(|e| Error::file(data, format!("skeleton {}: its clips cannot be drawn by frames ({e})", cond.name)))?;
        out.push(sk);
    }
    if out.is_empty() {
        return Err(Error::file(data, "the dataset has no motion clips"));
    }
    Ok((ds, out))
}

/// What one optimisation step learns from: a batch, its diffusion timesteps `t` and noise, the weight of the
/// geodesic loss.
pub struct StepInputs<'a> {
    pub diff: &'a Diffusion,
    pub batch: &'a Batch,
    pub t: &'a [usize],
    pub noise: &'a Tensor,
    pub lambda_geo: f64,
    /// Per-sample weights of the x0 MSE ([`LossWeighting::weights`]); `None`: all 1.
    pub mse_weights: Option<&'a [f64]>,
}

/// One optimisation step of the candle model on a batch; returns (loss, mse, geodesic) batch means.
pub fn train_step(model: &AnyTop, vars: &[(String, candle_core::Var)], opt: &mut AdamW, step: &StepInputs, drop: &Dropper) -> Result<(f64, f64, f64)> {
    let StepInputs { diff, batch, t, noise, lambda_geo, mse_weights } = *step;
    let ce = |e: candle_core::Error| Error::compute("training step failed", e);
    let x_t = diff.q_sample(&batch.x0, t, noise).map_err(ce)?;
    let ts: Vec<u32> = t.iter().map(|&i| diff.timestep_map[i]).collect();
    let mut cond = std::borrow::Cow::Borrowed(&batch.cond);
    if model.config.self_condition {
        // explicit zeros on the other steps, so that the maps get their (zero) gradient and the optimizer
        // decays their moments as the fast path's does
        let prev = match self_conditioned_step(drop.seed()) {
            true => model.forward(&x_t, &ts, &batch.cond, None, false).map_err(ce)?.x0.detach(),
            false => x_t.zeros_like().map_err(ce)?,
        };
        cond.to_mut().x_self = Some(prev);
    }
    let out = model.forward(&x_t, &ts, &cond, Some(drop), false).map_err(ce)?;
    let (b, nf, nj, _) = batch.x0.dims4().map_err(ce)?;
    let c = &batch.cond;
    let mask = valid_mask(b, nf, nj, &c.lengths, &c.n_joints, batch.x0.device()).map_err(ce)?;
    let mse = masked_mse(&batch.x0, &out.x0, &mask, &c.lengths, &c.n_joints).map_err(ce)?;
    let geo = geodesic_loss(&batch.x0, &out.x0, &batch.mean, &batch.std, &mask, &c.lengths, &c.n_joints).map_err(ce)?;
    let weighted = weighted_mse(&mse, mse_weights).map_err(ce)?;
    let loss = (&weighted + (&geo * lambda_geo).map_err(ce)?).map_err(ce)?.mean_all().map_err(ce)?;
    let grads = loss.backward().map_err(ce)?;
    opt.step(vars, &grads).map_err(ce)?;
    let s = |t: &Tensor| -> Result<f64> { Ok(t.mean_all().and_then(|v| v.to_scalar::<f32>()).map_err(ce)? as f64) };
    Ok((s(&loss)?, s(&mse)?, s(&geo)?))
}

/// Whether the training step whose dropout seed is `drop_seed` conditions a self-conditioned model on its
/// own estimate (half of the steps, as Chen et al. 2022) rather than on zeros: drawn from the seed, so that
/// both engines and a resumed run make the same choice.
pub fn self_conditioned_step(drop_seed: u64) -> bool {
    mix(drop_seed, 0x5e1f_c0d1) & 1 == 1
}

/// Draw the batch, timesteps and noise of `step`.
pub fn step_inputs(data: &[SkeletonData], cfg: &TrainConfig, model: &ModelConfig, diff: &Diffusion, step: u64, device: &Device) -> Result<(Batch, Vec<usize>, Tensor, u64)> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mix(cfg.seed, step));
    let crops = Crops { frames: cfg.crop_frames, positions: cfg.frame_positions, wrap_loops: cfg.loop_crops, clips: cfg.clip_sampling, chain: cfg.chain_clips };
    let samples = (0..cfg.batch_size).map(|_| draw(data, crops, cfg.augment, &mut rng)).collect::<Result<Vec<_>>>()?;
    let batch = collate(&samples, cfg.crop_frames, model.d_max, device).map_err(|e| Error::compute("collating the batch", e))?;
    let t: Vec<usize> = (0..cfg.batch_size).map(|_| rng.random_range(0..diff.num_steps())).collect();
    let n = batch.x0.elem_count();
    let noise: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut rng)).collect();
    let noise = Tensor::from_vec(noise, batch.x0.shape(), device).map_err(|e| Error::compute("the noise tensor", e))?;
    Ok((batch, t, noise, rng.random()))
}

/// Build a model on a fresh VarMap (weights initialised deterministically from `seed`).
pub fn build_model(cfg: &ModelConfig, device: &Device) -> Result<(AnyTop, VarMap)> {
    let vm = VarMap::new();
    let vb = VarBuilder::from_varmap(&vm, DType::F32, device);
    let m = AnyTop::new(cfg, vb).map_err(|e| Error::compute("cannot build the model", e))?;
    Ok((m, vm))
}

fn sorted_vars(vm: &VarMap) -> Vec<(String, candle_core::Var)> {
    let data = vm.data().lock().expect("varmap");
    let mut v: Vec<(String, candle_core::Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Re-initialise every variable from a seeded RNG (candle's initialisers use an unseedable RNG), keeping
/// each tensor's scale: uniform ±1/sqrt(fan_in) for matrices, zeros for biases, ones for norm weights,
/// N(0,1) for embeddings.
pub fn seeded_init(vm: &VarMap, seed: u64) -> Result<()> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for (name, var) in sorted_vars(vm) {
        let shape = var.shape().clone();
        let n = shape.elem_count();
        let dims = shape.dims().to_vec();
        let vals: Vec<f32> = if name.contains("norm") && name.ends_with("weight") {
            vec![1.0; n]
        } else if name.ends_with("bias") {
            vec![0.0; n]
        } else if name.ends_with("_emb.weight") {
            (0..n).map(|_| StandardNormal.sample(&mut rng)).collect()
        } else {
            let fan_in = *dims.last().unwrap_or(&1) as f32;
            let b = 1.0 / fan_in.sqrt();
            (0..n).map(|_| rng.random_range(-b..b)).collect()
        };
        let t = Tensor::from_vec(vals, shape, var.device()).map_err(|e| Error::compute(format!("initialising {name}"), e))?;
        var.set(&t).map_err(|e| Error::compute(format!("initialising {name}"), e))?;
    }
    Ok(())
}

/// The options that replace a run's recipe from the current step on, alike for a new run (over the preset)
/// and on `--resume` (over the run's record). The switches only turn a feature on: a resumed run keeps what
/// it has.
fn apply_overrides(t: &mut TrainConfig, m: &mut ModelConfig, opts: &TrainOptions) {
    if let Some(lr) = opts.lr {
        t.lr = lr;
    }
    if let Some(b) = opts.batch_size {
        t.batch_size = b;
    }
    if let Some(p) = opts.frame_positions {
        t.frame_positions = p;
    }
    if let Some(w) = opts.loss_weighting {
        t.loss_weighting = w;
    }
    if let Some(c) = opts.clip_sampling {
        t.clip_sampling = c;
    }
    if let Some(a) = opts.augment {
        t.augment = a;
    }
    t.loop_crops |= opts.loop_crops;
    t.chain_clips |= opts.chain_clips;
    m.temporal_relative_bias |= opts.temporal_relative_bias;
    m.self_condition |= opts.self_condition;
    if let Some(p) = opts.dropout {
        m.dropout = p;
    }
}

/// Refine a run's cosine schedule to `steps` steps: the network is shown, for each step of the finer
/// schedule, the timestep of the coarser one with the same noise level ([`ModelConfig::timestep_scale`]),
/// so it continues from the function it learned; the input skip's weights follow the new schedule.
pub fn refine_schedule(t: &mut TrainConfig, m: &mut ModelConfig, steps: usize) {
    m.timestep_scale *= t.diffusion_steps as f64 / steps as f64;
    m.x0_skip_schedule = m.x0_skip_schedule.map(|_| steps);
    t.diffusion_steps = steps;
}

/// Run (or resume) training.
pub fn train(opts: &TrainOptions) -> Result<TrainReport> {
    opts.validate()?;
    let run = &opts.out;
    let resuming = opts.resume && run.join("state.json").exists();
    let (cfg, model_cfg, enc) = if resuming {
        let rc = RunConfig::read(run)?;
        let (mut t, mut m) = (rc.train.clone(), rc.model.clone());
        apply_overrides(&mut t, &mut m, opts);
        if let Some(n) = opts.diffusion_steps.filter(|&n| n != t.diffusion_steps) {
            if n < t.diffusion_steps {
                return Err(Error::file(
                    run.join("config.json"),
                    format!(
                        "the run's noise schedule has {} steps; a resumed run can refine it (--diffusion-steps above {0}), not coarsen it to {n} (sample --steps {n} samples on fewer steps)",
                        t.diffusion_steps
                    ),
                ));
            }
            refine_schedule(&mut t, &mut m, n);
        }
        // a new --steps target or checkpoint interval alone leaves the record as it is
        let recipe_changed = t != rc.train || m != rc.model;
        if let Some(s) = opts.steps {
            t.steps = s;
        }
        if let Some(s) = opts.save_every {
            t.save_every = s;
        }
        if let Some(r) = opts.root_std.filter(|&r| r != t.root_std) {
            return Err(Error::file(
                run.join("config.json"),
                format!(
                    "the run normalises the root with --root-std {}, not {}; it fixes what the network's units mean, so it is chosen when a run starts",
                    t.root_std.name(),
                    r.name()
                ),
            ));
        }
        if opts.x0_skip && m.x0_skip_schedule.is_none() {
            return Err(Error::file(
                run.join("config.json"),
                "the run predicts x0 without the input skip; --x0-skip changes what the network's output means, so it is chosen when a run starts",
            ));
        }
        if recipe_changed {
            t.validate()?;
            // the run's record says what it trains with from now on
            let rc = RunConfig { train: t.clone(), model: m.clone(), ..rc.clone() };
            crate::io::write_atomic(&run.join("config.json"), serde_json::to_string_pretty(&rc).expect("json").as_bytes())?;
        }
        (t, m, rc.text_encoder)
    } else {
        if run.join("state.json").exists() {
            return Err(Error::file(run, "holds a training run already: pass --resume to continue it, or choose another --out"));
        }
        let (mut m, mut t) = preset(&opts.preset, opts.text_encoder.dim())?;
        apply_overrides(&mut t, &mut m, opts);
        if let Some(s) = opts.steps {
            t.steps = s;
        }
        if let Some(s) = opts.seed {
            t.seed = s;
        }
        if let Some(s) = opts.save_every {
            t.save_every = s;
        }
        if let Some(r) = opts.root_std {
            t.root_std = r;
        }
        if let Some(n) = opts.diffusion_steps {
            t.diffusion_steps = n;
        }
        m.x0_skip_schedule = opts.x0_skip.then_some(t.diffusion_steps);
        (t, m, opts.text_encoder.clone())
    };
    cfg.validate()?;
    if let Some(n) = model_cfg.x0_skip_schedule.filter(|&n| n != cfg.diffusion_steps) {
        return Err(Error::file(run.join("config.json"), format!("model.x0_skip_schedule is {n} steps but train.diffusion_steps {}: they must agree", cfg.diffusion_steps)));
    }
    let (ds, data) = load_training_data_except(&opts.data, &enc, &opts.hold_out, cfg.root_std)?;
    std::fs::create_dir_all(run).map_err(|e| Error::io(run, e))?;
    let diff = Diffusion::cosine(cfg.diffusion_steps);
    let engine = Engine::for_device(opts.engine, &opts.device);
    let (model, mut vm) = build_model(&model_cfg, &opts.device)?;
    let mut state = RunState { step: 0, lr: cfg.lr };
    let mut restored = None;
    if resuming {
        let wp = run.join("model.safetensors");
        AnyTop::load_weights(&mut vm, &wp).map_err(|e| match e {
            Error::Codec { path, what, source } => Error::Codec { path, what: format!("{what} (the model's sizes are those of {})", run.join("config.json").display()), source },
            e => e,
        })?;
        crate::io::check_finite_tensors(&wp, vm.data().lock().map_err(|_| Error::invalid("variable map poisoned"))?.iter().map(|(k, v)| (k.as_str(), v.as_tensor())))?;
        let p = run.join("optimizer.safetensors");
        let t = candle_core::safetensors::load(&p, &opts.device).map_err(|e| Error::codec(&p, "corrupted optimizer state", e))?;
        crate::io::check_finite_tensors(&p, t.iter().map(|(k, v)| (k.as_str(), v)))?;
        let sp = run.join("state.json");
        state = serde_json::from_str(&std::fs::read_to_string(&sp).map_err(|e| Error::io(&sp, e))?).map_err(|e| Error::codec(&sp, "invalid run state", e))?;
        let saved_t = t.get("step").and_then(|s| s.to_vec1::<u32>().ok()).and_then(|v| v.first().copied()).unwrap_or(0) as u64;
        if saved_t != state.step {
            return Err(Error::file(&p, format!("optimizer is at step {saved_t} but {} says {}: inconsistent checkpoint", sp.display(), state.step)));
        }
        restored = Some((t, p));
    } else {
        seeded_init(&vm, cfg.seed)?;
        let rc = RunConfig {
            format: "anytop-run".into(),
            feature_layout_version: crate::FEATURE_LAYOUT_VERSION,
            code_version: env!("CARGO_PKG_VERSION").into(),
            model: model_cfg.clone(),
            train: cfg.clone(),
            text_encoder: enc.clone(),
            dataset: opts.data.display().to_string(),
            fps: ds.manifest.skeletons.first().map(|s| s.fps).unwrap_or(30.0),
            skeletons: data.iter().map(|d| d.cond.name.clone()).collect(),
            skeleton_fps: ds.manifest.skeletons.iter().filter(|s| data.iter().any(|d| d.cond.name == s.name)).map(|s| (s.name.clone(), s.fps)).collect(),
            prior_std: prior_std(&data.iter().map(|d| d.cond.clone()).collect::<Vec<_>>()),
        };
        crate::io::write_atomic(&run.join("config.json"), serde_json::to_string_pretty(&rc).expect("json").as_bytes())?;
        write_run_skeletons(run, &data)?;
        let _ = std::fs::remove_file(run.join("train.jsonl"));
    }
    let mut trainer = match engine {
        Engine::Fast => {
            let fm = crate::model::fast::FastModel::from_varmap(&model_cfg, &vm)?;
            let mut tr = fast::FastTrainer::new(fm, cfg.lr, cfg.weight_decay);
            if let Some((t, p)) = &restored {
                let tensors: std::collections::HashMap<String, Tensor> = t.clone();
                tr.opt.restore(&tr.model, &tensors, state.step, p)?;
            }
            drop(model);
            Trainer::Fast(tr)
        }
        Engine::Candle => {
            let mut opt = AdamW::new(cfg.lr, cfg.weight_decay);
            if let Some((t, p)) = restored {
                opt.restore(t, state.step, &p)?;
            }
            let vars = sorted_vars(&vm);
            Trainer::Candle { model, vm, vars, opt, config: model_cfg.clone() }
        }
    };
    // the averaged weights: resumed from the run, else started from the current weights
    let ema_path = run.join(EMA_FILE);
    let mut ema = Ema { decay: cfg.ema_decay, values: trainer.flat_weights()? };
    if resuming && ema_path.exists() {
        ema.values = crate::model::fast::FastModel::load(&model_cfg, &ema_path)?.params;
    }
    let bar = opts.progress.begin("train", cfg.steps);
    bar.set_position(state.step);
    let t0 = std::time::Instant::now();
    let start_step = state.step;
    let (mut first, mut last) = (f64::NAN, f64::NAN);
    let mut interrupted = false;
    let mut smooth_loss = f64::NAN;
    while state.step < cfg.steps {
        if opts.stop.is_requested() {
            interrupted = true;
            break;
        }
        let step = state.step;
        let lr = cfg.lr * cfg.lr_decay.powi((step / cfg.lr_decay_every.max(1)) as i32);
        trainer.set_lr(lr);
        let (batch, t, noise, drop_seed) = step_inputs(&data, &cfg, &model_cfg, &diff, step, &opts.device)?;
        let mse_weights = cfg.loss_weighting.weights(&diff, &t);
        let (loss, mse, geo) =
            trainer.step(&StepInputs { diff: &diff, batch: &batch, t: &t, noise: &noise, lambda_geo: cfg.lambda_geo, mse_weights: mse_weights.as_deref() }, drop_seed)?;
        trainer.update_ema(&mut ema, step)?;
        if !loss.is_finite() {
            return Err(Error::invalid(format!("loss became {loss} at step {step}; lower the learning rate")));
        }
        if first.is_nan() {
            first = loss;
        }
        last = loss;
        smooth_loss = if smooth_loss.is_nan() { loss } else { 0.98 * smooth_loss + 0.02 * loss };
        state.step += 1;
        state.lr = lr;
        let done = state.step - start_step;
        let sps = done as f64 / t0.elapsed().as_secs_f64().max(1e-9);
        bar.set_position(state.step);
        bar.set_message(format!("loss {smooth_loss:.4} {sps:.2} steps/s"));
        if state.step.is_multiple_of(cfg.log_every) || state.step == cfg.steps {
            append_log(run, &serde_json::json!({"step": state.step, "loss": loss, "mse": mse, "geodesic": geo, "lr": lr, "steps_per_s": sps}));
        }
        if state.step.is_multiple_of(cfg.save_every) && state.step < cfg.steps {
            trainer.save_ema(run, &ema)?;
            trainer.save(run, &state)?;
        }
    }
    trainer.save_ema(run, &ema)?;
    trainer.save(run, &state)?;
    bar.finish();
    let done = state.step - start_step;
    Ok(TrainReport { step: state.step, steps_trained: done, first_loss: first, last_loss: last, interrupted, steps_per_second: done as f64 / t0.elapsed().as_secs_f64().max(1e-9) })
}

/// A deterministic validation loss: `n` batches drawn with `seed` (no augmentation, no dropout), timesteps
/// spread evenly over the schedule. Used to check that training makes progress. It is the unweighted x0
/// loss whatever the run's [`LossWeighting`], so that runs compare.
pub fn validation_loss(model: &Denoiser, data: &[SkeletonData], cfg: &TrainConfig, model_cfg: &ModelConfig, seed: u64, n: usize, device: &Device) -> Result<f64> {
    let (mse, geo) = validation_terms(model, data, cfg, model_cfg, seed, n, device)?;
    Ok(mse + cfg.lambda_geo * geo)
}

/// The two terms of [`validation_loss`], each averaged over the `n` batches: the masked x0 MSE (normalised
/// features) and the geodesic rotation loss.
pub fn validation_terms(model: &Denoiser, data: &[SkeletonData], cfg: &TrainConfig, model_cfg: &ModelConfig, seed: u64, n: usize, device: &Device) -> Result<(f64, f64)> {
    Ok(denoising_terms(model, data, cfg, model_cfg, seed, n, device)?[0])
}

/// The loss terms `(mse, geodesic)` of one validation crop.
type Terms = (f64, f64);

/// One validation crop of [`denoising_crops`]: its step of the schedule and the loss terms of the model, of
/// the *mean predictor* (x0 = the skeleton's mean, 0 in normalised units, whatever the input) and of the
/// model *blind*: called at the last step with pure noise for its input, so that nothing of the crop reaches
/// it but its conditions (rig, rest pose, joint names, frame positions, valid length).
struct CropTerms {
    t: usize,
    model: Terms,
    mean: Terms,
    blind: Option<Terms>,
}

/// [`validation_terms`] of the model and, on the same crops, of the mean predictor: `[model, mean]`.
fn denoising_terms(model: &Denoiser, data: &[SkeletonData], cfg: &TrainConfig, model_cfg: &ModelConfig, seed: u64, n: usize, device: &Device) -> Result<[Terms; 2]> {
    let crops = denoising_crops(model, data, cfg, model_cfg, seed, n, false, device)?;
    Ok([average(crops.iter().map(|c| c.model)), average(crops.iter().map(|c| c.mean))])
}

fn average(terms: impl Iterator<Item = Terms>) -> Terms {
    let (mut n, mut sum) = (0usize, (0.0, 0.0));
    for (m, g) in terms {
        n += 1;
        sum = (sum.0 + m, sum.1 + g);
    }
    (sum.0 / n.max(1) as f64, sum.1 / n.max(1) as f64)
}

/// The terms of every crop of `n` deterministic batches (no augmentation, timesteps spread evenly over the
/// schedule); the blind terms only when `blind` (they cost a second forward pass).
#[allow(clippy::too_many_arguments)]
fn denoising_crops(
    model: &Denoiser,
    data: &[SkeletonData],
    cfg: &TrainConfig,
    model_cfg: &ModelConfig,
    seed: u64,
    n: usize,
    blind: bool,
    device: &Device,
) -> Result<Vec<CropTerms>> {
    let diff = Diffusion::cosine(cfg.diffusion_steps);
    let ce = |e: candle_core::Error| Error::compute("validation loss", e);
    let per_crop = |t: Tensor| -> Result<Vec<f64>> { Ok(t.to_vec1::<f32>().map_err(ce)?.into_iter().map(f64::from).collect()) };
    let mut crops = Vec::new();
    for k in 0..n {
        let vcfg = TrainConfig { augment: false, seed: seed ^ 0x5eed, ..cfg.clone() };
        let (batch, _, noise, _) = step_inputs(data, &vcfg, model_cfg, &diff, k as u64, device)?;
        let b = cfg.batch_size;
        // crop i of batch k is number i n + k of the b n crops, noised at that fraction of the schedule
        let t: Vec<usize> = (0..b).map(|i| (i * n + k) * diff.num_steps() / (b * n)).collect();
        let x_t = diff.q_sample(&batch.x0, &t, &noise).map_err(ce)?;
        let ts: Vec<u32> = t.iter().map(|&i| diff.timestep_map[i]).collect();
        let (bb, nf, nj, _) = batch.x0.dims4().map_err(ce)?;
        let c = &batch.cond;
        let mask = valid_mask(bb, nf, nj, &c.lengths, &c.n_joints, device).map_err(ce)?;
        let terms = |x0: &Tensor| -> Result<Vec<Terms>> {
            let mse = per_crop(masked_mse(&batch.x0, x0, &mask, &c.lengths, &c.n_joints).map_err(ce)?)?;
            let geo = per_crop(geodesic_loss(&batch.x0, x0, &batch.mean, &batch.std, &mask, &c.lengths, &c.n_joints).map_err(ce)?)?;
            Ok(mse.into_iter().zip(geo).collect())
        };
        let with_model = terms(&model.forward(&x_t, &ts, c, false)?.x0)?;
        let at_mean = terms(&batch.x0.zeros_like().map_err(ce)?)?;
        let blind_terms = match blind {
            true => Some(terms(&model.forward(&noise, &vec![diff.timestep_map[diff.num_steps() - 1]; bb], c, false)?.x0)?),
            false => None,
        };
        for i in 0..bb {
            crops.push(CropTerms { t: t[i], model: with_model[i], mean: at_mean[i], blind: blind_terms.as_ref().map(|b| b[i]) });
        }
    }
    Ok(crops)
}

/// A trained model's denoising loss on one skeleton ([`skeleton_losses`]).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct SkeletonLoss {
    pub name: String,
    /// Whether the model was trained on it (else it was held out, or not in the run's data).
    pub seen: bool,
    /// `mse + lambda_geo * geodesic`: the training objective, unweighted over the timesteps.
    pub loss: f64,
    pub mse: f64,
    pub geodesic: f64,
    /// The same loss, on the same crops, of predicting the skeleton's mean pose for every frame (x0 = 0 in
    /// normalised units): what the loss would be had the model learned nothing about this rig's motion.
    pub mean_baseline: f64,
    /// The loss of the model *blind*, on the same crops: called at the last step of the schedule with pure
    /// noise for its input, so that it sees nothing of the crop but its conditions (rig, rest pose, joint
    /// names, frame positions, valid length). What it should reach there is the spread of the rig's motion
    /// around its average (near `mean_baseline` for a rig of many clips); far below it, the conditions
    /// alone tell the model which crop it is denoising, and its samples, drawn with the same conditions,
    /// do not depend on their noise (one clip whatever the seed).
    pub blind: f64,
    /// The loss and the mean predictor's over each fifth of the schedule, least noise first.
    pub by_noise: Vec<NoiseBand>,
}

/// [`SkeletonLoss`] over the crops noised at steps `steps.0 ..= steps.1` of the schedule.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct NoiseBand {
    pub steps: (usize, usize),
    /// Crops noised in the band (the timesteps are spread evenly over all of the skeleton's crops).
    pub crops: usize,
    pub loss: f64,
    pub mean_baseline: f64,
}

/// Bands of the schedule that [`SkeletonLoss::by_noise`] splits the loss into.
pub const NOISE_BANDS: usize = 5;

impl SkeletonLoss {
    /// `loss / mean_baseline`: the share of the mean predictor's loss that remains (1 = no better than the
    /// mean pose), comparable between rigs whose data vary by different amounts. None for a rig whose
    /// crops never leave its mean pose (a baseline of 0: nothing to compare with).
    pub fn vs_mean(&self) -> Option<f64> {
        share_of_mean(self.loss, self.mean_baseline)
    }

    /// `blind / mean_baseline` (about 1 when the model needs its input to tell the rig's crops apart, near 0
    /// when its conditions give the crop away); None for a rig that does not move.
    pub fn blind_vs_mean(&self) -> Option<f64> {
        share_of_mean(self.blind, self.mean_baseline)
    }
}

impl NoiseBand {
    /// `loss / mean_baseline` over the band ([`SkeletonLoss::vs_mean`]).
    pub fn vs_mean(&self) -> Option<f64> {
        share_of_mean(self.loss, self.mean_baseline)
    }
}

/// `loss / mean_baseline`, None for a rig that does not move (a baseline of about 0).
fn share_of_mean(loss: f64, mean_baseline: f64) -> Option<f64> {
    (mean_baseline > MIN_MEAN_BASELINE).then(|| loss / mean_baseline)
}

/// Mean-pose baselines at or below this are a rig that does not move ([`SkeletonLoss::vs_mean`]).
const MIN_MEAN_BASELINE: f64 = 1e-9;

/// Crops per batch of [`skeleton_losses`], whatever the run's batch size.
pub const LOSS_BATCH: usize = 8;

/// For every skeleton of the processed dataset at `data`, the denoising loss of the checkpoint over
/// `batches` deterministic batches of [`LOSS_BATCH`] crops of that skeleton alone ([`validation_loss`]: no
/// augmentation, no dropout, timesteps spread over the schedule). Which rigs a model has learned, and how
/// the held-out ones compare with the seen, in a minute instead of a sampling evaluation. The draws do not
/// depend on how the run sampled its crops (clips uniform, crops at their clip positions, no wrapping):
/// with the same `seed`, any two checkpoints of the same crop length are scored on the same crops,
/// timesteps and noise, so their difference is not sampling noise. The joint names are embedded with the
/// checkpoint's text encoder.
pub fn skeleton_losses(
    ck: &crate::inference::Checkpoint,
    data: &Path,
    batches: usize,
    seed: u64,
    device: &Device,
    progress: &crate::progress::Progress,
) -> Result<Vec<SkeletonLoss>> {
    skeleton_losses_with(ck, data, batches, seed, LossCrops::Reference, device, progress)
}

/// Which crops [`skeleton_losses_with`] scores a run on.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum LossCrops {
    /// [`loss_protocol`]'s, whatever the run trained with: any two checkpoints are scored on the same crops.
    #[default]
    Reference,
    /// The run's own crop sampling (its clip sampling, frame positions, `--loop-crops`, `--chain-clips`), in
    /// batches of [`LOSS_BATCH`]: what the run trains on, e.g. its *blind* figure with the giveaway of a
    /// clip's length removed by `--chain-clips`.
    Run,
}

/// [`skeleton_losses`] on the reference's crops or on the run's own ([`LossCrops`]).
#[allow(clippy::too_many_arguments)]
pub fn skeleton_losses_with(
    ck: &crate::inference::Checkpoint,
    data: &Path,
    batches: usize,
    seed: u64,
    crops: LossCrops,
    device: &Device,
    progress: &crate::progress::Progress,
) -> Result<Vec<SkeletonLoss>> {
    if batches == 0 {
        return Err(Error::invalid("the loss needs at least one batch per skeleton"));
    }
    let (_, skeletons) = load_training_data_except(data, &ck.config.text_encoder, &[], ck.config.train.root_std)?;
    let cfg = &match crops {
        LossCrops::Reference => loss_protocol(&ck.config.train),
        LossCrops::Run => TrainConfig { batch_size: LOSS_BATCH, ..ck.config.train.clone() },
    };
    let model_cfg = &ck.config.model;
    let bar = progress.begin("skeletons", skeletons.len() as u64);
    let mut out = Vec::with_capacity(skeletons.len());
    for (i, sk) in skeletons.iter().enumerate() {
        let crops = denoising_crops(&ck.model, &skeletons[i..i + 1], cfg, model_cfg, seed, batches, true, device)?;
        let loss = |t: Terms| t.0 + cfg.lambda_geo * t.1;
        let (mse, geodesic) = average(crops.iter().map(|c| c.model));
        let mean_baseline = loss(average(crops.iter().map(|c| c.mean)));
        let blind = loss(average(crops.iter().filter_map(|c| c.blind)));
        let steps = cfg.diffusion_steps;
        let by_noise = (0..NOISE_BANDS)
            .map(|k| {
                let steps = (k * steps / NOISE_BANDS, (k + 1) * steps / NOISE_BANDS - 1);
                let band: Vec<&CropTerms> = crops.iter().filter(|c| (steps.0..=steps.1).contains(&c.t)).collect();
                let (model, mean) = (average(band.iter().map(|c| c.model)), average(band.iter().map(|c| c.mean)));
                NoiseBand { steps, crops: band.len(), loss: loss(model), mean_baseline: loss(mean) }
            })
            .collect();
        let name = sk.cond.name.clone();
        let seen = ck.config.skeletons.contains(&name);
        out.push(SkeletonLoss { name, seen, loss: loss((mse, geodesic)), mse, geodesic, mean_baseline, blind, by_noise });
        bar.inc(1);
    }
    bar.finish();
    Ok(out)
}

/// The draws [`skeleton_losses`] scores a run on: its crop length, diffusion schedule and loss weights, but
/// [`LOSS_BATCH`] crops per batch, clips uniform, crops at their clip positions and no wrapping, whatever the
/// run trained with.
pub fn loss_protocol(run: &TrainConfig) -> TrainConfig {
    TrainConfig { batch_size: LOSS_BATCH, clip_sampling: ClipSampling::Uniform, frame_positions: FramePositions::Crop, loop_crops: false, chain_clips: false, ..run.clone() }
}

/// The table `anytop loss` prints: one row per skeleton in the dataset's order, then the mean of the seen
/// and of the other skeletons.
pub fn format_skeleton_losses(rows: &[SkeletonLoss]) -> String {
    let ratio = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.3}"));
    let bands = rows.first().map_or(Vec::new(), |r| r.by_noise.iter().map(|b| format!("t{}-{}", b.steps.0, b.steps.1)).collect());
    let mut s = format!("{:<24} {:<8} {:>8} {:>8} {:>9} {:>10} {:>8} {:>7}", "skeleton", "", "loss", "mse", "geodesic", "mean pose", "vs mean", "blind");
    for b in &bands {
        s += &format!(" {b:>7}");
    }
    s += "\n";
    for r in rows {
        let kind = if r.seen { "seen" } else { "held out" };
        s += &format!(
            "{:<24} {:<8} {:>8.4} {:>8.4} {:>9.4} {:>10.4} {:>8} {:>7}",
            r.name,
            kind,
            r.loss,
            r.mse,
            r.geodesic,
            r.mean_baseline,
            ratio(r.vs_mean()),
            ratio(r.blind_vs_mean())
        );
        for b in &r.by_noise {
            s += &format!(" {:>7}", ratio(b.vs_mean()));
        }
        s += "\n";
    }
    for (label, seen) in [("seen", true), ("held out", false)] {
        let l: Vec<&SkeletonLoss> = rows.iter().filter(|r| r.seen == seen).collect();
        if !l.is_empty() {
            let loss = l.iter().map(|r| r.loss).sum::<f64>() / l.len() as f64;
            let mean_of = |v: Vec<f64>| if v.is_empty() { "-".to_string() } else { format!("{:.3}", v.iter().sum::<f64>() / v.len() as f64) };
            let vs = mean_of(l.iter().filter_map(|r| r.vs_mean()).collect());
            let blind = mean_of(l.iter().filter_map(|r| r.blind_vs_mean()).collect());
            s += &format!("{label}: mean loss {loss:.4}, mean vs mean pose {vs}, blind {blind} (rigs that move), over {} skeletons\n", l.len());
        }
    }
    s += "vs mean: loss / mean pose's; blind: the loss with pure noise for input at the last step, / mean pose's (near 0: the conditions give the crop away); tA-B: vs mean over steps A..=B\n";
    s
}
