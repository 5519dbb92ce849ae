//! Latency of the live path (docs/performance.md, target (a)): an AHRS
//! line written to a pseudo-terminal master in one `write(2)`, until the
//! `recvfrom(2)` of the UDP datagram it produced returns, on loopback, for
//!
//! - `daemon`: the real `trackfuse run` (built in the bench profile),
//!   reading the pty slave, connected to a tracker served by this bench at
//!   100 Hz (the `visible` scenario: tracker mode, the full fusion),
//!   `output.rate_hz = 1000` (every sample makes a telegram), one
//!   [`Subscriber`];
//! - `daemon_authenticated`: a second daemon, the same but with
//!   `output.auth_key_file` (every telegram a `TFPA` with its HMAC, the
//!   subscriber checking it): the cost of authentication, which may add at
//!   most 10 % to the daemon's median;
//! - `relay`: a thread that reads another pty's slave (blocking, through
//!   serialport: a poll and a read) and sends each chunk in one UDP
//!   datagram, no processing. The floor: a pty hop, a wake-up, a read, a
//!   send, a UDP hop.
//!
//! The three streams run all the time at 200 Hz each, a quarter and half
//! a period apart (the scenario's samples, paced in real time; the two
//! daemons take turns going first); every iteration of any benchmark
//! writes one line to each and waits for each answer, so the three are
//! measured under the same load, interleaved, and every iteration
//! contributes one latency to each list. Criterion reports the timed lane
//! of each benchmark (means, pulled about by the scheduler's outliers); the
//! tables printed at the end (median, 99th percentile, over every
//! iteration of both benchmarks, warm-up included) are what the target is
//! judged on: the daemon may add at most 50 % to the relay's median.
//!
//! Two tables, because a pty `write(2)` wakes a kernel worker that often
//! preempts the writer inside the call (and then the reader runs too), so
//! part of the delivery, sometimes all of it, happens before the call
//! returns: timed from the return (the target's wording) that part is
//! missed; timed from the call it is included, with the call's own cost.
//!
//! ```text
//! cargo bench --bench latency -- --warm-up-time 2 --measurement-time 10
//! ```

#[path = "../tests/support/daemon.rs"]
#[allow(dead_code)]
mod daemon;

use std::io::{self, Read as _, Write as _};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::os::fd::AsRawFd;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use criterion::{Criterion, criterion_group, criterion_main};
use serialport::{SerialPort as _, TTYPort};

use daemon::{Daemon, free_udp_port};
use trackfuse::client::Subscriber;
use trackfuse::sim::scenario::{Scenario, Simulation};
use trackfuse_core::fused::Mode;
use trackfuse_core::samples::{AhrsSample, TrackerReport};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::ahrs_text::encode_ahrs_line;
use trackfuse_protocol::auth::AuthKey;
use trackfuse_protocol::line::MAX_LINE_LEN;
use trackfuse_protocol::tracker_text::LengthUnit;
use trackfuse_protocol::tracker_text::encode_tracker_line;

/// Long enough that a run with the usual settings never loops (it would
/// still work: device time runs on, the trajectory jumps back once).
const SCENARIO_S: f64 = 300.0;
/// How long to wait for an answer before counting a miss.
const ANSWER_TIMEOUT: Duration = Duration::from_millis(200);
/// A pause longer than this (criterion between benchmarks) makes the
/// daemon's AHRS stale (100 ms): drain what the timer sent meanwhile.
const PAUSE: Duration = Duration::from_millis(50);
/// Before measuring: this many consecutive tracker-mode telegrams.
const SETTLED_STEPS: usize = 400;

/// The samples, repeated with device time running on, and the start of
/// the real-time schedule they are played on (device time 0).
struct Feed {
    sim: Simulation,
    loop_ns: i64,
    start: Instant,
}

impl Feed {
    fn new() -> Self {
        let mut s = Scenario::by_name("visible", 1).unwrap();
        s.duration_s = SCENARIO_S;
        let sim = s.run();
        Self {
            sim,
            loop_ns: (SCENARIO_S * 1e9) as i64,
            start: Instant::now(),
        }
    }

