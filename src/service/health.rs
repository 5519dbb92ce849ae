//! The health endpoint: the daemon's counters and newest estimate in the
//! Prometheus text exposition format (version 0.0.4), served over HTTP/1.1
//! on a Unix stream socket (`health.socket`) and optionally on a TCP
//! address (`health.http`); `docs/health.md` lists every metric.
//!
//! It reads what the other tasks already keep in [`Status`] (relaxed
//! atomics and the snapshot the fusion task writes), so serving a scrape
//! never touches the fusion task: the per-sample path is not changed by
//! it. One request per connection (`Connection: close`), `GET` or `HEAD`
//! of `/metrics` or `/`, a request head of at most [`MAX_REQUEST`] bytes
//! read within [`READ_TIMEOUT`], at most [`MAX_CONNECTIONS`] at once (a
//! new connection beyond closes the oldest, so idle clients cannot keep a
//! scrape out): whatever a local client does costs the daemon a bounded
//! amount of work and memory. A socket that cannot be made is logged and the daemon runs
//! on without it: monitoring must never take the positioning down.

use std::fmt::Write as _;
use std::io;
use std::os::unix::fs::{FileTypeExt as _, MetadataExt as _};
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering::Relaxed;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt as _, AsyncWrite, AsyncWriteExt as _};
use tokio::net::{TcpListener, TcpStream, UnixListener, UnixStream};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

use crate::config::HealthConfig;
use crate::service::clock::HostClock;
use crate::service::ratelimit::RateLimit;
use crate::service::status::{Metrics, RECORD_FUSED, RECORD_RAW, Status};
use trackfuse_core::engine::NIS_BUCKET_BOUNDS;
use trackfuse_core::fused::Mode;
use trackfuse_core::time::Timestamp;

/// Longest request head (request line and headers) read; a longer one is
/// answered 431.
pub const MAX_REQUEST: usize = 4096;

/// A client has this long to send its request head (else 408) and again
/// to take the response.
pub const READ_TIMEOUT: Duration = Duration::from_secs(2);

/// Bytes read and discarded after a response, at most (see
/// `serve_connection`).
const MAX_DRAIN: usize = 64 * 1024;

/// Connections served at once; a new one beyond closes the oldest.
pub const MAX_CONNECTIONS: usize = 8;

/// The window of the rate gauges (`*_rate_hertz`, the recent NIS mean).
pub const RATE_WINDOW: Duration = Duration::from_secs(1);

/// The content type of the text exposition format.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// The modes by telegram code, with their label values.
const MODES: [Mode; 3] = [Mode::Invalid, Mode::Tracker, Mode::DeadReckoning];

/// What the endpoint reads, and its rate window.
pub struct Health {
    status: Arc<Status>,
    clock: HostClock,
    started: Timestamp,
    static_destinations: usize,
    window: Mutex<RateWindow>,
}

/// Totals at the start of the current window and the rates of the last
/// complete one.
#[derive(Debug, Clone, Copy, Default)]
struct RateWindow {
    at: Option<Timestamp>,
    ahrs: u64,
    tracker: u64,
    telegrams: u64,
    nis_count: u64,
    nis_sum_micro: u64,
    rates: Option<Rates>,
}

#[derive(Debug, Clone, Copy)]
struct Rates {
    ahrs_hz: f64,
    tracker_hz: f64,
    telegrams_hz: f64,
    /// Mean NIS of the fixes accepted in the window (NaN without any).
    nis_mean: f64,
}

impl RateWindow {
    fn roll(&mut self, status: &Status, now: Timestamp) {
        let m = &status.metrics;
        let nis = status.snapshot().engine.innovations;
        let next = RateWindow {
            at: Some(now),
            ahrs: Metrics::get(&m.ahrs_samples),
            tracker: Metrics::get(&m.tracker_reports),
            telegrams: Metrics::get(&m.telegrams_sent),
            nis_count: nis.count,
            nis_sum_micro: nis.sum_micro,
            rates: self.rates,
        };
        if let Some(at) = self.at.filter(|at| now.0 > at.0) {
            let secs = now.secs_since(at);
            let per_s = |a: u64, b: u64| a.saturating_sub(b) as f64 / secs;
            let fixes = next.nis_count.saturating_sub(self.nis_count);
            self.rates = Some(Rates {
                ahrs_hz: per_s(next.ahrs, self.ahrs),
                tracker_hz: per_s(next.tracker, self.tracker),
                telegrams_hz: per_s(next.telegrams, self.telegrams),
                nis_mean: if fixes == 0 {
                    f64::NAN
                } else {
                    next.nis_sum_micro.saturating_sub(self.nis_sum_micro) as f64 * 1e-6
                        / fixes as f64
                },
            });
        }
        *self = RateWindow {
            rates: self.rates,
            ..next
        };
    }
}

impl Health {
    pub fn new(status: Arc<Status>, clock: HostClock, static_destinations: usize) -> Self {
        let started = clock.now();
        let mut window = RateWindow::default();
        window.roll(&status, started);
        Self {
            status,
            clock,
            started,
            static_destinations,
            window: Mutex::new(window),
        }
    }

    fn window(&self) -> std::sync::MutexGuard<'_, RateWindow> {
        self.window.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Closes the current rate window.
    pub fn roll_window(&self) {
        let now = self.clock.now();
        self.window().roll(&self.status, now);
    }

    /// The exposition text, as of now.
    pub fn render(&self) -> String {
        self.render_at(self.clock.now())
    }

