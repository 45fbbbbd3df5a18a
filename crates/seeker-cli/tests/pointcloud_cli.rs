//! `seeker pointcloud` on a small scene made here: a camera 1 m above the table looking
//! down, a box-top 10 cm above the table, depth at half the colour image's size. The manual
//! crop keeps exactly the box-top; the Seeker filter with an oracle box over its left half
//! keeps exactly that half; bad inputs get one-line errors.

mod support;

use std::path::Path;

use seeker_data::{Dataset, DatasetWriter, WriteOptions};
use support::seeker;

const IMG: usize = 120;
const DEPTH: usize = 60;

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// One demo of `t` frames. The camera (f = 120 px at 120 px) sits at (0, 0, 1.8), above
/// Stack's table top (z = 0.8), looking down; the table is 1 m away, and a 20×20 px square
/// of the depth image (40×40 at the colour size) is a box-top at z = 0.9. With `depth` false
/// the file has images and calibration only.
fn make_scene(path: &Path, t: usize, depth: bool) {
    let mut w = DatasetWriter::create(
        path,
        &serde_json::json!({"env_name": "Stack"}),
        WriteOptions::default(),
    )
    .unwrap();
    let mut d = w.demo().unwrap();
    d.write("actions", &[t, 7], &vec![0.0f64; t * 7]).unwrap();
    // Proprioception and absolute goals that move, for a DP3 row.
    let ramp = |dim: usize, scale: f64| -> Vec<f64> {
        (0..t * dim)
            .map(|i| scale * (i / dim) as f64 / t as f64 + 0.01 * (i % dim) as f64)
            .collect()
    };
    d.write("obs/robot0_eef_pos", &[t, 3], &ramp(3, 0.1))
        .unwrap();
    let quat: Vec<f64> = (0..t).flat_map(|_| [0.0, 0.0, 0.0, 1.0]).collect();
    d.write("obs/robot0_eef_quat", &[t, 4], &quat).unwrap();
    d.write("obs/robot0_gripper_qpos", &[t, 2], &ramp(2, 0.04))
        .unwrap();
    let goals: Vec<f64> = ramp(7, 0.2)
        .chunks(7)
        .flat_map(|r| {
            [
                r[0],
                r[1],
                r[2],
                3.1,
                0.0,
                0.1,
                if r[0] > 0.1 { 1.0 } else { -1.0 },
            ]
        })
        .collect();
    d.write("actions_abs", &[t, 7], &goals).unwrap();
    d.write(
        "obs/agentview_image",
        &[t, IMG, IMG, 3],
        &vec![90u8; t * IMG * IMG * 3],
    )
    .unwrap();
    if depth {
        let mut mm = vec![1000u16; DEPTH * DEPTH];
        for r in 20..40 {
            for c in 20..40 {
                mm[r * DEPTH + c] = 900;
            }
        }
        let all: Vec<u16> = (0..t).flat_map(|_| mm.clone()).collect();
        d.write("obs/agentview_depth", &[t, DEPTH, DEPTH, 1], &all)
            .unwrap();
    }
    let k = [120.0, 0.0, 60.0, 0.0, 120.0, 60.0, 0.0, 0.0, 1.0];
    let pose = [
        1.0, 0.0, 0.0, 0.0, //
        0.0, -1.0, 0.0, 0.0, //
        0.0, 0.0, -1.0, 1.8, //
        0.0, 0.0, 0.0, 1.0,
    ];
    let ks: Vec<f64> = (0..t).flat_map(|_| k).collect();
    let ps: Vec<f64> = (0..t).flat_map(|_| pose).collect();
    d.write("obs/agentview_intrinsics", &[t, 9], &ks).unwrap();
    d.write("obs/agentview_world_from_camera", &[t, 16], &ps)
        .unwrap();
    // The oracle's box: the left half of the box-top, in colour-image pixels.
    let oracle: Vec<f32> = (0..t).flat_map(|_| [40.0f32, 40.0, 60.0, 80.0]).collect();
    d.write("obs/oracle_bbox_agentview", &[t, 4], &oracle)
        .unwrap();
    d.finish().unwrap();
    w.finish().unwrap();
}

fn report(args: &[&str]) -> serde_json::Value {
    let mut a = vec!["pointcloud", "--json"];
    a.extend_from_slice(args);
    let (code, out, err) = seeker(&a);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&out).unwrap()
}

