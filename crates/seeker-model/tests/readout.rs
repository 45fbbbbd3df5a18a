//! The readout: shapes and normalisation, key masking, and an autodiff gradient check
//! against finite differences.

use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seeker_model::readout::{AttentionKind, ComposerKind, ContextKind, GatingKind, ReadoutConfig};

fn tiny(token_dim: usize, grid: usize) -> ReadoutConfig {
    ReadoutConfig::new(token_dim, grid, grid, 3, 6)
        .with_dim(16)
        .with_heads(4)
        .with_film_hidden(16)
}

/// The same readout as the authors build theirs: α-entmax, three rounds, cosine gating, a
/// head-sized context and their query composer.
fn tiny_authors(token_dim: usize, grid: usize) -> ReadoutConfig {
    tiny(token_dim, grid)
        .with_attention(AttentionKind::Entmax)
        .with_steps(3)
        .with_gating(GatingKind::Cosine)
        .with_context(ContextKind::Head)
        .with_composer(ComposerKind::Authors)
}

fn values(t: Tensor<2>) -> Vec<f32> {
    t.into_data().try_to_vec::<f32>().unwrap()
}

#[test]
fn outputs_have_their_shapes_and_sum_to_one() {
    outputs_check(tiny(5, 3), 16);
}

#[test]
fn the_authors_readout_has_its_shapes_sums_and_exact_zeros() {
    outputs_check(tiny_authors(5, 3), 4);
    // The authors' N(0, 0.02²) weights give nearly equal scores on unit tokens; on tokens
    // 1000× larger the scores spread by several units and α-entmax puts exact zeros on the
    // tokens more than 1/(α − 1) below the best (the module's own tests set it against
    // softmax).
    let device = Device::flex();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let tok: Vec<f32> = (0..2 * 9 * 5)
        .map(|_| rng.random_range(-1000.0..1000.0))
        .collect();
    let tokens = Tensor::<1>::from_floats(tok.as_slice(), &device).reshape([2, 9, 5]);
    let task = Tensor::<2>::ones([2, 6], &device);
    let state = Tensor::<2>::zeros([2, 3], &device);
    let out = tiny_authors(5, 3)
        .init(&device)
        .forward(tokens, task, state, None)
        .unwrap();
    let maps: Vec<f32> = out.head_maps.into_data().try_to_vec().unwrap();
    let zeros = maps.iter().filter(|v| **v == 0.0).count();
    assert!(
        zeros > 0 && zeros < maps.len(),
        "{zeros} exact zeros of {}",
        maps.len()
    );
    for row in maps.chunks(9) {
        let s: f32 = row.iter().sum();
        assert!((s - 1.0).abs() < 1e-5, "{s}");
    }
}

/// With `token_norm` the readout sees each token only up to its channel mean and scale: a
/// token scaled by its own positive factor and shifted by its own offset gives the same
/// outputs (to 1e-4 relative; the factors span 0.1–50, as CNN token norms do), where the
/// readout without it changes.
#[test]
fn token_norm_makes_the_readout_blind_to_each_tokens_scale_and_offset() {
    let device = Device::flex();
    device.seed(3);
    let normal = burn::tensor::Distribution::Normal(0.0, 1.0);
    let tokens = Tensor::<3>::random([2, 9, 5], normal, &device);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let scale: Vec<f32> = (0..18).map(|_| rng.random_range(0.1..50.0)).collect();
    let shift: Vec<f32> = (0..18).map(|_| rng.random_range(-20.0..20.0)).collect();
    let scale = Tensor::<1>::from_floats(scale.as_slice(), &device).reshape([2, 9, 1]);
    let shift = Tensor::<1>::from_floats(shift.as_slice(), &device).reshape([2, 9, 1]);
    let moved = tokens.clone() * scale + shift;
    let task = Tensor::<2>::random([2, 6], normal, &device);
    let state = Tensor::<2>::random([2, 3], normal, &device);
    for (cfg, name) in [(tiny(5, 3), "paper"), (tiny_authors(5, 3), "authors")] {
        let worst = |token_norm: bool| {
            let r = cfg.clone().with_token_norm(token_norm).init(&device);
            let a = r
                .forward(tokens.clone(), task.clone(), state.clone(), None)
                .unwrap();
            let b = r
                .forward(moved.clone(), task.clone(), state.clone(), None)
                .unwrap();
            [(a.context, b.context), (a.fused, b.fused)]
                .into_iter()
                .flat_map(|(x, y)| {
                    values(x)
                        .into_iter()
                        .zip(values(y))
                        .map(|(x, y)| (x - y).abs() / (1e-3 + x.abs()))
                        .collect::<Vec<_>>()
                })
                .fold(0.0f32, f32::max)
        };
        let (with, without) = (worst(true), worst(false));
        assert!(with < 1e-4, "{name}: token_norm outputs moved by {with}");
        assert!(without > 1e-2, "{name}: without token_norm only {without}");
    }
}

