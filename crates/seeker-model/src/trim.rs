//! Coarse-to-fine attention trimming (paper App. A.2, "Coarse-to-Fine Attention Trimming").
//!
//! Stage stride τ: the coarse Seeker trains from the start; after τ a fine Seeker (own
//! readout, own action head, same frozen tokens) sees only the tokens inside the coarse ROI
//! box; after 2τ the coarse branch's last-step head maps are pulled inside the fine ROI box:
//!
//! ```text
//! Â_h = stopgrad(Norm(M_fine_box ⊙ A_h)),   L_trim = Σ_h ω_h · KL(Â_h ‖ A_h)
//! ```
//! The head weights ω enter as constants (detached): otherwise the gate could lower the
//! loss by moving weight between heads instead of moving attention. After training only
//! the coarse branch is kept.
//!
//! The authors' code (`stage_consistency_loss` in `seeker_training_encoder.py`) differs:
//! the target box is the fine stage's square box padded by 8 px and then by one more cell
//! and squared again from its top-left corner ([`authors_target_box`]); only the coarse map's
//! `k` highest-weighted heads take part, unweighted; the student map is clamped at 1e-4;
//! and the KL is averaged over heads *and tokens* ([`trim_loss_authors`]).

use burn::prelude::*;

use crate::roi::{cell_bounds, cell_rectangle};
use crate::roi_device::top_heads;

/// Training stage at `epoch` with stage stride `tau` (in epochs, or steps).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Coarse,
    CoarseAndFine,
    Trimming,
}

pub fn stage(epoch: usize, tau: usize) -> Stage {
    if tau == 0 || epoch >= 2 * tau {
        Stage::Trimming
    } else if epoch >= tau {
        Stage::CoarseAndFine
    } else {
        Stage::Coarse
    }
}

/// A box (cells of a grid rectangle, as `roi::box_cells` gives) grown one cell per side in turn
/// (up, left, down, right, so it stays near square; clipped at the grid's edge) until it
/// holds at least `min_cells` cells or the whole grid: `[h·w]` → `[h·w]`.
pub fn grow_box(cells: &[bool], grid: (usize, usize), min_cells: usize) -> Vec<bool> {
    let (h, w) = grid;
    let Some((mut r0, mut r1, mut c0, mut c1)) = cell_bounds(cells, grid) else {
        return vec![true; h * w];
    };
    let area = |r0: usize, r1: usize, c0: usize, c1: usize| (r1 - r0 + 1) * (c1 - c0 + 1);
    let mut side = 0;
    while area(r0, r1, c0, c1) < min_cells.min(h * w) {
        match side % 4 {
            0 if r0 > 0 => r0 -= 1,
            1 if c0 > 0 => c0 -= 1,
            2 if r1 + 1 < h => r1 += 1,
            3 if c1 + 1 < w => c1 += 1,
            _ => {}
        }
        side += 1;
    }
    cell_rectangle((r0, r1, c0, c1), grid)
}

/// `L_trim`: maps `[B, H, Np]` (the coarse last-step head maps), weights `[B, H]`,
/// box_mask `[B, Np]` (1 inside the fine box), rows (optional `[B]`, 0 leaves a row out)
/// → scalar `[1]`, the sum over rows divided by B.
pub fn trim_loss(
    maps: Tensor<3>,
    weights: Tensor<2>,
    box_mask: Tensor<2>,
    rows: Option<Tensor<1>>,
) -> Tensor<1> {
    let [b, h, np] = maps.dims();
    let eps = 1e-12;
    let masked = maps.clone().detach() * box_mask.reshape([b, 1, np]);
    let target = masked.clone() / (masked.sum_dim(2) + eps);
    let kl = (target.clone() * ((target + eps).log() - (maps + eps).log()))
        .sum_dim(2)
        .reshape([b, h]);
    let per_row = (kl * weights.detach()).sum_dim(1).reshape([b]);
    match rows {
        Some(r) => (per_row * r).mean(),
        None => per_row.mean(),
    }
}

