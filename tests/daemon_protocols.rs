//! Every device protocol end to end through the real daemon: the
//! simulated devices speak Xsens MTData2, VectorNav binary or WIT-motion on
//! a pseudo-terminal, or emScon TPI on TCP, through a scenario with a beam
//! break the tracker reports and one it does not; the telegrams are judged
//! against the simulator's truth.

mod support;

use std::time::{Duration, Instant};

use nalgebra::Vector3;
use support::daemon::{Daemon, SampleIndex, assert_sane, collect, free_udp_port};
use trackfuse::client::Received;
use trackfuse::sim::devices::{DeviceOptions, SentReport, SimulatedDevices};
use trackfuse::sim::scenario::{Occlusion, OcclusionKind, Scenario};
use trackfuse_core::fused::Mode;
use trackfuse_core::mounting::Mounting;
use trackfuse_protocol::device::{AhrsProtocol, TrackerProtocol};

/// Reported beam break (a `lost` line, an emScon error packet).
const LOST: (f64, f64) = (4.0, 5.0);
/// Unreported: the tracker just says nothing.
const SILENT: (f64, f64) = (7.0, 7.8);
/// Collected until this device time.
const END_S: f64 = 9.5;
/// A device clock's drift estimate settles about 12 s after the daemon's
/// first sample: its status line is read by this time (the scenario runs
/// on until then).
const SETTLED_BY_S: f64 = 16.0;

/// A change of mode, timed from the simulated tracker's write that caused
/// it (a tracker thread woken late by this shared machine moves the
/// write, and the daemon rightly follows).
#[derive(Debug, Clone, Copy)]
struct Switch {
    /// From the write to the first telegram in the new mode (its stamp), ms.
    after_write_ms: f64,
    /// How long the daemon's stream stalled meanwhile, ms (0 normally).
    stalled_ms: f64,
}

impl Switch {
    const NEVER: Switch = Switch {
        after_write_ms: f64::INFINITY,
        stalled_ms: 0.0,
    };
}

struct Outcome {
    in_view_median_um: f64,
    in_view_max_um: f64,
    /// Into dead reckoning at each occlusion, from the `lost` report and
    /// from the last fix before the silence.
    to_dead_reckoning: [Switch; 2],
    /// Worst error in dead reckoning, mm.
    dead_reckoning_max_mm: f64,
    /// Back to mode 1, from the first fix after each occlusion.
    back_to_tracker: [Switch; 2],
    status_line: String,
}

impl Outcome {
    /// The one-line summary of a protocol's run, with its `in_view`
    /// mode-1 telegrams.
    fn print(&self, name: &str, in_view: usize) {
        println!(
            "{name}: {} in-view mode-1 telegrams, error median {:.1} um, max {:.1} um; \
             mode 2 {:.1} ms after the `lost` was written, {:.1} ms after the last fix before the silence \
             (the stream stalled {:.1} / {:.1} ms meanwhile); \
             dead reckoning worst {:.2} mm; mode 1 again {:.1} / {:.1} ms after the first fix written after each \
             (stalled {:.1} / {:.1} ms)\n  {}",
            in_view,
            self.in_view_median_um,
            self.in_view_max_um,
            self.to_dead_reckoning[0].after_write_ms,
            self.to_dead_reckoning[1].after_write_ms,
            self.to_dead_reckoning[0].stalled_ms,
            self.to_dead_reckoning[1].stalled_ms,
            self.dead_reckoning_max_mm,
            self.back_to_tracker[0].after_write_ms,
            self.back_to_tracker[1].after_write_ms,
            self.back_to_tracker[0].stalled_ms,
            self.back_to_tracker[1].stalled_ms,
            self.status_line
        );
    }
}

