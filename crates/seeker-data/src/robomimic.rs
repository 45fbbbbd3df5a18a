//! The robomimic HDF5 dataset layout (used by robomimic, MimicGen and Diffusion Policy):
//!
//! ```text
//! data/                       attrs: total (int), env_args (JSON string)
//!   demo_<i>/                 attrs: num_samples (int)
//!     actions    [T, A]       float
//!     states     [T, S]       float (simulator state, optional)
//!     rewards    [T], dones [T]            (optional)
//!     obs/<key>, next_obs/<key>  [T, ...]
//! mask/<filter_key>           list of demo names (optional)
//! ```
//!
//! Images are `uint8 [T, H, W, 3]` (keys ending in `_image`), depth `uint16 [T, H, W, 1]`
//! in millimetres or `float32` (keys ending in `_depth`), anything else is low-dimensional.
//! Opening a dataset checks this layout and scans the actions for NaN; frames are only
//! read when asked for (see [`StoredArray`]).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::Read;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use hdf5::types::{FixedAscii, VarLenAscii, VarLenUnicode};

use crate::array::{Dtype, StoredArray};
use crate::error::{DataError, Result};

/// The 8-byte signature every HDF5 file starts with (at 0, 512, 1024, … with a user block).
const HDF5_SIGNATURE: &[u8; 8] = b"\x89HDF\r\n\x1a\n";

/// What a per-frame key holds, from robomimic's naming convention and its dtype.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum KeyKind {
    /// `uint8 [T, H, W, 3]` RGB image.
    Image,
    /// `uint16 [T, H, W, 1]` (mm) or `float32` depth map.
    Depth,
    /// Any other numeric `[T, ...]` array.
    LowDim,
}

impl KeyKind {
    /// The kind a key name announces (`*_image`, `*_depth`, otherwise low-dim).
    pub fn of_name(key: &str) -> KeyKind {
        let leaf = key.rsplit('/').next().unwrap_or(key);
        if leaf.ends_with("_image") || leaf == "image" {
            KeyKind::Image
        } else if leaf.ends_with("_depth") || leaf == "depth" {
            KeyKind::Depth
        } else {
            KeyKind::LowDim
        }
    }
}

/// One demonstration's name and length.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct DemoInfo {
    /// Group name, e.g. `demo_10`.
    pub name: String,
    /// The number after `demo_`.
    pub number: u64,
    /// Frames (rows of `actions`).
    pub len: usize,
}

/// An open robomimic dataset. Cheap to share across threads (`Arc` inside).
#[derive(Clone, Debug)]
pub struct Dataset {
    inner: Arc<DatasetInner>,
    /// A foreign file's names for our keys (`Dataset::with_key_map`).
    keys: Option<Arc<crate::key_map::KeyMap>>,
}

#[derive(Debug)]
struct DatasetInner {
    path: PathBuf,
    store: Store,
    demos: Vec<DemoInfo>,
    env_args: Option<serde_json::Value>,
    total_attr: Option<u64>,
    filter_keys: BTreeMap<String, Vec<String>>,
}

/// What a dataset is read from.
#[derive(Debug)]
enum Store {
    /// A robomimic HDF5 file, a plain handle on it and its user-block size.
    Hdf5 {
        file: hdf5::File,
        raw: Arc<File>,
        base: u64,
    },
    /// A LeRobot v3 folder (`crate::lerobot`).
    LeRobot(crate::lerobot::LeRobot),
}

impl Dataset {
    /// Opens and checks a robomimic file, or a LeRobot v3 folder (`crate::lerobot`). Fails with one line naming the file and the key on
    /// anything that is not the layout above, on `obs` lengths that differ from `actions`,
    /// on image keys that are not `uint8 [T, H, W, 3]` and on NaN or infinite actions.
    pub fn open(path: impl AsRef<Path>) -> Result<Dataset> {
        let (ds, problems) = Self::open_lenient(path)?;
        match problems.into_iter().next() {
            Some(p) => Err(p),
            None => Ok(ds),
        }
    }

    /// [`Dataset::open`], read through the key map at `keys` when one is given.
    pub fn open_with_keys(path: impl AsRef<Path>, keys: Option<&Path>) -> Result<Dataset> {
        let ds = Self::open(path)?;
        Ok(match keys {
            Some(k) => ds.with_key_map(crate::key_map::KeyMap::load(k)?),
            None => ds,
        })
    }

