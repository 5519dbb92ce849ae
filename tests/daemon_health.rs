//! The daemon's health endpoint (`[health]`, `docs/health.md`): the real
//! daemon on simulated devices, scraped over its Unix socket and HTTP on
//! loopback, through an occlusion; abusive requests; `trackfuse status`.

mod support;

use std::collections::{BTreeMap, BTreeSet};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use support::daemon::{Daemon, collect, config_for};
use trackfuse::sim::scenario::{Occlusion, OcclusionKind, Scenario};
use trackfuse_core::fused::Mode;

/// The beam is lost over this window of scenario time, s.
const OCCLUSION: (f64, f64) = (7.5, 10.0);

/// One scrape, parsed strictly.
#[derive(Debug)]
struct Scrape {
    at: Instant,
    /// By name, then by labels (sorted `k=v` pairs joined with `,`).
    values: BTreeMap<String, BTreeMap<String, f64>>,
    /// Family name to its TYPE.
    types: BTreeMap<String, String>,
}

impl Scrape {
    fn get(&self, name: &str, labels: &str) -> f64 {
        *self
            .values
            .get(name)
            .and_then(|m| m.get(labels))
            .unwrap_or_else(|| panic!("no {name}{{{labels}}} in the scrape"))
    }

    fn one(&self, name: &str) -> f64 {
        self.get(name, "")
    }
}

fn is_name(s: &str, colons: bool) -> bool {
    let mut chars = s.chars();
    chars
        .next()
        .is_some_and(|c| c.is_ascii_alphabetic() || c == '_' || (colons && c == ':'))
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_' || (colons && c == ':'))
}

/// The labels `{k="v",...}` that `rest` (a sample line after its name)
/// starts with, each as `k=v` with the escapes undone, and the text after
/// them; none when `rest` does not start with `{`. `at` names the line.
fn parse_labels<'a>(rest: &'a str, at: &str) -> (Vec<String>, &'a str) {
    let mut labels = Vec::new();
    let Some(mut body) = rest.strip_prefix('{') else {
        return (labels, rest);
    };
    loop {
        if let Some(after) = body.strip_prefix('}') {
            return (labels, after);
        }
        let (key, after) = body.split_once("=\"").expect(at);
        assert!(is_name(key, false), "bad label name: {at}");
        let mut value = String::new();
        let mut chars = after.char_indices();
        let end = loop {
            match chars.next().expect(at) {
                (j, '"') => break j + 1,
                (_, '\\') => match chars.next().expect(at).1 {
                    'n' => value.push('\n'),
                    c @ ('\\' | '"') => value.push(c),
                    c => panic!("bad escape \\{c}: {at}"),
                },
                (_, c) => value.push(c),
            }
        };
        labels.push(format!("{key}={value}"));
        body = &after[end..];
        body = body.strip_prefix(',').unwrap_or(body);
    }
}

/// Every TYPE has samples; a histogram's buckets are cumulative and end
/// at `+Inf` with its `_count`.
fn check_families(
    values: &BTreeMap<String, BTreeMap<String, f64>>,
    types: &BTreeMap<String, String>,
) {
    for (family, kind) in types {
        if kind == "histogram" {
            let buckets = &values[&format!("{family}_bucket")];
            let mut bounds: Vec<(f64, f64)> = buckets
                .iter()
                .map(|(k, v)| {
                    let le = k.strip_prefix("le=").unwrap();
                    let le = if le == "+Inf" {
                        f64::INFINITY
                    } else {
                        le.parse().unwrap()
                    };
                    (le, *v)
                })
                .collect();
            bounds.sort_by(|a, b| a.0.total_cmp(&b.0));
            assert!(bounds.windows(2).all(|w| w[0].1 <= w[1].1), "{bounds:?}");
            assert_eq!(bounds.last().unwrap().0, f64::INFINITY);
            assert_eq!(
                bounds.last().unwrap().1,
                values[&format!("{family}_count")][""]
            );
        } else {
            assert!(values.contains_key(family), "TYPE {family} without samples");
        }
    }
}

