//! `seeker eval-roi --dataset F.hdf5 --rois R.hdf5 [--json] [--compare R2.hdf5]`: learned
//! ROIs against the simulator's oracle boxes, per task and per stage, each figure beside the
//! same figure for reference boxes that need no learning.
//!
//! The "current target object" of a frame is the object being picked while reaching and
//! grasping, and the place target (when the task has one) while carrying, placing and
//! releasing: the object the stage acts on.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::Args;
use seeker_data::camera::{image_size, read_cameras_sized};
use seeker_data::image::BoxPx;
use seeker_data::reference;
use seeker_data::roi_file::{check_boxes, ImageSize, TokenGrid};
use seeker_data::stage::{acted_on, read_boxes, read_object_boxes, DemoStages, Stage};
use seeker_data::{Dataset, Provenance, RoiFile};
use seeker_model::roi::{CellGeometry, ViewCrop};
use seeker_model::roi_metrics::{self, FrameRoi, RoiScorer, RoiScores};
use serde::Serialize;

#[derive(Args, Debug)]
pub struct EvalRoiArgs {
    /// The dataset with the oracle boxes (`obs/oracle_bbox_<camera>`, per-object boxes, stages,
    /// `obs/robot0_eef_pos` and the camera's calibration).
    #[arg(long)]
    pub dataset: PathBuf,
    /// An ROI file: from `seeker extract`, `seeker roi oracle` or `seeker roi fixed` (a
    /// sidecar, or the dataset itself when extracted in place). Box-only files are scored on
    /// hit rate, IoU and area; the peak rate and the grid ceiling need a fused map and a
    /// token grid.
    #[arg(long)]
    pub rois: PathBuf,
    /// A second ROI file (any source): report the mean box IoU between the two (how the paper
    /// compares training objectives).
    #[arg(long)]
    pub compare: Option<PathBuf>,
    /// The camera of the oracle boxes [default: the camera the ROI file records; agentview for
    /// version-1 files, which record none].
    #[arg(long)]
    pub camera: Option<String>,
    /// How the dataset names our keys (a TOML of `seeker_data::key_map`: key patterns, object
    /// names, intrinsics in an attribute), for files with a naming of their own.
    #[arg(long)]
    pub keys: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Everything about one frame that the figures need.
struct Frame {
    group: String,
    /// `None` in a file without stage labels.
    stage: Option<Stage>,
    roi: BoxPx,
    /// The fused map and the crop its tokens saw, when the file has them.
    fused: Option<(Vec<f32>, ViewCrop)>,
    oracle: BoxPx,
    target: BoxPx,
    eef_px: Option<[f32; 2]>,
    ceiling: Option<f32>,
}

/// One row of the report: a task (or all) and a stage (or all).
#[derive(Debug, Serialize)]
pub struct Row {
    pub task: String,
    pub stage: String,
    /// The boxes of `--rois` (named `seeker` since the first reports; the source is the
    /// report's `source`).
    pub seeker: RoiScores,
    pub whole_frame: RoiScores,
    /// A fixed centred box of the median area of `--rois`.
    pub centred_box: RoiScores,
    /// A box of the oracle's median size centred on the projected end-effector (absent
    /// without the end-effector position or the camera's calibration).
    pub eef_box_oracle_size: Option<RoiScores>,
    /// A box of the median size of `--rois` centred on the projected end-effector.
    pub eef_box_seeker_size: Option<RoiScores>,
    /// Mean best IoU a box of whole token cells can reach (ROI files with a token grid and
    /// views only).
    pub grid_ceiling: Option<f64>,
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub dataset: String,
    pub rois: String,
    /// What made `--rois`: seeker, oracle, fixed or heatmap.
    pub source: String,
    pub camera: String,
    pub frames: usize,
    /// What `hit_rate` counts: the centre of the box of the object the stage acts on
    /// (`target`), or of the oracle box (`oracle_centre`) in a file without stage labels or
    /// per-object boxes.
    pub hit: String,
    pub rows: Vec<Row>,
    /// Mean IoU between the boxes of `--rois` and `--compare`, frame by frame.
    pub compare_iou: Option<f64>,
    /// The figures the dataset cannot give, each with the key it lacks.
    pub unavailable: Vec<Unavailable>,
}

/// A figure left out, and why.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Unavailable {
    pub figure: String,
    /// The first key (or attribute) of demo 0 that is missing.
    pub missing: String,
}

