//! Training samples for Seeker: several tasks' datasets at once, each with its task
//! embedding; Diffusion Policy's windows of 2 observation frames and a 16-step action chunk.
//! Tokens come from the feature cache (the fast path: a random cached view, crop + Random
//! Overlay, per frame) or from the stored frames through the frozen backbone every step (a
//! fresh random crop and overlay per frame; for datasets too large to cache, or a machine
//! whose backbone is fast enough).
//!
//! Sample `i` of the run is window `sampler.nth(i)` and its views come from a generator
//! seeded by `(seed, i)`, so a resumed run draws exactly the batches an uninterrupted one would.

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seeker_data::image::{Image, RandomOverlay, TextureBank};
use seeker_data::{Dataset, Normalizers, WindowConfig, WindowSampler};
use seeker_vision::cache::{
    centre_view, crop_side, random_view, render_view, DemoTokens, FeatureCache, ViewSpec,
};
use seeker_vision::{preprocess, Backbone, BackboneKind};

use crate::backbone_device::DeviceVit;
use crate::checkpoint::{FirstViewInfo, TokenInfo};
use crate::config::{DatasetSpec, PixelSection, TrainConfig};
use crate::error::{Result, SeekerError};
use crate::proprio::{self, keys_for};
use crate::seeker::Batch;

/// The frozen first-view Seeker a second view's head conditions on (sequential multi-view,
/// §4), as training data needs it: what it is, and its context of every frame. The caller
/// (the trainer) runs that Seeker; loading samples never runs a model.
pub trait FirstViewSource {
    fn info(&self) -> &FirstViewInfo;
    /// The context `[T·D₁]` of every demo of `ds`, in demo order.
    fn contexts(&mut self, spec: &DatasetSpec, ds: &Dataset) -> Result<Vec<Vec<f32>>>;
}

struct DemoData {
    len: usize,
    /// The cached tokens; `None` on the pixel path.
    tokens: Option<DemoTokens>,
    /// `[T, S]`, normalised.
    state: Vec<f32>,
    /// `[T, S_h]`: the head's own proprioception (empty when it reads `state`).
    head_state: Vec<f32>,
    /// `[T, A]`, normalised.
    actions: Vec<f32>,
    /// `[T, D₁]`: the frozen first-view Seeker's contexts (empty for a single view).
    first_view: Vec<f32>,
}

struct TaskData {
    embedding: Vec<f32>,
    demos: Vec<DemoData>,
    dataset: Dataset,
}

/// The pixel path: the frozen backbone and the augmentations it applies every step.
struct Pixels {
    backbone: Backbone,
    /// The ViT on burn's device in a GPU build (`device::backend_name()` is not `flex`), so that
    /// a batch's tokens are computed where the model trains: the frames go up, no token comes
    /// back. `None` on `flex` (the CPU kernels are faster there) and for EfficientNet.
    on_device: Option<DeviceVit>,
    textures: TextureBank,
    overlay: RandomOverlay,
    /// `obs/<camera>_image`.
    key: String,
    frame_px: [usize; 2],
    /// Side of the random crop in stored pixels (224 of 240).
    crop_px: usize,
}

impl Pixels {
    fn load(p: &PixelSection, first: &Dataset, seed: u64) -> Result<Self> {
        let kind: BackboneKind = p
            .backbone
            .parse()
            .map_err(|e| SeekerError::Invalid(format!("pixels.backbone {:?}: {e}", p.backbone)))?;
        let backbone = Backbone::load(kind, &p.weights)?;
        let on_device = match backbone.vit() {
            Some(vit) if crate::device::backend_name() != "flex" => {
                Some(DeviceVit::new(vit, &crate::device::inference()))
            }
            _ => None,
        };
        let textures = if p.textures.as_os_str().is_empty() {
            TextureBank::procedural(64, 256, seed)?
        } else {
            TextureBank::from_folder(&p.textures)?
        };
        let overlay = RandomOverlay::new(p.overlay_alpha, p.overlay_prob)?;
        let key = format!("obs/{}_image", p.camera);
        let shape = first.array(0, &key)?.shape().to_vec();
        let [_, h, w, 3] = shape[..] else {
            return Err(SeekerError::file(
                first.path(),
                format!("{key}: expected uint8 [T, H, W, 3], found {shape:?}"),
            ));
        };
        Ok(Pixels {
            backbone,
            on_device,
            textures,
            overlay,
            key,
            frame_px: [h, w],
            crop_px: crop_side(h.min(w)),
        })
    }

