//! Writing robomimic files, and adding per-frame keys to existing ones.
//!
//! Both are atomic: output goes to a temporary file next to the target and is renamed into
//! place on success, so a crash or Ctrl-C leaves either the old file or the complete new one.
//!
//! - [`DatasetWriter`] creates a new dataset (simulator collection, conversions).
//! - [`KeyWriter`] adds keys such as `obs/seeker_box` for every demo, either into a sidecar
//!   file with the same `data/demo_<i>` structure (the default: the source is never
//!   touched), or into the dataset itself. In place, the file is first copied (a reflink
//!   where the filesystem has them), the copy is changed and renamed over the original:
//!   libhdf5 1.10 has no journal, and a process killed while it writes into a file can leave
//!   that file unreadable, so we never write into the only copy of a user's data.
//!
//! Images are stored one frame per chunk (`[1, H, W, 3]`), gzip level 4 by default (h5py's
//! default level), so a random frame costs one chunk; h5py's automatic chunks for a
//! 240×240 image span several frames and split each frame, which is slower to read at
//! random.

use std::path::{Path, PathBuf};

use hdf5::types::{FixedAscii, VarLenUnicode};

use crate::array::{Dtype, Element};
use crate::atomic::TempPath;
use crate::error::{DataError, Result};
use crate::robomimic::{Dataset, DemoInfo, KeyKind};

/// How a written array is compressed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    None,
    /// zlib/gzip at a level 0–9.
    Gzip(u8),
    Lzf,
}

/// Storage options for written arrays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WriteOptions {
    /// For images and depth (one frame per chunk).
    pub image_compression: Compression,
    /// For low-dimensional keys.
    pub lowdim_compression: Compression,
}

impl Default for WriteOptions {
    fn default() -> Self {
        WriteOptions {
            image_compression: Compression::Gzip(4),
            lowdim_compression: Compression::None,
        }
    }
}

/// Writes one array `data` of `shape` at `key` (may contain `/`) below `group`.
fn write_array<T: Element>(
    path: &Path,
    group: &hdf5::Group,
    group_key: &str,
    key: &str,
    shape: &[usize],
    data: &[T],
    opts: &WriteOptions,
) -> Result<()> {
    let full = format!("{group_key}/{key}");
    let expected: usize = shape.iter().product();
    if shape.is_empty() || expected != data.len() {
        return Err(DataError::Invalid(format!(
            "{}: {full}: {} values do not fill shape {shape:?}",
            path.display(),
            data.len()
        )));
    }
    if let Some(i) = data.iter().position(|v| !v.is_finite()) {
        let row = shape.iter().skip(1).product::<usize>().max(1);
        return Err(DataError::value(
            path,
            &full,
            format!(
                "non-finite value at frame {} (element {}); refusing to write it",
                i / row,
                i % row
            ),
        ));
    }
    // Intermediate groups (`obs` in `obs/agentview_image`).
    let mut parent = group.clone();
    let mut parts: Vec<&str> = key.split('/').filter(|p| !p.is_empty()).collect();
    let leaf = parts
        .pop()
        .ok_or_else(|| DataError::Invalid(format!("empty key under {group_key}")))?;
    for p in parts {
        parent = match parent.group(p) {
            Ok(g) => g,
            Err(_) => parent
                .create_group(p)
                .map_err(|e| DataError::hdf5(path, &full, e))?,
        };
    }
    let view = ndarray::ArrayViewD::from_shape(ndarray::IxDyn(shape), data)
        .map_err(|e| DataError::Invalid(format!("{full}: {e}")))?;
    let is_frame_image =
        matches!(KeyKind::of_name(key), KeyKind::Image | KeyKind::Depth) && shape.len() >= 3;
    let compression = if is_frame_image {
        opts.image_compression
    } else {
        opts.lowdim_compression
    };
    let mut builder = parent.new_dataset_builder().with_data(&view);
    if is_frame_image || compression != Compression::None {
        let mut chunk = shape.to_vec();
        if is_frame_image {
            chunk[0] = 1;
        }
        builder = builder.chunk(chunk);
    }
    builder = match compression {
        Compression::None => builder,
        Compression::Gzip(level) => {
            let b = if T::DTYPE.size() > 1 {
                builder.shuffle()
            } else {
                builder
            };
            b.deflate(level.min(9))
        }
        Compression::Lzf => builder.lzf(),
    };
    builder
        .create(leaf)
        .map_err(|e| DataError::hdf5(path, &full, e))?;
    Ok(())
}