/// Which figures a dataset supports, from the keys of its first demo; every demo must then
/// have them.
struct Supported {
    stages: bool,
    object_boxes: bool,
    eef: bool,
    unavailable: Vec<Unavailable>,
}

impl Supported {
    fn of(ds: &Dataset, cam: &str) -> Result<Supported> {
        let name = &ds.demos().first().context("holds no demos")?.name;
        let oracle = format!("obs/oracle_bbox_{cam}");
        if !ds.has(0, &oracle) {
            bail!(
                "{}: data/{name}/{oracle}: missing; every figure is against the oracle box (`seeker sim collect` records it; --camera picks another camera)",
                ds.path().display()
            );
        }
        let missing = |keys: &[String]| keys.iter().find(|k| !ds.has(0, k)).cloned();
        let mut unavailable = Vec::new();
        // Named as the file would name it.
        let theirs = |k: &str| ds.key_map().map_or(k.to_string(), |m| m.resolve(k));
        let mut note = |figure: &str, key: String| {
            unavailable.push(Unavailable {
                figure: figure.into(),
                missing: format!("data/{name}/{}", theirs(&key)),
            })
        };
        let stage_keys: Vec<String> = ["obs/stage", "obs/stage_object", "obs/stage_target"]
            .map(String::from)
            .to_vec();
        let objects = ds.demo_string_attr(0, "objects");
        let stages = match (missing(&stage_keys), &objects) {
            (Some(k), _) => {
                note("per-stage rows", k);
                false
            }
            (None, None) => {
                note("per-stage rows", ".attrs[objects]".into());
                false
            }
            (None, Some(_)) => true,
        };
        let object_boxes = match (&objects, stages) {
            (Some(o), true) => {
                let keys: Vec<String> = o
                    .split(',')
                    .map(|x| format!("obs/{cam}_bbox_{x}"))
                    .collect();
                match missing(&keys) {
                    Some(k) => {
                        note("hit on the object the stage acts on", k);
                        false
                    }
                    None => true,
                }
            }
            _ => {
                unavailable.push(Unavailable {
                    figure: "hit on the object the stage acts on".into(),
                    missing: unavailable
                        .first()
                        .map(|u| u.missing.clone())
                        .unwrap_or_default(),
                });
                false
            }
        };
        let eef_missing = missing(&[reference::EEF_POS.to_string()])
            .or_else(|| seeker_data::camera::missing_calibration(ds, 0, cam));
        let eef = match eef_missing {
            Some(k) => {
                unavailable.push(Unavailable {
                    figure: "end-effector reference boxes".into(),
                    missing: format!("data/{name}/{}", theirs(&k)),
                });
                false
            }
            None => true,
        };
        Ok(Supported {
            stages,
            object_boxes,
            eef,
            unavailable,
        })
    }
}

/// The model's cell geometry from the plain numbers an ROI file stores.
pub fn cell_geometry(g: &TokenGrid) -> CellGeometry {
    CellGeometry {
        grid: (g.grid[0], g.grid[1]),
        stride_px: g.stride_px,
        offset_px: g.offset_px,
        input_px: g.input_px,
    }
}

/// The camera to score on: `--camera`, which must match the file's, or the file's.
pub fn camera_of(asked: Option<&str>, rois: &RoiFile) -> Result<String> {
    match (asked, rois.provenance().camera.as_deref()) {
        (Some(a), Some(f)) if a != f => bail!(
            "{}: holds ROIs of camera {f}, --camera asks for {a}",
            rois.path().display()
        ),
        (Some(a), _) => Ok(a.to_string()),
        (None, Some(f)) => Ok(f.to_string()),
        (None, None) => Ok("agentview".into()),
    }
}

