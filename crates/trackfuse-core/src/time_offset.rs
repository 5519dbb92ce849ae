//! The tracker's time offset against the AHRS, estimated beside the
//! filter from second differences of the fixes and of the inertial
//! solution.
//!
//! A fix stamped `t` saw the reflector at `t - tau`. Inertially the
//! reflector's path is known up to a starting position and velocity; the
//! fixes give the same path, shifted in time. Over three fixes `T` apart,
//! the divided second difference
//!
//! ```text
//! e = [(z2 - z1)/T2 - (z1 - z0)/T1] - [(P2 - P1)/T2 - (P1 - P0)/T1]
//! ```
//!
//! (`z` the fixes, `P` the inertial reflector position) no longer depends
//! on the starting position or velocity, and is `-tau` times the same
//! difference of the inertial velocity, plus what errors of the inertial
//! acceleration integrate to, plus noise. Those errors are what make an
//! offset hard to see and easy to fake: a constant acceleration error in n
//! (the tilt), one fixed in b (the bias), the force turned about the
//! vertical (the heading) and the accelerometer's horizontal scale and axis
//! errors (0.3 % of an AGV's acceleration is what 8 ms of offset does to
//! its jerk on a figure of eight). So they are estimated alongside, as
//! nuisances, by a small Kalman filter over
//!
//! ```text
//! x = [tau, c_x, c_y, b_x, b_y, psi, s_xx, s_xy, s_yx, s_yy]
//! ```
//!
//! one update per triple of fixes (one a second). The offset has almost no
//! process noise; the nuisances wander as the filter's error models say.
//! Only the horizontal axes of n count: an AGV's vertical motion shows no
//! offset. What the estimate is worth is the acceleration's change over
//! the spacing: a vehicle that accelerates evenly, or not at all, tells
//! nothing (docs/fusion.md, "Time offset").
//!
//! Pure data, fixed size: nothing is allocated.

use nalgebra::{Matrix2, SMatrix, SVector, Vector2, Vector3};

use super::time::Timestamp;

/// Spacing of the fixes a second difference is taken over, s.
pub const NODE_SPACING_S: f64 = 1.0;
/// A node is taken at the first accepted fix at least this fraction of the
/// spacing after the previous one; a later one more than
/// [`MAX_SPACING_FACTOR`] spacings after it starts over (an occlusion).
pub const MIN_SPACING_FACTOR: f64 = 0.98;
pub const MAX_SPACING_FACTOR: f64 = 1.5;
/// A triple whose Mahalanobis distance exceeds this is not used (a fix that
/// only just passed the filter's gate, a reacquisition).
pub const GATE_SIGMA: f64 = 5.0;

/// Below this speed, m/s, the vehicle counts as standing still (the
/// engine's rule for holding the heading too): a triple whose fixes moved
/// slower than this over both spans says nothing about the offset, which
/// is then held while the nuisances still learn from it.
pub const STANDING_SPEED_MPS: f64 = 0.02;

/// This many triples refused in a row reset the nuisances.
pub const REFUSED_RUN_RESET: u32 = 3;

/// Nuisance regressors: the acceleration errors an offset competes with.
const NUISANCES: usize = 9;
/// Offset plus nuisances.
const STATES: usize = 1 + NUISANCES;
type State = SVector<f64, STATES>;
type Cov = SMatrix<f64, STATES, STATES>;
type Regressors = [Vector2<f64>; NUISANCES];

/// The prior, the random walk and the bound of the offset, s.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimeOffsetModel {
    /// Prior mean (relative to the fixes' time stamps), s.
    pub initial: f64,
    /// Prior 1 sigma, s; 0 freezes the offset at `initial`.
    pub sigma: f64,
    /// Random walk, s/sqrt(s).
    pub walk: f64,
    /// The estimate stays within `+- bound` of the time stamps, s.
    pub bound: f64,
}

impl TimeOffsetModel {
    /// An offset known to be `initial`: not estimated.
    pub fn frozen(initial: f64) -> Self {
        Self {
            initial,
            sigma: 0.0,
            walk: 0.0,
            bound: initial.abs(),
        }
    }

