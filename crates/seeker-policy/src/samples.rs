//! Training windows of the policy from the two views' policy caches: per window the tokens of
//! both views at the two observation frames (a cached training view drawn per frame, with
//! Random Overlay's probability warmed up), the box FiLM input of the agentview's view, the
//! normalised proprioception and the 16 normalised actions.

use std::path::Path;

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seeker_data::image::PolicyView;
use seeker_data::mirror::MirrorFrame;
use seeker_data::rotation::{axis_angle_to_matrix, matrix_to_axis_angle};
use seeker_data::{Dataset, Normalizers, RoiFile, WindowConfig, WindowSampler};
use seeker_model::error::{Result, SeekerError};
use seeker_model::proprio::{absolute_rows, ActionKind, EEF_POS, EEF_QUAT, GRIPPER};
use seeker_vision::cache::{DemoTokens, FeatureCache, PolicySpec};
use serde::{Deserialize, Serialize};

use crate::config::PolicyConfig;
use crate::encoder::Observation;

/// The policy's proprioception, in this order: eef position (3), eef quaternion (4),
/// gripper fingers (2).
pub const STATE_KEYS: [&str; 3] = [EEF_POS, EEF_QUAT, GRIPPER];

/// What one view's cache holds, as the checkpoint records it and evaluation rebuilds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewInfo {
    pub camera: String,
    pub backbone: String,
    pub weights_sha256: String,
    pub grid: [usize; 2],
    pub dim: usize,
    pub spec: PolicySpec,
    /// The source kind of the ROI file the boxes came from (`seeker`, `oracle`, `fixed`), if any.
    pub roi_source: Option<String>,
}

impl ViewInfo {
    fn of(cache: &FeatureCache, dir: &Path) -> Result<ViewInfo> {
        let m = cache.meta();
        let spec = m.augment.policy.clone().ok_or_else(|| {
            SeekerError::file(
                dir,
                "is a Seeker feature cache, not a policy cache: make it with `seeker features --view whole|crop|low-res-crop`",
            )
        })?;
        let roi_source = spec.rois.as_ref().and_then(|r| {
            r.rsplit_once('(')
                .map(|(_, k)| k.trim_end_matches(')').to_string())
        });
        Ok(ViewInfo {
            camera: m.camera.clone(),
            backbone: m.backbone.clone(),
            weights_sha256: m.weights_sha256.clone(),
            grid: m.grid,
            dim: m.dim,
            spec,
            roi_source,
        })
    }

    pub fn view(&self) -> &PolicyView {
        &self.spec.view
    }

    /// Errors unless `other` holds the same kind of view (what a second dataset of the same
    /// run, or an evaluation, must match).
    pub fn check_same(&self, other: &ViewInfo, what: &str) -> Result<()> {
        let mine = (
            &self.camera,
            &self.backbone,
            &self.weights_sha256,
            self.grid,
            self.dim,
            &self.spec.view,
            self.spec.encoder_px,
            &self.roi_source,
        );
        let theirs = (
            &other.camera,
            &other.backbone,
            &other.weights_sha256,
            other.grid,
            other.dim,
            &other.spec.view,
            other.spec.encoder_px,
            &other.roi_source,
        );
        if mine != theirs {
            return Err(SeekerError::Invalid(format!(
                "{what}: its view is {:?} but the run's is {:?}",
                theirs, mine
            )));
        }
        Ok(())
    }
}

/// One batch.
#[derive(Debug, Clone)]
pub struct PolicyBatch {
    pub obs: Observation,
    /// `[B, horizon, A]`, normalised.
    pub actions: Tensor<3>,
}

struct DemoData {
    len: usize,
    /// `[T][views]` box FiLM inputs (empty without box FiLM).
    film: Vec<Vec<[f32; 3]>>,
    agentview: DemoTokens,
    eye_in_hand: DemoTokens,
    /// `[T, S]` normalised.
    state: Vec<f32>,
    /// `[T, A]` normalised.
    actions: Vec<f32>,
    /// MirrorAug: the flipped views and the reflected proprioception and actions.
    mirror: Option<MirrorData>,
}

