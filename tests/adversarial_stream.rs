//! Nothing a slow consumer does stalls the telegram stream (issue 13): the
//! real daemon on simulated devices while every consumer it feeds is
//! blocked at once for 30 s, each in the way that really blocks it:
//!
//! - stderr: a pipe (shrunk to one page) that nobody reads from the start;
//! - the recorder and the capture recorder: their writer threads stopped
//!   with ptrace, as a writer stuck in `write(2)` on a dead disk is (on a
//!   machine that forbids a parent to trace its child the test says so
//!   and blocks the rest; the full-disk case in this file still covers
//!   the recorder there);
//! - MQTT: a broker on loopback that accepts, acknowledges the connection
//!   and then never reads (a plain `TcpListener` with a one-page receive
//!   buffer);
//! - the health endpoint: clients that connect and send nothing, opened
//!   all the time, and clients that send a request and never read the
//!   answer (a one-page receive buffer), while a scrape a second must
//!   still be answered.
//!
//! Judged on one subscriber's telegrams, every AHRS sample sent
//! (`rate_hz` above the AHRS rate): no gap by telegram time over two AHRS
//! periods (with the simulated +-2 % jitter, as `tests/daemon_soak.rs`),
//! the rate while blocked that of before, every telegram fresh at
//! reception. A stall of this shared machine shows as a reception gap of
//! tens of milliseconds (bounded at 250 ms, as the other daemon tests do);
//! a consumer blocking the daemon would show as its 30 s.
//!
//! Then the smaller cases of the issue, each with the real binary:
//! a full disk (RLIMIT_FSIZE, set on the running daemon with `prlimit`),
//! recordings kept across restarts and never written through a symlink,
//! a recording directory that cannot be made, a broker that accepts and
//! drops every connection, and check-config on the MQTT TLS files.

mod support;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{SocketAddr, TcpListener};
use std::os::fd::AsRawFd;
use std::os::unix::net::UnixStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use socket2::{Domain, Socket, Type};
use support::daemon::{Daemon, assert_sane, collect, config_for, loopback_listen};
use trackfuse::client::{Received, Subscriber};
use trackfuse::service::health::{Sample, parse_exposition};
use trackfuse::sim::devices::{DeviceFault, DeviceOptions, ScheduledFault, SimulatedDevices};
use trackfuse::sim::scenario::Scenario;

/// How long every consumer is blocked.
const BLOCKED: Duration = Duration::from_secs(30);
/// Stream before and after the block, for the comparison.
const BEFORE: Duration = Duration::from_secs(3);
const AFTER: Duration = Duration::from_secs(3);
/// A reception gap beyond this is the daemon, not the machine.
const MAX_RECEPTION_GAP_MS: f64 = 250.0;

/// The daemon with its stderr in a pipe that is read only when told.
struct PausedStderr {
    child: Child,
    lines: Arc<Mutex<Vec<String>>>,
    resume: Option<mpsc::Sender<()>>,
    reader: Option<thread::JoinHandle<()>>,
}

impl PausedStderr {
    /// Starts `trackfuse run` on `config`, reads its stderr until the
    /// "running" line, then stops reading; the pipe holds one page.
    fn start(dir: &Path, config: &str) -> Self {
        let path = dir.join("config.toml");
        std::fs::write(&path, config).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_trackfuse"))
            .args(["run", "--config"])
            .arg(&path)
            .env("TRACKFUSE_LOG", "info")
            .env_remove("JOURNAL_STREAM")
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        let pipe = child.stderr.take().unwrap();
        nix::fcntl::fcntl(pipe.as_raw_fd(), nix::fcntl::FcntlArg::F_SETPIPE_SZ(4096))
            .expect("F_SETPIPE_SZ");
        let lines = Arc::new(Mutex::new(Vec::new()));
        let (resume, resumed) = mpsc::channel::<()>();
        let reader = {
            let lines = lines.clone();
            thread::spawn(move || {
                let mut r = BufReader::new(pipe);
                let mut paused = false;
                let mut line = String::new();
                loop {
                    line.clear();
                    match r.read_line(&mut line) {
                        Ok(0) | Err(_) => return,
                        Ok(_) => {}
                    }
                    let running = line.contains("running:");
                    lines.lock().unwrap().push(line.trim_end().to_string());
                    if running && !paused {
                        paused = true;
                        // Nobody reads from here until told.
                        let _ = resumed.recv();
                    }
                }
            })
        };
        let d = Self {
            child,
            lines,
            resume: Some(resume),
            reader: Some(reader),
        };
        let deadline = Instant::now() + Duration::from_secs(10);
        while !d.log().iter().any(|l| l.contains("running:")) {
            assert!(Instant::now() < deadline, "no running line: {:?}", d.log());
            thread::sleep(Duration::from_millis(20));
        }
        d
    }

