//! The pinhole camera of a dataset frame: projection of world points to pixels, unprojection
//! of depth pixels to points, the pixel box of a set of points, and the per-frame calibration
//! the datasets store (`obs/<cam>_intrinsics [T,9]`, `obs/<cam>_world_from_camera [T,16]`).
//!
//! Axes are OpenCV's (x right, y down, z forward), as robosuite's
//! `camera_utils.get_camera_extrinsic_matrix` gives them. A world point `p` lands at
//! `(u, v) = K · camera_from_world · p` after the perspective divide, `u` along columns and
//! `v` along rows, row 0 at the top of the upright image. Pixel coordinates are continuous
//! with [`BoxPx`]'s convention: pixel (row `r`, column `c`) covers `[c, c+1) × [r, r+1)`, its
//! centre at `(c + 0.5, r + 0.5)`; robosuite's `K` has its principal point at `(W/2, H/2)`,
//! the centre of the image in that convention.
//!
//! Depth. `sim/server.py` renders robosuite 1.4.1's depth buffer (the OpenGL z-buffer in
//! [0, 1], non-linear), converts it to metres with `camera_utils.get_real_depth_map`
//! (`near / (1 − z·(1 − near/far))`, the distance along the optical axis z, not along the
//! ray), flips it upright with the image and sends `round(1000 · metres)` as uint16, clipped
//! to 65 535; collection stores that as `obs/<cam>_depth uint16 [T,H,W,1]` in millimetres.
//! So a stored depth pixel is the camera-frame `z` of the surface it sees, and
//! [`Camera::unproject`] is `z · K⁻¹ · (u, v, 1)`. A float32 depth key is read as metres
//! of the same z-depth; robosuite's raw observation (`<cam>_depth` straight from the env, as
//! robomimic's `dataset_states_to_obs.py --depth` stores it) is the normalised z-buffer
//! instead and must first go through [`metres_from_zbuffer`] with the model's near and far
//! planes (`extent · znear`, `extent · zfar`), which the datasets do not store.

use crate::error::{DataError, Result};
use crate::image::BoxPx;
use crate::robomimic::Dataset;

/// The box of something not in view: empty, at the origin.
pub const NO_BOX: BoxPx = BoxPx {
    x_min: 0.0,
    y_min: 0.0,
    x_max: 0.0,
    y_max: 0.0,
};

/// Stored depth at or beyond this (65.535 m) is the clip of the far plane, not a surface.
pub const DEPTH_MM_SATURATED: u16 = u16::MAX;

/// Calibration of one camera at one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Row-major 3×3 intrinsics (pixels).
    pub k: [f64; 9],
    /// Row-major 4×4 rigid transform: the camera's pose in the world.
    pub world_from_camera: [f64; 16],
    pub width: usize,
    pub height: usize,
}

/// One frame's depth as stored: uint16 millimetres or float32 metres, row-major `[H·W]`.
#[derive(Clone, Copy, Debug)]
pub enum DepthFrame<'a> {
    Millimetres(&'a [u16]),
    Metres(&'a [f32]),
}

impl DepthFrame<'_> {
    fn len(&self) -> usize {
        match self {
            DepthFrame::Millimetres(d) => d.len(),
            DepthFrame::Metres(d) => d.len(),
        }
    }

    /// Depth of pixel `i` in metres, or `None` where nothing was measured (0, the saturated
    /// far clip, or a non-finite value).
    fn metres(&self, i: usize) -> Option<f64> {
        match self {
            DepthFrame::Millimetres(d) => match d.get(i).copied() {
                Some(0) | Some(DEPTH_MM_SATURATED) | None => None,
                Some(mm) => Some(mm as f64 / 1000.0),
            },
            DepthFrame::Metres(d) => d
                .get(i)
                .copied()
                .filter(|m| m.is_finite() && *m > 0.0)
                .map(f64::from),
        }
    }
}

/// robosuite's normalised z-buffer value `z` in [0, 1] → metres along the optical axis
/// (`camera_utils.get_real_depth_map`).
pub fn metres_from_zbuffer(z: f64, near_m: f64, far_m: f64) -> f64 {
    near_m / (1.0 - z * (1.0 - near_m / far_m))
}

