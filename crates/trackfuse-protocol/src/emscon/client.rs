//! The daemon's side of an emScon session ([`EmsconClient`]): its
//! settings, the start-up sequence, one command at a time, then points as
//! fixes, beam-break detection (unsolicited error packets, the polled
//! `ReflectorFound` bit) and the re-arm; with the events it reports and the
//! counts it keeps. Sans-I/O: the caller owns the socket and the clock.

use nalgebra::Vector3;

use trackfuse_core::samples::TrackerReport;
use trackfuse_core::time::Timestamp;

use super::wire::{
    CS_RHR, Command, CommandPacket, Decoded, DecoderCounters, EmsconDecoder, MAX_COMMAND_LEN,
    MEAS_ALL_OK, MODE_CONTINUOUS_TIME, MultiMeasResult, Packet, STATUS_OK, SystemSettings, msi,
    ssc,
};

/// Not an `ES_ResultStatus`: what [`EmsconEvent::CommandFailed`] carries
/// when a command got no answer within the settings' timeout.
pub const STATUS_TIMEOUT: i32 = -1;

/// The client's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EmsconSettings {
    /// `lTimeSeparation` of `SetContinuousTimeModeParams`: the time
    /// between points, ms (the unit is UNCERTAIN in the notes).
    pub time_separation_ms: i32,
    /// Send `Initialize` in the start-up sequence.
    pub initialize: bool,
    /// `SystemSettingsDataT.weatherMonitorStatus`: 2 reads the weather
    /// station and corrects refraction.
    pub weather_monitor_status: i32,
    /// From a beam break to the re-arm (`StopMeasurement`,
    /// `StartMeasurement`), ns.
    pub rearm_delay_ns: i64,
    /// Period of the `GetMeasurementStatusInfo` poll while streaming, ns;
    /// 0 turns the poll off.
    pub status_poll_ns: i64,
    /// From a failed start-up command to the sequence's restart, ns.
    pub retry_delay_ns: i64,
    /// An unanswered command counts as failed after this long, ns (long:
    /// `Initialize` moves the head and can take tens of seconds).
    pub command_timeout_ns: i64,
    /// Send `FindReflector` (at the distance of the last fix) before
    /// `StartMeasurement` on a re-arm.
    pub find_reflector_on_rearm: bool,
}

impl Default for EmsconSettings {
    fn default() -> Self {
        Self {
            time_separation_ms: 10,
            initialize: true,
            weather_monitor_status: 2,
            rearm_delay_ns: 500_000_000,
            status_poll_ns: 200_000_000,
            retry_delay_ns: 2_000_000_000,
            command_timeout_ns: 60_000_000_000,
            find_reflector_on_rearm: false,
        }
    }
}

impl EmsconSettings {
    /// The command packet the client sends for `command`; `distance_m` is
    /// the last fix's distance from the tracker (for `FindReflector`).
    pub fn packet(&self, command: Command, distance_m: f64) -> CommandPacket {
        match command {
            Command::SetUnits => CommandPacket::SetUnits {
                length: 0,
                angle: 0,
                temperature: 0,
                pressure: 0,
                humidity: 0,
            },
            Command::Initialize => CommandPacket::Initialize,
            Command::SetMeasurementMode => CommandPacket::SetMeasurementMode {
                mode: MODE_CONTINUOUS_TIME,
            },
            Command::SetContinuousTimeModeParams => CommandPacket::SetContinuousTimeModeParams {
                time_separation: self.time_separation_ms,
                number_of_points: 0,
                use_region: false,
                region_type: 0,
            },
            Command::SetCoordinateSystemType => {
                CommandPacket::SetCoordinateSystemType { kind: CS_RHR }
            }
            Command::SetSystemSettings => CommandPacket::SetSystemSettings(SystemSettings {
                weather_monitor_status: self.weather_monitor_status,
                // The daemon's own alignment maps the tracker frame to n:
                // the tracker's transformations stay off so its frame
                // cannot change behind the alignment's back.
                apply_transformation_params: false,
                apply_station_orientation_params: false,
                keep_last_position: true,
                send_unsolicited_messages: true,
                send_reflector_position_data: true,
                try_measurement_mode: false,
                has_nivel: false,
                has_video_camera: false,
            }),
            Command::StartMeasurement => CommandPacket::StartMeasurement,
            Command::StopMeasurement => CommandPacket::StopMeasurement,
            Command::FindReflector => CommandPacket::FindReflector {
                approx_distance: distance_m,
            },
            Command::GetMeasurementStatusInfo => CommandPacket::GetMeasurementStatusInfo,
        }
    }
}

/// The start-up sequence (tracker.md section 1.4), one command at a time.
pub const STARTUP: [Command; 7] = [
    Command::SetUnits,
    Command::Initialize,
    Command::SetMeasurementMode,
    Command::SetContinuousTimeModeParams,
    Command::SetCoordinateSystemType,
    Command::SetSystemSettings,
    Command::StartMeasurement,
];

