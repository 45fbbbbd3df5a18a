//! `seeker extract --checkpoint RUN --dataset F.hdf5 [--features DIR | --weights W] [--out R.hdf5]`:
//! the ROI of every frame, written next to the data (new `roi/*` keys per demo) or to a
//! sidecar file with the same demo structure, as an ROI file (`seeker_data::roi_file`) of
//! source `seeker`. A LeRobot v3 folder gets the sidecar, and with `--lerobot-copy DIR` a copy
//! of itself with the ROI as a per-frame feature.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use seeker_data::image::{Image, TextureBank};
use seeker_data::roi_file::{ImageSize, Rows, Source as RoiSource, TokenGrid};
use seeker_data::{Dataset, KeyTarget, Provenance, RoiDemo, RoiWriter};
use seeker_model::checkpoint::Checkpoint;
use seeker_model::error::SeekerError;
use seeker_model::extract::{DemoRois, Extractor};
use seeker_model::proprio;
use seeker_model::roi::ViewCrop;
use seeker_vision::cache::{self, FeatureCache, ViewSpec};
use seeker_vision::{Backbone, BackboneKind};

#[derive(Args, Debug)]
pub struct ExtractArgs {
    /// A run folder (its latest checkpoint) or one checkpoint folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    #[arg(long)]
    pub dataset: PathBuf,
    /// Feature cache of the dataset, made by the checkpoint's backbone (the fast path).
    #[arg(long)]
    pub features: Option<PathBuf>,
    /// Without --features: the backbone weights, to embed the frames here (centre crop).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Sidecar file to write [default: add the keys to the dataset itself; for a LeRobot
    /// folder, the sidecar `<folder>.rois.hdf5` beside it].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// For a LeRobot folder: also write a copy of it here with the ROI as a new per-frame
    /// feature, `observation.roi.<camera>` (`float32 [4]`: x_min, y_min, x_max, y_max in
    /// pixels of the camera's frames).
    #[arg(long)]
    pub lerobot_copy: Option<PathBuf>,
    /// Task string [default: the checkpoint's task for the dataset's env_name].
    #[arg(long)]
    pub task: Option<String>,
    /// How the dataset names our keys (a `seeker_data::key_map` TOML; e.g. for a LeRobot
    /// folder, the proprioception's columns of `obs/state`).
    #[arg(long)]
    pub keys: Option<PathBuf>,
    /// Replace `roi/*` keys that already exist.
    #[arg(long)]
    pub overwrite: bool,
}

enum Source {
    Cache(Box<FeatureCache>),
    Pixels(Backbone),
}