    fn log(&self) -> Vec<String> {
        self.lines.lock().unwrap().clone()
    }

    fn resume(&mut self) {
        drop(self.resume.take());
    }

    /// SIGTERM, the exit status, and the whole log.
    fn stop(mut self) -> (std::process::ExitStatus, Vec<String>) {
        self.resume();
        let _ = Command::new("kill")
            .args(["-TERM", &self.child.id().to_string()])
            .status();
        let deadline = Instant::now() + Duration::from_secs(5);
        let status = loop {
            if let Some(s) = self.child.try_wait().unwrap() {
                break s;
            }
            assert!(Instant::now() < deadline, "no exit within 5 s of SIGTERM");
            thread::sleep(Duration::from_millis(10));
        };
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
        (status, self.log())
    }
}

impl Drop for PausedStderr {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A listener whose accepted sockets have a one-page receive buffer.
fn small_buffer_listener() -> TcpListener {
    let s = Socket::new(Domain::IPV4, Type::STREAM, None).unwrap();
    s.set_recv_buffer_size(4096).unwrap();
    s.bind(&SocketAddr::from(([127, 0, 0, 1], 0)).into())
        .unwrap();
    s.listen(16).unwrap();
    let l: TcpListener = s.into();
    l.set_nonblocking(true).unwrap();
    l
}

/// An MQTT CONNACK, session not present, accepted.
const CONNACK: [u8; 4] = [0x20, 0x02, 0x00, 0x00];

/// A fake broker: accepts, reads the CONNECT, acknowledges it, then
/// either never reads again (`keep`) or closes at once. Counts
/// connections; stops when `stop` is set.
fn fake_broker(
    listener: TcpListener,
    keep: bool,
    stop: Arc<AtomicBool>,
) -> (Arc<AtomicUsize>, thread::JoinHandle<()>) {
    let accepted = Arc::new(AtomicUsize::new(0));
    let count = accepted.clone();
    let handle = thread::spawn(move || {
        let mut held = Vec::new();
        while !stop.load(Ordering::Relaxed) {
            match listener.accept() {
                Ok((mut s, _)) => {
                    count.fetch_add(1, Ordering::Relaxed);
                    s.set_nonblocking(false).unwrap();
                    s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
                    let mut connect = [0u8; 512];
                    if s.read(&mut connect).is_ok_and(|n| n > 0) {
                        let _ = s.write_all(&CONNACK);
                    }
                    if keep {
                        held.push(s);
                    }
                }
                Err(_) => thread::sleep(Duration::from_millis(10)),
            }
        }
    });
    (accepted, handle)
}

const GET: &[u8] = b"GET /metrics HTTP/1.1\r\nHost: localhost\r\n\r\n";

/// One scrape of the Unix socket: the status code and the samples.
fn scrape(path: &Path) -> (u16, Vec<Sample>) {
    let Ok(mut s) = UnixStream::connect(path) else {
        return (0, Vec::new());
    };
    s.set_read_timeout(Some(Duration::from_secs(3))).unwrap();
    if s.write_all(GET).is_err() {
        return (0, Vec::new());
    }
    let mut response = Vec::new();
    let _ = s.read_to_end(&mut response);
    let text = String::from_utf8_lossy(&response);
    let code = text.get(9..12).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = text.split_once("\r\n\r\n").map_or("", |(_, b)| b);
    (code, parse_exposition(body).unwrap_or_default())
}

fn value(samples: &[Sample], name: &str, labels: &[(&str, &str)]) -> f64 {
    samples
        .iter()
        .find(|s| s.name == name && labels.iter().all(|(k, v)| s.label(k) == Some(*v)))
        .map_or(f64::NAN, |s| s.value)
}

/// Largest gap by telegram time and by reception time, ms, and the rate.
struct StreamFigures {
    telegrams: usize,
    rate_hz: f64,
    max_gap_ms: f64,
    max_reception_gap_ms: f64,
    sequence_gaps: usize,
}

fn figures(t: &[Received]) -> StreamFigures {
    let gap = |f: fn(&Received) -> u64| {
        t.windows(2)
            .map(|w| f(&w[1]).saturating_sub(f(&w[0])) as f64 * 1e-6)
            .fold(0.0, f64::max)
    };
    let span_s = match (t.first(), t.last()) {
        (Some(a), Some(b)) => (b.received_at - a.received_at).as_secs_f64(),
        _ => f64::NAN,
    };
    StreamFigures {
        telegrams: t.len(),
        rate_hz: t.len().saturating_sub(1) as f64 / span_s,
        max_gap_ms: gap(|r| r.telegram.time_unix_ns),
        max_reception_gap_ms: gap(|r| r.received_unix_ns),
        sequence_gaps: t
            .windows(2)
            .filter(|w| w[1].telegram.sequence != w[0].telegram.sequence.wrapping_add(1))
            .count(),
    }
}

/// The session directories under a `[record] dir`, oldest first.
fn sessions(base: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(base)
        .map(|d| {
            d.flatten()
                .map(|e| e.path())
                .filter(|p| p.is_dir())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// Times (ns) of the rows of an A.csv or T.csv.
fn row_times(path: &Path) -> Vec<i64> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip_while(|l| l.starts_with('#'))
        .skip(1)
        .map(|l| {
            trackfuse_core::time::parse_seconds(l.split(',').next().unwrap())
                .unwrap_or_else(|e| panic!("{}: a torn row {l:?}: {e:?}", path.display()))
                .0
        })
        .collect()
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one daemon run, its phases in order: started with a watcher on the stream, every consumer blocked for 30 s, let go, judged; each phase needs the daemon, the watcher, the client threads and the scrapes of the ones before"
)]
fn every_slow_consumer_blocked_for_30_s_leaves_the_stream_unchanged() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("adversarial-stream");
    let mut scenario = Scenario::by_name("visible", 13).unwrap();
    let total = BEFORE + BLOCKED + AFTER + Duration::from_secs(2);
    scenario.duration_s = total.as_secs_f64() + 2.0;
    scenario.occlusions.clear();
    // A warning a second from the start (bad AHRS lines), so that the
    // unread pipe fills early and stays full.
    let faults = (1..(scenario.duration_s as usize))
        .map(|i| ScheduledFault {
            at_s: i as f64 + 0.5,
            fault: DeviceFault::AhrsGarbage { bytes: 120 },
        })
        .collect();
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
    let period_s = 1.0 / scenario.sensors.ahrs_rate_hz;
    let broker = small_buffer_listener();
    let broker_addr = broker.local_addr().unwrap();
    let stop_broker = Arc::new(AtomicBool::new(false));
    let (broker_connections, broker_thread) = fake_broker(broker, true, stop_broker.clone());
    let socket = dir.join("health.sock");
    let record = dir.join("rec");
    let listen = loopback_listen();
    let extra = format!(
        "rate_hz = 1000.0\n\n[record]\ndir = \"{}\"\nraw = true\n\n[health]\nsocket = \"{}\"\n\n[mqtt]\nbroker = \"{broker_addr}\"\nmanufacturer = \"acme\"\nserial_number = \"agv-13\"\nmap_id = \"hall\"\nrate_hz = 100\n",
        record.display(),
        socket.display()
    );
    let mut daemon = PausedStderr::start(&dir, &config_for(&scenario, &devices, listen, &extra));
    let pid = daemon.child.id();
    let mut sub = Subscriber::connect(listen, None).unwrap();
    sub.subscribe(Duration::from_secs(5)).expect("subscribed");
    let started = Instant::now();
    let watcher = thread::spawn(move || {
        let t = collect(&mut sub, BEFORE + BLOCKED + AFTER);
        (t, *sub.counters())
    });
    thread::sleep(BEFORE);

    // Every consumer blocked (stderr already is, since "running").
    let block_start = Instant::now();
    let frozen = support::freeze::freeze(pid, &["trackfuse-record", "trackfuse-capture"])
        .inspect_err(|why| {
            println!(
                "NOTE: the recorder and capture threads are not stopped on this machine ({why}); \
                 the other consumers are blocked as usual"
            )
        })
        .ok();
    let recorders_frozen = frozen.is_some();
    let stop_clients = Arc::new(AtomicBool::new(false));
    let idle_opened = Arc::new(AtomicUsize::new(0));
    let idle = {
        let (stop, opened, socket) = (stop_clients.clone(), idle_opened.clone(), socket.clone());
        thread::spawn(move || {
            // Connect and say nothing, one every 25 ms, each held 3 s.
            let mut held: Vec<(Instant, UnixStream)> = Vec::new();
            while !stop.load(Ordering::Relaxed) {
                if let Ok(s) = UnixStream::connect(&socket) {
                    held.push((Instant::now(), s));
                    opened.fetch_add(1, Ordering::Relaxed);
                }
                held.retain(|(at, _)| at.elapsed() < Duration::from_secs(3));
                thread::sleep(Duration::from_millis(25));
            }
        })
    };
    // Ask and never read: a one-page receive buffer the 8 KiB answer
    // cannot pass.
    let deaf: Vec<Socket> = (0..4)
        .map(|_| {
            let s = Socket::new(Domain::UNIX, Type::STREAM, None).unwrap();
            s.set_recv_buffer_size(4096).unwrap();
            s.connect(&socket2::SockAddr::unix(&socket).unwrap())
                .unwrap();
            let _ = (&s).write_all(GET);
            s
        })
        .collect();
    // A client that subscribes and unsubscribes as fast as it can: two
    // log lines a cycle (joined, left), far more than the log queue holds
    // while stderr is not read.
    let churned = Arc::new(AtomicUsize::new(0));
    let churn = {
        let (stop, churned) = (stop_clients.clone(), churned.clone());
        thread::spawn(move || {
            while !stop.load(Ordering::Relaxed) {
                let Ok(mut s) = Subscriber::connect(listen, None) else {
                    continue;
                };
                if s.subscribe(Duration::from_secs(1)).is_ok() {
                    churned.fetch_add(1, Ordering::Relaxed);
                }
                let _ = s.unsubscribe();
            }
        })
    };
    let mut scrapes = Vec::new();
    while block_start.elapsed() < BLOCKED {
        let t = Instant::now();
        let (code, samples) = scrape(&socket);
        scrapes.push((code, t.elapsed(), samples));
        thread::sleep(Duration::from_secs(1).saturating_sub(t.elapsed()));
    }
    let during = scrapes.last().map(|s| s.2.clone()).unwrap_or_default();
    // Let go.
    drop(frozen);
    daemon.resume();
    stop_clients.store(true, Ordering::Relaxed);
    idle.join().unwrap();
    churn.join().unwrap();
    drop(deaf);
    let blocked_for = block_start.elapsed();

    let (telegrams, counters) = watcher.join().unwrap();
    thread::sleep(Duration::from_millis(1500));
    let (code, after) = scrape(&socket);
    assert_eq!(code, 200);
    stop_broker.store(true, Ordering::Relaxed);
    let (status, log) = daemon.stop();
    broker_thread.join().unwrap();
    devices.stop();

    // The stream: before, while blocked, after.
    let at = |r: &Received| r.received_at.duration_since(started);
    let window = |from: Duration, to: Duration| -> Vec<Received> {
        telegrams
            .iter()
            .filter(|r| at(r) >= from && at(r) < to)
            .copied()
            .collect()
    };
    let before = figures(&window(Duration::from_millis(500), BEFORE));
    let blocked = figures(&window(BEFORE, BEFORE + BLOCKED));
    let whole = figures(&telegrams);
    let ok_scrapes = scrapes.iter().filter(|s| s.0 == 200).count();
    let slowest_scrape = scrapes.iter().map(|s| s.1).max().unwrap_or_default();
    let dropped = |s: &[Sample], reason| value(s, "trackfuse_dropped_total", &[("reason", reason)]);
    println!(
        "blocked {:.1} s: stderr unread, recorder and capture threads {}, broker not reading ({} connection(s)), {} idle health clients and 4 that never read, {} subscribe-unsubscribe cycles",
        blocked_for.as_secs_f64(),
        if recorders_frozen {
            "stopped"
        } else {
            "NOT stopped (no ptrace here)"
        },
        broker_connections.load(Ordering::Relaxed),
        idle_opened.load(Ordering::Relaxed),
        churned.load(Ordering::Relaxed)
    );
    for (name, f) in [
        ("before", &before),
        ("blocked", &blocked),
        ("whole run", &whole),
    ] {
        println!(
            "  {name}: {} telegrams, {:.1}/s, largest gap by telegram time {:.2} ms, by reception {:.1} ms, {} sequence gaps",
            f.telegrams, f.rate_hz, f.max_gap_ms, f.max_reception_gap_ms, f.sequence_gaps
        );
    }
    println!(
        "  scrapes while blocked: {ok_scrapes} of {} answered 200, slowest {:.1} ms; log lines dropped {} (while blocked), {} (at the end); recorder rows dropped (channel full) {}; MQTT visualization dropped {}",
        scrapes.len(),
        slowest_scrape.as_secs_f64() * 1e3,
        dropped(&during, "log_line"),
        dropped(&after, "log_line"),
        dropped(&after, "recorder_full"),
        value(&after, "trackfuse_mqtt_dropped_total", &[]),
    );
    let client_side = counters;
    assert!(status.success(), "{status:?}\n{}", log.join("\n"));
    assert_sane(&telegrams, Duration::from_millis(500));
    assert_eq!(client_side.crc_errors + client_side.other_malformed, 0);
    // At most one sample missing anywhere: two periods with the jitter at
    // both ends, plus the clock mapping (tests/daemon_soak.rs).
    let max_gap = 2.0 * period_s * 1e3 * 1.02 + 0.05;
    assert!(
        whole.max_gap_ms <= max_gap,
        "gap {} ms > {max_gap}",
        whole.max_gap_ms
    );
    assert_eq!(whole.sequence_gaps, 0);
    assert!(
        whole.max_reception_gap_ms < MAX_RECEPTION_GAP_MS,
        "{}",
        whole.max_reception_gap_ms
    );
    // The rate while blocked is the rate before, and the AHRS's.
    assert!(
        (blocked.rate_hz - before.rate_hz).abs() < 0.02 * before.rate_hz,
        "{} vs {}",
        blocked.rate_hz,
        before.rate_hz
    );
    assert!(blocked.rate_hz > 0.97 * scenario.sensors.ahrs_rate_hz);
    // Every scrape answered while idle clients came and went.
    assert_eq!(
        ok_scrapes,
        scrapes.len(),
        "{:?}",
        scrapes.iter().map(|s| s.0).collect::<Vec<_>>()
    );
    // What could not go out was counted, and said once stderr drained.
    assert!(dropped(&during, "log_line") > 0.0);
    assert!(
        log.iter()
            .any(|l| l.contains("log line(s) dropped: stderr was not keeping up")),
        "{}",
        log.join("\n")
    );
    assert!(!recorders_frozen || dropped(&after, "recorder_full") > 0.0);
    assert_eq!(
        value(&after, "trackfuse_record_ok", &[("recorder", "fused")]),
        1.0
    );
    assert!(broker_connections.load(Ordering::Relaxed) >= 1);
    // The recorder went on after its thread was let go.
    let session = sessions(&record).pop().expect("a session directory");
    let a = row_times(&session.join("A.csv"));
    let last_s = (*a.last().unwrap() as f64 - a[0] as f64) * 1e-9;
    println!("  A.csv: {} rows over {last_s:.1} s", a.len());
    assert!(last_s > (BEFORE + BLOCKED).as_secs_f64(), "{last_s}");
}

/// `prlimit --pid PID --fsize=SOFT:` (the soft limit only; util-linux).
fn set_file_size_limit(pid: u32, soft: &str) {
    let out = Command::new("prlimit")
        .args(["--pid", &pid.to_string(), &format!("--fsize={soft}:")])
        .output()
        .expect("prlimit (util-linux) runs");
    assert!(out.status.success(), "prlimit: {out:?}");
}

fn file_len(p: &Path) -> u64 {
    std::fs::metadata(p).map_or(0, |m| m.len())
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one recording through a file-size limit set and lifted, then a restart into the same directory; each step works on the session directory, the scrapes and the files the step before left"
)]
fn a_full_disk_is_counted_and_the_recording_resumes_and_keeps_every_row() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("adversarial-disk-full");
    let base = dir.join("rec");
    // A recording from an earlier start, and a victim a symlink points at
    // from where this start's session directory will be named.
    let old = base.join("20000101T000000Z");
    std::fs::create_dir_all(&old).unwrap();
    std::fs::write(old.join("A.csv"), "# an old recording\n").unwrap();
    let victim = dir.join("victim");
    std::fs::create_dir_all(&victim).unwrap();
    let now = std::time::SystemTime::now();
    for s in 0..8 {
        let name = trackfuse::service::recording::session_name(now + Duration::from_secs(s));
        std::os::unix::fs::symlink(&victim, base.join(name)).unwrap();
    }
    let mut scenario = Scenario::by_name("visible", 14).unwrap();
    scenario.duration_s = 14.0;
    scenario.occlusions.clear();
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = loopback_listen();
    let socket = dir.join("health.sock");
    let extra = format!(
        "rate_hz = 1000.0\n\n[record]\ndir = \"{}\"\nraw = true\n\n[health]\nsocket = \"{}\"\n",
        base.display(),
        socket.display()
    );
    let daemon = Daemon::start(
        &dir,
        &config_for(&scenario, &devices, listen, &extra),
        listen,
    );
    daemon.wait_for_log("recording into", Duration::from_secs(3));
    let mut sub = daemon.subscribe();
    let watcher = thread::spawn(move || collect(&mut sub, Duration::from_secs(10)));
    thread::sleep(Duration::from_secs(2));
    let session = sessions(&base)
        .into_iter()
        .find(|p| !p.is_symlink() && *p != old)
        .expect("this start's session");
    println!("session directory {}", session.display());
    assert!(
        session
            .file_name()
            .unwrap()
            .to_str()
            .unwrap()
            .ends_with("Z-2"),
        "the name taken by a symlink is not followed: {}",
        session.display()
    );
    // No file a write may grow past: A.csv's next flush is cut short, the
    // captures (larger) fail at once; EFBIG, as ENOSPC would be.
    let limit = file_len(&session.join("A.csv")) + 4096;
    set_file_size_limit(daemon.pid(), &limit.to_string());
    let limited_at = Instant::now();
    daemon.wait_for_log("recording: cannot write", Duration::from_secs(3));
    daemon.wait_for_log("device capture: cannot write", Duration::from_secs(3));
    thread::sleep(Duration::from_secs(3));
    let (_, full) = scrape(&socket);
    let lengths: Vec<u64> = ["A.csv", "ahrs.cap"]
        .iter()
        .map(|f| file_len(&session.join(f)))
        .collect();
    set_file_size_limit(daemon.pid(), "unlimited");
    let freed_at = Instant::now();
    daemon.wait_for_log("recording: writing again after", Duration::from_secs(3));
    let resumed_after = freed_at.elapsed();
    daemon.wait_for_log(
        "device capture: writing again after",
        Duration::from_secs(3),
    );
    let telegrams = watcher.join().unwrap();
    let (_, after) = scrape(&socket);
    let log = daemon.log();
    let (status, _) = daemon.stop();
    devices.stop();

    let f = figures(&telegrams);
    let ok = |s: &[Sample], r| value(s, "trackfuse_record_ok", &[("recorder", r)]);
    let errors =
        |s: &[Sample], r| value(s, "trackfuse_record_write_errors_total", &[("recorder", r)]);
    let lost = |s: &[Sample], r| value(s, "trackfuse_dropped_total", &[("reason", r)]);
    let a = row_times(&session.join("A.csv"));
    let largest_row_gap_ms = a
        .windows(2)
        .map(|w| (w[1] - w[0]) as f64 * 1e-6)
        .fold(0.0, f64::max);
    println!(
        "file-size limit {limit} bytes for {:.1} s: files stayed at {lengths:?} bytes (A.csv, ahrs.cap); record_ok fused/raw {}/{} while full, {}/{} after; write errors {}/{}; rows lost {}/{}; resumed {:.2} s after the limit was lifted",
        (freed_at - limited_at).as_secs_f64(),
        ok(&full, "fused"),
        ok(&full, "raw"),
        ok(&after, "fused"),
        ok(&after, "raw"),
        errors(&after, "fused"),
        errors(&after, "raw"),
        lost(&after, "recorder_write_failed"),
        lost(&after, "capture_write_failed"),
        resumed_after.as_secs_f64()
    );
    println!(
        "A.csv: {} rows, largest gap between rows {largest_row_gap_ms:.2} ms; stream meanwhile: {} telegrams, largest gap {:.2} ms by telegram time, {:.1} ms by reception",
        a.len(),
        f.telegrams,
        f.max_gap_ms,
        f.max_reception_gap_ms
    );
    assert!(status.success(), "{status:?}\n{}", log.join("\n"));
    assert_eq!((ok(&full, "fused"), ok(&full, "raw")), (0.0, 0.0));
    assert_eq!((ok(&after, "fused"), ok(&after, "raw")), (1.0, 1.0));
    assert!(errors(&after, "fused") >= 1.0 && errors(&after, "raw") >= 1.0);
    assert!(lengths[0] <= limit, "{lengths:?}");
    // Nothing lost: 3 s of rows fit the buffer and went out on resuming,
    // in order, whole (row_times parses every row).
    assert_eq!(lost(&after, "recorder_write_failed"), 0.0);
    assert!(a.windows(2).all(|w| w[1] > w[0]));
    let period_ms = 1e3 / scenario.sensors.ahrs_rate_hz;
    assert!(
        largest_row_gap_ms < 2.0 * period_ms * 1.02 + 0.05,
        "{largest_row_gap_ms}"
    );
    assert!(
        resumed_after < Duration::from_millis(2500),
        "{resumed_after:?}"
    );
    // The stream did not notice.
    assert_sane(&telegrams, Duration::from_millis(500));
    assert!(
        f.max_gap_ms <= 2.0 * period_ms * 1.02 + 0.05,
        "{}",
        f.max_gap_ms
    );
    assert!(f.max_reception_gap_ms < MAX_RECEPTION_GAP_MS);
    // The old recording and the symlinks' target are as they were.
    assert_eq!(
        std::fs::read_to_string(old.join("A.csv")).unwrap(),
        "# an old recording\n"
    );
    assert_eq!(std::fs::read_dir(&victim).unwrap().count(), 0);
    // The capture reads back whole.
    let cap = trackfuse::files::capture::read_capture_file(&session.join("ahrs.cap"))
        .expect("the capture parses");
    println!("ahrs.cap: {} records", cap.records.len());

    // A restart records into a new directory and leaves this one alone.
    let before_restart: Vec<(PathBuf, Vec<u8>)> = ["A.csv", "T.csv", "ahrs.cap", "tracker.cap"]
        .iter()
        .map(|f| (session.join(f), std::fs::read(session.join(f)).unwrap()))
        .collect();
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = loopback_listen();
    let daemon = Daemon::start(
        &dir,
        &config_for(&scenario, &devices, listen, &extra),
        listen,
    );
    daemon.wait_for_log("recording into", Duration::from_secs(3));
    thread::sleep(Duration::from_millis(1500));
    let (status, _) = daemon.stop();
    devices.stop();
    assert!(status.success());
    for (path, bytes) in &before_restart {
        assert_eq!(
            &std::fs::read(path).unwrap(),
            bytes,
            "{} changed",
            path.display()
        );
    }
    let all: Vec<PathBuf> = sessions(&base)
        .into_iter()
        .filter(|p| !p.is_symlink())
        .collect();
    println!("after the restart: {all:?}");
    assert_eq!(all.len(), 3, "{all:?}");
    assert!(row_times(&all.last().unwrap().join("A.csv")).len() > 100);
}