    /// The exposition text as of `now` (a host time stamp).
    pub fn render_at(&self, now: Timestamp) -> String {
        let m = &self.status.metrics;
        let snap = self.status.snapshot();
        let e = &snap.engine;
        let rates = self.window().rates;
        let mut x = Exposition::default();

        x.family(
            "trackfuse_build_info",
            "gauge",
            "Always 1; the version of the running daemon in a label.",
        );
        x.sample(
            "trackfuse_build_info",
            &[("version", env!("CARGO_PKG_VERSION"))],
            1.0,
        );
        x.family(
            "trackfuse_start_time_seconds",
            "gauge",
            "When the daemon started, UNIX seconds.",
        );
        x.sample(
            "trackfuse_start_time_seconds",
            &[],
            self.started.as_secs_f64(),
        );
        x.family(
            "trackfuse_uptime_seconds",
            "gauge",
            "Seconds since the daemon started.",
        );
        x.sample(
            "trackfuse_uptime_seconds",
            &[],
            now.secs_since(self.started),
        );

        // The mode and the newest estimate.
        let mode = snap.state.map_or(Mode::Invalid, |s| s.mode);
        x.family("trackfuse_mode", "gauge", "1 for the mode of the newest estimate (0 invalid, 1 tracker, 2 dead reckoning in the telegram), 0 for the others.");
        for candidate in MODES {
            x.sample(
                "trackfuse_mode",
                &[("mode", candidate.as_str())],
                f64::from(u8::from(candidate == mode)),
            );
        }
        x.family(
            "trackfuse_mode_transitions_total",
            "counter",
            "Changes of the published mode, by previous and new mode.",
        );
        for from in MODES {
            for to in MODES {
                if from != to {
                    let n = Metrics::get(
                        &m.mode_transitions[usize::from(from.code())][usize::from(to.code())],
                    );
                    x.counter(
                        "trackfuse_mode_transitions_total",
                        &[("from", from.as_str()), ("to", to.as_str())],
                        n,
                    );
                }
            }
        }
        let (fix_age, estimate_age) = match snap.state {
            Some(s) => {
                let since_estimate = now.secs_since(s.t);
                (
                    s.since_fix_ns
                        .map_or(f64::NAN, |ns| ns as f64 * 1e-9 + since_estimate),
                    since_estimate,
                )
            }
            None => (f64::NAN, f64::NAN),
        };
        x.family(
            "trackfuse_fix_age_seconds",
            "gauge",
            "Seconds since the last accepted tracker fix (NaN before the first).",
        );
        x.sample("trackfuse_fix_age_seconds", &[], fix_age);
        x.family(
            "trackfuse_estimate_age_seconds",
            "gauge",
            "Seconds since the time of the newest estimate (NaN before the first).",
        );
        x.sample("trackfuse_estimate_age_seconds", &[], estimate_age);
        let (position, sigma, sigma_h) = match snap.state {
            Some(s) if s.mode != Mode::Invalid => {
                (s.position.into(), s.sigma.into(), s.sigma_horizontal())
            }
            _ => ([f64::NAN; 3], [f64::INFINITY; 3], f64::INFINITY),
        };
        x.family(
            "trackfuse_position_meters",
            "gauge",
            "Newest position of the reflector in the tracker frame n (NaN while invalid).",
        );
        for (axis, v) in ["x", "y", "z"].into_iter().zip(position) {
            x.sample("trackfuse_position_meters", &[("axis", axis)], v);
        }
        x.family(
            "trackfuse_sigma_meters",
            "gauge",
            "Claimed 1-sigma position uncertainty per axis of n (+Inf while invalid).",
        );
        for (axis, v) in ["x", "y", "z"].into_iter().zip(sigma) {
            x.sample("trackfuse_sigma_meters", &[("axis", axis)], v);
        }
        x.family(
            "trackfuse_sigma_horizontal_meters",
            "gauge",
            "Claimed horizontal 1-sigma, sqrt(sigma_x^2 + sigma_y^2), as OUT.csv's sigma_m.",
        );
        x.sample("trackfuse_sigma_horizontal_meters", &[], sigma_h);

        // Inputs and output.
        x.family(
            "trackfuse_ahrs_samples_total",
            "counter",
            "AHRS samples decoded from the device.",
        );
        x.counter(
            "trackfuse_ahrs_samples_total",
            &[],
            Metrics::get(&m.ahrs_samples),
        );
        x.family(
            "trackfuse_tracker_reports_total",
            "counter",
            "Tracker reports (fixes and lost) decoded from the connection.",
        );
        x.counter(
            "trackfuse_tracker_reports_total",
            &[],
            Metrics::get(&m.tracker_reports),
        );
        x.family(
            "trackfuse_telegrams_sent_total",
            "counter",
            "Datagrams sent: pose telegrams and SICK messages.",
        );
        x.counter(
            "trackfuse_telegrams_sent_total",
            &[],
            Metrics::get(&m.telegrams_sent),
        );
        x.family(
            "trackfuse_timer_estimates_total",
            "counter",
            "Estimates made on the timer while the AHRS was silent.",
        );
        x.counter(
            "trackfuse_timer_estimates_total",
            &[],
            Metrics::get(&m.timer_estimates),
        );
        let rate = |f: fn(&Rates) -> f64| rates.as_ref().map_or(f64::NAN, f);
        x.family(
            "trackfuse_ahrs_rate_hertz",
            "gauge",
            "AHRS samples per second over the last second.",
        );
        x.sample("trackfuse_ahrs_rate_hertz", &[], rate(|r| r.ahrs_hz));
        x.family(
            "trackfuse_tracker_rate_hertz",
            "gauge",
            "Tracker reports per second over the last second.",
        );
        x.sample("trackfuse_tracker_rate_hertz", &[], rate(|r| r.tracker_hz));
        x.family(
            "trackfuse_telegram_rate_hertz",
            "gauge",
            "Datagrams sent per second over the last second.",
        );
        x.sample(
            "trackfuse_telegram_rate_hertz",
            &[],
            rate(|r| r.telegrams_hz),
        );
        x.family(
            "trackfuse_subscribers",
            "gauge",
            "Subscribers holding a lease.",
        );
        x.sample(
            "trackfuse_subscribers",
            &[],
            Metrics::get(&m.subscribers) as f64,
        );
        x.family(
            "trackfuse_static_destinations",
            "gauge",
            "Static destinations (output.destinations and output.sick_destinations).",
        );
        x.sample(
            "trackfuse_static_destinations",
            &[],
            self.static_destinations as f64,
        );
        x.family(
            "trackfuse_subscriptions_refused_total",
            "counter",
            "Subscription requests refused (outside output.allow, malformed, table full).",
        );
        x.counter(
            "trackfuse_subscriptions_refused_total",
            &[],
            Metrics::get(&m.subscriptions_refused),
        );

        x.family(
            "trackfuse_dropped_total",
            "counter",
            "Input or output dropped, refused or skipped, by reason.",
        );
        let lost = |i: usize| Metrics::get(&m.record[i].rows_lost);
        let drops: [(&str, u64); 14] = [
            ("source_channel_full", Metrics::get(&m.source_drops)),
            ("estimate_channel_full", Metrics::get(&m.estimate_drops)),
            ("recorder_full", Metrics::get(&m.record_drops)),
            ("recorder_write_failed", lost(RECORD_FUSED)),
            ("capture_write_failed", lost(RECORD_RAW)),
            ("log_line", crate::service::logging::dropped_lines()),
            ("send_error", Metrics::get(&m.send_errors)),
            ("ahrs_bad_frame", Metrics::get(&m.ahrs_bad_lines)),
            ("tracker_bad_line", Metrics::get(&m.tracker_bad_lines)),
            ("fix_outside_gate", e.fixes_rejected),
            ("report_late", e.reports_late),
            ("report_refused", e.reports_rejected),
            ("report_queue_overflow", e.reports_overflowed),
            ("ahrs_refused", e.ahrs_rejected),
        ];
        for (reason, n) in drops {
            x.counter("trackfuse_dropped_total", &[("reason", reason)], n);
        }

        // The recorders (`[record]`, docs/daemon.md "Recording").
        let recorders = [("fused", RECORD_FUSED), ("raw", RECORD_RAW)];
        if recorders
            .iter()
            .any(|(_, i)| m.record[*i].enabled.load(Relaxed))
        {
            x.family(
                "trackfuse_record_ok",
                "gauge",
                "1 while the recorder's files are open and its last write went through; 0 while it cannot make its directory or write (disk full).",
            );
            for (name, i) in recorders {
                let r = &m.record[i];
                if r.enabled.load(Relaxed) {
                    x.sample(
                        "trackfuse_record_ok",
                        &[("recorder", name)],
                        f64::from(u8::from(r.ok.load(Relaxed))),
                    );
                }
            }
            x.family(
                "trackfuse_record_write_errors_total",
                "counter",
                "Failed writes of a recorder (or attempts to make its directory and files); each is retried.",
            );
            for (name, i) in recorders {
                let r = &m.record[i];
                if r.enabled.load(Relaxed) {
                    x.counter(
                        "trackfuse_record_write_errors_total",
                        &[("recorder", name)],
                        Metrics::get(&r.write_errors),
                    );
                }
            }
        }

        // The fleet manager's broker (`[mqtt]`, docs/mqtt.md).
        if let Some(q) = m.mqtt.get() {
            x.family(
                "trackfuse_mqtt_connected",
                "gauge",
                "1 while the MQTT broker connection is up.",
            );
            x.sample(
                "trackfuse_mqtt_connected",
                &[],
                f64::from(u8::from(q.connected.load(Relaxed))),
            );
            for (name, help, n) in [
                (
                    "trackfuse_mqtt_published_total",
                    "VDA 5050 visualization messages handed to the broker connection.",
                    &q.published,
                ),
                (
                    "trackfuse_mqtt_dropped_total",
                    "visualization messages dropped (broker unreachable, connection not keeping up).",
                    &q.dropped,
                ),
                (
                    "trackfuse_mqtt_connects_total",
                    "Connections the broker acknowledged.",
                    &q.connects,
                ),
                (
                    "trackfuse_mqtt_connection_errors_total",
                    "Connection attempts or connections that failed.",
                    &q.connection_errors,
                ),
            ] {
                x.family(name, "counter", help);
                x.counter(name, &[], Metrics::get(n));
            }
        }

        // The devices.
        let flag = |b: &std::sync::atomic::AtomicBool| f64::from(u8::from(b.load(Relaxed)));
        x.family(
            "trackfuse_ahrs_device_open",
            "gauge",
            "1 while the AHRS device is open.",
        );
        x.sample("trackfuse_ahrs_device_open", &[], flag(&m.ahrs_open));
        x.family(
            "trackfuse_ahrs_device_opens_total",
            "counter",
            "Times the AHRS device was opened.",
        );
        x.counter(
            "trackfuse_ahrs_device_opens_total",
            &[],
            Metrics::get(&m.ahrs_opens),
        );
        x.family(
            "trackfuse_tracker_connected",
            "gauge",
            "1 while the tracker connection is up.",
        );
        x.sample(
            "trackfuse_tracker_connected",
            &[],
            flag(&m.tracker_connected),
        );
        x.family(
            "trackfuse_tracker_connects_total",
            "counter",
            "Connections made to the tracker.",
        );
        x.counter(
            "trackfuse_tracker_connects_total",
            &[],
            Metrics::get(&m.tracker_connects),
        );
        let mapped = m.ahrs_clock_mapped.load(Relaxed);
        let if_mapped = |v: f64| if mapped { v } else { f64::NAN };
        x.family(
            "trackfuse_ahrs_clock_mapped",
            "gauge",
            "1 when the AHRS sends its own time and it is mapped onto the host clock.",
        );
        x.sample(
            "trackfuse_ahrs_clock_mapped",
            &[],
            f64::from(u8::from(mapped)),
        );
        x.family(
            "trackfuse_ahrs_clock_offset_seconds",
            "gauge",
            "Host time minus AHRS device time at the newest sample (NaN when not mapped).",
        );
        x.sample(
            "trackfuse_ahrs_clock_offset_seconds",
            &[],
            if_mapped(m.ahrs_clock_offset_ns.load(Relaxed) as f64 * 1e-9),
        );
        x.family("trackfuse_ahrs_clock_drift_ppm", "gauge", "Rate error of the AHRS clock against the host's, parts per million (NaN when not mapped).");
        x.sample(
            "trackfuse_ahrs_clock_drift_ppm",
            &[],
            if_mapped(m.ahrs_clock_drift_ppb.load(Relaxed) as f64 * 1e-3),
        );
        x.family(
            "trackfuse_ahrs_clock_settled",
            "gauge",
            "1 once the AHRS clock's drift estimate has settled (about 12 s); 0 before, or when not mapped.",
        );
        x.sample(
            "trackfuse_ahrs_clock_settled",
            &[],
            f64::from(u8::from(mapped && m.ahrs_clock_settled.load(Relaxed))),
        );

        // The filter.
        x.family(
            "trackfuse_fused_samples_total",
            "counter",
            "AHRS samples fused by the engine.",
        );
        x.counter("trackfuse_fused_samples_total", &[], e.ahrs_samples);
        x.family(
            "trackfuse_fixes_accepted_total",
            "counter",
            "Tracker fixes used (through the gate, or to initialise or reset the position).",
        );
        x.counter("trackfuse_fixes_accepted_total", &[], e.fixes_accepted);
        x.family(
            "trackfuse_lost_reports_total",
            "counter",
            "Tracker reports saying the beam is lost.",
        );
        x.counter("trackfuse_lost_reports_total", &[], e.lost_reports);
        x.family(
            "trackfuse_reacquisitions_total",
            "counter",
            "Fixes reacquired after an occlusion or a rejection streak.",
        );
        x.counter("trackfuse_reacquisitions_total", &[], e.reacquisitions);
        x.family(
            "trackfuse_filter_resets_total",
            "counter",
            "Re-initialisations of the position after persistent rejection or an invalid period.",
        );
        x.counter("trackfuse_filter_resets_total", &[], e.resets);
        x.family(
            "trackfuse_filter_agreeing_resets_total",
            "counter",
            "Of those, the ones made from three consecutive fixes outside the gate that agreed with each other (a reacquisition after dead reckoning drifted past the gate, or an AHRS heading step).",
        );
        x.counter("trackfuse_filter_agreeing_resets_total", &[], e.run_resets);

        // What the filter has found about the installation (NaN before
        // the first fix).
        let est = snap.estimates;
        let or_nan = |f: &dyn Fn(&trackfuse_core::engine::Estimates) -> f64| {
            est.as_ref().map_or(f64::NAN, f)
        };
        x.family(
            "trackfuse_tracker_latency_seconds",
            "gauge",
            "The tracker's latency against the AHRS: tracker.latency_ms (subtracted from every fix's time) plus the offset the filter estimates.",
        );
        let subtracted = snap.latency_subtracted_ms * 1e-3;
        x.sample(
            "trackfuse_tracker_latency_seconds",
            &[],
            or_nan(&|e| subtracted + e.time_offset_s),
        );
        x.family(
            "trackfuse_tracker_latency_sigma_seconds",
            "gauge",
            "1 sigma of that estimate (0 when held at tracker.latency_ms).",
        );
        x.sample(
            "trackfuse_tracker_latency_sigma_seconds",
            &[],
            or_nan(&|e| e.time_offset_sigma_s),
        );
        x.family(
            "trackfuse_ahrs_heading_error_degrees",
            "gauge",
            "The AHRS heading minus the heading the alignment was made with, as the filter estimates it.",
        );
        x.sample(
            "trackfuse_ahrs_heading_error_degrees",
            &[],
            or_nan(&|e| e.heading_error_rad.to_degrees()),
        );
        x.family(
            "trackfuse_ahrs_heading_error_sigma_degrees",
            "gauge",
            "1 sigma of that estimate.",
        );
        x.sample(
            "trackfuse_ahrs_heading_error_sigma_degrees",
            &[],
            or_nan(&|e| e.heading_sigma_rad.to_degrees()),
        );
        x.family(
            "trackfuse_accel_noise_ug_per_rthz",
            "gauge",
            "The accelerometer white noise density, ug/sqrt(Hz): in use (at least the configured, raised to what dead reckoning through virtual occlusions shows) and configured.",
        );
        let micro_g = 1e-6 * crate::config::STANDARD_GRAVITY;
        x.sample(
            "trackfuse_accel_noise_ug_per_rthz",
            &[("density", "in_use")],
            or_nan(&|e| e.accel_noise_density / micro_g),
        );
        x.sample(
            "trackfuse_accel_noise_ug_per_rthz",
            &[("density", "configured")],
            or_nan(&|e| e.accel_noise_configured / micro_g),
        );
        x.family(
            "trackfuse_accel_noise_probes_total",
            "counter",
            "Virtual occlusions that measured the accelerometer noise.",
        );
        x.counter(
            "trackfuse_accel_noise_probes_total",
            &[],
            est.map_or(0, |e| e.accel_noise_probes),
        );
        x.family(
            "trackfuse_late_fixes_rewound_total",
            "counter",
            "Late fixes applied by rewinding the engine.",
        );
        x.counter(
            "trackfuse_late_fixes_rewound_total",
            &[],
            snap.rewind.rewinds,
        );
        let nis = e.innovations;
        x.family("trackfuse_fix_nis", "histogram", "Normalised innovation squared of the fixes accepted by the gate; an honest filter follows chi-square with 3 degrees of freedom (mean 3).");
        let mut bound = String::with_capacity(16);
        for (b, n) in NIS_BUCKET_BOUNDS.iter().zip(nis.le) {
            bound.clear();
            let _ = write!(bound, "{b}");
            x.counter("trackfuse_fix_nis_bucket", &[("le", &bound)], n);
        }
        x.counter("trackfuse_fix_nis_bucket", &[("le", "+Inf")], nis.count);
        x.sample("trackfuse_fix_nis_sum", &[], nis.sum());
        x.counter("trackfuse_fix_nis_count", &[], nis.count);
        x.family(
            "trackfuse_fix_nis_recent_mean",
            "gauge",
            "Mean NIS of the fixes accepted in the last second (NaN without any).",
        );
        x.sample("trackfuse_fix_nis_recent_mean", &[], rate(|r| r.nis_mean));
        x.out
    }
}

