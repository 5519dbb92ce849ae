//! `trackfuse status [--socket PATH | --http ADDR] [--raw]`: fetches the
//! daemon's metrics from its health endpoint (`docs/health.md`) and prints
//! them for a person, or as they came with `--raw`.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::io::Read as _;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::anyhow;

use crate::config::DEFAULT_HEALTH_SOCKET;
use crate::error::CliError;
use crate::service::health::{Sample, parse_exposition};

/// Connect, send and receive each within this.
const TIMEOUT: Duration = Duration::from_secs(3);

/// Largest response read: the exposition is about 8 KiB.
const MAX_RESPONSE: u64 = 1 << 20;

#[derive(Debug, clap::Args)]
pub struct StatusArgs {
    /// The daemon's health socket (health.socket).
    #[arg(long, conflicts_with = "http", default_value = DEFAULT_HEALTH_SOCKET)]
    pub socket: PathBuf,
    /// The daemon's HTTP health address instead (health.http), IP:PORT.
    #[arg(long)]
    pub http: Option<SocketAddr>,
    /// Print the metrics as served (Prometheus text format).
    #[arg(long)]
    pub raw: bool,
}

pub fn run(args: &StatusArgs) -> Result<(), CliError> {
    let (what, response) = match args.http {
        Some(addr) => (format!("http://{addr}"), fetch_tcp(addr)),
        None => (args.socket.display().to_string(), fetch_unix(&args.socket)),
    };
    let response = response.map_err(|e| {
        CliError::Runtime(anyhow!(
            "cannot read the daemon's health endpoint {what}: {e} (is `trackfuse run` running with a [health] section?)"
        ))
    })?;
    let body = http_body(&response).map_err(|e| CliError::Runtime(anyhow!("{what}: {e}")))?;
    if args.raw {
        return super::print_stdout(body);
    }
    let samples = parse_exposition(body)
        .map_err(|e| CliError::Runtime(anyhow!("{what}: not a metrics exposition: {e}")))?;
    super::print_stdout(&summary(&samples))
}

const REQUEST: &[u8] =
    b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nAccept: text/plain\r\nConnection: close\r\n\r\n";

fn fetch_unix(path: &std::path::Path) -> std::io::Result<Vec<u8>> {
    let stream = std::os::unix::net::UnixStream::connect(path)?;
    stream.set_read_timeout(Some(TIMEOUT))?;
    stream.set_write_timeout(Some(TIMEOUT))?;
    exchange(stream)
}

fn fetch_tcp(addr: SocketAddr) -> std::io::Result<Vec<u8>> {
    let stream = std::net::TcpStream::connect_timeout(&addr, TIMEOUT)?;
    stream.set_read_timeout(Some(TIMEOUT))?;
    stream.set_write_timeout(Some(TIMEOUT))?;
    exchange(stream)
}

fn exchange<S: std::io::Read + std::io::Write>(mut stream: S) -> std::io::Result<Vec<u8>> {
    stream.write_all(REQUEST)?;
    let mut response = Vec::new();
    stream.take(MAX_RESPONSE).read_to_end(&mut response)?;
    Ok(response)
}

/// The body of a `200` response; anything else is an error naming the
/// status line.
fn http_body(response: &[u8]) -> Result<&str, String> {
    let text =
        std::str::from_utf8(response).map_err(|_| "the response is not UTF-8".to_string())?;
    let (head, body) = text
        .split_once("\r\n\r\n")
        .ok_or_else(|| "no complete HTTP response".to_string())?;
    let status_line = head.lines().next().unwrap_or("");
    if status_line.split(' ').nth(1) != Some("200") {
        return Err(format!("the daemon answered {status_line:?}"));
    }
    Ok(body)
}

/// A sample's name and its labels, in order.
type Key<'a> = (&'a str, Vec<(&'a str, &'a str)>);

/// The samples by name and labels.
struct Metrics<'a> {
    by_key: BTreeMap<Key<'a>, f64>,
    samples: &'a [Sample],
}

