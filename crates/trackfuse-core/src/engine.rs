//! The fusion engine: AHRS samples and tracker reports in, one fused state
//! per AHRS sample out. Pure: no I/O, no clock, no allocation per sample.
//!
//! Feed reports with [`Engine::on_tracker`] as they become known and
//! samples with [`Engine::on_ahrs`]; a report is applied at its own time
//! inside the AHRS interval it falls in, so a fix that is older than the
//! sample is carried forward to the sample's time by the inertial solution,
//! never held. Reports must come in time order and no later than the first
//! AHRS sample after them (replay merges the files that way; the daemon
//! re-runs the engine from a short history for late ones).

use super::earth::Earth;
use super::filter::{
    B, ErrorStateFilter, FixModel, HEADING, N, NoiseModel, PSI, TAU, TimeOffsetModel, V, Weighed,
};
use super::fused::{FusedState, Mode};
use super::mechanization::{ForcePolynomial, NavState, advance};
use super::noise_estimate::{MOVING_SPEED_MPS, NoiseEstimator, ProbeStart};
use super::samples::{AhrsSample, TrackerReport};
use super::steps::{NoObserver, StepObserver};
use super::time::Timestamp;
use super::time_offset::{FixSample, NuisanceModel, TimeOffsetEstimator};
use nalgebra::{Matrix3, Vector3};

/// Intervals between AHRS samples longer than this are bridged by a
/// straight line instead of the parabola, with extra velocity uncertainty.
pub const AHRS_GAP_S: f64 = 0.1;
/// Acceleration uncertainty assumed across such a gap, m/s^2 (1 sigma).
pub const AHRS_GAP_ACCEL_SIGMA: f64 = 1.0;
/// Two successive AHRS intervals differing by more than this factor are
/// bridged by a straight line instead of the parabola.
pub const MAX_SPACING_RATIO: f64 = 4.0;
/// Intervals between AHRS samples longer than this are not bridged at
/// all: without inertial data the position and velocity at the end are
/// unknown (a straight line over half a second puts the vehicle metres
/// off), so the solution restarts from the newest fix of the gap, keeping
/// the accelerometer bias and tilt estimates; with no fix in the gap the
/// output is invalid until the next one.
pub const AHRS_GAP_RESET_S: f64 = 0.25;
/// Two fixes at most this far apart give the restarted solution its
/// velocity by differencing.
pub const MAX_DIFFERENCING_S: f64 = 0.05;
/// Turn rate uncertainty assumed right after such a restart, rad/s: the
/// reflector's velocity differs from the accelerometer's by the turn rate
/// times the lever arm.
pub const GAP_TURN_RATE_SIGMA: f64 = 0.3;
/// Fewest consecutive rejected fixes before a re-initialisation.
pub const REJECT_RESET_MIN_FIXES: u32 = 3;
/// Below [`STANDING_SPEED_MPS`] of both the accelerometer centre and the
/// reflector, the vehicle counts as standing still: nothing shows the
/// heading error, which is then held. (A body that rocks on its suspension
/// moves the reflector by a few mm/s; that tilts the lever arm, which says
/// almost nothing about the heading and would only feed it noise.)
pub use super::time_offset::STANDING_SPEED_MPS;
/// A fix's change of the corrected force below this, m/s^2, leaves the
/// interval's force polynomial as it is.
pub const FORCE_REBUILD_MPS2: f64 = 1e-4;
/// Gravity's order of magnitude, for the force change an attitude-error
/// change makes.
const STANDARD_GRAVITY_MPS2: f64 = 9.81;
/// The covariance is propagated at least this often, s (and to every fix).
pub const COVARIANCE_STEP_S: f64 = 0.01;
/// Consecutive fixes outside the gate that agree with each other (a
/// straight line in time through their residuals, within their noise)
/// re-initialise the position and velocity at once: dead reckoning has
/// drifted past the gate, or the AHRS heading stepped, and the fixes say
/// where the reflector is.
pub const AGREEING_RUN: usize = 3;
/// Specific force beyond this (50 g, m/s^2) is not a measurement: refused.
pub const MAX_SPECIFIC_FORCE: f64 = 500.0;
/// Fixes farther than this from n's origin (the tracker), m, are refused.
pub const MAX_FIX_RANGE_M: f64 = 10_000.0;
/// Time constant of the low-pass on the lever arm's rate of change, s: the
/// rate is a difference of two attitudes 5 ms apart, and their sample noise
/// would otherwise dominate the reflector velocity.
pub const LEVER_RATE_TIME_S: f64 = 0.02;
/// Capacity of the queue of reports waiting for the next AHRS sample.
pub const PENDING_CAPACITY: usize = 64;

/// Everything the engine needs to know, in SI units.
#[derive(Debug, Clone, PartialEq)]
pub struct EngineConfig {
    pub earth: Earth,
    /// `C_g^n`, a proper rotation.
    pub c_g_n: Matrix3<f64>,
    /// Reflector position in b relative to the accelerometer centre, m.
    pub lever_arm_b: Vector3<f64>,
    /// No accepted fix for longer than this: the beam counts as occluded.
    pub tracker_timeout_ns: i64,
    /// This long after the last accepted fix the output becomes invalid.
    pub max_dead_reckoning_ns: i64,
    /// Tracker noise, 1 sigma per axis: `constant + per_metre * range`,
    /// range measured from n's origin (the tracker head), m and m/m.
    pub tracker_noise_m: f64,
    pub tracker_noise_per_m: f64,
    /// Mahalanobis distance beyond which a fix is rejected.
    pub gate: f64,
    /// Rejections spanning this long (and at least
    /// [`REJECT_RESET_MIN_FIXES`]) re-initialise the position from the fix.
    pub reject_reset_ns: i64,
    pub noise: NoiseModel,
    /// The tracker's time offset against the AHRS, estimated or frozen.
    pub time_offset: TimeOffsetModel,
    /// Raise the accelerometer noise density above `noise.accel_density`
    /// to what dead reckoning through virtual occlusions shows
    /// (`crate::noise_estimate`).
    pub estimate_accel_noise: bool,
}

/// Why the engine refused a sample or report (it is skipped, counted, and
/// the engine state is unchanged).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refused {
    NonFinite,
    /// Outside what the sensor can physically report (|f| over 50 g, pitch
    /// beyond +-90 deg, a fix more than 10 km away).
    OutOfRange,
    NotAfterPrevious,
}

/// Counters: what the engine did with its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct EngineStats {
    pub ahrs_samples: u64,
    pub ahrs_rejected: u64,
    pub ahrs_gaps: u64,
    pub fixes_accepted: u64,
    /// Fixes outside the Mahalanobis gate.
    pub fixes_rejected: u64,
    /// Reports older than the engine's state, or out of order.
    pub reports_late: u64,
    pub reports_rejected: u64,
    pub reports_overflowed: u64,
    pub lost_reports: u64,
    pub reacquisitions: u64,
    /// Re-initialisations after persistent rejection or invalid periods.
    pub resets: u64,
    /// Of those, the ones made from a run of agreeing fixes outside the
    /// gate ([`AGREEING_RUN`]).
    pub run_resets: u64,
    /// Normalised innovation squared of the fixes accepted by the gate.
    pub innovations: InnovationStats,
}

/// What the filter has found about the installation: each estimate with
/// its 1 sigma, SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Estimates {
    /// How much later the tracker's fixes are stamped than the AHRS's
    /// samples of the same instant, beyond what the time stamps already
    /// had subtracted (`tracker.latency_ms` live; a recording's stamps in
    /// replay), s.
    pub time_offset_s: f64,
    pub time_offset_sigma_s: f64,
    /// Whether the offset is estimated (else it is held at its prior).
    pub time_offset_estimated: bool,
    /// AHRS heading minus the heading the alignment was made with, rad
    /// (positive: the AHRS's heading is turned counter-clockwise).
    pub heading_error_rad: f64,
    pub heading_sigma_rad: f64,
    /// AHRS tilt error about east and north, rad.
    pub tilt_rad: [f64; 2],
    pub tilt_sigma_rad: [f64; 2],
    /// Accelerometer bias in b, m/s^2.
    pub bias_mps2: Vector3<f64>,
    pub bias_sigma_mps2: Vector3<f64>,
    /// The accelerometer white noise density in use and the configured
    /// one, m/s^2/sqrt(Hz).
    pub accel_noise_density: f64,
    pub accel_noise_configured: f64,
    /// Virtual occlusions that measured it so far.
    pub accel_noise_probes: u64,
}

impl Estimates {
    /// What the engine starts from before any fix: the priors of `cfg`.
    pub fn prior(cfg: &EngineConfig) -> Self {
        let f = ErrorStateFilter::new(cfg.noise, cfg.time_offset, Vector3::zeros());
        Engine::<NoObserver>::estimates_of(&f, &NoiseEstimator::new(cfg.noise.accel_density))
    }
}

