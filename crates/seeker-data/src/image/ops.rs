//! Image geometry and normalisation of the Seeker pipeline: frames are stored at 240x240,
//! randomly cropped to 224x224 in training and center-cropped at evaluation (torchvision
//! `RandomCrop` / `CenterCrop`), regions of interest are cut out and resized with
//! [`crop_resize`], and encoder inputs are ImageNet-normalised and laid out planar (CHW).
//!
//! Bilinear resampling follows PyTorch `F.interpolate(mode="bilinear",
//! align_corners=False, antialias=False)`: output index `j` samples source coordinate
//! `(j + 0.5) * in / out - 0.5`, negative coordinates are clamped to 0 and the upper
//! neighbour index to `in - 1`. Downsampling therefore does not low-pass filter.

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::{round_u8, Image, ImageError, Result};

/// Per-channel RGB mean of ImageNet, for [`imagenet_normalize`] (values in [0, 1]).
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// Per-channel RGB standard deviation of ImageNet, for [`imagenet_normalize`].
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// Top-left corner (row `top`, column `left`) of a crop window, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct CropOrigin {
    pub top: usize,
    pub left: usize,
}

/// Copies the `height x width` window whose top-left pixel is (`top`, `left`).
/// Errors if the window is empty or reaches outside the image.
pub fn crop<T: Copy>(
    img: &Image<T>,
    top: usize,
    left: usize,
    height: usize,
    width: usize,
) -> Result<Image<T>> {
    nonzero("crop", height, width)?;
    let fits = |start: usize, len: usize, limit: usize| {
        start.checked_add(len).is_some_and(|end| end <= limit)
    };
    if !fits(top, height, img.height()) || !fits(left, width, img.width()) {
        return Err(ImageError::CropOutOfBounds {
            crop_height: height,
            crop_width: width,
            top,
            left,
            height: img.height(),
            width: img.width(),
        });
    }
    let channels = img.channels();
    let row_len = width * channels;
    let mut data = Vec::with_capacity(height * row_len);
    for y in top..top + height {
        let start = (y * img.width() + left) * channels;
        data.extend_from_slice(&img.data()[start..start + row_len]);
    }
    Ok(Image {
        height,
        width,
        channels,
        data,
    })
}

/// The image mirrored left–right (MirrorAug's flip: column `x` becomes `width − 1 − x`).
pub fn flip_horizontal<T: Copy>(img: &Image<T>) -> Image<T> {
    let (w, c) = (img.width(), img.channels());
    let mut data = Vec::with_capacity(img.data().len());
    for row in img.data().chunks_exact((w * c).max(1)) {
        for x in (0..w).rev() {
            data.extend_from_slice(&row[x * c..(x + 1) * c]);
        }
    }
    Image {
        height: img.height(),
        width: w,
        channels: c,
        data,
    }
}

/// Origin of the centered `height x width` crop of an `img_height x img_width` image, as
/// torchvision computes it: `top = int(round((img_height - height) / 2.0))` with Python's
/// round-half-to-even, and the same for `left`. An even margin splits exactly
/// (240 -> 224: margin 16, top 8); an odd margin `2k + 1` gives `k` if `k` is even and
/// `k + 1` if `k` is odd (margin 17 -> 8, margin 19 -> 10).
pub fn center_crop_origin(
    img_height: usize,
    img_width: usize,
    height: usize,
    width: usize,
) -> Result<CropOrigin> {
    check_crop_size(img_height, img_width, height, width)?;
    Ok(CropOrigin {
        top: half_round_even(img_height - height),
        left: half_round_even(img_width - width),
    })
}

/// The centered `height x width` crop (origin from [`center_crop_origin`]).
pub fn center_crop<T: Copy>(img: &Image<T>, height: usize, width: usize) -> Result<Image<T>> {
    let o = center_crop_origin(img.height(), img.width(), height, width)?;
    crop(img, o.top, o.left, height, width)
}

