//! The STT layer: timestep injection, skeletal attention with topology biases, windowed temporal attention,
//! feed-forward; post-LayerNorm after each residual (`anytop-reference.md` §3.2–3.4).
//!
//! Ops are composed from differentiable primitives (`ops::softmax`, a composed layer norm): candle's fused
//! `softmax_last_dim` / `layer_norm` have no backward pass (`rust-stack.md`).

use super::fast::kernels::{self, row_key, DropSpec, Site};
use super::{ModelConfig, TopologyEmbeddings};
use candle_core::{Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};

/// `create_sin_embedding`: `[cos(p / 10000^(k/(half-1))), sin(...)]`, k = 0..half-1 (cos first).
pub fn sinusoidal_embedding(pos: &[f32], dim: usize, device: &candle_core::Device) -> Result<Tensor> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(pos.len() * dim);
    for &p in pos {
        let phases: Vec<f64> = (0..half).map(|k| p as f64 / 10000f64.powf(k as f64 / (half as f64 - 1.0))).collect();
        out.extend(phases.iter().map(|v| v.cos() as f32));
        out.extend(phases.iter().map(|v| v.sin() as f32));
    }
    Tensor::from_vec(out, (pos.len(), dim), device)
}

struct LayerNorm {
    weight: Tensor,
    bias: Tensor,
}

impl LayerNorm {
    fn new(d: usize, vb: VarBuilder) -> Result<Self> {
        Ok(LayerNorm { weight: vb.get_with_hints(d, "weight", candle_nn::init::Init::Const(1.0))?, bias: vb.get_with_hints(d, "bias", candle_nn::init::Init::Const(0.0))? })
    }
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        super::ops::layer_norm(x, &self.weight, &self.bias, 1e-5)
    }
}

/// Seeded dropout masks, drawn from the same counter-based generator as the fast path
/// ([`super::fast::kernels`]): an element's mask depends only on (seed, site, layer, its logical row and
/// column), so both implementations drop the same elements and `--resume` reproduces a run.
pub struct Dropper {
    seed: u64,
}

impl Dropper {
    pub fn new(seed: u64) -> Self {
        Dropper { seed }
    }

    /// The seed of this step's masks.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Drop elements of `x` with probability `p`. The leading dimensions of `x` (all but the last) are the
    /// row coordinates of the site, e.g. `(B, T, J)` for token sites, `(B, T, H, J_query)` for skeletal
    /// attention weights; the last dimension is the column.
    pub fn apply(&self, x: &Tensor, p: f32, site: Site, layer: usize) -> Result<Tensor> {
        use rayon::prelude::*;
        let spec = DropSpec { p, seed: self.seed };
        let dims = x.dims();
        let cols = *dims.last().unwrap_or(&1);
        let lead = &dims[..dims.len().saturating_sub(1)];
        if lead.len() > 4 {
            candle_core::bail!("dropout: at most 4 row coordinates");
        }
        let rows: usize = lead.iter().product();
        let key = spec.key(site, layer);
        let (thr, scale) = (spec.threshold(), spec.scale());
        let mut mask = vec![0f32; rows * cols];
        mask.par_chunks_mut(cols).enumerate().for_each(|(r, m)| {
            let mut coords = [0u32; 4];
            let mut rem = r;
            for (k, &n) in lead.iter().enumerate().rev() {
                coords[k] = (rem % n) as u32;
                rem /= n;
            }
            kernels::mask_row(m, row_key(key, coords), 0, thr, scale);
        });
        let m = Tensor::from_vec(mask, x.shape(), x.device())?.to_dtype(x.dtype())?;
        x * m
    }
}

pub(crate) fn dropout(x: &Tensor, p: f32, drop: Option<&Dropper>, site: Site, layer: usize) -> Result<Tensor> {
    match drop {
        Some(d) if p > 0.0 => d.apply(x, p, site, layer),
        _ => Ok(x.clone()),
    }
}

/// Split `(N, L, D)` into heads `(N, H, L, D/H)`.
fn heads(x: &Tensor, h: usize) -> Result<Tensor> {
    let (n, l, d) = x.dims3()?;
    x.reshape((n, l, h, d / h))?.transpose(1, 2)?.contiguous()
}

fn merge_heads(x: &Tensor) -> Result<Tensor> {
    let (n, h, l, dh) = x.dims4()?;
    x.transpose(1, 2)?.contiguous()?.reshape((n, l, h * dh))
}

/// Skeletal attention (`GraphMultiHeadAttention`): per frame, attention over joints with
/// `score_ij = (q_i·k_j + q_i·Eq_D[d_ij] + k_i·Ek_D[d_ij] + q_i·Eq_R[r_ij] + k_i·Ek_R[r_ij]) / sqrt(dh)`.
struct SpatialAttention {
    q: Linear,
    k: Linear,
    v: Linear,
    out: Linear,
    heads: usize,
    dropout: f32,
}

