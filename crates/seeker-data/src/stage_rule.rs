//! The stage of a pick-and-place episode from the simulator's state alone (gripper fingers,
//! end-effector and object positions), so that the privileged Oracle ROI can run online in
//! closed loop, where no expert phase exists. Collection labels stages from the expert's
//! phase; `tests` (and `seeker roi stage-agreement`) measure how often the two agree on
//! collected demos.
//!
//! The rule, per frame, with a memory of the episode:
//! - the picked object is *lifted* once it is more than 1 cm above the lowest it has been
//!   (where it rests; objects may still be settling at the first frames); from then on the episode is past grasping (the latch is released if the
//!   object comes back to rest within 1 cm of its start and the fingers are open);
//! - before that: *grasp* while the end effector is within 7 cm of the object and the fingers
//!   are closing (opening below 7 cm), else *reach*;
//! - after that: *carry* while held (fingers below 7 cm and the object within 8 cm of the end
//!   effector), *place* while held within 3 cm (horizontally) of the target, *release* once
//!   no longer held.
//!
//! The oracle ROI depends only on whether the stage looks at the object alone (reach, grasp)
//! or at object and target (the rest), i.e. on the lift latch.

use crate::error::{DataError, Result};
use crate::robomimic::Dataset;
use crate::stage::{DemoStages, Stage};

/// Height the object must rise above its first-frame rest to count as lifted (m).
pub const LIFT_M: f64 = 0.01;
/// Finger opening (sum of the two finger joints, m) below which the gripper is closing.
pub const CLOSED_M: f64 = 0.07;
/// End effector to object centre within which the object can be held (m).
pub const NEAR_M: f64 = 0.08;
/// End effector to object centre within which a closing gripper is grasping (m).
pub const GRASP_M: f64 = 0.07;
/// Horizontal distance to the target within which a held object is being placed (m).
pub const PLACE_M: f64 = 0.03;

/// One frame of state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StateFrame {
    pub eef_pos: [f64; 3],
    /// The finger joints (`robot0_gripper_qpos`), opening = q0 − q1.
    pub fingers: [f64; 2],
    /// The picked object's centre.
    pub object_pos: [f64; 3],
    /// The target's centre, if the task has one.
    pub target_pos: Option<[f64; 3]>,
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The rule with its episode memory; one per episode.
#[derive(Clone, Debug, Default)]
pub struct StageTracker {
    rest_z: Option<f64>,
    start: Option<[f64; 3]>,
    lifted: bool,
    last: Option<Stage>,
}

impl StageTracker {
    pub fn new() -> Self {
        Self::default()
    }

    /// The stage the last [`StageTracker::update`] gave (reach before any).
    pub fn current(&self) -> Stage {
        self.last.unwrap_or(Stage::Reach)
    }

    /// The stage of the next frame of the episode.
    pub fn update(&mut self, f: &StateFrame) -> Stage {
        let s = self.rule(f);
        self.last = Some(s);
        s
    }

    fn rule(&mut self, f: &StateFrame) -> Stage {
        // Where the object rests: the lowest it has been before the lift (objects may still
        // be settling at the first frames).
        if !self.lifted {
            let z = self
                .rest_z
                .map_or(f.object_pos[2], |z| z.min(f.object_pos[2]));
            if Some(z) != self.rest_z {
                self.start = Some(f.object_pos);
            }
            self.rest_z = Some(z);
        }
        let start = *self.start.get_or_insert(f.object_pos);
        let rest_z = self.rest_z.unwrap_or(f.object_pos[2]);
        let opening = f.fingers[0] - f.fingers[1];
        let closing = opening < CLOSED_M;
        let d = dist(f.eef_pos, f.object_pos);
        if f.object_pos[2] > rest_z + LIFT_M {
            self.lifted = true;
        } else if self.lifted && !closing && dist(f.object_pos, start) < LIFT_M {
            self.lifted = false;
        }
        if !self.lifted {
            return if closing && d < GRASP_M {
                Stage::Grasp
            } else {
                Stage::Reach
            };
        }
        let held = closing && d < NEAR_M;
        if !held {
            return Stage::Release;
        }
        match f.target_pos {
            Some(t)
                if ((f.object_pos[0] - t[0]).powi(2) + (f.object_pos[1] - t[1]).powi(2)).sqrt()
                    < PLACE_M =>
            {
                Stage::Place
            }
            _ => Stage::Carry,
        }
    }
}

/// How two stage sequences agree: on the stage itself, and on what the oracle looks at.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct Agreement {
    pub frames: usize,
    /// Fraction of frames with the same stage.
    pub stage: f64,
    /// Fraction of frames with the same oracle choice (object alone, or object and target).
    pub oracle: f64,
}

