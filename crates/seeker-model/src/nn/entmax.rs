//! α-entmax over the last dimension (Peters, Niculae & Martins 2019), the attention of the
//! authors' Seeker (α = 1.3 over the unscaled `q·k` scores).
//!
//! ```text
//! entmax_α(x)_i = [(α − 1) x_i − τ]_+^{1/(α−1)},   τ such that Σ_i entmax_α(x)_i = 1
//! ```
//! α → 1 is softmax, α = 2 is sparsemax; for α > 1 the entries below the threshold are
//! exactly zero.
//!
//! **Forward.** `f(τ) = Σ_i [(α − 1) x_i − τ]_+^{1/(α−1)} − 1` is convex and decreasing in τ,
//! and `f(max − 1) ≥ 0`. Newton's method from `τ = max − 1` therefore stays on the left of
//! the root and climbs to it monotonically (for 1 < α ≤ 2, where f is convex); a fixed number of steps on device tensors replaces the 50 bisection halvings of
//! the `entmax` package, and the result is renormalised to sum to 1 as that package does.
//!
//! **Backward.** Exact, from the entmax Jacobian, never through the iterations: with
//! `g = p^{2−α}` on the support (0 off it),
//! `∂p/∂x = diag(g) − g gᵀ / Σg`. It is applied as a straight-through term,
//! `p = stopgrad(p) + (J x − stopgrad(J x))`, where `J x = g ⊙ x − g (gᵀx) / Σg` with `g`
//! held constant: the value is `p` and the gradient is exactly `Jᵀ = J` (J is symmetric).

use burn::prelude::*;
use burn::tensor::activation::softmax;

/// At most this many Newton steps of the threshold search. From `τ = max − 1` the log of the
/// sum falls by about 1 per step while it is large (it starts at most at ln N, 5.3 for a
/// 14 × 14 grid), then converges quadratically. On the host the search stops early once every
/// row's sum is within [`TOLERANCE`] of 1; on a GPU that test would read the sums back at
/// every step, so there it takes [`device_steps`] steps without looking.
pub const NEWTON_STEPS: usize = 30;

/// The Newton steps a device search takes over `n` entries without testing convergence:
/// `⌈ln n⌉` for the linear phase, then 8 for the quadratic one (from a relative error of 1 it
/// needs 5 to reach f32 rounding), at most [`NEWTON_STEPS`].
pub fn device_steps(n: usize) -> usize {
    ((n.max(2) as f64).ln().ceil() as usize + 8).min(NEWTON_STEPS)
}

/// The largest `|Σ p − 1|` the search accepts before renormalising.
pub const TOLERANCE: f32 = 1e-6;

/// α-entmax over the last dimension of `x` `[…, N]` → `[…, N]`, summing to 1. `alpha` = 1 is
/// softmax; `alpha` must lie in [1, 2], where every Newton step is a convex function's
/// tangent (the config refuses anything else before it gets here).
/// Entries of `x` at −1e9 (a key mask's bias) come out exactly 0.
pub fn entmax<const D: usize>(x: Tensor<D>, alpha: f32) -> Tensor<D> {
    assert!(
        (1.0..=2.0).contains(&alpha),
        "entmax alpha must be in [1, 2], got {alpha}"
    );
    if alpha == 1.0 {
        return softmax(x, D - 1);
    }
    let host = crate::device::host_resident(&x.device());
    let p = threshold_search(x.clone().detach(), alpha, host);
    // g = p^{2−α} on the support.
    let support = p.clone().greater_elem(0.0);
    let g = p
        .clone()
        .powf_scalar(2.0 - alpha)
        .mask_fill(support.bool_not(), 0.0);
    let gsum = g.clone().sum_dim(D - 1);
    let jx = g.clone() * x.clone() - g.clone() * ((g * x).sum_dim(D - 1) / gsum);
    p + (jx.clone() - jx.detach())
}

