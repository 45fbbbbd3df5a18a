//! The policy half of Seeker (paper §4.2 and Table 1): a Diffusion Policy over two views
//! whose agentview is the whole image, the ROI crop or the low-res crop, with box FiLM, on
//! frozen backbone tokens from policy caches (`seeker_vision::cache::PolicySpec`).
//!
//! Layers, lowest first (a module uses only its own layer or below):
//!
//! | layer | modules | what |
//! | --- | --- | --- |
//! | 0 | `pool`, `film` | keypoint pooling of a token map; box FiLM |
//! | 1 | `encoder` | both views + proprioception → the U-Net's condition |
//! | 2 | `policy`, `dp3` | encoder + `seeker_model::diffusion_head`: loss, sampling, the executed chunk; DP3's point-cloud and state encoder and its policy (sample prediction) |
//! | 3 | `config` | the experiment file of a row, the authors' defaults |
//! | 4 | `samples`, `checkpoint` | windows from the caches; what a checkpoint holds |
//! | 5 | `train`, `dp3_run` | the loops; a DP3 run's experiment, windows from point-cloud files, checkpoint and loop |
//!
//! Closed-loop evaluation lives in the binary, which alone knows the simulator.

pub mod checkpoint;
pub mod config;
pub mod dp3;
pub mod dp3_run;
pub mod encoder;
pub mod film;
pub mod policy;
pub mod pool;
pub mod samples;
pub mod train;

pub use checkpoint::{PolicyCheckpoint, PolicyMeta};
pub use config::PolicyConfig;
pub use encoder::Observation;
pub use policy::DiffusionPolicy;
pub use train::PolicyTrainer;
