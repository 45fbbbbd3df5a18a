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
//! - `obs/<cam>_image` uint8 `[T,H,W,3]` (upright), `obs/<cam>_depth` uint16 mm `[T,H,W,1]`;
//! - `obs/robot0_eef_pos`, `obs/robot0_eef_quat` (xyzw), `obs/robot0_gripper_qpos`;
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
use seeker_data::{Dataset, DatasetWriter, WriteOptions};

use crate::camera::{union, Camera, NO_BOX};
use crate::client::{ServerConfig, SimClient};
use crate::error::{Result, SimError};
use crate::expert::Expert;
use crate::protocol::{EnvInfo, Observation};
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
    pub depth: bool,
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
            depth: false,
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

fn parts_dir(out: &Path) -> PathBuf {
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
        check_manifest(config, &parts, &found)?;
    } else {
        seeker_data::atomic::write_bytes(&manifest_path, manifest(config).to_string().as_bytes())?;
    }
    let mut have: Vec<u64> = existing.clone();
    for entry in std::fs::read_dir(&parts)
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
    let already = have.len();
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
            let (written, tries) = sim.run(|c| collect_one(c, config, seed, &parts, &env_info))?;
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

    // Existing demos stay where they are (sidecars and added keys refer to them by name);
    // the missing ones are appended from the parts, in seed order.
    let have = have
        .into_inner()
        .map_err(|_| SimError::Invalid("lock poisoned".into()))?;
    let mut new_seeds: Vec<u64> = have.into_iter().filter(|s| !existing.contains(s)).collect();
    new_seeds.sort_unstable();
    new_seeds.truncate(config.episodes.saturating_sub(existing.len()));
    let env_info = env_info.into_inner().ok().flatten();
    if !new_seeds.is_empty() {
        merge(config, &parts, &existing, &new_seeds, env_info.as_ref())?;
    }
    for seed in &new_seeds {
        let _ = std::fs::remove_file(part_path(&parts, *seed));
    }
    // The folder goes once no unmerged episode is left in it.
    let leftovers = std::fs::read_dir(&parts)
        .map(|d| {
            d.filter_map(|e| e.ok())
                .filter(|e| e.file_name() != "manifest.json")
                .count()
        })
        .unwrap_or(0);
    if leftovers == 0 {
        let _ = std::fs::remove_dir_all(&parts);
    }
    let total = existing.len() + new_seeds.len();
    let bytes = std::fs::metadata(&config.out).map(|m| m.len()).unwrap_or(0);
    let seconds = start.elapsed().as_secs_f64();
    let new = total.saturating_sub(already.min(total));
    Ok(CollectReport {
        task: config.task.name().into(),
        demos: total,
        attempts: attempts.into_inner(),
        failures: failures.into_inner(),
        retries: retries.into_inner(),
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
    serde_json::json!({
        "task": config.task.name(),
        "description": config.task.description(),
        "collector": "scripted expert",
        "image_size": config.image_size,
        "cameras": config.cameras,
        "depth": config.depth,
    })
}

/// Refuses to mix episodes collected with other settings.
fn check_manifest(config: &CollectConfig, what: &Path, found: &serde_json::Value) -> Result<()> {
    let want = manifest(config);
    for key in ["task", "image_size", "cameras", "depth"] {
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
    let t = episode.steps.len();
    let first = frames
        .first()
        .ok_or_else(|| SimError::Invalid("empty episode".into()))?;
    let objects: Vec<String> = first.objects.keys().cloned().collect();
    let mut w = DatasetWriter::create(path, &env_args(config, info), WriteOptions::default())?;
    let mut d = w.demo()?;
    let flat = |f: &dyn Fn(usize) -> Vec<f64>| -> Vec<f64> { (0..t).flat_map(f).collect() };
    let actions = flat(&|i| episode.steps[i].action.to_vec());
    d.write("actions", &[t, 7], &actions)?;
    let state_dim = first.state.len();
    d.write(
        "states",
        &[t, state_dim],
        &flat(&|i| frames[i].state.clone()),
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
        &flat(&|i| frames[i].eef_pos.to_vec()),
    )?;
    d.write(
        "obs/robot0_eef_quat",
        &[t, 4],
        &flat(&|i| frames[i].eef_quat.to_vec()),
    )?;
    let gq = first.gripper_qpos.len();
    d.write(
        "obs/robot0_gripper_qpos",
        &[t, gq],
        &flat(&|i| frames[i].gripper_qpos.clone()),
    )?;
    for name in &objects {
        let pos = flat(&|i| {
            frames[i]
                .objects
                .get(name)
                .map(|o| o.pos.to_vec())
                .unwrap_or(vec![f64::NAN; 3])
        });
        let quat = flat(&|i| {
            frames[i]
                .objects
                .get(name)
                .map(|o| o.quat.to_vec())
                .unwrap_or(vec![f64::NAN; 4])
        });
        d.write(&format!("obs/{name}_pos"), &[t, 3], &pos)?;
        d.write(&format!("obs/{name}_quat"), &[t, 4], &quat)?;
    }
    let stages: Vec<Stage> = episode
        .steps
        .iter()
        .map(|s| s.stage.unwrap_or(Stage::Reach))
        .collect();
    let picked = objects
        .iter()
        .position(|o| o == config.task.picked())
        .map_or(-1, |i| i as i64);
    let target = config
        .task
        .target()
        .and_then(|tg| objects.iter().position(|o| o == tg))
        .map_or(-1, |i| i as i64);
    d.write(
        "obs/stage",
        &[t],
        &stages.iter().map(|s| *s as i64).collect::<Vec<_>>(),
    )?;
    d.write("obs/stage_object", &[t], &vec![picked; t])?;
    d.write(
        "obs/stage_target",
        &[t],
        &stages
            .iter()
            .map(|s| if s.looks_at_object_only() { -1 } else { target })
            .collect::<Vec<_>>(),
    )?;

    for cam in &config.cameras {
        let frame_of = |i: usize| {
            frames[i]
                .cameras
                .get(cam)
                .ok_or_else(|| SimError::Protocol(format!("frame {i} has no camera `{cam}`")))
        };
        let c0 = frame_of(0)?;
        let (h, wd) = (c0.height, c0.width);
        let mut images = Vec::with_capacity(t * h * wd * 3);
        let mut depth: Vec<u16> = Vec::new();
        let mut intr = Vec::with_capacity(t * 9);
        let mut extr = Vec::with_capacity(t * 16);
        let mut boxes: Vec<Vec<f32>> = vec![Vec::with_capacity(t * 4); objects.len()];
        let mut visible: Vec<Vec<u8>> = vec![Vec::with_capacity(t); objects.len()];
        let mut oracle = Vec::with_capacity(t * 4);
        for i in 0..t {
            let f = frame_of(i)?;
            if f.image.len() != h * wd * 3 {
                return Err(SimError::Protocol(format!(
                    "camera {cam} frame {i}: {} image bytes, expected {}",
                    f.image.len(),
                    h * wd * 3
                )));
            }
            images.extend_from_slice(&f.image);
            if config.depth {
                let raw = f.depth_mm.as_ref().ok_or_else(|| {
                    SimError::Protocol(format!("camera {cam} frame {i}: no depth"))
                })?;
                if raw.len() != h * wd * 2 {
                    return Err(SimError::Protocol(format!(
                        "camera {cam} frame {i}: depth has {} bytes",
                        raw.len()
                    )));
                }
                depth.extend(
                    raw.chunks_exact(2)
                        .map(|b| u16::from_le_bytes([b[0], b[1]])),
                );
            }
            intr.extend_from_slice(&f.intrinsics);
            extr.extend_from_slice(&f.world_from_camera);
            let camera = Camera::of(f);
            let mut per_obj: Vec<BoxPx> = Vec::with_capacity(objects.len());
            for (k, name) in objects.iter().enumerate() {
                let (b, vis) = frames[i]
                    .objects
                    .get(name)
                    .map(|o| camera.box_of(&o.points))
                    .unwrap_or((NO_BOX, false));
                boxes[k].extend_from_slice(&[b.x_min, b.y_min, b.x_max, b.y_max]);
                visible[k].push(vis as u8);
                per_obj.push(b);
            }
            if cam == "agentview" {
                let o = if picked < 0 {
                    BoxPx {
                        x_min: 0.0,
                        y_min: 0.0,
                        x_max: wd as f32,
                        y_max: h as f32,
                    }
                } else {
                    let held = per_obj[picked as usize];
                    // An out-of-view target adds nothing (its empty box sits at a border).
                    let target_seen = target >= 0 && visible[target as usize][i] == 1;
                    if stages[i].looks_at_object_only() || !target_seen {
                        held
                    } else {
                        union(&held, &per_obj[target as usize])
                    }
                };
                oracle.extend_from_slice(&[o.x_min, o.y_min, o.x_max, o.y_max]);
            }
        }
        d.write(&format!("obs/{cam}_image"), &[t, h, wd, 3], &images)?;
        if config.depth {
            d.write(&format!("obs/{cam}_depth"), &[t, h, wd, 1], &depth)?;
        }
        d.write(&format!("obs/{cam}_intrinsics"), &[t, 9], &intr)?;
        d.write(&format!("obs/{cam}_world_from_camera"), &[t, 16], &extr)?;
        for (k, name) in objects.iter().enumerate() {
            d.write(&format!("obs/{cam}_bbox_{name}"), &[t, 4], &boxes[k])?;
            d.write(&format!("obs/{cam}_bbox_{name}_visible"), &[t], &visible[k])?;
        }
        if cam == "agentview" {
            d.write("obs/oracle_bbox_agentview", &[t, 4], &oracle)?;
        }
    }
    d.int_attr("seed", episode.seed as i64)?;
    d.string_attr("objects", &objects.join(","))?;
    d.finish()?;
    w.finish()?;
    Ok(())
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