/// The forward value (no gradient): Newton on τ, then renormalised. `x` `[…, N]`. With
/// `check` the search stops once converged (a read-back per step); without, it takes
/// [`device_steps`] steps.
fn threshold_search<const D: usize>(x: Tensor<D>, alpha: f32, check: bool) -> Tensor<D> {
    let last = D - 1;
    let k = 1.0 / (alpha - 1.0);
    let steps = if check {
        NEWTON_STEPS
    } else {
        device_steps(x.dims()[last])
    };
    let xs = x * (alpha - 1.0);
    let mut tau = xs.clone().max_dim(last) - 1.0;
    for _ in 0..steps {
        let y = (xs.clone() - tau.clone()).clamp_min(0.0);
        let inside = y.clone().greater_elem(0.0);
        // y^{k−1} on the support only (0^0 would count the zeros for α = 2).
        let yk1 = y
            .clone()
            .powf_scalar(k - 1.0)
            .mask_fill(inside.bool_not(), 0.0);
        let f = (yk1.clone() * y).sum_dim(last) - 1.0;
        let slope = yk1.sum_dim(last) * k;
        tau = tau + f.clone() / slope;
        if check && f.abs().max().into_scalar::<f32>() <= TOLERANCE {
            break;
        }
    }
    let y = (xs - tau).clamp_min(0.0);
    let inside = y.clone().greater_elem(0.0);
    let p = y.powf_scalar(k).mask_fill(inside.bool_not(), 0.0);
    p.clone() / p.sum_dim(last)
}

