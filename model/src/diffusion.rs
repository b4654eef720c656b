//! Diffusion (paper §2.3): the cosine schedule, v-prediction, min-SNR weighting, and the
//! samplers DDPM, DDIM and DPM-Solver++(2M) over a configurable number of steps.
//!
//! Names follow the formulas: `x_t = √ᾱ_t x_0 + √(1 − ᾱ_t) ε`, `v = √ᾱ_t ε − √(1 − ᾱ_t) x_0`.
//! Derived from MMVidSim's `goal_diffusion_ours_lcd.py` (AVDC / lucidrains), whose training
//! objective (`pred_v`, cosine, min-SNR γ = 5) it keeps; its sampler is 1000-step ancestral
//! DDPM only.

use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};
use shared_types::pipeline::SamplerKind;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DiffusionConfig {
    pub timesteps: usize,
    pub min_snr_gamma: f64,
}

/// `√ᾱ_t` at or below which a noisy clip hides its future: t ≥ 980 of the cosine schedule's
/// 1000. There a ±0.5 brightness shift pooled over a 16x16, 4-frame future (3,072 values) stands
/// at most 0.86 standard deviations from zero; at t = 950 it stands 2.2 away, and a net can read
/// it off its noisy input instead of its conditions.
pub const HIDING_SIGNAL: f64 = 0.03;

/// `ᾱ_t` for `t = 0 … T−1`.
#[derive(Debug, Clone)]
pub struct Schedule {
    pub alphas_cumprod: Vec<f64>,
}

impl Schedule {
    /// The cosine schedule (Nichol & Dhariwal): `ᾱ(t) = cos²((t/T + s)/(1 + s) · π/2)`,
    /// s = 0.008, with each `β_t` clipped at 0.999.
    pub fn cosine(timesteps: usize) -> Self {
        let s = 0.008;
        let f =
            |t: f64| (((t / timesteps as f64) + s) / (1.0 + s) * std::f64::consts::FRAC_PI_2).cos().powi(2);
        let mut alphas_cumprod = Vec::with_capacity(timesteps);
        let mut prod = 1.0;
        for t in 0..timesteps {
            let beta = (1.0 - f(t as f64 + 1.0) / f(t as f64)).min(0.999);
            prod *= 1.0 - beta;
            alphas_cumprod.push(prod);
        }
        Self { alphas_cumprod }
    }

    pub fn len(&self) -> usize {
        self.alphas_cumprod.len()
    }

    pub fn is_empty(&self) -> bool {
        self.alphas_cumprod.is_empty()
    }

    /// `ᾱ_t`, with `ᾱ_{−1} = 1` (the clean data).
    pub fn alpha_bar(&self, t: i64) -> f64 {
        if t < 0 { 1.0 } else { self.alphas_cumprod[t as usize] }
    }

    /// Signal-to-noise ratio `ᾱ / (1 − ᾱ)`.
    pub fn snr(&self, t: i64) -> f64 {
        let a = self.alpha_bar(t);
        a / (1.0 - a)
    }

    /// The min-SNR loss weight for v-prediction: `min(SNR, γ) / (SNR + 1)`.
    pub fn min_snr_weight(&self, t: i64, gamma: f64) -> f64 {
        let snr = self.snr(t);
        snr.min(gamma) / (snr + 1.0)
    }

    /// The timesteps at which a noisy sample keeps at most `amplitude` of its signal
    /// (`√ᾱ_t ≤ amplitude`): where the model's prediction must come from its conditions, since
    /// its noisy input shows next to nothing. Always at least `T − 1`.
    pub fn hiding(&self, amplitude: f64) -> Vec<i64> {
        let last = self.len() as i64 - 1;
        (0..last).filter(|&t| self.alpha_bar(t).sqrt() <= amplitude).chain([last]).collect()
    }

    /// `S` timesteps from `T − 1` down to 0, evenly spaced.
    pub fn respaced(&self, steps: usize) -> Vec<i64> {
        let last = (self.len() - 1) as f64;
        if steps <= 1 {
            return vec![self.len() as i64 - 1];
        }
        let mut ts: Vec<i64> =
            (0..steps).map(|i| (last * (steps - 1 - i) as f64 / (steps - 1) as f64).round() as i64).collect();
        ts.dedup();
        ts
    }
}

