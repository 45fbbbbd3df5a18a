//! DP3's observation encoder (Ze et al. 2024, `model/vision/pointnet_extractor.py` in
//! github `YanjieZe/3D-Diffusion-Policy`), the point-cloud policy of the paper's filtering use:
//! a per-point MLP, a max over the points, a projection, beside a state MLP; the two features
//! of every observation frame side by side are the U-Net's global condition (DP3: 64 + 64 per
//! frame, 256 over two frames).
//!
//! - XYZ clouds (DP3's default, `use_pc_color: false`): `Linear 3 → 64 → 128 → 256`, each
//!   followed by LayerNorm and ReLU (`PointNetEncoderXYZ`), max-pool, `Linear 256 → 64` and
//!   LayerNorm.
//! - XYZRGB (`PointNetEncoderXYZRGB`, the authors' visuomotor-stack default):
//!   `Linear 6 → 64 → 128 → 256 → 512`, LayerNorm and ReLU after all but the last, max-pool,
//!   `Linear 512 → 64` and LayerNorm.
//! - State: `Linear S → 64`, ReLU, `Linear 64 → 64`.
//!
//! PyTorch's default initialisation, as DP3's.

use burn::nn::{LayerNorm, LayerNormConfig, Linear, LinearConfig, Relu};
use burn::prelude::*;
use rand::Rng;
use seeker_model::diffusion_head::{DiffusionHead, DiffusionHeadConfig, Objective};
use seeker_model::scheduler::{DdimScheduler, NoiseSchedule, Prediction, Scheduler};

#[derive(Config, Debug)]
pub struct PointNetConfig {
    /// 3 (XYZ) or 6 (XYZRGB).
    #[config(default = 3)]
    pub in_channels: usize,
    /// DP3's `encoder_output_dim`.
    #[config(default = 64)]
    pub out_dim: usize,
}

/// One per-point layer: Linear, then LayerNorm and ReLU unless it is the colour variant's
/// last.
#[derive(Module, Debug)]
struct PointLayer {
    linear: Linear,
    norm: Option<LayerNorm>,
}

#[derive(Module, Debug)]
pub struct PointNet {
    layers: Vec<PointLayer>,
    projection: Linear,
    final_norm: LayerNorm,
    relu: Relu,
}

impl PointNetConfig {
    /// Errors for a channel count other than 3 or 6.
    pub fn init(&self, device: &Device) -> std::result::Result<PointNet, String> {
        let (widths, last_plain): (&[usize], bool) = match self.in_channels {
            3 => (&[64, 128, 256], false),
            6 => (&[64, 128, 256, 512], true),
            c => {
                return Err(format!(
                    "a point cloud has 3 (XYZ) or 6 (XYZRGB) channels, not {c}"
                ))
            }
        };
        let mut layers = Vec::with_capacity(widths.len());
        let mut fan_in = self.in_channels;
        for (i, &w) in widths.iter().enumerate() {
            let plain = last_plain && i + 1 == widths.len();
            layers.push(PointLayer {
                linear: LinearConfig::new(fan_in, w).init(device),
                norm: (!plain).then(|| LayerNormConfig::new(w).init(device)),
            });
            fan_in = w;
        }
        Ok(PointNet {
            layers,
            projection: LinearConfig::new(fan_in, self.out_dim).init(device),
            final_norm: LayerNormConfig::new(self.out_dim).init(device),
            relu: Relu::new(),
        })
    }
}

impl PointNet {
    /// points `[N, P, C]` → feature `[N, out]`: the per-point MLP, the max over the `P`
    /// points, the projection.
    pub fn forward(&self, points: Tensor<3>) -> Tensor<2> {
        let mut x = points;
        for layer in &self.layers {
            x = layer.linear.forward(x);
            if let Some(norm) = &layer.norm {
                x = self.relu.forward(norm.forward(x));
            }
        }
        let [n, _, c] = x.dims();
        let pooled = x.max_dim(1).reshape([n, c]);
        self.final_norm.forward(self.projection.forward(pooled))
    }
}

