//! From attention to a region of interest (paper §3, App. A.2).
//!
//! Per frame: drop the `drop_heads` (2) lowest-weighted heads, renormalise the remaining
//! head weights, fuse their maps, keep the smallest set of patches holding `top_p` (0.8)
//! of the mass, and take the tight box around them in pixels of the stored image.
//! Hard head dropping happens here only; training keeps soft weights.
//!
//! With `shape = square` (the authors' `get_square_box`) the box is a square of whole cells
//! instead: its side the larger extent of the tight box, centred on it (rounded down), moved
//! inside the grid.

use seeker_data::image::BoxPx;
use serde::{Deserialize, Serialize};

/// The box drawn around the kept patches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BoxShape {
    /// The tight box (the paper's text).
    Tight,
    /// A square of whole cells around it (the authors' code).
    Square,
}

/// Extraction settings; the defaults are the paper's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoiConfig {
    pub top_p: f32,
    pub drop_heads: usize,
    pub shape: BoxShape,
}

impl Default for RoiConfig {
    fn default() -> Self {
        RoiConfig {
            top_p: 0.8,
            drop_heads: 2,
            shape: BoxShape::Tight,
        }
    }
}

/// Where a token cell sits in the 224 × 224 backbone input.
///
/// A ViT patch `i` covers `[s·i, s·(i+1))`. A CNN cell is centred on its receptive
/// field instead: for EfficientNet-Lite0's stride-16 map (TF "SAME" padding, which pads
/// after, not before, at every stride-2 layer) the centre of cell `i` is `16·i + 15.5`,
/// so its cell is shifted by `offset_px = 7.5`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellGeometry {
    pub grid: (usize, usize),
    pub stride_px: f32,
    pub offset_px: f32,
    /// Side of the backbone input (224).
    pub input_px: f32,
}

impl CellGeometry {
    pub fn vit(grid: (usize, usize), stride_px: usize) -> Self {
        CellGeometry {
            grid,
            stride_px: stride_px as f32,
            offset_px: 0.0,
            input_px: 224.0,
        }
    }
    pub fn efficientnet_lite0() -> Self {
        CellGeometry {
            grid: (14, 14),
            stride_px: 16.0,
            offset_px: 7.5,
            input_px: 224.0,
        }
    }
    /// Box of cell (row, col) in input pixels, clipped to the input.
    pub fn cell_box(&self, row: usize, col: usize) -> BoxPx {
        let clip = |v: f32| v.clamp(0.0, self.input_px);
        let x0 = col as f32 * self.stride_px + self.offset_px;
        let y0 = row as f32 * self.stride_px + self.offset_px;
        BoxPx::new(
            clip(x0),
            clip(y0),
            clip(x0 + self.stride_px),
            clip(y0 + self.stride_px),
        )
    }
}

/// The crop a view was taken from: a `side × side` window at (`top`, `left`) of the stored
/// frame, resized to the backbone input.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ViewCrop {
    pub top: f32,
    pub left: f32,
    pub side: f32,
}

impl ViewCrop {
    /// Input-pixel box → stored-frame pixels.
    pub fn to_frame(&self, b: &BoxPx, input_px: f32) -> BoxPx {
        let s = self.side / input_px;
        BoxPx::new(
            self.left + b.x_min * s,
            self.top + b.y_min * s,
            self.left + b.x_max * s,
            self.top + b.y_max * s,
        )
    }
}

/// One frame's region of interest.
#[derive(Debug, Clone, PartialEq)]
pub struct Roi {
    /// `[h·w]`, row-major: patches kept by the top-p rule.
    pub mask: Vec<bool>,
    /// Fused map after head dropping, `[h·w]`, sums to 1.
    pub fused: Vec<f32>,
    /// Tight box around the kept cells, in stored-frame pixels.
    pub box_px: BoxPx,
    /// Mass actually inside the mask (≥ top_p).
    pub mass: f32,
}

