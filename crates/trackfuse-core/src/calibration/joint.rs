//! The joint least-squares method: every row of every station at once.
//!
//! Model. Row k of station s gives `R_k = C_b^g` (AHRS) and `S_k = C_t^n`
//! (a Kabsch fit of the three measured points to the target geometry). The
//! chain `C_t^g = C_b^g C_t^b = C_n^g C_t^n` reads
//!
//! ```text
//! R_k X = Y_s S_k,      X = C_t^b,  Y_s = C_n^g = (C_g^n)^T.
//! ```
//!
//! The residual of a row is the rotation vector, in g (east, north, up),
//! of `R_k X S_k^T Y_s^T`: zero for perfect data. The AHRS error is a small
//! rotation in g (tilt about east and north, heading about up) and the
//! target-frame error a small rotation of `S_k`, so the residual's
//! covariance is `diag(st^2, st^2, sh^2) + G_k Sigma_S G_k^T`, `G_k = Y_s S_k`,
//! with `Sigma_S` the Kabsch rotation covariance for the station's tracker
//! noise. The tracker noise is estimated per station from the Kabsch
//! residuals; the AHRS tilt and heading variances from the attitude
//! residuals (variance components, corrected for the degrees of freedom
//! the fit uses). So every sigma comes from the session's own residuals.
//!
//! Solution. A closed-form start: within each station
//! `(R_j^T R_k) X = X (S_j^T S_k)`, so the rotation axes of the body and
//! target relative motions are related by `X` (Park and Martin); `X` from
//! those axis pairs by the SVD, then each `Y_s` as the projected mean of
//! `R_k X S_k^T`. Then Levenberg-Marquardt on SO(3) with perturbations
//! `X exp(xi)` and `exp(eta_s) Y_s`, weights from the covariance above,
//! alternating with the variance-component estimate until both settle.
//!
//! Outliers. A row whose Kabsch fit is inconsistent with a rigid target
//! (normalised residual, 3 degrees of freedom, above the threshold) is left
//! out from the start; then, one at a time, the row with the largest
//! normalised attitude residual `sqrt(r^T C^-1 r)` is left out while it is
//! above the threshold, and the fit repeated.

use super::geometry::{fit_frame, fit_rotation, frame_fit_rotation_covariance};
use super::{
    CalibrationError, Phase, PoseEstimate, Session, TargetGeometry, row_c_g_n, so3, validate,
};
use crate::conventions::{Table2Angles, nearest_rotation};
use nalgebra::{DMatrix, DVector, Matrix3, Vector3};

/// Median of the chi-square distribution with 3 degrees of freedom.
const MEDIAN_CHI2_3: f64 = 2.365_973_884_375_338;
/// Smallest noise figures the variance estimates may reach (rad, m), so that
/// noiseless sessions keep finite weights.
const MIN_ANGLE_SIGMA: f64 = 1e-10;
const MIN_TRACKER_SIGMA: f64 = 1e-10;

/// Tuning of the joint method.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointOptions {
    /// A row is an outlier when its normalised residual (the square root of
    /// its chi-square with 3 degrees of freedom) exceeds this.
    pub outlier_threshold: f64,
    /// At most this fraction of a station's rows may be left out.
    pub max_outlier_fraction: f64,
    /// A result with any 1-sigma rotation uncertainty above this (rad) is
    /// reported as unobservable.
    pub max_sigma: f64,
    /// Pairs of rows whose relative attitude is smaller than this (rad) do
    /// not enter the closed-form start.
    pub min_pair_angle: f64,
    /// Priors for the AHRS noise, used only until (or when) the residuals
    /// have too few degrees of freedom to estimate it (rad).
    pub prior_tilt_sigma: f64,
    pub prior_heading_sigma: f64,
}

impl Default for JointOptions {
    fn default() -> Self {
        Self {
            outlier_threshold: 5.0,
            max_outlier_fraction: 0.25,
            max_sigma: 2f64.to_radians(),
            min_pair_angle: 2f64.to_radians(),
            prior_tilt_sigma: 0.05f64.to_radians(),
            prior_heading_sigma: 0.1f64.to_radians(),
        }
    }
}

