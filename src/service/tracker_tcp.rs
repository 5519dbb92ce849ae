//! The tracker source: a TCP client of the tracker (or its bridge)
//! speaking the `text` protocol or Leica's emScon TPI (`emscon`).
//!
//! With `emscon` the daemon talks as well as listens: at every connection
//! it sends the start-up sequence and, while streaming, polls the
//! measurement status and re-arms after a beam break
//! (`trackfuse_protocol::emscon::EmsconClient`, which owns the session; this task
//! only moves its bytes and calls its timer every [`EMSCON_TICK`]). Fixes
//! are stamped on arrival (the notes do not say what emScon's time fields
//! are); a beam break reported by the tracker sends a `lost` report at
//! once. The silence rule below applies only once points stream: during
//! the start-up sequence `Initialize` may keep the tracker busy, silent,
//! for tens of seconds, and the session's own command timeout judges it.
//!
//! The daemon connects to `tracker.connect`; when the connection is
//! refused, reset or closed, or stays silent for [`SILENCE_RECONNECT`],
//! it reconnects after a capped exponential backoff with jitter
//! ([`Backoff`]). Losing the connection sends a `lost` report stamped
//! with the time of the loss, so the fusion switches to dead reckoning at
//! the next AHRS sample instead of waiting for `tracker.timeout_ms`.
//! Silence shorter than that is not a reason to reconnect: a tracker whose
//! beam is broken may legitimately say nothing, and the fusion task's
//! timeout already handles it.

use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;

use tokio::io::AsyncReadExt;
use tokio::net::TcpStream;
use tokio::sync::mpsc::Sender;
use tokio::time::MissedTickBehavior;

use crate::service::SourceEvent;
use crate::service::backoff::Backoff;
use crate::service::capture::CaptureTap;
use crate::service::clock::HostClock;
use crate::service::ratelimit::RateLimit;
use crate::service::source::{SourceLog, suppressed};
use crate::service::status::{Metrics, Status};
use trackfuse_core::clock::ClockMap;
use trackfuse_core::samples::TrackerReport;
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::device::TrackerProtocol;
use trackfuse_protocol::emscon::{ClientPhase, EmsconClient, EmsconEvent, EmsconSettings};
use trackfuse_protocol::tracker_text::LengthUnit;
use trackfuse_protocol::tracker_text::TrackerTextDecoder;

/// A connection that delivers nothing for this long is dropped and made
/// again (a half-open TCP connection after a bridge reboot looks exactly
/// like this).
pub const SILENCE_RECONNECT: Duration = Duration::from_secs(2);

/// How long a connection attempt may take.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(1);

/// How often the emScon session's timers run (its poll is 200 ms, its
/// re-arm delay 500 ms).
pub const EMSCON_TICK: Duration = Duration::from_millis(20);

#[derive(Debug, Clone)]
pub struct TrackerSettings {
    pub connect: SocketAddr,
    pub protocol: TrackerProtocol,
    pub unit: LengthUnit,
    /// `tracker.latency_ms` in ns.
    pub latency_ns: i64,
    /// `[record] raw`: where every read goes as it is.
    pub capture: Option<CaptureTap>,
}

