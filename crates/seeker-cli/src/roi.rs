//! `seeker roi oracle | fixed`: ROI files that need no learning, in the format `seeker
//! extract` writes (`seeker_data::roi_file`), so `eval-roi`, `viz` and `--compare` treat them
//! like any other.
//!
//! - `oracle`: the simulator's stage-aware oracle boxes (`obs/oracle_bbox_<camera>`), the
//!   upper bound a learned ROI is judged against.
//! - `fixed --rule whole | centre | eef`: the whole image; a box centred in the image; a box
//!   centred on the end-effector projected through the per-frame calibration. Without
//!   `--side` the box has the oracle's median width and median height over the dataset, the
//!   same box `eval-roi` reports as "end-effector box of the oracle's median size": a fixed
//!   box that could be tuned on the oracle without learning anything, so the learned ROI
//!   has to beat a box of the right size, not a guess.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use seeker_data::camera::{image_size, read_cameras_sized};
use seeker_data::image::BoxPx;
use seeker_data::keyframe_rule::{demo_keyframes, KeyframeRule};
use seeker_data::reference::{self, FixedRule};
use seeker_data::roi_file::{ImageSize, Source};
use seeker_data::stage::{read_boxes, DemoStages};
use seeker_data::stage_rule;
use seeker_data::{Dataset, KeyTarget, Provenance, RoiDemo, RoiWriter};
use seeker_model::keyframes::{match_within, peaks, top_peaks, Match};

#[derive(Subcommand, Debug)]
pub enum RoiCommand {
    /// The simulator's oracle boxes (`obs/oracle_bbox_<camera>`) as an ROI file.
    Oracle(OracleArgs),
    /// A box that needs no learning: the whole image, a centred box, or a box on the
    /// projected end-effector.
    Fixed(FixedArgs),
    /// How often the state-based stage rule (what the online Oracle ROI uses in closed loop)
    /// agrees with the stages collection labelled from the expert's phase.
    Stages(StagesArgs),
    /// Keyframes from an ROI file's keyframe score (peaks of the cosine distance between
    /// consecutive Seeker contexts) against PerAct's heuristic keyframes and the stage
    /// changes: precision and recall within ±tolerance frames.
    Keyframes(KeyframesArgs),
}

