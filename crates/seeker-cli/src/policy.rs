//! `seeker policy train | eval | table`: the downstream policy of a row (DiffPo, FiLM only,
//! low-res crop, Seeker, Oracle ROI, RVT2-Crop, MirrorAug, the guided rows), trained on policy
//! caches and run in closed loop; DP3 rows (`kind = "dp3"`) go to `policy_dp3`.
//!
//! In closed loop, each decision renders the two cameras (only the last two observations of
//! every eight-action chunk are rendered), computes the box of the live agentview the way
//! the row's training boxes were made (a frozen Seeker on its backbone's tokens, or the
//! privileged oracle from the simulator's state), cuts the policy view, embeds both views
//! with the frozen backbone, samples the action chunk and executes eight actions.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use burn::prelude::*;
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use seeker_data::image::{BoxPx, Image, Jitter};
use seeker_data::rotation::{matrix_to_axis_angle, rotation_6d_to_matrix};
use seeker_data::stage::oracle_box;
use seeker_data::stage_rule::StageTracker;
use seeker_model::checkpoint::Checkpoint;
use seeker_model::error::tensor_vec;
use seeker_model::extract::{DemoRois, Extractor};
use seeker_model::proprio::{ActionKind, ProprioKind, RawProprio, EEF_POS, EEF_QUAT, GRIPPER};
use seeker_model::roi::ViewCrop;
use seeker_model::run::RunDir;
use seeker_model::rvt2_train::{Rvt2Checkpoint, Rvt2Extractor};
use seeker_model::scheduler::{NoiseSchedule, Scheduler};
use seeker_policy::samples::ViewInfo;
use seeker_policy::{
    DiffusionPolicy, Observation as PolicyObs, PolicyCheckpoint, PolicyConfig, PolicyTrainer,
};
use seeker_sim::camera::Camera;
use seeker_sim::eval::EvalConfig;
use seeker_sim::{Observation, Policy, PolicyOutput, SimError, Task};
use seeker_vision::cache::{crop_side, policy_input};
use seeker_vision::{Backbone, BackboneKind};

use crate::sim::ServerArgs;
use crate::train::{drive, Schedule};

// Parsed once per process; the size of the largest variant (the evaluation's flags) costs
// nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand, Debug)]
pub enum PolicyCommand {
    /// Train a row's Diffusion Policy on the policy caches of its two views, or a DP3 row
    /// (`kind = "dp3"`) on its point clouds.
    Train(crate::train::TrainArgs),
    /// Closed-loop success of a trained policy in the simulator.
    Eval(EvalArgs),
    /// The rows' success side by side (markdown), from each run's `eval_<task>.json`.
    Table(TableArgs),
}

#[derive(Args, Debug)]
pub struct TableArgs {
    /// Policy run folders, one per row, in table order.
    #[arg(long, num_args = 1..)]
    pub runs: Vec<PathBuf>,
    /// The task whose `eval_<task>.json` to read.
    #[arg(long)]
    pub task: String,
    /// The evaluations under shuffled backgrounds (`eval_<task>_shuffled.json`, as
    /// `scripts/policy_table.sh` names them) instead of the original table.
    #[arg(long, value_enum, default_value_t = crate::sim::Background::Original)]
    pub background: crate::sim::Background,
    /// Print the rows as JSON.
    #[arg(long)]
    pub json: bool,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    /// The policy run folder (its latest checkpoint) or a checkpoint folder.
    #[arg(long)]
    pub run: PathBuf,
    /// Stack, NutAssemblySquare, PickPlaceCan or Lift: must be a task the policy was trained on.
    #[arg(long)]
    pub task: String,
    /// Episodes per seed group.
    #[arg(long, default_value_t = 50)]
    pub episodes: usize,
    /// Seed groups (mean ± std over them).
    #[arg(long, default_value_t = 1)]
    pub seeds: usize,
    /// First test seed (Diffusion Policy's and the authors': 100 000).
    #[arg(long, default_value_t = 100_000)]
    pub seed: u64,
    /// Parallel simulator processes (each with its own copy of the models).
    #[arg(long, default_value_t = 1)]
    pub workers: usize,
    /// One GIF per episode with the live ROI drawn.
    #[arg(long)]
    pub video: Option<PathBuf>,
    /// Also record every episode to this rerun file (`rerun FILE.rrd`): each camera's frames,
    /// the live ROI box, the actions, the stage and the outcome, per step.
    #[arg(long)]
    pub rerun: Option<PathBuf>,
    /// The Seeker checkpoint for rows whose boxes came from Seeker (`seeker extract`), and
    /// for a DP3 row trained on the Seeker filter.
    #[arg(long)]
    pub seeker: Option<PathBuf>,
    /// The RVT2 run for the RVT2-Crop row (boxes from `seeker rvt2 extract`); its backbone
    /// weights are --seeker-weights or --weights.
    #[arg(long)]
    pub rvt2: Option<PathBuf>,
    /// The backbone weights (the policy's backbone, and the Seeker's when it is the same).
    #[arg(long, default_value = "weights/efficientnet-lite0.safetensors")]
    pub weights: PathBuf,
    /// Weights of the Seeker's backbone when it differs from the policy's.
    #[arg(long)]
    pub seeker_weights: Option<PathBuf>,
    /// Also write the report (JSON) to this file, atomically.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// The table: robosuite's own, or an unseen texture at every episode (the background
    /// table).
    #[arg(long, value_enum, default_value_t = crate::sim::Background::Original)]
    pub background: crate::sim::Background,
    #[command(flatten)]
    pub textures: crate::sim::TextureArgs,
    #[command(flatten)]
    pub server: ServerArgs,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

pub fn run(cmd: PolicyCommand) -> Result<ExitCode> {
    match cmd {
        PolicyCommand::Train(a) => train(a),
        PolicyCommand::Eval(a) => eval(a),
        PolicyCommand::Table(a) => table(a),
    }
}

fn train(args: crate::train::TrainArgs) -> Result<ExitCode> {
    if seeker_policy::dp3_run::is_dp3_config(&args.config) {
        return crate::policy_dp3::train(args);
    }
    let mut cfg = PolicyConfig::load(&args.config)?;
    if let Some(s) = args.steps {
        cfg.schedule.steps = s;
    }
    if let Some(r) = &args.run_dir {
        cfg.run_dir = r.clone();
    }
    cfg.validate()
        .map_err(|m| anyhow::anyhow!("{}: {m}", args.config.display()))?;
    let mut trainer = PolicyTrainer::new(cfg.clone(), args.resume)?;
    let run = RunDir::new(&cfg.run_dir);
    run.write_config(&cfg.to_toml()?)?;
    let a = &trainer.data.agentview;
    eprintln!(
        "seeker policy train: row {}, {} dataset(s), {} windows; agentview {} view{} ({}), wrist {}; tokens {} {}x{}x{}, {} cached views; {:.2} M params; steps {}..{}",
        cfg.row,
        cfg.datasets.len(),
        trainer.data.windows(),
        a.spec.view.mode.name(),
        if cfg.model.film { " + box FiLM" } else { "" },
        a.roi_source.as_deref().unwrap_or("no boxes"),
        trainer.data.eye_in_hand.camera,
        a.backbone,
        a.grid[0],
        a.grid[1],
        a.dim,
        trainer.data.views,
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
        prefix: "policy",
    };
    drive(&mut trainer, &run, &schedule)
}

crate::train::steps_for!(
    PolicyTrainer,
    seeker_policy::train::PolicyStepLog,
    |log| format!("loss {:.4} overlay p {:.2}", log.loss, log.overlay_p)
);

/// Where a row's boxes come from in closed loop.
#[derive(Clone, Debug)]
enum BoxSource {
    /// No box (the whole image, no FiLM).
    None,
    /// A frozen Seeker on the live agentview.
    Seeker {
        checkpoint: PathBuf,
        weights: PathBuf,
    },
    /// The privileged stage-aware oracle from the simulator's state.
    Oracle,
    /// RVT2-Crop's heat-map predictor on the live agentview.
    Rvt2 { run: PathBuf, weights: PathBuf },
}

/// Everything a worker needs to build its own policy (loaded on its first decision).
#[derive(Debug)]
struct LiveSpec {
    checkpoint: PathBuf,
    weights: PathBuf,
    boxes: BoxSource,
    task: Task,
    /// The row's actions: absolute goals drive an environment made with absolute control.
    actions: ActionKind,
}

/// The refusals: another task, another ROI source, another camera set.
fn live_spec(args: &EvalArgs, task: Task) -> Result<LiveSpec> {
    row_spec(
        &RowSources {
            run: &args.run,
            weights: &args.weights,
            seeker_weights: args.seeker_weights.as_deref(),
            seeker: args.seeker.as_deref(),
            rvt2: args.rvt2.as_deref(),
        },
        task,
    )
}

/// What a row's live policy is built from.
struct RowSources<'a> {
    run: &'a Path,
    weights: &'a Path,
    seeker_weights: Option<&'a Path>,
    seeker: Option<&'a Path>,
    rvt2: Option<&'a Path>,
}

