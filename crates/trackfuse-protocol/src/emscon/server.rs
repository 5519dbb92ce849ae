//! The simulated tracker's side of an emScon session ([`EmsconServer`]):
//! it answers the client's commands, keeps what the client set, and
//! streams the simulator's points while a measurement runs and the beam is
//! not broken. Sans-I/O, like the client: the caller owns the socket.

use super::wire::{
    BUFFER_LEN, Command, CommandPacket, Frame, Framer, MEAS_VALUE_LEN, MULTI_HEADER_LEN, MeasValue,
    MultiMeasHeader, STATUS_OK, SystemSettings, data_type, encode_command_answer,
    encode_error_response, encode_measurement_status_info, encode_multi_into,
    encode_system_status_change, i32_at, msi,
};

/// Output room of the simulated tracker: a few full point packets.
pub const SERVER_OUT_LEN: usize = 2 * BUFFER_LEN;

/// The `ErrorResponseT` the simulated tracker sends when the beam breaks:
/// the notes' vector (command StartMeasurement, status 0), the real
/// numbers being unknown.
pub const BEAM_BREAK_ERROR: (i32, i32) = (Command::StartMeasurement.code(), 0);

/// What the simulated tracker counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServerCounters {
    /// Command packets answered.
    pub commands: u64,
    /// Of which of a number the server does not know (answered OK).
    pub unknown_commands: u64,
    /// Answered with the status set by [`EmsconServer::fail_command`].
    pub failed_commands: u64,
    /// Packets from the client that are not commands.
    pub not_commands: u64,
    pub errors_sent: u64,
    pub points_sent: u64,
    /// Bytes dropped because the output was full (the caller did not
    /// drain it), as a full socket would.
    pub dropped_bytes: u64,
    pub desyncs: u64,
}

/// The settings the client made, as the simulated tracker saw them.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ServerView {
    /// Length, angle, temperature, pressure, humidity unit numbers.
    pub units: Option<[i32; 5]>,
    pub initialized: bool,
    pub measurement_mode: Option<i32>,
    /// `lTimeSeparation` as sent.
    pub time_separation: Option<i32>,
    pub coordinate_system: Option<i32>,
    pub system_settings: Option<SystemSettings>,
}

/// The simulated tracker's protocol side: fed the client's bytes, it
/// answers every command (status OK unless told otherwise), knows whether
/// a measurement runs, and streams the simulator's points while it runs
/// and the beam is not broken. A beam break stops the measurement (and,
/// with [`set_error_on_break`](Self::set_error_on_break), by default,
/// sends one `ErrorResponseT`); a `StartMeasurement` re-arms it.
#[derive(Debug, Clone)]
pub struct EmsconServer {
    framer: Framer,
    core: ServerCore,
}

#[derive(Debug, Clone)]
struct ServerCore {
    out: [u8; SERVER_OUT_LEN],
    out_len: usize,
    measuring: bool,
    beam_broken: bool,
    error_on_break: bool,
    fail: Option<(Command, i32)>,
    view: ServerView,
    counters: ServerCounters,
}

impl Default for EmsconServer {
    fn default() -> Self {
        Self::new()
    }
}

impl EmsconServer {
    pub fn new() -> Self {
        Self {
            framer: Framer::new(),
            core: ServerCore {
                out: [0; SERVER_OUT_LEN],
                out_len: 0,
                measuring: false,
                beam_broken: false,
                error_on_break: true,
                fail: None,
                view: ServerView::default(),
                counters: ServerCounters::default(),
            },
        }
    }

    /// A new client connection: measurement stopped, settings forgotten;
    /// the beam flag and the failure stay (they are the world's).
    pub fn reset(&mut self) {
        self.framer.reset();
        self.core.out_len = 0;
        self.core.measuring = false;
        self.core.view = ServerView::default();
    }

    /// Send an `ErrorResponseT` when the beam breaks during a measurement
    /// (the default); without, the stream just stops and only the status
    /// poll tells.
    pub fn set_error_on_break(&mut self, on: bool) {
        self.core.error_on_break = on;
    }

    /// Answer `command` with `status` instead of OK from now on (`None`:
    /// all OK again), to test the client's handling of failures.
    pub fn fail_command(&mut self, failure: Option<(Command, i32)>) {
        self.core.fail = failure;
    }

    pub fn measuring(&self) -> bool {
        self.core.measuring
    }

    pub fn beam_broken(&self) -> bool {
        self.core.beam_broken
    }

    /// Points would be sent now.
    pub fn streaming(&self) -> bool {
        self.core.measuring && !self.core.beam_broken
    }

    /// The client's stream could not be framed: reconnect.
    pub fn desynced(&self) -> bool {
        self.framer.desynced()
    }

    pub fn view(&self) -> &ServerView {
        &self.core.view
    }

    pub fn counters(&self) -> &ServerCounters {
        &self.core.counters
    }