/// Per-sample coefficients as `[B, 1, 1, 1, 1]` tensors.
fn coef<B: Backend>(values: &[f64], device: &B::Device) -> Tensor<B, 5> {
    let v: Vec<f32> = values.iter().map(|&x| x as f32).collect();
    Tensor::<B, 1>::from_floats(v.as_slice(), device).reshape([values.len(), 1, 1, 1, 1])
}

/// `x_t = √ᾱ_t x_0 + √(1 − ᾱ_t) ε` and the v target `√ᾱ_t ε − √(1 − ᾱ_t) x_0`, per sample.
pub fn q_sample<B: Backend>(
    schedule: &Schedule,
    x0: Tensor<B, 5>,
    eps: Tensor<B, 5>,
    t: &[i64],
) -> (Tensor<B, 5>, Tensor<B, 5>) {
    let device = x0.device();
    let a: Vec<f64> = t.iter().map(|&t| schedule.alpha_bar(t).sqrt()).collect();
    let s: Vec<f64> = t.iter().map(|&t| (1.0 - schedule.alpha_bar(t)).sqrt()).collect();
    let (a, s) = (coef::<B>(&a, &device), coef::<B>(&s, &device));
    let x_t = x0.clone() * a.clone() + eps.clone() * s.clone();
    let v = eps * a - x0 * s;
    (x_t, v)
}

/// `x_0 = √ᾱ_t x_t − √(1 − ᾱ_t) v`.
pub fn predict_x0<B: Backend>(x_t: Tensor<B, 5>, v: Tensor<B, 5>, alpha_bar: f64) -> Tensor<B, 5> {
    x_t * alpha_bar.sqrt() as f32 - v * (1.0 - alpha_bar).sqrt() as f32
}

/// `ε = (x_t − √ᾱ_t x_0) / √(1 − ᾱ_t)`.
pub fn predict_eps<B: Backend>(x_t: Tensor<B, 5>, x0: Tensor<B, 5>, alpha_bar: f64) -> Tensor<B, 5> {
    (x_t - x0 * alpha_bar.sqrt() as f32) / (1.0 - alpha_bar).sqrt() as f32
}

/// Gaussian noise from a seeded generator, drawn on the CPU so the same seed gives the same
/// noise on every backend.
pub struct Noise {
    rng: ChaCha8Rng,
}

impl Noise {
    pub fn new(seed: u64) -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(seed) }
    }

    pub fn normal<B: Backend, const D: usize>(
        &mut self,
        shape: [usize; D],
        device: &B::Device,
    ) -> Tensor<B, D> {
        Tensor::from_data(self.normal_data(shape), device)
    }

    /// The values [`Self::normal`] uploads, on the host.
    pub fn normal_data<const D: usize>(&mut self, shape: [usize; D]) -> TensorData {
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| StandardNormal.sample(&mut self.rng)).collect();
        TensorData::new(v, shape)
    }

    /// Uniform integer timesteps in `0..t`, one per sample.
    pub fn timesteps(&mut self, n: usize, t: usize) -> Vec<i64> {
        use rand::Rng;
        (0..n).map(|_| self.rng.random_range(0..t as i64)).collect()
    }
}

/// Which sampler and how many steps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SamplerConfig {
    pub kind: SamplerKind,
    pub steps: usize,
    /// DDIM stochasticity: 0 deterministic, 1 the DDPM posterior.
    pub eta: f64,
}

/// The posterior `q(x_{t'} | x_t, x_0)` of one (respaced) DDPM step from `t` to `t' < t`:
/// its mean and its standard deviation.
pub fn ddpm_posterior<B: Backend>(
    x_t: Tensor<B, 5>,
    x0: Tensor<B, 5>,
    ab_t: f64,
    ab_prev: f64,
) -> (Tensor<B, 5>, f64) {
    let alpha = ab_t / ab_prev;
    let beta = 1.0 - alpha;
    let c0 = ab_prev.sqrt() * beta / (1.0 - ab_t);
    let ct = alpha.sqrt() * (1.0 - ab_prev) / (1.0 - ab_t);
    let var = beta * (1.0 - ab_prev) / (1.0 - ab_t);
    (x0 * c0 as f32 + x_t * ct as f32, var.max(0.0).sqrt())
}

