//! The two inputs of the fusion: an AHRS sample and a tracker report, each
//! with its time on the AHRS clock (`docs/fusion.md`).

use crate::conventions::Euler;
use crate::time::Timestamp;
use nalgebra::Vector3;

/// One AHRS sample: eq. 7 attitude and specific force in b.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AhrsSample {
    pub t: Timestamp,
    pub attitude: Euler,
    pub f_b: Vector3<f64>,
}

/// One tracker report: a reflector position in n (m), or `None` when the
/// tracker reports its beam broken.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerReport {
    pub t: Timestamp,
    pub position: Option<Vector3<f64>>,
}
