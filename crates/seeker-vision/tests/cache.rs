//! The feature cache: tokens equal the backbone's (to f16 precision), builds resume
//! bit-identically, settings never mix, an interrupted build leaves no partial file.

use std::path::{Path, PathBuf};

use seeker_data::image::{ops, Image, TextureBank};
use seeker_data::{Dataset, DatasetWriter, WriteOptions};
use seeker_vision::cache::{self, AugmentSpec, BuildConfig, FeatureCache};
use seeker_vision::testing::Manifest;
use seeker_vision::weights::write_f32;
use seeker_vision::{Backbone, BackboneKind};

const FRAMES: [usize; 2] = [3, 2];

fn frame(demo: usize, t: usize) -> Vec<u8> {
    (0..240 * 240 * 3)
        .map(|i| ((i / 3 % 240) * (demo + 1) + (i / 720) * (t + 2) + i % 3 * 70) as u8)
        .collect()
}

fn dataset(dir: &Path, name: &str, frames: &[usize]) -> PathBuf {
    let path = dir.join(name);
    let mut w = DatasetWriter::create(
        &path,
        &serde_json::json!({"env_name": "Stack"}),
        WriteOptions::default(),
    )
    .unwrap();
    for (d, &n) in frames.iter().enumerate() {
        let mut demo = w.demo().unwrap();
        demo.write("actions", &[n, 7], &vec![0.0f32; n * 7])
            .unwrap();
        let pixels: Vec<u8> = (0..n).flat_map(|t| frame(d, t)).collect();
        demo.write("obs/agentview_image", &[n, 240, 240, 3], &pixels)
            .unwrap();
        demo.finish().unwrap();
    }
    w.finish().unwrap();
    path
}

/// A small real backbone: DINOv3 ViT-S/16 on the seeded parity weights.
fn backbone(dir: &Path) -> Backbone {
    let manifest =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dinov3-vits16/manifest.json");
    let w = dir.join("w.safetensors");
    write_f32(&w, &Manifest::read(&manifest).unwrap().tensors()).unwrap();
    Backbone::load(BackboneKind::Dinov3Vits16, &w).unwrap()
}

fn spec(count: usize) -> AugmentSpec {
    AugmentSpec {
        count,
        seed: 7,
        crop_px: 224,
        overlay_alpha: 0.6,
        overlay_prob: 0.5,
        textures: "procedural:4:7".into(),
        policy: None,
    }
}

