//! What goes out while the AHRS is silent: the daemon keeps its stream at
//! `output.rate_hz` on a timer (`docs/udp-output.md`, "The live stream"),
//! and this policy decides each of those estimates.
//!
//! The rules, each a unit test below:
//!
//! - a fix no older than `tracker.timeout_ms`, with an attitude known from
//!   an earlier sample, goes out as mode 1: the fix's position, the
//!   tracker's noise model as sigma, the last attitude, and the velocity by
//!   differencing the last two fixes (zero without a usable pair);
//! - its time is the fix's time less the estimated time offset (the fix saw
//!   the reflector that much before its stamp);
//! - a fix older than the timeout is never mode 1, nor is a fix before any
//!   attitude is known: mode 0 at the timer's tick, zeros and infinite
//!   sigma;
//! - a `lost` report ends mode 1 at once;
//! - a fix the engine would refuse (not finite, beyond
//!   [`MAX_FIX_RANGE_M`]) is never used;
//! - mode 0 carries the time since the last fix onwards from the last
//!   fused state.
//!
//! Pure, like the engine: the caller gives the times.

use nalgebra::{Matrix3, Vector3};

use crate::engine::{EngineConfig, MAX_FIX_RANGE_M};
use crate::fused::{FusedState, Mode};
use crate::samples::TrackerReport;
use crate::time::Timestamp;

/// The fixes seen while the AHRS may be silent, and the rules for what
/// the timer sends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AhrsSilentPolicy {
    tracker_timeout_ns: i64,
    tracker_noise_m: f64,
    tracker_noise_per_m: f64,
    /// The newest fix and the one before, while the beam is seen.
    fix: Option<TrackerReport>,
    previous_fix: Option<TrackerReport>,
}

impl AhrsSilentPolicy {
    /// The policy for `cfg`'s tracker timeout and noise model.
    pub fn new(cfg: &EngineConfig) -> Self {
        Self {
            tracker_timeout_ns: cfg.tracker_timeout_ns,
            tracker_noise_m: cfg.tracker_noise_m,
            tracker_noise_per_m: cfg.tracker_noise_per_m,
            fix: None,
            previous_fix: None,
        }
    }

    /// Takes every tracker report as it arrives: a fix becomes the newest,
    /// a `lost` report forgets both. Returns whether the report was kept
    /// (a fix the engine would refuse is not).
    pub fn on_report(&mut self, report: TrackerReport) -> bool {
        match report.position {
            Some(p) if !p.iter().all(|x| x.is_finite()) || p.norm() > MAX_FIX_RANGE_M => false,
            Some(_) => {
                self.previous_fix = self.fix;
                self.fix = Some(report);
                true
            }
            None => {
                self.fix = None;
                self.previous_fix = None;
                true
            }
        }
    }

    /// The estimate at `now` while the AHRS is silent. `tick` is the
    /// timer's scheduled time (the estimate's time in mode 0), `last` the
    /// last fused state (from the last AHRS sample or a rewind), and
    /// `time_offset_s` the engine's estimated tracker time offset.
    pub fn estimate(
        &self,
        now: Timestamp,
        tick: Timestamp,
        last: Option<&FusedState>,
        time_offset_s: Option<f64>,
    ) -> FusedState {
        let fresh = self
            .fix
            .filter(|f| now.0 - f.t.0 <= self.tracker_timeout_ns && last.is_some());
        if let (Some(fix), Some(z), Some(last)) = (fresh, fresh.and_then(|f| f.position), last) {
            let sigma = self.tracker_noise_m + self.tracker_noise_per_m * z.norm();
            let offset_ns = time_offset_s.map_or(0, |tau| (tau * 1e9).round() as i64);
            return FusedState {
                t: Timestamp(fix.t.0.saturating_sub(offset_ns)),
                mode: Mode::Tracker,
                position: z,
                velocity: self.velocity(fix, z),
                sigma: Vector3::repeat(sigma),
                c_b_n: last.c_b_n,
                since_fix_ns: Some(0),
                reacquired_jump_m: None,
            };
        }
        FusedState {
            t: tick,
            mode: Mode::Invalid,
            position: Vector3::zeros(),
            velocity: Vector3::zeros(),
            sigma: Vector3::repeat(f64::INFINITY),
            c_b_n: Matrix3::identity(),
            since_fix_ns: last.and_then(|s| s.since_fix_ns.map(|a| a + (tick.0 - s.t.0))),
            reacquired_jump_m: None,
        }
    }

