//! The simulated devices over their real transports: a pseudo-terminal
//! read with serialport and a loopback TCP connection, decoded with the
//! product's own decoders and checked against the simulation they play.
//! Every test runs a scenario cut to a few seconds and reads with timeouts.

mod support;
use std::io::{BufRead, BufReader, ErrorKind, Read};
use std::net::{SocketAddr, TcpStream};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};
use support::scratch;

use trackfuse::config::SimulatorConfig;
use trackfuse::sim::devices::{DeviceFault, DeviceOptions, ScheduledFault, SimulatedDevices};
use trackfuse::sim::scenario::{Occlusion, OcclusionKind, Scenario, Simulation};
use trackfuse_core::samples::{AhrsSample, TrackerReport};
use trackfuse_protocol::ahrs_text::AhrsTextDecoder;
use trackfuse_protocol::line::TextCounters;
use trackfuse_protocol::tracker_text::LengthUnit;
use trackfuse_protocol::tracker_text::TrackerTextDecoder;

const READ_TIMEOUT: Duration = Duration::from_millis(20);

fn short(name: &str, seconds: f64) -> Scenario {
    let mut s = Scenario::by_name(name, 7).unwrap();
    s.duration_s = seconds;
    s
}

fn once(faults: Vec<ScheduledFault>) -> DeviceOptions {
    DeviceOptions {
        looping: false,
        faults,
        ..DeviceOptions::default()
    }
}

fn at(at_s: f64, fault: DeviceFault) -> ScheduledFault {
    ScheduledFault { at_s, fault }
}

/// How a capture ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum End {
    Deadline,
    Eof,
    Error(ErrorKind),
}

/// Reads `r` until `until`, EOF or an error, handing each chunk to
/// `on_bytes` with the instant it arrived.
fn read_until<R: Read>(
    r: &mut R,
    until: Instant,
    mut on_bytes: impl FnMut(&[u8], Instant),
) -> (End, Instant) {
    let mut buf = [0u8; 4096];
    loop {
        let now = Instant::now();
        if now >= until {
            return (End::Deadline, now);
        }
        match r.read(&mut buf) {
            Ok(0) => return (End::Eof, Instant::now()),
            Ok(n) => on_bytes(&buf[..n], Instant::now()),
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::TimedOut | ErrorKind::WouldBlock | ErrorKind::Interrupted
                ) => {}
            Err(e) => return (End::Error(e.kind()), Instant::now()),
        }
    }
}

struct AhrsCapture {
    samples: Vec<(AhrsSample, Instant)>,
    counters: TextCounters,
    end: End,
    end_at: Instant,
}

fn open_ahrs(path: &Path) -> serialport::TTYPort {
    serialport::new(path.to_string_lossy(), 115_200)
        .timeout(READ_TIMEOUT)
        .open_native()
        .unwrap_or_else(|e| panic!("cannot open {}: {e}", path.display()))
}

fn capture_ahrs_from(port: &mut serialport::TTYPort, until: Instant) -> AhrsCapture {
    let mut dec = AhrsTextDecoder::default();
    let mut samples = Vec::new();
    let (end, end_at) = read_until(port, until, |bytes, t| {
        dec.feed(bytes, |s| samples.push((s, t)));
    });
    AhrsCapture {
        samples,
        counters: *dec.counters(),
        end,
        end_at,
    }
}

fn capture_ahrs(path: &Path, until: Instant) -> AhrsCapture {
    capture_ahrs_from(&mut open_ahrs(path), until)
}

struct TrackerCapture {
    reports: Vec<(TrackerReport, Instant)>,
    counters: TextCounters,
    end: End,
    end_at: Instant,
}

fn connect(addr: SocketAddr) -> TcpStream {
    let s = TcpStream::connect(addr).unwrap_or_else(|e| panic!("cannot connect to {addr}: {e}"));
    s.set_read_timeout(Some(READ_TIMEOUT)).unwrap();
    s
}

fn capture_tracker(stream: &mut TcpStream, until: Instant) -> TrackerCapture {
    let mut dec = TrackerTextDecoder::new(LengthUnit::Millimetre);
    let mut reports = Vec::new();
    let (end, end_at) = read_until(stream, until, |bytes, t| {
        dec.feed(bytes, |r| reports.push((r, t)));
    });
    TrackerCapture {
        reports,
        counters: *dec.counters(),
        end,
        end_at,
    }
}

