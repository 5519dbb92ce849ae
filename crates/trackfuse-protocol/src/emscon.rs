//! Leica emScon TPI, binary (`tracker.protocol = "emscon"`): the raw C
//! structs of Leica's `ES_C_API_Def.h` over TCP (port 700), little-endian,
//! `#pragma pack(4)` (doubles 4-aligned, so no padding after three `i32`),
//! every packet `{ i32 lPacketSize (total, header included), i32 type }`
//! first (`docs/protocol-emscon.md`, "Sources and struct reference";
//! `docs/protocol-emscon.md`). Offsets are written out explicitly, never
//! through `repr(C)`.
//!
//! Three pure parts, fed with byte slices cut anywhere, no sockets, no
//! clocks (the caller passes `now`), no allocation:
//!
//! - [`Framer`] and [`EmsconDecoder`]: the size-prefixed framing into one
//!   fixed buffer of [`BUFFER_LEN`] bytes, and the decoding of the packets
//!   the daemon uses. A size below 8 or above [`MAX_PACKET_LEN`] makes the
//!   stream unframeable: TCP has no frame marks to resynchronise on, so the
//!   decoder reports [`Frame::Desync`] once and ignores the rest until
//!   [`Framer::reset`] (the caller reconnects). A well-formed packet larger
//!   than the buffer is skipped by its size, never buffered.
//! - [`EmsconClient`]: the daemon's session: the start-up sequence, one
//!   command at a time, then points as fixes, beam-break detection
//!   (unsolicited error packets, the polled `ReflectorFound` bit) and the
//!   re-arm.
//! - [`EmsconServer`]: the simulated tracker's side, answering commands
//!   and streaming points, with a beam-broken flag for occlusions.
//!
//! What the notes mark UNCERTAIN (no capture from a live tracker exists:
//! the layouts come from the SDK header and two open-source clients) and
//! the behaviour chosen for each is in `docs/protocol-emscon.md`.

use nalgebra::Vector3;

use trackfuse_core::samples::TrackerReport;
use trackfuse_core::time::Timestamp;

/// `PacketHeaderT`: `lPacketSize`, `type`.
pub const HEADER_LEN: usize = 8;
/// Largest size accepted from the header: the SDK's own receive loop
/// rejects larger ones, so a larger size means the stream is not framed.
pub const MAX_PACKET_LEN: usize = 64 * 1024;
/// The one packet buffer: a `MultiMeasResultT` of up to [`MAX_POINTS`]
/// points, or a `MultiMeasResult2T` of up to 88. Larger packets are
/// skipped by size.
pub const BUFFER_LEN: usize = 8192;
/// `MultiMeasResultT` before its points.
pub const MULTI_HEADER_LEN: usize = 48;
/// `MeasValueT`: status, lTime1, lTime2, dVal1..3.
pub const MEAS_VALUE_LEN: usize = 36;
/// `MeasValue2T`: `MeasValueT` and seven more doubles (a-priori std devs
/// and covariances).
pub const MEAS_VALUE2_LEN: usize = 92;
/// Most points of one `MultiMeasResultT` the buffer holds.
pub const MAX_POINTS: usize = (BUFFER_LEN - MULTI_HEADER_LEN) / MEAS_VALUE_LEN;
/// The longest command the client sends (`SetSystemSettingsCT`).
pub const MAX_COMMAND_LEN: usize = 48;

/// `ES_DataType` values.
pub mod data_type {
    pub const COMMAND: i32 = 0;
    pub const ERROR: i32 = 1;
    pub const SINGLE_MEAS_RESULT: i32 = 2;
    pub const MULTI_MEAS_RESULT: i32 = 3;
    pub const REFLECTOR_POS_RESULT: i32 = 7;
    pub const SYSTEM_STATUS_CHANGE: i32 = 8;
    pub const MULTI_MEAS_RESULT2: i32 = 10;
}

/// `ES_ResultStatus` `ES_RS_AllOK`.
pub const STATUS_OK: i32 = 0;
/// Not an `ES_ResultStatus`: what [`EmsconEvent::CommandFailed`] carries
/// when a command got no answer within the settings' timeout.
pub const STATUS_TIMEOUT: i32 = -1;
/// `ES_MeasurementStatus` `ES_MS_AllOK`; 1 SpeedWarning, 2 SpeedExeeded,
/// 3 PrismError, 4 TriggerTimeViolation.
pub const MEAS_ALL_OK: i32 = 0;
/// `ES_MeasurementMode` `ES_MM_ContinuousTime`.
pub const MODE_CONTINUOUS_TIME: i32 = 1;
/// `ES_CoordinateSystemType` `ES_CS_RHR`: right-handed X, Y, Z.
pub const CS_RHR: i32 = 0;

