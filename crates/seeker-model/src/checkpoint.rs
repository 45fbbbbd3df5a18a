//! A Seeker checkpoint: what the generic run folder ([`crate::run`]) holds for Seeker.
//!
//! ```text
//! RUN/checkpoint-000500/
//!     readout.safetensors       the EMA coarse readout: what `seeker extract` loads
//!     meta.json                 tokens it reads (backbone, weights SHA-256, grid), widths, step,
//!                               the task strings and their embeddings
//!     normalizers.json          min/max of actions and proprioception
//!     config.toml
//!     state/{coarse,ema,fine,optim}.bpk   for --resume
//! ```
//! The two newest checkpoints are kept, and the last one before each trimming stage begins
//! (steps τ and 2τ), so the model before trimming can always be compared with the one after.
//! The fine branch and the action heads live only in `state/`: after training only the
//! coarse readout is used.

use std::path::{Path, PathBuf};

use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use seeker_data::{Dataset, Normalizers};
use seeker_vision::cache::FeatureCache;
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::error::{Result, SeekerError};
use crate::readout::Readout;
use crate::run::{CheckpointDir, RunDir};
use crate::seeker::{Seeker, SeekerConfig};

/// Version of `meta.json` and `state/`. 2: the action head's parameters sit under
/// `head.unet.*` (the `DiffusionHead`); a version-1 checkpoint's readout still loads for
/// extraction, its training state does not resume.
pub const FORMAT: u32 = 2;

/// What the tokens are: the backbone that made the cache and its grid.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TokenInfo {
    pub backbone: String,
    pub weights_sha256: String,
    pub camera: String,
    pub grid: [usize; 2],
    pub dim: usize,
    pub stride_px: usize,
    pub frame_px: [usize; 2],
}

impl TokenInfo {
    pub fn of_cache(cache: &FeatureCache) -> Self {
        let m = cache.meta();
        TokenInfo {
            backbone: m.backbone.clone(),
            weights_sha256: m.weights_sha256.clone(),
            camera: m.camera.clone(),
            grid: m.grid,
            dim: m.dim,
            stride_px: m.stride_px,
            frame_px: m.frame_px,
        }
    }

    pub fn patches(&self) -> usize {
        self.grid[0] * self.grid[1]
    }

    /// Fails unless `other` (another cache) has the same backbone, weights and grid.
    pub fn check_same(&self, other: &TokenInfo, what: &str) -> Result<()> {
        let a = (&self.backbone, &self.weights_sha256, self.grid, self.dim);
        let b = (
            &other.backbone,
            &other.weights_sha256,
            other.grid,
            other.dim,
        );
        if a != b || self.camera != other.camera {
            return Err(SeekerError::Invalid(format!(
                "{what}: tokens from {} ({}x{}x{}, camera {}), expected {} ({}x{}x{}, camera {}) like the others",
                other.backbone, other.grid[0], other.grid[1], other.dim, other.camera,
                self.backbone, self.grid[0], self.grid[1], self.dim, self.camera
            )));
        }
        Ok(())
    }
}

/// One task the run was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskEntry {
    pub task: String,
    /// The dataset's `env_name`, so `seeker extract` finds the task string of a dataset.
    pub env_name: Option<String>,
    pub embedding: Vec<f32>,
}

