//! What a drive did, from the AHRS alone: how far it turned each way, how
//! long it accelerated; what a drive lacks for every angle to be
//! observable; what kind of manoeuvre each window was.

use super::super::stats::wrap_pi;
use crate::samples::AhrsSample;
use nalgebra::Vector3;
use std::fmt;

/// A manoeuvre the drive lacks, without which some angle is not observable.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MissingManoeuvre {
    /// No horizontal accelerations: standing still or a straight line at
    /// constant speed; heading is not observable.
    Accelerations,
    /// No turns: the bias does not turn, so it cannot be told from the tilt.
    Turns,
    /// Turns of one sense only: at steady speed the heading error looks like
    /// a bias along the track.
    OtherTurningSense { left_deg: f64, right_deg: f64 },
}

impl fmt::Display for MissingManoeuvre {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            MissingManoeuvre::Accelerations => write!(
                f,
                "no accelerations (standing still or a straight line at constant speed): the heading is not observable; include starts and stops"
            ),
            MissingManoeuvre::Turns => write!(
                f,
                "no turns: the accelerometer bias cannot be told from the tilt; drive figure eights, turning both ways"
            ),
            MissingManoeuvre::OtherTurningSense {
                left_deg,
                right_deg,
            } => write!(
                f,
                "turns of one sense only ({left_deg:.0} deg left, {right_deg:.0} deg right): the heading cannot be told from the bias along the track; drive figure eights, turning both ways"
            ),
        }
    }
}

/// What the drive did, from the AHRS in blocks of [`Manoeuvres::BLOCK_S`].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Manoeuvres {
    /// Heading turned counterclockwise (left) and clockwise (right), deg.
    pub left_deg: f64,
    pub right_deg: f64,
    /// Time with a horizontal acceleration above [`Manoeuvres::ACCEL`], s.
    pub accelerating_s: f64,
    /// ... of it along the track forwards and backwards (starts, stops), s.
    pub speeding_up_s: f64,
    pub slowing_down_s: f64,
    pub duration_s: f64,
}

impl Manoeuvres {
    pub const BLOCK_S: f64 = 0.5;
    /// A block turning less than this counts as straight (the AHRS noise
    /// summed over blocks is far below), deg.
    pub const TURN_DEG: f64 = 0.5;
    /// A horizontal acceleration, m/s^2 (10 mg: well above an AHRS's bias).
    pub const ACCEL: f64 = 0.1;
    /// What a drive needs: seconds of accelerations, degrees of turns in all
    /// and of the rarer sense.
    pub const NEEDED_ACCEL_S: f64 = 2.0;
    pub const NEEDED_TURN_DEG: f64 = 90.0;
    pub const NEEDED_SENSE_DEG: f64 = 45.0;

    /// The manoeuvres this drive lacks.
    pub fn missing(&self) -> Vec<MissingManoeuvre> {
        let mut m = Vec::new();
        if self.accelerating_s < Self::NEEDED_ACCEL_S {
            m.push(MissingManoeuvre::Accelerations);
        }
        if self.left_deg + self.right_deg < Self::NEEDED_TURN_DEG {
            m.push(MissingManoeuvre::Turns);
        } else if self.left_deg.min(self.right_deg) < Self::NEEDED_SENSE_DEG {
            m.push(MissingManoeuvre::OtherTurningSense {
                left_deg: self.left_deg,
                right_deg: self.right_deg,
            });
        }
        m
    }
}

impl fmt::Display for Manoeuvres {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "{:.0} s driven: turned {:.0} deg left and {:.0} deg right; accelerating {:.1} s, of it {:.1} s speeding up and {:.1} s slowing down",
            self.duration_s,
            self.left_deg,
            self.right_deg,
            self.accelerating_s,
            self.speeding_up_s,
            self.slowing_down_s
        )
    }
}

/// The AHRS forward axis in g made horizontal, and the horizontal
/// acceleration, averaged over a block.
fn block_motion(samples: &[AhrsSample], gravity: f64) -> (Vector3<f64>, Vector3<f64>) {
    let mut forward = Vector3::zeros();
    let mut accel = Vector3::zeros();
    for s in samples {
        let r = s.attitude.c_b_g();
        forward += r.column(1);
        accel += r * s.f_b;
    }
    let n = samples.len() as f64;
    accel = accel / n - Vector3::new(0.0, 0.0, gravity);
    forward.z = 0.0;
    accel.z = 0.0;
    (forward.normalize(), accel)
}