fn write_string_attr(path: &Path, loc: &hdf5::Location, name: &str, value: &str) -> Result<()> {
    let v: VarLenUnicode = value
        .parse()
        .map_err(|e| DataError::Invalid(format!("attribute {name}: {e:?}")))?;
    loc.new_attr::<VarLenUnicode>()
        .create(name)
        .and_then(|a| a.write_scalar(&v))
        .map_err(|e| DataError::hdf5(path, format!("attrs[{name}]"), e))
}

fn write_int_attr(path: &Path, loc: &hdf5::Location, name: &str, value: i64) -> Result<()> {
    if loc.attr(name).is_ok() {
        loc.delete_attr(name)
            .map_err(|e| DataError::hdf5(path, format!("attrs[{name}]"), e))?;
    }
    loc.new_attr::<i64>()
        .create(name)
        .and_then(|a| a.write_scalar(&value))
        .map_err(|e| DataError::hdf5(path, format!("attrs[{name}]"), e))
}

fn create_h5(path: &Path) -> Result<hdf5::File> {
    crate::h5::open(path, hdf5::OpenMode::Create).map_err(|e| DataError::hdf5(path, "/", e))
}

fn close_h5(path: &Path, file: hdf5::File) -> Result<()> {
    file.flush().map_err(|e| DataError::hdf5(path, "/", e))?;
    file.close().map_err(|e| DataError::hdf5(path, "/", e))
}

/// Creates a new robomimic dataset, atomically.
pub struct DatasetWriter {
    temp: TempPath,
    file: hdf5::File,
    data: hdf5::Group,
    opts: WriteOptions,
    total: u64,
    names: Vec<String>,
}

impl DatasetWriter {
    /// Starts `path` (not visible until [`DatasetWriter::finish`]); `env_args` is stored as
    /// the JSON string `data.attrs["env_args"]`.
    pub fn create(path: &Path, env_args: &serde_json::Value, opts: WriteOptions) -> Result<Self> {
        let temp = TempPath::new(path)?;
        let file = create_h5(temp.path())?;
        let data = file
            .create_group("data")
            .map_err(|e| DataError::hdf5(temp.path(), "data", e))?;
        write_string_attr(temp.path(), &data, "env_args", &env_args.to_string())?;
        Ok(DatasetWriter {
            temp,
            file,
            data,
            opts,
            total: 0,
            names: Vec::new(),
        })
    }

