//! The golden replay suite (docs/golden.md), in the gpsd tradition.
//!
//! Each session under `tests/data/golden/NAME/` is a recording the daemon
//! made of its devices (`[record] raw = true`): the captures `ahrs.cap`
//! and `tracker.cap` (the bytes as read, with their times), and `A.csv`
//! and `T.csv` (what it fused, with its stamps), with the `config.toml` it
//! ran with. Next to them, `expected/` holds what the project makes of the
//! session: the captures decoded (`trackfuse decode`) and the recording
//! replayed (`trackfuse replay`, OUT.csv).
//!
//! - `expected_outputs_are_current`: decodes and replays every session
//!   with the real binary and compares with `expected/` byte for byte.
//!   `TRACKFUSE_BLESS=1 cargo test --test golden_replay` writes them anew
//!   instead; a changed expected file is explained in its commit.
//! - `sessions_replay_live_through_the_daemon`: plays each session's
//!   captures over a pseudo-terminal and TCP (`sim::player`) to the real
//!   daemon, subscribes over UDP, and compares what it sends with
//!   `expected/OUT.csv`; the daemon's own recording of the replay must
//!   hold exactly the AHRS samples of the session.
//! - `record_sessions` (ignored): records the sessions anew from the
//!   simulated devices; run by hand, then bless.

mod support;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use support::daemon::{Daemon, assert_sane, collect, free_udp_port};
use trackfuse::client::Received;
use trackfuse::sim::devices::{DeviceFault, DeviceOptions, ScheduledFault, SimulatedDevices};
use trackfuse::sim::player::{CapturePlayer, PlayerOptions, PlayerStats};
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::fused::Mode;
use trackfuse_protocol::device::{AhrsProtocol, TrackerProtocol};

/// One session: which protocols, which device faults on top of the
/// scenario's own occlusions and outlier.
struct Session {
    name: &'static str,
    ahrs: AhrsProtocol,
    tracker: TrackerProtocol,
    seed: u64,
    /// The AHRS unplugged for a moment as well.
    ahrs_close: bool,
}

const SESSIONS: [Session; 4] = [
    Session {
        name: "text-text",
        ahrs: AhrsProtocol::Text,
        tracker: TrackerProtocol::Text,
        seed: 11,
        ahrs_close: true,
    },
    Session {
        name: "xsens-emscon",
        ahrs: AhrsProtocol::XsensMtData2,
        tracker: TrackerProtocol::Emscon,
        seed: 12,
        ahrs_close: false,
    },
    Session {
        name: "vectornav-text",
        ahrs: AhrsProtocol::VectorNav,
        tracker: TrackerProtocol::Text,
        seed: 13,
        ahrs_close: false,
    },
    Session {
        name: "witmotion-emscon",
        ahrs: AhrsProtocol::WitMotion,
        tracker: TrackerProtocol::Emscon,
        seed: 14,
        ahrs_close: false,
    },
];

/// The scenario every session plays.
const SCENARIO: &str = "golden";

/// Placeholders in a session's config.toml, replaced for a live run.
const CONNECT: &str = "connect = \"127.0.0.1:7000\"";
const DEVICE: &str = "device = \"/dev/trackfuse-ahrs\"";
const LISTEN: &str = "listen = \"127.0.0.1:7700\"";

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/golden")
}

impl Session {
    fn dir(&self) -> PathBuf {
        golden_dir().join(self.name)
    }

    fn faults(&self) -> Vec<ScheduledFault> {
        let mut faults = vec![
            // Line noise on the AHRS while moving.
            ScheduledFault {
                at_s: 4.5,
                fault: DeviceFault::AhrsGarbage { bytes: 300 },
            },
            // The tracker's connection reset near the end.
            ScheduledFault {
                at_s: 12.6,
                fault: DeviceFault::TrackerReset,
            },
        ];
        if self.ahrs_close {
            faults.push(ScheduledFault {
                at_s: 5.5,
                fault: DeviceFault::AhrsClose { duration_s: 0.5 },
            });
        }
        faults
    }

