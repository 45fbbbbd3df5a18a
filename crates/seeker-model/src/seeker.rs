//! One Seeker with its action head, trained only through the action loss (paper §3,
//! "Action-supervised ROI interface").
//!
//! The readout runs on each of the `n_obs` observation frames; the head's condition is
//! `[C̃_{t−1}, C̃_t, s_{t−1}, s_t, φ(task)]` (Diffusion Policy's global conditioning over
//! two observation steps, plus the down-projected task embedding), followed by a frozen
//! first-view Seeker's `[C̃¹_{t−1}, C̃¹_t]` when this one learns a second view (§4). The head is DP's
//! conditional U-Net trained with the DDPM ε-prediction loss; it exists only to train the
//! readout and is dropped after training.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::Distribution;
use rand::Rng;

use crate::diffusion::DdpmSchedule;
use crate::readout::{Readout, ReadoutConfig, ReadoutOutput};
use crate::unet::{ConditionalUnet1d, UnetConfig};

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
    #[config(default = 100)]
    pub train_steps: usize,
    /// Width of a frozen first-view Seeker's context given to the head per observation frame
    /// (sequential multi-view training, §4); 0 for a single-view Seeker.
    #[config(default = 0)]
    pub first_view_dim: usize,
}

#[derive(Module, Debug)]
pub struct Seeker {
    pub readout: Readout,
    task_proj: Linear,
    head: ConditionalUnet1d,
    horizon: usize,
    n_obs: usize,
    action_dim: usize,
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
    /// `[B, horizon, A]`, normalised to [-1, 1].
    pub actions: Tensor<3>,
    /// `[B, n_obs, D₁]`: the frozen first-view Seeker's contexts (sequential multi-view);
    /// `None` for a single-view Seeker.
    pub first_view: Option<Tensor<3>>,
}

/// burn initialises parameters lazily, on first use, from the device generator: the values a
/// seed gives would then depend on the order in which a forward pass touches them. This
/// visitor touches every parameter once, in declaration order, right after `init`.
struct Materialise;

impl burn::module::ModuleVisitor for Materialise {
    fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
        let _ = param.val();
    }
}

impl SeekerConfig {
    /// A new Seeker; its parameters are drawn from the device generator in declaration order.
    pub fn init(&self, device: &Device) -> Seeker {
        let seeker = self.build(device);
        seeker.visit(&mut Materialise);
        seeker
    }

    fn build(&self, device: &Device) -> Seeker {
        let d = self.readout.dim;
        let cond_dim =
            self.n_obs * (d + self.readout.state_dim + self.first_view_dim) + self.task_proj_dim;
        Seeker {
            readout: self.readout.init(device),
            task_proj: LinearConfig::new(self.readout.task_dim, self.task_proj_dim).init(device),
            head: UnetConfig::new(self.action_dim, cond_dim)
                .with_down_dims(self.down_dims.clone())
                .init(device),
            horizon: self.horizon,
            n_obs: self.n_obs,
            action_dim: self.action_dim,
        }
    }
}

