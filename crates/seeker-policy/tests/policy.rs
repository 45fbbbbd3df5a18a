//! The policy half end to end on a small made dataset with real EfficientNet-Lite0 weights
//! (`scripts/setup.sh`): policy caches of both views (whole and ROI crop), training that
//! lowers the loss, a resumed run that repeats the uninterrupted one exactly, a checkpoint
//! whose EMA policy samples an action chunk, and the refusals of bad input.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use seeker_data::image::{BoxPx, GuidedOverlay, PolicyView, TextureBank, ViewMode};
use seeker_data::roi_file::{ImageSize, Source};
use seeker_data::{
    Dataset, DatasetWriter, KeyTarget, Provenance, RoiDemo, RoiWriter, WriteOptions,
};
use seeker_policy::config::{
    OverlayKind, PolicyConfig, PolicyDataset, PolicyModel, PolicySchedule,
};
use seeker_policy::samples::PolicySet;
use seeker_policy::{PolicyCheckpoint, PolicyTrainer};
use seeker_vision::cache::{self, AugmentSpec, BuildConfig, DemoGuide, GuidedSpec, PolicySpec};
use seeker_vision::{Backbone, BackboneKind};

fn weights() -> PathBuf {
    let p =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../weights/efficientnet-lite0.safetensors");
    assert!(p.exists(), "{}: run scripts/setup.sh", p.display());
    p
}

const LENS: [usize; 2] = [14, 12];

/// Two demos of a red square moving over a grey table, both cameras, the proprioception the
/// policy reads and actions that follow the square.
fn make_dataset(path: &Path) {
    let mut w = DatasetWriter::create(
        path,
        &serde_json::json!({"env_name": "Stack"}),
        WriteOptions::default(),
    )
    .unwrap();
    for n in LENS {
        let mut d = w.demo().unwrap();
        let mut px = vec![0u8; n * 240 * 240 * 3];
        for (i, v) in px.iter_mut().enumerate() {
            *v = 60 + ((i / 3 / 240) % 40) as u8 + (i % 3) as u8 * 20;
        }
        let (mut eef, mut quat, mut actions, mut grip) = (vec![], vec![], vec![], vec![]);
        for t in 0..n {
            let x = 30 + t * 12;
            for y in 90..126 {
                for xx in x..x + 36 {
                    let i = ((t * 240 + y) * 240 + xx) * 3;
                    px[i..i + 3].copy_from_slice(&[220, 20, 20]);
                }
            }
            eef.extend([t as f64 * 0.1, 0.02 * t as f64, 1.0]);
            quat.extend([0.0, 1.0, 0.0, 0.0]);
            grip.extend([0.04 - 0.002 * t as f64, -0.04 + 0.002 * t as f64]);
            actions.extend([t as f64 / n as f64, 0.1, 0.0, 0.0, 0.0, 0.0, -1.0]);
        }
        d.write("actions", &[n, 7], &actions).unwrap();
        // Absolute goals (position, axis-angle, gripper) and an agentview in the mirror plane
        // y = 0 (MirrorAug), the same at every frame.
        let abs: Vec<f64> = (0..n)
            .flat_map(|t| [0.1 * t as f64, 0.02 * t as f64, 1.0, 3.0, 0.2, 0.0, -1.0])
            .collect();
        d.write("actions_abs", &[n, 7], &abs).unwrap();
        let (sn, cs) = (0.6f64.sin(), 0.6f64.cos());
        let pose = [
            0.0, sn, -cs, 0.5, 1.0, 0.0, 0.0, 0.0, 0.0, -cs, -sn, 1.35, 0.0, 0.0, 0.0, 1.0,
        ];
        let k = [200.0, 0.0, 120.0, 0.0, 200.0, 120.0, 0.0, 0.0, 1.0];
        let rep = |v: &[f64]| -> Vec<f64> { (0..n).flat_map(|_| v.to_vec()).collect() };
        d.write("obs/agentview_intrinsics", &[n, 9], &rep(&k))
            .unwrap();
        d.write("obs/agentview_world_from_camera", &[n, 16], &rep(&pose))
            .unwrap();
        d.write("obs/agentview_image", &[n, 240, 240, 3], &px)
            .unwrap();
        d.write("obs/robot0_eye_in_hand_image", &[n, 240, 240, 3], &px)
            .unwrap();
        d.write("obs/robot0_eef_pos", &[n, 3], &eef).unwrap();
        d.write("obs/robot0_eef_quat", &[n, 4], &quat).unwrap();
        d.write("obs/robot0_gripper_qpos", &[n, 2], &grip).unwrap();
        d.finish().unwrap();
    }
    w.finish().unwrap();
}