    /// Opens a file and returns every layout problem found instead of stopping at the first
    /// (what `seeker inspect` shows). Fails only when the file is not readable HDF5 or has
    /// no `data` group at all.
    pub fn open_lenient(path: impl AsRef<Path>) -> Result<(Dataset, Vec<DataError>)> {
        if crate::lerobot::is_lerobot(path.as_ref()) {
            return Ok((Self::open_lerobot(path.as_ref())?, Vec::new()));
        }
        Self::open_inner(path.as_ref(), false)
    }

    fn open_lerobot(path: &Path) -> Result<Dataset> {
        let lr = crate::lerobot::LeRobot::open(path)?;
        let filter_keys = lr.filter_keys()?;
        Ok(Dataset {
            inner: Arc::new(DatasetInner {
                path: path.to_path_buf(),
                demos: lr.demos(),
                env_args: Some(lr.env_args()),
                total_attr: None,
                filter_keys,
                store: Store::LeRobot(lr),
            }),
            keys: None,
        })
    }

    /// Whether this dataset is a LeRobot v3 folder.
    pub fn is_lerobot(&self) -> bool {
        matches!(self.inner.store, Store::LeRobot(_))
    }

    /// A LeRobot dataset's features (name, dtype, shape and the key each is read as).
    pub fn lerobot_features(&self) -> Option<&[crate::lerobot::Feature]> {
        match &self.inner.store {
            Store::LeRobot(lr) => Some(lr.features()),
            Store::Hdf5 { .. } => None,
        }
    }

    /// For a LeRobot folder: writes a copy of it at `out` with one more per-frame feature,
    /// `name` (`float32 [names.len()]`), whose rows for demo `d` are `rows(d)`, row-major.
    pub fn write_lerobot_copy(
        &self,
        out: &Path,
        name: &str,
        names: &[String],
        rows: &dyn Fn(usize) -> Result<Vec<f32>>,
        overwrite: bool,
    ) -> Result<()> {
        match &self.inner.store {
            Store::LeRobot(lr) => lr.copy_with_feature(out, name, names, rows, overwrite),
            Store::Hdf5 { .. } => Err(DataError::Invalid(format!(
                "{}: not a LeRobot folder; a copy with a new feature is only written for LeRobot datasets",
                self.path().display()
            ))),
        }
    }

    /// A LeRobot episode's task strings.
    pub fn tasks_of(&self, demo: usize) -> Option<&[String]> {
        match &self.inner.store {
            Store::LeRobot(lr) => lr.tasks_of(demo),
            Store::Hdf5 { .. } => None,
        }
    }

    /// Opens a sidecar file (what `KeyWriter` makes with `KeyTarget::Sidecar`): the same
    /// `data/demo_<i>` groups holding only added keys, each demo's length in its
    /// `num_samples` attribute instead of an `actions` array.
    pub fn open_sidecar(path: impl AsRef<Path>) -> Result<Dataset> {
        let (ds, problems) = Self::open_inner(path.as_ref(), true)?;
        match problems.into_iter().next() {
            Some(p) => Err(p),
            None => Ok(ds),
        }
    }

    /// The dataset a sidecar file was written beside (its `data.attrs[seeker_source]`), or
    /// `None` for a dataset, a LeRobot folder or a file that is not readable HDF5.
    pub fn sidecar_source(path: impl AsRef<Path>) -> Option<String> {
        let path = path.as_ref();
        if path.is_dir() {
            return None;
        }
        let file = crate::h5::open(path, hdf5::OpenMode::Read).ok()?;
        let data = file.group("data").ok()?;
        let attr = data.attr("seeker_source").ok()?;
        read_string_attr(&attr)
    }

    /// [`Dataset::open_sidecar`], returning every layout problem (what `seeker inspect` shows
    /// for a sidecar).
    pub fn open_sidecar_lenient(path: impl AsRef<Path>) -> Result<(Dataset, Vec<DataError>)> {
        Self::open_inner(path.as_ref(), true)
    }