    /// What the session is, for the headers.
    fn provenance(&self) -> Vec<String> {
        let mut lines = vec![
            format!(
                "golden session {:?}: the simulated devices playing scenario {SCENARIO:?} \
                 (seed {}), AHRS {} at 100 Hz, tracker {} at 100 Hz, recorded by the daemon \
                 with [record] raw = true",
                self.name,
                self.seed,
                self.ahrs.as_str(),
                self.tracker.as_str()
            ),
            "segments (s from the start): at rest 0-3, accelerating 3-6, moving after; \
             beam broken 7.0-8.5 (reported), silent occlusion 11.0-11.6, 50 mm outlier at 10.2; \
             AHRS garbage burst of 300 bytes at 4.5; tracker connection reset at 12.6"
                .to_string(),
        ];
        if self.ahrs_close {
            lines.push(
                "AHRS device closed at 5.5 for 0.5 s (the daemon reopens once a second)".into(),
            );
        }
        lines.push(
            "made by `cargo test --release --test golden_replay -- --ignored record_sessions`; \
             expected/ by `TRACKFUSE_BLESS=1 cargo test --test golden_replay` (docs/golden.md)"
                .to_string(),
        );
        lines
    }

    fn scenario(&self) -> Scenario {
        Scenario::by_name(SCENARIO, self.seed).unwrap()
    }

    /// The config the session was recorded with (and is replayed with),
    /// with placeholder device addresses.
    fn config(&self) -> String {
        let mut s = String::new();
        for line in self.provenance() {
            s.push_str(&format!("# {line}\n"));
        }
        s.push_str(&self.scenario().config_toml());
        s.push_str(&format!(
            "{CONNECT}\nprotocol = \"{}\"\n\n[ahrs]\n{DEVICE}\nprotocol = \"{}\"\n\n\
             [output]\n{LISTEN}\nallow = [\"127.0.0.0/8\"]\n\
             # Above the AHRS's 100 Hz, so every sample is sent (docs/udp-output.md, Rate).\n\
             rate_hz = 200.0\n",
            self.tracker.as_str(),
            self.ahrs.as_str()
        ));
        s
    }
}

/// A session's config with its devices and listening address filled in,
/// and `extra` appended.
fn live_config(
    config: &str,
    tracker: std::net::SocketAddr,
    ahrs: &Path,
    listen: std::net::SocketAddr,
    extra: &str,
) -> String {
    let mut out = config.to_string();
    for (from, to) in [
        (CONNECT, format!("connect = \"{tracker}\"")),
        (DEVICE, format!("device = \"{}\"", ahrs.display())),
        (LISTEN, format!("listen = \"{listen}\"")),
    ] {
        assert_eq!(out.matches(from).count(), 1, "{from} in the session config");
        out = out.replace(from, &to);
    }
    out.push_str(extra);
    out
}

fn trackfuse(args: &[&str]) -> (String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .args(args)
        .output()
        .expect("trackfuse runs");
    let stdout = String::from_utf8(out.stdout).unwrap();
    let stderr = String::from_utf8(out.stderr).unwrap();
    assert!(out.status.success(), "trackfuse {args:?} failed: {stderr}");
    (stdout, stderr)
}

/// What `expected/` should hold for a session: file name to content.
fn expected_outputs(session: &Session) -> BTreeMap<&'static str, String> {
    let dir = session.dir();
    let path = |name: &str| dir.join(name).display().to_string();
    let mut files = BTreeMap::new();
    let mut decode_summary = String::new();
    for (cap, out_name) in [("ahrs.cap", "ahrs.csv"), ("tracker.cap", "tracker.csv")] {
        let protocol = if cap == "ahrs.cap" {
            session.ahrs.as_str()
        } else {
            session.tracker.as_str()
        };
        let (rows, summary) = trackfuse(&[
            "decode",
            "--protocol",
            protocol,
            "--input",
            &path(cap),
            "--rate-hz",
            "100",
        ]);
        decode_summary.push_str(&format!("{cap}: {summary}"));
        files.insert(out_name, rows);
    }
    files.insert("decode.txt", decode_summary);
    let scratch = support::scratch(&format!("golden-expected-{}", session.name));
    let out = scratch.join("OUT.csv");
    let (summary, _) = trackfuse(&[
        "replay",
        "--config",
        &path("config.toml"),
        "--ahrs",
        &path("A.csv"),
        "--tracker",
        &path("T.csv"),
        "--output",
        &out.display().to_string(),
    ]);
    // Without the last line (where it wrote, how long it took).
    let summary: String = summary
        .lines()
        .filter(|l| !l.starts_with("wrote "))
        .map(|l| format!("{l}\n"))
        .collect();
    files.insert("replay.txt", summary);
    files.insert("OUT.csv", std::fs::read_to_string(&out).unwrap());
    files
}

