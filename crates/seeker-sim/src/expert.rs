//! Scripted experts: waypoint state machines over ground-truth poses.
//!
//! One machine serves every pick-and-place task: approach above the grasp point with the
//! gripper's yaw aligned to the object, descend, close, lift, carry the object over its
//! target, lower, release, back off (Lift stops after lifting). Each episode draws its own
//! approach height, speed, grasp offset, lift height and closing time from a seed, so that
//! demonstrations differ the way human ones do.
//!
//! Actions are robosuite OSC_POSE deltas at 20 Hz: `[dx, dy, dz, drx, dry, drz, grip]` in
//! [-1, 1], where 1 means 0.05 m or 0.5 rad per step; `grip` -1 opens and 1 closes.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::Result;
use crate::protocol::Observation;
use crate::task::{Stage, Task};

/// Metres per unit of translation action (robosuite OSC_POSE `output_max`).
const POS_SCALE: f64 = 0.05;
/// Radians per unit of rotation action.
const ROT_SCALE: f64 = 0.5;

/// A policy that the closed-loop harness can run: observation in, action chunk out.
pub trait Policy {
    /// Starts a new episode.
    fn reset(&mut self, seed: u64);
    /// Actions to execute next (at least one), and the ROI box the policy looked at, if any.
    fn act(&mut self, obs: &Observation) -> Result<PolicyOutput>;
    /// Cameras whose images the policy needs in its observations (none for the expert).
    fn cameras(&self) -> Vec<String> {
        Vec::new()
    }
    /// How many of the latest observations of an action chunk the policy reads (the one it
    /// acts on and those before it; Diffusion Policy: 2). Only these are rendered, unless a
    /// video is being written.
    fn history(&self) -> usize {
        1
    }
    /// An observation of the chunk that the policy does not act on (every step between two
    /// calls of [`Policy::act`]); it may keep it as history.
    fn observe(&mut self, _obs: &Observation) -> Result<()> {
        Ok(())
    }
    /// Whether the actions are absolute OSC goals (world-frame position, axis-angle,
    /// gripper) rather than robomimic's deltas; evaluation makes the environment to match.
    fn absolute(&self) -> bool {
        false
    }
    /// The side of the square depth image rendered with every camera the policy reads
    /// (`None`: no depth; a point-cloud policy: DP3's 84).
    fn depth(&self) -> Option<u32> {
        None
    }
}

/// What a policy returns for one decision.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyOutput {
    pub actions: Vec<[f64; 7]>,
    /// Pixel box in the agentview image (drawn on evaluation videos).
    pub roi_box: Option<[f32; 4]>,
    /// The stage the policy believes it is in (the expert knows; learned policies do not).
    pub stage: Option<Stage>,
}

/// Per-episode variation of the expert.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Variation {
    /// Height above the grasp point where the approach ends (m).
    pub approach_height: f64,
    /// Fraction of full action speed.
    pub speed: f64,
    /// Grasp point offset in the object's plane (m).
    pub grasp_offset: [f64; 2],
    /// How high to lift (m).
    pub lift_height: f64,
    /// Steps the gripper closes for.
    pub close_steps: usize,
}

impl Variation {
    pub fn sample(seed: u64) -> Variation {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5EE4_E12E);
        Variation {
            approach_height: rng.random_range(0.06..0.12),
            speed: rng.random_range(0.6..1.0),
            grasp_offset: [
                rng.random_range(-0.004..0.004),
                rng.random_range(-0.004..0.004),
            ],
            lift_height: rng.random_range(0.10..0.16),
            close_steps: rng.random_range(8..14),
        }
    }
}

