//! The observation encoder of the policy (the authors' `focus_conditioned_encoder.py`, on a
//! frozen backbone): per observation frame, one keypoint pool per view (the agentview
//! modulated by box FiLM in the rows that have a box), concatenated with the proprioception
//! and fused by one linear layer; the frames' fusions side by side are the U-Net's global
//! condition (the authors: 64 + 64 + proprio → 128 per frame, 256 over two frames).

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;

use crate::film::{BoxFilm, BoxFilmConfig};
use crate::pool::{KeypointPool, KeypointPoolConfig};

#[derive(Config, Debug)]
pub struct ObsEncoderConfig {
    pub token_dim: usize,
    pub grid: [usize; 2],
    /// Proprioception per frame.
    pub state_dim: usize,
    #[config(default = 64)]
    pub feature_dim: usize,
    #[config(default = 32)]
    pub keypoints: usize,
    #[config(default = 128)]
    pub token_hidden: usize,
    #[config(default = 128)]
    pub fused_dim: usize,
    /// Box FiLM on the agentview feature.
    #[config(default = false)]
    pub film: bool,
    #[config(default = 2)]
    pub n_obs: usize,
}

#[derive(Module, Debug)]
pub struct ObsEncoder {
    agentview: KeypointPool,
    eye_in_hand: KeypointPool,
    film: Option<BoxFilm>,
    fuse: Linear,
}

/// What the encoder sees of a batch.
#[derive(Debug, Clone)]
pub struct Observation {
    /// `[B, n_obs, Np, D]` frozen tokens of the agentview's policy view.
    pub agentview: Tensor<4>,
    /// `[B, n_obs, Np, D]` frozen tokens of the wrist view.
    pub eye_in_hand: Tensor<4>,
    /// `[B, n_obs, 3]` the box FiLM input; `None` in rows without box FiLM.
    pub film_box: Option<Tensor<3>>,
    /// `[B, n_obs, S]` normalised proprioception.
    pub state: Tensor<3>,
}

impl ObsEncoderConfig {
    /// Width of the global condition.
    pub fn cond_dim(&self) -> usize {
        self.n_obs * self.fused_dim
    }

    pub fn init(&self, device: &Device) -> ObsEncoder {
        let pool = || {
            KeypointPoolConfig::new(self.token_dim, self.grid)
                .with_hidden(self.token_hidden)
                .with_keypoints(self.keypoints)
                .with_out_dim(self.feature_dim)
                .init(device)
        };
        ObsEncoder {
            agentview: pool(),
            eye_in_hand: pool(),
            film: self.film.then(|| {
                BoxFilmConfig::new()
                    .with_feature_dim(self.feature_dim)
                    .init(device)
            }),
            fuse: LinearConfig::new(self.state_dim + 2 * self.feature_dim, self.fused_dim)
                .init(device),
        }
    }
}

impl ObsEncoder {
    pub fn has_film(&self) -> bool {
        self.film.is_some()
    }

    /// observation → global condition `[B, n_obs · fused]`. Errors when box FiLM and the
    /// box input do not come together.
    pub fn forward(&self, obs: Observation) -> seeker_model::error::Result<Tensor<2>> {
        let [b, to, np, d] = obs.agentview.dims();
        let s = obs.state.dims()[2];
        let mut agent = self
            .agentview
            .forward(obs.agentview.reshape([b * to, np, d]));
        let eye = self
            .eye_in_hand
            .forward(obs.eye_in_hand.reshape([b * to, np, d]));
        match (&self.film, obs.film_box) {
            (Some(film), Some(bx)) => agent = film.forward(agent, bx.reshape([b * to, 3])),
            (None, None) => {}
            (Some(_), None) => {
                return Err(seeker_model::error::SeekerError::Invalid(
                    "the policy has box FiLM but the observation has no box".into(),
                ))
            }
            (None, Some(_)) => {
                return Err(seeker_model::error::SeekerError::Invalid(
                    "the observation has a box but the policy has no box FiLM".into(),
                ))
            }
        }
        let x = Tensor::cat(vec![obs.state.reshape([b * to, s]), agent, eye], 1);
        let fused = self.fuse.forward(x);
        let f = fused.dims()[1];
        Ok(fused.reshape([b, to * f]))
    }
}