/// Upper bounds of the [`InnovationStats`] buckets: the 5, 25, 50, 75, 90,
/// 95, 99 and 99.9 % quantiles of chi-square with 3 degrees of freedom, so
/// that a filter whose covariance is honest puts those fractions of its
/// fixes at or below each bound.
pub const NIS_BUCKET_BOUNDS: [f64; 8] = [0.352, 1.213, 2.366, 4.108, 6.251, 7.815, 11.345, 16.266];

/// A cumulative histogram of the normalised innovation squared (NIS,
/// `r^T S^-1 r`) of accepted fixes: plain counters, so the engine stays
/// copyable and allocation-free.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct InnovationStats {
    pub count: u64,
    /// Sum of the NIS values in millionths (an integer keeps the stats
    /// `Eq`; 1e-6 is far below anything the sum is read for).
    pub sum_micro: u64,
    /// `le[i]`: fixes with NIS at or below `NIS_BUCKET_BOUNDS[i]`.
    pub le: [u64; 8],
}

impl InnovationStats {
    pub fn record(&mut self, nis: f64) {
        self.count += 1;
        self.sum_micro = self
            .sum_micro
            .saturating_add((nis.max(0.0) * 1e6).round() as u64);
        for (n, bound) in self.le.iter_mut().zip(NIS_BUCKET_BOUNDS) {
            if nis <= bound {
                *n += 1;
            }
        }
    }

    pub fn sum(&self) -> f64 {
        self.sum_micro as f64 * 1e-6
    }
}

#[derive(Debug, Clone, Copy)]
struct Node {
    t: Timestamp,
    c_b_g: Matrix3<f64>,
    f_b: Vector3<f64>,
    /// The specific force in g as measured, uncorrected.
    f_g_raw: Vector3<f64>,
}

#[derive(Debug, Clone, Copy)]
struct LastFix {
    t: Timestamp,
    /// Fix minus the filter's posterior reflector position at the fix time:
    /// added to the filter's solution, it carries the fix forward.
    offset: Vector3<f64>,
    /// Reflector covariance diagonal just after the update, and the fix's
    /// own noise variance.
    post_var: Vector3<f64>,
    fix_var: Vector3<f64>,
}

/// A fixed-capacity FIFO of reports (no allocation).
#[derive(Debug, Clone)]
struct ReportQueue {
    buf: [TrackerReport; PENDING_CAPACITY],
    head: usize,
    len: usize,
}

impl ReportQueue {
    fn new() -> Self {
        Self {
            buf: [TrackerReport {
                t: Timestamp(0),
                position: None,
            }; PENDING_CAPACITY],
            head: 0,
            len: 0,
        }
    }
    fn push(&mut self, r: TrackerReport) -> bool {
        let overflow = self.len == PENDING_CAPACITY;
        if overflow {
            self.head = (self.head + 1) % PENDING_CAPACITY;
            self.len -= 1;
        }
        self.buf[(self.head + self.len) % PENDING_CAPACITY] = r;
        self.len += 1;
        !overflow
    }
    fn peek(&self) -> Option<&TrackerReport> {
        (self.len > 0).then(|| &self.buf[self.head])
    }
    fn last(&self) -> Option<&TrackerReport> {
        (self.len > 0).then(|| &self.buf[(self.head + self.len - 1) % PENDING_CAPACITY])
    }
    fn pop(&mut self) -> Option<TrackerReport> {
        let r = *self.peek()?;
        self.head = (self.head + 1) % PENDING_CAPACITY;
        self.len -= 1;
        Some(r)
    }
}

/// What [`Engine::drain_until`] found among the queued reports.
struct Drained {
    newest: Option<(Timestamp, Vector3<f64>)>,
    previous: Option<(Timestamp, Vector3<f64>)>,
    lost_after: bool,
}

/// Number of sensor-error states: bias, attitude error, time offset.
const SENSOR_STATES: usize = N - B;

/// Bias, attitude-error and time-offset estimates kept across a solution
/// restart after a long AHRS gap (they describe the sensors, not the
/// motion).
#[derive(Debug, Clone, Copy)]
struct SensorErrors {
    bias: Vector3<f64>,
    psi: Vector3<f64>,
    tau: f64,
    accel_density: f64,
    cov: nalgebra::SMatrix<f64, SENSOR_STATES, SENSOR_STATES>,
}

impl SensorErrors {
    fn of(f: &ErrorStateFilter) -> Self {
        Self {
            bias: f.bias,
            psi: f.psi(),
            tau: f.tau,
            accel_density: f.accel_density,
            cov: f
                .cov
                .fixed_view::<SENSOR_STATES, SENSOR_STATES>(B, B)
                .into_owned(),
        }
    }

    fn restore(&self, f: &mut ErrorStateFilter) {
        f.bias = self.bias;
        f.set_psi(self.psi);
        f.tau = self.tau;
        f.accel_density = self.accel_density;
        f.cov
            .fixed_view_mut::<SENSOR_STATES, SENSOR_STATES>(B, B)
            .copy_from(&self.cov);
    }
}

/// A fix outside the gate, kept to see whether the next ones agree.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    t: Timestamp,
    /// Fix minus prediction, n, m.
    residual: Vector3<f64>,
    /// The fix's noise variance per axis.
    var: Vector3<f64>,
}

/// The last [`AGREEING_RUN`] consecutive fixes outside the gate.
#[derive(Debug, Clone, Copy)]
struct CandidateRun {
    buf: [Candidate; AGREEING_RUN],
    len: usize,
}

impl CandidateRun {
    fn new() -> Self {
        Self {
            buf: [Candidate {
                t: Timestamp(0),
                residual: Vector3::zeros(),
                var: Vector3::zeros(),
            }; AGREEING_RUN],
            len: 0,
        }
    }

    fn clear(&mut self) {
        self.len = 0;
    }

    fn push(&mut self, c: Candidate) {
        if self.len == AGREEING_RUN {
            self.buf.copy_within(1.., 0);
            self.len -= 1;
        }
        self.buf[self.len] = c;
        self.len += 1;
    }

    /// The velocity error (n, m/s) and its variance per axis if the run is
    /// full and its residuals lie on a straight line in time within their
    /// noise (chi-square of the line fit at most `gate2`, 3 degrees of
    /// freedom for three 3-D fixes).
    fn agreeing(&self, gate2: f64) -> Option<(Vector3<f64>, Vector3<f64>)> {
        if self.len < AGREEING_RUN {
            return None;
        }
        let [a, b, c] = &self.buf;
        let (t1, t2, t3) = (0.0, b.t.secs_since(a.t), c.t.secs_since(a.t));
        if !(t3 > t2 && t2 > t1) {
            return None;
        }
        // The residual's component that no straight line explains: its
        // projection on (t2 - t3, t3 - t1, t1 - t2), orthogonal to both
        // (1, 1, 1) and the times.
        let w = [t2 - t3, t3 - t1, t1 - t2];
        let mut chi2 = 0.0;
        for axis in 0..3 {
            let proj = w[0] * a.residual[axis] + w[1] * b.residual[axis] + w[2] * c.residual[axis];
            let var =
                w[0] * w[0] * a.var[axis] + w[1] * w[1] * b.var[axis] + w[2] * w[2] * c.var[axis];
            chi2 += proj * proj / var;
        }
        if chi2.is_nan() || chi2 > gate2 {
            return None;
        }
        // Least-squares slope (equal weights), and its variance.
        let mean_t = (t1 + t2 + t3) / 3.0;
        let dt = [t1 - mean_t, t2 - mean_t, t3 - mean_t];
        let sxx: f64 = dt.iter().map(|d| d * d).sum();
        let slope = (a.residual * dt[0] + b.residual * dt[1] + c.residual * dt[2]) / sxx;
        let var =
            (a.var * dt[0].powi(2) + b.var * dt[1].powi(2) + c.var * dt[2].powi(2)) / (sxx * sxx);
        Some((slope, var))
    }
}

/// The filtered solution, once a first fix has arrived.
#[derive(Debug, Clone)]
struct Solution {
    t: Timestamp,
    /// Time the covariance has been propagated to (at most
    /// [`COVARIANCE_STEP_S`] before `t`).
    cov_t: Timestamp,
    nav: NavState,
    filter: ErrorStateFilter,
    /// The inertial solution alone: the accelerometer centre moved by the
    /// mechanization's increments and never by a fix (the time offset's
    /// second differences are taken of it, `crate::time_offset`).
    inertial: NavState,
}