/// The square's box in every frame, as an oracle ROI file.
fn make_rois(ds: &Dataset, out: &Path) -> BTreeMap<String, Vec<BoxPx>> {
    let p = Provenance::new(
        Source::Oracle {
            key: "obs/oracle_bbox_agentview".into(),
        },
        "agentview",
        ImageSize {
            width: 240,
            height: 240,
        },
        None,
    );
    let mut w = RoiWriter::new(ds, KeyTarget::Sidecar(out.to_path_buf()), false, p).unwrap();
    let mut all = BTreeMap::new();
    for (i, d) in ds.demos().iter().enumerate() {
        let boxes: Vec<BoxPx> = (0..d.len)
            .map(|t| {
                let x = 30.0 + 12.0 * t as f32;
                BoxPx::new(x, 90.0, x + 36.0, 126.0)
            })
            .collect();
        w.write(i, &RoiDemo::boxes(boxes.clone())).unwrap();
        all.insert(d.name.clone(), boxes);
    }
    w.commit().unwrap();
    all
}

fn build(
    ds: &Dataset,
    net: &Backbone,
    camera: &str,
    mode: ViewMode,
    boxes: Option<&BTreeMap<String, Vec<BoxPx>>>,
    out: &Path,
) {
    build_flipped(ds, net, camera, mode, boxes, out, false)
}

fn build_flipped(
    ds: &Dataset,
    net: &Backbone,
    camera: &str,
    mode: ViewMode,
    boxes: Option<&BTreeMap<String, Vec<BoxPx>>>,
    out: &Path,
    flip: bool,
) {
    build_with(ds, net, camera, mode, boxes, out, flip, None)
}

/// A policy cache; `guided` gives the guided overlay and its maps.
#[allow(clippy::too_many_arguments)]
fn build_with(
    ds: &Dataset,
    net: &Backbone,
    camera: &str,
    mode: ViewMode,
    boxes: Option<&BTreeMap<String, Vec<BoxPx>>>,
    out: &Path,
    flip: bool,
    guided: Option<(GuidedSpec, &BTreeMap<String, DemoGuide>)>,
) {
    let textures = TextureBank::procedural(4, 64, 0).unwrap();
    let cfg = BuildConfig {
        camera: camera.into(),
        augment: AugmentSpec {
            count: 2,
            seed: 0,
            crop_px: 224,
            overlay_alpha: 0.6,
            overlay_prob: 0.5,
            textures: "procedural:4:0".into(),
            policy: Some(PolicySpec {
                view: PolicyView::with_mode(mode),
                encoder_px: 112,
                rois: boxes.map(|_| "rois.hdf5 (oracle)".to_string()),
                flip,
                guided: guided.as_ref().map(|g| g.0.clone()),
            }),
        },
        textures: &textures,
        batch_frames: 4,
        boxes,
        masks: guided.map(|g| g.1),
    };
    cache::build(ds, net, &cfg, out, &mut |_| {}, &|| false).unwrap();
}

struct Fixture {
    _dir: tempfile::TempDir,
    root: PathBuf,
}

/// Held by every test here: training seeds `flex`'s one generator at each step, and another
/// test's draws in between would change the noise (and break the exact-resume comparison).
fn device_rng() -> std::sync::MutexGuard<'static, ()> {
    seeker_model::device::rng_lock()
}

fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().to_path_buf();
    make_dataset(&root.join("d.hdf5"));
    let ds = Dataset::open(root.join("d.hdf5")).unwrap();
    let boxes = make_rois(&ds, &root.join("rois.hdf5"));
    let net = Backbone::load(BackboneKind::EfficientNetLite0, weights()).unwrap();
    build(
        &ds,
        &net,
        "robot0_eye_in_hand",
        ViewMode::Whole,
        None,
        &root.join("eye"),
    );
    build(
        &ds,
        &net,
        "agentview",
        ViewMode::Crop,
        Some(&boxes),
        &root.join("crop"),
    );
    build(
        &ds,
        &net,
        "agentview",
        ViewMode::Whole,
        None,
        &root.join("whole"),
    );
    Fixture { _dir: dir, root }
}

fn config(root: &Path, agentview: &str, film: bool, run: &str, steps: usize) -> PolicyConfig {
    let mut cfg = PolicyConfig {
        run_dir: root.join(run),
        row: "test".into(),
        datasets: vec![PolicyDataset {
            path: root.join("d.hdf5"),
            agentview: root.join(agentview),
            eye_in_hand: root.join("eye"),
            film_rois: None,
            agentview_mirror: None,
            eye_in_hand_mirror: None,
        }],
        model: PolicyModel {
            film,
            down_dims: vec![16, 32],
            feature_dim: 16,
            keypoints: 8,
            token_hidden: 16,
            fused_dim: 32,
            ..PolicyModel::default()
        },
        optim: Default::default(),
        schedule: PolicySchedule {
            steps,
            checkpoint_every: 1000,
            overlay_warmup_steps: 10,
            ..PolicySchedule::default()
        },
        inference: seeker_model::scheduler::SchedulerConfig::ddim(),
        mirror: Default::default(),
    };
    cfg.optim.batch_size = 8;
    cfg.optim.lr = 1e-3;
    cfg.optim.warmup_steps = 5;
    cfg
}

#[test]
fn a_policy_trains_resumes_exactly_and_samples_a_chunk() {
    let fx = fixture();
    let root = &fx.root;
    let _rng = device_rng();
    let ds = Dataset::open(root.join("d.hdf5")).unwrap();
    let crop = seeker_vision::cache::FeatureCache::open(root.join("crop")).unwrap();
    assert_eq!(
        crop.meta().grid,
        [7, 7],
        "112 px through four stride-2 stages"
    );
    let demo = crop.demo("demo_0").unwrap();
    let v0 = &demo.views[3][0];
    let b = v0.focus.unwrap();
    // The square (36 px at 240 → 33.6 at 224) plus 8 px a side, centred on it.
    assert!(
        (b.width() - (36.0 * 224.0 / 240.0 + 16.0)).abs() < 1e-3,
        "{b:?}"
    );
    assert!(demo.views[3][1].overlay.is_none() && demo.views[3][2].overlay.is_some());
    drop(ds);

    // The loss falls: 150 steps on two demos.
    let mut long_cfg = config(root, "crop", true, "long", 150);
    long_cfg.optim.lr = 3e-3;
    let mut t = PolicyTrainer::new(long_cfg, false).unwrap();
    let mut long = Vec::new();
    while t.step < 150 {
        long.push(t.step().unwrap().loss);
    }
    let head: f32 = long[..10].iter().sum::<f32>() / 10.0;
    let tail: f32 = long[140..].iter().sum::<f32>() / 10.0;
    // Measured: 1.11 → 0.75 (a model that does not learn stays at the noise's variance, 1).
    assert!(tail < 0.8 * head, "loss {head} → {tail}");

    // Straight to 40 steps, against 20 + a resume to 40.
    let cfg = config(root, "crop", true, "a", 40);
    let mut t = PolicyTrainer::new(cfg.clone(), false).unwrap();
    let mut losses = Vec::new();
    while t.step < 40 {
        losses.push(t.step().unwrap().loss);
    }
    t.save().unwrap();

    let mut cfg_b = config(root, "crop", true, "b", 40);
    let mut t = PolicyTrainer::new(cfg_b.clone(), false).unwrap();
    while t.step < 20 {
        t.step().unwrap();
    }
    t.save().unwrap();
    cfg_b.schedule.steps = 40;
    let mut t = PolicyTrainer::new(cfg_b, true).unwrap();
    assert_eq!(t.step, 20);
    let mut resumed = Vec::new();
    while t.step < 40 {
        resumed.push(t.step().unwrap().loss);
    }
    t.save().unwrap();
    assert_eq!(
        &losses[20..],
        resumed.as_slice(),
        "a resumed run repeats its batches and noise"
    );
    // The checkpoints' EMA policies sample an 8-step chunk from a batch's observation, the
    // same chunk for the same noise: the resumed EMA is the uninterrupted one.
    let device = seeker_model::device::inference();
    let sample = |run: &str| -> Vec<f32> {
        let ckpt = PolicyCheckpoint::open(&root.join(run)).unwrap();
        assert_eq!(ckpt.meta.agentview.roi_source.as_deref(), Some("oracle"));
        assert_eq!(ckpt.meta.step, 40);
        let policy = ckpt.policy(&device).unwrap();
        let set = PolicySet::load(&ckpt.config, Some(ckpt.normalizers.clone())).unwrap();
        let batch = set.batch(0, 2, 0.0, false, &device).unwrap();
        let sched = ckpt
            .config
            .inference
            .build(seeker_model::scheduler::NoiseSchedule::diffusion_policy())
            .unwrap();
        let mut noise = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(7);
        let chunk = policy
            .predict_action(batch.obs, sched.as_ref(), &mut noise)
            .unwrap();
        assert_eq!(chunk.dims(), [2, 8, 7]);
        chunk.into_data().try_to_vec::<f32>().unwrap()
    };
    let (a, b) = (sample("a"), sample("b"));
    assert!(a.iter().all(|x| x.is_finite()));
    assert_eq!(
        a, b,
        "the resumed run's EMA policy samples what the uninterrupted one does"
    );
}

