//! A DP3 run, the paper's third use of the ROI: its experiment file, its training windows from
//! the point clouds `seeker pointcloud` writes, its checkpoint and its loop.
//!
//! The defaults are DP3's and the authors' visuomotor-stack's (`input/point_cloud.yaml`,
//! `encoder/dp3.yaml`, `policy_training_defaults.yaml`): absolute actions, two observation
//! frames, horizon 16, eight executed actions, batch 128, DP's AdamW and EMA, and DP3's
//! normalisation: every key, the cloud's channels included, min–max to [-1, 1] over the
//! training data (`mode='limits'`). The proprioception is the image rows' (eef position,
//! quaternion, fingers), where the authors use a 6-D rotation in place of the quaternion.
//!
//! ```text
//! checkpoint-NNNNNN/
//!     meta.json            kind "dp3", the row, the cloud (cameras, points, channels,
//!                          workspace, padding, filter), widths
//!     config.toml          the experiment
//!     normalizers.json     actions, proprioception and the cloud's channels
//!     policy.safetensors   the EMA policy
//!     state/               model, EMA and optimizer, for --resume
//! ```

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use seeker_data::normalize::RunningMinMax;
use seeker_data::pointcloud::Padding;
use seeker_data::{Dataset, Normalizers, WindowConfig, WindowSampler};
use seeker_model::diffusion_head::DiffusionHeadConfig;
use seeker_model::error::{ConfigError, Result, SeekerError};
use seeker_model::optim::{adamw, OptimConfig};
use seeker_model::proprio::ActionKind;
use seeker_model::run::{CheckpointDir, RunDir};
use seeker_model::scheduler::{DdpmScheduler, NoiseSchedule, Prediction};
use serde::{Deserialize, Serialize};

use crate::dp3::{Dp3EncoderConfig, Dp3Policy, Dp3PolicyConfig};
use crate::samples::{RawDemo, STATE_KEYS};

/// The `kind` of a DP3 experiment file and checkpoint.
pub const DP3_KIND: &str = "dp3";
/// The key of the cloud's normaliser.
pub const POINT_CLOUD: &str = "point_cloud";
pub const FORMAT: u32 = 1;

/// One training dataset and its point clouds.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dp3Dataset {
    /// The robomimic .hdf5 with depth (actions, proprioception, the depth's size).
    pub path: PathBuf,
    /// The sidecar of `seeker pointcloud --out`; absent: the clouds are in `path`
    /// (`--in-place`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub point_clouds: Option<PathBuf>,
}

/// The networks.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Dp3Model {
    /// absolute (the authors' `action_rep`) | delta.
    pub actions: ActionKind,
    pub horizon: usize,
    pub n_obs: usize,
    pub n_action_steps: usize,
    /// DP3's U-Net widths (a GPU's size; the shipped CPU configs take smaller ones).
    pub down_dims: Vec<usize>,
    pub step_embed_dim: usize,
    /// DP3's `encoder_output_dim`.
    pub point_dim: usize,
    /// DP3's `state_mlp_size` (64, 64).
    pub state_hidden: usize,
    /// DDIM steps at evaluation (DP3: 10).
    pub inference_steps: usize,
}

impl Default for Dp3Model {
    fn default() -> Self {
        Dp3Model {
            actions: ActionKind::Absolute,
            horizon: 16,
            n_obs: 2,
            n_action_steps: 8,
            down_dims: vec![512, 1024, 2048],
            step_embed_dim: 128,
            point_dim: 64,
            state_hidden: 64,
            inference_steps: 10,
        }
    }
}

/// Steps, checkpoints and the seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Dp3Schedule {
    pub steps: usize,
    pub checkpoint_every: usize,
    pub log_every: usize,
    pub seed: u64,
}

impl Default for Dp3Schedule {
    fn default() -> Self {
        Dp3Schedule {
            steps: 50_000,
            checkpoint_every: 500,
            log_every: 50,
            seed: 0,
        }
    }
}