#[test]
fn a_recording_directory_that_cannot_be_made_is_a_warning_not_a_stop() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("adversarial-no-record-dir");
    // Under a regular file: ENOTDIR, for root too.
    std::fs::write(dir.join("file"), "").unwrap();
    let mut scenario = Scenario::by_name("visible", 15).unwrap();
    scenario.duration_s = 8.0;
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = loopback_listen();
    let socket = dir.join("health.sock");
    let extra = format!(
        "rate_hz = 100.0\n\n[record]\ndir = \"{}\"\nraw = true\n\n[health]\nsocket = \"{}\"\n",
        dir.join("file/rec").display(),
        socket.display()
    );
    let daemon = Daemon::start(
        &dir,
        &config_for(&scenario, &devices, listen, &extra),
        listen,
    );
    daemon.wait_for_log("recording: cannot record into", Duration::from_secs(3));
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, Duration::from_secs(2));
    let (code, s) = scrape(&socket);
    let (status, _) = daemon.stop();
    devices.stop();
    println!(
        "{} telegrams in 2 s without a recording; record_ok fused {} raw {}",
        telegrams.len(),
        value(&s, "trackfuse_record_ok", &[("recorder", "fused")]),
        value(&s, "trackfuse_record_ok", &[("recorder", "raw")])
    );
    assert!(status.success());
    assert_eq!(code, 200);
    assert!(telegrams.len() > 180, "{}", telegrams.len());
    assert_eq!(
        value(&s, "trackfuse_record_ok", &[("recorder", "fused")]),
        0.0
    );
    assert_eq!(
        value(&s, "trackfuse_record_ok", &[("recorder", "raw")]),
        0.0
    );
}

