//! Device time: where each pass of a (looping) run sits on the devices'
//! time line, and the scenario's truth at a device time. Pure arithmetic
//! on the recording's sample times; the threads sleep to these instants.

use crate::sim::scenario::{Scenario, Truth};
use trackfuse_core::samples::{AhrsSample, TrackerReport};

/// Where each pass of a (looping) run sits on the device's time line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) struct Timeline {
    /// Loop period: one sample period after the last sample of the pass
    /// (the later of the AHRS's and the tracker's), ns.
    pub(super) period_ns: i64,
    /// The earliest scenario time of any sample (<= 0: a jittered first
    /// AHRS sample may come just before 0), ns. Pass `k` covers device
    /// times `[origin + k P, origin + (k + 1) P)`.
    origin_ns: i64,
    pub(super) looping: bool,
}

impl Timeline {
    pub(super) fn new(
        ahrs: &[AhrsSample],
        tracker: &[TrackerReport],
        ahrs_rate_hz: f64,
        tracker_rate_hz: f64,
        looping: bool,
    ) -> Self {
        let ahrs_period = (1e9 / ahrs_rate_hz).round() as i64;
        let tracker_period = (1e9 / tracker_rate_hz).round() as i64;
        let ends = ahrs
            .last()
            .map(|s| s.t.0 + ahrs_period)
            .into_iter()
            .chain(tracker.last().map(|r| r.t.0 + tracker_period));
        let period_ns = ends.max().unwrap_or(ahrs_period).max(1);
        let starts = ahrs
            .first()
            .map(|s| s.t.0)
            .into_iter()
            .chain(tracker.first().map(|r| r.t.0));
        let origin_ns = starts.min().unwrap_or(0).min(0);
        Self {
            period_ns,
            origin_ns,
            looping,
        }
    }

    /// Device time minus scenario time in pass `pass`, ns.
    pub(super) fn offset_ns(&self, pass: u64) -> i64 {
        (pass as i64).saturating_mul(self.period_ns)
    }

    /// The pass and the scenario time of device time `t_s`; `None` before
    /// the start and, without looping, from the end of the first pass. The
    /// pass is found in integer nanoseconds, as the lines carry their times,
    /// so a sample exactly at a pass boundary lands in the right pass.
    fn locate(&self, t_s: f64) -> Option<(u64, f64)> {
        let t_ns = (t_s * 1e9).round();
        if !t_ns.is_finite() || t_ns.abs() >= 9e18 {
            return None;
        }
        let since_origin = (t_ns as i64).checked_sub(self.origin_ns)?;
        if since_origin < 0 {
            return None;
        }
        let pass = since_origin / self.period_ns;
        if pass >= 1 && !self.looping {
            return None;
        }
        Some((pass as u64, t_s - (pass * self.period_ns) as f64 * 1e-9))
    }
}

