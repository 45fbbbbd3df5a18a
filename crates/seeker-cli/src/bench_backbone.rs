//! `seeker bench backbone`: ms/image and peak memory of a frozen backbone, next to the
//! upstream PyTorch model with the same weights, input and thread count, in one run. With
//! `--on-device`, also the ViT through burn's tensor ops on the build's device (the
//! training-from-pixels path of a GPU build), with its largest difference from the kernels.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use burn::prelude::*;
use burn::tensor::s;
use clap::Args;
use seeker_data::image::Image;
use seeker_model::backbone_device::DeviceVit;
use seeker_vision::preprocess::{self, fit_224, INPUT_SIZE};
use seeker_vision::testing::Manifest;
use seeker_vision::{Backbone, BackboneKind};

use crate::bench::{run_reference, script_path, torch_python};

#[derive(Args, Debug)]
pub struct BackboneArgs {
    /// dinov3-vits16 | dinov3-vits16plus (the authors') | dinov3-vitb16 | dinov2-vits14 | dinov2-vits14-reg | efficientnet-lite0
    #[arg(long, default_value = "dinov3-vits16")]
    pub backbone: String,
    /// Weights (safetensors). Default: the ViTs use the seeded parity-fixture weights
    /// (real DINO weights are not obtainable here; speed does not depend on the values),
    /// the CNN uses weights/efficientnet-lite0.safetensors.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Batch sizes to time, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = vec![1usize, 16])]
    pub batch: Vec<usize>,
    /// Threads for both Rust and PyTorch (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Timed iterations per batch size, at least.
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// And at least this many seconds per batch size.
    #[arg(long, default_value_t = 3.0)]
    pub min_seconds: f64,
    /// Python with torch + transformers for the reference (default: $SEEKER_TORCH_PYTHON,
    /// else .venv-ref/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Skip the PyTorch reference.
    #[arg(long)]
    pub no_reference: bool,
    /// Also time the ViT through burn's tensor ops on this build's device (`flex` in the
    /// default build, the GPU with `--features cuda` or `wgpu`), pixels up and tokens left there.
    #[arg(long)]
    pub on_device: bool,
    /// Print the figures as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, serde::Serialize)]
struct BatchRun {
    batch: usize,
    iters: usize,
    ms_per_image: f64,
    torch_ms_per_image: Option<f64>,
    ratio_vs_torch: Option<f64>,
    checksum: f64,
    torch_checksum: Option<f64>,
    /// `--on-device`: ms/image, and the largest difference of its tokens from the kernels'.
    device_ms_per_image: Option<f64>,
    device_max_abs_diff: Option<f64>,
}

#[derive(Debug, serde::Serialize)]
struct Report {
    backbone: String,
    weights: String,
    threads: usize,
    /// `--on-device`: the burn backend it ran on.
    device: Option<String>,
    batches: Vec<BatchRun>,
    peak_rss_mb: f64,
    torch_peak_rss_mb: Option<f64>,
    torch_version: Option<String>,
}

fn peak_rss_mb() -> f64 {
    // SAFETY: getrusage fills the struct it is given.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut usage) };
    usage.ru_maxrss as f64 / 1024.0
}

pub fn bench_backbone(args: BackboneArgs) -> Result<ExitCode> {
    let kind: BackboneKind = args.backbone.parse()?;
    let threads = args.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    seeker_vision::kernels::init_threads(threads);
    let tmp = tempfile::tempdir()?;
    let weights = match (&args.weights, kind) {
        (Some(w), _) => w.clone(),
        (None, BackboneKind::EfficientNetLite0) => {
            PathBuf::from("weights/efficientnet-lite0.safetensors")
        }
        (None, _) => {
            let manifest = script_path(&format!(
                "crates/seeker-vision/tests/fixtures/{}/manifest.json",
                kind.name()
            ))?;
            let path = tmp.path().join(format!("{}.safetensors", kind.name()));
            seeker_vision::weights::write_f32(&path, &Manifest::read(&manifest)?.tensors())?;
            path
        }
    };
    let backbone =
        Backbone::load(kind, &weights).with_context(|| format!("loading {}", kind.name()))?;
    let image_paths: Vec<PathBuf> = ["image_a.png", "image_b.png"]
        .iter()
        .map(|n| script_path(&format!("crates/seeker-vision/tests/fixtures/{n}")))
        .collect::<Result<_>>()?;
    let images: Vec<Image<u8>> = image_paths
        .iter()
        .map(|p| Ok(fit_224(&Image::from_rgb_file(p)?, true)?.0))
        .collect::<Result<_>>()?;
    eprintln!(
        "seeker bench backbone: {} on {threads} thread(s)",
        kind.name()
    );
    let on_device = match (args.on_device, backbone.vit()) {
        (false, _) => None,
        (true, Some(vit)) => Some(DeviceVit::new(vit, &seeker_model::device::inference())),
        (true, None) => bail!(
            "--on-device: {} has no device path (the ViTs have one)",
            kind.name()
        ),
    };

    let mut runs = Vec::new();
    for &b in &args.batch {
        if b == 0 {
            bail!("--batch: batch sizes must be at least 1");
        }
        let batch: Vec<Image<u8>> = (0..b).map(|i| images[i % images.len()].clone()).collect();
        let mut out = backbone.embed(&batch)?; // warm-up
        let mut times = Vec::new();
        let start = Instant::now();
        while times.len() < args.iters || start.elapsed().as_secs_f64() < args.min_seconds {
            seeker_data::atomic::check_interrupt()?;
            let t = Instant::now();
            out = backbone.embed(&batch)?;
            times.push(t.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        let median = times[times.len() / 2];
        let per_image = out.patches.len() / b;
        let checksum = out.patches[..per_image]
            .iter()
            .map(|v| v.abs() as f64)
            .sum();
        eprintln!(
            "  rust  batch {b:>3}: {:8.2} ms/image ({} iters)",
            1e3 * median / b as f64,
            times.len()
        );
        let (mut device_ms, mut device_diff) = (None, None);
        if let Some(vit) = &on_device {
            let norm = kind.normalization();
            let embed = || -> Result<Tensor<3>> {
                let px = preprocess::to_nchw(&batch, &norm)?;
                let x = Tensor::<1>::from_floats(px.as_slice(), vit.device())
                    .reshape([b, 3, INPUT_SIZE, INPUT_SIZE]);
                Ok(vit.forward(x).patches)
            };
            // Warm-up, and the tokens against the kernels'.
            let tokens = embed()?
                .into_data()
                .try_to_vec::<f32>()
                .map_err(|e| anyhow::anyhow!("device tokens: {e:?}"))?;
            device_diff = Some(
                tokens
                    .iter()
                    .zip(&out.patches)
                    .map(|(a, b)| (a - b).abs() as f64)
                    .fold(0.0, f64::max),
            );
            let mut times = Vec::new();
            let start = Instant::now();
            while times.len() < args.iters || start.elapsed().as_secs_f64() < args.min_seconds {
                seeker_data::atomic::check_interrupt()?;
                let t = Instant::now();
                // One value read back waits for the device to finish the batch.
                let _ = embed()?.slice(s![0..1, 0..1, 0..1]).into_data();
                times.push(t.elapsed().as_secs_f64());
            }
            times.sort_by(f64::total_cmp);
            let ms = 1e3 * times[times.len() / 2] / b as f64;
            eprintln!(
                "  {:<5} batch {b:>3}: {ms:8.2} ms/image ({} iters, tokens within {:.1e} of the kernels')",
                seeker_model::device::backend_name(),
                times.len(),
                device_diff.unwrap_or(0.0)
            );
            device_ms = Some(ms);
        }
        runs.push(BatchRun {
            batch: b,
            iters: times.len(),
            ms_per_image: 1e3 * median / b as f64,
            torch_ms_per_image: None,
            ratio_vs_torch: None,
            checksum,
            torch_checksum: None,
            device_ms_per_image: device_ms,
            device_max_abs_diff: device_diff,
        });
    }
    let peak = peak_rss_mb();
    drop(backbone);

    let mut torch_peak = None;
    let mut torch_version = None;
    if !args.no_reference {
        let python = torch_python(args.python.as_deref());
        let spec = serde_json::json!({
            "backbone": kind.name(),
            "weights": weights.canonicalize()?.display().to_string(),
            "images": image_paths.iter().map(|p| p.canonicalize().map(|p| p.display().to_string())).collect::<std::io::Result<Vec<_>>>()?,
            "batches": args.batch,
            "threads": threads,
            "min_iters": args.iters,
            "min_seconds": args.min_seconds,
        });
        let spec_path = tmp.path().join("spec.json");
        std::fs::write(&spec_path, serde_json::to_vec(&spec)?)?;
        eprintln!("  PyTorch reference ({}) …", python.display());
        let value = run_reference(
            "PyTorch",
            &python,
            &script_path("scripts/bench/backbone_torch.py")?,
            &spec_path,
            &[("OMP_NUM_THREADS", threads.to_string())],
        )
        .context("the PyTorch venv is made as scripts/fixtures/make_vision_fixtures.py says")?;
        torch_peak = value["peak_rss_mb"].as_f64();
        torch_version = value["torch"].as_str().map(str::to_string);
        for (run, t) in runs
            .iter_mut()
            .zip(value["batches"].as_array().into_iter().flatten())
        {
            run.torch_ms_per_image = t["ms_per_image"].as_f64();
            run.torch_checksum = t["checksum"].as_f64();
            run.ratio_vs_torch = run.torch_ms_per_image.map(|tm| run.ms_per_image / tm);
        }
    }
    let report = Report {
        backbone: kind.name().to_string(),
        weights: weights.display().to_string(),
        threads,
        device: on_device
            .is_some()
            .then(|| seeker_model::device::backend_name().to_string()),
        batches: runs,
        peak_rss_mb: peak,
        torch_peak_rss_mb: torch_peak,
        torch_version,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "seeker bench backbone: {} ({} threads)",
            report.backbone, report.threads
        );
        println!(
            "{:>6} {:>12} {:>12} {:>8} {:>14}",
            "batch", "rust ms/img", "torch ms/img", "ratio", "checksums"
        );
        for r in &report.batches {
            let same = match r.torch_checksum {
                Some(t) => {
                    if ((t - r.checksum) / t.abs().max(1e-9)).abs() < 1e-4 {
                        "match"
                    } else {
                        "DIFFER"
                    }
                }
                None => "-",
            };
            println!(
                "{:>6} {:>12.2} {:>12} {:>8} {:>14}",
                r.batch,
                r.ms_per_image,
                r.torch_ms_per_image
                    .map(|t| format!("{t:.2}"))
                    .unwrap_or_else(|| "-".into()),
                r.ratio_vs_torch
                    .map(|x| format!("{x:.2}x"))
                    .unwrap_or_else(|| "-".into()),
                same
            );
        }
        println!(
            "peak RSS: rust {:.0} MB, torch {}",
            report.peak_rss_mb,
            report
                .torch_peak_rss_mb
                .map(|m| format!("{m:.0} MB"))
                .unwrap_or_else(|| "-".into())
        );
    }
    Ok(ExitCode::SUCCESS)
}
