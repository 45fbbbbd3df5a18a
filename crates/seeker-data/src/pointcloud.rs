//! The point cloud a DP3 policy sees, and the Seeker filter (paper §"point-cloud filtering").
//!
//! One frame's cloud is made in four steps, each a function here:
//! 1. [`unproject_views`]: every measured depth pixel of every camera becomes a world-frame
//!    point (OpenCV axes, [`Camera::unproject_world`]), with its pixel's colour when the view
//!    has one: one fused XYZRGB cloud.
//! 2. [`Workspace::crop`]: the manual crop, an axis-aligned box above the table (by default
//!    a 0.6 m cube centred over the table, starting 5 mm above its top so the table itself is
//!    cut away).
//! 3. [`BoxFilter::apply`], the Seeker filter: every point is projected into the agentview
//!    image and kept only if it falls inside the Seeker box of that frame.
//! 4. [`sample_fixed`]: farthest-point sampling to a fixed count (DP3's 1 024), starting from
//!    the first point as pytorch3d's `sample_farthest_points` (and Open3D's) do without a
//!    random start. A cloud with fewer points is padded ([`Padding`]): with zero points, as
//!    DP3's `point_cloud_sampling` does (the default), or by repeating its points cyclically,
//!    as the authors' visuomotor-stack does. An empty cloud is all zeros either way, and the
//!    count of real points says so.
//!
//! Points are `f32` metres in the world frame; colours are RGB in [0, 1], as the authors'
//! visuomotor-stack stores them (DP3 normalises every channel by its range, so the scale of
//! colour does not reach the policy).

use crate::array::Dtype;
use crate::camera::{read_cameras_sized, Camera, DepthFrame};
use crate::error::{DataError, Result};
use crate::image::ops::resize_bilinear_u8;
use crate::image::{BoxPx, Image};
use crate::robomimic::Dataset;

/// DP3's point count per frame.
pub const DP3_POINTS: usize = 1024;

/// A world-frame cloud, stored as a structure of arrays (so that the farthest-point loop
/// vectorises). `rgb` is empty for a cloud without colour, else one entry per point.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Cloud {
    pub x_m: Vec<f32>,
    pub y_m: Vec<f32>,
    pub z_m: Vec<f32>,
    pub rgb: Vec<[f32; 3]>,
}

impl Cloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.x_m.len()
    }

    /// Whether the cloud has no point.
    pub fn is_empty(&self) -> bool {
        self.x_m.is_empty()
    }

    /// Whether every point carries a colour.
    pub fn has_colour(&self) -> bool {
        !self.rgb.is_empty()
    }

    /// Point `i` in metres.
    pub fn point(&self, i: usize) -> [f32; 3] {
        [self.x_m[i], self.y_m[i], self.z_m[i]]
    }

    fn with_capacity(n: usize, colour: bool) -> Self {
        Self {
            x_m: Vec::with_capacity(n),
            y_m: Vec::with_capacity(n),
            z_m: Vec::with_capacity(n),
            rgb: if colour {
                Vec::with_capacity(n)
            } else {
                Vec::new()
            },
        }
    }

    fn push(&mut self, p: [f32; 3], rgb: Option<[f32; 3]>) {
        self.x_m.push(p[0]);
        self.y_m.push(p[1]);
        self.z_m.push(p[2]);
        if let Some(c) = rgb {
            self.rgb.push(c);
        }
    }

    /// The points for which `keep` holds, in order.
    pub fn retain(&self, mut keep: impl FnMut([f32; 3]) -> bool) -> Cloud {
        let mut out = Cloud::with_capacity(self.len(), self.has_colour());
        for i in 0..self.len() {
            let p = self.point(i);
            if keep(p) {
                out.push(p, self.rgb.get(i).copied());
            }
        }
        out
    }
}

/// One camera's view of a frame: its calibration at the depth image's size, the depth, and
/// optionally the colour image at the same size (`[H·W·3]` RGB, row-major).
#[derive(Clone, Copy, Debug)]
pub struct View<'a> {
    pub camera: Camera,
    pub depth: DepthFrame<'a>,
    pub rgb: Option<&'a [u8]>,
}

