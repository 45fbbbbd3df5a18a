//! Heuristic keyframes of a demonstration, by PerAct's rule (`keypoint_discovery`, which RVT
//! and RVT-2 import) with the two changes of the Seeker authors' RVT2 baseline
//! (`discover_rvt2_heatmap_keypoints`): the look-back at frames `i−1`, `i−2` clamps at frame 0
//! where PerAct's Python indexing wraps round to the episode's end, and the initial opening of
//! the gripper can be muted.
//!
//! Per frame `i` of `T`:
//! - *stopped*: the cool-down buffer is ≤ 0, every joint velocity is within `atol` of zero,
//!   the gripper's open state is the same at `i−2 … i+1` (so `i < T − 2`), and `i ≠ T − 2`.
//!   After a stop the buffer is set to `buffer` (4), otherwise it counts down by one.
//! - *keyframe* (`i ≠ 0`): the open state changed from `i−1`, or the frame is stopped, or it
//!   is the last frame (`include_final`).
//! - If the last two keyframes are adjacent, the earlier one is dropped.
//! - `mute_initial_gripper_open`: robosuite resets the Panda's fingers half-closed, so every
//!   demo starts by opening them, which is no event of the task. The first keyframe whose only
//!   reason is the gripper turning open is dropped when no closing came before it. (The
//!   authors drop the first such keyframe wherever it is; on a demo that starts fully open
//!   that would be the release, which this rule keeps.)
//!
//! The open state comes from the finger joints: their separation `|q0 − q1|` is open above the
//! mid-point of its range over the demo (above the mean of its values when it takes at most
//! two, as a binary signal does).

use crate::error::{DataError, Result};
use crate::robomimic::Dataset;

/// The arm's joint positions (rad) and velocities (rad/s), `[T, dof]`, as robomimic names
/// them and `seeker sim collect` records them.
pub const JOINT_POS: &str = "obs/robot0_joint_pos";
pub const JOINT_VEL: &str = "obs/robot0_joint_vel";
/// The finger joints, `[T, 2]`.
pub const GRIPPER_QPOS: &str = "obs/robot0_gripper_qpos";

/// The rule's settings; the defaults are the authors' (`rvt2_default_params.yaml`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct KeyframeRule {
    /// Every joint velocity within this of zero counts as stopped (rad/s).
    pub atol: f32,
    /// Frames after a stop before another can be detected.
    pub buffer: i32,
    /// The last frame is a keyframe.
    pub include_final: bool,
    pub mute_initial_gripper_open: bool,
}

impl Default for KeyframeRule {
    fn default() -> Self {
        KeyframeRule {
            atol: 0.1,
            buffer: 4,
            include_final: true,
            mute_initial_gripper_open: true,
        }
    }
}

/// Why a frame is a keyframe.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Reasons {
    pub gripper: bool,
    pub stopped: bool,
    pub last: bool,
}

/// One keyframe.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Keyframe {
    pub t: usize,
    pub reasons: Reasons,
}

/// The gripper's open state per frame from `fingers [T, dim]` (the finger joints): with two
/// columns their separation `|q0 − q1|`, else the first column.
pub fn gripper_open(fingers: &[f32], dim: usize) -> Result<Vec<bool>> {
    if dim == 0 || !fingers.len().is_multiple_of(dim) {
        return Err(DataError::Invalid(format!(
            "gripper: {} values do not make rows of {dim}",
            fingers.len()
        )));
    }
    let signal: Vec<f32> = fingers
        .chunks_exact(dim)
        .map(|r| if dim == 2 { (r[0] - r[1]).abs() } else { r[0] })
        .collect();
    let finite: Vec<f32> = signal.iter().copied().filter(|v| v.is_finite()).collect();
    if finite.is_empty() {
        return Err(DataError::Invalid("gripper: no finite values".into()));
    }
    let mut uniq = finite.clone();
    uniq.sort_by(f32::total_cmp);
    uniq.dedup();
    let threshold = if uniq.len() <= 2 {
        uniq.iter().sum::<f32>() / uniq.len() as f32
    } else {
        let (lo, hi) = (uniq[0], uniq[uniq.len() - 1]);
        if (hi - lo).abs() <= 1e-8 + 1e-5 * hi.abs() {
            return Ok(vec![true; signal.len()]);
        }
        (lo + hi) * 0.5
    };
    Ok(signal.iter().map(|&v| v > threshold).collect())
}

