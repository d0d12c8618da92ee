//! Diffusion schedule, posterior, ancestral step and losses against `../shared/reference/model`.

mod common;
use anytop::diffusion::{geodesic_loss, masked_mse, valid_mask, Diffusion, Sampler, Spacing};
use candle_core::{Device, Tensor};
use std::path::Path;

fn t4(p: &Path, nj: usize) -> Tensor {
    let a = anytop::io::read_npy_f32(p).unwrap();
    let s = a.shape().to_vec();
    let t = Tensor::from_vec(a.iter().copied().collect::<Vec<f32>>(), s, &Device::Cpu).unwrap();
    t.narrow(1, 0, nj).unwrap().permute((0, 3, 1, 2)).unwrap().contiguous().unwrap()
    // (B, F, J, 13)
}

fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    (a - b).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap()
}

#[test]
fn schedule_arrays_match() {
    let Some(shared) = common::shared() else { return };
    let d = shared.join("reference/model/diffusion");
    let ours = Diffusion::cosine(100);
    for (name, v) in [
        ("betas", &ours.betas),
        ("alphas_cumprod", &ours.alphas_cumprod),
        ("alphas_cumprod_prev", &ours.alphas_cumprod_prev),
        ("sqrt_alphas_cumprod", &ours.sqrt_alphas_cumprod),
        ("sqrt_one_minus_alphas_cumprod", &ours.sqrt_one_minus_alphas_cumprod),
        ("posterior_variance", &ours.posterior_variance),
        ("posterior_log_variance_clipped", &ours.posterior_log_variance_clipped),
        ("posterior_mean_coef1", &ours.posterior_mean_coef1),
        ("posterior_mean_coef2", &ours.posterior_mean_coef2),
    ] {
        let gold = common::npy_f64(&d.join(format!("{name}.npy")));
        let worst = v.iter().zip(&gold).map(|(a, b)| ((a - b) / b.abs().max(1e-12)).abs()).fold(0f64, f64::max);
        assert!(worst < 1e-9, "{name}: rel diff {worst}");
    }
}

#[test]
fn posterior_and_p_sample_match() {
    let Some(shared) = common::shared() else { return };
    let r = shared.join("reference/model");
    let diff = Diffusion::cosine(100);
    let x0 = t4(&r.join("caseA/x0_pred.npy"), 143);
    let xt = t4(&r.join("caseA/x_t.npy"), 143);
    let t = [5usize, 73];
    let (mean, logvar) = diff.posterior(&x0, &xt, &t).unwrap();
    let e = max_abs(&mean, &t4(&r.join("diffusion/pmv_caseA_mean.npy"), 143));
    assert!(e < 1e-5, "posterior mean {e}");
    let gl = common::npy_f32(&r.join("diffusion/pmv_caseA_log_variance_per_sample.npy"));
    for (a, b) in logvar.iter().zip(&gl) {
        assert!((*a as f32 - b).abs() < 1e-5);
    }
    let noise = t4(&r.join("diffusion/p_sample_caseA_noise.npy"), 143);
    let s = diff.p_sample(&x0, &xt, &t, &noise).unwrap();
    let e = max_abs(&s, &t4(&r.join("diffusion/p_sample_caseA_sample.npy"), 143));
    assert!(e < 1e-5, "p_sample {e}");
}

