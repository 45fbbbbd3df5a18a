//! Table backgrounds (paper §"background generalisation"; the authors' `env/mjcf_texture.py`
//! and `scripts/rerender_dataset.py`): the table's texture swapped for training demos, and an
//! unseen one at every evaluation episode.
//!
//! - Two disjoint sets of textures: the training split and the evaluation split, either the
//!   `train/` and `eval/` subfolders of a texture folder (the authors' layout) or procedural
//!   textures from two different seeds (labelled `procedural-train-<i>` / `procedural-eval-<i>`).
//! - [`rerender`]: a collected dataset re-rendered from its saved states, demo `r` (in file
//!   order) on training texture `(r / every) mod n` (the authors: every 4 demos, 25 textures over
//!   100 demos); every other key is copied. Each demo records its texture in the attribute
//!   `table_texture`, the file in `env_args["seeker"]["table_textures"]`.
//! - [`shuffled_order`]: the evaluation split in a seeded permutation; episode `j` of an
//!   evaluation gets texture `order[j mod n]` (the authors' seed 0).
//!
//! The server writes the texture into the model's texture memory, fitted to robosuite's table
//! texture, and keeps it over resets (`set_table_texture`).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::Instant;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use seeker_data::image::{Image, TextureBank};
use seeker_data::{Dataset, DatasetWriter, Dtype, WriteOptions};

use crate::client::{ServerConfig, SimClient};
use crate::collect::Progress;
use crate::error::{Result, SimError};
use crate::task::Task;
use crate::workers::{run_workers, Restarting};

/// Which of the two disjoint texture sets.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    Train,
    Eval,
}

impl Split {
    fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Eval => "eval",
        }
    }

    /// Seeds of the procedural sets; different, so the two sets never share a texture.
    fn seed(self) -> u64 {
        match self {
            Split::Train => 0x7AB1_E000,
            Split::Eval => 0xE7A1_0000,
        }
    }
}

/// The authors' count of training textures (25 over 100 demos).
pub const TRAIN_TEXTURES: usize = 25;

/// Side of a procedural table texture.
const PROCEDURAL_PX: usize = 256;

/// A split's textures with their labels.
#[derive(Clone, Debug)]
pub struct TableTextures {
    bank: TextureBank,
    labels: Vec<String>,
    /// `DIR/train`, or `procedural:<count>:<seed>`.
    pub source: String,
}

impl TableTextures {
    /// The `split` subfolder of `dir` (every image in it, sorted by name), or `count`
    /// procedural textures of the split's own seed.
    pub fn load(split: Split, dir: Option<&Path>, count: usize) -> Result<Self> {
        match dir {
            Some(dir) => {
                let sub = dir.join(split.name());
                let bank = TextureBank::from_folder(&sub).map_err(|e| {
                    SimError::Invalid(format!(
                        "{}: table textures ({e}); the folder needs train/ and eval/ subfolders",
                        sub.display()
                    ))
                })?;
                let labels = (0..bank.len())
                    .map(|i| bank.label(i).unwrap_or("?").to_string())
                    .collect();
                Ok(TableTextures {
                    bank,
                    labels,
                    source: sub.display().to_string(),
                })
            }
            None => {
                if count == 0 {
                    return Err(SimError::Invalid(
                        "at least one table texture is needed".into(),
                    ));
                }
                let bank = TextureBank::procedural(count, PROCEDURAL_PX, split.seed())
                    .map_err(|e| SimError::Invalid(format!("procedural textures: {e}")))?;
                let labels = (0..count)
                    .map(|i| format!("procedural-{}-{i:02}", split.name()))
                    .collect();
                Ok(TableTextures {
                    bank,
                    labels,
                    source: format!("procedural:{count}:{}", split.seed()),
                })
            }
        }
    }

    pub fn len(&self) -> usize {
        self.bank.len()
    }

    pub fn is_empty(&self) -> bool {
        self.bank.is_empty()
    }

    pub fn label(&self, i: usize) -> &str {
        self.labels.get(i).map(String::as_str).unwrap_or("?")
    }

    pub fn image(&self, i: usize) -> Option<&Image<u8>> {
        self.bank.get(i)
    }

    /// Puts texture `i` on the table of `client`'s environment.
    pub fn apply(&self, client: &mut SimClient, i: usize) -> Result<()> {
        let img = self
            .image(i)
            .ok_or_else(|| SimError::Invalid(format!("no table texture {i} of {}", self.len())))?;
        client.set_table_texture(Some((img.data(), img.height(), img.width())))
    }
}

/// The training texture of demo `rank` (file order) when it changes every `every` demos.
pub fn texture_of_demo(rank: usize, every: usize, count: usize) -> usize {
    (rank / every.max(1)) % count.max(1)
}

