//! Seeker's training loop (paper §3 and App. A.2): the coarse Seeker through the action loss,
//! with coarse-to-fine trimming once τ steps have passed, DP's optimizer, schedule and EMA
//! ([`crate::optim`]), checkpoints in a run folder ([`crate::run`], [`crate::checkpoint`]).
//!
//! One step is four named parts, so a policy trainer reuses the same shape: the loss of the
//! batch ([`Trainer::coarse_loss`]), trimming ([`Trainer::trimming`]), diagnostics
//! ([`Trainer::diagnostics`]) and the update ([`Trainer::update`]).
//!
//! With `schedule.devices = N` (a GPU build) a step is data-parallel: the batch is split into N
//! shards, each device runs the four parts on its shard with a replica of the models, and
//! burn's `ModuleOptimizer::step_multi` sums the gradients (each shard's loss weighted by its
//! share of the batch, so the sum is the whole batch's gradient).

use burn::optim::{GradientsParams, ModuleOptimizer, MultiGradientsParams};
use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::checkpoint::{self, Checkpoint, CheckpointMeta, FirstViewInfo};
use crate::config::{DatasetSpec, TrainConfig, TrimTarget};
use crate::error::{tensor_vec, Result, SeekerError};
use crate::extract::first_view_contexts;
use crate::optim::{adamw, apply, ema_update};
use crate::readout::ReadoutOutput;
use crate::roi::RoiConfig;
use crate::roi_device::CellBoxes;
use crate::run::RunDir;
use crate::samples::{FirstViewSource, TrainingSet};
use crate::scheduler::{DdpmScheduler, NoiseSchedule};
use crate::seeker::{Batch, Seeker};
use crate::trim::{self, Stage};
use seeker_data::Dataset;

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

impl StepLog {
    /// One step's log from its shards' logs: every figure weighted by the shard's rows.
    fn merge(parts: Vec<(usize, StepLog)>) -> StepLog {
        let rows: usize = parts.iter().map(|p| p.0).sum();
        let mean = |f: &dyn Fn(&StepLog) -> Option<f32>| -> Option<f32> {
            let mut total = 0.0;
            for (n, log) in &parts {
                total += f(log)? * *n as f32;
            }
            Some(total / rows.max(1) as f32)
        };
        let Some((_, first)) = parts.first() else {
            return StepLog::default();
        };
        StepLog {
            loss: mean(&|l| Some(l.loss)).unwrap_or(f32::NAN),
            fine_loss: mean(&|l| l.fine_loss),
            trim_loss: mean(&|l| l.trim_loss),
            trim_rows: mean(&|l| l.trim_rows),
            box_cells: mean(&|l| Some(l.box_cells)).unwrap_or(f32::NAN),
            peak_mass: mean(&|l| Some(l.peak_mass)).unwrap_or(f32::NAN),
            ..first.clone()
        }
    }
}

/// The ROI boxes of a readout output, drawn as extraction draws them (top-p set, box of the
/// configured shape) and grown to at least `min_cells` cells: on the device off `flex`, so
/// the step never waits for it ([`CellBoxes::draw`]).
fn step_boxes(
    out: &ReadoutOutput,
    grid: (usize, usize),
    roi: &RoiConfig,
    min_cells: usize,
) -> Result<CellBoxes> {
    CellBoxes::draw(
        out.head_maps.clone().detach(),
        out.head_weights.clone().detach(),
        grid,
        roi,
        min_cells,
    )
}

/// A scalar `[1]` read back to the host: only on the steps that log.
fn scalar(t: &Tensor<1>) -> f32 {
    t.clone().into_scalar::<f32>()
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
    scheduler: DdpmScheduler,
    device: Device,
    /// The data-parallel devices, `device` first; one: no data parallelism.
    devices: Vec<Device>,
    pub step: usize,
}

/// The frozen first-view Seeker of sequential multi-view training, run once per frame.
struct FrozenFirstView {
    ckpt: Checkpoint,
    info: FirstViewInfo,
}

impl FirstViewSource for FrozenFirstView {
    fn info(&self) -> &FirstViewInfo {
        &self.info
    }

    fn contexts(&mut self, spec: &DatasetSpec, ds: &Dataset) -> Result<Vec<Vec<f32>>> {
        let dir = spec.first_view_features.as_ref().ok_or_else(|| {
            SeekerError::file(&spec.path, "no first_view_features for [first_view]")
        })?;
        first_view_contexts(&self.ckpt, dir, &spec.task, ds)
    }
}

