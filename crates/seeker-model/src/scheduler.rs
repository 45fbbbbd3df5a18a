//! Noise schedulers of the action head over device tensors: Diffusion Policy's training
//! noise (DDPM forward process, Ho et al. 2020) and its two samplers, DDPM ancestral sampling
//! and DDIM (Song et al. 2021), with the settings DP gives diffusers' `DDPMScheduler` and
//! `DDIMScheduler`: 100 training steps, the `squaredcos_cap_v2` β schedule, ε-prediction,
//! x̂₀ clipped to [-1, 1] (the actions are normalised to that range), "leading" timestep
//! spacing with offset 0, and ᾱ = 1 before the first step (DDIM's `set_alpha_to_one`).
//!
//! Schedule coefficients and timesteps are host `f64` scalars; the samples, noise
//! predictions and any noise a stochastic step draws stay on the device (the noise comes
//! from the device generator), so a sampling loop ([`denoise`]) reads nothing back
//! between steps. Every sample tensor is `[B, horizon, A]`.

use burn::prelude::*;
use burn::tensor::Distribution;
use serde::{Deserialize, Serialize};

use crate::error::{Result, SeekerError};

/// What the denoising network predicts (diffusers' `prediction_type`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Prediction {
    /// The noise ε (Diffusion Policy's, the paper's).
    #[default]
    Epsilon,
    /// The clean sample x₀ (DP3's `prediction_type: sample`).
    Sample,
}

/// The β schedule of the forward process and the products `ᾱ_t = ∏_{s ≤ t} (1 − β_s)`.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseSchedule {
    pub betas: Vec<f64>,
    pub alphas_cumprod: Vec<f64>,
    /// Clip the predicted x̂₀ to [-1, 1] in every reverse step.
    pub clip_sample: bool,
    /// What the network's output is.
    pub prediction: Prediction,
}

/// `ᾱ(t) = cos²(((t + 0.008) / 1.008) · π/2)`, the cosine schedule of Nichol & Dhariwal.
fn alpha_bar(t: f64) -> f64 {
    ((t + 0.008) / 1.008 * std::f64::consts::FRAC_PI_2)
        .cos()
        .powi(2)
}

impl NoiseSchedule {
    /// `squaredcos_cap_v2` with `steps` training steps: `β_i = min(1 − ᾱ((i+1)/N) / ᾱ(i/N), 0.999)`.
    pub fn squaredcos_cap_v2(steps: usize) -> Self {
        let n = steps as f64;
        let betas: Vec<f64> = (0..steps)
            .map(|i| (1.0 - alpha_bar((i as f64 + 1.0) / n) / alpha_bar(i as f64 / n)).min(0.999))
            .collect();
        let mut acc = 1.0;
        let alphas_cumprod = betas
            .iter()
            .map(|b| {
                acc *= 1.0 - b;
                acc
            })
            .collect();
        NoiseSchedule {
            betas,
            alphas_cumprod,
            clip_sample: true,
            prediction: Prediction::Epsilon,
        }
    }

    /// The same schedule for a network that predicts `prediction`.
    pub fn with_prediction(mut self, prediction: Prediction) -> Self {
        self.prediction = prediction;
        self
    }

    /// Diffusion Policy's default: 100 steps.
    pub fn diffusion_policy() -> Self {
        Self::squaredcos_cap_v2(100)
    }

    pub fn train_steps(&self) -> usize {
        self.betas.len()
    }

    /// `(√ᾱ_t, √(1 − ᾱ_t))`: `x_t = √ᾱ_t · x₀ + √(1 − ᾱ_t) · ε`. Panics if `t ≥ train_steps`.
    pub fn add_noise_coeffs(&self, t: usize) -> (f64, f64) {
        let a = self.alphas_cumprod[t];
        (a.sqrt(), (1.0 - a).sqrt())
    }

    /// `ᾱ` at a previous timestep; 1 before the first one (`prev < 0`: DDPM's `one`, DDIM's
    /// `final_alpha_cumprod` with `set_alpha_to_one`).
    fn alpha_prev(&self, prev: i64) -> f64 {
        if prev >= 0 {
            self.alphas_cumprod[prev as usize]
        } else {
            1.0
        }
    }