fn row_spec(args: &RowSources, task: Task) -> Result<LiveSpec> {
    let ckpt = PolicyCheckpoint::open(args.run)?;
    let meta = &ckpt.meta;
    if !meta
        .env_names
        .iter()
        .any(|e| e.as_deref() == Some(task.name()))
    {
        bail!(
            "{}: trained on {:?}, not {}",
            ckpt.dir.display(),
            meta.env_names.iter().flatten().collect::<Vec<_>>(),
            task.name()
        );
    }
    for (v, want) in [
        (&meta.agentview, "agentview"),
        (&meta.eye_in_hand, "robot0_eye_in_hand"),
    ] {
        if v.camera != want {
            bail!(
                "{}: trained on camera {} where the closed loop renders {want}",
                ckpt.dir.display(),
                v.camera
            );
        }
    }
    let source = meta.agentview.roi_source.as_deref();
    let weights = args.seeker_weights.unwrap_or(args.weights).to_path_buf();
    match (source, args.rvt2) {
        (Some("heatmap"), Some(r)) if args.seeker.is_none() => {
            let c = Rvt2Checkpoint::open(r)?;
            if c.meta.tokens.camera != "agentview" {
                bail!(
                    "{}: an RVT2 run of camera {}, not agentview",
                    r.display(),
                    c.meta.tokens.camera
                );
            }
            return Ok(LiveSpec {
                checkpoint: ckpt.dir.clone(),
                weights: args.weights.to_path_buf(),
                boxes: BoxSource::Rvt2 {
                    run: c.dir.clone(),
                    weights,
                },
                task,
                actions: ckpt.config.model.actions,
            });
        }
        (Some("heatmap"), _) => bail!(
            "{}: trained on RVT2-Crop boxes ({}); pass --rvt2 with that RVT2 run",
            ckpt.dir.display(),
            meta.agentview.spec.rois.as_deref().unwrap_or("?")
        ),
        (s, Some(r)) => bail!(
            "{}: trained on {} boxes, so --rvt2 {} would change its ROI source",
            ckpt.dir.display(),
            s.unwrap_or("no"),
            r.display()
        ),
        _ => {}
    }
    let boxes = match (source, args.seeker) {
        (None, None) => BoxSource::None,
        (Some("seeker"), Some(p)) => {
            let s = Checkpoint::open(p)?;
            if s.meta.tokens.camera != "agentview" {
                bail!(
                    "{}: a Seeker of camera {}, not agentview",
                    p.display(),
                    s.meta.tokens.camera
                );
            }
            BoxSource::Seeker {
                checkpoint: s.dir.clone(),
                weights,
            }
        }
        (Some("seeker"), None) => bail!(
            "{}: trained on Seeker boxes ({}); pass --seeker with that Seeker checkpoint",
            ckpt.dir.display(),
            meta.agentview.spec.rois.as_deref().unwrap_or("?")
        ),
        (Some("oracle"), None) => BoxSource::Oracle,
        (s, Some(p)) => bail!(
            "{}: trained on {} boxes, so --seeker {} would change its ROI source",
            ckpt.dir.display(),
            s.unwrap_or("no"),
            p.display()
        ),
        (Some(other), None) => bail!(
            "{}: boxes of source `{other}` cannot be made online",
            ckpt.dir.display()
        ),
    };
    Ok(LiveSpec {
        checkpoint: ckpt.dir.clone(),
        weights: args.weights.to_path_buf(),
        boxes,
        task,
        actions: ckpt.config.model.actions,
    })
}

/// The backbone `backbone` names with `weights`, refused unless they are the weights the
/// model at `model` saw (`sha256`).
pub(crate) fn frozen_backbone(
    backbone: &str,
    weights: &Path,
    sha256: &str,
    model: &Path,
) -> Result<Backbone> {
    let kind: BackboneKind = backbone.parse()?;
    let b = Backbone::load(kind, weights)?;
    if b.weights_sha256() != sha256 {
        bail!(
            "{}: its tokens came from weights {sha256}, {} is {}",
            model.display(),
            weights.display(),
            b.weights_sha256()
        );
    }
    Ok(b)
}

/// A live frame's centre view (the feature cache's view 0: a 14/15 crop resized to 224) and
/// where it sits in the frame.
pub(crate) fn centre_view(frame: &Image<u8>) -> Result<(Image<u8>, ViewCrop)> {
    let side = crop_side(frame.height().min(frame.width()));
    let (top, left) = ((frame.height() - side) / 2, (frame.width() - side) / 2);
    let mut crop = seeker_data::image::crop(frame, top, left, side, side)?;
    if side != 224 {
        crop = seeker_data::image::resize_bilinear_u8(&crop, 224, 224)?;
    }
    let view = ViewCrop {
        top: top as f32,
        left: left as f32,
        side: side as f32,
    };
    Ok((crop, view))
}

/// The tokens of a live frame's centre view, and that view.
fn centre_tokens(backbone: &Backbone, frame: &Image<u8>) -> Result<(Vec<f32>, ViewCrop)> {
    let (crop, view) = centre_view(frame)?;
    Ok((backbone.embed(&[crop])?.patches, view))
}

/// A frozen Seeker over live frames: the backbone on each frame's centre view, then the
/// readout of one task, as `seeker extract` runs it on a dataset's cache.
pub(crate) struct FrozenSeeker<'a> {
    pub backbone: &'a Backbone,
    pub extractor: &'a Extractor,
    pub normalizers: &'a seeker_data::Normalizers,
    pub proprio: ProprioKind,
    pub rotation: bool,
}

impl FrozenSeeker<'_> {
    /// The ROIs of `frames` (any sizes) with their raw proprioception `raw` (`T` rows): one
    /// backbone batch and one readout batch.
    pub(crate) fn rois(&self, frames: &[&Image<u8>], raw: &RawProprio) -> Result<DemoRois> {
        if raw.len() != frames.len() {
            bail!(
                "{} frames but proprioception of {} frames",
                frames.len(),
                raw.len()
            );
        }
        let mut crops = Vec::with_capacity(frames.len());
        let mut views = Vec::with_capacity(frames.len());
        for f in frames {
            let (c, v) = centre_view(f)?;
            crops.push(c);
            views.push(v);
        }
        let tokens = self.backbone.embed(&crops)?.patches;
        let per = tokens.len() / frames.len().max(1);
        let (state, _) = raw.states(self.normalizers, self.proprio, self.rotation)?;
        Ok(self.extractor.demo(
            frames.len(),
            &mut |t| Ok(tokens[t * per..(t + 1) * per].to_vec()),
            &state,
            &views,
        )?)
    }
}