/// Why a row was left out.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum OutlierKind {
    /// The three points do not fit the target geometry (a mis-measured point).
    PointFit,
    /// The attitude disagrees with the rest (a bumped target, a wrong reading).
    Attitude,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outlier {
    /// Index into [`Session::rows`].
    pub row: usize,
    pub kind: OutlierKind,
    /// Normalised residual at the final solution.
    pub normalized: f64,
    /// Attitude residual angle (rad) or RMS point residual (m).
    pub magnitude: f64,
}

/// Every row's residuals at the final solution (left-out rows included).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowResidual {
    pub row: usize,
    /// Rotation vector of `R_k X S_k^T Y_s^T` in g (east, north, up), rad.
    pub attitude: Vector3<f64>,
    /// `sqrt(r^T C^-1 r)`.
    pub normalized: f64,
    /// RMS distance of the three points from the fitted target, m.
    pub point_rms: f64,
    /// Normalised Kabsch residual (3 degrees of freedom).
    pub point_normalized: f64,
    pub used: bool,
}

/// Noise figures estimated from the residuals (1 sigma).
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseEstimate {
    /// AHRS tilt error about each horizontal axis, rad.
    pub ahrs_tilt: f64,
    /// AHRS heading error, rad.
    pub ahrs_heading: f64,
    /// Tracker noise per coordinate, per station, m.
    pub tracker: Vec<f64>,
    /// Degrees of freedom of the attitude residuals.
    pub redundancy: usize,
}

#[derive(Debug, Clone, PartialEq)]
pub struct JointStation {
    pub station: usize,
    pub c_g_n: Matrix3<f64>,
    pub angles: Table2Angles,
    /// 1-sigma uncertainty of yaw, pitch, roll (rad).
    pub sigma: [f64; 3],
    /// Covariance of `eta` in `C_n^g = exp(eta) Y`, g coordinates.
    pub covariance: Matrix3<f64>,
    /// Pose rows used.
    pub poses: usize,
    /// All rows used.
    pub rows_used: usize,
    /// Per-row `C_g^n = (R_k X S_k^T)^T` of the pose rows used (of all rows
    /// used when the station has no pose rows): the per-pose scatter.
    pub per_pose: Vec<PoseEstimate>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct JointSolution {
    pub c_t_b: Matrix3<f64>,
    /// Covariance of `xi` in `C_t^b = X exp(xi)`, t coordinates.
    pub c_t_b_covariance: Matrix3<f64>,
    /// 1-sigma uncertainty of small rotations about x_b, y_b, z_b (rad).
    pub c_t_b_sigma: Vector3<f64>,
    /// The closed-form start.
    pub start_c_t_b: Matrix3<f64>,
    pub stations: Vec<JointStation>,
    pub residuals: Vec<RowResidual>,
    pub outliers: Vec<Outlier>,
    pub noise: NoiseEstimate,
    /// Levenberg-Marquardt iterations, all passes.
    pub iterations: usize,
}

struct RowData {
    station: usize,
    r: Matrix3<f64>,
    s: Matrix3<f64>,
    point_ss: f64,
}

#[derive(Clone, Copy)]
struct Noise {
    tilt2: f64,
    heading2: f64,
}

struct Problem<'a> {
    rows: &'a [RowData],
    /// Kabsch rotation covariance per station, t coordinates.
    sigma_s: Vec<Matrix3<f64>>,
    /// Parameter block of each station (None: no rows used).
    block: Vec<Option<usize>>,
    nparams: usize,
}

