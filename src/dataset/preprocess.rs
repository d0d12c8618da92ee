//! `preprocess`: BVH folders → a processed dataset (reference §2.3–2.9). Parallel over files with rayon;
//! deterministic output (sorted inputs, no timestamps); written to a staging directory and renamed, so an
//! error never leaves a partial dataset behind.

use super::{to_array2, ClipEntry, Manifest, SkeletonCond, SkeletonEntry, SkeletonRecipe};
use crate::bvh::read_bvh;
use crate::error::{Error, Result};
use crate::motion::process::{self, FaceJoints};
use crate::motion::{compute_stats, FEATURE_LEN};
use crate::progress::{Progress, Task};
use crate::skeleton::Animation;
use crate::skeleton::{self, ChainPolicy, MAX_JOINTS};
use ndarray::Array3;
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The largest feature magnitude `preprocess` accepts: positions are scaled to a mean bone of 0.21 units,
/// so anything near this is a corrupted file (and beyond `f32`, an infinity in the dataset).
pub const MAX_FEATURE: f64 = 1e6;

/// Options of `anytop preprocess`.
#[derive(Clone, Debug, Default)]
pub struct PreprocessOptions {
    pub inputs: Vec<PathBuf>,
    pub out: PathBuf,
    /// Rest-pose file (applies to the skeleton whose files include it, or to a single skeleton).
    pub rest_pose: Option<PathBuf>,
    pub face_joints: Option<[String; 4]>,
    pub recipe: Option<super::Recipe>,
    pub recipe_path: Option<PathBuf>,
    /// Resample every clip to this frame rate (default: keep the source rate, as the reference does).
    pub fps: Option<f64>,
    /// Graph distances are clipped at this many hops.
    pub d_max: usize,
    pub max_joints: usize,
    /// Skeleton name (only when the inputs form a single skeleton; default: folder or rig-prefix name).
    pub name: Option<String>,
    /// Where the count of processed files is reported.
    pub progress: Progress,
    /// Joint-name encoder whose embeddings are computed once per skeleton and cached with it
    /// (`skeletons/<name>/name_embeddings.npy`); `train` uses them when its encoder is the same.
    pub text_encoder: Option<crate::text::TextEncoder>,
    /// The rest pose is the rest-pose file's bind pose (every joint unrotated, the first frame's translations:
    /// the pose its header describes) instead of its first frame; frame 0 when the bind pose's facing cannot
    /// be found. Used for a rig given as one BVH file (`sample --skeleton rig.bvh`), whose first frame is
    /// wherever the clip starts (mid-stride for a walk), where the bind pose is the rig's neutral pose.
    pub bind_rest: bool,
    /// Accept a skeleton with no motion besides its rest pose (used by `sample` on a rest-pose-only BVH);
    /// its statistics are then those of the rest pose alone (zero variance).
    pub allow_no_motion: bool,
}

impl PreprocessOptions {
    pub fn new(inputs: Vec<PathBuf>, out: PathBuf) -> Self {
        PreprocessOptions { inputs, out, d_max: skeleton::DEFAULT_D_MAX, max_joints: MAX_JOINTS, ..Default::default() }
    }

    /// Check the numeric options (each error names the option).
    pub fn validate(&self) -> Result<()> {
        if let Some(fps) = self.fps {
            crate::error::check_real("--fps", fps, 0.0, true, 10_000.0)?;
        }
        crate::error::check_count("--d-max", self.d_max as u64, 10_000)?;
        if self.max_joints < 2 {
            return Err(Error::invalid(format!("the joint limit (max_joints) must be at least 2, not {}", self.max_joints)));
        }
        Ok(())
    }
}

/// Per-skeleton line of the summary table.
#[derive(Clone, Debug)]
pub struct SkeletonSummary {
    pub name: String,
    pub joints: usize,
    pub clips: usize,
    pub frames: usize,
    pub fps: f64,
}

#[derive(Clone, Debug)]
pub struct PreprocessSummary {
    pub out: PathBuf,
    pub skeletons: Vec<SkeletonSummary>,
    pub warnings: Vec<String>,
}

/// The files of one skeleton.
#[derive(Clone, Debug)]
struct SkeletonInput {
    name: String,
    files: Vec<PathBuf>,
    /// Named after a folder (not a `<rig>__` prefix): files with different hierarchies may be split apart.
    by_folder: bool,
}

