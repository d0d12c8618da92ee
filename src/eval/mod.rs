//! `eval`: the paper's benchmark metrics exactly as the official `eval/eval_truebones.py` computes them
//! (`../shared/notes/metrics.md`, `anytop-reference.md` §5): coverage, global / local / inter / intra
//! diversity and the intra-diversity difference to the ground truth, per skeleton and overall (FINAL = mean
//! over skeletons of the per-skeleton means).
//!
//! The random draws (coverage subsets, intra-diversity windows) follow the official order, produced by exact
//! ports of NumPy's legacy `randint` and CPython's `random.sample` seeded with `--seed` (default 10), or
//! injected from a file of recorded draws. Costs use diagonal prefix sums (O(L·Lt) memory), never the
//! reference's `L x (L+1) x Lt` tensor; skeletons and samples run in parallel.
//!
//! Beside them, [`quality`] computes figures that separate real motion from a held pose (coverage at a
//! threshold relative to the rig's height, per-clip coverage, energy, root-speed ratio, foot skating) for the
//! generated clips and for three baselines built from the real clips (`docs/eval.md`).

pub mod metrics;
pub mod quality;
pub mod rng;

use crate::error::{Error, Result};
use metrics::{avg_per_frame_dist, Clip, DiagonalCost, Mode};
use quality::{Kinematics, QualityOptions, RigHeight, Row, SkeletonQuality};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

pub const TMIN: usize = 15;
pub const GLOBAL_TMIN: usize = 30;
/// `math.radians(20)`, used as the coverage threshold in both modes.
pub const COVERAGE_THRESHOLD: f64 = 0.3490658503988659;
/// Clips of at most this many frames are skipped, as the reference does.
pub const MIN_FRAMES: usize = 20;

/// Options of `anytop eval`.
#[derive(Clone, Debug)]
pub struct EvalOptions {
    pub gt: PathBuf,
    pub gen: PathBuf,
    pub skeletons: Option<Vec<String>>,
    pub mode: Mode,
    pub seed: u64,
    pub repetitions: usize,
    /// Recorded draws (`rng_draws.json` format) instead of the seeded generators.
    pub draws: Option<PathBuf>,
}

/// `{mean, std}` of a metric.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq)]
pub struct Stat {
    pub mean: f64,
    pub std: f64,
}

fn stat(v: &[f64]) -> Stat {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n;
    Stat { mean, std: var.sqrt() }
}

/// Per-sample values of one skeleton.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct PerSample {
    pub gt_intra_div_dist: Vec<f64>,
    pub local_diversity: Vec<f64>,
    pub inter_diversity_dist: Vec<f64>,
    pub intra_diversity_dist: Vec<f64>,
    pub intra_div_gt_diff: Vec<f64>,
    pub global_diversity: Vec<f64>,
    pub global_diversity_per_gt_clip: Vec<Vec<f64>>,
    pub coverage_per_repetition: Vec<f64>,
}

/// The metric table of one skeleton (or FINAL), keys as the official output.
pub type Summary = BTreeMap<String, Stat>;

pub struct EvalReport {
    /// Skeleton → metrics, plus `FINAL`.
    pub metrics: BTreeMap<String, Summary>,
    pub per_sample: BTreeMap<String, PerSample>,
    pub order: Vec<String>,
    pub warnings: Vec<String>,
    /// The quality figures per skeleton (`docs/eval.md`).
    pub quality: BTreeMap<String, SkeletonQuality>,
    /// Their FINAL rows: per row name, each figure averaged over the skeletons.
    pub quality_final: BTreeMap<String, Row>,
    pub quality_options: QualityOptions,
}

/// Random draws, official order: per GT clip 10 window pairs, per generated clip one pair, then the coverage
/// subsets.
pub trait Draws {
    fn gt_pairs(&mut self, n_frames: usize) -> Result<Vec<(usize, usize)>>;
    fn gen_pair(&mut self, n_frames: usize) -> Result<(usize, usize)>;
    fn subset(&mut self, n: usize, k: usize) -> Result<Vec<usize>>;
}

/// The official generators (`fixseed(seed)`): NumPy legacy MT19937 and CPython's `random`.
pub struct SeededDraws {
    np: rng::NumpyLegacy,
    py: rng::PyRandom,
}

