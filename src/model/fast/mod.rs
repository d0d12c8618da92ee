//! The CPU fast path of the denoiser: the same network as [`crate::model::AnyTop`] (which stays the
//! reference implementation, and the one that runs on CUDA), with forward and backward written out
//! explicitly instead of through candle's autograd graph.
//!
//! - The batch is ragged ([`Batch`]): no joint or frame padding at all.
//! - Every token-wise step (projections, layer norms, the feed-forward block, residuals, dropout) runs
//!   over row tiles that stay in cache; the rows are split into one contiguous chunk per thread, and each
//!   chunk accumulates its own weight gradients, which are summed in a fixed order: results do not depend
//!   on scheduling.
//! - The attention cores ([`attention`]) run per frame (skeletal) and per joint (temporal, band only).
//! - Dropout masks come from a counter-based hash of (seed, site, layer, logical position), so they are
//!   drawn in parallel and recomputed in the backward pass; the candle model draws the same masks.
//! - All buffers live in a [`Workspace`] that only grows: after the first steps nothing is allocated.
//!
//! Parity with the candle model and the official goldens is tested in `tests/fast_model.rs`.

pub mod attention;
mod batch;
pub mod gemm;
pub mod kernels;
mod params;
pub mod profile;

pub use batch::{Batch, SampleDims, SampleInput};
pub use kernels::{DropSpec, Site};
pub use params::{Entry, LayerParams, Layout};

use self::attention::{AttnDims, AttnDrop};
use self::gemm::{matmul, View};
use self::kernels::row_key;
use crate::error::{Error, Result};
use crate::model::ModelConfig;
use rayon::prelude::*;
use std::marker::PhantomData;
use std::ops::Range;

/// Rows per tile of the token-wise stages (a tile of the feed-forward hidden layer stays in L2).
const TILE: usize = 128;
const LN_EPS: f32 = 1e-5;

/// The denoiser's parameters in the flat layout of [`Layout`].
#[derive(Clone, Debug)]
pub struct FastModel {
    pub config: ModelConfig,
    pub layout: Layout,
    pub params: Vec<f32>,
}

/// A mutable buffer shared by the threads of one parallel stage, each writing its own disjoint ranges.
#[derive(Clone, Copy)]
struct Shared<'a> {
    ptr: *mut f32,
    len: usize,
    _m: PhantomData<&'a mut [f32]>,
}

// SAFETY: `Shared` only hands out ranges through `range`, whose callers guarantee disjointness.
unsafe impl Send for Shared<'_> {}
unsafe impl Sync for Shared<'_> {}

impl<'a> Shared<'a> {
    fn new(s: &'a mut [f32]) -> Self {
        Shared { ptr: s.as_mut_ptr(), len: s.len(), _m: PhantomData }
    }
    /// # Safety
    /// No two threads may hold overlapping ranges at the same time.
    #[allow(clippy::mut_from_ref)]
    unsafe fn range(&self, start: usize, len: usize) -> &'a mut [f32] {
        assert!(start + len <= self.len, "shared range out of bounds");
        std::slice::from_raw_parts_mut(self.ptr.add(start), len)
    }
}

fn grow(v: &mut Vec<f32>, n: usize) {
    if v.len() < n {
        v.resize(n, 0.0);
    }
}

/// Contiguous row range `c` of `n` rows split into `k` chunks.
fn chunk(n: usize, k: usize, c: usize) -> Range<usize> {
    (n * c / k)..(n * (c + 1) / k)
}

/// Tiles of at most [`TILE`] rows covering `r`.
fn tiles(r: Range<usize>) -> impl Iterator<Item = Range<usize>> {
    let end = r.end;
    (r.start..end).step_by(TILE).map(move |s| s..(s + TILE).min(end))
}

/// Activations of one layer kept for the backward pass.
#[derive(Default)]
struct LayerActs {
    x1: Vec<f32>,
    qkv: Vec<f32>,
    coef: Vec<f32>,
    p_sp: Vec<f32>,
    o: Vec<f32>,
    xhat1: Vec<f32>,
    rstd1: Vec<f32>,
    y1: Vec<f32>,
    qkvt: Vec<f32>,
    p_tm: Vec<f32>,
    ot: Vec<f32>,
    xhat2: Vec<f32>,
    rstd2: Vec<f32>,
    y2: Vec<f32>,
    h1: Vec<f32>,
    xhat3: Vec<f32>,
    rstd3: Vec<f32>,
    y3: Vec<f32>,
}

/// Per-thread tile scratch.
#[derive(Default)]
struct TileScratch {
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
    e: Vec<f32>,
    keys: Vec<u32>,
}

/// Per-chunk gradient accumulators.
#[derive(Default)]
struct ChunkAcc {
    grads: Vec<f32>,
    /// Gradient of the topology coefficient matrix `G (2D, H * na)`.
    dg: Vec<f32>,
    /// Gradient of every layer's timestep embedding per sample `(L, B, D)`.
    dte: Vec<f32>,
    tile: TileScratch,
}

/// Buffers reused across calls (grow-only).
#[derive(Default)]
pub struct Workspace {
    layers: Vec<LayerActs>,
    /// Layer-0 input tokens `(N, D)`.
    input: Vec<f32>,
    /// Predicted x0 `(frame_rows, 13)`.
    x0: Vec<f32>,
    names_drop: Vec<f32>,
    text: Vec<f32>,
    pe: Vec<f32>,
    temb: Vec<f32>,
    /// `(L, B, D)` timestep embeddings of every layer.
    te: Vec<f32>,
    g: Vec<f32>,
    sp_off: Vec<usize>,
    tm_off: Vec<usize>,
    chunks: Vec<ChunkAcc>,
    dy: Vec<f32>,
    dx: Vec<f32>,
    dy1: Vec<f32>,
    dot: Vec<f32>,
    dqkvt: Vec<f32>,
    dqkv: Vec<f32>,
    dcoef: Vec<f32>,
    dout: Vec<f32>,
    dtext: Vec<f32>,
    /// Outputs of every layer `(N, D)` when asked for (DIFT features).
    pub kept: Vec<Vec<f32>>,
    /// The batch layout this workspace's stored activations belong to.
    stored_for: Option<(usize, usize)>,
    /// Constant input parts (`base`), valid for a batch of this many tokens.
    base: Vec<f32>,
    constants: Option<usize>,
    te_cache: Vec<(u32, Vec<f32>)>,
    /// The layers' linear weights transposed to `(in, out)` (same offsets as the parameters): the forward
    /// GEMMs read their right operand row-major, which the `gemm` crate packs ~35 % faster than a transposed
    /// view. Rebuilt every forward unless the pass reuses its constants.
    wt: Vec<f32>,
    wt_built: bool,
}

impl Workspace {
    pub fn new() -> Self {
        Self::default()
    }
    /// The predicted x0 of the last forward, `(frame_rows, 13)`.
    pub fn x0(&self) -> &[f32] {
        &self.x0
    }
    /// The layer-0 input tokens of the last forward, `(N, D)`.
    pub fn input_tokens(&self) -> &[f32] {
        &self.input
    }
    /// Bytes held.
    pub fn bytes(&self) -> usize {
        let l: usize = self
            .layers
            .iter()
            .map(|a| {
                [&a.x1, &a.qkv, &a.coef, &a.p_sp, &a.o, &a.xhat1, &a.rstd1, &a.y1, &a.qkvt, &a.p_tm, &a.ot, &a.xhat2, &a.rstd2, &a.y2, &a.h1, &a.xhat3, &a.rstd3, &a.y3]
                    .iter()
                    .map(|v| v.capacity())
                    .sum::<usize>()
            })
            .sum();
        let c: usize = self
            .chunks
            .iter()
            .map(|c| c.grads.capacity() + c.dg.capacity() + c.dte.capacity() + c.tile.a.capacity() + c.tile.b.capacity() + c.tile.c.capacity() + c.tile.e.capacity())
            .sum();
        let o: usize = [
            &self.input,
            &self.x0,
            &self.names_drop,
            &self.text,
            &self.pe,
            &self.dy,
            &self.dx,
            &self.dy1,
            &self.dot,
            &self.dqkvt,
            &self.dqkv,
            &self.dcoef,
            &self.dout,
            &self.dtext,
        ]
        .iter()
        .map(|v| v.capacity())
        .sum();
        4 * (l + c + o)
    }
}

/// Options of one forward pass.
#[derive(Clone, Copy, Debug, Default)]
pub struct Pass {
    /// Dropout (training).
    pub drop: Option<DropSpec>,
    /// Keep every layer's activations for [`FastModel::backward`].
    pub store: bool,
    /// Copy every layer's output into [`Workspace::kept`].
    pub keep_layers: bool,
    /// Reuse what does not depend on the noisy motion or the timestep from the previous forward (positional
    /// encodings, name and rest-pose tokens, timestep embeddings): for the denoising steps of one sampling
    /// call, where only [`Batch::set_motion`] changes between forwards and the parameters are fixed.
    pub reuse_constants: bool,
}

