//! The frozen ViT on burn's device: the network of `seeker_vision::vit::Vit` (DINOv2 with and
//! without registers, DINOv3 ViT-S/16, ViT-S+/16 and ViT-B/16) through burn's tensor ops, so
//! that a GPU build embeds the frames it trains from where it trains, and the tokens never
//! cross to the host.
//!
//! The weights are the CPU model's, copied once to the device; the hand-written kernels stay
//! the CPU path (`flex` is slower than them on the same model: README, "Backbones").
//! EfficientNet-Lite0 has no device path: it is the cached-feature backbone of the CPU
//! benchmarks, and a depthwise convolution per block is burn's weakest op.
//!
//! Parity: the same tokens as the CPU kernels within 1e-4 on seeded random weights (tests in
//! `tests/layers.rs` on `flex`, `tests/backend_parity.rs` on a GPU backend).

use burn::prelude::*;
use burn::tensor::activation::{gelu, silu, softmax};
use burn::tensor::s;
use seeker_vision::kernels;
use seeker_vision::vit::{GridPositions, Vit, VitConfig};

/// LayerNorm over the last axis with the CPU model's ε.
struct Norm {
    gamma: Tensor<1>,
    beta: Tensor<1>,
    eps: f32,
}

impl Norm {
    fn new(n: &kernels::LayerNorm, device: &Device) -> Self {
        Norm {
            gamma: Tensor::from_floats(n.gamma.as_slice(), device),
            beta: Tensor::from_floats(n.beta.as_slice(), device),
            eps: n.eps,
        }
    }

    /// x `[R, D]` → `[R, D]`
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let mean = x.clone().mean_dim(1);
        let var = x.clone().var_bias(1);
        (x - mean) / (var + self.eps).sqrt() * self.gamma.clone().unsqueeze::<2>()
            + self.beta.clone().unsqueeze::<2>()
    }
}

/// `y = x · W + b` with the CPU layer's transposed weight `[in, out]`.
struct Dense {
    w: Tensor<2>,
    b: Tensor<1>,
}

impl Dense {
    fn new(l: &kernels::Linear, device: &Device) -> Self {
        Dense {
            w: Tensor::<1>::from_floats(l.weight_t(), device).reshape([l.din, l.dout]),
            b: Tensor::from_floats(l.bias(), device),
        }
    }

    /// x `[R, in]` → `[R, out]`
    fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        x.matmul(self.w.clone()) + self.b.clone().unsqueeze::<2>()
    }
}

struct Block {
    norm1: Norm,
    qkv: Dense,
    proj: Dense,
    ls1: Tensor<1>,
    norm2: Norm,
    gate: Option<Dense>,
    fc1: Dense,
    fc2: Dense,
    ls2: Tensor<1>,
}

/// How patches are told their position on one grid, on the device.
enum Encoding {
    /// Learned table resampled to the grid: cls `[1, D]`, patches `[h·w, D]`.
    Learned(Tensor<2>, Tensor<2>),
    /// RoPE tables `[1, 1, h·w, head_dim]` (cos, sin).
    Rope(Tensor<4>, Tensor<4>),
}

/// Tokens of [`DeviceVit::forward`], on the device.
pub struct DeviceTokens {
    /// `[B, D]`
    pub cls: Tensor<2>,
    /// `[B, h·w, D]`, row-major over the grid.
    pub patches: Tensor<3>,
    pub grid: (usize, usize),
}

/// A frozen ViT on one burn device: no parameters, no gradient.
pub struct DeviceVit {
    config: VitConfig,
    patch: Dense,
    /// `[1, D]`
    cls: Tensor<2>,
    /// `[registers, D]`
    registers: Option<Tensor<2>>,
    /// The encoding of the 224 × 224 grid, built once (every frame Seeker embeds is 224).
    grid_224: ((usize, usize), Encoding),
    /// The CPU model, kept for the encodings of other grids.
    source: std::sync::Arc<Vit>,
    blocks: Vec<Block>,
    norm: Norm,
    device: Device,
}

impl DeviceVit {
    /// Copy `vit`'s weights to `device`.
    pub fn new(vit: std::sync::Arc<Vit>, device: &Device) -> Self {
        let c = vit.config.clone();
        let d = c.dim;
        let v = |x: &[f32]| Tensor::<1>::from_floats(x, device);
        let blocks = vit
            .blocks()
            .map(|b| Block {
                norm1: Norm::new(b.norm1, device),
                qkv: Dense::new(b.qkv, device),
                proj: Dense::new(b.proj, device),
                ls1: v(b.ls1),
                norm2: Norm::new(b.norm2, device),
                gate: b.gate.map(|g| Dense::new(g, device)),
                fc1: Dense::new(b.fc1, device),
                fc2: Dense::new(b.fc2, device),
                ls2: v(b.ls2),
            })
            .collect();
        let side = seeker_vision::preprocess::INPUT_SIZE / c.patch;
        let grid_224 = (side, side);
        DeviceVit {
            patch: Dense::new(vit.patch_embed(), device),
            cls: v(vit.cls_token()).reshape([1, d]),
            registers: (c.registers > 0)
                .then(|| v(vit.register_tokens()).reshape([c.registers, d])),
            grid_224: (grid_224, encoding(&vit, grid_224, device)),
            blocks,
            norm: Norm::new(vit.final_norm(), device),
            device: device.clone(),
            config: c,
            source: vit,
        }
    }

    pub fn config(&self) -> &VitConfig {
        &self.config
    }

