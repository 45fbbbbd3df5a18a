//! A GPU backend against `flex` on the same model and inputs: the readout forward (maps,
//! head weights, context), the backward to the tokens, the U-Net's loss, one AdamW step, and
//! the ROI extracted from each backend's maps. The model is initialised on `flex` and forked
//! to the other device, so both hold the same weights; the regression objective draws no
//! noise, so both see the same loss. Tolerance 1e-4 (absolute, or relative to the larger
//! value where it exceeds 1).
//!
//! Built only with a GPU feature: `cargo test --release -p seeker-model --features wgpu --test
//! backend_parity` (Vulkan: Mesa's lavapipe runs it on the CPU), or `--features cuda`.
#![cfg(any(feature = "wgpu", feature = "cuda"))]

use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seeker_model::diffusion_head::Objective;
use seeker_model::readout::ReadoutConfig;
use seeker_model::roi::{self, CellGeometry, RoiConfig, ViewCrop};
use seeker_model::scheduler::{DdpmScheduler, NoiseSchedule};
use seeker_model::seeker::{Batch, Seeker, SeekerConfig};

const TOL: f32 = 1e-4;

fn gpu() -> Device {
    #[cfg(feature = "cuda")]
    return Device::cuda(0).autodiff();
    #[cfg(not(feature = "cuda"))]
    Device::wgpu(Default::default()).autodiff()
}

fn close(what: &str, a: &[f32], b: &[f32]) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let (i, err) = a
        .iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs() / x.abs().max(y.abs()).max(1.0))
        .enumerate()
        .fold((0, 0.0f32), |m, (i, e)| if e > m.1 { (i, e) } else { m });
    assert!(
        err <= TOL,
        "{what}: largest difference {err:e} at {i} ({} vs {})",
        a[i],
        b[i]
    );
}