fn is_bvh(p: &Path) -> bool {
    p.extension().map(|e| e.eq_ignore_ascii_case("bvh")).unwrap_or(false)
}

/// `<rig>__<clip>.bvh` → `rig`.
fn rig_prefix(p: &Path) -> Option<String> {
    let stem = p.file_stem()?.to_string_lossy().into_owned();
    stem.split_once("__").map(|(r, _)| r.to_string()).filter(|r| !r.is_empty())
}

fn clip_stem(p: &Path) -> String {
    let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
    match stem.split_once("__") {
        Some((r, c)) if !r.is_empty() && !c.is_empty() => c.to_string(),
        _ => stem,
    }
}

fn list_bvh(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_file() && is_bvh(p)).collect();
    v.sort();
    Ok(v)
}

fn dir_name(p: &Path) -> String {
    let p = std::fs::canonicalize(p).unwrap_or_else(|_| p.to_path_buf());
    p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "skeleton".into())
}

/// Group input paths into skeletons: a folder of sub-folders is one skeleton per sub-folder; files named
/// `<rig>__<clip>.bvh` group by rig; other files group by their folder's name.
fn group_inputs(inputs: &[PathBuf]) -> Result<Vec<SkeletonInput>> {
    let mut groups: BTreeMap<String, (Vec<PathBuf>, bool)> = BTreeMap::new();
    let mut add_files = |files: Vec<PathBuf>, folder_name: String| {
        for f in files {
            let (name, by_folder) = match rig_prefix(&f) {
                Some(r) => (r, false),
                None => (folder_name.clone(), true),
            };
            let e = groups.entry(name).or_insert_with(|| (Vec::new(), by_folder));
            e.0.push(f);
            e.1 &= by_folder;
        }
    };
    for input in inputs {
        if input.is_dir() {
            let files = list_bvh(input)?;
            if !files.is_empty() {
                add_files(files, dir_name(input));
                continue;
            }
            let mut subdirs: Vec<PathBuf> = std::fs::read_dir(input).map_err(|e| Error::io(input, e))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
            subdirs.sort();
            let mut any = false;
            for d in subdirs {
                let files = list_bvh(&d)?;
                if !files.is_empty() {
                    any = true;
                    add_files(files, dir_name(&d));
                }
            }
            if !any {
                return Err(Error::file(input, "no .bvh files in this folder or its sub-folders"));
            }
        } else if input.is_file() {
            if !is_bvh(input) {
                return Err(Error::file(input, "not a .bvh file"));
            }
            let folder = input.parent().map(dir_name).unwrap_or_else(|| "skeleton".into());
            add_files(vec![input.clone()], folder);
        } else {
            return Err(Error::file(input, "no such file or folder"));
        }
    }
    let groups: Vec<SkeletonInput> = groups
        .into_iter()
        .map(|(name, (mut files, by_folder))| {
            files.sort();
            files.dedup();
            SkeletonInput { name, files, by_folder }
        })
        .collect();
    let mut out = Vec::new();
    for g in groups {
        out.extend(split_by_hierarchy(g)?);
    }
    Ok(out)
}