/// The raw proprioception of one live observation (the simulator server runs a Panda).
fn live_proprio(obs: &Observation) -> Result<RawProprio> {
    Ok(RawProprio {
        eef_pos: raw_state(obs, EEF_POS)?,
        eef_quat: raw_state(obs, EEF_QUAT)?,
        fingers: raw_state(obs, GRIPPER)?,
        one_hot: [1.0, 0.0],
    })
}

/// A frozen Seeker running on the live agentview.
pub(crate) struct LiveSeeker {
    extractor: Extractor,
    backbone: Backbone,
    normalizers: seeker_data::Normalizers,
    rotation: bool,
    proprio: ProprioKind,
}

impl LiveSeeker {
    pub(crate) fn load(checkpoint: &Path, weights: &Path, task: Task) -> Result<Self> {
        let ckpt = Checkpoint::open(checkpoint)?;
        let entry = ckpt.task(Some(task.description()), Some(task.name()))?;
        let t = &ckpt.meta.tokens;
        let backbone = frozen_backbone(&t.backbone, weights, &t.weights_sha256, checkpoint)?;
        Ok(LiveSeeker {
            extractor: Extractor::new(&ckpt, entry.embedding.clone())?,
            backbone,
            rotation: ckpt.config.model.rotation,
            proprio: ckpt.config.model.proprio,
            normalizers: ckpt.normalizers.clone(),
        })
    }

    /// The Seeker box of a live frame, in its pixels: the readout on the centre crop's tokens.
    pub(crate) fn roi(&self, frame: &Image<u8>, obs: &Observation) -> Result<BoxPx> {
        let frozen = FrozenSeeker {
            backbone: &self.backbone,
            extractor: &self.extractor,
            normalizers: &self.normalizers,
            proprio: self.proprio,
            rotation: self.rotation,
        };
        Ok(frozen.rois(&[frame], &live_proprio(obs)?)?.box_at(0))
    }
}

/// RVT2-Crop's predictor running on the live agentview.
struct LiveRvt2 {
    extractor: Rvt2Extractor,
    backbone: Backbone,
}

impl LiveRvt2 {
    fn load(run: &Path, weights: &Path, task: Task) -> Result<Self> {
        let ckpt = Rvt2Checkpoint::open(run)?;
        let t = &ckpt.meta.tokens;
        let backbone = frozen_backbone(&t.backbone, weights, &t.weights_sha256, run)?;
        Ok(LiveRvt2 {
            extractor: Rvt2Extractor::new(&ckpt, Some(task.description()), Some(task.name()))?,
            backbone,
        })
    }

    /// The RVT2 box of a live frame, in its pixels: the predictor on the centre crop's tokens.
    fn roi(&self, frame: &Image<u8>, obs: &Observation) -> Result<BoxPx> {
        let (tokens, view) = centre_tokens(&self.backbone, frame)?;
        let g = raw_state(obs, GRIPPER)?;
        if g.len() != 2 {
            bail!("gripper_qpos has {} values, expected 2", g.len());
        }
        let map = self.extractor.heatmaps(&tokens, &[(g[0] - g[1]).abs()])?;
        Ok(self
            .extractor
            .box_of(&map, &view, [frame.height(), frame.width()]))
    }
}

/// One proprioception key of a live observation, checked to be finite.
pub(crate) fn raw_state(obs: &Observation, key: &str) -> Result<Vec<f32>> {
    let v: Vec<f32> = match key {
        EEF_POS => obs.eef_pos.iter().map(|&x| x as f32).collect(),
        EEF_QUAT => obs.eef_quat.iter().map(|&x| x as f32).collect(),
        GRIPPER => obs.gripper_qpos.iter().map(|&x| x as f32).collect(),
        other => bail!("no live value for proprioception key {other}"),
    };
    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
        bail!("the observation's {key} is {x}; expected finite proprioception");
    }
    Ok(v)
}

/// One frame's inputs to the policy.
#[derive(Clone)]
struct FrameInputs {
    agentview: Vec<f32>,
    eye_in_hand: Vec<f32>,
    film: Option<[f32; 3]>,
    state: Vec<f32>,
    /// The crop box actually used, in the frame's pixels (drawn on videos).
    shown: Option<BoxPx>,
}

/// The loaded models of one worker.
struct Loaded {
    policy: DiffusionPolicy,
    scheduler: Box<dyn Scheduler>,
    normalizers: seeker_data::Normalizers,
    agentview: ViewInfo,
    eye_in_hand: ViewInfo,
    state_keys: Vec<String>,
    film: bool,
    backbone: Backbone,
    seeker: Option<LiveSeeker>,
    rvt2: Option<LiveRvt2>,
    device: Device,
}

/// The policy of a row in closed loop.
struct LivePolicy {
    spec: Arc<LiveSpec>,
    loaded: Option<Loaded>,
    previous: Option<Observation>,
    /// The previous observation's inputs, computed when it arrived (so a decision embeds
    /// only its own frame).
    previous_inputs: Option<FrameInputs>,
    stages: StageTracker,
    /// The sampler's noise, reseeded from each episode's seed.
    noise: ChaCha8Rng,
}