/// Step 1: every measured pixel of every view as one world-frame cloud. The cloud has colour
/// only if every view has it. Errors on a depth or colour image of the wrong size.
pub fn unproject_views(views: &[View<'_>]) -> Result<Cloud> {
    let colour = !views.is_empty() && views.iter().all(|v| v.rgb.is_some());
    let n: usize = views.iter().map(|v| v.camera.width * v.camera.height).sum();
    let mut cloud = Cloud::with_capacity(n, colour);
    for v in views {
        let (w, h) = (v.camera.width, v.camera.height);
        if let Some(rgb) = v.rgb {
            if rgb.len() != w * h * 3 {
                return Err(DataError::Invalid(format!(
                    "colour image has {} values, the camera is {w}×{h}×3 ({})",
                    rgb.len(),
                    w * h * 3
                )));
            }
        }
        for (i, p) in v.camera.depth_points(v.depth)? {
            let c = if colour {
                v.rgb.map(|rgb| {
                    let o = 3 * i;
                    [rgb[o], rgb[o + 1], rgb[o + 2]].map(|c| f32::from(c) / 255.0)
                })
            } else {
                None
            };
            cloud.push([p[0] as f32, p[1] as f32, p[2] as f32], c);
        }
    }
    Ok(cloud)
}

/// Step 2: the manual crop, an axis-aligned box in the world frame (metres, bounds inclusive).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Workspace {
    pub min_m: [f32; 3],
    pub max_m: [f32; 3],
}

impl Workspace {
    /// The authors' manual crop: a cube of side `side_m` centred over `table_top_m` (the
    /// centre of the table's top surface), from `margin_m` above the top to `side_m` above it.
    pub fn cube_above_table(table_top_m: [f32; 3], side_m: f32, margin_m: f32) -> Self {
        let h = side_m / 2.0;
        Self {
            min_m: [
                table_top_m[0] - h,
                table_top_m[1] - h,
                table_top_m[2] + margin_m,
            ],
            max_m: [
                table_top_m[0] + h,
                table_top_m[1] + h,
                table_top_m[2] + side_m,
            ],
        }
    }

    /// Whether `p` lies inside (bounds included).
    pub fn contains(&self, p: [f32; 3]) -> bool {
        (0..3).all(|i| self.min_m[i] <= p[i] && p[i] <= self.max_m[i])
    }

    /// The points inside.
    pub fn crop(&self, cloud: &Cloud) -> Cloud {
        cloud.retain(|p| self.contains(p))
    }
}

/// Step 3, the Seeker filter: keep the points whose projection into one camera's image lies
/// inside a box of that image. The box is in pixels of an image of `box_width × box_height`
/// (the ROI file's image size); the camera may be calibrated at another size of the same
/// view (a pinhole resized keeps its rays, so pixel coordinates scale by the size ratio).
#[derive(Clone, Copy, Debug)]
pub struct BoxFilter {
    camera: Camera,
    /// The box in the camera's own pixels.
    box_px: BoxPx,
}

impl BoxFilter {
    /// Errors on an empty or non-finite box, or a zero image size.
    pub fn new(camera: Camera, box_px: BoxPx, box_width: usize, box_height: usize) -> Result<Self> {
        let finite = [box_px.x_min, box_px.y_min, box_px.x_max, box_px.y_max]
            .iter()
            .all(|v| v.is_finite());
        if !finite || box_width == 0 || box_height == 0 || camera.width == 0 || camera.height == 0 {
            return Err(DataError::Invalid(format!(
                "Seeker filter: box {box_px:?} in a {box_width}×{box_height} image is not a box"
            )));
        }
        let sx = camera.width as f32 / box_width as f32;
        let sy = camera.height as f32 / box_height as f32;
        let box_px = BoxPx::new(
            box_px.x_min * sx,
            box_px.y_min * sy,
            box_px.x_max * sx,
            box_px.y_max * sy,
        );
        Ok(Self { camera, box_px })
    }

