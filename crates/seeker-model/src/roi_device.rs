//! The ROI box of a batch of head maps, computed on the maps' device: what [`crate::roi`] draws
//! frame by frame on the host (heads dropped, top-p patch set, its tight or square box) and
//! [`crate::trim::grow_box`] grows, as tensor operations, so that a training step on a GPU
//! never reads its attention maps back (issue "Speed where the compute is", item 1).
//! [`CellBoxes::draw`] picks the path: on `flex` the host code, which is about 20 times faster
//! there (`seeker bench readout`: 2 ms against 48 ms for 128 frames of 14 × 14); on any other
//! device the tensor form.
//!
//! Every sort is a rank: entry `i` of a row ranks after every `j` with `x_j > x_i`, and after
//! the equal ones of lower index, the host's stable order. The top-p set is then the entries
//! whose mass ranked strictly before them is still short of `top_p` of the total, which is
//! the host's loop "take patches by decreasing mass until the running sum reaches the target".
//! The pairwise comparison is `[B, Np, Np]` (38 416 per frame on a 14 × 14 grid).
//!
//! Cell indices are carried as f32 (exact below 2^24). The host sums in f64, the device in
//! f32: a frame whose running sum lands within f32 rounding of the target may take one patch
//! more or less (never seen on the tests' random maps). Rows whose maps are not finite keep the
//! whole grid, as the host path's error does for the box bottleneck.

use burn::prelude::*;

use crate::error::{tensor_vec, Result};
use crate::roi::{self, cell_bounds, BoxShape, RoiConfig};

/// A batch of boxes on the grid: inclusive cell bounds `[B, 4]` as `(r0, r1, c0, c1)`.
#[derive(Debug, Clone)]
pub struct CellBoxes {
    pub bounds: Tensor<2>,
    pub grid: (usize, usize),
}

/// Rank of each entry of `x` `[B, K]` in decreasing order (0 first; ties: the lower index
/// first) → `[B, K, K]`, 1 where entry `j` (last axis) ranks before entry `i` (middle axis).
pub fn ranks_before(x: Tensor<2>) -> Tensor<3> {
    let [b, k] = x.dims();
    let device = x.device();
    let xi = x.clone().reshape([b, k, 1]);
    let xj = x.reshape([b, 1, k]);
    let diff = xj - xi; // [B, K, K]: x_j − x_i
    let greater = diff.clone().greater_elem(0.0).float();
    let equal = diff.equal_elem(0.0).float();
    // j < i: strictly below the diagonal.
    let idx = Tensor::<1, Int>::arange(0..k as i64, &device).float();
    let lower = (idx.clone().reshape([1, k, 1]) - idx.reshape([1, 1, k]))
        .greater_elem(0.0)
        .float();
    greater + equal * lower
}

/// Rank of each entry of `x` `[B, K]` in decreasing order → `[B, K]` (0 for the largest).
pub fn descending_rank(x: Tensor<2>) -> Tensor<2> {
    let [b, k] = x.dims();
    ranks_before(x).sum_dim(2).reshape([b, k])
}

/// 1 for the `keep` highest-weighted heads of each row of `weights` `[B, H]` (ties: the lower
/// head), else 0 → `[B, H]`.
pub fn top_heads(weights: Tensor<2>, keep: usize) -> Tensor<2> {
    descending_rank(weights).lower_elem(keep as f32).float()
}

/// [`crate::roi::fuse_heads`] on a batch: maps `[B, H, Np]`, weights `[B, H]`, the `drop`
/// lowest-weighted heads dropped → fused `[B, Np]` summing to 1 per row.
pub fn fuse_heads(maps: Tensor<3>, weights: Tensor<2>, drop: usize) -> Tensor<2> {
    let [b, h, np] = maps.dims();
    let keep = top_heads(weights.clone(), h - drop.min(h - 1));
    let w = weights.clamp_min(0.0) * keep.clone();
    // The kept weights' total `[B, 1]`; where it is ≤ 0, the kept heads count equally.
    let total = w.clone().sum_dim(1);
    let uniform = keep.clone() / keep.sum_dim(1);
    let w = (w / total.clone().clamp_min(1e-30))
        .mask_where(total.lower_equal_elem(0.0).expand([b, h]), uniform);
    let fused = (maps * w.reshape([b, h, 1])).sum_dim(1).reshape([b, np]);
    fused.clone() / fused.sum_dim(1)
}