impl Camera {
    /// The same camera rendering a `width × height` image: robosuite's pinhole keeps its
    /// field of view, so `K`'s rows scale by the size ratio (`f` and the principal point,
    /// which stays at the image centre). Pixel coordinates of a world point scale alike.
    pub fn resized(&self, width: usize, height: usize) -> Camera {
        let sx = width as f64 / self.width.max(1) as f64;
        let sy = height as f64 / self.height.max(1) as f64;
        let k = &self.k;
        Camera {
            k: [
                k[0] * sx,
                k[1] * sx,
                k[2] * sx,
                k[3] * sy,
                k[4] * sy,
                k[5] * sy,
                k[6],
                k[7],
                k[8],
            ],
            width,
            height,
            ..*self
        }
    }

    /// Camera-frame coordinates of a world point.
    pub fn to_camera(&self, p_world: [f64; 3]) -> [f64; 3] {
        let m = &self.world_from_camera;
        // camera_from_world = [Rᵀ | -Rᵀ t]
        let d = [p_world[0] - m[3], p_world[1] - m[7], p_world[2] - m[11]];
        [
            m[0] * d[0] + m[4] * d[1] + m[8] * d[2],
            m[1] * d[0] + m[5] * d[1] + m[9] * d[2],
            m[2] * d[0] + m[6] * d[1] + m[10] * d[2],
        ]
    }

    /// World coordinates of a camera-frame point.
    pub fn to_world(&self, p_camera: [f64; 3]) -> [f64; 3] {
        let m = &self.world_from_camera;
        let c = p_camera;
        [
            m[0] * c[0] + m[1] * c[1] + m[2] * c[2] + m[3],
            m[4] * c[0] + m[5] * c[1] + m[6] * c[2] + m[7],
            m[8] * c[0] + m[9] * c[1] + m[10] * c[2] + m[11],
        ]
    }

    /// Pixel `(u, v)` of a camera-frame point, or `None` behind the camera.
    pub fn project_camera(&self, c: [f64; 3]) -> Option<[f64; 2]> {
        if c[2] <= 1e-6 {
            return None;
        }
        let k = &self.k;
        let x = k[0] * c[0] + k[1] * c[1] + k[2] * c[2];
        let y = k[3] * c[0] + k[4] * c[1] + k[5] * c[2];
        Some([x / c[2], y / c[2]])
    }

    /// Pixel `(u, v)` of a world point, or `None` behind the camera.
    pub fn project(&self, p_world: [f64; 3]) -> Option<[f64; 2]> {
        self.project_camera(self.to_camera(p_world))
    }

    /// The camera-frame point seen at pixel `(u, v)` with z-depth `depth_m`:
    /// `depth_m · K⁻¹ · (u, v, 1)`. `K` is upper-triangular (`fx, s, cx; 0, fy, cy; 0, 0, 1`).
    pub fn unproject(&self, u: f64, v: f64, depth_m: f64) -> [f64; 3] {
        let k = &self.k;
        let (fx, s, cx, fy, cy) = (k[0], k[1], k[2], k[4], k[5]);
        let y = (v - cy) / fy;
        let x = (u - cx - s * y) / fx;
        [x * depth_m, y * depth_m, depth_m]
    }

    /// The world point seen at pixel `(u, v)` with z-depth `depth_m`.
    pub fn unproject_world(&self, u: f64, v: f64, depth_m: f64) -> [f64; 3] {
        self.to_world(self.unproject(u, v, depth_m))
    }

    /// World points of every measured pixel of a depth frame (`[H·W]`, row-major), each at
    /// its pixel centre, with the pixel index `r·W + c`. Pixels without a measurement (see
    /// [`DepthFrame`]) are skipped.
    pub fn depth_points(&self, depth: DepthFrame<'_>) -> Result<Vec<(usize, [f64; 3])>> {
        let n = self.width * self.height;
        if depth.len() != n {
            return Err(DataError::Invalid(format!(
                "depth frame has {} pixels, the camera is {}×{} ({n})",
                depth.len(),
                self.width,
                self.height
            )));
        }
        Ok((0..n)
            .filter_map(|i| {
                let m = depth.metres(i)?;
                let (r, c) = (i / self.width, i % self.width);
                Some((i, self.unproject_world(c as f64 + 0.5, r as f64 + 0.5, m)))
            })
            .collect())
    }

