//! The Seeker readout (paper §3): a task- and state-conditioned query that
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
//! `A [B, H, Np]` and head weights `ω [B, H]`.
//!
//! The authors' code (github zheyu-zhuang/seeker, `seeker/model/seeker_model.py`) departs from
//! this text in four places, each one config key here so that it can be measured alone:
//! - `attention = entmax`: α-entmax (α = 1.3) over the unscaled `Q*_h K_hᵀ` ([`crate::nn::entmax`]);
//! - `gating = cosine`: `ω = softmax_h(⟨normalize(C_h), normalize(φg(mean_h Q*_h))⟩)`;
//! - `context = head`: `C̃ = Σ_h ω_h C_h` in D/H dimensions, without φo;
//! - `composer = authors`: `Z = MLP_GELU,2×(task)`; `FiLM(Z, s)` with `tanh`-bounded (γ, β) from
//!   a GELU MLP of 2·D hidden; `Q* = φq(LayerNorm(Q))`; the query update from
//!   `LayerNorm(C̃)` through a GELU MLP of 4·D/H hidden with `tanh`; every linear layer drawn
//!   from N(0, 0.02²) with zero bias.
//!
//! The last round never updates the query (its update would not reach any output). `forward` computes this without forming K
//! and V (see there); `forward_direct` is the line-by-line form above. The FiLM generators
//! start at zero, so the first query is the task embedding itself. With a box bottleneck
//! set (training option `model.box_bottleneck`, off in the paper), the last round's context
//! is pooled only from the tokens inside the ROI box that round's maps give, with the full
//! maps' gradient. The position embedding is fixed, not learned: CNN tokens carry little
//! absolute position, and a learned one would be one more thing for the action loss to move.
//! With `token_norm` set, x is LayerNormed per token (no affine) before φk and φv: the scale
//! of the authors' DINOv3 tokens, given to CNN tokens that lack it.

use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::prelude::*;
use burn::tensor::activation::{gelu, softmax};
use serde::{Deserialize, Serialize};

use crate::error::{self, SeekerError};
pub use crate::nn::entmax::AttentionKind;
use crate::nn::{entmax::entmax, mish};
use crate::roi::RoiConfig;
use crate::roi_device::CellBoxes;

/// How the head weights ω are scored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GatingKind {
    /// `⟨C_h, φg(mean_h Q*_h)⟩` (the paper's text).
    Dot,
    /// The cosine of the same two vectors (the authors' code).
    Cosine,
}

/// Width of the context `C̃`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ContextKind {
    /// `φo(Σ_h ω_h C_h)` in D dimensions (the paper's text).
    Model,
    /// `Σ_h ω_h C_h` in D/H dimensions (the authors' code).
    Head,
}

/// How the query is composed and updated.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ComposerKind {
    /// One linear map of the task, Mish FiLM generators whose last layer starts at zero.
    Paper,
    /// The authors' query composer and refiner FiLM (module docs).
    Authors,
}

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
    /// LayerNorm every token over its channels, without affine, before φk and φv: the scale
    /// the authors' ViT tokens have (they read DINOv3's `x_norm_patchtokens`), for tokens
    /// that lack it (EfficientNet-Lite0's last map, ‖x‖ ≈ 60).
    #[config(default = false)]
    pub token_norm: bool,
    #[config(default = "AttentionKind::Softmax")]
    pub attention: AttentionKind,
    /// α of `attention = entmax`, in (1, 2].
    #[config(default = 1.3)]
    pub entmax_alpha: f32,
    #[config(default = "GatingKind::Dot")]
    pub gating: GatingKind,
    #[config(default = "ContextKind::Model")]
    pub context: ContextKind,
    #[config(default = "ComposerKind::Paper")]
    pub composer: ComposerKind,
}

/// `p` set to zero, still a trained parameter. (`Param::map` with a fresh tensor alone
/// leaves the parameter detached: it would stay at zero for the whole run, as the FiLM
/// generators' last layers did until the crash-safety harness caught a resumed run training
/// them; docs/decisions.md.)
fn zeroed<const D: usize>(p: burn::module::Param<Tensor<D>>) -> burn::module::Param<Tensor<D>> {
    p.map(|t| t.zeros_like()).set_require_grad(true)
}

/// A linear layer drawn as the authors draw theirs: N(0, 0.02²) weights, zero bias.
fn linear_authors(input: usize, output: usize, device: &Device) -> Linear {
    let l = LinearConfig::new(input, output)
        .with_initializer(Initializer::Normal {
            mean: 0.0,
            std: 0.02,
        })
        .init(device);
    Linear {
        weight: l.weight,
        bias: l.bias.map(zeroed),
    }
}