impl FastModel {
    /// A model with all parameters zero (fill `params` afterwards).
    pub fn zeros(config: &ModelConfig) -> Result<FastModel> {
        validate(config)?;
        let layout = Layout::new(config);
        let params = vec![0f32; layout.len];
        Ok(FastModel { config: config.clone(), layout, params })
    }

    /// From named tensors (official key names), e.g. a safetensors file or a candle `VarMap`.
    pub fn from_named(config: &ModelConfig, get: &mut params::NamedSource<'_>, what: &str) -> Result<FastModel> {
        let mut m = FastModel::zeros(config)?;
        m.params = m.layout.gather(get, what)?;
        Ok(m)
    }

    /// Load weights from a safetensors file with the official key names; a missing, misshapen or non-finite
    /// weight is an error naming the file.
    pub fn load(config: &ModelConfig, path: &std::path::Path) -> Result<FastModel> {
        let t = candle_core::safetensors::load(path, &candle_core::Device::Cpu).map_err(|e| Error::codec(path, "corrupted checkpoint", e))?;
        let mut get = |name: &str| -> Option<(Vec<usize>, Vec<f32>)> {
            let x = t.get(name)?;
            let v = x.to_dtype(candle_core::DType::F32).and_then(|x| x.flatten_all()).and_then(|x| x.to_vec1::<f32>()).ok()?;
            Some((x.dims().to_vec(), v))
        };
        let m = FastModel::from_named(config, &mut get, &path.display().to_string()).map_err(|e| e.in_file(path))?;
        if let Some(i) = m.params.iter().position(|v| !v.is_finite()) {
            return Err(Error::file(path, format!("a non-finite weight ({}) at flat index {i}: corrupted checkpoint", m.params[i])));
        }
        Ok(m)
    }

    /// From the variables of a candle model built on a `VarMap`.
    pub fn from_varmap(config: &ModelConfig, vm: &candle_nn::VarMap) -> Result<FastModel> {
        let data = vm.data().lock().map_err(|_| Error::invalid("variable map poisoned"))?;
        let mut get = |name: &str| -> Option<(Vec<usize>, Vec<f32>)> {
            let v = data.get(name)?;
            let x = v.as_tensor();
            Some((x.dims().to_vec(), x.flatten_all().and_then(|x| x.to_vec1::<f32>()).ok()?))
        };
        FastModel::from_named(config, &mut get, "model variables")
    }

    /// Named tensors of a flat buffer in this layout (weights, gradients or moments), as candle tensors.
    pub fn named_tensors(&self, flat: &[f32]) -> Result<Vec<(String, candle_core::Tensor)>> {
        self.layout
            .split(flat)
            .map(|(e, v)| {
                candle_core::Tensor::from_slice(v, e.shape.as_slice(), &candle_core::Device::Cpu)
                    .map(|t| (e.name.clone(), t))
                    .map_err(|er| Error::compute(format!("tensor {}", e.name), er))
            })
            .collect()
    }

    fn dims(&self) -> AttnDims {
        let c = &self.config;
        AttnDims { d: c.latent_dim, heads: c.num_heads, dh: c.latent_dim / c.num_heads, nd: c.d_max + 1, na: c.d_max + 1 + c.num_relations, half: c.temporal_half() }
    }

    /// Layer `l`'s temporal relative biases in units of the unscaled scores (`β sqrt(dh)`), if it has them.
    fn relative_biases(&self, l: usize) -> Option<Vec<f32>> {
        let a = self.dims();
        let off = self.layout.layers[l].trel?;
        let s = (a.dh as f32).sqrt();
        Some(self.p(off, a.heads * a.band()).iter().map(|v| v * s).collect())
    }

    fn p(&self, off: usize, len: usize) -> &[f32] {
        &self.params[off..off + len]
    }

    /// The topology coefficient matrix `G (2D, H * na)`: `[q | k] G` gives every token's
    /// `q·E_q[a] + k·E_k[a]` per head (distances a < nd, relations after).
    fn build_g(&self, g: &mut Vec<f32>) {
        let a = self.dims();
        let (d, dh, na, nd) = (a.d, a.dh, a.na, a.nd);
        let hna = a.heads * na;
        g.clear();
        g.resize(2 * d * hna, 0.0);
        let l = &self.layout;
        for h in 0..a.heads {
            for c in 0..dh {
                for k in 0..na {
                    let (eq, ek) = if k < nd { (l.topo_q + k * d, l.topo_k + k * d) } else { (l.edge_q + (k - nd) * d, l.edge_k + (k - nd) * d) };
                    g[(h * dh + c) * hna + h * na + k] = self.params[eq + h * dh + c];
                    g[(d + h * dh + c) * hna + h * na + k] = self.params[ek + h * dh + c];
                }
            }
        }
    }

    /// The layers' linear weights `(out, in)` transposed into `wt` at their own offsets.
    fn build_transposed(&self, wt: &mut Vec<f32>) {
        let c = &self.config;
        let (d, ff) = (c.latent_dim, c.ff_size);
        grow(wt, self.params.len());
        let mats: Vec<(usize, usize, usize)> =
            self.layout.layers.iter().flat_map(|lp| [(lp.sqkv_w, 3 * d, d), (lp.so_w, d, d), (lp.tin_w, 3 * d, d), (lp.to_w, d, d), (lp.f1_w, ff, d), (lp.f2_w, d, ff)]).collect();
        for (off, rows, cols) in mats {
            transpose_into(&self.params[off..off + rows * cols], rows, cols, &mut wt[off..off + rows * cols]);
        }
    }

    /// Forward pass; the predicted x0 is in [`Workspace::x0`].
    pub fn forward(&self, ws: &mut Workspace, batch: &Batch, pass: Pass) -> Result<()> {
        self.check_batch(batch)?;
        let c = &self.config;
        let (d, ff) = (c.latent_dim, c.ff_size);
        let n = batch.tokens;
        let nb = batch.samples.len();
        let a = self.dims();
        let nchunks = rayon::current_num_threads().max(1);
        // buffers
        let nlayers = if pass.store { c.num_layers } else { 1 };
        if ws.layers.len() < nlayers {
            ws.layers.resize_with(nlayers, LayerActs::default);
        }
        if ws.chunks.len() != nchunks {
            ws.chunks = (0..nchunks).map(|_| ChunkAcc::default()).collect();
        }
        for ch in &mut ws.chunks {
            let t = &mut ch.tile;
            grow(&mut t.a, TILE * ff.max(3 * d));
            grow(&mut t.b, TILE * d);
            grow(&mut t.c, TILE * d);
            grow(&mut t.e, TILE * d);
            if t.keys.len() < 3 * TILE {
                t.keys.resize(3 * TILE, 0);
            }
        }
        ws.sp_off.clear();
        ws.tm_off.clear();
        let (mut sp, mut tm) = (0usize, 0usize);
        for s in &batch.samples {
            ws.sp_off.push(sp);
            ws.tm_off.push(tm);
            sp += s.tokens() * a.heads * s.joints * s.padded_joints();
            tm += s.joints * a.heads * attention::band_len(&a, s.tokens());
        }
        let hna = a.heads * a.na;
        for (li, acts) in ws.layers.iter_mut().take(nlayers).enumerate() {
            let _ = li;
            for (v, w) in [
                (&mut acts.x1, d),
                (&mut acts.qkv, 3 * d),
                (&mut acts.coef, hna),
                (&mut acts.o, d),
                (&mut acts.y1, d),
                (&mut acts.qkvt, 3 * d),
                (&mut acts.ot, d),
                (&mut acts.y2, d),
                (&mut acts.y3, d),
            ] {
                grow(v, n * w);
            }
            if pass.store {
                // softmax weights are kept for the backward pass only (a forward alone writes them into
                // per-task scratch, which stays in cache)
                grow(&mut acts.p_sp, sp);
                grow(&mut acts.p_tm, tm);
                for v in [&mut acts.xhat1, &mut acts.xhat2, &mut acts.xhat3] {
                    grow(v, n * d);
                }
                for v in [&mut acts.rstd1, &mut acts.rstd2, &mut acts.rstd3] {
                    grow(v, n);
                }
                grow(&mut acts.h1, n * ff);
            }
        }
        grow(&mut ws.input, n * d);
        grow(&mut ws.x0, batch.frame_rows * c.feature_len);
        ws.x0.truncate(batch.frame_rows * c.feature_len);
        self.build_g(&mut ws.g);
        if !(pass.reuse_constants && ws.wt_built) {
            self.build_transposed(&mut ws.wt);
            ws.wt_built = true;
        }
        profile::timed(0, || self.embed_inputs(ws, batch, pass))?;
        ws.kept.clear();
        for l in 0..c.num_layers {
            let slot = if pass.store { l } else { 0 };
            self.layer_forward(ws, batch, l, slot, pass, nchunks);
            if pass.keep_layers {
                ws.kept.push(ws.layers[slot].y3[..n * d].to_vec());
            }
        }
        let last = if pass.store { c.num_layers - 1 } else { 0 };
        profile::timed(6, || self.output_forward(ws, batch, last, nchunks));
        ws.stored_for = pass.store.then_some((n, nb));
        Ok(())
    }

