//! Inference: what every command that runs a trained model shares — finding and loading a checkpoint
//! ([`model_dir`], [`Checkpoint`]), turning a skeleton named on the command line into model inputs (a trained
//! skeleton by name, or any BVH / glTF rig processed on the fly: [`SkeletonSpec`], [`resolve_skeleton`],
//! [`Target`]), loading clips ([`load_clip`]), normalisation with a skeleton's statistics ([`normalise`],
//! [`denormalise`]) and the model conditions ([`skeleton_inputs`], [`conditions`]). `sample`, `dift`,
//! `segment` and `inpaint` build on it.
//!
//! Statistics for an unseen rig: from its own motion when the BVH has some; otherwise (a rest pose only,
//! or a motion with zero variance — which would only ever give a static pose, the reference's issue #12) a
//! documented prior: mean = the rest pose's features, std = the checkpoint's per-group std averaged over the
//! training skeletons; or `--stats-from SKELETON` (copied per joint when the joint counts match, else its
//! per-group stds).

use crate::dataset::{PreprocessOptions, SkeletonCond};
use crate::error::{Error, Result};
use crate::model::fast::FastModel;
use crate::model::{AnyTop, Conditions, Denoiser, Engine, Inference, WeightSet};
use crate::text::name_embeddings;
use crate::train::RunConfig;
use candle_core::{Device, Tensor};
use ndarray::{Array2, Array3};
use std::path::{Path, PathBuf};

/// The model to use: the given run directory (the binary's `--model`, or its `$ANYTOP_MODEL`), else
/// `models/default` in the working directory, else the shipped `models/default` of the source tree this binary
/// was built from.
pub fn model_dir(given: Option<PathBuf>) -> Result<PathBuf> {
    if let Some(p) = given {
        return Ok(p);
    }
    let candidates = [PathBuf::from("models/default"), Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default")];
    candidates
        .iter()
        .find(|p| p.join("config.json").exists())
        .cloned()
        .ok_or_else(|| Error::invalid("no --model given and no default model found (models/default, or set ANYTOP_MODEL)"))
}

/// A loaded checkpoint.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub config: RunConfig,
    pub model: Denoiser,
    /// The weights file loaded (`ema.safetensors` or `model.safetensors`).
    pub weights: PathBuf,
}

impl Checkpoint {
    /// Load for inference on the default engine (the fast path on the CPU).
    pub fn load(dir: &Path, device: &Device) -> Result<Checkpoint> {
        Self::load_with(dir, device, Engine::Fast)
    }

    /// Load for inference (by default the averaged weights, on the fast path on the CPU). On the candle
    /// engine the weights are plain tensors (not variables), so no autograd graph is built and every
    /// intermediate is freed as soon as it is used.
    pub fn load_with(dir: &Path, device: &Device, inference: impl Into<Inference>) -> Result<Checkpoint> {
        let inference = inference.into();
        let config = RunConfig::read(dir)?;
        let raw = dir.join("model.safetensors");
        if !raw.exists() {
            return Err(Error::file(&raw, "missing: not a training run directory (anytop train --out ...)"));
        }
        let ema = dir.join(crate::train::EMA_FILE);
        let weights = if inference.weights == WeightSet::Ema && ema.exists() { ema } else { raw };
        let model = match Engine::for_device(inference.engine, device) {
            Engine::Fast => Denoiser::Fast(FastModel::load(&config.model, &weights).map_err(|e| sizes_from_config(e, &weights, dir))?),
            Engine::Candle => {
                // validate the file first: a truncated or foreign file gets a clear error, not a panic
                let t = candle_core::safetensors::load(&weights, &Device::Cpu).map_err(|e| Error::codec(&weights, "corrupted checkpoint", e))?;
                crate::io::check_finite_tensors(&weights, t.iter().map(|(k, v)| (k.as_str(), v)))?;
                let vb = unsafe { candle_nn::VarBuilder::from_mmaped_safetensors(std::slice::from_ref(&weights), candle_core::DType::F32, device) }
                    .map_err(|e| Error::codec(&weights, "cannot read weights", e))?;
                Denoiser::Candle(
                    AnyTop::new(&config.model, vb).map_err(|e| Error::codec(&weights, format!("weights do not fit the model in {}", dir.join("config.json").display()), e))?,
                )
            }
        };
        Ok(Checkpoint { dir: dir.to_path_buf(), config, model, weights })
    }

