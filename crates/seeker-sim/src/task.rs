//! The tasks Seeker collects and evaluates: which object is picked, where it goes, and the
//! stages an episode passes through (what the stage-aware oracle ROI is built from).

use crate::error::{Result, SimError};

/// A manipulation task (Panda arm, robosuite).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum Task {
    /// Lift the cube.
    Lift,
    /// Pick cube A, place it on cube B.
    Stack,
    /// Pick the can, place it in its bin.
    PickPlaceCan,
    /// Pick the square nut by its handle, insert it on the square peg.
    NutAssemblySquare,
}

impl Task {
    pub const ALL: [Task; 4] = [
        Task::Lift,
        Task::Stack,
        Task::PickPlaceCan,
        Task::NutAssemblySquare,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Task::Lift => "Lift",
            Task::Stack => "Stack",
            Task::PickPlaceCan => "PickPlaceCan",
            Task::NutAssemblySquare => "NutAssemblySquare",
        }
    }

    pub fn parse(s: &str) -> Result<Task> {
        Task::ALL
            .into_iter()
            .find(|t| t.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| {
                SimError::Invalid(format!(
                    "unknown task `{s}`; known: {}",
                    Task::ALL.map(Task::name).join(", ")
                ))
            })
    }

    /// The object the robot picks (a name in the observation's `objects`).
    pub fn picked(self) -> &'static str {
        match self {
            Task::Lift => "cube",
            Task::Stack => "cubeA",
            Task::PickPlaceCan => "can",
            Task::NutAssemblySquare => "nut",
        }
    }

    /// Where the picked object goes, if anywhere.
    pub fn target(self) -> Option<&'static str> {
        match self {
            Task::Lift => None,
            Task::Stack => Some("cubeB"),
            Task::PickPlaceCan => Some("bin"),
            Task::NutAssemblySquare => Some("peg"),
        }
    }

    /// Control steps per episode at 20 Hz, as robomimic and MimicGen use (400 for these).
    pub fn horizon(self) -> usize {
        400
    }

    /// A one-line description, the task string the text encoder embeds.
    pub fn description(self) -> &'static str {
        match self {
            Task::Lift => "lift the cube",
            Task::Stack => "stack the red cube on the green cube",
            Task::PickPlaceCan => "pick the can and place it in its bin",
            Task::NutAssemblySquare => "put the square nut on the square peg",
        }
    }
}

/// Where an episode is, from the expert's phase.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[repr(i64)]
pub enum Stage {
    /// Moving to the object to pick.
    Reach = 0,
    /// Closing on it.
    Grasp = 1,
    /// Holding it, moving it to the target (or lifting it).
    Carry = 2,
    /// Lowering it onto the target.
    Place = 3,
    /// Letting go and backing off.
    Release = 4,
}

impl Stage {
    pub fn name(self) -> &'static str {
        match self {
            Stage::Reach => "reach",
            Stage::Grasp => "grasp",
            Stage::Carry => "carry",
            Stage::Place => "place",
            Stage::Release => "release",
        }
    }

    pub const ALL: [Stage; 5] = [
        Stage::Reach,
        Stage::Grasp,
        Stage::Carry,
        Stage::Place,
        Stage::Release,
    ];

    /// Whether the oracle ROI is the picked object alone (reaching, grasping) rather than
    /// the union of the held object and its target (carrying, placing, releasing).
    pub fn looks_at_object_only(self) -> bool {
        matches!(self, Stage::Reach | Stage::Grasp)
    }
}