/// A DP3 run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Dp3Config {
    /// Must be "dp3": what tells `seeker policy` this file from an image row's.
    pub kind: String,
    pub run_dir: PathBuf,
    /// The row's name in tables (`DP3 + manual crop`, `DP3 + Seeker filter`).
    pub row: String,
    pub datasets: Vec<Dp3Dataset>,
    #[serde(default)]
    pub model: Dp3Model,
    #[serde(default = "crate::config::policy_optim")]
    pub optim: OptimConfig,
    #[serde(default)]
    pub schedule: Dp3Schedule,
}

/// Whether the TOML file at `path` is a DP3 experiment (`kind = "dp3"`); false for anything
/// it cannot read, which the image rows' loader then reports.
pub fn is_dp3_config(path: &Path) -> bool {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| toml::from_str::<toml::Table>(&t).ok())
        .is_some_and(|t| t.get("kind").and_then(|k| k.as_str()) == Some(DP3_KIND))
}

/// Whether `path` (a run folder or a checkpoint) holds a DP3 checkpoint.
pub fn is_dp3_checkpoint(path: &Path) -> bool {
    CheckpointDir::open(path)
        .and_then(|c| c.json::<serde_json::Value>("meta.json", "a checkpoint's meta.json"))
        .is_ok_and(|m| m.get("kind").and_then(|k| k.as_str()) == Some(DP3_KIND))
}

impl Dp3Config {
    pub fn load(path: &Path) -> std::result::Result<Self, ConfigError> {
        seeker_model::error::load_toml(path, Dp3Config::validate)
    }

    pub fn to_toml(&self) -> std::result::Result<String, ConfigError> {
        seeker_model::error::to_toml(self, &self.run_dir)
    }

    /// The networks for `state_dim` proprioception, `channels` per point and `action_dim`
    /// actions.
    pub fn policy_config(
        &self,
        state_dim: usize,
        channels: usize,
        action_dim: usize,
    ) -> Dp3PolicyConfig {
        let m = &self.model;
        Dp3PolicyConfig::new(
            Dp3EncoderConfig::new(state_dim)
                .with_in_channels(channels)
                .with_point_dim(m.point_dim)
                .with_state_hidden(m.state_hidden)
                .with_n_obs(m.n_obs),
            action_dim,
        )
        .with_horizon(m.horizon)
        .with_n_action_steps(m.n_action_steps)
        .with_down_dims(m.down_dims.clone())
        .with_step_embed_dim(m.step_embed_dim)
        .with_inference_steps(m.inference_steps)
    }

    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.kind != DP3_KIND {
            return Err(format!(
                "kind is \"{}\", expected \"{DP3_KIND}\"",
                self.kind
            ));
        }
        if self.datasets.is_empty() {
            return Err("no [[datasets]]: give at least one (path, point_clouds)".into());
        }
        if self.row.trim().is_empty() {
            return Err("row must name the row (DP3 + manual crop, …)".into());
        }
        let m = &self.model;
        if m.down_dims.is_empty() || m.point_dim == 0 || m.state_hidden == 0 {
            return Err("model widths must be positive and down_dims non-empty".into());
        }
        if m.inference_steps == 0 || m.inference_steps > 100 {
            return Err(format!(
                "model.inference_steps {} must be in 1..=100 (the training schedule's steps)",
                m.inference_steps
            ));
        }
        if self.optim.batch_size == 0 || self.schedule.steps == 0 {
            return Err("optim.batch_size and schedule.steps must be at least 1".into());
        }
        DiffusionHeadConfig::new(1, 1)
            .with_horizon(m.horizon)
            .with_down_dims(m.down_dims.clone())
            .check_chunk(m.n_obs, m.n_action_steps)
    }
}