/// The tracker task: runs until the daemon stops.
pub async fn run(
    settings: TrackerSettings,
    tx: Sender<SourceEvent>,
    clock: HostClock,
    status: Arc<Status>,
) {
    let decoder = match settings.protocol {
        TrackerProtocol::Emscon => {
            TrackerDecoder::Emscon(EmsconClient::new(EmsconSettings::default()))
        }
        TrackerProtocol::Text => TrackerDecoder::Text(TrackerTextDecoder::new(settings.unit)),
    };
    let mut source = TrackerSource {
        decoder,
        emscon_last_device_t: None,
        failed_commands: RateLimit::per_second(),
        clock_map: ClockMap::default(),
        latency_ns: settings.latency_ns,
        capture: settings.capture.clone(),
        tx,
        clock,
        status,
        log: SourceLog::new("tracker"),
    };
    let mut backoff = Backoff::new(clock.now().0 as u64);
    let mut failures = RateLimit::new(10_000_000_000);
    loop {
        let attempt =
            tokio::time::timeout(CONNECT_TIMEOUT, TcpStream::connect(settings.connect)).await;
        match attempt {
            Ok(Ok(stream)) => {
                let _ = stream.set_nodelay(true);
                tracing::info!("tracker {} connected", settings.connect);
                Metrics::add(&source.status.metrics.tracker_connects, 1);
                source.status.metrics.tracker_connected.store(true, Relaxed);
                if let Some(tap) = &source.capture {
                    tap.open(source.clock.now());
                }
                failures = RateLimit::new(10_000_000_000);
                let (why, delivered) = source.read_until_lost(stream).await;
                source
                    .status
                    .metrics
                    .tracker_connected
                    .store(false, Relaxed);
                source.lost();
                if delivered {
                    backoff.reset();
                }
                tracing::warn!(
                    "tracker {} connection lost ({why}); reconnecting",
                    settings.connect
                );
            }
            Ok(Err(e)) => {
                if let Some(n) = failures.check(source.clock.now()) {
                    tracing::warn!(
                        "cannot connect to tracker {}: {e}; retrying{}",
                        settings.connect,
                        suppressed(n)
                    );
                }
            }
            Err(_) => {
                if let Some(n) = failures.check(source.clock.now()) {
                    tracing::warn!(
                        "cannot connect to tracker {}: no answer within {} s; retrying{}",
                        settings.connect,
                        CONNECT_TIMEOUT.as_secs(),
                        suppressed(n)
                    );
                }
            }
        }
        tokio::time::sleep(backoff.next_delay()).await;
    }
}

/// The tracker's protocol. One per source for the life of the process:
/// the variants' sizes differ, a box would buy nothing.
#[allow(clippy::large_enum_variant)]
enum TrackerDecoder {
    Text(TrackerTextDecoder),
    Emscon(EmsconClient),
}

/// What an emScon session asks of the connection.
enum Verdict {
    Keep,
    Reconnect(String),
}

struct TrackerSource {
    decoder: TrackerDecoder,
    /// The device time of the previous emScon point used as a clock.
    emscon_last_device_t: Option<Timestamp>,
    failed_commands: RateLimit,
    clock_map: ClockMap,
    latency_ns: i64,
    capture: Option<CaptureTap>,
    tx: Sender<SourceEvent>,
    clock: HostClock,
    status: Arc<Status>,
    log: SourceLog,
}

impl TrackerSource {
    /// Reads until the connection ends; returns why, and whether it
    /// delivered any report.
    async fn read_until_lost(&mut self, mut stream: TcpStream) -> (String, bool) {
        if let TrackerDecoder::Emscon(client) = &mut self.decoder {
            client.connected(self.clock.now());
            self.emscon_last_device_t = None;
            return self.run_emscon(stream).await;
        }
        let mut buf = [0u8; 4096];
        let mut delivered = false;
        loop {
            match tokio::time::timeout(SILENCE_RECONNECT, stream.read(&mut buf)).await {
                Ok(Ok(0)) => return ("closed by the tracker".into(), delivered),
                Ok(Ok(n)) => delivered |= self.on_bytes(&buf[..n]),
                Ok(Err(e)) => return (e.to_string(), delivered),
                Err(_) => {
                    return (
                        format!("silent for {} s", SILENCE_RECONNECT.as_secs()),
                        delivered,
                    );
                }
            }
        }
    }

    /// The emScon session on one connection: bytes both ways, the
    /// session's timers, the silence rule while streaming.
    async fn run_emscon(&mut self, stream: TcpStream) -> (String, bool) {
        let mut buf = [0u8; 4096];
        let mut delivered = false;
        let mut tick = tokio::time::interval(EMSCON_TICK);
        tick.set_missed_tick_behavior(MissedTickBehavior::Delay);
        let mut last_bytes = tokio::time::Instant::now();
        loop {
            if let Err(e) = self.flush_emscon(&stream) {
                return (e.to_string(), delivered);
            }
            let wants_write =
                matches!(&self.decoder, TrackerDecoder::Emscon(c) if !c.pending().is_empty());
            tokio::select! {
                ready = stream.readable() => match ready.and_then(|()| stream.try_read(&mut buf)) {
                    Ok(0) => return ("closed by the tracker".into(), delivered),
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {}
                    Ok(n) => {
                        last_bytes = tokio::time::Instant::now();
                        let (any, verdict) = self.on_emscon_bytes(&buf[..n]);
                        delivered |= any;
                        if let Verdict::Reconnect(why) = verdict {
                            return (why, delivered);
                        }
                    }
                    Err(e) => return (e.to_string(), delivered),
                },
                ready = stream.writable(), if wants_write => {
                    if let Err(e) = ready {
                        return (e.to_string(), delivered);
                    }
                }
                _ = tick.tick() => {
                    let now = self.clock.now();
                    let TrackerDecoder::Emscon(client) = &mut self.decoder else {
                        unreachable!("run_emscon runs an emScon session");
                    };
                    if let Some(event) = client.tick(now) {
                        self.on_emscon_event(event, now);
                    }
                    let streaming = matches!(&self.decoder, TrackerDecoder::Emscon(c) if c.phase() == ClientPhase::Streaming);
                    if streaming && last_bytes.elapsed() > SILENCE_RECONNECT {
                        return (
                            format!("silent for {} s", SILENCE_RECONNECT.as_secs()),
                            delivered,
                        );
                    }
                }
            }
        }
    }

