//! Telegram time stamps under CPU load (issue 13, item 7): the real daemon
//! on simulated devices with `rate_hz` equal to the AHRS rate, while busy
//! threads in this process keep both cores loaded.
//!
//! A telegram's time is its AHRS sample's device time mapped onto the host
//! clock along the earliest arrivals (`docs/daemon.md`, "Time"), so it is
//! the instant the device sampled, plus the minimum latency of the link:
//! the queueing delays of a loaded machine must not enter. The reference
//! is the same line computed after the fact from every sample the
//! simulator wrote: `device time + min(written - device time)`. The
//! simulator's own write times are not a reference under load: its thread
//! wakes late (milliseconds, on a loaded machine), so a sample's bytes go
//! out well after the instant it stands for, and a stamp that is right
//! looks "late" against them (both figures are printed).

mod support;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use support::daemon::{Daemon, SampleIndex, collect, config_for};
use trackfuse::client::Received;
use trackfuse::sim::scenario::Scenario;

/// Busy threads: twice the machine's two cores.
const BUSY_THREADS: usize = 4;
const SETTLE: Duration = Duration::from_secs(4);
const LOADED: Duration = Duration::from_secs(8);

struct Figures {
    telegrams: usize,
    median_us: f64,
    p99_us: f64,
    max_us: f64,
    over_2ms: f64,
    write_median_us: f64,
    write_over_2ms: f64,
    samples_without_telegram: f64,
    /// The share of samples the rate schedule itself leaves out at
    /// `rate_hz` equal to the AHRS rate, computed from the device times.
    skipped_by_schedule: f64,
}

/// The rate schedule of `docs/udp-output.md` ("Rate") on device times: a
/// sample is sent when `1/rate_hz`, less a slack of half the interval since
/// the previous sample (at most 2 % of `1/rate_hz`), has passed since the
/// last one sent. Returns the share not sent.
fn schedule_skips(device_ns: &[i64], rate_hz: f64) -> f64 {
    let period = (1e9 / rate_hz).ceil() as i64;
    let (mut last_sent, mut skipped) = (device_ns[0], 0usize);
    for w in device_ns.windows(2) {
        let slack = ((w[1] - w[0]) / 2).clamp(0, period / 50);
        if w[1] - last_sent >= period - slack {
            last_sent = w[1];
        } else {
            skipped += 1;
        }
    }
    skipped as f64 / (device_ns.len() - 1) as f64
}

fn figures(
    telegrams: &[Received],
    index: &SampleIndex,
    played: &[trackfuse::sim::devices::PlayedSample],
    offset_ns: i64,
    rate_hz: f64,
) -> Figures {
    let mut err = Vec::new();
    let mut write_err = Vec::new();
    let mut seen = std::collections::BTreeSet::new();
    for r in telegrams.iter().filter(|r| !r.telegram.flags.ahrs_stale) {
        let Some(p) = index.at(r.telegram.time_unix_ns) else {
            continue;
        };
        seen.insert(p.index);
        let t = r.telegram.time_unix_ns as i64;
        let sampled = (p.device_t_s * 1e9).round() as i64 + offset_ns;
        err.push((t - sampled) as f64 * 1e-3);
        write_err.push((t - p.written_unix_ns) as f64 * 1e-3);
    }
    let abs: Vec<f64> = err.iter().map(|e| e.abs()).collect();
    let frac_over =
        |v: &[f64]| v.iter().filter(|e| e.abs() > 2000.0).count() as f64 / v.len() as f64;
    let (first, last) = (*seen.first().unwrap(), *seen.last().unwrap());
    let span = last - first + 1;
    let device_ns: Vec<i64> = played
        .iter()
        .filter(|p| (first..=last).contains(&p.index))
        .map(|p| (p.device_t_s * 1e9).round() as i64)
        .collect();
    Figures {
        telegrams: err.len(),
        median_us: support::median(err.clone()),
        p99_us: support::percentile(abs.clone(), 0.99),
        max_us: abs.iter().copied().fold(0.0, f64::max),
        over_2ms: frac_over(&err),
        write_median_us: support::median(write_err.clone()),
        write_over_2ms: frac_over(&write_err),
        samples_without_telegram: 1.0 - seen.len() as f64 / span as f64,
        skipped_by_schedule: schedule_skips(&device_ns, rate_hz),
    }
}