    fn ahrs(&self, k: u64) -> AhrsSample {
        let n = self.sim.ahrs.len() as u64;
        let s = self.sim.ahrs[(k % n) as usize];
        AhrsSample {
            t: Timestamp(s.t.0 + (k / n) as i64 * self.loop_ns),
            ..s
        }
    }

    fn tracker(&self, j: u64) -> TrackerReport {
        let n = self.sim.tracker.len() as u64;
        let r = self.sim.tracker[(j % n) as usize];
        TrackerReport {
            t: Timestamp(r.t.0 + (j / n) as i64 * self.loop_ns),
            ..r
        }
    }

    /// When a device time is due.
    fn at(&self, t: Timestamp) -> Instant {
        self.start + Duration::from_nanos(t.0.max(0) as u64)
    }
}

fn sleep_until(deadline: Instant) {
    let now = Instant::now();
    if deadline > now {
        thread::sleep(deadline - now);
    }
}

/// One `write(2)` of the whole line to a pty master; when it returned,
/// and how long it took.
fn write_line(master: &TTYPort, line: &[u8]) -> (Instant, Duration) {
    let before = Instant::now();
    let n = nix::unistd::write(master.as_raw_fd(), line).expect("write to the pty master");
    let after = Instant::now();
    assert_eq!(n, line.len(), "a short write to the pty master");
    (after, after - before)
}

/// One measured round trip.
#[derive(Debug, Clone, Copy)]
struct Trip {
    /// From the return of the write to the return of the receive.
    latency: Duration,
    /// How long the write took. Often tens of microseconds: the pty hands
    /// the bytes on through a kernel worker, which (and then the reader it
    /// wakes) may run before the writer returns, so part of the delivery
    /// happens inside the write and the answer may already be waiting on
    /// its return.
    write: Duration,
}

/// The bare relay: pty slave -> UDP, one datagram per read.
struct Relay {
    master: TTYPort,
    rx: UdpSocket,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
    buf: [u8; 2048],
}

impl Relay {
    fn start() -> Self {
        let (master, mut slave) = TTYPort::pair().expect("a pty pair");
        // `pair` leaves the slave raw and blocking; reads poll up to this.
        slave.set_timeout(Duration::from_millis(100)).unwrap();
        let rx = UdpSocket::bind("127.0.0.1:0").unwrap();
        rx.set_read_timeout(Some(ANSWER_TIMEOUT)).unwrap();
        let tx = UdpSocket::bind("127.0.0.1:0").unwrap();
        tx.connect(rx.local_addr().unwrap()).unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = thread::Builder::new()
            .name("relay".into())
            .spawn(move || {
                let mut buf = [0u8; 4096];
                while !flag.load(Ordering::Relaxed) {
                    match slave.read(&mut buf) {
                        Ok(0) => break,
                        Ok(n) => {
                            let _ = tx.send(&buf[..n]);
                        }
                        Err(e) if e.kind() == io::ErrorKind::TimedOut => {}
                        Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                        Err(_) => break,
                    }
                }
            })
            .unwrap();
        Self {
            master,
            rx,
            stop,
            thread: Some(thread),
            buf: [0; 2048],
        }
    }

    /// Writes `line`, waits for the datagram that ends it.
    fn round_trip(&mut self, line: &[u8]) -> Option<Trip> {
        let (t0, write) = write_line(&self.master, line);
        loop {
            match self.rx.recv(&mut self.buf) {
                Ok(n) => {
                    let at = Instant::now();
                    if n > 0 && self.buf[n - 1] == b'\n' {
                        return Some(Trip {
                            latency: at - t0,
                            write,
                        });
                    }
                }
                Err(_) => return None,
            }
        }
    }

