//! A PyTorch checkpoint (`.pth`, zip or legacy), read as data: the pickle is interpreted by
//! burn's reader, never executed.
#![no_main]
#[path = "../common.rs"]
mod common;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    common::with_file("pth", data, |p| {
        let _ = seeker_model::pth::read_all(p);
    });
});