/// The sampler's noise generator of an episode: seeded by the episode's seed alone, so an
/// episode acts the same on whichever worker thread runs it and whatever ran before it.
pub(crate) fn episode_noise(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

impl LivePolicy {
    fn new(spec: Arc<LiveSpec>) -> Self {
        Self {
            spec,
            loaded: None,
            previous: None,
            previous_inputs: None,
            stages: StageTracker::new(),
            noise: episode_noise(0),
        }
    }

    fn loaded(&mut self) -> Result<&Loaded> {
        if self.loaded.is_none() {
            let spec = &self.spec;
            let ckpt = PolicyCheckpoint::open(&spec.checkpoint)?;
            let device = seeker_model::device::inference();
            let a = &ckpt.meta.agentview;
            let backbone =
                frozen_backbone(&a.backbone, &spec.weights, &a.weights_sha256, &ckpt.dir)?;
            let seeker = match &spec.boxes {
                BoxSource::Seeker {
                    checkpoint,
                    weights,
                } => Some(LiveSeeker::load(checkpoint, weights, spec.task)?),
                _ => None,
            };
            let rvt2 = match &spec.boxes {
                BoxSource::Rvt2 { run, weights } => Some(LiveRvt2::load(run, weights, spec.task)?),
                _ => None,
            };
            self.loaded = Some(Loaded {
                policy: ckpt.policy(&device)?,
                scheduler: ckpt
                    .config
                    .inference
                    .build(NoiseSchedule::diffusion_policy())?,
                normalizers: ckpt.normalizers.clone(),
                agentview: ckpt.meta.agentview.clone(),
                eye_in_hand: ckpt.meta.eye_in_hand.clone(),
                state_keys: ckpt.meta.state_keys.clone(),
                film: ckpt.config.model.film,
                backbone,
                seeker,
                rvt2,
                device,
            });
        }
        self.loaded
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("the policy did not load"))
    }

    /// The stage-aware oracle box of a live frame (the state rule's stage). `seen`: the
    /// frame already went through [`Policy::observe`], which advanced the rule.
    fn oracle(&mut self, obs: &Observation, camera: &str, seen: bool) -> Result<BoxPx> {
        let frame = obs
            .cameras
            .get(camera)
            .with_context(|| format!("the observation has no {camera} image"))?;
        let cam = Camera::from(frame);
        let task = self.spec.task;
        let picked = obs.object(task.picked())?;
        let target = task.target().map(|t| obs.object(t)).transpose()?;
        let stage = if seen {
            self.stages.current()
        } else {
            self.stages
                .update(&seeker_sim::progress::state_frame(obs, task)?)
        };
        let held = cam.box_of(&picked.points).0;
        let tbox = target.map(|t| cam.box_of(&t.points).0);
        Ok(oracle_box(
            stage,
            Some(held),
            tbox,
            frame.width,
            frame.height,
        ))
    }

    fn inputs(&mut self, obs: &Observation, seen: bool) -> Result<FrameInputs> {
        let oracle = matches!(self.spec.boxes, BoxSource::Oracle);
        let camera = self.loaded()?.agentview.camera.clone();
        let oracle_roi = if oracle {
            Some(self.oracle(obs, &camera, seen)?)
        } else {
            None
        };
        let spec = self.spec.clone();
        let l = self.loaded()?;
        let image = |cam: &str| -> Result<Image<u8>> {
            let f = obs
                .cameras
                .get(cam)
                .with_context(|| format!("the observation has no {cam} image"))?;
            Ok(Image::new(f.height, f.width, 3, f.image.clone())?)
        };
        let agent = image(&l.agentview.camera)?;
        let eye = image(&l.eye_in_hand.camera)?;
        let (w, h) = (agent.width(), agent.height());
        let roi = match &spec.boxes {
            BoxSource::None => None,
            BoxSource::Oracle => oracle_roi,
            BoxSource::Seeker { .. } => match &l.seeker {
                Some(s) => Some(s.roi(&agent, obs)?),
                None => bail!("the Seeker did not load"),
            },
            BoxSource::Rvt2 { .. } => match &l.rvt2 {
                Some(r) => Some(r.roi(&agent, obs)?),
                None => bail!("the RVT2 predictor did not load"),
            },
        };
        let view = &l.agentview.spec.view;
        let none: Jitter = view.no_jitter();
        let focus = roi
            .map(|r| view.focus_box(&r, w, h, &none))
            .transpose()
            .context("the live ROI")?;
        let agent_in = policy_input(&agent, &l.agentview.spec, focus.as_ref(), &none, None)?;
        let eye_view = &l.eye_in_hand.spec;
        let eye_in = policy_input(&eye, eye_view, None, &eye_view.view.no_jitter(), None)?;
        let tokens = l.backbone.embed_sized(&[agent_in, eye_in])?.patches;
        let half = tokens.len() / 2;
        let mut state = Vec::new();
        for key in &l.state_keys {
            let mut v = raw_state(obs, key)?;
            l.normalizers.get(key)?.normalize(&mut v);
            state.extend(v);
        }
        let scale = w as f32 / view.work_px as f32;
        Ok(FrameInputs {
            agentview: tokens[..half].to_vec(),
            eye_in_hand: tokens[half..].to_vec(),
            film: if l.film {
                focus.map(|b| view.film(&b))
            } else {
                None
            },
            state,
            shown: focus.map(|b| {
                BoxPx::new(
                    b.x_min * scale,
                    b.y_min * scale,
                    b.x_max * scale,
                    b.y_max * scale,
                )
            }),
        })
    }

    fn decide(&mut self, obs: &Observation) -> Result<PolicyOutput> {
        // DP pads the first decision's history with its own observation.
        let frames = match (self.previous.take(), self.previous_inputs.take()) {
            (Some(_), Some(first)) => [first, self.inputs(obs, false)?],
            (Some(p), None) => [self.inputs(&p, true)?, self.inputs(obs, false)?],
            (None, _) => {
                let f = self.inputs(obs, false)?;
                [f.clone(), f]
            }
        };
        let mut out = self.chunks(&[frames])?;
        out.pop().context("no action chunk")
    }

    /// The action chunks of `B` decisions at once, each its two frames' inputs (oldest
    /// first): one diffusion sampling over `[B, …]`.
    fn chunks(&mut self, decisions: &[[FrameInputs; 2]]) -> Result<Vec<PolicyOutput>> {
        let kind = self.spec.actions;
        self.loaded()?;
        let Self { loaded, noise, .. } = self;
        let l = loaded.as_ref().context("the policy did not load")?;
        let (b, to) = (decisions.len(), 2);
        let Some(first) = decisions.first() else {
            return Ok(Vec::new());
        };
        let (a, d) = (l.agentview.grid[0] * l.agentview.grid[1], l.agentview.dim);
        let cat = |f: &dyn Fn(&FrameInputs) -> Vec<f32>| -> Vec<f32> {
            decisions.iter().flatten().flat_map(f).collect()
        };
        let s = first[1].state.len();
        let film = if l.film {
            let mut v = Vec::with_capacity(b * to * 3);
            for f in decisions.iter().flatten() {
                match f.film {
                    Some(x) => v.extend(x),
                    None => bail!("the policy has box FiLM but the frame has no box"),
                }
            }
            Some(Tensor::<1>::from_floats(v.as_slice(), &l.device).reshape([b, to, 3]))
        } else {
            None
        };
        let obs_t = PolicyObs {
            agentview: Tensor::<1>::from_floats(
                cat(&|f| f.agentview.clone()).as_slice(),
                &l.device,
            )
            .reshape([b, to, a, d]),
            eye_in_hand: Tensor::<1>::from_floats(
                cat(&|f| f.eye_in_hand.clone()).as_slice(),
                &l.device,
            )
            .reshape([b, to, a, d]),
            film_box: film,
            state: Tensor::<1>::from_floats(cat(&|f| f.state.clone()).as_slice(), &l.device)
                .reshape([b, to, s]),
        };
        let chunk = l
            .policy
            .predict_action(obs_t, l.scheduler.as_ref(), noise)?;
        let v = tensor_vec(chunk)?;
        let norm = l.normalizers.get(kind.key())?;
        v.chunks_exact(v.len() / b)
            .zip(decisions)
            .map(|(c, frames)| {
                Ok(PolicyOutput {
                    actions: env_actions(c, norm, kind)?,
                    roi_box: frames[1]
                        .shown
                        .map(|b| [b.x_min, b.y_min, b.x_max, b.y_max]),
                    stage: None,
                })
            })
            .collect()
    }
}

/// The environment's 7-D actions of a predicted chunk: deltas unnormalised, or absolute goals
/// `[pos 3, 6-D rotation, gripper]` as unnormalised position, axis-angle and gripper.
pub(crate) fn env_actions(
    v: &[f32],
    norm: &seeker_data::MinMaxNormalizer,
    kind: ActionKind,
) -> Result<Vec<[f64; 7]>> {
    let dim = seeker_model::proprio::action_dim(kind);
    if norm.dim() != 7 || !v.len().is_multiple_of(dim) {
        bail!(
            "the policy predicts {} values for {dim}-wide actions, with a {}-wide normaliser",
            v.len(),
            norm.dim()
        );
    }
    v.chunks_exact(dim)
        .map(|c| {
            let mut raw = [0.0f32; 7];
            match kind {
                ActionKind::Delta => raw.copy_from_slice(c),
                ActionKind::Absolute => {
                    raw[..3].copy_from_slice(&c[..3]);
                    raw[6] = c[9];
                }
            }
            norm.unnormalize(&mut raw);
            let mut a = raw.map(f64::from);
            if kind == ActionKind::Absolute {
                let r6: [f64; 6] = std::array::from_fn(|i| f64::from(c[3 + i]));
                let m = rotation_6d_to_matrix(&r6);
                let aa = matrix_to_axis_angle(&m);
                if !aa.iter().all(|x| x.is_finite()) {
                    bail!("the policy predicted a degenerate 6-D rotation {r6:?}");
                }
                a[3..6].copy_from_slice(&aa);
            }
            Ok(a)
        })
        .collect()
}