/// Rows of a CSV without comments and header, split.
fn rows(text: &str) -> Vec<Vec<String>> {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .skip(1)
        .map(|l| l.split(',').map(str::to_string).collect())
        .collect()
}

#[test]
fn expected_outputs_are_current() {
    let bless = std::env::var_os("TRACKFUSE_BLESS").is_some_and(|v| v != "0");
    let mut stale = Vec::new();
    for session in &SESSIONS {
        let dir = session.dir();
        assert!(
            dir.join("ahrs.cap").exists(),
            "{}: no session recorded (see docs/golden.md)",
            dir.display()
        );
        let files = expected_outputs(session);

        // The recording is self-consistent: the daemon fused exactly the
        // samples the capture decodes to, in order (only the times differ:
        // the device's own there, the host's here).
        let decoded = rows(&files["ahrs.csv"]);
        let fused = rows(&std::fs::read_to_string(dir.join("A.csv")).unwrap());
        assert_eq!(decoded.len(), fused.len(), "{}: AHRS samples", session.name);
        for (i, (d, f)) in decoded.iter().zip(&fused).enumerate() {
            assert_eq!(d[1..], f[1..], "{}: AHRS sample {i}", session.name);
        }
        let fixes = |rs: Vec<Vec<String>>| -> Vec<Vec<String>> {
            rs.into_iter()
                .filter(|r| r.get(4).is_some_and(|s| s == "ok"))
                .map(|r| r[1..].to_vec())
                .collect()
        };
        let decoded = fixes(rows(&files["tracker.csv"]));
        let fused = fixes(rows(&std::fs::read_to_string(dir.join("T.csv")).unwrap()));
        assert_eq!(decoded, fused, "{}: tracker fixes", session.name);

        let expected = dir.join("expected");
        for (name, content) in &files {
            let path = expected.join(name);
            if bless {
                std::fs::create_dir_all(&expected).unwrap();
                std::fs::write(&path, content).unwrap();
                continue;
            }
            let old = std::fs::read_to_string(&path).unwrap_or_default();
            if old != *content {
                let line = old
                    .lines()
                    .zip(content.lines())
                    .position(|(a, b)| a != b)
                    .map_or_else(
                        || old.lines().count().min(content.lines().count()) + 1,
                        |i| i + 1,
                    );
                stale.push(format!(
                    "{} (first difference at line {line})",
                    path.display()
                ));
            }
        }
    }
    assert!(
        stale.is_empty(),
        "expected output changed:\n  {}\nif the change is intended, regenerate with \
         `TRACKFUSE_BLESS=1 cargo test --test golden_replay` and explain it in the commit",
        stale.join("\n  ")
    );
}

/// One row of OUT.csv.
struct OutRow {
    t_ns: i64,
    mode: Mode,
    position: [f64; 3],
}

fn read_out(text: &str) -> Vec<OutRow> {
    rows(text)
        .into_iter()
        .map(|r| OutRow {
            t_ns: trackfuse_core::time::parse_seconds(&r[0]).unwrap().0,
            mode: match r[1].as_str() {
                "tracker" => Mode::Tracker,
                "dead_reckoning" => Mode::DeadReckoning,
                _ => Mode::Invalid,
            },
            // Empty for an invalid row.
            position: [2, 3, 4].map(|k| r[k].parse().unwrap_or(f64::NAN)),
        })
        .collect()
}

/// How close a live replay must come to OUT.csv.
struct Tolerance {
    /// Of the expected rows, the fraction matched by a telegram.
    matched: f64,
    mode_1_p95_m: f64,
    mode_1_max_m: f64,
    mode_2_max_m: f64,
}

