//! The soak test (docs/operations.md, "Soak test"): the real daemon for a
//! long run (30 minutes unless `TRACKFUSE_SOAK_S` says otherwise) on
//! looping simulated devices with a fault schedule that repeats every
//! minute, 32 subscribers at the AHRS rate. Its memory and file
//! descriptors must stay flat, its stream must have no gap beyond two
//! AHRS periods, every telegram must be sane and the modes must follow
//! the faults.
//!
//! Everything is checked as it streams (running statistics per
//! subscriber): 30 minutes x 32 subscribers x 200 Hz is 11.5 million
//! telegrams, too many to keep.
//!
//! ```text
//! cargo test --release --test daemon_soak -- --ignored --nocapture
//! TRACKFUSE_SOAK_S=120 cargo test --release --test daemon_soak -- --ignored --nocapture
//! ```

mod support;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use support::daemon::{Daemon, config_for, exclusive, loopback_listen};
use trackfuse::client::{Received, Subscriber};
use trackfuse::sim::devices::{DeviceFault, DeviceOptions, ScheduledFault, SimulatedDevices};
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::fused::Mode;
use trackfuse_protocol::telegram::NO_FIX;

const SUBSCRIBERS: usize = 32;
const AHRS_RATE_HZ: f64 = 200.0;
/// The telegram rate: every AHRS sample to every subscriber.
const RATE_HZ: f64 = AHRS_RATE_HZ;
const DEFAULT_SOAK_S: f64 = 1800.0;
/// Shorter runs see no full fault cycle.
const MIN_SOAK_S: f64 = 60.0;
/// The fault schedule repeats with this period (about the demo
/// scenario's loop period, so the faults keep their place in its
/// occlusions).
const FAULT_CYCLE_S: f64 = 60.0;
/// Warm-up: the first 2 minutes, or 10 % of a shorter run.
const WARM_UP_MAX: Duration = Duration::from_secs(120);
const WARM_UP_FRACTION: f64 = 0.1;
/// How far resident memory and open descriptors may rise after warm-up.
const RSS_BOUND_KIB: u64 = 1024;
const FD_BOUND: u64 = 2;
/// Reception-time gaps: a generous bound, as scheduler stalls of a shared
/// 2-core VM reach tens of milliseconds (the figures are printed).
const RX_GAP_BOUND: Duration = Duration::from_millis(250);
/// Gaps by telegram time while the AHRS is silent (the timer stream):
/// also bounded generously; see `Gaps::timer`.
const TIMER_GAP_BOUND_NS: i64 = 250_000_000;
/// A mode-1 or mode-2 telegram older than this at reception is stale (as
/// in the other daemon tests).
const MAX_AGE: Duration = Duration::from_millis(500);
const REPORT_EVERY: Duration = Duration::from_secs(60);
const SAMPLE_EVERY: Duration = Duration::from_secs(1);

/// What a fault should make the stream show.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Expect {
    /// The tracker is lost with the AHRS running: mode 2.
    DeadReckoning,
    /// The AHRS is gone with the beam visible: the timer stream (flag
    /// bit1), mode 1.
    StaleTracker,
    /// The AHRS is gone while the beam is lost: the timer stream, mode 0.
    StaleInvalid,
    /// Garbage: nothing visible in the stream.
    Nothing,
}

