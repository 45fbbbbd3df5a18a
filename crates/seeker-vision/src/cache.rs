//! The feature cache: frozen-backbone tokens for every frame of a dataset, so Seeker
//! trains without running the backbone.
//!
//! Layout of a cache folder:
//! - `meta.json`: which backbone and weights (SHA-256) made it, the camera, the token
//!   grid, the number of views per frame and the augmentation settings, and every demo
//!   with its frame count. A cache is only ever extended with the same settings.
//! - `<demo>.tokens.f16`: `[frames, views, h·w, D]` little-endian half floats, memory-mapped
//!   when read. View 0 is the centre crop; views `1..=K` are seeded random crops with
//!   Random Overlay (α = 0.6, p = 0.5), as the paper trains.
//! - `<demo>.views.json`: per frame and view, the crop in stored-image pixels and the
//!   overlay texture (or none), so boxes on tokens map back to the frame.
//!
//! A *policy* cache ([`PolicySpec`]) holds a policy's views instead (`seeker_data::image::crop`):
//! view 0 is the evaluation view, views `1..=K` training draws (a random 76 crop of the 84
//! image, or the jittered box), the first half of them clean and the second half with Random
//! Overlay, so the trainer can warm the overlay's probability up. Each view records its box
//! in work-image pixels, the box FiLM's input.
//!
//! Each demo's files are written under temporary names and renamed when complete; an
//! interrupted build resumes at the first missing demo. The crop and overlay of a
//! (demo, frame) come from a generator seeded by (seed, demo number, frame), so a
//! resumed build is identical to an uninterrupted one.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use half::f16;
use memmap2::Mmap;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seeker_data::atomic::TempPath;
use std::collections::BTreeMap;

use seeker_data::image::{
    ops, BoxPx, GuidedOverlay, Image, PolicyView, RandomOverlay, TextureBank, ViewOverlay,
};
use seeker_data::{Dataset, DemoInfo, StoredArray};
use serde::{Deserialize, Serialize};

use crate::backbone::Backbone;
use crate::error::{Result, VisionError};
use crate::preprocess::INPUT_SIZE;

pub const FORMAT: u32 = 1;

/// How the augmented views are made.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AugmentSpec {
    /// Augmented views per frame (K); the cache holds `1 + K` views.
    pub count: usize,
    pub seed: u64,
    /// Side of the random crop in stored pixels (224 of a 240 frame, the same 14/15
    /// ratio for other sizes), resized to 224 when it differs.
    pub crop_px: usize,
    pub overlay_alpha: f32,
    pub overlay_prob: f32,
    /// Where the overlay textures came from (`procedural:<count>:<seed>` or a folder).
    pub textures: String,
    /// A policy cache's views (absent in a Seeker cache).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<PolicySpec>,
}

/// What a policy cache holds: [`PolicyView`]s resized to the encoder's side.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PolicySpec {
    pub view: PolicyView,
    /// Side of the backbone's input (the view is resized to it when it differs).
    pub encoder_px: usize,
    /// The ROI file whose boxes the views use, as `<path> (<provenance>)`; none for a
    /// whole view without box FiLM.
    pub rois: Option<String>,
    /// MirrorAug's mirrored cache: every frame is flipped left–right before its views are cut.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub flip: bool,
    /// The mask-guided overlay instead of Random Overlay on the overlaid views: its settings
    /// and the ROI file whose patch maps are the masks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub guided: Option<GuidedSpec>,
}