impl SeededDraws {
    pub fn new(seed: u64) -> Self {
        SeededDraws { np: rng::NumpyLegacy::seed(seed as u32), py: rng::PyRandom::seed(seed) }
    }
}

impl Draws for SeededDraws {
    fn gt_pairs(&mut self, n: usize) -> Result<Vec<(usize, usize)>> {
        Ok((0..10).map(|_| (self.np.randint((n - TMIN) as u64) as usize, self.np.randint((n - TMIN) as u64) as usize)).collect())
    }
    fn gen_pair(&mut self, n: usize) -> Result<(usize, usize)> {
        Ok((self.np.randint((n - TMIN) as u64) as usize, self.np.randint((n - TMIN) as u64) as usize))
    }
    fn subset(&mut self, n: usize, k: usize) -> Result<Vec<usize>> {
        Ok(self.py.sample(n, k))
    }
}

/// Draws read from a file (the reference's `rng_draws.json`), consumed in order.
pub struct RecordedDraws {
    path: PathBuf,
    numpy: std::collections::VecDeque<Vec<usize>>,
    python: std::collections::VecDeque<Vec<usize>>,
}

impl RecordedDraws {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| Error::codec(path, "invalid JSON", e))?;
        let arr = v.as_array().ok_or_else(|| Error::file(path, "expected a list of draws"))?;
        let (mut numpy, mut python) = (std::collections::VecDeque::new(), std::collections::VecDeque::new());
        // every number of a draw's (nested) result list, in order; each must be a non-negative integer
        let flat = |k: usize, x: &serde_json::Value| -> Result<Vec<usize>> {
            let mut out = Vec::new();
            let mut stack = vec![x];
            while let Some(y) = stack.pop() {
                match y {
                    serde_json::Value::Array(a) => a.iter().rev().for_each(|z| stack.push(z)),
                    serde_json::Value::Number(n) => match n.as_u64().and_then(|v| usize::try_from(v).ok()) {
                        Some(v) => out.push(v),
                        None => return Err(Error::file(path, format!("draw {k}: {} is not a non-negative integer", crate::error::excerpt(&n.to_string(), 40)))),
                    },
                    serde_json::Value::Null => return Err(Error::file(path, format!("draw {k}: its result is missing"))),
                    other => return Err(Error::file(path, format!("draw {k}: unexpected {} in its result", crate::error::excerpt(&other.to_string(), 40)))),
                }
            }
            Ok(out)
        };
        for (k, d) in arr.iter().enumerate() {
            match d["fn"].as_str() {
                Some("np.random.randint") => numpy.push_back(flat(k, &d["result"])?),
                Some("random.sample") => python.push_back(flat(k, &d["result_indices"])?),
                _ => return Err(Error::file(path, format!("draw {k}: unknown draw {}", crate::error::excerpt(&d.to_string(), 80)))),
            }
        }
        Ok(RecordedDraws { path: path.to_path_buf(), numpy, python })
    }
    /// The next `n` recorded window starts, each a valid start of a `TMIN`-frame window in `frames` frames.
    fn next_np(&mut self, n: usize, frames: usize) -> Result<Vec<usize>> {
        let v = self.numpy.pop_front().ok_or_else(|| Error::file(&self.path, "ran out of recorded numpy draws"))?;
        if v.len() != n {
            return Err(Error::file(&self.path, format!("recorded draw has {} values, expected {n}", v.len())));
        }
        let hi = frames.saturating_sub(TMIN);
        if let Some(bad) = v.iter().find(|&&x| x > hi) {
            return Err(Error::file(&self.path, format!("recorded window start {bad} is out of range for a clip of {frames} frames (at most {hi})")));
        }
        Ok(v)
    }
}

impl Draws for RecordedDraws {
    fn gt_pairs(&mut self, n: usize) -> Result<Vec<(usize, usize)>> {
        let v = self.next_np(20, n)?;
        Ok(v.chunks(2).map(|p| (p[0], p[1])).collect())
    }
    fn gen_pair(&mut self, n: usize) -> Result<(usize, usize)> {
        let v = self.next_np(2, n)?;
        Ok((v[0], v[1]))
    }
    fn subset(&mut self, n: usize, k: usize) -> Result<Vec<usize>> {
        let v = self.python.pop_front().ok_or_else(|| Error::file(&self.path, "ran out of recorded random.sample draws"))?;
        if v.len() != k {
            return Err(Error::file(&self.path, format!("recorded random.sample draw has {} indices, expected {k}", v.len())));
        }
        if let Some(bad) = v.iter().find(|&&i| i >= n) {
            return Err(Error::file(&self.path, format!("recorded sample index {bad} is out of range for {n} generated clips")));
        }
        Ok(v)
    }
}