    /// Conditions and name embeddings of a skeleton the checkpoint knows.
    pub fn skeleton(&self, name: &str) -> Result<(SkeletonCond, Array2<f32>)> {
        let dir = self.dir.join("skeletons").join(name);
        let cond = SkeletonCond::read(&dir)?;
        let p = dir.join("name_embeddings.npy");
        let e = crate::io::read_npy_f32(&p)?;
        crate::io::check_shape(&p, e.shape(), &[Some(cond.num_joints()), Some(self.config.text_encoder.dim())], "name embeddings")?;
        crate::io::check_finite(&p, e.as_slice().unwrap_or(&[]))?;
        Ok((cond, e.into_dimensionality().expect("checked")))
    }
}

/// A weights file that does not fit the model: say where the model's sizes come from.
fn sizes_from_config(e: Error, weights: &Path, dir: &Path) -> Error {
    match e {
        Error::File { path, msg } if path == weights => {
            let prefix = format!("{}: ", weights.display());
            let msg = msg.strip_prefix(&prefix).unwrap_or(&msg);
            Error::file(path, format!("{msg} (the model's sizes are those of {})", dir.join("config.json").display()))
        }
        e => e,
    }
}

/// The rest pose of a rig given as BVH files: its file, whether it is that file's bind pose (else its first
/// frame), and the placement of the processed rig (scale, ground, root).
#[derive(Clone, Debug)]
pub struct RigOrigin {
    pub rest_file: PathBuf,
    pub bind_rest: bool,
    pub placement: crate::motion::Placement,
}

/// A skeleton ready for generation.
pub struct Target {
    pub cond: SkeletonCond,
    pub names: Array2<f32>,
    /// How its statistics were obtained.
    pub stats_source: String,
    /// Frame rate of the output (the skeleton's training data, or the given BVH's).
    pub fps: f64,
    pub warnings: Vec<String>,
    /// For a rig given as BVH files: where its rest pose came from (to write clips on the original rig, and to
    /// give its other clips the same rest pose).
    pub origin: Option<RigOrigin>,
    /// For a rig given as a glTF / GLB file: the file and its joints (to write `<stem>_animated.glb`).
    pub gltf: Option<std::sync::Arc<crate::import::export::GltfRig>>,
}

fn prior_std(nj: usize, p: &[f32; 6]) -> Array2<f32> {
    let mut s = Array2::ones((nj, crate::motion::FEATURE_LEN));
    for j in 0..nj {
        let off = if j == 0 { 0 } else { 3 };
        for (g, (a, b)) in [(0usize, 3usize), (3, 9), (9, 12)].iter().enumerate() {
            for c in *a..*b {
                s[[j, c]] = p[off + g].max(1e-4);
            }
        }
    }
    s
}

/// How a skeleton is named on the command line of `sample`, `dift`, `segment` and `inpaint`.
#[derive(Clone, Debug, Default)]
pub struct SkeletonSpec {
    /// A skeleton name (known to the checkpoint, or to `data`), a BVH file of the rig, or a folder of its BVH
    /// clips (statistics from all of them).
    pub skeleton: String,
    /// A processed dataset to look skeleton names up in (e.g. a rig held out of training).
    pub data: Option<PathBuf>,
    pub stats_from: Option<String>,
    pub face_joints: Option<[String; 4]>,
    /// Rest-pose BVH when `skeleton` is a BVH (default: the BVH's own first frame / the preprocess rules).
    pub rest_pose: Option<PathBuf>,
}

