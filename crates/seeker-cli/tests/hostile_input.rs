//! Hostile input, proven: seeded mutations of real files of every format the project reads
//! (an HDF5 dataset chunked with gzip, with LZF and contiguous, one written by h5py, an ROI
//! file, safetensors, a PyTorch `.pth`, an `.npz`, experiment TOMLs, and each file of a
//! LeRobot v3 folder: info.json, the tasks, episodes and data parquet, the AV1 video) are fed
//! to `seeker check`, which reads every value with the readers the other verbs use.
//!
//! Every case must end in `ok` or in a one-line `error: …` with exit status 1: never a
//! signal (a panic aborts nothing here, but a crash in C code or an allocation failure
//! would), never a hang (60 s), never more than 2 GiB of address space (`prlimit --as`).
//! This is the bounded run CI makes; `SEEKER_HOSTILE_CASES` and `SEEKER_HOSTILE_SEED` make
//! longer ones. Coverage-guided `cargo fuzz` targets over the same readers are in `fuzz/`
//! (`fuzz/run.sh`), outside CI.

mod support;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seeker_data::{Compression, DatasetWriter, WriteOptions};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// A small dataset: images, actions, proprioception and oracle boxes.
fn make_dataset(path: &Path, compression: Compression) {
    make_dataset_of(path, compression, 16);
}

/// [`make_dataset`] with `side`-pixel frames.
fn make_dataset_of(path: &Path, compression: Compression, side: usize) {
    let mut w = DatasetWriter::create(
        path,
        &serde_json::json!({"env_name": "Lift"}),
        WriteOptions {
            image_compression: compression,
            lowdim_compression: compression,
        },
    )
    .unwrap();
    for n in [5usize, 4] {
        let mut d = w.demo().unwrap();
        let px: Vec<u8> = (0..n * side * side * 3)
            .map(|i| (i * 7 % 251) as u8)
            .collect();
        let actions: Vec<f64> = (0..n * 7).map(|i| i as f64 / 10.0).collect();
        let boxes: Vec<f32> = (0..n)
            .flat_map(|t| [t as f32, 1.0, 8.0 + t as f32, 9.0])
            .collect();
        d.write("actions", &[n, 7], &actions).unwrap();
        d.write("obs/agentview_image", &[n, side, side, 3], &px)
            .unwrap();
        d.write("obs/robot0_eef_pos", &[n, 3], &actions[..n * 3])
            .unwrap();
        d.write("obs/oracle_bbox_agentview", &[n, 4], &boxes)
            .unwrap();
        d.finish().unwrap();
    }
    w.finish().unwrap();
}

/// The seed files: (kind for `--as`, path).
fn seeds(dir: &Path) -> Vec<(&'static str, PathBuf)> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let gz = dir.join("gzip.hdf5");
    make_dataset(&gz, Compression::Gzip(4));
    let lzf = dir.join("lzf.hdf5");
    make_dataset(&lzf, Compression::Lzf);
    let raw = dir.join("contiguous.hdf5");
    make_dataset(&raw, Compression::None);
    let rois = dir.join("oracle.rois.hdf5");
    let (code, _, err) =
        support::seeker(&["roi", "oracle", "--dataset", s(&gz), "--out", s(&rois)]);
    assert_eq!(code, 0, "{err}");
    let st = dir.join("w.safetensors");
    let mut tensors = BTreeMap::new();
    tensors.insert(
        "conv.weight".to_string(),
        (vec![4, 3, 3, 3], (0..108).map(|i| i as f32).collect()),
    );
    tensors.insert("conv.bias".to_string(), (vec![4], vec![0.5; 4]));
    seeker_vision::weights::write_f32(&st, &tensors).unwrap();
    let npz = dir.join("tasks.npz");
    seeker_vision::npz::write_npz(&npz, &[("lift the cube", &[4], &[1.0, 2.0, 3.0, 4.0])]).unwrap();
    let pth = root.join("crates/seeker-model/tests/fixtures/authors/wrapped.pth");
    // A robomimic file as h5py writes it: variable-length string attributes and filter keys.
    let h5py_dir = dir.join("h5py");
    std::fs::create_dir_all(&h5py_dir).unwrap();
    support::run_python(&[
        root.join("scripts/fixtures/make_robomimic.py").as_os_str(),
        h5py_dir.as_os_str(),
    ]);
    vec![
        ("dataset", gz),
        ("dataset", lzf),
        ("dataset", raw),
        ("rois", rois),
        ("safetensors", st),
        ("npz", npz),
        ("pth", pth),
        ("config", root.join("configs/seeker.toml")),
        ("config", root.join("configs/policy/seeker.toml")),
        ("config", root.join("configs/policy/dp3_seeker.toml")),
        // Last, so the cases above keep their mutations.
        ("dataset", h5py_dir.join("valid_gzip_auto.hdf5")),
    ]
}

