//! How every HDF5 file of the project is opened.
//!
//! libhdf5 1.10 locks each file it opens (`flock`) and opens it without close-on-exec. A child
//! process started while a file is open (a Python reference, a simulator server) inherits the
//! descriptor and with it the lock, so a later open of the same file in this process fails
//! with "unable to lock file" for as long as the child lives. We turn libhdf5's locking off (our
//! writers only ever write private temporary files, renamed into place when complete, so there
//! is no concurrent writer to protect against) and mark its descriptor close-on-exec.
//!
//! libhdf5 1.10 (Debian 12's) also crashes outright on some damaged files, and corrupts the
//! process's memory on others: a damaged global heap makes its variable-length string reads
//! write past a buffer, follow a wild pointer or loop forever (found by
//! `tests/hostile_input.rs`; HDF5 1.14 reads the same files without a fault). No check before
//! the call can rule that out, so in the `seeker` binary every such read runs in a forked
//! child ([`isolated`]), and [`report_crashes`] turns any other fault inside libhdf5 into the
//! one-line error every other bad input gets, naming the file.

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
/// Whether the binary asked for fault reports ([`report_crashes`]); strings are only read in a
/// child ([`isolated`]) then, so a library user's process is never forked or ended from here.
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
/// 1; before that, faults keep their default action. Also makes [`isolated`] read in a child.
/// For binaries (`seeker` calls it first thing); a library user keeps its own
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

/// How long one variable-length string read may take before it is declared a libhdf5 hang on
/// a damaged file (honest reads of such a string take microseconds).
pub const HANG_SECONDS: u64 = 30;

/// Runs `read`, libhdf5 reads of variable-length strings of `path`, where a damaged file cannot
/// harm this process; `read` returns the strings' bytes, or `None` where they are not strings.
///
/// libhdf5 1.10 copies a global heap object into a buffer sized from the string's own length
/// field, trusting the heap's size for the copy, and looks objects up by an index it does not
/// check: on a damaged file it writes past the buffer (glibc aborts later, `free(): invalid
/// pointer`, or a fault or a wrong value appears anywhere), reads a wild pointer, or loops.
/// Once [`report_crashes`] was called, `read` runs in a forked child that sends the bytes back
/// over a pipe; a child that faults, aborts or runs past [`HANG_SECONDS`] ends this process
/// with a one-line error naming the file (exit 1). A library user's process reads in place.
pub(crate) fn isolated(
    path: &Path,
    read: impl FnOnce() -> Option<Vec<Vec<u8>>>,
) -> Option<Vec<Vec<u8>>> {
    if !REPORTING.load(Ordering::SeqCst) {
        return read();
    }
    // Under the HDF5 lock, so no other thread is inside libhdf5 when the child is forked.
    let limit = std::time::Duration::from_secs(HANG_SECONDS);
    hdf5::sync::sync(|| match in_child(read, limit) {
        Ok(strings) => strings,
        Err(why) => {
            eprintln!(
                "error: {}: {why} while reading a string of this HDF5 file; libhdf5 1.10 mishandles \
                 some damaged files: the file is damaged, recreate it or check it with a newer HDF5 (h5py)",
                path.display()
            );
            std::process::exit(1);
        }
    })
}

/// [`isolated`]'s fork, waiting at most `limit` for the child: `Err` says how the child
/// failed. Where no pipe or child can be made, `read` runs here.
fn in_child(
    read: impl FnOnce() -> Option<Vec<Vec<u8>>>,
    limit: std::time::Duration,
) -> Result<Option<Vec<Vec<u8>>>, String> {
    let mut fds = [0 as libc::c_int; 2];
    // SAFETY: pipe2 writes two descriptors into `fds`.
    if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) } != 0 {
        return Ok(read());
    }
    let (rx, tx) = (fds[0], fds[1]);
    // SAFETY: the child runs only `read` on this thread, which holds the HDF5 lock (so no other
    // thread held libhdf5's state at the fork), allocating through glibc's malloc, which forks
    // safely; it then writes to the pipe and `_exit`s without running anything else of ours.
    let pid = unsafe { libc::fork() };
    if pid < 0 {
        // SAFETY: closing the descriptors just made.
        unsafe {
            libc::close(rx);
            libc::close(tx);
        }
        return Ok(read());
    }
    if pid == 0 {
        // SAFETY: the child's own descriptors and signal dispositions. Its stderr goes nowhere
        // (glibc's abort message is the parent's to word); faults keep their default action so
        // the parent sees them; a Ctrl-C is the parent's to handle.
        unsafe {
            libc::close(rx);
            let null = libc::open(c"/dev/null".as_ptr(), libc::O_WRONLY);
            if null >= 0 {
                libc::dup2(null, 2);
            }
            for sig in [libc::SIGSEGV, libc::SIGBUS, libc::SIGABRT] {
                libc::signal(sig, libc::SIG_DFL);
            }
            libc::signal(libc::SIGINT, libc::SIG_IGN);
        }
        let code = match std::panic::catch_unwind(std::panic::AssertUnwindSafe(read)) {
            Ok(strings) if write_all(tx, &encode(&strings)) => 0,
            Ok(_) => 3,
            Err(_) => 2,
        };
        // SAFETY: ends the child without unwinding into, or running exit handlers of, the
        // parent's state.
        unsafe { libc::_exit(code) };
    }
    // SAFETY: the parent's copy of the write end; the child holds its own.
    unsafe { libc::close(tx) };
    let received = read_until_eof(rx, limit);
    // SAFETY: `rx` is ours; `pid` is our child, killed if it hung and reaped either way.
    let status = unsafe {
        libc::close(rx);
        if received.is_none() {
            libc::kill(pid, libc::SIGKILL);
        }
        let mut status: libc::c_int = 0;
        while libc::waitpid(pid, &mut status, 0) < 0
            && std::io::Error::last_os_error().raw_os_error() == Some(libc::EINTR)
        {}
        status
    };
    let Some(bytes) = received else {
        return Err(format!(
            "libhdf5 stopped answering (over {:.1} s)",
            limit.as_secs_f64()
        ));
    };
    if libc::WIFSIGNALED(status) {
        return Err(format!(
            "libhdf5 crashed (signal {})",
            libc::WTERMSIG(status)
        ));
    }
    if !libc::WIFEXITED(status) || libc::WEXITSTATUS(status) != 0 {
        return Err("libhdf5 failed".to_string());
    }
    decode(&bytes).ok_or_else(|| "the strings came back incomplete".to_string())
}

