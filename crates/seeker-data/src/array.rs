//! One array of a dataset (`actions`, `obs/agentview_image`, …), read lazily by frames.
//!
//! Every per-frame array of a robomimic file has time as its first axis. Training reads a
//! few consecutive frames at random places, so this type reads row ranges `[t0, t1)` and
//! never the whole array. Three paths, chosen once when the array is opened:
//!
//! - **chunked + gzip / lzf / shuffle** (what h5py and robomimic write): the chunks a read
//!   touches are located once through HDF5 (`H5Dget_chunk_info_by_coord`), their raw bytes
//!   are read straight from the file with `pread`, decompressed with libdeflate (or LZF),
//!   and copied into place. Only the index look-up takes HDF5's global lock, so several
//!   threads read one file at once, and libdeflate inflates about twice as fast as the zlib
//!   inside libhdf5.
//! - **contiguous, unfiltered**: the rows are one `pread` at the dataset's file offset.
//! - **anything else** (big-endian data, checksums, other filters, compact storage):
//!   HDF5's own hyperslab read, under its lock. Correct, just slower.

use std::collections::HashMap;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

use hdf5::filters::Filter;
use hdf5::types::{FloatSize, IntSize, TypeDescriptor};

use crate::error::{DataError, Result};

/// Element type of a stored array.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dtype {
    U8,
    U16,
    U32,
    U64,
    I8,
    I16,
    I32,
    I64,
    F32,
    F64,
    /// Anything else (booleans, strings, compounds): listed by `inspect`, not readable as
    /// frames.
    Other,
}

impl Dtype {
    /// Size of one element in bytes (0 for `Other`).
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 | Dtype::I8 => 1,
            Dtype::U16 | Dtype::I16 => 2,
            Dtype::U32 | Dtype::I32 | Dtype::F32 => 4,
            Dtype::U64 | Dtype::I64 | Dtype::F64 => 8,
            Dtype::Other => 0,
        }
    }

    /// The NumPy name (`uint8`, `float32`, …), as users know them from h5py.
    pub fn name(self) -> &'static str {
        match self {
            Dtype::U8 => "uint8",
            Dtype::U16 => "uint16",
            Dtype::U32 => "uint32",
            Dtype::U64 => "uint64",
            Dtype::I8 => "int8",
            Dtype::I16 => "int16",
            Dtype::I32 => "int32",
            Dtype::I64 => "int64",
            Dtype::F32 => "float32",
            Dtype::F64 => "float64",
            Dtype::Other => "other",
        }
    }

    /// Whether values of this type are numbers that convert to `f32` for low-dim inputs.
    pub fn is_numeric(self) -> bool {
        self != Dtype::Other
    }

    pub(crate) fn from_descriptor(d: &TypeDescriptor) -> Dtype {
        match d {
            TypeDescriptor::Unsigned(IntSize::U1) => Dtype::U8,
            TypeDescriptor::Unsigned(IntSize::U2) => Dtype::U16,
            TypeDescriptor::Unsigned(IntSize::U4) => Dtype::U32,
            TypeDescriptor::Unsigned(IntSize::U8) => Dtype::U64,
            TypeDescriptor::Integer(IntSize::U1) => Dtype::I8,
            TypeDescriptor::Integer(IntSize::U2) => Dtype::I16,
            TypeDescriptor::Integer(IntSize::U4) => Dtype::I32,
            TypeDescriptor::Integer(IntSize::U8) => Dtype::I64,
            TypeDescriptor::Float(FloatSize::U4) => Dtype::F32,
            TypeDescriptor::Float(FloatSize::U8) => Dtype::F64,
            _ => Dtype::Other,
        }
    }
}

