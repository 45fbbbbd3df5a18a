//! Training samples for Seeker from the feature cache (the fast path): several tasks' datasets
//! at once, each with its task embedding; Diffusion Policy's windows of 2 observation frames
//! and a 16-step action chunk; a random cached view (crop + Random Overlay) per frame.
//!
//! Sample `i` of the run is window `sampler.nth(i)` and its views come from a generator
//! seeded by `(seed, i)`, so a resumed run draws exactly the batches an uninterrupted one would.

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seeker_data::{Dataset, Normalizers, WindowConfig, WindowSampler};
use seeker_vision::cache::{DemoTokens, FeatureCache};

use crate::config::{DatasetSpec, TrainConfig};
use crate::error::{Result, SeekerError};
use crate::seeker::Batch;

pub const ACTIONS: &str = "actions";
pub const EEF_POS: &str = "obs/robot0_eef_pos";
pub const GRIPPER: &str = "obs/robot0_gripper_qpos";
pub const EEF_QUAT: &str = "obs/robot0_eef_quat";

/// The low-dimensional keys Seeker reads, normalised to [-1, 1] over all training datasets.
pub fn lowdim_keys(rotation: bool) -> Vec<&'static str> {
    let mut keys = vec![ACTIONS, EEF_POS, GRIPPER];
    if rotation {
        keys.push(EEF_QUAT);
    }
    keys
}

/// Seeker's proprioception of one demo, normalised: `[T, S]` (eef translation, gripper
/// [, rotation]).
pub fn proprioception(
    dataset: &Dataset,
    demo: usize,
    normalizers: &Normalizers,
    rotation: bool,
) -> Result<Vec<f32>> {
    let keys = &lowdim_keys(rotation)[1..];
    let len = dataset
        .demos()
        .get(demo)
        .map(|d| d.len)
        .ok_or_else(|| SeekerError::Invalid(format!("demo index {demo} out of range")))?;
    let mut parts = Vec::with_capacity(keys.len());
    for key in keys {
        let mut v = dataset.array(demo, key)?.read_all_f32()?;
        let norm = normalizers.get(key)?;
        if v.len() != len * norm.dim() {
            return Err(SeekerError::file(
                dataset.path(),
                format!(
                    "{key}: expected {len} x {} values, found {}",
                    norm.dim(),
                    v.len()
                ),
            ));
        }
        norm.normalize(&mut v);
        parts.push((v, norm.dim()));
    }
    let s: usize = parts.iter().map(|p| p.1).sum();
    let mut out = Vec::with_capacity(len * s);
    for t in 0..len {
        for (v, d) in &parts {
            out.extend_from_slice(&v[t * d..(t + 1) * d]);
        }
    }
    Ok(out)
}

/// What the tokens are: the backbone that made the cache and its grid.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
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

struct DemoData {
    len: usize,
    tokens: DemoTokens,
    /// `[T, S]`, normalised.
    state: Vec<f32>,
    /// `[T, A]`, normalised.
    actions: Vec<f32>,
}

struct TaskData {
    embedding: Vec<f32>,
    demos: Vec<DemoData>,
}

/// Every training task's demos, in memory except the memory-mapped tokens.
pub struct TrainingSet {
    tasks: Vec<TaskData>,
    /// Each dataset's `env_name`, in config order.
    pub env_names: Vec<Option<String>>,
    pub normalizers: Normalizers,
    pub tokens: TokenInfo,
    pub views: usize,
    pub state_dim: usize,
    pub action_dim: usize,
    pub task_dim: usize,
    window: WindowConfig,
    sampler: WindowSampler,
    seed: u64,
}