impl Solution {
    /// Finite, and within 10,000 km / 10,000 km/s: anything else is a
    /// numerical accident, never a position.
    fn nav_is_sane(&self) -> bool {
        // Two loops rather than a chained iterator: the chain's `try_fold`
        // is not always inlined (0.8 % of a replay's instructions when it
        // was not), and this runs at every sample.
        let sane = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite() && x.abs() < 1e7);
        sane(&self.nav.p_n) && sane(&self.nav.v_g)
    }

    fn is_healthy(&self) -> bool {
        self.filter.is_healthy() && self.nav_is_sane()
    }

    /// The fix `z` at `t` (variance `r` per axis of n) as this solution
    /// predicts it, and its innovation for the gate (`None`: the filter
    /// cannot weigh it).
    fn predict_fix(
        &self,
        cfg: &EngineConfig,
        lever_rate_g: &Vector3<f64>,
        t: Timestamp,
        z: Vector3<f64>,
        r: Vector3<f64>,
        iv: &Interval,
    ) -> (FixPrediction, Option<Weighed>) {
        let c_g_n = cfg.c_g_n;
        let lever_meas = iv.lever_at(t);
        let lever_rate_n = c_g_n * lever_rate_g;
        let lever_g = self.filter.correct_vector(&lever_meas);
        let lever_cols = ErrorStateFilter::lever_columns(&c_g_n, &lever_g);
        // The reflector's velocity and acceleration at the fix: the fix
        // saw the reflector `tau` before its time stamp.
        let tau_in = t.secs_since(iv.t_k);
        let v_r = c_g_n * self.nav.v_g + lever_rate_n;
        let a_r = c_g_n * (iv.force.at(tau_in) + cfg.earth.kinematic_acceleration(&self.nav.v_g));
        let tau = self.filter.tau;
        let predicted = self.nav.p_n + c_g_n * lever_g + reflector_shift(v_r, a_r, tau);
        let speed = self.nav.v_g.norm();
        let model = FixModel {
            lever_cols,
            h_v: -tau,
            h_tau: -v_r + a_r * tau,
            hold_heading: speed < STANDING_SPEED_MPS && v_r.norm() < STANDING_SPEED_MPS,
        };
        let residual = z - predicted;
        let inn = self.filter.innovation(residual, &r, &model);
        let fix = FixPrediction {
            t,
            z,
            r,
            c_g_n,
            lever_meas,
            lever_g,
            lever_cols,
            lever_rate_n,
            tau_in,
            v_r,
            a_r,
            speed,
            residual,
        };
        (fix, inn)
    }

    /// Updates the solution with a fix the gate accepted; returns whether
    /// the bias and attitude-error estimates moved the force enough to
    /// rebuild the interval for. With `estimate_accel_noise`, the noise
    /// estimator's virtual occlusions end at the fix first.
    fn update_with_fix(
        &mut self,
        fix: &FixPrediction,
        weighed: &Weighed,
        iv: &Interval,
        estimate_accel_noise: bool,
        noise_estimator: &mut NoiseEstimator,
    ) -> bool {
        let c_g_n = fix.c_g_n;
        if estimate_accel_noise {
            // Virtual occlusions whose horizon has come end at this
            // fix, measured against the prediction before its update.
            let claimed = fix.r + fix.v_r.component_mul(&fix.v_r) * self.filter.cov[(TAU, TAU)];
            let moving = fix.speed >= MOVING_SPEED_MPS;
            if noise_estimator.on_fix(fix.t, &fix.residual, &claimed, moving) > 0 {
                self.filter.accel_density = noise_estimator.density();
            }
        }
        let dx = self.filter.update(weighed);
        let (dp, dv) = (
            dx.fixed_rows::<3>(0).into_owned(),
            dx.fixed_rows::<3>(V).into_owned(),
        );
        self.nav.p_n += dp;
        self.nav.v_g += c_g_n.transpose() * dv;
        noise_estimator.on_correction(&dp, &dv);
        noise_estimator.refresh(
            &c_g_n,
            &iv.c_b_g_next,
            &iv.f_b_next,
            &self.filter.bias,
            &self.filter.psi(),
        );
        // The force over the rest of the interval (at most one AHRS
        // period) changes by the bias change plus the attitude-error
        // change times the force; below 10 ug that moves the position
        // by less than 2e-9 m, not worth rebuilding the interval for.
        let moved = dx.fixed_rows::<3>(B).norm()
            + dx.fixed_rows::<3>(PSI).norm() * fix.a_r.norm().max(STANDARD_GRAVITY_MPS2);
        moved > FORCE_REBUILD_MPS2
    }

    /// Starts a virtual occlusion at an accepted fix if the noise
    /// estimator wants one (`crate::noise_estimate`).
    fn start_noise_probe(
        &self,
        fix: &FixPrediction,
        iv: &Interval,
        noise_estimator: &mut NoiseEstimator,
    ) {
        if noise_estimator.wants_start(fix.t, fix.speed) {
            noise_estimator.start(probe_start(
                fix.t,
                &self.filter,
                &fix.lever_cols,
                &iv.c_b_n_next,
                &fix.c_g_n,
                &iv.force.at(fix.tau_in),
            ));
        }
    }

    /// Gives the time-offset estimator the accepted fix with the inertial
    /// solution at its time (for its second differences; `lever_rate_g` is
    /// the lever arm's lagged rate in g). On a new offset, moves the
    /// solution with the fix it follows and returns true.
    fn follow_time_offset(
        &mut self,
        fix: &FixPrediction,
        lever_rate_g: &Vector3<f64>,
        time_offset: &mut TimeOffsetEstimator,
    ) -> bool {
        let c_g_n = fix.c_g_n;
        let sample = FixSample {
            t: fix.t,
            z: fix.z,
            p_inertial: self.inertial.p_n + c_g_n * fix.lever_meas,
            v_inertial: c_g_n * (self.inertial.v_g + lever_rate_g),
            fix_var: fix.r.x,
            accel_density: self.filter.accel_density,
        };
        let Some((tau, sigma)) = time_offset.on_fix(&sample) else {
            return false;
        };
        // A new offset moves the fix the filter follows by the reflector's
        // velocity times the change: move the solution with it, so that
        // the prediction of the next fix is where it was (and the velocity
        // by the acceleration times it).
        let old = self.filter.tau;
        let delta = tau - old;
        self.nav.p_n += fix.v_r * delta - fix.a_r * (0.5 * (tau * tau - old * old));
        self.nav.v_g += c_g_n.transpose() * (fix.a_r * delta);
        self.filter.set_time_offset(tau, sigma);
        true
    }

    /// Re-initialises the position from the fix, moved to its time stamp's
    /// instant by the time offset, and with a `run` of agreeing fixes
    /// (their residuals' slope and its variance) the velocity too. The
    /// sensor-error estimates are kept.
    fn reinitialise_from_fix(
        &mut self,
        fix: &FixPrediction,
        run: Option<(Vector3<f64>, Vector3<f64>)>,
    ) {
        let c_g_n = fix.c_g_n;
        let z_at_t = fix.z - reflector_shift(fix.v_r, fix.a_r, self.filter.tau);
        match run {
            Some((slope, slope_var)) => {
                // The residuals' slope is the velocity error.
                self.filter.reset_position_velocity(fix.r, slope_var);
                self.nav.v_g += c_g_n.transpose() * slope;
            }
            None => self.filter.reset_position(fix.r),
        }
        self.nav.p_n = z_at_t - c_g_n * fix.lever_g;
        self.inertial = self.nav;
    }
}

/// The geometry of one AHRS interval `[t_k, t_k + h]`.
struct Interval {
    t_k: Timestamp,
    h: f64,
    force: ForcePolynomial,
    /// The same through the forces as measured: the time offset's inertial
    /// solution is integrated with them, so that nothing the filter
    /// learned from the (offset) fixes comes back in through its bias and
    /// attitude-error corrections.
    raw_force: ForcePolynomial,
    /// Lever arm in g by the measured attitude at both ends (linearly
    /// interpolated between them; the tilt correction is applied at use).
    lever_k: Vector3<f64>,
    lever_next: Vector3<f64>,
    /// Corrected attitude in n at the interval's end.
    c_b_n_next: Matrix3<f64>,
    /// The measured attitude and specific force at the interval's end.
    c_b_g_next: Matrix3<f64>,
    f_b_next: Vector3<f64>,
    extra_velocity_var: f64,
}

impl Interval {
    fn lever_at(&self, t: Timestamp) -> Vector3<f64> {
        let w = (t.secs_since(self.t_k) / self.h).clamp(0.0, 1.0);
        self.lever_k + (self.lever_next - self.lever_k) * w
    }
}

/// A fix and the solution's prediction of it: what the gate weighed, and
/// what the update or the re-initialisation after it starts from.
struct FixPrediction {
    t: Timestamp,
    z: Vector3<f64>,
    /// The fix's variance per axis of n, m^2.
    r: Vector3<f64>,
    /// `C_g^n` of the configuration.
    c_g_n: Matrix3<f64>,
    /// The lever arm in g by the measured attitude at `t`, and with the
    /// attitude-error estimate's correction before the fix.
    lever_meas: Vector3<f64>,
    lever_g: Vector3<f64>,
    /// The fix's columns for the attitude error
    /// ([`ErrorStateFilter::lever_columns`] of `lever_g`).
    lever_cols: Matrix3<f64>,
    /// The lever arm's rate in n, m/s.
    lever_rate_n: Vector3<f64>,
    /// The fix's time into the interval, s.
    tau_in: f64,
    /// The reflector's velocity and acceleration in n at the fix, before
    /// the update.
    v_r: Vector3<f64>,
    a_r: Vector3<f64>,
    /// The accelerometer centre's speed before the fix, m/s.
    speed: f64,
    /// The fix less its prediction, m.
    residual: Vector3<f64>,
}