/// The authors' `L_trim` target box, in inclusive cell bounds `(r0, r1, c0, c1)`, from the
/// fine stage's square box: in pixels of the `input_px` input (cells of `input_px / S`), padded by
/// `margin_px` (8) and clamped to `[0, input_px − 1]`, padded by one more cell and clamped to
/// `[0, input_px]`, rounded out to cells, then made square from its top-left corner and
/// clipped at the grid's edge (`box_px_to_grid_mask`).
pub fn authors_target_box(
    b: (usize, usize, usize, usize),
    grid: (usize, usize),
    input_px: f32,
    margin_px: f32,
) -> (usize, usize, usize, usize) {
    let (r0, r1, c0, c1) = b;
    let axis = |lo: usize, hi: usize, n: usize| -> (i64, i64) {
        let cell = input_px / n as f32;
        let x1 = (lo as f32 * cell - margin_px).max(0.0);
        let x2 = ((hi + 1) as f32 * cell + margin_px).min(input_px - 1.0);
        let x1 = (x1 - cell).clamp(0.0, input_px);
        let x2 = (x2 + cell).clamp(0.0, input_px);
        let g1 = (x1 / input_px * n as f32).floor() as i64;
        let g2 = (x2 / input_px * n as f32).ceil() as i64; // exclusive
        (g1, g2)
    };
    let (y1, y2) = axis(r0, r1, grid.0);
    let (x1, x2) = axis(c0, c1, grid.1);
    let side = (x2 - x1).max(y2 - y1);
    let x2 = (x1 + side).min(grid.1 as i64).max(x1 + 1);
    let y2 = (y1 + side).min(grid.0 as i64).max(y1 + 1);
    (
        y1 as usize,
        (y2 - 1) as usize,
        x1 as usize,
        (x2 - 1) as usize,
    )
}

/// The authors' `L_trim`: maps `[B, H, Np]` (coarse, last round), weights `[B, H]`, box_mask
/// `[B, Np]` (1 inside [`authors_target_box`]), `keep` heads per row (their
/// `select_n_heads`, 4; ties: the lower head) → scalar `[1]`: the mean over rows, kept heads
/// and tokens of `q (ln q − ln p)`, with `q` the box-masked map renormalised (a constant) and
/// `p` the map renormalised and clamped at 1e-4.
pub fn trim_loss_authors(
    maps: Tensor<3>,
    weights: Tensor<2>,
    box_mask: Tensor<2>,
    keep: usize,
) -> Tensor<1> {
    let [b, h, np] = maps.dims();
    let keep = keep.clamp(1, h);
    let selected = top_heads(weights.detach(), keep).reshape([b, h, 1]);
    let eps = 1e-8;
    let masked = maps.clone().detach() * box_mask.reshape([b, 1, np]);
    let q = masked.clone() / (masked.sum_dim(2) + eps);
    let p = (maps.clone() / (maps.sum_dim(2) + eps)).clamp_min(1e-4);
    // q ln q is 0 where q is 0 (torch's kl_div: xlogy).
    let q_log_q = (q.clone() * (q.clone() + 1e-30).log()).mask_fill(q.clone().equal_elem(0.0), 0.0);
    let kl = q_log_q - q * p.log();
    (kl * selected).sum() / (b * keep * np) as f32
}

/// Whether each row's coarse box lies inside its fine box (both `[B, Np]`, 1 = in the box):
/// `[B]`, 1 when inside. Trimming with `trim.stop_when_inside` leaves those rows out.
pub fn inside(coarse: Tensor<2>, fine: Tensor<2>) -> Tensor<1> {
    let [b, _] = coarse.dims();
    let outside = (coarse * (fine.neg() + 1.0)).sum_dim(1).reshape([b]);
    outside.lower_elem(0.5).float()
}