/// The re-arm after a beam break. `StopMeasurement`'s status is ignored
/// (the tracker may have stopped already); `FindReflector` only with
/// [`EmsconSettings::find_reflector_on_rearm`] and a fix seen.
pub const REARM: [Command; 3] = [
    Command::StopMeasurement,
    Command::FindReflector,
    Command::StartMeasurement,
];

/// Why the client reported a beam break.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BeamBreak {
    /// An `ErrorResponseT` while streaming (the error numbers of a beam
    /// break are not known, so any error counts).
    Error { command: i32, status: i32 },
    /// The polled `lMeasurementStatusInfo` lacks `ReflectorFound`.
    ReflectorNotFound { info: i32 },
}

/// What the client tells the daemon.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EmsconEvent {
    /// The start-up sequence completed: points follow. Once per
    /// connection.
    Ready,
    /// A point with status AllOK: the reflector in the tracker frame,
    /// right-handed X, Y, Z in metres. `device_time` is `(lTime1,
    /// lTime2)` as sent (meaning UNCERTAIN): the daemon stamps fixes on
    /// arrival.
    Fix {
        position: Vector3<f64>,
        device_time: (i32, i32),
    },
    /// The beam broke: no fixes until the re-arm brings them back. Once
    /// per break (a re-arm that does not bring fixes back is not a second
    /// break).
    BeamBroken { reason: BeamBreak },
    /// A start-up command failed (or got no answer: `status` is
    /// [`STATUS_TIMEOUT`]); the sequence restarts after
    /// [`EmsconSettings::retry_delay_ns`].
    CommandFailed { command: Command, status: i32 },
    /// `SystemStatusChange` ServerClosing or TPConnectionClosing: the
    /// caller reconnects.
    ServerClosing { change: i32 },
    /// The stream cannot be framed (see
    /// [`Frame::Desync`](super::Frame::Desync)): the caller reconnects.
    Desync { size: i32 },
}

impl EmsconEvent {
    /// The engine's report of a fix or a beam break, stamped `t`.
    pub fn tracker_report(&self, t: Timestamp) -> Option<TrackerReport> {
        match *self {
            EmsconEvent::Fix { position, .. } => Some(TrackerReport {
                t,
                position: Some(position),
            }),
            EmsconEvent::BeamBroken { .. } => Some(TrackerReport { t, position: None }),
            _ => None,
        }
    }
}

/// Where the session is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ClientPhase {
    /// Before [`EmsconClient::connected`].
    Disconnected,
    /// The start-up sequence is running.
    StartUp,
    /// A start-up command failed; waiting to restart the sequence.
    RetryWait,
    Streaming,
    /// After a beam break: waiting for the re-arm delay or its answers.
    Rearming,
    /// ServerClosing or a desync: nothing more is sent; reconnect.
    Closed,
}

/// What the client counted (the decoder's counts apart).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ClientCounters {
    pub fixes: u64,
    /// Points not used: status other than AllOK, a result status other
    /// than OK, or non-finite coordinates.
    pub points_rejected: u64,
    /// Points that came before the start-up sequence completed (their
    /// units and frame are not yet ours).
    pub points_before_ready: u64,
    pub commands_sent: u64,
    /// Start-up commands answered with a status other than OK.
    pub command_failures: u64,
    pub command_timeouts: u64,
    pub polls: u64,
    /// Poll answers with a non-OK status or too short to carry the info.
    pub poll_failures: u64,
    /// Breaks detected (reported or not).
    pub beam_breaks: u64,
    /// Re-arms whose `StartMeasurement` was answered OK.
    pub rearms: u64,
    /// Re-arm commands that failed; retried after the re-arm delay.
    pub rearm_failures: u64,
    /// Breaks ended by fixes arriving before the re-arm was sent.
    pub streams_resumed: u64,
    /// Answers to no outstanding command.
    pub unexpected_answers: u64,
    /// Error packets outside streaming that answer no command.
    pub errors_ignored: u64,
    /// Other system status changes.
    pub status_changes: u64,
    pub single_results: u64,
    pub reflector_positions: u64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    Disconnected,
    StartUp { step: usize },
    RetryWait { at: Timestamp },
    Streaming,
    RearmWait { at: Timestamp },
    Rearming { step: usize },
    Closed,
}

/// Output room: one command is outstanding at a time, so one fits always.
const CLIENT_OUT_LEN: usize = 2 * MAX_COMMAND_LEN;

#[derive(Debug, Clone)]
struct Session {
    settings: EmsconSettings,
    phase: Phase,
    /// The command awaiting its answer and when it was queued.
    outstanding: Option<(Command, Timestamp)>,
    out: [u8; CLIENT_OUT_LEN],
    out_len: usize,
    next_poll: Timestamp,
    /// A fix came since the last reported break (or since Ready).
    fix_since_break: bool,
    last_distance_m: Option<f64>,
    counters: ClientCounters,
}