/// The reflector's displacement back to `tau` before a fix's time stamp,
/// from its velocity and acceleration at the stamp: the fix saw it there.
fn reflector_shift(v_r: Vector3<f64>, a_r: Vector3<f64>, tau: f64) -> Vector3<f64> {
    -v_r * tau + a_r * (0.5 * tau * tau)
}

/// The fusion engine; `O` is told about every covariance step
/// ([`crate::steps`]; the smoother looks back over them), nobody by
/// default.
#[derive(Debug, Clone)]
pub struct Engine<O = NoObserver> {
    cfg: EngineConfig,
    prev: Option<Node>,
    cur: Option<Node>,
    pending: ReportQueue,
    last_report_t: Option<Timestamp>,
    solution: Option<Solution>,
    last_fix: Option<LastFix>,
    lost_since_fix: bool,
    reject_streak: Option<(Timestamp, u32)>,
    needs_reinit: bool,
    jump: Option<f64>,
    /// Sensor errors to start the next solution with (after a long gap).
    carried: Option<SensorErrors>,
    /// Low-passed d/dt of the lever arm in g, m/s.
    lever_rate_g: Vector3<f64>,
    /// Consecutive fixes outside the gate since the last accepted one.
    candidates: CandidateRun,
    /// The accelerometer noise the vehicle shows.
    noise_estimator: NoiseEstimator,
    /// The tracker's time offset against the AHRS.
    time_offset: TimeOffsetEstimator,
    /// The lever arm's rate one and two samples ago (the time offset's
    /// velocities are taken without the newest attitudes' noise, which the
    /// fix's own prediction holds).
    lever_rate_lag_g: [Vector3<f64>; 2],
    stats: EngineStats,
    observer: O,
}

impl Engine {
    pub fn new(cfg: EngineConfig) -> Self {
        Self::with_observer(cfg, NoObserver)
    }
}

impl<O: StepObserver> Engine<O> {
    /// An engine that tells `observer` about every covariance step.
    pub fn with_observer(cfg: EngineConfig, observer: O) -> Self {
        Engine {
            prev: None,
            cur: None,
            pending: ReportQueue::new(),
            last_report_t: None,
            solution: None,
            last_fix: None,
            lost_since_fix: false,
            reject_streak: None,
            needs_reinit: false,
            jump: None,
            carried: None,
            lever_rate_g: Vector3::zeros(),
            candidates: CandidateRun::new(),
            noise_estimator: NoiseEstimator::new(cfg.noise.accel_density),
            time_offset: TimeOffsetEstimator::new(cfg.time_offset, nuisance_model(&cfg.noise)),
            lever_rate_lag_g: [Vector3::zeros(); 2],
            stats: EngineStats::default(),
            observer,
            cfg,
        }
    }

    pub fn observer(&self) -> &O {
        &self.observer
    }

    pub fn observer_mut(&mut self) -> &mut O {
        &mut self.observer
    }

    pub fn config(&self) -> &EngineConfig {
        &self.cfg
    }

    pub fn stats(&self) -> EngineStats {
        self.stats
    }

    /// The estimated time offset of the fixes and its 1 sigma, s: a fix
    /// stamped `t` saw the reflector at `t - offset`.
    pub fn time_offset(&self) -> Option<(f64, f64)> {
        self.estimates()
            .map(|e| (e.time_offset_s, e.time_offset_sigma_s))
    }

    /// The accelerometer noise density a new solution starts with.
    fn accel_density(&self) -> f64 {
        if self.cfg.estimate_accel_noise {
            self.noise_estimator.density()
        } else {
            self.cfg.noise.accel_density
        }
    }

    /// Replaces the alignment `C_g^n` (a reload) and keeps the filter
    /// state where the tracker measures it, in n: the reflector position
    /// and the velocity carry on unchanged (the accelerometer position
    /// moves by the lever arm's turn, the velocity in g turns by the
    /// change), so the next fix agrees as well as the last one did. The
    /// attitude in n and every inertial increment from now on follow the
    /// new alignment. Covariances and sensor-error estimates are kept.
    pub fn set_alignment(&mut self, c_g_n: Matrix3<f64>) {
        let old = self.cfg.c_g_n;
        if let (Some(s), Some(cur)) = (self.solution.as_mut(), self.cur) {
            let lever_g = s.filter.corrected(&cur.c_b_g) * self.cfg.lever_arm_b;
            s.nav.p_n += (old - c_g_n) * lever_g;
            s.nav.v_g = c_g_n.transpose() * (old * s.nav.v_g);
        }
        self.cfg.c_g_n = c_g_n;
    }

    /// Estimated accelerometer bias (b, m/s^2) and attitude error (E, N,
    /// U, rad).
    pub fn error_estimates(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        self.solution
            .as_ref()
            .map(|s| (s.filter.bias, s.filter.psi()))
    }

    /// What the filter has found about the installation (time offset,
    /// heading error, tilt, bias, accelerometer noise), once a fix has
    /// started a solution; across a restart after an AHRS gap, what it
    /// carries into the next one.
    pub fn estimates(&self) -> Option<Estimates> {
        match (&self.solution, &self.carried) {
            (Some(s), _) => {
                Some(self.with_offset(Self::estimates_of(&s.filter, &self.noise_estimator)))
            }
            (None, Some(c)) => {
                let mut f =
                    ErrorStateFilter::new(self.cfg.noise, self.cfg.time_offset, Vector3::zeros());
                c.restore(&mut f);
                Some(self.with_offset(Self::estimates_of(&f, &self.noise_estimator)))
            }
            (None, None) => None,
        }
    }

    /// `e` with the time offset of the estimator beside the filter.
    fn with_offset(&self, mut e: Estimates) -> Estimates {
        let (tau, sigma) = self.time_offset.estimate();
        e.time_offset_s = tau;
        e.time_offset_sigma_s = sigma;
        e
    }

    fn estimates_of(f: &ErrorStateFilter, noise: &NoiseEstimator) -> Estimates {
        let sd = |i: usize| f.cov[(i, i)].max(0.0).sqrt();
        Estimates {
            time_offset_s: f.tau,
            time_offset_sigma_s: sd(TAU),
            time_offset_estimated: f.time_offset.is_estimated(),
            heading_error_rad: f.psi().z,
            heading_sigma_rad: sd(HEADING),
            tilt_rad: [f.psi().x, f.psi().y],
            tilt_sigma_rad: [sd(PSI), sd(PSI + 1)],
            bias_mps2: f.bias,
            bias_sigma_mps2: Vector3::new(sd(B), sd(B + 1), sd(B + 2)),
            accel_noise_density: f.accel_density,
            accel_noise_configured: f.noise.accel_density,
            accel_noise_probes: noise.finished(),
        }
    }

    /// Covariance of the reflector position in n, m^2, at the last sample.
    pub fn reflector_covariance(&self) -> Option<Matrix3<f64>> {
        let s = self.solution.as_ref()?;
        let cur = self.cur?;
        let lever = s.filter.corrected(&cur.c_b_g) * self.cfg.lever_arm_b;
        let cols = ErrorStateFilter::lever_columns(&self.cfg.c_g_n, &lever);
        Some(s.filter.reflector_cov(&cols))
    }

    /// Queues a tracker report; it is applied with the next AHRS sample.
    pub fn on_tracker(&mut self, report: TrackerReport) -> Result<(), Refused> {
        if let Some(p) = report.position {
            if !p.iter().all(|x| x.is_finite()) {
                self.stats.reports_rejected += 1;
                return Err(Refused::NonFinite);
            }
            if p.norm() > MAX_FIX_RANGE_M {
                self.stats.reports_rejected += 1;
                return Err(Refused::OutOfRange);
            }
        }
        let floor = self.pending.last().map(|r| r.t).or(self.last_report_t);
        if floor.is_some_and(|f| report.t < f)
            || self.solution.as_ref().is_some_and(|s| report.t < s.t)
        {
            self.stats.reports_late += 1;
            return Err(Refused::NotAfterPrevious);
        }
        if !self.pending.push(report) {
            self.stats.reports_overflowed += 1;
        }
        Ok(())
    }

