//! The experiment file of `seeker train` (TOML). Every default is the paper's or Diffusion
//! Policy's; `configs/seeker.toml` spells them out. Unknown keys are refused, so a typo never
//! silently falls back to a default.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use crate::diffusion_head::Objective;
pub use crate::error::ConfigError;
pub use crate::optim::OptimConfig;
use crate::readout::ReadoutConfig;
use crate::roi::RoiConfig;
use crate::seeker::SeekerConfig;

/// One task's demonstrations: the robomimic file, its feature cache and the task string the
/// text encoder embeds (it only identifies the task). Without `features`, the tokens are
/// computed every step from the stored frames with the `[pixels]` backbone.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    pub path: PathBuf,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub features: Option<PathBuf>,
    pub task: String,
    /// With `[first_view]`: the feature cache of the first view's camera for this dataset,
    /// from which the frozen first-view Seeker's contexts are computed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub first_view_features: Option<PathBuf>,
}

/// Sequential multi-view training (§4): a Seeker for another camera (e.g. the eye-in-hand
/// view) whose action head is also conditioned on the context `C̃` of an earlier, frozen
/// Seeker of the first view, computed once per frame from its centre view and cached. The
/// first view's Seeker is not retrained, so cameras can be added one at a time.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FirstViewSection {
    /// The first view's run (or one of its checkpoints); unset: a single-view Seeker.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub checkpoint: Option<PathBuf>,
}

/// Training from pixels (datasets without `features`): every step embeds its frames with the
/// frozen backbone, after a fresh random 224 crop (of 240) and Random Overlay (α 0.6, p 0.5,
/// §4), the augmentations the cache stores a fixed K of.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PixelSection {
    /// dinov3-vits16 (the paper's) | dinov3-vitb16 | dinov2-vits14 | dinov2-vits14-reg |
    /// efficientnet-lite0 (the one whose weights this machine has).
    pub backbone: String,
    /// The backbone's safetensors.
    pub weights: PathBuf,
    /// Camera whose `obs/<camera>_image` frames are embedded.
    pub camera: String,
    /// Folder of overlay textures; empty: 64 procedural ones (as `seeker features`).
    pub textures: PathBuf,
    pub overlay_alpha: f32,
    pub overlay_prob: f32,
}

impl Default for PixelSection {
    fn default() -> Self {
        PixelSection {
            backbone: "efficientnet-lite0".into(),
            weights: PathBuf::from("weights/efficientnet-lite0.safetensors"),
            camera: "agentview".into(),
            textures: PathBuf::new(),
            overlay_alpha: 0.6,
            overlay_prob: 0.5,
        }
    }
}

/// The readout and its head.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelSection {
    pub dim: usize,
    pub heads: usize,
    pub steps: usize,
    pub film_hidden: usize,
    pub position_embedding: bool,
    pub horizon: usize,
    pub n_obs: usize,
    pub task_proj_dim: usize,
    /// The U-Net's channel widths; DP's are [256, 512, 1024].
    pub down_dims: Vec<usize>,
    /// Add the end-effector rotation (quaternion) to Seeker's query (off in the paper).
    pub rotation: bool,
    pub objective: Objective,
    /// Candidates per example for IMLE.
    pub imle_samples: usize,
    /// Train both branches with the last round's context pooled only from the tokens inside
    /// the ROI box (straight through; `Readout::set_bottleneck`). Off in the paper.
    pub box_bottleneck: bool,
}

impl Default for ModelSection {
    fn default() -> Self {
        ModelSection {
            dim: 384,
            heads: 6,
            steps: 2,
            film_hidden: 256,
            position_embedding: true,
            horizon: 16,
            n_obs: 2,
            task_proj_dim: 64,
            down_dims: vec![256, 512, 1024],
            rotation: false,
            objective: Objective::Diffusion,
            imle_samples: 8,
            box_bottleneck: false,
        }
    }
}

