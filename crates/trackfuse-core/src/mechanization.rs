//! Strapdown mechanization in the local geographic frame (corrected eq. 3):
//!
//! ```text
//! dv^g/dt = f^g - (2 w_ie + w_eg) x v^g + (0, 0, -g),   f^g = C_b^g f^b
//! dp^n/dt = C_g^n v^g
//! ```
//!
//! The AHRS delivers attitude and specific force at sample instants, so the
//! specific force in g is known exactly at the nodes; between them it is
//! interpolated by the parabola through the last three nodes (uneven spacing
//! allowed), which makes one step third-order accurate in the sample
//! interval. The small velocity-dependent Coriolis and transport terms are
//! integrated by a one-iteration predictor-corrector.

use super::earth::Earth;
use nalgebra::{Matrix3, Vector3};

/// Specific force in g over one AHRS interval as a quadratic in
/// `tau = t - t_k`: `f(tau) = c0 + c1 tau + c2 tau^2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ForcePolynomial {
    pub c0: Vector3<f64>,
    pub c1: Vector3<f64>,
    pub c2: Vector3<f64>,
}

impl ForcePolynomial {
    /// A constant force (for the first interval, with no earlier node).
    pub fn constant(f: Vector3<f64>) -> Self {
        Self {
            c0: f,
            c1: Vector3::zeros(),
            c2: Vector3::zeros(),
        }
    }

    /// The straight line through `(0, f_k)` and `(h, f_next)`.
    pub fn linear(f_k: Vector3<f64>, f_next: Vector3<f64>, h: f64) -> Self {
        Self {
            c0: f_k,
            c1: (f_next - f_k) / h,
            c2: Vector3::zeros(),
        }
    }

    /// The parabola through `(-h_prev, f_prev)`, `(0, f_k)`, `(h, f_next)`.
    pub fn quadratic(
        f_prev: Vector3<f64>,
        h_prev: f64,
        f_k: Vector3<f64>,
        f_next: Vector3<f64>,
        h: f64,
    ) -> Self {
        let slope_next = (f_next - f_k) / h;
        let slope_prev = (f_k - f_prev) / h_prev;
        let c2 = (slope_next - slope_prev) / (h + h_prev);
        Self {
            c0: f_k,
            c1: slope_next - c2 * h,
            c2,
        }
    }

    /// The force at `tau`.
    #[inline]
    pub fn at(&self, tau: f64) -> Vector3<f64> {
        self.c0 + (self.c1 + self.c2 * tau) * tau
    }

    /// First and second integrals over `[tau0, tau0 + d]`:
    /// `(int f, int int f)`, the inner integral starting at `tau0`.
    #[inline]
    pub fn integrals(&self, tau0: f64, d: f64) -> (Vector3<f64>, Vector3<f64>) {
        // Re-expand about tau0: f = b0 + b1 u + b2 u^2 with u = tau - tau0.
        let b0 = self.at(tau0);
        let b1 = self.c1 + self.c2 * (2.0 * tau0);
        let b2 = self.c2;
        let d2 = d * d;
        let d3 = d2 * d;
        let first = b0 * d + b1 * (d2 / 2.0) + b2 * (d3 / 3.0);
        let second = b0 * (d2 / 2.0) + b1 * (d3 / 6.0) + b2 * (d2 * d2 / 12.0);
        (first, second)
    }
}

/// The navigation solution of the accelerometer centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavState {
    /// Position in n, m.
    pub p_n: Vector3<f64>,
    /// Velocity in g (ENU), m/s.
    pub v_g: Vector3<f64>,
}