    pub fn is_estimated(&self) -> bool {
        self.sigma > 0.0
    }
}

/// The sizes of the nuisances, for their priors and random walks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NuisanceModel {
    /// Constant acceleration error in n (tilt), 1 sigma, m/s^2, and its
    /// random walk, m/s^2/sqrt(s).
    pub tilt_accel: f64,
    pub tilt_accel_walk: f64,
    /// Acceleration error fixed in b (bias), the same.
    pub bias: f64,
    pub bias_walk: f64,
    /// Force turned about the vertical (heading error), rad, rad/sqrt(s).
    pub heading: f64,
    pub heading_walk: f64,
    /// Horizontal scale and axis errors, 1 sigma each (fraction).
    pub scale: f64,
}

/// What is kept of a fix that is a node of the second differences.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Node {
    t: Timestamp,
    /// The fix, and the inertial reflector position and velocity at its
    /// time stamp, n, horizontal.
    z: Vector2<f64>,
    p: Vector2<f64>,
    v: Vector2<f64>,
    /// The nuisances' running second integrals at the node.
    q2: Regressors,
}

/// One fix, as the estimator needs it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FixSample {
    pub t: Timestamp,
    /// The fix as measured, n.
    pub z: Vector3<f64>,
    /// The inertial reflector position and velocity at `t`, n.
    pub p_inertial: Vector3<f64>,
    pub v_inertial: Vector3<f64>,
    /// The fix's noise variance (per axis, n) and the accelerometer's white
    /// noise density in use, m/s^2/sqrt(Hz).
    pub fix_var: f64,
    pub accel_density: f64,
}

/// The estimator's state.
#[derive(Debug, Clone, PartialEq)]
pub struct TimeOffsetEstimator {
    model: TimeOffsetModel,
    nuisance: NuisanceModel,
    x: State,
    p: Cov,
    /// Running first and second integrals of the nuisance regressors.
    q1: Regressors,
    q2: Regressors,
    /// The last two nodes, oldest first.
    nodes: [Option<Node>; 2],
    /// Time of the last update, for the process noise.
    last_update: Option<Timestamp>,
    /// The accelerometer noise density the covariance was learned at.
    density: f64,
    /// Triples refused in a row by the gate.
    refused_run: u32,
    used: u64,
    refused: u64,
}

impl TimeOffsetEstimator {
    pub fn new(model: TimeOffsetModel, nuisance: NuisanceModel) -> Self {
        let mut p = Cov::zeros();
        p[(0, 0)] = model.sigma.powi(2);
        let var = [
            nuisance.tilt_accel,
            nuisance.tilt_accel,
            nuisance.bias,
            nuisance.bias,
            nuisance.heading,
            nuisance.scale,
            nuisance.scale,
            nuisance.scale,
            nuisance.scale,
        ];
        for (i, s) in var.iter().enumerate() {
            p[(1 + i, 1 + i)] = s * s;
        }
        let mut x = State::zeros();
        x[0] = model.initial;
        Self {
            model,
            nuisance,
            x,
            p,
            q1: [Vector2::zeros(); NUISANCES],
            q2: [Vector2::zeros(); NUISANCES],
            nodes: [None; 2],
            last_update: None,
            density: 0.0,
            refused_run: 0,
            used: 0,
            refused: 0,
        }
    }

    /// The nuisances start again from their priors, uncorrelated with the
    /// offset, which keeps its estimate: what a run of refused triples
    /// says (the AHRS heading stepped, the vehicle was bumped), or what a
    /// restart of the filter's solution does to the bias it integrates.
    pub fn reset_nuisances(&mut self) {
        let fresh = Self::new(self.model, self.nuisance);
        for i in 1..STATES {
            self.x[i] = 0.0;
            for j in 0..STATES {
                self.p[(i, j)] = fresh.p[(i, j)];
                self.p[(j, i)] = fresh.p[(j, i)];
            }
        }
        self.refused_run = 0;
    }

    pub fn model(&self) -> &TimeOffsetModel {
        &self.model
    }

    /// The offset and its 1 sigma, s.
    pub fn estimate(&self) -> (f64, f64) {
        (self.x[0], self.p[(0, 0)].max(0.0).sqrt())
    }