    fn check_batch(&self, b: &Batch) -> Result<()> {
        let c = &self.config;
        if b.feature_len != c.feature_len || b.text_dim != c.text_dim {
            return Err(Error::invalid(format!("batch has {} features and {}-wide names, the model {} and {}", b.feature_len, b.text_dim, c.feature_len, c.text_dim)));
        }
        if b.samples.is_empty() {
            return Err(Error::invalid("empty batch"));
        }
        if !b.x_self.is_empty() && b.x_self.len() != b.x.len() {
            return Err(Error::invalid(format!("the previous x0 estimate has {} values, the motion {}", b.x_self.len(), b.x.len())));
        }
        if let (Some(n), Some(&t)) = (c.x0_skip_schedule, b.timesteps.iter().max()) {
            if t as usize >= n {
                return Err(Error::invalid(format!("timestep {t} outside the skip's {n}-step schedule")));
            }
        }
        Ok(())
    }

    /// The timestep embedding of every layer `(L, D)` for timestep `t`.
    fn timestep_rows(&self, t: u32) -> Vec<f32> {
        let c = &self.config;
        let d = c.latent_dim;
        let temb = sinusoidal(&[c.network_timestep(t)], d);
        let mut out = vec![0f32; c.num_layers * d];
        for (li, lp) in self.layout.layers.iter().enumerate() {
            let (w, bias) = (self.p(lp.te_w, d * d), self.p(lp.te_b, d));
            for o in 0..d {
                out[li * d + o] = bias[o] + kernels::dot(&w[o * d..(o + 1) * d], &temb);
            }
        }
        out
    }

    /// Everything of the input tokens but the noisy motion: positional encodings, joint-name tokens and
    /// `base[row] = text + pe + (rest-pose embedding | motion-embedding bias)`.
    fn prepare_constants(&self, ws: &mut Workspace, batch: &Batch, drop: Option<DropSpec>) {
        let c = &self.config;
        let (d, e, fl) = (c.latent_dim, c.text_dim, c.feature_len);
        let l = &self.layout;
        // positional encodings: token 0 at 0, frame f at f + 1 + crop_start (per sample)
        let mut pos = Vec::new();
        let mut pe_row0 = Vec::with_capacity(batch.samples.len());
        for s in &batch.samples {
            pe_row0.push(pos.len());
            pos.extend((0..s.tokens()).map(|t| if t == 0 { 0.0 } else { t as f32 + s.crop_start as f32 }));
        }
        ws.pe = sinusoidal(&pos, d);
        // joint-name tokens
        let jr = batch.joint_rows;
        grow(&mut ws.names_drop, jr * e);
        ws.names_drop[..jr * e].copy_from_slice(&batch.names);
        if let Some(dr) = drop.filter(|dr| dr.p > 0.0) {
            let key = dr.key(Site::Names, 0);
            for (b, s) in batch.samples.iter().enumerate() {
                for j in 0..s.joints {
                    let r = s.jrow0 + j;
                    kernels::dropout_row(&mut ws.names_drop[r * e..(r + 1) * e], row_key(key, [b as u32, j as u32, 0, 0]), 0, dr.threshold(), dr.scale());
                }
            }
        }
        grow(&mut ws.text, jr * d);
        for r in 0..jr {
            ws.text[r * d..(r + 1) * d].copy_from_slice(self.p(l.text_b, d));
        }
        matmul(&mut ws.text, d, true, View::rows(&ws.names_drop, jr, e, e), View::transposed(self.p(l.text_w, d * e), e, d, e), rayon::current_num_threads());
        grow(&mut ws.base, batch.tokens * d);
        let nchunks = ws.chunks.len();
        let base = Shared::new(&mut ws.base);
        let (text, pe) = (&ws.text, &ws.pe);
        let wt = |w: usize| transpose(self.p(w, d * fl), d, fl);
        let (tr_w, tj_w) = (wt(l.tpos_root_w), wt(l.tpos_joint_w));
        (0..nchunks).into_par_iter().for_each(|ci| {
            let rows = chunk(batch.tokens, nchunks, ci);
            // SAFETY: chunks are disjoint row ranges.
            let out = unsafe { base.range(rows.start * d, rows.len() * d) };
            for (k, row) in rows.clone().enumerate() {
                let [b, t, j] = batch.coords[row];
                let (b, t, j) = (b as usize, t as usize, j as usize);
                let s = &batch.samples[b];
                let o = &mut out[k * d..(k + 1) * d];
                o.copy_from_slice(&text[(s.jrow0 + j) * d..(s.jrow0 + j + 1) * d]);
                kernels::add_to(o, &pe[(pe_row0[b] + t) * d..(pe_row0[b] + t + 1) * d]);
                if t == 0 {
                    let (w, bb) = if j == 0 { (&tr_w, l.tpos_root_b) } else { (&tj_w, l.tpos_joint_b) };
                    kernels::add_to(o, self.p(bb, d));
                    embed_row(o, w, &batch.tpos[(s.jrow0 + j) * fl..(s.jrow0 + j + 1) * fl]);
                } else {
                    kernels::add_to(o, self.p(if j == 0 { l.root_emb_b } else { l.joint_emb_b }, d));
                }
            }
        });
        ws.constants = Some(batch.tokens);
    }

    /// Timestep embeddings and the layer-0 input tokens of this forward.
    fn embed_inputs(&self, ws: &mut Workspace, batch: &Batch, pass: Pass) -> Result<()> {
        let c = &self.config;
        let (d, fl) = (c.latent_dim, c.feature_len);
        let nb = batch.samples.len();
        let l = &self.layout;
        let reuse = pass.reuse_constants && ws.constants == Some(batch.tokens);
        if !reuse {
            ws.te_cache.clear();
            self.prepare_constants(ws, batch, pass.drop);
        }
        // timestep embeddings per layer and sample (cached per timestep while the parameters are fixed)
        let ts: Vec<f32> = batch.timesteps.iter().map(|&t| c.network_timestep(t)).collect();
        ws.temb = sinusoidal(&ts, d);
        ws.te.clear();
        ws.te.resize(c.num_layers * nb * d, 0.0);
        for (b, &t) in batch.timesteps.iter().enumerate() {
            let rows = match ws.te_cache.iter().find(|(k, _)| *k == t) {
                Some((_, r)) => r.clone(),
                None => {
                    let r = self.timestep_rows(t);
                    ws.te_cache.push((t, r.clone()));
                    r
                }
            };
            for li in 0..c.num_layers {
                ws.te[(li * nb + b) * d..(li * nb + b + 1) * d].copy_from_slice(&rows[li * d..(li + 1) * d]);
            }
        }
        // tokens = base + motion embedding
        let nchunks = ws.chunks.len();
        let input = Shared::new(&mut ws.input);
        let base = &ws.base;
        let wt = |w: usize| transpose(self.p(w, d * fl), d, fl);
        let (r_w, j_w) = (wt(l.root_emb_w), wt(l.joint_emb_w));
        // self-conditioning: the previous x0 estimate through its own maps (none when it reads as zeros)
        let self_w = self.self_condition_maps(batch).map(|(r, j)| (wt(r), wt(j)));
        (0..nchunks).into_par_iter().for_each(|ci| {
            let rows = chunk(batch.tokens, nchunks, ci);
            // SAFETY: chunks are disjoint row ranges.
            let out = unsafe { input.range(rows.start * d, rows.len() * d) };
            out.copy_from_slice(&base[rows.start * d..rows.end * d]);
            for (k, row) in rows.clone().enumerate() {
                let [b, t, j] = batch.coords[row];
                if t == 0 {
                    continue;
                }
                let s = &batch.samples[b as usize];
                let fr = s.frow0 + (t as usize - 1) * s.joints + j as usize;
                embed_row(&mut out[k * d..(k + 1) * d], if j == 0 { &r_w } else { &j_w }, &batch.x[fr * fl..(fr + 1) * fl]);
                if let Some((sr, sj)) = &self_w {
                    embed_row(&mut out[k * d..(k + 1) * d], if j == 0 { sr } else { sj }, &batch.x_self[fr * fl..(fr + 1) * fl]);
                }
            }
        });
        Ok(())
    }

    /// Offsets of the self-conditioning maps (root, joints) when the model has them and the batch carries
    /// an estimate (empty rows read as zeros: nothing to add, no gradient).
    fn self_condition_maps(&self, batch: &Batch) -> Option<(usize, usize)> {
        let l = &self.layout;
        match (l.self_root_w, l.self_joint_w, batch.x_self.is_empty()) {
            (Some(r), Some(j), false) => Some((r, j)),
            _ => None,
        }
    }

