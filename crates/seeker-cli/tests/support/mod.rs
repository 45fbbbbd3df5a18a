//! Running the real `seeker` binary from the integration tests.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Run `seeker ARGS`: (exit code, stdout, stderr).
#[allow(dead_code)] // not every test file runs it this way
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

/// Runs the tests' Python with `args` (a script path or `-c CODE`, then its arguments) and
/// fails the test with its stderr unless it succeeds.
#[allow(dead_code)] // not every test file runs Python
pub fn run_python<S: AsRef<std::ffi::OsStr>>(args: &[S]) {
    let done = Command::new(python()).args(args).output().unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
}

/// Runs the tests' Python like [`run_python`] and returns what it printed.
#[allow(dead_code)] // not every test file reads Python's output
pub fn python_stdout<S: AsRef<std::ffi::OsStr>>(args: &[S]) -> String {
    let done = Command::new(python()).args(args).output().unwrap();
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    String::from_utf8_lossy(&done.stdout).into_owned()
}

/// `scripts/fixtures/make_lerobot.py SRC OUT [extra]`: `SRC`'s demos as a LeRobot v3 folder.
#[allow(dead_code)] // only the LeRobot tests make one
pub fn make_lerobot(src: &Path, out: &Path, extra: &[&str]) {
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/fixtures/make_lerobot.py");
    let mut args: Vec<std::ffi::OsString> = vec![script.into(), src.into(), out.into()];
    args.extend(extra.iter().map(|e| e.into()));
    run_python(&args);
}

/// Two eval-roi score records agree (to float rounding).
#[allow(dead_code)] // only the eval-roi tests compare scores
pub fn same_scores(a: &serde_json::Value, b: &serde_json::Value) {
    for k in ["frames", "hit_rate", "mean_iou", "mean_area"] {
        let (x, y) = (a[k].as_f64().unwrap(), b[k].as_f64().unwrap());
        assert!((x - y).abs() < 1e-5, "{k}: {a} vs {b}");
    }
}

/// Debian's Chromium (`scripts/setup.sh` installs it).
#[allow(dead_code)] // only the viz tests open a browser
pub fn chromium() -> PathBuf {
    let p = PathBuf::from(
        std::env::var_os("SEEKER_CHROMIUM").unwrap_or_else(|| "/usr/bin/chromium".into()),
    );
    assert!(
        p.exists(),
        "{}: no Chromium; run scripts/setup.sh",
        p.display()
    );
    p
}

/// Draws `page` in headless Chromium at `width`×`height` CSS pixels (device scale 1, sRGB)
/// after its images have loaded, and returns the screenshot.
#[allow(dead_code)]
pub fn screenshot(page: &Path, width: u32, height: u32) -> image::RgbaImage {
    let dir = tempfile::tempdir().unwrap();
    let shot = dir.path().join("shot.png");
    let page = page.canonicalize().unwrap();
    let out = Command::new(chromium())
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-quic",
            "--no-first-run",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--hide-scrollbars",
            "--force-device-scale-factor=1",
            "--force-color-profile=srgb",
            "--virtual-time-budget=5000",
        ])
        .arg(format!(
            "--user-data-dir={}",
            dir.path().join("profile").display()
        ))
        .arg(format!("--window-size={width},{height}"))
        .arg(format!("--screenshot={}", shot.display()))
        .arg(format!("file://{}", page.display()))
        .output()
        .unwrap();
    assert!(
        shot.exists(),
        "chromium drew no screenshot of {}: {}",
        page.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    image::open(&shot).unwrap().to_rgba8()
}

/// The `src` of every `<img>` of an HTML page, in order.
#[allow(dead_code)]
pub fn img_sources(html: &str) -> Vec<String> {
    html.split("<img src=\"")
        .skip(1)
        .filter_map(|rest| rest.split('"').next().map(String::from))
        .collect()
}