/// A linear layer of the given composer's initialisation.
fn linear(input: usize, output: usize, composer: ComposerKind, device: &Device) -> Linear {
    match composer {
        ComposerKind::Paper => LinearConfig::new(input, output).init(device),
        ComposerKind::Authors => linear_authors(input, output, device),
    }
}

/// A two-layer MLP producing `(γ, β)`: Mish with its last layer at zero (the paper's
/// composer), or GELU then `tanh` (the authors').
#[derive(Module, Debug)]
pub struct FilmGenerator {
    hidden: Linear,
    out: Linear,
    #[module(skip)]
    composer: ComposerKind,
}

impl FilmGenerator {
    fn new(
        input: usize,
        hidden: usize,
        dim: usize,
        composer: ComposerKind,
        device: &Device,
    ) -> Self {
        let out = match composer {
            ComposerKind::Paper => {
                let out = LinearConfig::new(hidden, 2 * dim).init(device);
                Linear {
                    weight: zeroed(out.weight),
                    bias: out.bias.map(zeroed),
                }
            }
            ComposerKind::Authors => linear_authors(hidden, 2 * dim, device),
        };
        FilmGenerator {
            hidden: linear(input, hidden, composer, device),
            out,
            composer,
        }
    }

    /// cond `[B, I]`, x `[B, D]` → `(1 + γ) ⊙ x + β`.
    fn apply(&self, cond: Tensor<2>, x: Tensor<2>) -> Tensor<2> {
        let d = x.dims()[1];
        let gb = match self.composer {
            ComposerKind::Paper => self.out.forward(mish(self.hidden.forward(cond))),
            ComposerKind::Authors => self.out.forward(gelu(self.hidden.forward(cond))).tanh(),
        };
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
    /// The authors' composer: the task MLP's first layer (task_dim → 2·D), before `task`.
    task_hidden: Option<Linear>,
    task: Linear,
    /// The authors' LayerNorm before φq.
    norm_query: Option<LayerNorm>,
    query: Linear,
    gate: Linear,
    /// φo; absent with `context = head`.
    out: Option<Linear>,
    /// The authors' LayerNorm of the context before the query update.
    norm_context: Option<LayerNorm>,
    film_state: FilmGenerator,
    film_context: FilmGenerator,
    heads: usize,
    steps: usize,
    grid_h: usize,
    grid_w: usize,
    position_embedding: bool,
    #[module(skip)]
    token_norm: bool,
    #[module(skip)]
    attention: AttentionKind,
    #[module(skip)]
    entmax_alpha: f32,
    #[module(skip)]
    gating: GatingKind,
    /// The box bottleneck: the ROI box (drawn as extraction draws it) the last round pools
    /// from, straight through: the forward uses the maps masked to the box and renormalised
    /// per head, the backward the gradient of the unmasked maps, so a token outside the box
    /// still learns whether the action wants it inside. Information outside the ROI then
    /// cannot serve the action loss, as it cannot serve a policy that sees only the crop.
    /// Not saved: a training option the trainer sets on its working copy.
    #[module(skip)]
    bottleneck: Option<RoiConfig>,
}

/// Everything the readout produces for a batch.
#[derive(Debug, Clone)]
pub struct ReadoutOutput {
    /// `[B, D]`, or `[B, D/H]` with `context = head`.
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
        let (d, dh, c) = (self.dim, self.dim / self.heads, self.composer);
        let authors = c == ComposerKind::Authors;
        // The authors' hidden widths: 2·D for the task MLP and the state FiLM, 4·D/H for the
        // context FiLM; the paper's composer uses `film_hidden` for both generators.
        let (state_hidden, context_hidden) = match c {
            ComposerKind::Paper => (self.film_hidden, self.film_hidden),
            ComposerKind::Authors => (2 * d, 4 * dh),
        };
        Readout {
            key: linear(self.token_dim, d, c, device),
            value: linear(self.token_dim, d, c, device),
            task_hidden: authors.then(|| linear_authors(self.task_dim, 2 * d, device)),
            task: linear(if authors { 2 * d } else { self.task_dim }, d, c, device),
            norm_query: authors.then(|| LayerNormConfig::new(d).init(device)),
            query: linear(d, d, c, device),
            gate: linear(dh, dh, c, device),
            out: (self.context == ContextKind::Model).then(|| linear(dh, d, c, device)),
            norm_context: authors.then(|| LayerNormConfig::new(self.context_dim()).init(device)),
            film_state: FilmGenerator::new(self.state_dim, state_hidden, d, c, device),
            film_context: FilmGenerator::new(self.context_dim(), context_hidden, d, c, device),
            heads: self.heads,
            steps: self.steps,
            grid_h: self.grid_h,
            grid_w: self.grid_w,
            position_embedding: self.position_embedding,
            token_norm: self.token_norm,
            attention: self.attention,
            entmax_alpha: self.entmax_alpha,
            gating: self.gating,
            bottleneck: None,
        }
    }