/// A policy cache's mask-guided overlay.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GuidedSpec {
    pub overlay: GuidedOverlay,
    /// The ROI file of the masks, as `<path> (<provenance>)`.
    pub rois: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheDemo {
    pub name: String,
    pub number: u64,
    pub frames: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CacheMeta {
    pub format: u32,
    pub backbone: String,
    pub weights_sha256: String,
    /// The dataset file it was made from (informational; demos are checked by name and length).
    pub dataset: String,
    pub camera: String,
    /// Stored frame size `[H, W]`.
    pub frame_px: [usize; 2],
    /// Token grid `[h, w]` and width.
    pub grid: [usize; 2],
    pub dim: usize,
    /// Backbone pixels per token cell at 224.
    pub stride_px: usize,
    pub views: usize,
    pub augment: AugmentSpec,
    pub demos: Vec<CacheDemo>,
}

impl CacheMeta {
    fn same_settings(&self, other: &CacheMeta) -> std::result::Result<(), String> {
        let pairs = [
            ("backbone", self.backbone.clone(), other.backbone.clone()),
            (
                "weights_sha256",
                self.weights_sha256.clone(),
                other.weights_sha256.clone(),
            ),
            ("camera", self.camera.clone(), other.camera.clone()),
            ("views", self.views.to_string(), other.views.to_string()),
            (
                "augment",
                format!("{:?}", self.augment),
                format!("{:?}", other.augment),
            ),
            (
                "frame_px",
                format!("{:?}", self.frame_px),
                format!("{:?}", other.frame_px),
            ),
        ];
        for (what, a, b) in pairs {
            if a != b {
                return Err(format!("{what} is {a} in the cache but {b} now"));
            }
        }
        for d in &other.demos {
            if let Some(c) = self.demos.iter().find(|c| c.name == d.name) {
                if c.frames != d.frames {
                    return Err(format!(
                        "{} has {} frames in the cache but {} in the dataset",
                        d.name, c.frames, d.frames
                    ));
                }
            }
        }
        Ok(())
    }

    /// Bytes of one demo's token file.
    pub fn demo_bytes(&self, frames: usize) -> u64 {
        (frames * self.views * self.grid[0] * self.grid[1] * self.dim * 2) as u64
    }
}

/// One view of a frame: the crop (stored pixels) and the overlay texture.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ViewSpec {
    pub top: usize,
    pub left: usize,
    pub side: usize,
    pub overlay: Option<usize>,
    /// Policy views: the box in work-image pixels (after margin and jitter), when the view
    /// has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub focus: Option<BoxPx>,
    /// Policy views: the jitter draw the view was made with.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub jitter: Option<seeker_data::image::Jitter>,
    /// Guided overlay: the seed of the view's mask noise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub overlay_seed: Option<u64>,
}

/// What `build` does.
pub struct BuildConfig<'a> {
    pub camera: String,
    pub augment: AugmentSpec,
    pub textures: &'a TextureBank,
    /// Frames per backbone call (each with all its views).
    pub batch_frames: usize,
    /// A policy cache's boxes: per demo name, one ROI per frame in stored-frame pixels.
    pub boxes: Option<&'a BTreeMap<String, Vec<BoxPx>>>,
    /// The guided overlay's patch maps, per demo name.
    pub masks: Option<&'a BTreeMap<String, DemoGuide>>,
}

/// One demo's guided-overlay maps from an ROI file: the token grid, and per frame the patch
/// map (`roi/fused`, else the patch mask) and the crop of the stored frame its tokens saw
/// (`roi/view`).
#[derive(Debug, Clone, PartialEq)]
pub struct DemoGuide {
    pub grid: seeker_data::roi_file::TokenGrid,
    pub maps: Vec<Vec<f32>>,
    pub views: Vec<[f32; 3]>,
}

impl DemoGuide {
    /// Frame `t`'s mask on a `work_px²` work image of a `frame_w × frame_h` stored frame.
    pub fn work_mask(
        &self,
        t: usize,
        frame_w: usize,
        frame_h: usize,
        work_px: usize,
    ) -> Result<Vec<f32>> {
        let (map, view) = match (self.maps.get(t), self.views.get(t)) {
            (Some(m), Some(v)) => (m, *v),
            _ => {
                return Err(VisionError::input(
                    "guided overlay",
                    format!("no map for frame {t}"),
                ))
            }
        };
        Ok(seeker_data::image::work_mask(
            map, &self.grid, view, frame_w, frame_h, work_px,
        )?)
    }
}

fn image_key(camera: &str) -> String {
    format!("obs/{camera}_image")
}

fn meta_path(dir: &Path) -> PathBuf {
    dir.join("meta.json")
}

fn tokens_path(dir: &Path, demo: &str) -> PathBuf {
    dir.join(format!("{demo}.tokens.f16"))
}

fn views_path(dir: &Path, demo: &str) -> PathBuf {
    dir.join(format!("{demo}.views.json"))
}

fn cache_err(path: &Path, reason: impl Into<String>) -> VisionError {
    VisionError::Cache {
        path: path.to_path_buf(),
        reason: reason.into(),
    }
}

/// The crop side for frames whose shorter side is `frame_side` px: 224 of 240, the same 14/15
/// ratio for other sizes (the cache, training from pixels and `extract --weights` agree on it).
pub fn crop_side(frame_side: usize) -> usize {
    (((frame_side as f64) * 224.0 / 240.0).round() as usize).max(1)
}

/// The centre crop of side `side` of a `[H, W]` frame, without overlay.
pub fn centre_view(frame_px: [usize; 2], side: usize) -> ViewSpec {
    let [h, w] = frame_px;
    let side = side.min(h).min(w);
    ViewSpec {
        top: (h - side) / 2,
        left: (w - side) / 2,
        side,
        overlay: None,
        focus: None,
        jitter: None,
        overlay_seed: None,
    }
}