/// The gripper yaw a grasp wants, with the period of the object's symmetry (a cube looks
/// the same every 90°, the nut's handle every 180°).
#[derive(Clone, Copy, Debug, PartialEq)]
struct GraspYaw {
    yaw: f64,
    period: f64,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Phase {
    Approach,
    Descend,
    Close,
    Lift,
    Carry,
    Lower,
    Open,
    Retreat,
    Done,
}

/// The scripted expert for a task.
#[derive(Clone, Debug)]
pub struct Expert {
    task: Task,
    var: Variation,
    phase: Phase,
    steps_in_phase: usize,
    /// The eef height to carry at (set when the gripper closes).
    carry_z: f64,
    retreat_from: [f64; 3],
    /// The eef position 10 steps ago, to notice that the arm no longer moves (reach limits).
    recent: std::collections::VecDeque<[f64; 3]>,
}

impl Expert {
    pub fn new(task: Task, seed: u64) -> Expert {
        Expert {
            task,
            var: Variation::sample(seed),
            phase: Phase::Approach,
            steps_in_phase: 0,
            carry_z: 0.0,
            retreat_from: [0.0; 3],
            recent: std::collections::VecDeque::new(),
        }
    }

    pub fn variation(&self) -> &Variation {
        &self.var
    }

    /// The current stage, for labels and the oracle ROI.
    pub fn stage(&self) -> Stage {
        match self.phase {
            Phase::Approach | Phase::Descend => Stage::Reach,
            Phase::Close => Stage::Grasp,
            Phase::Lift | Phase::Carry => Stage::Carry,
            Phase::Lower => Stage::Place,
            Phase::Open | Phase::Retreat | Phase::Done => Stage::Release,
        }
    }

    pub fn is_done(&self) -> bool {
        self.phase == Phase::Done
    }

    fn next(&mut self, phase: Phase) {
        self.phase = phase;
        self.steps_in_phase = 0;
        self.recent.clear();
    }

    /// Whether the eef moved less than 1 mm over the last 3 steps (it has come to rest).
    fn settled(&self) -> bool {
        let n = self.recent.len();
        n >= 3 && dist(self.recent[n - 3], self.recent[n - 1]) < 0.001
    }

    /// Whether the eef moved less than 2 mm over the last 10 steps of this phase.
    fn stalled(&self) -> bool {
        match (self.recent.front(), self.recent.back()) {
            (Some(a), Some(b)) if self.recent.len() == 10 => dist(*a, *b) < 0.002,
            _ => false,
        }
    }

    /// The grasp point, and the yaw the gripper should have there.
    fn grasp(&self, obs: &Observation) -> Result<([f64; 3], Option<GraspYaw>)> {
        use std::f64::consts::{FRAC_PI_2, PI};
        let obj = obs.object(self.task.picked())?;
        Ok(match self.task {
            Task::Lift | Task::Stack => (
                obj.pos,
                Some(GraspYaw {
                    yaw: yaw_of(obj.quat),
                    period: FRAC_PI_2,
                }),
            ),
            Task::PickPlaceCan => (obj.pos, None),
            Task::NutAssemblySquare => {
                let handle = obj.sites.get("handle").copied().unwrap_or(obj.pos);
                // Close across the handle: the handle runs from the nut's centre outwards.
                let along = (handle[1] - obj.pos[1]).atan2(handle[0] - obj.pos[0]);
                (
                    handle,
                    Some(GraspYaw {
                        yaw: along,
                        period: PI,
                    }),
                )
            }
        })
    }

    /// Where the picked object's centre must end, and how high above it to release.
    fn place(&self, obs: &Observation) -> Result<Option<([f64; 3], f64)>> {
        let Some(target) = self.task.target() else {
            return Ok(None);
        };
        let t = obs.object(target)?;
        Ok(Some(match self.task {
            // Cube A (half size 0.02) on cube B (0.025): centres 0.045 apart, a little air.
            Task::Stack => ([t.pos[0], t.pos[1], t.pos[2] + 0.05], 0.0),
            // Drop the can into its bin from above its rim.
            Task::PickPlaceCan => ([t.pos[0], t.pos[1], t.pos[2] + 0.10], 0.0),
            // The nut slides down the peg: release with its centre just above the base.
            Task::NutAssemblySquare => ([t.pos[0], t.pos[1], t.pos[2] + 0.03], 0.0),
            Task::Lift => unreachable!("Lift has no target"),
        }))
    }

