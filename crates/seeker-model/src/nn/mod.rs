//! Building blocks below every model: Mish, the channels-last GEMM convolutions and group
//! norm of the U-Net. Nothing here knows Seeker.

mod conv1d;
pub mod entmax;

pub use conv1d::{conv1d, conv_transpose1d, group_norm};

use burn::prelude::*;

/// Mish, `x · tanh(softplus(x))`, with one exponential: `tanh(ln(1 + e^x)) = n / (n + 2)` for
/// `n = e^x (e^x + 2)`. Above x = 20 it equals x to f32 precision, so the exponent is clamped
/// there. Same values as `burn::tensor::activation::mish` (within 1e-6), without the scalar
/// `expm1f`/`log1pf`/`tanhf` calls that took about 10 % of a training step.
pub fn mish<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    let e = x.clone().clamp_max(20.0).exp();
    let n = e.clone() * (e + 2.0);
    x * (n.clone() / (n + 2.0))
}

#[cfg(test)]
mod tests {
    use burn::prelude::*;

    #[test]
    fn one_exponential_mish_matches_burns() {
        let device = Device::flex();
        let xs: Vec<f32> = (-400..=400).map(|i| i as f32 * 0.1).collect();
        let x = Tensor::<1>::from_floats(xs.as_slice(), &device);
        let ours: Vec<f32> = super::mish(x.clone())
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let theirs: Vec<f32> = burn::tensor::activation::mish(x)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        for ((a, b), x) in ours.iter().zip(&theirs).zip(&xs) {
            assert!(
                (a - b).abs() <= 1e-6 * x.abs().max(1.0),
                "mish({x}): {a} vs {b}"
            );
        }
    }
}
