//! Plays device captures (`files::capture`, recorded by the daemon with
//! `[record] raw = true`) back as live devices: the AHRS capture over a
//! pseudo-terminal, the tracker capture over a TCP server, each read at
//! its recorded time. gpsd's regression suite works this way, and so does
//! ours (`tests/golden_replay.rs`, `docs/golden.md`); `trackfuse simulate
//! --serve --play DIR` does it by hand.
//!
//! The clock starts once the reader is there: when the AHRS pty is open
//! and the tracker's client connected (for emScon: its start-up done and
//! measuring), the first data record of either capture is played, and
//! every record after it at the same distance in time as recorded. A
//! `close` record in the capture closes the device (the pty and its link
//! go; the tracker connection is reset) and the following `open` brings it
//! back shortly before the recorded time, so a daemon retrying on its
//! usual schedule finds it about when the recording's daemon did.
//!
//! An emScon capture cannot be played byte for byte: the start-up is a
//! dialogue, and the answers recorded for one client mean nothing to
//! another. So the player's own emScon server (`trackfuse_protocol::emscon`) answers
//! the client, and the capture is played as what it measured: each
//! recorded result goes out as a result with the same header and points
//! (the same bytes), each recorded error response as a beam break, each
//! recorded system status change as one. The text tracker and every AHRS
//! protocol are played as the bytes recorded.

use std::io;
use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use super::devices::{
    Client, POLL_INTERVAL, Pty, Sent, bind_listener, check_link_path, lock, point_link,
    remove_link, unix_now_ns,
};
use crate::files::capture::{Capture, CaptureEvent, CaptureSource, read_capture_file};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::device::TrackerProtocol;
use trackfuse_protocol::emscon::{Decoded, EmsconDecoder, MeasValue, Packet};

/// How long before a recorded `open` the device is brought back.
pub const REOPEN_LEAD: Duration = Duration::from_millis(50);

/// How long the player waits for its readers before it plays anyway.
pub const WAIT_FOR_READERS: Duration = Duration::from_secs(10);

/// Where the player's devices are.
#[derive(Debug, Clone)]
pub struct PlayerOptions {
    /// A symbolic link made to point at the pty (and re-pointed when a
    /// `close`/`open` recreates it).
    pub ahrs_link: Option<PathBuf>,
    /// Where the tracker listens (port 0: any free port).
    pub tracker_listen: SocketAddr,
}

impl Default for PlayerOptions {
    fn default() -> Self {
        Self {
            ahrs_link: None,
            tracker_listen: SocketAddr::from(([127, 0, 0, 1], 0)),
        }
    }
}

/// What the player did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct PlayerStats {
    pub ahrs_records_played: u64,
    /// Data records that could not be written (no reader, buffer full).
    pub ahrs_records_dropped: u64,
    pub tracker_records_played: u64,
    pub tracker_records_dropped: u64,
    pub tracker_connections_accepted: u64,
    pub ahrs_ptys_created: u64,
    /// Data records written more than 2 ms after their time (the
    /// player's thread woke late: a loaded machine), and the worst, us.
    pub ahrs_records_late: u64,
    pub ahrs_worst_late_us: u64,
}

#[derive(Debug, Default)]
struct Counters {
    ahrs_played: AtomicU64,
    ahrs_dropped: AtomicU64,
    tracker_played: AtomicU64,
    tracker_dropped: AtomicU64,
    tracker_accepted: AtomicU64,
    ahrs_ptys: AtomicU64,
    ahrs_late: AtomicU64,
    ahrs_worst_late_ns: AtomicU64,
}

#[derive(Debug, Default)]
struct Shared {
    stop: AtomicBool,
    ahrs_reader: AtomicBool,
    tracker_reader: AtomicBool,
    /// When the first data record was played: the instant and UNIX ns.
    started: Mutex<Option<(Instant, i64)>>,
    ahrs_done: AtomicBool,
    tracker_done: AtomicBool,
    slave_path: Mutex<PathBuf>,
    counters: Counters,
}

