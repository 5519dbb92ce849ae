//! Counters shared by the tasks, and the status line written once a
//! second.
//!
//! The counters are atomics (relaxed: they are statistics, not
//! synchronisation); the newest estimate sits behind a mutex that only the
//! fusion task writes and the status task reads once a second.

use std::fmt::Write as _;
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, AtomicI64, AtomicU8, AtomicU64, Ordering::Relaxed};

use trackfuse_core::engine::{EngineStats, Estimates};
use trackfuse_core::fused::{FusedState, Mode};
use trackfuse_core::rewind::RewindStats;
use trackfuse_core::time::Timestamp;

/// What the tasks count.
#[derive(Debug, Default)]
pub struct Metrics {
    pub ahrs_open: AtomicBool,
    pub ahrs_opens: AtomicU64,
    pub ahrs_samples: AtomicU64,
    pub ahrs_bad_lines: AtomicU64,
    /// Whether the AHRS sends its own time (then the two below hold the
    /// estimate that maps it onto the host clock).
    pub ahrs_clock_mapped: AtomicBool,
    /// Host time minus device time, ns, at the newest sample.
    pub ahrs_clock_offset_ns: AtomicI64,
    /// The device clock's rate error against the host's, parts per billion.
    pub ahrs_clock_drift_ppb: AtomicI64,
    /// Whether that drift is settled (about 12 s after the start; before,
    /// it is a first guess that may be tens of ppm off).
    pub ahrs_clock_settled: AtomicBool,
    pub tracker_connected: AtomicBool,
    pub tracker_connects: AtomicU64,
    pub tracker_reports: AtomicU64,
    pub tracker_bad_lines: AtomicU64,
    /// Samples or reports dropped because the fusion task's channel was
    /// full.
    pub source_drops: AtomicU64,
    /// Estimates dropped because the publisher's channel was full.
    pub estimate_drops: AtomicU64,
    /// Rows the recorder could not take.
    pub record_drops: AtomicU64,
    /// The recorder of `[record] dir` (A.csv, T.csv) and that of
    /// `[record] raw` (the captures), as [`RECORD_FUSED`] and
    /// [`RECORD_RAW`].
    pub record: [RecordMetrics; 2],
    /// The MQTT publisher's counters, once it runs (`[mqtt]`).
    pub mqtt: std::sync::OnceLock<std::sync::Arc<MqttMetrics>>,
    pub telegrams_sent: AtomicU64,
    /// Telegrams the socket would not take (send buffer full) or refused.
    pub send_errors: AtomicU64,
    pub subscribers: AtomicU64,
    pub subscriptions_refused: AtomicU64,
    /// Estimates made on the timer while the AHRS was silent.
    pub timer_estimates: AtomicU64,
    /// Changes of the published mode, `[from][to]` by telegram mode code
    /// (written by the fusion task only, through [`Metrics::note_mode`]).
    pub mode_transitions: [[AtomicU64; 3]; 3],
    /// Telegram code of the last published mode plus one; 0 before the
    /// first estimate.
    pub published_mode: AtomicU8,
}

impl Metrics {
    /// Notes the mode of an estimate handed to the publisher; counts a
    /// transition when it differs from the previous one. Two relaxed
    /// atomic operations: fit for the per-sample path.
    pub fn note_mode(&self, mode: Mode) {
        let to = mode.code() + 1;
        let from = self.published_mode.swap(to, Relaxed);
        if from != to && from != 0 {
            self.mode_transitions[usize::from(from - 1)][usize::from(to - 1)].fetch_add(1, Relaxed);
        }
    }

    pub fn add(counter: &AtomicU64, n: u64) {
        counter.fetch_add(n, Relaxed);
    }

    pub fn get(counter: &AtomicU64) -> u64 {
        counter.load(Relaxed)
    }
}

/// Index of the A.csv / T.csv recorder in [`Metrics::record`].
pub const RECORD_FUSED: usize = 0;
/// Index of the capture recorder (`[record] raw`) in [`Metrics::record`].
pub const RECORD_RAW: usize = 1;

/// What a recorder's writer thread counts.
#[derive(Debug, Default)]
pub struct RecordMetrics {
    /// The recorder runs (its section asks for it).
    pub enabled: AtomicBool,
    /// Its files are open and the last write went through.
    pub ok: AtomicBool,
    /// Writes (or creations of the directory and files) that failed.
    pub write_errors: AtomicU64,
    /// Rows (records, for the captures) lost to those failures: not
    /// written, and no longer held for a retry.
    pub rows_lost: AtomicU64,
}

/// What the MQTT publisher (`[mqtt]`, `crate::service::mqtt`) counts:
/// read by the daemon's logs, the health endpoint and tests. Kept here
/// with the other counters so that `status` names nothing of the task.
#[derive(Debug, Default)]
pub struct MqttMetrics {
    /// `visualization` messages handed to the connection.
    pub published: AtomicU64,
    /// Ticks whose estimate was dropped: the broker was unreachable, or
    /// the request channel full.
    pub dropped: AtomicU64,
    pub connected: AtomicBool,
    /// Connections acknowledged by the broker.
    pub connects: AtomicU64,
    /// Attempts or connections that failed.
    pub connection_errors: AtomicU64,
}

/// The newest estimate and what the engine has counted.
#[derive(Debug, Clone, Copy, Default)]
pub struct Snapshot {
    pub state: Option<FusedState>,
    /// What the filter has found about the installation (`None` before
    /// the first fix), and the tracker latency the time stamps already had
    /// subtracted (`tracker.latency_ms`), ms.
    pub estimates: Option<Estimates>,
    pub latency_subtracted_ms: f64,
    /// Device time of the AHRS sample behind `state` (simulator truth).
    pub ahrs_device_t: Option<Timestamp>,
    pub engine: EngineStats,
    pub rewind: RewindStats,
}