struct MirrorData {
    agentview: DemoTokens,
    eye_in_hand: DemoTokens,
    /// `[T, S]` normalised.
    state: Vec<f32>,
    /// `[T, A]` normalised.
    actions: Vec<f32>,
}

/// One demo's proprioception (one array per [`STATE_KEYS`] entry) and actions as stored.
pub(crate) struct RawDemo {
    pub(crate) parts: Vec<Vec<f32>>,
    pub(crate) actions: Vec<f32>,
}

impl RawDemo {
    /// Demo `i`'s [`STATE_KEYS`] (`dims` wide) and `kind`'s actions (`raw_dim` wide), checked
    /// for their length and for non-finite values.
    pub(crate) fn read(
        ds: &Dataset,
        i: usize,
        dims: &[usize],
        kind: ActionKind,
        raw_dim: usize,
    ) -> Result<RawDemo> {
        let d = &ds.demos()[i];
        let path = ds.path();
        let read = |key: &str, dim: usize| -> Result<Vec<f32>> {
            let v = ds.array(i, key)?.read_all_f32()?;
            if v.len() != d.len * dim {
                return Err(SeekerError::file(
                    path,
                    format!(
                        "data/{}/{key}: expected {} x {dim} values, found {}",
                        d.name,
                        d.len,
                        v.len()
                    ),
                ));
            }
            check_finite(path, &d.name, key, &v, dim)?;
            Ok(v)
        };
        let parts = STATE_KEYS
            .iter()
            .zip(dims)
            .map(|(key, dim)| read(key, *dim))
            .collect::<Result<Vec<_>>>()?;
        let actions = read(kind.key(), raw_dim)?;
        Ok(RawDemo { parts, actions })
    }

    /// The same demo in the mirror: positions and orientations reflected, fingers and the
    /// gripper command unchanged. Actions must be absolute (position, axis-angle, gripper).
    fn mirrored(&self, f: &MirrorFrame) -> RawDemo {
        let parts = STATE_KEYS
            .iter()
            .zip(&self.parts)
            .map(|(key, v)| match *key {
                EEF_POS => v
                    .chunks_exact(3)
                    .flat_map(|p| {
                        f.reflect_pos([p[0], p[1], p[2]].map(f64::from))
                            .map(|x| x as f32)
                    })
                    .collect(),
                EEF_QUAT => v
                    .chunks_exact(4)
                    .flat_map(|q| {
                        f.reflect_quat([q[0], q[1], q[2], q[3]].map(f64::from))
                            .map(|x| x as f32)
                    })
                    .collect(),
                _ => v.clone(),
            })
            .collect();
        let actions = self
            .actions
            .chunks_exact(7)
            .flat_map(|a| {
                let p = f.reflect_pos([a[0], a[1], a[2]].map(f64::from));
                let r = f.reflect_rot(&axis_angle_to_matrix([a[3], a[4], a[5]].map(f64::from)));
                let v = matrix_to_axis_angle(&r);
                [p[0], p[1], p[2], v[0], v[1], v[2]]
                    .map(|x| x as f32)
                    .into_iter()
                    .chain([a[6]])
            })
            .collect();
        RawDemo { parts, actions }
    }