    /// The tight pixel box around the projected points, clipped to the image, and whether any
    /// of it is visible. Points behind the camera are left out; with none in front the box
    /// is [`NO_BOX`].
    pub fn box_of(&self, points: &[[f64; 3]]) -> (BoxPx, bool) {
        let (mut x0, mut y0, mut x1, mut y1) = (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        );
        for p in points {
            if let Some([u, v]) = self.project(*p) {
                x0 = x0.min(u);
                y0 = y0.min(v);
                x1 = x1.max(u);
                y1 = y1.max(v);
            }
        }
        let (w, h) = (self.width as f64, self.height as f64);
        if !x0.is_finite() {
            return (NO_BOX, false);
        }
        let cx = |x: f64| x.clamp(0.0, w) as f32;
        let cy = |y: f64| y.clamp(0.0, h) as f32;
        let b = BoxPx {
            x_min: cx(x0),
            y_min: cy(y0),
            x_max: cx(x1),
            y_max: cy(y1),
        };
        let visible = b.x_max > b.x_min && b.y_max > b.y_min;
        (b, visible)
    }
}

/// The stored image size `(height, width)` of a camera: from `obs/<cam>_image [T,H,W,3]`, or
/// `obs/<cam>_depth [T,H,W,1]` when the file has depth only.
pub fn image_size(ds: &Dataset, demo: usize, camera: &str) -> Result<(usize, usize)> {
    let image = format!("obs/{camera}_image");
    let depth = format!("obs/{camera}_depth");
    let (key, a) = match ds.array(demo, &image) {
        Ok(a) => (image, a),
        Err(e) => match ds.array(demo, &depth) {
            Ok(a) => (depth, a),
            Err(_) => return Err(e),
        },
    };
    match a.shape() {
        [_, h, w, _] => Ok((*h, *w)),
        s => Err(DataError::layout(
            ds.path(),
            format!("data/{}/{key}", name(ds, demo)),
            format!("expected [T, H, W, C], found {s:?}"),
        )),
    }
}

fn name(ds: &Dataset, demo: usize) -> String {
    ds.demos()
        .get(demo)
        .map(|d| d.name.clone())
        .unwrap_or_else(|| format!("demo index {demo}"))
}

/// Reads `[T, width]` floats at `key`, checking the shape and that every value is finite.
fn read_calibration(
    ds: &Dataset,
    demo: usize,
    key: &str,
    width: usize,
    what: &str,
) -> Result<Vec<f64>> {
    let t = ds.demos().get(demo).map(|d| d.len).unwrap_or(0);
    let a = ds.array(demo, key)?;
    let full = format!("data/{}/{key}", name(ds, demo));
    // A matrix per frame, flat or square (row-major either way).
    let square = (width == 9 && a.shape() == [t, 3, 3]) || (width == 16 && a.shape() == [t, 4, 4]);
    if a.shape() != [t, width] && !square {
        return Err(DataError::layout(
            ds.path(),
            &full,
            format!(
                "expected [{t}, {width}] ({what} per frame, T = the demo's length), found {:?}",
                a.shape()
            ),
        ));
    }
    let v = a.read_all_f32()?;
    if let Some(i) = v.iter().position(|x| !x.is_finite()) {
        return Err(DataError::value(
            ds.path(),
            &full,
            format!("non-finite value at frame {}", i / width),
        ));
    }
    Ok(v.into_iter().map(f64::from).collect())
}

