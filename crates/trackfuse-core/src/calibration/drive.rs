//! `C_g^n` from an ordinary drive with the beam visible (`calibrate
//! --method drive`, `docs/calibration.md`), with the lever arm, the
//! accelerometer bias and the tracker's time offset as by-products.
//!
//! Model. The accelerometer centre moves with `dv/dt = C_b^g (f - b) + g_vec
//! - 2 w_ie x v` in g (the transport rate, below 1e-6 of the Earth rate at
//! AGV speeds, is left out). The tracker sees the reflector at the fix time
//! minus the time offset `dt`:
//!
//! ```text
//! z_k = p0_w + v0_w tau + C_g^n (P(t_k) - M(t_k) b + R(t_k) l) - 2 w_n x S(t_k) - v_k dt
//! ```
//!
//! with `P = double integral of (C_b^g f + g_vec)` and `M = double integral
//! of C_b^g` over the AHRS samples (exact for a specific force and attitude
//! linear between samples), `R = C_b^g` at the fix (a local quadratic fit
//! of the angles), `l` the lever arm in b, `S` the integral of the
//! accelerometer centre's position (the Coriolis term, from the tracker's
//! own track),
//! `v_k` the tracker's velocity, and an unknown position `p0_w` and velocity
//! `v0_w` per window of `window_s` seconds. The windows bound what the
//! integrated AHRS noise can drift; `p0_w` and `v0_w` enter linearly and are
//! removed exactly by projecting every quantity of a window onto the
//! complement of `[1, tau]` (variable projection). What is left is 9
//! unknowns ([`PARAMS`]): a rotation perturbation of `C_g^n` (in n, `C <-
//! exp(theta) C`), `b`, the horizontal components of `l` and `dt`, found by
//! Gauss-Newton from a closed-form start.
//!
//! Sigmas. The residuals of a window are correlated (integrated noise), those
//! of different windows are not, so the covariance is the cluster-robust
//! sandwich `H^-1 (sum_w g_w g_w^T) H^-1 G / (G - 9)` with the windows as
//! clusters: it takes the residuals as they are, whatever their correlation.
//!
//! Observability. The tilt of `C_g^n` shows in how the horizontal motion
//! the AHRS integrates appears vertically in n, its heading in how it turns:
//! both need horizontal accelerations. The bias turns with the vehicle and
//! so separates from the AHRS's tilt only if the vehicle turns; at steady
//! speed in turns of one sense the heading error looks like a bias along
//! the track. A drive that lacks one
//! of these manoeuvres is refused before solving ([`Manoeuvres`]), and a
//! solution whose sigmas are still large is refused after.

mod manoeuvres;
mod windows;

pub use manoeuvres::{Manoeuvres, MissingManoeuvre, WindowKind, manoeuvres};

use super::so3;
use super::stats::wrap_pi;
use crate::conventions::{Table2Angles, skew};
use crate::earth::Earth;
use crate::samples::{AhrsSample, TrackerReport};
use manoeuvres::window_kind;
use nalgebra::{Matrix3, Matrix3x2, SMatrix, SVector, Vector3};
use std::fmt;
use windows::{AhrsTrack, Fix, WindowRange, build_windows};

/// The number of unknowns: rotation (3), bias (3), the lever arm's
/// horizontal components (2), time offset. The vertical component is given
/// ([`DriveOptions::lever_arm_z_m`]): on a level floor it moves the
/// reflector only as the body tilts, a few millimetres for a metre, which
/// a drive sees far less well than the tape measure does, and for the same
/// reason the daemon hardly needs it (an error `e` moves the output by `e`
/// times the tilt).
pub const PARAMS: usize = 9;
type ParamMatrix = SMatrix<f64, PARAMS, PARAMS>;
type ParamVector = SVector<f64, PARAMS>;
type FixJacobian = SMatrix<f64, 3, PARAMS>;

/// The fewest tracker fixes a drive must have.
pub const MIN_FIXES: usize = 500;
/// The fewest AHRS samples a drive must have.
pub const MIN_AHRS_SAMPLES: usize = 1000;
/// The fewest windows a solution needs: the sandwich covariance needs many
/// more clusters than unknowns.
pub const MIN_WINDOWS: usize = 3 * PARAMS;
/// A reflector that stays within this of its first fix did not move, m.
const NO_MOTION_M: f64 = 0.05;

/// How the drive is solved.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveOptions {
    /// Length of the windows with their own initial position and velocity, s.
    pub window_s: f64,
    /// Length of the windows of the closed-form start, s: long, so that the
    /// unknown lever arm and bias are small against the motion.
    pub start_window_s: f64,
    /// Fixes or AHRS samples farther apart than this end a window, s.
    pub max_gap_s: f64,
    /// Gravity at the site, m/s^2 (positive).
    pub gravity: f64,
    /// Earth rate in g, rad/s.
    pub earth_rate_g: Vector3<f64>,
    /// A solution with a larger 1-sigma angle is refused, rad.
    pub max_angle_sigma: f64,
    /// A solution with a larger 1-sigma lever arm component is refused, m.
    pub max_lever_arm_sigma: f64,
    /// The lever arm's vertical component (in b), as measured, m.
    pub lever_arm_z_m: f64,
}