    /// x̂₀ from the network's output: `(x_t − √(1 − ᾱ_t)·ε) / √ᾱ_t` for an ε-prediction, the
    /// output itself for a sample prediction; clipped to [-1, 1] when `clip_sample`.
    /// model_output, sample: `[B, horizon, A]` → `[B, horizon, A]`.
    fn predict_x0(&self, model_output: Tensor<3>, t: usize, sample: Tensor<3>) -> Tensor<3> {
        let a_t = self.alphas_cumprod[t];
        let x0 = match self.prediction {
            Prediction::Epsilon => {
                (sample - model_output.mul_scalar((1.0 - a_t).sqrt())).div_scalar(a_t.sqrt())
            }
            Prediction::Sample => model_output,
        };
        if self.clip_sample {
            x0.clamp(-1.0, 1.0)
        } else {
            x0
        }
    }

    /// ε from the network's output, before any clipping (diffusers' `pred_epsilon`): the output
    /// itself for an ε-prediction, `(x_t − √ᾱ_t·x̂₀) / √(1 − ᾱ_t)` for a sample prediction.
    /// model_output, sample: `[B, horizon, A]` → `[B, horizon, A]`.
    fn predict_eps(&self, model_output: Tensor<3>, t: usize, sample: Tensor<3>) -> Tensor<3> {
        match self.prediction {
            Prediction::Epsilon => model_output,
            Prediction::Sample => {
                let a_t = self.alphas_cumprod[t];
                (sample - model_output.mul_scalar(a_t.sqrt())).div_scalar((1.0 - a_t).sqrt())
            }
        }
    }
}

/// Diffusers' "leading" spacing with `steps_offset` 0: `k · ⌊N/n⌋` for `k = n−1, …, 0`.
fn leading_timesteps(train_steps: usize, n: usize) -> Vec<usize> {
    let ratio = train_steps / n.max(1);
    (0..n.max(1)).rev().map(|k| k * ratio).collect()
}

/// The timestep a reverse step from `t` lands on: `t − ⌊N/n⌋` (negative after the last).
fn prev_timestep(t: usize, train_steps: usize, n: usize) -> i64 {
    t as i64 - (train_steps / n.max(1)) as i64
}

/// A diffusion scheduler on device tensors: the forward noising of training and one reverse
/// step of a sampler. Samples are `[B, horizon, A]`.
pub trait Scheduler: std::fmt::Debug + Send + Sync {
    /// The β / ᾱ schedule it was trained with.
    fn schedule(&self) -> &NoiseSchedule;

    /// Number of training timesteps `N`.
    fn train_steps(&self) -> usize {
        self.schedule().train_steps()
    }

    /// `x_t = √ᾱ_t · x₀ + √(1 − ᾱ_t) · ε` with one timestep per row. The coefficients are
    /// computed in `f64` on the host, cast to `f32` and sent as `[B, 1, 1]` tensors.
    /// x0, noise `[B, horizon, A]`, `timesteps.len() == B` → `[B, horizon, A]`.
    /// Panics if a timestep is `≥ train_steps`.
    fn add_noise(&self, x0: Tensor<3>, noise: Tensor<3>, timesteps: &[usize]) -> Tensor<3> {
        let b = timesteps.len();
        let device = x0.device();
        let (ca, cb): (Vec<f32>, Vec<f32>) = timesteps
            .iter()
            .map(|&k| {
                let (x, y) = self.schedule().add_noise_coeffs(k);
                (x as f32, y as f32)
            })
            .unzip();
        let ca = Tensor::<1>::from_floats(ca.as_slice(), &device).reshape([b, 1, 1]);
        let cb = Tensor::<1>::from_floats(cb.as_slice(), &device).reshape([b, 1, 1]);
        x0 * ca + noise * cb
    }

    /// Number of reverse steps `n` of a sample.
    fn inference_steps(&self) -> usize;

    /// The inference timesteps, descending ("leading" spacing, offset 0): `k · ⌊N/n⌋`.
    fn timesteps(&self) -> Vec<usize> {
        leading_timesteps(self.train_steps(), self.inference_steps())
    }

    /// One reverse step from timestep `t` to the next inference timestep, with the noise
    /// of a stochastic step drawn from the device generator.
    /// model_output (the predicted ε), sample (`x_t`): `[B, horizon, A]` → `x_{t_prev}` `[B, horizon, A]`.
    fn step(&self, model_output: Tensor<3>, t: usize, sample: Tensor<3>) -> Tensor<3> {
        self.step_with_noise(model_output, t, sample, None)
    }