    /// The device the weights live on; [`DeviceVit::forward`] takes its pixels there.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// pixels `[B, 3, H, W]`, normalised, on this model's device → cls `[B, D]`, patches
    /// `[B, (H/p)(W/p), D]` (a remainder of less than a patch is ignored, as the CPU model does).
    pub fn forward(&self, pixels: Tensor<4>) -> DeviceTokens {
        let c = &self.config;
        let (p, d, heads) = (c.patch, c.dim, c.heads);
        let hd = c.head_dim();
        let [b, ch, h, w] = pixels.dims();
        assert!(
            ch == 3 && h >= p && w >= p,
            "{}: pixels [B, 3, H ≥ {p}, W ≥ {p}] expected, found [{b}, {ch}, {h}, {w}]",
            c.name
        );
        let (gh, gw) = (h / p, w / p);
        let np = gh * gw;
        let prefix = c.prefix();
        let n = prefix + np;

        // Patch embedding: [B, 3, gh·p, gw·p] → [B·gh·gw, 3·p·p] in the (c, ky, kx) order of
        // the convolution's weight, then one product.
        let cols = pixels
            .slice(s![.., .., 0..gh * p, 0..gw * p])
            .reshape([b, 3, gh, p, gw, p])
            .permute([0, 2, 4, 1, 3, 5])
            .reshape([b * np, 3 * p * p]);
        let mut patches = self.patch.forward(cols);
        let other;
        let enc = if self.grid_224.0 == (gh, gw) {
            &self.grid_224.1
        } else {
            other = encoding(&self.source, (gh, gw), &self.device);
            &other
        };
        let mut cls = self.cls.clone();
        if let Encoding::Learned(cls_pos, patch_pos) = enc {
            cls = cls + cls_pos.clone();
            patches = (patches.reshape([b, np, d]) + patch_pos.clone().unsqueeze::<3>())
                .reshape([b * np, d]);
        }
        let mut prefix_rows = vec![cls];
        if let Some(r) = &self.registers {
            prefix_rows.push(r.clone());
        }
        let prefix_tokens = Tensor::cat(prefix_rows, 0)
            .unsqueeze::<3>()
            .expand([b, prefix, d]);
        let mut x =
            Tensor::cat(vec![prefix_tokens, patches.reshape([b, np, d])], 1).reshape([b * n, d]);

        let scale = 1.0 / (hd as f32).sqrt();
        for blk in &self.blocks {
            let qkv = blk
                .qkv
                .forward(blk.norm1.forward(x.clone()))
                .reshape([b, n, 3, heads, hd]);
            // [B, heads, n, hd] each
            let part = |i: usize| {
                qkv.clone()
                    .slice(s![.., .., i..i + 1, .., ..])
                    .reshape([b, n, heads, hd])
                    .swap_dims(1, 2)
            };
            let (mut q, mut k, v) = (part(0), part(1), part(2));
            if let Encoding::Rope(cos, sin) = enc {
                q = rope(q, prefix, cos, sin);
                k = rope(k, prefix, cos, sin);
            }
            let attn = softmax(q.matmul(k.swap_dims(2, 3)) * scale, 3);
            let o = attn.matmul(v).swap_dims(1, 2).reshape([b * n, d]);
            x = x + blk.proj.forward(o) * blk.ls1.clone().unsqueeze::<2>();
            let hn = blk.norm2.forward(x.clone());
            let mid = match &blk.gate {
                Some(g) => silu(g.forward(hn.clone())) * blk.fc1.forward(hn),
                None => gelu(blk.fc1.forward(hn)),
            };
            x = x + blk.fc2.forward(mid) * blk.ls2.clone().unsqueeze::<2>();
        }
        let out = self.norm.forward(x).reshape([b, n, d]);
        DeviceTokens {
            cls: out.clone().slice(s![.., 0..1, ..]).reshape([b, d]),
            patches: out.slice(s![.., prefix..n, ..]),
            grid: (gh, gw),
        }
    }
}

/// `v ← v·cos + rotate_half(v)·sin` on the patch tokens of v `[B, heads, n, hd]` (the
/// prefix tokens are not rotated); `rotate_half([a, b]) = [−b, a]`.
fn rope(v: Tensor<4>, prefix: usize, cos: &Tensor<4>, sin: &Tensor<4>) -> Tensor<4> {
    let [b, heads, n, hd] = v.dims();
    let half = hd / 2;
    let pre = v.clone().slice(s![.., .., 0..prefix, ..]);
    let pat = v.slice(s![.., .., prefix..n, ..]);
    let lo = pat.clone().slice(s![.., .., .., 0..half]);
    let hi = pat.clone().slice(s![.., .., .., half..hd]);
    let rotated = Tensor::cat(vec![hi.neg(), lo], 3);
    let pat = pat * cos.clone() + rotated * sin.clone();
    debug_assert_eq!(pat.dims(), [b, heads, n - prefix, hd]);
    Tensor::cat(vec![pre, pat], 2)
}

/// The position encoding of `grid` for `vit`, on `device`.
fn encoding(vit: &Vit, grid: (usize, usize), device: &Device) -> Encoding {
    let c = &vit.config;
    let np = grid.0 * grid.1;
    let t = |x: &[f32]| Tensor::<1>::from_floats(x, device);
    match vit.grid_positions(grid) {
        GridPositions::Learned { cls, patches } => Encoding::Learned(
            t(&cls).reshape([1, c.dim]),
            t(&patches).reshape([np, c.dim]),
        ),
        GridPositions::Rope { cos, sin } => Encoding::Rope(
            t(&cos).reshape([1, 1, np, c.head_dim()]),
            t(&sin).reshape([1, 1, np, c.head_dim()]),
        ),
    }
}
