//! `seeker features`: frozen-backbone tokens for every frame of a dataset, cached in
//! half precision and memory-mapped, with K augmented views per frame.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use seeker_data::image::{BoxPx, GuidedOverlay, PolicyView, TextureBank, ViewMode};
use seeker_data::{Dataset, RoiFile};
use seeker_vision::cache::{self, AugmentSpec, BuildConfig, DemoGuide, GuidedSpec, PolicySpec};
use seeker_vision::{Backbone, BackboneKind};

#[derive(Args, Debug)]
pub struct FeaturesArgs {
    /// The robomimic .hdf5 dataset.
    #[arg(long)]
    pub dataset: PathBuf,
    /// Camera whose `obs/<camera>_image` frames are embedded.
    #[arg(long, default_value = "agentview")]
    pub camera: String,
    /// dinov3-vits16 | dinov3-vits16plus (the authors') | dinov3-vitb16 | dinov2-vits14 | dinov2-vits14-reg | efficientnet-lite0
    #[arg(long, default_value = "efficientnet-lite0")]
    pub backbone: String,
    /// Weights (safetensors).
    #[arg(long, default_value = "weights/efficientnet-lite0.safetensors")]
    pub weights: PathBuf,
    /// Output folder; an existing cache with the same settings is resumed/extended, one
    /// with other settings is refused.
    #[arg(long)]
    pub out: PathBuf,
    /// Augmented views per frame besides the centre crop: seeded random 224 crops of the
    /// 240 frame with Random Overlay (`--overlay-alpha`, `--overlay-prob`).
    #[arg(long, default_value_t = 4)]
    pub augment: usize,
    /// Random Overlay: weight of the frame in `alpha * I + (1 - alpha) * texture` (paper: 0.6).
    #[arg(long, default_value_t = 0.6)]
    pub overlay_alpha: f32,
    /// Random Overlay: probability that an augmented view is overlaid (paper: 0.5).
    #[arg(long, default_value_t = 0.5)]
    pub overlay_prob: f32,
    /// Seed of the crops and overlays.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Folder of overlay texture images (default: 64 procedural textures).
    #[arg(long)]
    pub textures: Option<PathBuf>,
    /// Frames per backbone call (each with all its views).
    #[arg(long, default_value_t = 4)]
    pub batch_frames: usize,
    /// Threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Cache a policy's view instead of Seeker's: whole | crop | low-res-crop (the authors'
    /// 224 → 84 → 76 whole image, or the square ROI + 8 px cut from the 224 image to 76;
    /// `--augment` training draws, their second half with Random Overlay).
    #[arg(long)]
    pub view: Option<String>,
    /// The ROI file of the dataset's boxes (`seeker extract`, `seeker roi oracle|fixed`):
    /// required by the crop views; with `--view whole` it records the box for box FiLM.
    #[arg(long)]
    pub rois: Option<PathBuf>,
    /// Side of the backbone's input for a policy view (the 76 px view is resized to it).
    #[arg(long, default_value_t = 112)]
    pub encoder_px: usize,
    /// MirrorAug's mirrored policy cache: every frame flipped left–right (`--view whole`
    /// only; the policy pairs it with reflected proprioception and actions).
    #[arg(long)]
    pub flip: bool,
    /// The mask-guided overlay instead of Random Overlay on a policy cache's overlaid views:
    /// the ROI file whose patch maps (`roi/fused`, else the patch mask) weight the image,
    /// `M·I + (1 − M)·texture` (the authors' `image_augmentation` profile). Seeker's ROIs
    /// give the Seeker-guided rows, RVT2's heat maps the RVT2-guided one.
    #[arg(long)]
    pub guided_rois: Option<PathBuf>,
    /// Guided overlay: noise on the mask (the authors: 0.05).
    #[arg(long, default_value_t = 0.05)]
    pub guided_noise: f32,
    /// Guided overlay: the mask's clamp (the authors: 0.3 and 0.8).
    #[arg(long, default_value_t = 0.3)]
    pub guided_min: f32,
    #[arg(long, default_value_t = 0.8)]
    pub guided_max: f32,
    /// Only the demos whose index is K modulo N (`K/N`, 0 <= K < N): run one shard per machine
    /// into a shared folder (or copy the folders together); the result is the bytes of one
    /// build, and a last run without `--shard` checks it and fills any gap.
    #[arg(long, value_parser = cache::Shard::parse)]
    pub shard: Option<cache::Shard>,
}