/// The entry of `tasks` for a dataset: by task string when given, else by `env_name`, else
/// the only one; `dir` (the checkpoint) names the refusal.
pub fn select_task<'a>(
    tasks: &'a [TaskEntry],
    task: Option<&str>,
    env_name: Option<&str>,
    dir: &Path,
) -> Result<&'a TaskEntry> {
    let found = match (task, env_name) {
        (Some(t), _) => tasks.iter().find(|e| e.task == t),
        (None, Some(env)) => tasks.iter().find(|e| e.env_name.as_deref() == Some(env)),
        (None, None) => None,
    };
    found
        .or((tasks.len() == 1).then(|| &tasks[0]))
        .ok_or_else(|| {
            SeekerError::file(
                dir,
                format!(
                    "trained on {}; none matches {} (pass --task with one of them)",
                    tasks
                        .iter()
                        .map(|e| format!("`{}`", e.task))
                        .collect::<Vec<_>>()
                        .join(", "),
                    task.map(|t| format!("task `{t}`"))
                        .or(env_name.map(|e| format!("env `{e}`")))
                        .unwrap_or_else(|| "an unnamed dataset".into())
                ),
            )
        })
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointMeta {
    pub format: u32,
    pub step: usize,
    pub tokens: TokenInfo,
    pub state_dim: usize,
    pub action_dim: usize,
    pub task_dim: usize,
    pub tasks: Vec<TaskEntry>,
    /// Sequential multi-view: the frozen first-view Seeker this one's head conditions on.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_view: Option<FirstViewInfo>,
}

/// The first view of a sequentially trained multi-view Seeker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FirstViewInfo {
    /// The checkpoint folder its contexts were computed with.
    pub checkpoint: PathBuf,
    pub step: usize,
    pub camera: String,
    /// Width of its context `C̃`.
    pub context_dim: usize,
}

/// The models of a run in training.
pub struct TrainState<'a> {
    pub coarse: &'a Seeker,
    pub ema: &'a Seeker,
    pub fine: Option<&'a Seeker>,
    pub optim: &'a ModuleOptimizer,
}

/// Writes checkpoint `meta.step` of the run atomically and points `latest` at it; prunes as
/// the module doc says.
pub fn write(
    run: &RunDir,
    meta: &CheckpointMeta,
    config: &TrainConfig,
    normalizers: &Normalizers,
    state: &TrainState<'_>,
) -> Result<PathBuf> {
    let toml = config.to_toml()?;
    let w = run.begin(meta.step)?;
    w.safetensors("readout.safetensors", &state.ema.readout)?;
    w.json("meta.json", meta)?;
    w.text("config.toml", &toml)?;
    w.normalizers(normalizers)?;
    w.state("coarse", state.coarse)?;
    w.state("ema", state.ema)?;
    if let Some(fine) = state.fine {
        w.state("fine", fine)?;
    }
    w.optimizer(state.optim)?;
    let tau = config.trim.tau_steps;
    let stages: Vec<usize> = if tau > 0 { vec![tau, 2 * tau] } else { vec![] };
    w.commit(2, &stages)
}

/// Writes a checkpoint that holds a readout only (no training state: it extracts, it does
/// not resume), as an imported model has.
pub fn write_readout(
    run: &RunDir,
    meta: &CheckpointMeta,
    config: &TrainConfig,
    normalizers: &Normalizers,
    readout: &Readout,
) -> Result<PathBuf> {
    let toml = config.to_toml()?;
    let w = run.begin(meta.step)?;
    w.safetensors("readout.safetensors", readout)?;
    w.json("meta.json", meta)?;
    w.text("config.toml", &toml)?;
    w.normalizers(normalizers)?;
    w.commit(2, &[])
}

/// A finished checkpoint, opened for reading.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub meta: CheckpointMeta,
    pub config: TrainConfig,
    pub normalizers: Normalizers,
    folder: CheckpointDir,
}

impl Checkpoint {
    /// Opens a checkpoint folder, or the latest checkpoint of a run folder.
    pub fn open(path: &Path) -> Result<Self> {
        Self::from_dir(CheckpointDir::open(path)?)
    }

    fn from_dir(folder: CheckpointDir) -> Result<Self> {
        let meta: CheckpointMeta = folder.json("meta.json", "checkpoint meta JSON")?;
        if meta.format == 0 || meta.format > FORMAT {
            return Err(SeekerError::file(
                folder.path("meta.json"),
                format!(
                    "checkpoint format {}, this build reads 1..={FORMAT}",
                    meta.format
                ),
            ));
        }
        let config =
            crate::error::load_toml(&folder.path("config.toml"), TrainConfig::validate_model)?;
        let normalizers = folder.normalizers()?;
        Ok(Checkpoint {
            dir: folder.dir.clone(),
            meta,
            config,
            normalizers,
            folder,
        })
    }

