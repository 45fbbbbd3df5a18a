//! One typed format for per-frame ROIs, whoever made them: a trained Seeker (`seeker
//! extract`), the simulator's oracle or a fixed rule (`seeker roi`), or the RVT2-Crop
//! keyframe heat-map predictor (`seeker rvt2 extract`). Everything that reads ROIs
//! (`seeker eval-roi`, `seeker viz`) reads them through [`RoiFile`].
//!
//! Layout, per demo `data/demo_<i>` (of a sidecar with the dataset's demo groups, or of the
//! dataset itself):
//!
//! | key | shape | dtype | |
//! | --- | --- | --- | --- |
//! | `roi/box` | `[T, 4]` | float32 | required: x_min, y_min, x_max, y_max in stored-image pixels |
//! | `roi/view` | `[T, 3]` | float32 | top, left, side: the crop of the stored frame the tokens saw |
//! | `roi/mask` | `[T, Np]` | uint8 | 1 = patch kept by top-p |
//! | `roi/fused` | `[T, Np]` | float32 | fused attention map |
//! | `roi/head_maps` | `[T, H, Np]` | float32 | per-head maps |
//! | `roi/head_weights` | `[T, H]` | float32 | head gate weights |
//! | `roi/context` | `[T, D]` | float32 | the readout's context |
//! | `roi/keyframe` | `[T]` | float32 | keyframe score |
//!
//! and the demo attribute `seeker_roi`, a JSON [`Provenance`] (`version` 2). `Np` is the token
//! grid's `rows · cols`, so the maps need `grid` in the provenance. Files from before this
//! format (`seeker extract` up to version 1: no `version`, the checkpoint's fields and the
//! grid at the top level) open as version 1 of source `seeker`, without camera or image size.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::error::{DataError, Result};
use crate::image::BoxPx;
use crate::reference::FixedRule;
use crate::robomimic::{Dataset, DemoInfo};
use crate::writer::{KeyTarget, KeyWriter, WriteOptions};

/// The version this code writes.
pub const VERSION: u32 = 2;
/// The demo attribute holding the [`Provenance`].
pub const ATTR: &str = "seeker_roi";
/// Boxes may pass the image border by this much (float rounding of clipped boxes).
const EDGE_TOLERANCE_PX: f32 = 1e-3;

/// Where the ROIs of a file came from, and the geometry needed to read them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Provenance {
    pub version: u32,
    pub source: Source,
    /// The camera whose frames the boxes are in (`None` only in version-1 files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<String>,
    /// The stored image the boxes are in (`None` only in version-1 files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub image_size: Option<ImageSize>,
    /// How token cells map to input pixels, for files with maps or masks.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub grid: Option<TokenGrid>,
}

/// What made the ROIs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum Source {
    /// A trained Seeker (`seeker extract`).
    Seeker {
        checkpoint: String,
        step: u64,
        backbone: String,
        task: String,
        top_p: f32,
        drop_heads: usize,
    },
    /// The simulator's stage-aware oracle boxes, copied from `key` of the dataset.
    Oracle { key: String },
    /// A box that needs no learning (see [`crate::reference`]).
    Fixed {
        rule: FixedRule,
        width_px: f32,
        height_px: f32,
    },
    /// A keyframe heat-map predictor (`seeker rvt2 extract`): its peak's fixed-size square.
    Heatmap {
        /// `rvt2`.
        model: String,
        checkpoint: String,
        step: u64,
        backbone: String,
        task: String,
        /// The box side is the image's side over this (the authors' `keypoint_box_zoom`).
        zoom: f32,
    },
}

impl Source {
    pub fn kind(&self) -> &'static str {
        match self {
            Source::Seeker { .. } => "seeker",
            Source::Oracle { .. } => "oracle",
            Source::Fixed { .. } => "fixed",
            Source::Heatmap { .. } => "heatmap",
        }
    }
}

/// A stored image's size in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSize {
    pub width: usize,
    pub height: usize,
}

