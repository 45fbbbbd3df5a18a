//! LeRobot v3 datasets (`codebase_version` "v3.0", what `lerobot` ≥ 0.4 writes) read as a
//! source beside robomimic files: a folder wherever a verb takes an `.hdf5`.
//!
//! ```text
//! meta/info.json                         fps, features {name: {dtype, shape, names, info}},
//!                                        data_path, video_path (templates), totals, splits
//! meta/tasks.parquet                     task_index + the task string (pandas' index column:
//!                                        `task`, or `__index_level_0__` before lerobot 0.5)
//! meta/episodes/chunk-XXX/file-XXX.parquet
//!                                        one row per episode: episode_index, tasks, length,
//!                                        data/chunk_index, data/file_index,
//!                                        dataset_from_index, dataset_to_index (exclusive),
//!                                        videos/<key>/{chunk_index, file_index,
//!                                        from_timestamp, to_timestamp}, stats/… (ignored)
//! data/chunk-XXX/file-XXX.parquet        one row per frame, many episodes per file: every
//!                                        non-video feature, then timestamp, frame_index,
//!                                        episode_index, index, task_index
//! videos/<key>/chunk-XXX/file-XXX.mp4    many episodes per file, back to back
//! ```
//!
//! A frame's time in its video is `videos/<key>/from_timestamp + timestamp`; the decoded frame
//! nearest to it must lie within [`TOLERANCE_S`] (LeRobot's `tolerance_s`), or the read fails
//! naming the file, the episode and the time. Videos are decoded by `ffmpeg` (Debian's build:
//! AV1 through dav1d, since LeRobot encodes with libsvtav1), a few frames ahead of each read.
//!
//! Episodes appear as demos `demo_<episode_index>`, and features under robomimic's names:
//!
//! | LeRobot feature                | key                          |
//! |--------------------------------|------------------------------|
//! | `action`                       | `actions`                    |
//! | `observation.images.<cam>` (video or image, 3 channels) | `obs/<cam>_image` `uint8 [T, H, W, 3]` |
//! | `observation.image`            | `obs/image_image`            |
//! | `observation.<name>` (numeric) | `obs/<name>` (dots become `_`) |
//! | `next.reward`, `next.done`     | `rewards`, `dones`           |
//! | anything else                  | its name, dots become `/`    |
//!
//! String and language features are not arrays and are left out. A key map
//! (`seeker_data::key_map`, e.g. `"obs/robot0_eef_pos" = "obs/state[0:3]"`) maps the state
//! vector's columns onto the proprioception keys Seeker reads.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};

use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int16Type, Int32Type, Int64Type, Int8Type, UInt16Type, UInt32Type,
    UInt64Type, UInt8Type,
};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use crate::array::{Dtype, StoredArray};
use crate::error::{DataError, Result};
use crate::robomimic::DemoInfo;

/// LeRobot's default `tolerance_s`: how far a decoded frame may be from the time asked for.
pub const TOLERANCE_S: f64 = 1e-4;
/// Frames decoded ahead of a video read, so that sequential readers start ffmpeg rarely.
const READ_AHEAD_FRAMES: usize = 32;
/// …but never more than this many bytes of decoded frames at once.
const READ_AHEAD_BYTES: usize = 64 << 20;
/// The most values one frame of a feature may declare (an 8K RGB frame is 10⁸): a damaged
/// `info.json` must not make a read allocate terabytes.
const MAX_FRAME_ELEMENTS: usize = 1 << 27;
/// The columns every v3 data file has, after the features (`DEFAULT_FEATURES`).
const DEFAULT_FEATURES: [&str; 5] = [
    "timestamp",
    "frame_index",
    "episode_index",
    "index",
    "task_index",
];

/// Whether `path` is a LeRobot dataset folder (a directory with `meta/info.json`).
pub fn is_lerobot(path: &Path) -> bool {
    path.is_dir() && path.join("meta/info.json").is_file()
}

/// One feature of `meta/info.json`.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Feature {
    /// LeRobot's name (`observation.images.front`).
    pub name: String,
    /// `video`, `image`, `string`, or a NumPy dtype name.
    pub dtype: String,
    /// Per-frame shape (`[H, W, C]` for pictures).
    pub shape: Vec<usize>,
    /// The key it has here (see the module docs); `None` for strings.
    pub key: Option<String>,
}

impl Feature {
    fn visual(&self) -> bool {
        self.dtype == "video" || self.dtype == "image"
    }

    /// Our per-frame shape: scalar bookkeeping columns are `[T]`, everything else
    /// `[T, ...shape]`.
    fn frame_shape(&self, len: usize) -> Vec<usize> {
        let scalar = self.shape == [1]
            && (DEFAULT_FEATURES.contains(&self.name.as_str()) || self.name.starts_with("next."));
        let mut s = vec![len];
        if !scalar {
            s.extend(&self.shape);
        }
        s
    }
}

/// Our key for a LeRobot feature (the table in the module docs).
fn key_of(name: &str, dtype: &str, shape: &[usize]) -> Option<String> {
    if matches!(dtype, "string" | "language") {
        return None;
    }
    if dtype == "video" || dtype == "image" {
        let camera = name
            .strip_prefix("observation.images.")
            .or_else(|| name.strip_prefix("observation."))
            .unwrap_or(name)
            .replace(['.', '/'], "_");
        let suffix = if shape.last() == Some(&3) {
            "image"
        } else {
            "video"
        };
        return Some(format!("obs/{camera}_{suffix}"));
    }
    Some(match name {
        "action" => "actions".into(),
        "next.reward" => "rewards".into(),
        "next.done" => "dones".into(),
        _ => match name.strip_prefix("observation.") {
            Some(rest) => format!("obs/{}", rest.replace(['.', '/'], "_")),
            None => name.replace('.', "/"),
        },
    })
}

/// A numeric column of one data file: every row's values, little-endian.
#[derive(Debug)]
struct Column {
    dtype: Dtype,
    row_len: usize,
    bytes: Vec<u8>,
}

impl Column {
    fn rows(&self) -> usize {
        self.bytes.len() / (self.row_len * self.dtype.size()).max(1)
    }

    fn row_bytes(&self, rows: Range<usize>) -> Vec<u8> {
        let w = self.row_len * self.dtype.size();
        self.bytes[rows.start * w..rows.end * w].to_vec()
    }

    fn f64_at(&self, row: usize, k: usize) -> f64 {
        let i = row * self.row_len + k;
        let b = &self.bytes;
        let s = self.dtype.size();
        let at = |n: usize| &b[i * s..i * s + n];
        match self.dtype {
            Dtype::F32 => f32::from_le_bytes(at(4).try_into().unwrap_or([0; 4])) as f64,
            Dtype::F64 => f64::from_le_bytes(at(8).try_into().unwrap_or([0; 8])),
            Dtype::I64 => i64::from_le_bytes(at(8).try_into().unwrap_or([0; 8])) as f64,
            Dtype::I32 => i32::from_le_bytes(at(4).try_into().unwrap_or([0; 4])) as f64,
            Dtype::U8 | Dtype::I8 => b[i] as f64,
            Dtype::U16 => u16::from_le_bytes(at(2).try_into().unwrap_or([0; 2])) as f64,
            Dtype::I16 => i16::from_le_bytes(at(2).try_into().unwrap_or([0; 2])) as f64,
            Dtype::U32 => u32::from_le_bytes(at(4).try_into().unwrap_or([0; 4])) as f64,
            Dtype::U64 => u64::from_le_bytes(at(8).try_into().unwrap_or([0; 8])) as f64,
            Dtype::Other => f64::NAN,
        }
    }
}

/// One `data/chunk-XXX/file-XXX.parquet`: its numeric columns, read once, and its image
/// columns (PNG bytes), read when first asked for.
#[derive(Debug)]
struct DataFile {
    path: PathBuf,
    columns: BTreeMap<String, Column>,
    /// Each episode's runs of rows (one, in a sound file), from one pass over
    /// `episode_index`.
    runs: BTreeMap<i64, Vec<Range<usize>>>,
    images: Mutex<BTreeMap<String, Arc<Vec<Vec<u8>>>>>,
}

