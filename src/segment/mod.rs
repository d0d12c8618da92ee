//! `segment`: temporal segmentation of a motion from its diffusion features (§6.1 of the paper): per-frame
//! DIFT features (joint means; paper: t = 3, layer 1) → PCA → k-means (k-means++ seeding, several seeded
//! restarts, the lowest inertia wins) → one label per frame, and the runs of equal labels as segments.
//! The reference code has no segmentation (its Monkey labels are hand-coded); this follows the paper.
//!
//! PCA and k-means are written here (about 100 lines): `linfa` 0.8 depends on ndarray 0.16 while the
//! project uses 0.17 (see docs/dependencies.md).

use crate::error::{Error, Result};
use ndarray::{s, Array1, Array2, Axis};
use rand::{Rng, SeedableRng};
use serde::Serialize;

/// Eigen-decomposition of a symmetric matrix (cyclic Jacobi): eigenvalues descending, eigenvectors as columns.
pub fn symmetric_eigen(a: &Array2<f64>) -> (Array1<f64>, Array2<f64>) {
    let n = a.nrows();
    let mut m = a.clone();
    let mut v = Array2::<f64>::eye(n);
    for _sweep in 0..100 {
        let off: f64 = (0..n).flat_map(|i| (0..n).filter(move |&j| j != i).map(move |j| (i, j))).map(|(i, j)| m[[i, j]] * m[[i, j]]).sum();
        let scale: f64 = m.iter().map(|x| x * x).sum::<f64>().max(1e-300);
        if off <= 1e-22 * scale {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = m[[p, q]];
                if apq.abs() < 1e-300 {
                    continue;
                }
                let theta = (m[[q, q]] - m[[p, p]]) / (2.0 * apq);
                let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
                let t = if theta == 0.0 { 1.0 } else { t };
                let c = 1.0 / (t * t + 1.0).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (mkp, mkq) = (m[[k, p]], m[[k, q]]);
                    m[[k, p]] = c * mkp - s * mkq;
                    m[[k, q]] = s * mkp + c * mkq;
                }
                for k in 0..n {
                    let (mpk, mqk) = (m[[p, k]], m[[q, k]]);
                    m[[p, k]] = c * mpk - s * mqk;
                    m[[q, k]] = s * mpk + c * mqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (v[[k, p]], v[[k, q]]);
                    v[[k, p]] = c * vkp - s * vkq;
                    v[[k, q]] = s * vkp + c * vkq;
                }
            }
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| m[[j, j]].partial_cmp(&m[[i, i]]).unwrap_or(std::cmp::Ordering::Equal));
    let vals = Array1::from_iter(order.iter().map(|&i| m[[i, i]]));
    let mut vecs = Array2::zeros((n, n));
    for (c, &i) in order.iter().enumerate() {
        vecs.column_mut(c).assign(&v.column(i));
    }
    (vals, vecs)
}

/// Project the rows of `x: (N, D)` (centred) onto its first `dims` principal components; also returns
/// the fraction of the variance they explain.
pub fn pca(x: &Array2<f32>, dims: usize) -> (Array2<f64>, f64) {
    let x = x.mapv(|v| v as f64);
    let mean = x.mean_axis(Axis(0)).expect("rows > 0");
    let xc = &x - &mean;
    let n = x.nrows().max(2) as f64;
    let cov = xc.t().dot(&xc) / (n - 1.0);
    let (vals, vecs) = symmetric_eigen(&cov);
    let dims = dims.clamp(1, vals.len());
    let total: f64 = vals.iter().map(|v| v.max(0.0)).sum::<f64>().max(1e-300);
    let kept: f64 = vals.iter().take(dims).map(|v| v.max(0.0)).sum();
    (xc.dot(&vecs.slice(s![.., ..dims])), kept / total)
}

fn sq_dist(a: ndarray::ArrayView1<f64>, b: ndarray::ArrayView1<f64>) -> f64 {
    a.iter().zip(b.iter()).map(|(x, y)| (x - y) * (x - y)).sum()
}