    fn layer_forward(&self, ws: &mut Workspace, batch: &Batch, l: usize, slot: usize, pass: Pass, nchunks: usize) {
        let c = &self.config;
        let a = self.dims();
        let (d, ff) = (c.latent_dim, c.ff_size);
        let hna = a.heads * a.na;
        let nb = batch.samples.len();
        let lp = &self.layout.layers[l];
        let drop = pass.drop.filter(|dr| dr.p > 0.0);
        let store = pass.store;
        // the layer's input: the previous layer's output (or the input tokens)
        let (prev, acts) = if slot == 0 {
            (None, &mut ws.layers[0])
        } else {
            let (lo, hi) = ws.layers.split_at_mut(slot);
            (Some(&lo[slot - 1]), &mut hi[0])
        };
        let x_in: &[f32] = match (prev, l) {
            (_, 0) => &ws.input,
            (Some(p), _) => &p.y3,
            (None, _) => {
                // inference: the previous layer's output is this slot's y3; move it to x1 first
                std::mem::swap(&mut acts.x1, &mut acts.y3);
                &[]
            }
        };
        let x_in_is_x1 = x_in.is_empty();
        let te = &ws.te;
        let wt = &ws.wt[..];
        let g = &ws.g;
        // ---- A: x1 = x + te ; qkv = x1 Wqkv^T + b ; coef = [q|k] G
        profile::timed(1, || {
            let x1 = Shared::new(&mut acts.x1);
            let qkv = Shared::new(&mut acts.qkv);
            let coef = Shared::new(&mut acts.coef);
            let (w, bias) = (&wt[lp.sqkv_w..lp.sqkv_w + 3 * d * d], self.p(lp.sqkv_b, 3 * d));
            (0..nchunks).into_par_iter().for_each(|ci| {
                for tr in tiles(chunk(batch.tokens, nchunks, ci)) {
                    let nr = tr.len();
                    // SAFETY: tiles of different chunks are disjoint.
                    let (x1t, qkvt, coeft) = unsafe { (x1.range(tr.start * d, nr * d), qkv.range(tr.start * 3 * d, nr * 3 * d), coef.range(tr.start * hna, nr * hna)) };
                    for (k, row) in tr.clone().enumerate() {
                        let b = batch.coords[row][0] as usize;
                        let ter = &te[(l * nb + b) * d..(l * nb + b + 1) * d];
                        let xr = &mut x1t[k * d..(k + 1) * d];
                        if !x_in_is_x1 {
                            xr.copy_from_slice(&x_in[row * d..(row + 1) * d]);
                        }
                        kernels::add_to(xr, ter);
                        qkvt[k * 3 * d..(k + 1) * 3 * d].copy_from_slice(bias);
                    }
                    matmul(qkvt, 3 * d, true, View::rows(x1t, nr, d, d), View::rows(w, d, 3 * d, 3 * d), 1);
                    matmul(coeft, hna, false, View::rows(qkvt, nr, 2 * d, 3 * d), View::rows(g, 2 * d, hna, hna), 1);
                }
            });
        });
        // ---- B: skeletal attention per (sample, frame)
        profile::timed(2, || {
            let o = Shared::new(&mut acts.o);
            let psp = Shared::new(&mut acts.p_sp);
            let (qkv, coef) = (&acts.qkv, &acts.coef);
            let adrop = drop.map(|dr| AttnDrop { key: dr.key(Site::SpatialAttn, l), threshold: dr.threshold(), scale: dr.scale() });
            let groups: Vec<(usize, usize)> = batch.samples.iter().enumerate().flat_map(|(b, s)| (0..s.tokens()).map(move |t| (b, t))).collect();
            let maxj = batch.samples.iter().map(|s| s.joints).max().unwrap_or(1);
            let sp_off = &ws.sp_off;
            let pw = if store { 0 } else { a.heads * maxj * attention::round16(maxj) };
            groups.par_iter().for_each_init(
                || (vec![0f32; attention::scratch_len(&a, maxj, 1)], vec![0f32; pw]),
                |(scratch, pscratch), &(b, t)| {
                    let s = &batch.samples[b];
                    let j = s.joints;
                    let r0 = s.row0 + t * j;
                    let jp = s.padded_joints();
                    let oh = &batch.onehot[s.oh0..s.oh0 + j * attention::onehot_rows(&a) * jp];
                    // SAFETY: each (sample, frame) owns its rows and its softmax block.
                    let ot = unsafe { o.range(r0 * d, j * d) };
                    let pt = if store { unsafe { psp.range(sp_off[b] + t * a.heads * j * jp, a.heads * j * jp) } } else { &mut pscratch[..a.heads * j * jp] };
                    attention::spatial_forward(
                        &a,
                        j,
                        &qkv[r0 * 3 * d..(r0 + j) * 3 * d],
                        &coef[r0 * hna..(r0 + j) * hna],
                        oh,
                        adrop.as_ref(),
                        [b as u32, t as u32],
                        pt,
                        scratch,
                        ot,
                    );
                },
            );
        });
        // ---- C: x = norm1(x1 + drop(out(o))) ; qkvt = y1 Win^T + b
        profile::timed(3, || {
            let (xh, rs, y1, qkvt) = (Shared::new(&mut acts.xhat1), Shared::new(&mut acts.rstd1), Shared::new(&mut acts.y1), Shared::new(&mut acts.qkvt));
            let (o, x1) = (&acts.o, &acts.x1);
            let chunks = share_chunks(&mut ws.chunks);
            (0..nchunks).into_par_iter().for_each(|ci| {
                // SAFETY: one chunk accumulator per task.
                let sc = unsafe { &mut chunks.get(ci).tile };
                for tr in tiles(chunk(batch.tokens, nchunks, ci)) {
                    let nr = tr.len();
                    let (xh, rs, y1t, qt) = unsafe {
                        (
                            if store { xh.range(tr.start * d, nr * d) } else { &mut [][..] },
                            if store { rs.range(tr.start, nr) } else { &mut [][..] },
                            y1.range(tr.start * d, nr * d),
                            qkvt.range(tr.start * 3 * d, nr * 3 * d),
                        )
                    };
                    let s = &mut sc.b[..nr * d];
                    self.linear_rows(wt, s, &o[tr.start * d..tr.end * d], nr, lp.so_w, lp.so_b, d, d);
                    self.drop_rows(s, d, batch, tr.clone(), drop, Site::SpatialOut, l);
                    kernels::add_to(s, &x1[tr.start * d..tr.end * d]);
                    kernels::layer_norm_rows(s, d, self.p(lp.n1_g, d), self.p(lp.n1_b, d), LN_EPS, xh, rs, y1t);
                    self.linear_rows(wt, qt, y1t, nr, lp.tin_w, lp.tin_b, d, 3 * d);
                }
            });
        });
        // ---- D: temporal attention per (sample, joint)
        profile::timed(4, || {
            let ot = Shared::new(&mut acts.ot);
            let ptm = Shared::new(&mut acts.p_tm);
            let qkvt = &acts.qkvt;
            let adrop = drop.map(|dr| AttnDrop { key: dr.key(Site::TemporalAttn, l), threshold: dr.threshold(), scale: dr.scale() });
            let seqs: Vec<(usize, usize)> = batch.samples.iter().enumerate().flat_map(|(b, s)| (0..s.joints).map(move |j| (b, j))).collect();
            let maxt = batch.samples.iter().map(|s| s.tokens()).max().unwrap_or(1);
            let tm_off = &ws.tm_off;
            let pw = if store { 0 } else { a.heads * attention::band_len(&a, maxt) };
            let rel = self.relative_biases(l);
            let rel = rel.as_deref();
            seqs.par_iter().for_each_init(
                || (vec![0f32; maxt * d], vec![0f32; attention::scratch_len(&a, 1, maxt)], vec![0f32; pw]),
                |(lo, scratch, pscratch), &(b, j)| {
                    let s = &batch.samples[b];
                    let t = s.tokens();
                    // the joint's token rows are read in place, `joints` rows apart
                    let (r0, qs) = (s.row0 + j, s.joints * 3 * d);
                    let lq = &qkvt[r0 * 3 * d..(r0 + (t - 1) * s.joints) * 3 * d + 3 * d];
                    let bl = attention::band_len(&a, t);
                    // SAFETY: each (sample, joint) owns its softmax block and its rows.
                    let pt = if store { unsafe { ptm.range(tm_off[b] + j * a.heads * bl, a.heads * bl) } } else { &mut pscratch[..a.heads * bl] };
                    attention::temporal_forward(&a, t, lq, qs, adrop.as_ref(), [b as u32, j as u32], rel, pt, scratch, lo);
                    for tt in 0..t {
                        let r = s.row0 + tt * s.joints + j;
                        unsafe { ot.range(r * d, d) }.copy_from_slice(&lo[tt * d..(tt + 1) * d]);
                    }
                },
            );
        });
        // ---- E: x = norm2(y1 + drop(out(ot))) ; x = norm3(x + drop(ffn(x)))
        profile::timed(5, || {
            let (xh2, rs2, y2, h1, xh3, rs3, y3) = (
                Shared::new(&mut acts.xhat2),
                Shared::new(&mut acts.rstd2),
                Shared::new(&mut acts.y2),
                Shared::new(&mut acts.h1),
                Shared::new(&mut acts.xhat3),
                Shared::new(&mut acts.rstd3),
                Shared::new(&mut acts.y3),
            );
            let (ot, y1) = (&acts.ot, &acts.y1);
            let chunks = share_chunks(&mut ws.chunks);
            (0..nchunks).into_par_iter().for_each(|ci| {
                let sc = unsafe { &mut chunks.get(ci).tile };
                for tr in tiles(chunk(batch.tokens, nchunks, ci)) {
                    let nr = tr.len();
                    // SAFETY: tiles of different chunks are disjoint.
                    let (xh2, rs2, y2t, xh3, rs3, y3t) = unsafe {
                        if store {
                            (
                                xh2.range(tr.start * d, nr * d),
                                rs2.range(tr.start, nr),
                                y2.range(tr.start * d, nr * d),
                                xh3.range(tr.start * d, nr * d),
                                rs3.range(tr.start, nr),
                                y3.range(tr.start * d, nr * d),
                            )
                        } else {
                            (&mut [][..], &mut [][..], y2.range(tr.start * d, nr * d), &mut [][..], &mut [][..], y3.range(tr.start * d, nr * d))
                        }
                    };
                    let s = &mut sc.b[..nr * d];
                    self.linear_rows(wt, s, &ot[tr.start * d..tr.end * d], nr, lp.to_w, lp.to_b, d, d);
                    self.drop_rows(s, d, batch, tr.clone(), drop, Site::TemporalOut, l);
                    kernels::add_to(s, &y1[tr.start * d..tr.end * d]);
                    kernels::layer_norm_rows(s, d, self.p(lp.n2_g, d), self.p(lp.n2_b, d), LN_EPS, xh2, rs2, y2t);
                    // feed-forward on the tile
                    let keys = self.row_keys(&mut sc.keys, batch, tr.clone(), drop, Site::FfnInner, l);
                    let (thr, scl) = drop.map(|dr| (dr.threshold(), dr.scale())).unwrap_or((0, 1.0));
                    // the first linear's bias is added in the GELU pass (no bias rows copied for the GEMM)
                    let (w1, b1) = (&wt[lp.f1_w..lp.f1_w + ff * d], self.p(lp.f1_b, ff));
                    let act: &[f32] = if store {
                        // SAFETY: as above.
                        let ht = unsafe { h1.range(tr.start * ff, nr * ff) };
                        matmul(ht, ff, false, View::rows(y2t, nr, d, d), View::rows(w1, d, ff, ff), 1);
                        kernels::bias_gelu_dropout_rows(ht, b1, ff, keys, thr, scl, &mut sc.a[..nr * ff]);
                        &sc.a[..nr * ff]
                    } else {
                        let ht = &mut sc.a[..nr * ff];
                        matmul(ht, ff, false, View::rows(y2t, nr, d, d), View::rows(w1, d, ff, ff), 1);
                        gelu_dropout_in_place(ht, b1, ff, keys, thr, scl);
                        ht
                    };
                    let h2 = &mut sc.c[..nr * d];
                    for r in 0..nr {
                        h2[r * d..(r + 1) * d].copy_from_slice(self.p(lp.f2_b, d));
                    }
                    matmul(h2, d, true, View::rows(act, nr, ff, ff), View::rows(&wt[lp.f2_w..lp.f2_w + d * ff], ff, d, d), 1);
                    self.drop_rows(h2, d, batch, tr.clone(), drop, Site::FfnOut, l);
                    kernels::add_to(h2, y2t);
                    kernels::layer_norm_rows(h2, d, self.p(lp.n3_g, d), self.p(lp.n3_b, d), LN_EPS, xh3, rs3, y3t);
                }
            });
        });
    }

