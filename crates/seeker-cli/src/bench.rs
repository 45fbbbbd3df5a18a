//! `seeker bench …`: speed measurements, each next to its reference in the same run.
//! Never run as a test; the figures go into the README's Benchmarks section and docs/experiments.md.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use seeker_data::{Dataset, KeyKind, WindowConfig, WindowReader, WindowSampler};

#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// Random training windows per second from a robomimic file, Rust vs h5py + numpy.
    Data(DataArgs),
    /// Frozen-backbone ms/image and peak memory, Rust vs the upstream PyTorch model.
    Backbone(crate::bench_backbone::BackboneArgs),
    /// One Seeker training step (readout + diffusion head) and ROI extraction per frame.
    Readout(crate::bench_readout::ReadoutArgs),
    /// One closed-loop control step of a policy row (ROI, crop features, sampling), one
    /// training step beside PyTorch, and episodes per hour.
    Policy(crate::policy::BenchArgs),
    /// One frame's point cloud (unprojection, workspace crop, Seeker filter, FPS to 1 024)
    /// beside the same steps in numpy.
    Pointcloud(crate::pointcloud::BenchArgs),
    /// The guided overlay against Random Overlay on a batch of 224² images.
    Overlay(OverlayArgs),
    /// `seeker serve` under load (loopback): p50 / p99 latency and throughput at 1, 4 and 16
    /// concurrent clients.
    Serve(crate::serve_load::LoadArgs),
}

#[derive(Args, Debug)]
pub struct OverlayArgs {
    /// Images per batch.
    #[arg(long, default_value_t = 128)]
    pub batch: usize,
    /// Batches timed (after one warm-up batch).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Print the figures as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct DataArgs {
    /// The robomimic .hdf5 file to read.
    pub file: PathBuf,
    /// Number of random windows to read (the same windows for every reader).
    #[arg(long, default_value_t = 1000)]
    pub windows: usize,
    /// Seed of the window draw.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Image keys under obs/ to read (default: every `*_image` key of the first demo).
    #[arg(long, value_delimiter = ',')]
    pub images: Vec<String>,
    /// Low-dim keys under obs/ to read (default: robot0_eef_pos, robot0_eef_quat,
    /// robot0_gripper_qpos, those present).
    #[arg(long, value_delimiter = ',')]
    pub lowdim: Vec<String>,
    /// Observation steps per window.
    #[arg(long, default_value_t = 2)]
    pub n_obs_steps: usize,
    /// Action steps per window.
    #[arg(long, default_value_t = 16)]
    pub horizon: usize,
    /// Reader thread counts to measure, comma-separated.
    #[arg(long, value_delimiter = ',', default_values_t = vec![1usize, 2])]
    pub threads: Vec<usize>,
    /// Python with h5py and numpy for the reference (default: $SEEKER_PYTHON, else
    /// .venv/bin/python, else python3).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Skip the h5py reference.
    #[arg(long)]
    pub no_reference: bool,
    /// Print the figures as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: BenchCommand) -> Result<ExitCode> {
    match cmd {
        BenchCommand::Data(args) => bench_data(args),
        BenchCommand::Backbone(args) => crate::bench_backbone::bench_backbone(args),
        BenchCommand::Readout(args) => crate::bench_readout::bench_readout(args),
        BenchCommand::Policy(args) => crate::policy::bench(args),
        BenchCommand::Pointcloud(args) => crate::pointcloud::bench(args),
        BenchCommand::Overlay(args) => bench_overlay(args),
        BenchCommand::Serve(args) => crate::serve_load::bench(args),
    }
}

#[derive(Debug, Default, serde::Serialize)]
struct Checksum {
    image_sum: u64,
    float_sum: f64,
}

#[derive(Debug, serde::Serialize)]
struct RustRun {
    threads: usize,
    seconds: f64,
    windows_per_s: f64,
    ratio_vs_h5py: Option<f64>,
}

#[derive(Debug, serde::Serialize)]
struct DataReport {
    file: String,
    file_bytes: u64,
    windows: usize,
    image_keys: Vec<String>,
    lowdim_keys: Vec<String>,
    n_obs_steps: usize,
    horizon: usize,
    rust: Vec<RustRun>,
    h5py: Option<serde_json::Value>,
    checksums_match: Option<bool>,
}

