//! Optimisation with Diffusion Policy's defaults, for any model: AdamW (lr 1e-4, β (0.95,
//! 0.999), weight decay 1e-6), cosine decay after 500 linear warm-up steps (diffusers'
//! `get_scheduler("cosine")`), and the EMA of the weights with DP's warm-up decay (`EMAModel`:
//! inv_gamma 1, power 0.75, max 0.9999).
//!
//! Nothing here knows Seeker: the policy trainer uses the same pieces.

use std::collections::HashMap;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;

/// Learning rate at optimizer step `step` (0-based) of `total`: linear warm-up from 0 over
/// `warmup` steps, then half a cosine down to 0 at `total`.
pub fn cosine_with_warmup(step: usize, warmup: usize, total: usize, base: f64) -> f64 {
    if step < warmup {
        return base * step as f64 / warmup.max(1) as f64;
    }
    let progress = (step - warmup) as f64 / (total.saturating_sub(warmup)).max(1) as f64;
    base * 0.5 * (1.0 + (std::f64::consts::PI * progress.min(1.0)).cos())
}

/// EMA decay after `step` optimizer steps: `1 − (1 + k)^(−power)`, `k = step − 1`,
/// clamped to `[0, max]` (0 for the first step), as DP's `EMAModel.get_decay` with
/// `update_after_step = 0`, `inv_gamma = 1`, `min_value = 0`.
pub fn ema_decay(step: usize, power: f64, max: f64) -> f64 {
    let k = step as f64 - 1.0;
    if k <= 0.0 {
        return 0.0;
    }
    (1.0 - (1.0 + k).powf(-power)).clamp(0.0, max)
}

/// Training hyper-parameters; the defaults are Diffusion Policy's.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    pub lr: f64,
    pub betas: [f64; 2],
    pub weight_decay: f64,
    pub warmup_steps: usize,
    pub batch_size: usize,
    pub ema_power: f64,
    pub ema_max_decay: f64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        OptimConfig {
            lr: 1e-4,
            betas: [0.95, 0.999],
            weight_decay: 1e-6,
            warmup_steps: 500,
            batch_size: 64,
            ema_power: 0.75,
            ema_max_decay: 0.9999,
        }
    }
}

impl OptimConfig {
    /// The learning rate at `step` of a run of `total` steps.
    pub fn lr_at(&self, step: usize, total: usize) -> f64 {
        cosine_with_warmup(step, self.warmup_steps, total, self.lr)
    }

    /// The EMA decay applied after optimizer step `step` (0-based).
    pub fn ema_decay_after(&self, step: usize) -> f64 {
        ema_decay(step + 1, self.ema_power, self.ema_max_decay)
    }
}

/// DP's AdamW from the config.
pub fn adamw(cfg: &OptimConfig) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_beta_1(cfg.betas[0] as f32)
        .with_beta_2(cfg.betas[1] as f32)
        .with_weight_decay(cfg.weight_decay as f32)
        .init()
}

/// One optimizer step of `model` with the gradients `grads` holds for its parameters (a
/// backward pass over several models' losses serves each model in turn). A model with no
/// gradient in `grads` is returned unchanged.
pub fn apply<M: Module>(
    optim: &mut ModuleOptimizer,
    lr: f64,
    model: M,
    grads: &mut burn::tensor::Gradients,
) -> M {
    let g = GradientsParams::from_module(grads, &model);
    if g.is_empty() {
        return model;
    }
    optim.step(lr, model, g)
}

/// `ema ← d·ema + (1 − d)·model`, parameter by parameter (matched by ParamId: the EMA starts
/// as a clone of the model, so they share ids).
pub fn ema_update<M: Module>(ema: M, model: &M, decay: f64) -> M {
    struct Collect(HashMap<ParamId, Tensor<1>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let t = param.val();
            let n = t.shape().num_elements();
            self.0.insert(param.id, t.detach().reshape([n]));
        }
    }
    struct Blend {
        current: HashMap<ParamId, Tensor<1>>,
        decay: f32,
    }
    impl ModuleMapper for Blend {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let id = param.id;
            let Some(cur) = self.current.remove(&id) else {
                return param;
            };
            let d = self.decay;
            param.map(|t| {
                let shape = t.shape();
                (t.detach() * d + cur.reshape(shape) * (1.0 - d)).detach()
            })
        }
    }
    let mut c = Collect(HashMap::new());
    model.visit(&mut c);
    ema.map(&mut Blend {
        current: c.0,
        decay: decay as f32,
    })
}