/// Serialised by its NumPy name, as `inspect --json` shows it.
impl serde::Serialize for Dtype {
    fn serialize<S: serde::Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl std::fmt::Display for Dtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// A Rust element type that a stored array can be read into without conversion.
pub trait Element: bytemuck::Pod + hdf5::H5Type + Default + Send + Sync {
    const DTYPE: Dtype;
    /// Widening (or for 64-bit types, rounding) conversion for low-dimensional inputs.
    fn to_f32(self) -> f32;
    /// False for NaN and infinities (integers are always finite).
    fn is_finite(self) -> bool;
}

macro_rules! element {
    ($t:ty, $d:expr, $finite:expr) => {
        impl Element for $t {
            const DTYPE: Dtype = $d;
            fn to_f32(self) -> f32 {
                self as f32
            }
            fn is_finite(self) -> bool {
                let f: fn($t) -> bool = $finite;
                f(self)
            }
        }
    };
}
element!(u8, Dtype::U8, |_| true);
element!(u16, Dtype::U16, |_| true);
element!(u32, Dtype::U32, |_| true);
element!(u64, Dtype::U64, |_| true);
element!(i8, Dtype::I8, |_| true);
element!(i16, Dtype::I16, |_| true);
element!(i32, Dtype::I32, |_| true);
element!(i64, Dtype::I64, |_| true);
element!(f32, Dtype::F32, f32::is_finite);
element!(f64, Dtype::F64, f64::is_finite);

/// How the bytes of an array are read (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ReadPath {
    /// Raw chunks read with `pread` and decoded here.
    DirectChunks,
    /// One `pread` at the contiguous dataset's offset.
    DirectContiguous,
    /// HDF5's own hyperslab read.
    Hdf5,
    /// Rows held or produced outside HDF5: a LeRobot dataset's parquet columns (in memory)
    /// and video frames (decoded by ffmpeg on demand), or a column slice through a key map.
    Memory,
}

/// One step of a chunk's filter pipeline that we undo ourselves.
#[derive(Clone, Copy, Debug)]
enum Step {
    Deflate,
    Shuffle,
    Lzf,
}

/// Where one chunk's bytes are in the file.
#[derive(Clone, Copy, Debug)]
struct ChunkLoc {
    addr: u64,
    size: u64,
    filter_mask: u32,
}

/// What the direct chunk path needs to know about an array.
#[derive(Debug)]
struct ChunkedLayout {
    chunk: Vec<usize>,
    steps: Vec<Step>,
    /// Bytes before HDF5's address 0 (the user block).
    base: u64,
    /// Chunk locations looked up so far, by linear chunk index.
    index: RwLock<HashMap<u64, Option<ChunkLoc>>>,
}

/// How many times its stored bytes an array may declare: zlib's ceiling is about 1 032 to 1
/// (LZF's is far lower), so a file of honest compressed data stays under it.
const MAX_EXPANSION: u64 = 1100;
/// Declared bytes allowed beyond that: small arrays, fill values of unwritten chunks.
const SLACK_BYTES: u64 = 64 << 20;

/// Bytes of `dims` elements of `esize` bytes; `None` if that overflows.
fn bytes_of(dims: &[usize], esize: usize) -> Option<u64> {
    dims.iter()
        .try_fold(esize.max(1) as u64, |n, &d| n.checked_mul(d as u64))
}

/// The most bytes `stored` bytes of an honest file decode to: [`MAX_EXPANSION`] times them
/// plus [`SLACK_BYTES`].
fn most_bytes_from(stored: u64) -> u64 {
    stored
        .saturating_mul(MAX_EXPANSION)
        .saturating_add(SLACK_BYTES)
}

/// Refuses, before anything is allocated, an array whose declared shape its file cannot hold:
/// a size that overflows, more than [`MAX_EXPANSION`] times its stored bytes, or contiguous
/// data that runs past the end of the file. Damaged and hostile files declare such shapes
/// (a flipped bit in a dimension), and reading them would ask for exabytes.
pub(crate) fn check_declared_size(
    path: &Path,
    key: &str,
    ds: &hdf5::Dataset,
    shape: &[usize],
    raw: &File,
    esize: usize,
) -> Result<()> {
    let Some(declared) = bytes_of(shape, esize) else {
        return Err(DataError::layout(
            path,
            key,
            format!("declares shape {shape:?}, whose size in bytes overflows; the file is damaged"),
        ));
    };
    let stored = ds.storage_size();
    if declared > most_bytes_from(stored) {
        return Err(DataError::layout(
            path,
            key,
            format!(
                "declares shape {shape:?} ({declared} bytes) but stores {stored} bytes; the file is damaged"
            ),
        ));
    }
    if let (Some(off), Ok(meta)) = (ds.offset(), raw.metadata()) {
        if ds.filters().is_empty() && off.saturating_add(declared) > meta.len() && declared > 0 {
            return Err(DataError::NotHdf5 {
                path: path.to_path_buf(),
                reason: format!(
                    "{key}: data ends early, the file is truncated ({declared} bytes at offset {off}, file of {})",
                    meta.len()
                ),
            });
        }
    }
    Ok(())
}

