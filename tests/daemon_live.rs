//! The real daemon, end to end: simulated devices on a pseudo-terminal and
//! a TCP socket, telegrams over UDP, judged against the simulator's truth.

mod support;

use std::time::Duration;

use support::daemon::{Daemon, SampleIndex, assert_sane, collect, config_for, free_udp_port};
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::fused::Mode;

#[test]
fn tracker_mode_follows_truth_to_micrometres() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("live-tracker");
    let mut scenario = Scenario::by_name("visible", 11).unwrap();
    scenario.duration_s = 12.0;
    // A near-perfect tracker, so that what is measured is the daemon's
    // timing and carrying, not the tracker's noise.
    scenario.sensors.tracker_noise_um = 1.0;
    scenario.sensors.tracker_noise_um_per_m = 0.0;
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = support::daemon::loopback_listen();
    let daemon = Daemon::start(
        &dir,
        &config_for(&scenario, &devices, listen, "rate_hz = 1000.0"),
        listen,
    );
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, Duration::from_secs(6));
    assert_sane(&telegrams, Duration::from_millis(500));
    let index = SampleIndex::new(devices.played());
    // The daemon's own delay: from the sample's write to the telegram's
    // reception.
    let delays: Vec<f64> = telegrams
        .iter()
        .filter_map(|r| {
            let p = index.at(r.telegram.time_unix_ns)?;
            Some((r.received_unix_ns as i64 - p.written_unix_ns) as f64 * 1e-6)
        })
        .collect();
    println!(
        "write-to-reception delay: median {:.3} ms, 99th {:.3} ms, max {:.3} ms",
        support::median(delays.clone()),
        support::percentile(delays.clone(), 0.99),
        delays.iter().copied().fold(0.0, f64::max)
    );
    let mut errors = Vec::new();
    for r in &telegrams {
        let t = &r.telegram;
        if t.mode != Mode::Tracker || t.flags.ahrs_stale {
            continue;
        }
        let p = index.at(t.time_unix_ns).unwrap();
        let truth = devices.truth_at_device_time(p.device_t_s).unwrap();
        let e = (nalgebra::Vector3::from(t.position_m) - truth.reflector_n).norm();
        errors.push(e);
    }
    let n = errors.len();
    assert!(n > 500, "{n} tracker-mode telegrams");
    let rms = support::rms(errors.iter().copied());
    let max = errors.iter().copied().fold(0.0, f64::max);
    let median = support::median(errors.clone());
    // The same simulation fused offline (what replay does, perfect timing):
    // the floor the live path is judged against.
    let (offline, _, _) =
        support::run_engine(support::engine_config(&scenario), devices.simulation());
    let offline_errors: Vec<f64> = offline
        .iter()
        .zip(&devices.simulation().truth)
        .filter(|(s, _)| s.mode == Mode::Tracker && s.t.as_secs_f64() > 1.0)
        .map(|(s, t)| (s.position - t.reflector_n).norm())
        .collect();
    let offline_median = support::median(offline_errors);
    println!("offline (replay) median {:.1} um", offline_median * 1e6);
    let p95 = support::percentile(errors.clone(), 0.95);
    println!(
        "tracker mode over the live path: {n} telegrams, error median {:.1} um, 95th {:.1} um, RMS {:.1} um, max {:.1} um",
        median * 1e6,
        p95 * 1e6,
        rms * 1e6,
        max * 1e6
    );
    // The tracker's noise is 1 um here; what remains is the carrying of
    // the fix over up to 10 ms by the filter's velocity (a few mm/s of
    // error) and the two clocks' mappings. Stalls of the simulator's
    // threads on a loaded machine (a fix delayed by tens of ms is carried
    // that much further) make the tail.
    assert!(
        median < 1.5 * offline_median + 10e-6,
        "median {median} vs offline {offline_median}"
    );
    // On a quiet machine the 95th percentile is 50-70 um; the bound leaves
    // room for a loaded CI machine (the simulator's threads then stall).
    assert!(p95 < 200e-6, "95th {p95}");
    assert!(max < 1e-3, "max {max}");
    let (status, took) = daemon.stop();
    assert!(status.success(), "{status:?}");
    assert!(took < Duration::from_secs(1), "{took:?}");
}

