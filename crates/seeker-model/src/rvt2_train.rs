//! Training and running RVT2-Crop's heat-map predictor ([`crate::rvt2`]) on cached tokens
//! (`seeker rvt2 train` / `seeker rvt2 extract`), with the authors' settings
//! (`rvt2_default_params.yaml`, `train_visual_focus_rvt2_heatmap.yaml`).
//!
//! Labels: per demo the heuristic keyframes (`seeker_data::keyframe_rule`), and for every
//! frame before the last keyframe the end effector's position at the next keyframe projected
//! through that frame's camera calibration. A sample is such a frame in one of its cached
//! views (the centre crop, or a random crop half of them with Random Overlay): the projected
//! pixel is carried into the view and onto its token cell. Datasets are drawn evenly (the
//! authors' task-balanced sampler), frames uniformly within one.
//!
//! A run folder of [`crate::run`]:
//!
//! ```text
//! checkpoint-NNNNNN/
//!     meta.json          tokens, tasks and their embeddings, the gripper's standardisation, label counts
//!     config.toml        the experiment
//!     rvt2.safetensors   the predictor
//!     state/             model and optimizer, for --resume
//! ```
//!
//! Extraction writes the ROI file format every consumer reads: per frame the heat map of the
//! centre view as `roi/fused`, and as `roi/box` the square of side `image / zoom` (zoom 4) on
//! the centre of the peak cell, clipped to the image.

use std::path::{Path, PathBuf};

use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use burn::tensor::activation::softmax;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seeker_data::camera::read_cameras;
use seeker_data::image::BoxPx;
use seeker_data::keyframe_rule::{self, KeyframeRule, GRIPPER_QPOS};
use seeker_data::roi_file::{Rows, Source, TokenGrid};
use seeker_data::{Dataset, Provenance, RoiDemo};
use seeker_vision::cache::{DemoTokens, FeatureCache};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{select_task, TaskEntry, TokenInfo};
use crate::error::{tensor_vec, ConfigError, Result, SeekerError};
use crate::extract::geometry;
use crate::optim::{adamw, apply, OptimConfig};
use crate::roi::{CellGeometry, ViewCrop};
use crate::run::{CheckpointDir, RunDir};
use crate::rvt2::{cell_of, heatmap_loss, soft_targets, Rvt2Config, Rvt2Heatmap};

pub const FORMAT: u32 = 1;
const EEF_POS: &str = "obs/robot0_eef_pos";

/// One training dataset: the robomimic file, its Seeker feature cache, the task string.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rvt2Dataset {
    pub path: PathBuf,
    pub features: PathBuf,
    pub task: String,
}

/// The predictor and its crop (the authors' values).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Rvt2Model {
    pub hidden: usize,
    pub depth: usize,
    pub heads: usize,
    pub dropout: f64,
    /// σ of the Gaussian target, in patches.
    pub sigma_patches: f32,
    /// The crop's side is the image's side over this.
    pub zoom: f32,
}

impl Default for Rvt2Model {
    fn default() -> Self {
        Rvt2Model {
            hidden: 256,
            depth: 4,
            heads: 8,
            dropout: 0.1,
            sigma_patches: 0.75,
            zoom: 4.0,
        }
    }
}

/// PerAct's keyframe rule (the authors' settings).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Rvt2Keyframes {
    pub joint_vel_atol: f32,
    pub stopped_buffer: i32,
    pub include_final: bool,
    pub mute_initial_gripper_open: bool,
}

impl Default for Rvt2Keyframes {
    fn default() -> Self {
        let r = KeyframeRule::default();
        Rvt2Keyframes {
            joint_vel_atol: r.atol,
            stopped_buffer: r.buffer,
            include_final: r.include_final,
            mute_initial_gripper_open: r.mute_initial_gripper_open,
        }
    }
}

