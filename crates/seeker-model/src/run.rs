//! A training run on disk, for any model: the folder layout, atomic checkpoints, resuming and
//! the metrics log. Seeker's trainer is its first user ([`crate::checkpoint`] adds what a
//! Seeker checkpoint holds); a policy trainer uses the same folder.
//!
//! ```text
//! RUN/config.toml               the resolved experiment (every default written out)
//! RUN/metrics.jsonl             one JSON line per logged step (a `step` field in each)
//! RUN/latest                    name of the newest complete checkpoint
//! RUN/checkpoint-000500/
//!     meta.json                 what the model reads and its widths (the user's type)
//!     config.toml               the experiment again, so the folder stands alone
//!     normalizers.json          min/max of actions and proprioception
//!     *.safetensors             what inference loads (e.g. the EMA readout)
//!     state/*.bpk               models and optimizer state, for --resume
//! ```
//! A checkpoint folder is written under a temporary name and renamed when complete, then
//! `latest` is replaced atomically, then old checkpoints are pruned: a crash never leaves a
//! half checkpoint that looks whole.

use std::io::Write;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::{BurnpackStore, ModuleSnapshot, SafetensorsStore};
use seeker_data::{atomic, Normalizers};
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::error::{Result, SeekerError};
use crate::optim::{adamw, OptimConfig};

fn store_err(path: &Path, e: impl std::fmt::Debug) -> SeekerError {
    SeekerError::file(path, format!("{e:?}"))
}

fn io_err(path: &Path, e: std::io::Error) -> SeekerError {
    SeekerError::file(path, e.to_string())
}

fn bpk(path: &Path) -> BurnpackStore {
    BurnpackStore::from_file(path)
        .overwrite(true)
        .auto_extension(false)
}

/// A run folder.
#[derive(Debug, Clone)]
pub struct RunDir {
    pub dir: PathBuf,
}

impl RunDir {
    pub fn new(dir: impl Into<PathBuf>) -> Self {
        RunDir { dir: dir.into() }
    }

    /// The checkpoint `latest` names, if any.
    pub fn latest(&self) -> Result<Option<PathBuf>> {
        latest(&self.dir)
    }

    /// Where a run starts: `None` for a new run, the checkpoint to continue with `resume`.
    /// A folder that already holds a run is refused without `resume`.
    pub fn start(&self, resume: bool) -> Result<Option<CheckpointDir>> {
        match (resume, self.latest()?) {
            (true, Some(p)) => Ok(Some(CheckpointDir::open(&p)?)),
            (false, Some(p)) => Err(SeekerError::file(
                &self.dir,
                format!(
                    "already holds a run (latest {}); pass --resume to continue it or choose another run_dir",
                    p.display()
                ),
            )),
            (_, None) => Ok(None),
        }
    }

    /// Writes the resolved experiment to `RUN/config.toml` (atomically).
    pub fn write_config(&self, toml: &str) -> Result<()> {
        std::fs::create_dir_all(&self.dir).map_err(|e| io_err(&self.dir, e))?;
        atomic::write_bytes(&self.dir.join("config.toml"), toml.as_bytes())?;
        Ok(())
    }

    /// Starts checkpoint `step`: an empty temporary folder (with `state/`) to fill.
    pub fn begin(&self, step: usize) -> Result<CheckpointWriter> {
        let name = format!("checkpoint-{step:06}");
        let tmp = self.dir.join(format!(".{name}.partial"));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| io_err(&tmp, e))?;
        }
        std::fs::create_dir_all(tmp.join("state")).map_err(|e| io_err(&tmp, e))?;
        Ok(CheckpointWriter {
            run: self.dir.clone(),
            name,
            tmp,
        })
    }

    /// The metrics log, opened for appending after dropping the lines of steps ≥ `step`
    /// (a resumed run writes them again).
    pub fn metrics(&self, step: usize) -> Result<MetricsLog> {
        let path = self.dir.join("metrics.jsonl");
        std::fs::create_dir_all(&self.dir).map_err(|e| io_err(&self.dir, e))?;
        truncate_metrics(&path, step)?;
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(|e| io_err(&path, e))?;
        Ok(MetricsLog { path, file })
    }
}

