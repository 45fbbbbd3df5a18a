//! A policy experiment file: one row of the comparison (which agentview view, which boxes,
//! box FiLM or not), the datasets and their feature caches. The defaults are the authors'
//! (`train_focus_policy.yaml`); where a CPU needs less, the shipped configs say so.

use std::path::{Path, PathBuf};

use seeker_model::error::ConfigError;
use seeker_model::optim::OptimConfig;
use seeker_model::proprio::ActionKind;
use seeker_model::scheduler::SchedulerConfig;
use serde::{Deserialize, Serialize};

use crate::encoder::ObsEncoderConfig;
use crate::policy::DiffusionPolicyConfig;

/// One training dataset and the policy caches of its two views.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyDataset {
    /// The robomimic .hdf5 (actions, proprioception).
    pub path: PathBuf,
    /// Policy cache of the agentview (`seeker features --view whole|crop|low-res-crop`).
    pub agentview: PathBuf,
    /// Policy cache of the wrist camera (`seeker features --camera robot0_eye_in_hand
    /// --view whole`).
    pub eye_in_hand: PathBuf,
    /// The ROI file whose boxes feed box FiLM, when they are not the agentview cache's own
    /// (the FiLM-only row: the whole image, FiLM on Seeker's box). Each cached view's box is
    /// rebuilt from the file's box with that view's recorded jitter.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub film_rois: Option<PathBuf>,
    /// MirrorAug: the two views' mirrored policy caches (`seeker features --view whole
    /// --flip`), drawn with the reflected proprioception and actions.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub agentview_mirror: Option<PathBuf>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eye_in_hand_mirror: Option<PathBuf>,
}

/// MirrorAug (the authors' `method/mirroraug.yaml`): with probability `prob` a training sample
/// is the mirrored one, its images flipped, its proprioception and absolute actions reflected
/// in the mirror frame `world_from_mirror = (frame_rot, frame_pos)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MirrorSection {
    pub enable: bool,
    pub prob: f32,
    pub frame_pos: [f64; 3],
    pub frame_rot: [[f64; 3]; 3],
}

impl Default for MirrorSection {
    fn default() -> Self {
        let f = seeker_data::mirror::MirrorFrame::default();
        MirrorSection {
            enable: false,
            prob: 0.5,
            frame_pos: f.pos_m,
            frame_rot: f.rot,
        }
    }
}

impl MirrorSection {
    pub fn frame(&self) -> Result<seeker_data::mirror::MirrorFrame, String> {
        seeker_data::mirror::MirrorFrame::new(self.frame_pos, self.frame_rot)
            .map_err(|e| e.to_string())
    }
}

/// The networks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyModel {
    /// Feature per view (the authors: 64).
    pub feature_dim: usize,
    pub keypoints: usize,
    pub token_hidden: usize,
    /// Fused feature per observation frame (the authors: 128).
    pub fused_dim: usize,
    /// Box FiLM on the agentview feature (needs an agentview cache made with `--rois`).
    pub film: bool,
    /// delta (robomimic's OSC deltas, the authors' policy table) | absolute (`actions_abs` as
    /// position, 6-D rotation and gripper; MirrorAug needs it).
    pub actions: ActionKind,
    pub horizon: usize,
    pub n_obs: usize,
    pub n_action_steps: usize,
    /// The U-Net (the authors: [512, 1024, 2048], a GPU's size).
    pub down_dims: Vec<usize>,
}

impl Default for PolicyModel {
    fn default() -> Self {
        PolicyModel {
            feature_dim: 64,
            keypoints: 32,
            token_hidden: 128,
            fused_dim: 128,
            film: false,
            actions: ActionKind::Delta,
            horizon: 16,
            n_obs: 2,
            n_action_steps: 8,
            down_dims: vec![512, 1024, 2048],
        }
    }
}

/// Which overlay the overlaid views of the agentview cache carry.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OverlayKind {
    /// Random Overlay at constant α (the policy table's rows).
    #[default]
    Random,
    /// The mask-guided overlay of an ROI file's patch maps (`seeker features --guided-rois`):
    /// the background table's Seeker-guided and RVT2-guided rows.
    Guided,
}