/// A record on the playing schedule: time after the first data record.
#[derive(Debug, Clone)]
struct Scheduled {
    at_ns: i64,
    event: CaptureEvent,
}

/// The two devices, playing. Dropping it stops them.
#[derive(Debug)]
pub struct CapturePlayer {
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    tracker_addr: SocketAddr,
    link: Option<PathBuf>,
    /// The capture time of the first data record.
    origin: Timestamp,
    duration_ns: i64,
}

impl CapturePlayer {
    /// Reads `dir/ahrs.cap` and `dir/tracker.cap` and starts playing them.
    pub fn start_dir(dir: &Path, options: PlayerOptions) -> Result<Self, String> {
        let read = |source: CaptureSource| {
            let path = dir.join(source.file_name());
            let c = read_capture_file(&path).map_err(|e| e.to_string())?;
            if c.source != source {
                return Err(format!(
                    "{}: a capture of the {}, expected the {}",
                    path.display(),
                    c.source.as_str(),
                    source.as_str()
                ));
            }
            Ok(c)
        };
        let ahrs = read(CaptureSource::Ahrs)?;
        let tracker = read(CaptureSource::Tracker)?;
        Self::start(ahrs, tracker, options).map_err(|e| format!("{}: {e}", dir.display()))
    }

    /// Creates the pty (and the link) and binds the tracker's port, then
    /// plays once both readers are there (or after
    /// [`WAIT_FOR_READERS`]).
    pub fn start(ahrs: Capture, tracker: Capture, options: PlayerOptions) -> io::Result<Self> {
        let protocol = match tracker.protocol.as_str() {
            "text" => TrackerProtocol::Text,
            "emscon" => TrackerProtocol::Emscon,
            other => {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidInput,
                    format!("cannot play a tracker capture of the {other:?} protocol"),
                ));
            }
        };
        let first_data = |c: &Capture| {
            c.records
                .iter()
                .find(|r| matches!(r.event, CaptureEvent::Data(_)))
                .map(|r| r.t)
        };
        let origin = [first_data(&ahrs), first_data(&tracker)]
            .into_iter()
            .flatten()
            .min()
            .ok_or_else(|| {
                io::Error::new(io::ErrorKind::InvalidInput, "the captures hold no data")
            })?;
        let schedule = |c: &Capture| -> Vec<Scheduled> {
            c.records
                .iter()
                .skip_while(|r| !matches!(r.event, CaptureEvent::Data(_)))
                .map(|r| Scheduled {
                    at_ns: r.t.0 - origin.0,
                    event: r.event.clone(),
                })
                .collect()
        };
        let ahrs_schedule = schedule(&ahrs);
        let tracker_schedule = schedule(&tracker);
        let duration_ns = ahrs_schedule
            .iter()
            .chain(&tracker_schedule)
            .map(|s| s.at_ns)
            .max()
            .unwrap_or(0);

        if let Some(link) = &options.ahrs_link {
            check_link_path(link)?;
        }
        let pty = Pty::create()?;
        if let Some(link) = &options.ahrs_link {
            point_link(link, &pty.slave)?;
        }
        let listener = bind_listener(options.tracker_listen)?;
        let tracker_addr = listener.local_addr()?;
        let shared = Arc::new(Shared {
            slave_path: Mutex::new(pty.slave.clone()),
            ..Shared::default()
        });
        shared.counters.ahrs_ptys.fetch_add(1, Ordering::Relaxed);
        let ahrs_thread = {
            let player = AhrsPlayer {
                shared: shared.clone(),
                schedule: ahrs_schedule,
                link: options.ahrs_link.clone(),
            };
            thread::Builder::new()
                .name("trackfuse-play-ahrs".into())
                .spawn(move || player.run(pty))?
        };
        let tracker_thread = {
            let player = TrackerPlayer {
                shared: shared.clone(),
                schedule: tracker_schedule,
                protocol,
                addr: tracker_addr,
            };
            thread::Builder::new()
                .name("trackfuse-play-tracker".into())
                .spawn(move || player.run(listener))?
        };
        Ok(Self {
            shared,
            threads: vec![ahrs_thread, tracker_thread],
            tracker_addr,
            link: options.ahrs_link,
            origin,
            duration_ns,
        })
    }

    /// The AHRS device: the link if one was asked for, else the pty slave.
    pub fn ahrs_path(&self) -> PathBuf {
        self.link
            .clone()
            .unwrap_or_else(|| lock(&self.shared.slave_path).clone())
    }

    pub fn tracker_addr(&self) -> SocketAddr {
        self.tracker_addr
    }

    /// The capture time that was played at UNIX time `u`: `u` minus this.
    /// `None` until playing started.
    pub fn capture_to_unix_offset_ns(&self) -> Option<i64> {
        lock(&self.shared.started).map(|(_, unix)| unix - self.origin.0)
    }

    /// When playing started, if it did.
    pub fn started(&self) -> Option<Instant> {
        lock(&self.shared.started).map(|(i, _)| i)
    }

    /// From the first data record to the last record.
    pub fn duration(&self) -> Duration {
        Duration::from_nanos(self.duration_ns.max(0) as u64)
    }

    /// True once both captures were played to their end.
    pub fn finished(&self) -> bool {
        self.shared.ahrs_done.load(Ordering::Relaxed)
            && self.shared.tracker_done.load(Ordering::Relaxed)
    }

    pub fn stats(&self) -> PlayerStats {
        let c = &self.shared.counters;
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        PlayerStats {
            ahrs_records_played: g(&c.ahrs_played),
            ahrs_records_dropped: g(&c.ahrs_dropped),
            tracker_records_played: g(&c.tracker_played),
            tracker_records_dropped: g(&c.tracker_dropped),
            tracker_connections_accepted: g(&c.tracker_accepted),
            ahrs_ptys_created: g(&c.ahrs_ptys),
            ahrs_records_late: g(&c.ahrs_late),
            ahrs_worst_late_us: g(&c.ahrs_worst_late_ns) / 1_000,
        }
    }

    /// Stops both devices, closes the pty and the port, removes the link.
    pub fn stop(mut self) {
        self.stop_threads();
    }

    fn stop_threads(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        if let Some(link) = &self.link {
            remove_link(link);
        }
    }
}