impl<'a> Problem<'a> {
    /// The problem over `rows` with the rows `used` so far: a parameter
    /// block for `X` and one for each station, every station with a row used.
    fn new(
        rows: &'a [RowData],
        used: &[bool],
        tracker_var: &[f64],
        unit_cov: &Matrix3<f64>,
        stations: &[String],
    ) -> Result<Self, CalibrationError> {
        let sigma_s: Vec<Matrix3<f64>> = tracker_var.iter().map(|&v| *unit_cov * v).collect();
        let mut block = vec![None; stations.len()];
        let mut nparams = 3;
        for (s, b) in block.iter_mut().enumerate() {
            if (0..rows.len()).any(|k| used[k] && rows[k].station == s) {
                *b = Some(nparams);
                nparams += 3;
            }
        }
        if let Some(s) = block.iter().position(Option::is_none) {
            return Err(CalibrationError::Unobservable(format!(
                "station {} has no usable rows",
                stations[s]
            )));
        }
        Ok(Self {
            rows,
            sigma_s,
            block,
            nparams,
        })
    }
}

impl Problem<'_> {
    /// Row `k`'s residual at (x, ys) and its normalised size
    /// `sqrt(r^T C^-1 r)`.
    fn normalized_residual(
        &self,
        k: usize,
        x: &Matrix3<f64>,
        ys: &[Matrix3<f64>],
        noise: Noise,
    ) -> (Vector3<f64>, f64) {
        let y = &ys[self.rows[k].station];
        let r = self.residual(k, x, y);
        let w = self
            .covariance(k, y, noise)
            .try_inverse()
            .unwrap_or_else(Matrix3::zeros);
        (r, r.dot(&(w * r)).sqrt())
    }

    fn covariance(&self, k: usize, y: &Matrix3<f64>, noise: Noise) -> Matrix3<f64> {
        let row = &self.rows[k];
        let g = y * row.s;
        Matrix3::from_diagonal(&Vector3::new(noise.tilt2, noise.tilt2, noise.heading2))
            + g * self.sigma_s[row.station] * g.transpose()
    }

    fn residual(&self, k: usize, x: &Matrix3<f64>, y: &Matrix3<f64>) -> Vector3<f64> {
        let row = &self.rows[k];
        so3::log(&(row.r * x * row.s.transpose() * y.transpose()))
    }

    fn cost(&self, used: &[bool], x: &Matrix3<f64>, ys: &[Matrix3<f64>], noise: Noise) -> f64 {
        let mut c = 0.0;
        for (k, row) in self.rows.iter().enumerate() {
            if !used[k] {
                continue;
            }
            let y = &ys[row.station];
            let r = self.residual(k, x, y);
            let w = self
                .covariance(k, y, noise)
                .try_inverse()
                .unwrap_or_else(Matrix3::zeros);
            c += r.dot(&(w * r));
        }
        c
    }

    /// Information matrix and gradient at (x, ys).
    fn normal_equations(
        &self,
        used: &[bool],
        x: &Matrix3<f64>,
        ys: &[Matrix3<f64>],
        noise: Noise,
    ) -> (DMatrix<f64>, DVector<f64>) {
        let mut h = DMatrix::zeros(self.nparams, self.nparams);
        let mut g = DVector::zeros(self.nparams);
        for (k, row) in self.rows.iter().enumerate() {
            if !used[k] {
                continue;
            }
            let Some(b) = self.block[row.station] else {
                continue;
            };
            let y = &ys[row.station];
            let r = self.residual(k, x, y);
            let w = self
                .covariance(k, y, noise)
                .try_inverse()
                .unwrap_or_else(Matrix3::zeros);
            let jinv = so3::right_jacobian_inv(&r);
            let jx = jinv * y * row.s;
            let jy = -jinv;
            let blocks = [(0usize, jx), (b, jy)];
            for &(i, ji) in &blocks {
                let wr = ji.transpose() * w * r;
                for a in 0..3 {
                    g[i + a] += wr[a];
                }
                for &(j, jj) in &blocks {
                    let m = ji.transpose() * w * jj;
                    for a in 0..3 {
                        for c in 0..3 {
                            h[(i + a, j + c)] += m[(a, c)];
                        }
                    }
                }
            }
        }
        (h, g)
    }

    /// Levenberg-Marquardt on SO(3); returns the iterations used.
    fn refine(
        &self,
        used: &[bool],
        x: &mut Matrix3<f64>,
        ys: &mut [Matrix3<f64>],
        noise: Noise,
    ) -> usize {
        let mut lambda = 1e-6;
        let mut cost = self.cost(used, x, ys, noise);
        for it in 0..100 {
            let (h, g) = self.normal_equations(used, x, ys, noise);
            let mut accepted = false;
            while lambda < 1e12 {
                let mut a = h.clone();
                for i in 0..self.nparams {
                    a[(i, i)] += lambda * h[(i, i)].max(1e-300);
                }
                let Some(chol) = a.cholesky() else {
                    lambda *= 10.0;
                    continue;
                };
                let step = chol.solve(&(-&g));
                if step.amax() < 1e-12 {
                    // Converged: the step is below any meaningful angle.
                    return it + 1;
                }
                let (tx, tys) = self.apply(x, ys, &step);
                let tcost = self.cost(used, &tx, &tys, noise);
                if tcost <= cost {
                    *x = tx;
                    ys.copy_from_slice(&tys);
                    let decrease = cost - tcost;
                    cost = tcost;
                    lambda = (lambda * 0.1).max(1e-12);
                    accepted = true;
                    if decrease <= 1e-14 * cost {
                        return it + 1;
                    }
                    break;
                }
                lambda *= 10.0;
            }
            if !accepted {
                return it + 1;
            }
        }
        100
    }

    fn apply(
        &self,
        x: &Matrix3<f64>,
        ys: &[Matrix3<f64>],
        step: &DVector<f64>,
    ) -> (Matrix3<f64>, Vec<Matrix3<f64>>) {
        let v = |i: usize| Vector3::new(step[i], step[i + 1], step[i + 2]);
        let tx = x * so3::exp(&v(0));
        let tys = ys
            .iter()
            .enumerate()
            .map(|(s, y)| match self.block[s] {
                Some(b) => so3::exp(&v(b)) * y,
                None => *y,
            })
            .collect();
        (tx, tys)
    }

    /// Variance components of the AHRS noise from the attitude residuals.
    fn estimate_noise(
        &self,
        used: &[bool],
        x: &Matrix3<f64>,
        ys: &[Matrix3<f64>],
    ) -> Option<Noise> {
        let (mut sum_h, mut sum_v, mut tr_h, mut tr_v, mut n) = (0.0, 0.0, 0.0, 0.0, 0usize);
        for (k, row) in self.rows.iter().enumerate() {
            if !used[k] {
                continue;
            }
            let y = &ys[row.station];
            let r = self.residual(k, x, y);
            let g = y * row.s;
            let cs = g * self.sigma_s[row.station] * g.transpose();
            sum_h += r.x * r.x + r.y * r.y;
            sum_v += r.z * r.z;
            tr_h += cs[(0, 0)] + cs[(1, 1)];
            tr_v += cs[(2, 2)];
            n += 1;
        }
        let obs = 3 * n;
        if obs <= self.nparams + 3 {
            return None;
        }
        let f = (obs - self.nparams) as f64 / obs as f64;
        let floor = MIN_ANGLE_SIGMA * MIN_ANGLE_SIGMA;
        Some(Noise {
            tilt2: ((sum_h / f - tr_h) / (2 * n) as f64).max(floor),
            heading2: ((sum_v / f - tr_v) / n as f64).max(floor),
        })
    }
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// The closed-form start for `X`: the axes of the body and target relative
/// rotations within each station are related by `X`.
fn closed_form_x(
    rows: &[RowData],
    used: &[bool],
    nstations: usize,
    opts: &JointOptions,
) -> Result<Matrix3<f64>, CalibrationError> {
    let (mut from, mut to, mut w) = (Vec::new(), Vec::new(), Vec::new());
    for s in 0..nstations {
        let idx: Vec<usize> = (0..rows.len())
            .filter(|&k| used[k] && rows[k].station == s)
            .collect();
        // At most about 3000 pairs per station.
        let stride = (idx.len() * idx.len() / 6_000).max(1);
        for (a, &j) in idx.iter().enumerate() {
            for &k in idx[a + 1..].iter().step_by(stride) {
                let alpha = so3::log(&(rows[j].r.transpose() * rows[k].r));
                let beta = so3::log(&(rows[j].s.transpose() * rows[k].s));
                let (ta, tb) = (alpha.norm(), beta.norm());
                if ta < opts.min_pair_angle || ta > std::f64::consts::PI - 0.05 {
                    continue;
                }
                // A grossly inconsistent pair (an outlier row) says nothing.
                if (ta - tb).abs() > 5f64.to_radians() {
                    continue;
                }
                from.push(beta / tb);
                to.push(alpha / ta);
                w.push((2.0 * (0.5 * ta).sin()).powi(2));
            }
        }
    }
    if from.is_empty() {
        return Err(CalibrationError::Unobservable(format!(
            "no two rows of one station differ in attitude by more than {:.1} deg, so C_t^b cannot be separated from C_g^n (all poses at one attitude?)",
            opts.min_pair_angle.to_degrees()
        )));
    }
    let (x, s) = fit_rotation(&from, &to, Some(&w)).expect("non-empty");
    let two_axes = s[1] > 1e-3 * s[0];
    if !two_axes {
        return Err(CalibrationError::Unobservable(
            "every attitude change is a rotation about one and the same axis, so C_t^b is undetermined about that axis; add rows turned about a second axis (another turntable phase or poses)".into(),
        ));
    }
    Ok(x)
}