/// Truth at device time `t_s`, its `t_s` field set to that device time.
pub(super) fn truth_at(scenario: &Scenario, timeline: &Timeline, t_s: f64) -> Option<Truth> {
    let (_, scenario_t) = timeline.locate(t_s)?;
    Some(Truth {
        t_s,
        ..scenario.truth_at(scenario_t)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;
    use trackfuse_core::time::Timestamp;

    fn ahrs_at(ns: &[i64]) -> Vec<AhrsSample> {
        ns.iter()
            .map(|&t| AhrsSample {
                t: Timestamp(t),
                attitude: trackfuse_core::conventions::Euler::new(0.0, 0.0, 0.0),
                f_b: Vector3::zeros(),
            })
            .collect()
    }

    fn tracker_at(ns: &[i64]) -> Vec<TrackerReport> {
        ns.iter()
            .map(|&t| TrackerReport {
                t: Timestamp(t),
                position: None,
            })
            .collect()
    }

    #[test]
    fn the_loop_period_follows_the_later_stream() {
        // AHRS at 10 Hz: 0 .. 0.9 s, ends at 1.0 s; tracker at 4 Hz with a
        // phase, last at 0.8 s, ends at 1.05 s.
        let ahrs: Vec<i64> = (0..10).map(|k| k * 100_000_000).collect();
        let tl = Timeline::new(
            &ahrs_at(&ahrs),
            &tracker_at(&[50_000_000, 300_000_000, 550_000_000, 800_000_000]),
            10.0,
            4.0,
            true,
        );
        assert_eq!(tl.period_ns, 1_050_000_000);
        assert_eq!(tl.origin_ns, 0);
        let tl = Timeline::new(&ahrs_at(&ahrs), &[], 10.0, 4.0, true);
        assert_eq!(tl.period_ns, 1_000_000_000);
        assert_eq!(tl.offset_ns(3), 3_000_000_000);
        // A jittered first sample before 0 moves the origin.
        let tl = Timeline::new(&ahrs_at(&[-2_000, 100_000_000]), &[], 10.0, 4.0, false);
        assert_eq!((tl.origin_ns, tl.period_ns), (-2_000, 200_000_000));
    }

    #[test]
    fn locate_removes_the_loop_offset() {
        let tl = Timeline {
            period_ns: 2_000_000_000,
            origin_ns: -1_000_000,
            looping: true,
        };
        assert_eq!(tl.locate(-0.002), None);
        assert_eq!(tl.locate(f64::NAN), None);
        let (pass, s) = tl.locate(-0.0005).unwrap();
        assert_eq!(pass, 0);
        assert!((s + 0.0005).abs() < 1e-12);
        let (pass, s) = tl.locate(0.5).unwrap();
        assert_eq!(pass, 0);
        assert!((s - 0.5).abs() < 1e-12);
        // Just before pass 1 starts (at origin + P = 1.999 s) and after.
        assert_eq!(tl.locate(1.9985).unwrap().0, 0);
        let (pass, s) = tl.locate(2.0).unwrap();
        assert_eq!(pass, 1);
        assert!(s.abs() < 1e-12);
        let (pass, s) = tl.locate(7.25).unwrap();
        assert_eq!(pass, 3);
        assert!((s - 1.25).abs() < 1e-12);
        // A sample exactly at the boundary (its device time in f64, as the
        // line prints it) is in the new pass.
        let tl2 = Timeline {
            period_ns: 999_940_214,
            origin_ns: -57_554,
            looping: true,
        };
        let (pass, s) = tl2.locate(999_882_660e-9).unwrap();
        assert_eq!(pass, 1);
        assert!((s + 57_554e-9).abs() < 1e-15);
        let once = Timeline {
            looping: false,
            ..tl
        };
        assert_eq!(once.locate(0.5).unwrap().0, 0);
        assert_eq!(once.locate(2.0), None);
    }

    #[test]
    fn truth_at_device_time_is_the_scenario_truth_of_its_pass() {
        let mut scenario = Scenario::by_name("visible", 3).unwrap();
        scenario.duration_s = 2.0;
        let sim = scenario.run();
        let sp = &scenario.sensors;
        let tl = Timeline::new(
            &sim.ahrs,
            &sim.tracker,
            sp.ahrs_rate_hz,
            sp.tracker_rate_hz,
            true,
        );
        let p = tl.period_ns as f64 * 1e-9;
        assert!((p - 2.0).abs() < 1e-3, "{p}");
        for t in [0.1, 1.3, 1.99] {
            let want = scenario.truth_at(t);
            for k in 0..3 {
                let got = truth_at(&scenario, &tl, t + k as f64 * p).unwrap();
                assert_eq!(got.t_s, t + k as f64 * p);
                assert!((got.reflector_n - want.reflector_n).norm() < 1e-9);
                assert_eq!(got.occluded, want.occluded);
            }
        }
        // The truth of a sample by its index matches too.
        let s = &sim.ahrs[100];
        let got = truth_at(&scenario, &tl, s.t.as_secs_f64() + 2.0 * p).unwrap();
        assert!((got.reflector_n - sim.truth[100].reflector_n).norm() < 1e-9);
    }
}
