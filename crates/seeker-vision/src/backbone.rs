//! The frozen-backbone interface: RGB frames → patch tokens.
//!
//! `Backbone::embed(images)`: `B × [224, 224, 3] u8` → [`Tokens`] with patches
//! `[B, Np, D]` on an `(h, w)` grid (row-major), plus the class token `[B, D]` for the
//! ViTs. Preprocessing (`/255`, the model's mean/std) happens inside, so callers only
//! bring frames to 224 × 224 ([`crate::preprocess::fit_224`]).

use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;

use seeker_data::image::Image;

use crate::efficientnet::{self, EfficientNetLite0};
use crate::error::{Result, VisionError};
use crate::preprocess::{self, Normalization, INPUT_SIZE};
use crate::vit::{Vit, VitConfig};
use crate::weights::Weights;

/// The backbones Seeker knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BackboneKind {
    Dinov3Vits16,
    /// DINOv3 ViT-S+/16, the authors' Seeker backbone.
    Dinov3Vits16Plus,
    Dinov3Vitb16,
    Dinov2Vits14,
    Dinov2Vits14Reg,
    EfficientNetLite0,
}

impl BackboneKind {
    pub const ALL: [BackboneKind; 6] = [
        BackboneKind::Dinov3Vits16,
        BackboneKind::Dinov3Vits16Plus,
        BackboneKind::Dinov3Vitb16,
        BackboneKind::Dinov2Vits14,
        BackboneKind::Dinov2Vits14Reg,
        BackboneKind::EfficientNetLite0,
    ];

    pub fn name(&self) -> &'static str {
        match self {
            BackboneKind::Dinov3Vits16 => "dinov3-vits16",
            BackboneKind::Dinov3Vits16Plus => "dinov3-vits16plus",
            BackboneKind::Dinov3Vitb16 => "dinov3-vitb16",
            BackboneKind::Dinov2Vits14 => "dinov2-vits14",
            BackboneKind::Dinov2Vits14Reg => "dinov2-vits14-reg",
            BackboneKind::EfficientNetLite0 => "efficientnet-lite0",
        }
    }

    pub fn vit_config(&self) -> Option<VitConfig> {
        match self {
            BackboneKind::Dinov3Vits16 => Some(VitConfig::dinov3_vits16()),
            BackboneKind::Dinov3Vits16Plus => Some(VitConfig::dinov3_vits16plus()),
            BackboneKind::Dinov3Vitb16 => Some(VitConfig::dinov3_vitb16()),
            BackboneKind::Dinov2Vits14 => Some(VitConfig::dinov2_vits14()),
            BackboneKind::Dinov2Vits14Reg => Some(VitConfig::dinov2_vits14_reg()),
            BackboneKind::EfficientNetLite0 => None,
        }
    }

    /// Token width `D`.
    pub fn dim(&self) -> usize {
        self.vit_config()
            .map(|c| c.dim)
            .unwrap_or(efficientnet::TOKEN_DIM)
    }

    /// Token grid at 224 × 224.
    pub fn grid(&self) -> (usize, usize) {
        let stride = self.stride();
        (INPUT_SIZE / stride, INPUT_SIZE / stride)
    }

    /// Token grid of a `side × side` input: the patch count of a ViT (the side must be a
    /// multiple of the patch), four stride-2 stages of EfficientNet (each `ceil(n / 2)`).
    pub fn grid_at(&self, side: usize) -> Result<(usize, usize)> {
        match self.vit_config() {
            Some(c) if side.is_multiple_of(c.patch) && side > 0 => {
                Ok((side / c.patch, side / c.patch))
            }
            Some(c) => Err(VisionError::input(
                self.name(),
                format!(
                    "input side {side} is not a positive multiple of the patch {}",
                    c.patch
                ),
            )),
            None if side >= 16 => {
                let n = (0..4).fold(side, |n, _| n.div_ceil(2));
                Ok((n, n))
            }
            None => Err(VisionError::input(
                self.name(),
                format!("input side {side} is below 16 px"),
            )),
        }
    }

    /// Pixels per token cell.
    pub fn stride(&self) -> usize {
        self.vit_config().map(|c| c.patch).unwrap_or(16)
    }

    pub fn has_cls(&self) -> bool {
        self.vit_config().is_some()
    }

    pub fn normalization(&self) -> Normalization {
        match self {
            BackboneKind::EfficientNetLite0 => preprocess::TF_LITE,
            _ => preprocess::IMAGENET,
        }
    }
}

impl FromStr for BackboneKind {
    type Err = VisionError;
    fn from_str(s: &str) -> Result<Self> {
        BackboneKind::ALL
            .iter()
            .copied()
            .find(|k| k.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = BackboneKind::ALL.iter().map(|k| k.name()).collect();
                VisionError::input(
                    "--backbone",
                    format!(
                        "unknown backbone `{s}` (expected one of {})",
                        names.join(", ")
                    ),
                )
            })
    }
}