/// Resolve a skeleton; for a BVH also return its motion's features (de-normalised, `(F, J, 13)` per clip).
pub fn resolve_skeleton(ck: &Checkpoint, spec: &SkeletonSpec) -> Result<(Target, Vec<Array3<f32>>)> {
    let path = Path::new(&spec.skeleton);
    let in_data = spec.data.as_ref().filter(|d| d.join("skeletons").join(&spec.skeleton).join("parents.npy").exists());
    let mut clips = Vec::new();
    // frames of the one clip a rig was given as (a BVH file, a glTF with one animation: its statistics come
    // from that clip alone)
    let mut one_clip = None;
    let mut origin = None;
    let mut gltf = None;
    // the frame rate of a rig's own motion before it was resampled to the model's
    let mut source_fps = None;
    let from_run = ck.config.skeletons.iter().any(|s| s == &spec.skeleton);
    let (mut cond, names, mut source, mut warnings, fps) = if from_run {
        let (c, n) = ck.skeleton(&spec.skeleton)?;
        let fps = ck.config.skeleton_fps.get(&spec.skeleton).copied().unwrap_or(ck.config.fps);
        (c, n, "training data".to_string(), vec![], fps)
    } else if let Some(data) = in_data {
        let c = SkeletonCond::read(&data.join("skeletons").join(&spec.skeleton))?;
        let manifest = crate::dataset::Manifest::read(data)?;
        let fps = manifest.skeletons.iter().find(|s| s.name == spec.skeleton).map(|s| s.fps).unwrap_or(ck.config.fps);
        let n = name_embeddings(&c.joint_names, &ck.config.text_encoder)?;
        (c, n, format!("dataset {}", data.display()), vec![], fps)
    } else if path.exists() && !path.is_dir() && is_gltf(path) {
        let (p, rig) = process_gltf(path, spec, ck.config.model.d_max, ck.config.fps)?;
        let names = name_embeddings(&p.cond.joint_names, &ck.config.text_encoder)?;
        gltf = Some(std::sync::Arc::new(rig));
        clips = p.clips;
        let frames = p.entry.clips.iter().map(|c| c.frames).sum::<usize>();
        // a file with one animation is one clip of the rig, as a BVH file is
        one_clip = (p.entry.clips.len() == 1).then_some(frames);
        let source = match p.entry.clips.len() {
            1 => format!("its own motion ({frames} frames of its one animation)"),
            n => format!("its own motion ({frames} frames of {n} animations)"),
        };
        source_fps = Some(p.entry.source_fps);
        (p.cond, names, source, p.warnings, p.entry.fps)
    } else if path.exists() {
        // one BVH clip of the rig (resting in its bind pose), or a folder of its BVH clips (the preprocess
        // rules: a `tpos` file, an idle clip, else the first clip's first frame), with their statistics
        let (name, files) = bvh_rig_files(path)?;
        let mut po = PreprocessOptions::new(vec![], PathBuf::new());
        po.d_max = ck.config.model.d_max;
        po.fps = Some(ck.config.fps);
        po.face_joints = spec.face_joints.clone();
        po.rest_pose = spec.rest_pose.clone();
        po.bind_rest = spec.rest_pose.is_none() && !path.is_dir();
        po.allow_no_motion = true;
        let p = crate::dataset::preprocess::process_files(&name, &files, &po)?;
        let names = name_embeddings(&p.cond.joint_names, &ck.config.text_encoder)?;
        let fps = p.entry.fps;
        source_fps = Some(p.entry.source_fps);
        clips = p.clips;
        let placement = crate::motion::Placement { root_xz: p.entry.root_xz, scale: p.entry.scale, ground_height: p.entry.ground_height };
        origin = Some(RigOrigin { rest_file: PathBuf::from(&p.entry.rest_pose), bind_rest: p.entry.rest_pose_rule == crate::dataset::preprocess::BIND_POSE_RULE, placement });
        let frames = p.entry.clips.iter().map(|c| c.frames).sum::<usize>();
        let source = match path.is_dir() {
            true => format!("its own motion ({frames} frames of {} clips in {})", p.entry.clips.len(), path.display()),
            false => format!("its own motion ({frames} frames)"),
        };
        one_clip = (!path.is_dir()).then_some(frames);
        (p.cond, names, source, p.warnings, fps)
    } else {
        return Err(Error::invalid(format!(
            "--skeleton '{}' is neither a skeleton of this checkpoint ({}){} nor an existing BVH / glTF file",
            spec.skeleton,
            ck.config.skeletons.join(", "),
            spec.data.as_ref().map(|d| format!(", nor of the dataset {}", d.display())).unwrap_or_default()
        )));
    };
    if !from_run {
        // the rig's own statistics, in the units the model was trained with (a run's skeletons are stored so)
        ck.config.train.root_std.apply(&mut cond.std);
    }
    // a rig given as its rest pose alone has nothing resampled
    if let Some(w) = source_fps.filter(|_| clips.iter().any(|c| c.dim().0 >= 2)).and_then(|src| resampling_warning(&spec.skeleton, src, fps)) {
        warnings.push(w);
    }
    let nj = cond.num_joints();
    let static_stats = cond.std.iter().take(nj * crate::motion::FEATURE_LEN).enumerate().filter(|(i, _)| i % crate::motion::FEATURE_LEN != 12).all(|(_, &s)| s < 1e-6);
    if let Some(other) = &spec.stats_from {
        let (oc, _) = ck.skeleton(other)?;
        if oc.num_joints() == nj {
            cond.mean = oc.mean.clone();
            cond.std = oc.std.clone();
            source = format!("copied from {other}");
        } else {
            let p = [0usize, 3, 9].iter().map(|&c| oc.std[[0, c]]).chain([0usize, 3, 9].iter().map(|&c| oc.std[[1.min(oc.num_joints() - 1), c]])).collect::<Vec<_>>();
            cond.std = prior_std(nj, &[p[0], p[1], p[2], p[3], p[4], p[5]]);
            cond.mean = cond.tpos_first_frame.clone();
            source = format!("per-group std of {other}, rest-pose mean");
        }
    } else if static_stats {
        cond.std = prior_std(nj, &ck.config.prior_std);
        cond.mean = cond.tpos_first_frame.clone();
        for j in 0..nj {
            for c in 9..crate::motion::FEATURE_LEN {
                cond.mean[[j, c]] = 0.0;
            }
        }
        source = "prior (rest-pose mean, training per-group std): the BVH has no motion".into();
        if let Some(b) = borrowed_statistics(ck, &cond, false)? {
            (cond.mean, cond.std, source) = (b.mean, b.std, format!("{} (the BVH has no motion; its other joints: the prior)", b.source));
        }
    } else if one_clip.is_some() {
        match borrowed_statistics(ck, &cond, true)? {
            Some(b) => (cond.mean, cond.std, source) = (b.mean, b.std, b.source),
            None => warnings.push(one_clip_statistics_hint(&cond.name, one_clip.unwrap_or(0))),
        }
    }
    Ok((Target { cond, names, stats_source: source, warnings, fps, origin, gltf }, clips))
}