/// Refuses, before a chunk buffer is allocated, chunks whose decoded size the file cannot
/// hold: a size that overflows, or more than [`MAX_EXPANSION`] times the array's stored bytes
/// (plus [`SLACK_BYTES`]). An honest chunk decodes from bytes stored in the file; a damaged
/// chunk dimension asks for gigabytes per chunk of a small array.
fn check_chunk_size(
    path: &Path,
    key: &str,
    ds: &hdf5::Dataset,
    chunk: &[usize],
    esize: usize,
) -> Result<()> {
    let bytes = bytes_of(chunk, esize);
    let stored = ds.storage_size();
    match bytes {
        Some(bytes) if bytes <= most_bytes_from(stored) => Ok(()),
        _ => Err(DataError::layout(
            path,
            key,
            format!(
                "declares chunks of {chunk:?} ({} bytes each) but stores {stored} bytes; the file is damaged",
                bytes.map_or("overflowing".to_string(), |b| b.to_string())
            ),
        )),
    }
}

/// A per-frame array in an HDF5 file, read by row ranges.
#[derive(Clone, Debug)]
pub struct StoredArray {
    inner: Arc<Inner>,
}

/// Where the rows of a [`ReadPath::Memory`] array come from: frames `[t0, t1)` as
/// little-endian bytes of the array's dtype, `(t1 - t0) * row_len * size` of them.
pub(crate) type RowSource = Box<dyn Fn(usize, usize) -> Result<Vec<u8>> + Send + Sync>;

struct Memory(RowSource);

impl std::fmt::Debug for Memory {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Memory(..)")
    }
}

#[derive(Debug)]
struct Inner {
    path: PathBuf,
    key: String,
    /// `None` for [`ReadPath::Memory`].
    ds: Option<hdf5::Dataset>,
    raw: Option<Arc<File>>,
    memory: Option<Memory>,
    dtype: Dtype,
    shape: Vec<usize>,
    path_kind: ReadPath,
    chunked: Option<ChunkedLayout>,
    contiguous_offset: Option<u64>,
    compression: String,
    chunk_shape: Option<Vec<usize>>,
}

impl StoredArray {
    /// Opens `ds` (HDF5 path `key` in the file at `path`); `raw` is a plain handle on the same
    /// file and `base` its user-block size.
    pub(crate) fn open(
        path: &Path,
        key: &str,
        ds: hdf5::Dataset,
        raw: Arc<File>,
        base: u64,
    ) -> Result<Self> {
        let dtype_h5 = ds.dtype().map_err(|e| DataError::hdf5(path, key, e))?;
        let dtype = dtype_h5
            .to_descriptor()
            .map(|d| Dtype::from_descriptor(&d))
            .unwrap_or(Dtype::Other);
        let little_endian = matches!(
            dtype_h5.byte_order(),
            hdf5::datatype::ByteOrder::LittleEndian | hdf5::datatype::ByteOrder::None
        );
        let shape = ds.shape();
        check_declared_size(path, key, &ds, &shape, &raw, dtype_h5.size())?;
        let filters = ds.filters();
        let compression = describe_filters(&filters);
        let chunk_shape = ds.chunk();
        if let Some(chunk) = &chunk_shape {
            check_chunk_size(path, key, &ds, chunk, dtype_h5.size())?;
        }

        let mut path_kind = ReadPath::Hdf5;
        let mut chunked = None;
        let mut contiguous_offset = None;
        if dtype != Dtype::Other && little_endian && !shape.is_empty() {
            if let Some(chunk) = chunk_shape.clone() {
                if let Some(steps) = direct_steps(&filters) {
                    if chunk.len() == shape.len() && chunk.iter().all(|&c| c > 0) {
                        path_kind = ReadPath::DirectChunks;
                        chunked = Some(ChunkedLayout {
                            chunk,
                            steps,
                            base: chunk_address_base(base),
                            index: RwLock::new(HashMap::new()),
                        });
                    }
                }
            } else if filters.is_empty() {
                if let Some(off) = ds.offset() {
                    path_kind = ReadPath::DirectContiguous;
                    // H5Dget_offset already counts the user block.
                    contiguous_offset = Some(off);
                }
            }
        }
        Ok(StoredArray {
            inner: Arc::new(Inner {
                path: path.to_path_buf(),
                key: key.to_string(),
                ds: Some(ds),
                raw: Some(raw),
                memory: None,
                dtype,
                shape,
                path_kind,
                chunked,
                contiguous_offset,
                compression,
                chunk_shape,
            }),
        })
    }