/// Errors of extraction on malformed maps.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RoiError {
    #[error("attention maps: expected {heads} heads x {patches} patches = {expected} values, found {found}")]
    Shape {
        heads: usize,
        patches: usize,
        expected: usize,
        found: usize,
    },
    #[error("attention maps hold a non-finite or negative value at head {head}, patch {patch}")]
    BadValue { head: usize, patch: usize },
    #[error("cannot drop {drop} of {heads} heads: at least one must remain")]
    TooManyDropped { drop: usize, heads: usize },
    #[error("top_p must be in (0, 1], found {0}")]
    TopP(f32),
    #[error("the fused attention map has no mass")]
    NoMass,
}

/// Drop the `drop` lowest-weighted heads (ties: the later head goes first), renormalise
/// the rest and fuse. maps `[H, Np]`, weights `[H]` → fused `[Np]` summing to 1.
pub fn fuse_heads(
    maps: &[f32],
    weights: &[f32],
    patches: usize,
    drop: usize,
) -> Result<Vec<f32>, RoiError> {
    let heads = weights.len();
    if maps.len() != heads * patches {
        return Err(RoiError::Shape {
            heads,
            patches,
            expected: heads * patches,
            found: maps.len(),
        });
    }
    if drop >= heads {
        return Err(RoiError::TooManyDropped { drop, heads });
    }
    if let Some(i) = maps.iter().position(|v| !v.is_finite() || *v < 0.0) {
        return Err(RoiError::BadValue {
            head: i / patches,
            patch: i % patches,
        });
    }
    let mut order: Vec<usize> = (0..heads).collect();
    order.sort_by(|&a, &b| weights[b].total_cmp(&weights[a]).then(a.cmp(&b)));
    let kept = &order[..heads - drop];
    let total: f32 = kept.iter().map(|&h| weights[h].max(0.0)).sum();
    let mut fused = vec![0.0f32; patches];
    for &h in kept {
        let w = if total > 0.0 {
            weights[h].max(0.0) / total
        } else {
            1.0 / kept.len() as f32
        };
        for (f, a) in fused.iter_mut().zip(&maps[h * patches..(h + 1) * patches]) {
            *f += w * a;
        }
    }
    let sum: f32 = fused.iter().sum();
    if sum <= 0.0 || !sum.is_finite() {
        return Err(RoiError::NoMass);
    }
    fused.iter_mut().for_each(|v| *v /= sum);
    Ok(fused)
}

/// The smallest set of patches whose mass reaches `top_p` of the total: patches by
/// decreasing mass (ties: lower index first) until the running sum reaches the target.
/// Returns the mask and the mass kept.
pub fn top_p_mask(map: &[f32], top_p: f32) -> Result<(Vec<bool>, f32), RoiError> {
    if !(top_p > 0.0 && top_p <= 1.0) {
        return Err(RoiError::TopP(top_p));
    }
    let total: f64 = map.iter().map(|&v| v as f64).sum();
    if total <= 0.0 || !total.is_finite() {
        return Err(RoiError::NoMass);
    }
    let mut order: Vec<usize> = (0..map.len()).collect();
    order.sort_by(|&a, &b| map[b].total_cmp(&map[a]).then(a.cmp(&b)));
    let target = top_p as f64 * total * (1.0 - 1e-6);
    let mut mask = vec![false; map.len()];
    let mut acc = 0.0f64;
    for &i in &order {
        mask[i] = true;
        acc += map[i] as f64;
        if acc >= target {
            break;
        }
    }
    Ok((mask, (acc / total) as f32))
}

/// Tight box (input pixels) around the kept cells; `None` for an empty mask.
pub fn mask_box(mask: &[bool], geometry: &CellGeometry) -> Option<BoxPx> {
    let (_, w) = geometry.grid;
    let mut out: Option<BoxPx> = None;
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        let b = geometry.cell_box(i / w, i % w);
        out = Some(match out {
            None => b,
            Some(o) => BoxPx::new(
                o.x_min.min(b.x_min),
                o.y_min.min(b.y_min),
                o.x_max.max(b.x_max),
                o.y_max.max(b.y_max),
            ),
        });
    }
    out
}

