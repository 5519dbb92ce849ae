//! The paper's method (section 2.2), step by step.
//!
//! 1. For each turntable phase, the least-squares circle traced by the
//!    target origin o; its normal is the turntable axis in n, taken as that
//!    phase's b axis. Its sign comes from the turning sense, read twice from
//!    the data: from the order in which o goes round the circle, and from
//!    the AHRS attitude changes between steps (the component of each step's
//!    rotation along the b axis). Nothing is assumed about how the operator
//!    turned the table.
//! 2. The direction cosines of that b axis against the t axes (eq. 8 target
//!    frames, averaged over the phase's steps) are a row of `C_t^b`, rows in
//!    the order x_b, y_b, z_b (eq. 11-12 with the corrected row order).
//! 3. The raw matrix is projected onto the nearest rotation; its distance
//!    from orthogonal is reported.
//! 4. Per pose, `C_g^n = (C_b^g C_t^b C_n^t)^T`; a station's `C_g^n` is the
//!    mean of its poses' matrices projected onto a rotation (a station
//!    without pose rows uses its turntable rows).
//!
//! The method's dominant error is that a placement's b axis is only roughly
//! parallel to the turntable axis; [`PhaseFit::misalignment`] is that angle
//! as the AHRS sees it.

use super::geometry::{CircleFit, fit_circle};
use super::stats::{AngleStats, wrap_pi};
use super::{
    CalibrationError, Group, Phase, PoseEstimate, Session, TargetGeometry, axis_tilt_from_vertical,
    row_c_g_n, so3, validate,
};
use crate::conventions::{Table2Angles, nearest_rotation};
use nalgebra::{Matrix3, Vector3};

/// A circle radius below this (m) leaves the axis undefined.
pub const MIN_CIRCLE_RADIUS_M: f64 = 1e-3;
/// A phase must turn at least this much (rad) for its sense to be read.
pub const MIN_TURN_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;

/// One turntable phase at one station.
#[derive(Debug, Clone, PartialEq)]
pub struct PhaseFit {
    pub station: usize,
    pub phase: Phase,
    /// Indices into [`Session::rows`], in step order.
    pub rows: Vec<usize>,
    /// The circle traced by o (points in n).
    pub circle: CircleFit,
    /// The b axis in n: the circle normal, signed by the turning sense.
    pub axis_n: Vector3<f64>,
    /// Angle the AHRS saw the assembly turn about +b axis over the phase (rad).
    pub ahrs_turn: f64,
    /// Angle o turned about `axis_n` over the phase, from the points (rad).
    pub points_turn: f64,
    /// The b axis's direction cosines against x_t, y_t, z_t, averaged over
    /// the phase's steps: one row of the raw `C_t^b`.
    pub direction_cosines: Vector3<f64>,
    /// Mean angle (rad) between the b axis and the vertical by the AHRS:
    /// the misalignment between that axis and the (levelled) turntable
    /// axis, which this method takes to be the same line.
    pub misalignment: f64,
}