/// The visible scenario with a reported and an unreported break, run until
/// a device clock's drift estimate has settled when the AHRS has one.
fn scenario_with_breaks(device_clock: bool) -> Scenario {
    let mut scenario = Scenario::by_name("visible", 31).unwrap();
    scenario.duration_s = if device_clock { SETTLED_BY_S } else { END_S } + 0.5;
    scenario.occlusions = vec![
        Occlusion {
            start_s: LOST.0,
            end_s: LOST.1,
            kind: OcclusionKind::Lost,
        },
        Occlusion {
            start_s: SILENT.0,
            end_s: SILENT.1,
            kind: OcclusionKind::Silent,
        },
    ];
    scenario
}

/// The changes of mode at each of the `occlusions` in `telegrams`, timed
/// from the simulated tracker's writes (`sent`; AHRS samples `period_ns`
/// apart): into dead reckoning and back to the tracker.
fn mode_switches(
    telegrams: &[Received],
    index: &SampleIndex,
    sent: &[SentReport],
    period_ns: f64,
    occlusions: [(f64, f64); 2],
) -> ([Switch; 2], [Switch; 2]) {
    let device_t = |r: &Received| index.at(r.telegram.time_unix_ns).map(|p| p.device_t_s);
    // The daemon's stamps and the simulator's write times are both UNIX ns.
    // A daemon this shared machine stops for tens of ms learns of a
    // break, or of the beam back, that much later (and rightly sends what
    // it fused before in the old mode); its stream then has a gap as long,
    // which is allowed for: the longest gap between receptions from the
    // write to the telegram in the new mode, beyond two AHRS periods.
    let stall_ms = |from_unix_ns: i64, until: &Received| {
        let from = u64::try_from(from_unix_ns).unwrap_or(0);
        let mut received: Vec<u64> = telegrams
            .iter()
            .map(|r| r.received_unix_ns)
            .filter(|&t| t <= until.received_unix_ns)
            .collect();
        received.sort_unstable();
        let gap = received
            .windows(2)
            .filter(|w| w[1] >= from)
            .map(|w| (w[1] - w[0]) as f64)
            .fold(0.0, f64::max);
        (gap - 2.0 * period_ns).max(0.0) * 1e-6
    };
    let first_from = |device_s: f64, mode: Mode| {
        telegrams
            .iter()
            .find(|r| r.telegram.mode == mode && device_t(r).is_some_and(|t| t >= device_s))
    };
    let stamp = |r: &Received| i64::try_from(r.telegram.time_unix_ns).unwrap_or(i64::MAX);
    // Into dead reckoning: from the write of what started it, the `lost`
    // or the last fix before the silence.
    let switch = |written: Option<&SentReport>, first: Option<&Received>| match (written, first) {
        (Some(w), Some(r)) => Switch {
            after_write_ms: (stamp(r) - w.written_unix_ns) as f64 * 1e-6,
            stalled_ms: stall_ms(w.written_unix_ns, r),
        },
        _ => Switch::NEVER,
    };
    let to_dr = occlusions.map(|(s, _)| {
        let dr = first_from(s, Mode::DeadReckoning);
        let written = dr.and_then(|r| sent.iter().rev().find(|w| w.written_unix_ns <= stamp(r)));
        switch(written, dr)
    });
    // Back to the tracker: from the write of the first fix after it.
    let back = occlusions.map(|(_, e)| {
        let fix = sent.iter().find(|w| !w.lost && w.device_t_s >= e);
        switch(fix, first_from(e, Mode::Tracker))
    });
    (to_dr, back)
}

