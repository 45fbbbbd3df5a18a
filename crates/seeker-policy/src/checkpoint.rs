//! What a policy checkpoint holds, in a run folder of `seeker_model::run`:
//!
//! ```text
//! checkpoint-NNNNNN/
//!     meta.json             the row, both views (camera, backbone, view, ROI source), widths
//!     config.toml           the experiment
//!     normalizers.json      actions and proprioception
//!     policy.safetensors    the EMA policy (what evaluation loads)
//!     state/                model, EMA and optimizer, for --resume
//! ```

use std::path::{Path, PathBuf};

use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use seeker_data::Normalizers;
use seeker_model::error::{Result, SeekerError};
use seeker_model::run::{CheckpointDir, RunDir};
use serde::{Deserialize, Serialize};

use crate::config::PolicyConfig;
use crate::policy::{DiffusionPolicy, DiffusionPolicyConfig};
use crate::samples::ViewInfo;

pub const FORMAT: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicyMeta {
    pub format: u32,
    pub step: usize,
    pub row: String,
    pub agentview: ViewInfo,
    pub eye_in_hand: ViewInfo,
    /// The datasets' `env_name`s (the tasks the policy was trained on).
    pub env_names: Vec<Option<String>>,
    pub state_keys: Vec<String>,
    pub state_dim: usize,
    pub action_dim: usize,
}

/// The models of a run in training.
pub struct TrainState<'a> {
    pub model: &'a DiffusionPolicy,
    pub ema: &'a DiffusionPolicy,
    pub optim: &'a ModuleOptimizer,
}

/// Writes checkpoint `meta.step` atomically and points `latest` at it (two kept).
pub fn write(
    run: &RunDir,
    meta: &PolicyMeta,
    config: &PolicyConfig,
    normalizers: &Normalizers,
    state: &TrainState<'_>,
) -> Result<PathBuf> {
    let toml = config.to_toml()?;
    let w = run.begin(meta.step)?;
    w.safetensors("policy.safetensors", state.ema)?;
    w.json("meta.json", meta)?;
    w.text("config.toml", &toml)?;
    w.normalizers(normalizers)?;
    w.state("model", state.model)?;
    w.state("ema", state.ema)?;
    w.optimizer(state.optim)?;
    w.commit(2, &[])
}

/// A finished policy checkpoint.
pub struct PolicyCheckpoint {
    pub dir: PathBuf,
    pub meta: PolicyMeta,
    pub config: PolicyConfig,
    pub normalizers: Normalizers,
    folder: CheckpointDir,
}

impl PolicyCheckpoint {
    /// A checkpoint folder, or the latest checkpoint of a run folder.
    pub fn open(path: &Path) -> Result<Self> {
        let folder = CheckpointDir::open(path)?;
        let meta: PolicyMeta = folder.json("meta.json", "a policy checkpoint's meta.json")?;
        if meta.format != FORMAT {
            return Err(SeekerError::file(
                folder.path("meta.json"),
                format!(
                    "policy checkpoint format {} (this build reads {FORMAT})",
                    meta.format
                ),
            ));
        }
        let config = PolicyConfig::load(&folder.path("config.toml"))?;
        let normalizers = folder.normalizers()?;
        Ok(PolicyCheckpoint {
            dir: folder.dir.clone(),
            meta,
            config,
            normalizers,
            folder,
        })
    }

    pub fn policy_config(&self) -> DiffusionPolicyConfig {
        let a = &self.meta.agentview;
        self.config
            .policy_config(a.dim, a.grid, self.meta.state_dim, self.meta.action_dim)
    }

    /// The EMA policy, for evaluation.
    pub fn policy(&self, device: &Device) -> Result<DiffusionPolicy> {
        let model = self.policy_config().init(device);
        self.folder
            .load_safetensors("policy.safetensors", model, "policy of this config")
    }

    /// Loads the training state into freshly initialised models; returns the optimizer.
    pub fn load_state(
        &self,
        model: &mut DiffusionPolicy,
        ema: &mut DiffusionPolicy,
    ) -> Result<ModuleOptimizer> {
        self.folder.load_state("model", model)?;
        self.folder.load_state("ema", ema)?;
        self.folder.optimizer(&self.config.optim)
    }
}
