//! DINOv2 and DINOv3 vision transformers, as HuggingFace transformers computes them.
//!
//! One pre-norm ViT covers the three models; they differ in how patches learn where
//! they are and in a few biases:
//!
//! | | DINOv2 ViT-S/14 | DINOv2 ViT-S/14 + registers | DINOv3 ViT-S/16 (B/16) |
//! | --- | --- | --- | --- |
//! | position | learned 37×37 table, bicubic to the grid | same, bicubic *antialiased* | 2-D RoPE on patch q/k, θ = 100 |
//! | prefix tokens | cls | cls + 4 registers (after the position add) | cls + 4 registers |
//! | q/k/v bias | yes/yes/yes | yes/yes/yes | yes/**no**/yes |
//! | LayerNorm ε | 1e-6 | 1e-6 | 1e-5 |
//!
//! Each block: `x += γ₁ · Attn(LN₁(x))`, `x += γ₂ · MLP(LN₂(x))` (LayerScale γ, exact
//! GELU), then a final LayerNorm. DINOv3 ViT-S+/16 (`dinov3_vits16plus`, the authors'
//! Seeker backbone) is ViT-S/16 with a gated MLP instead: `down(SiLU(gate(x)) ⊙ up(x))`,
//! hidden 1 536 (⌊2/3 · 6 · 384⌋; the official `SwiGLUFFN`'s w1, w2, w3). Weights load from the HuggingFace hub layout
//! (`embeddings.*`, `encoder.layer.N.*` / `layer.N.*`, `layernorm` / `norm`); the
//! official `facebookresearch/dinov3` names go through [`dinov3_official_key`].

use crate::error::{Result, VisionError};
use crate::kernels::{self, LayerNorm, Linear};
use crate::weights::{VarPath, Weights};

/// How patch tokens are told their position.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Position {
    /// A learned `[1 + g², D]` table (cls first) resampled bicubically to the patch grid.
    Learned { antialias: bool },
    /// Rotary embedding of patch-centre coordinates in `[-1, 1]` (DINOv3).
    Rope { theta: f32 },
}

/// Architecture of one ViT.
#[derive(Debug, Clone, PartialEq)]
pub struct VitConfig {
    pub name: &'static str,
    pub patch: usize,
    pub dim: usize,
    pub depth: usize,
    pub heads: usize,
    pub mlp: usize,
    pub registers: usize,
    pub position: Position,
    pub key_bias: bool,
    pub eps: f32,
    /// Hub layout: `encoder.layer.N` + `layernorm` (DINOv2) or `layer.N` + `norm` (DINOv3).
    pub dinov3_layout: bool,
    /// A gated SiLU MLP (`gate_proj`, `up_proj`, `down_proj`: the "+" DINOv3 models).
    pub gated_mlp: bool,
}

impl VitConfig {
    /// `facebook/dinov3-vits16-pretrain-lvd1689m`.
    pub fn dinov3_vits16() -> Self {
        VitConfig {
            name: "dinov3-vits16",
            patch: 16,
            dim: 384,
            depth: 12,
            heads: 6,
            mlp: 1536,
            registers: 4,
            position: Position::Rope { theta: 100.0 },
            key_bias: false,
            eps: 1e-5,
            dinov3_layout: true,
            gated_mlp: false,
        }
    }
    /// `dinov3_vits16plus` (`facebook/dinov3-vits16plus-pretrain-lvd1689m`).
    pub fn dinov3_vits16plus() -> Self {
        VitConfig {
            name: "dinov3-vits16plus",
            mlp: 1536,
            gated_mlp: true,
            ..Self::dinov3_vits16()
        }
    }
    /// `facebook/dinov3-vitb16-pretrain-lvd1689m`.
    pub fn dinov3_vitb16() -> Self {
        VitConfig {
            name: "dinov3-vitb16",
            dim: 768,
            heads: 12,
            mlp: 3072,
            ..Self::dinov3_vits16()
        }
    }
    /// `facebook/dinov2-small`.
    pub fn dinov2_vits14() -> Self {
        VitConfig {
            name: "dinov2-vits14",
            patch: 14,
            dim: 384,
            depth: 12,
            heads: 6,
            mlp: 1536,
            registers: 0,
            position: Position::Learned { antialias: false },
            key_bias: true,
            eps: 1e-6,
            dinov3_layout: false,
            gated_mlp: false,
        }
    }
    /// `facebook/dinov2-with-registers-small`.
    pub fn dinov2_vits14_reg() -> Self {
        VitConfig {
            name: "dinov2-vits14-reg",
            registers: 4,
            position: Position::Learned { antialias: true },
            ..Self::dinov2_vits14()
        }
    }
    pub fn head_dim(&self) -> usize {
        self.dim / self.heads
    }
    /// Number of prefix tokens (cls + registers).
    pub fn prefix(&self) -> usize {
        1 + self.registers
    }
}

struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ls1: Vec<f32>,
    norm2: LayerNorm,
    /// The gated MLP's gate (SiLU); `None`: a GELU MLP.
    gate: Option<Linear>,
    fc1: Linear,
    fc2: Linear,
    ls2: Vec<f32>,
}

/// A frozen ViT: no gradient, no training mode.
pub struct Vit {
    pub config: VitConfig,
    patch_embed: Linear,
    cls: Vec<f32>,
    registers: Vec<f32>,
    /// Learned position table `[1 + g², D]` and its side `g` (DINOv2 only).
    pos_table: Option<(Vec<f32>, usize)>,
    /// Position encodings for the 224 × 224 grid, computed once at load (every frame
    /// Seeker embeds is 224); other grids compute theirs per call.
    grid_224: GridEncoding,
    blocks: Vec<Block>,
    norm: LayerNorm,
}

/// The position encoding of one patch grid: resampled learned table (cls `[D]`, patches
/// `[h·w, D]`) or RoPE tables (cos, sin `[h·w, head_dim]`).
struct GridEncoding {
    grid: (usize, usize),
    learned: Option<(Vec<f32>, Vec<f32>)>,
    rope: Option<(Vec<f32>, Vec<f32>)>,
}

impl GridEncoding {
    fn new(
        config: &VitConfig,
        pos_table: Option<&(Vec<f32>, usize)>,
        grid: (usize, usize),
    ) -> Self {
        let (gh, gw) = grid;
        let learned = match (pos_table, config.position) {
            (Some((table, side)), Position::Learned { antialias }) => Some(resample_positions(
                table, *side, config.dim, gh, gw, antialias,
            )),
            _ => None,
        };
        let rope = match config.position {
            Position::Rope { theta } => Some(rope_tables(gh, gw, config.head_dim(), theta)),
            Position::Learned { .. } => None,
        };
        GridEncoding {
            grid,
            learned,
            rope,
        }
    }
}

/// One block's weights, borrowed, for running the model on another runtime
/// (`seeker_model::backbone_device`): q, k, v stacked in `qkv`; `gate` for the gated MLP.
pub struct BlockWeights<'a> {
    pub norm1: &'a LayerNorm,
    pub qkv: &'a Linear,
    pub proj: &'a Linear,
    pub ls1: &'a [f32],
    pub norm2: &'a LayerNorm,
    pub gate: Option<&'a Linear>,
    pub fc1: &'a Linear,
    pub fc2: &'a Linear,
    pub ls2: &'a [f32],
}

/// The position encoding of one patch grid, as the forward pass applies it.
pub enum GridPositions {
    /// Added to the tokens before the blocks: cls `[D]`, patches `[h·w, D]`.
    Learned { cls: Vec<f32>, patches: Vec<f32> },
    /// Rotary tables `[h·w, head_dim]` for the patch tokens' q and k in every block.
    Rope { cos: Vec<f32>, sin: Vec<f32> },
}

/// Output of [`Vit::forward`].
pub struct VitOutput {
    /// `[B, D]`
    pub cls: Vec<f32>,
    /// `[B, h·w, D]`, row-major over the grid.
    pub patches: Vec<f32>,
    pub grid: (usize, usize),
}

fn linear(vp: &VarPath<'_>, name: &str, dout: usize, din: usize, bias: bool) -> Result<Linear> {
    let vp = vp.pp(name);
    let w = vp.get("weight", &[dout, din])?;
    let b = if bias {
        Some(vp.get("bias", &[dout])?)
    } else {
        None
    };
    Ok(Linear::from_torch(&w, b, dout, din))
}