    /// Fails unless `cache` holds this checkpoint's tokens (backbone, weights, camera) for the
    /// demos of `dataset`.
    pub fn check_features(&self, cache: &FeatureCache, dataset: &Dataset) -> Result<()> {
        let t = &self.meta.tokens;
        cache
            .check_backbone(&t.backbone, Some(&t.weights_sha256))
            .map_err(|e| {
                SeekerError::Invalid(format!(
                    "{e}; the checkpoint {} reads {} tokens",
                    self.dir.display(),
                    t.backbone
                ))
            })?;
        cache.check_dataset(dataset)?;
        if cache.meta().camera != t.camera {
            return Err(SeekerError::file(
                cache.dir(),
                format!(
                    "features of camera {}, the checkpoint {} was trained on {}",
                    cache.meta().camera,
                    self.dir.display(),
                    t.camera
                ),
            ));
        }
        Ok(())
    }

    /// The model shape this checkpoint was trained with.
    pub fn seeker_config(&self) -> SeekerConfig {
        let t = &self.meta.tokens;
        self.config.seeker_config(
            t.dim,
            (t.grid[0], t.grid[1]),
            self.meta.task_dim,
            self.meta.action_dim,
            self.meta.first_view.as_ref().map_or(0, |f| f.context_dim),
        )
    }

    /// The EMA coarse readout, for inference.
    pub fn readout(&self, device: &Device) -> Result<Readout> {
        let readout = self.seeker_config().readout.init(device);
        self.folder
            .load_safetensors("readout.safetensors", readout, "readout of meta.json")
    }

    /// The task embedding for a dataset: by task string when given, else by `env_name`,
    /// else the only task.
    pub fn task(&self, task: Option<&str>, env_name: Option<&str>) -> Result<&TaskEntry> {
        select_task(&self.meta.tasks, task, env_name, &self.dir)
    }