pub(crate) fn sim_err(e: anyhow::Error) -> SimError {
    SimError::Invalid(format!("{e:#}"))
}

impl Policy for LivePolicy {
    fn reset(&mut self, seed: u64) {
        self.previous = None;
        self.previous_inputs = None;
        self.stages = StageTracker::new();
        self.noise = episode_noise(seed);
    }

    fn act(&mut self, obs: &Observation) -> seeker_sim::Result<PolicyOutput> {
        self.decide(obs).map_err(sim_err)
    }

    fn cameras(&self) -> Vec<String> {
        vec!["agentview".into(), "robot0_eye_in_hand".into()]
    }

    fn history(&self) -> usize {
        2
    }

    fn absolute(&self) -> bool {
        self.spec.actions == ActionKind::Absolute
    }

    fn observe(&mut self, obs: &Observation) -> seeker_sim::Result<()> {
        // The oracle's stage latch must see every step, rendered or not.
        if matches!(self.spec.boxes, BoxSource::Oracle) {
            let f = seeker_sim::progress::state_frame(obs, self.spec.task)?;
            self.stages.update(&f);
        }
        // A rendered observation is one the next decision reads: embed it now.
        self.previous_inputs = if obs.cameras.is_empty() {
            None
        } else {
            Some(self.inputs(obs, true).map_err(sim_err)?)
        };
        self.previous = Some(obs.clone());
        Ok(())
    }
}

/// A row ready for closed loop: its names, and a factory of live policies (one per worker).
pub(crate) struct LiveRow {
    pub name: String,
    pub row: String,
    pub step: usize,
    pub checkpoint: PathBuf,
    /// The sampler, as the report records it.
    pub inference: serde_json::Value,
    pub make: Box<dyn Fn() -> Box<dyn Policy> + Sync>,
    /// What the row adds to the report once the episodes are done.
    pub record: Box<dyn Fn() -> serde_json::Value>,
}

/// An image row of `args.run` ready for closed loop.
fn image_row(args: &EvalArgs, task: Task) -> Result<LiveRow> {
    let spec = Arc::new(live_spec(args, task)?);
    let row = PolicyCheckpoint::open(&args.run)?;
    // Load once here so that a bad checkpoint or weights file fails before any simulator starts.
    let mut probe = LivePolicy::new(spec.clone());
    probe.loaded()?;
    drop(probe);
    let make = move || -> Box<dyn Policy> { Box::new(LivePolicy::new(spec.clone())) };
    Ok(LiveRow {
        name: format!("{} (step {})", row.meta.row, row.meta.step),
        row: row.meta.row.clone(),
        step: row.meta.step,
        checkpoint: row.dir.clone(),
        inference: serde_json::to_value(&row.config.inference)?,
        make: Box::new(make),
        record: Box::new(|| serde_json::json!({})),
    })
}

/// An image row's policy for `seeker serve`: loaded once, then one action chunk per request
/// from that request's own observations (so requests share no episode state).
pub(crate) struct ServedPolicy {
    inner: LivePolicy,
    /// The two cameras' names (agentview, eye-in-hand), as the request's image keys.
    pub cameras: [String; 2],
    /// The task the row was trained on.
    pub task: Task,
    /// The policy's observation history (Diffusion Policy's 2).
    pub history: usize,
    /// Absolute goals instead of deltas.
    pub absolute: bool,
}

impl ServedPolicy {
    /// The row at `run`, with its boxes from the Seeker at `seeker` when it was trained on
    /// Seeker boxes; refused for rows whose boxes cannot come from a request (oracle,
    /// RVT2) and for DP3 rows (point clouds).
    pub(crate) fn load(
        run: &Path,
        seeker: Option<&Path>,
        weights: &Path,
        seeker_weights: Option<&Path>,
    ) -> Result<Self> {
        if seeker_policy::dp3_run::is_dp3_checkpoint(run) {
            bail!(
                "{}: a DP3 row reads point clouds; seeker serve takes image rows",
                run.display()
            );
        }
        let ckpt = PolicyCheckpoint::open(run)?;
        let task = ckpt
            .meta
            .env_names
            .iter()
            .flatten()
            .find_map(|e| Task::parse(e).ok())
            .with_context(|| {
                format!(
                    "{}: trained on {:?}, none of them a task this build knows",
                    ckpt.dir.display(),
                    ckpt.meta.env_names.iter().flatten().collect::<Vec<_>>()
                )
            })?;
        let source = ckpt.meta.agentview.roi_source.as_deref();
        match source {
            Some("oracle") => bail!(
                "{}: trained on oracle boxes, which need the simulator's state; a request has none",
                ckpt.dir.display()
            ),
            Some("heatmap") => bail!(
                "{}: trained on RVT2-Crop boxes; seeker serve makes boxes with the Seeker only",
                ckpt.dir.display()
            ),
            _ => {}
        }
        // A row without boxes (DiffPo, MirrorAug) ignores the served Seeker.
        let sources = RowSources {
            run,
            weights,
            seeker_weights,
            seeker: if source == Some("seeker") {
                seeker
            } else {
                None
            },
            rvt2: None,
        };
        let spec = Arc::new(row_spec(&sources, task)?);
        let mut inner = LivePolicy::new(spec);
        inner.loaded()?;
        let cameras = [
            ckpt.meta.agentview.camera.clone(),
            ckpt.meta.eye_in_hand.camera.clone(),
        ];
        let absolute = inner.absolute();
        Ok(ServedPolicy {
            history: inner.history(),
            inner,
            cameras,
            task,
            absolute,
        })
    }

    /// The next action chunk of each request, from its `frames` (oldest first, at most
    /// [`ServedPolicy::history`]; a single frame is its own history, as Diffusion Policy pads
    /// the first decision): one diffusion sampling for all of them.
    pub(crate) fn act_many(&mut self, requests: &[Vec<Observation>]) -> Result<Vec<PolicyOutput>> {
        let mut decisions = Vec::with_capacity(requests.len());
        for frames in requests {
            if frames.is_empty() || frames.len() > self.history {
                bail!(
                    "{} observations; the policy reads 1 to {}",
                    frames.len(),
                    self.history
                );
            }
            let mut ins = frames
                .iter()
                .map(|f| self.inner.inputs(f, false))
                .collect::<Result<Vec<_>>>()?;
            let last = ins.pop().context("no observation to act on")?;
            let before = ins.pop().unwrap_or_else(|| last.clone());
            decisions.push([before, last]);
        }
        self.inner.chunks(&decisions)
    }
}