/// Where one episode's frames of one camera are.
#[derive(Clone, Debug)]
struct VideoRef {
    file: PathBuf,
    from_timestamp: f64,
}

#[derive(Debug)]
struct Episode {
    index: u64,
    length: usize,
    tasks: Vec<String>,
    file: Arc<DataFile>,
    rows: Range<usize>,
    videos: BTreeMap<String, VideoRef>,
}

/// An open LeRobot v3 folder.
#[derive(Debug)]
pub(crate) struct LeRobot {
    root: PathBuf,
    info: serde_json::Value,
    fps: f64,
    features: Vec<Feature>,
    tasks: Vec<String>,
    episodes: Vec<Episode>,
    ffmpeg: PathBuf,
}

fn bad(path: &Path, key: impl Into<String>, message: impl Into<String>) -> DataError {
    DataError::layout(path, key, message)
}

impl LeRobot {
    /// Opens and checks a v3 folder: the metadata, every episode's rows in its data file
    /// (contiguous, `frame_index` 0‥length, its own `episode_index`), finite actions, and the
    /// video files named by the episodes. Frames are decoded only when read.
    pub(crate) fn open(root: &Path) -> Result<LeRobot> {
        let info_path = root.join("meta/info.json");
        let text = std::fs::read_to_string(&info_path).map_err(|e| DataError::io(&info_path, e))?;
        let info: serde_json::Value = serde_json::from_str(&text)
            .map_err(|e| bad(&info_path, "/", format!("not valid JSON ({e})")))?;
        let version = info
            .get("codebase_version")
            .and_then(|v| v.as_str())
            .ok_or_else(|| bad(&info_path, "codebase_version", "missing: expected \"v3.0\""))?;
        if !version.starts_with("v3.") {
            return Err(bad(
                &info_path,
                "codebase_version",
                format!(
                    "is {version:?}; only LeRobot v3 datasets are read (lerobot's \
                     convert_dataset_v21_to_v30 converts older ones)"
                ),
            ));
        }
        let fps = info
            .get("fps")
            .and_then(|v| v.as_f64())
            .filter(|f| f.is_finite() && *f > 0.0)
            .ok_or_else(|| bad(&info_path, "fps", "missing or not a positive number"))?;
        let features = parse_features(&info_path, &info)?;
        let template = |name: &str| -> Result<String> {
            info.get(name)
                .and_then(|v| v.as_str())
                .map(str::to_string)
                .ok_or_else(|| bad(&info_path, name, "missing: expected a path template string"))
        };
        let data_path = template("data_path")?;
        let videos: Vec<&Feature> = features.iter().filter(|f| f.dtype == "video").collect();
        let video_path = if videos.is_empty() {
            None
        } else {
            Some(template("video_path")?)
        };

        let tasks = read_tasks(root)?;
        let rows = read_episode_rows(root, &videos)?;
        if let Some(total) = info.get("total_episodes").and_then(|v| v.as_u64()) {
            if total as usize != rows.len() {
                return Err(bad(
                    &info_path,
                    "total_episodes",
                    format!("is {total} but meta/episodes lists {} episodes", rows.len()),
                ));
            }
        }

        let numeric: Vec<&Feature> = features
            .iter()
            .filter(|f| f.key.is_some() && !f.visual())
            .collect();
        let mut files: BTreeMap<(i64, i64), Arc<DataFile>> = BTreeMap::new();
        let mut episodes = Vec::with_capacity(rows.len());
        for row in rows {
            let data_file = match files.get(&row.data) {
                Some(f) => f.clone(),
                None => {
                    let rel = fill(&data_path, row.data.0, row.data.1, None);
                    let path = inside(root, &info_path, "data_path", &rel)?;
                    let file = Arc::new(read_data_file(&path, &numeric)?);
                    files.insert(row.data, file.clone());
                    file
                }
            };
            let rows_of = locate(&data_file, &row)?;
            let mut vids = BTreeMap::new();
            for (feature, (chunk, file, from)) in videos.iter().zip(&row.videos) {
                let rel = fill(
                    video_path.as_deref().unwrap_or_default(),
                    *chunk,
                    *file,
                    Some(&feature.name),
                );
                let path = inside(root, &info_path, "video_path", &rel)?;
                if !path.is_file() {
                    return Err(bad(
                        &path,
                        format!("videos/{}", feature.name),
                        format!("missing: episode {} has its frames there", row.episode),
                    ));
                }
                vids.insert(
                    feature.name.clone(),
                    VideoRef {
                        file: path,
                        from_timestamp: *from,
                    },
                );
            }
            episodes.push(Episode {
                index: row.episode as u64,
                length: row.length,
                tasks: row.tasks,
                file: data_file,
                rows: rows_of,
                videos: vids,
            });
        }
        episodes.sort_by_key(|e| e.index);
        let ffmpeg = std::env::var_os("SEEKER_FFMPEG")
            .map(PathBuf::from)
            .unwrap_or_else(|| PathBuf::from("ffmpeg"));
        let ds = LeRobot {
            root: root.to_path_buf(),
            info,
            fps,
            features,
            tasks,
            episodes,
            ffmpeg,
        };
        ds.check_actions()?;
        Ok(ds)
    }

    fn check_actions(&self) -> Result<()> {
        for e in &self.episodes {
            let Some(col) = e.file.columns.get("action") else {
                return Err(bad(
                    &e.file.path,
                    "action",
                    "missing: every LeRobot dataset Seeker reads needs an `action` feature",
                ));
            };
            for r in e.rows.clone() {
                for k in 0..col.row_len {
                    let v = col.f64_at(r, k);
                    if !v.is_finite() {
                        return Err(DataError::value(
                            &e.file.path,
                            "action",
                            format!(
                                "{} at frame {} of episode {} (dimension {k}); actions must be finite",
                                if v.is_nan() { "NaN" } else { "infinite value" },
                                r - e.rows.start,
                                e.index
                            ),
                        ));
                    }
                }
            }
        }
        Ok(())
    }

    pub(crate) fn demos(&self) -> Vec<DemoInfo> {
        self.episodes
            .iter()
            .map(|e| DemoInfo {
                name: format!("demo_{}", e.index),
                number: e.index,
                len: e.length,
            })
            .collect()
    }

    /// robomimic's `env_args` stand-in: `env_name` is the task string when the dataset has
    /// exactly one task, else the folder's name; the rest says where it came from.
    pub(crate) fn env_args(&self) -> serde_json::Value {
        let env_name = match self.tasks.as_slice() {
            [one] => one.clone(),
            _ => self
                .root
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_else(|| "lerobot".into()),
        };
        serde_json::json!({
            "env_name": env_name,
            "type": "lerobot",
            "codebase_version": self.info.get("codebase_version"),
            "robot_type": self.info.get("robot_type"),
            "fps": self.fps,
            "tasks": self.tasks,
        })
    }

    /// `splits` (`{"train": "0:40", "val": "40:50"}`) as filter keys of demo names.
    pub(crate) fn filter_keys(&self) -> Result<BTreeMap<String, Vec<String>>> {
        let mut out = BTreeMap::new();
        let Some(splits) = self.info.get("splits").and_then(|s| s.as_object()) else {
            return Ok(out);
        };
        for (name, range) in splits {
            let parsed = range.as_str().and_then(|r| {
                let (a, b) = r.split_once(':')?;
                Some((a.trim().parse::<u64>().ok()?, b.trim().parse::<u64>().ok()?))
            });
            let Some((a, b)) = parsed else {
                return Err(bad(
                    &self.root.join("meta/info.json"),
                    format!("splits.{name}"),
                    format!("expected \"start:end\" episode indices, found {range}"),
                ));
            };
            let demos = self
                .episodes
                .iter()
                .filter(|e| e.index >= a && e.index < b)
                .map(|e| format!("demo_{}", e.index))
                .collect();
            out.insert(name.clone(), demos);
        }
        Ok(out)
    }

