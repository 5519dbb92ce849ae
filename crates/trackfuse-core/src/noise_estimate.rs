//! How noisy the accelerometer really is, measured while the beam is
//! visible by dead-reckoning through virtual occlusions.
//!
//! A datasheet states the accelerometer's noise on a quiet bench; on a
//! vehicle, vibration, a rough floor and a motor's torque ripple add to it,
//! and a user configures the datasheet value because nothing better is
//! known. The filter then claims a dead-reckoning sigma that the drift
//! exceeds. Rather than trust the configured density, the engine checks it
//! against the thing the sigma claims: how far dead reckoning drifts.
//!
//! While fixes arrive, a few *probes* dead-reckon from the filter's
//! solution at a fix for [`HORIZON_S`] without any later fix, exactly as an
//! occlusion would (the bias and attitude-error estimates frozen at the
//! start), and the fix at the end measures how far each one drifted. Each
//! probe is not a second navigation solution: it is kept as its deviation
//! from the filter's (the updates the filter applied since the start, and
//! the difference the frozen estimates make to the integrated force), a
//! few vector operations per sample. At the start the probe also takes
//! what the filter's covariance claims for that drift, except the white
//! accelerometer noise: the position, velocity and acceleration-error
//! uncertainty projected over the horizon (`A`). The white noise adds
//! `k^2 D^2 T^3 / 3` per axis (`D` the configured density, `k` its
//! factor). Over many probes,
//!
//! ```text
//! E|e|^2 = tr A + k^2 tr B,   B = D^2 T^3 / 3 I
//! ```
//!
//! so `k^2 = (mean |e|^2 - mean tr A) / mean tr B`, never below 1: the
//! filter uses `k D`. Means are exponential over [`MEMORY`] probes, taken
//! only while the vehicle moves (the vibration that matters for an
//! occlusion while driving is the one while driving; standing still the
//! estimate is held).
//!
//! Only the horizontal axes of n count: the vertical is not dead-reckoned
//! far (an AGV stays on its floor) and is what the tracker sees best.

use nalgebra::{Matrix2, Matrix3, SMatrix, Vector2, Vector3};

use super::time::Timestamp;

/// Length of a virtual occlusion, s.
pub const HORIZON_S: f64 = 1.0;
/// Probes running at once, started [`HORIZON_S`] / `PROBES` apart.
pub const PROBES: usize = 4;
/// A probe whose horizon passes without an accepted fix within this
/// factor of it is dropped (the beam was occluded).
pub const HORIZON_SLACK: f64 = 1.5;
/// Number of probes the means remember (exponentially).
pub const MEMORY: f64 = 60.0;
/// Speed below which the vehicle counts as standing, m/s.
pub const MOVING_SPEED_MPS: f64 = 0.1;
/// The factor on the density never exceeds this.
pub const MAX_FACTOR: f64 = 1000.0;

/// What a probe holds of the filter at its start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbeStart {
    pub t: Timestamp,
    pub bias: Vector3<f64>,
    pub psi: Vector3<f64>,
    /// Covariance of (reflector position, velocity, acceleration error) in
    /// n, 9 x 9, from the filter's at the start.
    pub sigma: SMatrix<f64, 9, 9>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Probe {
    start: ProbeStart,
    /// Probe minus filter: position and velocity in n.
    dp: Vector3<f64>,
    dv: Vector3<f64>,
    /// Probe minus filter: the acceleration its frozen estimates make, n.
    da: Vector3<f64>,
}

/// One finished probe, for tests and diagnostics.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProbeResult {
    pub horizon_s: f64,
    /// Horizontal error at the horizon, m.
    pub error: Vector2<f64>,
    /// Claimed horizontal covariance without the white accelerometer
    /// noise, and the white noise's per unit `k^2`.
    pub claimed_other: Matrix2<f64>,
    pub claimed_white_unit: f64,
}

/// The estimator's state: plain data, no allocation.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseEstimator {
    configured: f64,
    probes: [Option<Probe>; PROBES],
    last_start: Option<Timestamp>,
    mean_err2: f64,
    mean_other: f64,
    mean_white: f64,
    weight: f64,
    finished: u64,
    factor: f64,
}

impl NoiseEstimator {
    /// `configured`: the configured white noise density, m/s^2/sqrt(Hz).
    pub fn new(configured: f64) -> Self {
        Self {
            configured,
            probes: [None; PROBES],
            last_start: None,
            mean_err2: 0.0,
            mean_other: 0.0,
            mean_white: 0.0,
            weight: 0.0,
            finished: 0,
            factor: 1.0,
        }
    }

    /// The density the filter should use, m/s^2/sqrt(Hz): at least the
    /// configured one.
    pub fn density(&self) -> f64 {
        self.configured * self.factor
    }

    /// The factor on the configured density.
    pub fn factor(&self) -> f64 {
        self.factor
    }

    /// Probes finished so far.
    pub fn finished(&self) -> u64 {
        self.finished
    }