    /// Triples used and refused by the gate.
    pub fn counts(&self) -> (u64, u64) {
        (self.used, self.refused)
    }

    /// Forgets the nodes (the inertial solution restarted, or an occlusion
    /// broke the spacing); the estimate is kept.
    pub fn drop_nodes(&mut self) {
        self.nodes = [None; 2];
    }

    /// Advances the nuisance integrals over one AHRS step of `d` s, with
    /// the corrected attitude `c_b_n`, the measured specific force in b and
    /// the inertial acceleration in n at the step.
    #[inline]
    pub fn advance(
        &mut self,
        d: f64,
        c_b_n: &nalgebra::Matrix3<f64>,
        f_b: &Vector3<f64>,
        a_n: &Vector3<f64>,
    ) {
        if !self.model.is_estimated() || self.nodes[1].is_none() {
            return;
        }
        let bx = Vector2::new(c_b_n[(0, 0)], c_b_n[(1, 0)]);
        let by = Vector2::new(c_b_n[(0, 1)], c_b_n[(1, 1)]);
        let g: Regressors = [
            Vector2::new(1.0, 0.0),
            Vector2::new(0.0, 1.0),
            bx,
            by,
            // The acceleration turned a right angle about the vertical.
            Vector2::new(-a_n.y, a_n.x),
            bx * f_b.x,
            bx * f_b.y,
            by * f_b.x,
            by * f_b.y,
        ];
        let half_d2 = 0.5 * d * d;
        for ((q2, q1), g) in self.q2.iter_mut().zip(self.q1.iter_mut()).zip(&g) {
            *q2 += *q1 * d + g * half_d2;
            *q1 += g * d;
        }
    }

    /// An accepted fix: a node if the spacing has come, and with the two
    /// before it a second difference that updates the estimate. Returns
    /// the new offset and sigma when it changed.
    pub fn on_fix(&mut self, fix: &FixSample) -> Option<(f64, f64)> {
        if !self.model.is_estimated() {
            return None;
        }
        if let Some(last) = self.nodes[1] {
            let since = fix.t.secs_since(last.t);
            if since < NODE_SPACING_S * MIN_SPACING_FACTOR {
                return None;
            }
            if since > NODE_SPACING_S * MAX_SPACING_FACTOR {
                self.drop_nodes();
            }
        }
        let node = Node {
            t: fix.t,
            z: fix.z.xy(),
            p: fix.p_inertial.xy(),
            v: fix.v_inertial.xy(),
            q2: self.q2,
        };
        let updated = match self.nodes {
            [Some(a), Some(b)] => self.update(&a, &b, &node, fix),
            _ => None,
        };
        self.nodes = [self.nodes[1], Some(node)];
        updated
    }

