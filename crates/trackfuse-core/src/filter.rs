//! The error-state Kalman filter behind dead reckoning.
//!
//! Error state (13): position of the accelerometer centre in n (3),
//! velocity in n (3), accelerometer bias in b (3), the AHRS attitude error
//! about the geographic east, north and up axes (3: the tilt and the
//! heading error), and the time offset of the tracker's fixes against the
//! AHRS's time line (1).
//!
//! - The tilt error is what a real AHRS gets wrong slowly in pitch and roll
//!   (a fraction of a degree, wandering over minutes); it leaks gravity
//!   into the horizontal acceleration (0.03 deg is 0.5 mg) in g, while a
//!   bias stays fixed in b.
//! - The heading error is the yaw between the AHRS's heading and the one
//!   the alignment `C_g^n` was made with: a magnetometer-aided heading
//!   wanders by a degree or more near steel. It turns the horizontal
//!   acceleration and the lever arm.
//! - The time offset `tau` is how much later a fix is stamped than the
//!   reflector was where it reports: a tracker's processing and network
//!   delay not stated in `tracker.latency_ms`, minus the AHRS's own delay.
//!
//! All of them are removed from what dead reckoning integrates.
//!
//! Dynamics (first order over a step `d`):
//!
//! ```text
//! dp' = dv
//! dv' = -C_b^n db + C_g^n [f^g x] dpsi + w_a
//! db' = w_b                          (random walk)
//! dpsi' = -dpsi / T + w_psi          (first-order Gauss-Markov, in the
//!                                     covariance; the estimate is held)
//! dtau' = w_tau                      (random walk)
//! ```
//!
//! The attitude error's covariance follows its Gauss-Markov model (it
//! grows towards the configured wander while nothing observes it), but its
//! estimate is held rather than relaxed towards zero: a heading disturbed
//! by a steel rack stays disturbed while the vehicle stands next to it.
//!
//! Measurement: the tracker sees the reflector `tau` before the fix's time
//! stamp `t`, `z = r(t - tau)` with `r = p + C_g^n C_b^g l`, predicted as
//! `r(t) - v_r tau + a_r tau^2 / 2` (reflector velocity and acceleration),
//! so `H = [I, -tau I, 0, C_g^n [l^g x], -v_r + a_r tau]`.
//!
//! The covariance is propagated with the sparsity of the transition matrix
//! spelled out, which is what keeps one AHRS step within a few hundred
//! nanoseconds; `tests::structured_propagation_matches_dense` checks it
//! against the plain `F P F^T + Q`.

use nalgebra::{Matrix3, Rotation3, SMatrix, SVector, Vector3};

pub use super::time_offset::TimeOffsetModel;

pub const N: usize = 13;
pub type Cov = SMatrix<f64, N, N>;
pub type ErrorVector = SVector<f64, N>;

/// Index of each block in the error state.
pub const P: usize = 0;
pub const V: usize = 3;
pub const B: usize = 6;
/// Attitude error east, north (the tilt) and up (the heading error).
pub const PSI: usize = 9;
pub const HEADING: usize = PSI + 2;
pub const TAU: usize = 12;

/// Noise model of the sensors, all in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseModel {
    /// Accelerometer white noise density, m/s^2/sqrt(Hz): the configured
    /// value, a floor for the estimate the filter uses.
    pub accel_density: f64,
    /// White noise of the AHRS attitude angles, per sample, rad.
    pub attitude_white: f64,
    /// Initial accelerometer bias uncertainty, 1 sigma per axis, m/s^2.
    pub bias_initial: f64,
    /// Bias random walk, m/s^2/sqrt(s).
    pub bias_walk: f64,
    /// Tilt error: stationary 1 sigma, rad, and correlation time, s.
    pub tilt_sigma: f64,
    pub tilt_time: f64,
    /// Heading error: stationary 1 sigma, rad, and correlation time, s.
    pub heading_sigma: f64,
    pub heading_time: f64,
    /// Velocity uncertainty at initialisation, 1 sigma per axis, m/s.
    pub velocity_initial: f64,
}

/// A fix weighed against the prediction: its innovation, and what the
/// update needs of that computation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Weighed {
    pub innovation: Innovation,
    s_inv: Matrix3<f64>,
    /// `P H^T`, the fix's noise and its measurement matrix.
    pht: SMatrix<f64, N, 3>,
    r: Vector3<f64>,
    model: FixModel,
}

impl Weighed {
    /// The Kalman gain the update applies: `P H^T S^-1`, with the time
    /// offset's row zeroed (a consider state) and the heading's while the
    /// vehicle stands still.
    #[inline]
    pub fn gain(&self) -> SMatrix<f64, N, 3> {
        let mut k: SMatrix<f64, N, 3> = self.pht * self.s_inv;
        k.row_mut(TAU).fill(0.0);
        if self.model.hold_heading {
            k.row_mut(HEADING).fill(0.0);
        }
        k
    }