/// The evaluation textures in a seeded permutation (the authors use seed 0).
pub fn shuffled_order(count: usize, seed: u64) -> Vec<usize> {
    let mut order: Vec<usize> = (0..count).collect();
    order.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    order
}

/// What [`rerender`] does.
pub struct RerenderConfig {
    pub dataset: PathBuf,
    pub out: PathBuf,
    /// Demos per texture (the authors: 4).
    pub every: usize,
    /// The table textures, or `None` to keep robosuite's table (and the stored images): a
    /// re-render that only adds depth.
    pub textures: Option<TableTextures>,
    /// Also render depth of this side for every camera (DP3's 84), over any depth stored.
    pub depth: Option<u32>,
    /// Parallel simulator processes, each rendering whole demos.
    pub workers: usize,
}

#[derive(Clone, Debug, serde::Serialize)]
pub struct RerenderReport {
    pub dataset: String,
    pub out: String,
    pub demos: usize,
    pub frames: usize,
    pub textures_used: Vec<String>,
    pub seconds: f64,
}

/// Re-renders every demo of a collected dataset from its saved states with the table texture
/// changed every `every` demos (or the original table kept, with its stored images), and with
/// `depth` added, into a new file (written atomically); every key but the re-rendered images
/// and depth is copied unchanged, and so are the filter keys. Each demo is re-rendered in the
/// model its seed builds (the `seed` attribute `sim collect` writes), as collection rendered it.
///
/// Resumable: each demo is written atomically as its own part file (`OUT.parts/demo_<r>.hdf5`)
/// as soon as it is rendered (by `workers` servers, each taking the next demo); a rerun
/// renders only the demos without one, then merges the parts into OUT in file order and
/// removes the folder. The folder's manifest names the source and the settings, and a rerun
/// with others is refused.
pub fn rerender(
    config: &RerenderConfig,
    server: &ServerConfig,
    progress: &dyn Progress,
) -> Result<RerenderReport> {
    let start = Instant::now();
    if config.every == 0 {
        return Err(SimError::Invalid(
            "--table-texture-every must be at least 1".into(),
        ));
    }
    if config.textures.is_none() && config.depth.is_none() {
        return Err(SimError::Invalid(
            "a re-render keeping the table must add depth (--depth)".into(),
        ));
    }
    if config.workers == 0 {
        return Err(SimError::Invalid("--workers must be at least 1".into()));
    }
    if config.depth == Some(0) {
        return Err(SimError::Invalid("--depth-size must be at least 1".into()));
    }
    if config.out == config.dataset {
        return Err(SimError::Invalid(format!(
            "{}: the re-rendered file must be another file",
            config.out.display()
        )));
    }
    let ds = Dataset::open(&config.dataset)?;
    let path = config.dataset.display().to_string();
    let env = ds
        .env_args()
        .cloned()
        .unwrap_or_else(|| serde_json::json!({}));
    let task = env
        .pointer("/seeker/task")
        .and_then(|v| v.as_str())
        .or(ds.env_name())
        .ok_or_else(|| SimError::Invalid(format!("{path}: env_args names no task")))
        .and_then(Task::parse)?;
    let first = ds
        .demos()
        .first()
        .ok_or_else(|| SimError::Invalid(format!("{path}: no demos")))?;
    // The cameras and sizes the file was rendered with.
    let mut view = Views {
        cameras: Vec::new(),
        image_size: 0,
        depth_size: None,
        depth_cams: Vec::new(),
    };
    for a in ds.arrays(0)? {
        let key = a.key().rsplit('/').next().unwrap_or("").to_string();
        if let (Some(cam), [_, h, w, 3]) = (key.strip_suffix("_image"), a.shape()) {
            if h != w {
                return Err(SimError::Invalid(format!("{path}: {key} is not square")));
            }
            view.cameras.push(cam.to_string());
            view.image_size = *h;
        }
        if let (Some(cam), [_, h, _, 1], Dtype::U16) =
            (key.strip_suffix("_depth"), a.shape(), a.dtype())
        {
            view.depth_size = Some(*h as u32);
            view.depth_cams.push(cam.to_string());
        }
    }
    if view.cameras.is_empty() {
        return Err(SimError::Invalid(format!(
            "{path}: data/{}: no obs/<camera>_image to re-render",
            first.name
        )));
    }
    if let Some(side) = config.depth {
        view.depth_size = Some(side);
        view.depth_cams = view.cameras.clone();
    }

    let n_tex = config.textures.as_ref().map_or(0, TableTextures::len);
    let demos = ds.demos().len();
    let mut used: Vec<String> = Vec::new();
    if let Some(textures) = &config.textures {
        for r in 0..demos {
            let label = textures
                .label(texture_of_demo(r, config.every, n_tex))
                .to_string();
            if !used.contains(&label) {
                used.push(label);
            }
        }
    }
    let mut env_out = env.clone();
    if let (Some(root), Some(textures)) = (env_out.as_object_mut(), &config.textures) {
        let seeker = root
            .entry("seeker")
            .or_insert_with(|| serde_json::json!({}));
        if let Some(seeker) = seeker.as_object_mut() {
            seeker.insert(
                "table_textures".into(),
                serde_json::json!({
                    "demos_per_texture": config.every,
                    "source": textures.source,
                    "used": used,
                }),
            );
        }
    }

    let parts = crate::collect::parts_dir(&config.out);
    std::fs::create_dir_all(&parts)
        .map_err(|e| SimError::Invalid(format!("{}: {e}", parts.display())))?;
    check_rerender_manifest(config, &ds, &parts)?;
    let missing: Vec<usize> = (0..demos)
        .filter(|&r| !demo_part(&parts, r).exists())
        .collect();
    let done = demos - missing.len();
    progress.demo_done(done, demos);
    if !missing.is_empty() {
        // Demos are handed out one at a time; each worker renders into its own part files.
        let next = AtomicUsize::new(0);
        let finished = AtomicUsize::new(done);
        let worker = |abort: &AtomicBool| -> Result<()> {
            let ds = Dataset::open(&config.dataset)?;
            // Started on its first demo; a fault ends the re-render (no retries): a rerun
            // resumes from the parts.
            let mut sim = Restarting::new(0, || {
                let mut c = SimClient::spawn(server)?;
                c.make(
                    task.name(),
                    None,
                    &view.cameras,
                    view.image_size as u32,
                    view.depth_size,
                    true,
                )?;
                Ok(c)
            });
            while !abort.load(Ordering::SeqCst) {
                let Some(&r) = missing.get(next.fetch_add(1, Ordering::SeqCst)) else {
                    break;
                };
                sim.run(|c| {
                    let label = match &config.textures {
                        Some(textures) => {
                            let tex = texture_of_demo(r, config.every, n_tex);
                            textures.apply(c, tex)?;
                            Some(textures.label(tex).to_string())
                        }
                        None => None,
                    };
                    render_part(
                        &ds,
                        r,
                        c,
                        &view,
                        config.textures.is_some(),
                        label.as_deref(),
                        &env_out,
                        &demo_part(&parts, r),
                    )
                })?;
                progress.demo_done(finished.fetch_add(1, Ordering::SeqCst) + 1, demos);
            }
            sim.close();
            Ok(())
        };
        run_workers(config.workers.clamp(1, missing.len()), "re-render", worker)?;
    }

    // The merge: every part in file order, then the source's filter keys under the new names.
    let mut w = DatasetWriter::create(&config.out, &env_out, WriteOptions::default())?;
    let mut frames = 0;
    for r in 0..demos {
        seeker_data::atomic::check_interrupt()?;
        let part = Dataset::open(demo_part(&parts, r))?;
        let mut demo = w.demo()?;
        demo.copy_from(&part, 0)?;
        if let Some(seed) = part.demo_int_attr(0, "seed") {
            demo.int_attr("seed", seed)?;
        }
        for attr in ["objects", "table_texture"] {
            if let Some(value) = part.demo_string_attr(0, attr) {
                demo.string_attr(attr, &value)?;
            }
        }
        demo.finish()?;
        frames += part.total_frames();
    }
    let names: Vec<&str> = ds.demos().iter().map(|d| d.name.as_str()).collect();
    for (key, listed) in ds.filter_keys() {
        let renamed: Vec<String> = listed
            .iter()
            .filter_map(|n| names.iter().position(|m| m == n))
            .map(|i| format!("demo_{i}"))
            .collect();
        w.filter_key(key, &renamed)?;
    }
    drop(ds);
    w.finish()?;
    let _ = std::fs::remove_dir_all(&parts);
    Ok(RerenderReport {
        dataset: path,
        out: config.out.display().to_string(),
        demos,
        frames,
        textures_used: used,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// The cameras a re-render draws: every colour camera at `image_size`, and depth at
/// `depth_size` for `depth_cams`.
struct Views {
    cameras: Vec<String>,
    image_size: usize,
    depth_size: Option<u32>,
    depth_cams: Vec<String>,
}

fn demo_part(parts: &Path, r: usize) -> PathBuf {
    parts.join(format!("demo_{r:06}.hdf5"))
}

/// What every part of one re-render shares: the source (its path, size, demos and frames)
/// and the settings. Written into a new parts folder; a folder with another is refused.
fn rerender_manifest(config: &RerenderConfig, ds: &Dataset) -> serde_json::Value {
    let source = config
        .dataset
        .canonicalize()
        .unwrap_or_else(|_| config.dataset.clone());
    serde_json::json!({
        "source": source.display().to_string(),
        "source_bytes": std::fs::metadata(&config.dataset).map(|m| m.len()).unwrap_or(0),
        "source_demos": ds.demos().len(),
        "source_frames": ds.total_frames(),
        "demos_per_texture": config.every,
        "textures": config.textures.as_ref().map(|t| t.source.clone()),
        "depth": config.depth,
    })
}

fn check_rerender_manifest(config: &RerenderConfig, ds: &Dataset, parts: &Path) -> Result<()> {
    let want = rerender_manifest(config, ds);
    let manifest_path = parts.join("manifest.json");
    if !manifest_path.exists() {
        seeker_data::atomic::write_bytes(&manifest_path, want.to_string().as_bytes())?;
        return Ok(());
    }
    let text = std::fs::read_to_string(&manifest_path).map_err(SimError::Io)?;
    let found: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
        SimError::Invalid(format!(
            "{}: not a re-render manifest ({e}); delete {} to start again",
            manifest_path.display(),
            parts.display()
        ))
    })?;
    if let Some(map) = want.as_object() {
        for (key, value) in map {
            if found.get(key) != Some(value) {
                return Err(SimError::Invalid(format!(
                    "{}: was started with {key} = {}, this run asks for {value}; delete {} or use another --out",
                    manifest_path.display(),
                    found.get(key).unwrap_or(&serde_json::Value::Null),
                    parts.display()
                )));
            }
        }
    }
    Ok(())
}

/// Re-renders demo `r` of `ds` from its states and writes it, with every other key copied,
/// as the one-demo file `part` (atomically).
#[allow(clippy::too_many_arguments)]
fn render_part(
    ds: &Dataset,
    r: usize,
    client: &mut SimClient,
    view: &Views,
    new_images: bool,
    label: Option<&str>,
    env: &serde_json::Value,
    part: &Path,
) -> Result<()> {
    let path = ds.path().display().to_string();
    let d = &ds.demos()[r];
    // The model of the demo's own seed: robosuite draws object sizes (Lift's cube) when it
    // builds the model, and the states hold only poses. Collection rendered in it too.
    let seed = ds.demo_int_attr(r, "seed");
    if let Some(seed) = seed {
        client.reset(Some(seed as u64), false)?;
    }
    let states = ds.array(r, "states")?;
    let width = states.shape().get(1).copied().unwrap_or(0);
    if states.shape() != [d.len, width] || width == 0 {
        return Err(SimError::Invalid(format!(
            "{path}: data/{}/states: expected [{}, state], found {:?}",
            d.name,
            d.len,
            states.shape()
        )));
    }
    let values: Vec<f64> = states.read_rows(0, d.len)?;
    let cameras = &view.cameras;
    let mut images: Vec<Vec<u8>> = vec![Vec::new(); cameras.len()];
    let mut depths: Vec<Vec<u16>> = vec![Vec::new(); cameras.len()];
    for state in values.chunks_exact(width) {
        seeker_data::atomic::check_interrupt()?;
        let obs = client.set_state(state, true)?;
        for (k, cam) in cameras.iter().enumerate() {
            let f = obs.cameras.get(cam).ok_or_else(|| {
                SimError::Protocol(format!("set_state rendered no camera `{cam}`"))
            })?;
            images[k].extend_from_slice(&f.image);
            if let Some(raw) = &f.depth_mm {
                depths[k].extend(
                    raw.chunks_exact(2)
                        .map(|b| u16::from_le_bytes([b[0], b[1]])),
                );
            }
        }
    }
    let mut w = DatasetWriter::create(part, env, WriteOptions::default())?;
    let mut demo = w.demo()?;
    // Without textures the stored images stay: only depth is new.
    let replaced = |key: &str| {
        (new_images && cameras.iter().any(|c| key == format!("obs/{c}_image")))
            || view
                .depth_cams
                .iter()
                .any(|c| key == format!("obs/{c}_depth"))
    };
    demo.copy_from_except(ds, r, &replaced)?;
    for (k, cam) in cameras.iter().enumerate() {
        if new_images {
            demo.write(
                &format!("obs/{cam}_image"),
                &[d.len, view.image_size, view.image_size, 3],
                &images[k],
            )?;
        }
        if let (Some(side), true) = (view.depth_size, view.depth_cams.contains(cam)) {
            let side = side as usize;
            demo.write(
                &format!("obs/{cam}_depth"),
                &[d.len, side, side, 1],
                &depths[k],
            )?;
        }
    }
    if let Some(seed) = seed {
        demo.int_attr("seed", seed)?;
    }
    if let Some(objects) = ds.demo_string_attr(r, "objects") {
        demo.string_attr("objects", &objects)?;
    }
    if let Some(label) = label {
        demo.string_attr("table_texture", label)?;
    }
    demo.finish()?;
    w.finish()?;
    Ok(())
}