/// A random crop of side `side` with Random Overlay; draws the top, the left, then the overlay
/// from `rng`.
pub fn random_view<R: Rng + ?Sized>(
    frame_px: [usize; 2],
    side: usize,
    overlay: &RandomOverlay,
    textures: &TextureBank,
    rng: &mut R,
) -> ViewSpec {
    let [h, w] = frame_px;
    let side = side.min(h).min(w);
    let top = rng.random_range(0..=h - side);
    let left = rng.random_range(0..=w - side);
    ViewSpec {
        top,
        left,
        side,
        overlay: overlay.sample(textures, rng),
        focus: None,
        jitter: None,
        overlay_seed: None,
    }
}

/// The views of one frame: centre crop first, then `count` seeded random crops with overlay.
pub fn frame_views(
    spec: &AugmentSpec,
    frame_px: [usize; 2],
    demo_number: u64,
    frame: usize,
    textures: &TextureBank,
) -> Vec<ViewSpec> {
    let mut views = vec![centre_view(frame_px, spec.crop_px)];
    let mut rng = frame_rng(spec.seed, demo_number, frame);
    let overlay = RandomOverlay::new(spec.overlay_alpha, spec.overlay_prob).unwrap_or_default();
    for _ in 0..spec.count {
        views.push(random_view(
            frame_px,
            spec.crop_px,
            &overlay,
            textures,
            &mut rng,
        ));
    }
    views
}

fn frame_rng(seed: u64, demo_number: u64, frame: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(
        seed ^ demo_number.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (frame as u64).wrapping_mul(0xD1B5_4A32_D192_ED03),
    )
}

/// The views of one frame of a policy cache: the evaluation view, then `count` training
/// draws, the last `count − count / 2` of them with a texture to overlay. `roi` is the
/// frame's box in stored pixels (required by the crop modes; with a whole view it is only the
/// box FiLM's input).
pub fn policy_views(
    spec: &AugmentSpec,
    policy: &PolicySpec,
    frame_px: [usize; 2],
    demo_number: u64,
    frame: usize,
    roi: Option<&BoxPx>,
    textures: &TextureBank,
) -> Result<Vec<ViewSpec>> {
    let mut rng = frame_rng(spec.seed, demo_number, frame);
    let view = &policy.view;
    let make = |jitter: seeker_data::image::Jitter, overlay, overlay_seed| -> Result<ViewSpec> {
        let focus = roi
            .map(|b| view.focus_box(b, frame_px[1], frame_px[0], &jitter))
            .transpose()?;
        Ok(ViewSpec {
            top: jitter.top,
            left: jitter.left,
            side: view.view_px,
            overlay,
            focus,
            jitter: Some(jitter),
            overlay_seed,
        })
    };
    let mut views = vec![make(view.no_jitter(), None, None)?];
    for k in 1..=spec.count {
        let jitter = view.draw(&mut rng);
        let overlay = (k > spec.count / 2 && !textures.is_empty())
            .then(|| rng.random_range(0..textures.len()));
        // Drawn only for guided caches, so Random Overlay caches keep their draws.
        let seed = (overlay.is_some() && policy.guided.is_some()).then(|| rng.random::<u64>());
        views.push(make(jitter, overlay, seed)?);
    }
    Ok(views)
}

/// Render a view of a policy cache as the backbone's `encoder_px²` input; `mask` is the
/// frame's guided-overlay mask on the work image (required by a guided cache's overlaid
/// views).
pub fn render_policy_view(
    frame: &Image<u8>,
    view: &ViewSpec,
    spec: &AugmentSpec,
    policy: &PolicySpec,
    textures: &TextureBank,
    mask: Option<&[f32]>,
) -> Result<Image<u8>> {
    let jitter = view.jitter.unwrap_or_else(|| policy.view.no_jitter());
    let overlay = match (view.overlay, &policy.guided) {
        (None, _) => None,
        (Some(index), None) => Some(ViewOverlay::Constant {
            alpha: spec.overlay_alpha,
            bank: textures,
            index,
        }),
        (Some(index), Some(g)) => {
            let mask = mask.ok_or_else(|| {
                VisionError::input("guided overlay", "an overlaid view needs its frame's mask")
            })?;
            Some(ViewOverlay::Guided {
                overlay: g.overlay,
                bank: textures,
                index,
                mask,
                seed: view.overlay_seed.unwrap_or(0),
            })
        }
    };
    policy_input(frame, policy, view.focus.as_ref(), &jitter, overlay)
}

