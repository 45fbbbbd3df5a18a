//! Training schedules with Diffusion Policy's defaults: AdamW lr 1e-4, cosine decay after
//! 500 linear warm-up steps (diffusers' `get_scheduler("cosine")`), and the EMA of the
//! weights with DP's warm-up decay (`EMAModel`: inv_gamma 1, power 0.75, max 0.9999).

use std::collections::HashMap;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::checkpoint::{self, Checkpoint, CheckpointMeta};
use crate::config::TrainConfig;
use crate::diffusion::DdpmSchedule;
use crate::error::{tensor_vec, Result, SeekerError};
use crate::readout::ReadoutOutput;
use crate::roi::{self, RoiConfig};
use crate::samples::TrainingSet;
use crate::seeker::Seeker;
use crate::trim::{self, Stage};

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

/// DP's AdamW from the config.
pub fn adamw(cfg: &OptimConfig) -> ModuleOptimizer {
    AdamWConfig::new()
        .with_beta_1(cfg.betas[0] as f32)
        .with_beta_2(cfg.betas[1] as f32)
        .with_weight_decay(cfg.weight_decay as f32)
        .init()
}

/// `ema ← d·ema + (1 − d)·model`, parameter by parameter (matched by ParamId: the EMA starts
/// as a clone of the model, so they share ids).
pub fn ema_update(ema: Seeker, model: &Seeker, decay: f64) -> Seeker {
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

/// One logged step.
#[derive(Debug, Clone, Default, serde::Serialize, serde::Deserialize)]
pub struct StepLog {
    pub step: usize,
    pub loss: f32,
    pub fine_loss: Option<f32>,
    pub trim_loss: Option<f32>,
    /// The trimming weight in force (it ramps over `trim.ramp_steps`).
    pub trim_weight: Option<f32>,
    /// With `trim.stop_when_inside` or `trim.stop_below_cells`: the fraction of frames still trimmed.
    pub trim_rows: Option<f32>,
    pub lr: f64,
    pub steps_per_s: f64,
    pub elapsed_s: f64,
    /// Mean top-p box of the coarse map on the batch's current frames, fraction of the grid.
    pub box_cells: f32,
    /// Mean mass of the strongest patch of the coarse fused map.
    pub peak_mass: f32,
    pub stage: String,
}

/// The top-p box (in cells) of each row's fused map, grown to at least `min_cells` cells;
/// maps `[N, H, Np]`, weights `[N, H]` → `[N · Np]` (1 inside the box).
fn box_masks(
    out: &ReadoutOutput,
    grid: (usize, usize),
    roi: &RoiConfig,
    min_cells: usize,
) -> Result<(Vec<f32>, Vec<bool>)> {
    let [n, h, np] = out.head_maps.dims();
    let maps: Vec<f32> = tensor_vec(out.head_maps.clone())?;
    let weights: Vec<f32> = tensor_vec(out.head_weights.clone())?;
    let mut cells = Vec::with_capacity(n * np);
    let mut flat = Vec::with_capacity(n * np);
    for i in 0..n {
        let cells_i = roi::roi_cells(
            &maps[i * h * np..(i + 1) * h * np],
            &weights[i * h..(i + 1) * h],
            grid,
            roi,
        )?;
        let b = trim::grow_box(&cells_i, grid, min_cells);
        flat.extend(b.iter().map(|&v| if v { 1.0 } else { 0.0 }));
        cells.extend(b);
    }
    Ok((flat, cells))
}

/// A training run: the coarse Seeker, its EMA, the fine branch when trimming is on.
pub struct Trainer {
    pub cfg: TrainConfig,
    pub data: TrainingSet,
    pub meta: CheckpointMeta,
    coarse: Seeker,
    ema: Seeker,
    fine: Option<Seeker>,
    optim: ModuleOptimizer,
    schedule: DdpmSchedule,
    device: Device,
    pub step: usize,
}

impl Trainer {
    /// A new run, or (with `resume`) the run in `cfg.run_dir` continued from its latest
    /// checkpoint. `embed` maps a task string to its text embedding.
    pub fn new(
        cfg: TrainConfig,
        resume: bool,
        embed: &mut dyn FnMut(&str) -> Result<Vec<f32>>,
    ) -> Result<Self> {
        let device = Device::flex().autodiff();
        let run = cfg.run_dir.clone();
        let previous = checkpoint::latest(&run)?;
        let ckpt = match (resume, previous) {
            (true, Some(p)) => Some(Checkpoint::open(&p)?),
            (true, None) => None,
            (false, Some(p)) => {
                return Err(SeekerError::file(
                    &run,
                    format!(
                        "already holds a run (latest {}); pass --resume to continue it or choose another run_dir",
                        p.display()
                    ),
                ))
            }
            (false, None) => None,
        };
        if let Some(c) = &ckpt {
            let mut saved = c.config.clone();
            saved.schedule.steps = cfg.schedule.steps;
            if saved != cfg {
                return Err(SeekerError::file(
                    c.dir.join("config.toml"),
                    "differs from the config given (only schedule.steps may change on --resume)",
                ));
            }
        }
        let data = TrainingSet::load(&cfg, ckpt.as_ref().map(|c| c.normalizers.clone()), embed)?;
        if let Some(c) = &ckpt {
            if c.meta.first_view != data.first_view {
                return Err(SeekerError::file(
                    c.dir.join("meta.json"),
                    format!(
                        "was trained on the first view {:?}, [first_view] now gives {:?}; point it at that checkpoint to resume",
                        c.meta.first_view.as_ref().map(|f| &f.checkpoint),
                        data.first_view.as_ref().map(|f| &f.checkpoint)
                    ),
                ));
            }
        }
        let tokens = data.tokens.clone();
        let seeker_cfg = cfg.seeker_config(
            tokens.dim,
            (tokens.grid[0], tokens.grid[1]),
            data.task_dim,
            data.action_dim,
            data.first_view_dim(),
        );
        device.seed(cfg.schedule.seed);
        let mut coarse = seeker_cfg.init(&device);
        let mut ema = coarse.clone();
        let trimming = cfg.trim.tau_steps > 0;
        let mut fine = trimming.then(|| seeker_cfg.init(&device));
        let (optim, step) = match &ckpt {
            Some(c) => (
                c.load_state(&mut coarse, &mut ema, fine.as_mut())?,
                c.meta.step,
            ),
            None => (adamw(&cfg.optim), 0),
        };
        if cfg.model.box_bottleneck {
            let bn = Some(cfg.roi.config());
            coarse.readout.set_bottleneck(bn);
            if let Some(f) = fine.as_mut() {
                f.readout.set_bottleneck(bn);
            }
        }
        let mut tasks = Vec::new();
        for (i, (spec, env_name)) in cfg.datasets.iter().zip(&data.env_names).enumerate() {
            tasks.push(checkpoint::TaskEntry {
                task: spec.task.clone(),
                env_name: env_name.clone(),
                embedding: data.task_embedding(i).unwrap_or_default().to_vec(),
            });
        }
        let meta = CheckpointMeta {
            format: checkpoint::FORMAT,
            step,
            tokens,
            state_dim: data.state_dim,
            action_dim: data.action_dim,
            task_dim: data.task_dim,
            tasks,
            first_view: data.first_view.clone(),
        };
        Ok(Trainer {
            cfg,
            data,
            meta,
            coarse,
            ema,
            fine,
            optim,
            schedule: DdpmSchedule::diffusion_policy(),
            device,
            step,
        })
    }

    /// Parameters of the coarse Seeker (readout + head).
    pub fn parameters(&self) -> (usize, usize) {
        (self.coarse.readout.num_params(), self.coarse.num_params())
    }

    /// One optimizer step; returns the losses and the ROI diagnostics of the batch.
    pub fn step(&mut self) -> Result<StepLog> {
        let cfg = &self.cfg;
        let step = self.step;
        let seed = cfg.schedule.seed;
        let lr = cosine_with_warmup(
            step,
            cfg.optim.warmup_steps,
            cfg.schedule.steps,
            cfg.optim.lr,
        );
        // Noise and timesteps depend on (seed, step) only, so a resumed run repeats them.
        self.device
            .seed(seed.wrapping_add(1 + step as u64).wrapping_mul(0x9E37_79B9));
        let mut rng =
            ChaCha8Rng::seed_from_u64(seed ^ (step as u64).wrapping_mul(0xA24B_AED4_963E_E407));
        let batch = self.data.batch(
            step,
            cfg.optim.batch_size,
            cfg.schedule.augmented_views,
            &self.device,
        )?;
        let m = &cfg.model;
        let (loss, out) = self.coarse.loss(
            m.objective,
            &batch,
            None,
            &self.schedule,
            m.imle_samples,
            &mut rng,
        );
        let grid = (self.meta.tokens.grid[0], self.meta.tokens.grid[1]);
        let roi_cfg = cfg.roi.config();
        let (_, coarse_cells) = box_masks(&out, grid, &roi_cfg, 0)?;
        let np = grid.0 * grid.1;
        let mut total = loss.clone();
        let mut log = StepLog {
            step,
            lr,
            loss: loss.clone().into_scalar::<f32>(),
            stage: "coarse".into(),
            ..StepLog::default()
        };
        let tau = cfg.trim.tau_steps;
        let stage = if tau == 0 {
            Stage::Coarse
        } else {
            trim::stage(step, tau)
        };
        if let (Some(fine), Stage::CoarseAndFine | Stage::Trimming) = (&self.fine, stage) {
            let n = coarse_cells.len() / np;
            let key: Vec<f32> = coarse_cells
                .iter()
                .map(|&v| if v { 1.0 } else { 0.0 })
                .collect();
            let key = Tensor::<1>::from_floats(key.as_slice(), &self.device).reshape([n, np]);
            let (fine_loss, fine_out) = fine.loss(
                m.objective,
                &batch,
                Some(key),
                &self.schedule,
                m.imle_samples,
                &mut rng,
            );
            log.fine_loss = Some(fine_loss.clone().into_scalar::<f32>());
            log.stage = "coarse+fine".into();
            total = total + fine_loss;
            if stage == Stage::Trimming {
                let (fine_box, fine_cells) =
                    box_masks(&fine_out, grid, &roi_cfg, cfg.trim.min_box_cells)?;
                let fine_box =
                    Tensor::<1>::from_floats(fine_box.as_slice(), &self.device).reshape([n, np]);
                let rows = trim::active_rows(
                    &coarse_cells,
                    &fine_cells,
                    np,
                    cfg.trim.stop_when_inside,
                    cfg.trim.stop_below_cells,
                )
                .map(|keep| {
                    log.trim_rows = Some(keep.iter().sum::<f32>() / n as f32);
                    Tensor::<1>::from_floats(keep.as_slice(), &self.device)
                });
                let trim = trim::trim_loss(
                    out.head_maps.clone(),
                    out.head_weights.clone(),
                    fine_box,
                    rows,
                );
                let weight = cfg.trim.weight_at(step);
                log.trim_loss = Some(trim.clone().into_scalar::<f32>());
                log.trim_weight = Some(weight as f32);
                log.stage = "trimming".into();
                total = total + trim * weight as f32;
            }
        }
        // Diagnostics on the current frames (last observation step).
        let to = m.n_obs;
        let n = coarse_cells.len() / np;
        let fused = tensor_vec(out.fused.clone())?;
        let (mut cells, mut peak) = (0.0f32, 0.0f32);
        for i in (to - 1..n).step_by(to) {
            cells += coarse_cells[i * np..(i + 1) * np]
                .iter()
                .filter(|v| **v)
                .count() as f32
                / np as f32;
            peak += fused[i * np..(i + 1) * np]
                .iter()
                .cloned()
                .fold(0.0, f32::max);
        }
        let frames = (n / to).max(1) as f32;
        log.box_cells = cells / frames;
        log.peak_mass = peak / frames;
        if !log.loss.is_finite() {
            return Err(SeekerError::Invalid(format!(
                "loss is {} at step {step}; lower optim.lr",
                log.loss
            )));
        }
        let mut grads = total.backward();
        let gc = GradientsParams::from_module(&mut grads, &self.coarse);
        let coarse = self.coarse.clone();
        self.coarse = self.optim.step(lr, coarse, gc);
        if let Some(fine) = self.fine.take() {
            let gf = GradientsParams::from_module(&mut grads, &fine);
            self.fine = Some(if gf.is_empty() {
                fine
            } else {
                self.optim.step(lr, fine, gf)
            });
        }
        let decay = ema_decay(step + 1, cfg.optim.ema_power, cfg.optim.ema_max_decay);
        let ema = self.ema.clone();
        self.ema = ema_update(ema, &self.coarse, decay);
        self.step += 1;
        Ok(log)
    }

    /// Writes a checkpoint of the current step.
    pub fn save(&mut self) -> Result<std::path::PathBuf> {
        self.meta.step = self.step;
        std::fs::create_dir_all(&self.cfg.run_dir)
            .map_err(|e| SeekerError::file(&self.cfg.run_dir, e.to_string()))?;
        checkpoint::write(
            &self.cfg.run_dir,
            &self.meta,
            &self.cfg,
            &self.data.normalizers,
            &checkpoint::TrainState {
                coarse: &self.coarse,
                ema: &self.ema,
                fine: self.fine.as_ref(),
                optim: &self.optim,
            },
        )
    }

    /// The EMA model (what is saved for extraction).
    pub fn ema(&self) -> &Seeker {
        &self.ema
    }
}

#[cfg(test)]
mod tests {
    use super::*;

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
    #[test]
    fn ema_blends_parameter_by_parameter() {
        use crate::readout::ReadoutConfig;
        use crate::seeker::SeekerConfig;
        let device = Device::flex();
        let cfg = SeekerConfig::new(
            ReadoutConfig::new(4, 2, 2, 3, 4)
                .with_film_hidden(8)
                .with_dim(8)
                .with_heads(4),
            2,
        )
        .with_horizon(4)
        .with_down_dims(vec![8, 16])
        .with_task_proj_dim(4);
        let model = cfg.init(&device);
        let ema = model.clone();
        // Move the model: every parameter + 1.
        struct Shift;
        impl ModuleMapper for Shift {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                p.map(|t| t + 1.0)
            }
        }
        let moved = model.clone().map(&mut Shift);
        let flat = |m: &Seeker| -> Vec<f32> {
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
        };
        let (before, after) = (flat(&model), flat(&moved));
        let half = flat(&ema_update(ema.clone(), &moved, 0.25));
        for ((b, a), h) in before.iter().zip(&after).zip(&half) {
            assert!((h - (0.25 * b + 0.75 * a)).abs() < 1e-5, "{h} vs {b}, {a}");
        }
        assert_eq!(flat(&ema_update(ema, &moved, 0.0)), after);
    }
}
