//! Device clock to host clock: the online offset and drift estimate of
//! `docs/udp-output.md`, "The live stream".
//!
//! A device stamps each sample with its own clock (`t_s`, its own rate and
//! epoch); the host knows only when the line arrived. Arrival is the true
//! host time of the event, plus a fixed pipeline latency, plus a queueing
//! delay that is random but never negative. [`ClockMap`] turns the device
//! time into host time so that intervals come from the device (exact) and
//! the placement on the host time line from the arrivals, without the
//! queueing delays entering.
//!
//! Why the lower envelope. `arrival - device_time` is a straight line (the
//! offset, drifting with the crystal's rate error) plus latency plus delay,
//! and the delay is one-sided: a sample can be late by any amount, never
//! early, because it cannot arrive before its event plus the minimum
//! latency. The earliest arrivals therefore lie on the line itself, and the
//! lower envelope of `arrival - device_time` estimates it without bias from
//! the delay distribution (a mean or a least-squares fit would be pulled up
//! by the mean delay, and by every stall). Following minima is also safe:
//! no outlier below the line exists, so one sample can pull the estimate
//! down at once, and any number of late samples cannot pull it up.
//!
//! The estimate has two parts, both O(1) per sample:
//!
//! - Drift. The lowest sample of `arrival - device_time` over each window
//!   of `window_ns` of device time (2 s, hundreds of samples, so within a
//!   fraction of the mean delay of the line) goes into a ring of the last
//!   `windows` of them (32, about a minute). Lowest is measured along the
//!   current drift estimate: along a wrong slope the samples early (or
//!   late) in a window would win by the slope alone, several microseconds
//!   above the line. The drift is the slope of the line that lies below
//!   all of the window minima and is as close to them as possible (the
//!   linear programme of Moon, Skelly and Towsley, 1999): the edge of their
//!   lower convex hull over their mean device time. A window that was late
//!   as a whole lies above the hull and does not count. Fitted once per
//!   window (O(windows) then, O(1) per sample amortised), clamped to
//!   `max_drift_ppm`. Settled (trusted) once `settle_windows` minima were
//!   chosen along a fitted drift: 12 s by default, the first two windows
//!   having none.
//! - Offset. The host time of each sample is predicted from the previous
//!   one along the drift, and the estimate is
//!   `min(prediction + creep, arrival)`: it follows a lower arrival
//!   immediately downward, and rises at most by `creep_ppm` of the device
//!   interval (`max_drift_ppm` until settled, when the drift may be
//!   anything), which is what lets it follow a clock running slow, or a
//!   rising residual drift, while a burst of late samples lifts it by no
//!   more than the creep over the burst (1 ppm of 0.5 s is 0.5 us). Between
//!   minima the estimate sits a little above the line: with delays of mean
//!   `q` and a creep of `c` per sample, about `sqrt(2 c q)` (0.7 us at
//!   400 Hz, 1 ppm, q = 100 us; 1.4 us at 100 Hz). The estimate is never
//!   earlier than the true time as long as the drift is known to within
//!   the creep rate.
//!
//! Bounds and re-initialisation. The output is never later than the
//! arrival, and is strictly increasing while the device time is (as long as
//! the arrival leaves room, i.e. is later than the previous output). The
//! estimate starts afresh (counted in [`ClockMap::resets`]) when the device
//! time goes backwards, when it jumps forward by more than
//! `forward_jump_ns` beyond the arrival gap (a device restart or
//! reconnection), and when arrivals stay more than `max_lag_ns` after the
//! estimate for at least `max_lag_ns` of host time (a device clock wildly
//! off; a single stall, whose backlog arrives at once, does not count). A
//! sample that arrives more than `max_step_ns` before the drift line allows
//! (a smaller forward step of the device time, or a first sample that was
//! itself late) is followed at once and restarts the window minima, whose
//! hull the step would otherwise bend. Arithmetic is saturating or in
//! `i128`, and the floating point only ever sees finite values, so extreme
//! inputs give an output no later than the arrival and never a panic.

use super::time::Timestamp;

/// Capacity of the ring of window minima.
pub const MAX_WINDOWS: usize = 32;

/// Device and window coordinates are clamped to this magnitude (73 years of
/// nanoseconds) so that hull cross products fit in `i128`.
const COORD_LIMIT: i128 = 1 << 61;

/// Tuning of a [`ClockMap`]; [`Default`] suits crystals within 100 ppm and
/// sample rates of tens to hundreds of hertz.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClockMapParams {
    /// Device time covered by one window minimum, ns.
    pub window_ns: i64,
    /// Window minima the drift is fitted to (at least 2, at most
    /// [`MAX_WINDOWS`]).
    pub windows: usize,
    /// Window minima chosen along a fitted drift needed before the drift is
    /// trusted (settled); the first two windows, before any fit, do not
    /// count.
    pub settle_windows: usize,
    /// Largest rate error of a device clock, ppm: the drift estimate is
    /// clamped to it, and it is the creep rate until settled.
    pub max_drift_ppm: f64,
    /// Creep rate of the offset once settled, ppm: how fast the estimate
    /// may rise above the fitted drift.
    pub creep_ppm: f64,
    /// A sample this much earlier than the drift line predicts restarts the
    /// window minima, ns.
    pub max_step_ns: i64,
    /// A device-time gap this much longer than the arrival gap re-initialises,
    /// ns.
    pub forward_jump_ns: i64,
    /// Arrivals this far after the estimate, for this long, re-initialise, ns.
    pub max_lag_ns: i64,
}

impl Default for ClockMapParams {
    fn default() -> Self {
        Self {
            window_ns: 2_000_000_000,
            windows: MAX_WINDOWS,
            settle_windows: 4,
            max_drift_ppm: 200.0,
            creep_ppm: 1.0,
            max_step_ns: 1_000_000,
            forward_jump_ns: 5_000_000_000,
            max_lag_ns: 1_000_000_000,
        }
    }
}

impl ClockMapParams {
    /// Every field in range: NaN rates fall back to the default, negative
    /// ones and durations are taken as zero or one nanosecond.
    fn sanitized(self) -> Self {
        let d = Self::default();
        let ppm = |v: f64, dflt: f64| {
            if v.is_finite() {
                v.clamp(0.0, 1e5)
            } else {
                dflt
            }
        };
        let windows = self.windows.clamp(2, MAX_WINDOWS);
        Self {
            window_ns: self.window_ns.max(1),
            windows,
            settle_windows: self.settle_windows.clamp(2, windows),
            max_drift_ppm: ppm(self.max_drift_ppm, d.max_drift_ppm),
            creep_ppm: ppm(self.creep_ppm, d.creep_ppm),
            max_step_ns: self.max_step_ns.max(0),
            forward_jump_ns: self.forward_jump_ns.max(0),
            max_lag_ns: self.max_lag_ns.max(1),
        }
    }
}

/// One window minimum: device time and `arrival - device_time`, both
/// relative to the start of the window epoch, ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Point {
    x: i64,
    y: i64,
}

/// Online map from one device's clock onto the host clock; see the module
/// documentation. Pure and deterministic: no I/O, no clock, no allocation.
#[derive(Debug, Clone)]
pub struct ClockMap {
    p: ClockMapParams,
    started: bool,
    last_d: i64,
    last_a: i64,
    last_out: i64,
    /// The estimate of the host time of `last_d` is `anchor_h + frac`,
    /// `frac` in [0, 1].
    anchor_h: i64,
    frac: f64,
    /// Host nanoseconds per device nanosecond, minus one.
    skew: f64,
    settled: bool,
    /// Whether `skew` comes from a fit (in this epoch).
    have_fit: bool,
    /// Whether the current window's minimum is chosen along a fitted skew.
    win_fitted: bool,
    /// Window minima in the ring chosen along a fitted skew.
    fitted_windows: usize,
    /// Arrival time since which arrivals lag the estimate by more than
    /// `max_lag_ns`.
    lag_since: Option<i64>,
    resets: u64,
    // Window minima, relative to (base_d, base_a).
    base_d: i64,
    base_a: i64,
    win_start: i64,
    win_min: Point,
    /// `win_min.y - skew * win_min.x`, what the window minimises.
    win_key: f64,
    ring: [Point; MAX_WINDOWS],
    ring_head: usize,
    ring_len: usize,
}

impl Default for ClockMap {
    fn default() -> Self {
        Self::new(ClockMapParams::default())
    }
}