    pub(crate) fn features(&self) -> &[Feature] {
        &self.features
    }

    /// The episode's task strings (`tasks` of its row in meta/episodes).
    pub(crate) fn tasks_of(&self, demo: usize) -> Option<&[String]> {
        self.episodes.get(demo).map(|e| e.tasks.as_slice())
    }

    fn feature_for(&self, key: &str) -> Option<&Feature> {
        self.features.iter().find(|f| f.key.as_deref() == Some(key))
    }

    /// Our keys present in every episode, sorted.
    pub(crate) fn keys(&self) -> Vec<String> {
        let mut keys: Vec<String> = self.features.iter().filter_map(|f| f.key.clone()).collect();
        keys.sort();
        keys
    }

    pub(crate) fn has(&self, demo: usize, key: &str) -> bool {
        demo < self.episodes.len() && self.feature_for(key).is_some()
    }

    /// Demo `demo`'s array for our `key`.
    pub(crate) fn array(&self, demo: usize, key: &str) -> Result<StoredArray> {
        let e = self.episodes.get(demo).ok_or_else(|| {
            DataError::Invalid(format!(
                "{}: demo index {demo} is out of range (the dataset has {} episodes)",
                self.root.display(),
                self.episodes.len()
            ))
        })?;
        let name = format!("data/demo_{}/{key}", e.index);
        let f = self
            .feature_for(key)
            .ok_or_else(|| bad(&self.root, &name, "no such feature"))?;
        let shape = f.frame_shape(e.length);
        match f.dtype.as_str() {
            "video" => {
                let v = e
                    .videos
                    .get(&f.name)
                    .ok_or_else(|| bad(&self.root, &name, "the episode has no video for it"))?;
                let ts = e.file.columns.get("timestamp").ok_or_else(|| {
                    bad(
                        &e.file.path,
                        "timestamp",
                        "missing: video frames are found by it",
                    )
                })?;
                let times: Vec<f64> = e
                    .rows
                    .clone()
                    .map(|r| v.from_timestamp + ts.f64_at(r, 0))
                    .collect();
                let video = Video {
                    ffmpeg: self.ffmpeg.clone(),
                    file: v.file.clone(),
                    feature: f.name.clone(),
                    episode: e.index,
                    height: f.shape[0],
                    width: f.shape[1],
                    channels: f.shape[2],
                    fps: self.fps,
                    times,
                    block: Mutex::new(None),
                };
                Ok(StoredArray::from_rows(
                    &v.file,
                    &name,
                    Dtype::U8,
                    shape,
                    "mp4 video, decoded by ffmpeg",
                    Box::new(move |t0, t1| video.read(t0, t1)),
                ))
            }
            "image" => {
                let file = e.file.clone();
                let feature = f.name.clone();
                let rows = e.rows.clone();
                let (h, w, c) = (f.shape[0], f.shape[1], f.shape[2]);
                Ok(StoredArray::from_rows(
                    &e.file.path,
                    &name,
                    Dtype::U8,
                    shape,
                    "images in parquet",
                    Box::new(move |t0, t1| {
                        let pngs = file.images(&feature)?;
                        let mut out = Vec::with_capacity((t1 - t0) * h * w * c);
                        for r in rows.start + t0..rows.start + t1 {
                            let png = pngs.get(r).ok_or_else(|| {
                                bad(&file.path, &feature, format!("has no image in row {r}"))
                            })?;
                            out.extend(decode_picture(&file.path, &feature, png, h, w, c)?);
                        }
                        Ok(out)
                    }),
                ))
            }
            _ => {
                let col = e.file.columns.get(&f.name).ok_or_else(|| {
                    bad(
                        &e.file.path,
                        &f.name,
                        "missing: info.json lists this feature",
                    )
                })?;
                Ok(StoredArray::from_bytes(
                    &e.file.path,
                    &name,
                    col.dtype,
                    shape,
                    "parquet",
                    Arc::new(col.row_bytes(e.rows.clone())),
                ))
            }
        }
    }
}