/// How the clouds were made (the `point_cloud` attribute `seeker pointcloud` writes on every
/// demo), and what closed loop needs to make them the same way.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CloudSpec {
    pub cameras: Vec<String>,
    pub points: usize,
    /// xyz | xyzrgb.
    pub channels: String,
    pub workspace_min_m: [f32; 3],
    pub workspace_max_m: [f32; 3],
    pub padding: Padding,
    /// The ROI file of the Seeker filter (absent: the manual crop only).
    #[serde(default)]
    pub filter: Option<String>,
    #[serde(default)]
    pub filter_camera: Option<String>,
    /// The filter boxes' source kind (`seeker`, `oracle`).
    #[serde(default)]
    pub filter_source: Option<String>,
    /// The depth images' `[height, width]`, from the dataset.
    #[serde(default)]
    pub depth_px: Option<[usize; 2]>,
}

impl CloudSpec {
    /// 3 or 6.
    pub fn channel_count(&self) -> std::result::Result<usize, String> {
        match self.channels.as_str() {
            "xyz" => Ok(3),
            "xyzrgb" => Ok(6),
            c => Err(format!(
                "point-cloud channels `{c}`, expected xyz or xyzrgb"
            )),
        }
    }

    pub fn colour(&self) -> bool {
        self.channels == "xyzrgb"
    }

    /// The same kind of cloud (the filter's file may differ between datasets).
    fn same_kind(&self, other: &CloudSpec) -> bool {
        let key = |c: &CloudSpec| {
            (
                c.cameras.clone(),
                c.points,
                c.channels.clone(),
                c.padding,
                c.filter.is_some(),
                c.filter_camera.clone(),
                c.filter_source.clone(),
                c.depth_px,
            )
        };
        key(self) == key(other)
    }

    /// Where the table's boxes come from, in words.
    pub fn filter_name(&self) -> String {
        match (&self.filter, &self.filter_source) {
            (None, _) => "manual crop".into(),
            (Some(_), Some(s)) => format!("manual crop + {s} filter"),
            (Some(_), None) => "manual crop + box filter".into(),
        }
    }
}

/// One batch.
#[derive(Debug, Clone)]
pub struct Dp3Batch {
    /// `[B, n_obs, P, C]`, normalised.
    pub points: Tensor<4>,
    /// `[B, n_obs, S]`, normalised.
    pub state: Tensor<3>,
    /// `[B, horizon, A]`, normalised.
    pub actions: Tensor<3>,
}

struct Dp3Demo {
    len: usize,
    /// `[T, P, C]` normalised.
    points: Vec<f32>,
    /// `[T, S]` normalised.
    state: Vec<f32>,
    /// `[T, A]` normalised.
    actions: Vec<f32>,
}

/// Every dataset's demos and clouds, in memory.
pub struct Dp3Set {
    demos: Vec<Vec<Dp3Demo>>,
    pub normalizers: Normalizers,
    pub cloud: CloudSpec,
    pub env_names: Vec<Option<String>>,
    pub state_dim: usize,
    pub action_dim: usize,
    pub channels: usize,
    /// Training frames whose cloud was empty after filtering (all padding).
    pub empty_frames: usize,
    pub frames: usize,
    window: WindowConfig,
    sampler: WindowSampler,
}

/// The cloud settings of `clouds`' demo `i`, with the depth size of `ds`.
fn cloud_spec(clouds: &Dataset, i: usize, ds: &Dataset) -> Result<CloudSpec> {
    let name = &clouds.demos()[i].name;
    let text = clouds.demo_string_attr(i, "point_cloud").ok_or_else(|| {
        SeekerError::file(
            clouds.path(),
            format!(
                "data/{name}: no `point_cloud` attribute; make the clouds with `seeker pointcloud`"
            ),
        )
    })?;
    let mut spec: CloudSpec = serde_json::from_str(&text).map_err(|e| {
        SeekerError::file(
            clouds.path(),
            format!("data/{name}: attribute point_cloud: {e}"),
        )
    })?;
    spec.channel_count()
        .map_err(|e| SeekerError::file(clouds.path(), e))?;
    if spec.filter.is_some() && spec.filter_source.is_none() {
        // Clouds made before the source was recorded: ask the ROI file.
        if let Some(f) = spec
            .filter
            .as_deref()
            .and_then(|p| seeker_data::RoiFile::open(p).ok())
        {
            spec.filter_source = Some(f.provenance().source.kind().to_string());
        }
    }
    let cam = spec.cameras.first().ok_or_else(|| {
        SeekerError::file(clouds.path(), format!("data/{name}: a cloud of no camera"))
    })?;
    let key = format!("obs/{cam}_depth");
    let a = ds.array(0, &key).map_err(|_| {
        SeekerError::file(
            ds.path(),
            format!(
                "data/{}/{key}: no depth; give as `path` the dataset the clouds were made from",
                ds.demos()[0].name
            ),
        )
    })?;
    spec.depth_px = match a.shape() {
        [_, h, w, 1] => Some([*h, *w]),
        s => {
            return Err(SeekerError::file(
                ds.path(),
                format!("{key}: expected [T, H, W, 1], found {s:?}"),
            ))
        }
    };
    Ok(spec)
}

