//! Atomic outputs and interruption.
//!
//! Every output file is written under a temporary name in the same folder and renamed into
//! place only when complete (after `fsync`), so a crash or Ctrl-C never leaves a file that
//! looks whole. Long jobs poll [`check_interrupt`]; the binary's Ctrl-C handler calls
//! [`request_interrupt`], the job returns [`DataError::Interrupted`], and the temporary
//! file is removed when its guard drops.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};

use crate::error::{DataError, Result};

static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// Asks every running job to stop at its next check (called from a Ctrl-C handler).
pub fn request_interrupt() {
    INTERRUPTED.store(true, Ordering::SeqCst);
}

/// Whether an interrupt was requested.
pub fn interrupt_requested() -> bool {
    INTERRUPTED.load(Ordering::SeqCst)
}

/// `Err(Interrupted)` once an interrupt was requested.
pub fn check_interrupt() -> Result<()> {
    if interrupt_requested() {
        Err(DataError::Interrupted)
    } else {
        Ok(())
    }
}

/// A temporary path next to `target`; removed on drop unless [`TempPath::commit`] renamed
/// it onto `target`.
#[derive(Debug)]
pub struct TempPath {
    temp: PathBuf,
    target: PathBuf,
    done: bool,
}

impl TempPath {
    /// `<dir>/.<name>.partial-<pid>-<n>`, unique per process and call, in the target's folder so
    /// the final rename stays on one file system.
    pub fn new(target: &Path) -> Result<Self> {
        let name = target
            .file_name()
            .ok_or_else(|| DataError::Invalid(format!("{}: not a file path", target.display())))?;
        let dir = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !dir.is_dir() {
            return Err(DataError::io(
                target,
                std::io::Error::new(std::io::ErrorKind::NotFound, "its folder does not exist"),
            ));
        }
        static COUNTER: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        let temp = dir.join(format!(
            ".{}.partial-{}-{n}",
            name.to_string_lossy(),
            std::process::id()
        ));
        Ok(TempPath {
            temp,
            target: target.to_path_buf(),
            done: false,
        })
    }

    /// Where to write.
    pub fn path(&self) -> &Path {
        &self.temp
    }

    /// The final name.
    pub fn target(&self) -> &Path {
        &self.target
    }

    /// Flushes the temporary file to disk and renames it onto the target.
    pub fn commit(mut self) -> Result<()> {
        let f = std::fs::File::open(&self.temp).map_err(|e| DataError::io(&self.temp, e))?;
        f.sync_all().map_err(|e| DataError::io(&self.temp, e))?;
        std::fs::rename(&self.temp, &self.target).map_err(|e| DataError::io(&self.target, e))?;
        if let Some(dir) = self.target.parent() {
            if let Ok(d) = std::fs::File::open(dir) {
                let _ = d.sync_all();
            }
        }
        self.done = true;
        Ok(())
    }
}

impl Drop for TempPath {
    fn drop(&mut self) {
        if !self.done {
            let _ = std::fs::remove_file(&self.temp);
        }
    }
}

/// Writes `bytes` to `path` atomically.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> Result<()> {
    let temp = TempPath::new(path)?;
    std::fs::write(temp.path(), bytes).map_err(|e| DataError::io(temp.path(), e))?;
    temp.commit()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uncommitted_temp_files_disappear() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.bin");
        {
            let t = TempPath::new(&target).unwrap();
            std::fs::write(t.path(), b"half").unwrap();
        }
        assert!(!target.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        write_bytes(&target, b"whole").unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"whole");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