impl SpatialAttention {
    fn new(c: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = c.latent_dim;
        Ok(SpatialAttention {
            q: candle_nn::linear(d, d, vb.pp("linear_q"))?,
            k: candle_nn::linear(d, d, vb.pp("linear_k"))?,
            v: candle_nn::linear(d, d, vb.pp("linear_v"))?,
            out: candle_nn::linear(d, d, vb.pp("output_layer"))?,
            heads: c.num_heads,
            dropout: c.dropout,
        })
    }

    /// `x: (B, T, J, D)`, `mask: (B, 1, 1, J, J)` additive.
    fn forward(&self, x: &Tensor, emb: &TopologyEmbeddings, mask: &Tensor, drop: Option<&Dropper>, layer: usize) -> Result<Tensor> {
        let (b, t, j, d) = x.dims4()?;
        let h = self.heads;
        let dh = d / h;
        let flat = x.reshape((b * t, j, d))?;
        let q = heads(&self.q.forward(&flat)?, h)?; // (BT, H, J, dh)
        let k = heads(&self.k.forward(&flat)?, h)?;
        let v = heads(&self.v.forward(&flat)?, h)?;
        let scores = q.matmul(&k.t()?)?; // (BT, H, J, J)
                                         // topology coefficients per query token: q·E_q^T + k·E_k^T for distances and relations
        let per_head = |e: &Tensor| -> Result<Tensor> {
            let n = e.dim(0)?;
            e.reshape((n, h, dh))?.transpose(0, 1)?.contiguous() // (H, n, dh)
        };
        let coef = |w: &Tensor, e: &Tensor| -> Result<Tensor> { w.broadcast_matmul(&per_head(e)?.t()?) }; // (BT,H,J,n)
        let cd = (coef(&q, emb.dist_q)? + coef(&k, emb.dist_k)?)?;
        let cr = (coef(&q, emb.rel_q)? + coef(&k, emb.rel_k)?)?;
        let c = Tensor::cat(&[cd, cr], D::Minus1)?; // (BT, H, J_i, C)
        let nc = c.dim(D::Minus1)?;
        // (B, J_i, T*H, C) @ (B, J_i, C, J_j) -> (B, J_i, T*H, J_j) -> (B, T, H, J_i, J_j)
        let c = c.reshape((b, t, h, j, nc))?.permute((0, 3, 1, 2, 4))?.contiguous()?.reshape((b, j, t * h, nc))?;
        let bias = c.matmul(emb.onehot)?.reshape((b, j, t, h, j))?.permute((0, 2, 3, 1, 4))?;
        let scores = ((scores.reshape((b, t, h, j, j))? + bias)? * (dh as f64).powf(-0.5))?.broadcast_add(mask)?;
        let attn = super::ops::softmax_last(&scores)?;
        let attn = dropout(&attn, self.dropout, drop, Site::SpatialAttn, layer)?.reshape((b * t, h, j, j))?;
        let o = merge_heads(&attn.matmul(&v)?)?; // (BT, J, D)
        self.out.forward(&o)?.reshape((b, t, j, d))
    }
}

/// Temporal attention (`nn.MultiheadAttention` with packed `in_proj`), per joint over tokens.
struct TemporalAttention {
    in_w: Tensor,
    in_b: Tensor,
    out: Linear,
    /// `(H, 2 half + 2)` relative-offset biases (`W + 1` for an odd window) ([`ModelConfig::temporal_relative_bias`]).
    relative_bias: Option<Tensor>,
    heads: usize,
    dropout: f32,
}

/// Index of the relative bias of query `i` and key `j` among a head's `2 half + 2` biases (offsets
/// `-half ..= half + 1`), or `2 half + 2` (a zero slot) outside the window and for the rest-pose token.
pub fn relative_bias_index(i: usize, j: usize, half: usize) -> usize {
    if j >= 1 && j + half >= i && j < i + half + 2 {
        j + half - i
    } else {
        2 * half + 2
    }
}

/// The `(T·T,)` table of [`relative_bias_index`] over `t` tokens, built once per forward for every layer.
pub fn relative_bias_table(t: usize, half: usize, device: &candle_core::Device) -> Result<Tensor> {
    let idx: Vec<u32> = (0..t * t).map(|n| relative_bias_index(n / t, n % t, half) as u32).collect();
    Tensor::from_vec(idx, t * t, device)
}

impl TemporalAttention {
    fn new(c: &ModelConfig, vb: VarBuilder) -> Result<Self> {
        let d = c.latent_dim;
        let bound = (6.0 / (2 * d) as f64).sqrt(); // xavier_uniform as PyTorch
        Ok(TemporalAttention {
            in_w: vb.get_with_hints((3 * d, d), "in_proj_weight", candle_nn::init::Init::Uniform { lo: -bound, up: bound })?,
            in_b: vb.get_with_hints(3 * d, "in_proj_bias", candle_nn::init::Init::Const(0.0))?,
            out: candle_nn::linear(d, d, vb.pp("out_proj"))?,
            relative_bias: match c.temporal_relative_bias {
                true => Some(vb.get_with_hints((c.num_heads, c.temporal_band()), super::RELATIVE_BIAS, candle_nn::init::Init::Const(0.0))?),
                false => None,
            },
            heads: c.num_heads,
            dropout: c.dropout,
        })
    }

