//! Overlay augmentations of the Seeker paper. Random Overlay blends each training image with
//! a random texture, `Ĩ = α·I + (1−α)·I_tex` with α = 0.6, applied per sample with
//! probability p = 0.5, so the policy learns to ignore backgrounds. The mask-guided overlay
//! generalises the constant α to a per-pixel mask `m`: `Ĩ = m·I + (1−m)·I_tex`, keeping the
//! task-relevant region (m = 1) intact.

use std::borrow::Cow;

use rand::Rng;

use super::texture::TextureBank;
use super::{round_u8, Image, ImageError, Result};

/// `round(alpha * img + (1 - alpha) * tex)` per value (half away from zero, clamped).
/// Image and texture must have the same shape; `alpha` must be in [0, 1].
pub fn blend_constant(img: &Image<u8>, tex: &Image<u8>, alpha: f32) -> Result<Image<u8>> {
    check_unit("blend alpha", alpha)?;
    check_same_shape(img, tex)?;
    Ok(zip_map(img, tex, |i, t| {
        round_u8(alpha * f32::from(i) + (1.0 - alpha) * f32::from(t))
    }))
}

/// `alpha * img + (1 - alpha) * tex` per value for float images (no rounding or clamping).
pub fn blend_constant_f32(img: &Image<f32>, tex: &Image<f32>, alpha: f32) -> Result<Image<f32>> {
    check_unit("blend alpha", alpha)?;
    check_same_shape(img, tex)?;
    Ok(zip_map(img, tex, |i, t| alpha * i + (1.0 - alpha) * t))
}

/// Mask-guided overlay: `round(m * img + (1 - m) * tex)` where `m = mask[y * width + x]` is
/// one weight per pixel in [0, 1], shared by all channels (1 keeps the image, 0 shows the
/// texture). Errors on a shape mismatch, a mask of the wrong length or a value outside [0, 1].
pub fn blend_mask(img: &Image<u8>, tex: &Image<u8>, mask: &[f32]) -> Result<Image<u8>> {
    check_mask(img, tex, mask)?;
    Ok(mask_map(img, tex, mask, |m, i, t| {
        round_u8(m * f32::from(i) + (1.0 - m) * f32::from(t))
    }))
}

/// [`blend_mask`] for float images (no rounding or clamping).
pub fn blend_mask_f32(img: &Image<f32>, tex: &Image<f32>, mask: &[f32]) -> Result<Image<f32>> {
    check_mask(img, tex, mask)?;
    Ok(mask_map(img, tex, mask, |m, i, t| m * i + (1.0 - m) * t))
}

/// Random Overlay: with probability `prob`, blend the image with a uniformly chosen texture
/// of a [`TextureBank`] (resized to the image) at constant weight `alpha` on the image.
/// Parameters are validated at construction; the default is the paper's α = 0.6, p = 0.5.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RandomOverlay {
    alpha: f32,
    prob: f32,
}

impl Default for RandomOverlay {
    fn default() -> Self {
        Self {
            alpha: 0.6,
            prob: 0.5,
        }
    }
}

impl RandomOverlay {
    /// Errors unless `alpha` (weight of the original image) and `prob` (chance to apply per
    /// sample) are both in [0, 1].
    pub fn new(alpha: f32, prob: f32) -> Result<Self> {
        check_unit("Random Overlay alpha", alpha)?;
        check_unit("Random Overlay probability", prob)?;
        Ok(Self { alpha, prob })
    }

    /// Weight of the original image in the blend.
    pub fn alpha(&self) -> f32 {
        self.alpha
    }

    /// Probability that a sample is overlaid.
    pub fn prob(&self) -> f32 {
        self.prob
    }