impl DriveOptions {
    /// The defaults at a site.
    pub fn at_site(earth: &Earth) -> Self {
        Self {
            window_s: 2.0,
            start_window_s: 8.0,
            max_gap_s: 0.1,
            gravity: earth.gravity,
            earth_rate_g: earth.omega_ie,
            max_angle_sigma: 0.5f64.to_radians(),
            max_lever_arm_sigma: 0.02,
            lever_arm_z_m: 0.0,
        }
    }
}

/// Which recording a problem is in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DriveSource {
    Ahrs,
    Tracker,
}

/// Why a drive cannot be calibrated.
#[derive(Debug, Clone, PartialEq)]
pub enum DriveError {
    TooFewFixes {
        fixes: usize,
        needed: usize,
    },
    TooFewAhrsSamples {
        samples: usize,
        needed: usize,
    },
    /// Time stamps out of order at this index (of the samples or reports).
    Unsorted {
        source: DriveSource,
        index: usize,
    },
    /// The reflector did not move: standing still.
    NoMotion {
        span_m: f64,
    },
    /// Too few windows where the fixes overlap the AHRS without gaps.
    TooFewWindows {
        windows: usize,
        needed: usize,
    },
    /// Manoeuvres the drive lacks.
    Unobservable {
        missing: Vec<MissingManoeuvre>,
        manoeuvres: Manoeuvres,
    },
    /// Solved, but something is still undetermined.
    Undetermined(String),
}

impl fmt::Display for DriveError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DriveError::TooFewFixes { fixes, needed } => write!(
                f,
                "too few tracker fixes: {fixes} with a position; a drive needs at least {needed}"
            ),
            DriveError::TooFewAhrsSamples { samples, needed } => write!(
                f,
                "too few AHRS samples: {samples}; a drive needs at least {needed}"
            ),
            DriveError::Unsorted { source, index } => write!(
                f,
                "{} time stamps out of order at row {}",
                match source {
                    DriveSource::Ahrs => "AHRS",
                    DriveSource::Tracker => "tracker",
                },
                index + 1
            ),
            DriveError::NoMotion { span_m } => write!(
                f,
                "no motion: the reflector stayed within {:.1} mm of its first fix; standing still determines neither the heading nor the accelerometer bias; drive starts and stops and figure eights, turning both ways",
                span_m * 1e3
            ),
            DriveError::TooFewWindows { windows, needed } => write!(
                f,
                "too few stretches with the beam visible and the AHRS sampling: {windows} windows; at least {needed} are needed (does the tracker's time line match the AHRS's?)"
            ),
            DriveError::Unobservable {
                missing,
                manoeuvres,
            } => {
                let list: Vec<String> = missing.iter().map(ToString::to_string).collect();
                write!(
                    f,
                    "the drive does not make every angle observable: {} ({manoeuvres})",
                    list.join("; ")
                )
            }
            DriveError::Undetermined(what) => {
                write!(f, "the drive does not determine the answer: {what}")
            }
        }
    }
}

/// The unknowns.
#[derive(Debug, Clone, Copy, PartialEq)]
struct State {
    c_g_n: Matrix3<f64>,
    bias: Vector3<f64>,
    lever: Vector3<f64>,
    dt: f64,
}

impl State {
    /// The integral of the accelerometer centre's position (the reflector's
    /// less the lever arm), for the Coriolis term.
    fn centre_integral(&self, f: &Fix) -> Vector3<f64> {
        f.s - self.c_g_n * (f.m1 * self.lever)
    }

    fn residual(&self, f: &Fix, omega_n: &Vector3<f64>) -> Vector3<f64> {
        let w = f.p - f.m * self.bias + f.r * self.lever;
        let coriolis = 2.0 * omega_n.cross(&self.centre_integral(f));
        f.z - (self.c_g_n * w - coriolis - f.v * self.dt)
    }

    /// The residual and its Jacobian in (theta, b, l, dt); the Coriolis
    /// term's dependence on `C_g^n` (1e-4 of the others) is left out.
    fn linearize(&self, f: &Fix, omega_n: &Vector3<f64>) -> (Vector3<f64>, FixJacobian) {
        let w = f.p - f.m * self.bias + f.r * self.lever;
        let cw = self.c_g_n * w;
        let coriolis = 2.0 * omega_n.cross(&self.centre_integral(f));
        let r = f.z - (cw - coriolis - f.v * self.dt);
        let mut j = FixJacobian::zeros();
        j.fixed_view_mut::<3, 3>(0, 0).copy_from(&skew(&cw));
        j.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(self.c_g_n * f.m));
        j.fixed_view_mut::<3, 2>(0, 6)
            .copy_from(&(-self.c_g_n * f.r.fixed_columns::<2>(0)));
        j.fixed_view_mut::<3, 1>(0, 8).copy_from(&f.v);
        (r, j)
    }

    fn apply(&self, d: &ParamVector) -> State {
        State {
            c_g_n: so3::exp(&Vector3::new(d[0], d[1], d[2])) * self.c_g_n,
            bias: self.bias + Vector3::new(d[3], d[4], d[5]),
            lever: self.lever + Vector3::new(d[6], d[7], 0.0),
            dt: self.dt + d[8],
        }
    }
}

