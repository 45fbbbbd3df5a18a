//! `seeker policy train | eval` for a DP3 row: training on the point clouds of `seeker
//! pointcloud`, and the closed loop that makes each observation's cloud the same way from the
//! live depth (every camera fused in the world frame, the manual crop, the Seeker filter on the
//! live agentview box when the row was trained with it, farthest-point sampling).

use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use burn::prelude::*;
use rand_chacha::ChaCha8Rng;
use seeker_data::camera::DepthFrame;
use seeker_data::image::{resize_bilinear_u8, Image};
use seeker_data::pointcloud::{frame_cloud, BoxFilter, View, Workspace};
use seeker_model::checkpoint::Checkpoint;
use seeker_model::error::tensor_vec;
use seeker_model::proprio::ActionKind;
use seeker_model::run::RunDir;
use seeker_model::scheduler::DdimScheduler;
use seeker_policy::dp3::Dp3Policy;
use seeker_policy::dp3_run::{CloudSpec, Dp3Checkpoint, Dp3Config, Dp3Trainer, POINT_CLOUD};
use seeker_sim::camera::Camera;
use seeker_sim::{Observation, Policy, PolicyOutput, Task};

use crate::policy::{env_actions, episode_noise, raw_state, sim_err, LiveRow, LiveSeeker};
use crate::train::{drive, Schedule};

pub(crate) fn train(args: crate::train::TrainArgs) -> Result<ExitCode> {
    let mut cfg = Dp3Config::load(&args.config)?;
    if let Some(s) = args.steps {
        cfg.schedule.steps = s;
    }
    if let Some(r) = &args.run_dir {
        cfg.run_dir = r.clone();
    }
    cfg.validate()
        .map_err(|m| anyhow::anyhow!("{}: {m}", args.config.display()))?;
    let mut trainer = Dp3Trainer::new(cfg.clone(), args.resume)?;
    let run = RunDir::new(&cfg.run_dir);
    run.write_config(&cfg.to_toml()?)?;
    let c = &trainer.data.cloud;
    eprintln!(
        "seeker policy train: row {} (DP3), {} dataset(s), {} windows; {} points {} of {} ({}), {} of {} training frames empty; {:.2} M params; steps {}..{}",
        cfg.row,
        cfg.datasets.len(),
        trainer.data.windows(),
        c.points,
        c.channels,
        c.cameras.join(" + "),
        c.filter_name(),
        trainer.data.empty_frames,
        trainer.data.frames,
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
        prefix: "dp3",
    };
    drive(&mut trainer, &run, &schedule)
}

crate::train::steps_for!(
    Dp3Trainer,
    seeker_policy::dp3_run::Dp3StepLog,
    |log| format!("loss {:.4}", log.loss)
);

/// What every worker needs to build its own DP3 policy.
struct Dp3Spec {
    checkpoint: PathBuf,
    /// The Seeker (checkpoint, backbone weights) of a row trained on the Seeker filter.
    seeker: Option<(PathBuf, PathBuf)>,
    task: Task,
    cloud: CloudSpec,
    actions: ActionKind,
    /// Decisions' frames, and those whose cloud was left empty (all padding), over workers.
    frames: AtomicUsize,
    empty: AtomicUsize,
}

struct Dp3Loaded {
    policy: Dp3Policy,
    scheduler: DdimScheduler,
    normalizers: seeker_data::Normalizers,
    state_keys: Vec<String>,
    workspace: Workspace,
    seeker: Option<LiveSeeker>,
    device: Device,
}

/// One observation's inputs: the normalised cloud `[P·C]` and proprioception, and the filter's
/// box in the agentview's pixels.
#[derive(Clone)]
struct Dp3Frame {
    points: Vec<f32>,
    state: Vec<f32>,
    shown: Option<[f32; 4]>,
}

struct LiveDp3 {
    spec: Arc<Dp3Spec>,
    loaded: Option<Dp3Loaded>,
    previous: Option<Dp3Frame>,
    /// The sampler's noise, reseeded from each episode's seed.
    noise: ChaCha8Rng,
}

impl LiveDp3 {
    fn new(spec: Arc<Dp3Spec>) -> Self {
        Self {
            spec,
            loaded: None,
            previous: None,
            noise: episode_noise(0),
        }
    }

    fn loaded(&mut self) -> Result<&Dp3Loaded> {
        if self.loaded.is_none() {
            let ckpt = Dp3Checkpoint::open(&self.spec.checkpoint)?;
            let c = &ckpt.meta.cloud;
            self.loaded = Some(Dp3Loaded {
                policy: ckpt.policy(&seeker_model::device::inference())?,
                scheduler: ckpt.policy_config()?.scheduler(),
                normalizers: ckpt.normalizers.clone(),
                state_keys: ckpt.meta.state_keys.clone(),
                workspace: Workspace {
                    min_m: c.workspace_min_m,
                    max_m: c.workspace_max_m,
                },
                seeker: match &self.spec.seeker {
                    Some((ckpt, weights)) => Some(LiveSeeker::load(ckpt, weights, self.spec.task)?),
                    None => None,
                },
                device: seeker_model::device::inference(),
            });
        }
        self.loaded
            .as_ref()
            .ok_or_else(|| anyhow::anyhow!("the DP3 policy did not load"))
    }