#[test]
fn telegram_time_stamps_stay_on_the_sampling_instants_under_cpu_load() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("cpu-load");
    let mut scenario = Scenario::by_name("visible", 7).unwrap();
    scenario.duration_s = (SETTLE + LOADED).as_secs_f64() + 3.0;
    scenario.occlusions.clear();
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = support::daemon::loopback_listen();
    let rate = scenario.sensors.ahrs_rate_hz;
    let daemon = Daemon::start(
        &dir,
        &config_for(&scenario, &devices, listen, &format!("rate_hz = {rate}")),
        listen,
    );
    let mut sub = daemon.subscribe();
    let quiet = collect(&mut sub, SETTLE);
    let stop = Arc::new(AtomicBool::new(false));
    let busy: Vec<_> = (0..BUSY_THREADS)
        .map(|_| {
            let stop = stop.clone();
            thread::spawn(move || {
                let mut x = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    for i in 0..10_000u64 {
                        x = x.wrapping_mul(6364136223846793005).wrapping_add(i);
                    }
                    std::hint::black_box(x);
                }
            })
        })
        .collect();
    let t0 = Instant::now();
    let loaded = collect(&mut sub, LOADED);
    stop.store(true, Ordering::Relaxed);
    let loaded_for = t0.elapsed();
    for b in busy {
        b.join().unwrap();
    }
    let log = daemon.log();
    let (status, _) = daemon.stop();
    let played = devices.played();
    devices.stop();
    let offset_ns = played
        .iter()
        .map(|p| p.written_unix_ns - (p.device_t_s * 1e9).round() as i64)
        .min()
        .unwrap();
    let index = SampleIndex::new(played.clone());
    let q = figures(&quiet[quiet.len() / 4..], &index, &played, offset_ns, rate);
    let l = figures(&loaded, &index, &played, offset_ns, rate);
    for (name, f) in [("quiet", &q), ("loaded", &l)] {
        println!(
            "{name}: {} telegrams; stamp minus sampling instant: median {:+.1} us, 99th percentile |err| {:.1} us, max {:.1} us, {:.2} % over 2 ms; stamp minus the simulator's write: median {:+.1} us, {:.1} % over 2 ms; AHRS samples without a telegram {:.2} % (the rate schedule's 98 % floor on these sample times: {:.2} %)",
            f.telegrams,
            f.median_us,
            f.p99_us,
            f.max_us,
            f.over_2ms * 100.0,
            f.write_median_us,
            f.write_over_2ms * 100.0,
            f.samples_without_telegram * 100.0,
            f.skipped_by_schedule * 100.0
        );
    }
    println!(
        "{BUSY_THREADS} busy threads for {:.1} s; last status line: {}",
        loaded_for.as_secs_f64(),
        log.iter()
            .rev()
            .find(|l| l.contains(" | ahrs "))
            .cloned()
            .unwrap_or_default()
    );
    assert!(status.success());
    // The bound: within 1 ms of the sampling instant at the 99th
    // percentile, 2 ms at worst (measured 0.14 / 0.16 ms).
    assert!(l.p99_us < 1000.0, "{}", l.p99_us);
    assert!(l.max_us < 2000.0, "{}", l.max_us);
    // The samples without a telegram are those the rate schedule leaves
    // out by design (its 98 % floor against the device's +-2 % sample
    // jitter), not what the load did.
    assert!(
        (l.samples_without_telegram - l.skipped_by_schedule).abs() < 0.01,
        "{} vs {}",
        l.samples_without_telegram,
        l.skipped_by_schedule
    );
    let expected = LOADED.as_secs_f64() * rate * (1.0 - l.skipped_by_schedule);
    assert!(
        l.telegrams as f64 > 0.97 * expected,
        "{} of {expected}",
        l.telegrams
    );
}