impl Dp3Set {
    /// Opens every dataset and its clouds, checks that they agree, fits the normalisers (or
    /// takes `normalizers`, on resume).
    pub fn load(cfg: &Dp3Config, normalizers: Option<Normalizers>) -> Result<Self> {
        cfg.validate().map_err(SeekerError::Invalid)?;
        let kind = cfg.model.actions;
        let mut opened = Vec::new();
        let mut spec: Option<CloudSpec> = None;
        for d in &cfg.datasets {
            let ds = Dataset::open(&d.path)?;
            if ds.demos().is_empty() {
                return Err(SeekerError::file(&d.path, "holds no demos"));
            }
            let clouds = match &d.point_clouds {
                Some(p) => Dataset::open_sidecar(p)?,
                None => ds.clone(),
            };
            let index: HashMap<&str, usize> = clouds
                .demos()
                .iter()
                .enumerate()
                .map(|(i, c)| (c.name.as_str(), i))
                .collect();
            let mut map = Vec::with_capacity(ds.demos().len());
            for demo in ds.demos() {
                let i = *index.get(demo.name.as_str()).ok_or_else(|| {
                    SeekerError::file(
                        clouds.path(),
                        format!("no clouds for {} of {}", demo.name, d.path.display()),
                    )
                })?;
                map.push(i);
            }
            let s = cloud_spec(&clouds, map[0], &ds)?;
            match &spec {
                None => spec = Some(s),
                Some(first) if !first.same_kind(&s) => {
                    return Err(SeekerError::file(
                        clouds.path(),
                        format!(
                            "clouds of another kind than the first dataset's: {s:?} vs {first:?}"
                        ),
                    ))
                }
                Some(_) => {}
            }
            if ds.array(0, kind.key()).is_err() {
                return Err(SeekerError::file(
                    &d.path,
                    format!("no `{}` in demo 0", kind.key()),
                ));
            }
            opened.push((ds, clouds, map));
        }
        let Some(cloud) = spec else {
            return Err(SeekerError::Invalid("no datasets".into()));
        };
        let channels = cloud.channel_count().map_err(SeekerError::Invalid)?;
        let mut keys = vec![kind.key()];
        keys.extend(STATE_KEYS);
        let fresh = normalizers.is_none();
        let mut normalizers = match normalizers {
            Some(n) => n,
            None => {
                let all: Vec<Dataset> = opened.iter().map(|(ds, _, _)| ds.clone()).collect();
                Normalizers::fit(&all, &keys)?
            }
        };
        let raw_dim = normalizers.get(kind.key())?.dim();
        if kind == ActionKind::Absolute && raw_dim != 7 {
            return Err(SeekerError::Invalid(format!(
                "{}: {raw_dim} values per frame, expected 7 (position, axis-angle, gripper)",
                kind.key()
            )));
        }
        let dims: Vec<usize> = STATE_KEYS
            .iter()
            .map(|k| normalizers.get(k).map(|n| n.dim()))
            .collect::<std::result::Result<_, _>>()?;
        let p = cloud.points;
        let mut raw_points = Vec::new();
        let mut empty_frames = 0;
        let mut frames = 0;
        for (ds, clouds, map) in &opened {
            let mut list = Vec::with_capacity(map.len());
            for (i, &ci) in map.iter().enumerate() {
                let d = &ds.demos()[i];
                let key = "obs/point_cloud";
                let a = clouds.array(ci, key)?;
                if a.shape() != [d.len, p, channels] {
                    return Err(SeekerError::file(
                        clouds.path(),
                        format!(
                            "data/{}/{key}: expected [{}, {p}, {channels}], found {:?}",
                            d.name,
                            d.len,
                            a.shape()
                        ),
                    ));
                }
                let v = a.read_all_f32()?;
                crate::samples::check_finite(clouds.path(), &d.name, key, &v, p * channels)?;
                if let Ok(real) = clouds.array(ci, "obs/point_cloud_real") {
                    empty_frames += real.read_all_f32()?.iter().filter(|&&r| r == 0.0).count();
                }
                frames += d.len;
                list.push((RawDemo::read(ds, i, &dims, kind, raw_dim)?, v));
            }
            raw_points.push(list);
        }
        if fresh {
            let mut fit = RunningMinMax::new(channels);
            for (_, v) in raw_points.iter().flatten() {
                fit.update(v)?;
            }
            normalizers
                .keys
                .insert(POINT_CLOUD.to_string(), fit.finish()?);
        }
        let pc_norm = normalizers.get(POINT_CLOUD)?.clone();
        if pc_norm.dim() != channels {
            return Err(SeekerError::Invalid(format!(
                "the point-cloud normaliser has {} channels, the clouds {channels}",
                pc_norm.dim()
            )));
        }
        let mut demos = Vec::with_capacity(raw_points.len());
        for list in raw_points {
            let mut out = Vec::with_capacity(list.len());
            for (raw, mut points) in list {
                let (state, actions) = raw.normalised(&normalizers, &dims, kind)?;
                pc_norm.normalize(&mut points);
                out.push(Dp3Demo {
                    len: state.len() / dims.iter().sum::<usize>().max(1),
                    points,
                    state,
                    actions,
                });
            }
            demos.push(out);
        }
        let m = &cfg.model;
        let window = crate::samples::policy_window(m.n_obs, m.horizon, m.n_action_steps);
        let episodes: Vec<Vec<usize>> = demos
            .iter()
            .map(|l| l.iter().map(|d| d.len).collect())
            .collect();
        let sampler = WindowSampler::new(&window, &episodes, cfg.schedule.seed)?;
        Ok(Dp3Set {
            demos,
            normalizers,
            cloud,
            env_names: opened
                .iter()
                .map(|(ds, _, _)| ds.env_name().map(str::to_string))
                .collect(),
            state_dim: dims.iter().sum(),
            action_dim: seeker_model::proprio::action_dim(kind),
            channels,
            empty_frames,
            frames,
            window,
            sampler,
        })
    }