fn eval(args: EvalArgs) -> Result<ExitCode> {
    let task = Task::parse(&args.task)?;
    let live = if seeker_policy::dp3_run::is_dp3_checkpoint(&args.run) {
        crate::policy_dp3::live(&args, task)?
    } else {
        image_row(&args, task)?
    };
    let mut config = EvalConfig::new(task, args.episodes);
    config.seed = args.seed;
    config.seed_groups = args.seeds;
    config.workers = args.workers;
    config.video_dir = args.video.clone();
    config.background = crate::sim::background(args.background, &args.textures)?;
    let total = (args.episodes * args.seeds) as u64;
    let bar = ProgressBar::new(total).with_style(
        ProgressStyle::with_template(
            "  {prefix} {bar:30} {pos}/{len} episodes [{elapsed_precise}] eta {eta}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    bar.set_prefix(task.name());
    let start = Instant::now();
    let report = crate::recording::evaluate(
        &config,
        &args.server.config(),
        &live.name,
        &*live.make,
        &|n| bar.set_position(n as u64),
        args.rerun.as_deref(),
    )
    .with_context(|| format!("evaluating {} on {}", args.run.display(), task.name()))?;
    bar.finish_and_clear();
    let secs = start.elapsed().as_secs_f64();
    let mut json = serde_json::json!({
        "report": report,
        "row": live.row,
        "step": live.step,
        "checkpoint": live.checkpoint,
        "seconds": secs,
        "episodes_per_hour": report.episodes.len() as f64 * 3600.0 / secs.max(1e-9),
        "inference": live.inference,
    });
    if let (Some(out), serde_json::Value::Object(extra)) = (json.as_object_mut(), (live.record)()) {
        out.extend(extra);
    }
    if let Some(out) = &args.out {
        seeker_data::atomic::write_bytes(out, serde_json::to_string_pretty(&json)?.as_bytes())
            .with_context(|| format!("writing {}", out.display()))?;
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        crate::sim::print_groups(&report);
        println!(
            "{} with {}: success {:.1} ± {:.1} % over {} seed group(s) of {} episodes; {:.0} s ({:.0} episodes/hour, {} retried)",
            report.task,
            report.policy,
            100.0 * report.mean,
            100.0 * report.std,
            report.groups.len(),
            args.episodes,
            secs,
            report.episodes.len() as f64 * 3600.0 / secs.max(1e-9),
            report.retries
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// One row of the table.
#[derive(Debug, serde::Serialize)]
struct TableRow {
    row: String,
    agentview: String,
    film: bool,
    boxes: String,
    train_steps: usize,
    train_s: Option<f64>,
    episodes: usize,
    seed_groups: usize,
    mean: f64,
    std: f64,
    eval_s: f64,
    retries: usize,
    /// Fractions of episodes that grasped / lifted / placed (absent in older reports).
    reached: Option<seeker_sim::progress::ReachedRates>,
}

/// The training time of a run: the sum over its sessions of the last `elapsed_s` logged
/// before each restart (a resumed run starts its clock again).
fn train_seconds(run: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(run.join("metrics.jsonl")).ok()?;
    let (mut total, mut last) = (0.0, 0.0f64);
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).ok()?;
        let e = v.get("elapsed_s")?.as_f64()?;
        if e < last {
            total += last;
        }
        last = e;
    }
    Some(total + last)
}

/// A report's `reached` rates, if it has them (reports before `progress` do not, and those of
/// its first rule, without `rose`, are read as not having them).
fn reached_rates(v: &serde_json::Value) -> Option<seeker_sim::progress::ReachedRates> {
    serde_json::from_value(v.clone()).ok()
}

fn table(args: TableArgs) -> Result<ExitCode> {
    let task = Task::parse(&args.task)?;
    let mut rows = Vec::new();
    for run in &args.runs {
        let (row, agentview, film, boxes, train_steps) =
            if seeker_policy::dp3_run::is_dp3_checkpoint(run) {
                crate::policy_dp3::table_columns(run)?
            } else {
                let ckpt = PolicyCheckpoint::open(run)?;
                let a = &ckpt.meta.agentview;
                (
                    ckpt.meta.row.clone(),
                    a.spec.view.mode.name().to_string(),
                    ckpt.config.model.film,
                    a.roi_source.clone().unwrap_or_else(|| "-".into()),
                    ckpt.meta.step,
                )
            };
        let path = run.join(match args.background {
            crate::sim::Background::Original => format!("eval_{}.json", task.name()),
            crate::sim::Background::Shuffled => format!("eval_{}_shuffled.json", task.name()),
        });
        let text = std::fs::read_to_string(&path).with_context(|| {
            let flag = match args.background {
                crate::sim::Background::Original => "",
                crate::sim::Background::Shuffled => " --background shuffled",
            };
            format!(
                "{}: no evaluation; run `seeker policy eval --run {} --task {}{flag} --out {}`",
                path.display(),
                run.display(),
                task.name(),
                path.display()
            )
        })?;
        let v: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{}: not an evaluation report", path.display()))?;
        let r = &v["report"];
        let num = |x: &serde_json::Value, what: &str| -> Result<f64> {
            x.as_f64()
                .with_context(|| format!("{}: `{what}` missing", path.display()))
        };
        rows.push(TableRow {
            row,
            agentview,
            film,
            boxes,
            train_steps,
            train_s: train_seconds(run),
            episodes: r["episodes"].as_array().map_or(0, Vec::len),
            seed_groups: r["groups"].as_array().map_or(0, Vec::len),
            mean: num(&r["mean"], "report.mean")?,
            std: num(&r["std"], "report.std")?,
            eval_s: num(&v["seconds"], "seconds")?,
            retries: r["retries"].as_u64().unwrap_or(0) as usize,
            reached: reached_rates(&r["reached"]),
        });
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&rows)?);
        return Ok(ExitCode::SUCCESS);
    }
    println!("| row | agentview | box FiLM | boxes | training steps (min) | episodes | success % | grasp / lift / place % | evaluation (min) |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    for r in &rows {
        let reached = r.reached.map_or("-".into(), |x| {
            format!(
                "{:.0} / {:.0} / {:.0}",
                100.0 * x.grasp,
                100.0 * x.lift,
                100.0 * x.place
            )
        });
        println!(
            "| {} | {} | {} | {} | {} ({}) | {} x {} | {:.1} ± {:.1} | {reached} | {:.0} |",
            r.row,
            r.agentview,
            if r.film { "yes" } else { "-" },
            r.boxes,
            r.train_steps,
            r.train_s.map_or("?".into(), |s| format!("{:.0}", s / 60.0)),
            r.seed_groups,
            r.episodes / r.seed_groups.max(1),
            100.0 * r.mean,
            100.0 * r.std,
            r.eval_s / 60.0
        );
    }
    Ok(ExitCode::SUCCESS)
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// The policy run (its latest checkpoint).
    #[arg(long)]
    pub run: PathBuf,
    /// A dataset of the run's task whose frames stand in for live observations.
    #[arg(long)]
    pub dataset: PathBuf,
    /// The Seeker checkpoint, for rows whose boxes came from Seeker.
    #[arg(long)]
    pub seeker: Option<PathBuf>,
    #[arg(long, default_value = "weights/efficientnet-lite0.safetensors")]
    pub weights: PathBuf,
    /// Timed control steps (after one warm-up).
    #[arg(long, default_value_t = 30)]
    pub control_steps: usize,
    /// Timed training steps (after one warm-up).
    #[arg(long, default_value_t = 10)]
    pub train_steps: usize,
    /// Python with torch for the training-step reference (default: $SEEKER_TORCH_PYTHON, else
    /// .venv-ref/bin/python).
    #[arg(long)]
    pub python: Option<PathBuf>,
    /// Skip the PyTorch reference.
    #[arg(long)]
    pub no_reference: bool,
    /// The run's agentview policy cache of `--dataset`: check that the live inputs of its
    /// first demo's frames equal the cache's evaluation view (what the policy trained on).
    #[arg(long)]
    pub check_cache: Option<PathBuf>,
    /// Print the figures as JSON.
    #[arg(long)]
    pub json: bool,
}

/// The largest difference between the live agentview tokens of a stored frame and the
/// cache's view 0 of it, over the first demo's first `frames` frames (and the boxes' FiLM
/// inputs).
fn live_vs_cache(
    live: &mut LivePolicy,
    ds: &seeker_data::Dataset,
    cache: &Path,
    frames: usize,
) -> Result<(f32, f32)> {
    let c = seeker_vision::cache::FeatureCache::open(cache)?;
    c.check_dataset(ds)?;
    let name = &ds.demos().first().context("no demos")?.name;
    let tokens = c.demo(name)?;
    let view = live.loaded()?.agentview.spec.view.clone();
    let (mut tok_err, mut film_err) = (0.0f32, 0.0f32);
    for t in 0..frames.min(tokens.frames) {
        let obs = stored_observation(ds, 0, t)?;
        let got = live.inputs(&obs, true)?;
        let want = tokens.tokens(t, 0).context("no cached tokens")?;
        for (a, b) in got.agentview.iter().zip(&want) {
            tok_err = tok_err.max((a - b).abs() / (1.0 + b.abs()));
        }
        if let (Some(f), Some(b)) = (got.film, tokens.views[t][0].focus) {
            for (x, y) in f.iter().zip(view.film(&b)) {
                film_err = film_err.max((x - y).abs());
            }
        }
    }
    Ok((tok_err, film_err))
}

/// A stored frame as the simulator would send it: both cameras with their calibration and the
/// proprioception.
fn stored_observation(ds: &seeker_data::Dataset, demo: usize, t: usize) -> Result<Observation> {
    use seeker_sim::protocol::CameraFrame;
    let row = |key: &str| -> Result<Vec<f64>> {
        let a = ds.array(demo, key)?;
        let v = a.read_rows_f32(t, t + 1)?;
        Ok(v.into_iter().map(f64::from).collect())
    };
    let mut cameras = std::collections::BTreeMap::new();
    for cam in ["agentview", "robot0_eye_in_hand"] {
        let img = ds.array(demo, &format!("obs/{cam}_image"))?;
        let shape = img.shape().to_vec();
        let image: Vec<u8> = img.read_rows(t, t + 1)?;
        let k = row(&format!("obs/{cam}_intrinsics"))?;
        let pose = row(&format!("obs/{cam}_world_from_camera"))?;
        cameras.insert(
            cam.to_string(),
            CameraFrame {
                height: shape[1],
                width: shape[2],
                image,
                depth_mm: None,
                depth_height: None,
                depth_width: None,
                intrinsics: k
                    .try_into()
                    .map_err(|_| anyhow::anyhow!("{cam}_intrinsics: expected 9 values"))?,
                world_from_camera: pose
                    .try_into()
                    .map_err(|_| anyhow::anyhow!("{cam}_world_from_camera: expected 16 values"))?,
            },
        );
    }
    let p3 = |v: Vec<f64>| -> Result<[f64; 3]> {
        v.try_into()
            .map_err(|_| anyhow::anyhow!("expected 3 values"))
    };
    let q4 = |v: Vec<f64>| -> Result<[f64; 4]> {
        v.try_into()
            .map_err(|_| anyhow::anyhow!("expected 4 values"))
    };
    Ok(Observation {
        eef_pos: p3(row(EEF_POS)?)?,
        eef_quat: q4(row(EEF_QUAT)?)?,
        gripper_qpos: row(GRIPPER)?,
        joint_pos: Vec::new(),
        joint_vel: Vec::new(),
        state: Vec::new(),
        success: false,
        objects: Default::default(),
        cameras,
        reward: None,
        goal: None,
    })
}

pub(crate) fn percentile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    sorted[((sorted.len() - 1) as f64 * q).round() as usize]
}