/// burn initialises parameters lazily, on first use, from the device generator: the values a
/// seed gives would then depend on the order in which a forward pass touches them. This
/// touches every parameter of `module` once, in declaration order; call it right after `init`.
pub fn materialise<M: Module>(module: M) -> M {
    struct Touch;
    impl ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    module.visit(&mut Touch);
    module
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LinearConfig;

    #[test]
    fn cosine_schedule_warms_up_then_decays_to_zero() {
        assert_eq!(cosine_with_warmup(0, 500, 10_500, 1e-4), 0.0);
        assert!((cosine_with_warmup(250, 500, 10_500, 1e-4) - 5e-5).abs() < 1e-15);
        assert!((cosine_with_warmup(500, 500, 10_500, 1e-4) - 1e-4).abs() < 1e-15);
        assert!(
            (cosine_with_warmup(5_500, 500, 10_500, 1e-4) - 5e-5).abs() < 1e-12,
            "half-way: half the rate"
        );
        assert!(cosine_with_warmup(10_500, 500, 10_500, 1e-4).abs() < 1e-15);
        assert!(cosine_with_warmup(20_000, 500, 10_500, 1e-4).abs() < 1e-15);
    }

    #[test]
    fn ema_decay_follows_dp() {
        assert_eq!(ema_decay(0, 0.75, 0.9999), 0.0);
        assert_eq!(ema_decay(1, 0.75, 0.9999), 0.0);
        // step 2: k = 1, 1 − 2^−0.75
        assert!((ema_decay(2, 0.75, 0.9999) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-15);
        assert!((ema_decay(1001, 0.75, 0.9999) - (1.0 - 1001f64.powf(-0.75))).abs() < 1e-15);
        assert_eq!(ema_decay(100_000_000, 0.75, 0.9999), 0.9999);
    }

    #[test]
    fn defaults_are_diffusion_policys_and_toml_round_trips() {
        let d = OptimConfig::default();
        assert_eq!(
            (d.lr, d.betas, d.weight_decay, d.warmup_steps, d.batch_size),
            (1e-4, [0.95, 0.999], 1e-6, 500, 64)
        );
        let text = toml::to_string(&d).unwrap();
        let back: OptimConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, d);
        let partial: OptimConfig = toml::from_str("lr = 3e-4").unwrap();
        assert_eq!(partial.lr, 3e-4);
        assert_eq!(partial.warmup_steps, 500);
        assert!(
            toml::from_str::<OptimConfig>("learning_rate = 1").is_err(),
            "unknown keys are refused"
        );
    }

    fn flat<M: Module>(m: &M) -> Vec<f32> {
        struct All(Vec<f32>);
        impl ModuleVisitor for All {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                self.0
                    .extend(p.val().into_data().try_to_vec::<f32>().unwrap());
            }
        }
        let mut a = All(Vec::new());
        m.visit(&mut a);
        a.0
    }

    #[test]
    fn ema_blends_parameter_by_parameter() {
        let device = Device::flex();
        let model = materialise(LinearConfig::new(6, 5).init(&device));
        let ema = model.clone();
        // Move the model: every parameter + 1.
        struct Shift;
        impl ModuleMapper for Shift {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                p.map(|t| t + 1.0)
            }
        }
        let moved = model.clone().map(&mut Shift);
        let (before, after) = (flat(&model), flat(&moved));
        let half = flat(&ema_update(ema.clone(), &moved, 0.25));
        for ((b, a), h) in before.iter().zip(&after).zip(&half) {
            assert!((h - (0.25 * b + 0.75 * a)).abs() < 1e-5, "{h} vs {b}, {a}");
        }
        assert_eq!(flat(&ema_update(ema, &moved, 0.0)), after);
    }
}