/// A tracker whose fixes arrive 8 ms late with nothing in the config
/// saying so: the status line shows the latency estimate settling, and the
/// tracker-mode output is as close to truth as the same drive replayed.
#[test]
fn an_unstated_tracker_latency_is_found_live() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("live-latency");
    let mut scenario = Scenario::by_name("installation", 4).unwrap();
    scenario.imperfections = trackfuse::sim::scenario::Imperfections {
        tracker_latency_s: 0.008,
        ..trackfuse::sim::scenario::Imperfections::none()
    };
    scenario.duration_s = 42.0;
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = support::daemon::loopback_listen();
    let config = config_for(&scenario, &devices, listen, "");
    assert!(
        !config.contains("latency_"),
        "the config does not state it: {config}"
    );
    let daemon = Daemon::start(&dir, &config, listen);
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, Duration::from_secs(40));
    assert_sane(&telegrams, Duration::from_millis(500));
    // The status lines' estimates: "latency 8.12 ms +-0.31 (settling)".
    let estimates: Vec<(f64, f64)> = daemon
        .log()
        .iter()
        .filter_map(|l| {
            let rest = l.split("| latency ").nth(1)?;
            let mut words = rest.split_whitespace();
            let value: f64 = words.next()?.parse().ok()?;
            let _ms = words.next()?;
            let sigma: f64 = words.next()?.trim_start_matches("+-").parse().ok()?;
            Some((value, sigma))
        })
        .collect();
    assert!(estimates.len() > 20, "{:?}", daemon.log());
    let (first, last) = (estimates[0], *estimates.last().unwrap());
    println!(
        "status line latency: first {:.2} ms +-{:.2}, last {:.2} ms +-{:.2} ({} lines)",
        first.0,
        first.1,
        last.0,
        last.1,
        estimates.len()
    );
    assert!(last.1 < first.1 / 3.0, "{estimates:?}");
    assert!((last.0 - 8.0).abs() < 3.0 * last.1 + 0.5, "{estimates:?}");
    // Tracker mode against truth, live and replayed.
    let index = SampleIndex::new(devices.played());
    // Each live tracker-mode error, and whether it is within 3 sigma of
    // what the telegram claims (sigma_m per axis, root-sum-squared).
    let live_and_covered: Vec<(f64, bool)> = telegrams
        .iter()
        .filter(|r| r.telegram.mode == Mode::Tracker && !r.telegram.flags.ahrs_stale)
        .filter_map(|r| {
            let p = index.at(r.telegram.time_unix_ns)?;
            let truth = devices.truth_at_device_time(p.device_t_s)?;
            (truth.t_s > 20.0).then(|| {
                let e = (nalgebra::Vector3::from(r.telegram.position_m) - truth.reflector_n).norm();
                let s = nalgebra::Vector3::from(r.telegram.sigma_m.map(f64::from)).norm();
                (e, e <= 3.0 * s)
            })
        })
        .collect();
    let live: Vec<f64> = live_and_covered.iter().map(|x| x.0).collect();
    let covered = live_and_covered.iter().filter(|x| x.1).count() as f64
        / live_and_covered.len().max(1) as f64;
    let (offline, _, _) =
        support::run_engine(support::engine_config(&scenario), devices.simulation());
    let replayed: Vec<f64> = offline
        .iter()
        .zip(&devices.simulation().truth)
        .filter(|(s, t)| s.mode == Mode::Tracker && t.t_s > 20.0 && t.t_s < 42.0)
        .map(|(s, t)| (s.position - t.reflector_n).norm())
        .collect();
    let (m_live, m_replay) = (support::median(live.clone()), support::median(replayed));
    println!(
        "tracker mode after 20 s: live median {:.0} um ({} telegrams, {:.1} % within 3 sigma), replayed {:.0} um",
        m_live * 1e6,
        live.len(),
        covered * 100.0,
        m_replay * 1e6
    );
    assert!(live.len() > 1000, "{}", live.len());
    // Live and replayed differ by where each offset estimate has got to
    // (the live fixes arrive with the link's own latency, and the live
    // estimate is still settling): at 1.5 m/s, up to the speed times twice
    // the estimate's sigma. The claimed sigma covers the live error.
    let allowance = 2.0 * 1.5 * last.1 * 1e-3;
    assert!(
        m_live < 1.5 * m_replay + allowance,
        "{m_live} vs {m_replay} (+{allowance})"
    );
    assert!(covered > 0.95, "{covered}");
    let (status, _) = daemon.stop();
    assert!(status.success(), "{status:?}");
}