/// One DDIM step: the deterministic part and the noise scale σ.
pub fn ddim_step<B: Backend>(
    x_t: Tensor<B, 5>,
    x0: Tensor<B, 5>,
    ab_t: f64,
    ab_prev: f64,
    eta: f64,
) -> (Tensor<B, 5>, f64) {
    let eps = predict_eps(x_t, x0.clone(), ab_t);
    let sigma = eta * ((1.0 - ab_prev) / (1.0 - ab_t)).sqrt() * (1.0 - ab_t / ab_prev).max(0.0).sqrt();
    let dir = (1.0 - ab_prev - sigma * sigma).max(0.0).sqrt();
    (x0 * ab_prev.sqrt() as f32 + eps * dir as f32, sigma)
}

/// Draws a sample by running `model(x_t, t) → v` from pure noise `x_T` down to `x_0`; the
/// stochastic steps (DDPM, DDIM with η > 0) draw theirs from `noise`.
pub fn sample<B: Backend>(
    schedule: &Schedule,
    cfg: SamplerConfig,
    x_t: Tensor<B, 5>,
    noise: &mut Noise,
    mut model: impl FnMut(Tensor<B, 5>, i64) -> Tensor<B, 5>,
) -> Tensor<B, 5> {
    let ts = schedule.respaced(cfg.steps.clamp(1, schedule.len()));
    let (shape, device) = (x_t.dims(), &x_t.device());
    let mut x = x_t;
    let mut previous_x0: Option<(Tensor<B, 5>, f64)> = None;
    for (i, &t) in ts.iter().enumerate() {
        let t_prev = ts.get(i + 1).copied().unwrap_or(-1);
        let (ab_t, ab_prev) = (schedule.alpha_bar(t), schedule.alpha_bar(t_prev));
        let v = model(x.clone(), t);
        let x0 = predict_x0(x.clone(), v, ab_t).clamp(-1.0, 1.0);
        let last = t_prev < 0;
        x = match cfg.kind {
            SamplerKind::Ddpm => {
                let (mean, std) = ddpm_posterior(x, x0, ab_t, ab_prev);
                if last { mean } else { mean + noise.normal::<B, 5>(shape, device) * std as f32 }
            }
            SamplerKind::Ddim => {
                let (det, sigma) = ddim_step(x, x0, ab_t, ab_prev, cfg.eta);
                if last || sigma == 0.0 {
                    det
                } else {
                    det + noise.normal::<B, 5>(shape, device) * sigma as f32
                }
            }
            SamplerKind::DpmSolver2M => {
                if last {
                    x0
                } else {
                    // Data-prediction multistep solver in log-SNR time λ = ln(α / σ).
                    let (a_s, s_s) = (ab_t.sqrt(), (1.0 - ab_t).sqrt());
                    let (a_t, s_t) = (ab_prev.sqrt(), (1.0 - ab_prev).sqrt());
                    let h = (a_t / s_t).ln() - (a_s / s_s).ln();
                    let d = match &previous_x0 {
                        Some((prev, h_prev)) if i + 2 < ts.len() => {
                            let r = h_prev / h;
                            x0.clone() * (1.0 + 1.0 / (2.0 * r)) as f32
                                - prev.clone() * (1.0 / (2.0 * r)) as f32
                        }
                        _ => x0.clone(),
                    };
                    previous_x0 = Some((x0, h));
                    x * (s_t / s_s) as f32 - d * (a_t * ((-h).exp() - 1.0)) as f32
                }
            }
        };
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::TestBackend;

    #[test]
    fn cosine_schedule_decreases_from_one_to_almost_zero() {
        let s = Schedule::cosine(1000);
        assert!(s.alphas_cumprod[0] > 0.999 && s.alphas_cumprod[999] < 1e-4);
        assert!(s.alphas_cumprod.windows(2).all(|w| w[1] < w[0]));
        assert_eq!(s.respaced(1000), (0..1000).rev().collect::<Vec<i64>>());
        assert_eq!(s.respaced(4), vec![999, 666, 333, 0]);
    }

    #[test]
    fn the_hiding_timesteps_are_the_last_ones_below_the_amplitude() {
        let s = Schedule::cosine(1000);
        let hiding = s.hiding(HIDING_SIGNAL);
        let first = hiding[0];
        assert_eq!(hiding, (first..1000).collect::<Vec<i64>>());
        assert!(s.alpha_bar(first).sqrt() <= HIDING_SIGNAL && s.alpha_bar(first - 1).sqrt() > HIDING_SIGNAL);
        assert!((970..990).contains(&first), "{first}");
        assert_eq!(s.hiding(0.0), vec![999]);
    }

    #[test]
    fn v_prediction_round_trips() {
        let d = Default::default();
        let s = Schedule::cosine(1000);
        let mut noise = Noise::new(1);
        let x0 = noise.normal::<TestBackend, 5>([2, 3, 3, 4, 4], &d);
        let eps = noise.normal::<TestBackend, 5>([2, 3, 3, 4, 4], &d);
        for t in [0i64, 250, 999] {
            let (x_t, v) = q_sample(&s, x0.clone(), eps.clone(), &[t, t]);
            let back = predict_x0(x_t.clone(), v, s.alpha_bar(t));
            assert!((back.clone() - x0.clone()).abs().max().into_scalar() < 1e-3, "t={t}");
            let e = predict_eps(x_t, back, s.alpha_bar(t));
            assert!((e - eps.clone()).abs().max().into_scalar() < 2e-2, "t={t}");
        }
    }

    #[test]
    fn ddim_with_eta_one_is_the_ddpm_posterior() {
        let d = Default::default();
        let s = Schedule::cosine(1000);
        let mut noise = Noise::new(2);
        let x_t = noise.normal::<TestBackend, 5>([1, 2, 3, 4, 4], &d);
        let x0 = noise.normal::<TestBackend, 5>([1, 2, 3, 4, 4], &d).clamp(-1.0, 1.0);
        // Full steps: from t to t − 1.
        for t in [999i64, 500, 1] {
            let (ab_t, ab_prev) = (s.alpha_bar(t), s.alpha_bar(t - 1));
            let (mean, std) = ddpm_posterior(x_t.clone(), x0.clone(), ab_t, ab_prev);
            let (det, sigma) = ddim_step(x_t.clone(), x0.clone(), ab_t, ab_prev, 1.0);
            assert!((mean - det).abs().max().into_scalar() < 1e-4, "t={t}");
            assert!((std - sigma).abs() < 1e-9, "t={t}: {std} vs {sigma}");
        }
    }

    #[test]
    fn the_same_seed_gives_the_same_sample() {
        let d = Default::default();
        let s = Schedule::cosine(100);
        let model = |x: Tensor<TestBackend, 5>, _t: i64| x * 0.3;
        for kind in [SamplerKind::Ddpm, SamplerKind::Ddim, SamplerKind::DpmSolver2M] {
            let cfg = SamplerConfig { kind, steps: 10, eta: 0.5 };
            let draw = |seed| {
                let mut noise = Noise::new(seed);
                let x_t = noise.normal([1, 2, 3, 4, 4], &d);
                sample(&s, cfg, x_t, &mut noise, model).into_data()
            };
            let (a, b, c) = (draw(7), draw(7), draw(8));
            assert_eq!(a, b, "{kind:?}");
            assert_ne!(a, c, "{kind:?}");
        }
    }

    #[test]
    fn samplers_recover_a_known_data_point() {
        // A perfect denoiser of a single data point x*: v = (√ᾱ x_t − x*) / √(1 − ᾱ)…
        // written through x_0 = x*: v = (√ᾱ x_t − x_0) / √(1 − ᾱ).
        let d = Default::default();
        let s = Schedule::cosine(1000);
        let target = Tensor::<TestBackend, 5>::full([1, 1, 3, 2, 2], 0.4, &d);
        for kind in [SamplerKind::Ddpm, SamplerKind::Ddim, SamplerKind::DpmSolver2M] {
            let cfg = SamplerConfig { kind, steps: 25, eta: 0.0 };
            let mut noise = Noise::new(3);
            let x_t = noise.normal([1, 1, 3, 2, 2], &d);
            let out = sample(&s, cfg, x_t, &mut noise, |x, t| {
                let ab = s.alpha_bar(t);
                (x * ab.sqrt() as f32 - target.clone()) / (1.0 - ab).sqrt() as f32
            });
            let err = (out - target.clone()).abs().max().into_scalar();
            assert!(err < 1e-3, "{kind:?}: {err}");
        }
    }
}