/// `ES_MeasurementStatusInfo` bits.
pub mod msi {
    pub const TRACKER_FOUND: i32 = 0x1;
    pub const ADM_FOUND: i32 = 0x4;
    pub const REFLECTOR_FOUND: i32 = 0x800;
    pub const INITIALIZED: i32 = 0x10000;
}

/// `ES_SystemStatusChange` values the client acts on or the tests use.
pub mod ssc {
    pub const MEAS_STATUS_NOT_READY: i32 = 25;
    pub const MEAS_STATUS_READY: i32 = 27;
    pub const TP_CONNECTION_CLOSING: i32 = 997;
    pub const SERVER_CLOSING: i32 = 998;
}

/// The `ES_Command`s the client sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Command {
    SetUnits,
    Initialize,
    SetMeasurementMode,
    SetCoordinateSystemType,
    SetContinuousTimeModeParams,
    SetSystemSettings,
    StartMeasurement,
    StopMeasurement,
    FindReflector,
    GetMeasurementStatusInfo,
}

impl Command {
    pub const ALL: [Command; 10] = [
        Command::SetUnits,
        Command::Initialize,
        Command::SetMeasurementMode,
        Command::SetCoordinateSystemType,
        Command::SetContinuousTimeModeParams,
        Command::SetSystemSettings,
        Command::StartMeasurement,
        Command::StopMeasurement,
        Command::FindReflector,
        Command::GetMeasurementStatusInfo,
    ];

    /// The `ES_Command` number.
    pub const fn code(self) -> i32 {
        match self {
            Command::SetUnits => 5,
            Command::Initialize => 7,
            Command::SetMeasurementMode => 24,
            Command::SetCoordinateSystemType => 26,
            Command::SetContinuousTimeModeParams => 30,
            Command::SetSystemSettings => 47,
            Command::StartMeasurement => 49,
            Command::StopMeasurement => 52,
            Command::FindReflector => 63,
            Command::GetMeasurementStatusInfo => 122,
        }
    }

    pub fn from_code(code: i32) -> Option<Command> {
        Command::ALL.into_iter().find(|c| c.code() == code)
    }

    /// The SDK's name without its `ES_C_` prefix.
    pub const fn name(self) -> &'static str {
        match self {
            Command::SetUnits => "SetUnits",
            Command::Initialize => "Initialize",
            Command::SetMeasurementMode => "SetMeasurementMode",
            Command::SetCoordinateSystemType => "SetCoordinateSystemType",
            Command::SetContinuousTimeModeParams => "SetContinuousTimeModeParams",
            Command::SetSystemSettings => "SetSystemSettings",
            Command::StartMeasurement => "StartMeasurement",
            Command::StopMeasurement => "StopMeasurement",
            Command::FindReflector => "FindReflector",
            Command::GetMeasurementStatusInfo => "GetMeasurementStatusInfo",
        }
    }
}

// Little-endian field access. Every caller has checked the packet's length
// first; the `get` keeps an unforeseen short slice from panicking (it then
// reads zero instead).
fn i32_at(b: &[u8], off: usize) -> i32 {
    b.get(off..off + 4)
        .and_then(|s| s.try_into().ok())
        .map_or(0, i32::from_le_bytes)
}

fn f64_at(b: &[u8], off: usize) -> f64 {
    b.get(off..off + 8)
        .and_then(|s| s.try_into().ok())
        .map_or(0.0, f64::from_le_bytes)
}

fn vec3_at(b: &[u8], off: usize) -> Vector3<f64> {
    Vector3::new(f64_at(b, off), f64_at(b, off + 8), f64_at(b, off + 16))
}

fn put_i32(b: &mut [u8], off: usize, v: i32) {
    if let Some(s) = b.get_mut(off..off + 4) {
        s.copy_from_slice(&v.to_le_bytes());
    }
}

fn put_f64(b: &mut [u8], off: usize, v: f64) {
    if let Some(s) = b.get_mut(off..off + 8) {
        s.copy_from_slice(&v.to_le_bytes());
    }
}

fn put_vec3(b: &mut [u8], off: usize, v: &Vector3<f64>) {
    put_f64(b, off, v.x);
    put_f64(b, off + 8, v.y);
    put_f64(b, off + 16, v.z);
}

fn put_header(b: &mut [u8], size: usize, kind: i32) {
    put_i32(b, 0, size as i32);
    put_i32(b, 4, kind);
}

/// What the framer cut out of the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Frame<'a> {
    /// One whole packet, header included, at most [`BUFFER_LEN`] bytes.
    Packet(&'a [u8]),
    /// The header gave an impossible size: nothing after it can be
    /// framed. Reported once; the stream is then ignored until
    /// [`Framer::reset`].
    Desync { size: i32 },
}

/// What the framer counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameCounters {
    pub bytes: u64,
    /// Well-framed packets, including the oversize ones.
    pub packets: u64,
    /// Packets larger than [`BUFFER_LEN`] (and at most
    /// [`MAX_PACKET_LEN`]), skipped by their size without being buffered.
    pub oversize_packets: u64,
    pub desyncs: u64,
    /// Bytes ignored after a desync.
    pub ignored_bytes: u64,
    /// Bytes copied into the buffer: at most `bytes`.
    pub copied_bytes: u64,
}

