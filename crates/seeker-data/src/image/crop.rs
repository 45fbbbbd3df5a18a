//! The policy's view of a camera: the whole image, or the ROI crop with its box (paper §4.2;
//! the sizes and the jitter are the authors', `focus_view_transform.py` and
//! `focus_conditioned_encoder.py` in github `zheyu-zhuang/seeker`).
//!
//! Every stored frame is first resized to 224 × 224 (the *work* image; Random Overlay is
//! applied there, before any crop). Then, by [`ViewMode`]:
//! - `whole`: bilinear down to 84 × 84, then a 76 × 76 crop, random in training and central at
//!   evaluation (Diffusion Policy's robomimic input);
//! - `crop`: the ROI box made square about its centre, grown by 8 px on each side, jittered in
//!   training (side × (1 ± 5 %), centre ± 5 % of the side, uniform), cut from the work image
//!   and resized bilinearly to 76 × 76 (ROIAlign with `aligned = True`; outside the image
//!   the border is replicated where ROIAlign reads zeros);
//! - `low-res-crop`: the work image down to 84 and back up to 224 first, then the same cut:
//!   the crop's framing with the whole image's detail, which tells resolution from focus.
//!
//! The box FiLM input is the final box (after margin and jitter) as `(cx, cy, side)` over
//! the work side, mapped to [-1, 1].

use rand::Rng;
use serde::{Deserialize, Serialize};

use rand::rngs::SmallRng;
use rand::SeedableRng;

use super::{ops, BoxPx, GuidedOverlay, Image, ImageError, RandomOverlay, Result, TextureBank};

/// What a policy view overlays on its work image before it is cut.
#[derive(Clone, Copy, Debug)]
pub enum ViewOverlay<'a> {
    /// Random Overlay: texture `index` at constant weight `alpha` on the image.
    Constant {
        alpha: f32,
        bank: &'a TextureBank,
        index: usize,
    },
    /// The mask-guided overlay: `mask` holds one weight per work-image pixel (`work_px²`,
    /// [`GuidedOverlay::mask`]); its noise is drawn from `seed`.
    Guided {
        overlay: GuidedOverlay,
        bank: &'a TextureBank,
        index: usize,
        mask: &'a [f32],
        seed: u64,
    },
}

/// What the agentview encoder of a policy row gets.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ViewMode {
    /// The whole image at 84 px, cropped to 76.
    Whole,
    /// The ROI cut from the 224 image.
    Crop,
    /// The ROI cut from the 84 image upsampled to 224.
    LowResCrop,
}

impl ViewMode {
    pub fn name(self) -> &'static str {
        match self {
            ViewMode::Whole => "whole",
            ViewMode::Crop => "crop",
            ViewMode::LowResCrop => "low-res-crop",
        }
    }

    /// Whether the view is cut from a box (and so needs one).
    pub fn crops(self) -> bool {
        !matches!(self, ViewMode::Whole)
    }
}

impl std::str::FromStr for ViewMode {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "whole" => Ok(ViewMode::Whole),
            "crop" => Ok(ViewMode::Crop),
            "low-res-crop" => Ok(ViewMode::LowResCrop),
            _ => Err(format!(
                "unknown view mode `{s}`: expected whole, crop or low-res-crop"
            )),
        }
    }
}

/// A policy view; the defaults are the authors'.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PolicyView {
    pub mode: ViewMode,
    /// Side every frame is resized to first (the authors' `vit_in`).
    pub work_px: usize,
    /// Side of the whole image (and of the low-res detour).
    pub lowres_px: usize,
    /// Side of what the encoder gets.
    pub view_px: usize,
    /// Pixels of the work image added on each side of the square box.
    pub margin_px: f32,
    /// Training jitter of the box: side × (1 ± j), centre ± j · side.
    pub jitter: f32,
}

impl Default for PolicyView {
    fn default() -> Self {
        PolicyView {
            mode: ViewMode::Whole,
            work_px: 224,
            lowres_px: 84,
            view_px: 76,
            margin_px: 8.0,
            jitter: 0.05,
        }
    }
}

