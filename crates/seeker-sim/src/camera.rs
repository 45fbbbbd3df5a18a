//! Pinhole projection of world points into a camera's upright image, and pixel boxes.
//!
//! The server sends each camera's `K` and `world_from_camera` (OpenCV axes: x right, y down,
//! z forward). A world point `p` lands at `(u, v) = (K · camera_from_world · p)` after the
//! perspective divide, `u` along columns and `v` along rows, row 0 at the top.

use seeker_data::image::BoxPx;

use crate::protocol::CameraFrame;

/// The box of something not in view: empty, at the origin.
pub const NO_BOX: BoxPx = BoxPx {
    x_min: 0.0,
    y_min: 0.0,
    x_max: 0.0,
    y_max: 0.0,
};

/// Calibration of one camera at one frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Row-major 3×3 intrinsics.
    pub k: [f64; 9],
    /// Row-major 4×4 rigid transform.
    pub world_from_camera: [f64; 16],
    pub width: usize,
    pub height: usize,
}

impl Camera {
    pub fn of(frame: &CameraFrame) -> Camera {
        Camera {
            k: frame.intrinsics,
            world_from_camera: frame.world_from_camera,
            width: frame.width,
            height: frame.height,
        }
    }

    /// Camera-frame coordinates of a world point.
    pub fn to_camera(&self, p: [f64; 3]) -> [f64; 3] {
        let m = &self.world_from_camera;
        // camera_from_world = [Rᵀ | -Rᵀ t]
        let d = [p[0] - m[3], p[1] - m[7], p[2] - m[11]];
        [
            m[0] * d[0] + m[4] * d[1] + m[8] * d[2],
            m[1] * d[0] + m[5] * d[1] + m[9] * d[2],
            m[2] * d[0] + m[6] * d[1] + m[10] * d[2],
        ]
    }

    /// Pixel `(u, v)` of a world point, or `None` behind the camera.
    pub fn project(&self, p: [f64; 3]) -> Option<[f64; 2]> {
        let c = self.to_camera(p);
        if c[2] <= 1e-6 {
            return None;
        }
        let k = &self.k;
        let x = k[0] * c[0] + k[1] * c[1] + k[2] * c[2];
        let y = k[3] * c[0] + k[4] * c[1] + k[5] * c[2];
        Some([x / c[2], y / c[2]])
    }

    /// The tight pixel box around the projected points, clipped to the image, and whether any
    /// of it is visible. An invisible object gets an empty box at its clamped position.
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

/// The smallest box holding both (the union of a held object and its target).
pub fn union(a: &BoxPx, b: &BoxPx) -> BoxPx {
    BoxPx {
        x_min: a.x_min.min(b.x_min),
        y_min: a.y_min.min(b.y_min),
        x_max: a.x_max.max(b.x_max),
        y_max: a.y_max.max(b.y_max),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera at (0, 0, 1) looking down the world's -z axis: camera x = world x,
    /// camera y = world -y, camera z = world -z.
    fn down_camera() -> Camera {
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
        let u = union(
            &BoxPx {
                x_min: 1.0,
                y_min: 5.0,
                x_max: 3.0,
                y_max: 6.0,
            },
            &BoxPx {
                x_min: 2.0,
                y_min: 0.0,
                x_max: 9.0,
                y_max: 1.0,
            },
        );
        assert_eq!((u.x_min, u.y_min, u.x_max, u.y_max), (1.0, 0.0, 9.0, 6.0));
    }
}