pub fn run(args: ExtractArgs) -> Result<ExitCode> {
    let ckpt = Checkpoint::open(&args.checkpoint)?;
    let ds = Dataset::open_with_keys(&args.dataset, args.keys.as_deref())?;
    if ds.demos().is_empty() {
        bail!("{}: holds no demos", args.dataset.display());
    }
    let t = &ckpt.meta.tokens;
    let source = match (&args.features, &args.weights) {
        (Some(dir), _) => {
            let cache = FeatureCache::open(dir)?;
            ckpt.check_features(&cache, &ds)?;
            Source::Cache(Box::new(cache))
        }
        (None, Some(w)) => {
            let kind: BackboneKind = t.backbone.parse()?;
            let b = Backbone::load(kind, w)?;
            if b.weights_sha256() != t.weights_sha256 {
                bail!(
                    "{}: not the weights the checkpoint was trained on (SHA-256 differs)",
                    w.display()
                );
            }
            Source::Pixels(b)
        }
        (None, None) => {
            bail!("give --features DIR (cached tokens) or --weights W (embed the frames here)")
        }
    };
    let entry = ckpt.task(args.task.as_deref(), ds.env_name())?;
    let extractor = Extractor::new(&ckpt, entry.embedding.clone())?;
    if args.lerobot_copy.is_some() && !ds.is_lerobot() {
        bail!(
            "{}: --lerobot-copy needs a LeRobot v3 folder as --dataset",
            args.dataset.display()
        );
    }
    let target = match (&args.out, ds.is_lerobot()) {
        (Some(p), _) => KeyTarget::Sidecar(p.clone()),
        (None, true) => KeyTarget::Sidecar(lerobot_sidecar(&args.dataset)),
        (None, false) => KeyTarget::InPlace,
    };
    let (h, w) = seeker_data::camera::image_size(&ds, 0, &t.camera)?;
    let g = &extractor.geometry;
    let provenance = Provenance::new(
        RoiSource::Seeker {
            checkpoint: ckpt.dir.display().to_string(),
            step: ckpt.meta.step as u64,
            backbone: t.backbone.clone(),
            task: entry.task.clone(),
            top_p: ckpt.config.roi.top_p,
            drop_heads: ckpt.config.roi.drop_heads,
        },
        &t.camera,
        ImageSize {
            width: w,
            height: h,
        },
        Some(TokenGrid {
            grid: [g.grid.0, g.grid.1],
            stride_px: g.stride_px,
            offset_px: g.offset_px,
            input_px: g.input_px,
        }),
    );
    let mut writer = RoiWriter::new(&ds, target, args.overwrite, provenance)?;
    let total: usize = ds.total_frames();
    let bar = ProgressBar::new(total as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} frames {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message("extract");
    let start = Instant::now();
    let no_textures = TextureBank::procedural(1, 8, 0)?;
    for (i, demo) in ds.demos().iter().enumerate() {
        seeker_data::atomic::check_interrupt()?;
        let m = &ckpt.config.model;
        let (state, _) = proprio::states(&ds, i, &ckpt.normalizers, m.proprio, m.rotation)?;
        let rois: DemoRois = match &source {
            Source::Cache(cache) => {
                let tokens = cache.demo(&demo.name)?;
                let views: Vec<ViewCrop> = tokens.views.iter().map(|v| crop(&v[0])).collect();
                extractor.demo(
                    demo.len,
                    &mut |f| {
                        tokens.tokens(f, 0).ok_or_else(|| {
                            SeekerError::Invalid(format!("{}: no frame {f}", demo.name))
                        })
                    },
                    &state,
                    &views,
                )?
            }
            Source::Pixels(backbone) => {
                let key = format!("obs/{}_image", t.camera);
                let images = ds.array(i, &key)?;
                let shape = images.shape().to_vec();
                let [_, h, w, c] = shape[..] else {
                    bail!(
                        "{}: {key} has shape {shape:?}, expected [T, H, W, 3]",
                        ds.path().display()
                    );
                };
                // The cache's centre view: a 14/15 crop (224 of 240), resized to 224.
                let view = cache::centre_view([h, w], cache::crop_side(h.min(w)));
                let views = vec![crop(&view); demo.len];
                extractor.demo(
                    demo.len,
                    &mut |f| {
                        let px: Vec<u8> = images.read_rows(f, f + 1)?;
                        let frame = Image::new(h, w, c, px)?;
                        let input = cache::render_view(&frame, &view, 0.0, &no_textures)?;
                        let tok = backbone.embed(&[input])?;
                        Ok(tok.patches)
                    },
                    &state,
                    &views,
                )?
            }
        };
        writer.write(i, &roi_demo(&rois))?;
        bar.inc(demo.len as u64);
    }
    bar.finish_and_clear();
    let out = writer.commit()?;
    if let Some(copy) = &args.lerobot_copy {
        let rois = seeker_data::RoiFile::open(&out)?;
        let name = format!("observation.roi.{}", t.camera);
        let names: Vec<String> = ["x_min", "y_min", "x_max", "y_max"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        ds.write_lerobot_copy(
            copy,
            &name,
            &names,
            &|d| {
                Ok(rois
                    .boxes(d)?
                    .iter()
                    .flat_map(|b| [b.x_min, b.y_min, b.x_max, b.y_max])
                    .collect())
            },
            args.overwrite,
        )?;
        eprintln!(
            "extract: {name} added to a copy of the dataset -> {}",
            copy.display()
        );
    }
    eprintln!(
        "extract: {} frames of {} demos in {:.1} s ({:.2} ms/frame) -> {}",
        total,
        ds.demos().len(),
        start.elapsed().as_secs_f64(),
        1e3 * start.elapsed().as_secs_f64() / total.max(1) as f64,
        out.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// `data/lerobot_folder` → `data/lerobot_folder.rois.hdf5`.
fn lerobot_sidecar(folder: &std::path::Path) -> PathBuf {
    let mut name = folder
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_else(|| "lerobot".into());
    name.push(".rois.hdf5");
    folder.with_file_name(name)
}

fn crop(v: &ViewSpec) -> ViewCrop {
    ViewCrop {
        top: v.top as f32,
        left: v.left as f32,
        side: v.side as f32,
    }
}

/// The extractor's arrays as the ROI file's per-demo record.
fn roi_demo(r: &DemoRois) -> RoiDemo {
    let (np, h, d) = (r.patches, r.heads, r.dim);
    RoiDemo {
        boxes: (0..r.frames).map(|t| r.box_at(t)).collect(),
        view: Some(r.view.chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect()),
        mask: Some(Rows::new(vec![np], r.mask.clone())),
        fused: Some(Rows::new(vec![np], r.fused.clone())),
        head_maps: Some(Rows::new(vec![h, np], r.head_maps.clone())),
        head_weights: Some(Rows::new(vec![h], r.head_weights.clone())),
        context: Some(Rows::new(vec![d], r.context.clone())),
        keyframe: Some(r.keyframe.clone()),
    }
}