/// One cycle of faults, at seconds into the cycle. The demo scenario's
/// beam is lost from 15 to 17 s and from 45 to 53 s and silent from 30 to
/// 35 s; the faults are placed around those, the second AHRS close inside
/// the last one.
fn fault_cycle() -> Vec<(f64, DeviceFault, Expect)> {
    let mut cycle = vec![
        (3.0, DeviceFault::TrackerReset, Expect::DeadReckoning),
        (
            7.0,
            DeviceFault::TrackerSilent { duration_s: 1.0 },
            Expect::DeadReckoning,
        ),
        (
            20.0,
            DeviceFault::AhrsClose { duration_s: 1.0 },
            Expect::StaleTracker,
        ),
        (
            38.0,
            DeviceFault::TrackerDown { duration_s: 2.0 },
            Expect::DeadReckoning,
        ),
        (
            47.0,
            DeviceFault::AhrsClose { duration_s: 1.0 },
            Expect::StaleInvalid,
        ),
        (57.0, DeviceFault::TrackerReset, Expect::DeadReckoning),
    ];
    // Garbage bursts: five every 250 ms, then three larger ones.
    for k in 0..5 {
        cycle.push((
            10.0 + 0.25 * k as f64,
            DeviceFault::AhrsGarbage { bytes: 200 },
            Expect::Nothing,
        ));
    }
    for k in 0..3 {
        cycle.push((
            42.0 + 0.3 * k as f64,
            DeviceFault::AhrsGarbage { bytes: 600 },
            Expect::Nothing,
        ));
    }
    cycle
}

/// The whole run's schedule, up front (the devices take it at start):
/// the cycle repeated to past the end of the run.
fn fault_schedule(duration_s: f64) -> Vec<(ScheduledFault, Expect)> {
    let cycles = (duration_s / FAULT_CYCLE_S).ceil() as usize + 1;
    let cycle = fault_cycle();
    (0..cycles)
        .flat_map(|k| {
            cycle.iter().map(move |(at, fault, expect)| {
                (
                    ScheduledFault {
                        at_s: k as f64 * FAULT_CYCLE_S + at,
                        fault: fault.clone(),
                    },
                    *expect,
                )
            })
        })
        .collect()
}

fn soak_duration() -> Duration {
    let s = match std::env::var("TRACKFUSE_SOAK_S") {
        Err(std::env::VarError::NotPresent) => DEFAULT_SOAK_S,
        Ok(v) => v
            .trim()
            .parse::<f64>()
            .unwrap_or_else(|_| panic!("TRACKFUSE_SOAK_S={v:?}: expected a number of seconds")),
        Err(e) => panic!("TRACKFUSE_SOAK_S: {e}"),
    };
    assert!(
        s.is_finite() && s >= MIN_SOAK_S,
        "TRACKFUSE_SOAK_S={s}: at least {MIN_SOAK_S} s (one fault cycle)"
    );
    Duration::from_secs_f64(s)
}

/// The largest gap of one kind and how many gaps exceed the bounds.
#[derive(Debug, Clone, Copy, Default)]
struct Gaps {
    max_ns: i64,
    /// When the largest gap ended, s since the subscriber's first telegram.
    max_at_s: f64,
    /// The telegrams around the largest gap: (mode, AHRS stale) before and
    /// after.
    max_between: Option<((u8, bool), (u8, bool))>,
    /// Gaps longer than two nominal AHRS periods.
    over_two_periods: u64,
    /// Gaps beyond this kind's asserted bound.
    over_bound: u64,
}

impl Gaps {
    fn note(
        &mut self,
        gap_ns: i64,
        at: (f64, &Received, &Received),
        two_periods_ns: i64,
        bound_ns: i64,
    ) {
        if gap_ns > self.max_ns {
            let end = |r: &Received| (r.telegram.mode.code(), r.telegram.flags.ahrs_stale);
            self.max_ns = gap_ns;
            self.max_at_s = at.0;
            self.max_between = Some((end(at.1), end(at.2)));
        }
        self.over_two_periods += u64::from(gap_ns > two_periods_ns);
        self.over_bound += u64::from(gap_ns > bound_ns);
    }

    fn merge(&mut self, o: &Gaps) {
        if o.max_ns > self.max_ns {
            self.max_ns = o.max_ns;
            self.max_at_s = o.max_at_s;
            self.max_between = o.max_between;
        }
        self.over_two_periods += o.over_two_periods;
        self.over_bound += o.over_bound;
    }

