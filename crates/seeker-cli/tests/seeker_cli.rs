//! `seeker train`, `extract`, `eval-roi` and `viz` end to end on a small dataset made here
//! (real EfficientNet-Lite0 tokens and MiniLM task embeddings, from `scripts/setup.sh`).

mod support;

use std::path::{Path, PathBuf};

use seeker_data::{DatasetWriter, WriteOptions};
use support::{make_lerobot, run_python, same_scores, seeker, weights};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Demos of `lens` frames with everything `eval-roi` reads: a red square that moves (the
/// picked object), a green one (the target), boxes, stages and a camera looking down.
fn make_dataset(path: &Path, lens: &[usize]) {
    make_dataset_with(path, lens, false)
}

/// [`make_dataset`], with `obs/robot0_eef_quat` when `quat` (a policy reads it).
fn make_dataset_with(path: &Path, lens: &[usize], quat: bool) {
    let mut w = DatasetWriter::create(
        path,
        &serde_json::json!({"env_name": "Stack"}),
        WriteOptions::default(),
    )
    .unwrap();
    for &n in lens {
        let mut d = w.demo().unwrap();
        let mut px = vec![90u8; n * 240 * 240 * 3];
        let (mut a_box, mut b_box, mut oracle) = (vec![], vec![], vec![]);
        let (mut stage, mut picked, mut target) = (vec![], vec![], vec![]);
        let (mut eef, mut actions, mut grip) = (vec![], vec![], vec![]);
        let (mut k, mut wfc) = (vec![], vec![]);
        for t in 0..n {
            let x = 40 + (t * 120 / n.max(1));
            for y in 100..124 {
                for xx in x..x + 24 {
                    let i = ((t * 240 + y) * 240 + xx) * 3;
                    px[i..i + 3].copy_from_slice(&[220, 20, 20]);
                }
            }
            for y in 150..174 {
                for xx in 170..194 {
                    let i = ((t * 240 + y) * 240 + xx) * 3;
                    px[i..i + 3].copy_from_slice(&[20, 200, 20]);
                }
            }
            let a = [x as f32, 100.0, x as f32 + 24.0, 124.0];
            let b = [170.0f32, 150.0, 194.0, 174.0];
            a_box.extend(a);
            b_box.extend(b);
            let st = (t * 5 / n) as i64;
            stage.push(st);
            picked.push(0i64);
            target.push(1i64);
            oracle.extend(if st <= 1 { a } else { [a[0], a[1], b[2], b[3]] });
            // eef above the red square; camera 1 m above the origin looking down (OpenCV axes).
            eef.extend([(x as f64 - 120.0) / 200.0, 0.0, 0.0]);
            actions.extend([
                (t as f64) / n as f64,
                0.1,
                0.0,
                0.0,
                0.0,
                0.0,
                -1.0 + t as f64 / n as f64,
            ]);
            grip.extend([0.04 - 0.001 * t as f64, -0.04 + 0.001 * t as f64]);
            k.extend([200.0, 0.0, 120.0, 0.0, 200.0, 120.0, 0.0, 0.0, 1.0]);
            wfc.extend([
                1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 1.0,
            ]);
        }
        d.write("actions", &[n, 7], &actions).unwrap();
        d.write("obs/agentview_image", &[n, 240, 240, 3], &px)
            .unwrap();
        // The wrist camera: the same scene mirrored left to right.
        let mut eih = px.clone();
        for row in eih.chunks_exact_mut(240 * 3) {
            let mirrored: Vec<u8> = row.chunks_exact(3).rev().flatten().copied().collect();
            row.copy_from_slice(&mirrored);
        }
        d.write("obs/robot0_eye_in_hand_image", &[n, 240, 240, 3], &eih)
            .unwrap();
        d.write("obs/robot0_eef_pos", &[n, 3], &eef).unwrap();
        d.write("obs/robot0_gripper_qpos", &[n, 2], &grip).unwrap();
        if quat {
            // A slow turn about z: (x, y, z, w).
            let q: Vec<f64> = (0..n)
                .flat_map(|t| {
                    let a = 0.01 * t as f64;
                    [0.0, 0.0, a.sin(), a.cos()]
                })
                .collect();
            d.write("obs/robot0_eef_quat", &[n, 4], &q).unwrap();
        }
        d.write("obs/agentview_bbox_cubeA", &[n, 4], &a_box)
            .unwrap();
        d.write("obs/agentview_bbox_cubeB", &[n, 4], &b_box)
            .unwrap();
        d.write("obs/oracle_bbox_agentview", &[n, 4], &oracle)
            .unwrap();
        d.write("obs/stage", &[n], &stage).unwrap();
        d.write("obs/stage_object", &[n], &picked).unwrap();
        d.write("obs/stage_target", &[n], &target).unwrap();
        d.write("obs/agentview_intrinsics", &[n, 9], &k).unwrap();
        d.write("obs/agentview_world_from_camera", &[n, 16], &wfc)
            .unwrap();
        d.string_attr("objects", "cubeA,cubeB").unwrap();
        d.finish().unwrap();
    }
    w.finish().unwrap();
}

fn features(data: &Path, out: &Path) {
    features_of(data, out, "agentview");
}

fn features_of(data: &Path, out: &Path, camera: &str) {
    let w = weights("efficientnet-lite0.safetensors");
    let (code, _, err) = seeker(&[
        "features",
        "--dataset",
        s(data),
        "--camera",
        camera,
        "--weights",
        s(&w),
        "--out",
        s(out),
        "--augment",
        "1",
    ]);
    assert_eq!(code, 0, "{err}");
}

fn config(dir: &Path, data: &Path, feats: &Path, run: &Path) -> PathBuf {
    let p = dir.join("seeker.toml");
    support::TinySeeker {
        data,
        features: feats,
        run,
        task: "stack the red cube on the green cube",
        steps: 6,
        checkpoint_every: 1,
        tau_steps: 2,
    }
    .write(&p);
    p
}

/// `seeker extract --checkpoint run --dataset data <source_flag> <source> --out out`.
fn extract(run: &Path, data: &Path, source_flag: &str, source: &Path, out: &Path) -> (i32, String) {
    let (code, _, err) = seeker(&[
        "extract",
        "--checkpoint",
        s(run),
        "--dataset",
        s(data),
        source_flag,
        s(source),
        "--out",
        s(out),
    ]);
    (code, err)
}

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

#[test]
fn train_resume_extract_evaluate_and_draw() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("stack.hdf5");
    make_dataset(&data, &[20, 18]);
    let feats = dir.path().join("stack.features");
    features(&data, &feats);
    let run = dir.path().join("run");
    let cfg = config(dir.path(), &data, &feats, &run);

    // Data-parallel training needs a GPU build: on flex it is one line, before any work.
    if seeker_model::device::backend_name() == "flex" {
        let two = dir.path().join("two_devices.toml");
        let text = std::fs::read_to_string(&cfg).unwrap();
        std::fs::write(
            &two,
            text.replace("[schedule]\n", "[schedule]\ndevices = 2\n"),
        )
        .unwrap();
        let (code, _, err) = seeker(&["train", "--config", s(&two), "--quiet"]);
        assert_eq!(code, 1, "{err}");
        assert!(
            err.contains("schedule.devices = 2: the flex backend has one device")
                && err.trim().lines().count() == 1,
            "{err}"
        );
        assert!(!run.exists(), "a refused run must leave no folder");
    }

    // Straight run: every stage (coarse, + fine from τ = 2, trimming from 2τ = 4).
    let (code, _, err) = seeker(&["train", "--config", s(&cfg), "--quiet"]);
    assert_eq!(code, 0, "{err}");
    let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let stages: Vec<String> = log
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["stage"]
                .as_str()
                .unwrap()
                .to_string()
        })
        .collect();
    assert_eq!(
        stages,
        [
            "coarse",
            "coarse",
            "coarse+fine",
            "coarse+fine",
            "trimming",
            "trimming"
        ]
    );
    let ckpt = run.join("checkpoint-000006");
    for f in [
        "readout.safetensors",
        "meta.json",
        "normalizers.json",
        "config.toml",
        "state/optim.bpk",
    ] {
        assert!(ckpt.join(f).exists(), "{f} missing");
    }
    // The two newest are kept, and the last ones before each trimming stage (τ = 2, 2τ = 4).
    for (step, kept) in [(1, false), (2, true), (3, false), (4, true), (5, true)] {
        let p = run.join(format!("checkpoint-{step:06}"));
        assert_eq!(p.exists(), kept, "{}", p.display());
    }
    assert_eq!(
        std::fs::read_to_string(run.join("latest")).unwrap(),
        "checkpoint-000006"
    );

    // An existing run is not overwritten; --until then --resume continues the same run.
    let (code, _, err) = seeker(&["train", "--config", s(&cfg), "--quiet"]);
    assert_eq!(code, 1);
    assert!(err.contains("--resume"), "{err}");
    let run2 = dir.path().join("run2");
    let (code, _, err) = seeker(&[
        "train",
        "--config",
        s(&cfg),
        "--run-dir",
        s(&run2),
        "--until",
        "3",
        "--quiet",
    ]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = seeker(&[
        "train",
        "--config",
        s(&cfg),
        "--run-dir",
        s(&run2),
        "--resume",
        "--quiet",
    ]);
    assert_eq!(code, 0, "{err}");
    let (a, b) = (losses(&run), losses(&run2));
    assert_eq!(
        a.iter().map(|x| x.0).collect::<Vec<_>>(),
        b.iter().map(|x| x.0).collect::<Vec<_>>()
    );
    for ((step, x), (_, y)) in a.iter().zip(&b) {
        assert!(
            (x - y).abs() <= 1e-3 * x.abs().max(1.0),
            "step {step}: loss {x} straight, {y} resumed"
        );
    }

    // ROIs to a sidecar; the dataset itself is untouched.
    let rois = dir.path().join("rois.hdf5");
    let (code, err) = extract(&run, &data, "--features", &feats, &rois);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("38 frames of 2 demos"), "{err}");

    // The same ROIs with the frames embedded here (--weights) instead of cached tokens: the
    // cache stores half precision, so the fused maps agree to that rounding.
    let rois_px = dir.path().join("rois_px.hdf5");
    let w = weights("efficientnet-lite0.safetensors");
    let (code, err) = extract(&run, &data, "--weights", &w, &rois_px);
    assert_eq!(code, 0, "{err}");
    let (a, b) = (
        seeker_data::Dataset::open_sidecar(&rois).unwrap(),
        seeker_data::Dataset::open_sidecar(&rois_px).unwrap(),
    );
    for demo in 0..2 {
        let fa = a.array(demo, "roi/fused").unwrap().read_all_f32().unwrap();
        let fb = b.array(demo, "roi/fused").unwrap().read_all_f32().unwrap();
        assert_eq!(fa.len(), fb.len());
        let worst = fa
            .iter()
            .zip(&fb)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-4, "demo {demo}: fused maps differ by {worst}");
    }
    // Checkpoint of other weights: refused in one line.
    let bad_w = dir.path().join("bad.safetensors");
    let mut bytes = std::fs::read(&w).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&bad_w, bytes).unwrap();
    let (code, err) = extract(&run, &data, "--weights", &bad_w, &dir.path().join("z.hdf5"));
    assert_eq!(code, 1);
    assert!(err.contains("SHA-256") && err.lines().count() == 1, "{err}");

    // Training from pixels (no `features`): the checkpoint records the same tokens, so the
    // cached features of the dataset serve its extraction.
    let run_px = dir.path().join("run_px");
    let text = std::fs::read_to_string(&cfg).unwrap();
    let text = text
        .replace(&format!("features = \"{}\"\n", s(&feats)), "")
        .replace(
            &format!("run_dir = \"{}\"", s(&run)),
            &format!("run_dir = \"{}\"", s(&run_px)),
        )
        .replace("steps = 6", "steps = 2")
        + &format!("[pixels]\nweights = \"{}\"\n", s(&w));
    let cfg_px = dir.path().join("pixels.toml");
    std::fs::write(&cfg_px, text).unwrap();
    let (code, _, err) = seeker(&["train", "--config", s(&cfg_px), "--quiet"]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("from pixels every step"), "{err}");
    let (code, err) = extract(
        &run_px,
        &data,
        "--features",
        &feats,
        &dir.path().join("rois_from_px.hdf5"),
    );
    assert_eq!(code, 0, "{err}");

    // Sequential second view: a wrist-camera Seeker whose head also sees the frozen
    // agentview Seeker's contexts, computed once per frame from that run.
    let wrist = dir.path().join("wrist.features");
    features_of(&data, &wrist, "robot0_eye_in_hand");
    let run_w = dir.path().join("run_wrist");
    let text = std::fs::read_to_string(&cfg).unwrap();
    let second = |first_feats: &Path| {
        text.replace(
            &format!("features = \"{}\"", s(&feats)),
            &format!(
                "features = \"{}\"\nfirst_view_features = \"{}\"",
                s(&wrist),
                s(first_feats)
            ),
        )
        .replace(
            &format!("run_dir = \"{}\"", s(&run)),
            &format!("run_dir = \"{}\"", s(&run_w)),
        )
        .replace("steps = 6", "steps = 2")
            + &format!("[first_view]\ncheckpoint = \"{}\"\n", s(&run))
    };
    let cfg_w = dir.path().join("wrist.toml");
    // The first view's features must be of the camera its Seeker saw.
    std::fs::write(&cfg_w, second(&wrist)).unwrap();
    let (code, _, err) = seeker(&["train", "--config", s(&cfg_w), "--quiet"]);
    assert_eq!(code, 1);
    assert!(
        err.contains("camera robot0_eye_in_hand") && err.lines().count() == 1,
        "{err}"
    );
    std::fs::write(&cfg_w, second(&feats)).unwrap();
    let (code, _, err) = seeker(&["train", "--config", s(&cfg_w), "--quiet"]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("first view:"), "{err}");
    let meta: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(run_w.join("checkpoint-000002/meta.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(meta["tokens"]["camera"], "robot0_eye_in_hand");
    assert_eq!(meta["first_view"]["camera"], "agentview");
    assert_eq!(meta["first_view"]["context_dim"], 32);
    assert!(meta["first_view"]["checkpoint"]
        .as_str()
        .unwrap()
        .ends_with("checkpoint-000006"));
    // Its ROIs are on the wrist camera's frames.
    let (code, err) = extract(
        &run_w,
        &data,
        "--features",
        &wrist,
        &dir.path().join("rois_wrist.hdf5"),
    );
    assert_eq!(code, 0, "{err}");

    let (code, out, err) = seeker(&[
        "eval-roi",
        "--dataset",
        s(&data),
        "--rois",
        s(&rois),
        "--compare",
        s(&rois),
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let r: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(r["frames"], 38);
    assert_eq!(r["compare_iou"], 1.0, "a file compared with itself");
    let all = &r["rows"][0];
    assert_eq!(
        (all["task"].as_str(), all["stage"].as_str()),
        (Some("all"), Some("all"))
    );
    assert_eq!(all["whole_frame"]["hit_rate"], 1.0);
    assert_eq!(all["whole_frame"]["mean_area"], 1.0);
    let ceiling = all["grid_ceiling"].as_f64().unwrap();
    assert!(ceiling > 0.3 && ceiling <= 1.0, "grid ceiling {ceiling}");
    let area = all["seeker"]["mean_area"].as_f64().unwrap();
    assert!(area > 0.0 && area <= 1.0, "{area}");
    assert!(all["seeker"]["peak_rate"].as_f64().is_some());
    let stages: Vec<&str> = r["rows"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|x| x["stage"].as_str())
        .collect();
    assert!(
        stages.contains(&"reach") && stages.contains(&"release"),
        "{stages:?}"
    );

    let viz = dir.path().join("viz");
    let eval_json = dir.path().join("eval.json");
    std::fs::write(&eval_json, &out).unwrap();
    let (code, _, err) = seeker(&[
        "viz",
        "--dataset",
        s(&data),
        "--rois",
        s(&rois),
        "--demo",
        "demo_1",
        "--out",
        s(&viz),
        "--frames",
        "4",
        "--eval-json",
        s(&eval_json),
        "--rerun",
        s(&viz.join("demo.rrd")),
    ]);
    assert_eq!(code, 0, "{err}");
    // The rerun recording, read back with rerun's own decoder: every entity once per frame.
    let rows = support::rrd_rows(&viz.join("demo.rrd"));
    let mut want: Vec<String> = ["image", "roi", "oracle", "attention", "mask"]
        .iter()
        .map(|e| format!("agentview/{e}"))
        .collect();
    for k in 0..4 {
        want.extend([format!("heads/{k}/map"), format!("heads/{k}/weight")]);
    }
    want.extend(["keyframe".into(), "stage".into()]);
    want.sort();
    assert_eq!(rows.keys().cloned().collect::<Vec<_>>(), want, "{rows:?}");
    assert!(
        rows.values().all(|&n| n == 18),
        "one row per frame of demo_1: {rows:?}"
    );
    let strip = image::open(viz.join("strip.png")).unwrap();
    assert_eq!(strip.width(), 4 * 244);
    let html = std::fs::read_to_string(viz.join("index.html")).unwrap();
    assert!(
        html.contains("strip.png") && html.contains("<svg") && html.contains("<table>"),
        "{html}"
    );
    let gif = std::fs::read(viz.join("rois.gif")).unwrap();
    assert_eq!(&gif[..3], b"GIF");

    // Bad input: features of another dataset, a checkpoint from another backbone.
    let other = dir.path().join("other.hdf5");
    make_dataset(&other, &[5]);
    let (code, err) = extract(
        &run,
        &other,
        "--features",
        &feats,
        &dir.path().join("x.hdf5"),
    );
    assert_eq!(code, 1);
    assert!(err.contains("another dataset"), "{err}");
    let foreign = dir.path().join("foreign");
    std::fs::create_dir_all(&foreign).unwrap();
    for f in ["readout.safetensors", "normalizers.json", "config.toml"] {
        std::fs::copy(ckpt.join(f), foreign.join(f)).unwrap();
    }
    let meta = std::fs::read_to_string(ckpt.join("meta.json")).unwrap();
    std::fs::write(
        foreign.join("meta.json"),
        meta.replace("efficientnet-lite0", "dinov2-vits14"),
    )
    .unwrap();
    let (code, err) = extract(
        &foreign,
        &data,
        "--features",
        &feats,
        &dir.path().join("y.hdf5"),
    );
    assert_eq!(code, 1);
    assert!(
        err.contains("expected dinov2-vits14") && err.lines().count() == 1,
        "{err}"
    );
    assert!(!dir.path().join("y.hdf5").exists());
}

/// A file written by h5py (not our writer) in robomimic's layout, whose ground truth has a
/// naming of its own: the oracle box as `obs/<camera>_target_box`, per-object boxes under
/// `obs/boxes/<object>/<camera>`, the stage as `obs/phase` with object indices of its own
/// names, the camera pose as `[T, 4, 4]`, K as an attribute of `data`, no `objects` attribute.
/// `features` → `train` → `extract` work on it as on any robomimic file; `eval-roi --keys`
/// then scores the ROIs with every figure, the same as on our naming of the same scene.
#[test]
fn a_foreign_file_trains_extracts_and_scores_through_a_key_map() {
    let dir = tempfile::tempdir().unwrap();
    let ours = dir.path().join("ours.hdf5");
    make_dataset(&ours, &[16]);
    let foreign = dir.path().join("foreign.hdf5");
    let script = r#"
import sys, json, h5py, numpy as np
src, dst = sys.argv[1], sys.argv[2]
with h5py.File(src, 'r') as a, h5py.File(dst, 'w') as b:
    d = b.create_group('data')
    d.attrs['env_args'] = json.dumps({'env_name': 'Stack', 'type': 1, 'env_kwargs': {}})
    d.attrs['agentview_K'] = a['data/demo_0/obs/agentview_intrinsics'][0].astype(np.float64)
    total = 0
    for name in a['data']:
        s, g = a['data'][name], d.create_group(name)
        n = s['actions'].shape[0]
        total += n
        g.attrs['num_samples'] = n
        g['actions'] = s['actions'][()]
        o = g.create_group('obs')
        for k in ('agentview_image', 'robot0_eye_in_hand_image', 'robot0_eef_pos', 'robot0_gripper_qpos'):
            o[k] = s['obs'][k][()]
        o['agentview_target_box'] = s['obs/oracle_bbox_agentview'][()]
        o['boxes/red/agentview'] = s['obs/agentview_bbox_cubeA'][()]
        o['boxes/green/agentview'] = s['obs/agentview_bbox_cubeB'][()]
        o['phase'] = s['obs/stage'][()]
        o['grasped'] = s['obs/stage_object'][()]
        o['placed'] = s['obs/stage_target'][()]
        o['agentview_extrinsics'] = s['obs/agentview_world_from_camera'][()].reshape(n, 4, 4)
    d.attrs['total'] = total
"#;
    run_python(&[
        "-c".as_ref(),
        script.as_ref(),
        ours.as_os_str(),
        foreign.as_os_str(),
    ]);
    let keys = dir.path().join("keys.toml");
    std::fs::write(
        &keys,
        r#"objects = ["red", "green"]
intrinsics_attr = "{camera}_K"
[keys]
"obs/oracle_bbox_{camera}" = "obs/{camera}_target_box"
"obs/{camera}_bbox_{object}" = "obs/boxes/{object}/{camera}"
"obs/stage" = "obs/phase"
"obs/stage_object" = "obs/grasped"
"obs/stage_target" = "obs/placed"
"obs/{camera}_world_from_camera" = "obs/{camera}_extrinsics"
"#,
    )
    .unwrap();
    let feats = dir.path().join("foreign.features");
    features(&foreign, &feats);
    let run = dir.path().join("run");
    let cfg = config(dir.path(), &foreign, &feats, &run);
    let (code, _, err) = seeker(&["train", "--config", s(&cfg), "--quiet"]);
    assert_eq!(code, 0, "{err}");
    let rois = dir.path().join("foreign.rois.hdf5");
    let (code, err) = extract(&run, &foreign, "--features", &feats, &rois);
    assert_eq!(code, 0, "{err}");
    let score = |data: &Path, extra: &[&str]| -> serde_json::Value {
        let mut a = vec![
            "eval-roi",
            "--dataset",
            s(data),
            "--rois",
            s(&rois),
            "--json",
        ];
        a.extend_from_slice(extra);
        let (code, out, err) = seeker(&a);
        assert_eq!(code, 0, "{err}");
        serde_json::from_str(&out).unwrap()
    };
    // Without the map: only the box figures, each left-out one named with its key.
    let (code, _, err) = seeker(&["eval-roi", "--dataset", s(&foreign), "--rois", s(&rois)]);
    assert_ne!(code, 0, "no oracle box under our name");
    assert!(err.contains("obs/oracle_bbox_agentview"), "{err}");
    let mapped = score(&foreign, &["--keys", s(&keys)]);
    assert_eq!(mapped["hit"], "target");
    assert!(
        mapped["unavailable"].as_array().unwrap().is_empty(),
        "{mapped}"
    );
    // The same ROIs scored on our naming of the same scene give the same figures.
    let native = score(&ours, &[]);
    let (a, b) = (
        mapped["rows"].as_array().unwrap(),
        native["rows"].as_array().unwrap(),
    );
    assert_eq!(a.len(), b.len());
    assert!(a.len() > 2, "per-stage rows");
    for (x, y) in a.iter().zip(b) {
        assert_eq!(x["stage"], y["stage"]);
        for fig in ["seeker", "eef_box_oracle_size", "centred_box"] {
            same_scores(&x[fig], &y[fig]);
        }
    }
}

/// Mean absolute difference of two frames.
fn mad(a: &[u8], b: &[u8]) -> f64 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (*x as f64 - *y as f64).abs())
        .sum::<f64>()
        / a.len() as f64
}

/// A LeRobot v3 folder (made by pyarrow and ffmpeg in LeRobot's layout: three episodes over
/// two data files and one AV1 video, the wrist camera as PNGs in the parquet) reads as the
/// robomimic file it came from, frame for frame; `inspect`, `features`, `train` and `extract`
/// take it; the ROIs come back as a sidecar and as a new feature in a copy of the folder.
#[test]
fn a_lerobot_v3_folder_is_read_trained_on_and_gets_its_rois_back() {
    use seeker_data::Dataset;
    let dir = tempfile::tempdir().unwrap();
    let ours = dir.path().join("ours.hdf5");
    make_dataset(&ours, &[16, 12, 14]);
    let lr = dir.path().join("lerobot");
    make_lerobot(&ours, &lr, &[]);

    let (code, out, err) = seeker(&["inspect", s(&lr), "--json"]);
    assert_eq!(code, 0, "{err}");
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(report["format"], "LeRobot v3.0");
    assert_eq!(report["demos"], 3);
    assert_eq!(report["env_name"], "stack the red cube on the green cube");
    assert!(
        report["problems"].as_array().unwrap().is_empty(),
        "{report}"
    );
    let key = |k: &str| {
        report["keys"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["key"] == k)
            .cloned()
            .unwrap_or_else(|| panic!("no {k} in {report}"))
    };
    assert_eq!(
        key("obs/agentview_image")["frame_shape"],
        serde_json::json!([240, 240, 3])
    );
    assert_eq!(key("obs/agentview_image")["dtype"], "uint8");
    assert_eq!(key("obs/state")["frame_shape"], serde_json::json!([5]));
    assert_eq!(key("actions")["frame_shape"], serde_json::json!([7]));

    // Frame for frame against the source: numbers exact, the PNG camera exact, the AV1
    // camera close to its own frame and farther from its neighbours (the timestamps line up).
    let a = Dataset::open(&ours).unwrap();
    let b = Dataset::open(&lr).unwrap();
    assert_eq!(a.demos(), b.demos());
    for d in 0..3 {
        let t = a.demos()[d].len;
        let f32s = |ds: &Dataset, k: &str| ds.array(d, k).unwrap().read_all_f32().unwrap();
        assert_eq!(f32s(&a, "actions"), f32s(&b, "actions"));
        let state = f32s(&b, "obs/state");
        let eef = f32s(&a, "obs/robot0_eef_pos");
        let grip = f32s(&a, "obs/robot0_gripper_qpos");
        for i in 0..t {
            assert_eq!(&state[i * 5..i * 5 + 3], &eef[i * 3..i * 3 + 3]);
            assert_eq!(&state[i * 5 + 3..i * 5 + 5], &grip[i * 2..i * 2 + 2]);
        }
        let hand = |ds: &Dataset| -> Vec<u8> {
            ds.array(d, "obs/robot0_eye_in_hand_image")
                .unwrap()
                .read_rows(0, t)
                .unwrap()
        };
        assert_eq!(hand(&a), hand(&b), "PNG frames are lossless");
        let src: Vec<u8> = a
            .array(d, "obs/agentview_image")
            .unwrap()
            .read_rows(0, t)
            .unwrap();
        let video = b.array(d, "obs/agentview_image").unwrap();
        // One frame at a time, out of order: every read seeks on its own.
        let fb = 240 * 240 * 3;
        for i in (0..t).rev() {
            let got: Vec<u8> = video.read_rows(i, i + 1).unwrap();
            let own = mad(&got, &src[i * fb..(i + 1) * fb]);
            assert!(own < 3.0, "demo {d} frame {i}: {own}");
            for j in [i.wrapping_sub(1), i + 1] {
                if j < t {
                    let other = mad(&got, &src[j * fb..(j + 1) * fb]);
                    assert!(own < other, "demo {d} frame {i} is nearer frame {j}");
                }
            }
        }
    }

    // features → train (proprioception from the state's columns) → extract.
    let keys = dir.path().join("keys.toml");
    std::fs::write(
        &keys,
        "[keys]\n\"obs/robot0_eef_pos\" = \"obs/state[0:3]\"\n\"obs/robot0_gripper_qpos\" = \"obs/state[3:5]\"\n",
    )
    .unwrap();
    let feats = dir.path().join("lerobot.features");
    features(&lr, &feats);
    let run = dir.path().join("run");
    let cfg = config(dir.path(), &lr, &feats, &run);
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("\n[model]", &format!("\nkeys = \"{}\"\n[model]", s(&keys)));
    std::fs::write(&cfg, text).unwrap();
    let (code, _, err) = seeker(&["train", "--config", s(&cfg), "--quiet"]);
    assert_eq!(code, 0, "{err}");
    let copy = dir.path().join("lerobot_roi");
    let (code, _, err) = seeker(&[
        "extract",
        "--checkpoint",
        s(&run),
        "--dataset",
        s(&lr),
        "--features",
        s(&feats),
        "--keys",
        s(&keys),
        "--lerobot-copy",
        s(&copy),
    ]);
    assert_eq!(code, 0, "{err}");
    let sidecar = dir.path().join("lerobot.rois.hdf5");
    let rois = seeker_data::RoiFile::open(&sidecar).unwrap();
    assert_eq!(rois.demos().len(), 3);

    // The copy: our reader and pyarrow both see the new feature, equal to the sidecar's boxes.
    let c = Dataset::open(&copy).unwrap();
    for d in 0..3 {
        let boxes: Vec<f32> = rois
            .boxes(d)
            .unwrap()
            .iter()
            .flat_map(|b| [b.x_min, b.y_min, b.x_max, b.y_max])
            .collect();
        let got = c
            .array(d, "obs/roi_agentview")
            .unwrap()
            .read_all_f32()
            .unwrap();
        assert_eq!(got, boxes);
        let same: Vec<u8> = c
            .array(d, "obs/agentview_image")
            .unwrap()
            .read_rows(0, 1)
            .unwrap();
        let orig: Vec<u8> = b
            .array(d, "obs/agentview_image")
            .unwrap()
            .read_rows(0, 1)
            .unwrap();
        assert_eq!(same, orig, "the video is the same file");
    }
    let check = r#"
import sys, json, pyarrow.parquet as pq, glob, os
root = sys.argv[1]
info = json.load(open(os.path.join(root, 'meta/info.json')))
f = info['features']['observation.roi.agentview']
assert f['dtype'] == 'float32' and f['shape'] == [4], f
assert f['names'] == ['x_min', 'y_min', 'x_max', 'y_max'], f
stats = json.load(open(os.path.join(root, 'meta/stats.json')))
assert stats['observation.roi.agentview']['count'] == [42], stats
n = 0
for p in sorted(glob.glob(os.path.join(root, 'data/*/*.parquet'))):
    t = pq.read_table(p)
    assert t.column_names[-5:] == ['timestamp', 'frame_index', 'episode_index', 'index', 'task_index']
    assert str(t.schema.field('observation.roi.agentview').type) == 'fixed_size_list<item: float>[4]'
    hf = json.loads(t.schema.metadata[b'huggingface'])
    assert hf['info']['features']['observation.roi.agentview']['length'] == 4
    n += t.num_rows
assert n == 42
"#;
    run_python(&["-c".as_ref(), check.as_ref(), copy.as_os_str()]);
}

/// LeRobot 0.4's `tasks.parquet` (pandas' unnamed index, `__index_level_0__`) reads too; a
/// video time off by more than LeRobot's 1e-4 s tolerance, a missing video and an older
/// version are each one line naming the file.
#[test]
fn lerobot_folders_that_differ_or_break_are_read_or_refused_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let ours = dir.path().join("ours.hdf5");
    make_dataset(&ours, &[6, 5]);
    let lr = dir.path().join("legacy");
    make_lerobot(&ours, &lr, &["--legacy-tasks", "--episodes-per-file", "1"]);
    let (code, out, err) = seeker(&["check", s(&lr), "--as", "dataset"]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("2 demos, 11 frames"), "{out}");

    // Shift episode 1's from_timestamp by 3 ms: its frames no longer match.
    let shift = r#"
import sys, pyarrow as pa, pyarrow.parquet as pq
p = sys.argv[1] + '/meta/episodes/chunk-000/file-000.parquet'
t = pq.read_table(p)
k = 'videos/observation.images.agentview/from_timestamp'
v = t.column(k).to_pylist(); v[1] += 0.003
t = t.set_column(t.column_names.index(k), k, pa.array(v, pa.float64()))
pq.write_table(t, p)
"#;
    run_python(&["-c".as_ref(), shift.as_ref(), lr.as_os_str()]);
    let (code, _, err) = seeker(&["check", s(&lr), "--as", "dataset"]);
    assert_ne!(code, 0);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(
        err.contains("file-000.mp4") && err.contains("episode 1"),
        "{err}"
    );
    assert!(err.contains("tolerance"), "{err}");

    let video = lr.join("videos/observation.images.agentview/chunk-000/file-000.mp4");
    std::fs::remove_file(&video).unwrap();
    let (code, _, err) = seeker(&["inspect", s(&lr)]);
    assert_ne!(code, 0);
    assert!(
        err.contains("file-000.mp4") && err.contains("missing"),
        "{err}"
    );

    let info = lr.join("meta/info.json");
    let text = std::fs::read_to_string(&info).unwrap();
    std::fs::write(&info, text.replace("\"v3.0\"", "\"v2.1\"")).unwrap();
    let (code, _, err) = seeker(&[
        "features",
        "--dataset",
        s(&lr),
        "--weights",
        "w",
        "--out",
        "o",
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("info.json") && err.contains("v2.1"), "{err}");
}

/// One HTTP/1.1 exchange on a fresh connection: (status, JSON body). With `declared`, the
/// request claims that many body bytes and sends none (an oversized upload).
fn http(
    addr: &str,
    method: &str,
    path: &str,
    body: &[u8],
    declared: Option<usize>,
) -> (u16, serde_json::Value) {
    use std::io::{Read, Write};
    let mut c = std::net::TcpStream::connect(addr).unwrap();
    let len = declared.unwrap_or(body.len());
    write!(
        c,
        "{method} {path} HTTP/1.1\r\nhost: localhost\r\ncontent-length: {len}\r\nconnection: close\r\n\r\n"
    )
    .unwrap();
    if declared.is_none() {
        c.write_all(body).unwrap();
    }
    let mut out = Vec::new();
    c.read_to_end(&mut out).unwrap();
    let text = String::from_utf8_lossy(&out);
    let status: u16 = text.split(' ').nth(1).unwrap().parse().unwrap();
    let json = text.split_once("\r\n\r\n").unwrap().1;
    (
        status,
        serde_json::from_str(json).unwrap_or(serde_json::Value::Null),
    )
}

/// A `seeker serve` request of frames `ts` of demo 0 (`cameras`' images and the proprio),
/// built with the safetensors crate as a Rust client would.
fn serve_body(ds: &seeker_data::Dataset, ts: &[usize], cameras: &[&str], task: &str) -> Vec<u8> {
    use safetensors::{tensor::TensorView, Dtype};
    let lead = |shape: &[usize]| -> Vec<usize> {
        if ts.len() == 1 {
            shape.to_vec()
        } else {
            [&[ts.len()][..], shape].concat()
        }
    };
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for cam in cameras {
        let a = ds.array(0, &format!("obs/{cam}_image")).unwrap();
        let shape = a.shape().to_vec();
        let px: Vec<u8> = ts
            .iter()
            .flat_map(|&t| a.read_rows::<u8>(t, t + 1).unwrap())
            .collect();
        tensors.push((format!("{cam}_image"), Dtype::U8, lead(&shape[1..]), px));
    }
    for (k, n) in [
        ("robot0_eef_pos", 3),
        ("robot0_eef_quat", 4),
        ("robot0_gripper_qpos", 2),
    ] {
        let a = ds.array(0, &format!("obs/{k}")).unwrap();
        let v: Vec<u8> = ts
            .iter()
            .flat_map(|&t| a.read_rows_f32(t, t + 1).unwrap())
            .flat_map(|x| (x as f64).to_le_bytes())
            .collect();
        tensors.push((k.to_string(), Dtype::F64, lead(&[n]), v));
    }
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(k, d, s, b)| (k.clone(), TensorView::new(*d, s.clone(), b).unwrap()))
        .collect();
    let meta = std::collections::HashMap::from([("task".to_string(), task.to_string())]);
    safetensors::serialize(views, Some(meta)).unwrap()
}

