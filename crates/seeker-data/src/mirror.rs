//! MirrorAug's geometry (MirrorDuo; the Seeker authors' `mirror_augmentation.py`): a training
//! sample is flipped left–right, and its proprioception and absolute action are reflected in
//! the same mirror, so that the flipped image and the reflected robot are one consistent
//! scene.
//!
//! The mirror is a frame `world_from_mirror = (R, f)`; the authors' sits at
//! `f = (−0.1, 0, 1.0)` with `R = [[0,1,0],[1,0,0],[0,0,−1]]`. In it a pose `(p, R_w)` is
//! `(Rᵀ(p − f), Rᵀ R_w)`, and the reflection is `x → −x` for positions and `E · R_m · E`,
//! `E = diag(−1, 1, 1)`, for rotations; the gripper is unchanged. Mapped back to the world
//! this is `p' = f + R E Rᵀ (p − f)` and `R_w' = (R E Rᵀ) R_w E`: with the authors' frame,
//! `y → −y` about the plane `y = 0` that the robot base and the agentview camera sit in.
//!
//! The image flip only equals this reflection for a camera that the mirror maps onto itself
//! with its image mirrored; [`MirrorFrame::check_camera`] measures that before training.

use crate::camera::Camera;
use crate::error::{DataError, Result};
use crate::rotation::Mat3;

/// `world_from_mirror`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MirrorFrame {
    /// Origin of the mirror frame in the world (m).
    pub pos_m: [f64; 3],
    /// Rotation, row-major: columns are the mirror frame's axes in the world.
    pub rot: Mat3,
}

impl Default for MirrorFrame {
    /// The authors' frame (`method/mirroraug.yaml`).
    fn default() -> Self {
        MirrorFrame {
            pos_m: [-0.1, 0.0, 1.0],
            rot: [[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]],
        }
    }
}

/// The largest pixel error [`MirrorFrame::check_camera`] accepts.
pub const CAMERA_TOLERANCE_PX: f64 = 1.5;

const E: [f64; 3] = [-1.0, 1.0, 1.0];

fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    out
}

fn transpose(a: &Mat3) -> Mat3 {
    let mut out = [[0.0; 3]; 3];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = a[j][i];
        }
    }
    out
}

fn mat_vec(a: &Mat3, v: [f64; 3]) -> [f64; 3] {
    [0, 1, 2].map(|i| (0..3).map(|k| a[i][k] * v[k]).sum())
}

/// The Hamilton product `a ⊗ b` of `(x, y, z, w)` quaternions.
fn hamilton(a: [f64; 4], b: [f64; 4]) -> [f64; 4] {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// `E · m · E`.
fn reflect_matrix(m: &Mat3) -> Mat3 {
    let mut out = *m;
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v *= E[i] * E[j];
        }
    }
    out
}

impl MirrorFrame {
    /// Refuses a rotation that is not orthonormal (to 1e-6) or a position that is not finite.
    pub fn new(pos_m: [f64; 3], rot: Mat3) -> Result<Self> {
        let rrt = mat_mul(&rot, &transpose(&rot));
        let off = (0..3)
            .flat_map(|i| (0..3).map(move |j| (i, j)))
            .map(|(i, j)| (rrt[i][j] - if i == j { 1.0 } else { 0.0 }).abs())
            .fold(0.0f64, f64::max);
        if off.is_nan() || off >= 1e-6 || !pos_m.iter().all(|v| v.is_finite()) {
            return Err(DataError::Invalid(format!(
                "mirror frame: rotation {rot:?} is not orthonormal (|R Rᵀ − I| = {off:.2e}) or position {pos_m:?} is not finite"
            )));
        }
        Ok(MirrorFrame { pos_m, rot })
    }

    /// A world position in the mirror frame: `Rᵀ (p − f)`.
    pub fn to_mirror(&self, p_world: [f64; 3]) -> [f64; 3] {
        let d = [0, 1, 2].map(|i| p_world[i] - self.pos_m[i]);
        mat_vec(&transpose(&self.rot), d)
    }

    /// A mirror-frame position in the world: `f + R p`.
    pub fn to_world(&self, p_mirror: [f64; 3]) -> [f64; 3] {
        let r = mat_vec(&self.rot, p_mirror);
        [0, 1, 2].map(|i| r[i] + self.pos_m[i])
    }

    /// A world orientation in the mirror frame: `Rᵀ R_w`.
    pub fn rot_to_mirror(&self, r_world: &Mat3) -> Mat3 {
        mat_mul(&transpose(&self.rot), r_world)
    }