    /// Fuses one AHRS sample (and every queued report up to its time) and
    /// returns the state at the sample's time.
    pub fn on_ahrs(&mut self, sample: AhrsSample) -> Result<FusedState, Refused> {
        let a = sample.attitude;
        if !(a.heading.is_finite()
            && a.pitch.is_finite()
            && a.roll.is_finite()
            && sample.f_b.iter().all(|x| x.is_finite()))
        {
            self.stats.ahrs_rejected += 1;
            return Err(Refused::NonFinite);
        }
        if sample.f_b.norm() > MAX_SPECIFIC_FORCE
            || a.pitch.abs() > std::f64::consts::FRAC_PI_2 + 1e-9
        {
            self.stats.ahrs_rejected += 1;
            return Err(Refused::OutOfRange);
        }
        if self.cur.is_some_and(|c| sample.t <= c.t) {
            self.stats.ahrs_rejected += 1;
            return Err(Refused::NotAfterPrevious);
        }
        self.stats.ahrs_samples += 1;
        let c_b_g = a.c_b_g();
        let node = Node {
            t: sample.t,
            c_b_g,
            f_b: sample.f_b,
            f_g_raw: c_b_g * sample.f_b,
        };
        self.jump = None;
        if let Some(cur) = self.cur {
            let h = node.t.secs_since(cur.t);
            let raw = (node.c_b_g - cur.c_b_g) * self.cfg.lever_arm_b / h;
            let alpha = if h > AHRS_GAP_S {
                1.0
            } else {
                h / (LEVER_RATE_TIME_S + h)
            };
            self.lever_rate_lag_g = [self.lever_rate_g, self.lever_rate_lag_g[0]];
            self.lever_rate_g += (raw - self.lever_rate_g) * alpha;
        }
        match self.cur {
            None => self.first_sample(node),
            Some(cur) => self.interval(cur, node),
        }
        self.prev = self.cur;
        self.cur = Some(node);
        Ok(self.output(node))
    }

    fn first_sample(&mut self, node: Node) {
        // Reports before the first AHRS sample: only the newest fix counts;
        // it initialises the solution at the sample time, its age added to
        // its uncertainty (the velocity is not known yet).
        if let Some((t, z)) = self.drain_until(node.t).newest {
            let age = node.t.secs_since(t);
            let lever = node.c_b_g * self.cfg.lever_arm_b;
            let extra = (self.cfg.noise.velocity_initial * age).powi(2);
            self.initialise(node.t, t, z, lever, extra);
        }
    }

    /// Takes every queued report up to `t` without fusing it (there is no
    /// solution to fuse it into): the newest fix, the fix before it (unless
    /// a `lost` report lies between them), and whether a `lost` report
    /// came after the newest fix.
    fn drain_until(&mut self, t: Timestamp) -> Drained {
        let mut d = Drained {
            newest: None,
            previous: None,
            lost_after: false,
        };
        while let Some(r) = self.pending.peek().copied() {
            if r.t > t {
                break;
            }
            self.pending.pop();
            self.note_report_time(r.t);
            match r.position {
                Some(z) => {
                    d.previous = if d.lost_after { None } else { d.newest };
                    d.newest = Some((r.t, z));
                    d.lost_after = false;
                }
                None => {
                    self.stats.lost_reports += 1;
                    d.lost_after = true;
                }
            }
        }
        d
    }

    fn note_report_time(&mut self, t: Timestamp) {
        self.last_report_t = Some(t);
    }

    /// Noise variance of a fix, per axis: the tracker's own, plus the
    /// attitude noise that the lever arm turns into position noise of the
    /// prediction the fix is compared with.
    fn fix_variance(&self, z: &Vector3<f64>) -> Vector3<f64> {
        let s = self.cfg.tracker_noise_m + self.cfg.tracker_noise_per_m * z.norm();
        let lever = self.cfg.noise.attitude_white * self.cfg.lever_arm_b.norm();
        Vector3::repeat(s * s + lever * lever)
    }

    fn initialise(
        &mut self,
        t_state: Timestamp,
        t_fix: Timestamp,
        z: Vector3<f64>,
        lever_g: Vector3<f64>,
        extra_var: f64,
    ) {
        let var = self.fix_variance(&z) + Vector3::repeat(extra_var);
        let mut filter = ErrorStateFilter::new(self.cfg.noise, self.cfg.time_offset, var);
        if let Some(e) = self.carried.take() {
            e.restore(&mut filter);
        } else {
            filter.accel_density = self.accel_density();
        }
        self.noise_estimator.drop_probes();
        self.time_offset.drop_nodes();
        let (tau, sigma) = self.time_offset.estimate();
        filter.set_time_offset(tau, sigma);
        self.candidates.clear();
        let p_n = z - self.cfg.c_g_n * lever_g;
        self.solution = Some(Solution {
            t: t_state,
            cov_t: t_state,
            nav: NavState {
                p_n,
                v_g: Vector3::zeros(),
            },
            filter,
            inertial: NavState {
                p_n,
                v_g: Vector3::zeros(),
            },
        });
        self.stats.fixes_accepted += 1;
        self.last_fix = Some(LastFix {
            t: t_fix,
            offset: Vector3::zeros(),
            post_var: var,
            fix_var: var,
        });
        self.lost_since_fix = false;
        self.reject_streak = None;
        self.needs_reinit = false;
        if let Some(s) = self.solution.as_ref() {
            self.observer.restarted(t_state, None, Some(&s.filter.cov));
        }
    }

    /// Specific force in g at a node, corrected for the estimated bias and
    /// tilt: `exp(-[psi x]) C_meas (f - bias)`.
    fn corrected_force(filter: Option<&ErrorStateFilter>, n: &Node) -> Vector3<f64> {
        match filter {
            Some(f) => f.correct_vector(&(n.c_b_g * (n.f_b - f.bias))),
            None => n.c_b_g * n.f_b,
        }
    }

    fn build_interval(&self, cur: &Node, next: &Node) -> Interval {
        let filter = self.solution.as_ref().map(|s| &s.filter);
        let h = next.t.secs_since(cur.t);
        let c_next = filter.map_or(next.c_b_g, |f| f.corrected(&next.c_b_g));
        let gap = h > AHRS_GAP_S;
        // The parabola through three nodes is only as good as their
        // spacing is even: nodes microseconds apart (samples of a device
        // without time stamps, read in one chunk) would put a huge slope
        // into it. Far from even, a straight line.
        let previous = match (self.prev, gap) {
            (Some(prev), false) => {
                let h_prev = cur.t.secs_since(prev.t);
                let even = h_prev <= AHRS_GAP_S
                    && h_prev * MAX_SPACING_RATIO >= h
                    && h * MAX_SPACING_RATIO >= h_prev;
                even.then_some((prev, h_prev))
            }
            _ => None,
        };
        let polynomial = |f: &dyn Fn(&Node) -> Vector3<f64>| match previous {
            Some((prev, h_prev)) => {
                ForcePolynomial::quadratic(f(&prev), h_prev, f(cur), f(next), h)
            }
            None => ForcePolynomial::linear(f(cur), f(next), h),
        };
        let force = polynomial(&|n: &Node| Self::corrected_force(filter, n));
        let raw_force = polynomial(&|n: &Node| n.f_g_raw);
        Interval {
            t_k: cur.t,
            h,
            force,
            raw_force,
            lever_k: cur.c_b_g * self.cfg.lever_arm_b,
            lever_next: next.c_b_g * self.cfg.lever_arm_b,
            c_b_n_next: self.cfg.c_g_n * c_next,
            c_b_g_next: next.c_b_g,
            f_b_next: next.f_b,
            extra_velocity_var: if gap {
                (AHRS_GAP_ACCEL_SIGMA * h).powi(2)
            } else {
                0.0
            },
        }
    }

    fn interval(&mut self, cur: Node, next: Node) {
        if next.t.secs_since(cur.t) > AHRS_GAP_RESET_S && self.solution.is_some() {
            self.restart_after_gap(&cur, &next);
            return;
        }
        let mut iv = self.build_interval(&cur, &next);
        if iv.extra_velocity_var > 0.0 {
            self.stats.ahrs_gaps += 1;
            if let Some(s) = self.solution.as_mut() {
                for i in 0..3 {
                    s.filter.cov[(V + i, V + i)] += iv.extra_velocity_var;
                }
            }
        }
        while let Some(r) = self.pending.peek().copied() {
            if r.t > next.t {
                break;
            }
            self.pending.pop();
            self.note_report_time(r.t);
            match r.position {
                None => {
                    self.stats.lost_reports += 1;
                    if self.last_fix.is_some_and(|f| r.t >= f.t) {
                        self.lost_since_fix = true;
                    }
                }
                Some(z) => {
                    if self.solution.is_none() {
                        // First fix: initialise at its time.
                        let lever = iv.lever_at(r.t);
                        let t_state = if r.t < iv.t_k { iv.t_k } else { r.t };
                        let extra = (self.cfg.noise.velocity_initial
                            * iv.t_k.secs_since(r.t).max(0.0))
                        .powi(2);
                        self.initialise(t_state, r.t, z, lever, extra);
                        iv = self.build_interval(&cur, &next);
                    } else {
                        self.advance_to(r.t, &iv, true);
                        if self.apply_fix(r.t, z, &iv) {
                            // Bias and attitude error changed: rebuild the force.
                            iv = self.build_interval(&cur, &next);
                        }
                    }
                }
            }
        }
        self.advance_to(next.t, &iv, false);
        self.noise_estimator.advance(iv.h);
        if let Some(s) = self.solution.as_ref() {
            let a_n = self.cfg.c_g_n
                * (iv.force.at(iv.h) + self.cfg.earth.kinematic_acceleration(&s.nav.v_g));
            self.time_offset
                .advance(iv.h, &iv.c_b_n_next, &next.f_b, &a_n);
        }
        // The covariance can only turn non-finite in an update (apply_fix
        // checks it there); the navigation state is checked every sample.
        if self.solution.as_ref().is_some_and(|s| !s.nav_is_sane()) {
            // A numerical accident must never reach the output: forget the
            // solution; the next fix starts over.
            self.solution = None;
            self.last_fix = None;
            self.stats.resets += 1;
            self.observer.restarted(next.t, None, None);
        }
    }