    fn drain(&mut self) {
        self.rx.set_nonblocking(true).unwrap();
        while self.rx.recv(&mut self.buf).is_ok() {}
        self.rx.set_nonblocking(false).unwrap();
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The tracker: a TCP server streaming the scenario's fixes on schedule.
struct Tracker {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl Tracker {
    fn start(feed: Arc<Feed>) -> Self {
        let listener = TcpListener::bind("127.0.0.1:0").unwrap();
        listener.set_nonblocking(true).unwrap();
        let addr = listener.local_addr().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = thread::Builder::new()
            .name("tracker".into())
            .spawn(move || {
                let mut client: Option<TcpStream> = None;
                let mut j = 0u64;
                while !flag.load(Ordering::Relaxed) {
                    if let Ok((s, _)) = listener.accept() {
                        s.set_nonblocking(false).unwrap();
                        s.set_nodelay(true).unwrap();
                        client = Some(s);
                    }
                    // Fixes whose time has passed (before the daemon
                    // connected, or a stall) are skipped, not sent in a
                    // burst.
                    let now = Instant::now();
                    while feed.at(feed.tracker(j).t) + Duration::from_millis(20) < now {
                        j += 1;
                    }
                    let r = feed.tracker(j);
                    let due = feed.at(r.t);
                    if due > now {
                        thread::sleep((due - now).min(Duration::from_millis(10)));
                        continue;
                    }
                    if let Some(s) = &mut client {
                        let mut buf = [0u8; MAX_LINE_LEN + 1];
                        let n = encode_tracker_line(&r, LengthUnit::Millimetre, false, &mut buf)
                            .unwrap();
                        if s.write_all(&buf[..n]).is_err() {
                            client = None;
                        }
                    }
                    j += 1;
                }
            })
            .unwrap();
        Self {
            addr,
            stop,
            thread: Some(thread),
        }
    }
}

impl Drop for Tracker {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The key of the authenticated lane, as its file holds it.
const KEY_HEX: &str = "3b7e5a1c9d2f4e6a8b0c1d2e3f405162738495a6b7c8d9eaf0b1c2d3e4f50617";

/// The daemon, its AHRS pty and one subscriber.
struct DaemonLane {
    master: TTYPort,
    sub: Subscriber,
    /// A matched telegram: the sample's device time and the telegram's
    /// time; later telegrams are expected at the same offset (the daemon's
    /// clock map keeps device intervals).
    anchor: Option<(i64, u64)>,
    modes: [u64; 3],
    stale_skipped: u64,
    daemon: Daemon,
    dir: PathBuf,
    _tracker: Tracker,
}

impl DaemonLane {
    /// With `authenticated`, the daemon has an `output.auth_key_file` and
    /// the subscriber its key.
    fn start(feed: Arc<Feed>, authenticated: bool) -> Self {
        let (master, slave) = TTYPort::pair().expect("a pty pair");
        let slave_path = PathBuf::from(slave.name().unwrap());
        // The daemon opens the slave itself.
        drop(slave);
        let tracker = Tracker::start(feed);
        let dir = std::env::temp_dir().join(format!(
            "trackfuse-bench-latency-{}-{}",
            std::process::id(),
            if authenticated { "auth" } else { "plain" }
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let scenario = Scenario::by_name("visible", 1).unwrap();
        let listen: SocketAddr = format!("127.0.0.1:{}", free_udp_port()).parse().unwrap();
        let mut config = format!(
            "{}connect = \"{}\"\nprotocol = \"text\"\nunit = \"mm\"\n\n[ahrs]\ndevice = \"{}\"\n\n[output]\nlisten = \"{}\"\nallow = [\"127.0.0.0/8\"]\nrate_hz = 1000.0\n",
            scenario.config_toml(),
            tracker.addr,
            slave_path.display(),
            listen
        );
        if authenticated {
            use std::os::unix::fs::PermissionsExt as _;
            let key = dir.join("auth.key");
            std::fs::write(&key, KEY_HEX).unwrap();
            std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
            config.push_str("auth_key_file = \"auth.key\"\n");
        }
        let daemon = Daemon::start(&dir, &config, listen);
        daemon.wait_for_log("AHRS device", Duration::from_secs(5));
        daemon.wait_for_log("connected", Duration::from_secs(5));
        // While the AHRS is silent the timer streams at rate_hz, so this
        // returns at once.
        let sub = if authenticated {
            let mut s = Subscriber::connect(listen, None)
                .unwrap()
                .with_auth_key(AuthKey::from_hex_text(KEY_HEX).unwrap());
            s.subscribe(Duration::from_secs(5)).expect("subscribed");
            s
        } else {
            daemon.subscribe()
        };
        Self {
            master,
            sub,
            anchor: None,
            modes: [0; 3],
            stale_skipped: 0,
            daemon,
            dir,
            _tracker: tracker,
        }
    }

    /// Writes the line of the sample at device time `device_ns`, waits for
    /// its telegram: the first one not flagged "AHRS stale" whose time is
    /// not older than the sample's expected time (less half a period:
    /// telegrams of earlier samples are skipped). The latency and the mode.
    fn round_trip(&mut self, line: &[u8], device_ns: i64) -> Option<(Trip, Mode)> {
        let expected = self
            .anchor
            .map(|(d, t)| (t as i64 + (device_ns - d) - 2_500_000) as u64);
        let (t0, write) = write_line(&self.master, line);
        let deadline = t0 + ANSWER_TIMEOUT;
        loop {
            let wait = deadline.saturating_duration_since(Instant::now());
            let r = self.sub.recv(wait).expect("the subscriber's socket")?;
            let t = r.telegram;
            if t.flags.ahrs_stale {
                self.stale_skipped += 1;
                continue;
            }
            if expected.is_some_and(|e| t.time_unix_ns < e) {
                continue;
            }
            self.anchor = Some((device_ns, t.time_unix_ns));
            self.modes[t.mode.code() as usize] += 1;
            let trip = Trip {
                latency: r.received_at - t0,
                write,
            };
            return Some((trip, t.mode));
        }
    }

    /// Reads what is queued. Bounded: while the AHRS is stale the timer
    /// streams at rate_hz, and what it sends later is flagged stale anyway.
    fn drain(&mut self) {
        let until = Instant::now() + Duration::from_millis(20);
        while Instant::now() < until {
            if !matches!(self.sub.recv(Duration::from_micros(1)), Ok(Some(_))) {
                break;
            }
        }
    }
}

impl Drop for DaemonLane {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

struct Rig {
    feed: Arc<Feed>,
    relay: Relay,
    daemon: DaemonLane,
    authenticated: DaemonLane,
    /// The next sample.
    k: u64,
    last_step: Instant,
    relay_trips: Vec<Trip>,
    daemon_trips: Vec<Trip>,
    authenticated_trips: Vec<Trip>,
    relay_misses: u64,
    daemon_misses: u64,
    authenticated_misses: u64,
}

/// One step's round trips: relay, daemon, authenticated daemon.
type Trips = (Option<Trip>, Option<(Trip, Mode)>, Option<(Trip, Mode)>);

impl Rig {
    fn start() -> Self {
        let feed = Arc::new(Feed::new());
        let relay = Relay::start();
        let daemon = DaemonLane::start(feed.clone(), false);
        let authenticated = DaemonLane::start(feed.clone(), true);
        let mut rig = Self {
            // The first step counts as after a pause.
            last_step: feed.start,
            feed,
            relay,
            daemon,
            authenticated,
            k: 0,
            relay_trips: Vec::with_capacity(1 << 16),
            daemon_trips: Vec::with_capacity(1 << 16),
            authenticated_trips: Vec::with_capacity(1 << 16),
            relay_misses: 0,
            daemon_misses: 0,
            authenticated_misses: 0,
        };
        rig.settle();
        rig
    }

    /// Plays until the daemon has been in tracker mode for a while.
    fn settle(&mut self) {
        let give_up = Instant::now() + Duration::from_secs(30);
        let mut run = 0;
        while run < SETTLED_STEPS {
            assert!(
                Instant::now() < give_up,
                "the daemons did not settle in tracker mode:\n{}\n{}",
                self.daemon.daemon.log().join("\n"),
                self.authenticated.daemon.log().join("\n")
            );
            match self.step() {
                (_, Some((_, Mode::Tracker)), Some((_, Mode::Tracker))) => run += 1,
                _ => run = 0,
            }
        }
        self.relay_trips.clear();
        self.daemon_trips.clear();
        self.authenticated_trips.clear();
        self.relay_misses = 0;
        self.daemon_misses = 0;
        self.authenticated_misses = 0;
        for lane in [&mut self.daemon, &mut self.authenticated] {
            lane.modes = [0; 3];
            lane.stale_skipped = 0;
        }
    }

    /// One sample to each lane: the daemons' at its due time and a
    /// quarter period later (taking turns, so neither is always the one
    /// on time, in step with the tracker's fixes), the relay's half a
    /// period later. Returns the three round trips.
    fn step(&mut self) -> Trips {
        let now = Instant::now();
        if now - self.last_step > PAUSE {
            // A pause (criterion between benchmarks): skip the samples
            // whose time has passed, as a device would have sent them to
            // nobody, and forget what came meanwhile. A shorter delay (this
            // thread descheduled) sends the sample late instead, as a
            // device's queue would.
            while self.feed.at(self.feed.ahrs(self.k).t) < now {
                self.k += 1;
            }
            self.relay.drain();
            self.daemon.drain();
            self.authenticated.drain();
        }
        let sample = self.feed.ahrs(self.k);
        self.k += 1;
        let mut buf = [0u8; MAX_LINE_LEN + 1];
        let n = encode_ahrs_line(&sample, true, &mut buf).unwrap();
        let line = &buf[..n];
        let due = self.feed.at(sample.t);

        let plain_first = self.k.is_multiple_of(2);
        let (mut d, mut a) = (None, None);
        for turn in 0..2 {
            sleep_until(due + Duration::from_micros(1250 * turn));
            let (lane, trips, misses, out) = if (turn == 0) == plain_first {
                (
                    &mut self.daemon,
                    &mut self.daemon_trips,
                    &mut self.daemon_misses,
                    &mut d,
                )
            } else {
                (
                    &mut self.authenticated,
                    &mut self.authenticated_trips,
                    &mut self.authenticated_misses,
                    &mut a,
                )
            };
            *out = lane.round_trip(line, sample.t.0);
            match *out {
                Some((trip, _)) => trips.push(trip),
                None => {
                    // Match afresh after the drain of the next step.
                    *misses += 1;
                    lane.anchor = None;
                    self.last_step = self.feed.start;
                }
            }
        }

        sleep_until(due + Duration::from_micros(2500));
        let r = self.relay.round_trip(line);
        match r {
            Some(trip) => self.relay_trips.push(trip),
            None => self.relay_misses += 1,
        }
        if d.is_some() && a.is_some() {
            self.last_step = Instant::now();
        }
        (r, d, a)
    }

    fn report(&self) {
        let from_return =
            |v: &[Trip]| -> Vec<u64> { v.iter().map(|t| t.latency.as_nanos() as u64).collect() };
        let from_call = |v: &[Trip]| -> Vec<u64> {
            v.iter()
                .map(|t| (t.write + t.latency).as_nanos() as u64)
                .collect()
        };
        let writes =
            |v: &[Trip]| -> Vec<u64> { v.iter().map(|t| t.write.as_nanos() as u64).collect() };
        println!();
        println!(
            "latency of an AHRS line, pty master -> UDP datagram received, loopback; the three lanes interleaved at 200 Hz each, over every iteration of every benchmark"
        );
        for (title, f) in [
            (
                "from the return of the write(2) (the target's measure)",
                &from_return as &dyn Fn(&[Trip]) -> Vec<u64>,
            ),
            (
                "from the call of the write(2) (includes the pty's own delivery work, often done while the writer is preempted in it)",
                &from_call,
            ),
        ] {
            let r = Stats::of(&f(&self.relay_trips));
            let d = Stats::of(&f(&self.daemon_trips));
            let a = Stats::of(&f(&self.authenticated_trips));
            println!("  {title}:");
            println!(
                "    {:<13} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9} {:>7}",
                "", "n", "min us", "median", "p90", "p99", "max", "missed"
            );
            for (name, s, missed) in [
                ("relay", &r, self.relay_misses),
                ("daemon", &d, self.daemon_misses),
                ("authenticated", &a, self.authenticated_misses),
            ] {
                println!(
                    "    {:<13} {:>7} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>7}",
                    name, s.n, s.min, s.median, s.p90, s.p99, s.max, missed
                );
            }
            println!(
                "    daemon / relay: median {:.2} (the daemon adds {:+.1} us; target <= 1.50), p99 {:.2}",
                d.median / r.median,
                d.median - r.median,
                d.p99 / r.p99
            );
            println!(
                "    authenticated / daemon: median {:.3} (authentication adds {:+.1} us; target <= 1.10), p99 {:.2}",
                a.median / d.median,
                a.median - d.median,
                a.p99 / d.p99
            );
        }
        let quick = |v: &[Trip]| {
            v.iter()
                .filter(|t| t.latency < Duration::from_micros(5))
                .count()
        };
        let (rw, dw) = (
            Stats::of(&writes(&self.relay_trips)),
            Stats::of(&writes(&self.daemon_trips)),
        );
        println!(
            "  the write(2) itself: median {:.1} us (relay's pty), {:.1} us (daemon's pty); answers already there on its return (under 5 us): relay {}, daemon {}",
            rw.median,
            dw.median,
            quick(&self.relay_trips),
            quick(&self.daemon_trips)
        );
        for (name, lane) in [
            ("daemon", &self.daemon),
            ("authenticated", &self.authenticated),
        ] {
            let m = lane.modes;
            println!(
                "  {name} telegrams matched: {} tracker mode, {} dead reckoning, {} invalid; {} stale-flagged (timer) skipped",
                m[1], m[2], m[0], lane.stale_skipped
            );
            let log = lane.daemon.log();
            let warnings: Vec<&String> = log.iter().filter(|l| l.contains("WARN")).collect();
            println!("  {name} warnings: {}", warnings.len());
            for w in warnings.iter().take(3) {
                println!("    {w}");
            }
            if let Some(line) = log.iter().rev().find(|l| l.contains("mode=")) {
                println!("  {name}'s last status line: {line}");
            }
        }
        let c = self.authenticated.sub.counters();
        println!(
            "  authenticated subscriber: {} telegrams, {} forged, {} replayed, {} foreign, {} malformed",
            c.telegrams, c.forged, c.replayed, c.foreign, c.other_malformed
        );
    }
}

/// Order statistics of a list of nanoseconds, in microseconds.
struct Stats {
    n: usize,
    min: f64,
    median: f64,
    p90: f64,
    p99: f64,
    max: f64,
}

impl Stats {
    fn of(ns: &[u64]) -> Self {
        let mut v = ns.to_vec();
        v.sort_unstable();
        if v.is_empty() {
            v.push(0);
        }
        let us = |x: u64| x as f64 * 1e-3;
        // Nearest rank.
        let q = |p: f64| us(v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1]);
        let median = if v.len() % 2 == 1 {
            us(v[v.len() / 2])
        } else {
            0.5 * (us(v[v.len() / 2 - 1]) + us(v[v.len() / 2]))
        };
        Self {
            n: ns.len(),
            min: us(v[0]),
            median,
            p90: q(0.90),
            p99: q(0.99),
            max: us(v[v.len() - 1]),
        }
    }
}

fn latency(c: &mut Criterion) {
    // Started on first use, so that a run filtering these benchmarks out
    // does not start a daemon.
    let mut rig: Option<Rig> = None;
    let mut group = c.benchmark_group("latency");
    group.sample_size(20);
    group.bench_function("relay", |b| {
        let rig = rig.get_or_insert_with(Rig::start);
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                total += rig.step().0.map_or(ANSWER_TIMEOUT, |t| t.latency);
            }
            total
        })
    });
    group.bench_function("daemon", |b| {
        let rig = rig.get_or_insert_with(Rig::start);
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                total += rig.step().1.map_or(ANSWER_TIMEOUT, |(t, _)| t.latency);
            }
            total
        })
    });
    group.bench_function("daemon_authenticated", |b| {
        let rig = rig.get_or_insert_with(Rig::start);
        b.iter_custom(|iters| {
            let mut total = Duration::ZERO;
            for _ in 0..iters {
                total += rig.step().2.map_or(ANSWER_TIMEOUT, |(t, _)| t.latency);
            }
            total
        })
    });
    group.finish();
    if let Some(rig) = &rig {
        rig.report();
    }
}

criterion_group! {
    name = benches;
    // Each iteration sleeps to a 200 Hz schedule: 10 s is ~2000 of them.
    config = Criterion::default()
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(10))
        .without_plots();
    targets = latency
}
criterion_main!(benches);