/// Cuts the stream into packets by their size field.
#[derive(Debug, Clone)]
pub struct Framer {
    buf: [u8; BUFFER_LEN],
    len: usize,
    /// The current packet's size once its header is in, else 0.
    size: usize,
    /// Bytes still to skip of an oversize packet.
    skip: usize,
    desynced: bool,
    counters: FrameCounters,
}

impl Default for Framer {
    fn default() -> Self {
        Self::new()
    }
}

impl Framer {
    pub const fn new() -> Self {
        Self {
            buf: [0; BUFFER_LEN],
            len: 0,
            size: 0,
            skip: 0,
            desynced: false,
            counters: FrameCounters {
                bytes: 0,
                packets: 0,
                oversize_packets: 0,
                desyncs: 0,
                ignored_bytes: 0,
                copied_bytes: 0,
            },
        }
    }

    pub fn counters(&self) -> &FrameCounters {
        &self.counters
    }

    /// True after a desync, until [`reset`](Self::reset).
    pub fn desynced(&self) -> bool {
        self.desynced
    }

    /// A new connection: drops a partial packet and a desync.
    pub fn reset(&mut self) {
        self.len = 0;
        self.size = 0;
        self.skip = 0;
        self.desynced = false;
    }

    /// Feeds bytes; `f` gets each complete packet in order. Each byte is
    /// copied at most once.
    pub fn feed(&mut self, mut bytes: &[u8], mut f: impl FnMut(Frame<'_>)) {
        self.counters.bytes += bytes.len() as u64;
        while !bytes.is_empty() {
            if self.desynced {
                self.counters.ignored_bytes += bytes.len() as u64;
                return;
            }
            if self.skip > 0 {
                let n = self.skip.min(bytes.len());
                self.skip -= n;
                bytes = &bytes[n..];
                continue;
            }
            let want = if self.size == 0 {
                HEADER_LEN
            } else {
                self.size
            };
            // `len < want <= BUFFER_LEN` holds here: a packet is handed
            // out (and `len` cleared) as soon as `len` reaches `want`.
            let n = want.saturating_sub(self.len).min(bytes.len());
            self.buf[self.len..self.len + n].copy_from_slice(&bytes[..n]);
            self.counters.copied_bytes += n as u64;
            self.len += n;
            bytes = &bytes[n..];
            if self.len < want {
                continue;
            }
            if self.size == 0 {
                let size = i32_at(&self.buf, 0);
                if size < HEADER_LEN as i32 || size as usize > MAX_PACKET_LEN {
                    self.desynced = true;
                    self.counters.desyncs += 1;
                    self.len = 0;
                    f(Frame::Desync { size });
                    continue;
                }
                let size = size as usize;
                if size > BUFFER_LEN {
                    self.counters.packets += 1;
                    self.counters.oversize_packets += 1;
                    self.skip = size - HEADER_LEN;
                    self.len = 0;
                    continue;
                }
                self.size = size;
                if size > HEADER_LEN {
                    continue;
                }
            }
            let n = self.size;
            self.size = 0;
            self.len = 0;
            self.counters.packets += 1;
            f(Frame::Packet(&self.buf[..n]));
        }
    }
}

/// `MultiMeasResultT` / `MultiMeasResult2T` before the points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MultiMeasHeader {
    /// `ReturnDataT.status`.
    pub status: i32,
    pub meas_mode: i32,
    pub is_try_mode: i32,
    pub temperature: f64,
    pub pressure: f64,
    pub humidity: f64,
}

/// One `MeasValueT` (or the `MeasValueT` part of a `MeasValue2T`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MeasValue {
    /// `ES_MeasurementStatus`.
    pub status: i32,
    /// Device time fields, semantics UNCERTAIN (seconds and microseconds
    /// of a controller clock, by one client's reading).
    pub time1: i32,
    pub time2: i32,
    /// dVal1..3: X, Y, Z with RHR coordinates, in the units set.
    pub value: Vector3<f64>,
}

impl MeasValue {
    fn parse(b: &[u8]) -> Self {
        Self {
            status: i32_at(b, 0),
            time1: i32_at(b, 4),
            time2: i32_at(b, 8),
            value: vec3_at(b, 12),
        }
    }
}

/// A decoded multi-point result; the points stay in the framer's buffer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MultiMeasResult<'a> {
    pub header: MultiMeasHeader,
    /// `MultiMeasResult2T` (92-byte points) rather than `MultiMeasResultT`.
    pub extended: bool,
    data: &'a [u8],
}