/// The token grid of the maps: cell (r, c) covers input pixels
/// `offset_px + stride_px · (c, r)` onwards, in an `input_px` square input (plain numbers;
/// `seeker_model::roi::CellGeometry` is made from them).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TokenGrid {
    /// `[rows, cols]`.
    pub grid: [usize; 2],
    pub stride_px: f32,
    pub offset_px: f32,
    pub input_px: f32,
}

impl TokenGrid {
    pub fn cells(&self) -> usize {
        self.grid[0] * self.grid[1]
    }
}

/// The attribute `seeker extract` wrote before provenance had a version.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct LegacyV1 {
    checkpoint: String,
    step: u64,
    backbone: String,
    grid: [usize; 2],
    #[serde(default = "legacy_stride")]
    stride_px: f32,
    #[serde(default)]
    offset_px: f32,
    #[serde(default = "legacy_input")]
    input_px: f32,
    top_p: f32,
    drop_heads: usize,
    task: String,
}

fn legacy_stride() -> f32 {
    16.0
}

fn legacy_input() -> f32 {
    224.0
}

impl Provenance {
    /// A current-version record.
    pub fn new(
        source: Source,
        camera: &str,
        image_size: ImageSize,
        grid: Option<TokenGrid>,
    ) -> Self {
        Provenance {
            version: VERSION,
            source,
            camera: Some(camera.to_string()),
            image_size: Some(image_size),
            grid,
        }
    }

    /// Parses the `seeker_roi` attribute: a versioned record, or a version-1 one.
    pub fn parse(text: &str) -> std::result::Result<Provenance, String> {
        let v: serde_json::Value =
            serde_json::from_str(text).map_err(|e| format!("not JSON ({e})"))?;
        if v.get("version").is_none() {
            let l: LegacyV1 = serde_json::from_value(v)
                .map_err(|e| format!("neither a versioned record nor a version-1 one ({e})"))?;
            return Ok(Provenance {
                version: 1,
                source: Source::Seeker {
                    checkpoint: l.checkpoint,
                    step: l.step,
                    backbone: l.backbone,
                    task: l.task,
                    top_p: l.top_p,
                    drop_heads: l.drop_heads,
                },
                camera: None,
                image_size: None,
                grid: Some(TokenGrid {
                    grid: l.grid,
                    stride_px: l.stride_px,
                    offset_px: l.offset_px,
                    input_px: l.input_px,
                }),
            });
        }
        let p: Provenance = serde_json::from_value(v).map_err(|e| e.to_string())?;
        p.check()?;
        Ok(p)
    }

    fn check(&self) -> std::result::Result<(), String> {
        if self.version < 2 || self.version > VERSION {
            return Err(format!(
                "version {} (this seeker reads 1 to {VERSION})",
                self.version
            ));
        }
        if self.camera.is_none() || self.image_size.is_none() {
            return Err(format!(
                "version {} needs `camera` and `image_size`",
                self.version
            ));
        }
        if let Some(g) = &self.grid {
            if g.cells() == 0 || !(g.stride_px > 0.0 && g.input_px > 0.0) {
                return Err(format!("grid {g:?} is empty"));
            }
        }
        Ok(())
    }
}

/// Values per frame of an optional key: `row` is the per-frame shape.
#[derive(Clone, Debug, PartialEq)]
pub struct Rows<T> {
    pub row: Vec<usize>,
    pub values: Vec<T>,
}

impl<T> Rows<T> {
    pub fn new(row: Vec<usize>, values: Vec<T>) -> Self {
        Rows { row, values }
    }

    /// Values of one frame.
    pub fn frame(&self, t: usize) -> &[T] {
        let n: usize = self.row.iter().product();
        self.values.get(t * n..(t + 1) * n).unwrap_or(&[])
    }
}

