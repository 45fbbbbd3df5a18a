//! The texture bank `I_tex` that Seeker's Random Overlay draws from: either a folder of
//! texture photographs or, when none is available, deterministic procedural textures
//! (stripes, checks, noise and colour blobs) that give the same "ignore the background"
//! pressure. Textures are RGB and resized to each image on use.

use std::f32::consts::PI;
use std::fmt;
use std::fs;
use std::path::Path;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::ops::resize_bilinear_u8;
use super::{read_rgb, round_u8, Image, ImageError, Result};

/// Smallest side accepted by [`TextureBank::procedural`] and [`TextureKind::generate`].
pub const MIN_PROCEDURAL_SIZE: usize = 8;

/// The four families of procedural texture, generated in this order, cyclically.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TextureKind {
    /// Soft (cosine-profile) stripes between two colours, random angle, period and phase.
    Stripes,
    /// A two-colour checkerboard with a random cell size and offset.
    Checks,
    /// Random colour noise, per pixel or on a coarser grid (blocky or bilinearly smoothed).
    Noise,
    /// Two to four filled, rotated ellipses of random colours on a random background.
    Blobs,
}

impl TextureKind {
    /// All kinds, in the order [`TextureBank::procedural`] cycles through them.
    pub const ALL: [TextureKind; 4] = [Self::Stripes, Self::Checks, Self::Noise, Self::Blobs];

    /// Lower-case name, used in texture labels ("stripes", "checks", "noise", "blobs").
    pub fn name(self) -> &'static str {
        match self {
            Self::Stripes => "stripes",
            Self::Checks => "checks",
            Self::Noise => "noise",
            Self::Blobs => "blobs",
        }
    }

    /// A `size x size` RGB texture of this kind drawn from `rng`; errors if `size` is below
    /// [`MIN_PROCEDURAL_SIZE`]. The result is never a single flat colour.
    pub fn generate<R: Rng + ?Sized>(self, size: usize, rng: &mut R) -> Result<Image<u8>> {
        if size < MIN_PROCEDURAL_SIZE {
            return Err(ImageError::InvalidParameter {
                name: "procedural texture size",
                expected: "at least 8",
                value: size as f32,
            });
        }
        Ok(match self {
            Self::Stripes => stripes(size, rng),
            Self::Checks => checks(size, rng),
            Self::Noise => noise(size, rng)?,
            Self::Blobs => blobs(size, rng),
        })
    }
}

