//! The daemon's footprint under load (docs/performance.md, target (b)):
//! AHRS at 400 Hz, tracker at 100 Hz, 8 subscribers at 100 telegrams/s
//! each; under 1 % of one core and under 10 MiB resident.
//!
//! The devices are simulated in this test's process (their threads and the
//! subscribers' do not count: only the daemon's process is measured, from
//! /proc/PID/stat, /proc/PID/status and /proc/PID/task/*/schedstat). A
//! 40 s measurement, so it is ignored by default:
//!
//! ```text
//! cargo test --release --test daemon_load -- --ignored --nocapture
//! ```

mod support;

use std::io::Read as _;
use std::net::{SocketAddr, TcpStream, UdpSocket};
use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use support::daemon::{Daemon, assert_sane, collect, config_for};
use trackfuse::client::{ClientCounters, Received};
use trackfuse::sim::devices::{DeviceOptions, SimulatedDevices};
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::fused::Mode;

const SUBSCRIBERS: usize = 8;
const SETTLE: Duration = Duration::from_secs(5);
const MEASURE: Duration = Duration::from_secs(30);

/// The measurements take turns: run side by side (libtest's default) they
/// would load the machine for each other.
static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

/// Clock ticks per second of /proc/PID/stat, from `getconf CLK_TCK` (100,
/// the Linux value, when getconf is missing).
fn clock_ticks() -> (f64, &'static str) {
    Command::new("getconf")
        .arg("CLK_TCK")
        .output()
        .ok()
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .and_then(|s| s.trim().parse::<f64>().ok())
        .map_or((100.0, "assumed"), |t| (t, "getconf"))
}

/// What the daemon's process has used so far.
#[derive(Debug, Clone, Copy)]
struct Usage {
    at: Instant,
    /// utime and stime, clock ticks (all threads).
    utime: u64,
    stime: u64,
    /// Time on a CPU, ns, summed over the threads (schedstat).
    run_ns: u64,
    /// Context switches summed over the threads.
    voluntary: u64,
    involuntary: u64,
    threads: usize,
}

fn usage(pid: u32) -> Usage {
    let at = Instant::now();
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // The fields after the command name (which may hold spaces and
    // parentheses): state is field 3, utime 14, stime 15.
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let utime = fields[11].parse::<u64>().unwrap();
    let stime = fields[12].parse::<u64>().unwrap();
    let (mut run_ns, mut voluntary, mut involuntary, mut threads) = (0, 0, 0, 0);
    for task in std::fs::read_dir(format!("/proc/{pid}/task"))
        .unwrap()
        .flatten()
    {
        threads += 1;
        if let Ok(s) = std::fs::read_to_string(task.path().join("schedstat")) {
            run_ns += s
                .split_whitespace()
                .next()
                .and_then(|x| x.parse::<u64>().ok())
                .unwrap_or(0);
        }
        if let Ok(s) = std::fs::read_to_string(task.path().join("status")) {
            voluntary += status_field(&s, "voluntary_ctxt_switches:");
            involuntary += status_field(&s, "nonvoluntary_ctxt_switches:");
        }
    }
    Usage {
        at,
        utime,
        stime,
        run_ns,
        voluntary,
        involuntary,
        threads,
    }
}

/// A numeric field of /proc/PID/status (kB for the memory ones).
fn status_field(status: &str, name: &str) -> u64 {
    status
        .lines()
        .find_map(|l| l.strip_prefix(name))
        .and_then(|v| v.split_whitespace().next())
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no {name} in /proc/PID/status"))
}