    /// An array whose rows `rows(t0, t1)` produces (see [`RowSource`]); `key` names it in
    /// errors as an HDF5 path would, `path` is the file or folder it comes from.
    /// `storage` says in words how the rows are stored (`inspect` shows it).
    pub(crate) fn from_rows(
        path: &Path,
        key: &str,
        dtype: Dtype,
        shape: Vec<usize>,
        storage: &str,
        rows: RowSource,
    ) -> StoredArray {
        StoredArray {
            inner: Arc::new(Inner {
                path: path.to_path_buf(),
                key: key.to_string(),
                ds: None,
                raw: None,
                memory: Some(Memory(rows)),
                dtype,
                shape,
                path_kind: ReadPath::Memory,
                chunked: None,
                contiguous_offset: None,
                compression: storage.into(),
                chunk_shape: None,
            }),
        }
    }

    /// An array held in memory: `bytes` are all its rows, little-endian.
    pub(crate) fn from_bytes(
        path: &Path,
        key: &str,
        dtype: Dtype,
        shape: Vec<usize>,
        storage: &str,
        bytes: Arc<Vec<u8>>,
    ) -> StoredArray {
        let row_bytes = shape.iter().skip(1).product::<usize>() * dtype.size();
        StoredArray::from_rows(
            path,
            key,
            dtype,
            shape,
            storage,
            Box::new(move |t0, t1| Ok(bytes[t0 * row_bytes..t1 * row_bytes].to_vec())),
        )
    }

    /// HDF5 path of the array inside its file, e.g. `data/demo_0/obs/agentview_image`.
    pub fn key(&self) -> &str {
        &self.inner.key
    }

    /// The file it lives in.
    pub fn path(&self) -> &Path {
        &self.inner.path
    }

    pub fn dtype(&self) -> Dtype {
        self.inner.dtype
    }

    /// Full shape; the first axis is time.
    pub fn shape(&self) -> &[usize] {
        &self.inner.shape
    }

