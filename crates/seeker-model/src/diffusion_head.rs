//! The action head: Diffusion Policy's conditional 1-D U-Net ([`crate::unet`]) with a
//! [`Scheduler`], kept apart the way DP's `diffusion_unet_hybrid_image_policy.py` keeps them:
//!
//! | DP | here |
//! | --- | --- |
//! | `compute_loss` | [`DiffusionHead::compute_loss`]: the training objective on a batch |
//! | `conditional_sample` | [`DiffusionHead::conditional_sample`]: the reverse process, on the device; [`DiffusionHead::conditional_sample_seeded`] with host noise from a seeded generator |
//! | `predict_action` | [`DiffusionHead::predict_action`]: an action chunk for any objective |
//!
//! The head knows nothing of where its condition comes from: Seeker's readout conditions it
//! during ROI learning, a policy's image encoders condition it downstream.
//!
//! The objectives of the paper's §6 ablation are heads behind the same two calls:
//! DDPM ε-prediction (the paper's), direct regression, rectified-flow matching and IMLE.

use burn::prelude::*;
use burn::tensor::Distribution;
use rand::Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::scheduler::{denoise, denoise_with_noise, Prediction, Scheduler};
use crate::unet::{ConditionalUnet1d, UnetConfig};

/// What the action head is trained with (paper §6 compares the ROIs of all four).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// DDPM ε-prediction (the paper's choice).
    #[default]
    Diffusion,
    /// Direct regression of the action chunk (BC).
    Regression,
    /// Rectified-flow velocity matching.
    FlowMatching,
    /// Implicit maximum likelihood: the nearest of several one-step samples is pulled to the data.
    Imle,
}

/// The head's shape; the defaults are Diffusion Policy's.
#[derive(Config, Debug)]
pub struct DiffusionHeadConfig {
    /// Action dimension (7 for OSC_POSE deltas + gripper).
    pub action_dim: usize,
    /// Width of the global condition.
    pub cond_dim: usize,
    #[config(default = 16)]
    pub horizon: usize,
    #[config(default = "vec![256, 512, 1024]")]
    pub down_dims: Vec<usize>,
    /// Width of the diffusion-step embedding (DP: 256; the authors' Seeker head: 128).
    #[config(default = 256)]
    pub step_embed_dim: usize,
}

impl DiffusionHeadConfig {
    /// Errors on a policy's chunk that cannot work with this head: `n_obs` observation frames
    /// and `n_action_steps` executed actions must fit the horizon from the last frame on, and
    /// the horizon must halve at every U-Net level.
    pub fn check_chunk(
        &self,
        n_obs: usize,
        n_action_steps: usize,
    ) -> std::result::Result<(), String> {
        if n_obs == 0 || n_action_steps == 0 {
            return Err("n_obs and n_action_steps must be at least 1".into());
        }
        if n_obs - 1 + n_action_steps > self.horizon {
            return Err(format!(
                "n_obs - 1 + n_action_steps = {} exceeds the horizon {}",
                n_obs - 1 + n_action_steps,
                self.horizon
            ));
        }
        if !self
            .horizon
            .is_multiple_of(1 << self.down_dims.len().saturating_sub(1))
        {
            return Err(format!(
                "horizon {} must divide by 2^(levels - 1) for down_dims {:?}",
                self.horizon, self.down_dims
            ));
        }
        Ok(())
    }

    pub fn init(&self, device: &Device) -> DiffusionHead {
        DiffusionHead {
            unet: UnetConfig::new(self.action_dim, self.cond_dim)
                .with_down_dims(self.down_dims.clone())
                .with_step_embed_dim(self.step_embed_dim)
                .init(device),
            horizon: self.horizon,
            action_dim: self.action_dim,
        }
    }
}

/// The conditional U-Net that predicts noise (or, for the ablations, velocity or actions).
#[derive(Module, Debug)]
pub struct DiffusionHead {
    pub unet: ConditionalUnet1d,
    horizon: usize,
    action_dim: usize,
}

/// Euler steps of the flow-matching sampler (t from 0 to 1).
pub const FLOW_STEPS: usize = 10;

