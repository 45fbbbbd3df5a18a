//! The experiment file of `seeker train` (TOML). Every default is the paper's or Diffusion
//! Policy's; `configs/seeker.toml` spells them out. Unknown keys are refused, so a typo never
//! silently falls back to a default.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub use crate::diffusion_head::Objective;
pub use crate::error::ConfigError;
pub use crate::optim::OptimConfig;
pub use crate::proprio::{ActionKind, ProprioKind};
use crate::readout::ReadoutConfig;
pub use crate::readout::{AttentionKind, ComposerKind, ContextKind, GatingKind};
pub use crate::roi::BoxShape;
use crate::roi::RoiConfig;
pub use crate::seeker::ConditionKind;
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
    /// How the dataset names our keys (a `seeker_data::key_map` TOML), e.g. a LeRobot
    /// folder's `"obs/robot0_eef_pos" = "obs/state[0:3]"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub keys: Option<PathBuf>,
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
    /// dinov3-vits16 (the paper's) | dinov3-vits16plus (the authors') | dinov3-vitb16 | dinov2-vits14 | dinov2-vits14-reg |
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
    /// LayerNorm each token over its channels (no affine) before the readout's φk, φv: the
    /// scale of the authors' LayerNormed ViT tokens, for CNN tokens. Off in the paper.
    pub token_norm: bool,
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
    /// softmax (the paper's text) | entmax (the authors' code, α-entmax over unscaled scores).
    pub attention: AttentionKind,
    /// α of `attention = "entmax"`, in (1, 2]; the authors': 1.3.
    pub entmax_alpha: f32,
    /// dot (the paper's text) | cosine (the authors').
    pub gating: GatingKind,
    /// model: C̃ = φo(Σ ω_h C_h) in D dims (the paper's text) | head: Σ ω_h C_h in D/H (the authors').
    pub context: ContextKind,
    /// paper | authors: the query composer and refiner FiLM (`readout` module docs).
    pub composer: ComposerKind,
    /// paper: the head's condition concatenated | authors: one linear map to `cond_width`.
    pub condition: ConditionKind,
    pub cond_width: usize,
    /// The U-Net's diffusion-step embedding (DP: 256, the authors' Seeker head: 128).
    pub step_embed_dim: usize,
    /// paper: eef position + fingers | authors: eef position, gripper opening and embodiment
    /// one-hot for the query, position + 6-D rotation + fingers + one-hot for the head.
    pub proprio: ProprioKind,
    /// Gaussian noise σ on the query's state in training (the authors: 0.005).
    pub proprio_noise: f32,
    /// delta: robomimic's OSC deltas | absolute: the `actions_abs` goals as position, 6-D
    /// rotation, gripper (the authors', as Diffusion Policy converts them).
    pub actions: ActionKind,
}

impl Default for ModelSection {
    fn default() -> Self {
        ModelSection {
            dim: 384,
            heads: 6,
            steps: 2,
            film_hidden: 256,
            position_embedding: true,
            token_norm: false,
            horizon: 16,
            n_obs: 2,
            task_proj_dim: 64,
            down_dims: vec![256, 512, 1024],
            rotation: false,
            objective: Objective::Diffusion,
            imle_samples: 8,
            box_bottleneck: false,
            attention: AttentionKind::Softmax,
            entmax_alpha: 1.3,
            gating: GatingKind::Dot,
            context: ContextKind::Model,
            composer: ComposerKind::Paper,
            condition: ConditionKind::Paper,
            cond_width: 128,
            step_embed_dim: 256,
            proprio: ProprioKind::Paper,
            proprio_noise: 0.0,
            actions: ActionKind::Delta,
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
    /// Draw every dataset (task) equally often, whatever its number of frames (the authors'
    /// `task_balanced` sampler); false: uniform over all windows, as Diffusion Policy.
    pub task_balanced: bool,
    pub log_every: usize,
    pub checkpoint_every: usize,
    /// Data-parallel devices: each step's batch is split over this many (a GPU build's CUDA
    /// devices 0..N or wgpu GPUs), and burn's optimizer sums their gradients. 1: one device.
    pub devices: usize,
}

impl Default for ScheduleSection {
    fn default() -> Self {
        ScheduleSection {
            steps: 20_000,
            seed: 0,
            augmented_views: true,
            task_balanced: false,
            log_every: 50,
            checkpoint_every: 1_000,
            devices: 1,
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
    /// paper: `Σ_h ω_h KL` over every head against the fine box | authors: the mean KL over
    /// the coarse map's top heads against the fine stage's square box padded by 8 px and one
    /// cell (their `stage_consistency_loss`).
    pub target: TrimTarget,
    /// Average the coarse and fine action losses once the fine branch trains, as the authors
    /// do (false: their sum).
    pub average_branches: bool,
}

/// What `L_trim` pulls the coarse maps towards.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrimTarget {
    Paper,
    Authors,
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
            target: TrimTarget::Paper,
            average_branches: false,
        }
    }
}

/// ROI extraction (§5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RoiSection {
    pub top_p: f32,
    pub drop_heads: usize,
    /// tight (the paper's text) | square (the authors' `get_square_box`).
    pub shape: BoxShape,
}

