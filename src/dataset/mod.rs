//! Processed datasets: the directory `preprocess` writes and `augment` / `train` / `eval` read —
//! per-skeleton condition files, feature clips and the `dataset.json` manifest (see `docs/formats.md`).

pub mod merge;
pub mod preprocess;
pub mod recipe;

pub use preprocess::{preprocess, PreprocessOptions, PreprocessSummary};
pub use recipe::{Recipe, SkeletonRecipe};

use crate::error::{Error, Result};
use crate::io::{read_npy_f32, read_npy_i64, write_npy};
use crate::motion::FEATURE_LEN;
use ndarray::{Array1, Array2, Array3};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

pub const MANIFEST: &str = "dataset.json";

/// Everything the model needs to know about a skeleton (the reference's `cond[object_type]`).
#[derive(Clone, Debug, PartialEq)]
pub struct SkeletonCond {
    pub name: String,
    pub joint_names: Vec<String>,
    pub parents: Vec<i64>,
    /// `J x 3` world-aligned rest offsets (root entry = root position).
    pub offsets: Array2<f32>,
    /// `J x 13` features of the rest pose, not normalised.
    pub tpos_first_frame: Array2<f32>,
    /// `J x J` relation codes 0..5.
    pub joint_relations: Array2<f32>,
    /// `J x J` hop distances clipped at `d_max`.
    pub graph_distances: Array2<f32>,
    pub mean: Array2<f32>,
    /// Pooled std, without the `+1e-6` the model adds.
    pub std: Array2<f32>,
    pub kinematic_chains: Vec<Vec<usize>>,
    pub foot_joints: Vec<usize>,
    pub face_joints: [usize; 4],
}

/// `skeletons/<name>/skeleton.json`: the non-array parts of a [`SkeletonCond`].
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SkeletonMeta {
    pub name: String,
    pub joint_names: Vec<String>,
    /// Cleaned joint names (the text given to the joint-name encoder), reference §3.8.
    pub joint_texts: Vec<String>,
    pub kinematic_chains: Vec<Vec<usize>>,
    pub foot_joints: Vec<usize>,
    pub face_joints: [usize; 4],
}

impl SkeletonMeta {
    /// Every joint index (face and foot joints, kinematic chains) names one of `nj` joints.
    fn check_indices(&self, nj: usize) -> std::result::Result<(), String> {
        if nj < 2 {
            return Err(format!("{nj} joints: a skeleton needs at least two"));
        }
        if self.joint_texts.len() != nj {
            return Err(format!("{} joint_texts for {nj} joint_names", self.joint_texts.len()));
        }
        let check = |what: &str, v: &[usize]| match v.iter().find(|&&j| j >= nj) {
            Some(j) => Err(format!("{what} lists joint {j}, but the skeleton has {nj} joints")),
            None => Ok(()),
        };
        check("face_joints", &self.face_joints)?;
        check("foot_joints", &self.foot_joints)?;
        for c in &self.kinematic_chains {
            check("kinematic_chains", c)?;
        }
        Ok(())
    }
}

impl SkeletonCond {
    pub fn num_joints(&self) -> usize {
        self.parents.len()
    }

    /// The rest offsets as f64 vectors (what forward kinematics and the decoders take).
    pub fn rest_offsets(&self) -> Vec<[f64; 3]> {
        self.offsets.rows().into_iter().map(|r| [r[0] as f64, r[1] as f64, r[2] as f64]).collect()
    }