/// Whether `shot` shows `picture` at its natural size somewhere: the 16×16 patch of the
/// picture with the most contrast is found in the screenshot, and the whole picture around it,
/// every channel within 3.
#[allow(dead_code)]
pub fn shows(shot: &image::RgbaImage, picture: &image::RgbaImage) -> bool {
    const P: u32 = 16;
    let (w, h) = picture.dimensions();
    if w < P || h < P {
        return false;
    }
    // The patch with the widest spread of values (a flat patch would match anywhere).
    let mut best = (0u32, 0u32, 0i64);
    for y in (0..=h - P).step_by(8) {
        for x in (0..=w - P).step_by(8) {
            let (mut lo, mut hi) = (255i64, 0i64);
            for dy in 0..P {
                for dx in 0..P {
                    let p = picture.get_pixel(x + dx, y + dy);
                    let v = p[0] as i64 + p[1] as i64 + p[2] as i64;
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
            if hi - lo > best.2 {
                best = (x, y, hi - lo);
            }
        }
    }
    let (px, py, _) = best;
    let near = |a: &image::Rgba<u8>, b: &image::Rgba<u8>| {
        (0..3).all(|c| (a[c] as i32 - b[c] as i32).abs() <= 3)
    };
    let (sw, sh) = shot.dimensions();
    let first = picture.get_pixel(px, py);
    for sy in 0..sh.saturating_sub(P) {
        for sx in 0..sw.saturating_sub(P) {
            if !near(shot.get_pixel(sx, sy), first) {
                continue;
            }
            let all = (0..P).all(|dy| {
                (0..P).all(|dx| {
                    near(
                        shot.get_pixel(sx + dx, sy + dy),
                        picture.get_pixel(px + dx, py + dy),
                    )
                })
            });
            // Then the whole picture at that place (every 5th pixel), so that a picture is not
            // taken for another that shares a patch with it (a GIF frame of the strip's).
            if all && sx >= px && sy >= py && sx - px + w <= sw && sy - py + h <= sh {
                let (ox, oy) = (sx - px, sy - py);
                let whole = (0..h).step_by(5).all(|y| {
                    (0..w)
                        .step_by(5)
                        .all(|x| near(shot.get_pixel(ox + x, oy + y), picture.get_pixel(x, y)))
                });
                if whole {
                    return true;
                }
            }
        }
    }
    false
}

/// The screenshot is a drawn page: mostly not one colour, with many colours in it.
#[allow(dead_code)]
pub fn assert_not_blank(shot: &image::RgbaImage) {
    let background = *shot.get_pixel(0, 0);
    let total = (shot.width() * shot.height()) as f64;
    let other = shot.pixels().filter(|p| **p != background).count() as f64;
    let colours: std::collections::HashSet<[u8; 4]> = shot.pixels().map(|p| p.0).collect();
    assert!(
        other / total > 0.02 && colours.len() > 64,
        "the page looks blank: {:.1} % of pixels off the background, {} colours",
        100.0 * other / total,
        colours.len()
    );
}

/// Every frame of a GIF, or the one picture of a PNG.
#[allow(dead_code)]
pub fn frames_of(path: &Path) -> Vec<image::RgbaImage> {
    use image::AnimationDecoder;
    if path.extension().is_some_and(|e| e == "gif") {
        let f = std::io::BufReader::new(std::fs::File::open(path).unwrap());
        image::codecs::gif::GifDecoder::new(f)
            .unwrap()
            .into_frames()
            .map(|f| f.unwrap().into_buffer())
            .collect()
    } else {
        vec![image::open(path).unwrap().to_rgba8()]
    }
}

/// Rows logged per entity path of an `.rrd` (rerun's own properties left out).
#[allow(dead_code)] // only the rerun tests read recordings
pub fn rrd_rows(path: &Path) -> std::collections::BTreeMap<String, usize> {
    use re_log_encoding::DecoderApp;
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let mut rows = std::collections::BTreeMap::new();
    for msg in DecoderApp::decode_lazy(file) {
        if let re_sdk::log::LogMsg::ArrowMsg(_, arrow) = msg.unwrap() {
            let chunk = re_sdk::log::Chunk::from_arrow_msg(&arrow).unwrap();
            let entity = chunk.entity_path().to_string();
            let entity = entity.trim_start_matches('/');
            if !entity.starts_with("__") {
                *rows.entry(entity.to_string()).or_default() += chunk.num_rows();
            }
        }
    }
    rows
}

/// A file of the weights `scripts/setup.sh` fetches.
#[allow(dead_code)]
pub fn weights(rel: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../weights")
        .join(rel);
    assert!(p.exists(), "{}: run scripts/setup.sh", p.display());
    p
}

/// A small Seeker experiment (32-wide, 4 heads, a [16, 32] U-Net, batch 4) on one dataset and
/// its feature cache, logging every step.
#[allow(dead_code)]
pub struct TinySeeker<'a> {
    pub data: &'a Path,
    pub features: &'a Path,
    pub run: &'a Path,
    pub task: &'a str,
    pub steps: usize,
    pub checkpoint_every: usize,
    pub tau_steps: usize,
}

#[allow(dead_code)]
impl TinySeeker<'_> {
    /// Writes the experiment to `path`.
    pub fn write(&self, path: &Path) {
        let s = |p: &Path| p.to_str().unwrap().to_string();
        let text = format!(
            r#"run_dir = "{run}"
text_encoder = "{te}"
[[datasets]]
path = "{data}"
features = "{feats}"
task = "{task}"
[model]
dim = 32
heads = 4
film_hidden = 16
task_proj_dim = 8
down_dims = [16, 32]
[optim]
batch_size = 4
warmup_steps = 2
[schedule]
steps = {steps}
log_every = 1
checkpoint_every = {every}
[trim]
tau_steps = {tau}
"#,
            run = s(self.run),
            te = s(&weights("all-MiniLM-L6-v2")),
            data = s(self.data),
            feats = s(self.features),
            task = self.task,
            steps = self.steps,
            every = self.checkpoint_every,
            tau = self.tau_steps,
        );
        std::fs::write(path, text).unwrap();
    }
}