/// `SUBSCRIBERS` subscribers of `daemon`, each on a thread of its own that
/// collects what comes from `settle_end` to `measure_end`.
fn measuring_subscribers(
    daemon: &Daemon,
    settle_end: Instant,
    measure_end: Instant,
) -> Vec<JoinHandle<(Vec<Received>, ClientCounters)>> {
    (0..SUBSCRIBERS)
        .map(|_| {
            let mut sub = daemon.subscribe();
            thread::spawn(move || {
                // Read (and forget) what comes while the daemon settles, so
                // that no backlog is counted.
                while Instant::now() < settle_end {
                    let _ = sub.recv(settle_end - Instant::now());
                }
                let telegrams = collect(&mut sub, measure_end - Instant::now());
                (telegrams, *sub.counters())
            })
        })
        .collect()
}

#[test]
#[ignore = "a 40 s measurement: cargo test --release --test daemon_load -- --ignored --nocapture"]
fn daemon_at_400_hz_with_8_subscribers_is_light() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    if cfg!(debug_assertions) {
        println!("note: a debug build; the targets are for --release");
    }
    let dir = support::scratch("load");
    let mut scenario = Scenario::by_name("visible", 5).unwrap();
    scenario.sensors.ahrs_rate_hz = 400.0;
    scenario.duration_s = 45.0;
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = support::daemon::loopback_listen();
    let daemon = Daemon::start(
        &dir,
        // The eight subscribers are all on 127.0.0.1.
        &config_for(
            &scenario,
            &devices,
            listen,
            &format!("rate_hz = 100.0\nmax_per_host = {SUBSCRIBERS}"),
        ),
        listen,
    );
    let pid = daemon.pid();
    let settle_end = Instant::now() + SETTLE;
    let measure_end = settle_end + MEASURE;
    let subscribers = measuring_subscribers(&daemon, settle_end, measure_end);

    thread::sleep(settle_end.saturating_duration_since(Instant::now()));
    let before = usage(pid);
    thread::sleep(measure_end.saturating_duration_since(Instant::now()));
    let after = usage(pid);
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let rss_mib = status_field(&status, "VmRSS:") as f64 / 1024.0;
    let hwm_mib = status_field(&status, "VmHWM:") as f64 / 1024.0;

    let secs = (after.at - before.at).as_secs_f64();
    let (tck, tck_source) = clock_ticks();
    let user = after.utime - before.utime;
    let system = after.stime - before.stime;
    let ticks = user + system;
    let cpu_percent = ticks as f64 / tck / secs * 100.0;
    let run_percent = (after.run_ns - before.run_ns) as f64 * 1e-9 / secs * 100.0;
    let voluntary = (after.voluntary - before.voluntary) as f64 / secs;
    let involuntary = (after.involuntary - before.involuntary) as f64 / secs;

    let mut rates = Vec::new();
    let mut tracker_mode = 0usize;
    let mut total = 0usize;
    for s in subscribers {
        let (telegrams, counters) = s.join().unwrap();
        assert_sane(&telegrams, Duration::from_millis(500));
        assert_eq!(
            counters.crc_errors + counters.other_malformed,
            0,
            "{counters:?}"
        );
        tracker_mode += telegrams
            .iter()
            .filter(|r| r.telegram.mode == Mode::Tracker)
            .count();
        total += telegrams.len();
        rates.push(telegrams.len() as f64 / MEASURE.as_secs_f64());
    }
    let stats = devices.stats();
    let log = daemon.log();

    println!(
        "daemon pid {pid}, {} thread(s), measured over {secs:.1} s",
        after.threads
    );
    println!(
        "CPU: {cpu_percent:.3} % of one core (utime+stime: {user}+{system} ticks at CLK_TCK {tck} ({tck_source})); on-CPU time from schedstat: {run_percent:.3} %"
    );
    println!(
        "context switches: {voluntary:.0}/s voluntary (wake-ups), {involuntary:.0}/s involuntary"
    );
    println!("memory: VmRSS {rss_mib:.2} MiB, VmHWM {hwm_mib:.2} MiB");
    println!(
        "telegrams/s per subscriber: {}",
        rates
            .iter()
            .map(|r| format!("{r:.1}"))
            .collect::<Vec<_>>()
            .join(" ")
    );
    println!("{tracker_mode} of {total} telegrams in tracker mode; devices: {stats:?}");
    if let Some(line) = log.iter().rev().find(|l| l.contains("mode=")) {
        println!("daemon's last status line: {line}");
    }

    for r in &rates {
        assert!((95.0..=105.0).contains(r), "{r} telegrams/s: {rates:?}");
    }
    assert!(
        tracker_mode * 10 > total * 9,
        "{tracker_mode} of {total} in tracker mode"
    );
    assert!(cpu_percent < 1.0, "{cpu_percent:.3} % of one core");
    assert!(rss_mib < 10.0, "VmRSS {rss_mib:.2} MiB");
    assert!(hwm_mib < 10.0, "VmHWM {hwm_mib:.2} MiB");
    let (status, _) = daemon.stop();
    assert!(status.success(), "{status:?}");
}