/// The checkpoint `latest` of a run folder names, if any.
pub fn latest(run_dir: &Path) -> Result<Option<PathBuf>> {
    let p = run_dir.join("latest");
    match std::fs::read_to_string(&p) {
        Ok(name) => Ok(Some(run_dir.join(name.trim()))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(io_err(&p, e)),
    }
}

/// A checkpoint being written (in its temporary folder until [`CheckpointWriter::commit`]).
pub struct CheckpointWriter {
    run: PathBuf,
    name: String,
    tmp: PathBuf,
}

impl CheckpointWriter {
    /// A file of the checkpoint being written.
    pub fn path(&self, file: &str) -> PathBuf {
        self.tmp.join(file)
    }

    pub fn json<T: Serialize>(&self, file: &str, value: &T) -> Result<()> {
        let p = self.path(file);
        let text = serde_json::to_string_pretty(value)
            .map_err(|e| SeekerError::file(&p, format!("cannot serialise: {e}")))?;
        std::fs::write(&p, text).map_err(|e| io_err(&p, e))
    }

    pub fn text(&self, file: &str, text: &str) -> Result<()> {
        let p = self.path(file);
        std::fs::write(&p, text).map_err(|e| io_err(&p, e))
    }

    pub fn normalizers(&self, n: &Normalizers) -> Result<()> {
        n.save(&self.path("normalizers.json"))?;
        Ok(())
    }

    /// A model's parameters as safetensors under their module paths (what inference loads).
    pub fn safetensors<M: Module>(&self, file: &str, model: &M) -> Result<()> {
        let p = self.path(file);
        let mut store = SafetensorsStore::from_file(&p).overwrite(true);
        model.save_into(&mut store).map_err(|e| store_err(&p, e))
    }

    /// A model's whole state as `state/<name>.bpk`, for resuming.
    pub fn state<M: Module>(&self, name: &str, model: &M) -> Result<()> {
        let p = self.tmp.join("state").join(format!("{name}.bpk"));
        model.save_into(&mut bpk(&p)).map_err(|e| store_err(&p, e))
    }

    /// The optimizer's state as `state/optim.bpk`.
    pub fn optimizer(&self, optim: &ModuleOptimizer) -> Result<()> {
        let p = self.tmp.join("state").join("optim.bpk");
        optim.to_record().save(&p).map_err(|e| store_err(&p, e))
    }

    /// Renames the folder into place, points `latest` at it, and removes older checkpoints
    /// except the `keep` newest and, for each step in `protect`, the newest at or before it.
    pub fn commit(self, keep: usize, protect: &[usize]) -> Result<PathBuf> {
        let target = self.run.join(&self.name);
        if target.exists() {
            std::fs::remove_dir_all(&target).map_err(|e| io_err(&target, e))?;
        }
        std::fs::rename(&self.tmp, &target).map_err(|e| io_err(&target, e))?;
        atomic::write_bytes(&self.run.join("latest"), self.name.as_bytes())?;
        prune(&self.run, keep, protect)?;
        Ok(target)
    }
}

/// Removes all but the `keep` newest checkpoints and, for each step in `protect`, the newest
/// checkpoint at or before it.
fn prune(run_dir: &Path, keep: usize, protect: &[usize]) -> Result<()> {
    let mut names: Vec<String> = std::fs::read_dir(run_dir)
        .map_err(|e| io_err(run_dir, e))?
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().into_string().ok())
        .filter(|n| n.starts_with("checkpoint-"))
        .collect();
    names.sort();
    let step_of = |n: &str| n.trim_start_matches("checkpoint-").parse::<usize>().ok();
    let kept_for_stage: Vec<String> = protect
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
        std::fs::remove_dir_all(&p).map_err(|e| io_err(&p, e))?;
    }
    Ok(())
}

