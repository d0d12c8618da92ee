//! `sample`: generate motion for a skeleton — one the model was trained on (by name) or any rig given as a
//! BVH. Ancestral DDPM over the checkpoint's 100 steps (or a respaced schedule with `--steps`), all samples
//! in one batch; writes de-normalised features (`.npy`, the format `eval` reads) and a BVH per sample with
//! the skeleton's joint names, hierarchy and rest offsets, at the dataset's frame rate.
//!
//! Statistics for an unseen rig: from its own motion when the BVH has some; otherwise (a rest pose only,
//! or a motion with zero variance — which would only ever give a static pose, the reference's issue #12) a
//! documented prior: mean = the rest pose's features, std = the checkpoint's per-group std averaged over the
//! training skeletons; or `--stats-from SKELETON` (copied per joint when the joint counts match, else its
//! per-group stds).

use crate::dataset::{PreprocessOptions, SkeletonCond};
use crate::diffusion::Diffusion;
use crate::error::{Error, Result};
use crate::model::fast::{self, FastModel};
use crate::model::{AnyTop, Conditions, Denoiser, Engine, Inference, WeightSet};
use crate::train::{name_embeddings, RunConfig};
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
    pub out: PathBuf,
    pub stats_from: Option<String>,
    pub face_joints: Option<[String; 4]>,
    /// Also write `<stem>.gif` stick-figure previews.
    pub preview: bool,
    /// Also write `<stem>_on_rig.bvh`: the clip on the original rig's header, units and facing (needs a BVH
    /// `skeleton`).
    pub original_units: bool,
    pub progress: bool,
    pub device: Device,
    /// The denoiser implementation and weights (the fast path on the CPU and the averaged weights unless
    /// asked otherwise).
    pub inference: crate::model::Inference,
    /// Pin the feet where the generated contact channel says they are planted ([`crate::motion::feet`])
    /// before writing.
    pub clean_feet: bool,
}

/// Longest clip `sample` generates, most samples per call, and most frames in one batch (`frames × num`).
pub const MAX_FRAMES: usize = 10_000;
pub const MAX_SAMPLES: usize = 1_000;
pub const MAX_BATCH_FRAMES: usize = 200_000;

impl SampleOptions {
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
        Ok(())
    }
}

