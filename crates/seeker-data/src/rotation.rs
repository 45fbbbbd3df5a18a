//! Rotations as robomimic and Diffusion Policy store and learn them: unit quaternions in
//! robosuite's `(x, y, z, w)` order, axis-angle vectors (the OSC controller's absolute
//! orientation goal), and the continuous 6-D representation (Zhou et al. 2019) that
//! Diffusion Policy trains absolute actions in, which is pytorch3d's `matrix_to_rotation_6d`:
//! the first two **rows** of the rotation matrix.
//!
//! Matrices are row-major `[[f64; 3]; 3]`.

pub type Mat3 = [[f64; 3]; 3];

/// Rotation matrix of a quaternion `(x, y, z, w)`; it is normalised first. A zero or
/// non-finite quaternion is refused by the caller's reader, not here: this returns NaN then.
pub fn quat_xyzw_to_matrix(q: [f64; 4]) -> Mat3 {
    let n = (q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]).sqrt();
    let [x, y, z, w] = q.map(|v| v / n);
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// Rotation matrix of an axis-angle vector (Rodrigues); the zero vector is the identity.
pub fn axis_angle_to_matrix(v: [f64; 3]) -> Mat3 {
    let theta = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if theta < 1e-12 {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let [x, y, z] = v.map(|c| c / theta);
    let (s, c) = theta.sin_cos();
    let t = 1.0 - c;
    [
        [t * x * x + c, t * x * y - s * z, t * x * z + s * y],
        [t * x * y + s * z, t * y * y + c, t * y * z - s * x],
        [t * x * z - s * y, t * y * z + s * x, t * z * z + c],
    ]
}

/// Axis-angle vector of a rotation matrix, angle in [0, π].
pub fn matrix_to_axis_angle(m: &Mat3) -> [f64; 3] {
    let cos = ((m[0][0] + m[1][1] + m[2][2] - 1.0) / 2.0).clamp(-1.0, 1.0);
    let theta = cos.acos();
    if theta < 1e-9 {
        return [0.0; 3];
    }
    if std::f64::consts::PI - theta < 1e-3 {
        // Near π the antisymmetric part carries too few digits: the axis comes from the
        // symmetric part, n nᵀ = ((M + Mᵀ)/2 − cos θ I) / (1 − cos θ), up to a sign that the
        // antisymmetric part (2 sin θ n) still decides.
        let nn = |i: usize, j: usize| {
            ((m[i][j] + m[j][i]) / 2.0 - if i == j { cos } else { 0.0 }) / (1.0 - cos)
        };
        let k = (0..3)
            .max_by(|&a, &b| nn(a, a).total_cmp(&nn(b, b)))
            .unwrap_or(0);
        let mut n = [nn(0, k), nn(1, k), nn(2, k)];
        let norm = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        n = n.map(|c| c / norm);
        let anti = [m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]];
        if n[0] * anti[0] + n[1] * anti[1] + n[2] * anti[2] < 0.0 {
            n = n.map(|c| -c);
        }
        return n.map(|c| c * theta);
    }
    let s = 2.0 * theta.sin();
    [
        (m[2][1] - m[1][2]) / s * theta,
        (m[0][2] - m[2][0]) / s * theta,
        (m[1][0] - m[0][1]) / s * theta,
    ]
}

/// The 6-D representation: the first two rows of `m`, `[m00, m01, m02, m10, m11, m12]`.
pub fn matrix_to_rotation_6d(m: &Mat3) -> [f64; 6] {
    [m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2]]
}

/// The rotation matrix nearest a (predicted) 6-D vector: Gram–Schmidt on its two rows, the
/// third their cross product (pytorch3d's `rotation_6d_to_matrix`). Rows that are zero or
/// parallel give NaN, which a caller driving a robot must refuse.
pub fn rotation_6d_to_matrix(r: &[f64; 6]) -> Mat3 {
    let norm = |v: [f64; 3]| {
        let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
        v.map(|c| c / n)
    };
    let b1 = norm([r[0], r[1], r[2]]);
    let a2 = [r[3], r[4], r[5]];
    let d = b1[0] * a2[0] + b1[1] * a2[1] + b1[2] * a2[2];
    let b2 = norm([a2[0] - d * b1[0], a2[1] - d * b1[1], a2[2] - d * b1[2]]);
    let b3 = [
        b1[1] * b2[2] - b1[2] * b2[1],
        b1[2] * b2[0] - b1[0] * b2[2],
        b1[0] * b2[1] - b1[1] * b2[0],
    ];
    [b1, b2, b3]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Mat3, b: &Mat3, tol: f64) -> bool {
        a.iter()
            .flatten()
            .zip(b.iter().flatten())
            .all(|(x, y)| (x - y).abs() < tol)
    }

    fn matmul(a: &Mat3, b: &Mat3) -> Mat3 {
        let mut out = [[0.0; 3]; 3];
        for (i, row) in out.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
            }
        }
        out
    }

    #[test]
    fn known_rotations() {
        // 90° about z: x → y.
        let rz = axis_angle_to_matrix([0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        assert!(close(
            &rz,
            &[[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]],
            1e-12
        ));
        let s = std::f64::consts::FRAC_1_SQRT_2;
        let q = quat_xyzw_to_matrix([0.0, 0.0, s, s]);
        assert!(
            close(&q, &rz, 1e-12),
            "the same rotation as a quaternion (x, y, z, w)"
        );
        // robosuite's Panda eef points down: 180° about x.
        let down = quat_xyzw_to_matrix([1.0, 0.0, 0.0, 0.0]);
        assert!(close(
            &down,
            &[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]],
            1e-12
        ));
        assert_eq!(
            matrix_to_rotation_6d(&rz),
            [rz[0][0], rz[0][1], rz[0][2], rz[1][0], rz[1][1], rz[1][2]]
        );
    }

    #[test]
    fn round_trips_including_angles_near_pi() {
        let vs = [
            [0.3, -0.2, 0.9],
            [0.0, 0.0, 0.0],
            // just below π, where the antisymmetric part carries few digits
            [std::f64::consts::PI - 2.6e-6, 0.0, 0.0],
            [0.0, -(std::f64::consts::PI - 1e-4), 0.01],
            [std::f64::consts::PI, 0.0, 0.0],
            [0.0, -2.0, 2.2],
            [1e-7, 0.0, 0.0],
        ];
        for v in vs {
            let m = axis_angle_to_matrix(v);
            assert!(close(
                &matmul(&m, &transpose(&m)),
                &axis_angle_to_matrix([0.0; 3]),
                1e-12
            ));
            let back = axis_angle_to_matrix(matrix_to_axis_angle(&m));
            assert!(close(&back, &m, 1e-6), "axis-angle {v:?}");
            let r6 = matrix_to_rotation_6d(&m);
            assert!(close(&rotation_6d_to_matrix(&r6), &m, 1e-12), "6-D {v:?}");
        }
        // A perturbed 6-D vector (what a network predicts) maps to a proper rotation.
        let m = rotation_6d_to_matrix(&[0.9, 0.1, -0.2, 0.05, 1.1, 0.3]);
        assert!(close(
            &matmul(&m, &transpose(&m)),
            &axis_angle_to_matrix([0.0; 3]),
            1e-12
        ));
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        assert!((det - 1.0).abs() < 1e-12);
    }

    fn transpose(m: &Mat3) -> Mat3 {
        let mut t = [[0.0; 3]; 3];
        for (i, row) in m.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                t[j][i] = *v;
            }
        }
        t
    }
}