impl DiffusionHead {
    pub fn horizon(&self) -> usize {
        self.horizon
    }

    pub fn action_dim(&self) -> usize {
        self.action_dim
    }

    /// The network: noisy chunk `[B, horizon, A]`, one timestep per row, cond `[B, C]` →
    /// `[B, horizon, A]`.
    pub fn forward(&self, x: Tensor<3>, timesteps: &[f32], cond: Tensor<2>) -> Tensor<3> {
        self.unet.forward(x, timesteps, cond)
    }

    /// The training loss of `objective` (mean squared error of its target) on a batch:
    /// cond `[B, C]`, actions `[B, horizon, A]` normalised to [-1, 1] → `[1]`. Timesteps come
    /// from `rng`, noise from the device generator.
    pub fn compute_loss<R: Rng>(
        &self,
        objective: Objective,
        cond: Tensor<2>,
        actions: Tensor<3>,
        scheduler: &dyn Scheduler,
        imle_samples: usize,
        rng: &mut R,
    ) -> Tensor<1> {
        match objective {
            Objective::Diffusion => self.denoising_loss(cond, actions, scheduler, rng),
            Objective::Regression => self.regression_loss(cond, actions),
            Objective::FlowMatching => self.flow_matching_loss(cond, actions, rng),
            Objective::Imle => self.imle_loss(cond, actions, imle_samples),
        }
    }

    /// DDPM: `x_k = √ᾱ_k·a + √(1 − ᾱ_k)·ε`; the U-Net predicts ε (the paper's), or the
    /// actions `a` themselves when the scheduler's schedule says `Prediction::Sample` (DP3's).
    fn denoising_loss<R: Rng>(
        &self,
        cond: Tensor<2>,
        actions: Tensor<3>,
        scheduler: &dyn Scheduler,
        rng: &mut R,
    ) -> Tensor<1> {
        let [b, t, a] = actions.dims();
        let device = actions.device();
        let steps: Vec<usize> = (0..b)
            .map(|_| rng.random_range(0..scheduler.train_steps()))
            .collect();
        let noise = Tensor::<3>::random([b, t, a], Distribution::Normal(0.0, 1.0), &device);
        let sample_target = match scheduler.schedule().prediction {
            Prediction::Epsilon => None,
            Prediction::Sample => Some(actions.clone()),
        };
        let noisy = scheduler.add_noise(actions, noise.clone(), &steps);
        let timesteps: Vec<f32> = steps.iter().map(|&k| k as f32).collect();
        let pred = self.unet.forward(noisy, &timesteps, cond);
        let target = sample_target.unwrap_or(noise);
        (pred - target).powi_scalar(2).mean()
    }

    /// Direct regression (the BC ablation of paper §6): the same U-Net maps a zero chunk at
    /// timestep 0 and the condition to the actions.
    fn regression_loss(&self, cond: Tensor<2>, actions: Tensor<3>) -> Tensor<1> {
        let [b, _, _] = actions.dims();
        let pred = self.unet.forward(actions.zeros_like(), &vec![0.0; b], cond);
        (pred - actions).powi_scalar(2).mean()
    }

    /// Rectified-flow matching (paper §6 ablation): `x_t = (1 − t)·z + t·a` with `t ~ U(0, 1)`,
    /// the U-Net (timestep input `100·t`) predicts the velocity `a − z`.
    fn flow_matching_loss<R: Rng>(
        &self,
        cond: Tensor<2>,
        actions: Tensor<3>,
        rng: &mut R,
    ) -> Tensor<1> {
        let [b, t, a] = actions.dims();
        let device = actions.device();
        let ts: Vec<f32> = (0..b).map(|_| rng.random_range(0.0f32..1.0)).collect();
        let tt = Tensor::<1>::from_floats(ts.as_slice(), &device).reshape([b, 1, 1]);
        let z = Tensor::<3>::random([b, t, a], Distribution::Normal(0.0, 1.0), &device);
        let x = z.clone() * (tt.clone().neg() + 1.0) + actions.clone() * tt;
        let steps: Vec<f32> = ts.iter().map(|v| v * 100.0).collect();
        let pred = self.unet.forward(x, &steps, cond);
        (pred - (actions - z)).powi_scalar(2).mean()
    }