impl Rvt2Keyframes {
    pub fn rule(&self) -> KeyframeRule {
        KeyframeRule {
            atol: self.joint_vel_atol,
            buffer: self.stopped_buffer,
            include_final: self.include_final,
            mute_initial_gripper_open: self.mute_initial_gripper_open,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Rvt2Schedule {
    pub steps: usize,
    pub checkpoint_every: usize,
    pub log_every: usize,
    pub seed: u64,
}

impl Default for Rvt2Schedule {
    /// The authors' length: 200 epochs of 100 000 samples at batch 128.
    fn default() -> Self {
        Rvt2Schedule {
            steps: 156_250,
            checkpoint_every: 1000,
            log_every: 50,
            seed: 0,
        }
    }
}

/// The authors' optimiser: AdamW (PyTorch's betas), lr 1e-4 held constant, weight decay
/// 1e-4, batch 128, no EMA. A key left out keeps the authors' value.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Rvt2Optim {
    pub lr: f64,
    pub betas: [f64; 2],
    pub weight_decay: f64,
    /// Linear warm-up of the rate over this many steps (the authors: 0).
    pub warmup_steps: usize,
    pub batch_size: usize,
}

impl Default for Rvt2Optim {
    fn default() -> Self {
        Rvt2Optim {
            lr: 1e-4,
            betas: [0.9, 0.999],
            weight_decay: 1e-4,
            warmup_steps: 0,
            batch_size: 128,
        }
    }
}

impl Rvt2Optim {
    /// AdamW's settings in the form [`crate::optim`] builds it from.
    pub fn adamw(&self) -> OptimConfig {
        OptimConfig {
            lr: self.lr,
            betas: self.betas,
            weight_decay: self.weight_decay,
            warmup_steps: self.warmup_steps,
            batch_size: self.batch_size,
            ..OptimConfig::default()
        }
    }
}

/// A `seeker rvt2 train` experiment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Rvt2TrainConfig {
    pub run_dir: PathBuf,
    /// The all-MiniLM-L6-v2 folder that embeds the task strings.
    pub text_encoder: PathBuf,
    pub datasets: Vec<Rvt2Dataset>,
    #[serde(default)]
    pub model: Rvt2Model,
    #[serde(default)]
    pub keyframes: Rvt2Keyframes,
    #[serde(default)]
    pub optim: Rvt2Optim,
    #[serde(default)]
    pub schedule: Rvt2Schedule,
}

impl Rvt2TrainConfig {
    pub fn load(path: &Path) -> std::result::Result<Self, ConfigError> {
        crate::error::load_toml(path, Rvt2TrainConfig::validate)
    }

    pub fn to_toml(&self) -> std::result::Result<String, ConfigError> {
        crate::error::to_toml(self, &self.run_dir)
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.datasets.is_empty() {
            return Err("no [[datasets]]: give at least one (path, features, task)".into());
        }
        let m = &self.model;
        self.net(1, 1, 1).validate()?;
        let bad = |v: f32, lo: f32| v.is_nan() || v < lo;
        if bad(m.sigma_patches, 0.0) || bad(m.zoom, 1.0) {
            return Err(format!(
                "model.sigma_patches {} must be ≥ 0 and model.zoom {} ≥ 1",
                m.sigma_patches, m.zoom
            ));
        }
        if self.optim.batch_size == 0
            || self.schedule.steps == 0
            || self.optim.lr.is_nan()
            || self.optim.lr <= 0.0
        {
            return Err("optim.batch_size, optim.lr and schedule.steps must be positive".into());
        }
        Ok(())
    }

    /// The network for tokens `dim` wide, `patches` per frame and a `task_dim` embedding.
    pub fn net(&self, dim: usize, patches: usize, task_dim: usize) -> Rvt2Config {
        let m = &self.model;
        Rvt2Config::new(dim, patches, task_dim)
            .with_hidden(m.hidden)
            .with_depth(m.depth)
            .with_heads(m.heads)
            .with_dropout(m.dropout)
    }

