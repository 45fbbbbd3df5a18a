//! One Seeker with its action head, trained only through the action loss (paper §3,
//! "Action-supervised ROI interface").
//!
//! The readout runs on each of the `n_obs` observation frames; the head's condition is
//! `[C̃_{t−1}, C̃_t, s_{t−1}, s_t, φ(task)]` (Diffusion Policy's global conditioning over
//! two observation steps, plus the down-projected task embedding), followed by a frozen
//! first-view Seeker's `[C̃¹_{t−1}, C̃¹_t]` when this one learns a second view (§4). The head is DP's
//! conditional U-Net trained with the DDPM ε-prediction loss; it exists only to train the
//! readout and is dropped after training.
//!
//! With `condition = authors` (their `seeker_training_encoder.py`), the same parts, with the
//! head's own proprioception (eef position, 6-D rotation, fingers, embodiment one-hot) in
//! place of the readout's state, go through one linear map to 128 dimensions.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use rand::Rng;

use serde::{Deserialize, Serialize};

use crate::diffusion_head::{DiffusionHead, DiffusionHeadConfig, Objective};
use crate::error;
use crate::readout::{Readout, ReadoutConfig, ReadoutOutput};
use crate::scheduler::Scheduler;

/// How the head's global condition is formed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ConditionKind {
    /// The parts concatenated (Diffusion Policy's global conditioning).
    Paper,
    /// The parts through one linear map to `cond_width` (the authors' code: 128).
    Authors,
}

/// A whole Seeker (readout + action head); defaults are the paper's / DP's.
#[derive(Config, Debug)]
pub struct SeekerConfig {
    pub readout: ReadoutConfig,
    /// Action dimension (7 for OSC_POSE deltas + gripper).
    pub action_dim: usize,
    #[config(default = 16)]
    pub horizon: usize,
    #[config(default = 2)]
    pub n_obs: usize,
    /// Width the task embedding is projected to for the head.
    #[config(default = 64)]
    pub task_proj_dim: usize,
    #[config(default = "vec![256, 512, 1024]")]
    pub down_dims: Vec<usize>,
    /// Width of a frozen first-view Seeker's context given to the head per observation frame
    /// (sequential multi-view training, §4); 0 for a single-view Seeker.
    #[config(default = 0)]
    pub first_view_dim: usize,
    /// Width of the head's own proprioception per frame (`Batch::head_state`); 0: the head
    /// reads the readout's state.
    #[config(default = 0)]
    pub head_state_dim: usize,
    #[config(default = "ConditionKind::Paper")]
    pub condition: ConditionKind,
    /// Width of the condition after the linear map of `condition = authors`.
    #[config(default = 128)]
    pub cond_width: usize,
    /// Width of the U-Net's diffusion-step embedding.
    #[config(default = 256)]
    pub step_embed_dim: usize,
}

#[derive(Module, Debug)]
pub struct Seeker {
    pub readout: Readout,
    task_proj: Linear,
    /// The linear map of `condition = authors`.
    cond_proj: Option<Linear>,
    pub head: DiffusionHead,
    n_obs: usize,
}

/// One training batch.
#[derive(Debug, Clone)]
pub struct Batch {
    /// `[B, n_obs, Np, D_in]`
    pub tokens: Tensor<4>,
    /// `[B, task_dim]`
    pub task: Tensor<2>,
    /// `[B, n_obs, S]` Seeker's proprioception (eef translation, gripper).
    pub state: Tensor<3>,
    /// `[B, n_obs, S_h]`: the head's own proprioception, when it differs from the readout's
    /// (`condition = authors`); `None`: the head reads `state`.
    pub head_state: Option<Tensor<3>>,
    /// `[B, horizon, A]`, normalised to [-1, 1].
    pub actions: Tensor<3>,
    /// `[B, n_obs, D₁]`: the frozen first-view Seeker's contexts (sequential multi-view);
    /// `None` for a single-view Seeker.
    pub first_view: Option<Tensor<3>>,
}

impl Batch {
    /// Rows `range` of every part, moved to `device` (one shard of data-parallel training).
    pub fn shard(&self, range: std::ops::Range<usize>, device: &Device) -> Batch {
        let r = range;
        Batch {
            tokens: self.tokens.clone().slice(r.clone()).to_device(device),
            task: self.task.clone().slice(r.clone()).to_device(device),
            state: self.state.clone().slice(r.clone()).to_device(device),
            head_state: self
                .head_state
                .as_ref()
                .map(|t| t.clone().slice(r.clone()).to_device(device)),
            actions: self.actions.clone().slice(r.clone()).to_device(device),
            first_view: self
                .first_view
                .as_ref()
                .map(|t| t.clone().slice(r.clone()).to_device(device)),
        }
    }
}