#[test]
fn the_crop_keeps_the_box_top_and_the_seeker_filter_keeps_its_half() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("scene.hdf5");
    make_scene(&data, 3, true);
    let out = dir.path().join("scene.points.hdf5");
    let r = report(&["--dataset", s(&data), "--points", "256", "--out", s(&out)]);
    assert_eq!(r["frames"], 3);
    assert_eq!(r["mean_unprojected"], (DEPTH * DEPTH) as f64);
    assert_eq!(
        r["mean_cropped"], 400.0,
        "the 20×20 box-top, the table cut away"
    );
    assert_eq!(r["padded_frames"], 0);
    let pc = Dataset::open_sidecar(&out).unwrap();
    let a = pc.array(0, "obs/point_cloud").unwrap();
    assert_eq!(a.shape(), &[3, 256, 3]);
    let v = a.read_all_f32().unwrap();
    assert!(
        v.chunks(3).all(|p| (p[2] - 0.9).abs() < 1e-5),
        "every point on the box-top"
    );
    let real = pc
        .array(0, "obs/point_cloud_real")
        .unwrap()
        .read_all_f32()
        .unwrap();
    assert_eq!(real, vec![256.0; 3]);

    // The oracle box as the Seeker filter: half of the box-top, padded to 256 with zeros.
    let rois = dir.path().join("scene.oracle.rois.hdf5");
    let (code, _, err) = seeker(&["roi", "oracle", "--dataset", s(&data), "--out", s(&rois)]);
    assert_eq!(code, 0, "{err}");
    let out2 = dir.path().join("scene.points_seeker.hdf5");
    let r = report(&[
        "--dataset",
        s(&data),
        "--rois",
        s(&rois),
        "--points",
        "256",
        "--colour",
        "--out",
        s(&out2),
    ]);
    assert_eq!(r["mean_filtered"], 200.0);
    assert_eq!(r["padded_frames"], 3);
    let pc = Dataset::open_sidecar(&out2).unwrap();
    let v = pc
        .array(0, "obs/point_cloud")
        .unwrap()
        .read_all_f32()
        .unwrap();
    let frame0 = &v[..256 * 6];
    assert!(frame0[..200 * 6]
        .chunks(6)
        .all(|p| p[0] < 0.0 && (p[3] - 90.0 / 255.0).abs() < 1e-6));
    assert!(
        frame0[200 * 6..].iter().all(|x| *x == 0.0),
        "DP3's zero padding"
    );

    // A workspace the camera sees nothing of leaves empty frames, reported, not a crash.
    let r = report(&[
        "--dataset",
        s(&data),
        "--out",
        s(&out),
        "--overwrite",
        "--table-top",
        "0,0,1.5",
    ]);
    assert_eq!(r["empty_frames"], 3);
    assert_eq!(r["empty_examples"][0], "demo_0:0");
}