/// Length of the run and its bookkeeping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScheduleSection {
    /// Optimizer steps in all.
    pub steps: usize,
    pub seed: u64,
    /// Train on the cache's augmented views (random crop + Random Overlay); view 0 only if false.
    pub augmented_views: bool,
    pub log_every: usize,
    pub checkpoint_every: usize,
}

impl Default for ScheduleSection {
    fn default() -> Self {
        ScheduleSection {
            steps: 20_000,
            seed: 0,
            augmented_views: true,
            log_every: 50,
            checkpoint_every: 1_000,
        }
    }
}

/// Coarse-to-fine attention trimming (App. A.2) with stage stride τ in optimizer steps
/// (the paper counts epochs; steps make runs of any dataset size comparable). 0 turns it off.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrimSection {
    pub tau_steps: usize,
    /// Weight of `L_trim` in the total loss.
    pub weight: f64,
    /// Steps over which the weight rises linearly from 0 to `weight` after 2τ (0: at once,
    /// as in the paper).
    pub ramp_steps: usize,
    /// The fine box is grown one cell per side until it holds at least this many cells
    /// (0: no floor, as in the paper). Guards the trimming loop against collapsing onto one
    /// patch (docs/decisions.md).
    pub min_box_cells: usize,
    /// Leave a frame out of `L_trim` once its coarse top-p box lies inside its fine box (the
    /// paper: trimming "tightens the coarse ROI until it largely overlaps the fine ROI");
    /// false: every frame, always.
    pub stop_when_inside: bool,
    /// Leave a frame out of `L_trim` while its coarse top-p box holds at most this many cells
    /// (0: never). Bounds the coarse box the way `min_box_cells` bounds the fine one.
    pub stop_below_cells: usize,
}

impl TrimSection {
    /// The trimming weight at `step` (0 before 2τ).
    pub fn weight_at(&self, step: usize) -> f64 {
        let start = 2 * self.tau_steps;
        if self.tau_steps == 0 || step < start {
            return 0.0;
        }
        if self.ramp_steps == 0 {
            return self.weight;
        }
        self.weight * ((step - start + 1) as f64 / self.ramp_steps as f64).min(1.0)
    }
}

impl Default for TrimSection {
    fn default() -> Self {
        TrimSection {
            tau_steps: 0,
            weight: 1.0,
            ramp_steps: 0,
            min_box_cells: 0,
            stop_when_inside: false,
            stop_below_cells: 0,
        }
    }
}

/// ROI extraction (§5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RoiSection {
    pub top_p: f32,
    pub drop_heads: usize,
}

impl Default for RoiSection {
    fn default() -> Self {
        let d = RoiConfig::default();
        RoiSection {
            top_p: d.top_p,
            drop_heads: d.drop_heads,
        }
    }
}

impl RoiSection {
    pub fn config(&self) -> RoiConfig {
        RoiConfig {
            top_p: self.top_p,
            drop_heads: self.drop_heads,
        }
    }
}

/// A whole `seeker train` experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// Where checkpoints, `metrics.jsonl` and the resolved config go.
    pub run_dir: PathBuf,
    /// all-MiniLM-L6-v2 folder (model.safetensors, tokenizer.json, config.json).
    pub text_encoder: PathBuf,
    pub datasets: Vec<DatasetSpec>,
    pub model: ModelSection,
    pub optim: OptimConfig,
    pub schedule: ScheduleSection,
    pub trim: TrimSection,
    pub roi: RoiSection,
    pub pixels: PixelSection,
    pub first_view: FirstViewSection,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            run_dir: PathBuf::from("runs/seeker"),
            text_encoder: PathBuf::from("weights/all-MiniLM-L6-v2"),
            datasets: Vec::new(),
            model: ModelSection::default(),
            optim: OptimConfig::default(),
            schedule: ScheduleSection::default(),
            trim: TrimSection::default(),
            roi: RoiSection::default(),
            pixels: PixelSection::default(),
            first_view: FirstViewSection::default(),
        }
    }
}