impl MultiMeasResult<'_> {
    fn stride(&self) -> usize {
        if self.extended {
            MEAS_VALUE2_LEN
        } else {
            MEAS_VALUE_LEN
        }
    }

    /// `lNumberOfResults`.
    pub fn len(&self) -> usize {
        self.data.len() / self.stride()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn points(&self) -> impl Iterator<Item = MeasValue> + '_ {
        self.data.chunks_exact(self.stride()).map(MeasValue::parse)
    }
}

/// A decoded packet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Packet<'a> {
    /// Type 0: `BasicCommandRT` (longer answers: their first 16 bytes).
    CommandAnswer { command: i32, status: i32 },
    /// Type 0, command 122, 24 bytes: `GetMeasurementStatusInfoRT`.
    MeasurementStatusInfo {
        status: i32,
        last_result_status: i32,
        info: i32,
    },
    /// Type 1: `ErrorResponseT`.
    Error { command: i32, status: i32 },
    /// Type 2: `SingleMeasResultT` (status, mode, dVal1..3).
    SingleMeasResult {
        status: i32,
        meas_mode: i32,
        value: Vector3<f64>,
    },
    /// Types 3 and 10.
    MultiMeasResult(MultiMeasResult<'a>),
    /// Type 7: `ReflectorPosResultT`.
    ReflectorPosResult { status: i32, value: Vector3<f64> },
    /// Type 8: `SystemStatusChangeT`.
    SystemStatusChange { change: i32 },
}

/// What the decoder handed out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Decoded<'a> {
    Packet(Packet<'a>),
    /// See [`Frame::Desync`]: the caller must reconnect.
    Desync {
        size: i32,
    },
}

/// What the decoder counted (the framer's counts included).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecoderCounters {
    pub frame: FrameCounters,
    /// Packets decoded and handed out.
    pub decoded: u64,
    /// Packets of a known type whose size does not fit it (for the
    /// multi-point results: not exactly 48 + n x 36 (or 92), which is
    /// also what a tracker with another struct packing would send).
    pub bad_packets: u64,
    /// Packets of other types, and the oversize ones.
    pub skipped_packets: u64,
    /// Points in the multi-point results decoded.
    pub points: u64,
    /// Of which with a status other than AllOK.
    pub points_not_ok: u64,
    /// `ErrorResponseT` packets.
    pub errors: u64,
}

/// Decodes one packet (header included); `None` for a skipped or bad one,
/// counted in `c`.
pub fn decode_packet<'a>(p: &'a [u8], c: &mut DecoderCounters) -> Option<Packet<'a>> {
    let size = p.len();
    let kind = i32_at(p, 4);
    // Fixed structs: at least their size (later SDK versions append
    // fields). The multi-point results: exactly their size.
    let min = match kind {
        data_type::COMMAND => 16,
        data_type::ERROR => 16,
        data_type::SINGLE_MEAS_RESULT => 156,
        data_type::MULTI_MEAS_RESULT | data_type::MULTI_MEAS_RESULT2 => MULTI_HEADER_LEN,
        data_type::REFLECTOR_POS_RESULT => 36,
        data_type::SYSTEM_STATUS_CHANGE => 12,
        _ => {
            c.skipped_packets += 1;
            return None;
        }
    };
    if size < min {
        c.bad_packets += 1;
        return None;
    }
    let packet = match kind {
        data_type::COMMAND => {
            let command = i32_at(p, 8);
            let status = i32_at(p, 12);
            if command == Command::GetMeasurementStatusInfo.code() && size >= 24 {
                Packet::MeasurementStatusInfo {
                    status,
                    last_result_status: i32_at(p, 16),
                    info: i32_at(p, 20),
                }
            } else {
                Packet::CommandAnswer { command, status }
            }
        }
        data_type::ERROR => {
            c.errors += 1;
            Packet::Error {
                command: i32_at(p, 8),
                status: i32_at(p, 12),
            }
        }
        data_type::SINGLE_MEAS_RESULT => Packet::SingleMeasResult {
            status: i32_at(p, 8),
            meas_mode: i32_at(p, 12),
            value: vec3_at(p, 20),
        },
        data_type::REFLECTOR_POS_RESULT => Packet::ReflectorPosResult {
            status: i32_at(p, 8),
            value: vec3_at(p, 12),
        },
        data_type::SYSTEM_STATUS_CHANGE => Packet::SystemStatusChange {
            change: i32_at(p, 8),
        },
        _ => {
            let extended = kind == data_type::MULTI_MEAS_RESULT2;
            let stride = if extended {
                MEAS_VALUE2_LEN
            } else {
                MEAS_VALUE_LEN
            };
            let n = i32_at(p, 12);
            let data = &p[MULTI_HEADER_LEN..];
            if n < 0 || !data.len().is_multiple_of(stride) || data.len() / stride != n as usize {
                c.bad_packets += 1;
                return None;
            }
            let result = MultiMeasResult {
                header: MultiMeasHeader {
                    status: i32_at(p, 8),
                    meas_mode: i32_at(p, 16),
                    is_try_mode: i32_at(p, 20),
                    temperature: f64_at(p, 24),
                    pressure: f64_at(p, 32),
                    humidity: f64_at(p, 40),
                },
                extended,
                data,
            };
            c.points += n as u64;
            c.points_not_ok += result.points().filter(|v| v.status != MEAS_ALL_OK).count() as u64;
            Packet::MultiMeasResult(result)
        }
    };
    c.decoded += 1;
    Some(packet)
}