#[test]
fn bad_input_is_refused_in_one_line() {
    let fx = fixture();
    let root = &fx.root;
    let _rng = device_rng();
    // Box FiLM on a whole view made without boxes.
    let err = PolicySet::load(&config(root, "whole", true, "r", 10), None)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("model.film needs boxes"), "{err}");
    // A wrist cache made as a crop.
    let mut cfg = config(root, "crop", true, "r", 10);
    cfg.datasets[0].eye_in_hand = root.join("crop");
    let err = PolicySet::load(&cfg, None).err().unwrap().to_string();
    assert!(err.contains("never cropped"), "{err}");
    // A crop cache without an ROI file.
    let ds = Dataset::open(root.join("d.hdf5")).unwrap();
    let net = Backbone::load(BackboneKind::EfficientNetLite0, weights()).unwrap();
    let textures = TextureBank::procedural(4, 64, 0).unwrap();
    let bc = BuildConfig {
        camera: "agentview".into(),
        augment: AugmentSpec {
            count: 0,
            seed: 0,
            crop_px: 224,
            overlay_alpha: 0.6,
            overlay_prob: 0.5,
            textures: "procedural:4:0".into(),
            policy: Some(PolicySpec {
                view: PolicyView::with_mode(ViewMode::Crop),
                encoder_px: 112,
                rois: None,
                flip: false,
                guided: None,
            }),
        },
        textures: &textures,
        batch_frames: 4,
        boxes: None,
        masks: None,
    };
    let err = cache::build(&ds, &net, &bc, &root.join("x"), &mut |_| {}, &|| false)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("needs boxes") && err.contains("seeker roi oracle"),
        "{err}"
    );
    // A box outside the image.
    let mut far = BTreeMap::new();
    for d in ds.demos() {
        far.insert(
            d.name.clone(),
            vec![BoxPx::new(200.0, 10.0, 260.0, 40.0); d.len],
        );
    }
    let bc = BuildConfig {
        boxes: Some(&far),
        masks: None,
        ..bc
    };
    let err = cache::build(&ds, &net, &bc, &root.join("y"), &mut |_| {}, &|| false)
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("outside the image") && err.contains("demo_0 frame 0"),
        "{err}"
    );
    // NaN in the proprioception (our writer refuses to store one; h5py does not).
    make_dataset(&root.join("nan.hdf5"));
    let python = std::env::var("SEEKER_PYTHON").unwrap_or_else(|_| {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../.venv/bin/python")
            .display()
            .to_string()
    });
    let ok = std::process::Command::new(&python)
        .arg("-c")
        .arg("import h5py,sys; f=h5py.File(sys.argv[1],'r+'); d=f['data/demo_0/obs/robot0_eef_pos']; d[3,0]=float('nan'); f.close()")
        .arg(root.join("nan.hdf5"))
        .status()
        .expect("python with h5py (scripts/setup.sh)");
    assert!(ok.success());
    let mut cfg = config(root, "crop", true, "r", 10);
    cfg.datasets[0].path = root.join("nan.hdf5");
    let err = PolicySet::load(&cfg, None).err().unwrap().to_string();
    assert!(
        err.contains("nan.hdf5")
            && err.contains("robot0_eef_pos")
            && err.contains("row 3")
            && err.contains("finite"),
        "{err}"
    );
    // A Seeker cache is not a policy cache.
    let seeker = BuildConfig {
        augment: AugmentSpec {
            policy: None,
            ..bc.augment.clone()
        },
        boxes: None,
        masks: None,
        ..bc
    };
    cache::build(&ds, &net, &seeker, &root.join("s"), &mut |_| {}, &|| false).unwrap();
    let mut cfg = config(root, "s", false, "r", 10);
    cfg.datasets[0].agentview = root.join("s");
    let err = PolicySet::load(&cfg, None).err().unwrap().to_string();
    assert!(err.contains("not a policy cache"), "{err}");
}