/// Every demo's boxes, by demo name.
type DemoBoxes = BTreeMap<String, Vec<BoxPx>>;

/// The guided overlay's settings and every demo's patch maps, from `--guided-rois`.
fn guided_spec(
    args: &FeaturesArgs,
    dataset: &Dataset,
) -> Result<Option<(GuidedSpec, BTreeMap<String, DemoGuide>)>> {
    let Some(path) = &args.guided_rois else {
        return Ok(None);
    };
    if args.view.is_none() {
        anyhow::bail!("--guided-rois is for a policy cache: give --view whole|crop|low-res-crop");
    }
    if args.flip {
        anyhow::bail!("--guided-rois and --flip: MirrorAug's mirrored caches take Random Overlay");
    }
    let overlay = GuidedOverlay::new(args.guided_noise, args.guided_min, args.guided_max)?;
    let file = RoiFile::open(path)?;
    let p = file.provenance();
    if let Some(cam) = &p.camera {
        if *cam != args.camera {
            anyhow::bail!(
                "{}: its maps are of camera {cam}, not --camera {}",
                path.display(),
                args.camera
            );
        }
    }
    let grid = p.grid.with_context(|| {
        format!("{}: no token grid in its provenance: a box-only ROI file has no map to guide the overlay", path.display())
    })?;
    let mut guides = BTreeMap::new();
    for d in dataset.demos() {
        let i = file.demo_index(&d.name).with_context(|| {
            format!(
                "{}: no ROIs for {} of {}",
                path.display(),
                d.name,
                dataset.path().display()
            )
        })?;
        let r = file.demo(i)?;
        let maps: Vec<Vec<f32>> = match (&r.fused, &r.mask) {
            (Some(f), _) => (0..d.len).map(|t| f.frame(t).to_vec()).collect(),
            (None, Some(m)) => (0..d.len)
                .map(|t| m.frame(t).iter().map(|&v| f32::from(v)).collect())
                .collect(),
            (None, None) => anyhow::bail!(
                "{}: data/{}: neither roi/fused nor roi/mask: no map to guide the overlay",
                path.display(),
                d.name
            ),
        };
        let views = r.view.clone().with_context(|| {
            format!(
                "{}: data/{}: no roi/view (the crop its tokens saw)",
                path.display(),
                d.name
            )
        })?;
        guides.insert(d.name.clone(), DemoGuide { grid, maps, views });
    }
    let rois = format!("{} ({})", path.display(), p.source.kind());
    Ok(Some((GuidedSpec { overlay, rois }, guides)))
}

/// The policy view's settings and every demo's boxes, from the flags.
fn policy_spec(
    args: &FeaturesArgs,
    dataset: &Dataset,
) -> Result<Option<(PolicySpec, Option<DemoBoxes>)>> {
    let Some(mode) = &args.view else {
        if args.flip {
            anyhow::bail!("--flip is for a policy cache: give --view whole");
        }
        if args.rois.is_some() {
            anyhow::bail!("--rois is for a policy cache: give --view whole|crop|low-res-crop");
        }
        return Ok(None);
    };
    let mode: ViewMode = mode.parse().map_err(anyhow::Error::msg)?;
    let (rois, boxes) = match &args.rois {
        Some(path) => {
            let file = RoiFile::open(path)?;
            let p = file.provenance();
            if let Some(cam) = &p.camera {
                if *cam != args.camera {
                    anyhow::bail!(
                        "{}: its boxes are of camera {cam}, not --camera {}",
                        path.display(),
                        args.camera
                    );
                }
            }
            let mut boxes = BTreeMap::new();
            for d in dataset.demos() {
                let i = file.demo_index(&d.name).with_context(|| {
                    format!("{}: no ROIs for {} of {}", path.display(), d.name, dataset.path().display())
                })?;
                boxes.insert(d.name.clone(), file.boxes(i)?);
            }
            (Some(format!("{} ({})", path.display(), p.source.kind())), Some(boxes))
        }
        None if mode.crops() => anyhow::bail!(
            "--view {} needs --rois: make them with `seeker extract` (Seeker), `seeker roi oracle` or `seeker roi fixed`",
            mode.name()
        ),
        None => (None, None),
    };
    if args.flip && (mode.crops() || rois.is_some()) {
        anyhow::bail!(
            "--flip makes MirrorAug's mirrored whole view: use it with --view whole and no --rois"
        );
    }
    Ok(Some((
        PolicySpec {
            view: PolicyView::with_mode(mode),
            encoder_px: args.encoder_px,
            rois,
            flip: args.flip,
            guided: None,
        },
        boxes,
    )))
}