fn layer_norm(vp: &VarPath<'_>, name: &str, d: usize, eps: f32) -> Result<LayerNorm> {
    let vp = vp.pp(name);
    Ok(LayerNorm {
        gamma: vp.get("weight", &[d])?,
        beta: vp.get("bias", &[d])?,
        eps,
    })
}

impl Vit {
    /// Load from a HuggingFace-layout safetensors file; refuses missing, misshapen and
    /// unknown keys.
    pub fn load(weights: &Weights, config: VitConfig) -> Result<Self> {
        let d = config.dim;
        let root = weights.root();
        let emb = root.pp("embeddings");
        if !emb.contains("cls_token") {
            return Err(VisionError::WrongArchitecture {
                path: weights.path().to_path_buf(),
                expected: config.name.to_string(),
                reason: "no `embeddings.cls_token` (HuggingFace ViT layout expected)".into(),
            });
        }
        let cls = emb.get("cls_token", &[1, 1, d])?;
        let registers = if config.registers > 0 {
            emb.get("register_tokens", &[1, config.registers, d])?
        } else {
            Vec::new()
        };
        let p = config.patch;
        let (patch_vp, pos_table) = if config.dinov3_layout {
            (emb.pp("patch_embeddings"), None)
        } else {
            let shape = weights
                .shape("embeddings.position_embeddings")
                .unwrap_or(&[])
                .to_vec();
            let positions = shape.get(1).copied().unwrap_or(0).saturating_sub(1);
            let side = (positions as f64).sqrt().round() as usize;
            if shape.len() != 3 || side * side != positions || side == 0 {
                return Err(VisionError::Shape {
                    path: weights.path().to_path_buf(),
                    key: "embeddings.position_embeddings".into(),
                    expected: vec![1, 1 + 37 * 37, d],
                    found: shape,
                });
            }
            let table = emb.get("position_embeddings", &[1, 1 + side * side, d])?;
            (
                emb.pp("patch_embeddings").pp("projection"),
                Some((table, side)),
            )
        };
        let pw = patch_vp.get("weight", &[d, 3, p, p])?;
        let pb = patch_vp.get("bias", &[d])?;
        let patch_embed = Linear::from_torch(&pw, Some(pb), d, 3 * p * p);
        // Training-only: the mask token used by masked-image pretraining.
        emb.ignore("mask_token");

        let layers = if config.dinov3_layout {
            if root.pp("model").contains("layer.0.norm1.weight") {
                root.pp("model").pp("layer")
            } else {
                root.pp("layer")
            }
        } else {
            root.pp("encoder").pp("layer")
        };
        let mut blocks = Vec::with_capacity(config.depth);
        for i in 0..config.depth {
            let l = layers.pp(i);
            let (q, k, v, o) = if config.dinov3_layout {
                let a = l.pp("attention");
                (
                    linear(&a, "q_proj", d, d, true)?,
                    linear(&a, "k_proj", d, d, config.key_bias)?,
                    linear(&a, "v_proj", d, d, true)?,
                    linear(&a, "o_proj", d, d, true)?,
                )
            } else {
                let a = l.pp("attention").pp("attention");
                (
                    linear(&a, "query", d, d, true)?,
                    linear(&a, "key", d, d, config.key_bias)?,
                    linear(&a, "value", d, d, true)?,
                    linear(&l.pp("attention").pp("output"), "dense", d, d, true)?,
                )
            };
            let (fc1, fc2) = if config.dinov3_layout {
                (
                    linear(&l.pp("mlp"), "up_proj", config.mlp, d, true)?,
                    linear(&l.pp("mlp"), "down_proj", d, config.mlp, true)?,
                )
            } else {
                (
                    linear(&l.pp("mlp"), "fc1", config.mlp, d, true)?,
                    linear(&l.pp("mlp"), "fc2", d, config.mlp, true)?,
                )
            };
            let gate = if config.gated_mlp {
                Some(linear(&l.pp("mlp"), "gate_proj", config.mlp, d, true)?)
            } else {
                None
            };
            blocks.push(Block {
                norm1: layer_norm(&l, "norm1", d, config.eps)?,
                qkv: Linear::concat(&[q, k, v]),
                proj: o,
                ls1: l.pp("layer_scale1").get("lambda1", &[d])?,
                norm2: layer_norm(&l, "norm2", d, config.eps)?,
                gate,
                fc1,
                fc2,
                ls2: l.pp("layer_scale2").get("lambda1", &[d])?,
            });
        }
        let norm = layer_norm(
            &root,
            if config.dinov3_layout {
                "norm"
            } else {
                "layernorm"
            },
            d,
            config.eps,
        )?;
        if layers.contains(&format!("{}.norm1.weight", config.depth)) {
            return Err(VisionError::WrongArchitecture {
                path: weights.path().to_path_buf(),
                expected: config.name.to_string(),
                reason: format!("the file has more than {} blocks", config.depth),
            });
        }
        weights.finish(config.name)?;
        let side = crate::preprocess::INPUT_SIZE / config.patch;
        let grid_224 = GridEncoding::new(&config, pos_table.as_ref(), (side, side));
        Ok(Vit {
            config,
            patch_embed,
            cls,
            registers,
            pos_table,
            grid_224,
            blocks,
            norm,
        })
    }