impl Seeker {
    /// Readout over every observation frame. tokens `[B, n_obs, Np, D_in]`, task `[B, E]`,
    /// state `[B, n_obs, S]`, key_mask (optional `[B·n_obs, Np]`: the fine branch's token
    /// set) → (outputs for frames flattened `[B·n_obs, …]`, condition `[B, cond]`).
    pub fn observe(
        &self,
        tokens: Tensor<4>,
        task: Tensor<2>,
        state: Tensor<3>,
        key_mask: Option<Tensor<2>>,
    ) -> (ReadoutOutput, Tensor<2>) {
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
        );
        let d = out.context.dims()[1];
        let cond = Tensor::cat(
            vec![
                out.context.clone().reshape([b, to * d]),
                state.reshape([b, to * s]),
                self.task_proj.forward(task),
            ],
            1,
        );
        (out, cond)
    }

    /// [`Seeker::observe`] on a training batch; the first view's contexts, when given, are
    /// appended to the condition → `[B, cond + n_obs·D₁]`.
    fn observe_batch(
        &self,
        batch: &Batch,
        key_mask: Option<Tensor<2>>,
    ) -> (ReadoutOutput, Tensor<2>) {
        let (out, cond) = self.observe(
            batch.tokens.clone(),
            batch.task.clone(),
            batch.state.clone(),
            key_mask,
        );
        match &batch.first_view {
            Some(c) => {
                let [b, to, d1] = c.dims();
                (
                    out,
                    Tensor::cat(vec![cond, c.clone().reshape([b, to * d1])], 1),
                )
            }
            None => (out, cond),
        }
    }

    /// DDPM ε-prediction loss (mean squared error) on a batch, with timesteps drawn from
    /// `rng` and noise from the device generator; `key_mask` as in [`Seeker::observe`].
    /// Returns (loss `[1]`, readout outputs).
    pub fn diffusion_loss<R: Rng>(
        &self,
        batch: &Batch,
        key_mask: Option<Tensor<2>>,
        schedule: &DdpmSchedule,
        rng: &mut R,
    ) -> (Tensor<1>, ReadoutOutput) {
        let (out, cond) = self.observe_batch(batch, key_mask);
        let [b, t, a] = batch.actions.dims();
        let device = batch.actions.device();
        let steps: Vec<usize> = (0..b)
            .map(|_| rng.random_range(0..schedule.train_steps()))
            .collect();
        let (ca, cb): (Vec<f32>, Vec<f32>) = steps
            .iter()
            .map(|&k| {
                let (x, y) = schedule.add_noise_coeffs(k);
                (x as f32, y as f32)
            })
            .unzip();
        let ca = Tensor::<1>::from_floats(ca.as_slice(), &device).reshape([b, 1, 1]);
        let cb = Tensor::<1>::from_floats(cb.as_slice(), &device).reshape([b, 1, 1]);
        let noise = Tensor::<3>::random([b, t, a], Distribution::Normal(0.0, 1.0), &device);
        let noisy = batch.actions.clone() * ca + noise.clone() * cb;
        let timesteps: Vec<f32> = steps.iter().map(|&k| k as f32).collect();
        let pred = self.head.forward(noisy, &timesteps, cond);
        let loss = (pred - noise).powi_scalar(2).mean();
        (loss, out)
    }

    /// Direct regression (the BC ablation of paper §6): the same U-Net maps a zero chunk at
    /// timestep 0 and the condition to the actions; mean squared error.
    pub fn regression_loss(
        &self,
        batch: &Batch,
        key_mask: Option<Tensor<2>>,
    ) -> (Tensor<1>, ReadoutOutput) {
        let (out, cond) = self.observe_batch(batch, key_mask);
        let [b, _, _] = batch.actions.dims();
        let pred = self
            .head
            .forward(batch.actions.zeros_like(), &vec![0.0; b], cond);
        ((pred - batch.actions.clone()).powi_scalar(2).mean(), out)
    }

    /// Rectified-flow matching (paper §6 ablation): `x_t = (1 − t)·z + t·a` with `t ~ U(0, 1)`,
    /// the U-Net (timestep input `100·t`) predicts the velocity `a − z`; mean squared error.
    pub fn flow_matching_loss<R: Rng>(
        &self,
        batch: &Batch,
        key_mask: Option<Tensor<2>>,
        rng: &mut R,
    ) -> (Tensor<1>, ReadoutOutput) {
        let (out, cond) = self.observe_batch(batch, key_mask);
        let [b, t, a] = batch.actions.dims();
        let device = batch.actions.device();
        let ts: Vec<f32> = (0..b).map(|_| rng.random_range(0.0f32..1.0)).collect();
        let tt = Tensor::<1>::from_floats(ts.as_slice(), &device).reshape([b, 1, 1]);
        let z = Tensor::<3>::random([b, t, a], Distribution::Normal(0.0, 1.0), &device);
        let x = z.clone() * (tt.clone().neg() + 1.0) + batch.actions.clone() * tt;
        let steps: Vec<f32> = ts.iter().map(|v| v * 100.0).collect();
        let pred = self.head.forward(x, &steps, cond);
        let loss = (pred - (batch.actions.clone() - z)).powi_scalar(2).mean();
        (loss, out)
    }

    /// IMLE (paper §6 ablation): `m` one-step samples per example from noise; the loss is the
    /// mean squared error of the nearest one to the data.
    pub fn imle_loss(
        &self,
        batch: &Batch,
        key_mask: Option<Tensor<2>>,
        m: usize,
    ) -> (Tensor<1>, ReadoutOutput) {
        let (out, cond) = self.observe_batch(batch, key_mask);
        let [b, t, a] = batch.actions.dims();
        let c = cond.dims()[1];
        let device = batch.actions.device();
        let z = Tensor::<3>::random([b * m, t, a], Distribution::Normal(0.0, 1.0), &device);
        let cond_m = cond.reshape([b, 1, c]).repeat_dim(1, m).reshape([b * m, c]);
        let pred = self.head.forward(z, &vec![0.0; b * m], cond_m);
        let target = batch
            .actions
            .clone()
            .reshape([b, 1, t * a])
            .repeat_dim(1, m);
        let dist = (pred.reshape([b, m, t * a]) - target)
            .powi_scalar(2)
            .mean_dim(2)
            .reshape([b, m]);
        (dist.min_dim(1).mean(), out)
    }

    /// The configured objective's loss.
    pub fn loss<R: Rng>(
        &self,
        objective: crate::config::Objective,
        batch: &Batch,
        key_mask: Option<Tensor<2>>,
        schedule: &DdpmSchedule,
        imle_samples: usize,
        rng: &mut R,
    ) -> (Tensor<1>, ReadoutOutput) {
        use crate::config::Objective;
        match objective {
            Objective::Diffusion => self.diffusion_loss(batch, key_mask, schedule, rng),
            Objective::Regression => self.regression_loss(batch, key_mask),
            Objective::FlowMatching => self.flow_matching_loss(batch, key_mask, rng),
            Objective::Imle => self.imle_loss(batch, key_mask, imle_samples),
        }
    }

    /// Sample an action chunk by DDPM (all `train_steps` reverse steps). → `[B, horizon, A]`.
    pub fn sample_actions<R: Rng>(
        &self,
        tokens: Tensor<4>,
        task: Tensor<2>,
        state: Tensor<3>,
        schedule: &DdpmSchedule,
        rng: &mut R,
    ) -> Tensor<3> {
        let (_, cond) = self.observe(tokens, task, state, None);
        let b = cond.dims()[0];
        let device = cond.device();
        let n = schedule.train_steps();
        let mut x = Tensor::<3>::random(
            [b, self.horizon, self.action_dim],
            Distribution::Normal(0.0, 1.0),
            &device,
        );
        let len = b * self.horizon * self.action_dim;
        for k in schedule.inference_timesteps(n) {
            let eps = self
                .head
                .forward(x.clone(), &vec![k as f32; b], cond.clone());
            let eps_v: Vec<f32> = eps
                .into_data()
                .try_to_vec::<f32>()
                .unwrap_or_else(|_| vec![0.0; len]);
            let x_v: Vec<f32> = x
                .into_data()
                .try_to_vec::<f32>()
                .unwrap_or_else(|_| vec![0.0; len]);
            let (mean, std) = schedule.step(&eps_v, k, &x_v, n);
            let noise: Vec<f32> = (0..len)
                .map(|_| {
                    if std > 0.0 {
                        (std as f32) * rand_normal(rng)
                    } else {
                        0.0
                    }
                })
                .collect();
            let next: Vec<f32> = mean.iter().zip(&noise).map(|(m, z)| m + z).collect();
            x = Tensor::<1>::from_floats(next.as_slice(), &device).reshape([
                b,
                self.horizon,
                self.action_dim,
            ]);
        }
        x
    }

    pub fn n_obs(&self) -> usize {
        self.n_obs
    }
}