/// A station's `C_g^n` by the paper method.
#[derive(Debug, Clone, PartialEq)]
pub struct PaperStation {
    pub station: usize,
    /// Mean of the per-pose matrices, projected onto a rotation.
    pub c_g_n: Matrix3<f64>,
    pub angles: Table2Angles,
    /// Sample standard deviation of the per-pose yaw, pitch, roll (rad).
    pub sigma: [f64; 3],
    /// Pose rows used (0: the turntable rows were used instead).
    pub poses: usize,
    pub per_pose: Vec<PoseEstimate>,
    /// Table 3: statistics of the per-pose yaw, pitch, roll (rad).
    pub stats: [AngleStats; 3],
    /// How far the mean matrix was from orthogonal before projection.
    pub orthogonality_residual: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct PaperSolution {
    /// In the order x, y, z of the b axis they give (stations' groups of one
    /// phase are adjacent).
    pub phases: Vec<PhaseFit>,
    /// The direction cosines as the paper prints them: rows x_b, y_b, z_b.
    pub c_t_b_raw: Matrix3<f64>,
    /// The nearest proper rotation to `c_t_b_raw`.
    pub c_t_b: Matrix3<f64>,
    /// Largest deviation of a singular value of `c_t_b_raw` from 1.
    pub orthogonality_residual: f64,
    pub stations: Vec<PaperStation>,
}

/// Fits one turntable phase: circle, signed axis, direction cosines.
pub fn fit_phase(
    session: &Session,
    target: &TargetGeometry,
    group: &Group,
) -> Result<PhaseFit, CalibrationError> {
    let axis = group.phase.body_axis().expect("a turntable phase");
    let station = session.stations[group.station].clone();
    let first = group.rows[0];
    if group.rows.len() < super::MIN_CIRCLE_ROWS {
        return Err(CalibrationError::TooFewRows {
            station,
            phase: group.phase,
            rows: group.rows.len(),
            row: first,
        });
    }
    let rows: Vec<&super::Observation> = group.rows.iter().map(|&i| &session.rows[i]).collect();
    let o: Vec<Vector3<f64>> = rows.iter().map(|r| r.points[0]).collect();
    let degenerate = |radius: f64| CalibrationError::DegenerateCircle {
        station: station.clone(),
        phase: group.phase,
        radius_mm: radius * 1e3,
        rows: rows.len(),
        row: first,
    };
    let circle = fit_circle(&o).ok_or_else(|| degenerate(0.0))?;
    let wide = circle.radius >= MIN_CIRCLE_RADIUS_M;
    if !wide {
        return Err(degenerate(circle.radius));
    }
    // Turning sense from the points: angle about the (unsigned) normal.
    let points_turn = circle.turned_angle();
    // ... and from the AHRS: each step's rotation, in b, along the b axis.
    let mut e = Vector3::zeros();
    e[axis] = 1.0;
    let ahrs_turn: f64 = rows
        .windows(2)
        .map(|w| so3::log(&(w[0].c_b_g.transpose() * w[1].c_b_g)).dot(&e))
        .sum();
    for (source_name, turned) in [("AHRS", ahrs_turn), ("tracker", points_turn)] {
        let turns = turned.abs() >= MIN_TURN_RAD;
        if !turns {
            return Err(CalibrationError::NoTurning {
                station: station.clone(),
                phase: group.phase,
                source_name,
                turned_deg: turned.to_degrees(),
                row: first,
            });
        }
    }
    // The body turned by ahrs_turn about +axis; o turned by points_turn
    // about +normal. The same physical rotation, so +axis is the normal
    // times the product of the signs.
    let sign = points_turn.signum() * ahrs_turn.signum();
    let axis_n = circle.normal * sign;
    let mut cosines = Vector3::zeros();
    for (k, r) in rows.iter().enumerate() {
        let c_t_n = target
            .c_t_n_eq8(&r.points)
            .ok_or(CalibrationError::DegenerateRow { row: group.rows[k] })?;
        // Rows of C_n^t are the t axes in n: C_n^t a^n = (a.x_t, a.y_t, a.z_t).
        cosines += c_t_n.transpose() * axis_n;
    }
    cosines /= rows.len() as f64;
    let misalignment = rows
        .iter()
        .map(|r| axis_tilt_from_vertical(&r.c_b_g, axis))
        .sum::<f64>()
        / rows.len() as f64;
    Ok(PhaseFit {
        station: group.station,
        phase: group.phase,
        rows: group.rows.clone(),
        circle,
        axis_n,
        ahrs_turn,
        points_turn: points_turn * sign,
        direction_cosines: cosines,
        misalignment,
    })
}

/// Per-pose `C_g^n` matrices, their projected mean and Table 3 statistics.
pub fn station_from_rows(
    session: &Session,
    station: usize,
    rows: &[usize],
    poses: usize,
    c_t_n: impl Fn(usize) -> Option<Matrix3<f64>>,
    c_t_b: &Matrix3<f64>,
) -> Result<PaperStation, CalibrationError> {
    let mut per_pose = Vec::with_capacity(rows.len());
    let mut sum = Matrix3::zeros();
    for &i in rows {
        let s = c_t_n(i).ok_or(CalibrationError::DegenerateRow { row: i })?;
        let c = row_c_g_n(&session.rows[i].c_b_g, c_t_b, &s);
        sum += c;
        per_pose.push(PoseEstimate {
            row: i,
            c_g_n: c,
            angles: Table2Angles::from_c_g_n(&c),
        });
    }
    let mean = nearest_rotation(&(sum / rows.len() as f64));
    let angles = Table2Angles::from_c_g_n(&mean.rotation);
    let pick = |f: fn(&Table2Angles) -> f64| {
        let reference = f(&angles);
        // Unwrap around the station's angle so that yaw near +-180 is safe.
        let v: Vec<f64> = per_pose
            .iter()
            .map(|p| reference + wrap_pi(f(&p.angles) - reference))
            .collect();
        AngleStats::of(&v)
    };
    let stats = [pick(|a| a.yaw), pick(|a| a.pitch), pick(|a| a.roll)];
    Ok(PaperStation {
        station,
        c_g_n: mean.rotation,
        angles,
        sigma: [stats[0].sd_sample, stats[1].sd_sample, stats[2].sd_sample],
        poses,
        per_pose,
        stats,
        orthogonality_residual: mean.orthogonality_residual,
    })
}

/// The paper method on a whole session.
pub fn solve_paper(
    session: &Session,
    target: &TargetGeometry,
) -> Result<PaperSolution, CalibrationError> {
    validate(session).map_err(|mut e| e.swap_remove(0))?;
    let groups = session.groups();
    let mut phases = Vec::new();
    let mut raw = Matrix3::zeros();
    for phase in Phase::TURNTABLE {
        let axis = phase.body_axis().expect("turntable phase");
        let fits: Vec<PhaseFit> = groups
            .iter()
            .filter(|g| g.phase == phase)
            .map(|g| fit_phase(session, target, g))
            .collect::<Result<_, _>>()?;
        if fits.is_empty() {
            return Err(CalibrationError::MissingPhase { phase });
        }
        let mean = fits
            .iter()
            .map(|f| f.direction_cosines)
            .sum::<Vector3<f64>>()
            / fits.len() as f64;
        raw.set_row(axis, &mean.transpose());
        phases.extend(fits);
    }
    let nr = nearest_rotation(&raw);
    if nr.was_reflection {
        return Err(CalibrationError::NotRightHanded);
    }
    let c_t_b = nr.rotation;
    let eq8 = |i: usize| target.c_t_n_eq8(&session.rows[i].points);
    let mut stations = Vec::new();
    for s in 0..session.stations.len() {
        let pose_rows: Vec<usize> = groups
            .iter()
            .filter(|g| g.station == s && g.phase == Phase::Pose)
            .flat_map(|g| g.rows.iter().copied())
            .collect();
        let (rows, poses) = if pose_rows.is_empty() {
            let all: Vec<usize> = groups
                .iter()
                .filter(|g| g.station == s)
                .flat_map(|g| g.rows.iter().copied())
                .collect();
            (all, 0)
        } else {
            let n = pose_rows.len();
            (pose_rows, n)
        };
        if rows.is_empty() {
            continue;
        }
        stations.push(station_from_rows(session, s, &rows, poses, eq8, &c_t_b)?);
    }
    Ok(PaperSolution {
        phases,
        c_t_b_raw: raw,
        c_t_b,
        orthogonality_residual: nr.orthogonality_residual,
        stations,
    })
}