/// Everything readable from `fd` until end of file; `None` if that takes longer than `limit`.
fn read_until_eof(fd: libc::c_int, limit: std::time::Duration) -> Option<Vec<u8>> {
    let deadline = std::time::Instant::now() + limit;
    let mut out = Vec::new();
    let mut chunk = vec![0u8; 1 << 16];
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        if left.is_zero() {
            return None;
        }
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        let ms = left.as_millis().clamp(1, i32::MAX as u128) as libc::c_int;
        // SAFETY: one valid pollfd.
        let ready = unsafe { libc::poll(&mut pfd, 1, ms) };
        if ready <= 0 {
            // A timeout or a signal: the deadline above decides.
            continue;
        }
        // SAFETY: reads at most `chunk.len()` bytes into `chunk`.
        let n = unsafe { libc::read(fd, chunk.as_mut_ptr().cast(), chunk.len()) };
        match n {
            0 => return Some(out),
            n if n > 0 => out.extend_from_slice(&chunk[..n as usize]),
            _ if std::io::Error::last_os_error().raw_os_error() == Some(libc::EINTR) => {}
            _ => return Some(out),
        }
    }
}

/// Writes all of `bytes` to `fd`.
fn write_all(fd: libc::c_int, mut bytes: &[u8]) -> bool {
    while !bytes.is_empty() {
        // SAFETY: writes from a live slice.
        let n = unsafe { libc::write(fd, bytes.as_ptr().cast(), bytes.len()) };
        if n > 0 {
            bytes = &bytes[n as usize..];
        } else if n < 0 && std::io::Error::last_os_error().raw_os_error() == Some(libc::EINTR) {
            continue;
        } else {
            return false;
        }
    }
    true
}

/// The child's answer: `0`, or `1`, a count and each string's length and bytes (u64 LE).
fn encode(strings: &Option<Vec<Vec<u8>>>) -> Vec<u8> {
    let Some(strings) = strings else {
        return vec![0];
    };
    let mut out = vec![1];
    out.extend_from_slice(&(strings.len() as u64).to_le_bytes());
    for s in strings {
        out.extend_from_slice(&(s.len() as u64).to_le_bytes());
        out.extend_from_slice(s);
    }
    out
}

/// [`encode`] undone; `None` if the bytes are not a whole answer.
fn decode(bytes: &[u8]) -> Option<Option<Vec<Vec<u8>>>> {
    let (&tag, mut rest) = bytes.split_first()?;
    if tag == 0 {
        return rest.is_empty().then_some(None);
    }
    let mut take = |n: usize| -> Option<&[u8]> {
        let (head, tail) = rest.split_at_checked(n)?;
        rest = tail;
        Some(head)
    };
    let word = |b: &[u8]| u64::from_le_bytes(b.try_into().unwrap_or([0xff; 8]));
    let count = word(take(8)?);
    let mut strings = Vec::new();
    for _ in 0..count {
        let len = usize::try_from(word(take(8)?)).ok()?;
        strings.push(take(len)?.to_vec());
    }
    rest.is_empty().then_some(Some(strings))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn answers_round_trip_and_partial_ones_are_refused() {
        for answer in [
            None,
            Some(vec![]),
            Some(vec![
                b"{\"env_name\": \"Lift\"}".to_vec(),
                vec![],
                vec![0xff; 70_000],
            ]),
        ] {
            let bytes = encode(&answer);
            assert_eq!(decode(&bytes), Some(answer.clone()));
            for cut in 0..bytes.len().min(40) {
                assert_eq!(decode(&bytes[..cut]), None, "cut at {cut}");
            }
            let mut longer = bytes.clone();
            longer.push(0);
            assert_eq!(decode(&longer), None);
        }
    }

    #[test]
    fn a_forked_read_returns_the_strings_and_a_dying_or_hung_one_says_how() {
        let limit = std::time::Duration::from_secs(HANG_SECONDS);
        let got = in_child(|| Some(vec![b"demo_0".to_vec(), b"demo_1".to_vec()]), limit);
        assert_eq!(got, Ok(Some(vec![b"demo_0".to_vec(), b"demo_1".to_vec()])));
        assert_eq!(in_child(|| None, limit), Ok(None));
        let aborted = in_child(|| std::process::abort(), limit);
        assert_eq!(
            aborted,
            Err(format!("libhdf5 crashed (signal {})", libc::SIGABRT))
        );
        let hung = in_child(
            || loop {
                std::thread::sleep(std::time::Duration::from_secs(1));
            },
            std::time::Duration::from_millis(300),
        );
        assert_eq!(hung, Err("libhdf5 stopped answering (over 0.3 s)".into()));
    }
}