/// Statistics borrowed from a training rig of the same kind, for a rig given without its clips' (one clip,
/// or a rest pose alone): see [`borrowed_statistics`].
struct Borrowed {
    mean: Array2<f32>,
    std: Array2<f32>,
    source: String,
}

/// Fewest of a rig's joints that must share their names with a training rig for its statistics to be borrowed.
pub const BORROW_MIN_MATCHED: f64 = 0.75;
/// Largest mean distance between the matched joints' rest positions, in heights of the rig, for the borrowing.
pub const BORROW_MAX_SHAPE: f64 = 0.15;

/// Names compared without case and separators (`Ear1.L` = `ear1_l`).
fn name_key(n: &str) -> String {
    n.chars().filter(|c| c.is_alphanumeric()).flat_map(char::to_lowercase).collect()
}

/// A training rig like a given one: its conditions, the `(joint, its namesake)` pairs, and the mean distance of
/// their rest positions in heights of the given rig.
struct Namesake {
    shape: f64,
    cond: SkeletonCond,
    matched: Vec<(usize, usize)>,
}

/// The training rig that shares at least [`BORROW_MIN_MATCHED`] of `cond`'s joint names, its root's among
/// them, with the nearest rest pose on those joints, if that is within [`BORROW_MAX_SHAPE`].
fn nearest_namesake(ck: &Checkpoint, cond: &SkeletonCond) -> Result<Option<Namesake>> {
    let nj = cond.num_joints();
    let keys: Vec<String> = cond.joint_names.iter().map(|n| name_key(n)).collect();
    let height = crate::motion::rest_pose_height(cond.tpos_first_frame.view());
    if height.is_nan() || height <= 0.0 {
        return Ok(None);
    }
    let mut best: Option<Namesake> = None;
    for name in &ck.config.skeletons {
        // the conditions alone (the name embeddings are not needed)
        let other = SkeletonCond::read(&ck.dir.join("skeletons").join(name))?;
        let index: std::collections::HashMap<String, usize> = other.joint_names.iter().enumerate().map(|(i, n)| (name_key(n), i)).collect();
        let matched: Vec<(usize, usize)> = keys.iter().enumerate().filter_map(|(j, k)| index.get(k).map(|&o| (j, o))).collect();
        if (matched.len() as f64) < BORROW_MIN_MATCHED * nj as f64 || !matched.contains(&(0, 0)) {
            continue;
        }
        let apart = |&(j, o): &(usize, usize)| (0..3).map(|c| (cond.tpos_first_frame[[j, c]] - other.tpos_first_frame[[o, c]]).powi(2)).sum::<f32>().sqrt() as f64;
        let shape = matched.iter().map(apart).sum::<f64>() / (matched.len() as f64 * height);
        if shape <= BORROW_MAX_SHAPE && best.as_ref().is_none_or(|b| shape < b.shape) {
            best = Some(Namesake { shape, cond: other, matched });
        }
    }
    Ok(best)
}