fn bench_data(args: DataArgs) -> Result<ExitCode> {
    let dataset = Dataset::open(&args.file)?;
    let image_keys: Vec<String> = if args.images.is_empty() {
        dataset
            .arrays(0)?
            .iter()
            .filter_map(|a| a.key().split_once("/obs/").map(|(_, k)| k.to_string()))
            .filter(|k| KeyKind::of_name(k) == KeyKind::Image)
            .collect()
    } else {
        args.images.clone()
    };
    let lowdim_keys: Vec<String> = if args.lowdim.is_empty() {
        ["robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos"]
            .into_iter()
            .filter(|k| dataset.array(0, &format!("obs/{k}")).is_ok())
            .map(str::to_string)
            .collect()
    } else {
        args.lowdim.clone()
    };
    let config = WindowConfig {
        n_obs_steps: args.n_obs_steps,
        horizon: args.horizon,
        ..WindowConfig::default()
    };
    let img_refs: Vec<&str> = image_keys.iter().map(String::as_str).collect();
    let low_refs: Vec<&str> = lowdim_keys.iter().map(String::as_str).collect();
    let reader = WindowReader::new(&dataset, config, &img_refs, &low_refs)?;
    let sampler = WindowSampler::new(&config, &[reader.episode_lengths()], args.seed)?;
    let windows: Vec<(usize, usize)> = (0..args.windows as u64)
        .map(|i| sampler.nth(i))
        .map(|w| (w.demo, w.t))
        .collect();
    if windows.is_empty() {
        bail!("--windows must be at least 1");
    }

    // Everyone reads from the page cache: pull the file in once before any timing.
    let file_bytes = warm_page_cache(&args.file)?;

    let mut reference_sum = None;
    let mut rust_runs = Vec::new();
    for &threads in &args.threads {
        if threads == 0 {
            bail!("--threads: thread counts must be at least 1");
        }
        let (seconds, sum) = time_rust(&reader, &windows, threads)?;
        if reference_sum.is_none() {
            reference_sum = Some(sum);
        }
        rust_runs.push(RustRun {
            threads,
            seconds,
            windows_per_s: windows.len() as f64 / seconds,
            ratio_vs_h5py: None,
        });
    }
    let rust_sum = reference_sum.unwrap_or_default();

    let mut h5py = None;
    let mut checksums_match = None;
    if !args.no_reference {
        let value = run_h5py(
            &args,
            &dataset,
            &config,
            &image_keys,
            &lowdim_keys,
            &windows,
        )?;
        let py_wps = value["windows_per_s"]
            .as_f64()
            .context("h5py reference: no windows_per_s")?;
        for r in &mut rust_runs {
            r.ratio_vs_h5py = Some(r.windows_per_s / py_wps);
        }
        let img_ok = value["image_sum"].as_u64() == Some(rust_sum.image_sum);
        let py_float = value["float_sum"].as_f64().unwrap_or(f64::NAN);
        let float_ok = (py_float - rust_sum.float_sum).abs() <= 1e-6 * py_float.abs().max(1.0);
        checksums_match = Some(img_ok && float_ok);
        h5py = Some(value);
    }

    let report = DataReport {
        file: args.file.display().to_string(),
        file_bytes,
        windows: windows.len(),
        image_keys,
        lowdim_keys,
        n_obs_steps: config.n_obs_steps,
        horizon: config.horizon,
        rust: rust_runs,
        h5py,
        checksums_match,
    };
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_data_report(&report);
    }
    if report.checksums_match == Some(false) {
        bail!("Rust and h5py read different data for the same windows");
    }
    Ok(ExitCode::SUCCESS)
}

fn warm_page_cache(path: &Path) -> Result<u64> {
    let mut f = std::fs::File::open(path).with_context(|| format!("{}", path.display()))?;
    let mut buf = vec![0u8; 8 << 20];
    let mut total = 0u64;
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("{}", path.display()))?;
        if n == 0 {
            return Ok(total);
        }
        total += n as u64;
    }
}

