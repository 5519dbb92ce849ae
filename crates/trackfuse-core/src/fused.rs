//! The output of the fusion: the fused state at one AHRS sample and its
//! mode, as OUT.csv, the UDP telegram and VDA 5050 carry them.

use crate::conventions::quaternion_from_matrix;
use crate::time::Timestamp;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};

/// What a fused state is worth: nothing, a tracker fix, or dead reckoning
/// since the last fix.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Mode {
    Invalid,
    Tracker,
    DeadReckoning,
}

impl Mode {
    /// The name used in OUT.csv.
    pub fn as_str(self) -> &'static str {
        match self {
            Mode::Invalid => "invalid",
            Mode::Tracker => "tracker",
            Mode::DeadReckoning => "dead_reckoning",
        }
    }

    /// The code used in the UDP telegram.
    pub fn code(self) -> u8 {
        match self {
            Mode::Invalid => 0,
            Mode::Tracker => 1,
            Mode::DeadReckoning => 2,
        }
    }
}

/// The fused state at one AHRS sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusedState {
    pub t: Timestamp,
    pub mode: Mode,
    /// Reflector position in n, m (zero when invalid).
    pub position: Vector3<f64>,
    /// Reflector velocity in n, m/s (zero when invalid).
    pub velocity: Vector3<f64>,
    /// 1-sigma position uncertainty per axis of n, m (infinite when invalid).
    pub sigma: Vector3<f64>,
    /// `C_b^n`, the body attitude in n (corrected for the estimated tilt).
    pub c_b_n: Matrix3<f64>,
    /// Time since the last accepted fix, ns.
    pub since_fix_ns: Option<i64>,
    /// Set on the sample at which a fix was reacquired after an occlusion
    /// (or the position was re-initialised): the jump, m, between the
    /// dead-reckoned and the measured reflector position.
    pub reacquired_jump_m: Option<f64>,
}

impl FusedState {
    /// Horizontal 1-sigma uncertainty, OUT.csv's `sigma_m`.
    pub fn sigma_horizontal(&self) -> f64 {
        // Not hypot: the libm call costs more than the rest of the row,
        // and sigmas never come near overflow.
        (self.sigma.x * self.sigma.x + self.sigma.y * self.sigma.y).sqrt()
    }

    /// Attitude of b in n as a Hamilton unit quaternion (rotates b into n).
    pub fn attitude(&self) -> UnitQuaternion<f64> {
        if self.mode == Mode::Invalid {
            UnitQuaternion::identity()
        } else {
            quaternion_from_matrix(&self.c_b_n)
        }
    }
}
