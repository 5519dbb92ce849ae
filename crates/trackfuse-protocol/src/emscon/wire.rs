//! The emScon wire format: the constants and `ES_...` numbers, the
//! packet layouts of `ES_C_API_Def.h` with their offsets written out, the
//! size-prefixed framing ([`Framer`]) and decoding ([`EmsconDecoder`]) of
//! the tracker's stream, and the encoders of the packets both sides send.
//! No session state: the client ([`super::client`]) and the simulated
//! tracker ([`super::server`]) are built on this.

use nalgebra::Vector3;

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
// reads zero instead). `i32_at` is the server's too: it reads a packet's
// type and command number before parsing the command.
pub(super) fn i32_at(b: &[u8], off: usize) -> i32 {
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

/// [`encode_multi_meas_result`] into a slice: the server encodes in place
/// at the end of its output, whose free room has no length fixed in the type.
pub(super) fn encode_multi_into(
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

#[cfg(test)]
pub(crate) mod tests {
    // `pub(crate)`: the fixtures (the notes' vector, points, packets of
    // any type) serve the client's tests too.
    use super::*;

    pub(crate) fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    /// The notes' MultiMeasResultT vector (test-vectors.json).
    pub(crate) const MULTI_HEX: &str = "78000000030000000000000002000000010000000000000000000000000034400000000000aa8f400000000000004940000000000a00000020a107008d976e1283c0f33f00000000000004c0000000000000e83f010000000a00000040ef0700fe43faedebc0f33fc7293a92cbff03c0e25817b7d100e83f";

    pub(crate) fn header() -> MultiMeasHeader {
        MultiMeasHeader {
            status: 0,
            meas_mode: MODE_CONTINUOUS_TIME,
            is_try_mode: 0,
            temperature: 20.0,
            pressure: 1013.25,
            humidity: 50.0,
        }
    }

    pub(crate) fn point(status: i32, k: i32, value: Vector3<f64>) -> MeasValue {
        MeasValue {
            status,
            time1: k / 100,
            time2: (k % 100) * 10_000,
            value,
        }
    }

    /// A packet of a type the decoder skips, `len` bytes long.
    pub(crate) fn other_packet(kind: i32, len: usize) -> Vec<u8> {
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
}
