//! The AnyTop denoiser (`anytop-reference.md` §3): enrichment of per-joint tokens (motion, rest pose as
//! frame 0, joint-name embedding, positional encoding), four skeletal-temporal transformer (STT) layers —
//! skeletal attention over joints with topology biases (GRPE-style graph distance and relation embeddings),
//! temporal attention within a window — and per-joint output heads predicting the clean motion x0.
//!
//! Tensor layout: `(B, T, J, D)` with `T = F + 1` (token 0 is the rest pose). Batches pad joints to the
//! batch maximum and frames to the batch's crop length; masks are built per sample. Weight names are the
//! official PyTorch state-dict keys, so `anytop_init.safetensors` loads as it is.

pub mod fast;
mod layers;
pub mod ops;

pub use layers::{sinusoidal_embedding, Dropper, SttLayer};

use crate::error::{Error, Result as AResult};
use candle_core::{DType, Device, Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

/// Name of the temporal attention's relative-offset biases in a layer (`…temporal_attn.<this>`); not an
/// official key.
pub const RELATIVE_BIAS: &str = "relative_position_bias";

/// Prefix of the self-conditioning embeddings (`input_process.<this>root_embedding.weight`, `…joint…`); not
/// official keys.
pub const SELF_COND: &str = "self_cond_";

/// The group of tensors a checkpoint may lack as a whole (an older run that a resume turns them on for):
/// read as zeros then.
pub fn late_group(name: &str) -> Option<&'static str> {
    if name.ends_with(RELATIVE_BIAS) {
        Some(RELATIVE_BIAS)
    } else if name.strip_prefix("input_process.").is_some_and(|rest| rest.starts_with(SELF_COND)) {
        Some(SELF_COND)
    } else {
        None
    }
}

/// Hyper-parameters of the denoiser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub latent_dim: usize,
    pub ff_size: usize,
    pub num_layers: usize,
    pub num_heads: usize,
    pub dropout: f32,
    pub feature_len: usize,
    /// Width of the joint-name embeddings (768 for T5-base, 384 for MiniLM).
    pub text_dim: usize,
    /// Temporal attention window W: a frame sees (W-1)/2 frames back and (W-1)/2 + 1 forward (the
    /// reference's off-by-one), plus the rest-pose token.
    pub temporal_window: usize,
    /// Graph distances are clipped at `d_max`: `d_max + 1` distance embeddings.
    pub d_max: usize,
    pub num_relations: usize,
    /// A learned bias per head and frame offset in the temporal attention (not in the paper or the official
    /// code, so off for their sizes and in older runs): `score_ij = q_i·k_j / sqrt(dh) + β_h[j - i + half]`
    /// for the window's tokens `j >= 1`; token 0 (the rest pose) gets none. Zero at the start, so a run that
    /// turns it on computes the same function until it trains it. It tells the attention how far apart two
    /// frames are, which the absolute sinusoidal positions alone do poorly in the small presets.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub temporal_relative_bias: bool,
    /// The noisy input's skip to the output (not in the paper or the official code, so off for their
    /// sizes and in older runs): with `Some(n)` the prediction is
    /// `x0 = sqrt(ᾱ_t) · x_t + sqrt(1 − ᾱ_t) · F(x_t, t)`, `ᾱ` of the cosine schedule of `n` steps (the run's
    /// diffusion steps), instead of `x0 = F(x_t, t)`. The loss stays on x0. It is the unit-variance
    /// preconditioning of Karras et al. 2022 (EDM) with σ_data = 1 (the features are normalised), i.e. the
    /// network predicts −v of Salimans & Ho 2022: at low noise the prediction is near x_t by construction,
    /// where the reference's network has to learn to copy its input through every layer.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub x0_skip_schedule: Option<usize>,
    /// Self-conditioning (Chen, Zhang & Hinton 2022, "Analog Bits"; not in the paper or the official code,
    /// so off for their sizes and in older runs): the network also sees its own previous estimate of x0,
    /// `tokens += W_self · x0_prev` per frame token (`W_self` one `(D, 13)` map for the root, one for the
    /// other joints; initialised as any linear weight in a new run, at zero when a resume turns it on for an
    /// older run), so that each denoising step can refine the decision of the last
    /// instead of making it again from the noise. Training feeds zeros or, on half of the steps (drawn from
    /// the step's dropout seed), the network's own no-gradient estimate from the same noisy input; sampling
    /// feeds the previous step's.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub self_condition: bool,
    /// The timestep the network is shown for step `t` of the run's schedule: `(t + 1) · s − 1`
    /// ([`ModelConfig::network_timestep`]). 1 (the reference, and every run trained on one schedule) shows
    /// `t` itself. A run whose cosine schedule was refined from `T` to `T'` steps (`train --resume
    /// --diffusion-steps T'`) has `s = T / T'`: step `t` of the finer schedule has the noise level
    /// `ᾱ((t + 1) / T')` of the coarser one's `(t + 1) T / T' − 1`, so the timestep embedding the network
    /// learned keeps meaning the same noise levels, and the steps between the coarse ones are fractional.
    #[serde(default = "unit_scale", skip_serializing_if = "is_unit_scale")]
    pub timestep_scale: f64,
}

