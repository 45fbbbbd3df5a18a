//! `seeker train --config FILE.toml [--resume] [--steps N]`: train Seeker through the action
//! loss alone on cached tokens of several tasks at once.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use seeker_model::config::TrainConfig;
use seeker_model::error::SeekerError;
use seeker_model::run::RunDir;
use seeker_model::train::Trainer;
use seeker_vision::text::TextEncoder;

#[derive(Args, Debug)]
pub struct TrainArgs {
    /// The experiment (TOML): `configs/seeker.toml` has the authors' defaults for Seeker,
    /// `configs/policy/*.toml` the rows of the policy table.
    #[arg(long)]
    pub config: PathBuf,
    /// Continue the run in the config's run_dir from its latest checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Override schedule.steps (total optimizer steps).
    #[arg(long)]
    pub steps: Option<usize>,
    /// Stop after this step (checkpointed; --resume continues), e.g. to train in chunks.
    #[arg(long)]
    pub until: Option<usize>,
    /// Override run_dir.
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    /// No progress bar (log lines every schedule.log_every steps instead).
    #[arg(long)]
    pub quiet: bool,
}

pub fn run(args: TrainArgs) -> Result<ExitCode> {
    let mut cfg = TrainConfig::load(&args.config)?;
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
    let mut trainer = Trainer::new(cfg.clone(), args.resume, &mut embed)?;
    let run = RunDir::new(&cfg.run_dir);
    run.write_config(&cfg.to_toml()?)?;
    let (readout_params, all_params) = trainer.parameters();
    eprintln!(
        "seeker train: {} task(s), {} windows, tokens {} {}x{}x{} ({}); readout {:.2} M params, with head {:.2} M; steps {}..{}",
        cfg.datasets.len(),
        trainer.data.windows(),
        trainer.meta.tokens.backbone,
        trainer.meta.tokens.grid[0],
        trainer.meta.tokens.grid[1],
        trainer.meta.tokens.dim,
        if trainer.data.from_pixels() {
            "from pixels every step".to_string()
        } else {
            format!("{} cached views", trainer.data.views)
        },
        readout_params as f64 / 1e6,
        all_params as f64 / 1e6,
        trainer.step,
        cfg.schedule.steps
    );
    if let Some(f) = &trainer.data.first_view {
        eprintln!(
            "first view: {} (step {}, camera {}), its {}-wide contexts computed for every frame",
            f.checkpoint.display(),
            f.step,
            f.camera,
            f.context_dim
        );
    }
    let schedule = Schedule {
        total: cfg.schedule.steps,
        stop: args.until,
        log_every: cfg.schedule.log_every,
        checkpoint_every: cfg.schedule.checkpoint_every,
        quiet: args.quiet,
        prefix: "train",
    };
    drive(&mut trainer, &run, &schedule)
}

/// A training run the shared loop of [`drive`] can step, log and checkpoint.
pub(crate) trait Steps {
    type Log: serde::Serialize;
    /// Optimizer steps done.
    fn done(&self) -> usize;
    /// One step; its log's own step number. With `read` the log's figures are read back
    /// (and a non-finite loss refused); without, the step need not wait for the device.
    fn step(&mut self, read: bool) -> Result<(Self::Log, usize)>;
    /// Stamps the wall-clock figures into a log.
    fn stamp(log: &mut Self::Log, elapsed_s: f64, steps_per_s: f64);
    /// The progress bar's message for a log.
    fn message(log: &Self::Log) -> String;
    fn save(&mut self) -> Result<PathBuf>;
}

/// Steps, logging and checkpoints of a run.
pub(crate) struct Schedule {
    pub total: usize,
    /// Stop after this step (checkpointed; --resume continues).
    pub stop: Option<usize>,
    pub log_every: usize,
    pub checkpoint_every: usize,
    pub quiet: bool,
    pub prefix: &'static str,
}

/// The training loop of `seeker train` and `seeker policy train`: a progress bar (or log
/// lines with `quiet`), `metrics.jsonl` every `log_every` steps, a checkpoint every
/// `checkpoint_every` steps, at the end and on Ctrl-C (exit 130).
pub(crate) fn drive<T: Steps>(t: &mut T, run: &RunDir, s: &Schedule) -> Result<ExitCode> {
    let mut metrics = run.metrics(t.done())?;
    let stop = s.stop.unwrap_or(s.total).min(s.total);
    let bar = if s.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(s.total as u64)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>8} [{bar:30}] {pos}/{len} steps {per_sec} eta {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(s.prefix);
    bar.set_position(t.done() as u64);
    let start = Instant::now();
    let first = t.done();
    let mut last_saved = first;
    while t.done() < stop {
        if seeker_data::atomic::interrupt_requested() {
            let p = t.save()?;
            bar.abandon();
            eprintln!(
                "interrupted at step {}; checkpoint {} written; continue with --resume",
                t.done(),
                p.display()
            );
            return Ok(ExitCode::from(130));
        }
        // Read the step's figures back only where they are used: the logged steps, and the
        // step before each checkpoint (whose loss must be finite before it is saved).
        let next = t.done() + 1;
        let read = t.done().is_multiple_of(s.log_every.max(1))
            || next == stop
            || next.is_multiple_of(s.checkpoint_every.max(1));
        let (mut log, step) = t.step(read)?;
        let done = t.done();
        let elapsed = start.elapsed().as_secs_f64();
        T::stamp(&mut log, elapsed, (done - first) as f64 / elapsed.max(1e-9));
        bar.set_position(done as u64);
        if step.is_multiple_of(s.log_every.max(1)) || done == stop {
            let line = metrics.append(&log)?;
            bar.set_message(T::message(&log));
            if s.quiet {
                eprintln!("{line}");
            }
        }
        if done.is_multiple_of(s.checkpoint_every.max(1)) && done != stop {
            t.save()?;
            last_saved = done;
        }
    }
    if last_saved != t.done() || run.latest()?.is_none() {
        let p = t.save()?;
        bar.finish();
        eprintln!(
            "trained {} steps in {:.1} s ({:.3} s/step); checkpoint {}",
            t.done() - first,
            start.elapsed().as_secs_f64(),
            start.elapsed().as_secs_f64() / (t.done() - first).max(1) as f64,
            p.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// `impl Steps` for a trainer whose `step_reading(read)` returns a log with `step`,
/// `elapsed_s` and `steps_per_s` fields, `step` counts its optimizer steps and `save()` writes
/// a checkpoint; only the progress bar's message differs.
macro_rules! steps_for {
    ($trainer:ty, $log:ty, |$l:ident| $message:expr) => {
        impl $crate::train::Steps for $trainer {
            type Log = $log;

            fn done(&self) -> usize {
                self.step
            }

            fn step(&mut self, read: bool) -> anyhow::Result<(Self::Log, usize)> {
                let log = <$trainer>::step_reading(self, read)?;
                let step = log.step;
                Ok((log, step))
            }

            fn stamp(log: &mut Self::Log, elapsed_s: f64, steps_per_s: f64) {
                log.elapsed_s = elapsed_s;
                log.steps_per_s = steps_per_s;
            }

            fn message($l: &Self::Log) -> String {
                $message
            }

            fn save(&mut self) -> anyhow::Result<std::path::PathBuf> {
                Ok(<$trainer>::save(self)?)
            }
        }
    };
}
pub(crate) use steps_for;

steps_for!(Trainer, seeker_model::train::StepLog, |log| format!(
    "loss {:.4} box {:.0}% peak {:.2} {}",
    log.loss,
    100.0 * log.box_cells,
    log.peak_mass,
    log.stage
));