    /// The learning rate at `step`.
    pub fn lr_at(&self, step: usize) -> f64 {
        let w = self.optim.warmup_steps;
        if w == 0 {
            self.optim.lr
        } else {
            self.optim.lr * ((step + 1) as f64 / w as f64).min(1.0)
        }
    }
}

/// Label counts of a run, as the authors report them.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LabelStats {
    pub demos: usize,
    pub keyframes: usize,
    /// Frames with a next keyframe: the training samples.
    pub frames: usize,
    /// Frames whose target projected behind the camera (left out).
    pub projection_failed: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Rvt2Meta {
    pub format: u32,
    pub step: usize,
    pub tokens: TokenInfo,
    pub task_dim: usize,
    pub tasks: Vec<TaskEntry>,
    /// Mean and standard deviation of the finger opening `|q0 − q1|` over the training frames.
    pub gripper_mean: f32,
    pub gripper_std: f32,
    pub labels: LabelStats,
}

/// The finger opening `|q0 − q1|` of every frame of a demo.
fn openings(ds: &Dataset, demo: usize) -> Result<Vec<f32>> {
    let a = ds.array(demo, GRIPPER_QPOS)?;
    let dim = a.row_len();
    let v = a.read_all_f32()?;
    if dim != 2 {
        return Err(SeekerError::file(
            ds.path(),
            format!("{GRIPPER_QPOS}: expected [T, 2] finger joints, found rows of {dim}"),
        ));
    }
    Ok(v.chunks_exact(2).map(|r| (r[0] - r[1]).abs()).collect())
}

/// One training frame: where the next keyframe's end effector is in the stored frame.
#[derive(Debug, Clone, Copy)]
struct Record {
    frame: usize,
    target_px: [f32; 2],
}

struct DemoData {
    tokens: DemoTokens,
    opening: Vec<f32>,
    records: Vec<Record>,
}

struct TaskSamples {
    embedding: Vec<f32>,
    demos: Vec<DemoData>,
    /// (demo, record) of every sample.
    index: Vec<(usize, usize)>,
}

/// The labels of one demo: records of the frames with a next keyframe.
fn demo_records(
    ds: &Dataset,
    demo: usize,
    camera: &str,
    rule: &KeyframeRule,
    stats: &mut LabelStats,
) -> Result<Vec<Record>> {
    let keys = keyframe_rule::demo_keyframes(ds, demo, rule)?;
    let cams = read_cameras(ds, demo, camera).map_err(|e| {
        SeekerError::file(
            ds.path(),
            format!("RVT2-Crop projects keyframes through the {camera} calibration, which `seeker sim collect` records: {e}"),
        )
    })?;
    let eef = ds.array(demo, EEF_POS)?.read_all_f32()?;
    let len = ds.demos().get(demo).map_or(0, |d| d.len);
    if eef.len() != 3 * len || cams.len() != len {
        return Err(SeekerError::file(
            ds.path(),
            format!("demo {demo}: {EEF_POS} or the {camera} calibration is not one row per frame"),
        ));
    }
    stats.demos += 1;
    stats.keyframes += keys.len();
    let next = keyframe_rule::next_keyframe(&keys, len);
    let mut out = Vec::new();
    for (t, k) in next.into_iter().enumerate() {
        let Some(k) = k else { continue };
        stats.frames += 1;
        let p = [eef[3 * k], eef[3 * k + 1], eef[3 * k + 2]].map(f64::from);
        match cams[t].project(p) {
            Some([u, v]) if u.is_finite() && v.is_finite() => out.push(Record {
                frame: t,
                target_px: [u as f32, v as f32],
            }),
            _ => stats.projection_failed += 1,
        }
    }
    Ok(out)
}

/// The token cell of a stored-frame pixel in view `(top, left, side)`.
fn view_cell(px: [f32; 2], top: f32, left: f32, side: f32, g: &CellGeometry) -> usize {
    let s = g.input_px / side;
    cell_of(
        (px[0] - left) * s,
        (px[1] - top) * s,
        [g.grid.0, g.grid.1],
        g.stride_px,
        g.offset_px,
    )
}

/// One logged step.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Rvt2StepLog {
    pub step: usize,
    pub loss: f32,
    /// Share of the batch whose heat-map peak is the target cell.
    pub acc: f32,
    pub lr: f64,
    pub steps_per_s: f64,
    pub elapsed_s: f64,
}

pub struct Rvt2Trainer {
    pub cfg: Rvt2TrainConfig,
    pub meta: Rvt2Meta,
    sources: Vec<TaskSamples>,
    geometry: CellGeometry,
    views: usize,
    model: Rvt2Heatmap,
    optim: ModuleOptimizer,
    device: Device,
    pub step: usize,
}

