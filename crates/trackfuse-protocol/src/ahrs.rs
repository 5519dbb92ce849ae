//! What every binary AHRS decoder yields, and the one mapping from a
//! device's attitude and acceleration to the paper's conventions.
//!
//! A device reports its attitude as `C_s^g` (device axes s into ENU g; a
//! NED device is turned into ENU first, see [`C_NED_TO_ENU`]) and its
//! specific force in s. The mounting `C_s^b` (`ahrs.mounting`) gives
//! `C_b^g = C_s^g (C_s^b)^T` and `f^b = C_s^b f^s`; eq. 7's angles come
//! from `C_b^g` ([`Euler::from_c_b_g`]). [`to_body`] and [`to_device`] are
//! the two directions; the decoders use the first, the simulated devices
//! the second, so a test can check that what a device encodes from a known
//! attitude decodes to it.
//!
//! Free acceleration (gravity removed by the device, given in g) becomes
//! specific force by adding gravity back along g's up axis:
//! `f^g = a^g + (0, 0, gravity)`, then `f^s = (C_s^g)^T f^g`
//! ([`specific_force_from_free`]). A level device at rest then reads
//! `(0, 0, gravity)`, what the engine expects of an accelerometer.

use nalgebra::{Matrix3, Vector3};

use trackfuse_core::conventions::Euler;
use trackfuse_core::samples::AhrsSample;
use trackfuse_core::time::Timestamp;

/// Standard gravity, m/s^2: the unit of accelerometers that report in g,
/// and `decode`'s default `--gravity`.
pub const G0: f64 = 9.806_65;

/// Turns NED coordinates into ENU ones: `v^enu = C v^ned`. Its own inverse.
pub const C_NED_TO_ENU: Matrix3<f64> = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);

/// Turns NWU coordinates into ENU ones: `v^enu = C v^nwu`.
pub const C_NWU_TO_ENU: Matrix3<f64> = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);

/// The time a device gave a sample, as far as it gives one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeviceTime {
    /// The device's own clock, ns since its own epoch, unwrapped across
    /// the clock's wrap (Xsens SampleTimeFine, VectorNav TimeStartup).
    Clock(Timestamp),
    /// A packet counter, unwrapped; lost frames leave a gap.
    Counter(u64),
    /// Nothing: the sample is stamped on arrival.
    None,
}

/// One decoded sample, already in b after the mounting. `sample.t` is the
/// device clock when `time` is [`DeviceTime::Clock`], else zero; the
/// consumer (daemon, `decode`) gives it its time.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviceSample {
    pub sample: AhrsSample,
    pub time: DeviceTime,
}

/// What a binary decoder counted, in the terms of `decode`'s summary line
/// (`docs/protocols.md`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderCounters {
    /// Bytes consumed.
    pub bytes: u64,
    /// Frames whose framing and checksum were good.
    pub frames: u64,
    /// Damaged frames: bad checksum, impossible length, malformed content.
    pub bad_frames: u64,
    /// Good frames that carry no sample (configuration replies, an
    /// orientation filter not yet running, an attitude missing).
    pub skipped_frames: u64,
    /// Bytes skipped while looking for a frame start.
    pub skipped_bytes: u64,
    /// Samples handed out.
    pub samples: u64,
}

/// A device's attitude and specific force, both in its own axes, mapped to
/// b with the mounting `c_s_b`; `None` if the attitude is not a rotation
/// (a non-finite or far from orthonormal matrix never reaches the engine).
pub fn to_body(
    c_s_g: &Matrix3<f64>,
    f_s: &Vector3<f64>,
    c_s_b: &Matrix3<f64>,
    t: Timestamp,
) -> Option<AhrsSample> {
    if !is_rotation(c_s_g) || !f_s.iter().all(|v| v.is_finite()) {
        return None;
    }
    let c_b_g = c_s_g * c_s_b.transpose();
    Some(AhrsSample {
        t,
        attitude: Euler::from_c_b_g(&c_b_g),
        f_b: c_s_b * f_s,
    })
}

/// The inverse of [`to_body`]: what a device mounted with `c_s_b` reports
/// for a body sample, `(C_s^g, f^s)`.
pub fn to_device(body: &AhrsSample, c_s_b: &Matrix3<f64>) -> (Matrix3<f64>, Vector3<f64>) {
    let c_s_g = body.attitude.c_b_g() * c_s_b;
    let f_s = c_s_b.transpose() * body.f_b;
    (c_s_g, f_s)
}

/// Specific force in s from a free acceleration given in g (see the module
/// documentation).
pub fn specific_force_from_free(
    c_s_g: &Matrix3<f64>,
    free_g: &Vector3<f64>,
    gravity: f64,
) -> Vector3<f64> {
    c_s_g.transpose() * (free_g + Vector3::new(0.0, 0.0, gravity))
}

/// The free acceleration in g a device reports for specific force `f_s`.
pub fn free_from_specific_force(
    c_s_g: &Matrix3<f64>,
    f_s: &Vector3<f64>,
    gravity: f64,
) -> Vector3<f64> {
    c_s_g * f_s - Vector3::new(0.0, 0.0, gravity)
}

/// Whether `m` is a rotation to within what a float32 or fixed-point
/// device output can hold (1e-3: a quantised matrix is not exactly
/// orthonormal, a damaged one is far from it).
pub fn is_rotation(m: &Matrix3<f64>) -> bool {
    if !m.iter().all(|v| v.is_finite()) {
        return false;
    }
    let e = m.transpose() * m - Matrix3::identity();
    e.iter().all(|v| v.abs() < 1e-3) && m.determinant() > 0.0
}