/// Shapes, sums and key masking of one readout; returns its unmasked fused map.
fn outputs_check(cfg: ReadoutConfig, context_dim: usize) -> Vec<f32> {
    let device = Device::flex();
    let r = cfg.init(&device);
    let tokens = Tensor::<3>::random(
        [2, 9, 5],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &device,
    );
    let task = Tensor::<2>::random(
        [2, 6],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &device,
    );
    let state = Tensor::<2>::random(
        [2, 3],
        burn::tensor::Distribution::Normal(0.0, 1.0),
        &device,
    );
    let out = r
        .forward(tokens.clone(), task.clone(), state.clone(), None)
        .unwrap();
    assert_eq!(out.context.dims(), [2, context_dim]);
    let unmasked = values(out.fused.clone());
    assert_eq!(out.fused.dims(), [2, 9]);
    assert_eq!(out.head_maps.dims(), [2, 4, 9]);
    assert_eq!(out.head_weights.dims(), [2, 4]);
    for row in values(out.fused.sum_dim(1))
        .iter()
        .chain(values(out.head_weights.sum_dim(1)).iter())
    {
        assert!((row - 1.0).abs() < 1e-5, "{row}");
    }
    // masked keys get no attention, and the rest still sums to one
    let mask = Tensor::<2>::from_floats(
        [
            [1.0, 1.0, 0.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0],
            [0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0],
        ],
        &device,
    );
    let out = r.forward(tokens, task, state, Some(mask)).unwrap();
    let f = values(out.fused);
    assert!(f[2] < 1e-6 && f[4] < 1e-6 && f[5] < 1e-6);
    assert!(
        (f[9 + 4] - 1.0).abs() < 1e-5,
        "a single kept key takes all the mass"
    );
    unmasked
}

#[test]
fn autodiff_gradient_matches_finite_differences() {
    gradient_check(tiny(4, 2));
    // Through α-entmax's Jacobian, three rounds, cosine gating and the authors' composer.
    gradient_check(tiny_authors(4, 2));
}

fn gradient_check(cfg: ReadoutConfig) {
    let device = Device::flex().autodiff();
    let cdim = cfg.context_dim();
    let r = cfg.init(&device);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let tok: Vec<f32> = (0..16).map(|_| rng.random_range(-1.0..1.0)).collect();
    let task = Tensor::<2>::from_floats([[0.3, -0.2, 0.5, 0.1, -0.4, 0.2]], &device);
    let state = Tensor::<2>::from_floats([[0.1, 0.7, -0.3]], &device);
    let probe_c: Vec<f32> = (0..cdim).map(|_| rng.random_range(-1.0..1.0)).collect();
    let probe_a: Vec<f32> = (0..4).map(|_| rng.random_range(-1.0..1.0)).collect();
    let objective = |tok: &[f32], grad: bool| {
        let mut t = Tensor::<1>::from_floats(tok, &device).reshape([1, 4, 4]);
        if grad {
            t = t.require_grad();
        }
        let out = r
            .forward(t.clone(), task.clone(), state.clone(), None)
            .unwrap();
        let loss = (out.context
            * Tensor::<1>::from_floats(probe_c.as_slice(), &device).reshape([1, cdim]))
        .sum()
            + (out.fused * Tensor::<1>::from_floats(probe_a.as_slice(), &device).reshape([1, 4]))
                .sum()
                * 3.0;
        (loss, t)
    };
    let (loss, t) = objective(&tok, true);
    let grads = loss.backward();
    let g: Vec<f32> = t
        .grad(&grads)
        .unwrap()
        .into_data()
        .try_to_vec::<f32>()
        .unwrap();
    let f = |v: &[f32]| -> f64 { objective(v, false).0.into_scalar::<f32>() as f64 };
    let eps = 1e-2f32;
    let mut worst = 0.0f64;
    for i in 0..16 {
        let mut up = tok.clone();
        up[i] += eps;
        let mut down = tok.clone();
        down[i] -= eps;
        let fd = (f(&up) - f(&down)) / (2.0 * eps as f64);
        let err = (fd - g[i] as f64).abs() / (1e-2 + fd.abs().max(g[i].abs() as f64));
        worst = worst.max(err);
    }
    assert!(worst < 0.05, "relative gradient error {worst}");
}

