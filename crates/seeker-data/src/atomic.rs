//! Atomic outputs and interruption.
//!
//! Every output file is written under a temporary name in the same folder and renamed into
//! place only when complete (after `fsync`), so a crash or Ctrl-C never leaves a file that
//! looks whole. Long jobs poll [`check_interrupt`]; the binary's Ctrl-C handler calls
//! [`request_interrupt`], the job returns [`DataError::Interrupted`], and the temporary
//! file is removed when its guard drops.
//!
//! A process killed outright (SIGKILL, power loss) runs no guard, so its temporary file stays.
//! The next writer of the same target removes every such leftover whose process is gone
//! ([`TempPath::new`]): a job resumed after `kill -9` leaves no temporary file behind.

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
        sweep_leftovers(&dir, &name.to_string_lossy());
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

/// Removes `<dir>/.<name>.partial-<pid>-<n>` files left by processes that no longer run
/// (a process that exists is never touched, whoever it is). Best effort: where processes
/// cannot be checked (no `/proc`), nothing is removed.
fn sweep_leftovers(dir: &Path, name: &str) {
    if !Path::new("/proc/self").exists() {
        return;
    }
    let prefix = format!(".{name}.partial-");
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let file = entry.file_name();
        let Some(rest) = file.to_str().and_then(|f| f.strip_prefix(&prefix)) else {
            continue;
        };
        let Some(pid) = rest.split('-').next().and_then(|p| p.parse::<u32>().ok()) else {
            continue;
        };
        if pid != std::process::id() && !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_file(entry.path());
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

    #[test]
    fn leftovers_of_dead_processes_are_swept_and_live_ones_kept() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.bin");
        // A process that has exited: its pid no longer runs.
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead = child.id();
        child.wait().unwrap();
        let stale = dir.path().join(format!(".out.bin.partial-{dead}-0"));
        let live = dir
            .path()
            .join(format!(".out.bin.partial-{}-99", std::process::id()));
        let other = dir.path().join(format!(".other.bin.partial-{dead}-0"));
        for p in [&stale, &live, &other] {
            std::fs::write(p, b"half").unwrap();
        }
        write_bytes(&target, b"whole").unwrap();
        assert!(!stale.exists(), "a dead process's leftover is swept");
        assert!(live.exists(), "a running process's file is kept");
        assert!(other.exists(), "another target's file is not ours to sweep");
    }
}