fn unit_scale() -> f64 {
    1.0
}

fn is_unit_scale(s: &f64) -> bool {
    *s == 1.0
}

impl ModelConfig {
    /// The timestep the network's embedding sees for step `t` of the schedule ([`ModelConfig::timestep_scale`]).
    pub fn network_timestep(&self, t: u32) -> f32 {
        // exact for a scale of 1: (t + 1) · 1 − 1 = t in f64
        ((t as f64 + 1.0) * self.timestep_scale - 1.0) as f32
    }

    /// The skip's weights `(sqrt(ᾱ_t), sqrt(1 − ᾱ_t))` per timestep ([`ModelConfig::x0_skip_schedule`]),
    /// `None` without it.
    pub fn skip_weights(&self) -> Option<(Vec<f32>, Vec<f32>)> {
        self.x0_skip_schedule.map(|n| {
            let d = crate::diffusion::Diffusion::cosine(n);
            (d.sqrt_alphas_cumprod.iter().map(|&v| v as f32).collect(), d.sqrt_one_minus_alphas_cumprod.iter().map(|&v| v as f32).collect())
        })
    }

    /// Frames a temporal query sees on each side, `half = (W - 1) / 2` (the reference's window reaches one
    /// frame further forward: `i - half ..= i + half + 1`).
    pub fn temporal_half(&self) -> usize {
        (self.temporal_window - 1) / 2
    }

    /// Keys a temporal query sees besides the rest-pose token, `2 half + 2`: the width of a head's
    /// relative biases.
    pub fn temporal_band(&self) -> usize {
        2 * self.temporal_half() + 2
    }
}

impl Default for ModelConfig {
    /// The paper's / official sizes.
    fn default() -> Self {
        ModelConfig {
            latent_dim: 128,
            ff_size: 1024,
            num_layers: 4,
            num_heads: 4,
            dropout: 0.1,
            feature_len: crate::motion::FEATURE_LEN,
            text_dim: 768,
            temporal_window: 31,
            d_max: 5,
            num_relations: 6,
            temporal_relative_bias: false,
            x0_skip_schedule: None,
            self_condition: false,
            timestep_scale: 1.0,
        }
    }
}

/// Everything the denoiser is conditioned on, for a batch padded to `J` joints and `F` frames.
#[derive(Clone, Debug)]
pub struct Conditions {
    /// `(B, J, 13)` normalised rest-pose features.
    pub tpos: Tensor,
    /// `(B, J, text_dim)` joint-name embeddings (zero rows for padding).
    pub names: Tensor,
    /// `(B, J, J)` u32 clipped graph distances.
    pub graph_dist: Tensor,
    /// `(B, J, J)` u32 relation codes.
    pub relations: Tensor,
    /// Valid joints per sample.
    pub n_joints: Vec<usize>,
    /// Valid frames per sample.
    pub lengths: Vec<usize>,
    /// Frame offset of each sample's first frame in the positional encoding (a training crop's start in its
    /// clip, or a random one: `train::FramePositions`; 0 when sampling), per sample.
    pub crop_start: Vec<usize>,
    /// `(B, F, J, 13)` the previous estimate of x0 for a self-conditioned model
    /// ([`ModelConfig::self_condition`]); `None` reads as zeros (the first step). Ignored by other models.
    pub x_self: Option<Tensor>,
}

