//! Spatial-softmax keypoint pooling of a frozen token map (robomimic's `SpatialSoftmax`, the
//! pooling of Diffusion Policy's image encoder), the trainable part of each view's encoder.
//!
//! The authors fine-tune a ResNet-18 and average-pool it; no ImageNet ResNet-18 weights exist
//! in the registries, so this stack keeps EfficientNet-Lite0 frozen and learns, per view, a
//! token MLP, `K` keypoint maps and a projection of their expected positions to the feature
//! width.

use burn::nn::{Linear, LinearConfig, Relu};
use burn::prelude::*;
use burn::tensor::activation::softmax;

#[derive(Config, Debug)]
pub struct KeypointPoolConfig {
    /// Token width of the frozen backbone.
    pub token_dim: usize,
    /// Token grid `[h, w]`.
    pub grid: [usize; 2],
    /// Width of the per-token MLP.
    #[config(default = 128)]
    pub hidden: usize,
    /// Keypoints (robomimic: 32).
    #[config(default = 32)]
    pub keypoints: usize,
    /// Output feature width (the authors' per-view 64).
    #[config(default = 64)]
    pub out_dim: usize,
}

#[derive(Module, Debug)]
pub struct KeypointPool {
    token: Linear,
    logits: Linear,
    out: Linear,
    act: Relu,
    grid_h: usize,
    grid_w: usize,
}

/// The cell centres of an `h × w` grid in [-1, 1], (x, y) per cell, row-major: `[h·w · 2]`.
pub fn cell_coords(h: usize, w: usize) -> Vec<f32> {
    let at = |i: usize, n: usize| {
        if n > 1 {
            -1.0 + 2.0 * i as f32 / (n - 1) as f32
        } else {
            0.0
        }
    };
    let mut xy = Vec::with_capacity(h * w * 2);
    for r in 0..h {
        for c in 0..w {
            xy.extend([at(c, w), at(r, h)]);
        }
    }
    xy
}

impl KeypointPoolConfig {
    pub fn init(&self, device: &Device) -> KeypointPool {
        KeypointPool {
            token: LinearConfig::new(self.token_dim, self.hidden).init(device),
            logits: LinearConfig::new(self.hidden, self.keypoints).init(device),
            out: LinearConfig::new(2 * self.keypoints, self.out_dim).init(device),
            act: Relu::new(),
            grid_h: self.grid[0],
            grid_w: self.grid[1],
        }
    }
}

impl KeypointPool {
    /// tokens `[N, Np, D]` → the expected (x, y) of each keypoint's softmax map `[N, K, 2]`.
    pub fn keypoints(&self, tokens: Tensor<3>) -> Tensor<3> {
        let [n, np, _] = tokens.dims();
        let h = self.act.forward(self.token.forward(tokens));
        // [N, Np, K] → softmax over the cells → [N, K, Np]
        let attn = softmax(self.logits.forward(h), 1).swap_dims(1, 2);
        let xy = cell_coords(self.grid_h, self.grid_w);
        let coords = Tensor::<1>::from_floats(xy.as_slice(), &attn.device())
            .reshape([1, np, 2])
            .repeat_dim(0, n);
        attn.matmul(coords)
    }

    /// tokens `[N, Np, D]` → features `[N, out_dim]`.
    pub fn forward(&self, tokens: Tensor<3>) -> Tensor<2> {
        let kp = self.keypoints(tokens);
        let [n, k, _] = kp.dims();
        self.out.forward(kp.reshape([n, 2 * k]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use seeker_model::error::tensor_vec;

    #[test]
    fn keypoints_are_expected_cell_positions() {
        let device = seeker_model::device::inference();
        let pool = KeypointPoolConfig::new(4, [3, 3]).init(&device);
        let coords = cell_coords(3, 3);
        assert_eq!(&coords[4..6], &[1.0, -1.0], "cell 2 is x = 1, y = -1");
        assert_eq!(&coords[16..18], &[1.0, 1.0], "cell 8 is x = 1, y = 1");
        // Identical tokens give a uniform map: every keypoint sits at the centre.
        let kp = tensor_vec(pool.keypoints(Tensor::<3>::ones([2, 9, 4], &device))).unwrap();
        assert_eq!(kp.len(), 2 * 32 * 2);
        assert!(kp.iter().all(|v| v.abs() < 1e-6), "{:?}", &kp[..4]);
        // Any map keeps them inside the grid's span.
        let t = Tensor::<3>::random(
            [2, 9, 4],
            burn::tensor::Distribution::Normal(0.0, 3.0),
            &device,
        );
        let kp = tensor_vec(pool.keypoints(t.clone())).unwrap();
        assert!(kp.iter().all(|v| v.abs() <= 1.0 + 1e-6));
        assert_eq!(pool.forward(t).dims(), [2, 64]);
    }
}