    /// The fix as a measurement: its model, `S^-1` and residual.
    pub fn measurement(&self) -> FixMeasurement {
        FixMeasurement {
            model: self.model,
            s_inv: self.s_inv,
            residual: self.innovation.residual,
            noise_var: self.r,
        }
    }
}

/// A fix as the smoother takes it: `H` (by its blocks), the inverse of the
/// innovation covariance `S = H P H^T + R`, and the residual `z - h(x)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixMeasurement {
    pub model: FixModel,
    pub s_inv: Matrix3<f64>,
    pub residual: Vector3<f64>,
    /// The fix's own noise variance per axis, m^2.
    pub noise_var: Vector3<f64>,
}

/// The transition matrix of one covariance step over `d` seconds, by its
/// blocks: `Phi = I` but for `Phi[p, v] = d I`, `Phi[v, (b, psi)] = g`
/// and the attitude error's decay on its diagonal.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Transition {
    pub d: f64,
    pub g: SMatrix<f64, 3, 6>,
    pub tilt_decay: f64,
    pub heading_decay: f64,
}

impl Transition {
    /// No step at all.
    pub fn identity() -> Self {
        Self {
            d: 0.0,
            g: SMatrix::zeros(),
            tilt_decay: 1.0,
            heading_decay: 1.0,
        }
    }

    /// `Phi` as a dense matrix.
    pub fn matrix(&self) -> Cov {
        let mut phi = Cov::identity();
        for i in 0..3 {
            phi[(P + i, V + i)] = self.d;
            for k in 0..6 {
                phi[(V + i, B + k)] = self.g[(i, k)];
            }
        }
        phi[(PSI, PSI)] = self.tilt_decay;
        phi[(PSI + 1, PSI + 1)] = self.tilt_decay;
        phi[(HEADING, HEADING)] = self.heading_decay;
        phi
    }
}

/// What the filter reports about one measurement update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Innovation {
    /// z - h(x), m.
    pub residual: Vector3<f64>,
    /// Squared Mahalanobis distance of the residual.
    pub d2: f64,
}

/// The measurement matrix of one fix, by its blocks:
/// `H = [I, h_v I, 0, lever_cols, h_tau]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixModel {
    /// `C_g^n [l^g x]`, columns east, north and up.
    pub lever_cols: Matrix3<f64>,
    /// `-tau`: the predicted fix moves back along the velocity.
    pub h_v: f64,
    /// `-v_r + a_r tau`: the predicted fix against the time offset.
    pub h_tau: Vector3<f64>,
    /// The vehicle stands still: nothing can show the heading error, and
    /// a fix must not move it through its correlations with the position
    /// (its gain row is zeroed; the Joseph form keeps the covariance right
    /// for that gain).
    pub hold_heading: bool,
}

impl FixModel {
    /// The part of `H` a position in n depends on without a time offset
    /// (what the output's covariance uses).
    pub fn position_only(lever_cols: Matrix3<f64>) -> Self {
        Self {
            lever_cols,
            h_v: 0.0,
            h_tau: Vector3::zeros(),
            hold_heading: false,
        }
    }

    /// `H` as a dense 3 x N matrix.
    pub fn matrix(&self) -> SMatrix<f64, 3, N> {
        let mut h = SMatrix::<f64, 3, N>::zeros();
        for i in 0..3 {
            h[(i, P + i)] = 1.0;
            h[(i, V + i)] = self.h_v;
            h[(i, TAU)] = self.h_tau[i];
        }
        h.fixed_view_mut::<3, 3>(0, PSI).copy_from(&self.lever_cols);
        h
    }

    /// `P H^T` (N x 3): whole columns, contiguous in nalgebra's
    /// column-major storage.
    #[inline]
    fn pht(&self, cov: &Cov) -> SMatrix<f64, N, 3> {
        let mut out: SMatrix<f64, N, 3> = cov.fixed_columns::<3>(P).into_owned();
        if self.h_v != 0.0 {
            out += cov.fixed_columns::<3>(V) * self.h_v;
        }
        out += cov.fixed_columns::<3>(PSI) * self.lever_cols.transpose();
        out += cov.column(TAU) * self.h_tau.transpose();
        out
    }

    /// `H x` for an N x 3 matrix `x`: `H (P H^T)` is `H P H^T`.
    #[inline]
    fn apply(&self, x: &SMatrix<f64, N, 3>) -> Matrix3<f64> {
        let mut out: Matrix3<f64> = x.fixed_rows::<3>(P).into_owned();
        if self.h_v != 0.0 {
            out += x.fixed_rows::<3>(V) * self.h_v;
        }
        out += self.lever_cols * x.fixed_rows::<3>(PSI);
        out += self.h_tau * x.row(TAU);
        out
    }
}