impl Rvt2Trainer {
    /// A new run, or (with `resume`) the run in `cfg.run_dir` from its latest checkpoint.
    /// `embed` turns a task string into its embedding.
    pub fn new(
        cfg: Rvt2TrainConfig,
        resume: bool,
        embed: &mut dyn FnMut(&str) -> Result<Vec<f32>>,
    ) -> Result<Self> {
        cfg.validate().map_err(SeekerError::Invalid)?;
        let device = crate::device::training();
        let ckpt = match RunDir::new(&cfg.run_dir).start(resume)? {
            Some(dir) => Some(Rvt2Checkpoint::open(&dir.dir)?),
            None => None,
        };
        if let Some(c) = &ckpt {
            crate::run::check_resume(&c.config, &cfg, &c.dir, |s, g| {
                s.schedule.steps = g.schedule.steps
            })?;
        }
        let rule = cfg.keyframes.rule();
        let mut stats = LabelStats::default();
        let mut tokens: Option<TokenInfo> = None;
        let mut sources = Vec::new();
        let mut tasks = Vec::new();
        let mut views = usize::MAX;
        for spec in &cfg.datasets {
            let ds = Dataset::open(&spec.path)?;
            let cache = FeatureCache::open(&spec.features)?;
            cache.check_dataset(&ds)?;
            if cache.meta().augment.policy.is_some() {
                return Err(SeekerError::file(
                    &spec.features,
                    "is a policy cache; RVT2-Crop reads a Seeker feature cache (`seeker features` without --view)",
                ));
            }
            let info = TokenInfo::of_cache(&cache);
            match &tokens {
                None => tokens = Some(info.clone()),
                Some(first) => first.check_same(&info, &spec.features.display().to_string())?,
            }
            views = views.min(cache.meta().views);
            let mut demos = Vec::new();
            let mut index = Vec::new();
            for (i, d) in ds.demos().iter().enumerate() {
                let records = demo_records(&ds, i, &info.camera, &rule, &mut stats)?;
                for r in 0..records.len() {
                    index.push((demos.len(), r));
                }
                demos.push(DemoData {
                    tokens: cache.demo(&d.name)?,
                    opening: openings(&ds, i)?,
                    records,
                });
            }
            if index.is_empty() {
                return Err(SeekerError::file(
                    &spec.path,
                    format!("no frame has a next keyframe (labels: {stats:?})"),
                ));
            }
            let embedding = embed(&spec.task)?;
            tasks.push(TaskEntry {
                task: spec.task.clone(),
                env_name: ds.env_name().map(str::to_string),
                embedding: embedding.clone(),
            });
            sources.push(TaskSamples {
                embedding,
                demos,
                index,
            });
        }
        let tokens = tokens.ok_or_else(|| SeekerError::Invalid("no datasets".into()))?;
        let task_dim = tasks.first().map_or(0, |t| t.embedding.len());
        if tasks.iter().any(|t| t.embedding.len() != task_dim) {
            return Err(SeekerError::Invalid(
                "task embeddings differ in width".into(),
            ));
        }
        let (gripper_mean, gripper_std) = match &ckpt {
            Some(c) => (c.meta.gripper_mean, c.meta.gripper_std),
            None => {
                let all: Vec<f64> = sources
                    .iter()
                    .flat_map(|s| s.index.iter().map(move |&(d, r)| (s, d, r)))
                    .map(|(s, d, r)| {
                        let demo = &s.demos[d];
                        f64::from(demo.opening[demo.records[r].frame])
                    })
                    .collect();
                let n = all.len().max(1) as f64;
                let mean = all.iter().sum::<f64>() / n;
                let var = all.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
                (mean as f32, (var.sqrt() as f32).max(1e-6))
            }
        };
        device.seed(cfg.schedule.seed);
        let mut model = cfg
            .net(tokens.dim, tokens.patches(), task_dim)
            .init(&device);
        let (optim, step) = match &ckpt {
            Some(c) => {
                if c.meta.tokens != tokens {
                    return Err(SeekerError::file(
                        c.dir.join("meta.json"),
                        "was trained on other tokens than the config's caches hold",
                    ));
                }
                c.folder.load_state("model", &mut model)?;
                (c.folder.optimizer(&cfg.optim.adamw())?, c.meta.step)
            }
            None => (adamw(&cfg.optim.adamw()), 0),
        };
        let geometry = geometry(&tokens.backbone, tokens.grid, tokens.stride_px);
        let meta = Rvt2Meta {
            format: FORMAT,
            step,
            tokens,
            task_dim,
            tasks,
            gripper_mean,
            gripper_std,
            labels: stats,
        };
        Ok(Rvt2Trainer {
            cfg,
            meta,
            sources,
            geometry,
            views: if views == usize::MAX { 1 } else { views.max(1) },
            model,
            optim,
            device,
            step,
        })
    }