    /// `out (nr, o) = x (nr, i) W^T + b` for the weight at `w` (read from its transpose in `wt`), bias at `b`.
    #[allow(clippy::too_many_arguments)]
    fn linear_rows(&self, wt: &[f32], out: &mut [f32], x: &[f32], nr: usize, w: usize, b: usize, i: usize, o: usize) {
        let bias = self.p(b, o);
        for r in 0..nr {
            out[r * o..(r + 1) * o].copy_from_slice(bias);
        }
        matmul(out, o, true, View::rows(x, nr, i, i), View::rows(&wt[w..w + o * i], i, o, o), 1);
    }

    /// Apply a token-site dropout to rows `tr` of width `w`.
    #[allow(clippy::too_many_arguments)]
    fn drop_rows(&self, x: &mut [f32], w: usize, batch: &Batch, tr: Range<usize>, drop: Option<DropSpec>, site: Site, l: usize) {
        let Some(dr) = drop else { return };
        let key = dr.key(site, l);
        for (k, row) in tr.enumerate() {
            let [b, t, j] = batch.coords[row];
            kernels::dropout_row(&mut x[k * w..(k + 1) * w], row_key(key, [b, t, j, 0]), 0, dr.threshold(), dr.scale());
        }
    }

    /// Row keys of a token site for rows `tr` (empty when there is no dropout).
    #[allow(clippy::too_many_arguments)]
    fn row_keys<'k>(&self, keys: &'k mut [u32], batch: &Batch, tr: Range<usize>, drop: Option<DropSpec>, site: Site, l: usize) -> &'k [u32] {
        let Some(dr) = drop else { return &keys[..0] };
        let key = dr.key(site, l);
        let n = tr.len();
        for (k, row) in tr.enumerate() {
            let [b, t, j] = batch.coords[row];
            keys[k] = row_key(key, [b, t, j, 0]);
        }
        &keys[..n]
    }

    fn output_forward(&self, ws: &mut Workspace, batch: &Batch, slot: usize, nchunks: usize) {
        let c = &self.config;
        let (d, fl) = (c.latent_dim, c.feature_len);
        let l = &self.layout;
        let y = &ws.layers[slot].y3;
        let skip = self.skip_weights(batch);
        let x0 = Shared::new(&mut ws.x0);
        (0..nchunks).into_par_iter().for_each(|ci| {
            for row in chunk(batch.tokens, nchunks, ci) {
                let [b, t, j] = batch.coords[row];
                if t == 0 {
                    continue;
                }
                let s = &batch.samples[b as usize];
                let fr = s.frow0 + (t as usize - 1) * s.joints + j as usize;
                let (w, bb) = if j == 0 { (l.root_out_w, l.root_out_b) } else { (l.joint_out_w, l.joint_out_b) };
                let (w, bb) = (self.p(w, fl * d), self.p(bb, fl));
                // SAFETY: each token row maps to its own frame row.
                let out = unsafe { x0.range(fr * fl, fl) };
                let yr = &y[row * d..(row + 1) * d];
                for k in 0..fl {
                    out[k] = bb[k] + kernels::dot(&w[k * d..(k + 1) * d], yr);
                }
                if let Some(sk) = &skip {
                    let (a, c) = sk[b as usize];
                    let xr = &batch.x[fr * fl..(fr + 1) * fl];
                    for k in 0..fl {
                        out[k] = a * xr[k] + c * out[k];
                    }
                }
            }
        });
    }

    /// Per sample, the skip's `(sqrt(ᾱ_t), sqrt(1 − ᾱ_t))` ([`ModelConfig::x0_skip_schedule`]); timesteps
    /// outside the schedule (refused by `check_batch`) take its last entry.
    fn skip_weights(&self, batch: &Batch) -> Option<Vec<(f32, f32)>> {
        let (a, b) = self.config.skip_weights()?;
        Some(batch.timesteps.iter().map(|&t| (t as usize).min(a.len() - 1)).map(|t| (a[t], b[t])).collect())
    }

    /// Backward pass of the last stored forward: from `dx0 (frame_rows, 13)`, the gradient of the loss
    /// with respect to the predicted x0, write every parameter's gradient into `grads` (layout order).
    pub fn backward(&self, ws: &mut Workspace, batch: &Batch, drop: Option<DropSpec>, dx0: &[f32], grads: &mut [f32]) -> Result<()> {
        let c = &self.config;
        let n = batch.tokens;
        let nb = batch.samples.len();
        if ws.stored_for != Some((n, nb)) || ws.layers.len() < c.num_layers {
            return Err(Error::invalid("backward needs a forward pass with stored activations on the same batch"));
        }
        if dx0.len() != batch.frame_rows * c.feature_len || grads.len() != self.layout.len {
            return Err(Error::invalid("backward: gradient sizes do not match the batch / the model"));
        }
        let (d, ff) = (c.latent_dim, c.ff_size);
        let a = self.dims();
        let hna = a.heads * a.na;
        let drop = drop.filter(|dr| dr.p > 0.0);
        let nchunks = ws.chunks.len();
        for ch in &mut ws.chunks {
            ch.grads.clear();
            ch.grads.resize(self.layout.len, 0.0);
            ch.dg.clear();
            ch.dg.resize(2 * d * hna, 0.0);
            ch.dte.clear();
            ch.dte.resize(c.num_layers * nb * d, 0.0);
        }
        for v in [&mut ws.dy, &mut ws.dx, &mut ws.dy1, &mut ws.dot, &mut ws.dout] {
            grow(v, n * d);
        }
        grow(&mut ws.dqkvt, n * 3 * d);
        grow(&mut ws.dqkv, n * 3 * d);
        grow(&mut ws.dcoef, n * hna);
        profile::timed(7, || self.output_backward(ws, batch, dx0, nchunks));
        for l in (0..c.num_layers).rev() {
            self.layer_backward(ws, batch, l, drop, nchunks);
            std::mem::swap(&mut ws.dy, &mut ws.dx);
        }
        profile::timed(13, || {
            self.input_backward(ws, batch, drop, nchunks);
            // timestep embeddings: dW_te += dte^T temb, db_te += dte
            let l = &self.layout;
            for ch in ws.chunks.iter_mut() {
                for (li, lp) in l.layers.iter().enumerate() {
                    for b in 0..nb {
                        let dte = &ch.dte[(li * nb + b) * d..(li * nb + b + 1) * d];
                        let tb = &ws.temb[b * d..(b + 1) * d];
                        for o in 0..d {
                            kernels::axpy(&mut ch.grads[lp.te_w + o * d..lp.te_w + (o + 1) * d], dte[o], tb);
                        }
                        kernels::add_to(&mut ch.grads[lp.te_b..lp.te_b + d], dte);
                    }
                }
                // topology embeddings from dG
                for h in 0..a.heads {
                    for cc in 0..a.dh {
                        for k in 0..a.na {
                            let (eq, ek) = if k < a.nd { (l.topo_q + k * d, l.topo_k + k * d) } else { (l.edge_q + (k - a.nd) * d, l.edge_k + (k - a.nd) * d) };
                            ch.grads[eq + h * a.dh + cc] += ch.dg[(h * a.dh + cc) * hna + h * a.na + k];
                            ch.grads[ek + h * a.dh + cc] += ch.dg[(d + h * a.dh + cc) * hna + h * a.na + k];
                        }
                    }
                }
            }
            grads.copy_from_slice(&ws.chunks[0].grads);
            for ch in &ws.chunks[1..] {
                kernels::add_to(grads, &ch.grads);
            }
        });
        let _ = ff;
        Ok(())
    }

    fn output_backward(&self, ws: &mut Workspace, batch: &Batch, dx0: &[f32], nchunks: usize) {
        let c = &self.config;
        let (d, fl) = (c.latent_dim, c.feature_len);
        let l = &self.layout;
        let y = &ws.layers[c.num_layers - 1].y3;
        let skip = self.skip_weights(batch);
        let dy = Shared::new(&mut ws.dy);
        let chunks = share_chunks(&mut ws.chunks);
        (0..nchunks).into_par_iter().for_each(|ci| {
            // SAFETY: one chunk accumulator and one row range per task.
            let acc = unsafe { &mut chunks.get(ci).grads };
            for row in chunk(batch.tokens, nchunks, ci) {
                let [b, t, j] = batch.coords[row];
                let out = unsafe { dy.range(row * d, d) };
                if t == 0 {
                    out.fill(0.0);
                    continue;
                }
                let s = &batch.samples[b as usize];
                let fr = s.frow0 + (t as usize - 1) * s.joints + j as usize;
                let (w, bb) = if j == 0 { (l.root_out_w, l.root_out_b) } else { (l.joint_out_w, l.joint_out_b) };
                let mut g = [0f32; crate::motion::FEATURE_LEN];
                g[..fl].copy_from_slice(&dx0[fr * fl..(fr + 1) * fl]);
                if let Some(sk) = &skip {
                    // x0 = a x_t + c F: only F depends on the weights
                    g[..fl].iter_mut().for_each(|v| *v *= sk[b as usize].1);
                }
                let yr = &y[row * d..(row + 1) * d];
                out.fill(0.0);
                for k in 0..fl {
                    kernels::axpy(out, g[k], &self.params[w + k * d..w + (k + 1) * d]);
                    kernels::axpy(&mut acc[w + k * d..w + (k + 1) * d], g[k], yr);
                    acc[bb + k] += g[k];
                }
            }
        });
    }

    fn layer_backward(&self, ws: &mut Workspace, batch: &Batch, l: usize, drop: Option<DropSpec>, nchunks: usize) {
        let c = &self.config;
        let a = self.dims();
        let (d, ff) = (c.latent_dim, c.ff_size);
        let hna = a.heads * a.na;
        let nb = batch.samples.len();
        let lp = &self.layout.layers[l];
        let acts = &ws.layers[l];
        let chunks = share_chunks(&mut ws.chunks);
        // ---- E': norm3, feed-forward, norm2, temporal output projection
        profile::timed(8, || {
            let dy = &ws.dy;
            let (dy1, dot) = (Shared::new(&mut ws.dy1), Shared::new(&mut ws.dot));
            (0..nchunks).into_par_iter().for_each(|ci| {
                // SAFETY: one chunk accumulator per task; tiles of different chunks are disjoint.
                let ch = unsafe { chunks.get(ci) };
                let (acc, sc) = (&mut ch.grads, &mut ch.tile);
                for tr in tiles(chunk(batch.tokens, nchunks, ci)) {
                    let nr = tr.len();
                    let rows = tr.start * d..tr.end * d;
                    let (dy1t, dott) = unsafe { (dy1.range(tr.start * d, nr * d), dot.range(tr.start * d, nr * d)) };
                    // norm3
                    let dr3 = &mut sc.b[..nr * d];
                    {
                        let (dg, db) = two_mut(acc, lp.n3_g, lp.n3_b, d);
                        kernels::layer_norm_backward_rows(&dy[rows.clone()], &acts.xhat3[rows.clone()], &acts.rstd3[tr.clone()], d, self.p(lp.n3_g, d), dr3, dg, db);
                    }
                    // feed-forward: dh2 = drop3'(dr3)
                    let dh2 = &mut sc.c[..nr * d];
                    dh2.copy_from_slice(dr3);
                    self.drop_rows(dh2, d, batch, tr.clone(), drop, Site::FfnOut, l);
                    col_sum(&mut acc[lp.f2_b..lp.f2_b + d], dh2, d);
                    let h1 = &acts.h1[tr.start * ff..tr.end * ff];
                    let keys = self.row_keys(&mut sc.keys, batch, tr.clone(), drop, Site::FfnInner, l);
                    let (thr, scl) = drop.map(|dr| (dr.threshold(), dr.scale())).unwrap_or((0, 1.0));
                    let act = &mut sc.a[..nr * ff];
                    kernels::gelu_dropout_rows(h1, ff, keys, thr, scl, act);
                    matmul(&mut acc[lp.f2_w..lp.f2_w + d * ff], ff, true, View::transposed(dh2, d, nr, d), View::rows(act, nr, ff, ff), 1);
                    // da = dh2 W2 ; dh1 = da * mask * gelu'(h1)
                    matmul(act, ff, false, View::rows(dh2, nr, d, d), View::rows(self.p(lp.f2_w, d * ff), d, ff, ff), 1);
                    kernels::gelu_dropout_backward_rows(h1, ff, keys, thr, scl, act);
                    col_sum(&mut acc[lp.f1_b..lp.f1_b + ff], act, ff);
                    matmul(&mut acc[lp.f1_w..lp.f1_w + ff * d], d, true, View::transposed(act, ff, nr, ff), View::rows(&acts.y2[rows.clone()], nr, d, d), 1);
                    // dy2 = dr3 + dh1 W1
                    let dy2 = &mut sc.e[..nr * d];
                    dy2.copy_from_slice(dr3);
                    matmul(dy2, d, true, View::rows(act, nr, ff, ff), View::rows(self.p(lp.f1_w, ff * d), ff, d, d), 1);
                    // norm2 -> dr2 (the residual part of dy1)
                    {
                        let (dg, db) = two_mut(acc, lp.n2_g, lp.n2_b, d);
                        kernels::layer_norm_backward_rows(dy2, &acts.xhat2[rows.clone()], &acts.rstd2[tr.clone()], d, self.p(lp.n2_g, d), dy1t, dg, db);
                    }
                    // temporal output projection
                    let dto = &mut sc.b[..nr * d];
                    dto.copy_from_slice(dy1t);
                    self.drop_rows(dto, d, batch, tr.clone(), drop, Site::TemporalOut, l);
                    col_sum(&mut acc[lp.to_b..lp.to_b + d], dto, d);
                    matmul(&mut acc[lp.to_w..lp.to_w + d * d], d, true, View::transposed(dto, d, nr, d), View::rows(&acts.ot[rows.clone()], nr, d, d), 1);
                    matmul(dott, d, false, View::rows(dto, nr, d, d), View::rows(self.p(lp.to_w, d * d), d, d, d), 1);
                }
            });
        });
        // ---- D': temporal attention core
        profile::timed(9, || {
            let dqkvt = Shared::new(&mut ws.dqkvt);
            let (qkvt, dot) = (&acts.qkvt, &ws.dot);
            let adrop = drop.map(|dr| AttnDrop { key: dr.key(Site::TemporalAttn, l), threshold: dr.threshold(), scale: dr.scale() });
            let seqs: Vec<(usize, usize)> = batch.samples.iter().enumerate().flat_map(|(b, s)| (0..s.joints).map(move |j| (b, j))).collect();
            let maxt = batch.samples.iter().map(|s| s.tokens()).max().unwrap_or(1);
            let tm_off = &ws.tm_off;
            // the relative biases' gradient (unscaled) per sequence, summed in order afterwards (deterministic)
            let hb = if lp.trel.is_some() { a.heads * a.band() } else { 0 };
            let mut drel = vec![0f32; seqs.len() * hb];
            let drel_rows = Shared::new(&mut drel);
            seqs.par_iter().enumerate().for_each_init(
                || (vec![0f32; maxt * 3 * d], vec![0f32; maxt * d], vec![0f32; maxt * 3 * d], vec![0f32; attention::scratch_len(&a, 1, maxt)]),
                |(lq, ldo, ldq, scratch), (si, &(b, j))| {
                    let s = &batch.samples[b];
                    let t = s.tokens();
                    for tt in 0..t {
                        let r = s.row0 + tt * s.joints + j;
                        lq[tt * 3 * d..(tt + 1) * 3 * d].copy_from_slice(&qkvt[r * 3 * d..(r + 1) * 3 * d]);
                        ldo[tt * d..(tt + 1) * d].copy_from_slice(&dot[r * d..(r + 1) * d]);
                    }
                    let bl = attention::band_len(&a, t);
                    let pt = &acts.p_tm[tm_off[b] + j * a.heads * bl..tm_off[b] + (j + 1) * a.heads * bl];
                    // SAFETY: each sequence owns its row of relative-bias gradients.
                    let lrel = (hb > 0).then(|| unsafe { drel_rows.range(si * hb, hb) });
                    attention::temporal_backward(&a, t, lq, pt, adrop.as_ref(), [b as u32, j as u32], ldo, scratch, ldq, lrel);
                    for tt in 0..t {
                        let r = s.row0 + tt * s.joints + j;
                        // SAFETY: each (sample, joint) owns its rows.
                        unsafe { dqkvt.range(r * 3 * d, 3 * d) }.copy_from_slice(&ldq[tt * 3 * d..(tt + 1) * 3 * d]);
                    }
                },
            );
            if let Some(off) = lp.trel {
                // β enters the scores as β sqrt(dh) (the cores scale after adding it)
                // SAFETY: no task is running; chunk 0 is borrowed once here.
                let acc = unsafe { &mut chunks.get(0).grads };
                for g in drel.chunks_exact(hb) {
                    kernels::axpy(&mut acc[off..off + hb], (a.dh as f32).sqrt(), g);
                }
            }
        });
        // ---- C': temporal input projection, norm1, skeletal output projection
        profile::timed(10, || {
            let (dy1, dx, dout) = (Shared::new(&mut ws.dy1), Shared::new(&mut ws.dx), Shared::new(&mut ws.dout));
            let dqkvt = &ws.dqkvt;
            (0..nchunks).into_par_iter().for_each(|ci| {
                // SAFETY: as above.
                let ch = unsafe { chunks.get(ci) };
                let (acc, sc) = (&mut ch.grads, &mut ch.tile);
                for tr in tiles(chunk(batch.tokens, nchunks, ci)) {
                    let nr = tr.len();
                    let rows = tr.start * d..tr.end * d;
                    let (dy1t, dxt, doutt) = unsafe { (dy1.range(tr.start * d, nr * d), dx.range(tr.start * d, nr * d), dout.range(tr.start * d, nr * d)) };
                    let dq = &dqkvt[tr.start * 3 * d..tr.end * 3 * d];
                    matmul(&mut acc[lp.tin_w..lp.tin_w + 3 * d * d], d, true, View::transposed(dq, 3 * d, nr, 3 * d), View::rows(&acts.y1[rows.clone()], nr, d, d), 1);
                    col_sum(&mut acc[lp.tin_b..lp.tin_b + 3 * d], dq, 3 * d);
                    matmul(dy1t, d, true, View::rows(dq, nr, 3 * d, 3 * d), View::rows(self.p(lp.tin_w, 3 * d * d), 3 * d, d, d), 1);
                    {
                        let (dg, db) = two_mut(acc, lp.n1_g, lp.n1_b, d);
                        kernels::layer_norm_backward_rows(dy1t, &acts.xhat1[rows.clone()], &acts.rstd1[tr.clone()], d, self.p(lp.n1_g, d), dxt, dg, db);
                    }
                    let dso = &mut sc.b[..nr * d];
                    dso.copy_from_slice(dxt);
                    self.drop_rows(dso, d, batch, tr.clone(), drop, Site::SpatialOut, l);
                    col_sum(&mut acc[lp.so_b..lp.so_b + d], dso, d);
                    matmul(&mut acc[lp.so_w..lp.so_w + d * d], d, true, View::transposed(dso, d, nr, d), View::rows(&acts.o[rows.clone()], nr, d, d), 1);
                    matmul(doutt, d, false, View::rows(dso, nr, d, d), View::rows(self.p(lp.so_w, d * d), d, d, d), 1);
                }
            });
        });
        // ---- B': skeletal attention core
        profile::timed(11, || {
            let (dqkv, dcoef) = (Shared::new(&mut ws.dqkv), Shared::new(&mut ws.dcoef));
            let (qkv, dout) = (&acts.qkv, &ws.dout);
            let adrop = drop.map(|dr| AttnDrop { key: dr.key(Site::SpatialAttn, l), threshold: dr.threshold(), scale: dr.scale() });
            let groups: Vec<(usize, usize)> = batch.samples.iter().enumerate().flat_map(|(b, s)| (0..s.tokens()).map(move |t| (b, t))).collect();
            let maxj = batch.samples.iter().map(|s| s.joints).max().unwrap_or(1);
            let sp_off = &ws.sp_off;
            groups.par_iter().for_each_init(
                || vec![0f32; attention::scratch_len(&a, maxj, 1)],
                |scratch, &(b, t)| {
                    let s = &batch.samples[b];
                    let j = s.joints;
                    let r0 = s.row0 + t * j;
                    let jp = s.padded_joints();
                    let oh = &batch.onehot[s.oh0..s.oh0 + j * attention::onehot_rows(&a) * jp];
                    let p = &acts.p_sp[sp_off[b] + t * a.heads * j * jp..sp_off[b] + (t + 1) * a.heads * j * jp];
                    // SAFETY: each (sample, frame) owns its rows.
                    let (dq, dc) = unsafe { (dqkv.range(r0 * 3 * d, j * 3 * d), dcoef.range(r0 * hna, j * hna)) };
                    attention::spatial_backward(
                        &a,
                        j,
                        &qkv[r0 * 3 * d..(r0 + j) * 3 * d],
                        p,
                        oh,
                        adrop.as_ref(),
                        [b as u32, t as u32],
                        &dout[r0 * d..(r0 + j) * d],
                        scratch,
                        dq,
                        dc,
                    );
                },
            );
        });
        // ---- A': topology coefficients, skeletal projections, timestep embedding
        profile::timed(12, || {
            let (dqkv, dx) = (Shared::new(&mut ws.dqkv), Shared::new(&mut ws.dx));
            let (dcoef, g) = (&ws.dcoef, &ws.g);
            (0..nchunks).into_par_iter().for_each(|ci| {
                // SAFETY: as above.
                let ch = unsafe { chunks.get(ci) };
                for tr in tiles(chunk(batch.tokens, nchunks, ci)) {
                    let nr = tr.len();
                    let rows = tr.start * d..tr.end * d;
                    let (dq, dxt) = unsafe { (dqkv.range(tr.start * 3 * d, nr * 3 * d), dx.range(tr.start * d, nr * d)) };
                    let dc = &dcoef[tr.start * hna..tr.end * hna];
                    let q = &acts.qkv[tr.start * 3 * d..tr.end * 3 * d];
                    matmul(dq, 3 * d, true, View::rows(dc, nr, hna, hna), View::transposed(g, hna, 2 * d, hna), 1);
                    matmul(&mut ch.dg, hna, true, View::transposed(q, 2 * d, nr, 3 * d), View::rows(dc, nr, hna, hna), 1);
                    matmul(&mut ch.grads[lp.sqkv_w..lp.sqkv_w + 3 * d * d], d, true, View::transposed(dq, 3 * d, nr, 3 * d), View::rows(&acts.x1[rows], nr, d, d), 1);
                    col_sum(&mut ch.grads[lp.sqkv_b..lp.sqkv_b + 3 * d], dq, 3 * d);
                    matmul(dxt, d, true, View::rows(dq, nr, 3 * d, 3 * d), View::rows(self.p(lp.sqkv_w, 3 * d * d), 3 * d, d, d), 1);
                    for (k, row) in tr.clone().enumerate() {
                        let b = batch.coords[row][0] as usize;
                        kernels::add_to(&mut ch.dte[(l * nb + b) * d..(l * nb + b + 1) * d], &dxt[k * d..(k + 1) * d]);
                    }
                }
            });
        });
    }

    fn input_backward(&self, ws: &mut Workspace, batch: &Batch, drop: Option<DropSpec>, nchunks: usize) {
        let c = &self.config;
        let (d, fl, e) = (c.latent_dim, c.feature_len, c.text_dim);
        let l = &self.layout;
        let dtok = &ws.dy; // after the final swap, the gradient of the input tokens
        let self_maps = self.self_condition_maps(batch);
        let chunks = share_chunks(&mut ws.chunks);
        (0..nchunks).into_par_iter().for_each(|ci| {
            // SAFETY: one chunk accumulator per task.
            let acc = unsafe { &mut chunks.get(ci).grads };
            for row in chunk(batch.tokens, nchunks, ci) {
                let [b, t, j] = batch.coords[row];
                let (t, j) = (t as usize, j as usize);
                let s = &batch.samples[b as usize];
                let g = &dtok[row * d..(row + 1) * d];
                let weight_grad = |acc: &mut [f32], w: usize, x: &[f32]| {
                    for o in 0..d {
                        kernels::axpy(&mut acc[w + o * fl..w + (o + 1) * fl], g[o], x);
                    }
                };
                let bb = if t == 0 {
                    let (w, bb) = if j == 0 { (l.tpos_root_w, l.tpos_root_b) } else { (l.tpos_joint_w, l.tpos_joint_b) };
                    weight_grad(acc, w, &batch.tpos[(s.jrow0 + j) * fl..(s.jrow0 + j + 1) * fl]);
                    bb
                } else {
                    let (w, bb) = if j == 0 { (l.root_emb_w, l.root_emb_b) } else { (l.joint_emb_w, l.joint_emb_b) };
                    let fr = s.frow0 + (t - 1) * s.joints + j;
                    weight_grad(acc, w, &batch.x[fr * fl..(fr + 1) * fl]);
                    if let Some((sr, sj)) = self_maps {
                        weight_grad(acc, if j == 0 { sr } else { sj }, &batch.x_self[fr * fl..(fr + 1) * fl]);
                    }
                    bb
                };
                kernels::add_to(&mut acc[bb..bb + d], g);
            }
        });
        // joint-name tokens: summed over tokens, then through text_embedding
        let jr = batch.joint_rows;
        grow(&mut ws.dtext, jr * d);
        for s in &batch.samples {
            for j in 0..s.joints {
                let out = &mut ws.dtext[(s.jrow0 + j) * d..(s.jrow0 + j + 1) * d];
                out.fill(0.0);
                for t in 0..s.tokens() {
                    let r = s.row0 + t * s.joints + j;
                    kernels::add_to(out, &dtok[r * d..(r + 1) * d]);
                }
            }
        }
        let _ = drop;
        let acc = &mut ws.chunks[0].grads;
        col_sum(&mut acc[l.text_b..l.text_b + d], &ws.dtext[..jr * d], d);
        matmul(&mut acc[l.text_w..l.text_w + d * e], e, true, View::transposed(&ws.dtext, d, jr, d), View::rows(&ws.names_drop, jr, e, e), rayon::current_num_threads());
    }

    /// FLOPs of one forward pass on `batch` (matrix products and attention cores, the self-conditioning
    /// maps' when the batch carries an estimate; element-wise work is not counted). A backward pass costs about twice this.
    pub fn forward_flops(&self, batch: &Batch) -> f64 {
        let c = &self.config;
        let a = self.dims();
        let (d, ff) = (c.latent_dim as f64, c.ff_size as f64);
        let n = batch.tokens as f64;
        let hna = (a.heads * a.na) as f64;
        let per_token = 2.0 * (3.0 * d * d + 2.0 * d * hna + d * d + 3.0 * d * d + d * d + 2.0 * d * ff);
        let mut cores = 0.0;
        for s in &batch.samples {
            let (t, j) = (s.tokens() as f64, s.joints as f64);
            cores += t * 2.0 * 2.0 * j * j * d; // QK^T and PV per frame
            let band = attention::band_len(&a, s.tokens()) as f64;
            cores += j * 2.0 * 2.0 * band * d;
        }
        let mut io = n * 2.0 * d * c.feature_len as f64 * 2.0 + batch.joint_rows as f64 * 2.0 * d * c.text_dim as f64;
        if self.self_condition_maps(batch).is_some() {
            // W_self · x̂0 on every frame token (not the rest-pose token)
            let frame_tokens: usize = batch.samples.iter().map(|s| s.frames * s.joints).sum();
            io += frame_tokens as f64 * 2.0 * d * c.feature_len as f64;
        }
        c.num_layers as f64 * (n * per_token + cores) + io
    }
}

