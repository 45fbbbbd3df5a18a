//! `seeker sim …`: demonstrations from the simulator.

use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use seeker_sim::background::RerenderConfig;
use seeker_sim::collect::{collect, CollectConfig, Progress};
use seeker_sim::eval::EvalConfig;
use seeker_sim::{Expert, Policy, ServerConfig, Task};

#[derive(Subcommand, Debug)]
pub enum SimCommand {
    /// Collect successful scripted-expert demonstrations into a robomimic file, with the
    /// ground-truth object boxes, stage labels and the stage-aware oracle ROI.
    Collect(CollectArgs),
    /// Closed-loop rollouts of a policy; reports the success rate per seed group and mean ± std.
    Eval(EvalArgs),
    /// Add the arm's joint positions and velocities (`obs/robot0_joint_pos`, `_vel`) to a
    /// dataset collected before `sim collect` recorded them, by replaying its states.
    Annotate(AnnotateArgs),
    /// Re-render a collected dataset from its saved states with the table texture swapped
    /// every N demos (the authors' texture-variant training data), into a new file.
    Rerender(RerenderArgs),
}

#[derive(Args, Debug)]
pub struct RerenderArgs {
    /// The collected robomimic .hdf5.
    #[arg(long)]
    pub dataset: PathBuf,
    /// The re-rendered file (written atomically).
    #[arg(long)]
    pub out: PathBuf,
    /// Demos per table texture (the authors: 4, so 25 textures over 100 demos).
    #[arg(long, default_value_t = 4)]
    pub table_texture_every: usize,
    #[command(flatten)]
    pub textures: TextureArgs,
    /// Keep robosuite's table and the stored images (with --depth: only add depth).
    #[arg(long)]
    pub keep_table: bool,
    /// Also render depth for every camera at --depth-size, stored as `sim collect --depth`
    /// stores it (uint16 millimetres), for the point clouds of a DP3 policy.
    #[arg(long)]
    pub depth: bool,
    /// Side of the square depth image (DP3: 84).
    #[arg(long, default_value_t = 84)]
    pub depth_size: u32,
    /// Parallel simulator processes, each rendering whole demos.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    #[command(flatten)]
    pub server: ServerArgs,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Where table textures come from.
#[derive(Args, Debug, Clone)]
pub struct TextureArgs {
    /// A folder with `train/` and `eval/` subfolders of texture images (the authors' layout);
    /// default: procedural textures, a different seed for each split.
    #[arg(long = "table-textures")]
    pub table_textures: Option<PathBuf>,
    /// Procedural textures per split when no folder is given.
    #[arg(long, default_value_t = seeker_sim::background::TRAIN_TEXTURES)]
    pub texture_count: usize,
}

impl TextureArgs {
    pub fn load(
        &self,
        split: seeker_sim::background::Split,
    ) -> Result<seeker_sim::background::TableTextures> {
        Ok(seeker_sim::background::TableTextures::load(
            split,
            self.table_textures.as_deref(),
            self.texture_count,
        )?)
    }
}

/// The table under evaluation.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Background {
    /// robosuite's own table.
    Original,
    /// An unseen texture (the evaluation split) at every episode.
    Shuffled,
}