/// One k-means run from a k-means++ initialisation: labels and inertia.
fn kmeans_once(x: &Array2<f64>, k: usize, rng: &mut impl Rng) -> (Vec<usize>, f64) {
    let n = x.nrows();
    let mut centres = Array2::zeros((k, x.ncols()));
    centres.row_mut(0).assign(&x.row(rng.random_range(0..n)));
    let mut d2: Vec<f64> = (0..n).map(|i| sq_dist(x.row(i), centres.row(0))).collect();
    for c in 1..k {
        let total: f64 = d2.iter().sum();
        let pick = if total <= 0.0 {
            rng.random_range(0..n)
        } else {
            let mut r = rng.random::<f64>() * total;
            let mut idx = n - 1;
            for (i, &d) in d2.iter().enumerate() {
                if r < d {
                    idx = i;
                    break;
                }
                r -= d;
            }
            idx
        };
        centres.row_mut(c).assign(&x.row(pick));
        for i in 0..n {
            d2[i] = d2[i].min(sq_dist(x.row(i), centres.row(c)));
        }
    }
    let mut labels = vec![usize::MAX; n];
    for _ in 0..300 {
        let mut changed = false;
        for i in 0..n {
            let best = (0..k).map(|c| (c, sq_dist(x.row(i), centres.row(c)))).fold((0, f64::INFINITY), |b, v| if v.1 < b.1 { v } else { b }).0;
            if labels[i] != best {
                labels[i] = best;
                changed = true;
            }
        }
        if !changed {
            break;
        }
        for c in 0..k {
            let members: Vec<usize> = (0..n).filter(|&i| labels[i] == c).collect();
            if !members.is_empty() {
                let m = members.iter().fold(Array1::zeros(x.ncols()), |acc, &i| acc + x.row(i)) / members.len() as f64;
                centres.row_mut(c).assign(&m);
            }
        }
    }
    let inertia = (0..n).map(|i| sq_dist(x.row(i), centres.row(labels[i]))).sum();
    (labels, inertia)
}

/// k-means with `restarts` seeded k-means++ runs; labels renumbered in order of first appearance.
pub fn kmeans(x: &Array2<f64>, k: usize, restarts: usize, seed: u64) -> Result<(Vec<usize>, f64)> {
    if k == 0 || k > x.nrows() {
        return Err(Error::invalid(format!("--k {k} must be between 1 and the number of frames ({})", x.nrows())));
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let (mut labels, inertia) = (0..restarts.max(1)).map(|_| kmeans_once(x, k, &mut rng)).fold((vec![], f64::INFINITY), |b, r| if r.1 < b.1 { r } else { b });
    let mut map = vec![usize::MAX; k];
    let mut next = 0;
    for l in labels.iter_mut() {
        if map[*l] == usize::MAX {
            map[*l] = next;
            next += 1;
        }
        *l = map[*l];
    }
    Ok((labels, inertia))
}

/// A run of frames with one label, `[start, end)`.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct Segment {
    pub start: usize,
    pub end: usize,
    pub label: usize,
}

/// Runs of equal labels.
pub fn segments(labels: &[usize]) -> Vec<Segment> {
    let mut out: Vec<Segment> = Vec::new();
    for (f, &l) in labels.iter().enumerate() {
        match out.last_mut() {
            Some(s) if s.label == l => s.end = f + 1,
            _ => out.push(Segment { start: f, end: f + 1, label: l }),
        }
    }
    out
}

/// Options of the clustering.
#[derive(Clone, Copy, Debug)]
pub struct SegmentOptions {
    pub k: usize,
    pub pca_dims: usize,
    pub restarts: usize,
    pub seed: u64,
}

impl Default for SegmentOptions {
    fn default() -> Self {
        SegmentOptions { k: 3, pca_dims: 8, restarts: 10, seed: 10 }
    }
}

/// The result of a segmentation.
#[derive(Clone, Debug, Serialize)]
pub struct Segmentation {
    pub labels: Vec<usize>,
    pub segments: Vec<Segment>,
    pub explained_variance: f64,
    pub inertia: f64,
}

/// Segment per-frame descriptors `(F, D)`.
pub fn segment_frames(frames: &Array2<f32>, opts: &SegmentOptions) -> Result<Segmentation> {
    let (proj, explained) = pca(frames, opts.pca_dims);
    let (labels, inertia) = kmeans(&proj, opts.k, opts.restarts, opts.seed)?;
    Ok(Segmentation { segments: segments(&labels), labels, explained_variance: explained, inertia })
}