impl TrainingSet {
    /// Opens every dataset and its cache, checks that they match, fits the normalisers (or
    /// uses `normalizers`, on resume) and embeds each task string with `embed`.
    pub fn load(
        cfg: &TrainConfig,
        normalizers: Option<Normalizers>,
        embed: &mut dyn FnMut(&str) -> Result<Vec<f32>>,
    ) -> Result<Self> {
        let mut opened = Vec::with_capacity(cfg.datasets.len());
        let mut tokens: Option<TokenInfo> = None;
        for spec in &cfg.datasets {
            let (ds, cache) = open_pair(spec)?;
            let info = TokenInfo::of_cache(&cache);
            match &tokens {
                None => tokens = Some(info),
                Some(first) => first.check_same(&info, &spec.features.display().to_string())?,
            }
            opened.push((spec, ds, cache));
        }
        let tokens = tokens.ok_or_else(|| SeekerError::Invalid("no datasets".into()))?;
        let keys = lowdim_keys(cfg.model.rotation);
        let normalizers = match normalizers {
            Some(n) => n,
            None => {
                let all: Vec<Dataset> = opened.iter().map(|(_, ds, _)| ds.clone()).collect();
                Normalizers::fit(&all, &keys)?
            }
        };
        let action_dim = normalizers.get(ACTIONS)?.dim();
        let state_dim: usize = keys[1..]
            .iter()
            .map(|k| normalizers.get(k).map(|n| n.dim()))
            .sum::<std::result::Result<usize, _>>()?;
        if state_dim != cfg.state_dim() {
            return Err(SeekerError::Invalid(format!(
                "proprioception has {state_dim} values per frame ({}), expected {}",
                keys[1..].join(" + "),
                cfg.state_dim()
            )));
        }
        let mut tasks = Vec::with_capacity(opened.len());
        let mut task_dim = 0;
        let mut views = usize::MAX;
        for (spec, ds, cache) in &opened {
            let embedding = embed(&spec.task)?;
            task_dim = embedding.len();
            views = views.min(cache.meta().views);
            let mut demos = Vec::with_capacity(ds.demos().len());
            for (i, d) in ds.demos().iter().enumerate() {
                let mut actions = ds.array(i, ACTIONS)?.read_all_f32()?;
                normalizers.get(ACTIONS)?.normalize(&mut actions);
                demos.push(DemoData {
                    len: d.len,
                    tokens: cache.demo(&d.name)?,
                    state: proprioception(ds, i, &normalizers, cfg.model.rotation)?,
                    actions,
                });
            }
            tasks.push(TaskData { embedding, demos });
        }
        let env_names = opened
            .iter()
            .map(|(_, ds, _)| ds.env_name().map(str::to_string))
            .collect();
        let window = WindowConfig {
            n_obs_steps: cfg.model.n_obs,
            horizon: cfg.model.horizon,
            // DP: pad_after = n_action_steps − 1 = 7.
            pad_after: 7.min(cfg.model.horizon - 1),
        };
        let episodes: Vec<Vec<usize>> = tasks
            .iter()
            .map(|t| t.demos.iter().map(|d| d.len).collect())
            .collect();
        let sampler = WindowSampler::new(&window, &episodes, cfg.schedule.seed)?;
        Ok(TrainingSet {
            tasks,
            env_names,
            normalizers,
            tokens,
            views,
            state_dim,
            action_dim,
            task_dim,
            window,
            sampler,
            seed: cfg.schedule.seed,
        })
    }

    /// The text embedding of dataset `i`'s task string.
    pub fn task_embedding(&self, i: usize) -> Option<&[f32]> {
        self.tasks.get(i).map(|t| t.embedding.as_slice())
    }

    /// Windows in one pass over the data.
    pub fn windows(&self) -> usize {
        self.sampler.len()
    }

    /// Batch `step` of the run: samples `step·B .. (step+1)·B` of the sampler's endless
    /// shuffled order. With `augmented`, each frame takes a random cached view.
    /// → tokens `[B, To, Np, D]`, task `[B, E]`, state `[B, To, S]`, actions `[B, H, A]`.
    pub fn batch(&self, step: usize, batch_size: usize, augmented: bool, device: &Device) -> Batch {
        let to = self.window.n_obs_steps;
        let h = self.window.horizon;
        let (np, d) = (self.tokens.patches(), self.tokens.dim);
        let mut tok = Vec::with_capacity(batch_size * to * np * d);
        let mut task = Vec::with_capacity(batch_size * self.task_dim);
        let mut state = Vec::with_capacity(batch_size * to * self.state_dim);
        let mut actions = Vec::with_capacity(batch_size * h * self.action_dim);
        for i in 0..batch_size {
            let n = (step * batch_size + i) as u64;
            let w = self.sampler.nth(n);
            let mut rng =
                ChaCha8Rng::seed_from_u64(self.seed ^ n.wrapping_mul(0xD1B5_4A32_D192_ED03));
            let t = &self.tasks[w.source];
            let demo = &t.demos[w.demo];
            task.extend_from_slice(&t.embedding);
            for f in self.window.obs_frames(w.t, demo.len) {
                let view = if augmented && self.views > 1 {
                    rng.random_range(0..self.views)
                } else {
                    0
                };
                match demo.tokens.tokens(f, view) {
                    Some(v) => tok.extend_from_slice(&v),
                    None => tok.extend(std::iter::repeat_n(0.0, np * d)),
                }
                let s = self.state_dim;
                state.extend_from_slice(&demo.state[f * s..(f + 1) * s]);
            }
            for f in self.window.action_frames(w.t, demo.len) {
                let a = self.action_dim;
                actions.extend_from_slice(&demo.actions[f * a..(f + 1) * a]);
            }
        }
        Batch {
            tokens: Tensor::<1>::from_floats(tok.as_slice(), device)
                .reshape([batch_size, to, np, d]),
            task: Tensor::<1>::from_floats(task.as_slice(), device)
                .reshape([batch_size, self.task_dim]),
            state: Tensor::<1>::from_floats(state.as_slice(), device).reshape([
                batch_size,
                to,
                self.state_dim,
            ]),
            actions: Tensor::<1>::from_floats(actions.as_slice(), device).reshape([
                batch_size,
                h,
                self.action_dim,
            ]),
        }
    }
}

/// A dataset and its feature cache, checked against each other.
pub fn open_pair(spec: &DatasetSpec) -> Result<(Dataset, FeatureCache)> {
    let ds = Dataset::open(&spec.path)?;
    if ds.demos().is_empty() {
        return Err(SeekerError::file(
            &spec.path,
            "holds no demos; nothing to train on",
        ));
    }
    let cache = FeatureCache::open(&spec.features)?;
    cache.check_dataset(&ds)?;
    Ok((ds, cache))
}