impl ClockMap {
    pub fn new(params: ClockMapParams) -> Self {
        Self {
            p: params.sanitized(),
            started: false,
            last_d: 0,
            last_a: 0,
            last_out: 0,
            anchor_h: 0,
            frac: 0.0,
            skew: 0.0,
            settled: false,
            have_fit: false,
            win_fitted: false,
            fitted_windows: 0,
            lag_since: None,
            resets: 0,
            base_d: 0,
            base_a: 0,
            win_start: 0,
            win_min: Point::default(),
            win_key: 0.0,
            ring: [Point::default(); MAX_WINDOWS],
            ring_head: 0,
            ring_len: 0,
        }
    }

    /// The parameters in use (after range checks).
    pub fn params(&self) -> &ClockMapParams {
        &self.p
    }

    /// Feeds one sample, stamped `device_t` by the device and received at
    /// host time `arrival`, and returns its host time: the device time
    /// mapped onto the lower envelope of the arrivals, i.e. the event's host
    /// time plus the minimum latency (subtract the source's `latency_ms`
    /// for the event itself). Never later than `arrival`; strictly
    /// increasing while `device_t` is, within one epoch, whenever `arrival`
    /// is later than the previous result.
    pub fn map(&mut self, device_t: Timestamp, arrival: Timestamp) -> Timestamp {
        let (d, a) = (device_t.0, arrival.0);
        if !self.started {
            self.start_epoch(d, a);
            return arrival;
        }
        let dd = d as i128 - self.last_d as i128;
        let da = a as i128 - self.last_a as i128;
        if dd < 0 || dd > da + self.p.forward_jump_ns as i128 {
            return self.reinit(d, a);
        }
        let delta = dd as f64;
        let creep = if self.settled {
            self.p.creep_ppm
        } else {
            self.p.max_drift_ppm
        } * 1e-6;
        // Relative to anchor_h: the drift line, the arrival, the estimate.
        let line = self.frac + delta * (1.0 + self.skew);
        let e = (a as i128 - self.anchor_h as i128) as f64;
        let est = (line + creep * delta).min(e);

        if e - est > self.p.max_lag_ns as f64 {
            match self.lag_since {
                None => self.lag_since = Some(a),
                Some(t0) if a as i128 - t0 as i128 >= self.p.max_lag_ns as i128 => {
                    return self.reinit(d, a);
                }
                Some(_) => {}
            }
        } else {
            self.lag_since = None;
        }

        let shift = est.floor();
        self.anchor_h = self.anchor_h.saturating_add(shift as i64);
        self.frac = (est - shift).clamp(0.0, 1.0);

        let mut out = self.anchor_h.saturating_add((self.frac >= 0.5) as i64);
        let floor = if dd > 0 {
            self.last_out.saturating_add(1)
        } else {
            self.last_out
        };
        out = out.max(floor).min(a);
        self.last_d = d;
        self.last_a = a;
        self.last_out = out;

        if line - e > self.p.max_step_ns as f64 {
            self.restart_windows(d, a);
        } else {
            self.window_sample(d, a);
        }
        Timestamp(out)
    }

    /// Host minus device time at the latest sample, ns: host time of a
    /// device time near it is about `device_t + offset_ns()` (0 before the
    /// first sample).
    pub fn offset_ns(&self) -> i64 {
        self.anchor_h
            .saturating_add((self.frac >= 0.5) as i64)
            .saturating_sub(self.last_d)
    }

    /// Rate error of the device clock against the host clock, ppm: positive
    /// when the device clock runs fast (counts more than the host).
    pub fn drift_ppm(&self) -> f64 {
        -self.skew / (1.0 + self.skew) * 1e6
    }

    /// Re-initialisations so far (the first sample is not one).
    pub fn resets(&self) -> u64 {
        self.resets
    }

    /// Whether the drift comes from enough window minima (`settle_windows`
    /// chosen along a fitted drift, since the last re-initialisation) to be
    /// trusted; until then the offset may creep at `max_drift_ppm` and sits
    /// tens of microseconds above the line.
    pub fn is_settled(&self) -> bool {
        self.settled
    }

    /// Forgets the device: the next sample starts afresh, as the first one
    /// does (not counted in [`resets`](Self::resets)).
    pub fn clear(&mut self) {
        self.started = false;
        self.settled = false;
        self.skew = 0.0;
        self.frac = 0.0;
        self.anchor_h = 0;
        self.last_d = 0;
    }

    fn reinit(&mut self, d: i64, a: i64) -> Timestamp {
        self.resets += 1;
        self.start_epoch(d, a);
        Timestamp(a)
    }

    fn start_epoch(&mut self, d: i64, a: i64) {
        self.started = true;
        self.last_d = d;
        self.last_a = a;
        self.last_out = a;
        self.anchor_h = a;
        self.frac = 0.0;
        self.skew = 0.0;
        self.settled = false;
        self.have_fit = false;
        self.lag_since = None;
        self.restart_windows(d, a);
    }

    fn restart_windows(&mut self, d: i64, a: i64) {
        self.base_d = d;
        self.base_a = a;
        self.win_start = d;
        self.win_min = Point::default();
        self.win_key = 0.0;
        self.win_fitted = self.have_fit;
        self.fitted_windows = 0;
        self.ring_head = 0;
        self.ring_len = 0;
    }

    fn window_sample(&mut self, d: i64, a: i64) {
        let x = d as i128 - self.base_d as i128;
        let y = a as i128 - self.base_a as i128 - x;
        let pt = Point {
            x: x.clamp(-COORD_LIMIT, COORD_LIMIT) as i64,
            y: y.clamp(-COORD_LIMIT, COORD_LIMIT) as i64,
        };
        if d as i128 - self.win_start as i128 >= self.p.window_ns as i128 {
            self.push(self.win_min);
            if self.win_fitted {
                self.fitted_windows += 1;
            }
            self.win_start = d;
            if let Some(skew) = self.fit_skew() {
                self.skew = skew;
                self.have_fit = true;
            }
            self.win_fitted = self.have_fit;
            self.win_min = pt;
            self.win_key = pt.y as f64 - self.skew * pt.x as f64;
            // Settled once enough minima were chosen along a fitted drift:
            // the first ones, chosen along no drift at all, sit above the
            // line by a few microseconds when the clock drifts.
            if self.fitted_windows >= self.p.settle_windows {
                self.settled = true;
            }
        } else {
            let key = pt.y as f64 - self.skew * pt.x as f64;
            if key < self.win_key {
                self.win_min = pt;
                self.win_key = key;
            }
        }
    }

    fn push(&mut self, pt: Point) {
        let cap = self.p.windows;
        if self.ring_len < cap {
            self.ring[(self.ring_head + self.ring_len) % cap] = pt;
            self.ring_len += 1;
        } else {
            self.ring[self.ring_head] = pt;
            self.ring_head = (self.ring_head + 1) % cap;
        }
    }

    /// Slope of the lower hull of the window minima over their mean device
    /// time, as a skew clamped to `max_drift_ppm`.
    fn fit_skew(&self) -> Option<f64> {
        let n = self.ring_len;
        if n < 2 {
            return None;
        }
        let cap = self.p.windows;
        let mut hull = [Point::default(); MAX_WINDOWS];
        let mut h = 0;
        let mut sum_x: i128 = 0;
        for i in 0..n {
            let pt = self.ring[(self.ring_head + i) % cap];
            sum_x += pt.x as i128;
            if h > 0 && pt.x <= hull[h - 1].x {
                // Same device time (x never decreases within an epoch):
                // keep the lower.
                if pt.y >= hull[h - 1].y {
                    continue;
                }
                h -= 1;
            }
            while h >= 2 && cross(hull[h - 2], hull[h - 1], pt) <= 0 {
                h -= 1;
            }
            hull[h] = pt;
            h += 1;
        }
        if h < 2 {
            return None;
        }
        // The edge over the mean x (compared as x * n against the sum, so
        // exactly); at a vertex, the mean of the two edges' slopes.
        let n = n as i128;
        let slope = |i: usize| {
            let (p, q) = (hull[i], hull[i + 1]);
            (q.y as i128 - p.y as i128) as f64 / (q.x as i128 - p.x as i128) as f64
        };
        let i = (0..h - 1)
            .find(|&i| hull[i + 1].x as i128 * n >= sum_x)
            .unwrap_or(h - 2);
        let s = if hull[i + 1].x as i128 * n == sum_x && i + 2 < h {
            0.5 * (slope(i) + slope(i + 1))
        } else {
            slope(i)
        };
        let max = self.p.max_drift_ppm * 1e-6;
        Some(s.clamp(-max, max))
    }
}

