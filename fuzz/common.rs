#![allow(dead_code)] // each target uses some of these
//! What every target shares: the readers take paths, so each input is written to a file of
//! this process's own scratch folder first.

use std::path::{Path, PathBuf};

/// This process's scratch folder (made once).
pub fn scratch() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("seeker-fuzz-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    dir
}

/// Writes `data` to `input.<ext>` in the scratch folder and hands its path to `f`.
pub fn with_file(ext: &str, data: &[u8], f: impl FnOnce(&Path)) {
    let path = scratch().join(format!("input.{ext}"));
    if std::fs::write(&path, data).is_ok() {
        f(&path);
    }
}

/// Reads every frame of every array of every demo (at most `max_frames` per array), as
/// `seeker check` does; errors are the expected outcome of most inputs.
pub fn read_dataset(ds: &seeker_data::Dataset, max_frames: usize) {
    for d in 0..ds.demos().len() {
        let Ok(arrays) = ds.arrays(d) else { continue };
        for a in arrays {
            for t in 0..a.len().min(max_frames) {
                let _ = a.read_rows_f32(t, t + 1);
            }
        }
    }
}