/// `x = gelu(x + bias)` and dropout in place (inference: the hidden layer is scratch).
fn gelu_dropout_in_place(x: &mut [f32], bias: &[f32], w: usize, keys: &[u32], thr: u32, scale: f32) {
    for r in 0..x.len() / w {
        let row = &mut x[r * w..(r + 1) * w];
        gelu_row_in_place(row, &bias[..w], if keys.is_empty() { None } else { Some(keys[r]) }, thr, scale);
    }
}

kernels::multiversion! {
    fn gelu_row_in_place(row: &mut [f32], bias: &[f32], key: Option<u32>, thr: u32, scale: f32) {
        match key {
            Some(rk) => {
                for (c, (v, &b)) in row.iter_mut().zip(bias).enumerate() {
                    let g = kernels::gelu_with::<Isa>(*v + b);
                    *v = if kernels::keep(rk, c as u32, thr) { g * scale } else { 0.0 };
                }
            }
            None => {
                for (v, &b) in row.iter_mut().zip(bias) {
                    *v = kernels::gelu_with::<Isa>(*v + b);
                }
            }
        }
    }
}

/// `(rows, cols)` row-major → its transpose.
fn transpose(w: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0f32; rows * cols];
    transpose_into(w, rows, cols, &mut t);
    t
}

