//! A LeRobot v3 folder with one file replaced by the input: its first byte picks which
//! (info.json, tasks, episodes, data parquet or the video), the rest is the file. The folder
//! it starts from is `$SEEKER_FUZZ_LEROBOT` (`fuzz/run.sh` makes it).
#![no_main]
#[path = "../common.rs"]
mod common;

use std::path::Path;

const FILES: [&str; 5] = [
    "meta/info.json",
    "meta/tasks.parquet",
    "meta/episodes/chunk-000/file-000.parquet",
    "data/chunk-000/file-000.parquet",
    "videos/observation.images.agentview/chunk-000/file-000.mp4",
];

fn copy(src: &Path, dst: &Path) {
    let _ = std::fs::create_dir_all(dst);
    if let Ok(entries) = std::fs::read_dir(src) {
        for e in entries.flatten() {
            let p = e.path();
            let to = dst.join(e.file_name());
            if p.is_dir() {
                copy(&p, &to);
            } else {
                let _ = std::fs::copy(&p, &to);
            }
        }
    }
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let Some((&which, body)) = data.split_first() else {
        return;
    };
    let template = std::env::var_os("SEEKER_FUZZ_LEROBOT")
        .expect("set SEEKER_FUZZ_LEROBOT to a LeRobot v3 folder (fuzz/run.sh makes one)");
    let folder = common::scratch().join("lerobot");
    let _ = std::fs::remove_dir_all(&folder);
    copy(Path::new(&template), &folder);
    let rel = FILES[which as usize % FILES.len()];
    if std::fs::write(folder.join(rel), body).is_err() {
        return;
    }
    if let Ok(ds) = seeker_data::Dataset::open(&folder) {
        common::read_dataset(&ds, 64);
    }
});
