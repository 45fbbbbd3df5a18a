//! How every HDF5 file of the project is opened.
//!
//! libhdf5 1.10 locks each file it opens (`flock`) and opens it without close-on-exec. A child
//! process started while a file is open (a Python reference, a simulator server) inherits the
//! descriptor and with it the lock, so a later open of the same file in this process fails
//! with "unable to lock file" for as long as the child lives. We turn libhdf5's locking off (our
//! writers only ever write private temporary files, renamed into place when complete, so there
//! is no concurrent writer to protect against) and mark its descriptor close-on-exec.
//!
//! libhdf5 1.10 (Debian 12's) also crashes outright on some damaged files: a corrupted global
//! heap makes `H5HG_read` dereference a wild pointer while a variable-length string attribute
//! is read (found by `tests/hostile_input.rs`; HDF5 1.14 reads the same file without a fault).
//! No check before the call can rule that out, so [`report_crashes`] turns such a fault into
//! the one-line error every other bad input gets, naming the file. The same heap code can
//! also loop forever on a damaged file; every variable-length string read goes through
//! [`watched`], which ends the process with a one-line error if one takes longer than
//! [`HANG_SECONDS`] of the HDF5 lock (honest reads of such a string take microseconds).

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicPtr, AtomicUsize, Ordering};

use hdf5::OpenMode;

/// Opens (or with `OpenMode::Create`, creates) `path` without file locking.
pub(crate) fn open(path: &Path, mode: OpenMode) -> hdf5::Result<hdf5::File> {
    note_open(path);
    let file = hdf5::File::with_options()
        .with_fapl(|p| p.file_locking(false))
        .open_as(path, mode)?;
    set_cloexec(&file);
    Ok(file)
}

/// Best effort: keeps libhdf5's descriptor out of child processes.
fn set_cloexec(file: &hdf5::File) {
    let id = file.id();
    hdf5::sync::sync(|| {
        let mut handle: *mut std::ffi::c_void = std::ptr::null_mut();
        // SAFETY: `id` is an open file; for the default sec2 driver the handle points to the
        // file's `int` descriptor, which stays valid while the file is open.
        unsafe {
            if hdf5_sys::h5f::H5Fget_vfd_handle(id, hdf5_sys::h5p::H5P_DEFAULT, &mut handle) >= 0
                && !handle.is_null()
            {
                let fd = *(handle as *const std::ffi::c_int);
                let flags = libc::fcntl(fd, libc::F_GETFD);
                if flags >= 0 {
                    libc::fcntl(fd, libc::F_SETFD, flags | libc::FD_CLOEXEC);
                }
            }
        }
    });
}

/// The message a fault prints: made (and leaked, a few hundred bytes per distinct file) when
/// a file is opened, read by the signal handler without locks or allocation.
static CRASH_MESSAGE: AtomicPtr<u8> = AtomicPtr::new(std::ptr::null_mut());
static CRASH_LEN: AtomicUsize = AtomicUsize::new(0);
type Messages = std::collections::HashMap<std::path::PathBuf, &'static [u8]>;
static MESSAGES: std::sync::Mutex<Option<Messages>> = std::sync::Mutex::new(None);
/// Whether the binary asked for fault reports ([`report_crashes`]); the hang watchdog only
/// runs then, so a library user's process is never ended from here.
static REPORTING: AtomicBool = AtomicBool::new(false);

fn note_open(path: &Path) {
    if !REPORTING.load(Ordering::SeqCst) {
        return;
    }
    let Ok(mut messages) = MESSAGES.lock() else {
        return;
    };
    let message: &'static [u8] = messages
        .get_or_insert_with(Default::default)
        .entry(path.to_path_buf())
        .or_insert_with(|| {
            let text = format!(
                "error: {}: the process crashed (invalid memory access) while reading this HDF5 file; \
                 libhdf5 1.10 faults on some damaged files: the file is damaged, recreate it or check it \
                 with a newer HDF5 (h5py)\n",
                path.display()
            );
            Box::leak(text.into_bytes().into_boxed_slice())
        });
    // Never a pointer with another message's length: clear, set the length, then publish.
    CRASH_MESSAGE.store(std::ptr::null_mut(), Ordering::SeqCst);
    CRASH_LEN.store(message.len(), Ordering::SeqCst);
    CRASH_MESSAGE.store(message.as_ptr() as *mut u8, Ordering::SeqCst);
}