/// The ROIs of one demo.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RoiDemo {
    /// `roi/box`, one per frame.
    pub boxes: Vec<BoxPx>,
    /// `roi/view`: (top, left, side) per frame.
    pub view: Option<Vec<[f32; 3]>>,
    /// `roi/mask [T, Np]`.
    pub mask: Option<Rows<u8>>,
    /// `roi/fused [T, Np]`.
    pub fused: Option<Rows<f32>>,
    /// `roi/head_maps [T, H, Np]`.
    pub head_maps: Option<Rows<f32>>,
    /// `roi/head_weights [T, H]`.
    pub head_weights: Option<Rows<f32>>,
    /// `roi/context [T, D]`.
    pub context: Option<Rows<f32>>,
    /// `roi/keyframe [T]`.
    pub keyframe: Option<Vec<f32>>,
}

/// Every key of the format, in the order written.
pub const KEYS: [&str; 8] = [
    "roi/box",
    "roi/view",
    "roi/mask",
    "roi/fused",
    "roi/head_maps",
    "roi/head_weights",
    "roi/context",
    "roi/keyframe",
];

/// What is wrong with one key of one demo, before the file and key are put in front.
type Problem = (String, String);

impl RoiDemo {
    /// A demo with boxes only.
    pub fn boxes(boxes: Vec<BoxPx>) -> Self {
        RoiDemo {
            boxes,
            ..RoiDemo::default()
        }
    }

    pub fn frames(&self) -> usize {
        self.boxes.len()
    }

    /// Checks lengths, shapes and boxes against the demo's length and the provenance:
    /// `Err((key, message))`.
    fn check(&self, t: usize, p: &Provenance) -> std::result::Result<(), Problem> {
        let bad = |k: &str, m: String| Err((k.to_string(), m));
        if self.boxes.len() != t {
            return bad(
                "roi/box",
                format!(
                    "expected [{t}, 4] (the demo's length), found [{}, 4]",
                    self.boxes.len()
                ),
            );
        }
        check_boxes(&self.boxes, p.image_size).map_err(|m| ("roi/box".to_string(), m))?;
        let np = p.grid.map(|g| g.cells());
        let rows = |key: &str,
                    r: Option<&Rows<f32>>,
                    expect: &dyn Fn(&[usize]) -> Option<String>| match r {
            None => Ok(()),
            Some(r) => {
                if let Some(m) = expect(&r.row) {
                    return bad(key, m);
                }
                let n: usize = r.row.iter().product();
                if r.values.len() != t * n {
                    return bad(
                        key,
                        format!("{} values do not fill [{t}, {:?}]", r.values.len(), r.row),
                    );
                }
                Ok(())
            }
        };
        let needs_grid = |row: &[usize], what: &str| -> Option<String> {
            match np {
                None => Some(format!(
                    "a {what} needs the token grid in {ATTR}, which has none"
                )),
                Some(np) if row.last() != Some(&np) => Some(format!(
                    "expected [T, {}{np}] (the grid's {} cells), found [T, {row:?}]",
                    if row.len() == 2 { "H, " } else { "" },
                    np
                )),
                _ => None,
            }
        };
        if let Some(m) = &self.mask {
            if let Some(msg) = needs_grid(&m.row, "mask").or_else(|| {
                (m.row.len() != 1).then(|| format!("expected [T, Np], found [T, {:?}]", m.row))
            }) {
                return bad("roi/mask", msg);
            }
            if m.values.len() != t * m.row.iter().product::<usize>() {
                return bad(
                    "roi/mask",
                    format!("{} values for {t} frames", m.values.len()),
                );
            }
        }
        rows("roi/fused", self.fused.as_ref(), &|r| {
            needs_grid(r, "fused map")
                .or_else(|| (r.len() != 1).then(|| format!("expected [T, Np], found [T, {r:?}]")))
        })?;
        rows("roi/head_maps", self.head_maps.as_ref(), &|r| {
            needs_grid(r, "head map").or_else(|| {
                (r.len() != 2).then(|| format!("expected [T, H, Np], found [T, {r:?}]"))
            })
        })?;
        rows("roi/head_weights", self.head_weights.as_ref(), &|r| {
            if r.len() != 1 {
                return Some(format!("expected [T, H], found [T, {r:?}]"));
            }
            match &self.head_maps {
                Some(h) if h.row.first() != r.first() => Some(format!(
                    "{:?} heads, roi/head_maps has {:?}",
                    r.first(),
                    h.row.first()
                )),
                _ => None,
            }
        })?;
        rows("roi/context", self.context.as_ref(), &|r| {
            (r.len() != 1).then(|| format!("expected [T, D], found [T, {r:?}]"))
        })?;
        if let Some(v) = &self.view {
            if v.len() != t {
                return bad(
                    "roi/view",
                    format!("expected [{t}, 3], found [{}, 3]", v.len()),
                );
            }
        }
        if let Some(k) = &self.keyframe {
            if k.len() != t {
                return bad(
                    "roi/keyframe",
                    format!("expected [{t}], found [{}]", k.len()),
                );
            }
        }
        Ok(())
    }
}

