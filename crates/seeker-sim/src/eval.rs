//! Closed-loop evaluation: a policy against the simulator, success counted per seed group.
//!
//! Episodes `seed_base + g * max(1000, episodes) + i` for group `g` and episode `i`; the
//! success rate of each group is reported, and their mean ± (population) standard
//! deviation, as the paper reports "mean over 3 seeds". A server that crashes or hangs is restarted and the
//! episode run again; such retries are counted.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Mutex;

use crate::background::{shuffled_order, TableTextures};
use crate::client::{ServerConfig, SimClient};
use crate::error::{Result, SimError};
use crate::expert::Policy;
use crate::progress::{Reached, ReachedRates};
use crate::rollout::{rollout_rendering, Episode};
use crate::task::Task;
use crate::workers::{run_workers, Restarting};

/// What to evaluate.
#[derive(Clone, Debug)]
pub struct EvalConfig {
    pub task: Task,
    /// Episodes per seed group.
    pub episodes: usize,
    /// Seed groups (the paper: 3).
    pub seed_groups: usize,
    pub seed: u64,
    pub workers: usize,
    /// Write an animated GIF of the agentview per episode here.
    pub video_dir: Option<PathBuf>,
    /// Render every step (the policy's cameras and the agentview) so that each episode handed
    /// to [`evaluate_with`]'s `on_rollout` carries every frame (a rerun recording).
    pub record: bool,
    pub image_size: u32,
    pub max_retries: usize,
    /// `--background shuffled`: the evaluation split of the table textures, one per episode
    /// (job `j` of the run on texture `order[j mod n]`, the order a permutation of seed 0).
    pub background: Option<std::sync::Arc<TableTextures>>,
}

