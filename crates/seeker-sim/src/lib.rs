//! The simulator side of Seeker: a robosuite bridge (`sim/server.py` as a child process),
//! scripted experts, demonstration collection with ground-truth ROIs, and closed-loop
//! evaluation. All task logic lives here; the Python server only wraps the environment.

pub mod background;
pub mod camera;
pub mod client;
pub mod collect;
pub mod error;
pub mod eval;
pub mod expert;
pub mod progress;
pub mod protocol;
pub mod rollout;
pub mod task;
mod workers;

pub use client::{ServerConfig, SimClient};
pub use error::{Result, SimError};
pub use expert::{Expert, Policy, PolicyOutput};
pub use protocol::{CameraFrame, EnvInfo, Observation, Request};
pub use task::{Stage, Task};