/// The model to use: the given run directory, else `$ANYTOP_MODEL`, else `models/default` in the working
/// directory, else the shipped `models/default` of the source tree this binary was built from.
pub fn model_dir(given: Option<PathBuf>) -> Result<PathBuf> {
    if let Some(p) = given {
        return Ok(p);
    }
    if let Some(p) = std::env::var_os("ANYTOP_MODEL") {
        return Ok(PathBuf::from(p));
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
            Engine::Fast => {
                let fm = FastModel::load(&config.model, &weights).map_err(|e| sizes_from_config(e, &weights, dir))?;
                if let Some(i) = fm.params.iter().position(|v| !v.is_finite()) {
                    return Err(Error::file(&weights, format!("a non-finite weight ({}) at flat index {i}: corrupted checkpoint", fm.params[i])));
                }
                Denoiser::Fast(fm)
            }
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

/// A skeleton ready for generation.
pub struct Target {
    pub cond: SkeletonCond,
    pub names: Array2<f32>,
    /// How its statistics were obtained.
    pub stats_source: String,
    /// Frame rate of the output (the skeleton's training data, or the given BVH's).
    pub fps: f64,
    pub warnings: Vec<String>,
    /// For a rig given as a BVH: its rest-pose file and placement (to write clips on the original rig).
    pub origin: Option<(PathBuf, crate::motion::Placement)>,
    /// For a rig given as a glTF / GLB file: the file and its joints (to write `<stem>_animated.glb`).
    pub gltf: Option<std::sync::Arc<crate::import::export::GltfRig>>,
}

fn prior_std(nj: usize, p: &[f32; 6]) -> Array2<f32> {
    let mut s = Array2::ones((nj, 13));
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

/// Resolve `--skeleton`: a known name, or a BVH processed on the fly.
pub fn resolve_target(ck: &Checkpoint, opts: &SampleOptions) -> Result<Target> {
    let spec = SkeletonSpec { skeleton: opts.skeleton.clone(), stats_from: opts.stats_from.clone(), face_joints: opts.face_joints.clone(), ..Default::default() };
    Ok(resolve_skeleton(ck, &spec)?.0)
}

/// How a skeleton is named on the command line of `sample`, `dift`, `segment` and `inpaint`.
#[derive(Clone, Debug, Default)]
pub struct SkeletonSpec {
    /// A skeleton name (known to the checkpoint, or to `data`), or a BVH file of the rig.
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
    let mut origin = None;
    let mut gltf = None;
    let (mut cond, names, mut source, warnings, fps) = if ck.config.skeletons.iter().any(|s| s == &spec.skeleton) {
        let (c, n) = ck.skeleton(&spec.skeleton)?;
        let fps = ck.config.skeleton_fps.get(&spec.skeleton).copied().unwrap_or(ck.config.fps);
        (c, n, "training data".to_string(), vec![], fps)
    } else if let Some(data) = in_data {
        let c = SkeletonCond::read(&data.join("skeletons").join(&spec.skeleton))?;
        let manifest = crate::dataset::Manifest::read(data)?;
        let fps = manifest.skeletons.iter().find(|s| s.name == spec.skeleton).map(|s| s.fps).unwrap_or(ck.config.fps);
        let n = name_embeddings(&c, &ck.config.text_encoder)?;
        (c, n, format!("dataset {}", data.display()), vec![], fps)
    } else if path.exists() && !path.is_dir() && is_gltf(path) {
        let (p, rig) = process_gltf(path, spec)?;
        let names = name_embeddings(&p.cond, &ck.config.text_encoder)?;
        gltf = Some(std::sync::Arc::new(rig));
        clips = p.clips;
        let frames = p.entry.clips.iter().map(|c| c.frames).sum::<usize>();
        (p.cond, names, format!("its own motion ({frames} frames of {} clips)", p.entry.clips.len()), p.warnings, p.entry.fps)
    } else if path.exists() && !path.is_dir() {
        if !is_bvh_text(path) {
            return Err(Error::file(path, "--skeleton is neither a BVH file (no HIERARCHY) nor a .glb / .gltf file"));
        }
        let mut po = PreprocessOptions::new(vec![], PathBuf::new());
        po.face_joints = spec.face_joints.clone();
        po.rest_pose = spec.rest_pose.clone();
        po.allow_no_motion = true;
        let name = path.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or("skeleton".into());
        let name = name.split("__").next().unwrap_or(&name).to_string();
        let p = crate::dataset::preprocess::process_files(&name, &[path.to_path_buf()], &po)?;
        let names = name_embeddings(&p.cond, &ck.config.text_encoder)?;
        let fps = p.entry.fps;
        clips = p.clips;
        let placement = crate::motion::Placement { root_xz: p.entry.root_xz, scale: p.entry.scale, ground_height: p.entry.ground_height };
        origin = Some((PathBuf::from(&p.entry.rest_pose), placement));
        (p.cond, names, format!("its own motion ({} frames)", p.entry.clips.iter().map(|c| c.frames).sum::<usize>()), p.warnings, fps)
    } else {
        return Err(Error::invalid(format!(
            "--skeleton '{}' is neither a skeleton of this checkpoint ({}){} nor an existing BVH / glTF file",
            spec.skeleton,
            ck.config.skeletons.join(", "),
            spec.data.as_ref().map(|d| format!(", nor of the dataset {}", d.display())).unwrap_or_default()
        )));
    };
    let nj = cond.num_joints();
    let static_stats = cond.std.iter().take(nj * 13).enumerate().filter(|(i, _)| i % 13 != 12).all(|(_, &s)| s < 1e-6);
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
            for c in 9..13 {
                cond.mean[[j, c]] = 0.0;
            }
        }
        source = "prior (rest-pose mean, training per-group std): the BVH has no motion".into();
    }
    Ok((Target { cond, names, stats_source: source, warnings, fps, origin, gltf }, clips))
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
fn process_gltf(path: &Path, spec: &SkeletonSpec) -> Result<(crate::dataset::preprocess::Processed, crate::import::export::GltfRig)> {
    let im = crate::import::import_gltf(path, &crate::import::ImportOptions::default())?;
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
    po.face_joints = spec.face_joints.clone();
    po.rest_pose = spec.rest_pose.clone();
    po.allow_no_motion = true;
    // messages name the user's file and clip, not the temporary BVH
    let described: Vec<(String, String)> = files.iter().zip(&im.clips).map(|(f, (clip, _))| (f.display().to_string(), format!("{} (clip '{clip}')", path.display()))).collect();
    let in_tmp = |s: &str| described.iter().fold(s.to_string(), |s, (f, d)| s.replace(f, d));
    let mut p = crate::dataset::preprocess::process_files(&name, &files, &po).map_err(|e| Error::invalid(in_tmp(&e.to_string())))?;
    p.warnings = p.warnings.iter().map(|w| in_tmp(w)).collect();
    p.warnings.extend(im.warnings.iter().map(|w| format!("{}: {w}", path.display())));
    let rest = crate::bvh::read_bvh(&p.entry.rest_pose)?;
    let placement = crate::motion::Placement { root_xz: p.entry.root_xz, scale: p.entry.scale, ground_height: p.entry.ground_height };
    let rig = crate::import::export::GltfRig::new(path, &im.rig, rest, &p.cond.joint_names, &p.cond.face_joints, placement)?;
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
    let (target, own) = resolve_skeleton(ck, &spec)?;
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
                po.face_joints = spec.face_joints.clone();
                po.rest_pose = spec
                    .rest_pose
                    .clone()
                    .or_else(|| gltf_rest.as_ref().map(|(_, f)| f.clone()))
                    .or_else(|| is_bvh(Path::new(&spec.skeleton)).then(|| PathBuf::from(&spec.skeleton)));
                let pr = crate::dataset::preprocess::process_files(&target.cond.name, std::slice::from_ref(p), &po)?;
                pr.clips.into_iter().reduce(|a, b| ndarray::concatenate![ndarray::Axis(0), a, b]).ok_or_else(|| Error::file(p, "no motion frames"))?
            }
        } else {
            let a = crate::io::read_npy_f32(p)?;
            crate::io::check_shape(p, a.shape(), &[None, Some(nj), Some(13)], &format!("motion of '{}' ({} joints)", target.cond.name, nj))?;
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

/// `(x - mean) / (std + 1e-6)`, non-finite → 0 (the reference's dataset normalisation).
pub fn normalise(cond: &SkeletonCond, motion: &Array3<f32>) -> Array3<f32> {
    let mut out = motion.clone();
    for mut frame in out.outer_iter_mut() {
        frame.zip_mut_with(&cond.mean, |v, &m| *v -= m);
        frame.zip_mut_with(&cond.std, |v, &s| {
            *v /= s + 1e-6;
            if !v.is_finite() {
                *v = 0.0;
            }
        });
    }
    out
}

/// Inverse of [`normalise`].
pub fn denormalise(cond: &SkeletonCond, motion: &Array3<f32>) -> Array3<f32> {
    let mut out = motion.clone();
    for mut frame in out.outer_iter_mut() {
        frame.zip_mut_with(&cond.std, |v, &s| *v *= s + 1e-6);
        frame.zip_mut_with(&cond.mean, |v, &m| *v += m);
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
    let std1 = c.std.mapv(|s| s + 1e-6);
    let tpos = ((&c.tpos_first_frame - &c.mean) / &std1).mapv(|v| if v.is_finite() { v } else { 0.0 });
    let topo = crate::augment::topology(&c.parents, ck.config.model.d_max);
    SkeletonInputs {
        tpos: tpos.iter().copied().collect(),
        names: target.names.iter().copied().collect(),
        dist: topo.distances.iter().map(|&d| d as u32).collect(),
        rel: topo.relations.iter().map(|&d| d as u32).collect(),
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
        tpos: rep(&si.tpos, 13)?,
        names: rep(&si.names, target.names.ncols())?,
        graph_dist: pairs(&si.dist)?,
        relations: pairs(&si.rel)?,
        n_joints: vec![nj; num],
        lengths: vec![frames; num],
        crop_start: vec![0; num],
    })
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

/// Longest window one denoising pass generates (the reference's 120 frames); longer clips are built from
/// overlapping windows ([`generate_long`]).
pub const WINDOW_FRAMES: usize = 120;
/// Frames each window shares with the one before it.
pub const WINDOW_OVERLAP: usize = 30;
/// Of the overlap, the last frames over which the previous window's motion fades out (the rest is kept exactly).
pub const SEAM_BLEND: usize = 12;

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

/// Clips of any length: one window of at most [`WINDOW_FRAMES`] frames at a time, each new window inpainted
/// on its overlap with the previous one (kept exactly, then faded out over the last [`SEAM_BLEND`] frames
/// of the overlap), so memory stays that of one window whatever the length. The features are stitched
/// before positions are recovered, so the root trajectory (integrated from the root's velocity and
/// heading) runs on continuously across the seams.
#[allow(clippy::too_many_arguments)]
pub fn generate_long(ck: &Checkpoint, target: &Target, frames: usize, num: usize, seed: u64, steps: Option<usize>, progress: bool, device: &Device) -> Result<Vec<Array3<f32>>> {
    let spans = windows(frames);
    if spans.len() == 1 {
        return generate(ck, target, frames, num, seed, steps, progress, device);
    }
    let c = &target.cond;
    let nj = c.num_joints();
    let fl = crate::motion::FEATURE_LEN;
    let mut outs: Vec<Array3<f32>> = (0..num).map(|_| Array3::zeros((frames, nj, fl))).collect();
    let bar = if progress { indicatif::ProgressBar::new(spans.len() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("windows [{bar:30}] {pos}/{len} {elapsed} eta {eta}").unwrap().progress_chars("=> "));
    let mut prev_end = 0;
    for (k, &(start, end)) in spans.iter().enumerate() {
        let len = end - start;
        let wseed = if k == 0 { seed } else { crate::train::mix(seed, k as u64) };
        let clips = if k == 0 {
            generate(ck, target, len, num, wseed, steps, false, device)?
        } else {
            // each sample continues its own clip: one call per sample (the known motion differs)
            let overlap = prev_end - start;
            let fade = SEAM_BLEND.min(overlap);
            let mut blend = Array2::<f32>::zeros((len, nj));
            let mut keep = Array2::from_elem((len, nj), false);
            for f in 0..overlap {
                let w = if f + fade < overlap { 1.0 } else { (overlap - f) as f32 / (fade + 1) as f32 };
                blend.row_mut(f).fill(w);
                keep.row_mut(f).fill(true);
            }
            let mut res = Vec::with_capacity(num);
            for out in &outs {
                let mut known = Array3::<f32>::zeros((len, nj, fl));
                known.slice_mut(ndarray::s![..overlap, .., ..]).assign(&out.slice(ndarray::s![start..prev_end, .., ..]));
                let ip = Inpainting { known: normalise(c, &known), keep: keep.clone(), blend: Some(blend.clone()) };
                res.extend(generate_with(ck, target, len, 1, crate::train::mix(wseed, res.len() as u64), steps, Some(&ip), false, device)?);
            }
            res
        };
        for (out, clip) in outs.iter_mut().zip(&clips) {
            out.slice_mut(ndarray::s![start..end, .., ..]).assign(clip);
        }
        prev_end = end;
        bar.inc(1);
    }
    bar.finish_and_clear();
    Ok(outs)
}

/// Generate `(num, frames, J, 13)` de-normalised features for a target; with `inpaint`, `frames` must be
/// its length and the kept entries come out equal to the known motion.
#[allow(clippy::too_many_arguments)]
pub fn generate(ck: &Checkpoint, target: &Target, frames: usize, num: usize, seed: u64, steps: Option<usize>, progress: bool, device: &Device) -> Result<Vec<Array3<f32>>> {
    generate_with(ck, target, frames, num, seed, steps, None, progress, device)
}

#[allow(clippy::too_many_arguments)]
pub fn generate_with(
    ck: &Checkpoint,
    target: &Target,
    frames: usize,
    num: usize,
    seed: u64,
    steps: Option<usize>,
    inpaint: Option<&Inpainting>,
    progress: bool,
    device: &Device,
) -> Result<Vec<Array3<f32>>> {
    let ce = |e: candle_core::Error| Error::compute("sampling failed", e);
    let c = &target.cond;
    let nj = c.num_joints();
    let diff = match steps {
        Some(s) => Diffusion::respaced(ck.config.train.diffusion_steps, s),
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
    // the model's x0 for the current x_t, on either engine
    type Predict<'a> = Box<dyn FnMut(&[f32], u32) -> Result<Vec<f32>> + 'a>;
    let mut predict: Predict = match &ck.model {
        Denoiser::Fast(fm) => {
            let si = skeleton_inputs(ck, target);
            let zeros = vec![0f32; per];
            let inputs: Vec<fast::SampleInput> = (0..num)
                .map(|_| fast::SampleInput { joints: nj, frames, crop_start: 0, timestep: 0, x: &zeros, tpos: &si.tpos, names: &si.names, dist: &si.dist, rel: &si.rel })
                .collect();
            let cfg = &fm.config;
            let mut batch = fast::Batch::new(&inputs, fl, cfg.text_dim, cfg.d_max, cfg.num_relations)?;
            let mut ws = fast::Workspace::new();
            let mut first = true;
            Box::new(move |x: &[f32], t: u32| {
                batch.set_motion(x, &vec![t; num]);
                fm.forward(&mut ws, &batch, fast::Pass { reuse_constants: !first, ..Default::default() })?;
                first = false;
                Ok(ws.x0().to_vec())
            })
        }
        Denoiser::Candle(m) => {
            let cond = conditions(ck, target, num, frames, device)?;
            Box::new(move |x: &[f32], t: u32| {
                let xt = Tensor::from_slice(x, (num, frames, nj, fl), device).map_err(ce)?;
                let out = m.forward(&xt, &vec![t; num], &cond, None, false).map_err(ce)?;
                out.x0.flatten_all().and_then(|v| v.to_vec1::<f32>()).map_err(ce)
            })
        }
    };
    let mut x = randn(n);
    let bar = if progress { indicatif::ProgressBar::new(diff.num_steps() as u64) } else { indicatif::ProgressBar::hidden() };
    bar.set_style(indicatif::ProgressStyle::with_template("sample [{bar:30}] {pos}/{len} steps {elapsed} eta {eta}").unwrap().progress_chars("=> "));
    for i in (0..diff.num_steps()).rev() {
        let mut x0 = predict(&x, diff.timestep_map[i])?;
        if let Some((k, m)) = &known {
            for ((v, &kv), &w) in x0.iter_mut().zip(k).zip(m) {
                if w == 1.0 {
                    *v = kv;
                } else if w > 0.0 {
                    *v = w * kv + (1.0 - w) * *v;
                }
            }
        }
        let z = randn(n);
        diff.p_sample_slice(&x0, &mut x, i, &z);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let mut outs = Vec::new();
    for s in 0..num {
        let a = Array3::from_shape_vec((frames, nj, fl), x[s * per..(s + 1) * per].to_vec()).expect("shape");
        outs.push(denormalise(c, &a));
    }
    Ok(outs)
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
    let mut clips = generate_long(&ck, &target, opts.frames, opts.num, opts.seed, opts.steps, opts.progress, &opts.device)?;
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
        let (cleaned, note) = clean_clips(&target, &clips)?;
        clips = cleaned;
        notes.push(note);
    }
    let rig = match (&target.origin, opts.original_units) {
        (_, false) => None,
        (Some((rest, placement)), true) => Some(crate::motion::retarget::OriginalRig::load(rest, &target.cond.joint_names, &target.cond.face_joints, *placement)?),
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
            let offsets: Vec<[f64; 3]> = c.offsets.rows().into_iter().map(|r| [r[0] as f64, r[1] as f64, r[2] as f64]).collect();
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
    let files = staging.commit(&files)?;
    Ok(SampleReport { files, stats_source: target.stats_source, warnings, notes })
}

/// The foot clean-up of every sample, and a line with its figures: skating (the mean horizontal speed of
/// the joints in contact, `eval`'s formula) before and after, in rig heights per frame.
fn clean_clips(target: &Target, clips: &[Array3<f32>]) -> Result<(Vec<Array3<f32>>, String)> {
    let c = &target.cond;
    let offsets: Vec<[f64; 3]> = c.offsets.rows().into_iter().map(|r| [r[0] as f64, r[1] as f64, r[2] as f64]).collect();
    let opts = crate::motion::feet::FootCleanup::default();
    let ys = c.tpos_first_frame.column(1);
    let height = (ys.iter().fold(f32::NEG_INFINITY, |m, &v| m.max(v)) - ys.iter().fold(f32::INFINITY, |m, &v| m.min(v))).max(1e-6) as f64;
    let skating = |clips: &[Array3<f32>]| -> Option<f64> {
        let (mut speed, mut n) = (0.0, 0usize);
        for a in clips {
            let (f, j, _) = a.dim();
            let k = crate::eval::quality::Kinematics::from_features(a.as_slice().unwrap_or(&[]), f, j);
            speed += k.contact_speed.iter().sum::<f64>();
            n += k.contacts.iter().map(|&x| x as usize).sum::<usize>();
        }
        (n > 0).then(|| speed / n as f64 / height)
    };
    let mut out = Vec::with_capacity(clips.len());
    let (mut segments, mut drift, mut unpinnable) = (0, 0.0f64, 0);
    for clip in clips {
        let clip = clip.as_standard_layout().to_owned();
        let (cleaned, rep) = crate::motion::feet::clean_feet(&clip, &c.joint_names, &c.parents, &offsets, &c.foot_joints, &opts)?;
        segments += rep.segments.len();
        unpinnable += rep.unpinnable.len();
        drift = drift.max(rep.max_drift);
        out.push(cleaned);
    }
    let fmt = |v: Option<f64>| v.map(|x| format!("{x:.5}")).unwrap_or_else(|| "-".into());
    let mut note = format!(
        "foot clean-up: {segments} plants (largest drift {:.2} % of the rig height); skating {} -> {} rig heights/frame",
        100.0 * drift / height,
        fmt(skating(clips)),
        fmt(skating(&out))
    );
    if unpinnable > 0 {
        note += &format!(" ({unpinnable} feet left alone: no single-child leg chain above them)");
    }
    if c.foot_joints.is_empty() {
        note = "foot clean-up: the skeleton has no foot joints, nothing to pin".into();
    }
    Ok((out, note))
}