/// Clips of one skeleton, with their file names (for errors).
pub struct Group {
    pub name: String,
    pub gt: Vec<(PathBuf, Clip)>,
    pub gen: Vec<(PathBuf, Clip)>,
    /// Loc positions, speeds and contacts of the same clips, for the quality figures.
    pub gt_kin: Vec<Kinematics>,
    pub gen_kin: Vec<Kinematics>,
    pub rig_height: RigHeight,
    /// Whether the kinematics are those of the pose the rotations show (the skeleton was known), so that
    /// the paper's loc-mode costs (position channels) cannot be reused for them.
    pub posed: bool,
}

type Loaded = (PathBuf, usize, Clip, Kinematics);

/// The skeleton a group's clips are posed with (the forward kinematics of the quality figures).
#[derive(Clone)]
struct Posing {
    names: Vec<String>,
    parents: Vec<i64>,
    offsets: Vec<crate::math::Vec3>,
}

impl Posing {
    fn of(cond: &crate::dataset::SkeletonCond) -> Posing {
        let offsets = cond.rest_offsets();
        Posing { names: cond.joint_names.clone(), parents: cond.parents.clone(), offsets }
    }
}

/// Where the generated clips of a skeleton say which rig they were sampled for: `<gen>/skeletons/<name>/`.
pub const GEN_SKELETONS_DIR: &str = "skeletons";

/// The skeleton the generated clips of `name` were sampled for, when `<gen>/skeletons/<name>/` holds its
/// condition files. A rig given to `sample` as a file has its own rest pose (e.g. the first frame of the clip
/// it came with), so its rotations are relative to other offsets than the dataset's, and posing them with the
/// dataset's would bend every bone by the difference between the two rest poses. It must be the same rig:
/// the same joint names and parents as the ground truth's.
fn gen_skeleton(gen: &Path, name: &str, gt: Option<&Posing>) -> Result<Option<Posing>> {
    let dir = gen.join(GEN_SKELETONS_DIR).join(name);
    if !dir.join("skeleton.json").is_file() {
        return Ok(None);
    }
    let p = Posing::of(&crate::dataset::SkeletonCond::read(&dir)?);
    if let Some(gt) = gt {
        if p.names != gt.names || p.parents != gt.parents {
            return Err(Error::file(&dir, format!("is not the rig of the ground truth's '{name}' (other joint names or parents): the generated clips cannot be compared with it")));
        }
    }
    Ok(Some(p))
}

fn load_clip(path: &Path, mode: Mode, posing: Option<&Posing>) -> Result<Option<(usize, Clip, Kinematics)>> {
    let a = crate::io::read_npy_f32(path)?;
    if a.ndim() != 3 || a.shape()[2] != crate::motion::FEATURE_LEN {
        return Err(Error::file(path, format!("expected a (frames, joints, 13) feature array, found shape {:?}", a.shape())));
    }
    let (f, j) = (a.shape()[0], a.shape()[1]);
    let data: Vec<f32> = a.iter().copied().collect();
    crate::io::check_finite(path, &data)?;
    if j < 2 {
        return Err(Error::file(path, "fewer than 2 joints"));
    }
    if f <= MIN_FRAMES {
        return Ok(None);
    }
    // the quality figures judge the pose the clip's BVH shows (the forward kinematics of its rotations);
    // the paper's metrics keep the position channels, as the official code
    let kin = match posing.filter(|p| p.parents.len() == j) {
        Some(p) => {
            let flat: Vec<f64> = data.iter().map(|&v| v as f64).collect();
            let (posed, pos) = crate::motion::recover::posed_features(&flat, &p.names, &p.parents, &p.offsets).map_err(|e| e.in_file(path))?;
            let posed: Vec<f32> = posed.iter().map(|&v| v as f32).collect();
            Kinematics::from_features_and_positions(&posed, f, j, &pos)
        }
        None => Kinematics::from_features(&data, f, j),
    };
    Ok(Some((j, Clip::from_features(&data, f, j, mode), kin)))
}