    /// An AHRS gap too long to bridge: the solution restarts at `next`
    /// from the newest fix of the gap (its age added to its uncertainty),
    /// with the sensor error estimates kept; without a fix it ends.
    fn restart_after_gap(&mut self, cur: &Node, next: &Node) {
        self.stats.ahrs_gaps += 1;
        let Some(old) = self.solution.take() else {
            return;
        };
        let f = &old.filter;
        self.carried = Some(SensorErrors::of(f));
        let before =
            old.nav.p_n + self.cfg.c_g_n * f.correct_vector(&(cur.c_b_g * self.cfg.lever_arm_b));
        let lever_next = f.correct_vector(&(next.c_b_g * self.cfg.lever_arm_b));
        let Drained {
            newest,
            previous,
            lost_after,
        } = self.drain_until(next.t);
        self.stats.resets += 1;
        match newest {
            Some((t, z)) => {
                let age = next.t.secs_since(t).max(0.0);
                let extra = (self.cfg.noise.velocity_initial * age).powi(2);
                self.initialise(next.t, t, z, lever_next, extra);
                // The velocity from the last two fixes of the gap, when they
                // are close enough in time to difference: carrying the
                // newest fix to the sample time with zero velocity would
                // put a moving vehicle (1.5 m/s, 8 ms) 12 mm off.
                let fix_var = self.fix_variance(&z);
                if let (Some((t0, z0)), Some(sol)) = (previous, self.solution.as_mut()) {
                    let dt = t.secs_since(t0);
                    if dt > 0.0 && dt <= MAX_DIFFERENCING_S {
                        let v_n = (z - z0) / dt;
                        let fix_sigma =
                            self.cfg.tracker_noise_m + self.cfg.tracker_noise_per_m * z.norm();
                        // The fixes move with the reflector, which also
                        // turns about the accelerometer (the lever arm's
                        // rate is unknown right after a gap).
                        let lever_rate = GAP_TURN_RATE_SIGMA * self.cfg.lever_arm_b.norm();
                        let var = (2.0 * fix_sigma / dt).powi(2)
                            + (AHRS_GAP_ACCEL_SIGMA * dt).powi(2)
                            + lever_rate * lever_rate;
                        sol.nav.v_g = self.cfg.c_g_n.transpose() * v_n;
                        sol.inertial = sol.nav;
                        // The state is at the sample time, the fix `age`
                        // before it.
                        sol.nav.p_n += v_n * age;
                        for i in 0..3 {
                            for j in 0..N {
                                sol.filter.cov[(V + i, j)] = 0.0;
                                sol.filter.cov[(j, V + i)] = 0.0;
                            }
                            sol.filter.cov[(V + i, V + i)] = var;
                        }
                        // The carried position then moves with it, so its
                        // age no longer adds the initial velocity's spread.
                        let p = fix_var + Vector3::repeat(var * age * age);
                        for i in 0..3 {
                            sol.filter.cov[(i, i)] = p[i];
                        }
                        if let Some(f) = self.last_fix.as_mut() {
                            f.post_var = p;
                        }
                    }
                }
                self.lost_since_fix = lost_after;
                self.jump = Some((z - before).norm());
                if let Some(s) = self.solution.as_ref() {
                    // The covariance as the gap's fixes left it.
                    self.observer.restarted(next.t, None, Some(&s.filter.cov));
                }
            }
            None => {
                // Nothing to restart from: invalid until the next fix,
                // which then initialises (keeping the sensor errors).
                self.lost_since_fix = true;
                self.observer.restarted(next.t, None, None);
            }
        }
    }

    /// Moves the solution from its time to `t` within the interval; the
    /// covariance follows when `with_covariance` (a fix is to be weighed
    /// there) or when it is [`COVARIANCE_STEP_S`] behind.
    fn advance_to(&mut self, t: Timestamp, iv: &Interval, with_covariance: bool) {
        let cfg = &self.cfg;
        let Some(s) = self.solution.as_mut() else {
            return;
        };
        if t <= s.t {
            return;
        }
        let tau0 = s.t.secs_since(iv.t_k);
        let d = t.secs_since(s.t);
        let before = s.nav;
        advance(&cfg.earth, &cfg.c_g_n, &mut s.nav, &iv.force, tau0, d);
        // The inertial solution moves as the filter's does, less what the
        // corrections added to the force.
        let diff = ForcePolynomial {
            c0: iv.force.c0 - iv.raw_force.c0,
            c1: iv.force.c1 - iv.raw_force.c1,
            c2: iv.force.c2 - iv.raw_force.c2,
        };
        let (dv, dp) = diff.integrals(tau0, d);
        // (The filter's position moves with its own velocity, which the
        // fixes correct; the inertial one with the inertial velocity.)
        let carried = (s.inertial.v_g - before.v_g) * d;
        s.inertial.p_n += s.nav.p_n - before.p_n + cfg.c_g_n * (carried - dp);
        s.inertial.v_g += s.nav.v_g - before.v_g - dv;
        s.t = t;
        // The covariance moves in steps of its own: to each fix (weighed
        // with the covariance of its own instant) and otherwise every
        // COVARIANCE_STEP_S, over however many AHRS intervals that spans,
        // with the attitude and force of its end. Over 10 ms the transition
        // of an AGV's covariance hardly changes, and this keeps a 200 Hz
        // AHRS with 100 Hz fixes at one propagation per fix, not three.
        let dc = t.secs_since(s.cov_t);
        if dc > 0.0 && (with_covariance || dc >= COVARIANCE_STEP_S) {
            let f_g = iv.force.at(t.secs_since(iv.t_k));
            let step = s
                .filter
                .propagate(dc, &iv.c_b_n_next, &cfg.c_g_n, &f_g, iv.h);
            s.cov_t = t;
            self.observer.propagated(t, &step, &s.filter.cov);
        }
    }