/// The sum of squared residuals.
fn cost(state: &State, fixes: &[Fix], omega_g: &Vector3<f64>) -> f64 {
    let omega_n = state.c_g_n * omega_g;
    fixes
        .iter()
        .map(|f| state.residual(f, &omega_n).norm_squared())
        .sum()
}

/// Per window: its information `J^T J` and score `J^T r`.
fn window_normals(
    state: &State,
    fixes: &[Fix],
    windows: &[WindowRange],
    omega_g: &Vector3<f64>,
) -> Vec<(ParamMatrix, ParamVector)> {
    let omega_n = state.c_g_n * omega_g;
    windows
        .iter()
        .map(|w| {
            let mut h = ParamMatrix::zeros();
            let mut g = ParamVector::zeros();
            for f in &fixes[w.start..w.end] {
                let (r, j) = state.linearize(f, &omega_n);
                h += j.transpose() * j;
                g += j.transpose() * r;
            }
            (h, g)
        })
        .collect()
}

/// Gauss-Newton from `start`, halving a step that does not lower the cost.
fn gauss_newton(
    start: State,
    fixes: &[Fix],
    windows: &[WindowRange],
    omega_g: &Vector3<f64>,
) -> Result<(State, usize), DriveError> {
    let mut state = start;
    let mut current = cost(&state, fixes, omega_g);
    for iteration in 1..=30 {
        let normals = window_normals(&state, fixes, windows, omega_g);
        let h: ParamMatrix = normals.iter().map(|n| n.0).sum();
        let g: ParamVector = normals.iter().map(|n| n.1).sum();
        let Some(chol) = h.cholesky() else {
            return Err(DriveError::Undetermined(
                "the normal matrix is singular".into(),
            ));
        };
        let mut step = -chol.solve(&g);
        let mut accepted = false;
        for _ in 0..20 {
            let next = state.apply(&step);
            let c = cost(&next, fixes, omega_g);
            if c <= current {
                state = next;
                current = c;
                accepted = true;
                break;
            }
            step *= 0.5;
        }
        let small = step.fixed_rows::<3>(0).norm() < 1e-11
            && step.fixed_rows::<5>(3).norm() < 1e-10
            && step[8].abs() < 1e-10;
        if !accepted || small {
            return Ok((state, iteration));
        }
    }
    Ok((state, 30))
}

/// The closed-form start: over long windows, the horizontal part of the
/// double-integrated AHRS acceleration against the tracker's positions,
/// `z = B P_h` with `B` 3 x 2 by least squares; its nearest matrix with
/// orthonormal columns gives the images of east and north in n, their cross
/// product that of up. Needs horizontal accelerations in two directions.
fn closed_form_start(fixes: &[Fix]) -> Result<Matrix3<f64>, DriveError> {
    let mut szp = Matrix3x2::zeros();
    let mut spp = nalgebra::Matrix2::zeros();
    for f in fixes {
        let ph = nalgebra::Vector2::new(f.p.x, f.p.y);
        szp += f.z * ph.transpose();
        spp += ph * ph.transpose();
    }
    let eig = spp.symmetric_eigen();
    let (lo, hi) = (eig.eigenvalues.min(), eig.eigenvalues.max());
    if !(lo > 1e-6 * hi && hi > 0.0) {
        return Err(DriveError::Undetermined(
            "the horizontal accelerations all point one way: the heading is not observable".into(),
        ));
    }
    let Some(inv) = spp.try_inverse() else {
        return Err(DriveError::Undetermined(
            "the horizontal accelerations all point one way".into(),
        ));
    };
    let b = szp * inv;
    let svd = b.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(DriveError::Undetermined(
            "the closed-form start failed".into(),
        ));
    };
    let q = u * vt;
    let c1: Vector3<f64> = q.column(0).into();
    let c2: Vector3<f64> = q.column(1).into();
    Ok(Matrix3::from_columns(&[c1, c2, c1.cross(&c2)]))
}

/// One window of the solution.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DriveWindow {
    /// First and last fix time, s since the first AHRS sample.
    pub start_s: f64,
    pub end_s: f64,
    pub fixes: usize,
    pub kind: WindowKind,
    /// Its share of what is known of yaw, pitch and roll: `(A H^-1 H_w H^-1
    /// A^T)_ii / (A H^-1 A^T)_ii`, which sums to 1 over the windows.
    pub share: [f64; 3],
    /// RMS of its residuals (all three axes), m.
    pub rms: f64,
}

