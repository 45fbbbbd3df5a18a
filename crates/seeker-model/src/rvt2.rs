//! RVT2-Crop's heat-map predictor (the Seeker authors' `PatchActivationHead`, after RVT-2's
//! heat maps): a transformer over the frozen backbone's patch tokens, the task and the
//! gripper, trained to put its mass where the end effector will be at the next heuristic
//! keyframe (PerAct's rule, `seeker_data::keyframe_rule`). Its crop is a fixed-size square
//! on the predicted peak.
//!
//! Tokens: `[task, gripper, robot, patches…]`, each projected to `hidden` (256) with a learned
//! position per slot, through a pre-norm transformer encoder (depth 4, 8 heads, GELU,
//! feed-forward 4·hidden, dropout 0.1). The logit of each patch is `Linear(GELU(LayerNorm(·)))`
//! of its output token. The loss is the cross-entropy of the patch softmax with a Gaussian of
//! σ = 0.75 patches on the target cell, normalised to sum to one.
//!
//! Departures from the authors, for the data this project has: the task is one token, the
//! all-MiniLM-L6-v2 sentence embedding (they feed CLIP's 77 token states); the robot token is
//! one learned vector (one embodiment, where theirs is a linear map of a robot one-hot).

use burn::module::Param;
use burn::nn::transformer::{
    TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput,
};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{gelu, log_softmax};

/// Context tokens before the patches: task, gripper, robot.
const CONTEXT_TOKENS: usize = 3;

#[derive(Config, Debug)]
pub struct Rvt2Config {
    /// Width of the frozen tokens.
    pub token_dim: usize,
    /// Patches per frame (`rows · cols`).
    pub patches: usize,
    /// Width of the task embedding.
    pub task_dim: usize,
    #[config(default = 256)]
    pub hidden: usize,
    #[config(default = 4)]
    pub depth: usize,
    #[config(default = 8)]
    pub heads: usize,
    #[config(default = 0.1)]
    pub dropout: f64,
}

#[derive(Module, Debug)]
pub struct Rvt2Heatmap {
    patch_proj: Linear,
    /// `[1, Np, hidden]`
    patch_pos: Param<Tensor<3>>,
    task_proj: Linear,
    gripper_token: Linear,
    /// `[1, 1, hidden]`
    robot_token: Param<Tensor<3>>,
    /// `[1, 3, hidden]`
    context_pos: Param<Tensor<3>>,
    transformer: TransformerEncoder,
    head_norm: LayerNorm,
    head: Linear,
}