/// The attention kinds of the readout and their names in the config.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttentionKind {
    /// softmax over `q·k / √d_h` (the paper's text).
    Softmax,
    /// α-entmax over the unscaled `q·k` (the authors' code, α = 1.3).
    Entmax,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t1(v: &[f32]) -> Tensor<2> {
        Tensor::<1>::from_floats(v, &Device::flex()).reshape([1, v.len()])
    }

    fn vec2(t: Tensor<2>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// The unnormalised sum after the Newton steps: the search itself converges, the final
    /// renormalisation only removes rounding.
    fn raw_sum(x: &[f32], alpha: f32) -> f32 {
        let xs: Vec<f64> = x.iter().map(|&v| v as f64 * (alpha as f64 - 1.0)).collect();
        let p = vec2(entmax(t1(x), alpha));
        // τ from the largest entry: p_max^{α−1} = (α−1) x_max − τ.
        let (i, &pm) = p
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.total_cmp(b.1))
            .unwrap();
        let tau = xs[i] - (pm as f64).powf(alpha as f64 - 1.0);
        xs.iter()
            .map(|&v| (v - tau).max(0.0).powf(1.0 / (alpha as f64 - 1.0)))
            .sum::<f64>() as f32
    }

    #[test]
    fn alpha_two_is_sparsemax_on_hand_made_vectors() {
        // Sparsemax: p = [x − τ]_+ with τ from the sorted prefix (Martins & Astudillo 2016).
        let cases: [(&[f32], &[f32]); 4] = [
            (&[1.0, 0.5, -1.0], &[0.75, 0.25, 0.0]),
            (&[3.0, 1.0, 0.0], &[1.0, 0.0, 0.0]),
            (&[0.1, 0.2, 0.3], &[0.7 / 3.0, 1.0 / 3.0, 1.3 / 3.0]),
            (&[0.0, 0.0, 0.0, 0.0], &[0.25; 4]),
        ];
        for (x, want) in cases {
            let p = vec2(entmax(t1(x), 2.0));
            for (a, b) in p.iter().zip(want) {
                assert!(
                    (a - b).abs() < 1e-5,
                    "sparsemax({x:?}) = {p:?}, want {want:?}"
                );
            }
        }
    }

    #[test]
    fn alpha_near_one_approaches_softmax() {
        let x = [0.3f32, -1.2, 2.0, 0.0, 0.9, -0.4];
        let soft = vec2(softmax(t1(&x), 1));
        let err = |alpha: f32| {
            vec2(entmax(t1(&x), alpha))
                .iter()
                .zip(&soft)
                .map(|(a, b)| (a - b).abs())
                .fold(0.0f32, f32::max)
        };
        let (e1, e2, e3) = (err(1.1), err(1.01), err(1.001));
        assert!(e3 < 5e-3, "α = 1.001 is {e3} from softmax");
        assert!(
            e1 > e2 && e2 > e3,
            "not converging to softmax: {e1} {e2} {e3}"
        );
        assert_eq!(vec2(entmax(t1(&x), 1.0)), soft, "α = 1 is softmax itself");
    }

    #[test]
    fn sums_to_one_with_the_support_the_threshold_gives() {
        let x: Vec<f32> = (0..196)
            .map(|i| ((i * 37 % 101) as f32 / 13.0).sin() * 4.0)
            .collect();
        for alpha in [1.3f32, 1.5, 2.0] {
            let p = vec2(entmax(t1(&x), alpha));
            let s: f32 = p.iter().sum();
            assert!((s - 1.0).abs() < 1e-5, "α {alpha}: sum {s}");
            let raw = raw_sum(&x, alpha);
            assert!(
                (raw - 1.0).abs() < 1e-3,
                "α {alpha}: the search stopped at sum {raw}"
            );
            // τ from the largest entry; exactly the entries above it are non-zero.
            let (i, &pm) = p
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .unwrap();
            let a1 = alpha - 1.0;
            let tau = a1 * x[i] - pm.powf(a1);
            for (j, (&pj, &xj)) in p.iter().zip(&x).enumerate() {
                let margin = a1 * xj - tau;
                if margin > 1e-3 {
                    assert!(pj > 0.0, "α {alpha}: entry {j} above τ by {margin} is 0");
                } else if margin < -1e-3 {
                    assert_eq!(pj, 0.0, "α {alpha}: entry {j} below τ by {margin} is {pj}");
                }
            }
            let zeros = p.iter().filter(|v| **v == 0.0).count();
            assert!(zeros > 0, "α {alpha}: no exact zeros on a spread vector");
        }
        // Masked entries (the key mask's −1e9 bias) are exactly zero.
        let p = vec2(entmax(t1(&[0.1, -1e9, 0.2]), 1.3));
        assert_eq!(p[1], 0.0);
    }

    #[test]
    fn the_gradient_is_the_entmax_jacobian_by_finite_differences() {
        let device = Device::flex().autodiff();
        let x0 = [0.8f32, -0.3, 1.6, 0.2, 1.1, -2.0, 0.5];
        let w = [0.3f32, -1.0, 0.7, 2.0, -0.4, 1.5, 0.1];
        for alpha in [1.3f32, 1.5, 2.0] {
            let x = Tensor::<1>::from_floats(x0.as_slice(), &device)
                .reshape([1, 7])
                .require_grad();
            let wt = Tensor::<1>::from_floats(w.as_slice(), &device).reshape([1, 7]);
            let loss = (entmax(x.clone(), alpha) * wt).sum();
            let grads = loss.backward();
            let g: Vec<f32> = x.grad(&grads).unwrap().into_data().try_to_vec().unwrap();
            let f = |xv: &[f32]| -> f64 {
                let p = vec2(entmax(t1(xv), alpha));
                p.iter().zip(&w).map(|(a, b)| *a as f64 * *b as f64).sum()
            };
            let h = 1e-2f32;
            for i in 0..7 {
                let mut up = x0;
                let mut dn = x0;
                up[i] += h;
                dn[i] -= h;
                let fd = ((f(&up) - f(&dn)) / (2.0 * h as f64)) as f32;
                assert!(
                    (fd - g[i]).abs() < 2e-3 + 1e-2 * fd.abs(),
                    "α {alpha}, x[{i}]: backward {} vs finite difference {fd}",
                    g[i]
                );
            }
        }
    }

    #[test]
    fn batched_rows_are_independent() {
        let rows = [[0.5f32, 1.0, -0.5], [2.0, 2.0, 2.0]];
        let x =
            Tensor::<1>::from_floats(rows.concat().as_slice(), &Device::flex()).reshape([2, 1, 3]);
        let p: Vec<f32> = entmax(x, 1.3).into_data().try_to_vec().unwrap();
        let a = vec2(entmax(t1(&rows[0]), 1.3));
        assert_eq!(&p[..3], a.as_slice());
        for v in &p[3..] {
            assert!((v - 1.0 / 3.0).abs() < 1e-6);
        }
    }

    /// The device search (no convergence test, [`device_steps`] steps) gives the host's
    /// answer: rows of 49, 196 and 1 024 scores at the scales unscaled `q·k` reaches, flat
    /// and peaked, for α from 1.05 to 2.
    #[test]
    fn the_fixed_step_search_matches_the_converged_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for n in [49usize, 196, 1024] {
            for scale in [0.01f32, 1.0, 10.0, 100.0] {
                let rows = 16;
                let v: Vec<f32> = (0..rows * n)
                    .map(|i| {
                        let u: f32 = rng.random::<f32>() * 2.0 - 1.0;
                        // Every fourth row peaked: one score far above the rest.
                        if i % (4 * n) == 0 {
                            5.0 * scale
                        } else {
                            u * scale
                        }
                    })
                    .collect();
                for alpha in [1.05f32, 1.3, 1.5, 2.0] {
                    let x =
                        Tensor::<1>::from_floats(v.as_slice(), &Device::flex()).reshape([rows, n]);
                    let a = vec2(threshold_search(x.clone(), alpha, true));
                    let b = vec2(threshold_search(x, alpha, false));
                    let worst = a
                        .iter()
                        .zip(&b)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0.0f32, f32::max);
                    assert!(
                        worst <= 1e-6,
                        "n {n}, scale {scale}, alpha {alpha}: the fixed {} steps differ by {worst}",
                        device_steps(n)
                    );
                }
            }
        }
    }
}