    /// Starts the next demo, `demo_<n>` with n the number of demos written so far.
    pub fn demo(&mut self) -> Result<DemoWriter<'_>> {
        let name = format!("demo_{}", self.names.len());
        let group = self
            .data
            .create_group(&name)
            .map_err(|e| DataError::hdf5(self.temp.path(), format!("data/{name}"), e))?;
        Ok(DemoWriter {
            writer: self,
            group,
            name,
            len: None,
        })
    }

    /// Writes `mask/<name>` listing demo names.
    pub fn filter_key(&mut self, name: &str, demos: &[String]) -> Result<()> {
        let path = self.temp.path().to_path_buf();
        let key = format!("mask/{name}");
        for d in demos {
            if !self.names.contains(d) {
                return Err(DataError::Invalid(format!(
                    "{key}: `{d}` is not a written demo"
                )));
            }
        }
        let values: Vec<FixedAscii<64>> = demos
            .iter()
            .map(|d| FixedAscii::from_ascii(d.as_bytes()))
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| DataError::Invalid(format!("{key}: {e:?}")))?;
        let mask = match self.file.group("mask") {
            Ok(g) => g,
            Err(_) => self
                .file
                .create_group("mask")
                .map_err(|e| DataError::hdf5(&path, "mask", e))?,
        };
        mask.new_dataset_builder()
            .with_data(&values)
            .create(name)
            .map_err(|e| DataError::hdf5(&path, &key, e))?;
        Ok(())
    }

    /// Demos written so far.
    pub fn demos_written(&self) -> usize {
        self.names.len()
    }

    /// Writes `data.attrs["total"]`, closes the file and renames it into place.
    pub fn finish(self) -> Result<PathBuf> {
        let path = self.temp.path().to_path_buf();
        write_int_attr(&path, &self.data, "total", self.total as i64)?;
        drop(self.data);
        close_h5(&path, self.file)?;
        let target = self.temp.target().to_path_buf();
        self.temp.commit()?;
        Ok(target)
    }
}

/// One demo being written; every key must have the same number of frames as `actions`.
pub struct DemoWriter<'a> {
    writer: &'a mut DatasetWriter,
    group: hdf5::Group,
    name: String,
    len: Option<usize>,
}

impl DemoWriter<'_> {
    /// Writes `key` (`actions`, `states`, `obs/agentview_image`, …) of `shape` `[T, ...]`.
    pub fn write<T: Element>(&mut self, key: &str, shape: &[usize], data: &[T]) -> Result<()> {
        let path = self.writer.temp.path().to_path_buf();
        let group_key = format!("data/{}", self.name);
        let t = shape.first().copied().unwrap_or(0);
        match self.len {
            Some(len) if len != t => {
                return Err(DataError::layout(
                    &path,
                    format!("{group_key}/{key}"),
                    format!("has {t} frames but earlier keys of this demo have {len}"),
                ))
            }
            _ => self.len = Some(t),
        }
        if KeyKind::of_name(key) == KeyKind::Image
            && (T::DTYPE != Dtype::U8 || shape.len() != 4 || shape[3] != 3)
        {
            return Err(DataError::layout(
                &path,
                format!("{group_key}/{key}"),
                format!(
                    "expected an image uint8 [T, H, W, 3], got {} {shape:?}",
                    T::DTYPE
                ),
            ));
        }
        write_array(
            &path,
            &self.group,
            &group_key,
            key,
            shape,
            data,
            &self.writer.opts,
        )
    }

    /// Sets an integer attribute of the demo group (e.g. the `seed` it was collected with).
    pub fn int_attr(&mut self, name: &str, value: i64) -> Result<()> {
        write_int_attr(self.writer.temp.path(), &self.group, name, value)
    }

    /// Sets a string attribute of the demo group.
    pub fn string_attr(&mut self, name: &str, value: &str) -> Result<()> {
        write_string_attr(self.writer.temp.path(), &self.group, name, value)
    }

    /// Copies every per-frame key of demo `demo` of `source` (merging datasets).
    pub fn copy_from(&mut self, source: &Dataset, demo: usize) -> Result<()> {
        self.copy_from_except(source, demo, &|_| false)
    }

    /// [`DemoWriter::copy_from`] without the keys (`obs/agentview_image`, …) `skip` names.
    pub fn copy_from_except(
        &mut self,
        source: &Dataset,
        demo: usize,
        skip: &dyn Fn(&str) -> bool,
    ) -> Result<()> {
        fn copy<T: Element>(
            w: &mut DemoWriter<'_>,
            a: &crate::StoredArray,
            key: &str,
        ) -> Result<()> {
            w.write(key, a.shape(), &a.read_rows::<T>(0, a.len())?)
        }
        for a in source.arrays(demo)? {
            let key = a.key().splitn(3, '/').nth(2).unwrap_or(a.key()).to_string();
            if skip(&key) {
                continue;
            }
            match a.dtype() {
                Dtype::U8 => copy::<u8>(self, &a, &key)?,
                Dtype::U16 => copy::<u16>(self, &a, &key)?,
                Dtype::U32 => copy::<u32>(self, &a, &key)?,
                Dtype::U64 => copy::<u64>(self, &a, &key)?,
                Dtype::I8 => copy::<i8>(self, &a, &key)?,
                Dtype::I16 => copy::<i16>(self, &a, &key)?,
                Dtype::I32 => copy::<i32>(self, &a, &key)?,
                Dtype::I64 => copy::<i64>(self, &a, &key)?,
                Dtype::F32 => copy::<f32>(self, &a, &key)?,
                Dtype::F64 => copy::<f64>(self, &a, &key)?,
                Dtype::Other => {
                    return Err(DataError::layout(
                        source.path(),
                        a.key(),
                        "cannot copy a non-numeric array",
                    ))
                }
            }
        }
        Ok(())
    }

    /// Sets `num_samples`; the demo must have `actions`.
    pub fn finish(self) -> Result<()> {
        let path = self.writer.temp.path().to_path_buf();
        let key = format!("data/{}", self.name);
        if self.group.dataset("actions").is_err() {
            return Err(DataError::layout(
                &path,
                format!("{key}/actions"),
                "a demo needs actions",
            ));
        }
        let len = self.len.unwrap_or(0);
        write_int_attr(&path, &self.group, "num_samples", len as i64)?;
        self.writer.total += len as u64;
        self.writer.names.push(self.name);
        Ok(())
    }
}