    /// Writes what the session has queued, as far as the socket takes it.
    fn flush_emscon(&mut self, stream: &TcpStream) -> std::io::Result<()> {
        let TrackerDecoder::Emscon(client) = &mut self.decoder else {
            return Ok(());
        };
        while !client.pending().is_empty() {
            match stream.try_write(client.pending()) {
                Ok(0) => return Err(std::io::ErrorKind::WriteZero.into()),
                Ok(n) => client.consumed(n),
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => return Ok(()),
                Err(e) => return Err(e),
            }
        }
        Ok(())
    }

    fn on_emscon_bytes(&mut self, bytes: &[u8]) -> (bool, Verdict) {
        let arrival = self.clock.now();
        if let Some(tap) = &self.capture {
            tap.data(arrival, bytes);
        }
        let mut any = false;
        let mut verdict = Verdict::Keep;
        let TrackerDecoder::Emscon(client) = &mut self.decoder else {
            return (false, verdict);
        };
        // Events are handled as they come (a packet of many points gives
        // many fixes); the client is borrowed meanwhile, so the handler
        // gets the parts of `self` it needs.
        let Self {
            latency_ns,
            clock_map,
            emscon_last_device_t,
            tx,
            status,
            log,
            failed_commands,
            ..
        } = self;
        client.feed(bytes, arrival, |event| {
            let host = match event {
                EmsconEvent::Fix {
                    device_time: (seconds, micros),
                    ..
                } => match emscon_device_time(seconds, micros, *emscon_last_device_t) {
                    DeviceTimeUse::Clock(device_t) => {
                        *emscon_last_device_t = Some(device_t);
                        clock_map.map(device_t, arrival)
                    }
                    DeviceTimeUse::Restarted(device_t) => {
                        clock_map.clear();
                        *emscon_last_device_t = Some(device_t);
                        clock_map.map(device_t, arrival)
                    }
                    DeviceTimeUse::Arrival => arrival,
                },
                _ => arrival,
            };
            let t = Timestamp(host.0.saturating_sub(*latency_ns));
            if let Some(report) = event.tracker_report(t) {
                any = true;
                Metrics::add(&status.metrics.tracker_reports, 1);
                log.forward(tx, SourceEvent::Tracker(report), status, arrival);
            }
            match event {
                EmsconEvent::ServerClosing { change } => {
                    verdict = Verdict::Reconnect(format!(
                        "the emScon server is closing (status change {change})"
                    ));
                }
                EmsconEvent::Desync { size } => {
                    verdict = Verdict::Reconnect(format!(
                        "unframeable emScon stream (packet size {size})"
                    ));
                }
                other => describe_emscon_event(other, failed_commands, arrival),
            }
        });
        (any, verdict)
    }

    fn on_emscon_event(&mut self, event: EmsconEvent, now: Timestamp) {
        describe_emscon_event(event, &mut self.failed_commands, now);
    }

    fn on_bytes(&mut self, bytes: &[u8]) -> bool {
        let arrival = self.clock.now();
        if let Some(tap) = &self.capture {
            tap.data(arrival, bytes);
        }
        let mut any = false;
        let Self {
            decoder: TrackerDecoder::Text(decoder),
            clock_map,
            latency_ns,
            tx,
            status,
            log,
            ..
        } = self
        else {
            return false;
        };
        decoder.feed(bytes, |report| {
            any = true;
            let host = clock_map.map(report.t, arrival);
            let report = TrackerReport {
                t: Timestamp(host.0.saturating_sub(*latency_ns)),
                ..report
            };
            Metrics::add(&status.metrics.tracker_reports, 1);
            log.forward(tx, SourceEvent::Tracker(report), status, arrival);
        });
        log.note_decoder(
            decoder.counters(),
            &status.metrics.tracker_bad_lines,
            arrival,
        );
        any
    }