    /// The patch embedding as a linear layer over `[3 · p · p]` patches in (c, ky, kx) order.
    pub fn patch_embed(&self) -> &Linear {
        &self.patch_embed
    }

    /// `[D]`
    pub fn cls_token(&self) -> &[f32] {
        &self.cls
    }

    /// `[registers · D]` (empty without registers).
    pub fn register_tokens(&self) -> &[f32] {
        &self.registers
    }

    /// The LayerNorm after the last block.
    pub fn final_norm(&self) -> &LayerNorm {
        &self.norm
    }

    /// The blocks' weights, first to last.
    pub fn blocks(&self) -> impl Iterator<Item = BlockWeights<'_>> {
        self.blocks.iter().map(|b| BlockWeights {
            norm1: &b.norm1,
            qkv: &b.qkv,
            proj: &b.proj,
            ls1: &b.ls1,
            norm2: &b.norm2,
            gate: b.gate.as_ref(),
            fc1: &b.fc1,
            fc2: &b.fc2,
            ls2: &b.ls2,
        })
    }

    /// The position encoding of a `(h, w)` patch grid.
    pub fn grid_positions(&self, grid: (usize, usize)) -> GridPositions {
        let enc = if self.grid_224.grid == grid {
            None
        } else {
            Some(GridEncoding::new(
                &self.config,
                self.pos_table.as_ref(),
                grid,
            ))
        };
        let enc = enc.as_ref().unwrap_or(&self.grid_224);
        match (&enc.learned, &enc.rope) {
            (_, Some((cos, sin))) => GridPositions::Rope {
                cos: cos.clone(),
                sin: sin.clone(),
            },
            (Some((cls, patches)), None) => GridPositions::Learned {
                cls: cls.clone(),
                patches: patches.clone(),
            },
            // A learned position without its table cannot load (`Vit::load`).
            (None, None) => GridPositions::Learned {
                cls: vec![0.0; self.config.dim],
                patches: vec![0.0; grid.0 * grid.1 * self.config.dim],
            },
        }
    }

    /// pixels: `[B, 3, H, W]` normalised → cls `[B, D]`, patches `[B, (H/p)(W/p), D]`.
    pub fn forward(
        &self,
        pixels: &[f32],
        batch: usize,
        height: usize,
        width: usize,
    ) -> Result<VitOutput> {
        let c = &self.config;
        let (p, d) = (c.patch, c.dim);
        if pixels.len() != batch * 3 * height * width || height < p || width < p {
            return Err(VisionError::input(
                c.name,
                format!("expected pixels [{batch}, 3, {height}, {width}] with sides ≥ {p}, found {} values", pixels.len()),
            ));
        }
        let (gh, gw) = (height / p, width / p);
        let np = gh * gw;
        let prefix = c.prefix();
        let n = prefix + np;

        // Patch embedding: a stride-p convolution is a product over p×p×3 patches.
        let cols = patchify(pixels, batch, height, width, p);
        let patch_tokens = self.patch_embed.forward(&cols, batch * np);

        // Token sequence [B, n, D].
        let mut x = vec![0.0f32; batch * n * d];
        let other_grid;
        let enc = if self.grid_224.grid == (gh, gw) {
            &self.grid_224
        } else {
            other_grid = GridEncoding::new(c, self.pos_table.as_ref(), (gh, gw));
            &other_grid
        };
        for b in 0..batch {
            let seq = &mut x[b * n * d..(b + 1) * n * d];
            seq[..d].copy_from_slice(&self.cls);
            seq[d * prefix..].copy_from_slice(&patch_tokens[b * np * d..(b + 1) * np * d]);
            if let Some((cls_pos, patch_pos)) = &enc.learned {
                for (v, q) in seq[..d].iter_mut().zip(cls_pos) {
                    *v += q;
                }
                for (v, q) in seq[d * prefix..].iter_mut().zip(patch_pos) {
                    *v += q;
                }
            }
            seq[d..d * prefix].copy_from_slice(&self.registers);
        }

        let rows = batch * n;
        let mut h = vec![0.0f32; rows * d];
        let mut attn = vec![0.0f32; rows * d];
        let mut qkv = vec![0.0f32; rows * 3 * d];
        let mut mid = vec![0.0f32; rows * c.mlp];
        let mut gated = if c.gated_mlp {
            vec![0.0f32; rows * c.mlp]
        } else {
            Vec::new()
        };
        let mut out = vec![0.0f32; rows * d];
        for blk in &self.blocks {
            kernels::layer_norm(
                &x,
                d,
                &blk.norm1.gamma,
                &blk.norm1.beta,
                blk.norm1.eps,
                &mut h,
            );
            blk.qkv.forward_into(&h, rows, &mut qkv);
            if let Some((cos, sin)) = &enc.rope {
                apply_rope(&mut qkv, batch, n, prefix, c.heads, c.head_dim(), cos, sin);
            }
            kernels::attention(&qkv, batch, n, c.heads, c.head_dim(), None, &mut attn);
            blk.proj.forward_into(&attn, rows, &mut out);
            add_scaled(&mut x, &out, &blk.ls1);
            kernels::layer_norm(
                &x,
                d,
                &blk.norm2.gamma,
                &blk.norm2.beta,
                blk.norm2.eps,
                &mut h,
            );
            blk.fc1.forward_into(&h, rows, &mut mid);
            match &blk.gate {
                Some(gate) => {
                    gate.forward_into(&h, rows, &mut gated);
                    for (m, g) in mid.iter_mut().zip(&gated) {
                        *m *= g / (1.0 + (-g).exp());
                    }
                }
                None => kernels::gelu_inplace(&mut mid),
            }
            blk.fc2.forward_into(&mid, rows, &mut out);
            add_scaled(&mut x, &out, &blk.ls2);
        }
        kernels::layer_norm(
            &x,
            d,
            &self.norm.gamma,
            &self.norm.beta,
            self.norm.eps,
            &mut h,
        );

        let mut cls = Vec::with_capacity(batch * d);
        let mut patches = Vec::with_capacity(batch * np * d);
        for b in 0..batch {
            let seq = &h[b * n * d..(b + 1) * n * d];
            cls.extend_from_slice(&seq[..d]);
            patches.extend_from_slice(&seq[prefix * d..]);
        }
        Ok(VitOutput {
            cls,
            patches,
            grid: (gh, gw),
        })
    }
}

