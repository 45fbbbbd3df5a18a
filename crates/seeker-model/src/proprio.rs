//! Seeker's proprioception: which low-dimensional keys of a robomimic demo it reads, and
//! how they are normalised (eef translation and gripper, optionally the eef rotation; the
//! actions beside them). Shared by training samples and extraction.
//!
//! Two forms (`model.proprio`):
//! - `paper`: the query reads eef position and both finger positions (+ the quaternion with
//!   `model.rotation`), and the head reads the same;
//! - `authors` (their `base_encoder.py`): the query reads eef position, the gripper opening
//!   `|g₀ − g₁| − 1` of the normalised fingers and the embodiment one-hot (Franka, Sawyer);
//!   the head reads eef position, the 6-D eef rotation, the fingers and the one-hot.
//!
//! And two action forms (`model.actions`): robomimic's `actions` (OSC deltas), or
//! `actions_abs` (absolute world-frame goals, as `seeker sim collect` records them) learned
//! as position, 6-D rotation and gripper, as Diffusion Policy learns absolute actions. The
//! position and gripper are min–max normalised; the 6-D rotation, already in [-1, 1], is not.

use seeker_data::rotation::{axis_angle_to_matrix, matrix_to_rotation_6d, quat_xyzw_to_matrix};
use seeker_data::{Dataset, Normalizers};
use serde::{Deserialize, Serialize};

use crate::error::{Result, SeekerError};

pub const ACTIONS: &str = "actions";
pub const ACTIONS_ABS: &str = "actions_abs";
pub const EEF_POS: &str = "obs/robot0_eef_pos";
pub const GRIPPER: &str = "obs/robot0_gripper_qpos";
pub const EEF_QUAT: &str = "obs/robot0_eef_quat";

/// The embodiments of the authors' one-hot, in their order (`task_meta.py`).
pub const EMBODIMENTS: [&str; 2] = ["Panda", "Sawyer"];

/// Which proprioception the query and the head read.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ProprioKind {
    Paper,
    Authors,
}

/// Which actions the head learns.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ActionKind {
    /// robomimic's OSC deltas (`actions`, 7).
    Delta,
    /// Absolute goals (`actions_abs`) as position, 6-D rotation, gripper (10).
    Absolute,
}

impl ActionKind {
    pub fn key(self) -> &'static str {
        match self {
            ActionKind::Delta => ACTIONS,
            ActionKind::Absolute => ACTIONS_ABS,
        }
    }
}

/// The low-dimensional keys Seeker reads, normalised to [-1, 1] over all training datasets:
/// the actions first, then the proprioception.
pub fn lowdim_keys(rotation: bool) -> Vec<&'static str> {
    keys_for(ActionKind::Delta, ProprioKind::Paper, rotation)
}

/// [`lowdim_keys`] for the given action and proprioception forms.
pub fn keys_for(actions: ActionKind, proprio: ProprioKind, rotation: bool) -> Vec<&'static str> {
    let mut keys = vec![actions.key(), EEF_POS, GRIPPER];
    if rotation || proprio == ProprioKind::Authors {
        keys.push(EEF_QUAT);
    }
    keys
}

/// Width of the query's state: eef position 3 + fingers 2 (+ quaternion 4) for `paper`;
/// eef position 3 + opening 1 + one-hot 2 (+ 6-D rotation) for `authors`.
pub fn state_dim(proprio: ProprioKind, rotation: bool) -> usize {
    match (proprio, rotation) {
        (ProprioKind::Paper, false) => 5,
        (ProprioKind::Paper, true) => 9,
        (ProprioKind::Authors, false) => 6,
        (ProprioKind::Authors, true) => 12,
    }
}

/// Width of the head's own state (0: it reads the query's): the authors' eef position 3,
/// 6-D rotation 6, fingers 2 and one-hot 2.
pub fn head_state_dim(proprio: ProprioKind) -> usize {
    match proprio {
        ProprioKind::Paper => 0,
        ProprioKind::Authors => 13,
    }
}