/// One draw of a view's training randomness; [`Jitter::none`] at evaluation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Jitter {
    /// Centre shift, in units of the box side.
    pub dx: f32,
    pub dy: f32,
    /// Relative change of the side.
    pub ds: f32,
    /// Origin of the whole view's crop in the low-res image.
    pub top: usize,
    pub left: usize,
}

impl PolicyView {
    pub fn with_mode(mode: ViewMode) -> Self {
        PolicyView {
            mode,
            ..PolicyView::default()
        }
    }

    /// Errors on sizes that cannot work together.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if self.view_px == 0 || self.work_px == 0 || self.lowres_px == 0 {
            return Err("view sides must be positive".into());
        }
        if self.mode == ViewMode::Whole && self.view_px > self.lowres_px {
            return Err(format!(
                "view_px {} is larger than lowres_px {}",
                self.view_px, self.lowres_px
            ));
        }
        if !(0.0..0.5).contains(&self.jitter) || !self.margin_px.is_finite() || self.margin_px < 0.0
        {
            return Err(format!(
                "jitter must be in [0, 0.5) and the margin finite and >= 0 (jitter {}, margin {})",
                self.jitter, self.margin_px
            ));
        }
        Ok(())
    }

    /// The evaluation view: no jitter, the whole view's crop centred.
    pub fn no_jitter(&self) -> Jitter {
        let c = self.lowres_px.saturating_sub(self.view_px) / 2;
        Jitter {
            dx: 0.0,
            dy: 0.0,
            ds: 0.0,
            top: c,
            left: c,
        }
    }

    /// A training draw: the shift, then the scale, then the whole view's origin.
    pub fn draw<R: Rng + ?Sized>(&self, rng: &mut R) -> Jitter {
        let j = self.jitter;
        let mut u = || {
            if j > 0.0 {
                rng.random_range(-j..=j)
            } else {
                0.0
            }
        };
        let (dx, dy, ds) = (u(), u(), u());
        let span = self.lowres_px.saturating_sub(self.view_px);
        Jitter {
            dx,
            dy,
            ds,
            top: rng.random_range(0..=span),
            left: rng.random_range(0..=span),
        }
    }

    /// The final box in work-image pixels of an ROI given in stored-frame pixels of a
    /// `frame_w × frame_h` frame: scaled to the work image, made square about its centre,
    /// grown by the margin, then jittered. A box that is not finite, is inverted, or reaches
    /// more than half a pixel outside the frame is an error: nothing is clamped silently.
    pub fn focus_box(
        &self,
        roi: &BoxPx,
        frame_w: usize,
        frame_h: usize,
        jitter: &Jitter,
    ) -> Result<BoxPx> {
        let (w, h) = (frame_w as f32, frame_h as f32);
        let finite = [roi.x_min, roi.y_min, roi.x_max, roi.y_max]
            .iter()
            .all(|v| v.is_finite());
        let reason = if !finite {
            Some("coordinates must be finite")
        } else if roi.width() < 0.0 || roi.height() < 0.0 {
            Some("the box is inverted")
        } else if roi.x_min < -0.5 || roi.y_min < -0.5 || roi.x_max > w + 0.5 || roi.y_max > h + 0.5
        {
            Some("the box reaches outside the image")
        } else {
            None
        };
        if let Some(reason) = reason {
            return Err(ImageError::InvalidBox {
                x_min: roi.x_min,
                y_min: roi.y_min,
                x_max: roi.x_max,
                y_max: roi.y_max,
                reason,
            });
        }
        let (sx, sy) = (self.work_px as f32 / w, self.work_px as f32 / h);
        let cx = 0.5 * (roi.x_min + roi.x_max) * sx;
        let cy = 0.5 * (roi.y_min + roi.y_max) * sy;
        let side = (roi.width() * sx).max(roi.height() * sy) + 2.0 * self.margin_px;
        let side = side * (1.0 + jitter.ds);
        let (cx, cy) = (cx + jitter.dx * side, cy + jitter.dy * side);
        Ok(BoxPx::new(
            cx - 0.5 * side,
            cy - 0.5 * side,
            cx + 0.5 * side,
            cy + 0.5 * side,
        ))
    }

    /// The box FiLM input of a work-image box: `(cx, cy, side) / work_px`, mapped to [-1, 1].
    pub fn film(&self, b: &BoxPx) -> [f32; 3] {
        let s = self.work_px as f32;
        let m = |v: f32| 2.0 * v / s - 1.0;
        [
            m(0.5 * (b.x_min + b.x_max)),
            m(0.5 * (b.y_min + b.y_max)),
            m(b.width()),
        ]
    }

    /// The encoder's input (`view_px²` RGB) from a stored frame. `focus` is the work-image
    /// box ([`PolicyView::focus_box`]), required by the crop modes; `overlay` blends a texture
    /// into the work image before the cut ([`ViewOverlay`]).
    pub fn render(
        &self,
        frame: &Image<u8>,
        focus: Option<&BoxPx>,
        jitter: &Jitter,
        overlay: Option<ViewOverlay<'_>>,
    ) -> Result<Image<u8>> {
        let mut work = ops::resize_bilinear_u8(frame, self.work_px, self.work_px)?;
        match overlay {
            None => {}
            Some(ViewOverlay::Constant { alpha, bank, index }) => {
                work = RandomOverlay::new(alpha, 1.0)?.apply_index(&work, bank, Some(index))?;
            }
            Some(ViewOverlay::Guided {
                overlay,
                bank,
                index,
                mask,
                seed,
            }) => {
                // Xoshiro (rand 0.9's SmallRng, pinned): 50 000 Gaussian draws per view, at a
                // third of ChaCha8's cost.
                let mut rng = SmallRng::seed_from_u64(seed);
                work = overlay.apply(&work, bank, index, mask, &mut rng)?;
            }
        }
        match self.mode {
            ViewMode::Whole => {
                let low = ops::resize_bilinear_u8(&work, self.lowres_px, self.lowres_px)?;
                ops::crop(&low, jitter.top, jitter.left, self.view_px, self.view_px)
            }
            ViewMode::Crop | ViewMode::LowResCrop => {
                let b = focus.ok_or(ImageError::InvalidParameter {
                    name: "policy view",
                    value: 0.0,
                    expected: "a box for the crop modes",
                })?;
                if self.mode == ViewMode::LowResCrop {
                    let low = ops::resize_bilinear_u8(&work, self.lowres_px, self.lowres_px)?;
                    work = ops::resize_bilinear_u8(&low, self.work_px, self.work_px)?;
                }
                ops::crop_resize_u8(&work, b, self.view_px, self.view_px)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn gradient(side: usize) -> Image<u8> {
        let mut data = Vec::with_capacity(side * side * 3);
        for y in 0..side {
            for x in 0..side {
                data.extend([(x * 255 / side) as u8, (y * 255 / side) as u8, 128]);
            }
        }
        Image::new(side, side, 3, data).unwrap()
    }

    #[test]
    fn the_focus_box_is_square_with_its_margin_in_work_pixels() {
        let v = PolicyView::with_mode(ViewMode::Crop);
        // A 60 x 30 box centred at (120, 90) of a 240 frame: 56 x 28 at 224, centre (112, 84).
        let b = v
            .focus_box(
                &BoxPx::new(90.0, 75.0, 150.0, 105.0),
                240,
                240,
                &v.no_jitter(),
            )
            .unwrap();
        assert!(
            (b.width() - 72.0).abs() < 1e-4,
            "56 + 2 * 8 = {}",
            b.width()
        );
        assert!((b.height() - 72.0).abs() < 1e-4);
        assert!((0.5 * (b.x_min + b.x_max) - 112.0).abs() < 1e-4);
        assert!((0.5 * (b.y_min + b.y_max) - 84.0).abs() < 1e-4);
        let f = v.film(&b);
        assert!((f[0] - 0.0).abs() < 1e-6 && (f[1] - (2.0 * 84.0 / 224.0 - 1.0)).abs() < 1e-6);
        assert!((f[2] - (2.0 * 72.0 / 224.0 - 1.0)).abs() < 1e-6);
    }

    #[test]
    fn jitter_stays_within_five_percent() {
        let v = PolicyView::with_mode(ViewMode::Crop);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let roi = BoxPx::new(90.0, 90.0, 150.0, 150.0);
        let base = v.focus_box(&roi, 240, 240, &v.no_jitter()).unwrap();
        for _ in 0..200 {
            let j = v.draw(&mut rng);
            assert!(j.dx.abs() <= 0.05 && j.dy.abs() <= 0.05 && j.ds.abs() <= 0.05);
            assert!(j.top <= 8 && j.left <= 8);
            let b = v.focus_box(&roi, 240, 240, &j).unwrap();
            assert!((b.width() / base.width() - 1.0).abs() <= 0.05 + 1e-5);
            let shift = 0.5 * (b.x_min + b.x_max) - 0.5 * (base.x_min + base.x_max);
            assert!(shift.abs() <= 0.05 * b.width() + 1e-4);
        }
    }

    #[test]
    fn bad_boxes_are_refused_not_clamped() {
        let v = PolicyView::with_mode(ViewMode::Crop);
        let j = v.no_jitter();
        for b in [
            BoxPx::new(f32::NAN, 0.0, 10.0, 10.0),
            BoxPx::new(10.0, 10.0, 5.0, 20.0),
            BoxPx::new(-5.0, 0.0, 10.0, 10.0),
            BoxPx::new(0.0, 0.0, 10.0, 250.0),
        ] {
            assert!(v.focus_box(&b, 240, 240, &j).is_err(), "{b:?}");
        }
        let img = gradient(240);
        assert!(
            v.render(&img, None, &j, None).is_err(),
            "a crop needs a box"
        );
    }

    #[test]
    fn views_have_the_encoder_size_and_the_crop_shows_its_box() {
        let img = gradient(240);
        for mode in [ViewMode::Whole, ViewMode::Crop, ViewMode::LowResCrop] {
            let v = PolicyView::with_mode(mode);
            let b = v
                .focus_box(
                    &BoxPx::new(0.0, 0.0, 120.0, 120.0),
                    240,
                    240,
                    &v.no_jitter(),
                )
                .unwrap();
            let out = v.render(&img, Some(&b), &v.no_jitter(), None).unwrap();
            assert_eq!(out.shape(), (76, 76, 3), "{mode:?}");
        }
        // The crop of the top-left quarter: red rises from ~0 to about half at its right edge.
        let v = PolicyView::with_mode(ViewMode::Crop);
        let b = BoxPx::new(0.0, 0.0, 112.0, 112.0);
        let out = v.render(&img, Some(&b), &v.no_jitter(), None).unwrap();
        let right = out.get(38, 75, 0).unwrap();
        assert!((120..=135).contains(&right), "{right}");
        // The whole view at evaluation is the centre of the 84 image.
        let v = PolicyView::default();
        let out = v.render(&img, None, &v.no_jitter(), None).unwrap();
        let centre = out.get(38, 38, 0).unwrap();
        assert!((122..=133).contains(&centre), "{centre}");
    }

    #[test]
    fn the_low_res_crop_loses_detail_the_crop_keeps() {
        // A checkerboard of 3-px squares survives the crop's zoom and is blurred by the
        // 84 px detour.
        let side = 240;
        let mut data = Vec::with_capacity(side * side * 3);
        for y in 0..side {
            for x in 0..side {
                let v = if (x / 3 + y / 3) % 2 == 0 { 255 } else { 0 };
                data.extend([v, v, v]);
            }
        }
        let img = Image::new(side, side, 3, data).unwrap();
        let b = BoxPx::new(100.0, 100.0, 120.0, 120.0);
        let spread = |mode| {
            let v = PolicyView::with_mode(mode);
            let out = v.render(&img, Some(&b), &v.no_jitter(), None).unwrap();
            let px: Vec<f32> = out.data().iter().map(|&p| p as f32).collect();
            let m = px.iter().sum::<f32>() / px.len() as f32;
            (px.iter().map(|p| (p - m).powi(2)).sum::<f32>() / px.len() as f32).sqrt()
        };
        let (sharp, blurred) = (spread(ViewMode::Crop), spread(ViewMode::LowResCrop));
        assert!(sharp > 2.0 * blurred, "crop {sharp}, low-res {blurred}");
    }
}
