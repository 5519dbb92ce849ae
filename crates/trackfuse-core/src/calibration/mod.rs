//! Calibration of the target-to-body matrix `C_t^b` and each tracker
//! station's `C_g^n` from a calibration session (the paper's section 2.2 and
//! `docs/calibration.md`); method and choices in `docs/calibration.md`.
//!
//! Pure maths: a [`Session`] of rows (an AHRS attitude and the three target
//! points measured by the tracker at the same moment) goes in, a solution
//! comes out. Two methods:
//!
//! - [`paper::solve_paper`]: the paper step by step. Each turntable phase's
//!   circle traced by the target origin gives one b axis in n, signed by the
//!   turning sense the AHRS saw; direction cosines against the target axes
//!   give the rows of `C_t^b`; per pose `C_g^n = (C_b^g C_t^b C_n^t)^T`, and
//!   the station's `C_g^n` is their mean projected onto a rotation.
//! - [`joint::solve_joint`]: every row at once, `R_k X = Y_s S_k` with
//!   `R_k = C_b^g` from the AHRS, `S_k = C_t^n` from a Kabsch fit of the
//!   points, `X = C_t^b` and `Y_s = C_n^g` per station; a closed-form start
//!   and a Gauss-Newton / Levenberg-Marquardt refinement on SO(3), sigmas
//!   from the residuals and outlier rows named and excluded.
//!
//! And without a session: [`drive::solve_drive`], one station's `C_g^n`
//! (with the lever arm, the accelerometer bias and the tracker's time
//! offset) from a drive's AHRS samples and tracker fixes, by batch least
//! squares over windows of the drive.
//!
//! Units are SI: points in metres, angles in radians.

pub mod drive;
pub mod geometry;
pub mod joint;
pub mod paper;
pub mod so3;
pub mod stats;

use crate::conventions::Table2Angles;
use geometry::three_point_axes;
use nalgebra::{Matrix3, Vector3};
use std::fmt;

/// What the assembly was doing when a row was taken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Phase {
    /// The levelled turntable turns the assembly with z_b vertical.
    TurntableZ,
    /// ... with x_b vertical.
    TurntableX,
    /// ... with y_b vertical.
    TurntableY,
    /// The assembly at any attitude.
    Pose,
}

impl Phase {
    pub const ALL: [Phase; 4] = [
        Phase::TurntableZ,
        Phase::TurntableX,
        Phase::TurntableY,
        Phase::Pose,
    ];
    pub const TURNTABLE: [Phase; 3] = [Phase::TurntableX, Phase::TurntableY, Phase::TurntableZ];

    /// The name used in SESSION.csv.
    pub fn as_str(self) -> &'static str {
        match self {
            Phase::TurntableZ => "turntable-z",
            Phase::TurntableX => "turntable-x",
            Phase::TurntableY => "turntable-y",
            Phase::Pose => "pose",
        }
    }

    pub fn parse(s: &str) -> Option<Phase> {
        Phase::ALL.into_iter().find(|p| p.as_str() == s)
    }

    /// The b axis the turntable turns about: 0 = x_b, 1 = y_b, 2 = z_b.
    pub fn body_axis(self) -> Option<usize> {
        match self {
            Phase::TurntableX => Some(0),
            Phase::TurntableY => Some(1),
            Phase::TurntableZ => Some(2),
            Phase::Pose => None,
        }
    }

    pub fn is_turntable(self) -> bool {
        self.body_axis().is_some()
    }
}

impl fmt::Display for Phase {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One row of a session: an AHRS attitude and the three target points.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Index into [`Session::stations`].
    pub station: usize,
    pub phase: Phase,
    pub step: i64,
    /// `C_b^g` from the AHRS's eq. 7 angles.
    pub c_b_g: Matrix3<f64>,
    /// o, x_t, y_t in n, metres.
    pub points: [Vector3<f64>; 3],
    /// Where the row came from (a 1-based line number, or 0), for messages.
    pub line: usize,
}