    /// images `N × [224, 224, 3]` → patch tokens `[N, Np, D]` on `device`.
    fn tokens(&self, images: &[Image<u8>], device: &Device) -> Result<Tensor<3>> {
        let n = images.len();
        match &self.on_device {
            Some(vit) => {
                let px = preprocess::to_nchw(images, &self.backbone.kind().normalization())?;
                let x = Tensor::<1>::from_floats(px.as_slice(), vit.device()).reshape([
                    n,
                    3,
                    preprocess::INPUT_SIZE,
                    preprocess::INPUT_SIZE,
                ]);
                Ok(vit.forward(x).patches.to_device(device))
            }
            None => {
                let t = self.backbone.embed(images)?;
                Ok(
                    Tensor::<1>::from_floats(t.patches.as_slice(), device).reshape([
                        n,
                        t.patches_per_image(),
                        t.dim,
                    ]),
                )
            }
        }
    }

    fn info(&self, camera: &str) -> TokenInfo {
        let kind = self.backbone.kind();
        TokenInfo {
            backbone: kind.name().to_string(),
            weights_sha256: self.backbone.weights_sha256().to_string(),
            camera: camera.to_string(),
            grid: [kind.grid().0, kind.grid().1],
            dim: kind.dim(),
            stride_px: kind.stride(),
            frame_px: self.frame_px,
        }
    }

    /// The centre view, or a random crop with Random Overlay.
    fn view(&self, augmented: bool, rng: &mut ChaCha8Rng) -> ViewSpec {
        if augmented {
            random_view(
                self.frame_px,
                self.crop_px,
                &self.overlay,
                &self.textures,
                rng,
            )
        } else {
            centre_view(self.frame_px, self.crop_px)
        }
    }

    /// Frame `frame` of demo `demo` through `view` and the backbone input pipeline.
    fn render(
        &self,
        ds: &Dataset,
        demo: usize,
        frame: usize,
        view: &ViewSpec,
    ) -> Result<Image<u8>> {
        let images = ds.array(demo, &self.key)?;
        let shape = images.shape();
        if shape.get(1..) != Some(&[self.frame_px[0], self.frame_px[1], 3][..]) {
            return Err(SeekerError::file(
                ds.path(),
                format!(
                    "demo {demo} {}: frames {:?}, expected {:?} like the first demo",
                    self.key,
                    shape,
                    [self.frame_px[0], self.frame_px[1], 3]
                ),
            ));
        }
        let px: Vec<u8> = images.read_rows(frame, frame + 1)?;
        let img = Image::new(self.frame_px[0], self.frame_px[1], 3, px)?;
        Ok(render_view(
            &img,
            view,
            self.overlay.alpha(),
            &self.textures,
        )?)
    }
}

/// Every training task's demos, in memory except the memory-mapped tokens.
pub struct TrainingSet {
    tasks: Vec<TaskData>,
    /// Each dataset's `env_name`, in config order.
    pub env_names: Vec<Option<String>>,
    pub normalizers: Normalizers,
    pub tokens: TokenInfo,
    /// Cached views per frame (the fewest over the datasets); 0 on the pixel path.
    pub views: usize,
    pub state_dim: usize,
    /// Width of the head's own proprioception (0: the head reads `state`).
    pub head_state_dim: usize,
    pub action_dim: usize,
    pub task_dim: usize,
    /// σ of the Gaussian noise on the query's state (`model.proprio_noise`).
    proprio_noise: f32,
    window: WindowConfig,
    sampler: WindowSampler,
    seed: u64,
    pixels: Option<Pixels>,
    /// The first view this Seeker's head conditions on (sequential multi-view).
    pub first_view: Option<FirstViewInfo>,
}