    /// The cloud of a live observation, made as `seeker pointcloud` made the training clouds.
    fn inputs(&mut self, obs: &Observation) -> Result<Dp3Frame> {
        let spec = self.spec.clone();
        let c = &spec.cloud;
        let l = self.loaded()?;
        let [dh, dw] = c.depth_px.context("the checkpoint records no depth size")?;
        let mut depths = Vec::with_capacity(c.cameras.len());
        let mut colours = Vec::with_capacity(c.cameras.len());
        let mut cameras = Vec::with_capacity(c.cameras.len());
        for cam in &c.cameras {
            let f = obs
                .cameras
                .get(cam)
                .with_context(|| format!("the observation has no {cam} image"))?;
            let raw = f
                .depth_mm
                .as_ref()
                .with_context(|| format!("the observation's {cam} has no depth"))?;
            let size = (
                f.depth_height.unwrap_or(f.height),
                f.depth_width.unwrap_or(f.width),
            );
            if size != (dh, dw) || raw.len() != dh * dw * 2 {
                bail!(
                    "{cam}: live depth of {}×{} px in {} bytes, the policy was trained on {dw}×{dh}",
                    size.1,
                    size.0,
                    raw.len()
                );
            }
            depths.push(
                raw.chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]]))
                    .collect::<Vec<u16>>(),
            );
            colours.push(if c.colour() {
                let im = Image::new(f.height, f.width, 3, f.image.clone())?;
                Some(resize_bilinear_u8(&im, dh, dw)?.data().to_vec())
            } else {
                None
            });
            cameras.push(Camera::from(f).resized(dw, dh));
        }
        let views: Vec<View<'_>> = (0..cameras.len())
            .map(|k| View {
                camera: cameras[k],
                depth: DepthFrame::Millimetres(&depths[k]),
                rgb: colours[k].as_deref(),
            })
            .collect();
        let (filter, shown) = match (&c.filter, &l.seeker) {
            (None, _) => (None, None),
            (Some(_), Some(s)) => {
                let name = c.filter_camera.as_deref().unwrap_or("agentview");
                let f = obs
                    .cameras
                    .get(name)
                    .with_context(|| format!("the observation has no {name} image"))?;
                let frame = Image::new(f.height, f.width, 3, f.image.clone())?;
                let b = s.roi(&frame, obs)?;
                let k = c
                    .cameras
                    .iter()
                    .position(|x| x == name)
                    .with_context(|| format!("the filter's camera {name} is not fused"))?;
                let filter = BoxFilter::new(cameras[k], b, f.width, f.height)?;
                (Some(filter), Some([b.x_min, b.y_min, b.x_max, b.y_max]))
            }
            (Some(_), None) => bail!("the Seeker filter's Seeker did not load"),
        };
        let fc = frame_cloud(
            &views,
            &l.workspace,
            filter.as_ref(),
            c.points,
            c.colour(),
            c.padding,
        )?;
        spec.frames.fetch_add(1, Ordering::Relaxed);
        if fc.is_empty() {
            spec.empty.fetch_add(1, Ordering::Relaxed);
        }
        let mut points = fc.sample.points;
        l.normalizers.get(POINT_CLOUD)?.normalize(&mut points);
        let mut state = Vec::new();
        for key in &l.state_keys {
            let mut v = raw_state(obs, key)?;
            l.normalizers.get(key)?.normalize(&mut v);
            state.extend(v);
        }
        Ok(Dp3Frame {
            points,
            state,
            shown,
        })
    }

    fn decide(&mut self, obs: &Observation) -> Result<PolicyOutput> {
        let current = self.inputs(obs)?;
        // DP pads the first decision's history with its own observation.
        let first = self.previous.take().unwrap_or_else(|| current.clone());
        let frames = [first, current];
        let p = self.spec.cloud.points;
        let ch = self
            .spec
            .cloud
            .channel_count()
            .map_err(anyhow::Error::msg)?;
        let kind = self.spec.actions;
        self.loaded()?;
        let Self { loaded, noise, .. } = self;
        let l = loaded.as_ref().context("the DP3 policy did not load")?;
        let s = frames[1].state.len();
        let points: Vec<f32> = frames.iter().flat_map(|f| f.points.clone()).collect();
        let state: Vec<f32> = frames.iter().flat_map(|f| f.state.clone()).collect();
        let chunk = l.policy.predict_action(
            Tensor::<1>::from_floats(points.as_slice(), &l.device).reshape([1, 2, p, ch]),
            Tensor::<1>::from_floats(state.as_slice(), &l.device).reshape([1, 2, s]),
            &l.scheduler,
            noise,
        );
        let v = tensor_vec(chunk)?;
        Ok(PolicyOutput {
            actions: env_actions(&v, l.normalizers.get(kind.key())?, kind)?,
            roi_box: frames[1].shown,
            stage: None,
        })
    }
}