    /// Width of the context `C̃`: D, or D/H with `context = head`.
    pub fn context_dim(&self) -> usize {
        match self.context {
            ContextKind::Model => self.dim,
            ContextKind::Head => self.dim / self.heads,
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

/// The additive attention bias of a key mask `[B, Np]` (1 keep, 0 drop) → `[B, 1, Np]`
/// (0 or −1e9), formed once for all rounds.
fn key_bias(key_mask: Option<Tensor<2>>, b: usize, np: usize) -> Option<Tensor<3>> {
    key_mask.map(|m| ((m - 1.0) * 1e9).reshape([b, 1, np]))
}

/// Masked attention over the tokens: scores `[B, H, Np]` (unscaled `Q*_h · K_h`), bias
/// `[B, 1, Np]` → `A [B, H, Np]`: softmax of the scores over √d_h, or α-entmax of the
/// unscaled scores (as the authors' code).
fn attention(
    scores: Tensor<3>,
    bias: Option<Tensor<3>>,
    dh: usize,
    kind: AttentionKind,
    alpha: f32,
) -> Tensor<3> {
    let mut scores = match kind {
        AttentionKind::Softmax => scores * (1.0 / (dh as f64).sqrt()),
        AttentionKind::Entmax => scores,
    };
    if let Some(bias) = bias {
        scores = scores + bias;
    }
    match kind {
        AttentionKind::Softmax => softmax(scores, 2),
        AttentionKind::Entmax => entmax(scores, alpha),
    }
}

/// tokens `[B, Np, D_in]` → each token minus its channel mean, over its channel standard
/// deviation (LayerNorm without affine, ε = 1e-6 as DINOv3's).
fn layer_norm_tokens(tokens: Tensor<3>) -> Tensor<3> {
    let centred = tokens.clone() - tokens.mean_dim(2);
    let var = centred.clone().powf_scalar(2.0).mean_dim(2);
    centred / (var + 1e-6).sqrt()
}

/// `x / max(‖x‖, 1e-6)` over the last dimension.
fn normalize<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let norm = x
        .clone()
        .powf_scalar(2.0)
        .sum_dim(D - 1)
        .sqrt()
        .clamp_min(1e-6);
    x / norm
}

impl Readout {
    pub fn heads(&self) -> usize {
        self.heads
    }

    /// The attention kind and its α, as the checkpoint was trained.
    pub fn attention(&self) -> (AttentionKind, f32) {
        (self.attention, self.entmax_alpha)
    }

    /// Pool the last round from the ROI box only (training); `None` restores the paper's form.
    pub fn set_bottleneck(&mut self, bottleneck: Option<RoiConfig>) {
        self.bottleneck = bottleneck;
    }

    /// The box mask `[B, Np]` (1 inside) of each row's last-round maps `[B, H, Np]` and
    /// weights `[B, H]` (on the maps' device off `flex`); a row whose map is not finite keeps
    /// every token. Maps off the grid are an error: the bottleneck is never silently off.
    fn box_mask(
        &self,
        roi: &RoiConfig,
        maps: &Tensor<3>,
        weights: &Tensor<2>,
    ) -> error::Result<Tensor<2>> {
        let np = maps.dims()[2];
        let grid = (self.grid_h, self.grid_w);
        if np != grid.0 * grid.1 {
            return Err(SeekerError::Invalid(format!(
                "box bottleneck: {np} tokens per frame, the readout's grid is {}x{}",
                grid.0, grid.1
            )));
        }
        // Off `flex` drawn on the maps' device: the forward never reads its maps back.
        Ok(CellBoxes::draw(
            maps.clone().detach(),
            weights.clone().detach(),
            grid,
            roi,
            0,
        )?
        .cells())
    }

    /// tokens `[B, Np, D_in]` as φk and φv read them: LayerNormed with `token_norm`.
    fn tokens_in(&self, tokens: Tensor<3>) -> Tensor<3> {
        if self.token_norm {
            layer_norm_tokens(tokens)
        } else {
            tokens
        }
    }

    /// The fixed position embedding `[Np, D]` when it applies to `np` tokens of width `d`.
    fn positions(&self, np: usize, d: usize, device: &Device) -> Option<Tensor<2>> {
        (self.position_embedding && np == self.grid_h * self.grid_w).then(|| {
            Tensor::<1>::from_floats(
                position_embedding_2d(self.grid_h, self.grid_w, d).as_slice(),
                device,
            )
            .reshape([np, d])
        })
    }

    /// tokens `[B, Np, D_in]`, task `[B, task_dim]`, state `[B, S]`, key_mask
    /// (optional `[B, Np]`, 1 keep / 0 drop, for the fine branch) → [`ReadoutOutput`].
    ///
    /// Attention is computed without forming K and V (`[B, Np, D]` each): with
    /// `K_h = x W_k,h + b_k,h + P_h`, the scores are `x (W_k,h Q*_h) + P_h Q*_h` (the
    /// `b_k·Q*` term is the same for every token, so softmax drops it), and since the
    /// attention sums to 1, `C_h = (A_h x) W_v,h + b_v,h + A_h P_h`. Both attention kinds are
    /// unchanged by a shift common to all tokens, so the dropped term never matters. The token tensor is
    /// touched by two small batched products per round instead of two `D_in × D`
    /// projections of every token; the outputs equal [`Readout::forward_direct`]'s.
    pub fn forward(
        &self,
        tokens: Tensor<3>,
        task: Tensor<2>,
        state: Tensor<2>,
        key_mask: Option<Tensor<2>>,
    ) -> error::Result<ReadoutOutput> {
        let tokens = self.tokens_in(tokens);
        let [b, np, din] = tokens.dims();
        let wk = self.key.weight.val();
        let d = wk.dims()[1];
        let (h, dh) = (self.heads, d / self.heads);
        // Per-head projections [H, D_in, dh]; position embedding per head [H, Np, dh].
        let wk_h = wk.reshape([din, h, dh]).swap_dims(0, 1);
        let wv_h = self
            .value
            .weight
            .val()
            .reshape([din, h, dh])
            .swap_dims(0, 1);
        let bv = self
            .value
            .bias
            .as_ref()
            .map(|bias| bias.val().reshape([1, h, dh]));
        let pos = self
            .positions(np, d, &tokens.device())
            .map(|p| p.reshape([np, h, dh]).swap_dims(0, 1));
        let tokens_t = tokens.clone().swap_dims(1, 2); // [B, D_in, Np]
        let bias = key_bias(key_mask, b, np);
        let attend = |qs: Tensor<3>| -> Tensor<3> {
            // qs [B, H, dh] → per-head query in token space [B, H, D_in]
            let qh = qs.swap_dims(0, 1); // [H, B, dh]
            let qx = qh
                .clone()
                .matmul(wk_h.clone().swap_dims(1, 2))
                .swap_dims(0, 1);
            let mut scores = qx.matmul(tokens_t.clone()); // [B, H, Np]
            if let Some(p) = &pos {
                scores = scores + qh.matmul(p.clone().swap_dims(1, 2)).swap_dims(0, 1);
            }
            attention(scores, bias.clone(), dh, self.attention, self.entmax_alpha)
        };
        let pool = |attn: Tensor<3>| -> Tensor<3> {
            let pooled = attn.clone().matmul(tokens.clone()); // [B, H, D_in]
            let mut ctx = pooled.swap_dims(0, 1).matmul(wv_h.clone()); // [H, B, dh]
            if let Some(p) = &pos {
                ctx = ctx + attn.swap_dims(0, 1).matmul(p.clone());
            }
            let mut ctx = ctx.swap_dims(0, 1); // [B, H, dh]
            if let Some(bv) = &bv {
                ctx = ctx + bv.clone();
            }
            ctx
        };
        self.refine(b, task, state, &attend, &pool)
    }

    /// The same outputs as [`Readout::forward`] the textbook way: K and V for every token,
    /// then per-head attention. Kept as the reference the fast form is tested against.
    pub fn forward_direct(
        &self,
        tokens: Tensor<3>,
        task: Tensor<2>,
        state: Tensor<2>,
        key_mask: Option<Tensor<2>>,
    ) -> error::Result<ReadoutOutput> {
        let tokens = self.tokens_in(tokens);
        let [b, np, _] = tokens.dims();
        let mut k = self.key.forward(tokens.clone());
        let mut v = self.value.forward(tokens);
        let d = k.dims()[2];
        if let Some(p) = self.positions(np, d, &k.device()) {
            let p = p.reshape([1, np, d]);
            k = k + p.clone();
            v = v + p;
        }
        let (h, dh) = (self.heads, d / self.heads);
        // [B, H, Np, dh]
        let kh = k.reshape([b, np, h, dh]).swap_dims(1, 2);
        let vh = v.reshape([b, np, h, dh]).swap_dims(1, 2);
        let bias = key_bias(key_mask, b, np);
        let attend = |qs: Tensor<3>| -> Tensor<3> {
            let qs = qs.reshape([b, h, 1, dh]);
            let scores = qs.matmul(kh.clone().swap_dims(2, 3)).reshape([b, h, np]);
            attention(scores, bias.clone(), dh, self.attention, self.entmax_alpha)
        };
        let pool = |attn: Tensor<3>| -> Tensor<3> {
            attn.reshape([b, h, 1, np])
                .matmul(vh.clone())
                .reshape([b, h, dh])
        };
        self.refine(b, task, state, &attend, &pool)
    }

    /// Head weights ω `[B, H]` from the per-head queries `Q*` `[B, H, dh]` and contexts
    /// `C` `[B, H, dh]`: softmax over heads of the dot product, or of the cosine, of each
    /// context with `φg(mean_h Q*_h)`.
    fn head_weights(&self, qs: &Tensor<3>, ctx: &Tensor<3>) -> Tensor<2> {
        let [b, h, dh] = ctx.dims();
        let qbar = qs.clone().mean_dim(1).reshape([b, dh]);
        let g = self.gate.forward(qbar).reshape([b, 1, dh]);
        let logits = match self.gating {
            GatingKind::Dot => (ctx.clone() * g).sum_dim(2),
            GatingKind::Cosine => (normalize(ctx.clone()) * normalize(g)).sum_dim(2),
        };
        softmax(logits.reshape([b, h]), 1)
    }

    /// The T rounds of query refinement around `attend(Q* [B, H, dh]) → A [B, H, Np]` and
    /// `pool(A) → C [B, H, dh]`.
    fn refine(
        &self,
        b: usize,
        task: Tensor<2>,
        state: Tensor<2>,
        attend: &dyn Fn(Tensor<3>) -> Tensor<3>,
        pool: &dyn Fn(Tensor<3>) -> Tensor<3>,
    ) -> error::Result<ReadoutOutput> {
        let z = match &self.task_hidden {
            Some(hidden) => self.task.forward(gelu(hidden.forward(task))),
            None => self.task.forward(task),
        };
        let d = z.dims()[1];
        let (h, dh) = (self.heads, d / self.heads);
        let mut q = self.film_state.apply(state, z);
        let mut last = None;
        for round in 0..self.steps {
            let q_in = match &self.norm_query {
                Some(norm) => norm.forward(q.clone()),
                None => q.clone(),
            };
            let qs = self.query.forward(q_in).reshape([b, h, dh]);
            let maps = attend(qs.clone());
            let mut ctx = pool(maps.clone());
            let weights = self.head_weights(&qs, &ctx); // [B, H]
            if let (Some(roi), true) = (&self.bottleneck, round + 1 == self.steps) {
                // Straight through: the box-masked maps forward, the full maps' gradient back.
                let np = maps.dims()[2];
                let inside = self.box_mask(roi, &maps, &weights)?.reshape([b, 1, np]);
                let masked = maps.clone().detach() * inside;
                let masked = masked.clone() / (masked.sum_dim(2) + 1e-12);
                ctx = pool(masked + maps.clone() - maps.clone().detach());
            }
            let fused_ctx = (ctx * weights.clone().reshape([b, h, 1]))
                .sum_dim(1)
                .reshape([b, dh]);
            let context = match &self.out {
                Some(out) => out.forward(fused_ctx),
                None => fused_ctx,
            };
            let np = maps.dims()[2];
            let fused = (maps.clone() * weights.clone().reshape([b, h, 1]))
                .sum_dim(1)
                .reshape([b, np]);
            if round + 1 < self.steps {
                let film_in = match &self.norm_context {
                    Some(norm) => norm.forward(context.clone()),
                    None => context.clone(),
                };
                q = self.film_context.apply(film_in, q);
            }
            last = Some(ReadoutOutput {
                context,
                fused,
                head_maps: maps,
                head_weights: weights,
            });
        }
        last.ok_or_else(|| SeekerError::Invalid("the readout has 0 rounds (model.steps)".into()))
    }
}