/// Output of one forward pass.
pub struct Output {
    /// `(B, F, J, 13)` predicted clean motion (normalised).
    pub x0: Tensor,
    /// Each layer's output `(B, T, J, D)` when requested (DIFT features).
    pub layers: Vec<Tensor>,
    /// The enriched input tokens `(B, T, J, D)` when requested.
    pub input: Option<Tensor>,
}

/// The AnyTop denoiser.
pub struct AnyTop {
    pub config: ModelConfig,
    root_embedding: Linear,
    joint_embedding: Linear,
    tpos_root_embedding: Linear,
    tpos_joint_embedding: Linear,
    text_embedding: Linear,
    topology_query: Tensor,
    topology_key: Tensor,
    edge_query: Tensor,
    edge_key: Tensor,
    layers: Vec<SttLayer>,
    root_out: Linear,
    joint_out: Linear,
    /// The self-conditioning embeddings (root, joints), when the model has them.
    self_cond: Option<(Linear, Linear)>,
}

fn linear(i: usize, o: usize, vb: VarBuilder) -> Result<Linear> {
    candle_nn::linear(i, o, vb)
}

impl AnyTop {
    pub fn new(config: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let (d, f) = (config.latent_dim, config.feature_len);
        let ip = vb.pp("input_process");
        let dec = vb.pp("seqTransDecoder");
        let n_dist = config.d_max + 1;
        let emb = |name: &str, n: usize| dec.pp(name).get_with_hints((n, d), "weight", candle_nn::init::Init::Randn { mean: 0.0, stdev: 1.0 });
        let layers = (0..config.num_layers).map(|l| SttLayer::new(config, l, dec.pp(format!("layers.{l}")))).collect::<Result<Vec<_>>>()?;
        let op = vb.pp("output_process");
        let self_cond = match config.self_condition {
            true => {
                let w = |part: &str| -> Result<Linear> {
                    let w = ip.get_with_hints((d, f), &format!("{SELF_COND}{part}_embedding.weight"), candle_nn::init::Init::Const(0.0))?;
                    Ok(Linear::new(w, None))
                };
                Some((w("root")?, w("joint")?))
            }
            false => None,
        };
        Ok(AnyTop {
            config: config.clone(),
            root_embedding: linear(f, d, ip.pp("root_embedding"))?,
            joint_embedding: linear(f, d, ip.pp("joint_embedding"))?,
            tpos_root_embedding: linear(f, d, ip.pp("tpos_root_embedding"))?,
            tpos_joint_embedding: linear(f, d, ip.pp("tpos_joint_embedding"))?,
            text_embedding: linear(config.text_dim, d, ip.pp("text_embedding"))?,
            topology_query: emb("topology_query_emb", n_dist)?,
            topology_key: emb("topology_key_emb", n_dist)?,
            edge_query: emb("edge_query_emb", config.num_relations)?,
            edge_key: emb("edge_key_emb", config.num_relations)?,
            layers,
            root_out: linear(d, f, op.pp("root_dembedding"))?,
            joint_out: linear(d, f, op.pp("joint_dembedding"))?,
            self_cond,
        })
    }

    /// Per-joint linear maps: joint 0 through `root`, the others through `joint`. `x: (B, T, J, C)`.
    fn split_linear(x: &Tensor, root: &Linear, joint: &Linear) -> Result<Tensor> {
        let nj = x.dim(2)?;
        let r = root.forward(&x.narrow(2, 0, 1)?)?;
        if nj == 1 {
            return Ok(r);
        }
        let j = joint.forward(&x.narrow(2, 1, nj - 1)?)?;
        Tensor::cat(&[r, j], 2)
    }