impl<'a> Metrics<'a> {
    fn new(samples: &'a [Sample]) -> Self {
        let by_key = samples
            .iter()
            .map(|s| {
                let labels = s
                    .labels
                    .iter()
                    .map(|(k, v)| (k.as_str(), v.as_str()))
                    .collect();
                ((s.name.as_str(), labels), s.value)
            })
            .collect();
        Self { by_key, samples }
    }

    fn get(&self, name: &'a str, labels: &[(&'a str, &'a str)]) -> f64 {
        self.by_key
            .get(&(name, labels.to_vec()))
            .copied()
            .unwrap_or(f64::NAN)
    }

    fn one(&self, name: &'a str) -> f64 {
        self.get(name, &[])
    }

    /// Every sample of a family, with its labels.
    fn family<'s>(&'s self, name: &'s str) -> impl Iterator<Item = &'a Sample> + 's {
        self.samples.iter().filter(move |s| s.name == name)
    }
}

/// Seconds as "1h 02m 03s" / "4m 05s" / "6.0 s".
fn duration(s: f64) -> String {
    if !s.is_finite() {
        return "-".to_string();
    }
    let whole = s as u64;
    match whole {
        0..60 => format!("{s:.3} s"),
        60..3600 => format!("{}m {:02}s", whole / 60, whole % 60),
        _ => format!(
            "{}h {:02}m {:02}s",
            whole / 3600,
            (whole / 60) % 60,
            whole % 60
        ),
    }
}

fn mm(v: f64) -> String {
    if v.is_finite() {
        format!("{:.3} mm", v * 1e3)
    } else {
        "-".to_string()
    }
}

fn hz(v: f64) -> String {
    if v.is_finite() {
        format!("{v:.0} Hz")
    } else {
        "- Hz".to_string()
    }
}

/// The table a person reads: one row per line, in a fixed order (the
/// estimates and recording rows only when there is something to say).
pub fn summary(samples: &[Sample]) -> String {
    let m = Metrics::new(samples);
    let mut out = String::with_capacity(1024);
    let mode = m
        .family("trackfuse_mode")
        .find(|s| s.value == 1.0)
        .and_then(|s| s.label("mode"))
        .unwrap_or("?");
    let mut row = |key: &str, value: String| {
        let _ = writeln!(out, "{key:<14}{value}");
    };
    row("daemon", daemon_row(&m));
    row("mode", mode_row(&m, mode));
    row("position", position_row(&m, mode));
    row("sigma", sigma_row(&m));
    row("ahrs", ahrs_row(&m));
    if let Some(estimates) = estimates_row(&m) {
        row("estimates", estimates);
    }
    row("tracker", tracker_row(&m));
    row("telegrams", telegrams_row(&m));
    row(
        "mode changes",
        nonzero(&m, "trackfuse_mode_transitions_total", |s| {
            format!(
                "{}->{}",
                s.label("from").unwrap_or("?"),
                s.label("to").unwrap_or("?")
            )
        }),
    );
    row(
        "drops",
        nonzero(&m, "trackfuse_dropped_total", |s| {
            s.label("reason").unwrap_or("?").to_string()
        }),
    );
    if let Some(recording) = recording_row(&m) {
        row("recording", recording);
    }
    row("innovations", innovations_row(&m));
    row("filter", filter_row(&m));
    out
}

fn daemon_row(m: &Metrics) -> String {
    let version = m
        .family("trackfuse_build_info")
        .find_map(|s| s.label("version"))
        .unwrap_or("?");
    format!(
        "trackfuse {version}, up {}",
        duration(m.one("trackfuse_uptime_seconds"))
    )
}

fn mode_row(m: &Metrics, mode: &str) -> String {
    format!(
        "{mode} (last fix {} ago, estimate {} old)",
        duration(m.one("trackfuse_fix_age_seconds")),
        duration(m.one("trackfuse_estimate_age_seconds"))
    )
}

fn position_row(m: &Metrics, mode: &str) -> String {
    if mode == "invalid" {
        return "-".to_string();
    }
    let axis = |a| m.get("trackfuse_position_meters", &[("axis", a)]);
    format!("x {:.6} y {:.6} z {:.6} m", axis("x"), axis("y"), axis("z"))
}