#[derive(Config, Debug)]
pub struct Dp3EncoderConfig {
    /// Proprioception per frame.
    pub state_dim: usize,
    #[config(default = 3)]
    pub in_channels: usize,
    /// The point feature (DP3's `encoder_output_dim`).
    #[config(default = 64)]
    pub point_dim: usize,
    /// DP3's `state_mlp_size` (64, 64).
    #[config(default = 64)]
    pub state_hidden: usize,
    #[config(default = 2)]
    pub n_obs: usize,
}

#[derive(Module, Debug)]
pub struct Dp3Encoder {
    points: PointNet,
    state_in: Linear,
    state_out: Linear,
    relu: Relu,
}

impl Dp3EncoderConfig {
    /// Width of the global condition: `n_obs · (point + state)`.
    pub fn cond_dim(&self) -> usize {
        self.n_obs * (self.point_dim + self.state_hidden)
    }

    pub fn init(&self, device: &Device) -> std::result::Result<Dp3Encoder, String> {
        Ok(Dp3Encoder {
            points: PointNetConfig::new()
                .with_in_channels(self.in_channels)
                .with_out_dim(self.point_dim)
                .init(device)?,
            state_in: LinearConfig::new(self.state_dim, self.state_hidden).init(device),
            state_out: LinearConfig::new(self.state_hidden, self.state_hidden).init(device),
            relu: Relu::new(),
        })
    }
}

/// Our parameter paths ← a DP3 policy's state-dict keys (under `obs_encoder.`), for the XYZ
/// encoder; the colour one adds `mlp.9` (its 512 layer, no norm after it).
const DP3_KEYS: [(&str, &str); 11] = [
    ("points.layers.0.linear.", "extractor.mlp.0."),
    ("points.layers.0.norm.", "extractor.mlp.1."),
    ("points.layers.1.linear.", "extractor.mlp.3."),
    ("points.layers.1.norm.", "extractor.mlp.4."),
    ("points.layers.2.linear.", "extractor.mlp.6."),
    ("points.layers.2.norm.", "extractor.mlp.7."),
    ("points.projection.", "extractor.final_projection.0."),
    ("points.final_norm.", "extractor.final_projection.1."),
    ("state_in.", "state_mlp.0."),
    ("state_out.", "state_mlp.2."),
    ("points.layers.3.linear.", "extractor.mlp.9."),
];

impl Dp3Encoder {
    /// Loads a DP3 policy's encoder from a PyTorch state dict (read by burn's pickle reader,
    /// never executed): the tensors under `prefix` (DP3's `obs_encoder.`), renamed to ours,
    /// PyTorch's `[out, in]` linear weights transposed by burn's adapter. A missing tensor or
    /// one of another shape is refused naming it.
    pub fn load_dp3(
        &mut self,
        path: &std::path::Path,
        prefix: &str,
    ) -> seeker_model::error::Result<()> {
        use burn::store::{ModuleSnapshot, PytorchStore};
        use seeker_model::error::SeekerError;
        let escape = |s: &str| s.replace('.', "\\.");
        // Every parameter of ours must come from the file; its other tensors (the U-Net, the
        // optimiser) stay unused.
        let mut store = PytorchStore::from_file(path).allow_partial(false);
        for (ours, theirs) in DP3_KEYS {
            store =
                store.with_key_remapping(format!("^{}{}", escape(prefix), escape(theirs)), ours);
        }
        // Loaded into a copy, so that a refused file leaves the encoder as it was.
        let mut module = self.clone();
        let result = module.load_from(&mut store).map_err(|e| {
            SeekerError::file(path, format!("loading {prefix}*: {e}").replace('\n', " "))
        })?;
        if let Some((k, _)) = result.missing.first() {
            return Err(SeekerError::file(
                path,
                format!("no tensor for our `{k}` under {prefix}"),
            ));
        }
        if let Some(e) = result.errors.first() {
            return Err(SeekerError::file(path, format!("{e:?}").replace('\n', " ")));
        }
        *self = module;
        Ok(())
    }