/// The rig height: max - min of the y channel over all joints of a rest pose's `(J, 13)` features
/// (`tpos_first_frame.npy`).
fn rest_pose_height(path: &Path, joints: usize) -> Result<f64> {
    let a = crate::io::read_npy_f32(path)?;
    if a.shape() != [joints, crate::motion::FEATURE_LEN] {
        return Err(Error::file(path, format!("rest-pose features of shape {:?}, expected ({joints}, 13) like the clips", a.shape())));
    }
    let y: Vec<f32> = (0..joints).map(|j| a[[j, 1]]).collect();
    crate::io::check_finite(path, &y)?;
    let h = crate::motion::rest_pose_height(a.view().into_dimensionality().expect("checked"));
    if h <= 0.0 {
        return Err(Error::file(path, "the rest pose has zero height (all joints at the same y): no rig height for the quality figures"));
    }
    Ok(h)
}

/// The height of a clip's first frame (fallback when no rest pose is known).
fn first_frame_height(k: &Kinematics) -> f64 {
    // loc y is relative to the root height; the root itself is at 0
    let ys = k.loc.frame(0).chunks_exact(3).map(|p| p[1]).chain(std::iter::once(0.0));
    let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), y| (lo.min(y), hi.max(y)));
    hi - lo
}

/// Where a skeleton's rest pose is: the dataset's condition files (certain), or a guess next to a folder of
/// clips (`<gt>/../skeletons/<name>/`, or `<gt>/..` when the folder holds one skeleton, as the reference's
/// `<skeleton>/motions` layout).
struct GtSkeleton {
    files: Vec<PathBuf>,
    rest: Option<(PathBuf, bool)>,
    /// The skeleton's condition folder (`skeleton.json`, parents, offsets), when known, and whether it is
    /// certain (a dataset's manifest names it) or guessed beside a folder of clips.
    cond: Option<(PathBuf, bool)>,
}

fn npy_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> =
        std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))?.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.extension().is_some_and(|e| e == "npy")).collect();
    v.sort();
    Ok(v)
}

fn file_name(p: &Path) -> String {
    p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()
}

/// Ground truth by skeleton: a processed dataset (manifest) or a folder grouped by file-name prefix.
fn gt_files(gt: &Path) -> Result<BTreeMap<String, GtSkeleton>> {
    let mut out: BTreeMap<String, GtSkeleton> = BTreeMap::new();
    if gt.join(crate::dataset::MANIFEST).exists() {
        let m = crate::dataset::Manifest::read(gt)?;
        for s in m.skeletons.iter().filter(|s| s.augmentation.is_none()) {
            let rest = Some((gt.join(&s.dir).join(TPOS_FILE), true));
            out.insert(s.name.clone(), GtSkeleton { files: s.clips.iter().map(|c| gt.join(&c.file)).collect(), rest, cond: Some((gt.join(&s.dir), true)) });
        }
    } else {
        for f in npy_files(gt)? {
            let name = file_name(&f);
            let prefix = name.split('_').next().unwrap_or(&name).trim_end_matches(".npy").to_string();
            out.entry(prefix).or_insert_with(|| GtSkeleton { files: Vec::new(), rest: None, cond: None }).files.push(f);
        }
        let parent = gt.canonicalize().ok().and_then(|p| p.parent().map(Path::to_path_buf));
        let single = out.len() == 1;
        for (name, s) in out.iter_mut() {
            let Some(parent) = &parent else { break };
            let candidates = [Some(parent.join("skeletons").join(name).join(TPOS_FILE)), single.then(|| parent.join(TPOS_FILE))];
            s.rest = candidates.into_iter().flatten().find(|p| p.is_file()).map(|p| (p, false));
            s.cond = s.rest.as_ref().and_then(|(p, _)| p.parent()).filter(|d| d.join("skeleton.json").is_file()).map(|d| (d.to_path_buf(), false));
        }
    }
    if out.is_empty() {
        return Err(Error::file(gt, "no ground-truth .npy clips"));
    }
    Ok(out)
}

/// The rest-pose features of a processed skeleton.
pub const TPOS_FILE: &str = "tpos_first_frame.npy";

