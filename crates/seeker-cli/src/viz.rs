//! `seeker viz --dataset F.hdf5 --rois R.hdf5 --demo N --out DIR`: pictures of one demo's ROIs.
//!
//! - `strip.png`: evenly spaced frames (and the keyframes), each with the fused map as a heat
//!   overlay, the patches outside the top-p mask dimmed, the ROI box in yellow and the oracle
//!   box in cyan; under each, the per-head maps (thin white frame: a head kept at extraction).
//! - `rois.gif`: every frame with the same overlay, 10 frames/s.
//! - `heads.svg`: head weights and the keyframe score over time, stages shaded.
//! - `index.html`: all of it on one page (plus the `seeker eval-roi --json` table when given);
//! - with `--rerun OUT.rrd`, the same demo as a rerun recording (`recording`).

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::Args;
use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbaImage};
use seeker_data::image::{BoxPx, Image};
use seeker_data::roi_file::{Rows, Source};
use seeker_data::stage::{read_boxes, DemoStages, Stage};
use seeker_data::{Dataset, RoiFile};
use seeker_model::keyframes;
use seeker_model::roi::{CellGeometry, ViewCrop};

use crate::eval_roi::{camera_of, cell_geometry, matching_demo};

#[derive(Args, Debug)]
pub struct VizArgs {
    /// The dataset whose frames (and oracle boxes, and stages, when it has them) to draw.
    #[arg(long)]
    pub dataset: PathBuf,
    /// An ROI file of any source (`seeker extract`, `seeker roi`); what it lacks (maps, heads,
    /// keyframe scores) is left out of the pictures.
    #[arg(long)]
    pub rois: PathBuf,
    /// Demo index (position in the file, 0-based) or name (`demo_3`).
    #[arg(long, default_value = "0")]
    pub demo: String,
    /// Folder for the pictures and the page (created).
    #[arg(long)]
    pub out: PathBuf,
    /// The camera whose frames to draw [default: the camera the ROI file records; agentview
    /// for version-1 files].
    #[arg(long)]
    pub camera: Option<String>,
    /// Frames in the strip.
    #[arg(long, default_value_t = 8)]
    pub frames: usize,
    /// A `seeker eval-roi --json` report to show as a table on the page.
    #[arg(long)]
    pub eval_json: Option<PathBuf>,
    /// Page title.
    #[arg(long, default_value = "Seeker ROIs")]
    pub title: String,
    /// Also write the demo as a rerun recording (open with `rerun FILE.rrd`): frames, ROI and
    /// oracle boxes, the attention map and mask, per-head maps and weights, keyframe score and
    /// stage on a `frame` timeline.
    #[arg(long)]
    pub rerun: Option<PathBuf>,
}

/// The token maps of a demo, when its ROI file has them.
pub(crate) struct Maps {
    pub(crate) geometry: CellGeometry,
    pub(crate) views: Vec<ViewCrop>,
    pub(crate) fused: Rows<f32>,
    pub(crate) mask: Option<Rows<u8>>,
}

/// Per-head maps and weights, when the file has both.
pub(crate) struct Heads {
    pub(crate) count: usize,
    pub(crate) maps: Rows<f32>,
    pub(crate) weights: Rows<f32>,
    drop_heads: usize,
}

/// One demo's frames with everything its ROI file and dataset say about them.
pub(crate) struct DemoView {
    name: String,
    /// The camera the frames come from.
    pub(crate) camera: String,
    /// What made the ROIs (the provenance's source kind).
    source: &'static str,
    pub(crate) frames: Vec<Image<u8>>,
    pub(crate) boxes: Vec<BoxPx>,
    pub(crate) oracle: Option<Vec<BoxPx>>,
    pub(crate) maps: Option<Maps>,
    pub(crate) heads: Option<Heads>,
    pub(crate) keyframe: Option<Vec<f32>>,
    pub(crate) stages: Option<Vec<i64>>,
}

