//! Frame and angle conventions shared by every part of trackfuse.
//!
//! Frames (see `docs/conventions.md`): g = local geographic East-North-Up,
//! b = AHRS body right-forward-up, t = target board, n = tracker frame.
//! `C_a^b` maps coordinates in frame a to frame b: `v^b = C_a^b v^a`.
//!
//! Everything here is pure and allocation-free; angles are radians unless a
//! name says `_deg`.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};

/// The eq. 7 attitude angles of the AHRS body relative to g, in radians.
///
/// `heading` is clockwise from north (pi/2: the body y axis points east),
/// `pitch` nose-up positive, `roll` about the body y axis.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Euler {
    pub heading: f64,
    pub pitch: f64,
    pub roll: f64,
}

impl Euler {
    pub fn new(heading: f64, pitch: f64, roll: f64) -> Self {
        Self {
            heading,
            pitch,
            roll,
        }
    }

    pub fn from_deg(heading_deg: f64, pitch_deg: f64, roll_deg: f64) -> Self {
        Self::new(
            heading_deg.to_radians(),
            pitch_deg.to_radians(),
            roll_deg.to_radians(),
        )
    }

    /// Heading in [0, 360), pitch and roll in degrees: the form written to files.
    pub fn to_deg(self) -> [f64; 3] {
        [
            heading_deg_0_360(self.heading),
            self.pitch.to_degrees(),
            self.roll.to_degrees(),
        ]
    }

    /// `C_g^b` of eq. 7: `R_y(roll) * R_x(pitch) * R_z(heading)`.
    pub fn c_g_b(self) -> Matrix3<f64> {
        let (sp, cp) = self.heading.sin_cos();
        let (st, ct) = self.pitch.sin_cos();
        let (sg, cg) = self.roll.sin_cos();
        // Expanded product, so the hot path does no matrix multiplication.
        Matrix3::new(
            cg * cp + sg * st * sp,
            -cg * sp + sg * st * cp,
            -sg * ct,
            ct * sp,
            ct * cp,
            st,
            sg * cp - cg * st * sp,
            -sg * sp - cg * st * cp,
            cg * ct,
        )
    }

    /// `C_b^g = (C_g^b)^T`.
    pub fn c_b_g(self) -> Matrix3<f64> {
        self.c_g_b().transpose()
    }

    /// The eq. 7 angles of a body-to-geographic matrix `C_b^g`.
    ///
    /// Pitch is in [-pi/2, pi/2], heading and roll in (-pi, pi]. At pitch
    /// +-90 deg heading and roll are not separable; roll is then set to 0.
    pub fn from_c_b_g(c_b_g: &Matrix3<f64>) -> Self {
        // C_g^b = C_b^g^T, so C_g^b[(i, j)] = c_b_g[(j, i)].
        let g = |i: usize, j: usize| c_b_g[(j, i)];
        let pitch = g(1, 2).clamp(-1.0, 1.0).asin();
        let horizontal = g(1, 0).hypot(g(1, 1));
        if horizontal < 1e-12 {
            // Gimbal lock: the body y axis is vertical. Put the whole rotation
            // about the vertical into heading.
            let heading = (-g(0, 1)).atan2(g(0, 0));
            return Self::new(heading, pitch, 0.0);
        }
        let heading = g(1, 0).atan2(g(1, 1));
        let roll = (-g(0, 2)).atan2(g(2, 2));
        Self::new(heading, pitch, roll)
    }
}

/// Heading in degrees, normalised to [0, 360).
pub fn heading_deg_0_360(heading: f64) -> f64 {
    let d = heading.to_degrees().rem_euclid(360.0);
    // rem_euclid can return 360.0 for tiny negative inputs through rounding.
    if d >= 360.0 { 0.0 } else { d }
}

/// `R_x(a)` of eq. 7 (a passive rotation about x).
pub fn r_x(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, s, 0.0, -s, c)
}