/// Filter state: the estimated error-model quantities and the covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorStateFilter {
    pub cov: Cov,
    /// Estimated accelerometer bias in b, m/s^2.
    pub bias: Vector3<f64>,
    /// Estimated AHRS attitude error in g (east, north: tilt; up: heading),
    /// rad; set through [`Self::set_psi`], which keeps `correction` with it.
    psi: Vector3<f64>,
    /// `exp(-[psi x])`: the exact rotation the estimate stands for.
    correction: Matrix3<f64>,
    /// Estimated tracker time offset, s (fix stamp minus when it was true).
    pub tau: f64,
    pub noise: NoiseModel,
    pub time_offset: TimeOffsetModel,
    /// The accelerometer white noise density in use, m/s^2/sqrt(Hz): the
    /// configured one or the larger one the vehicle shows
    /// (`crate::noise_estimate`).
    pub accel_density: f64,
}

impl ErrorStateFilter {
    /// A filter at a first fix: position known to the tracker's noise,
    /// velocity, bias, attitude error and time offset known only to their
    /// priors.
    pub fn new(
        noise: NoiseModel,
        time_offset: TimeOffsetModel,
        position_var: Vector3<f64>,
    ) -> Self {
        let mut cov = Cov::zeros();
        for i in 0..3 {
            cov[(P + i, P + i)] = position_var[i];
            cov[(V + i, V + i)] = noise.velocity_initial.powi(2);
            cov[(B + i, B + i)] = noise.bias_initial.powi(2);
        }
        for i in 0..2 {
            cov[(PSI + i, PSI + i)] = noise.tilt_sigma.powi(2);
        }
        cov[(HEADING, HEADING)] = noise.heading_sigma.powi(2);
        cov[(TAU, TAU)] = time_offset.sigma.powi(2);
        Self {
            cov,
            bias: Vector3::zeros(),
            psi: Vector3::zeros(),
            correction: Matrix3::identity(),
            tau: time_offset.initial,
            noise,
            time_offset,
            accel_density: noise.accel_density,
        }
    }

    /// The estimated attitude error, rad.
    #[inline]
    pub fn psi(&self) -> Vector3<f64> {
        self.psi
    }

    /// Sets the attitude error estimate, and the rotation it stands for.
    pub fn set_psi(&mut self, psi: Vector3<f64>) {
        self.psi = psi;
        // The exact rotation, not its first order `I - [psi x]`: a heading
        // error of a few degrees (a magnetometer near steel) would
        // otherwise stretch the lever arm by psi^2/2 (a millimetre at 6 deg
        // on 0.3 m), which the filter reads as more heading error and
        // follows away (a start of motion with the heading held at its
        // 1 deg prior did). The linearisation about it, `[v x]`, is the
        // same to first order in the correction.
        self.correction = *Rotation3::new(-psi).matrix();
    }

    /// The attitude `C_b^g` corrected for the estimated attitude error:
    /// `exp(-[psi x]) C_meas`.
    #[inline]
    pub fn corrected(&self, c_b_g_measured: &Matrix3<f64>) -> Matrix3<f64> {
        self.correction * c_b_g_measured
    }

    /// A vector in g corrected for the estimated attitude error:
    /// `exp(-[psi x]) v`.
    #[inline]
    pub fn correct_vector(&self, v: &Vector3<f64>) -> Vector3<f64> {
        self.correction * v
    }

    /// Propagates the covariance over `d` seconds. `c_b_n` is the corrected
    /// attitude in n, `f_g` the specific force in g, `sample_interval` the
    /// AHRS interval the step belongs to (the attitude white noise is per
    /// sample).
    ///
    /// Returns the transition it applied (the identity for `d <= 0`, which
    /// changes nothing), for the smoother (`crate::smoother`).
    #[inline(always)]
    pub fn propagate(
        &mut self,
        d: f64,
        c_b_n: &Matrix3<f64>,
        c_g_n: &Matrix3<f64>,
        f_g: &Vector3<f64>,
        sample_interval: f64,
    ) -> Transition {
        if d <= 0.0 {
            return Transition::identity();
        }
        let decay = Decay {
            tilt: decay_factor(d / self.noise.tilt_time),
            heading: decay_factor(d / self.noise.heading_time),
        };
        let g = self.transition_block(d, c_b_n, c_g_n, f_g);
        // P <- Phi P Phi^T. For a symmetric P, Phi P = (P Phi^T)^T, so both
        // halves are the same pass, A Phi^T, which only combines whole
        // columns of nalgebra's column-major storage (contiguous,
        // vectorisable), with a transpose between them.
        apply_transition_from_right(&mut self.cov, d, &g, &decay);
        self.cov.transpose_mut();
        apply_transition_from_right(&mut self.cov, d, &g, &decay);
        let next = &mut self.cov;
        // Process noise.
        let nm = &self.noise;
        let qv = self.accel_density.powi(2) * d;
        let qv_tilt = (f_g.z * nm.attitude_white).powi(2) * sample_interval * d;
        let qb = nm.bias_walk.powi(2) * d;
        for i in 0..3 {
            let q_att = if i < 2 { qv_tilt } else { 0.0 };
            next[(V + i, V + i)] += qv + q_att;
            next[(B + i, B + i)] += qb;
        }
        let q_tilt = nm.tilt_sigma.powi(2) * (1.0 - decay.tilt * decay.tilt);
        next[(PSI, PSI)] += q_tilt;
        next[(PSI + 1, PSI + 1)] += q_tilt;
        next[(HEADING, HEADING)] +=
            nm.heading_sigma.powi(2) * (1.0 - decay.heading * decay.heading);
        next[(TAU, TAU)] += self.time_offset.walk.powi(2) * d;
        Transition {
            d,
            g,
            tilt_decay: decay.tilt,
            heading_decay: decay.heading,
        }
    }