    /// points `[B, n_obs, P, C]` (normalised), state `[B, n_obs, S]` (normalised) → the global
    /// condition `[B, n_obs · (point + state)]`, each frame's point feature then its state
    /// feature.
    pub fn forward(&self, points: Tensor<4>, state: Tensor<3>) -> Tensor<2> {
        let [b, to, p, c] = points.dims();
        let s = state.dims()[2];
        let pf = self.points.forward(points.reshape([b * to, p, c]));
        let sf = self.state_out.forward(
            self.relu
                .forward(self.state_in.forward(state.reshape([b * to, s]))),
        );
        let x = Tensor::cat(vec![pf, sf], 1);
        let f = x.dims()[1];
        x.reshape([b, to * f])
    }
}

/// DP3 (`config/dp3.yaml`): the encoder above, the conditional U-Net with FiLM, horizon 16,
/// two observation frames, eight executed actions, and the network predicting the clean
/// actions (`prediction_type: sample`), sampled with DDIM in 10 steps.
#[derive(Config, Debug)]
pub struct Dp3PolicyConfig {
    pub encoder: Dp3EncoderConfig,
    pub action_dim: usize,
    #[config(default = 16)]
    pub horizon: usize,
    #[config(default = 8)]
    pub n_action_steps: usize,
    /// DP3's U-Net widths (a GPU's size; a CPU run takes smaller ones).
    #[config(default = "vec![512, 1024, 2048]")]
    pub down_dims: Vec<usize>,
    /// DP3's `diffusion_step_embed_dim`.
    #[config(default = 128)]
    pub step_embed_dim: usize,
    /// DP3's `num_inference_steps`.
    #[config(default = 10)]
    pub inference_steps: usize,
}

#[derive(Module, Debug)]
pub struct Dp3Policy {
    pub encoder: Dp3Encoder,
    pub head: DiffusionHead,
    n_obs: usize,
    n_action_steps: usize,
}

impl Dp3PolicyConfig {
    /// Errors on shapes that cannot work together or a cloud of other than 3 or 6 channels.
    pub fn init(&self, device: &Device) -> std::result::Result<Dp3Policy, String> {
        let head = DiffusionHeadConfig::new(self.action_dim, self.encoder.cond_dim())
            .with_horizon(self.horizon)
            .with_down_dims(self.down_dims.clone())
            .with_step_embed_dim(self.step_embed_dim);
        head.check_chunk(self.encoder.n_obs, self.n_action_steps)?;
        Ok(seeker_model::optim::materialise(Dp3Policy {
            encoder: self.encoder.init(device)?,
            head: head.init(device),
            n_obs: self.encoder.n_obs,
            n_action_steps: self.n_action_steps,
        }))
    }

    /// DP3's sampler: DDIM over DP's 100-step `squaredcos_cap_v2` schedule, x̂₀ clipped,
    /// predicting samples, `inference_steps` reverse steps.
    pub fn scheduler(&self) -> DdimScheduler {
        DdimScheduler::new(
            NoiseSchedule::diffusion_policy().with_prediction(Prediction::Sample),
            self.inference_steps,
        )
    }
}

impl Dp3Policy {
    /// DP3's loss: the U-Net predicts the clean actions from the noised ones. points
    /// `[B, n_obs, P, C]`, state `[B, n_obs, S]`, actions `[B, horizon, A]` (normalised) →
    /// `[1]`. Refuses a scheduler whose schedule predicts ε.
    pub fn compute_loss<R: Rng>(
        &self,
        points: Tensor<4>,
        state: Tensor<3>,
        actions: Tensor<3>,
        scheduler: &dyn Scheduler,
        rng: &mut R,
    ) -> seeker_model::error::Result<Tensor<1>> {
        if scheduler.schedule().prediction != Prediction::Sample {
            return Err(seeker_model::error::SeekerError::Invalid(
                "DP3 predicts samples: its scheduler's schedule must say Prediction::Sample".into(),
            ));
        }
        let cond = self.encoder.forward(points, state);
        Ok(self
            .head
            .compute_loss(Objective::Diffusion, cond, actions, scheduler, 0, rng))
    }