/// The calibration of `camera` at every frame of demo `demo`: `obs/<cam>_intrinsics [T,9]`
/// and `obs/<cam>_world_from_camera [T,16]` (row-major), with the stored image size.
pub fn read_cameras(ds: &Dataset, demo: usize, camera: &str) -> Result<Vec<Camera>> {
    let (height, width) = image_size(ds, demo, camera)?;
    read_cameras_sized(ds, demo, camera, width, height)
}

/// The first calibration key of `camera` that demo `demo` lacks (none: the camera can be read),
/// the key map's intrinsics attribute standing in for per-frame intrinsics.
pub fn missing_calibration(ds: &Dataset, demo: usize, camera: &str) -> Option<String> {
    let intrinsics = format!("obs/{camera}_intrinsics");
    let by_attr = ds
        .key_map()
        .and_then(|m| m.intrinsics_attr(camera))
        .is_some_and(|a| ds.data_attr_f64(&a).is_some());
    if !ds.has(demo, &intrinsics) && !by_attr {
        return Some(intrinsics);
    }
    let pose = format!("obs/{camera}_world_from_camera");
    (!ds.has(demo, &pose)).then_some(pose)
}

/// [`read_cameras`] for a file whose images are elsewhere (`width × height` given).
pub fn read_cameras_sized(
    ds: &Dataset,
    demo: usize,
    camera: &str,
    width: usize,
    height: usize,
) -> Result<Vec<Camera>> {
    let key = format!("obs/{camera}_intrinsics");
    let k = match ds.key_map().and_then(|m| m.intrinsics_attr(camera)) {
        Some(attr) if !ds.has(demo, &key) => {
            let v = ds.data_attr_f64(&attr).ok_or_else(|| {
                DataError::layout(
                    ds.path(),
                    format!("data.attrs[{attr}]"),
                    "missing: the key map's intrinsics_attr names it (a row-major 3×3 K)",
                )
            })?;
            if v.len() != 9 || !v.iter().all(|x| x.is_finite()) {
                return Err(DataError::layout(
                    ds.path(),
                    format!("data.attrs[{attr}]"),
                    format!("expected 9 finite numbers (a row-major 3×3 K), found {v:?}"),
                ));
            }
            let t = ds.demos().get(demo).map(|d| d.len).unwrap_or(0);
            v.repeat(t)
        }
        _ => read_calibration(ds, demo, &key, 9, "a row-major 3×3 K")?,
    };
    let m = read_calibration(
        ds,
        demo,
        &format!("obs/{camera}_world_from_camera"),
        16,
        "a row-major 4×4 pose",
    )?;
    Ok(k.chunks_exact(9)
        .zip(m.chunks_exact(16))
        .map(|(k, m)| Camera {
            k: std::array::from_fn(|i| k[i]),
            world_from_camera: std::array::from_fn(|i| m[i]),
            width,
            height,
        })
        .collect())
}

#[cfg(test)]
pub(crate) mod tests {
    use std::path::Path;

    use super::*;
    use crate::{DatasetWriter, WriteOptions};

    /// A camera at (0, 0, 1) looking down the world's -z axis: camera x = world x,
    /// camera y = world -y, camera z = world -z.
    pub(crate) fn down_camera() -> Camera {
        Camera {
            k: [100.0, 0.0, 50.0, 0.0, 100.0, 40.0, 0.0, 0.0, 1.0],
            world_from_camera: [
                1.0, 0.0, 0.0, 0.0, //
                0.0, -1.0, 0.0, 0.0, //
                0.0, 0.0, -1.0, 1.0, //
                0.0, 0.0, 0.0, 1.0,
            ],
            width: 100,
            height: 80,
        }
    }