/// A folder of unrelated BVHs (different hierarchies) becomes one skeleton per hierarchy, named
/// `<folder>-<first file's stem>`. Rig-prefixed groups must share one hierarchy (checked later).
fn split_by_hierarchy(g: SkeletonInput) -> Result<Vec<SkeletonInput>> {
    if !g.by_folder || g.files.len() < 2 {
        return Ok(vec![g]);
    }
    let sigs: Vec<(Vec<String>, Vec<i64>)> = g
        .files
        .par_iter()
        .map(|f| {
            let p = read_bvh(f)?.to_animation();
            Ok((p.names, p.parents))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut buckets: Vec<(usize, Vec<PathBuf>)> = Vec::new();
    for (i, f) in g.files.iter().enumerate() {
        match buckets.iter_mut().find(|(k, _)| sigs[*k] == sigs[i]) {
            Some(b) => b.1.push(f.clone()),
            None => buckets.push((i, vec![f.clone()])),
        }
    }
    if buckets.len() == 1 {
        return Ok(vec![g]);
    }
    Ok(buckets.into_iter().map(|(_, files)| SkeletonInput { name: format!("{}-{}", g.name, clip_stem(&files[0])), files, by_folder: false }).collect())
}

fn joint_index(names: &[String], name: &str, what: &str, file: &Path) -> Result<usize> {
    names.iter().position(|n| n == name).ok_or_else(|| {
        let close: Vec<&String> = names.iter().filter(|n| n.to_lowercase().contains(&name.to_lowercase())).take(5).collect();
        Error::file(file, format!("{what} joint '{name}' is not in the skeleton{}", if close.is_empty() { String::new() } else { format!(" (similar: {close:?})") }))
    })
}

struct Loaded {
    path: PathBuf,
    anim: Animation,
    fps: f64,
    warnings: Vec<String>,
}

/// Choose the rest pose: explicit file, recipe, a file whose name contains `tpos`, an idle clip, the first file.
/// Returns (index into files, rule, used for training).
fn choose_rest(files: &[PathBuf], explicit: Option<&Path>, recipe: &SkeletonRecipe) -> Option<(usize, &'static str, bool)> {
    let name_of = |p: &Path| p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    if let Some(e) = explicit {
        let en = name_of(e);
        if let Some(i) = files.iter().position(|f| f == e || name_of(f) == en) {
            return Some((i, "explicit", false));
        }
    }
    if let Some(r) = &recipe.rest_pose {
        if let Some(i) = files.iter().position(|f| &name_of(f) == r) {
            return Some((i, "recipe", false));
        }
    }
    if let Some(i) = files.iter().position(|f| f.to_string_lossy().to_lowercase().contains("tpos")) {
        return Some((i, "tpos-name", false));
    }
    if let Some(i) = files.iter().position(|f| {
        let c = clip_stem(f).to_lowercase();
        c.starts_with("idle") || c.starts_with("__idle")
    }) {
        return Some((i, "idle-clip", true));
    }
    (!files.is_empty()).then_some((0, "first-file", true))
}

/// The manifest's `rest_pose_rule` of a rig resting in its rest-pose file's bind pose
/// ([`PreprocessOptions::bind_rest`]).
pub const BIND_POSE_RULE: &str = "bind-pose";

/// One processed skeleton, in memory.
pub struct Processed {
    pub cond: SkeletonCond,
    pub entry: SkeletonEntry,
    pub clips: Vec<Array3<f32>>,
    pub warnings: Vec<String>,
}

/// Process the BVH files of one skeleton named `name` without writing anything (`sample` on an unseen rig).
pub fn process_files(name: &str, files: &[PathBuf], opts: &PreprocessOptions) -> Result<Processed> {
    opts.validate()?;
    if files.is_empty() {
        return Err(Error::invalid(format!("skeleton '{name}': no BVH file given")));
    }
    let bar = Progress::none().begin("preprocess", 0);
    process_skeleton(&SkeletonInput { name: name.to_string(), files: files.to_vec(), by_folder: false }, opts, true, bar.as_ref())
}

/// `single`: this is the only skeleton of the run (an explicit rest pose outside its files then joins it).
fn process_skeleton(input: &SkeletonInput, opts: &PreprocessOptions, single: bool, bar: &dyn Task) -> Result<Processed> {
    let recipe = opts.recipe.as_ref().map(|r| r.for_skeleton(&input.name)).unwrap_or_default();
    let files = skeleton_files(input, opts, single, &recipe)?;
    let mut warnings = Vec::new();
    let loaded = load_clips(&files, input, opts, bar, &mut warnings)?;
    let (first, nj) = (&loaded[0], loaded[0].anim.num_joints());
    let (names, parents) = (first.anim.names.clone(), first.anim.parents.clone());
    // rest pose
    let (ri, rule, rest_in_training) = choose_rest(&files, opts.rest_pose.as_deref(), &recipe).expect("non-empty");
    let source_fps = first.fps;
    let fps = opts.fps.unwrap_or(source_fps);
    let rest_clip = resampled(&loaded[ri].anim, loaded[ri].fps, fps);
    let given_face = opts.face_joints.as_ref().or(recipe.face_joints.as_ref());
    // the face and foot joints of a rest pose, and whether its facing can be normalised
    let joints_of = |rest_raw: &Animation, warnings: &mut Vec<String>| -> Result<(FaceJoints, Vec<usize>)> {
        let rig =
            RigContext { name: &input.name, names: &names, parents: &parents, rest_file: &files[ri], p0: rest_raw.slice(0, 1).global_positions(), bind: &rest_raw.positions[..nj] };
        let face = rig.face_joints(given_face, warnings)?;
        let foot = rig.foot_joints(&recipe, given_face.is_some(), warnings)?;
        rig.check_facing(&face)?;
        Ok((face, foot))
    };
    let (rest_raw, face, foot, rule) = match opts.bind_rest.then(|| rest_clip.bind_frame()) {
        Some(bind) => {
            let mut w = Vec::new();
            match joints_of(&bind, &mut w) {
                Ok((face, foot)) => {
                    warnings.append(&mut w);
                    (bind, face, foot, BIND_POSE_RULE)
                }
                Err(e) => {
                    warnings.push(format!("{}: its bind pose cannot be the rest pose ({e}); using frame 0 of {}", input.name, files[ri].display()));
                    let (face, foot) = joints_of(&rest_clip, &mut warnings)?;
                    (rest_clip, face, foot, rule)
                }
            }
        }
        None => {
            let (face, foot) = joints_of(&rest_clip, &mut warnings)?;
            (rest_clip, face, foot, rule)
        }
    };
    if rule == BIND_POSE_RULE {
        warnings.push(format!("{}: rest pose: the bind pose of {} (its joints unrotated, as its header describes them)", input.name, files[ri].display()));
    } else if rule == "first-file" || rule == "idle-clip" {
        warnings.push(format!("{}: no rest-pose file; using frame 0 of {} ({rule}); pass --rest-pose or a recipe entry for a T-pose", input.name, files[ri].display()));
    }
    let rest = process::rest_pose(&rest_raw, &face);
    let tpos = process::rest_features(&rest, &face, &foot);
    // clips
    let skip = (!rest_in_training).then_some(ri);
    let jobs = clip_jobs(&loaded, skip, opts.fps, fps, &mut warnings);
    if jobs.is_empty() && !opts.allow_no_motion {
        return Err(Error::file(&files[ri], format!("skeleton '{}': no motion clips besides the rest pose", input.name)));
    }
    let feats = checked_features(&jobs, &loaded, &rest, &face, &foot)?;
    let mut refs: Vec<&[f64]> = feats.iter().map(|v| v.as_slice()).collect();
    if refs.is_empty() {
        refs.push(&tpos);
    }
    let stats = compute_stats(&refs, nj);
    if stats.zero_variance {
        warnings.push(format!("{}: its motions have zero variance (static): a model would only generate a static pose for it", input.name));
    }
    let relations = skeleton::joint_relations(&parents);
    let dist = skeleton::graph_distances(&parents, opts.d_max);
    let cond = SkeletonCond {
        name: input.name.clone(),
        joint_names: names.clone(),
        parents: parents.clone(),
        offsets: to_array2(&rest.offsets.iter().flatten().copied().collect::<Vec<_>>(), nj, 3),
        tpos_first_frame: to_array2(&tpos, nj, FEATURE_LEN),
        joint_relations: to_array2(&relations.iter().map(|&v| v as f64).collect::<Vec<_>>(), nj, nj),
        graph_distances: to_array2(&dist.iter().map(|&v| v as f64).collect::<Vec<_>>(), nj, nj),
        mean: to_array2(&stats.mean, nj, FEATURE_LEN),
        std: to_array2(&stats.std, nj, FEATURE_LEN),
        kinematic_chains: skeleton::kinematic_chains(&parents, ChainPolicy::HFirst),
        foot_joints: foot.clone(),
        face_joints: face,
    };
    let mut clips = Vec::new();
    let mut entries = Vec::new();
    for (k, (job, f)) in jobs.iter().zip(feats).enumerate() {
        let frames = f.len() / (nj * FEATURE_LEN);
        let file = format!("motions/{}_{}_{}.npy", input.name, clip_stem(&loaded[job.clip].path), k + 1);
        entries.push(ClipEntry { file, source: loaded[job.clip].path.display().to_string(), source_frames: [job.start, job.end], frames });
        clips.push(Array3::from_shape_vec((frames, nj, FEATURE_LEN), f.into_iter().map(|v| v as f32).collect()).expect("shape"));
    }
    let entry = SkeletonEntry {
        name: input.name.clone(),
        dir: format!("skeletons/{}", input.name),
        num_joints: nj,
        fps,
        source_fps,
        rest_pose: files[ri].display().to_string(),
        rest_pose_rule: rule.to_string(),
        rest_pose_used_for_training: rest_in_training,
        face_joints: face.map(|j| names[j].clone()),
        foot_joints: foot.iter().map(|&j| names[j].clone()).collect(),
        scale: rest.placement.scale,
        ground_height: rest.placement.ground_height,
        root_xz: rest.placement.root_xz,
        ik_iterations: rest.ik.iterations,
        ik_final_error: rest.ik.errors.last().copied().unwrap_or(0.0),
        zero_variance: stats.zero_variance,
        clips: entries,
        augmentation: None,
    };
    Ok(Processed { cond, entry, clips, warnings })
}

/// The skeleton's files after the recipe's exclusions, with an explicit rest pose joined; an error when none is left.
fn skeleton_files(input: &SkeletonInput, opts: &PreprocessOptions, single: bool, recipe: &SkeletonRecipe) -> Result<Vec<PathBuf>> {
    let excluded = |f: &PathBuf| recipe.exclude.iter().any(|x| f.file_name().map(|n| n.to_string_lossy() == x.as_str()).unwrap_or(false));
    let mut files: Vec<PathBuf> = input.files.iter().filter(|f| !excluded(f)).cloned().collect();
    // An explicit rest-pose file outside the input folders joins this skeleton if it is the only one.
    if let Some(rp) = &opts.rest_pose {
        if !files.iter().any(|f| f == rp || f.file_name() == rp.file_name()) && single {
            files.push(rp.clone());
        }
    }
    if files.is_empty() {
        let what = if input.files.is_empty() { "no BVH files".to_string() } else { format!("the recipe's exclude list leaves none of its {} files", input.files.len()) };
        let msg = format!("skeleton '{}': {what}; nothing to process (remove it from the inputs or give it a `skip` reason in the recipe)", input.name);
        return Err(match &opts.recipe_path {
            Some(r) if !input.files.is_empty() => Error::file(r, msg),
            _ => Error::invalid(msg),
        });
    }
    Ok(files)
}

/// Read every file (in parallel) and check that they share one hierarchy of a size the model takes.
fn load_clips(files: &[PathBuf], input: &SkeletonInput, opts: &PreprocessOptions, bar: &dyn Task, warnings: &mut Vec<String>) -> Result<Vec<Loaded>> {
    let loaded: Vec<Loaded> = files
        .par_iter()
        .map(|f| {
            let bvh = read_bvh(f)?;
            let anim = bvh.to_animation().without_redundant_root();
            bar.inc(1);
            Ok(Loaded { path: f.clone(), anim, fps: bvh.fps(), warnings: bvh.warnings })
        })
        .collect::<Result<Vec<_>>>()?;
    for l in &loaded {
        warnings.extend(l.warnings.iter().cloned());
    }
    let first = &loaded[0];
    let nj = first.anim.num_joints();
    if nj > opts.max_joints {
        return Err(Error::file(&first.path, format!("{nj} joints: more than the model maximum of {}", opts.max_joints)));
    }
    if nj < 2 {
        return Err(Error::file(&first.path, "a skeleton needs at least two joints"));
    }
    first.anim.check_order().map_err(|e| e.in_file(&first.path))?;
    for l in &loaded[1..] {
        if l.anim.names != first.anim.names || l.anim.parents != first.anim.parents {
            return Err(Error::file(
                &l.path,
                format!("hierarchy differs from {} (same skeleton '{}'): every clip of a skeleton must share joints and parents", first.path.display(), input.name),
            ));
        }
    }
    Ok(loaded)
}

/// `a` (at `src` fps) at `fps`, or as it is when the rates agree.
fn resampled(a: &Animation, src: f64, fps: f64) -> Animation {
    if (src - fps).abs() > 1e-3 * fps {
        a.resample(src, fps)
    } else {
        a.clone()
    }
}

/// What the face- and foot-joint rules look at: the skeleton and its rest pose (`p0` global positions,
/// `bind` the local translations of its first frame).
struct RigContext<'a> {
    name: &'a str,
    names: &'a [String],
    parents: &'a [i64],
    rest_file: &'a Path,
    p0: Vec<crate::math::Vec3>,
    bind: &'a [crate::math::Vec3],
}

impl RigContext<'_> {
    /// Face joints: given (flag, recipe), else found by name, mirrored names or the rest pose's symmetry.
    fn face_joints(&self, given: Option<&[String; 4]>, warnings: &mut Vec<String>) -> Result<FaceJoints> {
        if let Some(fj) = given {
            let mut out = [0; 4];
            for (k, n) in fj.iter().enumerate() {
                out[k] = joint_index(self.names, n, "face", self.rest_file)?;
            }
            return Ok(out);
        }
        let found = skeleton::find_face_joints(self.names, self.parents, &self.p0, self.bind).map_err(|why| {
            Error::file(
                self.rest_file,
                format!(
                    "skeleton '{}': cannot detect the face joints (right hip, left hip, right shoulder, left shoulder): {why}; \
                     pass --face-joints RIGHT_HIP LEFT_HIP RIGHT_SHOULDER LEFT_SHOULDER or add a recipe entry",
                    self.name
                ),
            )
        })?;
        if found.rule != skeleton::FaceRule::Names {
            warnings.push(format!("{}: face joints {:?} found by {}", self.name, found.joints.map(|j| &self.names[j]), found.rule.as_str()));
        }
        if let Some(note) = &found.note {
            warnings.push(format!("{}: {note}", self.name));
        }
        Ok(found.joints)
    }

    /// Foot joints: given (recipe), else by name; with automatic face joints also the limb ends on the ground.
    /// Rigs with given face joints keep the reference's name rule alone (the reference-parity datasets).
    fn foot_joints(&self, recipe: &SkeletonRecipe, face_given: bool, warnings: &mut Vec<String>) -> Result<Vec<usize>> {
        let foot = match &recipe.foot_joints {
            Some(list) => {
                let mut roots = Vec::new();
                for n in list {
                    roots.push(joint_index(self.names, n, "foot", self.rest_file)?);
                }
                let mut all: Vec<usize> = roots.iter().flat_map(|&r| skeleton::subtree(self.parents, r)).collect();
                all.sort_unstable();
                all.dedup();
                all
            }
            None if face_given => skeleton::foot_joints(self.names, self.parents),
            None => {
                let (found, rule) = skeleton::find_foot_joints(self.names, self.parents, &self.p0, self.bind);
                if rule == skeleton::FootRule::Ground {
                    warnings.push(format!(
                        "{}: no foot joints by name; using the limb ends on the ground (rest or bind pose): {:?}",
                        self.name,
                        found.iter().map(|&j| &self.names[j]).collect::<Vec<_>>()
                    ));
                }
                found
            }
        };
        if foot.is_empty() {
            warnings.push(format!("{}: no foot joints (names with toe/foot/phalanx/hoof/ashi, or limb ends on the ground): foot contact is always 0", self.name));
        }
        Ok(foot)
    }

    /// The face joints must give a horizontal right-left direction in the rest pose.
    fn check_facing(&self, face: &FaceJoints) -> Result<()> {
        let p0 = &self.p0;
        let across = crate::math::add(crate::math::sub(p0[face[0]], p0[face[1]]), crate::math::sub(p0[face[2]], p0[face[3]]));
        let fwd = crate::math::cross([0.0, 1.0, 0.0], across);
        if crate::math::norm(fwd) < 1e-9 {
            return Err(Error::file(
                self.rest_file,
                format!("skeleton '{}': face joints {:?} give no horizontal right-left direction in the rest pose", self.name, face.map(|j| &self.names[j])),
            ));
        }
        Ok(())
    }
}

