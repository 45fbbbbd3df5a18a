//! A NumPy `.npz` (the task embeddings cache): the zip, each `.npy` header and its data.
#![no_main]
#[path = "../common.rs"]
mod common;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    common::with_file("npz", data, |p| {
        let _ = seeker_vision::npz::read_npz(p);
    });
});
