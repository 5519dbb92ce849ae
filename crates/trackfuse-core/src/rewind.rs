//! Late tracker fixes, applied at their own time.
//!
//! Live, a fix can arrive after AHRS samples later than its own time were
//! already fused: the tracker's latency (`tracker.latency_ms`) is
//! subtracted from its time, and a fix and a sample can cross in the
//! queues. The [`Engine`] refuses a report older than its state, so that a
//! fix is never applied at the wrong time. [`RewindingEngine`] keeps a
//! short history of the engine's state before each accepted sample; a late
//! fix rewinds to the state before the first sample after it, is queued
//! there, and the samples since are fused again. The result is exactly the
//! state that in-order arrival would have given (a test compares them bit
//! for bit), which is also what `trackfuse replay` computes from a
//! recording.
//!
//! Estimates already sent for the re-fused samples are not sent again: the
//! correction shows from the next sample on. A fix older than the whole
//! history is refused and counted as late by the engine.
//!
//! Each history entry also keeps the reports queued after its sample, so
//! that a rewind queues them again where they were (up to
//! [`REPORTS_PER_INTERVAL`] per interval; a rewind past an interval that
//! had more, an AHRS stall, is refused).
//!
//! The history is reserved up front and the engine state is plain data, so
//! a snapshot is a copy: nothing here allocates after construction.

use crate::engine::{Engine, Refused};
use crate::fused::FusedState;
use crate::samples::{AhrsSample, TrackerReport};

/// Samples kept for rewinding: 0.32 s at 400 Hz, 1.28 s at 100 Hz.
pub const HISTORY_LEN: usize = 128;

/// Reports kept per AHRS interval for re-queuing (a rewind to before an
/// interval that had more, an AHRS stall, is refused).
pub const REPORTS_PER_INTERVAL: usize = 8;

/// What the rewinding did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RewindStats {
    /// Late fixes applied by rewinding.
    pub rewinds: u64,
    /// Samples fused again because of them.
    pub replayed_samples: u64,
    /// Late reports older than the history (refused by the engine).
    pub beyond_history: u64,
}

#[derive(Debug, Clone)]
struct Entry {
    /// The engine just before `sample` was fused.
    before: Engine,
    sample: AhrsSample,
    /// The reports queued after `sample` and before the next one, in
    /// order: a rewind to an earlier state queues them again.
    after: [TrackerReport; REPORTS_PER_INTERVAL],
    n_after: usize,
    /// More reports came in this interval than `after` holds.
    overflowed: bool,
}

impl Entry {
    fn push_after(&mut self, report: TrackerReport) {
        if self.n_after < REPORTS_PER_INTERVAL {
            self.after[self.n_after] = report;
            self.n_after += 1;
        } else {
            self.overflowed = true;
        }
    }
}

/// An [`Engine`] that applies late tracker reports at their own time.
#[derive(Debug, Clone)]
pub struct RewindingEngine {
    engine: Engine,
    /// Ring of the last accepted samples, oldest at `head`.
    history: Vec<Entry>,
    head: usize,
    stats: RewindStats,
}

const NO_REPORT: TrackerReport = TrackerReport {
    t: crate::time::Timestamp(0),
    position: None,
};

impl RewindingEngine {
    pub fn new(engine: Engine) -> Self {
        Self {
            engine,
            history: Vec::with_capacity(HISTORY_LEN),
            head: 0,
            stats: RewindStats::default(),
        }
    }

    /// The engine in its current state.
    pub fn engine(&self) -> &Engine {
        &self.engine
    }

    /// Mutable access for changes that are not inputs (a new alignment on
    /// reload). The history keeps the states from before the change.
    pub fn engine_mut(&mut self) -> &mut Engine {
        &mut self.engine
    }

    pub fn stats(&self) -> RewindStats {
        self.stats
    }

    /// Replaces `C_g^n` (a reload) in the engine and in every state kept
    /// for rewinding, so that a late fix re-fuses the samples since with
    /// the new alignment instead of bringing the old one back. The filter
    /// state is kept. Not on the per-sample path: it runs once per reload.
    pub fn set_alignment(&mut self, c_g_n: nalgebra::Matrix3<f64>) {
        self.engine.set_alignment(c_g_n);
        for entry in &mut self.history {
            entry.before.set_alignment(c_g_n);
        }
    }

    /// Time of the newest fused sample.
    pub fn last_sample_time(&self) -> Option<crate::time::Timestamp> {
        self.entry(self.history.len().checked_sub(1)?)
            .map(|e| e.sample.t)
    }