impl Policy for LiveDp3 {
    fn reset(&mut self, seed: u64) {
        self.previous = None;
        self.noise = episode_noise(seed);
    }

    fn act(&mut self, obs: &Observation) -> seeker_sim::Result<PolicyOutput> {
        self.decide(obs).map_err(sim_err)
    }

    fn cameras(&self) -> Vec<String> {
        self.spec.cloud.cameras.clone()
    }

    fn history(&self) -> usize {
        2
    }

    fn absolute(&self) -> bool {
        self.spec.actions == ActionKind::Absolute
    }

    fn depth(&self) -> Option<u32> {
        self.spec.cloud.depth_px.map(|[h, _]| h as u32)
    }

    fn observe(&mut self, obs: &Observation) -> seeker_sim::Result<()> {
        // A rendered observation is one the next decision reads.
        self.previous = if obs.cameras.is_empty() {
            None
        } else {
            Some(self.inputs(obs).map_err(sim_err)?)
        };
        Ok(())
    }
}

/// The DP3 row of `args.run` ready for closed loop: the refusals (another task, a Seeker filter
/// without its Seeker, a Seeker for a row without the filter, non-square depth), then a
/// factory of live policies.
pub(crate) fn live(args: &crate::policy::EvalArgs, task: Task) -> Result<LiveRow> {
    let ckpt = Dp3Checkpoint::open(&args.run)?;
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
    if args.rvt2.is_some() {
        bail!("{}: a DP3 row takes no --rvt2", ckpt.dir.display());
    }
    let c = &meta.cloud;
    match c.depth_px {
        Some([h, w]) if h == w => {}
        other => bail!(
            "{}: the closed loop renders square depth, the row was trained on {other:?}",
            ckpt.dir.display()
        ),
    }
    let seeker = match (&c.filter, c.filter_source.as_deref(), &args.seeker) {
        (None, _, None) => None,
        (None, _, Some(p)) => bail!(
            "{}: trained on the manual crop alone, so --seeker {} would change its clouds",
            ckpt.dir.display(),
            p.display()
        ),
        (Some(_), Some("seeker") | None, Some(p)) => {
            let s = Checkpoint::open(p)?;
            let want = c.filter_camera.as_deref().unwrap_or("agentview");
            if s.meta.tokens.camera != want {
                bail!(
                    "{}: a Seeker of camera {}, the filter's camera is {want}",
                    p.display(),
                    s.meta.tokens.camera
                );
            }
            let weights = args
                .seeker_weights
                .clone()
                .unwrap_or_else(|| args.weights.clone());
            Some((s.dir.clone(), weights))
        }
        (Some(f), Some("seeker") | None, None) => bail!(
            "{}: trained on clouds filtered by the Seeker boxes of {f}; pass --seeker with that Seeker checkpoint",
            ckpt.dir.display()
        ),
        (Some(f), Some(other), _) => bail!(
            "{}: trained on clouds filtered by {other} boxes ({f}), which the closed loop cannot make",
            ckpt.dir.display()
        ),
    };
    let spec = Arc::new(Dp3Spec {
        checkpoint: ckpt.dir.clone(),
        seeker,
        task,
        cloud: c.clone(),
        actions: ckpt.config.model.actions,
        frames: AtomicUsize::new(0),
        empty: AtomicUsize::new(0),
    });
    // Load once here so that a bad checkpoint or weights file fails before any simulator starts.
    LiveDp3::new(spec.clone()).loaded()?;
    let make = {
        let spec = spec.clone();
        move || -> Box<dyn Policy> { Box::new(LiveDp3::new(spec.clone())) }
    };
    let record = {
        let spec = spec.clone();
        move || {
            serde_json::json!({
                "cloud_frames": spec.frames.load(Ordering::Relaxed),
                "empty_clouds": spec.empty.load(Ordering::Relaxed),
            })
        }
    };
    Ok(LiveRow {
        name: format!("{} (step {})", meta.row, meta.step),
        row: meta.row.clone(),
        step: meta.step,
        checkpoint: ckpt.dir.clone(),
        inference: serde_json::json!({
            "ddim": { "inference_steps": ckpt.config.model.inference_steps, "prediction": "sample" }
        }),
        make: Box::new(make),
        record: Box::new(record),
    })
}

/// A DP3 run's columns in the policy table: row, input, box FiLM, boxes, steps.
pub(crate) fn table_columns(
    run: &std::path::Path,
) -> Result<(String, String, bool, String, usize)> {
    let ckpt = Dp3Checkpoint::open(run)?;
    let c = &ckpt.meta.cloud;
    Ok((
        ckpt.meta.row.clone(),
        format!("point cloud ({} pts {})", c.points, c.channels),
        false,
        c.filter_name(),
        ckpt.meta.step,
    ))
}