/// Load and group everything, in evaluation order.
pub fn load_groups(opts: &EvalOptions) -> Result<(Vec<Group>, Vec<String>)> {
    let gt = gt_files(&opts.gt)?;
    let gen_all = npy_files(&opts.gen)?;
    if gen_all.is_empty() {
        return Err(Error::file(&opts.gen, "no generated .npy files"));
    }
    let mut names: Vec<&String> = gt.keys().collect();
    names.sort_by_key(|n| std::cmp::Reverse(n.len())); // longest prefix wins
    let mut gen: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
    for f in gen_all {
        let fname = file_name(&f);
        let owner = names.iter().find(|n| fname.starts_with(&format!("{n}_"))).map(|n| n.to_string()).unwrap_or_else(|| fname.split('_').next().unwrap_or("").to_string());
        gen.entry(owner).or_default().push(f);
    }
    let wanted: Vec<String> = match &opts.skeletons {
        Some(s) => s.clone(),
        None => gt.keys().filter(|k| gen.contains_key(*k)).cloned().collect(),
    };
    if wanted.is_empty() {
        return Err(Error::invalid(format!("no skeleton has both ground truth in {} and generated files in {}", opts.gt.display(), opts.gen.display())));
    }
    let mut warnings = Vec::new();
    let mut groups = Vec::new();
    for name in wanted {
        let Some(g) = gen.get(&name) else {
            warnings.push(format!("{name}: no generated files, skipped"));
            continue;
        };
        let gts = gt.get(&name).ok_or_else(|| Error::invalid(format!("skeleton '{name}' has no ground truth in {}", opts.gt.display())))?;
        // the quality figures from the forward kinematics of the clips' rotations where the skeleton is known
        let posing = match &gts.cond {
            Some((dir, certain)) => match crate::dataset::SkeletonCond::read(dir) {
                Ok(c) => Some(Posing::of(&c)),
                Err(e) if *certain => return Err(e),
                Err(e) => {
                    warnings.push(format!("{name}: {e}; quality figures from the position and velocity channels instead"));
                    None
                }
            },
            None => None,
        };
        let gen_posing = gen_skeleton(&opts.gen, &name, posing.as_ref())?.or_else(|| posing.clone());
        let load = |files: &[PathBuf], posing: Option<&Posing>| -> Result<Vec<Loaded>> {
            let v: Vec<Option<Loaded>> = files.par_iter().map(|f| Ok(load_clip(f, opts.mode, posing)?.map(|(j, c, k)| (f.clone(), j, c, k)))).collect::<Result<Vec<_>>>()?;
            Ok(v.into_iter().flatten().collect())
        };
        let (gtc, genc) = (load(&gts.files, posing.as_ref())?, load(g, gen_posing.as_ref())?);
        if gtc.is_empty() || genc.is_empty() {
            warnings.push(format!("{name}: no clip longer than {MIN_FRAMES} frames, skipped"));
            continue;
        }
        let nj = gtc[0].1;
        for (p, j, _, _) in gtc.iter().chain(&genc) {
            if *j != nj {
                return Err(Error::file(p, format!("{j} joints, but {} has {nj} (skeleton '{name}')", gtc[0].0.display())));
            }
        }
        for (p, _, c, _) in &genc {
            if c.frames < GLOBAL_TMIN {
                return Err(Error::file(p, format!("{} frames: generated clips need at least {GLOBAL_TMIN}", c.frames)));
            }
        }
        let gen_frames: usize = genc.iter().map(|x| x.2.frames).sum();
        let gt_frames: usize = gtc.iter().map(|x| x.2.frames).sum();
        if genc.iter().any(|x| x.2.frames != 120) || gt_frames * 2 > gen_frames {
            warnings.push(format!("{name}: not the official protocol (20 x 120-frame samples, 2 x GT frames <= generated frames)"));
        }
        let rig_height = match &gts.rest {
            Some((p, true)) => RigHeight { value: rest_pose_height(p, nj)?, source: p.display().to_string() },
            Some((p, false)) => match rest_pose_height(p, nj) {
                Ok(value) => RigHeight { value, source: p.display().to_string() },
                Err(e) => {
                    warnings.push(format!("{name}: {e}; rig height from the first ground-truth frame instead"));
                    RigHeight { value: first_frame_height(&gtc[0].3), source: format!("first frame of {}", gtc[0].0.display()) }
                }
            },
            None => {
                warnings.push(format!("{name}: no {TPOS_FILE} found for the rig height (give --gt a processed dataset); using the first frame of {}", file_name(&gtc[0].0)));
                RigHeight { value: first_frame_height(&gtc[0].3), source: format!("first frame of {}", gtc[0].0.display()) }
            }
        };
        if rig_height.value <= 0.0 {
            return Err(Error::file(&gtc[0].0, "the first frame has zero height: no rig height for the quality figures"));
        }
        let split = |v: Vec<Loaded>| -> (Vec<(PathBuf, Clip)>, Vec<Kinematics>) { v.into_iter().map(|(p, _, c, k)| ((p, c), k)).unzip() };
        let ((gt, gt_kin), (gen, gen_kin)) = (split(gtc), split(genc));
        let posed = posing.is_some();
        groups.push(Group { name, gt, gen, gt_kin, gen_kin, rig_height, posed });
    }
    if groups.is_empty() {
        return Err(Error::invalid("nothing to evaluate"));
    }
    Ok((groups, warnings))
}