fn load(args: &VizArgs) -> Result<DemoView> {
    let ds = Dataset::open(&args.dataset)?;
    let rois = RoiFile::open(&args.rois)?;
    let camera = camera_of(args.camera.as_deref(), &rois)?;
    let i = match args.demo.parse::<usize>() {
        Ok(i) if i < ds.demos().len() => i,
        Ok(i) => bail!(
            "{}: demo {i} out of range ({} demos)",
            args.dataset.display(),
            ds.demos().len()
        ),
        Err(_) => ds
            .demos()
            .iter()
            .position(|d| d.name == args.demo)
            .with_context(|| format!("{}: no demo {}", args.dataset.display(), args.demo))?,
    };
    let name = ds.demos()[i].name.clone();
    let n = ds.demos()[i].len;
    let j = matching_demo(&ds, i, &rois, &camera)?;
    let r = rois.demo(j)?;
    let key = format!("obs/{camera}_image");
    let images = ds.array(i, &key)?;
    let [_, h, w, 3] = images.shape()[..] else {
        bail!(
            "{}: {key} has shape {:?}, expected [T, H, W, 3]",
            args.dataset.display(),
            images.shape()
        );
    };
    let px: Vec<u8> = images.read_rows(0, n)?;
    let frames = px
        .chunks_exact(h * w * 3)
        .map(|c| Image::new(h, w, 3, c.to_vec()))
        .collect::<std::result::Result<Vec<_>, _>>()?;
    let p = rois.provenance();
    let maps = match (p.grid.as_ref(), &r.view, r.fused) {
        (Some(g), Some(views), Some(fused)) => Some(Maps {
            geometry: cell_geometry(g),
            views: views
                .iter()
                .map(|v| ViewCrop {
                    top: v[0],
                    left: v[1],
                    side: v[2],
                })
                .collect(),
            fused,
            mask: r.mask,
        }),
        _ => None,
    };
    let drop_heads = match &p.source {
        Source::Seeker { drop_heads, .. } => *drop_heads,
        _ => 0,
    };
    let heads = match (r.head_maps, r.head_weights, &maps) {
        (Some(hm), Some(hw), Some(_)) => Some(Heads {
            count: hw.row.first().copied().unwrap_or(0),
            maps: hm,
            weights: hw,
            drop_heads,
        }),
        _ => None,
    };
    Ok(DemoView {
        name,
        camera: camera.clone(),
        source: p.source.kind(),
        frames,
        boxes: r.boxes,
        oracle: read_boxes(&ds, i, &format!("obs/oracle_bbox_{camera}")).ok(),
        maps,
        heads: heads.filter(|h| h.count > 0),
        keyframe: r.keyframe,
        stages: DemoStages::read(&ds, i)
            .ok()
            .map(|s| s.stages.iter().map(|x| *x as i64).collect()),
    })
}

/// A blue → yellow → red ramp for `v` in [0, 1].
fn heat(v: f32) -> [f32; 3] {
    let v = v.clamp(0.0, 1.0);
    if v < 0.5 {
        let k = v * 2.0;
        [k * 255.0, k * 220.0, 255.0 * (1.0 - k)]
    } else {
        let k = (v - 0.5) * 2.0;
        [255.0, 220.0 * (1.0 - k), 0.0]
    }
}

/// The cell under frame pixel (x, y), if the pixel is inside the view.
pub(crate) fn cell_at(g: &CellGeometry, view: &ViewCrop, x: f32, y: f32) -> Option<usize> {
    let s = g.input_px / view.side;
    let (ix, iy) = ((x - view.left) * s, (y - view.top) * s);
    if ix < 0.0 || iy < 0.0 || ix >= g.input_px || iy >= g.input_px {
        return None;
    }
    let c = (((ix - g.offset_px) / g.stride_px).floor().max(0.0) as usize).min(g.grid.1 - 1);
    let r = (((iy - g.offset_px) / g.stride_px).floor().max(0.0) as usize).min(g.grid.0 - 1);
    Some(r * g.grid.1 + c)
}

fn put(img: &mut Image<u8>, x: i64, y: i64, rgb: [u8; 3]) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    if x >= 0 && y >= 0 && x < w && y < h {
        let i = ((y * w + x) * 3) as usize;
        img.data_mut()[i..i + 3].copy_from_slice(&rgb);
    }
}

fn draw_box(img: &mut Image<u8>, b: &BoxPx, rgb: [u8; 3], thick: i64) {
    let (x0, y0) = (b.x_min.round() as i64, b.y_min.round() as i64);
    let (x1, y1) = (b.x_max.round() as i64 - 1, b.y_max.round() as i64 - 1);
    for k in 0..thick {
        for x in x0..=x1 {
            put(img, x, y0 + k, rgb);
            put(img, x, y1 - k, rgb);
        }
        for y in y0..=y1 {
            put(img, x0 + k, y, rgb);
            put(img, x1 - k, y, rgb);
        }
    }
}