/// Cross product of `a - o` and `b - o`: positive for a left turn.
fn cross(o: Point, a: Point, b: Point) -> i128 {
    (a.x as i128 - o.x as i128) * (b.y as i128 - o.y as i128)
        - (a.y as i128 - o.y as i128) * (b.x as i128 - o.x as i128)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::Rng;
    use proptest::prelude::*;

    const MS: i64 = 1_000_000;
    const US: i64 = 1_000;
    const S: i64 = 1_000_000_000;

    /// A device sampling at a fixed period of its own clock, which runs
    /// `rate` fast (device seconds per host second minus one).
    #[derive(Clone, Copy)]
    struct Device {
        rate: f64,
        period: i64,
        /// Device time of sample 0.
        d0: i64,
        /// Host time of sample 0's event.
        h0: i64,
        latency: i64,
    }

    impl Device {
        fn new(rate_ppm: f64, hz: i64) -> Self {
            Self {
                rate: rate_ppm * 1e-6,
                period: S / hz,
                d0: 1_234_567_890_123,
                h0: 987_654_321_000_000,
                latency: 3 * MS + 217 * US,
            }
        }

        /// Device time of sample `i`, and the host time the estimate should
        /// give it: the event's true host time plus the minimum latency.
        fn sample(&self, i: i64) -> (i64, i64) {
            let dd = i * self.period;
            let h = self.h0 + (dd as f64 / (1.0 + self.rate)).round() as i64;
            (self.d0 + dd, h + self.latency)
        }
    }

    fn exponential(rng: &mut Rng, mean: f64) -> f64 {
        -mean * (1.0 - rng.uniform()).ln()
    }

    /// Feeds samples and checks the invariants on every one; collects the
    /// error statistics after `settle_at` (host time relative to h0).
    struct Harness {
        cm: ClockMap,
        prev: Option<(i64, i64, i64, u64)>, // d, arrival, out, resets
        last_arrival: i64,
        settle_from: i64,
        max_err: i64,
        min_err: i64,
        sum_err: f64,
        n: u64,
        prev_err: Option<i64>,
        max_jitter: i64,
        sum_jitter2: f64,
        nj: u64,
    }

    impl Harness {
        fn new(settle_from: i64) -> Self {
            Self {
                cm: ClockMap::default(),
                prev: None,
                last_arrival: i64::MIN,
                settle_from,
                max_err: i64::MIN,
                min_err: i64::MAX,
                sum_err: 0.0,
                n: 0,
                prev_err: None,
                max_jitter: 0,
                sum_jitter2: 0.0,
                nj: 0,
            }
        }

        /// Arrival through a FIFO: never before the previous one.
        fn fifo(&mut self, arrival: i64) -> i64 {
            let a = arrival.max(self.last_arrival);
            self.last_arrival = a;
            a
        }

        /// Maps and checks; returns the error against `truth`.
        fn feed(&mut self, d: i64, a: i64, truth: i64) -> i64 {
            let out = check(&mut self.cm, &mut self.prev, d, a);
            let err = out - truth;
            if truth >= self.settle_from {
                self.max_err = self.max_err.max(err);
                self.min_err = self.min_err.min(err);
                self.sum_err += err as f64;
                self.n += 1;
                if let Some(pe) = self.prev_err {
                    // Mapped interval minus true interval.
                    let j = (err - pe).abs();
                    self.max_jitter = self.max_jitter.max(j);
                    self.sum_jitter2 += (j * j) as f64;
                    self.nj += 1;
                }
                self.prev_err = Some(err);
            } else {
                self.prev_err = None;
            }
            err
        }

        fn mean_err(&self) -> f64 {
            self.sum_err / self.n as f64
        }

        fn rms_jitter(&self) -> f64 {
            (self.sum_jitter2 / self.nj as f64).sqrt()
        }

        fn report(&self, name: &str) {
            eprintln!(
                "{name}: err [{:.3}, {:.3}] us, mean {:.3} us, interval jitter rms {:.1} ns max {:.3} us, drift {:.4} ppm, resets {}",
                self.min_err as f64 / 1e3,
                self.max_err as f64 / 1e3,
                self.mean_err() / 1e3,
                self.rms_jitter(),
                self.max_jitter as f64 / 1e3,
                self.cm.drift_ppm(),
                self.cm.resets()
            );
        }
    }

    /// Feeds one sample and asserts the output bounds: never after arrival,
    /// strictly increasing with the device time while the arrival allows.
    fn check(cm: &mut ClockMap, prev: &mut Option<(i64, i64, i64, u64)>, d: i64, a: i64) -> i64 {
        let out = cm.map(Timestamp(d), Timestamp(a)).0;
        assert!(out <= a, "output {out} after arrival {a}");
        if let Some((pd, _, po, pr)) = *prev
            && cm.resets() == pr
        {
            if d > pd && a > po {
                assert!(out > po, "not increasing: {po} then {out}");
            }
            if d >= pd && a >= po {
                assert!(out >= po, "went back: {po} then {out}");
            }
        }
        assert!(cm.drift_ppm().is_finite());
        *prev = Some((d, a, out, cm.resets()));
        out
    }

    /// Exponential delays of mean `mean_us`, FIFO; returns the harness.
    fn run(rate_ppm: f64, hz: i64, secs: i64, mean_us: f64, seed: u64) -> Harness {
        let dev = Device::new(rate_ppm, hz);
        let mut rng = Rng::new(seed);
        let mut hs = Harness::new(dev.h0 + dev.latency + 15 * S);
        for i in 0..secs * hz {
            let (d, truth) = dev.sample(i);
            let a = hs.fifo(truth + exponential(&mut rng, mean_us * 1e3).round() as i64);
            hs.feed(d, a, truth);
        }
        hs
    }

    #[test]
    fn zero_drift_400hz_exponential_100us() {
        // Errors from 15 s on (settled at 12 s). Measured: error 0.001 to
        // 2.06 us, mean 0.61 us; mapped interval minus true interval rms
        // 41 ns, max 1.78 us; drift within 0.0001 ppm.
        let hs = run(0.0, 400, 120, 100.0, 1);
        hs.report("0 ppm 400 Hz");
        assert!(hs.cm.is_settled());
        assert_eq!(hs.cm.resets(), 0);
        assert!(hs.min_err >= -1, "{}", hs.min_err);
        assert!(hs.max_err < 5 * US, "{}", hs.max_err);
        assert!(hs.mean_err() < 1.5e3);
        assert!(hs.rms_jitter() < 200.0, "{}", hs.rms_jitter());
        assert!(hs.max_jitter < 5 * US, "{}", hs.max_jitter);
        assert!(hs.cm.drift_ppm().abs() < 0.05, "{}", hs.cm.drift_ppm());
    }

    #[test]
    fn zero_drift_100hz_exponential_100us() {
        // The tracker's rate: four times the creep per sample, so about
        // twice the error of 400 Hz. Measured: error 0.002 to 3.69 us, mean
        // 1.25 us; interval error rms 111 ns, max 2.9 us (over 30 seeds
        // the worst error was 4.2 us: see many_seeds).
        let hs = run(0.0, 100, 120, 100.0, 2);
        hs.report("0 ppm 100 Hz");
        assert_eq!(hs.cm.resets(), 0);
        assert!(hs.min_err >= -1, "{}", hs.min_err);
        assert!(hs.max_err < 5 * US, "{}", hs.max_err);
        assert!(hs.rms_jitter() < 500.0, "{}", hs.rms_jitter());
        assert!(hs.cm.drift_ppm().abs() < 0.2, "{}", hs.cm.drift_ppm());
    }

    #[test]
    fn drift_plus_80_ppm_10_minutes_400hz() {
        // Measured, from 15 s to 10 min: error 0.000 to 2.24 us, mean
        // 0.64 us; interval error rms 40 ns, max 1.77 us; drift estimate
        // 79.9995 ppm.
        let hs = run(80.0, 400, 600, 100.0, 3);
        hs.report("+80 ppm");
        assert_eq!(hs.cm.resets(), 0);
        assert!(hs.min_err >= -US, "{}", hs.min_err);
        assert!(hs.max_err < 5 * US, "{}", hs.max_err);
        assert!(hs.max_jitter < 5 * US, "{}", hs.max_jitter);
        assert!(
            (hs.cm.drift_ppm() - 80.0).abs() < 2.0,
            "{}",
            hs.cm.drift_ppm()
        );
        assert!(
            (hs.cm.drift_ppm() - 80.0).abs() < 0.1,
            "{}",
            hs.cm.drift_ppm()
        );
    }

    #[test]
    fn drift_minus_80_ppm_10_minutes_400hz() {
        // Measured, from 15 s to 10 min: error 0.000 to 2.00 us, mean
        // 0.62 us; interval error rms 40 ns, max 1.86 us; drift estimate
        // -79.9999 ppm.
        let hs = run(-80.0, 400, 600, 100.0, 4);
        hs.report("-80 ppm");
        assert_eq!(hs.cm.resets(), 0);
        assert!(hs.min_err >= -US, "{}", hs.min_err);
        assert!(hs.max_err < 5 * US, "{}", hs.max_err);
        assert!(hs.max_jitter < 5 * US, "{}", hs.max_jitter);
        assert!(
            (hs.cm.drift_ppm() + 80.0).abs() < 0.1,
            "{}",
            hs.cm.drift_ppm()
        );
    }

    #[test]
    fn settling_takes_a_few_windows_and_errors_stay_small_before() {
        // Before the drift is known the creep is max_drift_ppm: the error
        // stays within tens of microseconds, and never goes negative.
        let dev = Device::new(95.0, 400);
        let mut rng = Rng::new(5);
        let mut hs = Harness::new(0);
        let mut worst: i64 = 0;
        let mut settled_at = None;
        for i in 0..20 * 400 {
            let (d, truth) = dev.sample(i);
            let a = hs.fifo(truth + exponential(&mut rng, 1e5).round() as i64);
            let err = hs.feed(d, a, truth);
            assert!(err >= -1, "{i}: {err}");
            if i >= 400 {
                worst = worst.max(err);
            }
            if settled_at.is_none() && hs.cm.is_settled() {
                settled_at = Some(i);
            }
        }
        eprintln!("settled at sample {settled_at:?}, worst error after 1 s {worst} ns");
        // Two 2 s windows before the first fit, then four along it.
        let at = settled_at.unwrap();
        assert!((12 * 400..=13 * 400).contains(&at), "{at}");
        assert!(worst < 50 * US, "{worst}");
    }

    #[test]
    fn burst_of_late_samples_does_not_move_the_estimate() {
        // Measured: across the burst the offset moves by 18.09 us, of which
        // the drift accounts for 18.5 us (0.4 us from the burst), and the
        // late samples themselves are stamped within 1.34 us.
        let dev = Device::new(37.0, 400);
        let mut rng = Rng::new(6);
        let mut hs = Harness::new(dev.h0 + 15 * S);
        let burst = 30 * 400..30 * 400 + 200;
        let mut before = 0;
        let mut worst_in_burst: i64 = 0;
        let mut prev_offset = 0;
        let mut max_offset_step: i64 = 0;
        for i in 0..60 * 400 {
            let (d, truth) = dev.sample(i);
            let mut q = exponential(&mut rng, 1e5).round() as i64;
            if burst.contains(&i) {
                q = (rng.range(20e6, 50e6)) as i64;
            }
            let a = hs.fifo(truth + q);
            let err = hs.feed(d, a, truth);
            let offset = hs.cm.offset_ns();
            if i == burst.start - 1 {
                before = offset;
                prev_offset = offset;
            }
            if burst.contains(&i) {
                worst_in_burst = worst_in_burst.max(err.abs());
            }
            if i >= burst.start && i < burst.end + 400 {
                // Drift over one sample is 37 ppm of 2.5 ms: about 93 ns.
                max_offset_step = max_offset_step.max((offset - prev_offset).abs());
                prev_offset = offset;
            }
            if i == burst.end {
                let moved = (offset - before).abs();
                eprintln!(
                    "burst: offset moved {moved} ns (drift 37 ppm over 0.5 s is 18.5 us), worst error in burst {worst_in_burst} ns"
                );
                // The drift alone moves the offset by 37 ppm of 0.5 s.
                let drift_part = (0.5e9 * 37e-6) as i64;
                assert!((moved - drift_part).abs() < 3 * US, "{moved}");
            }
        }
        hs.report("burst");
        assert_eq!(hs.cm.resets(), 0);
        assert!(worst_in_burst < 3 * US, "{worst_in_burst}");
        assert!(max_offset_step < 3 * US, "{max_offset_step}");
        assert!(hs.max_err < 5 * US, "{}", hs.max_err);
    }

    #[test]
    fn window_long_stall_does_not_bend_the_drift() {
        // Every sample of three whole windows 5-10 ms late: their minima lie
        // above the hull, so the drift does not move.
        let dev = Device::new(-42.0, 400);
        let mut rng = Rng::new(7);
        let mut hs = Harness::new(dev.h0 + 15 * S);
        let stall = 40 * 400..46 * 400;
        for i in 0..90 * 400 {
            let (d, truth) = dev.sample(i);
            let q = if stall.contains(&i) {
                rng.range(5e6, 10e6) as i64
            } else {
                exponential(&mut rng, 1e5).round() as i64
            };
            let a = hs.fifo(truth + q);
            hs.feed(d, a, truth);
            if i > 15 * 400 {
                assert!(
                    (hs.cm.drift_ppm() + 42.0).abs() < 0.5,
                    "{i}: {}",
                    hs.cm.drift_ppm()
                );
            }
        }
        hs.report("6 s late");
        assert_eq!(hs.cm.resets(), 0);
        // The creep lifts the estimate by 1 ppm of 6 s, 6 us at worst.
        assert!(hs.max_err < 15 * US, "{}", hs.max_err);
    }

    #[test]
    fn device_restart_reinitialises() {
        // The device time goes back to 0 after a power cycle of 3 s.
        let dev = Device::new(60.0, 400);
        let mut rng = Rng::new(8);
        let mut hs = Harness::new(i64::MAX);
        for i in 0..20 * 400 {
            let (d, truth) = dev.sample(i);
            let a = hs.fifo(truth + exponential(&mut rng, 1e5).round() as i64);
            hs.feed(d, a, truth);
        }
        assert_eq!(hs.cm.resets(), 0);
        let dev2 = Device {
            d0: 0,
            h0: dev.sample(20 * 400).1 - dev.latency + 3 * S,
            rate: -20e-6,
            ..dev
        };
        let mut errs = Vec::new();
        for i in 0..30 * 400 {
            let (d, truth) = dev2.sample(i);
            let a = hs.fifo(truth + exponential(&mut rng, 1e5).round() as i64);
            errs.push(hs.feed(d, a, truth));
        }
        eprintln!(
            "restart: first errors {:?} ns, last {} ns",
            &errs[..8],
            errs[errs.len() - 1]
        );
        assert_eq!(hs.cm.resets(), 1);
        // The first sample is its arrival; within a few samples the minimum
        // of their delays, tens of microseconds; settled as before.
        assert!(errs.iter().all(|&e| e >= -1));
        assert!(errs[0] <= 1_000 * US);
        assert!(errs[5..].iter().all(|&e| e < 100 * US), "{:?}", &errs[..40]);
        assert!(errs[400..].iter().all(|&e| e < 30 * US));
        assert!(errs[15 * 400..].iter().all(|&e| e < 5 * US));
        assert!(hs.cm.is_settled());
        assert!(
            (hs.cm.drift_ppm() + 20.0).abs() < 0.2,
            "{}",
            hs.cm.drift_ppm()
        );
    }

    #[test]
    fn forward_jump_beyond_the_limit_reinitialises() {
        let mut cm = ClockMap::default();
        let mut prev = None;
        let mut a = 10 * S;
        for i in 0..4000 {
            check(&mut cm, &mut prev, i * 2_500_000, a);
            a += 2_500_000;
        }
        // 6 s forward on the device, 2.5 ms on the host.
        let d = 4000 * 2_500_000 + 6 * S;
        assert_eq!(check(&mut cm, &mut prev, d, a), a);
        assert_eq!(cm.resets(), 1);
        assert!(!cm.is_settled());
        // Backwards by 1 ns also.
        check(&mut cm, &mut prev, d - 1, a + 2_500_000);
        assert_eq!(cm.resets(), 2);
    }

    #[test]
    fn smaller_forward_step_is_followed_at_once() {
        // The device time steps forward by 2 s (within the limit): the
        // estimate follows the lower arrivals at once, the drift stays.
        let dev = Device::new(25.0, 400);
        let mut rng = Rng::new(9);
        let mut hs = Harness::new(i64::MAX);
        let mut step = 0;
        for i in 0..60 * 400 {
            if i == 30 * 400 {
                step = 2 * S;
            }
            let (d, truth) = dev.sample(i);
            let a = hs.fifo(truth + exponential(&mut rng, 1e5).round() as i64);
            let out = truth + hs.feed(d + step, a, truth);
            if i >= 30 * 400 + 20 {
                assert!(
                    (0..100 * US).contains(&(out - truth)),
                    "{i}: {}",
                    out - truth
                );
            }
            if i > 40 * 400 {
                assert!((out - truth) < 5 * US, "{i}: {}", out - truth);
            }
            if i > 15 * 400 {
                assert!(
                    (hs.cm.drift_ppm() - 25.0).abs() < 0.5,
                    "{}",
                    hs.cm.drift_ppm()
                );
            }
        }
        assert_eq!(hs.cm.resets(), 0);
    }

    #[test]
    fn stall_backlog_does_not_reinitialise_but_a_stopped_clock_does() {
        let dev = Device::new(0.0, 400);
        let mut rng = Rng::new(10);
        let mut hs = Harness::new(i64::MAX);
        // A 1.5 s stall at 20 s: its backlog arrives at once.
        let (stall_start, stall_end) = (20 * 400, 20 * 400 + 600);
        let flush = dev.sample(stall_end).1;
        for i in 0..30 * 400 {
            let (d, truth) = dev.sample(i);
            let mut a = truth + exponential(&mut rng, 1e5).round() as i64;
            if (stall_start..stall_end).contains(&i) {
                a = flush;
            }
            let a = hs.fifo(a);
            let out = truth + hs.feed(d, a, truth);
            if i > 15 * 400 {
                // Backlog samples keep their true time.
                assert!((out - truth).abs() < 5 * US, "{i}: {}", out - truth);
            }
        }
        assert_eq!(hs.cm.resets(), 0);
        // Now the device clock stops: lag grows past 1 s, then persists.
        let (d_stuck, _) = dev.sample(30 * 400);
        let mut first_reset = None;
        for i in 30 * 400..40 * 400 {
            let (_, truth) = dev.sample(i);
            hs.feed(d_stuck, hs.last_arrival.max(truth), truth);
            if first_reset.is_none() && hs.cm.resets() == 1 {
                first_reset = Some(i - 30 * 400);
            }
        }
        // The stuck time is that of the first sample after the run: the lag
        // passes 1 s 401 samples later, and has lasted 1 s 400 after that.
        assert_eq!(first_reset, Some(801));
        assert!(hs.cm.resets() >= 4);
    }

    #[test]
    fn wildly_off_clocks_degrade_gracefully() {
        for rate_ppm in [-10_000.0, -1_000.0, 1_000.0, 10_000.0] {
            let dev = Device::new(rate_ppm, 200);
            let mut rng = Rng::new(11);
            let mut hs = Harness::new(i64::MAX);
            for i in 0..600 * 200 {
                let (d, truth) = dev.sample(i);
                let a = hs.fifo(truth + exponential(&mut rng, 1e5).round() as i64);
                hs.feed(d, a, truth);
            }
            assert!(hs.cm.drift_ppm().abs() <= 200.0 * 1.001);
            eprintln!("{rate_ppm} ppm: resets {}", hs.cm.resets());
            if rate_ppm < -5_000.0 {
                // Slow: the estimate falls behind until it re-initialises.
                assert!(hs.cm.resets() > 0);
            } else if rate_ppm > 0.0 {
                // Fast: every arrival is a new minimum, the output is the
                // arrival itself.
                assert_eq!(hs.cm.resets(), 0);
            }
        }
    }

    #[test]
    fn duplicate_device_times_and_batched_arrivals() {
        let mut cm = ClockMap::default();
        let mut prev = None;
        let mut outs = Vec::new();
        // Pairs of lines read together: the same arrival for both.
        for i in 0..2000i64 {
            let d = i * 5 * MS;
            let a = S + (i / 2) * 10 * MS + 7 * MS;
            outs.push(check(&mut cm, &mut prev, d, a));
            // A duplicate of every tenth line.
            if i % 10 == 0 {
                let o = check(&mut cm, &mut prev, d, a);
                assert_eq!(o, *outs.last().unwrap());
            }
        }
        // The first of a pair waited 5 ms for the second: the map takes the
        // second's arrival as the envelope and stamps the first 5 ms earlier.
        let n = outs.len();
        let gap = outs[n - 1] - outs[n - 2];
        assert!((gap - 5 * MS).abs() < 2 * US, "{gap}");
        assert_eq!(cm.resets(), 0);
    }

    #[test]
    fn deterministic() {
        let a = run(33.0, 400, 30, 150.0, 12);
        let b = run(33.0, 400, 30, 150.0, 12);
        assert_eq!(a.max_err, b.max_err);
        assert_eq!(a.sum_err, b.sum_err);
        assert_eq!(a.cm.offset_ns(), b.cm.offset_ns());
        assert_eq!(a.cm.drift_ppm().to_bits(), b.cm.drift_ppm().to_bits());
    }

    #[test]
    fn accessors() {
        let mut cm = ClockMap::default();
        assert_eq!(cm.offset_ns(), 0);
        assert_eq!(cm.drift_ppm(), 0.0);
        assert!(!cm.is_settled());
        assert_eq!(
            cm.map(Timestamp(5 * S), Timestamp(105 * S)),
            Timestamp(105 * S)
        );
        assert_eq!(cm.offset_ns(), 100 * S);
        cm.map(Timestamp(5 * S + MS), Timestamp(105 * S + MS + 20 * US));
        assert_eq!(cm.offset_ns(), 100 * S + 200);
        cm.clear();
        assert_eq!(cm.map(Timestamp(0), Timestamp(7)), Timestamp(7));
        assert_eq!(cm.resets(), 0);
        assert_eq!(cm.offset_ns(), 7);
    }

    #[test]
    fn params_are_sanitised() {
        let p = ClockMapParams {
            window_ns: -5,
            windows: 1000,
            settle_windows: 0,
            max_drift_ppm: f64::NAN,
            creep_ppm: f64::INFINITY,
            max_step_ns: -1,
            forward_jump_ns: i64::MIN,
            max_lag_ns: 0,
        };
        let cm = ClockMap::new(p);
        let q = cm.params();
        assert_eq!(q.window_ns, 1);
        assert_eq!(q.windows, MAX_WINDOWS);
        assert_eq!(q.settle_windows, 2);
        assert_eq!(q.max_drift_ppm, 200.0);
        assert_eq!(q.creep_ppm, 1.0);
        assert_eq!(q.max_step_ns, 0);
        assert_eq!(q.forward_jump_ns, 0);
        assert_eq!(q.max_lag_ns, 1);
        let mut cm = cm;
        let mut prev = None;
        for i in 0..1000 {
            check(&mut cm, &mut prev, i * 1000, i * 1001 + (i % 7) * 50);
        }
    }

    #[test]
    fn extreme_inputs_no_overflow() {
        let vals = [
            i64::MIN,
            i64::MIN + 1,
            -S,
            -1,
            0,
            1,
            S,
            i64::MAX / 2,
            i64::MAX - 1,
            i64::MAX,
        ];
        for &d0 in &vals {
            for &a0 in &vals {
                for &d1 in &vals {
                    for &a1 in &vals {
                        let mut cm = ClockMap::default();
                        let mut prev = None;
                        check(&mut cm, &mut prev, d0, a0);
                        check(&mut cm, &mut prev, d1, a1);
                        check(
                            &mut cm,
                            &mut prev,
                            d1.saturating_add(S),
                            a1.saturating_add(S),
                        );
                        check(&mut cm, &mut prev, d1.saturating_add(3 * S), a1);
                        let _ = cm.offset_ns();
                        assert!(cm.drift_ppm().is_finite());
                    }
                }
            }
        }
        // Long runs near the ends of the range, through window closes.
        for (d0, a0) in [
            (i64::MAX - 100 * S, i64::MIN),
            (i64::MIN, i64::MAX - 100 * S),
        ] {
            let mut cm = ClockMap::default();
            let mut prev = None;
            for i in 0..40_000 {
                check(
                    &mut cm,
                    &mut prev,
                    d0 + i * 2_500_000,
                    a0.saturating_add(i * 2_500_000),
                );
            }
            assert!(cm.drift_ppm().is_finite());
        }
    }

    #[test]
    fn hull_fit_ignores_points_above_it() {
        let mut cm = ClockMap::default();
        // A line of slope 50e-6 with every other point lifted.
        for j in 0..MAX_WINDOWS as i64 {
            let x = j * 2 * S;
            let lift = if j % 2 == 1 { 3 * MS } else { 0 };
            cm.push(Point {
                x,
                y: (x as f64 * 50e-6) as i64 + lift,
            });
        }
        let k = cm.fit_skew().unwrap();
        assert!((k - 50e-6).abs() < 1e-12, "{k}");
        // Equal x keeps the lower point.
        let mut cm = ClockMap::default();
        for (x, y) in [(0, 0), (S, 500), (S, 100), (2 * S, 200)] {
            cm.push(Point { x, y });
        }
        assert!((cm.fit_skew().unwrap() - 100e-9).abs() < 1e-15);
    }

    #[test]
    fn many_seeds() {
        // Worst over 12 seeds of 2 minutes each, errors after 15 s.
        // Measured: 400 Hz error 0 to 2.31 us, 100 Hz 0.001 to 3.81 us.
        for (hz, bound) in [(400, 5 * US), (100, 6 * US)] {
            let (mut lo, mut hi) = (i64::MAX, i64::MIN);
            for seed in 100..112 {
                let rate = (seed as f64 - 106.0) * 15.0;
                let hs = run(rate, hz, 120, 100.0, seed);
                assert_eq!(hs.cm.resets(), 0);
                assert!((hs.cm.drift_ppm() - rate).abs() < 0.05);
                lo = lo.min(hs.min_err);
                hi = hi.max(hs.max_err);
            }
            eprintln!("{hz} Hz, 12 seeds: error [{lo}, {hi}] ns");
            assert!(lo >= -1 && hi < bound, "{hz} Hz: [{lo}, {hi}]");
        }
    }

    #[test]
    fn loaded_machine() {
        // Delays of mean 100 us, plus 1-10 ms on 3% of the samples, and a
        // second run with delays of mean 1 ms throughout (ten times the
        // usual). Measured: error 0 to 1.96 us; and, with 1 ms, -1.24 to
        // 6.78 us over 30 seeds (the first fits are a little off, by more
        // than the creep, so the estimate can run early by about 1 us).
        let dev = Device::new(-65.0, 400);
        let mut rng = Rng::new(13);
        let mut hs = Harness::new(dev.h0 + 15 * S);
        for i in 0..300 * 400 {
            let (d, truth) = dev.sample(i);
            let mut q = exponential(&mut rng, 1e5);
            if rng.uniform() < 0.03 {
                q += rng.range(1e6, 10e6);
            }
            let a = hs.fifo(truth + q.round() as i64);
            hs.feed(d, a, truth);
        }
        hs.report("loaded");
        assert_eq!(hs.cm.resets(), 0);
        assert!(hs.min_err >= -1 && hs.max_err < 5 * US);
        assert!((hs.cm.drift_ppm() + 65.0).abs() < 0.05);
        let (mut lo, mut hi) = (i64::MAX, i64::MIN);
        for seed in 100..130 {
            let hs = run(50.0, 400, 120, 1000.0, seed);
            assert_eq!(hs.cm.resets(), 0);
            lo = lo.min(hs.min_err);
            hi = hi.max(hs.max_err);
        }
        eprintln!("mean 1 ms, 30 seeds: error [{lo}, {hi}] ns");
        assert!(lo > -3 * US && hi < 15 * US, "[{lo}, {hi}]");
    }

    fn delay() -> impl Strategy<Value = i64> {
        prop_oneof![
            6 => 0i64..300_000,
            2 => 0i64..5_000_000,
            1 => 0i64..60_000_000,
            1 => 0i64..2_000_000_000,
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        /// Any delays, any drift within range, FIFO or not: never panics,
        /// never after arrival, increasing with the device time.
        #[test]
        fn arbitrary_delays(
            delays in prop::collection::vec(delay(), 1..600),
            period in 100_000i64..50_000_000,
            rate_ppm in -150.0f64..150.0,
            fifo in any::<bool>(),
            gaps in prop::collection::vec(0usize..600, 0..3),
        ) {
            let dev = Device { period, ..Device::new(rate_ppm, 1) };
            let mut cm = ClockMap::default();
            let mut prev = None;
            let mut last_a = i64::MIN;
            let mut skip = 0;
            for (i, q) in delays.iter().enumerate() {
                if gaps.contains(&i) {
                    skip += 1000;
                }
                let (d, truth) = dev.sample(i as i64 + skip);
                let mut a = truth + q;
                if fifo {
                    a = a.max(last_a);
                }
                last_a = a;
                let out = check(&mut cm, &mut prev, d, a);
                prop_assert!(out <= a);
            }
        }

        /// Arbitrary pairs of i64: no panic, never after arrival.
        #[test]
        fn arbitrary_pairs(pairs in prop::collection::vec((any::<i64>(), any::<i64>()), 1..200)) {
            let mut cm = ClockMap::default();
            let mut prev = None;
            for (d, a) in pairs {
                let out = check(&mut cm, &mut prev, d, a);
                prop_assert!(out <= a);
            }
        }

        /// Slowly increasing device times with arbitrary small steps and
        /// arrivals: the same bounds.
        #[test]
        fn arbitrary_steps(steps in prop::collection::vec((0i64..20_000_000, -1_000_000i64..30_000_000), 1..500)) {
            let mut cm = ClockMap::default();
            let mut prev = None;
            let (mut d, mut a) = (0i64, 0i64);
            for (sd, sa) in steps {
                d += sd;
                a += sa;
                let out = check(&mut cm, &mut prev, d, a);
                prop_assert!(out <= a);
            }
        }
    }
}

/// Time stamps for a device without a clock of its own (WIT-motion).
///
/// The device sends one sample per period of its crystal, and each
/// arrives late by the pipeline's latency plus a delay that is never
/// negative (USB frames, the adapter's latency timer, the reader's own
/// scheduling), so the samples of one period may come in one read, in
/// several, or late after a stall. Two regimes:
///
/// - Until the rate is known: stamped on arrival, and the samples of one
///   read, which the device sent one period apart, are spread back from
///   the arrival by the estimated period (the mean over the last
///   [`ArrivalStamper::WINDOW`] reads: time between their arrivals over
///   the samples they brought, so one late read does not move it much).
/// - Once that mean is within 0.5 % of one of the device's standard rates
///   ([`STANDARD_RATES_HZ`], WIT-motion's return rates) over at least half
///   a second: the sample count at that exact period becomes the device's
///   clock, and [`ClockMap`] maps it onto the host's along the earliest
///   arrivals, as for a device with a clock. A sample late by any amount
///   (up to [`ArrivalStamper::RESYNC_NS`]) then gets the time it was sent,
///   whether it came alone, with others or split over reads; the crystal's
///   rate error is the map's drift. A lost sample shows as the next one
///   arriving a period early, which the map follows at once. A silence
///   longer than the samples that end it account for, by more than
///   [`ArrivalStamper::RESYNC_NS`] (the device paused, or many samples
///   were lost), moves the count on by the periods that passed, so the
///   clock stays with the host's.
///
/// Stamps never go backwards (each at least 1 us after the one before)
/// and are never later than the arrival.
#[derive(Debug, Clone)]
pub struct ArrivalStamper {
    /// (arrival, samples up to and including this read), oldest first.
    reads: [(i64, u64); Self::WINDOW],
    len: usize,
    head: usize,
    samples: u64,
    last: Option<Timestamp>,
    /// Once the rate is known: its exact period, ns, the samples counted
    /// since, and the map of that count onto the host clock.
    counting: Option<Counting>,
    /// The count was given up on (its map re-initialised, or its drift at
    /// the limit: the rate is not the standard one it looked like); until
    /// [`ArrivalStamper::clear`], stamped on arrival.
    no_lock: bool,
}

#[derive(Debug, Clone)]
struct Counting {
    period_ns: i64,
    count: i64,
    last_arrival: i64,
    map: ClockMap,
    /// The least lag of an arrival behind its stamp over the current run
    /// of [`ArrivalStamper::LOST_CHECK_SAMPLES`] samples, and when that
    /// run began: a run in which no sample came within half a period of
    /// its stamp means the count fell behind (samples were lost).
    lag_min: i64,
    lag_samples: u32,
    lag_from: i64,
}

impl Counting {
    fn new(period_ns: i64, arrival: i64) -> Self {
        Self {
            period_ns,
            count: 0,
            last_arrival: arrival,
            map: ClockMap::new(ClockMapParams {
                // A count at the wrong rate (or one that lost its place)
                // lags the arrivals for good: give up on it soon.
                max_lag_ns: ArrivalStamper::RESYNC_NS * 2,
                ..ClockMapParams::default()
            }),
            lag_min: i64::MAX,
            lag_samples: 0,
            lag_from: arrival,
        }
    }

    /// Notes the lag of one sample; moves the count on by the periods
    /// every sample of a long enough run was late by.
    fn check_lag(&mut self, arrival: i64, stamp: i64) {
        self.lag_min = self.lag_min.min(arrival.saturating_sub(stamp));
        self.lag_samples += 1;
        if self.lag_samples < ArrivalStamper::LOST_CHECK_SAMPLES
            || arrival.saturating_sub(self.lag_from) < ArrivalStamper::LOST_CHECK_NS
        {
            return;
        }
        if self.lag_min > self.period_ns / 2 {
            let lost = (self.lag_min + self.period_ns / 2) / self.period_ns;
            self.count = self.count.saturating_add(lost);
        }
        self.lag_min = i64::MAX;
        self.lag_samples = 0;
        self.lag_from = arrival;
    }
}

/// The sample rates the count is locked to (WIT-motion's return rates,
/// which also cover the common rates of other devices), Hz.
pub const STANDARD_RATES_HZ: [f64; 14] = [
    0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 125.0, 200.0, 250.0, 500.0, 1000.0,
];

impl Default for ArrivalStamper {
    fn default() -> Self {
        Self {
            reads: [(0, 0); Self::WINDOW],
            len: 0,
            head: 0,
            samples: 0,
            last: None,
            counting: None,
            no_lock: false,
        }
    }
}

impl ArrivalStamper {
    pub const WINDOW: usize = 64;
    /// Periods outside this are not a sample rate (a device restarted,
    /// the daemon was suspended): no spreading then.
    const MIN_PERIOD_NS: i64 = 200_000;
    const MAX_PERIOD_NS: i64 = 200_000_000;
    /// The mean period must hold over this much time to lock the rate.
    const LOCK_SPAN_NS: i64 = 500_000_000;
    /// A silence this much longer than its samples account for moves the
    /// count on (longer than any reader or USB delay, shorter than the
    /// tracker's and the daemon's own silence rules).
    pub const RESYNC_NS: i64 = 100_000_000;
    /// A run of this many samples, over at least [`Self::LOST_CHECK_NS`],
    /// none of which arrived within half a period of its stamp, moves the
    /// count on (samples were lost: a damaged burst).
    pub const LOST_CHECK_SAMPLES: u32 = 20;
    pub const LOST_CHECK_NS: i64 = 150_000_000;
    /// Reads closer than this to the newest one in the period window are
    /// not added to it, so that its 64 reads span at least 1.28 s.
    const MIN_READ_SPACING_NS: i64 = 20_000_000;

    /// The estimated sample period, ns, once two reads were seen (the
    /// exact one of the standard rate once locked).
    pub fn period_ns(&self) -> Option<i64> {
        if let Some(c) = &self.counting {
            return Some(c.period_ns);
        }
        self.mean_period_ns()
    }

    /// The sample rate the count is locked to, Hz, if it is.
    pub fn locked_rate_hz(&self) -> Option<f64> {
        self.counting.as_ref().map(|c| 1e9 / c.period_ns as f64)
    }

    fn mean_period_ns(&self) -> Option<i64> {
        if self.len < 2 {
            return None;
        }
        let oldest = self.reads[(self.head + Self::WINDOW - self.len) % Self::WINDOW];
        let newest = self.reads[(self.head + Self::WINDOW - 1) % Self::WINDOW];
        let samples = newest.1.saturating_sub(oldest.1);
        if samples == 0 {
            return None;
        }
        let p = (newest.0 - oldest.0) / samples as i64;
        (Self::MIN_PERIOD_NS..=Self::MAX_PERIOD_NS)
            .contains(&p)
            .then_some(p)
    }

    /// The standard rate's period, ns, when the mean over a full window
    /// spanning at least [`Self::LOCK_SPAN_NS`] is within 1 % of one.
    fn standard_period_ns(&self) -> Option<i64> {
        if self.len < Self::WINDOW {
            return None;
        }
        let oldest = self.reads[self.head];
        let newest = self.reads[(self.head + Self::WINDOW - 1) % Self::WINDOW];
        if newest.0 - oldest.0 < Self::LOCK_SPAN_NS {
            return None;
        }
        let rate = 1e9 / self.mean_period_ns()? as f64;
        STANDARD_RATES_HZ
            .iter()
            .find(|&&r| (rate / r - 1.0).abs() < 0.005)
            .map(|&r| (1e9 / r).round() as i64)
    }

    /// Stamps `n` samples that arrived together at `arrival` (minus the
    /// source's latency already): `f(k, t)` for k = 0..n, in order.
    pub fn stamp(&mut self, arrival: Timestamp, n: usize, mut f: impl FnMut(usize, Timestamp)) {
        if n == 0 {
            return;
        }
        // The period of the reads before this one: a burst must not
        // shorten the period it is spread by.
        let period = self.mean_period_ns().unwrap_or(0);
        self.samples += n as u64;
        let newest = self.reads[(self.head + Self::WINDOW - 1) % Self::WINDOW].0;
        if self.len < 2 || arrival.0.saturating_sub(newest) >= Self::MIN_READ_SPACING_NS {
            self.reads[self.head] = (arrival.0, self.samples);
            self.head = (self.head + 1) % Self::WINDOW;
            self.len = (self.len + 1).min(Self::WINDOW);
        }
        if let Some(c) = &self.counting {
            let m = &c.map;
            let at_limit = m.is_settled() && m.drift_ppm().abs() >= 0.95 * m.params().max_drift_ppm;
            if m.resets() > 0 || at_limit {
                self.counting = None;
                self.no_lock = true;
            }
        }
        if self.counting.is_none()
            && !self.no_lock
            && let Some(period_ns) = self.standard_period_ns()
        {
            self.counting = Some(Counting::new(period_ns, arrival.0));
        }
        for k in 0..n {
            let mut t = match &mut self.counting {
                Some(c) => {
                    if k == 0 {
                        // Time the samples of this read do not account for.
                        let unaccounted = arrival
                            .0
                            .saturating_sub(c.last_arrival)
                            .saturating_sub(c.period_ns.saturating_mul(n as i64));
                        if unaccounted > Self::RESYNC_NS {
                            c.count = c
                                .count
                                .saturating_add((unaccounted + c.period_ns / 2) / c.period_ns);
                        }
                        c.last_arrival = arrival.0;
                    }
                    c.count = c.count.saturating_add(1);
                    let device_t = Timestamp(c.count.saturating_mul(c.period_ns));
                    let t = c.map.map(device_t, arrival);
                    c.check_lag(arrival.0, t.0);
                    t
                }
                None => {
                    let back = period.saturating_mul((n - 1 - k) as i64);
                    Timestamp(arrival.0.saturating_sub(back))
                }
            };
            if let Some(p) = self.last
                && t.0 <= p.0
            {
                t = Timestamp(p.0 + 1_000);
            }
            self.last = Some(t);
            f(k, t);
        }
    }

    /// Forgets the history (the device went away; it may come back at
    /// another rate).
    pub fn clear(&mut self) {
        *self = Self {
            last: self.last,
            ..Self::default()
        };
    }
}

#[cfg(test)]
mod arrival_tests {
    use super::*;

    fn stamps(st: &mut ArrivalStamper, arrival_ns: i64, n: usize) -> Vec<i64> {
        let mut out = Vec::new();
        st.stamp(Timestamp(arrival_ns), n, |_, t| out.push(t.0));
        out
    }

    #[test]
    fn a_burst_after_a_stall_is_spread_back_by_the_period() {
        let mut st = ArrivalStamper::default();
        // 100 reads of one sample, 5 ms apart.
        for i in 0..100 {
            assert_eq!(stamps(&mut st, i * 5_000_000, 1), vec![i * 5_000_000]);
        }
        assert_eq!(st.period_ns(), Some(5_000_000));
        // A 20 ms stall: four samples in one read at 520 ms.
        let t = stamps(&mut st, 520_000_000, 4);
        assert_eq!(t, vec![505_000_000, 510_000_000, 515_000_000, 520_000_000]);
        // The period barely moves.
        let p = st.period_ns().unwrap();
        assert!((p - 5_000_000).abs() < 100_000, "{p}");
    }

    #[test]
    fn stamps_never_go_back_and_never_pass_the_arrival() {
        let mut st = ArrivalStamper::default();
        for i in 0..10 {
            stamps(&mut st, i * 5_000_000, 1);
        }
        // A burst bigger than the time since the last read allows: the
        // first ones are pushed after the previous stamp.
        let t = stamps(&mut st, 46_000_000, 5);
        assert!(t.windows(2).all(|w| w[1] > w[0]), "{t:?}");
        assert!(
            t[0] > 45_000_000 && *t.last().unwrap() == 46_000_000,
            "{t:?}"
        );
        // Without a period (first read), the samples share the arrival,
        // 1 us apart.
        let mut fresh = ArrivalStamper::default();
        assert_eq!(
            stamps(&mut fresh, 1_000_000, 3),
            vec![1_000_000, 1_001_000, 1_002_000]
        );
    }

    /// Deterministic delays: mostly under a millisecond, some of
    /// several, a few of tens (a stalled reader or writer).
    fn delay_ns(i: u64) -> i64 {
        let x = (i.wrapping_mul(0x9e37_79b9_7f4a_7c15) >> 11) as f64 / (1u64 << 53) as f64;
        let y = ((i ^ 0x5bd1_e995).wrapping_mul(0xc2b2_ae3d_27d4_eb4f) >> 11) as f64
            / (1u64 << 53) as f64;
        let ms = if x < 0.90 {
            y
        } else if x < 0.99 {
            1.0 + 9.0 * y
        } else {
            10.0 + 50.0 * y
        };
        (ms * 1e6) as i64
    }

    /// Plays samples sent every `period` with latency `lat` and
    /// `delay_ns(i)` on top; a sample whose arrival is not after the one
    /// before joins its read. Returns (true send time + lat, stamp).
    fn play(st: &mut ArrivalStamper, period: i64, n: u64, skip: &[u64]) -> Vec<(i64, i64)> {
        let lat = 300_000;
        let sent: Vec<(u64, i64)> = (0..n)
            .filter(|i| !skip.contains(i))
            .map(|i| (i, i as i64 * period))
            .collect();
        // Arrivals: in order (a serial line), so a late one holds up the
        // ones behind it.
        let mut arrivals = Vec::new();
        let mut prev = i64::MIN;
        for &(i, t) in &sent {
            let a = (t + lat + delay_ns(i)).max(prev);
            arrivals.push(a);
            prev = a;
        }
        let mut out = Vec::new();
        let mut k = 0;
        while k < sent.len() {
            let mut m = 1;
            while k + m < sent.len() && arrivals[k + m] == arrivals[k] {
                m += 1;
            }
            let got = stamps(st, arrivals[k + m - 1], m);
            for (j, t) in got.into_iter().enumerate() {
                out.push((sent[k + j].1 + lat, t));
            }
            k += m;
        }
        out
    }

    fn worst_after(v: &[(i64, i64)], from_ns: i64) -> f64 {
        v.iter()
            .filter(|(truth, _)| *truth >= from_ns)
            .map(|(truth, t)| (t - truth).abs() as f64 * 1e-6)
            .fold(0.0, f64::max)
    }

    #[test]
    fn at_a_standard_rate_delays_do_not_reach_the_stamps() {
        let mut st = ArrivalStamper::default();
        let v = play(&mut st, 5_000_000, 12_000, &[]);
        assert_eq!(st.locked_rate_hz(), Some(200.0));
        // Before the lock (and in the first windows): stamped on arrival,
        // late by up to the delays. After: the send time plus latency.
        let after = worst_after(&v, 15_000_000_000);
        // What stamping on arrival would have given there.
        let worst_delay = (3000..12_000).map(delay_ns).max().unwrap() as f64 * 1e-6;
        println!(
            "worst stamp error after 15 s: {after:.3} ms (arrivals up to {worst_delay:.1} ms late)"
        );
        assert!(worst_delay > 50.0, "{worst_delay}");
        assert!(after < 0.2, "{after} ms");
    }

    #[test]
    fn a_late_sample_split_from_its_burst_gets_the_time_it_was_sent() {
        let mut st = ArrivalStamper::default();
        let period = 10_000_000;
        let lat = 300_000;
        for i in 0..2000 {
            stamps(&mut st, i * period + lat, 1);
        }
        assert_eq!(st.locked_rate_hz(), Some(100.0));
        // A 40 ms stall: sample 2000 alone 40 ms late, the next three one
        // by one right after it, then on time again.
        let mut got = Vec::new();
        for (i, a) in [
            (2000, 40_000_000),
            (2001, 30_010_000),
            (2002, 20_020_000),
            (2003, 10_030_000),
            (2004, 0),
        ] {
            got.push(stamps(&mut st, i * period + lat + a, 1)[0] - (i * period + lat));
        }
        assert!(got.iter().all(|e| e.abs() < 50_000), "errors, ns: {got:?}");
    }

    #[test]
    fn a_lost_sample_and_a_pause_keep_the_count_with_the_host() {
        let mut st = ArrivalStamper::default();
        // Sample 1500 never arrives (its burst was damaged); after 3000
        // the device pauses for 2 s, then goes on.
        let period = 10_000_000;
        let mut v = play(&mut st, period, 3000, &[1500]);
        let resume = 3000 * period + 2_000_000_000;
        let mut after = Vec::new();
        for i in 0..1000i64 {
            let truth = resume + i * period + 300_000;
            let t = stamps(&mut st, truth + delay_ns(i as u64 + 7), 1)[0];
            after.push((truth, t));
        }
        v.extend(after.iter().copied());
        // Stamps are a period early until the run of late samples shows
        // the count behind (at most two runs of 20 samples, 0.15 s).
        let lost = worst_after(&v[1545..1700], 0);
        // Just after the pause the map has only the resumed arrivals.
        let paused = worst_after(&after[100..], 0);
        println!("after the lost sample {lost:.3} ms, after the pause {paused:.3} ms");
        assert!(lost < 1.0, "{lost} ms");
        assert!(paused < 1.0, "{paused} ms");
        // Never earlier than sent, never in the past by the pause.
        assert!(
            after
                .iter()
                .all(|(truth, t)| (t - truth).abs() < 61_000_000)
        );
    }

    #[test]
    fn a_rate_near_a_standard_one_stays_within_a_period() {
        // 100.3 Hz locks to 100 Hz: the count falls behind by a sample
        // every 3.3 s, and the lost-sample rule catches it up; the stamps
        // stay within a period of the send time, never after the arrival.
        let mut st = ArrivalStamper::default();
        let period = 9_970_090;
        let lat = 300_000;
        let mut worst: f64 = 0.0;
        for i in 0..6000i64 {
            let truth = i * period + lat;
            let arrival = truth + delay_ns(i as u64) / 10;
            let t = stamps(&mut st, arrival, 1)[0];
            assert!(t <= arrival);
            if i > 1000 {
                worst = worst.max((t - truth).abs() as f64 * 1e-6);
            }
        }
        println!("100.3 Hz: worst stamp error {worst:.3} ms");
        assert!(worst < 10.0, "{worst} ms");
    }

    #[test]
    fn a_rate_that_is_not_standard_is_stamped_on_arrival() {
        let mut st = ArrivalStamper::default();
        let period = 7_299_270; // 137 Hz
        for i in 0..500 {
            assert_eq!(stamps(&mut st, i * period, 1), vec![i * period]);
        }
        assert_eq!(st.locked_rate_hz(), None);
    }

    #[test]
    fn an_absurd_period_is_not_used() {
        let mut st = ArrivalStamper::default();
        stamps(&mut st, 0, 1);
        stamps(&mut st, 10_000_000_000, 1);
        assert_eq!(st.period_ns(), None);
        assert_eq!(
            stamps(&mut st, 10_000_000_100, 2),
            vec![10_000_000_100, 10_000_001_100]
        );
    }
}
