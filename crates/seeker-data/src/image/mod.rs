//! Camera images as the Seeker paper handles them: frames are stored at 240x240, randomly
//! cropped to 224x224 for training (center-cropped at evaluation), ImageNet-normalised for
//! the encoder, and augmented with Random Overlay (Ĩ = α·I + (1−α)·I_tex, α = 0.6, p = 0.5).
//!
//! [`Image`] is a plain height x width x channels buffer, row-major with interleaved channels
//! (HWC), which is how decoders produce pixels and how the datasets store them.
//! [`ops`] holds geometry and normalisation, [`overlay`] the blending augmentations and
//! [`texture`] the texture bank they draw from. Nothing here panics on bad input: every
//! failure is an [`ImageError`] with a one-line, specific message.

pub mod crop;
pub mod ops;
pub mod overlay;
pub mod texture;

pub use crop::{Jitter, PolicyView, ViewMode, ViewOverlay};
pub use ops::{
    center_crop, center_crop_origin, crop, crop_resize, crop_resize_u8, flip_horizontal,
    imagenet_normalize, random_crop, random_crop_origin, resize_bilinear, resize_bilinear_u8,
    to_chw, BoxPx, CropOrigin, IMAGENET_MEAN, IMAGENET_STD,
};
pub use overlay::{
    blend_constant, blend_constant_f32, blend_mask, blend_mask_f32, work_mask, GuidedOverlay,
    RandomOverlay,
};
pub use texture::{TextureBank, TextureKind};

use std::fs;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Everything that can go wrong in the image module.
#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    /// `Image::new` got a buffer whose length is not `height * width * channels`.
    #[error("image data has {len} values, expected {expected} for {height}x{width}x{channels}")]
    DataLength {
        len: usize,
        expected: usize,
        height: usize,
        width: usize,
        channels: usize,
    },
    /// An image with a zero dimension, or one too large to index.
    #[error("image shape {height}x{width}x{channels} is invalid: {reason}")]
    BadShape {
        height: usize,
        width: usize,
        channels: usize,
        reason: &'static str,
    },
    /// A requested output size (crop, resize, texture) has a zero side.
    #[error("{what} size {height}x{width} must be positive")]
    ZeroSize {
        what: &'static str,
        height: usize,
        width: usize,
    },
    /// An explicit crop window reaches outside the image.
    #[error(
        "crop {crop_height}x{crop_width} at (top {top}, left {left}) does not fit in a \
         {height}x{width} image"
    )]
    CropOutOfBounds {
        crop_height: usize,
        crop_width: usize,
        top: usize,
        left: usize,
        height: usize,
        width: usize,
    },
    /// A center or random crop larger than the image.
    #[error("crop {crop_height}x{crop_width} is larger than the {height}x{width} image")]
    CropTooLarge {
        crop_height: usize,
        crop_width: usize,
        height: usize,
        width: usize,
    },
    /// A box with non-finite coordinates or a non-positive width or height.
    #[error(
        "box (x_min {x_min}, y_min {y_min}, x_max {x_max}, y_max {y_max}) is invalid: {reason}"
    )]
    InvalidBox {
        x_min: f32,
        y_min: f32,
        x_max: f32,
        y_max: f32,
        reason: &'static str,
    },
    /// An operation that needs a specific channel count got another one.
    #[error("{op} needs {expected} channels, the image has {found}")]
    ChannelCount {
        op: &'static str,
        expected: &'static str,
        found: usize,
    },
    /// Image and texture differ in channel count.
    #[error("image has {image} channels but texture has {texture}; blending needs equal channels")]
    ChannelMismatch { image: usize, texture: usize },
    /// Image and texture differ in height or width.
    #[error(
        "image is {image_height}x{image_width} but texture is {texture_height}x{texture_width}; \
         blending needs equal sizes"
    )]
    SizeMismatch {
        image_height: usize,
        image_width: usize,
        texture_height: usize,
        texture_width: usize,
    },
    /// A blend mask whose length is not `height * width`.
    #[error("mask has {len} values, expected {expected} for a {height}x{width} image")]
    MaskLength {
        len: usize,
        expected: usize,
        height: usize,
        width: usize,
    },
    /// A blend mask value outside [0, 1] (or NaN).
    #[error("mask value {value} at pixel {index} is not in [0, 1]")]
    MaskValue { index: usize, value: f32 },
    /// A numeric parameter outside its valid range.
    #[error("{name} must be {expected}, got {value}")]
    InvalidParameter {
        name: &'static str,
        expected: &'static str,
        value: f32,
    },
    /// A texture index past the end of the bank.
    #[error("texture index {index} is out of range for a bank of {len} textures")]
    TextureIndex { index: usize, len: usize },
    /// An image file that could not be opened or decoded.
    #[error("cannot read {what} {}: {err}", path.display())]
    Read {
        what: &'static str,
        path: PathBuf,
        err: ::image::ImageError,
    },
    /// A PNG that could not be encoded or written.
    #[error("cannot write PNG {}: {err}", path.display())]
    Write {
        path: PathBuf,
        err: ::image::ImageError,
    },
    /// A texture folder that could not be listed.
    #[error("cannot list texture folder {}: {err}", path.display())]
    ReadDir { path: PathBuf, err: std::io::Error },
    /// A texture folder without any usable image.
    #[error("texture folder {} has no .png/.jpg/.jpeg images", path.display())]
    EmptyTextureFolder { path: PathBuf },
    /// A texture bank built from no textures.
    #[error("a texture bank needs at least one texture")]
    EmptyBank,
}

