//! The error-state Kalman filter behind dead reckoning.
//!
//! Error state (11): position of the accelerometer centre in n (3), velocity
//! in n (3), accelerometer bias in b (3), and the AHRS tilt error about the
//! geographic east and north axes (2). The tilt error is what a real AHRS
//! gets wrong slowly (a fraction of a degree, wandering over minutes); it
//! leaks gravity into the horizontal acceleration (0.03 deg is 0.5 mg) in
//! the g frame, while a bias stays fixed in b. Both are observable while the
//! tracker sees the vehicle, and both are removed from the acceleration that
//! dead reckoning integrates.
//!
//! Dynamics (first order over a step `d`):
//!
//! ```text
//! dp' = dv
//! dv' = -C_b^n db + C_g^n [f^g x]_(E,N) dpsi + w_a
//! db' = w_b                         (random walk)
//! dpsi' = -dpsi / tau + w_psi       (first-order Gauss-Markov)
//! ```
//!
//! Measurement: the tracker sees the reflector, `z = p + C_g^n C_b^g l`, so
//! `H = [I, 0, 0, C_g^n [l^g x]_(E,N)]`.
//!
//! The covariance is propagated with the sparsity of the transition matrix
//! spelled out, which is what keeps one AHRS step within a few hundred
//! nanoseconds; `tests::structured_propagation_matches_dense` checks it
//! against the plain `F P F^T + Q`.

use nalgebra::{Matrix3, SMatrix, SVector, Vector2, Vector3};

pub const N: usize = 11;
pub type Cov = SMatrix<f64, N, N>;
pub type ErrorVector = SVector<f64, N>;

/// Index of each block in the error state.
pub const P: usize = 0;
pub const V: usize = 3;
pub const B: usize = 6;
pub const PSI: usize = 9;

/// Noise model of the sensors, all in SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NoiseModel {
    /// Accelerometer white noise density, m/s^2/sqrt(Hz).
    pub accel_density: f64,
    /// White noise of the AHRS tilt angles, per sample, rad.
    pub attitude_white: f64,
    /// Initial accelerometer bias uncertainty, 1 sigma per axis, m/s^2.
    pub bias_initial: f64,
    /// Bias random walk, m/s^2/sqrt(s).
    pub bias_walk: f64,
    /// Tilt error: stationary 1 sigma, rad, and correlation time, s.
    pub tilt_sigma: f64,
    pub tilt_time: f64,
    /// Velocity uncertainty at initialisation, 1 sigma per axis, m/s.
    pub velocity_initial: f64,
}

/// What the filter reports about one measurement update.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Innovation {
    /// z - h(x), m.
    pub residual: Vector3<f64>,
    /// Squared Mahalanobis distance of the residual.
    pub d2: f64,
}

/// Filter state: the estimated error-model quantities and the covariance.
#[derive(Debug, Clone, PartialEq)]
pub struct ErrorStateFilter {
    pub cov: Cov,
    /// Estimated accelerometer bias in b, m/s^2.
    pub bias: Vector3<f64>,
    /// Estimated AHRS tilt error (east, north), rad.
    pub tilt: Vector2<f64>,
    pub noise: NoiseModel,
}

impl ErrorStateFilter {
    /// A filter at a first fix: position known to the tracker's noise,
    /// velocity, bias and tilt known only to their priors.
    pub fn new(noise: NoiseModel, position_var: Vector3<f64>) -> Self {
        let mut cov = Cov::zeros();
        for i in 0..3 {
            cov[(P + i, P + i)] = position_var[i];
            cov[(V + i, V + i)] = noise.velocity_initial.powi(2);
            cov[(B + i, B + i)] = noise.bias_initial.powi(2);
        }
        for i in 0..2 {
            cov[(PSI + i, PSI + i)] = noise.tilt_sigma.powi(2);
        }
        Self {
            cov,
            bias: Vector3::zeros(),
            tilt: Vector2::zeros(),
            noise,
        }
    }