    /// The connection is gone: the beam counts as lost from now on.
    fn lost(&mut self) {
        match &mut self.decoder {
            TrackerDecoder::Text(d) => d.reset(),
            // The next connection starts a new session.
            TrackerDecoder::Emscon(_) => {}
        }
        let now = self.clock.now();
        if let Some(tap) = &self.capture {
            tap.close(now);
        }
        let report = TrackerReport {
            t: Timestamp(now.0.saturating_sub(self.latency_ns)),
            position: None,
        };
        let _ = self.tx.try_send(SourceEvent::Tracker(report));
    }
}

/// Logs what an emScon session reports besides fixes.
fn describe_emscon_event(event: EmsconEvent, failed: &mut RateLimit, now: Timestamp) {
    match event {
        EmsconEvent::Ready => tracing::info!("tracker: emScon start-up done, measuring"),
        EmsconEvent::BeamBroken { reason } => {
            tracing::info!("tracker: beam broken ({reason:?}); re-arming")
        }
        EmsconEvent::CommandFailed { command, status } => {
            if let Some(n) = failed.check(now) {
                tracing::warn!(
                    "tracker: emScon command {command:?} failed with status {status}; the start-up sequence restarts{}",
                    suppressed(n)
                );
            }
        }
        EmsconEvent::Fix { .. }
        | EmsconEvent::ServerClosing { .. }
        | EmsconEvent::Desync { .. } => {}
    }
}

/// How an emScon point's time fields are used.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DeviceTimeUse {
    /// As the tracker's clock (seconds, microseconds), mapped onto the
    /// host's like the text protocol's `t_s`.
    Clock(Timestamp),
    /// As a clock that started again (more than a second back): the
    /// mapping starts afresh.
    Restarted(Timestamp),
    /// Not a clock here (out of range, or not rising): stamped on arrival.
    Arrival,
}

/// The notes read `lTime1`/`lTime2` as seconds and microseconds of the
/// controller's clock but could not confirm it (docs/protocol-emscon.md).
/// Used as a clock only while they behave like one: microseconds below
/// 10^6 and the time rising from point to point; otherwise the point is
/// stamped on arrival, which is always safe but carries the network's
/// jitter.
fn emscon_device_time(seconds: i32, micros: i32, last: Option<Timestamp>) -> DeviceTimeUse {
    if seconds < 0 || !(0..1_000_000).contains(&micros) {
        return DeviceTimeUse::Arrival;
    }
    let t = Timestamp(i64::from(seconds) * 1_000_000_000 + i64::from(micros) * 1_000);
    match last {
        Some(l) if t.0 > l.0 => DeviceTimeUse::Clock(t),
        Some(l) if l.0 - t.0 > 1_000_000_000 => DeviceTimeUse::Restarted(t),
        Some(_) => DeviceTimeUse::Arrival,
        None => DeviceTimeUse::Clock(t),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn emscon_times_are_a_clock_only_while_they_behave_like_one() {
        let t = |s: i64, us: i64| Timestamp(s * 1_000_000_000 + us * 1_000);
        assert_eq!(
            emscon_device_time(10, 500_000, None),
            DeviceTimeUse::Clock(t(10, 500_000))
        );
        let last = Some(t(10, 500_000));
        assert_eq!(
            emscon_device_time(10, 510_000, last),
            DeviceTimeUse::Clock(t(10, 510_000))
        );
        // Not rising: the fields are not a clock (a tracker sending 0).
        assert_eq!(
            emscon_device_time(10, 500_000, last),
            DeviceTimeUse::Arrival
        );
        assert_eq!(
            emscon_device_time(10, 400_000, last),
            DeviceTimeUse::Arrival
        );
        // Far back: the controller restarted.
        assert_eq!(
            emscon_device_time(2, 0, last),
            DeviceTimeUse::Restarted(t(2, 0))
        );
        // Out of range.
        assert_eq!(
            emscon_device_time(10, 1_000_000, last),
            DeviceTimeUse::Arrival
        );
        assert_eq!(emscon_device_time(-1, 0, last), DeviceTimeUse::Arrival);
    }
}