/// One fix's residual, in n, after its window's position and velocity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixResidual {
    pub t_s: f64,
    pub residual: Vector3<f64>,
}

/// The solution.
#[derive(Debug, Clone, PartialEq)]
pub struct DriveSolution {
    pub c_g_n: Matrix3<f64>,
    pub angles: Table2Angles,
    /// 1-sigma of yaw, pitch, roll, rad.
    pub angle_sigma: [f64; 3],
    /// 1-sigma of the rotation about n's axes, rad.
    pub rotation_sigma: Vector3<f64>,
    /// The reflector relative to the accelerometer centre, in b, m (z as
    /// given, with sigma 0).
    pub lever_arm_b: Vector3<f64>,
    pub lever_arm_sigma: Vector3<f64>,
    /// Accelerometer bias in b, m/s^2 (with any error of the site's
    /// gravity in its z component).
    pub accel_bias_b: Vector3<f64>,
    pub accel_bias_sigma: Vector3<f64>,
    /// A fix stamped t saw the reflector at t - this, s.
    pub time_offset_s: f64,
    pub time_offset_sigma_s: f64,
    /// Of (rotation in n, bias, lever arm x and y, time offset).
    pub covariance: ParamMatrix,
    pub start_c_g_n: Matrix3<f64>,
    pub iterations: usize,
    pub windows: Vec<DriveWindow>,
    /// Of the fixes used (the windows kept).
    pub residuals: Vec<FixResidual>,
    /// RMS residual per axis of n, m.
    pub rms: Vector3<f64>,
    pub fixes_used: usize,
    pub manoeuvres: Manoeuvres,
    /// Windows left out as outliers, in time order.
    pub left_out: Vec<LeftOutWindow>,
}

impl DriveSolution {
    /// Each kind of stretch's number of windows and its share of what is
    /// known of yaw, pitch and roll (the windows' shares summed).
    pub fn shares_by_kind(&self) -> Vec<(WindowKind, usize, [f64; 3])> {
        WindowKind::ALL
            .iter()
            .map(|&k| {
                let ws: Vec<_> = self.windows.iter().filter(|w| w.kind == k).collect();
                let share = std::array::from_fn(|i| ws.iter().map(|w| w.share[i]).sum());
                (k, ws.len(), share)
            })
            .collect()
    }
}

/// Table 2 angles of `exp(theta) C` and their Jacobian in theta.
fn angle_jacobian(c: &Matrix3<f64>) -> Matrix3<f64> {
    let h = 1e-6;
    let f = |th: Vector3<f64>| {
        let a = Table2Angles::from_c_g_n(&(so3::exp(&th) * c));
        Vector3::new(a.yaw, a.pitch, a.roll)
    };
    let mut j = Matrix3::zeros();
    for i in 0..3 {
        let mut d = Vector3::zeros();
        d[i] = h;
        j.set_column(i, &((f(d) - f(-d)).map(wrap_pi) / (2.0 * h)));
    }
    j
}

/// Checks the inputs and returns the fixes with a position, as (s since the
/// first AHRS sample, position).
fn checked_fixes(
    ahrs: &[AhrsSample],
    tracker: &[TrackerReport],
) -> Result<Vec<(f64, Vector3<f64>)>, DriveError> {
    if let Some(i) = ahrs.windows(2).position(|w| w[1].t.0 <= w[0].t.0) {
        return Err(DriveError::Unsorted {
            source: DriveSource::Ahrs,
            index: i + 1,
        });
    }
    if let Some(i) = tracker.windows(2).position(|w| w[1].t.0 < w[0].t.0) {
        return Err(DriveError::Unsorted {
            source: DriveSource::Tracker,
            index: i + 1,
        });
    }
    if ahrs.len() < MIN_AHRS_SAMPLES {
        return Err(DriveError::TooFewAhrsSamples {
            samples: ahrs.len(),
            needed: MIN_AHRS_SAMPLES,
        });
    }
    let t_ref = ahrs[0].t.0;
    let fixes: Vec<(f64, Vector3<f64>)> = tracker
        .iter()
        .filter_map(|r| r.position.map(|p| ((r.t.0 - t_ref) as f64 * 1e-9, p)))
        .collect();
    if fixes.len() < MIN_FIXES {
        return Err(DriveError::TooFewFixes {
            fixes: fixes.len(),
            needed: MIN_FIXES,
        });
    }
    let span = fixes
        .iter()
        .map(|(_, p)| (p - fixes[0].1).norm())
        .fold(0.0, f64::max);
    if span < NO_MOTION_M {
        return Err(DriveError::NoMotion { span_m: span });
    }
    Ok(fixes)
}

