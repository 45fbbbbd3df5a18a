//! How good an ROI is, against the simulator's oracle boxes (`seeker eval-roi`).
//!
//! Per frame, with boxes in stored-frame pixels:
//! - **hit**: the current target object's box centre lies inside the ROI box;
//! - **IoU** with the stage-aware oracle box;
//! - **area**: the ROI box as a fraction of the frame;
//! - **peak**: the single strongest patch of the fused map lies inside the oracle box (only
//!   for ROIs with a fused map; a box-only ROI file, from the oracle or a fixed rule, has none);
//! - **grid ceiling**: the best IoU any box made of whole token cells can reach against the
//!   oracle box, the bound that patch-level ROIs cannot pass (only for ROIs with a token grid).
//!
//! Reference boxes that need no learning give every figure a comparison: the whole frame,
//! a fixed centred box of a given area, and a fixed-size box centred on a given point (the
//! projected end-effector, as RVT-style crops place it).

use seeker_data::image::BoxPx;

use crate::roi::{CellGeometry, ViewCrop};

/// Accumulated figures over frames.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct RoiScores {
    pub frames: usize,
    pub hit_rate: f64,
    pub mean_iou: f64,
    pub mean_area: f64,
    /// Only for ROIs with a fused map (learned ones).
    pub peak_rate: Option<f64>,
}

/// One frame's evaluation input.
pub struct FrameRoi<'a> {
    pub roi: BoxPx,
    /// Fused map `[h·w]` and how its cells map to frame pixels, when available.
    pub fused: Option<(&'a [f32], &'a CellGeometry, &'a ViewCrop)>,
    pub oracle: BoxPx,
    /// Box of the object the current stage acts on.
    pub target: BoxPx,
}

/// Accumulates [`RoiScores`] frame by frame.
#[derive(Debug, Default)]
pub struct RoiScorer {
    frames: usize,
    hits: usize,
    iou: f64,
    area: f64,
    peaks: usize,
    with_maps: usize,
}

impl RoiScorer {
    pub fn add(&mut self, f: &FrameRoi<'_>, frame_w: f32, frame_h: f32) {
        self.frames += 1;
        let (cx, cy) = (
            (f.target.x_min + f.target.x_max) / 2.0,
            (f.target.y_min + f.target.y_max) / 2.0,
        );
        self.hits += usize::from(f.roi.contains_point(cx, cy));
        self.iou += f.roi.iou(&f.oracle) as f64;
        self.area += (f.roi.area() / (frame_w * frame_h)) as f64;
        if let Some((map, geometry, view)) = f.fused {
            self.with_maps += 1;
            if let Some(peak) =
                (0..map.len()).max_by(|&a, &b| map[a].total_cmp(&map[b]).then(b.cmp(&a)))
            {
                let (_, w) = geometry.grid;
                let cell = view.to_frame(&geometry.cell_box(peak / w, peak % w), geometry.input_px);
                let (px, py) = (
                    (cell.x_min + cell.x_max) / 2.0,
                    (cell.y_min + cell.y_max) / 2.0,
                );
                self.peaks += usize::from(f.oracle.contains_point(px, py));
            }
        }
    }

    pub fn scores(&self) -> RoiScores {
        let n = self.frames.max(1) as f64;
        RoiScores {
            frames: self.frames,
            hit_rate: self.hits as f64 / n,
            mean_iou: self.iou / n,
            mean_area: self.area / n,
            peak_rate: (self.with_maps > 0).then(|| self.peaks as f64 / self.with_maps as f64),
        }
    }
}

/// The best IoU with `oracle` of any box made of whole cells of `geometry` seen through
/// `view` (rows r0..=r1, columns c0..=c1).
pub fn grid_ceiling(oracle: &BoxPx, geometry: &CellGeometry, view: &ViewCrop) -> f32 {
    let (h, w) = geometry.grid;
    let mut best = 0.0f32;
    for r0 in 0..h {
        for r1 in r0..h {
            for c0 in 0..w {
                for c1 in c0..w {
                    let a = geometry.cell_box(r0, c0);
                    let b = geometry.cell_box(r1, c1);
                    let cells = BoxPx::new(a.x_min, a.y_min, b.x_max, b.y_max);
                    best = best.max(view.to_frame(&cells, geometry.input_px).iou(oracle));
                }
            }
        }
    }
    best
}

// The reference boxes live in the data layer, where `seeker roi fixed` writes them as ROI
// files; eval-roi scores the same boxes.
pub use seeker_data::reference::{box_at, centred, centred_box, median, median_size, whole_frame};

#[cfg(test)]
mod tests {
    use super::*;

    const G: CellGeometry = CellGeometry {
        grid: (14, 14),
        stride_px: 16.0,
        offset_px: 0.0,
        input_px: 224.0,
    };
    const CENTER: ViewCrop = ViewCrop {
        top: 8.0,
        left: 8.0,
        side: 224.0,
    };

    #[test]
    fn scorer_counts_hits_iou_area_and_peaks() {
        let oracle = BoxPx::new(40.0, 40.0, 80.0, 80.0);
        let target = BoxPx::new(50.0, 50.0, 70.0, 70.0);
        let mut map = vec![0.0f32; 196];
        map[14 * 2 + 2] = 1.0; // cell (2, 2): input px 32..48, frame px 40..56: inside the oracle
        let mut s = RoiScorer::default();
        s.add(
            &FrameRoi {
                roi: oracle,
                fused: Some((&map, &G, &CENTER)),
                oracle,
                target,
            },
            240.0,
            240.0,
        );
        let mut far = vec![0.0f32; 196];
        far[195] = 1.0;
        s.add(
            &FrameRoi {
                roi: BoxPx::new(100.0, 100.0, 140.0, 140.0),
                fused: Some((&far, &G, &CENTER)),
                oracle,
                target,
            },
            240.0,
            240.0,
        );
        let r = s.scores();
        assert_eq!(r.frames, 2);
        assert_eq!(r.hit_rate, 0.5);
        assert!((r.mean_iou - 0.5).abs() < 1e-9);
        assert!((r.mean_area - 1600.0 / 57600.0).abs() < 1e-9);
        assert_eq!(r.peak_rate, Some(0.5));
        let mut s = RoiScorer::default();
        s.add(
            &FrameRoi {
                roi: whole_frame(240.0, 240.0),
                fused: None,
                oracle,
                target,
            },
            240.0,
            240.0,
        );
        assert_eq!(s.scores().peak_rate, None);
        assert_eq!(s.scores().hit_rate, 1.0);
    }

    #[test]
    fn grid_ceiling_is_one_on_the_grid_and_below_one_off_it() {
        // cells (1..=2, 1..=2) seen through the centre crop: frame px 24..56
        let aligned = BoxPx::new(24.0, 24.0, 56.0, 56.0);
        assert!((grid_ceiling(&aligned, &G, &CENTER) - 1.0).abs() < 1e-6);
        // a 16-px box straddling four cells: the best whole-cell box is their 2x2 block, IoU 256/1024
        let off = BoxPx::new(32.0, 32.0, 48.0, 48.0);
        let c = grid_ceiling(&off, &G, &CENTER);
        assert!((c - 0.25).abs() < 1e-6, "{c}");
    }
}