/// The rows `L_trim` still applies to (`[B]`, 1 or 0), from the coarse and fine boxes (both
/// `[B, Np]`, 1 = in the box): a row leaves once its coarse box is inside its fine box (with
/// `stop_when_inside`) or holds at most `stop_below` cells (when > 0). `None`: every row.
pub fn active_rows(
    coarse: Tensor<2>,
    fine: Tensor<2>,
    stop_when_inside: bool,
    stop_below: usize,
) -> Option<Tensor<1>> {
    if !stop_when_inside && stop_below == 0 {
        return None;
    }
    let [b, _] = coarse.dims();
    let mut leave = coarse.zeros_like().sum_dim(1).reshape([b]);
    if stop_when_inside {
        leave = leave + inside(coarse.clone(), fine);
    }
    if stop_below > 0 {
        let cells = coarse.sum_dim(1).reshape([b]);
        leave = leave + cells.lower_equal_elem(stop_below as f32 + 0.5).float();
    }
    Some(leave.lower_elem(0.5).float())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stages_follow_the_stride() {
        assert_eq!(stage(0, 10), Stage::Coarse);
        assert_eq!(stage(9, 10), Stage::Coarse);
        assert_eq!(stage(10, 10), Stage::CoarseAndFine);
        assert_eq!(stage(20, 10), Stage::Trimming);
    }

    #[test]
    fn grow_box_reaches_the_floor_and_stops_at_the_edge() {
        let mut one = vec![false; 25];
        one[0] = true; // corner (0, 0): can only grow down and right
        let g = grow_box(&one, (5, 5), 9);
        let want: Vec<bool> = (0..25).map(|i| i / 5 <= 2 && i % 5 <= 2).collect();
        assert_eq!(g, want, "a 3×3 box in the corner");
        let mut mid = vec![false; 25];
        mid[12] = true; // centre (2, 2)
        let g = grow_box(&mid, (5, 5), 4);
        assert_eq!(
            g.iter().filter(|c| **c).count(),
            4,
            "grown just to the floor"
        );
        assert!(g[12] && g[7] && g[11] && g[6], "up, then left: a 2×2 box");
        assert_eq!(grow_box(&mid, (5, 5), 1), mid, "already at the floor");
        assert!(
            grow_box(&mid, (5, 5), 100).iter().all(|c| *c),
            "capped at the grid"
        );
    }

    #[test]
    fn kl_is_zero_inside_the_box_and_positive_outside() {
        let device = Device::flex();
        let inside =
            Tensor::<3>::from_floats([[[0.5, 0.5, 0.0, 0.0], [0.2, 0.8, 0.0, 0.0]]], &device);
        let w = Tensor::<2>::from_floats([[0.7, 0.3]], &device);
        let mask = Tensor::<2>::from_floats([[1.0, 1.0, 0.0, 0.0]], &device);
        let l: f32 = trim_loss(inside, w.clone(), mask.clone(), None).into_scalar::<f32>();
        assert!(l.abs() < 1e-6, "mass already inside the box: KL {l}");
        // head 0 leaks half its mass outside: KL(Â‖A) = Σ Â ln(Â/A) = ln 2 for it
        let leaky =
            Tensor::<3>::from_floats([[[0.25, 0.25, 0.25, 0.25], [0.2, 0.8, 0.0, 0.0]]], &device);
        let l: f32 = trim_loss(leaky.clone(), w.clone(), mask.clone(), None).into_scalar::<f32>();
        assert!((l - 0.7 * std::f32::consts::LN_2).abs() < 1e-5, "{l}");
        // a row left out contributes nothing
        let off = Tensor::<1>::from_floats([0.0], &device);
        let l: f32 = trim_loss(leaky, w, mask, Some(off)).into_scalar::<f32>();
        assert_eq!(l, 0.0);
    }

    fn rows(v: &[u8], np: usize) -> Tensor<2> {
        let f: Vec<f32> = v.iter().map(|&x| x as f32).collect();
        Tensor::<1>::from_floats(f.as_slice(), &Device::flex()).reshape([v.len() / np, np])
    }

    fn host(t: Tensor<1>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn a_coarse_box_inside_the_fine_box_counts_as_inside() {
        // two rows of 4 cells
        let coarse = rows(&[1, 1, 0, 0, 0, 1, 1, 0], 4);
        let fine = rows(&[1, 1, 1, 0, 0, 0, 1, 1], 4);
        assert_eq!(host(inside(coarse, fine)), [1.0, 0.0]);
    }

    #[test]
    fn rows_leave_trimming_when_inside_or_small() {
        // three rows of 4 cells: inside and 2 cells; not inside, 2 cells; not inside, 3 cells
        let coarse = || rows(&[1, 1, 0, 0, 0, 1, 1, 0, 1, 1, 1, 0], 4);
        let fine = || rows(&[1, 1, 1, 0, 0, 0, 1, 1, 0, 0, 0, 1], 4);
        assert!(active_rows(coarse(), fine(), false, 0).is_none());
        let active = |inside: bool, below: usize| {
            host(active_rows(coarse(), fine(), inside, below).unwrap())
        };
        assert_eq!(active(true, 0), [0.0, 1.0, 1.0]);
        assert_eq!(active(false, 2), [0.0, 0.0, 1.0]);
        assert_eq!(active(true, 3), [0.0, 0.0, 0.0]);
    }

    #[test]
    fn the_authors_target_box_grows_two_cells_and_squares_from_the_corner() {
        // 14 × 14 cells of 16 px: 8 px + one cell round out to two cells a side.
        assert_eq!(
            authors_target_box((5, 6, 5, 6), (14, 14), 224.0, 8.0),
            (3, 8, 3, 8)
        );
        // clipped at the top-left, then squared from the corner
        assert_eq!(
            authors_target_box((0, 0, 4, 8), (14, 14), 224.0, 8.0),
            (0, 8, 2, 10)
        );
        // at the bottom-right the square is clipped, not moved
        assert_eq!(
            authors_target_box((12, 13, 11, 13), (14, 14), 224.0, 8.0),
            (10, 13, 9, 13)
        );
    }

    #[test]
    fn the_authors_loss_is_a_mean_over_kept_heads_and_tokens() {
        let device = Device::flex();
        // Two heads; head 0 (weight 0.9) is kept, head 1 is not.
        let maps = Tensor::<1>::from_floats([0.5, 0.5, 0.0, 0.0, 0.25, 0.25, 0.25, 0.25], &device)
            .reshape([1, 2, 4]);
        let mask = Tensor::<2>::from_floats([[1.0, 0.0, 0.0, 0.0]], &device);
        let w = || Tensor::<2>::from_floats([[0.9, 0.1]], &device);
        let l = trim_loss_authors(maps.clone(), w(), mask.clone(), 1).into_scalar::<f32>();
        // q = (1, 0, 0, 0), p = (0.5, 0.5, 1e-4, 1e-4): KL = ln 2, averaged over 4 tokens.
        assert!((l - 2f32.ln() / 4.0).abs() < 1e-6, "{l}");
        let both = trim_loss_authors(maps, w(), mask, 2).into_scalar::<f32>();
        // head 1: q = (1, 0, 0, 0), p = 0.25 each: ln 4; mean over 2 heads × 4 tokens.
        assert!(
            (both - (2f32.ln() + 4f32.ln()) / 8.0).abs() < 1e-6,
            "{both}"
        );
    }

    #[test]
    fn the_gradient_moves_mass_into_the_box_and_not_the_weights() {
        let device = Device::flex().autodiff();
        let logits = Tensor::<3>::from_floats([[[0.0, 0.0, 0.0, 0.0]]], &device).require_grad();
        let w = Tensor::<2>::from_floats([[1.0]], &device).require_grad();
        let maps = burn::tensor::activation::softmax(logits.clone(), 2);
        let mask = Tensor::<2>::from_floats([[1.0, 0.0, 0.0, 1.0]], &device);
        let grads = trim_loss(maps, w.clone(), mask, None).backward();
        let g: Vec<f32> = logits
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        assert!(
            g[0] < 0.0 && g[3] < 0.0 && g[1] > 0.0 && g[2] > 0.0,
            "{g:?}"
        );
        assert!(
            w.grad(&grads).is_none(),
            "head weights must not receive a trimming gradient"
        );
    }
}