    /// IMLE (paper §6 ablation): `m` one-step samples per example from noise; the loss is the
    /// mean squared error of the nearest one to the data.
    fn imle_loss(&self, cond: Tensor<2>, actions: Tensor<3>, m: usize) -> Tensor<1> {
        let [b, t, a] = actions.dims();
        let c = cond.dims()[1];
        let device = actions.device();
        let z = Tensor::<3>::random([b * m, t, a], Distribution::Normal(0.0, 1.0), &device);
        let cond_m = cond.reshape([b, 1, c]).repeat_dim(1, m).reshape([b * m, c]);
        let pred = self.unet.forward(z, &vec![0.0; b * m], cond_m);
        let target = actions.reshape([b, 1, t * a]).repeat_dim(1, m);
        let dist = (pred.reshape([b, m, t * a]) - target)
            .powi_scalar(2)
            .mean_dim(2)
            .reshape([b, m]);
        dist.min_dim(1).mean()
    }

    /// The reverse diffusion process: cond `[B, C]` → actions `[B, horizon, A]` in [-1, 1].
    /// Starts from device noise and runs `scheduler.timesteps()`; nothing is read back to the
    /// host between steps.
    pub fn conditional_sample(&self, cond: Tensor<2>, scheduler: &dyn Scheduler) -> Tensor<3> {
        let b = cond.dims()[0];
        let device = cond.device();
        let x_t = Tensor::<3>::random(
            [b, self.horizon, self.action_dim],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        denoise(scheduler, x_t, |x, k| {
            self.unet.forward(x, &vec![k as f32; b], cond.clone())
        })
    }

    /// [`Self::conditional_sample`] with its noise drawn on the host from `rng`: the initial
    /// sample, then one `z` per reverse step (drawn even where the step is deterministic, so
    /// the draws do not depend on the sampler). The chunk depends only on `cond`, the weights
    /// and `rng`, not on what else draws from the device generator: closed-loop evaluation
    /// reseeds `rng` per episode, and its worker threads share one device.
    /// cond `[B, C]` → actions `[B, horizon, A]` in [-1, 1].
    pub fn conditional_sample_seeded<R: Rng + ?Sized>(
        &self,
        cond: Tensor<2>,
        scheduler: &dyn Scheduler,
        rng: &mut R,
    ) -> Tensor<3> {
        let b = cond.dims()[0];
        let device = cond.device();
        let shape = [b, self.horizon, self.action_dim];
        let x_t = host_normal(shape, rng, &device);
        denoise_with_noise(
            scheduler,
            x_t,
            |x, k| self.unet.forward(x, &vec![k as f32; b], cond.clone()),
            || Some(host_normal(shape, rng, &device)),
        )
    }

    /// An action chunk for the objective the head was trained with: cond `[B, C]` →
    /// `[B, horizon, A]` (normalised). Diffusion samples with `scheduler`; regression is one
    /// forward pass; flow matching integrates the velocity with [`FLOW_STEPS`] Euler steps;
    /// IMLE maps one noise draw.
    pub fn predict_action(
        &self,
        objective: Objective,
        cond: Tensor<2>,
        scheduler: &dyn Scheduler,
    ) -> Tensor<3> {
        let b = cond.dims()[0];
        let device = cond.device();
        let shape = [b, self.horizon, self.action_dim];
        match objective {
            Objective::Diffusion => self.conditional_sample(cond, scheduler),
            Objective::Regression => {
                self.unet
                    .forward(Tensor::<3>::zeros(shape, &device), &vec![0.0; b], cond)
            }
            Objective::FlowMatching => {
                let mut x = Tensor::<3>::random(shape, Distribution::Normal(0.0, 1.0), &device);
                let dt = 1.0 / FLOW_STEPS as f32;
                for i in 0..FLOW_STEPS {
                    let t = i as f32 * dt;
                    let v = self
                        .unet
                        .forward(x.clone(), &vec![100.0 * t; b], cond.clone());
                    x = x + v * dt;
                }
                x
            }
            Objective::Imle => {
                let z = Tensor::<3>::random(shape, Distribution::Normal(0.0, 1.0), &device);
                self.unet.forward(z, &vec![0.0; b], cond)
            }
        }
    }
}

/// Standard normal values of `shape`, drawn on the host from `rng` and sent to `device`.
fn host_normal<R: Rng + ?Sized>(shape: [usize; 3], rng: &mut R, device: &Device) -> Tensor<3> {
    let v: Vec<f32> = (0..shape.iter().product::<usize>())
        .map(|_| rng.sample::<f32, _>(StandardNormal))
        .collect();
    Tensor::<1>::from_floats(v.as_slice(), device).reshape(shape)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scheduler::{DdimScheduler, DdpmScheduler, NoiseSchedule};
    use burn::optim::{AdamWConfig, GradientsParams};
    use rand::SeedableRng;

    fn head(device: &Device, cond_dim: usize) -> DiffusionHead {
        crate::optim::materialise(
            DiffusionHeadConfig::new(2, cond_dim)
                .with_horizon(4)
                .with_down_dims(vec![16, 32])
                .init(device),
        )
    }

    #[test]
    fn the_head_learns_actions_from_a_clean_condition() {
        // The condition holds the answer (a one-hot cell); the U-Net must map it to the
        // action chunk. It plateaus near the action variance, then learns: initialised from
        // seeds 0..12 (release build) it fell below 0.01 by step 131-181. In a CI debug build
        // it once still sat at 0.53 at step 300, so the test gives it up to 1 500 steps and
        // stops at the first batch under 0.01; one that never learns stays near 0.56.
        let _rng = crate::device::rng_lock();
        let device = Device::flex().autodiff();
        device.seed(5);
        let cond_dim = 16;
        let mut model = crate::optim::materialise(
            DiffusionHeadConfig::new(2, cond_dim)
                .with_horizon(4)
                .with_down_dims(vec![32, 64])
                .init(&device),
        );
        let mut opt = AdamWConfig::new().init();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let schedule = DdimScheduler::new(NoiseSchedule::diffusion_policy(), 8);
        let mut last = f32::INFINITY;
        let mut reached = None;
        for step in 0..1500 {
            let mut cond = vec![0.0f32; 32 * cond_dim];
            let mut act = vec![0.0f32; 32 * 8];
            for i in 0..32 {
                let cell: usize = rng.random_range(0..16);
                cond[i * cond_dim + cell] = 1.0;
                for t in 0..4 {
                    act[i * 8 + t * 2] = (cell % 4) as f32 / 1.5 - 1.0;
                    act[i * 8 + t * 2 + 1] = (cell / 4) as f32 / 1.5 - 1.0;
                }
            }
            let cond = Tensor::<1>::from_floats(cond.as_slice(), &device).reshape([32, cond_dim]);
            let act = Tensor::<1>::from_floats(act.as_slice(), &device).reshape([32, 4, 2]);
            let loss = model.compute_loss(Objective::Regression, cond, act, &schedule, 1, &mut rng);
            last = loss.clone().into_scalar::<f32>();
            if last < 0.01 {
                reached = Some(step);
                break;
            }
            let g = GradientsParams::from_grads(loss.backward(), &model);
            model = opt.step(1e-3, model, g);
        }
        assert!(
            reached.is_some(),
            "regression loss {last} after 1 500 steps (action variance 0.56)"
        );
    }

    #[test]
    fn flow_matching_and_imle_learn_a_fixed_chunk_and_predict_it() {
        // The action chunk is the same for every sample (a ramp); both ablation objectives
        // must fit it from noise. IMLE's loss is the distance of its nearest sample, so it
        // falls towards 0; flow matching's towards the variance of the velocity given x_t.
        let _rng = crate::device::rng_lock();
        let device = Device::flex().autodiff();
        device.seed(9);
        let schedule = DdimScheduler::new(NoiseSchedule::diffusion_policy(), 8);
        for objective in [Objective::FlowMatching, Objective::Imle] {
            let mut model = head(&device, 4);
            let mut opt = AdamWConfig::new().init();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
            let ramp: Vec<f32> = (0..16 * 8).map(|i| ((i % 8) as f32 / 4.0) - 0.9).collect();
            let actions = Tensor::<1>::from_floats(ramp.as_slice(), &device).reshape([16, 4, 2]);
            let cond = Tensor::<2>::ones([16, 4], &device);
            let mut losses = Vec::new();
            for _ in 0..250 {
                let loss = model.compute_loss(
                    objective,
                    cond.clone(),
                    actions.clone(),
                    &schedule,
                    4,
                    &mut rng,
                );
                losses.push(loss.clone().into_scalar::<f32>());
                let g = GradientsParams::from_grads(loss.backward(), &model);
                model = opt.step(3e-3, model, g);
            }
            let first: f32 = losses[..20].iter().sum::<f32>() / 20.0;
            let last: f32 = losses[losses.len() - 20..].iter().sum::<f32>() / 20.0;
            assert!(
                last.is_finite() && last < 0.5 * first,
                "{objective:?}: loss {first} -> {last}"
            );
            // Its prediction lands nearer the ramp than noise does (MSE to the ramp of a
            // standard normal draw is 1 + mean(ramp²) ≈ 1.4).
            let pred = model.predict_action(objective, cond.clone(), &schedule);
            let mse = (pred - actions.clone())
                .powi_scalar(2)
                .mean()
                .into_scalar::<f32>();
            assert!(mse < 0.5, "{objective:?}: predicted chunk MSE {mse}");
        }
    }

    #[test]
    fn a_seeded_sample_ignores_the_device_generator_and_follows_its_own() {
        // It draws on the device generator: held, so that tests seeding it stay exact.
        let _rng = crate::device::rng_lock();
        let device = Device::flex();
        let model = head(&device, 3);
        let cond = Tensor::<2>::ones([2, 3], &device);
        let sample = |seed: u64, ddpm: bool| -> Vec<f32> {
            // Draws on the device in between, as another worker thread would.
            let _ = Tensor::<2>::random([7, 7], Distribution::Normal(0.0, 1.0), &device);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let out = if ddpm {
                let s = DdpmScheduler::new(NoiseSchedule::diffusion_policy(), 10);
                model.conditional_sample_seeded(cond.clone(), &s, &mut rng)
            } else {
                let s = DdimScheduler::new(NoiseSchedule::diffusion_policy(), 8);
                model.conditional_sample_seeded(cond.clone(), &s, &mut rng)
            };
            out.into_data().try_to_vec::<f32>().unwrap()
        };
        for ddpm in [false, true] {
            let (a, b, c) = (sample(3, ddpm), sample(3, ddpm), sample(4, ddpm));
            assert_eq!(a.len(), 2 * 4 * 2);
            assert_eq!(a, b, "ddpm {ddpm}: the same seed gave another chunk");
            let diff = a
                .iter()
                .zip(&c)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0, f32::max);
            assert!(diff > 1e-3, "ddpm {ddpm}: another seed gave the same chunk");
        }
        // The host draws are standard normal.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let v = host_normal([10, 100, 10], &mut rng, &device)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let n = v.len() as f32;
        let mean = v.iter().sum::<f32>() / n;
        let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / n;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "mean {mean}, var {var}"
        );
    }

    #[test]
    fn an_untrained_head_samples_the_shape_it_is_asked_for() {
        let device = Device::flex();
        let model = head(&device, 3);
        let cond = Tensor::<2>::zeros([5, 3], &device);
        let schedule = DdimScheduler::new(NoiseSchedule::diffusion_policy(), 8);
        for objective in [
            Objective::Diffusion,
            Objective::Regression,
            Objective::FlowMatching,
            Objective::Imle,
        ] {
            let out = model.predict_action(objective, cond.clone(), &schedule);
            assert_eq!(out.dims(), [5, 4, 2], "{objective:?}");
            let v = out.into_data().try_to_vec::<f32>().unwrap();
            assert!(v.iter().all(|x| x.is_finite()), "{objective:?}");
        }
    }
}