/// `seeker bench policy`: one control step (ROI, crop features, sampling), one training step
/// beside the same modules in PyTorch, and the closed-loop episodes per hour of the run's
/// evaluations.
pub fn bench(args: BenchArgs) -> Result<ExitCode> {
    let ckpt = PolicyCheckpoint::open(&args.run)?;
    let ds = seeker_data::Dataset::open(&args.dataset)?;
    let task = Task::parse(ds.env_name().unwrap_or("Stack"))?;
    let eval_args = EvalArgs {
        run: args.run.clone(),
        task: task.name().into(),
        episodes: 1,
        seeds: 1,
        seed: 0,
        workers: 1,
        video: None,
        rerun: None,
        seeker: args.seeker.clone(),
        rvt2: None,
        weights: args.weights.clone(),
        seeker_weights: None,
        out: None,
        background: crate::sim::Background::Original,
        textures: crate::sim::TextureArgs {
            table_textures: None,
            texture_count: seeker_sim::background::TRAIN_TEXTURES,
        },
        server: ServerArgs {
            python: None,
            step_timeout: 60,
            stall_seconds: 20,
        },
        json: false,
    };
    let spec = Arc::new(live_spec(&eval_args, task)?);
    if matches!(spec.boxes, BoxSource::Oracle) {
        bail!("the oracle needs the simulator's object state; bench a Seeker or DiffPo row");
    }
    let mut live = LivePolicy::new(spec);
    live.loaded()?;
    let parity = match &args.check_cache {
        Some(c) => Some(live_vs_cache(&mut live, &ds, c, 20)?),
        None => None,
    };
    let len = ds.demos().first().map_or(0, |d| d.len);
    if len < 2 {
        bail!(
            "{}: the first demo needs at least 2 frames",
            args.dataset.display()
        );
    }
    let mut ms = Vec::new();
    for i in 0..=args.control_steps {
        let t = 1 + i % (len - 1);
        let prev = stored_observation(&ds, 0, t - 1)?;
        let obs = stored_observation(&ds, 0, t)?;
        live.observe(&prev).map_err(|e| anyhow::anyhow!("{e}"))?;
        let start = Instant::now();
        live.decide(&obs)?;
        if i > 0 {
            ms.push(1e3 * start.elapsed().as_secs_f64());
        }
    }
    ms.sort_by(f64::total_cmp);
    let (p50, p90) = (percentile(&ms, 0.5), percentile(&ms, 0.9));

    let mut cfg = ckpt.config.clone();
    let tmp = tempfile::tempdir()?;
    cfg.run_dir = tmp.path().join("run");
    let mut trainer = PolicyTrainer::new(cfg.clone(), false)?;
    trainer.step()?;
    let start = Instant::now();
    for _ in 0..args.train_steps {
        trainer.step()?;
    }
    let train_ms = 1e3 * start.elapsed().as_secs_f64() / args.train_steps.max(1) as f64;
    let threads = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let mut torch_ms = None;
    if !args.no_reference {
        let python = crate::bench::torch_python(args.python.as_deref());
        let spec = tmp.path().join("spec.json");
        let a = &ckpt.meta.agentview;
        let m = &cfg.model;
        std::fs::write(
            &spec,
            serde_json::to_vec(&serde_json::json!({
                "batch": cfg.optim.batch_size, "tokens": a.grid[0] * a.grid[1], "token_dim": a.dim,
                "state_dim": ckpt.meta.state_dim, "action_dim": ckpt.meta.action_dim,
                "feature_dim": m.feature_dim, "keypoints": m.keypoints, "token_hidden": m.token_hidden,
                "fused_dim": m.fused_dim, "film": m.film, "n_obs": m.n_obs, "horizon": m.horizon,
                "down_dims": m.down_dims, "steps": args.train_steps, "threads": threads}))?,
        )?;
        eprintln!("  PyTorch reference ({}) …", python.display());
        let v = crate::bench::run_reference(
            "PyTorch",
            &python,
            &crate::bench::script_path("scripts/bench/policy_torch.py")?,
            &spec,
            &[("OMP_NUM_THREADS", threads.to_string())],
        )?;
        torch_ms = v["train_step_ms"].as_f64();
    }
    let evals: Vec<serde_json::Value> = std::fs::read_dir(&args.run)?
        .flatten()
        .filter(|e| e.file_name().to_string_lossy().starts_with("eval_"))
        .filter_map(|e| std::fs::read_to_string(e.path()).ok())
        .filter_map(|t| serde_json::from_str(&t).ok())
        .collect();
    let per_hour: Vec<f64> = evals
        .iter()
        .filter_map(|v| v["episodes_per_hour"].as_f64())
        .collect();
    let report = serde_json::json!({
        "row": ckpt.meta.row,
        "inference": ckpt.config.inference,
        "control_step_ms_p50": p50,
        "control_step_ms_p90": p90,
        "train_step_ms": train_ms,
        "batch": cfg.optim.batch_size,
        "torch_train_step_ms": torch_ms,
        "ratio_vs_torch": torch_ms.map(|t| train_ms / t),
        "episodes_per_hour": per_hour,
        "threads": threads,
        "backend": seeker_model::device::backend_name(),
        "live_vs_cache_token_rel_err": parity.map(|p| p.0),
        "live_vs_cache_film_err": parity.map(|p| p.1),
    });
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "{}: control step p50 {p50:.1} ms, p90 {p90:.1} ms ({:?}); training step {train_ms:.0} ms at batch {}{}; closed loop {:?} episodes/hour",
            ckpt.meta.row,
            ckpt.config.inference,
            cfg.optim.batch_size,
            torch_ms.map_or(String::new(), |t| format!(" (PyTorch {t:.0} ms, ratio {:.2})", train_ms / t)),
            per_hour
        );
        if let Some((t, f)) = parity {
            println!("  live inputs vs the cache's evaluation view: tokens rel. error {t:.2e} (f16 cache), box FiLM {f:.2e}");
        }
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;
    use seeker_data::image::{PolicyView, ViewMode};
    use seeker_policy::config::{PolicyDataset, PolicyModel, PolicySchedule};
    use seeker_policy::PolicyMeta;
    use seeker_vision::cache::PolicySpec;

    #[test]
    fn the_table_reads_reached_rates_and_tolerates_older_reports() {
        let v = serde_json::json!({"grasp": 0.5, "lift": 0.25, "place": 0.0, "rose": 0.5});
        let r = reached_rates(&v).unwrap();
        assert_eq!((r.grasp, r.lift, r.place, r.rose), (0.5, 0.25, 0.0, 0.5));
        let first_rule = serde_json::json!({"grasp": 0.5, "lift": 0.25, "place": 0.0});
        assert!(reached_rates(&first_rule).is_none());
        assert!(reached_rates(&serde_json::Value::Null).is_none());
        assert!(reached_rates(&serde_json::json!({"grasp": 0.5})).is_none());
    }

    /// A policy checkpoint folder with everything `live_spec` reads (no weights).
    fn checkpoint(dir: &Path, camera: &str, mode: ViewMode, source: Option<&str>) -> PathBuf {
        let view = |camera: &str, mode, source: Option<&str>| ViewInfo {
            camera: camera.into(),
            backbone: "efficientnet-lite0".into(),
            weights_sha256: "0".into(),
            grid: [7, 7],
            dim: 112,
            spec: PolicySpec {
                view: PolicyView::with_mode(mode),
                encoder_px: 112,
                rois: source.map(|s| format!("r.hdf5 ({s})")),
                flip: false,
                guided: None,
            },
            roi_source: source.map(str::to_string),
        };
        let meta = PolicyMeta {
            format: seeker_policy::checkpoint::FORMAT,
            step: 10,
            row: "row".into(),
            agentview: view(camera, mode, source),
            eye_in_hand: view("robot0_eye_in_hand", ViewMode::Whole, None),
            env_names: vec![Some("Stack".into())],
            state_keys: vec![],
            state_dim: 9,
            action_dim: 7,
        };
        let cfg = PolicyConfig {
            run_dir: dir.to_path_buf(),
            row: "row".into(),
            datasets: vec![PolicyDataset {
                path: "d.hdf5".into(),
                agentview: "a".into(),
                eye_in_hand: "e".into(),
                film_rois: None,
                agentview_mirror: None,
                eye_in_hand_mirror: None,
            }],
            model: PolicyModel::default(),
            optim: Default::default(),
            schedule: PolicySchedule::default(),
            inference: seeker_model::scheduler::SchedulerConfig::ddim(),
            mirror: Default::default(),
        };
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("meta.json"), serde_json::to_vec(&meta).unwrap()).unwrap();
        std::fs::write(dir.join("config.toml"), cfg.to_toml().unwrap()).unwrap();
        seeker_data::Normalizers::default()
            .save(&dir.join("normalizers.json"))
            .unwrap();
        dir.to_path_buf()
    }

    fn args(run: &Path, task: &str, seeker: Option<&Path>) -> EvalArgs {
        EvalArgs {
            run: run.to_path_buf(),
            task: task.into(),
            episodes: 1,
            seeds: 1,
            seed: 0,
            workers: 1,
            video: None,
            rerun: None,
            seeker: seeker.map(Path::to_path_buf),
            rvt2: None,
            weights: "w.safetensors".into(),
            seeker_weights: None,
            out: None,
            background: crate::sim::Background::Original,
            textures: crate::sim::TextureArgs {
                table_textures: None,
                texture_count: seeker_sim::background::TRAIN_TEXTURES,
            },
            server: ServerArgs {
                python: None,
                step_timeout: 60,
                stall_seconds: 20,
            },
            json: false,
        }
    }

    fn refusal(a: &EvalArgs) -> String {
        let task = Task::parse(&a.task).unwrap();
        let e = live_spec(a, task).err().unwrap().to_string();
        assert!(!e.contains('\n'), "one line: {e}");
        e
    }

    #[test]
    fn a_checkpoint_is_refused_with_another_task_camera_or_roi_source() {
        let dir = tempfile::tempdir().unwrap();
        let diffpo = checkpoint(&dir.path().join("d"), "agentview", ViewMode::Whole, None);
        let spec = live_spec(&args(&diffpo, "Stack", None), Task::Stack).unwrap();
        assert!(matches!(spec.boxes, BoxSource::None));
        let e = refusal(&args(&diffpo, "NutAssemblySquare", None));
        assert!(e.contains("not NutAssemblySquare"), "{e}");
        let oracle = checkpoint(
            &dir.path().join("o"),
            "agentview",
            ViewMode::Crop,
            Some("oracle"),
        );
        let spec = live_spec(&args(&oracle, "Stack", None), Task::Stack).unwrap();
        assert!(matches!(spec.boxes, BoxSource::Oracle));
        let e = refusal(&args(&oracle, "Stack", Some(Path::new("runs/x"))));
        assert!(
            e.contains("trained on oracle boxes") && e.contains("ROI source"),
            "{e}"
        );
        let seeker = checkpoint(
            &dir.path().join("s"),
            "agentview",
            ViewMode::Crop,
            Some("seeker"),
        );
        let e = refusal(&args(&seeker, "Stack", None));
        assert!(e.contains("pass --seeker"), "{e}");
        let fixed = checkpoint(
            &dir.path().join("f"),
            "agentview",
            ViewMode::Crop,
            Some("fixed"),
        );
        let e = refusal(&args(&fixed, "Stack", None));
        assert!(e.contains("cannot be made online"), "{e}");
        // RVT2-Crop boxes need --rvt2, and --rvt2 is refused for another source.
        let rvt2 = checkpoint(
            &dir.path().join("r"),
            "agentview",
            ViewMode::Crop,
            Some("heatmap"),
        );
        let e = refusal(&args(&rvt2, "Stack", None));
        assert!(e.contains("pass --rvt2"), "{e}");
        let mut a = args(&oracle, "Stack", None);
        a.rvt2 = Some("runs/r".into());
        let e = refusal(&a);
        assert!(e.contains("--rvt2") && e.contains("oracle boxes"), "{e}");
        let front = checkpoint(&dir.path().join("c"), "frontview", ViewMode::Whole, None);
        let e = refusal(&args(&front, "Stack", None));
        assert!(e.contains("camera frontview"), "{e}");
    }
}