/// `R_y(a)` of eq. 7.
pub fn r_y(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, 0.0, -s, 0.0, 1.0, 0.0, s, 0.0, c)
}

/// `R_z(a)` of eq. 7.
pub fn r_z(a: f64) -> Matrix3<f64> {
    let (s, c) = a.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Euler angles of `C_g^n` as the paper's Table 2 reports them, radians.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Table2Angles {
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
}

impl Table2Angles {
    /// The Table 2 rule (1-based `C_ij`): yaw = atan2(-C21, C22),
    /// pitch = -asin(C23), roll = atan2(C13, C33). It is applied to the
    /// matrix as given, so it also reproduces the paper's slightly
    /// non-orthogonal matrices.
    pub fn from_c_g_n(c: &Matrix3<f64>) -> Self {
        Self {
            yaw: (-c[(1, 0)]).atan2(c[(1, 1)]),
            pitch: -(c[(1, 2)].clamp(-1.0, 1.0)).asin(),
            roll: c[(0, 2)].atan2(c[(2, 2)]),
        }
    }

    /// The rotation whose Table 2 angles these are: the eq. 7 matrix of the
    /// negated angles, `R_y(-roll) R_x(-pitch) R_z(-yaw)`.
    pub fn c_g_n(self) -> Matrix3<f64> {
        Euler::new(-self.yaw, -self.pitch, -self.roll).c_g_b()
    }

    pub fn to_deg(self) -> [f64; 3] {
        [
            self.yaw.to_degrees(),
            self.pitch.to_degrees(),
            self.roll.to_degrees(),
        ]
    }
}

/// A proper rotation nearest (in the Frobenius norm) to a 3x3 matrix, and how
/// far the input was from orthogonal.
#[derive(Debug, Clone, Copy)]
pub struct NearestRotation {
    pub rotation: Matrix3<f64>,
    /// Largest deviation of a singular value from 1: 0 for a rotation,
    /// about the relative stretch or shrink of the worst axis otherwise.
    pub orthogonality_residual: f64,
    /// Whether the input had a negative determinant (a reflection), in which
    /// case the rotation is the nearest proper one, not the nearest orthogonal.
    pub was_reflection: bool,
}

/// Projects `m` onto SO(3) by the SVD (polar decomposition):
/// `m = U S V^T`, `R = U diag(1, 1, det(U V^T)) V^T`.
pub fn nearest_rotation(m: &Matrix3<f64>) -> NearestRotation {
    let svd = m.svd(true, true);
    let u = svd.u.expect("SVD with u requested");
    let v_t = svd.v_t.expect("SVD with v_t requested");
    let s = svd.singular_values;
    let d = (u * v_t).determinant().signum();
    // nalgebra sorts singular values in descending order; flip the axis of
    // the smallest one when the input is a reflection.
    let (imin, _) = s.argmin();
    let mut diag = Vector3::new(1.0, 1.0, 1.0);
    diag[imin] = d;
    let rotation = u * Matrix3::from_diagonal(&diag) * v_t;
    let orthogonality_residual = s.iter().map(|&x| (x - 1.0).abs()).fold(0.0, f64::max);
    NearestRotation {
        rotation,
        orthogonality_residual,
        was_reflection: d < 0.0,
    }
}

/// Largest absolute entry of `m^T m - I`: a cheap orthonormality check.
pub fn orthonormality_error(m: &Matrix3<f64>) -> f64 {
    (m.transpose() * m - Matrix3::identity()).amax()
}

/// Rotation angle (radians) of `a^T b`: the angle between two rotations.
pub fn rotation_angle_between(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let r = a.transpose() * b;
    // Use both the trace and the skew part, so small angles stay accurate.
    let skew = Vector3::new(
        r[(2, 1)] - r[(1, 2)],
        r[(0, 2)] - r[(2, 0)],
        r[(1, 0)] - r[(0, 1)],
    );
    (0.5 * skew.norm()).atan2(0.5 * (r.trace() - 1.0))
}