/// The increase of `f` from `before` to `after`, summed over the threads.
fn increase(before: &[Usage], after: &[Usage], f: impl Fn(&Usage) -> u64) -> u64 {
    before.iter().zip(after).map(|(b, a)| f(a) - f(b)).sum()
}

/// Reads the AHRS pty at `path` until `stop` and, at every fourth line,
/// sends a 96-byte datagram to each of `targets`: the daemon's I/O
/// without its processing.
fn relay_ahrs_lines(path: &Path, targets: &[SocketAddr], stop: &AtomicBool) {
    let mut port = serialport::new(path.to_string_lossy(), 115_200)
        .timeout(Duration::from_secs(1))
        .open_native()
        .unwrap();
    let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
    let telegram = [0u8; 96];
    let mut buf = [0u8; 4096];
    let mut lines = 0u64;
    while !stop.load(Ordering::Relaxed) {
        let Ok(n) = port.read(&mut buf) else {
            continue;
        };
        for _ in buf[..n].iter().filter(|&&b| b == b'\n') {
            lines += 1;
            if lines.is_multiple_of(4) {
                for t in targets {
                    let _ = sock.send_to(&telegram, t);
                }
            }
        }
    }
}

/// The floor under the same load: what the machine charges for the I/O
/// alone. Two plain threads in this process do what the daemon's one
/// thread does, with no processing: one reads the AHRS pty (blocking,
/// through serialport: a poll and a read per wake-up) and, at every fourth
/// line, sends a 96-byte datagram to each of 8 receivers; the other reads
/// the tracker's TCP stream and discards it. Their CPU (schedstat, and
/// utime+stime of /proc/self/task/TID/stat) over 30 s is printed, not
/// judged: compare it with the daemon's.
#[test]
#[ignore = "a 40 s measurement: cargo test --release --test daemon_load -- --ignored --nocapture"]
fn bare_relay_floor_at_the_same_load() {
    let _turn = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    let dir = support::scratch("load-floor");
    let mut scenario = Scenario::by_name("visible", 5).unwrap();
    scenario.sensors.ahrs_rate_hz = 400.0;
    scenario.duration_s = 45.0;
    let devices = SimulatedDevices::start(
        scenario,
        DeviceOptions {
            ahrs_link: Some(dir.join("ahrs")),
            looping: false,
            ..DeviceOptions::default()
        },
    )
    .unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let received = Arc::new(AtomicU64::new(0));
    let receivers: Vec<UdpSocket> = (0..SUBSCRIBERS)
        .map(|_| UdpSocket::bind("127.0.0.1:0").unwrap())
        .collect();
    let targets: Vec<_> = receivers.iter().map(|r| r.local_addr().unwrap()).collect();
    let receiver_threads: Vec<_> = receivers
        .into_iter()
        .map(|r| {
            let (stop, received) = (stop.clone(), received.clone());
            thread::spawn(move || {
                r.set_read_timeout(Some(Duration::from_millis(100)))
                    .unwrap();
                let mut buf = [0u8; 2048];
                while !stop.load(Ordering::Relaxed) {
                    if r.recv(&mut buf).is_ok() {
                        received.fetch_add(1, Ordering::Relaxed);
                    }
                }
            })
        })
        .collect();
    let (tid_tx, tid_rx) = std::sync::mpsc::channel();
    let ahrs = {
        let (path, stop, tid_tx) = (devices.ahrs_path(), stop.clone(), tid_tx.clone());
        thread::spawn(move || {
            tid_tx.send(thread_id()).unwrap();
            relay_ahrs_lines(&path, &targets, &stop);
        })
    };
    let tracker_addr = devices.tracker_addr();
    let tracker = {
        let stop = stop.clone();
        thread::spawn(move || {
            tid_tx.send(thread_id()).unwrap();
            let mut s = TcpStream::connect(tracker_addr).unwrap();
            s.set_read_timeout(Some(Duration::from_millis(100)))
                .unwrap();
            let mut buf = [0u8; 4096];
            while !stop.load(Ordering::Relaxed) {
                if let Ok(0) = s.read(&mut buf) {
                    break;
                }
            }
        })
    };
    let tids: Vec<u32> = (0..2).map(|_| tid_rx.recv().unwrap()).collect();
    thread::sleep(SETTLE);
    let before: Vec<Usage> = tids.iter().map(|&t| thread_usage(t)).collect();
    let received_before = received.load(Ordering::Relaxed);
    thread::sleep(MEASURE);
    let after: Vec<Usage> = tids.iter().map(|&t| thread_usage(t)).collect();
    let telegrams = received.load(Ordering::Relaxed) - received_before;
    stop.store(true, Ordering::Relaxed);
    for t in receiver_threads.into_iter().chain([ahrs, tracker]) {
        t.join().unwrap();
    }
    let secs = (after[0].at - before[0].at).as_secs_f64();
    let (tck, tck_source) = clock_ticks();
    let ticks = increase(&before, &after, |u| u.utime + u.stime);
    let run_ns = increase(&before, &after, |u| u.run_ns);
    let voluntary = increase(&before, &after, |u| u.voluntary);
    let involuntary = increase(&before, &after, |u| u.involuntary);
    println!(
        "bare relay (2 threads, no processing): CPU {:.3} % of one core (utime+stime {ticks} ticks at CLK_TCK {tck} ({tck_source})); schedstat {:.3} %; context switches {:.0}/s voluntary (wake-ups), {:.0}/s involuntary; {:.0} datagrams/s sent",
        ticks as f64 / tck / secs * 100.0,
        run_ns as f64 * 1e-9 / secs * 100.0,
        voluntary as f64 / secs,
        involuntary as f64 / secs,
        telegrams as f64 / secs
    );
    assert!(
        telegrams as f64 / secs > 700.0,
        "{telegrams} datagrams in {secs} s"
    );
}

/// This thread's id (from /proc/thread-self).
fn thread_id() -> u32 {
    let link = std::fs::read_link("/proc/thread-self").unwrap();
    link.file_name().unwrap().to_str().unwrap().parse().unwrap()
}

/// What one thread of this process has used so far.
fn thread_usage(tid: u32) -> Usage {
    let base = format!("/proc/self/task/{tid}");
    let at = Instant::now();
    let stat = std::fs::read_to_string(format!("{base}/stat")).unwrap();
    let rest = &stat[stat.rfind(')').unwrap() + 2..];
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let s = std::fs::read_to_string(format!("{base}/status")).unwrap();
    let schedstat = std::fs::read_to_string(format!("{base}/schedstat")).unwrap();
    Usage {
        at,
        utime: fields[11].parse().unwrap(),
        stime: fields[12].parse().unwrap(),
        run_ns: schedstat
            .split_whitespace()
            .next()
            .unwrap()
            .parse()
            .unwrap(),
        voluntary: status_field(&s, "voluntary_ctxt_switches:"),
        involuntary: status_field(&s, "nonvoluntary_ctxt_switches:"),
        threads: 1,
    }
}