fn after(now: Timestamp, ns: i64) -> Timestamp {
    Timestamp(now.0.saturating_add(ns))
}

impl Session {
    fn send(&mut self, command: Command, now: Timestamp) {
        let mut p = [0; MAX_COMMAND_LEN];
        let n = self
            .settings
            .packet(command, self.last_distance_m.unwrap_or(0.0))
            .encode(&mut p);
        // Room is certain (one command at a time); the check only keeps
        // a broken invariant from panicking.
        if let Some(dst) = self.out.get_mut(self.out_len..self.out_len + n) {
            dst.copy_from_slice(&p[..n]);
            self.out_len += n;
        }
        self.outstanding = Some((command, now));
        self.counters.commands_sent += 1;
    }

    fn close(&mut self) {
        self.phase = Phase::Closed;
        self.outstanding = None;
        self.out_len = 0;
    }

    fn start_streaming(&mut self, now: Timestamp) {
        self.phase = Phase::Streaming;
        self.next_poll = after(now, self.settings.status_poll_ns);
    }

    /// Sends start-up step `step` or the next one that applies; at the
    /// end, streaming.
    fn advance_startup(&mut self, step: usize, now: Timestamp, f: &mut impl FnMut(EmsconEvent)) {
        let next = (step..STARTUP.len())
            .find(|&s| STARTUP[s] != Command::Initialize || self.settings.initialize);
        match next {
            Some(s) => {
                self.phase = Phase::StartUp { step: s };
                self.send(STARTUP[s], now);
            }
            None => {
                self.start_streaming(now);
                self.fix_since_break = true;
                f(EmsconEvent::Ready);
            }
        }
    }

    fn advance_rearm(&mut self, step: usize, now: Timestamp) {
        let find = self.settings.find_reflector_on_rearm && self.last_distance_m.is_some();
        let next = (step..REARM.len()).find(|&s| REARM[s] != Command::FindReflector || find);
        match next {
            Some(s) => {
                self.phase = Phase::Rearming { step: s };
                self.send(REARM[s], now);
            }
            None => {
                self.counters.rearms += 1;
                self.start_streaming(now);
            }
        }
    }

    fn rearm_failed(&mut self, now: Timestamp) {
        self.counters.rearm_failures += 1;
        self.phase = Phase::RearmWait {
            at: after(now, self.settings.rearm_delay_ns),
        };
    }

    fn beam_broken(&mut self, reason: BeamBreak, now: Timestamp, f: &mut impl FnMut(EmsconEvent)) {
        self.counters.beam_breaks += 1;
        self.phase = Phase::RearmWait {
            at: after(now, self.settings.rearm_delay_ns),
        };
        if self.fix_since_break {
            self.fix_since_break = false;
            f(EmsconEvent::BeamBroken { reason });
        }
    }

    fn startup_failed(
        &mut self,
        command: Command,
        status: i32,
        now: Timestamp,
        f: &mut impl FnMut(EmsconEvent),
    ) {
        self.counters.command_failures += 1;
        self.phase = Phase::RetryWait {
            at: after(now, self.settings.retry_delay_ns),
        };
        f(EmsconEvent::CommandFailed { command, status });
    }

    /// Takes the outstanding command if `code` names it.
    fn take_outstanding(&mut self, code: i32) -> Option<Command> {
        let (command, _) = self.outstanding.filter(|(c, _)| c.code() == code)?;
        self.outstanding = None;
        Some(command)
    }

    fn answer(
        &mut self,
        code: i32,
        status: i32,
        info: Option<i32>,
        now: Timestamp,
        f: &mut impl FnMut(EmsconEvent),
    ) {
        let Some(command) = self.take_outstanding(code) else {
            self.counters.unexpected_answers += 1;
            return;
        };
        match self.phase {
            Phase::StartUp { step } => {
                if status == STATUS_OK {
                    self.advance_startup(step + 1, now, f);
                } else {
                    self.startup_failed(command, status, now, f);
                }
            }
            Phase::Rearming { step } => {
                if status == STATUS_OK || command == Command::StopMeasurement {
                    self.advance_rearm(step + 1, now);
                } else {
                    self.rearm_failed(now);
                }
            }
            Phase::Streaming if command == Command::GetMeasurementStatusInfo => match info {
                Some(info) if status == STATUS_OK => {
                    if info & msi::REFLECTOR_FOUND == 0 {
                        self.beam_broken(BeamBreak::ReflectorNotFound { info }, now, f);
                    }
                }
                _ => self.counters.poll_failures += 1,
            },
            _ => {}
        }
    }

