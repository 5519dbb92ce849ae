//! The real daemon against failing sources: occlusions, a tracker that is
//! absent, reset or silent, an AHRS that sends garbage or disappears, and
//! nothing connected at all. Simulated devices on a pseudo-terminal and a
//! loopback TCP port, telegrams over loopback UDP, every stream checked
//! with `assert_sane` and judged against the simulator's truth.
//!
//! Times below are device times: the simulator's scenario time, which
//! starts at `SimulatedDevices::start`. A telegram's device time is its
//! UNIX time minus the offset of the AHRS lines' earliest writes.

mod support;

use std::time::{Duration, Instant};

use nalgebra::Vector3;
use support::daemon::{Daemon, SampleIndex, assert_sane, collect, config_for, free_udp_port};
use trackfuse::client::Received;
use trackfuse::sim::devices::{
    DeviceFault, DeviceOptions, PlayedSample, ScheduledFault, SimulatedDevices,
};
use trackfuse::sim::scenario::{Occlusion, OcclusionKind, Scenario};
use trackfuse_core::fused::Mode;
use trackfuse_protocol::telegram::NO_FIX;

/// Telegram age allowed at reception: the machine is loaded, and the
/// simulator's own threads can stall for tens of milliseconds.
const MAX_AGE: Duration = Duration::from_millis(500);

/// Serialises starting devices and daemons across this file's tests: the
/// simulator marks its pty masters close-on-exec right after creating
/// them, and a daemon spawned by another thread in between would inherit
/// one (and keep the pty alive after `AhrsClose`).
static SPAWN: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn spawn_lock() -> std::sync::MutexGuard<'static, ()> {
    SPAWN.lock().unwrap_or_else(|e| e.into_inner())
}

/// The simulated devices of one test, and when they started.
struct Bench {
    scenario: Scenario,
    devices: SimulatedDevices,
    started: Instant,
    // Last, so it is removed after the devices have stopped.
    dir: support::Scratch,
}

impl Bench {
    fn start(name: &str, scenario: Scenario, faults: Vec<ScheduledFault>) -> Self {
        let dir = support::scratch(name);
        let guard = spawn_lock();
        let devices = SimulatedDevices::start(
            scenario.clone(),
            DeviceOptions {
                ahrs_link: Some(dir.join("ahrs")),
                looping: false,
                faults,
                ..DeviceOptions::default()
            },
        )
        .unwrap();
        drop(guard);
        Self {
            dir,
            scenario,
            devices,
            started: Instant::now(),
        }
    }

    /// Starts the daemon on these devices (`output_extra` as in
    /// `config_for`).
    fn daemon(&self, output_extra: &str) -> Daemon {
        let listen = format!("127.0.0.1:{}", free_udp_port()).parse().unwrap();
        let _guard = spawn_lock();
        Daemon::start(
            &self.dir,
            &config_for(&self.scenario, &self.devices, listen, output_extra),
            listen,
        )
    }

    /// Device time now, s (to within the start's own few microseconds).
    fn now_s(&self) -> f64 {
        self.started.elapsed().as_secs_f64()
    }

    /// The time left until device time `t_s`.
    fn until(&self, t_s: f64) -> Duration {
        Duration::from_secs_f64((t_s - self.now_s()).max(0.0))
    }

    fn clock(&self) -> DeviceClock {
        DeviceClock::new(&self.devices.played())
    }
}

/// UNIX time to device time, along the earliest AHRS writes (the same
/// offset `SampleIndex` uses).
struct DeviceClock {
    offset_ns: i64,
}

impl DeviceClock {
    fn new(played: &[PlayedSample]) -> Self {
        let offset_ns = played
            .iter()
            .map(|p| p.written_unix_ns - (p.device_t_s * 1e9).round() as i64)
            .min()
            .expect("some AHRS lines were written");
        Self { offset_ns }
    }

    /// The UNIX time of a device time, ns.
    fn unix_ns(&self, t_s: f64) -> i64 {
        self.offset_ns + (t_s * 1e9).round() as i64
    }

    /// The device time of a telegram, s.
    fn t(&self, r: &Received) -> f64 {
        (r.telegram.time_unix_ns as i64 - self.offset_ns) as f64 * 1e-9
    }
}

fn code(r: &Received) -> u8 {
    r.telegram.mode.code()
}

fn position(r: &Received) -> Vector3<f64> {
    Vector3::from(r.telegram.position_m)
}

/// The stream as runs of equal mode and stale flag, for the output (and
/// for reading a failure): `mode1 0.412..3.998 (716)`.
fn segments(clock: &DeviceClock, telegrams: &[Received]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < telegrams.len() {
        let key = |r: &Received| (code(r), r.telegram.flags.ahrs_stale);
        let k = key(&telegrams[i]);
        let mut j = i;
        while j + 1 < telegrams.len() && key(&telegrams[j + 1]) == k {
            j += 1;
        }
        out.push(format!(
            "mode{}{} {:.3}..{:.3} ({})",
            k.0,
            if k.1 { " stale" } else { "" },
            clock.t(&telegrams[i]),
            clock.t(&telegrams[j]),
            j - i + 1
        ));
        i = j + 1;
    }
    out.join(", ")
}

/// Flag bit0 is set on every mode-1 telegram that follows a mode-0 or
/// mode-2 one (telegrams in sequence, none lost between); returns how many
/// such reacquisitions there were.
fn check_reacquired(telegrams: &[Received]) -> usize {
    let mut n = 0;
    for w in telegrams.windows(2) {
        let (a, b) = (&w[0].telegram, &w[1].telegram);
        if b.sequence != a.sequence.wrapping_add(1) {
            continue;
        }
        if b.mode == Mode::Tracker && a.mode != Mode::Tracker {
            assert!(
                b.flags.reacquired,
                "a mode-1 telegram after mode {} without bit0: {b:?}",
                a.mode.code()
            );
            n += 1;
        } else if b.flags.reacquired {
            println!(
                "  note: bit0 on a telegram after mode {}: {b:?}",
                a.mode.code()
            );
        }
    }
    n
}

/// The tracker's "connected" lines (not the status line's "(not
/// connected)").
fn connected_lines(daemon: &Daemon) -> Vec<String> {
    daemon
        .log()
        .into_iter()
        .filter(|l| l.contains("tracker") && l.ends_with(" connected"))
        .collect()
}

fn log_lines(daemon: &Daemon, needle: &str) -> Vec<String> {
    daemon
        .log()
        .into_iter()
        .filter(|l| l.contains(needle))
        .collect()
}

fn stop(daemon: Daemon) {
    let (status, took) = daemon.stop();
    assert!(status.success(), "{status:?}");
    assert!(took < Duration::from_secs(1), "{took:?}");
}

/// Telegrams per second over a run of telegrams, by their own times.
fn rate_hz(clock: &DeviceClock, run: &[&Received]) -> f64 {
    if run.len() < 2 {
        return 0.0;
    }
    let span = clock.t(run[run.len() - 1]) - clock.t(run[0]);
    (run.len() - 1) as f64 / span
}

/// Telegrams per second over a run of telegrams, by their reception.
fn reception_rate_hz(run: &[&Received]) -> f64 {
    if run.len() < 2 {
        return 0.0;
    }
    let span = run[run.len() - 1]
        .received_at
        .duration_since(run[0].received_at)
        .as_secs_f64();
    (run.len() - 1) as f64 / span
}