impl Default for RoiSection {
    fn default() -> Self {
        let d = RoiConfig::default();
        RoiSection {
            top_p: d.top_p,
            drop_heads: d.drop_heads,
            shape: d.shape,
        }
    }
}

impl RoiSection {
    pub fn config(&self) -> RoiConfig {
        RoiConfig {
            top_p: self.top_p,
            drop_heads: self.drop_heads,
            shape: self.shape,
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

/// More refinement rounds than this is a mistake (each one is a full cross-attention pass).
pub const MAX_READOUT_STEPS: usize = 16;

impl TrainConfig {
    /// The authors' Seeker (github zheyu-zhuang/seeker: `seeker_default_params.yaml`,
    /// `train_visual_focus_seeker.yaml`, `seeker_model.py`, `seeker_training_encoder.py`,
    /// `seeker_training_policy.py`) at this config's default length of 20 000 steps: their
    /// stage stride `s` (5 000 / n_demo epochs, 1/6 of their 300 epochs) is 1/6 of the run, the
    /// trimming weight ramps to 1 over s/2 from 2s, EMA off (`ema_max_decay = 0`). Their
    /// backbone, DINOv3 ViT-S+/16, is a `[pixels]`/feature-cache choice; this machine has
    /// EfficientNet-Lite0 weights only. `configs/seeker.toml` spells this out;
    /// `configs/seeker-authors.toml` is the same at their full GPU length.
    pub fn authors() -> Self {
        let steps = 20_000;
        let stride = steps / 6;
        TrainConfig {
            model: ModelSection {
                steps: 3,
                // their ViT tokens carry position (RoPE inside the backbone); no embedding added
                position_embedding: false,
                n_obs: 1,
                task_proj_dim: 16,
                down_dims: vec![128, 256, 512],
                step_embed_dim: 128,
                attention: AttentionKind::Entmax,
                entmax_alpha: 1.3,
                gating: GatingKind::Cosine,
                context: ContextKind::Head,
                composer: ComposerKind::Authors,
                condition: ConditionKind::Authors,
                cond_width: 128,
                proprio: ProprioKind::Authors,
                proprio_noise: 0.005,
                actions: ActionKind::Absolute,
                ..ModelSection::default()
            },
            optim: OptimConfig {
                batch_size: 128,
                ema_max_decay: 0.0,
                ..OptimConfig::default()
            },
            schedule: ScheduleSection {
                steps,
                task_balanced: true,
                ..ScheduleSection::default()
            },
            trim: TrimSection {
                tau_steps: stride,
                weight: 1.0,
                ramp_steps: stride / 2,
                target: TrimTarget::Authors,
                average_branches: true,
                ..TrimSection::default()
            },
            roi: RoiSection {
                shape: BoxShape::Square,
                ..RoiSection::default()
            },
            ..TrainConfig::default()
        }
    }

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
        if self.datasets.is_empty() {
            return Err("no [[datasets]]: give at least one (path, features, task)".into());
        }
        self.validate_model()
    }

    /// [`TrainConfig::validate`] without the datasets: what a checkpoint's config must pass
    /// (an imported checkpoint was trained on data this machine never saw).
    pub fn validate_model(&self) -> Result<(), String> {
        let m = &self.model;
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
        if m.steps == 0 || m.steps > MAX_READOUT_STEPS {
            return Err(format!(
                "model.steps {} is the readout's refinement rounds (the paper 2, the authors 3; 1 to {MAX_READOUT_STEPS}); the training length is schedule.steps",
                m.steps
            ));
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
        if m.attention == AttentionKind::Entmax && !(m.entmax_alpha > 1.0 && m.entmax_alpha <= 2.0)
        {
            return Err(format!(
                "model.entmax_alpha must be in (1, 2] for attention = \"entmax\", found {}",
                m.entmax_alpha
            ));
        }
        if !(m.proprio_noise.is_finite() && m.proprio_noise >= 0.0) {
            return Err(format!(
                "model.proprio_noise must be a finite number >= 0, found {}",
                m.proprio_noise
            ));
        }
        if m.condition == ConditionKind::Authors && m.cond_width == 0 {
            return Err("model.cond_width must be at least 1 for condition = \"authors\"".into());
        }
        if self.trim.target == TrimTarget::Authors && self.roi.shape != BoxShape::Square {
            return Err(
                "trim.target = \"authors\" pads the fine stage's square box: set roi.shape = \"square\""
                    .into(),
            );
        }
        Ok(())
    }

    /// Width of the query's proprioception ([`crate::proprio::state_dim`]).
    pub fn state_dim(&self) -> usize {
        crate::proprio::state_dim(self.model.proprio, self.model.rotation)
    }

    /// Width of the head's own proprioception (0: it reads the query's).
    pub fn head_state_dim(&self) -> usize {
        crate::proprio::head_state_dim(self.model.proprio)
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
            .with_position_embedding(m.position_embedding)
            .with_token_norm(m.token_norm)
            .with_attention(m.attention)
            .with_entmax_alpha(m.entmax_alpha)
            .with_gating(m.gating)
            .with_context(m.context)
            .with_composer(m.composer);
        SeekerConfig::new(readout, action_dim)
            .with_horizon(m.horizon)
            .with_n_obs(m.n_obs)
            .with_task_proj_dim(m.task_proj_dim)
            .with_down_dims(m.down_dims.clone())
            .with_first_view_dim(first_view_dim)
            .with_head_state_dim(self.head_state_dim())
            .with_condition(m.condition)
            .with_cond_width(m.cond_width)
            .with_step_embed_dim(m.step_embed_dim)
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
        // A training length put under [model] is refused, naming both keys.
        let long: TrainConfig = toml::from_str(&format!("{text}[model]\nsteps = 2000\n")).unwrap();
        let e = long.validate().unwrap_err();
        assert!(
            e.contains("model.steps 2000") && e.contains("schedule.steps"),
            "{e}"
        );
    }

    #[test]
    fn validation_names_the_field() {
        let mut cfg = TrainConfig {
            datasets: vec![DatasetSpec {
                path: "a".into(),
                features: Some("b".into()),
                task: "t".into(),
                keys: None,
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
    fn the_authors_keys_parse_and_bad_ones_are_refused_by_name() {
        let text = "[[datasets]]\npath = \"a.hdf5\"\nfeatures = \"a.features\"\ntask = \"stack\"\n";
        let cfg: TrainConfig = toml::from_str(&format!(
            "{text}[model]\nattention = \"entmax\"\ngating = \"cosine\"\ncontext = \"head\"\ncomposer = \"authors\"\ncondition = \"authors\"\nproprio = \"authors\"\nactions = \"absolute\"\n[roi]\nshape = \"square\"\n[trim]\ntarget = \"authors\"\n"
        ))
        .unwrap();
        cfg.validate().unwrap();
        assert_eq!(cfg.model.attention, AttentionKind::Entmax);
        assert_eq!((cfg.state_dim(), cfg.head_state_dim()), (6, 13));
        let sc = cfg.seeker_config(112, (14, 14), 384, 10, 0);
        assert_eq!(sc.readout.context_dim(), 64);
        assert_eq!(sc.cond_dim(), 128);
        assert_eq!(sc.parts_dim(), 2 * (64 + 13) + 64);
        // An unknown attention kind names the valid ones.
        let err =
            toml::from_str::<TrainConfig>(&format!("{text}[model]\nattention = \"sparse\"\n"))
                .unwrap_err()
                .to_string();
        assert!(err.contains("softmax") && err.contains("entmax"), "{err}");
        let mut bad = cfg.clone();
        bad.model.entmax_alpha = 2.5;
        assert!(bad.validate().unwrap_err().contains("model.entmax_alpha"));
        let mut bad = cfg.clone();
        bad.roi.shape = BoxShape::Tight;
        assert!(bad.validate().unwrap_err().contains("roi.shape"));
        let mut bad = cfg;
        bad.model.proprio_noise = f32::NAN;
        assert!(bad.validate().unwrap_err().contains("model.proprio_noise"));
    }

    #[test]
    fn resuming_with_another_attention_is_refused_naming_the_key() {
        let saved = TrainConfig::default();
        let mut given = saved.clone();
        given.model.attention = AttentionKind::Entmax;
        given.schedule.steps = 5;
        let err =
            crate::run::check_resume(&saved, &given, std::path::Path::new("runs/x"), |s, g| {
                s.schedule.steps = g.schedule.steps
            })
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("model.attention: saved \"softmax\", given \"entmax\""),
            "{err}"
        );
        assert!(!err.contains("schedule.steps: saved"), "{err}");
        assert!(!err.contains('\n'), "one line: {err}");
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
    fn the_shipped_configs_carry_the_authors_values() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs");
        let cfg = TrainConfig::load(&dir.join("seeker.toml")).unwrap();
        let authors = TrainConfig {
            datasets: cfg.datasets.clone(),
            ..TrainConfig::authors()
        };
        assert_eq!(
            cfg, authors,
            "configs/seeker.toml must spell out TrainConfig::authors()"
        );
        assert_eq!(cfg.datasets.len(), 2);
        // The full-length schedule: 300 epochs of 100 000 samples at batch 128, stride s =
        // 50 epochs for 100 demos; everything else the same.
        let full = TrainConfig::load(&dir.join("seeker-authors.toml")).unwrap();
        assert_eq!(full.schedule.steps, 300 * 100_000 / 128);
        assert_eq!(full.trim.tau_steps, 50 * 100_000 / 128);
        assert_eq!(full.trim.ramp_steps, full.trim.tau_steps / 2);
        let mut same = full.clone();
        same.schedule = cfg.schedule.clone();
        same.trim = cfg.trim.clone();
        same.run_dir = cfg.run_dir.clone();
        assert_eq!(
            same, cfg,
            "seeker-authors.toml differs from seeker.toml only in length"
        );
    }
}