    /// Yaw correction while carrying: the square nut must match the square peg (mod 90°).
    fn carry_rotation(&self, obs: &Observation) -> Result<f64> {
        if self.task != Task::NutAssemblySquare {
            return Ok(0.0);
        }
        let nut = obs.object("nut")?;
        let peg = obs.object("peg")?;
        Ok(wrap(
            yaw_of(peg.quat) - yaw_of(nut.quat),
            std::f64::consts::FRAC_PI_2,
        ))
    }

    /// One action for the current observation.
    pub fn action(&mut self, obs: &Observation) -> Result<[f64; 7]> {
        self.steps_in_phase += 1;
        let eef = obs.eef_pos;
        if self.recent.len() == 10 {
            self.recent.pop_front();
        }
        self.recent.push_back(eef);
        let grip_yaw = yaw_of(obs.eef_quat);
        let (grasp, yaw) = self.grasp(obs)?;
        let yaw_err = yaw.map(|g| wrap(g.yaw - grip_yaw, g.period)).unwrap_or(0.0);
        let g = [
            grasp[0] + self.var.grasp_offset[0],
            grasp[1] + self.var.grasp_offset[1],
            grasp[2],
        ];
        let open = -1.0;
        let closed = 1.0;
        let (target, rot, grip) = match self.phase {
            Phase::Approach => {
                let t = [g[0], g[1], g[2] + self.var.approach_height];
                if dist(eef, t) < 0.01 && yaw_err.abs() < 0.05 || self.steps_in_phase > 120 {
                    self.next(Phase::Descend);
                }
                (t, yaw_err, open)
            }
            Phase::Descend => {
                let t = [g[0], g[1], g[2] - 0.005];
                if (eef[2] - t[2]).abs() < 0.008 || self.steps_in_phase > 80 {
                    self.next(Phase::Close);
                }
                (t, yaw_err, open)
            }
            Phase::Close => {
                if self.steps_in_phase >= self.var.close_steps {
                    self.carry_z = eef[2] + self.var.lift_height;
                    self.retreat_from = eef;
                    self.next(Phase::Lift);
                }
                (eef, 0.0, closed)
            }
            Phase::Lift => {
                let t = [self.retreat_from[0], self.retreat_from[1], self.carry_z];
                if (eef[2] - t[2]).abs() < 0.02 || self.steps_in_phase > 80 {
                    self.next(if self.task.target().is_some() {
                        Phase::Carry
                    } else {
                        Phase::Done
                    });
                }
                (t, 0.0, closed)
            }
            Phase::Carry => {
                // Steer the object itself (not the remembered grasp offset): it may slip.
                let (dest, _) = self.place(obs)?.unwrap_or((eef, 0.0));
                let obj = obs.object(self.task.picked())?.pos;
                // Clear the target's top (the peg is taller than the lift) with the object.
                let top = match self.task.target() {
                    Some(t) => obs
                        .object(t)?
                        .points
                        .iter()
                        .map(|p| p[2])
                        .fold(f64::MIN, f64::max),
                    None => dest[2],
                };
                let clear = eef[2] + (top + 0.04 - obj[2]);
                let z = self
                    .carry_z
                    .max(eef[2] + (dest[2] - obj[2]) + 0.05)
                    .max(clear);
                let t = [eef[0] + dest[0] - obj[0], eef[1] + dest[1] - obj[1], z];
                let xy = ((dest[0] - obj[0]).powi(2) + (dest[1] - obj[1]).powi(2)).sqrt();
                let rot = self.carry_rotation(obs)?;
                // The bin is wide: near it is enough when the arm is at its reach limit.
                let roomy = self.task == Task::PickPlaceCan && xy < 0.03 && self.stalled();
                if (xy < 0.004 && rot.abs() < 0.03 && self.settled())
                    || roomy
                    || self.steps_in_phase > 200
                {
                    self.next(Phase::Lower);
                }
                (t, rot, closed)
            }
            Phase::Lower => {
                let (dest, _) = self.place(obs)?.unwrap_or((eef, 0.0));
                let obj = obs.object(self.task.picked())?.pos;
                let t = [
                    eef[0] + dest[0] - obj[0],
                    eef[1] + dest[1] - obj[1],
                    eef[2] + dest[2] - obj[2],
                ];
                if (obj[2] - dest[2]).abs() < 0.006 || self.stalled() || self.steps_in_phase > 100 {
                    self.next(Phase::Open);
                }
                (t, self.carry_rotation(obs)?, closed)
            }
            Phase::Open => {
                if self.steps_in_phase >= 8 {
                    self.retreat_from = eef;
                    self.next(Phase::Retreat);
                }
                (eef, 0.0, open)
            }
            Phase::Retreat => {
                let t = [
                    self.retreat_from[0],
                    self.retreat_from[1],
                    self.retreat_from[2] + 0.1,
                ];
                if (eef[2] - t[2]).abs() < 0.02 || self.steps_in_phase > 60 {
                    self.next(Phase::Done);
                }
                (t, 0.0, open)
            }
            Phase::Done => (
                eef,
                0.0,
                if self.task.target().is_some() {
                    open
                } else {
                    closed
                },
            ),
        };
        let s = self.var.speed;
        let mut a = [0.0; 7];
        for i in 0..3 {
            a[i] = ((target[i] - eef[i]) / POS_SCALE * 4.0 * s).clamp(-s, s);
        }
        a[5] = (rot / ROT_SCALE * 2.0).clamp(-0.5, 0.5);
        a[6] = grip;
        Ok(a)
    }
}

impl Policy for Expert {
    fn reset(&mut self, seed: u64) {
        *self = Expert::new(self.task, seed);
    }