/// `x[r, :] += y[r, :] * gamma` (residual with LayerScale).
fn add_scaled(x: &mut [f32], y: &[f32], gamma: &[f32]) {
    let d = gamma.len();
    for (xr, yr) in x.chunks_exact_mut(d).zip(y.chunks_exact(d)) {
        for ((a, b), g) in xr.iter_mut().zip(yr).zip(gamma) {
            *a += b * g;
        }
    }
}

/// pixels `[B, 3, H, W]` → `[B · gh · gw, 3 · p · p]` in PyTorch's (c, ky, kx) weight order.
fn patchify(pixels: &[f32], batch: usize, height: usize, width: usize, p: usize) -> Vec<f32> {
    let (gh, gw) = (height / p, width / p);
    let k = 3 * p * p;
    let mut cols = vec![0.0f32; batch * gh * gw * k];
    for b in 0..batch {
        for py in 0..gh {
            for px in 0..gw {
                let row = &mut cols[((b * gh + py) * gw + px) * k..][..k];
                for c in 0..3 {
                    for ky in 0..p {
                        let src = ((b * 3 + c) * height + py * p + ky) * width + px * p;
                        row[(c * p + ky) * p..(c * p + ky) * p + p]
                            .copy_from_slice(&pixels[src..src + p]);
                    }
                }
            }
        }
    }
    cols
}