impl fmt::Display for TextureKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A non-empty list of RGB textures (3 channels, any size), each with a label (its file name,
/// or `"<kind>-<index>"` for procedural ones).
#[derive(Debug, Clone, PartialEq)]
pub struct TextureBank {
    textures: Vec<Image<u8>>,
    labels: Vec<String>,
}

impl TextureBank {
    /// A bank of the given RGB textures, labelled `"image-<index>"`. Errors if the list is
    /// empty or a texture is not 3-channel.
    pub fn from_images(textures: Vec<Image<u8>>) -> Result<Self> {
        if textures.is_empty() {
            return Err(ImageError::EmptyBank);
        }
        if let Some(t) = textures.iter().find(|t| t.channels() != 3) {
            return Err(ImageError::ChannelCount {
                op: "a texture bank",
                expected: "3",
                found: t.channels(),
            });
        }
        let labels = (0..textures.len()).map(|i| format!("image-{i}")).collect();
        Ok(Self { textures, labels })
    }

    /// Loads every `.png`, `.jpg` and `.jpeg` file (extension case-insensitive) directly in
    /// `dir` (not recursive) as RGB, in file-name order so the indices are reproducible.
    /// Errors if the folder cannot be listed, holds no such file, or a file cannot be decoded
    /// (the error names the file).
    pub fn from_folder(dir: impl AsRef<Path>) -> Result<Self> {
        let dir = dir.as_ref();
        let list_err = |err| ImageError::ReadDir {
            path: dir.to_path_buf(),
            err,
        };
        let mut files = Vec::new();
        for entry in fs::read_dir(dir).map_err(list_err)? {
            let path = entry.map_err(list_err)?.path();
            let is_image = path.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                ["png", "jpg", "jpeg"]
                    .iter()
                    .any(|x| e.eq_ignore_ascii_case(x))
            });
            if is_image && path.is_file() {
                files.push(path);
            }
        }
        if files.is_empty() {
            return Err(ImageError::EmptyTextureFolder {
                path: dir.to_path_buf(),
            });
        }
        files.sort_by(|a, b| a.file_name().cmp(&b.file_name()));
        let textures = files
            .iter()
            .map(|p| read_rgb(p, "texture image"))
            .collect::<Result<Vec<_>>>()?;
        let labels = files
            .iter()
            .map(|p| {
                p.file_name()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .into_owned()
            })
            .collect();
        Ok(Self { textures, labels })
    }

    /// `count` procedural `size x size` textures, kinds cycling through [`TextureKind::ALL`]
    /// (texture `i` is `ALL[i % 4]`). Texture `i` comes from a `ChaCha8Rng` seeded with
    /// `seed` on stream `i`, so the bank is deterministic and a smaller `count` gives a
    /// prefix of a larger one. Errors if `count` is 0 or `size` < [`MIN_PROCEDURAL_SIZE`].
    pub fn procedural(count: usize, size: usize, seed: u64) -> Result<Self> {
        if count == 0 {
            return Err(ImageError::EmptyBank);
        }
        let mut textures = Vec::with_capacity(count);
        let mut labels = Vec::with_capacity(count);
        for i in 0..count {
            let kind = TextureKind::ALL[i % TextureKind::ALL.len()];
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            rng.set_stream(i as u64);
            textures.push(kind.generate(size, &mut rng)?);
            labels.push(format!("{kind}-{i}"));
        }
        Ok(Self { textures, labels })
    }

    /// Number of textures.
    pub fn len(&self) -> usize {
        self.textures.len()
    }

    /// Whether the bank has no texture (never true for a constructed bank).
    pub fn is_empty(&self) -> bool {
        self.textures.is_empty()
    }

    /// Texture `index` at its own size, or `None` past the end.
    pub fn get(&self, index: usize) -> Option<&Image<u8>> {
        self.textures.get(index)
    }

    /// Label of texture `index` (file name or `"<kind>-<index>"`), or `None` past the end.
    pub fn label(&self, index: usize) -> Option<&str> {
        self.labels.get(index).map(String::as_str)
    }

    /// Texture `index` resized to `height x width` with [`resize_bilinear_u8`] (a copy when
    /// it already has that size; the aspect ratio is not preserved). Errors on a bad index or
    /// a zero size.
    pub fn fitted(&self, index: usize, height: usize, width: usize) -> Result<Image<u8>> {
        let tex = self.get(index).ok_or(ImageError::TextureIndex {
            index,
            len: self.len(),
        })?;
        resize_bilinear_u8(tex, height, width)
    }
}

type Rgb = [u8; 3];

/// A random colour that differs from `from` by at least 96 in one random channel.
fn distinct_colour<R: Rng + ?Sized>(rng: &mut R, from: Rgb) -> Rgb {
    let mut c: Rgb = rng.random();
    let k = rng.random_range(0..3);
    // A circular shift of 96..=160 moves the value by at least 96 either way.
    c[k] = ((u16::from(from[k]) + rng.random_range(96..=160u16)) % 256) as u8;
    c
}

fn from_fn(size: usize, mut f: impl FnMut(usize, usize) -> Rgb) -> Image<u8> {
    let data = (0..size)
        .flat_map(|y| (0..size).map(move |x| (y, x)))
        .flat_map(|(y, x)| f(y, x))
        .collect();
    Image {
        height: size,
        width: size,
        channels: 3,
        data,
    }
}

fn stripes<R: Rng + ?Sized>(size: usize, rng: &mut R) -> Image<u8> {
    let c0: Rgb = rng.random();
    let c1 = distinct_colour(rng, c0);
    let s = size as f32;
    let min_period = (s / 20.0).max(4.0);
    let period = rng.random_range(min_period..=(s / 4.0).max(min_period + 1.0));
    let phase = rng.random_range(0.0..period);
    let (sin, cos) = rng.random_range(0.0..PI).sin_cos();
    from_fn(size, |y, x| {
        let d = (x as f32 + 0.5) * cos + (y as f32 + 0.5) * sin + phase;
        let t = 0.5 - 0.5 * (2.0 * PI * d / period).cos();
        std::array::from_fn(|k| round_u8(f32::from(c0[k]) * (1.0 - t) + f32::from(c1[k]) * t))
    })
}

fn checks<R: Rng + ?Sized>(size: usize, rng: &mut R) -> Image<u8> {
    let c0: Rgb = rng.random();
    let c1 = distinct_colour(rng, c0);
    // At most size / 2, so every row and column shows both colours.
    let cell = rng.random_range((size / 24).max(2)..=(size / 4).max(2));
    let (oy, ox) = (rng.random_range(0..cell), rng.random_range(0..cell));
    from_fn(size, |y, x| {
        if ((y + oy) / cell + (x + ox) / cell) % 2 == 0 {
            c0
        } else {
            c1
        }
    })
}