    /// Draws the overlay decision for one sample: `Some(texture index)` with probability
    /// `prob`, else `None`. One Bernoulli draw, then (if applied) one uniform index draw.
    /// Use with [`RandomOverlay::apply_index`] to overlay several aligned views alike.
    pub fn sample<R: Rng + ?Sized>(&self, bank: &TextureBank, rng: &mut R) -> Option<usize> {
        if bank.is_empty() || !rng.random_bool(f64::from(self.prob)) {
            return None;
        }
        Some(rng.random_range(0..bank.len()))
    }

    /// Blends `img` (RGB) with texture `index` of the bank, fitted to the image size; `None`
    /// returns the image unchanged.
    pub fn apply_index(
        &self,
        img: &Image<u8>,
        bank: &TextureBank,
        index: Option<usize>,
    ) -> Result<Image<u8>> {
        check_rgb(img)?;
        let Some(index) = index else {
            return Ok(img.clone());
        };
        let tex = fit(bank, index, img)?;
        blend_constant(img, &tex, self.alpha)
    }

    /// Random Overlay of one RGB sample: returns the (possibly) blended image and the texture
    /// index used, `None` when the overlay was not applied (the image is then unchanged).
    /// Errors for a non-RGB image whether or not the overlay fires.
    pub fn apply<R: Rng + ?Sized>(
        &self,
        img: &Image<u8>,
        bank: &TextureBank,
        rng: &mut R,
    ) -> Result<(Image<u8>, Option<usize>)> {
        check_rgb(img)?;
        let index = self.sample(bank, rng);
        Ok((self.apply_index(img, bank, index)?, index))
    }
}

/// Mask-guided overlay, the authors' `image_augmentation` profile (`method/seeker.yaml`):
/// the ROI's patch map becomes a per-pixel weight on the image, `Ĩ = M·I + (1 − M)·I_tex`,
/// so the background is overlaid and what the ROI attends to is kept.
///
/// [`GuidedOverlay::mask`]: the map divided by its maximum, clamped to [0, 1] and upsampled
/// bilinearly (PyTorch's `align_corners = False`: cell centres at the centres of their
/// pixels). [`GuidedOverlay::apply`]: Gaussian noise of `noise_std` on the mask (never on the
/// image), clamped to [0, 1], then to `[alpha_min, alpha_max]`, then the blend. The defaults
/// are the authors': σ 0.05, M in [0.3, 0.8] (the texture keeps 20 % of the weight where the
/// ROI looks, 70 % elsewhere). A constant mask is Random Overlay.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct GuidedOverlay {
    pub noise_std: f32,
    pub alpha_min: f32,
    pub alpha_max: f32,
}

impl Default for GuidedOverlay {
    fn default() -> Self {
        Self {
            noise_std: 0.05,
            alpha_min: 0.3,
            alpha_max: 0.8,
        }
    }
}

impl GuidedOverlay {
    /// Errors unless `0 ≤ alpha_min ≤ alpha_max ≤ 1` and the noise is finite and ≥ 0.
    pub fn new(noise_std: f32, alpha_min: f32, alpha_max: f32) -> Result<Self> {
        check_unit("guided overlay alpha_min", alpha_min)?;
        check_unit("guided overlay alpha_max", alpha_max)?;
        if alpha_min > alpha_max {
            return Err(ImageError::InvalidParameter {
                name: "guided overlay alpha_min",
                expected: "at most alpha_max",
                value: alpha_min,
            });
        }
        if !noise_std.is_finite() || noise_std < 0.0 {
            return Err(ImageError::InvalidParameter {
                name: "guided overlay noise_std",
                expected: "finite and at least 0",
                value: noise_std,
            });
        }
        Ok(Self {
            noise_std,
            alpha_min,
            alpha_max,
        })
    }