/// Boxes must be finite, not inverted, and inside the image when its size is known.
pub fn check_boxes(boxes: &[BoxPx], size: Option<ImageSize>) -> std::result::Result<(), String> {
    for (t, b) in boxes.iter().enumerate() {
        let v = [b.x_min, b.y_min, b.x_max, b.y_max];
        if v.iter().any(|x| !x.is_finite()) {
            return Err(format!("frame {t}: box {v:?} is not finite"));
        }
        if b.x_min > b.x_max || b.y_min > b.y_max {
            return Err(format!("frame {t}: box {v:?} is inverted (min above max)"));
        }
        if let Some(s) = size {
            let (w, h) = (s.width as f32, s.height as f32);
            let e = EDGE_TOLERANCE_PX;
            if b.x_min < -e || b.y_min < -e || b.x_max > w + e || b.y_max > h + e {
                return Err(format!(
                    "frame {t}: box {v:?} is outside the {}×{} image",
                    s.width, s.height
                ));
            }
        }
    }
    Ok(())
}

/// An ROI file opened for reading.
pub struct RoiFile {
    ds: Dataset,
    provenance: Provenance,
}

impl RoiFile {
    /// Opens a sidecar or a dataset with `roi/*` keys; every demo must carry the same
    /// provenance.
    pub fn open(path: impl AsRef<Path>) -> Result<RoiFile> {
        let path = path.as_ref();
        let ds = Dataset::open(path).or_else(|_| Dataset::open_sidecar(path))?;
        let mut provenance: Option<(String, Provenance)> = None;
        let texts = ds.demo_string_attrs(ATTR);
        for (d, text) in ds.demos().iter().zip(texts) {
            let key = format!("data/{}.attrs[{ATTR}]", d.name);
            let text = text.ok_or_else(|| {
                DataError::layout(
                    path,
                    &key,
                    "missing: not an ROI file (made by `seeker extract` or `seeker roi`)",
                )
            })?;
            let p = Provenance::parse(&text).map_err(|m| DataError::layout(path, &key, m))?;
            match &provenance {
                None => provenance = Some((d.name.clone(), p)),
                Some((first, q)) if *q != p => {
                    return Err(DataError::layout(
                        path,
                        &key,
                        format!("differs from {first}'s; one file holds ROIs of one source"),
                    ))
                }
                Some(_) => {}
            }
        }
        let (_, provenance) = provenance
            .ok_or_else(|| DataError::layout(path, "data", "no demos: nothing to read ROIs of"))?;
        Ok(RoiFile { ds, provenance })
    }

    pub fn path(&self) -> &Path {
        self.ds.path()
    }

    pub fn provenance(&self) -> &Provenance {
        &self.provenance
    }

    pub fn demos(&self) -> &[DemoInfo] {
        self.ds.demos()
    }

    /// The index of demo `name`, if the file has it.
    pub fn demo_index(&self, name: &str) -> Option<usize> {
        self.ds.demos().iter().position(|d| d.name == name)
    }