/// Framing and decoding of the tracker's stream.
#[derive(Debug, Clone, Default)]
pub struct EmsconDecoder {
    framer: Framer,
    counters: DecoderCounters,
}

impl EmsconDecoder {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn counters(&self) -> DecoderCounters {
        DecoderCounters {
            frame: *self.framer.counters(),
            skipped_packets: self.counters.skipped_packets
                + self.framer.counters().oversize_packets,
            ..self.counters
        }
    }

    pub fn desynced(&self) -> bool {
        self.framer.desynced()
    }

    /// A new connection.
    pub fn reset(&mut self) {
        self.framer.reset();
    }

    /// Feeds bytes; `f` gets each decoded packet, and a desync once.
    pub fn feed(&mut self, bytes: &[u8], mut f: impl FnMut(Decoded<'_>)) {
        let counters = &mut self.counters;
        self.framer.feed(bytes, |frame| match frame {
            Frame::Packet(p) => {
                if let Some(packet) = decode_packet(p, counters) {
                    f(Decoded::Packet(packet));
                }
            }
            Frame::Desync { size } => f(Decoded::Desync { size }),
        });
    }
}

/// `SystemSettingsDataT`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SystemSettings {
    /// `ES_WeatherMonitorStatus`: 0 NotConnected, 1 ReadOnly,
    /// 2 ReadAndCalculateRefractions.
    pub weather_monitor_status: i32,
    pub apply_transformation_params: bool,
    pub apply_station_orientation_params: bool,
    pub keep_last_position: bool,
    pub send_unsolicited_messages: bool,
    pub send_reflector_position_data: bool,
    pub try_measurement_mode: bool,
    pub has_nivel: bool,
    pub has_video_camera: bool,
}

/// A command packet the client sends (`...CT` structs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CommandPacket {
    /// `SystemUnitsDataT`: `ES_LengthUnit` (0 m), `ES_AngleUnit` (0 rad),
    /// `ES_TemperatureUnit` (0 deg C), `ES_PressureUnit` (0 mbar),
    /// `ES_HumidityUnit` (0 RH).
    SetUnits {
        length: i32,
        angle: i32,
        temperature: i32,
        pressure: i32,
        humidity: i32,
    },
    Initialize,
    SetMeasurementMode {
        mode: i32,
    },
    /// `ContinuousTimeModeDataT`; `number_of_points` 0 means without end.
    SetContinuousTimeModeParams {
        time_separation: i32,
        number_of_points: i32,
        use_region: bool,
        region_type: i32,
    },
    SetCoordinateSystemType {
        kind: i32,
    },
    SetSystemSettings(SystemSettings),
    StartMeasurement,
    StopMeasurement,
    /// `dAproxDistance` in the length unit set.
    FindReflector {
        approx_distance: f64,
    },
    GetMeasurementStatusInfo,
}

impl CommandPacket {
    pub fn command(&self) -> Command {
        match self {
            CommandPacket::SetUnits { .. } => Command::SetUnits,
            CommandPacket::Initialize => Command::Initialize,
            CommandPacket::SetMeasurementMode { .. } => Command::SetMeasurementMode,
            CommandPacket::SetContinuousTimeModeParams { .. } => {
                Command::SetContinuousTimeModeParams
            }
            CommandPacket::SetCoordinateSystemType { .. } => Command::SetCoordinateSystemType,
            CommandPacket::SetSystemSettings(_) => Command::SetSystemSettings,
            CommandPacket::StartMeasurement => Command::StartMeasurement,
            CommandPacket::StopMeasurement => Command::StopMeasurement,
            CommandPacket::FindReflector { .. } => Command::FindReflector,
            CommandPacket::GetMeasurementStatusInfo => Command::GetMeasurementStatusInfo,
        }
    }

