//! safetensors weights: the header, every tensor's dtype, shape and bytes.
#![no_main]
#[path = "../common.rs"]
mod common;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    common::with_file("safetensors", data, |p| {
        if let Ok(w) = seeker_vision::weights::Weights::open(p) {
            let keys: Vec<String> = w.keys().map(str::to_string).collect();
            for k in &keys {
                let shape = w.shape(k).map(<[usize]>::to_vec).unwrap_or_default();
                let _ = w.get(k, &shape);
            }
        }
    });
});
