//! The fusion task: the one owner of the engine.
//!
//! It fuses every AHRS sample it receives and hands the estimate to the
//! publisher; tracker reports are queued, or applied by rewinding when
//! they arrive late ([`RewindingEngine`]). While the AHRS is silent (no
//! sample for [`AHRS_STALE`]) it keeps the stream going on a timer at
//! `output.rate_hz` (`docs/udp-output.md`, "The live stream") with the
//! "AHRS stale" flag; what each of those estimates is, the core's
//! [`AhrsSilentPolicy`] decides (mode 1 from fresh fixes, never from a fix
//! older than `tracker.timeout_ms`; mode 0 otherwise).

use std::sync::Arc;
use std::time::Duration;

use nalgebra::Matrix3;
use tokio::sync::mpsc::{Receiver, Sender};
use tokio::sync::watch;

use crate::service::SourceEvent;
use crate::service::clock::HostClock;
use crate::service::notify::Watchdog;
use crate::service::ratelimit::RateLimit;
use crate::service::recorder::{Recorder, Row};
use crate::service::source::suppressed;
use crate::service::status::{Metrics, Snapshot, Status};
use trackfuse_core::ahrs_silent::AhrsSilentPolicy;
use trackfuse_core::engine::Refused;
use trackfuse_core::fused::{FusedState, Mode};
use trackfuse_core::rewind::RewindingEngine;
use trackfuse_core::time::Timestamp;

/// No AHRS sample for this long: the AHRS counts as silent (flag bit1) and
/// the timer takes over the stream.
pub const AHRS_STALE: Duration = Duration::from_millis(100);

/// The recording gets a line with the filter's estimates this often, ns
/// (`files::estimates`).
const ESTIMATES_ROW_INTERVAL_NS: i64 = (crate::files::estimates::RECORD_INTERVAL_S * 1e9) as i64;

/// Fused speed below which an estimate is flagged stationary (bit2).
pub const STATIONARY_SPEED_MPS: f64 = 0.005;

/// What the fusion task hands to the publisher.
#[derive(Debug, Clone, Copy)]
pub struct Estimate {
    pub state: FusedState,
    pub ahrs_stale: bool,
    pub stationary: bool,
}

/// What a reload (SIGHUP) changes in the fusion task: the alignment and
/// the period of the timer that keeps the stream going while the AHRS is
/// silent (`1 / output.rate_hz`, converted by the daemon's checked plan).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FusionSettings {
    pub c_g_n: Matrix3<f64>,
    pub period: Duration,
}

pub struct FusionTask {
    engine: RewindingEngine,
    /// New settings from a reload; `None` when the daemon never reloads.
    reload: Option<watch::Receiver<FusionSettings>>,
    /// Pings systemd's watchdog from this loop.
    watchdog: Watchdog,
    clock: HostClock,
    status: Arc<Status>,
    out: Sender<Estimate>,
    recorder: Option<Recorder>,
    period: Duration,
    /// Decides what the timer sends while the AHRS is silent.
    silent: AhrsSilentPolicy,
    last_ahrs_arrival: Option<Timestamp>,
    last_state: Option<FusedState>,
    last_device_t: Option<Timestamp>,
    next_tick: Timestamp,
    refused_ahrs: RateLimit,
    refused_fix: RateLimit,
    rejected_fix: RateLimit,
    drops: RateLimit,
    seen_rejections: u64,
    /// `tracker.latency_ms`: what the fixes' time stamps already had
    /// subtracted (the status reports the latency as this plus the
    /// estimated offset).
    latency_subtracted_ms: f64,
    /// When the recording gets its next estimates line.
    next_estimates_row: Timestamp,
}

impl FusionTask {
    pub fn new(
        engine: RewindingEngine,
        clock: HostClock,
        status: Arc<Status>,
        out: Sender<Estimate>,
        recorder: Option<Recorder>,
        period: Duration,
    ) -> Self {
        let silent = AhrsSilentPolicy::new(engine.engine().config());
        Self {
            engine,
            reload: None,
            watchdog: Watchdog::disabled(),
            clock,
            status,
            out,
            recorder,
            period,
            silent,
            last_ahrs_arrival: None,
            last_state: None,
            last_device_t: None,
            next_tick: clock.now(),
            refused_ahrs: RateLimit::per_second(),
            refused_fix: RateLimit::per_second(),
            rejected_fix: RateLimit::per_second(),
            drops: RateLimit::per_second(),
            seen_rejections: 0,
            latency_subtracted_ms: 0.0,
            next_estimates_row: clock.now(),
        }
    }

