//! The noise-prediction network of the diffusion action head: Diffusion Policy's
//! conditional 1-D temporal U-Net (Chi et al. 2023, `ConditionalUnet1D`).
//!
//! ```text
//! actions [B, T, A] (kept channels last: [B, T, C] throughout)
//! cond = [SinEmb(k) → Linear → Mish → Linear ; global_cond]          (FiLM input of every block)
//! down: for each width w_i: Res(w_{i−1} → w_i), Res(w_i → w_i), Downsample (not the last)
//! mid:  Res(w_L → w_L) × 2
//! up:   for each width, reversed: Res(concat skip → w_{i−1}), Res, Upsample
//! out:  Conv1dBlock(w_0 → w_0), Conv1d(w_0 → A, 1)                   → ε̂ [B, T, A]
//! Res(x, c): h = Block(x); h = (scale(c)) ⊙ h + bias(c); h = Block(h); h + 1×1(x)
//! Block = Conv1d(k = 5, same padding) → GroupNorm(8) → Mish
//! ```
//! Activations are kept channels last, `[B, T, C]`; the convolutions run as one GEMM over
//! batch × time (`nn/conv1d.rs`).

use burn::nn::conv::{Conv1d, Conv1dConfig, ConvTranspose1d, ConvTranspose1dConfig};
use burn::nn::{GroupNorm, GroupNormConfig, Linear, LinearConfig, PaddingConfig1d};
use burn::prelude::*;

use crate::nn::{conv1d, conv_transpose1d, group_norm, mish};

/// U-Net shape; the defaults are Diffusion Policy's.
#[derive(Config, Debug)]
pub struct UnetConfig {
    /// Action dimension A.
    pub action_dim: usize,
    /// Width of the global condition (Seeker: context + proprioception + projected task).
    pub cond_dim: usize,
    #[config(default = "vec![256, 512, 1024]")]
    pub down_dims: Vec<usize>,
    #[config(default = 256)]
    pub step_embed_dim: usize,
    #[config(default = 5)]
    pub kernel_size: usize,
    #[config(default = 8)]
    pub groups: usize,
}

#[derive(Module, Debug)]
pub struct ConvBlock {
    conv: Conv1d,
    norm: GroupNorm,
}

impl ConvBlock {
    fn new(cin: usize, cout: usize, k: usize, groups: usize, device: &Device) -> Self {
        ConvBlock {
            conv: Conv1dConfig::new(cin, cout, k)
                .with_padding(PaddingConfig1d::Explicit(k / 2, k / 2))
                .init(device),
            norm: GroupNormConfig::new(groups, cout).init(device),
        }
    }
    /// `[B, T, C_in]` → `[B, T, C_out]`
    fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        mish(group_norm(&self.norm, conv1d(&self.conv, x)))
    }
}

#[derive(Module, Debug)]
pub struct ResBlock {
    block1: ConvBlock,
    block2: ConvBlock,
    cond: Linear,
    residual: Option<Conv1d>,
    channels: usize,
}

impl ResBlock {
    fn new(cin: usize, cout: usize, cond_dim: usize, cfg: &UnetConfig, device: &Device) -> Self {
        ResBlock {
            block1: ConvBlock::new(cin, cout, cfg.kernel_size, cfg.groups, device),
            block2: ConvBlock::new(cout, cout, cfg.kernel_size, cfg.groups, device),
            cond: LinearConfig::new(cond_dim, 2 * cout).init(device),
            residual: (cin != cout).then(|| Conv1dConfig::new(cin, cout, 1).init(device)),
            channels: cout,
        }
    }
    /// x `[B, T, C_in]`, cond `[B, cond_dim]` → `[B, T, C_out]`
    fn forward(&self, x: Tensor<3>, cond: Tensor<2>) -> Tensor<3> {
        let [b, _, _] = x.dims();
        let c = self.channels;
        let h = self.block1.forward(x.clone());
        let sb = self.cond.forward(mish(cond));
        let scale = sb.clone().narrow(1, 0, c).reshape([b, 1, c]);
        let bias = sb.narrow(1, c, c).reshape([b, 1, c]);
        let h = self.block2.forward(scale * h + bias);
        let skip = match &self.residual {
            Some(conv) => conv1d(conv, x),
            None => x,
        };
        h + skip
    }
}

#[derive(Module, Debug)]
pub struct DownStage {
    res1: ResBlock,
    res2: ResBlock,
    down: Option<Conv1d>,
}

#[derive(Module, Debug)]
pub struct UpStage {
    res1: ResBlock,
    res2: ResBlock,
    up: Option<ConvTranspose1d>,
}

/// DP's conditional 1-D U-Net.
#[derive(Module, Debug)]
pub struct ConditionalUnet1d {
    step_hidden: Linear,
    step_out: Linear,
    down: Vec<DownStage>,
    mid: Vec<ResBlock>,
    up: Vec<UpStage>,
    final_block: ConvBlock,
    final_conv: Conv1d,
    step_embed_dim: usize,
}