    /// A mirror-frame orientation in the world: `R R_m`.
    pub fn rot_to_world(&self, r_mirror: &Mat3) -> Mat3 {
        mat_mul(&self.rot, r_mirror)
    }

    /// The reflected world position: `to_world(E · to_mirror(p))`.
    pub fn reflect_pos(&self, p_world: [f64; 3]) -> [f64; 3] {
        let m = self.to_mirror(p_world);
        self.to_world([-m[0], m[1], m[2]])
    }

    /// The reflected world orientation: `rot_to_world(E · rot_to_mirror(R_w) · E)`.
    pub fn reflect_rot(&self, r_world: &Mat3) -> Mat3 {
        self.rot_to_world(&reflect_matrix(&self.rot_to_mirror(r_world)))
    }

    /// The reflected world orientation as a quaternion `(x, y, z, w)`: `R' = (R E Rᵀ) R_w E`
    /// is `R_n(π) R_w R_x(π)` with `n` the mirror's normal in the world (its first axis), so
    /// `q' = (n, 0) ⊗ q ⊗ (1, 0, 0, 0)`: linear in `q`, so a sequence of quaternions keeps
    /// its sign continuity.
    pub fn reflect_quat(&self, q: [f64; 4]) -> [f64; 4] {
        let n = [self.rot[0][0], self.rot[1][0], self.rot[2][0]];
        hamilton(hamilton([n[0], n[1], n[2], 0.0], q), [1.0, 0.0, 0.0, 0.0])
    }

