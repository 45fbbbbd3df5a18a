//! Crash safety, proven: `features`, `train`, `extract`, `sim collect` and `sim rerender` are
//! killed with SIGKILL at seeded random points, then started again until they finish.
//!
//! For every verb the harness checks that
//! - the finished output is byte-identical to an uninterrupted run's (for `train`: the same
//!   loss at every step and the same bytes in every weight tensor, since its log also records
//!   wall-clock rates and burn orders the weight file's header by hash);
//! - no temporary file is left behind;
//! - an earlier output in the same place is never damaged: after every kill it is either
//!   untouched or already the finished new output.
//!
//! Kill points are drawn uniformly over the uninterrupted run's duration from a generator
//! seeded per verb, so a run is repeatable in what it tries, though not in where each kill
//! lands (that depends on the machine's speed; the checks do not). At least [`KILLS`] kills
//! land per verb, [`SIM_KILLS`] for the simulator's verbs. The counts are printed
//! (`cargo test -- --nocapture`).

mod support;

use std::collections::BTreeMap;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seeker_data::{DatasetWriter, WriteOptions};
use support::weights;

/// Kills that must land per verb.
const KILLS: usize = 20;
/// Kills per round before a round is let finish (so every round ends).
const KILLS_PER_ROUND: usize = 8;
/// Kills that must land for `sim collect` and `sim rerender`: one round. Each of their starts
/// also starts the Python sim server and its MuJoCo scene, so 20 kills made `sim rerender`
/// alone the longest test of the suite (993 s of the binary's 1 186 s, beside a training run;
/// docs/decisions.md).
const SIM_KILLS: usize = KILLS_PER_ROUND;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn seeker_cmd(args: &[String]) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_seeker"));
    c.args(args)
        .env("SEEKER_PYTHON", support::python())
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    c
}

/// Runs to the end, uninterrupted: its duration.
fn run_clean(args: &[String]) -> Duration {
    let t = Instant::now();
    let out = seeker_cmd(args).output().unwrap();
    assert!(
        out.status.success(),
        "seeker {}: {}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    t.elapsed()
}

/// Every file under `dir` (or `dir` itself, a file): relative path → bytes.
fn files(dir: &Path) -> BTreeMap<String, Vec<u8>> {
    let mut out = BTreeMap::new();
    if dir.is_file() {
        out.insert(String::new(), std::fs::read(dir).unwrap());
        return out;
    }
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
                out.insert(rel, std::fs::read(&p).unwrap());
            }
        }
    }
    out
}

/// Names under `dir` that are temporary files of ours (`.NAME.partial-…`, `.NAME.partial`).
fn temporaries(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            if name.contains(".partial") {
                out.push(p.display().to_string());
            }
            if p.is_dir() {
                stack.push(p);
            }
        }
    }
    out
}

/// Same file sets with the same bytes; names the first difference.
fn assert_same_files(
    verb: &str,
    got: &BTreeMap<String, Vec<u8>>,
    want: &BTreeMap<String, Vec<u8>>,
) {
    let names = |m: &BTreeMap<String, Vec<u8>>| m.keys().cloned().collect::<Vec<_>>();
    assert_eq!(names(got), names(want), "{verb}: the files differ");
    for (k, v) in want {
        assert!(
            got[k] == *v,
            "{verb}: {k} differs from the uninterrupted run's"
        );
    }
}

/// A round's end for a verb writing one file: `out` holds `want`'s bytes, and no temporary
/// file is left under `dir`.
fn finished_as(verb: &str, out: &Path, want: &[u8], dir: &Path) {
    assert!(
        std::fs::read(out).unwrap() == want,
        "{verb}: the output differs"
    );
    assert_eq!(temporaries(dir), Vec::<String>::new());
}

#[derive(Debug, Default)]
struct Tally {
    kills: usize,
    rounds: usize,
    starts: usize,
}