/// Writes the text format: `# HELP`, `# TYPE`, then `name{labels} value`.
#[derive(Default)]
struct Exposition {
    out: String,
}

impl Exposition {
    fn family(&mut self, name: &str, kind: &str, help: &str) {
        // HELP text escapes backslash and newline only.
        let help = help.replace('\\', "\\\\").replace('\n', "\\n");
        let _ = writeln!(self.out, "# HELP {name} {help}\n# TYPE {name} {kind}");
    }

    fn labels(&mut self, name: &str, labels: &[(&str, &str)]) {
        self.out.push_str(name);
        if labels.is_empty() {
            return;
        }
        self.out.push('{');
        for (i, (k, v)) in labels.iter().enumerate() {
            if i > 0 {
                self.out.push(',');
            }
            let _ = write!(self.out, "{k}=\"");
            for c in v.chars() {
                match c {
                    '\\' => self.out.push_str("\\\\"),
                    '"' => self.out.push_str("\\\""),
                    '\n' => self.out.push_str("\\n"),
                    c => self.out.push(c),
                }
            }
            self.out.push('"');
        }
        self.out.push('}');
    }

    fn sample(&mut self, name: &str, labels: &[(&str, &str)], value: f64) {
        self.labels(name, labels);
        self.out.push(' ');
        push_value(&mut self.out, value);
        self.out.push('\n');
    }

