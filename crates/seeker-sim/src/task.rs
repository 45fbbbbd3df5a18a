//! The tasks Seeker collects and evaluates: which object is picked, where it goes, and the
//! stages an episode passes through (what the stage-aware oracle ROI is built from).

use crate::error::{Result, SimError};

/// The stages (and the oracle rule built on them) live in the data layer, beside the
/// datasets that store them.
pub use seeker_data::stage::Stage;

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

    /// The centre of the table's top surface in the world (metres): robosuite 1.4.1's
    /// `table_offset`. PickPlace has two bins instead; the authors' visuomotor-stack uses
    /// (0, 0, 0.7) for it, and so do we. The point-cloud workspace crop sits on it.
    pub fn table_top_m(self) -> [f32; 3] {
        match self {
            Task::Lift | Task::Stack => [0.0, 0.0, 0.8],
            Task::PickPlaceCan => [0.0, 0.0, 0.7],
            Task::NutAssemblySquare => [0.0, 0.0, 0.82],
        }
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