/// Calibrates `C_g^n` (and the by-products) from a drive: the AHRS samples
/// and the tracker's reports on one time line, both sorted.
pub fn solve_drive(
    ahrs: &[AhrsSample],
    tracker: &[TrackerReport],
    opts: &DriveOptions,
) -> Result<DriveSolution, DriveError> {
    let fixes = checked_fixes(ahrs, tracker)?;
    let manoeuvres = manoeuvres(ahrs, opts.gravity);
    let missing = manoeuvres.missing();
    if !missing.is_empty() {
        return Err(DriveError::Unobservable {
            missing,
            manoeuvres,
        });
    }
    let track = AhrsTrack::new(ahrs, ahrs[0].t.0, opts.gravity);
    let (start_fixes, _) = build_windows(&track, &fixes, opts.start_window_s, opts.max_gap_s);
    let start_c_g_n = closed_form_start(&start_fixes)?;
    drop(start_fixes);
    let (fixes, windows) = build_windows(&track, &fixes, opts.window_s, opts.max_gap_s);
    drop(track);
    if windows.len() < MIN_WINDOWS {
        return Err(DriveError::TooFewWindows {
            windows: windows.len(),
            needed: MIN_WINDOWS,
        });
    }
    let start = State {
        c_g_n: start_c_g_n,
        bias: Vector3::zeros(),
        lever: Vector3::new(0.0, 0.0, opts.lever_arm_z_m),
        dt: 0.0,
    };
    let (mut state, mut iterations) = gauss_newton(start, &fixes, &windows, &opts.earth_rate_g)?;
    let mut kept = windows.clone();
    let mut left_out = Vec::new();
    // A few rounds: a gross error also raises its neighbours' residuals
    // until it is out.
    for _ in 0..3 {
        let (k, out) = outlier_windows(&state, &fixes, &kept, &opts.earth_rate_g);
        if out.is_empty() {
            break;
        }
        left_out.extend(out);
        kept = k;
        if left_out.len() * 4 > windows.len() || kept.len() < MIN_WINDOWS {
            return Err(DriveError::Undetermined(format!(
                "{} of {} windows have residuals far above the others' (a recording with jolts, gross tracker errors or a wrong time line?)",
                left_out.len(),
                windows.len()
            )));
        }
        let (next, more) = gauss_newton(state, &fixes, &kept, &opts.earth_rate_g)?;
        state = next;
        iterations += more;
    }
    left_out.sort_by(|a, b| a.start_s.total_cmp(&b.start_s));
    let how = HowSolved {
        start_c_g_n,
        iterations,
        manoeuvres,
        left_out,
    };
    let sol = solution(&state, &fixes, &kept, opts, ahrs, how)?;
    check_determined(&sol, opts)?;
    Ok(sol)
}

/// What the solution reports of how it was found.
struct HowSolved {
    start_c_g_n: Matrix3<f64>,
    iterations: usize,
    manoeuvres: Manoeuvres,
    left_out: Vec<LeftOutWindow>,
}

/// A window whose residual RMS is above this many times the median
/// window's is left out. On clean simulated drives the largest window is
/// under 3 times the median; one fix off by 50 mm makes its window about
/// 10 times.
pub const OUTLIER_WINDOW_FACTOR: f64 = 6.0;

/// A window left out of the fit: a gross tracker error, a jolt.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LeftOutWindow {
    pub start_s: f64,
    pub end_s: f64,
    pub fixes: usize,
    /// Its residual RMS (three axes) and the median window's, m.
    pub rms: f64,
    pub median_rms: f64,
}

/// RMS of a window's residuals over its three axes.
fn window_rms(state: &State, fixes: &[Fix], omega_n: &Vector3<f64>) -> f64 {
    let ss: f64 = fixes
        .iter()
        .map(|f| state.residual(f, omega_n).norm_squared())
        .sum();
    (ss / (3.0 * fixes.len() as f64)).sqrt()
}

/// The windows to keep and those to leave out: a residual RMS above
/// [`OUTLIER_WINDOW_FACTOR`] times the median window's.
fn outlier_windows(
    state: &State,
    fixes: &[Fix],
    windows: &[WindowRange],
    omega_g: &Vector3<f64>,
) -> (Vec<WindowRange>, Vec<LeftOutWindow>) {
    let omega_n = state.c_g_n * omega_g;
    let rms: Vec<f64> = windows
        .iter()
        .map(|w| window_rms(state, &fixes[w.start..w.end], &omega_n))
        .collect();
    let mut sorted = rms.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let mut kept = Vec::with_capacity(windows.len());
    let mut out = Vec::new();
    for (w, r) in windows.iter().zip(rms) {
        if r > OUTLIER_WINDOW_FACTOR * median {
            out.push(LeftOutWindow {
                start_s: fixes[w.start].t,
                end_s: fixes[w.end - 1].t,
                fixes: w.end - w.start,
                rms: r,
                median_rms: median,
            });
        } else {
            kept.push(*w);
        }
    }
    (kept, out)
}

