//! An ROI file (`seeker extract`, `seeker roi`): provenance, boxes, masks, head maps.
#![no_main]
#[path = "../common.rs"]
mod common;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    common::with_file("hdf5", data, |p| {
        if let Ok(file) = seeker_data::RoiFile::open(p) {
            for d in 0..file.demos().len() {
                let _ = file.demo(d);
            }
        }
    });
});