impl EvalConfig {
    pub fn new(task: Task, episodes: usize) -> Self {
        EvalConfig {
            task,
            episodes,
            seed_groups: 1,
            seed: 0,
            workers: 1,
            video_dir: None,
            record: false,
            image_size: 240,
            max_retries: 3,
            background: None,
        }
    }
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct EpisodeSummary {
    pub group: usize,
    pub seed: u64,
    pub success: bool,
    pub steps: usize,
    pub retries: usize,
    /// The table texture of the episode (`--background shuffled`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub table_texture: Option<String>,
    /// The stages the episode reached ([`crate::progress`]); absent when an observation
    /// lacked the task's objects.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reached: Option<Reached>,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct GroupResult {
    pub group: usize,
    pub successes: usize,
    pub episodes: usize,
    pub success_rate: f64,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct EvalReport {
    pub task: String,
    pub policy: String,
    pub groups: Vec<GroupResult>,
    /// Mean success rate over the groups, in [0, 1].
    pub mean: f64,
    /// Population standard deviation over the groups.
    pub std: f64,
    pub retries: usize,
    /// Where the evaluation's table textures came from (`--background shuffled`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub table_textures: Option<String>,
    /// The fraction of episodes that grasped, lifted and placed the object.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reached: Option<ReachedRates>,
    pub episodes: Vec<EpisodeSummary>,
}

/// Runs every episode; `make_policy` builds one policy per worker.
pub fn evaluate(
    config: &EvalConfig,
    server: &ServerConfig,
    policy_name: &str,
    make_policy: &(dyn Fn() -> Box<dyn Policy> + Sync),
    on_episode: &(dyn Fn(usize) + Sync),
) -> Result<EvalReport> {
    evaluate_with(
        config,
        server,
        policy_name,
        make_policy,
        on_episode,
        &|_| Ok(()),
    )
}

/// [`evaluate`], handing every finished episode to `on_rollout` (from the worker that ran it)
/// before it is counted.
pub fn evaluate_with(
    config: &EvalConfig,
    server: &ServerConfig,
    policy_name: &str,
    make_policy: &(dyn Fn() -> Box<dyn Policy> + Sync),
    on_episode: &(dyn Fn(usize) + Sync),
    on_rollout: &(dyn Fn(&crate::rollout::Episode) -> Result<()> + Sync),
) -> Result<EvalReport> {
    if config.episodes == 0 || config.seed_groups == 0 || config.workers == 0 {
        return Err(SimError::Invalid(
            "episodes, seed groups and workers must be at least 1".into(),
        ));
    }
    if let Some(dir) = &config.video_dir {
        std::fs::create_dir_all(dir)
            .map_err(|e| SimError::Invalid(format!("{}: {e}", dir.display())))?;
    }
    // Groups never share a seed, however many episodes each has.
    let stride = (config.episodes as u64).max(1000);
    let jobs: Vec<(usize, u64)> = (0..config.seed_groups)
        .flat_map(|g| {
            (0..config.episodes).map(move |i| (g, config.seed + g as u64 * stride + i as u64))
        })
        .collect();
    let next = AtomicUsize::new(0);
    let results = Mutex::new(Vec::new());
    let order = config
        .background
        .as_ref()
        .map(|t| shuffled_order(t.len(), 0))
        .unwrap_or_default();
    let worker = |abort: &AtomicBool| -> Result<()> {
        let mut policy = make_policy();
        // Render for the policy's cameras, and agentview for videos and recordings.
        let mut cams = policy.cameras();
        let every_step = config.video_dir.is_some() || config.record;
        let render = every_step || !cams.is_empty();
        if every_step && !cams.iter().any(|c| c == "agentview") {
            cams.push("agentview".to_string());
        }
        let absolute = policy.absolute();
        let depth = policy.depth();
        let mut sim = Restarting::new(config.max_retries, || {
            let mut c = SimClient::spawn(server)?;
            if absolute {
                c.make_absolute(
                    config.task.name(),
                    Some(config.seed),
                    &cams,
                    config.image_size,
                    depth,
                    render,
                )?;
            } else {
                c.make(
                    config.task.name(),
                    Some(config.seed),
                    &cams,
                    config.image_size,
                    depth,
                    render,
                )?;
            }
            Ok(c)
        });
        while !abort.load(Ordering::SeqCst) {
            let j = next.fetch_add(1, Ordering::SeqCst);
            let Some(&(group, seed)) = jobs.get(j) else {
                break;
            };
            let video = every_step;
            let texture = match (&config.background, order.get(j % order.len().max(1))) {
                (Some(t), Some(&i)) => Some((t, i)),
                _ => None,
            };
            let (episode, retries) = sim.run(|c| {
                if let Some((t, i)) = texture {
                    t.apply(c, i)?;
                }
                rollout_rendering(c, policy.as_mut(), config.task, seed, render, video)
            })?;
            on_rollout(&episode)?;
            if let Some(dir) = &config.video_dir {
                write_gif(
                    &dir.join(format!("{}_seed{seed}.gif", config.task.name())),
                    &episode,
                )?;
            }
            let summary = EpisodeSummary {
                group,
                seed,
                success: episode.success,
                steps: episode.steps.len(),
                retries,
                table_texture: texture.map(|(t, i)| t.label(i).to_string()),
                // A diagnostic: an observation without the task's objects leaves it out
                // rather than failing the evaluation.
                reached: crate::progress::reached(
                    config.task,
                    episode.steps.iter().map(|s| &s.obs),
                )
                .ok(),
            };
            let n = {
                let mut r = results
                    .lock()
                    .map_err(|_| SimError::Invalid("lock poisoned".into()))?;
                r.push(summary);
                r.len()
            };
            on_episode(n);
        }
        sim.close();
        Ok(())
    };
    run_workers(config.workers, "evaluation", worker)?;
    let mut episodes = results
        .into_inner()
        .map_err(|_| SimError::Invalid("lock poisoned".into()))?;
    episodes.sort_by_key(|e| (e.group, e.seed));
    let groups: Vec<GroupResult> = (0..config.seed_groups)
        .map(|g| {
            let eps: Vec<_> = episodes.iter().filter(|e| e.group == g).collect();
            let successes = eps.iter().filter(|e| e.success).count();
            GroupResult {
                group: g,
                successes,
                episodes: eps.len(),
                success_rate: successes as f64 / eps.len().max(1) as f64,
            }
        })
        .collect();
    let (mean, std) = mean_std(&groups.iter().map(|g| g.success_rate).collect::<Vec<_>>());
    Ok(EvalReport {
        task: config.task.name().into(),
        policy: policy_name.into(),
        groups,
        mean,
        std,
        retries: episodes.iter().map(|e| e.retries).sum(),
        table_textures: config.background.as_ref().map(|t| t.source.clone()),
        reached: episodes
            .iter()
            .map(|e| e.reached)
            .collect::<Option<Vec<_>>>()
            .and_then(|r| crate::progress::rates(&r)),
        episodes,
    })
}

/// Mean and population standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (0.0, 0.0);
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
    (mean, var.sqrt())
}

/// An animated GIF of the agentview at 20 Hz with the policy's ROI box, if any, drawn in
/// green. Written atomically.
fn write_gif(path: &Path, episode: &Episode) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, Frame, RgbaImage};

    let temp = seeker_data::atomic::TempPath::new(path)?;
    let file = std::fs::File::create(temp.path()).map_err(SimError::Io)?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 20);
    enc.set_repeat(Repeat::Infinite)
        .map_err(|e| SimError::Invalid(format!("{}: {e}", path.display())))?;
    for step in &episode.steps {
        let Some(cam) = step.obs.cameras.get("agentview") else {
            continue;
        };
        let (w, h) = (cam.width as u32, cam.height as u32);
        if cam.image.len() != cam.width * cam.height * 3 {
            return Err(SimError::Protocol(format!(
                "agentview frame has {} bytes, expected {} for {}x{}",
                cam.image.len(),
                cam.width * cam.height * 3,
                cam.width,
                cam.height
            )));
        }
        let mut rgba = RgbaImage::new(w, h);
        for (i, px) in rgba.pixels_mut().enumerate() {
            let s = &cam.image[i * 3..i * 3 + 3];
            *px = image::Rgba([s[0], s[1], s[2], 255]);
        }
        if let Some(b) = step.roi_box {
            draw_box(&mut rgba, b, [0, 255, 0, 255]);
        }
        let frame = Frame::from_parts(rgba, 0, 0, Delay::from_numer_denom_ms(50, 1));
        enc.encode_frame(frame)
            .map_err(|e| SimError::Invalid(format!("{}: {e}", path.display())))?;
    }
    drop(enc);
    temp.commit()?;
    Ok(())
}