/// DINOv3 RoPE tables, each `[gh·gw, head_dim]`: angles `2π · coord · θ^(-4i/hd)` for the
/// (y, x) patch centres in `[-1, 1]`, laid out `[y-freqs, x-freqs]` and tiled twice.
pub fn rope_tables(gh: usize, gw: usize, hd: usize, theta: f32) -> (Vec<f32>, Vec<f32>) {
    let nf = hd / 4;
    let inv_freq: Vec<f32> = (0..nf)
        .map(|i| 1.0 / theta.powf(4.0 * i as f32 / hd as f32))
        .collect();
    let mut cos = Vec::with_capacity(gh * gw * hd);
    let mut sin = Vec::with_capacity(gh * gw * hd);
    let mut angles = vec![0.0f32; hd / 2];
    for y in 0..gh {
        for x in 0..gw {
            let cy = 2.0 * ((y as f32 + 0.5) / gh as f32) - 1.0;
            let cx = 2.0 * ((x as f32 + 0.5) / gw as f32) - 1.0;
            for (i, f) in inv_freq.iter().enumerate() {
                angles[i] = 2.0 * std::f32::consts::PI * cy * f;
                angles[nf + i] = 2.0 * std::f32::consts::PI * cx * f;
            }
            for _ in 0..2 {
                cos.extend(angles.iter().map(|a| a.cos()));
                sin.extend(angles.iter().map(|a| a.sin()));
            }
        }
    }
    (cos, sin)
}

/// Rotate q and k of every patch token (not the prefix) in place:
/// `v ← v·cos + rotate_half(v)·sin`, `rotate_half([a, b]) = [−b, a]`.
#[allow(clippy::too_many_arguments)]
fn apply_rope(
    qkv: &mut [f32],
    batch: usize,
    n: usize,
    prefix: usize,
    heads: usize,
    hd: usize,
    cos: &[f32],
    sin: &[f32],
) {
    let d = heads * hd;
    let half = hd / 2;
    let mut tmp = vec![0.0f32; hd];
    for b in 0..batch {
        for t in prefix..n {
            let (c, s) = (
                &cos[(t - prefix) * hd..][..hd],
                &sin[(t - prefix) * hd..][..hd],
            );
            let row = &mut qkv[(b * n + t) * 3 * d..][..2 * d];
            for head in row.chunks_exact_mut(hd) {
                for i in 0..half {
                    tmp[i] = head[i] * c[i] - head[half + i] * s[i];
                    tmp[half + i] = head[half + i] * c[half + i] + head[i] * s[half + i];
                }
                head.copy_from_slice(&tmp);
            }
        }
    }
}

/// Resample the learned position table to a `gh × gw` grid as HuggingFace does:
/// `F.interpolate(size=(gh, gw), mode="bicubic", align_corners=False, antialias=…)`,
/// unchanged when the grid already matches. Returns (cls `[D]`, patches `[gh·gw, D]`).
pub fn resample_positions(
    table: &[f32],
    side: usize,
    d: usize,
    gh: usize,
    gw: usize,
    antialias: bool,
) -> (Vec<f32>, Vec<f32>) {
    let cls = table[..d].to_vec();
    let grid = &table[d..];
    if gh == side && gw == side {
        return (cls, grid.to_vec());
    }
    let wy = resample_weights(side, gh, antialias);
    let wx = resample_weights(side, gw, antialias);
    // Separable: along x first ([side, gw, D]), then along y.
    let mut along_x = vec![0.0f32; side * gw * d];
    for y in 0..side {
        for (ox, taps) in wx.iter().enumerate() {
            let dst = &mut along_x[(y * gw + ox) * d..][..d];
            for &(ix, w) in taps {
                let src = &grid[(y * side + ix) * d..][..d];
                for (a, s) in dst.iter_mut().zip(src) {
                    *a += w * s;
                }
            }
        }
    }
    let mut out = vec![0.0f32; gh * gw * d];
    for (oy, taps) in wy.iter().enumerate() {
        for ox in 0..gw {
            let dst = &mut out[(oy * gw + ox) * d..][..d];
            for &(iy, w) in taps {
                let src = &along_x[(iy * gw + ox) * d..][..d];
                for (a, s) in dst.iter_mut().zip(src) {
                    *a += w * s;
                }
            }
        }
    }
    (cls, out)
}