/// Hamilton unit quaternion (scalar first) of a rotation matrix `C_b^n`: it
/// rotates b coordinates into n.
///
/// Closed form (Shepperd's method: the largest of the four diagonal
/// combinations picks the stable branch), so no input can make it iterate
/// or allocate. The input must be a rotation, as every attitude here is.
pub fn quaternion_from_matrix(m: &Matrix3<f64>) -> UnitQuaternion<f64> {
    let (m00, m11, m22) = (m[(0, 0)], m[(1, 1)], m[(2, 2)]);
    let trace = m00 + m11 + m22;
    let (w, x, y, z) = if trace > 0.0 {
        let s = 2.0 * (trace + 1.0).sqrt();
        (
            0.25 * s,
            (m[(2, 1)] - m[(1, 2)]) / s,
            (m[(0, 2)] - m[(2, 0)]) / s,
            (m[(1, 0)] - m[(0, 1)]) / s,
        )
    } else if m00 > m11 && m00 > m22 {
        let s = 2.0 * (1.0 + m00 - m11 - m22).sqrt();
        (
            (m[(2, 1)] - m[(1, 2)]) / s,
            0.25 * s,
            (m[(0, 1)] + m[(1, 0)]) / s,
            (m[(0, 2)] + m[(2, 0)]) / s,
        )
    } else if m11 > m22 {
        let s = 2.0 * (1.0 + m11 - m00 - m22).sqrt();
        (
            (m[(0, 2)] - m[(2, 0)]) / s,
            (m[(0, 1)] + m[(1, 0)]) / s,
            0.25 * s,
            (m[(1, 2)] + m[(2, 1)]) / s,
        )
    } else {
        let s = 2.0 * (1.0 + m22 - m00 - m11).sqrt();
        (
            (m[(1, 0)] - m[(0, 1)]) / s,
            (m[(0, 2)] + m[(2, 0)]) / s,
            (m[(1, 2)] + m[(2, 1)]) / s,
            0.25 * s,
        )
    };
    UnitQuaternion::new_normalize(Quaternion::new(w, x, y, z))
}

/// Skew-symmetric cross-product matrix: `skew(a) * b = a x b`.
pub fn skew(a: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -a.z, a.y, a.z, 0.0, -a.x, -a.y, a.x, 0.0)
}

