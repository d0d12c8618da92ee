//! Topology augmentation (`anytop-reference.md` §2.11): removing end-effector chains' last joints and
//! inserting a joint at the midpoint of an edge, with every per-joint array kept consistent and the
//! topology (relations, distances, chains) recomputed. Used online by `train` and offline by `augment`.
//!
//! Deviation from the reference, on purpose: it writes `relations[p,p] = 5` into the *shared* input array
//! (so the mutation leaks into later samples) and never recomputes relations after a removal, so a parent
//! that loses two leaf children is not marked an end effector. Here inputs are never mutated and the
//! topology is recomputed from the new parents, which gives the reference's numbers in every other case.

use crate::dataset::{ClipEntry, Dataset, Manifest, SkeletonCond, SkeletonEntry};
use crate::error::{Error, Result};
use crate::motion::{compute_stats, FEATURE_LEN};
use crate::skeleton::{self, ChainPolicy};
use ndarray::{s, Array2, Array3, Axis};
use rand::seq::{IndexedRandom, SliceRandom};
use rand::{Rng, SeedableRng};

/// Which augmentation.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Remove,
    Add,
}

/// The 6D identity rotation.
pub const IDENTITY_6D: [f32; 6] = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0];

/// Everything per-joint that an augmentation must keep consistent.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub name: String,
    pub joint_names: Vec<String>,
    pub parents: Vec<i64>,
    /// `F x J x 13`, not normalised.
    pub motion: Array3<f32>,
    pub tpos: Array2<f32>,
    pub offsets: Array2<f32>,
    pub mean: Array2<f32>,
    pub std: Array2<f32>,
    /// Joint-name embeddings `J x E`, when present.
    pub name_embeddings: Option<Array2<f32>>,
    /// Foot-contact candidates (never removed).
    pub foot_joints: Vec<usize>,
}

/// Topology of a sample, recomputed after an augmentation.
#[derive(Clone, Debug, PartialEq)]
pub struct Topology {
    pub relations: Vec<u8>,
    pub distances: Vec<u16>,
    pub chains: Vec<Vec<usize>>,
}

pub fn topology(parents: &[i64], d_max: usize) -> Topology {
    Topology {
        relations: skeleton::joint_relations(parents),
        distances: skeleton::graph_distances(parents, d_max),
        chains: skeleton::kinematic_chains(parents, ChainPolicy::HFirst),
    }
}

/// Removal candidates, in the reference's order: the last joint of each kinematic chain (h_first) that is
/// not a foot joint and never has contact in `motion`.
pub fn removal_candidates(sample: &Sample) -> Vec<usize> {
    let chains = skeleton::kinematic_chains(&sample.parents, ChainPolicy::HFirst);
    let nf = sample.motion.shape()[0];
    chains.iter().filter_map(|c| c.last().copied()).filter(|&j| j != 0 && !sample.foot_joints.contains(&j)).filter(|&j| (0..nf).all(|f| sample.motion[[f, j, 12]] <= 0.0)).collect()
}

/// Insertion candidates: non-root joints with exactly one child whose parent is not the root.
pub fn insertion_candidates(parents: &[i64]) -> Vec<usize> {
    let ch = skeleton::children_of(parents);
    (1..parents.len()).filter(|&j| parents[j] > 0 && ch[j].len() == 1).collect()
}

fn keep_rows(a: &Array2<f32>, keep: &[usize]) -> Array2<f32> {
    a.select(Axis(0), keep)
}