    /// Write the condition files into `dir`; returns their paths.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        let parents = dir.join("parents.npy");
        write_npy(&parents, &Array1::from(self.parents.clone()))?;
        let mut files = vec![parents];
        let arrays = [
            ("offsets.npy", &self.offsets),
            ("tpos_first_frame.npy", &self.tpos_first_frame),
            ("joint_relations.npy", &self.joint_relations),
            ("joints_graph_dist.npy", &self.graph_distances),
            ("mean.npy", &self.mean),
            ("std.npy", &self.std),
        ];
        for (name, a) in arrays {
            let p = dir.join(name);
            write_npy(&p, a)?;
            files.push(p);
        }
        let meta = SkeletonMeta {
            name: self.name.clone(),
            joint_texts: self.joint_names.iter().map(|n| crate::skeleton::clean_joint_name(n)).collect(),
            joint_names: self.joint_names.clone(),
            kinematic_chains: self.kinematic_chains.clone(),
            foot_joints: self.foot_joints.clone(),
            face_joints: self.face_joints,
        };
        let json = serde_json::to_string_pretty(&meta).expect("serialisable");
        let meta_path = dir.join("skeleton.json");
        crate::io::write_atomic(&meta_path, json.as_bytes())?;
        files.push(meta_path);
        Ok(files)
    }

    pub fn read(dir: &Path) -> Result<SkeletonCond> {
        let meta_path = dir.join("skeleton.json");
        let text = std::fs::read_to_string(&meta_path).map_err(|e| Error::io(&meta_path, e))?;
        let meta: SkeletonMeta = serde_json::from_str(&text).map_err(|e| Error::codec(&meta_path, "invalid skeleton.json", e))?;
        let nj = meta.joint_names.len();
        let p = dir.join("parents.npy");
        let parents: Vec<i64> = read_npy_i64(&p)?.into_iter().collect();
        if parents.len() != nj {
            return Err(Error::file(&p, format!("{} parents for the {nj} joint names of {}", parents.len(), meta_path.display())));
        }
        crate::skeleton::validate_parents(&parents).map_err(|e| e.in_file(&p))?;
        meta.check_indices(nj).map_err(|msg| Error::file(&meta_path, msg))?;
        let mat = |name: &str, cols: usize| -> Result<Array2<f32>> {
            let path = dir.join(name);
            let a = read_npy_f32(&path)?;
            crate::io::check_shape(&path, a.shape(), &[Some(nj), Some(cols)], name)?;
            crate::io::check_finite(&path, a.as_slice().unwrap_or(&[]))?;
            Ok(a.into_dimensionality().expect("checked"))
        };
        // relation codes 0..5 and hop distances: small non-negative integers
        let codes = |name: &str, max: f32| -> Result<Array2<f32>> {
            let a = mat(name, nj)?;
            if let Some((i, v)) = a.iter().enumerate().find(|(_, &v)| v < 0.0 || v > max || v.fract() != 0.0) {
                return Err(Error::file(dir.join(name), format!("entry {} is {v}: expected an integer between 0 and {max}", i)));
            }
            Ok(a)
        };
        Ok(SkeletonCond {
            name: meta.name,
            joint_names: meta.joint_names,
            parents,
            offsets: mat("offsets.npy", 3)?,
            tpos_first_frame: mat("tpos_first_frame.npy", FEATURE_LEN)?,
            joint_relations: codes("joint_relations.npy", 5.0)?,
            graph_distances: codes("joints_graph_dist.npy", nj as f32)?,
            mean: mat("mean.npy", FEATURE_LEN)?,
            std: mat("std.npy", FEATURE_LEN)?,
            kinematic_chains: meta.kinematic_chains,
            foot_joints: meta.foot_joints,
            face_joints: meta.face_joints,
        })
    }
}

/// One feature clip in the manifest.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ClipEntry {
    /// Path relative to the dataset directory (`motions/<skeleton>_<clip>_<k>.npy`).
    pub file: String,
    /// Source BVH (as given on the command line) and the frame range used, `[begin, end)` in source frames.
    pub source: String,
    pub source_frames: [usize; 2],
    /// Number of feature frames (`end - begin - 1`).
    pub frames: usize,
}

/// One skeleton in the manifest.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct SkeletonEntry {
    pub name: String,
    /// Directory of the condition files, relative to the dataset directory.
    pub dir: String,
    pub num_joints: usize,
    pub fps: f64,
    pub source_fps: f64,
    pub rest_pose: String,
    /// How the rest pose was chosen: `explicit`, `recipe`, `tpos-name`, `idle-clip`, `first-file`.
    pub rest_pose_rule: String,
    pub rest_pose_used_for_training: bool,
    pub face_joints: [String; 4],
    pub foot_joints: Vec<String>,
    pub scale: f64,
    pub ground_height: f64,
    pub root_xz: [f64; 3],
    pub ik_iterations: usize,
    pub ik_final_error: f64,
    pub zero_variance: bool,
    pub clips: Vec<ClipEntry>,
    /// Augmentation that produced this skeleton (`augment`), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub augmentation: Option<String>,
}