impl TrainingSet {
    /// Opens every dataset and its cache, checks that they match, fits the normalisers (or
    /// uses `normalizers`, on resume), embeds each task string with `embed` and, for a
    /// second view, takes the first view's contexts from `first`.
    pub fn load(
        cfg: &TrainConfig,
        normalizers: Option<Normalizers>,
        embed: &mut dyn FnMut(&str) -> Result<Vec<f32>>,
        mut first: Option<&mut dyn FirstViewSource>,
    ) -> Result<Self> {
        cfg.validate().map_err(SeekerError::Invalid)?;
        let mut opened = Vec::with_capacity(cfg.datasets.len());
        let mut tokens: Option<TokenInfo> = None;
        for spec in &cfg.datasets {
            let (ds, cache) = open_pair(spec)?;
            if let (Some(cache), Some(dir)) = (&cache, &spec.features) {
                let info = TokenInfo::of_cache(cache);
                match &tokens {
                    None => tokens = Some(info),
                    Some(first) => first.check_same(&info, &dir.display().to_string())?,
                }
            }
            opened.push((spec, ds, cache));
        }
        let pixels = match tokens {
            Some(_) => None,
            None => {
                let first = &opened
                    .first()
                    .ok_or_else(|| SeekerError::Invalid("no datasets".into()))?
                    .1;
                let p = Pixels::load(&cfg.pixels, first, cfg.schedule.seed)?;
                tokens = Some(p.info(&cfg.pixels.camera));
                Some(p)
            }
        };
        let tokens = tokens.ok_or_else(|| SeekerError::Invalid("no datasets".into()))?;
        if cfg.first_view.checkpoint.is_some() != first.is_some() {
            return Err(SeekerError::Invalid(format!(
                "[first_view] checkpoint is {:?} but the first view's contexts were {}given",
                cfg.first_view.checkpoint,
                if first.is_some() { "" } else { "not " }
            )));
        }
        let m = &cfg.model;
        let keys = keys_for(m.actions, m.proprio, m.rotation);
        for (spec, ds, _) in &opened {
            for key in &keys {
                if !ds.demos().is_empty() && ds.array(0, key).is_err() {
                    return Err(SeekerError::file(
                        &spec.path,
                        format!(
                            "no `{key}` in demo 0{}",
                            if *key == proprio::ACTIONS_ABS {
                                "; model.actions = \"absolute\" needs the controller goals that `seeker sim collect` records"
                            } else {
                                ""
                            }
                        ),
                    ));
                }
            }
        }
        let normalizers = match normalizers {
            Some(n) => n,
            None => {
                let all: Vec<Dataset> = opened.iter().map(|(_, ds, _)| ds.clone()).collect();
                Normalizers::fit(&all, &keys)?
            }
        };
        let action_dim = proprio::action_dim(m.actions);
        let state_dim = cfg.state_dim();
        let head_state_dim = cfg.head_state_dim();
        let mut tasks = Vec::with_capacity(opened.len());
        let mut task_dim = 0;
        let mut views = usize::MAX;
        for (spec, ds, cache) in &opened {
            let embedding = embed(&spec.task)?;
            task_dim = embedding.len();
            views = views.min(cache.as_ref().map_or(usize::MAX, |c| c.meta().views));
            let mut demos = Vec::with_capacity(ds.demos().len());
            let contexts = match first.as_deref_mut() {
                Some(f) => {
                    let c = f.contexts(spec, ds)?;
                    if c.len() != ds.demos().len() {
                        return Err(SeekerError::file(
                            &spec.path,
                            format!(
                                "{} demos but first-view contexts for {}",
                                ds.demos().len(),
                                c.len()
                            ),
                        ));
                    }
                    c
                }
                None => Vec::new(),
            };
            let mut contexts = contexts.into_iter();
            for (i, d) in ds.demos().iter().enumerate() {
                let actions = proprio::actions(ds, i, &normalizers, m.actions)?;
                let (state, head_state) =
                    proprio::states(ds, i, &normalizers, m.proprio, m.rotation)?;
                if state.len() != d.len * state_dim || head_state.len() != d.len * head_state_dim {
                    return Err(SeekerError::file(
                        &spec.path,
                        format!(
                            "demo {i}: proprioception of {} + {} values for {} frames, expected {state_dim} + {head_state_dim} per frame",
                            state.len(),
                            head_state.len(),
                            d.len
                        ),
                    ));
                }
                demos.push(DemoData {
                    len: d.len,
                    tokens: cache.as_ref().map(|c| c.demo(&d.name)).transpose()?,
                    state,
                    head_state,
                    actions,
                    first_view: contexts.next().unwrap_or_default(),
                });
            }
            tasks.push(TaskData {
                embedding,
                demos,
                dataset: ds.clone(),
            });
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
        let mut sampler = WindowSampler::new(&window, &episodes, cfg.schedule.seed)?;
        if cfg.schedule.task_balanced {
            sampler = sampler.balanced()?;
        }
        Ok(TrainingSet {
            tasks,
            env_names,
            normalizers,
            tokens,
            views: if views == usize::MAX { 0 } else { views },
            state_dim,
            head_state_dim,
            action_dim,
            task_dim,
            proprio_noise: m.proprio_noise,
            window,
            sampler,
            seed: cfg.schedule.seed,
            pixels,
            first_view: first.map(|f| f.info().clone()),
        })
    }

    /// Width of the first view's context per frame (0 for a single view).
    pub fn first_view_dim(&self) -> usize {
        self.first_view.as_ref().map_or(0, |f| f.context_dim)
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
    /// shuffled order. With `augmented`, each frame takes a random cached view (or, on the
    /// pixel path, a fresh random crop and overlay).
    /// → tokens `[B, To, Np, D]`, task `[B, E]`, state `[B, To, S]`, actions `[B, H, A]`.
    pub fn batch(
        &self,
        step: usize,
        batch_size: usize,
        augmented: bool,
        device: &Device,
    ) -> Result<Batch> {
        let to = self.window.n_obs_steps;
        let h = self.window.horizon;
        let (np, d) = (self.tokens.patches(), self.tokens.dim);
        let mut tok = Vec::with_capacity(batch_size * to * np * d);
        let mut images = Vec::new();
        let mut task = Vec::with_capacity(batch_size * self.task_dim);
        let mut state = Vec::with_capacity(batch_size * to * self.state_dim);
        let mut head_state = Vec::with_capacity(batch_size * to * self.head_state_dim);
        let mut actions = Vec::with_capacity(batch_size * h * self.action_dim);
        let d1 = self.first_view_dim();
        let mut first = Vec::with_capacity(batch_size * to * d1);
        for i in 0..batch_size {
            let n = (step * batch_size + i) as u64;
            let w = self.sampler.nth(n);
            let mut rng =
                ChaCha8Rng::seed_from_u64(self.seed ^ n.wrapping_mul(0xD1B5_4A32_D192_ED03));
            let t = &self.tasks[w.source];
            let demo = &t.demos[w.demo];
            task.extend_from_slice(&t.embedding);
            for f in self.window.obs_frames(w.t, demo.len) {
                match (&self.pixels, &demo.tokens) {
                    (Some(p), _) => {
                        let view = p.view(augmented, &mut rng);
                        images.push(p.render(&t.dataset, w.demo, f, &view)?);
                    }
                    (None, Some(cache)) => {
                        let view = if augmented && self.views > 1 {
                            rng.random_range(0..self.views)
                        } else {
                            0
                        };
                        let v = cache.tokens(f, view).ok_or_else(|| {
                            SeekerError::Invalid(format!(
                                "feature cache of {}: no tokens for demo {} frame {f} view {view}",
                                t.dataset.path().display(),
                                w.demo
                            ))
                        })?;
                        tok.extend_from_slice(&v);
                    }
                    (None, None) => {
                        return Err(SeekerError::Invalid(format!(
                            "{}: demo {} has neither cached tokens nor a pixel source",
                            t.dataset.path().display(),
                            w.demo
                        )))
                    }
                }
                let s = self.state_dim;
                state.extend_from_slice(&demo.state[f * s..(f + 1) * s]);
                if self.proprio_noise > 0.0 {
                    // The authors' σ = 0.005 on the query's proprioception in training.
                    let n = state.len();
                    for v in &mut state[n - s..] {
                        *v += self.proprio_noise * gaussian(&mut rng);
                    }
                }
                let sh = self.head_state_dim;
                head_state.extend_from_slice(&demo.head_state[f * sh..(f + 1) * sh]);
                if d1 > 0 {
                    first.extend_from_slice(&demo.first_view[f * d1..(f + 1) * d1]);
                }
            }
            for f in self.window.action_frames(w.t, demo.len) {
                let a = self.action_dim;
                actions.extend_from_slice(&demo.actions[f * a..(f + 1) * a]);
            }
        }
        let tokens = match &self.pixels {
            Some(p) => p.tokens(&images, device)?.reshape([batch_size, to, np, d]),
            None => {
                Tensor::<1>::from_floats(tok.as_slice(), device).reshape([batch_size, to, np, d])
            }
        };
        Ok(Batch {
            tokens,
            task: Tensor::<1>::from_floats(task.as_slice(), device)
                .reshape([batch_size, self.task_dim]),
            state: Tensor::<1>::from_floats(state.as_slice(), device).reshape([
                batch_size,
                to,
                self.state_dim,
            ]),
            head_state: (self.head_state_dim > 0).then(|| {
                Tensor::<1>::from_floats(head_state.as_slice(), device).reshape([
                    batch_size,
                    to,
                    self.head_state_dim,
                ])
            }),
            actions: Tensor::<1>::from_floats(actions.as_slice(), device).reshape([
                batch_size,
                h,
                self.action_dim,
            ]),
            first_view: (d1 > 0).then(|| {
                Tensor::<1>::from_floats(first.as_slice(), device).reshape([batch_size, to, d1])
            }),
        })
    }

    /// Whether tokens are computed from pixels every step.
    pub fn from_pixels(&self) -> bool {
        self.pixels.is_some()
    }
}

/// One standard normal draw (Box–Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f32 = rng.random_range(f32::EPSILON..1.0);
    let u2: f32 = rng.random_range(0.0..1.0);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

/// A dataset and its feature cache (if it has one), checked against each other.
pub fn open_pair(spec: &DatasetSpec) -> Result<(Dataset, Option<FeatureCache>)> {
    let ds = Dataset::open_with_keys(&spec.path, spec.keys.as_deref())?;
    if ds.demos().is_empty() {
        return Err(SeekerError::file(
            &spec.path,
            "holds no demos; nothing to train on",
        ));
    }
    let Some(dir) = &spec.features else {
        return Ok((ds, None));
    };
    let cache = FeatureCache::open(dir)?;
    cache.check_dataset(&ds)?;
    Ok((ds, Some(cache)))
}