pub fn run(args: FeaturesArgs) -> Result<ExitCode> {
    let kind: BackboneKind = args.backbone.parse()?;
    if let Some(t) = args.threads {
        seeker_vision::kernels::init_threads(t);
    }
    let dataset = Dataset::open(&args.dataset)?;
    let backbone =
        Backbone::load(kind, &args.weights).with_context(|| format!("loading {kind}"))?;
    let (textures, source) = match &args.textures {
        Some(dir) => (TextureBank::from_folder(dir)?, dir.display().to_string()),
        None => (
            TextureBank::procedural(64, 256, args.seed)?,
            format!("procedural:64:{}", args.seed),
        ),
    };
    let frame_side = {
        let a = dataset.array(0, &format!("obs/{}_image", args.camera))?;
        a.shape()
            .get(1)
            .copied()
            .unwrap_or(240)
            .min(a.shape().get(2).copied().unwrap_or(240))
    };
    let crop_px = cache::crop_side(frame_side);
    let policy = policy_spec(&args, &dataset)?;
    let guided = guided_spec(&args, &dataset)?;
    let (policy, boxes) = match policy {
        Some((p, b)) => (Some(p), b),
        None => (None, None),
    };
    let (policy, guides) = match (policy, guided) {
        (Some(mut p), Some((g, maps))) => {
            p.guided = Some(g);
            (Some(p), Some(maps))
        }
        (p, _) => (p, None),
    };
    let cfg = BuildConfig {
        camera: args.camera.clone(),
        augment: AugmentSpec {
            count: args.augment,
            seed: args.seed,
            crop_px,
            overlay_alpha: args.overlay_alpha,
            overlay_prob: args.overlay_prob,
            textures: source,
            policy,
        },
        textures: &textures,
        batch_frames: args.batch_frames,
        boxes: boxes.as_ref(),
        masks: guides.as_ref(),
    };
    let shard = args.shard.unwrap_or(cache::Shard::WHOLE);
    let mine: Vec<usize> = (0..dataset.demos().len())
        .filter(|&i| shard.holds(i))
        .collect();
    let total = mine.iter().map(|&i| dataset.demos()[i].len).sum::<usize>() as u64;
    let bar = ProgressBar::new(total);
    bar.set_style(
        ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} frames {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let start = Instant::now();
    let mut first_done: Option<usize> = None;
    let report = cache::build_shard(
        &dataset,
        &backbone,
        &cfg,
        &args.out,
        shard,
        &mut |p| {
            first_done.get_or_insert(p.frames_done);
            bar.set_message(p.demo.clone());
            bar.set_position(p.frames_done as u64);
        },
        &seeker_data::atomic::interrupt_requested,
    )?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let skipped = mine.len() - report.demos_computed;
    let views = 1 + args.augment;
    let new_frames = report.frames_computed;
    let of = if shard == cache::Shard::WHOLE {
        String::new()
    } else {
        format!(
            " of shard {}/{} ({} demos in all)",
            shard.index,
            shard.count,
            dataset.demos().len()
        )
    };
    eprintln!(
        "{}: {} demos{of} ({} already cached), {} frames x {views} views with {kind}; {:.1} s, {:.1} frames/s ({:.1} images/s)",
        args.out.display(),
        mine.len(),
        skipped,
        total,
        secs,
        new_frames as f64 / secs.max(1e-9),
        (new_frames * views) as f64 / secs.max(1e-9),
    );
    Ok(ExitCode::SUCCESS)
}