fn noise<R: Rng + ?Sized>(size: usize, rng: &mut R) -> Result<Image<u8>> {
    // Grid cell in pixels; at most size / 2 so the grid has at least 2x2 colours.
    let scale = [1usize, 2, 4, 8][rng.random_range(0..4)].min(size / 2);
    let grid_side = size.div_ceil(scale);
    let grid_data = (0..grid_side * grid_side * 3)
        .map(|_| rng.random())
        .collect();
    let grid = Image::new(grid_side, grid_side, 3, grid_data)?;
    if scale > 1 && rng.random_bool(0.5) {
        return resize_bilinear_u8(&grid, size, size);
    }
    let g = grid.data();
    Ok(from_fn(size, |y, x| {
        let i = ((y / scale) * grid_side + x / scale) * 3;
        [g[i], g[i + 1], g[i + 2]]
    }))
}

fn blobs<R: Rng + ?Sized>(size: usize, rng: &mut R) -> Image<u8> {
    let background: Rgb = rng.random();
    let s = size as f32;
    let mut img = from_fn(size, |_, _| background);
    for _ in 0..rng.random_range(2..=4) {
        let (cx, cy) = (rng.random_range(0.0..s), rng.random_range(0.0..s));
        let (rx, ry) = (
            rng.random_range(s / 6.0..s / 4.0),
            rng.random_range(s / 6.0..s / 4.0),
        );
        let (sin, cos) = rng.random_range(0.0..PI).sin_cos();
        let colour = distinct_colour(rng, background);
        for (i, px) in img.data.chunks_exact_mut(3).enumerate() {
            let dx = (i % size) as f32 + 0.5 - cx;
            let dy = (i / size) as f32 + 0.5 - cy;
            let (u, v) = ((dx * cos + dy * sin) / rx, (dy * cos - dx * sin) / ry);
            if u * u + v * v <= 1.0 {
                px.copy_from_slice(&colour);
            }
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashSet;

    fn std_dev(img: &Image<u8>) -> f64 {
        let n = img.data().len() as f64;
        let mean = img.data().iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        (img.data()
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / n)
            .sqrt()
    }

    fn colours(img: &Image<u8>) -> usize {
        img.data().chunks_exact(3).collect::<HashSet<_>>().len()
    }

    #[test]
    fn procedural_is_deterministic_and_seed_dependent() {
        let a = TextureBank::procedural(8, 32, 7).unwrap();
        assert_eq!(a, TextureBank::procedural(8, 32, 7).unwrap());
        let b = TextureBank::procedural(8, 32, 8).unwrap();
        for i in 0..8 {
            assert_ne!(a.get(i), b.get(i), "texture {i}");
        }
        // Texture i does not depend on count.
        let prefix = TextureBank::procedural(3, 32, 7).unwrap();
        for i in 0..3 {
            assert_eq!(prefix.get(i), a.get(i));
        }
        assert_eq!(a.len(), 8);
        assert_eq!(a.get(0).unwrap().shape(), (32, 32, 3));
        assert_eq!(a.get(8), None);
    }

    #[test]
    fn procedural_textures_are_never_flat() {
        for seed in 0..4 {
            for size in [MIN_PROCEDURAL_SIZE, 33, 240] {
                let bank = TextureBank::procedural(12, size, seed).unwrap();
                for i in 0..bank.len() {
                    let sd = std_dev(bank.get(i).unwrap());
                    assert!(
                        sd > 8.0,
                        "seed {seed} size {size} {}: std {sd}",
                        bank.label(i).unwrap()
                    );
                }
            }
        }
    }

    #[test]
    fn procedural_kinds_cycle_and_look_different() {
        let bank = TextureBank::procedural(16, 64, 3).unwrap();
        for i in 0..16 {
            let kind = TextureKind::ALL[i % 4];
            assert_eq!(bank.label(i).unwrap(), format!("{kind}-{i}"));
            let n = colours(bank.get(i).unwrap());
            match kind {
                // Soft stripes: a ramp of blends between two colours.
                TextureKind::Stripes => assert!(n > 8, "stripes {i}: {n} colours"),
                TextureKind::Checks => assert_eq!(n, 2, "checks {i}"),
                // At least an 8x8 grid of random colours.
                TextureKind::Noise => assert!(n >= 60, "noise {i}: {n} colours"),
                // Background plus 2..=4 blobs.
                TextureKind::Blobs => assert!((2..=5).contains(&n), "blobs {i}: {n} colours"),
            }
        }
        assert_eq!(bank.label(2), Some("noise-2"));
    }

    #[test]
    fn procedural_rejects_bad_arguments() {
        assert!(matches!(
            TextureBank::procedural(0, 32, 1),
            Err(ImageError::EmptyBank)
        ));
        let msg = TextureBank::procedural(4, 4, 1).unwrap_err().to_string();
        assert_eq!(msg, "procedural texture size must be at least 8, got 4");
    }

    #[test]
    fn fitted_resizes_and_checks_the_index() {
        let tex = Image::new(1, 2, 3, vec![0, 0, 0, 200, 100, 40]).unwrap();
        let bank = TextureBank::from_images(vec![tex.clone()]).unwrap();
        assert_eq!(bank.fitted(0, 1, 2).unwrap(), tex);
        // Width 2 -> 4: weights 1, 0.75/0.25, 0.25/0.75, 1 on [0, 200] -> 0, 50, 150, 200.
        let wide = bank.fitted(0, 2, 4).unwrap();
        let reds: Vec<u8> = wide.data().iter().step_by(3).copied().collect();
        assert_eq!(reds, [0, 50, 150, 200, 0, 50, 150, 200]);
        assert_eq!(wide.pixel(1, 2), Some(&[150, 75, 30][..]));
        let msg = bank.fitted(1, 2, 2).unwrap_err().to_string();
        assert_eq!(
            msg,
            "texture index 1 is out of range for a bank of 1 textures"
        );
        assert!(bank.fitted(0, 0, 2).is_err());

        assert!(matches!(
            TextureBank::from_images(vec![]),
            Err(ImageError::EmptyBank)
        ));
        let grey = Image::filled(2, 2, 1, 0u8).unwrap();
        assert!(matches!(
            TextureBank::from_images(vec![grey]),
            Err(ImageError::ChannelCount { found: 1, .. })
        ));
    }

    #[test]
    fn from_folder_loads_sorted_images_only() {
        let dir = tempfile::tempdir().unwrap();
        let b = Image::filled(2, 3, 3, 50u8).unwrap();
        let a = Image::new(1, 2, 3, vec![1, 2, 3, 4, 5, 6]).unwrap();
        b.save_png(dir.path().join("b.png")).unwrap();
        a.save_png(dir.path().join("a.PNG")).unwrap();
        ::image::RgbImage::from_pixel(8, 8, ::image::Rgb([10, 200, 30]))
            .save_with_format(dir.path().join("c.JPG"), ::image::ImageFormat::Jpeg)
            .unwrap();
        fs::write(dir.path().join("notes.txt"), "not a texture").unwrap();
        fs::create_dir(dir.path().join("sub")).unwrap();
        b.save_png(dir.path().join("sub").join("nested.png"))
            .unwrap();
        fs::create_dir(dir.path().join("dir.png")).unwrap();

        let bank = TextureBank::from_folder(dir.path()).unwrap();
        assert_eq!(bank.len(), 3);
        assert_eq!(
            (0..3).map(|i| bank.label(i).unwrap()).collect::<Vec<_>>(),
            ["a.PNG", "b.png", "c.JPG"]
        );
        assert_eq!(bank.get(0), Some(&a));
        assert_eq!(bank.get(1), Some(&b));
        let jpeg = bank.get(2).unwrap();
        assert_eq!(jpeg.shape(), (8, 8, 3));
        let p = jpeg.pixel(4, 4).unwrap();
        assert!(
            p[0].abs_diff(10) <= 8 && p[1].abs_diff(200) <= 8 && p[2].abs_diff(30) <= 8,
            "{p:?}"
        );
    }

    #[test]
    fn from_folder_errors_name_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        fs::write(dir.path().join("readme.txt"), "x").unwrap();
        let msg = TextureBank::from_folder(dir.path())
            .unwrap_err()
            .to_string();
        assert_eq!(
            msg,
            format!(
                "texture folder {} has no .png/.jpg/.jpeg images",
                dir.path().display()
            )
        );

        Image::filled(2, 2, 3, 9u8)
            .unwrap()
            .save_png(dir.path().join("good.png"))
            .unwrap();
        let bad = dir.path().join("broken.jpeg");
        fs::write(&bad, b"\xff\xd8 truncated").unwrap();
        let msg = TextureBank::from_folder(dir.path())
            .unwrap_err()
            .to_string();
        assert!(
            msg.starts_with(&format!("cannot read texture image {}: ", bad.display())),
            "{msg}"
        );

        let missing = dir.path().join("missing");
        let msg = TextureBank::from_folder(&missing).unwrap_err().to_string();
        assert!(
            msg.starts_with(&format!(
                "cannot list texture folder {}: ",
                missing.display()
            )),
            "{msg}"
        );
    }
}