/// One seeded mutation of `bytes`.
fn mutate(bytes: &[u8], rng: &mut ChaCha8Rng) -> (String, Vec<u8>) {
    let mut b = bytes.to_vec();
    let len = b.len();
    match rng.random_range(0..4) {
        0 => {
            let at = rng.random_range(0..len);
            b.truncate(at);
            (format!("truncated to {at} bytes"), b)
        }
        1 => {
            let flips = rng.random_range(1..=16);
            for _ in 0..flips {
                let at = rng.random_range(0..len);
                b[at] ^= 1 << rng.random_range(0..8);
            }
            (format!("{flips} bits flipped"), b)
        }
        2 => {
            // A length, offset or count field made extreme.
            let values: [&[u8]; 4] = [
                &[0xff; 8],
                &[0; 8],
                &[0xff, 0xff, 0xff, 0x7f],
                &[0x00, 0x00, 0x00, 0x80],
            ];
            let v = values[rng.random_range(0..values.len())];
            let at = rng.random_range(0..len.saturating_sub(v.len()).max(1));
            let end = (at + v.len()).min(len);
            b[at..end].copy_from_slice(&v[..end - at]);
            (format!("{} bytes at {at} overwritten", end - at), b)
        }
        _ => {
            // A span duplicated or cut out.
            let at = rng.random_range(0..len);
            let n = rng.random_range(1..=(len - at).min(512));
            if rng.random_bool(0.5) {
                let span = b[at..at + n].to_vec();
                b.splice(at..at, span);
                (format!("{n} bytes at {at} repeated"), b)
            } else {
                b.drain(at..at + n);
                (format!("{n} bytes at {at} cut"), b)
            }
        }
    }
}

/// A LeRobot v3 folder (`scripts/fixtures/make_lerobot.py`, 64-pixel AV1 frames: SVT-AV1's
/// smallest) and the files of it that are mutated, relative to it.
fn lerobot_seed(dir: &Path) -> (PathBuf, Vec<&'static str>) {
    let src = dir.join("for_lerobot.hdf5");
    make_dataset_of(&src, Compression::Gzip(4), 64);
    let folder = dir.join("lerobot_seed");
    support::make_lerobot(&src, &folder, &["--episodes-per-file", "1"]);
    let files = vec![
        "meta/info.json",
        "meta/tasks.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "data/chunk-000/file-000.parquet",
        "videos/observation.images.agentview/chunk-000/file-000.mp4",
    ];
    (folder, files)
}

/// A copy of the folder `src` at `dst` (replacing it).
fn copy_folder(src: &Path, dst: &Path) {
    let _ = std::fs::remove_dir_all(dst);
    let status = Command::new("cp")
        .arg("-r")
        .arg(src)
        .arg(dst)
        .status()
        .unwrap();
    assert!(status.success());
}

#[derive(Default, Debug)]
struct Outcomes {
    ok: usize,
    refused: usize,
}

impl Outcomes {
    /// Counts a case that ended in `ok` or in a one-line `error: …` with status 1; false for
    /// anything else (a failure).
    fn count(&mut self, code: Option<i32>, err: &str) -> bool {
        let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
        match code {
            Some(0) => self.ok += 1,
            Some(1) if lines.len() == 1 && lines[0].starts_with("error: ") => self.refused += 1,
            _ => return false,
        }
        true
    }
}