impl Drop for CapturePlayer {
    fn drop(&mut self) {
        self.stop_threads();
    }
}

impl Shared {
    /// Polls `ready` (every millisecond) until this thread's reader is
    /// there, noting it in `mine`, then waits for the other's: the start of
    /// the clock, the same for both threads, or `None` when stopped. After
    /// [`WAIT_FOR_READERS`] it starts regardless.
    fn start_when_ready(
        &self,
        mine: &AtomicBool,
        mut ready: impl FnMut() -> bool,
    ) -> Option<Instant> {
        let waited_from = Instant::now();
        loop {
            if ready() {
                mine.store(true, Ordering::Relaxed);
            }
            if mine.load(Ordering::Relaxed) || waited_from.elapsed() >= WAIT_FOR_READERS {
                return self.wait_start(waited_from);
            }
            if self.stop.load(Ordering::Relaxed) {
                return None;
            }
            thread::sleep(Duration::from_millis(1));
        }
    }

    /// Waits for both readers (or the time limit), then starts the clock
    /// once; every thread gets the same start. `None` when stopped.
    fn wait_start(&self, waited_from: Instant) -> Option<Instant> {
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return None;
            }
            let mut started = lock(&self.started);
            if let Some((i, _)) = *started {
                return Some(i);
            }
            let ready = self.ahrs_reader.load(Ordering::Relaxed)
                && self.tracker_reader.load(Ordering::Relaxed);
            if ready || waited_from.elapsed() >= WAIT_FOR_READERS {
                let now = Instant::now();
                *started = Some((now, unix_now_ns()));
                return Some(now);
            }
            drop(started);
            thread::sleep(Duration::from_millis(1));
        }
    }

    /// Sleeps until `at_ns` after `start`; `false` when stopped.
    fn sleep_until(&self, start: Instant, at_ns: i64) -> bool {
        let deadline = start + Duration::from_nanos(at_ns.max(0) as u64);
        loop {
            if self.stop.load(Ordering::Relaxed) {
                return false;
            }
            let now = Instant::now();
            if now >= deadline {
                return true;
            }
            thread::sleep((deadline - now).min(POLL_INTERVAL));
        }
    }
}

