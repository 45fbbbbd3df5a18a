//! The policy's training loop: DDPM ε-prediction (100 steps) through the observation encoder
//! and the U-Net, DP's AdamW, cosine schedule and EMA (`seeker_model::optim`), checkpoints in
//! a run folder. The backbone is frozen and never runs here: every token comes from a cache.

use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use seeker_model::error::{Result, SeekerError};
use seeker_model::optim::{adamw, apply, ema_update};
use seeker_model::run::RunDir;
use seeker_model::scheduler::{DdpmScheduler, NoiseSchedule};

use crate::checkpoint::{self, PolicyCheckpoint, PolicyMeta, TrainState};
use crate::config::PolicyConfig;
use crate::policy::DiffusionPolicy;
use crate::samples::{PolicySet, STATE_KEYS};

/// Step `step`'s randomness: the device's seed (the diffusion noise drawn on the device) and
/// the host generator (timesteps), both from the run's seed, so a resumed run draws the same.
pub(crate) fn step_rng(device: &Device, seed: u64, step: usize) -> ChaCha8Rng {
    device.seed(seed.wrapping_add(1 + step as u64).wrapping_mul(0x9E37_79B9));
    ChaCha8Rng::seed_from_u64(seed ^ (step as u64).wrapping_mul(0xA24B_AED4_963E_E407))
}

/// The loss `[1]` of step `step` read back and refused when it is not finite, on the steps
/// that log (`read`); NaN without a read-back on the others, so a GPU step never waits for
/// the host.
pub(crate) fn read_loss(loss: &Tensor<1>, step: usize, read: bool) -> Result<f32> {
    if !read {
        return Ok(f32::NAN);
    }
    let value = loss.clone().into_scalar::<f32>();
    if !value.is_finite() {
        return Err(SeekerError::Invalid(format!(
            "loss is {value} at step {step}; lower optim.lr"
        )));
    }
    Ok(value)
}

/// One descent on `loss` (`[1]`): the optimizer step on `model` and the EMA blend with
/// `decay`.
pub(crate) fn descend<M: burn::module::Module>(
    loss: Tensor<1>,
    lr: f64,
    decay: f64,
    optim: &mut ModuleOptimizer,
    model: &mut M,
    ema: &mut M,
) {
    let mut grads = loss.backward();
    *model = apply(optim, lr, model.clone(), &mut grads);
    *ema = ema_update(ema.clone(), model, decay);
}

/// One logged step.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct PolicyStepLog {
    pub step: usize,
    pub loss: f32,
    pub lr: f64,
    pub overlay_p: f32,
    pub steps_per_s: f64,
    pub elapsed_s: f64,
}

pub struct PolicyTrainer {
    pub cfg: PolicyConfig,
    pub data: PolicySet,
    pub meta: PolicyMeta,
    model: DiffusionPolicy,
    ema: DiffusionPolicy,
    optim: ModuleOptimizer,
    scheduler: DdpmScheduler,
    device: Device,
    pub step: usize,
}

impl PolicyTrainer {
    /// A new run, or (with `resume`) the run in `cfg.run_dir` from its latest checkpoint.
    pub fn new(cfg: PolicyConfig, resume: bool) -> Result<Self> {
        let device = seeker_model::device::training();
        let ckpt = match RunDir::new(&cfg.run_dir).start(resume)? {
            Some(dir) => Some(PolicyCheckpoint::open(&dir.dir)?),
            None => None,
        };
        if let Some(c) = &ckpt {
            seeker_model::run::check_resume(&c.config, &cfg, &c.dir, |s, g| {
                s.schedule.steps = g.schedule.steps
            })?;
        }
        let data = PolicySet::load(&cfg, ckpt.as_ref().map(|c| c.normalizers.clone()))?;
        let a = &data.agentview;
        let policy_cfg = cfg.policy_config(a.dim, a.grid, data.state_dim, data.action_dim);
        device.seed(cfg.schedule.seed);
        let mut model = policy_cfg.init(&device);
        let mut ema = model.clone();
        let (optim, step) = match &ckpt {
            Some(c) => {
                if c.meta.agentview != data.agentview || c.meta.eye_in_hand != data.eye_in_hand {
                    return Err(SeekerError::file(
                        c.dir.join("meta.json"),
                        "was trained on other views than the config's caches give",
                    ));
                }
                (c.load_state(&mut model, &mut ema)?, c.meta.step)
            }
            None => (adamw(&cfg.optim), 0),
        };
        let meta = PolicyMeta {
            format: checkpoint::FORMAT,
            step,
            row: cfg.row.clone(),
            agentview: data.agentview.clone(),
            eye_in_hand: data.eye_in_hand.clone(),
            env_names: data.env_names.clone(),
            state_keys: STATE_KEYS.iter().map(|s| s.to_string()).collect(),
            state_dim: data.state_dim,
            action_dim: data.action_dim,
        };
        Ok(PolicyTrainer {
            cfg,
            data,
            meta,
            model,
            ema,
            optim,
            scheduler: DdpmScheduler::new(NoiseSchedule::diffusion_policy(), 100),
            device,
            step,
        })
    }

    pub fn parameters(&self) -> usize {
        self.model.num_params()
    }

    /// One optimizer step, its loss read back.
    pub fn step(&mut self) -> Result<PolicyStepLog> {
        self.step_reading(true)
    }

    /// One optimizer step; the loss is read back (and checked) only with `read`.
    pub fn step_reading(&mut self, read: bool) -> Result<PolicyStepLog> {
        let step = self.step;
        let cfg = &self.cfg;
        let lr = cfg.optim.lr_at(step, cfg.schedule.steps);
        let overlay_p = cfg.schedule.overlay_at(step);
        let mut rng = step_rng(&self.device, cfg.schedule.seed, step);
        let batch = self
            .data
            .batch(step, cfg.optim.batch_size, overlay_p, true, &self.device)?;
        let loss = self
            .model
            .compute_loss(batch.obs, batch.actions, &self.scheduler, &mut rng)?;
        let decay = cfg.optim.ema_decay_after(step);
        let value = read_loss(&loss, step, read)?;
        descend(
            loss,
            lr,
            decay,
            &mut self.optim,
            &mut self.model,
            &mut self.ema,
        );
        self.step += 1;
        Ok(PolicyStepLog {
            step,
            loss: value,
            lr,
            overlay_p,
            ..PolicyStepLog::default()
        })
    }

    /// Writes a checkpoint of the current step.
    pub fn save(&mut self) -> Result<std::path::PathBuf> {
        self.meta.step = self.step;
        checkpoint::write(
            &RunDir::new(&self.cfg.run_dir),
            &self.meta,
            &self.cfg,
            &self.data.normalizers,
            &TrainState {
                model: &self.model,
                ema: &self.ema,
                optim: &self.optim,
            },
        )
    }

    /// The EMA policy.
    pub fn ema(&self) -> &DiffusionPolicy {
        &self.ema
    }
}
