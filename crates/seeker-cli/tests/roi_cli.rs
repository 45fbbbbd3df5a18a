//! `seeker roi oracle | fixed`, and `eval-roi` / `viz` / `--compare` on ROI files of every
//! source, on small datasets made here (no backbone, no trained Seeker). Bad ROI files are
//! made with h5py (the project's `.venv`, or `$SEEKER_PYTHON`), since our writers refuse them.

mod support;

use std::path::{Path, PathBuf};
use std::process::Command;

use seeker_data::image::BoxPx;
use seeker_data::{Dataset, DatasetWriter, KeyTarget, KeyWriter, RoiFile, WriteOptions};
use support::{python, same_scores, seeker};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Demos of `lens` frames laid out as `seeker sim collect` writes them: a red cube (picked)
/// that moves right, a green one (target), stages, the oracle, and a camera 1 m above the
/// origin looking down (f = 200 px, 240×240), with the end-effector over the red cube.
fn make_dataset(path: &Path, lens: &[usize]) {
    let mut w = DatasetWriter::create(
        path,
        &serde_json::json!({"env_name": "Stack"}),
        WriteOptions::default(),
    )
    .unwrap();
    for &n in lens {
        let mut d = w.demo().unwrap();
        let (mut a_box, mut b_box, mut oracle) = (vec![], vec![], vec![]);
        let (mut stage, mut target) = (vec![], vec![]);
        let (mut eef, mut k, mut wfc) = (vec![], vec![], vec![]);
        for t in 0..n {
            let x = 40.0 + (t * 120 / n) as f32;
            let a = [x, 100.0, x + 24.0, 124.0];
            let b = [170.0f32, 150.0, 194.0, 174.0];
            a_box.extend(a);
            b_box.extend(b);
            let st = (t * 5 / n) as i64;
            stage.push(st);
            target.push(if st <= 1 { -1i64 } else { 1 });
            oracle.extend(if st <= 1 { a } else { [a[0], a[1], b[2], b[3]] });
            // (u, v) = (120 + 200·x, 120 − 200·y): over the red cube's centre.
            eef.extend([
                (x as f64 + 12.0 - 120.0) / 200.0,
                (120.0 - 112.0) / 200.0,
                0.0,
            ]);
            k.extend([200.0, 0.0, 120.0, 0.0, 200.0, 120.0, 0.0, 0.0, 1.0]);
            wfc.extend([
                1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 1.0,
            ]);
        }
        d.write("actions", &[n, 7], &vec![0.0f64; n * 7]).unwrap();
        d.write(
            "obs/agentview_image",
            &[n, 240, 240, 3],
            &vec![90u8; n * 240 * 240 * 3],
        )
        .unwrap();
        d.write("obs/robot0_eef_pos", &[n, 3], &eef).unwrap();
        d.write("obs/agentview_bbox_cubeA", &[n, 4], &a_box)
            .unwrap();
        d.write("obs/agentview_bbox_cubeB", &[n, 4], &b_box)
            .unwrap();
        d.write("obs/oracle_bbox_agentview", &[n, 4], &oracle)
            .unwrap();
        d.write("obs/stage", &[n], &stage).unwrap();
        d.write("obs/stage_object", &[n], &vec![0i64; n]).unwrap();
        d.write("obs/stage_target", &[n], &target).unwrap();
        d.write("obs/agentview_intrinsics", &[n, 9], &k).unwrap();
        d.write("obs/agentview_world_from_camera", &[n, 16], &wfc)
            .unwrap();
        d.string_attr("objects", "cubeA,cubeB").unwrap();
        d.finish().unwrap();
    }
    w.finish().unwrap();
}

fn eval(data: &Path, rois: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec![
        "eval-roi",
        "--dataset",
        s(data),
        "--rois",
        s(rois),
        "--json",
    ];
    args.extend_from_slice(extra);
    let (code, out, err) = seeker(&args);
    assert_eq!(code, 0, "{err}");
    serde_json::from_str(&out).unwrap()
}