    /// The attitude `C_b^g` corrected for the estimated tilt error:
    /// `(I - [psi x]) C_meas`.
    #[inline]
    pub fn corrected(&self, c_b_g_measured: &Matrix3<f64>) -> Matrix3<f64> {
        let (e, n) = (self.tilt.x, self.tilt.y);
        // I - [psi x] with psi = (e, n, 0).
        let m = Matrix3::new(1.0, 0.0, -n, 0.0, 1.0, e, n, -e, 1.0);
        m * c_b_g_measured
    }

    /// A vector in g corrected for the estimated tilt: `(I - [psi x]) v`.
    #[inline]
    pub fn correct_vector(&self, v: &Vector3<f64>) -> Vector3<f64> {
        let psi = Vector3::new(self.tilt.x, self.tilt.y, 0.0);
        v - psi.cross(v)
    }

    /// Propagates the covariance over `d` seconds. `c_b_n` is the corrected
    /// attitude in n, `f_g` the specific force in g, `sample_interval` the
    /// AHRS interval the step belongs to (the tilt white noise is per sample).
    #[inline]
    pub fn propagate(
        &mut self,
        d: f64,
        c_b_n: &Matrix3<f64>,
        c_g_n: &Matrix3<f64>,
        f_g: &Vector3<f64>,
        sample_interval: f64,
    ) {
        if d <= 0.0 {
            return;
        }
        let decay = decay_factor(d / self.noise.tilt_time);
        let g = self.transition_block(d, c_b_n, c_g_n, f_g);
        // P <- Phi P Phi^T. For a symmetric P, Phi P = (P Phi^T)^T, so both
        // halves are the same pass, A Phi^T, which only combines whole
        // columns of nalgebra's column-major storage (contiguous,
        // vectorisable), with a transpose between them.
        apply_transition_from_right(&mut self.cov, d, &g, decay);
        self.cov.transpose_mut();
        apply_transition_from_right(&mut self.cov, d, &g, decay);
        let next = &mut self.cov;
        // Process noise.
        let nm = &self.noise;
        let qv = nm.accel_density.powi(2) * d;
        let qv_tilt = (f_g.z * nm.attitude_white).powi(2) * sample_interval * d;
        for i in 0..3 {
            let q_att = if i < 2 { qv_tilt } else { 0.0 };
            next[(V + i, V + i)] += qv + q_att;
            next[(B + i, B + i)] += nm.bias_walk.powi(2) * d;
        }
        let qpsi = nm.tilt_sigma.powi(2) * (1.0 - decay * decay);
        next[(PSI, PSI)] += qpsi;
        next[(PSI + 1, PSI + 1)] += qpsi;
        self.tilt *= decay;
    }