    /// Loads the training state into freshly initialised models (same ParamIds as saved,
    /// so the optimizer state attaches to them).
    pub fn load_state(
        &self,
        coarse: &mut Seeker,
        ema: &mut Seeker,
        fine: Option<&mut Seeker>,
    ) -> Result<ModuleOptimizer> {
        if self.meta.format != FORMAT {
            return Err(SeekerError::file(
                self.folder.path("meta.json"),
                format!(
                    "checkpoint format {} was written by an older build: its readout still extracts, its training state cannot be resumed (format {FORMAT})",
                    self.meta.format
                ),
            ));
        }
        self.folder.load_state("coarse", coarse)?;
        self.folder.load_state("ema", ema)?;
        if let Some(f) = fine {
            if self.folder.has_state("fine") {
                self.folder.load_state("fine", f)?;
            }
        }
        self.folder.optimizer(&self.config.optim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::{adamw, OptimConfig};
    use crate::readout::ReadoutConfig;
    use crate::run::RunDir;
    use crate::seeker::{Batch, SeekerConfig};
    use burn::optim::GradientsParams;

    fn tiny(device: &Device) -> Seeker {
        let readout = ReadoutConfig::new(8, 2, 2, 3, 4)
            .with_film_hidden(8)
            .with_dim(16)
            .with_heads(4);
        SeekerConfig::new(readout, 2)
            .with_horizon(4)
            .with_down_dims(vec![8, 16])
            .with_task_proj_dim(4)
            .init(device)
    }

    /// A fixed batch (its own generator: the device's is shared by tests running in parallel).
    fn batch(device: &Device) -> Batch {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut r = |shape: [usize; 3]| {
            let v: Vec<f32> = (0..shape.iter().product::<usize>())
                .map(|_| rng.random_range(-1.5f32..1.5))
                .collect();
            Tensor::<1>::from_floats(v.as_slice(), device).reshape(shape)
        };
        Batch {
            tokens: r([3, 2, 4 * 8]).reshape([3, 2, 4, 8]),
            task: r([3, 1, 4]).reshape([3, 4]),
            state: r([3, 2, 3]),
            head_state: None,
            actions: r([3, 4, 2]),
            first_view: None,
        }
    }

    fn step(m: Seeker, opt: &mut ModuleOptimizer, b: &Batch) -> (Seeker, f32) {
        let scheduler = crate::scheduler::DdpmScheduler::new(
            crate::scheduler::NoiseSchedule::diffusion_policy(),
            100,
        );
        let (loss, _) = m
            .loss(
                crate::diffusion_head::Objective::Regression,
                b,
                None,
                &scheduler,
                1,
                &mut <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0),
            )
            .unwrap();
        let v = loss.clone().into_scalar::<f32>();
        let g = GradientsParams::from_grads(loss.backward(), &m);
        (opt.step(1e-2, m, g), v)
    }

    /// Every parameter redrawn from its own generator: `init` draws from the device's, which
    /// tests running in parallel share, so the starting point (and how far two runs' rounding
    /// drifts apart) would change from run to run.
    fn redrawn(m: Seeker, seed: u64) -> Seeker {
        use rand::{Rng, SeedableRng};
        struct Redraw(rand_chacha::ChaCha8Rng);
        impl burn::module::ModuleMapper for Redraw {
            fn map_float<const D: usize>(
                &mut self,
                p: burn::module::Param<Tensor<D>>,
            ) -> burn::module::Param<Tensor<D>> {
                p.map(|t| {
                    let shape = t.shape();
                    let v: Vec<f32> = (0..shape.num_elements())
                        .map(|_| self.0.random_range(-1.0f32..1.0))
                        .collect();
                    Tensor::<1>::from_floats(v.as_slice(), &t.device())
                        .reshape(shape)
                        .require_grad()
                })
            }
        }
        m.map(&mut Redraw(rand_chacha::ChaCha8Rng::seed_from_u64(seed)))
    }

    #[test]
    fn model_and_adamw_state_round_trip_through_burnpack() {
        let device = Device::flex().autodiff();
        let b = batch(&device);
        let mut m = redrawn(tiny(&device), 3);
        let mut opt = adamw(&OptimConfig::default());
        for _ in 0..3 {
            m = step(m, &mut opt, &b).0;
        }
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        let w = run.begin(3).unwrap();
        w.json("meta.json", &3).unwrap();
        w.state("coarse", &m).unwrap();
        w.optimizer(&opt).unwrap();
        let saved = crate::run::CheckpointDir::open(&w.commit(2, &[]).unwrap()).unwrap();
        let mut straight = (m, opt);
        let mut resumed = {
            let mut fresh = tiny(&device);
            saved.load_state("coarse", &mut fresh).unwrap();
            (fresh, saved.optimizer(&OptimConfig::default()).unwrap())
        };
        // Without the AdamW moments the second resumed step's loss differs by ~0.15 at this
        // rate; with them by ~2e-6 (release) to 2e-5 (debug) relative: loaded tensors are laid
        // out afresh, so sums round differently.
        let mut fresh_opt = adamw(&OptimConfig::default());
        let (probe, _) = step(resumed.0.clone(), &mut fresh_opt, &b);
        let (_, without_state) = step(probe, &mut fresh_opt, &b);
        let mut with_state = (straight.0.clone(), straight.1.clone());
        let (a1, _) = step(with_state.0, &mut with_state.1, &b);
        let (_, la1) = step(a1, &mut with_state.1, &b);
        assert_eq!(straight.1.to_record().len(), resumed.1.to_record().len());
        // 10× the tolerance of the equality checked below.
        assert!(
            (without_state - la1).abs() > 1e-3 * la1.abs().max(1.0),
            "the test cannot tell state from no state: {without_state} vs {la1}"
        );
        for k in 0..3 {
            let (a, la) = step(straight.0, &mut straight.1, &b);
            let (c, lc) = step(resumed.0, &mut resumed.1, &b);
            assert!(
                (la - lc).abs() <= 1e-4 * la.abs().max(1.0),
                "loss after {k} resumed steps: {la} vs {lc}"
            );
            straight.0 = a;
            resumed.0 = c;
        }
    }
}