    /// [`Dataset::open_sidecar_lenient`] for a sidecar (a file naming its source dataset),
    /// [`Dataset::open_lenient`] for anything else: what `seeker inspect` and `seeker check`
    /// open when they are not told which the file is.
    pub fn open_any_lenient(path: impl AsRef<Path>) -> Result<(Dataset, Vec<DataError>)> {
        let path = path.as_ref();
        match Self::sidecar_source(path) {
            Some(_) => Self::open_sidecar_lenient(path),
            None => Self::open_lenient(path),
        }
    }

    fn open_inner(path: &Path, sidecar: bool) -> Result<(Dataset, Vec<DataError>)> {
        if path.is_dir() {
            return Err(DataError::layout(
                path,
                "meta/info.json",
                "a folder is read as a LeRobot v3 dataset, and this one has no meta/info.json",
            ));
        }
        let (raw, base) = check_signature(path)?;
        let file = crate::h5::open(path, hdf5::OpenMode::Read).map_err(|e| {
            let reason = e.to_string();
            let reason = if reason.to_lowercase().contains("truncated") {
                "the file is truncated".to_string()
            } else {
                format!(
                    "the HDF5 structure is damaged or truncated: {}",
                    first_line(&reason)
                )
            };
            DataError::NotHdf5 {
                path: path.to_path_buf(),
                reason,
            }
        })?;
        let data = file.group("data").map_err(|_| {
            DataError::layout(path, "data", "no `data` group: not a robomimic dataset")
        })?;
        if !sidecar {
            if let Some(src) = data
                .attr("seeker_source")
                .ok()
                .as_ref()
                .and_then(read_string_attr)
            {
                return Err(DataError::layout(
                    path,
                    "data.attrs[seeker_source]",
                    format!(
                        "a sidecar of {src} (only the keys a seeker verb wrote, such as ROIs or point clouds), not a dataset: give {src} as the dataset and this file where the verb takes it (--rois for ROIs)"
                    ),
                ));
            }
        }
        let mut problems = Vec::new();

        let mut demos = Vec::new();
        let names = data
            .member_names()
            .map_err(|e| DataError::hdf5(path, "data", e))?;
        let groups: Vec<String> = names
            .iter()
            .filter(|n| n.starts_with("demo_"))
            .cloned()
            .collect();
        for name in names {
            let Some(number) = name
                .strip_prefix("demo_")
                .and_then(|n| n.parse::<u64>().ok())
            else {
                continue;
            };
            let key = format!("data/{name}");
            match data.group(&name) {
                Ok(group) if sidecar => match group
                    .attr("num_samples")
                    .ok()
                    .and_then(|a| a.read_scalar::<i64>().ok())
                {
                    Some(len) if len > 0 => demos.push(DemoInfo {
                        name,
                        number,
                        len: len as usize,
                    }),
                    _ => problems.push(DataError::layout(
                        path,
                        format!("{key}.attrs[num_samples]"),
                        "missing or not a positive integer: a sidecar demo needs its length",
                    )),
                },
                Ok(group) => match check_demo(path, &key, &group, &raw) {
                    Ok(len) => demos.push(DemoInfo { name, number, len }),
                    Err(mut errs) => problems.append(&mut errs),
                },
                Err(_) => problems.push(DataError::layout(path, &key, "expected a group")),
            }
        }
        demos.sort_by_key(|d| d.number);
        if demos.is_empty() && problems.is_empty() {
            problems.push(DataError::layout(
                path,
                "data",
                "no `demo_<i>` groups: the dataset holds no demonstrations",
            ));
        }

        let total_attr = data
            .attr("total")
            .ok()
            .and_then(|a| a.read_scalar::<i64>().ok())
            .map(|t| t.max(0) as u64);
        let env_args = match data.attr("env_args") {
            Ok(attr) => match read_string_attr(&attr) {
                Some(text) => match serde_json::from_str(&text) {
                    Ok(v) => Some(v),
                    Err(e) => {
                        problems.push(DataError::layout(
                            path,
                            "data.attrs[env_args]",
                            format!("expected a JSON string, found text that does not parse ({e})"),
                        ));
                        None
                    }
                },
                None => {
                    problems.push(DataError::layout(
                        path,
                        "data.attrs[env_args]",
                        "expected a string attribute",
                    ));
                    None
                }
            },
            Err(_) => None,
        };
        let filter_keys = read_filter_keys(path, &file, &groups, &mut problems);

        Ok((
            Dataset {
                inner: Arc::new(DatasetInner {
                    path: path.to_path_buf(),
                    store: Store::Hdf5 { file, raw, base },
                    demos,
                    env_args,
                    total_attr,
                    filter_keys,
                }),
                keys: None,
            },
            problems,
        ))
    }