/// Width of the actions the head learns: 7 deltas, or 3 + 6 + 1 absolute.
pub fn action_dim(actions: ActionKind) -> usize {
    match actions {
        ActionKind::Delta => 7,
        ActionKind::Absolute => 10,
    }
}

/// The embodiment one-hot of a dataset, from the robot its `env_args` names.
pub fn embodiment(dataset: &Dataset) -> Result<[f32; 2]> {
    let robot = dataset
        .env_args()
        .and_then(|a| a.get("env_kwargs"))
        .and_then(|k| k.get("robots"))
        .and_then(|r| r.get(0).or(Some(r)))
        .and_then(|r| r.as_str())
        .ok_or_else(|| {
            SeekerError::file(
                dataset.path(),
                "data/env_args: no env_kwargs.robots; the authors' proprioception needs the robot's name",
            )
        })?;
    embodiment_one_hot(robot).ok_or_else(|| {
        SeekerError::file(
            dataset.path(),
            format!(
                "data/env_args: robot {robot:?}; the authors' embodiment one-hot knows {}",
                EMBODIMENTS.join(", ")
            ),
        )
    })
}

/// The one-hot of a robot named in [`EMBODIMENTS`] (any case).
pub fn embodiment_one_hot(robot: &str) -> Option<[f32; 2]> {
    let i = EMBODIMENTS
        .iter()
        .position(|e| e.eq_ignore_ascii_case(robot))?;
    let mut one_hot = [0.0; 2];
    one_hot[i] = 1.0;
    Some(one_hot)
}

/// One key of one demo as `[T, dim]` f32, its length checked.
fn read_rows(dataset: &Dataset, demo: usize, key: &str, dim: usize) -> Result<Vec<f32>> {
    let len = dataset
        .demos()
        .get(demo)
        .map(|d| d.len)
        .ok_or_else(|| SeekerError::Invalid(format!("demo index {demo} out of range")))?;
    let v = dataset.array(demo, key)?.read_all_f32()?;
    if v.len() != len * dim {
        return Err(SeekerError::file(
            dataset.path(),
            format!("{key}: expected {len} x {dim} values, found {}", v.len()),
        ));
    }
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(SeekerError::file(
            dataset.path(),
            format!("{key}: value {i} of demo {demo} is not finite"),
        ));
    }
    Ok(v)
}

/// The 6-D rotation of each `(x, y, z, w)` quaternion row: `[T, 4]` → `[T, 6]`.
fn quat_rows_6d(q: &[f32]) -> Vec<f32> {
    q.chunks_exact(4)
        .flat_map(|r| {
            let m = quat_xyzw_to_matrix([r[0], r[1], r[2], r[3]].map(f64::from));
            matrix_to_rotation_6d(&m).map(|v| v as f32)
        })
        .collect()
}

/// Absolute goals as a head learns them: `raw [T, 7]` (position, axis-angle, gripper) and the
/// same rows min–max normalised → `[T, 10]`: the normalised position, the 6-D rotation of the
/// axis-angle, the normalised gripper.
pub fn absolute_rows(raw: &[f32], scaled: &[f32]) -> Vec<f32> {
    raw.chunks_exact(7)
        .zip(scaled.chunks_exact(7))
        .flat_map(|(r, n)| {
            let m = axis_angle_to_matrix([r[3], r[4], r[5]].map(f64::from));
            let mut out = n[..3].to_vec();
            out.extend(matrix_to_rotation_6d(&m).map(|v| v as f32));
            out.push(n[6]);
            out
        })
        .collect()
}

/// The actions of one demo the head learns, normalised: `[T, 7]` deltas, or `[T, 10]`
/// absolute (position and gripper min–max normalised, the 6-D rotation as it is).
pub fn actions(
    dataset: &Dataset,
    demo: usize,
    normalizers: &Normalizers,
    kind: ActionKind,
) -> Result<Vec<f32>> {
    let norm = normalizers.get(kind.key())?;
    let mut raw = read_rows(dataset, demo, kind.key(), norm.dim())?;
    match kind {
        ActionKind::Delta => {
            norm.normalize(&mut raw);
            Ok(raw)
        }
        ActionKind::Absolute => {
            if norm.dim() != 7 {
                return Err(SeekerError::file(
                    dataset.path(),
                    format!("{ACTIONS_ABS}: {} values per frame, expected 7 (position, axis-angle, gripper)", norm.dim()),
                ));
            }
            let mut scaled = raw.clone();
            norm.normalize(&mut scaled);
            Ok(absolute_rows(&raw, &scaled))
        }
    }
}

