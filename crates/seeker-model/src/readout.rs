//! The Seeker readout (paper §3, SPEC §3): a task- and state-conditioned query that
//! attends twice over frozen patch tokens with query-dependent head gating.
//!
//! ```text
//! K = φk(x) + P,  V = φv(x) + P              x: [B, Np, D_in] → [B, Np, D]   (P: fixed 2-D sin-cos)
//! Q⁰ = FiLM(Z, s) = (1 + γ(s)) ⊙ Z + β(s)    Z = φz(task): [B, D], s: [B, S]
//! repeat T = 2 times:
//!   Q* = φq(Q);  A_h = softmax(Q*_h K_hᵀ / √d_h),  C_h = A_h V_h        h = 1..H
//!   ω = softmax_h(⟨C_h, φg(mean_h Q*_h)⟩)
//!   C̃ = φo(Σ ω_h C_h),  Ã = Σ ω_h A_h
//!   Q ← FiLM(Q, C̃) = (1 + γ(C̃)) ⊙ Q + β(C̃)
//! ```
//! Outputs after step T: context `C̃ [B, D]`, fused map `Ã [B, Np]`, per-head maps
//! `A [B, H, Np]` and head weights `ω [B, H]`. The FiLM generators start at zero, so the
//! first query is the task embedding itself. The position embedding is fixed, not learned:
//! CNN tokens carry little absolute position, and a learned one would be one more thing
//! for the action loss to move.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::softmax;

use crate::unet::mish;

/// Readout shape; the defaults are the paper's (D = 384, H = 6, T = 2).
#[derive(Config, Debug)]
pub struct ReadoutConfig {
    /// Width of the backbone tokens (384 for ViT-S, 112 for EfficientNet-Lite0).
    pub token_dim: usize,
    /// Token grid rows and columns (14 × 14 at 224 for stride 16).
    pub grid_h: usize,
    pub grid_w: usize,
    /// Proprioception width S (eef translation 3 + gripper 2 by default).
    pub state_dim: usize,
    /// Width of the task-text embedding (384 for all-MiniLM-L6-v2).
    pub task_dim: usize,
    /// Model width D.
    #[config(default = 384)]
    pub dim: usize,
    /// Attention heads H (the extraction drops the 2 lowest, so H ≥ 4).
    #[config(default = 6)]
    pub heads: usize,
    /// Query refinement steps T.
    #[config(default = 2)]
    pub steps: usize,
    /// Hidden width of the FiLM generators.
    #[config(default = 256)]
    pub film_hidden: usize,
    /// Add the fixed 2-D sin-cos position embedding to K and V.
    #[config(default = true)]
    pub position_embedding: bool,
}

/// A two-layer MLP producing `(γ, β)`; its last layer starts at zero.
#[derive(Module, Debug)]
pub struct FilmGenerator {
    hidden: Linear,
    out: Linear,
}

impl FilmGenerator {
    fn new(input: usize, hidden: usize, dim: usize, device: &Device) -> Self {
        let out = LinearConfig::new(hidden, 2 * dim).init(device);
        let out = Linear {
            weight: out.weight.map(|w| w.zeros_like()),
            bias: out.bias.map(|b| b.map(|t| t.zeros_like())),
        };
        FilmGenerator {
            hidden: LinearConfig::new(input, hidden).init(device),
            out,
        }
    }

    /// cond `[B, I]`, x `[B, D]` → `(1 + γ) ⊙ x + β`.
    fn apply(&self, cond: Tensor<2>, x: Tensor<2>) -> Tensor<2> {
        let d = x.dims()[1];
        let gb = self.out.forward(mish(self.hidden.forward(cond)));
        let gamma = gb.clone().narrow(1, 0, d);
        let beta = gb.narrow(1, d, d);
        (gamma + 1.0) * x + beta
    }
}

/// One Seeker readout.
#[derive(Module, Debug)]
pub struct Readout {
    key: Linear,
    value: Linear,
    task: Linear,
    query: Linear,
    gate: Linear,
    out: Linear,
    film_state: FilmGenerator,
    film_context: FilmGenerator,
    heads: usize,
    steps: usize,
    grid_h: usize,
    grid_w: usize,
    position_embedding: bool,
}

/// Everything the readout produces for a batch.
#[derive(Debug, Clone)]
pub struct ReadoutOutput {
    /// `[B, D]`
    pub context: Tensor<2>,
    /// `[B, Np]`, sums to 1 per row.
    pub fused: Tensor<2>,
    /// `[B, H, Np]`
    pub head_maps: Tensor<3>,
    /// `[B, H]`, sums to 1 per row.
    pub head_weights: Tensor<2>,
}