    pub fn path(&self) -> &Path {
        &self.inner.path
    }

    /// The same file read through `map`: every reader's key becomes the file's own name for
    /// it, and the map's object names and camera intrinsics stand in for ours.
    pub fn with_key_map(mut self, map: crate::key_map::KeyMap) -> Dataset {
        self.keys = Some(Arc::new(map));
        self
    }

    pub fn key_map(&self) -> Option<&crate::key_map::KeyMap> {
        self.keys.as_deref()
    }

    /// The file's key for our `key`.
    fn resolve<'a>(&self, key: &'a str) -> std::borrow::Cow<'a, str> {
        match &self.keys {
            Some(m) => std::borrow::Cow::Owned(m.resolve(key)),
            None => std::borrow::Cow::Borrowed(key),
        }
    }

    /// A numeric attribute of the `data` group, as f64 values.
    pub fn data_attr_f64(&self, name: &str) -> Option<Vec<f64>> {
        let group = self.hdf5_file()?.group("data").ok()?;
        let attr = group.attr(name).ok()?;
        // An attribute lives in its object header (64 KiB); a damaged one may declare more.
        if attr.space().ok()?.size() > 1 << 16 {
            return None;
        }
        attr.read_raw::<f64>().ok()
    }

    /// Demonstrations in numeric order (`demo_2` before `demo_10`).
    pub fn demos(&self) -> &[DemoInfo] {
        &self.inner.demos
    }

    /// Total frames over all demos.
    pub fn total_frames(&self) -> usize {
        self.inner.demos.iter().map(|d| d.len).sum()
    }

    /// `data.attrs["total"]` as written (robomimic: total number of samples).
    pub fn total_attr(&self) -> Option<u64> {
        self.inner.total_attr
    }

    /// `data.attrs["env_args"]`, parsed.
    pub fn env_args(&self) -> Option<&serde_json::Value> {
        self.inner.env_args.as_ref()
    }

    /// The environment name from `env_args["env_name"]`.
    pub fn env_name(&self) -> Option<&str> {
        self.env_args()?.get("env_name")?.as_str()
    }

    /// `mask/<name>` lists of demo names.
    pub fn filter_keys(&self) -> &BTreeMap<String, Vec<String>> {
        &self.inner.filter_keys
    }

    /// Indices (into [`Dataset::demos`]) of the demos listed in a filter key.
    pub fn filter(&self, name: &str) -> Result<Vec<usize>> {
        let list = self.inner.filter_keys.get(name).ok_or_else(|| {
            DataError::layout(
                self.path(),
                format!("mask/{name}"),
                format!(
                    "no such filter key (the file has: {})",
                    self.inner
                        .filter_keys
                        .keys()
                        .cloned()
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            )
        })?;
        Ok(self
            .inner
            .demos
            .iter()
            .enumerate()
            .filter(|(_, d)| list.contains(&d.name))
            .map(|(i, _)| i)
            .collect())
    }

    /// Opens a per-frame array of demo `demo` (an index into [`Dataset::demos`]) by its
    /// path inside the demo group: `actions`, `obs/agentview_image`, `next_obs/…`.
    pub fn array(&self, demo: usize, key: &str) -> Result<StoredArray> {
        let info = self.inner.demos.get(demo).ok_or_else(|| {
            DataError::Invalid(format!(
                "{}: demo index {demo} is out of range (the file has {} demos)",
                self.path().display(),
                self.inner.demos.len()
            ))
        })?;
        let key = self.resolve(key);
        match column_slice(&key) {
            Some((base, cols)) => self.sliced(demo, base, cols),
            None => self.stored(demo, info, &key),
        }
    }

    /// The store's array at its own `key` (no key map, no column slice).
    fn stored(&self, demo: usize, info: &DemoInfo, key: &str) -> Result<StoredArray> {
        match &self.inner.store {
            Store::LeRobot(lr) => lr.array(demo, key),
            Store::Hdf5 { file, raw, base } => {
                let full = format!("data/{}/{key}", info.name);
                let ds = file
                    .dataset(&full)
                    .map_err(|_| DataError::layout(self.path(), &full, "no such dataset"))?;
                StoredArray::open(self.path(), &full, ds, raw.clone(), *base)
            }
        }
    }

    /// Columns `cols` of the `[T, D]` array at the file's key `base` (a key map's
    /// `"obs/state[0:3]"`), as `float32 [T, cols.len()]`.
    fn sliced(&self, demo: usize, base: &str, cols: Range<usize>) -> Result<StoredArray> {
        let whole = self.stored(demo, &self.inner.demos[demo], base)?;
        let d = whole.row_len();
        if whole.shape().len() != 2 || cols.end > d || cols.is_empty() {
            return Err(DataError::layout(
                whole.path(),
                whole.key(),
                format!(
                    "the key map takes columns {}:{} of it, but its shape is {:?} (expected [T, D] with D >= {})",
                    cols.start,
                    cols.end,
                    whole.shape(),
                    cols.end
                ),
            ));
        }
        let t = whole.len();
        let key = format!("{}[{}:{}]", whole.key(), cols.start, cols.end);
        let width = cols.len();
        let path = whole.path().to_path_buf();
        Ok(StoredArray::from_rows(
            &path,
            &key,
            crate::array::Dtype::F32,
            vec![t, width],
            "columns of another key",
            Box::new(move |t0, t1| {
                let rows = whole.read_rows_f32(t0, t1)?;
                let mut out = Vec::with_capacity((t1 - t0) * width * 4);
                for r in rows.chunks(d) {
                    for v in &r[cols.clone()] {
                        out.extend_from_slice(&v.to_le_bytes());
                    }
                }
                Ok(out)
            }),
        ))
    }

    /// Whether demo `demo` has an array at `key` (a path inside the demo group).
    pub fn has(&self, demo: usize, key: &str) -> bool {
        self.inner.demos.get(demo).is_some_and(|info| {
            let key = self.resolve(key);
            let key = column_slice(&key).map_or(key.as_ref(), |(base, _)| base);
            match &self.inner.store {
                Store::LeRobot(lr) => lr.has(demo, key),
                Store::Hdf5 { file, .. } => {
                    let full = format!("data/{}/{key}", info.name);
                    file.link_exists(&full) && file.dataset(&full).is_ok()
                }
            }
        })
    }

    /// Keys (`obs/…`, `actions`, …) present in a demo, sorted, with their arrays.
    pub fn arrays(&self, demo: usize) -> Result<Vec<StoredArray>> {
        let info = self
            .inner
            .demos
            .get(demo)
            .ok_or_else(|| DataError::Invalid(format!("demo index {demo} is out of range")))?;
        let keys = match &self.inner.store {
            Store::LeRobot(lr) => lr.keys(),
            Store::Hdf5 { file, .. } => {
                let group_key = format!("data/{}", info.name);
                let group = file
                    .group(&group_key)
                    .map_err(|e| DataError::hdf5(self.path(), &group_key, e))?;
                let mut keys = Vec::new();
                collect_dataset_keys(&group, "", &mut keys);
                keys.sort();
                keys
            }
        };
        // The store's own names, not read through a key map.
        keys.iter().map(|k| self.stored(demo, info, k)).collect()
    }

    /// An integer attribute of a demo group (`num_samples`, `seed`).
    pub fn demo_int_attr(&self, demo: usize, name: &str) -> Option<i64> {
        let info = self.inner.demos.get(demo)?;
        if self.is_lerobot() {
            return match name {
                "num_samples" => Some(info.len as i64),
                "episode_index" => Some(info.number as i64),
                _ => None,
            };
        }
        let group = self
            .hdf5_file()?
            .group(&format!("data/{}", info.name))
            .ok()?;
        group.attr(name).ok()?.read_scalar::<i64>().ok()
    }

    /// A string attribute of a demo group.
    /// With a key map that names the objects, `objects` falls back to them.
    pub fn demo_string_attr(&self, demo: usize, name: &str) -> Option<String> {
        let info = self.inner.demos.get(demo)?;
        let stored = match self.hdf5_file() {
            Some(file) => {
                let group = file.group(&format!("data/{}", info.name)).ok()?;
                group.attr(name).ok().and_then(|a| read_string_attr(&a))
            }
            None if name == "task" => self.tasks_of(demo).and_then(|t| t.first().cloned()),
            None => None,
        };
        match (stored, self.key_map().and_then(|m| m.objects.as_ref())) {
            (None, Some(objects)) if name == "objects" => Some(objects.join(",")),
            (s, _) => s,
        }
    }

    /// The string attribute `name` of every demo group, in [`Dataset::demos`] order, read in
    /// one go (one child process in the `seeker` binary, [`crate::h5::isolated`], rather than
    /// one per demo). No key-map fallback: for attributes a writer of this project stored.
    pub fn demo_string_attrs(&self, name: &str) -> Vec<Option<String>> {
        let demos = &self.inner.demos;
        let Some(file) = self.hdf5_file() else {
            return vec![None; demos.len()];
        };
        // Each demo's answer: `[0]` when it has no such string, else `[1, bytes…]`.
        let answers = crate::h5::isolated(self.path(), || {
            let answers = demos.iter().map(|d| {
                let bytes = file
                    .group(&format!("data/{}", d.name))
                    .ok()
                    .and_then(|g| g.attr(name).ok())
                    .and_then(|a| string_attr_bytes(&a));
                match bytes {
                    Some(b) => [&[1u8][..], &b].concat(),
                    None => vec![0],
                }
            });
            Some(answers.collect())
        })
        .unwrap_or_default();
        (0..demos.len())
            .map(|i| match answers.get(i).map(Vec::as_slice) {
                Some([1, bytes @ ..]) => Some(lossy(bytes).trim_end_matches('\0').to_string()),
                _ => None,
            })
            .collect()
    }

    /// The underlying HDF5 file (for writers that add keys next to it); `None` for a
    /// LeRobot folder.
    pub(crate) fn hdf5_file(&self) -> Option<&hdf5::File> {
        match &self.inner.store {
            Store::Hdf5 { file, .. } => Some(file),
            Store::LeRobot(_) => None,
        }
    }
}