    fn update(&mut self, a: &Node, b: &Node, c: &Node, fix: &FixSample) -> Option<(f64, f64)> {
        let t1 = b.t.secs_since(a.t);
        let t2 = c.t.secs_since(b.t);
        // Divided second difference of a sequence at the three nodes.
        let dd =
            |x0: Vector2<f64>, x1: Vector2<f64>, x2: Vector2<f64>| (x2 - x1) / t2 - (x1 - x0) / t1;
        let e = dd(a.z, b.z, c.z) - dd(a.p, b.p, c.p);
        let mut h = SMatrix::<f64, 2, STATES>::zeros();
        h.set_column(0, &-dd(a.v, b.v, c.v));
        for k in 0..NUISANCES {
            h.set_column(1 + k, &dd(a.q2[k], b.q2[k], c.q2[k]));
        }
        // Noise of e: the three fixes' (weights 1/T2, 1/T1 + 1/T2, 1/T1),
        // and the accelerometer's white noise over the two spans (the
        // difference of the mean velocities over them: a triangle kernel).
        let w2 = 1.0 / (t2 * t2) + (1.0 / t1 + 1.0 / t2).powi(2) + 1.0 / (t1 * t1);
        let imu = fix.accel_density.powi(2) * (t1 + t2) / 3.0;
        let r = fix.fix_var * w2 + imu;
        // Process noise since the last update.
        let dt = self
            .last_update
            .map_or(0.0, |l| fix.t.secs_since(l).max(0.0));
        let n = &self.nuisance;
        let walks = [
            self.model.walk,
            n.tilt_accel_walk,
            n.tilt_accel_walk,
            n.bias_walk,
            n.bias_walk,
            n.heading_walk,
            0.0,
            0.0,
            0.0,
            0.0,
        ];
        for (i, w) in walks.iter().enumerate() {
            self.p[(i, i)] += w * w * dt;
        }
        self.last_update = Some(fix.t);
        // The accelerometer turned out noisier than the covariance was
        // learned at: what the triples so far told is worth that much less.
        if fix.accel_density > self.density {
            if self.density > 0.0 {
                self.p *= (fix.accel_density / self.density).powi(2);
            }
            self.density = fix.accel_density;
        }
        let y = e - h * self.x;
        let ph: SMatrix<f64, STATES, 2> = self.p * h.transpose();
        let s = h * ph + Matrix2::from_diagonal_element(r);
        let s_inv = s.try_inverse()?;
        let d2 = (y.transpose() * s_inv * y)[(0, 0)];
        if !(d2.is_finite() && d2 <= GATE_SIGMA * GATE_SIGMA) {
            self.refused += 1;
            self.refused_run += 1;
            if self.refused_run >= REFUSED_RUN_RESET {
                self.reset_nuisances();
            }
            return None;
        }
        self.refused_run = 0;
        let mut k = ph * s_inv;
        let standing = (b.z - a.z).norm() < STANDING_SPEED_MPS * t1
            && (c.z - b.z).norm() < STANDING_SPEED_MPS * t2;
        if standing {
            // Held: the tilt and bias it learns standing would otherwise
            // move the offset through their correlation with it. (The
            // Joseph form below is right for any gain.)
            k.row_mut(0).fill(0.0);
        }
        let x = self.x + k * y;
        // Joseph form: a 10-state filter updated once a second can afford
        // it, and its covariance stays positive whatever the rounding.
        let i_kh = Cov::identity() - k * h;
        let p = i_kh * self.p * i_kh.transpose() + k * k.transpose() * r;
        if !(x.iter().all(|v| v.is_finite()) && p.iter().all(|v| v.is_finite())) {
            self.refused += 1;
            return None;
        }
        self.x = x;
        self.p = 0.5 * (p + p.transpose());
        self.x[0] = self.x[0].clamp(-self.model.bound, self.model.bound);
        self.used += 1;
        Some(self.estimate())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix3;

    fn model() -> TimeOffsetModel {
        TimeOffsetModel {
            initial: 0.0,
            sigma: 0.01,
            walk: 1e-6,
            bound: 0.05,
        }
    }

    fn nuisance() -> NuisanceModel {
        NuisanceModel {
            tilt_accel: 5e-3,
            tilt_accel_walk: 1e-5,
            bias: 0.02,
            bias_walk: 1e-4,
            heading: 0.02,
            heading_walk: 1e-4,
            scale: 0.01,
        }
    }

    /// A reflector on a circle of radius `r` at `w` rad/s whose rate
    /// changes (a figure of eight's turns), seen by fixes `tau` late and by
    /// an accelerometer whose horizontal scale is off by `scale`.
    fn run(tau: f64, scale: f64, seconds: f64) -> TimeOffsetEstimator {
        let mut est = TimeOffsetEstimator::new(model(), nuisance());
        let pos = |t: f64| {
            let phase = 0.4 * t + 2.0 * (0.15 * t).sin();
            Vector3::new(3.0 * phase.cos(), 3.0 * phase.sin(), 0.0)
        };
        let acc = |t: f64| {
            let h = 1e-3;
            (pos(t + h) - 2.0 * pos(t) + pos(t - h)) / (h * h)
        };
        let vel = |t: f64| (pos(t + 1e-4) - pos(t - 1e-4)) / 2e-4;
        let dt = 0.005;
        let (mut p, mut v) = (pos(0.0), vel(0.0));
        let mut k = 0i64;
        while (k as f64) * dt < seconds {
            let t = k as f64 * dt;
            if k % 2 == 0 {
                let fix = FixSample {
                    t: Timestamp((t * 1e9).round() as i64),
                    z: pos(t - tau),
                    p_inertial: p,
                    v_inertial: v,
                    fix_var: 1e-10,
                    accel_density: 1e-4,
                };
                est.on_fix(&fix);
            }
            // The accelerometer integrates its own (scaled) acceleration.
            let a = acc(t + 0.5 * dt) * (1.0 + scale);
            let c = Matrix3::identity();
            est.advance(dt, &c, &a, &a);
            p += v * dt + a * (0.5 * dt * dt);
            v += a * dt;
            k += 1;
        }
        est
    }

    #[test]
    fn finds_an_offset_of_either_sign() {
        for tau in [0.008, -0.005, 0.0] {
            let est = run(tau, 0.0, 120.0);
            let (t, s) = est.estimate();
            assert!((t - tau).abs() < 3.0 * s.max(1e-5), "tau {tau}: {t} +- {s}");
            assert!(s < 5e-4, "sigma {s}");
        }
    }

    #[test]
    fn an_accelerometer_scale_error_is_not_taken_for_an_offset() {
        let est = run(0.004, 0.005, 120.0);
        let (t, s) = est.estimate();
        assert!((t - 0.004).abs() < 3.0 * s.max(1e-5), "{t} +- {s}");
    }

    #[test]
    fn a_frozen_offset_stays() {
        let mut est = TimeOffsetEstimator::new(TimeOffsetModel::frozen(0.003), nuisance());
        let fix = FixSample {
            t: Timestamp(0),
            z: Vector3::zeros(),
            p_inertial: Vector3::zeros(),
            v_inertial: Vector3::zeros(),
            fix_var: 1e-10,
            accel_density: 1e-4,
        };
        assert_eq!(est.on_fix(&fix), None);
        assert_eq!(est.estimate(), (0.003, 0.0));
    }

    #[test]
    fn without_motion_nothing_is_learned() {
        let mut est = TimeOffsetEstimator::new(model(), nuisance());
        for k in 0..200i64 {
            let fix = FixSample {
                t: Timestamp(k * 1_000_000_000),
                z: Vector3::new(1.0, 2.0, 0.0),
                p_inertial: Vector3::new(1.0, 2.0, 0.0),
                v_inertial: Vector3::zeros(),
                fix_var: 1e-10,
                accel_density: 1e-4,
            };
            est.on_fix(&fix);
            est.advance(
                1.0,
                &Matrix3::identity(),
                &Vector3::zeros(),
                &Vector3::zeros(),
            );
        }
        let (t, s) = est.estimate();
        assert_eq!(t, 0.0);
        assert!(s > 0.0099, "{s}");
    }

    #[test]
    fn standing_still_the_offset_is_held_while_the_nuisances_learn() {
        let mut est = run(0.006, 0.0, 60.0);
        let (t0, s0) = est.estimate();
        // After a 2.5 s gap (the nodes start over) the vehicle stands;
        // the inertial chain drifts by a small constant acceleration error,
        // which the tilt and bias nuisances learn and which, through their
        // correlation with it, would move the offset (it does without the
        // hold: by 0.7 us in the first triple, its sigma shrinking).
        let c = 2e-5;
        let used_before = est.counts().0;
        for k in 0..30i64 {
            let dt = k as f64;
            let fix = FixSample {
                t: Timestamp(62_500_000_000 + k * 1_000_000_000),
                z: Vector3::new(1.0, 2.0, 0.0),
                p_inertial: Vector3::new(1.0 + 0.5 * c * dt * dt, 2.0, 0.0),
                v_inertial: Vector3::new(c * dt, 0.0, 0.0),
                fix_var: 1e-10,
                accel_density: 1e-4,
            };
            est.on_fix(&fix);
            let a = Vector3::new(c, 0.0, 0.0);
            est.advance(1.0, &Matrix3::identity(), &a, &a);
            assert_eq!(est.estimate().0, t0);
        }
        // The triples were used (the nuisances learned), not refused.
        assert!(est.counts().0 >= used_before + 20, "{:?}", est.counts());
        assert!(est.estimate().1 >= 0.999 * s0);
    }
}