    /// The tracker latency the sources subtract from each fix's time,
    /// `tracker.latency_ms`, for the status.
    pub fn with_latency_subtracted(mut self, latency_ms: f64) -> Self {
        self.latency_subtracted_ms = latency_ms;
        self
    }

    /// Takes reloaded settings from `reload` (applied between two events,
    /// the filter state kept).
    pub fn with_reload(mut self, reload: watch::Receiver<FusionSettings>) -> Self {
        self.reload = Some(reload);
        self
    }

    /// Pings `watchdog` from the loop (see `service::notify`).
    pub fn with_watchdog(mut self, watchdog: Watchdog) -> Self {
        self.watchdog = watchdog;
        self
    }

    /// Runs until the sources hang up; returns the recorder so the caller
    /// can flush it.
    pub async fn run(mut self, mut rx: Receiver<SourceEvent>) -> Option<Recorder> {
        let sleep = tokio::time::sleep_until(self.clock.instant(self.next_tick).into());
        tokio::pin!(sleep);
        let mut reload = self.reload.take();
        // Without sensors the stream timer turns the loop at rate_hz; this
        // one makes sure it turns often enough for the watchdog even at a
        // low rate_hz.
        let wake_every = self.watchdog.wake_interval();
        let mut wake = tokio::time::interval(wake_every.unwrap_or(Duration::from_secs(3600)));
        wake.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                biased;
                event = rx.recv() => match event {
                    Some(e) => self.on_event(e),
                    None => break,
                },
                () = &mut sleep => self.on_tick(),
                settings = next_settings(&mut reload) => self.apply(settings),
                _ = wake.tick(), if wake_every.is_some() => {}
            }
            // Every turn, whatever woke it: a ping proves the loop that
            // makes the telegrams still runs (at most every half of
            // WATCHDOG_USEC; nothing when systemd asked for no watchdog).
            if wake_every.is_some() {
                self.watchdog.feed(self.clock.now());
            }
            let deadline = self.deadline();
            if sleep.deadline() != deadline {
                sleep.as_mut().reset(deadline);
            }
        }
        self.recorder.take()
    }

    fn apply(&mut self, settings: FusionSettings) {
        self.engine.set_alignment(settings.c_g_n);
        // The next tick moves to one new period after the last: a reload
        // from 0.1 Hz to 50 Hz must not wait out the old 10 s.
        let ns = |d: Duration| i64::try_from(d.as_nanos()).unwrap_or(i64::MAX);
        let last_tick = self.next_tick.0.saturating_sub(ns(self.period));
        let sooner = last_tick.saturating_add(ns(settings.period));
        self.next_tick = Timestamp(self.next_tick.0.min(sooner));
        self.period = settings.period;
    }

    /// When the timer must look next: when the AHRS would turn stale, or,
    /// while it is, the next tick of the stream.
    fn deadline(&self) -> tokio::time::Instant {
        let t = match self.last_ahrs_arrival {
            Some(a) if a.0 + AHRS_STALE.as_nanos() as i64 > self.next_tick.0 => {
                Timestamp(a.0 + AHRS_STALE.as_nanos() as i64)
            }
            _ => self.next_tick,
        };
        self.clock.instant(t).into()
    }

    fn ahrs_is_stale(&self, now: Timestamp) -> bool {
        self.last_ahrs_arrival
            .is_none_or(|a| now.0 - a.0 >= AHRS_STALE.as_nanos() as i64)
    }

    fn on_event(&mut self, event: SourceEvent) {
        match event {
            SourceEvent::Ahrs { sample, device_t } => {
                let now = self.clock.now();
                match self.engine.on_ahrs(sample) {
                    Ok(state) => {
                        self.last_ahrs_arrival = Some(now);
                        self.next_tick = Timestamp(now.0 + AHRS_STALE.as_nanos() as i64);
                        self.last_state = Some(state);
                        self.last_device_t = Some(device_t);
                        if let Some(r) = &self.recorder {
                            r.record(Row::Ahrs(sample));
                            if now >= self.next_estimates_row
                                && let Some(e) = self.engine.engine().estimates()
                            {
                                r.record(Row::Estimates(e));
                                self.next_estimates_row =
                                    Timestamp(now.0.saturating_add(ESTIMATES_ROW_INTERVAL_NS));
                            }
                        }
                        self.publish(state, false);
                        self.note_rejections(now);
                        self.update_snapshot();
                    }
                    Err(why) => {
                        if let Some(n) = self.refused_ahrs.check(now) {
                            tracing::warn!(
                                "AHRS sample refused: {}{}",
                                refusal(why),
                                suppressed(n)
                            );
                        }
                    }
                }
            }
            SourceEvent::Tracker(report) => {
                let now = self.clock.now();
                self.silent.on_report(report);
                match self.engine.on_tracker(report) {
                    Ok(rewound) => {
                        if let Some(r) = &self.recorder {
                            r.record(Row::Tracker(report));
                        }
                        if let Some(state) = rewound {
                            self.last_state = Some(state);
                            self.update_snapshot();
                        }
                    }
                    Err(why) => {
                        if let Some(n) = self.refused_fix.check(now) {
                            tracing::warn!(
                                "tracker report refused: {}{}",
                                refusal(why),
                                suppressed(n)
                            );
                        }
                    }
                }
            }
            SourceEvent::AhrsDown => {
                // Stale from now: the timer takes over at once.
                self.last_ahrs_arrival = None;
                self.next_tick = self.clock.now();
            }
        }
    }

    fn note_rejections(&mut self, now: Timestamp) {
        let rejected = self.engine.engine().stats().fixes_rejected;
        if rejected > self.seen_rejections {
            self.seen_rejections = rejected;
            if let Some(n) = self.rejected_fix.check(now) {
                tracing::warn!(
                    "tracker fix outside the gate, not used ({rejected} so far){}",
                    suppressed(n)
                );
            }
        }
    }

    fn update_snapshot(&self) {
        let engine = self.engine.engine();
        self.status.set_snapshot(Snapshot {
            state: self.last_state,
            estimates: engine.estimates(),
            latency_subtracted_ms: self.latency_subtracted_ms,
            ahrs_device_t: self.last_device_t,
            engine: engine.stats(),
            rewind: self.engine.stats(),
        });
    }

    fn on_tick(&mut self) {
        let now = self.clock.now();
        if !self.ahrs_is_stale(now) {
            return;
        }
        // Stamped on the tick's schedule rather than the wake-up: the
        // timer's own lateness must not make the rate schedule skip a tick.
        let tick = Timestamp(self.next_tick.0.min(now.0));
        let time_offset_s = self.engine.engine().time_offset().map(|(tau, _)| tau);
        let state = self
            .silent
            .estimate(now, tick, self.last_state.as_ref(), time_offset_s);
        Metrics::add(&self.status.metrics.timer_estimates, 1);
        self.publish(state, true);
        self.status.set_snapshot(Snapshot {
            state: Some(state),
            // Not an AHRS sample: no simulator truth to compare with.
            ahrs_device_t: None,
            ..self.status.snapshot()
        });
        // The next tick one period on (or now, if the loop fell behind).
        let period = i64::try_from(self.period.as_nanos()).unwrap_or(i64::MAX);
        self.next_tick = Timestamp(self.next_tick.0.saturating_add(period).max(now.0));
    }

    fn publish(&mut self, state: FusedState, ahrs_stale: bool) {
        self.status.metrics.note_mode(state.mode);
        let stationary =
            state.mode != Mode::Invalid && state.velocity.norm() < STATIONARY_SPEED_MPS;
        let estimate = Estimate {
            state,
            ahrs_stale,
            stationary,
        };
        if self.out.try_send(estimate).is_err() {
            Metrics::add(&self.status.metrics.estimate_drops, 1);
            if let Some(n) = self.drops.check(state.t) {
                tracing::warn!(
                    "publisher is not keeping up: estimate dropped{}",
                    suppressed(n)
                );
            }
        }
    }
}

/// The next settings a reload sent; pending forever without a reload
/// channel or once the daemon dropped its end.
async fn next_settings(reload: &mut Option<watch::Receiver<FusionSettings>>) -> FusionSettings {
    if let Some(rx) = reload {
        if rx.changed().await.is_ok() {
            return *rx.borrow_and_update();
        }
        *reload = None;
    }
    std::future::pending().await
}

fn refusal(why: Refused) -> &'static str {
    match why {
        Refused::NonFinite => "a value is not a finite number",
        Refused::OutOfRange => "a value is outside what the sensor can report",
        Refused::NotAfterPrevious => "not after the previous one (late or out of order)",
    }
}
