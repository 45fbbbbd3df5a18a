//! Seeker's proprioception: which low-dimensional keys of a robomimic demo it reads, and
//! how they are normalised (eef translation and gripper, optionally the eef rotation; the
//! actions beside them). Shared by training samples and extraction.

use seeker_data::{Dataset, Normalizers};

use crate::error::{Result, SeekerError};

pub const ACTIONS: &str = "actions";
pub const EEF_POS: &str = "obs/robot0_eef_pos";
pub const GRIPPER: &str = "obs/robot0_gripper_qpos";
pub const EEF_QUAT: &str = "obs/robot0_eef_quat";

/// The low-dimensional keys Seeker reads, normalised to [-1, 1] over all training datasets.
pub fn lowdim_keys(rotation: bool) -> Vec<&'static str> {
    let mut keys = vec![ACTIONS, EEF_POS, GRIPPER];
    if rotation {
        keys.push(EEF_QUAT);
    }
    keys
}

/// Seeker's proprioception of one demo, normalised: `[T, S]` (eef translation, gripper
/// [, rotation]).
pub fn proprioception(
    dataset: &Dataset,
    demo: usize,
    normalizers: &Normalizers,
    rotation: bool,
) -> Result<Vec<f32>> {
    let keys = &lowdim_keys(rotation)[1..];
    let len = dataset
        .demos()
        .get(demo)
        .map(|d| d.len)
        .ok_or_else(|| SeekerError::Invalid(format!("demo index {demo} out of range")))?;
    let mut parts = Vec::with_capacity(keys.len());
    for key in keys {
        let mut v = dataset.array(demo, key)?.read_all_f32()?;
        let norm = normalizers.get(key)?;
        if v.len() != len * norm.dim() {
            return Err(SeekerError::file(
                dataset.path(),
                format!(
                    "{key}: expected {len} x {} values, found {}",
                    norm.dim(),
                    v.len()
                ),
            ));
        }
        norm.normalize(&mut v);
        parts.push((v, norm.dim()));
    }
    let s: usize = parts.iter().map(|p| p.1).sum();
    let mut out = Vec::with_capacity(len * s);
    for t in 0..len {
        for (v, d) in &parts {
            out.extend_from_slice(&v[t * d..(t + 1) * d]);
        }
    }
    Ok(out)
}