    /// The 3x5 block of `Phi - I` that maps bias and tilt errors into the
    /// velocity error over `d`.
    #[inline]
    pub fn transition_block(
        &self,
        d: f64,
        c_b_n: &Matrix3<f64>,
        c_g_n: &Matrix3<f64>,
        f_g: &Vector3<f64>,
    ) -> SMatrix<f64, 3, 5> {
        let mut g = SMatrix::<f64, 3, 5>::zeros();
        g.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-c_b_n * d));
        // [f x] columns east and north: (0, fU, -fN) and (-fU, 0, fE).
        let fe = Vector3::new(0.0, f_g.z, -f_g.y);
        let fn_ = Vector3::new(-f_g.z, 0.0, f_g.x);
        g.set_column(3, &(c_g_n * fe * d));
        g.set_column(4, &(c_g_n * fn_ * d));
        g
    }

    /// The tilt columns of the measurement matrix for a lever arm `l_g`
    /// (the lever arm in g): `C_g^n [l^g x]_(E,N)`.
    #[inline]
    pub fn lever_tilt_columns(c_g_n: &Matrix3<f64>, l_g: &Vector3<f64>) -> SMatrix<f64, 3, 2> {
        let le = Vector3::new(0.0, l_g.z, -l_g.y);
        let ln = Vector3::new(-l_g.z, 0.0, l_g.x);
        SMatrix::<f64, 3, 2>::from_columns(&[c_g_n * le, c_g_n * ln])
    }

    /// Covariance of the reflector position `p + C_b^n l` in n: `H P H^T`.
    #[inline]
    pub fn reflector_cov(&self, l_cols: &SMatrix<f64, 3, 2>) -> Matrix3<f64> {
        // H P H^T with H = [I, 0, 0, L]: P_pp + L P_psi,p + (..)^T + L P_psi,psi L^T.
        let p_pp = self.cov.fixed_view::<3, 3>(P, P);
        let p_psip = self.cov.fixed_view::<2, 3>(PSI, P);
        let p_psipsi = self.cov.fixed_view::<2, 2>(PSI, PSI);
        let cross = l_cols * p_psip;
        p_pp + cross + cross.transpose() + l_cols * p_psipsi * l_cols.transpose()
    }

    /// Innovation of a position fix `residual = z - h(x)` with noise `r`
    /// (variances per axis), without changing the state.
    #[inline]
    pub fn innovation(
        &self,
        residual: Vector3<f64>,
        r: &Vector3<f64>,
        l_cols: &SMatrix<f64, 3, 2>,
    ) -> Option<(Innovation, Matrix3<f64>)> {
        let s = self.reflector_cov(l_cols) + Matrix3::from_diagonal(r);
        let s_inv = s.try_inverse()?;
        let d2 = (residual.transpose() * s_inv * residual)[(0, 0)];
        if !d2.is_finite() {
            return None;
        }
        Some((Innovation { residual, d2 }, s_inv))
    }

    /// Kalman update with a position fix; returns the error-state
    /// correction for the caller to apply to the navigation state (position
    /// and velocity); bias and tilt are applied here.
    pub fn update(
        &mut self,
        residual: Vector3<f64>,
        s_inv: &Matrix3<f64>,
        r: &Vector3<f64>,
        l_cols: &SMatrix<f64, 3, 2>,
    ) -> ErrorVector {
        // P H^T = P[:, p] + P[:, psi] L^T: whole columns, contiguous in
        // nalgebra's column-major storage.
        let pht: SMatrix<f64, N, 3> = self.cov.fixed_columns::<3>(P).into_owned()
            + self.cov.fixed_columns::<2>(PSI).into_owned() * l_cols.transpose();
        let k: SMatrix<f64, N, 3> = pht * s_inv;
        // Joseph form, with H's sparsity: A = P - K (P H^T)^T, then
        // P+ = A - (A H^T - K R) K^T (zero in exact arithmetic; it keeps
        // P+ positive where the plain form could round it astray).
        subtract_outer(&mut self.cov, &k, &pht);
        let aht: SMatrix<f64, N, 3> = self.cov.fixed_columns::<3>(P).into_owned()
            + self.cov.fixed_columns::<2>(PSI).into_owned() * l_cols.transpose();
        let correction = aht - k * Matrix3::from_diagonal(r);
        subtract_outer(&mut self.cov, &correction, &k);
        // Keep it exactly symmetric.
        for j in 0..N {
            for i in 0..j {
                let m = 0.5 * (self.cov[(i, j)] + self.cov[(j, i)]);
                self.cov[(i, j)] = m;
                self.cov[(j, i)] = m;
            }
        }
        let dx = k * residual;
        self.bias += dx.fixed_rows::<3>(B);
        self.tilt += dx.fixed_rows::<2>(PSI);
        dx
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
        (acc.iter().sum::<f64>() + self.bias.sum() + self.tilt.sum()).is_finite()
            && (0..N).all(|i| self.cov[(i, i)] >= 0.0)
    }
}