fn sigma_row(m: &Metrics) -> String {
    let axis = |a| m.get("trackfuse_sigma_meters", &[("axis", a)]);
    format!(
        "{} horizontal (x {}, y {}, z {})",
        mm(m.one("trackfuse_sigma_horizontal_meters")),
        mm(axis("x")),
        mm(axis("y")),
        mm(axis("z"))
    )
}

fn ahrs_row(m: &Metrics) -> String {
    let mut ahrs = format!(
        "{}, {}, {} samples",
        hz(m.one("trackfuse_ahrs_rate_hertz")),
        if m.one("trackfuse_ahrs_device_open") == 1.0 {
            "device open"
        } else {
            "device closed"
        },
        m.one("trackfuse_ahrs_samples_total")
    );
    if m.one("trackfuse_ahrs_clock_mapped") == 1.0 {
        let _ = write!(
            ahrs,
            "; clock offset {:+.6} s, drift {:+.2} ppm{}",
            m.one("trackfuse_ahrs_clock_offset_seconds"),
            m.one("trackfuse_ahrs_clock_drift_ppm"),
            // An older daemon without the metric gives NaN: no claim.
            if m.one("trackfuse_ahrs_clock_settled") == 0.0 {
                " (settling)"
            } else {
                ""
            }
        );
    }
    ahrs
}

/// The filter's estimates; `None` (NaN from a daemon without them, or
/// before the first fix) claims nothing.
fn estimates_row(m: &Metrics) -> Option<String> {
    let latency = m.one("trackfuse_tracker_latency_seconds");
    if !latency.is_finite() {
        return None;
    }
    let sigma = m.one("trackfuse_tracker_latency_sigma_seconds");
    Some(format!(
        "tracker latency {:.3} ms ({}), AHRS heading error {:+.3} deg (1 sigma {:.3} deg), accelerometer noise {:.0} ug/sqrt(Hz) (configured {:.0})",
        latency * 1e3,
        if sigma > 0.0 {
            format!(
                "1 sigma {:.3} ms{}",
                sigma * 1e3,
                if sigma > crate::service::status::LATENCY_SETTLED_SIGMA_S {
                    ", settling"
                } else {
                    ""
                }
            )
        } else {
            "held".to_string()
        },
        m.one("trackfuse_ahrs_heading_error_degrees"),
        m.one("trackfuse_ahrs_heading_error_sigma_degrees"),
        m.get(
            "trackfuse_accel_noise_ug_per_rthz",
            &[("density", "in_use")]
        ),
        m.get(
            "trackfuse_accel_noise_ug_per_rthz",
            &[("density", "configured")]
        ),
    ))
}

fn tracker_row(m: &Metrics) -> String {
    format!(
        "{}, {}, {} reports",
        hz(m.one("trackfuse_tracker_rate_hertz")),
        if m.one("trackfuse_tracker_connected") == 1.0 {
            "connected"
        } else {
            "not connected"
        },
        m.one("trackfuse_tracker_reports_total")
    )
}

fn telegrams_row(m: &Metrics) -> String {
    format!(
        "{:.0}/s, {} subscribers + {} static destinations, {} sent",
        m.one("trackfuse_telegram_rate_hertz"),
        m.one("trackfuse_subscribers"),
        m.one("trackfuse_static_destinations"),
        m.one("trackfuse_telegrams_sent_total")
    )
}

/// The samples of `family` above zero, each as its label and value, or
/// "none".
fn nonzero(m: &Metrics, family: &str, label: fn(&Sample) -> String) -> String {
    let list: Vec<String> = m
        .family(family)
        .filter(|s| s.value > 0.0)
        .map(|s| format!("{} {}", label(s), s.value))
        .collect();
    if list.is_empty() {
        "none".to_string()
    } else {
        list.join(", ")
    }
}