/// `"obs/state[0:3]"` → `("obs/state", 0..3)`: a key map's column slice of a `[T, D]` array.
fn column_slice(key: &str) -> Option<(&str, Range<usize>)> {
    let body = key.strip_suffix(']')?;
    let (base, range) = body.rsplit_once('[')?;
    let (a, b) = range.split_once(':')?;
    let (a, b) = (
        a.trim().parse::<usize>().ok()?,
        b.trim().parse::<usize>().ok()?,
    );
    (a < b && !base.is_empty()).then_some((base, a..b))
}

/// Checks the HDF5 signature before handing the file to libhdf5, so that "not HDF5" and
/// "HDF5 but damaged" get different messages. Returns a plain handle and the user-block size.
fn check_signature(path: &Path) -> Result<(Arc<File>, u64)> {
    let mut f = File::open(path).map_err(|e| DataError::io(path, e))?;
    let len = f.metadata().map_err(|e| DataError::io(path, e))?.len();
    let mut base = 0u64;
    let mut found = false;
    // The signature may sit at 0, 512, 1024, 2048, … (after a user block).
    while base + 8 <= len {
        let mut sig = [0u8; 8];
        use std::io::Seek;
        f.seek(std::io::SeekFrom::Start(base))
            .map_err(|e| DataError::io(path, e))?;
        f.read_exact(&mut sig).map_err(|e| DataError::io(path, e))?;
        if &sig == HDF5_SIGNATURE {
            found = true;
            break;
        }
        base = if base == 0 { 512 } else { base * 2 };
    }
    if !found {
        return Err(DataError::NotHdf5 {
            path: path.to_path_buf(),
            reason: "no HDF5 signature; expected a robomimic .hdf5 file".into(),
        });
    }
    Ok((Arc::new(f), base))
}

