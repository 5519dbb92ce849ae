//! Simulated devices that speak the real protocols over real transports: an
//! AHRS writing `text` lines to a pseudo-terminal and a laser tracker
//! serving `text` lines on a TCP port, both played in real time from a
//! [`Scenario`]'s recording, with its occlusions, optional looping and
//! scheduled faults (`docs/simulator.md`).
//!
//! The simulator is not the product: it runs on two plain threads of its
//! own (never the daemon's runtime), each of which sleeps to the next
//! sample's deadline and checks a stop flag at least every
//! [`POLL_INTERVAL`], so [`SimulatedDevices::stop`] returns within a few
//! tens of milliseconds. Nothing blocks: the pty master is written only
//! when `poll` says it can take data, and the TCP client is nonblocking, so
//! a reader that does not read makes lines drop (and be counted) rather than
//! the schedule stall.

use std::fs;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use serialport::{ClearBuffer, SerialPort, TTYPort};
use socket2::{Domain, Protocol, SockRef, Socket, Type};

use nalgebra::Matrix3;

use super::scenario::{SCENARIOS, Scenario, SensorSpec, Simulation, Truth};
use crate::config::SimulatorConfig;
use trackfuse_core::rng::Rng;
use trackfuse_core::samples::{AhrsSample, TrackerReport};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::device::{AhrsEncoder, MAX_DEVICE_FRAME};
use trackfuse_protocol::device::{AhrsProtocol, TrackerProtocol};
use trackfuse_protocol::emscon::{EmsconServer, MeasValue, MultiMeasHeader};
use trackfuse_protocol::line::MAX_LINE_LEN;
use trackfuse_protocol::tracker_text::LengthUnit;
use trackfuse_protocol::tracker_text::encode_tracker_line;
use trackfuse_protocol::xsens::SAMPLE_TIME_FINE_HZ;

/// The longest the device threads sleep between looks at the stop flag
/// (and, for the tracker, at its listening socket).
pub const POLL_INTERVAL: Duration = Duration::from_millis(10);

/// How many [`PlayedSample`]s and [`SentReport`]s a looping run keeps (the
/// most recent ones).
pub const PLAYED_RING: usize = 100_000;

/// How long after the last reader closed the pty the AHRS checks that the
/// slave can be opened again (see [`Pty::probe`]).
const PROBE_DELAY: Duration = Duration::from_millis(200);

/// A retry interval for re-creating a pty or re-binding the tracker port.
const RETRY_NS: i64 = 100_000_000;

/// How the simulated devices are exposed.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceOptions {
    /// Where the tracker listens (port 0: an ephemeral port, see
    /// [`SimulatedDevices::tracker_addr`]).
    pub tracker_listen: SocketAddr,
    /// A symbolic link kept pointing at the current pty slave; replaced
    /// atomically (a temporary link renamed over it) whenever the pty is
    /// recreated, and removed on stop. A path that exists and is not a
    /// symbolic link is refused.
    pub ahrs_link: Option<PathBuf>,
    /// Play the scenario again when it ends, device time running on.
    pub looping: bool,
    /// Faults to inject, at device time since the start.
    pub faults: Vec<ScheduledFault>,
    /// The tracker's length unit on the wire.
    pub tracker_unit: LengthUnit,
    /// The tracker's protocol on the socket.
    pub tracker_protocol: TrackerProtocol,
    /// The AHRS's protocol on the pty.
    pub ahrs_protocol: AhrsProtocol,
    /// How the simulated AHRS is mounted (`C_s^b`): it sends its own axes.
    pub ahrs_c_s_b: Matrix3<f64>,
}

impl Default for DeviceOptions {
    /// Tracker on an ephemeral loopback port in mm, no link, looping (the
    /// `[simulator]` default), no faults.
    fn default() -> Self {
        Self {
            tracker_listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            ahrs_link: None,
            looping: true,
            faults: Vec::new(),
            tracker_unit: LengthUnit::Millimetre,
            tracker_protocol: TrackerProtocol::Text,
            ahrs_protocol: AhrsProtocol::Text,
            ahrs_c_s_b: Matrix3::identity(),
        }
    }
}

/// A device failure to inject.
#[derive(Debug, Clone, PartialEq)]
pub enum DeviceFault {
    /// Abort the tracker's client connection (`SO_LINGER` 0: the client
    /// sees a reset); new connections are accepted at once.
    TrackerReset,
    /// The connection stays open but the tracker sends nothing for this
    /// long (reports falling in the window are dropped).
    TrackerSilent { duration_s: f64 },
    /// The tracker goes away: its client connection is closed and its port
    /// refuses connections for this long, then it listens again on the same
    /// port.
    TrackerDown { duration_s: f64 },
    /// This many random bytes (starting with `$`, ending with LF, with LFs,
    /// `$`, `*` and commas among them) are written between two AHRS lines.
    AhrsGarbage { bytes: usize },
    /// The AHRS device disappears: the pty is closed (a reader sees a hangup:
    /// EOF, EIO or a poll error) and the link removed; after this long a new
    /// pty is created and the link made again, pointing at it.
    AhrsClose { duration_s: f64 },
}

impl DeviceFault {
    fn is_ahrs(&self) -> bool {
        matches!(
            self,
            DeviceFault::AhrsGarbage { .. } | DeviceFault::AhrsClose { .. }
        )
    }

    fn duration_s(&self) -> Option<f64> {
        match *self {
            DeviceFault::TrackerSilent { duration_s }
            | DeviceFault::TrackerDown { duration_s }
            | DeviceFault::AhrsClose { duration_s } => Some(duration_s),
            DeviceFault::TrackerReset | DeviceFault::AhrsGarbage { .. } => None,
        }
    }
}

/// A fault and when it happens.
#[derive(Debug, Clone, PartialEq)]
pub struct ScheduledFault {
    /// Device time since the start, s (in a looping run it keeps counting
    /// across passes; each fault happens once). It takes effect at the first
    /// sample of the device concerned due at or after this time (for the
    /// tracker's connection faults: within [`POLL_INTERVAL`] of it).
    pub at_s: f64,
    pub fault: DeviceFault,
}

/// One AHRS line that was written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlayedSample {
    /// Index into [`Simulation::ahrs`] (and [`Simulation::truth`]).
    pub index: usize,
    /// The time on the line: scenario time plus the loop offset, s.
    pub device_t_s: f64,
    /// CLOCK_REALTIME just after the `write` returned, UNIX ns.
    pub written_unix_ns: i64,
}

/// A tracker report (a fix, or `lost`: a beam break) that was sent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SentReport {
    /// Its time: scenario time plus the loop offset, s.
    pub device_t_s: f64,
    /// CLOCK_REALTIME just after it was written, UNIX ns: later than its
    /// time when the tracker's thread woke late.
    pub written_unix_ns: i64,
    pub lost: bool,
}

