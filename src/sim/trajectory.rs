//! Smooth vehicle trajectories with analytic derivatives: the truth the
//! simulator's sensors are generated from.
//!
//! A trajectory is a planar path in g (the floor is level) traversed with a
//! smooth speed profile, plus a small pitch and roll wobble of the body (its
//! suspension). Position, velocity and acceleration are exact; the heading
//! follows the path tangent.

use nalgebra::Vector3;
use trackfuse_core::conventions::Euler;

/// The exact kinematic state of the accelerometer centre.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Kinematics {
    /// Position in g relative to the path origin, m.
    pub p_g: Vector3<f64>,
    /// Velocity in g, m/s.
    pub v_g: Vector3<f64>,
    /// Acceleration in g (d v_g / dt), m/s^2.
    pub a_g: Vector3<f64>,
    pub attitude: Euler,
}

/// A horizontal Lissajous figure in g: `(ax sin(wx s + phx), ay sin(wy s + phy))`,
/// traversed with path parameter `s(t)` (seconds of path time).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lissajous {
    pub ax: f64,
    pub wx: f64,
    pub phx: f64,
    pub ay: f64,
    pub wy: f64,
    pub phy: f64,
}

impl Lissajous {
    /// Position and its first and second derivatives with respect to s.
    fn eval(&self, s: f64) -> [Vector3<f64>; 3] {
        let (sx, cx) = (self.wx * s + self.phx).sin_cos();
        let (sy, cy) = (self.wy * s + self.phy).sin_cos();
        [
            Vector3::new(self.ax * sx, self.ay * sy, 0.0),
            Vector3::new(self.ax * self.wx * cx, self.ay * self.wy * cy, 0.0),
            Vector3::new(
                -self.ax * self.wx * self.wx * sx,
                -self.ay * self.wy * self.wy * sy,
                0.0,
            ),
        ]
    }
}

/// Smooth speed changes: the path-time rate `ds/dt` moves between levels
/// with a C3 "smootherstep" of degree 7, so acceleration and jerk are
/// continuous.
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedProfile {
    /// `(start time, duration, new rate)`, sorted by start, non-overlapping.
    pub changes: Vec<(f64, f64, f64)>,
    pub initial_rate: f64,
}

impl SpeedProfile {
    /// `(s, ds/dt, d2s/dt2)` at time t.
    pub fn eval(&self, t: f64) -> (f64, f64, f64) {
        let mut s = 0.0;
        let mut rate = self.initial_rate;
        let mut t_prev = 0.0;
        for &(t0, dur, new_rate) in &self.changes {
            if t < t0 {
                break;
            }
            s += rate * (t0 - t_prev);
            let u = (t - t0) / dur;
            if u < 1.0 {
                let dr = new_rate - rate;
                let (q, dq, big_q) = smootherstep(u);
                return (
                    s + rate * (t - t0) + dr * dur * big_q,
                    rate + dr * q,
                    dr * dq / dur,
                );
            }
            s += rate * dur + (new_rate - rate) * dur * 0.5;
            rate = new_rate;
            t_prev = t0 + dur;
        }
        (s + rate * (t - t_prev), rate, 0.0)
    }
}

/// `q(u) = u^4 (35 - 84u + 70u^2 - 20u^3)`, its derivative and its integral
/// from 0 (which reaches 1/2 at u = 1).
fn smootherstep(u: f64) -> (f64, f64, f64) {
    let u2 = u * u;
    let u3 = u2 * u;
    let u4 = u2 * u2;
    let q = u4 * (35.0 - 84.0 * u + 70.0 * u2 - 20.0 * u3);
    let dq = 140.0 * u3 - 420.0 * u4 + 420.0 * u4 * u - 140.0 * u3 * u3;
    let big_q = u4 * u * (7.0 - 14.0 * u + 10.0 * u2 - 2.5 * u3);
    (q, dq, big_q)
}

/// Body wobble: pitch and roll as sums of sines, radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Wobble {
    pub pitch_amp: f64,
    pub pitch_period: f64,
    pub roll_amp: f64,
    pub roll_period: f64,
}

/// The trajectory: a path, a speed profile and a wobble.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub path: Lissajous,
    pub speed: SpeedProfile,
    pub wobble: Wobble,
}

impl Trajectory {
    pub fn at(&self, t: f64) -> Kinematics {
        let (s, ds, dds) = self.speed.eval(t);
        let [p, dp, ddp] = self.path.eval(s);
        let v = dp * ds;
        let a = ddp * (ds * ds) + dp * dds;
        // Heading clockwise from north along the tangent (also at rest).
        let heading = dp.x.atan2(dp.y);
        let w = &self.wobble;
        let pitch = w.pitch_amp * (std::f64::consts::TAU * t / w.pitch_period).sin();
        let roll = w.roll_amp * (std::f64::consts::TAU * t / w.roll_period).sin();
        Kinematics {
            p_g: p,
            v_g: v,
            a_g: a,
            attitude: Euler::new(heading, pitch, roll),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj() -> Trajectory {
        Trajectory {
            path: Lissajous {
                ax: 6.0,
                wx: 0.2,
                phx: 0.0,
                ay: 3.0,
                wy: 0.4,
                phy: 0.5,
            },
            speed: SpeedProfile {
                initial_rate: 0.0,
                changes: vec![(2.0, 3.0, 1.0), (20.0, 2.0, 0.0), (25.0, 4.0, 1.5)],
            },
            wobble: Wobble {
                pitch_amp: 0.01,
                pitch_period: 7.0,
                roll_amp: 0.005,
                roll_period: 11.0,
            },
        }
    }

    #[test]
    fn derivatives_match_finite_differences() {
        let tr = traj();
        let h = 1e-4;
        for &t in &[0.5, 2.7, 4.9, 10.0, 21.0, 26.3, 40.0] {
            let k = tr.at(t);
            let kp = tr.at(t + h);
            let km = tr.at(t - h);
            let v_fd = (kp.p_g - km.p_g) / (2.0 * h);
            let a_fd = (kp.v_g - km.v_g) / (2.0 * h);
            assert!(
                (v_fd - k.v_g).norm() < 1e-6,
                "t={t}: v {} vs {}",
                k.v_g,
                v_fd
            );
            assert!(
                (a_fd - k.a_g).norm() < 1e-6,
                "t={t}: a {} vs {}",
                k.a_g,
                a_fd
            );
        }
    }

    #[test]
    fn speed_profile_is_continuous() {
        let sp = traj().speed;
        for &t in &[2.0, 5.0, 20.0, 22.0, 25.0, 29.0] {
            let (a, ra, _) = sp.eval(t - 1e-9);
            let (b, rb, _) = sp.eval(t + 1e-9);
            assert!((a - b).abs() < 1e-8 && (ra - rb).abs() < 1e-7, "t={t}");
        }
        assert_eq!(sp.eval(1.0), (0.0, 0.0, 0.0));
        assert!((sp.eval(10.0).1 - 1.0).abs() < 1e-15);
    }
}