impl SeekerConfig {
    /// Width of the parts of the head's condition: per observation frame the context, the
    /// state and the first view's context, plus the projected task.
    pub fn parts_dim(&self) -> usize {
        let state = if self.head_state_dim > 0 {
            self.head_state_dim
        } else {
            self.readout.state_dim
        };
        self.n_obs * (self.readout.context_dim() + state + self.first_view_dim) + self.task_proj_dim
    }

    /// Width of the condition the U-Net reads.
    pub fn cond_dim(&self) -> usize {
        match self.condition {
            ConditionKind::Paper => self.parts_dim(),
            ConditionKind::Authors => self.cond_width,
        }
    }

    /// A new Seeker; its parameters are drawn from the device generator in declaration order.
    pub fn init(&self, device: &Device) -> Seeker {
        crate::optim::materialise(Seeker {
            readout: self.readout.init(device),
            task_proj: LinearConfig::new(self.readout.task_dim, self.task_proj_dim).init(device),
            cond_proj: (self.condition == ConditionKind::Authors)
                .then(|| LinearConfig::new(self.parts_dim(), self.cond_width).init(device)),
            head: DiffusionHeadConfig::new(self.action_dim, self.cond_dim())
                .with_horizon(self.horizon)
                .with_down_dims(self.down_dims.clone())
                .with_step_embed_dim(self.step_embed_dim)
                .init(device),
            n_obs: self.n_obs,
        })
    }
}

impl Seeker {
    /// Readout over every observation frame. tokens `[B, n_obs, Np, D_in]`, task `[B, E]`,
    /// state `[B, n_obs, S]`, head_state (optional `[B, n_obs, S_h]`, the head's own
    /// proprioception), key_mask (optional `[B·n_obs, Np]`: the fine branch's token set),
    /// first_view (optional `[B, n_obs, D₁]`) → (outputs for frames flattened
    /// `[B·n_obs, …]`, the head's condition `[B, cond]`).
    pub fn observe(
        &self,
        tokens: Tensor<4>,
        task: Tensor<2>,
        state: Tensor<3>,
        head_state: Option<Tensor<3>>,
        first_view: Option<Tensor<3>>,
        key_mask: Option<Tensor<2>>,
    ) -> error::Result<(ReadoutOutput, Tensor<2>)> {
        let [b, to, np, din] = tokens.dims();
        let s = state.dims()[2];
        let e = task.dims()[1];
        let task_rep = task
            .clone()
            .reshape([b, 1, e])
            .repeat_dim(1, to)
            .reshape([b * to, e]);
        let out = self.readout.forward(
            tokens.reshape([b * to, np, din]),
            task_rep,
            state.clone().reshape([b * to, s]),
            key_mask,
        )?;
        let d = out.context.dims()[1];
        let head_state = head_state.unwrap_or(state);
        let sh = head_state.dims()[2];
        let mut parts = vec![
            out.context.clone().reshape([b, to * d]),
            head_state.reshape([b, to * sh]),
            self.task_proj.forward(task),
        ];
        if let Some(c) = first_view {
            let [_, _, d1] = c.dims();
            parts.push(c.reshape([b, to * d1]));
        }
        let cond = Tensor::cat(parts, 1);
        let cond = match &self.cond_proj {
            Some(proj) => proj.forward(cond),
            None => cond,
        };
        Ok((out, cond))
    }

    /// The configured objective's loss on a batch, with timesteps drawn from `rng` and noise
    /// from the device generator; `key_mask` as in [`Seeker::observe`].
    /// Returns (loss `[1]`, readout outputs).
    pub fn loss<R: Rng>(
        &self,
        objective: Objective,
        batch: &Batch,
        key_mask: Option<Tensor<2>>,
        scheduler: &dyn Scheduler,
        imle_samples: usize,
        rng: &mut R,
    ) -> error::Result<(Tensor<1>, ReadoutOutput)> {
        let (out, cond) = self.observe(
            batch.tokens.clone(),
            batch.task.clone(),
            batch.state.clone(),
            batch.head_state.clone(),
            batch.first_view.clone(),
            key_mask,
        )?;
        let loss = self.head.compute_loss(
            objective,
            cond,
            batch.actions.clone(),
            scheduler,
            imle_samples,
            rng,
        );
        Ok((loss, out))
    }

