//! `seeker bench readout`: one training step of the readout + diffusion head at batch 64
//! from cached-token shapes (forward, backward, AdamW), and ROI extraction per frame.

use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Result};

use crate::bench::{run_reference, script_path, torch_python};
use burn::optim::GradientsParams;
use burn::prelude::*;
use clap::Args;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use seeker_model::diffusion_head::Objective;
use seeker_model::readout::{AttentionKind, ReadoutConfig};
use seeker_model::roi::{self, CellGeometry, RoiConfig, ViewCrop};
use seeker_model::scheduler::{DdpmScheduler, NoiseSchedule};
use seeker_model::seeker::{Batch, SeekerConfig};

#[derive(Args, Debug)]
pub struct ReadoutArgs {
    /// Batch size of the training step.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    /// Token width (112: EfficientNet-Lite0, 384: ViT-S).
    #[arg(long, default_value_t = 112)]
    pub token_dim: usize,
    /// U-Net widths, comma-separated (Diffusion Policy's default 256,512,1024).
    #[arg(long, value_delimiter = ',', default_values_t = vec![256usize, 512, 1024])]
    pub down_dims: Vec<usize>,
    /// Timed training steps (after one warm-up step).
    #[arg(long, default_value_t = 5)]
    pub steps: usize,
    /// The readout's attention: softmax (the paper's text) or entmax (α-entmax, α = 1.3, the
    /// authors'; the reference then uses the `entmax` package's `entmax_bisect`).
    #[arg(long, value_enum, default_value_t = Attention::Softmax)]
    pub attention: Attention,
    /// Python with torch for the reference (default: $SEEKER_TORCH_PYTHON, else
    /// .venv-ref/bin/python).
    #[arg(long)]
    pub python: Option<std::path::PathBuf>,
    /// Skip the PyTorch reference.
    #[arg(long)]
    pub no_reference: bool,
    /// Print the figures as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Attention {
    Softmax,
    Entmax,
}

#[derive(Debug, serde::Serialize)]
struct Report {
    batch: usize,
    attention: Attention,
    token_dim: usize,
    down_dims: Vec<usize>,
    train_step_ms: f64,
    forward_ms: f64,
    roi_extraction_ms_per_frame: f64,
    /// A trimming step's boxes for the batch's frames, drawn on the host from read-back maps.
    batch_boxes_host_ms: f64,
    /// The same boxes as tensor operations on the device (`roi_device::roi_boxes`).
    batch_boxes_device_ms: f64,
    backend: &'static str,
    torch_train_step_ms: Option<f64>,
    ratio_vs_torch: Option<f64>,
    torch_params: Option<f64>,
}