    /// Whether a probe should start at a fix at `t` (then call
    /// [`Self::start`]): the vehicle moves, a slot is free and the last
    /// start was a stagger ago.
    pub fn wants_start(&self, t: Timestamp, speed: f64) -> bool {
        speed >= MOVING_SPEED_MPS
            && self.probes.iter().any(Option::is_none)
            && self
                .last_start
                .is_none_or(|s| t.secs_since(s) >= HORIZON_S / PROBES as f64)
    }

    pub fn start(&mut self, start: ProbeStart) {
        if let Some(slot) = self.probes.iter_mut().find(|p| p.is_none()) {
            *slot = Some(Probe {
                start,
                dp: Vector3::zeros(),
                dv: Vector3::zeros(),
                da: Vector3::zeros(),
            });
            self.last_start = Some(start.t);
        }
    }

    /// Every probe is void (the solution was reset or restarted).
    pub fn drop_probes(&mut self) {
        self.probes = [None; PROBES];
    }

    /// Advances the probes over `d` s.
    #[inline]
    pub fn advance(&mut self, d: f64) {
        for p in self.probes.iter_mut().flatten() {
            p.dp += p.dv * d + p.da * (0.5 * d * d);
            p.dv += p.da * d;
        }
    }

    /// The filter's estimates are now `bias` and `psi` (after a fix),
    /// at an attitude `c_b_g` and specific force `f_b` (measured), with the
    /// alignment `c_g_n`: each probe's acceleration differs from the
    /// filter's by what its frozen estimates change, until the next fix
    /// (the attitude turns little in a fix interval).
    pub fn refresh(
        &mut self,
        c_g_n: &Matrix3<f64>,
        c_b_g: &Matrix3<f64>,
        f_b: &Vector3<f64>,
        bias: &Vector3<f64>,
        psi: &Vector3<f64>,
    ) {
        let f_g = c_b_g * f_b;
        for p in self.probes.iter_mut().flatten() {
            // f(b, psi) = (I - [psi x]) C (f_b - b); to first order
            // f(b0, psi0) - f(b, psi) = C (b - b0) + (psi - psi0) x f^g.
            p.da = c_g_n * (c_b_g * (bias - p.start.bias) + (psi - p.start.psi).cross(&f_g));
        }
    }

    /// The filter applied a correction `dp`, `dv` (n) at a fix: the probes
    /// did not.
    #[inline]
    pub fn on_correction(&mut self, dp: &Vector3<f64>, dv: &Vector3<f64>) {
        for p in self.probes.iter_mut().flatten() {
            p.dp -= dp;
            p.dv -= dv;
        }
    }

    /// An accepted fix at `t` with the filter's innovation `residual`
    /// (before its update) and the fix's variance `claimed_fix` (its noise
    /// and the time offset's share, per axis of n): the probes whose
    /// horizon has passed finish here. `moving`: whether the means may
    /// learn from them. Returns how many finished.
    pub fn on_fix(
        &mut self,
        t: Timestamp,
        residual: &Vector3<f64>,
        claimed_fix: &Vector3<f64>,
        moving: bool,
    ) -> usize {
        let mut n = 0;
        for i in 0..PROBES {
            let Some(probe) = self.probes[i] else {
                continue;
            };
            let elapsed = t.secs_since(probe.start.t);
            if elapsed < HORIZON_S {
                continue;
            }
            self.probes[i] = None;
            if elapsed > HORIZON_S * HORIZON_SLACK {
                continue;
            }
            let result = Self::result(&probe, elapsed, residual, claimed_fix, self.configured);
            if moving {
                self.learn(&result);
            }
            n += 1;
        }
        n
    }

    fn result(
        p: &Probe,
        elapsed: f64,
        residual: &Vector3<f64>,
        claimed_fix: &Vector3<f64>,
        configured: f64,
    ) -> ProbeResult {
        // The probe predicted the filter's prediction plus its deviation.
        let e = residual - p.dp;
        let t = elapsed;
        // L = [I, T I, T^2/2 I] over (position, velocity, acceleration).
        let mut l = SMatrix::<f64, 3, 9>::zeros();
        for i in 0..3 {
            l[(i, i)] = 1.0;
            l[(i, 3 + i)] = t;
            l[(i, 6 + i)] = 0.5 * t * t;
        }
        let a = l * p.start.sigma * l.transpose() + Matrix3::from_diagonal(claimed_fix);
        ProbeResult {
            horizon_s: t,
            error: e.xy(),
            claimed_other: a.fixed_view::<2, 2>(0, 0).into_owned(),
            claimed_white_unit: configured * configured * t * t * t / 3.0,
        }
    }