    /// Normalised `[T, S]` proprioception (keys side by side per frame) and `[T, A]` actions:
    /// deltas min–max normalised, or absolute goals as normalised position, 6-D rotation and
    /// normalised gripper.
    pub(crate) fn normalised(
        &self,
        normalizers: &Normalizers,
        dims: &[usize],
        kind: ActionKind,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let mut parts = self.parts.clone();
        for (key, v) in STATE_KEYS.iter().zip(parts.iter_mut()) {
            normalizers.get(key)?.normalize(v);
        }
        let state_dim: usize = dims.iter().sum();
        let len = parts.first().map_or(0, |p| p.len() / dims[0].max(1));
        let mut state = Vec::with_capacity(len * state_dim);
        for t in 0..len {
            for (v, dim) in parts.iter().zip(dims) {
                state.extend_from_slice(&v[t * dim..(t + 1) * dim]);
            }
        }
        let mut scaled = self.actions.clone();
        normalizers.get(kind.key())?.normalize(&mut scaled);
        let actions = match kind {
            ActionKind::Delta => scaled,
            ActionKind::Absolute => absolute_rows(&self.actions, &scaled),
        };
        Ok((state, actions))
    }
}

/// Diffusion Policy's windows: `n_obs` observations ending at `t`, `horizon` actions from the
/// first of them, padded after the demo's end by up to `n_action_steps - 1` frames.
pub(crate) fn policy_window(n_obs: usize, horizon: usize, n_action_steps: usize) -> WindowConfig {
    WindowConfig {
        n_obs_steps: n_obs,
        horizon,
        pad_after: n_action_steps
            .saturating_sub(1)
            .min(horizon.saturating_sub(1)),
    }
}

/// Widens each normaliser to the range of the mirrored demos too (fitted once, on a new run).
fn widen(normalizers: &mut Normalizers, keys: &[&str], mirrored: &[&RawDemo]) -> Result<()> {
    for (k, key) in keys.iter().enumerate() {
        let n = normalizers.get(key)?.clone();
        let (mut lo, mut hi) = (n.min.clone(), n.max.clone());
        let dim = lo.len().max(1);
        for d in mirrored {
            let v = if k == 0 { &d.actions } else { &d.parts[k - 1] };
            for row in v.chunks_exact(dim) {
                for (i, x) in row.iter().enumerate() {
                    lo[i] = lo[i].min(*x);
                    hi[i] = hi[i].max(*x);
                }
            }
        }
        let wide = seeker_data::MinMaxNormalizer::from_min_max(lo, hi)?;
        normalizers.keys.insert(key.to_string(), wide);
    }
    Ok(())
}

/// Every dataset's demos; tokens stay memory-mapped.
pub struct PolicySet {
    demos: Vec<Vec<DemoData>>,
    pub normalizers: Normalizers,
    pub agentview: ViewInfo,
    pub eye_in_hand: ViewInfo,
    pub env_names: Vec<Option<String>>,
    pub state_dim: usize,
    pub action_dim: usize,
    pub views: usize,
    film: bool,
    /// MirrorAug's probability, when on.
    mirror: Option<f32>,
    window: WindowConfig,
    sampler: WindowSampler,
    seed: u64,
}

/// Errors on a non-finite value, naming the key and the frame.
pub(crate) fn check_finite(
    path: &Path,
    demo: &str,
    key: &str,
    v: &[f32],
    dim: usize,
) -> Result<()> {
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(SeekerError::file(
            path,
            format!(
                "data/{demo}/{key}: {} at frame {}; expected finite values",
                v[i],
                i / dim.max(1)
            ),
        ));
    }
    Ok(())
}

/// The clean and the overlaid training views of a cache's frame (the cache's evaluation
/// view 0 counts as clean).
fn partition(views: &[seeker_vision::cache::ViewSpec]) -> (Vec<usize>, Vec<usize>) {
    let (mut clean, mut overlaid) = (Vec::new(), Vec::new());
    for (i, v) in views.iter().enumerate() {
        if v.overlay.is_some() {
            overlaid.push(i);
        } else {
            clean.push(i);
        }
    }
    (clean, overlaid)
}