/// Remove the given joints (each must be a leaf). Returns a new sample; the input is untouched.
pub fn remove_joints(sample: &Sample, remove: &[usize]) -> Result<Sample> {
    let nj = sample.parents.len();
    let ch = skeleton::children_of(&sample.parents);
    for &j in remove {
        if j == 0 || j >= nj {
            return Err(Error::invalid(format!("cannot remove joint {j} of {nj}")));
        }
        if ch[j].iter().any(|c| !remove.contains(c)) {
            return Err(Error::invalid(format!("joint {j} ('{}') has children: only leaves can be removed", sample.joint_names[j])));
        }
    }
    let keep: Vec<usize> = (0..nj).filter(|j| !remove.contains(j)).collect();
    let mut new_index = vec![-1i64; nj];
    for (k, &j) in keep.iter().enumerate() {
        new_index[j] = k as i64;
    }
    let parents = keep.iter().map(|&j| if sample.parents[j] < 0 { -1 } else { new_index[sample.parents[j] as usize] }).collect();
    Ok(Sample {
        name: sample.name.clone(),
        joint_names: keep.iter().map(|&j| sample.joint_names[j].clone()).collect(),
        parents,
        motion: sample.motion.select(Axis(1), &keep),
        tpos: keep_rows(&sample.tpos, &keep),
        offsets: keep_rows(&sample.offsets, &keep),
        mean: keep_rows(&sample.mean, &keep),
        std: keep_rows(&sample.std, &keep),
        name_embeddings: sample.name_embeddings.as_ref().map(|e| keep_rows(e, &keep)),
        foot_joints: sample.foot_joints.iter().filter(|j| !remove.contains(j)).map(|&j| new_index[j] as usize).collect(),
    })
}

/// Per-joint feature row of the inserted joint: the mean of `p` and `j`, except the rotation (the bone
/// p→new keeps j's old rotation) and the contact (j's); `j`'s own rotation becomes the identity.
fn insert_feature_rows(rows: &mut Array2<f32>, p: usize, j: usize) {
    // rows: J x 13 view for one frame, already with the new row inserted at j (old j at j+1, p unchanged)
    let old_j = j + 1;
    for c in 0..FEATURE_LEN {
        let v = match c {
            3..=8 => rows[[old_j, c]],
            12 => rows[[old_j, c]],
            _ => 0.5 * (rows[[p, c]] + rows[[old_j, c]]),
        };
        rows[[j, c]] = v;
    }
    for (k, v) in IDENTITY_6D.iter().enumerate() {
        rows[[old_j, 3 + k]] = *v;
    }
}

fn insert_row(a: &Array2<f32>, j: usize, row: ndarray::ArrayView1<f32>) -> Array2<f32> {
    let mut out = Array2::zeros((a.nrows() + 1, a.ncols()));
    out.slice_mut(s![..j, ..]).assign(&a.slice(s![..j, ..]));
    out.row_mut(j).assign(&row);
    out.slice_mut(s![j + 1.., ..]).assign(&a.slice(s![j.., ..]));
    out
}

/// Insert a joint between joint `j` and its parent (see [`insertion_candidates`]).
pub fn insert_joint(sample: &Sample, j: usize) -> Result<Sample> {
    let nj = sample.parents.len();
    if !insertion_candidates(&sample.parents).contains(&j) {
        return Err(Error::invalid(format!("joint {j} cannot take an inserted parent (needs exactly one child and a non-root parent)")));
    }
    let p = sample.parents[j] as usize;
    let mut parents = Vec::with_capacity(nj + 1);
    for (k, &q) in sample.parents.iter().enumerate() {
        if k == j {
            parents.push(p as i64);
        }
        let q2 = if k == j {
            j as i64
        } else if q >= j as i64 {
            q + 1
        } else {
            q
        };
        parents.push(q2);
    }
    let mut names = sample.joint_names.clone();
    names.insert(j, format!("{}_mid", sample.joint_names[j]));
    let nf = sample.motion.shape()[0];
    let mut motion = Array3::zeros((nf, nj + 1, FEATURE_LEN));
    for f in 0..nf {
        let frame = sample.motion.index_axis(Axis(0), f).to_owned();
        let mut rows = insert_row(&frame, j, frame.row(j));
        insert_feature_rows(&mut rows, p, j);
        motion.index_axis_mut(Axis(0), f).assign(&rows);
    }
    let mut tpos = insert_row(&sample.tpos, j, sample.tpos.row(j));
    insert_feature_rows(&mut tpos, p, j);
    let mut mean = insert_row(&sample.mean, j, sample.mean.row(j));
    insert_feature_rows(&mut mean, p, j);
    let std = insert_row(&sample.std, j, sample.std.row(j));
    let half = sample.offsets.row(j).mapv(|v| v / 2.0);
    let mut offsets = insert_row(&sample.offsets, j, half.view());
    offsets.row_mut(j + 1).assign(&half);
    let name_embeddings = sample.name_embeddings.as_ref().map(|e| {
        let mid = (&e.row(p) + &e.row(j)).mapv(|v| v / 2.0);
        insert_row(e, j, mid.view())
    });
    let foot_joints = sample.foot_joints.iter().map(|&k| if k >= j { k + 1 } else { k }).collect();
    Ok(Sample { name: sample.name.clone(), joint_names: names, parents, motion, tpos, offsets, mean, std, name_embeddings, foot_joints })
}

