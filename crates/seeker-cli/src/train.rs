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
    /// The experiment (TOML; `configs/seeker.toml` has the paper's defaults).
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
    let mut metrics = run.metrics(trainer.step)?;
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
    let total = cfg.schedule.steps;
    let stop = args.until.unwrap_or(total).min(total);
    let bar = if args.quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total as u64)
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>8} [{bar:30}] {pos}/{len} steps {per_sec} eta {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix("train");
    bar.set_position(trainer.step as u64);
    let start = Instant::now();
    let first = trainer.step;
    let mut last_saved = trainer.step;
    while trainer.step < stop {
        if seeker_data::atomic::interrupt_requested() {
            let p = trainer.save()?;
            bar.abandon();
            eprintln!(
                "interrupted at step {}; checkpoint {} written; continue with --resume",
                trainer.step,
                p.display()
            );
            return Ok(ExitCode::from(130));
        }
        let mut log = trainer.step()?;
        let done = trainer.step;
        let elapsed = start.elapsed().as_secs_f64();
        log.elapsed_s = elapsed;
        log.steps_per_s = (done - first) as f64 / elapsed.max(1e-9);
        bar.set_position(done as u64);
        if log.step.is_multiple_of(cfg.schedule.log_every.max(1)) || done == stop {
            let line = metrics.append(&log)?;
            bar.set_message(format!(
                "loss {:.4} box {:.0}% peak {:.2} {}",
                log.loss,
                100.0 * log.box_cells,
                log.peak_mass,
                log.stage
            ));
            if args.quiet {
                eprintln!("{line}");
            }
        }
        if done.is_multiple_of(cfg.schedule.checkpoint_every.max(1)) && done != stop {
            trainer.save()?;
            last_saved = done;
        }
    }
    if last_saved != trainer.step || run.latest()?.is_none() {
        let p = trainer.save()?;
        bar.finish();
        eprintln!(
            "trained {} steps in {:.1} s ({:.3} s/step); checkpoint {}",
            trainer.step - first,
            start.elapsed().as_secs_f64(),
            start.elapsed().as_secs_f64() / (trainer.step - first).max(1) as f64,
            p.display()
        );
    }
    Ok(ExitCode::SUCCESS)
}