    fn error(&mut self, code: i32, status: i32, now: Timestamp, f: &mut impl FnMut(EmsconEvent)) {
        // An error naming the outstanding command is its answer.
        let answered = self.take_outstanding(code);
        match (self.phase, answered) {
            (Phase::StartUp { .. }, Some(command)) => self.startup_failed(command, status, now, f),
            (Phase::Streaming, _) => self.beam_broken(
                BeamBreak::Error {
                    command: code,
                    status,
                },
                now,
                f,
            ),
            (Phase::Rearming { step }, Some(Command::StopMeasurement)) => {
                self.advance_rearm(step + 1, now)
            }
            (Phase::Rearming { .. }, Some(_)) => self.rearm_failed(now),
            // Already broken, or before the stream: nothing to end.
            _ => self.counters.errors_ignored += 1,
        }
    }

    fn points(
        &mut self,
        result: &MultiMeasResult<'_>,
        now: Timestamp,
        f: &mut impl FnMut(EmsconEvent),
    ) {
        let n = result.len() as u64;
        match self.phase {
            Phase::Streaming | Phase::RearmWait { .. } | Phase::Rearming { .. } => {}
            _ => {
                self.counters.points_before_ready += n;
                return;
            }
        }
        if result.header.status != STATUS_OK {
            self.counters.points_rejected += n;
            return;
        }
        for v in result.points() {
            if v.status != MEAS_ALL_OK || !v.value.iter().all(|x| x.is_finite()) {
                self.counters.points_rejected += 1;
                continue;
            }
            if let Phase::RearmWait { .. } = self.phase {
                // The stream came back by itself: no re-arm needed.
                self.counters.streams_resumed += 1;
                self.start_streaming(now);
            }
            self.counters.fixes += 1;
            self.fix_since_break = true;
            self.last_distance_m = Some(v.value.norm());
            f(EmsconEvent::Fix {
                position: v.value,
                device_time: (v.time1, v.time2),
            });
        }
    }

    fn handle(&mut self, d: Decoded<'_>, now: Timestamp, f: &mut impl FnMut(EmsconEvent)) {
        if self.phase == Phase::Closed || self.phase == Phase::Disconnected {
            return;
        }
        let packet = match d {
            Decoded::Desync { size } => {
                self.close();
                f(EmsconEvent::Desync { size });
                return;
            }
            Decoded::Packet(p) => p,
        };
        match packet {
            Packet::CommandAnswer { command, status } => self.answer(command, status, None, now, f),
            Packet::MeasurementStatusInfo { status, info, .. } => self.answer(
                Command::GetMeasurementStatusInfo.code(),
                status,
                Some(info),
                now,
                f,
            ),
            Packet::Error { command, status } => self.error(command, status, now, f),
            Packet::MultiMeasResult(r) => self.points(&r, now, f),
            Packet::SystemStatusChange { change } => {
                if change == ssc::SERVER_CLOSING || change == ssc::TP_CONNECTION_CLOSING {
                    self.close();
                    f(EmsconEvent::ServerClosing { change });
                } else {
                    self.counters.status_changes += 1;
                }
            }
            Packet::SingleMeasResult { .. } => self.counters.single_results += 1,
            Packet::ReflectorPosResult { .. } => self.counters.reflector_positions += 1,
        }
    }

    fn tick(&mut self, now: Timestamp) -> Option<EmsconEvent> {
        if let Some((command, sent)) = self.outstanding
            && now.0.saturating_sub(sent.0) > self.settings.command_timeout_ns
        {
            self.outstanding = None;
            self.counters.command_timeouts += 1;
            match self.phase {
                Phase::StartUp { .. } => {
                    let mut event = None;
                    self.startup_failed(command, STATUS_TIMEOUT, now, &mut |e| event = Some(e));
                    return event;
                }
                Phase::Rearming { .. } => self.rearm_failed(now),
                _ => {}
            }
        }
        if self.outstanding.is_some() {
            return None;
        }
        match self.phase {
            Phase::RetryWait { at } if now >= at => {
                self.advance_startup(0, now, &mut |_| {});
            }
            Phase::RearmWait { at } if now >= at => self.advance_rearm(0, now),
            Phase::Streaming if self.settings.status_poll_ns > 0 && now >= self.next_poll => {
                self.counters.polls += 1;
                self.next_poll = after(now, self.settings.status_poll_ns);
                self.send(Command::GetMeasurementStatusInfo, now);
            }
            _ => {}
        }
        None
    }
}

/// The daemon's emScon session (see the module documentation). The
/// caller owns the socket: it writes [`pending`](Self::pending) and
/// reports what it wrote with [`consumed`](Self::consumed), feeds what it
/// reads to [`feed`](Self::feed), and calls [`tick`](Self::tick)
/// regularly (every 10-50 ms) for the poll, the re-arm and the retries.
#[derive(Debug, Clone)]
pub struct EmsconClient {
    decoder: EmsconDecoder,
    session: Session,
}

impl EmsconClient {
    pub fn new(settings: EmsconSettings) -> Self {
        Self {
            decoder: EmsconDecoder::new(),
            session: Session {
                settings,
                phase: Phase::Disconnected,
                outstanding: None,
                out: [0; CLIENT_OUT_LEN],
                out_len: 0,
                next_poll: Timestamp(0),
                fix_since_break: false,
                last_distance_m: None,
                counters: ClientCounters::default(),
            },
        }
    }