/// Advances `state` over `[tau0, tau0 + d]` of the interval described by
/// `force`, by eq. 3.
#[inline]
pub fn advance(
    earth: &Earth,
    c_g_n: &Matrix3<f64>,
    state: &mut NavState,
    force: &ForcePolynomial,
    tau0: f64,
    d: f64,
) {
    if d <= 0.0 {
        return;
    }
    let (dv_f, dp_f) = force.integrals(tau0, d);
    let v0 = state.v_g;
    let k0 = earth.kinematic_acceleration(&v0);
    // Predictor: the kinematic term held at its start value.
    let v1_pred = v0 + dv_f + k0 * d;
    let k1 = earth.kinematic_acceleration(&v1_pred);
    // Corrector: the kinematic term linear between both ends.
    let dv = dv_f + (k0 + k1) * (d / 2.0);
    let dp_g = v0 * d + dp_f + (k0 * 2.0 + k1) * (d * d / 6.0);
    state.v_g = v0 + dv;
    state.p_n += c_g_n * dp_g;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quadratic_interpolates_its_nodes_with_uneven_spacing() {
        let fp = Vector3::new(1.0, -2.0, 3.0);
        let fk = Vector3::new(0.5, 4.0, -1.0);
        let fnx = Vector3::new(-3.0, 1.0, 2.0);
        let p = ForcePolynomial::quadratic(fp, 0.013, fk, fnx, 0.004);
        assert!((p.at(-0.013) - fp).norm() < 1e-12);
        assert!((p.at(0.0) - fk).norm() < 1e-12);
        assert!((p.at(0.004) - fnx).norm() < 1e-12);
    }

    #[test]
    fn integrals_are_exact_for_a_quadratic_and_split_additively() {
        let p = ForcePolynomial {
            c0: Vector3::new(1.0, 0.0, 0.0),
            c1: Vector3::new(0.0, 2.0, 0.0),
            c2: Vector3::new(0.0, 0.0, 3.0),
        };
        let (i1, i2) = p.integrals(0.0, 2.0);
        // int_0^2 (1, 2t, 3t^2) = (2, 4, 8); int_0^2 int_0^u = (2, 8/3, 4).
        assert!((i1 - Vector3::new(2.0, 4.0, 8.0)).norm() < 1e-12);
        assert!((i2 - Vector3::new(2.0, 8.0 / 3.0, 4.0)).norm() < 1e-12);
        // Splitting at 0.7: first integrals add; second integrals add with
        // the first part's first integral carried over the second part.
        let (a1, a2) = p.integrals(0.0, 0.7);
        let (b1, b2) = p.integrals(0.7, 1.3);
        assert!((a1 + b1 - i1).norm() < 1e-12);
        assert!((a2 + a1 * 1.3 + b2 - i2).norm() < 1e-12);
    }

    #[test]
    fn at_rest_the_solution_stays_put() {
        let earth = Earth::new(39.1f64.to_radians(), 20.0, None);
        // At rest, the accelerometer measures exactly -kinematic(0) = +g up.
        let f = -earth.kinematic_acceleration(&Vector3::zeros());
        let mut s = NavState {
            p_n: Vector3::new(1.0, 2.0, 3.0),
            v_g: Vector3::zeros(),
        };
        let force = ForcePolynomial::constant(f);
        for _ in 0..10_000 {
            advance(&earth, &Matrix3::identity(), &mut s, &force, 0.0, 0.005);
        }
        assert!((s.p_n - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-12);
        assert!(s.v_g.norm() < 1e-14);
    }

    #[test]
    fn coriolis_deflects_a_northbound_vehicle_to_the_east_in_the_north() {
        // No horizontal force: at 20 m/s north, Coriolis pushes east in the
        // northern hemisphere (dvE/dt = 2 w_e sinL vN).
        let lat = 45f64.to_radians();
        let earth = Earth::new(lat, 0.0, Some(9.8));
        let mut s = NavState {
            p_n: Vector3::zeros(),
            v_g: Vector3::new(0.0, 20.0, 0.0),
        };
        let up = Vector3::new(0.0, 0.0, 9.8);
        let force = ForcePolynomial::constant(up);
        for _ in 0..2000 {
            advance(&earth, &Matrix3::identity(), &mut s, &force, 0.0, 0.005);
        }
        let expected_de = 2.0 * crate::earth::EARTH_RATE * lat.sin() * 20.0 * 10.0;
        assert!(
            (s.v_g.x - expected_de).abs() < 1e-4 * expected_de,
            "{} vs {}",
            s.v_g.x,
            expected_de
        );
    }
}