    fn describe(&self) -> String {
        let end =
            |(mode, stale): (u8, bool)| format!("mode {mode}{}", if stale { " stale" } else { "" });
        let between = self.max_between.map_or(String::new(), |(a, b)| {
            format!(", {} -> {}", end(a), end(b))
        });
        format!(
            "max {:.2} ms (at {:.1} s{between}), {} > 2 periods, {} over the bound",
            self.max_ns as f64 * 1e-6,
            self.max_at_s,
            self.over_two_periods,
            self.over_bound
        )
    }
}

/// What the checks need to know about the run.
#[derive(Debug, Clone, Copy)]
struct Limits {
    two_periods_ns: i64,
    /// One and a half periods: an AHRS-fed gap longer than this skipped
    /// a sample.
    skip_ns: i64,
    /// The bound of the AHRS-fed stream: two periods, plus the scenario's
    /// sample-time jitter at both ends, plus 50 us for the clock mapping.
    fresh_bound_ns: i64,
    tracker_timeout_us: u32,
    max_dead_reckoning_us: u64,
}

/// Running statistics of one subscriber's stream: nothing per telegram is
/// kept beyond the previous one.
#[derive(Debug, Clone, Default)]
struct Stream {
    telegrams: u64,
    modes: [u64; 3],
    /// Transitions into each mode (the first telegram counts).
    entries: [u64; 3],
    /// Telegrams with flag bit1 (AHRS stale) by mode.
    stale_modes: [u64; 3],
    /// Transitions from the AHRS-fed stream to the timer stream.
    stale_entries: u64,
    /// Sequence numbers skipped (telegrams lost on the way).
    sequence_missing: u64,
    /// The sequence went back or repeated (a new lease).
    sequence_restarts: u64,
    /// A telegram time not after the previous one.
    time_not_increasing: u64,
    /// By telegram time, between consecutive sequence numbers: both
    /// telegrams from AHRS samples, and either from the timer.
    fresh: Gaps,
    /// AHRS-fed gaps of more than 1.5 periods: a sample not sent (the
    /// rate schedule's slack is 2 % of the period, the sample times'
    /// jitter up to twice that).
    fresh_skips: u64,
    timer: Gaps,
    /// By reception time, between any two consecutive telegrams.
    reception: Gaps,
    /// Largest age at reception (reception minus telegram time), modes 1, 2.
    max_age_ns: [i64; 3],
    max_since_fix_us: [u32; 3],
    insane: u64,
    /// The first few insane telegrams, described.
    insane_examples: Vec<String>,
    first_unix_ns: u64,
    first: Option<Instant>,
    previous: Option<Received>,
    /// The subscriber's own counters at the last telegram.
    crc_errors: u64,
    other_malformed: u64,
    requests_sent: u64,
    send_errors: u64,
}

fn mode_index(m: Mode) -> usize {
    usize::from(m.code())
}

impl Stream {
    fn on_telegram(&mut self, r: &Received, limits: &Limits) {
        let t = &r.telegram;
        let m = mode_index(t.mode);
        self.telegrams += 1;
        self.modes[m] += 1;
        if t.flags.ahrs_stale {
            self.stale_modes[m] += 1;
        }
        self.check_sane(r, limits);
        let Some(p) = self.previous else {
            self.first_unix_ns = t.time_unix_ns;
            self.first = Some(r.received_at);
            self.entries[m] += 1;
            self.stale_entries += u64::from(t.flags.ahrs_stale);
            self.previous = Some(*r);
            return;
        };
        let pt = &p.telegram;
        if pt.mode != t.mode {
            self.entries[m] += 1;
        }
        if t.flags.ahrs_stale && !pt.flags.ahrs_stale {
            self.stale_entries += 1;
        }
        let at_s = (t.time_unix_ns as i64 - self.first_unix_ns as i64) as f64 * 1e-9;
        let rx_ns = r
            .received_at
            .saturating_duration_since(p.received_at)
            .as_nanos() as i64;
        self.reception.note(
            rx_ns,
            (at_s, &p, r),
            limits.two_periods_ns,
            RX_GAP_BOUND.as_nanos() as i64,
        );
        let dt_ns = t.time_unix_ns as i64 - pt.time_unix_ns as i64;
        if dt_ns <= 0 {
            self.time_not_increasing += 1;
        }
        match t.sequence.wrapping_sub(pt.sequence) {
            1 => {
                // Consecutive: a gap here is the daemon's, not the network's.
                if t.flags.ahrs_stale || pt.flags.ahrs_stale {
                    self.timer.note(
                        dt_ns,
                        (at_s, &p, r),
                        limits.two_periods_ns,
                        TIMER_GAP_BOUND_NS,
                    );
                } else {
                    self.fresh_skips += u64::from(dt_ns > limits.skip_ns);
                    self.fresh.note(
                        dt_ns,
                        (at_s, &p, r),
                        limits.two_periods_ns,
                        limits.fresh_bound_ns,
                    );
                }
            }
            d if d == 0 || d > u32::MAX / 2 => self.sequence_restarts += 1,
            d => self.sequence_missing += u64::from(d - 1),
        }
        self.previous = Some(*r);
    }