    /// The box in the camera's pixels.
    pub fn box_px(&self) -> BoxPx {
        self.box_px
    }

    /// Whether a world point projects inside the box (points behind the camera never do).
    pub fn keeps(&self, p: [f32; 3]) -> bool {
        let p = [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])];
        match self.camera.project(p) {
            Some([u, v]) => self.box_px.contains_point(u as f32, v as f32),
            None => false,
        }
    }

    /// The points that project inside the box.
    pub fn apply(&self, cloud: &Cloud) -> Cloud {
        cloud.retain(|p| self.keeps(p))
    }
}

/// Farthest-point sampling: `k` indices of `cloud`, the first being point 0 and each next the
/// point farthest (squared Euclidean) from those chosen so far, ties going to the lowest
/// index. With `k ≥ len`, every index once, in the same greedy order.
pub fn farthest_point_indices(cloud: &Cloud, k: usize) -> Vec<usize> {
    // Indices travel as u32 in the vectorised loop.
    let n = cloud.len().min(u32::MAX as usize);
    let k = k.min(n);
    let mut chosen = Vec::with_capacity(k);
    if k == 0 {
        return chosen;
    }
    let (xs, ys, zs) = (&cloud.x_m, &cloud.y_m, &cloud.z_m);
    let mut nearest = vec![f32::INFINITY; n];
    let mut last = 0usize;
    chosen.push(last);
    const L: usize = 8;
    let (cx, _) = xs.as_chunks::<L>();
    let (cy, _) = ys.as_chunks::<L>();
    let (cz, _) = zs.as_chunks::<L>();
    let whole = cx.len() * L;
    while chosen.len() < k {
        let (lx, ly, lz) = (xs[last], ys[last], zs[last]);
        // Each point's distance to the chosen set, updated with the newest choice, and the
        // arg-max in the same pass: L independent lanes over fixed-size chunks (each lane
        // keeps its first maximum, so the lowest index wins ties), written without branches
        // or bounds checks so that the loop vectorises (1.5× the two-pass loop here; the same
        // loop over `Vec<[f32; 8]>` lanes instead of `as_chunks` ran 2.6× slower).
        let mut lane_d = [f32::NEG_INFINITY; L];
        let mut lane_i = [0u32; L];
        let (cn, _) = nearest.as_chunks_mut::<L>();
        let chunks = cx.iter().zip(cy).zip(cz).zip(cn.iter_mut());
        for (c, (((x, y), z), near)) in chunks.enumerate() {
            for l in 0..L {
                let (dx, dy, dz) = (x[l] - lx, y[l] - ly, z[l] - lz);
                let d = near[l].min(dx * dx + dy * dy + dz * dz);
                near[l] = d;
                let better = d > lane_d[l];
                lane_d[l] = if better { d } else { lane_d[l] };
                lane_i[l] = if better {
                    (c * L + l) as u32
                } else {
                    lane_i[l]
                };
            }
        }
        let (mut best, mut best_d) = (0usize, f32::NEG_INFINITY);
        for l in 0..L {
            let (d, i) = (lane_d[l], lane_i[l] as usize);
            if d > best_d || (d == best_d && i < best) {
                best_d = d;
                best = i;
            }
        }
        for i in whole..n {
            let (dx, dy, dz) = (xs[i] - lx, ys[i] - ly, zs[i] - lz);
            let d = nearest[i].min(dx * dx + dy * dy + dz * dz);
            nearest[i] = d;
            if d > best_d {
                best_d = d;
                best = i;
            }
        }
        last = best;
        chosen.push(last);
    }
    chosen
}

/// A fixed-size sample of a cloud: `points` is `[count, 3]` (XYZ) or `[count, 6]` (XYZRGB)
/// row-major, the first `real` rows real points and the rest zero padding.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub points: Vec<f32>,
    pub channels: usize,
    pub real: usize,
}