/// A uniformly random origin for a `height x width` crop, as torchvision `RandomCrop`:
/// `top` uniform in `0..=img_height - height`, then `left` uniform in `0..=img_width - width`.
/// Use it to crop several aligned views or frames at the same place.
pub fn random_crop_origin<R: Rng + ?Sized>(
    img_height: usize,
    img_width: usize,
    height: usize,
    width: usize,
    rng: &mut R,
) -> Result<CropOrigin> {
    check_crop_size(img_height, img_width, height, width)?;
    let top = rng.random_range(0..=img_height - height);
    let left = rng.random_range(0..=img_width - width);
    Ok(CropOrigin { top, left })
}

/// A random `height x width` crop (origin from [`random_crop_origin`]) and where it was taken.
pub fn random_crop<T: Copy, R: Rng + ?Sized>(
    img: &Image<T>,
    height: usize,
    width: usize,
    rng: &mut R,
) -> Result<(Image<T>, CropOrigin)> {
    let o = random_crop_origin(img.height(), img.width(), height, width, rng)?;
    Ok((crop(img, o.top, o.left, height, width)?, o))
}

/// Bilinear resize to `out_height x out_width` with PyTorch `align_corners=False`
/// semantics (see the module docs). Same size returns an equal copy.
pub fn resize_bilinear(
    img: &Image<f32>,
    out_height: usize,
    out_width: usize,
) -> Result<Image<f32>> {
    resize_with(img, out_height, out_width, |v| v, |v| v)
}

/// [`resize_bilinear`] for bytes: computed in f32 on the 0..=255 values, then rounded half
/// away from zero and clamped to 0..=255.
pub fn resize_bilinear_u8(
    img: &Image<u8>,
    out_height: usize,
    out_width: usize,
) -> Result<Image<u8>> {
    resize_with(img, out_height, out_width, f32::from, round_u8)
}

/// An axis-aligned box in pixel coordinates: `x` is the column, `y` the row, and the max
/// edges are exclusive, so the whole `W x H` image is `(0, 0, W, H)` and pixel (row `r`,
/// column `c`) covers `[c, c + 1) x [r, r + 1)` with its centre at `(c + 0.5, r + 0.5)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct BoxPx {
    pub x_min: f32,
    pub y_min: f32,
    pub x_max: f32,
    pub y_max: f32,
}

impl BoxPx {
    /// A box from its edges (not validated; [`crop_resize`] checks it).
    pub fn new(x_min: f32, y_min: f32, x_max: f32, y_max: f32) -> Self {
        Self {
            x_min,
            y_min,
            x_max,
            y_max,
        }
    }

    /// The box covering a whole `width x height` image: `(0, 0, width, height)`.
    pub fn full(width: usize, height: usize) -> Self {
        Self::new(0.0, 0.0, width as f32, height as f32)
    }

    /// `x_max - x_min` (negative for an inverted box).
    pub fn width(&self) -> f32 {
        self.x_max - self.x_min
    }

    /// `y_max - y_min` (negative for an inverted box).
    pub fn height(&self) -> f32 {
        self.y_max - self.y_min
    }

    /// Area in square pixels; 0 for an empty or inverted box.
    pub fn area(&self) -> f32 {
        self.width().max(0.0) * self.height().max(0.0)
    }

    /// The smallest box holding both (e.g. a held object and its target).
    pub fn union(&self, other: &BoxPx) -> BoxPx {
        BoxPx::new(
            self.x_min.min(other.x_min),
            self.y_min.min(other.y_min),
            self.x_max.max(other.x_max),
            self.y_max.max(other.y_max),
        )
    }

    /// Intersection over union with `other`, in [0, 1]; 0 when the union is empty.
    pub fn iou(&self, other: &BoxPx) -> f32 {
        let inter = BoxPx::new(
            self.x_min.max(other.x_min),
            self.y_min.max(other.y_min),
            self.x_max.min(other.x_max),
            self.y_max.min(other.y_max),
        )
        .area();
        let union = self.area() + other.area() - inter;
        if union > 0.0 {
            inter / union
        } else {
            0.0
        }
    }

    /// Whether the point lies inside, min edges included and max edges excluded.
    pub fn contains_point(&self, x: f32, y: f32) -> bool {
        self.x_min <= x && x < self.x_max && self.y_min <= y && y < self.y_max
    }