/// Frame t with heat overlay and dimmed outside the mask (when the file has maps), ROI box
/// (yellow) and oracle (cyan).
fn overlay(d: &DemoView, t: usize) -> Image<u8> {
    let mut img = d.frames[t].clone();
    if let Some(m) = &d.maps {
        let fused = m.fused.frame(t);
        let mask = m.mask.as_ref().map(|k| k.frame(t));
        let peak = fused.iter().cloned().fold(f32::MIN_POSITIVE, f32::max);
        let (w, h) = (img.width(), img.height());
        for y in 0..h {
            for x in 0..w {
                let i = (y * w + x) * 3;
                let cell = cell_at(&m.geometry, &m.views[t], x as f32 + 0.5, y as f32 + 0.5);
                let (v, dim) = match cell {
                    Some(c) => (
                        fused.get(c).copied().unwrap_or(0.0) / peak,
                        match mask {
                            Some(k) if k.get(c).copied().unwrap_or(0) == 0 => 0.45,
                            _ => 1.0,
                        },
                    ),
                    None => (0.0, 0.45),
                };
                let a = 0.6 * v.powi(2);
                let hc = heat(v);
                for (ch, h) in hc.iter().enumerate() {
                    let v = img.data()[i + ch] as f32 * dim;
                    img.data_mut()[i + ch] =
                        (v * (1.0 - a) + h * a).round().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
    if let Some(o) = d.oracle.as_ref().and_then(|o| o.get(t)) {
        draw_box(&mut img, o, [0, 230, 255], 1);
    }
    draw_box(&mut img, &d.boxes[t], [255, 230, 0], 2);
    img
}

/// Head `k`'s map at frame t as a `side × side` tile (nearest cell), white frame if kept.
fn head_tile(d: &DemoView, hd: &Heads, t: usize, k: usize, side: usize) -> Image<u8> {
    let Some(m) = &d.maps else {
        return d.frames[t].clone();
    };
    let (gh, gw) = m.geometry.grid;
    let np = gh * gw;
    let all = hd.maps.frame(t);
    let map = all.get(k * np..(k + 1) * np).unwrap_or(&[]);
    let peak = map.iter().cloned().fold(f32::MIN_POSITIVE, f32::max);
    let mut img = Image::filled(side, side, 3, 0u8).unwrap_or_else(|_| d.frames[t].clone());
    for y in 0..side {
        for x in 0..side {
            let c = (y * gh / side) * gw + x * gw / side;
            let hc = heat(map.get(c).copied().unwrap_or(0.0) / peak);
            let i = (y * side + x) * 3;
            for (ch, h) in hc.iter().enumerate() {
                img.data_mut()[i + ch] = *h as u8;
            }
        }
    }
    let w = hd.weights.frame(t);
    let mut order: Vec<usize> = (0..w.len()).collect();
    order.sort_by(|&a, &b| w[a].total_cmp(&w[b]).then(b.cmp(&a)));
    if !order[..hd.drop_heads.min(order.len())].contains(&k) {
        draw_box(
            &mut img,
            &BoxPx::new(0.0, 0.0, side as f32, side as f32),
            [255, 255, 255],
            1,
        );
    }
    img
}

fn blit(dst: &mut Image<u8>, src: &Image<u8>, x0: usize, y0: usize) {
    let dw = dst.width();
    for y in 0..src.height() {
        for x in 0..src.width() {
            if x0 + x >= dw || y0 + y >= dst.height() {
                continue;
            }
            let s = (y * src.width() + x) * 3;
            let o = ((y0 + y) * dw + x0 + x) * 3;
            let px = [src.data()[s], src.data()[s + 1], src.data()[s + 2]];
            dst.data_mut()[o..o + 3].copy_from_slice(&px);
        }
    }
}

/// `count` frames evenly spaced from the first to the last.
fn strip_frames(d: &DemoView, count: usize) -> Vec<usize> {
    let last = d.frames.len().saturating_sub(1);
    let mut t: Vec<usize> = match count {
        0 | 1 => vec![0],
        _ => (0..count).map(|k| k * last / (count - 1)).collect(),
    };
    t.dedup();
    t
}

fn write_strip(d: &DemoView, ts: &[usize], path: &Path) -> Result<()> {
    let (h, w) = (d.frames[0].height(), d.frames[0].width());
    let per_row = 3usize;
    let tile = w / per_row;
    let heads = d.heads.as_ref().map_or(0, |hd| hd.count);
    let rows = heads.div_ceil(per_row);
    let col_h = h + rows * tile + 4;
    let mut out = Image::filled(col_h, ts.len() * (w + 4), 3, 24u8)?;
    for (k, &t) in ts.iter().enumerate() {
        let x0 = k * (w + 4);
        blit(&mut out, &overlay(d, t), x0, 0);
        for head in 0..heads {
            let Some(hd) = &d.heads else { break };
            let tl = head_tile(d, hd, t, head, tile);
            blit(
                &mut out,
                &tl,
                x0 + (head % per_row) * tile,
                h + 4 + (head / per_row) * tile,
            );
        }
    }
    out.save_png(path)?;
    Ok(())
}

fn write_gif(d: &DemoView, path: &Path) -> Result<()> {
    let temp = seeker_data::atomic::TempPath::new(path)?;
    let file = std::fs::File::create(temp.path())
        .with_context(|| format!("creating {}", path.display()))?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 20);
    enc.set_repeat(Repeat::Infinite)?;
    for t in 0..d.frames.len() {
        let img = overlay(d, t);
        let (w, h) = (img.width() as u32, img.height() as u32);
        let mut rgba = RgbaImage::new(w, h);
        for (i, px) in rgba.pixels_mut().enumerate() {
            let s = &img.data()[i * 3..i * 3 + 3];
            *px = image::Rgba([s[0], s[1], s[2], 255]);
        }
        enc.encode_frame(Frame::from_parts(
            rgba,
            0,
            0,
            Delay::from_numer_denom_ms(100, 1),
        ))?;
    }
    drop(enc);
    temp.commit()?;
    Ok(())
}

const COLOURS: [&str; 8] = [
    "#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
];

/// Head weights and the keyframe score over time as an SVG line chart.
fn chart(d: &DemoView) -> String {
    let (w, h, pad) = (720.0f32, 260.0f32, 36.0f32);
    let n = d.frames.len().max(2);
    let x = |t: usize| pad + (w - 2.0 * pad) * t as f32 / (n - 1) as f32;
    let y = |v: f32| h - pad - (h - 2.0 * pad) * v.clamp(0.0, 1.0);
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="11">"#
    );
    let _ = write!(s, r##"<rect width="{w}" height="{h}" fill="#fff"/>"##);
    if let Some(stages) = &d.stages {
        let mut start = 0;
        for t in 1..=stages.len() {
            if t == stages.len() || stages[t] != stages[start] {
                let st = stages[start];
                let fill = if st % 2 == 0 { "#f0f0f0" } else { "#e0e8f4" };
                let name = Stage::ALL
                    .get(st.clamp(0, 4) as usize)
                    .map(|s| s.name())
                    .unwrap_or("");
                let _ = write!(
                    s,
                    r##"<rect x="{:.1}" y="{pad}" width="{:.1}" height="{:.1}" fill="{fill}"/><text x="{:.1}" y="{:.1}" fill="#555">{name}</text>"##,
                    x(start),
                    (x(t.min(stages.len() - 1)) - x(start)).max(1.0),
                    h - 2.0 * pad,
                    x(start) + 2.0,
                    pad - 4.0
                );
                start = t;
            }
        }
    }
    let heads = d.heads.as_ref().map_or(0, |hd| hd.count);
    for k in 0..heads {
        let Some(hd) = &d.heads else { break };
        let pts: Vec<String> = (0..d.frames.len())
            .map(|t| {
                let v = hd.weights.frame(t).get(k).copied().unwrap_or(0.0);
                format!("{:.1},{:.1}", x(t), y(v))
            })
            .collect();
        let _ = write!(
            s,
            r#"<polyline fill="none" stroke="{}" stroke-width="1.5" points="{}"/>"#,
            COLOURS[k % 8],
            pts.join(" ")
        );
        let _ = write!(
            s,
            r#"<text x="{:.1}" y="{:.1}" fill="{}">head {k}</text>"#,
            w - pad + 2.0 - 40.0,
            pad + 12.0 * k as f32 + 10.0,
            COLOURS[k % 8]
        );
    }
    let keyframe = d.keyframe.as_deref().unwrap_or(&[]);
    let kmax = keyframe.iter().cloned().fold(1e-9, f32::max);
    let pts: Vec<String> = keyframe
        .iter()
        .enumerate()
        .map(|(t, v)| format!("{:.1},{:.1}", x(t), y(v / kmax)))
        .collect();
    if !pts.is_empty() {
        let _ = write!(
            s,
            r##"<polyline fill="none" stroke="#000" stroke-dasharray="4 3" stroke-width="1.2" points="{}"/>"##,
            pts.join(" ")
        );
    }
    let _ = write!(
        s,
        r##"<line x1="{pad}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#000"/><line x1="{pad}" y1="{pad}" x2="{pad}" y2="{:.1}" stroke="#000"/>"##,
        h - pad,
        w - pad,
        h - pad,
        h - pad
    );
    let _ = write!(
        s,
        r#"<text x="{pad}" y="{:.1}">frame 0</text><text x="{:.1}" y="{:.1}" text-anchor="end">frame {}</text><text x="4" y="{:.1}">1</text><text x="4" y="{:.1}">0</text>"#,
        h - 20.0,
        w - pad,
        h - 20.0,
        n - 1,
        pad + 4.0,
        h - pad
    );
    let _ = write!(
        s,
        r#"<text x="{:.1}" y="{:.1}">solid: head weights ω_h; dashed: keyframe score (scaled to its max {kmax:.3})</text></svg>"#,
        pad + 60.0,
        h - 20.0
    );
    s
}

fn eval_table(path: &Path) -> Result<String> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not JSON", path.display()))?;
    let rows = v["rows"]
        .as_array()
        .with_context(|| format!("{}: no rows (not an eval-roi report?)", path.display()))?;
    let f = |x: &serde_json::Value| {
        x.as_f64()
            .map(|v| format!("{v:.3}"))
            .unwrap_or_else(|| "-".into())
    };
    let mut s = String::from("<table><tr><th>task</th><th>stage</th><th>frames</th><th>hit</th><th>IoU</th><th>area</th><th>peak</th><th>centred IoU</th><th>eef box IoU</th><th>eef box hit</th><th>grid ceiling</th></tr>");
    for r in rows {
        let sk = &r["seeker"];
        let _ = write!(
            s,
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            r["task"].as_str().unwrap_or(""), r["stage"].as_str().unwrap_or(""), sk["frames"], f(&sk["hit_rate"]), f(&sk["mean_iou"]),
            f(&sk["mean_area"]), f(&sk["peak_rate"]), f(&r["centred_box"]["mean_iou"]), f(&r["eef_box_oracle_size"]["mean_iou"]),
            f(&r["eef_box_oracle_size"]["hit_rate"]), f(&r["grid_ceiling"])
        );
    }
    s.push_str("</table>");
    Ok(s)
}

pub fn run(args: VizArgs) -> Result<ExitCode> {
    let d = load(&args)?;
    if d.frames.is_empty() {
        bail!("{}: demo {} has no frames", args.rois.display(), d.name);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let ts = strip_frames(&d, args.frames);
    let peaks = match &d.keyframe {
        Some(k) => keyframes::peaks(k, 0.0, (d.frames.len() / 8).max(3)),
        None => Vec::new(),
    };
    let mut key: Vec<usize> = peaks.into_iter().take(args.frames).collect();
    key.sort();
    write_strip(&d, &ts, &args.out.join("strip.png"))?;
    if !key.is_empty() {
        write_strip(&d, &key, &args.out.join("keyframes.png"))?;
    }
    write_gif(&d, &args.out.join("rois.gif"))?;
    if let Some(rrd) = &args.rerun {
        let logged = crate::recording::write(&d, &d.camera, rrd)?;
        eprintln!(
            "viz: {} -> {} ({} entities)",
            d.name,
            rrd.display(),
            logged.len()
        );
    }
    // The chart needs head weights or keyframe scores; the stages alone say nothing new.
    let svg = if d.heads.is_some() || d.keyframe.is_some() {
        let svg = chart(&d);
        seeker_data::atomic::write_bytes(&args.out.join("heads.svg"), svg.as_bytes())?;
        svg
    } else {
        String::new()
    };
    let table = match &args.eval_json {
        Some(p) => eval_table(p)?,
        None => String::new(),
    };
    let html = format!(
        r#"<!doctype html><html><head><meta charset="utf-8"><title>{title}</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1400px}}img{{max-width:100%}}table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:2px 6px;text-align:right}}</style></head><body>
<h1>{title}</h1>
<p>{dataset}, {demo} ({n} frames); ROIs ({source}) from {rois}. Yellow: the ROI box; cyan: the stage-aware oracle box{maps}</p>
{table}
<h2>Frames {frames:?}</h2><img src="strip.png">
{keys}
{svg}
<h2>The whole demo</h2><img src="rois.gif">
</body></html>"#,
        title = args.title,
        dataset = args.dataset.display(),
        demo = d.name,
        n = d.frames.len(),
        rois = args.rois.display(),
        source = d.source,
        maps = if d.maps.is_some() {
            "; heat: the fused attention map; dimmed: patches outside the top-p mask. Under each frame: the per-head maps (white frame: the heads kept at extraction)."
        } else {
            "."
        },
        frames = ts,
        keys = if key.is_empty() {
            String::new()
        } else {
            format!("<h2>Keyframes (peaks of the context's cosine distance) {key:?}</h2><img src=\"keyframes.png\">")
        },
    );
    seeker_data::atomic::write_bytes(&args.out.join("index.html"), html.as_bytes())?;
    eprintln!(
        "viz: {} -> {}",
        d.name,
        args.out.join("index.html").display()
    );
    Ok(ExitCode::SUCCESS)
}