    fn demo_name(&self, demo: usize) -> Result<(&str, usize)> {
        self.ds
            .demos()
            .get(demo)
            .map(|d| (d.name.as_str(), d.len))
            .ok_or_else(|| {
                DataError::Invalid(format!(
                    "{}: demo index {demo} is out of range ({} demos)",
                    self.path().display(),
                    self.ds.demos().len()
                ))
            })
    }

    /// Reads `key` as f32 rows of demo `demo`, checking `[T, ..row]` against `row_rank`.
    fn rows_f32(&self, demo: usize, key: &str, row_rank: usize) -> Result<Option<Rows<f32>>> {
        if !self.ds.has(demo, key) {
            return Ok(None);
        }
        let (name, t) = self.demo_name(demo)?;
        let a = self.ds.array(demo, key)?;
        let shape = a.shape().to_vec();
        if shape.len() != row_rank + 1 || shape[0] != t {
            return Err(DataError::layout(
                self.path(),
                format!("data/{name}/{key}"),
                format!(
                    "expected [{t}{}] ({t} = the demo's length), found {shape:?}",
                    ", _".repeat(row_rank)
                ),
            ));
        }
        let values = a.read_all_f32()?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(DataError::value(
                self.path(),
                format!("data/{name}/{key}"),
                format!("non-finite value at frame {}", i / a.row_len().max(1)),
            ));
        }
        Ok(Some(Rows::new(shape[1..].to_vec(), values)))
    }

    /// The boxes of demo `demo` (`roi/box`), checked.
    pub fn boxes(&self, demo: usize) -> Result<Vec<BoxPx>> {
        let (name, _) = self.demo_name(demo)?;
        let key = format!("data/{name}/roi/box");
        let rows = self.rows_f32_boxes(demo)?.ok_or_else(|| {
            DataError::layout(self.path(), &key, "missing: every ROI file has boxes")
        })?;
        let boxes = to_boxes(&rows.values);
        check_boxes(&boxes, self.provenance.image_size)
            .map_err(|m| DataError::value(self.path(), &key, m))?;
        Ok(boxes)
    }

    fn rows_f32_boxes(&self, demo: usize) -> Result<Option<Rows<f32>>> {
        let r = self.rows_f32(demo, "roi/box", 1)?;
        if let Some(r) = &r {
            if r.row != [4] {
                let (name, t) = self.demo_name(demo)?;
                return Err(DataError::layout(
                    self.path(),
                    format!("data/{name}/roi/box"),
                    format!(
                        "expected [{t}, 4] (x_min, y_min, x_max, y_max), found [{t}, {:?}]",
                        r.row
                    ),
                ));
            }
        }
        Ok(r)
    }

    /// Everything demo `demo` has, checked against its length and the provenance.
    pub fn demo(&self, demo: usize) -> Result<RoiDemo> {
        let (name, t) = self.demo_name(demo)?;
        let name = name.to_string();
        let boxes = self.boxes(demo)?;
        let view = self.rows_f32(demo, "roi/view", 1)?;
        let view = match view {
            Some(r) if r.row != [3] => {
                return Err(DataError::layout(
                    self.path(),
                    format!("data/{name}/roi/view"),
                    format!(
                        "expected [{t}, 3] (top, left, side), found [{t}, {:?}]",
                        r.row
                    ),
                ))
            }
            Some(r) => Some(
                r.values
                    .chunks_exact(3)
                    .map(|v| [v[0], v[1], v[2]])
                    .collect(),
            ),
            None => None,
        };
        let mask = if self.ds.has(demo, "roi/mask") {
            let a = self.ds.array(demo, "roi/mask")?;
            let shape = a.shape().to_vec();
            if shape.len() != 2 || shape[0] != t {
                return Err(DataError::layout(
                    self.path(),
                    format!("data/{name}/roi/mask"),
                    format!("expected [{t}, Np] uint8, found {shape:?}"),
                ));
            }
            Some(Rows::new(shape[1..].to_vec(), a.read_rows::<u8>(0, t)?))
        } else {
            None
        };
        let keyframe = self.rows_f32(demo, "roi/keyframe", 0)?.map(|r| r.values);
        let d = RoiDemo {
            boxes,
            view,
            mask,
            fused: self.rows_f32(demo, "roi/fused", 1)?,
            head_maps: self.rows_f32(demo, "roi/head_maps", 2)?,
            head_weights: self.rows_f32(demo, "roi/head_weights", 1)?,
            context: self.rows_f32(demo, "roi/context", 1)?,
            keyframe,
        };
        d.check(t, &self.provenance)
            .map_err(|(key, m)| DataError::layout(self.path(), format!("data/{name}/{key}"), m))?;
        Ok(d)
    }
}