/// The ROI demo matching dataset demo `i` (same name, same length), and the image size the
/// boxes must fit: the file's own, which must be the dataset's, or the dataset's for
/// version-1 files.
pub fn matching_demo(ds: &Dataset, i: usize, rois: &RoiFile, camera: &str) -> Result<usize> {
    let d = &ds.demos()[i];
    let j = rois.demo_index(&d.name).with_context(|| {
        format!(
            "{}: has no {} of the dataset",
            rois.path().display(),
            d.name
        )
    })?;
    if rois.demos()[j].len != d.len {
        bail!(
            "{}: {} has {} frames, the dataset {} (ROIs of another dataset?)",
            rois.path().display(),
            d.name,
            rois.demos()[j].len,
            d.len
        );
    }
    let (h, w) = image_size(ds, i, camera)?;
    let size = ImageSize {
        width: w,
        height: h,
    };
    match rois.provenance().image_size {
        Some(s) if s != size => bail!(
            "{}: boxes are in {}×{} images, the dataset's {camera} images are {w}×{h}",
            rois.path().display(),
            s.width,
            s.height
        ),
        Some(_) => {}
        None => check_boxes(&rois.boxes(j)?, Some(size)).map_err(|m| {
            anyhow::anyhow!("{}: data/{}/roi/box: {m}", rois.path().display(), d.name)
        })?,
    }
    Ok(j)
}

fn load_frames(ds: &Dataset, rois: &RoiFile, cam: &str, has: &Supported) -> Result<Vec<Frame>> {
    let group = ds.env_name().unwrap_or("dataset").to_string();
    let geometry = rois.provenance().grid.as_ref().map(cell_geometry);
    let mut frames = Vec::new();
    for (i, d) in ds.demos().iter().enumerate() {
        let j = matching_demo(ds, i, rois, cam)?;
        let r = rois.demo(j)?;
        let (h, w) = image_size(ds, i, cam)?;
        let oracle = read_boxes(ds, i, &format!("obs/oracle_bbox_{cam}"))?;
        let stages = if has.stages {
            Some(DemoStages::read(ds, i)?)
        } else {
            None
        };
        let object_boxes = match &stages {
            Some(s) if has.object_boxes => read_object_boxes(ds, i, cam, s)?,
            _ => Vec::new(),
        };
        let (eef, cameras) = if has.eef {
            (
                reference::read_eef_positions(ds, i)?,
                read_cameras_sized(ds, i, cam, w, h)?,
            )
        } else {
            (Vec::new(), Vec::new())
        };
        for t in 0..d.len {
            let stage = stages.as_ref().map(|s| s.stages[t]);
            let tgt = stages
                .as_ref()
                .and_then(|s| acted_on(s.stages[t], s.picked[t], s.target[t]))
                .and_then(|o| object_boxes.get(o)?.get(t).copied())
                .unwrap_or(oracle[t]);
            let view = r.view.as_ref().map(|v| ViewCrop {
                top: v[t][0],
                left: v[t][1],
                side: v[t][2],
            });
            frames.push(Frame {
                group: group.clone(),
                stage,
                roi: r.boxes[t],
                fused: match (&r.fused, view) {
                    (Some(f), Some(v)) => Some((f.frame(t).to_vec(), v)),
                    _ => None,
                },
                oracle: oracle[t],
                target: tgt,
                eef_px: match (eef.get(t), cameras.get(t)) {
                    (Some(p), Some(c)) => c.project(*p).map(|uv| [uv[0] as f32, uv[1] as f32]),
                    _ => None,
                },
                ceiling: match (&geometry, view) {
                    (Some(g), Some(v)) => Some(roi_metrics::grid_ceiling(&oracle[t], g, &v)),
                    _ => None,
                },
            });
        }
    }
    if frames.is_empty() {
        bail!("{}: holds no frames", ds.path().display());
    }
    Ok(frames)
}

