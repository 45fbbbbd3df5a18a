//! The downstream policy: Diffusion Policy over the observation encoder (the authors'
//! `train_focus_policy.yaml`: horizon 16, two observation frames, eight executed actions,
//! DDPM with 100 training steps, ε-prediction). Loss, sampling and action prediction are kept
//! apart as in DP's `diffusion_unet_hybrid_image_policy.py`: [`DiffusionPolicy::compute_loss`]
//! trains, the head's `conditional_sample` samples, [`DiffusionPolicy::predict_action`] cuts
//! the executed chunk out of the sampled horizon.

use burn::prelude::*;
use rand::Rng;
use seeker_model::diffusion_head::{DiffusionHead, DiffusionHeadConfig, Objective};
use seeker_model::error;
use seeker_model::scheduler::Scheduler;

use crate::encoder::{ObsEncoder, ObsEncoderConfig, Observation};

#[derive(Config, Debug)]
pub struct DiffusionPolicyConfig {
    pub encoder: ObsEncoderConfig,
    pub action_dim: usize,
    #[config(default = 16)]
    pub horizon: usize,
    #[config(default = 8)]
    pub n_action_steps: usize,
    /// The U-Net's widths (the authors' GPU default; the CPU configs use smaller ones).
    #[config(default = "vec![512, 1024, 2048]")]
    pub down_dims: Vec<usize>,
}

#[derive(Module, Debug)]
pub struct DiffusionPolicy {
    pub encoder: ObsEncoder,
    pub head: DiffusionHead,
    n_obs: usize,
    n_action_steps: usize,
}

impl DiffusionPolicyConfig {
    /// Errors on shapes that cannot work together.
    pub fn validate(&self) -> std::result::Result<(), String> {
        self.head()
            .check_chunk(self.encoder.n_obs, self.n_action_steps)
    }

    /// The diffusion head over the encoder's condition.
    fn head(&self) -> DiffusionHeadConfig {
        DiffusionHeadConfig::new(self.action_dim, self.encoder.cond_dim())
            .with_horizon(self.horizon)
            .with_down_dims(self.down_dims.clone())
    }

    /// A new policy; parameters drawn from the device generator in declaration order.
    pub fn init(&self, device: &Device) -> DiffusionPolicy {
        seeker_model::optim::materialise(DiffusionPolicy {
            encoder: self.encoder.init(device),
            head: self.head().init(device),
            n_obs: self.encoder.n_obs,
            n_action_steps: self.n_action_steps,
        })
    }
}

impl DiffusionPolicy {
    pub fn n_obs(&self) -> usize {
        self.n_obs
    }

    pub fn n_action_steps(&self) -> usize {
        self.n_action_steps
    }

    /// DDPM ε-prediction loss of a batch: observation, actions `[B, horizon, A]` normalised
    /// → `[1]`. Timesteps from `rng`, noise from the device generator.
    pub fn compute_loss<R: Rng>(
        &self,
        obs: Observation,
        actions: Tensor<3>,
        scheduler: &dyn Scheduler,
        rng: &mut R,
    ) -> error::Result<Tensor<1>> {
        let cond = self.encoder.forward(obs)?;
        Ok(self
            .head
            .compute_loss(Objective::Diffusion, cond, actions, scheduler, 0, rng))
    }

    /// The actions to execute: observation → `[B, n_action_steps, A]` normalised, the sampled
    /// horizon from the last observation frame on (DP: `start = n_obs − 1`). The sampler's
    /// noise comes from `rng` (so a seeded episode acts the same on any worker).
    pub fn predict_action<R: Rng + ?Sized>(
        &self,
        obs: Observation,
        scheduler: &dyn Scheduler,
        rng: &mut R,
    ) -> error::Result<Tensor<3>> {
        let cond = self.encoder.forward(obs)?;
        let chunk = self.head.conditional_sample_seeded(cond, scheduler, rng);
        Ok(chunk.narrow(1, self.n_obs - 1, self.n_action_steps))
    }
}