fn angle_diff_deg(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(360.0);
    d.min(360.0 - d)
}

/// Same values to the printed precision (angles 1e-7 deg, forces 1e-7
/// m/s^2), the time as given.
fn same_ahrs(got: &AhrsSample, want: &AhrsSample) -> bool {
    let (a, b) = (got.attitude.to_deg(), want.attitude.to_deg());
    (0..3).all(|i| angle_diff_deg(a[i], b[i]) <= 1e-7) && (got.f_b - want.f_b).amax() <= 1e-7
}

/// The index in the simulation of a line's scenario time.
fn index_of<T>(items: &[T], t_ns: i64, t: impl Fn(&T) -> i64) -> Option<usize> {
    items.binary_search_by_key(&t_ns, t).ok()
}

fn unix_now_ns() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as i64
}

/// Whether the first of `samples` (read from a port opened at
/// `opened_unix_ns`) was written after that: no stale line was waiting in
/// the kernel. (Its device time says less: after a stall the device writes
/// overdue lines at once.)
fn written_after(
    dev: &SimulatedDevices,
    samples: &[(AhrsSample, Instant)],
    opened_unix_ns: i64,
) -> bool {
    let sim = dev.simulation();
    let first = index_of(&sim.ahrs, samples[0].0.t.0, |a| a.t.0).unwrap();
    let played = dev.played();
    let p = played.iter().find(|p| p.index == first).expect("played");
    assert!(
        p.written_unix_ns >= opened_unix_ns,
        "sample {first} was written {} ms before the port was opened",
        (opened_unix_ns - p.written_unix_ns) as f64 * 1e-6
    );
    true
}

fn secs(since: Instant, t: Instant) -> f64 {
    t.saturating_duration_since(since).as_secs_f64()
}