/// The text exposition format 0.0.4, strictly: every line a `# HELP`, a
/// `# TYPE` or `name{labels} value`; every sample's family has exactly
/// one HELP and one TYPE, given before its first sample; counters are
/// non-negative integers named `_total`; histogram buckets are
/// cumulative and end at `+Inf` with the `_count`.
fn parse_strict(text: &str) -> Scrape {
    assert!(
        text.ends_with('\n'),
        "the exposition must end with a newline"
    );
    let mut values: BTreeMap<String, BTreeMap<String, f64>> = BTreeMap::new();
    let mut types = BTreeMap::new();
    let mut helps = BTreeSet::new();
    for (i, line) in text.lines().enumerate() {
        let at = format!("line {}: {line:?}", i + 1);
        if let Some(rest) = line.strip_prefix("# HELP ") {
            let (name, help) = rest.split_once(' ').expect(&at);
            assert!(is_name(name, true) && !help.trim().is_empty(), "{at}");
            assert!(helps.insert(name.to_string()), "second HELP: {at}");
            continue;
        }
        if let Some(rest) = line.strip_prefix("# TYPE ") {
            let (name, kind) = rest.split_once(' ').expect(&at);
            assert!(is_name(name, true), "{at}");
            assert!(
                ["counter", "gauge", "histogram", "summary", "untyped"].contains(&kind),
                "{at}"
            );
            assert!(!values.contains_key(name), "TYPE after samples: {at}");
            assert!(
                types.insert(name.to_string(), kind.to_string()).is_none(),
                "second TYPE: {at}"
            );
            continue;
        }
        assert!(!line.starts_with('#') && !line.is_empty(), "{at}");
        // name{k="v",...} value
        let name_end = line.find(['{', ' ']).expect(&at);
        let name = &line[..name_end];
        assert!(is_name(name, true), "bad name: {at}");
        let (mut labels, rest) = parse_labels(&line[name_end..], &at);
        let value_text = rest.strip_prefix(' ').expect(&at);
        assert!(!value_text.contains(' '), "trailing text: {at}");
        let value = match value_text {
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            "NaN" => f64::NAN,
            v => v
                .parse::<f64>()
                .unwrap_or_else(|_| panic!("not a number: {at}")),
        };
        let family = ["_bucket", "_sum", "_count"]
            .iter()
            .find_map(|s| {
                name.strip_suffix(s)
                    .filter(|f| types.get(*f).is_some_and(|k| k == "histogram"))
            })
            .unwrap_or(name);
        let kind = types
            .get(family)
            .unwrap_or_else(|| panic!("no TYPE before: {at}"));
        assert!(helps.contains(family), "no HELP before: {at}");
        if kind == "counter" || name.ends_with("_bucket") || name.ends_with("_count") {
            assert!(
                value >= 0.0 && value.fract() == 0.0 && !value_text.contains('.'),
                "a count must be a non-negative integer: {at}"
            );
        }
        if kind == "counter" {
            assert!(name.ends_with("_total"), "a counter is named _total: {at}");
        }
        labels.sort();
        let key = labels.join(",");
        assert!(
            values
                .entry(name.to_string())
                .or_default()
                .insert(key, value)
                .is_none(),
            "duplicate sample: {at}"
        );
    }
    check_families(&values, &types);
    Scrape {
        at: Instant::now(),
        values,
        types,
    }
}

/// Sends `request`, reads the response to the end; returns the status
/// code, the headers (lower-case names) and the body.
fn exchange<S: std::io::Read + std::io::Write>(
    mut s: S,
    request: &[u8],
) -> (u16, BTreeMap<String, String>, String) {
    s.write_all(request).unwrap();
    let mut response = Vec::new();
    s.read_to_end(&mut response).unwrap();
    let text = String::from_utf8(response).unwrap();
    let (head, body) = text.split_once("\r\n\r\n").expect("a complete response");
    let mut lines = head.split("\r\n");
    let status = lines.next().unwrap();
    assert!(status.starts_with("HTTP/1.1 "), "{status}");
    let code = status[9..12].parse().unwrap();
    let headers = lines
        .map(|l| {
            let (k, v) = l.split_once(": ").unwrap();
            (k.to_ascii_lowercase(), v.to_string())
        })
        .collect();
    (code, headers, body.to_string())
}