/// `C_s^g` of a scalar-first quaternion rotating device vectors into g;
/// `None` unless its norm is within 5 % of 1 (a quantised unit quaternion
/// is within 1e-3, a damaged one is not).
pub fn c_s_g_from_quaternion(q: [f64; 4]) -> Option<Matrix3<f64>> {
    let q = nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]);
    let n = q.norm();
    if !(n.is_finite() && (n - 1.0).abs() < 0.05) {
        return None;
    }
    Some(
        nalgebra::UnitQuaternion::from_quaternion(q)
            .to_rotation_matrix()
            .into_inner(),
    )
}

/// `Rz(yaw) Ry(pitch) Rx(roll)` (rad): the aerospace Z-Y'-X'' sequence
/// that Xsens, VectorNav and WIT-motion state for their Euler angles.
pub fn c_s_g_from_zyx(roll: f64, pitch: f64, yaw: f64) -> Matrix3<f64> {
    let (sr, cr) = roll.sin_cos();
    let (sp, cp) = pitch.sin_cos();
    let (sy, cy) = yaw.sin_cos();
    let rz = Matrix3::new(cy, -sy, 0.0, sy, cy, 0.0, 0.0, 0.0, 1.0);
    let ry = Matrix3::new(cp, 0.0, sp, 0.0, 1.0, 0.0, -sp, 0.0, cp);
    let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, cr, -sr, 0.0, sr, cr);
    rz * ry * rx
}

/// Roll, pitch, yaw (rad) of a matrix in the Z-Y'-X'' sequence.
pub fn zyx_from_c_s_g(c: &Matrix3<f64>) -> [f64; 3] {
    let pitch = (-c[(2, 0)]).clamp(-1.0, 1.0).asin();
    let roll = c[(2, 1)].atan2(c[(2, 2)]);
    let yaw = c[(1, 0)].atan2(c[(0, 0)]);
    [roll, pitch, yaw]
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use trackfuse_core::mounting::Mounting;

    fn attitude() -> impl Strategy<Value = Euler> {
        (0.0..360.0f64, -89.0..89.0f64, -179.0..179.0f64).prop_map(|(h, p, r)| Euler {
            heading: h.to_radians(),
            pitch: p.to_radians(),
            roll: r.to_radians(),
        })
    }

    proptest! {
        #[test]
        fn to_device_and_back_is_the_identity(
            att in attitude(),
            f in prop::array::uniform3(-30.0..30.0f64),
            m in prop::sample::select(vec![Mounting::Rfu, Mounting::Flu, Mounting::Frd]),
        ) {
            let c_s_b = m.c_s_b();
            let body = AhrsSample { t: Timestamp(7), attitude: att, f_b: Vector3::from(f) };
            let (c_s_g, f_s) = to_device(&body, &c_s_b);
            let back = to_body(&c_s_g, &f_s, &c_s_b, Timestamp(7)).unwrap();
            prop_assert!((back.f_b - body.f_b).norm() < 1e-9);
            prop_assert!((back.attitude.c_b_g() - body.attitude.c_b_g()).norm() < 1e-9);
        }

        #[test]
        fn free_acceleration_round_trips(
            att in attitude(),
            f in prop::array::uniform3(-30.0..30.0f64),
        ) {
            let c = att.c_b_g();
            let f = Vector3::from(f);
            let a = free_from_specific_force(&c, &f, 9.81);
            prop_assert!((specific_force_from_free(&c, &a, 9.81) - f).norm() < 1e-9);
        }

        #[test]
        fn zyx_angles_round_trip(
            r in -3.1..3.1f64, p in -1.5..1.5f64, y in -3.1..3.1f64,
        ) {
            let c = c_s_g_from_zyx(r, p, y);
            let [r2, p2, y2] = zyx_from_c_s_g(&c);
            prop_assert!((c_s_g_from_zyx(r2, p2, y2) - c).norm() < 1e-9);
        }
    }

    #[test]
    fn a_level_device_at_rest_reads_gravity_up() {
        let f = specific_force_from_free(&Matrix3::identity(), &Vector3::zeros(), 9.8);
        assert_eq!(f, Vector3::new(0.0, 0.0, 9.8));
    }

    #[test]
    fn frame_changes_are_rotations_that_map_the_axes() {
        // NED north (x) is ENU y; NED down is ENU -z.
        assert_eq!(C_NED_TO_ENU * Vector3::x(), Vector3::y());
        assert_eq!(C_NED_TO_ENU * Vector3::z(), -Vector3::z());
        // NWU west (y) is ENU -x.
        assert_eq!(C_NWU_TO_ENU * Vector3::y(), -Vector3::x());
        // Both frames are right-handed: the changes are proper rotations.
        assert!(is_rotation(&C_NWU_TO_ENU));
        assert!(is_rotation(&C_NED_TO_ENU));
    }

    #[test]
    fn damaged_attitudes_are_refused() {
        let f = Vector3::zeros();
        let id = Matrix3::identity();
        assert!(to_body(&(id * 1.1), &f, &id, Timestamp(0)).is_none());
        assert!(to_body(&(id * f64::NAN), &f, &id, Timestamp(0)).is_none());
        assert!(to_body(&-id, &f, &id, Timestamp(0)).is_none());
        assert!(c_s_g_from_quaternion([0.0, 0.0, 0.0, 0.0]).is_none());
        assert!(c_s_g_from_quaternion([f64::NAN, 0.0, 0.0, 1.0]).is_none());
        assert!(c_s_g_from_quaternion([1.0, 0.0, 0.0, 0.0]).is_some());
    }
}
