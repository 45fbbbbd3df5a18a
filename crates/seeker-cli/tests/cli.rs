//! The real `seeker` binary on real files.

#[path = "../../seeker-data/tests/common/mod.rs"]
mod common;
mod support;

use support::seeker;

#[test]
fn inspect_reports_demos_keys_and_attrs() {
    let f = common::fixture("valid_gzip_auto.hdf5");
    let (code, out, _) = seeker(&["inspect", f.to_str().unwrap()]);
    assert_eq!(code, 0, "{out}");
    assert!(out.contains("env: Lift"), "{out}");
    assert!(
        out.contains("demos: 3   frames: 21 total, 5..9 per demo"),
        "{out}"
    );
    assert!(
        out.contains("obs/agentview_image") && out.contains("uint8") && out.contains("[24, 32, 3]"),
        "{out}"
    );
    assert!(out.contains("train (2 demos)"), "{out}");

    let (code, json, _) = seeker(&["inspect", f.to_str().unwrap(), "--json"]);
    assert_eq!(code, 0);
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["demos"], 3);
    assert_eq!(v["frames_total"], 21);
    assert_eq!(v["frames_per_demo"][2][0], "demo_10");
    assert_eq!(v["env_name"], "Lift");
    let img = v["keys"]
        .as_array()
        .unwrap()
        .iter()
        .find(|k| k["key"] == "obs/agentview_image")
        .unwrap();
    assert_eq!(img["dtype"], "uint8");
    assert_eq!(img["kind"], "image");
    assert_eq!(img["frame_shape"], serde_json::json!([24, 32, 3]));
    assert_eq!(img["compression"], "gzip(4)");
}

#[test]
fn inspect_lists_what_is_wrong_and_fails() {
    let f = common::fixture("bad_length_mismatch.hdf5");
    let (code, out, _) = seeker(&["inspect", f.to_str().unwrap()]);
    assert_eq!(code, 1);
    assert!(
        out.contains("1 problem(s)") && out.contains("robot0_eef_pos: has 3 frames"),
        "{out}"
    );
    for bad in [
        "bad_not_hdf5.hdf5",
        "bad_no_data_group.hdf5",
        "missing.hdf5",
    ] {
        let f = common::fixture(bad);
        let (code, _, err) = seeker(&["inspect", f.to_str().unwrap()]);
        assert_eq!(code, 1, "{bad}");
        assert_eq!(err.trim().lines().count(), 1, "one line for {bad}: {err}");
        assert!(err.starts_with("error: ") && err.contains(bad), "{err}");
    }
}

#[test]
fn every_verb_has_help_with_defaults() {
    let (code, out, _) = seeker(&["--help"]);
    assert_eq!(code, 0);
    assert!(out.contains("inspect") && out.contains("bench"));
    let (code, out, _) = seeker(&["bench", "data", "--help"]);
    assert_eq!(code, 0);
    assert!(
        out.contains("[default: 1000]") && out.contains("--json"),
        "{out}"
    );
}

/// A backend this build lacks is refused in one line naming the cargo feature, before any
/// verb runs.
#[test]
fn a_backend_not_compiled_in_is_refused_naming_its_feature() {
    let f = common::fixture("valid_gzip_auto.hdf5");
    for (value, want) in [
        ("cuda", "--features cuda"),
        ("vulkan", "expected one of flex"),
    ] {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_seeker"))
            .args(["inspect", f.to_str().unwrap()])
            .env("SEEKER_DEVICE", value)
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr);
        if value == "cuda" && cfg!(feature = "cuda") {
            continue;
        }
        assert_eq!(out.status.code(), Some(1), "{err}");
        assert!(
            err.contains(want) && err.trim().lines().count() == 1,
            "{err}"
        );
    }
}

#[test]
fn bench_data_agrees_with_h5py_on_what_it_read() {
    let f = common::fixture("valid_gzip_split.hdf5");
    let py = common::python();
    let (code, out, err) = seeker(&[
        "bench",
        "data",
        f.to_str().unwrap(),
        "--windows",
        "30",
        "--threads",
        "1,2",
        "--python",
        py.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    // Only correctness is asserted here; speed is reported, never tested.
    assert_eq!(v["checksums_match"], true, "{out}");
    assert_eq!(v["windows"], 30);
    assert_eq!(v["rust"].as_array().unwrap().len(), 2);
    assert_eq!(
        v["image_keys"],
        serde_json::json!(["agentview_image", "robot0_eye_in_hand_image"])
    );
}

/// `sim eval --rerun`: every episode's frames, actions, stage and outcome, step by step, in a
/// recording rerun's own decoder reads back.
#[test]
fn sim_eval_records_every_episode_for_rerun() {
    let dir = tempfile::tempdir().unwrap();
    let rrd = dir.path().join("lift.rrd");
    let json = dir.path().join("report.json");
    let (code, out, err) = seeker(&[
        "sim",
        "eval",
        "--task",
        "Lift",
        "--policy",
        "expert",
        "--episodes",
        "1",
        "--seed",
        "3",
        "--image-size",
        "32",
        "--rerun",
        rrd.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    std::fs::write(&json, &out).unwrap();
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    let steps = report["episodes"][0]["steps"].as_u64().unwrap() as usize;
    assert!(steps > 10, "{out}");
    // The expert lifts the cube; Lift has no target, so nothing is ever placed.
    let reached = &report["episodes"][0]["reached"];
    assert_eq!(
        (&reached["grasp"], &reached["lift"], &reached["place"]),
        (
            &serde_json::json!(true),
            &serde_json::json!(true),
            &serde_json::json!(false)
        ),
        "{out}"
    );
    assert_eq!(reached["rose"], true, "{out}");
    assert_eq!(report["reached"]["lift"], 1.0, "{out}");
    let rows = support::rrd_rows(&rrd);
    assert_eq!(rows.get("seed_3/agentview/image"), Some(&steps), "{rows:?}");
    assert_eq!(rows.get("seed_3/action"), Some(&steps), "{rows:?}");
    assert_eq!(rows.get("seed_3/success"), Some(&1), "{rows:?}");
    assert!(
        rows.keys().all(|k| k.starts_with("seed_3/")),
        "only the one episode: {rows:?}"
    );
    // Written under a temporary name and renamed: nothing else is left in the folder.
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
}