impl LeRobot {
    /// Writes a copy of the folder at `out` with one more per-frame feature: `name`,
    /// `float32 [names.len()]`, whose rows for demo `d` are `rows(d)` (`[len * width]`). The
    /// data files get the column (snappy, their HF-datasets metadata updated), `info.json`
    /// and `stats.json` the feature; videos and the rest are hard-linked (or copied). Written
    /// to a temporary folder beside `out` and renamed into place.
    pub(crate) fn copy_with_feature(
        &self,
        out: &Path,
        name: &str,
        names: &[String],
        rows: &dyn Fn(usize) -> Result<Vec<f32>>,
        overwrite: bool,
    ) -> Result<()> {
        if self.features.iter().any(|f| f.name == name) && !overwrite {
            return Err(bad(
                &self.root.join("meta/info.json"),
                format!("features.{name}"),
                "already exists; pass --overwrite to replace it",
            ));
        }
        if out.exists() && !overwrite {
            return Err(bad(
                out,
                "/",
                "already exists; pass --overwrite to replace it",
            ));
        }
        let width = names.len();
        let by_episode: BTreeMap<u64, usize> = self
            .episodes
            .iter()
            .enumerate()
            .map(|(i, e)| (e.index, i))
            .collect();
        let mut values: Vec<Vec<f32>> = Vec::with_capacity(self.episodes.len());
        for (d, e) in self.episodes.iter().enumerate() {
            let v = rows(d)?;
            if v.len() != e.length * width {
                return Err(DataError::Invalid(format!(
                    "{}: episode {}: {} values for the new feature {name}, expected {} x {width}",
                    self.root.display(),
                    e.index,
                    v.len(),
                    e.length
                )));
            }
            if let Some(bad_value) = v.iter().find(|x| !x.is_finite()) {
                return Err(DataError::Invalid(format!(
                    "{}: episode {}: the new feature {name} holds {bad_value}",
                    self.root.display(),
                    e.index
                )));
            }
            values.push(v);
        }
        let parent = out
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let base = out
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "lerobot".into());
        let temp = parent.join(format!(".{base}.partial-{}", std::process::id()));
        if temp.exists() {
            std::fs::remove_dir_all(&temp).map_err(|e| DataError::io(&temp, e))?;
        }
        let result = self.write_copy(&temp, name, names, &values, &by_episode);
        if let Err(e) = result {
            let _ = std::fs::remove_dir_all(&temp);
            return Err(e);
        }
        if out.exists() {
            let old = parent.join(format!(".{base}.old-{}", std::process::id()));
            std::fs::rename(out, &old).map_err(|e| DataError::io(out, e))?;
            std::fs::rename(&temp, out).map_err(|e| DataError::io(out, e))?;
            std::fs::remove_dir_all(&old).map_err(|e| DataError::io(&old, e))?;
        } else {
            std::fs::rename(&temp, out).map_err(|e| DataError::io(out, e))?;
        }
        Ok(())
    }

    fn write_copy(
        &self,
        temp: &Path,
        name: &str,
        names: &[String],
        values: &[Vec<f32>],
        by_episode: &BTreeMap<u64, usize>,
    ) -> Result<()> {
        let width = names.len();
        let mut files = Vec::new();
        let mut stack = vec![self.root.clone()];
        while let Some(d) = stack.pop() {
            for entry in std::fs::read_dir(&d).map_err(|e| DataError::io(&d, e))? {
                let p = entry.map_err(|e| DataError::io(&d, e))?.path();
                if p.is_dir() {
                    stack.push(p);
                } else {
                    files.push(p);
                }
            }
        }
        let data_dir = self.root.join("data");
        for src in files {
            let rel = src.strip_prefix(&self.root).unwrap_or(&src);
            let dst = temp.join(rel);
            if let Some(p) = dst.parent() {
                std::fs::create_dir_all(p).map_err(|e| DataError::io(p, e))?;
            }
            if rel == Path::new("meta/info.json") {
                let mut info = self.info.clone();
                if let Some(f) = info.get_mut("features").and_then(|f| f.as_object_mut()) {
                    f.insert(
                        name.to_string(),
                        serde_json::json!({"dtype": "float32", "shape": [width], "names": names}),
                    );
                }
                write_json(&dst, &info)?;
            } else if rel == Path::new("meta/stats.json") {
                let text = std::fs::read_to_string(&src).map_err(|e| DataError::io(&src, e))?;
                let mut stats: serde_json::Value = serde_json::from_str(&text)
                    .map_err(|e| bad(&src, "/", format!("not valid JSON ({e})")))?;
                if let Some(m) = stats.as_object_mut() {
                    m.insert(name.to_string(), feature_stats(values, width));
                }
                write_json(&dst, &stats)?;
            } else if src.starts_with(&data_dir) && src.extension().is_some_and(|e| e == "parquet")
            {
                self.rewrite_data_file(&src, &dst, name, width, values, by_episode)?;
            } else if std::fs::hard_link(&src, &dst).is_err() {
                std::fs::copy(&src, &dst).map_err(|e| DataError::io(&dst, e))?;
            }
        }
        Ok(())
    }

    fn rewrite_data_file(
        &self,
        src: &Path,
        dst: &Path,
        name: &str,
        width: usize,
        values: &[Vec<f32>],
        by_episode: &BTreeMap<u64, usize>,
    ) -> Result<()> {
        use arrow_array::{FixedSizeListArray, Float32Array};
        use arrow_schema::{Field, Schema};
        let (schema, batches) = read_parquet_with(src, None)?;
        let item = Arc::new(Field::new("item", DataType::Float32, true));
        let mut fields: Vec<Arc<Field>> = schema
            .fields()
            .iter()
            .filter(|f| f.name() != name)
            .cloned()
            .collect();
        // The new feature goes before the bookkeeping columns, as LeRobot orders features.
        let at = fields
            .iter()
            .position(|f| DEFAULT_FEATURES.contains(&f.name().as_str()))
            .unwrap_or(fields.len());
        fields.insert(
            at,
            Arc::new(Field::new(
                name,
                DataType::FixedSizeList(item.clone(), width as i32),
                true,
            )),
        );
        let mut metadata = schema.metadata().clone();
        if let Some(hf) = metadata.get("huggingface") {
            if let Ok(mut v) = serde_json::from_str::<serde_json::Value>(hf) {
                if let Some(f) = v
                    .get_mut("info")
                    .and_then(|i| i.get_mut("features"))
                    .and_then(|f| f.as_object_mut())
                {
                    f.insert(
                        name.to_string(),
                        serde_json::json!({"feature": {"dtype": "float32", "_type": "Value"},
                                           "length": width, "_type": "Sequence"}),
                    );
                }
                metadata.insert("huggingface".into(), v.to_string());
            }
        }
        let out_schema = Arc::new(Schema::new_with_metadata(fields, metadata));
        let temp_file = crate::atomic::TempPath::new(dst)?;
        let file =
            File::create(temp_file.path()).map_err(|e| DataError::io(temp_file.path(), e))?;
        let props = parquet::file::properties::WriterProperties::builder()
            .set_compression(parquet::basic::Compression::SNAPPY)
            .build();
        let write_err = |e: parquet::errors::ParquetError| {
            bad(
                dst,
                name,
                format!("could not write parquet ({})", first_line(&e.to_string())),
            )
        };
        let mut writer =
            parquet::arrow::ArrowWriter::try_new(file, out_schema.clone(), Some(props))
                .map_err(write_err)?;
        for b in &batches {
            let ep = ints(src, "episode_index", column(src, b, "episode_index")?)?;
            let fr = ints(src, "frame_index", column(src, b, "frame_index")?)?;
            let mut flat = Vec::with_capacity(b.num_rows() * width);
            for (e, f) in ep.iter().zip(&fr) {
                let d = by_episode.get(&(*e as u64)).copied().ok_or_else(|| {
                    bad(
                        src,
                        "episode_index",
                        format!("episode {e} is not in meta/episodes"),
                    )
                })?;
                let f = *f as usize;
                let row = values[d].get(f * width..(f + 1) * width).ok_or_else(|| {
                    bad(src, "frame_index", format!("episode {e} has no frame {f}"))
                })?;
                flat.extend_from_slice(row);
            }
            let list = FixedSizeListArray::try_new(
                item.clone(),
                width as i32,
                Arc::new(Float32Array::from(flat)),
                None,
            )
            .map_err(|e| bad(dst, name, e.to_string()))?;
            let mut columns: Vec<ArrayRef> = Vec::new();
            for f in out_schema.fields() {
                if f.name() == name {
                    columns.push(Arc::new(list.clone()));
                } else {
                    columns.push(column(src, b, f.name())?.clone());
                }
            }
            let batch = RecordBatch::try_new(out_schema.clone(), columns)
                .map_err(|e| bad(dst, name, e.to_string()))?;
            writer.write(&batch).map_err(write_err)?;
        }
        writer.close().map_err(write_err)?;
        temp_file.commit()?;
        Ok(())
    }
}

/// min, max, mean, std and count of a new feature, as meta/stats.json holds them.
fn feature_stats(values: &[Vec<f32>], width: usize) -> serde_json::Value {
    let mut min = vec![f64::INFINITY; width];
    let mut max = vec![f64::NEG_INFINITY; width];
    let mut sum = vec![0f64; width];
    let mut sq = vec![0f64; width];
    let mut n = 0usize;
    for v in values {
        for row in v.chunks(width) {
            n += 1;
            for (k, &x) in row.iter().enumerate() {
                let x = x as f64;
                min[k] = min[k].min(x);
                max[k] = max[k].max(x);
                sum[k] += x;
                sq[k] += x * x;
            }
        }
    }
    let nf = n.max(1) as f64;
    let mean: Vec<f64> = sum.iter().map(|s| s / nf).collect();
    let std: Vec<f64> = sq
        .iter()
        .zip(&mean)
        .map(|(q, m)| (q / nf - m * m).max(0.0).sqrt())
        .collect();
    serde_json::json!({"min": min, "max": max, "mean": mean, "std": std, "count": [n]})
}

/// JSON as LeRobot writes it (4-space indent), atomically.
fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let mut buf = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut buf, fmt);
    serde::Serialize::serialize(value, &mut ser)
        .map_err(|e| DataError::Invalid(format!("{}: {e}", path.display())))?;
    let temp = crate::atomic::TempPath::new(path)?;
    std::fs::write(temp.path(), &buf).map_err(|e| DataError::io(temp.path(), e))?;
    temp.commit()?;
    Ok(())
}

impl DataFile {
    /// The PNG (or JPEG) bytes of every row of an `image` feature.
    fn images(&self, feature: &str) -> Result<Arc<Vec<Vec<u8>>>> {
        let mut cache = self
            .images
            .lock()
            .map_err(|_| DataError::Invalid("image cache poisoned".into()))?;
        if let Some(v) = cache.get(feature) {
            return Ok(v.clone());
        }
        let batches = read_parquet(&self.path, &[feature])?;
        let mut out = Vec::new();
        for b in &batches {
            let col = column(&self.path, b, feature)?;
            let s = col.as_struct_opt().ok_or_else(|| {
                bad(
                    &self.path,
                    feature,
                    format!(
                        "expected an image struct {{bytes, path}}, found {}",
                        col.data_type()
                    ),
                )
            })?;
            let bytes = s
                .column_by_name("bytes")
                .and_then(|c| c.as_binary_opt::<i32>().cloned())
                .ok_or_else(|| bad(&self.path, feature, "image struct has no `bytes` binary"))?;
            for i in 0..bytes.len() {
                if bytes.is_null(i) {
                    return Err(bad(
                        &self.path,
                        feature,
                        format!("row {i} holds no image bytes (a path-only image is not read)"),
                    ));
                }
                out.push(bytes.value(i).to_vec());
            }
        }
        let out = Arc::new(out);
        cache.insert(feature.to_string(), out.clone());
        Ok(out)
    }
}