    pub fn settings(&self) -> &EmsconSettings {
        &self.session.settings
    }

    /// A (new) connection: forgets the old one's partial packet, output
    /// and state, and queues the start-up sequence's first command.
    pub fn connected(&mut self, now: Timestamp) {
        self.decoder.reset();
        let s = &mut self.session;
        s.out_len = 0;
        s.outstanding = None;
        s.fix_since_break = false;
        s.advance_startup(0, now, &mut |_| {});
    }

    /// Feeds bytes read from the tracker, `now` their arrival.
    pub fn feed(&mut self, bytes: &[u8], now: Timestamp, mut f: impl FnMut(EmsconEvent)) {
        let session = &mut self.session;
        self.decoder.feed(bytes, |d| session.handle(d, now, &mut f));
    }

    /// Timers: command timeout, the sequence's retry, the re-arm, the
    /// status poll. Returns the one event a timer can cause (a start-up
    /// command timing out).
    pub fn tick(&mut self, now: Timestamp) -> Option<EmsconEvent> {
        self.session.tick(now)
    }

    /// Bytes to write to the socket.
    pub fn pending(&self) -> &[u8] {
        &self.session.out[..self.session.out_len]
    }

    /// `n` bytes of [`pending`](Self::pending) were written.
    pub fn consumed(&mut self, n: usize) {
        let s = &mut self.session;
        let n = n.min(s.out_len);
        s.out.copy_within(n..s.out_len, 0);
        s.out_len -= n;
    }

    pub fn phase(&self) -> ClientPhase {
        match self.session.phase {
            Phase::Disconnected => ClientPhase::Disconnected,
            Phase::StartUp { .. } => ClientPhase::StartUp,
            Phase::RetryWait { .. } => ClientPhase::RetryWait,
            Phase::Streaming => ClientPhase::Streaming,
            Phase::RearmWait { .. } | Phase::Rearming { .. } => ClientPhase::Rearming,
            Phase::Closed => ClientPhase::Closed,
        }
    }

    /// The command awaiting its answer.
    pub fn outstanding(&self) -> Option<Command> {
        self.session.outstanding.map(|(c, _)| c)
    }

    pub fn counters(&self) -> &ClientCounters {
        &self.session.counters
    }