/// A fault as it happened.
#[derive(Debug, Clone, PartialEq)]
pub struct AppliedFault {
    /// When it was scheduled: device time since the start, s.
    pub at_s: f64,
    pub fault: DeviceFault,
    /// CLOCK_REALTIME just after it took effect, UNIX ns: later than
    /// scheduled when the device thread woke late.
    pub applied_unix_ns: i64,
}

/// What the devices did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeviceStats {
    pub ahrs_lines_written: u64,
    /// Lines not written: nobody had the pty open, its buffer was full
    /// (nobody read), or the device was closed by a fault.
    pub ahrs_lines_dropped: u64,
    pub ahrs_garbage_bytes: u64,
    /// Ptys created, the first one included.
    pub ahrs_ptys_created: u64,
    /// Passes of the scenario's AHRS samples completed.
    pub ahrs_passes: u64,
    pub tracker_lines_sent: u64,
    /// Reports not sent: no client connected, a silent or down fault, or
    /// the client's socket buffer full.
    pub tracker_lines_dropped: u64,
    pub tracker_connections_accepted: u64,
    pub faults_applied: u64,
}

#[derive(Debug, Default)]
struct Counters {
    ahrs_lines_written: AtomicU64,
    ahrs_lines_dropped: AtomicU64,
    ahrs_garbage_bytes: AtomicU64,
    ahrs_ptys_created: AtomicU64,
    ahrs_passes: AtomicU64,
    tracker_lines_sent: AtomicU64,
    tracker_lines_dropped: AtomicU64,
    tracker_connections_accepted: AtomicU64,
    faults_applied: AtomicU64,
}

fn bump(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

impl Counters {
    fn snapshot(&self) -> DeviceStats {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        DeviceStats {
            ahrs_lines_written: g(&self.ahrs_lines_written),
            ahrs_lines_dropped: g(&self.ahrs_lines_dropped),
            ahrs_garbage_bytes: g(&self.ahrs_garbage_bytes),
            ahrs_ptys_created: g(&self.ahrs_ptys_created),
            ahrs_passes: g(&self.ahrs_passes),
            tracker_lines_sent: g(&self.tracker_lines_sent),
            tracker_lines_dropped: g(&self.tracker_lines_dropped),
            tracker_connections_accepted: g(&self.tracker_connections_accepted),
            faults_applied: g(&self.faults_applied),
        }
    }
}

/// What the devices wrote (samples, reports): all of it (capacity reserved
/// up front), or the last `cap` of a looping run in a ring.
#[derive(Debug)]
struct PlayedLog<T> {
    buf: Vec<T>,
    cap: usize,
    /// Once full: the index of the oldest entry.
    next: usize,
}

impl<T: Copy> PlayedLog<T> {
    fn new(cap: usize) -> Self {
        let cap = cap.max(1);
        Self {
            buf: Vec::with_capacity(cap),
            cap,
            next: 0,
        }
    }

    fn push(&mut self, s: T) {
        if self.buf.len() < self.cap {
            self.buf.push(s);
        } else {
            self.buf[self.next] = s;
            self.next = (self.next + 1) % self.cap;
        }
    }

    fn to_vec(&self) -> Vec<T> {
        let mut v = Vec::with_capacity(self.buf.len());
        v.extend_from_slice(&self.buf[self.next..]);
        v.extend_from_slice(&self.buf[..self.next]);
        v
    }
}

/// Where each pass of a (looping) run sits on the device's time line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Timeline {
    /// Loop period: one sample period after the last sample of the pass
    /// (the later of the AHRS's and the tracker's), ns.
    period_ns: i64,
    /// The earliest scenario time of any sample (<= 0: a jittered first
    /// AHRS sample may come just before 0), ns. Pass `k` covers device
    /// times `[origin + k P, origin + (k + 1) P)`.
    origin_ns: i64,
    looping: bool,
}

impl Timeline {
    fn new(
        ahrs: &[AhrsSample],
        tracker: &[TrackerReport],
        ahrs_rate_hz: f64,
        tracker_rate_hz: f64,
        looping: bool,
    ) -> Self {
        let ahrs_period = (1e9 / ahrs_rate_hz).round() as i64;
        let tracker_period = (1e9 / tracker_rate_hz).round() as i64;
        let ends = ahrs
            .last()
            .map(|s| s.t.0 + ahrs_period)
            .into_iter()
            .chain(tracker.last().map(|r| r.t.0 + tracker_period));
        let period_ns = ends.max().unwrap_or(ahrs_period).max(1);
        let starts = ahrs
            .first()
            .map(|s| s.t.0)
            .into_iter()
            .chain(tracker.first().map(|r| r.t.0));
        let origin_ns = starts.min().unwrap_or(0).min(0);
        Self {
            period_ns,
            origin_ns,
            looping,
        }
    }

    /// Device time minus scenario time in pass `pass`, ns.
    fn offset_ns(&self, pass: u64) -> i64 {
        (pass as i64).saturating_mul(self.period_ns)
    }

    /// The pass and the scenario time of device time `t_s`; `None` before
    /// the start and, without looping, from the end of the first pass. The
    /// pass is found in integer nanoseconds, as the lines carry their times,
    /// so a sample exactly at a pass boundary lands in the right pass.
    fn locate(&self, t_s: f64) -> Option<(u64, f64)> {
        let t_ns = (t_s * 1e9).round();
        if !t_ns.is_finite() || t_ns.abs() >= 9e18 {
            return None;
        }
        let since_origin = (t_ns as i64).checked_sub(self.origin_ns)?;
        if since_origin < 0 {
            return None;
        }
        let pass = since_origin / self.period_ns;
        if pass >= 1 && !self.looping {
            return None;
        }
        Some((pass as u64, t_s - (pass * self.period_ns) as f64 * 1e-9))
    }
}

/// Truth at device time `t_s`, its `t_s` field set to that device time.
fn truth_at(scenario: &Scenario, timeline: &Timeline, t_s: f64) -> Option<Truth> {
    let (_, scenario_t) = timeline.locate(t_s)?;
    Some(Truth {
        t_s,
        ..scenario.truth_at(scenario_t)
    })
}

/// The bytes of an [`DeviceFault::AhrsGarbage`]: `$` first, LF last (so
/// the next line is whole), random bytes with LFs, `$`, `*` and commas
/// between.
fn garbage(rng: &mut Rng, bytes: usize) -> Vec<u8> {
    let mut v: Vec<u8> = (0..bytes)
        .map(|_| {
            let r = rng.next_u64();
            match r % 16 {
                0 => b'\n',
                1 => b'$',
                2 => b'*',
                3 => b',',
                _ => (r >> 8) as u8,
            }
        })
        .collect();
    if let Some(first) = v.first_mut() {
        *first = b'$';
    }
    if bytes >= 2 {
        v[bytes - 1] = b'\n';
    }
    v
}