    /// The packet's bytes in the first `n` bytes of `out`; returns `n`.
    pub fn encode(&self, out: &mut [u8; MAX_COMMAND_LEN]) -> usize {
        *out = [0; MAX_COMMAND_LEN];
        put_i32(out, 8, self.command().code());
        let b = |v: bool| i32::from(v);
        let size = match *self {
            CommandPacket::SetUnits {
                length,
                angle,
                temperature,
                pressure,
                humidity,
            } => {
                for (i, v) in [length, angle, temperature, pressure, humidity]
                    .into_iter()
                    .enumerate()
                {
                    put_i32(out, 12 + 4 * i, v);
                }
                32
            }
            CommandPacket::SetMeasurementMode { mode: v }
            | CommandPacket::SetCoordinateSystemType { kind: v } => {
                put_i32(out, 12, v);
                16
            }
            CommandPacket::SetContinuousTimeModeParams {
                time_separation,
                number_of_points,
                use_region,
                region_type,
            } => {
                put_i32(out, 12, time_separation);
                put_i32(out, 16, number_of_points);
                put_i32(out, 20, b(use_region));
                put_i32(out, 24, region_type);
                28
            }
            CommandPacket::SetSystemSettings(s) => {
                put_i32(out, 12, s.weather_monitor_status);
                let flags = [
                    s.apply_transformation_params,
                    s.apply_station_orientation_params,
                    s.keep_last_position,
                    s.send_unsolicited_messages,
                    s.send_reflector_position_data,
                    s.try_measurement_mode,
                    s.has_nivel,
                    s.has_video_camera,
                ];
                for (i, v) in flags.into_iter().enumerate() {
                    put_i32(out, 16 + 4 * i, b(v));
                }
                48
            }
            CommandPacket::FindReflector { approx_distance } => {
                put_f64(out, 12, approx_distance);
                20
            }
            CommandPacket::Initialize
            | CommandPacket::StartMeasurement
            | CommandPacket::StopMeasurement
            | CommandPacket::GetMeasurementStatusInfo => 12,
        };
        put_header(out, size, data_type::COMMAND);
        size
    }

    /// Parses a command packet (header included): the server's side.
    /// `None` for other types, unknown commands and short packets.
    pub fn decode(p: &[u8]) -> Option<CommandPacket> {
        if p.len() < 12 || i32_at(p, 4) != data_type::COMMAND {
            return None;
        }
        let command = Command::from_code(i32_at(p, 8))?;
        let need = match command {
            Command::SetUnits => 32,
            Command::SetMeasurementMode | Command::SetCoordinateSystemType => 16,
            Command::SetContinuousTimeModeParams => 28,
            Command::SetSystemSettings => 48,
            Command::FindReflector => 20,
            _ => 12,
        };
        if p.len() < need {
            return None;
        }
        let flag = |off: usize| i32_at(p, off) != 0;
        Some(match command {
            Command::SetUnits => CommandPacket::SetUnits {
                length: i32_at(p, 12),
                angle: i32_at(p, 16),
                temperature: i32_at(p, 20),
                pressure: i32_at(p, 24),
                humidity: i32_at(p, 28),
            },
            Command::Initialize => CommandPacket::Initialize,
            Command::SetMeasurementMode => CommandPacket::SetMeasurementMode {
                mode: i32_at(p, 12),
            },
            Command::SetCoordinateSystemType => CommandPacket::SetCoordinateSystemType {
                kind: i32_at(p, 12),
            },
            Command::SetContinuousTimeModeParams => CommandPacket::SetContinuousTimeModeParams {
                time_separation: i32_at(p, 12),
                number_of_points: i32_at(p, 16),
                use_region: flag(20),
                region_type: i32_at(p, 24),
            },
            Command::SetSystemSettings => CommandPacket::SetSystemSettings(SystemSettings {
                weather_monitor_status: i32_at(p, 12),
                apply_transformation_params: flag(16),
                apply_station_orientation_params: flag(20),
                keep_last_position: flag(24),
                send_unsolicited_messages: flag(28),
                send_reflector_position_data: flag(32),
                try_measurement_mode: flag(36),
                has_nivel: flag(40),
                has_video_camera: flag(44),
            }),
            Command::StartMeasurement => CommandPacket::StartMeasurement,
            Command::StopMeasurement => CommandPacket::StopMeasurement,
            Command::FindReflector => CommandPacket::FindReflector {
                approx_distance: f64_at(p, 12),
            },
            Command::GetMeasurementStatusInfo => CommandPacket::GetMeasurementStatusInfo,
        })
    }
}

/// `BasicCommandRT`: the answer to `command`.
pub fn encode_command_answer(command: i32, status: i32) -> [u8; 16] {
    let mut p = [0; 16];
    put_header(&mut p, 16, data_type::COMMAND);
    put_i32(&mut p, 8, command);
    put_i32(&mut p, 12, status);
    p
}

/// `GetMeasurementStatusInfoRT`.
pub fn encode_measurement_status_info(status: i32, last_result_status: i32, info: i32) -> [u8; 24] {
    let mut p = [0; 24];
    put_header(&mut p, 24, data_type::COMMAND);
    put_i32(&mut p, 8, Command::GetMeasurementStatusInfo.code());
    put_i32(&mut p, 12, status);
    put_i32(&mut p, 16, last_result_status);
    put_i32(&mut p, 20, info);
    p
}

