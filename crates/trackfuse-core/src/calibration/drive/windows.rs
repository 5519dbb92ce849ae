//! The drive's data as the model needs it: the AHRS as integrals over
//! time, and the fixes in windows, each with what the model takes at its
//! time, projected onto the complement of its window's `[1, tau]`.

use super::super::stats::wrap_pi;
use crate::conventions::Euler;
use crate::samples::AhrsSample;
use nalgebra::{Matrix3, Vector3};

/// The fewest fixes a window must have to be used.
const MIN_WINDOW_FIXES: usize = 10;
/// Half the span of the attitude fit at a fix, s.
const ATTITUDE_FIT_S: f64 = 0.1;

/// The AHRS as integrals over time: the g-frame acceleration `u = C_b^g f +
/// g_vec` and `C_b^g`, each integrated once and twice from the first
/// sample, taking both linear between samples.
pub(super) struct AhrsTrack {
    t: Vec<f64>,
    euler: Vec<Euler>,
    c_b_g: Vec<Matrix3<f64>>,
    u: Vec<Vector3<f64>>,
    u1: Vec<Vector3<f64>>,
    u2: Vec<Vector3<f64>>,
    c1: Vec<Matrix3<f64>>,
    c2: Vec<Matrix3<f64>>,
}

/// One step of the integrals of a quantity linear between `x0` and `x1`
/// over `h`: `(x1, i1 + ..., i2 + ...)`.
fn integrate_step<T>(x0: T, x1: T, i1: T, i2: T, h: f64) -> (T, T)
where
    T: Copy + std::ops::Add<Output = T> + std::ops::Mul<f64, Output = T>,
{
    let next1 = i1 + (x0 + x1) * (0.5 * h);
    let next2 = i2 + i1 * h + (x0 * 2.0 + x1) * (h * h / 6.0);
    (next1, next2)
}

/// `x` and its integrals `(x, i1, i2)` at `s` into an interval of length
/// `h` over which `x` goes linearly from `x0` to `x1`, the integrals
/// starting from `i1`, `i2` at its start.
fn integrate_part<T>(x0: T, x1: T, i1: T, i2: T, h: f64, s: f64) -> (T, T, T)
where
    T: Copy
        + std::ops::Add<Output = T>
        + std::ops::Sub<Output = T>
        + std::ops::Mul<f64, Output = T>,
{
    let d = (x1 - x0) * (1.0 / h);
    let x = x0 + d * s;
    let part1 = i1 + x0 * s + d * (0.5 * s * s);
    let part2 = i2 + i1 * s + x0 * (0.5 * s * s) + d * (s * s * s / 6.0);
    (x, part1, part2)
}

impl AhrsTrack {
    pub(super) fn new(ahrs: &[AhrsSample], t_ref: i64, gravity: f64) -> Self {
        let n = ahrs.len();
        let g_vec = Vector3::new(0.0, 0.0, -gravity);
        let mut tr = AhrsTrack {
            t: Vec::with_capacity(n),
            euler: ahrs.iter().map(|s| s.attitude).collect(),
            c_b_g: Vec::with_capacity(n),
            u: Vec::with_capacity(n),
            u1: Vec::with_capacity(n),
            u2: Vec::with_capacity(n),
            c1: Vec::with_capacity(n),
            c2: Vec::with_capacity(n),
        };
        for (j, s) in ahrs.iter().enumerate() {
            let r = s.attitude.c_b_g();
            let u = r * s.f_b + g_vec;
            let t = (s.t.0 - t_ref) as f64 * 1e-9;
            if j == 0 {
                tr.u1.push(Vector3::zeros());
                tr.u2.push(Vector3::zeros());
                tr.c1.push(Matrix3::zeros());
                tr.c2.push(Matrix3::zeros());
            } else {
                let h = t - tr.t[j - 1];
                let (a1, a2) = integrate_step(tr.u[j - 1], u, tr.u1[j - 1], tr.u2[j - 1], h);
                let (m1, m2) = integrate_step(tr.c_b_g[j - 1], r, tr.c1[j - 1], tr.c2[j - 1], h);
                tr.u1.push(a1);
                tr.u2.push(a2);
                tr.c1.push(m1);
                tr.c2.push(m2);
            }
            tr.t.push(t);
            tr.c_b_g.push(r);
            tr.u.push(u);
        }
        tr
    }