    /// Enriched input tokens `(B, F+1, J, D)`.
    pub fn input_tokens(&self, x: &Tensor, c: &Conditions, drop: Option<&Dropper>) -> Result<Tensor> {
        let (b, nf, nj, _) = x.dims4()?;
        let d = self.config.latent_dim;
        let mut motion = Self::split_linear(x, &self.root_embedding, &self.joint_embedding)?;
        if let (Some((root, joint)), Some(prev)) = (&self.self_cond, &c.x_self) {
            motion = (motion + Self::split_linear(&prev.contiguous()?, root, joint)?)?;
        }
        let rest = Self::split_linear(&c.tpos.unsqueeze(1)?, &self.tpos_root_embedding, &self.tpos_joint_embedding)?;
        let tokens = Tensor::cat(&[rest, motion], 1)?; // (B, T, J, D)
        let names = layers::dropout(&c.names, self.config.dropout, drop, fast::Site::Names, 0)?;
        let text = self.text_embedding.forward(&names)?.unsqueeze(1)?; // (B, 1, J, D)
                                                                       // positional encoding: token 0 (rest pose) at 0, frame f at f + 1 + crop_start (per sample)
        let mut pe = Vec::with_capacity(b);
        for s in 0..b {
            let off = c.crop_start.get(s).copied().unwrap_or(0) as f32;
            let pos: Vec<f32> = (0..=nf).map(|t| if t == 0 { 0.0 } else { t as f32 + off }).collect();
            pe.push(sinusoidal_embedding(&pos, d, x.device())?);
        }
        let pe = Tensor::stack(&pe, 0)?.unsqueeze(2)?; // (B, T, 1, D)
        let _ = nj;
        tokens.broadcast_add(&text)?.broadcast_add(&pe)
    }

    /// Additive masks: spatial `(B, 1, 1, J, J)` (padding joints as keys) and temporal `(B, 1, T, T)`
    /// (window, rest-pose token, padding frames).
    pub fn masks(&self, c: &Conditions, nj: usize, nf: usize, device: &Device) -> Result<(Tensor, Tensor)> {
        let b = c.n_joints.len();
        let t = nf + 1;
        let neg = -1e9f32;
        let mut sp = vec![0f32; b * nj * nj];
        for (s, &n) in c.n_joints.iter().enumerate() {
            for i in 0..nj {
                for j in 0..nj {
                    if !(i < n && j < n) {
                        sp[(s * nj + i) * nj + j] = neg;
                    }
                }
            }
        }
        let half = self.config.temporal_half();
        let mut tm = vec![neg; b * t * t];
        for (s, &len) in c.lengths.iter().enumerate() {
            let valid = len + 1; // tokens 0..=len
            for i in 0..valid.min(t) {
                let row = &mut tm[(s * t + i) * t..(s * t + i + 1) * t];
                row[0] = 0.0;
                let lo = i.saturating_sub(half);
                let hi = (i + half + 2).min(valid).min(t);
                for v in row.iter_mut().take(hi).skip(lo) {
                    *v = 0.0;
                }
            }
        }
        Ok((Tensor::from_vec(sp, (b, 1, 1, nj, nj), device)?, Tensor::from_vec(tm, (b, 1, t, t), device)?))
    }

    /// Topology bias tables: one-hot `(B, J, 12, J)` of [distance (d_max+1) | relation (6)] per (i, j)
    /// pair, laid out so that `coef (B, J_i, T*H, 12) @ onehot` gives the biases.
    fn topology_onehot(&self, c: &Conditions) -> Result<Tensor> {
        let nd = self.config.d_max + 1;
        let nr = self.config.num_relations;
        let dist = c.graph_dist.clamp(0u32, self.config.d_max as u32)?;
        let d1 = one_hot(&dist, nd)?; // (B, J, J, nd)
        let r1 = one_hot(&c.relations, nr)?;
        Tensor::cat(&[d1, r1], D::Minus1)?.transpose(2, 3)?.contiguous() // (B, J_i, nd+nr, J_j)
    }