    /// Gates and applies one fix at the solution's time; returns whether
    /// the interval's force must be rebuilt: the bias and attitude-error
    /// estimates moved enough to matter over the rest of the interval, or
    /// the solution was re-initialised.
    fn apply_fix(&mut self, t: Timestamp, z: Vector3<f64>, iv: &Interval) -> bool {
        let r = self.fix_variance(&z);
        let gate2 = self.cfg.gate * self.cfg.gate;
        let occluded = match self.last_fix {
            Some(f) => self.lost_since_fix || t.nanos() - f.t.nanos() > self.cfg.tracker_timeout_ns,
            None => true,
        };
        let Some(s) = self.solution.as_mut() else {
            return false;
        };
        let (fix, inn) = s.predict_fix(&self.cfg, &self.lever_rate_g, t, z, r, iv);
        let reinit = self.needs_reinit || inn.is_none();
        let accepted = !reinit && inn.is_some_and(|w| w.innovation.d2 <= gate2);
        let mut run = None;
        if !accepted && !reinit {
            self.stats.fixes_rejected += 1;
            let (start, count) = match self.reject_streak {
                Some((start, count)) => (start, count + 1),
                None => (t, 1),
            };
            self.reject_streak = Some((start, count));
            self.candidates.push(Candidate {
                t,
                residual: fix.residual,
                var: r,
            });
            run = self.candidates.agreeing(gate2);
            let persistent = count >= REJECT_RESET_MIN_FIXES
                && t.nanos() - start.nanos() >= self.cfg.reject_reset_ns;
            if run.is_none() && !persistent {
                return false;
            }
        }
        let rebuild = if accepted {
            let weighed = inn.expect("accepted implies an innovation");
            self.stats.innovations.record(weighed.innovation.d2);
            let force_moved = s.update_with_fix(
                &fix,
                &weighed,
                iv,
                self.cfg.estimate_accel_noise,
                &mut self.noise_estimator,
            );
            self.observer.updated(t, &weighed, &s.filter.cov);
            let offset_moved =
                s.follow_time_offset(&fix, &self.lever_rate_lag_g[1], &mut self.time_offset);
            force_moved || offset_moved
        } else {
            // Re-initialise from the fix: after an invalid period, after
            // rejections that lasted too long to be outliers, or after a
            // run of fixes that agree with each other and not with the
            // prediction. The sensor-error estimates are kept.
            self.stats.resets += 1;
            if run.is_some() {
                self.stats.run_resets += 1;
            }
            s.reinitialise_from_fix(&fix, run);
            self.observer
                .restarted(t, inn.as_ref(), Some(&s.filter.cov));
            self.noise_estimator.drop_probes();
            self.time_offset.drop_nodes();
            true
        };
        self.candidates.clear();
        if !s.is_healthy() {
            // Never let a numerical accident poison the output: forget the
            // solution; the next fix starts over.
            self.solution = None;
            self.last_fix = None;
            self.stats.resets += 1;
            self.observer.restarted(t, None, None);
            return true;
        }
        let c_g_n = fix.c_g_n;
        // The attitude-error estimate moved: the lever arm in g moves with
        // it; so does the time offset that carries the fix to its stamp.
        let lever_g = s.filter.correct_vector(&fix.lever_meas);
        let post = s.nav.p_n + c_g_n * lever_g;
        let post_var = s.filter.reflector_var(&fix.lever_cols);
        let v_r = c_g_n * s.nav.v_g + fix.lever_rate_n;
        let tau = s.filter.tau;
        let z_at_t = z + v_r * tau - fix.a_r * (0.5 * tau * tau);
        let fix_var = r + v_r.component_mul(&v_r) * s.filter.cov[(TAU, TAU)];
        if accepted && self.cfg.estimate_accel_noise {
            s.start_noise_probe(&fix, iv, &mut self.noise_estimator);
        }
        self.stats.fixes_accepted += 1;
        if occluded || !accepted {
            self.stats.reacquisitions += 1;
            let jump = fix.residual.norm();
            self.jump = Some(self.jump.map_or(jump, |j: f64| j.max(jump)));
        }
        self.last_fix = Some(LastFix {
            t,
            offset: z_at_t - post,
            post_var,
            fix_var,
        });
        self.lost_since_fix = false;
        self.reject_streak = None;
        self.needs_reinit = false;
        rebuild
    }

    fn output(&mut self, node: Node) -> FusedState {
        let invalid = FusedState {
            t: node.t,
            mode: Mode::Invalid,
            position: Vector3::zeros(),
            velocity: Vector3::zeros(),
            sigma: Vector3::repeat(f64::INFINITY),
            c_b_n: self.cfg.c_g_n * node.c_b_g,
            since_fix_ns: self.last_fix.map(|f| node.t.nanos() - f.t.nanos()),
            reacquired_jump_m: self.jump,
        };
        let (Some(s), Some(fix)) = (self.solution.as_ref(), self.last_fix) else {
            return invalid;
        };
        let age = node.t.nanos() - fix.t.nanos();
        if age > self.cfg.max_dead_reckoning_ns {
            self.needs_reinit = true;
            return invalid;
        }
        let c_b_g = s.filter.corrected(&node.c_b_g);
        let lever_g = c_b_g * self.cfg.lever_arm_b;
        let cols = ErrorStateFilter::lever_columns(&self.cfg.c_g_n, &lever_g);
        let reflector = s.nav.p_n + self.cfg.c_g_n * lever_g;
        let mut velocity = self.cfg.c_g_n * s.nav.v_g;
        // The reflector moves relative to the accelerometer as the body turns.
        velocity += self.cfg.c_g_n * self.lever_rate_g;
        let var = s.filter.reflector_var(&cols);
        if !var.iter().all(|v| *v >= 0.0 && v.is_finite()) {
            // The covariance rounded indefinite (variances of metres
            // cancelling to micrometres, with a lever arm of tens of metres
            // and degrees of tilt): a numerical accident, which must never
            // reach the output. The solution is dropped; the next fix
            // starts over.
            self.solution = None;
            self.last_fix = None;
            self.stats.resets += 1;
            self.observer.restarted(node.t, None, None);
            return FusedState {
                since_fix_ns: None,
                ..invalid
            };
        }
        let fresh = !self.lost_since_fix && age <= self.cfg.tracker_timeout_ns;
        let (mode, position, var) = if fresh {
            let grown = (var - fix.post_var).map(|x| x.max(0.0));
            (Mode::Tracker, reflector + fix.offset, fix.fix_var + grown)
        } else {
            (Mode::DeadReckoning, reflector, var)
        };
        FusedState {
            t: node.t,
            mode,
            position,
            velocity,
            sigma: var.map(f64::sqrt),
            c_b_n: self.cfg.c_g_n * c_b_g,
            since_fix_ns: Some(age),
            reacquired_jump_m: self.jump,
        }
    }
}

/// The sizes of the acceleration errors the time offset's estimator takes
/// as nuisances, from the filter's error models: the tilt's leak of
/// gravity, the bias, the heading error, and 1 % of scale and axis error.
fn nuisance_model(n: &NoiseModel) -> NuisanceModel {
    let gravity = STANDARD_GRAVITY_MPS2;
    NuisanceModel {
        tilt_accel: gravity * n.tilt_sigma,
        tilt_accel_walk: gravity * n.tilt_sigma * (2.0 / n.tilt_time).sqrt(),
        bias: n.bias_initial,
        bias_walk: n.bias_walk,
        heading: n.heading_sigma,
        heading_walk: n.heading_sigma * (2.0 / n.heading_time).sqrt(),
        scale: NUISANCE_SCALE,
    }
}

/// Prior of the accelerometer's horizontal scale and axis errors the time
/// offset's estimator allows for (1 sigma, fraction).
const NUISANCE_SCALE: f64 = 0.01;