    /// Windows in one pass over the data.
    pub fn windows(&self) -> usize {
        self.sampler.len()
    }

    /// Batch `step`: samples `step·B .. (step+1)·B` of the sampler's endless order.
    pub fn batch(&self, step: usize, batch_size: usize, device: &Device) -> Result<Dp3Batch> {
        let (to, h) = (self.window.n_obs_steps, self.window.horizon);
        let pc = self.cloud.points * self.channels;
        let (s, a) = (self.state_dim, self.action_dim);
        let mut points = Vec::with_capacity(batch_size * to * pc);
        let mut state = Vec::with_capacity(batch_size * to * s);
        let mut actions = Vec::with_capacity(batch_size * h * a);
        for i in 0..batch_size {
            let w = self.sampler.nth((step * batch_size + i) as u64);
            let demo = &self.demos[w.source][w.demo];
            for f in self.window.obs_frames(w.t, demo.len) {
                points.extend_from_slice(&demo.points[f * pc..(f + 1) * pc]);
                state.extend_from_slice(&demo.state[f * s..(f + 1) * s]);
            }
            for f in self.window.action_frames(w.t, demo.len) {
                actions.extend_from_slice(&demo.actions[f * a..(f + 1) * a]);
            }
        }
        Ok(Dp3Batch {
            points: Tensor::<1>::from_floats(points.as_slice(), device).reshape([
                batch_size,
                to,
                self.cloud.points,
                self.channels,
            ]),
            state: Tensor::<1>::from_floats(state.as_slice(), device).reshape([batch_size, to, s]),
            actions: Tensor::<1>::from_floats(actions.as_slice(), device)
                .reshape([batch_size, h, a]),
        })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Dp3Meta {
    pub format: u32,
    /// "dp3".
    pub kind: String,
    pub step: usize,
    pub row: String,
    pub cloud: CloudSpec,
    pub env_names: Vec<Option<String>>,
    pub state_keys: Vec<String>,
    pub state_dim: usize,
    pub action_dim: usize,
    /// Training frames whose cloud was all padding.
    pub empty_frames: usize,
    pub frames: usize,
}

/// A finished DP3 checkpoint.
pub struct Dp3Checkpoint {
    pub dir: PathBuf,
    pub meta: Dp3Meta,
    pub config: Dp3Config,
    pub normalizers: Normalizers,
    folder: CheckpointDir,
}

impl Dp3Checkpoint {
    /// A checkpoint folder, or the latest checkpoint of a run folder.
    pub fn open(path: &Path) -> Result<Self> {
        let folder = CheckpointDir::open(path)?;
        let meta: Dp3Meta = folder.json("meta.json", "a DP3 checkpoint's meta.json")?;
        if meta.kind != DP3_KIND || meta.format != FORMAT {
            return Err(SeekerError::file(
                folder.path("meta.json"),
                format!(
                    "a checkpoint of kind {} format {} (this build reads {DP3_KIND} format {FORMAT})",
                    meta.kind, meta.format
                ),
            ));
        }
        let config = Dp3Config::load(&folder.path("config.toml"))?;
        let normalizers = folder.normalizers()?;
        Ok(Dp3Checkpoint {
            dir: folder.dir.clone(),
            meta,
            config,
            normalizers,
            folder,
        })
    }

    pub fn policy_config(&self) -> Result<Dp3PolicyConfig> {
        let channels = self
            .meta
            .cloud
            .channel_count()
            .map_err(|e| SeekerError::file(self.folder.path("meta.json"), e))?;
        Ok(self
            .config
            .policy_config(self.meta.state_dim, channels, self.meta.action_dim))
    }

    /// The EMA policy, for evaluation.
    pub fn policy(&self, device: &Device) -> Result<Dp3Policy> {
        let model = self
            .policy_config()?
            .init(device)
            .map_err(SeekerError::Invalid)?;
        self.folder
            .load_safetensors("policy.safetensors", model, "DP3 policy of this config")
    }
}

/// One logged step.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct Dp3StepLog {
    pub step: usize,
    pub loss: f32,
    pub lr: f64,
    pub steps_per_s: f64,
    pub elapsed_s: f64,
}

/// DP3's training loop: sample prediction through DP's 100-step DDPM schedule, AdamW, cosine
/// schedule and EMA.
pub struct Dp3Trainer {
    pub cfg: Dp3Config,
    pub data: Dp3Set,
    pub meta: Dp3Meta,
    model: Dp3Policy,
    ema: Dp3Policy,
    optim: ModuleOptimizer,
    scheduler: DdpmScheduler,
    device: Device,
    pub step: usize,
}

impl Dp3Trainer {
    /// A new run, or (with `resume`) the run in `cfg.run_dir` from its latest checkpoint.
    pub fn new(cfg: Dp3Config, resume: bool) -> Result<Self> {
        let device = seeker_model::device::training();
        let ckpt = match RunDir::new(&cfg.run_dir).start(resume)? {
            Some(dir) => Some(Dp3Checkpoint::open(&dir.dir)?),
            None => None,
        };
        if let Some(c) = &ckpt {
            seeker_model::run::check_resume(&c.config, &cfg, &c.dir, |s, g| {
                s.schedule.steps = g.schedule.steps
            })?;
        }
        let data = Dp3Set::load(&cfg, ckpt.as_ref().map(|c| c.normalizers.clone()))?;
        device.seed(cfg.schedule.seed);
        let mut model = cfg
            .policy_config(data.state_dim, data.channels, data.action_dim)
            .init(&device)
            .map_err(SeekerError::Invalid)?;
        let mut ema = model.clone();
        let (optim, step) = match &ckpt {
            Some(c) => {
                if c.meta.cloud != data.cloud {
                    return Err(SeekerError::file(
                        c.dir.join("meta.json"),
                        "was trained on other clouds than the config's datasets give",
                    ));
                }
                c.folder.load_state("model", &mut model)?;
                c.folder.load_state("ema", &mut ema)?;
                (c.folder.optimizer(&cfg.optim)?, c.meta.step)
            }
            None => (adamw(&cfg.optim), 0),
        };
        let meta = Dp3Meta {
            format: FORMAT,
            kind: DP3_KIND.into(),
            step,
            row: cfg.row.clone(),
            cloud: data.cloud.clone(),
            env_names: data.env_names.clone(),
            state_keys: STATE_KEYS.iter().map(|s| s.to_string()).collect(),
            state_dim: data.state_dim,
            action_dim: data.action_dim,
            empty_frames: data.empty_frames,
            frames: data.frames,
        };
        let schedule = NoiseSchedule::diffusion_policy().with_prediction(Prediction::Sample);
        Ok(Dp3Trainer {
            cfg,
            data,
            meta,
            model,
            ema,
            optim,
            scheduler: DdpmScheduler::new(schedule, 100),
            device,
            step,
        })
    }