// ---------------------------------------------------------------------------
// 1. Occlusions: dead reckoning, the cap, reacquisition.

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one daemon run through three occlusions, each judged in turn (into dead reckoning, the fix's age and the cap, the reacquisition) against the run's telegrams, clock and truth; split, every part would need all of them"
)]
fn dead_reckoning_inside_occlusions_and_invalid_after_the_cap() {
    let _one_at_a_time = support::daemon::exclusive();
    let mut scenario = Scenario::by_name("visible", 21).unwrap();
    // The vehicle starts at 3 s and is at about 1 m/s from 5 s.
    scenario.duration_s = 14.5;
    scenario.max_dead_reckoning_s = 1.5;
    let lost = |start_s: f64, end_s: f64| Occlusion {
        start_s,
        end_s,
        kind: OcclusionKind::Lost,
    };
    scenario.occlusions = vec![
        // Longer than the cap: mode 2, then mode 0.
        lost(4.0, 6.0),
        // Silent, longer than the cap; shorter than the 2 s after which the
        // daemon would drop the connection (that is test 4's subject).
        Occlusion {
            start_s: 8.0,
            end_s: 9.8,
            kind: OcclusionKind::Silent,
        },
        // Within the cap: dead reckoning throughout.
        lost(12.0, 13.0),
    ];
    let cap = scenario.max_dead_reckoning_s;
    let timeout_s = scenario.tracker_timeout_ms * 1e-3;
    let bench = Bench::start("sources-occlusions", scenario.clone(), Vec::new());
    let daemon = bench.daemon("rate_hz = 1000.0");
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, bench.until(13.9));
    assert_sane(&telegrams, MAX_AGE);
    let clock = bench.clock();
    let index = SampleIndex::new(bench.devices.played());
    let sim = bench.devices.simulation();
    println!("occlusions: {}", segments(&clock, &telegrams));
    let truth_error = |r: &Received| {
        let p = index.at(r.telegram.time_unix_ns).unwrap();
        (position(r) - sim.truth[p.index].reflector_n).norm()
    };

    // In view (after the first second, and 0.2 s after each occlusion):
    // mode 1.
    let first_fix = telegrams
        .iter()
        .position(|r| r.telegram.mode == Mode::Tracker)
        .expect("a mode-1 telegram");
    assert!(
        telegrams[..first_fix]
            .iter()
            .all(|r| r.telegram.mode == Mode::Invalid),
        "before the first fix: {}",
        segments(&clock, &telegrams[..first_fix])
    );
    let in_view = |t: f64| {
        t > 1.0
            && scenario
                .occlusions
                .iter()
                .all(|o| t < o.start_s - 0.01 || t > o.end_s + 0.2)
    };
    let timeout_us = (timeout_s * 1e6) as u32;
    let mut view_errors = Vec::new();
    let mut stalled = 0;
    let mut ahrs_stalled = 0;
    for r in &telegrams {
        let t = clock.t(r);
        if r.telegram.mode == Mode::Tracker {
            assert!(r.telegram.since_fix_us <= timeout_us, "{r:?}");
        }
        if r.telegram.flags.ahrs_stale {
            // The simulator's AHRS thread stalled for 100 ms: the timer
            // sends mode 1 (a fresh fix) or mode 0, never mode 2.
            assert_ne!(r.telegram.mode, Mode::DeadReckoning, "{r:?}");
            ahrs_stalled += 1;
        } else if in_view(t) {
            // Mode 1; or mode 2 when the newest fix is older than the
            // timeout (the simulator's tracker thread stalled).
            match r.telegram.mode {
                Mode::Tracker => view_errors.push(truth_error(r)),
                Mode::DeadReckoning if r.telegram.since_fix_us > timeout_us => stalled += 1,
                _ => panic!("in view at {t:.3} s: {r:?}"),
            }
        }
    }
    println!(
        "in view: {} mode-1 telegrams, error median {:.1} um, max {:.1} um; \
         {stalled} mode-2 telegrams while the fixes were late (tracker stalls), \
         {ahrs_stalled} AHRS-stale telegrams (AHRS stalls)",
        view_errors.len(),
        support::median(view_errors.clone()) * 1e6,
        view_errors.iter().copied().fold(0.0, f64::max) * 1e6
    );
    assert!(view_errors.len() > 1000, "{}", view_errors.len());

    let mut lost_judged = 0;
    for o in &scenario.occlusions {
        let (s, e) = (o.start_s, o.end_s);
        // The run of telegrams other than mode 1 that holds the occlusion
        // (0.1 s after its start it is dead reckoning in any case).
        let mid = telegrams
            .iter()
            .position(|r| clock.t(r) >= s + 0.1 && !r.telegram.flags.ahrs_stale)
            .unwrap();
        assert_eq!(telegrams[mid].telegram.mode, Mode::DeadReckoning, "{o:?}");
        let mut first_out = mid;
        while first_out > 0 && telegrams[first_out - 1].telegram.mode != Mode::Tracker {
            first_out -= 1;
        }
        // The first estimate of the AHRS in it (not an AHRS stall's).
        let fo = telegrams[first_out..]
            .iter()
            .find(|r| !r.telegram.flags.ahrs_stale)
            .unwrap();
        println!(
            "{:?} {s}..{e} s: first mode-{} telegram {:+.1} ms after the start, {:.1} ms after the last fix",
            o.kind,
            code(fo),
            (clock.t(fo) - s) * 1e3,
            fo.telegram.since_fix_us as f64 * 1e-3
        );
        assert_eq!(fo.telegram.mode, Mode::DeadReckoning, "{o:?}: {fo:?}");
        // When the simulator's AHRS thread stalled across the start (a
        // stale telegram opens the run), the samples it then wrote at once
        // were older than that telegram and rightly not sent: the first
        // estimate sent is later.
        if telegrams[first_out].telegram.flags.ahrs_stale {
            println!("  (an AHRS stall at the start: its timing not judged)");
        } else {
            match o.kind {
                // The `lost` report switches at once: at the first
                // estimate after the report was written (the simulator's
                // tracker thread may write it late on a loaded machine,
                // and then the timeout comes first).
                OcclusionKind::Lost => {
                    let lost = bench
                        .devices
                        .lost_sent()
                        .into_iter()
                        .find(|l| l.device_t_s >= s - 1e-6)
                        .expect("a lost report was sent");
                    let late_ms =
                        (lost.written_unix_ns - clock.unix_ns(lost.device_t_s)) as f64 * 1e-6;
                    if late_ms > 0.5 * timeout_s * 1e3 {
                        println!(
                            "  (the lost report was written {late_ms:.1} ms late: not judged)"
                        );
                    } else {
                        lost_judged += 1;
                        assert!(
                            fo.telegram.since_fix_us < timeout_us,
                            "{o:?}: dead reckoning only {} us after the last fix \
                             (the lost report written {late_ms:.1} ms after its time)",
                            fo.telegram.since_fix_us
                        );
                    }
                }
                // Silence: from the timeout on (and at the first sample
                // past it).
                OcclusionKind::Silent => assert!(
                    fo.telegram.since_fix_us as f64 * 1e-6 > timeout_s
                        && (fo.telegram.since_fix_us as f64 * 1e-6) < timeout_s + 0.03,
                    "{o:?}: dead reckoning {} us after the last fix",
                    fo.telegram.since_fix_us
                ),
            }
        }
        let inside: Vec<&Received> = telegrams[first_out..]
            .iter()
            .take_while(|r| r.telegram.mode != Mode::Tracker)
            .collect();
        let mut previous_age = 0u32;
        let mut dr_errors: Vec<(u32, f64)> = Vec::new();
        let mut invalid = 0;
        let mut stale = 0;
        for r in &inside {
            let t = clock.t(r);
            let age = r.telegram.since_fix_us;
            if r.telegram.flags.ahrs_stale {
                // An AHRS stall: no fresh fix either, so mode 0.
                assert_eq!(r.telegram.mode, Mode::Invalid, "{r:?}");
                stale += 1;
                continue;
            }
            // The age only grows, except where fixes from before the start
            // that the simulator's tracker thread sent late (a stall) are
            // applied when they come: a younger fix, still before the start.
            let fix_before_start = t - age as f64 * 1e-6 <= s + 0.005;
            assert!(
                age != NO_FIX && (age >= previous_age || fix_before_start),
                "{o:?}: age {age} after {previous_age} at {t:.3} s"
            );
            previous_age = age;
            // The age counts from the last fix, just before the start.
            let behind = t - s - age as f64 * 1e-6;
            // (Earlier by a stall of the simulator's tracker thread.)
            assert!(
                (-0.1..0.03).contains(&behind),
                "{o:?}: at {t:.3} s the fix is {age} us old"
            );
            assert!(!r.telegram.flags.reacquired, "{r:?}");
            // The first fix after the end may come late when the
            // simulator's tracker thread stalls (loaded machine).
            assert!(t < e + 0.25, "{o:?}: still mode {} at {t:.3} s", code(r));
            match r.telegram.mode {
                Mode::DeadReckoning => {
                    assert!(age <= (cap * 1e6) as u32, "{o:?}: mode 2 at age {age} us");
                    dr_errors.push((age, truth_error(r)));
                }
                Mode::Invalid => {
                    assert!(
                        age + 1 >= (cap * 1e6) as u32,
                        "{o:?}: mode 0 at age {age} us"
                    );
                    invalid += 1;
                }
                Mode::Tracker => unreachable!(),
            }
            if t - s < cap - 0.05 {
                assert_eq!(r.telegram.mode, Mode::DeadReckoning, "{o:?} at {t:.3} s");
            } else if t - s > cap + 0.05 {
                assert_eq!(r.telegram.mode, Mode::Invalid, "{o:?} at {t:.3} s");
            }
        }
        let last = inside.last().unwrap();
        assert!(
            clock.t(last) > e - 0.05,
            "{o:?}: mode 1 again at {:.3} s",
            clock.t(last)
        );
        // About one telegram per AHRS sample (200 Hz) all through.
        let n_expected = ((e - s) * 200.0) as usize;
        assert!(
            inside.len() * 10 >= n_expected * 8,
            "{o:?}: {} telegrams, {n_expected} samples",
            inside.len()
        );
        if e - s > cap + 0.1 {
            assert!(
                invalid as f64 > (e - s - cap - 0.1) * 150.0,
                "{o:?}: {invalid} mode 0"
            );
        } else {
            assert_eq!(invalid, 0, "{o:?}");
        }
        let back = &telegrams[first_out + inside.len()];
        assert!(back.telegram.flags.reacquired, "{o:?}: {back:?}");
        let reacquired_after = clock.t(back) - e;
        // Mode 1 just after the reacquisition (the 0.2 s the in-view check
        // leaves out): the fix carried, the velocity still settling.
        let settle: Vec<f64> = telegrams[first_out + inside.len()..]
            .iter()
            .take_while(|r| clock.t(r) < e + 0.2)
            .filter(|r| r.telegram.mode == Mode::Tracker && !r.telegram.flags.ahrs_stale)
            .map(truth_error)
            .collect();
        let settle_max = settle.iter().copied().fold(0.0, f64::max);
        let (last_age, last_error) = *dr_errors.last().unwrap();
        let max_error = dr_errors.iter().map(|x| x.1).fold(0.0, f64::max);
        let at_1s = dr_errors
            .iter()
            .filter(|x| x.0 <= 1_000_000)
            .map(|x| x.1)
            .fold(0.0, f64::max);
        println!(
            "  {} dead-reckoning telegrams, {invalid} invalid, {stale} AHRS-stale; DR error max {:.2} mm \
             (up to 1 s: {:.2} mm, at {:.3} s: {:.2} mm); mode 1 with bit0 {:.1} ms after the end, \
             its error in the first 0.2 s up to {:.3} mm",
            dr_errors.len(),
            max_error * 1e3,
            at_1s * 1e3,
            last_age as f64 * 1e-6,
            last_error * 1e3,
            reacquired_after * 1e3,
            settle_max * 1e3
        );
        assert!(
            settle_max < 2e-3,
            "{o:?}: {settle_max} m after the reacquisition"
        );
        assert!(
            (-0.005..0.2).contains(&reacquired_after),
            "{o:?}: reacquired {reacquired_after} s after the end"
        );
        assert!(
            max_error < 0.02,
            "{o:?}: dead reckoning error {max_error} m"
        );
    }
    // Of the two beam breaks, at least one reported on time and judged.
    assert!(lost_judged >= 1, "no lost report was written on time");
    // One per occlusion, and one after each run of late fixes.
    let n = check_reacquired(&telegrams);
    assert!(n >= scenario.occlusions.len(), "{n}");
    stop(daemon);
}