#[test]
fn losses_match() {
    let Some(shared) = common::shared() else { return };
    let r = shared.join("reference/model");
    let nj = 40;
    let diff = Diffusion::cosine(100);
    let x0 = t4(&r.join("loss/x0.npy"), nj);
    let noise = t4(&r.join("loss/noise.npy"), nj);
    let xt = diff.q_sample(&x0, &[5, 73], &noise).unwrap();
    let e = max_abs(&xt, &t4(&r.join("loss/x_t_q_sample.npy"), nj));
    assert!(e < 1e-5, "q_sample {e}");
    let pred = t4(&r.join("loss/model_out.npy"), nj);
    let mask = valid_mask(2, 40, nj, &[40, 40], &[nj, nj], &Device::Cpu).unwrap();
    let mse: Vec<f32> = masked_mse(&x0, &pred, &mask, &[40, 40], &[nj, nj]).unwrap().to_vec1().unwrap();
    let ld = |name: &str| {
        let a = anytop::io::read_npy_f32(&r.join(name)).unwrap();
        let s = a.shape().to_vec();
        Tensor::from_vec(a.iter().copied().collect::<Vec<f32>>(), s, &Device::Cpu).unwrap().narrow(1, 0, nj).unwrap().unsqueeze(1).unwrap()
    };
    let geo: Vec<f32> = geodesic_loss(&x0, &pred, &ld("caseA/y_mean.npy"), &ld("loss/y_std.npy"), &mask, &[40, 40], &[nj, nj]).unwrap().to_vec1().unwrap();
    for (ours, gold) in mse.iter().zip([5.810_197_4_f32, 2.433_202_7]) {
        assert!((ours - gold).abs() / gold < 1e-4, "l_simple {ours} vs {gold}");
    }
    for (ours, gold) in geo.iter().zip([0.357_660_8_f32, 0.479_768_9]) {
        assert!((ours - gold).abs() / gold < 1e-4, "geodesic {ours} vs {gold}");
    }
}

#[test]
fn respaced_process_is_consistent() {
    let full = Diffusion::cosine(100);
    let r = Diffusion::respaced(100, 25);
    assert_eq!(r.num_steps(), 25);
    assert_eq!((r.timestep_map[0], r.timestep_map[24]), (0, 99));
    // alphas_cumprod of the kept steps are the base ones
    for (i, &k) in r.timestep_map.iter().enumerate() {
        assert!((r.alphas_cumprod[i] - full.alphas_cumprod[k as usize]).abs() < 1e-12);
    }
    assert!(Diffusion::respaced(100, 100).betas == full.betas);
}

#[test]
fn log_snr_spacing_keeps_the_top_of_the_schedule() {
    let full = Diffusion::cosine(100);
    let log_snr = |t: u32| (full.alphas_cumprod[t as usize] / (1.0 - full.alphas_cumprod[t as usize])).ln();
    let widest_gap = |d: &Diffusion| d.timestep_map.windows(2).map(|w| log_snr(w[0]) - log_snr(w[1])).fold(0.0, f64::max);
    for n in [2, 8, 10, 25, 50, 99] {
        let d = Diffusion::respaced_by(100, n, Spacing::LogSnr);
        let map = &d.timestep_map;
        assert_eq!(map.len(), n, "{map:?}");
        assert!(map.windows(2).all(|w| w[0] < w[1]) && map[0] == 0 && map[n - 1] == 99, "{map:?}");
        for (i, &k) in map.iter().enumerate() {
            assert!((d.alphas_cumprod[i] - full.alphas_cumprod[k as usize]).abs() < 1e-12);
        }
        if n >= 25 {
            // every step at the top of the schedule, where one whole step already multiplies the SNR by 2-4
            assert!(map.ends_with(&[97, 98, 99]), "{map:?}");
        }
        if (8..=50).contains(&n) {
            assert!(widest_gap(&d) < widest_gap(&Diffusion::respaced(100, n)), "{n}: {map:?}");
        }
    }
    assert_eq!(Diffusion::respaced_by(100, 1, Spacing::LogSnr).timestep_map, vec![99]);
    assert!(Diffusion::respaced_by(100, 100, Spacing::LogSnr).betas == full.betas);
    assert_eq!(Diffusion::respaced_by(100, 25, Spacing::Uniform).timestep_map, Diffusion::respaced(100, 25).timestep_map);
}

