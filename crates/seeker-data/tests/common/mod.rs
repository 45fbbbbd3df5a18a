//! Shared helpers: the h5py fixtures, made once per test binary by
//! `scripts/fixtures/make_robomimic.py` with the project's Python (`.venv`, set up by
//! `scripts/setup.sh`, or `$SEEKER_PYTHON`).

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

pub fn python() -> PathBuf {
    if let Ok(p) = std::env::var("SEEKER_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = repo_root().join(".venv/bin/python");
    assert!(
        venv.exists(),
        "no Python with h5py: run scripts/setup.sh (creates .venv) or set SEEKER_PYTHON"
    );
    venv
}

/// Runs a script under `scripts/` and returns its stdout; panics with its stderr on failure.
pub fn run_script(script: &str, args: &[&Path]) -> String {
    let out = Command::new(python())
        .arg(repo_root().join(script))
        .args(args)
        .output()
        .expect("python runs");
    assert!(
        out.status.success(),
        "{script} failed:\n{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// The fixture folder (made on first use).
pub fn fixtures() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
            .join(format!("robomimic-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("fixture dir");
        run_script("scripts/fixtures/make_robomimic.py", &[&dir]);
        dir
    })
}

pub fn fixture(name: &str) -> PathBuf {
    fixtures().join(name)
}

pub const LAYOUTS: &[&str] = &[
    "gzip_auto",
    "gzip_shuffle_frame",
    "gzip_split",
    "lzf",
    "contiguous",
    "chunked_odd",
    "fletcher32",
    "userblock_gzip",
    "userblock_contiguous",
];

pub const DEMOS: &[(&str, usize)] = &[("demo_0", 7), ("demo_2", 5), ("demo_10", 9)];

/// An expected array from the fixture's .npy files, as raw little-endian bytes and shape.
pub fn expected_bytes(demo: &str, key: &str) -> (Vec<u8>, Vec<usize>, String) {
    let path = fixtures()
        .join("expected")
        .join(demo)
        .join(format!("{}.npy", key.replace('/', "__")));
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    parse_npy(&bytes)
}

/// A minimal reader of NumPy's .npy v1 format (C order, little-endian), enough for fixtures.
fn parse_npy(bytes: &[u8]) -> (Vec<u8>, Vec<usize>, String) {
    assert_eq!(&bytes[..6], b"\x93NUMPY");
    let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
    let descr = header
        .split("'descr': '")
        .nth(1)
        .unwrap()
        .split('\'')
        .next()
        .unwrap()
        .to_string();
    assert!(header.contains("'fortran_order': False"));
    let shape_txt = header
        .split("'shape': (")
        .nth(1)
        .unwrap()
        .split(')')
        .next()
        .unwrap();
    let shape: Vec<usize> = shape_txt
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().unwrap())
        .collect();
    (bytes[10 + header_len..].to_vec(), shape, descr)
}