/// The random choices of one skeleton's evaluation.
pub struct GroupDraws {
    pub gt_pairs: Vec<Vec<(usize, usize)>>,
    pub gen_pairs: Vec<(usize, usize)>,
    pub subsets: Vec<Vec<usize>>,
}

/// Take one skeleton's draws, in the official order.
pub fn draw_group(g: &Group, repetitions: usize, draws: &mut dyn Draws) -> Result<GroupDraws> {
    let gt_pairs = g.gt.iter().map(|c| draws.gt_pairs(c.1.frames)).collect::<Result<Vec<_>>>()?;
    let gen_pairs = g.gen.iter().map(|c| draws.gen_pair(c.1.frames)).collect::<Result<Vec<_>>>()?;
    let n_gt_frames: usize = g.gt.iter().map(|c| c.1.frames).sum();
    let sample_size = (n_gt_frames / 120 + 1).min(g.gen.len());
    let subsets = (0..repetitions).map(|_| draws.subset(g.gen.len(), sample_size)).collect::<Result<Vec<_>>>()?;
    Ok(GroupDraws { gt_pairs, gen_pairs, subsets })
}

/// Every frame cost the paper metrics need: per generated clip, its cost matrix against the concatenated GT
/// (row-major, generated frames x GT frames).
pub fn group_costs(g: &Group) -> Vec<Vec<f64>> {
    let gt: Vec<&Clip> = g.gt.iter().map(|x| &x.1).collect();
    let gt_cat = Clip::concat(&gt);
    g.gen.par_iter().map(|c| metrics::cost_matrix(&c.1, &gt_cat)).collect()
}

/// Evaluate one skeleton with its draws.
pub fn evaluate_group(g: &Group, d: &GroupDraws) -> Result<PerSample> {
    evaluate_group_with_costs(g, d, &group_costs(g))
}

/// The quality figures of one skeleton; `costs` (from [`group_costs`]) are reused in loc mode.
pub fn quality_group(g: &Group, mode: Mode, costs: Option<&[Vec<f64>]>, q: &QualityOptions) -> SkeletonQuality {
    let real: Vec<&Kinematics> = g.gt_kin.iter().collect();
    let gen: Vec<&Kinematics> = g.gen_kin.iter().collect();
    let mut out = quality::skeleton_quality(&real, &gen, g.rig_height.clone(), costs.filter(|_| mode == Mode::Loc && !g.posed), q);
    out.real_clips = g.gt.iter().map(|(p, _)| p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default()).collect();
    out
}