/// DP's `SinusoidalPosEmb`: timesteps `[B]` → `[B, dim]` = `[sin(k·f), cos(k·f)]`,
/// `f_i = exp(−i · ln 10⁴ / (dim/2 − 1))`.
pub fn sinusoidal_embedding(timesteps: &[f32], dim: usize, device: &Device) -> Tensor<2> {
    let half = dim / 2;
    let scale = (10000f32).ln() / (half as f32 - 1.0).max(1.0);
    let mut out = Vec::with_capacity(timesteps.len() * dim);
    for &t in timesteps {
        let freqs: Vec<f32> = (0..half).map(|i| t * (-(i as f32) * scale).exp()).collect();
        out.extend(freqs.iter().map(|a| a.sin()));
        out.extend(freqs.iter().map(|a| a.cos()));
    }
    Tensor::<1>::from_floats(out.as_slice(), device).reshape([timesteps.len(), 2 * half])
}

impl UnetConfig {
    pub fn init(&self, device: &Device) -> ConditionalUnet1d {
        let dsed = self.step_embed_dim;
        let cond_dim = dsed + self.cond_dim;
        let mut dims = vec![self.action_dim];
        dims.extend_from_slice(&self.down_dims);
        let stages = self.down_dims.len();
        let down = (0..stages)
            .map(|i| DownStage {
                res1: ResBlock::new(dims[i], dims[i + 1], cond_dim, self, device),
                res2: ResBlock::new(dims[i + 1], dims[i + 1], cond_dim, self, device),
                down: (i + 1 < stages).then(|| {
                    Conv1dConfig::new(dims[i + 1], dims[i + 1], 3)
                        .with_stride(2)
                        .with_padding(PaddingConfig1d::Explicit(1, 1))
                        .init(device)
                }),
            })
            .collect();
        let mid_dim = *dims.last().unwrap_or(&self.action_dim);
        let mid = (0..2)
            .map(|_| ResBlock::new(mid_dim, mid_dim, cond_dim, self, device))
            .collect();
        // up stages pair (dims[i], dims[i+1]) for i = stages-1 … 1, as DP's reversed(in_out[1:])
        let up = (1..stages)
            .rev()
            .map(|i| UpStage {
                res1: ResBlock::new(dims[i + 1] * 2, dims[i], cond_dim, self, device),
                res2: ResBlock::new(dims[i], dims[i], cond_dim, self, device),
                up: Some(
                    ConvTranspose1dConfig::new([dims[i], dims[i]], 4)
                        .with_stride(2)
                        .with_padding(1)
                        .init(device),
                ),
            })
            .collect();
        let start = dims[1];
        ConditionalUnet1d {
            step_hidden: LinearConfig::new(dsed, dsed * 4).init(device),
            step_out: LinearConfig::new(dsed * 4, dsed).init(device),
            down,
            mid,
            up,
            final_block: ConvBlock::new(start, start, self.kernel_size, self.groups, device),
            final_conv: Conv1dConfig::new(start, self.action_dim, 1).init(device),
            step_embed_dim: dsed,
        }
    }
}

impl ConditionalUnet1d {
    /// sample `[B, T, A]` (T divisible by 2^(stages−1)), timesteps `[B]`, cond `[B, cond_dim]`
    /// → predicted noise `[B, T, A]`.
    pub fn forward(&self, sample: Tensor<3>, timesteps: &[f32], cond: Tensor<2>) -> Tensor<3> {
        let device = sample.device();
        let temb = sinusoidal_embedding(timesteps, self.step_embed_dim, &device);
        let temb = self.step_out.forward(mish(self.step_hidden.forward(temb)));
        let g = Tensor::cat(vec![temb, cond], 1);
        // Channels last throughout: [B, T, C].
        let mut x = sample;
        let mut skips = Vec::with_capacity(self.down.len());
        for stage in &self.down {
            x = stage.res1.forward(x, g.clone());
            x = stage.res2.forward(x, g.clone());
            skips.push(x.clone());
            if let Some(down) = &stage.down {
                x = conv1d(down, x);
            }
        }
        for res in &self.mid {
            x = res.forward(x, g.clone());
        }
        // DP pops the deepest skip first; the deepest one pairs with the mid output.
        for stage in &self.up {
            let skip = skips.pop().expect("one skip per down stage");
            x = Tensor::cat(vec![x, skip], 2);
            x = stage.res1.forward(x, g.clone());
            x = stage.res2.forward(x, g.clone());
            if let Some(up) = &stage.up {
                x = conv_transpose1d(up, x);
            }
        }
        conv1d(&self.final_conv, self.final_block.forward(x))
    }
}
