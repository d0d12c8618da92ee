//! Gaussian diffusion as the reference configures it (`anytop-reference.md` §4): cosine schedule, T = 100,
//! the network predicts x0, fixed-small (posterior) variance, ancestral DDPM sampling; plus a respaced
//! sampler with fewer steps (a documented deviation from the paper, for speed), a DDIM sampler (Song et al.
//! 2021; not the paper's, but `anytop sample`'s default), and the training losses.

mod loss;

pub use loss::{geodesic_loss, masked_mse, valid_mask, weighted_mse, LossTerms};

use candle_core::{Result, Tensor};

/// How the reverse process steps from `x_t` and the model's `x0`.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub enum Sampler {
    /// Ancestral DDPM with the fixed-small posterior variance (the paper's).
    #[default]
    Ddpm,
    /// DDIM (Song et al. 2021, eq. 12): `eta` scales the fresh noise of each step, 0 draws none after the
    /// first step (deterministic), 1 has the ancestral sampler's variance.
    Ddim { eta: f64 },
}

/// Steps `anytop sample` takes with DDIM unless `--steps` says otherwise (a respaced schedule: on the shipped
/// model 25 DDIM steps cover as much of the real motion as 100, `docs/deviations.md`).
pub const DDIM_DEFAULT_STEPS: usize = 25;

impl Sampler {
    /// The respaced steps `anytop sample` uses with this sampler when none are given: [`DDIM_DEFAULT_STEPS`]
    /// for DDIM, the full schedule (`None`) for DDPM, the paper's protocol.
    pub fn default_steps(&self) -> Option<usize> {
        match self {
            Sampler::Ddpm => None,
            Sampler::Ddim { .. } => Some(DDIM_DEFAULT_STEPS),
        }
    }

    /// DDIM's `eta` must lie in [0, 1] (the error names `--eta`).
    pub fn validate(&self) -> crate::error::Result<()> {
        match *self {
            Sampler::Ddim { eta } if !(0.0..=1.0).contains(&eta) => Err(crate::error::Error::invalid(format!("--eta must be between 0 and 1, not {eta}"))),
            _ => Ok(()),
        }
    }
}

/// The noise schedule and the derived posterior coefficients, in f64.
#[derive(Clone, Debug)]
pub struct Diffusion {
    /// Model timestep of each step of this process (identity for the full 100-step process).
    pub timestep_map: Vec<u32>,
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
    pub alphas_cumprod_prev: Vec<f64>,
    pub sqrt_alphas_cumprod: Vec<f64>,
    pub sqrt_one_minus_alphas_cumprod: Vec<f64>,
    pub posterior_variance: Vec<f64>,
    pub posterior_log_variance_clipped: Vec<f64>,
    pub posterior_mean_coef1: Vec<f64>,
    pub posterior_mean_coef2: Vec<f64>,
}

/// `alpha_bar(t) = cos(((t + 0.008) / 1.008) * pi / 2)^2`, betas clipped at 0.999.
pub fn cosine_betas(steps: usize) -> Vec<f64> {
    let ab = |t: f64| (((t + 0.008) / 1.008) * std::f64::consts::FRAC_PI_2).cos().powi(2);
    (0..steps).map(|i| (1.0 - ab((i + 1) as f64 / steps as f64) / ab(i as f64 / steps as f64)).min(0.999)).collect()
}

/// Which timesteps of the base schedule a sampler with fewer steps keeps.
///
/// `Uniform` (the default) keeps evenly spaced timesteps (guided-diffusion's `space_timesteps`, the
/// reference's rule for respaced sampling). On the 100-step cosine schedule its first step multiplies the
/// signal-to-noise ratio 25-fold (ᾱ 2.5e-4 at step 99 to 6.1e-3 at step 95), which carries the x0 for pure
/// noise, the rig's average motion, into the trajectory: even the exact denoiser then ends in the clips
/// nearest that average. `LogSnr` keeps the timesteps as evenly spaced in `ln(ᾱ / (1 − ᾱ))` as whole steps
/// allow: every step at the top of the schedule, fewer in the middle, more again near 0. The figures for
/// both, and why `Uniform` stays the default, are in `docs/deviations.md` (*timesteps of a respaced
/// schedule*).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Spacing {
    LogSnr,
    #[default]
    Uniform,
}

/// `n` evenly spaced timesteps of `0..base` (ascending, the first 0 and the last `base - 1`).
fn uniform_timesteps(base: usize, n: usize) -> Vec<usize> {
    if n == 1 {
        return vec![base - 1];
    }
    let frac = (base - 1) as f64 / (n - 1) as f64;
    (0..n).map(|i| (i as f64 * frac).round() as usize).collect()
}