/// Result type of the image module.
pub type Result<T, E = ImageError> = std::result::Result<T, E>;

/// A `height x width x channels` image stored row-major with interleaved channels (HWC):
/// the value of channel `c` at row `y`, column `x` is `data[(y * width + x) * channels + c]`.
///
/// All three dimensions are positive and `data.len() == height * width * channels`; the
/// constructors enforce this, so every `Image` is well formed. `u8` images hold 0..=255,
/// `f32` images usually hold [0, 1] (see [`to_f32_unit`]) or normalised values.
#[derive(Debug, Clone, PartialEq)]
pub struct Image<T> {
    height: usize,
    width: usize,
    channels: usize,
    data: Vec<T>,
}

impl<T> Image<T> {
    /// Wraps an HWC buffer; errors if a dimension is zero or `data.len() != h * w * c`.
    pub fn new(height: usize, width: usize, channels: usize, data: Vec<T>) -> Result<Self> {
        let expected = checked_len(height, width, channels)?;
        if data.len() != expected {
            return Err(ImageError::DataLength {
                len: data.len(),
                expected,
                height,
                width,
                channels,
            });
        }
        Ok(Self {
            height,
            width,
            channels,
            data,
        })
    }

    /// Number of rows.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Number of columns.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Number of interleaved channels per pixel (3 for RGB).
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// `(height, width, channels)`.
    pub fn shape(&self) -> (usize, usize, usize) {
        (self.height, self.width, self.channels)
    }

    /// The HWC buffer.
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// The HWC buffer, mutable (its length cannot change, so the shape stays valid).
    pub fn data_mut(&mut self) -> &mut [T] {
        &mut self.data
    }

    /// Gives up the image and returns its HWC buffer.
    pub fn into_data(self) -> Vec<T> {
        self.data
    }

    /// The `channels` values of pixel (`y`, `x`), or `None` outside the image.
    pub fn pixel(&self, y: usize, x: usize) -> Option<&[T]> {
        if y >= self.height || x >= self.width {
            return None;
        }
        let start = (y * self.width + x) * self.channels;
        Some(&self.data[start..start + self.channels])
    }

    /// Applies `f` to every value, keeping the shape.
    pub fn map<U>(&self, f: impl FnMut(&T) -> U) -> Image<U> {
        Image {
            height: self.height,
            width: self.width,
            channels: self.channels,
            data: self.data.iter().map(f).collect(),
        }
    }
}

impl<T: Copy> Image<T> {
    /// Channel `c` of pixel (`y`, `x`), or `None` outside the image.
    pub fn get(&self, y: usize, x: usize, c: usize) -> Option<T> {
        if c >= self.channels {
            return None;
        }
        self.pixel(y, x).map(|p| p[c])
    }
}

impl<T: Clone> Image<T> {
    /// An image with every value set to `value`; errors if a dimension is zero.
    pub fn filled(height: usize, width: usize, channels: usize, value: T) -> Result<Self> {
        let len = checked_len(height, width, channels)?;
        Self::new(height, width, channels, vec![value; len])
    }
}

