//! A short training run on a synthetic task whose action depends only on where a red
//! "square" token is (three blue distractors elsewhere): trained through the diffusion action loss alone, the loss falls and
//! the attention peak moves onto the square and the ROI box holds it. Its own test binary, so that the
//! seeded device RNG is not shared with other tests.

use burn::optim::{AdamWConfig, GradientsParams};
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use seeker_model::diffusion_head::Objective;
use seeker_model::readout::ReadoutConfig;
use seeker_model::roi::{self, CellGeometry, RoiConfig, ViewCrop};
use seeker_model::scheduler::{DdpmScheduler, NoiseSchedule};
use seeker_model::seeker::{Batch, SeekerConfig};

/// Tokens on a 4×4 grid: noise everywhere, a bright "square" token at one cell.
/// The action (4 steps × 2) is the square's normalised column and row.
fn synthetic_batch(b: usize, rng: &mut ChaCha8Rng, device: &Device) -> (Batch, Vec<Vec<usize>>) {
    let (np, d) = (16, 8);
    let mut tok = Vec::with_capacity(b * 2 * np * d);
    let mut act = Vec::with_capacity(b * 4 * 2);
    let mut where_ = Vec::with_capacity(b);
    for _ in 0..b {
        // One red square (channels 0..4) and three blue distractors (channels 4..8) on
        // distinct cells; the action follows the red one only, so a diffuse average over
        // the squares mixes in the distractors' positions.
        let mut cells: Vec<usize> = Vec::with_capacity(4);
        while cells.len() < 4 {
            let c = rng.random_range(0..np);
            if !cells.contains(&c) {
                cells.push(c);
            }
        }
        let cell = cells[0];
        for _frame in 0..2 {
            for p in 0..np {
                let channels = if p == cell {
                    Some(0..4)
                } else if cells[1..].contains(&p) {
                    Some(4..8)
                } else {
                    None
                };
                for c in 0..d {
                    let on = channels.as_ref().is_some_and(|r| r.contains(&c));
                    tok.push(if on { 6.0 } else { 0.0 } + rng.random_range(-0.2f32..0.2));
                }
            }
        }
        let (row, col) = ((cell / 4) as f32, (cell % 4) as f32);
        for _ in 0..4 {
            act.push(col / 1.5 - 1.0);
            act.push(row / 1.5 - 1.0);
        }
        where_.push(cells);
    }
    let batch = Batch {
        tokens: Tensor::<1>::from_floats(tok.as_slice(), device).reshape([b, 2, np, d]),
        task: Tensor::<2>::ones([b, 6], device),
        state: Tensor::<3>::zeros([b, 2, 3], device),
        head_state: None,
        actions: Tensor::<1>::from_floats(act.as_slice(), device).reshape([b, 4, 2]),
        first_view: None,
    };
    (batch, where_)
}

#[derive(Debug)]
struct Stats {
    /// attention peak on the red square (of 64)
    peak: usize,
    /// the square's mass above every distractor's (of 64)
    target_over_distractor: usize,
    /// mean fused mass on the square
    target_mass: f32,
    /// top-p ROI box holds the square's centre (of 64)
    box_holds: usize,
    /// mean ROI box area, fraction of the image
    area: f32,
}