    /// `x: (B, T, J, D)`, `mask: (B, 1, T, T)` additive, `rel_index` the [`relative_bias_table`] (needed
    /// when the layer has relative biases).
    fn forward(&self, x: &Tensor, mask: &Tensor, rel_index: Option<&Tensor>, drop: Option<&Dropper>, layer: usize) -> Result<Tensor> {
        let (b, t, j, d) = x.dims4()?;
        let h = self.heads;
        let dh = d / h;
        let seq = x.transpose(1, 2)?.contiguous()?.reshape((b * j, t, d))?;
        let qkv = seq.broadcast_matmul(&self.in_w.t()?)?.broadcast_add(&self.in_b)?; // (BJ, T, 3D)
        let q = (heads(&qkv.narrow(2, 0, d)?, h)? * (dh as f64).powf(-0.5))?;
        let k = heads(&qkv.narrow(2, d, d)?, h)?;
        let v = heads(&qkv.narrow(2, 2 * d, d)?, h)?;
        let mut scores = q.matmul(&k.t()?)?.reshape((b, j, h, t, t))?.broadcast_add(&mask.unsqueeze(1)?)?;
        if let Some(rel) = &self.relative_bias {
            let idx = rel_index.ok_or_else(|| candle_core::Error::Msg("temporal relative biases need their index table".into()))?;
            let ext = Tensor::cat(&[rel.clone(), Tensor::zeros((h, 1), rel.dtype(), rel.device())?], 1)?; // (H, 2 half + 3)
            scores = scores.broadcast_add(&ext.index_select(idx, 1)?.reshape((1, 1, h, t, t))?)?;
        }
        let attn = super::ops::softmax_last(&scores)?;
        let attn = dropout(&attn, self.dropout, drop, Site::TemporalAttn, layer)?.reshape((b * j, h, t, t))?;
        let o = merge_heads(&attn.matmul(&v)?)?; // (BJ, T, D)
        self.out.forward(&o)?.reshape((b, j, t, d))?.transpose(1, 2)
    }
}

/// One skeletal-temporal transformer layer.
pub struct SttLayer {
    embed_timesteps: Linear,
    spatial: SpatialAttention,
    temporal: TemporalAttention,
    linear1: Linear,
    linear2: Linear,
    norm1: LayerNorm,
    norm2: LayerNorm,
    norm3: LayerNorm,
    dropout: f32,
    index: usize,
}

impl SttLayer {
    pub fn new(c: &ModelConfig, index: usize, vb: VarBuilder) -> Result<Self> {
        let d = c.latent_dim;
        Ok(SttLayer {
            embed_timesteps: candle_nn::linear(d, d, vb.pp("embed_timesteps"))?,
            spatial: SpatialAttention::new(c, vb.pp("spatial_attn"))?,
            temporal: TemporalAttention::new(c, vb.pp("temporal_attn"))?,
            linear1: candle_nn::linear(d, c.ff_size, vb.pp("linear1"))?,
            linear2: candle_nn::linear(c.ff_size, d, vb.pp("linear2"))?,
            norm1: LayerNorm::new(d, vb.pp("norm1"))?,
            norm2: LayerNorm::new(d, vb.pp("norm2"))?,
            norm3: LayerNorm::new(d, vb.pp("norm3"))?,
            dropout: c.dropout,
            index,
        })
    }

    /// `tm_mask` the additive temporal mask, `rel_index` its [`relative_bias_table`] (required when the
    /// model has temporal relative biases).
    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        x: &Tensor,
        t_emb: &Tensor,
        emb: &TopologyEmbeddings,
        sp_mask: &Tensor,
        tm_mask: &Tensor,
        rel_index: Option<&Tensor>,
        drop: Option<&Dropper>,
    ) -> Result<Tensor> {
        let (b, _, _, d) = x.dims4()?;
        let te = self.embed_timesteps.forward(t_emb)?.reshape((b, 1, 1, d))?;
        let x = x.broadcast_add(&te)?;
        let l = self.index;
        let s = dropout(&self.spatial.forward(&x, emb, sp_mask, drop, l)?, self.dropout, drop, Site::SpatialOut, l)?;
        let x = self.norm1.forward(&(x + s)?)?;
        let tt = dropout(&self.temporal.forward(&x, tm_mask, rel_index, drop, l)?, self.dropout, drop, Site::TemporalOut, l)?;
        let x = self.norm2.forward(&(x + tt)?)?;
        let ff = self.linear2.forward(&dropout(&self.linear1.forward(&x)?.apply(&super::ops::gelu)?, self.dropout, drop, Site::FfnInner, l)?)?;
        let ff = dropout(&ff, self.dropout, drop, Site::FfnOut, l)?;
        self.norm3.forward(&(x + ff)?)
    }
}