/// Steps, checkpoints, seeds and the overlay's warm-up.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicySchedule {
    pub steps: usize,
    pub checkpoint_every: usize,
    pub log_every: usize,
    pub seed: u64,
    /// Random Overlay's final probability per view (the authors: 0.5) …
    pub overlay_prob: f32,
    /// … reached linearly from 0 over this many steps (the authors: 2 500).
    pub overlay_warmup_steps: usize,
    /// random | guided: the agentview cache's overlaid views must be of this kind.
    pub overlay: OverlayKind,
}

impl Default for PolicySchedule {
    fn default() -> Self {
        PolicySchedule {
            steps: 50_000,
            checkpoint_every: 500,
            log_every: 50,
            seed: 0,
            overlay_prob: 0.5,
            overlay_warmup_steps: 2500,
            overlay: OverlayKind::Random,
        }
    }
}

impl PolicySchedule {
    /// The overlay probability at `step`: `p · min(1, step / warm-up)`.
    pub fn overlay_at(&self, step: usize) -> f32 {
        let ramp = if self.overlay_warmup_steps == 0 {
            1.0
        } else {
            (step as f32 / self.overlay_warmup_steps as f32).min(1.0)
        };
        self.overlay_prob * ramp
    }
}

/// A policy run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConfig {
    pub run_dir: PathBuf,
    /// The row's name in tables (`DiffPo`, `Seeker`, `Oracle ROI`, …).
    pub row: String,
    pub datasets: Vec<PolicyDataset>,
    #[serde(default)]
    pub model: PolicyModel,
    #[serde(default = "policy_optim")]
    pub optim: OptimConfig,
    #[serde(default)]
    pub schedule: PolicySchedule,
    #[serde(default)]
    pub mirror: MirrorSection,
    /// The sampler at evaluation (training is DDPM with 100 steps).
    #[serde(default = "SchedulerConfig::ddim")]
    pub inference: SchedulerConfig,
}

/// The authors' optimisation: DP's AdamW and EMA with batch 128.
pub(crate) fn policy_optim() -> OptimConfig {
    OptimConfig {
        batch_size: 128,
        ..OptimConfig::default()
    }
}