#[test]
fn under_systemd_the_log_has_journal_priorities_and_no_time_stamps() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("live-journal");
    let listen = support::daemon::loopback_listen();
    // No devices at all: the daemon runs, warns that the AHRS is missing
    // and the tracker refuses, and sends mode 0.
    let config = format!(
        "[site]\nlatitude_deg = 39.1\n[alignment]\nc_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n[tracker]\nconnect = \"127.0.0.1:9\"\n[ahrs]\ndevice = \"{}\"\n[output]\nlisten = \"{listen}\"\n",
        dir.join("no-such-device").display()
    );
    let daemon = Daemon::start_with_env(&dir, &config, listen, &[("JOURNAL_STREAM", "8:12345")]);
    daemon.wait_for_log("cannot open AHRS device", Duration::from_secs(5));
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, Duration::from_millis(500));
    assert!(telegrams.len() >= 30, "{}", telegrams.len());
    assert!(telegrams.iter().all(|r| r.telegram.mode == Mode::Invalid));
    assert_sane(&telegrams, Duration::from_millis(500));
    let log = daemon.log();
    let (status, _) = daemon.stop();
    assert!(status.success());
    assert!(
        log.iter()
            .any(|l| l.starts_with("<6>") && l.contains("running")),
        "{log:?}"
    );
    assert!(
        log.iter()
            .any(|l| l.starts_with("<4>") && l.contains("cannot open AHRS device")),
        "{log:?}"
    );
    // Every line has its priority, none a time stamp (the journal adds one).
    assert!(
        log.iter()
            .all(|l| l.starts_with('<') && !l.contains("2026-") && !l.contains("Z  ")),
        "{log:?}"
    );
    // The missing AHRS is reported once (then once a minute), not per try.
    assert_eq!(
        log.iter()
            .filter(|l| l.contains("cannot open AHRS device"))
            .count(),
        1
    );
}

#[test]
fn the_demo_config_runs_on_its_simulated_devices() {
    run_demo("demo.toml");
}

#[test]
fn the_witmotion_demo_runs_on_its_simulated_devices() {
    run_demo("demo-witmotion.toml");
}

#[test]
fn the_emscon_demo_runs_on_its_simulated_devices() {
    run_demo("demo-emscon.toml");
}

#[test]
fn the_xsens_demo_runs_on_its_simulated_devices() {
    run_demo("demo-xsens.toml");
}

#[test]
fn the_vectornav_demo_runs_on_its_simulated_devices() {
    run_demo("demo-vectornav.toml");
}

/// Every `config/demo*.toml` has a test above that runs it.
#[test]
fn every_demo_config_is_exercised() {
    let tested = [
        "demo.toml",
        "demo-witmotion.toml",
        "demo-emscon.toml",
        "demo-xsens.toml",
        "demo-vectornav.toml",
    ];
    let source = std::fs::read_to_string(file!()).unwrap();
    for entry in std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/config")).unwrap() {
        let name = entry.unwrap().file_name().to_string_lossy().to_string();
        if name.starts_with("demo") && name.ends_with(".toml") {
            assert!(
                tested.contains(&name.as_str())
                    && source.contains(&format!("run_demo(\"{name}\")")),
                "config/{name} has no test that runs it"
            );
        }
    }
}

/// The README's main command on `config/NAME`, with the UDP port moved to
/// a free one: tracker-mode telegrams against truth and the status line.
fn run_demo(name: &str) {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch(&format!("live-{name}"));
    let listen: std::net::SocketAddr = format!("127.0.0.1:{}", free_udp_port()).parse().unwrap();
    let demo = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("config")
            .join(name),
    )
    .unwrap();
    assert!(demo.contains("listen = \"127.0.0.1:7700\""));
    let config = demo.replace(
        "listen = \"127.0.0.1:7700\"",
        &format!("listen = \"{listen}\""),
    );
    let daemon = Daemon::start(&dir, &config, listen);
    daemon.wait_for_log("mode=tracker", Duration::from_secs(5));
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, Duration::from_secs(2));
    assert_sane(&telegrams, Duration::from_millis(500));
    let tracker = telegrams
        .iter()
        .filter(|r| r.telegram.mode == Mode::Tracker)
        .count();
    assert!(tracker > 150, "{name}: {tracker} mode-1 telegrams in 2 s");
    // The status line: mode, position, rates, subscribers, error vs truth.
    daemon.wait_for_log("1 subscribers", Duration::from_secs(3));
    let log = daemon.log();
    let status = log
        .iter()
        .rev()
        .find(|l| l.contains("mode=tracker") && l.contains("error vs truth"))
        .unwrap_or_else(|| {
            panic!(
                "{name}: no status line with the truth error:\n{}",
                log.join("\n")
            )
        });
    println!("{name}: {status}");
    let ahrs_hz: f64 = status
        .split("ahrs ")
        .nth(1)
        .and_then(|s| s.split(" Hz").next())
        .and_then(|s| s.parse().ok())
        .unwrap();
    assert!((150.0..=250.0).contains(&ahrs_hz), "{status}");
    let mm: f64 = status
        .split("error vs truth ")
        .nth(1)
        .and_then(|s| s.trim_end_matches(" mm").parse().ok())
        .unwrap();
    // The tracker's own noise at 14 m is about 0.15 mm.
    assert!(mm < 1.0, "{status}");
    let (status, took) = daemon.stop();
    assert!(status.success(), "{status:?}");
    assert!(took < Duration::from_secs(1), "{took:?}");
}