/// ROI figures on 64 fresh samples (current frame).
fn roi_stats(model: &seeker_model::seeker::Seeker, rng: &mut ChaCha8Rng, device: &Device) -> Stats {
    let (batch, cells) = synthetic_batch(64, rng, device);
    let (out, _) = model
        .observe(batch.tokens, batch.task, batch.state, None, None, None)
        .unwrap();
    let fused: Vec<f32> = out.fused.into_data().try_to_vec::<f32>().unwrap();
    let maps: Vec<f32> = out.head_maps.into_data().try_to_vec::<f32>().unwrap();
    let weights: Vec<f32> = out.head_weights.into_data().try_to_vec::<f32>().unwrap();
    let geometry = CellGeometry::vit((4, 4), 56);
    let view = ViewCrop {
        top: 0.0,
        left: 0.0,
        side: 224.0,
    };
    let mut s = Stats {
        peak: 0,
        target_over_distractor: 0,
        target_mass: 0.0,
        box_holds: 0,
        area: 0.0,
    };
    for (i, squares) in cells.iter().enumerate() {
        let cell = squares[0];
        let f = &fused[(2 * i + 1) * 16..(2 * i + 2) * 16];
        let peak = (0..16).max_by(|&a, &b| f[a].total_cmp(&f[b])).unwrap();
        s.peak += usize::from(peak == cell);
        s.target_over_distractor += usize::from(squares[1..].iter().all(|&d| f[cell] > f[d]));
        s.target_mass += f[cell] / 64.0;
        let r = roi::extract(
            &maps[(2 * i + 1) * 64..(2 * i + 2) * 64],
            &weights[(2 * i + 1) * 4..(2 * i + 2) * 4],
            &geometry,
            &view,
            &RoiConfig::default(),
        )
        .unwrap();
        let (cx, cy) = (
            (cell % 4) as f32 * 56.0 + 28.0,
            (cell / 4) as f32 * 56.0 + 28.0,
        );
        s.box_holds += usize::from(r.box_px.contains_point(cx, cy));
        s.area += r.box_px.area() / (224.0 * 224.0) / 64.0;
    }
    s
}

/// One training run from `seed`: 1 200 steps at batch 16, lr 1e-3 after a 200-step linear
/// warm-up (the paper: warm-up matters for stable ROIs). → (early loss, late loss,
/// untrained figures, trained figures).
fn train(seed: u64) -> (f32, f32, Stats, Stats) {
    let device = Device::flex().autodiff();
    device.seed(seed);
    let readout = ReadoutConfig::new(8, 4, 4, 3, 6)
        .with_film_hidden(16)
        .with_dim(32)
        .with_heads(4);
    let cfg = SeekerConfig::new(readout, 2)
        .with_horizon(4)
        .with_down_dims(vec![32, 64])
        .with_task_proj_dim(8);
    let mut model = cfg.init(&device);
    let mut optim = AdamWConfig::new()
        .with_beta_1(0.95)
        .with_beta_2(0.999)
        .with_weight_decay(1e-6)
        .init();
    let schedule = DdpmScheduler::new(NoiseSchedule::diffusion_policy(), 100);
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 6);
    let untrained = roi_stats(&model, &mut rng.clone(), &device);
    let mut losses = Vec::new();
    for step in 0..1200 {
        let (batch, _) = synthetic_batch(16, &mut rng, &device);
        let (loss, _) = model
            .loss(Objective::Diffusion, &batch, None, &schedule, 1, &mut rng)
            .unwrap();
        losses.push(loss.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let lr = 1e-3 * ((step + 1) as f64 / 200.0).min(1.0);
        model = optim.step(lr, model, grads);
    }
    let early: f32 = losses[..50].iter().sum::<f32>() / 50.0;
    let late: f32 = losses[losses.len() - 50..].iter().sum::<f32>() / 50.0;
    let trained = roi_stats(&model, &mut rng, &device);
    (early, late, untrained, trained)
}

/// Emergence on this toy depends on the initialisation: of six consecutive seeds, four put
/// the peak on the red square (seeds 7 and 8 settle on the background, where the loss still
/// falls). So the test asks that the loss falls on every seed and that at least half of them
/// localise: peak and ROI box on the square in ≥ 58/64 fresh samples, the square above every
/// distractor, twice its untrained mass, a smaller box than untrained.
#[test]
fn training_on_actions_alone_puts_the_attention_peak_on_the_square() {
    let start = std::time::Instant::now();
    let mut localised = Vec::new();
    for seed in 5..11 {
        let (early, late, untrained, s) = train(seed);
        eprintln!("seed {seed}: loss {early:.3} -> {late:.3}\n  untrained: {untrained:?}\n  trained:   {s:?}");
        assert!(
            late < 0.6 * early,
            "seed {seed}: loss did not fall: {early} -> {late}"
        );
        if s.peak >= 58
            && s.target_over_distractor >= 58
            && s.box_holds >= 58
            && s.target_mass >= 2.0 * untrained.target_mass
            && s.area < untrained.area
        {
            localised.push(seed);
        }
    }
    eprintln!("{:.1} s", start.elapsed().as_secs_f64());
    assert!(
        localised.len() >= 3,
        "the attention localised on the red square for seeds {localised:?} only (of 5..=10)"
    );
}