// ---------------------------------------------------------------------------
// 2. The tracker's port refuses connections when the daemon starts.

#[test]
fn tracker_absent_at_start_then_mode_1_once_it_listens() {
    let _one_at_a_time = support::daemon::exclusive();
    let mut scenario = Scenario::by_name("visible", 22).unwrap();
    scenario.duration_s = 6.5;
    let down_s = 2.0;
    let bench = Bench::start(
        "sources-tracker-absent",
        scenario,
        vec![ScheduledFault {
            at_s: 0.0,
            fault: DeviceFault::TrackerDown { duration_s: down_s },
        }],
    );
    // The port is closed before the daemon's first attempt.
    let deadline = Instant::now() + Duration::from_secs(2);
    while bench.devices.stats().faults_applied == 0 {
        assert!(
            Instant::now() < deadline,
            "the TrackerDown fault was not applied"
        );
        std::thread::sleep(Duration::from_millis(2));
    }
    let daemon = bench.daemon("rate_hz = 1000.0");
    let running_at = bench.now_s();
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, bench.until(down_s + 3.2));
    assert_sane(&telegrams, MAX_AGE);
    let clock = bench.clock();
    println!("tracker absent: {}", segments(&clock, &telegrams));
    let first_fix = telegrams
        .iter()
        .position(|r| r.telegram.mode != Mode::Invalid)
        .unwrap_or_else(|| panic!("no valid telegram:\n{}", daemon.log().join("\n")));
    let before = &telegrams[..first_fix];
    // Mode 0 until then, with no fix ever.
    assert!(before.len() > 100, "{} mode-0 telegrams", before.len());
    for r in before {
        assert_eq!(r.telegram.mode, Mode::Invalid, "{r:?}");
        assert_eq!(r.telegram.since_fix_us, NO_FIX, "{r:?}");
    }
    let first = &telegrams[first_fix];
    assert_eq!(first.telegram.mode, Mode::Tracker, "{first:?}");
    assert!(first.telegram.flags.reacquired, "{first:?}");
    let recovered_s = clock.t(first) - down_s;
    let mode0_rate = reception_rate_hz(&before.iter().collect::<Vec<_>>());
    println!(
        "daemon running {:.0} ms after the devices; {} mode-0 telegrams ({mode0_rate:.0}/s) \
         before the first fix; mode 1 {:.0} ms after the tracker listens again",
        running_at * 1e3,
        before.len(),
        recovered_s * 1e3
    );
    // Backoff capped at 2 s, plus the connection and the first fix.
    assert!(
        recovered_s > 0.0 && recovered_s < 2.5,
        "mode 1 {recovered_s} s after the tracker came back:\n{}",
        daemon.log().join("\n")
    );
    // And mode 1 from then on (bar tracker stalls, which give mode 2
    // with a late fix).
    for r in &telegrams[first_fix..] {
        if !r.telegram.flags.ahrs_stale && r.telegram.mode != Mode::Tracker {
            assert_eq!(r.telegram.mode, Mode::DeadReckoning, "{r:?}");
            assert!(r.telegram.since_fix_us > 50_000, "{r:?}");
        }
    }
    check_reacquired(&telegrams);
    let refused = log_lines(&daemon, "cannot connect to tracker");
    println!(
        "{} \"cannot connect to tracker\" lines: {refused:?}",
        refused.len()
    );
    assert!(
        (1..=2).contains(&refused.len()),
        "not rate-limited:\n{}",
        daemon.log().join("\n")
    );
    assert!(refused[0].contains("Connection refused"), "{refused:?}");
    let connected = connected_lines(&daemon);
    assert_eq!(connected.len(), 1, "{connected:?}");
    stop(daemon);
}