#[test]
fn a_broker_that_accepts_and_drops_gets_a_growing_backoff_and_few_log_lines() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("adversarial-flapping-broker");
    let listener = small_buffer_listener();
    let addr = listener.local_addr().unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let (connections, broker) = fake_broker(listener, false, stop.clone());
    let listen = loopback_listen();
    let config = format!(
        "[site]\nlatitude_deg = 48.1\n[alignment]\nc_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n[tracker]\nconnect = \"127.0.0.1:9\"\n[ahrs]\ndevice = \"{}\"\n[output]\nlisten = \"{listen}\"\n[mqtt]\nbroker = \"{addr}\"\nmanufacturer = \"acme\"\nserial_number = \"agv-13\"\nmap_id = \"hall\"\n",
        dir.join("no-such-device").display()
    );
    let window = Duration::from_secs(8);
    let daemon = Daemon::start(&dir, &config, listen);
    let t0 = Instant::now();
    thread::sleep(window);
    let n = connections.load(Ordering::Relaxed);
    let log = daemon.log();
    let (status, _) = daemon.stop();
    stop.store(true, Ordering::Relaxed);
    broker.join().unwrap();
    let mqtt_lines: Vec<&String> = log.iter().filter(|l| l.contains("MQTT")).collect();
    println!(
        "{n} connections in {:.1} s, {} MQTT log lines: {mqtt_lines:#?}",
        t0.elapsed().as_secs_f64(),
        mqtt_lines.len()
    );
    assert!(status.success());
    // Delays from 50-100 ms doubling to 1-2 s: at most 13 connections in
    // 8 s (a reset at every CONNACK gave 80 or more).
    assert!((3..=14).contains(&n), "{n} connections");
    assert!(mqtt_lines.len() <= 4, "{mqtt_lines:#?}");
}

