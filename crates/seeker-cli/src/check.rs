//! `seeker check FILE [--as KIND]`: reads a whole file with the reader the other verbs use,
//! every value of it, and says whether it is sound: a dataset (robomimic HDF5, or a LeRobot v3
//! folder with every video frame decoded), an ROI file, safetensors
//! weights, a PyTorch `.pth` (never unpickled by execution), an `.npz`, or an experiment TOML.
//!
//! It is what a user runs on a file of unknown origin before a long job, and the entry point
//! of the hostile-input tests (`tests/hostile_input.rs`): every file ends in `ok` or in a
//! one-line error, never a panic.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Kind {
    /// A robomimic HDF5 dataset, or a LeRobot v3 folder.
    Dataset,
    /// An ROI file (`seeker extract`, `seeker roi`).
    Rois,
    /// safetensors weights.
    Safetensors,
    /// A PyTorch checkpoint (zip or legacy), read as data.
    Pth,
    /// A NumPy `.npz` of float32 arrays.
    Npz,
    /// An experiment TOML (`seeker train`, `seeker policy train`).
    Config,
}

#[derive(Args, Debug)]
pub struct CheckArgs {
    pub file: PathBuf,
    /// What the file is [default: from its extension; an `.hdf5` with `roi/box` keys is an
    /// ROI file].
    #[arg(long = "as", value_enum)]
    pub kind: Option<Kind>,
}

pub fn run(args: CheckArgs) -> Result<ExitCode> {
    let kind = match args.kind {
        Some(k) => k,
        None => guess(&args.file)?,
    };
    let what = check(&args.file, kind)?;
    println!("{}: ok ({what})", args.file.display());
    Ok(ExitCode::SUCCESS)
}

/// The kind a file's name suggests.
fn guess(path: &Path) -> Result<Kind> {
    if path.is_dir() {
        // A folder is a LeRobot v3 dataset (the reader says so if it is not one).
        return Ok(Kind::Dataset);
    }
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    Ok(match ext.as_str() {
        "hdf5" | "h5" => {
            let name = path.to_string_lossy();
            if name.ends_with(".rois.hdf5") || has_roi_keys(path) {
                Kind::Rois
            } else {
                Kind::Dataset
            }
        }
        "safetensors" => Kind::Safetensors,
        "pth" | "pt" | "bin" => Kind::Pth,
        "npz" => Kind::Npz,
        "toml" => Kind::Config,
        _ => bail!(
            "{}: cannot tell what the file is from its name; pass --as dataset|rois|safetensors|pth|npz|config",
            path.display()
        ),
    })
}

fn has_roi_keys(path: &Path) -> bool {
    seeker_data::Dataset::open_any_lenient(path)
        .ok()
        .is_some_and(|(ds, _)| !ds.demos().is_empty() && ds.has(0, "roi/box"))
}

/// Reads all of `path` as `kind`; a summary of what was read.
pub fn check(path: &Path, kind: Kind) -> Result<String> {
    match kind {
        Kind::Dataset => dataset(path),
        Kind::Rois => rois(path),
        Kind::Safetensors => safetensors(path),
        Kind::Pth => {
            let tensors = seeker_model::pth::read_all(path)?;
            let values: usize = tensors.values().map(|(_, v)| v.len()).sum();
            Ok(format!(
                "{} floating-point tensors, {values} values",
                tensors.len()
            ))
        }
        Kind::Npz => {
            let arrays = seeker_vision::npz::read_npz(path)?;
            let values: usize = arrays.iter().map(|(_, a)| a.data.len()).sum();
            Ok(format!("{} arrays, {values} values", arrays.len()))
        }
        Kind::Config => config(path),
    }
}

fn dataset(path: &Path) -> Result<String> {
    let ds = seeker_data::Dataset::open(path)?;
    let mut values = 0usize;
    for d in 0..ds.demos().len() {
        for a in ds.arrays(d)? {
            // Frame by frame: a file may be larger than memory, its frames are not.
            for t in 0..a.len() {
                values += a
                    .read_rows_f32(t, t + 1)
                    .with_context(|| format!("{}: {}", path.display(), a.key()))?
                    .len();
            }
        }
    }
    Ok(format!(
        "dataset: {} demos, {} frames, {values} values",
        ds.demos().len(),
        ds.total_frames()
    ))
}

fn rois(path: &Path) -> Result<String> {
    let file = seeker_data::RoiFile::open(path)?;
    let mut frames = 0usize;
    for d in 0..file.demos().len() {
        frames += file.demo(d)?.boxes.len();
    }
    Ok(format!(
        "ROI file: {} demos, {frames} boxes",
        file.demos().len()
    ))
}

fn safetensors(path: &Path) -> Result<String> {
    let w = seeker_vision::weights::Weights::open(path)?;
    let keys: Vec<String> = w.keys().map(str::to_string).collect();
    let mut values = 0usize;
    for k in &keys {
        let shape = w.shape(k).map(<[usize]>::to_vec).unwrap_or_default();
        values += w.get(k, &shape)?.len();
    }
    Ok(format!("{} tensors, {values} values", keys.len()))
}

fn config(path: &Path) -> Result<String> {
    if seeker_policy::dp3_run::is_dp3_config(path) {
        seeker_policy::dp3_run::Dp3Config::load(path)?;
        return Ok("a DP3 experiment".into());
    }
    let text = std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
    let table: toml::Table = toml::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}: {}",
            path.display(),
            seeker_model::error::toml_message(&text, &e)
        )
    })?;
    // A policy experiment names its row of the table; Seeker's does not.
    if table.contains_key("row") {
        seeker_policy::config::PolicyConfig::load(path)?;
        Ok("a policy experiment".into())
    } else {
        seeker_model::config::TrainConfig::load(path)?;
        Ok("a Seeker experiment".into())
    }
}