    /// The difference of the last two fixes, if the earlier one is before
    /// the newest and no more than the timeout before it; else zero.
    fn velocity(&self, fix: TrackerReport, z: Vector3<f64>) -> Vector3<f64> {
        match self.previous_fix {
            Some(TrackerReport {
                t,
                position: Some(p),
            }) if fix.t.0 > t.0 && fix.t.0 - t.0 <= self.tracker_timeout_ns => {
                (z - p) / fix.t.secs_since(t)
            }
            _ => Vector3::zeros(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::tests::test_config;

    const MS: i64 = 1_000_000;

    fn fix(t_ms: i64, x: f64) -> TrackerReport {
        TrackerReport {
            t: Timestamp(t_ms * MS),
            position: Some(Vector3::new(x, 2.0, 0.5)),
        }
    }

    fn lost(t_ms: i64) -> TrackerReport {
        TrackerReport {
            t: Timestamp(t_ms * MS),
            position: None,
        }
    }

    /// The last fused state: at 1 s, turned 90 degrees, 40 ms since a fix.
    fn last_state() -> FusedState {
        FusedState {
            t: Timestamp(1_000 * MS),
            mode: Mode::Tracker,
            position: Vector3::new(1.0, 2.0, 0.5),
            velocity: Vector3::zeros(),
            sigma: Vector3::repeat(1e-5),
            c_b_n: Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0),
            since_fix_ns: Some(40 * MS),
            reacquired_jump_m: None,
        }
    }

    fn policy() -> AhrsSilentPolicy {
        AhrsSilentPolicy::new(&test_config())
    }

    fn at(ms: i64) -> Timestamp {
        Timestamp(ms * MS)
    }

    fn assert_invalid(s: &FusedState, tick: Timestamp) {
        assert_eq!(s.mode, Mode::Invalid);
        assert_eq!(s.t, tick);
        assert_eq!(s.position, Vector3::zeros());
        assert_eq!(s.velocity, Vector3::zeros());
        assert!(s.sigma.iter().all(|x| *x == f64::INFINITY));
        assert_eq!(s.c_b_n, Matrix3::identity());
    }

    #[test]
    fn a_fresh_fix_goes_out_as_mode_1_with_the_last_attitude() {
        let cfg = test_config();
        let mut p = policy();
        assert!(p.on_report(fix(1_100, 1.0)));
        let s = p.estimate(at(1_120), at(1_120), Some(&last_state()), None);
        assert_eq!(s.mode, Mode::Tracker);
        assert_eq!(s.t, at(1_100));
        assert_eq!(s.position, Vector3::new(1.0, 2.0, 0.5));
        assert_eq!(s.c_b_n, last_state().c_b_n);
        assert_eq!(s.since_fix_ns, Some(0));
        let range = Vector3::new(1.0, 2.0, 0.5).norm();
        let sigma = cfg.tracker_noise_m + cfg.tracker_noise_per_m * range;
        assert_eq!(s.sigma, Vector3::repeat(sigma));
        // One fix: no velocity by differencing.
        assert_eq!(s.velocity, Vector3::zeros());
    }

    #[test]
    fn velocity_is_the_difference_of_the_last_two_fixes() {
        let mut p = policy();
        p.on_report(fix(1_090, 1.0));
        p.on_report(fix(1_100, 1.005));
        let s = p.estimate(at(1_110), at(1_110), Some(&last_state()), None);
        assert!(
            (s.velocity - Vector3::new(0.5, 0.0, 0.0)).norm() < 1e-9,
            "{}",
            s.velocity
        );
    }

    #[test]
    fn no_velocity_from_a_pair_too_far_apart_or_out_of_order() {
        let timeout_ms = test_config().tracker_timeout_ns / MS;
        let mut p = policy();
        p.on_report(fix(1_000, 1.0));
        p.on_report(fix(1_001 + timeout_ms, 1.5));
        let s = p.estimate(at(1_001 + timeout_ms), at(0), Some(&last_state()), None);
        assert_eq!(s.mode, Mode::Tracker);
        assert_eq!(s.velocity, Vector3::zeros());
        // A late report older than the newest: no difference backwards.
        let mut p = policy();
        p.on_report(fix(1_100, 1.0));
        p.on_report(fix(1_090, 1.1));
        let s = p.estimate(at(1_100), at(0), Some(&last_state()), None);
        assert_eq!(s.velocity, Vector3::zeros());
    }

    #[test]
    fn a_fix_older_than_the_timeout_is_never_mode_1() {
        let timeout_ms = test_config().tracker_timeout_ns / MS;
        let mut p = policy();
        p.on_report(fix(1_100, 1.0));
        let edge = p.estimate(
            at(1_100 + timeout_ms),
            at(1_100 + timeout_ms),
            Some(&last_state()),
            None,
        );
        assert_eq!(
            edge.mode,
            Mode::Tracker,
            "at exactly the timeout the fix still counts"
        );
        let tick = at(1_101 + timeout_ms);
        let s = p.estimate(Timestamp(tick.0), tick, Some(&last_state()), None);
        assert_invalid(&s, tick);
    }

    #[test]
    fn no_mode_1_before_an_attitude_is_known() {
        let mut p = policy();
        p.on_report(fix(1_100, 1.0));
        let s = p.estimate(at(1_110), at(1_110), None, None);
        assert_invalid(&s, at(1_110));
        assert_eq!(s.since_fix_ns, None);
    }

    #[test]
    fn a_lost_report_ends_mode_1_at_once() {
        let mut p = policy();
        p.on_report(fix(1_090, 1.0));
        p.on_report(fix(1_100, 1.0));
        assert!(p.on_report(lost(1_105)));
        let s = p.estimate(at(1_106), at(1_106), Some(&last_state()), None);
        assert_invalid(&s, at(1_106));
        // A new fix after it starts without the forgotten one.
        p.on_report(fix(1_110, 1.2));
        let s = p.estimate(at(1_111), at(1_111), Some(&last_state()), None);
        assert_eq!(s.mode, Mode::Tracker);
        assert_eq!(s.velocity, Vector3::zeros());
    }

    #[test]
    fn a_fix_the_engine_would_refuse_is_never_used() {
        let mut p = policy();
        p.on_report(fix(1_090, 1.0));
        for bad in [
            Vector3::new(f64::NAN, 0.0, 0.0),
            Vector3::new(0.0, f64::INFINITY, 0.0),
            Vector3::new(MAX_FIX_RANGE_M + 1.0, 0.0, 0.0),
        ] {
            assert!(!p.on_report(TrackerReport {
                t: at(1_100),
                position: Some(bad),
            }));
        }
        // The good fix before them is still the newest.
        let s = p.estimate(at(1_100), at(1_100), Some(&last_state()), None);
        assert_eq!(s.mode, Mode::Tracker);
        assert_eq!(s.position, Vector3::new(1.0, 2.0, 0.5));
        assert_eq!(s.t, at(1_090));
    }

    #[test]
    fn the_estimated_time_offset_moves_the_time_back() {
        let mut p = policy();
        p.on_report(fix(1_100, 1.0));
        let s = p.estimate(at(1_110), at(1_110), Some(&last_state()), Some(0.008));
        assert_eq!(s.t, at(1_092));
        let s = p.estimate(at(1_110), at(1_110), Some(&last_state()), Some(-0.0025));
        assert_eq!(s.t, Timestamp(1_102_500_000));
    }

    #[test]
    fn mode_0_carries_the_time_since_the_last_fix_onwards() {
        let p = policy();
        let tick = at(1_250);
        let s = p.estimate(tick, tick, Some(&last_state()), None);
        assert_invalid(&s, tick);
        // 40 ms at the last state, 250 ms later.
        assert_eq!(s.since_fix_ns, Some(290 * MS));
        let never = FusedState {
            since_fix_ns: None,
            ..last_state()
        };
        assert_eq!(
            p.estimate(tick, tick, Some(&never), None).since_fix_ns,
            None
        );
    }
}
