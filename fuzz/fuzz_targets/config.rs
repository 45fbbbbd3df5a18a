//! The TOML parsers: a Seeker experiment, a policy experiment, a DP3 experiment and a key map,
//! each with its validation.
#![no_main]
#[path = "../common.rs"]
mod common;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    common::with_file("toml", data, |p| {
        let _ = seeker_model::config::TrainConfig::load(p);
        let _ = seeker_policy::config::PolicyConfig::load(p);
        let _ = seeker_policy::dp3_run::Dp3Config::load(p);
        let _ = seeker_data::key_map::KeyMap::load(p);
    });
});