impl PolicyConfig {
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        seeker_model::error::load_toml(path, PolicyConfig::validate)
    }

    pub fn to_toml(&self) -> Result<String, ConfigError> {
        seeker_model::error::to_toml(self, &self.run_dir)
    }

    /// The networks for tokens `dim` wide on a `grid`, with `state_dim` proprioception and
    /// `action_dim` actions.
    pub fn policy_config(
        &self,
        token_dim: usize,
        grid: [usize; 2],
        state_dim: usize,
        action_dim: usize,
    ) -> DiffusionPolicyConfig {
        let m = &self.model;
        DiffusionPolicyConfig::new(
            ObsEncoderConfig::new(token_dim, grid, state_dim)
                .with_feature_dim(m.feature_dim)
                .with_keypoints(m.keypoints)
                .with_token_hidden(m.token_hidden)
                .with_fused_dim(m.fused_dim)
                .with_film(m.film)
                .with_n_obs(m.n_obs),
            action_dim,
        )
        .with_horizon(m.horizon)
        .with_n_action_steps(m.n_action_steps)
        .with_down_dims(m.down_dims.clone())
    }

    pub fn validate(&self) -> Result<(), String> {
        if self.datasets.is_empty() {
            return Err("no [[datasets]]: give at least one (path, agentview, eye_in_hand)".into());
        }
        if self.row.trim().is_empty() {
            return Err("row must name the row (DiffPo, Seeker, …)".into());
        }
        let m = &self.model;
        if m.feature_dim == 0 || m.keypoints == 0 || m.fused_dim == 0 || m.down_dims.is_empty() {
            return Err("model widths must be positive and down_dims non-empty".into());
        }
        if self.optim.batch_size == 0 || self.schedule.steps == 0 {
            return Err("optim.batch_size and schedule.steps must be at least 1".into());
        }
        let probe = self.policy_config(1, [1, 1], 1, 1);
        probe.validate()?;
        if self.mirror.enable {
            self.mirror.frame()?;
            if m.actions != ActionKind::Absolute || m.film {
                return Err("mirror.enable needs model.actions = \"absolute\" (reflected world-frame goals) and no box FiLM (a whole-image row)".into());
            }
            if !(0.0..=1.0).contains(&self.mirror.prob) {
                return Err(format!(
                    "mirror.prob {} must be in [0, 1]",
                    self.mirror.prob
                ));
            }
            if let Some(d) = self
                .datasets
                .iter()
                .find(|d| d.agentview_mirror.is_none() || d.eye_in_hand_mirror.is_none())
            {
                return Err(format!(
                    "mirror.enable: dataset {} needs agentview_mirror and eye_in_hand_mirror caches (`seeker features --view whole --flip`)",
                    d.path.display()
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.schedule.overlay_prob) {
            return Err(format!(
                "schedule.overlay_prob {} must be in [0, 1]",
                self.schedule.overlay_prob
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_authors_and_unknown_keys_are_refused() {
        let cfg: PolicyConfig = toml::from_str(
            r#"run_dir = "runs/p"
row = "DiffPo"
[[datasets]]
path = "d.hdf5"
agentview = "a"
eye_in_hand = "e"
"#,
        )
        .unwrap();
        assert_eq!(cfg.model.horizon, 16);
        assert_eq!(cfg.model.n_obs, 2);
        assert_eq!(cfg.model.n_action_steps, 8);
        assert_eq!(cfg.model.down_dims, vec![512, 1024, 2048]);
        assert_eq!(cfg.optim.batch_size, 128);
        assert_eq!(cfg.optim.lr, 1e-4);
        assert_eq!(cfg.optim.weight_decay, 1e-6);
        assert_eq!(cfg.optim.warmup_steps, 500);
        assert_eq!(cfg.optim.ema_power, 0.75);
        assert_eq!(cfg.schedule.overlay_at(0), 0.0);
        assert!((cfg.schedule.overlay_at(1250) - 0.25).abs() < 1e-6);
        assert_eq!(cfg.schedule.overlay_at(10_000), 0.5);
        let round: PolicyConfig = toml::from_str(&cfg.to_toml().unwrap()).unwrap();
        assert_eq!(round, cfg);
        let bad = toml::from_str::<PolicyConfig>(
            "run_dir = \"r\"\nrow = \"x\"\ndatasets = []\n[model]\nfilm_dim = 3\n",
        );
        assert!(bad.unwrap_err().to_string().contains("film_dim"));
    }

    #[test]
    fn every_shipped_row_loads_and_validates() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/policy");
        let mut rows = Vec::new();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let p = entry.unwrap().path();
            if p.extension().is_some_and(|e| e == "toml") {
                if crate::dp3_run::is_dp3_config(&p) {
                    let cfg = crate::dp3_run::Dp3Config::load(&p).unwrap_or_else(|e| panic!("{e}"));
                    assert!(
                        PolicyConfig::load(&p).is_err(),
                        "an image row refuses `kind`"
                    );
                    rows.push(cfg.row);
                    continue;
                }
                let cfg = PolicyConfig::load(&p).unwrap_or_else(|e| panic!("{e}"));
                rows.push(cfg.row);
            }
        }
        rows.sort();
        for want in [
            "DiffPo",
            "MirrorAug",
            "Oracle ROI",
            "RVT2-Crop",
            "Seeker",
            "Seeker-guided",
            "RVT2-guided",
            "DP3 + manual crop",
            "DP3 + Seeker filter",
        ] {
            assert!(
                rows.iter().any(|r| r == want),
                "{want} missing from {rows:?}"
            );
        }
        for guided in ["seeker_guided.toml", "rvt2_guided.toml"] {
            let g = PolicyConfig::load(&dir.join(guided)).unwrap();
            assert_eq!(g.schedule.overlay, OverlayKind::Guided, "{guided}");
        }
        let m = PolicyConfig::load(&dir.join("mirroraug.toml")).unwrap();
        assert!(m.mirror.enable && m.model.actions == ActionKind::Absolute);
        assert_eq!(
            m.mirror,
            MirrorSection {
                enable: true,
                ..MirrorSection::default()
            }
        );
    }
}