    /// The box with every edge clamped into a `width x height` image, `[0, width] x [0, height]`
    /// (a box fully outside becomes empty).
    pub fn clip_to(&self, width: usize, height: usize) -> BoxPx {
        let (w, h) = (width as f32, height as f32);
        BoxPx::new(
            self.x_min.clamp(0.0, w),
            self.y_min.clamp(0.0, h),
            self.x_max.clamp(0.0, w),
            self.y_max.clamp(0.0, h),
        )
    }

    fn validate(&self) -> Result<()> {
        let reason = if ![self.x_min, self.y_min, self.x_max, self.y_max]
            .iter()
            .all(|v| v.is_finite())
        {
            "coordinates must be finite"
        } else if self.width() <= 0.0 || self.height() <= 0.0 {
            "width and height must be positive"
        } else {
            return Ok(());
        };
        Err(ImageError::InvalidBox {
            x_min: self.x_min,
            y_min: self.y_min,
            x_max: self.x_max,
            y_max: self.y_max,
            reason,
        })
    }
}

/// Cuts `bbox` out of the image and resizes it to `out_height x out_width` in one bilinear
/// pass, with the half-pixel convention of [`resize_bilinear`] inside the box:
/// `src_x = x_min + (j + 0.5) * (box_width / out_width) - 0.5` (same for y), clamped to
/// `[0, W - 1]`, so parts of the box outside the image replicate the border. The full-image
/// box gives exactly [`resize_bilinear`]. Errors on a non-finite or empty box.
pub fn crop_resize(
    img: &Image<f32>,
    bbox: &BoxPx,
    out_height: usize,
    out_width: usize,
) -> Result<Image<f32>> {
    crop_resize_with(img, bbox, out_height, out_width, |v| v, |v| v)
}

/// [`crop_resize`] for bytes: computed in f32, rounded half away from zero, clamped.
pub fn crop_resize_u8(
    img: &Image<u8>,
    bbox: &BoxPx,
    out_height: usize,
    out_width: usize,
) -> Result<Image<u8>> {
    crop_resize_with(img, bbox, out_height, out_width, f32::from, round_u8)
}

/// ImageNet normalisation in place, `(x - IMAGENET_MEAN[c]) / IMAGENET_STD[c]` per channel,
/// for RGB images with values in [0, 1] (torchvision `Normalize`). Errors unless 3 channels.
pub fn imagenet_normalize(img: &mut Image<f32>) -> Result<()> {
    if img.channels() != 3 {
        return Err(ImageError::ChannelCount {
            op: "imagenet_normalize",
            expected: "3",
            found: img.channels(),
        });
    }
    for px in img.data_mut().chunks_exact_mut(3) {
        for ((v, mean), std) in px.iter_mut().zip(IMAGENET_MEAN).zip(IMAGENET_STD) {
            *v = (*v - mean) / std;
        }
    }
    Ok(())
}

/// The image in planar CHW order, as networks take it: element `(c, y, x)` is at
/// `(c * height + y) * width + x`.
pub fn to_chw<T: Copy>(img: &Image<T>) -> Vec<T> {
    let channels = img.channels();
    (0..channels)
        .flat_map(|c| img.data().iter().skip(c).step_by(channels).copied())
        .collect()
}

/// Round-half-to-even of `margin / 2`, i.e. Python's `round(margin / 2.0)`.
fn half_round_even(margin: usize) -> usize {
    let k = margin / 2;
    if margin % 2 == 1 && k % 2 == 1 {
        k + 1
    } else {
        k
    }
}

fn nonzero(what: &'static str, height: usize, width: usize) -> Result<()> {
    if height == 0 || width == 0 {
        return Err(ImageError::ZeroSize {
            what,
            height,
            width,
        });
    }
    Ok(())
}

fn check_crop_size(img_height: usize, img_width: usize, height: usize, width: usize) -> Result<()> {
    nonzero("crop", height, width)?;
    if height > img_height || width > img_width {
        return Err(ImageError::CropTooLarge {
            crop_height: height,
            crop_width: width,
            height: img_height,
            width: img_width,
        });
    }
    Ok(())
}