/// `ErrorResponseT`.
pub fn encode_error_response(command: i32, status: i32) -> [u8; 16] {
    let mut p = [0; 16];
    put_header(&mut p, 16, data_type::ERROR);
    put_i32(&mut p, 8, command);
    put_i32(&mut p, 12, status);
    p
}

/// `SystemStatusChangeT`.
pub fn encode_system_status_change(change: i32) -> [u8; 12] {
    let mut p = [0; 12];
    put_header(&mut p, 12, data_type::SYSTEM_STATUS_CHANGE);
    put_i32(&mut p, 8, change);
    p
}

/// `MultiMeasResultT` of `points` (one or more) into the first bytes of
/// `out`; returns the length, or `None` when there is no point or it does
/// not fit `out` or [`BUFFER_LEN`] (what the decoder accepts).
pub fn encode_multi_meas_result<const N: usize>(
    header: &MultiMeasHeader,
    points: &[MeasValue],
    out: &mut [u8; N],
) -> Option<usize> {
    encode_multi_into(header, points, out)
}

fn encode_multi_into(
    header: &MultiMeasHeader,
    points: &[MeasValue],
    out: &mut [u8],
) -> Option<usize> {
    let size = MULTI_HEADER_LEN.checked_add(points.len().checked_mul(MEAS_VALUE_LEN)?)?;
    if points.is_empty() || size > out.len() || size > BUFFER_LEN {
        return None;
    }
    put_header(out, size, data_type::MULTI_MEAS_RESULT);
    put_i32(out, 8, header.status);
    put_i32(out, 12, points.len() as i32);
    put_i32(out, 16, header.meas_mode);
    put_i32(out, 20, header.is_try_mode);
    put_f64(out, 24, header.temperature);
    put_f64(out, 32, header.pressure);
    put_f64(out, 40, header.humidity);
    for (i, v) in points.iter().enumerate() {
        let at = MULTI_HEADER_LEN + i * MEAS_VALUE_LEN;
        put_i32(out, at, v.status);
        put_i32(out, at + 4, v.time1);
        put_i32(out, at + 8, v.time2);
        put_vec3(out, at + 12, &v.value);
    }
    Some(size)
}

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
    /// The stream cannot be framed (see [`Frame::Desync`]): the caller
    /// reconnects.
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

    /// Queues a `SystemStatusChangeT` (e.g. [`ssc::SERVER_CLOSING`]).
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

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    const MS: i64 = 1_000_000;

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    /// The notes' MultiMeasResultT vector (test-vectors.json).
    const MULTI_HEX: &str = "78000000030000000000000002000000010000000000000000000000000034400000000000aa8f400000000000004940000000000a00000020a107008d976e1283c0f33f00000000000004c0000000000000e83f010000000a00000040ef0700fe43faedebc0f33fc7293a92cbff03c0e25817b7d100e83f";

    fn header() -> MultiMeasHeader {
        MultiMeasHeader {
            status: 0,
            meas_mode: MODE_CONTINUOUS_TIME,
            is_try_mode: 0,
            temperature: 20.0,
            pressure: 1013.25,
            humidity: 50.0,
        }
    }

    fn point(status: i32, k: i32, value: Vector3<f64>) -> MeasValue {
        MeasValue {
            status,
            time1: k / 100,
            time2: (k % 100) * 10_000,
            value,
        }
    }

    /// A packet of a type the decoder skips, `len` bytes long.
    fn other_packet(kind: i32, len: usize) -> Vec<u8> {
        let mut p = vec![0xA5; len];
        put_header(&mut p, len, kind);
        p
    }

    #[test]
    fn the_multi_meas_vector_decodes_and_re_encodes() {
        let bytes = hex(MULTI_HEX);
        let mut d = EmsconDecoder::new();
        let mut got = Vec::new();
        d.feed(&bytes, |p| match p {
            Decoded::Packet(Packet::MultiMeasResult(r)) => {
                got.push((r.header, r.points().collect::<Vec<_>>()))
            }
            other => panic!("{other:?}"),
        });
        assert_eq!(got.len(), 1);
        let (h, pts) = &got[0];
        assert_eq!(*h, header());
        assert_eq!(pts.len(), 2);
        assert_eq!(
            pts[1],
            MeasValue {
                status: 1,
                time1: 10,
                time2: 520_000,
                value: Vector3::new(1.2346, -2.4999, 0.7501)
            }
        );
        let c = d.counters();
        assert_eq!((c.points, c.points_not_ok, c.decoded), (2, 1, 1));
        let mut out = [0u8; 256];
        let n = encode_multi_meas_result(h, pts, &mut out).unwrap();
        assert_eq!(out[..n], bytes[..]);
    }

    #[test]
    fn the_other_result_types_decode_at_their_offsets() {
        // MultiMeasResult2T: 48 + 2 x 92; MeasValueT first in each point.
        let mut m2 = vec![0u8; 48 + 2 * 92];
        put_header(&mut m2, 48 + 2 * 92, data_type::MULTI_MEAS_RESULT2);
        put_i32(&mut m2, 12, 2);
        put_i32(&mut m2, 16, 1);
        put_f64(&mut m2, 24, 21.5);
        for (i, x) in [3.5, -4.25].into_iter().enumerate() {
            let at = 48 + i * 92;
            put_i32(&mut m2, at, i as i32);
            put_i32(&mut m2, at + 4, 7);
            put_i32(&mut m2, at + 8, 8 + i as i32);
            put_f64(&mut m2, at + 12, x);
            put_f64(&mut m2, at + 20, 1.0);
            put_f64(&mut m2, at + 28, 2.0);
            // The a-priori std devs and covariances, not read.
            put_f64(&mut m2, at + 36, 99.0);
        }
        let mut d = EmsconDecoder::new();
        let mut pts = Vec::new();
        d.feed(&m2, |p| {
            let Decoded::Packet(Packet::MultiMeasResult(r)) = p else {
                panic!("{p:?}")
            };
            assert!(r.extended);
            assert_eq!(r.header.temperature, 21.5);
            pts.extend(r.points());
        });
        assert_eq!(
            pts,
            [
                MeasValue {
                    status: 0,
                    time1: 7,
                    time2: 8,
                    value: Vector3::new(3.5, 1.0, 2.0)
                },
                MeasValue {
                    status: 1,
                    time1: 7,
                    time2: 9,
                    value: Vector3::new(-4.25, 1.0, 2.0)
                }
            ]
        );
        // ReflectorPosResultT: ReturnDataT then three doubles at 12.
        let mut r = vec![0u8; 36];
        put_header(&mut r, 36, data_type::REFLECTOR_POS_RESULT);
        put_i32(&mut r, 8, 0);
        put_vec3(&mut r, 12, &Vector3::new(1.5, 2.5, 3.5));
        // SingleMeasResultT: status, measMode, bIsTryMode, then dVal1 at 20.
        let mut single = vec![0u8; 156];
        put_header(&mut single, 156, data_type::SINGLE_MEAS_RESULT);
        put_i32(&mut single, 12, 0);
        put_vec3(&mut single, 20, &Vector3::new(-1.0, -2.0, -3.0));
        let info = encode_measurement_status_info(0, 0, msi::REFLECTOR_FOUND | 1);
        let mut stream = r.clone();
        stream.extend(&single);
        stream.extend(info);
        stream.extend(encode_command_answer(49, 39));
        let mut got = Vec::new();
        let mut d = EmsconDecoder::new();
        d.feed(&stream, |p| {
            if let Decoded::Packet(p) = p {
                got.push(format!("{p:?}"));
            }
        });
        let want = [
            Packet::ReflectorPosResult {
                status: 0,
                value: Vector3::new(1.5, 2.5, 3.5),
            },
            Packet::SingleMeasResult {
                status: 0,
                meas_mode: 0,
                value: Vector3::new(-1.0, -2.0, -3.0),
            },
            Packet::MeasurementStatusInfo {
                status: 0,
                last_result_status: 0,
                info: 0x801,
            },
            Packet::CommandAnswer {
                command: 49,
                status: 39,
            },
        ]
        .map(|p| format!("{p:?}"));
        // Packets borrow the decoder's buffer: compared as text.
        assert_eq!(got, want);
    }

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

    #[test]
    fn an_oversize_packet_is_skipped_by_its_size() {
        let mut stream = other_packet(data_type::MULTI_MEAS_RESULT, MAX_PACKET_LEN);
        stream.extend(hex(MULTI_HEX));
        let mut d = EmsconDecoder::new();
        let mut n = 0;
        for chunk in stream.chunks(1000) {
            d.feed(chunk, |p| {
                assert!(matches!(p, Decoded::Packet(Packet::MultiMeasResult(_))));
                n += 1;
            });
        }
        assert_eq!(n, 1);
        let c = d.counters();
        assert_eq!((c.frame.oversize_packets, c.skipped_packets), (1, 1));
        assert!(c.frame.copied_bytes < 200, "{}", c.frame.copied_bytes);
    }

    #[test]
    fn wrong_sizes_for_a_type_are_bad_and_decoding_goes_on() {
        // pack(8) would put 40-byte points: 48 + 2 x 40.
        let mut bad = hex(MULTI_HEX);
        bad.extend([0; 8]);
        let len = bad.len() as i32;
        put_i32(&mut bad, 0, len);
        let mut stream = bad;
        stream.extend(other_packet(data_type::ERROR, 12));
        stream.extend(other_packet(55, 20));
        stream.extend(hex(MULTI_HEX));
        let mut d = EmsconDecoder::new();
        let mut n = 0;
        d.feed(&stream, |_| n += 1);
        let c = d.counters();
        assert_eq!(
            (n, c.bad_packets, c.skipped_packets, c.points),
            (1, 2, 1, 2)
        );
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