#[test]
fn depth_without_calibration_or_a_box_of_another_camera_is_refused_in_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let bare = dir.path().join("bare.hdf5");
    make_scene(&bare, 2, false);
    let out = dir.path().join("out.hdf5");
    let (code, _, err) = seeker(&["pointcloud", "--dataset", s(&bare), "--out", s(&out)]);
    assert_ne!(code, 0);
    assert!(
        err.contains("--depth") && err.trim().lines().count() == 1,
        "{err}"
    );
    let (code, _, err) = seeker(&[
        "pointcloud",
        "--dataset",
        s(&bare),
        "--cameras",
        "agentview",
        "--out",
        s(&out),
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("obs/agentview_depth") && err.contains("--depth"),
        "{err}"
    );

    let data = dir.path().join("scene.hdf5");
    make_scene(&data, 2, true);
    let rois = dir.path().join("rois.hdf5");
    let (code, _, err) = seeker(&["roi", "oracle", "--dataset", s(&data), "--out", s(&rois)]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = seeker(&[
        "pointcloud",
        "--dataset",
        s(&data),
        "--rois",
        s(&rois),
        "--filter-camera",
        "robot0_eye_in_hand",
        "--out",
        s(&out),
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("agentview") && err.contains("robot0_eye_in_hand"),
        "{err}"
    );
    assert!(!out.exists(), "nothing written");
}

/// A DP3 row end to end on the clouds: `seeker policy train` with a `kind = "dp3"` config
/// trains, checkpoints and resumes; the checkpoint records how the clouds were made and DP3's
/// normalisation of every channel; closed loop refuses a row whose filter it cannot make, or a
/// Seeker for a row that had none.
#[test]
fn a_dp3_row_trains_on_the_clouds_resumes_and_refuses_a_changed_filter() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("scene.hdf5");
    make_scene(&data, 12, true);
    let crop = dir.path().join("scene.points.hdf5");
    report(&["--dataset", s(&data), "--points", "64", "--out", s(&crop)]);
    let rois = dir.path().join("scene.oracle.rois.hdf5");
    let (code, _, err) = seeker(&["roi", "oracle", "--dataset", s(&data), "--out", s(&rois)]);
    assert_eq!(code, 0, "{err}");
    let filtered = dir.path().join("scene.points_oracle.hdf5");
    report(&[
        "--dataset",
        s(&data),
        "--rois",
        s(&rois),
        "--points",
        "64",
        "--colour",
        "--out",
        s(&filtered),
    ]);
    let config = |name: &str, clouds: Option<&Path>, steps: usize| -> std::path::PathBuf {
        let run = dir.path().join(name);
        let path = dir.path().join(format!("{name}.toml"));
        std::fs::write(
            &path,
            format!(
                r#"kind = "dp3"
run_dir = "{}"
row = "DP3 test"
[[datasets]]
path = "{}"
{}
[model]
horizon = 8
n_action_steps = 4
down_dims = [8, 16]
step_embed_dim = 8
[optim]
batch_size = 4
warmup_steps = 1
[schedule]
steps = {steps}
checkpoint_every = 3
log_every = 1
"#,
                s(&run),
                s(&data),
                clouds.map_or(String::new(), |c| format!("point_clouds = \"{}\"", s(c)))
            ),
        )
        .unwrap();
        path
    };
    let latest = |run: &Path, file: &str| -> serde_json::Value {
        let name = std::fs::read_to_string(run.join("latest")).unwrap();
        serde_json::from_str(&std::fs::read_to_string(run.join(name.trim()).join(file)).unwrap())
            .unwrap()
    };
    let cfg = config("dp3_crop", Some(&crop), 3);
    let (code, _, err) = seeker(&["policy", "train", "--config", s(&cfg), "--quiet"]);
    assert_eq!(code, 0, "{err}");
    let run = dir.path().join("dp3_crop");
    let meta: serde_json::Value = latest(&run, "meta.json");
    assert_eq!(meta["kind"], "dp3");
    assert_eq!(meta["step"], 3);
    assert_eq!(meta["cloud"]["points"], 64);
    assert_eq!(meta["cloud"]["channels"], "xyz");
    assert!(meta["cloud"]["filter"].is_null());
    assert_eq!(meta["cloud"]["depth_px"], serde_json::json!([DEPTH, DEPTH]));
    assert_eq!(meta["state_dim"], 9);
    assert_eq!(
        meta["action_dim"], 10,
        "absolute: position, 6-D rotation, gripper"
    );
    // DP3's limits normaliser over the cloud: x and y span the box-top, z is its height.
    let norm: serde_json::Value = latest(&run, "normalizers.json");
    let pc = &norm["keys"]["point_cloud"];
    let (lo, hi) = (pc["min"].as_array().unwrap(), pc["max"].as_array().unwrap());
    assert_eq!(lo.len(), 3);
    assert!((lo[2].as_f64().unwrap() - 0.9).abs() < 1e-5);
    assert!((hi[2].as_f64().unwrap() - 0.9).abs() < 1e-5);
    assert!(lo[0].as_f64().unwrap() < -0.05 && hi[0].as_f64().unwrap() > 0.05);
    // Resuming to 6 steps continues from 3; a changed experiment is refused.
    let cfg6 = config("dp3_crop", Some(&crop), 6);
    let (code, _, err) = seeker(&[
        "policy",
        "train",
        "--config",
        s(&cfg6),
        "--resume",
        "--quiet",
    ]);
    assert_eq!(code, 0, "{err}");
    let log = std::fs::read_to_string(run.join("metrics.jsonl")).unwrap();
    let steps: Vec<u64> = log
        .lines()
        .map(|l| {
            serde_json::from_str::<serde_json::Value>(l).unwrap()["step"]
                .as_u64()
                .unwrap()
        })
        .collect();
    assert_eq!(steps, [0, 1, 2, 3, 4, 5]);
    let other = config("dp3_crop", Some(&filtered), 6);
    let (code, _, err) = seeker(&[
        "policy",
        "train",
        "--config",
        s(&other),
        "--resume",
        "--quiet",
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("config.toml"), "{err}");

    // The oracle-filtered colour clouds: the record names the filter and its source.
    let cfg = config("dp3_oracle", Some(&filtered), 3);
    let (code, _, err) = seeker(&["policy", "train", "--config", s(&cfg), "--quiet"]);
    assert_eq!(code, 0, "{err}");
    let orun = dir.path().join("dp3_oracle");
    let meta: serde_json::Value = latest(&orun, "meta.json");
    assert_eq!(meta["cloud"]["channels"], "xyzrgb");
    assert_eq!(meta["cloud"]["filter_source"], "oracle");
    let eval = |run: &Path, task: &str, extra: &[&str]| -> String {
        let mut a = vec![
            "policy",
            "eval",
            "--run",
            s(run),
            "--task",
            task,
            "--episodes",
            "1",
        ];
        a.extend_from_slice(extra);
        let (code, _, err) = seeker(&a);
        assert_ne!(code, 0);
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        err
    };
    let err = eval(&orun, "Stack", &[]);
    assert!(
        err.contains("oracle boxes") && err.contains("cannot make"),
        "{err}"
    );
    let err = eval(&run, "Stack", &["--seeker", s(&orun)]);
    assert!(err.contains("manual crop alone"), "{err}");
    let err = eval(&run, "Lift", &[]);
    assert!(err.contains("not Lift"), "{err}");

    // A dataset without clouds is refused naming the file and what makes them.
    let cfg = config("dp3_bad", None, 3);
    let (code, _, err) = seeker(&["policy", "train", "--config", s(&cfg), "--quiet"]);
    assert_ne!(code, 0);
    assert!(
        err.contains("scene.hdf5") && err.contains("seeker pointcloud"),
        "{err}"
    );
}