/// A standard normal draw (Box–Muller).
fn rand_normal<R: Rng>(rng: &mut R) -> f32 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::optim::{AdamWConfig, GradientsParams};
    use rand::SeedableRng;

    #[test]
    fn the_head_learns_actions_from_a_clean_condition() {
        // The condition holds the answer (a one-hot cell); the U-Net must map it to the
        // action chunk. It plateaus near the action variance for ~150 steps, then learns.
        let device = Device::flex().autodiff();
        device.seed(5);
        let readout = ReadoutConfig::new(8, 4, 4, 3, 6)
            .with_film_hidden(16)
            .with_dim(32)
            .with_heads(4);
        let cfg = SeekerConfig::new(readout, 2)
            .with_horizon(4)
            .with_down_dims(vec![32, 64])
            .with_task_proj_dim(8);
        let mut model = cfg.init(&device);
        let cond_dim = 2 * (32 + 3) + 8;
        let mut opt = AdamWConfig::new().init();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut last = f32::INFINITY;
        for _ in 0..300 {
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
            let pred = model.head.forward(act.zeros_like(), &[0.0; 32], cond);
            let loss = (pred - act).powi_scalar(2).mean();
            last = loss.clone().into_scalar::<f32>();
            let g = GradientsParams::from_grads(loss.backward(), &model);
            model = opt.step(1e-3, model, g);
        }
        assert!(last < 0.01, "regression loss {last} (action variance 0.56)");
    }
    #[test]
    fn flow_matching_and_imle_learn_a_fixed_chunk() {
        // The action chunk is the same for every sample (a ramp); both ablation objectives
        // must fit it from noise. IMLE's loss is the distance of its nearest sample, so it
        // falls towards 0; flow matching's towards the variance of the velocity given x_t.
        use crate::config::Objective;
        let device = Device::flex().autodiff();
        device.seed(9);
        let readout = ReadoutConfig::new(4, 2, 2, 3, 4)
            .with_film_hidden(8)
            .with_dim(16)
            .with_heads(4);
        let cfg = SeekerConfig::new(readout, 2)
            .with_horizon(4)
            .with_down_dims(vec![16, 32])
            .with_task_proj_dim(4);
        let schedule = DdpmSchedule::diffusion_policy();
        for objective in [Objective::FlowMatching, Objective::Imle] {
            let mut model = cfg.init(&device);
            let mut opt = AdamWConfig::new().init();
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
            let ramp: Vec<f32> = (0..16 * 8).map(|i| ((i % 8) as f32 / 4.0) - 0.9).collect();
            let batch = Batch {
                tokens: Tensor::<4>::zeros([16, 2, 4, 4], &device),
                task: Tensor::<2>::ones([16, 4], &device),
                state: Tensor::<3>::zeros([16, 2, 3], &device),
                actions: Tensor::<1>::from_floats(ramp.as_slice(), &device).reshape([16, 4, 2]),
                first_view: None,
            };
            let mut losses = Vec::new();
            for _ in 0..250 {
                let (loss, _) = model.loss(objective, &batch, None, &schedule, 4, &mut rng);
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
        }
    }

    #[test]
    fn the_first_views_context_reaches_the_head() {
        // The action is ±0.8 by the sign of the first view's context alone (tokens, state and
        // task are the same for every sample): only a head that sees that context can fit it.
        // The U-Net sits at the action variance for a while before it uses a condition (150
        // steps were enough for one initialisation and not for another), hence 400 steps.
        use crate::config::Objective;
        let device = Device::flex().autodiff();
        device.seed(5);
        let readout = ReadoutConfig::new(4, 2, 2, 3, 4)
            .with_film_hidden(8)
            .with_dim(16)
            .with_heads(4);
        let schedule = DdpmSchedule::diffusion_policy();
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
                actions: Tensor::<1>::from_floats(act.as_slice(), &device).reshape([16, 4, 2]),
                first_view: (dim > 0).then(|| {
                    Tensor::<1>::from_floats(first.as_slice(), &device).reshape([16, 2, 5])
                }),
            };
            let mut last = f32::NAN;
            for _ in 0..400 {
                let (loss, _) =
                    model.loss(Objective::Regression, &batch, None, &schedule, 1, &mut rng);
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
}