fn to_boxes(v: &[f32]) -> Vec<BoxPx> {
    v.chunks_exact(4)
        .map(|b| BoxPx::new(b[0], b[1], b[2], b[3]))
        .collect()
}

/// Writes an ROI file for the demos of a dataset: a sidecar or in place (atomic, through
/// [`KeyWriter`]).
pub struct RoiWriter {
    keys: KeyWriter,
    provenance: Provenance,
    attr: String,
    /// Where the file will be (for error messages).
    target: PathBuf,
    demos: Vec<DemoInfo>,
    overwrite: bool,
}

impl RoiWriter {
    /// Starts writing ROIs of `source`'s demos with `provenance` (current version) to
    /// `target`; with `overwrite` false an existing `roi/*` key is an error.
    pub fn new(
        source: &Dataset,
        target: KeyTarget,
        overwrite: bool,
        provenance: Provenance,
    ) -> Result<Self> {
        let path = match &target {
            KeyTarget::Sidecar(p) => p.clone(),
            KeyTarget::InPlace => source.path().to_path_buf(),
        };
        if provenance.version != VERSION {
            return Err(DataError::Invalid(format!(
                "{}: writes version {VERSION} ROI files, was given a version {} record",
                path.display(),
                provenance.version
            )));
        }
        provenance
            .check()
            .map_err(|m| DataError::Invalid(format!("{}: {ATTR}: {m}", path.display())))?;
        let attr = serde_json::to_string(&provenance)
            .map_err(|e| DataError::Invalid(format!("{}: {ATTR}: {e}", path.display())))?;
        Ok(RoiWriter {
            keys: KeyWriter::new(source, target, overwrite, WriteOptions::default())?,
            provenance,
            attr,
            target: path,
            demos: source.demos().to_vec(),
            overwrite,
        })
    }

    /// Writes the ROIs of demo `demo` (index into the source's demos), after checking them.
    pub fn write(&mut self, demo: usize, rois: &RoiDemo) -> Result<()> {
        let info = self.demos.get(demo).cloned().ok_or_else(|| {
            DataError::Invalid(format!(
                "{}: demo index {demo} is out of range ({} demos)",
                self.target.display(),
                self.demos.len()
            ))
        })?;
        let (t, name) = (info.len, info.name);
        rois.check(t, &self.provenance)
            .map_err(|(key, m)| DataError::layout(&self.target, format!("data/{name}/{key}"), m))?;
        let flat: Vec<f32> = rois
            .boxes
            .iter()
            .flat_map(|b| [b.x_min, b.y_min, b.x_max, b.y_max])
            .collect();
        let k = &mut self.keys;
        k.write(demo, "roi/box", &[t, 4], &flat)?;
        let shape = |row: &[usize]| [&[t][..], row].concat();
        let mut written = vec!["roi/box"];
        if let Some(v) = &rois.view {
            k.write(demo, "roi/view", &[t, 3], &v.concat())?;
            written.push("roi/view");
        }
        if let Some(m) = &rois.mask {
            k.write(demo, "roi/mask", &shape(&m.row), &m.values)?;
            written.push("roi/mask");
        }
        for (key, r) in [
            ("roi/fused", &rois.fused),
            ("roi/head_maps", &rois.head_maps),
            ("roi/head_weights", &rois.head_weights),
            ("roi/context", &rois.context),
        ] {
            if let Some(r) = r {
                k.write(demo, key, &shape(&r.row), &r.values)?;
                written.push(key);
            }
        }
        if let Some(v) = &rois.keyframe {
            k.write(demo, "roi/keyframe", &[t], v)?;
            written.push("roi/keyframe");
        }
        // Replacing an earlier file's ROIs in place: keys it had that these do not would
        // otherwise stay and be read as this source's.
        if self.overwrite {
            for key in KEYS.iter().filter(|k| !written.contains(k)) {
                k.remove(demo, key)?;
            }
        }
        k.string_attr(demo, ATTR, &self.attr)
    }