/// A calibration session: station names and rows.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Session {
    pub stations: Vec<String>,
    pub rows: Vec<Observation>,
}

/// The rows of one station and phase, in step order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Group {
    pub station: usize,
    pub phase: Phase,
    /// Indices into [`Session::rows`], sorted by step.
    pub rows: Vec<usize>,
}

impl Session {
    /// Every (station, phase) group present, ordered by station then phase,
    /// each group's rows sorted by step.
    pub fn groups(&self) -> Vec<Group> {
        let mut groups: Vec<Group> = Vec::new();
        for (i, row) in self.rows.iter().enumerate() {
            match groups
                .iter_mut()
                .find(|g| g.station == row.station && g.phase == row.phase)
            {
                Some(g) => g.rows.push(i),
                None => groups.push(Group {
                    station: row.station,
                    phase: row.phase,
                    rows: vec![i],
                }),
            }
        }
        for g in &mut groups {
            g.rows.sort_by_key(|&i| self.rows[i].step);
        }
        groups.sort_by_key(|g| (g.station, g.phase));
        groups
    }

    /// The name of a row's station.
    pub fn station_name(&self, row: usize) -> &str {
        &self.stations[self.rows[row].station]
    }
}

/// The three target points in the target frame t, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetGeometry {
    /// o, x_t, y_t.
    pub points: [Vector3<f64>; 3],
}

impl TargetGeometry {
    /// The paper's Table 1: o (0, 0, 0), x_t (48.202, 0, 0), y_t (0.136,
    /// 48.055, 0) mm.
    pub fn paper() -> Self {
        Self {
            points: [
                Vector3::zeros(),
                Vector3::new(0.048202, 0.0, 0.0),
                Vector3::new(0.000136, 0.048055, 0.0),
            ],
        }
    }

    /// A geometry from points in metres; `None` when they do not define a
    /// frame (coincident or collinear).
    pub fn new(points: [Vector3<f64>; 3]) -> Option<Self> {
        three_point_axes(&points[0], &points[1], &points[2])?;
        Some(Self { points })
    }

    /// |x_t - o|, |y_t - o|, |y_t - x_t|.
    pub fn distances(&self) -> [f64; 3] {
        pair_distances(&self.points)
    }

    /// Measured minus nominal distances of a row's points: a rigid target
    /// gives three values of the order of the tracker noise.
    pub fn rigidity_errors(&self, measured: &[Vector3<f64>; 3]) -> [f64; 3] {
        let m = pair_distances(measured);
        let g = self.distances();
        [m[0] - g[0], m[1] - g[1], m[2] - g[2]]
    }

    /// `C_t^n` by the paper's eq. 8 construction from measured points in n.
    /// For a geometry other than Table 1's, where eq. 8 applied to the
    /// nominal points is not the identity, the construction is referred
    /// back to t: `C_t^n = F(measured) F(nominal)^T`.
    pub fn c_t_n_eq8(&self, measured: &[Vector3<f64>; 3]) -> Option<Matrix3<f64>> {
        let f_n = three_point_axes(&measured[0], &measured[1], &measured[2])?;
        let f_t = three_point_axes(&self.points[0], &self.points[1], &self.points[2])?;
        Some(f_n * f_t.transpose())
    }
}

fn pair_distances(p: &[Vector3<f64>; 3]) -> [f64; 3] {
    [
        (p[1] - p[0]).norm(),
        (p[2] - p[0]).norm(),
        (p[2] - p[1]).norm(),
    ]
}

/// `C_g^n` of one row: `(C_b^g C_t^b C_n^t)^T` (eq. 6).
pub fn row_c_g_n(c_b_g: &Matrix3<f64>, c_t_b: &Matrix3<f64>, c_t_n: &Matrix3<f64>) -> Matrix3<f64> {
    (c_b_g * c_t_b * c_t_n.transpose()).transpose()
}

