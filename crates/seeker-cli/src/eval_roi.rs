//! `seeker eval-roi --dataset F.hdf5 --rois R.hdf5 [--json] [--compare R2.hdf5]`: learned
//! ROIs against the simulator's oracle boxes, per task and per stage, each figure beside the
//! same figure for reference boxes that need no learning.
//!
//! The "current target object" of a frame is the object being picked while reaching and
//! grasping, and the place target (when the task has one) while carrying, placing and
//! releasing: the object the stage acts on.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::Args;
use seeker_data::image::BoxPx;
use seeker_data::Dataset;
use seeker_model::roi::{CellGeometry, ViewCrop};
use seeker_model::roi_metrics::{self, FrameRoi, RoiScorer, RoiScores};
use seeker_sim::camera::Camera;
use seeker_sim::Stage;
use serde::Serialize;

#[derive(Args, Debug)]
pub struct EvalRoiArgs {
    /// The dataset with the oracle boxes (`obs/oracle_bbox_<camera>`, per-object boxes, stages).
    #[arg(long)]
    pub dataset: PathBuf,
    /// ROIs from `seeker extract` (a sidecar, or the dataset itself when extracted in place).
    #[arg(long)]
    pub rois: PathBuf,
    /// A second ROI file: report the mean box IoU between the two (how the paper compares
    /// training objectives).
    #[arg(long)]
    pub compare: Option<PathBuf>,
    #[arg(long, default_value = "agentview")]
    pub camera: String,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Everything about one frame that the figures need.
struct Frame {
    group: String,
    stage: String,
    roi: BoxPx,
    fused: Vec<f32>,
    view: ViewCrop,
    oracle: BoxPx,
    target: BoxPx,
    eef_px: Option<[f32; 2]>,
    ceiling: f32,
}

/// One row of the report: a task (or all) and a stage (or all).
#[derive(Debug, Serialize)]
pub struct Row {
    pub task: String,
    pub stage: String,
    pub seeker: RoiScores,
    pub whole_frame: RoiScores,
    /// A fixed centred box of the median Seeker area.
    pub centred_box: RoiScores,
    /// A box of the oracle's median size centred on the projected end-effector.
    pub eef_box_oracle_size: RoiScores,
    /// A box of Seeker's median size centred on the projected end-effector.
    pub eef_box_seeker_size: RoiScores,
    /// Mean best IoU a box of whole token cells can reach.
    pub grid_ceiling: f64,
}

#[derive(Debug, Serialize)]
pub struct Report {
    pub dataset: String,
    pub rois: String,
    pub frames: usize,
    pub rows: Vec<Row>,
    /// Mean IoU between the boxes of `--rois` and `--compare`, frame by frame.
    pub compare_iou: Option<f64>,
}

fn read_f32(ds: &Dataset, demo: usize, key: &str) -> Result<Vec<f32>> {
    Ok(ds.array(demo, key)?.read_all_f32()?)
}

fn boxes(v: &[f32]) -> Vec<BoxPx> {
    v.chunks_exact(4)
        .map(|b| BoxPx::new(b[0], b[1], b[2], b[3]))
        .collect()
}

/// The token-cell geometry `seeker extract` records in each demo's `seeker_roi` attribute.
pub fn geometry_of(attr: &str, path: &Path) -> Result<CellGeometry> {
    let v: serde_json::Value = serde_json::from_str(attr)
        .with_context(|| format!("{}: attribute seeker_roi is not JSON", path.display()))?;
    let grid = v["grid"]
        .as_array()
        .and_then(|g| Some((g.first()?.as_u64()? as usize, g.get(1)?.as_u64()? as usize)))
        .with_context(|| format!("{}: seeker_roi has no grid", path.display()))?;
    let num = |k: &str| v[k].as_f64().map(|x| x as f32);
    Ok(CellGeometry {
        grid,
        stride_px: num("stride_px").unwrap_or(16.0),
        offset_px: num("offset_px").unwrap_or(0.0),
        input_px: num("input_px").unwrap_or(224.0),
    })
}

/// Opens an ROI file: a sidecar, or a dataset with `roi/*` keys.
pub fn open_rois(path: &Path) -> Result<Dataset> {
    Dataset::open(path)
        .or_else(|_| Dataset::open_sidecar(path))
        .with_context(|| format!("opening ROI file {}", path.display()))
}

fn load_frames(
    args: &EvalRoiArgs,
    ds: &Dataset,
    rois: &Dataset,
) -> Result<(Vec<Frame>, CellGeometry)> {
    let cam = &args.camera;
    let group = ds.env_name().unwrap_or("dataset").to_string();
    let mut frames = Vec::new();
    let mut geometry = None;
    for (i, d) in ds.demos().iter().enumerate() {
        let j = rois
            .demos()
            .iter()
            .position(|r| r.name == d.name)
            .with_context(|| {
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
        let attr = rois.demo_string_attr(j, "seeker_roi").with_context(|| {
            format!(
                "{}: {} has no seeker_roi attribute (not made by seeker extract)",
                rois.path().display(),
                d.name
            )
        })?;
        let g = geometry_of(&attr, rois.path())?;
        let geometry = *geometry.get_or_insert(g);
        let np = geometry.grid.0 * geometry.grid.1;
        let roi = boxes(&read_f32(rois, j, "roi/box")?);
        let fused = read_f32(rois, j, "roi/fused")?;
        let view = read_f32(rois, j, "roi/view")?;
        let oracle = boxes(&read_f32(ds, i, &format!("obs/oracle_bbox_{cam}"))?);
        let stage = ds.array(i, "obs/stage")?.read_all_f32()?;
        let picked = ds.array(i, "obs/stage_object")?.read_all_f32()?;
        let target = ds.array(i, "obs/stage_target")?.read_all_f32()?;
        let objects: Vec<String> = ds
            .demo_string_attr(i, "objects")
            .with_context(|| {
                format!(
                    "{}: {} has no `objects` attribute",
                    ds.path().display(),
                    d.name
                )
            })?
            .split(',')
            .map(str::to_string)
            .collect();
        let mut object_boxes = Vec::with_capacity(objects.len());
        for o in &objects {
            object_boxes.push(boxes(&read_f32(ds, i, &format!("obs/{cam}_bbox_{o}"))?));
        }
        let eef = read_f32(ds, i, "obs/robot0_eef_pos")?;
        let k = read_f32(ds, i, &format!("obs/{cam}_intrinsics"))?;
        let wfc = read_f32(ds, i, &format!("obs/{cam}_world_from_camera"))?;
        let (h, w) = frame_size(ds, i, cam)?;
        let n = d.len;
        if roi.len() != n || fused.len() != n * np || view.len() != n * 3 || oracle.len() != n {
            bail!(
                "{}: {} has ROI keys of the wrong length",
                rois.path().display(),
                d.name
            );
        }
        for t in 0..n {
            let st = stage.get(t).copied().unwrap_or(0.0) as i64;
            let obj = if st <= 1 {
                picked[t]
            } else if target[t] >= 0.0 {
                target[t]
            } else {
                picked[t]
            };
            let tgt = usize::try_from(obj as i64)
                .ok()
                .and_then(|o| object_boxes.get(o))
                .and_then(|b| b.get(t).copied())
                .unwrap_or(oracle[t]);
            let camera = Camera {
                k: std::array::from_fn(|q| k[t * 9 + q] as f64),
                world_from_camera: std::array::from_fn(|q| wfc[t * 16 + q] as f64),
                width: w,
                height: h,
            };
            let p = [
                eef[3 * t] as f64,
                eef[3 * t + 1] as f64,
                eef[3 * t + 2] as f64,
            ];
            let vc = ViewCrop {
                top: view[3 * t],
                left: view[3 * t + 1],
                side: view[3 * t + 2],
            };
            frames.push(Frame {
                group: group.clone(),
                stage: Stage::ALL
                    .get(st.clamp(0, 4) as usize)
                    .map(|s| s.name().to_string())
                    .unwrap_or_default(),
                roi: roi[t],
                fused: fused[t * np..(t + 1) * np].to_vec(),
                view: vc,
                oracle: oracle[t],
                target: tgt,
                eef_px: camera.project(p).map(|uv| [uv[0] as f32, uv[1] as f32]),
                ceiling: roi_metrics::grid_ceiling(&oracle[t], &geometry, &vc),
            });
        }
    }
    let geometry = geometry.context("no demos")?;
    Ok((frames, geometry))
}

fn frame_size(ds: &Dataset, demo: usize, cam: &str) -> Result<(usize, usize)> {
    let key = format!("obs/{cam}_image");
    let a = ds.array(demo, &key)?;
    match a.shape() {
        [_, h, w, _] => Ok((*h, *w)),
        s => bail!(
            "{}: {key} has shape {s:?}, expected [T, H, W, 3]",
            ds.path().display()
        ),
    }
}

fn score_rows(frames: &[Frame], geometry: &CellGeometry, fw: f32, fh: f32) -> Vec<Row> {
    let mut areas: Vec<f32> = frames.iter().map(|f| f.roi.area() / (fw * fh)).collect();
    let median_area = roi_metrics::median(&mut areas);
    let mut ow: Vec<f32> = frames.iter().map(|f| f.oracle.width()).collect();
    let mut oh: Vec<f32> = frames.iter().map(|f| f.oracle.height()).collect();
    let (ow, oh) = (roi_metrics::median(&mut ow), roi_metrics::median(&mut oh));
    let mut sw: Vec<f32> = frames.iter().map(|f| f.roi.width()).collect();
    let mut sh: Vec<f32> = frames.iter().map(|f| f.roi.height()).collect();
    let (sw, sh) = (roi_metrics::median(&mut sw), roi_metrics::median(&mut sh));
    let centred = roi_metrics::centred_box(median_area, fw, fh);
    let mut keys: Vec<(String, String)> = vec![("all".into(), "all".into())];
    let mut seen = BTreeMap::new();
    for f in frames {
        seen.insert((f.group.clone(), "all".to_string()), ());
        seen.insert((f.group.clone(), f.stage.clone()), ());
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
            let mut ceiling = 0.0f64;
            let mut n = 0usize;
            for f in frames.iter().filter(|f| {
                (task == "all" || f.group == task) && (stage == "all" || f.stage == stage)
            }) {
                n += 1;
                ceiling += f.ceiling as f64;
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
                            fused: learned.then_some((&f.fused[..], geometry, &f.view)),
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
                eef_box_oracle_size: d,
                eef_box_seeker_size: e,
                grid_ceiling: ceiling / n.max(1) as f64,
            }
        })
        .collect()
}

fn compare_iou(a: &Dataset, b: &Dataset) -> Result<f64> {
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (i, d) in a.demos().iter().enumerate() {
        let j = b
            .demos()
            .iter()
            .position(|x| x.name == d.name)
            .with_context(|| format!("{}: has no {}", b.path().display(), d.name))?;
        let x = boxes(&read_f32(a, i, "roi/box")?);
        let y = boxes(&read_f32(b, j, "roi/box")?);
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
    let ds = Dataset::open(&args.dataset)?;
    let rois = open_rois(&args.rois)?;
    let (frames, geometry) = load_frames(args, &ds, &rois)?;
    let (h, w) = frame_size(&ds, 0, &args.camera)?;
    let rows = score_rows(&frames, &geometry, w as f32, h as f32);
    let compare_iou = match &args.compare {
        Some(p) => Some(compare_iou(&rois, &open_rois(p)?)?),
        None => None,
    };
    Ok(Report {
        dataset: args.dataset.display().to_string(),
        rois: args.rois.display().to_string(),
        frames: frames.len(),
        rows,
        compare_iou,
    })
}

fn pct(x: f64) -> String {
    format!("{:5.1}", 100.0 * x)
}

pub fn print_table(r: &Report) {
    println!(
        "ROIs {} vs oracle boxes of {} ({} frames)",
        r.rois, r.dataset, r.frames
    );
    println!(
        "{:<22} {:<8} {:>6} | {:>5} {:>5} {:>5} {:>5} | {:>5} {:>5} | {:>5} {:>5} | {:>5} {:>5} | {:>5}",
        "task", "stage", "frames", "hit%", "IoU", "area%", "peak%", "cIoU", "c-hit", "eIoU", "e-hit", "sIoU", "s-hit", "ceil"
    );
    for row in &r.rows {
        let s = &row.seeker;
        println!(
            "{:<22} {:<8} {:>6} | {} {:>5.3} {} {} | {:>5.3} {} | {:>5.3} {} | {:>5.3} {} | {:>5.3}",
            row.task,
            row.stage,
            s.frames,
            pct(s.hit_rate),
            s.mean_iou,
            pct(s.mean_area),
            s.peak_rate.map(pct).unwrap_or_else(|| "    -".into()),
            row.centred_box.mean_iou,
            pct(row.centred_box.hit_rate),
            row.eef_box_oracle_size.mean_iou,
            pct(row.eef_box_oracle_size.hit_rate),
            row.eef_box_seeker_size.mean_iou,
            pct(row.eef_box_seeker_size.hit_rate),
            row.grid_ceiling
        );
    }
    println!("c: centred box of the median Seeker area; e: end-effector box of the oracle's median size; s: end-effector box of Seeker's median size; ceil: best IoU of whole-cell boxes. Whole frame: in --json.");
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