/// One piece of a clip to featurise: frames `[start, end)` of clip `clip`, resampled.
struct ClipJob {
    clip: usize,
    start: usize,
    end: usize,
    anim: Animation,
}

/// The pieces of every clip (the rest-pose clip `skip` left out), resampled to `fps`.
fn clip_jobs(loaded: &[Loaded], skip: Option<usize>, fps_flag: Option<f64>, fps: f64, warnings: &mut Vec<String>) -> Vec<ClipJob> {
    let (first, source_fps) = (&loaded[0], loaded[0].fps);
    let mut jobs = Vec::new();
    for (i, l) in loaded.iter().enumerate() {
        if Some(i) == skip {
            continue;
        }
        if (l.fps - source_fps).abs() > 1e-3 * source_fps && fps_flag.is_none() {
            warnings.push(format!("{}: {:.3} fps while {} has {:.3} fps; pass --fps to resample", l.path.display(), l.fps, first.path.display(), source_fps));
        }
        let a = resampled(&l.anim, l.fps, fps);
        if a.num_frames < 2 {
            warnings.push(format!("{}: fewer than 2 frames, skipped", l.path.display()));
            continue;
        }
        for (b, e) in process::chunks(a.num_frames) {
            if e - b >= 2 {
                jobs.push(ClipJob { clip: i, start: b, end: e, anim: a.slice(b, e) });
            }
        }
    }
    jobs
}