/// A finished checkpoint folder, opened for reading.
#[derive(Debug, Clone)]
pub struct CheckpointDir {
    pub dir: PathBuf,
}

impl CheckpointDir {
    /// A checkpoint folder (it has `meta.json`), or the latest checkpoint of a run folder.
    pub fn open(path: &Path) -> Result<Self> {
        if path.join("meta.json").exists() {
            return Ok(CheckpointDir {
                dir: path.to_path_buf(),
            });
        }
        let dir = latest(path)?.ok_or_else(|| {
            SeekerError::file(
                path,
                "is neither a checkpoint (no meta.json) nor a run folder (no `latest`)",
            )
        })?;
        Ok(CheckpointDir { dir })
    }

    pub fn path(&self, file: &str) -> PathBuf {
        self.dir.join(file)
    }

    /// A JSON file of the checkpoint; `what` names the expected content in the error.
    pub fn json<T: DeserializeOwned>(&self, file: &str, what: &str) -> Result<T> {
        let p = self.path(file);
        let text = std::fs::read_to_string(&p).map_err(|e| io_err(&p, e))?;
        serde_json::from_str(&text)
            .map_err(|e| SeekerError::file(&p, format!("expected {what} ({e})")))
    }

    pub fn normalizers(&self) -> Result<Normalizers> {
        Ok(Normalizers::load(&self.path("normalizers.json"))?)
    }

    /// Loads `file` (safetensors) into `model`; every tensor must fit, none may be missing.
    pub fn load_safetensors<M: Module>(&self, file: &str, mut model: M, what: &str) -> Result<M> {
        let p = self.path(file);
        if !p.exists() {
            return Err(SeekerError::file(
                &p,
                "missing; the checkpoint is incomplete",
            ));
        }
        let mut store = SafetensorsStore::from_file(&p);
        let applied = model.load_from(&mut store).map_err(|e| store_err(&p, e))?;
        if !applied.unused.is_empty() || !applied.missing.is_empty() || !applied.errors.is_empty() {
            return Err(SeekerError::file(
                &p,
                format!(
                    "does not fit the {what}: {} missing, {} unexpected, {} bad tensors",
                    applied.missing.len(),
                    applied.unused.len(),
                    applied.errors.len()
                ),
            ));
        }
        Ok(model)
    }

    /// Whether `state/<name>.bpk` exists.
    pub fn has_state(&self, name: &str) -> bool {
        self.dir.join("state").join(format!("{name}.bpk")).exists()
    }

    /// Loads `state/<name>.bpk` into `model` (freshly initialised, so its ParamIds are the
    /// ones the optimizer state refers to).
    pub fn load_state<M: Module>(&self, name: &str, model: &mut M) -> Result<()> {
        let p = self.dir.join("state").join(format!("{name}.bpk"));
        if !p.exists() {
            return Err(SeekerError::file(
                &p,
                "missing; cannot resume from this checkpoint",
            ));
        }
        model
            .load_from(&mut bpk(&p))
            .map_err(|e| store_err(&p, e))?;
        Ok(())
    }

    /// DP's AdamW with the saved state.
    pub fn optimizer(&self, cfg: &OptimConfig) -> Result<ModuleOptimizer> {
        let p = self.dir.join("state").join("optim.bpk");
        let record = burn::optim::OptimizerRecord::load(&p).map_err(|e| store_err(&p, e))?;
        Ok(adamw(cfg).load_record(record))
    }
}

