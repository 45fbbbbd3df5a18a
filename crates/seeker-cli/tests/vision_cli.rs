//! `seeker embed` and `seeker features` on real files.

#[path = "../../seeker-data/tests/common/mod.rs"]
mod common;
mod support;

use support::seeker;

use std::path::{Path, PathBuf};
use std::process::Command;

use seeker_data::image::{ops, Image};
use seeker_data::{DatasetWriter, WriteOptions};
use seeker_vision::npz::read_npz;
use seeker_vision::testing::Manifest;

fn vision_fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../seeker-vision/tests/fixtures")
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn embed_writes_tokens_numpy_reads_and_matches_the_reference() {
    let dir = tempfile::tempdir().unwrap();
    let weights = dir.path().join("dinov3.safetensors");
    let manifest = Manifest::read(&vision_fixtures().join("dinov3-vits16/manifest.json")).unwrap();
    seeker_vision::weights::write_f32(&weights, &manifest.tensors()).unwrap();
    // 224x224 crops of the fixture images are used as they are
    let mut crops = Vec::new();
    for n in ["image_a.png", "image_b.png"] {
        let img = Image::from_rgb_file(vision_fixtures().join(n)).unwrap();
        let p = dir.path().join(format!("crop_{n}"));
        ops::center_crop(&img, 224, 224)
            .unwrap()
            .save_png(&p)
            .unwrap();
        crops.push(p);
    }
    let out = dir.path().join("tokens.npz");
    let (code, _, err) = seeker(&[
        "embed",
        "--backbone",
        "dinov3-vits16",
        "--weights",
        s(&weights),
        "--image",
        s(&crops[0]),
        "--image",
        s(&crops[1]),
        "--out",
        s(&out),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(!err.contains("resized"), "{err}");
    let arrays = read_npz(&out).unwrap();
    assert_eq!(arrays[0].0, "cls");
    assert_eq!(arrays[0].1.shape, vec![2, 384]);
    assert_eq!(arrays[1].0, "patches");
    assert_eq!(arrays[1].1.shape, vec![2, 196, 384]);
    let golden = seeker_vision::npz::decode_npy(
        &std::fs::read(vision_fixtures().join("dinov3-vits16/patches.npy")).unwrap(),
        "golden",
    )
    .unwrap();
    let e = arrays[1]
        .1
        .data
        .iter()
        .zip(&golden.data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max);
    assert!(e < 1e-3, "max abs err {e}");
    // NumPy reads it
    let py = Command::new(common::python())
        .args(["-c", "import numpy as np, sys; z = np.load(sys.argv[1]); print(sorted(z.files), z['patches'].shape, z['patches'].dtype, float(z['cls'][1, 3]))", s(&out)])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&py.stdout);
    assert!(
        text.starts_with("['cls', 'patches'] (2, 196, 384) float32"),
        "{text} {}",
        String::from_utf8_lossy(&py.stderr)
    );
    let v: f32 = text.split_whitespace().last().unwrap().parse().unwrap();
    assert!((v - arrays[0].1.data[384 + 3]).abs() < 1e-6);

    // a 240x240 image is resized then centre-cropped, and the command says so
    let (code, _, err) = seeker(&[
        "embed",
        "--backbone",
        "dinov3-vits16",
        "--weights",
        s(&weights),
        "--image",
        s(&vision_fixtures().join("image_a.png")),
        "--out",
        s(&dir.path().join("b.npz")),
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("240x240 resized (shorter side to 224) and centre-cropped"),
        "{err}"
    );

    // wrong weights: one line, names the file, no output
    let bad_out = dir.path().join("bad.npz");
    let (code, _, err) = seeker(&[
        "embed",
        "--backbone",
        "dinov2-vits14",
        "--weights",
        s(&weights),
        "--image",
        s(&crops[0]),
        "--out",
        s(&bad_out),
    ]);
    assert_eq!(code, 1);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("dinov3.safetensors"), "{err}");
    assert!(!bad_out.exists());
}

#[test]
fn features_caches_every_frame_and_resumes() {
    let weights =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../weights/efficientnet-lite0.safetensors");
    assert!(
        weights.exists(),
        "{}: run scripts/setup.sh",
        weights.display()
    );
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.hdf5");
    let mut w = DatasetWriter::create(
        &data,
        &serde_json::json!({"env_name": "Stack"}),
        WriteOptions::default(),
    )
    .unwrap();
    for n in [4usize, 3] {
        let mut d = w.demo().unwrap();
        d.write("actions", &[n, 7], &vec![0.0f32; n * 7]).unwrap();
        let px: Vec<u8> = (0..n * 240 * 240 * 3)
            .map(|i| (i * 7 % 251) as u8)
            .collect();
        d.write("obs/agentview_image", &[n, 240, 240, 3], &px)
            .unwrap();
        d.finish().unwrap();
    }
    w.finish().unwrap();
    let out = dir.path().join("feat");
    let args = [
        "features",
        "--dataset",
        s(&data),
        "--weights",
        s(&weights),
        "--out",
        s(&out),
        "--augment",
        "2",
    ];
    let (code, _, err) = seeker(&args);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("2 demos (0 already cached), 7 frames x 3 views with efficientnet-lite0")
            && err.contains("frames/s"),
        "{err}"
    );
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["grid"], serde_json::json!([14, 14]));
    assert_eq!(meta["dim"], 112);
    assert_eq!(
        std::fs::metadata(out.join("demo_0.tokens.f16"))
            .unwrap()
            .len(),
        4 * 3 * 196 * 112 * 2
    );
    let (code, _, err) = seeker(&args);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("(2 already cached)"), "{err}");
    // other settings in the same folder are refused
    let (code, _, err) = seeker(&[
        "features",
        "--dataset",
        s(&data),
        "--weights",
        s(&weights),
        "--out",
        s(&out),
        "--augment",
        "1",
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("refusing to mix caches"), "{err}");
    // so are other overlay settings
    let mut other = args.to_vec();
    other.extend(["--overlay-prob", "1"]);
    let (code, _, err) = seeker(&other);
    assert_eq!(code, 1);
    assert!(err.contains("refusing to mix caches"), "{err}");

    // --overlay-prob 1: every augmented view is overlaid, and the cache records it
    let out = dir.path().join("feat-overlaid");
    let mut all = args.to_vec();
    all[6] = s(&out);
    all.extend(["--overlay-prob", "1", "--overlay-alpha", "0.5"]);
    let (code, _, err) = seeker(&all);
    assert_eq!(code, 0, "{err}");
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("meta.json")).unwrap()).unwrap();
    assert_eq!(meta["augment"]["overlay_prob"], 1.0);
    assert_eq!(meta["augment"]["overlay_alpha"], 0.5);
    let views: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("demo_0.views.json")).unwrap())
            .unwrap();
    let frames = views.as_array().unwrap();
    assert_eq!(frames.len(), 4);
    for f in frames {
        let f = f.as_array().unwrap();
        assert!(
            f[0]["overlay"].is_null(),
            "the centre view is never overlaid"
        );
        assert!(f[1..].iter().all(|v| v["overlay"].is_u64()), "{f:?}");
    }
    // a probability outside [0, 1] is refused in one line, before anything is written
    let bad = dir.path().join("feat-bad");
    let mut wrong = args.to_vec();
    wrong[6] = s(&bad);
    wrong.extend(["--overlay-prob", "1.5"]);
    let (code, _, err) = seeker(&wrong);
    assert_eq!(code, 1);
    assert_eq!(err.trim().lines().count(), 1, "{err}");
    assert!(err.contains("Random Overlay probability"), "{err}");
    assert!(!bad.join("meta.json").exists());
}