    /// The attitude at `t` from a least-squares quadratic in time of each
    /// eq. 7 angle over the samples within +-[`ATTITUDE_FIT_S`]: the
    /// attitude the lever arm is turned with. A single sample's attitude
    /// noise (0.05 deg on 0.9 m of lever arm is 0.8 mm) would be most of
    /// the residual; the fit keeps any motion up to its curvature and
    /// divides the noise by about sqrt(samples / 2.25).
    fn fitted_attitude(&self, j: usize, t: f64) -> Matrix3<f64> {
        let lo = self.t.partition_point(|&x| x < t - ATTITUDE_FIT_S);
        let hi = self.t.partition_point(|&x| x <= t + ATTITUDE_FIT_S);
        if hi < lo + 5 {
            return self.at(j, t).2;
        }
        let centre = self.euler[j];
        let mut ata = Matrix3::zeros();
        let mut atb = Matrix3::zeros();
        for k in lo..hi {
            let d = self.t[k] - t;
            let row = Vector3::new(1.0, d, d * d);
            let e = self.euler[k];
            let y = Vector3::new(
                wrap_pi(e.heading - centre.heading),
                e.pitch - centre.pitch,
                e.roll - centre.roll,
            );
            ata += row * row.transpose();
            atb += row * y.transpose();
        }
        match ata.cholesky() {
            Some(ch) => {
                let c = ch.solve(&atb);
                Euler::new(
                    centre.heading + c[(0, 0)],
                    centre.pitch + c[(0, 1)],
                    centre.roll + c[(0, 2)],
                )
                .c_b_g()
            }
            None => self.at(j, t).2,
        }
    }

    /// `(P, M, R, M1)` at time `t` in interval `j` (`t[j] <= t <= t[j+1]`).
    fn at(&self, j: usize, t: f64) -> (Vector3<f64>, Matrix3<f64>, Matrix3<f64>, Matrix3<f64>) {
        let h = self.t[j + 1] - self.t[j];
        let s = t - self.t[j];
        let (_, _, p) = integrate_part(self.u[j], self.u[j + 1], self.u1[j], self.u2[j], h, s);
        let (r, m1, m) = integrate_part(
            self.c_b_g[j],
            self.c_b_g[j + 1],
            self.c1[j],
            self.c2[j],
            h,
            s,
        );
        (p, m, r, m1)
    }
}

/// One fix with everything the model needs, after the projection of its
/// window (except `t`, the fix time, s since the first AHRS sample, and
/// `z_raw`, the fix as measured).
#[derive(Debug, Clone, Copy)]
pub(super) struct Fix {
    pub(super) t: f64,
    pub(super) z: Vector3<f64>,
    pub(super) p: Vector3<f64>,
    pub(super) m: Matrix3<f64>,
    pub(super) r: Matrix3<f64>,
    pub(super) v: Vector3<f64>,
    pub(super) s: Vector3<f64>,
    /// The integral of `C_b^g`: with the lever arm, what `s` has of the
    /// reflector's turning that the accelerometer centre does not.
    pub(super) m1: Matrix3<f64>,
}

/// A window of consecutive fixes: `fixes[start..end]`.
#[derive(Debug, Clone, Copy)]
pub(super) struct WindowRange {
    pub(super) start: usize,
    pub(super) end: usize,
}

/// Removes from each `x` of a window its least-squares line in `tau`.
fn detrend<T>(tau: &[f64], xs: &mut [T], zero: T)
where
    T: Copy
        + std::ops::Add<Output = T>
        + std::ops::Sub<Output = T>
        + std::ops::Mul<f64, Output = T>,
{
    let n = tau.len() as f64;
    let tm = tau.iter().sum::<f64>() / n;
    let xm = xs.iter().fold(zero, |a, &x| a + x) * (1.0 / n);
    let stt: f64 = tau.iter().map(|t| (t - tm) * (t - tm)).sum();
    let stx = tau
        .iter()
        .zip(xs.iter())
        .fold(zero, |a, (&t, &x)| a + (x - xm) * (t - tm));
    let slope = stx * (1.0 / stt);
    for (x, &t) in xs.iter_mut().zip(tau) {
        *x = (*x - xm) - slope * (t - tm);
    }
}