    /// A counter as an exact integer (an f64 would round beyond 2^53).
    fn counter(&mut self, name: &str, labels: &[(&str, &str)], value: u64) {
        self.labels(name, labels);
        let _ = writeln!(self.out, " {value}");
    }
}

/// A value as the format spells it: `NaN`, `+Inf`, `-Inf`, or a number
/// that parses back to the same f64.
fn push_value(out: &mut String, v: f64) {
    if v.is_nan() {
        out.push_str("NaN");
    } else if v == f64::INFINITY {
        out.push_str("+Inf");
    } else if v == f64::NEG_INFINITY {
        out.push_str("-Inf");
    } else {
        let _ = write!(out, "{v}");
    }
}

/// One sample of an exposition: `name{labels} value`.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub name: String,
    pub labels: Vec<(String, String)>,
    pub value: f64,
}

impl Sample {
    pub fn label(&self, key: &str) -> Option<&str> {
        self.labels
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}

/// Parses the samples of a text exposition (comments and blank lines
/// skipped; an optional time stamp after the value ignored); the error
/// names the line.
pub fn parse_exposition(text: &str) -> Result<Vec<Sample>, String> {
    let mut samples = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim_end();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |why: &str| format!("line {}: {why}: {line:?}", i + 1);
        let name_end = line
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == ':'))
            .unwrap_or(line.len());
        let name = &line[..name_end];
        if name.is_empty() || name.starts_with(|c: char| c.is_ascii_digit()) {
            return Err(bad("no metric name"));
        }
        let mut rest = &line[name_end..];
        let mut labels = Vec::new();
        if let Some(body) = rest.strip_prefix('{') {
            let mut chars = body.char_indices();
            let mut key = String::new();
            let end;
            loop {
                let Some((j, c)) = chars.next() else {
                    return Err(bad("unterminated labels"));
                };
                match c {
                    '}' if key.trim().is_empty() => {
                        end = j + 1;
                        break;
                    }
                    ',' if key.trim().is_empty() => {}
                    '=' => {
                        if chars.next().map(|(_, c)| c) != Some('"') {
                            return Err(bad("a label value must be quoted"));
                        }
                        let mut value = String::new();
                        loop {
                            match chars.next() {
                                Some((_, '"')) => break,
                                Some((_, '\\')) => match chars.next() {
                                    Some((_, 'n')) => value.push('\n'),
                                    Some((_, c)) => value.push(c),
                                    None => return Err(bad("unterminated label value")),
                                },
                                Some((_, c)) => value.push(c),
                                None => return Err(bad("unterminated label value")),
                            }
                        }
                        labels.push((key.trim().to_string(), value));
                        key.clear();
                    }
                    c => key.push(c),
                }
            }
            rest = &body[end..];
        }
        let value_text = rest
            .split_whitespace()
            .next()
            .ok_or_else(|| bad("no value"))?;
        let value = match value_text {
            "+Inf" | "Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            "NaN" => f64::NAN,
            v => v
                .parse::<f64>()
                .map_err(|_| bad("the value is not a number"))?,
        };
        samples.push(Sample {
            name: name.to_string(),
            labels,
            value,
        });
    }
    Ok(samples)
}

