//! Training from pixels: the tokens a batch computes through the backbone from the stored
//! frames equal the feature cache's for the centre view (so the two paths train the same
//! model), and the augmented views are fresh crops and overlays, drawn again identically for
//! the same step (so a resumed pixel run repeats its batches); the ViTs on burn's device give
//! the kernels' tokens; a data-parallel step equals the single-device one. Real
//! EfficientNet-Lite0 weights (`scripts/setup.sh`).

use std::path::{Path, PathBuf};

use burn::prelude::*;
use seeker_data::image::TextureBank;
use seeker_data::{Dataset, DatasetWriter, WriteOptions};
use seeker_model::config::{DatasetSpec, TrainConfig};
use seeker_model::samples::TrainingSet;
use seeker_vision::cache::{self, AugmentSpec, BuildConfig};
use seeker_vision::{Backbone, BackboneKind};

fn weights() -> PathBuf {
    let p =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../weights/efficientnet-lite0.safetensors");
    assert!(p.exists(), "{}: run scripts/setup.sh", p.display());
    p
}

/// Two demos of a red square moving over a grey table, with the low-dim keys Seeker reads.
fn make_dataset(path: &Path) {
    let mut w = DatasetWriter::create(
        path,
        &serde_json::json!({"env_name": "Stack"}),
        WriteOptions::default(),
    )
    .unwrap();
    for n in [10usize, 9] {
        let mut d = w.demo().unwrap();
        let mut px = vec![0u8; n * 240 * 240 * 3];
        for (i, v) in px.iter_mut().enumerate() {
            *v = 60 + ((i / 3 / 240) % 40) as u8 + (i % 3) as u8 * 20;
        }
        let (mut eef, mut actions, mut grip) = (vec![], vec![], vec![]);
        for t in 0..n {
            let x = 30 + t * 18;
            for y in 90..126 {
                for xx in x..x + 36 {
                    let i = ((t * 240 + y) * 240 + xx) * 3;
                    px[i..i + 3].copy_from_slice(&[220, 20, 20]);
                }
            }
            eef.extend([t as f64 * 0.1, 0.0, 1.0]);
            grip.extend([0.04 - 0.002 * t as f64, -0.04 + 0.002 * t as f64]);
            actions.extend([t as f64 / n as f64, 0.1, 0.0, 0.0, 0.0, 0.0, -1.0]);
        }
        d.write("actions", &[n, 7], &actions).unwrap();
        d.write("obs/agentview_image", &[n, 240, 240, 3], &px)
            .unwrap();
        d.write("obs/robot0_eef_pos", &[n, 3], &eef).unwrap();
        d.write("obs/robot0_gripper_qpos", &[n, 2], &grip).unwrap();
        d.finish().unwrap();
    }
    w.finish().unwrap();
}

fn config(data: &Path, features: Option<PathBuf>) -> TrainConfig {
    let mut cfg = TrainConfig {
        datasets: vec![DatasetSpec {
            path: data.to_path_buf(),
            features,
            task: "stack".into(),
            keys: None,
            first_view_features: None,
        }],
        ..TrainConfig::default()
    };
    cfg.pixels.weights = weights();
    cfg
}

/// The agentview tokens of every frame's centre view (no augmented views) into `out`.
fn centre_cache(ds: &Dataset, backbone: &Backbone, out: &Path) {
    let textures = TextureBank::procedural(4, 64, 0).unwrap();
    let build = BuildConfig {
        camera: "agentview".into(),
        augment: AugmentSpec {
            count: 0,
            seed: 0,
            crop_px: 224,
            overlay_alpha: 0.6,
            overlay_prob: 0.5,
            textures: "procedural:4:0".into(),
            policy: None,
        },
        textures: &textures,
        batch_frames: 4,
        boxes: None,
        masks: None,
    };
    cache::build(ds, backbone, &build, out, &mut |_| {}, &|| false).unwrap();
}

/// Held by the tests that seed `flex`'s one random generator and then draw from it (model
/// initialisation, augmentation): see `seeker_model::device::rng_lock`.
fn device_rng() -> std::sync::MutexGuard<'static, ()> {
    seeker_model::device::rng_lock()
}

fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn pixel_tokens_match_the_cache_and_augment_reproducibly() {
    let _rng = device_rng();
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.hdf5");
    make_dataset(&data);
    let feats = dir.path().join("d.features");
    let ds = Dataset::open(&data).unwrap();
    let backbone = Backbone::load(BackboneKind::EfficientNetLite0, weights()).unwrap();
    centre_cache(&ds, &backbone, &feats);

    let mut embed = |_: &str| Ok(vec![0.5f32; 8]);
    let cached = TrainingSet::load(&config(&data, Some(feats)), None, &mut embed, None).unwrap();
    let pixels = TrainingSet::load(&config(&data, None), None, &mut embed, None).unwrap();
    assert!(pixels.from_pixels() && !cached.from_pixels());
    assert_eq!(pixels.tokens.backbone, cached.tokens.backbone);
    assert_eq!(pixels.tokens.weights_sha256, cached.tokens.weights_sha256);
    assert_eq!(pixels.tokens.grid, cached.tokens.grid);

    let device = Device::flex();
    let (b, step) = (3, 1);
    let a = cached.batch(step, b, false, &device).unwrap();
    let p = pixels.batch(step, b, false, &device).unwrap();
    assert_eq!(p.tokens.dims(), a.tokens.dims());
    assert_eq!(values(p.state), values(a.state));
    assert_eq!(values(p.actions), values(a.actions));
    // The cache stores half precision: |x − f16(x)| ≤ 2^-11 |x| (+ subnormals).
    let (pt, at) = (values(p.tokens), values(a.tokens));
    let worst = pt
        .iter()
        .zip(&at)
        .map(|(x, y)| (x - y).abs() / (1e-3 + x.abs()))
        .fold(0.0f32, f32::max);
    assert!(
        worst < 1e-3,
        "centre-view tokens differ by {worst} (relative)"
    );

    let aug1 = values(pixels.batch(step, b, true, &device).unwrap().tokens);
    let aug2 = values(pixels.batch(step, b, true, &device).unwrap().tokens);
    assert_eq!(
        aug1, aug2,
        "the same step must draw the same crops and overlays"
    );
    let moved = aug1
        .iter()
        .zip(&pt)
        .filter(|(x, y)| (*x - *y).abs() > 1e-2)
        .count();
    assert!(
        moved > pt.len() / 10,
        "augmented tokens should differ from the centre view's ({moved} of {} moved)",
        pt.len()
    );
    let other = values(pixels.batch(step + 1, b, true, &device).unwrap().tokens);
    assert_ne!(aug1, other, "another step draws other samples");
}

/// Seeded random pixels `[B, 3, H, W]` in about ±2 (normalised range).
fn random_pixels(n: usize, seed: u64) -> Vec<f32> {
    seeker_vision::testing::uniform(seed, n)
        .into_iter()
        .map(|u| 2.0 * u)
        .collect()
}

/// The device ViT (burn's tensor ops) gives the CPU kernels' tokens within 1e-4 (absolute, or
/// relative above 1) on the vision parity fixtures' seeded random weights: learned positions
/// with registers (DINOv2-reg, bicubic antialiased off the 224 grid), RoPE (DINOv3 ViT-S/16)
/// and the gated MLP (ViT-S+/16); at 224 and on a 10 × 12 grid, which recomputes the encoding.
#[test]
fn device_vit_matches_the_cpu_kernels() {
    use seeker_model::backbone_device::DeviceVit;
    use seeker_vision::testing::Manifest;
    use seeker_vision::weights::write_f32;
    let tmp = tempfile::tempdir().unwrap();
    let device = Device::flex();
    for kind in [
        BackboneKind::Dinov2Vits14Reg,
        BackboneKind::Dinov3Vits16,
        BackboneKind::Dinov3Vits16Plus,
    ] {
        let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../seeker-vision/tests/fixtures")
            .join(kind.name())
            .join("manifest.json");
        let manifest = Manifest::read(&fixture).unwrap();
        let path = tmp.path().join(format!("{}.safetensors", kind.name()));
        write_f32(&path, &manifest.tensors()).unwrap();
        let vit = Backbone::load(kind, &path).unwrap().vit().unwrap();
        let on_device = DeviceVit::new(vit.clone(), &device);
        let p = vit.config.patch;
        for (batch, h, w) in [(2, 224, 224), (1, 10 * p, 12 * p + 3)] {
            let pixels = random_pixels(batch * 3 * h * w, 7 + h as u64);
            let cpu = vit.forward(&pixels, batch, h, w).unwrap();
            let out = on_device.forward(
                Tensor::<1>::from_floats(pixels.as_slice(), &device).reshape([batch, 3, h, w]),
            );
            assert_eq!(out.grid, cpu.grid, "{kind}: grid");
            for (what, a, b) in [
                ("patches", values(out.patches), &cpu.patches),
                ("cls", values(out.cls), &cpu.cls),
            ] {
                assert_eq!(a.len(), b.len(), "{kind} {what}: sizes");
                let err = a
                    .iter()
                    .zip(b)
                    .map(|(x, y)| (x - y).abs() / x.abs().max(y.abs()).max(1.0))
                    .fold(0.0f32, f32::max);
                assert!(
                    err <= 1e-4,
                    "{kind} {what} at [{batch}, 3, {h}, {w}]: largest difference {err:e}"
                );
                eprintln!("{kind} {what} at [{batch}, 3, {h}, {w}]: largest difference {err:.1e}");
            }
        }
    }
}

