//! Box FiLM (the authors' `focus_conditioned_encoder.py`): the agentview feature is modulated
//! by where its crop came from, so a crop still says where in the scene it is.
//!
//! The box is `(cx, cy, side)` of the final crop box over the 224 work image, mapped to
//! [-1, 1] (`seeker_data::image::PolicyView::film`); `Linear(3 → 2·F)` gives `γ, β` and
//! the feature becomes `f·(1 + γ) + β`. PyTorch's default initialisation, as theirs.

use burn::nn::{Linear, LinearConfig};
use burn::prelude::*;

#[derive(Config, Debug)]
pub struct BoxFilmConfig {
    /// Width of the modulated feature.
    #[config(default = 64)]
    pub feature_dim: usize,
}

#[derive(Module, Debug)]
pub struct BoxFilm {
    linear: Linear,
    feature_dim: usize,
}

impl BoxFilmConfig {
    pub fn init(&self, device: &Device) -> BoxFilm {
        BoxFilm {
            linear: LinearConfig::new(3, 2 * self.feature_dim).init(device),
            feature_dim: self.feature_dim,
        }
    }
}

impl BoxFilm {
    /// feature `[N, F]`, box `[N, 3]` → `[N, F]`.
    pub fn forward(&self, feature: Tensor<2>, film_box: Tensor<2>) -> Tensor<2> {
        let f = self.feature_dim;
        let gb = self.linear.forward(film_box);
        let gamma = gb.clone().narrow(1, 0, f);
        let beta = gb.narrow(1, f, f);
        feature.clone() + feature * gamma + beta
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use seeker_model::error::tensor_vec;

    #[test]
    fn film_is_scale_and_shift_of_the_box() {
        let device = seeker_model::device::inference();
        let film = BoxFilmConfig::new().with_feature_dim(2).init(&device);
        let f = Tensor::<1>::from_floats([1.0, -2.0].as_slice(), &device).reshape([1, 2]);
        let b = Tensor::<1>::from_floats([0.1, -0.3, 0.5].as_slice(), &device).reshape([1, 3]);
        let gb = tensor_vec(film.linear.forward(b.clone())).unwrap();
        let got = tensor_vec(film.forward(f, b)).unwrap();
        let want = [1.0 * (1.0 + gb[0]) + gb[2], -2.0 * (1.0 + gb[1]) + gb[3]];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
        }
    }
}
