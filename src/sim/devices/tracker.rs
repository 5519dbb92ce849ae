//! The simulated tracker: its listening socket, its one client connection
//! (text lines, or an emScon session whose protocol side is
//! `trackfuse_protocol::emscon::EmsconServer`), and the thread that sends
//! the reports on schedule and applies the tracker's faults.

use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use socket2::{Domain, Protocol, SockRef, Socket, Type};

use super::faults::{DeviceFault, Schedule};
use super::shared::{
    POLL_INTERVAL, RETRY_NS, SentReport, Shared, bump, elapsed_ns, lock, sleep_until, unix_now_ns,
};
use super::timeline::Timeline;
use crate::sim::scenario::Simulation;
use trackfuse_core::samples::TrackerReport;
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::device::TrackerProtocol;
use trackfuse_protocol::emscon::{EmsconServer, MeasValue, MultiMeasHeader};
use trackfuse_protocol::line::MAX_LINE_LEN;
use trackfuse_protocol::tracker_text::LengthUnit;
use trackfuse_protocol::tracker_text::encode_tracker_line;

pub(in crate::sim) fn bind_listener(addr: SocketAddr) -> io::Result<TcpListener> {
    let socket = Socket::new(Domain::for_address(addr), Type::STREAM, Some(Protocol::TCP))?;
    // Listen again on the same port right after a TrackerDown, past the
    // TIME_WAIT of the connection it closed.
    socket.set_reuse_address(true)?;
    socket.bind(&addr.into())?;
    socket.listen(16)?;
    socket.set_nonblocking(true)?;
    Ok(socket.into())
}

/// The tracker's one client.
pub(in crate::sim) struct Client {
    stream: TcpStream,
    broken_line: bool,
    /// With the `emscon` protocol: the tracker's side of the session, which
    /// answers the client's commands and frames the points.
    pub(in crate::sim) emscon: Option<Box<EmsconServer>>,
}