/// [`crate::roi::top_p_mask`] on a batch: fused `[B, Np]` → 1 for the top-p patch set `[B, Np]`.
pub fn top_p_mask(fused: Tensor<2>, top_p: f32) -> Tensor<2> {
    let [b, np] = fused.dims();
    let before = ranks_before(fused.clone()); // [B, Np, Np]
    let mass_before = before
        .matmul(fused.clone().reshape([b, np, 1]))
        .reshape([b, np]);
    let target = fused.sum_dim(1) * (top_p as f64 * (1.0 - 1e-6)) as f32; // [B, 1]
    mass_before.lower(target.expand([b, np])).float()
}

/// Row and column of every cell of the grid, f32 `[1, Np]` each.
fn cell_coords(grid: (usize, usize), device: &Device) -> (Tensor<2>, Tensor<2>) {
    let (h, w) = grid;
    let idx = Tensor::<1, Int>::arange(0..(h * w) as i64, device);
    let rows = idx.clone().div_scalar(w as i64).float().reshape([1, h * w]);
    let cols = idx.remainder_scalar(w as i64).float().reshape([1, h * w]);
    (rows, cols)
}

impl CellBoxes {
    /// The ROI boxes of maps `[B, H, Np]` and weights `[B, H]` (as extraction draws them),
    /// grown to at least `min_cells` cells: read back and drawn frame by frame by the host code
    /// on a host-resident device, drawn by [`roi_boxes`] on the device anywhere else. Rows
    /// whose maps are not finite keep the whole grid on both paths.
    pub fn draw(
        maps: Tensor<3>,
        weights: Tensor<2>,
        grid: (usize, usize),
        cfg: &RoiConfig,
        min_cells: usize,
    ) -> Result<CellBoxes> {
        let device = maps.device();
        if !crate::device::host_resident(&device) {
            return Ok(roi_boxes(maps, weights, grid, cfg).grow(min_cells));
        }
        let [b, h, np] = maps.dims();
        let m = tensor_vec(maps)?;
        let w = tensor_vec(weights)?;
        let mut bounds = Vec::with_capacity(4 * b);
        for i in 0..b {
            let cells = roi::roi_cells(
                &m[i * h * np..(i + 1) * h * np],
                &w[i * h..(i + 1) * h],
                grid,
                cfg,
            )
            .map(|c| crate::trim::grow_box(&c, grid, min_cells));
            let (r0, r1, c0, c1) = cells.ok().and_then(|c| cell_bounds(&c, grid)).unwrap_or((
                0,
                grid.0 - 1,
                0,
                grid.1 - 1,
            ));
            bounds.extend([r0, r1, c0, c1].map(|v| v as f32));
        }
        Ok(CellBoxes {
            bounds: Tensor::<1>::from_floats(bounds.as_slice(), &device).reshape([b, 4]),
            grid,
        })
    }

    /// The tight box of each row's set cells, `mask` `[B, Np]` (1 = set); an empty row gives
    /// the whole grid, as [`crate::roi::box_cells`] does.
    pub fn around(mask: Tensor<2>, grid: (usize, usize)) -> CellBoxes {
        let [b, np] = mask.dims();
        let device = mask.device();
        let (rows, cols) = cell_coords(grid, &device);
        let set = mask.greater_elem(0.5);
        let big = 1e6;
        let min_of = |c: &Tensor<2>| {
            c.clone()
                .expand([b, np])
                .mask_fill(set.clone().bool_not(), big)
                .min_dim(1)
        };
        let max_of = |c: &Tensor<2>| {
            c.clone()
                .expand([b, np])
                .mask_fill(set.clone().bool_not(), -big)
                .max_dim(1)
        };
        let (r0, r1, c0, c1) = (min_of(&rows), max_of(&rows), min_of(&cols), max_of(&cols));
        let empty = r0.clone().greater_elem(big / 2.0);
        let full = |v: Tensor<2>, whole: f32| v.mask_fill(empty.clone(), whole);
        let bounds = Tensor::cat(
            vec![
                full(r0, 0.0),
                full(r1, (grid.0 - 1) as f32),
                full(c0, 0.0),
                full(c1, (grid.1 - 1) as f32),
            ],
            1,
        );
        CellBoxes { bounds, grid }
    }