/// The backbone's input for a policy view of a stored (or live) frame: the view of
/// [`PolicyView::render`] resized to `encoder_px`. The cache and closed-loop evaluation both
/// make their inputs here.
pub fn policy_input(
    frame: &Image<u8>,
    policy: &PolicySpec,
    focus: Option<&BoxPx>,
    jitter: &seeker_data::image::Jitter,
    overlay: Option<ViewOverlay<'_>>,
) -> Result<Image<u8>> {
    let img = policy.view.render(frame, focus, jitter, overlay)?;
    if img.height() == policy.encoder_px {
        return Ok(img);
    }
    Ok(ops::resize_bilinear_u8(
        &img,
        policy.encoder_px,
        policy.encoder_px,
    )?)
}

/// Render a view of a stored frame as the backbone's 224 × 224 input.
pub fn render_view(
    frame: &Image<u8>,
    view: &ViewSpec,
    alpha: f32,
    textures: &TextureBank,
) -> Result<Image<u8>> {
    let mut img = ops::crop(frame, view.top, view.left, view.side, view.side)?;
    if view.side != INPUT_SIZE {
        img = ops::resize_bilinear_u8(&img, INPUT_SIZE, INPUT_SIZE)?;
    }
    if view.overlay.is_some() {
        let overlay = RandomOverlay::new(alpha, 1.0)?;
        img = overlay.apply_index(&img, textures, view.overlay)?;
    }
    Ok(img)
}

/// Progress of a build, reported after every batch.
pub struct Progress {
    pub frames_done: usize,
    pub frames_total: usize,
    pub demo: String,
}

/// What a build did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct BuildReport {
    /// Demos computed now (the others were already cached).
    pub demos_computed: usize,
    pub frames_computed: usize,
}

/// Build (or resume) the cache for `dataset` in `dir`. `progress` is called after every
/// batch; `interrupted` is polled between batches and stops the build cleanly (finished
/// demos stay, the partial one is removed).
///
/// The steps: check the settings, read the frame shape, describe the cache (`CacheMeta`),
/// create or extend `meta.json`, then per demo either count it as cached or compute it
/// (render the views of each batch of frames, embed them, append the half-precision tokens
/// to a temporary file, and commit the demo's two files when complete).
pub fn build(
    dataset: &Dataset,
    backbone: &Backbone,
    cfg: &BuildConfig<'_>,
    dir: &Path,
    progress: &mut dyn FnMut(&Progress),
    interrupted: &dyn Fn() -> bool,
) -> Result<BuildReport> {
    build_shard(
        dataset,
        backbone,
        cfg,
        dir,
        Shard::WHOLE,
        progress,
        interrupted,
    )
}

/// One shard of a dataset's demos: those whose index is `index` modulo `count`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// Every demo.
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// `K/N` (0 <= K < N).
    pub fn parse(s: &str) -> std::result::Result<Shard, String> {
        let parsed = s
            .split_once('/')
            .and_then(|(k, n)| Some((k.trim().parse().ok()?, n.trim().parse().ok()?)));
        match parsed {
            Some((index, count)) if count > 0 && index < count => Ok(Shard { index, count }),
            _ => Err(format!("`{s}`: expected K/N with 0 <= K < N, e.g. 0/4")),
        }
    }

    pub fn holds(&self, demo_index: usize) -> bool {
        demo_index % self.count == self.index
    }
}

/// [`build`] for the demos of one shard. Views are seeded by (seed, demo, frame) and every demo
/// is its own pair of files, so shards built on several machines into one shared folder (or
/// merged by copying) give the bytes of a single build; `meta.json` is the same for all.
pub fn build_shard(
    dataset: &Dataset,
    backbone: &Backbone,
    cfg: &BuildConfig<'_>,
    dir: &Path,
    shard: Shard,
    progress: &mut dyn FnMut(&Progress),
    interrupted: &dyn Fn() -> bool,
) -> Result<BuildReport> {
    check_augment(cfg, dir)?;
    check_policy(dataset, backbone, cfg, dir)?;
    let key = image_key(&cfg.camera);
    let shape = frame_shape(dataset, &key)?;
    let meta = describe(dataset, backbone, cfg, [shape[1], shape[2]])?;
    open_meta(dir, &meta)?;

    let mut tracker = ProgressTracker {
        done: 0,
        total: dataset
            .demos()
            .iter()
            .enumerate()
            .filter(|(i, _)| shard.holds(*i))
            .map(|(_, d)| d.len)
            .sum(),
        report: progress,
    };
    let mut report = BuildReport {
        demos_computed: 0,
        frames_computed: 0,
    };
    for (di, demo) in dataset.demos().iter().enumerate() {
        if !shard.holds(di) {
            continue;
        }
        if is_cached(dir, demo, &meta) {
            tracker.advance(demo.len, &demo.name);
            continue;
        }
        let images = dataset.array(di, &key)?;
        check_demo_frames(dataset, demo, &key, &images, &shape)?;
        let job = DemoJob {
            backbone,
            cfg,
            meta: &meta,
            demo,
            images: &images,
        };
        job.compute(dir, &mut tracker, interrupted)?;
        report.demos_computed += 1;
        report.frames_computed += demo.len;
    }
    Ok(report)
}