fn evaluate_group_with_costs(g: &Group, d: &GroupDraws, costs: &[Vec<f64>]) -> Result<PerSample> {
    let gt: Vec<&Clip> = g.gt.iter().map(|x| &x.1).collect();
    let gen: Vec<&Clip> = g.gen.iter().map(|x| &x.1).collect();
    let mut gt_intra = Vec::new();
    for (c, pairs) in gt.iter().zip(&d.gt_pairs) {
        for &(a, b) in pairs {
            gt_intra.push(avg_per_frame_dist(&c.slice(a, a + TMIN), &c.slice(b, b + TMIN)));
        }
    }
    let (gen_pairs, subsets) = (&d.gen_pairs, &d.subsets);
    let lt: usize = gt.iter().map(|c| c.frames).sum();
    let offsets: Vec<usize> = gt
        .iter()
        .scan(0, |o, c| {
            let v = *o;
            *o += c.frames;
            Some(v)
        })
        .collect();
    // Every frame cost the metrics need is in the matrices generated clip x concatenated GT (`costs`): local
    // diversity uses them whole, global diversity their column blocks, coverage their transposed blocks.
    let gt_mean = gt_intra.iter().sum::<f64>() / gt_intra.len().max(1) as f64;
    let per: Vec<(f64, f64, Vec<f64>)> = gen
        .par_iter()
        .zip(gen_pairs)
        .zip(costs)
        .map(|((c, &(a, b)), cm)| {
            let intra = avg_per_frame_dist(&c.slice(a, a + TMIN), &c.slice(b, b + TMIN));
            let local = DiagonalCost::from_costs(cm.clone(), c.frames, lt).perwindow(TMIN);
            let globals: Vec<f64> = gt
                .iter()
                .zip(&offsets)
                .map(|(t, &o)| {
                    let block: Vec<f64> = (0..c.frames).flat_map(|r| cm[r * lt + o..r * lt + o + t.frames].iter().copied()).collect();
                    DiagonalCost::from_costs(block, c.frames, t.frames).patched(GLOBAL_TMIN)
                })
                .collect();
            (intra, local, globals)
        })
        .collect();
    let n = gen.len();
    let inter: Vec<f64> = (0..n).map(|i| avg_per_frame_dist(gen[i], gen[(i + n - 1) % n])).collect();
    let coverage: Vec<f64> = subsets
        .par_iter()
        .map(|idx| {
            let cat_len: usize = idx.iter().map(|&i| gen[i].frames).sum();
            let (mut hits, mut total) = (0, 0);
            for (t, &o) in gt.iter().zip(&offsets) {
                // rows: this GT clip's frames; columns: the subset's frames, in subset order
                let mut block = Vec::with_capacity(t.frames * cat_len);
                for r in 0..t.frames {
                    for &i in idx {
                        let cm = &costs[i];
                        block.extend((0..gen[i].frames).map(|f| cm[f * lt + o + r]));
                    }
                }
                let dc = DiagonalCost::from_costs(block, t.frames, cat_len);
                let n = t.frames.saturating_sub(TMIN);
                hits += (0..n).filter(|&w| dc.best_window(w, TMIN) < COVERAGE_THRESHOLD).count();
                total += n;
            }
            hits as f64 / total.max(1) as f64
        })
        .collect();
    Ok(PerSample {
        gt_intra_div_dist: gt_intra,
        local_diversity: per.iter().map(|p| p.1).collect(),
        inter_diversity_dist: inter,
        intra_diversity_dist: per.iter().map(|p| p.0).collect(),
        intra_div_gt_diff: per.iter().map(|p| (p.0 - gt_mean).abs()).collect(),
        global_diversity: per.iter().map(|p| p.2.iter().copied().fold(f64::INFINITY, f64::min)).collect(),
        global_diversity_per_gt_clip: per.iter().map(|p| p.2.clone()).collect(),
        coverage_per_repetition: coverage,
    })
}

/// The official summary of per-sample values.
pub fn summarise(p: &PerSample) -> Summary {
    let mut s = Summary::new();
    let cov: Vec<f64> = p.coverage_per_repetition.iter().map(|v| v * 100.0).collect();
    s.insert("coverage".into(), stat(&cov));
    s.insert("global_diversity".into(), stat(&p.global_diversity));
    s.insert("local_diversity".into(), stat(&p.local_diversity));
    s.insert("inter_diversity_dist".into(), stat(&p.inter_diversity_dist));
    s.insert("intra_diversity_dist".into(), stat(&p.intra_diversity_dist));
    s.insert("gt_intra_diversity_dist".into(), stat(&p.gt_intra_div_dist));
    s.insert("intra_div_gt_diff".into(), stat(&p.intra_div_gt_diff));
    s
}

/// Run the whole evaluation, with the quality figures at their default threshold.
pub fn evaluate(opts: &EvalOptions) -> Result<EvalReport> {
    evaluate_with(opts, &QualityOptions::default())
}