/// Refuses to resume a run with another experiment than its checkpoint's (`dir`): only the
/// total step count may change, which `align` copies from `given` into the saved config.
pub fn check_resume<T: PartialEq + Clone + Serialize>(
    saved: &T,
    given: &T,
    dir: &Path,
    align: impl FnOnce(&mut T, &T),
) -> Result<()> {
    let mut saved = saved.clone();
    align(&mut saved, given);
    if saved != *given {
        let (a, b) = (serde_json::to_value(&saved), serde_json::to_value(given));
        let mut diffs = Vec::new();
        if let (Ok(a), Ok(b)) = (&a, &b) {
            differing_keys(a, b, String::new(), &mut diffs);
        }
        let shown: Vec<String> = diffs.iter().take(3).cloned().collect();
        return Err(SeekerError::file(
            dir.join("config.toml"),
            format!(
                "differs from the config given{} (only schedule.steps may change on --resume)",
                if shown.is_empty() {
                    String::new()
                } else {
                    format!(": {}", shown.join("; "))
                }
            ),
        ));
    }
    Ok(())
}

/// The dotted keys where two JSON values differ, as `key: saved A, given B`.
fn differing_keys(a: &serde_json::Value, b: &serde_json::Value, at: String, out: &mut Vec<String>) {
    use serde_json::Value;
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            let mut keys: Vec<&String> = x.keys().chain(y.keys()).collect();
            keys.sort();
            keys.dedup();
            for k in keys {
                let path = if at.is_empty() {
                    k.clone()
                } else {
                    format!("{at}.{k}")
                };
                match (x.get(k), y.get(k)) {
                    (Some(va), Some(vb)) => differing_keys(va, vb, path, out),
                    (va, vb) => out.push(format!(
                        "{path}: saved {}, given {}",
                        va.map_or("nothing".into(), |v| v.to_string()),
                        vb.map_or("nothing".into(), |v| v.to_string())
                    )),
                }
            }
        }
        _ if a != b => out.push(format!("{at}: saved {a}, given {b}")),
        _ => {}
    }
}

/// `RUN/metrics.jsonl`, appended one JSON line per logged step.
pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    pub fn append<T: Serialize>(&mut self, line: &T) -> Result<String> {
        let text = serde_json::to_string(line)
            .map_err(|e| SeekerError::file(&self.path, format!("cannot serialise: {e}")))?;
        writeln!(self.file, "{text}").map_err(|e| io_err(&self.path, e))?;
        Ok(text)
    }
}