impl Client {
    pub(in crate::sim) fn new(stream: TcpStream, protocol: TrackerProtocol) -> io::Result<Self> {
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
    pub(in crate::sim) fn alive(&mut self) -> bool {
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
    pub(in crate::sim) fn flush_emscon(&mut self) -> bool {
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
    pub(in crate::sim) fn send(&mut self, line: &[u8]) -> Result<bool, ()> {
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
    pub(in crate::sim) fn send_raw(&mut self, bytes: &[u8]) -> Result<bool, ()> {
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
    pub(in crate::sim) fn reset(self) {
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
pub(super) struct TrackerDevice {
    pub(super) shared: Arc<Shared>,
    pub(super) sim: Arc<Simulation>,
    pub(super) timeline: Timeline,
    pub(super) faults: Schedule,
    pub(super) start: Instant,
    pub(super) addr: SocketAddr,
    pub(super) unit: LengthUnit,
    pub(super) protocol: TrackerProtocol,
}

/// What the tracker thread carries from one wake-up to the next.
struct TrackerState {
    /// `None` while a [`DeviceFault::TrackerDown`] lasts.
    listener: Option<TcpListener>,
    client: Option<Client>,
    /// Reports with times in [from, until) are not sent. By time, not by
    /// when the fault was applied: a thread woken late still sends what
    /// was due before the silence.
    silent_from: i64,
    silent_until: i64,
    /// When to listen again after a [`DeviceFault::TrackerDown`].
    relisten_at: Option<i64>,
    /// The next fault of the schedule.
    next_fault: usize,
    /// The pass and the index in it of the next report.
    pass: u64,
    next: usize,
    /// A run without looping has sent its last report.
    done: bool,
}

impl TrackerDevice {
    /// Each wake-up: the faults now due, the connection (re-listen, accept,
    /// a client gone), the reports now due; then sleep to the next of these
    /// deadlines (at most [`POLL_INTERVAL`]).
    pub(super) fn run(self, listener: TcpListener) {
        let mut s = TrackerState {
            listener: Some(listener),
            client: None,
            silent_from: i64::MIN,
            silent_until: i64::MIN,
            relisten_at: None,
            next_fault: 0,
            pass: 0,
            next: 0,
            done: self.sim.tracker.is_empty(),
        };
        if s.done {
            self.shared.tracker_done.store(true, Ordering::Relaxed);
        }
        loop {
            let now = elapsed_ns(self.start);
            self.apply_faults(&mut s, now);
            self.connect(&mut s, now);
            self.send_due(&mut s, now);
            if !sleep_until(self.start, self.wake_at(&s, now), &self.shared.stop) {
                return;
            }
        }
    }

    /// Applies the faults due at `now`, in schedule order.
    fn apply_faults(&self, s: &mut TrackerState, now: i64) {
        while let Some((at, fault)) = self.faults.get(s.next_fault)
            && *at <= now
        {
            s.next_fault += 1;
            bump(&self.shared.counters.faults_applied, 1);
            match *fault {
                DeviceFault::TrackerReset => {
                    if let Some(cl) = s.client.take() {
                        cl.reset();
                    }
                }
                DeviceFault::TrackerSilent { duration_s } => {
                    if *at > s.silent_until {
                        s.silent_from = *at;
                    }
                    let until = at.saturating_add(Timestamp::from_secs_f64(duration_s).nanos());
                    s.silent_until = s.silent_until.max(until);
                }
                DeviceFault::TrackerDown { duration_s } => {
                    s.client = None;
                    s.listener = None;
                    let until = at.saturating_add(Timestamp::from_secs_f64(duration_s).nanos());
                    s.relisten_at = Some(s.relisten_at.map_or(until, |r| r.max(until)));
                }
                _ => {}
            }
            self.shared.applied(*at, fault);
        }
    }

    /// Listens again when a down time is over, accepts what connected,
    /// and drops a client that closed.
    fn connect(&self, s: &mut TrackerState, now: i64) {
        if let Some(at) = s.relisten_at
            && now >= at
        {
            match bind_listener(self.addr) {
                Ok(l) => {
                    s.listener = Some(l);
                    s.relisten_at = None;
                }
                Err(_) => s.relisten_at = Some(now + RETRY_NS),
            }
        }
        if let Some(l) = &s.listener {
            // A new connection replaces the old one.
            while let Ok((stream, _)) = l.accept() {
                if let Ok(cl) = Client::new(stream, self.protocol) {
                    s.client = Some(cl);
                    bump(&self.shared.counters.tracker_connections_accepted, 1);
                }
            }
        }
        if s.client.as_mut().is_some_and(|cl| !cl.alive()) {
            s.client = None;
        }
    }

    /// Sends (or counts as dropped) every report due at `now`.
    fn send_due(&self, s: &mut TrackerState, now: i64) {
        let c = &self.shared.counters;
        let reports = &self.sim.tracker;
        while !s.done {
            let report = &reports[s.next];
            let t_ns = report.t.0.saturating_add(self.timeline.offset_ns(s.pass));
            if t_ns > now {
                break;
            }
            let mut gone = false;
            let audible = !(s.silent_from..s.silent_until).contains(&t_ns);
            let sent = match &mut s.client {
                Some(cl) if audible => {
                    let report = TrackerReport {
                        t: Timestamp(t_ns),
                        ..*report
                    };
                    self.send(cl, &report).unwrap_or_else(|()| {
                        gone = true;
                        false
                    })
                }
                _ => false,
            };
            if gone {
                s.client = None;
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
            s.next += 1;
            if s.next == reports.len() {
                s.next = 0;
                s.pass += 1;
                if !self.timeline.looping {
                    s.done = true;
                    self.shared.tracker_done.store(true, Ordering::Relaxed);
                }
            }
        }
    }

    /// Sends one report, its time already the device time: as an emScon
    /// point or beam break, else as a text line. `Ok(false)` when it was
    /// not sent (see [`Client::send_emscon`], [`Client::send`]; a report
    /// the text encoder refuses), `Err` when the connection is gone.
    fn send(&self, cl: &mut Client, report: &TrackerReport) -> Result<bool, ()> {
        if cl.emscon.is_some() {
            return cl.send_emscon(report);
        }
        let mut buf = [0u8; MAX_LINE_LEN + 1];
        match encode_tracker_line(report, self.unit, false, &mut buf) {
            Ok(n) => cl.send(&buf[..n]),
            Err(_) => Ok(false),
        }
    }

    /// The next deadline: the next report, fault or re-listen, at most
    /// [`POLL_INTERVAL`] away (the stop flag and new connections).
    fn wake_at(&self, s: &TrackerState, now: i64) -> i64 {
        let mut wake = now + POLL_INTERVAL.as_nanos() as i64;
        if !s.done {
            let t_ns = self.sim.tracker[s.next]
                .t
                .0
                .saturating_add(self.timeline.offset_ns(s.pass));
            wake = wake.min(t_ns);
        }
        if let Some((at, _)) = self.faults.get(s.next_fault) {
            wake = wake.min(*at);
        }
        if let Some(at) = s.relisten_at {
            wake = wake.min(at);
        }
        wake
    }
}
