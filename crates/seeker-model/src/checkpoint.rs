//! A training run on disk.
//!
//! ```text
//! RUN/config.toml               the resolved experiment (every default written out)
//! RUN/metrics.jsonl             one JSON line per logged step
//! RUN/latest                    name of the newest complete checkpoint
//! RUN/checkpoint-000500/
//!     readout.safetensors       the EMA coarse readout: what `seeker extract` loads
//!     meta.json                 tokens it reads (backbone, weights SHA-256, grid), widths, step,
//!                               the task strings and their embeddings
//!     normalizers.json          min/max of actions and proprioception
//!     config.toml
//!     state/*.bpk               coarse, EMA, fine models and AdamW state, for --resume
//! ```
//! A checkpoint folder is written under a temporary name and renamed when complete, then
//! `latest` is replaced atomically; the two newest checkpoints are kept. The fine branch and
//! the action heads live only in `state/`: after training only the coarse readout is used.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use burn::store::{BurnpackStore, ModuleSnapshot, SafetensorsStore};
use seeker_data::atomic;
use seeker_data::{Dataset, Normalizers};
use seeker_vision::cache::FeatureCache;
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::error::{Result, SeekerError};
use crate::readout::Readout;
use crate::samples::TokenInfo;
use crate::seeker::Seeker;

pub const FORMAT: u32 = 1;

/// One task the run was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TaskEntry {
    pub task: String,
    /// The dataset's `env_name`, so `seeker extract` finds the task string of a dataset.
    pub env_name: Option<String>,
    pub embedding: Vec<f32>,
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

/// A finished checkpoint, opened for reading.
pub struct Checkpoint {
    pub dir: PathBuf,
    pub meta: CheckpointMeta,
    pub config: TrainConfig,
    pub normalizers: Normalizers,
}

fn store_err(path: &Path, e: impl std::fmt::Debug) -> SeekerError {
    SeekerError::file(path, format!("{e:?}"))
}

fn bpk(path: &Path) -> BurnpackStore {
    BurnpackStore::from_file(path)
        .overwrite(true)
        .auto_extension(false)
}

/// The checkpoint `latest` of a run names, if any.
pub fn latest(run_dir: &Path) -> Result<Option<PathBuf>> {
    let p = run_dir.join("latest");
    match std::fs::read_to_string(&p) {
        Ok(name) => Ok(Some(run_dir.join(name.trim()))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(SeekerError::file(&p, e.to_string())),
    }
}

/// Writes checkpoint `step` of the run atomically and points `latest` at it. Older checkpoints
/// are removed except the two newest and the last one before each trimming stage begins
/// (steps τ and 2τ), so the model before trimming can always be compared with the one after.
pub fn write(
    run_dir: &Path,
    meta: &CheckpointMeta,
    config: &TrainConfig,
    normalizers: &Normalizers,
    state: &TrainState<'_>,
) -> Result<PathBuf> {
    let name = format!("checkpoint-{:06}", meta.step);
    let target = run_dir.join(&name);
    let tmp = run_dir.join(format!(".{name}.partial"));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| SeekerError::file(&tmp, e.to_string()))?;
    }
    let io = |p: &Path, e: std::io::Error| SeekerError::file(p, e.to_string());
    std::fs::create_dir_all(tmp.join("state")).map_err(|e| io(&tmp, e))?;
    let readout_path = tmp.join("readout.safetensors");
    let mut store = SafetensorsStore::from_file(&readout_path).overwrite(true);
    state
        .ema
        .readout
        .save_into(&mut store)
        .map_err(|e| store_err(&readout_path, e))?;
    let text =
        serde_json::to_string_pretty(meta).map_err(|e| SeekerError::Invalid(e.to_string()))?;
    std::fs::write(tmp.join("meta.json"), text).map_err(|e| io(&tmp, e))?;
    std::fs::write(tmp.join("config.toml"), config.to_toml()).map_err(|e| io(&tmp, e))?;
    normalizers.save(&tmp.join("normalizers.json"))?;
    let models = [
        ("coarse", Some(state.coarse)),
        ("ema", Some(state.ema)),
        ("fine", state.fine),
    ];
    for (what, model) in models {
        if let Some(m) = model {
            let p = tmp.join("state").join(format!("{what}.bpk"));
            m.save_into(&mut bpk(&p)).map_err(|e| store_err(&p, e))?;
        }
    }
    let p = tmp.join("state").join("optim.bpk");
    state
        .optim
        .to_record()
        .save(&p)
        .map_err(|e| store_err(&p, e))?;
    if target.exists() {
        std::fs::remove_dir_all(&target).map_err(|e| io(&target, e))?;
    }
    std::fs::rename(&tmp, &target).map_err(|e| io(&target, e))?;
    atomic::write_bytes(&run_dir.join("latest"), name.as_bytes())?;
    let tau = config.trim.tau_steps;
    let stages: Vec<usize> = if tau > 0 { vec![tau, 2 * tau] } else { vec![] };
    prune(run_dir, 2, &stages)?;
    Ok(target)
}

/// Removes all but the `keep` newest checkpoints and, for each step in `stages`, the newest
/// checkpoint at or before it.
fn prune(run_dir: &Path, keep: usize, stages: &[usize]) -> Result<()> {
    let mut names: Vec<String> = std::fs::read_dir(run_dir)
        .map_err(|e| SeekerError::file(run_dir, e.to_string()))?
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| n.starts_with("checkpoint-"))
        .collect();
    names.sort();
    let step_of = |n: &str| n.trim_start_matches("checkpoint-").parse::<usize>().ok();
    let kept_for_stage: Vec<String> = stages
        .iter()
        .filter_map(|&s| {
            names
                .iter()
                .rfind(|n| step_of(n).is_some_and(|k| k <= s))
                .cloned()
        })
        .collect();
    let n = names.len();
    for old in names
        .into_iter()
        .take(n.saturating_sub(keep))
        .filter(|n| !kept_for_stage.contains(n))
    {
        let p = run_dir.join(old);
        std::fs::remove_dir_all(&p).map_err(|e| SeekerError::file(&p, e.to_string()))?;
    }
    Ok(())
}