/// Replaces `m` by `m Phi^T`, `Phi = I + E` with E's blocks: column
/// `p_i` gains `d` times column `v_i`, column `v_i` gains the bias and tilt
/// columns weighted by row `i` of `g`, and the tilt columns decay.
#[inline]
fn apply_transition_from_right(m: &mut Cov, d: f64, g: &SMatrix<f64, 3, 5>, decay: f64) {
    let s = m.as_mut_slice();
    let col = |j: usize| j * N..(j + 1) * N;
    for i in 0..3 {
        let (head, tail) = s.split_at_mut(col(V + i).start);
        for (x, v) in head[col(P + i)].iter_mut().zip(&tail[..N]) {
            *x += d * v;
        }
    }
    let src = [B, B + 1, B + 2, PSI, PSI + 1];
    for i in 0..3 {
        let mut acc = [0.0f64; N];
        for (k, &j) in src.iter().enumerate() {
            let w = g[(i, k)];
            for (a, x) in acc.iter_mut().zip(&s[col(j)]) {
                *a += w * x;
            }
        }
        for (x, a) in s[col(V + i)].iter_mut().zip(&acc) {
            *x += a;
        }
    }
    for x in &mut s[col(PSI).start..col(PSI + 1).end] {
        *x *= decay;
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
    use crate::core::conventions::Euler;

    fn noise() -> NoiseModel {
        NoiseModel {
            accel_density: 1e-3,
            attitude_white: 2e-4,
            bias_initial: 0.05,
            bias_walk: 1e-4,
            tilt_sigma: 5e-4,
            tilt_time: 60.0,
            velocity_initial: 5.0,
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
    fn structured_propagation_matches_dense() {
        let mut f = ErrorStateFilter::new(noise(), Vector3::repeat(1e-9));
        f.cov = random_spd(7);
        f.tilt = Vector2::new(1e-4, -2e-4);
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
        phi.fixed_view_mut::<3, 5>(V, B).copy_from(&g);
        let decay = (-d / 60.0f64).exp();
        assert!((decay_factor(d / 60.0) - decay).abs() < 1e-16);
        phi[(PSI, PSI)] = decay;
        phi[(PSI + 1, PSI + 1)] = decay;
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
            dense[(PSI + i, PSI + i)] += n.tilt_sigma.powi(2) * (1.0 - decay * decay);
        }
        f.propagate(d, &c_b_n, &c_g_n, &f_g, h);
        assert!((f.cov - dense).amax() < 1e-12, "{}", (f.cov - dense).amax());
    }

    #[test]
    fn structured_update_matches_textbook_form() {
        let mut f = ErrorStateFilter::new(noise(), Vector3::repeat(1e-9));
        f.cov = random_spd(11);
        let c_g_n = Euler::from_deg(-40.0, 0.2, 1.5).c_g_b();
        let l_cols = ErrorStateFilter::lever_tilt_columns(&c_g_n, &Vector3::new(0.2, -0.1, 0.8));
        let mut h = SMatrix::<f64, 3, N>::zeros();
        h.fixed_view_mut::<3, 3>(0, P)
            .copy_from(&Matrix3::identity());
        h.fixed_view_mut::<3, 2>(0, PSI).copy_from(&l_cols);
        let r = Vector3::repeat(0.3);
        let p0 = f.cov;
        let s = h * p0 * h.transpose() + Matrix3::from_diagonal(&r);
        let k = p0 * h.transpose() * s.try_inverse().unwrap();
        let textbook = (Cov::identity() - k * h) * p0;
        let y = Vector3::new(0.1, -0.2, 0.05);
        let (inn, s_inv) = f.innovation(y, &r, &l_cols).unwrap();
        assert!((inn.d2 - (y.transpose() * s.try_inverse().unwrap() * y)[(0, 0)]).abs() < 1e-9);
        let dx = f.update(y, &s_inv, &r, &l_cols);
        assert!((f.cov - textbook).amax() < 1e-9);
        assert!((dx - k * y).amax() < 1e-12);
    }

    #[test]
    fn reset_position_decouples_and_sets_variance() {
        let mut f = ErrorStateFilter::new(noise(), Vector3::repeat(1e-9));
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
}