#[test]
fn cache_round_trip_resume_and_refusals() {
    let dir = tempfile::tempdir().unwrap();
    let data = Dataset::open(dataset(dir.path(), "d.hdf5", &FRAMES)).unwrap();
    let net = backbone(dir.path());
    let textures = TextureBank::procedural(4, 64, 7).unwrap();
    let cfg = BuildConfig {
        camera: "agentview".into(),
        augment: spec(2),
        textures: &textures,
        batch_frames: 2,
        boxes: None,
        masks: None,
    };
    let out = dir.path().join("cache");
    let mut calls = 0;
    let report = cache::build(&data, &net, &cfg, &out, &mut |_| calls += 1, &|| false).unwrap();
    assert_eq!(report.demos_computed, 2);
    assert_eq!(report.frames_computed, 5);
    assert!(calls >= 3);

    let c = FeatureCache::open(&out).unwrap();
    c.check_dataset(&data).unwrap();
    c.check_backbone("dinov3-vits16", Some(net.weights_sha256()))
        .unwrap();
    assert!(c.check_backbone("efficientnet-lite0", None).is_err());
    assert_eq!(c.meta().views, 3);
    assert_eq!(c.meta().grid, [14, 14]);
    let demo1 = c.demo("demo_1").unwrap();
    // view 0 of frame 1 is the centre crop; its cached tokens are the backbone's, to f16 precision
    assert_eq!(
        demo1.views[1][0],
        cache::ViewSpec {
            top: 8,
            left: 8,
            side: 224,
            overlay: None,
            focus: None,
            jitter: None,
            overlay_seed: None,
        }
    );
    let img = Image::new(240, 240, 3, frame(1, 1)).unwrap();
    let want = net
        .embed(&[ops::center_crop(&img, 224, 224).unwrap()])
        .unwrap()
        .patches;
    let got = demo1.tokens(1, 0).unwrap();
    let err = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs() / (1.0 + b.abs()))
        .fold(0.0, f32::max);
    assert!(err < 1e-3, "f16 cache error {err}");
    // augmented views: crops inside the frame, deterministic, rendered as stored
    let v = demo1.views[0][1];
    assert!(v.top <= 16 && v.left <= 16 && v.side == 224);
    let again = cache::frame_views(&spec(2), [240, 240], 1, 0, &textures);
    assert_eq!(again, demo1.views[0]);
    let rendered = cache::render_view(
        &Image::new(240, 240, 3, frame(1, 0)).unwrap(),
        &v,
        0.6,
        &textures,
    )
    .unwrap();
    let want = net.embed(&[rendered]).unwrap().patches;
    let got = demo1.tokens(0, 1).unwrap();
    let err = got
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs() / (1.0 + b.abs()))
        .fold(0.0, f32::max);
    assert!(err < 1e-3, "augmented view error {err}");
    assert!(demo1.tokens(2, 0).is_none() && demo1.tokens(0, 3).is_none());

    // resume: remove one demo, rebuild, bytes identical
    let path1 = out.join("demo_1.tokens.f16");
    let before = std::fs::read(&path1).unwrap();
    std::fs::remove_file(&path1).unwrap();
    let report = cache::build(&data, &net, &cfg, &out, &mut |_| {}, &|| false).unwrap();
    assert_eq!(
        report,
        cache::BuildReport {
            demos_computed: 1,
            frames_computed: 2
        }
    );
    assert_eq!(
        std::fs::read(&path1).unwrap(),
        before,
        "a resumed build differs"
    );

    // other settings in the same folder are refused
    let other = BuildConfig {
        augment: spec(3),
        ..cfg
    };
    let err = cache::build(&data, &net, &other, &out, &mut |_| {}, &|| false)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("refusing to mix caches") && err.contains("views"),
        "{err}"
    );

    // a dataset whose demos differ in length is refused by the reader
    let other_data = Dataset::open(dataset(dir.path(), "e.hdf5", &[3, 4])).unwrap();
    let err = c.check_dataset(&other_data).unwrap_err().to_string();
    assert!(err.contains("demo_1 has 2 frames, the dataset 4"), "{err}");

    // a truncated token file is reported, not mis-read
    let bytes = std::fs::read(&path1).unwrap();
    std::fs::write(&path1, &bytes[..bytes.len() / 2]).unwrap();
    let err = c.demo("demo_1").err().unwrap().to_string();
    assert!(err.contains("incomplete"), "{err}");
}

#[test]
fn an_interrupted_build_keeps_finished_demos_only() {
    let dir = tempfile::tempdir().unwrap();
    let data = Dataset::open(dataset(dir.path(), "d.hdf5", &FRAMES)).unwrap();
    let net = backbone(dir.path());
    let textures = TextureBank::procedural(4, 64, 7).unwrap();
    let cfg = BuildConfig {
        camera: "agentview".into(),
        augment: spec(1),
        textures: &textures,
        batch_frames: 1,
        boxes: None,
        masks: None,
    };
    let out = dir.path().join("cache");
    // stop after demo_0 (three one-frame batches) and the first batch of demo_1
    let batches = std::cell::Cell::new(0);
    let err = cache::build(
        &data,
        &net,
        &cfg,
        &out,
        &mut |_| batches.set(batches.get() + 1),
        &|| batches.get() >= 4,
    )
    .unwrap_err();
    assert!(err.to_string().contains("interrupted"), "{err}");
    let mut names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["demo_0.tokens.f16", "demo_0.views.json", "meta.json"],
        "partial files left behind"
    );
    let report = cache::build(&data, &net, &cfg, &out, &mut |_| {}, &|| false).unwrap();
    assert_eq!(report.demos_computed, 1);
}