// ---------------------------------------------------------------------------
// Serving.
// ---------------------------------------------------------------------------

/// Binds what `config` asks for and spawns the endpoint on the current
/// runtime; `None` (after logging why) when there is nothing to serve.
/// The socket file is removed when the task is dropped (at shutdown).
pub fn start(
    config: Option<&HealthConfig>,
    status: Arc<Status>,
    clock: HostClock,
    static_destinations: usize,
) -> Option<JoinHandle<()>> {
    let config = config?;
    let unix = config
        .socket
        .as_deref()
        .and_then(|path| match bind_unix(path) {
            Ok(l) => {
                tracing::info!(
                    "health endpoint on {} (curl --unix-socket {} http://localhost/metrics)",
                    path.display(),
                    path.display()
                );
                Some(l)
            }
            Err(e) => {
                tracing::error!(
                    "health endpoint: cannot serve on {}: {e}; running without it",
                    path.display()
                );
                None
            }
        });
    let tcp = config.http.and_then(|addr| {
        let bound = std::net::TcpListener::bind(addr)
            .and_then(|l| l.set_nonblocking(true).map(|()| l))
            .and_then(TcpListener::from_std);
        match bound {
            Ok(l) => {
                let local = l.local_addr().map_or(addr, |a| a);
                tracing::info!("health endpoint on http://{local}/metrics");
                Some(l)
            }
            Err(e) => {
                tracing::error!(
                    "health endpoint: cannot listen on {addr}: {e}; running without it"
                );
                None
            }
        }
    });
    if unix.is_none() && tcp.is_none() {
        return None;
    }
    let health = Arc::new(Health::new(status, clock, static_destinations));
    Some(tokio::spawn(serve(health, unix, tcp)))
}

/// A bound Unix listener and the file it made: removed on drop, unless
/// something else has replaced it since.
struct UnixEndpoint {
    listener: UnixListener,
    path: PathBuf,
    inode: (u64, u64),
}