/// DDIM (eta 0) with the *exact* denoiser of a handful of points, over 25 respaced steps: where each sample
/// ends. Half the points lie near their mean (per-dimension spread 0.3) and half far from it (1.0), in 8,000
/// dimensions (a clip of 40 frames of a 15-joint rig has about as many features).
fn exact_ddim_far_share(spacing: Spacing) -> f64 {
    use rand::SeedableRng;
    use rand_distr::{Distribution, StandardNormal};
    let (dims, k) = (8000, 8);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let points: Vec<Vec<f32>> = (0..k)
        .map(|i| {
            let r = if i < k / 2 { 0.3 } else { 1.0 };
            (0..dims)
                .map(|_| {
                    let z: f32 = StandardNormal.sample(&mut rng);
                    r * z
                })
                .collect()
        })
        .collect();
    let d = Diffusion::respaced_by(100, 25, spacing);
    let sq = |a: &[f32], b: &[f32], s: f32| a.iter().zip(b).map(|(x, y)| ((x - s * y) as f64).powi(2)).sum::<f64>();
    let (mut far, samples, zeros) = (0, 100, vec![0f32; dims]);
    for _ in 0..samples {
        let mut x: Vec<f32> = (0..dims).map(|_| StandardNormal.sample(&mut rng)).collect();
        let mut x0 = vec![0f32; dims];
        for t in (0..d.num_steps()).rev() {
            // posterior mean of the points given x_t = sqrt(abar) x0 + sqrt(1 - abar) eps
            let (a, var) = (d.alphas_cumprod[t].sqrt() as f32, 1.0 - d.alphas_cumprod[t]);
            let logits: Vec<f64> = points.iter().map(|p| -sq(&x, p, a) / (2.0 * var)).collect();
            let top = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let w: Vec<f64> = logits.iter().map(|l| (l - top).exp()).collect();
            let total: f64 = w.iter().sum();
            for (i, v) in x0.iter_mut().enumerate() {
                *v = points.iter().zip(&w).map(|(p, &wk)| (wk / total) as f32 * p[i]).sum();
            }
            d.step_slice(Sampler::Ddim { eta: 0.0 }, &x0, &mut x, t, &zeros);
        }
        let nearest = (0..k).min_by(|&i, &j| sq(&x0, &points[i], 1.0).total_cmp(&sq(&x0, &points[j], 1.0))).unwrap();
        far += usize::from(nearest >= k / 2);
    }
    far as f64 / samples as f64
}

#[test]
fn log_snr_spacing_reaches_points_far_from_the_mean() {
    // with even spacing the first step (ᾱ 2.5e-4 -> 6.1e-3) puts the samples at the points' average, and
    // the points nearest it take them; the exact process would end far from it half the time
    let (uniform, log_snr) = (exact_ddim_far_share(Spacing::Uniform), exact_ddim_far_share(Spacing::LogSnr));
    println!("share of samples ending at the far points: uniform spacing {uniform:.2}, log-SNR spacing {log_snr:.2} (exact: 0.5)");
    assert!(uniform < 0.2, "uniform {uniform}");
    assert!(log_snr > 0.3, "log-SNR {log_snr}");
}

/// A fixed pseudo-random vector (no RNG crate needed for the arithmetic checks below).
fn pseudo(n: usize, salt: u32) -> Vec<f32> {
    (0..n).map(|i| (((i as u32).wrapping_mul(2_654_435_761) ^ salt.wrapping_mul(40_503)) % 2001) as f32 / 1000.0 - 1.0).collect()
}

#[test]
fn ddim_with_eta_one_is_the_ancestral_step() {
    // sigma^2 at eta = 1 is the posterior variance and the mean is the posterior mean (Song et al. 2021, §4.1)
    for d in [Diffusion::cosine(100), Diffusion::respaced(100, 25)] {
        let (x0, xt, z) = (pseudo(64, 1), pseudo(64, 2), pseudo(64, 3));
        for t in 1..d.num_steps() {
            let (mut ddpm, mut ddim) = (xt.clone(), xt.clone());
            d.p_sample_slice(&x0, &mut ddpm, t, &z);
            d.step_slice(Sampler::Ddim { eta: 1.0 }, &x0, &mut ddim, t, &z);
            let err = ddpm.iter().zip(&ddim).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(err < 2e-5, "step {t} of {}: DDIM eta 1 differs from DDPM by {err}", d.num_steps());
        }
    }
}