    /// The actions to execute: `[B, n_action_steps, A]` normalised, from the last observation
    /// frame on; the sampler's noise from `rng`.
    pub fn predict_action<R: Rng + ?Sized>(
        &self,
        points: Tensor<4>,
        state: Tensor<3>,
        scheduler: &dyn Scheduler,
        rng: &mut R,
    ) -> Tensor<3> {
        let cond = self.encoder.forward(points, state);
        let chunk = self.head.conditional_sample_seeded(cond, scheduler, rng);
        chunk.narrow(1, self.n_obs - 1, self.n_action_steps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use seeker_model::error::tensor_vec;

    fn cloud(b: usize, to: usize, p: usize, c: usize) -> Vec<f32> {
        (0..b * to * p * c)
            .map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0)
            .collect()
    }

    #[test]
    fn the_encoder_has_dp3s_shapes_and_ignores_the_order_of_the_points() {
        let device = seeker_model::device::inference();
        let cfg = Dp3EncoderConfig::new(9);
        assert_eq!(cfg.cond_dim(), 256, "DP3: (64 + 64) × 2 frames");
        let enc = cfg.init(&device).unwrap();
        let (b, to, p, c) = (2, 2, 16, 3);
        let v = cloud(b, to, p, c);
        let pts = Tensor::<1>::from_floats(v.as_slice(), &device).reshape([b, to, p, c]);
        let state = Tensor::<3>::ones([b, to, 9], &device);
        let out = tensor_vec(enc.forward(pts, state.clone())).unwrap();
        assert_eq!(out.len(), b * 256);
        // The same points in reverse order: the max over points does not see the order.
        let mut rev = Vec::with_capacity(v.len());
        for frame in v.chunks(p * c) {
            for point in frame.chunks(c).rev() {
                rev.extend_from_slice(point);
            }
        }
        let pts = Tensor::<1>::from_floats(rev.as_slice(), &device).reshape([b, to, p, c]);
        let again = tensor_vec(enc.forward(pts, state)).unwrap();
        let diff = out
            .iter()
            .zip(&again)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(diff < 1e-6, "{diff}");
        // The projection ends in LayerNorm: each frame's point feature has mean 0, variance 1.
        let f = &out[..64];
        let mean = f.iter().sum::<f32>() / 64.0;
        let var = f.iter().map(|x| (x - mean).powi(2)).sum::<f32>() / 64.0;
        assert!(
            mean.abs() < 1e-4 && (var - 1.0).abs() < 1e-2,
            "{mean} {var}"
        );
    }

    #[test]
    fn colour_clouds_take_dp3s_rgb_encoder_and_other_widths_are_refused() {
        let device = seeker_model::device::inference();
        let net = PointNetConfig::new()
            .with_in_channels(6)
            .init(&device)
            .unwrap();
        assert_eq!(net.layers.len(), 4);
        assert!(net.layers[3].norm.is_none(), "nothing after the 512 layer");
        assert!(net.layers[..3].iter().all(|l| l.norm.is_some()));
        let x = Tensor::<3>::ones([3, 10, 6], &device);
        assert_eq!(net.forward(x).dims(), [3, 64]);
        let xyz = PointNetConfig::new().init(&device).unwrap();
        assert!(
            xyz.layers.iter().all(|l| l.norm.is_some()),
            "XYZ: LN and ReLU after each"
        );
        let err = PointNetConfig::new()
            .with_in_channels(4)
            .init(&device)
            .err()
            .unwrap();
        assert!(err.contains("3 (XYZ) or 6 (XYZRGB)"), "{err}");
    }

    /// Parity with DP3's encoder in PyTorch (`scripts/fixtures/make_dp3_fixture.py`: seeded
    /// weights in a DP3 policy's key layout, random points and states): to 1e-5.
    #[test]
    fn a_dp3_state_dict_loads_and_encodes_as_pytorch_does() {
        let device = seeker_model::device::inference();
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dp3");
        let io: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("io.json")).unwrap()).unwrap();
        let floats = |k: &str| -> Vec<f32> {
            io[k]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect()
        };
        let (b, p, s) = (2, 32, 9);
        let mut enc = Dp3EncoderConfig::new(s)
            .with_n_obs(1)
            .init(&device)
            .unwrap();
        enc.load_dp3(&dir.join("dp3_encoder.pth"), "obs_encoder.")
            .unwrap();
        let points =
            Tensor::<1>::from_floats(floats("points").as_slice(), &device).reshape([b, 1, p, 3]);
        let state =
            Tensor::<1>::from_floats(floats("state").as_slice(), &device).reshape([b, 1, s]);
        let got = tensor_vec(enc.forward(points, state)).unwrap();
        let want = floats("out");
        assert_eq!(got.len(), want.len());
        let diff = got
            .iter()
            .zip(&want)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f32::max);
        assert!(diff < 1e-5, "max |Δ| {diff}");
        // Under another prefix nothing is found, and the encoder is left as it was.
        let before = tensor_vec(enc.forward(
            Tensor::<4>::ones([1, 1, 4, 3], &device),
            Tensor::<3>::ones([1, 1, s], &device),
        ))
        .unwrap();
        let err = enc
            .load_dp3(&dir.join("dp3_encoder.pth"), "policy.")
            .unwrap_err()
            .to_string();
        assert!(err.contains("dp3_encoder.pth"), "{err}");
        let after = tensor_vec(enc.forward(
            Tensor::<4>::ones([1, 1, 4, 3], &device),
            Tensor::<3>::ones([1, 1, s], &device),
        ))
        .unwrap();
        assert_eq!(before, after);
    }

    /// Where a cube of points sits decides the action chunk: DP3 trained with sample
    /// prediction learns it, and its 10-step DDIM sample lands on the chunk.
    #[test]
    fn dp3_learns_the_chunk_a_cloud_implies() {
        use burn::optim::{AdamWConfig, GradientsParams};
        use rand::SeedableRng;
        let device = Device::flex().autodiff();
        device.seed(3);
        let cfg = Dp3PolicyConfig::new(Dp3EncoderConfig::new(2).with_n_obs(1), 2)
            .with_horizon(8)
            .with_n_action_steps(4)
            .with_down_dims(vec![16, 32]);
        let mut policy = cfg.init(&device).unwrap();
        let scheduler = cfg.scheduler();
        let eps = DdimScheduler::new(NoiseSchedule::diffusion_policy(), 10);
        let mut opt = AdamWConfig::new().init();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let (b, p) = (16, 24);
        // Half the batch has its points at x = -0.5 (action -0.6), half at x = +0.5 (+0.6).
        let batch = |rng: &mut rand_chacha::ChaCha8Rng| {
            let mut pts = Vec::with_capacity(b * p * 3);
            let mut act = Vec::with_capacity(b * 16);
            for i in 0..b {
                let side = if i % 2 == 0 { -0.5 } else { 0.5 };
                for _ in 0..p {
                    pts.extend([
                        side + rng.random_range(-0.1..0.1),
                        rng.random_range(-0.1..0.1),
                        0.0,
                    ]);
                }
                act.extend(std::iter::repeat_n(side * 1.2, 16));
            }
            (
                Tensor::<1>::from_floats(pts.as_slice(), &device).reshape([b, 1, p, 3]),
                Tensor::<1>::from_floats(act.as_slice(), &device).reshape([b, 8, 2]),
            )
        };
        let state = Tensor::<3>::zeros([b, 1, 2], &device);
        let (pts, act) = batch(&mut rng);
        assert!(policy
            .compute_loss(pts, state.clone(), act, &eps, &mut rng)
            .is_err());
        let mut losses = Vec::new();
        for _ in 0..150 {
            let (pts, act) = batch(&mut rng);
            let loss = policy
                .compute_loss(pts, state.clone(), act, &scheduler, &mut rng)
                .unwrap();
            losses.push(loss.clone().into_scalar::<f32>());
            let g = GradientsParams::from_grads(loss.backward(), &policy);
            policy = opt.step(3e-3, policy, g);
        }
        let first = losses[..10].iter().sum::<f32>() / 10.0;
        let last = losses[losses.len() - 10..].iter().sum::<f32>() / 10.0;
        assert!(last < 0.3 * first, "loss {first} -> {last}");
        let (pts, _) = batch(&mut rng);
        let pred = tensor_vec(policy.predict_action(pts, state, &scheduler, &mut rng)).unwrap();
        assert_eq!(pred.len(), b * 4 * 2);
        for (i, chunk) in pred.chunks(8).enumerate() {
            let want = if i % 2 == 0 { -0.6 } else { 0.6 };
            let err = chunk.iter().map(|v| (v - want).abs()).fold(0.0, f32::max);
            assert!(err < 0.25, "sample {i}: {chunk:?} vs {want}");
        }
    }
}