/// In a GPU build, a ViT's pixel batches are embedded on the device (`backbone_device`), and
/// the centre view's tokens equal the cached ones (the CPU kernels, stored in half precision).
/// `cargo test --release -p seeker-model --features wgpu --test pixels` (lavapipe runs it).
#[cfg(any(feature = "wgpu", feature = "cuda"))]
#[test]
fn a_gpu_build_embeds_pixel_batches_on_the_device() {
    use seeker_vision::testing::Manifest;
    use seeker_vision::weights::write_f32;
    assert_ne!(seeker_model::device::backend_name(), "flex");
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.hdf5");
    make_dataset(&data);
    let kind = BackboneKind::Dinov3Vits16;
    let fixture = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../seeker-vision/tests/fixtures/dinov3-vits16/manifest.json");
    let vit = dir.path().join("vit.safetensors");
    write_f32(&vit, &Manifest::read(&fixture).unwrap().tensors()).unwrap();
    let feats = dir.path().join("d.features");
    centre_cache(
        &Dataset::open(&data).unwrap(),
        &Backbone::load(kind, &vit).unwrap(),
        &feats,
    );
    let with_vit = |features: Option<PathBuf>| {
        let mut cfg = config(&data, features);
        cfg.pixels.backbone = kind.name().into();
        cfg.pixels.weights = vit.clone();
        cfg
    };
    let mut embed = |_: &str| Ok(vec![0.5f32; 8]);
    let cached = TrainingSet::load(&with_vit(Some(feats)), None, &mut embed, None).unwrap();
    let pixels = TrainingSet::load(&with_vit(None), None, &mut embed, None).unwrap();
    let device = seeker_model::device::training();
    let a = values(cached.batch(1, 2, false, &device).unwrap().tokens);
    let p = values(pixels.batch(1, 2, false, &device).unwrap().tokens);
    assert_eq!(a.len(), p.len());
    // The cache rounds to half precision (2^-11 relative); the device may differ from the
    // kernels by the parity tolerance, 1e-4.
    let worst = p
        .iter()
        .zip(&a)
        .map(|(x, y)| (x - y).abs() - (x.abs() / 2048.0 + 1e-4))
        .fold(f32::NEG_INFINITY, f32::max);
    assert!(
        worst <= 0.0,
        "device tokens differ from the cache's by {worst:e} beyond f16 rounding + 1e-4"
    );
}

/// Every float parameter of a module, in visiting order.
fn parameters<M: burn::module::Module>(m: &M) -> Vec<f32> {
    struct Collect(Vec<f32>);
    impl burn::module::ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            self.0
                .extend(p.val().into_data().try_to_vec::<f32>().unwrap());
        }
    }
    let mut c = Collect(Vec::new());
    m.visit(&mut c);
    c.0
}

/// Data-parallel training (`schedule.devices`): a step whose batch of 5 is split into shards of
/// 2 and 3 rows gives the single-device step, through the coarse stage, the fine branch and
/// trimming (τ = 1): the same gradient, the same losses, and the same EMA weights after three
/// steps, within 1e-5.
/// The regression objective draws no noise, so the shards see what the whole batch sees. On one
/// machine both shards run on the same device, in turn; a GPU build sends them to two.
/// The trainer tests' run: the regression objective (no noise drawn), a [32, 64] U-Net, no
/// augmented views, fine branch from step 1 and trimming from step 2 at full weight.
fn trainer_config(data: &Path, batch: usize, steps: usize) -> TrainConfig {
    let mut cfg = config(data, None);
    cfg.model.objective = seeker_model::diffusion_head::Objective::Regression;
    cfg.model.down_dims = vec![32, 64];
    cfg.optim.batch_size = batch;
    cfg.schedule.steps = steps;
    cfg.schedule.augmented_views = false;
    cfg.trim.tau_steps = 1;
    cfg.trim.ramp_steps = 0;
    cfg
}

