//! RVT2-Crop end to end on a small made dataset with real EfficientNet-Lite0 weights
//! (`scripts/setup.sh`): the keyframe labels of a scripted motion, training that resumes
//! exactly, extraction into a valid ROI file of source `heatmap`, and the refusal of a
//! dataset without joint velocities.

use std::path::{Path, PathBuf};

use seeker_data::image::TextureBank;
use seeker_data::roi_file::Source;
use seeker_data::{Dataset, DatasetWriter, KeyTarget, RoiFile, RoiWriter, WriteOptions};
use seeker_model::error::Result;
use seeker_model::rvt2_train::{
    Rvt2Checkpoint, Rvt2Dataset, Rvt2Extractor, Rvt2Model, Rvt2Schedule, Rvt2TrainConfig,
    Rvt2Trainer,
};
use seeker_vision::cache::{self, AugmentSpec, BuildConfig, FeatureCache};
use seeker_vision::{Backbone, BackboneKind};

fn weights() -> PathBuf {
    let p =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../weights/efficientnet-lite0.safetensors");
    assert!(p.exists(), "{}: run scripts/setup.sh", p.display());
    p
}

const LEN: usize = 16;

/// A camera 2 m above the table looking straight down (OpenCV axes: x right = +x, y down =
/// −y, z forward = −z): world (x, y, 0) ↦ pixel (120 + 100 x, 120 − 100 y).
fn camera_rows(n: usize) -> (Vec<f64>, Vec<f64>) {
    let k = [200.0, 0.0, 120.0, 0.0, 200.0, 120.0, 0.0, 0.0, 1.0];
    let pose = [
        1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 2.0, 0.0, 0.0, 0.0, 1.0,
    ];
    (
        (0..n).flat_map(|_| k).collect(),
        (0..n).flat_map(|_| pose).collect(),
    )
}

/// Two demos: the arm moves, stops at frames 5..=7, closes the gripper at 9 and moves on.
/// The end effector at frame t is at x = 0.05 t, so the keyframes are 5 (stop), 9 (grasp),
/// 15 (last).
fn make_dataset(path: &Path, joints: bool) {
    let mut w = DatasetWriter::create(
        path,
        &serde_json::json!({"env_name": "Stack"}),
        WriteOptions::default(),
    )
    .unwrap();
    for _ in 0..2 {
        let n = LEN;
        let mut d = w.demo().unwrap();
        let mut px = vec![90u8; n * 240 * 240 * 3];
        let (mut eef, mut grip, mut vel) = (vec![], vec![], vec![]);
        for t in 0..n {
            let x = 0.05 * t as f64 - 0.4;
            let u = (120.0 + 100.0 * x) as usize;
            for y in 110..130 {
                for xx in u.saturating_sub(10)..(u + 10).min(240) {
                    let i = ((t * 240 + y) * 240 + xx) * 3;
                    px[i..i + 3].copy_from_slice(&[220, 20, 20]);
                }
            }
            eef.extend([x, 0.0, 0.0]);
            let closed = t >= 9;
            let f = if closed { 0.02 } else { 0.04 };
            grip.extend([f, -f]);
            let still = (5..=7).contains(&t);
            vel.extend([if still { 0.0 } else { 0.5 }; 7]);
        }
        let (k, pose) = camera_rows(n);
        d.write("actions", &[n, 7], &vec![0.0f64; n * 7]).unwrap();
        d.write("obs/agentview_image", &[n, 240, 240, 3], &px)
            .unwrap();
        d.write("obs/robot0_eef_pos", &[n, 3], &eef).unwrap();
        d.write("obs/robot0_gripper_qpos", &[n, 2], &grip).unwrap();
        d.write("obs/agentview_intrinsics", &[n, 9], &k).unwrap();
        d.write("obs/agentview_world_from_camera", &[n, 16], &pose)
            .unwrap();
        if joints {
            d.write("obs/robot0_joint_vel", &[n, 7], &vel).unwrap();
        }
        d.finish().unwrap();
    }
    w.finish().unwrap();
}

fn build_cache(ds: &Dataset, out: &Path) {
    let net = Backbone::load(BackboneKind::EfficientNetLite0, weights()).unwrap();
    let textures = TextureBank::procedural(4, 64, 0).unwrap();
    let cfg = BuildConfig {
        camera: "agentview".into(),
        augment: AugmentSpec {
            count: 1,
            seed: 0,
            crop_px: 224,
            overlay_alpha: 0.6,
            overlay_prob: 0.5,
            textures: "procedural:4:0".into(),
            policy: None,
        },
        textures: &textures,
        batch_frames: 8,
        boxes: None,
        masks: None,
    };
    cache::build(ds, &net, &cfg, out, &mut |_| {}, &|| false).unwrap();
}