    /// The mask of a `width × height` image from a `[rows, cols]` patch map (row-major):
    /// `col_of(x)` and `row_of(y)` give the grid coordinates (cell centres at integers) of the
    /// pixel centre `(x + 0.5, y + 0.5)`, and the map is sampled there bilinearly, clamped at
    /// its edges. Errors on a map of the wrong length or with a non-finite value; a map that
    /// is zero everywhere gives a zero mask.
    pub fn mask(
        map: &[f32],
        grid: [usize; 2],
        width: usize,
        height: usize,
        col_of: impl Fn(f32) -> f32,
        row_of: impl Fn(f32) -> f32,
    ) -> Result<Vec<f32>> {
        let [rows, cols] = grid;
        if rows == 0 || cols == 0 || map.len() != rows * cols {
            return Err(ImageError::MaskLength {
                len: map.len(),
                expected: rows * cols,
                height: rows,
                width: cols,
            });
        }
        if let Some(index) = map.iter().position(|v| !v.is_finite()) {
            return Err(ImageError::MaskValue {
                index,
                value: map[index],
            });
        }
        let top = map.iter().copied().fold(0.0f32, f32::max);
        let norm: Vec<f32> = map
            .iter()
            .map(|v| (v / (top + 1e-6)).clamp(0.0, 1.0))
            .collect();
        // Bilinear sampling is separable: the two cells and the weight of every column and
        // of every row, once.
        let taps = |n: usize, len: usize, of: &dyn Fn(f32) -> f32| -> Vec<(usize, usize, f32)> {
            (0..len)
                .map(|i| {
                    let g = of(i as f32 + 0.5).clamp(0.0, (n - 1) as f32);
                    let i0 = g.floor() as usize;
                    (i0.min(n - 1), (i0 + 1).min(n - 1), g - i0 as f32)
                })
                .collect()
        };
        let xs = taps(cols, width, &col_of);
        let ys = taps(rows, height, &row_of);
        let mut out = Vec::with_capacity(width * height);
        for &(r0, r1, fy) in &ys {
            let top_row = &norm[r0 * cols..(r0 + 1) * cols];
            let bottom_row = &norm[r1 * cols..(r1 + 1) * cols];
            for &(c0, c1, fx) in &xs {
                let t = top_row[c0] * (1.0 - fx) + top_row[c1] * fx;
                let b = bottom_row[c0] * (1.0 - fx) + bottom_row[c1] * fx;
                out.push((t * (1.0 - fy) + b * fy).clamp(0.0, 1.0));
            }
        }
        Ok(out)
    }

    /// Blends `img` with texture `index` of the bank (fitted to the image) under `mask` (one
    /// weight per pixel in [0, 1], from [`GuidedOverlay::mask`]), after the noise drawn from
    /// `rng` and the clamps. Errors on a non-RGB image or a mask of the wrong size.
    pub fn apply<R: Rng + ?Sized>(
        &self,
        img: &Image<u8>,
        bank: &TextureBank,
        index: usize,
        mask: &[f32],
        rng: &mut R,
    ) -> Result<Image<u8>> {
        check_rgb(img)?;
        let tex = fit(bank, index, img)?;
        let n = img.height() * img.width();
        if mask.len() != n {
            return Err(ImageError::MaskLength {
                len: mask.len(),
                expected: n,
                height: img.height(),
                width: img.width(),
            });
        }
        if let Some(i) = mask.iter().position(|m| !(0.0..=1.0).contains(m)) {
            return Err(ImageError::MaskValue {
                index: i,
                value: mask[i],
            });
        }
        // One pass: the noisy, clamped weight of a pixel and its three blended channels. The
        // noise is inverse-transform sampling at 16-bit resolution: four draws from each
        // 64-bit random word, each the N(0, 1) quantile at the middle of its 1/65 536 bin
        // (the 50 000 draws of a 224² view cost a fifth of what a polar-method draw each does).
        let table = normal_quantiles();
        let mut out = Vec::with_capacity(n * 3);
        let (src, bg) = (img.data(), tex.data());
        let (mut word, mut left) = (0u64, 0u32);
        for ((&m, i3), t3) in mask.iter().zip(src.chunks_exact(3)).zip(bg.chunks_exact(3)) {
            let w = if self.noise_std > 0.0 {
                if left == 0 {
                    word = rng.next_u64();
                    left = 4;
                }
                let z = table[(word & 0xFFFF) as usize];
                word >>= 16;
                left -= 1;
                (m + self.noise_std * z).clamp(0.0, 1.0)
            } else {
                m
            };
            let w = w.clamp(self.alpha_min, self.alpha_max);
            for (&i, &t) in i3.iter().zip(t3) {
                out.push(round_u8(w * f32::from(i) + (1.0 - w) * f32::from(t)));
            }
        }
        Image::new(img.height(), img.width(), 3, out)
    }
}