/// A `seeker serve` child, killed if the test fails before stopping it.
struct Served(Option<std::process::Child>);

impl Served {
    fn pid(&self) -> i32 {
        self.0.as_ref().unwrap().id() as i32
    }

    /// Waits for the exit after a signal: (success, stderr).
    fn exited(mut self) -> (bool, String) {
        let out = self.0.take().unwrap().wait_with_output().unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    }
}

impl Drop for Served {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// `seeker serve ARGS` until it has written its address.
fn start_server(dir: &Path, name: &str, args: &[&str]) -> (Served, String) {
    let ready = dir.join(format!("{name}.addr"));
    let mut all = vec![
        "serve",
        "--listen",
        "127.0.0.1:0",
        "--ready-file",
        s(&ready),
    ];
    all.extend_from_slice(args);
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_seeker"))
        .args(&all)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let served = Served(Some(child));
    let t0 = std::time::Instant::now();
    while !ready.exists() {
        assert!(t0.elapsed().as_secs() < 300, "seeker serve did not start");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    (served, std::fs::read_to_string(&ready).unwrap())
}

/// `seeker serve` with a Seeker and a Seeker-row policy: its boxes are `seeker extract`'s
/// (alone and batched); `/act` gives an action chunk; bad, oversized and unknown requests get
/// a 4xx reply naming the problem while the server stays up; a full queue answers 503 busy;
/// Ctrl-C answers the request in flight, then exits 0.
#[test]
fn serve_answers_rois_and_actions_batches_and_refuses_bad_requests() {
    let dir = tempfile::tempdir().unwrap();
    let (data, feats, run) = (
        dir.path().join("stack.hdf5"),
        dir.path().join("stack.features"),
        dir.path().join("run"),
    );
    make_dataset_with(&data, &[16], true);
    features(&data, &feats);
    let cfg = config(dir.path(), &data, &feats, &run);
    let (code, _, err) = seeker(&["train", "--config", s(&cfg), "--quiet"]);
    assert_eq!(code, 0, "{err}");
    let sidecar = dir.path().join("stack.rois.hdf5");
    let (code, err) = extract(&run, &data, "--features", &feats, &sidecar);
    assert_eq!(code, 0, "{err}");
    let stored = seeker_data::RoiFile::open(&sidecar)
        .unwrap()
        .demo(0)
        .unwrap();
    let (expected, masks) = (stored.boxes, stored.mask.unwrap());

    // A Seeker row on those boxes (two training steps: only its wiring is under test).
    let w = weights("efficientnet-lite0.safetensors");
    let cache = |out: &Path, camera: &str, view: &str, rois: Option<&Path>| {
        let mut a = vec![
            "features",
            "--dataset",
            s(&data),
            "--camera",
            camera,
            "--view",
            view,
        ];
        if let Some(r) = rois {
            a.extend(["--rois", s(r)]);
        }
        a.extend(["--augment", "1", "--weights", s(&w), "--out", s(out)]);
        let (code, _, err) = seeker(&a);
        assert_eq!(code, 0, "{err}");
    };
    let (eih, av) = (dir.path().join("eih"), dir.path().join("av"));
    cache(&eih, "robot0_eye_in_hand", "whole", None);
    cache(&av, "agentview", "crop", Some(&sidecar));
    let prun = dir.path().join("policy");
    let pcfg = dir.path().join("policy.toml");
    std::fs::write(
        &pcfg,
        format!(
            "run_dir = \"{}\"\nrow = \"Seeker\"\n[[datasets]]\npath = \"{}\"\nagentview = \"{}\"\n\
             eye_in_hand = \"{}\"\n[model]\nfilm = true\ndown_dims = [16, 32]\n[optim]\n\
             batch_size = 4\n[schedule]\nsteps = 2\ncheckpoint_every = 2\n[inference]\n\
             kind = \"ddim\"\ninference_steps = 2\n",
            s(&prun),
            s(&data),
            s(&av),
            s(&eih)
        ),
    )
    .unwrap();
    let (code, _, err) = seeker(&["policy", "train", "--config", s(&pcfg), "--quiet"]);
    assert_eq!(code, 0, "{err}");

    let (server, addr) = start_server(
        dir.path(),
        "main",
        &[
            "--checkpoint",
            s(&run),
            "--policy",
            s(&prun),
            "--weights",
            s(&w),
            "--max-batch",
            "3",
            "--batch-wait-ms",
            "1500",
            "--max-body-mib",
            "1",
        ],
    );
    let ds = seeker_data::Dataset::open(&data).unwrap();
    let (code, health) = http(&addr, "GET", "/health", b"", None);
    assert_eq!(code, 200, "{health}");
    assert_eq!(health["camera"], "agentview");
    assert_eq!(health["policy"]["history"], 2);
    let task = "stack the red cube on the green cube";
    let close = |got: &serde_json::Value, t: usize| {
        let b = &expected[t];
        let want = [b.x_min, b.y_min, b.x_max, b.y_max];
        for (g, w) in got["box"].as_array().unwrap().iter().zip(want) {
            assert!(
                (g.as_f64().unwrap() - w as f64).abs() < 1e-2,
                "frame {t}: {got} vs {want:?}"
            );
        }
    };
    // Alone: the box of `seeker extract` on the cached centre view.
    for t in [0, 9] {
        let (code, r) = http(
            &addr,
            "POST",
            "/roi",
            &serve_body(&ds, &[t], &["agentview"], task),
            None,
        );
        assert_eq!(code, 200, "{r}");
        close(&r, t);
        let cells: Vec<u8> = serde_json::from_value(r["mask"]["cells"].clone()).unwrap();
        assert_eq!(cells, masks.frame(t), "frame {t}: {r}");
    }
    // The Python client (numpy, h5py, safetensors) gets the same box.
    let client = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/serve_client.py");
    let url = format!("http://{addr}");
    let printed = support::python_stdout(&[
        s(&client),
        "--url",
        &url,
        "--dataset",
        s(&data),
        "--frame",
        "11",
        "--task",
        task,
    ]);
    close(&serde_json::from_str(&printed).unwrap(), 11);
    // Three at once are one batch, with the same boxes.
    let batched: Vec<(u16, serde_json::Value)> = std::thread::scope(|sc| {
        let hs: Vec<_> = [3, 7, 15]
            .map(|t| {
                let (addr, body) = (&addr, serve_body(&ds, &[t], &["agentview"], task));
                sc.spawn(move || http(addr, "POST", "/roi", &body, None))
            })
            .into_iter()
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for ((code, r), t) in batched.iter().zip([3, 7, 15]) {
        assert_eq!(*code, 200, "{r}");
        assert_eq!(r["batch"], 3, "{r}");
        close(r, t);
    }
    // The policy: an action chunk from two observations.
    let cams = ["agentview", "robot0_eye_in_hand"];
    let (code, r) = http(
        &addr,
        "POST",
        "/act",
        &serve_body(&ds, &[4, 5], &cams, task),
        None,
    );
    assert_eq!(code, 200, "{r}");
    let actions = r["actions"].as_array().unwrap();
    assert_eq!(actions.len(), 8, "{r}");
    assert!(actions.iter().all(|a| a.as_array().unwrap().len() == 7
        && a.as_array()
            .unwrap()
            .iter()
            .all(|x| x.as_f64().unwrap().is_finite())));
    assert_eq!(r["crop_box"].as_array().unwrap().len(), 4, "{r}");
    // Two policy requests at once share one sampling.
    let pair: Vec<(u16, serde_json::Value)> = std::thread::scope(|sc| {
        let hs: Vec<_> = [[2, 3], [8, 9]]
            .map(|ts| {
                let (addr, body) = (&addr, serve_body(&ds, &ts, &cams, task));
                sc.spawn(move || http(addr, "POST", "/act", &body, None))
            })
            .into_iter()
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    for (code, r) in &pair {
        assert_eq!(*code, 200, "{r}");
        assert_eq!(r["batch"], 2, "{r}");
        assert_eq!(r["actions"].as_array().unwrap().len(), 8, "{r}");
    }
    // Refusals, each one line, the server up after every one.
    let refused = |code: u16, want: &str, got: (u16, serde_json::Value)| {
        assert_eq!(got.0, code, "{}", got.1);
        let e = got.1["error"].as_str().unwrap().to_string();
        assert!(e.contains(want) && !e.contains('\n'), "{e}");
    };
    refused(
        400,
        "not a safetensors file",
        http(&addr, "POST", "/roi", b"garbage", None),
    );
    refused(
        400,
        "3 observations",
        http(
            &addr,
            "POST",
            "/act",
            &serve_body(&ds, &[1, 2, 3], &cams, task),
            None,
        ),
    );
    refused(
        400,
        "robot0_eye_in_hand_image: missing",
        http(
            &addr,
            "POST",
            "/act",
            &serve_body(&ds, &[1], &["agentview"], task),
            None,
        ),
    );
    refused(
        400,
        "metadata task: `open the drawer`",
        http(
            &addr,
            "POST",
            "/roi",
            &serve_body(&ds, &[1], &["agentview"], "open the drawer"),
            None,
        ),
    );
    refused(
        413,
        "larger than",
        http(&addr, "POST", "/roi", b"", Some(2 << 20)),
    );
    refused(
        404,
        "/nowhere: no such endpoint",
        http(&addr, "POST", "/nowhere", b"", None),
    );
    refused(405, "method", http(&addr, "GET", "/roi", b"", None));
    let (code, r) = http(
        &addr,
        "POST",
        "/roi",
        &serve_body(&ds, &[9], &["agentview"], task),
        None,
    );
    assert_eq!(code, 200, "{r}");
    close(&r, 9);

    // Back-pressure: a queue of one, a batch of one, twelve clients at once.
    let (busy_server, busy_addr) = start_server(
        dir.path(),
        "busy",
        &[
            "--checkpoint",
            s(&run),
            "--weights",
            s(&w),
            "--queue",
            "1",
            "--max-batch",
            "1",
        ],
    );
    let body = serve_body(&ds, &[2], &["agentview"], task);
    let codes: Vec<(u16, serde_json::Value)> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..12)
            .map(|_| sc.spawn(|| http(&busy_addr, "POST", "/roi", &body, None)))
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let busy = codes
        .iter()
        .filter(|(c, r)| *c == 503 && r["error"].as_str().unwrap().contains("busy"))
        .count();
    let ok = codes.iter().filter(|(c, _)| *c == 200).count();
    assert!(busy >= 1 && ok >= 1 && busy + ok == 12, "{codes:?}");
    // SAFETY: signals our own child.
    unsafe { libc::kill(busy_server.pid(), libc::SIGTERM) };
    let (ok, err) = busy_server.exited();
    assert!(ok, "{err}");

    // Ctrl-C while a request waits for its batch: it is answered, then the server exits 0.
    let body = serve_body(&ds, &[6], &["agentview"], task);
    let inflight = std::thread::scope(|sc| {
        let h = sc.spawn(|| http(&addr, "POST", "/roi", &body, None));
        std::thread::sleep(std::time::Duration::from_millis(500));
        // SAFETY: signals our own child.
        unsafe { libc::kill(server.pid(), libc::SIGINT) };
        h.join().unwrap()
    });
    assert_eq!(inflight.0, 200, "{}", inflight.1);
    close(&inflight.1, 6);
    let (ok, err) = server.exited();
    assert!(ok, "{err}");
    assert!(err.contains("shut down after"), "{err}");
}
