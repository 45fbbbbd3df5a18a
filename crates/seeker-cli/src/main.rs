//! `seeker`: one binary, one verb per job.

mod bench;
mod bench_backbone;
mod bench_readout;
mod check;
mod embed;
mod eval_roi;
mod extract;
mod features;
mod import;
mod inspect;
mod pointcloud;
mod policy;
mod policy_dp3;
mod recording;
mod roi;
mod rvt2;
mod serve;
mod serve_load;
mod serve_wire;
mod sim;
mod train;
mod viz;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Seeker: learn where a robot should look from its own demonstrations.
#[derive(Parser, Debug)]
#[command(name = "seeker", version, about, long_about = None, propagate_version = true)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Summarise a robomimic HDF5 dataset: demos, frames, keys with dtype and shape, attrs.
    Inspect(inspect::InspectArgs),
    /// Read every value of a file (dataset, ROI file, safetensors, .pth, .npz, experiment
    /// TOML) with the readers the other verbs use: `ok`, or a one-line error.
    Check(check::CheckArgs),
    /// Patch tokens of a few images with a frozen backbone, written as .npz.
    Embed(embed::EmbedArgs),
    /// Cache frozen-backbone tokens for every frame of a dataset (resumable).
    Features(features::FeaturesArgs),
    /// Train Seeker through the action loss alone, on cached tokens of several tasks.
    Train(train::TrainArgs),
    /// The ROI of every frame of a dataset with a trained Seeker (new keys or a sidecar file).
    Extract(extract::ExtractArgs),
    /// ROI quality against the simulator's oracle boxes, beside no-learning reference boxes.
    EvalRoi(eval_roi::EvalRoiArgs),
    /// The authors' released checkpoint (seeker_mimicgen_v1.0.pth) as a run folder that
    /// `seeker extract` reads.
    ImportAuthors(import::ImportArgs),
    /// A PyTorch checkpoint as safetensors (the official DINOv3 layout optionally mapped to
    /// the HF one), read without executing its pickle.
    ConvertWeights(import::ConvertArgs),
    /// ROI files that need no learning: the oracle's boxes, or a fixed box (whole image,
    /// centred, on the end-effector).
    #[command(subcommand)]
    Roi(roi::RoiCommand),
    /// The downstream policy of a row (DiffPo, FiLM only, low-res crop, Seeker, Oracle ROI):
    /// train it on policy caches, evaluate it in closed loop.
    #[command(subcommand)]
    Policy(policy::PolicyCommand),
    /// The RVT2-Crop baseline: a keyframe heat-map predictor over the same tokens, and its
    /// ROI file (a fixed-size square on the predicted peak).
    #[command(subcommand)]
    Rvt2(rvt2::Rvt2Command),
    /// The point cloud of every frame for a DP3 policy: depth unprojected from every camera,
    /// the workspace crop, optionally the Seeker filter (points inside the ROI box), FPS.
    Pointcloud(pointcloud::PointcloudArgs),
    /// Pictures of a demo's ROIs: PNG strip, GIF, head-weight chart, HTML page.
    Viz(viz::VizArgs),
    /// A long-running process holding the backbone, a Seeker and optionally a policy: the ROI
    /// (and the next action chunk) per request over HTTP.
    Serve(serve::ServeArgs),
    /// Benchmarks, each next to its reference implementation in the same run.
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// The simulator: collect demonstrations (robosuite, scripted experts).
    #[command(subcommand)]
    Sim(sim::SimCommand),
}

/// Keep freed tensor buffers in the process instead of unmapping them: burn allocates and
/// frees the same large buffers every training step, and glibc's defaults return them to the
/// OS and fault them back in (about 20 % of a step; docs/decisions.md). The same settings as
/// `MALLOC_MMAP_THRESHOLD_=32 MiB MALLOC_TRIM_THRESHOLD_=4 GiB MALLOC_TOP_PAD_=256 MiB`.
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; called before any other thread exists.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        libc::mallopt(libc::M_TOP_PAD, 256 << 20);
    }
}

fn main() -> ExitCode {
    tune_allocator();
    seeker_data::report_hdf5_crashes();
    let cli = Cli::parse();
    if let Err(e) = seeker_model::device::check_requested() {
        eprintln!("error: {e}");
        return ExitCode::FAILURE;
    }
    // Ctrl-C asks running jobs to stop at their next check; they remove partial outputs.
    // A second Ctrl-C exits at once.
    let _ = ctrlc::set_handler(|| {
        if seeker_data::atomic::interrupt_requested() {
            std::process::exit(130);
        }
        eprintln!("\ninterrupting: finishing the current step and removing partial outputs…");
        seeker_data::atomic::request_interrupt();
    });
    let result = match cli.command {
        Command::Inspect(args) => inspect::run(args),
        Command::Check(args) => check::run(args),
        Command::Embed(args) => embed::run(args),
        Command::Features(args) => features::run(args),
        Command::Train(args) => train::run(args),
        Command::Extract(args) => extract::run(args),
        Command::EvalRoi(args) => eval_roi::run(args),
        Command::ImportAuthors(args) => import::run(args),
        Command::ConvertWeights(args) => import::convert(args),
        Command::Roi(cmd) => roi::run(cmd),
        Command::Policy(cmd) => policy::run(cmd),
        Command::Rvt2(cmd) => rvt2::run(cmd),
        Command::Pointcloud(args) => pointcloud::run(args),
        Command::Viz(args) => viz::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Sim(cmd) => sim::run(cmd),
    };
    match result {
        Ok(code) => code,
        Err(err) => {
            if seeker_data::atomic::interrupt_requested() {
                eprintln!("error: interrupted; no partial output was kept");
                return ExitCode::from(130);
            }
            // One line: the chain of contexts, outermost first.
            eprintln!("error: {err:#}");
            ExitCode::FAILURE
        }
    }
}