fn config(root: &Path, run: &str, steps: usize) -> Rvt2TrainConfig {
    let optim = seeker_model::rvt2_train::Rvt2Optim {
        lr: 1e-3,
        batch_size: 8,
        ..Default::default()
    };
    Rvt2TrainConfig {
        run_dir: root.join(run),
        text_encoder: "unused".into(),
        datasets: vec![Rvt2Dataset {
            path: root.join("d.hdf5"),
            features: root.join("d.features"),
            task: "stack".into(),
        }],
        model: Rvt2Model {
            hidden: 32,
            depth: 1,
            heads: 2,
            dropout: 0.0,
            ..Rvt2Model::default()
        },
        keyframes: Default::default(),
        optim,
        schedule: Rvt2Schedule {
            steps,
            checkpoint_every: 1000,
            log_every: 1,
            seed: 3,
        },
    }
}

fn embed(s: &str) -> Result<Vec<f32>> {
    Ok(s.bytes().take(4).map(|b| b as f32 / 255.0).collect())
}

#[test]
fn rvt2_labels_train_resume_exactly_and_extract_an_roi_file() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    make_dataset(&root.join("d.hdf5"), true);
    let ds = Dataset::open(root.join("d.hdf5")).unwrap();
    build_cache(&ds, &root.join("d.features"));

    // Labels: keyframes 5, 9, 15 per demo; frames 0..=14 have a next keyframe.
    let mut t = Rvt2Trainer::new(config(root, "a", 6), false, &mut embed).unwrap();
    let l = &t.meta.labels;
    assert_eq!(
        (l.demos, l.keyframes, l.frames, l.projection_failed),
        (2, 6, 30, 0)
    );
    assert_eq!(t.samples(), 30);
    let losses: Vec<f32> = (0..6).map(|_| t.step().unwrap().loss).collect();
    assert!(
        losses.iter().all(|l| l.is_finite() && *l > 0.0),
        "{losses:?}"
    );

    // Three steps, a checkpoint, a resume for three more: the same losses.
    let mut r = Rvt2Trainer::new(config(root, "b", 6), false, &mut embed).unwrap();
    let mut resumed: Vec<f32> = (0..3).map(|_| r.step().unwrap().loss).collect();
    r.save().unwrap();
    drop(r);
    let mut r = Rvt2Trainer::new(config(root, "b", 6), true, &mut embed).unwrap();
    assert_eq!(r.step, 3);
    resumed.extend((0..3).map(|_| r.step().unwrap().loss));
    for (a, b) in losses.iter().zip(&resumed) {
        assert!((a - b).abs() < 1e-4, "{losses:?} vs {resumed:?}");
    }
    t.save().unwrap();

    // Extraction: heat maps that sum to one, squares of side 240 / 4 on the peak.
    let ckpt = Rvt2Checkpoint::open(&root.join("a")).unwrap();
    let ex = Rvt2Extractor::new(&ckpt, None, Some("Stack")).unwrap();
    let cache = FeatureCache::open(root.join("d.features")).unwrap();
    let out = root.join("rois.hdf5");
    let mut w = RoiWriter::new(
        &ds,
        KeyTarget::Sidecar(out.clone()),
        false,
        ex.provenance([240, 240]),
    )
    .unwrap();
    for (i, d) in ds.demos().iter().enumerate() {
        let rois = ex.demo(&ds, i, &cache.demo(&d.name).unwrap()).unwrap();
        w.write(i, &rois).unwrap();
    }
    w.commit().unwrap();
    let f = RoiFile::open(&out).unwrap();
    assert!(matches!(f.provenance().source, Source::Heatmap { ref model, .. } if model == "rvt2"));
    let demo = f.demo(0).unwrap();
    let fused = demo.fused.unwrap();
    for t in 0..LEN {
        let m = fused.frame(t);
        assert_eq!(m.len(), 196);
        assert!((m.iter().sum::<f32>() - 1.0).abs() < 1e-4);
        let b = demo.boxes[t];
        assert!(
            b.width() <= 60.0 + 1e-3 && b.height() <= 60.0 + 1e-3,
            "{b:?}"
        );
        assert!(b.x_min >= 0.0 && b.x_max <= 240.0);
    }
}

#[test]
fn a_dataset_without_joint_velocities_is_refused_naming_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path();
    make_dataset(&root.join("d.hdf5"), false);
    let ds = Dataset::open(root.join("d.hdf5")).unwrap();
    build_cache(&ds, &root.join("d.features"));
    let err = Rvt2Trainer::new(config(root, "a", 2), false, &mut embed)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("obs/robot0_joint_vel") && err.contains("seeker sim annotate"),
        "{err}"
    );
    assert!(!err.contains('\n'), "{err}");
}