/// `n` timesteps of the schedule with cumulative products `ac` (ascending; the last step always, 0 always
/// when `n > 1`), chosen walking down from the last: each next one is the highest step at least `gap` below
/// in log signal-to-noise ratio, with `gap` the widest that still gives `n` steps (found by bisection; where
/// no gap gives exactly `n`, the nearest count above it, trimmed from the least-noisy end but for step 0).
fn log_snr_timesteps(ac: &[f64], n: usize) -> Vec<usize> {
    let last = ac.len() - 1;
    if n == 1 {
        return vec![last];
    }
    let log_snr: Vec<f64> = ac.iter().map(|&a| (a / (1.0 - a).max(1e-300)).ln()).collect();
    let walk = |gap: f64| -> Vec<usize> {
        let mut keep = vec![last];
        let mut at = last;
        while at > 0 {
            let next = (0..at).rev().find(|&t| log_snr[t] - log_snr[at] >= gap).unwrap_or(0);
            keep.push(next);
            at = next;
        }
        keep
    };
    let (mut lo, mut hi) = (0.0, log_snr[0] - log_snr[last]);
    let mut best = walk(lo);
    for _ in 0..100 {
        let mid = 0.5 * (lo + hi);
        let keep = walk(mid);
        if keep.len() >= n {
            lo = mid;
            best = keep;
        } else {
            hi = mid;
        }
    }
    while best.len() > n {
        best.remove(best.len() - 2); // the step just above 0
    }
    best.reverse();
    best
}

impl Diffusion {
    /// The paper's process: cosine schedule with `steps` (100) steps.
    pub fn cosine(steps: usize) -> Self {
        Self::from_betas(cosine_betas(steps), (0..steps as u32).collect())
    }

    /// A respaced process using only `num_steps` of the base schedule's timesteps, evenly spaced (the
    /// guided-diffusion `space_timesteps` rule); the model is still called with the original timesteps.
    pub fn respaced(base_steps: usize, num_steps: usize) -> Self {
        Self::respaced_by(base_steps, num_steps, Spacing::Uniform)
    }

    /// A respaced process keeping `num_steps` of the base schedule's timesteps chosen by `spacing`.
    pub fn respaced_by(base_steps: usize, num_steps: usize, spacing: Spacing) -> Self {
        let base = Self::cosine(base_steps);
        if num_steps >= base_steps {
            return base;
        }
        let keep = match spacing {
            Spacing::Uniform => uniform_timesteps(base_steps, num_steps.max(1)),
            Spacing::LogSnr => log_snr_timesteps(&base.alphas_cumprod, num_steps.max(1)),
        };
        Self::keeping(&base, &keep)
    }

    /// The process through the base process's timesteps `keep` (ascending).
    fn keeping(base: &Diffusion, keep: &[usize]) -> Self {
        let mut last = 1.0;
        let mut betas = Vec::new();
        for &k in keep {
            let ac = base.alphas_cumprod[k];
            betas.push(1.0 - ac / last);
            last = ac;
        }
        Self::from_betas(betas, keep.iter().map(|&k| k as u32).collect())
    }

    fn from_betas(betas: Vec<f64>, timestep_map: Vec<u32>) -> Self {
        let n = betas.len();
        let mut ac = Vec::with_capacity(n);
        let mut prod = 1.0;
        for b in &betas {
            prod *= 1.0 - b;
            ac.push(prod);
        }
        let mut acp = vec![1.0];
        acp.extend_from_slice(&ac[..n - 1]);
        let pv: Vec<f64> = (0..n).map(|i| betas[i] * (1.0 - acp[i]) / (1.0 - ac[i])).collect();
        let mut plv = Vec::with_capacity(n);
        for i in 0..n {
            plv.push(if i == 0 { pv.get(1).copied().unwrap_or(pv[0]).ln() } else { pv[i].ln() });
        }
        Diffusion {
            timestep_map,
            sqrt_alphas_cumprod: ac.iter().map(|v| v.sqrt()).collect(),
            sqrt_one_minus_alphas_cumprod: ac.iter().map(|v| (1.0 - v).sqrt()).collect(),
            posterior_mean_coef1: (0..n).map(|i| betas[i] * acp[i].sqrt() / (1.0 - ac[i])).collect(),
            posterior_mean_coef2: (0..n).map(|i| (1.0 - acp[i]) * (1.0 - betas[i]).sqrt() / (1.0 - ac[i])).collect(),
            posterior_variance: pv,
            posterior_log_variance_clipped: plv,
            alphas_cumprod_prev: acp,
            alphas_cumprod: ac,
            betas,
        }
    }

    pub fn num_steps(&self) -> usize {
        self.betas.len()
    }

    /// Per-sample scalars broadcast over `(B, ...)`.
    fn per_sample(v: &[f64], t: &[usize], like: &Tensor) -> Result<Tensor> {
        let vals: Vec<f32> = t.iter().map(|&i| v[i] as f32).collect();
        let mut shape = vec![1usize; like.rank()];
        shape[0] = t.len();
        Tensor::from_vec(vals, shape, like.device())
    }

    /// `x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps` (`t` = step indices of this process).
    pub fn q_sample(&self, x0: &Tensor, t: &[usize], noise: &Tensor) -> Result<Tensor> {
        let a = Self::per_sample(&self.sqrt_alphas_cumprod, t, x0)?;
        let b = Self::per_sample(&self.sqrt_one_minus_alphas_cumprod, t, x0)?;
        x0.broadcast_mul(&a)? + noise.broadcast_mul(&b)?
    }