#[test]
fn mirror_aug_draws_flipped_views_with_reflected_state_and_actions() {
    let fx = fixture();
    let root = &fx.root;
    let _rng = device_rng();
    let ds = Dataset::open(root.join("d.hdf5")).unwrap();
    let net = Backbone::load(BackboneKind::EfficientNetLite0, weights()).unwrap();
    for (camera, out) in [
        ("agentview", "whole_flip"),
        ("robot0_eye_in_hand", "eye_flip"),
    ] {
        build_flipped(
            &ds,
            &net,
            camera,
            ViewMode::Whole,
            None,
            &root.join(out),
            true,
        );
    }
    let mirror_cfg = |prob: f32| {
        let mut cfg = config(root, "whole", false, "m", 10);
        cfg.model.actions = seeker_model::proprio::ActionKind::Absolute;
        cfg.mirror.enable = true;
        cfg.mirror.prob = prob;
        cfg.datasets[0].agentview_mirror = Some(root.join("whole_flip"));
        cfg.datasets[0].eye_in_hand_mirror = Some(root.join("eye_flip"));
        cfg
    };
    let device = seeker_model::device::inference();
    let plain = PolicySet::load(&mirror_cfg(0.0), None).unwrap();
    let mirrored = PolicySet::load(&mirror_cfg(1.0), None).unwrap();
    assert_eq!((plain.action_dim, plain.state_dim), (10, 9));
    // The normalisers cover both: y spans ±0.02·(T − 1), symmetric about 0.
    let y = &plain.normalizers.get("obs/robot0_eef_pos").unwrap();
    assert!(
        (y.min[1] + y.max[1]).abs() < 1e-6 && y.max[1] > 0.2,
        "{y:?}"
    );
    let a = plain.batch(0, 8, 0.0, true, &device).unwrap();
    let b = mirrored.batch(0, 8, 0.0, true, &device).unwrap();
    let v = |t: burn::prelude::Tensor<3>| t.into_data().try_to_vec::<f32>().unwrap();
    let (sa, sb) = (v(a.obs.state), v(b.obs.state));
    for (fa, fb) in sa.chunks(9).zip(sb.chunks(9)) {
        // x and z kept, y reflected; the fingers unchanged.
        assert!((fa[0] - fb[0]).abs() < 1e-5 && (fa[2] - fb[2]).abs() < 1e-5);
        assert!((fa[1] + fb[1]).abs() < 1e-5, "{fa:?} {fb:?}");
        assert_eq!(fa[7..], fb[7..]);
    }
    let (aa, ab) = (v(a.actions), v(b.actions));
    for (fa, fb) in aa.chunks(10).zip(ab.chunks(10)) {
        assert!((fa[1] + fb[1]).abs() < 1e-5 && (fa[0] - fb[0]).abs() < 1e-5);
        assert_eq!(fa[9], fb[9], "the gripper command is unchanged");
        // The 6-D rotation is the reflected one: R' = diag(1, −1, 1) R diag(−1, 1, 1).
        let signs = [-1.0, 1.0, 1.0, 1.0, -1.0, -1.0];
        for i in 0..6 {
            assert!(
                (fa[3 + i] * signs[i] - fb[3 + i]).abs() < 1e-5,
                "{fa:?} {fb:?}"
            );
        }
    }
    let (ta, tb) = (
        a.obs.agentview.into_data().try_to_vec::<f32>().unwrap(),
        b.obs.agentview.into_data().try_to_vec::<f32>().unwrap(),
    );
    assert!(
        ta.iter().zip(&tb).any(|(x, y)| (x - y).abs() > 1e-3),
        "the flipped tokens differ"
    );
    // Refusals: no mirrored caches, a flipped cache as the plain one, deltas, and a camera
    // the mirror does not fit.
    let mut cfg = mirror_cfg(0.5);
    cfg.datasets[0].eye_in_hand_mirror = None;
    let err = PolicySet::load(&cfg, None).err().unwrap().to_string();
    assert!(
        err.contains("eye_in_hand_mirror") && err.contains("--flip"),
        "{err}"
    );
    let mut cfg = mirror_cfg(0.5);
    cfg.datasets[0].agentview = root.join("whole_flip");
    let err = PolicySet::load(&cfg, None).err().unwrap().to_string();
    assert!(err.contains("mirrored (--flip) cache"), "{err}");
    let mut cfg = mirror_cfg(0.5);
    cfg.model.actions = seeker_model::proprio::ActionKind::Delta;
    assert!(cfg.validate().unwrap_err().contains("absolute"));
    let mut cfg = mirror_cfg(0.5);
    cfg.mirror.frame_pos = [0.0, 0.3, 1.0];
    let err = PolicySet::load(&cfg, None).err().unwrap().to_string();
    assert!(err.contains("does not fit camera agentview"), "{err}");
}

