//! A robomimic HDF5 file: `Dataset::open` (layout checks, the NaN scan of the actions, filter
//! keys, attributes) and every frame through the direct chunk, contiguous and HDF5 paths.
#![no_main]
#[path = "../common.rs"]
mod common;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    common::with_file("hdf5", data, |p| {
        if let Ok(ds) = seeker_data::Dataset::open(p) {
            common::read_dataset(&ds, 64);
        }
    });
});