    /// How far the horizontal image flip is from the reflection for `camera`: world points seen on a grid of pixels at several depths are reflected
    /// and projected again; each should land at `(width − u, v)`. Returns the largest error
    /// in pixels, or an error above [`CAMERA_TOLERANCE_PX`] naming the camera.
    pub fn check_camera(&self, camera: &Camera, name: &str) -> Result<f64> {
        let (width, height) = (camera.width, camera.height);
        let mut worst = 0.0f64;
        for depth in [0.5, 1.0, 1.5] {
            for gy in 1..8 {
                for gx in 1..8 {
                    let u = width as f64 * gx as f64 / 8.0;
                    let v = height as f64 * gy as f64 / 8.0;
                    let p = camera.unproject_world(u, v, depth);
                    let err = match camera.project(self.reflect_pos(p)) {
                        Some([u2, v2]) => {
                            ((u2 - (width as f64 - u)).powi(2) + (v2 - v).powi(2)).sqrt()
                        }
                        None => f64::INFINITY,
                    };
                    worst = worst.max(err);
                }
            }
        }
        if worst.is_nan() || worst > CAMERA_TOLERANCE_PX {
            return Err(DataError::Invalid(format!(
                "mirror frame at {:?} does not fit camera {name}: a flipped image is off the reflected scene by up to {worst:.1} px (at most {CAMERA_TOLERANCE_PX} px); give a mirror plane that contains the camera's optical axis and vertical",
                self.pos_m
            )));
        }
        Ok(worst)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rotation::{axis_angle_to_matrix, quat_xyzw_to_matrix};

    fn close(a: &[f64], b: &[f64], tol: f64) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < tol)
    }

    fn flat(m: &Mat3) -> Vec<f64> {
        m.iter().flatten().copied().collect()
    }

    #[test]
    fn the_authors_mirror_is_y_to_minus_y() {
        let f = MirrorFrame::default();
        assert!(close(
            &f.reflect_pos([0.3, 0.2, 0.9]),
            &[0.3, -0.2, 0.9],
            1e-12
        ));
        // In the mirror frame the reflection is x → −x.
        let m = f.to_mirror([0.3, 0.2, 0.9]);
        assert!(close(&m, &[0.2, 0.4, 0.1], 1e-12));
        assert!(close(&f.to_world(m), &[0.3, 0.2, 0.9], 1e-12));
        // R_w' = (R E Rᵀ) R_w E with R E Rᵀ = diag(1, −1, 1).
        let r = axis_angle_to_matrix([0.3, -0.7, 1.1]);
        let expect = {
            let mut out = r;
            for (i, row) in out.iter_mut().enumerate() {
                for (j, v) in row.iter_mut().enumerate() {
                    *v *= [1.0, -1.0, 1.0][i] * E[j];
                }
            }
            out
        };
        assert!(close(&flat(&f.reflect_rot(&r)), &flat(&expect), 1e-12));
    }

    #[test]
    fn mirroring_twice_is_the_identity_and_rotations_stay_proper() {
        let f =
            MirrorFrame::new([0.05, -0.02, 0.8], axis_angle_to_matrix([0.2, 0.1, -0.4])).unwrap();
        let p = [0.11, -0.27, 1.02];
        assert!(close(&f.reflect_pos(f.reflect_pos(p)), &p, 1e-12));
        let r = quat_xyzw_to_matrix([0.1, 0.9, -0.2, 0.3]);
        let rr = f.reflect_rot(&r);
        assert!(close(&flat(&f.reflect_rot(&rr)), &flat(&r), 1e-12));
        let det = rr[0][0] * (rr[1][1] * rr[2][2] - rr[1][2] * rr[2][1])
            - rr[0][1] * (rr[1][0] * rr[2][2] - rr[1][2] * rr[2][0])
            + rr[0][2] * (rr[1][0] * rr[2][1] - rr[1][1] * rr[2][0]);
        assert!((det - 1.0).abs() < 1e-12, "{det}");
        // Distances are kept: a reflection is an isometry.
        let q = [0.4, 0.3, 0.9];
        let d = |a: [f64; 3], b: [f64; 3]| (0..3).map(|i| (a[i] - b[i]).powi(2)).sum::<f64>();
        assert!((d(p, q) - d(f.reflect_pos(p), f.reflect_pos(q))).abs() < 1e-12);
    }

    #[test]
    fn the_quaternion_reflection_is_the_matrix_one() {
        for f in [
            MirrorFrame::default(),
            MirrorFrame::new([0.1, 0.2, 0.3], axis_angle_to_matrix([0.4, -0.3, 0.9])).unwrap(),
        ] {
            for q in [
                [0.1, 0.9, -0.2, 0.3],
                [1.0, 0.0, 0.0, 0.0],
                [0.0, 0.0, 0.38, 0.92],
            ] {
                let n = (q.iter().map(|v: &f64| v * v).sum::<f64>()).sqrt();
                let q = q.map(|v| v / n);
                let by_quat = quat_xyzw_to_matrix(f.reflect_quat(q));
                let by_matrix = f.reflect_rot(&quat_xyzw_to_matrix(q));
                assert!(close(&flat(&by_quat), &flat(&by_matrix), 1e-12), "{q:?}");
                // Twice: the same rotation (q or −q).
                let back = f.reflect_quat(f.reflect_quat(q));
                let dot: f64 = back.iter().zip(&q).map(|(a, b)| a * b).sum();
                assert!((dot.abs() - 1.0).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn a_skewed_rotation_is_refused() {
        assert!(MirrorFrame::new(
            [0.0; 3],
            [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        )
        .is_err());
    }

    /// robosuite's agentview: at (0.5, 0, 1.35), looking back at the robot and down.
    fn agentview() -> Camera {
        // OpenCV axes in the world: z forward (towards −x, tilted down), x right (+y: the
        // camera faces −x), y = z × x down.
        let (s, c) = (0.6f64.sin(), 0.6f64.cos());
        let z = [-c, 0.0, -s];
        let x = [0.0, 1.0, 0.0];
        let y = [
            z[1] * x[2] - z[2] * x[1],
            z[2] * x[0] - z[0] * x[2],
            z[0] * x[1] - z[1] * x[0],
        ];
        let t = [0.5, 0.0, 1.35];
        let m = [
            x[0], y[0], z[0], t[0], x[1], y[1], z[1], t[1], x[2], y[2], z[2], t[2], 0.0, 0.0, 0.0,
            1.0,
        ];
        Camera {
            k: [200.0, 0.0, 120.0, 0.0, 200.0, 120.0, 0.0, 0.0, 1.0],
            world_from_camera: m,
            width: 240,
            height: 240,
        }
    }

    #[test]
    fn the_flip_fits_a_camera_in_the_mirror_plane_and_not_one_beside_it() {
        let f = MirrorFrame::default();
        let cam = agentview();
        let err = f.check_camera(&cam, "agentview").unwrap();
        assert!(err < 1e-6, "{err}");
        // The same camera moved 10 cm sideways sees the mirrored scene shifted.
        let mut off = cam;
        off.world_from_camera[7] = 0.1;
        let e = f.check_camera(&off, "agentview").unwrap_err().to_string();
        assert!(e.contains("does not fit camera agentview"), "{e}");
    }
}