/// A config that check-config accepts, with `mqtt` as its [mqtt] table.
fn config_with_mqtt(dir: &Path, mqtt: &str) -> PathBuf {
    let base = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("config/trackfuse.toml"),
    )
    .unwrap();
    let path = dir.join("trackfuse.toml");
    std::fs::write(&path, format!("{base}\n[mqtt]\nmanufacturer = \"acme\"\nserial_number = \"agv-1\"\nmap_id = \"hall\"\n{mqtt}")).unwrap();
    path
}

fn check_config(path: &Path) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .arg("check-config")
        .arg(path)
        .output()
        .unwrap()
}

#[test]
fn check_config_loads_the_mqtt_tls_files_and_warns_of_a_password_in_clear() {
    let dir = support::scratch("adversarial-check-config");
    let ca = dir.join("ca.pem");
    std::fs::write(
        &ca,
        "-----BEGIN CERTIFICATE-----\nbm90IGEgY2VydGlmaWNhdGU=\n-----END CERTIFICATE-----\n",
    )
    .unwrap();
    let path = config_with_mqtt(&dir, &format!("tls_ca = \"{}\"\n", ca.display()));
    let line = std::fs::read_to_string(&path).unwrap().lines().count();
    let out = check_config(&path);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!("a CA that is not a certificate: {stderr}");
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    assert!(
        stderr.contains(&format!("{}:{line}:10: mqtt.tls_ca:", path.display())),
        "{stderr}"
    );
    // The daemon refuses it the same way (run validates as check-config).
    let run = Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .args(["run", "--config"])
        .arg(&path)
        .output()
        .unwrap();
    assert_eq!(run.status.code(), Some(2), "{run:?}");

    // A real CA passes.
    let cert = rcgen::generate_simple_self_signed(vec!["localhost".to_string()]).unwrap();
    std::fs::write(&ca, cert.cert.pem()).unwrap();
    let out = check_config(&path);
    assert!(out.status.success(), "{out:?}");
    assert!(out.stderr.is_empty(), "{out:?}");

    // A password without TLS: accepted, with a warning at its key.
    let pw = dir.join("pw");
    std::fs::write(&pw, "secret\n").unwrap();
    std::fs::set_permissions(&pw, std::os::unix::fs::PermissionsExt::from_mode(0o600)).unwrap();
    let path = config_with_mqtt(
        &dir,
        &format!("username = \"agv\"\npassword_file = \"{}\"\n", pw.display()),
    );
    let line = std::fs::read_to_string(&path).unwrap().lines().count();
    let out = check_config(&path);
    let stderr = String::from_utf8_lossy(&out.stderr);
    println!("a password in clear: {stderr}");
    assert!(out.status.success(), "{out:?}");
    assert!(
        stderr.contains(&format!(
            "warning: {}:{line}:17: mqtt.password_file: the password goes to the broker in clear",
            path.display()
        )),
        "{stderr}"
    );
}