fn roi(args: &[&str]) -> (i32, String) {
    let mut a = vec!["roi"];
    a.extend_from_slice(args);
    let (code, _, err) = seeker(&a);
    (code, err)
}

fn setup() -> (tempfile::TempDir, PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("stack.hdf5");
    make_dataset(&data, &[20, 15]);
    (dir, data)
}

#[test]
fn roi_oracle_scores_perfectly_and_box_only_files_skip_the_map_figures() {
    let (dir, data) = setup();
    let out = dir.path().join("oracle.hdf5");
    let (code, err) = roi(&["oracle", "--dataset", s(&data), "--out", s(&out)]);
    assert_eq!(code, 0, "{err}");
    let f = RoiFile::open(&out).unwrap();
    assert_eq!(f.provenance().source.kind(), "oracle");
    assert_eq!(f.provenance().camera.as_deref(), Some("agentview"));
    let ds = Dataset::open(&data).unwrap();
    let stored = ds
        .array(1, "obs/oracle_bbox_agentview")
        .unwrap()
        .read_all_f32()
        .unwrap();
    let boxes: Vec<f32> = f
        .boxes(1)
        .unwrap()
        .iter()
        .flat_map(|b| [b.x_min, b.y_min, b.x_max, b.y_max])
        .collect();
    assert_eq!(boxes, stored);
    assert!(f.demo(0).unwrap().fused.is_none());

    let r = eval(&data, &out, &["--compare", s(&out)]);
    assert_eq!(r["source"], "oracle");
    assert_eq!(r["frames"], 35);
    assert_eq!(r["compare_iou"], 1.0);
    let all = &r["rows"][0];
    assert_eq!(all["seeker"]["mean_iou"], 1.0);
    assert_eq!(
        all["seeker"]["hit_rate"], 1.0,
        "the oracle holds the acted-on object"
    );
    assert!(all["seeker"]["peak_rate"].is_null(), "no fused map: {all}");
    assert!(all["grid_ceiling"].is_null(), "no token grid: {all}");
    // The table marks what it could not compute.
    let (code, table, err) = seeker(&["eval-roi", "--dataset", s(&data), "--rois", s(&out)]);
    assert_eq!(code, 0, "{err}");
    assert!(
        table.contains("(oracle)") && table.contains("    -"),
        "{table}"
    );

    // A camera the file was not made for is refused.
    let (code, _, err) = seeker(&[
        "eval-roi",
        "--dataset",
        s(&data),
        "--rois",
        s(&out),
        "--camera",
        "robot0_eye_in_hand",
    ]);
    assert_eq!(code, 1);
    assert!(
        err.contains("oracle.hdf5") && err.lines().count() == 1,
        "{err}"
    );

    // `inspect` says what the ROI file is; given where a dataset belongs, it is refused in
    // one line that names the dataset to give instead.
    let (code, text, err) = seeker(&["inspect", s(&out)]);
    assert_eq!(code, 0, "{err}");
    let src = data.canonicalize().unwrap().display().to_string();
    assert!(
        text.contains(&format!("sidecar of: {src}")) && text.contains("roi/box"),
        "{text}"
    );
    // `seeker check` tells a ROI file from its keys when its name does not say it.
    let (code, text, err) = seeker(&["check", s(&out)]);
    assert_eq!(code, 0, "{err}");
    assert!(text.contains("ok (ROI file: 2 demos, 35 boxes)"), "{text}");
    let (code, _, err) = seeker(&["eval-roi", "--dataset", s(&out), "--rois", s(&out)]);
    assert_eq!(code, 1);
    assert!(
        err.contains("data.attrs[seeker_source]")
            && err.contains(&format!("give {src} as the dataset"))
            && err.lines().count() == 1,
        "{err}"
    );

    // viz draws what a box-only file has: the strip, the GIF, the page, no chart.
    let viz = dir.path().join("viz");
    let (code, _, err) = seeker(&[
        "viz",
        "--dataset",
        s(&data),
        "--rois",
        s(&out),
        "--demo",
        "1",
        "--out",
        s(&viz),
        "--frames",
        "3",
    ]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(image::open(viz.join("strip.png")).unwrap().width(), 3 * 244);
    assert!(viz.join("rois.gif").exists() && viz.join("index.html").exists());
    assert!(!viz.join("heads.svg").exists());

    // The page as a browser draws it: not blank, and every picture on it loaded and drawn at
    // its own size (one frame of the GIF, whichever is showing).
    let page = viz.join("index.html");
    let sources = support::img_sources(&std::fs::read_to_string(&page).unwrap());
    assert_eq!(sources, ["strip.png", "rois.gif"]);
    let shot = support::screenshot(&page, 1600, 1600);
    support::assert_not_blank(&shot);
    for src in &sources {
        let frames = support::frames_of(&viz.join(src));
        assert!(
            frames.iter().any(|f| support::shows(&shot, f)),
            "{src} is not drawn on the page"
        );
    }
    // The check can fail: with the strip gone, the page no longer shows it (the GIF, whose
    // frames are the strip's, still loads).
    let strip = support::frames_of(&viz.join("strip.png")).remove(0);
    std::fs::rename(viz.join("strip.png"), dir.path().join("strip.png")).unwrap();
    let shot = support::screenshot(&page, 1600, 1600);
    assert!(
        !support::shows(&shot, &strip),
        "a missing picture was found on the page"
    );
}

#[test]
fn roi_fixed_rules_match_eval_rois_reference_boxes() {
    for verb in ["oracle", "fixed"] {
        let (code, out, _) = seeker(&["roi", verb, "--help"]);
        assert_eq!(code, 0);
        assert!(
            out.contains("[default: agentview]") && out.contains("--out"),
            "{out}"
        );
    }
    let (_, out, _) = seeker(&["roi", "fixed", "--help"]);
    assert!(
        out.contains("--side") && out.contains("median") && out.contains("eef"),
        "{out}"
    );
    let (dir, data) = setup();
    let whole = dir.path().join("whole.hdf5");
    let (code, err) = roi(&[
        "fixed",
        "--rule",
        "whole",
        "--dataset",
        s(&data),
        "--out",
        s(&whole),
    ]);
    assert_eq!(code, 0, "{err}");
    let f = RoiFile::open(&whole).unwrap();
    assert!(f
        .boxes(0)
        .unwrap()
        .iter()
        .all(|b| *b == BoxPx::full(240, 240)));
    let r = eval(&data, &whole, &[]);
    same_scores(&r["rows"][0]["seeker"], &r["rows"][0]["whole_frame"]);
    assert_eq!(r["rows"][0]["seeker"]["mean_area"], 1.0);

    let centre = dir.path().join("centre.hdf5");
    let (code, err) = roi(&[
        "fixed",
        "--rule",
        "centre",
        "--side",
        "40",
        "--dataset",
        s(&data),
        "--out",
        s(&centre),
    ]);
    assert_eq!(code, 0, "{err}");
    let f = RoiFile::open(&centre).unwrap();
    assert_eq!(
        f.boxes(1).unwrap()[3],
        BoxPx::new(100.0, 100.0, 140.0, 140.0)
    );
    match &f.provenance().source {
        seeker_data::roi_file::Source::Fixed {
            width_px,
            height_px,
            ..
        } => {
            assert_eq!((*width_px, *height_px), (40.0, 40.0))
        }
        other => panic!("{other:?}"),
    }
    // eval-roi's centred box has the file's median area: the same box.
    let r = eval(&data, &centre, &[]);
    same_scores(&r["rows"][0]["seeker"], &r["rows"][0]["centred_box"]);

    // Default size: the oracle's median width and height, so the file is eval-roi's
    // "end-effector box of the oracle's median size".
    let eef = dir.path().join("eef.hdf5");
    let (code, err) = roi(&[
        "fixed",
        "--rule",
        "eef",
        "--dataset",
        s(&data),
        "--out",
        s(&eef),
    ]);
    assert_eq!(code, 0, "{err}");
    let r = eval(&data, &eef, &[]);
    for row in r["rows"].as_array().unwrap() {
        same_scores(&row["seeker"], &row["eef_box_oracle_size"]);
    }
    // The box sits on the end-effector, over the red cube's centre.
    let b = RoiFile::open(&eef).unwrap().boxes(0).unwrap()[0];
    let (cx, cy) = ((b.x_min + b.x_max) / 2.0, (b.y_min + b.y_max) / 2.0);
    assert!(
        (cx - 52.0).abs() < 1e-3 && (cy - 112.0).abs() < 1e-3,
        "{b:?}"
    );

    // --compare takes any two files.
    let r = eval(&data, &eef, &["--compare", s(&whole)]);
    let c = r["compare_iou"].as_f64().unwrap();
    assert!(c > 0.0 && c < 1.0, "{c}");

    let (code, err) = roi(&[
        "fixed",
        "--rule",
        "eef",
        "--side",
        "0",
        "--dataset",
        s(&data),
        "--out",
        s(&dir.path().join("x.hdf5")),
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("--side") && err.lines().count() == 1, "{err}");
}

/// A sidecar as `seeker extract` wrote it before ROI files had a version.
fn version_1_file(data: &Path, out: &Path) {
    let ds = Dataset::open(data).unwrap();
    let mut w = KeyWriter::new(
        &ds,
        KeyTarget::Sidecar(out.to_path_buf()),
        false,
        WriteOptions::default(),
    )
    .unwrap();
    let attr = r#"{"checkpoint":"runs/x/checkpoint-000006","step":6,"backbone":"efficientnet-lite0","grid":[7,7],"stride_px":32.0,"offset_px":0.0,"input_px":224.0,"top_p":0.6,"drop_heads":2,"task":"stack the red cube on the green cube"}"#;
    for (i, d) in ds.demos().iter().enumerate() {
        let t = d.len;
        let boxes: Vec<f32> = (0..t).flat_map(|_| [40.0f32, 90.0, 120.0, 140.0]).collect();
        w.write(i, "roi/box", &[t, 4], &boxes).unwrap();
        w.write(i, "roi/view", &[t, 3], &[8.0f32, 8.0, 224.0].repeat(t))
            .unwrap();
        let mut fused = vec![0.0f32; t * 49];
        for f in 0..t {
            fused[f * 49 + 2 * 7 + 1] = 1.0;
        }
        w.write(i, "roi/fused", &[t, 49], &fused).unwrap();
        w.write(i, "roi/mask", &[t, 49], &vec![1u8; t * 49])
            .unwrap();
        w.write(i, "roi/head_maps", &[t, 2, 49], &vec![0.5f32; t * 98])
            .unwrap();
        w.write(i, "roi/head_weights", &[t, 2], &vec![0.5f32; t * 2])
            .unwrap();
        w.write(i, "roi/keyframe", &[t], &vec![0.1f32; t]).unwrap();
        w.string_attr(i, "seeker_roi", attr).unwrap();
    }
    w.commit().unwrap();
}

#[test]
fn a_version_1_file_still_opens_and_scores() {
    let (dir, data) = setup();
    let v1 = dir.path().join("v1.hdf5");
    version_1_file(&data, &v1);
    let f = RoiFile::open(&v1).unwrap();
    assert_eq!(f.provenance().version, 1);
    assert_eq!(f.provenance().source.kind(), "seeker");
    let r = eval(&data, &v1, &[]);
    assert_eq!(r["camera"], "agentview");
    let all = &r["rows"][0];
    assert!(all["seeker"]["peak_rate"].as_f64().is_some(), "{all}");
    assert!(all["grid_ceiling"].as_f64().unwrap() > 0.0, "{all}");
    let viz = dir.path().join("viz");
    let (code, _, err) = seeker(&[
        "viz",
        "--dataset",
        s(&data),
        "--rois",
        s(&v1),
        "--out",
        s(&viz),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(viz.join("heads.svg").exists());
}

/// Changes an ROI file with h5py (`f` is the open file).
fn h5py(path: &Path, code: &str) {
    let script = format!(
        "import sys, h5py, numpy as np\nwith h5py.File(sys.argv[1], 'r+') as f:\n    {code}\n"
    );
    let out = Command::new(python())
        .arg("-c")
        .arg(script)
        .arg(path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn bad_roi_files_give_one_line_errors_naming_the_file() {
    let (dir, data) = setup();
    let good = dir.path().join("good.hdf5");
    let (code, err) = roi(&[
        "fixed",
        "--rule",
        "centre",
        "--side",
        "50",
        "--dataset",
        s(&data),
        "--out",
        s(&good),
    ]);
    assert_eq!(code, 0, "{err}");
    let cases: [(&str, &str, &str); 5] = [
        (
            "missing.hdf5",
            "del f['data/demo_1/roi/box']",
            "data/demo_1/roi/box",
        ),
        (
            "nan.hdf5",
            "f['data/demo_0/roi/box'][3, 1] = np.nan",
            "non-finite value at frame 3",
        ),
        (
            "outside.hdf5",
            "f['data/demo_0/roi/box'][2, 2] = 300.0",
            "outside the 240×240 image",
        ),
        (
            "shape.hdf5",
            "del f['data/demo_0/roi/box']; f['data/demo_0/roi/box'] = np.zeros((20, 3), 'f4')",
            "expected [20, 4]",
        ),
        (
            "attr.hdf5",
            "f['data/demo_0'].attrs['seeker_roi'] = '{\"version\": 2}'",
            "seeker_roi",
        ),
    ];
    for (name, change, want) in cases {
        let bad = dir.path().join(name);
        std::fs::copy(&good, &bad).unwrap();
        h5py(&bad, change);
        let (code, _, err) = seeker(&["eval-roi", "--dataset", s(&data), "--rois", s(&bad)]);
        assert_eq!(code, 1, "{name}");
        assert!(
            err.contains(name) && err.contains(want) && err.lines().count() == 1,
            "{name}: {err}"
        );
    }
    // An ROI file of another dataset (other demo lengths).
    let other = dir.path().join("other.hdf5");
    make_dataset(&other, &[20, 9]);
    let (code, _, err) = seeker(&["eval-roi", "--dataset", s(&other), "--rois", s(&good)]);
    assert_eq!(code, 1);
    assert!(
        err.contains("good.hdf5") && err.contains("another dataset"),
        "{err}"
    );
    // A dataset without oracle boxes: no `roi oracle`, and `roi fixed` needs --side.
    let bare = dir.path().join("bare.hdf5");
    std::fs::copy(&data, &bare).unwrap();
    h5py(&bare, "del f['data/demo_1/obs/oracle_bbox_agentview']");
    let out = dir.path().join("o.hdf5");
    let (code, err) = roi(&["oracle", "--dataset", s(&bare), "--out", s(&out)]);
    assert_eq!(code, 1);
    assert!(
        err.contains("bare.hdf5")
            && err.contains("data/demo_1/obs/oracle_bbox_agentview")
            && err.lines().count() == 1,
        "{err}"
    );
    let (code, err) = roi(&[
        "fixed",
        "--rule",
        "eef",
        "--dataset",
        s(&bare),
        "--out",
        s(&out),
    ]);
    assert_eq!(code, 1);
    assert!(
        err.contains("--side") && err.contains("bare.hdf5") && err.lines().count() == 1,
        "{err}"
    );
    assert!(!out.exists());
    let (code, err) = roi(&[
        "fixed",
        "--rule",
        "eef",
        "--side",
        "30",
        "--dataset",
        s(&bare),
        "--out",
        s(&out),
    ]);
    assert_eq!(code, 0, "{err}");
}

/// A file with robomimic's keys and the oracle boxes only (no stage labels, per-object boxes,
/// end-effector or calibration, as a MimicGen file with oracle boxes has): eval-roi scores what
/// it can (IoU, area, the oracle-centre hit), and names each figure it left out with the key
/// it lacks; without the oracle box it refuses in one line.
#[test]
fn eval_roi_scores_what_a_foreign_file_supports_and_names_the_rest() {
    let (dir, data) = setup();
    let rois = dir.path().join("oracle.rois.hdf5");
    assert_eq!(
        roi(&["oracle", "--dataset", s(&data), "--out", s(&rois)]).0,
        0
    );
    let full = eval(&data, &rois, &[]);
    assert_eq!(full["hit"], "target");
    assert!(full["unavailable"].as_array().unwrap().is_empty());
    assert!(full["rows"].as_array().unwrap().len() > 2, "per-stage rows");

    // Without the per-object boxes: the stage rows stay, the hit is on the oracle's centre.
    h5py(
        &data,
        "[f['data'][d]['obs'].pop(k) for d in f['data'] for k in ('agentview_bbox_cubeA', 'agentview_bbox_cubeB')]",
    );
    let r = eval(&data, &rois, &[]);
    assert_eq!(r["hit"], "oracle_centre");
    let u = r["unavailable"].as_array().unwrap();
    assert_eq!(u.len(), 1, "{u:?}");
    assert_eq!(u[0]["missing"], "data/demo_0/obs/agentview_bbox_cubeA");
    assert!(r["rows"].as_array().unwrap().len() > 2);

    // Oracle boxes alone.
    h5py(
        &data,
        "[f['data'][d]['obs'].pop(k) for d in f['data'] for k in ('stage', 'stage_object', 'stage_target', 'robot0_eef_pos', 'agentview_intrinsics', 'agentview_world_from_camera')]",
    );
    let r = eval(&data, &rois, &[]);
    let rows = r["rows"].as_array().unwrap();
    assert!(rows.iter().all(|x| x["stage"] == "all"), "{rows:?}");
    let all = &rows[0]["seeker"];
    assert_eq!(all["frames"], 35);
    assert!((all["mean_iou"].as_f64().unwrap() - 1.0).abs() < 1e-6);
    assert_eq!(all["hit_rate"], 1.0);
    assert!(rows[0]["eef_box_oracle_size"].is_null());
    assert!(rows[0]["centred_box"]["mean_iou"].as_f64().is_some());
    let missing: Vec<&str> = r["unavailable"]
        .as_array()
        .unwrap()
        .iter()
        .map(|u| u["missing"].as_str().unwrap())
        .collect();
    assert_eq!(
        missing,
        [
            "data/demo_0/obs/stage",
            "data/demo_0/obs/stage",
            "data/demo_0/obs/robot0_eef_pos"
        ]
    );
    let (code, table, err) = seeker(&["eval-roi", "--dataset", s(&data), "--rois", s(&rois)]);
    assert_eq!(code, 0, "{err}");
    assert!(
        table.contains("not computed: per-stage rows (missing data/demo_0/obs/stage)"),
        "{table}"
    );

    h5py(
        &data,
        "[f['data'][d]['obs'].pop('oracle_bbox_agentview') for d in f['data']]",
    );
    let (code, _, err) = seeker(&["eval-roi", "--dataset", s(&data), "--rois", s(&rois)]);
    assert_ne!(code, 0);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("obs/oracle_bbox_agentview"), "{err}");
}