/// The keyframes of one demo. `joint_vel`: `[T, dof]`; `open`: `[T]`.
pub fn discover(
    joint_vel: &[f32],
    dof: usize,
    open: &[bool],
    rule: &KeyframeRule,
) -> Result<Vec<Keyframe>> {
    let t_len = open.len();
    if dof == 0 || joint_vel.len() != t_len * dof {
        return Err(DataError::Invalid(format!(
            "joint velocities: expected [{t_len}, {dof}] values for {t_len} gripper states, found {}",
            joint_vel.len()
        )));
    }
    let mut keys: Vec<Keyframe> = Vec::new();
    let mut buffer: i32 = 0;
    let mut prev_open = open.first().copied().unwrap_or(true);
    for i in 0..t_len {
        let back1 = open[i.saturating_sub(1)];
        let back2 = open[i.saturating_sub(2)];
        let stable = i + 2 < t_len && open[i] == open[i + 1] && open[i] == back1 && back2 == back1;
        let still = joint_vel[i * dof..(i + 1) * dof]
            .iter()
            .all(|v| v.abs() <= rule.atol);
        let stopped = buffer <= 0 && still && stable && i + 2 != t_len;
        buffer = if stopped { rule.buffer } else { buffer - 1 };
        let reasons = Reasons {
            gripper: open[i] != prev_open,
            stopped,
            last: rule.include_final && i + 1 == t_len,
        };
        if i != 0 && (reasons.gripper || reasons.stopped || reasons.last) {
            keys.push(Keyframe { t: i, reasons });
        }
        prev_open = open[i];
    }
    let n = keys.len();
    if n >= 2 && keys[n - 1].t == keys[n - 2].t + 1 {
        keys.remove(n - 2);
    }
    if rule.mute_initial_gripper_open {
        let only_gripper = |r: &Reasons| r.gripper && !r.stopped && !r.last;
        let first_opening = keys
            .iter()
            .position(|k| only_gripper(&k.reasons) && open[k.t]);
        let closed_before = |j: usize| keys[..j].iter().any(|k| k.reasons.gripper && !open[k.t]);
        if let Some(j) = first_opening.filter(|&j| !closed_before(j)) {
            keys.remove(j);
        }
    }
    Ok(keys)
}

/// The keyframes of demo `demo` of `ds`, from `obs/robot0_joint_vel` and
/// `obs/robot0_gripper_qpos`. A dataset without joint velocities is refused, naming the
/// commands that record them.
pub fn demo_keyframes(ds: &Dataset, demo: usize, rule: &KeyframeRule) -> Result<Vec<Keyframe>> {
    let name = ds
        .demos()
        .get(demo)
        .map(|d| d.name.clone())
        .unwrap_or_default();
    let vel = ds.array(demo, JOINT_VEL).map_err(|_| {
        DataError::layout(
            ds.path(),
            format!("data/{name}/{JOINT_VEL}"),
            "missing: the keyframe rule needs the arm's joint velocities; `seeker sim collect` records them, and `seeker sim annotate --dataset FILE` adds them to an older collection",
        )
    })?;
    let grip = ds.array(demo, GRIPPER_QPOS)?;
    let (dof, gdim) = (vel.row_len(), grip.row_len());
    let open = gripper_open(&grip.read_all_f32()?, gdim).map_err(|e| {
        DataError::layout(
            ds.path(),
            format!("data/{name}/{GRIPPER_QPOS}"),
            e.to_string(),
        )
    })?;
    discover(&vel.read_all_f32()?, dof, &open, rule).map_err(|e| {
        DataError::layout(ds.path(), format!("data/{name}/{JOINT_VEL}"), e.to_string())
    })
}