/// The box FiLM input of every cached view of a demo: the cache's own boxes, or those of
/// `rois` rebuilt with each view's recorded jitter.
fn film_boxes(
    tokens: &DemoTokens,
    rois: Option<&RoiFile>,
    demo: &str,
    frame_px: [usize; 2],
    cache: &Path,
    view: &PolicyView,
) -> Result<Vec<Vec<[f32; 3]>>> {
    let boxes = match rois {
        Some(f) => {
            let i = f
                .demo_index(demo)
                .ok_or_else(|| SeekerError::file(f.path(), format!("no ROIs for {demo}")))?;
            let b = f.boxes(i)?;
            if b.len() != tokens.frames {
                return Err(SeekerError::file(
                    f.path(),
                    format!("{demo}: {} boxes for {} frames", b.len(), tokens.frames),
                ));
            }
            Some(b)
        }
        None => None,
    };
    let mut out = Vec::with_capacity(tokens.frames);
    for (t, views) in tokens.views.iter().enumerate() {
        let mut row = Vec::with_capacity(views.len());
        for (k, v) in views.iter().enumerate() {
            let focus = match &boxes {
                Some(b) => {
                    let jitter = v.jitter.ok_or_else(|| {
                        SeekerError::file(
                            cache,
                            format!("{demo} frame {t} view {k}: no recorded jitter"),
                        )
                    })?;
                    Some(view.focus_box(&b[t], frame_px[1], frame_px[0], &jitter)?)
                }
                None => v.focus,
            };
            let focus = focus.ok_or_else(|| {
                SeekerError::file(
                    cache,
                    format!("{demo} frame {t} view {k}: no box; model.film needs every view's box"),
                )
            })?;
            row.push(view.film(&focus));
        }
        out.push(row);
    }
    Ok(out)
}