    /// Predict x0 from the noisy motion `x: (B, F, J, 13)` at `timesteps: (B,)`.
    pub fn forward(&self, x: &Tensor, timesteps: &[u32], c: &Conditions, drop: Option<&Dropper>, keep_layers: bool) -> Result<Output> {
        let (_b, nf, nj, _) = x.dims4()?;
        let dev = x.device();
        let d = self.config.latent_dim;
        let ts: Vec<f32> = timesteps.iter().map(|&t| self.config.network_timestep(t)).collect();
        let t_emb = sinusoidal_embedding(&ts, d, dev)?; // (B, D)
        let tokens = self.input_tokens(x, c, drop)?;
        let (spatial_mask, temporal_mask) = self.masks(c, nj, nf, dev)?;
        let half = self.config.temporal_half();
        let rel_index = match self.config.temporal_relative_bias {
            true => Some(layers::relative_bias_table(nf + 1, half, dev)?),
            false => None,
        };
        let onehot = self.topology_onehot(c)?;
        let emb = TopologyEmbeddings { dist_q: &self.topology_query, dist_k: &self.topology_key, rel_q: &self.edge_query, rel_k: &self.edge_key, onehot: &onehot };
        let mut h = tokens.clone();
        let mut outs = Vec::new();
        for layer in &self.layers {
            h = layer.forward(&h, &t_emb, &emb, &spatial_mask, &temporal_mask, rel_index.as_ref(), drop)?;
            if keep_layers {
                outs.push(h.clone());
            }
        }
        let y = Self::split_linear(&h, &self.root_out, &self.joint_out)?;
        let mut x0 = y.narrow(1, 1, nf)?;
        if let Some((a, b)) = self.config.skip_weights() {
            let per_sample = |w: &[f32]| -> Result<Tensor> {
                let v = timesteps
                    .iter()
                    .map(|&t| w.get(t as usize).copied().ok_or_else(|| candle_core::Error::Msg(format!("timestep {t} outside the skip's {}-step schedule", w.len()))))
                    .collect::<Result<Vec<f32>>>()?;
                Tensor::from_vec(v, (timesteps.len(), 1, 1, 1), dev)
            };
            x0 = (x.broadcast_mul(&per_sample(&a)?)? + x0.broadcast_mul(&per_sample(&b)?)?)?;
        }
        Ok(Output { x0, layers: outs, input: keep_layers.then_some(tokens) })
    }

    /// Load weights (official key names) into a model built on `varmap`.
    /// A checkpoint written before the model had temporal relative biases or self-conditioning (it has
    /// none of that group's tensors) loads with them at zero; one that has some of a group and lacks others
    /// is damaged, an error.
    pub fn load_weights(varmap: &mut candle_nn::VarMap, path: &std::path::Path) -> AResult<()> {
        let ce = |e| Error::codec(path, "cannot load model weights", e);
        // SAFETY: the file is only read, while this function runs (candle's `VarMap::load` does the same).
        let file = unsafe { candle_core::safetensors::MmapedSafetensors::new(path) }.map_err(ce)?;
        let names: std::collections::HashSet<String> = file.tensors().into_iter().map(|(n, _)| n).collect();
        let present: std::collections::HashSet<&str> = names.iter().filter_map(|n| late_group(n)).collect();
        let data = varmap.data().lock().map_err(|_| Error::invalid("variable map poisoned"))?;
        for (name, var) in data.iter() {
            let value = match names.contains(name) || late_group(name).is_none_or(|g| present.contains(g)) {
                true => file.load(name, var.device()).map_err(ce)?,
                false => var.zeros_like().map_err(ce)?,
            };
            var.set(&value).map_err(ce)?;
        }
        Ok(())
    }
}

/// The shared topology embedding tables of the skeletal attention, and the one-hot pair table.
pub struct TopologyEmbeddings<'a> {
    pub dist_q: &'a Tensor,
    pub dist_k: &'a Tensor,
    pub rel_q: &'a Tensor,
    pub rel_k: &'a Tensor,
    pub onehot: &'a Tensor,
}