/// Features of every piece (in parallel); NaN, infinite or absurd values are an error naming the clip.
fn checked_features(jobs: &[ClipJob], loaded: &[Loaded], rest: &process::RestPose, face: &FaceJoints, foot: &[usize]) -> Result<Vec<Vec<f64>>> {
    let feats: Vec<Vec<f64>> = jobs.par_iter().map(|j| process::clip_features(&j.anim, rest, face, foot)).collect();
    for (job, f) in jobs.iter().zip(&feats) {
        let path = &loaded[job.clip].path;
        if f.iter().any(|v| !v.is_finite()) {
            return Err(Error::file(path, "features contain NaN/inf (degenerate pose: coincident face joints or zero-length bones?)"));
        }
        if let Some(v) = f.iter().find(|v| v.abs() > MAX_FEATURE) {
            return Err(Error::file(
                path,
                format!("a feature of {v:e} (positions are scaled to a mean bone of {} units): absurd offsets or channel values", process::MEAN_BONE_LENGTH),
            ));
        }
    }
    Ok(feats)
}

/// Run the whole preprocessing and write the dataset directory.
pub fn preprocess(opts: &PreprocessOptions) -> Result<PreprocessSummary> {
    if opts.inputs.is_empty() {
        return Err(Error::invalid("no input given: pass --input PATH (a BVH folder or files)"));
    }
    opts.validate()?;
    let mut groups = group_inputs(&opts.inputs)?;
    if let Some(n) = &opts.name {
        if groups.len() != 1 {
            return Err(Error::invalid(format!("--name given but the inputs hold {} skeletons", groups.len())));
        }
        groups[0].name = n.clone();
    }
    for g in &groups {
        if g.name.is_empty() || g.name.contains(['/', '\\']) || g.name.starts_with('.') {
            return Err(Error::invalid(format!("invalid skeleton name '{}'", g.name)));
        }
    }
    let mut skipped = Vec::new();
    if let Some(r) = &opts.recipe {
        groups.retain(|g| match r.for_skeleton(&g.name).skip {
            Some(why) => {
                skipped.push(format!("{}: skipped by the recipe: {why}", g.name));
                false
            }
            None => true,
        });
    }
    if groups.is_empty() {
        return Err(Error::invalid("no skeleton left to process"));
    }
    let total: usize = groups.iter().map(|g| g.files.len()).sum();
    let bar = opts.progress.begin("preprocess", total as u64);
    let single = groups.len() == 1;
    let processed: Vec<Processed> = groups.par_iter().map(|g| process_skeleton(g, opts, single, bar.as_ref())).collect::<Result<Vec<_>>>()?;
    bar.finish();
    let mut warnings: Vec<String> = skipped;
    warnings.extend(processed.iter().flat_map(|p| p.warnings.clone()));
    let manifest = Manifest {
        format: "anytop-dataset".into(),
        feature_layout_version: crate::FEATURE_LAYOUT_VERSION,
        code_version: env!("CARGO_PKG_VERSION").into(),
        parameters: serde_json::json!({
            "inputs": opts.inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "rest_pose": opts.rest_pose.as_ref().map(|p| p.display().to_string()),
            "face_joints": opts.face_joints,
            "recipe": opts.recipe_path.as_ref().map(|p| p.display().to_string()),
            "fps": opts.fps,
            "d_max": opts.d_max,
            "max_joints": opts.max_joints,
            "mean_bone_length": process::MEAN_BONE_LENGTH,
            "foot_contact_velocity_threshold": process::FOOT_CONTACT_VEL_THRESH,
            "foot_contact_height_threshold": process::FOOT_CONTACT_HEIGHT_THRESH,
            "max_clip_len": process::MAX_CLIP_LEN,
            "chunk_len": process::CHUNK_LEN,
            "ik_iterations": process::IK_ITERATIONS,
            "ik_threshold": process::IK_THRESHOLD,
            "std_pooling": "2025-09 (per group, root and non-root joints separately; contact std: mean of non-zero, zeros -> 1)",
            "kinematic_chain_policy": "h_first",
            "text_encoder": opts.text_encoder,
        }),
        skeletons: processed.iter().map(|p| p.entry.clone()).collect(),
        warnings: warnings.clone(),
    };
    let embeddings = match &opts.text_encoder {
        Some(enc) => Some(processed.iter().map(|p| crate::text::name_embeddings(&p.cond.joint_names, enc)).collect::<Result<Vec<_>>>()?),
        None => None,
    };
    // the cached embeddings go into the staging folder with the rest: the dataset appears complete or not at all
    let extra: Vec<(String, ndarray::Array2<f32>)> = match embeddings {
        Some(embs) => processed.iter().zip(embs).map(|(p, e)| (format!("{}/name_embeddings.npy", p.entry.dir), e)).collect(),
        None => Vec::new(),
    };
    write_dataset_with(&opts.out, &manifest, processed.iter().map(|p| (&p.cond, &p.clips)), &extra)?;
    let skeletons = processed
        .iter()
        .map(|p| SkeletonSummary {
            name: p.entry.name.clone(),
            joints: p.entry.num_joints,
            clips: p.entry.clips.len(),
            frames: p.entry.clips.iter().map(|c| c.frames).sum(),
            fps: p.entry.fps,
        })
        .collect();
    Ok(PreprocessSummary { out: opts.out.clone(), skeletons, warnings })
}