/// The guided overlay on a policy view: where the ROI's map is hot the view keeps the image
/// (weight 0.8), elsewhere the texture shows (weight 0.3); Random Overlay is the same
/// everywhere. The views of a guided cache carry their noise seed; a Random Overlay cache's
/// draws are unchanged by the guided code path.
#[test]
fn the_guided_overlay_keeps_what_the_map_sees() {
    use seeker_data::image::{GuidedOverlay, PolicyView, ViewMode};
    use seeker_data::roi_file::TokenGrid;
    use seeker_vision::cache::{
        policy_views, render_policy_view, DemoGuide, GuidedSpec, PolicySpec,
    };
    let frame = Image::filled(240, 240, 3, 250u8).unwrap();
    let textures = TextureBank::from_images(vec![Image::filled(8, 8, 3, 0u8).unwrap()]).unwrap();
    // A 2 × 2 map over the whole frame (stride 112 in a 224 input seeing the full 240
    // frame), hot on its left column.
    let guide = DemoGuide {
        grid: TokenGrid {
            grid: [2, 2],
            stride_px: 112.0,
            offset_px: 0.0,
            input_px: 224.0,
        },
        maps: vec![vec![1.0, 0.0, 1.0, 0.0]],
        views: vec![[0.0, 0.0, 240.0]],
    };
    let mut policy = PolicySpec {
        view: PolicyView::with_mode(ViewMode::Whole),
        encoder_px: 84,
        rois: None,
        flip: false,
        guided: Some(GuidedSpec {
            overlay: GuidedOverlay::new(0.0, 0.3, 0.8).unwrap(),
            rois: "r.hdf5 (seeker)".into(),
        }),
    };
    let mut aug = spec(4);
    aug.policy = Some(policy.clone());
    let views = policy_views(&aug, &policy, [240, 240], 0, 0, None, &textures).unwrap();
    let overlaid = views.iter().find(|v| v.overlay.is_some()).unwrap();
    assert!(overlaid.overlay_seed.is_some());
    let mask = guide.work_mask(0, 240, 240, policy.view.work_px).unwrap();
    let img = render_policy_view(&frame, overlaid, &aug, &policy, &textures, Some(&mask)).unwrap();
    let (w, h) = (img.width(), img.height());
    let px = |x: usize, y: usize| img.data()[(y * w + x) * 3] as f32;
    assert!(
        (px(2, h / 2) - 200.0).abs() <= 2.0,
        "left: 0.8 × 250 = {}",
        px(2, h / 2)
    );
    assert!(
        (px(w - 3, h / 2) - 75.0).abs() <= 2.0,
        "right: 0.3 × 250 = {}",
        px(w - 3, h / 2)
    );
    assert!(render_policy_view(&frame, overlaid, &aug, &policy, &textures, None).is_err());

    // Random Overlay: one constant weight, and no noise seed drawn.
    policy.guided = None;
    aug.policy = Some(policy.clone());
    let plain = policy_views(&aug, &policy, [240, 240], 0, 0, None, &textures).unwrap();
    assert!(plain.iter().all(|v| v.overlay_seed.is_none()));
    let v = plain.iter().find(|v| v.overlay.is_some()).unwrap();
    let img = render_policy_view(&frame, v, &aug, &policy, &textures, None).unwrap();
    assert!(
        img.data().iter().step_by(3).all(|&x| x == 150),
        "0.6 × 250 everywhere"
    );
}

/// Shards built one after another into one folder (as several machines would into a shared
/// one) give the files of a single build, byte for byte; `K/N` is checked.
#[test]
fn shards_together_are_the_bytes_of_one_build() {
    use seeker_vision::cache::Shard;
    let dir = tempfile::tempdir().unwrap();
    let data = Dataset::open(dataset(dir.path(), "d.hdf5", &[2, 1, 2])).unwrap();
    let net = backbone(dir.path());
    let textures = TextureBank::procedural(4, 64, 7).unwrap();
    let cfg = BuildConfig {
        camera: "agentview".into(),
        augment: spec(0),
        textures: &textures,
        batch_frames: 2,
        boxes: None,
        masks: None,
    };
    let (whole, sharded) = (dir.path().join("whole"), dir.path().join("sharded"));
    cache::build(&data, &net, &cfg, &whole, &mut |_| {}, &|| false).unwrap();
    let first = Shard::parse("0/2").unwrap();
    let r = cache::build_shard(&data, &net, &cfg, &sharded, first, &mut |_| {}, &|| false).unwrap();
    assert_eq!((r.demos_computed, r.frames_computed), (2, 4));
    // One shard alone is not a cache to train on.
    assert!(FeatureCache::open(&sharded)
        .unwrap()
        .check_dataset(&data)
        .is_err());
    let second = Shard::parse("1/2").unwrap();
    let r =
        cache::build_shard(&data, &net, &cfg, &sharded, second, &mut |_| {}, &|| false).unwrap();
    assert_eq!((r.demos_computed, r.frames_computed), (1, 1));
    FeatureCache::open(&sharded)
        .unwrap()
        .check_dataset(&data)
        .unwrap();
    let mut names: Vec<_> = std::fs::read_dir(&whole)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    names.sort();
    assert_eq!(names.len(), 7, "{names:?}");
    for n in names {
        assert_eq!(
            std::fs::read(whole.join(&n)).unwrap(),
            std::fs::read(sharded.join(&n)).unwrap(),
            "{n:?}"
        );
    }
    for bad in ["2/2", "1", "a/b", "0/0"] {
        assert!(Shard::parse(bad).unwrap_err().contains("K/N"), "{bad}");
    }
}