fn host(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

/// The inputs as host vectors: tokens `[4, 2, 16, 8]`, task `[4, 6]`, state `[4, 2, 3]`,
/// actions `[4, 4, 2]`.
struct Inputs {
    tokens: Vec<f32>,
    task: Vec<f32>,
    state: Vec<f32>,
    actions: Vec<f32>,
}

impl Inputs {
    fn new(seed: u64) -> Inputs {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut v =
            |n: usize, s: f32| -> Vec<f32> { (0..n).map(|_| rng.random_range(-s..s)).collect() };
        Inputs {
            tokens: v(4 * 2 * 16 * 8, 2.0),
            task: v(4 * 6, 1.0),
            state: v(4 * 2 * 3, 1.0),
            actions: v(4 * 4 * 2, 1.0),
        }
    }

    fn batch(&self, device: &Device) -> Batch {
        Batch {
            tokens: Tensor::<1>::from_floats(self.tokens.as_slice(), device)
                .reshape([4, 2, 16, 8])
                .require_grad(),
            task: Tensor::<1>::from_floats(self.task.as_slice(), device).reshape([4, 6]),
            state: Tensor::<1>::from_floats(self.state.as_slice(), device).reshape([4, 2, 3]),
            head_state: None,
            actions: Tensor::<1>::from_floats(self.actions.as_slice(), device).reshape([4, 4, 2]),
            first_view: None,
        }
    }
}

/// Forward, loss, the tokens' gradient, the ROI of every frame, and the loss after one
/// AdamW step, all on the host.
struct Figures {
    fused: Vec<f32>,
    maps: Vec<f32>,
    weights: Vec<f32>,
    context: Vec<f32>,
    loss: f32,
    grad: Vec<f32>,
    masks: Vec<Vec<bool>>,
    loss_after_step: f32,
}

fn figures(model: Seeker, inputs: &Inputs, device: &Device) -> Figures {
    let scheduler = DdpmScheduler::new(NoiseSchedule::diffusion_policy(), 100);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let batch = inputs.batch(device);
    let (loss, out) = model
        .loss(Objective::Regression, &batch, None, &scheduler, 1, &mut rng)
        .unwrap();
    let loss_value = loss.clone().into_scalar::<f32>();
    let grads = loss.backward();
    let grad = batch
        .tokens
        .grad(&grads)
        .expect("a gradient to the tokens")
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    let [b, h, np] = out.head_maps.dims();
    let maps: Vec<f32> = out
        .head_maps
        .clone()
        .reshape([b, h * np])
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    let weights = host(out.head_weights.clone());
    let geometry = CellGeometry::vit((4, 4), 56);
    let view = ViewCrop {
        top: 0.0,
        left: 0.0,
        side: 224.0,
    };
    let masks = (0..b)
        .map(|i| {
            roi::extract(
                &maps[i * h * np..(i + 1) * h * np],
                &weights[i * h..(i + 1) * h],
                &geometry,
                &view,
                &RoiConfig::default(),
            )
            .unwrap()
            .mask
        })
        .collect();
    let params = GradientsParams::from_grads(grads, &model);
    let mut optim = AdamWConfig::new().with_weight_decay(1e-6).init();
    let stepped = optim.step(1e-3, model, params);
    let (after, _) = stepped
        .loss(
            Objective::Regression,
            &inputs.batch(device),
            None,
            &scheduler,
            1,
            &mut rng,
        )
        .unwrap();
    Figures {
        fused: host(out.fused),
        maps,
        weights,
        context: host(out.context),
        loss: loss_value,
        grad,
        masks,
        loss_after_step: after.into_scalar::<f32>(),
    }
}

/// The tests' readout: 4 × 4 tokens of width 8, state 3, task 6, D = 32 over 4 heads.
fn small_readout() -> ReadoutConfig {
    ReadoutConfig::new(8, 4, 4, 3, 6)
        .with_film_hidden(16)
        .with_dim(32)
        .with_heads(4)
}

/// A Seeker around `readout`: two frames, horizon 4, a [32, 64] U-Net.
fn small_seeker(readout: ReadoutConfig) -> SeekerConfig {
    SeekerConfig::new(readout, 2)
        .with_horizon(4)
        .with_down_dims(vec![32, 64])
        .with_task_proj_dim(8)
}

/// `readout`'s Seeker initialised on `flex` from `seed`, and the same weights forked to the
/// GPU: the figures of each on the inputs drawn from `inputs_seed` (flex's first).
fn on_both(readout: ReadoutConfig, seed: u64, inputs_seed: u64) -> (Figures, Figures) {
    let cpu = Device::flex().autodiff();
    cpu.seed(seed);
    let model = small_seeker(readout).init(&cpu);
    let device = gpu();
    let other = model.clone().fork(&device);
    let inputs = Inputs::new(inputs_seed);
    (
        figures(model, &inputs, &cpu),
        figures(other, &inputs, &device),
    )
}

#[test]
fn the_gpu_backend_trains_and_extracts_as_flex_does() {
    let (a, b) = on_both(small_readout(), 3, 11);
    close("fused map", &a.fused, &b.fused);
    close("head maps", &a.maps, &b.maps);
    close("head weights", &a.weights, &b.weights);
    close("context", &a.context, &b.context);
    close("loss", &[a.loss], &[b.loss]);
    close("d loss / d tokens", &a.grad, &b.grad);
    assert_eq!(a.masks, b.masks, "top-p masks");
    close(
        "loss after one AdamW step",
        &[a.loss_after_step],
        &[b.loss_after_step],
    );
    assert!(a.loss_after_step != a.loss, "the step changed nothing");
}

/// The authors' readout (α-entmax, whose threshold search on a GPU takes a fixed number of
/// Newton steps instead of testing convergence on the host; three rounds, cosine gating)
/// matches `flex` within 1e-4, and the ROI boxes drawn on the GPU from its maps are the host's
/// boxes, cell for cell: tight, square, and grown to a floor, as a training step draws them.
#[test]
fn entmax_and_the_device_boxes_on_the_gpu_match_flex() {
    use seeker_model::nn::entmax::AttentionKind;
    use seeker_model::readout::GatingKind;
    use seeker_model::roi::BoxShape;
    use seeker_model::roi_device;
    let readout = small_readout()
        .with_steps(3)
        .with_attention(AttentionKind::Entmax)
        .with_gating(GatingKind::Cosine);
    let (a, b) = on_both(readout, 5, 17);
    let device = gpu();
    close("entmax: head maps", &a.maps, &b.maps);
    close("entmax: context", &a.context, &b.context);
    close("entmax: d loss / d tokens", &a.grad, &b.grad);
    assert_eq!(a.masks, b.masks, "entmax: top-p masks");
    // The boxes of the flex maps, drawn on the host and on the GPU.
    let (n, h, np) = (a.weights.len() / 4, 4, 16);
    for (shape, min_cells) in [
        (BoxShape::Tight, 0),
        (BoxShape::Square, 0),
        (BoxShape::Tight, 6),
    ] {
        let cfg = RoiConfig {
            shape,
            ..RoiConfig::default()
        };
        let maps = Tensor::<1>::from_floats(a.maps.as_slice(), &device).reshape([n, h, np]);
        let weights = Tensor::<1>::from_floats(a.weights.as_slice(), &device).reshape([n, h]);
        let got = host(
            roi_device::roi_boxes(maps, weights, (4, 4), &cfg)
                .grow(min_cells)
                .cells(),
        );
        for i in 0..n {
            let want = roi::roi_cells(
                &a.maps[i * h * np..(i + 1) * h * np],
                &a.weights[i * h..(i + 1) * h],
                (4, 4),
                &cfg,
            )
            .unwrap();
            let want = seeker_model::trim::grow_box(&want, (4, 4), min_cells);
            let row: Vec<bool> = got[i * np..(i + 1) * np].iter().map(|&v| v > 0.5).collect();
            assert_eq!(row, want, "{shape:?} floor {min_cells}, frame {i}");
        }
    }
}

/// The device ViT on the GPU gives the CPU kernels' tokens within 1e-4, on the vision parity
/// fixtures' seeded random weights (DINOv3 ViT-S+/16: RoPE, registers, the gated MLP; and
/// DINOv2 with registers: learned positions).
#[test]
fn the_vit_on_the_gpu_matches_the_cpu_kernels() {
    use seeker_model::backbone_device::DeviceVit;
    use seeker_vision::testing::Manifest;
    use seeker_vision::weights::write_f32;
    use seeker_vision::{Backbone, BackboneKind};
    let tmp = tempfile::tempdir().unwrap();
    let device = gpu();
    for kind in [
        BackboneKind::Dinov3Vits16Plus,
        BackboneKind::Dinov2Vits14Reg,
    ] {
        let fixture = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../seeker-vision/tests/fixtures")
            .join(kind.name())
            .join("manifest.json");
        let path = tmp.path().join(format!("{}.safetensors", kind.name()));
        write_f32(&path, &Manifest::read(&fixture).unwrap().tensors()).unwrap();
        let vit = Backbone::load(kind, &path).unwrap().vit().unwrap();
        let pixels: Vec<f32> = seeker_vision::testing::uniform(11, 2 * 3 * 224 * 224)
            .into_iter()
            .map(|u| 2.0 * u)
            .collect();
        let cpu = vit.forward(&pixels, 2, 224, 224).unwrap();
        let out = DeviceVit::new(vit, &device).forward(
            Tensor::<1>::from_floats(pixels.as_slice(), &device).reshape([2, 3, 224, 224]),
        );
        close(
            &format!("{kind} patches"),
            &out.patches.into_data().try_to_vec::<f32>().unwrap(),
            &cpu.patches,
        );
        close(&format!("{kind} cls"), &host(out.cls), &cpu.cls);
    }
}

/// One AdamW step (DP's optimizer) on the regression loss of `inputs`: the stepped model and
/// the loss before it.
fn adam_step(
    model: Seeker,
    optim: &mut burn::optim::ModuleOptimizer,
    inputs: &Inputs,
    device: &Device,
) -> (Seeker, f32) {
    let scheduler = DdpmScheduler::new(NoiseSchedule::diffusion_policy(), 100);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let (loss, _) = model
        .loss(
            Objective::Regression,
            &inputs.batch(device),
            None,
            &scheduler,
            1,
            &mut rng,
        )
        .unwrap();
    let value = loss.clone().into_scalar::<f32>();
    let grads = GradientsParams::from_grads(loss.backward(), &model);
    (optim.step(1e-3, model, grads), value)
}

/// A checkpoint written by a run on one backend resumes on the other: the model state and
/// AdamW's moments saved on the GPU load into a fresh `flex` model (and the reverse), whose
/// next losses follow the run that kept going on its own backend, within 1e-4. The
/// inference weights (`readout.safetensors`' form) load across as well.
#[test]
fn a_checkpoint_from_one_backend_resumes_on_the_other() {
    use seeker_model::optim::{adamw, OptimConfig};
    use seeker_model::run::{CheckpointDir, RunDir};
    let cpu = Device::flex().autodiff();
    let config = small_seeker(small_readout());
    let inputs = Inputs::new(23);
    for (from, to) in [(gpu(), cpu.clone()), (cpu.clone(), gpu())] {
        cpu.seed(9);
        let mut model = config.init(&cpu).fork(&from);
        let mut optim = adamw(&OptimConfig::default());
        for _ in 0..2 {
            model = adam_step(model, &mut optim, &inputs, &from).0;
        }
        let dir = tempfile::tempdir().unwrap();
        let w = RunDir::new(dir.path()).begin(2).unwrap();
        w.json("meta.json", &2).unwrap();
        w.state("coarse", &model).unwrap();
        w.safetensors("model.safetensors", &model).unwrap();
        w.optimizer(&optim).unwrap();
        let saved = CheckpointDir::open(&w.commit(2, &[]).unwrap()).unwrap();
        let mut resumed = config.init(&to);
        saved.load_state("coarse", &mut resumed).unwrap();
        let mut resumed_optim = saved.optimizer(&OptimConfig::default()).unwrap();
        let weights = saved
            .load_safetensors("model.safetensors", config.init(&to), "Seeker")
            .unwrap();
        let (a, b) = (
            figures(model.clone(), &inputs, &from),
            figures(weights, &inputs, &to),
        );
        close(
            "inference weights across backends: head maps",
            &a.maps,
            &b.maps,
        );
        close(
            "inference weights across backends: loss",
            &[a.loss],
            &[b.loss],
        );
        for k in 0..2 {
            let (m, la) = adam_step(model, &mut optim, &inputs, &from);
            let (r, lr) = adam_step(resumed, &mut resumed_optim, &inputs, &to);
            close(&format!("loss {k} steps after the resume"), &[la], &[lr]);
            (model, resumed) = (m, r);
        }
    }
}