/// Write a dataset (conditions, clips, manifest) into `out` through a staging directory: on error nothing
/// is left behind, and an existing dataset at `out` is replaced only once the new one is complete.
pub fn write_dataset<'a>(out: &Path, manifest: &Manifest, items: impl Iterator<Item = (&'a SkeletonCond, &'a Vec<Array3<f32>>)>) -> Result<()> {
    write_dataset_with(out, manifest, items, &[])
}

/// [`write_dataset`] with more arrays (`extra`: paths relative to the dataset, e.g. cached name embeddings)
/// written into the staging directory too.
pub fn write_dataset_with<'a>(
    out: &Path,
    manifest: &Manifest,
    items: impl Iterator<Item = (&'a SkeletonCond, &'a Vec<Array3<f32>>)>,
    extra: &[(String, ndarray::Array2<f32>)],
) -> Result<()> {
    if out.exists() {
        let is_dataset = out.join(super::MANIFEST).exists();
        let empty = std::fs::read_dir(out).map(|mut d| d.next().is_none()).unwrap_or(false);
        if !is_dataset && !empty {
            return Err(Error::file(out, "output folder exists and is not an anytop dataset: refusing to overwrite it"));
        }
    }
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
    let name = out.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or("dataset".into());
    let staging = parent.join(format!(".{name}.staging-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&staging);
    let res = (|| -> Result<()> {
        let items: Vec<_> = items.collect();
        for ((cond, clips), entry) in items.iter().zip(&manifest.skeletons) {
            let dir = staging.join(&entry.dir);
            std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
            cond.write(&dir)?;
            std::fs::create_dir_all(staging.join("motions")).map_err(|e| Error::io(staging.join("motions"), e))?;
            clips.par_iter().zip(&entry.clips).try_for_each(|(clip, c)| crate::io::write_npy(&staging.join(&c.file), clip))?;
        }
        for (rel, a) in extra {
            crate::io::write_npy(&staging.join(rel), a)?;
        }
        manifest.write(&staging)
    })();
    if let Err(e) = res {
        let _ = std::fs::remove_dir_all(&staging);
        return Err(e);
    }
    if out.exists() {
        std::fs::remove_dir_all(out).map_err(|e| Error::io(out, e))?;
    }
    std::fs::rename(&staging, out).map_err(|e| Error::io(out, e))
}