/// Angle (radians) between b axis `axis` (0, 1, 2 = x, y, z) and the
/// vertical line, from an AHRS attitude: how far a turntable placement is
/// from having that axis vertical (up or down).
pub fn axis_tilt_from_vertical(c_b_g: &Matrix3<f64>, axis: usize) -> f64 {
    let up = c_b_g[(2, axis)].abs().min(1.0);
    let horizontal = c_b_g[(0, axis)].hypot(c_b_g[(1, axis)]);
    horizontal.atan2(up)
}

/// `C_g^n` of one pose (or turntable row) and its Table 2 angles.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseEstimate {
    /// Index into [`Session::rows`].
    pub row: usize,
    pub c_g_n: Matrix3<f64>,
    pub angles: Table2Angles,
}

/// A turntable phase needs at least this many rows for a circle.
pub const MIN_CIRCLE_ROWS: usize = 3;

/// A turntable row whose phase's b axis is further than this from the
/// vertical (by the AHRS) does not belong to that phase.
pub const MAX_PHASE_TILT_DEG: f64 = 10.0;

/// Why a session cannot be calibrated. `row` fields index [`Session::rows`].
#[derive(Debug, Clone, PartialEq)]
pub enum CalibrationError {
    NoRows,
    TooFewRows {
        station: String,
        phase: Phase,
        rows: usize,
        row: usize,
    },
    PhaseMismatch {
        station: String,
        phase: Phase,
        axis: &'static str,
        tilt_deg: f64,
        row: usize,
    },
    DegenerateCircle {
        station: String,
        phase: Phase,
        radius_mm: f64,
        rows: usize,
        row: usize,
    },
    NoTurning {
        station: String,
        phase: Phase,
        source_name: &'static str,
        turned_deg: f64,
        row: usize,
    },
    DegenerateRow {
        row: usize,
    },
    MissingPhase {
        phase: Phase,
    },
    NotRightHanded,
    Unobservable(String),
    TooManyOutliers {
        station: String,
        excluded: usize,
        rows: usize,
    },
}

impl std::fmt::Display for CalibrationError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            CalibrationError::NoRows => write!(f, "the session has no rows"),
            CalibrationError::TooFewRows {
                station,
                phase,
                rows,
                ..
            } => write!(
                f,
                "phase {phase} of station {station} has {rows} row(s); a circle needs at least {MIN_CIRCLE_ROWS}"
            ),
            CalibrationError::PhaseMismatch {
                station,
                phase,
                axis,
                tilt_deg,
                ..
            } => write!(
                f,
                "phase {phase} of station {station}: the AHRS puts the {axis} axis {tilt_deg:.1} deg from the vertical (more than {MAX_PHASE_TILT_DEG} deg); the row does not belong to this phase"
            ),
            CalibrationError::DegenerateCircle {
                station,
                phase,
                radius_mm,
                rows,
                ..
            } => write!(
                f,
                "phase {phase} of station {station}: the points of o do not define a circle (radius {radius_mm:.3} mm over {rows} rows); place the target away from the turntable axis and turn it"
            ),
            CalibrationError::NoTurning {
                station,
                phase,
                source_name,
                turned_deg,
                ..
            } => write!(
                f,
                "phase {phase} of station {station}: the {source_name} shows no turning ({turned_deg:.3} deg in all), so the axis sign is unknown"
            ),
            CalibrationError::DegenerateRow { .. } => write!(
                f,
                "the three points of this row are collinear or coincident"
            ),
            CalibrationError::MissingPhase { phase } => write!(
                f,
                "the paper method needs a {phase} phase; the session has none"
            ),
            CalibrationError::NotRightHanded => write!(
                f,
                "the three turntable axes do not form a right-handed frame (the direction cosines give a reflection)"
            ),
            CalibrationError::Unobservable(what) => write!(f, "unobservable: {what}"),
            CalibrationError::TooManyOutliers {
                station,
                excluded,
                rows,
            } => write!(
                f,
                "station {station}: {excluded} of {rows} rows are outliers, more than the method will drop; the session is inconsistent"
            ),
        }
    }
}