fn run(name: &str, ahrs: AhrsProtocol, mounting: Mounting, tracker: TrackerProtocol) -> Outcome {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch(&format!("protocols-{name}"));
    let device_clock = matches!(ahrs, AhrsProtocol::XsensMtData2 | AhrsProtocol::VectorNav);
    let scenario = scenario_with_breaks(device_clock);
    let devices = SimulatedDevices::start(
        scenario.clone(),
        DeviceOptions {
            ahrs_link: Some(dir.join("ahrs")),
            looping: false,
            tracker_protocol: tracker,
            ahrs_protocol: ahrs,
            ahrs_c_s_b: mounting.c_s_b(),
            ..DeviceOptions::default()
        },
    )
    .unwrap();
    let started = Instant::now();
    let listen = format!("127.0.0.1:{}", free_udp_port()).parse().unwrap();
    let config = format!(
        "{}connect = \"{}\"\nprotocol = \"{}\"\n\n[ahrs]\ndevice = \"{}\"\nprotocol = \"{}\"\nmounting = {}\n\n[output]\nlisten = \"{listen}\"\nrate_hz = 1000.0\n",
        scenario.config_toml(),
        devices.tracker_addr(),
        tracker.as_str(),
        devices.ahrs_path().display(),
        ahrs.as_str(),
        trackfuse::config::mounting_toml(&mounting),
    );
    let daemon = Daemon::start(&dir, &config, listen);
    let mut sub = daemon.subscribe();
    let until = Duration::from_secs_f64((END_S - started.elapsed().as_secs_f64()).max(0.0));
    let telegrams = collect(&mut sub, until);
    assert_sane(&telegrams, Duration::from_millis(500));
    let index = SampleIndex::new(devices.played());
    let sim = devices.simulation();
    let device_t = |r: &Received| index.at(r.telegram.time_unix_ns).map(|p| p.device_t_s);
    let error = |r: &Received| {
        let p = index.at(r.telegram.time_unix_ns).unwrap();
        (Vector3::from(r.telegram.position_m) - sim.truth[p.index].reflector_n).norm()
    };

    let occlusions = [LOST, SILENT];
    let in_view = |t: f64| t > 1.0 && occlusions.iter().all(|&(s, e)| t < s - 0.01 || t > e + 0.8);
    let mut view = Vec::new();
    let mut dr_worst = 0f64;
    for r in &telegrams {
        let Some(t) = device_t(r) else { continue };
        match r.telegram.mode {
            Mode::Tracker if in_view(t) && !r.telegram.flags.ahrs_stale => view.push(error(r)),
            Mode::DeadReckoning => dr_worst = dr_worst.max(error(r)),
            _ => {}
        }
    }
    let period_ns = 1e9 / scenario.sensors.ahrs_rate_hz;
    let (to_dr, back) = mode_switches(
        &telegrams,
        &index,
        &devices.tracker_sent(),
        period_ns,
        occlusions,
    );
    let newest_status = || {
        daemon
            .log()
            .into_iter()
            .rev()
            .find(|l| l.contains(" | ahrs "))
            .unwrap_or_default()
    };
    let mut status_line = newest_status();
    while device_clock
        && (status_line.contains("(settling)") || !status_line.contains("ahrs clock"))
        && started.elapsed() < Duration::from_secs_f64(SETTLED_BY_S)
    {
        std::thread::sleep(Duration::from_millis(100));
        status_line = newest_status();
    }
    let (status, took) = daemon.stop();
    assert!(
        status.success() && took < Duration::from_secs(1),
        "{status:?} {took:?}"
    );
    let outcome = Outcome {
        in_view_median_um: support::median(view.clone()) * 1e6,
        in_view_max_um: view.iter().copied().fold(0.0, f64::max) * 1e6,
        to_dead_reckoning: to_dr,
        dead_reckoning_max_mm: dr_worst * 1e3,
        back_to_tracker: back,
        status_line,
    };
    outcome.print(name, view.len());
    assert!(view.len() > 800, "{name}: {} in-view telegrams", view.len());
    outcome
}

