//! The one place that picks burn's device. Every model of the workspace runs on what
//! [`inference`] or [`training`] returns, so a GPU backend is a cargo feature of this crate
//! (`cuda`, `wgpu`), not an edit in several files.
//!
//! | build | device |
//! | --- | --- |
//! | default | burn's pure-Rust `flex` CPU backend |
//! | `--features cuda` | CUDA device 0 |
//! | `--features wgpu` | the wgpu adapter wgpu prefers |
//!
//! With both GPU features, CUDA wins. `SEEKER_DEVICE=flex` forces the CPU backend in a GPU
//! build (to compare the two on one machine).

use burn::prelude::*;

/// The backend this build runs on, by name (`flex`, `cuda`, `wgpu`).
pub fn backend_name() -> &'static str {
    if std::env::var("SEEKER_DEVICE").is_ok_and(|v| v == "flex") {
        return "flex";
    }
    if cfg!(feature = "cuda") {
        "cuda"
    } else if cfg!(feature = "wgpu") {
        "wgpu"
    } else {
        "flex"
    }
}

/// The device for inference (no autodiff).
pub fn inference() -> Device {
    match backend_name() {
        #[cfg(feature = "cuda")]
        "cuda" => Device::cuda(0),
        #[cfg(feature = "wgpu")]
        "wgpu" => Device::wgpu(Default::default()),
        _ => Device::flex(),
    }
}

/// The device for training: [`inference`]'s with autodiff.
pub fn training() -> Device {
    inference().autodiff()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_build_trains_on_flex_with_autodiff() {
        if cfg!(any(feature = "cuda", feature = "wgpu")) {
            return;
        }
        assert_eq!(backend_name(), "flex");
        // Autodiff: a gradient flows on the training device and not on the inference one.
        let x = Tensor::<1>::from_floats([1.0, 2.0, 3.0], &training()).require_grad();
        let g = (x.clone() * x.clone()).sum().backward();
        let dx = x.grad(&g).expect("a gradient on the training device");
        assert_eq!(
            dx.into_data().try_to_vec::<f32>().unwrap(),
            vec![2.0, 4.0, 6.0]
        );
        let y = Tensor::<1>::from_floats([1.0], &inference());
        assert_eq!(y.into_data().try_to_vec::<f32>().unwrap(), vec![1.0]);
    }
}