    /// [`Scheduler::step`] with the standard normal noise `z` given (`[B, horizon, A]`); `None`
    /// draws it on the device. `z` is unused (and nothing drawn) where the step's standard
    /// deviation is 0. model_output, sample `[B, horizon, A]` → `[B, horizon, A]`.
    /// Panics if `t ≥ train_steps`.
    fn step_with_noise(
        &self,
        model_output: Tensor<3>,
        t: usize,
        sample: Tensor<3>,
        noise: Option<Tensor<3>>,
    ) -> Tensor<3>;
}

/// `mean + std · z` for a step of standard deviation `std`: `z` is the given noise, else drawn
/// on the device; with `std = 0` the mean itself, and nothing is drawn.
/// mean, noise `[B, horizon, A]` → `[B, horizon, A]`.
fn with_noise(mean: Tensor<3>, std: f64, noise: Option<Tensor<3>>) -> Tensor<3> {
    if std <= 0.0 {
        return mean;
    }
    let z = noise.unwrap_or_else(|| {
        Tensor::<3>::random(mean.dims(), Distribution::Normal(0.0, 1.0), &mean.device())
    });
    mean + z.mul_scalar(std)
}

/// DDPM ancestral sampling (diffusers' `DDPMScheduler` as DP configures it: ε-prediction,
/// `fixed_small` variance, x̂₀ clipped): `x_{t'} = μ̃(x_t, x̂₀) + σ_t · z` with the posterior
/// mean `μ̃ = √ᾱ_{t'}·β_t/(1−ᾱ_t) · x̂₀ + √α_t·(1−ᾱ_{t'})/(1−ᾱ_t) · x_t` and
/// `σ_t² = max((1−ᾱ_{t'})/(1−ᾱ_t) · β_t, 1e-20)`, `σ = 0` at `t = 0`; here `t' = t − ⌊N/n⌋`,
/// `α_t = ᾱ_t/ᾱ_{t'}` and `β_t = 1 − α_t`.
#[derive(Debug, Clone, PartialEq)]
pub struct DdpmScheduler {
    pub schedule: NoiseSchedule,
    pub inference_steps: usize,
}

impl DdpmScheduler {
    /// DDPM with `inference_steps` reverse steps (DP: all of the training steps).
    pub fn new(schedule: NoiseSchedule, inference_steps: usize) -> Self {
        DdpmScheduler {
            schedule,
            inference_steps,
        }
    }

    /// `(c_x0, c_xt, σ)` of the step from `t`: mean `c_x0·x̂₀ + c_xt·x_t`, standard deviation `σ`.
    fn coeffs(&self, t: usize) -> (f64, f64, f64) {
        let s = &self.schedule;
        let prev = prev_timestep(t, s.train_steps(), self.inference_steps);
        let a_t = s.alphas_cumprod[t];
        let a_prev = s.alpha_prev(prev);
        let (b_t, b_prev) = (1.0 - a_t, 1.0 - a_prev);
        let alpha_t = a_t / a_prev;
        let beta_t = 1.0 - alpha_t;
        let c_x0 = a_prev.sqrt() * beta_t / b_t;
        let c_xt = alpha_t.sqrt() * b_prev / b_t;
        let std = if t > 0 {
            (b_prev / b_t * beta_t).max(1e-20).sqrt()
        } else {
            0.0
        };
        (c_x0, c_xt, std)
    }
}

impl Scheduler for DdpmScheduler {
    fn schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    fn inference_steps(&self) -> usize {
        self.inference_steps
    }

    /// model_output, sample `[B, horizon, A]` → `[B, horizon, A]`.
    fn step_with_noise(
        &self,
        model_output: Tensor<3>,
        t: usize,
        sample: Tensor<3>,
        noise: Option<Tensor<3>>,
    ) -> Tensor<3> {
        let (c_x0, c_xt, std) = self.coeffs(t);
        let x0 = self.schedule.predict_x0(model_output, t, sample.clone());
        with_noise(x0.mul_scalar(c_x0) + sample.mul_scalar(c_xt), std, noise)
    }
}

/// DDIM (diffusers' `DDIMScheduler` as DP configures it: ε-prediction, x̂₀ clipped,
/// `set_alpha_to_one`, offset 0, and the raw model output in the direction term, i.e.
/// `use_clipped_model_output = false`):
/// `x_{t'} = √ᾱ_{t'} · x̂₀ + √(1 − ᾱ_{t'} − σ_t²) · ε + σ_t · z` with
/// `σ_t = η · √((1−ᾱ_{t'})/(1−ᾱ_t) · (1 − ᾱ_t/ᾱ_{t'}))`, `t' = t − ⌊N/n⌋` and `ᾱ_{t'} = 1`
/// for `t' < 0`. `η = 0` is deterministic (DP's setting); `η = 1` with `n = N` is DDPM.
#[derive(Debug, Clone, PartialEq)]
pub struct DdimScheduler {
    pub schedule: NoiseSchedule,
    pub inference_steps: usize,
    pub eta: f64,
}

