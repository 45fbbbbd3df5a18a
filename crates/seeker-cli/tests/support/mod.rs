//! Running the real `seeker` binary from the integration tests.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Run `seeker ARGS`: (exit code, stdout, stderr).
pub fn seeker(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_seeker"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// The Python with h5py and numpy the tests write foreign files with: `$SEEKER_PYTHON`, else
/// the checkout's `.venv` (`scripts/setup.sh`).
#[allow(dead_code)] // not every test file writes with h5py
pub fn python() -> PathBuf {
    if let Ok(p) = std::env::var("SEEKER_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python");
    assert!(
        venv.exists(),
        "no Python with h5py: run scripts/setup.sh or set SEEKER_PYTHON"
    );
    venv
}

/// Two eval-roi score records agree (to float rounding).
#[allow(dead_code)] // only the eval-roi tests compare scores
pub fn same_scores(a: &serde_json::Value, b: &serde_json::Value) {
    for k in ["frames", "hit_rate", "mean_iou", "mean_area"] {
        let (x, y) = (a[k].as_f64().unwrap(), b[k].as_f64().unwrap());
        assert!((x - y).abs() < 1e-5, "{k}: {a} vs {b}");
    }
}