fn score_rows(
    frames: &[Frame],
    geometry: Option<&CellGeometry>,
    fw: f32,
    fh: f32,
    eef: bool,
) -> Vec<Row> {
    let mut areas: Vec<f32> = frames.iter().map(|f| f.roi.area() / (fw * fh)).collect();
    let median_area = roi_metrics::median(&mut areas);
    let oracle: Vec<BoxPx> = frames.iter().map(|f| f.oracle).collect();
    let (ow, oh) = roi_metrics::median_size(&oracle);
    let boxes: Vec<BoxPx> = frames.iter().map(|f| f.roi).collect();
    let (sw, sh) = roi_metrics::median_size(&boxes);
    let centred = roi_metrics::centred_box(median_area, fw, fh);
    let mut keys: Vec<(String, String)> = vec![("all".into(), "all".into())];
    let mut seen = BTreeMap::new();
    for f in frames {
        seen.insert((f.group.clone(), "all".to_string()), ());
        if let Some(stage) = f.stage {
            seen.insert((f.group.clone(), stage.name().to_string()), ());
        }
    }
    let order = |s: &str| {
        Stage::ALL
            .iter()
            .position(|x| x.name() == s)
            .unwrap_or(usize::MAX)
    };
    let mut extra: Vec<(String, String)> = seen.into_keys().collect();
    extra.sort_by(|a, b| a.0.cmp(&b.0).then(order(&a.1).cmp(&order(&b.1))));
    keys.extend(extra);
    keys.into_iter()
        .map(|(task, stage)| {
            let mut s = [(); 5].map(|_| RoiScorer::default());
            let (mut ceiling, mut with_grid) = (0.0f64, 0usize);
            for f in frames.iter().filter(|f| {
                (task == "all" || f.group == task)
                    && (stage == "all" || f.stage.is_some_and(|s| s.name() == stage))
            }) {
                if let Some(c) = f.ceiling {
                    ceiling += c as f64;
                    with_grid += 1;
                }
                let at = |w: f32, h: f32| match f.eef_px {
                    Some([x, y]) => roi_metrics::box_at(x, y, w, h, fw, fh),
                    None => roi_metrics::whole_frame(fw, fh),
                };
                let refs = [
                    (f.roi, true),
                    (roi_metrics::whole_frame(fw, fh), false),
                    (centred, false),
                    (at(ow, oh), false),
                    (at(sw, sh), false),
                ];
                for (k, (b, learned)) in refs.into_iter().enumerate() {
                    s[k].add(
                        &FrameRoi {
                            roi: b,
                            fused: match (learned, &f.fused, geometry) {
                                (true, Some((map, view)), Some(g)) => Some((&map[..], g, view)),
                                _ => None,
                            },
                            oracle: f.oracle,
                            target: f.target,
                        },
                        fw,
                        fh,
                    );
                }
            }
            let [a, b, c, d, e] = s.map(|x| x.scores());
            Row {
                task,
                stage,
                seeker: a,
                whole_frame: b,
                centred_box: c,
                eef_box_oracle_size: eef.then_some(d),
                eef_box_seeker_size: eef.then_some(e),
                grid_ceiling: (with_grid > 0).then(|| ceiling / with_grid as f64),
            }
        })
        .collect()
}

/// Mean box IoU between two ROI files over the demos of `a`.
fn compare_iou(a: &RoiFile, b: &RoiFile) -> Result<f64> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (i, d) in a.demos().iter().enumerate() {
        let j = b
            .demo_index(&d.name)
            .with_context(|| format!("{}: has no {}", b.path().display(), d.name))?;
        let x = a.boxes(i)?;
        let y = b.boxes(j)?;
        if x.len() != y.len() {
            bail!(
                "{}: {} has {} frames, the other file {}",
                b.path().display(),
                d.name,
                y.len(),
                x.len()
            );
        }
        for (p, q) in x.iter().zip(&y) {
            sum += p.iou(q) as f64;
            n += 1;
        }
    }
    Ok(sum / n.max(1) as f64)
}