/// The recorders that run; `None` when none does.
fn recording_row(m: &Metrics) -> Option<String> {
    let recording: Vec<String> = m
        .family("trackfuse_record_ok")
        .map(|s| {
            let name = s.label("recorder").unwrap_or("?");
            let errors = m.get("trackfuse_record_write_errors_total", &[("recorder", name)]);
            format!(
                "{name} {}{}",
                if s.value == 1.0 { "ok" } else { "FAILING" },
                if errors > 0.0 {
                    format!(" ({errors} write errors)")
                } else {
                    String::new()
                }
            )
        })
        .collect();
    (!recording.is_empty()).then(|| recording.join(", "))
}

fn innovations_row(m: &Metrics) -> String {
    let count = m.one("trackfuse_fix_nis_count");
    if count > 0.0 {
        let below_95 = m.get("trackfuse_fix_nis_bucket", &[("le", "7.815")]);
        let recent = m.one("trackfuse_fix_nis_recent_mean");
        format!(
            "{count} fixes, NIS mean {:.2} (last second {}), {:.1} % <= 7.815 (honest: 3 and 95 %)",
            m.one("trackfuse_fix_nis_sum") / count,
            if recent.is_finite() {
                format!("{recent:.2}")
            } else {
                "-".to_string()
            },
            below_95 / count * 100.0
        )
    } else {
        "no fixes through the gate yet".to_string()
    }
}

fn filter_row(m: &Metrics) -> String {
    format!(
        "{} fixes used, {} reacquisitions, {} resets, {} late fixes rewound",
        m.one("trackfuse_fixes_accepted_total"),
        m.one("trackfuse_reacquisitions_total"),
        m.one("trackfuse_filter_resets_total"),
        m.one("trackfuse_late_fixes_rewound_total")
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_names_mode_rates_and_nonzero_drops() {
        let text = "# HELP x x\ntrackfuse_build_info{version=\"9.9\"} 1\ntrackfuse_uptime_seconds 3723.5\ntrackfuse_mode{mode=\"invalid\"} 0\ntrackfuse_mode{mode=\"tracker\"} 1\ntrackfuse_fix_age_seconds 0.004\ntrackfuse_ahrs_rate_hertz 200\ntrackfuse_subscribers 2\ntrackfuse_dropped_total{reason=\"send_error\"} 0\ntrackfuse_dropped_total{reason=\"fix_outside_gate\"} 3\ntrackfuse_mode_transitions_total{from=\"tracker\",to=\"dead_reckoning\"} 2\ntrackfuse_fix_nis_count 10\ntrackfuse_fix_nis_sum 30\ntrackfuse_fix_nis_bucket{le=\"7.815\"} 9\ntrackfuse_dropped_total{reason=\"log_line\"} 12\ntrackfuse_record_ok{recorder=\"fused\"} 0\ntrackfuse_record_write_errors_total{recorder=\"fused\"} 4\n";
        let s = summary(&parse_exposition(text).unwrap());
        assert!(s.contains("trackfuse 9.9, up 1h 02m 03s"), "{s}");
        assert!(s.contains("tracker (last fix 0.004 s ago"), "{s}");
        assert!(s.contains("200 Hz"), "{s}");
        assert!(s.contains("2 subscribers"), "{s}");
        assert!(
            s.contains("drops         fix_outside_gate 3, log_line 12\n"),
            "{s}"
        );
        assert!(
            s.contains("recording     fused FAILING (4 write errors)\n"),
            "{s}"
        );
        assert!(s.contains("tracker->dead_reckoning 2"), "{s}");
        assert!(s.contains("NIS mean 3.00"), "{s}");
        assert!(s.contains("90.0 % <= 7.815"), "{s}");
    }

    #[test]
    fn only_a_200_response_has_a_body() {
        assert_eq!(
            http_body(b"HTTP/1.1 200 OK\r\nContent-Length: 2\r\n\r\na 1"),
            Ok("a 1")
        );
        assert!(
            http_body(b"HTTP/1.1 404 Not Found\r\n\r\nx")
                .unwrap_err()
                .contains("404")
        );
        assert!(http_body(b"HTTP/1.1 200 OK\r\n").is_err());
    }
}