impl Tolerance {
    /// The bounds for a session recorded from `ahrs`.
    fn of(ahrs: AhrsProtocol) -> Self {
        if ahrs == AhrsProtocol::WitMotion {
            Tolerance {
                matched: 0.90,
                mode_1_p95_m: 0.5e-3,
                mode_1_max_m: 2e-3,
                mode_2_max_m: 5e-3,
            }
        } else {
            Tolerance {
                matched: 0.95,
                mode_1_p95_m: 0.35e-3,
                mode_1_max_m: 1e-3,
                mode_2_max_m: 5e-3,
            }
        }
    }
}

/// The live replay of one session, compared with its OUT.csv.
#[derive(Debug, Default)]
struct LiveComparison {
    telegrams: usize,
    matched: usize,
    same_mode: usize,
    /// Position differences where both are in mode 1, m.
    tracker_diffs: Vec<f64>,
    /// Where both are in mode 2, m.
    reckoning_diffs: Vec<f64>,
    identical: usize,
}

fn compare(telegrams: &[Received], offset_ns: i64, out: &[OutRow]) -> LiveComparison {
    let mut c = LiveComparison {
        telegrams: telegrams.len(),
        ..LiveComparison::default()
    };
    let first = out.first().map_or(0, |r| r.t_ns);
    let last = out.last().map_or(0, |r| r.t_ns);
    for r in telegrams {
        let t = r.telegram.time_unix_ns as i64 - offset_ns;
        if t < first || t > last {
            continue;
        }
        let i = out.partition_point(|o| o.t_ns < t);
        let nearest = [i.saturating_sub(1), i.min(out.len() - 1)]
            .into_iter()
            .min_by_key(|&j| (out[j].t_ns - t).abs())
            .unwrap();
        let row = &out[nearest];
        // Samples are 10 ms apart: within 2 ms it is the same sample.
        if (row.t_ns - t).abs() > 2_000_000 {
            continue;
        }
        c.matched += 1;
        if row.mode != r.telegram.mode {
            continue;
        }
        c.same_mode += 1;
        let d = (0..3)
            .map(|k| (row.position[k] - r.telegram.position_m[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        if d < 1e-7 {
            c.identical += 1;
        }
        match row.mode {
            Mode::Tracker => c.tracker_diffs.push(d),
            Mode::DeadReckoning => c.reckoning_diffs.push(d),
            Mode::Invalid => {}
        }
    }
    c
}

/// How far the live clock mapping put each sample of session `name` from
/// where the recording's did, s (the player's timing and the mapping's
/// convergence): what the position differences of the live replay come
/// from. The daemon recording into `rec` decoded the bytes played from the
/// session's `dir` (`stats`, the capture's time `offset` ns from UNIX time)
/// as when recording: the same samples in the same order, short only of
/// what the player could not write.
fn live_sample_shifts(
    name: &str,
    dir: &Path,
    rec: &Path,
    stats: &PlayerStats,
    offset: i64,
) -> Vec<f64> {
    let recorded = rows(&std::fs::read_to_string(dir.join("A.csv")).unwrap());
    let replayed =
        rows(&std::fs::read_to_string(support::recording_session(rec).join("A.csv")).unwrap());
    assert!(stats.ahrs_records_dropped <= 5, "{name}: {stats:?}");
    let mut pairs = Vec::with_capacity(replayed.len());
    let mut next = 0;
    for (i, b) in replayed.iter().enumerate() {
        let Some(j) = recorded[next..].iter().position(|a| a[1..] == b[1..]) else {
            panic!("{name}: live sample {i} {b:?} is not in the recording");
        };
        pairs.push((&recorded[next + j], b));
        next += j + 1;
    }
    let missing = recorded.len() - replayed.len();
    assert!(
        missing as u64 <= 4 * stats.ahrs_records_dropped,
        "{name}: {missing} samples missing live, {stats:?}"
    );
    let stamp = |r: &Vec<String>| trackfuse_core::time::parse_seconds(&r[0]).unwrap().0;
    pairs
        .iter()
        .map(|(a, b)| ((stamp(b) - offset - stamp(a)) as f64 * 1e-9).abs())
        .collect()
}

#[test]
fn sessions_replay_live_through_the_daemon() {
    let _one_at_a_time = support::daemon::exclusive();
    for session in &SESSIONS {
        let dir = session.dir();
        let scratch = support::scratch(&format!("golden-live-{}", session.name));
        let player = CapturePlayer::start_dir(
            &dir,
            PlayerOptions {
                ahrs_link: Some(scratch.join("ahrs")),
                ..PlayerOptions::default()
            },
        )
        .unwrap();
        let listen = format!("127.0.0.1:{}", free_udp_port()).parse().unwrap();
        let config = live_config(
            &std::fs::read_to_string(dir.join("config.toml")).unwrap(),
            player.tracker_addr(),
            &player.ahrs_path(),
            listen,
            &format!("\n[record]\ndir = \"{}\"\n", scratch.join("rec").display()),
        );
        let daemon = Daemon::start(&scratch, &config, listen);
        let mut sub = daemon.subscribe();
        let deadline = Instant::now() + player.duration() + Duration::from_secs(15);
        let mut telegrams = Vec::new();
        while !player.finished() && Instant::now() < deadline {
            telegrams.extend(collect(&mut sub, Duration::from_millis(200)));
        }
        telegrams.extend(collect(&mut sub, Duration::from_millis(300)));
        let stats = player.stats();
        let offset = player
            .capture_to_unix_offset_ns()
            .expect("the player started");
        assert!(player.finished(), "{}: played out: {stats:?}", session.name);
        let (status, _) = daemon.stop();
        assert!(status.success(), "{}: {status:?}", session.name);
        assert_sane(&telegrams, Duration::from_millis(500));

        // The daemon decoded the bytes played exactly as when recording:
        // the same samples in the same order, short only of what the
        // player could not write (after a recorded reopen, the first
        // reads when the live daemon opened the device a little later
        // than the recording's did).
        let shifts = live_sample_shifts(session.name, &dir, &scratch.join("rec"), &stats, offset);

        let out = read_out(&std::fs::read_to_string(dir.join("expected/OUT.csv")).unwrap());
        let c = compare(&telegrams, offset, &out);
        let p = |v: &[f64], q: f64| {
            if v.is_empty() {
                0.0
            } else {
                support::percentile(v.to_vec(), q / 100.0)
            }
        };
        println!(
            "{}: {} telegrams, {} matched to expected rows, {} in the same mode ({:.1} %), \
             {} identical; mode 1 difference median {:.1} um, 95th {:.1} um, max {:.1} um \
             ({} rows); mode 2 median {:.3} mm, max {:.3} mm ({} rows); AHRS stamps vs the \
             recording's median {:.1} us, max {:.1} us; player {stats:?}",
            session.name,
            c.telegrams,
            c.matched,
            c.same_mode,
            100.0 * c.same_mode as f64 / c.matched.max(1) as f64,
            c.identical,
            p(&c.tracker_diffs, 50.0) * 1e6,
            p(&c.tracker_diffs, 95.0) * 1e6,
            p(&c.tracker_diffs, 100.0) * 1e6,
            c.tracker_diffs.len(),
            p(&c.reckoning_diffs, 50.0) * 1e3,
            p(&c.reckoning_diffs, 100.0) * 1e3,
            c.reckoning_diffs.len(),
            p(&shifts, 50.0) * 1e6,
            p(&shifts, 100.0) * 1e6,
        );
        // A telegram for nearly every expected row (rate_hz above the
        // AHRS rate), in the mode the offline replay gives, at nearly the
        // same position: the same fixes and samples, stamped by a clock
        // mapping that saw slightly different arrivals (the player's
        // thread, like any on this VM, sometimes wakes tens of ms late).
        // The 95th percentile grows with how often the player's threads
        // were late: a fix the player sent tens of ms late leaves the
        // daemon carrying an older fix over that long, where the offline
        // replay had the newer one (measured on this shared VM: 85-120 um
        // in quiet runs, up to 250 um in busy ones, with 30-110 late
        // reads). A real regression (a clock mapping or a fix applied
        // wrongly) is millimetres.
        // A device without a clock (WIT-motion) is stamped on arrival for
        // its first 1.3 s, until its rate is known (then its sample count
        // is its clock, `trackfuse_core::clock::ArrivalStamper`): somewhat wider
        // bounds.
        let t = Tolerance::of(session.ahrs);
        assert!(
            c.matched as f64 >= t.matched * out.len() as f64,
            "{}: {} of {} rows matched",
            session.name,
            c.matched,
            out.len()
        );
        assert!(
            c.same_mode as f64 >= 0.95 * c.matched as f64,
            "{}: {} of {} in the same mode",
            session.name,
            c.same_mode,
            c.matched
        );
        assert!(
            p(&c.tracker_diffs, 95.0) < t.mode_1_p95_m
                && p(&c.tracker_diffs, 100.0) < t.mode_1_max_m,
            "{}: mode 1 differences",
            session.name
        );
        assert!(
            p(&c.reckoning_diffs, 100.0) < t.mode_2_max_m,
            "{}: mode 2 differences",
            session.name
        );
        player.stop();
    }
}

/// Records every session anew from the simulated devices (real time,
/// about 15 s each). Run by hand; then bless and commit with a reason.
#[test]
#[ignore = "records the golden sessions anew; run by hand (docs/golden.md)"]
fn record_sessions() {
    let _one_at_a_time = support::daemon::exclusive();
    // TRACKFUSE_GOLDEN_ONLY=NAME records that session only.
    let only = std::env::var("TRACKFUSE_GOLDEN_ONLY").ok();
    for session in SESSIONS
        .iter()
        .filter(|s| only.as_deref().is_none_or(|o| o == s.name))
    {
        let dir = session.dir();
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let scratch = support::scratch(&format!("golden-record-{}", session.name));
        let scenario = session.scenario();
        let devices = SimulatedDevices::start(
            scenario.clone(),
            DeviceOptions {
                ahrs_link: Some(scratch.join("ahrs")),
                looping: false,
                faults: session.faults(),
                tracker_protocol: session.tracker,
                ahrs_protocol: session.ahrs,
                ahrs_c_s_b: session.ahrs.default_mounting().c_s_b(),
                ..DeviceOptions::default()
            },
        )
        .unwrap();
        let config = session.config();
        std::fs::write(dir.join("config.toml"), &config).unwrap();
        let listen = format!("127.0.0.1:{}", free_udp_port()).parse().unwrap();
        let live = live_config(
            &config,
            devices.tracker_addr(),
            &devices.ahrs_path(),
            listen,
            &format!("\n[record]\ndir = \"{}\"\nraw = true\n", dir.display()),
        );
        let daemon = Daemon::start(&scratch, &live, listen);
        let deadline = Instant::now() + Duration::from_secs_f64(scenario.duration_s + 10.0);
        while !devices.finished() && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(50));
        }
        std::thread::sleep(Duration::from_millis(300));
        let (status, _) = daemon.stop();
        assert!(status.success());
        devices.stop();
        // The daemon recorded into a session directory of its own: its
        // files become the session's.
        let recorded = support::recording_session(&dir);
        for name in ["ahrs.cap", "tracker.cap", "A.csv", "T.csv"] {
            std::fs::rename(recorded.join(name), dir.join(name)).unwrap();
        }
        std::fs::remove_dir(&recorded).unwrap();
        // The provenance into the captures' and recordings' headers.
        let header: String = session
            .provenance()
            .iter()
            .map(|l| format!("# {l}\n"))
            .collect();
        // The daemon's own provenance line names the scratch config's
        // path: replaced by the session's.
        for name in ["ahrs.cap", "tracker.cap", "A.csv", "T.csv"] {
            let path = dir.join(name);
            let text = std::fs::read_to_string(&path).unwrap();
            let keep = if name.ends_with(".cap") { 3 } else { 0 };
            let mut out = String::new();
            for (i, line) in text.lines().enumerate() {
                if i == keep {
                    out.push_str(&header);
                }
                if !line.starts_with("# recorded by trackfuse") {
                    out.push_str(line);
                    out.push('\n');
                }
            }
            std::fs::write(&path, out).unwrap();
        }
        println!("recorded {}", dir.display());
    }
}