fn decode_picture(
    path: &Path,
    feature: &str,
    bytes: &[u8],
    h: usize,
    w: usize,
    c: usize,
) -> Result<Vec<u8>> {
    let img = image::load_from_memory(bytes)
        .map_err(|e| bad(path, feature, format!("an image does not decode ({e})")))?;
    if img.width() as usize != w || img.height() as usize != h {
        return Err(bad(
            path,
            feature,
            format!(
                "an image is {}x{}, info.json says {w}x{h}",
                img.width(),
                img.height()
            ),
        ));
    }
    Ok(match c {
        1 => img.to_luma8().into_raw(),
        _ => img.to_rgb8().into_raw(),
    })
}

/// One episode's frames of one video feature, decoded by ffmpeg in blocks.
struct Video {
    ffmpeg: PathBuf,
    file: PathBuf,
    feature: String,
    episode: u64,
    height: usize,
    width: usize,
    channels: usize,
    fps: f64,
    /// Each frame's time in the file: `from_timestamp + timestamp`.
    times: Vec<f64>,
    /// The last decoded block: its first frame and its bytes.
    block: Mutex<Option<(usize, Arc<Vec<u8>>)>>,
}

impl Video {
    fn frame_bytes(&self) -> usize {
        self.height * self.width * self.channels
    }

    fn read(&self, t0: usize, t1: usize) -> Result<Vec<u8>> {
        let fb = self.frame_bytes();
        if t0 == t1 {
            return Ok(Vec::new());
        }
        if let Ok(guard) = self.block.lock() {
            if let Some((start, bytes)) = guard.as_ref() {
                let n = bytes.len() / fb.max(1);
                if t0 >= *start && t1 <= start + n {
                    return Ok(bytes[(t0 - start) * fb..(t1 - start) * fb].to_vec());
                }
            }
        }
        let ahead = READ_AHEAD_FRAMES.min((READ_AHEAD_BYTES / fb.max(1)).max(1));
        let end = t1.max((t0 + ahead).min(self.times.len()));
        let bytes = Arc::new(self.decode(t0, end)?);
        let out = bytes[..(t1 - t0) * fb].to_vec();
        if let Ok(mut guard) = self.block.lock() {
            *guard = Some((t0, bytes));
        }
        Ok(out)
    }

    /// Frames `[t0, t1)`: ffmpeg seeks to just before the first one, decodes to just past the
    /// last, reports every frame's exact pts (`showinfo`), and each wanted time takes the
    /// nearest decoded frame, which must lie within [`TOLERANCE_S`].
    fn decode(&self, t0: usize, t1: usize) -> Result<Vec<u8>> {
        let key = format!("videos/{} (episode {})", self.feature, self.episode);
        let want = &self.times[t0..t1];
        let (first, last) = (want[0], want[want.len() - 1]);
        let pix = if self.channels == 1 { "gray" } else { "rgb24" };
        // Half a frame either side, so that a time that is off still finds its neighbours
        // (and the error names the nearest one).
        let half = 0.5 / self.fps;
        let select = format!(
            "select='between(t\\,{:.6}\\,{:.6})',showinfo",
            first - half,
            last + half
        );
        let mut child = Command::new(&self.ffmpeg)
            .args(["-nostdin", "-hide_banner", "-nostats", "-loglevel", "info"])
            .args(["-copyts", "-ss", &format!("{:.6}", (first - 1.0).max(0.0))])
            .arg("-i")
            .arg(&self.file)
            .args(["-an", "-sn", "-vf", &select, "-fps_mode", "passthrough"])
            .args(["-f", "rawvideo", "-pix_fmt", pix, "pipe:1"])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| {
                bad(
                    &self.file,
                    &key,
                    format!(
                        "cannot run {} ({e}); LeRobot videos are decoded by ffmpeg \
                         (Debian: apt install ffmpeg, or set SEEKER_FFMPEG)",
                        self.ffmpeg.display()
                    ),
                )
            })?;
        let mut stderr = child.stderr.take();
        let err_thread = std::thread::spawn(move || {
            let mut s = String::new();
            if let Some(e) = stderr.as_mut() {
                let _ = e.read_to_string(&mut s);
            }
            s
        });
        // The window holds the wanted frames and at most one more either side; a video whose
        // frames are larger than info.json says must not fill memory before that shows.
        let limit = (want.len() + 4) * self.frame_bytes();
        let mut raw = Vec::new();
        if let Some(out) = child.stdout.as_mut() {
            out.take(limit as u64 + 1)
                .read_to_end(&mut raw)
                .map_err(|e| DataError::io(&self.file, e))?;
        }
        if raw.len() > limit {
            let _ = child.kill();
            let _ = child.wait();
            return Err(bad(
                &self.file,
                &key,
                format!(
                    "decodes to more than {} frames of {}x{}x{} (info.json's shape); the video's \
                     size differs",
                    want.len() + 4,
                    self.height,
                    self.width,
                    self.channels
                ),
            ));
        }
        let status = child.wait().map_err(|e| DataError::io(&self.file, e))?;
        let log = err_thread.join().unwrap_or_default();
        if !status.success() {
            let why = log
                .lines()
                .rev()
                .find(|l| !l.trim().is_empty() && !l.contains("Parsed_showinfo"))
                .unwrap_or("no message")
                .trim()
                .to_string();
            return Err(bad(
                &self.file,
                &key,
                format!("ffmpeg could not decode it ({why})"),
            ));
        }
        let pts = frame_times(&log);
        let fb = self.frame_bytes();
        if raw.len() != pts.len() * fb {
            return Err(bad(
                &self.file,
                &key,
                format!(
                    "ffmpeg gave {} bytes for {} frames of {}x{}x{} (info.json's shape); the \
                     video's size differs",
                    raw.len(),
                    pts.len(),
                    self.height,
                    self.width,
                    self.channels
                ),
            ));
        }
        let mut out = Vec::with_capacity(want.len() * fb);
        for &t in want {
            let nearest = pts
                .iter()
                .enumerate()
                .min_by(|a, b| (a.1 - t).abs().total_cmp(&(b.1 - t).abs()));
            match nearest {
                Some((i, p)) if (p - t).abs() <= TOLERANCE_S => {
                    out.extend_from_slice(&raw[i * fb..(i + 1) * fb]);
                }
                Some((_, p)) => {
                    return Err(bad(
                        &self.file,
                        &key,
                        format!(
                            "no frame at {t:.6} s: the nearest is at {p:.6} s, beyond LeRobot's \
                             tolerance of {TOLERANCE_S} s"
                        ),
                    ))
                }
                None => {
                    return Err(bad(
                        &self.file,
                        &key,
                        format!("no frame at {t:.6} s: the video has none near it"),
                    ))
                }
            }
        }
        Ok(out)
    }
}

/// The exact time of every frame `showinfo` reported: its integer `pts` over the filter's
/// time base (`config in time_base: 1/10240`), not the rounded `pts_time`.
fn frame_times(log: &str) -> Vec<f64> {
    let mut base = None;
    let mut out = Vec::new();
    for line in log.lines() {
        if !line.contains("Parsed_showinfo") {
            continue;
        }
        if let Some(rest) = line.split("time_base:").nth(1) {
            let tb = rest.split(',').next().unwrap_or("").trim();
            if let Some((n, d)) = tb.split_once('/') {
                if let (Ok(n), Ok(d)) = (n.trim().parse::<f64>(), d.trim().parse::<f64>()) {
                    if d != 0.0 {
                        base = Some(n / d);
                    }
                }
            }
            continue;
        }
        let Some(rest) = line.split(" pts:").nth(1) else {
            continue;
        };
        let pts = rest
            .split_whitespace()
            .next()
            .and_then(|p| p.parse::<i64>().ok());
        let time_fallback = line
            .split("pts_time:")
            .nth(1)
            .and_then(|r| r.split_whitespace().next())
            .and_then(|t| t.parse::<f64>().ok());
        match (pts, base) {
            (Some(p), Some(b)) => out.push(p as f64 * b),
            _ => out.extend(time_fallback),
        }
    }
    out
}