    /// A tilted camera looking down: rotated about x by 150° and about z by 20°, somewhere off the origin.
    fn tilted_camera() -> Camera {
        let (a, b) = (150f64.to_radians(), 20f64.to_radians());
        let rx = [
            [1.0, 0.0, 0.0],
            [0.0, a.cos(), -a.sin()],
            [0.0, a.sin(), a.cos()],
        ];
        let rz = [
            [b.cos(), -b.sin(), 0.0],
            [b.sin(), b.cos(), 0.0],
            [0.0, 0.0, 1.0],
        ];
        let r: [[f64; 3]; 3] = std::array::from_fn(|i| {
            std::array::from_fn(|j| (0..3).map(|k| rz[i][k] * rx[k][j]).sum())
        });
        let t = [0.3, -0.2, 1.4];
        let mut m = [0.0; 16];
        for i in 0..3 {
            for j in 0..3 {
                m[i * 4 + j] = r[i][j];
            }
            m[i * 4 + 3] = t[i];
        }
        m[15] = 1.0;
        Camera {
            k: [210.0, 0.5, 118.0, 0.0, 205.0, 122.0, 0.0, 0.0, 1.0],
            world_from_camera: m,
            width: 240,
            height: 240,
        }
    }

    #[test]
    fn projects_through_the_pinhole() {
        let c = down_camera();
        assert_eq!(c.project([0.0, 0.0, 0.0]), Some([50.0, 40.0]));
        // 0.1 m along world x at 1 m depth: 10 px right; world +y is image up (row decreases).
        let [u, v] = c.project([0.1, 0.2, 0.0]).unwrap();
        assert!((u - 60.0).abs() < 1e-9 && (v - 20.0).abs() < 1e-9);
        assert_eq!(c.project([0.0, 0.0, 2.0]), None, "behind the camera");
    }

    #[test]
    fn a_resized_camera_scales_pixel_coordinates() {
        let c = tilted_camera();
        let small = c.resized(84, 84);
        for p in [[0.0, 0.0, 0.0], [0.1, 0.25, -0.05]] {
            let [u, v] = c.project(p).unwrap();
            let [us, vs] = small.project(p).unwrap();
            let s = 84.0 / 240.0;
            assert!((us - u * s).abs() < 1e-9 && (vs - v * s).abs() < 1e-9);
        }
    }

    #[test]
    fn unproject_inverts_project() {
        let c = tilted_camera();
        for p in [[0.0, 0.0, 0.0], [0.1, 0.25, -0.05], [-0.3, 0.4, 0.2]] {
            let z = c.to_camera(p)[2];
            let [u, v] = c.project(p).unwrap();
            let q = c.unproject_world(u, v, z);
            for i in 0..3 {
                assert!(
                    (p[i] - q[i]).abs() < 1e-9,
                    "{p:?} -> ({u}, {v}, {z}) -> {q:?}"
                );
            }
            let [u2, v2] = c.project_camera(c.unproject(u, v, z)).unwrap();
            assert!((u - u2).abs() < 1e-9 && (v - v2).abs() < 1e-9);
        }
    }

    #[test]
    fn a_depth_image_becomes_points_of_its_measured_pixels() {
        let c = down_camera();
        // The floor (world z = 0) is 1 m away everywhere; two pixels unmeasured.
        let mut mm = vec![1000u16; 100 * 80];
        mm[0] = 0;
        mm[5] = DEPTH_MM_SATURATED;
        let pts = c.depth_points(DepthFrame::Millimetres(&mm)).unwrap();
        assert_eq!(pts.len(), 100 * 80 - 2);
        assert!(
            pts.iter().all(|(_, p)| p[2].abs() < 1e-9),
            "all on the floor"
        );
        // Pixel (row 40, column 50) centre at (50.5, 40.5): 5 mm right, 5 mm towards -y.
        let (_, p) = pts.iter().find(|(i, _)| *i == 40 * 100 + 50).unwrap();
        assert!(
            (p[0] - 0.005).abs() < 1e-9 && (p[1] + 0.005).abs() < 1e-9,
            "{p:?}"
        );
        let m = vec![1.0f32; 100 * 80];
        let b = c.depth_points(DepthFrame::Metres(&m)).unwrap();
        assert_eq!(b.len(), 100 * 80);
        let err = c.depth_points(DepthFrame::Metres(&m[..10])).unwrap_err();
        assert!(err.to_string().contains("100×80"), "{err}");
        assert!((metres_from_zbuffer(0.0, 0.1, 10.0) - 0.1).abs() < 1e-12);
        assert!((metres_from_zbuffer(1.0, 0.1, 10.0) - 10.0).abs() < 1e-9);
    }