fn station_start(rows: &[RowData], used: &[bool], s: usize, x: &Matrix3<f64>) -> Matrix3<f64> {
    let mut sum = Matrix3::zeros();
    for (k, row) in rows.iter().enumerate() {
        if used[k] && row.station == s {
            sum += row.r * x * row.s.transpose();
        }
    }
    nearest_rotation(&sum).rotation
}

/// Table 2 angles of `C_g^n = (exp(eta) Y)^T` and their Jacobian in eta.
fn angle_jacobian(y: &Matrix3<f64>) -> Matrix3<f64> {
    let h = 1e-6;
    let f = |eta: Vector3<f64>| {
        let a = Table2Angles::from_c_g_n(&(so3::exp(&eta) * y).transpose());
        Vector3::new(a.yaw, a.pitch, a.roll)
    };
    let mut j = Matrix3::zeros();
    for i in 0..3 {
        let mut d = Vector3::zeros();
        d[i] = h;
        let diff = (f(d) - f(-d)).map(super::stats::wrap_pi) / (2.0 * h);
        j.set_column(i, &diff);
    }
    j
}

/// The joint least-squares method on a whole session.
pub fn solve_joint(
    session: &Session,
    target: &TargetGeometry,
    opts: &JointOptions,
) -> Result<JointSolution, CalibrationError> {
    validate(session).map_err(|mut e| e.swap_remove(0))?;
    let nstations = session.stations.len();
    let rows = row_data(session, target)?;
    let unit_cov = frame_fit_rotation_covariance(&target.points)
        .ok_or(CalibrationError::DegenerateRow { row: 0 })?;
    let PointScreen {
        tracker_var,
        point_normalized,
        mut used,
        mut outliers,
    } = screen_points(&rows, nstations, opts);
    let limit = OutlierLimit::new(&rows, &session.stations, opts);
    if let Some(e) = limit.exceeded(&used) {
        return Err(e);
    }
    let problem = Problem::new(&rows, &used, &tracker_var, &unit_cov, &session.stations)?;

    let start = closed_form_x(&rows, &used, nstations, opts)?;
    let Fit {
        x,
        ys,
        noise,
        iterations,
    } = fit_with_outliers(&problem, start, opts, &limit, &mut used, &mut outliers)?;

    let redundancy = (3 * used.iter().filter(|&&u| u).count()).saturating_sub(problem.nparams);
    let p = parameter_covariance(&problem, &used, &x, &ys, noise, opts)?;
    let c_t_b_covariance = block3(&p, 0);
    let cov_b = x * c_t_b_covariance * x.transpose();
    let c_t_b_sigma =
        Vector3::new(cov_b[(0, 0)], cov_b[(1, 1)], cov_b[(2, 2)]).map(|v| v.max(0.0).sqrt());

    let stations = station_results(session, &problem, &used, &x, &ys, &p);
    let residuals = row_residuals(&problem, &used, &point_normalized, &x, &ys, noise);
    for o in &mut outliers {
        if o.kind == OutlierKind::Attitude {
            let (r, normalized) = problem.normalized_residual(o.row, &x, &ys, noise);
            o.normalized = normalized;
            o.magnitude = r.norm();
        }
    }
    outliers.sort_by_key(|o| o.row);
    Ok(JointSolution {
        c_t_b: x,
        c_t_b_covariance,
        c_t_b_sigma,
        start_c_t_b: start,
        stations,
        residuals,
        outliers,
        noise: NoiseEstimate {
            ahrs_tilt: noise.tilt2.sqrt(),
            ahrs_heading: noise.heading2.sqrt(),
            tracker: tracker_var.iter().map(|v| v.sqrt()).collect(),
            redundancy,
        },
        iterations,
    })
}