fn unix(path: &Path) -> UnixStream {
    let s = UnixStream::connect(path).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
    s
}

const GET: &[u8] = b"GET /metrics HTTP/1.1\r\nHost: localhost\r\n\r\n";

/// A checked scrape of the Unix socket.
fn scrape(path: &Path) -> Scrape {
    let (code, headers, body) = exchange(unix(path), GET);
    assert_eq!(code, 200, "{body}");
    assert_eq!(
        headers["content-type"],
        "text/plain; version=0.0.4; charset=utf-8"
    );
    assert_eq!(headers["content-length"], body.len().to_string());
    assert_eq!(headers["connection"], "close");
    parse_strict(&body)
}

fn free_tcp_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Sleeps until `t` seconds of scenario time.
fn wait_until(started: Instant, t: f64) {
    let at = started + Duration::from_secs_f64(t);
    let now = Instant::now();
    assert!(
        now <= at + Duration::from_millis(500),
        "behind schedule for {t} s"
    );
    std::thread::sleep(at.saturating_duration_since(now));
}

fn status_command(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .arg("status")
        .args(args)
        .output()
        .unwrap()
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one daemon on a timed scenario, scraped at set scenario times in order (in view, bad clients, in the occlusion, the beam back); each phase waits for its time and compares with the scrapes of the phases before"
)]
fn metrics_follow_the_stream_and_survive_bad_clients() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("health");
    let mut scenario = Scenario::by_name("visible", 21).unwrap();
    scenario.duration_s = 14.0;
    scenario.occlusions = vec![Occlusion {
        start_s: OCCLUSION.0,
        end_s: OCCLUSION.1,
        kind: OcclusionKind::Lost,
    }];
    let socket: PathBuf = dir.join("health.sock");
    let http = SocketAddr::from(([127, 0, 0, 1], free_tcp_port()));
    let devices = support::daemon::play_once(&dir, &scenario);
    let started = devices.started();
    let listen = support::daemon::loopback_listen();
    let extra = format!(
        "rate_hz = 100.0\n\n[health]\nsocket = \"{}\"\nhttp = \"{http}\"\n",
        socket.display()
    );
    let daemon = Daemon::start(
        &dir,
        &config_for(&scenario, &devices, listen, &extra),
        listen,
    );
    daemon.wait_for_log("health endpoint on http://", Duration::from_secs(1));
    let mut subscribers = [daemon.subscribe(), daemon.subscribe()];

    // In view: two scrapes a second apart.
    wait_until(started, 2.5);
    let a = scrape(&socket);
    wait_until(started, 3.5);
    let b = scrape(&socket);
    let secs = b.at.duration_since(a.at).as_secs_f64();
    let ahrs_hz =
        (b.one("trackfuse_ahrs_samples_total") - a.one("trackfuse_ahrs_samples_total")) / secs;
    let fixes_hz = (b.one("trackfuse_fix_nis_count") - a.one("trackfuse_fix_nis_count")) / secs;
    let telegram_hz =
        (b.one("trackfuse_telegrams_sent_total") - a.one("trackfuse_telegrams_sent_total")) / secs;
    println!(
        "between scrapes {secs:.3} s apart: AHRS {ahrs_hz:.1} Hz, fixes through the gate {fixes_hz:.1} Hz, telegrams {telegram_hz:.1}/s; rate gauge {} Hz; fix age {:.4} s; NIS mean {:.2}",
        b.one("trackfuse_ahrs_rate_hertz"),
        b.one("trackfuse_fix_age_seconds"),
        b.one("trackfuse_fix_nis_sum") / b.one("trackfuse_fix_nis_count"),
    );
    // The scenario's AHRS runs at 200 Hz, the tracker at 100 Hz; two
    // subscribers at 100 Hz each.
    assert!((170.0..230.0).contains(&ahrs_hz), "{ahrs_hz}");
    assert!((170.0..230.0).contains(&b.one("trackfuse_ahrs_rate_hertz")));
    assert!((80.0..120.0).contains(&fixes_hz), "{fixes_hz}");
    assert!((170.0..230.0).contains(&telegram_hz), "{telegram_hz}");
    assert_eq!(b.one("trackfuse_subscribers"), 2.0);
    assert_eq!(b.get("trackfuse_mode", "mode=tracker"), 1.0);
    assert_eq!(b.get("trackfuse_mode", "mode=dead_reckoning"), 0.0);
    assert!(
        b.one("trackfuse_fix_age_seconds") < 0.1,
        "{:?}",
        b.values["trackfuse_fix_age_seconds"]
    );
    assert!(b.one("trackfuse_sigma_horizontal_meters") < 1e-3);
    assert_eq!(b.one("trackfuse_tracker_connected"), 1.0);
    assert_eq!(b.one("trackfuse_ahrs_clock_mapped"), 1.0);
    let nis_mean = b.one("trackfuse_fix_nis_sum") / b.one("trackfuse_fix_nis_count");
    assert!((1.0..6.0).contains(&nis_mean), "{nis_mean}");
    assert_eq!(b.types["trackfuse_fix_nis"], "histogram");
    assert_eq!(
        b.get(
            "trackfuse_build_info",
            &format!("version={}", env!("CARGO_PKG_VERSION"))
        ),
        1.0
    );
    // A fix delayed past tracker.timeout_ms on a loaded machine is a short
    // dead reckoning, counted too: the occlusion is judged by increments.
    let to_dr = |s: &Scrape| {
        s.get(
            "trackfuse_mode_transitions_total",
            "from=tracker,to=dead_reckoning",
        )
    };
    let from_dr = |s: &Scrape| {
        s.get(
            "trackfuse_mode_transitions_total",
            "from=dead_reckoning,to=tracker",
        )
    };
    assert_eq!(to_dr(&b) - to_dr(&a), from_dr(&b) - from_dr(&a));
    // Serving the same over HTTP on loopback.
    let (code, _, body) = exchange(TcpStream::connect(http).unwrap(), GET);
    assert_eq!(code, 200);
    let over_http = parse_strict(&body);
    assert_eq!(
        over_http.types, b.types,
        "the same families on both endpoints"
    );

    // `trackfuse status` prints the summary.
    let out = status_command(&["--socket", socket.to_str().unwrap()]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{out:?}");
    println!("trackfuse status:\n{text}");
    assert!(text.contains("mode          tracker (last fix "), "{text}");
    assert!(text.contains("2 subscribers"), "{text}");
    assert!(text.contains("innovations   "), "{text}");
    let out = status_command(&["--http", &http.to_string(), "--raw"]);
    assert!(out.status.success(), "{out:?}");
    parse_strict(&String::from_utf8(out.stdout).unwrap());
    let missing = dir.join("no-such.sock");
    let out = status_command(&["--socket", missing.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    assert!(
        String::from_utf8_lossy(&out.stderr).contains(missing.to_str().unwrap()),
        "{out:?}"
    );

    // Bad clients, while a subscriber watches the stream.
    wait_until(started, 4.0);
    let mut watching = daemon.subscribe();
    let watcher = std::thread::spawn(move || {
        let telegrams = collect(&mut watching, Duration::from_millis(3000));
        let _ = watching.unsubscribe();
        telegrams
    });
    let t0 = Instant::now();
    let bad: [(&[u8], u16); 4] = [
        (b"HELLO\r\n\r\n", 400),
        (b"POST /metrics HTTP/1.1\r\n\r\n", 405),
        (b"GET /secret HTTP/1.1\r\n\r\n", 404),
        (b"GET /metrics HTTP/1.1\r\n\r\n\xff", 200),
    ];
    for (request, expected) in bad {
        let (code, _, _) = exchange(unix(&socket), request);
        assert_eq!(code, expected, "{:?}", String::from_utf8_lossy(request));
    }
    let mut oversized = b"GET /metrics HTTP/1.1\r\nX-Padding: ".to_vec();
    oversized.resize(20_000, b'a');
    let (code, _, body) = exchange(unix(&socket), &oversized);
    assert_eq!(code, 431, "{body}");
    // Connections that send nothing cannot keep scrapes out: with 8 of
    // them held at all times (a new one before each scrape), every scrape
    // is answered; a connection beyond 8 closes the oldest.
    let mut idle: Vec<UnixStream> = (0..8).map(|_| unix(&socket)).collect();
    std::thread::sleep(Duration::from_millis(100));
    let mut codes = Vec::new();
    for _ in 0..20 {
        idle.push(unix(&socket));
        std::thread::sleep(Duration::from_millis(20));
        codes.push(exchange(unix(&socket), GET).0);
    }
    println!("20 scrapes past 8 idle connections: {codes:?}");
    assert!(codes.iter().all(|&c| c == 200), "{codes:?}");
    // The idle ones still open get their 408 at the 2 s read timeout;
    // those that made room were closed unanswered.
    let (mut timed_out, mut closed) = (0, 0);
    for mut s in idle {
        let t = Instant::now();
        let mut response = Vec::new();
        let _ = std::io::Read::read_to_end(&mut s, &mut response);
        if response.is_empty() {
            closed += 1;
        } else {
            assert!(response.starts_with(b"HTTP/1.1 408 "), "{response:?}");
            timed_out += 1;
        }
        assert!(t.elapsed() < Duration::from_secs(3), "{:?}", t.elapsed());
    }
    println!("idle connections: {timed_out} answered 408, {closed} closed to make room");
    assert!(closed >= 20, "{closed} closed, {timed_out} timed out");
    assert!(timed_out >= 1, "{closed} closed, {timed_out} timed out");
    println!("bad clients served in {:?}", t0.elapsed());
    let after = scrape(&socket);
    let watched = watcher.join().unwrap();
    let gaps: Vec<u64> = watched
        .windows(2)
        .map(|w| w[1].received_unix_ns.saturating_sub(w[0].received_unix_ns))
        .collect();
    let max_gap_ms = gaps.iter().copied().max().unwrap_or(u64::MAX) as f64 * 1e-6;
    println!(
        "stream during the bad clients: {} telegrams in 3 s, largest gap {max_gap_ms:.1} ms",
        watched.len()
    );
    assert!(watched.len() > 270, "{}", watched.len());
    // A scheduler stall on a loaded 2-core machine is tens of ms; a health
    // request holding the daemon's thread would show as a gap of its 2 s
    // read timeout.
    assert!(max_gap_ms < 250.0, "{max_gap_ms}");
    let not_tracker: Vec<String> = watched
        .iter()
        .filter(|r| r.telegram.mode != Mode::Tracker)
        .map(|r| {
            format!(
                "{:?} at {:.3} s",
                r.telegram.mode,
                (r.received_unix_ns - watched[0].received_unix_ns) as f64 * 1e-9
            )
        })
        .collect();
    let long_gaps: Vec<String> = watched
        .windows(2)
        .filter(|w| w[1].received_unix_ns - w[0].received_unix_ns > 30_000_000)
        .map(|w| {
            format!(
                "{:.1} ms at {:.3} s",
                (w[1].received_unix_ns - w[0].received_unix_ns) as f64 * 1e-6,
                (w[0].received_unix_ns - watched[0].received_unix_ns) as f64 * 1e-9
            )
        })
        .collect();
    println!("not tracker: {not_tracker:?}; gaps over 30 ms: {long_gaps:?}");
    assert!(not_tracker.len() * 20 < watched.len(), "{not_tracker:?}");
    assert_eq!(after.get("trackfuse_mode", "mode=tracker"), 1.0);

    // Through the occlusion: dead reckoning, the fix age growing.
    wait_until(started, OCCLUSION.0 + 0.8);
    let c = scrape(&socket);
    wait_until(started, OCCLUSION.0 + 1.8);
    let d = scrape(&socket);
    let (age_c, age_d) = (
        c.one("trackfuse_fix_age_seconds"),
        d.one("trackfuse_fix_age_seconds"),
    );
    let between = d.at.duration_since(c.at).as_secs_f64();
    println!("in the occlusion: fix age {age_c:.3} s, then {age_d:.3} s ({between:.3} s later)");
    assert_eq!(c.get("trackfuse_mode", "mode=dead_reckoning"), 1.0);
    assert_eq!(d.get("trackfuse_mode", "mode=dead_reckoning"), 1.0);
    assert!((0.5..1.3).contains(&age_c), "{age_c}");
    assert!(
        ((age_d - age_c) - between).abs() < 0.1,
        "{age_c} {age_d} {between}"
    );
    assert!(
        d.one("trackfuse_sigma_horizontal_meters") > c.one("trackfuse_sigma_horizontal_meters")
    );
    assert!(
        to_dr(&c) > to_dr(&after),
        "{:?}",
        c.values["trackfuse_mode_transitions_total"]
    );
    assert!(d.one("trackfuse_lost_reports_total") > 100.0);
    // The beam back.
    wait_until(started, OCCLUSION.1 + 1.0);
    let e = scrape(&socket);
    assert_eq!(e.get("trackfuse_mode", "mode=tracker"), 1.0);
    assert!(e.one("trackfuse_fix_age_seconds") < 0.1);
    assert!(
        from_dr(&e) > from_dr(&d),
        "{:?}",
        e.values["trackfuse_mode_transitions_total"]
    );
    assert!(e.one("trackfuse_reacquisitions_total") >= 1.0);
    // The start: out of invalid once, at the first fix (to tracker; or
    // to dead reckoning when, on a loaded machine, the first fix was
    // already older than the timeout when the first sample was fused).
    let out_of_invalid = e.get(
        "trackfuse_mode_transitions_total",
        "from=invalid,to=tracker",
    ) + e.get(
        "trackfuse_mode_transitions_total",
        "from=invalid,to=dead_reckoning",
    );
    assert!(
        out_of_invalid >= 1.0,
        "{:?}",
        e.values["trackfuse_mode_transitions_total"]
    );

    for s in &mut subscribers {
        s.unsubscribe().ok();
    }
    let (status, _) = daemon.stop();
    assert!(status.success(), "{status:?}");
    assert!(!socket.exists(), "the socket file is removed at exit");
}

#[test]
fn a_stale_socket_file_is_replaced_and_a_bad_path_does_not_stop_the_daemon() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("health-stale");
    let socket = dir.join("health.sock");
    // What a killed daemon leaves: a socket file nobody listens on.
    drop(std::os::unix::net::UnixListener::bind(&socket).unwrap());
    assert!(socket.exists());
    let listen = support::daemon::loopback_listen();
    let base = format!(
        "[site]\nlatitude_deg = 39.1\n[alignment]\nc_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n[tracker]\nconnect = \"127.0.0.1:9\"\n[ahrs]\ndevice = \"{}\"\n[output]\nlisten = \"{listen}\"\n",
        dir.join("no-such-device").display()
    );
    let config = format!("{base}[health]\nsocket = \"{}\"\n", socket.display());
    let daemon = Daemon::start(&dir, &config, listen);
    let s = scrape(&socket);
    assert_eq!(s.get("trackfuse_mode", "mode=invalid"), 1.0);
    assert_eq!(s.one("trackfuse_ahrs_device_open"), 0.0);
    assert!(s.one("trackfuse_fix_age_seconds").is_nan());
    let out = status_command(&["--socket", socket.to_str().unwrap()]);
    assert!(out.status.success(), "{out:?}");
    assert!(String::from_utf8_lossy(&out.stdout).contains("mode          invalid"));

    // A second daemon on the same socket path leaves the live one alone
    // and runs without an endpoint.
    let dir2 = support::scratch("health-stale-2");
    let listen2 = support::daemon::loopback_listen();
    let config2 = format!(
        "{}[health]\nsocket = \"{}\"\n",
        base.replace(&listen.to_string(), &listen2.to_string()),
        socket.display()
    );
    let second = Daemon::start(&dir2, &config2, listen2);
    second.wait_for_log("another process is serving on it", Duration::from_secs(2));
    let mut sub = second.subscribe();
    assert!(!collect(&mut sub, Duration::from_millis(300)).is_empty());
    let (status, _) = second.stop();
    assert!(status.success(), "{status:?}");
    assert!(
        socket.exists(),
        "the first daemon's socket is left in place"
    );
    scrape(&socket);
    let (status, _) = daemon.stop();
    assert!(status.success(), "{status:?}");
    assert!(!socket.exists());
}