    #[test]
    fn boxes_are_tight_clipped_and_flag_visibility() {
        let c = down_camera();
        let (b, vis) = c.box_of(&[[-0.1, 0.1, 0.0], [0.1, -0.1, 0.0]]);
        assert!(vis);
        assert_eq!(
            (b.x_min, b.y_min, b.x_max, b.y_max),
            (40.0, 30.0, 60.0, 50.0)
        );
        let (b, vis) = c.box_of(&[[0.6, 0.0, 0.0], [0.7, 0.1, 0.0]]);
        assert!(!vis, "entirely right of the image: {b:?}");
        let (b, vis) = c.box_of(&[[0.45, 0.0, 0.0], [0.6, 0.1, 0.0]]);
        assert!(vis && b.x_max == 100.0 && b.x_min == 95.0);
        assert_eq!(c.box_of(&[[0.0, 0.0, 3.0]]), (NO_BOX, false), "behind");
        let u = BoxPx::new(1.0, 5.0, 3.0, 6.0).union(&BoxPx::new(2.0, 0.0, 9.0, 1.0));
        assert_eq!((u.x_min, u.y_min, u.x_max, u.y_max), (1.0, 0.0, 9.0, 6.0));
    }

    fn dataset(dir: &Path, k_shape: [usize; 2], pose: bool) -> std::path::PathBuf {
        let path = dir.join("cal.hdf5");
        let mut w = DatasetWriter::create(
            &path,
            &serde_json::json!({"env_name": "Lift"}),
            WriteOptions::default(),
        )
        .unwrap();
        let mut d = w.demo().unwrap();
        let t = 3;
        d.write("actions", &[t, 7], &vec![0.0f64; t * 7]).unwrap();
        d.write(
            "obs/agentview_image",
            &[t, 80, 100, 3],
            &vec![0u8; t * 80 * 100 * 3],
        )
        .unwrap();
        let c = down_camera();
        let k: Vec<f64> = (0..k_shape[0])
            .flat_map(|_| c.k[..k_shape[1]].to_vec())
            .collect();
        d.write("obs/agentview_intrinsics", &k_shape, &k).unwrap();
        let m: Vec<f32> = (0..t)
            .flat_map(|_| c.world_from_camera.map(|x| x as f32))
            .collect();
        if pose {
            d.write("obs/agentview_world_from_camera", &[t, 16], &m)
                .unwrap();
        }
        d.finish().unwrap();
        w.finish().unwrap();
        path
    }

    #[test]
    fn calibration_is_read_per_frame() {
        let dir = tempfile::tempdir().unwrap();
        let ds = Dataset::open(dataset(dir.path(), [3, 9], true)).unwrap();
        let cams = read_cameras(&ds, 0, "agentview").unwrap();
        assert_eq!(cams.len(), 3);
        assert_eq!(cams[2], down_camera());
    }

    #[test]
    fn calibration_errors_name_file_key_and_shape() {
        let dir = tempfile::tempdir().unwrap();
        let ds = Dataset::open(dataset(dir.path(), [3, 8], true)).unwrap();
        let err = read_cameras(&ds, 0, "agentview").unwrap_err().to_string();
        assert!(
            err.contains("cal.hdf5")
                && err.contains("data/demo_0/obs/agentview_intrinsics")
                && err.contains("expected [3, 9]")
                && err.contains("[3, 8]")
                && err.lines().count() == 1,
            "{err}"
        );
        let err = read_cameras(&ds, 0, "robot0_eye_in_hand")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("cal.hdf5") && err.contains("robot0_eye_in_hand_image"),
            "{err}"
        );
        let dir = tempfile::tempdir().unwrap();
        let ds = Dataset::open(dataset(dir.path(), [3, 9], false)).unwrap();
        let err = read_cameras(&ds, 0, "agentview").unwrap_err().to_string();
        assert!(
            err.contains("cal.hdf5")
                && err.contains("data/demo_0/obs/agentview_world_from_camera")
                && err.lines().count() == 1,
            "{err}"
        );
    }
}