/// What every protocol must give: the tracker's micrometres in view, dead
/// reckoning within a tracker period or two of a reported break and
/// after the timeout of a silent one (both timed from the simulated
/// tracker's writes), millimetres of drift, and mode 1
/// again soon after the beam is back.
fn assert_common(name: &str, o: &Outcome, in_view_max_um: f64) {
    // The scenario's tracker: 15 um + 5 um/m at about 14 m.
    assert!(
        o.in_view_median_um < 150.0,
        "{name}: {}",
        o.in_view_median_um
    );
    assert!(
        o.in_view_max_um < in_view_max_um,
        "{name}: {}",
        o.in_view_max_um
    );
    let [lost, silent] = o.to_dead_reckoning;
    assert!(
        lost.after_write_ms < 30.0 + lost.stalled_ms,
        "{name}: {lost:?}"
    );
    // Silent: the 50 ms timeout, plus a sample.
    assert!(
        (40.0..120.0 + silent.stalled_ms).contains(&silent.after_write_ms),
        "{name}: {silent:?}"
    );
    assert!(
        o.dead_reckoning_max_mm < 20.0,
        "{name}: {}",
        o.dead_reckoning_max_mm
    );
    assert!(
        o.back_to_tracker
            .iter()
            .all(|b| b.after_write_ms < 100.0 + b.stalled_ms),
        "{name}: {:?}",
        o.back_to_tracker
    );
}

#[test]
fn xsens_mtdata2_with_its_device_clock() {
    let o = run(
        "xsens",
        AhrsProtocol::XsensMtData2,
        Mounting::Flu,
        TrackerProtocol::Text,
    );
    assert_common("xsens", &o, 1000.0);
    // The device's clock is mapped: offset and drift in the status line.
    assert_clock_settled(&o);
}

/// The device's clock is mapped, its drift estimate settled and near the
/// simulated device's zero.
fn assert_clock_settled(o: &Outcome) {
    let line = &o.status_line;
    assert!(line.contains("ahrs clock offset"), "{line}");
    assert!(!line.contains("(settling)"), "{line}");
    let drift: f64 = line
        .split("drift ")
        .nth(1)
        .and_then(|s| s.split(" ppm").next())
        .and_then(|s| s.parse().ok())
        .unwrap();
    assert!(drift.abs() < 20.0, "{line}");
}

#[test]
fn vectornav_binary() {
    let o = run(
        "vectornav",
        AhrsProtocol::VectorNav,
        Mounting::Frd,
        TrackerProtocol::Text,
    );
    assert_common("vectornav", &o, 1000.0);
    assert_clock_settled(&o);
}

#[test]
fn witmotion_without_a_device_clock() {
    let o = run(
        "witmotion",
        AhrsProtocol::WitMotion,
        Mounting::Rfu,
        TrackerProtocol::Text,
    );
    // Stamped on arrival for its first 1.3 s, where a sample read late
    // (the simulator's thread descheduled for a few ms) is placed late: at
    // 1.5 m/s a 2 ms stall is 3 mm. Then the sample count at its 200 Hz is
    // its clock, which removes that (stamped on arrival throughout, this
    // was 2.7-3.7 mm; measured now 0.54 mm).
    assert_common("witmotion", &o, 1500.0);
    // No device clock, nothing to map.
    assert!(
        !o.status_line.contains("ahrs clock offset"),
        "{}",
        o.status_line
    );
}

#[test]
fn emscon_tracker_with_its_beam_break_and_re_arm() {
    let o = run(
        "emscon",
        AhrsProtocol::Text,
        Mounting::Rfu,
        TrackerProtocol::Emscon,
    );
    // The reported break is the error packet; the re-arm comes 500 ms
    // after it, so after a 1 s occlusion points flow as soon as the beam
    // is back; after the silent one the tracker never stopped measuring.
    // The points' own times are the clock (as the text protocol's t_s).
    assert_common("emscon", &o, 1000.0);
    // (Stamped on arrival instead, 42 of 900 fixes were refused by the
    // gate: the network's jitter times 1.5 m/s.)
    assert!(
        !o.status_line.contains("fixes rejected") || o.status_line.contains("fixes rejected 0 "),
        "{}",
        o.status_line
    );
}