    /// `assert_sane` (tests/support/daemon.rs) on one telegram, counted
    /// instead of panicking (the stream goes on; the test fails at the
    /// end with the first examples), plus the fix age of the valid modes.
    fn check_sane(&mut self, r: &Received, limits: &Limits) {
        let t = &r.telegram;
        let m = mode_index(t.mode);
        let problem = match t.mode {
            Mode::Invalid => {
                let documented = t.position_m == [0.0; 3]
                    && t.velocity_mps == [0.0; 3]
                    && t.attitude == [1.0, 0.0, 0.0, 0.0]
                    && t.sigma_m.iter().all(|s| s.is_infinite());
                (!documented).then_some("mode 0 without the documented invalid values")
            }
            Mode::Tracker | Mode::DeadReckoning => {
                let age_ns = r.received_unix_ns as i64 - t.time_unix_ns as i64;
                self.max_age_ns[m] = self.max_age_ns[m].max(age_ns);
                if t.since_fix_us != NO_FIX {
                    self.max_since_fix_us[m] = self.max_since_fix_us[m].max(t.since_fix_us);
                }
                let q = t.attitude;
                let norm = q.iter().map(|x| x * x).sum::<f32>().sqrt();
                if !t.position_m.iter().all(|x| x.is_finite() && x.abs() < 1e4) {
                    Some("position not finite or beyond 10 km")
                } else if !t
                    .velocity_mps
                    .iter()
                    .all(|x| x.is_finite() && x.abs() < 100.0)
                {
                    Some("velocity not finite or beyond 100 m/s")
                } else if !t.sigma_m.iter().all(|x| x.is_finite() && *x >= 0.0) {
                    Some("sigma not finite")
                } else if (norm - 1.0).abs() >= 1e-4 {
                    Some("attitude not a unit quaternion")
                } else if age_ns >= MAX_AGE.as_nanos() as i64 {
                    Some("stale at reception")
                } else if t.since_fix_us == NO_FIX {
                    Some("valid without any fix")
                } else if t.mode == Mode::Tracker && t.since_fix_us > limits.tracker_timeout_us {
                    Some("mode 1 with a fix older than tracker.timeout_ms")
                } else if t.mode == Mode::DeadReckoning
                    && u64::from(t.since_fix_us) > limits.max_dead_reckoning_us
                {
                    Some("mode 2 beyond fusion.max_dead_reckoning_s")
                } else if t.mode == Mode::DeadReckoning && t.flags.ahrs_stale {
                    Some("mode 2 from a stale AHRS")
                } else {
                    None
                }
            }
        };
        if let Some(why) = problem {
            self.insane += 1;
            if self.insane_examples.len() < 5 {
                self.insane_examples.push(format!("{why}: {r:?}"));
            }
        }
    }