/// `(rows, cols)` row-major → its transpose, written into `t`.
fn transpose_into(w: &[f32], rows: usize, cols: usize, t: &mut [f32]) {
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = w[r * cols + c];
        }
    }
}

kernels::multiversion! {
    /// `o += W x` for a small input `x` and `wt = W^T` (`x.len()` rows of `o.len()`).
    fn embed_row(o: &mut [f32], wt: &[f32], x: &[f32]) {
        let d = o.len();
        for (k, &xv) in x.iter().enumerate() {
            for (ov, &w) in o.iter_mut().zip(&wt[k * d..(k + 1) * d]) {
                *ov += xv * w;
            }
        }
    }
}

/// Add the column sums of `x` (rows of width `w`) into `acc`.
fn col_sum(acc: &mut [f32], x: &[f32], w: usize) {
    for r in x.chunks_exact(w) {
        kernels::add_to(acc, r);
    }
}

/// Two disjoint `len`-long slices of `v` at offsets `a < b` (layer-norm weight and bias).
fn two_mut(v: &mut [f32], a: usize, b: usize, len: usize) -> (&mut [f32], &mut [f32]) {
    assert!(a + len <= b);
    let (lo, hi) = v.split_at_mut(b);
    (&mut lo[a..a + len], &mut hi[..len])
}