impl DdimScheduler {
    /// Deterministic DDIM (η = 0, DP's) with `inference_steps` reverse steps.
    pub fn new(schedule: NoiseSchedule, inference_steps: usize) -> Self {
        DdimScheduler {
            schedule,
            inference_steps,
            eta: 0.0,
        }
    }

    /// `(√ᾱ_{t'}, √(1 − ᾱ_{t'} − σ²), σ)` of the step from `t`.
    fn coeffs(&self, t: usize) -> (f64, f64, f64) {
        let s = &self.schedule;
        let prev = prev_timestep(t, s.train_steps(), self.inference_steps);
        let a_t = s.alphas_cumprod[t];
        let a_prev = s.alpha_prev(prev);
        let variance = (1.0 - a_prev) / (1.0 - a_t) * (1.0 - a_t / a_prev);
        let std = self.eta * variance.sqrt();
        // ≥ 0 for η ≤ 1; the max only absorbs rounding.
        let dir = (1.0 - a_prev - std * std).max(0.0).sqrt();
        (a_prev.sqrt(), dir, std)
    }
}

impl Scheduler for DdimScheduler {
    fn schedule(&self) -> &NoiseSchedule {
        &self.schedule
    }

    fn inference_steps(&self) -> usize {
        self.inference_steps
    }

    /// model_output, sample `[B, horizon, A]` → `[B, horizon, A]`.
    fn step_with_noise(
        &self,
        model_output: Tensor<3>,
        t: usize,
        sample: Tensor<3>,
        noise: Option<Tensor<3>>,
    ) -> Tensor<3> {
        let (c_x0, c_eps, std) = self.coeffs(t);
        let x0 = self
            .schedule
            .predict_x0(model_output.clone(), t, sample.clone());
        let eps = self.schedule.predict_eps(model_output, t, sample);
        with_noise(x0.mul_scalar(c_x0) + eps.mul_scalar(c_eps), std, noise)
    }
}

/// The whole reverse process from `x_T`: at every inference timestep `k`,
/// `x ← scheduler.step(eps_model(x, k), k, x)`. Nothing is read back to the host.
/// x_t `[B, horizon, A]`; `eps_model`: (`[B, horizon, A]`, timestep) → ε `[B, horizon, A]`;
/// → x₀ `[B, horizon, A]`.
pub fn denoise(
    scheduler: &dyn Scheduler,
    x_t: Tensor<3>,
    eps_model: impl FnMut(Tensor<3>, usize) -> Tensor<3>,
) -> Tensor<3> {
    denoise_with_noise(scheduler, x_t, eps_model, || None)
}

/// [`denoise`] with each step's noise `z` from `noise` (`None`: the device generator), called
/// once per step whether or not the step uses it.
pub fn denoise_with_noise(
    scheduler: &dyn Scheduler,
    x_t: Tensor<3>,
    mut eps_model: impl FnMut(Tensor<3>, usize) -> Tensor<3>,
    mut noise: impl FnMut() -> Option<Tensor<3>>,
) -> Tensor<3> {
    let mut x = x_t;
    for k in scheduler.timesteps() {
        let eps = eps_model(x.clone(), k);
        x = scheduler.step_with_noise(eps, k, x, noise());
    }
    x
}

/// DDPM's default number of reverse steps in DP: all 100 training steps.
fn ddpm_default_steps() -> usize {
    100
}

/// DDIM's default number of reverse steps: DP's DDIM configs
/// (`train_diffusion_unet_real_hybrid_workspace.yaml`, `num_inference_steps: 8`).
fn ddim_default_steps() -> usize {
    8
}

/// The sampler of the action head, as written in an experiment file, e.g.
/// `kind = "ddim"`, `inference_steps = 8`, `eta = 0.0`. Unknown keys are refused (so is
/// `eta` with `ddpm`). Default: DDPM with 100 steps.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SchedulerConfig {
    Ddpm {
        #[serde(default = "ddpm_default_steps")]
        inference_steps: usize,
    },
    Ddim {
        #[serde(default = "ddim_default_steps")]
        inference_steps: usize,
        /// Weight of the stochastic part, 0 (deterministic, DP's) to 1 (DDPM's variance).
        #[serde(default)]
        eta: f64,
    },
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        SchedulerConfig::Ddpm {
            inference_steps: ddpm_default_steps(),
        }
    }
}