struct AhrsPlayer {
    shared: Arc<Shared>,
    schedule: Vec<Scheduled>,
    link: Option<PathBuf>,
}

impl AhrsPlayer {
    fn run(self, pty: Pty) {
        let s = &*self.shared;
        let c = &s.counters;
        let mut pty = Some(pty);
        let Some(start) = s.start_when_ready(&s.ahrs_reader, || {
            pty.as_mut().is_some_and(|p| p.has_reader())
        }) else {
            return;
        };
        let lead_ns = REOPEN_LEAD.as_nanos() as i64;
        for (i, rec) in self.schedule.iter().enumerate() {
            // A recorded `open` after a `close`: back a little early.
            let at = match rec.event {
                CaptureEvent::Open => rec.at_ns - lead_ns,
                _ => rec.at_ns,
            };
            let at = self.schedule[..i]
                .last()
                .map_or(at, |prev| at.max(prev.at_ns));
            if !s.sleep_until(start, at) {
                return;
            }
            match &rec.event {
                CaptureEvent::Data(bytes) => {
                    let late = start.elapsed().as_nanos() as i64 - at;
                    if late > 2_000_000 {
                        c.ahrs_late.fetch_add(1, Ordering::Relaxed);
                    }
                    c.ahrs_worst_late_ns
                        .fetch_max(late.max(0) as u64, Ordering::Relaxed);
                    let sent = pty.as_mut().map_or(Sent::Dropped, |p| p.write(bytes));
                    let counter = if sent == Sent::Whole {
                        &c.ahrs_played
                    } else {
                        &c.ahrs_dropped
                    };
                    counter.fetch_add(1, Ordering::Relaxed);
                }
                CaptureEvent::Close => {
                    pty = None;
                    if let Some(link) = &self.link {
                        remove_link(link);
                    }
                }
                CaptureEvent::Open => {
                    if pty.is_none()
                        && let Ok(p) = Pty::create()
                    {
                        if let Some(link) = &self.link {
                            let _ = point_link(link, &p.slave);
                        }
                        *lock(&s.slave_path) = p.slave.clone();
                        c.ahrs_ptys.fetch_add(1, Ordering::Relaxed);
                        pty = Some(p);
                    }
                }
            }
        }
        s.ahrs_done.store(true, Ordering::Relaxed);
        // Played out: the device stays, silent, until stopped.
        while !s.stop.load(Ordering::Relaxed) {
            thread::sleep(POLL_INTERVAL);
            if let Some(p) = &mut pty {
                p.probe();
            }
        }
    }
}

struct TrackerPlayer {
    shared: Arc<Shared>,
    schedule: Vec<Scheduled>,
    protocol: TrackerProtocol,
    addr: SocketAddr,
}

/// The points of one recorded result, at most.
const MAX_POINTS: usize = 64;