    fn parts(&self) -> [Tensor<2>; 4] {
        let [b, _] = self.bounds.dims();
        [0, 1, 2, 3].map(|i| self.bounds.clone().narrow(1, i, 1).reshape([b, 1]))
    }

    fn from_parts(parts: [Tensor<2>; 4], grid: (usize, usize)) -> CellBoxes {
        CellBoxes {
            bounds: Tensor::cat(parts.to_vec(), 1),
            grid,
        }
    }

    /// [`crate::roi::square_bounds`]: the square of whole cells around each box, side the larger
    /// extent (at most the grid's smaller side), top-left at `floor(centre − side / 2)`, moved
    /// inside the grid.
    pub fn square(&self) -> CellBoxes {
        let (h, w) = self.grid;
        let [r0, r1, c0, c1] = self.parts();
        let side = (r1.clone() - r0.clone() + 1.0)
            .max_pair(c1.clone() - c0.clone() + 1.0)
            .clamp_max(h.min(w) as f32);
        let start = |lo: Tensor<2>, hi: Tensor<2>, n: usize| {
            ((lo + hi + 1.0 - side.clone()) / 2.0)
                .floor()
                .clamp_min(0.0)
                .min_pair(side.clone().neg() + n as f32)
        };
        let (r, c) = (start(r0, r1, h), start(c0, c1, w));
        CellBoxes::from_parts(
            [r.clone(), r + side.clone() - 1.0, c.clone(), c + side - 1.0],
            self.grid,
        )
    }

    /// [`crate::trim::grow_box`]: each box grown one cell per side in turn (up, left, down,
    /// right; clipped at the grid's edge) until it holds at least `min_cells` cells. The host
    /// stops when every box is large enough; here every box takes the `4 · max(h, w)` turns
    /// after which any box is the whole grid, a finished box no longer changing.
    pub fn grow(&self, min_cells: usize) -> CellBoxes {
        let (h, w) = self.grid;
        let target = min_cells.min(h * w) as f32;
        if target <= 1.0 {
            return self.clone();
        }
        let [mut r0, mut r1, mut c0, mut c1] = self.parts();
        for side in 0..4 * h.max(w) {
            let area = (r1.clone() - r0.clone() + 1.0) * (c1.clone() - c0.clone() + 1.0);
            let short = area.lower_elem(target).float();
            match side % 4 {
                0 => r0 = r0.clone() - short * r0.greater_elem(0.0).float(),
                1 => c0 = c0.clone() - short * c0.greater_elem(0.0).float(),
                2 => r1 = r1.clone() + short * r1.lower_elem((h - 1) as f32).float(),
                _ => c1 = c1.clone() + short * c1.lower_elem((w - 1) as f32).float(),
            }
        }
        CellBoxes::from_parts([r0, r1, c0, c1], self.grid)
    }

    /// The authors' `L_trim` target ([`crate::trim::authors_target_box`]) of each box: in pixels
    /// of the `input_px` input padded by `margin_px` and clamped, padded by one more cell,
    /// rounded out to cells, then squared from its top-left corner and clipped at the grid.
    pub fn authors_target(&self, input_px: f32, margin_px: f32) -> CellBoxes {
        let (h, w) = self.grid;
        let [r0, r1, c0, c1] = self.parts();
        let axis = |lo: Tensor<2>, hi: Tensor<2>, n: usize| {
            let cell = input_px / n as f32;
            let x1 = (lo * cell - margin_px).clamp_min(0.0);
            let x2 = ((hi + 1.0) * cell + margin_px).clamp_max(input_px - 1.0);
            let x1 = (x1 - cell).clamp(0.0, input_px);
            let x2 = (x2 + cell).clamp(0.0, input_px);
            let g1 = (x1 / input_px * n as f32).floor();
            let g2 = (x2 / input_px * n as f32).ceil(); // exclusive
            (g1, g2)
        };
        let (y1, y2) = axis(r0, r1, h);
        let (x1, x2) = axis(c0, c1, w);
        let side = (x2 - x1.clone()).max_pair(y2 - y1.clone());
        let x2 = (x1.clone() + side.clone())
            .clamp_max(w as f32)
            .max_pair(x1.clone() + 1.0);
        let y2 = (y1.clone() + side)
            .clamp_max(h as f32)
            .max_pair(y1.clone() + 1.0);
        CellBoxes::from_parts([y1, y2 - 1.0, x1, x2 - 1.0], self.grid)
    }