    /// Closes and renames into place; returns the final path.
    pub fn commit(self) -> Result<PathBuf> {
        self.keys.commit()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DatasetWriter;

    fn dataset(dir: &Path, lens: &[usize]) -> PathBuf {
        let path = dir.join("data.hdf5");
        let mut w = DatasetWriter::create(
            &path,
            &serde_json::json!({"env_name": "Lift"}),
            WriteOptions::default(),
        )
        .unwrap();
        for &t in lens {
            let mut d = w.demo().unwrap();
            d.write("actions", &[t, 7], &vec![0.0f64; t * 7]).unwrap();
            d.write("obs/robot0_eef_pos", &[t, 3], &vec![0.0f64; t * 3])
                .unwrap();
            d.finish().unwrap();
        }
        w.finish().unwrap();
        path
    }

    fn grid() -> TokenGrid {
        TokenGrid {
            grid: [2, 3],
            stride_px: 16.0,
            offset_px: 0.0,
            input_px: 48.0,
        }
    }

    fn size() -> ImageSize {
        ImageSize {
            width: 64,
            height: 48,
        }
    }

    fn seeker_source() -> Source {
        Source::Seeker {
            checkpoint: "run/checkpoint-000010".into(),
            step: 10,
            backbone: "efficientnet-lite0".into(),
            task: "lift the cube".into(),
            top_p: 0.5,
            drop_heads: 1,
        }
    }

    fn full_demo(t: usize) -> RoiDemo {
        RoiDemo {
            boxes: (0..t)
                .map(|i| BoxPx::new(i as f32, 0.0, 10.0 + i as f32, 20.0))
                .collect(),
            view: Some(vec![[0.0, 8.0, 48.0]; t]),
            mask: Some(Rows::new(vec![6], vec![1u8; t * 6])),
            fused: Some(Rows::new(vec![6], (0..t * 6).map(|x| x as f32).collect())),
            head_maps: Some(Rows::new(vec![2, 6], vec![0.5; t * 12])),
            head_weights: Some(Rows::new(vec![2], vec![0.5; t * 2])),
            context: Some(Rows::new(vec![4], vec![0.25; t * 4])),
            keyframe: Some(vec![0.1; t]),
        }
    }

    #[test]
    fn a_full_file_and_a_box_only_file_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let ds = Dataset::open(dataset(dir.path(), &[3, 2])).unwrap();
        let out = dir.path().join("rois.hdf5");
        let p = Provenance::new(seeker_source(), "agentview", size(), Some(grid()));
        let mut w = RoiWriter::new(&ds, KeyTarget::Sidecar(out.clone()), false, p.clone()).unwrap();
        w.write(0, &full_demo(3)).unwrap();
        w.write(1, &full_demo(2)).unwrap();
        w.commit().unwrap();
        let f = RoiFile::open(&out).unwrap();
        assert_eq!(f.provenance(), &p);
        assert_eq!(f.demo(0).unwrap(), full_demo(3));
        assert_eq!(f.demo_index("demo_1"), Some(1));
        assert_eq!(
            f.demo(1).unwrap().fused.unwrap().frame(1),
            &[6.0, 7.0, 8.0, 9.0, 10.0, 11.0]
        );

        let out = dir.path().join("oracle.hdf5");
        let p = Provenance::new(
            Source::Oracle {
                key: "obs/oracle_bbox_agentview".into(),
            },
            "agentview",
            size(),
            None,
        );
        let mut w = RoiWriter::new(&ds, KeyTarget::Sidecar(out.clone()), false, p).unwrap();
        w.write(0, &RoiDemo::boxes(vec![BoxPx::full(64, 48); 3]))
            .unwrap();
        w.write(1, &RoiDemo::boxes(vec![BoxPx::new(0.0, 0.0, 0.0, 0.0); 2]))
            .unwrap();
        w.commit().unwrap();
        let d = RoiFile::open(&out).unwrap().demo(1).unwrap();
        assert_eq!(d, RoiDemo::boxes(vec![BoxPx::new(0.0, 0.0, 0.0, 0.0); 2]));
    }