// ---------------------------------------------------------------------------
// 3. The tracker resets the connection.

#[test]
fn connection_reset_gives_dead_reckoning_at_once_and_mode_1_within_a_second() {
    let _one_at_a_time = support::daemon::exclusive();
    let mut scenario = Scenario::by_name("visible", 23).unwrap();
    scenario.duration_s = 5.5;
    // A timeout far longer than the reconnection: dead reckoning can only
    // come from the `lost` report the daemon sends itself on the loss.
    scenario.tracker_timeout_ms = 400.0;
    let reset_s = 3.0;
    let bench = Bench::start(
        "sources-tracker-reset",
        scenario,
        vec![ScheduledFault {
            at_s: reset_s,
            fault: DeviceFault::TrackerReset,
        }],
    );
    let daemon = bench.daemon("rate_hz = 1000.0");
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, bench.until(reset_s + 1.6));
    assert_sane(&telegrams, MAX_AGE);
    let clock = bench.clock();
    println!("tracker reset: {}", segments(&clock, &telegrams));
    let start = telegrams
        .iter()
        .position(|r| r.telegram.mode == Mode::Tracker)
        .unwrap();
    let lost = start
        + telegrams[start..]
            .iter()
            .position(|r| r.telegram.mode != Mode::Tracker)
            .unwrap_or_else(|| panic!("mode 1 throughout:\n{}", daemon.log().join("\n")));
    // (The first estimate of the AHRS, not a stall's mode-0 telegram.)
    let first_dr = telegrams[lost..]
        .iter()
        .find(|r| !r.telegram.flags.ahrs_stale)
        .unwrap();
    assert_eq!(first_dr.telegram.mode, Mode::DeadReckoning, "{first_dr:?}");
    let dr_after_ms = (clock.t(first_dr) - reset_s) * 1e3;
    let age_ms = first_dr.telegram.since_fix_us as f64 * 1e-3;
    let back = lost
        + telegrams[lost..]
            .iter()
            .position(|r| r.telegram.mode == Mode::Tracker)
            .unwrap_or_else(|| panic!("no mode 1 after the reset:\n{}", daemon.log().join("\n")));
    let gap = &telegrams[lost..back];
    // Dead reckoning (or mode 0 while the simulator's AHRS thread stalled).
    assert!(gap.iter().all(|r| r.telegram.mode == Mode::DeadReckoning
        || (r.telegram.flags.ahrs_stale && r.telegram.mode == Mode::Invalid)));
    let recovered_ms = (clock.t(&telegrams[back]) - reset_s) * 1e3;
    println!(
        "first mode-2 telegram {dr_after_ms:.1} ms after the reset ({age_ms:.1} ms after the last fix), \
         {} mode-2 telegrams, mode 1 again {recovered_ms:.0} ms after the reset",
        gap.len()
    );
    // At the reset (within the simulator's 10 ms and a stall), long before
    // the 400 ms timeout.
    assert!((-5.0..150.0).contains(&dr_after_ms), "{dr_after_ms} ms");
    assert!(age_ms < 150.0, "{age_ms} ms");
    assert!(recovered_ms < 1000.0, "{recovered_ms} ms");
    assert!(telegrams[back].telegram.flags.reacquired);
    assert!(
        telegrams[back..]
            .iter()
            .all(|r| r.telegram.mode == Mode::Tracker),
        "{}",
        segments(&clock, &telegrams[back..])
    );
    check_reacquired(&telegrams);
    let lines = log_lines(&daemon, "connection lost");
    println!("{lines:?}");
    assert_eq!(lines.len(), 1, "{}", daemon.log().join("\n"));
    assert_eq!(connected_lines(&daemon).len(), 2);
    assert_eq!(bench.devices.stats().tracker_connections_accepted, 2);
    stop(daemon);
}

// ---------------------------------------------------------------------------
// 4. The tracker stays connected but says nothing for 3 s.