/// Each row's AHRS attitude and the Kabsch fit of its three points.
fn row_data(session: &Session, target: &TargetGeometry) -> Result<Vec<RowData>, CalibrationError> {
    let mut rows = Vec::with_capacity(session.rows.len());
    for (k, obs) in session.rows.iter().enumerate() {
        let fit = fit_frame(&target.points, &obs.points)
            .ok_or(CalibrationError::DegenerateRow { row: k })?;
        rows.push(RowData {
            station: obs.station,
            r: obs.c_b_g,
            s: fit.rotation,
            point_ss: fit.sum_sq,
        });
    }
    Ok(rows)
}

/// The tracker noise per station and the rows whose points do not fit the
/// target, before any attitude is looked at.
struct PointScreen {
    /// Tracker noise variance per coordinate, per station, m^2.
    tracker_var: Vec<f64>,
    /// Each row's normalised Kabsch residual.
    point_normalized: Vec<f64>,
    /// Rows not left out.
    used: Vec<bool>,
    /// The rows left out, all [`OutlierKind::PointFit`].
    outliers: Vec<Outlier>,
}

/// Tracker noise per station, robustly from the Kabsch residuals (pooled
/// over all rows for a station with fewer than 8), and the rows whose
/// normalised point residual is above the threshold.
fn screen_points(rows: &[RowData], nstations: usize, opts: &JointOptions) -> PointScreen {
    let mut all: Vec<f64> = rows.iter().map(|r| r.point_ss).collect();
    let pooled = median(&mut all) / MEDIAN_CHI2_3;
    let tracker_var: Vec<f64> = (0..nstations)
        .map(|s| {
            let mut v: Vec<f64> = rows
                .iter()
                .filter(|r| r.station == s)
                .map(|r| r.point_ss)
                .collect();
            let var = if v.len() >= 8 {
                median(&mut v) / MEDIAN_CHI2_3
            } else {
                pooled
            };
            var.max(MIN_TRACKER_SIGMA * MIN_TRACKER_SIGMA)
        })
        .collect();
    let point_normalized: Vec<f64> = rows
        .iter()
        .map(|r| (r.point_ss / tracker_var[r.station]).sqrt())
        .collect();
    let used: Vec<bool> = point_normalized
        .iter()
        .map(|&d| d <= opts.outlier_threshold)
        .collect();
    let outliers: Vec<Outlier> = (0..rows.len())
        .filter(|&k| !used[k])
        .map(|k| Outlier {
            row: k,
            kind: OutlierKind::PointFit,
            normalized: point_normalized[k],
            magnitude: (rows[k].point_ss / 3.0).sqrt(),
        })
        .collect();
    PointScreen {
        tracker_var,
        point_normalized,
        used,
        outliers,
    }
}

