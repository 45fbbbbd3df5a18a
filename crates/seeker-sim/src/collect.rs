//! Demonstration collection: scripted-expert rollouts, re-rendered from their saved states,
//! written in the robomimic layout with the ground truth Seeker is judged against.
//!
//! Rendering is the cost, so episodes are first rolled out without pictures; only the
//! successful ones are replayed state by state with the cameras on. Each successful episode
//! is written atomically as its own part file (`OUT.parts/seed_<s>.hdf5`); a rerun finds the
//! parts already there and collects only the missing episodes. When enough exist, the parts
//! (and the demos of an existing OUT) are merged into OUT, atomically, in seed order.
//!
//! Keys per demo, besides `actions`, `states`, `rewards`, `dones`:
//! - `actions_abs [T,7]`: the absolute form of each action, the OSC controller's goal after
//!   it (world-frame position, axis-angle orientation) and the gripper command: what
//!   Diffusion Policy's converter recovers by replaying states, recorded directly;
//! - `obs/<cam>_image` uint8 `[T,H,W,3]` (upright), `obs/<cam>_depth` uint16 mm `[T,H,W,1]`;
//! - `obs/robot0_eef_pos`, `obs/robot0_eef_quat` (xyzw), `obs/robot0_gripper_qpos`,
//!   `obs/robot0_joint_pos`, `obs/robot0_joint_vel` (rad, rad/s);
//! - `obs/<object>_pos`, `obs/<object>_quat` for every task object;
//! - `obs/<cam>_intrinsics [T,9]`, `obs/<cam>_world_from_camera [T,16]` (row-major);
//! - `obs/<cam>_bbox_<object> [T,4]` float32 pixel box (x_min, y_min, x_max, y_max, clipped
//!   to the image) and `obs/<cam>_bbox_<object>_visible [T]` uint8;
//! - `obs/stage [T]` int64 ([`Stage`]: 0 reach, 1 grasp, 2 carry, 3 place, 4 release) and
//!   `obs/stage_object`, `obs/stage_target [T]` int64: indices into the demo attribute
//!   `objects` (the picked object and its target, -1 for none);
//! - `obs/oracle_bbox_agentview [T,4]`: the stage-aware oracle ROI. While reaching and
//!   grasping it is the box of the object being picked; while carrying, placing and
//!   releasing it is the union of the held object's box and its target's box (the held
//!   object's box alone for Lift, which has no target).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::Instant;

use seeker_data::image::BoxPx;
use seeker_data::stage::oracle_box;
use seeker_data::writer::DemoWriter;
use seeker_data::{Dataset, DatasetWriter, WriteOptions};

/// The arm's joint keys (robomimic's names).
pub use seeker_data::keyframe_rule::{JOINT_POS, JOINT_VEL};

use crate::camera::{Camera, NO_BOX};
use crate::client::{ServerConfig, SimClient};
use crate::error::{Result, SimError};
use crate::expert::Expert;
use crate::protocol::{CameraFrame, EnvInfo, ObjectState, Observation};
use crate::rollout::{rollout, Episode};
use crate::task::{Stage, Task};
use crate::workers::{run_workers, Restarting};

/// What to collect.
#[derive(Clone, Debug)]
pub struct CollectConfig {
    pub task: Task,
    /// Successful episodes wanted in the output.
    pub episodes: usize,
    pub out: PathBuf,
    /// Parallel simulator processes.
    pub workers: usize,
    /// Seeds tried are `seed, seed + 1, …`.
    pub seed: u64,
    pub image_size: u32,
    /// Side of the square depth image stored with every camera (`None`: no depth).
    pub depth: Option<u32>,
    pub cameras: Vec<String>,
    /// Retries of one episode after server faults before giving up.
    pub max_retries: usize,
    /// Give up after this many attempts (successful or not) in one run.
    pub max_attempts: usize,
}

impl CollectConfig {
    pub fn new(task: Task, episodes: usize, out: PathBuf) -> Self {
        CollectConfig {
            task,
            episodes,
            out,
            workers: 1,
            seed: 0,
            image_size: 240,
            depth: None,
            cameras: vec!["agentview".into(), "robot0_eye_in_hand".into()],
            max_retries: 3,
            max_attempts: 0,
        }
    }
}

/// What a collection run did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct CollectReport {
    pub task: String,
    pub demos: usize,
    pub attempts: usize,
    pub failures: usize,
    /// Episodes retried after a server crash or time-out.
    pub retries: usize,
    pub already_there: usize,
    pub seconds: f64,
    pub demos_per_hour: f64,
    pub bytes: u64,
    pub bytes_per_demo: f64,
    pub out: String,
}

/// Progress callbacks (the CLI draws a bar).
pub trait Progress: Sync {
    fn demo_done(&self, demos: usize, attempts: usize);
}

impl Progress for () {
    fn demo_done(&self, _: usize, _: usize) {}
}

/// `OUT.parts`, beside OUT: where a resumable job keeps its finished pieces.
pub(crate) fn parts_dir(out: &Path) -> PathBuf {
    let mut name = out
        .file_name()
        .map(|n| n.to_os_string())
        .unwrap_or_default();
    name.push(".parts");
    out.with_file_name(name)
}

