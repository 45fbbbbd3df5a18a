//! How far a closed-loop episode got, by the state rule of `seeker_data::stage_rule`: whether
//! the policy ever closed on the picked object, lifted it while holding it, and held it over
//! its target. At a small training budget every row of a table may succeed 0 times in 30; these
//! fractions still tell the rows apart (a diagnostic beside success, not in the paper).

use seeker_data::stage_rule::{StageTracker, StateFrame};

use crate::error::{Result, SimError};
use crate::protocol::Observation;
use crate::task::{Stage, Task};

/// The state the stage rule reads, from a live observation.
pub fn state_frame(obs: &Observation, task: Task) -> Result<StateFrame> {
    let picked = obs.object(task.picked())?;
    let target = task.target().map(|t| obs.object(t)).transpose()?;
    let g = &obs.gripper_qpos;
    if g.len() < 2 {
        return Err(SimError::Protocol(format!(
            "gripper_qpos has {} values, expected 2",
            g.len()
        )));
    }
    Ok(StateFrame {
        eef_pos: obs.eef_pos,
        fingers: [g[0], g[1]],
        object_pos: picked.pos,
        target_pos: target.map(|t| t.pos),
    })
}

/// The stages an episode reached at least once.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct Reached {
    /// The gripper closed within reach of the object, or held it (grasp, carry or place).
    pub grasp: bool,
    /// The object was held above its rest (carry or place).
    pub lift: bool,
    /// The object was held over its target (place).
    pub place: bool,
    /// The object rose above its rest, held or not (the rule's lift latch: carry, place or
    /// release). A nut knocked or tipped up rises without a grasp.
    pub rose: bool,
}

/// What the rule saw over a sequence of observations, in order.
pub fn reached<'a>(
    task: Task,
    observations: impl IntoIterator<Item = &'a Observation>,
) -> Result<Reached> {
    let mut tracker = StageTracker::new();
    let mut r = Reached::default();
    for obs in observations {
        match tracker.update(&state_frame(obs, task)?) {
            Stage::Reach => {}
            Stage::Grasp => r.grasp = true,
            Stage::Carry => (r.grasp, r.lift, r.rose) = (true, true, true),
            Stage::Place => (r.grasp, r.lift, r.place, r.rose) = (true, true, true, true),
            Stage::Release => r.rose = true,
        }
    }
    Ok(r)
}

/// The fraction of episodes that reached each stage.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ReachedRates {
    pub grasp: f64,
    pub lift: f64,
    pub place: f64,
    pub rose: f64,
}

/// `None` for no episodes.
pub fn rates(episodes: &[Reached]) -> Option<ReachedRates> {
    if episodes.is_empty() {
        return None;
    }
    let n = episodes.len() as f64;
    let frac = |f: fn(&Reached) -> bool| episodes.iter().filter(|e| f(e)).count() as f64 / n;
    Some(ReachedRates {
        grasp: frac(|e| e.grasp),
        lift: frac(|e| e.lift),
        place: frac(|e| e.place),
        rose: frac(|e| e.rose),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::protocol::ObjectState;
    use std::collections::BTreeMap;

    const OPEN: [f64; 2] = [0.04, -0.04];
    const CLOSED: [f64; 2] = [0.01, -0.01];

    fn obs(eef: [f64; 3], fingers: [f64; 2], nut: [f64; 3]) -> Observation {
        let object = |pos| ObjectState {
            pos,
            quat: [1.0, 0.0, 0.0, 0.0],
            points: Vec::new(),
            sites: BTreeMap::new(),
        };
        let mut objects = BTreeMap::new();
        objects.insert("nut".to_string(), object(nut));
        objects.insert("peg".to_string(), object([0.2, 0.1, 0.85]));
        Observation {
            eef_pos: eef,
            eef_quat: [1.0, 0.0, 0.0, 0.0],
            gripper_qpos: fingers.to_vec(),
            joint_pos: Vec::new(),
            joint_vel: Vec::new(),
            state: Vec::new(),
            success: false,
            objects,
            cameras: BTreeMap::new(),
            reward: None,
            goal: None,
        }
    }

    const TASK: Task = Task::NutAssemblySquare;
    const REST: [f64; 3] = [0.0, 0.0, 0.83];

    /// (grasp, lift, place, rose) of an episode.
    fn flags(eps: &[Observation]) -> (bool, bool, bool, bool) {
        let r = reached(TASK, eps).unwrap();
        (r.grasp, r.lift, r.place, r.rose)
    }

    #[test]
    fn an_arm_that_never_closes_reaches_nothing() {
        let eps = [
            obs([0.3, 0.3, 1.0], OPEN, REST),
            obs([0.0, 0.0, 0.86], OPEN, REST),
        ];
        assert_eq!(reached(TASK, &eps).unwrap(), Reached::default());
    }

    #[test]
    fn closing_without_lifting_is_a_grasp_only() {
        let eps = [
            obs([0.0, 0.0, 0.86], OPEN, REST),
            obs([0.0, 0.0, 0.86], CLOSED, REST),
        ];
        assert_eq!(flags(&eps), (true, false, false, false));
    }

    #[test]
    fn a_nut_knocked_up_rises_without_a_grasp_or_a_lift() {
        let eps = [
            obs([0.0, 0.0, 0.86], OPEN, REST),
            obs([0.0, 0.0, 0.86], OPEN, [0.02, 0.0, 0.85]),
        ];
        assert_eq!(flags(&eps), (false, false, false, true));
    }

    #[test]
    fn a_nut_lifted_and_dropped_is_lifted_not_placed() {
        let up = [0.0, 0.0, 0.9];
        let eps = [
            obs([0.0, 0.0, 0.86], CLOSED, REST),
            obs([0.0, 0.0, 0.93], CLOSED, up),
            obs([0.0, 0.0, 0.93], OPEN, [0.05, 0.0, 0.85]),
        ];
        assert_eq!(flags(&eps), (true, true, false, true));
    }

    #[test]
    fn a_nut_held_over_the_peg_is_placed() {
        let over = [0.21, 0.1, 0.95];
        let eps = [
            obs([0.0, 0.0, 0.86], CLOSED, REST),
            obs([0.0, 0.0, 0.93], CLOSED, [0.0, 0.0, 0.9]),
            obs([0.21, 0.1, 0.98], CLOSED, over),
        ];
        let r = reached(TASK, &eps).unwrap();
        assert_eq!((r.grasp, r.lift, r.place, r.rose), (true, true, true, true));
        let all = rates(&[r, Reached::default()]).unwrap();
        assert_eq!(
            (all.grasp, all.lift, all.place, all.rose),
            (0.5, 0.5, 0.5, 0.5)
        );
        assert!(rates(&[]).is_none());
    }

    #[test]
    fn an_observation_without_the_object_is_refused() {
        let mut o = obs([0.0; 3], OPEN, REST);
        o.objects.remove("nut");
        let e = reached(TASK, &[o]).unwrap_err().to_string();
        assert!(e.contains("no object `nut`"), "{e}");
    }
}
