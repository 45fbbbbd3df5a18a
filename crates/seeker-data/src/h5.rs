//! How every HDF5 file of the project is opened.
//!
//! libhdf5 1.10 locks each file it opens (`flock`) and opens it without close-on-exec. A child
//! process started while a file is open (a Python reference, a simulator server) inherits the
//! descriptor and with it the lock, so a later open of the same file in this process fails
//! with "unable to lock file" for as long as the child lives. We turn libhdf5's locking off (our
//! writers only ever write private temporary files, renamed into place when complete, so there
//! is no concurrent writer to protect against) and mark its descriptor close-on-exec.

use std::path::Path;

use hdf5::OpenMode;

/// Opens (or with `OpenMode::Create`, creates) `path` without file locking.
pub(crate) fn open(path: &Path, mode: OpenMode) -> hdf5::Result<hdf5::File> {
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