/// `root/rel`, refused when `rel` (a filled-in template of `info.json`) would leave the folder.
fn inside(root: &Path, info_path: &Path, key: &str, rel: &str) -> Result<PathBuf> {
    let p = Path::new(rel);
    let ok = p.components().all(|c| {
        matches!(
            c,
            std::path::Component::Normal(_) | std::path::Component::CurDir
        )
    });
    if !ok {
        return Err(bad(
            info_path,
            key,
            format!("gives {rel:?}, which is not a path inside the dataset folder"),
        ));
    }
    Ok(root.join(p))
}

/// `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet` with the indices filled in.
fn fill(template: &str, chunk: i64, file: i64, video_key: Option<&str>) -> String {
    let mut s = template.to_string();
    for (name, value) in [("chunk_index", chunk), ("file_index", file)] {
        // `{name}` or `{name:03d}` (any width).
        while let Some(start) = s.find(&format!("{{{name}")) {
            let Some(len) = s[start..].find('}') else {
                break;
            };
            let spec = &s[start + name.len() + 1..start + len];
            let width = spec
                .trim_start_matches(':')
                .trim_end_matches('d')
                .trim_start_matches('0')
                .parse::<usize>()
                .unwrap_or(0);
            let text = format!("{value:0width$}");
            s.replace_range(start..start + len + 1, &text);
        }
    }
    if let Some(k) = video_key {
        s = s.replace("{video_key}", k);
    }
    s
}

fn parse_features(info_path: &Path, info: &serde_json::Value) -> Result<Vec<Feature>> {
    let map = info
        .get("features")
        .and_then(|f| f.as_object())
        .ok_or_else(|| {
            bad(
                info_path,
                "features",
                "missing: expected an object of features",
            )
        })?;
    let mut out = Vec::new();
    for (name, f) in map {
        let key = format!("features.{name}");
        let dtype = f
            .get("dtype")
            .and_then(|d| d.as_str())
            .ok_or_else(|| {
                bad(
                    info_path,
                    format!("{key}.dtype"),
                    "missing: expected a string",
                )
            })?
            .to_string();
        let shape: Option<Vec<usize>> = f.get("shape").and_then(|s| s.as_array()).and_then(|a| {
            a.iter()
                .map(|v| {
                    v.as_u64()
                        .filter(|&n| n > 0 && n < 1 << 24)
                        .map(|n| n as usize)
                })
                .collect()
        });
        let Some(shape) = shape.filter(|s| !s.is_empty()) else {
            return Err(bad(
                info_path,
                format!("{key}.shape"),
                "missing: expected a list of positive integers",
            ));
        };
        let elements = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
        if elements.is_none_or(|n| n > MAX_FRAME_ELEMENTS) {
            return Err(bad(
                info_path,
                format!("{key}.shape"),
                format!("{shape:?} is more than {MAX_FRAME_ELEMENTS} values per frame"),
            ));
        }
        if (dtype == "video" || dtype == "image") && (shape.len() != 3 || shape[2] > 4) {
            return Err(bad(
                info_path,
                format!("{key}.shape"),
                format!("expected [height, width, channels] for a {dtype}, found {shape:?}"),
            ));
        }
        let key_name = key_of(name, &dtype, &shape);
        out.push(Feature {
            name: name.clone(),
            dtype,
            shape,
            key: key_name,
        });
    }
    for d in DEFAULT_FEATURES {
        if !out.iter().any(|f| f.name == d) {
            return Err(bad(
                info_path,
                format!("features.{d}"),
                "missing: every v3 dataset has timestamp, frame_index, episode_index, index and task_index",
            ));
        }
    }
    let mut seen = BTreeMap::new();
    for f in &out {
        if let Some(k) = &f.key {
            if let Some(other) = seen.insert(k.clone(), f.name.clone()) {
                return Err(bad(
                    info_path,
                    "features",
                    format!("`{other}` and `{}` would both be read as `{k}`", f.name),
                ));
            }
        }
    }
    Ok(out)
}

/// Every record batch of `path`, only the named top-level columns. A damaged file is an error
/// naming it, never a panic.
fn read_parquet(path: &Path, columns: &[&str]) -> Result<Vec<RecordBatch>> {
    Ok(read_parquet_with(path, Some(columns))?.1)
}

/// The schema and record batches of `path`: the named columns, or all of them.
fn read_parquet_with(
    path: &Path,
    columns: Option<&[&str]>,
) -> Result<(arrow_schema::SchemaRef, Vec<RecordBatch>)> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let broken =
        |e: String| DataError::layout(path, "/", format!("not a readable parquet file ({e})"));
    let run = || -> std::result::Result<(arrow_schema::SchemaRef, Vec<RecordBatch>), String> {
        let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| e.to_string())?;
        let schema = builder.schema().clone();
        let roots: Vec<usize> = builder
            .schema()
            .fields()
            .iter()
            .enumerate()
            .filter(|(_, f)| columns.is_none_or(|c| c.contains(&f.name().as_str())))
            .map(|(i, _)| i)
            .collect();
        let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
        let reader = builder
            .with_projection(mask)
            .build()
            .map_err(|e| e.to_string())?;
        let batches = reader
            .map(|b| b.map_err(|e| e.to_string()))
            .collect::<std::result::Result<Vec<_>, _>>()?;
        Ok((schema, batches))
    };
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(Ok(b)) => Ok(b),
        Ok(Err(e)) => Err(broken(first_line(&e))),
        Err(_) => Err(broken("the reader failed on its contents".into())),
    }
}

fn first_line(s: &str) -> String {
    s.lines().next().unwrap_or("").trim().to_string()
}

fn column<'a>(path: &Path, batch: &'a RecordBatch, name: &str) -> Result<&'a ArrayRef> {
    batch
        .column_by_name(name)
        .ok_or_else(|| bad(path, name, "no such column"))
}

/// The values of an integer column (any width).
fn ints(path: &Path, name: &str, arr: &dyn Array) -> Result<Vec<i64>> {
    if arr.null_count() > 0 {
        return Err(bad(
            path,
            name,
            "holds nulls; expected an integer in every row",
        ));
    }
    fn widen<T: arrow_array::ArrowPrimitiveType>(
        arr: &dyn Array,
        f: impl Fn(T::Native) -> i64,
    ) -> Vec<i64> {
        arr.as_primitive::<T>()
            .values()
            .iter()
            .map(|&v| f(v))
            .collect()
    }
    let v: Option<Vec<i64>> = match arr.data_type() {
        DataType::Int64 => Some(widen::<Int64Type>(arr, |v| v)),
        DataType::Int32 => Some(widen::<Int32Type>(arr, i64::from)),
        DataType::Int16 => Some(widen::<Int16Type>(arr, i64::from)),
        DataType::UInt32 => Some(widen::<UInt32Type>(arr, i64::from)),
        // Beyond i64::MAX saturates: no index or count is that large.
        DataType::UInt64 => Some(widen::<UInt64Type>(arr, |v| v.min(i64::MAX as u64) as i64)),
        _ => None,
    };
    v.ok_or_else(|| {
        bad(
            path,
            name,
            format!("expected integers, found {}", arr.data_type()),
        )
    })
}

fn floats(path: &Path, name: &str, arr: &dyn Array) -> Result<Vec<f64>> {
    if arr.null_count() > 0 {
        return Err(bad(
            path,
            name,
            "holds nulls; expected a number in every row",
        ));
    }
    match arr.data_type() {
        DataType::Float64 => Ok(arr.as_primitive::<Float64Type>().values().to_vec()),
        DataType::Float32 => Ok(arr
            .as_primitive::<Float32Type>()
            .values()
            .iter()
            .map(|&v| v as f64)
            .collect()),
        _ => Ok(ints(path, name, arr)?
            .into_iter()
            .map(|v| v as f64)
            .collect()),
    }
}