#[test]
fn silent_tracker_dead_reckoning_after_the_timeout_and_a_reconnect_after_2_s() {
    let _one_at_a_time = support::daemon::exclusive();
    let mut scenario = Scenario::by_name("visible", 24).unwrap();
    scenario.duration_s = 8.0;
    let (silent_s, silent_for) = (3.0, 3.0);
    let timeout_us = (scenario.tracker_timeout_ms * 1e3) as u32;
    let bench = Bench::start(
        "sources-tracker-silent",
        scenario,
        vec![ScheduledFault {
            at_s: silent_s,
            fault: DeviceFault::TrackerSilent {
                duration_s: silent_for,
            },
        }],
    );
    let daemon = bench.daemon("rate_hz = 1000.0");
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, bench.until(silent_s + silent_for + 1.0));
    assert_sane(&telegrams, MAX_AGE);
    let clock = bench.clock();
    println!("tracker silent: {}", segments(&clock, &telegrams));
    // The run of dead reckoning that holds the silence.
    let mid = telegrams
        .iter()
        .position(|r| clock.t(r) >= silent_s + 0.2 && !r.telegram.flags.ahrs_stale)
        .unwrap();
    let mut first = mid;
    while first > 0 && telegrams[first - 1].telegram.mode != Mode::Tracker {
        first -= 1;
    }
    let back = mid
        + telegrams[mid..]
            .iter()
            .position(|r| r.telegram.mode == Mode::Tracker)
            .unwrap_or_else(|| panic!("no mode 1 after the silence:\n{}", daemon.log().join("\n")));
    let gap = &telegrams[first..back];
    for r in gap {
        // No fix for up to 3 s: within max_dead_reckoning_s (10 s); mode 0
        // only while the simulator's AHRS thread stalled.
        if r.telegram.flags.ahrs_stale {
            assert_eq!(r.telegram.mode, Mode::Invalid, "{r:?}");
        } else {
            assert_eq!(r.telegram.mode, Mode::DeadReckoning, "{r:?}");
        }
    }
    let f = gap.iter().find(|r| !r.telegram.flags.ahrs_stale).unwrap();
    let age_ms = f.telegram.since_fix_us as f64 * 1e-3;
    let previous_age_ms = telegrams[first - 1].telegram.since_fix_us as f64 * 1e-3;
    let recovered_ms = (clock.t(&telegrams[back]) - silent_s - silent_for) * 1e3;
    println!(
        "first mode-2 telegram {:.1} ms after the silence began, {age_ms:.1} ms after the last fix \
         (the one before: mode 1, {previous_age_ms:.1} ms); {} mode-2 telegrams up to {:.3} s; \
         mode 1 again {recovered_ms:.1} ms after the silence ended",
        (clock.t(f) - silent_s) * 1e3,
        gap.len(),
        clock.t(&telegrams[back - 1])
    );
    assert!(f.telegram.since_fix_us > timeout_us, "{f:?}");
    // (Unless the simulator's AHRS thread stalled across the timeout: then
    // the first estimate sent is later, see test 1.)
    if !gap[0].telegram.flags.ahrs_stale {
        assert!(f.telegram.since_fix_us < timeout_us + 30_000, "{f:?}");
    }
    assert!(clock.t(&telegrams[back - 1]) > silent_s + silent_for - 0.05);
    assert!((-5.0..300.0).contains(&recovered_ms), "{recovered_ms} ms");
    assert!(telegrams[back].telegram.flags.reacquired);
    check_reacquired(&telegrams);
    let silent = log_lines(&daemon, "silent for 2 s");
    println!("{silent:?}");
    assert_eq!(silent.len(), 1, "{}", daemon.log().join("\n"));
    // The reconnection after the 2 s, while the tracker was still silent.
    assert_eq!(connected_lines(&daemon).len(), 2);
    assert_eq!(bench.devices.stats().tracker_connections_accepted, 2);
    stop(daemon);
}

// ---------------------------------------------------------------------------
// 5. Garbage between AHRS lines.

#[test]
fn ahrs_garbage_bursts_cost_no_telegram_and_log_once_a_second() {
    let _one_at_a_time = support::daemon::exclusive();
    let mut scenario = Scenario::by_name("visible", 25).unwrap();
    scenario.duration_s = 6.5;
    // 13 bursts of 200 to 560 bytes, every 0.25 s from 2 s to 5 s.
    let bursts: Vec<ScheduledFault> = (0..13)
        .map(|i| ScheduledFault {
            at_s: 2.0 + 0.25 * i as f64,
            fault: DeviceFault::AhrsGarbage {
                bytes: 200 + 30 * i,
            },
        })
        .collect();
    let (first_s, last_s) = (bursts[0].at_s, bursts[bursts.len() - 1].at_s);
    let n_bursts = bursts.len();
    let bench = Bench::start("sources-ahrs-garbage", scenario, bursts);
    let daemon = bench.daemon("rate_hz = 1000.0");
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, bench.until(last_s + 0.8));
    assert_sane(&telegrams, MAX_AGE);
    let clock = bench.clock();
    println!("AHRS garbage: {}", segments(&clock, &telegrams));
    let stats = bench.devices.stats();
    assert_eq!(stats.faults_applied as usize, n_bursts, "{stats:?}");
    let start = telegrams
        .iter()
        .position(|r| r.telegram.mode == Mode::Tracker)
        .unwrap();
    let mut stalled = 0;
    for r in &telegrams[start..] {
        if r.telegram.flags.ahrs_stale {
            // The simulator stalled (both its threads, at times, for a
            // few hundred ms on this machine): the timer's mode 1 or 0,
            // never mode 2.
            assert_ne!(r.telegram.mode, Mode::DeadReckoning, "{r:?}");
            stalled += 1;
        } else if r.telegram.mode != Mode::Tracker {
            // Only a late fix (the simulator's tracker thread stalled).
            assert!(
                r.telegram.mode == Mode::DeadReckoning && r.telegram.since_fix_us > 50_000,
                "{r:?}"
            );
            stalled += 1;
        }
    }
    // Every AHRS line written around the bursts has its telegram (one
    // per sample at this rate_hz).
    let index = SampleIndex::new(bench.devices.played());
    let fused: std::collections::HashSet<usize> = telegrams
        .iter()
        .filter(|r| !r.telegram.flags.ahrs_stale)
        .filter_map(|r| index.at(r.telegram.time_unix_ns))
        .map(|p| p.index)
        .collect();
    // (A line the simulator wrote late, after a stall, may follow a timer
    // telegram of a later time, and is then rightly not sent: only lines
    // written within 20 ms of their schedule count.)
    let written: Vec<PlayedSample> = bench
        .devices
        .played()
        .into_iter()
        .filter(|p| p.device_t_s > first_s - 0.1 && p.device_t_s < last_s + 0.1)
        .filter(|p| index.write_delay_ns(p) < 20_000_000)
        .collect();
    // (Nor those just before a timer telegram: a stall of the daemon
    // itself can let its timer run before it reads the backlog.)
    let stale_at: Vec<f64> = telegrams
        .iter()
        .filter(|r| r.telegram.flags.ahrs_stale)
        .map(|r| clock.t(r))
        .collect();
    let missing = written
        .iter()
        .filter(|p| !fused.contains(&p.index))
        .filter(|p| {
            !stale_at
                .iter()
                .any(|t| (t - 0.3..t + 0.01).contains(&p.device_t_s))
        })
        .count();
    let bad = log_lines(&daemon, "bad lines skipped");
    println!(
        "{n_bursts} bursts, {} garbage bytes; {} AHRS lines written in the bursts' span, \
         {missing} without a telegram; {stalled} telegrams other than mode 1 in stalls; \
         {} \"bad lines skipped\" lines:",
        stats.ahrs_garbage_bytes,
        written.len(),
        bad.len()
    );
    for l in &bad {
        println!("  {l}");
    }
    assert!(missing <= n_bursts, "{missing} samples lost");
    // At most one line a second over the 3 s of bursts.
    let span_s = last_s - first_s;
    assert!(
        !bad.is_empty() && bad.len() <= span_s.floor() as usize + 1,
        "{}",
        daemon.log().join("\n")
    );
    assert!(
        bad.iter().skip(1).all(|l| l.contains("suppressed")),
        "{bad:?}"
    );
    stop(daemon);
}

// ---------------------------------------------------------------------------
// 6. The AHRS device disappears for 2 s and comes back at the same path.