/// Keeps the lines of a metrics log whose `step` is below `step`.
fn truncate_metrics(path: &Path, step: usize) -> Result<()> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(io_err(path, e)),
    };
    let kept: Vec<&str> = text
        .lines()
        .filter(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .and_then(|v| v.get("step").and_then(|s| s.as_u64()))
                .is_some_and(|s| (s as usize) < step)
        })
        .collect();
    let mut out = kept.join("\n");
    if !out.is_empty() {
        out.push('\n');
    }
    atomic::write_bytes(path, out.as_bytes())?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LinearConfig;
    use burn::prelude::*;

    /// A checkpoint's optimizer state resumes exactly, for parameters of every rank (the U-Net's
    /// convolutions are rank 3): one step after resuming equals one step without stopping.
    #[test]
    fn a_resumed_optimizer_takes_the_same_step() {
        use burn::nn::conv::{Conv1d, Conv1dConfig};
        #[derive(Module, Debug)]
        struct Net {
            conv: Conv1d,
            linear: burn::nn::Linear,
        }
        let init = |device: &Device| Net {
            conv: Conv1dConfig::new(2, 3, 3).init(device),
            linear: LinearConfig::new(3, 2).init(device),
        };
        let device = crate::device::training();
        let cfg = crate::optim::OptimConfig::default();
        let x = Tensor::<3>::from_floats([[[1.0, -2.0, 0.5, 0.2], [0.3, 0.1, -1.0, 0.7]]], &device);
        let loss = |m: &Net| {
            let h = m.conv.forward(x.clone()).mean_dim(2).flatten::<2>(1, 2);
            m.linear.forward(h).powi_scalar(2).mean()
        };
        let step = |optim: &mut ModuleOptimizer, m: Net| {
            let mut g = loss(&m).backward();
            crate::optim::apply(optim, 1e-2, m, &mut g)
        };
        let values = |m: &Net| {
            let mut v = m.conv.weight.val().into_data().try_to_vec::<f32>().unwrap();
            v.extend(
                m.linear
                    .weight
                    .val()
                    .into_data()
                    .try_to_vec::<f32>()
                    .unwrap(),
            );
            v
        };
        let mut model = crate::optim::materialise(init(&device));
        let mut optim = crate::optim::adamw(&cfg);
        for _ in 0..3 {
            model = step(&mut optim, model);
        }
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path().join("run"));
        let w = run.begin(3).unwrap();
        w.json("meta.json", &serde_json::json!({ "step": 3 }))
            .unwrap();
        w.state("model", &model).unwrap();
        w.optimizer(&optim).unwrap();
        w.commit(2, &[]).unwrap();
        let ckpt = run.start(true).unwrap().unwrap();
        let mut fresh = init(&device);
        ckpt.load_state("model", &mut fresh).unwrap();
        let mut resumed = ckpt.optimizer(&cfg).unwrap();
        assert_eq!(values(&fresh), values(&model));
        let a = step(&mut optim, model);
        let b = step(&mut resumed, fresh);
        assert_eq!(values(&a), values(&b));
    }

    #[test]
    fn checkpoints_are_atomic_pruned_and_resumable() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path().join("run"));
        assert!(run.start(false).unwrap().is_none(), "a new run");
        let device = Device::flex();
        let model = crate::optim::materialise(LinearConfig::new(3, 2).init(&device));
        for step in [100, 200, 300, 400] {
            let w = run.begin(step).unwrap();
            w.json("meta.json", &serde_json::json!({ "step": step }))
                .unwrap();
            w.state("model", &model).unwrap();
            w.safetensors("model.safetensors", &model).unwrap();
            w.commit(2, &[150]).unwrap();
        }
        let mut names: Vec<String> = std::fs::read_dir(&run.dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .filter(|n| n.starts_with("checkpoint-"))
            .collect();
        names.sort();
        // the two newest and the newest at or before the protected step 150
        assert_eq!(
            names,
            [
                "checkpoint-000100",
                "checkpoint-000300",
                "checkpoint-000400"
            ]
        );
        let err = run.start(false).unwrap_err().to_string();
        assert!(err.contains("--resume"), "{err}");
        let ckpt = run.start(true).unwrap().unwrap();
        assert!(ckpt.dir.ends_with("checkpoint-000400"));
        let meta: serde_json::Value = ckpt.json("meta.json", "meta").unwrap();
        assert_eq!(meta["step"], 400);
        let mut fresh = LinearConfig::new(3, 2).init(&device);
        ckpt.load_state("model", &mut fresh).unwrap();
        assert_eq!(
            fresh.weight.val().into_data().try_to_vec::<f32>().unwrap(),
            model.weight.val().into_data().try_to_vec::<f32>().unwrap()
        );
        let wrong = LinearConfig::new(4, 2).init(&device);
        let err = ckpt
            .load_safetensors("model.safetensors", wrong, "linear layer")
            .unwrap_err()
            .to_string();
        assert!(err.contains("model.safetensors"), "{err}");
        assert!(ckpt.load_state("nothing", &mut fresh).is_err());
    }

    #[test]
    fn a_resumed_run_drops_the_metrics_it_writes_again() {
        let dir = tempfile::tempdir().unwrap();
        let run = RunDir::new(dir.path());
        let mut log = run.metrics(0).unwrap();
        for step in 0..5 {
            log.append(&serde_json::json!({ "step": step, "loss": 1.0 }))
                .unwrap();
        }
        drop(log);
        let mut log = run.metrics(3).unwrap();
        log.append(&serde_json::json!({ "step": 3, "loss": 0.5 }))
            .unwrap();
        let text = std::fs::read_to_string(dir.path().join("metrics.jsonl")).unwrap();
        let steps: Vec<u64> = text
            .lines()
            .map(|l| {
                serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                    .as_u64()
                    .unwrap()
            })
            .collect();
        assert_eq!(steps, [0, 1, 2, 3]);
    }
}
