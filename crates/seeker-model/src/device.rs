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
//! build (to compare the two on one machine), `SEEKER_DEVICE=wgpu` the wgpu one in a build with
//! both; naming a backend the build lacks is a one-line error.

use burn::prelude::*;

/// The backends this build has, by name.
pub fn compiled_backends() -> Vec<&'static str> {
    let mut v = vec!["flex"];
    if cfg!(feature = "cuda") {
        v.push("cuda");
    }
    if cfg!(feature = "wgpu") {
        v.push("wgpu");
    }
    v
}

/// A `SEEKER_DEVICE` value checked against this build: `Ok(None)` when unset, the backend's
/// name when this build has it, else a one-line error naming the cargo feature.
pub fn requested(value: Option<&str>) -> Result<Option<&'static str>, String> {
    let Some(v) = value else {
        return Ok(None);
    };
    match compiled_backends().into_iter().find(|b| *b == v) {
        Some(b) => Ok(Some(b)),
        None if v == "cuda" || v == "wgpu" => Err(format!(
            "SEEKER_DEVICE={v}: this build has no {v} backend (build with `cargo build --release --features {v}`; it has {})",
            compiled_backends().join(", ")
        )),
        None => Err(format!(
            "SEEKER_DEVICE={v}: expected one of {}",
            compiled_backends().join(", ")
        )),
    }
}

/// [`requested`] on this process's `SEEKER_DEVICE` (the CLI checks it before any verb runs).
pub fn check_requested() -> Result<(), String> {
    requested(std::env::var("SEEKER_DEVICE").ok().as_deref()).map(|_| ())
}

/// The backend this build runs on, by name (`flex`, `cuda`, `wgpu`).
pub fn backend_name() -> &'static str {
    if let Ok(Some(b)) = requested(std::env::var("SEEKER_DEVICE").ok().as_deref()) {
        return b;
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

/// The `n` devices of data-parallel training, each with autodiff: CUDA devices 0..n, or the
/// first n discrete wgpu GPUs. `flex` has one device, so `n > 1` there is a one-line error.
pub fn training_devices(n: usize) -> Result<Vec<Device>, String> {
    match (backend_name(), n) {
        (_, 0) => Err("schedule.devices: expected at least 1".into()),
        (_, 1) => Ok(vec![training()]),
        #[cfg(feature = "cuda")]
        ("cuda", n) => Ok((0..n).map(|i| Device::cuda(i).autodiff()).collect()),
        #[cfg(feature = "wgpu")]
        ("wgpu", n) => Ok((0..n)
            .map(|i| Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(i)).autodiff())
            .collect()),
        (b, n) => Err(format!(
            "schedule.devices = {n}: the {b} backend has one device (data-parallel training needs a build with --features cuda or wgpu)"
        )),
    }
}

/// Whether tensors on `device` live in host memory (the `flex` CPU backend, with or without
/// autodiff), so that reading one back costs no device synchronisation.
pub fn host_resident(device: &Device) -> bool {
    device.clone().inner() == Device::flex()
}

/// The device for training: [`inference`]'s with autodiff.
pub fn training() -> Device {
    inference().autodiff()
}

/// Held while seeding burn's random generator and drawing from it, where what is drawn must
/// be what that seed gives. `flex` keeps one generator per process: in a test binary, whose
/// tests run in parallel threads, another test's `seed` between this one's seed and its draws
/// (or both seeding the same value) changes this one's initial weights. Tests that seed hold it.
pub fn rng_lock() -> std::sync::MutexGuard<'static, ()> {
    static RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());
    RNG.lock().unwrap_or_else(|e| e.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_requested_backend_must_be_compiled_in() {
        assert_eq!(requested(None), Ok(None));
        assert_eq!(requested(Some("flex")), Ok(Some("flex")));
        if !cfg!(feature = "wgpu") {
            let e = requested(Some("wgpu")).unwrap_err();
            assert!(e.contains("--features wgpu"), "{e}");
        }
        let e = requested(Some("tpu")).unwrap_err();
        assert!(e.contains("expected one of flex"), "{e}");
    }

    #[test]
    fn the_default_build_trains_on_flex_with_autodiff() {
        if cfg!(any(feature = "cuda", feature = "wgpu")) {
            return;
        }
        assert_eq!(backend_name(), "flex");
        assert!(host_resident(&training()) && host_resident(&inference()));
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