fn strings(arr: &dyn Array) -> Option<Vec<String>> {
    match arr.data_type() {
        DataType::Utf8 => Some(
            arr.as_string::<i32>()
                .iter()
                .map(|s| s.unwrap_or("").to_string())
                .collect(),
        ),
        DataType::LargeUtf8 => Some(
            arr.as_string::<i64>()
                .iter()
                .map(|s| s.unwrap_or("").to_string())
                .collect(),
        ),
        DataType::Utf8View => Some(
            arr.as_string_view()
                .iter()
                .map(|s| s.unwrap_or("").to_string())
                .collect(),
        ),
        DataType::Dictionary(_, _) => {
            let cast = arr.as_dictionary_opt::<Int32Type>()?;
            let values = strings(cast.values().as_ref())?;
            Some(
                cast.keys()
                    .iter()
                    .map(|k| {
                        k.and_then(|k| values.get(k as usize).cloned())
                            .unwrap_or_default()
                    })
                    .collect(),
            )
        }
        _ => None,
    }
}

/// `meta/tasks.parquet`: the task strings in `task_index` order.
fn read_tasks(root: &Path) -> Result<Vec<String>> {
    let path = root.join("meta/tasks.parquet");
    if !path.is_file() {
        return Err(bad(
            &path,
            "/",
            "missing: a v3 dataset lists its tasks there",
        ));
    }
    // A few rows: read whole, with the schema whose pandas metadata names the index column.
    let (schema, batches) = read_parquet_with(&path, None)?;
    // pandas stores the index as `task` (lerobot ≥ 0.5) or `__index_level_0__`; its metadata
    // names the index column either way.
    let from_pandas = schema.metadata().get("pandas").and_then(|m| {
        let v: serde_json::Value = serde_json::from_str(m).ok()?;
        v.get("index_columns")?.get(0)?.as_str().map(str::to_string)
    });
    let candidates: Vec<String> = from_pandas
        .into_iter()
        .chain(["task".to_string(), "__index_level_0__".to_string()])
        .collect();
    let task_col = candidates
        .iter()
        .find(|c| schema.field_with_name(c).is_ok())
        .cloned()
        .ok_or_else(|| {
            bad(
                &path,
                "task",
                "no task string column (expected `task` or pandas' `__index_level_0__`)",
            )
        })?;
    let mut pairs = Vec::new();
    for b in &batches {
        let idx = ints(&path, "task_index", column(&path, b, "task_index")?)?;
        let names = strings(column(&path, b, &task_col)?)
            .ok_or_else(|| bad(&path, &task_col, "expected strings"))?;
        pairs.extend(idx.into_iter().zip(names));
    }
    pairs.sort_by_key(|p| p.0);
    for (i, (k, _)) in pairs.iter().enumerate() {
        if *k != i as i64 {
            return Err(bad(
                &path,
                "task_index",
                format!("expected 0, 1, 2, …; index {i} is {k}"),
            ));
        }
    }
    Ok(pairs.into_iter().map(|p| p.1).collect())
}

/// One row of meta/episodes.
struct EpisodeRow {
    episode: i64,
    length: usize,
    tasks: Vec<String>,
    data: (i64, i64),
    from_index: i64,
    to_index: i64,
    /// Per video feature, in the order asked for: chunk, file, from_timestamp.
    videos: Vec<(i64, i64, f64)>,
    source: PathBuf,
}

fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = std::fs::read_dir(&d).map_err(|e| DataError::io(&d, e))?;
        for entry in entries {
            let p = entry.map_err(|e| DataError::io(&d, e))?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|e| e == "parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

fn read_episode_rows(root: &Path, videos: &[&Feature]) -> Result<Vec<EpisodeRow>> {
    let dir = root.join("meta/episodes");
    if !dir.is_dir() {
        return Err(bad(
            &dir,
            "/",
            "missing: a v3 dataset lists its episodes there",
        ));
    }
    let files = parquet_files(&dir)?;
    if files.is_empty() {
        return Err(bad(
            &dir,
            "/",
            "holds no parquet files: the dataset lists no episodes",
        ));
    }
    let mut cols = vec![
        "episode_index".to_string(),
        "tasks".into(),
        "length".into(),
        "data/chunk_index".into(),
        "data/file_index".into(),
        "dataset_from_index".into(),
        "dataset_to_index".into(),
    ];
    for v in videos {
        for s in ["chunk_index", "file_index", "from_timestamp"] {
            cols.push(format!("videos/{}/{s}", v.name));
        }
    }
    let names: Vec<&str> = cols.iter().map(String::as_str).collect();
    let mut out = Vec::new();
    for path in files {
        for b in read_parquet(&path, &names)? {
            let int = |n: &str| -> Result<Vec<i64>> { ints(&path, n, column(&path, &b, n)?) };
            let episode = int("episode_index")?;
            let length = int("length")?;
            let chunk = int("data/chunk_index")?;
            let file = int("data/file_index")?;
            let from = int("dataset_from_index")?;
            let to = int("dataset_to_index")?;
            let tasks_col = column(&path, &b, "tasks")?;
            let tasks: Vec<Vec<String>> = match tasks_col.as_list_opt::<i32>() {
                Some(l) => (0..l.len())
                    .map(|i| strings(l.value(i).as_ref()).unwrap_or_default())
                    .collect(),
                None => {
                    return Err(bad(
                        &path,
                        "tasks",
                        format!(
                            "expected a list of strings, found {}",
                            tasks_col.data_type()
                        ),
                    ))
                }
            };
            let mut vids = Vec::new();
            for v in videos {
                let c = int(&format!("videos/{}/chunk_index", v.name))?;
                let f = int(&format!("videos/{}/file_index", v.name))?;
                let n = format!("videos/{}/from_timestamp", v.name);
                let t = floats(&path, &n, column(&path, &b, &n)?)?;
                vids.push((c, f, t));
            }
            for i in 0..b.num_rows() {
                if length[i] <= 0 || to[i] - from[i] != length[i] {
                    return Err(bad(
                        &path,
                        "length",
                        format!(
                            "episode {}: length {} but dataset_from_index..dataset_to_index is {}..{}",
                            episode[i], length[i], from[i], to[i]
                        ),
                    ));
                }
                out.push(EpisodeRow {
                    episode: episode[i],
                    length: length[i] as usize,
                    tasks: tasks[i].clone(),
                    data: (chunk[i], file[i]),
                    from_index: from[i],
                    to_index: to[i],
                    videos: vids.iter().map(|(c, f, t)| (c[i], f[i], t[i])).collect(),
                    source: path.clone(),
                });
            }
        }
    }
    let mut seen = std::collections::BTreeSet::new();
    for r in &out {
        if r.episode < 0 || !seen.insert(r.episode) {
            return Err(bad(
                &r.source,
                "episode_index",
                format!("episode {} is listed twice or is negative", r.episode),
            ));
        }
    }
    Ok(out)
}

/// A data file's numeric columns (and the bookkeeping ones) read whole.
fn read_data_file(path: &Path, numeric: &[&Feature]) -> Result<DataFile> {
    if !path.is_file() {
        return Err(bad(path, "/", "missing: meta/episodes puts episodes there"));
    }
    let names: Vec<&str> = numeric.iter().map(|f| f.name.as_str()).collect();
    let batches = read_parquet(path, &names)?;
    let mut columns: BTreeMap<String, Column> = BTreeMap::new();
    for f in numeric {
        let row_len: usize = f.shape.iter().product();
        let mut col: Option<Column> = None;
        for b in &batches {
            let arr = column(path, b, &f.name)?;
            let (dtype, bytes) = flatten(arr.as_ref()).map_err(|m| bad(path, &f.name, m))?;
            let values = bytes.len() / dtype.size().max(1);
            if values != arr.len() * row_len {
                return Err(bad(
                    path,
                    &f.name,
                    format!(
                        "{values} values in {} rows; info.json's shape {:?} needs {row_len} per row",
                        arr.len(),
                        f.shape
                    ),
                ));
            }
            match &mut col {
                Some(c) if c.dtype == dtype => c.bytes.extend(bytes),
                Some(_) => return Err(bad(path, &f.name, "changes type between row groups")),
                None => {
                    col = Some(Column {
                        dtype,
                        row_len,
                        bytes,
                    })
                }
            }
        }
        let col = col.unwrap_or(Column {
            dtype: Dtype::F32,
            row_len,
            bytes: Vec::new(),
        });
        columns.insert(f.name.clone(), col);
    }
    let mut runs: BTreeMap<i64, Vec<Range<usize>>> = BTreeMap::new();
    if let Some(ep) = columns.get("episode_index") {
        let mut start = 0;
        for r in 1..=ep.rows() {
            if r == ep.rows() || ep.f64_at(r, 0) != ep.f64_at(start, 0) {
                runs.entry(ep.f64_at(start, 0) as i64)
                    .or_default()
                    .push(start..r);
                start = r;
            }
        }
    }
    Ok(DataFile {
        path: path.to_path_buf(),
        columns,
        runs,
        images: Mutex::new(BTreeMap::new()),
    })
}

/// An episode's rows in its data file: where `episode_index` is its own, contiguous, with
/// `frame_index` 0‥length and `index` from `dataset_from_index`.
fn locate(file: &DataFile, row: &EpisodeRow) -> Result<Range<usize>> {
    let col = |n: &str| {
        file.columns
            .get(n)
            .ok_or_else(|| bad(&file.path, n, "missing: every v3 data file has it"))
    };
    col("episode_index")?;
    let frame = col("frame_index")?;
    let index = col("index")?;
    let runs = file.runs.get(&row.episode).ok_or_else(|| {
        bad(
            &file.path,
            "episode_index",
            format!(
                "no rows of episode {}, which meta/episodes puts here",
                row.episode
            ),
        )
    })?;
    let count: usize = runs.iter().map(|r| r.len()).sum();
    if runs.len() != 1 || count != row.length {
        return Err(bad(
            &file.path,
            "episode_index",
            format!(
                "episode {} has {count} rows here in {} runs, not {} contiguous ones as meta/episodes says",
                row.episode,
                runs.len(),
                row.length
            ),
        ));
    }
    let (start, end) = (runs[0].start, runs[0].end);
    for (k, r) in (start..end).enumerate() {
        if frame.f64_at(r, 0) != k as f64 {
            return Err(bad(
                &file.path,
                "frame_index",
                format!(
                    "episode {}: row {k} has frame_index {}, expected {k}",
                    row.episode,
                    frame.f64_at(r, 0)
                ),
            ));
        }
    }
    if index.f64_at(start, 0) != row.from_index as f64
        || index.f64_at(end - 1, 0) != (row.to_index - 1) as f64
    {
        return Err(bad(
            &file.path,
            "index",
            format!(
                "episode {}: rows hold index {}..={}, meta/episodes says {}..{}",
                row.episode,
                index.f64_at(start, 0),
                index.f64_at(end - 1, 0),
                row.from_index,
                row.to_index
            ),
        ));
    }
    Ok(start..end)
}

/// A numeric column (scalars, fixed-size or variable lists, nested) as one dtype's values,
/// little-endian. Booleans become `uint8`.
fn flatten(arr: &dyn Array) -> std::result::Result<(Dtype, Vec<u8>), String> {
    if arr.null_count() > 0 {
        return Err("holds nulls; expected a value in every row".into());
    }
    fn prim<T: arrow_array::ArrowPrimitiveType>(arr: &dyn Array, d: Dtype) -> (Dtype, Vec<u8>)
    where
        T::Native: bytemuck::Pod,
    {
        let a = arr.as_primitive::<T>();
        (d, bytemuck::cast_slice(a.values().as_ref()).to_vec())
    }
    Ok(match arr.data_type() {
        DataType::Float32 => prim::<Float32Type>(arr, Dtype::F32),
        DataType::Float64 => prim::<Float64Type>(arr, Dtype::F64),
        DataType::Int8 => prim::<Int8Type>(arr, Dtype::I8),
        DataType::Int16 => prim::<Int16Type>(arr, Dtype::I16),
        DataType::Int32 => prim::<Int32Type>(arr, Dtype::I32),
        DataType::Int64 => prim::<Int64Type>(arr, Dtype::I64),
        DataType::UInt8 => prim::<UInt8Type>(arr, Dtype::U8),
        DataType::UInt16 => prim::<UInt16Type>(arr, Dtype::U16),
        DataType::UInt32 => prim::<UInt32Type>(arr, Dtype::U32),
        DataType::UInt64 => prim::<UInt64Type>(arr, Dtype::U64),
        DataType::Boolean => (
            Dtype::U8,
            arr.as_boolean().values().iter().map(u8::from).collect(),
        ),
        DataType::FixedSizeList(_, _) => {
            let l = arr.as_fixed_size_list();
            let n = l.value_length() as usize;
            let values = l.values().slice(0, (l.len() * n).min(l.values().len()));
            flatten(values.as_ref())?
        }
        DataType::List(_) => {
            let l = arr.as_list::<i32>();
            let off = l.value_offsets();
            uniform(off.iter().map(|&o| o as i64))?;
            let (a, b) = (off[0] as usize, off[off.len() - 1] as usize);
            flatten(l.values().slice(a, b - a).as_ref())?
        }
        DataType::LargeList(_) => {
            let l = arr.as_list::<i64>();
            let off = l.value_offsets();
            uniform(off.iter().copied())?;
            let (a, b) = (off[0] as usize, off[off.len() - 1] as usize);
            flatten(l.values().slice(a, b - a).as_ref())?
        }
        other => {
            return Err(format!(
                "expected numbers or lists of numbers, found {other}"
            ))
        }
    })
}

/// Lists of one length in every row (a per-frame vector has a fixed size).
fn uniform(offsets: impl Iterator<Item = i64>) -> std::result::Result<(), String> {
    let off: Vec<i64> = offsets.collect();
    let lens: Vec<i64> = off.windows(2).map(|w| w[1] - w[0]).collect();
    match lens.iter().position(|&l| l != lens[0]) {
        Some(i) => Err(format!(
            "row {i} holds {} values, row 0 holds {}; expected one length per frame",
            lens[i], lens[0]
        )),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_fill_their_indices() {
        assert_eq!(
            fill(
                "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                1,
                12,
                None
            ),
            "data/chunk-001/file-012.parquet"
        );
        assert_eq!(
            fill(
                "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                0,
                3,
                Some("observation.images.top")
            ),
            "videos/observation.images.top/chunk-000/file-003.mp4"
        );
    }

    #[test]
    fn features_take_robomimic_names() {
        assert_eq!(
            key_of("action", "float32", &[7]).as_deref(),
            Some("actions")
        );
        assert_eq!(
            key_of("observation.images.front", "video", &[96, 96, 3]).as_deref(),
            Some("obs/front_image")
        );
        assert_eq!(
            key_of("observation.image", "image", &[96, 96, 3]).as_deref(),
            Some("obs/image_image")
        );
        assert_eq!(
            key_of("observation.state", "float32", &[8]).as_deref(),
            Some("obs/state")
        );
        assert_eq!(
            key_of("next.reward", "float32", &[1]).as_deref(),
            Some("rewards")
        );
        assert_eq!(key_of("task", "string", &[1]), None);
    }

    #[test]
    fn showinfo_times_come_from_the_integer_pts() {
        let log = "[Parsed_showinfo_1 @ 0x1] config in time_base: 1/10240, frame_rate: 20/1\n\
                   [Parsed_showinfo_1 @ 0x1] n:   0 pts: 368640000 pts_time:36000   duration: 512\n\
                   [Parsed_showinfo_1 @ 0x1] n:   1 pts: 368640512 pts_time:36000.1 duration: 512\n";
        let t = frame_times(log);
        assert_eq!(t.len(), 2);
        assert!((t[1] - 36000.05).abs() < 1e-9, "{t:?}");
    }
}