fn first_line(s: &str) -> &str {
    s.lines()
        .map(str::trim)
        .find(|l| !l.is_empty())
        .unwrap_or("")
}

/// Checks one demo group; returns its length or every problem in it.
fn check_demo(
    path: &Path,
    key: &str,
    group: &hdf5::Group,
    raw: &File,
) -> std::result::Result<usize, Vec<DataError>> {
    let mut problems = Vec::new();
    let actions_key = format!("{key}/actions");
    let actions = match group.dataset("actions") {
        Ok(a) => a,
        Err(_) => {
            return Err(vec![DataError::layout(
                path,
                &actions_key,
                "missing: every demo needs `actions [T, action_dim]`",
            )])
        }
    };
    let shape = actions.shape();
    if shape.len() != 2 || shape[0] == 0 {
        return Err(vec![DataError::layout(
            path,
            &actions_key,
            format!("expected shape [T, action_dim] with T > 0, found {shape:?}"),
        )]);
    }
    let t = shape[0];
    let dim = shape[1];
    // Read whole below, so a damaged shape must not get that far.
    let esize = actions.dtype().map(|d| d.size()).unwrap_or(8);
    if let Err(e) =
        crate::array::check_declared_size(path, &actions_key, &actions, &shape, raw, esize)
    {
        return Err(vec![e]);
    }
    match actions.read_raw::<f64>() {
        Ok(values) => {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                problems.push(DataError::value(
                    path,
                    &actions_key,
                    format!(
                        "{} at frame {} (dimension {}); actions must be finite",
                        if values[i].is_nan() {
                            "NaN"
                        } else {
                            "infinite value"
                        },
                        i / dim.max(1),
                        i % dim.max(1)
                    ),
                ));
            }
        }
        Err(_) => problems.push(DataError::layout(
            path,
            &actions_key,
            "expected a numeric array",
        )),
    }
    for sub in ["obs", "next_obs"] {
        let Ok(obs) = group.group(sub) else {
            if sub == "obs" {
                problems.push(DataError::layout(
                    path,
                    format!("{key}/obs"),
                    "missing `obs` group",
                ));
            }
            continue;
        };
        let mut keys = Vec::new();
        collect_dataset_keys(&obs, "", &mut keys);
        for k in keys {
            let full = format!("{key}/{sub}/{k}");
            let Ok(ds) = obs.dataset(&k) else { continue };
            if let Err(e) = check_frame_key(path, &full, &ds, t) {
                problems.push(e);
            }
        }
    }
    for k in ["states", "rewards", "dones"] {
        if let Ok(ds) = group.dataset(k) {
            let full = format!("{key}/{k}");
            if let Err(e) = check_frame_key(path, &full, &ds, t) {
                problems.push(e);
            }
        }
    }
    if problems.is_empty() {
        Ok(t)
    } else {
        Err(problems)
    }
}