/// Refuse bad overlay settings up front (`frame_views` relies on them being valid), and
/// augmented views without a texture to overlay.
fn check_augment(cfg: &BuildConfig<'_>, dir: &Path) -> Result<()> {
    RandomOverlay::new(cfg.augment.overlay_alpha, cfg.augment.overlay_prob)?;
    if cfg.augment.count > 0 && cfg.textures.is_empty() {
        return Err(cache_err(
            dir,
            "augmented views need at least one overlay texture",
        ));
    }
    Ok(())
}

/// A policy cache needs a valid view, an encoder side the backbone takes, and (for the crop
/// modes, or box FiLM) one box per frame of every demo.
fn check_policy(
    dataset: &Dataset,
    backbone: &Backbone,
    cfg: &BuildConfig<'_>,
    dir: &Path,
) -> Result<()> {
    let Some(policy) = &cfg.augment.policy else {
        return Ok(());
    };
    policy.view.validate().map_err(|why| cache_err(dir, why))?;
    if let Some(g) = &policy.guided {
        if policy.flip {
            return Err(cache_err(
                dir,
                "a mirrored cache takes Random Overlay, not the guided overlay",
            ));
        }
        for d in dataset.demos() {
            let guide = cfg.masks.and_then(|m| m.get(&d.name));
            let cells = guide.map_or(0, |g| g.grid.cells());
            let ok = guide.is_some_and(|m| {
                m.maps.len() == d.len
                    && m.views.len() == d.len
                    && m.maps.iter().all(|f| f.len() == cells)
            });
            if !ok {
                return Err(cache_err(
                    dir,
                    format!(
                        "{}: the guided overlay needs one patch map and view per frame from {}",
                        d.name, g.rois
                    ),
                ));
            }
        }
    }
    backbone.kind().grid_at(policy.encoder_px)?;
    let needs = policy.view.mode.crops() || policy.rois.is_some();
    match cfg.boxes {
        None if needs => Err(cache_err(
            dir,
            format!(
                "a {} view needs boxes: pass an ROI file (made by `seeker extract` or `seeker roi oracle|fixed`)",
                policy.view.mode.name()
            ),
        )),
        Some(boxes) => {
            for d in dataset.demos() {
                let n = boxes.get(&d.name).map(Vec::len);
                if n != Some(d.len) {
                    return Err(cache_err(
                        dataset.path(),
                        format!(
                            "{}: the ROI file has {} boxes for its {} frames",
                            d.name,
                            n.map_or("no".to_string(), |n| n.to_string()),
                            d.len
                        ),
                    ));
                }
            }
            Ok(())
        }
        None => Ok(()),
    }
}

/// The shape `[T, H, W, 3]` of the first demo's `key`, which every demo must share.
fn frame_shape(dataset: &Dataset, key: &str) -> Result<Vec<usize>> {
    let first = dataset.array(0, key)?;
    let shape = first.shape().to_vec();
    if shape.len() != 4 || shape[3] != 3 {
        return Err(cache_err(
            dataset.path(),
            format!("{key}: expected uint8 [T, H, W, 3], found {shape:?}"),
        ));
    }
    Ok(shape)
}

/// What the cache for `dataset` made with these settings holds.
fn describe(
    dataset: &Dataset,
    backbone: &Backbone,
    cfg: &BuildConfig<'_>,
    frame_px: [usize; 2],
) -> Result<CacheMeta> {
    let kind = backbone.kind();
    let grid = match &cfg.augment.policy {
        Some(p) => kind.grid_at(p.encoder_px)?,
        None => kind.grid(),
    };
    Ok(CacheMeta {
        format: FORMAT,
        backbone: kind.name().to_string(),
        weights_sha256: backbone.weights_sha256().to_string(),
        dataset: dataset.path().display().to_string(),
        camera: cfg.camera.clone(),
        frame_px,
        grid: [grid.0, grid.1],
        dim: kind.dim(),
        stride_px: kind.stride(),
        views: 1 + cfg.augment.count,
        augment: cfg.augment.clone(),
        demos: dataset
            .demos()
            .iter()
            .map(|d| CacheDemo {
                name: d.name.clone(),
                number: d.number,
                frames: d.len,
            })
            .collect(),
    })
}