/// `schedule.overlay` selects the overlay: a guided agentview cache trains under
/// `overlay = "guided"` and is refused under the default, and the other way round.
#[test]
fn the_overlay_key_must_match_the_agentview_cache() {
    let fx = fixture();
    let root = &fx.root;
    let _rng = device_rng();
    let ds = Dataset::open(root.join("d.hdf5")).unwrap();
    let net = Backbone::load(BackboneKind::EfficientNetLite0, weights()).unwrap();
    let grid = seeker_data::roi_file::TokenGrid {
        grid: [14, 14],
        stride_px: 16.0,
        offset_px: 7.5,
        input_px: 224.0,
    };
    let maps: BTreeMap<String, DemoGuide> = ds
        .demos()
        .iter()
        .map(|d| {
            let g = DemoGuide {
                grid,
                maps: (0..d.len)
                    .map(|t| (0..196).map(|c| ((c + t) % 7) as f32).collect())
                    .collect(),
                views: vec![[8.0, 8.0, 224.0]; d.len],
            };
            (d.name.clone(), g)
        })
        .collect();
    let spec = GuidedSpec {
        overlay: GuidedOverlay::default(),
        rois: "rois.hdf5 (seeker)".into(),
    };
    build_with(
        &ds,
        &net,
        "agentview",
        ViewMode::Whole,
        None,
        &root.join("guided"),
        false,
        Some((spec, &maps)),
    );
    let err = PolicySet::load(&config(root, "guided", false, "g", 10), None)
        .err()
        .unwrap()
        .to_string();
    assert!(
        err.contains("guided overlay") && err.contains("overlay = \"guided\""),
        "{err}"
    );
    let mut cfg = config(root, "guided", false, "g", 10);
    cfg.schedule.overlay = OverlayKind::Guided;
    assert!(PolicySet::load(&cfg, None).is_ok());
    let mut cfg = config(root, "whole", false, "w", 10);
    cfg.schedule.overlay = OverlayKind::Guided;
    let err = PolicySet::load(&cfg, None).err().unwrap().to_string();
    assert!(err.contains("--guided-rois"), "{err}");
}