/// The raw proprioception of `T` frames, as a demo stores it or a live observation gives it.
#[derive(Debug, Clone, Default)]
pub struct RawProprio {
    /// `[T, 3]` world-frame eef position.
    pub eef_pos: Vec<f32>,
    /// `[T, 4]` eef quaternion `(x, y, z, w)`; empty where unused.
    pub eef_quat: Vec<f32>,
    /// `[T, 2]` finger joint positions.
    pub fingers: Vec<f32>,
    /// The embodiment one-hot ([`EMBODIMENTS`]).
    pub one_hot: [f32; 2],
}

impl RawProprio {
    /// What [`RawProprio::states`] needs of one demo (the quaternion and the one-hot only
    /// where they are used).
    pub fn of_demo(
        dataset: &Dataset,
        demo: usize,
        proprio: ProprioKind,
        rotation: bool,
    ) -> Result<Self> {
        let authors = proprio == ProprioKind::Authors;
        let fingers = dataset
            .array(demo, GRIPPER)
            .map(|a| a.row_len())
            .unwrap_or(2);
        Ok(RawProprio {
            eef_pos: read_rows(dataset, demo, EEF_POS, 3)?,
            fingers: read_rows(dataset, demo, GRIPPER, fingers)?,
            eef_quat: if rotation || authors {
                read_rows(dataset, demo, EEF_QUAT, 4)?
            } else {
                Vec::new()
            },
            one_hot: if authors {
                embodiment(dataset)?
            } else {
                [0.0; 2]
            },
        })
    }

    /// Frames held.
    pub fn len(&self) -> usize {
        self.eef_pos.len() / 3
    }

    pub fn is_empty(&self) -> bool {
        self.eef_pos.is_empty()
    }

    /// The query's state and the head's own state (empty for `paper`), normalised:
    /// `([T, state_dim], [T, head_state_dim])`.
    pub fn states(
        &self,
        normalizers: &Normalizers,
        proprio: ProprioKind,
        rotation: bool,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let t = self.len();
        let norm = |key: &str, raw: &[f32]| -> Result<(Vec<f32>, usize)> {
            let n = normalizers.get(key)?;
            if raw.len() != t * n.dim() {
                return Err(SeekerError::Invalid(format!(
                    "{key}: {} values for {t} frames, the normaliser has {} per frame",
                    raw.len(),
                    n.dim()
                )));
            }
            let mut v = raw.to_vec();
            n.normalize(&mut v);
            Ok((v, n.dim()))
        };
        let (pos, _) = norm(EEF_POS, &self.eef_pos)?;
        let (fingers, g) = norm(GRIPPER, &self.fingers)?;
        let (mut query, mut head) = (Vec::new(), Vec::new());
        match proprio {
            ProprioKind::Paper => {
                let quat = if rotation {
                    norm(EEF_QUAT, &self.eef_quat)?.0
                } else {
                    Vec::new()
                };
                for i in 0..t {
                    query.extend_from_slice(&pos[i * 3..i * 3 + 3]);
                    query.extend_from_slice(&fingers[i * g..(i + 1) * g]);
                    if rotation {
                        query.extend_from_slice(&quat[i * 4..i * 4 + 4]);
                    }
                }
            }
            ProprioKind::Authors => {
                if g != 2 {
                    return Err(SeekerError::Invalid(format!(
                        "{GRIPPER}: {g} values per frame; the gripper opening needs 2 fingers"
                    )));
                }
                if self.eef_quat.len() != t * 4 {
                    return Err(SeekerError::Invalid(format!(
                        "{EEF_QUAT}: {} values for {t} frames, expected {}",
                        self.eef_quat.len(),
                        t * 4
                    )));
                }
                let rot = quat_rows_6d(&self.eef_quat);
                for i in 0..t {
                    let p = &pos[i * 3..i * 3 + 3];
                    let f = &fingers[i * 2..i * 2 + 2];
                    let r = &rot[i * 6..i * 6 + 6];
                    query.extend_from_slice(p);
                    query.push((f[0] - f[1]).abs() - 1.0);
                    query.extend_from_slice(&self.one_hot);
                    if rotation {
                        query.extend_from_slice(r);
                    }
                    head.extend_from_slice(p);
                    head.extend_from_slice(r);
                    head.extend_from_slice(f);
                    head.extend_from_slice(&self.one_hot);
                }
            }
        }
        Ok((query, head))
    }
}

