//! Seeker: a readout over frozen patch tokens that learns where to look from actions.
//!
//! | file | paper |
//! | --- | --- |
//! | [`roi`] | §3 "Action-supervised ROI interface", App. A.2 mask extraction: drop the two lowest heads, top-p mask, tight box |
//! | [`roi_metrics`] | ROI quality against oracle boxes: hit rate, IoU, area, peak rate, grid ceiling, no-learning reference boxes |
//! | [`extract`] | §5: the ROI of every frame of a demo with a trained readout |
//! | [`keyframes`] | keyframe score: cosine distance between consecutive contexts |
//! | [`readout`] | §3 "Robot-conditioned query", "Iterative gated readout": FiLM query, T = 2 rounds of gated multi-head cross-attention |
//! | [`diffusion`] | the DDPM noise schedule and sampler of the action head (Diffusion Policy defaults) |
//! | [`unet`] | the head's noise-prediction network, DP's conditional 1-D U-Net |
//! | [`train`] | App. A.2 "Hyperparameters": DP's AdamW, cosine schedule with warm-up, EMA decay |
//! | [`trim`] | App. A.2 coarse-to-fine attention trimming: stages, box mask, `L_trim` |
//! | [`config`] | the `seeker train` experiment file (TOML), paper defaults |
//! | [`samples`] | training windows from the feature cache, several tasks at once |
//! | [`checkpoint`] | a run on disk: EMA readout as safetensors, config, normalisers, resumable state |
//! | [`seeker`] | readout + head over two observation frames, the ε-prediction loss, action sampling |

pub mod checkpoint;
pub mod config;
pub mod conv1d;
pub mod diffusion;
pub mod error;
pub mod extract;
pub mod keyframes;
pub mod readout;
pub mod roi;
pub mod roi_metrics;
pub mod samples;
pub mod seeker;
pub mod train;
pub mod trim;
pub mod unet;