/// What the drive did (see [`Manoeuvres`]).
pub fn manoeuvres(ahrs: &[AhrsSample], gravity: f64) -> Manoeuvres {
    let mut m = Manoeuvres::default();
    let Some((first, last)) = ahrs.first().zip(ahrs.last()) else {
        return m;
    };
    m.duration_s = (last.t.0 - first.t.0) as f64 * 1e-9;
    let mut previous_heading: Option<f64> = None;
    let mut start = 0;
    while start < ahrs.len() {
        let t0 = ahrs[start].t.0;
        let end = start
            + ahrs[start..]
                .iter()
                .take_while(|s| ((s.t.0 - t0) as f64) * 1e-9 < Manoeuvres::BLOCK_S)
                .count();
        let block = &ahrs[start..end];
        start = end;
        let dur = (block.len() as f64 / ahrs.len() as f64) * m.duration_s;
        let (forward, accel) = block_motion(block, gravity);
        if accel.norm() > Manoeuvres::ACCEL {
            m.accelerating_s += dur;
        }
        let along = accel.dot(&forward);
        if along > Manoeuvres::ACCEL {
            m.speeding_up_s += dur;
        } else if along < -Manoeuvres::ACCEL {
            m.slowing_down_s += dur;
        }
        // Heading clockwise from north: the forward axis is (sin, cos).
        let heading = forward.x.atan2(forward.y);
        if let Some(h) = previous_heading {
            let turn = wrap_pi(heading - h).to_degrees();
            if turn > Manoeuvres::TURN_DEG {
                m.right_deg += turn;
            } else if turn < -Manoeuvres::TURN_DEG {
                m.left_deg -= turn;
            }
        }
        previous_heading = Some(heading);
    }
    m
}

/// What one kind of stretch of the drive contributed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum WindowKind {
    LeftTurn,
    RightTurn,
    SpeedingUp,
    SlowingDown,
    /// Neither turning nor speeding up or slowing down: standing still or
    /// cruising (the AHRS alone cannot tell them apart); contributes little.
    Steady,
}

impl WindowKind {
    pub const ALL: [WindowKind; 5] = [
        WindowKind::LeftTurn,
        WindowKind::RightTurn,
        WindowKind::SpeedingUp,
        WindowKind::SlowingDown,
        WindowKind::Steady,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            WindowKind::LeftTurn => "left turn",
            WindowKind::RightTurn => "right turn",
            WindowKind::SpeedingUp => "speeding up",
            WindowKind::SlowingDown => "slowing down",
            WindowKind::Steady => "steady",
        }
    }
}

/// What the vehicle did in a window (from the AHRS samples of its span).
pub(super) fn window_kind(
    ahrs: &[AhrsSample],
    start_s: f64,
    end_s: f64,
    gravity: f64,
) -> WindowKind {
    let t_ref = ahrs[0].t.0;
    let at = |t: f64| {
        let ns = t_ref + (t * 1e9) as i64;
        ahrs.partition_point(|s| s.t.0 < ns)
    };
    let (a, b) = (at(start_s), at(end_s).max(at(start_s) + 1).min(ahrs.len()));
    let m = manoeuvres(&ahrs[a..b], gravity);
    let dur = (end_s - start_s).max(1e-9);
    // 5 deg/s of turning makes it a turn; 1/4 of the time accelerating
    // along the track a start or a stop.
    let turn = m.right_deg - m.left_deg;
    if turn.abs() > 5.0 * dur {
        return if turn > 0.0 {
            WindowKind::RightTurn
        } else {
            WindowKind::LeftTurn
        };
    }
    if m.speeding_up_s > 0.25 * dur {
        WindowKind::SpeedingUp
    } else if m.slowing_down_s > 0.25 * dur {
        WindowKind::SlowingDown
    } else {
        WindowKind::Steady
    }
}
