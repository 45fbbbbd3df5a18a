//! `seeker pointcloud`: the fixed-size point cloud of every frame, for a DP3 policy
//! (`seeker_data::pointcloud`): every camera's depth unprojected into one world-frame cloud,
//! the manual workspace crop, optionally the Seeker filter (the points whose projection into
//! the agentview image lies inside the ROI file's box of that frame), and farthest-point
//! sampling to 1 024 points with DP3's padding. Written as a sidecar (or into the dataset)
//! with the dataset's demo groups: `obs/point_cloud f32 [T, N, 3|6]` and
//! `obs/point_cloud_real u16 [T]`, the real points in each frame (the rest is padding).

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use seeker_data::pointcloud::{self, BoxFilter, Padding, Workspace, DP3_POINTS};
use seeker_data::{Dataset, KeyTarget, KeyWriter, RoiFile, WriteOptions};
use seeker_sim::task::Task;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum PaddingArg {
    /// Zero rows after the real points (DP3).
    Zeros,
    /// The real points repeated cyclically (the authors' visuomotor-stack).
    Repeat,
}

#[derive(Args, Debug)]
pub struct PointcloudArgs {
    /// The dataset, with `obs/<cam>_depth` and calibration (`seeker sim collect --depth`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Cameras to fuse (default: every camera of the first demo that has depth).
    #[arg(long, value_delimiter = ',')]
    pub cameras: Vec<String>,
    /// The Seeker filter: an ROI file whose boxes are of `--filter-camera`'s image
    /// (`seeker extract`, `seeker roi oracle`); without it, the manual crop alone.
    #[arg(long)]
    pub rois: Option<PathBuf>,
    /// The camera the ROI boxes belong to.
    #[arg(long, default_value = "agentview")]
    pub filter_camera: String,
    /// Points per frame.
    #[arg(long, default_value_t = DP3_POINTS)]
    pub points: usize,
    /// Keep RGB (in [0, 1]) beside XYZ.
    #[arg(long)]
    pub colour: bool,
    /// How a frame with fewer points is filled up.
    #[arg(long, value_enum, default_value_t = PaddingArg::Zeros)]
    pub padding: PaddingArg,
    /// The centre of the table top, `x,y,z` in metres (default: the dataset's task's).
    #[arg(long, value_delimiter = ',')]
    pub table_top: Vec<f32>,
    /// Side of the workspace cube above the table (m).
    #[arg(long, default_value_t = 0.6)]
    pub workspace_side: f32,
    /// Height above the table top where the workspace starts (m), cutting the table away.
    #[arg(long, default_value_t = 0.005)]
    pub table_margin: f32,
    /// The file to write: a sidecar with the dataset's demo groups (replaced atomically).
    #[arg(long, conflicts_with = "in_place")]
    pub out: Option<PathBuf>,
    /// Write the keys into the dataset itself (copied, changed and renamed over it).
    #[arg(long)]
    pub in_place: bool,
    /// Replace the keys where they exist.
    #[arg(long)]
    pub overwrite: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// What a run made: frame counts, the points each step left on average, the empty frames.
#[derive(Debug, Default, serde::Serialize)]
pub struct Report {
    pub dataset: String,
    pub cameras: Vec<String>,
    pub filter: String,
    pub frames: usize,
    pub points: usize,
    pub mean_unprojected: f64,
    pub mean_cropped: f64,
    pub mean_filtered: f64,
    /// Frames with fewer real points than asked (padded).
    pub padded_frames: usize,
    /// Frames left with no point after the crop and filter: all padding.
    pub empty_frames: usize,
    /// `demo:frame` of the first empty frames.
    pub empty_examples: Vec<String>,
    pub ms_per_frame: f64,
    pub out: String,
}

pub fn run(args: PointcloudArgs) -> Result<ExitCode> {
    let report = build(&args)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "seeker pointcloud: {} frames of {} ({}), {} points per frame ({})",
            report.frames,
            report.dataset,
            report.cameras.join(" + "),
            report.points,
            report.filter
        );
        println!(
            "  points per frame: {:.0} unprojected, {:.0} in the workspace, {:.0} after the filter",
            report.mean_unprojected, report.mean_cropped, report.mean_filtered
        );
        println!(
            "  {} frames padded, {} empty (all padding){}",
            report.padded_frames,
            report.empty_frames,
            if report.empty_examples.is_empty() {
                String::new()
            } else {
                format!(": {}", report.empty_examples.join(", "))
            }
        );
        println!(
            "  {:.2} ms per frame -> {}",
            report.ms_per_frame, report.out
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn build(args: &PointcloudArgs) -> Result<Report> {
    if args.points == 0 {
        bail!("--points must be at least 1");
    }
    let ds = Dataset::open(&args.dataset)?;
    if ds.demos().is_empty() {
        bail!("{}: no demos", args.dataset.display());
    }
    let cameras = if args.cameras.is_empty() {
        depth_cameras(&ds)?
    } else {
        args.cameras.clone()
    };
    if cameras.is_empty() {
        bail!(
            "{}: data/{}: no obs/<camera>_depth key; collect with `seeker sim collect --depth`",
            args.dataset.display(),
            ds.demos()[0].name
        );
    }
    let table_top = match args.table_top.as_slice() {
        [x, y, z] => [*x, *y, *z],
        [] => {
            let env = ds.env_name().with_context(|| {
                format!(
                    "{}: no env_name attribute to take the table height from; pass --table-top x,y,z",
                    args.dataset.display()
                )
            })?;
            Task::parse(env)
                .with_context(|| format!("{}: pass --table-top x,y,z", args.dataset.display()))?
                .table_top_m()
        }
        other => bail!(
            "--table-top takes x,y,z in metres, got {} values",
            other.len()
        ),
    };
    let workspace = Workspace::cube_above_table(table_top, args.workspace_side, args.table_margin);
    let rois = match &args.rois {
        Some(path) => Some(open_rois(path, &args.filter_camera, &cameras)?),
        None => None,
    };
    let padding = match args.padding {
        PaddingArg::Zeros => Padding::Zeros,
        PaddingArg::Repeat => Padding::Repeat,
    };
    let target = match (&args.out, args.in_place) {
        (Some(out), false) => KeyTarget::Sidecar(out.clone()),
        (None, true) => KeyTarget::InPlace,
        _ => bail!("pass --out FILE (a sidecar) or --in-place"),
    };
    let out_name = match &target {
        KeyTarget::Sidecar(p) => p.display().to_string(),
        KeyTarget::InPlace => args.dataset.display().to_string(),
    };
    let mut writer = KeyWriter::new(&ds, target, args.overwrite, WriteOptions::default())?;
    let channels = if args.colour { 6 } else { 3 };
    let settings = serde_json::json!({
        "cameras": cameras,
        "points": args.points,
        "channels": if args.colour { "xyzrgb" } else { "xyz" },
        "frame": "world",
        "workspace_min_m": workspace.min_m,
        "workspace_max_m": workspace.max_m,
        "padding": padding,
        "filter": args.rois.as_ref().map(|p| p.display().to_string()),
        "filter_camera": args.rois.as_ref().map(|_| args.filter_camera.clone()),
        "filter_source": rois.as_ref().map(|(f, _)| f.provenance().source.kind().to_string()),
    })
    .to_string();

    let total = ds.total_frames() as u64;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template("{msg:>10} [{bar:30}] {pos}/{len} frames {per_sec} eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    let mut report = Report {
        dataset: args.dataset.display().to_string(),
        cameras: cameras.clone(),
        filter: match &args.rois {
            Some(p) => format!(
                "manual crop + Seeker filter on {} boxes of {}",
                args.filter_camera,
                p.display()
            ),
            None => "manual crop".into(),
        },
        points: args.points,
        out: out_name,
        ..Report::default()
    };
    let (mut sum_u, mut sum_c, mut sum_f) = (0u64, 0u64, 0u64);
    let mut compute = std::time::Duration::ZERO;
    for (di, d) in ds.demos().iter().enumerate() {
        seeker_data::atomic::check_interrupt()?;
        bar.set_message(d.name.clone());
        let demo = pointcloud::read_demo(&ds, di, &cameras, args.colour)?;
        let boxes = match &rois {
            Some((file, size)) => {
                let j = file.demo_index(&d.name).with_context(|| {
                    format!(
                        "{}: no ROIs for {} of {}",
                        file.path().display(),
                        d.name,
                        ds.path().display()
                    )
                })?;
                let b = file.boxes(j)?;
                if b.len() != d.len {
                    bail!(
                        "{}: data/{}: {} boxes for {} frames",
                        file.path().display(),
                        d.name,
                        b.len(),
                        d.len
                    );
                }
                Some((b, *size))
            }
            None => None,
        };
        let mut points = Vec::with_capacity(d.len * args.points * channels);
        let mut real = Vec::with_capacity(d.len);
        let start = Instant::now();
        for t in 0..d.len {
            let filter = match &boxes {
                Some((b, (w, h))) => {
                    let cam = demo.camera(&args.filter_camera, t).with_context(|| {
                        format!(
                            "data/{}: camera {} has no calibration at frame {t}",
                            d.name, args.filter_camera
                        )
                    })?;
                    Some(
                        BoxFilter::new(cam, b[t], *w, *h)
                            .with_context(|| format!("data/{}: frame {t}", d.name))?,
                    )
                }
                None => None,
            };
            let f = pointcloud::frame_cloud(
                &demo.views(t),
                &workspace,
                filter.as_ref(),
                args.points,
                args.colour,
                padding,
            )?;
            sum_u += f.unprojected as u64;
            sum_c += f.cropped as u64;
            sum_f += f.filtered as u64;
            if f.sample.real < args.points {
                report.padded_frames += 1;
            }
            if f.is_empty() {
                report.empty_frames += 1;
                if report.empty_examples.len() < 10 {
                    report.empty_examples.push(format!("{}:{t}", d.name));
                }
            }
            real.push(f.sample.real.min(u16::MAX as usize) as u16);
            points.extend_from_slice(&f.sample.points);
            bar.inc(1);
        }
        compute += start.elapsed();
        writer.write(
            di,
            "obs/point_cloud",
            &[d.len, args.points, channels],
            &points,
        )?;
        writer.write(di, "obs/point_cloud_real", &[d.len], &real)?;
        writer.string_attr(di, "point_cloud", &settings)?;
        report.frames += d.len;
    }
    bar.finish_and_clear();
    writer.commit()?;
    let n = report.frames.max(1) as f64;
    report.mean_unprojected = sum_u as f64 / n;
    report.mean_cropped = sum_c as f64 / n;
    report.mean_filtered = sum_f as f64 / n;
    report.ms_per_frame = compute.as_secs_f64() * 1e3 / n;
    Ok(report)
}

/// Every camera of the first demo with an `obs/<cam>_depth` key, sorted.
fn depth_cameras(ds: &Dataset) -> Result<Vec<String>> {
    let mut cams: Vec<String> = ds
        .arrays(0)?
        .iter()
        .filter_map(|a| {
            let key = a.key();
            let key = key.rsplit_once("/obs/").map_or(key, |(_, k)| k);
            let key = key.strip_prefix("obs/").unwrap_or(key);
            key.strip_suffix("_depth").map(str::to_string)
        })
        .collect();
    cams.sort();
    Ok(cams)
}

/// The ROI file of the Seeker filter and its image size; refuses boxes of another camera.
fn open_rois(
    path: &std::path::Path,
    camera: &str,
    cameras: &[String],
) -> Result<(RoiFile, (usize, usize))> {
    let file = RoiFile::open(path)?;
    let p = file.provenance();
    if let Some(cam) = &p.camera {
        if cam != camera {
            bail!(
                "{}: its boxes are of camera {cam}, not the filter's camera {camera} (--filter-camera)",
                path.display()
            );
        }
    }
    if !cameras.iter().any(|c| c == camera) {
        bail!(
            "the Seeker filter projects into {camera}, which is not among the fused cameras ({}); add it to --cameras",
            cameras.join(", ")
        );
    }
    let size = p.image_size.with_context(|| {
        format!(
            "{}: no image size in its provenance: the boxes cannot be placed in the depth image",
            path.display()
        )
    })?;
    Ok((file, (size.width, size.height)))
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// A dataset with depth and calibration (`seeker sim collect --depth`).
    #[arg(long)]
    pub dataset: PathBuf,
    /// The Seeker filter's ROI file (boxes of agentview); without it, the crop alone is timed.
    #[arg(long)]
    pub rois: Option<PathBuf>,
    /// Frames timed (the first ones of the first demos).
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
    /// Points per frame.
    #[arg(long, default_value_t = DP3_POINTS)]
    pub points: usize,
    /// Python with h5py and numpy for the reference (default: $SEEKER_PYTHON, else
    /// .venv/bin/python, else python3).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Skip the numpy reference.
    #[arg(long)]
    pub no_reference: bool,
    /// Print the figures as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `seeker bench pointcloud`: one frame's unprojection (every camera with depth), workspace
/// crop, optional Seeker filter and farthest-point sampling, from depth already in memory,
/// beside the same steps in numpy (vectorised unprojection and crop, the usual numpy FPS loop)
/// on the same frames in the same run.
pub fn bench(args: BenchArgs) -> Result<ExitCode> {
    let ds = Dataset::open(&args.dataset)?;
    let cameras = depth_cameras(&ds)?;
    if cameras.is_empty() {
        bail!(
            "{}: no obs/<camera>_depth key; collect with `seeker sim collect --depth`",
            args.dataset.display()
        );
    }
    let env = ds.env_name().context("the dataset has no env_name")?;
    let table = Task::parse(env)?.table_top_m();
    let workspace = Workspace::cube_above_table(table, 0.6, 0.005);
    let rois = match &args.rois {
        Some(p) => Some(open_rois(p, "agentview", &cameras)?),
        None => None,
    };
    // (demo, frame) of the timed frames, with each demo's depth read once.
    let mut demos = Vec::new();
    let mut frames = Vec::new();
    for (di, d) in ds.demos().iter().enumerate() {
        if frames.len() >= args.frames {
            break;
        }
        demos.push(pointcloud::read_demo(&ds, di, &cameras, false)?);
        let boxes = match &rois {
            Some((file, _)) => {
                let j = file.demo_index(&d.name).with_context(|| {
                    format!("{}: no ROIs for {}", file.path().display(), d.name)
                })?;
                file.boxes(j)?
            }
            None => Vec::new(),
        };
        for t in 0..d.len.min(args.frames - frames.len()) {
            frames.push((di, demos.len() - 1, t, boxes.get(t).copied()));
        }
    }
    let mut ms = Vec::with_capacity(frames.len());
    let mut counts = Vec::with_capacity(frames.len());
    let mut filter_boxes = Vec::with_capacity(frames.len());
    for &(_, k, t, b) in &frames {
        let demo = &demos[k];
        let filter = match (b, &rois) {
            (Some(b), Some((_, (w, h)))) => {
                let cam = demo
                    .camera("agentview", t)
                    .context("agentview has no calibration")?;
                Some(BoxFilter::new(cam, b, *w, *h)?)
            }
            _ => None,
        };
        filter_boxes.push(filter.map(|f| {
            let b = f.box_px();
            [b.x_min, b.y_min, b.x_max, b.y_max]
        }));
        let views = demo.views(t);
        let start = Instant::now();
        let f = pointcloud::frame_cloud(
            &views,
            &workspace,
            filter.as_ref(),
            args.points,
            false,
            Padding::Zeros,
        )?;
        ms.push(start.elapsed().as_secs_f64() * 1e3);
        counts.push((f.cropped, f.filtered));
    }
    let stats = |v: &[f64]| {
        let mut s = v.to_vec();
        s.sort_by(f64::total_cmp);
        (
            s.iter().sum::<f64>() / s.len().max(1) as f64,
            s.get(s.len() / 2).copied().unwrap_or(f64::NAN),
        )
    };
    let (mean, p50) = stats(&ms);
    let mut out = serde_json::json!({
        "dataset": args.dataset.display().to_string(),
        "cameras": cameras,
        "frames": frames.len(),
        "points": args.points,
        "filter": args.rois.is_some(),
        "mean_cropped": counts.iter().map(|c| c.0 as f64).sum::<f64>() / counts.len().max(1) as f64,
        "mean_filtered": counts.iter().map(|c| c.1 as f64).sum::<f64>() / counts.len().max(1) as f64,
        "seeker_ms_mean": mean,
        "seeker_ms_p50": p50,
    });
    if !args.no_reference {
        let spec = serde_json::json!({
            "file": args.dataset.canonicalize()?.display().to_string(),
            "cameras": cameras,
            "points": args.points,
            "workspace_min": workspace.min_m,
            "workspace_max": workspace.max_m,
            "frames": frames.iter().zip(&filter_boxes).map(|(&(di, _, t, _), b)| {
                serde_json::json!([ds.demos()[di].name, t, b])
            }).collect::<Vec<_>>(),
        });
        let dir = std::env::temp_dir().join(format!("seeker-bench-pc-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let spec_path = dir.join("frames.json");
        std::fs::write(&spec_path, serde_json::to_vec(&spec)?)?;
        let python = args
            .python
            .clone()
            .unwrap_or_else(crate::bench::default_python);
        let script = crate::bench::script_path("scripts/bench/pointcloud_numpy.py")?;
        eprintln!("  numpy reference ({}) …", python.display());
        let r = crate::bench::run_reference("numpy", &python, &script, &spec_path, &[]);
        let _ = std::fs::remove_dir_all(&dir);
        let r = r?;
        let ref_counts: Vec<(usize, usize)> = r["counts"]
            .as_array()
            .map(|a| {
                a.iter()
                    .map(|c| {
                        (
                            c[0].as_u64().unwrap_or(0) as usize,
                            c[1].as_u64().unwrap_or(0) as usize,
                        )
                    })
                    .collect()
            })
            .unwrap_or_default();
        let same = ref_counts
            .iter()
            .zip(&counts)
            .filter(|(a, b)| a == b)
            .count();
        let ref_mean = r["ms_mean"].as_f64().unwrap_or(f64::NAN);
        if let Some(o) = out.as_object_mut() {
            o.insert("numpy_ms_mean".into(), ref_mean.into());
            o.insert("numpy_ms_p50".into(), r["ms_p50"].clone());
            o.insert("ratio_vs_numpy".into(), (mean / ref_mean).into());
            o.insert("numpy".into(), r["numpy"].clone());
            o.insert("frames_with_equal_counts".into(), same.into());
        }
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "seeker bench pointcloud: {} frames of {} ({}), {} points, {}",
            out["frames"],
            out["dataset"].as_str().unwrap_or(""),
            out["cameras"].as_array().map(|a| a.len()).unwrap_or(0),
            args.points,
            if args.rois.is_some() {
                "crop + Seeker filter"
            } else {
                "crop only"
            }
        );
        println!(
            "  points per frame: {:.0} in the workspace, {:.0} after the filter",
            out["mean_cropped"].as_f64().unwrap_or(f64::NAN),
            out["mean_filtered"].as_f64().unwrap_or(f64::NAN)
        );
        println!("  seeker: {mean:.3} ms/frame mean, {p50:.3} p50");
        if let Some(r) = out["numpy_ms_mean"].as_f64() {
            println!(
                "  numpy {}: {r:.3} ms/frame mean; ratio {:.3}; crop and filter counts equal in {}/{} frames",
                out["numpy"].as_str().unwrap_or("?"),
                out["ratio_vs_numpy"].as_f64().unwrap_or(f64::NAN),
                out["frames_with_equal_counts"],
                out["frames"]
            );
        }
    }
    Ok(ExitCode::SUCCESS)
}
