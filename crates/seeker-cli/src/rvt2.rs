//! `seeker rvt2 train | extract`: the RVT2-Crop baseline's heat-map predictor, trained on
//! keyframe labels over the same cached tokens as Seeker, and its ROI file.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use seeker_data::{Dataset, KeyTarget, RoiWriter};
use seeker_model::error::SeekerError;
use seeker_model::run::RunDir;
use seeker_model::rvt2_train::{Rvt2Checkpoint, Rvt2Extractor, Rvt2TrainConfig, Rvt2Trainer};
use seeker_vision::cache::FeatureCache;
use seeker_vision::text::TextEncoder;

use crate::train::{drive, Schedule};

#[derive(Subcommand, Debug)]
pub enum Rvt2Command {
    /// Train the heat-map predictor: the next keyframe's end effector, projected into the
    /// agentview, as a Gaussian target over the token grid.
    Train(TrainArgs),
    /// The predictor's ROI of every frame (heat map and its fixed-size square) as an ROI file.
    Extract(ExtractArgs),
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The experiment (TOML), e.g. `configs/rvt2/rvt2.toml`.
    #[arg(long)]
    pub config: PathBuf,
    /// Continue the run in the config's run_dir from its latest checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Override schedule.steps.
    #[arg(long)]
    pub steps: Option<usize>,
    /// Stop after this step (checkpointed; --resume continues).
    #[arg(long)]
    pub until: Option<usize>,
    /// Override run_dir.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// No progress bar (log lines instead).
    #[arg(long)]
    pub quiet: bool,
}

#[derive(Args, Debug)]
pub struct ExtractArgs {
    /// A run folder (its latest checkpoint) or one checkpoint folder.
    #[arg(long)]
    pub run: PathBuf,
    #[arg(long)]
    pub dataset: PathBuf,
    /// The dataset's Seeker feature cache, made by the run's backbone.
    #[arg(long)]
    pub features: PathBuf,
    /// Sidecar file to write [default: add the keys to the dataset itself].
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Task string [default: the run's task for the dataset's env_name].
    #[arg(long)]
    pub task: Option<String>,
    /// Replace `roi/*` keys that already exist.
    #[arg(long)]
    pub overwrite: bool,
}

pub fn run(cmd: Rvt2Command) -> Result<ExitCode> {
    match cmd {
        Rvt2Command::Train(a) => train(a),
        Rvt2Command::Extract(a) => extract(a),
    }
}

crate::train::steps_for!(
    Rvt2Trainer,
    seeker_model::rvt2_train::Rvt2StepLog,
    |log| format!(
        "loss {:.3} peak on target {:.0}%",
        log.loss,
        100.0 * log.acc
    )
);

fn train(args: TrainArgs) -> Result<ExitCode> {
    let mut cfg = Rvt2TrainConfig::load(&args.config)?;
    if let Some(s) = args.steps {
        cfg.schedule.steps = s;
    }
    if let Some(r) = &args.run_dir {
        cfg.run_dir = r.clone();
    }
    cfg.validate()
        .map_err(|m| anyhow::anyhow!("{}: {m}", args.config.display()))?;
    let text = TextEncoder::load(&cfg.text_encoder).with_context(|| {
        format!(
            "loading the text encoder from {}",
            cfg.text_encoder.display()
        )
    })?;
    let mut embed = |s: &str| text.embed(s).map_err(SeekerError::from);
    let mut trainer = Rvt2Trainer::new(cfg.clone(), args.resume, &mut embed)?;
    let run = RunDir::new(&cfg.run_dir);
    run.write_config(&cfg.to_toml()?)?;
    let l = &trainer.meta.labels;
    eprintln!(
        "seeker rvt2 train: {} task(s), {} demos with {} keyframes ({:.1} per demo), {} labelled frames ({} projected behind the camera); tokens {} {}x{}x{}; {:.2} M params; steps {}..{}",
        cfg.datasets.len(),
        l.demos,
        l.keyframes,
        l.keyframes as f64 / l.demos.max(1) as f64,
        trainer.samples(),
        l.projection_failed,
        trainer.meta.tokens.backbone,
        trainer.meta.tokens.grid[0],
        trainer.meta.tokens.grid[1],
        trainer.meta.tokens.dim,
        trainer.parameters() as f64 / 1e6,
        trainer.step,
        cfg.schedule.steps
    );
    let schedule = Schedule {
        total: cfg.schedule.steps,
        stop: args.until,
        log_every: cfg.schedule.log_every,
        checkpoint_every: cfg.schedule.checkpoint_every,
        quiet: args.quiet,
        prefix: "rvt2",
    };
    drive(&mut trainer, &run, &schedule)
}

fn extract(args: ExtractArgs) -> Result<ExitCode> {
    let ckpt = Rvt2Checkpoint::open(&args.run)?;
    let ds = Dataset::open(&args.dataset)?;
    if ds.demos().is_empty() {
        bail!("{}: holds no demos", args.dataset.display());
    }
    let cache = FeatureCache::open(&args.features)?;
    cache.check_dataset(&ds)?;
    let info = seeker_model::checkpoint::TokenInfo::of_cache(&cache);
    ckpt.meta
        .tokens
        .check_same(&info, &args.features.display().to_string())?;
    let ex = Rvt2Extractor::new(&ckpt, args.task.as_deref(), ds.env_name())?;
    let target = match &args.out {
        Some(p) => KeyTarget::Sidecar(p.clone()),
        None => KeyTarget::InPlace,
    };
    let mut writer = RoiWriter::new(&ds, target, args.overwrite, ex.provenance(info.frame_px))?;
    let start = Instant::now();
    let bar = indicatif::ProgressBar::new(ds.total_frames() as u64);
    for (i, d) in ds.demos().iter().enumerate() {
        seeker_data::atomic::check_interrupt()?;
        let tokens = cache.demo(&d.name)?;
        writer.write(i, &ex.demo(&ds, i, &tokens)?)?;
        bar.inc(d.len as u64);
    }
    bar.finish_and_clear();
    let out = writer.commit()?;
    eprintln!(
        "rvt2 extract: {} frames of {} demos in {:.1} s (task `{}`) -> {}",
        ds.total_frames(),
        ds.demos().len(),
        start.elapsed().as_secs_f64(),
        ex.task_name,
        out.display()
    );
    Ok(ExitCode::SUCCESS)
}