/// [`JointOptions::max_outlier_fraction`] of each station's rows.
struct OutlierLimit<'a> {
    rows: &'a [RowData],
    /// Station names, for the error.
    stations: &'a [String],
    /// Rows per station.
    station_rows: Vec<usize>,
    max_fraction: f64,
}

impl<'a> OutlierLimit<'a> {
    fn new(rows: &'a [RowData], stations: &'a [String], opts: &JointOptions) -> Self {
        let station_rows = (0..stations.len())
            .map(|s| rows.iter().filter(|r| r.station == s).count())
            .collect();
        Self {
            rows,
            stations,
            station_rows,
            max_fraction: opts.max_outlier_fraction,
        }
    }

    /// The first station with more rows left out than the limit allows.
    fn exceeded(&self, used: &[bool]) -> Option<CalibrationError> {
        (0..self.stations.len()).find_map(|s| {
            let dropped = (0..self.rows.len())
                .filter(|&k| self.rows[k].station == s && !used[k])
                .count();
            (dropped as f64 > self.max_fraction * self.station_rows[s] as f64).then(|| {
                CalibrationError::TooManyOutliers {
                    station: self.stations[s].clone(),
                    excluded: dropped,
                    rows: self.station_rows[s],
                }
            })
        })
    }
}

/// The solution of [`fit_with_outliers`].
struct Fit {
    x: Matrix3<f64>,
    ys: Vec<Matrix3<f64>>,
    noise: Noise,
    /// Levenberg-Marquardt iterations, all passes.
    iterations: usize,
}