    /// Posterior `q(x_{t-1} | x_t, x0)`: mean, and the per-sample log variance (fixed small).
    pub fn posterior(&self, x0: &Tensor, x_t: &Tensor, t: &[usize]) -> Result<(Tensor, Vec<f64>)> {
        let c1 = Self::per_sample(&self.posterior_mean_coef1, t, x0)?;
        let c2 = Self::per_sample(&self.posterior_mean_coef2, t, x0)?;
        let mean = (x0.broadcast_mul(&c1)? + x_t.broadcast_mul(&c2)?)?;
        Ok((mean, t.iter().map(|&i| self.posterior_log_variance_clipped[i]).collect()))
    }

    /// One ancestral step on plain arrays, all samples at step `t`: `x <- mean(x0, x) + 1[t>0] exp(logvar/2) z`
    /// (the same arithmetic as [`Diffusion::p_sample`], in f32).
    pub fn p_sample_slice(&self, x0: &[f32], x: &mut [f32], t: usize, z: &[f32]) {
        let (c1, c2) = (self.posterior_mean_coef1[t] as f32, self.posterior_mean_coef2[t] as f32);
        let sd = self.step_noise_scale(Sampler::Ddpm, t) as f32;
        for ((xv, &x0v), &zv) in x.iter_mut().zip(x0).zip(z) {
            *xv = (x0v * c1 + *xv * c2) + zv * sd;
        }
    }

    /// One DDIM step on plain arrays (Song et al. 2021, eq. 12), all samples at step `t`:
    /// `eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)`,
    /// `sigma = eta sqrt((1 - abar_{t-1}) / (1 - abar_t)) sqrt(1 - abar_t / abar_{t-1})`,
    /// `x_{t-1} = sqrt(abar_{t-1}) x0 + sqrt(1 - abar_{t-1} - sigma^2) eps + sigma z` (`x0` itself at t = 0).
    pub fn ddim_step_slice(&self, x0: &[f32], x: &mut [f32], t: usize, eta: f64, z: &[f32]) {
        let (ac, acp) = (self.alphas_cumprod[t], self.alphas_cumprod_prev[t]);
        let sigma = self.step_noise_scale(Sampler::Ddim { eta }, t);
        let dir = (1.0 - acp - sigma * sigma).max(0.0).sqrt() / (1.0 - ac).sqrt();
        let (a, e_x, e_x0, sd) = (acp.sqrt() as f32, dir as f32, (dir * ac.sqrt()) as f32, sigma as f32);
        for ((xv, &x0v), &zv) in x.iter_mut().zip(x0).zip(z) {
            // sqrt(abar_{t-1}) x0 + dir (x_t - sqrt(abar_t) x0) + sigma z
            *xv = a * x0v + e_x * *xv - e_x0 * x0v + sd * zv;
        }
    }

    /// The standard deviation of the fresh noise `z` that step `t` of `sampler` adds: DDPM
    /// `1[t>0] exp(logvar_t / 2)`, DDIM `sigma` of [`Diffusion::ddim_step_slice`] (0 at t = 0, and everywhere
    /// for eta = 0).
    pub fn step_noise_scale(&self, sampler: Sampler, t: usize) -> f64 {
        match sampler {
            Sampler::Ddpm if t > 0 => (0.5 * self.posterior_log_variance_clipped[t]).exp(),
            Sampler::Ddpm => 0.0,
            Sampler::Ddim { eta } => {
                let (ac, acp) = (self.alphas_cumprod[t], self.alphas_cumprod_prev[t]);
                eta * ((1.0 - acp) / (1.0 - ac)).sqrt() * (1.0 - ac / acp).max(0.0).sqrt()
            }
        }
    }

    /// Whether step `t` of `sampler` adds fresh noise (DDPM above t = 0, DDIM with `eta > 0` above t = 0): where it
    /// does not, the step's `z` is multiplied by 0 and need not be drawn.
    pub fn draws_noise(&self, sampler: Sampler, t: usize) -> bool {
        self.step_noise_scale(sampler, t) > 0.0
    }

    /// One step of `sampler` on plain arrays ([`Diffusion::p_sample_slice`] or [`Diffusion::ddim_step_slice`]).
    pub fn step_slice(&self, sampler: Sampler, x0: &[f32], x: &mut [f32], t: usize, z: &[f32]) {
        match sampler {
            Sampler::Ddpm => self.p_sample_slice(x0, x, t, z),
            Sampler::Ddim { eta } => self.ddim_step_slice(x0, x, t, eta, z),
        }
    }

    /// One ancestral step: `x_{t-1} = mean + 1[t>0] exp(logvar/2) z`.
    pub fn p_sample(&self, x0: &Tensor, x_t: &Tensor, t: &[usize], noise: &Tensor) -> Result<Tensor> {
        let (mean, _) = self.posterior(x0, x_t, t)?;
        let sd: Vec<f64> = t.iter().map(|&i| self.step_noise_scale(Sampler::Ddpm, i)).collect();
        let s = Self::per_sample(&sd, &(0..t.len()).collect::<Vec<_>>(), x0)?;
        mean + noise.broadcast_mul(&s)?
    }
}