/// Create `dir` and its `meta.json`, or check that an existing cache has the same settings
/// and add the demos it does not list yet.
fn open_meta(dir: &Path, meta: &CacheMeta) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| VisionError::io(dir, e))?;
    let mp = meta_path(dir);
    if mp.exists() {
        let old = read_meta(dir)?;
        old.same_settings(meta)
            .map_err(|why| cache_err(&mp, format!("refusing to mix caches: {why}")))?;
        let mut merged = old.clone();
        for d in &meta.demos {
            if !merged.demos.iter().any(|c| c.name == d.name) {
                merged.demos.push(d.clone());
            }
        }
        if merged != old {
            write_meta(dir, &merged)?;
        }
    } else {
        write_meta(dir, meta)?;
    }
    Ok(())
}

/// Whether `demo` is already cached: both files exist and the tokens have the full length.
fn is_cached(dir: &Path, demo: &DemoInfo, meta: &CacheMeta) -> bool {
    let tp = tokens_path(dir, &demo.name);
    let vp = views_path(dir, &demo.name);
    tp.exists()
        && vp.exists()
        && std::fs::metadata(&tp).map(|m| m.len()).unwrap_or(0) == meta.demo_bytes(demo.len)
}

/// Every demo's frames must have the first demo's size.
fn check_demo_frames(
    dataset: &Dataset,
    demo: &DemoInfo,
    key: &str,
    images: &StoredArray,
    shape: &[usize],
) -> Result<()> {
    if images.shape()[1..] != shape[1..] {
        return Err(cache_err(
            dataset.path(),
            format!(
                "{}/{key}: frames {:?} differ from the first demo's {:?}",
                demo.name,
                &images.shape()[1..],
                &shape[1..]
            ),
        ));
    }
    Ok(())
}

/// Frames done so far, reported to the caller's callback.
struct ProgressTracker<'p> {
    done: usize,
    total: usize,
    report: &'p mut dyn FnMut(&Progress),
}

impl ProgressTracker<'_> {
    fn advance(&mut self, frames: usize, demo: &str) {
        self.done += frames;
        (self.report)(&Progress {
            frames_done: self.done,
            frames_total: self.total,
            demo: demo.to_string(),
        });
    }
}

/// Computing one demo that is not cached yet.
struct DemoJob<'a> {
    backbone: &'a Backbone,
    cfg: &'a BuildConfig<'a>,
    meta: &'a CacheMeta,
    demo: &'a DemoInfo,
    images: &'a StoredArray,
}

impl DemoJob<'_> {
    /// Render, embed and write the demo batch by batch, then commit its files. On an
    /// interrupt or an error the partial token file is removed.
    fn compute(
        &self,
        dir: &Path,
        tracker: &mut ProgressTracker<'_>,
        interrupted: &dyn Fn() -> bool,
    ) -> Result<()> {
        let mut writer = TokenWriter::create(&tokens_path(dir, &self.demo.name))?;
        let mut all_views: Vec<Vec<ViewSpec>> = Vec::with_capacity(self.demo.len);
        let step = self.cfg.batch_frames.max(1);
        let mut t0 = 0;
        while t0 < self.demo.len {
            if interrupted() {
                return Err(cache_err(
                    dir,
                    "interrupted; finished demos are kept, rerun to resume",
                ));
            }
            let t1 = (t0 + step).min(self.demo.len);
            let batch = self.render(t0, t1, &mut all_views)?;
            let tokens = self.backbone.embed_sized(&batch)?;
            writer.append(&tokens.patches)?;
            tracker.advance(t1 - t0, &self.demo.name);
            t0 = t1;
        }
        writer.commit(&views_path(dir, &self.demo.name), &all_views)
    }

    /// The backbone inputs of frames `t0..t1`, every view of a frame in turn; the views are
    /// appended to `all_views`.
    fn render(
        &self,
        t0: usize,
        t1: usize,
        all_views: &mut Vec<Vec<ViewSpec>>,
    ) -> Result<Vec<Image<u8>>> {
        let frame_px = self.meta.frame_px;
        let cfg = self.cfg;
        let pixels: Vec<u8> = self.images.read_rows(t0, t1)?;
        let per = frame_px[0] * frame_px[1] * 3;
        let mut batch = Vec::with_capacity((t1 - t0) * self.meta.views);
        for t in t0..t1 {
            let frame = Image::new(
                frame_px[0],
                frame_px[1],
                3,
                pixels[(t - t0) * per..(t - t0 + 1) * per].to_vec(),
            )?;
            let frame = match &cfg.augment.policy {
                Some(p) if p.flip => seeker_data::image::flip_horizontal(&frame),
                _ => frame,
            };
            let views = match &cfg.augment.policy {
                Some(policy) => {
                    let roi = cfg
                        .boxes
                        .and_then(|b| b.get(&self.demo.name))
                        .and_then(|b| b.get(t));
                    let views = policy_views(
                        &cfg.augment,
                        policy,
                        frame_px,
                        self.demo.number,
                        t,
                        roi,
                        cfg.textures,
                    )
                    .map_err(|e| {
                        cache_err(
                            Path::new(&self.meta.dataset),
                            format!("{} frame {t}: {e}", self.demo.name),
                        )
                    })?;
                    let mask = match (
                        &policy.guided,
                        cfg.masks.and_then(|m| m.get(&self.demo.name)),
                    ) {
                        (Some(_), Some(g)) if views.iter().any(|v| v.overlay.is_some()) => {
                            Some(g.work_mask(t, frame_px[1], frame_px[0], policy.view.work_px)?)
                        }
                        _ => None,
                    };
                    let mask = mask.as_deref();
                    for v in &views {
                        batch.push(render_policy_view(
                            &frame,
                            v,
                            &cfg.augment,
                            policy,
                            cfg.textures,
                            mask,
                        )?);
                    }
                    views
                }
                None => {
                    let views =
                        frame_views(&cfg.augment, frame_px, self.demo.number, t, cfg.textures);
                    for v in &views {
                        batch.push(render_view(
                            &frame,
                            v,
                            cfg.augment.overlay_alpha,
                            cfg.textures,
                        )?);
                    }
                    views
                }
            };
            all_views.push(views);
        }
        Ok(batch)
    }
}