/// One random augmentation as in training: kind uniform over {none, remove, add}; removal rate from
/// {0.1, 0.2, 0.3} of the candidates (rounded down, as the reference — often 0; `min_one` removes at least one
/// when there is a candidate). Returns the sample and a description (`remove[38]`, `add23`, `none`).
pub fn random_augment<R: Rng>(sample: &Sample, kinds: &[Kind], allow_none: bool, min_one: bool, rng: &mut R) -> Result<(Sample, String)> {
    let n_choices = kinds.len() + allow_none as usize;
    let pick = rng.random_range(0..n_choices);
    if allow_none && pick == kinds.len() {
        return Ok((sample.clone(), "none".into()));
    }
    match kinds[pick] {
        Kind::Remove => {
            let cand = removal_candidates(sample);
            let rate = *[0.1f64, 0.2, 0.3].choose(rng).expect("non-empty");
            let mut n = (cand.len() as f64 * rate).floor() as usize;
            if min_one && n == 0 && !cand.is_empty() {
                n = 1;
            }
            let mut chosen: Vec<usize> = cand.choose_multiple(rng, n).copied().collect();
            chosen.sort_unstable_by(|a, b| b.cmp(a));
            let s = remove_joints(sample, &chosen)?;
            Ok((s, format!("remove{chosen:?}")))
        }
        Kind::Add => {
            let cand = insertion_candidates(&sample.parents);
            let Some(&j) = cand.choose(rng) else { return Ok((sample.clone(), "none".into())) };
            Ok((insert_joint(sample, j)?, format!("add{j}")))
        }
    }
}

/// Safe file-name form of a description: `remove[38, 39]` → `remove-38-39`.
fn slug(desc: &str) -> String {
    let mut out = String::new();
    for c in desc.chars() {
        if c.is_ascii_alphanumeric() {
            out.push(c);
        } else if !out.ends_with('-') {
            out.push('-');
        }
    }
    out.trim_matches('-').to_string()
}