extern "C" fn on_fault(sig: libc::c_int) {
    let ptr = CRASH_MESSAGE.load(Ordering::SeqCst);
    let len = CRASH_LEN.load(Ordering::SeqCst);
    // SAFETY: write and _exit are async-signal-safe; `ptr` is null or a leaked buffer of at
    // least `len` bytes (messages are never freed). Without one, the default action runs.
    unsafe {
        if ptr.is_null() {
            libc::signal(sig, libc::SIG_DFL);
            libc::raise(sig);
            return;
        }
        libc::write(2, ptr as *const libc::c_void, len);
        libc::_exit(1);
    }
}

/// Once HDF5 files have been opened, a segmentation fault or bus error (inside libhdf5, on a
/// damaged file) prints a one-line error naming the last file opened and exits with status
/// 1; before that, faults keep their default action. Also arms the hang watchdog of
/// [`watched`]. For binaries (`seeker` calls it first thing); a library user keeps its own
/// handlers and its process is never ended from here.
pub fn report_crashes() {
    REPORTING.store(true, Ordering::SeqCst);
    // SAFETY: installs a handler that only calls async-signal-safe functions; SA_ONSTACK runs
    // it on the alternate stack the Rust runtime sets up, so it works when the stack is gone.
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_fault as *const () as usize;
        action.sa_flags = libc::SA_ONSTACK;
        libc::sigemptyset(&mut action.sa_mask);
        for sig in [libc::SIGSEGV, libc::SIGBUS] {
            libc::sigaction(sig, &action, std::ptr::null_mut());
        }
    }
}

/// How long one variable-length string read may hold the HDF5 lock before it is declared a
/// libhdf5 hang on a damaged file.
pub const HANG_SECONDS: u64 = 30;

type Watches = std::collections::HashMap<u64, (std::time::Instant, String)>;
static WATCHES: std::sync::Mutex<Option<Watches>> = std::sync::Mutex::new(None);

/// Runs `read` (a libhdf5 call that may loop on a damaged `path`) under the HDF5 lock; once
/// [`report_crashes`] was called, a watchdog thread prints a one-line error and exits with
/// status 1 if it has not returned after [`HANG_SECONDS`]. Time spent waiting for the lock is
/// not counted.
pub(crate) fn watched<T>(path: &Path, read: impl FnOnce() -> T) -> T {
    if !REPORTING.load(Ordering::SeqCst) {
        return read();
    }
    static NEXT: AtomicUsize = AtomicUsize::new(0);
    static WATCHDOG: std::sync::Once = std::sync::Once::new();
    WATCHDOG.call_once(|| {
        std::thread::spawn(|| loop {
            std::thread::sleep(std::time::Duration::from_millis(200));
            let overdue = WATCHES.lock().ok().and_then(|w| {
                w.as_ref()?
                    .values()
                    .find(|(start, _)| start.elapsed().as_secs() >= HANG_SECONDS)
                    .map(|(_, m)| m.clone())
            });
            if let Some(message) = overdue {
                eprintln!("{message}");
                // SAFETY: ends the process at once; the hung thread holds the HDF5 lock, so
                // nothing could be flushed or closed through it anyway.
                unsafe { libc::_exit(1) };
            }
        });
    });
    let id = NEXT.fetch_add(1, Ordering::Relaxed) as u64;
    let message = format!(
        "error: {}: libhdf5 stopped answering while reading a string of this HDF5 file (over {HANG_SECONDS} s); the file is damaged, recreate it or check it with a newer HDF5 (h5py)",
        path.display()
    );
    hdf5::sync::sync(|| {
        if let Ok(mut w) = WATCHES.lock() {
            w.get_or_insert_with(Default::default)
                .insert(id, (std::time::Instant::now(), message));
        }
        let out = read();
        if let Ok(mut w) = WATCHES.lock() {
            if let Some(w) = w.as_mut() {
                w.remove(&id);
            }
        }
        out
    })
}