impl Image<u8> {
    /// Decodes a PNG or JPEG file (format sniffed from the content) into a 3-channel RGB
    /// image; grey or RGBA files are converted (alpha is dropped).
    pub fn from_rgb_file(path: impl AsRef<Path>) -> Result<Self> {
        read_rgb(path.as_ref(), "image")
    }

    /// Writes the image as PNG (1 channel: grey, 3: RGB, 4: RGBA). The file is written under
    /// a temporary name in the same folder and then renamed over `path`, so a crash never
    /// leaves a truncated PNG behind.
    pub fn save_png(&self, path: impl AsRef<Path>) -> Result<()> {
        let path = path.as_ref();
        let color = match self.channels {
            1 => ::image::ExtendedColorType::L8,
            3 => ::image::ExtendedColorType::Rgb8,
            4 => ::image::ExtendedColorType::Rgba8,
            found => {
                return Err(ImageError::ChannelCount {
                    op: "save_png",
                    expected: "1, 3 or 4",
                    found,
                })
            }
        };
        let (Ok(width), Ok(height)) = (u32::try_from(self.width), u32::try_from(self.height))
        else {
            return Err(ImageError::BadShape {
                height: self.height,
                width: self.width,
                channels: self.channels,
                reason: "PNG sides must fit in 32 bits",
            });
        };
        let write_err = |err| ImageError::Write {
            path: path.to_path_buf(),
            err,
        };
        let io_err = |e| write_err(::image::ImageError::IoError(e));

        let as_io = |e: crate::DataError| io_err(std::io::Error::other(e.to_string()));
        let tmp = crate::atomic::TempPath::new(path).map_err(as_io)?;
        let mut out = BufWriter::new(fs::File::create(tmp.path()).map_err(io_err)?);
        ::image::ImageEncoder::write_image(
            ::image::codecs::png::PngEncoder::new(&mut out),
            &self.data,
            width,
            height,
            color,
        )
        .map_err(write_err)?;
        out.into_inner().map_err(|e| io_err(e.into_error()))?;
        // Flushed, synced and renamed into place; dropped unrenamed on any error above.
        tmp.commit().map_err(as_io)
    }
}

/// Converts 0..=255 values to [0, 1] floats (`v / 255`).
pub fn to_f32_unit(img: &Image<u8>) -> Image<f32> {
    img.map(|&v| f32::from(v) / 255.0)
}

/// Converts [0, 1] floats to bytes: `x * 255` rounded half away from zero and clamped to
/// 0..=255 (NaN becomes 0). Inverse of [`to_f32_unit`] for values it produced.
pub fn to_u8(img: &Image<f32>) -> Image<u8> {
    img.map(|&v| round_u8(v * 255.0))
}

/// Rounds a 0..=255-scale float half away from zero and clamps it into a byte (NaN -> 0).
pub(crate) fn round_u8(v: f32) -> u8 {
    // `as` saturates and maps NaN to 0.
    v.round() as u8
}

/// Reads an image file as RGB8; `what` names it in errors ("image", "texture image").
pub(crate) fn read_rgb(path: &Path, what: &'static str) -> Result<Image<u8>> {
    let read_err = |err| ImageError::Read {
        what,
        path: path.to_path_buf(),
        err,
    };
    let decoded = ::image::ImageReader::open(path)
        .and_then(|reader| reader.with_guessed_format())
        .map_err(|e| read_err(::image::ImageError::IoError(e)))?
        .decode()
        .map_err(read_err)?
        .into_rgb8();
    let (width, height) = (decoded.width() as usize, decoded.height() as usize);
    Image::new(height, width, 3, decoded.into_raw())
}