impl Rvt2Config {
    pub fn validate(&self) -> Result<(), String> {
        if self.token_dim == 0 || self.patches == 0 || self.task_dim == 0 || self.depth == 0 {
            return Err("rvt2: token_dim, patches, task_dim and depth must be positive".into());
        }
        if self.heads == 0 || !self.hidden.is_multiple_of(self.heads) {
            return Err(format!(
                "rvt2: hidden {} must be a multiple of heads {}",
                self.hidden, self.heads
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("rvt2: dropout {} must be in [0, 1)", self.dropout));
        }
        Ok(())
    }

    pub fn init(&self, device: &Device) -> Rvt2Heatmap {
        let h = self.hidden;
        let pos = Initializer::Normal {
            mean: 0.0,
            std: 0.02,
        };
        Rvt2Heatmap {
            patch_proj: LinearConfig::new(self.token_dim, h).init(device),
            patch_pos: pos.init([1, self.patches, h], device),
            task_proj: LinearConfig::new(self.task_dim, h).init(device),
            gripper_token: LinearConfig::new(1, h).init(device),
            robot_token: pos.init([1, 1, h], device),
            context_pos: pos.init([1, CONTEXT_TOKENS, h], device),
            transformer: TransformerEncoderConfig::new(h, 4 * h, self.heads, self.depth)
                .with_dropout(self.dropout)
                .with_norm_first(true)
                .init(device),
            head_norm: LayerNormConfig::new(h).init(device),
            head: LinearConfig::new(h, 1).init(device),
        }
    }
}

impl Rvt2Heatmap {
    /// tokens `[B, Np, D]`, gripper `[B, 1]` (standardised opening), task `[B, E]`
    /// → patch logits `[B, Np]`.
    pub fn forward(&self, tokens: Tensor<3>, gripper: Tensor<2>, task: Tensor<2>) -> Tensor<2> {
        let [b, np, _] = tokens.dims();
        let patches = self.patch_proj.forward(tokens) + self.patch_pos.val();
        let task = self.task_proj.forward(task).unsqueeze_dim::<3>(1);
        let grip = self.gripper_token.forward(gripper).unsqueeze_dim::<3>(1);
        let h = task.dims()[2];
        let robot = self.robot_token.val().expand([b, 1, h]);
        let context = Tensor::cat(vec![task, grip, robot], 1) + self.context_pos.val();
        let x = Tensor::cat(vec![context, patches], 1);
        let x = self.transformer.forward(TransformerEncoderInput::new(x));
        let out = x.slice([0..b, CONTEXT_TOKENS..CONTEXT_TOKENS + np, 0..h]);
        self.head
            .forward(gelu(self.head_norm.forward(out)))
            .reshape([b, np])
    }
}

/// Soft targets `[B · Np]`: per sample a Gaussian of `sigma` cells on its target cell
/// (row-major index into `grid = [rows, cols]`), normalised to sum to one.
pub fn soft_targets(cells: &[usize], grid: [usize; 2], sigma: f32) -> Vec<f32> {
    let [rows, cols] = grid;
    let mut out = Vec::with_capacity(cells.len() * rows * cols);
    for &c in cells {
        let (ty, tx) = ((c / cols) as f32, (c % cols) as f32);
        let start = out.len();
        for r in 0..rows {
            for q in 0..cols {
                let d2 = (r as f32 - ty).powi(2) + (q as f32 - tx).powi(2);
                out.push(if sigma > 0.0 {
                    (-0.5 * d2 / (sigma * sigma)).exp()
                } else if d2 == 0.0 {
                    1.0
                } else {
                    0.0
                });
            }
        }
        let sum: f32 = out[start..].iter().sum::<f32>().max(1e-12);
        out[start..].iter_mut().for_each(|v| *v /= sum);
    }
    out
}

/// logits `[B, Np]`, targets `[B, Np]` (rows summing to one) → the mean cross-entropy
/// `−Σ target · log softmax(logits)`, `[1]`.
pub fn heatmap_loss(logits: Tensor<2>, targets: Tensor<2>) -> Tensor<1> {
    (targets * log_softmax(logits, 1)).sum_dim(1).mean().neg()
}

/// The cell of pixel `(u, v)` of the backbone input on a grid of `stride_px` cells starting at
/// `offset_px`, clamped into the grid (the authors clamp a target that falls outside).
pub fn cell_of(u: f32, v: f32, grid: [usize; 2], stride_px: f32, offset_px: f32) -> usize {
    let idx =
        |p: f32, n: usize| (((p - offset_px) / stride_px).floor().max(0.0) as usize).min(n - 1);
    idx(v, grid[0]) * grid[1] + idx(u, grid[1])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::tensor_vec;

    #[test]
    fn targets_peak_on_the_cell_and_sum_to_one() {
        let t = soft_targets(&[5, 0], [3, 4], 0.75);
        assert_eq!(t.len(), 24);
        for row in t.chunks(12) {
            assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
        let first = &t[..12];
        let argmax = (0..12)
            .max_by(|&a, &b| first[a].total_cmp(&first[b]))
            .unwrap();
        assert_eq!(argmax, 5);
        // Neighbours at distance 1 carry exp(−1/(2·0.5625)) of the peak.
        assert!((first[4] / first[5] - (-0.5f32 / 0.5625).exp()).abs() < 1e-5);
        assert_eq!(soft_targets(&[2], [1, 3], 0.0), vec![0.0, 0.0, 1.0]);
    }

    #[test]
    fn cells_clamp_into_the_grid() {
        // EfficientNet-Lite0's grid: 14 × 14, stride 16, offset 7.5.
        assert_eq!(cell_of(7.5, 7.5, [14, 14], 16.0, 7.5), 0);
        assert_eq!(cell_of(24.0, 7.5, [14, 14], 16.0, 7.5), 1);
        assert_eq!(cell_of(0.0, 300.0, [14, 14], 16.0, 7.5), 13 * 14);
        assert_eq!(cell_of(223.0, 40.0, [14, 14], 16.0, 7.5), 2 * 14 + 13);
    }

    #[test]
    fn the_loss_is_the_cross_entropy_and_falls_when_trained() {
        let _rng = crate::device::rng_lock();
        let device = crate::device::training();
        device.seed(3);
        let cfg = Rvt2Config::new(8, 6, 4)
            .with_hidden(16)
            .with_heads(2)
            .with_depth(1)
            .with_dropout(0.0);
        cfg.validate().unwrap();
        let mut model = cfg.init(&device);
        let tokens = Tensor::<3>::random(
            [2, 6, 8],
            burn::tensor::Distribution::Normal(0.0, 1.0),
            &device,
        );
        let grip = Tensor::<2>::from_floats([[0.5], [-0.5]], &device);
        let task = Tensor::<2>::ones([2, 4], &device);
        let logits = model.forward(tokens.clone(), grip.clone(), task.clone());
        assert_eq!(logits.dims(), [2, 6]);
        // By hand: −Σ t log softmax(l).
        let l = tensor_vec(logits.clone()).unwrap();
        let t = soft_targets(&[1, 4], [2, 3], 0.75);
        let mut expect = 0.0f32;
        for b in 0..2 {
            let row = &l[b * 6..b * 6 + 6];
            let m = row.iter().copied().fold(f32::MIN, f32::max);
            let lse = m + row.iter().map(|x| (x - m).exp()).sum::<f32>().ln();
            expect -= (0..6).map(|i| t[b * 6 + i] * (row[i] - lse)).sum::<f32>();
        }
        expect /= 2.0;
        let targets = Tensor::<1>::from_floats(t.as_slice(), &device).reshape([2, 6]);
        let loss = heatmap_loss(logits, targets.clone()).into_scalar::<f32>();
        assert!((loss - expect).abs() < 1e-5, "{loss} vs {expect}");
        // AdamW steps on the two samples lower it.
        let mut optim = crate::optim::adamw(&crate::optim::OptimConfig::default());
        let first = loss;
        let mut last = loss;
        for _ in 0..60 {
            let loss = heatmap_loss(
                model.forward(tokens.clone(), grip.clone(), task.clone()),
                targets.clone(),
            );
            last = loss.clone().into_scalar::<f32>();
            let mut grads = loss.backward();
            model = crate::optim::apply(&mut optim, 1e-2, model, &mut grads);
        }
        // The floor is the targets' own entropy; training closes most of the gap to it.
        let entropy = -t
            .iter()
            .filter(|&&p| p > 0.0)
            .map(|p| p * p.ln())
            .sum::<f32>()
            / 2.0;
        assert!(
            last - entropy < 0.5 * (first - entropy),
            "{first} → {last} (floor {entropy})"
        );
    }
}