    /// Entry `i` in age order (0 is the oldest).
    fn entry(&self, i: usize) -> Option<&Entry> {
        let n = self.history.len();
        (i < n).then(|| &self.history[(self.head + i) % n])
    }

    fn entry_mut(&mut self, i: usize) -> &mut Entry {
        let n = self.history.len();
        &mut self.history[(self.head + i) % n]
    }

    /// Fuses one AHRS sample, as [`Engine::on_ahrs`].
    pub fn on_ahrs(&mut self, sample: AhrsSample) -> Result<FusedState, Refused> {
        let before = self.engine.clone();
        let state = self.engine.on_ahrs(sample)?;
        let entry = Entry {
            before,
            sample,
            after: [NO_REPORT; REPORTS_PER_INTERVAL],
            n_after: 0,
            overflowed: false,
        };
        if self.history.len() < HISTORY_LEN {
            self.history.push(entry);
        } else {
            self.history[self.head] = entry;
            self.head = (self.head + 1) % HISTORY_LEN;
        }
        Ok(state)
    }

    /// Queues a tracker report, as [`Engine::on_tracker`]. A report older
    /// than the newest sample is applied by rewinding: the returned state
    /// is the newest sample's, fused again with the report (`None` when
    /// nothing was re-fused).
    pub fn on_tracker(&mut self, report: TrackerReport) -> Result<Option<FusedState>, Refused> {
        let n = self.history.len();
        let is_late = self.last_sample_time().is_some_and(|t| report.t < t);
        if !is_late {
            self.engine.on_tracker(report)?;
            if n > 0 {
                self.entry_mut(n - 1).push_after(report);
            }
            return Ok(None);
        }
        // The first sample after the report: the report must be queued in
        // the state just before it, and every report queued since must be
        // queued again where it was.
        let first_after = (0..n).find(|&i| self.entry(i).is_some_and(|e| e.sample.t > report.t));
        let rewindable = |i: usize| {
            (i > 0 || n < HISTORY_LEN)
                && (i..n).all(|j| self.entry(j).is_some_and(|e| !e.overflowed))
        };
        let Some(i) = first_after.filter(|&i| rewindable(i)) else {
            // Older than the history (or than what it can replay): the
            // engine refuses and counts it.
            self.stats.beyond_history += 1;
            return self.engine.on_tracker(report).map(|()| None);
        };
        let mut rewound = self.entry(i).map(|e| e.before.clone()).unwrap_or_else(|| {
            unreachable!("index found above") // i < n
        });
        rewound.on_tracker(report)?;
        self.engine = rewound;
        if i > 0 {
            self.entry_mut(i - 1).push_after(report);
        }
        self.stats.rewinds += 1;
        let mut last = None;
        for j in i..n {
            let before = self.engine.clone();
            let entry = self.entry_mut(j);
            entry.before = before;
            let sample = entry.sample;
            let (after, n_after) = (entry.after, entry.n_after);
            // Every sample and report here was accepted before, in the
            // same order, so the engine accepts them again; an error would
            // only mean an engine bug, and the state then stays as far as
            // it got.
            if let Ok(s) = self.engine.on_ahrs(sample) {
                last = Some(s);
            }
            for r in &after[..n_after] {
                let _ = self.engine.on_tracker(*r);
            }
            self.stats.replayed_samples += 1;
        }
        Ok(last)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::tests::level;
    use crate::fused::Mode;
    use crate::time::Timestamp;
    use nalgebra::Vector3;

    #[test]
    fn a_fix_older_than_the_history_is_refused_and_counted() {
        let cfg = crate::engine::tests::test_config();
        let mut r = RewindingEngine::new(Engine::new(cfg.clone()));
        let fix = |t_ns: i64| TrackerReport {
            t: Timestamp(t_ns),
            position: Some(Vector3::new(1.0, 2.0, 3.0)),
        };
        for i in 0..(HISTORY_LEN as i64 + 10) {
            r.on_tracker(fix(10_000_000 * i)).unwrap();
            r.on_ahrs(level(10 * i)).unwrap();
        }
        let old = fix(5_000_000);
        assert_eq!(r.on_tracker(old), Err(Refused::NotAfterPrevious));
        assert_eq!(r.stats().beyond_history, 1);
        assert_eq!(r.engine().stats().reports_late, 1);
    }

    #[test]
    fn a_rewind_past_an_interval_with_too_many_reports_is_refused() {
        // An AHRS stall: more reports than an interval keeps arrive
        // between two samples; a late fix from before the stall cannot be
        // replayed faithfully and is refused.
        let cfg = crate::engine::tests::test_config();
        let mut r = RewindingEngine::new(Engine::new(cfg.clone()));
        let fix = |t_ns: i64| TrackerReport {
            t: Timestamp(t_ns),
            position: Some(Vector3::new(1.0, 2.0, 3.0)),
        };
        for i in 0..10 {
            r.on_tracker(fix(10_000_000 * i)).unwrap();
            r.on_ahrs(level(10 * i)).unwrap();
        }
        for k in 0..(REPORTS_PER_INTERVAL as i64 + 1) {
            r.on_tracker(fix(95_000_000 + k * 1_000_000)).unwrap();
        }
        r.on_ahrs(level(200)).unwrap();
        assert_eq!(
            r.on_tracker(fix(85_000_000)),
            Err(Refused::NotAfterPrevious)
        );
        assert_eq!(r.stats().beyond_history, 1);
        assert_eq!(r.stats().rewinds, 0);
    }

    #[test]
    fn a_late_first_fix_initialises_at_its_time() {
        let cfg = crate::engine::tests::test_config();
        let mut r = RewindingEngine::new(Engine::new(cfg.clone()));
        for i in 0..10 {
            r.on_ahrs(level(10 * i)).unwrap();
        }
        let fix = TrackerReport {
            t: Timestamp(55_000_000),
            position: Some(Vector3::new(1.0, 2.0, 3.0)),
        };
        let s = r.on_tracker(fix).unwrap().unwrap();
        assert_eq!(s.t, Timestamp(90_000_000));
        // 35 ms after the fix: within the 50 ms timeout, mode tracker.
        assert_eq!(s.mode, Mode::Tracker);
        assert!((s.position - Vector3::new(1.0, 2.0, 3.0)).norm() < 1e-3);
    }

    #[test]
    fn a_new_alignment_survives_a_rewind() {
        let cfg = crate::engine::tests::test_config();
        let fix = |t_ns: i64| TrackerReport {
            t: Timestamp(t_ns),
            position: Some(Vector3::new(1.0, 2.0, 3.0)),
        };
        let feed = |r: &mut RewindingEngine| {
            for i in 0..10 {
                if i < 9 {
                    r.on_tracker(fix(10_000_000 * i)).unwrap();
                }
                r.on_ahrs(level(10 * i)).unwrap();
            }
        };
        let mut r = RewindingEngine::new(Engine::new(cfg.clone()));
        let mut unchanged = r.clone();
        feed(&mut r);
        feed(&mut unchanged);
        let turn = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 0.1).into_inner();
        let rotated = turn * cfg.c_g_n;
        r.set_alignment(rotated);
        assert_eq!(r.engine().config().c_g_n, rotated);
        // A late fix rewinds to a state from before the reload: the new
        // alignment must stay.
        assert!(r.on_tracker(fix(85_000_000)).unwrap().is_some());
        assert!(unchanged.on_tracker(fix(85_000_000)).unwrap().is_some());
        assert_eq!(r.stats().rewinds, 1);
        assert_eq!(r.engine().config().c_g_n, rotated);
        let s = r.on_ahrs(level(100)).unwrap();
        let u = unchanged.on_ahrs(level(100)).unwrap();
        // The attitude in n turned by the change of C_g^n; the reflector
        // stayed where the fixes put it.
        assert!(
            (s.position - u.position).norm() < 1e-6,
            "{} {}",
            s.position,
            u.position
        );
        // (To 1e-8 rather than exactly: the covariance stays in n across
        // the reload, so the attitude-error estimate of the next fixes
        // differs by a few 1e-10 rad between the two runs.)
        assert!(
            (s.c_b_n - turn * u.c_b_n).norm() < 1e-8,
            "{}",
            s.c_b_n - turn * u.c_b_n
        );
    }

    #[test]
    fn a_refused_late_report_leaves_the_state_alone() {
        let cfg = crate::engine::tests::test_config();
        let mut r = RewindingEngine::new(Engine::new(cfg.clone()));
        for i in 0..10 {
            r.on_ahrs(level(10 * i)).unwrap();
        }
        let before = r.engine().clone();
        let bad = TrackerReport {
            t: Timestamp(55_000_000),
            position: Some(Vector3::new(f64::NAN, 2.0, 3.0)),
        };
        assert_eq!(r.on_tracker(bad), Err(Refused::NonFinite));
        assert_eq!(format!("{:?}", r.engine()), format!("{before:?}"));
        assert_eq!(r.stats().rewinds, 0);
    }
}