fn part_path(dir: &Path, seed: u64) -> PathBuf {
    dir.join(format!("seed_{seed:08}.hdf5"))
}

/// Seeds already in an existing output file (their `seed` attribute).
fn seeds_in(path: &Path) -> Result<Vec<u64>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let ds = Dataset::open(path)?;
    let seeds = hdf5_seeds(&ds);
    if seeds.len() != ds.demos().len() {
        // Not ours: merging would replace someone's dataset with our episodes.
        return Err(SimError::Invalid(format!(
            "{}: exists and was not written by `seeker sim collect` (its demos have no `seed` \
             attribute); choose another --out",
            path.display()
        )));
    }
    Ok(seeds)
}

fn hdf5_seeds(ds: &Dataset) -> Vec<u64> {
    (0..ds.demos().len())
        .filter_map(|i| ds.demo_int_attr(i, "seed"))
        .map(|s| s as u64)
        .collect()
}

/// Collects `config.episodes` successful expert demonstrations into `config.out`.
pub fn collect(
    config: &CollectConfig,
    server: &ServerConfig,
    progress: &dyn Progress,
) -> Result<CollectReport> {
    if config.episodes == 0 || config.workers == 0 {
        return Err(SimError::Invalid(
            "--episodes and --workers must be at least 1".into(),
        ));
    }
    let start = Instant::now();
    let parts = parts_dir(&config.out);
    std::fs::create_dir_all(&parts)
        .map_err(|e| SimError::Invalid(format!("{}: {e}", parts.display())))?;
    let existing = seeds_in(&config.out)?;
    check_manifests(config, &parts, &existing)?;
    let have = seeds_in_parts(&parts, &existing)?;
    let already = have.len();
    let run = run_episodes(config, server, progress, &parts, have)?;
    let new_seeds = merge_new_parts(config, &parts, &existing, &run)?;
    let total = existing.len() + new_seeds.len();
    let bytes = std::fs::metadata(&config.out).map(|m| m.len()).unwrap_or(0);
    let seconds = start.elapsed().as_secs_f64();
    let new = total.saturating_sub(already.min(total));
    Ok(CollectReport {
        task: config.task.name().into(),
        demos: total,
        attempts: run.attempts,
        failures: run.failures,
        retries: run.retries,
        already_there: already,
        seconds,
        demos_per_hour: if seconds > 0.0 {
            new as f64 * 3600.0 / seconds
        } else {
            0.0
        },
        bytes,
        bytes_per_demo: bytes as f64 / total.max(1) as f64,
        out: config.out.display().to_string(),
    })
}

/// Refuses to resume an output or a parts folder collected with other settings; a new
/// parts folder gets this run's manifest.
fn check_manifests(config: &CollectConfig, parts: &Path, existing: &[u64]) -> Result<()> {
    if !existing.is_empty() {
        let ds = Dataset::open(&config.out)?;
        let found = ds
            .env_args()
            .and_then(|e| e.get("seeker"))
            .cloned()
            .unwrap_or_default();
        check_manifest(config, &config.out, &found)?;
    }
    let manifest_path = parts.join("manifest.json");
    if manifest_path.exists() {
        let text = std::fs::read_to_string(&manifest_path).map_err(SimError::Io)?;
        let found: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
        check_manifest(config, parts, &found)?;
    } else {
        seeker_data::atomic::write_bytes(&manifest_path, manifest(config).to_string().as_bytes())?;
    }
    Ok(())
}

/// The seeds already collected: those of the existing output, then those of the part files.
fn seeds_in_parts(parts: &Path, existing: &[u64]) -> Result<Vec<u64>> {
    let mut have: Vec<u64> = existing.to_vec();
    for entry in std::fs::read_dir(parts)
        .map_err(|e| SimError::Invalid(format!("{}: {e}", parts.display())))?
    {
        let name = entry
            .map_err(SimError::Io)?
            .file_name()
            .to_string_lossy()
            .to_string();
        if let Some(s) = name
            .strip_prefix("seed_")
            .and_then(|n| n.strip_suffix(".hdf5"))
            .and_then(|n| n.parse().ok())
        {
            if !have.contains(&s) {
                have.push(s);
            }
        }
    }
    Ok(have)
}

/// What the workers did.
struct EpisodesRun {
    /// Every seed collected, old and new.
    have: Vec<u64>,
    attempts: usize,
    failures: usize,
    retries: usize,
    env_info: Option<EnvInfo>,
}