/// Where [`KeyWriter`] puts new keys.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum KeyTarget {
    /// A new file with the source's `data/demo_<i>` groups and only the new keys.
    Sidecar(PathBuf),
    /// The source dataset itself (copied, changed, renamed over it).
    InPlace,
}

/// Adds per-frame keys for the demos of an existing dataset.
pub struct KeyWriter {
    temp: TempPath,
    file: hdf5::File,
    demos: Vec<DemoInfo>,
    opts: WriteOptions,
    overwrite: bool,
}

impl KeyWriter {
    /// Starts writing keys for `source`'s demos to `target`. With `overwrite` false, a key
    /// that already exists is an error rather than replaced.
    pub fn new(
        source: &Dataset,
        target: KeyTarget,
        overwrite: bool,
        opts: WriteOptions,
    ) -> Result<Self> {
        let demos = source.demos().to_vec();
        let (temp, file) = match target {
            KeyTarget::Sidecar(out) => {
                if out == source.path() {
                    return Err(DataError::Invalid(format!(
                        "{}: a sidecar cannot be the dataset itself; use in-place writing",
                        out.display()
                    )));
                }
                let temp = TempPath::new(&out)?;
                let file = create_h5(temp.path())?;
                let data = file
                    .create_group("data")
                    .map_err(|e| DataError::hdf5(temp.path(), "data", e))?;
                let total: usize = demos.iter().map(|d| d.len).sum();
                write_int_attr(temp.path(), &data, "total", total as i64)?;
                let src = source
                    .path()
                    .canonicalize()
                    .unwrap_or_else(|_| source.path().to_path_buf());
                write_string_attr(temp.path(), &data, "seeker_source", &src.to_string_lossy())?;
                for d in &demos {
                    let g = data
                        .create_group(&d.name)
                        .map_err(|e| DataError::hdf5(temp.path(), format!("data/{}", d.name), e))?;
                    write_int_attr(temp.path(), &g, "num_samples", d.len as i64)?;
                }
                drop(data);
                (temp, file)
            }
            KeyTarget::InPlace => {
                let Some(h5) = source.hdf5_file() else {
                    return Err(DataError::layout(
                        source.path(),
                        "/",
                        "a LeRobot folder is not written into: give a sidecar file (--out R.hdf5)",
                    ));
                };
                let temp = TempPath::new(source.path())?;
                // Make sure what we copy is on disk as libhdf5 sees it.
                h5.flush()
                    .map_err(|e| DataError::hdf5(source.path(), "/", e))?;
                std::fs::copy(source.path(), temp.path())
                    .map_err(|e| DataError::io(temp.path(), e))?;
                let file = crate::h5::open(temp.path(), hdf5::OpenMode::ReadWrite)
                    .map_err(|e| DataError::hdf5(temp.path(), "/", e))?;
                (temp, file)
            }
        };
        Ok(KeyWriter {
            temp,
            file,
            demos,
            opts,
            overwrite,
        })
    }