    /// Telegrams per second received, first to last.
    fn rate_hz(&self) -> f64 {
        match (self.first, self.previous) {
            (Some(a), Some(b)) if b.received_at > a => {
                (self.telegrams - 1) as f64 / (b.received_at - a).as_secs_f64()
            }
            _ => 0.0,
        }
    }

    fn take_counters(&mut self, sub: &Subscriber) {
        let c = sub.counters();
        self.crc_errors = c.crc_errors;
        self.other_malformed = c.other_malformed;
        self.requests_sent = c.requests_sent;
        self.send_errors = c.send_errors;
    }

    fn merge(&mut self, o: &Stream) {
        self.telegrams += o.telegrams;
        for i in 0..3 {
            self.modes[i] += o.modes[i];
            self.entries[i] += o.entries[i];
            self.stale_modes[i] += o.stale_modes[i];
            self.max_age_ns[i] = self.max_age_ns[i].max(o.max_age_ns[i]);
            self.max_since_fix_us[i] = self.max_since_fix_us[i].max(o.max_since_fix_us[i]);
        }
        self.stale_entries += o.stale_entries;
        self.sequence_missing += o.sequence_missing;
        self.sequence_restarts += o.sequence_restarts;
        self.time_not_increasing += o.time_not_increasing;
        self.fresh.merge(&o.fresh);
        self.fresh_skips += o.fresh_skips;
        self.timer.merge(&o.timer);
        self.reception.merge(&o.reception);
        self.insane += o.insane;
        self.crc_errors += o.crc_errors;
        self.other_malformed += o.other_malformed;
        self.requests_sent += o.requests_sent;
        self.send_errors += o.send_errors;
    }

    fn summary(&self) -> String {
        format!(
            "{} telegrams, modes 0/1/2 {}/{}/{} (entered {}/{}/{}), timer stream {} ({} episodes; modes 0/1/2 {}/{}/{}), \
             sequence missing {} restarts {}, time not increasing {}, CRC errors {}, other malformed {}, insane {}\n  \
             gaps by telegram time, AHRS-fed: {} ({} samples skipped)\n  gaps by telegram time, timer stream: {}\n  gaps by reception time: {}\n  \
             max age at reception mode 1 {:.1} ms, mode 2 {:.1} ms; max fix age mode 1 {:.1} ms, mode 2 {:.2} s",
            self.telegrams,
            self.modes[0],
            self.modes[1],
            self.modes[2],
            self.entries[0],
            self.entries[1],
            self.entries[2],
            self.stale_modes.iter().sum::<u64>(),
            self.stale_entries,
            self.stale_modes[0],
            self.stale_modes[1],
            self.stale_modes[2],
            self.sequence_missing,
            self.sequence_restarts,
            self.time_not_increasing,
            self.crc_errors,
            self.other_malformed,
            self.insane,
            self.fresh.describe(),
            self.fresh_skips,
            self.timer.describe(),
            self.reception.describe(),
            self.max_age_ns[1] as f64 * 1e-6,
            self.max_age_ns[2] as f64 * 1e-6,
            f64::from(self.max_since_fix_us[1]) * 1e-3,
            f64::from(self.max_since_fix_us[2]) * 1e-6,
        )
    }
}

/// VmRSS (kB), VmHWM (kB), threads and open descriptors of a process;
/// `None` once it is gone.
#[derive(Debug, Clone, Copy)]
struct Footprint {
    rss_kib: u64,
    hwm_kib: u64,
    threads: u64,
    fds: u64,
}

fn footprint(pid: u32) -> Option<Footprint> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| {
        status
            .lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next())
            .and_then(|v| v.parse::<u64>().ok())
    };
    // A zombie has no VmRSS: gone, too.
    let rss_kib = field("VmRSS:")?;
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count() as u64;
    Some(Footprint {
        rss_kib,
        hwm_kib: field("VmHWM:")?,
        threads: field("Threads:")?,
        fds,
    })
}

fn mib(kib: u64) -> f64 {
    kib as f64 / 1024.0
}