#[test]
fn the_fast_form_equals_the_direct_one_with_its_gradients() {
    // K/V-free attention (forward) against K and V formed for every token (forward_direct):
    // same maps, weights and context, with and without the position embedding and a key
    // mask, and the same gradients for tokens, task and state.
    let device = Device::flex().autodiff();
    device.seed(11);
    let normal = burn::tensor::Distribution::Normal(0.0, 1.0);
    for (grid, masked, authors, token_norm) in [
        (3, false, false, false),
        (3, true, false, false),
        (2, true, false, false),
        (3, false, true, false),
        (3, true, true, false),
        (3, true, false, true),
        (3, false, true, true),
    ] {
        let cfg = if authors {
            tiny_authors(5, 3)
        } else {
            tiny(5, 3).with_steps(2)
        }
        .with_token_norm(token_norm);
        let cdim = cfg.context_dim();
        let r = cfg.init(&device);
        let np = grid * grid; // a 2×2 grid on a 3×3 readout: no position embedding
        let mk = |shape: [usize; 2]| Tensor::<2>::random(shape, normal, &device);
        let tokens = Tensor::<3>::random([3, np, 5], normal, &device);
        let (task, state) = (mk([3, 6]), mk([3, 3]));
        let mask = masked.then(|| {
            let m: Vec<f32> = (0..3 * np).map(|i| ((i % 3) != 1) as u8 as f32).collect();
            Tensor::<1>::from_floats(m.as_slice(), &device).reshape([3, np])
        });
        let probe_c = mk([3, cdim]);
        let probe_a = mk([3, np]);
        let run = |fast: bool| {
            let (t, z, s) = (
                tokens.clone().require_grad(),
                task.clone().require_grad(),
                state.clone().require_grad(),
            );
            let out = if fast {
                r.forward(t.clone(), z.clone(), s.clone(), mask.clone())
                    .unwrap()
            } else {
                r.forward_direct(t.clone(), z.clone(), s.clone(), mask.clone())
                    .unwrap()
            };
            let loss = (out.context.clone() * probe_c.clone()).sum()
                + (out.fused.clone() * probe_a.clone()).sum() * 3.0
                + (out.head_weights.clone() * out.head_weights.clone()).sum();
            let grads = loss.backward();
            let g = |x: &Tensor<2>| values(x.grad(&grads).unwrap());
            let gt: Vec<f32> = t.grad(&grads).unwrap().into_data().try_to_vec().unwrap();
            (
                [
                    values(out.context.inner()),
                    values(out.fused.inner()),
                    values(out.head_weights.inner()),
                ],
                [gt, g(&z), g(&s)],
            )
        };
        let (fast, fast_g) = run(true);
        let (direct, direct_g) = run(false);
        let what = [
            "context",
            "fused map",
            "head weights",
            "d tokens",
            "d task",
            "d state",
        ];
        for (i, (a, b)) in fast
            .iter()
            .chain(&fast_g)
            .zip(direct.iter().chain(&direct_g))
            .enumerate()
        {
            let worst = a
                .iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs() / (1.0 + y.abs()))
                .fold(0.0f32, f32::max);
            assert!(
                worst < 1e-5,
                "grid {grid} mask {masked} authors {authors} token_norm {token_norm}: {} differs by {worst}",
                what[i]
            );
        }
    }
}