impl std::error::Error for CalibrationError {}

impl CalibrationError {
    /// The row the problem is located at, if any.
    pub fn row(&self) -> Option<usize> {
        match self {
            CalibrationError::TooFewRows { row, .. }
            | CalibrationError::PhaseMismatch { row, .. }
            | CalibrationError::DegenerateCircle { row, .. }
            | CalibrationError::NoTurning { row, .. }
            | CalibrationError::DegenerateRow { row } => Some(*row),
            _ => None,
        }
    }
}

const AXIS_NAMES: [&str; 3] = ["x_b", "y_b", "z_b"];

/// Checks both methods share: every turntable phase has enough rows for a
/// circle and its rows have that phase's b axis near the vertical. Returns
/// every problem found.
pub fn validate(session: &Session) -> Result<(), Vec<CalibrationError>> {
    if session.rows.is_empty() {
        return Err(vec![CalibrationError::NoRows]);
    }
    let mut errors = Vec::new();
    for g in session.groups() {
        let Some(axis) = g.phase.body_axis() else {
            continue;
        };
        let station = session.stations[g.station].clone();
        if g.rows.len() < MIN_CIRCLE_ROWS {
            errors.push(CalibrationError::TooFewRows {
                station: station.clone(),
                phase: g.phase,
                rows: g.rows.len(),
                row: g.rows[0],
            });
        }
        for &i in &g.rows {
            let tilt = axis_tilt_from_vertical(&session.rows[i].c_b_g, axis).to_degrees();
            if tilt > MAX_PHASE_TILT_DEG {
                errors.push(CalibrationError::PhaseMismatch {
                    station: station.clone(),
                    phase: g.phase,
                    axis: AXIS_NAMES[axis],
                    tilt_deg: tilt,
                    row: i,
                });
            }
        }
    }
    if errors.is_empty() {
        Ok(())
    } else {
        Err(errors)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::Euler;

    #[test]
    fn phase_names_round_trip() {
        for p in Phase::ALL {
            assert_eq!(Phase::parse(p.as_str()), Some(p));
        }
        assert_eq!(Phase::parse("turntable-w"), None);
        assert_eq!(Phase::TurntableY.body_axis(), Some(1));
    }

    #[test]
    fn tilt_of_the_body_axes() {
        let level = Euler::from_deg(33.0, 0.0, 0.0).c_b_g();
        assert!(axis_tilt_from_vertical(&level, 2) < 1e-12);
        assert!((axis_tilt_from_vertical(&level, 0).to_degrees() - 90.0).abs() < 1e-9);
        let pitched = Euler::from_deg(0.0, 0.5, 0.0).c_b_g();
        assert!((axis_tilt_from_vertical(&pitched, 2).to_degrees() - 0.5).abs() < 1e-9);
        // y_b vertical (pitch 90) upside or downside.
        let up = Euler::from_deg(10.0, 89.0, 0.0).c_b_g();
        assert!((axis_tilt_from_vertical(&up, 1).to_degrees() - 1.0).abs() < 1e-9);
        let down = Euler::from_deg(10.0, -89.0, 0.0).c_b_g();
        assert!((axis_tilt_from_vertical(&down, 1).to_degrees() - 1.0).abs() < 1e-9);
    }

    #[test]
    fn eq8_is_referred_back_for_other_geometries() {
        let t = TargetGeometry::new([
            Vector3::new(0.01, 0.0, 0.0),
            Vector3::new(0.0, 0.05, 0.0),
            Vector3::new(0.0, 0.0, 0.04),
        ])
        .unwrap();
        let r = so3::exp(&Vector3::new(0.2, 0.5, -1.0));
        let p = Vector3::new(3.0, 1.0, 0.0);
        let measured = t.points.map(|q| r * q + p);
        assert!((t.c_t_n_eq8(&measured).unwrap() - r).amax() < 1e-12);
        assert!(t.rigidity_errors(&measured).iter().all(|e| e.abs() < 1e-15));
    }
}