#[test]
#[ignore = "a soak of 30 minutes (TRACKFUSE_SOAK_S): cargo test --release --test daemon_soak -- --ignored --nocapture"]
#[allow(
    clippy::too_many_lines,
    reason = "one soak: the daemon and 32 subscriber threads started, the footprint sampled and reported through the run, then every stream judged against the faults that fell inside it; split, each part would need the daemon, the streams and the baseline of the parts before"
)]
fn daemon_soaks_under_faults_with_32_subscribers() {
    let _one_at_a_time = exclusive();
    if cfg!(debug_assertions) {
        println!("note: a debug build; run the soak with --release");
    }
    let duration = soak_duration();
    let warm_up = WARM_UP_MAX.min(duration.mul_f64(WARM_UP_FRACTION));
    let dir = support::scratch("soak");
    let mut scenario = Scenario::by_name("demo", 1).unwrap();
    scenario.sensors.ahrs_rate_hz = AHRS_RATE_HZ;
    let period_ns = (1e9 / AHRS_RATE_HZ).round() as i64;
    let limits = Limits {
        two_periods_ns: 2 * period_ns,
        skip_ns: 3 * period_ns / 2,
        fresh_bound_ns: (2.0 * period_ns as f64 * (1.0 + scenario.sensors.ahrs_jitter)).round()
            as i64
            + 50_000,
        tracker_timeout_us: (scenario.tracker_timeout_ms * 1e3).round() as u32,
        max_dead_reckoning_us: (scenario.max_dead_reckoning_s * 1e6).round() as u64,
    };
    // The devices run a few seconds longer than the soak (the daemon and
    // the subscribers start after them).
    let schedule = fault_schedule(duration.as_secs_f64() + 30.0);
    let devices = SimulatedDevices::start(
        scenario.clone(),
        DeviceOptions {
            ahrs_link: Some(dir.join("ahrs")),
            looping: true,
            faults: schedule.iter().map(|(f, _)| f.clone()).collect(),
            ..DeviceOptions::default()
        },
    )
    .expect("the simulated devices start");
    let listen = loopback_listen();
    let daemon = Daemon::start(
        &dir,
        &config_for(
            &scenario,
            &devices,
            listen,
            // All subscribers are on 127.0.0.1.
            &format!(
                "rate_hz = {RATE_HZ:?}\nmax_subscribers = {SUBSCRIBERS}\nmax_per_host = {SUBSCRIBERS}"
            ),
        ),
        listen,
    );
    let pid = daemon.pid();
    println!(
        "soak: {:.0} s (warm-up {:.0} s), daemon pid {pid}, scenario {:?} looping every {:.3} s, \
         AHRS {AHRS_RATE_HZ} Hz (jitter {} %), {} faults scheduled (a cycle of {} every {FAULT_CYCLE_S} s), \
         {SUBSCRIBERS} subscribers at {RATE_HZ} Hz",
        duration.as_secs_f64(),
        warm_up.as_secs_f64(),
        scenario.name,
        devices.loop_period_s(),
        scenario.sensors.ahrs_jitter * 100.0,
        schedule.len(),
        fault_cycle().len()
    );

    let streams: Vec<Arc<Mutex<Stream>>> = (0..SUBSCRIBERS)
        .map(|_| Arc::new(Mutex::new(Stream::default())))
        .collect();
    // Each subscriber's thread starts at once, so that its socket never
    // holds a backlog; the soak starts when all are subscribed.
    let stop = Arc::new(AtomicBool::new(false));
    let threads: Vec<_> = streams
        .iter()
        .map(|stream| {
            let mut sub = daemon.subscribe();
            let (stream, stop) = (Arc::clone(stream), Arc::clone(&stop));
            thread::spawn(move || {
                // Renewals happen inside recv (every 3 s of a 10 s lease).
                while !stop.load(Ordering::Relaxed) {
                    let got = sub
                        .recv(Duration::from_millis(100))
                        .expect("the subscriber's socket works");
                    if let Some(r) = got {
                        let mut s = stream.lock().unwrap();
                        s.on_telegram(&r, &limits);
                        s.take_counters(&sub);
                    }
                }
                let _ = sub.unsubscribe();
                stream.lock().unwrap().take_counters(&sub);
            })
        })
        .collect();
    let start = Instant::now();
    let end = start + duration;

    // The footprint once a second; the report once a minute.
    let gone = |what: &str| -> ! {
        let log = daemon.log();
        let tail = &log[log.len().saturating_sub(40)..];
        panic!(
            "the daemon is gone ({what}); its last log lines:\n{}",
            tail.join("\n")
        )
    };
    let mut baseline: Option<(Footprint, f64)> = None;
    let mut max_after = (0u64, 0u64);
    let mut next_sample = start;
    let mut next_report = start + REPORT_EVERY;
    let mut last_total = 0u64;
    let mut last_report_at = start;
    let mut last = footprint(pid).unwrap_or_else(|| gone("at the start"));
    loop {
        let now = Instant::now();
        if now >= next_sample {
            last = footprint(pid).unwrap_or_else(|| gone("during the soak"));
            if baseline.is_none() && now >= start + warm_up {
                baseline = Some((last, (now - start).as_secs_f64()));
            }
            if baseline.is_some() {
                max_after = (max_after.0.max(last.rss_kib), max_after.1.max(last.fds));
            }
            next_sample += SAMPLE_EVERY;
        }
        let finished = now >= end;
        if now >= next_report || finished {
            let mut total = Stream::default();
            for s in &streams {
                total.merge(&s.lock().unwrap());
            }
            let secs = (now - last_report_at).as_secs_f64().max(1e-3);
            println!(
                "[{:6.0} s] daemon VmRSS {:.2} MiB (HWM {:.2}), {} fds, {} threads; {:.0} telegrams/s per subscriber; \
                 faults applied {}; all subscribers: {}",
                (now - start).as_secs_f64(),
                mib(last.rss_kib),
                mib(last.hwm_kib),
                last.fds,
                last.threads,
                (total.telegrams - last_total) as f64 / secs / SUBSCRIBERS as f64,
                devices.stats().faults_applied,
                total.summary()
            );
            last_total = total.telegrams;
            last_report_at = now;
            next_report += REPORT_EVERY;
        }
        if finished {
            break;
        }
        let wake = next_sample.min(next_report).min(end);
        thread::sleep(wake.saturating_duration_since(Instant::now()));
    }
    stop.store(true, Ordering::Relaxed);
    let soak_secs = (Instant::now() - start).as_secs_f64();
    for t in threads {
        t.join().expect("a subscriber thread panicked");
    }
    let final_footprint = footprint(pid).unwrap_or_else(|| gone("at the end"));
    max_after = (
        max_after.0.max(final_footprint.rss_kib),
        max_after.1.max(final_footprint.fds),
    );

    // Which faults fell inside the soak (device time), with margins: a
    // fault must be over and seen before the subscribers stop.
    let dev_start = (start - devices.started()).as_secs_f64();
    let dev_end = (end - devices.started()).as_secs_f64();
    let inside = |e: Expect| {
        schedule
            .iter()
            .filter(|(f, x)| *x == e && f.at_s > dev_start + 0.5 && f.at_s < dev_end - 4.0)
            .count() as u64
    };
    let expected_dr = inside(Expect::DeadReckoning);
    let expected_stale_tracker = inside(Expect::StaleTracker);
    let expected_stale_invalid = inside(Expect::StaleInvalid);

    println!("per subscriber:");
    let mut total = Stream::default();
    let streams: Vec<Stream> = streams.iter().map(|s| s.lock().unwrap().clone()).collect();
    for (i, s) in streams.iter().enumerate() {
        println!("#{i:2}: {:.1} telegrams/s, {}", s.rate_hz(), s.summary());
        total.merge(s);
    }
    let (base, base_at) = baseline.expect("the warm-up ended within the soak");
    let stats = devices.stats();
    let log = daemon.log();
    let warnings = log.iter().filter(|l| l.contains("WARN")).count();
    println!(
        "soak over {soak_secs:.0} s: all subscribers: {}\n\
         daemon: VmRSS {:.2} MiB at the end of warm-up ({base_at:.0} s), max after {:.2} MiB (+{} KiB), \
         at the end {:.2} MiB, VmHWM {:.2} MiB; fds {} at warm-up, max after {} (+{}), at the end {}; {} threads\n\
         devices: {stats:?}\n\
         faults inside the soak: {expected_dr} tracker faults (mode 2 expected), \
         {expected_stale_tracker} AHRS closes in view (stale mode 1), {expected_stale_invalid} in an occlusion (stale mode 0)\n\
         daemon log: {} lines, {warnings} warnings; last status line: {}",
        total.summary(),
        mib(base.rss_kib),
        mib(max_after.0),
        max_after.0.saturating_sub(base.rss_kib),
        mib(final_footprint.rss_kib),
        mib(final_footprint.hwm_kib),
        base.fds,
        max_after.1,
        max_after.1.saturating_sub(base.fds),
        final_footprint.fds,
        final_footprint.threads,
        log.len(),
        log.iter()
            .rev()
            .find(|l| l.contains("mode="))
            .map_or("(none)", String::as_str)
    );

    // Flat footprint after warm-up.
    assert!(
        max_after.0 <= base.rss_kib + RSS_BOUND_KIB,
        "VmRSS rose from {} KiB to {} KiB after warm-up (bound +{RSS_BOUND_KIB} KiB)",
        base.rss_kib,
        max_after.0
    );
    assert!(
        max_after.1 <= base.fds + FD_BOUND,
        "open descriptors rose from {} to {} after warm-up (bound +{FD_BOUND})",
        base.fds,
        max_after.1
    );
    for (i, s) in streams.iter().enumerate() {
        let who = format!("subscriber #{i}: {}", s.summary());
        // Every telegram sane and intact, none lost, one lease throughout.
        assert_eq!(s.insane, 0, "{who}\n{}", s.insane_examples.join("\n"));
        assert_eq!(s.crc_errors, 0, "{who}");
        assert_eq!(s.other_malformed, 0, "{who}");
        assert_eq!(s.sequence_missing, 0, "{who}");
        assert_eq!(s.sequence_restarts, 0, "{who}");
        assert_eq!(s.time_not_increasing, 0, "{who}");
        // The target: no gap beyond two AHRS periods by the stream's own
        // stamps (one sample skipped at most, see the doc); the timer
        // stream and reception times within the generous bounds.
        assert_eq!(s.fresh.over_bound, 0, "{who}");
        assert_eq!(s.timer.over_bound, 0, "{who}");
        assert_eq!(s.reception.over_bound, 0, "{who}");
        // The modes follow the faults.
        assert!(s.modes[1] > s.modes[2] && s.modes[1] > s.modes[0], "{who}");
        assert!(s.entries[2] >= expected_dr, "{who}");
        assert!(
            s.stale_entries >= expected_stale_tracker + expected_stale_invalid,
            "{who}"
        );
        if expected_stale_tracker > 0 {
            assert!(s.stale_modes[1] > 0, "{who}");
        }
        if expected_stale_invalid > 0 {
            assert!(s.stale_modes[0] > 0, "{who}");
        }
        // Every subscriber got nearly every estimate the others got.
        let rate = s.rate_hz();
        assert!(
            rate > 0.8 * RATE_HZ && rate <= 1.01 * RATE_HZ,
            "{rate:.1}/s: {who}"
        );
    }
    assert!(expected_dr > 0 && expected_stale_tracker > 0 && expected_stale_invalid > 0);
    let (status, _) = daemon.stop();
    assert!(status.success(), "the daemon exited with {status:?}");
    devices.stop();
}