    fn act(&mut self, obs: &Observation) -> Result<PolicyOutput> {
        // The stage this action belongs to: the phase it is chosen in, before a switch.
        let stage = self.stage();
        let a = self.action(obs)?;
        Ok(PolicyOutput {
            actions: vec![a],
            roi_box: None,
            stage: Some(stage),
        })
    }
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Yaw of a body's x axis in the world's xy plane, from a quaternion (x, y, z, w).
pub fn yaw_of(q: [f64; 4]) -> f64 {
    let [x, y, z, w] = q;
    let r00 = 1.0 - 2.0 * (y * y + z * z);
    let r10 = 2.0 * (x * y + z * w);
    r10.atan2(r00)
}

/// `angle` wrapped into `[-period/2, period/2)`.
pub fn wrap(angle: f64, period: f64) -> f64 {
    (angle + period / 2.0).rem_euclid(period) - period / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yaw_and_wrap() {
        let half = std::f64::consts::FRAC_PI_4;
        // 90° about z.
        let q = [0.0, 0.0, half.sin(), half.cos()];
        assert!((yaw_of(q) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // A cube's yaw matters modulo 90°: 100° is 10° away.
        let p = std::f64::consts::FRAC_PI_2;
        assert!((wrap(100f64.to_radians(), p) - 10f64.to_radians()).abs() < 1e-12);
        assert!((wrap(-50f64.to_radians(), p) - 40f64.to_radians()).abs() < 1e-12);
    }

    #[test]
    fn variation_is_seeded_and_bounded() {
        assert_eq!(Variation::sample(3), Variation::sample(3));
        assert_ne!(Variation::sample(3), Variation::sample(4));
        for s in 0..100 {
            let v = Variation::sample(s);
            assert!((0.06..0.12).contains(&v.approach_height) && (0.6..1.0).contains(&v.speed));
        }
    }
}
