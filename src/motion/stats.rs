//! Per-skeleton normalisation statistics (`anytop-reference.md` §2.8, the September-2025 version):
//! mean and standard deviation over all frames of all clips, std pooled per feature group (root and
//! non-root joints separately), foot-contact std replaced by the mean of its non-zero entries (zeros → 1).

use super::FEATURE_LEN;

/// Mean and pooled std, both `J x 13` row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Stats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// True when every pooled position / rotation / velocity std is zero: the skeleton's clips never move,
    /// and a model would only ever generate a static pose for it.
    pub zero_variance: bool,
}

/// Statistics of `clips` (each `F x J x 13`, frame-major) for a skeleton of `nj` joints.
pub fn compute_stats(clips: &[&[f64]], nj: usize) -> Stats {
    let w = nj * FEATURE_LEN;
    let n: usize = clips.iter().map(|c| c.len() / w).sum();
    let mut mean = vec![0.0; w];
    for c in clips {
        for row in c.chunks(w) {
            mean.iter_mut().zip(row).for_each(|(m, v)| *m += v);
        }
    }
    mean.iter_mut().for_each(|m| *m /= n.max(1) as f64);
    let mut var = vec![0.0; w];
    for c in clips {
        for row in c.chunks(w) {
            var.iter_mut().zip(row.iter().zip(&mean)).for_each(|(s, (v, m))| *s += (v - m) * (v - m));
        }
    }
    let mut std: Vec<f64> = var.iter().map(|s| (s / n.max(1) as f64).sqrt()).collect();
    let groups = [(0usize, 3usize), (3, 9), (9, 12)];
    let mut all_zero = true;
    for (a, b) in groups {
        // root
        let m = (a..b).map(|k| std[k]).sum::<f64>() / (b - a) as f64;
        (a..b).for_each(|k| std[k] = m);
        // all non-root joints together
        if nj > 1 {
            let cnt = ((nj - 1) * (b - a)) as f64;
            let m = (1..nj).flat_map(|j| (a..b).map(move |k| (j, k))).map(|(j, k)| std[j * FEATURE_LEN + k]).sum::<f64>() / cnt;
            for j in 1..nj {
                (a..b).for_each(|k| std[j * FEATURE_LEN + k] = m);
            }
            // rounding of the mean leaves ~1e-17 of spread in a constant channel
            if m > 1e-8 {
                all_zero = false;
            }
        }
    }
    let contact: Vec<f64> = (0..nj).map(|j| std[j * FEATURE_LEN + 12]).filter(|&s| s != 0.0).collect();
    let cm = if contact.is_empty() { 1.0 } else { contact.iter().sum::<f64>() / contact.len() as f64 };
    for j in 0..nj {
        let s = &mut std[j * FEATURE_LEN + 12];
        *s = if *s != 0.0 { cm } else { 1.0 };
    }
    Stats { mean, std, zero_variance: all_zero }
}

/// Added to a skeleton's std before dividing (the reference's dataset normalisation; `std.npy` is stored
/// without it).
pub const STD_EPS: f32 = 1e-6;

/// The one normalisation of a feature value: `(x - mean) / (std + STD_EPS)`, non-finite → 0 (zero-variance
/// channels of a skeleton).
#[inline]
pub fn normalise_value(x: f32, mean: f32, std: f32) -> f32 {
    let v = (x - mean) / (std + STD_EPS);
    if v.is_finite() {
        v
    } else {
        0.0
    }
}

/// Inverse of [`normalise_value`].
#[inline]
pub fn denormalise_value(v: f32, mean: f32, std: f32) -> f32 {
    v * (std + STD_EPS) + mean
}

/// How the root's position and heading channels are scaled in the normalisation a model trains and samples
/// with. The pooled std of a group is the mean of its channels' stds, and two of the root's groups hold
/// channels that never vary: its position is `(0, height, 0)` (x and z are 0 by construction) and its
/// heading is the 6D `[cos, 0, −sin, 0, 1, 0]` of a turn about the vertical. Pooled over them, the height and
/// the two heading channels are divided by a third of their own spread, so they reach ±15 in normalised
/// units where every other channel stays within a few (the horse's jumps), and they outweigh the rest of
/// the pose in the x0 MSE and in the noise schedule.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RootStd {
    /// The reference's: the root groups pooled over all their channels, `std.npy` as stored.
    #[default]
    Pooled,
    /// Each of the two root groups pooled over its channels that vary (the height; cos and sin of the
    /// heading): [`ROOT_CONSTANT_SHARE`] times the stored value.
    Own,
}

impl RootStd {
    pub fn is_pooled(&self) -> bool {
        *self == RootStd::Pooled
    }

    /// The name in `config.json` and on the command line.
    pub fn name(&self) -> &'static str {
        match self {
            RootStd::Pooled => "pooled",
            RootStd::Own => "own",
        }
    }

    /// `std` (`J x 13`, a skeleton's stored statistics) as this normalisation uses it.
    pub fn apply(&self, std: &mut ndarray::Array2<f32>) {
        self.scale_root(std, ROOT_CONSTANT_SHARE);
    }

    /// The inverse of [`RootStd::apply`]: back to the stored statistics.
    pub fn unapply(&self, std: &mut ndarray::Array2<f32>) {
        self.scale_root(std, 1.0 / ROOT_CONSTANT_SHARE);
    }

    /// Multiply the root's position and rotation std (channels 0..9 of joint 0) by `factor` when `Own`.
    fn scale_root(&self, std: &mut ndarray::Array2<f32>, factor: f32) {
        if *self == RootStd::Own {
            std.slice_mut(ndarray::s![0, 0..9]).mapv_inplace(|v| v * factor);
        }
    }
}

/// Channels per varying channel in the root's position group (3 : the height) and heading group (6 : cos
/// and sin), the factor between their pooled std and the mean std of their varying channels.
pub const ROOT_CONSTANT_SHARE: f32 = 3.0;