    pub fn parameters(&self) -> usize {
        self.model.num_params()
    }

    /// One optimizer step, its loss read back.
    pub fn step(&mut self) -> Result<Dp3StepLog> {
        self.step_reading(true)
    }

    /// One optimizer step; the loss is read back (and checked) only with `read`.
    pub fn step_reading(&mut self, read: bool) -> Result<Dp3StepLog> {
        let step = self.step;
        let cfg = &self.cfg;
        let lr = cfg.optim.lr_at(step, cfg.schedule.steps);
        let mut rng = crate::train::step_rng(&self.device, cfg.schedule.seed, step);
        let batch = self.data.batch(step, cfg.optim.batch_size, &self.device)?;
        let loss = self.model.compute_loss(
            batch.points,
            batch.state,
            batch.actions,
            &self.scheduler,
            &mut rng,
        )?;
        let decay = cfg.optim.ema_decay_after(step);
        let value = crate::train::read_loss(&loss, step, read)?;
        crate::train::descend(
            loss,
            lr,
            decay,
            &mut self.optim,
            &mut self.model,
            &mut self.ema,
        );
        self.step += 1;
        Ok(Dp3StepLog {
            step,
            loss: value,
            lr,
            ..Dp3StepLog::default()
        })
    }

    /// Writes a checkpoint of the current step atomically (two kept).
    pub fn save(&mut self) -> Result<PathBuf> {
        self.meta.step = self.step;
        let toml = self.cfg.to_toml()?;
        let w = RunDir::new(&self.cfg.run_dir).begin(self.step)?;
        w.safetensors("policy.safetensors", &self.ema)?;
        w.json("meta.json", &self.meta)?;
        w.text("config.toml", &toml)?;
        w.normalizers(&self.data.normalizers)?;
        w.state("model", &self.model)?;
        w.state("ema", &self.ema)?;
        w.optimizer(&self.optim)?;
        w.commit(2, &[])
    }

    /// The EMA policy.
    pub fn ema(&self) -> &Dp3Policy {
        &self.ema
    }
}