    /// The 3x6 block of `Phi - I` that maps bias and attitude errors into
    /// the velocity error over `d`.
    #[inline]
    pub fn transition_block(
        &self,
        d: f64,
        c_b_n: &Matrix3<f64>,
        c_g_n: &Matrix3<f64>,
        f_g: &Vector3<f64>,
    ) -> SMatrix<f64, 3, 6> {
        let mut g = SMatrix::<f64, 3, 6>::zeros();
        g.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-c_b_n * d));
        g.fixed_view_mut::<3, 3>(0, 3)
            .copy_from(&(c_g_n * cross_columns(f_g) * d));
        g
    }

    /// The attitude-error columns of the measurement matrix for a lever
    /// arm `l_g` (the lever arm in g): `C_g^n [l^g x]`.
    #[inline]
    pub fn lever_columns(c_g_n: &Matrix3<f64>, l_g: &Vector3<f64>) -> Matrix3<f64> {
        c_g_n * cross_columns(l_g)
    }

    /// Covariance of the reflector position `p + C_b^n l` in n: `H P H^T`
    /// with `H = [I, 0, 0, L, 0]`.
    #[inline]
    pub fn reflector_cov(&self, lever_cols: &Matrix3<f64>) -> Matrix3<f64> {
        let p_pp = self.cov.fixed_view::<3, 3>(P, P);
        let p_psip = self.cov.fixed_view::<3, 3>(PSI, P);
        let p_psipsi = self.cov.fixed_view::<3, 3>(PSI, PSI);
        let cross = lever_cols * p_psip;
        p_pp + cross + cross.transpose() + lever_cols * p_psipsi * lever_cols.transpose()
    }

    /// Takes the time offset `tau` with its 1 sigma from the estimator
    /// beside the filter (`crate::time_offset`); its correlations with the
    /// other states start again from zero.
    pub fn set_time_offset(&mut self, tau: f64, sigma: f64) {
        for j in 0..N {
            self.cov[(TAU, j)] = 0.0;
            self.cov[(j, TAU)] = 0.0;
        }
        self.cov[(TAU, TAU)] = sigma * sigma;
        self.tau = tau;
    }

    /// The diagonal of [`Self::reflector_cov`]: the output's per-axis
    /// variances, at a third of the work.
    #[inline]
    pub fn reflector_var(&self, lever_cols: &Matrix3<f64>) -> Vector3<f64> {
        let c = &self.cov;
        let mut out = Vector3::zeros();
        for a in 0..3 {
            let l = lever_cols.row(a);
            // L P_psi,p column a, and L P_psi,psi L^T at (a, a).
            let mut cross = 0.0;
            let mut quad = 0.0;
            for i in 0..3 {
                cross += l[i] * c[(PSI + i, P + a)];
                let mut row = 0.0;
                for j in 0..3 {
                    row += c[(PSI + i, PSI + j)] * l[j];
                }
                quad += l[i] * row;
            }
            out[a] = c[(P + a, P + a)] + 2.0 * cross + quad;
        }
        out
    }

    /// Innovation of a position fix `residual = z - h(x)` with noise `r`
    /// (variances per axis), without changing the state.
    #[inline]
    pub fn innovation(
        &self,
        residual: Vector3<f64>,
        r: &Vector3<f64>,
        model: &FixModel,
    ) -> Option<Weighed> {
        let pht = model.pht(&self.cov);
        let s = model.apply(&pht) + Matrix3::from_diagonal(r);
        let s_inv = s.try_inverse()?;
        let d2 = (residual.transpose() * s_inv * residual)[(0, 0)];
        if !d2.is_finite() {
            return None;
        }
        Some(Weighed {
            innovation: Innovation { residual, d2 },
            s_inv,
            pht,
            r: *r,
            model: *model,
        })
    }

    /// Kalman update with a weighed fix; returns the error-state
    /// correction for the caller to apply to the navigation state (position
    /// and velocity); bias, attitude error and time offset are applied
    /// here (the offset kept within its bound).
    pub fn update(&mut self, w: &Weighed) -> ErrorVector {
        // The time offset is a consider state: its value and variance come
        // from `crate::time_offset`, never from a fix's update (its gain row
        // is zero), but its uncertainty widens every prediction and builds
        // the correlations that carry it into dead reckoning.
        let k = w.gain();
        // P+ = P - K (P H^T)^T, then the upper triangle mirrored onto the
        // lower, so that it stays exactly symmetric at half the work of
        // the Joseph form. For an optimal gain this is the Joseph form's
        // value. With the offset's gain row zeroed (a consider state) the
        // Joseph form also subtracts `(P H^T)_tau K^T` from the offset's
        // row: the product leaves that row alone and gets its column
        // right, and because the offset is the last state its column is
        // the upper triangle, which the mirroring copies onto the row.
        // (A unit test compares it with the Joseph form for both gains.)
        //
        // The subtraction of two nearly equal variances can round the
        // covariance indefinite where a fix removes almost all of a
        // state's uncertainty (the first fixes, a 100 m lever arm with
        // degrees of tilt against micrometres of tracker noise): when any
        // variance falls by more than JOSEPH_BELOW, or below zero, the
        // update is done again in Joseph form, which keeps it positive.
        // In steady tracking a fix takes about half of the position's
        // variance and the plain form serves.
        let prior = self.cov;
        subtract_outer(&mut self.cov, &k, &w.pht);
        mirror_upper(&mut self.cov);
        let steep = w.model.hold_heading
            || (0..N).any(|i| {
                let (before, after) = (prior[(i, i)], self.cov[(i, i)]);
                // A NaN counts as a fall.
                let kept = after
                    .partial_cmp(&(before * JOSEPH_BELOW))
                    .is_some_and(|o| o.is_ge());
                before > 0.0 && !kept
            });
        if steep {
            self.cov = prior;
            subtract_outer(&mut self.cov, &k, &w.pht);
            let aht = w.model.pht(&self.cov);
            let correction = aht - k * Matrix3::from_diagonal(&w.r);
            subtract_outer(&mut self.cov, &correction, &k);
            symmetrise(&mut self.cov);
        }
        let dx = k * w.innovation.residual;
        self.bias += dx.fixed_rows::<3>(B);
        self.set_psi(self.psi + dx.fixed_rows::<3>(PSI));
        dx
    }

    /// Forgets position and velocity (and their correlations with
    /// everything else) and sets them to `p_var` and `v_var`: a
    /// re-initialisation from fixes. The bias, attitude error and time
    /// offset estimates and their covariance are kept: they describe the
    /// sensors, and a fix that disagrees with dead reckoning says nothing
    /// about which of them was wrong.
    pub fn reset_position_velocity(&mut self, p_var: Vector3<f64>, v_var: Vector3<f64>) {
        for i in 0..6 {
            for j in 0..N {
                self.cov[(P + i, j)] = 0.0;
                self.cov[(j, P + i)] = 0.0;
            }
        }
        for i in 0..3 {
            self.cov[(P + i, P + i)] = p_var[i];
            self.cov[(V + i, V + i)] = v_var[i];
        }
    }

    /// Forgets position (and its correlations) and sets it to `var`: a
    /// re-initialisation from a fix. Velocity uncertainty is raised to at
    /// least its initial value, since the old velocity may be what was wrong.
    pub fn reset_position(&mut self, var: Vector3<f64>) {
        for i in 0..3 {
            for j in 0..N {
                self.cov[(P + i, j)] = 0.0;
                self.cov[(j, P + i)] = 0.0;
            }
        }
        for i in 0..3 {
            self.cov[(P + i, P + i)] = var[i];
            let vv = self.noise.velocity_initial.powi(2);
            if self.cov[(V + i, V + i)] < vv {
                for j in 0..N {
                    self.cov[(V + i, j)] = 0.0;
                    self.cov[(j, V + i)] = 0.0;
                }
                self.cov[(V + i, V + i)] = vv;
            }
        }
    }

    /// True when every covariance entry is finite and the diagonal is
    /// non-negative: the guard against a poisoned filter.
    pub fn is_healthy(&self) -> bool {
        // A sum is finite only if every term is; eight partial sums let the
        // compiler vectorise the check.
        let cov = self.cov.as_slice();
        let mut acc = [0.0f64; 8];
        let mut chunks = cov.chunks_exact(8);
        for chunk in &mut chunks {
            for (a, x) in acc.iter_mut().zip(chunk) {
                *a += x;
            }
        }
        for (a, x) in acc.iter_mut().zip(chunks.remainder()) {
            *a += x;
        }
        (acc.iter().sum::<f64>() + self.bias.sum() + self.psi.sum() + self.tau).is_finite()
            && (0..N).all(|i| self.cov[(i, i)] >= 0.0)
    }
}