/// The covariance (cluster-robust sandwich over the windows), the sigmas,
/// the residuals and each window's contribution at the solution.
fn solution(
    state: &State,
    fixes: &[Fix],
    windows: &[WindowRange],
    opts: &DriveOptions,
    ahrs: &[AhrsSample],
    how: HowSolved,
) -> Result<DriveSolution, DriveError> {
    let normals = window_normals(state, fixes, windows, &opts.earth_rate_g);
    let h: ParamMatrix = normals.iter().map(|n| n.0).sum();
    let Some(h_inv) = h.try_inverse() else {
        return Err(DriveError::Undetermined(
            "the normal matrix is singular".into(),
        ));
    };
    let meat: ParamMatrix = normals.iter().map(|n| n.1 * n.1.transpose()).sum();
    let g = windows.len() as f64;
    let covariance = h_inv * meat * h_inv * (g / (g - PARAMS as f64));
    let aj = angle_jacobian(&state.c_g_n);
    let mut a = SMatrix::<f64, 3, PARAMS>::zeros();
    a.fixed_view_mut::<3, 3>(0, 0).copy_from(&aj);
    let angle_cov = a * covariance * a.transpose();
    let sd = |i: usize| covariance[(i, i)].max(0.0).sqrt();
    let omega_n = state.c_g_n * opts.earth_rate_g;
    let residuals: Vec<FixResidual> = windows
        .iter()
        .flat_map(|w| &fixes[w.start..w.end])
        .map(|f| FixResidual {
            t_s: f.t,
            residual: state.residual(f, &omega_n),
        })
        .collect();
    let n = residuals.len() as f64;
    let rms = residuals
        .iter()
        .fold(Vector3::zeros(), |acc, r| {
            acc + r.residual.component_mul(&r.residual)
        })
        .map(|s| (s / n).sqrt());
    let prior = a * h_inv * a.transpose();
    let drive_windows = windows
        .iter()
        .zip(&normals)
        .map(|(w, (hw, _))| {
            let part = a * h_inv * hw * h_inv * a.transpose();
            let fx = &fixes[w.start..w.end];
            DriveWindow {
                start_s: fx[0].t,
                end_s: fx[fx.len() - 1].t,
                fixes: fx.len(),
                kind: window_kind(ahrs, fx[0].t, fx[fx.len() - 1].t, opts.gravity),
                share: std::array::from_fn(|i| part[(i, i)] / prior[(i, i)]),
                rms: window_rms(state, fx, &omega_n),
            }
        })
        .collect();
    Ok(DriveSolution {
        c_g_n: state.c_g_n,
        angles: Table2Angles::from_c_g_n(&state.c_g_n),
        angle_sigma: std::array::from_fn(|i| angle_cov[(i, i)].max(0.0).sqrt()),
        rotation_sigma: Vector3::new(sd(0), sd(1), sd(2)),
        lever_arm_b: state.lever,
        lever_arm_sigma: Vector3::new(sd(6), sd(7), 0.0),
        accel_bias_b: state.bias,
        accel_bias_sigma: Vector3::new(sd(3), sd(4), sd(5)),
        time_offset_s: state.dt,
        time_offset_sigma_s: sd(8),
        covariance,
        start_c_g_n: how.start_c_g_n,
        iterations: how.iterations,
        windows: drive_windows,
        residuals,
        rms,
        fixes_used: windows.iter().map(|w| w.end - w.start).sum(),
        manoeuvres: how.manoeuvres,
        left_out: how.left_out,
    })
}