    pub fn parameters(&self) -> usize {
        self.model.num_params()
    }

    /// Samples in one pass over the data.
    pub fn samples(&self) -> usize {
        self.sources.iter().map(|s| s.index.len()).sum()
    }

    /// Batch `step`: tokens `[B, Np, D]`, gripper `[B, 1]`, task `[B, E]`, target cells.
    fn batch(&self, step: usize) -> Result<(Tensor<3>, Tensor<2>, Tensor<2>, Vec<usize>)> {
        let b = self.cfg.optim.batch_size;
        let (np, d) = (self.meta.tokens.patches(), self.meta.tokens.dim);
        let mut tok = Vec::with_capacity(b * np * d);
        let mut grip = Vec::with_capacity(b);
        let mut task = Vec::with_capacity(b * self.meta.task_dim);
        let mut cells = Vec::with_capacity(b);
        for i in 0..b {
            let n = (step * b + i) as u64;
            let mut rng = ChaCha8Rng::seed_from_u64(
                self.cfg.schedule.seed ^ n.wrapping_mul(0xD1B5_4A32_D192_ED03),
            );
            let src = &self.sources[rng.random_range(0..self.sources.len())];
            let (di, ri) = src.index[rng.random_range(0..src.index.len())];
            let demo = &src.demos[di];
            let rec = demo.records[ri];
            let view = rng.random_range(0..self.views);
            let spec = demo
                .tokens
                .views
                .get(rec.frame)
                .and_then(|v| v.get(view))
                .ok_or_else(|| {
                    SeekerError::Invalid(format!(
                        "feature cache: no view {view} of frame {}",
                        rec.frame
                    ))
                })?;
            let t = demo.tokens.tokens(rec.frame, view).ok_or_else(|| {
                SeekerError::Invalid(format!(
                    "feature cache: no tokens for frame {} view {view}",
                    rec.frame
                ))
            })?;
            tok.extend_from_slice(&t);
            cells.push(view_cell(
                rec.target_px,
                spec.top as f32,
                spec.left as f32,
                spec.side as f32,
                &self.geometry,
            ));
            grip.push((demo.opening[rec.frame] - self.meta.gripper_mean) / self.meta.gripper_std);
            task.extend_from_slice(&src.embedding);
        }
        let dev = &self.device;
        Ok((
            Tensor::<1>::from_floats(tok.as_slice(), dev).reshape([b, np, d]),
            Tensor::<1>::from_floats(grip.as_slice(), dev).reshape([b, 1]),
            Tensor::<1>::from_floats(task.as_slice(), dev).reshape([b, self.meta.task_dim]),
            cells,
        ))
    }

    /// One optimizer step, its loss and peak accuracy read back.
    pub fn step(&mut self) -> Result<Rvt2StepLog> {
        self.step_reading(true)
    }

    /// One optimizer step; the loss (checked) and the peak accuracy are read back only with
    /// `read`, NaN otherwise.
    pub fn step_reading(&mut self, read: bool) -> Result<Rvt2StepLog> {
        let step = self.step;
        let lr = self.cfg.lr_at(step);
        self.device.seed(
            self.cfg
                .schedule
                .seed
                .wrapping_add(1 + step as u64)
                .wrapping_mul(0x9E37_79B9),
        );
        let (tokens, grip, task, cells) = self.batch(step)?;
        let b = cells.len();
        let g = self.meta.tokens.grid;
        let targets = soft_targets(&cells, g, self.cfg.model.sigma_patches);
        let targets =
            Tensor::<1>::from_floats(targets.as_slice(), &self.device).reshape([b, g[0] * g[1]]);
        let logits = self.model.forward(tokens, grip, task);
        let (mut acc, mut value) = (f32::NAN, f32::NAN);
        if read {
            let peaks = tensor_vec(logits.clone().argmax(1).float())?;
            acc = peaks
                .iter()
                .zip(&cells)
                .filter(|(p, c)| **p as usize == **c)
                .count() as f32
                / b as f32;
        }
        let loss = heatmap_loss(logits, targets);
        if read {
            value = loss.clone().into_scalar::<f32>();
            if !value.is_finite() {
                return Err(SeekerError::Invalid(format!(
                    "loss is {value} at step {step}; lower optim.lr"
                )));
            }
        }
        let mut grads = loss.backward();
        let model = self.model.clone();
        self.model = apply(&mut self.optim, lr, model, &mut grads);
        self.step += 1;
        Ok(Rvt2StepLog {
            step,
            loss: value,
            acc,
            lr,
            ..Rvt2StepLog::default()
        })
    }