/// Runs the workers until `config.episodes` seeds are collected (each success a part file).
fn run_episodes(
    config: &CollectConfig,
    server: &ServerConfig,
    progress: &dyn Progress,
    parts: &Path,
    have: Vec<u64>,
) -> Result<EpisodesRun> {
    let have = Mutex::new(have);
    let next_seed = AtomicU64::new(config.seed);
    let attempts = AtomicUsize::new(0);
    let failures = AtomicUsize::new(0);
    let retries = AtomicUsize::new(0);
    let max_attempts = if config.max_attempts == 0 {
        config.episodes * 20 + 20
    } else {
        config.max_attempts
    };
    let env_info: Mutex<Option<EnvInfo>> = Mutex::new(None);

    let enough = |have: &Mutex<Vec<u64>>| {
        have.lock()
            .map(|h| h.len() >= config.episodes)
            .unwrap_or(true)
    };
    let worker = |abort: &AtomicBool| -> Result<()> {
        let mut sim = Restarting::new(config.max_retries, || {
            let mut c = SimClient::spawn(server)?;
            let info = c.make(
                config.task.name(),
                Some(config.seed),
                &config.cameras,
                config.image_size,
                config.depth,
                true,
            )?;
            if let Ok(mut e) = env_info.lock() {
                e.get_or_insert(info);
            }
            Ok(c)
        });
        while !enough(&have) && !abort.load(Ordering::SeqCst) {
            seeker_data::atomic::check_interrupt()?;
            if attempts.load(Ordering::SeqCst) >= max_attempts {
                return Err(SimError::Invalid(format!(
                    "{} attempts gave fewer than {} successful episodes of {}",
                    max_attempts,
                    config.episodes,
                    config.task.name()
                )));
            }
            let seed = next_seed.fetch_add(1, Ordering::SeqCst);
            if have.lock().map(|h| h.contains(&seed)).unwrap_or(false) {
                continue;
            }
            attempts.fetch_add(1, Ordering::SeqCst);
            let (written, tries) = sim.run(|c| collect_one(c, config, seed, parts, &env_info))?;
            retries.fetch_add(tries, Ordering::SeqCst);
            if written {
                let n = {
                    let mut h = have
                        .lock()
                        .map_err(|_| SimError::Invalid("lock poisoned".into()))?;
                    h.push(seed);
                    h.len()
                };
                progress.demo_done(n, attempts.load(Ordering::SeqCst));
            } else {
                failures.fetch_add(1, Ordering::SeqCst);
            }
        }
        sim.close();
        Ok(())
    };
    run_workers(config.workers, "collection", worker)?;
    Ok(EpisodesRun {
        have: have
            .into_inner()
            .map_err(|_| SimError::Invalid("lock poisoned".into()))?,
        attempts: attempts.into_inner(),
        failures: failures.into_inner(),
        retries: retries.into_inner(),
        env_info: env_info.into_inner().ok().flatten(),
    })
}

/// Appends the missing episodes from the parts to OUT, in seed order, and tidies the parts
/// folder; returns the seeds added. Existing demos stay where they are (sidecars and added
/// keys refer to them by name).
fn merge_new_parts(
    config: &CollectConfig,
    parts: &Path,
    existing: &[u64],
    run: &EpisodesRun,
) -> Result<Vec<u64>> {
    let mut new_seeds: Vec<u64> = run
        .have
        .iter()
        .copied()
        .filter(|s| !existing.contains(s))
        .collect();
    new_seeds.sort_unstable();
    new_seeds.truncate(config.episodes.saturating_sub(existing.len()));
    if !new_seeds.is_empty() {
        merge(config, parts, existing, &new_seeds, run.env_info.as_ref())?;
    }
    for seed in &new_seeds {
        let _ = std::fs::remove_file(part_path(parts, *seed));
    }
    // The folder goes once no unmerged episode is left in it.
    let leftovers = std::fs::read_dir(parts)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .filter(|e| e.file_name() != "manifest.json")
                .count()
        })
        .unwrap_or(0);
    if leftovers == 0 {
        let _ = std::fs::remove_dir_all(parts);
    }
    Ok(new_seeds)
}

/// Rolls out one seed without pictures; a success is re-rendered and written as a part.
fn collect_one(
    client: &mut SimClient,
    config: &CollectConfig,
    seed: u64,
    parts: &Path,
    env_info: &Mutex<Option<EnvInfo>>,
) -> Result<bool> {
    let mut expert = Expert::new(config.task, seed);
    let episode = rollout(client, &mut expert, config.task, seed, false)?;
    if !episode.success {
        return Ok(false);
    }
    let mut frames = Vec::with_capacity(episode.steps.len());
    for step in &episode.steps {
        seeker_data::atomic::check_interrupt()?;
        frames.push(client.set_state(&step.obs.state, true)?);
    }
    let info = env_info.lock().ok().and_then(|e| e.clone());
    write_part(
        &part_path(parts, seed),
        config,
        &episode,
        &frames,
        info.as_ref(),
    )?;
    Ok(true)
}

/// What every episode of one output must share; stored in `env_args["seeker"]` and in the
/// parts folder, and checked before a run resumes.
fn manifest(config: &CollectConfig) -> serde_json::Value {
    let mut m = serde_json::json!({
        "task": config.task.name(),
        "description": config.task.description(),
        "collector": "scripted expert",
        "image_size": config.image_size,
        "cameras": config.cameras,
        "depth": config.depth.is_some(),
    });
    // Written only with depth, so the manifests of files collected before it still match.
    if let (Some(side), Some(m)) = (config.depth, m.as_object_mut()) {
        m.insert("depth_size".into(), side.into());
    }
    m
}