/// One run with the AHRS pty closed at 4 s for 2 s (the link kept):
/// the devices, the daemon (still running), the stream, and the run of
/// stale telegrams (indices) that the gap gave.
struct AhrsGap {
    bench: Bench,
    daemon: Daemon,
    telegrams: Vec<Received>,
    clock: DeviceClock,
    gap: std::ops::Range<usize>,
}

const AHRS_CLOSE_S: f64 = 4.0;
const AHRS_CLOSED_FOR_S: f64 = 2.0;
const AHRS_GAP_RATE_HZ: f64 = 100.0;

fn ahrs_gap_run(name: &str, seed: u64) -> AhrsGap {
    let mut scenario = Scenario::by_name("visible", seed).unwrap();
    scenario.duration_s = 9.0;
    let bench = Bench::start(
        name,
        scenario,
        vec![ScheduledFault {
            at_s: AHRS_CLOSE_S,
            fault: DeviceFault::AhrsClose {
                duration_s: AHRS_CLOSED_FOR_S,
            },
        }],
    );
    let daemon = bench.daemon(&format!("rate_hz = {AHRS_GAP_RATE_HZ:?}"));
    let mut sub = daemon.subscribe();
    // The pty is back at 6 s, the daemon retries once a second: open by
    // 7 s; then 1.2 s of the AHRS again.
    let telegrams = collect(
        &mut sub,
        bench.until(AHRS_CLOSE_S + AHRS_CLOSED_FOR_S + 2.2),
    );
    assert_sane(&telegrams, MAX_AGE);
    let clock = bench.clock();
    println!("{name}: {}", segments(&clock, &telegrams));
    let stats = bench.devices.stats();
    assert_eq!(stats.ahrs_ptys_created, 2, "{stats:?}");
    // The run of AHRS-stale telegrams the close made: the longest near it
    // (a stall of the simulator's AHRS thread just before the close makes
    // a short one of its own).
    let mut runs = Vec::new();
    let mut i = 0;
    while i < telegrams.len() {
        let n = telegrams[i..]
            .iter()
            .take_while(|r| r.telegram.flags.ahrs_stale)
            .count();
        if n > 0 && clock.t(&telegrams[i]) > AHRS_CLOSE_S - 0.5 {
            runs.push(i..i + n);
        }
        i += n.max(1);
    }
    let gap = runs
        .into_iter()
        .max_by_key(|r| r.len())
        .unwrap_or_else(|| panic!("no stale telegram:\n{}", daemon.log().join("\n")));
    let (start, end) = (gap.start, gap.end);
    AhrsGap {
        bench,
        daemon,
        telegrams,
        clock,
        gap: start..end,
    }
}

/// The tracker report nearest to a device time.
fn nearest_fix(sim: &trackfuse::sim::scenario::Simulation, t: f64) -> f64 {
    let i = sim.tracker.partition_point(|f| f.t.as_secs_f64() < t);
    [i.saturating_sub(1), i.min(sim.tracker.len() - 1)]
        .into_iter()
        .map(|j| sim.tracker[j].t.as_secs_f64())
        .min_by(|a, b| (a - t).abs().total_cmp(&(b - t).abs()))
        .unwrap()
}

/// The telegrams `after` the AHRS came back are without the stale flag
/// (but for a stall of the simulator's AHRS thread) and, from 0.8 s on, in
/// mode 1 (or mode 2 where a fix was late).
fn assert_back_in_mode_1(after: &[Received], clock: &DeviceClock, daemon: &Daemon) {
    assert!(
        after.len() > 100,
        "{} telegrams after the gap:\n{}",
        after.len(),
        daemon.log().join("\n")
    );
    let back_at = clock.t(&after[0]);
    let late: Vec<&Received> = after
        .iter()
        .filter(|r| clock.t(r) > back_at + 0.8)
        .collect();
    assert!(late.len() > 50);
    // (At most a stall of the simulator's AHRS thread still stale.)
    let late_stale = late.iter().filter(|r| r.telegram.flags.ahrs_stale).count();
    assert!(late_stale * 10 <= late.len(), "{late_stale} stale");
    for r in late.iter().filter(|r| !r.telegram.flags.ahrs_stale) {
        assert!(
            r.telegram.mode == Mode::Tracker
                || (r.telegram.mode == Mode::DeadReckoning && r.telegram.since_fix_us > 50_000),
            "{r:?}"
        );
    }
    println!(
        "AHRS back: first telegram without the flag at {back_at:.3} s ({:.0} ms after the pty came back)",
        (back_at - AHRS_CLOSE_S - AHRS_CLOSED_FOR_S) * 1e3
    );
}

/// When the simulated AHRS pty was closed, and when the last line before
/// that was written, UNIX ns.
fn ahrs_closed_ns(devices: &SimulatedDevices) -> (i64, i64) {
    let closed_ns = devices
        .applied_faults()
        .iter()
        .find(|f| matches!(f.fault, DeviceFault::AhrsClose { .. }))
        .expect("the close was applied")
        .applied_unix_ns;
    let last_line_ns = devices
        .played()
        .iter()
        .map(|p| p.written_unix_ns)
        .filter(|&w| w <= closed_ns)
        .max()
        .expect("lines before the close");
    (closed_ns, last_line_ns)
}

/// The daemon's `log` says the AHRS device was open, gone, and open again.
fn assert_opened_gone_opened(log: &[String]) {
    let opened: Vec<usize> = (0..log.len())
        .filter(|&i| log[i].contains("AHRS device") && log[i].ends_with(" open"))
        .collect();
    let gone: Vec<usize> = (0..log.len())
        .filter(|&i| log[i].contains("AHRS device") && log[i].contains(" gone "))
        .collect();
    for &i in opened.iter().chain(&gone) {
        println!("  {}", log[i]);
    }
    assert_eq!(opened.len(), 2, "{}", log.join("\n"));
    assert_eq!(gone.len(), 1, "{}", log.join("\n"));
    assert!(opened[0] < gone[0] && gone[0] < opened[1]);
}

