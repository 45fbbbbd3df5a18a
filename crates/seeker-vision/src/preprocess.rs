//! From stored camera frames to the normalised input a backbone reads.
//!
//! Frames are `uint8 [H, W, 3]`. A backbone sees `224 × 224`: a 240-pixel robomimic
//! frame is centre-cropped (or cropped where a training augmentation says), any
//! other size is resized (shorter side to 224, bilinear, PyTorch semantics) and then
//! centre-cropped. Pixel values go to `[0, 1]` and are normalised with the
//! backbone's mean and standard deviation.

use seeker_data::image::{ops, Image};

use crate::error::{Result, VisionError};

/// The input side every backbone here is run at.
pub const INPUT_SIZE: usize = 224;

/// Per-channel normalisation applied after `/255`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Normalization {
    pub mean: [f32; 3],
    pub std: [f32; 3],
}

/// ImageNet statistics (DINOv2, DINOv3).
pub const IMAGENET: Normalization = Normalization {
    mean: [0.485, 0.456, 0.406],
    std: [0.229, 0.224, 0.225],
};

/// TensorFlow EfficientNet-Lite statistics: `(x·255 − 127) / 128`.
pub const TF_LITE: Normalization = Normalization {
    mean: [127.0 / 255.0; 3],
    std: [128.0 / 255.0; 3],
};

/// How a frame was brought to 224 × 224.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Fit {
    /// Already 224 × 224.
    AsIs,
    /// Centre crop of a frame at least 224 on both sides.
    CenterCrop,
    /// Shorter side resized to 224, then centre-cropped.
    ResizeThenCrop,
}

/// Bring any RGB frame to 224 × 224: as is, centre crop when both sides are ≥ 224
/// and `allow_crop`, else resize the shorter side to 224 and centre-crop.
pub fn fit_224(img: &Image<u8>, allow_crop: bool) -> Result<(Image<u8>, Fit)> {
    if img.channels() != 3 {
        return Err(VisionError::input(
            "image",
            format!("expected 3 channels (RGB), found {}", img.channels()),
        ));
    }
    let (h, w) = (img.height(), img.width());
    if h == INPUT_SIZE && w == INPUT_SIZE {
        return Ok((img.clone(), Fit::AsIs));
    }
    if allow_crop && h >= INPUT_SIZE && w >= INPUT_SIZE {
        return Ok((
            ops::center_crop(img, INPUT_SIZE, INPUT_SIZE)?,
            Fit::CenterCrop,
        ));
    }
    let (nh, nw) = if h <= w {
        (
            INPUT_SIZE,
            ((w as f64 * INPUT_SIZE as f64 / h as f64).round() as usize).max(INPUT_SIZE),
        )
    } else {
        (
            ((h as f64 * INPUT_SIZE as f64 / w as f64).round() as usize).max(INPUT_SIZE),
            INPUT_SIZE,
        )
    };
    let resized = ops::resize_bilinear_u8(img, nh, nw)?;
    Ok((
        ops::center_crop(&resized, INPUT_SIZE, INPUT_SIZE)?,
        Fit::ResizeThenCrop,
    ))
}

/// images (each `[224, 224, 3]` u8) → `[B, 3, 224, 224]` normalised, channels first.
pub fn to_nchw(images: &[Image<u8>], norm: &Normalization) -> Result<Vec<f32>> {
    let plane = INPUT_SIZE * INPUT_SIZE;
    let mut out = vec![0.0f32; images.len() * 3 * plane];
    for (b, img) in images.iter().enumerate() {
        check_224(img)?;
        let data = img.data();
        for c in 0..3 {
            let (m, s) = (norm.mean[c], norm.std[c]);
            let dst = &mut out[(b * 3 + c) * plane..(b * 3 + c + 1) * plane];
            for (i, d) in dst.iter_mut().enumerate() {
                *d = (data[i * 3 + c] as f32 / 255.0 - m) / s;
            }
        }
    }
    Ok(out)
}

/// images (each `[224, 224, 3]` u8) → `[B, 224, 224, 3]` normalised, channels last.
pub fn to_nhwc(images: &[Image<u8>], norm: &Normalization) -> Result<Vec<f32>> {
    to_nhwc_sized(images, INPUT_SIZE, norm)
}

/// images (each `[side, side, 3]` u8) → `[B, side, side, 3]` normalised, channels last.
pub fn to_nhwc_sized(images: &[Image<u8>], side: usize, norm: &Normalization) -> Result<Vec<f32>> {
    let mut out = Vec::with_capacity(images.len() * side * side * 3);
    for img in images {
        check_side(img, side)?;
        for px in img.data().chunks_exact(3) {
            for ((v, m), s) in px.iter().zip(&norm.mean).zip(&norm.std) {
                out.push((*v as f32 / 255.0 - m) / s);
            }
        }
    }
    Ok(out)
}

fn check_224(img: &Image<u8>) -> Result<()> {
    check_side(img, INPUT_SIZE)
}

fn check_side(img: &Image<u8>, side: usize) -> Result<()> {
    if img.shape() != (side, side, 3) {
        return Err(VisionError::input(
            "backbone input",
            format!(
                "expected a {side}x{side} RGB image, found {:?}",
                img.shape()
            ),
        ));
    }
    Ok(())
}