/// Refuses to mix episodes collected with other settings.
fn check_manifest(config: &CollectConfig, what: &Path, found: &serde_json::Value) -> Result<()> {
    let want = manifest(config);
    for key in ["task", "image_size", "cameras", "depth", "depth_size"] {
        if found.get(key) != want.get(key) {
            return Err(SimError::Invalid(format!(
                "{}: was collected with {key} = {}, this run asks for {}; use another --out",
                what.display(),
                found.get(key).unwrap_or(&serde_json::Value::Null),
                want[key]
            )));
        }
    }
    Ok(())
}

fn env_args(config: &CollectConfig, info: Option<&EnvInfo>) -> serde_json::Value {
    serde_json::json!({
        "env_name": info.map(|i| i.env_name.clone()).unwrap_or_else(|| config.task.name().into()),
        "type": 1,
        "env_kwargs": info.map(|i| i.env_kwargs.clone()).unwrap_or(serde_json::Value::Null),
        "seeker": manifest(config),
    })
}

/// Writes one episode (with its rendered frames) as a one-demo robomimic file.
fn write_part(
    path: &Path,
    config: &CollectConfig,
    episode: &Episode,
    frames: &[Observation],
    info: Option<&EnvInfo>,
) -> Result<()> {
    let first = frames
        .first()
        .ok_or_else(|| SimError::Invalid("empty episode".into()))?;
    let objects: Vec<String> = first.objects.keys().cloned().collect();
    let mut w = DatasetWriter::create(path, &env_args(config, info), WriteOptions::default())?;
    let mut d = w.demo()?;
    write_robot(&mut d, episode, frames)?;
    write_object_poses(&mut d, frames, &objects)?;
    let stages = write_stages(&mut d, config.task, episode, &objects)?;
    for cam in &config.cameras {
        let track = CameraTrack::gather(cam, config.depth.is_some(), frames, &objects, &stages)?;
        track.write(&mut d, &objects)?;
    }
    d.int_attr("seed", episode.seed as i64)?;
    d.string_attr("objects", &objects.join(","))?;
    d.finish()?;
    w.finish()?;
    Ok(())
}

/// `[T, …]` values of every frame, flattened.
fn per_frame(t: usize, f: impl Fn(usize) -> Vec<f64>) -> Vec<f64> {
    (0..t).flat_map(f).collect()
}

/// The key of the absolute actions (`[T, 7]`: position, axis-angle, gripper).
pub const ACTIONS_ABS: &str = "actions_abs";

/// `actions`, `actions_abs` (when the server reported every step's goal), `states`,
/// `rewards`, `dones` (a success at the last step) and the proprioception.
fn write_robot(d: &mut DemoWriter<'_>, episode: &Episode, frames: &[Observation]) -> Result<()> {
    let t = episode.steps.len();
    let first = frames
        .first()
        .ok_or_else(|| SimError::Invalid("empty episode".into()))?;
    d.write(
        "actions",
        &[t, 7],
        &per_frame(t, |i| episode.steps[i].action.to_vec()),
    )?;
    let goals: Option<Vec<[f64; 6]>> = episode.steps.iter().map(|s| s.goal).collect();
    if let Some(goals) = goals {
        d.write(
            ACTIONS_ABS,
            &[t, 7],
            &per_frame(t, |i| {
                let mut a = goals[i].to_vec();
                a.push(episode.steps[i].action[6]);
                a
            }),
        )?;
    }
    d.write(
        "states",
        &[t, first.state.len()],
        &per_frame(t, |i| frames[i].state.clone()),
    )?;
    let mut rewards = vec![0.0f64; t];
    let mut dones = vec![0i64; t];
    if let (Some(r), Some(dn)) = (rewards.last_mut(), dones.last_mut()) {
        *r = 1.0;
        *dn = 1;
    }
    d.write("rewards", &[t], &rewards)?;
    d.write("dones", &[t], &dones)?;
    d.write(
        "obs/robot0_eef_pos",
        &[t, 3],
        &per_frame(t, |i| frames[i].eef_pos.to_vec()),
    )?;
    d.write(
        "obs/robot0_eef_quat",
        &[t, 4],
        &per_frame(t, |i| frames[i].eef_quat.to_vec()),
    )?;
    d.write(
        "obs/robot0_gripper_qpos",
        &[t, first.gripper_qpos.len()],
        &per_frame(t, |i| frames[i].gripper_qpos.clone()),
    )?;
    write_joints(d, frames)
}