impl Trainer {
    /// A new run, or (with `resume`) the run in `cfg.run_dir` continued from its latest
    /// checkpoint. `embed` maps a task string to its text embedding.
    pub fn new(
        cfg: TrainConfig,
        resume: bool,
        embed: &mut dyn FnMut(&str) -> Result<Vec<f32>>,
    ) -> Result<Self> {
        let devices =
            crate::device::training_devices(cfg.schedule.devices).map_err(SeekerError::Invalid)?;
        let device = devices[0].clone();
        let ckpt = match RunDir::new(&cfg.run_dir).start(resume)? {
            Some(dir) => Some(Checkpoint::open(&dir.dir)?),
            None => None,
        };
        if let Some(c) = &ckpt {
            // The length and the device count may change on resume.
            crate::run::check_resume(&c.config, &cfg, &c.dir, |s, g| {
                s.schedule.steps = g.schedule.steps;
                s.schedule.devices = g.schedule.devices;
            })?;
        }
        let mut first = match &cfg.first_view.checkpoint {
            Some(p) => {
                let c = Checkpoint::open(p)?;
                Some(FrozenFirstView {
                    info: FirstViewInfo {
                        checkpoint: c.dir.clone(),
                        step: c.meta.step,
                        camera: c.meta.tokens.camera.clone(),
                        context_dim: c.seeker_config().readout.context_dim(),
                    },
                    ckpt: c,
                })
            }
            None => None,
        };
        let data = TrainingSet::load(
            &cfg,
            ckpt.as_ref().map(|c| c.normalizers.clone()),
            embed,
            first.as_mut().map(|f| f as &mut dyn FirstViewSource),
        )?;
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
            let embedding = data.task_embedding(i).ok_or_else(|| {
                SeekerError::Invalid(format!("no task embedding for dataset {i}"))
            })?;
            tasks.push(checkpoint::TaskEntry {
                task: spec.task.clone(),
                env_name: env_name.clone(),
                embedding: embedding.to_vec(),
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
            scheduler: DdpmScheduler::new(NoiseSchedule::diffusion_policy(), 100),
            device,
            devices,
            step,
        })
    }

    /// Train data-parallel over `devices` (the first must be this trainer's device). A test on
    /// one machine can pass the same device several times: the shards then run in turn, and
    /// the step must equal the single-device one.
    pub fn set_devices(&mut self, devices: Vec<Device>) -> Result<()> {
        if devices.first() != Some(&self.device) {
            return Err(SeekerError::Invalid(
                "data-parallel devices: the first must be the trainer's own".into(),
            ));
        }
        self.devices = devices;
        Ok(())
    }

    /// Parameters of the coarse Seeker (readout + head).
    pub fn parameters(&self) -> (usize, usize) {
        (self.coarse.readout.num_params(), self.coarse.num_params())
    }

    fn grid(&self) -> (usize, usize) {
        (self.meta.tokens.grid[0], self.meta.tokens.grid[1])
    }

    /// One optimizer step; returns the losses and the ROI diagnostics of the batch.
    pub fn step(&mut self) -> Result<StepLog> {
        self.step_reading(true)
    }

    /// One optimizer step. With `read` the losses and the ROI diagnostics come back into the
    /// log and a non-finite loss is refused. Without, the log's figures are NaN and, off
    /// `flex`, nothing is read back (trimming's ROI boxes are drawn on the device), so a GPU
    /// step never waits for the host. `seeker train` reads on the steps it logs and on the step
    /// before each checkpoint.
    pub fn step_reading(&mut self, read: bool) -> Result<StepLog> {
        let lr = self.cfg.optim.lr_at(self.step, self.cfg.schedule.steps);
        let (batch, mut rng) = self.batch(self.step)?;
        if self.devices.len() > 1 {
            return self.step_parallel(&batch, &mut rng, lr, read);
        }
        let (total, log) =
            self.total_loss(&self.coarse, self.fine.as_ref(), &batch, &mut rng, lr, read)?;
        self.check_finite(&log, read)?;
        self.update(total, lr);
        Ok(log)
    }