    /// Writes `key` for demo `demo` (index into the source's demo list); `shape[0]` must
    /// be that demo's length.
    pub fn write<T: Element>(
        &mut self,
        demo: usize,
        key: &str,
        shape: &[usize],
        data: &[T],
    ) -> Result<()> {
        let path = self.temp.path().to_path_buf();
        let info = self.demo_info(demo)?.clone();
        let group_key = format!("data/{}", info.name);
        let full = format!("{group_key}/{key}");
        if shape.first().copied() != Some(info.len) {
            return Err(DataError::layout(
                &path,
                &full,
                format!(
                    "expected {} frames (the demo's length), got shape {shape:?}",
                    info.len
                ),
            ));
        }
        let group = self
            .file
            .group(&group_key)
            .map_err(|e| DataError::hdf5(&path, &group_key, e))?;
        if self.file.link_exists(&full) {
            if !self.overwrite {
                return Err(DataError::layout(
                    &path,
                    &full,
                    "already exists (pass overwrite to replace it)",
                ));
            }
            self.file
                .unlink(&full)
                .map_err(|e| DataError::hdf5(&path, &full, e))?;
        }
        write_array(&path, &group, &group_key, key, shape, data, &self.opts)
    }

    /// Removes `key` of demo `demo` if it exists (a key an earlier writer left that the new
    /// content does not have); returns whether there was one.
    pub fn remove(&mut self, demo: usize, key: &str) -> Result<bool> {
        let path = self.temp.path().to_path_buf();
        let info = self.demo_info(demo)?.clone();
        let full = format!("data/{}/{key}", info.name);
        if !self.file.link_exists(&full) {
            return Ok(false);
        }
        self.file
            .unlink(&full)
            .map_err(|e| DataError::hdf5(&path, &full, e))?;
        Ok(true)
    }

    fn demo_info(&self, demo: usize) -> Result<&DemoInfo> {
        self.demos.get(demo).ok_or_else(|| {
            DataError::Invalid(format!(
                "demo index {demo} is out of range ({} demos)",
                self.demos.len()
            ))
        })
    }

    /// Sets a string attribute on demo `demo`'s group (replacing an existing one).
    pub fn string_attr(&mut self, demo: usize, name: &str, value: &str) -> Result<()> {
        let path = self.temp.path().to_path_buf();
        let info = self.demo_info(demo)?.clone();
        let group_key = format!("data/{}", info.name);
        let group = self
            .file
            .group(&group_key)
            .map_err(|e| DataError::hdf5(&path, &group_key, e))?;
        if group.attr(name).is_ok() {
            group
                .delete_attr(name)
                .map_err(|e| DataError::hdf5(&path, format!("{group_key}.attrs[{name}]"), e))?;
        }
        write_string_attr(&path, &group, name, value)
    }

    /// Closes and renames into place; returns the final path.
    pub fn commit(self) -> Result<PathBuf> {
        let path = self.temp.path().to_path_buf();
        close_h5(&path, self.file)?;
        let target = self.temp.target().to_path_buf();
        self.temp.commit()?;
        Ok(target)
    }
}