impl ReadoutConfig {
    pub fn init(&self, device: &Device) -> Readout {
        assert!(
            self.dim.is_multiple_of(self.heads),
            "dim must be a multiple of heads"
        );
        let dh = self.dim / self.heads;
        Readout {
            key: LinearConfig::new(self.token_dim, self.dim).init(device),
            value: LinearConfig::new(self.token_dim, self.dim).init(device),
            task: LinearConfig::new(self.task_dim, self.dim).init(device),
            query: LinearConfig::new(self.dim, self.dim).init(device),
            gate: LinearConfig::new(dh, dh).init(device),
            out: LinearConfig::new(dh, self.dim).init(device),
            film_state: FilmGenerator::new(self.state_dim, self.film_hidden, self.dim, device),
            film_context: FilmGenerator::new(self.dim, self.film_hidden, self.dim, device),
            heads: self.heads,
            steps: self.steps,
            grid_h: self.grid_h,
            grid_w: self.grid_w,
            position_embedding: self.position_embedding,
        }
    }
}

/// Fixed 2-D sin-cos position embedding `[h·w, d]`: half the channels encode the row,
/// half the column, at geometric frequencies (as in MAE).
pub fn position_embedding_2d(h: usize, w: usize, d: usize) -> Vec<f32> {
    let quarter = d / 4;
    let mut out = vec![0.0f32; h * w * d];
    for r in 0..h {
        for c in 0..w {
            let row = &mut out[(r * w + c) * d..(r * w + c + 1) * d];
            for i in 0..quarter {
                let omega = 1.0 / 10000f32.powf(i as f32 / quarter.max(1) as f32);
                row[i] = (r as f32 * omega).sin();
                row[quarter + i] = (r as f32 * omega).cos();
                row[2 * quarter + i] = (c as f32 * omega).sin();
                row[3 * quarter + i] = (c as f32 * omega).cos();
            }
        }
    }
    out
}

impl Readout {
    pub fn heads(&self) -> usize {
        self.heads
    }

    /// Project tokens to keys and values. tokens `[B, Np, D_in]` → (K, V) `[B, Np, D]`.
    pub fn keys_values(&self, tokens: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let [_, np, _] = tokens.dims();
        let mut k = self.key.forward(tokens.clone());
        let mut v = self.value.forward(tokens);
        if self.position_embedding && np == self.grid_h * self.grid_w {
            let d = k.dims()[2];
            let pos = Tensor::<1>::from_floats(
                position_embedding_2d(self.grid_h, self.grid_w, d).as_slice(),
                &k.device(),
            )
            .reshape([1, np, d]);
            k = k + pos.clone();
            v = v + pos;
        }
        (k, v)
    }

    /// tokens `[B, Np, D_in]`, task `[B, task_dim]`, state `[B, S]`, key_mask
    /// (optional `[B, Np]`, 1 keep / 0 drop, for the fine branch) → [`ReadoutOutput`].
    pub fn forward(
        &self,
        tokens: Tensor<3>,
        task: Tensor<2>,
        state: Tensor<2>,
        key_mask: Option<Tensor<2>>,
    ) -> ReadoutOutput {
        let [b, np, _] = tokens.dims();
        let (k, v) = self.keys_values(tokens);
        let d = k.dims()[2];
        let (h, dh) = (self.heads, d / self.heads);
        // [B, H, Np, dh]
        let kh = k.reshape([b, np, h, dh]).swap_dims(1, 2);
        let vh = v.reshape([b, np, h, dh]).swap_dims(1, 2);
        let bias = key_mask.map(|m| ((m - 1.0) * 1e9).reshape([b, 1, 1, np]));
        let z = self.task.forward(task);
        let mut q = self.film_state.apply(state, z);
        let scale = 1.0 / (dh as f64).sqrt();
        let mut last = None;
        for _ in 0..self.steps {
            let qs = self.query.forward(q.clone()).reshape([b, h, 1, dh]);
            let mut scores = qs.clone().matmul(kh.clone().swap_dims(2, 3)) * scale; // [B, H, 1, Np]
            if let Some(bias) = &bias {
                scores = scores + bias.clone();
            }
            let attn = softmax(scores, 3);
            let ctx = attn.clone().matmul(vh.clone()).reshape([b, h, dh]); // [B, H, dh]
            let qbar = qs.reshape([b, h, dh]).mean_dim(1).reshape([b, dh]);
            let g = self.gate.forward(qbar).reshape([b, 1, dh]);
            let weights = softmax((ctx.clone() * g).sum_dim(2).reshape([b, h]), 1); // [B, H]
            let fused_ctx = (ctx * weights.clone().reshape([b, h, 1]))
                .sum_dim(1)
                .reshape([b, dh]);
            let context = self.out.forward(fused_ctx);
            let maps = attn.reshape([b, h, np]);
            let fused = (maps.clone() * weights.clone().reshape([b, h, 1]))
                .sum_dim(1)
                .reshape([b, np]);
            q = self.film_context.apply(context.clone(), q);
            last = Some(ReadoutOutput {
                context,
                fused,
                head_maps: maps,
                head_weights: weights,
            });
        }
        last.expect("steps ≥ 1")
    }
}