/// The query's state and the head's own state of one demo: [`RawProprio::states`].
pub fn states(
    dataset: &Dataset,
    demo: usize,
    normalizers: &Normalizers,
    proprio: ProprioKind,
    rotation: bool,
) -> Result<(Vec<f32>, Vec<f32>)> {
    RawProprio::of_demo(dataset, demo, proprio, rotation)?
        .states(normalizers, proprio, rotation)
        .map_err(|e| SeekerError::file(dataset.path(), format!("demo {demo}: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use seeker_data::normalize::MinMaxNormalizer;

    fn normalizers() -> Normalizers {
        let mut n = Normalizers::default();
        let mm = |lo: Vec<f32>, hi: Vec<f32>| MinMaxNormalizer::from_min_max(lo, hi).unwrap();
        n.keys
            .insert(EEF_POS.into(), mm(vec![0.0; 3], vec![1.0; 3]));
        n.keys
            .insert(GRIPPER.into(), mm(vec![0.0, -0.04], vec![0.04, 0.0]));
        n.keys
            .insert(EEF_QUAT.into(), mm(vec![-1.0; 4], vec![1.0; 4]));
        n
    }

    #[test]
    fn the_authors_state_is_position_opening_and_embodiment() {
        // The authors' opening is |g₀ − g₁| − 1 of the *normalised* fingers: wide open
        // (0.04, −0.04) normalises to (1, −1) and gives 1; half open (0.02, −0.02) → (0, 0)
        // gives −1 (and closed, (−1, 1), 1 again: docs/decisions.md).
        let raw = RawProprio {
            eef_pos: vec![0.5, 0.0, 1.0, 0.5, 0.0, 1.0],
            eef_quat: vec![1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],
            fingers: vec![0.04, -0.04, 0.02, -0.02],
            one_hot: [1.0, 0.0],
        };
        let n = normalizers();
        let (q, h) = raw.states(&n, ProprioKind::Authors, false).unwrap();
        assert_eq!(q.len(), 2 * state_dim(ProprioKind::Authors, false));
        assert_eq!(h.len(), 2 * head_state_dim(ProprioKind::Authors));
        assert_eq!(&q[..6], &[0.0, -1.0, 1.0, 1.0, 1.0, 0.0]);
        assert_eq!(q[6 + 3], -1.0, "half open");
        // head: position, the 6-D rotation of 180° about x (rows (1,0,0), (0,−1,0)), fingers, one-hot
        assert_eq!(
            &h[..13],
            &[0.0, -1.0, 1.0, 1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, -1.0, 1.0, 0.0]
        );
        // the identity quaternion of frame 1: rows (1,0,0), (0,1,0)
        assert_eq!(&h[13 + 3..13 + 9], &[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]);
        let (p, none) = raw.states(&n, ProprioKind::Paper, false).unwrap();
        assert!(none.is_empty());
        assert_eq!(&p[..5], &[0.0, -1.0, 1.0, 1.0, -1.0]);
        let short = RawProprio {
            eef_quat: vec![0.0; 4],
            ..raw
        };
        assert!(short
            .states(&n, ProprioKind::Authors, false)
            .unwrap_err()
            .to_string()
            .contains(EEF_QUAT));
    }
}