    /// Writes a checkpoint of the current step (two kept).
    pub fn save(&mut self) -> Result<PathBuf> {
        self.meta.step = self.step;
        let run = RunDir::new(&self.cfg.run_dir);
        let toml = self.cfg.to_toml()?;
        let w = run.begin(self.step)?;
        w.safetensors("rvt2.safetensors", &self.model)?;
        w.json("meta.json", &self.meta)?;
        w.text("config.toml", &toml)?;
        w.state("model", &self.model)?;
        w.optimizer(&self.optim)?;
        w.commit(2, &[])
    }
}

/// A finished RVT2 checkpoint.
pub struct Rvt2Checkpoint {
    pub dir: PathBuf,
    pub meta: Rvt2Meta,
    pub config: Rvt2TrainConfig,
    folder: CheckpointDir,
}

impl Rvt2Checkpoint {
    /// A checkpoint folder, or the latest checkpoint of a run folder.
    pub fn open(path: &Path) -> Result<Self> {
        let folder = CheckpointDir::open(path)?;
        let meta: Rvt2Meta = folder.json("meta.json", "an RVT2 checkpoint's meta.json")?;
        if meta.format != FORMAT {
            return Err(SeekerError::file(
                folder.path("meta.json"),
                format!(
                    "RVT2 checkpoint format {} (this build reads {FORMAT})",
                    meta.format
                ),
            ));
        }
        let config = Rvt2TrainConfig::load(&folder.path("config.toml"))?;
        Ok(Rvt2Checkpoint {
            dir: folder.dir.clone(),
            meta,
            config,
            folder,
        })
    }

    /// The task entry for a dataset: by task string, else by `env_name`, else the only one.
    pub fn task(&self, task: Option<&str>, env_name: Option<&str>) -> Result<&TaskEntry> {
        select_task(&self.meta.tasks, task, env_name, &self.dir)
    }
}

/// The trained predictor, ready to run on one task's frames.
pub struct Rvt2Extractor {
    model: Rvt2Heatmap,
    pub meta: Rvt2Meta,
    pub geometry: CellGeometry,
    pub zoom: f32,
    task: Vec<f32>,
    pub task_name: String,
    pub checkpoint: PathBuf,
    device: Device,
}

/// Frames per predictor call.
const CHUNK: usize = 64;

impl Rvt2Extractor {
    pub fn new(ckpt: &Rvt2Checkpoint, task: Option<&str>, env_name: Option<&str>) -> Result<Self> {
        let device = crate::device::inference();
        let m = &ckpt.meta;
        let net = ckpt
            .config
            .net(m.tokens.dim, m.tokens.patches(), m.task_dim);
        let model = ckpt.folder.load_safetensors(
            "rvt2.safetensors",
            net.init(&device),
            "RVT2 predictor of this config",
        )?;
        let entry = ckpt.task(task, env_name)?;
        Ok(Rvt2Extractor {
            model,
            meta: m.clone(),
            geometry: geometry(&m.tokens.backbone, m.tokens.grid, m.tokens.stride_px),
            zoom: ckpt.config.model.zoom,
            task: entry.embedding.clone(),
            task_name: entry.task.clone(),
            checkpoint: ckpt.dir.clone(),
            device,
        })
    }