fn checked_len(height: usize, width: usize, channels: usize) -> Result<usize> {
    let bad = |reason| ImageError::BadShape {
        height,
        width,
        channels,
        reason,
    };
    if height == 0 || width == 0 || channels == 0 {
        return Err(bad("every dimension must be positive"));
    }
    height
        .checked_mul(width)
        .and_then(|n| n.checked_mul(channels))
        .ok_or_else(|| bad("too many values to address"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_checks_length_and_dimensions() {
        let err = Image::new(2, 2, 3, vec![0u8; 10]).unwrap_err();
        assert_eq!(
            err.to_string(),
            "image data has 10 values, expected 12 for 2x2x3"
        );
        assert!(matches!(
            Image::new(0, 2, 3, Vec::<u8>::new()),
            Err(ImageError::BadShape { .. })
        ));
        assert!(matches!(
            Image::filled(2, 0, 1, 0u8),
            Err(ImageError::BadShape { .. })
        ));
        assert!(matches!(
            Image::filled(usize::MAX, 2, 1, 0u8),
            Err(ImageError::BadShape { .. })
        ));
    }

    #[test]
    fn accessors_follow_hwc_layout() {
        // 2x3 image, 2 channels: value = 100*y + 10*x + c.
        let data: Vec<u16> = (0..2)
            .flat_map(|y| (0..3).flat_map(move |x| (0..2).map(move |c| 100 * y + 10 * x + c)))
            .collect();
        let img = Image::new(2, 3, 2, data).unwrap();
        assert_eq!(img.shape(), (2, 3, 2));
        assert_eq!(img.get(1, 2, 1), Some(121));
        assert_eq!(img.get(0, 1, 0), Some(10));
        assert_eq!(img.pixel(1, 0), Some(&[100, 101][..]));
        assert_eq!(img.get(2, 0, 0), None);
        assert_eq!(img.get(0, 3, 0), None);
        assert_eq!(img.get(0, 0, 2), None);
        assert_eq!(img.data()[5], 21);
        assert_eq!(img.into_data().len(), 12);
    }

    #[test]
    fn unit_conversions_round_trip_and_round_half_away() {
        let img = Image::new(1, 4, 1, vec![0u8, 1, 128, 255]).unwrap();
        let f = to_f32_unit(&img);
        assert_eq!(f.data()[3], 1.0);
        assert!((f.data()[2] - 128.0 / 255.0).abs() < 1e-7);
        assert_eq!(to_u8(&f), img);

        // 0.5/255 * 255 = 0.5 -> 1 (half away from zero); 1.5/255 -> 2; clamps; NaN -> 0.
        let f = Image::new(1, 5, 1, vec![0.5 / 255.0, 1.5 / 255.0, -0.2, 1.7, f32::NAN]).unwrap();
        assert_eq!(to_u8(&f).data(), &[1, 2, 0, 255, 0]);
    }

    #[test]
    fn png_round_trip_is_bit_exact_and_leaves_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frame.png");
        let data: Vec<u8> = (0..5 * 7 * 3).map(|i| (i * 37 % 256) as u8).collect();
        let img = Image::new(5, 7, 3, data).unwrap();
        img.save_png(&path).unwrap();
        assert_eq!(Image::from_rgb_file(&path).unwrap(), img);
        // Overwriting works and only the final file remains.
        let other = Image::filled(5, 7, 3, 9u8).unwrap();
        other.save_png(&path).unwrap();
        assert_eq!(Image::from_rgb_file(&path).unwrap(), other);
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec![std::ffi::OsString::from("frame.png")]);
    }

    #[test]
    fn file_errors_are_specific() {
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.png");
        fs::write(&bad, b"definitely not a png").unwrap();
        let msg = Image::from_rgb_file(&bad).unwrap_err().to_string();
        assert!(
            msg.starts_with(&format!("cannot read image {}: ", bad.display())),
            "{msg}"
        );

        let missing = dir.path().join("missing.png");
        let msg = Image::from_rgb_file(&missing).unwrap_err().to_string();
        assert!(
            msg.starts_with(&format!("cannot read image {}: ", missing.display())),
            "{msg}"
        );

        let two = Image::filled(2, 2, 2, 0u8).unwrap();
        assert!(matches!(
            two.save_png(dir.path().join("x.png")),
            Err(ImageError::ChannelCount { found: 2, .. })
        ));
        let nowhere = dir.path().join("no_such_dir").join("x.png");
        let msg = Image::filled(2, 2, 3, 0u8)
            .unwrap()
            .save_png(&nowhere)
            .unwrap_err()
            .to_string();
        assert!(
            msg.starts_with(&format!("cannot write PNG {}: ", nowhere.display())),
            "{msg}"
        );
    }
}