impl TrainConfig {
    /// Reads a TOML file; relative paths inside it are taken relative to the working directory.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        crate::error::load_toml(path, TrainConfig::validate)
    }

    /// The config as TOML, every default written out (what a run folder records).
    pub fn to_toml(&self) -> Result<String, ConfigError> {
        crate::error::to_toml(self, &self.run_dir)
    }

    /// Checks what serde cannot: ranges and the relations between fields.
    pub fn validate(&self) -> Result<(), String> {
        let m = &self.model;
        if self.datasets.is_empty() {
            return Err("no [[datasets]]: give at least one (path, features, task)".into());
        }
        if m.heads == 0 || !m.dim.is_multiple_of(m.heads) {
            return Err(format!(
                "model.dim {} must be a multiple of model.heads {}",
                m.dim, m.heads
            ));
        }
        if m.heads <= self.roi.drop_heads {
            return Err(format!(
                "model.heads {} must exceed roi.drop_heads {}",
                m.heads, self.roi.drop_heads
            ));
        }
        if m.n_obs == 0 || m.horizon < m.n_obs || m.down_dims.is_empty() {
            return Err("model: need n_obs >= 1, horizon >= n_obs and down_dims non-empty".into());
        }
        // The U-Net halves the horizon at every level but the last.
        let halvings = m.down_dims.len() - 1;
        if !m.horizon.is_multiple_of(1 << halvings) {
            return Err(format!(
                "model.horizon {} must be divisible by 2^{halvings} for {} U-Net levels",
                m.horizon,
                m.down_dims.len()
            ));
        }
        if !(self.roi.top_p > 0.0 && self.roi.top_p <= 1.0) {
            return Err(format!(
                "roi.top_p must be in (0, 1], found {}",
                self.roi.top_p
            ));
        }
        if self.optim.batch_size == 0 || self.schedule.steps == 0 {
            return Err("optim.batch_size and schedule.steps must be at least 1".into());
        }
        let cached = self
            .datasets
            .iter()
            .filter(|d| d.features.is_some())
            .count();
        if cached != 0 && cached != self.datasets.len() {
            return Err(format!(
                "datasets: {cached} of {} have `features`; give every dataset a feature cache or none (then all train from pixels with [pixels])",
                self.datasets.len()
            ));
        }
        if self.first_view.checkpoint.is_some() {
            if let Some(d) = self
                .datasets
                .iter()
                .find(|d| d.first_view_features.is_none())
            {
                return Err(format!(
                    "datasets: {} has no first_view_features; [first_view] needs the first camera's feature cache of every dataset",
                    d.path.display()
                ));
            }
        }
        if !(self.trim.weight.is_finite() && self.trim.weight >= 0.0) {
            return Err(format!(
                "trim.weight must be a finite number >= 0, found {}",
                self.trim.weight
            ));
        }
        if m.objective == Objective::Imle && m.imle_samples == 0 {
            return Err("model.imle_samples must be at least 1".into());
        }
        Ok(())
    }

    /// Width of Seeker's proprioception: eef translation (3) + gripper (2) [+ rotation (4)].
    pub fn state_dim(&self) -> usize {
        if self.model.rotation {
            9
        } else {
            5
        }
    }

    /// The model for tokens of width `token_dim` on a `grid`, task embeddings of `task_dim`.
    pub fn seeker_config(
        &self,
        token_dim: usize,
        grid: (usize, usize),
        task_dim: usize,
        action_dim: usize,
        first_view_dim: usize,
    ) -> SeekerConfig {
        let m = &self.model;
        let readout = ReadoutConfig::new(token_dim, grid.0, grid.1, self.state_dim(), task_dim)
            .with_dim(m.dim)
            .with_heads(m.heads)
            .with_steps(m.steps)
            .with_film_hidden(m.film_hidden)
            .with_position_embedding(m.position_embedding);
        SeekerConfig::new(readout, action_dim)
            .with_horizon(m.horizon)
            .with_n_obs(m.n_obs)
            .with_task_proj_dim(m.task_proj_dim)
            .with_down_dims(m.down_dims.clone())
            .with_first_view_dim(first_view_dim)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_and_unknown_keys_are_refused() {
        let text = "[[datasets]]\npath = \"a.hdf5\"\nfeatures = \"a.features\"\ntask = \"stack\"\n";
        let cfg: TrainConfig = toml::from_str(text).unwrap();
        assert_eq!(
            (cfg.model.dim, cfg.model.heads, cfg.model.steps),
            (384, 6, 2)
        );
        assert_eq!((cfg.model.horizon, cfg.model.n_obs), (16, 2));
        assert_eq!(cfg.model.objective, Objective::Diffusion);
        assert_eq!((cfg.roi.top_p, cfg.roi.drop_heads), (0.8, 2));
        assert_eq!(cfg.optim, OptimConfig::default());
        cfg.validate().unwrap();
        let back: TrainConfig = toml::from_str(&cfg.to_toml().unwrap()).unwrap();
        assert_eq!(back, cfg);
        assert!(toml::from_str::<TrainConfig>("[model]\nwidth = 3\n").is_err());
        let flow: TrainConfig =
            toml::from_str(&format!("{text}[model]\nobjective = \"flow_matching\"\n")).unwrap();
        assert_eq!(flow.model.objective, Objective::FlowMatching);
    }

    #[test]
    fn validation_names_the_field() {
        let mut cfg = TrainConfig {
            datasets: vec![DatasetSpec {
                path: "a".into(),
                features: Some("b".into()),
                task: "t".into(),
                first_view_features: None,
            }],
            ..TrainConfig::default()
        };
        cfg.model.heads = 5;
        assert!(cfg.validate().unwrap_err().contains("model.dim"));
        cfg.model.heads = 6;
        cfg.model.horizon = 10;
        assert!(cfg.validate().unwrap_err().contains("model.horizon"));
        cfg.model.horizon = 16;
        cfg.trim.weight = f64::NAN;
        assert!(cfg.validate().unwrap_err().contains("trim.weight"));
        cfg.trim.weight = 1.0;
        cfg.first_view.checkpoint = Some("runs/agentview".into());
        assert!(cfg.validate().unwrap_err().contains("first_view_features"));
        cfg.first_view.checkpoint = None;
        cfg.datasets.clear();
        assert!(cfg.validate().unwrap_err().contains("datasets"));
    }
    #[test]
    fn the_trimming_weight_starts_at_two_tau_and_ramps() {
        let mut t = TrimSection {
            tau_steps: 10,
            weight: 0.5,
            ..TrimSection::default()
        };
        assert_eq!(t.weight_at(19), 0.0);
        assert_eq!(t.weight_at(20), 0.5, "no ramp: the full weight at 2τ");
        t.ramp_steps = 4;
        let w: Vec<f64> = (19..26).map(|s| t.weight_at(s)).collect();
        assert_eq!(w, [0.0, 0.125, 0.25, 0.375, 0.5, 0.5, 0.5]);
        t.tau_steps = 0;
        assert_eq!(t.weight_at(100), 0.0, "trimming off");
    }

    #[test]
    fn every_shipped_config_loads_and_validates() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let mut seen = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let p = entry.unwrap().path();
            if p.extension().is_some_and(|e| e == "toml") {
                // load() parses with unknown keys refused, then validates.
                TrainConfig::load(&p).unwrap_or_else(|e| panic!("{e}"));
                seen += 1;
            }
        }
        assert!(seen >= 3, "configs/ holds {seen} experiment files");
    }

    #[test]
    fn the_shipped_config_loads_with_the_papers_values() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/seeker.toml");
        let cfg = TrainConfig::load(&p).unwrap();
        let defaults = TrainConfig {
            datasets: cfg.datasets.clone(),
            ..TrainConfig::default()
        };
        assert_eq!(
            cfg, defaults,
            "configs/seeker.toml must spell out the defaults"
        );
        assert_eq!(cfg.datasets.len(), 2);
    }
}
