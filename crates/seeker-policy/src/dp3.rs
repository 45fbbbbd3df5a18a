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
}