impl std::fmt::Display for BackboneKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Patch tokens of a batch.
#[derive(Debug, Clone)]
pub struct Tokens {
    pub batch: usize,
    pub grid: (usize, usize),
    pub dim: usize,
    /// `[B, h·w, D]`
    pub patches: Vec<f32>,
    /// `[B, D]`, for models with a class token.
    pub cls: Option<Vec<f32>>,
}

impl Tokens {
    pub fn patches_per_image(&self) -> usize {
        self.grid.0 * self.grid.1
    }
}

enum Model {
    Vit(Arc<Vit>),
    Cnn(Box<EfficientNetLite0>),
}

/// A loaded, frozen backbone.
pub struct Backbone {
    kind: BackboneKind,
    model: Model,
    weights_sha256: String,
}

impl Backbone {
    /// Load `kind` from a safetensors file in its HuggingFace (ViTs) or lukemelas (CNN) layout.
    pub fn load(kind: BackboneKind, weights_path: impl AsRef<Path>) -> Result<Self> {
        let weights = Weights::open(weights_path)?;
        let model = match kind.vit_config() {
            Some(config) => Model::Vit(Arc::new(Vit::load(&weights, config)?)),
            None => Model::Cnn(Box::new(EfficientNetLite0::load(&weights)?)),
        };
        Ok(Backbone {
            kind,
            model,
            weights_sha256: weights.sha256(),
        })
    }

    pub fn kind(&self) -> BackboneKind {
        self.kind
    }

    /// The ViT, shared (to copy onto a burn device); `None` for the CNN.
    pub fn vit(&self) -> Option<Arc<Vit>> {
        match &self.model {
            Model::Vit(v) => Some(Arc::clone(v)),
            Model::Cnn(_) => None,
        }
    }

    /// SHA-256 of the weights file this backbone was loaded from.
    pub fn weights_sha256(&self) -> &str {
        &self.weights_sha256
    }

    /// images: `B × [224, 224, 3]` u8 → tokens `[B, Np, D]` (+ cls `[B, D]`).
    pub fn embed(&self, images: &[Image<u8>]) -> Result<Tokens> {
        let norm = self.kind.normalization();
        let batch = images.len();
        match &self.model {
            Model::Vit(vit) => {
                let pixels = preprocess::to_nchw(images, &norm)?;
                let out = vit.forward(&pixels, batch, INPUT_SIZE, INPUT_SIZE)?;
                Ok(Tokens {
                    batch,
                    grid: out.grid,
                    dim: vit.config.dim,
                    patches: out.patches,
                    cls: Some(out.cls),
                })
            }
            Model::Cnn(cnn) => {
                let pixels = preprocess::to_nhwc(images, &norm)?;
                let (patches, h, w) = cnn.tokens(&pixels, batch, INPUT_SIZE, INPUT_SIZE);
                Ok(Tokens {
                    batch,
                    grid: (h, w),
                    dim: efficientnet::TOKEN_DIM,
                    patches,
                    cls: None,
                })
            }
        }
    }

    /// images: `B × [side, side, 3]` u8 of any one side → tokens `[B, Np, D]`, the grid of
    /// [`BackboneKind::grid_at`] (the policy views are 76 px, not 224). ViTs take only 224.
    pub fn embed_sized(&self, images: &[Image<u8>]) -> Result<Tokens> {
        let side = images.first().map_or(INPUT_SIZE, |i| i.height());
        match &self.model {
            Model::Cnn(cnn) if side != INPUT_SIZE => {
                let pixels = preprocess::to_nhwc_sized(images, side, &self.kind.normalization())?;
                let batch = images.len();
                let (patches, h, w) = cnn.tokens(&pixels, batch, side, side);
                Ok(Tokens {
                    batch,
                    grid: (h, w),
                    dim: efficientnet::TOKEN_DIM,
                    patches,
                    cls: None,
                })
            }
            _ => self.embed(images),
        }
    }

    /// ImageNet logits `[B, 1000]` (EfficientNet only: the proof that its weights load right).
    pub fn classify(&self, images: &[Image<u8>]) -> Result<Vec<f32>> {
        match &self.model {
            Model::Cnn(cnn) => {
                let pixels = preprocess::to_nhwc(images, &self.kind.normalization())?;
                Ok(cnn.classify(&pixels, images.len(), INPUT_SIZE, INPUT_SIZE))
            }
            Model::Vit(_) => Err(VisionError::input(
                self.kind.name(),
                "has no classifier head",
            )),
        }
    }
}