    /// The provenance of the ROI files it writes.
    pub fn provenance(&self, frame_px: [usize; 2]) -> Provenance {
        let g = &self.geometry;
        Provenance::new(
            Source::Heatmap {
                model: "rvt2".into(),
                checkpoint: self.checkpoint.display().to_string(),
                step: self.meta.step as u64,
                backbone: self.meta.tokens.backbone.clone(),
                task: self.task_name.clone(),
                zoom: self.zoom,
            },
            &self.meta.tokens.camera,
            seeker_data::roi_file::ImageSize {
                width: frame_px[1],
                height: frame_px[0],
            },
            Some(TokenGrid {
                grid: [g.grid.0, g.grid.1],
                stride_px: g.stride_px,
                offset_px: g.offset_px,
                input_px: g.input_px,
            }),
        )
    }

    /// The heat maps `[n · Np]` (softmax over the patches) of frames with tokens `[n · Np · D]`
    /// and finger openings `[n]`.
    pub fn heatmaps(&self, tokens: &[f32], opening: &[f32]) -> Result<Vec<f32>> {
        let n = opening.len();
        let (np, d) = (self.meta.tokens.patches(), self.meta.tokens.dim);
        if tokens.len() != n * np * d {
            return Err(SeekerError::Invalid(format!(
                "rvt2: {} token values for {n} frames of {np} x {d}",
                tokens.len()
            )));
        }
        let dev = &self.device;
        let grip: Vec<f32> = opening
            .iter()
            .map(|o| (o - self.meta.gripper_mean) / self.meta.gripper_std)
            .collect();
        let task: Vec<f32> = (0..n).flat_map(|_| self.task.iter().copied()).collect();
        let logits = self.model.forward(
            Tensor::<1>::from_floats(tokens, dev).reshape([n, np, d]),
            Tensor::<1>::from_floats(grip.as_slice(), dev).reshape([n, 1]),
            Tensor::<1>::from_floats(task.as_slice(), dev).reshape([n, self.meta.task_dim]),
        );
        tensor_vec(softmax(logits, 1))
    }

    /// The box of one heat map `[Np]` in a view `(top, left, side)` of a `frame_px = [H, W]`
    /// frame: the square of side `min(H, W) / zoom` on the peak cell's centre, clipped.
    pub fn box_of(&self, map: &[f32], view: &ViewCrop, frame_px: [usize; 2]) -> BoxPx {
        let peak = (0..map.len())
            .max_by(|&a, &b| map[a].total_cmp(&map[b]).then(b.cmp(&a)))
            .unwrap_or(0);
        let cols = self.geometry.grid.1.max(1);
        let cell = self.geometry.cell_box(peak / cols, peak % cols);
        let c = view.to_frame(&cell, self.geometry.input_px);
        let (cx, cy) = ((c.x_min + c.x_max) / 2.0, (c.y_min + c.y_max) / 2.0);
        let (h, w) = (frame_px[0] as f32, frame_px[1] as f32);
        let half = h.min(w) / self.zoom / 2.0;
        BoxPx::new(
            (cx - half).clamp(0.0, w),
            (cy - half).clamp(0.0, h),
            (cx + half).clamp(0.0, w),
            (cy + half).clamp(0.0, h),
        )
    }