/// Everything the device threads and the handle share.
#[derive(Debug)]
struct Shared {
    stop: AtomicBool,
    ahrs_done: AtomicBool,
    tracker_done: AtomicBool,
    slave_path: Mutex<PathBuf>,
    played: Mutex<PlayedLog<PlayedSample>>,
    applied: Mutex<Vec<AppliedFault>>,
    tracker_sent: Mutex<PlayedLog<SentReport>>,
    counters: Counters,
}

impl Shared {
    /// Notes a fault as applied now (after its effect, so a reader that
    /// compares times sees the fault's real instant, however late the
    /// device thread woke for it).
    fn applied(&self, at_ns: i64, fault: &DeviceFault) {
        lock(&self.applied).push(AppliedFault {
            at_s: at_ns as f64 * 1e-9,
            fault: fault.clone(),
            applied_unix_ns: unix_now_ns(),
        });
    }
}

pub(super) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

pub(super) fn unix_now_ns() -> i64 {
    match SystemTime::now().duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_nanos() as i64,
        Err(e) => -(e.duration().as_nanos() as i64),
    }
}

fn elapsed_ns(start: Instant) -> i64 {
    start.elapsed().as_nanos() as i64
}

/// Sleeps until `start + at_ns` (device time), looking at `stop` at least
/// every [`POLL_INTERVAL`]; `false` when stopped.
fn sleep_until(start: Instant, at_ns: i64, stop: &AtomicBool) -> bool {
    let deadline = start + Duration::from_nanos(at_ns.max(0) as u64);
    loop {
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        let now = Instant::now();
        if now >= deadline {
            return true;
        }
        thread::sleep((deadline - now).min(POLL_INTERVAL));
    }
}

fn invalid(msg: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, msg)
}

fn secs_to_ns(s: f64) -> i64 {
    (s * 1e9).round() as i64
}

/// The simulated AHRS and tracker, running. Dropping it stops them.
pub struct SimulatedDevices {
    scenario: Scenario,
    simulation: Arc<Simulation>,
    timeline: Timeline,
    link: Option<PathBuf>,
    tracker_addr: SocketAddr,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    start: Instant,
}

impl std::fmt::Debug for SimulatedDevices {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimulatedDevices")
            .field("scenario", &self.scenario.name)
            .field("ahrs_path", &self.ahrs_path())
            .field("tracker_addr", &self.tracker_addr)
            .field("looping", &self.timeline.looping)
            .finish_non_exhaustive()
    }
}

impl SimulatedDevices {
    /// Runs the scenario's recording, binds the tracker's port, creates the
    /// pty (and the link) and starts the two device threads; returns once
    /// both devices can be connected to. Sample times are counted from this
    /// call: AHRS sample `k` is written at the start plus its scenario time.
    pub fn start(mut scenario: Scenario, options: DeviceOptions) -> io::Result<Self> {
        validate(&scenario, &options)?;
        sample_as_the_device_does(&mut scenario.sensors, options.ahrs_protocol);
        let simulation = Arc::new(scenario.run());
        if simulation.ahrs.is_empty() {
            return Err(invalid(format!(
                "scenario {:?} has no AHRS samples (duration {} s)",
                scenario.name, scenario.duration_s
            )));
        }
        let sp = &scenario.sensors;
        let timeline = Timeline::new(
            &simulation.ahrs,
            &simulation.tracker,
            sp.ahrs_rate_hz,
            sp.tracker_rate_hz,
            options.looping,
        );
        let listener = bind_listener(options.tracker_listen)?;
        let tracker_addr = listener.local_addr()?;
        if let Some(link) = &options.ahrs_link {
            check_link_path(link)?;
        }
        let pty = Pty::create()?;
        if let Some(link) = &options.ahrs_link {
            point_link(link, &pty.slave)?;
        }
        let cap = |non_looping: usize| {
            if options.looping {
                PLAYED_RING
            } else {
                non_looping
            }
        };
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            ahrs_done: AtomicBool::new(false),
            tracker_done: AtomicBool::new(false),
            slave_path: Mutex::new(pty.slave.clone()),
            played: Mutex::new(PlayedLog::new(cap(simulation.ahrs.len()))),
            applied: Mutex::new(Vec::with_capacity(options.faults.len())),
            tracker_sent: Mutex::new(PlayedLog::new(cap(simulation.tracker.len()))),
            counters: Counters::default(),
        });
        bump(&shared.counters.ahrs_ptys_created, 1);

        let (ahrs_faults, tracker_faults): (Vec<_>, Vec<_>) = options
            .faults
            .iter()
            .map(|f| (secs_to_ns(f.at_s), f.fault.clone()))
            .partition(|(_, f)| f.is_ahrs());
        let sorted = |mut v: Vec<(i64, DeviceFault)>| {
            v.sort_by_key(|(at, _)| *at);
            v
        };
        let start = Instant::now();
        let mut devices = Self {
            start,
            scenario,
            simulation: Arc::clone(&simulation),
            timeline,
            link: options.ahrs_link.clone(),
            tracker_addr,
            shared: Arc::clone(&shared),
            threads: Vec::with_capacity(2),
        };
        let ahrs = AhrsDevice {
            shared: Arc::clone(&shared),
            sim: Arc::clone(&simulation),
            timeline,
            faults: sorted(ahrs_faults),
            link: options.ahrs_link,
            start,
            seed: devices.scenario.seed,
            encoder: AhrsEncoder::new(options.ahrs_protocol, options.ahrs_c_s_b),
        };
        devices.threads.push(
            thread::Builder::new()
                .name("sim-ahrs".into())
                .spawn(move || ahrs.run(pty))?,
        );
        let tracker = TrackerDevice {
            shared,
            sim: simulation,
            timeline,
            faults: sorted(tracker_faults),
            start,
            addr: tracker_addr,
            unit: options.tracker_unit,
            protocol: options.tracker_protocol,
        };
        // On failure `devices` is dropped here, which stops the AHRS thread.
        devices.threads.push(
            thread::Builder::new()
                .name("sim-tracker".into())
                .spawn(move || tracker.run(listener))?,
        );
        Ok(devices)
    }

    /// The devices of a `[simulator]` config: its scenario and seed, its
    /// rate overrides and `loop` (which replaces `options.looping`).
    pub fn from_config(cfg: &SimulatorConfig, mut options: DeviceOptions) -> Result<Self, String> {
        let scenario = configured_scenario(cfg)?;
        options.looping = cfg.looping;
        Self::start(scenario, options).map_err(|e| {
            format!(
                "cannot start the simulated devices (scenario {:?}): {e}",
                cfg.scenario
            )
        })
    }

    /// The path to open the AHRS at: the link when one was given, else the
    /// current pty slave (`/dev/pts/N`).
    pub fn ahrs_path(&self) -> PathBuf {
        match &self.link {
            Some(link) => link.clone(),
            None => self.slave_path(),
        }
    }

    /// The current pty slave (it changes when an [`DeviceFault::AhrsClose`]
    /// recreates the pty).
    pub fn slave_path(&self) -> PathBuf {
        lock(&self.shared.slave_path).clone()
    }

    /// The address the tracker actually listens on.
    pub fn tracker_addr(&self) -> SocketAddr {
        self.tracker_addr
    }

    /// The scenario as played: its sensors sample as the device does
    /// (`sample_as_the_device_does`).
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// The recording being played (scenario times, one pass).
    pub fn simulation(&self) -> &Simulation {
        &self.simulation
    }

    /// Whether the run loops.
    pub fn looping(&self) -> bool {
        self.timeline.looping
    }

    /// The loop period: device time advances by this from one pass to the
    /// next (one sample period after the pass's last sample), s.
    pub fn loop_period_s(&self) -> f64 {
        self.timeline.period_ns as f64 * 1e-9
    }

    /// When the devices started playing: sample `k` is written at this
    /// instant plus its device time.
    pub fn started(&self) -> Instant {
        self.start
    }

    /// The exact truth at device time `t_s` (the loop offset removed); its
    /// `t_s` field is the device time asked for. `None` before the start
    /// and, without looping, after the end of the scenario's loop period.
    /// For a written sample, `simulation().truth[played.index]` is the same
    /// truth (up to the `t_s` field).
    pub fn truth_at_device_time(&self, t_s: f64) -> Option<Truth> {
        truth_at(&self.scenario, &self.timeline, t_s)
    }

    /// The AHRS lines written so far, in order (the last [`PLAYED_RING`] of
    /// a looping run). Dropped lines are not in it.
    pub fn played(&self) -> Vec<PlayedSample> {
        lock(&self.shared.played).to_vec()
    }

    /// The faults applied so far, in the order they took effect (each
    /// fault of the schedule happens once, so this stays bounded).
    pub fn applied_faults(&self) -> Vec<AppliedFault> {
        lock(&self.shared.applied).clone()
    }

    /// The tracker reports sent so far, in order (the last [`PLAYED_RING`]
    /// of a looping run): when a fix really went out, for tests that time
    /// the daemon from it.
    pub fn tracker_sent(&self) -> Vec<SentReport> {
        lock(&self.shared.tracker_sent).to_vec()
    }

    /// The `lost` reports among [`Self::tracker_sent`].
    pub fn lost_sent(&self) -> Vec<SentReport> {
        let mut sent = self.tracker_sent();
        sent.retain(|r| r.lost);
        sent
    }

    pub fn stats(&self) -> DeviceStats {
        self.shared.counters.snapshot()
    }

    /// True once a run without looping has played all its samples (the
    /// devices stay open, silent, until stopped).
    pub fn finished(&self) -> bool {
        !self.timeline.looping
            && self.shared.ahrs_done.load(Ordering::Relaxed)
            && self.shared.tracker_done.load(Ordering::Relaxed)
    }

    /// Stops both devices (within about [`POLL_INTERVAL`]), closes the pty
    /// and the port and removes the link.
    pub fn stop(self) {
        drop(self);
    }
}