/// One `anytop segment` call.
pub struct SegmentRequest {
    pub model: std::path::PathBuf,
    pub inputs: Vec<std::path::PathBuf>,
    pub skeleton: crate::inference::SkeletonSpec,
    pub dift: crate::dift::DiftOptions,
    pub opts: SegmentOptions,
    pub out: std::path::PathBuf,
    pub device: candle_core::Device,
    /// The denoiser implementation (the fast path on the CPU unless `Engine::Candle`).
    pub inference: crate::model::Inference,
}

/// What `anytop segment` wrote and found.
pub struct SegmentReport {
    pub files: Vec<std::path::PathBuf>,
    pub segmentation: Segmentation,
    /// Frame where each input starts (several inputs are concatenated).
    pub starts: Vec<usize>,
    /// What the caller should hear about the inputs (e.g. resampled to the model's frame rate).
    pub warnings: Vec<String>,
}

/// `anytop segment`: `<stem>_segments.json` (labels, segments, settings) and `<stem>_labels.npy` (i64).
pub fn run(req: &SegmentRequest) -> Result<SegmentReport> {
    let ck = crate::inference::Checkpoint::load_with(&req.model, &req.device, req.inference)?;
    let clip = crate::inference::load_clip(&ck, &req.inputs, &req.skeleton)?;
    let f = crate::dift::features(&ck, &clip.target, &clip.motion, &req.dift, &req.device)?;
    let seg = segment_frames(&crate::dift::frame_descriptors(&f), &req.opts)?;
    std::fs::create_dir_all(&req.out).map_err(|e| Error::io(&req.out, e))?;
    let stem = req.inputs[0].file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "clip".into());
    let labels = Array1::from_iter(seg.labels.iter().map(|&l| l as i64));
    let npy = req.out.join(format!("{stem}_labels.npy"));
    crate::io::write_npy(&npy, &labels)?;
    let json = serde_json::json!({
        "inputs": req.inputs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
        "input_starts": clip.starts,
        "skeleton": clip.target.cond.name,
        "fps": clip.target.fps,
        "k": req.opts.k, "pca_dims": req.opts.pca_dims, "restarts": req.opts.restarts, "seed": req.opts.seed,
        "t": req.dift.t, "layer": req.dift.layer,
        "explained_variance": seg.explained_variance,
        "labels": seg.labels,
        "segments": seg.segments,
    });
    let js = req.out.join(format!("{stem}_segments.json"));
    crate::io::write_atomic(&js, serde_json::to_string_pretty(&json).expect("json").as_bytes())?;
    Ok(SegmentReport { files: vec![js, npy], segmentation: seg, starts: clip.starts, warnings: clip.target.warnings })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eigen_of_a_known_matrix() {
        let a = ndarray::array![[4.0, 1.0, 0.0], [1.0, 3.0, 0.0], [0.0, 0.0, 1.0]];
        let (vals, vecs) = symmetric_eigen(&a);
        let l1 = (7.0 + 5f64.sqrt()) / 2.0;
        assert!((vals[0] - l1).abs() < 1e-10 && (vals[2] - 1.0).abs() < 1e-10);
        for c in 0..3 {
            let v = vecs.column(c);
            let av = a.dot(&v);
            for i in 0..3 {
                assert!((av[i] - vals[c] * v[i]).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn kmeans_separates_blobs_and_is_seeded() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let x = Array2::from_shape_fn((90, 2), |(i, d)| (i / 30) as f64 * 5.0 * (d as f64 + 1.0) + rng.random::<f64>());
        let (l, _) = kmeans(&x, 3, 5, 1).unwrap();
        for b in 0..3 {
            assert!(l[b * 30..(b + 1) * 30].iter().all(|&v| v == b), "{l:?}");
        }
        assert_eq!(kmeans(&x, 3, 5, 1).unwrap().0, l);
        assert!(kmeans(&x, 0, 5, 1).is_err() && kmeans(&x, 91, 5, 1).is_err());
        assert_eq!(segments(&[0, 0, 1, 1, 1, 0]), vec![Segment { start: 0, end: 2, label: 0 }, Segment { start: 2, end: 5, label: 1 }, Segment { start: 5, end: 6, label: 0 }]);
    }

    #[test]
    fn pca_keeps_the_main_direction() {
        let x = Array2::from_shape_fn((50, 3), |(i, d)| [1.0f32, 2.0, 0.0][d] * i as f32 + if d == 2 { (i % 2) as f32 * 0.01 } else { 0.0 });
        let (p, ex) = pca(&x, 1);
        assert!(ex > 0.999, "{ex}");
        assert_eq!(p.ncols(), 1);
    }
}
