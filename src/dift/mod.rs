//! `dift`: diffusion features (DIFT, §6.1 of the paper) — a clean motion is noised to step `t`, passed once
//! through the denoiser, and one layer's output is read as per-frame, per-joint features `(F, J, D)`.
//! Correspondence: joints by the cosine of their temporal means (paper: t = 2, layer 0), frames by the
//! cosine of their joint means (paper: t = 3, layer 1).
//!
//! Deviation from the reference code (`sample/dift_correspondence.py`): its temporal mean includes the
//! rest-pose token (index 0) and drops the last frame; here the rest-pose token is excluded and all frames
//! are used, as the paper describes.

use crate::diffusion::Diffusion;
use crate::error::{Error, Result};
use crate::inference::{conditions, normalise, Checkpoint, Target};
use crate::model::{Conditions, Denoiser};
use candle_core::{Device, Tensor};
use ndarray::{Array2, Array3, Axis};
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};
use serde::Serialize;

/// Where the features are read.
#[derive(Clone, Copy, Debug)]
pub struct DiftOptions {
    /// Diffusion step the clean motion is noised to (0 = least noise).
    pub t: usize,
    /// Decoder layer whose output is read (0-based).
    pub layer: usize,
    /// Seed of the noise.
    pub seed: u64,
}

impl DiftOptions {
    /// The paper's setting for joint correspondence.
    pub fn joints() -> Self {
        DiftOptions { t: 2, layer: 0, seed: 10 }
    }
    /// The paper's setting for frame correspondence and temporal segmentation.
    pub fn frames() -> Self {
        DiftOptions { t: 3, layer: 1, seed: 10 }
    }
}

fn check(model: &Denoiser, steps: usize, opts: &DiftOptions) -> Result<()> {
    let nl = model.config().num_layers;
    if opts.layer >= nl {
        return Err(Error::invalid(format!("--layer {} is out of range: this model has layers 0..{}", opts.layer, nl - 1)));
    }
    if opts.t >= steps {
        return Err(Error::invalid(format!("--t {} is out of range: the diffusion has steps 0..{}", opts.t, steps - 1)));
    }
    Ok(())
}

/// Layer `layer`'s output for the noised motion `x_t: (B, F, J, 13)`, without the rest-pose token:
/// `(B, F, J, D)`.
pub fn layer_features(model: &Denoiser, x_t: &Tensor, timesteps: &[u32], cond: &Conditions, layer: usize) -> Result<Tensor> {
    let out = model.forward(x_t, timesteps, cond, true)?;
    let h = out.layers.get(layer).ok_or_else(|| Error::invalid(format!("the model has no layer {layer}")))?;
    let ce = |e: candle_core::Error| Error::compute("DIFT features", e);
    let t = h.dim(1).map_err(ce)?;
    h.narrow(1, 1, t - 1).map_err(ce)
}

/// DIFT features `(F, J, D)` of a de-normalised clip `(F, J, 13)` of `target`. A clip longer than one window
/// ([`crate::sample::WINDOW_FRAMES`]) is read window by window ([`crate::sample::windows`]), each at the frame
/// positions the model was trained on, with the same noise frame for frame; a frame that two windows share
/// takes their tent-weighted average (weight = its distance to the window's nearer end), so the features
/// change smoothly across the overlaps (a jump there would split a segmentation).
pub fn features(ck: &Checkpoint, target: &Target, motion: &Array3<f32>, opts: &DiftOptions, device: &Device) -> Result<Array3<f32>> {
    let ce = |e: candle_core::Error| Error::compute("DIFT forward pass failed", e);
    let steps = ck.config.train.diffusion_steps;
    check(&ck.model, steps, opts)?;
    let (nf, nj, _) = motion.dim();
    if nf == 0 {
        return Err(Error::invalid("the clip has zero frames"));
    }
    let fl = crate::motion::FEATURE_LEN;
    let x0: Vec<f32> = normalise(&target.cond, motion).iter().copied().collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(opts.seed);
    let noise: Vec<f32> = (0..nf * nj * fl).map(|_| StandardNormal.sample(&mut rng)).collect();
    let diff = Diffusion::cosine(steps);
    let spans = crate::sample::windows(nf);
    // every window has the same length (the last one is moved back to end at the clip's end)
    let cond = conditions(ck, target, 1, spans[0].1 - spans[0].0, device)?;
    let (mut sum, mut weight) = (None::<Array3<f32>>, vec![0f32; nf]);
    for &(start, end) in &spans {
        let len = end - start;
        let rows = start * nj * fl..end * nj * fl;
        let x0w = Tensor::from_vec(x0[rows.clone()].to_vec(), (1, len, nj, fl), device).map_err(ce)?;
        let noise_w = Tensor::from_vec(noise[rows].to_vec(), (1, len, nj, fl), device).map_err(ce)?;
        let x_t = diff.q_sample(&x0w, &[opts.t], &noise_w).map_err(ce)?;
        let h = layer_features(&ck.model, &x_t, &[opts.t as u32], &cond, opts.layer)?;
        let d = h.dim(3).map_err(ce)?;
        let v: Vec<f32> = h.flatten_all().and_then(|t| t.to_vec1()).map_err(ce)?;
        let h = Array3::from_shape_vec((len, nj, d), v).expect("shape");
        if spans.len() == 1 {
            return Ok(h);
        }
        let acc = sum.get_or_insert_with(|| Array3::zeros((nf, nj, d)));
        for (k, frame) in h.outer_iter().enumerate() {
            let w = (k + 1).min(len - k) as f32;
            weight[start + k] += w;
            acc.index_axis_mut(Axis(0), start + k).scaled_add(w, &frame);
        }
    }
    let mut out = sum.expect("at least one window");
    for (mut frame, w) in out.outer_iter_mut().zip(&weight) {
        frame.mapv_inplace(|v| v / w);
    }
    Ok(out)
}