    /// The cells inside each box: `[B, Np]`, 1 inside.
    pub fn cells(&self) -> Tensor<2> {
        let [b, _] = self.bounds.dims();
        let np = self.grid.0 * self.grid.1;
        let (rows, cols) = cell_coords(self.grid, &self.bounds.device());
        let [r0, r1, c0, c1] = self.parts();
        let within = |c: &Tensor<2>, lo: Tensor<2>, hi: Tensor<2>| {
            let c = c.clone().expand([b, np]);
            c.clone().greater_equal(lo.expand([b, np])).float()
                * c.lower_equal(hi.expand([b, np])).float()
        };
        within(&rows, r0, r1) * within(&cols, c0, c1)
    }
}

/// [`crate::roi::roi_cells`] on a batch: maps `[B, H, Np]` and weights `[B, H]` → the boxes of
/// the configured shape around each row's top-p set. Rows whose maps are not finite get the
/// whole grid.
pub fn roi_boxes(
    maps: Tensor<3>,
    weights: Tensor<2>,
    grid: (usize, usize),
    cfg: &RoiConfig,
) -> CellBoxes {
    let fused = fuse_heads(maps, weights, cfg.drop_heads);
    let [b, np] = fused.dims();
    let bad = fused.clone().sum_dim(1).is_nan();
    let mask = top_p_mask(fused, cfg.top_p);
    let mask = mask.mask_fill(bad.expand([b, np]), 0.0);
    let tight = CellBoxes::around(mask, grid);
    match cfg.shape {
        BoxShape::Tight => tight,
        BoxShape::Square => tight.square(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::roi;
    use crate::trim;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn host(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// Head maps with a few sharp peaks (what trained maps look like) and flat ones.
    fn random_maps(rng: &mut ChaCha8Rng, b: usize, h: usize, np: usize) -> (Vec<f32>, Vec<f32>) {
        let mut maps = vec![0.0f32; b * h * np];
        for row in maps.chunks_mut(np) {
            let sharp = rng.random_bool(0.5);
            for v in row.iter_mut() {
                let u: f32 = rng.random();
                *v = if sharp { u.powi(12) } else { 0.2 + u };
            }
            let s: f32 = row.iter().sum();
            row.iter_mut().for_each(|v| *v /= s);
        }
        let mut weights = vec![0.0f32; b * h];
        for row in weights.chunks_mut(h) {
            for v in row.iter_mut() {
                *v = rng.random::<f32>() + 1e-3;
            }
            let s: f32 = row.iter().sum();
            row.iter_mut().for_each(|v| *v /= s);
        }
        (maps, weights)
    }

    fn tensors(
        maps: &[f32],
        weights: &[f32],
        b: usize,
        h: usize,
        np: usize,
    ) -> (Tensor<3>, Tensor<2>) {
        let d = Device::flex();
        (
            Tensor::<1>::from_floats(maps, &d).reshape([b, h, np]),
            Tensor::<1>::from_floats(weights, &d).reshape([b, h]),
        )
    }

    #[test]
    fn the_device_boxes_are_the_host_boxes() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for (grid, h, drop, top_p, shape, min_cells) in [
            ((14, 14), 6, 2, 0.8, BoxShape::Tight, 0),
            ((14, 14), 6, 2, 0.8, BoxShape::Square, 16),
            ((7, 7), 8, 2, 0.5, BoxShape::Tight, 4),
            ((7, 7), 6, 0, 0.95, BoxShape::Square, 0),
            ((5, 9), 4, 1, 0.3, BoxShape::Tight, 12),
        ] {
            let (b, np) = (48, grid.0 * grid.1);
            let (maps, weights) = random_maps(&mut rng, b, h, np);
            let cfg = RoiConfig {
                top_p,
                drop_heads: drop,
                shape,
            };
            let (m, w) = tensors(&maps, &weights, b, h, np);
            let boxes = roi_boxes(m.clone(), w.clone(), grid, &cfg).grow(min_cells);
            let cells = host(boxes.cells());
            // On flex `draw` takes the host path: the same boxes.
            let drawn = CellBoxes::draw(m.clone(), w.clone(), grid, &cfg, min_cells).unwrap();
            assert_eq!(
                host(drawn.bounds),
                host(boxes.bounds.clone()),
                "grid {grid:?} {shape:?}"
            );
            let fused = host(fuse_heads(m, w, drop));
            for i in 0..b {
                let want_fused = roi::fuse_heads(
                    &maps[i * h * np..(i + 1) * h * np],
                    &weights[i * h..(i + 1) * h],
                    np,
                    drop,
                )
                .unwrap();
                for (a, e) in fused[i * np..(i + 1) * np].iter().zip(&want_fused) {
                    assert!((a - e).abs() <= 1e-6, "fused row {i}: {a} against {e}");
                }
                let want = roi::roi_cells(
                    &maps[i * h * np..(i + 1) * h * np],
                    &weights[i * h..(i + 1) * h],
                    grid,
                    &cfg,
                )
                .unwrap();
                let want = trim::grow_box(&want, grid, min_cells);
                let got: Vec<bool> = cells[i * np..(i + 1) * np]
                    .iter()
                    .map(|&v| v > 0.5)
                    .collect();
                assert_eq!(
                    got, want,
                    "grid {grid:?} {shape:?} min {min_cells}, row {i}"
                );
            }
        }
    }

    #[test]
    fn ranks_break_ties_by_index_and_top_p_keeps_the_first_patch() {
        let d = Device::flex();
        let x = Tensor::<1>::from_floats([0.2, 0.5, 0.2, 0.1], &d).reshape([1, 4]);
        assert_eq!(host(descending_rank(x.clone())), vec![1.0, 0.0, 2.0, 3.0]);
        assert_eq!(host(top_heads(x.clone(), 2)), vec![1.0, 1.0, 0.0, 0.0]);
        // top_p below the largest patch's share still keeps that patch, and only it.
        let p = Tensor::<1>::from_floats([0.1, 0.6, 0.2, 0.1], &d).reshape([1, 4]);
        assert_eq!(host(top_p_mask(p.clone(), 0.3)), vec![0.0, 1.0, 0.0, 0.0]);
        // 0.6 + 0.2 reaches 0.8 exactly (up to the host's 1e-6 slack): two patches.
        assert_eq!(host(top_p_mask(p, 0.8)), vec![0.0, 1.0, 1.0, 0.0]);
    }

    #[test]
    fn the_authors_target_box_is_the_host_one() {
        let d = Device::flex();
        for grid in [(14, 14), (7, 7), (16, 16)] {
            let mut rows = Vec::new();
            let mut want = Vec::new();
            for r0 in 0..grid.0 {
                for r1 in r0..grid.0 {
                    let b = (r0, r1, grid.1 - 1 - r1.min(grid.1 - 1), grid.1 - 1);
                    rows.extend([b.0, b.1, b.2, b.3].map(|v| v as f32));
                    want.push(trim::authors_target_box(b, grid, 224.0, 8.0));
                }
            }
            let n = want.len();
            let boxes = CellBoxes {
                bounds: Tensor::<1>::from_floats(rows.as_slice(), &d).reshape([n, 4]),
                grid,
            };
            let got = host(boxes.authors_target(224.0, 8.0).bounds);
            for (i, w) in want.iter().enumerate() {
                let g = &got[4 * i..4 * i + 4];
                assert_eq!(
                    (g[0] as usize, g[1] as usize, g[2] as usize, g[3] as usize),
                    *w,
                    "grid {grid:?}, box {i}"
                );
            }
        }
    }

    #[test]
    fn a_row_without_finite_maps_keeps_the_whole_grid() {
        let d = Device::flex();
        let (b, h, np) = (2, 2, 4);
        // Row 0: a NaN in its first head. Row 1: both heads on patch 0 alone.
        let mut maps = vec![0.25f32; b * h * np];
        maps[0] = f32::NAN;
        maps[8..].copy_from_slice(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]);
        let cfg = RoiConfig {
            drop_heads: 0,
            ..RoiConfig::default()
        };
        let (m, w) = (
            Tensor::<1>::from_floats(maps.as_slice(), &d).reshape([b, h, np]),
            Tensor::<1>::from_floats([0.5, 0.5, 0.9, 0.1], &d).reshape([b, h]),
        );
        let cells = host(roi_boxes(m.clone(), w.clone(), (2, 2), &cfg).cells());
        assert_eq!(cells, [1.0, 1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0]);
        let drawn = host(CellBoxes::draw(m, w, (2, 2), &cfg, 0).unwrap().cells());
        assert_eq!(
            drawn, cells,
            "the host path keeps the grid for the NaN row too"
        );
    }
}