#[derive(Args, Debug)]
pub struct KeyframesArgs {
    /// The dataset (with `obs/robot0_joint_vel` and `obs/stage`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// An ROI file with `roi/keyframe` (`seeker extract`).
    #[arg(long)]
    pub rois: PathBuf,
    /// Frames either side within which two keyframes agree.
    #[arg(long, default_value_t = 3)]
    pub tolerance: usize,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct StagesArgs {
    /// The dataset (made by `seeker sim collect`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Print the agreement as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct OracleArgs {
    /// The dataset (made by `seeker sim collect`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// The ROI file to write (a sidecar with the dataset's demo groups; replaced atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// The camera whose oracle boxes to copy.
    #[arg(long, default_value = "agentview")]
    pub camera: String,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Rule {
    /// A box centred on the projected `obs/robot0_eef_pos` (the whole image when it is behind
    /// the camera).
    Eef,
    /// A box centred in the image.
    Centre,
    /// The whole image.
    Whole,
}

impl From<Rule> for FixedRule {
    fn from(r: Rule) -> FixedRule {
        match r {
            Rule::Eef => FixedRule::Eef,
            Rule::Centre => FixedRule::Centre,
            Rule::Whole => FixedRule::Whole,
        }
    }
}

#[derive(Args, Debug)]
pub struct FixedArgs {
    /// Which box: `eef` (on the projected end-effector), `centre` (centred in the image) or
    /// `whole` (the whole image).
    #[arg(long, value_enum)]
    pub rule: Rule,
    /// The dataset (images for the size, `obs/robot0_eef_pos` and the camera's calibration
    /// for `eef`, `obs/oracle_bbox_<camera>` for the default size).
    #[arg(long)]
    pub dataset: PathBuf,
    /// The ROI file to write (a sidecar with the dataset's demo groups; replaced atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// The camera whose images (size), calibration and oracle boxes to use.
    #[arg(long, default_value = "agentview")]
    pub camera: String,
    /// Side of a square box in stored-image pixels [default: the oracle's median width and
    /// median height over the dataset, the box eval-roi reports as the end-effector box of
    /// the oracle's median size]. Not used by `whole`.
    #[arg(long)]
    pub side: Option<f32>,
}

pub fn run(cmd: RoiCommand) -> Result<ExitCode> {
    let out = match cmd {
        RoiCommand::Oracle(a) => oracle(&a)?,
        RoiCommand::Fixed(a) => fixed(&a)?,
        RoiCommand::Stages(a) => return stages(&a),
        RoiCommand::Keyframes(a) => return keyframes(&a),
    };
    eprintln!("roi: -> {}", out.display());
    Ok(ExitCode::SUCCESS)
}

fn open(dataset: &Path) -> Result<Dataset> {
    let ds = Dataset::open(dataset)?;
    if ds.demos().is_empty() {
        bail!("{}: holds no demos", dataset.display());
    }
    Ok(ds)
}

/// The stored image size of `camera`, the same in every demo.
fn frame_size(ds: &Dataset, camera: &str) -> Result<ImageSize> {
    let (h, w) = image_size(ds, 0, camera)?;
    for i in 1..ds.demos().len() {
        if image_size(ds, i, camera)? != (h, w) {
            bail!(
                "{}: {} has {camera} images of another size than {}'s ({w}×{h})",
                ds.path().display(),
                ds.demos()[i].name,
                ds.demos()[0].name
            );
        }
    }
    Ok(ImageSize {
        width: w,
        height: h,
    })
}

fn oracle(a: &OracleArgs) -> Result<PathBuf> {
    let ds = open(&a.dataset)?;
    let size = frame_size(&ds, &a.camera)?;
    let key = format!("obs/oracle_bbox_{}", a.camera);
    let provenance = Provenance::new(Source::Oracle { key: key.clone() }, &a.camera, size, None);
    let mut w = RoiWriter::new(&ds, KeyTarget::Sidecar(a.out.clone()), false, provenance)?;
    for i in 0..ds.demos().len() {
        seeker_data::atomic::check_interrupt()?;
        w.write(i, &RoiDemo::boxes(read_boxes(&ds, i, &key)?))
            .with_context(|| format!("copying {} of {}", key, a.dataset.display()))?;
    }
    Ok(w.commit()?)
}

/// The oracle's median width and height over every frame of the dataset.
fn oracle_median_size(ds: &Dataset, camera: &str) -> Result<(f32, f32)> {
    let key = format!("obs/oracle_bbox_{camera}");
    let mut all: Vec<BoxPx> = Vec::new();
    for i in 0..ds.demos().len() {
        all.extend(read_boxes(ds, i, &key).with_context(|| {
            "the default box size is the oracle's median; give --side PX for a dataset without oracle boxes"
        })?);
    }
    Ok(reference::median_size(&all))
}

fn fixed(a: &FixedArgs) -> Result<PathBuf> {
    let ds = open(&a.dataset)?;
    let size = frame_size(&ds, &a.camera)?;
    let (fw, fh) = (size.width as f32, size.height as f32);
    let rule = FixedRule::from(a.rule);
    let (bw, bh) = match (rule, a.side) {
        (FixedRule::Whole, _) => (fw, fh),
        (_, Some(side)) if side.is_finite() && side > 0.0 => (side, side),
        (_, Some(side)) => bail!("--side {side}: expected a positive number of pixels"),
        (_, None) => oracle_median_size(&ds, &a.camera)?,
    };
    let provenance = Provenance::new(
        Source::Fixed {
            rule,
            width_px: bw.min(fw),
            height_px: bh.min(fh),
        },
        &a.camera,
        size,
        None,
    );
    let mut w = RoiWriter::new(&ds, KeyTarget::Sidecar(a.out.clone()), false, provenance)?;
    for (i, d) in ds.demos().iter().enumerate() {
        seeker_data::atomic::check_interrupt()?;
        let boxes = match rule {
            FixedRule::Whole => vec![reference::whole_frame(fw, fh); d.len],
            FixedRule::Centre => vec![reference::centred(bw, bh, fw, fh); d.len],
            FixedRule::Eef => eef_boxes(&ds, i, &a.camera, size, bw, bh)?,
        };
        w.write(i, &RoiDemo::boxes(boxes))?;
    }
    Ok(w.commit()?)
}

/// A `bw × bh` box on the projected end-effector at every frame of demo `i`.
fn eef_boxes(
    ds: &Dataset,
    i: usize,
    camera: &str,
    size: ImageSize,
    bw: f32,
    bh: f32,
) -> Result<Vec<BoxPx>> {
    let cameras = read_cameras_sized(ds, i, camera, size.width, size.height)?;
    let eef = reference::read_eef_positions(ds, i)?;
    Ok(cameras
        .iter()
        .zip(eef)
        .map(|(c, p)| reference::eef_box(c, p, bw, bh))
        .collect())
}

/// The state rule against the stored labels, over every frame of the dataset.
/// What `seeker roi keyframes` reports for one dataset.
#[derive(serde::Serialize)]
struct KeyframeReport {
    dataset: String,
    rois: String,
    tolerance: usize,
    demos: usize,
    frames: usize,
    /// Per demo, mean.
    heuristic_per_demo: f64,
    stage_changes_per_demo: f64,
    /// The viz rule's peaks (at least max(T/8, 3) frames apart) against the heuristic and
    /// against the stage changes.
    peaks_per_demo: f64,
    peaks_vs_heuristic: Match,
    peaks_vs_stages: Match,
    /// As many of the highest peaks as the heuristic has keyframes in each demo.
    top_k_vs_heuristic: Match,
    top_k_vs_stages: Match,
    /// The heuristic itself against the stage changes.
    heuristic_vs_stages: Match,
    /// The precision a frame drawn at random would have: the share of frames within the
    /// tolerance of a heuristic keyframe, and of a stage change.
    chance_heuristic: f64,
    chance_stages: f64,
}

/// Frames of `0..len` within `tolerance` of some frame of `refs`.
fn covered(refs: &[usize], len: usize, tolerance: usize) -> usize {
    (0..len)
        .filter(|&t| refs.iter().any(|&r| r.abs_diff(t) <= tolerance))
        .count()
}

fn keyframes(a: &KeyframesArgs) -> Result<ExitCode> {
    let ds = open(&a.dataset)?;
    let rois = seeker_data::RoiFile::open(&a.rois)?;
    let rule = KeyframeRule::default();
    let (mut heur_n, mut stage_n, mut peak_n, mut frames) = (0usize, 0usize, 0usize, 0usize);
    let mut m = [Match::default(); 5];
    let (mut cover_h, mut cover_s) = (0usize, 0usize);
    for (i, d) in ds.demos().iter().enumerate() {
        let heur: Vec<usize> = demo_keyframes(&ds, i, &rule)?.iter().map(|k| k.t).collect();
        let stages = DemoStages::read(&ds, i)?.stages;
        let changes: Vec<usize> = (1..stages.len())
            .filter(|&t| stages[t] != stages[t - 1])
            .collect();
        let j = rois
            .demo_index(&d.name)
            .with_context(|| format!("{}: no ROIs for {}", a.rois.display(), d.name))?;
        let score = rois.demo(j)?.keyframe.with_context(|| {
            format!(
                "{}: {} has no roi/keyframe (an ROI file from `seeker extract` has it)",
                a.rois.display(),
                d.name
            )
        })?;
        let found = peaks(&score, 0.0, (score.len() / 8).max(3));
        let top = top_peaks(&score, heur.len(), a.tolerance.max(1));
        m[0].add(match_within(&found, &heur, a.tolerance));
        m[1].add(match_within(&found, &changes, a.tolerance));
        m[2].add(match_within(&top, &heur, a.tolerance));
        m[3].add(match_within(&top, &changes, a.tolerance));
        m[4].add(match_within(&heur, &changes, a.tolerance));
        cover_h += covered(&heur, d.len, a.tolerance);
        cover_s += covered(&changes, d.len, a.tolerance);
        heur_n += heur.len();
        stage_n += changes.len();
        peak_n += found.len();
        frames += d.len;
    }
    let n = ds.demos().len().max(1) as f64;
    let r = KeyframeReport {
        dataset: a.dataset.display().to_string(),
        rois: a.rois.display().to_string(),
        tolerance: a.tolerance,
        demos: ds.demos().len(),
        frames,
        heuristic_per_demo: heur_n as f64 / n,
        stage_changes_per_demo: stage_n as f64 / n,
        peaks_per_demo: peak_n as f64 / n,
        peaks_vs_heuristic: m[0],
        peaks_vs_stages: m[1],
        top_k_vs_heuristic: m[2],
        top_k_vs_stages: m[3],
        heuristic_vs_stages: m[4],
        chance_heuristic: cover_h as f64 / frames.max(1) as f64,
        chance_stages: cover_s as f64 / frames.max(1) as f64,
    };
    if a.json {
        println!("{}", serde_json::to_string_pretty(&r)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!(
        "{}: {} demos, {} frames; per demo {:.1} heuristic keyframes, {:.1} stage changes, {:.1} context peaks (within ±{} frames)",
        r.dataset, r.demos, r.frames, r.heuristic_per_demo, r.stage_changes_per_demo, r.peaks_per_demo, r.tolerance
    );
    println!(
        "a frame at random is within ±{} of a heuristic keyframe {:.0} % of the time, of a stage change {:.0} %",
        r.tolerance,
        100.0 * r.chance_heuristic,
        100.0 * r.chance_stages
    );
    println!("| found | against | precision | recall |");
    println!("| --- | --- | ---: | ---: |");
    for (what, against, m) in [
        (
            "context peaks",
            "heuristic keyframes",
            &r.peaks_vs_heuristic,
        ),
        ("context peaks", "stage changes", &r.peaks_vs_stages),
        (
            "top-k context peaks",
            "heuristic keyframes",
            &r.top_k_vs_heuristic,
        ),
        ("top-k context peaks", "stage changes", &r.top_k_vs_stages),
        (
            "heuristic keyframes",
            "stage changes",
            &r.heuristic_vs_stages,
        ),
    ] {
        println!(
            "| {what} | {against} | {:.2} | {:.2} |",
            m.precision(),
            m.recall()
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn stages(a: &StagesArgs) -> Result<ExitCode> {
    let ds = open(&a.dataset)?;
    let (mut rule, mut labels) = (Vec::new(), Vec::new());
    for i in 0..ds.demos().len() {
        let stored = DemoStages::read(&ds, i)?;
        rule.extend(stage_rule::demo_stages(&ds, i, &stored)?);
        labels.extend(stored.stages);
    }
    let agree = stage_rule::agreement(&rule, &labels);
    if a.json {
        println!("{}", serde_json::to_string_pretty(&agree)?);
    } else {
        println!(
            "{}: {} frames of {} demos; the state rule agrees with the expert's stage on {:.1} % of frames, on what the oracle looks at on {:.1} %",
            a.dataset.display(),
            agree.frames,
            ds.demos().len(),
            100.0 * agree.stage,
            100.0 * agree.oracle
        );
    }
    Ok(ExitCode::SUCCESS)
}