impl Drop for SimulatedDevices {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        if let Some(link) = &self.link {
            remove_link(link);
        }
    }
}

/// Removes `link` if it is a symbolic link (never a file put there since).
pub(super) fn remove_link(link: &Path) {
    if fs::symlink_metadata(link).is_ok_and(|m| m.file_type().is_symlink()) {
        let _ = fs::remove_file(link);
    }
}

/// Puts the simulated AHRS's sample instants where the real device takes
/// them, so that what it reports is their truth. The scenario's jitter
/// models a device whose sample intervals vary and whose time field says
/// so (the text protocol's time, VectorNav's TimeStartup in ns). A
/// WIT-motion has no time field and samples on its own crystal: jittered
/// instants would be unknowable to any receiver, and the daemon, which
/// counts samples on the regular grid and maps them along the earliest
/// arrivals, would come out early by the largest jitter (about 100 us at
/// 200 Hz, 0.15 mm at 1.5 m/s). An Xsens samples on the 100 us ticks of
/// its SampleTimeFine.
fn sample_as_the_device_does(sensors: &mut SensorSpec, protocol: AhrsProtocol) {
    match protocol {
        AhrsProtocol::WitMotion => sensors.ahrs_jitter = 0.0,
        AhrsProtocol::XsensMtData2 => {
            sensors.ahrs_time_step_ns = (1e9 / SAMPLE_TIME_FINE_HZ as f64) as i64;
        }
        _ => {}
    }
}

/// The scenario of a `[simulator]` config, with its rate overrides.
pub fn configured_scenario(cfg: &SimulatorConfig) -> Result<Scenario, String> {
    let mut scenario = Scenario::by_name(&cfg.scenario, cfg.seed).ok_or_else(|| {
        let names: Vec<&str> = SCENARIOS.iter().map(|(n, _)| *n).collect();
        format!(
            "unknown scenario {:?}; expected one of {}",
            cfg.scenario,
            names.join(", ")
        )
    })?;
    if let Some(r) = cfg.ahrs_rate_hz {
        scenario.sensors.ahrs_rate_hz = r;
    }
    if let Some(r) = cfg.tracker_rate_hz {
        scenario.sensors.tracker_rate_hz = r;
    }
    if cfg.tracker_latency_ms > 0.0 {
        scenario.imperfections.tracker_latency_s = cfg.tracker_latency_ms * 1e-3;
    }
    Ok(scenario)
}

fn validate(scenario: &Scenario, options: &DeviceOptions) -> io::Result<()> {
    let sp = &scenario.sensors;
    for (name, rate) in [
        ("AHRS rate", sp.ahrs_rate_hz),
        ("tracker rate", sp.tracker_rate_hz),
    ] {
        if !(rate.is_finite() && rate > 0.0 && rate <= 1e6) {
            return Err(invalid(format!(
                "the {name} must be a positive number of Hz, got {rate}"
            )));
        }
    }
    if !(scenario.duration_s.is_finite() && scenario.duration_s > 0.0) {
        return Err(invalid(format!(
            "the scenario's duration must be positive, got {} s",
            scenario.duration_s
        )));
    }
    for f in &options.faults {
        let bad_duration = f
            .fault
            .duration_s()
            .is_some_and(|d| !(d.is_finite() && (0.0..1e9).contains(&d)));
        if !(f.at_s.is_finite() && (0.0..1e9).contains(&f.at_s)) || bad_duration {
            return Err(invalid(format!(
                "fault {f:?}: times must be finite, >= 0 and below 1e9 s"
            )));
        }
    }
    Ok(())
}

pub(super) fn bind_listener(addr: SocketAddr) -> io::Result<TcpListener> {
    let socket = Socket::new(Domain::for_address(addr), Type::STREAM, Some(Protocol::TCP))?;
    // Listen again on the same port right after a TrackerDown, past the
    // TIME_WAIT of the connection it closed.
    socket.set_reuse_address(true)?;
    socket.bind(&addr.into())?;
    socket.listen(16)?;
    socket.set_nonblocking(true)?;
    Ok(socket.into())
}