/// A per-frame key must have T rows; images and depth must have their documented type.
fn check_frame_key(path: &Path, key: &str, ds: &hdf5::Dataset, t: usize) -> Result<()> {
    let shape = ds.shape();
    let dtype = ds
        .dtype()
        .ok()
        .and_then(|d| d.to_descriptor().ok())
        .map(|d| Dtype::from_descriptor(&d))
        .unwrap_or(Dtype::Other);
    if shape.first().copied() != Some(t) {
        return Err(DataError::layout(
            path,
            key,
            format!(
                "has {} frames but `actions` has {t} (shape {shape:?})",
                shape.first().copied().unwrap_or(0)
            ),
        ));
    }
    match KeyKind::of_name(key) {
        KeyKind::Image => {
            if dtype != Dtype::U8 || shape.len() != 4 || shape[3] != 3 {
                return Err(DataError::layout(
                    path,
                    key,
                    format!("expected an image uint8 [T, H, W, 3], found {dtype} {shape:?}"),
                ));
            }
        }
        KeyKind::Depth => {
            let ok_shape = shape.len() == 4 && shape[3] == 1 || shape.len() == 3;
            if !matches!(dtype, Dtype::U16 | Dtype::F32) || !ok_shape {
                return Err(DataError::layout(
                    path,
                    key,
                    format!(
                        "expected depth uint16 (mm) or float32 [T, H, W, 1], found {dtype} {shape:?}"
                    ),
                ));
            }
        }
        KeyKind::LowDim => {}
    }
    Ok(())
}

/// How deep [`collect_dataset_keys`] follows groups: robomimic's keys are one or two deep.
const MAX_GROUP_DEPTH: usize = 16;

/// Every dataset below `group`, as paths relative to it (`agentview_image`, `a/b`). A link
/// back to a group on the way down (a damaged file's cycle) and groups nested deeper than
/// [`MAX_GROUP_DEPTH`] are not followed: such a file would otherwise be walked until memory
/// runs out.
fn collect_dataset_keys(group: &hdf5::Group, prefix: &str, out: &mut Vec<String>) {
    let mut ancestors = Vec::new();
    collect_keys_below(group, prefix, &mut ancestors, out);
}