#[test]
fn a_data_parallel_step_equals_the_single_device_step() {
    let _rng = device_rng();
    use seeker_model::train::Trainer;
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.hdf5");
    make_dataset(&data);
    let mut cfg = trainer_config(&data, 5, 3);
    let mut embed = |_: &str| Ok(vec![0.5f32; 8]);
    cfg.run_dir = dir.path().join("one");
    let mut one = Trainer::new(cfg.clone(), false, &mut embed).unwrap();
    cfg.run_dir = dir.path().join("two");
    let mut two = Trainer::new(cfg, false, &mut embed).unwrap();
    let device = seeker_model::device::training();
    two.set_devices(vec![device.clone(), device]).unwrap();
    let close = |a: f32, b: f32| (a - b).abs() <= 1e-5 * a.abs().max(1.0);
    let initial = parameters(one.ema());
    let mut stages = Vec::new();
    for _ in 0..3 {
        // The gradient itself: Adam's update is blind to a gradient's scale.
        let (ga, gb) = (
            one.coarse_gradient().unwrap(),
            two.coarse_gradient().unwrap(),
        );
        assert_eq!(ga.len(), gb.len());
        let scale = ga.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let worst = ga
            .iter()
            .zip(&gb)
            .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
        assert!(
            scale > 0.0 && worst <= 1e-5 * scale,
            "step {}: gradients differ by {worst:e} (largest {scale:e})",
            one.step
        );
        let (a, b) = (one.step().unwrap(), two.step().unwrap());
        assert!(
            close(a.loss, b.loss),
            "step {}: loss {} vs {}",
            a.step,
            a.loss,
            b.loss
        );
        for (what, x, y) in [
            ("fine loss", a.fine_loss, b.fine_loss),
            ("trim loss", a.trim_loss, b.trim_loss),
        ] {
            assert_eq!(x.is_some(), y.is_some(), "step {}: {what}", a.step);
            if let (Some(x), Some(y)) = (x, y) {
                assert!(close(x, y), "step {}: {what} {x} vs {y}", a.step);
            }
        }
        assert_eq!(a.stage, b.stage);
        stages.push(a.stage);
    }
    assert_eq!(stages, ["coarse", "coarse+fine", "trimming"]);
    let (pa, pb) = (parameters(one.ema()), parameters(two.ema()));
    assert_eq!(pa.len(), pb.len());
    let worst = pa
        .iter()
        .zip(&pb)
        .map(|(x, y)| (x - y).abs() / x.abs().max(1.0))
        .fold(0.0f32, f32::max);
    assert!(
        worst <= 1e-5,
        "EMA weights differ by {worst:e} after three steps"
    );
    assert_ne!(pa, initial, "three steps must have moved the weights");
}

/// A step that reads nothing back (what `seeker train` runs between its logged steps, and a
/// GPU step without host synchronisation) makes exactly the update a read step makes, through
/// every stage, for the paper's trimming with its stop rules and for the authors' square box
/// and target; its log carries no figures.
#[test]
fn an_unread_step_makes_the_update_a_read_step_makes() {
    let _rng = device_rng();
    use seeker_model::config::TrimTarget;
    use seeker_model::roi::BoxShape;
    use seeker_model::train::Trainer;
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("d.hdf5");
    make_dataset(&data);
    for authors in [false, true] {
        let mut cfg = trainer_config(&data, 4, 4);
        cfg.trim.min_box_cells = 4;
        if authors {
            cfg.trim.target = TrimTarget::Authors;
            cfg.roi.shape = BoxShape::Square;
        } else {
            cfg.trim.stop_when_inside = true;
            cfg.trim.stop_below_cells = 2;
        }
        let mut embed = |_: &str| Ok(vec![0.5f32; 8]);
        cfg.run_dir = dir.path().join(format!("read-{authors}"));
        let mut read = Trainer::new(cfg.clone(), false, &mut embed).unwrap();
        cfg.run_dir = dir.path().join(format!("unread-{authors}"));
        let mut unread = Trainer::new(cfg, false, &mut embed).unwrap();
        let mut stages = Vec::new();
        for _ in 0..4 {
            let (a, b) = (
                read.step_reading(true).unwrap(),
                unread.step_reading(false).unwrap(),
            );
            assert!(a.loss.is_finite() && a.box_cells.is_finite(), "{a:?}");
            assert!(
                b.loss.is_nan() && b.box_cells.is_nan() && b.peak_mass.is_nan(),
                "{b:?}"
            );
            assert_eq!((b.fine_loss, b.trim_loss, b.trim_rows), (None, None, None));
            assert_eq!(a.stage, b.stage);
            if a.stage == "trimming" {
                assert!(a.trim_loss.is_some_and(f32::is_finite), "{a:?}");
                assert_eq!(a.trim_rows.is_some(), !authors, "{a:?}");
            }
            stages.push(a.stage);
        }
        assert_eq!(stages, ["coarse", "coarse+fine", "trimming", "trimming"]);
        assert_eq!(
            parameters(read.ema()),
            parameters(unread.ema()),
            "authors {authors}: the unread steps moved the weights differently"
        );
    }
}