/// Rows and columns `(r0, r1, c0, c1)` (inclusive) spanned by the set cells of `[h·w]`;
/// `None` for an empty mask.
pub(crate) fn cell_bounds(
    mask: &[bool],
    grid: (usize, usize),
) -> Option<(usize, usize, usize, usize)> {
    let (h, w) = grid;
    let (mut r0, mut r1, mut c0, mut c1) = (h, 0, w, 0);
    for (i, _) in mask.iter().enumerate().filter(|(_, m)| **m) {
        r0 = r0.min(i / w);
        r1 = r1.max(i / w);
        c0 = c0.min(i % w);
        c1 = c1.max(i % w);
    }
    (r0 <= r1).then_some((r0, r1, c0, c1))
}

/// The cells of rows `r0..=r1` × columns `c0..=c1`: `[h·w]`.
pub(crate) fn cell_rectangle(b: (usize, usize, usize, usize), grid: (usize, usize)) -> Vec<bool> {
    let (r0, r1, c0, c1) = b;
    let w = grid.1;
    (0..grid.0 * w)
        .map(|i| (r0..=r1).contains(&(i / w)) && (c0..=c1).contains(&(i % w)))
        .collect()
}

/// The cells of the grid rectangle spanned by a patch mask (its tight box in cell units):
/// `[h·w]` → `[h·w]`. An empty mask gives the whole grid.
pub fn box_cells(mask: &[bool], grid: (usize, usize)) -> Vec<bool> {
    shaped_box_cells(mask, grid, BoxShape::Tight)
}

/// [`box_cells`] of the given shape: the tight rectangle, or the square around it.
pub fn shaped_box_cells(mask: &[bool], grid: (usize, usize), shape: BoxShape) -> Vec<bool> {
    match (cell_bounds(mask, grid), shape) {
        (Some(b), BoxShape::Tight) => cell_rectangle(b, grid),
        (Some(b), BoxShape::Square) => cell_rectangle(square_bounds(b, grid), grid),
        (None, _) => vec![true; grid.0 * grid.1],
    }
}

/// The square of whole cells around inclusive bounds `(r0, r1, c0, c1)`: side the larger
/// extent (at most the grid's smaller side), top-left at `floor(centre − side / 2)`, moved
/// inside the grid.
pub fn square_bounds(
    b: (usize, usize, usize, usize),
    grid: (usize, usize),
) -> (usize, usize, usize, usize) {
    let (r0, r1, c0, c1) = b;
    let side = (r1 - r0 + 1).max(c1 - c0 + 1).min(grid.0.min(grid.1));
    let start = |lo: usize, hi: usize, n: usize| -> usize {
        // centre (lo + hi + 1) / 2 in cell units; the start is floor(centre − side / 2).
        let twice = (lo + hi + 1) as i64 - side as i64;
        let s = twice.div_euclid(2).max(0) as usize;
        s.min(n - side)
    };
    let (r, c) = (start(r0, r1, grid.0), start(c0, c1, grid.1));
    (r, r + side - 1, c, c + side - 1)
}

/// The ROI box in cells (`[h·w]`) of one frame's head maps `[H·Np]` and weights `[H]`, as
/// [`extract`] draws it: the `drop_heads` lowest heads dropped, the top-p patch set, its box
/// of the configured shape.
pub fn roi_cells(
    maps: &[f32],
    weights: &[f32],
    grid: (usize, usize),
    cfg: &RoiConfig,
) -> Result<Vec<bool>, RoiError> {
    let fused = fuse_heads(maps, weights, grid.0 * grid.1, cfg.drop_heads)?;
    let (mask, _) = top_p_mask(&fused, cfg.top_p)?;
    Ok(shaped_box_cells(&mask, grid, cfg.shape))
}