pub fn bench_readout(args: ReadoutArgs) -> Result<ExitCode> {
    if args.batch == 0 || args.steps == 0 {
        bail!("--batch and --steps must be at least 1");
    }
    let device = seeker_model::device::training();
    device.seed(0);
    let readout =
        ReadoutConfig::new(args.token_dim, 14, 14, 5, 384).with_attention(match args.attention {
            Attention::Softmax => AttentionKind::Softmax,
            Attention::Entmax => AttentionKind::Entmax,
        });
    let cfg = SeekerConfig::new(readout, 7).with_down_dims(args.down_dims.clone());
    let mut model = cfg.init(&device);
    let mut optim = seeker_model::optim::adamw(&seeker_model::optim::OptimConfig::default());
    let schedule = DdpmScheduler::new(NoiseSchedule::diffusion_policy(), 100);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let normal = burn::tensor::Distribution::Normal(0.0, 1.0);
    let b = args.batch;
    let batch = Batch {
        tokens: Tensor::<4>::random([b, 2, 196, args.token_dim], normal, &device),
        task: Tensor::<2>::random([b, 384], normal, &device),
        state: Tensor::<3>::random([b, 2, 5], normal, &device),
        head_state: None,
        actions: Tensor::<3>::random(
            [b, 16, 7],
            burn::tensor::Distribution::Uniform(-1.0, 1.0),
            &device,
        ),
        first_view: None,
    };
    let mut step = |model: seeker_model::seeker::Seeker| -> Result<seeker_model::seeker::Seeker> {
        let (loss, _) = model.loss(Objective::Diffusion, &batch, None, &schedule, 1, &mut rng)?;
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        Ok(optim.step(1e-4, model, grads))
    };
    model = step(model)?; // warm-up
    let t = Instant::now();
    for _ in 0..args.steps {
        seeker_data::atomic::check_interrupt()?;
        model = step(model)?;
    }
    let train_step_ms = 1e3 * t.elapsed().as_secs_f64() / args.steps as f64;

    // Inference: readout on one frame per sample, then top-p extraction.
    let plain = model.valid();
    let cpu = seeker_model::device::inference();
    let tokens = Tensor::<4>::random([b, 2, 196, args.token_dim], normal, &cpu);
    let task = Tensor::<2>::random([b, 384], normal, &cpu);
    let state = Tensor::<3>::random([b, 2, 5], normal, &cpu);
    let t = Instant::now();
    let (out, _) = plain.observe(tokens, task, state, None, None, None)?;
    let read = |t: Tensor<3>| {
        t.into_data()
            .try_to_vec::<f32>()
            .map_err(|e| anyhow::anyhow!("reading the readout's maps back: {e:?}"))
    };
    let (maps_t, weights_t) = (out.head_maps.clone(), out.head_weights.clone());
    let maps: Vec<f32> = read(out.head_maps)?;
    let weights: Vec<f32> = read(out.head_weights.unsqueeze_dim(2))?;
    let forward_ms = 1e3 * t.elapsed().as_secs_f64();
    let geometry = CellGeometry::efficientnet_lite0();
    let view = ViewCrop {
        top: 8.0,
        left: 8.0,
        side: 224.0,
    };
    let frames = 2 * b;
    let t = Instant::now();
    for i in 0..frames {
        roi::extract(
            &maps[i * 6 * 196..(i + 1) * 6 * 196],
            &weights[i * 6..(i + 1) * 6],
            &geometry,
            &view,
            &RoiConfig::default(),
        )?;
    }
    let extract_ms = 1e3 * t.elapsed().as_secs_f64();
    // A trimming step's boxes for the whole batch (top-p, tight box, a 4-cell floor), as a
    // mask on the device: drawn per frame by the host code from read-back maps (what `flex`
    // trains with), and as `roi_device`'s tensor operations (what a GPU trains with). Each ends
    // reading the mask back, so both are timed to completion.
    let grid = (14, 14);
    let roi_cfg = RoiConfig::default();
    let t = Instant::now();
    let (m, w) = (
        read(maps_t.clone())?,
        read(weights_t.clone().unsqueeze_dim(2))?,
    );
    let mut flat = Vec::with_capacity(frames * 196);
    for i in 0..frames {
        let cells = roi::roi_cells(
            &m[i * 1176..(i + 1) * 1176],
            &w[i * 6..(i + 1) * 6],
            grid,
            &roi_cfg,
        )?;
        flat.extend(
            seeker_model::trim::grow_box(&cells, grid, 4)
                .into_iter()
                .map(|v| v as u8 as f32),
        );
    }
    let mask = Tensor::<1>::from_floats(flat.as_slice(), &cpu).reshape([frames, 196]);
    read(mask.unsqueeze_dim(2))?;
    let host_boxes_ms = 1e3 * t.elapsed().as_secs_f64();
    let t = Instant::now();
    let mask = seeker_model::roi_device::roi_boxes(maps_t, weights_t, grid, &roi_cfg)
        .grow(4)
        .cells();
    read(mask.unsqueeze_dim(2))?;
    let device_boxes_ms = 1e3 * t.elapsed().as_secs_f64();
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let (mut torch_ms, mut torch_params) = (None, None);
    if !args.no_reference {
        let python = torch_python(args.python.as_deref());
        let tmp = tempfile::tempdir()?;
        let spec = tmp.path().join("spec.json");
        std::fs::write(
            &spec,
            serde_json::to_vec(
                &serde_json::json!({"batch": b, "token_dim": args.token_dim, "down_dims": args.down_dims, "steps": args.steps, "threads": threads, "attention": args.attention}),
            )?,
        )?;
        eprintln!("  PyTorch reference ({}) …", python.display());
        let v = run_reference(
            "PyTorch",
            &python,
            &script_path("scripts/bench/readout_torch.py")?,
            &spec,
            &[("OMP_NUM_THREADS", threads.to_string())],
        )?;
        torch_ms = v["train_step_ms"].as_f64();
        torch_params = v["params"].as_f64();
    }
    let report = Report {
        batch: b,
        attention: args.attention,
        token_dim: args.token_dim,
        down_dims: args.down_dims,
        train_step_ms,
        forward_ms,
        roi_extraction_ms_per_frame: (forward_ms + extract_ms) / frames as f64,
        batch_boxes_host_ms: host_boxes_ms,
        batch_boxes_device_ms: device_boxes_ms,
        backend: seeker_model::device::backend_name(),
        torch_train_step_ms: torch_ms,
        ratio_vs_torch: torch_ms.map(|t| train_step_ms / t),
        torch_params,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "seeker bench readout: batch {b}, tokens 196 x {}, U-Net {:?}, {:?} attention, {}",
            report.token_dim, report.down_dims, report.attention, report.backend
        );
        println!(
            "  training step (forward + backward + AdamW): {:.1} ms",
            report.train_step_ms
        );
        if let (Some(t), Some(r)) = (report.torch_train_step_ms, report.ratio_vs_torch) {
            println!("  PyTorch 2.15, same modules and shapes, {threads} threads: {t:.1} ms -> ratio {r:.2}x");
        }
        println!("  ROI extraction from cached tokens: {:.3} ms/frame (readout {:.1} ms for {frames} frames)", report.roi_extraction_ms_per_frame, forward_ms);
        println!(
            "  a trimming step's boxes for {frames} frames: {:.2} ms by the host code from read-back maps (flex trains so), {:.2} ms as tensor operations (the GPU path) on {}",
            report.batch_boxes_host_ms, report.batch_boxes_device_ms, report.backend
        );
    }
    Ok(ExitCode::SUCCESS)
}