pub fn evaluate(args: &EvalRoiArgs) -> Result<Report> {
    let mut ds = Dataset::open(&args.dataset)?;
    if let Some(p) = &args.keys {
        ds = ds.with_key_map(seeker_data::key_map::KeyMap::load(p)?);
    }
    let rois = RoiFile::open(&args.rois)?;
    let cam = camera_of(args.camera.as_deref(), &rois)?;
    let has = Supported::of(&ds, &cam).with_context(|| format!("{}", args.dataset.display()))?;
    let frames = load_frames(&ds, &rois, &cam, &has)?;
    let (h, w) = image_size(&ds, 0, &cam)?;
    let geometry = rois.provenance().grid.as_ref().map(cell_geometry);
    let rows = score_rows(&frames, geometry.as_ref(), w as f32, h as f32, has.eef);
    let compare_iou = match &args.compare {
        Some(p) => Some(compare_iou(&rois, &RoiFile::open(p)?)?),
        None => None,
    };
    Ok(Report {
        dataset: args.dataset.display().to_string(),
        rois: args.rois.display().to_string(),
        source: source_name(rois.provenance()),
        camera: cam,
        frames: frames.len(),
        hit: if has.object_boxes {
            "target"
        } else {
            "oracle_centre"
        }
        .into(),
        rows,
        compare_iou,
        unavailable: has.unavailable,
    })
}

fn source_name(p: &Provenance) -> String {
    p.source.kind().to_string()
}

fn pct(x: f64) -> String {
    format!("{:5.1}", 100.0 * x)
}

pub fn print_table(r: &Report) {
    println!(
        "ROIs {} ({}) vs {} oracle boxes of {} ({} frames)",
        r.rois, r.source, r.camera, r.dataset, r.frames
    );
    println!(
        "{:<22} {:<8} {:>6} | {:>5} {:>5} {:>5} {:>5} | {:>5} {:>5} | {:>5} {:>5} | {:>5} {:>5} | {:>5}",
        "task", "stage", "frames", "hit%", "IoU", "area%", "peak%", "cIoU", "c-hit", "eIoU", "e-hit", "sIoU", "s-hit", "ceil"
    );
    let missing = RoiScores {
        frames: 0,
        hit_rate: f64::NAN,
        mean_iou: f64::NAN,
        mean_area: f64::NAN,
        peak_rate: None,
    };
    for row in &r.rows {
        let s = &row.seeker;
        let eo = row.eef_box_oracle_size.as_ref().unwrap_or(&missing);
        let es = row.eef_box_seeker_size.as_ref().unwrap_or(&missing);
        println!(
            "{:<22} {:<8} {:>6} | {} {:>5.3} {} {} | {:>5.3} {} | {:>5.3} {} | {:>5.3} {} | {}",
            row.task,
            row.stage,
            s.frames,
            pct(s.hit_rate),
            s.mean_iou,
            pct(s.mean_area),
            s.peak_rate.map(pct).unwrap_or_else(|| "    -".into()),
            row.centred_box.mean_iou,
            pct(row.centred_box.hit_rate),
            eo.mean_iou,
            pct(eo.hit_rate),
            es.mean_iou,
            pct(es.hit_rate),
            row.grid_ceiling
                .map(|c| format!("{c:5.3}"))
                .unwrap_or_else(|| "    -".into())
        );
    }
    println!("c: centred box of the ROIs' median area; e: end-effector box of the oracle's median size; s: end-effector box of the ROIs' median size; ceil: best IoU of whole-cell boxes; -: needs a fused map or a token grid, which the file has not. Whole frame: in --json.");
    if r.hit == "oracle_centre" {
        println!("hit%: the oracle box's centre inside the ROI (no per-object boxes with stages to name the object acted on)");
    }
    for u in &r.unavailable {
        println!("not computed: {} (missing {})", u.figure, u.missing);
    }
    if let Some(c) = r.compare_iou {
        println!("box IoU with the compared ROI file: {c:.3}");
    }
}

pub fn run(args: EvalRoiArgs) -> Result<ExitCode> {
    let report = evaluate(&args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_table(&report);
    }
    Ok(ExitCode::SUCCESS)
}