/// A demo's token file, written as little-endian half floats under a temporary name.
/// Dropped without `commit`, the temporary file is removed.
struct TokenWriter {
    // Declared before `tmp` so that it is dropped (and flushed) before the file is removed.
    out: BufWriter<File>,
    tmp: TempPath,
}

impl TokenWriter {
    fn create(target: &Path) -> Result<Self> {
        let tmp = TempPath::new(target)?;
        let file = File::create(tmp.path()).map_err(|e| VisionError::io(tmp.path(), e))?;
        Ok(Self {
            out: BufWriter::with_capacity(1 << 20, file),
            tmp,
        })
    }

    fn append(&mut self, patches: &[f32]) -> Result<()> {
        let mut bytes = Vec::with_capacity(patches.len() * 2);
        for v in patches {
            bytes.extend_from_slice(&f16::from_f32(*v).to_le_bytes());
        }
        self.out
            .write_all(&bytes)
            .map_err(|e| VisionError::io(self.tmp.path(), e))
    }

    /// Flush the tokens, write the views file (atomically), then rename the tokens into place:
    /// a demo counts as cached only once both exist.
    fn commit(self, views: &Path, all_views: &[Vec<ViewSpec>]) -> Result<()> {
        // `out` is bound last so that, on an error, it is dropped before `tmp` removes the file.
        let tmp = self.tmp;
        let mut out = self.out;
        out.flush().map_err(|e| VisionError::io(tmp.path(), e))?;
        drop(out);
        let views_json =
            serde_json::to_vec(all_views).map_err(|e| cache_err(views, e.to_string()))?;
        seeker_data::atomic::write_bytes(views, &views_json)?;
        tmp.commit()?;
        Ok(())
    }
}

fn write_meta(dir: &Path, meta: &CacheMeta) -> Result<()> {
    let text = serde_json::to_string_pretty(meta).map_err(|e| cache_err(dir, e.to_string()))?;
    seeker_data::atomic::write_bytes(&meta_path(dir), text.as_bytes())?;
    Ok(())
}

fn read_meta(dir: &Path) -> Result<CacheMeta> {
    let path = meta_path(dir);
    let text = std::fs::read_to_string(&path).map_err(|e| VisionError::io(&path, e))?;
    let meta: CacheMeta = serde_json::from_str(&text)
        .map_err(|e| cache_err(&path, format!("not a Seeker feature cache: {e}")))?;
    if meta.format != FORMAT {
        return Err(cache_err(
            &path,
            format!("cache format {}, this build reads {FORMAT}", meta.format),
        ));
    }
    Ok(meta)
}

/// A finished cache, opened for reading.
pub struct FeatureCache {
    dir: PathBuf,
    meta: CacheMeta,
}