/// Taps `(input index, weight)` per output index of PyTorch's bicubic resampling.
fn resample_weights(input: usize, output: usize, antialias: bool) -> Vec<Vec<(usize, f32)>> {
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|i| {
            if antialias && scale > 1.0 {
                // PIL-style support scaled by the downsampling factor, a = −0.5.
                let support = 2.0 * scale;
                let center = scale * (i as f32 + 0.5);
                let invscale = 1.0 / scale;
                let xmin = ((center - support + 0.5) as i64).max(0) as usize;
                let xmax = ((center + support + 0.5) as i64).min(input as i64) as usize;
                let mut taps: Vec<(usize, f32)> = (xmin..xmax)
                    .map(|j| (j, cubic_aa((j as f32 - center + 0.5) * invscale)))
                    .collect();
                let total: f32 = taps.iter().map(|t| t.1).sum();
                if total != 0.0 {
                    for t in &mut taps {
                        t.1 /= total;
                    }
                }
                taps
            } else {
                // upsample_bicubic2d: source = scale·(i + ½) − ½, A = −0.75, clamped taps.
                let src = scale * (i as f32 + 0.5) - 0.5;
                let x0 = src.floor();
                let t = src - x0;
                let a = -0.75f32;
                let w0 = ((a * (t + 1.0) - 5.0 * a) * (t + 1.0) + 8.0 * a) * (t + 1.0) - 4.0 * a;
                let w1 = ((a + 2.0) * t - (a + 3.0)) * t * t + 1.0;
                let u = 1.0 - t;
                let w2 = ((a + 2.0) * u - (a + 3.0)) * u * u + 1.0;
                let w3 = ((a * (u + 1.0) - 5.0 * a) * (u + 1.0) + 8.0 * a) * (u + 1.0) - 4.0 * a;
                let x0 = x0 as i64;
                [(x0 - 1, w0), (x0, w1), (x0 + 1, w2), (x0 + 2, w3)]
                    .iter()
                    .map(|&(j, w)| (j.clamp(0, input as i64 - 1) as usize, w))
                    .collect()
            }
        })
        .collect()
}

fn cubic_aa(x: f32) -> f32 {
    let a = -0.5f32;
    let x = x.abs();
    if x < 1.0 {
        ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
    } else if x < 2.0 {
        (((x - 5.0) * x + 8.0) * x - 4.0) * a
    } else {
        0.0
    }
}

/// How one key of the official `facebookresearch/dinov3` checkpoint maps to the
/// HuggingFace layout.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OfficialKey {
    /// The same tensor under another name.
    Rename(String),
    /// The tensor reshaped to the HF shape (`mask_token [1, D]` → `[1, 1, D]`).
    Reshape(String),
    /// `attn.qkv.{weight,bias}` `[3D, …]` split into q, k, v (the k bias is masked to
    /// zero in the original and absent in HF).
    SplitQkv {
        q: String,
        k: Option<String>,
        v: String,
    },
    /// A buffer the HF model recomputes or does not have (`rope_embed.periods`,
    /// `attn.qkv.bias_mask`).
    Drop,
}