/// The whole extraction for one frame. maps `[H, h·w]`, weights `[H]`.
pub fn extract(
    maps: &[f32],
    weights: &[f32],
    geometry: &CellGeometry,
    view: &ViewCrop,
    cfg: &RoiConfig,
) -> Result<Roi, RoiError> {
    let patches = geometry.grid.0 * geometry.grid.1;
    let fused = fuse_heads(maps, weights, patches, cfg.drop_heads)?;
    let (mask, mass) = top_p_mask(&fused, cfg.top_p)?;
    let cells = shaped_box_cells(&mask, geometry.grid, cfg.shape);
    let in_box = mask_box(&cells, geometry).ok_or(RoiError::NoMass)?;
    Ok(Roi {
        mask,
        fused,
        box_px: view.to_frame(&in_box, geometry.input_px),
        mass,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn square_boxes_take_the_larger_side_centred_and_stay_on_the_grid() {
        // rows 2..=3, cols 4..=8: side 5, rows centred at (2+3+1)/2 = 3 → start 3 − 2.5 → 0.
        assert_eq!(square_bounds((2, 3, 4, 8), (14, 14)), (0, 4, 4, 8));
        // one cell stays one cell
        assert_eq!(square_bounds((5, 5, 7, 7), (14, 14)), (5, 5, 7, 7));
        // at the bottom-right edge the square is moved inside
        assert_eq!(square_bounds((12, 13, 10, 13), (14, 14)), (10, 13, 10, 13));
        // wider than the grid is tall: capped at the smaller side, centred on the columns
        assert_eq!(square_bounds((0, 1, 0, 5), (3, 6)), (0, 2, 1, 3));
        // even extents: rows 4..=5 in a side-4 square start at floor(5 − 2) = 3
        assert_eq!(square_bounds((4, 5, 2, 5), (14, 14)), (3, 6, 2, 5));
        let mut m = vec![false; 16];
        m[5] = true; // (1, 1)
        m[7] = true; // (1, 3)
        let sq = shaped_box_cells(&m, (4, 4), BoxShape::Square);
        assert_eq!(sq.iter().filter(|v| **v).count(), 9, "a 3 x 3 square");
        assert!(sq[5] && sq[7]);
    }

    #[test]
    fn box_cells_fill_the_rectangle() {
        let mut m = vec![false; 12];
        m[1] = true; // (0, 1)
        m[6] = true; // (1, 2)
        let b = box_cells(&m, (3, 4));
        let want: Vec<bool> = (0..12)
            .map(|i| i / 4 <= 1 && (1..=2).contains(&(i % 4)))
            .collect();
        assert_eq!(b, want);
        assert!(box_cells(&[false; 4], (2, 2)).iter().all(|v| *v));
    }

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
    fn all_mass_on_one_patch_gives_that_patch() {
        let mut map = vec![0.0; 196];
        map[3 * 14 + 5] = 1.0;
        let (mask, mass) = top_p_mask(&map, 0.8).unwrap();
        assert_eq!(mask.iter().filter(|m| **m).count(), 1);
        assert!(mask[3 * 14 + 5]);
        assert_eq!(mass, 1.0);
        let b = mask_box(&mask, &G).unwrap();
        assert_eq!(
            (b.x_min, b.y_min, b.x_max, b.y_max),
            (80.0, 48.0, 96.0, 64.0)
        );
        // and in the stored 240 frame, offset by the centre crop
        let roi = extract(
            &[map.clone(), map.clone(), map.clone()].concat(),
            &[0.5, 0.3, 0.2],
            &G,
            &CENTER,
            &RoiConfig::default(),
        )
        .unwrap();
        assert_eq!(
            (
                roi.box_px.x_min,
                roi.box_px.y_min,
                roi.box_px.x_max,
                roi.box_px.y_max
            ),
            (88.0, 56.0, 104.0, 72.0)
        );
    }

    #[test]
    fn uniform_map_keeps_the_first_ceil_of_p_n_patches() {
        let map = vec![1.0 / 196.0; 196];
        let (mask, mass) = top_p_mask(&map, 0.8).unwrap();
        let kept = mask.iter().filter(|m| **m).count();
        assert_eq!(kept, 157, "ceil(0.8 * 196) = 157");
        assert!(mass >= 0.8 - 1e-6);
        // ties go to the lowest indices: the first 157 in row-major order
        assert!(mask[..157].iter().all(|m| *m) && mask[157..].iter().all(|m| !*m));
    }

    #[test]
    fn ties_and_the_smallest_set() {
        // 0.5, 0.3, 0.1, 0.1: p = 0.8 needs exactly two patches; p = 0.85 needs three, and of
        // the two tied 0.1 patches the lower index is taken.
        let map = [0.1, 0.5, 0.1, 0.3];
        let (mask, _) = top_p_mask(&map, 0.8).unwrap();
        assert_eq!(mask, [false, true, false, true]);
        let (mask, mass) = top_p_mask(&map, 0.85).unwrap();
        assert_eq!(mask, [true, true, false, true]);
        assert!((mass - 0.9).abs() < 1e-6);
        assert_eq!(top_p_mask(&map, 0.0).unwrap_err(), RoiError::TopP(0.0));
        assert_eq!(top_p_mask(&[0.0; 4], 0.5).unwrap_err(), RoiError::NoMass);
    }

    #[test]
    fn the_two_lowest_heads_are_dropped_and_weights_renormalised() {
        // 4 heads over 4 patches; head h puts all mass on patch h.
        let mut maps = vec![0.0; 16];
        for h in 0..4 {
            maps[h * 4 + h] = 1.0;
        }
        let fused = fuse_heads(&maps, &[0.1, 0.4, 0.2, 0.3], 4, 2).unwrap();
        // kept heads 1 (0.4) and 3 (0.3): renormalised to 4/7 and 3/7
        assert!((fused[1] - 4.0 / 7.0).abs() < 1e-6 && (fused[3] - 3.0 / 7.0).abs() < 1e-6);
        assert_eq!(fused[0], 0.0);
        assert_eq!(fused[2], 0.0);
        assert!(matches!(
            fuse_heads(&maps, &[0.5, 0.5], 4, 2),
            Err(RoiError::Shape { .. })
        ));
        assert_eq!(
            fuse_heads(&maps, &[0.25; 4], 4, 4).unwrap_err(),
            RoiError::TooManyDropped { drop: 4, heads: 4 }
        );
        let mut bad = maps.clone();
        bad[9] = f32::NAN;
        assert_eq!(
            fuse_heads(&bad, &[0.25; 4], 4, 2).unwrap_err(),
            RoiError::BadValue { head: 2, patch: 1 }
        );
    }

    #[test]
    fn cnn_cells_are_centred_on_their_receptive_field() {
        let g = CellGeometry::efficientnet_lite0();
        let b = g.cell_box(0, 0);
        assert_eq!((b.x_min, b.x_max), (7.5, 23.5));
        let b = g.cell_box(13, 13);
        assert_eq!((b.x_min, b.x_max), (215.5, 224.0), "clipped to the input");
        // a random-crop view maps back with its own offset and scale
        let v = ViewCrop {
            top: 0.0,
            left: 16.0,
            side: 224.0,
        };
        let f = v.to_frame(&BoxPx::new(0.0, 0.0, 224.0, 224.0), 224.0);
        assert_eq!(
            (f.x_min, f.y_min, f.x_max, f.y_max),
            (16.0, 0.0, 240.0, 224.0)
        );
        let small = ViewCrop {
            top: 3.0,
            left: 3.0,
            side: 78.0,
        };
        let f = small.to_frame(&BoxPx::new(112.0, 112.0, 224.0, 224.0), 224.0);
        assert_eq!((f.x_min, f.x_max), (42.0, 81.0));
    }
}