    pub fn decoder_counters(&self) -> DecoderCounters {
        self.decoder.counters()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::emscon::server::EmsconServer;
    use crate::emscon::wire::tests::{MULTI_HEX, header, hex, other_packet, point};
    use crate::emscon::wire::{
        BUFFER_LEN, FrameCounters, HEADER_LEN, MAX_PACKET_LEN, MEAS_VALUE_LEN, data_type,
        encode_error_response, encode_measurement_status_info, encode_multi_meas_result,
        encode_system_status_change, i32_at,
    };
    use proptest::prelude::*;

    const MS: i64 = 1_000_000;

    #[test]
    fn commands_round_trip_through_the_servers_parser() {
        let s = EmsconSettings::default();
        for c in Command::ALL {
            let packet = s.packet(c, 4.25);
            let mut buf = [0; MAX_COMMAND_LEN];
            let n = packet.encode(&mut buf);
            assert_eq!(i32_at(&buf, 0) as usize, n, "{c:?}");
            assert_eq!(CommandPacket::decode(&buf[..n]), Some(packet), "{c:?}");
            // One byte short is refused, not misread.
            if n > 12 {
                assert_eq!(CommandPacket::decode(&buf[..n - 1]), None, "{c:?}");
            }
        }
    }

    #[test]
    fn an_absurd_size_is_a_desync_and_nothing_after_it_is_decoded() {
        for size in [i32::MAX, -1, 0, 7, (MAX_PACKET_LEN + 1) as i32] {
            let mut c = EmsconClient::new(EmsconSettings::default());
            c.connected(Timestamp(0));
            let mut stream = Vec::new();
            stream.extend(size.to_le_bytes());
            stream.extend(3i32.to_le_bytes());
            stream.extend(hex(MULTI_HEX));
            let mut events = Vec::new();
            c.feed(&stream, Timestamp(0), |e| events.push(e));
            assert_eq!(events, [EmsconEvent::Desync { size }]);
            assert_eq!(c.phase(), ClientPhase::Closed);
            assert!(c.pending().is_empty());
            let dc = c.decoder_counters();
            assert_eq!(dc.frame.desyncs, 1);
            assert_eq!(dc.frame.ignored_bytes, MULTI_HEX.len() as u64 / 2);
            // A reconnect starts afresh.
            c.connected(Timestamp(1));
            assert_eq!(c.phase(), ClientPhase::StartUp);
            assert!(!c.pending().is_empty());
        }
        // The whole state is a few buffers, not a packet-sized allocation.
        assert!(std::mem::size_of::<EmsconClient>() < 2 * BUFFER_LEN);
    }

    /// Client and server joined in memory, on a 10 ms clock; the server
    /// sends one point per tick while it streams.
    struct Link {
        client: EmsconClient,
        server: EmsconServer,
        now: Timestamp,
        k: i32,
        events: Vec<(Timestamp, EmsconEvent)>,
    }

    impl Link {
        fn new(settings: EmsconSettings) -> Self {
            let mut client = EmsconClient::new(settings);
            client.connected(Timestamp(0));
            Self {
                client,
                server: EmsconServer::new(),
                now: Timestamp(0),
                k: 0,
                events: Vec::new(),
            }
        }

        /// Connected and answered at time 0.
        fn started(settings: EmsconSettings) -> Self {
            let mut l = Self::new(settings);
            l.exchange();
            l
        }

        fn exchange(&mut self) {
            loop {
                let c = self.client.pending().to_vec();
                self.server.feed(&c);
                self.client.consumed(c.len());
                let s = self.server.pending().to_vec();
                let now = self.now;
                let events = &mut self.events;
                self.client.feed(&s, now, |e| events.push((now, e)));
                self.server.consumed(s.len());
                if c.is_empty() && s.is_empty() {
                    break;
                }
            }
        }

        fn run_until(&mut self, end_ms: i64) {
            while self.now.0 < end_ms * MS {
                self.now = Timestamp(self.now.0 + 10 * MS);
                self.k += 1;
                let p = point(
                    0,
                    self.k,
                    Vector3::new(1.0 + 1e-3 * f64::from(self.k), -2.0, 0.5),
                );
                self.server.push_points(&header(), &[p]);
                if let Some(e) = self.client.tick(self.now) {
                    self.events.push((self.now, e));
                }
                self.exchange();
            }
        }

        fn fixes_between(&self, from_ms: i64, to_ms: i64) -> usize {
            self.events
                .iter()
                .filter(|(t, e)| {
                    matches!(e, EmsconEvent::Fix { .. }) && t.0 >= from_ms * MS && t.0 < to_ms * MS
                })
                .count()
        }

        fn others(&self) -> Vec<(i64, EmsconEvent)> {
            self.events
                .iter()
                .filter(|(_, e)| !matches!(e, EmsconEvent::Fix { .. }))
                .map(|(t, e)| (t.0 / MS, *e))
                .collect()
        }
    }

    #[test]
    fn a_session_starts_streams_breaks_and_re_arms() {
        let mut l = Link::started(EmsconSettings::default());
        l.exchange();
        // The whole start-up sequence is answered at once in memory.
        assert_eq!(l.client.phase(), ClientPhase::Streaming);
        assert_eq!(l.events, [(Timestamp(0), EmsconEvent::Ready)]);
        let v = *l.server.view();
        assert_eq!(v.units, Some([0; 5]));
        assert!(v.initialized);
        assert_eq!(v.measurement_mode, Some(MODE_CONTINUOUS_TIME));
        assert_eq!(v.time_separation, Some(10));
        assert_eq!(v.coordinate_system, Some(CS_RHR));
        let s = v.system_settings.unwrap();
        assert!(s.send_unsolicited_messages && s.send_reflector_position_data);
        assert!(s.keep_last_position);
        assert!(l.server.measuring());

        l.run_until(1000);
        // Points at 10, 20, ... 1000 ms.
        assert_eq!(l.fixes_between(0, 1001), 100);
        // Positions come through in metres, in order, with device times.
        let EmsconEvent::Fix {
            position,
            device_time,
        } = l.events[5].1
        else {
            panic!()
        };
        assert_eq!(position, Vector3::new(1.005, -2.0, 0.5));
        assert_eq!(device_time, (0, 50_000));

        // A 150 ms occlusion: the error arrives with the next exchange
        // (10 ms), then nothing until the re-arm 500 ms later restarts the
        // measurement, although the beam was back at 1150 ms.
        l.server.set_beam_broken(true);
        l.run_until(1150);
        l.server.set_beam_broken(false);
        l.run_until(3000);
        let others = l.others();
        assert_eq!(
            others[1],
            (
                1010,
                EmsconEvent::BeamBroken {
                    reason: BeamBreak::Error {
                        command: 49,
                        status: 0
                    }
                }
            )
        );
        assert_eq!(others.len(), 2, "{others:?}");
        assert_eq!(l.fixes_between(1001, 1511), 0);
        // The re-arm is answered at 1510 ms; the points resume with the
        // next one.
        assert_eq!(l.fixes_between(1511, 3001), 149);
        let c = *l.client.counters();
        assert_eq!((c.beam_breaks, c.rearms, c.rearm_failures), (1, 1, 0));
        // The poll ran every 200 ms while streaming (not during the 500 ms
        // re-arm wait) and saw the reflector each time.
        assert_eq!(c.polls, 12, "{c:?}");
        assert_eq!(c.poll_failures, 0);
        // Breaks reach the engine as lost reports.
        let broken = others[1].1.tracker_report(Timestamp(7)).unwrap();
        assert_eq!(broken.position, None);
    }

    #[test]
    fn a_long_occlusion_is_one_break_and_the_stream_returns_after_it() {
        let mut l = Link::started(EmsconSettings::default());
        l.run_until(500);
        l.server.set_beam_broken(true);
        l.run_until(3000);
        l.server.set_beam_broken(false);
        l.run_until(4000);
        let breaks = l
            .others()
            .iter()
            .filter(|(_, e)| matches!(e, EmsconEvent::BeamBroken { .. }))
            .count();
        assert_eq!(breaks, 1, "{:?}", l.others());
        assert_eq!(l.fixes_between(501, 3001), 0);
        // Back within one re-arm cycle (delay + poll).
        assert!(
            l.fixes_between(3000, 4000) >= 100 - 75,
            "{}",
            l.fixes_between(3000, 4000)
        );
        assert!(l.client.counters().rearms >= 2);
    }

    #[test]
    fn the_status_poll_detects_a_break_without_an_error_packet() {
        let mut l = Link::started(EmsconSettings::default());
        l.server.set_error_on_break(false);
        l.run_until(500);
        l.server.set_beam_broken(true);
        l.run_until(1000);
        let others = l.others();
        let (t, e) = others[1];
        assert!(
            matches!(
                e,
                EmsconEvent::BeamBroken {
                    reason: BeamBreak::ReflectorNotFound { info }
                } if info & msi::REFLECTOR_FOUND == 0 && info & msi::TRACKER_FOUND != 0
            ),
            "{e:?}"
        );
        // Within one poll period of the break.
        assert!((500..=700).contains(&t), "{t}");
        l.server.set_beam_broken(false);
        l.run_until(2000);
        assert!(l.fixes_between(1500, 2000) >= 45);
    }

    #[test]
    fn a_failing_command_is_reported_and_the_sequence_retried() {
        let mut l = Link::new(EmsconSettings::default());
        l.server
            .fail_command(Some((Command::SetSystemSettings, 39)));
        l.exchange();
        l.run_until(5000);
        let failures: Vec<_> = l
            .others()
            .into_iter()
            .filter(|(_, e)| {
                *e == EmsconEvent::CommandFailed {
                    command: Command::SetSystemSettings,
                    status: 39,
                }
            })
            .map(|(t, _)| t)
            .collect();
        // At 0, then every retry delay (2 s).
        assert_eq!(failures, [0, 2000, 4000]);
        assert_eq!(l.client.phase(), ClientPhase::RetryWait);
        assert!(!l.server.measuring());
        assert_eq!(l.fixes_between(0, 5000), 0);
        l.server.fail_command(None);
        l.run_until(7000);
        assert_eq!(l.client.phase(), ClientPhase::Streaming);
        assert_eq!(l.others().last(), Some(&(6000, EmsconEvent::Ready)));
        assert!(l.fixes_between(6000, 7000) >= 99);
    }

    #[test]
    fn an_unanswered_command_times_out() {
        let settings = EmsconSettings {
            command_timeout_ns: 1000 * MS,
            ..EmsconSettings::default()
        };
        let mut c = EmsconClient::new(settings);
        c.connected(Timestamp(0));
        assert_eq!(c.outstanding(), Some(Command::SetUnits));
        let n = c.pending().len();
        c.consumed(n);
        assert_eq!(c.tick(Timestamp(1000 * MS)), None);
        assert_eq!(
            c.tick(Timestamp(1001 * MS)),
            Some(EmsconEvent::CommandFailed {
                command: Command::SetUnits,
                status: STATUS_TIMEOUT
            })
        );
        assert_eq!(c.phase(), ClientPhase::RetryWait);
        // The retry resends the first command.
        assert_eq!(c.tick(Timestamp(3001 * MS)), None);
        assert_eq!(c.outstanding(), Some(Command::SetUnits));
        assert_eq!(c.pending().len(), 32);
    }

    #[test]
    fn server_closing_ends_the_session() {
        let mut l = Link::started(EmsconSettings::default());
        l.run_until(100);
        l.server.push_system_status_change(ssc::MEAS_STATUS_READY);
        l.server.push_system_status_change(ssc::SERVER_CLOSING);
        l.run_until(500);
        assert_eq!(
            l.others(),
            [
                (0, EmsconEvent::Ready),
                (110, EmsconEvent::ServerClosing { change: 998 })
            ]
        );
        assert_eq!(l.client.phase(), ClientPhase::Closed);
        assert_eq!(l.client.counters().status_changes, 1);
        assert!(l.client.pending().is_empty());
    }

    #[test]
    fn points_that_are_not_all_ok_are_dropped_and_counted() {
        let mut l = Link::started(EmsconSettings::default());
        l.exchange();
        let good = point(0, 1, Vector3::new(1.0, 2.0, 3.0));
        let pts = [
            good,
            point(1, 2, Vector3::new(1.0, 2.0, 3.0)),
            point(3, 3, Vector3::new(1.0, 2.0, 3.0)),
            point(0, 4, Vector3::new(f64::NAN, 2.0, 3.0)),
            good,
        ];
        assert!(l.server.push_points(&header(), &pts));
        l.exchange();
        assert_eq!(l.client.counters().fixes, 2);
        assert_eq!(l.client.counters().points_rejected, 3);
        assert_eq!(l.client.decoder_counters().points_not_ok, 2);
    }

    /// A stream of everything the client may see, after the start-up.
    fn mixed_stream(seed: u64) -> Vec<u8> {
        let mut rng = trackfuse_core::rng::Rng::new(seed);
        let mut s = Vec::new();
        for k in 0..60 {
            match (rng.range(0.0, 10.0)) as u32 {
                0 => s.extend(encode_error_response(49, k)),
                1 => s.extend(encode_system_status_change(ssc::MEAS_STATUS_NOT_READY)),
                2 => s.extend(other_packet(5, 68 + 212)),
                3 => s.extend(encode_measurement_status_info(0, 0, msi::REFLECTOR_FOUND)),
                4 => s.extend(other_packet(data_type::MULTI_MEAS_RESULT, BUFFER_LEN + 100)),
                _ => {
                    let n = 1 + (rng.range(0.0, 5.0) as usize);
                    let pts: Vec<_> = (0..n)
                        .map(|i| {
                            let st = if rng.range(0.0, 1.0) < 0.2 { 1 } else { 0 };
                            point(
                                st,
                                k * 10 + i as i32,
                                Vector3::new(rng.range(-9.0, 9.0), 1.0, 2.0),
                            )
                        })
                        .collect();
                    let mut out = [0u8; 512];
                    let len = encode_multi_meas_result(&header(), &pts, &mut out).unwrap();
                    s.extend(&out[..len]);
                }
            }
        }
        s
    }

    fn streaming_client() -> EmsconClient {
        let mut l = Link::started(EmsconSettings::default());
        l.exchange();
        assert_eq!(l.client.phase(), ClientPhase::Streaming);
        l.client
    }

    fn events_of(client: &EmsconClient, stream: &[u8], cuts: &[usize]) -> Vec<EmsconEvent> {
        let mut c = client.clone();
        let mut events = Vec::new();
        let mut at = 0;
        for &cut in cuts.iter().chain([&stream.len()]) {
            let cut = cut.clamp(at, stream.len());
            c.feed(&stream[at..cut], Timestamp(0), |e| events.push(e));
            at = cut;
        }
        events
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

        #[test]
        fn arbitrary_bytes_never_panic_and_cost_linear_work(
            bytes in proptest::collection::vec(any::<u8>(), 0..4096),
            chunk in 1usize..300,
        ) {
            let mut c = streaming_client();
            let before = c.decoder_counters();
            let mut s = EmsconServer::new();
            let mut t = 0;
            for piece in bytes.chunks(chunk) {
                t += 7 * MS;
                c.feed(piece, Timestamp(t), |_| {});
                let _ = c.tick(Timestamp(t));
                s.feed(piece);
            }
            let after = c.decoder_counters();
            let dc = DecoderCounters {
                frame: FrameCounters {
                    bytes: after.frame.bytes - before.frame.bytes,
                    packets: after.frame.packets - before.frame.packets,
                    copied_bytes: after.frame.copied_bytes - before.frame.copied_bytes,
                    ..after.frame
                },
                ..after
            };
            prop_assert_eq!(dc.frame.bytes, bytes.len() as u64);
            // Each byte is copied at most once; every decoded packet is
            // at least a header long, and decoding reads it once.
            prop_assert!(dc.frame.copied_bytes <= dc.frame.bytes);
            prop_assert!(dc.frame.packets * HEADER_LEN as u64 <= dc.frame.bytes);
            prop_assert!(dc.points * MEAS_VALUE_LEN as u64 <= dc.frame.copied_bytes);
        }

        #[test]
        fn any_cut_of_the_stream_gives_the_same_events(
            seed in 0u64..1000,
            mut cuts in proptest::collection::vec(0usize..20_000, 0..40),
        ) {
            let stream = mixed_stream(seed);
            let client = streaming_client();
            let whole = events_of(&client, &stream, &[]);
            cuts.sort_unstable();
            let cut = events_of(&client, &stream, &cuts);
            let bytewise: Vec<usize> = (1..stream.len()).collect();
            let fixes = whole.iter().filter(|e| matches!(e, EmsconEvent::Fix { .. })).count();
            prop_assert!(fixes > 0);
            prop_assert_eq!(&whole, &cut);
            prop_assert_eq!(&whole, &events_of(&client, &stream, &bytewise));
        }
    }
}