/// Draws a 1-pixel rectangle outline (box in pixel coordinates, clipped).
pub fn draw_box(img: &mut image::RgbaImage, b: [f32; 4], color: [u8; 4]) {
    let (w, h) = (img.width() as i64, img.height() as i64);
    let clampx = |x: f32| (x.round() as i64).clamp(0, w - 1);
    let clampy = |y: f32| (y.round() as i64).clamp(0, h - 1);
    let (x0, y0, x1, y1) = (
        clampx(b[0]),
        clampy(b[1]),
        clampx(b[2] - 1.0),
        clampy(b[3] - 1.0),
    );
    for x in x0..=x1 {
        img.put_pixel(x as u32, y0 as u32, image::Rgba(color));
        img.put_pixel(x as u32, y1 as u32, image::Rgba(color));
    }
    for y in y0..=y1 {
        img.put_pixel(x0 as u32, y as u32, image::Rgba(color));
        img.put_pixel(x1 as u32, y as u32, image::Rgba(color));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_std_over_groups() {
        let (m, s) = mean_std(&[0.5, 0.7, 0.6]);
        assert!((m - 0.6).abs() < 1e-12);
        assert!((s - (0.02f64 / 3.0).sqrt()).abs() < 1e-12);
        assert_eq!(mean_std(&[]), (0.0, 0.0));
    }

    #[test]
    fn boxes_are_drawn_inside_the_image() {
        let mut img = image::RgbaImage::new(10, 8);
        draw_box(&mut img, [2.0, 1.0, 6.0, 5.0], [0, 255, 0, 255]);
        assert_eq!(img.get_pixel(2, 1).0, [0, 255, 0, 255]);
        assert_eq!(img.get_pixel(5, 4).0, [0, 255, 0, 255]);
        assert_eq!(img.get_pixel(3, 2).0, [0, 0, 0, 0], "outline only");
        // A box past the edges is clipped, not a panic.
        draw_box(&mut img, [-5.0, -5.0, 50.0, 50.0], [255, 0, 0, 255]);
        assert_eq!(img.get_pixel(9, 7).0, [255, 0, 0, 255]);
    }
}