impl SchedulerConfig {
    /// DDIM with DP's settings: 8 steps, η = 0.
    pub fn ddim() -> Self {
        SchedulerConfig::Ddim {
            inference_steps: ddim_default_steps(),
            eta: 0.0,
        }
    }

    /// The scheduler over `schedule`; refuses `inference_steps` outside `1..=train_steps`
    /// and `eta` outside [0, 1].
    pub fn build(&self, schedule: NoiseSchedule) -> Result<Box<dyn Scheduler>> {
        let n = schedule.train_steps();
        let steps = match self {
            SchedulerConfig::Ddpm { inference_steps } => *inference_steps,
            SchedulerConfig::Ddim {
                inference_steps, ..
            } => *inference_steps,
        };
        if steps == 0 || steps > n {
            return Err(SeekerError::Invalid(format!(
                "sampler inference_steps {steps} must be in 1..={n} (the training steps)"
            )));
        }
        Ok(match self {
            SchedulerConfig::Ddpm { inference_steps } => Box::new(DdpmScheduler {
                schedule,
                inference_steps: *inference_steps,
            }),
            SchedulerConfig::Ddim {
                inference_steps,
                eta,
            } => {
                if !(0.0..=1.0).contains(eta) {
                    return Err(SeekerError::Invalid(format!(
                        "sampler eta {eta} must be in [0, 1]"
                    )));
                }
                Box::new(DdimScheduler {
                    schedule,
                    inference_steps: *inference_steps,
                    eta: *eta,
                })
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const B: usize = 2;
    const H: usize = 4;
    const A: usize = 3;

    fn host(t: Tensor<3>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().expect("f32 tensor")
    }

    fn tensor(v: &[f32], device: &Device) -> Tensor<3> {
        Tensor::<1>::from_floats(v, device).reshape([B, H, A])
    }

    /// A deterministic value in [-0.9, 0.9] / about N(0, 1), so tests need no host RNG.
    fn points(n: usize, seed: u32) -> Vec<f32> {
        (0..n)
            .map(|i| (((i as u32 * 7919 + seed * 104_729) % 1000) as f32 / 999.0 * 1.8) - 0.9)
            .collect()
    }
    fn normals(n: usize, seed: u32) -> Vec<f32> {
        points(n, seed).iter().map(|p| p * 1.9).collect()
    }

    fn ddpm(steps: usize) -> DdpmScheduler {
        DdpmScheduler {
            schedule: NoiseSchedule::diffusion_policy(),
            inference_steps: steps,
        }
    }
    fn ddim(steps: usize, eta: f64) -> DdimScheduler {
        DdimScheduler {
            schedule: NoiseSchedule::diffusion_policy(),
            inference_steps: steps,
            eta,
        }
    }

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max)
    }

    #[test]
    fn schedule_matches_the_closed_form() {
        let s = NoiseSchedule::diffusion_policy();
        assert_eq!(s.train_steps(), 100);
        // Without the 0.999 cap the product telescopes: ᾱ_t = ᾱ((t+1)/N) / ᾱ(0).
        for t in [0usize, 1, 10, 50, 98] {
            let want = alpha_bar((t as f64 + 1.0) / 100.0) / alpha_bar(0.0);
            assert!((s.alphas_cumprod[t] - want).abs() < 1e-12, "t={t}");
        }
        // the last β is capped: ᾱ(1) = cos²(π/2) ≈ 0 would give β = 1
        assert_eq!(s.betas[99], 0.999);
        assert!(s.betas.windows(2).all(|w| w[1] >= w[0]), "β increases");
        // first β of DP's schedule
        assert!((s.betas[0] - (1.0 - alpha_bar(0.01) / alpha_bar(0.0))).abs() < 1e-15);
        assert_eq!(ddpm(100).timesteps()[..3], [99, 98, 97]);
        assert_eq!(
            ddpm(10).timesteps(),
            vec![90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
        );
    }

    #[test]
    fn ddim_timesteps_are_diffusers_leading_spacing() {
        // DDIMScheduler(num_train_timesteps=100, steps_offset=0).set_timesteps(n):
        // arange(n) · (100 // n), reversed.
        assert_eq!(
            ddim(8, 0.0).timesteps(),
            vec![84, 72, 60, 48, 36, 24, 12, 0]
        );
        assert_eq!(
            ddim(16, 0.0).timesteps(),
            vec![90, 84, 78, 72, 66, 60, 54, 48, 42, 36, 30, 24, 18, 12, 6, 0]
        );
        assert_eq!(
            ddim(100, 0.0).timesteps(),
            (0..100).rev().collect::<Vec<_>>()
        );
    }

    #[test]
    fn ddim_with_eta_one_and_every_step_is_ddpm() {
        // η = 1 gives DDIM the posterior variance of DDPM, and with n = N the same previous
        // timestep; fed the same ε and z the two steps agree wherever x̂₀ is not clipped.
        let device = Device::flex();
        let (p, q) = (ddpm(100), ddim(100, 1.0));
        let x0 = tensor(&points(B * H * A, 1), &device);
        let eps = tensor(&normals(B * H * A, 2), &device);
        let z = tensor(&normals(B * H * A, 3), &device);
        for t in (0..100).rev() {
            let xt = p.add_noise(x0.clone(), eps.clone(), &[t; B]);
            let a = host(p.step_with_noise(eps.clone(), t, xt.clone(), Some(z.clone())));
            let b = host(q.step_with_noise(eps.clone(), t, xt, Some(z.clone())));
            assert!(max_diff(&a, &b) < 1e-5, "t={t}: {}", max_diff(&a, &b));
        }
    }

    /// DP3's `prediction_type: sample`: fed the true x₀, a sample-predicting DDIM (DP3's 10
    /// steps) and DDPM step exactly as the ε-predicting ones fed the true ε, wherever x₀ is
    /// inside the clip.
    #[test]
    fn a_sample_prediction_steps_as_the_matching_noise_prediction() {
        let device = Device::flex();
        let x0v: Vec<f32> = points(B * H * A, 6).iter().map(|v| v * 0.9).collect();
        let (x0, eps) = (
            tensor(&x0v, &device),
            tensor(&normals(B * H * A, 7), &device),
        );
        let z = tensor(&normals(B * H * A, 8), &device);
        let sample = NoiseSchedule::diffusion_policy().with_prediction(Prediction::Sample);
        let pairs: [(Box<dyn Scheduler>, Box<dyn Scheduler>); 2] = [
            (
                Box::new(ddim(10, 0.0)),
                Box::new(DdimScheduler::new(sample.clone(), 10)),
            ),
            (
                Box::new(ddpm(100)),
                Box::new(DdpmScheduler::new(sample, 100)),
            ),
        ];
        for (by_eps, by_x0) in &pairs {
            for t in by_eps.timesteps().into_iter().step_by(3) {
                let xt = by_eps.add_noise(x0.clone(), eps.clone(), &[t; B]);
                let a = host(by_eps.step_with_noise(eps.clone(), t, xt.clone(), Some(z.clone())));
                let b = host(by_x0.step_with_noise(x0.clone(), t, xt, Some(z.clone())));
                assert!(max_diff(&a, &b) < 2e-4, "t={t}: {}", max_diff(&a, &b));
            }
        }
    }

    #[test]
    fn a_perfect_noise_prediction_gives_the_closed_forms() {
        let device = Device::flex();
        let s = NoiseSchedule::diffusion_policy();
        let x0v = points(B * H * A, 4);
        let epsv = normals(B * H * A, 5);
        let (x0, eps) = (tensor(&x0v, &device), tensor(&epsv, &device));
        let zeros = Tensor::<3>::zeros([B, H, A], &device);
        let ones = Tensor::<3>::ones([B, H, A], &device);
        // DDPM: the mean is the posterior mean μ̃(x_t, x₀) of q(x_{t−1} | x_t, x₀), the
        // standard deviation that of `fixed_small`.
        let p = ddpm(100);
        for t in [1usize, 40, 99] {
            let xt = p.add_noise(x0.clone(), eps.clone(), &[t; B]);
            let xtv = host(xt.clone());
            let mean = host(p.step_with_noise(eps.clone(), t, xt.clone(), Some(zeros.clone())));
            let plus = host(p.step_with_noise(eps.clone(), t, xt, Some(ones.clone())));
            let (a_t, a_prev, beta) = (s.alphas_cumprod[t], s.alphas_cumprod[t - 1], s.betas[t]);
            for i in 0..B * H * A {
                let want = a_prev.sqrt() * beta / (1.0 - a_t) * x0v[i] as f64
                    + (1.0 - beta).sqrt() * (1.0 - a_prev) / (1.0 - a_t) * xtv[i] as f64;
                assert!(
                    (mean[i] as f64 - want).abs() < 1e-5,
                    "t={t} i={i}: {} vs {want}",
                    mean[i]
                );
            }
            let want_std = ((1.0 - a_prev) / (1.0 - a_t) * beta).sqrt() as f32;
            let std: Vec<f32> = plus.iter().zip(&mean).map(|(a, b)| a - b).collect();
            assert!(
                max_diff(&std, &vec![want_std; std.len()]) < 1e-5,
                "t={t} std"
            );
        }
        // DDPM's last step returns x̂₀ itself and ignores the noise.
        let xt = p.add_noise(x0.clone(), eps.clone(), &[0; B]);
        let last = host(p.step_with_noise(eps.clone(), 0, xt, Some(ones.clone())));
        assert!(max_diff(&last, &x0v) < 1e-5);
        // x̂₀ outside [-1, 1] is clipped.
        let far = Tensor::<3>::full([B, H, A], 5.0, &device);
        let clipped = host(p.step_with_noise(zeros.clone(), 0, far, None));
        assert!(max_diff(&clipped, &[1.0; B * H * A]) < 1e-6);

        // DDIM, η = 0: x_{t'} = √ᾱ_{t'}·x₀ + √(1 − ᾱ_{t'})·ε exactly, ᾱ_{t'} = 1 after t = 0.
        let q = ddim(8, 0.0);
        for t in q.timesteps() {
            let xt = q.add_noise(x0.clone(), eps.clone(), &[t; B]);
            let got = host(q.step_with_noise(eps.clone(), t, xt, Some(ones.clone())));
            let a_prev = if t >= 12 {
                s.alphas_cumprod[t - 12]
            } else {
                1.0
            };
            let want: Vec<f32> = x0v
                .iter()
                .zip(&epsv)
                .map(|(x, e)| {
                    (a_prev.sqrt() * *x as f64 + (1.0 - a_prev).sqrt() * *e as f64) as f32
                })
                .collect();
            assert!(
                max_diff(&got, &want) < 1e-5,
                "t={t}: {}",
                max_diff(&got, &want)
            );
        }
    }

    /// The ideal ε-predictor of a single data point x₀: `(x_t − √ᾱ_t x₀) / √(1 − ᾱ_t)`,
    /// with tensor ops only. x, x0 `[B, horizon, A]` → `[B, horizon, A]`.
    fn ideal_eps(s: &NoiseSchedule, x: Tensor<3>, t: usize, x0: &Tensor<3>) -> Tensor<3> {
        let (ca, cb) = s.add_noise_coeffs(t);
        (x - x0.clone().mul_scalar(ca)).div_scalar(cb)
    }

    #[test]
    fn ddim_in_eight_steps_reaches_a_single_data_point() {
        let device = Device::flex();
        let s = NoiseSchedule::diffusion_policy();
        let x0v = points(B * H * A, 6);
        let x0 = tensor(&x0v, &device);
        let q = ddim(8, 0.0);
        let start = Tensor::<3>::random([B, H, A], Distribution::Normal(0.0, 1.0), &device);
        let out = host(denoise(&q, start, |x, t| ideal_eps(&s, x, t, &x0)));
        assert!(max_diff(&out, &x0v) < 1e-4, "{}", max_diff(&out, &x0v));
        // a wrong predictor (ε = 0) does not get there: the test can fail
        let start = Tensor::<3>::random([B, H, A], Distribution::Normal(0.0, 1.0), &device);
        let off = host(denoise(&q, start, |x, _| x.zeros_like()));
        assert!(max_diff(&off, &x0v) > 1e-2);
    }

    #[test]
    fn a_full_loop_runs_on_the_device_and_reads_only_at_the_end() {
        // 16 stochastic DDIM steps and 100 DDPM steps, noise from the device generator; the
        // ideal predictor makes every x̂₀ exact and the last step noise-free, so both land on x₀.
        let device = Device::flex();
        let s = NoiseSchedule::diffusion_policy();
        let x0v = points(B * H * A, 7);
        let x0 = tensor(&x0v, &device);
        let samplers: [Box<dyn Scheduler>; 2] = [Box::new(ddim(16, 1.0)), Box::new(ddpm(100))];
        for sched in samplers {
            let mut calls = 0;
            let start = Tensor::<3>::random([B, H, A], Distribution::Normal(0.0, 1.0), &device);
            let out = denoise(sched.as_ref(), start, |x, t| {
                calls += 1;
                ideal_eps(&s, x, t, &x0)
            });
            assert_eq!(calls, sched.inference_steps());
            let out = host(out);
            assert!(
                max_diff(&out, &x0v) < 1e-4,
                "{sched:?}: {}",
                max_diff(&out, &x0v)
            );
        }
        // and the non-test code of this file has no read-back at all
        let src = include_str!("scheduler.rs");
        let body = src.split("#[cfg(test)]").next().unwrap_or(src);
        for call in ["into_data", "to_data", "into_scalar", "to_vec"] {
            assert!(!body.contains(call), "scheduler code calls {call}");
        }
    }

    #[test]
    fn add_noise_is_the_training_losses_arithmetic_bit_for_bit() {
        // The arithmetic of `Seeker::diffusion_loss` (and `DdpmSchedule::add_noise_coeffs`):
        // √ᾱ and √(1 − ᾱ) in f64, cast to f32, `[B, 1, 1]` tensors, x₀·ca + ε·cb.
        let device = Device::flex();
        let s = NoiseSchedule::diffusion_policy();
        let sched = ddim(8, 0.0);
        let (rows, h, a) = (5, 4, 3);
        let x0 = Tensor::<1>::from_floats(points(rows * h * a, 8).as_slice(), &device)
            .reshape([rows, h, a]);
        let eps = Tensor::<1>::from_floats(normals(rows * h * a, 9).as_slice(), &device)
            .reshape([rows, h, a]);
        let steps = [0usize, 1, 37, 98, 99];
        let ca: Vec<f32> = steps
            .iter()
            .map(|&k| s.alphas_cumprod[k].sqrt() as f32)
            .collect();
        let cb: Vec<f32> = steps
            .iter()
            .map(|&k| (1.0 - s.alphas_cumprod[k]).sqrt() as f32)
            .collect();
        let ca = Tensor::<1>::from_floats(ca.as_slice(), &device).reshape([rows, 1, 1]);
        let cb = Tensor::<1>::from_floats(cb.as_slice(), &device).reshape([rows, 1, 1]);
        let want = host(x0.clone() * ca + eps.clone() * cb);
        let got = host(sched.add_noise(x0, eps, &steps));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&got), bits(&want));
    }

    #[test]
    fn the_config_names_the_sampler_with_dps_defaults() {
        #[derive(Deserialize)]
        struct File {
            sampler: SchedulerConfig,
        }
        let parse = |s: &str| toml::from_str::<File>(s).map(|f| f.sampler);
        assert_eq!(
            parse("[sampler]\nkind = \"ddim\"\n").expect("ddim"),
            SchedulerConfig::ddim()
        );
        assert_eq!(
            parse("[sampler]\nkind = \"ddpm\"\n").expect("ddpm"),
            SchedulerConfig::default()
        );
        assert_eq!(
            parse("[sampler]\nkind = \"ddim\"\ninference_steps = 16\neta = 0.5\n")
                .expect("ddim 16"),
            SchedulerConfig::Ddim {
                inference_steps: 16,
                eta: 0.5
            }
        );
        assert!(parse("[sampler]\nkind = \"ddim\"\nsteps = 16\n").is_err());
        assert!(parse("[sampler]\nkind = \"ddpm\"\neta = 0.0\n").is_err());
        assert!(parse("[sampler]\nkind = \"euler\"\n").is_err());

        let s = NoiseSchedule::diffusion_policy;
        let built = SchedulerConfig::ddim().build(s()).expect("default ddim");
        assert_eq!(built.timesteps().len(), 8);
        assert_eq!(
            SchedulerConfig::default()
                .build(s())
                .expect("ddpm")
                .timesteps()
                .len(),
            100
        );
        for bad in [
            SchedulerConfig::Ddpm { inference_steps: 0 },
            SchedulerConfig::Ddpm {
                inference_steps: 101,
            },
            SchedulerConfig::Ddim {
                inference_steps: 8,
                eta: 1.5,
            },
            SchedulerConfig::Ddim {
                inference_steps: 8,
                eta: f64::NAN,
            },
        ] {
            assert!(bad.build(s()).is_err(), "{bad:?}");
        }
        let back: SchedulerConfig =
            toml::from_str(&toml::to_string(&SchedulerConfig::ddim()).expect("ser")).expect("de");
        assert_eq!(back, SchedulerConfig::ddim());
    }
}