/// The memory-mapped tokens of one demo.
pub struct DemoTokens {
    mmap: Mmap,
    pub frames: usize,
    pub views: Vec<Vec<ViewSpec>>,
    per_view: usize,
    n_views: usize,
}

impl FeatureCache {
    pub fn open(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let meta = read_meta(&dir)?;
        Ok(FeatureCache { dir, meta })
    }

    pub fn meta(&self) -> &CacheMeta {
        &self.meta
    }

    /// The cache's folder.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Fail unless every demo of `dataset` is in the cache with the same frame count and its
    /// files are whole.
    pub fn check_dataset(&self, dataset: &Dataset) -> Result<()> {
        for d in dataset.demos() {
            match self.meta.demos.iter().find(|c| c.name == d.name) {
                None => {
                    return Err(cache_err(
                        &self.dir,
                        format!("has no {} of {}", d.name, dataset.path().display()),
                    ))
                }
                Some(c) if c.frames != d.len => {
                    return Err(cache_err(
                        &self.dir,
                        format!(
                            "{} has {} frames, the dataset {} (features from another dataset?)",
                            d.name, c.frames, d.len
                        ),
                    ))
                }
                Some(_) if !is_cached(&self.dir, d, &self.meta) => {
                    return Err(cache_err(
                        &self.dir,
                        format!(
                            "{} is not computed yet (an interrupted build, or another --shard's): run seeker features again with the same settings",
                            d.name
                        ),
                    ))
                }
                Some(_) => {}
            }
        }
        Ok(())
    }

    /// Fail unless the cache was made by `backbone` with the given weights hash.
    pub fn check_backbone(&self, backbone: &str, weights_sha256: Option<&str>) -> Result<()> {
        if self.meta.backbone != backbone {
            return Err(cache_err(
                &self.dir,
                format!("made by {}, expected {backbone}", self.meta.backbone),
            ));
        }
        if let Some(sha) = weights_sha256 {
            if sha != self.meta.weights_sha256 {
                return Err(cache_err(
                    &self.dir,
                    "made with other weights (SHA-256 differs)",
                ));
            }
        }
        Ok(())
    }

    /// Map the tokens of demo `name`.
    pub fn demo(&self, name: &str) -> Result<DemoTokens> {
        let d = self
            .meta
            .demos
            .iter()
            .find(|d| d.name == name)
            .ok_or_else(|| cache_err(&self.dir, format!("no demo {name}")))?;
        let tp = tokens_path(&self.dir, name);
        let file = File::open(&tp).map_err(|e| VisionError::io(&tp, e))?;
        let expected = self.meta.demo_bytes(d.frames);
        let found = file.metadata().map_err(|e| VisionError::io(&tp, e))?.len();
        if found != expected {
            return Err(cache_err(&tp, format!("{found} bytes, expected {expected} ({} frames x {} views x {}x{} tokens x {} x f16); incomplete, rerun `seeker features` to finish it", d.frames, self.meta.views, self.meta.grid[0], self.meta.grid[1], self.meta.dim)));
        }
        // SAFETY: read-only map of a file that is complete (checked above) and only ever replaced by rename.
        let mmap = unsafe { Mmap::map(&file) }.map_err(|e| VisionError::io(&tp, e))?;
        let vp = views_path(&self.dir, name);
        let text = std::fs::read(&vp).map_err(|e| VisionError::io(&vp, e))?;
        let views: Vec<Vec<ViewSpec>> =
            serde_json::from_slice(&text).map_err(|e| cache_err(&vp, e.to_string()))?;
        if views.len() != d.frames || views.iter().any(|v| v.len() != self.meta.views) {
            return Err(cache_err(
                &vp,
                format!("expected {} frames x {} views", d.frames, self.meta.views),
            ));
        }
        Ok(DemoTokens {
            mmap,
            frames: d.frames,
            views,
            per_view: self.meta.grid[0] * self.meta.grid[1] * self.meta.dim,
            n_views: self.meta.views,
        })
    }
}

impl DemoTokens {
    /// Raw half-precision tokens `[h·w·D]` (little-endian bytes) of (frame, view).
    pub fn raw(&self, frame: usize, view: usize) -> Option<&[u8]> {
        if frame >= self.frames || view >= self.n_views {
            return None;
        }
        let start = (frame * self.n_views + view) * self.per_view * 2;
        self.mmap.get(start..start + self.per_view * 2)
    }

    /// Tokens of (frame, view) as f32 `[h·w, D]`.
    pub fn tokens(&self, frame: usize, view: usize) -> Option<Vec<f32>> {
        self.raw(frame, view).map(|b| {
            b.chunks_exact(2)
                .map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32())
                .collect()
        })
    }
}