impl TrackerPlayer {
    fn run(self, listener: TcpListener) {
        let s = &*self.shared;
        let c = &s.counters;
        let mut listener = Some(listener);
        let mut client: Option<Client> = None;
        let mut relisten_at: Option<i64> = None;
        let mut decoder = EmsconDecoder::new();
        let accept = |listener: &Option<TcpListener>, client: &mut Option<Client>| {
            if let Some(l) = listener {
                while let Ok((stream, _)) = l.accept() {
                    if let Ok(cl) = Client::new(stream, self.protocol) {
                        *client = Some(cl);
                        c.tracker_accepted.fetch_add(1, Ordering::Relaxed);
                    }
                }
            }
            if client.as_mut().is_some_and(|cl| !cl.alive()) {
                *client = None;
            }
        };
        // Ready once connected (for emScon: its start-up done, measuring).
        let Some(start) = s.start_when_ready(&s.tracker_reader, || {
            accept(&listener, &mut client);
            client
                .as_ref()
                .is_some_and(|cl| cl.emscon.as_ref().is_none_or(|e| e.streaming()))
        }) else {
            return;
        };
        let lead_ns = REOPEN_LEAD.as_nanos() as i64;
        let mut next = 0;
        loop {
            if s.stop.load(Ordering::Relaxed) {
                return;
            }
            let now_ns = start.elapsed().as_nanos() as i64;
            if let Some(at) = relisten_at
                && now_ns >= at
                && let Ok(l) = bind_listener(self.addr)
            {
                listener = Some(l);
                relisten_at = None;
            }
            accept(&listener, &mut client);
            while let Some(rec) = self.schedule.get(next)
                && rec.at_ns <= now_ns
            {
                next += 1;
                match &rec.event {
                    CaptureEvent::Data(bytes) => {
                        let played = match &mut client {
                            None => false,
                            Some(cl) if cl.emscon.is_some() => play_emscon(cl, &mut decoder, bytes),
                            Some(cl) => cl.send_raw(bytes).unwrap_or_else(|()| {
                                client = None;
                                false
                            }),
                        };
                        let counter = if played {
                            &c.tracker_played
                        } else {
                            &c.tracker_dropped
                        };
                        counter.fetch_add(1, Ordering::Relaxed);
                    }
                    // The connection was lost in the recording: reset it
                    // and stop listening until shortly before the
                    // recorded reconnection.
                    CaptureEvent::Close => {
                        if let Some(cl) = client.take() {
                            cl.reset();
                        }
                        listener = None;
                        decoder.reset();
                        let reopen = self.schedule[next..]
                            .iter()
                            .find(|r| r.event == CaptureEvent::Open)
                            .map_or(i64::MAX, |r| r.at_ns - lead_ns);
                        relisten_at = Some(reopen.max(now_ns));
                    }
                    CaptureEvent::Open => {}
                }
            }
            if next == self.schedule.len() {
                s.tracker_done.store(true, Ordering::Relaxed);
            }
            let sleep = self
                .schedule
                .get(next)
                .map_or(POLL_INTERVAL, |r| {
                    Duration::from_nanos((r.at_ns - now_ns).max(0) as u64)
                })
                .min(Duration::from_millis(1));
            thread::sleep(sleep);
        }
    }
}

/// Plays one recorded read of an emScon session through the client's
/// server: its results, beam breaks and status changes. `true` if
/// everything in it went out.
fn play_emscon(client: &mut Client, decoder: &mut EmsconDecoder, bytes: &[u8]) -> bool {
    let Some(server) = client.emscon.as_mut() else {
        return false;
    };
    let mut all = true;
    decoder.feed(bytes, |d| match d {
        Decoded::Packet(Packet::MultiMeasResult(r)) => {
            let mut points = [MeasValue::default(); MAX_POINTS];
            let mut n = 0;
            for p in r.points().take(MAX_POINTS) {
                points[n] = p;
                n += 1;
            }
            server.set_beam_broken(false);
            all &= server.push_points(&r.header, &points[..n]);
        }
        Decoded::Packet(Packet::Error { .. }) => {
            server.set_beam_broken(true);
        }
        Decoded::Packet(Packet::SystemStatusChange { change }) => {
            all &= server.push_system_status_change(change);
        }
        // Answers to the recording's client, and whatever else: the
        // server answers this client itself.
        Decoded::Packet(_) => {}
        Decoded::Desync { .. } => all = false,
    });
    if decoder.desynced() {
        decoder.reset();
    }
    all & client.flush_emscon()
}
