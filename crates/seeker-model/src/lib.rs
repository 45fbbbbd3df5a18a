//! Seeker: a readout over frozen patch tokens that learns where to look from actions.
//!
//! The modules are layers; a module imports only from layers below it (docs/architecture.md).
//! Where a lower layer needs something computed above it (a frozen first view's contexts), it
//! takes it as an argument.
//!
//! | layer | file | paper |
//! | --- | --- | --- |
//! | 0 building blocks | [`nn`] | Mish, α-entmax with its exact backward, the U-Net's channels-last GEMM convolutions and group norm |
//! | | [`backbone_device`] | the frozen ViT through burn's tensor ops, for training from pixels on a GPU backend |
//! | | [`device`] | the one place that picks burn's device (CPU `flex`; `cuda`/`wgpu` features) |
//! | | [`optim`] | DP's AdamW, cosine schedule with warm-up, EMA — for any model |
//! | | [`scheduler`] | DDPM and DDIM over device tensors (the `Scheduler` trait) |
//! | | [`roi`] | §3 "Action-supervised ROI interface", App. A.2 mask extraction: drop the two lowest heads, top-p mask, tight box |
//! | | [`roi_device`] | the same boxes for a batch on the maps' device (ranks, top-p, square, grow): a training step that never reads its maps back |
//! | | [`roi_metrics`] | ROI quality against oracle boxes: hit rate, IoU, area, peak rate, grid ceiling |
//! | | [`trim`] | App. A.2 coarse-to-fine attention trimming: stages, box mask, `L_trim` |
//! | | [`keyframes`] | keyframe score: cosine distance between consecutive contexts |
//! | | [`proprio`] | the proprioception Seeker reads, normalised |
//! | | [`pth`] | PyTorch checkpoints read without executing their pickle |
//! | 1 networks | [`readout`] | §3 "Robot-conditioned query", "Iterative gated readout": FiLM query, T = 2 rounds of gated multi-head cross-attention; the authors' variant one key each |
//! | | [`rvt2`] | the RVT2-Crop baseline's heat-map predictor: a transformer over tokens, task and gripper; its Gaussian target and loss |
//! | | [`unet`] | DP's conditional 1-D U-Net |
//! | 2 action head | [`diffusion_head`] | the U-Net with a scheduler: `compute_loss`, `conditional_sample`, `predict_action`; the §6 ablation objectives |
//! | 3 model | [`seeker`] | readout + head over two observation frames |
//! | 4 experiment | [`config`] | the `seeker train` experiment file (TOML), paper defaults |
//! | 5 run | [`run`] | a run folder for any model: atomic checkpoints, resume, metrics |
//! | | [`checkpoint`] | what a Seeker checkpoint holds: EMA readout, meta, normalisers, state |
//! | | [`authors`] | the authors' released `.pth`: their stage's keys onto our readout, their normaliser |
//! | 6 data and inference | [`samples`] | training windows from the feature cache, several tasks at once |
//! | | [`extract`] | §5: the ROI of every frame of a demo with a trained readout |
//! | | [`rvt2_train`] | RVT2-Crop: keyframe labels, training, and its ROI of every frame |
//! | 7 training | [`train`] | the training loop: loss, trimming, diagnostics, update |

pub mod nn;

pub mod backbone_device;
pub mod device;
pub mod error;
pub mod keyframes;
pub mod optim;
pub mod proprio;
pub mod pth;
pub mod roi;
pub mod roi_device;
pub mod roi_metrics;
pub mod scheduler;
pub mod trim;

pub mod readout;
pub mod rvt2;
pub mod unet;

pub mod diffusion_head;

pub mod seeker;

pub mod config;

pub mod authors;
pub mod checkpoint;
pub mod run;

pub mod extract;
pub mod rvt2_train;
pub mod samples;

pub mod train;