#[test]
fn ahrs_gone_keeps_the_stream_on_the_timer_with_raw_fixes() {
    let _one_at_a_time = support::daemon::exclusive();
    let AhrsGap {
        bench,
        daemon,
        telegrams,
        clock,
        gap,
    } = ahrs_gap_run("sources-ahrs-close", 26);
    let rate = AHRS_GAP_RATE_HZ;
    let sim = bench.devices.simulation();
    let scenario = bench.devices.scenario();
    let stale: Vec<&Received> = telegrams[gap.clone()].iter().collect();
    let (gap_start, gap_end) = (clock.t(stale[0]), clock.t(stale[stale.len() - 1]));
    let mut errors = Vec::new();
    let mut invalid = 0;
    let mut mapping = Vec::new();
    for r in &stale {
        match r.telegram.mode {
            Mode::Tracker => {
                // The raw fix: its time snapped to the tracker's report
                // (the two devices' clock maps agree to a fraction of a
                // millisecond), its position against the truth there.
                let t = clock.t(r);
                let t_fix = nearest_fix(sim, t);
                mapping.push((t_fix - t).abs());
                let truth = scenario.truth_at(t_fix).reflector_n;
                errors.push((position(r) - truth).norm());
                assert_eq!(r.telegram.since_fix_us, 0, "{r:?}");
            }
            Mode::Invalid => invalid += 1,
            Mode::DeadReckoning => panic!("mode 2 from a stale AHRS: {r:?}"),
        }
    }
    let inner: Vec<&Received> = stale
        .iter()
        .copied()
        .filter(|r| clock.t(r) > gap_start + 0.1 && clock.t(r) < gap_end - 0.1)
        .collect();
    let gap_rate = rate_hz(&clock, &inner);
    let gap_rx_rate = reception_rate_hz(&inner);
    let max_error = errors.iter().copied().fold(0.0, f64::max);
    println!(
        "stale from {gap_start:.3} s to {gap_end:.3} s: {} telegrams ({} mode 1, {invalid} mode 0), \
         {gap_rate:.1}/s by their times, {gap_rx_rate:.1}/s received (rate_hz {rate}); \
         raw fix vs truth median {:.1} um, max {:.1} um (time mapping within {:.2} ms)",
        stale.len(),
        errors.len(),
        support::median(errors.clone()) * 1e6,
        max_error * 1e6,
        mapping.iter().copied().fold(0.0, f64::max) * 1e3
    );
    // At once (the `gone` event), not only after the 100 ms of silence:
    // within 50 ms of the pty's real closing (the simulator's thread may
    // wake late for it on a loaded machine), or of the silence rule if the
    // last line before it was written more than 100 ms earlier.
    let (closed_ns, last_line_ns) = ahrs_closed_ns(&bench.devices);
    let takeover_ns = stale[0].received_unix_ns as i64;
    let due_ns = closed_ns.min(last_line_ns + 100_000_000) + 50_000_000;
    println!(
        "pty closed {:.1} ms after it was due ({:.1} ms after the last line), \
         the timer's first telegram received {:.1} ms after the close",
        (closed_ns - clock.unix_ns(AHRS_CLOSE_S)) as f64 * 1e-6,
        (closed_ns - last_line_ns) as f64 * 1e-6,
        (takeover_ns - closed_ns) as f64 * 1e-6
    );
    assert!(
        takeover_ns < due_ns,
        "the timer took over at {gap_start} s, {:.1} ms after the close",
        (takeover_ns - closed_ns) as f64 * 1e-6
    );
    assert!(
        gap_end > AHRS_CLOSE_S + AHRS_CLOSED_FOR_S - 0.05,
        "{gap_end}"
    );
    assert!(max_error < 1e-3, "{max_error} m");
    assert!(mapping.iter().all(|d| *d < 2e-3), "{mapping:?}");
    // Fixes arrive all the time: mode 1. Mode 0 only where the newest fix
    // was older than the 50 ms timeout (the simulator's tracker thread
    // stalled): the mode-1 telegram before it carries an older fix.
    for w in stale.windows(2) {
        if w[1].telegram.mode == Mode::Invalid && w[0].telegram.mode == Mode::Tracker {
            // Measured at reception: the mode-0 telegram carries its tick's
            // scheduled time, the freshness is judged when the tick runs.
            let old_ms =
                (w[1].received_unix_ns as i64 - w[0].telegram.time_unix_ns as i64) as f64 * 1e-6;
            assert!(
                old_ms > 49.0,
                "mode 0 with a fix {old_ms} ms old: {:?}",
                w[1]
            );
        }
    }
    assert!(invalid * 10 <= stale.len(), "{invalid} of {}", stale.len());
    // About rate_hz; a free-running 100 Hz timer sampling 100 Hz fixes
    // misses one now and then (two ticks between two fixes): 94 to 100
    // per second measured.
    assert!(
        gap_rate > 0.8 * rate && gap_rate < 1.05 * rate,
        "{gap_rate} telegrams/s on the timer"
    );
    // Never mode 2 from a stale AHRS, anywhere in the run.
    assert!(
        telegrams
            .iter()
            .all(|r| !(r.telegram.flags.ahrs_stale && r.telegram.mode == Mode::DeadReckoning))
    );
    // The AHRS back: telegrams without the flag, in mode 1 by the end
    // (the accuracy just after the gap is the next test's subject).
    assert_back_in_mode_1(&telegrams[gap.end..], &clock, &daemon);
    assert_opened_gone_opened(&daemon.log());
    stop(daemon);
}

#[test]
fn ahrs_back_after_a_gap_fuses_without_a_jump() {
    let _one_at_a_time = support::daemon::exclusive();
    let AhrsGap {
        bench,
        daemon,
        telegrams,
        clock,
        gap,
    } = ahrs_gap_run("sources-ahrs-back", 28);
    let index = SampleIndex::new(bench.devices.played());
    let sim = bench.devices.simulation();
    let after = &telegrams[gap.end..];
    assert!(after.len() > 100, "{}", after.len());
    let back_at = clock.t(&after[0]);
    // The AHRS samples again while fixes arrive all the time: the first
    // estimates after the gap start from a fresh fix, and every pose sent
    // as valid is as good as its mode promises.
    let mut worst: Vec<(f64, u8, f64, f64, u32)> = Vec::new();
    let mut bad = 0;
    for r in after {
        let t = &r.telegram;
        if t.mode == Mode::Invalid || t.flags.ahrs_stale {
            continue;
        }
        let p = index.at(t.time_unix_ns).unwrap();
        let e = (position(r) - sim.truth[p.index].reflector_n).norm();
        let sigma = t.sigma_m.iter().map(|s| *s as f64).fold(0.0, f64::max);
        // Mode 1 within 2 mm; mode 2 within the dead-reckoning bound of
        // test 1 (20 mm), and not beyond 5 sigma.
        let limit = match t.mode {
            Mode::Tracker => 2e-3,
            _ => 20e-3,
        };
        if e > limit || e > 5.0 * sigma + 1e-3 {
            bad += 1;
        }
        worst.push((clock.t(r), t.mode.code(), e, sigma, t.since_fix_us));
    }
    worst.sort_by(|a, b| b.2.total_cmp(&a.2));
    if let Some((t, _, e, sigma, age)) = worst.iter().find(|w| w.1 == 1) {
        println!(
            "  worst mode 1: {t:.3} s, error {:.2} mm, sigma {:.3} mm, fix age {:.1} ms",
            e * 1e3,
            sigma * 1e3,
            *age as f64 * 1e-3
        );
    }
    println!(
        "after the gap (AHRS back at {back_at:.3} s): {} estimates, {bad} beyond their bound; worst:",
        worst.len()
    );
    for (t, mode, e, sigma, age) in worst.iter().take(5) {
        println!(
            "  {t:.3} s mode {mode}: error {:.2} mm, sigma {:.3} mm, fix age {:.1} ms",
            e * 1e3,
            sigma * 1e3,
            *age as f64 * 1e-3
        );
    }
    let ahead: Vec<String> = after
        .iter()
        .take_while(|r| clock.t(r) < back_at + 0.6)
        .map(|r| format!("{}", code(r)))
        .collect();
    println!("  modes in the first 0.6 s: {}", ahead.join(""));
    assert_eq!(
        bad,
        0,
        "after the AHRS gap the engine sends valid poses far from the truth \
         (worst {:.1} mm, sigma {:.3} mm, mode {})",
        worst[0].2 * 1e3,
        worst[0].3 * 1e3,
        worst[0].1
    );
    stop(daemon);
}

// ---------------------------------------------------------------------------
// 7. Nothing connected at all.