/// The model reads its output in the units of a rig's statistics over all of its clips; one clip (a walk)
/// has about half their spread and a shifted mean, and a rest pose none. Where a training rig shares most of
/// the joint names ([`BORROW_MIN_MATCHED`]) and its rest pose is close on those joints
/// ([`BORROW_MAX_SHAPE`]: the mean distance of the matched joints' root-relative rest positions over the
/// rig's height), its statistics stand in: the nearest such rig's, joint by joint (in the run's units, as
/// both are here); joints without a namesake keep their own mean and std, the std scaled (`scale_rest`) by
/// the median ratio of borrowed to own std of the matched joints, per channel group. None where no rig
/// qualifies. Measured on the held-out Quaternius fox and wolf (`models/default/MODEL_CARD.md`).
fn borrowed_statistics(ck: &Checkpoint, cond: &SkeletonCond, scale_rest: bool) -> Result<Option<Borrowed>> {
    let nj = cond.num_joints();
    let Some(Namesake { shape, cond: other, matched }) = nearest_namesake(ck, cond)? else { return Ok(None) };
    let (mut mean, mut std) = (cond.mean.clone(), cond.std.clone());
    let fl = crate::motion::FEATURE_LEN;
    // per channel group (positions, rotations, velocities, contact): the borrowed spread over the own one
    let groups: [std::ops::Range<usize>; 4] = [0..3, 3..9, 9..12, 12..13];
    let ratios: Vec<f32> = groups
        .iter()
        .map(|g| {
            let mut r: Vec<f32> = matched
                .iter()
                .flat_map(|&(j, o)| g.clone().map(move |c| (j, o, c)))
                .filter(|&(j, _, c)| j > 0 && cond.std[[j, c]] > 1e-6)
                .map(|(j, o, c)| other.std[[o, c]] / cond.std[[j, c]])
                .collect();
            r.sort_by(f32::total_cmp);
            r.get(r.len() / 2).copied().unwrap_or(1.0)
        })
        .collect();
    let mut is_matched = vec![false; nj];
    for &(j, o) in &matched {
        is_matched[j] = true;
        for c in 0..fl {
            mean[[j, c]] = other.mean[[o, c]];
            std[[j, c]] = other.std[[o, c]];
        }
    }
    for j in (0..nj).filter(|&j| scale_rest && !is_matched[j]) {
        for (g, r) in groups.iter().zip(&ratios) {
            for c in g.clone() {
                std[[j, c]] *= r;
            }
        }
    }
    let source = format!(
        "borrowed from {} (its statistics over all of its clips: {} of the rig's {nj} joint names match, their rest positions within {:.0} % of its height on average)",
        other.name,
        matched.len(),
        100.0 * shape
    );
    Ok(Some(Borrowed { mean, std, source }))
}

/// Why a rig given as one clip samples worse than the same rig given as the folder of its clips: the model
/// reads its output in the units of a rig's statistics over all of its training clips, and one clip (a walk)
/// has about half their spread and a shifted mean (`models/default/MODEL_CARD.md`, *Known limits*).
fn one_clip_statistics_hint(name: &str, frames: usize) -> String {
    format!(
        "{name}: normalisation statistics from this one clip ({frames} frames); models are trained with each rig's statistics over all of its \
         clips, so give the folder of the rig's BVH clips (or a glTF / GLB with its animations) when there are several (how much it matters: \
         models/default/MODEL_CARD.md, Known limits)"
    )
}

/// The name and BVH files of a rig given as one BVH file (`<rig>__<clip>.bvh` names it `<rig>`) or as a folder
/// of its clips.
fn bvh_rig_files(path: &Path) -> Result<(String, Vec<PathBuf>)> {
    if !path.is_dir() {
        if !is_bvh_text(path) {
            return Err(Error::file(path, "--skeleton is neither a BVH file (no HIERARCHY) nor a .glb / .gltf file"));
        }
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or("skeleton".into());
        let name = name.split("__").next().unwrap_or(&name).to_string();
        return Ok((name, vec![path.to_path_buf()]));
    }
    let mut files: Vec<PathBuf> = std::fs::read_dir(path)
        .map_err(|e| Error::io(path, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e.eq_ignore_ascii_case("bvh")))
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(Error::file(path, "--skeleton is a folder without BVH files (give the rig's clips, or one BVH / glTF file)"));
    }
    Ok((folder_rig_name(path, &files), files))
}

/// The name of a rig given as a folder of clips: the `<rig>__` prefix its files share, else the folder's name.
fn folder_rig_name(dir: &Path, files: &[PathBuf]) -> String {
    let prefix = |f: &PathBuf| f.file_stem().map(|s| s.to_string_lossy().into_owned()).and_then(|s| s.split_once("__").map(|(a, _)| a.to_string()));
    let first = prefix(&files[0]);
    match first {
        Some(p) if files.iter().all(|f| prefix(f).as_deref() == Some(p.as_str())) => p,
        _ => dir.canonicalize().ok().and_then(|d| d.file_name().map(|n| n.to_string_lossy().into_owned())).unwrap_or_else(|| "skeleton".into()),
    }
}

/// A `.glb` / `.gltf` file (by extension, or a binary glTF header).
pub fn is_gltf(path: &Path) -> bool {
    let ext = path.extension().map(|e| e.to_string_lossy().to_ascii_lowercase());
    if matches!(ext.as_deref(), Some("glb") | Some("gltf")) {
        return true;
    }
    let mut head = [0u8; 4];
    std::fs::File::open(path).and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head)).is_ok() && &head == b"glTF"
}