    /// The ROIs of every frame of demo `demo` of `ds` from its cached centre view.
    pub fn demo(&self, ds: &Dataset, demo: usize, tokens: &DemoTokens) -> Result<RoiDemo> {
        let opening = openings(ds, demo)?;
        let t = opening.len();
        if tokens.frames != t {
            return Err(SeekerError::file(
                ds.path(),
                format!(
                    "demo {demo}: {t} frames but the cache holds {}",
                    tokens.frames
                ),
            ));
        }
        let np = self.meta.tokens.patches();
        let frame_px = self.meta.tokens.frame_px;
        let mut fused = Vec::with_capacity(t * np);
        let mut boxes = Vec::with_capacity(t);
        let mut views = Vec::with_capacity(t);
        for start in (0..t).step_by(CHUNK) {
            let end = (start + CHUNK).min(t);
            let mut tok = Vec::new();
            for f in start..end {
                let v = tokens.tokens(f, 0).ok_or_else(|| {
                    SeekerError::Invalid(format!("feature cache: no tokens for frame {f} view 0"))
                })?;
                tok.extend_from_slice(&v);
            }
            let maps = self.heatmaps(&tok, &opening[start..end])?;
            for (i, f) in (start..end).enumerate() {
                let spec = tokens.views.get(f).and_then(|v| v.first()).ok_or_else(|| {
                    SeekerError::Invalid(format!("feature cache: no view 0 of frame {f}"))
                })?;
                let crop = ViewCrop {
                    top: spec.top as f32,
                    left: spec.left as f32,
                    side: spec.side as f32,
                };
                let map = &maps[i * np..(i + 1) * np];
                boxes.push(self.box_of(map, &crop, frame_px));
                views.push([crop.top, crop.left, crop.side]);
                fused.extend_from_slice(map);
            }
        }
        Ok(RoiDemo {
            boxes,
            view: Some(views),
            fused: Some(Rows::new(vec![np], fused)),
            ..RoiDemo::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pixel_lands_on_its_cell_in_every_view() {
        let g = CellGeometry::efficientnet_lite0();
        // The centre crop of a 240 frame: 224 at (8, 8), 1:1.
        assert_eq!(view_cell([8.0 + 7.5, 8.0 + 7.5], 8.0, 8.0, 224.0, &g), 0);
        assert_eq!(
            view_cell(
                [8.0 + 7.5 + 16.0 * 3.0, 8.0 + 7.5 + 16.0 * 5.0],
                8.0,
                8.0,
                224.0,
                &g
            ),
            5 * 14 + 3
        );
        // A 112 crop at (0, 120) is upsampled 2×: a cell is 8 stored pixels.
        assert_eq!(
            view_cell([120.0 + 3.75 + 8.0, 3.75], 0.0, 120.0, 112.0, &g),
            1
        );
        // A target outside the view clamps to the border cell.
        assert_eq!(view_cell([0.0, 239.0], 8.0, 8.0, 224.0, &g), 13 * 14);
    }

    #[test]
    fn the_shipped_config_spells_out_the_authors_values() {
        let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/rvt2/rvt2.toml");
        let cfg = Rvt2TrainConfig::load(&p).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cfg.model, Rvt2Model::default());
        assert_eq!(cfg.keyframes, Rvt2Keyframes::default());
        assert_eq!(cfg.optim, Rvt2Optim::default());
        assert_eq!(cfg.datasets.len(), 2);
    }

    #[test]
    fn defaults_are_the_authors_and_unknown_keys_are_refused() {
        let cfg: Rvt2TrainConfig = toml::from_str(
            r#"
            run_dir = "runs/rvt2"
            text_encoder = "weights/all-MiniLM-L6-v2"
            [[datasets]]
            path = "a.hdf5"
            features = "a.features"
            task = "stack"
            "#,
        )
        .unwrap();
        cfg.validate().unwrap();
        assert_eq!(cfg.model, Rvt2Model::default());
        assert_eq!(
            (cfg.model.hidden, cfg.model.depth, cfg.model.heads),
            (256, 4, 8)
        );
        assert_eq!((cfg.model.sigma_patches, cfg.model.zoom), (0.75, 4.0));
        assert_eq!(cfg.optim.batch_size, 128);
        assert_eq!(cfg.optim.weight_decay, 1e-4);
        assert_eq!(cfg.lr_at(0), 1e-4);
        assert_eq!(cfg.lr_at(100_000), 1e-4);
        assert_eq!(cfg.keyframes.rule(), KeyframeRule::default());
        // A partial [optim] keeps the authors' values for the keys it leaves out.
        let partial: Rvt2TrainConfig = toml::from_str(
            "run_dir = 'r'\ntext_encoder = 't'\n[[datasets]]\npath = 'a'\nfeatures = 'b'\ntask = 'c'\n[optim]\nbatch_size = 32\n",
        )
        .unwrap();
        assert_eq!(partial.optim.batch_size, 32);
        assert_eq!(
            (partial.optim.warmup_steps, partial.optim.weight_decay),
            (0, 1e-4)
        );
        assert_eq!(partial.optim.betas, [0.9, 0.999]);
        let bad = toml::from_str::<Rvt2TrainConfig>(
            "run_dir = 'r'\ntext_encoder = 't'\ndatasets = []\n[model]\nsigma = 1.0\n",
        );
        assert!(bad.unwrap_err().to_string().contains("sigma"));
    }
}
