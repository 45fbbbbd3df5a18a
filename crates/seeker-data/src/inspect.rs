//! What `seeker inspect` reports about a dataset: demos, frames, every key with its dtype,
//! per-frame shape and storage, the attributes, and every layout problem found.

use std::collections::BTreeMap;
use std::path::Path;

use crate::array::{Dtype, ReadPath};
use crate::error::Result;
use crate::robomimic::{Dataset, KeyKind};

/// One key as found in the demos.
#[derive(Clone, Debug, serde::Serialize)]
pub struct KeyReport {
    /// Path inside a demo group (`actions`, `obs/agentview_image`).
    pub key: String,
    pub kind: KeyKind,
    pub dtype: Dtype,
    /// Shape of one frame (the array's shape without its first, time axis).
    pub frame_shape: Vec<usize>,
    /// Filter pipeline, e.g. `gzip(4)`, `lzf`, `none`.
    pub compression: String,
    /// Chunk shape, or empty for contiguous storage.
    pub chunks: Vec<usize>,
    pub read_path: ReadPath,
    /// In how many demos the key is present.
    pub demos_with_key: usize,
}

/// The whole report.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Inspection {
    pub path: String,
    /// `robomimic`, `LeRobot v3.0` for a LeRobot folder, or `seeker sidecar`.
    pub format: String,
    /// For a sidecar (ROIs, point clouds: only the keys a seeker verb wrote), the dataset it
    /// was written beside.
    pub sidecar_of: Option<String>,
    pub demos: usize,
    pub frames_total: usize,
    pub frames_min: usize,
    pub frames_max: usize,
    pub frames_mean: f64,
    /// `(name, frames)` in numeric demo order.
    pub frames_per_demo: Vec<(String, usize)>,
    pub env_name: Option<String>,
    pub env_args: Option<serde_json::Value>,
    /// `data.attrs["total"]`, when present.
    pub total_attr: Option<u64>,
    /// Filter key → number of demos listed.
    pub filter_keys: BTreeMap<String, usize>,
    pub keys: Vec<KeyReport>,
    /// Every layout problem, one line each; empty for a valid dataset.
    pub problems: Vec<String>,
}

impl Inspection {
    pub fn is_valid(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Inspects `path`. Fails only when the file is not HDF5 or has no `data` group; other
/// problems are listed in [`Inspection::problems`].
pub fn inspect(path: &Path) -> Result<Inspection> {
    let sidecar_of = Dataset::sidecar_source(path);
    let (ds, problems) = Dataset::open_any_lenient(path)?;
    let mut problems: Vec<String> = problems.iter().map(|p| p.to_string()).collect();
    let mut keys: BTreeMap<String, KeyReport> = BTreeMap::new();
    for demo in 0..ds.demos().len() {
        for a in ds.arrays(demo)? {
            let rel = a.key().splitn(3, '/').nth(2).unwrap_or(a.key()).to_string();
            let frame_shape: Vec<usize> = a.shape().iter().skip(1).copied().collect();
            match keys.get_mut(&rel) {
                Some(k) => {
                    k.demos_with_key += 1;
                    if k.frame_shape != frame_shape || k.dtype != a.dtype() {
                        problems.push(format!(
                            "{}: {}: {} {:?} differs from other demos' {} {:?}",
                            path.display(),
                            a.key(),
                            a.dtype(),
                            frame_shape,
                            k.dtype,
                            k.frame_shape
                        ));
                    }
                }
                None => {
                    keys.insert(
                        rel.clone(),
                        KeyReport {
                            kind: KeyKind::of_name(&rel),
                            key: rel,
                            dtype: a.dtype(),
                            frame_shape,
                            compression: a.compression().to_string(),
                            chunks: a.chunk_shape().map(<[usize]>::to_vec).unwrap_or_default(),
                            read_path: a.read_path(),
                            demos_with_key: 1,
                        },
                    );
                }
            }
        }
    }
    let n = ds.demos().len();
    for k in keys.values() {
        if k.demos_with_key != n {
            problems.push(format!(
                "{}: {}: present in {} of {n} demos",
                path.display(),
                k.key,
                k.demos_with_key
            ));
        }
    }
    let lens: Vec<usize> = ds.demos().iter().map(|d| d.len).collect();
    let total = ds.total_frames();
    Ok(Inspection {
        path: path.display().to_string(),
        format: match ds.env_args().and_then(|a| a.get("codebase_version")) {
            _ if sidecar_of.is_some() => "seeker sidecar".into(),
            Some(v) if ds.is_lerobot() => format!("LeRobot {}", v.as_str().unwrap_or("v3")),
            _ => "robomimic".into(),
        },
        sidecar_of,
        demos: n,
        frames_total: total,
        frames_min: lens.iter().copied().min().unwrap_or(0),
        frames_max: lens.iter().copied().max().unwrap_or(0),
        frames_mean: if n > 0 { total as f64 / n as f64 } else { 0.0 },
        frames_per_demo: ds.demos().iter().map(|d| (d.name.clone(), d.len)).collect(),
        env_name: ds.env_name().map(str::to_string),
        env_args: ds.env_args().cloned(),
        total_attr: ds.total_attr(),
        filter_keys: ds
            .filter_keys()
            .iter()
            .map(|(k, v)| (k.clone(), v.len()))
            .collect(),
        keys: keys.into_values().collect(),
        problems,
    })
}