fn resize_with<T: Copy, U>(
    img: &Image<T>,
    out_height: usize,
    out_width: usize,
    load: impl Fn(T) -> f32,
    store: impl Fn(f32) -> U,
) -> Result<Image<U>> {
    nonzero("resize", out_height, out_width)?;
    if (out_height, out_width) == (img.height(), img.width()) {
        return Ok(img.map(|&v| store(load(v))));
    }
    let ys = taps(
        img.height(),
        out_height,
        0.0,
        img.height() as f32 / out_height as f32,
    );
    let xs = taps(
        img.width(),
        out_width,
        0.0,
        img.width() as f32 / out_width as f32,
    );
    Ok(resample(img, &ys, &xs, load, store))
}

fn crop_resize_with<T: Copy, U>(
    img: &Image<T>,
    bbox: &BoxPx,
    out_height: usize,
    out_width: usize,
    load: impl Fn(T) -> f32,
    store: impl Fn(f32) -> U,
) -> Result<Image<U>> {
    bbox.validate()?;
    nonzero("crop_resize output", out_height, out_width)?;
    let ys = taps(
        img.height(),
        out_height,
        bbox.y_min,
        bbox.height() / out_height as f32,
    );
    let xs = taps(
        img.width(),
        out_width,
        bbox.x_min,
        bbox.width() / out_width as f32,
    );
    Ok(resample(img, &ys, &xs, load, store))
}

/// The two source neighbours of one output index along one axis and their weights.
#[derive(Debug, Clone, Copy)]
struct Tap {
    i0: usize,
    i1: usize,
    w0: f32,
    w1: f32,
}

/// Taps for `out_len` samples at `start + (j + 0.5) * scale - 0.5` over `in_len` pixels.
/// Mirrors PyTorch: the coordinate is clamped at 0, `i0 = floor`, `i1 = min(i0 + 1, in - 1)`,
/// `w1 = src - i0`. Coordinates past the last pixel (only possible for boxes reaching
/// outside the image) clamp to it: `i0 = i1 = in - 1` with `w1` capped at 1.
fn taps(in_len: usize, out_len: usize, start: f32, scale: f32) -> Vec<Tap> {
    let last = in_len - 1;
    (0..out_len)
        .map(|j| {
            let src = (start + scale * (j as f32 + 0.5) - 0.5).max(0.0);
            // `as` floors a non-negative float and saturates huge ones.
            let i0 = (src as usize).min(last);
            let i1 = (i0 + 1).min(last);
            let w1 = (src - i0 as f32).min(1.0);
            Tap {
                i0,
                i1,
                w0: 1.0 - w1,
                w1,
            }
        })
        .collect()
}

