//! WGS-84 Earth model at a fixed site: radii of curvature, Earth rate and
//! normal gravity. An indoor vehicle stays within metres of its site, so the
//! model is evaluated once at the site's latitude and height.

use nalgebra::Vector3;

/// WGS-84 semi-major axis, m.
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS-84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// WGS-84 first eccentricity squared.
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);
/// WGS-84 Earth rotation rate, rad/s.
pub const EARTH_RATE: f64 = 7.292_115e-5;
/// Normal gravity at the equator (Somigliana), m/s^2.
pub const GAMMA_EQUATOR: f64 = 9.780_325_335_9;
/// Somigliana constant k = (b * gamma_p) / (a * gamma_e) - 1.
pub const SOMIGLIANA_K: f64 = 0.001_931_852_652_41;
/// m = omega^2 a^2 b / GM.
pub const WGS84_M: f64 = 0.003_449_786_506_84;

/// The Earth at one site: what the velocity equation (eq. 3) needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Earth {
    pub latitude: f64,
    pub height_m: f64,
    /// Meridian radius of curvature R_M, m.
    pub r_m: f64,
    /// Prime-vertical radius of curvature R_N, m.
    pub r_n: f64,
    /// Local gravity magnitude, m/s^2 (positive; the vector points down).
    pub gravity: f64,
    /// Earth rate in g: (0, w_e cos L, w_e sin L).
    pub omega_ie: Vector3<f64>,
    tan_lat: f64,
    /// 1 / (R_M + h) and 1 / (R_N + h): the per-sample path multiplies.
    inv_rm_h: f64,
    inv_rn_h: f64,
}

impl Earth {
    /// The site at `latitude` (radians) and ellipsoidal `height_m`; gravity
    /// from the normal-gravity model unless `gravity_override` is given.
    pub fn new(latitude: f64, height_m: f64, gravity_override: Option<f64>) -> Self {
        let (s, c) = latitude.sin_cos();
        let w = 1.0 - WGS84_E2 * s * s;
        let r_n = WGS84_A / w.sqrt();
        let r_m = WGS84_A * (1.0 - WGS84_E2) / (w * w.sqrt());
        Self {
            latitude,
            height_m,
            r_m,
            r_n,
            gravity: gravity_override.unwrap_or_else(|| normal_gravity(latitude, height_m)),
            omega_ie: Vector3::new(0.0, EARTH_RATE * c, EARTH_RATE * s),
            tan_lat: latitude.tan(),
            inv_rm_h: 1.0 / (r_m + height_m),
            inv_rn_h: 1.0 / (r_n + height_m),
        }
    }

    /// Transport rate `w_eg` of the g frame for a velocity `v` in g (ENU):
    /// `(-vN/(R_M+h), vE/(R_N+h), vE tanL/(R_N+h))`.
    #[inline]
    pub fn transport_rate(&self, v: &Vector3<f64>) -> Vector3<f64> {
        Vector3::new(
            -v.y * self.inv_rm_h,
            v.x * self.inv_rn_h,
            v.x * self.tan_lat * self.inv_rn_h,
        )
    }

    /// The part of eq. 3 that is not specific force:
    /// `-(2 w_ie + w_eg) x v + (0, 0, -g)`, so that `dv/dt = f^g + this`.
    #[inline]
    pub fn kinematic_acceleration(&self, v: &Vector3<f64>) -> Vector3<f64> {
        let w = 2.0 * self.omega_ie + self.transport_rate(v);
        -w.cross(v) + Vector3::new(0.0, 0.0, -self.gravity)
    }
}

/// WGS-84 normal gravity: Somigliana's formula on the ellipsoid, with the
/// second-order free-air correction for height `h` (m) above it.
pub fn normal_gravity(latitude: f64, h: f64) -> f64 {
    let s2 = latitude.sin().powi(2);
    let gamma0 = GAMMA_EQUATOR * (1.0 + SOMIGLIANA_K * s2) / (1.0 - WGS84_E2 * s2).sqrt();
    let a = WGS84_A;
    gamma0
        * (1.0 - 2.0 / a * (1.0 + WGS84_F + WGS84_M - 2.0 * WGS84_F * s2) * h
            + 3.0 * h * h / (a * a))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_gravity_reference_values() {
        // WGS-84 defining values: equator 9.7803253359, pole 9.8321849378.
        assert!((normal_gravity(0.0, 0.0) - 9.780_325_335_9).abs() < 1e-9);
        assert!((normal_gravity(90f64.to_radians(), 0.0) - 9.832_184_937_8).abs() < 1e-8);
        // 45 deg: Somigliana gives 9.8061978.
        assert!((normal_gravity(45f64.to_radians(), 0.0) - 9.806_197_8).abs() < 1e-6);
        // Free-air gradient about -3.086e-6 s^-2.
        let dg = normal_gravity(0.7, 1000.0) - normal_gravity(0.7, 0.0);
        assert!((dg / 1000.0 + 3.086e-6).abs() < 0.01e-6, "{dg}");
    }

    #[test]
    fn radii_of_curvature() {
        let e = Earth::new(0.0, 0.0, None);
        assert!((e.r_n - WGS84_A).abs() < 1e-6);
        assert!((e.r_m - WGS84_A * (1.0 - WGS84_E2)).abs() < 1e-6);
        let p = Earth::new(90f64.to_radians(), 0.0, None);
        // At the pole both equal a^2/b.
        let b = WGS84_A * (1.0 - WGS84_F);
        assert!((p.r_m - WGS84_A * WGS84_A / b).abs() < 1e-3);
        assert!((p.r_n - WGS84_A * WGS84_A / b).abs() < 1e-3);
    }

    #[test]
    fn gravity_override_wins() {
        assert_eq!(Earth::new(0.5, 100.0, Some(9.8)).gravity, 9.8);
    }

    #[test]
    fn eq3_components_match_the_written_out_form() {
        // docs/paper-notes.md eq. 3, corrected, term by term.
        let lat = 39.1f64.to_radians();
        let e = Earth::new(lat, 50.0, None);
        let v = Vector3::new(12.0, -7.0, 0.4);
        let (rm, rn, we) = (e.r_m + 50.0, e.r_n + 50.0, EARTH_RATE);
        let a = e.kinematic_acceleration(&v);
        let ve = 2.0 * we * lat.sin() + v.x * lat.tan() / rn;
        let vu = 2.0 * we * lat.cos() + v.x / rn;
        let de = ve * v.y - vu * v.z;
        let dn = -ve * v.x - v.y * v.z / rm;
        let du = vu * v.x + v.y * v.y / rm - e.gravity;
        assert!(
            (a - Vector3::new(de, dn, du)).norm() < 1e-15,
            "{a} vs {de} {dn} {du}"
        );
    }
}