#[test]
fn ddim_with_eta_zero_follows_the_noise_of_a_correct_x0() {
    // x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps and the model's x0 exact: one deterministic step lands on
    // sqrt(abar_{t-1}) x0 + sqrt(1 - abar_{t-1}) eps (the same eps), and the last step returns x0
    let d = Diffusion::respaced(100, 25);
    let (x0, eps, z) = (pseudo(64, 4), pseudo(64, 5), pseudo(64, 6));
    let noised = |ac: f64| -> Vec<f32> { x0.iter().zip(&eps).map(|(&a, &e)| ac.sqrt() as f32 * a + (1.0 - ac).sqrt() as f32 * e).collect() };
    for t in 0..d.num_steps() {
        let mut x = noised(d.alphas_cumprod[t]);
        d.step_slice(Sampler::Ddim { eta: 0.0 }, &x0, &mut x, t, &z);
        let want = noised(d.alphas_cumprod_prev[t]);
        let err = x.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        assert!(err < 1e-4, "step {t}: {err}");
    }
    // and with eta > 0 the fresh noise enters: the step depends on z
    let mut a = noised(d.alphas_cumprod[10]);
    let mut b = a.clone();
    d.step_slice(Sampler::Ddim { eta: 0.5 }, &x0, &mut a, 10, &z);
    d.step_slice(Sampler::Ddim { eta: 0.5 }, &x0, &mut b, 10, &eps);
    assert!(a.iter().zip(&b).any(|(p, q)| (p - q).abs() > 1e-3));
}

#[test]
fn steps_said_to_draw_no_noise_ignore_it() {
    // `sample` skips drawing z where `draws_noise` says so: there the step must not depend on z, and every
    // other step must (else the noise would be skipped where it counts)
    for d in [Diffusion::cosine(100), Diffusion::respaced(100, 25)] {
        for sampler in [Sampler::Ddpm, Sampler::Ddim { eta: 0.0 }, Sampler::Ddim { eta: 0.3 }, Sampler::Ddim { eta: 1.0 }] {
            let (x0, xt, z) = (pseudo(64, 7), pseudo(64, 8), pseudo(64, 9));
            for t in 0..d.num_steps() {
                let (mut with, mut without) = (xt.clone(), xt.clone());
                d.step_slice(sampler, &x0, &mut with, t, &z);
                d.step_slice(sampler, &x0, &mut without, t, &[0.0; 64]);
                assert_eq!(with != without, d.draws_noise(sampler, t), "{sampler:?} step {t} of {}", d.num_steps());
            }
        }
    }
}

#[test]
fn ddim_with_eta_one_samples_what_ddpm_samples() {
    // the shipped model, the same seed and noise stream: eta = 1 is the ancestral sampler, eta = 0 differs
    use anytop::inference::{resolve_skeleton, Checkpoint, SkeletonSpec};
    use anytop::sample::{generate, Generation};
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("models/default");
    let ck = Checkpoint::load(&model, &Device::Cpu).unwrap();
    let (target, _) = resolve_skeleton(&ck, &SkeletonSpec { skeleton: "horse".into(), ..Default::default() }).unwrap();
    let run = |sampler: Sampler| {
        let g = Generation { frames: 30, num: 2, seed: 5, steps: Some(6), sampler, spacing: Default::default(), progress: anytop::progress::Progress::none(), guide: None };
        generate(&ck, &target, &g, &Device::Cpu).unwrap()
    };
    let diff = |a: &[ndarray::Array3<f32>], b: &[ndarray::Array3<f32>]| -> f32 {
        a.iter().zip(b).flat_map(|(x, y)| x.iter().zip(y.iter()).map(|(p, q)| (p - q).abs())).fold(0.0, f32::max)
    };
    let (ddpm, eta1, eta0) = (run(Sampler::Ddpm), run(Sampler::Ddim { eta: 1.0 }), run(Sampler::Ddim { eta: 0.0 }));
    let scale = ddpm.iter().flat_map(|x| x.iter().map(|v| v.abs())).fold(0.0, f32::max);
    assert!(diff(&ddpm, &eta1) < 1e-3 * scale, "DDIM eta 1 vs DDPM: {} (scale {scale})", diff(&ddpm, &eta1));
    assert!(diff(&ddpm, &eta0) > 1e-2 * scale, "DDIM eta 0 should differ from DDPM");
    assert!(eta0.iter().all(|x| x.iter().all(|v| v.is_finite())));
}