/// From the closed-form `start`: the refinement alternating with the noise
/// estimate until both settle, then the row with the worst attitude
/// residual left out while it is above the threshold, and again.
fn fit_with_outliers(
    problem: &Problem,
    start: Matrix3<f64>,
    opts: &JointOptions,
    limit: &OutlierLimit,
    used: &mut [bool],
    outliers: &mut Vec<Outlier>,
) -> Result<Fit, CalibrationError> {
    let rows = problem.rows;
    let mut x = start;
    let mut ys: Vec<Matrix3<f64>> = (0..problem.block.len())
        .map(|s| station_start(rows, used, s, &x))
        .collect();
    let prior = Noise {
        tilt2: opts.prior_tilt_sigma.powi(2),
        heading2: opts.prior_heading_sigma.powi(2),
    };
    let mut noise = prior;
    let mut iterations = 0;
    loop {
        for _ in 0..30 {
            iterations += problem.refine(used, &mut x, &mut ys, noise);
            let Some(new) = problem.estimate_noise(used, &x, &ys) else {
                break;
            };
            let change = ((new.tilt2 / noise.tilt2).ln().abs())
                .max((new.heading2 / noise.heading2).ln().abs());
            noise = new;
            if change < 1e-4 {
                iterations += problem.refine(used, &mut x, &mut ys, noise);
                break;
            }
        }
        // The worst attitude residual among the rows used.
        let worst = (0..rows.len())
            .filter(|&k| used[k])
            .map(|k| {
                let (r, normalized) = problem.normalized_residual(k, &x, &ys, noise);
                (k, normalized, r.norm())
            })
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match worst {
            Some((k, d, mag)) if d > opts.outlier_threshold => {
                used[k] = false;
                if let Some(e) = limit.exceeded(used) {
                    return Err(e);
                }
                outliers.push(Outlier {
                    row: k,
                    kind: OutlierKind::Attitude,
                    normalized: d,
                    magnitude: mag,
                });
            }
            _ => break,
        }
    }
    Ok(Fit {
        x,
        ys,
        noise,
        iterations,
    })
}