/// `create_sin_embedding`: `[cos(p / 10000^(k/(half-1))), sin(...)]`, rows of width `dim`.
pub fn sinusoidal(pos: &[f32], dim: usize) -> Vec<f32> {
    let half = dim / 2;
    let mut out = Vec::with_capacity(pos.len() * dim);
    for &p in pos {
        let phases: Vec<f64> = (0..half).map(|k| p as f64 / 10000f64.powf(k as f64 / (half as f64 - 1.0))).collect();
        out.extend(phases.iter().map(|v| v.cos() as f32));
        out.extend(phases.iter().map(|v| v.sin() as f32));
    }
    out
}

fn validate(c: &ModelConfig) -> Result<()> {
    if c.num_heads == 0 || !c.latent_dim.is_multiple_of(c.num_heads) || !c.latent_dim.is_multiple_of(2) || c.latent_dim < 4 {
        return Err(Error::invalid(format!("latent_dim {} must be even and divisible by num_heads {}", c.latent_dim, c.num_heads)));
    }
    if c.latent_dim / c.num_heads > attention::MAX_HEAD_DIM {
        return Err(Error::invalid(format!("head width {} is above {}", c.latent_dim / c.num_heads, attention::MAX_HEAD_DIM)));
    }
    if c.num_layers == 0 || c.temporal_window == 0 || c.feature_len == 0 {
        return Err(Error::invalid("num_layers, temporal_window and feature_len must be positive"));
    }
    Ok(())
}

/// Per-chunk accumulators shared by the tasks of one parallel stage, one per task.
#[derive(Clone, Copy)]
struct SharedChunks<'a> {
    ptr: *mut ChunkAcc,
    len: usize,
    _m: PhantomData<&'a mut [ChunkAcc]>,
}

// SAFETY: each task takes a different index.
unsafe impl Send for SharedChunks<'_> {}
unsafe impl Sync for SharedChunks<'_> {}

impl<'a> SharedChunks<'a> {
    /// # Safety
    /// Each index may be taken by one task at a time.
    #[allow(clippy::mut_from_ref)]
    unsafe fn get(&self, i: usize) -> &'a mut ChunkAcc {
        assert!(i < self.len);
        &mut *self.ptr.add(i)
    }
}

fn share_chunks(v: &mut [ChunkAcc]) -> SharedChunks<'_> {
    SharedChunks { ptr: v.as_mut_ptr(), len: v.len(), _m: PhantomData }
}