/// The box bottleneck pools the last round from the ROI box only: with one round and one head
/// (so that the head weights play no part), its context is the key-masked readout's over that box, the maps stay the unmasked ones, and (straight
/// through) a token outside the box still gets a gradient, where a key mask gives it none.
#[test]
fn the_box_bottleneck_pools_inside_the_box_with_the_full_gradient() {
    use seeker_model::roi::{roi_cells, RoiConfig};
    let device = Device::flex().autodiff();
    let grid = 4;
    let np = grid * grid;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let tok: Vec<f32> = (0..np * 5).map(|_| rng.random_range(-6.0..6.0)).collect();
    let tokens = |grad: bool| {
        let t = Tensor::<1>::from_floats(tok.as_slice(), &device).reshape([1, np, 5]);
        if grad {
            t.require_grad()
        } else {
            t
        }
    };
    let task = Tensor::<2>::from_floats([[0.9, -0.4, 0.5, 0.1, -0.8, 0.2]], &device);
    let state = Tensor::<2>::from_floats([[0.1, 0.7, -0.3]], &device);
    let bn = RoiConfig {
        top_p: 0.2,
        drop_heads: 0,
        ..RoiConfig::default()
    };
    // The initialisation draws from burn's process-wide generator, which the other tests of
    // this binary draw from at the same time: it cannot be seeded here. Some draws (1 run in
    // 6 here) give a box that is the whole 4 × 4 grid; the test needs a smaller box, and
    // draws again until it has one.
    let (mut r, plain, inside) = (0..40)
        .find_map(|_| {
            let r = tiny(5, grid).with_steps(1).with_heads(1).init(&device);
            let plain = r
                .forward(tokens(false), task.clone(), state.clone(), None)
                .unwrap();
            let maps: Vec<f32> = plain.head_maps.clone().into_data().try_to_vec().unwrap();
            let weights = values(plain.head_weights.clone());
            let inside = roi_cells(&maps, &weights, (grid, grid), &bn).unwrap();
            let n_in = inside.iter().filter(|v| **v).count();
            (n_in > 0 && n_in < np).then_some((r, plain, inside))
        })
        .expect("40 initialisations gave no box smaller than the grid");
    let key: Vec<f32> = inside.iter().map(|&v| if v { 1.0 } else { 0.0 }).collect();
    let key = Tensor::<1>::from_floats(key.as_slice(), &device).reshape([1, np]);

    r.set_bottleneck(Some(bn));
    let t_bn = tokens(true);
    let out = r
        .forward(t_bn.clone(), task.clone(), state.clone(), None)
        .unwrap();
    r.set_bottleneck(None);
    let t_key = tokens(true);
    let keyed = r
        .forward(t_key.clone(), task.clone(), state.clone(), Some(key))
        .unwrap();
    let (c, k) = (values(out.context.clone()), values(keyed.context.clone()));
    for (a, b) in c.iter().zip(&k) {
        assert!((a - b).abs() < 1e-5, "context {a} vs key-masked {b}");
    }
    for (a, b) in values(out.fused.clone()).iter().zip(values(plain.fused)) {
        assert!((a - b).abs() < 1e-6, "the maps are the unmasked ones");
    }
    let outside = inside.iter().position(|v| !*v).unwrap();
    let row = |gv: Vec<f32>| -> f32 {
        gv[outside * 5..outside * 5 + 5]
            .iter()
            .map(|v| v.abs())
            .sum()
    };
    let g = out.context.sum().backward();
    let gv: Vec<f32> = t_bn.grad(&g).unwrap().into_data().try_to_vec().unwrap();
    assert!(
        row(gv) > 1e-6,
        "straight through: a gradient outside the box"
    );
    let g = keyed.context.sum().backward();
    let gv: Vec<f32> = t_key.grad(&g).unwrap().into_data().try_to_vec().unwrap();
    assert!(row(gv) < 1e-9, "a key mask gives none");
}