    fn learn(&mut self, r: &ProbeResult) {
        let err2 = r.error.norm_squared();
        let other = r.claimed_other.trace();
        let white = 2.0 * r.claimed_white_unit;
        if !(err2.is_finite() && other.is_finite() && white > 0.0) {
            return;
        }
        // One wild probe (a fix the gate let through at the edge) must
        // not move the estimate far: each counts for at most a hundred
        // times what the filter claims.
        let claimed = other + white * self.factor * self.factor;
        let err2 = err2.min(100.0 * claimed);
        self.weight = (self.weight + 1.0).min(MEMORY);
        let w = 1.0 / self.weight;
        self.mean_err2 += (err2 - self.mean_err2) * w;
        self.mean_other += (other - self.mean_other) * w;
        self.mean_white += (white - self.mean_white) * w;
        self.finished += 1;
        let k2 = (self.mean_err2 - self.mean_other) / self.mean_white;
        self.factor = k2.max(1.0).sqrt().min(MAX_FACTOR);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn start(t_ns: i64, sigma_v: f64) -> ProbeStart {
        let mut sigma = SMatrix::<f64, 9, 9>::zeros();
        for i in 0..3 {
            sigma[(i, i)] = 1e-10;
            sigma[(3 + i, 3 + i)] = sigma_v * sigma_v;
        }
        ProbeStart {
            t: Timestamp(t_ns),
            bias: Vector3::zeros(),
            psi: Vector3::zeros(),
            sigma,
        }
    }

    /// Probes over a simulated white-noise drift: the factor comes out as
    /// the ratio of the true density to the configured one, and never
    /// below 1.
    fn run(configured: f64, actual: f64, seed: u64) -> NoiseEstimator {
        let mut rng = crate::rng::Rng::stream(seed, 1);
        let mut est = NoiseEstimator::new(configured);
        let h: f64 = 0.005;
        let (mut p, mut v) = (Vector3::<f64>::zeros(), Vector3::<f64>::zeros());
        let c = Matrix3::identity();
        let f = Vector3::new(0.0, 0.0, 9.8);
        for k in 0..(200 * 600i64) {
            let t = Timestamp(k * 5_000_000);
            // The truth's deviation from a perfect solution: the white
            // noise the filter integrates.
            let a = Vector3::new(rng.normal(), rng.normal(), rng.normal()) * (actual / h.sqrt());
            p += v * h + a * (0.5 * h * h);
            v += a * h;
            est.refresh(&c, &c, &f, &Vector3::zeros(), &Vector3::zeros());
            est.advance(h);
            if k % 2 == 0 {
                // A perfect fix: the filter's innovation is its drift from
                // the truth, and it corrects all of it.
                let residual = -p;
                est.on_fix(t, &residual, &Vector3::repeat(1e-10), true);
                est.on_correction(&residual, &-v);
                p = Vector3::zeros();
                v = Vector3::zeros();
                if est.wants_start(t, 1.0) {
                    est.start(start(t.0, 0.0));
                }
            }
        }
        est
    }

    #[test]
    fn the_factor_is_the_true_density_over_the_configured_one() {
        for (configured, actual) in [(1e-3, 2e-2), (1e-3, 5e-3)] {
            let est = run(configured, actual, 3);
            let want = actual / configured;
            assert!(est.finished() > 1000, "{}", est.finished());
            assert!(
                (est.factor() / want - 1.0).abs() < 0.25,
                "factor {} want {want}",
                est.factor()
            );
        }
    }

    #[test]
    fn never_below_the_configured_density() {
        let est = run(1e-3, 2e-4, 4);
        assert_eq!(est.factor(), 1.0);
        assert_eq!(est.density(), 1e-3);
    }

    #[test]
    fn a_probe_without_a_fix_near_its_horizon_is_dropped() {
        let mut est = NoiseEstimator::new(1e-3);
        est.start(start(0, 0.0));
        assert!(!est.wants_start(Timestamp(1), 1.0));
        // The next fix comes 2 s later (an occlusion): nothing is learned.
        let n = est.on_fix(
            Timestamp(2_000_000_000),
            &Vector3::repeat(0.5),
            &Vector3::zeros(),
            true,
        );
        assert_eq!(n, 0);
        assert_eq!(est.factor(), 1.0);
        assert!(est.probes.iter().all(Option::is_none));
    }

    #[test]
    fn standing_still_nothing_starts_or_is_learned() {
        let mut est = NoiseEstimator::new(1e-3);
        assert!(!est.wants_start(Timestamp(0), 0.01));
        est.start(start(0, 0.0));
        est.on_fix(
            Timestamp(1_000_000_000),
            &Vector3::repeat(1.0),
            &Vector3::zeros(),
            false,
        );
        assert_eq!(est.finished(), 0);
        assert_eq!(est.factor(), 1.0);
    }

    #[test]
    fn a_claimed_velocity_uncertainty_explains_the_drift_it_causes() {
        // Every probe drifts by exactly 1 sigma of its claimed velocity
        // error over the horizon: nothing is left for the noise.
        let mut est = NoiseEstimator::new(1e-3);
        for k in 0..200i64 {
            let t0 = k * 2_000_000_000;
            est.start(start(t0, 0.01));
            let e = Vector3::new(0.01, 0.01, 0.0);
            est.on_fix(Timestamp(t0 + 1_000_000_000), &e, &Vector3::zeros(), true);
        }
        assert_eq!(est.factor(), 1.0);
    }
}