    /// Number of frames (the first axis), 0 for a scalar.
    pub fn len(&self) -> usize {
        self.inner.shape.first().copied().unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Elements in one frame (product of the non-time axes).
    pub fn row_len(&self) -> usize {
        self.inner.shape.iter().skip(1).product()
    }

    /// Which read path this array uses.
    pub fn read_path(&self) -> ReadPath {
        self.inner.path_kind
    }

    /// The filter pipeline in words (`gzip(4)+shuffle`, `lzf`, `none`).
    pub fn compression(&self) -> &str {
        &self.inner.compression
    }

    /// Chunk shape, or `None` for contiguous or compact storage.
    pub fn chunk_shape(&self) -> Option<&[usize]> {
        self.inner.chunk_shape.as_deref()
    }

    /// Reads frames `[t0, t1)` as their stored type `T`: `[(t1 - t0) * row_len]`, row-major.
    pub fn read_rows<T: Element>(&self, t0: usize, t1: usize) -> Result<Vec<T>> {
        let inner = &*self.inner;
        if T::DTYPE != inner.dtype {
            return Err(DataError::layout(
                &inner.path,
                &inner.key,
                format!(
                    "expected dtype {}, found {} with shape {:?}",
                    T::DTYPE,
                    inner.dtype,
                    inner.shape
                ),
            ));
        }
        if t0 > t1 || t1 > self.len() {
            return Err(DataError::Invalid(format!(
                "{}: {}: frames {t0}..{t1} are outside 0..{}",
                inner.path.display(),
                inner.key,
                self.len()
            )));
        }
        let mut out = vec![T::default(); (t1 - t0) * self.row_len()];
        if out.is_empty() {
            return Ok(out);
        }
        match inner.path_kind {
            ReadPath::DirectChunks => {
                let bytes = bytemuck::cast_slice_mut::<T, u8>(&mut out);
                if !self.read_chunks_into(t0, t1, bytes)? {
                    return self.read_rows_hdf5(t0, t1);
                }
            }
            ReadPath::DirectContiguous => {
                let off = inner.contiguous_offset.unwrap_or(0);
                let row_bytes = (self.row_len() * inner.dtype.size()) as u64;
                let bytes = bytemuck::cast_slice_mut::<T, u8>(&mut out);
                let raw = inner.raw.as_ref().ok_or_else(|| self.no_file())?;
                raw.read_exact_at(bytes, off + t0 as u64 * row_bytes)
                    .map_err(|e| self.truncated(e))?;
            }
            ReadPath::Hdf5 => return self.read_rows_hdf5(t0, t1),
            ReadPath::Memory => {
                let source = inner.memory.as_ref().ok_or_else(|| self.no_file())?;
                let produced = (source.0)(t0, t1)?;
                let bytes = bytemuck::cast_slice_mut::<T, u8>(&mut out);
                if produced.len() != bytes.len() {
                    return Err(DataError::Invalid(format!(
                        "{}: {}: frames {t0}..{t1} came back as {} bytes, expected {}",
                        inner.path.display(),
                        inner.key,
                        produced.len(),
                        bytes.len()
                    )));
                }
                bytes.copy_from_slice(&produced);
            }
        }
        Ok(out)
    }

    /// Reads frames `[t0, t1)` of any numeric type, converted to `f32`.
    pub fn read_rows_f32(&self, t0: usize, t1: usize) -> Result<Vec<f32>> {
        fn conv<T: Element>(a: &StoredArray, t0: usize, t1: usize) -> Result<Vec<f32>> {
            Ok(a.read_rows::<T>(t0, t1)?
                .into_iter()
                .map(T::to_f32)
                .collect())
        }
        match self.dtype() {
            Dtype::F32 => self.read_rows::<f32>(t0, t1),
            Dtype::F64 => conv::<f64>(self, t0, t1),
            Dtype::U8 => conv::<u8>(self, t0, t1),
            Dtype::U16 => conv::<u16>(self, t0, t1),
            Dtype::U32 => conv::<u32>(self, t0, t1),
            Dtype::U64 => conv::<u64>(self, t0, t1),
            Dtype::I8 => conv::<i8>(self, t0, t1),
            Dtype::I16 => conv::<i16>(self, t0, t1),
            Dtype::I32 => conv::<i32>(self, t0, t1),
            Dtype::I64 => conv::<i64>(self, t0, t1),
            Dtype::Other => Err(DataError::layout(
                self.path(),
                self.key(),
                format!(
                    "expected a numeric array, found a non-numeric one with shape {:?}",
                    self.shape()
                ),
            )),
        }
    }

    /// Reads the whole array as `f32` (only for small low-dimensional arrays).
    pub fn read_all_f32(&self) -> Result<Vec<f32>> {
        self.read_rows_f32(0, self.len())
    }

    fn truncated(&self, e: std::io::Error) -> DataError {
        DataError::NotHdf5 {
            path: self.inner.path.clone(),
            reason: format!(
                "{}: data ends early, the file is truncated ({e})",
                self.inner.key
            ),
        }
    }

    fn no_file(&self) -> DataError {
        DataError::Invalid(format!(
            "{}: {}: the array has no storage to read",
            self.inner.path.display(),
            self.inner.key
        ))
    }

    fn read_rows_hdf5<T: Element>(&self, t0: usize, t1: usize) -> Result<Vec<T>> {
        let inner = &*self.inner;
        let ds = inner.ds.as_ref().ok_or_else(|| self.no_file())?;
        let mut dims = vec![hdf5::SliceOrIndex::from(t0..t1)];
        dims.extend((1..inner.shape.len()).map(|_| hdf5::SliceOrIndex::from(..)));
        let selection = hdf5::Selection::from(hdf5::Hyperslab::from(dims));
        let arr: ndarray::ArrayD<T> = ds
            .read_slice(selection)
            .map_err(|e| DataError::hdf5(&inner.path, &inner.key, e))?;
        Ok(arr.into_raw_vec_and_offset().0)
    }

    /// The direct chunk path. Returns `Ok(false)` when a chunk is not allocated (fill
    /// values), which HDF5 itself then answers.
    fn read_chunks_into(&self, t0: usize, t1: usize, out: &mut [u8]) -> Result<bool> {
        let inner = &*self.inner;
        let Some(layout) = &inner.chunked else {
            return Ok(false);
        };
        let esize = inner.dtype.size();
        let shape = &inner.shape;
        let chunk = &layout.chunk;
        let rank = shape.len();
        let chunk_elems: usize = chunk.iter().product();
        let chunk_bytes = chunk_elems * esize;
        // Chunk grid extents: along time only the chunks that hold t0..t1, elsewhere all.
        let grid: Vec<usize> = (0..rank).map(|d| shape[d].div_ceil(chunk[d])).collect();
        let first = t0 / chunk[0];
        let last = (t1 - 1) / chunk[0];
        let mut out_shape = shape.clone();
        out_shape[0] = t1 - t0;

        let mut coord = vec![0usize; rank];
        coord[0] = first;
        let mut decoded = Vec::with_capacity(chunk_bytes);
        let mut scratch = Vec::with_capacity(chunk_bytes);
        loop {
            let loc = match self.chunk_loc(layout, &coord, &grid)? {
                Some(loc) => loc,
                None => return Ok(false),
            };
            self.decode_chunk(layout, loc, chunk_bytes, &mut decoded, &mut scratch)?;
            // Intersection of the chunk with the request, in chunk-local and output coords.
            let mut src_start = vec![0usize; rank];
            let mut dst_start = vec![0usize; rank];
            let mut extent = vec![0usize; rank];
            for d in 0..rank {
                let c0 = coord[d] * chunk[d];
                let (lo, hi) = if d == 0 { (t0, t1) } else { (0, shape[d]) };
                let a = c0.max(lo);
                let b = (c0 + chunk[d]).min(hi);
                src_start[d] = a - c0;
                dst_start[d] = a - lo;
                extent[d] = b - a;
            }
            copy_box(
                &decoded, chunk, &src_start, out, &out_shape, &dst_start, &extent, esize,
            );
            // Next chunk coordinate (last axis fastest).
            let mut d = rank;
            loop {
                if d == 0 {
                    return Ok(true);
                }
                d -= 1;
                coord[d] += 1;
                let end = if d == 0 { last + 1 } else { grid[d] };
                if coord[d] < end {
                    break;
                }
                coord[d] = if d == 0 { first } else { 0 };
                if d == 0 {
                    return Ok(true);
                }
            }
        }
    }

    fn chunk_loc(
        &self,
        layout: &ChunkedLayout,
        coord: &[usize],
        grid: &[usize],
    ) -> Result<Option<ChunkLoc>> {
        let linear = coord
            .iter()
            .zip(grid)
            .fold(0u64, |acc, (&c, &g)| acc * g as u64 + c as u64);
        if let Ok(index) = layout.index.read() {
            if let Some(loc) = index.get(&linear) {
                return Ok(*loc);
            }
        }
        let offset: Vec<u64> = coord
            .iter()
            .zip(&layout.chunk)
            .map(|(&c, &n)| (c * n) as u64)
            .collect();
        let ds_id = self.inner.ds.as_ref().ok_or_else(|| self.no_file())?.id();
        let (status, loc) = hdf5::sync::sync(|| {
            let mut mask: std::os::raw::c_uint = 0;
            let mut addr: hdf5_sys::h5::haddr_t = 0;
            let mut size: hdf5_sys::h5::hsize_t = 0;
            // SAFETY: `offset` has one entry per dataset dimension, as the call requires; the
            // outputs are plain integers; the dataset id stays valid while `self` lives.
            let status = unsafe {
                hdf5_sys::h5d::H5Dget_chunk_info_by_coord(
                    ds_id,
                    offset.as_ptr(),
                    &mut mask,
                    &mut addr,
                    &mut size,
                )
            };
            (
                status,
                ChunkLoc {
                    addr,
                    size,
                    filter_mask: mask,
                },
            )
        });
        if status < 0 {
            return Err(DataError::NotHdf5 {
                path: self.inner.path.clone(),
                reason: format!(
                    "{}: the chunk index at {offset:?} cannot be read",
                    self.inner.key
                ),
            });
        }
        let loc = (loc.addr != hdf5_sys::h5::HADDR_UNDEF).then_some(ChunkLoc {
            addr: loc.addr + layout.base,
            ..loc
        });
        if let Ok(mut index) = layout.index.write() {
            index.insert(linear, loc);
        }
        Ok(loc)
    }

    /// Reads one chunk's stored bytes and undoes its filters; on success `buf` holds the
    /// decoded chunk (`chunk_bytes` long). Both buffers are reused from chunk to chunk.
    fn decode_chunk(
        &self,
        layout: &ChunkedLayout,
        loc: ChunkLoc,
        chunk_bytes: usize,
        buf: &mut Vec<u8>,
        scratch: &mut Vec<u8>,
    ) -> Result<()> {
        let inner = &*self.inner;
        let corrupt = |what: String| DataError::NotHdf5 {
            path: inner.path.clone(),
            reason: format!("{}: chunk at byte {}: {what}", inner.key, loc.addr),
        };
        // A damaged index must not make us allocate gigabytes: filters never grow a chunk
        // much beyond its raw size.
        if loc.size as usize > chunk_bytes + chunk_bytes / 2 + 4096 {
            return Err(corrupt(format!(
                "the index says {} stored bytes for a {chunk_bytes}-byte chunk",
                loc.size
            )));
        }
        buf.resize(loc.size as usize, 0);
        let raw = inner.raw.as_ref().ok_or_else(|| self.no_file())?;
        raw.read_exact_at(buf, loc.addr)
            .map_err(|e| self.truncated(e))?;
        // Undo the pipeline in reverse; a set bit in the mask means that filter was skipped.
        for (i, step) in layout.steps.iter().enumerate().rev() {
            if loc.filter_mask & (1u32 << i) != 0 {
                continue;
            }
            match step {
                Step::Deflate => {
                    scratch.resize(chunk_bytes, 0);
                    let n = DECOMPRESSOR
                        .with(|d| d.borrow_mut().zlib_decompress(buf, scratch))
                        .map_err(|e| corrupt(format!("gzip data is damaged ({e})")))?;
                    scratch.truncate(n);
                }
                Step::Lzf => {
                    *scratch = lzf::decompress(buf, chunk_bytes)
                        .map_err(|e| corrupt(format!("lzf data is damaged ({e:?})")))?;
                }
                Step::Shuffle => {
                    scratch.resize(buf.len(), 0);
                    unshuffle(buf, scratch, inner.dtype.size());
                }
            }
            std::mem::swap(buf, scratch);
        }
        if buf.len() != chunk_bytes {
            return Err(corrupt(format!(
                "decodes to {} bytes, expected {chunk_bytes} for chunk shape {:?}",
                buf.len(),
                layout.chunk
            )));
        }
        Ok(())
    }
}

thread_local! {
    /// libdeflate's decompressor allocates its tables; keep one per thread.
    static DECOMPRESSOR: std::cell::RefCell<libdeflater::Decompressor> =
        std::cell::RefCell::new(libdeflater::Decompressor::new());
}

/// What to add to a chunk address from `H5Dget_chunk_info*` to get a file offset: the user
/// block before HDF5 1.14.4, nothing from 1.14.4 on (it adds the user block itself there).
fn chunk_address_base(userblock: u64) -> u64 {
    let (major, minor, release) = hdf5::library_version();
    if (major, minor, release) >= (1, 14, 4) {
        0
    } else {
        userblock
    }
}

/// The filters we can undo ourselves, in pipeline order, or `None` when HDF5 must read.
fn direct_steps(filters: &[Filter]) -> Option<Vec<Step>> {
    filters
        .iter()
        .map(|f| match f {
            Filter::Deflate(_) => Some(Step::Deflate),
            Filter::Shuffle => Some(Step::Shuffle),
            Filter::LZF => Some(Step::Lzf),
            _ => None,
        })
        .collect()
}

fn describe_filters(filters: &[Filter]) -> String {
    if filters.is_empty() {
        return "none".into();
    }
    filters
        .iter()
        .map(|f| match f {
            Filter::Deflate(level) => format!("gzip({level})"),
            Filter::Shuffle => "shuffle".into(),
            Filter::Fletcher32 => "fletcher32".into(),
            Filter::LZF => "lzf".into(),
            Filter::SZip(..) => "szip".into(),
            Filter::NBit => "nbit".into(),
            Filter::ScaleOffset(_) => "scaleoffset".into(),
            other => format!("{other:?}").to_lowercase(),
        })
        .collect::<Vec<_>>()
        .join("+")
}

/// HDF5's shuffle filter stores byte k of every element together; put them back.
fn unshuffle(src: &[u8], dst: &mut [u8], esize: usize) {
    if esize <= 1 {
        dst.copy_from_slice(src);
        return;
    }
    let n = src.len() / esize;
    for k in 0..esize {
        let plane = &src[k * n..(k + 1) * n];
        for (i, &b) in plane.iter().enumerate() {
            dst[i * esize + k] = b;
        }
    }
    // Bytes past the last whole element are stored as they are.
    let tail = n * esize;
    dst[tail..].copy_from_slice(&src[tail..]);
}

/// Copies the box `extent` from `src` (row-major, shape `src_shape`, at `src_start`) into
/// `dst` (shape `dst_shape`, at `dst_start`); elements are `esize` bytes.
#[allow(clippy::too_many_arguments)]
fn copy_box(
    src: &[u8],
    src_shape: &[usize],
    src_start: &[usize],
    dst: &mut [u8],
    dst_shape: &[usize],
    dst_start: &[usize],
    extent: &[usize],
    esize: usize,
) {
    let rank = extent.len();
    // Trailing axes copied whole on both sides fold into one contiguous run with the axis
    // before them.
    let full = |d: usize| extent[d] == src_shape[d] && extent[d] == dst_shape[d];
    let mut inner_axis = rank - 1;
    while inner_axis > 0 && full(inner_axis) {
        inner_axis -= 1;
    }
    let run: usize = extent[inner_axis..].iter().product();
    let run_bytes = run * esize;
    let strides = |shape: &[usize]| -> Vec<usize> {
        let mut s = vec![1usize; rank];
        for d in (0..rank - 1).rev() {
            s[d] = s[d + 1] * shape[d + 1];
        }
        s
    };
    let ss = strides(src_shape);
    let ds = strides(dst_shape);
    // The axis just above the run is walked in a tight strided loop ("lanes"); the axes
    // above it by the general index. h5py's image chunks split channels (`[6, 60, 60, 1]`),
    // so runs can be a single byte and this loop is where the time goes.
    let lane_axis = inner_axis.checked_sub(1);
    let lanes = lane_axis.map_or(1, |a| extent[a]);
    let (lane_src, lane_dst) = lane_axis.map_or((0, 0), |a| (ss[a] * esize, ds[a] * esize));
    let outer_rank = lane_axis.unwrap_or(0);
    let mut idx = vec![0usize; outer_rank];
    loop {
        let mut so = 0;
        let mut dof = 0;
        for d in 0..=inner_axis {
            let i = if d < outer_rank { idx[d] } else { 0 };
            so += (src_start[d] + i) * ss[d];
            dof += (dst_start[d] + i) * ds[d];
        }
        let (so, dof) = (so * esize, dof * esize);
        if run_bytes == 1 {
            let dst_lanes = dst[dof..].iter_mut().step_by(lane_dst.max(1));
            let src_lanes = src[so..].iter().step_by(lane_src.max(1));
            for (d, s) in dst_lanes.zip(src_lanes).take(lanes) {
                *d = *s;
            }
        } else {
            for i in 0..lanes {
                let (s0, d0) = (so + i * lane_src, dof + i * lane_dst);
                dst[d0..d0 + run_bytes].copy_from_slice(&src[s0..s0 + run_bytes]);
            }
        }
        // Advance the outer index (last outer axis fastest).
        let mut d = outer_rank;
        loop {
            if d == 0 {
                return;
            }
            d -= 1;
            idx[d] += 1;
            if idx[d] < extent[d] {
                break;
            }
            idx[d] = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unshuffle_restores_elements() {
        // Two u16 elements 0x0201, 0x0403 shuffled: low bytes first, then high bytes.
        let shuffled = [0x01, 0x03, 0x02, 0x04, 0xAA];
        let mut out = [0u8; 5];
        unshuffle(&shuffled, &mut out, 2);
        assert_eq!(out, [0x01, 0x02, 0x03, 0x04, 0xAA]);
    }

    #[test]
    fn copy_box_places_a_partial_chunk() {
        // src: a 2x3 chunk holding 0..6; copy its right 2x2 part into a 3x4 output at (1,0).
        let src: Vec<u8> = (0..6).collect();
        let mut dst = vec![9u8; 12];
        copy_box(
            &src,
            &[2, 3],
            &[0, 1],
            &mut dst,
            &[3, 4],
            &[1, 0],
            &[2, 2],
            1,
        );
        assert_eq!(dst, vec![9, 9, 9, 9, 1, 2, 9, 9, 4, 5, 9, 9]);
    }

    #[test]
    fn copy_box_interleaves_a_channel_chunk() {
        // h5py-style chunk holding one channel of a 2x2x3 image: [2, 2, 1] values 10..14 go to
        // channel 1 of the output.
        let src: Vec<u8> = (10..14).collect();
        let mut dst = vec![0u8; 12];
        copy_box(
            &src,
            &[2, 2, 1],
            &[0, 0, 0],
            &mut dst,
            &[2, 2, 3],
            &[0, 0, 1],
            &[2, 2, 1],
            1,
        );
        assert_eq!(dst, vec![0, 10, 0, 0, 11, 0, 0, 12, 0, 0, 13, 0]);
    }

    #[test]
    fn copy_box_merges_whole_rows() {
        // A 2x2x2 chunk copied whole into the second half of a 4x2x2 output (u16 elements).
        let src: Vec<u8> = (0..16).collect();
        let mut dst = vec![0u8; 32];
        copy_box(
            &src,
            &[2, 2, 2],
            &[0, 0, 0],
            &mut dst,
            &[4, 2, 2],
            &[2, 0, 0],
            &[2, 2, 2],
            2,
        );
        assert_eq!(&dst[16..], &src[..]);
        assert!(dst[..16].iter().all(|&b| b == 0));
    }
}