/// A daemon with nothing to read: a tracker port nobody listens on and an
/// AHRS path that does not exist; its stream for `duration`.
fn nothing_connected(name: &str, rate: f64, duration: Duration) -> (Daemon, Vec<Received>) {
    let dir = support::scratch(name);
    let mut scenario = Scenario::by_name("visible", 27).unwrap();
    scenario.duration_s = 1.0;
    let tracker = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let ahrs = dir.join("no-such-ahrs");
    let listen: std::net::SocketAddr = format!("127.0.0.1:{}", free_udp_port()).parse().unwrap();
    let config = format!(
        "{}connect = \"{tracker}\"\nprotocol = \"text\"\n\n[ahrs]\ndevice = \"{}\"\n\n\
         [output]\nlisten = \"{listen}\"\nallow = [\"127.0.0.0/8\"]\nrate_hz = {rate:?}\n",
        scenario.config_toml(),
        ahrs.display()
    );
    let daemon = {
        let _guard = spawn_lock();
        Daemon::start(&dir, &config, listen)
    };
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, duration);
    assert_sane(&telegrams, MAX_AGE);
    (daemon, telegrams)
}

/// Telegrams per second by their own times, and the spacings, ms.
fn timer_rate(telegrams: &[Received]) -> (f64, Vec<f64>) {
    let span_s = (telegrams[telegrams.len() - 1].telegram.time_unix_ns
        - telegrams[0].telegram.time_unix_ns) as f64
        * 1e-9;
    let spacing = telegrams
        .windows(2)
        .map(|w| (w[1].telegram.time_unix_ns - w[0].telegram.time_unix_ns) as f64 * 1e-6)
        .collect();
    ((telegrams.len() - 1) as f64 / span_s, spacing)
}

#[test]
fn nothing_connected_runs_and_sends_mode_0_on_the_timer() {
    let _one_at_a_time = support::daemon::exclusive();
    let rate = 100.0;
    let (daemon, telegrams) =
        nothing_connected("sources-nothing", rate, Duration::from_millis(3200));
    for r in &telegrams {
        assert_eq!(r.telegram.mode, Mode::Invalid, "{r:?}");
        assert_eq!(r.telegram.since_fix_us, NO_FIX, "{r:?}");
        assert!(r.telegram.flags.ahrs_stale, "{r:?}");
    }
    let all: Vec<&Received> = telegrams.iter().collect();
    let received = reception_rate_hz(&all);
    let (by_time, spacing) = timer_rate(&telegrams);
    let cannot_open = log_lines(&daemon, "cannot open AHRS device");
    let cannot_connect = log_lines(&daemon, "cannot connect to tracker");
    println!(
        "nothing connected: {} telegrams, all mode 0, {by_time:.1}/s by their times, \
         {received:.1}/s received (rate_hz {rate}); spacing median {:.2} ms, max {:.2} ms; \
         {} \"cannot open AHRS device\", {} \"cannot connect to tracker\" lines",
        telegrams.len(),
        support::median(spacing.clone()),
        spacing.iter().copied().fold(0.0, f64::max),
        cannot_open.len(),
        cannot_connect.len()
    );
    for l in cannot_open.iter().chain(&cannot_connect) {
        println!("  {l}");
    }
    // The stream goes on (how close to rate_hz is the next test's
    // subject).
    assert!(
        by_time > 0.7 * rate && by_time < 1.05 * rate,
        "{by_time} telegrams/s"
    );
    // Retried every second (3 attempts by now), logged once a minute.
    assert_eq!(cannot_open.len(), 1, "{}", daemon.log().join("\n"));
    assert!(cannot_open[0].contains("No such file"), "{cannot_open:?}");
    assert_eq!(cannot_connect.len(), 1, "{}", daemon.log().join("\n"));
    stop(daemon);
}

/// docs/udp-output.md, "The live stream": "While the AHRS is silent the daemon keeps sending at
/// `rate_hz` on a timer."
#[test]
fn timer_keeps_rate_hz_while_the_ahrs_is_silent() {
    let _one_at_a_time = support::daemon::exclusive();
    let rate = 100.0;
    let (daemon, telegrams) =
        nothing_connected("sources-timer-rate", rate, Duration::from_millis(3000));
    let (by_time, spacing) = timer_rate(&telegrams);
    let period_ms = 1e3 / rate;
    let one = spacing.iter().filter(|s| **s < 1.5 * period_ms).count();
    let two = spacing
        .iter()
        .filter(|s| (1.5 * period_ms..2.5 * period_ms).contains(*s))
        .count();
    let more = spacing.len() - one - two;
    println!(
        "timer: {by_time:.1} telegrams/s at rate_hz {rate}; spacings: {one} of one period \
         (min {:.3} ms), {two} of two (a tick skipped), {more} longer (stalls)",
        spacing.iter().copied().fold(f64::INFINITY, f64::min)
    );
    // A tick stamped with its wake-up time instead of its schedule used to
    // be skipped by the rate schedule one time in five (80 /s). Ticks lost
    // to a stalled process on a loaded machine (spacings of several
    // periods) are not the daemon's doing; skipped single ticks are.
    assert!(
        two * 20 <= spacing.len(),
        "{by_time} telegrams/s on the timer at rate_hz {rate}: {two} ticks skipped"
    );
    assert!(
        by_time > 0.8 * rate,
        "{by_time} telegrams/s at rate_hz {rate}"
    );
    stop(daemon);
}

// ---------------------------------------------------------------------------
// The engine alone across the AHRS gap of test 6 (no daemon, no timing):
// the same failure, deterministic, in `trackfuse_core::engine`.

#[test]
fn engine_alone_across_a_2_s_ahrs_gap_keeps_valid_poses_honest() {
    let _one_at_a_time = support::daemon::exclusive();
    let mut scenario = Scenario::by_name("visible", 28).unwrap();
    scenario.duration_s = 8.0;
    let mut sim = scenario.run();
    // No AHRS sample from 4 s to 6 s; the tracker goes on.
    let keep: Vec<bool> = sim
        .truth
        .iter()
        .map(|t| !(t.t_s > 4.0 && t.t_s < 6.0))
        .collect();
    let mut k = keep.iter();
    sim.ahrs.retain(|_| *k.next().unwrap());
    let mut k = keep.iter();
    sim.truth.retain(|_| *k.next().unwrap());
    let (states, _, engine) = support::run_engine(support::engine_config(&scenario), &sim);
    let mut worst = (0.0, 0.0, 0u8, 0.0);
    for (s, t) in states.iter().zip(&sim.truth) {
        if t.t_s < 6.0 || s.mode == Mode::Invalid {
            continue;
        }
        let e = (s.position - t.reflector_n).norm();
        let limit = if s.mode == Mode::Tracker { 2e-3 } else { 20e-3 };
        if e / limit > worst.0 {
            worst = (e / limit, t.t_s, s.mode.code(), e);
        }
    }
    println!(
        "engine across a 2 s AHRS gap: worst {:.1} mm (mode {}) at {:.3} s; {:?}",
        worst.3 * 1e3,
        worst.2,
        worst.1,
        engine.stats()
    );
    assert!(
        worst.0 <= 1.0,
        "mode-{} pose {:.1} mm from the truth at {:.3} s",
        worst.2,
        worst.3 * 1e3,
        worst.1
    );
}