    /// An action chunk for observations (arguments as in [`Seeker::observe`]) →
    /// `[B, horizon, A]`, normalised. Sampled on the device with `scheduler`.
    #[allow(clippy::too_many_arguments)]
    pub fn predict_action(
        &self,
        objective: Objective,
        tokens: Tensor<4>,
        task: Tensor<2>,
        state: Tensor<3>,
        head_state: Option<Tensor<3>>,
        first_view: Option<Tensor<3>>,
        scheduler: &dyn Scheduler,
    ) -> error::Result<Tensor<3>> {
        let (_, cond) = self.observe(tokens, task, state, head_state, first_view, None)?;
        Ok(self.head.predict_action(objective, cond, scheduler))
    }

    pub fn n_obs(&self) -> usize {
        self.n_obs
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scheduler::{DdpmScheduler, NoiseSchedule};
    use burn::optim::{AdamWConfig, GradientsParams};
    use rand::SeedableRng;

    /// Every parameter of a fresh Seeker, under either composer, gets a gradient from the
    /// action loss: none is left detached (the zero-initialised FiLM layers once were). The one
    /// exception is the key bias, which the fast readout drops on purpose: it shifts every
    /// token's score alike, which softmax and entmax ignore (`Readout::forward`).
    #[test]
    fn every_parameter_is_trained() {
        use burn::module::ModuleVisitor;
        /// Gradients, the path walked so far, the parameters without a gradient, the count.
        struct Untrained<'a>(&'a burn::tensor::Gradients, Vec<String>, Vec<String>, usize);
        impl ModuleVisitor for Untrained<'_> {
            fn enter_module(&mut self, name: &str, _: &str) {
                self.1.push(name.to_string());
            }
            fn exit_module(&mut self, _: &str, _: &str) {
                self.1.pop();
            }
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                self.3 += 1;
                if param.val().grad(self.0).is_none() {
                    self.2.push(self.1.join("."));
                }
            }
        }
        let _rng = crate::device::rng_lock();
        let device = Device::flex().autodiff();
        device.seed(3);
        for composer in [
            crate::readout::ComposerKind::Paper,
            crate::readout::ComposerKind::Authors,
        ] {
            let readout = ReadoutConfig::new(4, 2, 2, 3, 4)
                .with_film_hidden(8)
                .with_dim(16)
                .with_heads(4)
                .with_composer(composer);
            let cfg = SeekerConfig::new(readout, 2)
                .with_horizon(4)
                .with_down_dims(vec![16, 32])
                .with_task_proj_dim(4);
            let model = cfg.init(&device);
            let batch = Batch {
                tokens: Tensor::<4>::random(
                    [3, 2, 4, 4],
                    burn::tensor::Distribution::Default,
                    &device,
                ),
                task: Tensor::<2>::ones([3, 4], &device),
                state: Tensor::<3>::random([3, 2, 3], burn::tensor::Distribution::Default, &device),
                head_state: None,
                actions: Tensor::<3>::random(
                    [3, 4, 2],
                    burn::tensor::Distribution::Default,
                    &device,
                ),
                first_view: None,
            };
            let scheduler = DdpmScheduler::new(NoiseSchedule::diffusion_policy(), 100);
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
            let (loss, _) = model
                .loss(Objective::Diffusion, &batch, None, &scheduler, 1, &mut rng)
                .unwrap();
            let grads = loss.backward();
            let mut v = Untrained(&grads, Vec::new(), Vec::new(), 0);
            model.visit(&mut v);
            assert!(v.3 > 20, "{composer:?}: {} parameters visited", v.3);
            assert_eq!(
                v.2,
                ["readout.key.bias"],
                "{composer:?}: the parameters without a gradient"
            );
        }
    }

    #[test]
    fn the_first_views_context_reaches_the_head() {
        // The action is ±0.8 by the sign of the first view's context alone (tokens, state and
        // task are the same for every sample): only a head that sees that context can fit it.
        // The U-Net sits at the action variance for a while before it uses a condition (150
        // steps were enough for one initialisation and not for another), hence 400 steps.
        let _rng = crate::device::rng_lock();
        let device = Device::flex().autodiff();
        device.seed(5);
        let readout = ReadoutConfig::new(4, 2, 2, 3, 4)
            .with_film_hidden(8)
            .with_dim(16)
            .with_heads(4);
        let scheduler = DdpmScheduler::new(NoiseSchedule::diffusion_policy(), 100);
        let signs: Vec<f32> = (0..16)
            .map(|i| if i % 3 == 0 { 1.0 } else { -1.0 })
            .collect();
        let first: Vec<f32> = signs.iter().flat_map(|&s| [s; 2 * 5]).collect();
        let act: Vec<f32> = signs.iter().flat_map(|&s| [0.8 * s; 4 * 2]).collect();
        let mut fitted = Vec::new();
        for dim in [5, 0] {
            let cfg = SeekerConfig::new(readout.clone(), 2)
                .with_horizon(4)
                .with_down_dims(vec![16, 32])
                .with_task_proj_dim(4)
                .with_first_view_dim(dim);
            let mut model = cfg.init(&device);
            let mut opt = AdamWConfig::new().init();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
            let batch = Batch {
                tokens: Tensor::<4>::zeros([16, 2, 4, 4], &device),
                task: Tensor::<2>::ones([16, 4], &device),
                state: Tensor::<3>::zeros([16, 2, 3], &device),
                head_state: None,
                actions: Tensor::<1>::from_floats(act.as_slice(), &device).reshape([16, 4, 2]),
                first_view: (dim > 0).then(|| {
                    Tensor::<1>::from_floats(first.as_slice(), &device).reshape([16, 2, 5])
                }),
            };
            let mut last = f32::NAN;
            for _ in 0..400 {
                let (loss, _) = model
                    .loss(Objective::Regression, &batch, None, &scheduler, 1, &mut rng)
                    .unwrap();
                last = loss.clone().into_scalar::<f32>();
                let g = GradientsParams::from_grads(loss.backward(), &model);
                model = opt.step(3e-3, model, g);
            }
            fitted.push(last);
        }
        // Without the context the best constant leaves the actions' variance, 0.64 − 0.2² = 0.6.
        assert!(fitted[0] < 0.05, "with the first view: loss {}", fitted[0]);
        assert!(fitted[1] > 0.3, "without it: loss {}", fitted[1]);
    }

    #[test]
    fn the_condition_is_context_state_task_then_first_view() {
        let device = Device::flex();
        let readout = ReadoutConfig::new(4, 2, 2, 3, 4)
            .with_film_hidden(8)
            .with_dim(16)
            .with_heads(4);
        let cfg = SeekerConfig::new(readout, 2)
            .with_horizon(4)
            .with_down_dims(vec![16, 32])
            .with_task_proj_dim(4)
            .with_first_view_dim(5);
        assert_eq!(cfg.cond_dim(), 2 * (16 + 3 + 5) + 4);
        let model = cfg.init(&device);
        let first = Tensor::<3>::ones([3, 2, 5], &device) * 7.0;
        let state = Tensor::<3>::ones([3, 2, 3], &device) * 0.5;
        let (out, cond) = model
            .observe(
                Tensor::<4>::zeros([3, 2, 4, 4], &device),
                Tensor::<2>::ones([3, 4], &device),
                state,
                None,
                Some(first),
                None,
            )
            .unwrap();
        assert_eq!(cond.dims(), [3, cfg.cond_dim()]);
        assert_eq!(out.context.dims(), [6, 16]);
        let c = cond.into_data().try_to_vec::<f32>().unwrap();
        let row = &c[..cfg.cond_dim()];
        assert!(
            row[32..38].iter().all(|&v| v == 0.5),
            "state after the contexts"
        );
        assert!(row[42..52].iter().all(|&v| v == 7.0), "first view last");
        let acts = model
            .predict_action(
                Objective::Diffusion,
                Tensor::<4>::zeros([3, 2, 4, 4], &device),
                Tensor::<2>::ones([3, 4], &device),
                Tensor::<3>::zeros([3, 2, 3], &device),
                None,
                Some(Tensor::<3>::zeros([3, 2, 5], &device)),
                &DdpmScheduler::new(NoiseSchedule::diffusion_policy(), 100),
            )
            .unwrap();
        assert_eq!(acts.dims(), [3, 4, 2]);
    }
}