/// Map an official DINOv3 key to the HF hub key(s); `None` for a key that is not part
/// of a DINOv3 ViT.
pub fn dinov3_official_key(key: &str) -> Option<OfficialKey> {
    use OfficialKey::*;
    match key {
        "cls_token" => return Some(Rename("embeddings.cls_token".into())),
        "mask_token" => return Some(Reshape("embeddings.mask_token".into())),
        "storage_tokens" => return Some(Rename("embeddings.register_tokens".into())),
        "patch_embed.proj.weight" => {
            return Some(Rename("embeddings.patch_embeddings.weight".into()))
        }
        "patch_embed.proj.bias" => return Some(Rename("embeddings.patch_embeddings.bias".into())),
        "norm.weight" | "norm.bias" => return Some(Rename(key.into())),
        "rope_embed.periods" => return Some(Drop),
        _ => {}
    }
    let rest = key.strip_prefix("blocks.")?;
    let (index, tail) = rest.split_once('.')?;
    let i: usize = index.parse().ok()?;
    let l = format!("layer.{i}");
    let renamed = match tail {
        "norm1.weight" | "norm1.bias" | "norm2.weight" | "norm2.bias" => format!("{l}.{tail}"),
        "attn.proj.weight" => format!("{l}.attention.o_proj.weight"),
        "attn.proj.bias" => format!("{l}.attention.o_proj.bias"),
        "ls1.gamma" => format!("{l}.layer_scale1.lambda1"),
        "ls2.gamma" => format!("{l}.layer_scale2.lambda1"),
        "mlp.fc1.weight" => format!("{l}.mlp.up_proj.weight"),
        "mlp.fc1.bias" => format!("{l}.mlp.up_proj.bias"),
        "mlp.fc2.weight" => format!("{l}.mlp.down_proj.weight"),
        "mlp.fc2.bias" => format!("{l}.mlp.down_proj.bias"),
        // SwiGLUFFN (the "+" models): out = w3(SiLU(w1 x) ⊙ w2 x).
        "mlp.w1.weight" => format!("{l}.mlp.gate_proj.weight"),
        "mlp.w1.bias" => format!("{l}.mlp.gate_proj.bias"),
        "mlp.w2.weight" => format!("{l}.mlp.up_proj.weight"),
        "mlp.w2.bias" => format!("{l}.mlp.up_proj.bias"),
        "mlp.w3.weight" => format!("{l}.mlp.down_proj.weight"),
        "mlp.w3.bias" => format!("{l}.mlp.down_proj.bias"),
        "attn.qkv.bias_mask" => return Some(Drop),
        "attn.qkv.weight" => {
            return Some(SplitQkv {
                q: format!("{l}.attention.q_proj.weight"),
                k: Some(format!("{l}.attention.k_proj.weight")),
                v: format!("{l}.attention.v_proj.weight"),
            })
        }
        "attn.qkv.bias" => {
            return Some(SplitQkv {
                q: format!("{l}.attention.q_proj.bias"),
                k: None,
                v: format!("{l}.attention.v_proj.bias"),
            })
        }
        _ => return None,
    };
    Some(Rename(renamed))
}

/// Tensors by name: (shape, values).
pub type NamedTensors = std::collections::BTreeMap<String, (Vec<usize>, Vec<f32>)>;

/// Convert an official DINOv3 checkpoint (already in safetensors) to the HF layout.
/// Returns name → (shape, values); fails on a key that is not part of a DINOv3 ViT.
pub fn convert_dinov3_official(weights: &Weights) -> Result<NamedTensors> {
    let mut out = std::collections::BTreeMap::new();
    let keys: Vec<String> = weights.keys().map(str::to_string).collect();
    for key in keys {
        let shape = weights.shape(&key).unwrap_or(&[]).to_vec();
        let mapping = dinov3_official_key(&key).ok_or_else(|| VisionError::WrongArchitecture {
            path: weights.path().to_path_buf(),
            expected: "official DINOv3 ViT".into(),
            reason: format!("unknown key `{key}`"),
        })?;
        match mapping {
            OfficialKey::Drop => {}
            OfficialKey::Rename(to) => {
                out.insert(to, (shape.clone(), weights.get(&key, &shape)?));
            }
            OfficialKey::Reshape(to) => {
                let values = weights.get(&key, &shape)?;
                let mut new_shape = vec![1];
                new_shape.extend_from_slice(&shape);
                out.insert(to, (new_shape, values));
            }
            OfficialKey::SplitQkv { q, k, v } => {
                let values = weights.get(&key, &shape)?;
                let rows = shape.first().copied().unwrap_or(0);
                if rows % 3 != 0 {
                    return Err(VisionError::Shape {
                        path: weights.path().to_path_buf(),
                        key,
                        expected: vec![3 * 384, 384],
                        found: shape,
                    });
                }
                let per = values.len() / 3;
                let mut part_shape = shape.clone();
                part_shape[0] = rows / 3;
                out.insert(q, (part_shape.clone(), values[..per].to_vec()));
                if let Some(k) = k {
                    out.insert(k, (part_shape.clone(), values[per..2 * per].to_vec()));
                }
                out.insert(v, (part_shape, values[2 * per..].to_vec()));
            }
        }
    }
    Ok(out)
}