    /// [`Trainer::step`] over the data-parallel devices: shard `i` of `k` is rows
    /// `i·B/k .. (i+1)·B/k`, run on device `i` by replicas of the models; burn sums the
    /// weighted gradients, and the updated models come back to the first device.
    fn step_parallel(
        &mut self,
        batch: &Batch,
        rng: &mut ChaCha8Rng,
        lr: f64,
        read: bool,
    ) -> Result<StepLog> {
        let (coarse_grads, fine_grads, log) = self.shard_gradients(batch, rng, lr, read)?;
        self.check_finite(&log, read)?;
        // step_multi leaves each parameter on the device its gradients were summed on.
        let coarse = self.coarse.clone();
        self.coarse = self
            .optim
            .step_multi(lr, coarse, coarse_grads)
            .fork(&self.device);
        if let Some(fine) = self.fine.take() {
            let trained = fine_grads.grads.iter().any(|(g, _)| !g.is_empty());
            self.fine = Some(if trained {
                self.optim
                    .step_multi(lr, fine, fine_grads)
                    .fork(&self.device)
            } else {
                fine
            });
        }
        self.advance();
        Ok(log)
    }

    /// Each shard's weighted gradients (coarse, fine) with its device, and the merged log.
    fn shard_gradients(
        &self,
        batch: &Batch,
        rng: &mut ChaCha8Rng,
        lr: f64,
        read: bool,
    ) -> Result<(MultiGradientsParams, MultiGradientsParams, StepLog)> {
        let b = batch.tokens.dims()[0];
        let k = self.devices.len().min(b);
        let (mut coarse_grads, mut fine_grads) = (
            MultiGradientsParams::default(),
            MultiGradientsParams::default(),
        );
        let mut logs = Vec::with_capacity(k);
        for (i, device) in self.devices.iter().take(k).enumerate() {
            let rows = i * b / k..(i + 1) * b / k;
            let n = rows.len();
            if i > 0 {
                // The first device was seeded by `batch`; the others from (seed, step, shard),
                // so a resumed data-parallel run draws the same noise again.
                let seed = self.cfg.schedule.seed.wrapping_add(1 + self.step as u64);
                device.seed(seed.wrapping_mul(0x9E37_79B9) ^ (i as u64).wrapping_mul(0xA076_1D64));
            }
            let shard = batch.shard(rows, device);
            let coarse = self.coarse.clone().fork(device);
            let fine = self.fine.clone().map(|f| f.fork(device));
            let (total, log) = self.total_loss(&coarse, fine.as_ref(), &shard, rng, lr, read)?;
            let mut grads = (total * (n as f32 / b as f32)).backward();
            let g = GradientsParams::from_module(&mut grads, &coarse);
            coarse_grads.grads.push((g, device.clone()));
            if let Some(f) = &fine {
                let g = GradientsParams::from_module(&mut grads, f);
                fine_grads.grads.push((g, device.clone()));
            }
            logs.push((n, log));
        }
        Ok((coarse_grads, fine_grads, StepLog::merge(logs)))
    }

