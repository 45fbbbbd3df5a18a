//! rerun recordings of demos and of closed-loop episodes (open with `rerun FILE.rrd`).
//!
//! `seeker viz --rerun OUT.rrd`: one demo's ROIs, on a `frame` timeline.
//!
//! Entities (`{camera}` is the ROI file's camera, e.g. `agentview`):
//! - `{camera}/image`: the stored frame (RGB);
//! - `{camera}/roi` and `{camera}/oracle`: the ROI box (yellow) and the stage-aware oracle box
//!   (cyan), in the frame's pixels;
//! - `{camera}/attention`: the fused map over its peak, as grey levels at the frame's size, and
//!   `{camera}/mask`: the top-p patch mask (class 1 = kept), both drawn over the frame;
//! - `heads/{k}/map` (the head's map on the token grid) and `heads/{k}/weight`;
//! - `keyframe` (the keyframe score) and `stage` (the collection's stage label).
//!
//! Only what the ROI file and the dataset hold is logged.
//!
//! `seeker sim eval --rerun OUT.rrd` and `seeker policy eval --rerun OUT.rrd`: every closed-loop
//! episode under `seed_<seed>/`, on a `step` timeline: `{camera}/image` for every rendered
//! camera, `agentview/roi` (the live box the policy cut its view with, when it has one),
//! `action` (the 7 numbers sent), `stage` (the policy's stage, when it reports one) and
//! `success` (0/1, at the last step).
//!
//! Both files are written under a temporary name and renamed when complete.

use std::path::Path;

use anyhow::{Context, Result};
use re_sdk_types::{archetypes, components, datatypes};

use crate::viz::{cell_at, DemoView};

/// What was logged: entity path → frames logged to it.
pub type Logged = std::collections::BTreeMap<String, usize>;

/// Writes demo `d` (frames from `camera`) to `path`.
pub fn write(d: &DemoView, camera: &str, path: &Path) -> Result<Logged> {
    let temp = seeker_data::atomic::TempPath::new(path)?;
    let logged = {
        let rec = re_sdk::RecordingStreamBuilder::new("seeker_viz")
            .save(temp.path())
            .with_context(|| format!("{}: cannot start a rerun recording", path.display()))?;
        let logged = log_demo(&rec, d, camera)?;
        rec.flush_blocking()
            .with_context(|| format!("{}: writing the recording", path.display()))?;
        logged
    };
    temp.commit()?;
    Ok(logged)
}

fn log_demo(rec: &re_sdk::RecordingStream, d: &DemoView, camera: &str) -> Result<Logged> {
    let mut logged = Logged::new();
    let mut log = |entity: String, what: &dyn re_sdk::AsComponents| -> Result<()> {
        rec.log(entity.as_str(), what)
            .with_context(|| format!("rerun: logging {entity}"))?;
        *logged.entry(entity).or_default() += 1;
        Ok(())
    };
    for (t, frame) in d.frames.iter().enumerate() {
        rec.set_time_sequence("frame", t as i64);
        let (w, h) = (frame.width(), frame.height());
        log(
            format!("{camera}/image"),
            &archetypes::Image::from_rgb24(frame.data().to_vec(), [w as u32, h as u32]),
        )?;
        let boxed = |b: &seeker_data::image::BoxPx, rgb: [u8; 3], label: &str| {
            archetypes::Boxes2D::from_mins_and_sizes(
                [(b.x_min, b.y_min)],
                [(b.x_max - b.x_min, b.y_max - b.y_min)],
            )
            .with_colors([components::Color::from_rgb(rgb[0], rgb[1], rgb[2])])
            .with_labels([label.to_string()])
        };
        log(
            format!("{camera}/roi"),
            &boxed(&d.boxes[t], [255, 230, 0], "ROI"),
        )?;
        if let Some(o) = d.oracle.as_ref().and_then(|o| o.get(t)) {
            log(
                format!("{camera}/oracle"),
                &boxed(o, [0, 230, 255], "oracle"),
            )?;
        }
        if let Some(m) = &d.maps {
            let fused = m.fused.frame(t);
            let peak = fused.iter().cloned().fold(f32::MIN_POSITIVE, f32::max);
            let mask = m.mask.as_ref().map(|k| k.frame(t));
            let mut grey = vec![0u8; w * h];
            let mut kept = vec![0u8; w * h];
            for y in 0..h {
                for x in 0..w {
                    let Some(c) = cell_at(&m.geometry, &m.views[t], x as f32 + 0.5, y as f32 + 0.5)
                    else {
                        continue;
                    };
                    let v = fused.get(c).copied().unwrap_or(0.0) / peak;
                    grey[y * w + x] = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
                    kept[y * w + x] = mask.and_then(|k| k.get(c)).copied().unwrap_or(0).min(1);
                }
            }
            log(
                format!("{camera}/attention"),
                &archetypes::Image::from_l8(grey, [w as u32, h as u32]),
            )?;
            if mask.is_some() {
                log(
                    format!("{camera}/mask"),
                    &archetypes::SegmentationImage::new(
                        kept,
                        components::ImageFormat::segmentation(
                            [w as u32, h as u32],
                            datatypes::ChannelDatatype::U8,
                        ),
                    ),
                )?;
            }
            if let Some(hd) = &d.heads {
                let (gh, gw) = m.geometry.grid;
                let np = gh * gw;
                let maps = hd.maps.frame(t);
                let weights = hd.weights.frame(t);
                for k in 0..hd.count {
                    if let Some(map) = maps.get(k * np..(k + 1) * np) {
                        let peak = map.iter().cloned().fold(f32::MIN_POSITIVE, f32::max);
                        let px: Vec<u8> = map
                            .iter()
                            .map(|v| ((v / peak).clamp(0.0, 1.0) * 255.0).round() as u8)
                            .collect();
                        log(
                            format!("heads/{k}/map"),
                            &archetypes::Image::from_l8(px, [gw as u32, gh as u32]),
                        )?;
                    }
                    if let Some(v) = weights.get(k) {
                        log(
                            format!("heads/{k}/weight"),
                            &archetypes::Scalars::single(*v as f64),
                        )?;
                    }
                }
            }
        }
        if let Some(v) = d.keyframe.as_ref().and_then(|k| k.get(t)) {
            log("keyframe".into(), &archetypes::Scalars::single(*v as f64))?;
        }
        if let Some(s) = d.stages.as_ref().and_then(|s| s.get(t)) {
            log("stage".into(), &archetypes::Scalars::single(*s as f64))?;
        }
    }
    Ok(logged)
}