/// The standard normal's quantiles at the centres of 65 536 equal-probability bins, `Φ⁻¹((i +
/// ½) / 65 536)`: a uniform 16-bit index gives an N(0, 1) draw (inverse-transform sampling),
/// within ±4.3 σ. Built once, by Acklam's rational approximation (relative error < 1.2e-9).
fn normal_quantiles() -> &'static [f32] {
    static TABLE: std::sync::OnceLock<Vec<f32>> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        (0..65_536)
            .map(|i| inverse_normal_cdf((i as f64 + 0.5) / 65_536.0) as f32)
            .collect()
    })
}

/// `Φ⁻¹(p)` for `p` in (0, 1): P. J. Acklam's rational approximation in three regions.
fn inverse_normal_cdf(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.383_577_518_672_69e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [
        7.784695709041462e-3,
        3.224671290700398e-1,
        2.445134137142996,
        3.754408661907416,
    ];
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    const LOW: f64 = 0.02425;
    if p < LOW {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - LOW {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// The guided overlay's mask on a policy view's work image (`work_px²`, the stored
/// `frame_w × frame_h` frame resized) from one frame of an ROI file: its patch map over the
/// token grid `grid` (`roi/fused`, or the patch mask), which saw the `view = (top, left, side)`
/// crop of the stored frame (`roi/view`).
pub fn work_mask(
    map: &[f32],
    grid: &crate::roi_file::TokenGrid,
    view: [f32; 3],
    frame_w: usize,
    frame_h: usize,
    work_px: usize,
) -> Result<Vec<f32>> {
    let [top, left, side] = view;
    if side.is_nan() || side <= 0.0 || work_px == 0 {
        return Err(ImageError::InvalidParameter {
            name: "ROI view side",
            expected: "positive",
            value: side,
        });
    }
    let (sx, sy) = (
        frame_w as f32 / work_px as f32,
        frame_h as f32 / work_px as f32,
    );
    let s = grid.input_px / side;
    // work pixel → stored frame → the backbone's input → grid coordinates (cell centres at
    // integers: cell c covers offset + stride·c onwards).
    let to_grid = |i: f32| (i - grid.offset_px) / grid.stride_px - 0.5;
    GuidedOverlay::mask(
        map,
        grid.grid,
        work_px,
        work_px,
        |x| to_grid((x * sx - left) * s),
        |y| to_grid((y * sy - top) * s),
    )
}

/// The bank's texture at the image's size, borrowed when it already fits.
fn fit<'a>(bank: &'a TextureBank, index: usize, img: &Image<u8>) -> Result<Cow<'a, Image<u8>>> {
    let tex = bank.get(index).ok_or(ImageError::TextureIndex {
        index,
        len: bank.len(),
    })?;
    if (tex.height(), tex.width()) == (img.height(), img.width()) {
        Ok(Cow::Borrowed(tex))
    } else {
        bank.fitted(index, img.height(), img.width())
            .map(Cow::Owned)
    }
}

fn check_rgb(img: &Image<u8>) -> Result<()> {
    if img.channels() != 3 {
        return Err(ImageError::ChannelMismatch {
            image: img.channels(),
            texture: 3,
        });
    }
    Ok(())
}

fn check_unit(name: &'static str, value: f32) -> Result<()> {
    if !(0.0..=1.0).contains(&value) {
        return Err(ImageError::InvalidParameter {
            name,
            expected: "in [0, 1]",
            value,
        });
    }
    Ok(())
}

fn check_same_shape<T>(img: &Image<T>, tex: &Image<T>) -> Result<()> {
    if img.channels() != tex.channels() {
        return Err(ImageError::ChannelMismatch {
            image: img.channels(),
            texture: tex.channels(),
        });
    }
    if (img.height(), img.width()) != (tex.height(), tex.width()) {
        return Err(ImageError::SizeMismatch {
            image_height: img.height(),
            image_width: img.width(),
            texture_height: tex.height(),
            texture_width: tex.width(),
        });
    }
    Ok(())
}

fn check_mask<T>(img: &Image<T>, tex: &Image<T>, mask: &[f32]) -> Result<()> {
    check_same_shape(img, tex)?;
    let expected = img.height() * img.width();
    if mask.len() != expected {
        return Err(ImageError::MaskLength {
            len: mask.len(),
            expected,
            height: img.height(),
            width: img.width(),
        });
    }
    match mask.iter().position(|m| !(0.0..=1.0).contains(m)) {
        Some(index) => Err(ImageError::MaskValue {
            index,
            value: mask[index],
        }),
        None => Ok(()),
    }
}

fn zip_map<T: Copy, U>(img: &Image<T>, tex: &Image<T>, f: impl Fn(T, T) -> U) -> Image<U> {
    Image {
        height: img.height(),
        width: img.width(),
        channels: img.channels(),
        data: img
            .data()
            .iter()
            .zip(tex.data())
            .map(|(&i, &t)| f(i, t))
            .collect(),
    }
}

fn mask_map<T: Copy, U>(
    img: &Image<T>,
    tex: &Image<T>,
    mask: &[f32],
    f: impl Fn(f32, T, T) -> U,
) -> Image<U> {
    let c = img.channels();
    let data = img
        .data()
        .chunks_exact(c)
        .zip(tex.data().chunks_exact(c))
        .zip(mask)
        .flat_map(|((ip, tp), &m)| ip.iter().zip(tp).map(move |(&i, &t)| (m, i, t)))
        .map(|(m, i, t)| f(m, i, t))
        .collect();
    Image {
        height: img.height(),
        width: img.width(),
        channels: c,
        data,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn rgb(h: usize, w: usize, values: &[u8]) -> Image<u8> {
        Image::new(h, w, 3, values.to_vec()).unwrap()
    }

    fn bank() -> TextureBank {
        TextureBank::from_images(vec![
            Image::filled(2, 2, 3, 100u8).unwrap(),
            Image::filled(4, 4, 3, 0u8).unwrap(),
        ])
        .unwrap()
    }

    #[test]
    fn blend_constant_rounds_the_paper_formula() {
        // 0.6*200 + 0.4*100 = 160; 0.6*1 + 0.4*2 = 1.4 -> 1; 0.6*255 + 0.4*254 = 254.6 -> 255;
        // 0.6*0 + 0.4*255 = 102; 0.6*3 + 0.4*0 = 1.8 -> 2; 0.6*17 + 0.4*17 = 17.
        let img = rgb(1, 2, &[200, 1, 255, 0, 3, 17]);
        let tex = rgb(1, 2, &[100, 2, 254, 255, 0, 17]);
        let out = blend_constant(&img, &tex, 0.6).unwrap();
        assert_eq!(out.data(), &[160, 1, 255, 102, 2, 17]);
        assert_eq!(blend_constant(&img, &tex, 1.0).unwrap(), img);
        assert_eq!(blend_constant(&img, &tex, 0.0).unwrap(), tex);

        let f = blend_constant_f32(
            &super::super::to_f32_unit(&img),
            &super::super::to_f32_unit(&tex),
            0.25,
        )
        .unwrap();
        assert!((f.data()[0] - (0.25 * 200.0 + 0.75 * 100.0) / 255.0).abs() < 1e-6);
    }

    #[test]
    fn blend_rejects_mismatches_and_bad_alpha() {
        let img = rgb(1, 2, &[0; 6]);
        let msg = blend_constant(&img, &rgb(2, 1, &[0; 6]), 0.6)
            .unwrap_err()
            .to_string();
        assert_eq!(
            msg,
            "image is 1x2 but texture is 2x1; blending needs equal sizes"
        );
        let gray = Image::filled(1, 2, 1, 0u8).unwrap();
        let msg = blend_constant(&img, &gray, 0.6).unwrap_err().to_string();
        assert_eq!(
            msg,
            "image has 3 channels but texture has 1; blending needs equal channels"
        );
        for alpha in [-0.1, 1.5, f32::NAN] {
            assert!(matches!(
                blend_constant(&img, &img, alpha),
                Err(ImageError::InvalidParameter { .. })
            ));
        }
    }

    #[test]
    fn blend_mask_selects_per_pixel() {
        let img = rgb(1, 3, &[200, 10, 0, 200, 10, 0, 200, 10, 0]);
        let tex = rgb(1, 3, &[100, 20, 255, 100, 20, 255, 100, 20, 255]);
        assert_eq!(blend_mask(&img, &tex, &[1.0; 3]).unwrap(), img);
        assert_eq!(blend_mask(&img, &tex, &[0.0; 3]).unwrap(), tex);
        // Pixel 0 keeps the image, pixel 1 the texture, pixel 2 is 0.6/0.4 (160, 14, 102).
        let out = blend_mask(&img, &tex, &[1.0, 0.0, 0.6]).unwrap();
        assert_eq!(out.data(), &[200, 10, 0, 100, 20, 255, 160, 14, 102]);

        let msg = blend_mask(&img, &tex, &[1.0; 4]).unwrap_err().to_string();
        assert_eq!(msg, "mask has 4 values, expected 3 for a 1x3 image");
        let msg = blend_mask(&img, &tex, &[1.0, 1.2, 0.0])
            .unwrap_err()
            .to_string();
        assert_eq!(msg, "mask value 1.2 at pixel 1 is not in [0, 1]");
        assert!(blend_mask(&img, &tex, &[1.0, f32::NAN, 0.0]).is_err());
        assert!(blend_mask(&img, &rgb(3, 1, &[0; 9]), &[1.0; 3]).is_err());

        let f = blend_mask_f32(
            &img.map(|&v| f32::from(v)),
            &tex.map(|&v| f32::from(v)),
            &[0.5; 3],
        )
        .unwrap();
        assert_eq!(&f.data()[..3], &[150.0, 15.0, 127.5]);
    }

    #[test]
    fn random_overlay_validates_parameters() {
        let d = RandomOverlay::default();
        assert_eq!((d.alpha(), d.prob()), (0.6, 0.5));
        assert_eq!(RandomOverlay::new(0.6, 0.5).unwrap(), d);
        let msg = RandomOverlay::new(1.2, 0.5).unwrap_err().to_string();
        assert!(
            msg.starts_with("Random Overlay alpha must be in [0, 1], got 1.2"),
            "{msg}"
        );
        assert!(RandomOverlay::new(0.6, -0.01).is_err());
        assert!(RandomOverlay::new(f32::NAN, 0.5).is_err());
    }

    #[test]
    fn random_overlay_probability_extremes_and_rate() {
        let bank = bank();
        let img = Image::filled(4, 4, 3, 200u8).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);

        let never = RandomOverlay::new(0.6, 0.0).unwrap();
        for _ in 0..200 {
            assert_eq!(
                never.apply(&img, &bank, &mut rng).unwrap(),
                (img.clone(), None)
            );
        }

        let always = RandomOverlay::new(0.6, 1.0).unwrap();
        let mut used = [0usize; 2];
        for _ in 0..200 {
            let (out, index) = always.apply(&img, &bank, &mut rng).unwrap();
            let index = index.expect("prob 1 always applies");
            used[index] += 1;
            // Texture 0 (100, upsampled from 2x2) gives 160; texture 1 (0) gives 120.
            let expected = [160u8, 120][index];
            assert!(out.data().iter().all(|&v| v == expected), "texture {index}");
        }
        assert!(used.iter().all(|&n| n > 60), "{used:?}");

        let half = RandomOverlay::default();
        let applied = (0..2000)
            .filter(|_| half.apply(&img, &bank, &mut rng).unwrap().1.is_some())
            .count();
        assert!((900..=1100).contains(&applied), "{applied} of 2000");
    }

    #[test]
    fn random_overlay_is_seeded_and_rejects_grey_images() {
        let bank = bank();
        let img = Image::filled(3, 5, 3, 50u8).unwrap();
        let run = |seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            (0..20)
                .map(|_| {
                    RandomOverlay::default()
                        .apply(&img, &bank, &mut rng)
                        .unwrap()
                        .1
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(9), run(9));
        assert_ne!(run(9), run(10));

        let gray = Image::filled(4, 4, 1, 0u8).unwrap();
        let never = RandomOverlay::new(0.6, 0.0).unwrap();
        let err = never
            .apply(&gray, &bank, &mut ChaCha8Rng::seed_from_u64(0))
            .unwrap_err();
        assert!(matches!(
            err,
            ImageError::ChannelMismatch {
                image: 1,
                texture: 3
            }
        ));
        let err = RandomOverlay::default()
            .apply_index(&img, &bank, Some(2))
            .unwrap_err();
        assert_eq!(
            err.to_string(),
            "texture index 2 is out of range for a bank of 2 textures"
        );
    }

    #[test]
    fn the_guided_mask_is_the_map_over_its_max_upsampled_bilinearly() {
        // A 2 × 2 map upsampled to 4 × 4 with cell centres at pixel 1 and 3 (scale 2): grid
        // coordinate g = (x + 0.5) / 2 − 0.5, as PyTorch's bilinear with align_corners False.
        let map = [0.0, 2.0, 4.0, 8.0];
        let half = |v: f32| v / 2.0 - 0.5;
        let m = GuidedOverlay::mask(&map, [2, 2], 4, 4, half, half).unwrap();
        let want = |r: f32, c: f32| {
            let n = [0.0, 0.25, 0.5, 1.0];
            let (c, r) = (c.clamp(0.0, 1.0), r.clamp(0.0, 1.0));
            let top = n[0] * (1.0 - c) + n[1] * c;
            let bottom = n[2] * (1.0 - c) + n[3] * c;
            top * (1.0 - r) + bottom * r
        };
        for y in 0..4 {
            for x in 0..4 {
                let g = |v: usize| (v as f32 + 0.5) / 2.0 - 0.5;
                let got = m[y * 4 + x];
                assert!((got - want(g(y), g(x))).abs() < 1e-5, "({x}, {y}): {got}");
            }
        }
        assert!((m[15] - 1.0).abs() < 1e-5 && m[0].abs() < 1e-6);
        assert!(GuidedOverlay::mask(&[1.0; 3], [2, 2], 4, 4, half, half).is_err());
        assert!(GuidedOverlay::mask(&[f32::NAN; 4], [2, 2], 4, 4, half, half).is_err());
    }

    #[test]
    fn the_guided_blend_keeps_what_the_roi_sees_and_clamps_its_weights() {
        let img = Image::filled(1, 2, 3, 200u8).unwrap();
        let bank = TextureBank::from_images(vec![Image::filled(1, 2, 3, 0u8).unwrap()]).unwrap();
        let g = GuidedOverlay::new(0.0, 0.3, 0.8).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        // Mask 1 → 0.8 of the image; mask 0 → 0.3.
        let out = g.apply(&img, &bank, 0, &[1.0, 0.0], &mut rng).unwrap();
        assert_eq!(out.data(), &[160, 160, 160, 60, 60, 60]);
        // With noise the weights stay in [0.3, 0.8] and vary.
        let img = Image::filled(64, 64, 3, 200u8).unwrap();
        let bank = TextureBank::from_images(vec![Image::filled(8, 8, 3, 0u8).unwrap()]).unwrap();
        let noisy = GuidedOverlay::default();
        let out = noisy
            .apply(&img, &bank, 0, &vec![0.55; 64 * 64], &mut rng)
            .unwrap();
        let v: Vec<u8> = out.data().iter().step_by(3).copied().collect();
        assert!(v.iter().all(|&x| (60..=160).contains(&x)));
        let mean = v.iter().map(|&x| x as f32).sum::<f32>() / v.len() as f32;
        assert!((mean - 110.0).abs() < 1.5, "{mean}");
        let sd =
            (v.iter().map(|&x| (x as f32 - mean).powi(2)).sum::<f32>() / v.len() as f32).sqrt();
        assert!((sd - 10.0).abs() < 1.5, "σ 0.05 of 200: {sd}");
        assert!(GuidedOverlay::new(0.05, 0.9, 0.8).is_err());
        assert!(GuidedOverlay::new(-1.0, 0.3, 0.8).is_err());
    }

    #[test]
    fn the_work_mask_follows_the_map_through_the_view_crop() {
        // A 14 × 14 EfficientNet-style grid (stride 16, offset 7.5) over the 224 centre crop
        // of a 240 frame; one hot cell at (row 3, col 10): its centre sits at input pixel
        // (10.5·16 + 7.5, 3.5·16 + 7.5) = (175.5, 63.5), frame pixel (183.5, 71.5), work pixel
        // (171.27, 66.73) at 224.
        let grid = crate::roi_file::TokenGrid {
            grid: [14, 14],
            stride_px: 16.0,
            offset_px: 7.5,
            input_px: 224.0,
        };
        let mut map = vec![0.0f32; 196];
        map[3 * 14 + 10] = 0.5;
        let m = work_mask(&map, &grid, [8.0, 8.0, 224.0], 240, 240, 224).unwrap();
        let (i, top) = m.iter().enumerate().fold(
            (0, 0.0),
            |(bi, bv), (i, &v)| if v > bv { (i, v) } else { (bi, bv) },
        );
        let (x, y) = ((i % 224) as f32 + 0.5, (i / 224) as f32 + 0.5);
        assert!(
            (x - 171.27).abs() <= 1.0 && (y - 66.73).abs() <= 1.0,
            "peak at ({x}, {y})"
        );
        assert!(top > 0.95, "the map's maximum maps to 1: {top}");
        assert!(m[0] == 0.0 && m[223 * 224] == 0.0);
        assert!(work_mask(&map, &grid, [0.0, 0.0, 0.0], 240, 240, 224).is_err());
    }

    #[test]
    fn the_noise_table_is_the_standard_normal() {
        let t = normal_quantiles();
        assert_eq!(t.len(), 65_536);
        let mean = t.iter().map(|&z| f64::from(z)).sum::<f64>() / 65_536.0;
        let var = t.iter().map(|&z| f64::from(z).powi(2)).sum::<f64>() / 65_536.0;
        assert!(
            mean.abs() < 1e-6 && (var - 1.0).abs() < 2e-3,
            "{mean} {var}"
        );
        // Known quantiles: Φ⁻¹(0.975) = 1.959964, Φ⁻¹(0.5) = 0, Φ⁻¹(0.001) = −3.090232.
        assert!((inverse_normal_cdf(0.975) - 1.959_964).abs() < 1e-6);
        assert!(inverse_normal_cdf(0.5).abs() < 1e-12);
        assert!((inverse_normal_cdf(0.001) + 3.090_232).abs() < 1e-6);
        assert!(t.windows(2).all(|w| w[0] <= w[1]), "increasing");
    }
}