    /// The simulator's occlusion flag. The start of an occlusion stops a
    /// running measurement, as a tracker losing its reflector does; true
    /// when that queued the error packet that reports the break.
    pub fn set_beam_broken(&mut self, broken: bool) -> bool {
        let c = &mut self.core;
        let mut error_queued = false;
        if broken && !c.beam_broken && c.measuring {
            c.measuring = false;
            if c.error_on_break {
                let (command, status) = BEAM_BREAK_ERROR;
                if c.push(&encode_error_response(command, status)) {
                    c.counters.errors_sent += 1;
                    error_queued = true;
                }
            }
        }
        c.beam_broken = broken;
        error_queued
    }

    /// Queues a `MultiMeasResultT` of `points` if the tracker is streaming;
    /// false if not (or the output is full, or there are no or too many
    /// points).
    pub fn push_points(&mut self, header: &MultiMeasHeader, points: &[MeasValue]) -> bool {
        if !self.streaming() {
            return false;
        }
        let c = &mut self.core;
        // Encoded in place at the end of the output.
        let room = c.out.get_mut(c.out_len..).unwrap_or_default();
        match encode_multi_into(header, points, room) {
            Some(n) => {
                c.out_len += n;
                c.counters.points_sent += points.len() as u64;
                true
            }
            None => {
                let n =
                    MULTI_HEADER_LEN.saturating_add(points.len().saturating_mul(MEAS_VALUE_LEN));
                if !points.is_empty() && n <= BUFFER_LEN {
                    c.counters.dropped_bytes += n as u64;
                }
                false
            }
        }
    }

    /// Queues a `SystemStatusChangeT` (e.g.
    /// [`ssc::SERVER_CLOSING`](super::ssc::SERVER_CLOSING)).
    pub fn push_system_status_change(&mut self, change: i32) -> bool {
        self.core.push(&encode_system_status_change(change))
    }

    /// Feeds the client's bytes; answers go to [`pending`](Self::pending).
    pub fn feed(&mut self, bytes: &[u8]) {
        let core = &mut self.core;
        self.framer.feed(bytes, |frame| match frame {
            Frame::Packet(p) => core.command(p),
            Frame::Desync { .. } => core.counters.desyncs += 1,
        });
    }

    /// Bytes to write to the client.
    pub fn pending(&self) -> &[u8] {
        &self.core.out[..self.core.out_len]
    }

    /// `n` bytes of [`pending`](Self::pending) were written.
    pub fn consumed(&mut self, n: usize) {
        let c = &mut self.core;
        let n = n.min(c.out_len);
        c.out.copy_within(n..c.out_len, 0);
        c.out_len -= n;
    }
}

impl ServerCore {
    fn push(&mut self, bytes: &[u8]) -> bool {
        match self.out.get_mut(self.out_len..self.out_len + bytes.len()) {
            Some(dst) => {
                dst.copy_from_slice(bytes);
                self.out_len += bytes.len();
                true
            }
            None => {
                self.counters.dropped_bytes += bytes.len() as u64;
                false
            }
        }
    }

    fn command(&mut self, p: &[u8]) {
        if p.len() < 12 || i32_at(p, 4) != data_type::COMMAND {
            self.counters.not_commands += 1;
            return;
        }
        self.counters.commands += 1;
        let code = i32_at(p, 8);
        let status = match self.fail {
            Some((c, status)) if c.code() == code => {
                self.counters.failed_commands += 1;
                status
            }
            _ => STATUS_OK,
        };
        let packet = CommandPacket::decode(p);
        if packet.is_none() {
            self.counters.unknown_commands += 1;
        }
        if status == STATUS_OK {
            self.apply(packet);
        }
        if packet == Some(CommandPacket::GetMeasurementStatusInfo) {
            let mut info = msi::TRACKER_FOUND | msi::ADM_FOUND | msi::INITIALIZED;
            if !self.beam_broken {
                info |= msi::REFLECTOR_FOUND;
            }
            self.push(&encode_measurement_status_info(status, STATUS_OK, info));
        } else {
            self.push(&encode_command_answer(code, status));
        }
    }

    fn apply(&mut self, packet: Option<CommandPacket>) {
        let v = &mut self.view;
        match packet {
            Some(CommandPacket::SetUnits {
                length,
                angle,
                temperature,
                pressure,
                humidity,
            }) => v.units = Some([length, angle, temperature, pressure, humidity]),
            Some(CommandPacket::Initialize) => v.initialized = true,
            Some(CommandPacket::SetMeasurementMode { mode }) => v.measurement_mode = Some(mode),
            Some(CommandPacket::SetContinuousTimeModeParams {
                time_separation, ..
            }) => v.time_separation = Some(time_separation),
            Some(CommandPacket::SetCoordinateSystemType { kind }) => {
                v.coordinate_system = Some(kind)
            }
            Some(CommandPacket::SetSystemSettings(s)) => v.system_settings = Some(s),
            // Accepted during an occlusion too; points resume when the
            // beam is back.
            Some(CommandPacket::StartMeasurement) => self.measuring = true,
            Some(CommandPacket::StopMeasurement) => self.measuring = false,
            _ => {}
        }
    }
}