fn collect_keys_below(
    group: &hdf5::Group,
    prefix: &str,
    ancestors: &mut Vec<hdf5::LocationToken>,
    out: &mut Vec<String>,
) {
    let Ok(token) = group.loc_info().map(|info| info.token) else {
        return;
    };
    if ancestors.contains(&token) || ancestors.len() >= MAX_GROUP_DEPTH {
        return;
    }
    let Ok(names) = group.member_names() else {
        return;
    };
    ancestors.push(token);
    for name in names {
        let rel = if prefix.is_empty() {
            name.clone()
        } else {
            format!("{prefix}/{name}")
        };
        if group.dataset(&name).is_ok() {
            out.push(rel);
        } else if let Ok(sub) = group.group(&name) {
            collect_keys_below(&sub, &rel, ancestors, out);
        }
    }
    ancestors.pop();
}

/// Text as stored, invalid UTF-8 replaced: a damaged file's bytes must not reach a message (or a
/// `&str`) unchecked.
fn lossy(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// Reads a string attribute however h5py stored it (variable-length UTF-8 or ASCII, or
/// fixed-length bytes).
/// Variable-length reads are [`crate::h5::isolated`]: libhdf5 1.10 can corrupt memory or loop
/// on a damaged heap.
pub(crate) fn read_string_attr(attr: &hdf5::Attribute) -> Option<String> {
    let path = PathBuf::from(attr.filename());
    let bytes = crate::h5::isolated(&path, || string_attr_bytes(attr).map(|b| vec![b]))?;
    let text = lossy(bytes.first()?);
    Some(text.trim_end_matches('\0').to_string())
}

/// [`read_string_attr`]'s bytes, read in this process: for use inside
/// [`crate::h5::isolated`].
fn string_attr_bytes(attr: &hdf5::Attribute) -> Option<Vec<u8>> {
    if let Ok(s) = attr.read_scalar::<VarLenUnicode>() {
        return Some(s.as_bytes().to_vec());
    }
    if let Ok(s) = attr.read_scalar::<VarLenAscii>() {
        return Some(s.as_bytes().to_vec());
    }
    attr.read_scalar::<FixedAscii<65536>>()
        .ok()
        .map(|s| s.as_bytes().to_vec())
}

/// Reads `mask/<name>` string lists; a list naming a demo the file lacks is a problem.
fn read_filter_keys(
    path: &Path,
    file: &hdf5::File,
    groups: &[String],
    problems: &mut Vec<DataError>,
) -> BTreeMap<String, Vec<String>> {
    let mut out = BTreeMap::new();
    let Ok(mask) = file.group("mask") else {
        return out;
    };
    let Ok(names) = mask.member_names() else {
        return out;
    };
    for name in names {
        let key = format!("mask/{name}");
        let Ok(ds) = mask.dataset(&name) else {
            continue;
        };
        // A list of demo names: far fewer than a million, whatever a damaged shape says.
        if ds.size() > 1 << 20 {
            problems.push(DataError::layout(
                path,
                &key,
                format!("declares {} names; the file is damaged", ds.size()),
            ));
            continue;
        }
        let list: Option<Vec<String>> = crate::h5::isolated(path, || {
            ds.read_raw::<VarLenUnicode>()
                .map(|v| v.iter().map(|s| s.as_bytes().to_vec()).collect())
                .or_else(|_| {
                    ds.read_raw::<VarLenAscii>()
                        .map(|v| v.iter().map(|s| s.as_bytes().to_vec()).collect())
                })
                .or_else(|_| {
                    ds.read_raw::<FixedAscii<256>>()
                        .map(|v| v.iter().map(|s| s.as_bytes().to_vec()).collect())
                })
                .ok()
        })
        .map(|list| {
            list.iter()
                .map(|s| lossy(s).trim_end_matches('\0').to_string())
                .collect()
        });
        match list {
            Some(list) => {
                if let Some(missing) = list.iter().find(|n| !groups.contains(n)) {
                    problems.push(DataError::layout(
                        path,
                        &key,
                        format!("lists `{missing}`, which is not a demo in data/"),
                    ));
                }
                out.insert(name, list);
            }
            None => problems.push(DataError::layout(
                path,
                &key,
                "expected a list of demo names",
            )),
        }
    }
    out
}