fn percentile(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

/// The tests measure real-time schedules on a 2-core machine: one at a
/// time, so that they do not stall each other's device threads.
fn one_at_a_time() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// The AHRS lines read from `t0` on: every one decodes, to a sample of
/// the simulation, with no gap after the first one read, at the rate and
/// on the schedule of its device time. Returns the samples' indices.
fn assert_ahrs_in_real_time(ahrs: &AhrsCapture, sim: &Simulation, t0: Instant) -> Vec<usize> {
    assert_eq!(ahrs.end, End::Deadline);
    assert_eq!(ahrs.counters.errors(), 0, "{:?}", ahrs.counters);
    assert!(ahrs.samples.len() >= 550, "{} samples", ahrs.samples.len());
    let idx: Vec<usize> = ahrs
        .samples
        .iter()
        .map(|(s, _)| index_of(&sim.ahrs, s.t.0, |a| a.t.0).expect("a simulated time"))
        .collect();
    assert!(idx[0] <= 40, "the first line read is sample {}", idx[0]);
    assert_eq!(*idx.last().unwrap(), sim.ahrs.len() - 1);
    assert!(idx.windows(2).all(|w| w[1] == w[0] + 1), "a gap");
    for ((s, _), &i) in ahrs.samples.iter().zip(&idx) {
        assert!(same_ahrs(s, &sim.ahrs[i]), "{s:?} vs {:?}", sim.ahrs[i]);
    }
    // The rate and the schedule: sample k arrives at the start plus its
    // device time.
    let (first, last) = (&ahrs.samples[0], ahrs.samples.last().unwrap());
    let span_t = last.0.t.secs_since(first.0.t);
    let span_arrival = secs(first.1, last.1);
    let rate = (ahrs.samples.len() - 1) as f64 / span_t;
    assert!((rate - 200.0).abs() < 1.0, "AHRS at {rate} Hz");
    assert!(
        (span_arrival - span_t).abs() < 0.25,
        "{span_arrival} s for {span_t} s"
    );
    let mut late_ms: Vec<f64> = ahrs
        .samples
        .iter()
        .map(|(s, t)| (secs(t0, *t) - s.t.as_secs_f64()) * 1e3)
        .collect();
    // The bounds allow for the stalls of up to ~150 ms a loaded (virtual)
    // machine has now and then (a plain sleep loop sees them too): the
    // median says whether lines keep to the schedule, the maximum that the
    // schedule never slips (after a stall the overdue lines go out at once).
    let (p50, p90, p99, max) = (
        percentile(&mut late_ms, 0.5),
        percentile(&mut late_ms, 0.9),
        percentile(&mut late_ms, 0.99),
        percentile(&mut late_ms, 1.0),
    );
    let min = percentile(&mut late_ms, 0.0);
    eprintln!(
        "AHRS arrival after its device time: min {min:.3} p50 {p50:.3} p90 {p90:.3} p99 {p99:.3} max {max:.3} ms"
    );
    assert!(min > -2.0 && p50 < 3.0 && max < 1000.0, "{min} {p50} {max}");
    idx
}

/// The tracker reports read from `t0` on: every one, lost ones as lost,
/// none in the silent window, at the rate and on the schedule of their
/// device time.
fn assert_tracker_in_real_time(tracker: &TrackerCapture, sim: &Simulation, t0: Instant) {
    assert_eq!(tracker.end, End::Deadline);
    assert_eq!(tracker.counters.errors(), 0, "{:?}", tracker.counters);
    let tidx: Vec<usize> = tracker
        .reports
        .iter()
        .map(|(r, _)| index_of(&sim.tracker, r.t.0, |a| a.t.0).expect("a simulated time"))
        .collect();
    assert!(tidx[0] <= 20, "the first report read is {}", tidx[0]);
    assert_eq!(*tidx.last().unwrap(), sim.tracker.len() - 1);
    assert!(tidx.windows(2).all(|w| w[1] == w[0] + 1), "a gap");
    let mut lost = 0;
    for ((r, _), &i) in tracker.reports.iter().zip(&tidx) {
        let t = r.t.as_secs_f64();
        assert!(
            !(2.0..2.4).contains(&t),
            "a report at {t} s, in the silent window"
        );
        match (r.position, sim.tracker[i].position) {
            (Some(p), Some(q)) => assert!((p - q).amax() <= 1e-7, "{p} vs {q}"),
            (None, None) => {
                assert!((1.0..1.4).contains(&t));
                lost += 1;
            }
            (a, b) => panic!("report {i}: {a:?} vs {b:?}"),
        }
    }
    assert_eq!(lost, 40);
    let (first, last) = (&tracker.reports[0], tracker.reports.last().unwrap());
    let span_t = last.0.t.secs_since(first.0.t);
    let rate = (tracker.reports.len() + 40 - 1) as f64 / span_t;
    assert!((rate - 100.0).abs() < 1.0, "tracker at {rate} Hz");
    let mut tlate_ms: Vec<f64> = tracker
        .reports
        .iter()
        .map(|(r, t)| (secs(t0, *t) - r.t.as_secs_f64()) * 1e3)
        .collect();
    let (t50, t90, t99) = (
        percentile(&mut tlate_ms, 0.5),
        percentile(&mut tlate_ms, 0.9),
        percentile(&mut tlate_ms, 0.99),
    );
    eprintln!("tracker arrival after its device time: p50 {t50:.3} p90 {t90:.3} p99 {t99:.3} ms");
    assert!(t50 < 3.0 && t99 < 1000.0, "{t50} {t99}");
}

#[test]
fn the_devices_play_the_simulation_in_real_time() {
    let _one_at_a_time = one_at_a_time();
    // Times are measured from `t0`, taken just after `start` returns: the
    // devices' own start is a little earlier (more on a stalled machine).
    let dir = scratch("realtime");
    let link = dir.join("ahrs");
    let mut scenario = short("visible", 3.0);
    scenario.occlusions = vec![
        Occlusion {
            start_s: 1.0,
            end_s: 1.4,
            kind: OcclusionKind::Lost,
        },
        Occlusion {
            start_s: 2.0,
            end_s: 2.4,
            kind: OcclusionKind::Silent,
        },
    ];
    let dev = SimulatedDevices::start(
        scenario,
        DeviceOptions {
            ahrs_link: Some(link.clone()),
            ..once(Vec::new())
        },
    )
    .unwrap();
    let t0 = Instant::now();
    assert_eq!(dev.ahrs_path(), link);
    assert_eq!(std::fs::read_link(&link).unwrap(), dev.slave_path());
    assert!(dev.slave_path().starts_with("/dev/pts"));
    let until = t0 + Duration::from_secs_f64(3.3);
    let addr = dev.tracker_addr();
    let tracker = std::thread::spawn(move || capture_tracker(&mut connect(addr), until));
    let ahrs = capture_ahrs(&link, until);
    let tracker = tracker.join().unwrap();
    let sim = dev.simulation();

    let idx = assert_ahrs_in_real_time(&ahrs, sim, t0);

    // What the device says it wrote: every sample read, at its schedule.
    let played = dev.played();
    assert!(played.len() >= ahrs.samples.len());
    let played_idx: Vec<usize> = played.iter().map(|p| p.index).collect();
    assert!(idx.iter().all(|i| played_idx.binary_search(i).is_ok()));
    assert!(
        played
            .windows(2)
            .all(|w| w[1].written_unix_ns > w[0].written_unix_ns)
    );
    let mut offsets: Vec<f64> = played
        .iter()
        .map(|p| (p.written_unix_ns as f64 * 1e-9 - p.device_t_s) * 1e3)
        .collect();
    let base = percentile(&mut offsets, 0.0);
    let mut spread: Vec<f64> = offsets.iter().map(|o| o - base).collect();
    let (w50, w90, w99, wmax) = (
        percentile(&mut spread, 0.5),
        percentile(&mut spread, 0.9),
        percentile(&mut spread, 0.99),
        percentile(&mut spread, 1.0),
    );
    eprintln!(
        "AHRS write time minus device time, above its minimum: p50 {w50:.3} p90 {w90:.3} p99 {w99:.3} max {wmax:.3} ms"
    );
    assert!(w50 < 3.0 && wmax < 1000.0, "{w50} {wmax}");

    assert_tracker_in_real_time(&tracker, sim, t0);

    let stats = dev.stats();
    assert_eq!(stats.tracker_connections_accepted, 1);
    assert_eq!(stats.ahrs_lines_written, played.len() as u64);
    assert_eq!(
        stats.ahrs_lines_written + stats.ahrs_lines_dropped,
        sim.ahrs.len() as u64
    );
    assert_eq!(stats.ahrs_passes, 1);
    assert!(dev.finished());
    // The truth by device time is the scenario's.
    let truth = dev
        .truth_at_device_time(sim.ahrs[300].t.as_secs_f64())
        .unwrap();
    assert!((truth.reflector_n - sim.truth[300].reflector_n).norm() < 1e-9);
    assert!(dev.truth_at_device_time(10.0).is_none());
    dev.stop();
    assert!(
        std::fs::symlink_metadata(&link).is_err(),
        "the link is left"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn garbage_is_counted_and_the_next_lines_decode() {
    let _one_at_a_time = one_at_a_time();
    let dev = SimulatedDevices::start(
        short("visible", 2.0),
        once(vec![at(1.0, DeviceFault::AhrsGarbage { bytes: 300 })]),
    )
    .unwrap();
    let t0 = Instant::now();
    let cap = capture_ahrs(&dev.ahrs_path(), t0 + Duration::from_secs_f64(2.2));
    let sim = dev.simulation();
    assert!(cap.counters.errors() >= 1, "{:?}", cap.counters);
    // No good line is lost to the garbage.
    let idx: Vec<usize> = cap
        .samples
        .iter()
        .map(|(s, _)| index_of(&sim.ahrs, s.t.0, |a| a.t.0).unwrap())
        .collect();
    assert!(idx.windows(2).all(|w| w[1] == w[0] + 1), "a line was lost");
    assert_eq!(*idx.last().unwrap(), sim.ahrs.len() - 1);
    assert!(cap.samples.iter().any(|(s, _)| s.t.as_secs_f64() > 1.5));
    let stats = dev.stats();
    assert_eq!((stats.ahrs_garbage_bytes, stats.faults_applied), (300, 1));
}

#[test]
fn closing_the_ahrs_hangs_up_and_the_link_follows_the_new_pty() {
    let _one_at_a_time = one_at_a_time();
    let dir = scratch("close");
    let link = dir.join("imu");
    let dev = SimulatedDevices::start(
        short("visible", 3.0),
        DeviceOptions {
            ahrs_link: Some(link.clone()),
            ..once(vec![at(1.0, DeviceFault::AhrsClose { duration_s: 0.6 })])
        },
    )
    .unwrap();
    let t0 = Instant::now();
    let before = capture_ahrs(&link, t0 + Duration::from_secs(3));
    assert_ne!(before.end, End::Deadline, "the reader saw no hangup");
    let hung_up = secs(t0, before.end_at);
    assert!((0.85..1.4).contains(&hung_up), "hangup at {hung_up} s");
    assert_eq!(before.counters.errors(), 0);
    let last_t = before.samples.last().unwrap().0.t.as_secs_f64();
    assert!((0.9..1.0).contains(&last_t), "last sample {last_t}");
    drop(before);
    // The device is gone until 1.6 s, its link too.
    std::thread::sleep(Duration::from_secs_f64(1.3).saturating_sub(t0.elapsed()));
    assert!(
        std::fs::symlink_metadata(&link).is_err(),
        "the link outlived the device"
    );
    // Then a new pty sits behind the link.
    std::thread::sleep(Duration::from_secs_f64(1.8).saturating_sub(t0.elapsed()));
    assert_eq!(dev.stats().ahrs_ptys_created, 2);
    assert_eq!(std::fs::read_link(&link).unwrap(), dev.slave_path());
    let reopened_unix_ns = unix_now_ns();
    let after = capture_ahrs(&link, t0 + Duration::from_secs_f64(2.3));
    assert_eq!(after.counters.errors(), 0, "{:?}", after.counters);
    assert!(after.samples.len() >= 50, "{} samples", after.samples.len());
    assert!(written_after(&dev, &after.samples, reopened_unix_ns));
    let stats = dev.stats();
    // About 0.6 s of samples were not written while the device was gone.
    assert!(stats.ahrs_lines_dropped >= 115, "{stats:?}");
    dev.stop();
    assert!(std::fs::symlink_metadata(&link).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn lines_nobody_reads_are_dropped_not_queued() {
    let _one_at_a_time = one_at_a_time();
    let dev = SimulatedDevices::start(short("visible", 3.0), once(Vec::new())).unwrap();
    let t0 = Instant::now();
    let path = dev.ahrs_path();
    std::thread::sleep(Duration::from_millis(500));
    // Nobody had the port open: nothing waits for the first reader.
    let dropped = dev.stats().ahrs_lines_dropped;
    assert!(dropped >= 60, "{dropped} dropped");
    let opened = unix_now_ns();
    let first = capture_ahrs(&path, t0 + Duration::from_millis(800));
    assert!(written_after(&dev, &first.samples, opened));
    assert_eq!(first.counters.errors(), 0);
    drop(first);
    // Nor for the next one: what was left unread is discarded.
    std::thread::sleep(Duration::from_millis(200));
    let opened = unix_now_ns();
    let mut port = open_ahrs(&path);
    // Open but not read for 1.4 s (some 22 kB of lines): the kernel's
    // buffer fills, the device goes on with its schedule and drops what
    // does not fit.
    let written = dev.stats().ahrs_lines_written;
    std::thread::sleep(Duration::from_millis(1400));
    let stats = dev.stats();
    assert!(stats.ahrs_lines_written > written + 50);
    assert!(stats.ahrs_lines_dropped > dropped + 20, "{stats:?}");
    let late = capture_ahrs_from(&mut port, t0 + Duration::from_secs_f64(2.9));
    assert_eq!(late.counters.errors(), 0, "{:?}", late.counters);
    assert!(written_after(&dev, &late.samples, opened));
    // The buffered lines first, then a jump to the present.
    let jump = late
        .samples
        .windows(2)
        .map(|w| w[1].0.t.secs_since(w[0].0.t))
        .fold(0.0, f64::max);
    assert!(jump > 0.1, "{jump}");
    let played = dev.played();
    let offsets: Vec<f64> = played
        .iter()
        .map(|p| p.written_unix_ns as f64 * 1e-9 - p.device_t_s)
        .collect();
    let lo = offsets.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = offsets.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    // A writer blocked on the full buffer would slip by the whole 1.4 s;
    // allow for the machine's stalls.
    assert!(hi - lo < 0.3, "the schedule slipped by {} s", hi - lo);
}

#[test]
fn a_tracker_reset_and_silence_reach_the_client() {
    let _one_at_a_time = one_at_a_time();
    let dev = SimulatedDevices::start(
        short("visible", 3.0),
        once(vec![
            at(0.8, DeviceFault::TrackerSilent { duration_s: 0.5 }),
            at(1.8, DeviceFault::TrackerReset),
        ]),
    )
    .unwrap();
    let t0 = Instant::now();
    let mut client = connect(dev.tracker_addr());
    let cap = capture_tracker(&mut client, t0 + Duration::from_secs(3));
    assert_eq!(
        cap.end,
        End::Error(ErrorKind::ConnectionReset),
        "{:?}",
        cap.end
    );
    let reset = secs(t0, cap.end_at);
    assert!((1.7..2.1).contains(&reset), "reset at {reset} s");
    assert_eq!(cap.counters.errors(), 0);
    // Silent from 0.8 to 1.3 s, the connection open throughout.
    let gap = cap
        .reports
        .windows(2)
        .map(|w| (w[0].0.t.as_secs_f64(), w[1].0.t.secs_since(w[0].0.t)))
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    assert!(
        (0.78..0.8).contains(&gap.0) && (0.49..0.52).contains(&gap.1),
        "{gap:?}"
    );
    assert!(cap.reports.last().unwrap().0.t.as_secs_f64() > 1.7);
    // A new connection is served at once.
    let mut again = connect(dev.tracker_addr());
    let cap = capture_tracker(&mut again, Instant::now() + Duration::from_millis(300));
    assert!(cap.reports.len() >= 20, "{}", cap.reports.len());
    // Current reports, not a backlog (a report due just before the reset
    // may go out late on a loaded machine, on the new connection).
    assert!(cap.reports[0].0.t.as_secs_f64() >= 1.6);
    let stats = dev.stats();
    assert_eq!(
        (stats.tracker_connections_accepted, stats.faults_applied),
        (2, 2)
    );
}

#[test]
fn a_tracker_down_refuses_connections_then_listens_on_the_same_port() {
    let _one_at_a_time = one_at_a_time();
    let dev = SimulatedDevices::start(
        short("visible", 3.0),
        once(vec![at(0.8, DeviceFault::TrackerDown { duration_s: 0.8 })]),
    )
    .unwrap();
    let t0 = Instant::now();
    let addr = dev.tracker_addr();
    let mut client = connect(addr);
    let cap = capture_tracker(&mut client, t0 + Duration::from_secs(2));
    assert_eq!(cap.end, End::Eof);
    let closed = secs(t0, cap.end_at);
    assert!((0.7..1.1).contains(&closed), "closed at {closed} s");
    for t in [0.9, 1.2] {
        std::thread::sleep(Duration::from_secs_f64(t).saturating_sub(t0.elapsed()));
        let e = TcpStream::connect(addr).expect_err("connected while down");
        assert_eq!(e.kind(), ErrorKind::ConnectionRefused);
    }
    // Back at 1.6 s: retry as a client would.
    let mut back = loop {
        match TcpStream::connect(addr) {
            Ok(s) => break s,
            Err(e)
                if e.kind() == ErrorKind::ConnectionRefused && t0.elapsed().as_secs_f64() < 2.2 =>
            {
                std::thread::sleep(Duration::from_millis(10));
            }
            Err(e) => panic!("not listening again: {e}"),
        }
    };
    let back_at = t0.elapsed().as_secs_f64();
    assert!(back_at >= 1.5, "listening again at {back_at} s");
    back.set_read_timeout(Some(READ_TIMEOUT)).unwrap();
    let cap = capture_tracker(&mut back, t0 + Duration::from_secs_f64(2.5));
    assert!(cap.reports.len() >= 30, "{}", cap.reports.len());
    assert!(cap.reports[0].0.t.as_secs_f64() >= 1.6);
    assert_eq!(dev.tracker_addr(), addr);
}

#[test]
fn a_new_tracker_connection_replaces_the_old_one() {
    let _one_at_a_time = one_at_a_time();
    let dev = SimulatedDevices::start(short("visible", 2.0), once(Vec::new())).unwrap();
    let t0 = Instant::now();
    let mut a = connect(dev.tracker_addr());
    let first = capture_tracker(&mut a, t0 + Duration::from_millis(400));
    assert!(first.reports.len() >= 30);
    let mut b = connect(dev.tracker_addr());
    let replaced = Instant::now();
    let rest = capture_tracker(&mut a, t0 + Duration::from_secs(1));
    assert_eq!(rest.end, End::Eof);
    assert!(secs(replaced, rest.end_at) < 0.3);
    let cap = capture_tracker(&mut b, t0 + Duration::from_millis(1200));
    assert!(cap.reports.len() >= 50, "{}", cap.reports.len());
    assert_eq!(dev.stats().tracker_connections_accepted, 2);
}

#[test]
fn looping_keeps_device_time_increasing() {
    let _one_at_a_time = one_at_a_time();
    let dev = SimulatedDevices::start(
        short("visible", 1.0),
        DeviceOptions {
            looping: true,
            ..DeviceOptions::default()
        },
    )
    .unwrap();
    let t0 = Instant::now();
    let until = t0 + Duration::from_secs_f64(2.6);
    let addr = dev.tracker_addr();
    let tracker = std::thread::spawn(move || capture_tracker(&mut connect(addr), until));
    let cap = capture_ahrs(&dev.ahrs_path(), until);
    let tracker = tracker.join().unwrap();
    let sim = dev.simulation();
    let period = dev.loop_period_s();
    assert!((period - 1.0).abs() < 1e-3, "loop period {period}");
    let period_ns = (period * 1e9).round() as i64;
    assert_eq!(cap.counters.errors(), 0);
    assert!(cap.samples.len() >= 450, "{}", cap.samples.len());
    assert!(
        cap.samples
            .windows(2)
            .all(|w| w[1].0.t > w[0].0.t && w[1].0.t.secs_since(w[0].0.t) < 0.0055),
        "device time must run on across the loop"
    );
    assert!(cap.samples.last().unwrap().0.t.as_secs_f64() > 2.3);
    // Each line is the simulation's sample, the loop offset added.
    for (s, _) in &cap.samples {
        let k = s.t.0.div_euclid(period_ns);
        let i = index_of(&sim.ahrs, s.t.0 - k * period_ns, |a| a.t.0)
            .or_else(|| index_of(&sim.ahrs, s.t.0 - (k + 1) * period_ns, |a| a.t.0))
            .expect("a simulated sample");
        assert!(same_ahrs(s, &sim.ahrs[i]));
        let truth = dev.truth_at_device_time(s.t.as_secs_f64()).unwrap();
        assert!(
            (truth.reflector_n - sim.truth[i].reflector_n).norm() < 1e-6,
            "{s:?} {i} {truth:?} {:?} {period_ns} {:?}",
            sim.truth[i],
            &sim.ahrs[..2]
        );
    }
    // The tracker's last report of a pass is at 0.9821 s, the next pass
    // starts at 1.0021 s: a gap of two periods at each loop.
    assert!(
        tracker
            .reports
            .windows(2)
            .all(|w| w[1].0.t > w[0].0.t && w[1].0.t.secs_since(w[0].0.t) < 0.0201)
    );
    assert!(tracker.reports.last().unwrap().0.t.as_secs_f64() > 2.3);
    let played = dev.played();
    assert!(played.windows(2).all(|w| w[1].device_t_s > w[0].device_t_s));
    assert!(played.iter().any(|p| p.index == 0 && p.device_t_s > 1.9));
    assert!(dev.stats().ahrs_passes >= 2);
    assert!(!dev.finished());
}

#[test]
fn stop_is_prompt_and_leaves_nothing_behind() {
    let _one_at_a_time = one_at_a_time();
    let dir = scratch("stop");
    let link = dir.join("ahrs");
    let dev = SimulatedDevices::start(
        short("visible", 5.0),
        DeviceOptions {
            ahrs_link: Some(link.clone()),
            ..DeviceOptions::default()
        },
    )
    .unwrap();
    let addr = dev.tracker_addr();
    let _client = connect(addr);
    std::thread::sleep(Duration::from_millis(300));
    let t = Instant::now();
    dev.stop();
    let took = t.elapsed();
    eprintln!("stop took {took:?}");
    // Typically about 10 ms (the threads' poll interval); the bound allows
    // for a loaded machine's stalls.
    assert!(took < Duration::from_millis(300), "stop took {took:?}");
    assert!(std::fs::symlink_metadata(&link).is_err());
    assert_eq!(
        TcpStream::connect(addr).unwrap_err().kind(),
        ErrorKind::ConnectionRefused
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_link_over_a_regular_file_is_refused() {
    let _one_at_a_time = one_at_a_time();
    let dir = scratch("refuse");
    let file = dir.join("precious");
    std::fs::write(&file, "keep").unwrap();
    let e = SimulatedDevices::start(
        short("visible", 1.0),
        DeviceOptions {
            ahrs_link: Some(file.clone()),
            ..once(Vec::new())
        },
    )
    .unwrap_err();
    assert_eq!(e.kind(), ErrorKind::AlreadyExists);
    assert_eq!(std::fs::read_to_string(&file).unwrap(), "keep");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_config_sets_the_scenario_rates_and_loop() {
    let _one_at_a_time = one_at_a_time();
    let cfg = SimulatorConfig {
        scenario: "visible".into(),
        seed: 5,
        ahrs_rate_hz: Some(50.0),
        tracker_rate_hz: Some(20.0),
        tracker_latency_ms: 0.0,
        looping: false,
    };
    let dev = SimulatedDevices::from_config(&cfg, DeviceOptions::default()).unwrap();
    let t0 = Instant::now();
    assert!(!dev.looping());
    assert_eq!(dev.scenario().seed, 5);
    assert_eq!(dev.scenario().sensors.ahrs_rate_hz, 50.0);
    assert_eq!(dev.simulation().ahrs.len(), 3000);
    assert_eq!(dev.simulation().tracker.len(), 1199);
    let addr = dev.tracker_addr();
    let until = t0 + Duration::from_millis(600);
    let tracker = std::thread::spawn(move || capture_tracker(&mut connect(addr), until));
    let cap = capture_ahrs(&dev.ahrs_path(), until);
    let tracker = tracker.join().unwrap();
    let n = cap.samples.len();
    assert!((24..=35).contains(&n), "{n} AHRS lines in 0.6 s at 50 Hz");
    let n = tracker.reports.len();
    assert!((8..=15).contains(&n), "{n} tracker lines in 0.6 s at 20 Hz");
    dev.stop();
    let bad = SimulatorConfig {
        scenario: "nowhere".into(),
        ..cfg
    };
    let e = SimulatedDevices::from_config(&bad, DeviceOptions::default()).unwrap_err();
    assert!(e.contains("nowhere") && e.contains("demo"), "{e}");
}

#[test]
fn simulate_serve_announces_the_devices_and_ends_on_sigterm() {
    let _one_at_a_time = one_at_a_time();
    let dir = scratch("serve");
    let link = dir.join("ahrs");
    let mut child = Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .args(["simulate", "--serve", "--scenario", "visible"])
        .args(["--tracker-listen", "127.0.0.1:0", "--ahrs-link"])
        .arg(&link)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut stdout = BufReader::new(child.stdout.take().unwrap());
    let mut lines = Vec::new();
    for _ in 0..2 {
        let mut line = String::new();
        stdout.read_line(&mut line).unwrap();
        lines.push(line.trim_end().to_string());
    }
    let pts = lines[0]
        .strip_prefix("AHRS (text protocol) on ")
        .unwrap_or_else(|| panic!("{:?}", lines[0]));
    assert_eq!(
        pts,
        format!(
            "{} -> {}",
            std::fs::read_link(&link).unwrap().display(),
            link.display()
        )
    );
    let addr: SocketAddr = lines[1]
        .strip_prefix("tracker (text protocol) on ")
        .unwrap_or_else(|| panic!("{:?}", lines[1]))
        .parse()
        .unwrap();
    let mut rest = String::new();
    loop {
        let mut line = String::new();
        if stdout.read_line(&mut line).unwrap() == 0 || line.starts_with('(') {
            break;
        }
        rest.push_str(&line);
    }
    assert!(rest.contains(&format!("connect = \"{addr}\"")), "{rest}");
    assert!(
        rest.contains(&format!("device = \"{}\"", link.display())),
        "{rest}"
    );

    let cap = capture_tracker(
        &mut connect(addr),
        Instant::now() + Duration::from_millis(300),
    );
    assert!(cap.reports.len() >= 20);
    let cap = capture_ahrs(&link, Instant::now() + Duration::from_millis(300));
    assert!(cap.samples.len() >= 40);
    assert_eq!(cap.counters.errors(), 0);

    let kill = Command::new("sh")
        .args(["-c", &format!("kill -TERM {}", child.id())])
        .status()
        .unwrap();
    assert!(kill.success());
    let deadline = Instant::now() + Duration::from_secs(2);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("simulate --serve did not end on SIGTERM");
        }
        std::thread::sleep(Duration::from_millis(10));
    };
    assert!(status.success(), "{status:?}");
    assert!(std::fs::symlink_metadata(&link).is_err());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn simulate_serve_conflicts_with_out() {
    let _one_at_a_time = one_at_a_time();
    let out = Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .args(["simulate", "--serve", "--out", "/nonexistent/x"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let out = Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .args([
            "simulate",
            "--scenario",
            "demo",
            "--out",
            "/nonexistent/x",
            "--no-loop",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
}