/// Runs `seeker check --as kind file` under a 2 GiB address-space limit and a 60 s clock.
fn check(kind: &str, file: &Path) -> (Option<i32>, String, Duration) {
    let mut child = Command::new("prlimit")
        .arg(format!("--as={}", 2u64 << 30))
        .arg(env!("CARGO_BIN_EXE_seeker"))
        .args(["check", "--as", kind, s(file)])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("prlimit (util-linux) runs the cases");
    let t = Instant::now();
    let status = loop {
        if let Some(st) = child.try_wait().unwrap() {
            break Some(st);
        }
        if t.elapsed() > Duration::from_secs(60) {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    let mut err = String::new();
    if let Some(mut e) = child.stderr.take() {
        use std::io::Read;
        let _ = e.read_to_string(&mut err);
    }
    let code = status.and_then(|st| {
        use std::os::unix::process::ExitStatusExt;
        match st.signal() {
            Some(sig) => Some(-sig),
            None => st.code(),
        }
    });
    (code, err, t.elapsed())
}

#[test]
fn every_mutated_file_ends_in_ok_or_one_line_error() {
    // CI's bounded run; `SEEKER_HOSTILE_CASES=2000 SEEKER_HOSTILE_SEED=7` runs a longer one.
    let env = |k: &str, d: u64| {
        std::env::var(k)
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(d)
    };
    let cases_per_seed = env("SEEKER_HOSTILE_CASES", 100) as usize;
    let dir = tempfile::tempdir().unwrap();
    let seeds = seeds(dir.path());
    // The seeds themselves are sound.
    for (kind, path) in &seeds {
        let (code, err, _) = check(kind, path);
        assert_eq!(code, Some(0), "{kind} {}: {err}", path.display());
    }
    let mut rng = ChaCha8Rng::seed_from_u64(env("SEEKER_HOSTILE_SEED", 22));
    let mut tally: BTreeMap<&str, Outcomes> = BTreeMap::new();
    let mut failures = Vec::new();
    // A LeRobot folder: one of its files mutated per case.
    let (folder, files) = lerobot_seed(dir.path());
    let (code, err, _) = check("dataset", &folder);
    assert_eq!(code, Some(0), "{}: {err}", folder.display());
    let case_dir = dir.path().join("lerobot_case");
    for rel in &files {
        let bytes = std::fs::read(folder.join(rel)).unwrap();
        for case in 0..cases_per_seed {
            let (what, mutated) = mutate(&bytes, &mut rng);
            copy_folder(&folder, &case_dir);
            std::fs::write(case_dir.join(rel), &mutated).unwrap();
            let (code, err, took) = check("dataset", &case_dir);
            if !tally.entry("lerobot").or_default().count(code, &err) {
                let keep = dir.path().join(format!("failure-lerobot-{case}"));
                copy_folder(&case_dir, &keep);
                failures.push(format!(
                    "lerobot {rel} ({what}): exit {code:?} after {:.1} s: {}",
                    took.as_secs_f64(),
                    err.trim()
                ));
            }
        }
    }
    for (kind, path) in &seeds {
        let bytes = std::fs::read(path).unwrap();
        let ext = path.extension().unwrap().to_string_lossy().into_owned();
        for case in 0..cases_per_seed {
            let (what, mutated) = mutate(&bytes, &mut rng);
            let file = dir.path().join(format!("case.{ext}"));
            std::fs::write(&file, &mutated).unwrap();
            let (code, err, took) = check(kind, &file);
            if !tally.entry(kind).or_default().count(code, &err) {
                let keep = dir.path().join(format!("failure-{kind}-{case}.{ext}"));
                std::fs::copy(&file, &keep).unwrap();
                failures.push(format!(
                    "{kind} from {} ({what}): exit {code:?} after {:.1} s: {}",
                    path.display(),
                    took.as_secs_f64(),
                    err.trim()
                ));
            }
        }
    }
    let total: usize = tally.values().map(|t| t.ok + t.refused).sum::<usize>() + failures.len();
    eprintln!(
        "hostile input: {total} cases, {tally:?}, {} failures",
        failures.len()
    );
    if !failures.is_empty() {
        // Keep the failing files for a look.
        let kept = dir.keep();
        panic!(
            "{} of {total} cases did not end in ok or a one-line error (files in {}):\n{}",
            failures.len(),
            kept.display(),
            failures.join("\n")
        );
    }
}