/// One-hot of u32 codes along a new last axis, f32.
pub fn one_hot(codes: &Tensor, n: usize) -> Result<Tensor> {
    let classes = Tensor::arange(0u32, n as u32, codes.device())?;
    let mut shape = codes.dims().to_vec();
    shape.push(1);
    codes.reshape(shape)?.broadcast_eq(&classes)?.to_dtype(DType::F32)
}

/// Which implementation runs the denoiser.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Engine {
    /// The explicit CPU fast path ([`fast`]); the default on the CPU.
    #[default]
    Fast,
    /// The candle model with autograd: the reference implementation, and the one that runs on CUDA.
    Candle,
}

impl Engine {
    /// The engine that runs on `device` when `asked` is requested: the fast path exists only on the CPU.
    pub fn for_device(asked: Engine, device: &Device) -> Engine {
        if device.is_cpu() {
            asked
        } else {
            Engine::Candle
        }
    }
}

/// Which weights of a training run to sample with.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum WeightSet {
    /// The exponential moving average of the weights (`ema.safetensors`), when the run has one; else the raw
    /// weights (runs trained before the average existed).
    #[default]
    Ema,
    /// The optimiser's weights of the last step (`model.safetensors`).
    Raw,
}

/// How a checkpoint is loaded for inference: the engine and the weights.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Inference {
    pub engine: Engine,
    pub weights: WeightSet,
}

impl From<Engine> for Inference {
    fn from(engine: Engine) -> Self {
        Inference { engine, weights: WeightSet::default() }
    }
}

/// A denoiser for inference, on either engine.
pub enum Denoiser {
    Candle(AnyTop),
    Fast(fast::FastModel),
}

impl Denoiser {
    pub fn config(&self) -> &ModelConfig {
        match self {
            Denoiser::Candle(m) => &m.config,
            Denoiser::Fast(m) => &m.config,
        }
    }

    pub fn engine(&self) -> Engine {
        match self {
            Denoiser::Candle(_) => Engine::Candle,
            Denoiser::Fast(_) => Engine::Fast,
        }
    }

    /// One forward pass without dropout on padded inputs, with the outputs laid out as
    /// [`AnyTop::forward`] returns them (padding entries are zero on the fast path).
    pub fn forward(&self, x: &Tensor, timesteps: &[u32], c: &Conditions, keep_layers: bool) -> AResult<Output> {
        match self {
            Denoiser::Candle(m) => m.forward(x, timesteps, c, None, keep_layers).map_err(|e| Error::compute("forward pass failed", e)),
            Denoiser::Fast(m) => {
                let ce = |e: candle_core::Error| Error::compute("forward pass failed", e);
                let (_, nf, nj, _) = x.dims4().map_err(ce)?;
                let cfg = &m.config;
                let b = fast::Batch::from_padded(x, timesteps, c, cfg.d_max, cfg.num_relations)?;
                let mut ws = fast::Workspace::new();
                m.forward(&mut ws, &b, fast::Pass { keep_layers, ..Default::default() })?;
                let x0 = b.frames_to_padded(ws.x0(), nf, nj, x.device()).map_err(ce)?;
                let pad = |rows: &[f32]| -> AResult<Tensor> {
                    let t = b.tokens_to_padded(rows, cfg.latent_dim, x.device()).map_err(ce)?;
                    // pad the frames to the input's length as the candle model does
                    let have = t.dim(1).map_err(ce)?;
                    if have < nf + 1 {
                        let z = Tensor::zeros((t.dim(0).map_err(ce)?, nf + 1 - have, t.dim(2).map_err(ce)?, cfg.latent_dim), DType::F32, x.device()).map_err(ce)?;
                        Tensor::cat(&[t, z], 1).map_err(ce)
                    } else {
                        Ok(t)
                    }
                };
                let layers = ws.kept.iter().map(|l| pad(l)).collect::<AResult<Vec<_>>>()?;
                let input = if keep_layers { Some(pad(ws.input_tokens())?) } else { None };
                Ok(Output { x0, layers, input })
            }
        }
    }
}