    /// The coarse Seeker's gradient on this step's batch, flattened in parameter order: what
    /// the next update applies, summed over the data-parallel shards. For checks (Adam's step
    /// hides a gradient's scale); it changes nothing.
    pub fn coarse_gradient(&self) -> Result<Vec<f32>> {
        let lr = self.cfg.optim.lr_at(self.step, self.cfg.schedule.steps);
        let (batch, mut rng) = self.batch(self.step)?;
        let mut grads = if self.devices.len() > 1 {
            self.shard_gradients(&batch, &mut rng, lr, false)?.0
        } else {
            let (total, _) = self.total_loss(
                &self.coarse,
                self.fine.as_ref(),
                &batch,
                &mut rng,
                lr,
                false,
            )?;
            let mut g = total.backward();
            MultiGradientsParams {
                grads: vec![(
                    GradientsParams::from_module(&mut g, &self.coarse),
                    self.device.clone(),
                )],
            }
        };
        struct Take<'a> {
            grads: &'a mut MultiGradientsParams,
            out: Vec<Tensor<1>>,
        }
        impl burn::module::ModuleVisitor for Take<'_> {
            fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
                if let Some((g, _)) = self.grads.remove::<D>(p.id) {
                    let n = g.shape().num_elements();
                    self.out.push(g.reshape([n]));
                }
            }
        }
        let mut take = Take {
            grads: &mut grads,
            out: Vec::new(),
        };
        self.coarse.visit(&mut take);
        let mut flat = Vec::new();
        for g in take.out {
            flat.extend(tensor_vec(g)?);
        }
        Ok(flat)
    }

    /// A read step's losses must be finite (an unread step's are NaN and not looked at).
    fn check_finite(&self, log: &StepLog, read: bool) -> Result<()> {
        if !read {
            return Ok(());
        }
        for (name, v) in [
            ("loss", Some(log.loss)),
            ("fine_loss", log.fine_loss),
            ("trim_loss", log.trim_loss),
        ] {
            if let Some(v) = v.filter(|v| !v.is_finite()) {
                return Err(SeekerError::Invalid(format!(
                    "{name} is {v} at step {}; lower optim.lr",
                    self.step
                )));
            }
        }
        Ok(())
    }

    /// The step's total loss on `batch` with these models (the trainer's own, or their
    /// replicas on a data-parallel device), and its log (figures read back only with `read`).
    fn total_loss(
        &self,
        coarse: &Seeker,
        fine: Option<&Seeker>,
        batch: &Batch,
        rng: &mut ChaCha8Rng,
        lr: f64,
        read: bool,
    ) -> Result<(Tensor<1>, StepLog)> {
        let (loss, out) = self.coarse_loss(coarse, batch, rng)?;
        let coarse_cells = step_boxes(&out, self.grid(), &self.cfg.roi.config(), 0)?.cells();
        let mut log = StepLog {
            step: self.step,
            lr,
            loss: if read { scalar(&loss) } else { f32::NAN },
            box_cells: f32::NAN,
            peak_mass: f32::NAN,
            stage: "coarse".into(),
            ..StepLog::default()
        };
        let trimmed = self.trimming(fine, batch, &out, &coarse_cells, rng, &mut log, read)?;
        let total = match trimmed {
            Some((fine, trim)) => {
                // trim.average_branches: the two action losses averaged (the authors'
                // `loss /= 2`), L_trim added after.
                let actions = if self.cfg.trim.average_branches {
                    (loss + fine) / 2.0
                } else {
                    loss + fine
                };
                match trim {
                    Some(t) => actions + t,
                    None => actions,
                }
            }
            None => loss,
        };
        if read {
            self.diagnostics(&out, &coarse_cells, &mut log)?;
        }
        Ok((total, log))
    }

    /// Batch `step` and the generator of its timesteps. Noise and timesteps depend on
    /// (seed, step) only, so a resumed run repeats them.
    fn batch(&self, step: usize) -> Result<(Batch, ChaCha8Rng)> {
        let seed = self.cfg.schedule.seed;
        self.device
            .seed(seed.wrapping_add(1 + step as u64).wrapping_mul(0x9E37_79B9));
        let rng =
            ChaCha8Rng::seed_from_u64(seed ^ (step as u64).wrapping_mul(0xA24B_AED4_963E_E407));
        let batch = self.data.batch(
            step,
            self.cfg.optim.batch_size,
            self.cfg.schedule.augmented_views,
            &self.device,
        )?;
        Ok((batch, rng))
    }

    /// The coarse Seeker's action loss on the batch → (loss `[1]`, its readout outputs).
    pub fn coarse_loss(
        &self,
        coarse: &Seeker,
        batch: &Batch,
        rng: &mut ChaCha8Rng,
    ) -> Result<(Tensor<1>, ReadoutOutput)> {
        let m = &self.cfg.model;
        coarse.loss(
            m.objective,
            batch,
            None,
            &self.scheduler,
            m.imle_samples,
            rng,
        )
    }

    /// Coarse-to-fine trimming (App. A.2): from τ the fine branch learns on the tokens inside
    /// the coarse box; from 2τ `L_trim` pulls the coarse maps into the fine box. Returns the
    /// fine branch's action loss and the weighted `L_trim` (`None` before τ or with trimming
    /// off; no `L_trim` before 2τ) and logs them (their values only with `read`).
    /// `coarse_cells` `[B, Np]`: the coarse ROI boxes, 1 inside.
    #[allow(clippy::too_many_arguments)]
    pub fn trimming(
        &self,
        fine: Option<&Seeker>,
        batch: &Batch,
        coarse_out: &ReadoutOutput,
        coarse_cells: &Tensor<2>,
        rng: &mut ChaCha8Rng,
        log: &mut StepLog,
        read: bool,
    ) -> Result<Option<(Tensor<1>, Option<Tensor<1>>)>> {
        let cfg = &self.cfg;
        let tau = cfg.trim.tau_steps;
        let stage = if tau == 0 {
            Stage::Coarse
        } else {
            trim::stage(self.step, tau)
        };
        let (Some(fine), Stage::CoarseAndFine | Stage::Trimming) = (fine, stage) else {
            return Ok(None);
        };
        let m = &cfg.model;
        let grid = self.grid();
        let (fine_loss, fine_out) = fine.loss(
            m.objective,
            batch,
            Some(coarse_cells.clone()),
            &self.scheduler,
            m.imle_samples,
            rng,
        )?;
        if read {
            log.fine_loss = Some(scalar(&fine_loss));
        }
        log.stage = "coarse+fine".into();
        if stage != Stage::Trimming {
            return Ok(Some((fine_loss, None)));
        }
        let fine_boxes = step_boxes(&fine_out, grid, &cfg.roi.config(), cfg.trim.min_box_cells)?;
        let weight = cfg.trim.weight_at(self.step);
        let maps = coarse_out.head_maps.clone();
        let weights = coarse_out.head_weights.clone();
        let trim = match cfg.trim.target {
            TrimTarget::Paper => {
                let fine_box = fine_boxes.cells();
                let rows = trim::active_rows(
                    coarse_cells.clone(),
                    fine_box.clone(),
                    cfg.trim.stop_when_inside,
                    cfg.trim.stop_below_cells,
                );
                if let (true, Some(r)) = (read, &rows) {
                    log.trim_rows = Some(scalar(&r.clone().mean()));
                }
                trim::trim_loss(maps, weights, fine_box, rows)
            }
            TrimTarget::Authors => {
                let target = fine_boxes.authors_target(224.0, 8.0).cells();
                let keep = self.meta_heads() - cfg.roi.drop_heads;
                trim::trim_loss_authors(maps, weights, target, keep)
            }
        };
        if read {
            log.trim_loss = Some(scalar(&trim));
        }
        log.trim_weight = Some(weight as f32);
        log.stage = "trimming".into();
        Ok(Some((fine_loss, Some(trim * weight as f32))))
    }

    /// Heads of the readout.
    fn meta_heads(&self) -> usize {
        self.coarse.readout.heads()
    }

    /// ROI diagnostics of the coarse maps on the batch's current frames (the last
    /// observation step): mean box size (fraction of the grid) and mean peak mass. Reads them
    /// back. `coarse_cells` `[B, Np]`: the coarse ROI boxes, 1 inside.
    pub fn diagnostics(
        &self,
        out: &ReadoutOutput,
        coarse_cells: &Tensor<2>,
        log: &mut StepLog,
    ) -> Result<()> {
        let to = self.cfg.model.n_obs.max(1);
        let [n, np] = coarse_cells.dims();
        let frames = n / to;
        if frames == 0 {
            return Ok(());
        }
        // Rows are (frame, observation step), the step fastest: the current one is the last.
        let current = |t: Tensor<2>| {
            t.narrow(0, 0, frames * to)
                .reshape([frames, to, np])
                .narrow(1, to - 1, 1)
                .reshape([frames, np])
        };
        let cells = current(coarse_cells.clone()).sum_dim(1).mean() / np as f32;
        let peak = current(out.fused.clone().detach()).max_dim(1).mean();
        log.box_cells = scalar(&cells);
        log.peak_mass = scalar(&peak);
        Ok(())
    }

    /// Backward through `total`, one AdamW step of each branch at `lr`, the EMA of the coarse
    /// Seeker with DP's decay.
    pub fn update(&mut self, total: Tensor<1>, lr: f64) {
        let mut grads = total.backward();
        let coarse = self.coarse.clone();
        self.coarse = apply(&mut self.optim, lr, coarse, &mut grads);
        if let Some(fine) = self.fine.take() {
            self.fine = Some(apply(&mut self.optim, lr, fine, &mut grads));
        }
        self.advance();
    }

    /// The EMA after an update, and the next step.
    fn advance(&mut self) {
        let decay = self.cfg.optim.ema_decay_after(self.step);
        let ema = self.ema.clone();
        self.ema = ema_update(ema, &self.coarse, decay);
        self.step += 1;
    }

    /// Writes a checkpoint of the current step.
    pub fn save(&mut self) -> Result<std::path::PathBuf> {
        self.meta.step = self.step;
        checkpoint::write(
            &RunDir::new(&self.cfg.run_dir),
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