/// The index of the next keyframe strictly after every frame (`None` after the last).
pub fn next_keyframe(keys: &[Keyframe], frames: usize) -> Vec<Option<usize>> {
    let mut out = Vec::with_capacity(frames);
    let mut k = 0;
    for t in 0..frames {
        while k < keys.len() && keys[k].t <= t {
            k += 1;
        }
        out.push(keys.get(k).map(|key| key.t));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn times(k: &[Keyframe]) -> Vec<usize> {
        k.iter().map(|k| k.t).collect()
    }

    /// A moving arm (velocity 1) except where `still` says, with the given open states.
    fn demo(open: &[bool], still: &[usize]) -> (Vec<f32>, Vec<bool>) {
        let vel = (0..open.len())
            .flat_map(|t| {
                let v = if still.contains(&t) { 0.01 } else { 1.0 };
                [v, -v]
            })
            .collect();
        (vel, open.to_vec())
    }

    #[test]
    fn gripper_changes_and_the_last_frame_are_keyframes() {
        // open 0..4, closed 5..9, open 10..14.
        let open: Vec<bool> = (0..15).map(|t| !(5..10).contains(&t)).collect();
        let (vel, open) = demo(&open, &[]);
        let k = discover(&vel, 2, &open, &KeyframeRule::default()).unwrap();
        assert_eq!(times(&k), vec![5, 10, 14]);
        assert!(k[0].reasons.gripper && !k[0].reasons.stopped);
        assert!(k[2].reasons.last);
    }

    #[test]
    fn a_stop_is_a_keyframe_and_the_buffer_holds_off_the_next_four() {
        let open = vec![true; 20];
        // Still from 6 to 13: a stop at 6; the buffer (4) counts down 3, 2, 1, 0 over 7..10,
        // so the next stop is 11.
        let (vel, open) = demo(&open, &(6..14).collect::<Vec<_>>());
        let k = discover(&vel, 2, &open, &KeyframeRule::default()).unwrap();
        assert_eq!(times(&k), vec![6, 11, 19]);
        assert!(k[0].reasons.stopped && k[1].reasons.stopped);
        // A tighter tolerance sees no stop at all.
        let strict = KeyframeRule {
            atol: 0.001,
            ..KeyframeRule::default()
        };
        assert_eq!(times(&discover(&vel, 2, &open, &strict).unwrap()), vec![19]);
    }

    #[test]
    fn no_stop_next_to_a_gripper_change_nor_at_the_end() {
        // Still everywhere; the gripper closes at 5.
        // - frame 0 is stopped (never a keyframe) and its buffer holds 1..4 off;
        // - 5 and 6 see the change in their window i−2 … i+1, so 7 is the next stop;
        // - then every fifth frame: 12, 17; 18 is the second-to-last frame.
        let open: Vec<bool> = (0..20).map(|t| t < 5).collect();
        let (vel, open) = demo(&open, &(0..20).collect::<Vec<_>>());
        let k = discover(&vel, 2, &open, &KeyframeRule::default()).unwrap();
        assert_eq!(times(&k), vec![5, 7, 12, 17, 19]);
        assert!(k[0].reasons.gripper && !k[0].reasons.stopped);
        assert!(k[1].reasons.stopped && k[4].reasons.last && !k[4].reasons.stopped);
    }

    #[test]
    fn adjacent_last_keyframes_keep_the_later_one() {
        // The gripper changes at the second-to-last frame: 18 and 19 are adjacent.
        let open: Vec<bool> = (0..20).map(|t| t < 18).collect();
        let (vel, open) = demo(&open, &[]);
        let k = discover(&vel, 2, &open, &KeyframeRule::default()).unwrap();
        assert_eq!(times(&k), vec![19]);
    }

    #[test]
    fn the_initial_opening_is_muted_but_a_later_release_is_kept() {
        // Half-closed at reset, opens at 2, closes at 8 (grasp), opens at 14 (release).
        let open: Vec<bool> = (0..20).map(|t| (2..8).contains(&t) || t >= 14).collect();
        let (vel, open) = demo(&open, &[]);
        let muted = discover(&vel, 2, &open, &KeyframeRule::default()).unwrap();
        assert_eq!(times(&muted), vec![8, 14, 19]);
        let all = KeyframeRule {
            mute_initial_gripper_open: false,
            ..KeyframeRule::default()
        };
        assert_eq!(
            times(&discover(&vel, 2, &open, &all).unwrap()),
            vec![2, 8, 14, 19]
        );
        // A demo that starts open: the first opening is the release, and it stays.
        let open: Vec<bool> = (0..20).map(|t| !(6..12).contains(&t)).collect();
        let (vel, open) = demo(&open, &[]);
        let k = discover(&vel, 2, &open, &KeyframeRule::default()).unwrap();
        assert_eq!(times(&k), vec![6, 12, 19]);
    }

    #[test]
    fn open_state_from_the_finger_separation() {
        // Robosuite's Panda: fingers at ±0.0208 at reset, ±0.04 open, ±0.02 on a cube.
        let rows = [
            [0.0208f32, -0.0208],
            [0.04, -0.04],
            [0.04, -0.04],
            [0.02, -0.02],
            [0.04, -0.04],
        ];
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        assert_eq!(
            gripper_open(&flat, 2).unwrap(),
            vec![false, true, true, false, true]
        );
        // A binary signal splits at the mean of its two values.
        assert_eq!(
            gripper_open(&[-1.0, 1.0, 1.0, -1.0], 1).unwrap(),
            vec![false, true, true, false]
        );
        assert_eq!(gripper_open(&[0.5; 3], 1).unwrap(), vec![false; 3]);
        assert!(gripper_open(&[0.1, 0.2, 0.3], 2).is_err());
        assert!(gripper_open(&[f32::NAN, f32::NAN], 2).is_err());
    }

    #[test]
    fn next_keyframe_of_every_frame() {
        let k = [
            Keyframe {
                t: 2,
                reasons: Reasons::default(),
            },
            Keyframe {
                t: 4,
                reasons: Reasons::default(),
            },
        ];
        assert_eq!(
            next_keyframe(&k, 6),
            vec![Some(2), Some(2), Some(4), Some(4), None, None]
        );
    }

    #[test]
    fn mismatched_lengths_are_refused() {
        assert!(discover(&[0.0; 5], 2, &[true; 3], &KeyframeRule::default()).is_err());
    }
}
