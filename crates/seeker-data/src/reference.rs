//! Reference boxes that need no learning: the whole frame, a centred box, and a box centred
//! on the projected end-effector (where RVT-style crops place it). `seeker roi fixed` writes
//! them as ROI files and `seeker eval-roi` scores them beside every learned ROI; both call
//! these functions, so a fixed ROI file and eval-roi's reference column agree exactly.

use crate::camera::Camera;
use crate::error::{DataError, Result};
use crate::image::BoxPx;
use crate::robomimic::Dataset;

/// Which fixed box `seeker roi fixed` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FixedRule {
    /// A box centred on the projected end-effector (`obs/robot0_eef_pos`).
    Eef,
    /// A box centred in the image.
    Centre,
    /// The whole image.
    Whole,
}

impl FixedRule {
    pub fn name(self) -> &'static str {
        match self {
            FixedRule::Eef => "eef",
            FixedRule::Centre => "centre",
            FixedRule::Whole => "whole",
        }
    }
}

/// The whole frame.
pub fn whole_frame(frame_w: f32, frame_h: f32) -> BoxPx {
    BoxPx::new(0.0, 0.0, frame_w, frame_h)
}

/// A `width × height` box centred on (`x`, `y`), shifted (not shrunk) to stay inside the
/// frame; a box larger than the frame is cut to it.
pub fn box_at(x: f32, y: f32, width: f32, height: f32, frame_w: f32, frame_h: f32) -> BoxPx {
    let (width, height) = (width.min(frame_w), height.min(frame_h));
    let x0 = (x - width / 2.0).clamp(0.0, frame_w - width);
    let y0 = (y - height / 2.0).clamp(0.0, frame_h - height);
    BoxPx::new(x0, y0, x0 + width, y0 + height)
}

/// A `width × height` box centred in the frame.
pub fn centred(width: f32, height: f32, frame_w: f32, frame_h: f32) -> BoxPx {
    box_at(
        frame_w / 2.0,
        frame_h / 2.0,
        width,
        height,
        frame_w,
        frame_h,
    )
}

/// A centred square box covering `area_fraction` of the frame (cut to the frame).
pub fn centred_box(area_fraction: f32, frame_w: f32, frame_h: f32) -> BoxPx {
    let side = (area_fraction.clamp(0.0, 1.0) * frame_w * frame_h).sqrt();
    centred(side, side, frame_w, frame_h)
}

/// A `width × height` box centred on the end-effector's pixel (`eef_pos_m`, world metres,
/// through `camera`); the whole frame when the end-effector is behind the camera.
pub fn eef_box(camera: &Camera, eef_pos_m: [f64; 3], width: f32, height: f32) -> BoxPx {
    let (fw, fh) = (camera.width as f32, camera.height as f32);
    match camera.project(eef_pos_m) {
        Some([u, v]) => box_at(u as f32, v as f32, width, height, fw, fh),
        None => whole_frame(fw, fh),
    }
}

/// The key of the end-effector position (world frame, metres) in a robomimic demo.
pub const EEF_POS: &str = "obs/robot0_eef_pos";

/// The end-effector position of every frame of demo `demo`, `[T]` of world metres; a key of
/// another shape is an error naming the file, the demo and the key.
pub fn read_eef_positions(ds: &Dataset, demo: usize) -> Result<Vec<[f64; 3]>> {
    let d = ds
        .demos()
        .get(demo)
        .ok_or_else(|| DataError::Invalid(format!("{}: no demo {demo}", ds.path().display())))?;
    let eef = ds.array(demo, EEF_POS)?;
    if eef.shape() != [d.len, 3] {
        return Err(DataError::Layout {
            path: ds.path().to_path_buf(),
            key: format!("data/{}/{EEF_POS}", d.name),
            message: format!(
                "expected [{}, 3] (world metres per frame), found {:?}",
                d.len,
                eef.shape()
            ),
        });
    }
    Ok(eef
        .read_all_f32()?
        .chunks_exact(3)
        .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64])
        .collect())
}

/// The median of `values` (the mean of the two middle ones for an even count); 0 if empty.
pub fn median(values: &mut [f32]) -> f32 {
    if values.is_empty() {
        return 0.0;
    }
    values.sort_by(f32::total_cmp);
    let n = values.len();
    if n % 2 == 1 {
        values[n / 2]
    } else {
        (values[n / 2 - 1] + values[n / 2]) / 2.0
    }
}

/// The median width and the median height of `boxes` (each taken separately, as eval-roi's
/// "oracle's median size").
pub fn median_size(boxes: &[BoxPx]) -> (f32, f32) {
    let mut w: Vec<f32> = boxes.iter().map(|b| b.width()).collect();
    let mut h: Vec<f32> = boxes.iter().map(|b| b.height()).collect();
    (median(&mut w), median(&mut h))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_boxes() {
        let b = centred_box(0.25, 240.0, 240.0);
        assert_eq!(
            (b.x_min, b.y_min, b.x_max, b.y_max),
            (60.0, 60.0, 180.0, 180.0)
        );
        assert_eq!(
            centred(40.0, 20.0, 240.0, 200.0),
            BoxPx::new(100.0, 90.0, 140.0, 110.0)
        );
        assert_eq!(
            centred(400.0, 20.0, 240.0, 200.0).x_max,
            240.0,
            "cut to the frame"
        );
        let b = box_at(10.0, 230.0, 64.0, 64.0, 240.0, 240.0);
        assert_eq!(
            (b.x_min, b.y_min, b.x_max, b.y_max),
            (0.0, 176.0, 64.0, 240.0),
            "shifted inside"
        );
        assert_eq!(median(&mut [3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&mut [4.0, 1.0, 2.0, 3.0]), 2.5);
        assert_eq!(median(&mut []), 0.0);
        let boxes = [
            BoxPx::new(0.0, 0.0, 10.0, 40.0),
            BoxPx::new(0.0, 0.0, 30.0, 20.0),
            BoxPx::new(0.0, 0.0, 20.0, 30.0),
        ];
        assert_eq!(median_size(&boxes), (20.0, 30.0));
    }

    #[test]
    fn the_eef_box_sits_on_the_projected_end_effector() {
        // 1 m above the origin looking down; f = 100 px, principal point (50, 40).
        let cam = Camera {
            k: [100.0, 0.0, 50.0, 0.0, 100.0, 40.0, 0.0, 0.0, 1.0],
            world_from_camera: [
                1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0, 1.0,
            ],
            width: 100,
            height: 80,
        };
        assert_eq!(
            eef_box(&cam, [0.1, 0.0, 0.0], 20.0, 10.0),
            BoxPx::new(50.0, 35.0, 70.0, 45.0)
        );
        assert_eq!(
            eef_box(&cam, [0.0, 0.0, 2.0], 20.0, 10.0),
            whole_frame(100.0, 80.0),
            "behind the camera"
        );
    }
}