#[derive(Args, Debug)]
pub struct AnnotateArgs {
    /// The robomimic .hdf5 to rewrite (atomically).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Replace joint keys that are already there.
    #[arg(long)]
    pub overwrite: bool,
    #[command(flatten)]
    pub server: ServerArgs,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Lift, Stack, PickPlaceCan or NutAssemblySquare.
    #[arg(long)]
    pub task: String,
    /// The policy: `expert` (the scripted expert; a trained policy runs with `seeker policy eval`).
    #[arg(long, default_value = "expert")]
    pub policy: String,
    /// Episodes per seed group.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// First seed; group g uses seeds seed + 1000 g + i.
    #[arg(long, default_value_t = 100_000)]
    pub seed: u64,
    /// Seed groups to report mean ± std over (the paper uses 3).
    #[arg(long, default_value_t = 1)]
    pub seeds: usize,
    /// Parallel simulator processes.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// Write one animated GIF of the agentview per episode into this folder.
    #[arg(long)]
    pub video: Option<PathBuf>,
    /// Also record every episode to this rerun file (`rerun FILE.rrd`): each camera's frames,
    /// the live ROI box, the actions, the stage and the outcome, per step.
    #[arg(long)]
    pub rerun: Option<PathBuf>,
    /// Image size for videos.
    #[arg(long, default_value_t = 240)]
    pub image_size: u32,
    /// The table: robosuite's own, or an unseen texture at every episode.
    #[arg(long, value_enum, default_value_t = Background::Original)]
    pub background: Background,
    #[command(flatten)]
    pub textures: TextureArgs,
    #[command(flatten)]
    pub server: ServerArgs,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct ServerArgs {
    /// Python with robosuite 1.4.1 + mujoco 2.3.2 (default: $SEEKER_PYTHON, else .venv/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Ceiling in seconds on one step, however busy the server is; past it the server is
    /// restarted.
    #[arg(long, default_value_t = 60)]
    pub step_timeout: u64,
    /// Seconds a server may use no CPU at all while a command is pending before it is declared
    /// hung and restarted (a slow machine slows the server but does not stop its CPU clock).
    #[arg(long, default_value_t = 20)]
    pub stall_seconds: u64,
}

impl ServerArgs {
    pub fn config(&self) -> ServerConfig {
        let mut c = ServerConfig::default();
        if let Some(p) = &self.python {
            c.python = p.clone();
        }
        c.timeout = Duration::from_secs(self.step_timeout.max(1));
        c.stall = Duration::from_secs(self.stall_seconds.max(1));
        c
    }
}

#[derive(Args, Debug)]
pub struct CollectArgs {
    /// Lift, Stack, PickPlaceCan or NutAssemblySquare.
    #[arg(long)]
    pub task: String,
    /// Successful episodes wanted.
    #[arg(long)]
    pub episodes: usize,
    /// Output robomimic .hdf5 (a rerun adds the missing episodes).
    #[arg(long)]
    pub out: PathBuf,
    /// Parallel simulator processes.
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// First seed tried.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Camera image size (square).
    #[arg(long, default_value_t = 240)]
    pub image_size: u32,
    /// Also store every camera's depth (`obs/<cam>_depth`, uint16 millimetres of camera-frame
    /// z) at `--depth-size`, for point clouds.
    #[arg(long)]
    pub depth: bool,
    /// Side of the square depth image (DP3's 84; the colour image keeps `--image-size`).
    #[arg(long, default_value_t = 84)]
    pub depth_size: u32,
    /// Cameras to render.
    #[arg(long, value_delimiter = ',', default_values_t = vec!["agentview".to_string(), "robot0_eye_in_hand".to_string()])]
    pub cameras: Vec<String>,
    /// Also write the texture variant: every demo re-rendered from its saved states with the
    /// table texture swapped every N demos (the authors: 4), to `--textured-out`.
    #[arg(long)]
    pub table_texture_every: Option<usize>,
    /// Where the texture variant goes (default: OUT with `_tex<N>` before `.hdf5`, N the
    /// textures used).
    #[arg(long)]
    pub textured_out: Option<PathBuf>,
    #[command(flatten)]
    pub textures: TextureArgs,
    #[command(flatten)]
    pub server: ServerArgs,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

struct Bar(ProgressBar);

impl Progress for Bar {
    fn demo_done(&self, demos: usize, attempts: usize) {
        self.0.set_position(demos as u64);
        self.0.set_message(format!("{attempts} attempts"));
    }
}

pub fn run(cmd: SimCommand) -> Result<ExitCode> {
    match cmd {
        SimCommand::Collect(args) => collect_cmd(args),
        SimCommand::Eval(args) => eval_cmd(args),
        SimCommand::Annotate(args) => annotate_cmd(args),
        SimCommand::Rerender(args) => rerender_cmd(args),
    }
}

fn annotate_cmd(args: AnnotateArgs) -> Result<ExitCode> {
    let demos = seeker_data::Dataset::open(&args.dataset)?.demos().len();
    let bar = ProgressBar::new(demos as u64).with_style(
        ProgressStyle::with_template("  joints {bar:30} {pos}/{len} demos [{elapsed_precise}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let report = seeker_sim::collect::annotate_joints(
        &args.dataset,
        &args.server.config(),
        &Bar(bar.clone()),
        args.overwrite,
    )
    .with_context(|| format!("adding joint states to {}", args.dataset.display()))?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{}: joint positions and velocities of {} demos ({} frames) in {:.1} s",
            report.dataset, report.demos, report.frames, report.seconds
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn collect_cmd(args: CollectArgs) -> Result<ExitCode> {
    let task = Task::parse(&args.task)?;
    let mut config = CollectConfig::new(task, args.episodes, args.out.clone());
    config.workers = args.workers;
    config.seed = args.seed;
    config.image_size = args.image_size;
    config.depth = args.depth.then_some(args.depth_size);
    config.cameras = args.cameras.clone();
    let bar = ProgressBar::new(args.episodes as u64).with_style(
        ProgressStyle::with_template(
            "  {prefix} {bar:30} {pos}/{len} demos, {msg} [{elapsed_precise}]",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(task.name());
    bar.enable_steady_tick(Duration::from_millis(500));
    let report = collect(&config, &args.server.config(), &Bar(bar.clone()))
        .with_context(|| format!("collecting {} into {}", task.name(), args.out.display()))?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{}: {} demos in {} ({} attempts, {} failed, {} retried after server faults, {} were already there)",
            report.task, report.demos, report.out, report.attempts, report.failures, report.retries, report.already_there
        );
        println!(
            "  {:.1} s, {:.0} demos/hour, {:.2} MB per demo",
            report.seconds,
            report.demos_per_hour,
            report.bytes_per_demo / 1e6
        );
    }
    if let Some(every) = args.table_texture_every {
        let textures = args.textures.load(seeker_sim::background::Split::Train)?;
        let used = report.demos.div_ceil(every.max(1)).min(textures.len());
        let out = args.textured_out.clone().unwrap_or_else(|| {
            let stem = args
                .out
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            args.out.with_file_name(format!("{stem}_tex{used}.hdf5"))
        });
        let config = RerenderConfig {
            dataset: args.out.clone(),
            out,
            every,
            textures: Some(textures),
            depth: None,
            workers: args.workers,
        };
        rerender_run(&config, &args.server, args.json)?;
    }
    Ok(ExitCode::SUCCESS)
}

fn rerender_cmd(args: RerenderArgs) -> Result<ExitCode> {
    let textures = if args.keep_table {
        None
    } else {
        Some(args.textures.load(seeker_sim::background::Split::Train)?)
    };
    let config = RerenderConfig {
        dataset: args.dataset,
        out: args.out,
        every: args.table_texture_every,
        textures,
        depth: args.depth.then_some(args.depth_size),
        workers: args.workers,
    };
    rerender_run(&config, &args.server, args.json)?;
    Ok(ExitCode::SUCCESS)
}

fn rerender_run(config: &RerenderConfig, server: &ServerArgs, json: bool) -> Result<()> {
    let dataset = &config.dataset;
    let demos = seeker_data::Dataset::open(dataset)?.demos().len();
    let bar = ProgressBar::new(demos as u64).with_style(
        ProgressStyle::with_template("  re-render {bar:30} {pos}/{len} demos [{elapsed_precise}]")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let report = seeker_sim::background::rerender(config, &server.config(), &Bar(bar.clone()))
        .with_context(|| format!("re-rendering {}", dataset.display()))?;
    bar.finish_and_clear();
    if json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else if config.textures.is_some() {
        println!(
            "{}: {} demos ({} frames) re-rendered on {} table textures, {} demos each{}, in {:.1} s",
            report.out,
            report.demos,
            report.frames,
            report.textures_used.len(),
            config.every,
            config.depth.map_or(String::new(), |d| format!(", with {d} px depth")),
            report.seconds
        );
    } else {
        println!(
            "{}: {} demos ({} frames) re-rendered on the original table with {} px depth, in {:.1} s",
            report.out,
            report.demos,
            report.frames,
            config.depth.unwrap_or(0),
            report.seconds
        );
    }
    Ok(())
}

fn eval_cmd(args: EvalArgs) -> Result<ExitCode> {
    let task = Task::parse(&args.task)?;
    if args.policy != "expert" {
        anyhow::bail!("--policy {}: only `expert` exists so far", args.policy);
    }
    let mut config = EvalConfig::new(task, args.episodes);
    config.seed = args.seed;
    config.seed_groups = args.seeds;
    config.workers = args.workers;
    config.video_dir = args.video.clone();
    config.image_size = args.image_size;
    config.background = background(args.background, &args.textures)?;
    let total = (args.episodes * args.seeds) as u64;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "  {prefix} {bar:30} {pos}/{len} episodes [{elapsed_precise}]",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(task.name());
    let make = move || -> Box<dyn Policy> { Box::new(Expert::new(task, 0)) };
    let report = crate::recording::evaluate(
        &config,
        &args.server.config(),
        &args.policy,
        &make,
        &|n| bar.set_position(n as u64),
        args.rerun.as_deref(),
    )
    .with_context(|| format!("evaluating {} on {}", args.policy, task.name()))?;
    bar.finish_and_clear();
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print_groups(&report);
        println!(
            "{} with {}: success {:.1} ± {:.1} % over {} seed group(s) of {} episodes ({} retried after server faults)",
            report.task,
            report.policy,
            100.0 * report.mean,
            100.0 * report.std,
            report.groups.len(),
            args.episodes,
            report.retries
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// The evaluation split of the table textures for `--background shuffled`.
pub(crate) fn background(
    b: Background,
    textures: &TextureArgs,
) -> Result<Option<std::sync::Arc<seeker_sim::background::TableTextures>>> {
    Ok(match b {
        Background::Original => None,
        Background::Shuffled => Some(std::sync::Arc::new(
            textures.load(seeker_sim::background::Split::Eval)?,
        )),
    })
}

/// One line per seed group of an evaluation.
pub(crate) fn print_groups(report: &seeker_sim::eval::EvalReport) {
    for g in &report.groups {
        println!(
            "  group {}: {}/{} = {:.1} %",
            g.group,
            g.successes,
            g.episodes,
            100.0 * g.success_rate
        );
    }
    if let Some(r) = &report.reached {
        println!(
            "  reached (state rule): grasp {:.0} %, lift {:.0} %, place {:.0} % of episodes (the object rose in {:.0} %)",
            100.0 * r.grasp,
            100.0 * r.lift,
            100.0 * r.place,
            100.0 * r.rose
        );
    }
}