/// `dataset.json`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format: String,
    pub feature_layout_version: u32,
    pub code_version: String,
    /// Every parameter `preprocess` used.
    pub parameters: serde_json::Value,
    pub skeletons: Vec<SkeletonEntry>,
    pub warnings: Vec<String>,
}

impl Manifest {
    pub fn read(dir: &Path) -> Result<Manifest> {
        let p = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&p).map_err(|e| Error::io(&p, e))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| Error::codec(&p, "invalid dataset manifest", e))?;
        if m.feature_layout_version != crate::FEATURE_LAYOUT_VERSION {
            return Err(Error::file(&p, format!("feature layout version {} (this build reads {}): re-run preprocess", m.feature_layout_version, crate::FEATURE_LAYOUT_VERSION)));
        }
        m.check_paths().map_err(|msg| Error::file(&p, msg))?;
        Ok(m)
    }

    /// Every skeleton folder and clip file is a path inside the dataset (relative, no `..`), and skeleton
    /// names are unique.
    fn check_paths(&self) -> std::result::Result<(), String> {
        let inside = |p: &str| {
            let p = Path::new(p);
            !p.as_os_str().is_empty() && p.components().all(|c| matches!(c, std::path::Component::Normal(_)))
        };
        let q = |s: &str| crate::error::excerpt(s, 80);
        let mut names = std::collections::BTreeSet::new();
        for s in &self.skeletons {
            if !names.insert(s.name.as_str()) {
                return Err(format!("skeleton '{}' is listed twice", q(&s.name)));
            }
            if !inside(&s.dir) {
                return Err(format!("skeleton '{}': dir '{}' is not a folder inside the dataset", q(&s.name), q(&s.dir)));
            }
            if let Some(c) = s.clips.iter().find(|c| !inside(&c.file)) {
                return Err(format!("skeleton '{}': clip file '{}' is not a file inside the dataset", q(&s.name), q(&c.file)));
            }
        }
        Ok(())
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        let json = serde_json::to_string_pretty(self).expect("serialisable");
        crate::io::write_atomic(&dir.join(MANIFEST), json.as_bytes())
    }
}

/// A processed dataset loaded in memory.
#[derive(Clone, Debug)]
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub skeletons: Vec<SkeletonCond>,
    /// Per skeleton, its clips `(F, J, 13)`.
    pub motions: Vec<Vec<Array3<f32>>>,
}

impl Dataset {
    pub fn load(dir: &Path) -> Result<Dataset> {
        let manifest = Manifest::read(dir)?;
        let mut skeletons = Vec::new();
        let mut motions = Vec::new();
        for s in &manifest.skeletons {
            let cond = SkeletonCond::read(&dir.join(&s.dir))?;
            let nj = cond.num_joints();
            let mut clips = Vec::new();
            for c in &s.clips {
                let p = dir.join(&c.file);
                let a = read_npy_f32(&p)?;
                crate::io::check_shape(&p, a.shape(), &[None, Some(nj), Some(FEATURE_LEN)], "motion clip")?;
                crate::io::check_finite(&p, a.as_slice().unwrap_or(&[]))?;
                clips.push(a.into_dimensionality().expect("checked"));
            }
            skeletons.push(cond);
            motions.push(clips);
        }
        Ok(Dataset { dir: dir.to_path_buf(), manifest, skeletons, motions })
    }
}

/// `Vec<f64>` of `rows x cols` → f32 array.
pub(crate) fn to_array2(v: &[f64], rows: usize, cols: usize) -> Array2<f32> {
    Array2::from_shape_vec((rows, cols), v.iter().map(|&x| x as f32).collect()).expect("shape")
}