impl Checkpoint {
    /// Opens a checkpoint folder, or the latest checkpoint of a run folder.
    pub fn open(path: &Path) -> Result<Self> {
        let dir = if path.join("meta.json").exists() {
            path.to_path_buf()
        } else {
            latest(path)?.ok_or_else(|| {
                SeekerError::file(
                    path,
                    "is neither a checkpoint (no meta.json) nor a run folder (no `latest`)",
                )
            })?
        };
        let mp = dir.join("meta.json");
        let text =
            std::fs::read_to_string(&mp).map_err(|e| SeekerError::file(&mp, e.to_string()))?;
        let meta: CheckpointMeta = serde_json::from_str(&text)
            .map_err(|e| SeekerError::file(&mp, format!("expected checkpoint meta JSON ({e})")))?;
        if meta.format != FORMAT {
            return Err(SeekerError::file(
                &mp,
                format!(
                    "checkpoint format {}, this build reads {FORMAT}",
                    meta.format
                ),
            ));
        }
        let config = TrainConfig::load(&dir.join("config.toml"))?;
        let normalizers = Normalizers::load(&dir.join("normalizers.json"))?;
        Ok(Checkpoint {
            dir,
            meta,
            config,
            normalizers,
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
    pub fn seeker_config(&self) -> crate::seeker::SeekerConfig {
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
        let mut readout = self.seeker_config().readout.init(device);
        let p = self.dir.join("readout.safetensors");
        if !p.exists() {
            return Err(SeekerError::file(
                &p,
                "missing; the checkpoint is incomplete",
            ));
        }
        let mut store = SafetensorsStore::from_file(&p);
        let applied = readout
            .load_from(&mut store)
            .map_err(|e| store_err(&p, e))?;
        if !applied.unused.is_empty() || !applied.missing.is_empty() || !applied.errors.is_empty() {
            return Err(SeekerError::file(
                &p,
                format!(
                    "does not fit the readout of meta.json: {} missing, {} unexpected, {} bad tensors",
                    applied.missing.len(),
                    applied.unused.len(),
                    applied.errors.len()
                ),
            ));
        }
        Ok(readout)
    }

    /// The task embedding for a dataset: by task string when given, else by `env_name`,
    /// else the only task.
    pub fn task(&self, task: Option<&str>, env_name: Option<&str>) -> Result<&TaskEntry> {
        let tasks = &self.meta.tasks;
        let found = match (task, env_name) {
            (Some(t), _) => tasks.iter().find(|e| e.task == t),
            (None, Some(env)) => tasks.iter().find(|e| e.env_name.as_deref() == Some(env)),
            (None, None) => None,
        };
        found
            .or((tasks.len() == 1).then(|| &tasks[0]))
            .ok_or_else(|| {
                SeekerError::file(
                    &self.dir,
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

    /// Loads the training state into freshly initialised models (same ParamIds as saved,
    /// so the optimizer state attaches to them).
    pub fn load_state(
        &self,
        coarse: &mut Seeker,
        ema: &mut Seeker,
        fine: Option<&mut Seeker>,
    ) -> Result<ModuleOptimizer> {
        let state = self.dir.join("state");
        let load = |m: &mut Seeker, what: &str| -> Result<()> {
            let p = state.join(format!("{what}.bpk"));
            if !p.exists() {
                return Err(SeekerError::file(
                    &p,
                    "missing; cannot resume from this checkpoint",
                ));
            }
            m.load_from(&mut bpk(&p)).map_err(|e| store_err(&p, e))?;
            Ok(())
        };
        load(coarse, "coarse")?;
        load(ema, "ema")?;
        if let Some(f) = fine {
            let p = state.join("fine.bpk");
            if p.exists() {
                f.load_from(&mut bpk(&p)).map_err(|e| store_err(&p, e))?;
            }
        }
        let p = state.join("optim.bpk");
        let record = burn::optim::OptimizerRecord::load(&p).map_err(|e| store_err(&p, e))?;
        Ok(crate::train::adamw(&self.config.optim).load_record(record))
    }
}

/// Number of parameters of a module.
pub fn parameters<M: Module>(m: &M) -> usize {
    m.num_params()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::readout::ReadoutConfig;
    use crate::seeker::{Batch, SeekerConfig};
    use crate::train::{adamw, OptimConfig};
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
            actions: r([3, 4, 2]),
            first_view: None,
        }
    }

    fn step(m: Seeker, opt: &mut ModuleOptimizer, b: &Batch) -> (Seeker, f32) {
        let (loss, _) = m.regression_loss(b, None);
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
        let (mp, op) = (dir.path().join("m.bpk"), dir.path().join("o.bpk"));
        m.save_into(&mut bpk(&mp)).unwrap();
        opt.to_record().save(&op).unwrap();
        let mut straight = (m, opt);
        let mut resumed = {
            let mut fresh = tiny(&device);
            fresh.load_from(&mut bpk(&mp)).unwrap();
            let rec = burn::optim::OptimizerRecord::load(&op).unwrap();
            (fresh, adamw(&OptimConfig::default()).load_record(rec))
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