impl Drop for UnixEndpoint {
    fn drop(&mut self) {
        let ours =
            std::fs::symlink_metadata(&self.path).is_ok_and(|m| (m.dev(), m.ino()) == self.inode);
        if ours {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Binds `path`, replacing a stale socket file (one nobody answers on, as
/// a daemon that was killed leaves); a live socket or any other kind of
/// file is left alone and reported.
fn bind_unix(path: &Path) -> io::Result<UnixEndpoint> {
    if let Ok(meta) = std::fs::symlink_metadata(path) {
        if !meta.file_type().is_socket() {
            return Err(io::Error::new(
                io::ErrorKind::AlreadyExists,
                "the path exists and is not a socket",
            ));
        }
        match std::os::unix::net::UnixStream::connect(path) {
            Ok(_) => {
                return Err(io::Error::new(
                    io::ErrorKind::AddrInUse,
                    "another process is serving on it",
                ));
            }
            Err(_) => std::fs::remove_file(path)?,
        }
    }
    let listener = UnixListener::bind(path)?;
    // The endpoint is read-only: who may connect is decided by the
    // directory's permissions (systemd's RuntimeDirectoryMode).
    chmod_socket(path, 0o666)?;
    let meta = std::fs::symlink_metadata(path)?;
    Ok(UnixEndpoint {
        listener,
        path: path.to_path_buf(),
        inode: (meta.dev(), meta.ino()),
    })
}

/// Sets the mode of the socket file at `path` without following a
/// symlink: whatever replaced the socket between `bind` and here (the
/// directory may be writable by others), the mode of no other file is
/// changed. (`fchmod` on the socket's descriptor would not do: it changes
/// the socket, not the file `bind` made.)
fn chmod_socket(path: &Path, mode: u32) -> io::Result<()> {
    use nix::sys::stat::{FchmodatFlags, Mode, fchmodat};
    let meta = std::fs::symlink_metadata(path)?;
    if !meta.file_type().is_socket() {
        return Err(io::Error::new(
            io::ErrorKind::AlreadyExists,
            "the path was replaced by something that is not a socket",
        ));
    }
    fchmodat(
        None,
        path,
        Mode::from_bits_truncate(mode),
        FchmodatFlags::NoFollowSymlink,
    )
    .map_err(io::Error::from)
}

async fn accept_unix(l: &Option<UnixEndpoint>) -> io::Result<UnixStream> {
    match l {
        Some(e) => e.listener.accept().await.map(|(s, _)| s),
        None => std::future::pending().await,
    }
}

async fn accept_tcp(l: &Option<TcpListener>) -> io::Result<TcpStream> {
    match l {
        Some(l) => l.accept().await.map(|(s, _)| s),
        None => std::future::pending().await,
    }
}

async fn serve(health: Arc<Health>, unix: Option<UnixEndpoint>, tcp: Option<TcpListener>) {
    let mut slots = Slots::default();
    let mut window = tokio::time::interval(RATE_WINDOW);
    window.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    window.tick().await;
    let mut accept_failed = RateLimit::per_second();
    loop {
        tokio::select! {
            _ = window.tick() => health.roll_window(),
            s = accept_unix(&unix) => match s {
                Ok(s) => slots.dispatch(&health, s),
                Err(e) => accept_error(&mut accept_failed, &health, e).await,
            },
            s = accept_tcp(&tcp) => match s {
                Ok(s) => slots.dispatch(&health, s),
                Err(e) => accept_error(&mut accept_failed, &health, e).await,
            },
        }
    }
}

/// Out of descriptors, say: logged, and a pause so the loop does not spin.
async fn accept_error(limit: &mut RateLimit, health: &Health, e: io::Error) {
    if let Some(n) = limit.check(health.clock.now()) {
        tracing::warn!(
            "health endpoint: accept failed: {e}{}",
            crate::service::source::suppressed(n)
        );
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
}

/// The connections being served, oldest first, each by its id and the
/// sender whose drop closes it.
type Active = std::collections::VecDeque<(u64, oneshot::Sender<()>)>;

#[derive(Default)]
struct Slots {
    next_id: u64,
    active: Arc<Mutex<Active>>,
}

impl Slots {
    /// Serves `stream` in a task of its own. With [`MAX_CONNECTIONS`]
    /// already open, the oldest is closed first: a scrape is over in well
    /// under a millisecond, so the oldest is a client that connected and
    /// then sent or read nothing, and however many of those there are,
    /// they can never keep a scrape out (each holds at most a request
    /// buffer of [`MAX_REQUEST`] bytes, and at most [`MAX_CONNECTIONS`] are
    /// held).
    fn dispatch<S>(&mut self, health: &Arc<Health>, stream: S)
    where
        S: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        let id = self.next_id;
        self.next_id += 1;
        let (close, closed) = oneshot::channel();
        {
            let mut active = lock(&self.active);
            while active.len() >= MAX_CONNECTIONS {
                // Dropping the sender wakes the task, which drops the
                // stream unanswered.
                active.pop_front();
            }
            active.push_back((id, close));
        }
        let (health, active) = (health.clone(), self.active.clone());
        tokio::spawn(async move {
            tokio::select! {
                () = serve_connection(&health, stream) => {}
                _ = closed => {}
            }
            lock(&active).retain(|(i, _)| *i != id);
        });
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// What a request head asks for.
#[derive(Debug, PartialEq, Eq)]
enum Request {
    Metrics { head_only: bool },
    Error(u16, &'static str, &'static str),
}

/// Reads one request head and answers it.
async fn serve_connection<S>(health: &Health, mut stream: S)
where
    S: AsyncRead + AsyncWrite + Unpin,
{
    let mut buf = vec![0u8; MAX_REQUEST];
    let request = match tokio::time::timeout(READ_TIMEOUT, read_head(&mut stream, &mut buf)).await {
        Err(_) => Request::Error(408, "Request Timeout", "no complete request within 2 s\n"),
        Ok(Err(_)) | Ok(Ok(Head::Closed)) => return,
        Ok(Ok(Head::TooLarge)) => Request::Error(
            431,
            "Request Header Fields Too Large",
            "the request head is longer than 4096 bytes\n",
        ),
        Ok(Ok(Head::Complete(n))) => parse_request(&buf[..n]),
    };
    let bytes = match request {
        Request::Metrics { head_only } => {
            let body = health.render();
            let mut r = response(200, "OK", &body, false);
            if head_only {
                r.truncate(r.len() - body.len());
            }
            r
        }
        Request::Error(code, reason, body) => response(code, reason, body, true),
    };
    let _ = tokio::time::timeout(READ_TIMEOUT, async {
        stream.write_all(&bytes).await?;
        stream.shutdown().await?;
        // Read what the client still sends until it closes: closing with
        // unread input resets the connection, which can destroy the
        // response before the client reads it (a 431 to an oversized head).
        let mut left = MAX_DRAIN;
        while left > 0 {
            let n = stream.read(&mut buf).await?;
            if n == 0 {
                break;
            }
            left = left.saturating_sub(n);
        }
        Ok::<(), io::Error>(())
    })
    .await;
}

enum Head {
    /// The head, including its blank line, is `buf[..n]`.
    Complete(usize),
    TooLarge,
    /// The peer closed (or sent an incomplete head and closed).
    Closed,
}

async fn read_head<S: AsyncRead + Unpin>(stream: &mut S, buf: &mut [u8]) -> io::Result<Head> {
    let mut n = 0;
    loop {
        if n == buf.len() {
            return Ok(Head::TooLarge);
        }
        let got = stream.read(&mut buf[n..]).await?;
        if got == 0 {
            return Ok(Head::Closed);
        }
        let from = n.saturating_sub(3);
        n += got;
        if let Some(end) = head_end(&buf[from..n]) {
            return Ok(Head::Complete(from + end));
        }
    }
}

/// End of the head (after the blank line), tolerating bare LF line ends.
fn head_end(b: &[u8]) -> Option<usize> {
    (0..b.len()).find_map(|i| {
        if b[i..].starts_with(b"\r\n\r\n") {
            Some(i + 4)
        } else if b[i..].starts_with(b"\n\n") {
            Some(i + 2)
        } else {
            None
        }
    })
}

fn parse_request(head: &[u8]) -> Request {
    let bad = Request::Error(400, "Bad Request", "expected \"GET /metrics HTTP/1.1\"\n");
    let Ok(text) = std::str::from_utf8(head) else {
        return bad;
    };
    let line = text.lines().next().unwrap_or("");
    let mut parts = line.split(' ');
    let (Some(method), Some(target), Some(version), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return bad;
    };
    if version != "HTTP/1.1" && version != "HTTP/1.0" {
        return bad;
    }
    let head_only = match method {
        "GET" => false,
        "HEAD" => true,
        _ => return Request::Error(405, "Method Not Allowed", "only GET and HEAD\n"),
    };
    let path = target.split('?').next().unwrap_or("");
    match path {
        "/" | "/metrics" => Request::Metrics { head_only },
        _ => Request::Error(404, "Not Found", "try /metrics\n"),
    }
}

/// A whole HTTP/1.1 response; `Connection: close`, as every connection
/// serves one request.
fn response(code: u16, reason: &str, body: &str, plain_text: bool) -> Vec<u8> {
    let content_type = if plain_text {
        "text/plain; charset=utf-8"
    } else {
        CONTENT_TYPE
    };
    let mut r = format!(
        "HTTP/1.1 {code} {reason}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n",
        body.len()
    );
    if code == 405 {
        r.push_str("Allow: GET, HEAD\r\n");
    }
    r.push_str("\r\n");
    r.push_str(body);
    r.into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::status::Snapshot;
    use nalgebra::{Matrix3, Vector3};
    use trackfuse_core::fused::FusedState;

    fn health_with(state: Option<FusedState>) -> (Health, Arc<Status>) {
        let status = Arc::new(Status::default());
        let mut snap = Snapshot {
            state,
            ..Snapshot::default()
        };
        snap.engine.innovations.record(1.0);
        snap.engine.innovations.record(5.0);
        snap.engine.fixes_rejected = 4;
        status.set_snapshot(snap);
        (Health::new(status.clone(), HostClock::new(), 2), status)
    }

    fn find<'a>(s: &'a [Sample], name: &str, labels: &[(&str, &str)]) -> &'a Sample {
        s.iter()
            .find(|x| x.name == name && labels.iter().all(|(k, v)| x.label(k) == Some(*v)))
            .unwrap_or_else(|| panic!("no {name} {labels:?}"))
    }

    #[test]
    fn every_sample_parses_back_with_help_and_type() {
        let now = HostClock::new().now();
        let state = FusedState {
            t: Timestamp(now.0 - 2_000_000),
            mode: Mode::DeadReckoning,
            position: Vector3::new(1.5, -2.0, 0.25),
            velocity: Vector3::zeros(),
            sigma: Vector3::new(3e-3, 4e-3, 1e-3),
            c_b_n: Matrix3::identity(),
            since_fix_ns: Some(1_500_000_000),
            reacquired_jump_m: None,
        };
        let (h, status) = health_with(Some(state));
        status.metrics.note_mode(Mode::Invalid);
        status.metrics.note_mode(Mode::Tracker);
        status.metrics.note_mode(Mode::DeadReckoning);
        status.metrics.note_mode(Mode::DeadReckoning);
        Metrics::add(&status.metrics.send_errors, 7);
        let text = h.render_at(now);
        let samples = parse_exposition(&text).unwrap();
        let typed: Vec<&str> = text
            .lines()
            .filter_map(|l| l.strip_prefix("# TYPE "))
            .filter_map(|l| l.split(' ').next())
            .collect();
        let helped = text.lines().filter(|l| l.starts_with("# HELP ")).count();
        assert_eq!(helped, typed.len());
        for s in &samples {
            let family = ["_bucket", "_sum", "_count"]
                .iter()
                .find_map(|suffix| s.name.strip_suffix(suffix).filter(|f| typed.contains(f)))
                .unwrap_or(&s.name);
            assert!(typed.contains(&family), "{} has no TYPE", s.name);
        }
        let v = |name: &str, labels: &[(&str, &str)]| find(&samples, name, labels).value;
        assert_eq!(v("trackfuse_mode", &[("mode", "dead_reckoning")]), 1.0);
        assert_eq!(v("trackfuse_mode", &[("mode", "tracker")]), 0.0);
        let t = |from, to| {
            v(
                "trackfuse_mode_transitions_total",
                &[("from", from), ("to", to)],
            )
        };
        assert_eq!(t("invalid", "tracker"), 1.0);
        assert_eq!(t("tracker", "dead_reckoning"), 1.0);
        assert_eq!(t("dead_reckoning", "tracker"), 0.0);
        assert!((v("trackfuse_fix_age_seconds", &[]) - 1.502).abs() < 1e-9);
        assert!((v("trackfuse_sigma_horizontal_meters", &[]) - 5e-3).abs() < 1e-12);
        assert_eq!(v("trackfuse_position_meters", &[("axis", "y")]), -2.0);
        assert_eq!(
            v("trackfuse_dropped_total", &[("reason", "send_error")]),
            7.0
        );
        assert_eq!(
            v("trackfuse_dropped_total", &[("reason", "fix_outside_gate")]),
            4.0
        );
        assert_eq!(v("trackfuse_fix_nis_bucket", &[("le", "1.213")]), 1.0);
        assert_eq!(v("trackfuse_fix_nis_bucket", &[("le", "6.251")]), 2.0);
        assert_eq!(v("trackfuse_fix_nis_bucket", &[("le", "+Inf")]), 2.0);
        assert_eq!(v("trackfuse_fix_nis_sum", &[]), 6.0);
        assert_eq!(v("trackfuse_static_destinations", &[]), 2.0);
        assert!(v("trackfuse_ahrs_clock_offset_seconds", &[]).is_nan());
        assert_eq!(
            find(&samples, "trackfuse_build_info", &[]).label("version"),
            Some(env!("CARGO_PKG_VERSION"))
        );
    }

    #[test]
    fn mqtt_counters_appear_once_the_publisher_runs() {
        let (h, status) = health_with(None);
        let samples = parse_exposition(&h.render()).unwrap();
        assert!(
            samples
                .iter()
                .all(|s| !s.name.starts_with("trackfuse_mqtt"))
        );
        let q = Arc::new(crate::service::mqtt::MqttMetrics::default());
        q.published.store(41, Relaxed);
        q.dropped.store(3, Relaxed);
        q.connected.store(true, Relaxed);
        status.metrics.mqtt.set(q).unwrap();
        let samples = parse_exposition(&h.render()).unwrap();
        assert_eq!(
            find(&samples, "trackfuse_mqtt_published_total", &[]).value,
            41.0
        );
        assert_eq!(
            find(&samples, "trackfuse_mqtt_dropped_total", &[]).value,
            3.0
        );
        assert_eq!(find(&samples, "trackfuse_mqtt_connected", &[]).value, 1.0);
        assert_eq!(
            find(&samples, "trackfuse_mqtt_connects_total", &[]).value,
            0.0
        );
    }

    #[test]
    fn without_an_estimate_the_mode_is_invalid_and_ages_are_nan() {
        let (h, _) = health_with(None);
        let samples = parse_exposition(&h.render()).unwrap();
        assert_eq!(
            find(&samples, "trackfuse_mode", &[("mode", "invalid")]).value,
            1.0
        );
        assert!(
            find(&samples, "trackfuse_fix_age_seconds", &[])
                .value
                .is_nan()
        );
        assert_eq!(
            find(&samples, "trackfuse_sigma_meters", &[("axis", "x")]).value,
            f64::INFINITY
        );
    }

    #[test]
    fn rate_window_counts_per_second() {
        let status = Status::default();
        let mut w = RateWindow::default();
        w.roll(&status, Timestamp(0));
        Metrics::add(&status.metrics.ahrs_samples, 400);
        Metrics::add(&status.metrics.telegrams_sent, 100);
        let mut snap = status.snapshot();
        snap.engine.innovations.record(2.0);
        snap.engine.innovations.record(4.0);
        status.set_snapshot(snap);
        w.roll(&status, Timestamp(2_000_000_000));
        let r = w.rates.unwrap();
        assert_eq!(
            (r.ahrs_hz, r.telegrams_hz, r.tracker_hz),
            (200.0, 50.0, 0.0)
        );
        assert!((r.nis_mean - 3.0).abs() < 1e-9);
        w.roll(&status, Timestamp(3_000_000_000));
        assert!(w.rates.unwrap().nis_mean.is_nan());
        assert_eq!(w.rates.unwrap().ahrs_hz, 0.0);
    }

    #[test]
    fn label_values_are_escaped_and_parse_back() {
        let mut x = Exposition::default();
        x.family("a", "gauge", "h");
        x.sample("a", &[("k", "q\"b\\n\nz"), ("j", "")], -1.5e-7);
        x.sample("a", &[], f64::NEG_INFINITY);
        let s = parse_exposition(&x.out).unwrap();
        assert_eq!(
            s[0].labels,
            [
                ("k".into(), "q\"b\\n\nz".into()),
                ("j".into(), String::new())
            ]
        );
        assert_eq!(s[0].value, -1.5e-7);
        assert_eq!(s[1].value, f64::NEG_INFINITY);
        assert!(parse_exposition("a{k=v} 1").is_err());
        assert!(parse_exposition("a{k=\"v\" 1").is_err());
        assert!(parse_exposition("a 1x").is_err());
        assert!(parse_exposition("{k=\"v\"} 1").is_err());
    }

    #[test]
    fn the_socket_mode_is_never_set_through_a_symlink() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir =
            std::env::temp_dir().join(format!("trackfuse-health-chmod-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let victim = dir.join("victim");
        std::fs::write(&victim, "secret\n").unwrap();
        std::fs::set_permissions(&victim, std::fs::Permissions::from_mode(0o600)).unwrap();
        let link = dir.join("health.sock");
        std::os::unix::fs::symlink(&victim, &link).unwrap();
        assert!(chmod_socket(&link, 0o666).is_err());
        let mode = std::fs::metadata(&victim).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        // And a real socket gets its mode.
        std::fs::remove_file(&link).unwrap();
        let _l = std::os::unix::net::UnixListener::bind(&link).unwrap();
        chmod_socket(&link, 0o666).unwrap();
        let mode = std::fs::symlink_metadata(&link)
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(mode, 0o666);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn requests_are_routed_and_malformed_ones_refused() {
        let code = |r: &[u8]| match parse_request(r) {
            Request::Metrics { head_only } => 200 + u16::from(head_only),
            Request::Error(c, _, _) => c,
        };
        assert_eq!(code(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n"), 200);
        assert_eq!(code(b"GET / HTTP/1.0\r\n\r\n"), 200);
        assert_eq!(code(b"GET /metrics?x=1 HTTP/1.1\r\n\r\n"), 200);
        assert_eq!(code(b"HEAD /metrics HTTP/1.1\r\n\r\n"), 201);
        assert_eq!(code(b"POST /metrics HTTP/1.1\r\n\r\n"), 405);
        assert_eq!(code(b"GET /other HTTP/1.1\r\n\r\n"), 404);
        assert_eq!(code(b"GET /metrics\r\n\r\n"), 400);
        assert_eq!(code(b"GET /metrics HTTP/2.0\r\n\r\n"), 400);
        assert_eq!(code(b"\xff\xfe /metrics HTTP/1.1\r\n\r\n"), 400);
        assert_eq!(head_end(b"GET / HTTP/1.1\r\n\r\nrest"), Some(18));
        assert_eq!(head_end(b"GET / HTTP/1.1\n\n"), Some(16));
        assert_eq!(head_end(b"GET / HTTP/1.1\r\n"), None);
    }
}