/// The covariance of all parameters at the solution; unobservable when
/// the information matrix is singular or a rotation's 1 sigma exceeds
/// [`JointOptions::max_sigma`].
fn parameter_covariance(
    problem: &Problem,
    used: &[bool],
    x: &Matrix3<f64>,
    ys: &[Matrix3<f64>],
    noise: Noise,
    opts: &JointOptions,
) -> Result<DMatrix<f64>, CalibrationError> {
    let (h, _) = problem.normal_equations(used, x, ys, noise);
    let unobservable = || {
        CalibrationError::Unobservable(
            "the rows do not determine C_t^b and every station's C_g^n (the information matrix is singular)".into(),
        )
    };
    let p = h.clone().cholesky().ok_or_else(unobservable)?.inverse();
    let max_eig = p.clone().symmetric_eigenvalues().max();
    let determined = max_eig.max(0.0).sqrt() <= opts.max_sigma;
    if !determined {
        return Err(CalibrationError::Unobservable(format!(
            "the rows leave a rotation uncertain by {:.2} deg (1 sigma), more than {:.2} deg: the attitudes do not vary enough",
            max_eig.max(0.0).sqrt().to_degrees(),
            opts.max_sigma.to_degrees()
        )));
    }
    Ok(p)
}

/// The 3x3 block of `p` at parameter `i`.
fn block3(p: &DMatrix<f64>, i: usize) -> Matrix3<f64> {
    Matrix3::from_fn(|a, b| p[(i + a, i + b)])
}

/// Each station's `C_g^n` with its covariance (from `p`) and sigmas, and
/// the per-pose estimates of its rows used.
fn station_results(
    session: &Session,
    problem: &Problem,
    used: &[bool],
    x: &Matrix3<f64>,
    ys: &[Matrix3<f64>],
    p: &DMatrix<f64>,
) -> Vec<JointStation> {
    let rows = problem.rows;
    let mut stations = Vec::with_capacity(ys.len());
    for (s, y) in ys.iter().enumerate() {
        let b = problem.block[s].expect("every station has rows");
        let covariance = block3(p, b);
        let c_g_n = y.transpose();
        let j = angle_jacobian(y);
        let ca = j * covariance * j.transpose();
        let used_rows: Vec<usize> = (0..rows.len())
            .filter(|&k| used[k] && rows[k].station == s)
            .collect();
        let poses: Vec<usize> = used_rows
            .iter()
            .copied()
            .filter(|&k| session.rows[k].phase == Phase::Pose)
            .collect();
        let scatter_rows = if poses.is_empty() { &used_rows } else { &poses };
        let per_pose = scatter_rows
            .iter()
            .map(|&k| {
                let c = row_c_g_n(&rows[k].r, x, &rows[k].s);
                PoseEstimate {
                    row: k,
                    c_g_n: c,
                    angles: Table2Angles::from_c_g_n(&c),
                }
            })
            .collect();
        stations.push(JointStation {
            station: s,
            c_g_n,
            angles: Table2Angles::from_c_g_n(&c_g_n),
            sigma: [ca[(0, 0)], ca[(1, 1)], ca[(2, 2)]].map(|v| v.max(0.0).sqrt()),
            covariance,
            poses: poses.len(),
            rows_used: used_rows.len(),
            per_pose,
        });
    }
    stations
}

/// Every row's residuals at the solution, left-out rows included.
fn row_residuals(
    problem: &Problem,
    used: &[bool],
    point_normalized: &[f64],
    x: &Matrix3<f64>,
    ys: &[Matrix3<f64>],
    noise: Noise,
) -> Vec<RowResidual> {
    let rows = problem.rows;
    (0..rows.len())
        .map(|k| {
            let (r, normalized) = problem.normalized_residual(k, x, ys, noise);
            RowResidual {
                row: k,
                attitude: r,
                normalized,
                point_rms: (rows[k].point_ss / 3.0).sqrt(),
                point_normalized: point_normalized[k],
                used: used[k],
            }
        })
        .collect()
}