/// Projects a window's fixes onto the complement of `[1, tau]`.
fn project_window(fixes: &mut [Fix]) {
    let tau: Vec<f64> = fixes.iter().map(|f| f.t).collect();
    macro_rules! field {
        ($name:ident, $zero:expr) => {{
            let mut xs: Vec<_> = fixes.iter().map(|f| f.$name).collect();
            detrend(&tau, &mut xs, $zero);
            for (f, x) in fixes.iter_mut().zip(xs) {
                f.$name = x;
            }
        }};
    }
    field!(z, Vector3::zeros());
    field!(p, Vector3::zeros());
    field!(m, Matrix3::zeros());
    field!(r, Matrix3::zeros());
    field!(v, Vector3::zeros());
    field!(s, Vector3::zeros());
    field!(m1, Matrix3::zeros());
}

/// The fixes in windows of `window_s`, with their tracker velocity and
/// Coriolis integral, projected. A gap in the fixes or the AHRS ends a window.
pub(super) fn build_windows(
    track: &AhrsTrack,
    fixes: &[(f64, Vector3<f64>)],
    window_s: f64,
    max_gap_s: f64,
) -> (Vec<Fix>, Vec<WindowRange>) {
    let mut out: Vec<Fix> = Vec::with_capacity(fixes.len());
    let mut windows = Vec::new();
    let mut current: Vec<Fix> = Vec::new();
    let mut j = 0;
    let close = |current: &mut Vec<Fix>, out: &mut Vec<Fix>, windows: &mut Vec<WindowRange>| {
        if current.len() >= MIN_WINDOW_FIXES {
            finish_window(current);
            let start = out.len();
            out.append(current);
            windows.push(WindowRange {
                start,
                end: out.len(),
            });
        }
        current.clear();
    };
    let velocities = tracker_velocities(fixes, max_gap_s);
    for (&(t, z), &v) in fixes.iter().zip(&velocities) {
        while j + 1 < track.t.len() && track.t[j + 1] < t {
            j += 1;
        }
        if t < track.t[0] || j + 1 >= track.t.len() || track.t[j + 1] - track.t[j] > max_gap_s {
            close(&mut current, &mut out, &mut windows);
            continue;
        }
        if let Some(first) = current.first() {
            let last = current[current.len() - 1].t;
            if t - first.t >= window_s || t - last > max_gap_s {
                close(&mut current, &mut out, &mut windows);
            }
        }
        let (p, m, _, m1) = track.at(j, t);
        let r = track.fitted_attitude(j, t);
        current.push(Fix {
            t,
            z,
            p,
            m,
            r,
            v,
            s: Vector3::zeros(),
            m1,
        });
    }
    close(&mut current, &mut out, &mut windows);
    (out, windows)
}

/// The tracker's velocity at each fix: a central difference over up to
/// +-5 fixes without a gap (the time offset's regressor, needed to far less
/// precision than the fixes carry), one-sided only where the fixes end.
fn tracker_velocities(fixes: &[(f64, Vector3<f64>)], max_gap_s: f64) -> Vec<Vector3<f64>> {
    let n = fixes.len();
    let connected = |a: usize, b: usize| fixes[b].0 - fixes[a].0 <= max_gap_s * (b - a) as f64;
    (0..n)
        .map(|k| {
            let mut half = 5.min(k).min(n - 1 - k);
            while half > 1 && !connected(k - half, k + half) {
                half -= 1;
            }
            let (a, b) = if half >= 1 && connected(k - half, k + half) {
                (k - half, k + half)
            } else if k + 1 < n && connected(k, k + 1) {
                (k, k + 1)
            } else if k > 0 {
                (k - 1, k)
            } else {
                return Vector3::zeros();
            };
            (fixes[b].1 - fixes[a].1) / (fixes[b].0 - fixes[a].0)
        })
        .collect()
}

/// Fills a window's tracker velocities and position integrals, then
/// projects it.
fn finish_window(fixes: &mut [Fix]) {
    let n = fixes.len();
    let mut s = Vector3::zeros();
    for k in 1..n {
        s += (fixes[k].z + fixes[k - 1].z - 2.0 * fixes[0].z)
            * (0.5 * (fixes[k].t - fixes[k - 1].t));
        fixes[k].s = s;
    }
    let t_raw: Vec<f64> = fixes.iter().map(|f| f.t).collect();
    let t0 = t_raw[0];
    for f in fixes.iter_mut() {
        f.t -= t0;
    }
    project_window(fixes);
    for (f, t) in fixes.iter_mut().zip(t_raw) {
        f.t = t;
    }
}