impl PolicySet {
    /// Opens every dataset and its two caches, checks that they agree, fits the normalisers
    /// (or takes `normalizers`, on resume).
    pub fn load(cfg: &PolicyConfig, normalizers: Option<Normalizers>) -> Result<Self> {
        cfg.validate().map_err(SeekerError::Invalid)?;
        let mut opened = Vec::new();
        let mut agent_info: Option<ViewInfo> = None;
        let mut eye_info: Option<ViewInfo> = None;
        for spec in &cfg.datasets {
            let ds = Dataset::open(&spec.path)?;
            if ds.demos().is_empty() {
                return Err(SeekerError::file(&spec.path, "holds no demos"));
            }
            let agent = FeatureCache::open(&spec.agentview)?;
            agent.check_dataset(&ds)?;
            let eye = FeatureCache::open(&spec.eye_in_hand)?;
            eye.check_dataset(&ds)?;
            let a = ViewInfo::of(&agent, &spec.agentview)?;
            let e = ViewInfo::of(&eye, &spec.eye_in_hand)?;
            for (v, path) in [(&a, &spec.agentview), (&e, &spec.eye_in_hand)] {
                if v.spec.flip {
                    return Err(SeekerError::file(
                        path,
                        "is a mirrored (--flip) cache; give it as agentview_mirror / eye_in_hand_mirror",
                    ));
                }
            }
            let guided = a.spec.guided.is_some();
            if guided != (cfg.schedule.overlay == crate::config::OverlayKind::Guided) {
                return Err(SeekerError::file(
                    &spec.agentview,
                    if guided {
                        "carries the guided overlay, but schedule.overlay is random: set overlay = \"guided\""
                    } else {
                        "carries Random Overlay, but schedule.overlay is guided: make it with `seeker features --guided-rois ROIS`"
                    },
                ));
            }
            if e.spec.view.mode.crops() {
                return Err(SeekerError::file(
                    &spec.eye_in_hand,
                    "the wrist view is never cropped: make it with --view whole",
                ));
            }
            if (a.grid, a.dim, &a.backbone) != (e.grid, e.dim, &e.backbone) {
                return Err(SeekerError::file(
                    &spec.eye_in_hand,
                    format!(
                        "tokens {} {:?}x{} differ from the agentview's {} {:?}x{}",
                        e.backbone, e.grid, e.dim, a.backbone, a.grid, a.dim
                    ),
                ));
            }
            let mut a = a;
            let film_rois = match &spec.film_rois {
                Some(path) => {
                    let f = RoiFile::open(path)?;
                    if f.provenance()
                        .camera
                        .as_deref()
                        .is_some_and(|c| c != a.camera)
                    {
                        return Err(SeekerError::file(
                            path,
                            format!("holds boxes of another camera than {}", a.camera),
                        ));
                    }
                    a.roi_source = Some(f.provenance().source.kind().to_string());
                    Some(f)
                }
                None => None,
            };
            if cfg.model.film && a.roi_source.is_none() {
                return Err(SeekerError::file(
                    &spec.agentview,
                    "model.film needs boxes: make the agentview cache with --rois FILE, or give film_rois",
                ));
            }
            match &agent_info {
                None => agent_info = Some(a),
                Some(first) => first.check_same(&a, &spec.agentview.display().to_string())?,
            }
            match &eye_info {
                None => eye_info = Some(e),
                Some(first) => first.check_same(&e, &spec.eye_in_hand.display().to_string())?,
            }
            opened.push((spec, ds, agent, eye, film_rois));
        }
        let (Some(agentview), Some(eye_in_hand)) = (agent_info, eye_info) else {
            return Err(SeekerError::Invalid("no datasets".into()));
        };
        let kind = cfg.model.actions;
        let mirror_frame = if cfg.mirror.enable {
            Some(cfg.mirror.frame().map_err(SeekerError::Invalid)?)
        } else {
            None
        };
        let mut keys = vec![kind.key()];
        keys.extend(STATE_KEYS);
        for (spec, ds, _, _, _) in &opened {
            if ds.array(0, kind.key()).is_err() {
                return Err(SeekerError::file(
                    &spec.path,
                    format!(
                        "no `{}` in demo 0{}",
                        kind.key(),
                        if kind == ActionKind::Absolute {
                            "; model.actions = \"absolute\" needs the controller goals that `seeker sim collect` records"
                        } else {
                            ""
                        }
                    ),
                ));
            }
        }
        let fresh = normalizers.is_none();
        let mut normalizers = match normalizers {
            Some(n) => n,
            None => {
                let all: Vec<Dataset> = opened.iter().map(|(_, ds, _, _, _)| ds.clone()).collect();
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
        let action_dim = seeker_model::proprio::action_dim(kind);
        let dims: Vec<usize> = STATE_KEYS
            .iter()
            .map(|k| normalizers.get(k).map(|n| n.dim()))
            .collect::<std::result::Result<_, _>>()?;
        let state_dim = dims.iter().sum();
        // Everything as stored first: the mirrored demos widen the normalisers of a new run.
        let mut raws: Vec<Vec<(RawDemo, Option<RawDemo>)>> = Vec::new();
        for (spec, ds, _, _, _) in &opened {
            if let Some(f) = &mirror_frame {
                let camera = &agentview.camera;
                let cams = seeker_data::camera::read_cameras(ds, 0, camera)?;
                let cam = cams.first().ok_or_else(|| {
                    SeekerError::file(&spec.path, format!("demo 0 has no {camera} calibration"))
                })?;
                f.check_camera(cam, camera)
                    .map_err(|e| SeekerError::file(&spec.path, e.to_string()))?;
            }
            let mut list = Vec::with_capacity(ds.demos().len());
            for i in 0..ds.demos().len() {
                let raw = RawDemo::read(ds, i, &dims, kind, raw_dim)?;
                let mirrored = mirror_frame.as_ref().map(|f| raw.mirrored(f));
                list.push((raw, mirrored));
            }
            raws.push(list);
        }
        if fresh && mirror_frame.is_some() {
            let mirrored: Vec<&RawDemo> = raws
                .iter()
                .flatten()
                .filter_map(|(_, m)| m.as_ref())
                .collect();
            widen(&mut normalizers, &keys, &mirrored)?;
        }
        let mut demos = Vec::new();
        let mut views = usize::MAX;
        for ((spec, ds, agent, eye, film_rois), raw) in opened.iter().zip(&raws) {
            views = views.min(agent.meta().views).min(eye.meta().views);
            let mirror_caches = match (&spec.agentview_mirror, &spec.eye_in_hand_mirror) {
                (Some(a), Some(e)) if mirror_frame.is_some() => {
                    let mut out = Vec::new();
                    for (path, info) in [(a, &agentview), (e, &eye_in_hand)] {
                        let c = FeatureCache::open(path)?;
                        c.check_dataset(ds)?;
                        let v = ViewInfo::of(&c, path)?;
                        info.check_same(&v, &path.display().to_string())?;
                        if !v.spec.flip {
                            return Err(SeekerError::file(
                                path,
                                "is not a mirrored cache: make it with `seeker features --view whole --flip`",
                            ));
                        }
                        views = views.min(c.meta().views);
                        out.push(c);
                    }
                    Some(out)
                }
                _ => None,
            };
            let mut list = Vec::with_capacity(ds.demos().len());
            for (i, d) in ds.demos().iter().enumerate() {
                let (raw, mirrored) = &raw[i];
                let (state, actions) = raw.normalised(&normalizers, &dims, kind)?;
                let agentview_tokens = agent.demo(&d.name)?;
                let film = if cfg.model.film {
                    let view = agent
                        .meta()
                        .augment
                        .policy
                        .as_ref()
                        .map(|p| p.view.clone())
                        .unwrap_or_default();
                    film_boxes(
                        &agentview_tokens,
                        film_rois.as_ref(),
                        &d.name,
                        agent.meta().frame_px,
                        &spec.agentview,
                        &view,
                    )?
                } else {
                    Vec::new()
                };
                let mirror = match (mirrored, &mirror_caches) {
                    (Some(m), Some(c)) => {
                        let (state, actions) = m.normalised(&normalizers, &dims, kind)?;
                        Some(MirrorData {
                            agentview: c[0].demo(&d.name)?,
                            eye_in_hand: c[1].demo(&d.name)?,
                            state,
                            actions,
                        })
                    }
                    _ => None,
                };
                list.push(DemoData {
                    len: d.len,
                    film,
                    agentview: agentview_tokens,
                    eye_in_hand: eye.demo(&d.name)?,
                    state,
                    actions,
                    mirror,
                });
            }
            demos.push(list);
        }
        let env_names = opened
            .iter()
            .map(|(_, ds, _, _, _)| ds.env_name().map(str::to_string))
            .collect();
        let window = policy_window(cfg.model.n_obs, cfg.model.horizon, cfg.model.n_action_steps);
        let episodes: Vec<Vec<usize>> = demos
            .iter()
            .map(|l| l.iter().map(|d| d.len).collect())
            .collect();
        let sampler = WindowSampler::new(&window, &episodes, cfg.schedule.seed)?;
        Ok(PolicySet {
            demos,
            normalizers,
            agentview,
            eye_in_hand,
            env_names,
            state_dim,
            action_dim,
            views,
            film: cfg.model.film,
            mirror: mirror_frame.map(|_| cfg.mirror.prob),
            window,
            sampler,
            seed: cfg.schedule.seed,
        })
    }

    /// Windows in one pass over the data.
    pub fn windows(&self) -> usize {
        self.sampler.len()
    }

    /// Batch `step`: samples `step·B .. (step+1)·B` of the sampler's endless order. Each
    /// frame of each view takes an overlaid cached view with probability `overlay_p` (when
    /// the cache has one), else a clean one; `augmented = false` takes view 0 throughout.
    pub fn batch(
        &self,
        step: usize,
        batch_size: usize,
        overlay_p: f32,
        augmented: bool,
        device: &Device,
    ) -> Result<PolicyBatch> {
        let to = self.window.n_obs_steps;
        let h = self.window.horizon;
        let np = self.agentview.grid[0] * self.agentview.grid[1];
        let d = self.agentview.dim;
        let (s, a) = (self.state_dim, self.action_dim);
        let mut agent = Vec::with_capacity(batch_size * to * np * d);
        let mut eye = Vec::with_capacity(batch_size * to * np * d);
        let mut film: Vec<f32> = Vec::with_capacity(batch_size * to * 3);
        let mut state = Vec::with_capacity(batch_size * to * s);
        let mut actions = Vec::with_capacity(batch_size * h * a);
        for i in 0..batch_size {
            let n = (step * batch_size + i) as u64;
            let w = self.sampler.nth(n);
            let mut rng =
                ChaCha8Rng::seed_from_u64(self.seed ^ n.wrapping_mul(0xD1B5_4A32_D192_ED03));
            let demo = &self.demos[w.source][w.demo];
            // MirrorAug: the whole window is the mirrored one or not.
            let mirrored = match (self.mirror, &demo.mirror) {
                (Some(p), Some(m)) if augmented && rng.random::<f32>() < p => Some(m),
                _ => None,
            };
            let (agent_tokens, eye_tokens, demo_state, demo_actions) = match mirrored {
                Some(m) => (&m.agentview, &m.eye_in_hand, &m.state, &m.actions),
                None => (
                    &demo.agentview,
                    &demo.eye_in_hand,
                    &demo.state,
                    &demo.actions,
                ),
            };
            for f in self.window.obs_frames(w.t, demo.len) {
                for (cache, out, is_agent) in [
                    (agent_tokens, &mut agent, true),
                    (eye_tokens, &mut eye, false),
                ] {
                    let specs = cache.views.get(f).map(Vec::as_slice).unwrap_or(&[]);
                    let v = if augmented {
                        let (clean, overlaid) = partition(&specs[..specs.len().min(self.views)]);
                        let pool = if !overlaid.is_empty() && rng.random::<f32>() < overlay_p {
                            overlaid
                        } else {
                            clean
                        };
                        pool.get(rng.random_range(0..pool.len().max(1)))
                            .copied()
                            .unwrap_or(0)
                    } else {
                        0
                    };
                    let t = cache.tokens(f, v).ok_or_else(|| {
                        SeekerError::Invalid(format!(
                            "policy cache: no tokens for dataset {} demo {} frame {f} view {v}",
                            w.source, w.demo
                        ))
                    })?;
                    out.extend_from_slice(&t);
                    if is_agent && self.film {
                        let b = demo.film.get(f).and_then(|fv| fv.get(v)).ok_or_else(|| {
                            SeekerError::Invalid(format!(
                                "policy cache: no box for dataset {} demo {} frame {f} view {v}",
                                w.source, w.demo
                            ))
                        })?;
                        film.extend(b);
                    }
                }
                state.extend_from_slice(&demo_state[f * s..(f + 1) * s]);
            }
            for f in self.window.action_frames(w.t, demo.len) {
                actions.extend_from_slice(&demo_actions[f * a..(f + 1) * a]);
            }
        }
        let t4 = |v: &[f32]| Tensor::<1>::from_floats(v, device).reshape([batch_size, to, np, d]);
        Ok(PolicyBatch {
            obs: Observation {
                agentview: t4(&agent),
                eye_in_hand: t4(&eye),
                film_box: self.film.then(|| {
                    Tensor::<1>::from_floats(film.as_slice(), device).reshape([batch_size, to, 3])
                }),
                state: Tensor::<1>::from_floats(state.as_slice(), device)
                    .reshape([batch_size, to, s]),
            },
            actions: Tensor::<1>::from_floats(actions.as_slice(), device)
                .reshape([batch_size, h, a]),
        })
    }
}