/// Run the whole evaluation: the paper's metrics and the quality figures.
pub fn evaluate_with(opts: &EvalOptions, q: &QualityOptions) -> Result<EvalReport> {
    if !(q.threshold_rel.is_finite() && q.threshold_rel > 0.0) {
        return Err(Error::invalid(format!("the relative coverage threshold (--threshold-rel) must be a positive number, not {}", q.threshold_rel)));
    }
    crate::error::check_count("the number of coverage repetitions (--repetitions)", opts.repetitions as u64, 100_000)?;
    let (groups, warnings) = load_groups(opts)?;
    let mut draws: Box<dyn Draws> = match &opts.draws {
        Some(p) => Box::new(RecordedDraws::load(p)?),
        None => Box::new(SeededDraws::new(opts.seed)),
    };
    // The official code draws per character, in order, from one RNG pair: take all draws first (cheap),
    // then evaluate the skeletons in parallel.
    let all_draws = groups.iter().map(|g| draw_group(g, opts.repetitions, draws.as_mut())).collect::<Result<Vec<_>>>()?;
    let results = groups
        .par_iter()
        .zip(&all_draws)
        .map(|(g, d)| {
            let costs = group_costs(g);
            let p = evaluate_group_with_costs(g, d, &costs)?;
            Ok((p, quality_group(g, opts.mode, Some(&costs), q)))
        })
        .collect::<Result<Vec<_>>>()?;
    let mut per_sample = BTreeMap::new();
    let mut metrics = BTreeMap::new();
    let mut order = Vec::new();
    let mut qual = BTreeMap::new();
    for (g, (p, gq)) in groups.iter().zip(results) {
        metrics.insert(g.name.clone(), summarise(&p));
        per_sample.insert(g.name.clone(), p);
        qual.insert(g.name.clone(), gq);
        order.push(g.name.clone());
    }
    let mut fin = Summary::new();
    let keys: Vec<String> = metrics.values().next().map(|m| m.keys().cloned().collect()).unwrap_or_default();
    for k in keys {
        let means: Vec<f64> = order.iter().map(|n| metrics[n][&k].mean).collect();
        fin.insert(k, stat(&means));
    }
    metrics.insert("FINAL".into(), fin);
    let quality_final = quality::final_rows(&qual);
    Ok(EvalReport { metrics, per_sample, order, warnings, quality: qual, quality_final, quality_options: q.clone() })
}

/// The readable table `anytop eval` prints.
pub fn format_table(r: &EvalReport) -> String {
    let cols = ["coverage", "global_diversity", "local_diversity", "inter_diversity_dist", "intra_diversity_dist", "intra_div_gt_diff"];
    let heads = ["coverage %", "global div", "local div", "inter div", "intra div", "intra-GT diff"];
    let mut s = format!("{:<20}", "skeleton");
    for h in heads {
        s += &format!(" {h:>20}");
    }
    s.push('\n');
    for name in r.order.iter().chain(std::iter::once(&"FINAL".to_string())) {
        s += &format!("{name:<20}");
        for c in cols {
            let v = r.metrics[name][c];
            s += &format!(" {:>11.4} ±{:<7.4}", v.mean, v.std);
        }
        s.push('\n');
    }
    s
}

/// The quality table (after the paper's in `anytop eval`).
pub fn format_quality_table(r: &EvalReport) -> String {
    quality::format_quality(&r.order, &r.quality, &r.quality_final, r.quality_options.threshold_rel)
}

/// The per-clip table (`anytop eval --per-clip`): every real clip's coverage and distance per row.
pub fn format_per_clip_table(r: &EvalReport) -> String {
    quality::format_per_clip(&r.order, &r.quality)
}

/// JSON as the official `metrics_*.json`: `{skeleton or FINAL: {metric: {mean, std}}}`, plus the quality
/// figures under `"quality"`: `{threshold_rel, window, skeletons: {name: {rig_height, threshold_rel,
/// threshold, generated, floor, ceiling, real}}, FINAL: {row: figures}}` (`docs/formats.md`).
pub fn to_json(r: &EvalReport) -> serde_json::Value {
    let mut v = serde_json::to_value(&r.metrics).expect("json");
    v["quality"] = serde_json::json!({
        "threshold_rel": r.quality_options.threshold_rel,
        "window": TMIN,
        "skeletons": r.quality,
        "FINAL": r.quality_final,
    });
    v
}