fn resample<T: Copy, U>(
    img: &Image<T>,
    ys: &[Tap],
    xs: &[Tap],
    load: impl Fn(T) -> f32,
    store: impl Fn(f32) -> U,
) -> Image<U> {
    let (width, channels) = (img.width(), img.channels());
    let data = img.data();
    let at = |y: usize, x: usize, c: usize| load(data[(y * width + x) * channels + c]);
    let mut out = Vec::with_capacity(ys.len() * xs.len() * channels);
    for ty in ys {
        for tx in xs {
            for c in 0..channels {
                let upper = tx.w0 * at(ty.i0, tx.i0, c) + tx.w1 * at(ty.i0, tx.i1, c);
                let lower = tx.w0 * at(ty.i1, tx.i0, c) + tx.w1 * at(ty.i1, tx.i1, c);
                out.push(store(ty.w0 * upper + ty.w1 * lower));
            }
        }
    }
    Image {
        height: ys.len(),
        width: xs.len(),
        channels,
        data: out,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// One-channel image from rows.
    fn gray(rows: &[&[f32]]) -> Image<f32> {
        let data: Vec<f32> = rows.iter().flat_map(|r| r.iter().copied()).collect();
        Image::new(rows.len(), rows[0].len(), 1, data).unwrap()
    }

    /// `h x w` RGB bytes whose pixel (y, x) is (y, x, 7).
    fn coords(h: usize, w: usize) -> Image<u8> {
        let data = (0..h)
            .flat_map(|y| (0..w).flat_map(move |x| [y as u8, x as u8, 7]))
            .collect();
        Image::new(h, w, 3, data).unwrap()
    }

    fn assert_close(actual: &[f32], expected: &[f32]) {
        assert_eq!(actual.len(), expected.len());
        for (i, (a, e)) in actual.iter().zip(expected).enumerate() {
            assert!(
                (a - e).abs() < 1e-6,
                "value {i}: {a} != {e}\nactual {actual:?}"
            );
        }
    }

    #[test]
    fn a_flip_mirrors_columns_and_twice_is_the_identity() {
        let img = Image::new(2, 3, 2, (0u8..12).collect()).unwrap();
        let f = flip_horizontal(&img);
        assert_eq!(f.data(), &[4, 5, 2, 3, 0, 1, 10, 11, 8, 9, 6, 7]);
        assert_eq!(flip_horizontal(&f), img);
    }

    #[test]
    fn crop_copies_the_window_and_rejects_overflow() {
        let img = coords(5, 6);
        let c = crop(&img, 1, 2, 3, 4).unwrap();
        assert_eq!(c.shape(), (3, 4, 3));
        assert_eq!(c.pixel(0, 0), Some(&[1, 2, 7][..]));
        assert_eq!(c.pixel(2, 3), Some(&[3, 5, 7][..]));
        assert_eq!(crop(&img, 0, 0, 5, 6).unwrap(), img);

        let err = crop(&coords(240, 240), 20, 0, 224, 224).unwrap_err();
        assert_eq!(
            err.to_string(),
            "crop 224x224 at (top 20, left 0) does not fit in a 240x240 image"
        );
        assert!(crop(&img, 0, 3, 1, 4).is_err());
        assert!(crop(&img, usize::MAX, 0, 1, 1).is_err());
        assert!(matches!(
            crop(&img, 0, 0, 0, 1),
            Err(ImageError::ZeroSize { .. })
        ));
    }

    #[test]
    fn center_crop_uses_round_half_to_even() {
        let big = coords(240, 240);
        let c = center_crop(&big, 224, 224).unwrap();
        assert_eq!(c.pixel(0, 0), Some(&[8, 8, 7][..]));
        assert_eq!(c.pixel(223, 223), Some(&[231, 231, 7][..]));

        // Margins 17 (k = 8, even -> 8) and 19 (k = 9, odd -> 10).
        let odd = coords(41, 43);
        let c = center_crop(&odd, 24, 24).unwrap();
        assert_eq!(c.pixel(0, 0), Some(&[8, 10, 7][..]));
        assert_eq!(
            center_crop_origin(4, 5, 3, 3).unwrap(),
            CropOrigin { top: 0, left: 1 }
        );
        assert_eq!(
            center_crop_origin(6, 3, 3, 3).unwrap(),
            CropOrigin { top: 2, left: 0 }
        );

        let err = center_crop(&odd, 42, 10).unwrap_err();
        assert_eq!(err.to_string(), "crop 42x10 is larger than the 41x43 image");
    }

    #[test]
    fn random_crop_is_seeded_uniform_and_inside() {
        let img = coords(12, 10);
        let draw = |seed| random_crop(&img, 8, 8, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap();
        assert_eq!(draw(3), draw(3));

        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let (mut tops, mut lefts) = ([0usize; 5], [0usize; 3]);
        for _ in 0..600 {
            let (c, o) = random_crop(&img, 8, 8, &mut rng).unwrap();
            assert!(o.top <= 4 && o.left <= 2, "{o:?}");
            assert_eq!(c.pixel(0, 0), Some(&[o.top as u8, o.left as u8, 7][..]));
            tops[o.top] += 1;
            lefts[o.left] += 1;
        }
        // Every origin, extremes included, is drawn roughly uniformly (expected 120 and 200).
        assert!(tops.iter().all(|&n| (70..170).contains(&n)), "{tops:?}");
        assert!(lefts.iter().all(|&n| (140..260).contains(&n)), "{lefts:?}");

        let o = random_crop_origin(224, 224, 224, 224, &mut rng).unwrap();
        assert_eq!(o, CropOrigin { top: 0, left: 0 });
        assert!(matches!(
            random_crop_origin(10, 10, 11, 5, &mut rng),
            Err(ImageError::CropTooLarge { .. })
        ));
    }

    #[test]
    fn resize_upsample_matches_pytorch_formula() {
        // in 2 -> out 4, scale 0.5: src = 0.5 j - 0.25 -> 0 (clamped), 0.25, 0.75, 1.25
        // (i0 = i1 = 1), so a row [a, b] becomes [a, 0.75a + 0.25b, 0.25a + 0.75b, b].
        let out = resize_bilinear(&gray(&[&[0.0, 1.0], &[2.0, 3.0]]), 4, 4).unwrap();
        #[rustfmt::skip]
        let expected = [
            0.0, 0.25, 0.75, 1.0,
            0.5, 0.75, 1.25, 1.5,
            1.5, 1.75, 2.25, 2.5,
            2.0, 2.25, 2.75, 3.0,
        ];
        assert_close(out.data(), &expected);
    }

    #[test]
    fn resize_downsample_and_non_integer_ratio() {
        // in 4 -> out 2, scale 2: src = 0.5 and 2.5, the mean of each 2x2 block's centre.
        let ramp = gray(&[
            &[0.0, 1.0, 2.0, 3.0],
            &[4.0, 5.0, 6.0, 7.0],
            &[8.0, 9.0, 10.0, 11.0],
            &[12.0, 13.0, 14.0, 15.0],
        ]);
        let out = resize_bilinear(&ramp, 2, 2).unwrap();
        assert_close(out.data(), &[2.5, 4.5, 10.5, 12.5]);

        // 3 -> 2 wide, one row [0, 3, 6]: scale 1.5, src = 0.25 and 1.75 -> 0.75 and 5.25.
        let out = resize_bilinear(&gray(&[&[0.0, 3.0, 6.0]]), 1, 2).unwrap();
        assert_close(out.data(), &[0.75, 5.25]);
        assert_eq!(resize_bilinear(&ramp, 4, 4).unwrap(), ramp);
        assert!(matches!(
            resize_bilinear(&ramp, 0, 2),
            Err(ImageError::ZeroSize { .. })
        ));
    }

    #[test]
    fn resize_u8_rounds_half_away_from_zero() {
        // [0, 1] and [10, 13] to width 4: weights 0.25/0.75 give 0.25, 0.75, 10.75, 12.25.
        let img = Image::new(2, 2, 1, vec![0u8, 1, 10, 13]).unwrap();
        let out = resize_bilinear_u8(&img, 2, 4).unwrap();
        assert_eq!(out.data(), &[0, 0, 1, 1, 10, 11, 12, 13]);
        // A 0.5 tie: [0, 1] -> width 1 samples src 0.5 -> 0.5 -> 1.
        let out = resize_bilinear_u8(&Image::new(1, 2, 1, vec![0u8, 1]).unwrap(), 1, 1).unwrap();
        assert_eq!(out.data(), &[1]);
        let rgb = coords(3, 5);
        assert_eq!(resize_bilinear_u8(&rgb, 3, 5).unwrap(), rgb);
        let up = resize_bilinear_u8(&rgb, 6, 10).unwrap();
        assert!(up.data().chunks(3).all(|p| p[2] == 7));
    }

    #[test]
    fn crop_resize_full_box_equals_resize() {
        let data: Vec<f32> = (0..7 * 5 * 3)
            .map(|i| ((i * 31) % 17) as f32 / 16.0)
            .collect();
        let img = Image::new(7, 5, 3, data).unwrap();
        let full = BoxPx::full(5, 7);
        for (h, w) in [(3, 2), (14, 10), (7, 5), (4, 9), (1, 1)] {
            assert_eq!(
                crop_resize(&img, &full, h, w).unwrap(),
                resize_bilinear(&img, h, w).unwrap(),
                "{h}x{w}"
            );
        }
        let bytes = coords(9, 6);
        assert_eq!(
            crop_resize_u8(&bytes, &BoxPx::full(6, 9), 5, 4).unwrap(),
            resize_bilinear_u8(&bytes, 5, 4).unwrap()
        );
    }

    #[test]
    fn crop_resize_inner_box_and_border() {
        let ramp = gray(&[
            &[0.0, 1.0, 2.0, 3.0],
            &[4.0, 5.0, 6.0, 7.0],
            &[8.0, 9.0, 10.0, 11.0],
            &[12.0, 13.0, 14.0, 15.0],
        ]);
        // Box (1,1)-(3,3) to 2x2: scale 1, src = 1 + j -> exactly the inner pixels.
        let out = crop_resize(&ramp, &BoxPx::new(1.0, 1.0, 3.0, 3.0), 2, 2).unwrap();
        assert_eq!(out.data(), &[5.0, 6.0, 9.0, 10.0]);
        // Box (2,0)-(6,1) to 1x2: src_x = 2.5, 4.5 (-> 3), src_y = 0 -> [2.5, 3] (replicated).
        let out = crop_resize(&ramp, &BoxPx::new(2.0, 0.0, 6.0, 1.0), 1, 2).unwrap();
        assert_close(out.data(), &[2.5, 3.0]);
        // Fully left of the image: clamps to column 0.
        let out = crop_resize(&ramp, &BoxPx::new(-10.0, 3.0, -8.0, 4.0), 1, 1).unwrap();
        assert_eq!(out.data(), &[12.0]);

        for bad in [
            BoxPx::new(1.0, 1.0, 1.0, 3.0),
            BoxPx::new(1.0, 3.0, 3.0, 2.0),
            BoxPx::new(f32::NAN, 0.0, 2.0, 2.0),
            BoxPx::new(0.0, 0.0, f32::INFINITY, 2.0),
        ] {
            assert!(
                matches!(
                    crop_resize(&ramp, &bad, 2, 2),
                    Err(ImageError::InvalidBox { .. })
                ),
                "{bad:?}"
            );
        }
        let msg = crop_resize(&ramp, &BoxPx::new(1.0, 1.0, 1.0, 3.0), 2, 2)
            .unwrap_err()
            .to_string();
        assert_eq!(
            msg,
            "box (x_min 1, y_min 1, x_max 1, y_max 3) is invalid: width and height must be positive"
        );
    }

    #[test]
    fn box_geometry() {
        let a = BoxPx::new(0.0, 0.0, 4.0, 2.0);
        let b = BoxPx::new(2.0, 0.0, 6.0, 2.0);
        assert_eq!((a.width(), a.height(), a.area()), (4.0, 2.0, 8.0));
        // Intersection 4, union 12.
        assert!((a.iou(&b) - 1.0 / 3.0).abs() < 1e-6);
        assert_eq!(a.iou(&a), 1.0);
        assert_eq!(a.iou(&BoxPx::new(5.0, 5.0, 6.0, 6.0)), 0.0);
        assert_eq!(BoxPx::new(3.0, 3.0, 1.0, 1.0).area(), 0.0);
        assert!(a.contains_point(0.0, 0.0) && a.contains_point(3.99, 1.5));
        assert!(!a.contains_point(4.0, 1.0) && !a.contains_point(1.0, 2.0));
        assert_eq!(
            BoxPx::new(-3.0, 1.0, 300.0, 250.0).clip_to(240, 200),
            BoxPx::new(0.0, 1.0, 240.0, 200.0)
        );
        assert_eq!(BoxPx::full(240, 200), BoxPx::new(0.0, 0.0, 240.0, 200.0));
    }

    #[test]
    fn imagenet_normalize_and_chw() {
        let mut img = Image::new(1, 2, 3, vec![0.485, 0.456, 0.406, 1.0, 1.0, 1.0]).unwrap();
        imagenet_normalize(&mut img).unwrap();
        let expected = [0.0, 0.0, 0.0, 0.515 / 0.229, 0.544 / 0.224, 0.594 / 0.225];
        assert_close(img.data(), &expected);

        let mut gray1 = gray(&[&[0.5]]);
        let msg = imagenet_normalize(&mut gray1).unwrap_err().to_string();
        assert_eq!(msg, "imagenet_normalize needs 3 channels, the image has 1");

        // 2x2 RGB, value = 10 * pixel + channel -> planes [0,10,20,30], [1,11,..], [2,12,..].
        let data: Vec<f32> = (0..4)
            .flat_map(|p| (0..3).map(move |c| (10 * p + c) as f32))
            .collect();
        let chw = to_chw(&Image::new(2, 2, 3, data).unwrap());
        assert_eq!(
            chw,
            [0., 10., 20., 30., 1., 11., 21., 31., 2., 12., 22., 32.]
        );
    }
}