/// Refuses a solution some part of which the drive left undetermined.
fn check_determined(sol: &DriveSolution, opts: &DriveOptions) -> Result<(), DriveError> {
    let names = ["yaw", "pitch", "roll"];
    for (name, s) in names.iter().zip(sol.angle_sigma) {
        if s.is_nan() || s > opts.max_angle_sigma {
            return Err(DriveError::Undetermined(format!(
                "{name} 1-sigma {:.3} deg exceeds {:.3} deg ({})",
                s.to_degrees(),
                opts.max_angle_sigma.to_degrees(),
                sol.manoeuvres
            )));
        }
    }
    let worst = sol.lever_arm_sigma.max();
    if worst.is_nan() || worst > opts.max_lever_arm_sigma {
        return Err(DriveError::Undetermined(format!(
            "lever arm 1-sigma {:.1} mm exceeds {:.1} mm: the drive needs more turning ({})",
            worst * 1e3,
            opts.max_lever_arm_sigma * 1e3,
            sol.manoeuvres
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::Euler;
    use crate::rng::Rng;
    use crate::time::Timestamp;

    /// A synthetic drive: a figure of eight (both turning senses) at a
    /// speed that varies (speeding up and slowing down), a little body
    /// wobble; `straight` drives a straight line at constant speed instead,
    /// `circle` a circle of one sense at constant speed.
    #[derive(Clone, Copy)]
    enum Path {
        FigureEight,
        Straight,
        Circle,
        Standing,
    }

    /// Position, velocity, acceleration in g and attitude at t.
    fn motion(path: Path, t: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>, Euler) {
        let (p, v, a) = match path {
            Path::FigureEight => {
                let (s, ds, dds) = (
                    t - (0.5 / 0.3) * (0.3 * t).cos(),
                    1.0 + 0.5 * (0.3 * t).sin(),
                    0.15 * (0.3 * t).cos(),
                );
                let (sx, cx) = (0.2 * s).sin_cos();
                let (sy, cy) = (0.4 * s).sin_cos();
                let p = Vector3::new(6.0 * sx, 3.0 * sy, 0.0);
                let dp = Vector3::new(1.2 * cx, 1.2 * cy, 0.0);
                let ddp = Vector3::new(-0.24 * sx, -0.48 * sy, 0.0);
                (p, dp * ds, ddp * (ds * ds) + dp * dds)
            }
            Path::Straight => (
                Vector3::new(0.8 * t, 0.3 * t, 0.0),
                Vector3::new(0.8, 0.3, 0.0),
                Vector3::zeros(),
            ),
            Path::Circle => {
                let (s, c) = (0.25 * t).sin_cos();
                (
                    Vector3::new(4.0 * s, 4.0 * c, 0.0),
                    Vector3::new(c, -s, 0.0),
                    Vector3::new(-0.25 * s, -0.25 * c, 0.0),
                )
            }
            Path::Standing => (Vector3::zeros(), Vector3::zeros(), Vector3::zeros()),
        };
        let heading = if v.norm() > 1e-9 { v.x.atan2(v.y) } else { 0.7 };
        let pitch = 0.3f64.to_radians() * (std::f64::consts::TAU * t / 7.0).sin();
        let roll = 0.2f64.to_radians() * (std::f64::consts::TAU * t / 11.0).sin();
        (p, v, a, Euler::new(heading, pitch, roll))
    }

    struct Truth {
        c_g_n: Matrix3<f64>,
        lever: Vector3<f64>,
        bias: Vector3<f64>,
        dt: f64,
    }

    fn truth() -> Truth {
        Truth {
            c_g_n: Table2Angles {
                yaw: (-40.767f64).to_radians(),
                pitch: 0.155f64.to_radians(),
                roll: 1.745f64.to_radians(),
            }
            .c_g_n(),
            lever: Vector3::new(0.12, 0.25, 0.9),
            bias: Vector3::new(0.015, -0.02, 0.01),
            dt: 0.003,
        }
    }

    /// Noise: (AHRS tilt and heading, rad; accelerometer white noise
    /// density, m/s^2/sqrt(Hz); tracker, m).
    fn simulate(
        path: Path,
        secs: f64,
        noise: [f64; 4],
        seed: u64,
    ) -> (Vec<AhrsSample>, Vec<TrackerReport>, Truth, Earth) {
        let tr = truth();
        let earth = Earth::new(39.1f64.to_radians(), 50.0, None);
        let mut rng = Rng::new(seed);
        let ahrs_hz = 200.0;
        let g_vec = Vector3::new(0.0, 0.0, -earth.gravity);
        let ahrs = (0..(secs * ahrs_hz) as usize)
            .map(|k| {
                let t = k as f64 / ahrs_hz;
                let (_, v, a, e) = motion(path, t);
                let f_g = a + 2.0 * earth.omega_ie.cross(&v) - g_vec;
                let accel_noise = Vector3::new(rng.normal(), rng.normal(), rng.normal())
                    * noise[2]
                    * ahrs_hz.sqrt();
                let f_b = e.c_b_g().transpose() * f_g + tr.bias + accel_noise;
                let mut e = e;
                e.pitch += rng.normal() * noise[0];
                e.roll += rng.normal() * noise[0];
                e.heading += rng.normal() * noise[1];
                AhrsSample {
                    t: Timestamp((t * 1e9).round() as i64),
                    attitude: e,
                    f_b,
                }
            })
            .collect();
        let origin = Vector3::new(8.0, 5.0, -0.8);
        let tracker = (0..(secs * 100.0) as usize - 1)
            .map(|k| {
                let t = k as f64 / 100.0 + 0.0021;
                let (p, _, _, e) = motion(path, t - tr.dt);
                let z = origin + tr.c_g_n * (p + e.c_b_g() * tr.lever);
                let n = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * noise[3];
                TrackerReport {
                    t: Timestamp((t * 1e9).round() as i64),
                    position: Some(z + n),
                }
            })
            .collect();
        (ahrs, tracker, tr, earth)
    }

    fn options(earth: &Earth, tr: &Truth) -> DriveOptions {
        DriveOptions {
            lever_arm_z_m: tr.lever.z,
            ..DriveOptions::at_site(earth)
        }
    }

    fn realistic() -> [f64; 4] {
        [
            0.05f64.to_radians(),
            0.1f64.to_radians(),
            100e-6 * 9.81,
            60e-6,
        ]
    }

    #[test]
    fn exact_data_recovers_the_truth() {
        let (ahrs, tracker, tr, earth) = simulate(Path::FigureEight, 120.0, [0.0; 4], 1);
        let sol = solve_drive(&ahrs, &tracker, &options(&earth, &tr)).unwrap();
        let e = crate::conventions::rotation_angle_between(&sol.c_g_n, &tr.c_g_n);
        assert!(e < 2e-6, "C_g^n off by {e} rad");
        assert!(
            (sol.lever_arm_b - tr.lever).norm() < 1e-5,
            "{}",
            sol.lever_arm_b
        );
        assert!(
            (sol.accel_bias_b - tr.bias).norm() < 1e-5,
            "{}",
            sol.accel_bias_b
        );
        // What is left is the first-order time offset's `a dt^2 / 2`.
        assert!(
            (sol.time_offset_s - tr.dt).abs() < 1e-5,
            "{}",
            sol.time_offset_s
        );
        let shares: f64 = sol.windows.iter().map(|w| w.share[0]).sum();
        assert!((shares - 1.0).abs() < 1e-9, "yaw shares sum to {shares}");
    }

    #[test]
    fn noisy_drives_are_within_their_sigmas() {
        let mut sum_sq = 0.0;
        let mut n = 0.0;
        for seed in 0..8 {
            let (ahrs, tracker, tr, earth) = simulate(Path::FigureEight, 90.0, realistic(), seed);
            let sol = solve_drive(&ahrs, &tracker, &options(&earth, &tr))
                .unwrap_or_else(|e| panic!("seed {seed}: {e}"));
            let truth = Table2Angles::from_c_g_n(&tr.c_g_n);
            let err = [
                sol.angles.yaw - truth.yaw,
                sol.angles.pitch - truth.pitch,
                sol.angles.roll - truth.roll,
            ];
            for (e, s) in err.iter().zip(sol.angle_sigma) {
                assert!(e.abs() < 5.0 * s, "seed {seed}: error {e} sigma {s}");
                assert!(s < 0.05f64.to_radians(), "seed {seed}: sigma {s}");
                sum_sq += (e / s).powi(2);
                n += 1.0;
            }
            assert!(
                (sol.lever_arm_b - tr.lever).norm() < 2e-3,
                "{}",
                sol.lever_arm_b
            );
        }
        let rms = (sum_sq / n).sqrt();
        assert!((0.4..2.0).contains(&rms), "error / sigma RMS {rms}");
    }

    #[test]
    fn a_straight_line_at_constant_speed_is_refused() {
        let (ahrs, tracker, _, earth) = simulate(Path::Straight, 60.0, realistic(), 3);
        let err = solve_drive(&ahrs, &tracker, &DriveOptions::at_site(&earth)).unwrap_err();
        let DriveError::Unobservable { missing, .. } = &err else {
            panic!("{err}");
        };
        assert_eq!(
            missing,
            &[MissingManoeuvre::Accelerations, MissingManoeuvre::Turns]
        );
        let text = err.to_string();
        assert!(
            text.contains("starts and stops") && text.contains("no turns"),
            "{text}"
        );
    }

    #[test]
    fn standing_still_is_refused() {
        let (ahrs, tracker, _, earth) = simulate(Path::Standing, 60.0, realistic(), 4);
        let err = solve_drive(&ahrs, &tracker, &DriveOptions::at_site(&earth)).unwrap_err();
        assert!(matches!(err, DriveError::NoMotion { .. }), "{err}");
        assert!(err.to_string().contains("standing still"), "{err}");
    }

    #[test]
    fn circles_of_one_sense_are_refused() {
        let (ahrs, tracker, _, earth) = simulate(Path::Circle, 60.0, realistic(), 5);
        let err = solve_drive(&ahrs, &tracker, &DriveOptions::at_site(&earth)).unwrap_err();
        let DriveError::Unobservable { missing, .. } = &err else {
            panic!("{err}");
        };
        assert!(
            matches!(missing[..], [MissingManoeuvre::OtherTurningSense { .. }]),
            "{err}"
        );
    }

    #[test]
    fn too_few_fixes_and_unsorted_times_are_errors() {
        let (ahrs, mut tracker, _, earth) = simulate(Path::FigureEight, 30.0, [0.0; 4], 6);
        let opts = DriveOptions::at_site(&earth);
        let few = solve_drive(&ahrs, &tracker[..100], &opts).unwrap_err();
        assert!(
            matches!(few, DriveError::TooFewFixes { fixes: 100, .. }),
            "{few}"
        );
        tracker.swap(10, 11);
        let unsorted = solve_drive(&ahrs, &tracker, &opts).unwrap_err();
        assert_eq!(
            unsorted,
            DriveError::Unsorted {
                source: DriveSource::Tracker,
                index: 11
            }
        );
    }
}