/// Agreement of `rule` with `labels`, frame by frame (over the shorter of the two).
pub fn agreement(rule: &[Stage], labels: &[Stage]) -> Agreement {
    let n = rule.len().min(labels.len());
    let same = rule.iter().zip(labels).filter(|(a, b)| a == b).count();
    let oracle = rule
        .iter()
        .zip(labels)
        .filter(|(a, b)| a.looks_at_object_only() == b.looks_at_object_only())
        .count();
    let frac = |k: usize| if n == 0 { 1.0 } else { k as f64 / n as f64 };
    Agreement {
        frames: n,
        stage: frac(same),
        oracle: frac(oracle),
    }
}

/// The rule's stage of every frame of a stored demo, from `obs/robot0_eef_pos`,
/// `obs/robot0_gripper_qpos` and `obs/<object>_pos` of the picked object and its target (the
/// names `labels` gives).
pub fn demo_stages(ds: &Dataset, demo: usize, labels: &DemoStages) -> Result<Vec<Stage>> {
    let len = labels.stages.len();
    let read = |key: String, dim: usize| -> Result<Vec<f64>> {
        let v = ds.array(demo, &key)?.read_all_f32()?;
        if v.len() != len * dim {
            return Err(DataError::layout(
                ds.path(),
                format!("demo {demo}/{key}"),
                format!("expected [{len}, {dim}], found {} values", v.len()),
            ));
        }
        Ok(v.into_iter().map(f64::from).collect())
    };
    let name = |i: Option<usize>| i.and_then(|i| labels.objects.get(i).cloned());
    let picked = labels.picked.iter().find_map(|&p| name(p)).ok_or_else(|| {
        DataError::layout(
            ds.path(),
            format!("demo {demo}/obs/stage_object"),
            "no picked object",
        )
    })?;
    let target = labels.target.iter().find_map(|&t| name(t));
    let eef = read("obs/robot0_eef_pos".into(), 3)?;
    let fingers = read("obs/robot0_gripper_qpos".into(), 2)?;
    let obj = read(format!("obs/{picked}_pos"), 3)?;
    let tgt = target
        .map(|t| read(format!("obs/{t}_pos"), 3))
        .transpose()?;
    let p3 = |v: &[f64], t: usize| [v[3 * t], v[3 * t + 1], v[3 * t + 2]];
    let mut tracker = StageTracker::new();
    Ok((0..len)
        .map(|t| {
            tracker.update(&StateFrame {
                eef_pos: p3(&eef, t),
                fingers: [fingers[2 * t], fingers[2 * t + 1]],
                object_pos: p3(&obj, t),
                target_pos: tgt.as_ref().map(|v| p3(v, t)),
            })
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(eef: [f64; 3], open: f64, obj: [f64; 3]) -> StateFrame {
        StateFrame {
            eef_pos: eef,
            fingers: [open / 2.0, -open / 2.0],
            object_pos: obj,
            target_pos: Some([0.1, 0.0, 0.82]),
        }
    }

    #[test]
    fn a_scripted_pick_and_place_goes_through_every_stage() {
        let mut t = StageTracker::new();
        let obj = [0.0, 0.0, 0.82];
        let seq = [
            (frame([0.0, 0.0, 1.0], 0.08, obj), Stage::Reach),
            (frame([0.0, 0.0, 0.83], 0.078, obj), Stage::Reach),
            (frame([0.0, 0.0, 0.83], 0.04, obj), Stage::Grasp),
            (
                frame([0.0, 0.0, 0.86], 0.035, [0.0, 0.0, 0.85]),
                Stage::Carry,
            ),
            (
                frame([0.05, 0.0, 0.9], 0.035, [0.05, 0.0, 0.89]),
                Stage::Carry,
            ),
            (
                frame([0.1, 0.0, 0.88], 0.035, [0.1, 0.0, 0.87]),
                Stage::Place,
            ),
            (
                frame([0.1, 0.0, 0.9], 0.08, [0.1, 0.0, 0.87]),
                Stage::Release,
            ),
        ];
        let got: Vec<Stage> = seq.iter().map(|(f, _)| t.update(f)).collect();
        let want: Vec<Stage> = seq.iter().map(|(_, s)| *s).collect();
        assert_eq!(got, want);
        let a = agreement(&got, &want);
        assert_eq!((a.frames, a.stage, a.oracle), (7, 1.0, 1.0));
    }

    #[test]
    fn a_dropped_object_back_at_its_start_is_reached_for_again() {
        let mut t = StageTracker::new();
        let obj = [0.0, 0.0, 0.82];
        t.update(&frame([0.0, 0.0, 0.83], 0.04, obj));
        assert_eq!(
            t.update(&frame([0.0, 0.0, 0.86], 0.04, [0.0, 0.0, 0.85])),
            Stage::Carry
        );
        assert_eq!(
            t.update(&frame([0.0, 0.0, 0.95], 0.08, [0.0, 0.0, 0.85])),
            Stage::Release
        );
        assert_eq!(t.update(&frame([0.0, 0.0, 0.95], 0.08, obj)), Stage::Reach);
    }
}