/// Whether a file starts like BVH text (after blanks, `HIERARCHY`); checked before parsing so that a binary
/// file gets a short error.
fn is_bvh_text(path: &Path) -> bool {
    let mut head = vec![0u8; 64];
    let Ok(n) = std::fs::File::open(path).and_then(|mut f| std::io::Read::read(&mut f, &mut head)) else { return true };
    let text = String::from_utf8_lossy(&head[..n]);
    let t = text.trim_start_matches('\u{feff}').trim_start();
    t.len() < 9 || t.as_bytes()[..9].eq_ignore_ascii_case(b"HIERARCHY")
}

/// Removes a temporary folder when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(what: &str) -> Result<TempDir> {
        static COUNTER: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
        let n = COUNTER.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.subsec_nanos()).unwrap_or(0);
        let dir = std::env::temp_dir().join(format!("anytop-{what}-{}-{n}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
        Ok(TempDir(dir))
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A glTF rig: imported (`anytop import`'s defaults), its clips processed as the BVH files `import` writes
/// would be, and the file's joints kept for writing clips back into it.
fn process_gltf(path: &Path, spec: &SkeletonSpec, d_max: usize, fps: f64) -> Result<(crate::dataset::preprocess::Processed, crate::import::export::GltfRig)> {
    // keyframes sampled at the model's frame rate directly (not at the file's, then resampled)
    let im = crate::import::import_gltf(path, &crate::import::ImportOptions { fps: Some(fps), ..Default::default() })?;
    let name = im.name.split("__").next().unwrap_or(&im.name).to_string();
    let tmp = TempDir::new("gltf")?;
    let mut files = Vec::new();
    for (k, (clip, bvh)) in im.clips.iter().enumerate() {
        let safe: String = clip.chars().map(|c| if c.is_alphanumeric() || c == '_' || c == '-' { c } else { '_' }).collect();
        let f = tmp.0.join(format!("{name}__{safe}.bvh"));
        // two clips with the same cleaned name: keep both
        let f = if files.contains(&f) { tmp.0.join(format!("{name}__{safe}_{k}.bvh")) } else { f };
        crate::bvh::write_bvh(bvh, &f)?;
        files.push(f);
    }
    let mut po = PreprocessOptions::new(vec![], PathBuf::new());
    po.d_max = d_max;
    po.fps = Some(fps);
    po.face_joints = spec.face_joints.clone();
    po.rest_pose = spec.rest_pose.clone();
    // one animation rests in the file's bind pose, as one BVH clip does
    po.bind_rest = spec.rest_pose.is_none() && im.clips.len() == 1;
    po.allow_no_motion = true;
    // messages name the user's file and clip, not the temporary BVH
    let described: Vec<(String, String)> = files.iter().zip(&im.clips).map(|(f, (clip, _))| (f.display().to_string(), format!("{} (clip '{clip}')", path.display()))).collect();
    let in_tmp = |s: &str| described.iter().fold(s.to_string(), |s, (f, d)| s.replace(f, d));
    let mut p = crate::dataset::preprocess::process_files(&name, &files, &po).map_err(|e| Error::invalid(in_tmp(&e.to_string())))?;
    p.warnings = p.warnings.iter().map(|w| in_tmp(w)).collect();
    p.warnings.extend(im.warnings.iter().map(|w| format!("{}: {w}", path.display())));
    let rest = crate::bvh::read_bvh(&p.entry.rest_pose)?;
    let placement = crate::motion::Placement { root_xz: p.entry.root_xz, scale: p.entry.scale, ground_height: p.entry.ground_height };
    let bind_rest = p.entry.rest_pose_rule == crate::dataset::preprocess::BIND_POSE_RULE;
    let rig = crate::import::export::GltfRig::new(path, &im.rig, rest, &p.cond.joint_names, &p.cond.face_joints, placement, bind_rest)?;
    p.entry.rest_pose = in_tmp(&p.entry.rest_pose);
    for c in p.entry.clips.iter_mut() {
        c.source = in_tmp(&c.source);
    }
    Ok((p, rig))
}

/// A motion given to `dift`, `segment` or `inpaint`: de-normalised features and the skeleton they belong to.
pub struct ClipInput {
    pub target: Target,
    /// `(F, J, 13)` de-normalised features (the `.npy` layout of datasets and `sample`).
    pub motion: Array3<f32>,
    /// Where each input file starts in `motion` (several inputs are concatenated in time).
    pub starts: Vec<usize>,
}

/// The skeleton an `.npy` clip belongs to when none is given: the dataset manifest that lists it, else the
/// longest checkpoint skeleton name that prefixes its file name followed by `_`.
fn infer_skeleton(ck: &Checkpoint, file: &Path, data: Option<&Path>) -> Option<String> {
    let fname = file.file_name()?.to_string_lossy().into_owned();
    if let Some(d) = data {
        if let Ok(m) = crate::dataset::Manifest::read(d) {
            if let Some(s) = m.skeletons.iter().find(|s| s.clips.iter().any(|c| c.file.ends_with(&fname))) {
                return Some(s.name.clone());
            }
            if let Some(s) = m.skeletons.iter().filter(|s| fname.starts_with(&format!("{}_", s.name))).max_by_key(|s| s.name.len()) {
                return Some(s.name.clone());
            }
        }
    }
    ck.config.skeletons.iter().filter(|s| fname.starts_with(&format!("{s}_"))).max_by_key(|s| s.len()).cloned()
}

/// The warning for motion read at another frame rate than its file's, None when the two agree.
fn resampling_warning(file: &str, source_fps: f64, fps: f64) -> Option<String> {
    ((source_fps - fps).abs() > 1e-3 * fps).then(|| {
        format!("{file}: its motion is at {source_fps:.3} fps, resampled to the model's {fps:.3} (the model moves at the frame rate it was trained at; outputs are written at {fps:.3} fps)")
    })
}

/// Load one or more clips of one skeleton (`.npy` features or BVH files), concatenated in time.
/// `spec.skeleton` may be empty: BVH inputs are then their own rig, `.npy` inputs are looked up by name.
pub fn load_clip(ck: &Checkpoint, inputs: &[PathBuf], spec: &SkeletonSpec) -> Result<ClipInput> {
    let first = inputs.first().ok_or_else(|| Error::invalid("no input clip given"))?;
    let is_bvh = |p: &Path| p.extension().map(|e| e.eq_ignore_ascii_case("bvh")).unwrap_or(false);
    let mut spec = spec.clone();
    if spec.skeleton.is_empty() {
        spec.skeleton = if is_bvh(first) || is_gltf(first) {
            first.to_string_lossy().into_owned()
        } else {
            infer_skeleton(ck, first, spec.data.as_deref()).ok_or_else(|| {
                Error::file(first, "cannot tell which skeleton this .npy belongs to: pass --skeleton NAME|rig.bvh (and --data DATASET for a rig the model was not trained on)")
            })?
        };
    }
    let (mut target, own) = resolve_skeleton(ck, &spec)?;
    let nj = target.cond.num_joints();
    // a glTF rig's BVH clips are relative to its rest pose (the imported rest clip)
    let gltf_rest = match &target.gltf {
        Some(g) if spec.rest_pose.is_none() && inputs.iter().any(|p| is_bvh(p)) => {
            let tmp = TempDir::new("rest")?;
            let f = tmp.0.join(format!("{}__rest.bvh", target.cond.name));
            crate::bvh::write_bvh(&g.rig.bvh, &f)?;
            Some((tmp, f))
        }
        _ => None,
    };
    let mut parts = Vec::new();
    for (k, p) in inputs.iter().enumerate() {
        if !p.exists() {
            return Err(Error::file(p, "no such file"));
        }
        let own_clips = k == 0 && Path::new(&spec.skeleton) == p.as_path() && !own.is_empty();
        let clip = if is_gltf(p) && !is_bvh(p) {
            if !own_clips {
                return Err(Error::file(p, "a glTF input must be the rig itself (its own clips, concatenated): pass the other clips as BVH (anytop import) or .npy"));
            }
            own.iter().cloned().reduce(|a, b| ndarray::concatenate![ndarray::Axis(0), a, b]).expect("non-empty")
        } else if is_bvh(p) {
            if own_clips {
                own.iter().cloned().reduce(|a, b| ndarray::concatenate![ndarray::Axis(0), a, b]).expect("non-empty")
            } else {
                let mut po = PreprocessOptions::new(vec![], PathBuf::new());
                po.d_max = ck.config.model.d_max;
                // at the frame rate of the rig's motion the model makes (resolve_skeleton's)
                po.fps = Some(target.fps);
                po.face_joints = spec.face_joints.clone();
                // the rest pose the target was built with
                (po.rest_pose, po.bind_rest) = match (&spec.rest_pose, &gltf_rest, &target.origin) {
                    (Some(r), _, _) => (Some(r.clone()), false),
                    (None, Some((_, f)), _) => (Some(f.clone()), false),
                    (None, None, Some(o)) => (Some(o.rest_file.clone()), o.bind_rest),
                    (None, None, None) => (None, false),
                };
                let pr = crate::dataset::preprocess::process_files(&target.cond.name, std::slice::from_ref(p), &po)?;
                if let Some(w) = resampling_warning(&p.display().to_string(), pr.entry.source_fps, target.fps) {
                    target.warnings.push(w);
                }
                pr.clips.into_iter().reduce(|a, b| ndarray::concatenate![ndarray::Axis(0), a, b]).ok_or_else(|| Error::file(p, "no motion frames"))?
            }
        } else {
            let a = crate::io::read_npy_f32(p)?;
            crate::io::check_shape(p, a.shape(), &[None, Some(nj), Some(crate::motion::FEATURE_LEN)], &format!("motion of '{}' ({} joints)", target.cond.name, nj))?;
            crate::io::check_finite(p, a.as_slice().unwrap_or(&[]))?;
            a.into_dimensionality().expect("checked")
        };
        if clip.shape()[1] != nj {
            return Err(Error::file(p, format!("has {} joints, the skeleton '{}' has {}", clip.shape()[1], target.cond.name, nj)));
        }
        if clip.shape()[0] == 0 {
            return Err(Error::file(p, "zero frames"));
        }
        parts.push(clip);
    }
    let mut starts = Vec::new();
    let mut n = 0;
    for p in &parts {
        starts.push(n);
        n += p.shape()[0];
    }
    let views: Vec<_> = parts.iter().map(|p| p.view()).collect();
    let motion = ndarray::concatenate(ndarray::Axis(0), &views).expect("same joints");
    Ok(ClipInput { target, motion, starts })
}

/// A `(F, J, 13)` clip normalised with the skeleton's statistics ([`crate::motion::normalise_value`]).
pub fn normalise(cond: &SkeletonCond, motion: &Array3<f32>) -> Array3<f32> {
    let mut out = motion.clone();
    for mut frame in out.outer_iter_mut() {
        ndarray::Zip::from(&mut frame).and(&cond.mean).and(&cond.std).for_each(|v, &m, &s| *v = crate::motion::normalise_value(*v, m, s));
    }
    out
}

/// Inverse of [`normalise`].
pub fn denormalise(cond: &SkeletonCond, motion: &Array3<f32>) -> Array3<f32> {
    let mut out = motion.clone();
    for mut frame in out.outer_iter_mut() {
        ndarray::Zip::from(&mut frame).and(&cond.mean).and(&cond.std).for_each(|v, &m, &s| *v = crate::motion::denormalise_value(*v, m, s));
    }
    out
}

/// One skeleton's model inputs: normalised rest pose `(J, 13)`, name embeddings `(J, E)`, graph distances
/// and relations `(J, J)`.
pub struct SkeletonInputs {
    pub tpos: Vec<f32>,
    pub names: Vec<f32>,
    pub dist: Vec<u32>,
    pub rel: Vec<u32>,
}

pub fn skeleton_inputs(ck: &Checkpoint, target: &Target) -> SkeletonInputs {
    let c = &target.cond;
    let mut tpos = c.tpos_first_frame.clone();
    ndarray::Zip::from(&mut tpos).and(&c.mean).and(&c.std).for_each(|v, &m, &s| *v = crate::motion::normalise_value(*v, m, s));
    // the skeleton's stored topology (from its dataset, or computed when the rig was processed), distances
    // clipped at the model's d_max
    let d_max = ck.config.model.d_max as u32;
    SkeletonInputs {
        tpos: tpos.iter().copied().collect(),
        names: target.names.iter().copied().collect(),
        dist: c.graph_distances.iter().map(|&d| (d as u32).min(d_max)).collect(),
        rel: c.joint_relations.iter().map(|&d| d as u32).collect(),
    }
}

/// The model conditions of `num` copies of one skeleton, `frames` frames each.
pub fn conditions(ck: &Checkpoint, target: &Target, num: usize, frames: usize, device: &Device) -> Result<Conditions> {
    let ce = |e: candle_core::Error| Error::compute("building the model conditions failed", e);
    let nj = target.cond.num_joints();
    let si = skeleton_inputs(ck, target);
    let rep = |v: &[f32], w: usize| -> Result<Tensor> {
        let all: Vec<f32> = (0..num).flat_map(|_| v.iter().copied()).collect();
        Tensor::from_vec(all, (num, nj, w), device).map_err(ce)
    };
    let pairs = |v: &[u32]| -> Result<Tensor> {
        let all: Vec<u32> = (0..num).flat_map(|_| v.iter().copied()).collect();
        Tensor::from_vec(all, (num, nj, nj), device).map_err(ce)
    };
    Ok(Conditions {
        tpos: rep(&si.tpos, crate::motion::FEATURE_LEN)?,
        names: rep(&si.names, target.names.ncols())?,
        graph_dist: pairs(&si.dist)?,
        relations: pairs(&si.rel)?,
        n_joints: vec![nj; num],
        lengths: vec![frames; num],
        crop_start: vec![0; num],
        x_self: None,
    })
}