/// Reads every window on `threads` threads (contiguous shares); returns seconds and checksum.
fn time_rust(
    reader: &WindowReader,
    windows: &[(usize, usize)],
    threads: usize,
) -> Result<(f64, Checksum)> {
    let bar = ProgressBar::new(windows.len() as u64).with_style(
        ProgressStyle::with_template("  rust x{msg} {bar:30} {pos}/{len} windows ({per_sec})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_message(threads.to_string());
    let share = windows.len().div_ceil(threads);
    let start = Instant::now();
    let results: Vec<Result<Checksum>> = std::thread::scope(|s| {
        let handles: Vec<_> = windows
            .chunks(share)
            .map(|part| {
                let bar = bar.clone();
                s.spawn(move || -> Result<Checksum> {
                    let mut sum = Checksum::default();
                    for &(demo, t) in part {
                        seeker_data::atomic::check_interrupt()?;
                        let w = reader.read(demo, t)?;
                        for img in &w.images {
                            sum.image_sum += img.iter().map(|&b| b as u64).sum::<u64>();
                        }
                        for v in w.lowdim.iter().chain(std::iter::once(&w.actions)) {
                            sum.float_sum += v.iter().map(|&x| x as f64).sum::<f64>();
                        }
                        bar.inc(1);
                    }
                    Ok(sum)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(anyhow::anyhow!("a reader thread panicked")))
            })
            .collect()
    });
    let seconds = start.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let mut total = Checksum::default();
    for r in results {
        let r = r?;
        total.image_sum += r.image_sum;
        total.float_sum += r.float_sum;
    }
    Ok((seconds, total))
}

pub(crate) fn default_python() -> PathBuf {
    if let Ok(p) = std::env::var("SEEKER_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = PathBuf::from(".venv/bin/python");
    if venv.exists() {
        return venv;
    }
    PathBuf::from("python3")
}

/// Python with torch for the PyTorch references: `--python`, else $SEEKER_TORCH_PYTHON,
/// else .venv-ref/bin/python.
pub(crate) fn torch_python(arg: Option<&Path>) -> PathBuf {
    arg.map(Path::to_path_buf).unwrap_or_else(|| {
        std::env::var("SEEKER_TORCH_PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|_| PathBuf::from(".venv-ref/bin/python"))
    })
}

pub(crate) fn script_path(rel: &str) -> Result<PathBuf> {
    // The scripts live in the repository; look next to the working directory first, then
    // next to the source tree this binary was built from.
    let here = PathBuf::from(rel);
    if here.exists() {
        return Ok(here);
    }
    let built = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(rel);
    if built.exists() {
        return Ok(built);
    }
    bail!("{rel}: reference script not found (run from the repository root)")
}

fn run_h5py(
    args: &DataArgs,
    dataset: &Dataset,
    config: &WindowConfig,
    image_keys: &[String],
    lowdim_keys: &[String],
    windows: &[(usize, usize)],
) -> Result<serde_json::Value> {
    let demos = dataset.demos();
    let spec = serde_json::json!({
        "file": args.file.canonicalize()?.display().to_string(),
        "n_obs_steps": config.n_obs_steps,
        "horizon": config.horizon,
        "image_keys": image_keys,
        "lowdim_keys": lowdim_keys,
        "windows": windows.iter().map(|&(d, t)| serde_json::json!([demos[d].name, t, demos[d].len])).collect::<Vec<_>>(),
    });
    let dir = std::env::temp_dir().join(format!("seeker-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let spec_path = dir.join("windows.json");
    std::fs::write(&spec_path, serde_json::to_vec(&spec)?)?;
    let python = args.python.clone().unwrap_or_else(default_python);
    let script = script_path("scripts/bench/data_h5py.py")?;
    eprintln!("  h5py reference ({}) …", python.display());
    let value = run_reference("h5py", &python, &script, &spec_path, &[]);
    let _ = std::fs::remove_dir_all(&dir);
    value
}

/// Run a reference script `python script spec` and parse the JSON object on the last line
/// of its stdout; `what` names it in errors, which carry the script's last stderr line.
pub(crate) fn run_reference(
    what: &str,
    python: &Path,
    script: &Path,
    spec: &Path,
    env: &[(&str, String)],
) -> Result<serde_json::Value> {
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(spec)
        .envs(env.iter().map(|(k, v)| (*k, v.as_str())))
        .output()
        .with_context(|| format!("running the {what} reference with {}", python.display()))?;
    if !out.status.success() {
        bail!(
            "{what} reference failed: {}",
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        );
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let line = text
        .lines()
        .last()
        .with_context(|| format!("{what} reference printed nothing"))?;
    serde_json::from_str(line).with_context(|| format!("{what} reference printed no JSON"))
}

fn print_data_report(r: &DataReport) {
    println!(
        "seeker bench data: {} ({:.1} MB)",
        r.file,
        r.file_bytes as f64 / 1e6
    );
    println!(
        "  {} random windows: images {:?} x {} obs steps, low-dim {:?}, {} actions",
        r.windows, r.image_keys, r.n_obs_steps, r.lowdim_keys, r.horizon
    );
    if let Some(py) = &r.h5py {
        println!(
            "  h5py {} / HDF5 {}, 1 thread: {:8.1} windows/s",
            py["h5py"].as_str().unwrap_or("?"),
            py["hdf5"].as_str().unwrap_or("?"),
            py["windows_per_s"].as_f64().unwrap_or(f64::NAN)
        );
    }
    for run in &r.rust {
        let ratio = run
            .ratio_vs_h5py
            .map(|x| format!("   {x:.2}x h5py"))
            .unwrap_or_default();
        println!(
            "  seeker, {} thread(s):    {:8.1} windows/s{ratio}",
            run.threads, run.windows_per_s
        );
    }
    match r.checksums_match {
        Some(true) => println!("  same data read by both (checksums match)"),
        Some(false) => println!("  CHECKSUMS DIFFER: the readers disagree"),
        None => {}
    }
}

/// `seeker bench overlay`: one batch of `batch` 224² images through Random Overlay (α 0.6)
/// and through the guided overlay (the mask of a 14 × 14 map upsampled to 224², noise, the
/// clamps, the blend), the same images and textures, one thread, in the same run.
fn bench_overlay(args: OverlayArgs) -> Result<ExitCode> {
    use rand::SeedableRng;
    use seeker_data::image::{work_mask, GuidedOverlay, Image, RandomOverlay, TextureBank};
    use seeker_data::roi_file::TokenGrid;
    let side = 224;
    let bank = TextureBank::procedural(16, 256, 0)?;
    let images: Vec<Image<u8>> = (0..args.batch)
        .map(|i| {
            let data = (0..side * side * 3)
                .map(|j| ((i * 7 + j) % 251) as u8)
                .collect();
            Image::new(side, side, 3, data)
        })
        .collect::<std::result::Result<_, _>>()?;
    let grid = TokenGrid {
        grid: [14, 14],
        stride_px: 16.0,
        offset_px: 7.5,
        input_px: 224.0,
    };
    let maps: Vec<Vec<f32>> = (0..args.batch)
        .map(|i| (0..196).map(|c| ((c * 13 + i) % 29) as f32).collect())
        .collect();
    let random = RandomOverlay::new(0.6, 1.0)?;
    let guided = GuidedOverlay::default();
    // The generator a policy view's guided noise comes from (`ViewOverlay::Guided`).
    let mut rng = rand::rngs::SmallRng::seed_from_u64(0);
    let time = |f: &mut dyn FnMut() -> Result<()>| -> Result<f64> {
        f()?;
        let start = Instant::now();
        for _ in 0..args.repeats.max(1) {
            f()?;
        }
        Ok(start.elapsed().as_secs_f64() * 1e3 / args.repeats.max(1) as f64)
    };
    let random_ms = time(&mut || {
        for (i, img) in images.iter().enumerate() {
            std::hint::black_box(random.apply_index(img, &bank, Some(i % bank.len()))?);
        }
        Ok(())
    })?;
    let masks: Vec<Vec<f32>> = maps
        .iter()
        .map(|m| work_mask(m, &grid, [8.0, 8.0, 224.0], 240, 240, side))
        .collect::<std::result::Result<_, _>>()?;
    let blend_ms = time(&mut || {
        for (i, img) in images.iter().enumerate() {
            std::hint::black_box(guided.apply(img, &bank, i % bank.len(), &masks[i], &mut rng)?);
        }
        Ok(())
    })?;
    let quiet = GuidedOverlay::new(0.0, 0.3, 0.8)?;
    let quiet_ms = time(&mut || {
        for (i, img) in images.iter().enumerate() {
            std::hint::black_box(quiet.apply(img, &bank, i % bank.len(), &masks[i], &mut rng)?);
        }
        Ok(())
    })?;
    let full_ms = time(&mut || {
        for (i, img) in images.iter().enumerate() {
            let mask = work_mask(&maps[i], &grid, [8.0, 8.0, 224.0], 240, 240, side)?;
            std::hint::black_box(guided.apply(img, &bank, i % bank.len(), &mask, &mut rng)?);
        }
        Ok(())
    })?;
    let out = serde_json::json!({
        "batch": args.batch,
        "side": side,
        "random_overlay_ms": random_ms,
        "guided_blend_ms": blend_ms,
        "guided_blend_without_noise_ms": quiet_ms,
        "guided_with_mask_ms": full_ms,
        "ratio_blend": blend_ms / random_ms,
        "ratio_with_mask": full_ms / random_ms,
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!(
            "seeker bench overlay: {} images of {side}², one thread",
            args.batch
        );
        println!("  Random Overlay (α 0.6):            {random_ms:8.2} ms per batch");
        println!(
            "  guided overlay, mask given:        {blend_ms:8.2} ms ({:.2}× Random Overlay)",
            blend_ms / random_ms
        );
        println!(
            "  guided overlay without the noise:  {quiet_ms:8.2} ms ({:.2}× Random Overlay)",
            quiet_ms / random_ms
        );
        println!(
            "  guided overlay, mask from the map: {full_ms:8.2} ms ({:.2}× Random Overlay)",
            full_ms / random_ms
        );
    }
    Ok(ExitCode::SUCCESS)
}