/// `anytop augment`: write a dataset holding the originals plus `variants` augmented skeletons per skeleton
/// (all clips of a skeleton share one augmentation; removal candidates must be contact-free in every clip;
/// at least one joint is removed). Statistics of variants are recomputed from their clips.
pub fn augment_dataset(data: &std::path::Path, out: &std::path::Path, variants: usize, kinds: &[Kind], seed: u64) -> Result<Vec<String>> {
    if kinds.is_empty() {
        return Err(Error::invalid("no augmentation kind selected"));
    }
    crate::error::check_count("--variants", variants as u64, 10_000)?;
    let ds = Dataset::load(data)?;
    let d_max = ds.manifest.parameters.get("d_max").and_then(|v| v.as_u64()).unwrap_or(skeleton::DEFAULT_D_MAX as u64) as usize;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut conds: Vec<SkeletonCond> = ds.skeletons.clone();
    let mut clips: Vec<Vec<Array3<f32>>> = ds.motions.clone();
    let mut entries: Vec<SkeletonEntry> = ds.manifest.skeletons.clone();
    let mut report = Vec::new();
    for (si, cond) in ds.skeletons.iter().enumerate() {
        // all clips concatenated along time so removal candidates see every clip's contacts
        let views: Vec<_> = ds.motions[si].iter().map(|c| c.view()).collect();
        let all = ndarray::concatenate(Axis(0), &views).map_err(|e| Error::invalid(format!("{}: {e}", cond.name)))?;
        let base = Sample {
            name: cond.name.clone(),
            joint_names: cond.joint_names.clone(),
            parents: cond.parents.clone(),
            motion: all,
            tpos: cond.tpos_first_frame.clone(),
            offsets: cond.offsets.clone(),
            mean: cond.mean.clone(),
            std: cond.std.clone(),
            name_embeddings: None,
            foot_joints: cond.foot_joints.clone(),
        };
        let mut seen = std::collections::BTreeSet::new();
        for _ in 0..variants {
            let mut order = kinds.to_vec();
            order.shuffle(&mut rng);
            let (aug, desc) = random_augment(&base, &order[..1], false, true, &mut rng)?;
            if desc == "none" || desc == "remove[]" || !seen.insert(desc.clone()) {
                continue;
            }
            let name = format!("{}-{}", cond.name, slug(&desc));
            // split the concatenated motion back into clips
            let mut pieces = Vec::new();
            let mut start = 0;
            for c in &ds.motions[si] {
                let n = c.shape()[0];
                pieces.push(aug.motion.slice(s![start..start + n, .., ..]).to_owned());
                start += n;
            }
            let flat: Vec<Vec<f64>> = pieces.iter().map(|p| p.iter().map(|&v| v as f64).collect()).collect();
            let refs: Vec<&[f64]> = flat.iter().map(|v| v.as_slice()).collect();
            let nj = aug.parents.len();
            let stats = compute_stats(&refs, nj);
            let topo = topology(&aug.parents, d_max);
            let new_cond = SkeletonCond {
                name: name.clone(),
                joint_names: aug.joint_names.clone(),
                parents: aug.parents.clone(),
                offsets: aug.offsets.clone(),
                tpos_first_frame: aug.tpos.clone(),
                joint_relations: Array2::from_shape_vec((nj, nj), topo.relations.iter().map(|&v| v as f32).collect()).expect("shape"),
                graph_distances: Array2::from_shape_vec((nj, nj), topo.distances.iter().map(|&v| v as f32).collect()).expect("shape"),
                mean: Array2::from_shape_vec((nj, FEATURE_LEN), stats.mean.iter().map(|&v| v as f32).collect()).expect("shape"),
                std: Array2::from_shape_vec((nj, FEATURE_LEN), stats.std.iter().map(|&v| v as f32).collect()).expect("shape"),
                kinematic_chains: topo.chains,
                foot_joints: aug.foot_joints.clone(),
                face_joints: remap_face(cond, &aug),
            };
            let mut entry = entries[si].clone();
            entry.name = name.clone();
            entry.dir = format!("skeletons/{name}");
            entry.num_joints = nj;
            entry.augmentation = Some(format!("{}__{}", cond.name, desc));
            entry.foot_joints = aug.foot_joints.iter().map(|&j| aug.joint_names[j].clone()).collect();
            entry.zero_variance = stats.zero_variance;
            entry.clips = entries[si].clips.iter().enumerate().map(|(k, c)| ClipEntry { file: format!("motions/{name}_{}.npy", k + 1), ..c.clone() }).collect();
            report.push(format!("{:<24} {:>4} -> {:>4} joints  {}", cond.name, cond.num_joints(), nj, desc));
            conds.push(new_cond);
            clips.push(pieces);
            entries.push(entry);
        }
    }
    let manifest = Manifest { skeletons: entries, ..ds.manifest.clone() };
    crate::dataset::preprocess::write_dataset(out, &manifest, conds.iter().zip(clips.iter()))?;
    Ok(report)
}

/// Face joints of an augmented skeleton, found again by name.
fn remap_face(orig: &SkeletonCond, aug: &Sample) -> [usize; 4] {
    orig.face_joints.map(|j| aug.joint_names.iter().position(|n| *n == orig.joint_names[j]).unwrap_or(0))
}
