//! `anytop merge`: several processed datasets → one, so that a model can train on corpora that need
//! different recipes (each corpus is preprocessed with its own recipe, then merged).
//!
//! Skeletons keep their names; when a later dataset has a skeleton of a name already taken, it is renamed
//! `<dataset folder>-<name>` (and its clips follow). Cached name embeddings are carried over when every
//! input was preprocessed with the same `--text-encoder`.

use super::{Dataset, Manifest, SkeletonCond, MANIFEST};
use crate::error::{Error, Result};
use ndarray::{Array2, Array3};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

/// What `merge` did: per input, the skeletons taken and those renamed.
#[derive(Debug)]
pub struct MergeSummary {
    pub out: PathBuf,
    pub skeletons: usize,
    pub clips: usize,
    /// `(input dataset, old name, new name)`.
    pub renamed: Vec<(PathBuf, String, String)>,
}

/// Merge the datasets in `inputs` (in order) into `out` (written atomically).
pub fn merge(inputs: &[PathBuf], out: &Path) -> Result<MergeSummary> {
    if inputs.is_empty() {
        return Err(Error::invalid("merge needs at least one input dataset"));
    }
    let datasets: Vec<Dataset> = inputs.iter().map(|d| Dataset::load(d)).collect::<Result<_>>()?;
    let encoders: Vec<Option<&serde_json::Value>> = datasets.iter().map(|d| d.manifest.parameters.get("text_encoder").filter(|v| !v.is_null())).collect();
    let common_encoder = encoders[0].filter(|e| encoders.iter().all(|o| o == &Some(*e))).cloned();

    let mut taken = BTreeSet::new();
    let mut files = BTreeSet::new();
    let mut entries = Vec::new();
    let mut conds: Vec<SkeletonCond> = Vec::new();
    let mut clips: Vec<Vec<Array3<f32>>> = Vec::new();
    let mut extra: Vec<(String, Array2<f32>)> = Vec::new();
    let mut renamed = Vec::new();
    let mut warnings = Vec::new();
    for (input, ds) in inputs.iter().zip(&datasets) {
        let tag = input.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "dataset".into());
        warnings.extend(ds.manifest.warnings.iter().map(|w| format!("{tag}: {w}")));
        for ((cond, motions), entry) in ds.skeletons.iter().zip(&ds.motions).zip(&ds.manifest.skeletons) {
            let mut name = cond.name.clone();
            if taken.contains(&name) {
                name = format!("{tag}-{}", cond.name);
                if taken.contains(&name) {
                    return Err(Error::file(input.join(MANIFEST), format!("skeleton '{}' clashes with one already merged, also as '{name}'", cond.name)));
                }
                renamed.push((input.clone(), cond.name.clone(), name.clone()));
            }
            taken.insert(name.clone());
            let mut e = entry.clone();
            e.name = name.clone();
            e.dir = format!("skeletons/{name}");
            for c in &mut e.clips {
                let base = Path::new(&c.file).file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                c.file = if name == cond.name { format!("motions/{base}") } else { format!("motions/{tag}-{base}") };
                c.source = format!("{tag}: {}", c.source);
                if !files.insert(c.file.clone()) {
                    return Err(Error::file(input.join(MANIFEST), format!("clip file '{}' clashes with one already merged", c.file)));
                }
            }
            if common_encoder.is_some() {
                let p = input.join(&entry.dir).join("name_embeddings.npy");
                if p.exists() {
                    let a = crate::io::read_npy_f32(&p)?;
                    crate::io::check_shape(&p, a.shape(), &[Some(cond.num_joints()), None], "name embeddings")?;
                    extra.push((format!("{}/name_embeddings.npy", e.dir), a.into_dimensionality().expect("checked")));
                }
            }
            let mut c = cond.clone();
            c.name = name;
            conds.push(c);
            clips.push(motions.clone());
            entries.push(e);
        }
    }
    let manifest = Manifest {
        format: datasets[0].manifest.format.clone(),
        feature_layout_version: crate::FEATURE_LAYOUT_VERSION,
        code_version: env!("CARGO_PKG_VERSION").to_string(),
        parameters: serde_json::json!({
            "merged_from": inputs.iter().zip(&datasets).map(|(p, d)| serde_json::json!({"dataset": p.display().to_string(), "parameters": d.manifest.parameters})).collect::<Vec<_>>(),
            "text_encoder": common_encoder,
        }),
        skeletons: entries,
        warnings,
    };
    let n_clips = manifest.skeletons.iter().map(|s| s.clips.len()).sum();
    super::preprocess::write_dataset_with(out, &manifest, conds.iter().zip(&clips), &extra)?;
    Ok(MergeSummary { out: out.to_path_buf(), skeletons: conds.len(), clips: n_clips, renamed })
}