impl Sample {
    /// Rows of the sample (real and padding).
    pub fn count(&self) -> usize {
        self.points.len() / self.channels.max(1)
    }
}

/// How a cloud with fewer points than asked is filled up.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Padding {
    /// Zero rows after the real points (DP3's `point_cloud_sampling`).
    #[default]
    Zeros,
    /// The real points again, cyclically (the authors' visuomotor-stack).
    Repeat,
}

/// Step 4: `count` points of `cloud` by [`farthest_point_indices`], or all of them followed
/// by the padding when the cloud has fewer. `colour` adds RGB channels; it errors if asked of
/// a cloud without colour.
pub fn sample_fixed(cloud: &Cloud, count: usize, colour: bool, padding: Padding) -> Result<Sample> {
    if colour && !cloud.is_empty() && !cloud.has_colour() {
        return Err(DataError::Invalid(
            "point-cloud colour asked for, but the views have no colour image".into(),
        ));
    }
    let channels = if colour { 6 } else { 3 };
    let indices = if cloud.len() > count {
        farthest_point_indices(cloud, count)
    } else {
        (0..cloud.len()).collect()
    };
    let rows: Vec<usize> = match padding {
        Padding::Repeat if !indices.is_empty() => {
            (0..count).map(|r| indices[r % indices.len()]).collect()
        }
        _ => indices.clone(),
    };
    let mut points = vec![0.0f32; count * channels];
    for (row, &i) in rows.iter().enumerate() {
        let o = row * channels;
        points[o..o + 3].copy_from_slice(&cloud.point(i));
        if colour {
            points[o + 3..o + 6].copy_from_slice(&cloud.rgb[i]);
        }
    }
    Ok(Sample {
        points,
        channels,
        real: indices.len(),
    })
}

/// One frame through the four steps: the sample, and how many points each step left.
#[derive(Clone, Debug, PartialEq)]
pub struct FrameCloud {
    pub sample: Sample,
    /// Points after unprojection, after the workspace crop, and after the box filter (equal to
    /// the crop's count without a filter).
    pub unprojected: usize,
    pub cropped: usize,
    pub filtered: usize,
}

impl FrameCloud {
    /// Whether nothing was left to sample (the sample is all padding).
    pub fn is_empty(&self) -> bool {
        self.sample.real == 0
    }
}