/// `obs/robot0_joint_pos` and `obs/robot0_joint_vel` `[T, dof]` (what PerAct's keyframe rule
/// reads), when the server reported them for every frame.
fn write_joints(d: &mut DemoWriter<'_>, frames: &[Observation]) -> Result<()> {
    let t = frames.len();
    for (key, get) in [
        (
            JOINT_POS,
            (|o: &Observation| &o.joint_pos) as fn(&Observation) -> &Vec<f64>,
        ),
        (JOINT_VEL, |o: &Observation| &o.joint_vel),
    ] {
        let dof = frames.first().map_or(0, |f| get(f).len());
        if dof > 0 && frames.iter().all(|f| get(f).len() == dof) {
            d.write(key, &[t, dof], &per_frame(t, |i| get(&frames[i]).clone()))?;
        }
    }
    Ok(())
}

/// What [`annotate_joints`] did.
#[derive(Clone, Debug, serde::Serialize)]
pub struct AnnotateReport {
    pub dataset: String,
    pub demos: usize,
    pub frames: usize,
    pub seconds: f64,
}

/// Adds `obs/robot0_joint_pos` and `obs/robot0_joint_vel` to a dataset collected before they
/// were recorded: every stored state is set in the simulator (no rendering) and the arm's
/// joints are read back, exactly as collection reads them. The dataset is rewritten
/// atomically; keys already there are an error unless `overwrite`.
pub fn annotate_joints(
    path: &Path,
    server: &ServerConfig,
    progress: &dyn Progress,
    overwrite: bool,
) -> Result<AnnotateReport> {
    use seeker_data::{KeyTarget, KeyWriter};
    let start = Instant::now();
    let ds = Dataset::open(path)?;
    let task = ds
        .env_args()
        .and_then(|a| a.pointer("/seeker/task"))
        .and_then(|v| v.as_str())
        .or(ds.env_name())
        .ok_or_else(|| {
            SimError::Invalid(format!(
                "{}: data.attrs[env_args] names no task (expected env_name or seeker.task)",
                path.display()
            ))
        })
        .and_then(Task::parse)?;
    if !overwrite && !ds.demos().is_empty() && ds.array(0, JOINT_VEL).is_ok() {
        return Err(SimError::Invalid(format!(
            "{}: data/{}/{JOINT_VEL} already exists (pass --overwrite to replace it)",
            path.display(),
            ds.demos()[0].name
        )));
    }
    let mut client = SimClient::spawn(server)?;
    client.make(
        task.name(),
        None,
        &["agentview".to_string()],
        84,
        None,
        false,
    )?;
    let mut joints = Vec::with_capacity(ds.demos().len());
    let mut frames = 0;
    for (i, d) in ds.demos().iter().enumerate() {
        let states = ds.array(i, "states")?;
        let shape = states.shape().to_vec();
        let values: Vec<f64> = states.read_rows(0, states.len())?;
        let width = shape.get(1).copied().unwrap_or(0);
        if shape.len() != 2 || shape[0] != d.len || width == 0 {
            return Err(SimError::Invalid(format!(
                "{}: data/{}/states: expected [{}, state], found {shape:?}",
                path.display(),
                d.name,
                d.len
            )));
        }
        let mut pos = Vec::new();
        let mut vel = Vec::new();
        let mut dof = 0;
        for state in values.chunks_exact(width) {
            seeker_data::atomic::check_interrupt()?;
            let obs = client.set_state(state, false)?;
            if obs.joint_vel.is_empty() || obs.joint_pos.len() != obs.joint_vel.len() {
                return Err(SimError::Protocol(
                    "the sim server reports no joint positions and velocities (sim/server.py predates them)".into(),
                ));
            }
            dof = obs.joint_vel.len();
            pos.extend_from_slice(&obs.joint_pos);
            vel.extend_from_slice(&obs.joint_vel);
        }
        frames += d.len;
        joints.push((dof, pos, vel));
        progress.demo_done(i + 1, i + 1);
    }
    client.close();
    let mut w = KeyWriter::new(&ds, KeyTarget::InPlace, overwrite, WriteOptions::default())?;
    for (i, (dof, pos, vel)) in joints.iter().enumerate() {
        let t = ds.demos()[i].len;
        w.write(i, JOINT_POS, &[t, *dof], pos)?;
        w.write(i, JOINT_VEL, &[t, *dof], vel)?;
    }
    drop(ds);
    w.commit()?;
    Ok(AnnotateReport {
        dataset: path.display().to_string(),
        demos: joints.len(),
        frames,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// `obs/<object>_pos` and `obs/<object>_quat` (NaN where a frame lacks the object).
fn write_object_poses(
    d: &mut DemoWriter<'_>,
    frames: &[Observation],
    objects: &[String],
) -> Result<()> {
    let t = frames.len();
    for name in objects {
        let pose = |f: fn(&ObjectState) -> Vec<f64>, n: usize| {
            per_frame(t, |i| {
                frames[i]
                    .objects
                    .get(name)
                    .map(f)
                    .unwrap_or(vec![f64::NAN; n])
            })
        };
        d.write(
            &format!("obs/{name}_pos"),
            &[t, 3],
            &pose(|o| o.pos.to_vec(), 3),
        )?;
        d.write(
            &format!("obs/{name}_quat"),
            &[t, 4],
            &pose(|o| o.quat.to_vec(), 4),
        )?;
    }
    Ok(())
}

/// The stage of every frame and the objects the oracle looks at.
struct Stages {
    per_frame: Vec<Stage>,
    /// Index into `objects` of the picked object, and of its target.
    picked: Option<usize>,
    target: Option<usize>,
}

/// `obs/stage`, `obs/stage_object` and `obs/stage_target` (the target only once carrying).
fn write_stages(
    d: &mut DemoWriter<'_>,
    task: Task,
    episode: &Episode,
    objects: &[String],
) -> Result<Stages> {
    let t = episode.steps.len();
    let per_frame: Vec<Stage> = episode
        .steps
        .iter()
        .map(|s| s.stage.unwrap_or(Stage::Reach))
        .collect();
    let picked = objects.iter().position(|o| o == task.picked());
    let target = task
        .target()
        .and_then(|tg| objects.iter().position(|o| o == tg));
    let code = |i: Option<usize>| i.map_or(-1, |i| i as i64);
    d.write(
        "obs/stage",
        &[t],
        &per_frame.iter().map(|s| *s as i64).collect::<Vec<_>>(),
    )?;
    d.write("obs/stage_object", &[t], &vec![code(picked); t])?;
    d.write(
        "obs/stage_target",
        &[t],
        &per_frame
            .iter()
            .map(|s| {
                if s.looks_at_object_only() {
                    -1
                } else {
                    code(target)
                }
            })
            .collect::<Vec<_>>(),
    )?;
    Ok(Stages {
        per_frame,
        picked,
        target,
    })
}

/// One camera's keys over an episode, gathered frame by frame.
struct CameraTrack<'a> {
    cam: &'a str,
    height: usize,
    width: usize,
    images: Vec<u8>,
    /// Only when depth was asked for, at `depth_size` (height, width).
    depth_mm: Option<Vec<u16>>,
    depth_size: (usize, usize),
    intrinsics: Vec<f64>,
    world_from_camera: Vec<f64>,
    /// Per object: `[T·4]` boxes and `[T]` visibility.
    boxes: Vec<Vec<f32>>,
    visible: Vec<Vec<u8>>,
    /// `[T·4]`, agentview only.
    oracle: Option<Vec<f32>>,
}

impl<'a> CameraTrack<'a> {
    fn gather(
        cam: &'a str,
        depth: bool,
        frames: &[Observation],
        objects: &[String],
        stages: &Stages,
    ) -> Result<Self> {
        let t = frames.len();
        let frame_of = |i: usize| {
            frames[i]
                .cameras
                .get(cam)
                .ok_or_else(|| SimError::Protocol(format!("frame {i} has no camera `{cam}`")))
        };
        let c0 = frame_of(0)?;
        let (h, wd) = (c0.height, c0.width);
        let mut track = CameraTrack {
            cam,
            height: h,
            width: wd,
            depth_size: (c0.depth_height.unwrap_or(h), c0.depth_width.unwrap_or(wd)),
            images: Vec::with_capacity(t * h * wd * 3),
            depth_mm: depth.then(Vec::new),
            intrinsics: Vec::with_capacity(t * 9),
            world_from_camera: Vec::with_capacity(t * 16),
            boxes: vec![Vec::with_capacity(t * 4); objects.len()],
            visible: vec![Vec::with_capacity(t); objects.len()],
            oracle: (cam == "agentview").then(|| Vec::with_capacity(t * 4)),
        };
        for (i, obs) in frames.iter().enumerate() {
            let f = frame_of(i)?;
            track.add_pixels(i, f)?;
            track.intrinsics.extend_from_slice(&f.intrinsics);
            track
                .world_from_camera
                .extend_from_slice(&f.world_from_camera);
            let camera = Camera::from(f);
            let per_obj: Vec<BoxPx> = objects
                .iter()
                .enumerate()
                .map(|(k, name)| {
                    let (b, vis) = obs
                        .objects
                        .get(name)
                        .map(|o| camera.box_of(&o.points))
                        .unwrap_or((NO_BOX, false));
                    track.boxes[k].extend_from_slice(&[b.x_min, b.y_min, b.x_max, b.y_max]);
                    track.visible[k].push(vis as u8);
                    b
                })
                .collect();
            if let Some(oracle) = &mut track.oracle {
                // An out-of-view target (an empty box) adds nothing; see `oracle_box`.
                let o = oracle_box(
                    stages.per_frame[i],
                    stages.picked.and_then(|k| per_obj.get(k).copied()),
                    stages.target.and_then(|k| per_obj.get(k).copied()),
                    wd,
                    h,
                );
                oracle.extend_from_slice(&[o.x_min, o.y_min, o.x_max, o.y_max]);
            }
        }
        Ok(track)
    }

    /// Frame `i`'s image (and depth), checked against the first frame's size.
    fn add_pixels(&mut self, i: usize, f: &CameraFrame) -> Result<()> {
        let (cam, h, wd) = (self.cam, self.height, self.width);
        if f.image.len() != h * wd * 3 {
            return Err(SimError::Protocol(format!(
                "camera {cam} frame {i}: {} image bytes, expected {}",
                f.image.len(),
                h * wd * 3
            )));
        }
        self.images.extend_from_slice(&f.image);
        if let Some(depth) = &mut self.depth_mm {
            let raw = f
                .depth_mm
                .as_ref()
                .ok_or_else(|| SimError::Protocol(format!("camera {cam} frame {i}: no depth")))?;
            let (dh, dw) = self.depth_size;
            let size = (f.depth_height.unwrap_or(h), f.depth_width.unwrap_or(wd));
            if size != self.depth_size || raw.len() != dh * dw * 2 {
                return Err(SimError::Protocol(format!(
                    "camera {cam} frame {i}: depth of {}×{} px in {} bytes, expected {dw}×{dh} px",
                    size.1,
                    size.0,
                    raw.len()
                )));
            }
            depth.extend(
                raw.chunks_exact(2)
                    .map(|b| u16::from_le_bytes([b[0], b[1]])),
            );
        }
        Ok(())
    }

    fn write(&self, d: &mut DemoWriter<'_>, objects: &[String]) -> Result<()> {
        let (cam, h, wd) = (self.cam, self.height, self.width);
        let t = self.intrinsics.len() / 9;
        d.write(&format!("obs/{cam}_image"), &[t, h, wd, 3], &self.images)?;
        if let Some(depth) = &self.depth_mm {
            let (dh, dw) = self.depth_size;
            d.write(&format!("obs/{cam}_depth"), &[t, dh, dw, 1], depth)?;
        }
        d.write(&format!("obs/{cam}_intrinsics"), &[t, 9], &self.intrinsics)?;
        d.write(
            &format!("obs/{cam}_world_from_camera"),
            &[t, 16],
            &self.world_from_camera,
        )?;
        for (k, name) in objects.iter().enumerate() {
            d.write(&format!("obs/{cam}_bbox_{name}"), &[t, 4], &self.boxes[k])?;
            d.write(
                &format!("obs/{cam}_bbox_{name}_visible"),
                &[t],
                &self.visible[k],
            )?;
        }
        if let Some(oracle) = &self.oracle {
            d.write("obs/oracle_bbox_agentview", &[t, 4], oracle)?;
        }
        Ok(())
    }
}

/// Writes OUT from the existing file's demos and the part files, for the given seeds.
fn merge(
    config: &CollectConfig,
    parts: &Path,
    existing: &[u64],
    new_seeds: &[u64],
    info: Option<&EnvInfo>,
) -> Result<()> {
    let old = if existing.is_empty() {
        None
    } else {
        Some(Dataset::open(&config.out)?)
    };
    let env = old
        .as_ref()
        .and_then(|d| d.env_args().cloned())
        .unwrap_or_else(|| env_args(config, info));
    let mut w = DatasetWriter::create(&config.out, &env, WriteOptions::default())?;
    // (demo index in the existing file, or None for a part; seed): existing demos in their
    // order, then the parts (each opened only while it is copied).
    let sources = (0..existing.len())
        .map(Some)
        .zip(existing.iter().copied())
        .chain(new_seeds.iter().map(|&s| (None, s)));
    for (index, seed) in sources {
        seeker_data::atomic::check_interrupt()?;
        let (src, demo) = match (index, &old) {
            (Some(i), Some(old)) => (old.clone(), i),
            _ => (Dataset::open(part_path(parts, seed))?, 0),
        };
        let mut d = w.demo()?;
        d.copy_from(&src, demo)?;
        d.int_attr("seed", seed as i64)?;
        if let Some(objects) = src.demo_string_attr(demo, "objects") {
            d.string_attr("objects", &objects)?;
        }
        d.finish()?;
    }
    // Filter keys of the existing file name demos that keep their names.
    if let Some(old) = &old {
        for (name, demos) in old.filter_keys() {
            w.filter_key(name, demos)?;
        }
    }
    w.finish()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use super::*;
    use crate::rollout::StepRecord;

    /// A square of side 0.1 m centred on (x, y) on the floor.
    fn square(x: f64, y: f64) -> ObjectState {
        ObjectState {
            pos: [x, y, 0.0],
            quat: [0.0, 0.0, 0.0, 1.0],
            points: vec![[x - 0.05, y - 0.05, 0.0], [x + 0.05, y + 0.05, 0.0]],
            sites: BTreeMap::new(),
        }
    }

    /// Frame `i`: a 1 m high camera looking down (f = 100 px, 100×80), cubeA moving right,
    /// cubeB fixed; with `depth`, 1 m everywhere.
    fn frame(i: usize, depth: bool) -> Observation {
        let mut objects = BTreeMap::new();
        objects.insert("cubeA".to_string(), square(-0.2 + 0.1 * i as f64, 0.0));
        objects.insert("cubeB".to_string(), square(0.2, 0.1));
        let mut cameras = BTreeMap::new();
        cameras.insert(
            "agentview".to_string(),
            CameraFrame {
                height: 80,
                width: 100,
                image: vec![i as u8; 80 * 100 * 3],
                depth_mm: depth.then(|| [1000u16.to_le_bytes(); 8000].concat()),
                depth_height: None,
                depth_width: None,
                intrinsics: [100.0, 0.0, 50.0, 0.0, 100.0, 40.0, 0.0, 0.0, 1.0],
                world_from_camera: [
                    1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 0.0,
                    1.0,
                ],
            },
        );
        Observation {
            eef_pos: [0.0, 0.0, 0.5 - 0.1 * i as f64],
            eef_quat: [0.0, 0.0, 0.0, 1.0],
            gripper_qpos: vec![0.04, -0.04],
            joint_pos: vec![0.1 * i as f64; 7],
            joint_vel: vec![-0.5 * i as f64; 7],
            state: vec![i as f64; 5],
            success: i == 2,
            objects,
            cameras,
            reward: None,
            goal: None,
        }
    }

    #[test]
    fn a_part_holds_every_key_and_the_stage_aware_oracle() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("part.hdf5");
        let mut config = CollectConfig::new(Task::Stack, 1, dir.path().join("out.hdf5"));
        config.cameras = vec!["agentview".into()];
        config.depth = Some(80);
        let frames: Vec<Observation> = (0..3).map(|i| frame(i, true)).collect();
        let stages = [Stage::Reach, Stage::Carry, Stage::Release];
        let episode = Episode {
            task: Task::Stack,
            seed: 7,
            steps: (0..3)
                .map(|i| StepRecord {
                    obs: frames[i].clone(),
                    action: [i as f64; 7],
                    stage: Some(stages[i]),
                    roi_box: None,
                    goal: Some([0.1 * i as f64, 0.2, 0.3, 0.0, 3.0, 0.0]),
                })
                .collect(),
            success: true,
        };
        write_part(&path, &config, &episode, &frames, None).unwrap();
        let ds = Dataset::open(&path).unwrap();
        let f = |key: &str| ds.array(0, key).unwrap().read_all_f32().unwrap();
        assert_eq!(f("actions")[7..14], [1.0; 7]);
        assert_eq!(
            f(ACTIONS_ABS)[7..14],
            [0.1, 0.2, 0.3, 0.0, 3.0, 0.0, 1.0].map(|x: f64| x as f32),
            "the goal after action 1 and its gripper command"
        );
        assert_eq!(f("rewards"), [0.0, 0.0, 1.0]);
        assert_eq!(f("dones"), [0.0, 0.0, 1.0]);
        assert_eq!(f("obs/robot0_eef_pos")[6..9], [0.0, 0.0, 0.3]);
        assert_eq!(f(JOINT_POS)[7..14], [0.1f32; 7]);
        assert_eq!(f(JOINT_VEL)[14..21], [-1.0f32; 7]);
        assert_eq!(
            f("obs/cubeA_pos")[3..6],
            [-0.1, 0.0, 0.0].map(|x: f64| x as f32)
        );
        assert_eq!(f("obs/stage"), [0.0, 2.0, 4.0]);
        assert_eq!(f("obs/stage_object"), [0.0; 3]);
        assert_eq!(f("obs/stage_target"), [-1.0, 1.0, 1.0]);
        assert_eq!(
            ds.array(0, "obs/agentview_image").unwrap().shape(),
            [3, 80, 100, 3]
        );
        assert_eq!(f("obs/agentview_depth"), vec![1000.0; 3 * 8000]);
        assert_eq!(f("obs/agentview_intrinsics").len(), 27);
        // cubeA at frame 0: x −0.25..−0.15 m → u 25..35; y −0.05..0.05 → v 35..45.
        let a = f("obs/agentview_bbox_cubeA");
        assert!(
            a[..4]
                .iter()
                .zip([25.0, 35.0, 35.0, 45.0])
                .all(|(x, y)| (x - y).abs() < 1e-4),
            "{a:?}"
        );
        let b = f("obs/agentview_bbox_cubeB");
        assert_eq!(f("obs/agentview_bbox_cubeB_visible"), [1.0; 3]);
        let o = f("obs/oracle_bbox_agentview");
        // Reaching: cubeA alone; carrying and releasing: cubeA ∪ cubeB.
        assert_eq!(o[..4], a[..4]);
        for i in 1..3 {
            let (a, b) = (&a[i * 4..i * 4 + 4], &b[i * 4..i * 4 + 4]);
            let u = [
                a[0].min(b[0]),
                a[1].min(b[1]),
                a[2].max(b[2]),
                a[3].max(b[3]),
            ];
            assert_eq!(o[i * 4..i * 4 + 4], u);
        }
        assert_eq!(
            ds.demo_string_attr(0, "objects").as_deref(),
            Some("cubeA,cubeB")
        );
        assert_eq!(ds.demo_int_attr(0, "seed"), Some(7));

        // A frame without the camera is a protocol error naming it.
        let mut broken = frames.clone();
        broken[1].cameras.clear();
        let err = write_part(&dir.path().join("b.hdf5"), &config, &episode, &broken, None)
            .unwrap_err()
            .to_string();
        assert!(err.contains("frame 1 has no camera `agentview`"), "{err}");
    }
}