/// Kills and restarts a verb until [`KILLS`] kills have landed ([`SIM_KILLS`] for `sim …`), in
/// rounds: each round starts from `fresh()`, is killed at random points (at most
/// [`KILLS_PER_ROUND`] times) and restarted with `args(true)` until a start finishes, then
/// `finished()` checks the output. After every kill, `after_kill()` checks what must hold at
/// any instant.
fn torture(
    verb: &str,
    seed: u64,
    clean: Duration,
    args: &dyn Fn(bool) -> Vec<String>,
    fresh: &dyn Fn(),
    after_kill: &dyn Fn(),
    finished: &dyn Fn(),
) -> Tally {
    let kills = if verb.starts_with("sim ") {
        SIM_KILLS
    } else {
        KILLS
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut tally = Tally::default();
    while tally.kills < kills {
        tally.rounds += 1;
        fresh();
        let mut resume = false;
        let mut in_round = 0;
        loop {
            let a = args(resume);
            let mut child = seeker_cmd(&a).spawn().unwrap();
            tally.starts += 1;
            let kill_at =
                (in_round < KILLS_PER_ROUND).then(|| clean.mul_f64(rng.random_range(0.0..1.0)));
            let t = Instant::now();
            let status = loop {
                if let Some(st) = child.try_wait().unwrap() {
                    break Some(st);
                }
                if kill_at.is_some_and(|k| t.elapsed() >= k) {
                    child.kill().unwrap(); // SIGKILL
                    child.wait().unwrap();
                    break None;
                }
                std::thread::sleep(Duration::from_millis(2));
            };
            match status {
                Some(st) => {
                    let mut err = String::new();
                    if let Some(mut e) = child.stderr.take() {
                        use std::io::Read;
                        let _ = e.read_to_string(&mut err);
                    }
                    assert!(st.success(), "{verb}: seeker {}: {err}", a.join(" "));
                    break;
                }
                None => {
                    tally.kills += 1;
                    in_round += 1;
                    after_kill();
                    resume = true;
                }
            }
        }
        finished();
    }
    eprintln!(
        "{verb}: {} kills over {} rounds, {} starts (uninterrupted run {:.2} s)",
        tally.kills,
        tally.rounds,
        tally.starts,
        clean.as_secs_f64()
    );
    tally
}

/// Demos of a moving red square on grey, with actions, eef and a task for Seeker.
fn make_dataset(path: &Path, lens: &[usize]) {
    let mut w = DatasetWriter::create(
        path,
        &serde_json::json!({"env_name": "Stack"}),
        WriteOptions::default(),
    )
    .unwrap();
    for &n in lens {
        let mut d = w.demo().unwrap();
        let side = 128;
        let mut px = vec![90u8; n * side * side * 3];
        let (mut eef, mut actions, mut grip) = (vec![], vec![], vec![]);
        for t in 0..n {
            let x = 10 + t * 80 / n.max(1);
            for y in 50..74 {
                for xx in x..x + 24 {
                    let i = ((t * side + y) * side + xx) * 3;
                    px[i..i + 3].copy_from_slice(&[220, 20, 20]);
                }
            }
            eef.extend([x as f64 / 100.0, 0.0, 0.0]);
            actions.extend([t as f64 / n as f64, 0.1, 0.0, 0.0, 0.0, 0.0, -1.0]);
            grip.extend([0.04, -0.04]);
        }
        d.write("actions", &[n, 7], &actions).unwrap();
        d.write("obs/agentview_image", &[n, side, side, 3], &px)
            .unwrap();
        d.write("obs/robot0_eef_pos", &[n, 3], &eef).unwrap();
        d.write("obs/robot0_gripper_qpos", &[n, 2], &grip).unwrap();
        d.finish().unwrap();
    }
    w.finish().unwrap();
}

fn features_args(data: &Path, out: &Path) -> Vec<String> {
    [
        "features",
        "--dataset",
        s(data),
        "--weights",
        s(&weights("efficientnet-lite0.safetensors")),
        "--out",
        s(out),
        "--augment",
        "1",
    ]
    .map(String::from)
    .to_vec()
}

fn write_config(path: &Path, data: &Path, feats: &Path, run: &Path, steps: usize) {
    support::TinySeeker {
        data,
        features: feats,
        run,
        task: "push the red square",
        steps,
        checkpoint_every: 2,
        tau_steps: 4,
    }
    .write(path);
}

/// step → loss, from a run's metrics log.
fn losses(run: &Path) -> Vec<(u64, f64)> {
    std::fs::read_to_string(run.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (v["step"].as_u64().unwrap(), v["loss"].as_f64().unwrap())
        })
        .collect()
}