/// What a virtual occlusion starting at a fix takes of the filter
/// (`crate::noise_estimate`): its estimates, and the covariance of the
/// reflector position, the velocity and the acceleration error in n.
fn probe_start(
    t: Timestamp,
    f: &ErrorStateFilter,
    lever_cols: &Matrix3<f64>,
    c_b_n: &Matrix3<f64>,
    c_g_n: &Matrix3<f64>,
    f_g: &Vector3<f64>,
) -> ProbeStart {
    let mut m = nalgebra::SMatrix::<f64, 9, N>::zeros();
    m.fixed_view_mut::<3, 3>(0, 0)
        .copy_from(&Matrix3::identity());
    m.fixed_view_mut::<3, 3>(0, PSI).copy_from(lever_cols);
    m.fixed_view_mut::<3, 3>(3, V)
        .copy_from(&Matrix3::identity());
    // The acceleration error per unit of bias and attitude error: the
    // velocity block of the transition over one second.
    m.fixed_view_mut::<3, 6>(6, B)
        .copy_from(&f.transition_block(1.0, c_b_n, c_g_n, f_g));
    ProbeStart {
        t,
        bias: f.bias,
        psi: f.psi(),
        sigma: m * f.cov * m.transpose(),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::conventions::Euler;
    use proptest::prelude::*;

    pub(crate) fn test_config() -> EngineConfig {
        EngineConfig {
            earth: Earth::new(0.68, 50.0, None),
            c_g_n: Euler::from_deg(-40.0, 0.2, 1.7).c_g_b(),
            lever_arm_b: Vector3::new(0.1, 0.2, 0.9),
            tracker_timeout_ns: 50_000_000,
            max_dead_reckoning_ns: 10_000_000_000,
            tracker_noise_m: 15e-6,
            tracker_noise_per_m: 5e-6,
            gate: 5.0,
            reject_reset_ns: 500_000_000,
            noise: NoiseModel {
                accel_density: 1e-3,
                attitude_white: 5e-5,
                bias_initial: 0.05,
                bias_walk: 1e-4,
                tilt_sigma: 5e-4,
                tilt_time: 60.0,
                heading_sigma: 1e-3,
                heading_time: 30.0,
                velocity_initial: 5.0,
            },
            time_offset: TimeOffsetModel::frozen(0.0),
            estimate_accel_noise: false,
        }
    }

    pub(crate) fn level(t_ms: i64) -> AhrsSample {
        AhrsSample {
            t: Timestamp(t_ms * 1_000_000),
            attitude: Euler::default(),
            f_b: Vector3::new(0.0, 0.0, 9.80),
        }
    }

    #[test]
    fn invalid_until_the_first_fix_then_tracker() {
        let mut e = Engine::new(test_config());
        let s = e.on_ahrs(level(0)).unwrap();
        assert_eq!(s.mode, Mode::Invalid);
        assert!(s.sigma.x.is_infinite());
        e.on_tracker(TrackerReport {
            t: Timestamp(3_000_000),
            position: Some(Vector3::new(1.0, 2.0, 3.0)),
        })
        .unwrap();
        let s = e.on_ahrs(level(5)).unwrap();
        assert_eq!(s.mode, Mode::Tracker);
        assert!((s.position - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-3);
    }

    #[test]
    fn samples_microseconds_apart_do_not_bend_the_force_interpolation() {
        // A device without time stamps read in chunks: pairs of samples
        // 1 us apart every 10 ms, the force alternating by 0.5 m/s^2. The
        // parabola through such nodes has a slope of 5e5 m/s^3; the
        // straight line keeps the velocity error to the force's own.
        let mut e = Engine::new(test_config());
        let mut max_speed: f64 = 0.0;
        for k in 0..300i64 {
            if k % 5 == 0 {
                e.on_tracker(TrackerReport {
                    t: Timestamp(k * 10_000_000),
                    position: Some(Vector3::new(1.0, 2.0, 3.0)),
                })
                .unwrap();
            }
            for (j, df) in [(0, 0.25), (1_000, -0.25)] {
                let mut s = level(0);
                s.t = Timestamp(k * 10_000_000 + j);
                s.f_b.x += df;
                let out = e.on_ahrs(s).unwrap();
                if k > 50 {
                    max_speed = max_speed.max(out.velocity.norm());
                }
            }
        }
        assert!(max_speed < 0.05, "{max_speed} m/s");
    }

    #[test]
    fn a_long_ahrs_gap_restarts_from_the_newest_fixes_keeping_the_bias() {
        // At rest with fixes at 100 Hz; then the AHRS is silent for 1 s
        // while the vehicle (per the fixes) moves at 0.5 m/s along n's x.
        let mut e = Engine::new(test_config());
        let fix = |t_ms: i64, x: f64| TrackerReport {
            t: Timestamp(t_ms * 1_000_000),
            position: Some(Vector3::new(x, 2.0, 3.0)),
        };
        for k in 0..400 {
            if k % 2 == 0 {
                e.on_tracker(fix(5 * k, 1.0)).unwrap();
            }
            e.on_ahrs(level(5 * k)).unwrap();
        }
        let bias_before = e.error_estimates().unwrap().0;
        // Gap: samples stop at 1995 ms, fixes go on, moving from 2.0 s.
        for k in 0..100 {
            let t = 2000 + 10 * k;
            e.on_tracker(fix(t, 1.0 + 0.5 * (t - 2000) as f64 * 1e-3))
                .unwrap();
        }
        let s = e.on_ahrs(level(3000)).unwrap();
        assert_eq!(e.stats().ahrs_gaps, 1);
        assert_eq!(s.mode, Mode::Tracker);
        // The newest fix (2990 ms, x = 1.495) carried 10 ms at the
        // differenced 0.5 m/s: x = 1.5.
        assert!((s.position.x - 1.5).abs() < 1e-3, "{:?}", s.position);
        assert!((s.velocity.x - 0.5).abs() < 0.05, "{:?}", s.velocity);
        assert!(s.reacquired_jump_m.is_some());
        // The sensor error estimates survive the restart.
        assert_eq!(e.error_estimates().unwrap().0, bias_before);
        // A gap with no fix at all: invalid until the next fix.
        let mut e2 = Engine::new(test_config());
        for k in 0..100 {
            if k % 2 == 0 {
                e2.on_tracker(fix(5 * k, 1.0)).unwrap();
            }
            e2.on_ahrs(level(5 * k)).unwrap();
        }
        assert_eq!(e2.on_ahrs(level(1500)).unwrap().mode, Mode::Invalid);
        e2.on_tracker(fix(1502, 1.0)).unwrap();
        assert_eq!(e2.on_ahrs(level(1505)).unwrap().mode, Mode::Tracker);
    }

    #[test]
    fn innovation_histogram_is_cumulative() {
        let mut i = InnovationStats::default();
        for nis in [0.1, 2.0, 20.0] {
            i.record(nis);
        }
        assert_eq!(i.count, 3);
        assert_eq!(i.le, [1, 1, 2, 2, 2, 2, 2, 2]);
        assert!((i.sum() - 22.1).abs() < 1e-9, "{}", i.sum());
    }

    #[test]
    fn refuses_bad_samples_without_changing_state() {
        let mut e = Engine::new(test_config());
        e.on_ahrs(level(10)).unwrap();
        assert_eq!(e.on_ahrs(level(10)), Err(Refused::NotAfterPrevious));
        let mut bad = level(20);
        bad.f_b.x = f64::NAN;
        assert_eq!(e.on_ahrs(bad), Err(Refused::NonFinite));
        let bad_fix = TrackerReport {
            t: Timestamp(30_000_000),
            position: Some(Vector3::new(f64::INFINITY, 0.0, 0.0)),
        };
        assert_eq!(e.on_tracker(bad_fix), Err(Refused::NonFinite));
        assert_eq!(e.stats().ahrs_rejected, 2);
        assert_eq!(e.stats().reports_rejected, 1);
        assert!(e.on_ahrs(level(20)).is_ok());
    }

    #[test]
    fn lost_report_switches_to_dead_reckoning_at_once() {
        let mut e = Engine::new(test_config());
        let z = Some(Vector3::new(5.0, 0.0, 0.0));
        for k in 0..100 {
            if k % 2 == 0 {
                e.on_tracker(TrackerReport {
                    t: Timestamp(k * 5_000_000 + 1),
                    position: z,
                })
                .unwrap();
            }
            e.on_ahrs(level(k * 5 + 2)).unwrap();
        }
        e.on_tracker(TrackerReport {
            t: Timestamp(500_000_001),
            position: None,
        })
        .unwrap();
        let s = e.on_ahrs(level(502)).unwrap();
        assert_eq!(s.mode, Mode::DeadReckoning);
        assert_eq!(e.stats().lost_reports, 1);
    }

    #[test]
    fn queue_overflow_keeps_the_newest_reports() {
        let mut q = ReportQueue::new();
        for i in 0..(PENDING_CAPACITY as i64 + 5) {
            q.push(TrackerReport {
                t: Timestamp(i),
                position: None,
            });
        }
        assert_eq!(q.peek().unwrap().t, Timestamp(5));
        assert_eq!(q.last().unwrap().t, Timestamp(PENDING_CAPACITY as i64 + 4));
    }

    #[derive(Debug, Clone)]
    enum Event {
        Ahrs {
            dt_us: u32,
            h: f64,
            p: f64,
            r: f64,
            f: [f64; 3],
        },
        Fix {
            dt_us: u32,
            p: [f64; 3],
        },
        Lost {
            dt_us: u32,
        },
    }

    fn finite() -> impl Strategy<Value = f64> {
        prop_oneof![-1e3f64..1e3, -1e9f64..1e9, Just(0.0), -1e-300f64..1e-300]
    }

    fn event() -> impl Strategy<Value = Event> {
        prop_oneof![
            (
                0u32..200_000,
                finite(),
                prop_oneof![3 => -std::f64::consts::FRAC_PI_2..std::f64::consts::FRAC_PI_2, 1 => finite()],
                finite(),
                prop::array::uniform3(prop_oneof![3 => -300.0f64..300.0, 1 => finite()])
            )
                .prop_map(|(dt_us, h, p, r, f)| Event::Ahrs { dt_us, h, p, r, f }),
            (
                0u32..200_000,
                prop::array::uniform3(prop_oneof![3 => -100.0f64..100.0, 1 => finite()])
            )
                .prop_map(|(dt_us, p)| Event::Fix { dt_us, p }),
            (0u32..200_000).prop_map(|dt_us| Event::Lost { dt_us }),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]
        /// No NaN for any finite input sequence: every output is either a
        /// finite valid state or an explicit invalid one.
        #[test]
        fn no_nan_for_any_finite_input(events in prop::collection::vec(event(), 1..300)) {
            let mut e = Engine::new(test_config());
            let mut t: i64 = 0;
            for ev in events {
                match ev {
                    Event::Ahrs { dt_us, h, p, r, f } => {
                        t += dt_us as i64 * 1000;
                        let s = AhrsSample { t: Timestamp(t), attitude: Euler::new(h, p, r), f_b: Vector3::from(f) };
                        if let Ok(out) = e.on_ahrs(s) {
                            prop_assert!(!out.sigma.iter().any(|x| x.is_nan()));
                            prop_assert!(!out.position.iter().any(|x| x.is_nan()));
                            prop_assert!(!out.velocity.iter().any(|x| x.is_nan()));
                            if out.mode != Mode::Invalid {
                                prop_assert!(out.position.iter().all(|x| x.is_finite()));
                            }
                        }
                    }
                    Event::Fix { dt_us, p } => {
                        t += dt_us as i64 * 1000;
                        let _ = e.on_tracker(TrackerReport { t: Timestamp(t), position: Some(Vector3::from(p)) });
                    }
                    Event::Lost { dt_us } => {
                        t += dt_us as i64 * 1000;
                        let _ = e.on_tracker(TrackerReport { t: Timestamp(t), position: None });
                    }
                }
            }
        }
    }
}