/// The shared status: counters plus the newest snapshot.
#[derive(Debug, Default)]
pub struct Status {
    pub metrics: Metrics,
    pub snapshot: Mutex<Snapshot>,
}

impl Status {
    pub fn snapshot(&self) -> Snapshot {
        match self.snapshot.lock() {
            Ok(s) => *s,
            Err(poisoned) => *poisoned.into_inner(),
        }
    }

    pub fn set_snapshot(&self, s: Snapshot) {
        match self.snapshot.lock() {
            Ok(mut g) => *g = s,
            Err(poisoned) => *poisoned.into_inner() = s,
        }
    }
}

/// Counter values at one status line, to turn totals into rates.
#[derive(Debug, Clone, Copy, Default)]
pub struct Totals {
    pub at: Option<Timestamp>,
    pub ahrs: u64,
    pub tracker: u64,
    pub telegrams: u64,
}

impl Totals {
    pub fn read(m: &Metrics, at: Timestamp) -> Self {
        Self {
            at: Some(at),
            ahrs: Metrics::get(&m.ahrs_samples),
            tracker: Metrics::get(&m.tracker_reports),
            telegrams: Metrics::get(&m.telegrams_sent),
        }
    }
}

/// The status line: mode, position, rates, subscribers, and the error
/// against truth when the simulator knows it (`truth_error_m`).
pub fn status_line(
    status: &Status,
    now: Totals,
    before: Totals,
    truth_error_m: Option<f64>,
) -> String {
    let m = &status.metrics;
    let snap = status.snapshot();
    let secs = match (now.at, before.at) {
        (Some(a), Some(b)) if a.0 > b.0 => a.secs_since(b),
        _ => f64::NAN,
    };
    let rate = |a: u64, b: u64| (a.saturating_sub(b)) as f64 / secs;
    let mut line = String::with_capacity(200);
    match snap.state {
        Some(s) if s.mode != Mode::Invalid => {
            let _ = write!(
                line,
                "mode={} x={:.6} y={:.6} z={:.6} m sigma={:.3} mm",
                s.mode.as_str(),
                s.position.x,
                s.position.y,
                s.position.z,
                s.sigma_horizontal() * 1e3
            );
        }
        _ => line.push_str("mode=invalid"),
    }
    let _ = write!(
        line,
        " | ahrs {:.0} Hz{} tracker {:.0} Hz{} | {} subscribers, {:.0} telegrams/s",
        rate(now.ahrs, before.ahrs),
        if m.ahrs_open.load(Relaxed) {
            ""
        } else {
            " (device closed)"
        },
        rate(now.tracker, before.tracker),
        if m.tracker_connected.load(Relaxed) {
            ""
        } else {
            " (not connected)"
        },
        Metrics::get(&m.subscribers),
        rate(now.telegrams, before.telegrams),
    );
    if m.ahrs_clock_mapped.load(Relaxed) {
        let _ = write!(
            line,
            " | ahrs clock offset {:+.6} s drift {:+.2} ppm{}",
            m.ahrs_clock_offset_ns.load(Relaxed) as f64 * 1e-9,
            m.ahrs_clock_drift_ppb.load(Relaxed) as f64 * 1e-3,
            if m.ahrs_clock_settled.load(Relaxed) {
                ""
            } else {
                " (settling)"
            }
        );
    }
    if let Some(x) = &snap.estimates {
        let _ = write!(line, " | {}", estimates_text(x, snap.latency_subtracted_ms));
    }
    let e = &snap.engine;
    if e.fixes_rejected + e.reports_late + snap.rewind.rewinds > 0 {
        let _ = write!(
            line,
            " | fixes rejected {} late {} rewound {}",
            e.fixes_rejected, e.reports_late, snap.rewind.rewinds
        );
    }
    if let Some(err) = truth_error_m {
        let _ = write!(line, " | error vs truth {:.3} mm", err * 1e3);
    }
    line
}

/// The time offset's 1 sigma beyond which the status line says the latency
/// estimate is still settling, s: at 1.5 m/s, 0.1 mm of carried fix.
pub const LATENCY_SETTLED_SIGMA_S: f64 = 70e-6;

/// The filter's estimates for the status line: the tracker latency (what
/// was subtracted plus the estimated offset), the AHRS heading error and
/// the accelerometer noise in use.
pub fn estimates_text(x: &Estimates, latency_subtracted_ms: f64) -> String {
    let mut s = String::with_capacity(100);
    if x.time_offset_estimated {
        let _ = write!(
            s,
            "latency {:.2} ms +-{:.2}{}",
            latency_subtracted_ms + x.time_offset_s * 1e3,
            x.time_offset_sigma_s * 1e3,
            if x.time_offset_sigma_s > LATENCY_SETTLED_SIGMA_S {
                " (settling)"
            } else {
                ""
            }
        );
    } else {
        let _ = write!(
            s,
            "latency {:.2} ms (held)",
            latency_subtracted_ms + x.time_offset_s * 1e3
        );
    }
    let _ = write!(
        s,
        " heading error {:+.2} deg +-{:.2} accel noise {:.0} ug/rtHz",
        x.heading_error_rad.to_degrees(),
        x.heading_sigma_rad.to_degrees(),
        x.accel_noise_density / (1e-6 * crate::config::STANDARD_GRAVITY)
    );
    s
}