/// Unprojection, the workspace crop, the optional box filter and the fixed-size sample.
pub fn frame_cloud(
    views: &[View<'_>],
    workspace: &Workspace,
    filter: Option<&BoxFilter>,
    count: usize,
    colour: bool,
    padding: Padding,
) -> Result<FrameCloud> {
    let cloud = unproject_views(views)?;
    let unprojected = cloud.len();
    // One pass: the crop (cheap, rejects most points) before the projection of the filter.
    let mut cropped = 0usize;
    let kept = cloud.retain(|p| {
        if !workspace.contains(p) {
            return false;
        }
        cropped += 1;
        filter.is_none_or(|f| f.keeps(p))
    });
    let filtered = kept.len();
    let sample = sample_fixed(&kept, count, colour, padding)?;
    Ok(FrameCloud {
        sample,
        unprojected,
        cropped,
        filtered,
    })
}

/// One camera's depth over a demo, as stored.
enum DepthTrack {
    Millimetres(Vec<u16>),
    Metres(Vec<f32>),
}

/// One camera of a demo: calibration at the depth image's size, depth, optional colour
/// resized to the depth image.
struct CameraTrack {
    name: String,
    cameras: Vec<Camera>,
    depth: DepthTrack,
    rgb: Option<Vec<u8>>,
}

/// The depth, calibration and colour of some cameras over one demo, frame by frame.
pub struct DemoDepth {
    frames: usize,
    tracks: Vec<CameraTrack>,
}

/// Reads `obs/<cam>_depth [T,h,w,1]` (uint16 mm or float32 m) and the calibration
/// (`obs/<cam>_intrinsics`, `obs/<cam>_world_from_camera`, for the colour image's size) of
/// every camera of demo `demo`; with `colour`, also `obs/<cam>_image`, resized to the depth
/// size. A missing key is refused in one line naming it and the flag that records it.
pub fn read_demo(ds: &Dataset, demo: usize, cameras: &[String], colour: bool) -> Result<DemoDepth> {
    let name = ds
        .demos()
        .get(demo)
        .map(|d| d.name.clone())
        .ok_or_else(|| DataError::Invalid(format!("demo index {demo} is out of range")))?;
    let frames = ds.demos()[demo].len;
    let mut tracks = Vec::with_capacity(cameras.len());
    for cam in cameras {
        let key = format!("obs/{cam}_depth");
        let full = format!("data/{name}/{key}");
        if !ds.has(demo, &key) {
            return Err(DataError::layout(
                ds.path(),
                &full,
                "no depth: collect with `seeker sim collect --depth`",
            ));
        }
        for calib in ["intrinsics", "world_from_camera"] {
            let k = format!("obs/{cam}_{calib}");
            if !ds.has(demo, &k) {
                return Err(DataError::layout(
                    ds.path(),
                    format!("data/{name}/{k}"),
                    "depth without calibration: `seeker sim collect` records it",
                ));
            }
        }
        let a = ds.array(demo, &key)?;
        let (h, w) = match a.shape() {
            [t, h, w, 1] if *t == frames => (*h, *w),
            s => {
                return Err(DataError::layout(
                    ds.path(),
                    &full,
                    format!("expected [{frames}, H, W, 1], found {s:?}"),
                ))
            }
        };
        let depth = match a.dtype() {
            Dtype::U16 => DepthTrack::Millimetres(a.read_rows::<u16>(0, frames)?),
            Dtype::F32 => DepthTrack::Metres(a.read_rows::<f32>(0, frames)?),
            d => {
                return Err(DataError::layout(
                    ds.path(),
                    &full,
                    format!("expected uint16 millimetres or float32 metres, found {d:?}"),
                ))
            }
        };
        // The calibration is for the colour image; the depth image may be smaller.
        let (ih, iw) = crate::camera::image_size(ds, demo, cam)?;
        let cameras = read_cameras_sized(ds, demo, cam, iw, ih)?
            .into_iter()
            .map(|c| c.resized(w, h))
            .collect();
        let rgb = if colour {
            let img = ds.array(demo, &format!("obs/{cam}_image"))?;
            let pixels: Vec<u8> = img.read_rows(0, frames)?;
            let mut out = Vec::with_capacity(frames * h * w * 3);
            for frame in pixels.chunks_exact(ih * iw * 3) {
                let im = Image::new(ih, iw, 3, frame.to_vec()).map_err(|e| {
                    DataError::Invalid(format!("{}: {full}: {e}", ds.path().display()))
                })?;
                let small = if (ih, iw) == (h, w) {
                    im
                } else {
                    resize_bilinear_u8(&im, h, w)
                        .map_err(|e| DataError::Invalid(format!("{}: {e}", ds.path().display())))?
                };
                out.extend_from_slice(small.data());
            }
            Some(out)
        } else {
            None
        };
        tracks.push(CameraTrack {
            name: cam.clone(),
            cameras,
            depth,
            rgb,
        });
    }
    Ok(DemoDepth { frames, tracks })
}

impl DemoDepth {
    /// Frames of the demo.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// The views of frame `t`, one per camera, in the order asked for.
    pub fn views(&self, t: usize) -> Vec<View<'_>> {
        self.tracks
            .iter()
            .filter_map(|tr| {
                let camera = *tr.cameras.get(t)?;
                let n = camera.width * camera.height;
                let depth = match &tr.depth {
                    DepthTrack::Millimetres(d) => {
                        DepthFrame::Millimetres(d.get(t * n..(t + 1) * n)?)
                    }
                    DepthTrack::Metres(d) => DepthFrame::Metres(d.get(t * n..(t + 1) * n)?),
                };
                let rgb = match &tr.rgb {
                    Some(rgb) => Some(rgb.get(3 * t * n..3 * (t + 1) * n)?),
                    None => None,
                };
                Some(View { camera, depth, rgb })
            })
            .collect()
    }

    /// Camera `name`'s calibration at frame `t` (at its depth image's size).
    pub fn camera(&self, name: &str, t: usize) -> Option<Camera> {
        self.tracks
            .iter()
            .find(|tr| tr.name == name)
            .and_then(|tr| tr.cameras.get(t).copied())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera at (0, 0, 1) looking down the world's -z axis, 100×80 px, f = 100 px.
    use crate::camera::tests::down_camera;

    fn cloud_of(points: &[[f32; 3]]) -> Cloud {
        let mut c = Cloud::default();
        for p in points {
            c.push(*p, None);
        }
        c
    }

    #[test]
    fn a_known_box_keeps_exactly_the_points_that_project_inside_it() {
        let cam = down_camera();
        // A grid of points on the floor, 1 m below the camera: world (x, y) lands at pixel
        // (50 + 100 x, 40 − 100 y).
        let mut pts = Vec::new();
        for i in -20..=20 {
            for j in -15..=15 {
                pts.push([i as f32 * 0.02, j as f32 * 0.02, 0.0]);
            }
        }
        pts.push([0.0, 0.0, 2.0]); // behind the camera: never kept
        let cloud = cloud_of(&pts);
        // Box u ∈ [40, 60), v ∈ [30, 50) at the camera's size, given at twice the size.
        let f = BoxFilter::new(cam, BoxPx::new(80.0, 60.0, 120.0, 100.0), 200, 160).unwrap();
        assert_eq!(f.box_px(), BoxPx::new(40.0, 30.0, 60.0, 50.0));
        let kept = f.apply(&cloud);
        let expected: Vec<[f32; 3]> = pts
            .iter()
            .copied()
            .filter(|p| {
                let (u, v) = (50.0 + 100.0 * p[0], 40.0 - 100.0 * p[1]);
                p[2] < 1.0 && (40.0..60.0).contains(&u) && (30.0..50.0).contains(&v)
            })
            .collect();
        assert_eq!(kept, cloud_of(&expected));
        // x ∈ [-0.1, 0.1) and y ∈ (-0.1, 0.1]: 10 × 10 grid points of spacing 0.02.
        assert_eq!(kept.len(), 100);
        assert!(BoxFilter::new(cam, BoxPx::new(f32::NAN, 0.0, 1.0, 1.0), 100, 80).is_err());
    }

    #[test]
    fn farthest_point_sampling_returns_the_known_farthest_set() {
        // On a line: start at 0, then the far end, then the middle, then the quarter points.
        let line: Vec<[f32; 3]> = (0..=8).map(|i| [i as f32, 0.0, 0.0]).collect();
        assert_eq!(
            farthest_point_indices(&cloud_of(&line), 5),
            vec![0, 8, 4, 2, 6]
        );
        // A square's corners and its centre: the opposite corner, then the other two corners
        // (tie broken by the lower index), then the centre.
        let sq = [
            [0.0, 0.0, 0.0],
            [0.5, 0.5, 0.0],
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [1.0, 1.0, 0.0],
        ];
        assert_eq!(
            farthest_point_indices(&cloud_of(&sq), 5),
            vec![0, 4, 2, 3, 1]
        );
        assert_eq!(farthest_point_indices(&cloud_of(&sq), 9).len(), 5);
        assert!(farthest_point_indices(&Cloud::default(), 4).is_empty());
    }

    #[test]
    fn the_vectorised_sampler_picks_what_the_plain_greedy_loop_picks() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for n in [1usize, 7, 8, 9, 100, 1003] {
            let pts: Vec<[f32; 3]> = (0..n)
                .map(|_| {
                    [
                        rng.random::<f32>(),
                        rng.random::<f32>(),
                        rng.random::<f32>(),
                    ]
                })
                .collect();
            let k = (n / 3).max(1);
            // The plain loop: the point farthest from the chosen set, lowest index on ties.
            let mut want = vec![0usize];
            while want.len() < k {
                let d = |i: usize| {
                    want.iter()
                        .map(|&j| {
                            let (a, b) = (pts[i], pts[j]);
                            (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
                        })
                        .fold(f32::INFINITY, f32::min)
                };
                let next = (0..n).fold(0, |best, i| if d(i) > d(best) { i } else { best });
                want.push(next);
            }
            assert_eq!(farthest_point_indices(&cloud_of(&pts), k), want, "n = {n}");
        }
    }

    #[test]
    fn a_small_or_empty_cloud_is_padded_with_zero_points() {
        let c = cloud_of(&[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
        let s = sample_fixed(&c, 4, false, Padding::Zeros).unwrap();
        assert_eq!((s.real, s.count(), s.channels), (2, 4, 3));
        assert_eq!(&s.points[..6], &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert!(s.points[6..].iter().all(|v| *v == 0.0));
        let r = sample_fixed(&c, 5, false, Padding::Repeat).unwrap();
        assert_eq!(r.real, 2);
        assert_eq!(
            &r.points[6..],
            &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 1.0, 2.0, 3.0]
        );
        let e = sample_fixed(&Cloud::default(), 4, true, Padding::Repeat).unwrap();
        assert_eq!((e.real, e.count(), e.channels), (0, 4, 6));
        assert!(
            sample_fixed(&c, 4, true, Padding::Zeros).is_err(),
            "colour from a colourless cloud"
        );
        // More points than asked: FPS picks `count` distinct real points.
        let line: Vec<[f32; 3]> = (0..10).map(|i| [i as f32, 0.0, 0.0]).collect();
        let s = sample_fixed(&cloud_of(&line), 3, false, Padding::Zeros).unwrap();
        assert_eq!(s.real, 3);
        assert_eq!(s.points, vec![0.0, 0.0, 0.0, 9.0, 0.0, 0.0, 4.0, 0.0, 0.0]);
    }

    #[test]
    fn a_frame_is_unprojected_cropped_filtered_and_sampled() {
        let cam = down_camera();
        // The floor at z = 0 (1 m away) everywhere, but a 10×10 px patch at 0.9 m: a box-top
        // at z = 0.1, seen at pixels u ∈ [45, 55), v ∈ [35, 45).
        let mut mm = vec![1000u16; 100 * 80];
        for r in 35..45 {
            for c in 45..55 {
                mm[r * 100 + c] = 900;
            }
        }
        let rgb: Vec<u8> = (0..100 * 80 * 3).map(|i| (i % 251) as u8).collect();
        let view = View {
            camera: cam,
            depth: DepthFrame::Millimetres(&mm),
            rgb: Some(&rgb),
        };
        // The table top at z = 0: the crop cuts the floor away (5 mm margin).
        let ws = Workspace::cube_above_table([0.0, 0.0, 0.0], 0.6, 0.005);
        let all = frame_cloud(&[view], &ws, None, 64, true, Padding::Zeros).unwrap();
        assert_eq!(
            (all.unprojected, all.cropped, all.filtered),
            (8000, 100, 100)
        );
        assert_eq!(all.sample.real, 64);
        assert!(all
            .sample
            .points
            .chunks(6)
            .all(|p| (p[2] - 0.1).abs() < 1e-4));
        // The colour of a sampled point is the colour of the pixel it came from.
        let p = &all.sample.points[..6];
        let (u, v) = (50.0 + 100.0 * p[0] / 0.9, 40.0 - 100.0 * p[1] / 0.9);
        let i = (v.floor() as usize * 100 + u.floor() as usize) * 3;
        let want = [rgb[i], rgb[i + 1], rgb[i + 2]].map(|c| c as f32 / 255.0);
        assert_eq!(&p[3..], &want);
        // A box over the left half of the patch keeps half of it; one elsewhere, nothing.
        let half = BoxFilter::new(cam, BoxPx::new(45.0, 35.0, 50.0, 45.0), 100, 80).unwrap();
        let f = frame_cloud(&[view], &ws, Some(&half), 64, false, Padding::Zeros).unwrap();
        assert_eq!((f.cropped, f.filtered, f.sample.real), (100, 50, 50));
        let away = BoxFilter::new(cam, BoxPx::new(0.0, 0.0, 10.0, 10.0), 100, 80).unwrap();
        let e = frame_cloud(&[view], &ws, Some(&away), 64, false, Padding::Zeros).unwrap();
        assert!(e.is_empty() && e.sample.points.iter().all(|v| *v == 0.0));
    }

    /// A one-demo file: a 100×80 colour image, depth at half that size (50×40, the floor
    /// 1 m below the camera), and the calibration unless `calibrated` is false.
    fn depth_file(dir: &std::path::Path, calibrated: bool) -> std::path::PathBuf {
        use crate::{DatasetWriter, WriteOptions};
        let path = dir.join(format!("depth-{calibrated}.hdf5"));
        let mut w = DatasetWriter::create(
            &path,
            &serde_json::json!({"env_name": "Lift"}),
            WriteOptions::default(),
        )
        .unwrap();
        let mut d = w.demo().unwrap();
        let t = 2;
        d.write("actions", &[t, 7], &vec![0.0f64; t * 7]).unwrap();
        d.write(
            "obs/agentview_image",
            &[t, 80, 100, 3],
            &vec![200u8; t * 80 * 100 * 3],
        )
        .unwrap();
        d.write(
            "obs/agentview_depth",
            &[t, 40, 50, 1],
            &vec![1000u16; t * 40 * 50],
        )
        .unwrap();
        let c = down_camera();
        if calibrated {
            let k: Vec<f64> = (0..t).flat_map(|_| c.k.to_vec()).collect();
            let m: Vec<f64> = (0..t).flat_map(|_| c.world_from_camera.to_vec()).collect();
            d.write("obs/agentview_intrinsics", &[t, 9], &k).unwrap();
            d.write("obs/agentview_world_from_camera", &[t, 16], &m)
                .unwrap();
        }
        d.finish().unwrap();
        w.finish().unwrap();
        path
    }

    #[test]
    fn a_demo_is_read_at_its_depth_size_and_depth_without_calibration_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let ds = Dataset::open(depth_file(dir.path(), true)).unwrap();
        let cams = ["agentview".to_string()];
        let demo = read_demo(&ds, 0, &cams, true).unwrap();
        assert_eq!(demo.frames(), 2);
        let views = demo.views(1);
        assert_eq!(views.len(), 1);
        let cam = views[0].camera;
        assert_eq!((cam.width, cam.height), (50, 40));
        assert_eq!(cam.k[0], 50.0, "f scaled with the image");
        let cloud = unproject_views(&views).unwrap();
        assert_eq!(cloud.len(), 50 * 40);
        // The floor spans the same metres (±0.5 m) at half the pixels: the outer pixel
        // centres at ±0.49 m (±0.495 at the full size).
        let xs = &cloud.x_m;
        let (lo, hi) = xs
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
        assert!(
            (lo + 0.49).abs() < 1e-5 && (hi - 0.49).abs() < 1e-5,
            "{lo} {hi}"
        );
        assert!(cloud
            .rgb
            .iter()
            .all(|c| (c[0] - 200.0 / 255.0).abs() < 1e-6));

        let bare = Dataset::open(depth_file(dir.path(), false)).unwrap();
        let err = read_demo(&bare, 0, &cams, false).err().unwrap().to_string();
        assert!(
            err.contains("obs/agentview_intrinsics") && err.contains("calibration"),
            "{err}"
        );
        let err = read_demo(&ds, 0, &["robot0_eye_in_hand".to_string()], false)
            .err()
            .unwrap()
            .to_string();
        assert!(
            err.contains("robot0_eye_in_hand_depth") && err.contains("--depth"),
            "{err}"
        );
    }
}