/// Per joint, the mean over frames: `(J, D)`.
pub fn joint_descriptors(f: &Array3<f32>) -> Array2<f32> {
    f.mean_axis(Axis(0)).expect("frames > 0")
}

/// Per frame, the mean over joints: `(F, D)`.
pub fn frame_descriptors(f: &Array3<f32>) -> Array2<f32> {
    f.mean_axis(Axis(1)).expect("joints > 0")
}

/// Cosine similarities `(rows of b) x (rows of a)`.
pub fn cosine_matrix(a: &Array2<f32>, b: &Array2<f32>) -> Array2<f32> {
    let norm = |m: &Array2<f32>| {
        let mut m = m.clone();
        for mut r in m.rows_mut() {
            let n = r.dot(&r).sqrt().max(1e-12);
            r.mapv_inplace(|v| v / n);
        }
        m
    };
    norm(b).dot(&norm(a).t())
}

/// For each row of `tgt`, the most similar row of `reference` and the cosine.
pub fn best_matches(reference: &Array2<f32>, tgt: &Array2<f32>) -> Vec<(usize, f32)> {
    let c = cosine_matrix(reference, tgt);
    c.rows().into_iter().map(|r| r.iter().enumerate().fold((0, f32::NEG_INFINITY), |best, (i, &v)| if v > best.1 { (i, v) } else { best })).collect()
}

/// One matched joint or frame of the target.
#[derive(Clone, Debug, Serialize)]
pub struct Match {
    pub target: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub target_name: Option<String>,
    pub reference: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reference_name: Option<String>,
    pub cosine: f32,
}

/// Rows minus their mean row: the component every joint shares (time step, rest-pose token, global
/// motion) dominates raw DIFT features and makes every cosine close to 1.
pub fn centred(m: &Array2<f32>) -> Array2<f32> {
    let mean = m.mean_axis(Axis(0)).expect("rows > 0");
    m - &mean
}

/// Joint correspondence: for each target joint the reference joint with the most similar temporal mean
/// (each skeleton's descriptors centred over its joints, see [`centred`]).
pub fn joint_correspondence(reference: (&Target, &Array3<f32>), tgt: (&Target, &Array3<f32>)) -> Vec<Match> {
    best_matches(&centred(&joint_descriptors(reference.1)), &centred(&joint_descriptors(tgt.1)))
        .into_iter()
        .enumerate()
        .map(|(j, (r, c))| Match {
            target: j,
            target_name: Some(tgt.0.cond.joint_names[j].clone()),
            reference: r,
            reference_name: Some(reference.0.cond.joint_names[r].clone()),
            cosine: c,
        })
        .collect()
}

/// Frame correspondence: for each target frame the reference frame with the most similar joint mean.
pub fn frame_correspondence(reference: &Array3<f32>, tgt: &Array3<f32>) -> Vec<Match> {
    best_matches(&frame_descriptors(reference), &frame_descriptors(tgt))
        .into_iter()
        .enumerate()
        .map(|(f, (r, c))| Match { target: f, target_name: None, reference: r, reference_name: None, cosine: c })
        .collect()
}

/// What `anytop dift` compares.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Correspond {
    Joints,
    Frames,
}