pub(super) fn check_link_path(link: &Path) -> io::Result<()> {
    match fs::symlink_metadata(link) {
        Ok(m) if !m.file_type().is_symlink() => Err(io::Error::new(
            io::ErrorKind::AlreadyExists,
            format!("{} exists and is not a symbolic link", link.display()),
        )),
        _ => Ok(()),
    }
}

/// Points `link` at `target` atomically: a temporary link beside it is
/// renamed over it, so a reader never finds the path missing.
pub(super) fn point_link(link: &Path, target: &Path) -> io::Result<()> {
    static SEQ: AtomicU64 = AtomicU64::new(0);
    let name = link
        .file_name()
        .ok_or_else(|| invalid(format!("{}: not a file name", link.display())))?;
    let tmp = link.with_file_name(format!(
        ".{}.tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        SEQ.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp)
        .and_then(|()| fs::rename(&tmp, link))
        .inspect_err(|_| {
            let _ = fs::remove_file(&tmp);
        })
        .map_err(|e| io::Error::new(e.kind(), format!("{}: {e}", link.display())))
}

/// The pty master (the device's end) and the slave's path. The slave fd
/// `TTYPort::pair` opens is closed at once: then the master sees a hangup
/// while nobody has the slave open, and lines are dropped instead of
/// piling up in the kernel for the next reader.
///
/// The master fd stays in blocking mode (serialport offers no safe way to
/// set `O_NONBLOCK`); with a zero timeout every write first polls, and the
/// kernel reports a pty master writable only when a whole line fits (no
/// partial write was ever seen in the tests, which fill the buffer). Should
/// one happen, the next write starts with an LF, so only that line is
/// damaged.
pub(super) struct Pty {
    master: TTYPort,
    pub(super) slave: PathBuf,
    /// A reader had the slave open at the last write.
    reader: bool,
    /// When the last reader was seen to leave (for [`Pty::probe`]).
    left_at: Option<Instant>,
    /// The last line went out in part: the next write starts with an LF.
    broken_line: bool,
}

/// What a write to a device came to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Sent {
    Whole,
    Dropped,
}

impl Pty {
    pub(super) fn create() -> io::Result<Self> {
        let (mut master, slave) = TTYPort::pair().map_err(io::Error::from)?;
        // `pair()` opens the master without O_CLOEXEC: every process
        // spawned from here on (a daemon under test) would inherit it and
        // keep the pty alive, so closing ours would not hang up the slave.
        nix::fcntl::fcntl(
            master.as_raw_fd(),
            nix::fcntl::FcntlArg::F_SETFD(nix::fcntl::FdFlag::FD_CLOEXEC),
        )
        .map_err(io::Error::from)?;
        let name = slave
            .name()
            .ok_or_else(|| io::Error::other("the pty slave has no name"))?;
        // A zero timeout: a write polls once and fails with TimedOut when
        // the master cannot take data, instead of blocking.
        master.set_timeout(Duration::ZERO)?;
        drop(slave);
        Ok(Self {
            master,
            slave: PathBuf::from(name),
            reader: false,
            left_at: None,
            broken_line: false,
        })
    }

    /// Writes `line` (LF-terminated) in one `write`.
    pub(super) fn write_line(&mut self, line: &[u8]) -> Sent {
        let mut buf = [0u8; MAX_LINE_LEN + 2];
        let bytes = if self.broken_line && line.len() < buf.len() {
            buf[0] = b'\n';
            buf[1..=line.len()].copy_from_slice(line);
            &buf[..=line.len()]
        } else {
            line
        };
        self.write(bytes)
    }

    pub(super) fn write(&mut self, bytes: &[u8]) -> Sent {
        match self.master.write(bytes) {
            Ok(n) => {
                self.reader_present();
                if n == bytes.len() {
                    self.broken_line = false;
                    Sent::Whole
                } else {
                    // A part went out: the next write ends that line first.
                    self.broken_line |= n > 0;
                    Sent::Dropped
                }
            }
            // serialport's poll saw POLLHUP: nobody has the slave open.
            Err(e) if e.kind() == io::ErrorKind::BrokenPipe => {
                if self.reader {
                    self.reader = false;
                    self.left_at = Some(Instant::now());
                    // What the last reader left unread would reach the next
                    // one, stale: discard it.
                    let _ = self.master.clear(ClearBuffer::Output);
                    self.broken_line = false;
                }
                Sent::Dropped
            }
            // TimedOut: the buffer is full (a reader that does not read).
            Err(_) => Sent::Dropped,
        }
    }

    /// Whether a reader has the slave open now (a zero-length write
    /// polls: POLLHUP while nobody has).
    pub(super) fn has_reader(&mut self) -> bool {
        match self.master.write(&[]) {
            Err(e) if e.kind() == io::ErrorKind::BrokenPipe => false,
            _ => {
                self.reader_present();
                true
            }
        }
    }

    fn reader_present(&mut self) {
        if !self.reader {
            self.reader = true;
            self.left_at = None;
        }
        // Discard what the reader sends (a real AHRS ignores it), so its
        // writes never block.
        let mut scratch = [0u8; 256];
        let _ = self.master.read(&mut scratch);
    }

    /// A reader that dies without closing the port properly (SIGKILL, an
    /// abort) may leave the exclusive-open flag (TIOCEXCL, which serialport
    /// sets) on the slave, and then only root can open it again. Some time
    /// after the last reader left, open the slave once (not exclusively):
    /// closing it clears the flag; if it cannot be opened, `false`: the pty
    /// must be replaced.
    pub(super) fn probe(&mut self) -> bool {
        let Some(left) = self.left_at else {
            return true;
        };
        if self.reader || left.elapsed() < PROBE_DELAY {
            return true;
        }
        self.left_at = None;
        if self.has_reader() {
            return true;
        }
        let path = self.slave.to_string_lossy().into_owned();
        match serialport::new(path, 115_200)
            .exclusive(false)
            .timeout(Duration::ZERO)
            .open_native()
        {
            Ok(port) => {
                drop(port);
                true
            }
            Err(e) => e.kind() != serialport::ErrorKind::NoDevice,
        }
    }
}

/// The AHRS thread: writes the samples to the pty on schedule.
struct AhrsDevice {
    shared: Arc<Shared>,
    sim: Arc<Simulation>,
    timeline: Timeline,
    faults: Vec<(i64, DeviceFault)>,
    link: Option<PathBuf>,
    start: Instant,
    seed: u64,
    encoder: AhrsEncoder,
}

impl AhrsDevice {
    fn run(mut self, pty: Pty) {
        let mut pty = Some(pty);
        let mut reopen_at: Option<i64> = None;
        let mut next_fault = 0;
        let mut garbage_rng = Rng::stream(self.seed, 0x5ede_71ce);
        let c = &self.shared.counters;
        let stop = &self.shared.stop;
        let mut pass = 0u64;
        loop {
            let offset = self.timeline.offset_ns(pass);
            for (index, sample) in self.sim.ahrs.iter().enumerate() {
                let t_ns = sample.t.0.saturating_add(offset);
                if !sleep_until(self.start, t_ns, stop) {
                    return;
                }
                while let Some((at, fault)) = self.faults.get(next_fault)
                    && *at <= t_ns
                {
                    next_fault += 1;
                    bump(&c.faults_applied, 1);
                    match *fault {
                        DeviceFault::AhrsGarbage { bytes } => {
                            if let Some(p) = &mut pty
                                && p.write(&garbage(&mut garbage_rng, bytes)) == Sent::Whole
                            {
                                bump(&c.ahrs_garbage_bytes, bytes as u64);
                            }
                        }
                        DeviceFault::AhrsClose { duration_s } => {
                            pty = None;
                            // Gone like an unplugged USB device, whose udev
                            // links go too: never a dangling link that a
                            // new, unrelated pty could come to fill.
                            if let Some(link) = &self.link {
                                remove_link(link);
                            }
                            let until = at.saturating_add(secs_to_ns(duration_s));
                            reopen_at = Some(reopen_at.map_or(until, |r| r.max(until)));
                        }
                        _ => {}
                    }
                    self.shared.applied(*at, fault);
                }
                self.maintain(&mut pty, &mut reopen_at, t_ns);
                let Some(p) = &mut pty else {
                    bump(&c.ahrs_lines_dropped, 1);
                    continue;
                };
                let line_sample = AhrsSample {
                    t: Timestamp(t_ns),
                    ..*sample
                };
                let mut buf = [0u8; MAX_DEVICE_FRAME];
                let sent = match self.encoder.encode(&line_sample, &mut buf) {
                    0 => Sent::Dropped,
                    n if self.encoder.is_text() => p.write_line(&buf[..n]),
                    n => p.write(&buf[..n]),
                };
                if sent == Sent::Whole {
                    let written_unix_ns = unix_now_ns();
                    bump(&c.ahrs_lines_written, 1);
                    lock(&self.shared.played).push(PlayedSample {
                        index,
                        device_t_s: t_ns as f64 * 1e-9,
                        written_unix_ns,
                    });
                } else {
                    bump(&c.ahrs_lines_dropped, 1);
                }
            }
            pass += 1;
            bump(&c.ahrs_passes, 1);
            if !self.timeline.looping {
                break;
            }
        }
        self.shared.ahrs_done.store(true, Ordering::Relaxed);
        // Played out: keep the device open, silent, until stopped.
        while !stop.load(Ordering::Relaxed) {
            thread::sleep(POLL_INTERVAL);
            self.maintain(&mut pty, &mut reopen_at, elapsed_ns(self.start));
        }
    }

    /// Recreates a closed pty when it is due, and a pty whose slave can no
    /// longer be opened.
    fn maintain(&self, pty: &mut Option<Pty>, reopen_at: &mut Option<i64>, now_ns: i64) {
        if let Some(p) = pty
            && !p.probe()
        {
            *pty = None;
            *reopen_at = Some(now_ns);
        }
        let Some(at) = *reopen_at else {
            return;
        };
        if now_ns < at {
            return;
        }
        match Pty::create() {
            Ok(p) => {
                if let Some(link) = &self.link {
                    let _ = point_link(link, &p.slave);
                }
                *lock(&self.shared.slave_path) = p.slave.clone();
                bump(&self.shared.counters.ahrs_ptys_created, 1);
                *pty = Some(p);
                *reopen_at = None;
            }
            Err(_) => *reopen_at = Some(now_ns + RETRY_NS),
        }
    }
}

/// The tracker's one client.
pub(super) struct Client {
    stream: TcpStream,
    broken_line: bool,
    /// With the `emscon` protocol: the tracker's side of the session, which
    /// answers the client's commands and frames the points.
    pub(super) emscon: Option<Box<EmsconServer>>,
}

impl Client {
    pub(super) fn new(stream: TcpStream, protocol: TrackerProtocol) -> io::Result<Self> {
        stream.set_nonblocking(true)?;
        stream.set_nodelay(true)?;
        Ok(Self {
            stream,
            broken_line: false,
            emscon: (protocol == TrackerProtocol::Emscon).then(|| Box::new(EmsconServer::new())),
        })
    }

    /// Reads what the client sent (commands for an emScon session, else
    /// discarded) and writes what the session has to say; `false` once
    /// the client closed.
    pub(super) fn alive(&mut self) -> bool {
        let mut scratch = [0u8; 512];
        loop {
            match self.stream.read(&mut scratch) {
                Ok(0) => return false,
                Ok(n) => {
                    if let Some(server) = &mut self.emscon {
                        server.feed(&scratch[..n]);
                    }
                }
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(_) => return false,
            }
        }
        self.flush_emscon()
    }

    /// Writes the emScon session's output as far as the socket takes it;
    /// `false` if the connection is gone.
    pub(super) fn flush_emscon(&mut self) -> bool {
        let Some(server) = &mut self.emscon else {
            return true;
        };
        while !server.pending().is_empty() {
            match self.stream.write(server.pending()) {
                Ok(0) => return false,
                Ok(n) => server.consumed(n),
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return true,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(_) => return false,
            }
        }
        true
    }

    /// Sends one report as an emScon point or beam break: `Ok(true)` when
    /// it went out, `Ok(false)` when not (not measuring yet, re-arming, or
    /// the socket full), `Err` when the connection is gone.
    fn send_emscon(&mut self, report: &TrackerReport) -> Result<bool, ()> {
        let Some(server) = &mut self.emscon else {
            return Ok(false);
        };
        // A `lost` is sent as the error packet that reports the break (once
        // per break; the `lost` reports after it have nothing to send).
        let sent = match report.position {
            None => server.set_beam_broken(true),
            Some(p) => {
                server.set_beam_broken(false);
                let t_us = report.t.0.max(0) / 1_000;
                let point = MeasValue {
                    status: 0,
                    time1: (t_us / 1_000_000) as i32,
                    time2: (t_us % 1_000_000) as i32,
                    value: p,
                };
                server.push_points(&EMSCON_HEADER, &[point])
            }
        };
        if self.flush_emscon() {
            Ok(sent)
        } else {
            Err(())
        }
    }

    /// Sends `line` in one `write`: `Ok(true)` when whole, `Ok(false)` when
    /// dropped (the socket buffer full), `Err` when the connection is gone.
    pub(super) fn send(&mut self, line: &[u8]) -> Result<bool, ()> {
        let mut buf = [0u8; MAX_LINE_LEN + 2];
        let bytes = if self.broken_line && line.len() < buf.len() {
            buf[0] = b'\n';
            buf[1..=line.len()].copy_from_slice(line);
            &buf[..=line.len()]
        } else {
            line
        };
        match self.stream.write(bytes) {
            Ok(n) if n == bytes.len() => {
                self.broken_line = false;
                Ok(true)
            }
            Ok(n) => {
                self.broken_line |= n > 0;
                Ok(false)
            }
            Err(e)
                if e.kind() == io::ErrorKind::WouldBlock
                    || e.kind() == io::ErrorKind::Interrupted =>
            {
                Ok(false)
            }
            Err(_) => Err(()),
        }
    }

    /// Sends `bytes` as they are, in one `write` (a capture's read, which
    /// may end mid-line): `Ok(true)` when whole, `Ok(false)` when the
    /// socket took less (the rest is lost, as on a congested link),
    /// `Err` when the connection is gone.
    pub(super) fn send_raw(&mut self, bytes: &[u8]) -> Result<bool, ()> {
        match self.stream.write(bytes) {
            Ok(n) => Ok(n == bytes.len()),
            Err(e)
                if e.kind() == io::ErrorKind::WouldBlock
                    || e.kind() == io::ErrorKind::Interrupted =>
            {
                Ok(false)
            }
            Err(_) => Err(()),
        }
    }

    /// Aborts the connection: the peer sees a reset.
    pub(super) fn reset(self) {
        let _ = SockRef::from(&self.stream).set_linger(Some(Duration::ZERO));
    }
}

/// The weather of the simulated emScon tracker's results (the notes'
/// vector: 20 degC, 1013.25 hPa, 50 %).
const EMSCON_HEADER: MultiMeasHeader = MultiMeasHeader {
    status: 0,
    meas_mode: 1,
    is_try_mode: 0,
    temperature: 20.0,
    pressure: 1013.25,
    humidity: 50.0,
};

/// The tracker thread: accepts one client at a time and sends it the
/// reports on schedule.
struct TrackerDevice {
    shared: Arc<Shared>,
    sim: Arc<Simulation>,
    timeline: Timeline,
    faults: Vec<(i64, DeviceFault)>,
    start: Instant,
    addr: SocketAddr,
    unit: LengthUnit,
    protocol: TrackerProtocol,
}

impl TrackerDevice {
    fn run(self, listener: TcpListener) {
        let c = &self.shared.counters;
        let stop = &self.shared.stop;
        let reports = &self.sim.tracker;
        let mut listener = Some(listener);
        let mut client: Option<Client> = None;
        // Reports with times in [from, until) are not sent. By time, not by
        // when the fault was applied: a thread woken late still sends what
        // was due before the silence.
        let (mut silent_from, mut silent_until) = (i64::MIN, i64::MIN);
        let mut relisten_at: Option<i64> = None;
        let mut next_fault = 0;
        let mut pass = 0u64;
        let mut next = 0usize;
        let mut done = reports.is_empty();
        if done {
            self.shared.tracker_done.store(true, Ordering::Relaxed);
        }
        loop {
            let now = elapsed_ns(self.start);
            while let Some((at, fault)) = self.faults.get(next_fault)
                && *at <= now
            {
                next_fault += 1;
                bump(&c.faults_applied, 1);
                match *fault {
                    DeviceFault::TrackerReset => {
                        if let Some(cl) = client.take() {
                            cl.reset();
                        }
                    }
                    DeviceFault::TrackerSilent { duration_s } => {
                        if *at > silent_until {
                            silent_from = *at;
                        }
                        silent_until = silent_until.max(at.saturating_add(secs_to_ns(duration_s)));
                    }
                    DeviceFault::TrackerDown { duration_s } => {
                        client = None;
                        listener = None;
                        let until = at.saturating_add(secs_to_ns(duration_s));
                        relisten_at = Some(relisten_at.map_or(until, |r| r.max(until)));
                    }
                    _ => {}
                }
                self.shared.applied(*at, fault);
            }
            if let Some(at) = relisten_at
                && now >= at
            {
                match bind_listener(self.addr) {
                    Ok(l) => {
                        listener = Some(l);
                        relisten_at = None;
                    }
                    Err(_) => relisten_at = Some(now + RETRY_NS),
                }
            }
            if let Some(l) = &listener {
                // A new connection replaces the old one.
                while let Ok((stream, _)) = l.accept() {
                    if let Ok(cl) = Client::new(stream, self.protocol) {
                        client = Some(cl);
                        bump(&c.tracker_connections_accepted, 1);
                    }
                }
            }
            if client.as_mut().is_some_and(|cl| !cl.alive()) {
                client = None;
            }
            while !done {
                let report = &reports[next];
                let t_ns = report.t.0.saturating_add(self.timeline.offset_ns(pass));
                if t_ns > now {
                    break;
                }
                let mut gone = false;
                let audible = !(silent_from..silent_until).contains(&t_ns);
                let sent = match &mut client {
                    Some(cl) if audible && cl.emscon.is_some() => {
                        let report = TrackerReport {
                            t: Timestamp(t_ns),
                            ..*report
                        };
                        cl.send_emscon(&report).unwrap_or_else(|()| {
                            gone = true;
                            false
                        })
                    }
                    Some(cl) if audible => {
                        let line_report = TrackerReport {
                            t: Timestamp(t_ns),
                            ..*report
                        };
                        let mut buf = [0u8; MAX_LINE_LEN + 1];
                        match encode_tracker_line(&line_report, self.unit, false, &mut buf) {
                            Ok(n) => match cl.send(&buf[..n]) {
                                Ok(sent) => sent,
                                Err(()) => {
                                    gone = true;
                                    false
                                }
                            },
                            Err(_) => false,
                        }
                    }
                    _ => false,
                };
                if gone {
                    client = None;
                }
                if sent {
                    lock(&self.shared.tracker_sent).push(SentReport {
                        device_t_s: t_ns as f64 * 1e-9,
                        written_unix_ns: unix_now_ns(),
                        lost: report.position.is_none(),
                    });
                }
                bump(
                    if sent {
                        &c.tracker_lines_sent
                    } else {
                        &c.tracker_lines_dropped
                    },
                    1,
                );
                next += 1;
                if next == reports.len() {
                    next = 0;
                    pass += 1;
                    if !self.timeline.looping {
                        done = true;
                        self.shared.tracker_done.store(true, Ordering::Relaxed);
                    }
                }
            }
            let mut wake = now + POLL_INTERVAL.as_nanos() as i64;
            if !done {
                let t_ns = reports[next]
                    .t
                    .0
                    .saturating_add(self.timeline.offset_ns(pass));
                wake = wake.min(t_ns);
            }
            if let Some((at, _)) = self.faults.get(next_fault) {
                wake = wake.min(*at);
            }
            if let Some(at) = relisten_at {
                wake = wake.min(at);
            }
            if !sleep_until(self.start, wake, stop) {
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn ahrs_at(ns: &[i64]) -> Vec<AhrsSample> {
        ns.iter()
            .map(|&t| AhrsSample {
                t: Timestamp(t),
                attitude: trackfuse_core::conventions::Euler::new(0.0, 0.0, 0.0),
                f_b: Vector3::zeros(),
            })
            .collect()
    }

    fn tracker_at(ns: &[i64]) -> Vec<TrackerReport> {
        ns.iter()
            .map(|&t| TrackerReport {
                t: Timestamp(t),
                position: None,
            })
            .collect()
    }

    #[test]
    fn the_loop_period_follows_the_later_stream() {
        // AHRS at 10 Hz: 0 .. 0.9 s, ends at 1.0 s; tracker at 4 Hz with a
        // phase, last at 0.8 s, ends at 1.05 s.
        let ahrs: Vec<i64> = (0..10).map(|k| k * 100_000_000).collect();
        let tl = Timeline::new(
            &ahrs_at(&ahrs),
            &tracker_at(&[50_000_000, 300_000_000, 550_000_000, 800_000_000]),
            10.0,
            4.0,
            true,
        );
        assert_eq!(tl.period_ns, 1_050_000_000);
        assert_eq!(tl.origin_ns, 0);
        let tl = Timeline::new(&ahrs_at(&ahrs), &[], 10.0, 4.0, true);
        assert_eq!(tl.period_ns, 1_000_000_000);
        assert_eq!(tl.offset_ns(3), 3_000_000_000);
        // A jittered first sample before 0 moves the origin.
        let tl = Timeline::new(&ahrs_at(&[-2_000, 100_000_000]), &[], 10.0, 4.0, false);
        assert_eq!((tl.origin_ns, tl.period_ns), (-2_000, 200_000_000));
    }

    #[test]
    fn locate_removes_the_loop_offset() {
        let tl = Timeline {
            period_ns: 2_000_000_000,
            origin_ns: -1_000_000,
            looping: true,
        };
        assert_eq!(tl.locate(-0.002), None);
        assert_eq!(tl.locate(f64::NAN), None);
        let (pass, s) = tl.locate(-0.0005).unwrap();
        assert_eq!(pass, 0);
        assert!((s + 0.0005).abs() < 1e-12);
        let (pass, s) = tl.locate(0.5).unwrap();
        assert_eq!(pass, 0);
        assert!((s - 0.5).abs() < 1e-12);
        // Just before pass 1 starts (at origin + P = 1.999 s) and after.
        assert_eq!(tl.locate(1.9985).unwrap().0, 0);
        let (pass, s) = tl.locate(2.0).unwrap();
        assert_eq!(pass, 1);
        assert!(s.abs() < 1e-12);
        let (pass, s) = tl.locate(7.25).unwrap();
        assert_eq!(pass, 3);
        assert!((s - 1.25).abs() < 1e-12);
        // A sample exactly at the boundary (its device time in f64, as the
        // line prints it) is in the new pass.
        let tl2 = Timeline {
            period_ns: 999_940_214,
            origin_ns: -57_554,
            looping: true,
        };
        let (pass, s) = tl2.locate(999_882_660e-9).unwrap();
        assert_eq!(pass, 1);
        assert!((s + 57_554e-9).abs() < 1e-15);
        let once = Timeline {
            looping: false,
            ..tl
        };
        assert_eq!(once.locate(0.5).unwrap().0, 0);
        assert_eq!(once.locate(2.0), None);
    }

    #[test]
    fn truth_at_device_time_is_the_scenario_truth_of_its_pass() {
        let mut scenario = Scenario::by_name("visible", 3).unwrap();
        scenario.duration_s = 2.0;
        let sim = scenario.run();
        let sp = &scenario.sensors;
        let tl = Timeline::new(
            &sim.ahrs,
            &sim.tracker,
            sp.ahrs_rate_hz,
            sp.tracker_rate_hz,
            true,
        );
        let p = tl.period_ns as f64 * 1e-9;
        assert!((p - 2.0).abs() < 1e-3, "{p}");
        for t in [0.1, 1.3, 1.99] {
            let want = scenario.truth_at(t);
            for k in 0..3 {
                let got = truth_at(&scenario, &tl, t + k as f64 * p).unwrap();
                assert_eq!(got.t_s, t + k as f64 * p);
                assert!((got.reflector_n - want.reflector_n).norm() < 1e-9);
                assert_eq!(got.occluded, want.occluded);
            }
        }
        // The truth of a sample by its index matches too.
        let s = &sim.ahrs[100];
        let got = truth_at(&scenario, &tl, s.t.as_secs_f64() + 2.0 * p).unwrap();
        assert!((got.reflector_n - sim.truth[100].reflector_n).norm() < 1e-9);
    }

    #[test]
    fn the_played_ring_keeps_the_latest_in_order() {
        let s = |i| PlayedSample {
            index: i,
            device_t_s: i as f64,
            written_unix_ns: i as i64,
        };
        let mut log = PlayedLog::new(3);
        log.push(s(0));
        log.push(s(1));
        assert_eq!(log.to_vec(), vec![s(0), s(1)]);
        for i in 2..8 {
            log.push(s(i));
        }
        assert_eq!(log.to_vec(), vec![s(5), s(6), s(7)]);
        assert_eq!(log.buf.capacity(), 3);
    }

    #[test]
    fn garbage_is_framed_and_damages_lines() {
        let mut rng = Rng::new(9);
        for n in [1, 2, 5, 300] {
            let g = garbage(&mut rng, n);
            assert_eq!(g.len(), n);
            assert_eq!(g[0], b'$');
            if n >= 2 {
                assert_eq!(g[n - 1], b'\n');
            }
        }
        let g = garbage(&mut rng, 400);
        assert!(g.iter().filter(|&&b| b == b'\n').count() > 5);
        let mut dec = trackfuse_protocol::ahrs_text::AhrsTextDecoder::default();
        let mut out = 0;
        dec.feed(&g, |_| out += 1);
        assert_eq!(out, 0);
        assert!(dec.counters().errors() >= 1);
    }

    #[test]
    fn bad_options_are_refused() {
        let mut scenario = Scenario::by_name("visible", 1).unwrap();
        let bad_fault = DeviceOptions {
            faults: vec![ScheduledFault {
                at_s: 1.0,
                fault: DeviceFault::TrackerDown {
                    duration_s: f64::NAN,
                },
            }],
            ..DeviceOptions::default()
        };
        assert!(validate(&scenario, &bad_fault).is_err());
        assert!(validate(&scenario, &DeviceOptions::default()).is_ok());
        scenario.sensors.ahrs_rate_hz = 0.0;
        assert!(validate(&scenario, &DeviceOptions::default()).is_err());
    }

    #[test]
    fn the_config_picks_the_scenario_and_its_rates() {
        let cfg = SimulatorConfig {
            scenario: "visible".into(),
            seed: 4,
            ahrs_rate_hz: Some(50.0),
            tracker_rate_hz: None,
            tracker_latency_ms: 0.0,
            looping: false,
        };
        let s = configured_scenario(&cfg).unwrap();
        assert_eq!(s.seed, 4);
        assert_eq!(s.sensors.ahrs_rate_hz, 50.0);
        assert_eq!(s.sensors.tracker_rate_hz, 100.0);
        let bad = SimulatorConfig {
            scenario: "nope".into(),
            ..cfg
        };
        assert!(configured_scenario(&bad).unwrap_err().contains("visible"));
    }
}