/// `[v x]` as columns: `v x e_E`, `v x e_N`, `v x e_U`.
#[inline]
fn cross_columns(v: &Vector3<f64>) -> Matrix3<f64> {
    // Columns (0, vU, -vN), (-vU, 0, vE), (vN, -vE, 0).
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// The per-step decay of the attitude error's Gauss-Markov covariance.
struct Decay {
    tilt: f64,
    heading: f64,
}

/// Replaces `m` by `m Phi^T`, `Phi = I + E` with E's blocks: column
/// `p_i` gains `d` times column `v_i`, column `v_i` gains the bias and
/// attitude-error columns weighted by row `i` of `g`, and the attitude
/// error columns decay.
#[inline]
fn apply_transition_from_right(m: &mut Cov, d: f64, g: &SMatrix<f64, 3, 6>, decay: &Decay) {
    let s = m.as_mut_slice();
    let col = |j: usize| j * N..(j + 1) * N;
    for i in 0..3 {
        let (head, tail) = s.split_at_mut(col(V + i).start);
        for (x, v) in head[col(P + i)].iter_mut().zip(&tail[..N]) {
            *x += d * v;
        }
    }
    for i in 0..3 {
        let mut acc = [0.0f64; N];
        for k in 0..6 {
            let w = g[(i, k)];
            for (a, x) in acc.iter_mut().zip(&s[col(B + k)]) {
                *a += w * x;
            }
        }
        for (x, a) in s[col(V + i)].iter_mut().zip(&acc) {
            *x += a;
        }
    }
    for x in &mut s[col(PSI).start..col(PSI + 1).end] {
        *x *= decay.tilt;
    }
    for x in &mut s[col(HEADING)] {
        *x *= decay.heading;
    }
}

/// `m -= a b^T` for two N x 3 matrices, column by column.
#[inline]
fn subtract_outer(m: &mut Cov, a: &SMatrix<f64, N, 3>, b: &SMatrix<f64, N, 3>) {
    let a = a.as_slice();
    for (j, col) in m.as_mut_slice().chunks_exact_mut(N).enumerate() {
        for kk in 0..3 {
            let coef = b[(j, kk)];
            for (x, ai) in col.iter_mut().zip(&a[kk * N..(kk + 1) * N]) {
                *x -= ai * coef;
            }
        }
    }
}

/// A variance that a fix reduces below this fraction of itself has the
/// update done in Joseph form.
const JOSEPH_BELOW: f64 = 1e-3;

/// Replaces each off-diagonal pair by its mean.
#[inline]
fn symmetrise(m: &mut Cov) {
    for j in 0..N {
        for i in 0..j {
            let x = 0.5 * (m[(i, j)] + m[(j, i)]);
            m[(i, j)] = x;
            m[(j, i)] = x;
        }
    }
}

/// Copies the upper triangle onto the lower.
#[inline]
fn mirror_upper(m: &mut Cov) {
    let s = m.as_mut_slice();
    for j in 0..N {
        for i in (j + 1)..N {
            s[j * N + i] = s[i * N + j];
        }
    }
}

/// `exp(-x)`: by its series for the tiny `x` of one AHRS step (exact to
/// rounding there), else by `exp`.
#[inline]
fn decay_factor(x: f64) -> f64 {
    if x < 1e-3 {
        1.0 - x * (1.0 - x * (0.5 - x / 6.0))
    } else {
        (-x).exp()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conventions::Euler;

    fn noise() -> NoiseModel {
        NoiseModel {
            accel_density: 1e-3,
            attitude_white: 2e-4,
            bias_initial: 0.05,
            bias_walk: 1e-4,
            tilt_sigma: 5e-4,
            tilt_time: 60.0,
            heading_sigma: 0.017,
            heading_time: 30.0,
            velocity_initial: 5.0,
        }
    }

    fn offset() -> TimeOffsetModel {
        TimeOffsetModel {
            initial: 0.0,
            sigma: 0.01,
            walk: 1e-6,
            bound: 0.05,
        }
    }

    fn random_spd(seed: u64) -> Cov {
        // A deterministic, well-conditioned SPD matrix.
        let mut x = seed;
        let mut a = Cov::zeros();
        for v in a.iter_mut() {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            *v = ((x >> 11) as f64 / (1u64 << 53) as f64) - 0.5;
        }
        a * a.transpose() + Cov::identity() * 0.1
    }

    #[test]
    fn the_attitude_correction_is_an_exact_rotation() {
        let mut f = ErrorStateFilter::new(
            noise(),
            TimeOffsetModel::frozen(0.0),
            Vector3::repeat(1e-10),
        );
        let psi = Vector3::new(0.01, -0.02, 6f64.to_radians());
        f.set_psi(psi);
        assert_eq!(f.psi(), psi);
        let v = Vector3::new(0.12, 0.25, 0.9);
        let c = f.correct_vector(&v);
        // Its length is kept (the first order I - [psi x] stretches a
        // 0.3 m lever arm by a millimetre at 6 deg) ...
        assert!(
            (c.norm() - v.norm()).abs() < 1e-15,
            "{}",
            c.norm() - v.norm()
        );
        // ... and it agrees with the first order to first order.
        assert!((c - (v - psi.cross(&v))).norm() < 0.02 * v.norm());
        let m = f.corrected(&Matrix3::identity());
        assert!((m.transpose() * m - Matrix3::identity()).amax() < 1e-15);
        assert!((m * v - c).amax() < 1e-15);
    }

    #[test]
    fn structured_propagation_matches_dense() {
        let mut f = ErrorStateFilter::new(noise(), offset(), Vector3::repeat(1e-9));
        f.cov = random_spd(7);
        f.set_psi(Vector3::new(1e-4, -2e-4, 3e-3));
        let c_g_n = Euler::from_deg(-40.0, 0.2, 1.5).c_g_b();
        let c_b_g = Euler::from_deg(123.0, 2.0, -3.0).c_b_g();
        let c_b_n = c_g_n * c_b_g;
        let f_g = Vector3::new(0.3, -0.7, 9.81);
        let (d, h) = (0.004, 0.005);
        // Dense reference.
        let mut phi = Cov::identity();
        phi.fixed_view_mut::<3, 3>(P, V)
            .copy_from(&(Matrix3::identity() * d));
        let g = f.transition_block(d, &c_b_n, &c_g_n, &f_g);
        phi.fixed_view_mut::<3, 6>(V, B).copy_from(&g);
        // The attitude-error columns are c_g_n [f x] d: check one by hand.
        let east = c_g_n * Vector3::new(0.0, f_g.z, -f_g.y) * d;
        assert!((g.column(3) - east).amax() < 1e-15);
        let up = c_g_n * Vector3::new(f_g.y, -f_g.x, 0.0) * d;
        assert!((g.column(5) - up).amax() < 1e-15);
        let decay_t = (-d / 60.0f64).exp();
        let decay_h = (-d / 30.0f64).exp();
        assert!((decay_factor(d / 60.0) - decay_t).abs() < 1e-16);
        phi[(PSI, PSI)] = decay_t;
        phi[(PSI + 1, PSI + 1)] = decay_t;
        phi[(HEADING, HEADING)] = decay_h;
        let mut dense = phi * f.cov * phi.transpose();
        let n = noise();
        for i in 0..3 {
            dense[(V + i, V + i)] += n.accel_density.powi(2) * d
                + if i < 2 {
                    (9.81 * n.attitude_white).powi(2) * h * d
                } else {
                    0.0
                };
            dense[(B + i, B + i)] += n.bias_walk.powi(2) * d;
        }
        for i in 0..2 {
            dense[(PSI + i, PSI + i)] += n.tilt_sigma.powi(2) * (1.0 - decay_t * decay_t);
        }
        dense[(HEADING, HEADING)] += n.heading_sigma.powi(2) * (1.0 - decay_h * decay_h);
        dense[(TAU, TAU)] += 1e-12 * d;
        let psi_before = f.psi;
        let step = f.propagate(d, &c_b_n, &c_g_n, &f_g, h);
        assert!((f.cov - dense).amax() < 1e-12, "{}", (f.cov - dense).amax());
        // What it returns for the smoother is the same Phi.
        assert!((step.matrix() - phi).amax() < 1e-15);
        // The estimate is held; only its covariance follows the model.
        assert_eq!(f.psi, psi_before);
    }

    #[test]
    fn structured_update_matches_textbook_form() {
        // With the offset uncorrelated and outside H, the optimal gain has
        // a zero offset row: the plain textbook update.
        let mut f = ErrorStateFilter::new(noise(), offset(), Vector3::repeat(1e-9));
        f.cov = random_spd(11);
        f.set_time_offset(0.0, 0.004);
        let c_g_n = Euler::from_deg(-40.0, 0.2, 1.5).c_g_b();
        let model = FixModel {
            lever_cols: ErrorStateFilter::lever_columns(&c_g_n, &Vector3::new(0.2, -0.1, 0.8)),
            h_v: -0.008,
            h_tau: Vector3::zeros(),
            hold_heading: false,
        };
        let h = model.matrix();
        let r = Vector3::repeat(0.3);
        let p0 = f.cov;
        let s = h * p0 * h.transpose() + Matrix3::from_diagonal(&r);
        let k = p0 * h.transpose() * s.try_inverse().unwrap();
        let textbook = (Cov::identity() - k * h) * p0;
        let y = Vector3::new(0.1, -0.2, 0.05);
        let w = f.innovation(y, &r, &model).unwrap();
        assert!(
            (w.innovation.d2 - (y.transpose() * s.try_inverse().unwrap() * y)[(0, 0)]).abs() < 1e-9
        );
        let dx = f.update(&w);
        assert!((f.cov - textbook).amax() < 1e-9);
        assert!((dx - k * y).amax() < 1e-12);
        assert!((f.psi - dx.fixed_rows::<3>(PSI)).amax() < 1e-15);
    }

    #[test]
    fn the_reflector_covariance_is_h_p_h_transposed() {
        let mut f = ErrorStateFilter::new(noise(), offset(), Vector3::repeat(1e-9));
        f.cov = random_spd(5);
        let c_g_n = Euler::from_deg(10.0, 0.5, -1.0).c_g_b();
        let l = ErrorStateFilter::lever_columns(&c_g_n, &Vector3::new(0.3, 0.1, 0.9));
        let h = FixModel::position_only(l).matrix();
        let dense = h * f.cov * h.transpose();
        assert!((f.reflector_cov(&l) - dense).amax() < 1e-12);
        assert!((f.reflector_var(&l) - dense.diagonal()).amax() < 1e-12);
    }

    #[test]
    fn the_offset_is_a_consider_state_with_an_honest_covariance() {
        let mut f = ErrorStateFilter::new(noise(), offset(), Vector3::repeat(1e-9));
        f.cov = random_spd(13);
        f.tau = 0.003;
        let c_g_n = Euler::from_deg(-40.0, 0.2, 1.5).c_g_b();
        let model = FixModel {
            lever_cols: ErrorStateFilter::lever_columns(&c_g_n, &Vector3::new(0.2, -0.1, 0.8)),
            h_v: -0.003,
            h_tau: Vector3::new(-1.2, 0.4, 0.01),
            hold_heading: false,
        };
        let h = model.matrix();
        let r = Vector3::repeat(0.3);
        let p0 = f.cov;
        let s = h * p0 * h.transpose() + Matrix3::from_diagonal(&r);
        let mut k = p0 * h.transpose() * s.try_inverse().unwrap();
        k.row_mut(TAU).fill(0.0);
        let i_kh = Cov::identity() - k * h;
        let joseph = i_kh * p0 * i_kh.transpose() + k * Matrix3::from_diagonal(&r) * k.transpose();
        let y = Vector3::new(0.1, -0.2, 0.05);
        let w = f.innovation(y, &r, &model).unwrap();
        f.update(&w);
        assert_eq!(f.tau, 0.003);
        assert!(
            (f.cov - joseph).amax() < 1e-9,
            "{}",
            (f.cov - joseph).amax()
        );
    }

    #[test]
    fn a_frozen_time_offset_never_moves() {
        let mut f = ErrorStateFilter::new(
            noise(),
            TimeOffsetModel::frozen(0.004),
            Vector3::repeat(1e-9),
        );
        let model = FixModel {
            lever_cols: Matrix3::zeros(),
            h_v: -0.004,
            h_tau: Vector3::new(-1.5, 0.2, 0.0),
            hold_heading: false,
        };
        let r = Vector3::repeat(1e-8);
        let y = Vector3::new(0.01, -0.003, 0.0);
        let w = f.innovation(y, &r, &model).unwrap();
        f.update(&w);
        f.propagate(
            0.005,
            &Matrix3::identity(),
            &Matrix3::identity(),
            &Vector3::new(0.0, 0.0, 9.8),
            0.005,
        );
        assert_eq!(f.tau, 0.004);
        assert_eq!(f.cov[(TAU, TAU)], 0.0);
    }

    #[test]
    fn reset_position_decouples_and_sets_variance() {
        let mut f = ErrorStateFilter::new(noise(), offset(), Vector3::repeat(1e-9));
        f.cov = random_spd(3);
        f.reset_position(Vector3::repeat(4e-10));
        for i in 0..3 {
            assert_eq!(f.cov[(i, i)], 4e-10);
            for j in 0..N {
                if j != i {
                    assert_eq!(f.cov[(i, j)], 0.0);
                }
            }
        }
        assert!(f.is_healthy());
    }

    #[test]
    fn reset_position_velocity_keeps_the_sensor_errors() {
        let mut f = ErrorStateFilter::new(noise(), offset(), Vector3::repeat(1e-9));
        f.cov = random_spd(9);
        f.bias = Vector3::new(1e-3, 2e-3, -1e-3);
        f.set_psi(Vector3::new(1e-4, 2e-4, 0.02));
        f.tau = 0.008;
        let before = f.clone();
        f.reset_position_velocity(Vector3::repeat(1e-9), Vector3::repeat(4e-6));
        assert_eq!(
            (f.bias, f.psi, f.tau),
            (before.bias, before.psi, before.tau)
        );
        for i in B..N {
            for j in B..N {
                assert_eq!(f.cov[(i, j)], before.cov[(i, j)]);
            }
            for j in 0..6 {
                assert_eq!(f.cov[(i, j)], 0.0);
            }
        }
        assert_eq!(f.cov[(V, V)], 4e-6);
        assert!(f.is_healthy());
    }
}