/// One `anytop dift` call.
pub struct DiftRequest {
    pub model: std::path::PathBuf,
    /// The clip whose features are written (the target of a correspondence).
    pub target: (Vec<std::path::PathBuf>, crate::inference::SkeletonSpec),
    /// The reference clip of a correspondence.
    pub reference: Option<(Vec<std::path::PathBuf>, crate::inference::SkeletonSpec)>,
    pub correspond: Option<Correspond>,
    pub opts: DiftOptions,
    pub out: std::path::PathBuf,
    /// With a joint correspondence, also write GIFs of both clips, the target's bones coloured by the
    /// kinematic chain of their matched reference joint.
    pub preview: bool,
    pub device: Device,
    /// The denoiser implementation (the fast path on the CPU unless `Engine::Candle`).
    pub inference: crate::model::Inference,
}

/// What `anytop dift` wrote and found.
pub struct DiftReport {
    pub files: Vec<std::path::PathBuf>,
    pub matches: Vec<Match>,
    pub target_name: String,
    pub reference_name: Option<String>,
    /// What the caller should hear about the inputs (e.g. resampled to the model's frame rate).
    pub warnings: Vec<String>,
}

fn stem(p: &std::path::Path) -> String {
    p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "clip".into())
}

/// `anytop dift`: features (`<stem>_dift.npy`, `(F, J, D)`), and with a reference, the correspondence
/// (`joint_correspondence.json` / `frame_correspondence.json`).
pub fn run(req: &DiftRequest) -> Result<DiftReport> {
    let ck = Checkpoint::load_with(&req.model, &req.device, req.inference)?;
    let tgt = crate::inference::load_clip(&ck, &req.target.0, &req.target.1)?;
    let tf = features(&ck, &tgt.target, &tgt.motion, &req.opts, &req.device)?;
    std::fs::create_dir_all(&req.out).map_err(|e| Error::io(&req.out, e))?;
    let mut files = Vec::new();
    let p = req.out.join(format!("{}_dift.npy", stem(&req.target.0[0])));
    crate::io::write_npy(&p, &tf)?;
    files.push(p);
    let mut matches = Vec::new();
    let mut reference_name = None;
    let mut warnings = tgt.target.warnings.clone();
    if let Some((rin, rspec)) = &req.reference {
        let rc = crate::inference::load_clip(&ck, rin, rspec)?;
        warnings.extend(rc.target.warnings.iter().cloned());
        let rf = features(&ck, &rc.target, &rc.motion, &req.opts, &req.device)?;
        let p = req.out.join(format!("{}_dift.npy", stem(&rin[0])));
        crate::io::write_npy(&p, &rf)?;
        files.push(p);
        let (m, name) = match req.correspond.unwrap_or(Correspond::Joints) {
            Correspond::Joints => (joint_correspondence((&rc.target, &rf), (&tgt.target, &tf)), "joint_correspondence.json"),
            Correspond::Frames => (frame_correspondence(&rf, &tf), "frame_correspondence.json"),
        };
        let json = serde_json::json!({
            "reference": {"file": rin[0].display().to_string(), "skeleton": rc.target.cond.name},
            "target": {"file": req.target.0[0].display().to_string(), "skeleton": tgt.target.cond.name},
            "t": req.opts.t, "layer": req.opts.layer, "seed": req.opts.seed,
            "matches": m,
        });
        let p = req.out.join(name);
        crate::io::write_atomic(&p, serde_json::to_string_pretty(&json).expect("json").as_bytes())?;
        files.push(p);
        if req.preview && req.correspond.unwrap_or(Correspond::Joints) == Correspond::Joints {
            let ro = &rc.target.cond;
            let chain = crate::render::chain_colours(&ro.parents);
            let mut rclip = crate::render::StickClip::from_features(&rc.motion, &ro.parents, rc.target.fps)?;
            rclip.bone_colour = chain.clone();
            let mut tclip = crate::render::StickClip::from_features(&tgt.motion, &tgt.target.cond.parents, tgt.target.fps)?;
            tclip.bone_colour = m.iter().map(|x| chain[x.reference]).collect();
            let opts = crate::render::RenderOptions::default();
            for (clip, p) in [(&rclip, req.out.join("reference.gif")), (&tclip, req.out.join("target_by_reference_chain.gif"))] {
                crate::render::write_gif(clip, &opts, &p)?;
                files.push(p);
            }
        }
        matches = m;
        reference_name = Some(rc.target.cond.name.clone());
    } else if req.correspond.is_some() {
        return Err(Error::invalid("--correspond needs --ref (the reference clip)"));
    }
    Ok(DiftReport { files, matches, target_name: tgt.target.cond.name.clone(), reference_name, warnings })
}