/// Table 2 of the source paper as printed: the twelve C_g^n matrices (by
/// rows, slightly non-orthogonal as measured) and the Euler angles printed
/// beside them (yaw, pitch, roll, degrees). Reference data: the unit tests
/// and the calibration tests reproduce the angles and Table 3 from it.
pub const PAPER_TABLE2: [([[f64; 3]; 3], [f64; 3]); 12] = [
    (
        [
            [0.757416, -0.651733, 0.024910],
            [0.654029, 0.758383, 0.001283],
            [-0.019009, 0.021026, 1.000554],
        ],
        [-40.7747, -0.0735, 1.4261],
    ),
    (
        [
            [0.757119, -0.651896, 0.026083],
            [0.652924, 0.757371, 0.001478],
            [-0.018271, 0.021079, 0.998987],
        ],
        [-40.7643, -0.0846, 1.4956],
    ),
    (
        [
            [0.757974, -0.652143, 0.027562],
            [0.653540, 0.756935, 0.001680],
            [-0.018103, 0.020992, 0.999910],
        ],
        [-40.8075, -0.0963, 1.5789],
    ),
    (
        [
            [0.757985, -0.652466, 0.029978],
            [0.653212, 0.756744, 0.001483],
            [-0.018677, 0.021310, 0.999823],
        ],
        [-40.8003, -0.0850, 1.7174],
    ),
    (
        [
            [0.757841, -0.652721, 0.031622],
            [0.652559, 0.757139, 0.000458],
            [-0.018629, 0.021459, 0.999799],
        ],
        [-40.7572, -0.0262, 1.8116],
    ),
    (
        [
            [0.757423, -0.653157, 0.032481],
            [0.652142, 0.757245, -0.000785],
            [-0.018384, 0.021155, 0.999613],
        ],
        [-40.7352, 0.0450, 1.8611],
    ),
    (
        [
            [0.756933, -0.653137, 0.033510],
            [0.652297, 0.757797, -0.002553],
            [-0.018496, 0.021436, 0.999777],
        ],
        [-40.7212, 0.1463, 1.9197],
    ),
    (
        [
            [0.756674, -0.653063, 0.033942],
            [0.652569, 0.757712, -0.004342],
            [-0.018640, 0.021584, 0.999661],
        ],
        [-40.7362, 0.2488, 1.9446],
    ),
    (
        [
            [0.756116, -0.653025, 0.033457],
            [0.652366, 0.757399, -0.005652],
            [-0.018815, 0.021140, 0.998846],
        ],
        [-40.7391, 0.3238, 1.9184],
    ),
    (
        [
            [0.756837, -0.652028, 0.031902],
            [0.653875, 0.757977, -0.007708],
            [-0.017988, 0.021068, 1.000151],
        ],
        [-40.7830, 0.4416, 1.8270],
    ),
    (
        [
            [0.756666, -0.651712, 0.030546],
            [0.653309, 0.757593, -0.008838],
            [-0.018008, 0.020953, 0.999132],
        ],
        [-40.7728, 0.5064, 1.7511],
    ),
    (
        [
            [0.756969, -0.651890, 0.029360],
            [0.653830, 0.757152, -0.009041],
            [-0.017475, 0.020421, 0.999472],
        ],
        [-40.8119, 0.5180, 1.6826],
    ),
];

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn close(a: &Matrix3<f64>, b: &Matrix3<f64>, tol: f64) -> bool {
        (a - b).amax() <= tol
    }

    #[test]
    fn eq7_is_the_product_of_the_three_elementary_rotations() {
        let e = Euler::from_deg(37.0, -12.0, 71.0);
        let product = r_y(e.roll) * r_x(e.pitch) * r_z(e.heading);
        assert!(close(&e.c_g_b(), &product, 1e-15));
    }

    #[test]
    fn heading_is_clockwise_from_north() {
        // Heading 90 deg, level: the body y (forward) axis points east.
        let c_b_g = Euler::from_deg(90.0, 0.0, 0.0).c_b_g();
        let forward_in_g = c_b_g * Vector3::y();
        assert!((forward_in_g - Vector3::x()).norm() < 1e-15);
        // Pitch up: forward axis gains an up component.
        let c_b_g = Euler::from_deg(0.0, 10.0, 0.0).c_b_g();
        assert!((c_b_g * Vector3::y()).z > 0.17);
        // Roll 10 deg: the right (x) axis dips down.
        let c_b_g = Euler::from_deg(0.0, 0.0, 10.0).c_b_g();
        assert!((c_b_g * Vector3::x()).z < -0.17);
    }

    #[test]
    fn level_body_at_rest_measures_plus_g_up() {
        let e = Euler::from_deg(123.0, 0.0, 0.0);
        let f_b = e.c_g_b() * Vector3::new(0.0, 0.0, 9.8);
        assert!((f_b - Vector3::new(0.0, 0.0, 9.8)).norm() < 1e-12);
    }

    #[test]
    fn gimbal_lock_round_trips_the_matrix() {
        let e = Euler::from_deg(30.0, 90.0, 20.0);
        let back = Euler::from_c_b_g(&e.c_b_g());
        assert!(close(&back.c_b_g(), &e.c_b_g(), 1e-7));
    }

    #[test]
    fn heading_normalisation() {
        assert_eq!(heading_deg_0_360(-1e-18), 0.0);
        assert!((heading_deg_0_360((-90.0f64).to_radians()) - 270.0).abs() < 1e-12);
        assert!(heading_deg_0_360(std::f64::consts::TAU) < 1e-9);
    }

    fn table2_matrix(rows: &[[f64; 3]; 3]) -> Matrix3<f64> {
        Matrix3::from_fn(|i, j| rows[i][j])
    }

    #[test]
    fn table2_rule_reproduces_all_twelve_rows() {
        for (k, (rows, printed)) in PAPER_TABLE2.iter().enumerate() {
            let angles = Table2Angles::from_c_g_n(&table2_matrix(rows)).to_deg();
            for a in 0..3 {
                assert!(
                    (angles[a] - printed[a]).abs() <= 5e-4,
                    "row {} angle {a}: computed {} printed {}",
                    k + 1,
                    angles[a],
                    printed[a]
                );
            }
        }
    }

    #[test]
    fn table3_statistics_from_the_table2_angles() {
        let angles: Vec<[f64; 3]> = PAPER_TABLE2
            .iter()
            .map(|(rows, _)| Table2Angles::from_c_g_n(&table2_matrix(rows)).to_deg())
            .collect();
        let n = angles.len() as f64;
        let stat = |a: usize| {
            let mean = angles.iter().map(|x| x[a]).sum::<f64>() / n;
            let ss = angles.iter().map(|x| (x[a] - mean).powi(2)).sum::<f64>();
            let max = angles.iter().map(|x| x[a]).fold(f64::MIN, f64::max);
            let min = angles.iter().map(|x| x[a]).fold(f64::MAX, f64::min);
            (mean, (ss / n).sqrt(), (ss / (n - 1.0)).sqrt(), max, min)
        };
        let (yaw, pitch, roll) = (stat(0), stat(1), stat(2));
        // Table 3: means; yaw and pitch deviations are population deviations,
        // roll's a sample deviation (the paper mixes them).
        assert!((yaw.0 - -40.767).abs() < 5e-4, "yaw mean {}", yaw.0);
        assert!((pitch.0 - 0.155).abs() < 5e-4, "pitch mean {}", pitch.0);
        assert!((roll.0 - 1.745).abs() < 5e-4, "roll mean {}", roll.0);
        assert!((yaw.1 - 0.029).abs() < 5e-4, "yaw sd {}", yaw.1);
        assert!((pitch.1 - 0.233).abs() < 5e-4, "pitch sd {}", pitch.1);
        assert!((roll.2 - 0.171).abs() < 5e-4, "roll sd {}", roll.2);
        // Max and min columns.
        assert!((yaw.3 - -40.7212).abs() < 5e-4 && (yaw.4 - -40.8119).abs() < 5e-4);
        assert!((pitch.3 - 0.5180).abs() < 5e-4 && (pitch.4 - -0.0963).abs() < 5e-4);
        assert!((roll.3 - 1.9446).abs() < 5e-4 && (roll.4 - 1.4261).abs() < 5e-4);
    }

    #[test]
    fn table2_matrices_are_measurably_non_orthogonal() {
        for (rows, _) in PAPER_TABLE2.iter() {
            let m = table2_matrix(rows);
            let nr = nearest_rotation(&m);
            assert!(nr.orthogonality_residual > 1e-4 && nr.orthogonality_residual < 1e-2);
            assert!(orthonormality_error(&nr.rotation) < 1e-12);
            assert!((nr.rotation.determinant() - 1.0).abs() < 1e-12);
            // Projection moves the Table 2 angles by less than the spread.
            let a = Table2Angles::from_c_g_n(&m);
            let b = Table2Angles::from_c_g_n(&nr.rotation);
            assert!((a.yaw - b.yaw).abs().to_degrees() < 0.3);
        }
    }

    #[test]
    fn quaternion_every_branch() {
        // Half turns about each axis exercise the three non-trace branches.
        let v = Vector3::new(0.3, -1.2, 2.0);
        for c in [
            r_x(3.1),
            r_y(3.1),
            r_z(3.1),
            r_x(0.2),
            r_x(std::f64::consts::PI),
        ] {
            let q = quaternion_from_matrix(&c);
            assert!((q * v - c * v).norm() < 1e-12, "{c}");
            assert!((q.norm() - 1.0).abs() < 1e-15);
        }
    }

    #[test]
    fn nearest_rotation_of_a_reflection_is_proper() {
        let m = Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
        let nr = nearest_rotation(&m);
        assert!(nr.was_reflection);
        assert!((nr.rotation.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn rotation_angle_between_small_and_large() {
        let a = Euler::from_deg(10.0, 0.0, 0.0).c_g_b();
        let b = Euler::from_deg(10.0 + 1e-6, 0.0, 0.0).c_g_b();
        assert!((rotation_angle_between(&a, &b) - 1e-6f64.to_radians()).abs() < 1e-15);
        let c = Euler::from_deg(190.0, 0.0, 0.0).c_g_b();
        assert!((rotation_angle_between(&a, &c) - std::f64::consts::PI).abs() < 1e-9);
    }

    fn euler_strategy() -> impl Strategy<Value = Euler> {
        (-179.9f64..180.0, -89.0f64..89.0, -179.9f64..180.0)
            .prop_map(|(h, p, r)| Euler::from_deg(h, p, r))
    }

    proptest! {
        #[test]
        fn eq7_matrix_is_a_proper_rotation(e in euler_strategy()) {
            let c = e.c_g_b();
            prop_assert!(orthonormality_error(&c) < 1e-14);
            prop_assert!((c.determinant() - 1.0).abs() < 1e-14);
        }

        #[test]
        fn euler_round_trip(e in euler_strategy()) {
            let back = Euler::from_c_b_g(&e.c_b_g());
            prop_assert!(close(&back.c_b_g(), &e.c_b_g(), 1e-12));
            prop_assert!((back.pitch - e.pitch).abs() < 1e-9);
        }

        #[test]
        fn table2_round_trip(yaw in -179.0f64..179.0, pitch in -89.0f64..89.0, roll in -179.0f64..179.0) {
            let a = Table2Angles { yaw: yaw.to_radians(), pitch: pitch.to_radians(), roll: roll.to_radians() };
            let back = Table2Angles::from_c_g_n(&a.c_g_n());
            prop_assert!((back.yaw - a.yaw).abs() < 1e-9);
            prop_assert!((back.pitch - a.pitch).abs() < 1e-9);
            prop_assert!((back.roll - a.roll).abs() < 1e-9);
        }

        #[test]
        fn quaternion_matches_matrix(e in prop_oneof![euler_strategy(), (prop::sample::select(vec![180.0f64, -179.9, 90.0]), -1.0f64..1.0, prop::sample::select(vec![180.0f64, 0.0, 179.5])).prop_map(|(h, p, r)| Euler::from_deg(h, p, r))], v in prop::array::uniform3(-10.0f64..10.0)) {
            let c = e.c_b_g();
            let q = quaternion_from_matrix(&c);
            let v = Vector3::from(v);
            prop_assert!((q * v - c * v).norm() < 1e-9);
        }

        #[test]
        fn nearest_rotation_recovers_a_perturbed_rotation(e in euler_strategy(), noise in prop::array::uniform9(-1e-3f64..1e-3)) {
            let r = e.c_g_b();
            let m = r + Matrix3::from_column_slice(&noise);
            let nr = nearest_rotation(&m);
            prop_assert!(orthonormality_error(&nr.rotation) < 1e-12);
            prop_assert!((nr.rotation.determinant() - 1.0).abs() < 1e-12);
            prop_assert!(rotation_angle_between(&nr.rotation, &r) < 3e-3);
        }
    }
}