/// The newest checkpoint's weights (`readout.safetensors`, what `extract` loads): name →
/// (dtype, shape, bytes). burn writes the header's metadata in hash order, so the file's
/// bytes vary from run to run while every tensor's bytes do not.
fn checkpoint_weights(run: &Path) -> BTreeMap<String, (String, Vec<u64>, Vec<u8>)> {
    let latest = std::fs::read_to_string(run.join("latest")).unwrap();
    let bytes = std::fs::read(run.join(latest.trim()).join("readout.safetensors")).unwrap();
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    let data = &bytes[8 + n..];
    let mut out = BTreeMap::new();
    for (name, t) in header.as_object().unwrap() {
        if name == "__metadata__" {
            continue;
        }
        let off: Vec<usize> = t["data_offsets"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let shape = t["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap())
            .collect();
        out.insert(
            name.clone(),
            (t["dtype"].to_string(), shape, data[off[0]..off[1]].to_vec()),
        );
    }
    assert!(!out.is_empty());
    out
}

/// `features`, `train` and `extract` under the harness, on one small dataset.
#[test]
fn features_train_and_extract_survive_sigkill_and_resume_to_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("push.hdf5");
    make_dataset(&data, &[10, 9, 11, 8]);
    let dataset_bytes = std::fs::read(&data).unwrap();

    // features: the cache folder, with another cache beside it that must stay whole.
    let want_feats = dir.path().join("want.features");
    let clean = run_clean(&features_args(&data, &want_feats));
    let want = files(&want_feats);
    let earlier = dir.path().join("earlier.features");
    run_clean(&features_args(&data, &earlier));
    let earlier_bytes = files(&earlier);
    let feats = dir.path().join("push.features");
    let tally = torture(
        "features",
        1,
        clean,
        &|_| features_args(&data, &feats),
        &|| {
            let _ = std::fs::remove_dir_all(&feats);
        },
        &|| {
            assert_same_files("features (earlier cache)", &files(&earlier), &earlier_bytes);
            assert!(
                std::fs::read(&data).unwrap() == dataset_bytes,
                "the dataset changed"
            );
        },
        &|| {
            assert_same_files("features", &files(&feats), &want);
            assert_eq!(temporaries(dir.path()), Vec::<String>::new());
        },
    );
    assert!(tally.kills >= KILLS);

    // train: the same loss at every step and the same weights; the newest checkpoint always
    // opens whole.
    let steps = 12;
    let want_run = dir.path().join("want-run");
    let want_cfg = dir.path().join("want.toml");
    write_config(&want_cfg, &data, &want_feats, &want_run, steps);
    let train = |cfg: &Path, resume: bool| {
        let mut a = vec!["train".to_string(), "--config".into(), s(cfg).into()];
        if resume {
            a.push("--resume".into());
        }
        a
    };
    let clean = run_clean(&train(&want_cfg, false));
    let want_losses = losses(&want_run);
    assert_eq!(want_losses.len(), steps);
    let want_weights = checkpoint_weights(&want_run);
    let run = dir.path().join("run");
    let cfg = dir.path().join("seeker.toml");
    write_config(&cfg, &data, &want_feats, &run, steps);
    let tally = torture(
        "train",
        2,
        clean,
        &|resume| train(&cfg, resume && run.join("latest").exists()),
        &|| {
            let _ = std::fs::remove_dir_all(&run);
        },
        &|| {
            if run.join("latest").exists() {
                let ckpt = seeker_model::checkpoint::Checkpoint::open(&run);
                assert!(
                    ckpt.is_ok(),
                    "train: the newest checkpoint does not open: {:?}",
                    ckpt.err()
                );
            }
        },
        &|| {
            assert_eq!(losses(&run), want_losses, "train: the loss curve differs");
            assert!(
                checkpoint_weights(&run) == want_weights,
                "train: the weights differ from the uninterrupted run's"
            );
            assert_eq!(temporaries(&run), Vec::<String>::new());
        },
    );
    assert!(tally.kills >= KILLS);

    // extract: a sidecar written over an earlier one, which stays whole until the new one is.
    // From pixels (the backbone runs here), so that the run lasts long enough for kills to
    // land all through it, the final write included.
    let effnet = weights("efficientnet-lite0.safetensors");
    let extract = |out: &Path| -> Vec<String> {
        [
            "extract",
            "--checkpoint",
            s(&want_run),
            "--dataset",
            s(&data),
            "--weights",
            s(&effnet),
            "--out",
            s(out),
            "--overwrite",
        ]
        .map(String::from)
        .to_vec()
    };
    let want_rois = dir.path().join("want.rois.hdf5");
    let clean = run_clean(&extract(&want_rois));
    let want = std::fs::read(&want_rois).unwrap();
    let again = dir.path().join("again.rois.hdf5");
    run_clean(&extract(&again));
    assert!(
        std::fs::read(&again).unwrap() == want,
        "extract: two uninterrupted runs differ"
    );
    let rois = dir.path().join("push.rois.hdf5");
    let earlier_rois = std::cell::RefCell::new(Vec::new());
    let tally = torture(
        "extract",
        3,
        clean,
        &|_| extract(&rois),
        // The earlier output: a copy of the sidecar made by another checkpoint of the run.
        &|| {
            let earlier = [
                "extract",
                "--checkpoint",
                s(&run.join("checkpoint-000010")),
                "--dataset",
                s(&data),
                "--features",
                s(&want_feats),
                "--out",
                s(&rois),
                "--overwrite",
            ]
            .map(String::from);
            run_clean(&earlier);
            let bytes = std::fs::read(&rois).unwrap();
            assert!(
                bytes != want,
                "the earlier sidecar must differ from the new one"
            );
            *earlier_rois.borrow_mut() = bytes;
        },
        &|| {
            let now = std::fs::read(&rois).unwrap();
            assert!(
                now == *earlier_rois.borrow() || now == want,
                "extract: after a kill the sidecar is neither the earlier one nor the new one"
            );
            assert!(seeker_data::RoiFile::open(&rois).is_ok());
        },
        &|| {
            assert!(
                std::fs::read(&rois).unwrap() == want,
                "extract: the sidecar differs"
            );
            assert_eq!(temporaries(dir.path()), Vec::<String>::new());
        },
    );
    assert!(tally.kills >= KILLS);
}

/// `sim collect` of `episodes` Lift demos at 32 px from the agentview, into `out`.
fn lift_collect_args(out: &Path, episodes: usize) -> Vec<String> {
    [
        "sim",
        "collect",
        "--task",
        "Lift",
        "--episodes",
        &episodes.to_string(),
        "--out",
        s(out),
        "--image-size",
        "32",
        "--cameras",
        "agentview",
    ]
    .map(String::from)
    .to_vec()
}

/// `sim collect` under the harness (the real simulator, `scripts/setup.sh`): extending an
/// earlier collection from one Lift demo to three.
#[test]
fn sim_collect_survives_sigkill_and_resumes_to_the_same_bytes() {
    let dir = tempfile::tempdir().unwrap();
    let collect = lift_collect_args;
    let first = dir.path().join("first.hdf5");
    run_clean(&collect(&first, 1));
    let earlier = std::fs::read(&first).unwrap();
    let want_path = dir.path().join("want.hdf5");
    std::fs::copy(&first, &want_path).unwrap();
    let clean = run_clean(&collect(&want_path, 3));
    let want = std::fs::read(&want_path).unwrap();
    assert!(want != earlier);
    let out = dir.path().join("lift.hdf5");
    let parts = dir.path().join("lift.hdf5.parts");
    let tally = torture(
        "sim collect",
        4,
        clean,
        &|_| collect(&out, 3),
        &|| {
            let _ = std::fs::remove_dir_all(&parts);
            std::fs::copy(&first, &out).unwrap();
        },
        &|| {
            let now = std::fs::read(&out).unwrap();
            assert!(
                now == earlier || now == want,
                "sim collect: after a kill the output is neither the earlier one nor the new one"
            );
        },
        &|| finished_as("sim collect", &out, &want, dir.path()),
    );
    assert!(tally.kills >= SIM_KILLS);
}

/// `sim rerender` under the harness (the real simulator): three Lift demos re-rendered on
/// three table textures, with depth. Before the torture, one deterministic resume: a run
/// killed once its first part is written, restarted, keeps that part as it was (the same file)
/// and goes on from the next demo.
#[test]
fn sim_rerender_survives_sigkill_and_resumes_from_its_parts() {
    use std::os::unix::fs::MetadataExt;
    let dir = tempfile::tempdir().unwrap();
    let source = dir.path().join("lift.hdf5");
    run_clean(&lift_collect_args(&source, 3));
    let rerender = |out: &Path| -> Vec<String> {
        [
            "sim",
            "rerender",
            "--dataset",
            s(&source),
            "--out",
            s(out),
            "--table-texture-every",
            "1",
            "--texture-count",
            "3",
            "--depth",
            "--depth-size",
            "16",
        ]
        .map(String::from)
        .to_vec()
    };
    let want_path = dir.path().join("want.hdf5");
    let clean = run_clean(&rerender(&want_path));
    let want = std::fs::read(&want_path).unwrap();
    assert!(
        !dir.path().join("want.hdf5.parts").exists(),
        "the parts folder stays after a finished run"
    );

    let out = dir.path().join("tex.hdf5");
    let parts = dir.path().join("tex.hdf5.parts");
    // Starts a run and kills it as soon as `part` exists.
    let kill_once = |part: &Path| {
        let mut child = seeker_cmd(&rerender(&out)).spawn().unwrap();
        let t = Instant::now();
        while !part.exists() {
            assert!(
                child.try_wait().unwrap().is_none(),
                "the run ended before writing {part:?}"
            );
            assert!(
                t.elapsed() < Duration::from_secs(300),
                "no {part:?} after 300 s"
            );
            std::thread::sleep(Duration::from_millis(2));
        }
        child.kill().unwrap();
        child.wait().unwrap();
    };
    let first = parts.join("demo_000000.hdf5");
    kill_once(&first);
    let (inode, bytes) = (
        std::fs::metadata(&first).unwrap().ino(),
        std::fs::read(&first).unwrap(),
    );
    kill_once(&parts.join("demo_000001.hdf5"));
    assert_eq!(
        std::fs::metadata(&first).unwrap().ino(),
        inode,
        "the first part was rendered again"
    );
    assert!(std::fs::read(&first).unwrap() == bytes);
    run_clean(&rerender(&out));
    assert!(
        std::fs::read(&out).unwrap() == want,
        "sim rerender: the resumed output differs"
    );
    assert!(!parts.exists());

    let tally = torture(
        "sim rerender",
        5,
        clean,
        &|_| rerender(&out),
        &|| {
            let _ = std::fs::remove_dir_all(&parts);
            let _ = std::fs::remove_file(&out);
        },
        &|| {
            assert!(
                !out.exists() || std::fs::read(&out).unwrap() == want,
                "sim rerender: after a kill the output exists and is not the finished one"
            );
        },
        &|| finished_as("sim rerender", &out, &want, dir.path()),
    );
    assert!(tally.kills >= SIM_KILLS);
}