/// A recording of closed-loop episodes, shared by the evaluation's workers.
pub struct RolloutRecording {
    rec: re_sdk::RecordingStream,
    temp: seeker_data::atomic::TempPath,
    path: std::path::PathBuf,
    logged: std::sync::Mutex<Logged>,
}

impl RolloutRecording {
    pub fn create(path: &Path) -> Result<Self> {
        let temp = seeker_data::atomic::TempPath::new(path)?;
        let rec = re_sdk::RecordingStreamBuilder::new("seeker_eval")
            .save(temp.path())
            .with_context(|| format!("{}: cannot start a rerun recording", path.display()))?;
        Ok(RolloutRecording {
            rec,
            temp,
            path: path.to_path_buf(),
            logged: std::sync::Mutex::new(Logged::new()),
        })
    }

    /// Logs one finished episode (time is per thread in rerun, so workers do not mix).
    pub fn episode(&self, ep: &seeker_sim::rollout::Episode) -> seeker_sim::error::Result<()> {
        self.log_episode(ep)
            .map_err(|e| seeker_sim::error::SimError::Invalid(format!("{e:#}")))
    }

    fn log_episode(&self, ep: &seeker_sim::rollout::Episode) -> Result<()> {
        let mut counts = Logged::new();
        let root = format!("seed_{}", ep.seed);
        let mut log = |entity: String, what: &dyn re_sdk::AsComponents| -> Result<()> {
            self.rec
                .log(entity.as_str(), what)
                .with_context(|| format!("rerun: logging {entity}"))?;
            *counts.entry(entity).or_default() += 1;
            Ok(())
        };
        for (t, step) in ep.steps.iter().enumerate() {
            self.rec.set_time_sequence("step", t as i64);
            for (camera, f) in &step.obs.cameras {
                if f.image.len() == f.height * f.width * 3 && !f.image.is_empty() {
                    log(
                        format!("{root}/{camera}/image"),
                        &archetypes::Image::from_rgb24(
                            f.image.clone(),
                            [f.width as u32, f.height as u32],
                        ),
                    )?;
                }
            }
            if let Some(b) = step.roi_box {
                log(
                    format!("{root}/agentview/roi"),
                    &archetypes::Boxes2D::from_mins_and_sizes(
                        [(b[0], b[1])],
                        [(b[2] - b[0], b[3] - b[1])],
                    )
                    .with_colors([components::Color::from_rgb(255, 230, 0)]),
                )?;
            }
            log(
                format!("{root}/action"),
                &archetypes::Scalars::new(step.action),
            )?;
            if let Some(stage) = step.stage {
                log(
                    format!("{root}/stage"),
                    &archetypes::Scalars::single(stage as u8 as f64),
                )?;
            }
            if t + 1 == ep.steps.len() {
                let success = if ep.success { 1.0 } else { 0.0 };
                log(
                    format!("{root}/success"),
                    &archetypes::Scalars::single(success),
                )?;
            }
        }
        let mut logged = self
            .logged
            .lock()
            .map_err(|_| anyhow::anyhow!("rerun: a worker panicked while logging"))?;
        for (k, n) in counts {
            *logged.entry(k).or_default() += n;
        }
        Ok(())
    }

    /// Flushes and renames the file into place.
    pub fn finish(self) -> Result<Logged> {
        self.rec
            .flush_blocking()
            .with_context(|| format!("{}: writing the recording", self.path.display()))?;
        drop(self.rec);
        self.temp.commit()?;
        self.logged
            .into_inner()
            .map_err(|_| anyhow::anyhow!("rerun: a worker panicked while logging"))
    }
}

/// [`seeker_sim::eval::evaluate`], recording every episode to `rerun` when given.
pub fn evaluate(
    config: &seeker_sim::eval::EvalConfig,
    server: &seeker_sim::ServerConfig,
    policy_name: &str,
    make_policy: &(dyn Fn() -> Box<dyn seeker_sim::Policy> + Sync),
    on_episode: &(dyn Fn(usize) + Sync),
    rerun: Option<&Path>,
) -> Result<seeker_sim::eval::EvalReport> {
    let recording = rerun.map(RolloutRecording::create).transpose()?;
    let mut config = config.clone();
    config.record = recording.is_some();
    let report = seeker_sim::eval::evaluate_with(
        &config,
        server,
        policy_name,
        make_policy,
        on_episode,
        &|ep| recording.as_ref().map_or(Ok(()), |r| r.episode(ep)),
    )?;
    if let (Some(r), Some(path)) = (recording, rerun) {
        let logged = r.finish()?;
        eprintln!("eval: {} ({} entities)", path.display(), logged.len());
    }
    Ok(report)
}
