//! The rotation group SO(3): exponential and logarithm maps and the right
//! Jacobian, as the Gauss-Newton refinement on SO(3) needs them.
//!
//! `exp(v)` is the active rotation by `|v|` radians about `v` (right-handed),
//! so `exp(v) * w` rotates the vector `w`; `log` is its inverse with the
//! angle in [0, pi].

use crate::conventions::skew;
use nalgebra::{Matrix3, Vector3};

/// Rodrigues' formula: the rotation matrix of the rotation vector `v`.
pub fn exp(v: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = v.norm_squared();
    let k = skew(v);
    let (a, b) = if theta2 < 1e-16 {
        // Taylor series: sin(t)/t and (1 - cos(t))/t^2.
        (1.0 - theta2 / 6.0, 0.5 - theta2 / 24.0)
    } else {
        let theta = theta2.sqrt();
        (theta.sin() / theta, (1.0 - theta.cos()) / theta2)
    };
    Matrix3::identity() + k * a + k * k * b
}

/// The rotation vector of a rotation matrix (angle in [0, pi]).
pub fn log(r: &Matrix3<f64>) -> Vector3<f64> {
    // w = sin(theta) * axis, c = cos(theta).
    let w = 0.5
        * Vector3::new(
            r[(2, 1)] - r[(1, 2)],
            r[(0, 2)] - r[(2, 0)],
            r[(1, 0)] - r[(0, 1)],
        );
    let c = 0.5 * (r.trace() - 1.0);
    let s = w.norm();
    let theta = s.atan2(c);
    if theta < 1e-6 {
        // theta / sin(theta) = 1 + theta^2 / 6 + ...
        return w * (1.0 + theta * theta / 6.0);
    }
    if c > -0.9 {
        return w * (theta / s);
    }
    // Near pi the skew part vanishes; take the axis from the symmetric part:
    // (R + R^T) / 2 = c I + (1 - c) a a^T.
    let sym = 0.5 * (r + r.transpose()) - Matrix3::identity() * c;
    let aat = sym / (1.0 - c);
    let (mut i, mut best) = (0, aat[(0, 0)]);
    for j in 1..3 {
        if aat[(j, j)] > best {
            i = j;
            best = aat[(j, j)];
        }
    }
    let mut axis = Vector3::new(aat[(0, i)], aat[(1, i)], aat[(2, i)]) / best.max(1e-300).sqrt();
    axis.normalize_mut();
    if axis.dot(&w) < 0.0 {
        axis = -axis;
    }
    axis * theta
}

/// Inverse of the right Jacobian of SO(3):
/// `log(exp(phi) * exp(d)) = phi + jr_inv(phi) * d + O(d^2)`.
pub fn right_jacobian_inv(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta2 = phi.norm_squared();
    let k = skew(phi);
    let c = if theta2 < 1e-10 {
        1.0 / 12.0 + theta2 / 720.0
    } else {
        let theta = theta2.sqrt();
        1.0 / theta2 - (1.0 + theta.cos()) / (2.0 * theta * theta.sin())
    };
    Matrix3::identity() + k * 0.5 + k * k * c
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::{orthonormality_error, rotation_angle_between};

    #[test]
    fn exp_log_round_trip_over_the_angle_range() {
        let axis = Vector3::new(0.3, -0.5, 0.8).normalize();
        for &theta in &[
            0.0,
            1e-12,
            1e-7,
            1e-3,
            0.5,
            2.0,
            3.0,
            3.1,
            std::f64::consts::PI - 1e-9,
        ] {
            let v = axis * theta;
            let r = exp(&v);
            assert!(orthonormality_error(&r) < 1e-14);
            let back = log(&r);
            assert!((back - v).norm() < 1e-9, "theta {theta}: {back:?}");
            assert!((rotation_angle_between(&Matrix3::identity(), &r) - theta).abs() < 1e-12);
        }
    }

    #[test]
    fn exp_rotates_actively_and_right_handed() {
        let r = exp(&(Vector3::z() * std::f64::consts::FRAC_PI_2));
        assert!((r * Vector3::x() - Vector3::y()).norm() < 1e-15);
    }

    #[test]
    fn right_jacobian_inverse_matches_finite_differences() {
        let phi = Vector3::new(0.4, -0.2, 0.9);
        let j = right_jacobian_inv(&phi);
        let h = 1e-6;
        for i in 0..3 {
            let mut d = Vector3::zeros();
            d[i] = h;
            let num = (log(&(exp(&phi) * exp(&d))) - log(&(exp(&phi) * exp(&-d)))) / (2.0 * h);
            assert!((num - j.column(i)).norm() < 1e-8, "column {i}");
        }
    }
}