    #[test]
    fn bad_rois_are_refused_before_they_are_written() {
        let dir = tempfile::tempdir().unwrap();
        let ds = Dataset::open(dataset(dir.path(), &[2])).unwrap();
        let out = dir.path().join("rois.hdf5");
        let p = Provenance::new(seeker_source(), "agentview", size(), None);
        let mut w = RoiWriter::new(&ds, KeyTarget::Sidecar(out.clone()), false, p).unwrap();
        let cases = [
            (
                RoiDemo::boxes(vec![BoxPx::new(0.0, 0.0, 70.0, 10.0); 2]),
                "outside the 64×48 image",
            ),
            (
                RoiDemo::boxes(vec![BoxPx::new(f32::NAN, 0.0, 7.0, 10.0); 2]),
                "not finite",
            ),
            (
                RoiDemo::boxes(vec![BoxPx::new(9.0, 0.0, 7.0, 10.0); 2]),
                "inverted",
            ),
            (
                RoiDemo::boxes(vec![BoxPx::full(64, 48); 3]),
                "expected [2, 4]",
            ),
            (full_demo(2), "needs the token grid"),
        ];
        for (demo, want) in cases {
            let err = w.write(0, &demo).unwrap_err().to_string();
            assert!(
                err.contains("rois.hdf5")
                    && err.contains("data/demo_0/roi/")
                    && err.contains(want)
                    && err.lines().count() == 1,
                "{want}: {err}"
            );
        }
        drop(w);
        assert!(!out.exists());
    }

    #[test]
    fn provenance_is_strict_and_version_1_still_reads() {
        let v1 = r#"{"checkpoint":"runs/a/checkpoint-000100","step":100,"backbone":"efficientnet-lite0","grid":[7,7],"stride_px":32.0,"offset_px":0.0,"input_px":224.0,"top_p":0.6,"drop_heads":2,"task":"stack"}"#;
        let p = Provenance::parse(v1).unwrap();
        assert_eq!(p.version, 1);
        assert_eq!(p.source.kind(), "seeker");
        assert_eq!(p.grid.unwrap().grid, [7, 7]);
        assert_eq!(p.camera, None);
        let p2 = Provenance::new(
            Source::Fixed {
                rule: FixedRule::Eef,
                width_px: 30.0,
                height_px: 20.0,
            },
            "agentview",
            size(),
            None,
        );
        let text = serde_json::to_string(&p2).unwrap();
        assert!(
            text.contains(r#""kind":"fixed""#) && text.contains(r#""rule":"eef""#),
            "{text}"
        );
        assert_eq!(Provenance::parse(&text).unwrap(), p2);
        let extra = text.replace(r#""rule":"eef""#, r#""rule":"eef","colour":"red""#);
        assert!(Provenance::parse(&extra).unwrap_err().contains("colour"));
        let extra = text.replace(r#""version":2"#, r#""version":2,"note":1"#);
        assert!(Provenance::parse(&extra).unwrap_err().contains("note"));
        let future = text.replace(r#""version":2"#, r#""version":9"#);
        assert!(Provenance::parse(&future)
            .unwrap_err()
            .contains("version 9"));
        let no_cam = text.replace(r#""camera":"agentview","#, "");
        assert!(Provenance::parse(&no_cam).unwrap_err().contains("camera"));
        assert!(Provenance::parse("{").unwrap_err().contains("not JSON"));
    }
}
