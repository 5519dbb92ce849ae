//! Xsens MTi binary output: Xbus frames carrying MTData2 (MID 0x36), the
//! `xsens-mtdata2` AHRS protocol (`docs/protocol-xsens.md`,
//! user documentation in `docs/protocol-xsens.md`).
//!
//! Three pure layers, fed with byte slices, allocation-free:
//!
//! - [`XbusFramer`] finds frames `FA BID MID LEN [EXTLEN] DATA CS`. It
//!   keeps the bytes of a candidate frame in a fixed buffer until the frame
//!   is complete, then checks the checksum (all bytes after the preamble sum
//!   to 0 mod 256). A failed candidate costs only its preamble: scanning
//!   restarts at the next byte, so a good frame that began inside a false or
//!   damaged one is still found. The checksum of any buffered span comes
//!   from running sums, so a false preamble claiming 2048 bytes costs O(1)
//!   and the work stays linear in the input ([`XbusFramer::work`]).
//! - [`MtData2Items`] walks an MTData2 payload: `DataID u16 BE, size u8,
//!   data`; [`Item::value`] decodes the four number formats (float32, fixed
//!   12.20, fixed 16.32 in its odd byte order, float64) and the integer and
//!   time items.
//! - [`XsensDecoder`] turns MTData2 frames into [`DeviceSample`]s: attitude
//!   `C_s^g` from the quaternion, else the (column-major) rotation matrix,
//!   else the Z-Y'-X'' Euler angles, turned from the item's local frame
//!   (ENU, NED or NWU by the DataID's coordinate bits) into ENU; specific
//!   force from Acceleration (sensor axes), else FreeAcceleration (in L,
//!   gravity added back with the configured gravity); then the mounting
//!   `C_s^b` ([`crate::ahrs::to_body`]). Device time from
//!   SampleTimeFine (10 kHz) unwrapped across its wrap
//!   ([`SampleTimeUnwrapper`]), else the unwrapped PacketCounter.
//!
//! [`encode_mtdata2`] is the simulated device's side: it writes the frame a
//! device mounted with `C_s^b` sends for a body sample.

use nalgebra::{Matrix3, Vector3};

use crate::ahrs::{self, C_NED_TO_ENU, C_NWU_TO_ENU, DecoderCounters, DeviceSample, DeviceTime};
use trackfuse_core::conventions::quaternion_from_matrix;
use trackfuse_core::samples::AhrsSample;
use trackfuse_core::time::Timestamp;

/// First byte of every frame.
pub const PREAMBLE: u8 = 0xFA;
/// Bus id of frames the MT generates itself, and of requests to "the master".
pub const BID_MASTER: u8 = 0xFF;
/// Bus id that also addresses a stand-alone MT (replies echo it).
pub const BID_STANDALONE: u8 = 0x01;
/// LEN value announcing a two-byte big-endian extended length.
pub const LEN_EXTENDED: u8 = 0xFF;
/// Shortest extended length: shorter payloads must use the one-byte LEN.
pub const MIN_EXTENDED_LEN: usize = 255;
/// Longest payload the protocol allows.
pub const MAX_PAYLOAD_LEN: usize = 2048;
/// Longest frame: preamble, BID, MID, LEN, EXTLEN (2), payload, CS.
pub const MAX_FRAME_LEN: usize = 6 + MAX_PAYLOAD_LEN + 1;
/// The framer's buffer: one pending candidate of up to [`MAX_FRAME_LEN`]
/// bytes plus room to append, so compaction (a copy of the pending bytes)
/// happens at most once per `BUF_LEN - MAX_FRAME_LEN` input bytes.
const BUF_LEN: usize = 2 * MAX_FRAME_LEN + 256;

pub const MID_REQ_DID: u8 = 0x00;
pub const MID_GOTO_MEASUREMENT: u8 = 0x10;
pub const MID_GOTO_MEASUREMENT_ACK: u8 = 0x11;
pub const MID_GOTO_CONFIG: u8 = 0x30;
pub const MID_GOTO_CONFIG_ACK: u8 = 0x31;
pub const MID_MTDATA2: u8 = 0x36;
pub const MID_WAKE_UP: u8 = 0x3E;
pub const MID_ERROR: u8 = 0x42;
pub const MID_SET_OUTPUT_CONFIGURATION: u8 = 0xC0;
pub const MID_SET_OUTPUT_CONFIGURATION_ACK: u8 = 0xC1;

/// SampleTimeFine ticks per second.
pub const SAMPLE_TIME_FINE_HZ: u64 = 10_000;
/// SampleTimeFine wraps after one day on MTi-10/100...
pub const SAMPLE_TIME_FINE_DAY: u64 = 864_000_000;
/// ...and at 2^32 on MTi-1/600.
pub const SAMPLE_TIME_FINE_U32: u64 = 1 << 32;
/// A backwards step of SampleTimeFine is a wrap only if the forward
/// difference modulo the period is at most this (10 s); otherwise the
/// device restarted.
pub const MAX_WRAP_GAP_TICKS: u64 = 10 * SAMPLE_TIME_FINE_HZ;
const NS_PER_TICK: u64 = 1_000_000_000 / SAMPLE_TIME_FINE_HZ;

/// StatusWord bit 0: self-test passed.
pub const STATUS_SELF_TEST: u32 = 1 << 0;
/// StatusWord bit 1: the orientation filter's output is reliable.
pub const STATUS_FILTER_VALID: u32 = 1 << 1;
/// StatusWord bit 2: GNSS fix (GNSS/INS devices).
pub const STATUS_GNSS_FIX: u32 = 1 << 2;
/// StatusWord bit 19: some sensor clipped (any of bits 8..16).
pub const STATUS_CLIPPING: u32 = 1 << 19;

/// DataID types (`id & 0xF8F0`): the float32, ENU form of each item.
pub mod data_id {
    pub const TEMPERATURE: u16 = 0x0810;
    pub const UTC_TIME: u16 = 0x1010;
    pub const PACKET_COUNTER: u16 = 0x1020;
    pub const SAMPLE_TIME_FINE: u16 = 0x1060;
    pub const SAMPLE_TIME_COARSE: u16 = 0x1070;
    pub const QUATERNION: u16 = 0x2010;
    pub const ROTATION_MATRIX: u16 = 0x2020;
    pub const EULER_ANGLES: u16 = 0x2030;
    pub const BARO_PRESSURE: u16 = 0x3010;
    pub const DELTA_V: u16 = 0x4010;
    pub const ACCELERATION: u16 = 0x4020;
    pub const FREE_ACCELERATION: u16 = 0x4030;
    pub const ACCELERATION_HR: u16 = 0x4040;
    pub const ALTITUDE_ELLIPSOID: u16 = 0x5020;
    pub const POSITION_ECEF: u16 = 0x5030;
    pub const LAT_LON: u16 = 0x5040;
    pub const GNSS_PVT_DATA: u16 = 0x7010;
    pub const GNSS_SAT_INFO: u16 = 0x7020;
    pub const RATE_OF_TURN: u16 = 0x8020;
    pub const DELTA_Q: u16 = 0x8030;
    pub const RATE_OF_TURN_HR: u16 = 0x8040;
    pub const MAGNETIC_FIELD: u16 = 0xC020;
    pub const VELOCITY_XYZ: u16 = 0xD010;
    pub const STATUS_BYTE: u16 = 0xE010;
    pub const STATUS_WORD: u16 = 0xE020;
}

/// The checksum byte that makes `BID MID LEN [EXTLEN] DATA CS` sum to 0.
pub fn checksum(after_preamble: &[u8]) -> u8 {
    after_preamble
        .iter()
        .fold(0u8, |s, &b| s.wrapping_add(b))
        .wrapping_neg()
}

/// Whether a complete frame (preamble to CS) has a good checksum.
pub fn frame_checksum_ok(frame: &[u8]) -> bool {
    match frame.split_first() {
        Some((&PREAMBLE, rest)) if !rest.is_empty() => {
            rest.iter().fold(0u8, |s, &b| s.wrapping_add(b)) == 0
        }
        _ => false,
    }
}

/// One frame with a good checksum; the payload borrows the framer's buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Frame<'a> {
    pub bid: u8,
    pub mid: u8,
    pub payload: &'a [u8],
}

/// What the framer saw. Every input byte ends up in exactly one of: a good
/// frame, `skipped_bytes`, or the pending buffer ([`XbusFramer::pending`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FramerCounters {
    pub bytes: u64,
    /// Frames with a good checksum.
    pub frames: u64,
    /// Candidates (preamble and a known BID) with a bad checksum or an
    /// impossible extended length.
    pub bad_frames: u64,
    /// Bytes dropped: outside any frame, or the preamble of a bad candidate.
    pub skipped_bytes: u64,
    /// Bytes of good frames.
    pub frame_bytes: u64,
}

/// Finds Xbus frames in a byte stream cut anywhere.
#[derive(Debug, Clone)]
pub struct XbusFramer {
    buf: [u8; BUF_LEN],
    /// `sums[i]` is the wrapping sum of `buf[..i]` (up to a constant after
    /// compaction): the sum of `buf[a..b]` is `sums[b] - sums[a]`.
    sums: [u8; BUF_LEN + 1],
    start: usize,
    end: usize,
    counters: FramerCounters,
    work: u64,
}

impl Default for XbusFramer {
    fn default() -> Self {
        Self::new()
    }
}

impl XbusFramer {
    pub fn new() -> Self {
        Self {
            buf: [0; BUF_LEN],
            sums: [0; BUF_LEN + 1],
            start: 0,
            end: 0,
            counters: FramerCounters::default(),
            work: 0,
        }
    }

    pub fn counters(&self) -> &FramerCounters {
        &self.counters
    }

    /// Bytes examined or moved so far: at most a small constant times the
    /// input length (the property tests check it).
    pub fn work(&self) -> u64 {
        self.work
    }

    /// Bytes held for a frame not yet complete.
    pub fn pending(&self) -> usize {
        self.end - self.start
    }

    /// Drops a partial frame (the device went away); its bytes count as
    /// skipped.
    pub fn reset(&mut self) {
        self.counters.skipped_bytes += self.pending() as u64;
        self.start = 0;
        self.end = 0;
    }

    /// Feeds bytes; `f` gets every good frame, in order.
    pub fn feed(&mut self, mut bytes: &[u8], mut f: impl FnMut(Frame<'_>)) {
        if bytes.is_empty() {
            return;
        }
        self.counters.bytes += bytes.len() as u64;
        loop {
            if self.end == BUF_LEN {
                self.compact();
            }
            // `scan` leaves fewer than MAX_FRAME_LEN bytes pending, so after
            // compaction there is room.
            let n = (BUF_LEN - self.end).min(bytes.len());
            let (now, rest) = bytes.split_at(n);
            for (&b, i) in now.iter().zip(self.end..) {
                self.buf[i] = b;
                self.sums[i + 1] = self.sums[i].wrapping_add(b);
            }
            self.end += n;
            self.work += n as u64;
            bytes = rest;
            self.scan(&mut f);
            if bytes.is_empty() {
                return;
            }
        }
    }

    /// End of input: a pending candidate can no longer complete, so drop
    /// its preamble and look for frames in the bytes after it.
    pub fn finish(&mut self, mut f: impl FnMut(Frame<'_>)) {
        while self.start < self.end {
            self.skip(1);
            self.scan(&mut f);
        }
    }

    fn compact(&mut self) {
        let len = self.end - self.start;
        self.buf.copy_within(self.start..self.end, 0);
        self.sums.copy_within(self.start..=self.end, 0);
        self.work += len as u64;
        self.start = 0;
        self.end = len;
    }

    fn skip(&mut self, n: usize) {
        self.start += n;
        self.counters.skipped_bytes += n as u64;
    }

    /// Takes every complete frame from the buffer; stops at a candidate that
    /// needs more bytes (at most MAX_FRAME_LEN of them) or an empty buffer.
    fn scan(&mut self, f: &mut impl FnMut(Frame<'_>)) {
        loop {
            let window = &self.buf[self.start..self.end];
            let junk = memchr::memchr(PREAMBLE, window).unwrap_or(window.len());
            self.work += junk as u64 + 1;
            self.skip(junk);
            let s = self.start;
            let avail = self.end - s;
            if avail < 2 {
                return;
            }
            let bid = self.buf[s + 1];
            // Only the bus ids an MT uses on a serial line: a preamble
            // value inside data then starts a false candidate 128 times
            // less often.
            if bid != BID_MASTER && bid != BID_STANDALONE {
                self.skip(1);
                continue;
            }
            if avail < 4 {
                return;
            }
            let mid = self.buf[s + 2];
            let (header, len) = if self.buf[s + 3] == LEN_EXTENDED {
                if avail < 6 {
                    return;
                }
                let ext = usize::from(u16::from_be_bytes([self.buf[s + 4], self.buf[s + 5]]));
                if !(MIN_EXTENDED_LEN..=MAX_PAYLOAD_LEN).contains(&ext) {
                    self.counters.bad_frames += 1;
                    self.skip(1);
                    continue;
                }
                (6, ext)
            } else {
                (4, usize::from(self.buf[s + 3]))
            };
            let total = header + len + 1;
            if avail < total {
                return;
            }
            if self.sums[s + total].wrapping_sub(self.sums[s + 1]) != 0 {
                self.counters.bad_frames += 1;
                self.skip(1);
                continue;
            }
            self.counters.frames += 1;
            self.counters.frame_bytes += total as u64;
            self.start += total;
            f(Frame {
                bid,
                mid,
                payload: &self.buf[s + header..s + header + len],
            });
        }
    }
}

/// The number format of a real-valued item (DataID bits 1..0).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    Float32,
    /// Fixed point, 12 integer and 20 fraction bits, in an i32.
    Fixed1220,
    /// Fixed point, 16 integer and 32 fraction bits, sent as the 32-bit
    /// fraction then the 16-bit integer part.
    Fixed1632,
    Float64,
}

impl Precision {
    pub const ALL: [Precision; 4] = [
        Precision::Float32,
        Precision::Fixed1220,
        Precision::Fixed1632,
        Precision::Float64,
    ];

    pub const fn from_bits(bits: u16) -> Self {
        match bits & 0x3 {
            0 => Precision::Float32,
            1 => Precision::Fixed1220,
            2 => Precision::Fixed1632,
            _ => Precision::Float64,
        }
    }

    pub const fn bits(self) -> u16 {
        match self {
            Precision::Float32 => 0,
            Precision::Fixed1220 => 1,
            Precision::Fixed1632 => 2,
            Precision::Float64 => 3,
        }
    }

    /// Bytes per number.
    pub const fn size(self) -> usize {
        match self {
            Precision::Float32 | Precision::Fixed1220 => 4,
            Precision::Fixed1632 => 6,
            Precision::Float64 => 8,
        }
    }

    /// The smallest step the format can represent near `v` (what a round
    /// trip may lose is half of it).
    pub fn resolution(self, v: f64) -> f64 {
        match self {
            Precision::Float32 => {
                f64::from(f32::EPSILON) * v.abs().max(f64::from(f32::MIN_POSITIVE))
            }
            Precision::Fixed1220 => 1.0 / f64::from(1u32 << 20),
            Precision::Fixed1632 => 1.0 / (1u64 << 32) as f64,
            Precision::Float64 => f64::EPSILON * v.abs().max(f64::MIN_POSITIVE),
        }
    }
}

/// The local earth frame L of an orientation or velocity item (DataID bits
/// 3..2).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Coordinates {
    #[default]
    Enu,
    Ned,
    Nwu,
}

impl Coordinates {
    pub const ALL: [Coordinates; 3] = [Coordinates::Enu, Coordinates::Ned, Coordinates::Nwu];

    /// `None` for the reserved value 0xC.
    pub const fn from_bits(bits: u16) -> Option<Self> {
        match bits & 0xC {
            0x0 => Some(Coordinates::Enu),
            0x4 => Some(Coordinates::Ned),
            0x8 => Some(Coordinates::Nwu),
            _ => None,
        }
    }

    pub const fn bits(self) -> u16 {
        match self {
            Coordinates::Enu => 0x0,
            Coordinates::Ned => 0x4,
            Coordinates::Nwu => 0x8,
        }
    }

    /// `C_L^g`: L coordinates into ENU.
    pub fn to_enu(self) -> Matrix3<f64> {
        match self {
            Coordinates::Enu => Matrix3::identity(),
            Coordinates::Ned => C_NED_TO_ENU,
            Coordinates::Nwu => C_NWU_TO_ENU,
        }
    }
}

/// A DataID: `group | reserved | type | coordinates | precision`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct DataId(pub u16);

impl DataId {
    /// The item type without coordinates and precision (`id & 0xF8F0`),
    /// one of [`data_id`].
    pub const fn kind(self) -> u16 {
        self.0 & 0xF8F0
    }

    pub const fn precision(self) -> Precision {
        Precision::from_bits(self.0)
    }

    pub const fn coordinates(self) -> Option<Coordinates> {
        Coordinates::from_bits(self.0)
    }
}

/// An MTData2 payload that does not parse: an item runs past the end, or a
/// known item has a size its type cannot have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Malformed;

/// One MTData2 item, borrowing the payload.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Item<'a> {
    pub id: DataId,
    pub data: &'a [u8],
}

/// The items of an MTData2 payload, in order; an item running past the
/// end yields one `Err(Malformed)` and ends the walk.
#[derive(Debug, Clone)]
pub struct MtData2Items<'a> {
    rest: &'a [u8],
}

impl<'a> MtData2Items<'a> {
    pub fn new(payload: &'a [u8]) -> Self {
        Self { rest: payload }
    }
}

impl<'a> Iterator for MtData2Items<'a> {
    type Item = Result<Item<'a>, Malformed>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.rest.is_empty() {
            return None;
        }
        let parsed = match self.rest {
            [hi, lo, size, tail @ ..] if tail.len() >= usize::from(*size) => {
                let (data, rest) = tail.split_at(usize::from(*size));
                Some((
                    Item {
                        id: DataId(u16::from_be_bytes([*hi, *lo])),
                        data,
                    },
                    rest,
                ))
            }
            _ => None,
        };
        match parsed {
            Some((item, rest)) => {
                self.rest = rest;
                Some(Ok(item))
            }
            None => {
                self.rest = &[];
                Some(Err(Malformed))
            }
        }
    }
}

/// One number in `precision` from its bytes (`None` unless `b` has the
/// format's size).
pub fn decode_real(b: &[u8], precision: Precision) -> Option<f64> {
    Some(match precision {
        Precision::Float32 => f64::from(f32::from_be_bytes(b.try_into().ok()?)),
        Precision::Fixed1220 => {
            f64::from(i32::from_be_bytes(b.try_into().ok()?)) / f64::from(1u32 << 20)
        }
        Precision::Fixed1632 => {
            let b: [u8; 6] = b.try_into().ok()?;
            let fraction = u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
            let integer = i16::from_be_bytes([b[4], b[5]]);
            // Exact in f64: the value has 48 significant bits.
            (f64::from(integer) * (1u64 << 32) as f64 + f64::from(fraction)) / (1u64 << 32) as f64
        }
        Precision::Float64 => f64::from_be_bytes(b.try_into().ok()?),
    })
}

/// Writes `v` in `precision` into the first `precision.size()` bytes of
/// `out` (fixed point rounded to nearest and clamped to its range); returns
/// the size, or 0 if `out` is too short.
pub fn encode_real(v: f64, precision: Precision, out: &mut [u8]) -> usize {
    let n = precision.size();
    let Some(out) = out.get_mut(..n) else {
        return 0;
    };
    match precision {
        Precision::Float32 => out.copy_from_slice(&(v as f32).to_be_bytes()),
        Precision::Fixed1220 => {
            let raw = (v * f64::from(1u32 << 20)).round() as i32; // `as` saturates
            out.copy_from_slice(&raw.to_be_bytes());
        }
        Precision::Fixed1632 => {
            let limit = (1i64 << 47) - 1;
            let raw = ((v * (1u64 << 32) as f64).round() as i64).clamp(-limit - 1, limit);
            out[..4].copy_from_slice(&((raw & 0xFFFF_FFFF) as u32).to_be_bytes());
            out[4..].copy_from_slice(&((raw >> 32) as i16).to_be_bytes());
        }
        Precision::Float64 => out.copy_from_slice(&v.to_be_bytes()),
    }
    n
}

/// UtcTime (0x1010).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct UtcTime {
    pub nanos: u32,
    pub year: u16,
    pub month: u8,
    pub day: u8,
    pub hour: u8,
    pub minute: u8,
    pub second: u8,
    pub flags: u8,
}

/// Up to nine decoded numbers (a rotation matrix is the largest item).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reals {
    len: usize,
    values: [f64; 9],
}

impl Reals {
    pub fn as_slice(&self) -> &[f64] {
        &self.values[..self.len]
    }
}

/// A decoded item.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Value<'a> {
    U8(u8),
    U16(u16),
    U32(u32),
    Utc(UtcTime),
    Reals(Reals),
    /// An item without a number layout here (GNSS PVT and satellite data,
    /// unknown ids): its bytes.
    Bytes(&'a [u8]),
}

/// How many numbers an item of `kind` holds, if it holds numbers.
pub const fn reals_count(kind: u16) -> Option<usize> {
    use data_id::*;
    match kind {
        TEMPERATURE | ALTITUDE_ELLIPSOID => Some(1),
        LAT_LON => Some(2),
        EULER_ANGLES | DELTA_V | ACCELERATION | FREE_ACCELERATION | ACCELERATION_HR
        | POSITION_ECEF | RATE_OF_TURN | RATE_OF_TURN_HR | MAGNETIC_FIELD | VELOCITY_XYZ => Some(3),
        QUATERNION | DELTA_Q => Some(4),
        ROTATION_MATRIX => Some(9),
        _ => None,
    }
}

impl<'a> Item<'a> {
    /// The item's `N` numbers; `Malformed` unless it has exactly `N` of its
    /// precision.
    pub fn reals<const N: usize>(&self) -> Result<[f64; N], Malformed> {
        let precision = self.id.precision();
        let size = precision.size();
        if self.data.len() != N * size {
            return Err(Malformed);
        }
        let mut out = [0.0; N];
        for (v, b) in out.iter_mut().zip(self.data.chunks_exact(size)) {
            *v = decode_real(b, precision).ok_or(Malformed)?;
        }
        Ok(out)
    }

    fn be<const N: usize>(&self) -> Result<[u8; N], Malformed> {
        self.data.try_into().map_err(|_| Malformed)
    }

    /// The item decoded by its type; `Malformed` if a known type has the
    /// wrong size.
    pub fn value(&self) -> Result<Value<'a>, Malformed> {
        use data_id::*;
        let kind = self.id.kind();
        if let Some(n) = reals_count(kind) {
            let mut values = [0.0; 9];
            let precision = self.id.precision();
            let size = precision.size();
            if self.data.len() != n * size {
                return Err(Malformed);
            }
            for (v, b) in values.iter_mut().zip(self.data.chunks_exact(size)) {
                *v = decode_real(b, precision).ok_or(Malformed)?;
            }
            return Ok(Value::Reals(Reals { len: n, values }));
        }
        Ok(match kind {
            PACKET_COUNTER => Value::U16(u16::from_be_bytes(self.be()?)),
            SAMPLE_TIME_FINE | SAMPLE_TIME_COARSE | STATUS_WORD | BARO_PRESSURE => {
                Value::U32(u32::from_be_bytes(self.be()?))
            }
            STATUS_BYTE => Value::U8(u8::from_be_bytes(self.be()?)),
            UTC_TIME => {
                let b: [u8; 12] = self.be()?;
                Value::Utc(UtcTime {
                    nanos: u32::from_be_bytes([b[0], b[1], b[2], b[3]]),
                    year: u16::from_be_bytes([b[4], b[5]]),
                    month: b[6],
                    day: b[7],
                    hour: b[8],
                    minute: b[9],
                    second: b[10],
                    flags: b[11],
                })
            }
            _ => Value::Bytes(self.data),
        })
    }
}

/// The device status of a frame: the StatusWord, or the StatusByte (its
/// bits 0..7) when the device sends that instead.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Status {
    pub bits: u32,
    /// False when only the StatusByte was sent (bits 8.. unknown, zero).
    pub full_word: bool,
}

impl Status {
    pub fn self_test(self) -> bool {
        self.bits & STATUS_SELF_TEST != 0
    }

    /// The orientation is reliable (a consumer may de-weight it otherwise).
    pub fn filter_valid(self) -> bool {
        self.bits & STATUS_FILTER_VALID != 0
    }

    pub fn gnss_fix(self) -> bool {
        self.bits & STATUS_GNSS_FIX != 0
    }

    /// Some sensor clipped; unknown (false) from a StatusByte.
    pub fn clipping(self) -> bool {
        self.bits & STATUS_CLIPPING != 0
    }
}

/// Unwraps SampleTimeFine (u32, 10 kHz) across its wrap, which is at one
/// day (864e6) on MTi-10/100 and at 2^32 on MTi-1/600.
///
/// The period is taken as one day until a value of at least 864e6 is seen
/// (only a 2^32 device can send one). A backwards step is a wrap if the
/// forward difference modulo the period is at most [`MAX_WRAP_GAP_TICKS`];
/// else, if it goes back at most that far, an older stamp (a GNSS frame
/// stamped with its fix time, seen in the einride recordings) given as it
/// is; otherwise the device restarted (or jumped): a new epoch begins, placed
/// one previous sample interval after the last unwrapped value, so time
/// stays increasing without a jump of up to a day. Restarts are counted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SampleTimeUnwrapper {
    prev: Option<u32>,
    /// Added to the raw value.
    offset: u64,
    last: u64,
    last_step: u64,
    long_period: bool,
    restarts: u64,
}

impl SampleTimeUnwrapper {
    pub fn new() -> Self {
        Self::default()
    }

    /// The unwrapped tick count of the next raw value.
    pub fn push(&mut self, raw: u32) -> u64 {
        let v = u64::from(raw);
        if v >= SAMPLE_TIME_FINE_DAY {
            self.long_period = true;
        }
        let unwrapped = match self.prev {
            None => v,
            Some(p) if raw >= p => {
                let step = v - u64::from(p);
                if step > 0 {
                    self.last_step = step.min(MAX_WRAP_GAP_TICKS);
                }
                self.offset.saturating_add(v)
            }
            Some(p) => {
                let period = self.period();
                // p < period: a value >= one day switched to 2^32.
                let forward = (period - u64::from(p)).saturating_add(v);
                if forward <= MAX_WRAP_GAP_TICKS {
                    self.offset = self.offset.saturating_add(period);
                    self.last_step = forward;
                    self.offset.saturating_add(v)
                } else if u64::from(p) - v <= MAX_WRAP_GAP_TICKS {
                    // A stamp slightly older than the last one: GNSS frames
                    // carry the time of their fix, a little before the
                    // inertial frame sent just ahead of them.
                    self.offset.saturating_add(v)
                } else {
                    self.restarts += 1;
                    let u = self.last.saturating_add(self.last_step.max(1));
                    self.offset = u.saturating_sub(v);
                    u
                }
            }
        };
        self.prev = Some(raw);
        self.last = unwrapped;
        unwrapped
    }

    /// The wrap period currently assumed, ticks.
    pub fn period(&self) -> u64 {
        if self.long_period {
            SAMPLE_TIME_FINE_U32
        } else {
            SAMPLE_TIME_FINE_DAY
        }
    }

    /// Backwards steps taken as device restarts.
    pub fn restarts(&self) -> u64 {
        self.restarts
    }
}

/// Unwraps the u16 PacketCounter: every step is forward modulo 2^16.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CounterUnwrapper {
    prev: Option<u16>,
    value: u64,
}

impl CounterUnwrapper {
    pub fn push(&mut self, raw: u16) -> u64 {
        self.value = match self.prev {
            None => u64::from(raw),
            Some(p) => self.value + u64::from(raw.wrapping_sub(p)),
        };
        self.prev = Some(raw);
        self.value
    }
}

/// What one MTData2 frame carries for a sample.
#[derive(Debug, Clone, Copy, Default)]
struct Fields {
    packet_counter: Option<u16>,
    sample_time_fine: Option<u32>,
    status: Option<Status>,
    quaternion: Option<([f64; 4], Coordinates)>,
    rotation_matrix: Option<([f64; 9], Coordinates)>,
    euler_deg: Option<([f64; 3], Coordinates)>,
    acceleration: Option<[f64; 3]>,
    free_acceleration: Option<([f64; 3], Coordinates)>,
}

/// Collects the fields of an MTData2 payload; `Malformed` if an item runs
/// past the end or a used item has the wrong size. Adds the bytes walked to
/// `work`.
fn collect_fields(payload: &[u8], work: &mut u64) -> Result<Fields, Malformed> {
    use data_id::*;
    *work += payload.len() as u64;
    let mut f = Fields::default();
    for item in MtData2Items::new(payload) {
        let item = item?;
        *work += 1;
        let id = item.id;
        match id.kind() {
            PACKET_COUNTER => f.packet_counter = Some(u16::from_be_bytes(item.be()?)),
            SAMPLE_TIME_FINE => f.sample_time_fine = Some(u32::from_be_bytes(item.be()?)),
            STATUS_WORD => {
                f.status = Some(Status {
                    bits: u32::from_be_bytes(item.be()?),
                    full_word: true,
                })
            }
            // A StatusWord in the same frame wins over the byte.
            STATUS_BYTE if f.status.is_none_or(|s| !s.full_word) => {
                f.status = Some(Status {
                    bits: u32::from(u8::from_be_bytes(item.be()?)),
                    full_word: false,
                })
            }
            ACCELERATION => f.acceleration = Some(item.reals()?),
            // Orientation items with the reserved coordinate value cannot
            // be mapped to ENU: treated as unknown items.
            QUATERNION => {
                if let Some(c) = id.coordinates() {
                    f.quaternion = Some((item.reals()?, c));
                }
            }
            ROTATION_MATRIX => {
                if let Some(c) = id.coordinates() {
                    f.rotation_matrix = Some((item.reals()?, c));
                }
            }
            EULER_ANGLES => {
                if let Some(c) = id.coordinates() {
                    f.euler_deg = Some((item.reals()?, c));
                }
            }
            FREE_ACCELERATION => {
                if let Some(c) = id.coordinates() {
                    f.free_acceleration = Some((item.reals()?, c));
                }
            }
            _ => {}
        }
    }
    Ok(f)
}

/// What became of one frame.
enum Outcome {
    Sample(DeviceSample, Option<Status>),
    Skipped,
    Bad,
}

/// The per-frame state of [`XsensDecoder`], apart from the framer (so the
/// framer's callback can borrow it).
#[derive(Debug, Clone)]
struct Assembler {
    c_s_b: Matrix3<f64>,
    gravity: f64,
    samples: u64,
    skipped_frames: u64,
    bad_content: u64,
    work: u64,
    clock: SampleTimeUnwrapper,
    counter: CounterUnwrapper,
    last_status: Option<Status>,
}

impl Assembler {
    fn on_frame(&mut self, frame: Frame<'_>) -> Outcome {
        if frame.mid != MID_MTDATA2 {
            self.skipped_frames += 1;
            return Outcome::Skipped;
        }
        let Ok(fields) = collect_fields(frame.payload, &mut self.work) else {
            self.bad_content += 1;
            return Outcome::Bad;
        };
        // Time and status advance on every frame, sample or not, so a wrap
        // is not missed while the filter is not yet running.
        let fine = fields.sample_time_fine.map(|raw| self.clock.push(raw));
        let counter = fields.packet_counter.map(|raw| self.counter.push(raw));
        if fields.status.is_some() {
            self.last_status = fields.status;
        }
        let (time, t) = match (fine, counter) {
            (Some(ticks), _) => {
                let ns = i64::try_from(ticks.saturating_mul(NS_PER_TICK)).unwrap_or(i64::MAX);
                (DeviceTime::Clock(Timestamp(ns)), Timestamp(ns))
            }
            (None, Some(n)) => (DeviceTime::Counter(n), Timestamp(0)),
            (None, None) => (DeviceTime::None, Timestamp(0)),
        };
        let c_s_g = if let Some((q, c)) = fields.quaternion {
            ahrs::c_s_g_from_quaternion(q).map(|m| c.to_enu() * m)
        } else if let Some((m, c)) = fields.rotation_matrix {
            // a b c d e f g h i is column-major: (a, b, c) is the first
            // column. A quantised matrix is not quite orthonormal, and
            // near pitch 90 deg eq. 7's angles would magnify that; the
            // rotation nearest to it (through its quaternion) is not.
            let m = Matrix3::from_column_slice(&m);
            ahrs::is_rotation(&m)
                .then(|| c.to_enu() * quaternion_from_matrix(&m).to_rotation_matrix().into_inner())
        } else if let Some(([roll, pitch, yaw], c)) = fields.euler_deg {
            Some(
                c.to_enu()
                    * ahrs::c_s_g_from_zyx(roll.to_radians(), pitch.to_radians(), yaw.to_radians()),
            )
        } else {
            self.skipped_frames += 1;
            return Outcome::Skipped;
        };
        let Some(c_s_g) = c_s_g else {
            self.bad_content += 1;
            return Outcome::Bad;
        };
        let f_s = if let Some(a) = fields.acceleration {
            Vector3::from(a)
        } else if let Some((a, c)) = fields.free_acceleration {
            ahrs::specific_force_from_free(&c_s_g, &(c.to_enu() * Vector3::from(a)), self.gravity)
        } else {
            self.skipped_frames += 1;
            return Outcome::Skipped;
        };
        match ahrs::to_body(&c_s_g, &f_s, &self.c_s_b, t) {
            Some(sample) => {
                self.samples += 1;
                Outcome::Sample(DeviceSample { sample, time }, fields.status)
            }
            None => {
                self.bad_content += 1;
                Outcome::Bad
            }
        }
    }
}

/// The `xsens-mtdata2` decoder: bytes in, [`DeviceSample`]s out.
#[derive(Debug, Clone)]
pub struct XsensDecoder {
    framer: XbusFramer,
    assembler: Assembler,
    counters: DecoderCounters,
}

impl XsensDecoder {
    /// `c_s_b`: the mounting (this protocol's default is `flu`); `gravity`:
    /// what a FreeAcceleration gets back along up, m/s^2.
    pub fn new(c_s_b: Matrix3<f64>, gravity: f64) -> Self {
        Self {
            framer: XbusFramer::new(),
            assembler: Assembler {
                c_s_b,
                gravity,
                samples: 0,
                skipped_frames: 0,
                bad_content: 0,
                work: 0,
                clock: SampleTimeUnwrapper::new(),
                counter: CounterUnwrapper::default(),
                last_status: None,
            },
            counters: DecoderCounters::default(),
        }
    }

    /// Feeds bytes; `f` gets every sample, in order.
    pub fn feed(&mut self, bytes: &[u8], mut f: impl FnMut(DeviceSample)) {
        self.feed_with_status(bytes, |s, _| f(s));
    }

    /// As [`feed`](Self::feed), with the status the sample's frame carried
    /// (`None` if it carried none).
    pub fn feed_with_status(
        &mut self,
        bytes: &[u8],
        mut f: impl FnMut(DeviceSample, Option<Status>),
    ) {
        let assembler = &mut self.assembler;
        self.framer.feed(bytes, |frame| {
            if let Outcome::Sample(s, status) = assembler.on_frame(frame) {
                f(s, status);
            }
        });
        self.sync_counters();
    }

    /// End of input: frames hidden behind an incomplete candidate are
    /// decoded; the rest of the candidate is skipped.
    pub fn finish(&mut self, mut f: impl FnMut(DeviceSample)) {
        let assembler = &mut self.assembler;
        self.framer.finish(|frame| {
            if let Outcome::Sample(s, _) = assembler.on_frame(frame) {
                f(s);
            }
        });
        self.sync_counters();
    }

    /// Drops a partial frame and the time unwrapping (the device went away;
    /// it may come back restarted).
    pub fn reset(&mut self) {
        self.framer.reset();
        self.assembler.clock = SampleTimeUnwrapper::new();
        self.assembler.counter = CounterUnwrapper::default();
        self.sync_counters();
    }

    /// Frames with a good checksum are `frames`; those whose MTData2 content
    /// is malformed (item past the end, wrong size, attitude not a
    /// rotation) count in `bad_frames` too.
    pub fn counters(&self) -> &DecoderCounters {
        &self.counters
    }

    pub fn framer_counters(&self) -> &FramerCounters {
        self.framer.counters()
    }

    /// Bytes examined: at most a small constant times the input length.
    pub fn work(&self) -> u64 {
        self.framer.work() + self.assembler.work
    }

    /// The status of the last frame that had one.
    pub fn last_status(&self) -> Option<Status> {
        self.assembler.last_status
    }

    /// SampleTimeFine backwards steps taken as device restarts.
    pub fn time_restarts(&self) -> u64 {
        self.assembler.clock.restarts()
    }

    fn sync_counters(&mut self) {
        let fc = self.framer.counters();
        self.counters = DecoderCounters {
            bytes: fc.bytes,
            frames: fc.frames,
            bad_frames: fc.bad_frames + self.assembler.bad_content,
            skipped_frames: self.assembler.skipped_frames,
            skipped_bytes: fc.skipped_bytes,
            samples: self.assembler.samples,
        };
    }
}

/// The attitude item a simulated device sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AttitudeItem {
    #[default]
    Quaternion,
    RotationMatrix,
    EulerAngles,
}

/// The acceleration item a simulated device sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ForceItem {
    #[default]
    Acceleration,
    /// In ENU (DataID 0x403x without coordinate bits), gravity removed.
    FreeAcceleration,
}

/// How [`encode_mtdata2`] writes a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EncodeOptions {
    pub precision: Precision,
    pub attitude: AttitudeItem,
    /// The local frame of the attitude item.
    pub coordinates: Coordinates,
    pub force: ForceItem,
    /// What a free acceleration has removed, m/s^2.
    pub gravity: f64,
    pub status: u32,
}

impl Default for EncodeOptions {
    fn default() -> Self {
        Self {
            precision: Precision::Float32,
            attitude: AttitudeItem::Quaternion,
            coordinates: Coordinates::Enu,
            force: ForceItem::Acceleration,
            gravity: ahrs::G0,
            status: STATUS_SELF_TEST | STATUS_FILTER_VALID,
        }
    }
}

/// The longest frame [`encode_mtdata2`] writes: PacketCounter (5),
/// SampleTimeFine (7), a float64 rotation matrix (75), acceleration and
/// rate of turn (27 each), StatusWord (7), plus header and checksum (5).
pub const MTDATA2_ENCODED_MAX: usize = 153;

/// Appends to a fixed buffer; bytes past its end are dropped (the callers
/// size their buffers so that never happens).
struct Writer<'a> {
    out: &'a mut [u8],
    pos: usize,
}

impl Writer<'_> {
    fn put(&mut self, bytes: &[u8]) {
        if let Some(dst) = self.out.get_mut(self.pos..self.pos + bytes.len()) {
            dst.copy_from_slice(bytes);
        }
        self.pos += bytes.len();
    }

    fn item_header(&mut self, id: u16, size: usize) {
        self.put(&id.to_be_bytes());
        self.put(&[size as u8]);
    }

    fn reals(&mut self, id: u16, values: &[f64], precision: Precision) {
        let id = id | precision.bits();
        self.item_header(id, values.len() * precision.size());
        for &v in values {
            let mut b = [0u8; 8];
            let n = encode_real(v, precision, &mut b);
            self.put(&b[..n]);
        }
    }
}

/// Writes the MTData2 frame a device mounted with `c_s_b` sends for the
/// body sample `body` (see [`ahrs::to_device`]): PacketCounter,
/// SampleTimeFine, the chosen attitude item, the chosen acceleration item,
/// RateOfTurn (zero: a body sample has no rate) and StatusWord. Returns the
/// frame's length.
pub fn encode_mtdata2<const N: usize>(
    out: &mut [u8; N],
    body: &AhrsSample,
    c_s_b: &Matrix3<f64>,
    sample_time_fine: u32,
    packet_counter: u16,
    opts: &EncodeOptions,
) -> usize {
    const {
        assert!(
            N >= MTDATA2_ENCODED_MAX,
            "buffer shorter than MTDATA2_ENCODED_MAX"
        )
    };
    let (c_s_g, f_s) = ahrs::to_device(body, c_s_b);
    let p = opts.precision;
    let mut w = Writer {
        out: &mut out[..],
        pos: 0,
    };
    w.put(&[PREAMBLE, BID_MASTER, MID_MTDATA2, 0]);
    w.item_header(data_id::PACKET_COUNTER, 2);
    w.put(&packet_counter.to_be_bytes());
    w.item_header(data_id::SAMPLE_TIME_FINE, 4);
    w.put(&sample_time_fine.to_be_bytes());
    // C_s^L = C_g^L C_s^g, C_g^L the transpose of C_L^g.
    let c_s_l = opts.coordinates.to_enu().transpose() * c_s_g;
    let coords = opts.coordinates.bits();
    match opts.attitude {
        AttitudeItem::Quaternion => {
            let q = quaternion_from_matrix(&c_s_l);
            w.reals(data_id::QUATERNION | coords, &[q.w, q.i, q.j, q.k], p);
        }
        AttitudeItem::RotationMatrix => {
            w.reals(data_id::ROTATION_MATRIX | coords, c_s_l.as_slice(), p);
        }
        AttitudeItem::EulerAngles => {
            let [r, pi, y] = ahrs::zyx_from_c_s_g(&c_s_l).map(f64::to_degrees);
            w.reals(data_id::EULER_ANGLES | coords, &[r, pi, y], p);
        }
    }
    match opts.force {
        ForceItem::Acceleration => w.reals(data_id::ACCELERATION, f_s.as_slice(), p),
        ForceItem::FreeAcceleration => {
            let a = ahrs::free_from_specific_force(&c_s_g, &f_s, opts.gravity);
            w.reals(data_id::FREE_ACCELERATION, a.as_slice(), p);
        }
    }
    w.reals(data_id::RATE_OF_TURN, &[0.0; 3], p);
    w.item_header(data_id::STATUS_WORD, 4);
    w.put(&opts.status.to_be_bytes());
    let len = w.pos - 4;
    let pos = w.pos;
    out[3] = len as u8;
    out[pos] = checksum(&out[1..pos]);
    pos + 1
}

/// Writes a complete frame with any payload (extended length from 255
/// bytes on); `None` if the payload is longer than [`MAX_PAYLOAD_LEN`] or
/// `out` is too short.
pub fn encode_frame(bid: u8, mid: u8, payload: &[u8], out: &mut [u8]) -> Option<usize> {
    if payload.len() > MAX_PAYLOAD_LEN {
        return None;
    }
    let header = if payload.len() < MIN_EXTENDED_LEN {
        4
    } else {
        6
    };
    let total = header + payload.len() + 1;
    let out = out.get_mut(..total)?;
    out[0] = PREAMBLE;
    out[1] = bid;
    out[2] = mid;
    if header == 4 {
        out[3] = payload.len() as u8;
    } else {
        out[3] = LEN_EXTENDED;
        out[4..6].copy_from_slice(&(payload.len() as u16).to_be_bytes());
    }
    out[header..total - 1].copy_from_slice(payload);
    out[total - 1] = checksum(&out[1..total - 1]);
    Some(total)
}

/// A frame without payload from the master bus id: a command such as
/// GoToConfig, or its acknowledgement (`mid` + 1).
pub fn encode_empty(mid: u8) -> [u8; 5] {
    let mut f = [PREAMBLE, BID_MASTER, mid, 0, 0];
    f[4] = checksum(&f[1..4]);
    f
}

/// The SetOutputConfiguration acknowledgement (MID 0xC1) listing
/// `(DataID, frequency)` pairs (0xFFFF: every frame), as an MT echoes the
/// configuration it accepted; `None` if `out` is too short.
pub fn encode_output_configuration_ack(items: &[(u16, u16)], out: &mut [u8]) -> Option<usize> {
    // 512 pairs fill the longest payload.
    let mut payload = [0u8; MAX_PAYLOAD_LEN];
    let mut n = 0;
    for &(id, hz) in items {
        let dst = payload.get_mut(n..n + 4)?;
        dst[..2].copy_from_slice(&id.to_be_bytes());
        dst[2..].copy_from_slice(&hz.to_be_bytes());
        n += 4;
    }
    encode_frame(
        BID_MASTER,
        MID_SET_OUTPUT_CONFIGURATION_ACK,
        &payload[..n],
        out,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use trackfuse_core::conventions::{Euler, rotation_angle_between};
    use trackfuse_core::mounting::Mounting;

    fn hex(s: &str) -> Vec<u8> {
        let s: String = s.chars().filter(|c| !c.is_whitespace()).collect();
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    /// Frame X1 of the notes (einride testdata/1 frame #1: Euler, float32).
    const X1: &str = "faff3671102002a9871060040314edb710100c07dca26007e301140d2f1837e020040000000520300cc2c6ec743e083f53c33330cb40200c3ce7e9cbc11a8e2fbfd04d0c40100c39931323bdc5d49bbc8552c480200c3ab21f42bb513ab9bb51e94c8030103f80000136e3ff0cb785e822b78657df19";

    fn flu() -> Matrix3<f64> {
        Mounting::Flu.c_s_b()
    }

    /// Decodes `bytes` fed in chunks of `chunk`, then finishes.
    fn decode(
        bytes: &[u8],
        chunk: usize,
        c_s_b: Matrix3<f64>,
    ) -> (Vec<DeviceSample>, DecoderCounters, XsensDecoder) {
        let mut d = XsensDecoder::new(c_s_b, ahrs::G0);
        let mut out = Vec::new();
        for c in bytes.chunks(chunk.max(1)) {
            d.feed(c, |s| out.push(s));
        }
        d.finish(|s| out.push(s));
        (out, *d.counters(), d)
    }

    fn body(heading: f64, pitch: f64, roll: f64, f: [f64; 3]) -> AhrsSample {
        AhrsSample {
            t: Timestamp(0),
            attitude: Euler::from_deg(heading, pitch, roll),
            f_b: Vector3::from(f),
        }
    }

    fn encode(
        body: &AhrsSample,
        c_s_b: &Matrix3<f64>,
        fine: u32,
        counter: u16,
        opts: &EncodeOptions,
    ) -> Vec<u8> {
        let mut buf = [0u8; MTDATA2_ENCODED_MAX];
        let n = encode_mtdata2(&mut buf, body, c_s_b, fine, counter, opts);
        buf[..n].to_vec()
    }

    /// `k` frames 10 ms apart with slowly changing attitude and force.
    fn stream(k: usize) -> Vec<u8> {
        let mut s = Vec::new();
        for i in 0..k {
            let x = i as f64;
            let b = body(
                x * 7.0,
                10.0 - x * 0.3,
                x * 2.0 - 40.0,
                [0.1 * x, -0.2, 9.8],
            );
            s.extend(encode(
                &b,
                &flu(),
                1000 + 100 * i as u32,
                i as u16,
                &EncodeOptions::default(),
            ));
        }
        s
    }

    #[test]
    fn documented_commands_have_good_checksums_and_encode_byte_exactly() {
        for (mid, h) in [
            (MID_REQ_DID, "faff000001"),
            (MID_GOTO_CONFIG, "faff3000d1"),
            (MID_GOTO_CONFIG_ACK, "faff3100d0"),
            (MID_GOTO_MEASUREMENT, "faff1000f1"),
            (MID_GOTO_MEASUREMENT_ACK, "faff1100f0"),
            (0x18, "faff1800e9"),
            (0x19, "faff1900e8"),
        ] {
            assert_eq!(encode_empty(mid).to_vec(), hex(h));
            assert!(frame_checksum_ok(&hex(h)));
        }
        let mut out = [0u8; 32];
        let n = encode_output_configuration_ack(&[(0x1020, 0xFFFF), (0x1060, 0xFFFF)], &mut out)
            .unwrap();
        assert_eq!(out[..n].to_vec(), hex("faffc1081020ffff1060ffff9c"));
        assert!(!frame_checksum_ok(&hex("faff3000d2")));
        assert!(!frame_checksum_ok(&[PREAMBLE]));
        assert!(!frame_checksum_ok(&[]));
    }

    #[test]
    fn the_x1_worked_example_gives_the_notes_angles_with_the_flu_mounting() {
        let (s, c, d) = decode(&hex(X1), 7, flu());
        assert_eq!(
            (s.len(), c.frames, c.bad_frames, c.skipped_frames),
            (1, 1, 0, 0)
        );
        let [h, p, r] = s[0].sample.attitude.to_deg();
        assert!((h - 269.1906).abs() < 1e-4, "{h}");
        assert!((p - -0.1331).abs() < 1e-4, "{p}");
        assert!((r - -99.4618).abs() < 1e-4, "{r}");
        // Device time: SampleTimeFine 51703223 ticks of 100 us.
        assert_eq!(
            s[0].time,
            DeviceTime::Clock(Timestamp(51_703_223 * 100_000))
        );
        assert_eq!(s[0].sample.t, Timestamp(51_703_223 * 100_000));
        // f^b = C_s^b f^s: flu maps device (x, y, z) to b (-y, x, z).
        let f = s[0].sample.f_b;
        assert!(
            (f - Vector3::new(9.659712791442871, 0.028309723362326622, -1.6273512840270996)).norm()
                < 1e-6
        );
        // StatusWord 5: self-test and GNSS fix, filter not valid.
        let st = d.last_status().unwrap();
        assert!(st.full_word && st.self_test() && st.gnss_fix() && !st.filter_valid());
    }

    #[test]
    fn number_formats_decode_the_documented_bytes() {
        // X3: roll F9 C3 C6 08 in 12.20.
        let v = decode_real(&hex("f9c3c608"), Precision::Fixed1220).unwrap();
        assert_eq!(v, -104_610_296.0 / 1_048_576.0);
        // 16.32: fraction first, then the integer part: -1.5 is
        // int64 0x...FFFE_8000_0000.
        assert_eq!(
            decode_real(&hex("80000000fffe"), Precision::Fixed1632),
            Some(-1.5)
        );
        assert_eq!(
            decode_real(&hex("000000010000"), Precision::Fixed1632),
            Some(1.0 / 4_294_967_296.0)
        );
        let mut b = [0u8; 8];
        assert_eq!(encode_real(-1.5, Precision::Fixed1632, &mut b), 6);
        assert_eq!(b[..6].to_vec(), hex("80000000fffe"));
        assert_eq!(encode_real(1.0, Precision::Float64, &mut b[..4]), 0);
        assert_eq!(decode_real(&hex("3f800000"), Precision::Float32), Some(1.0));
        assert_eq!(decode_real(&hex("3f80"), Precision::Float32), None);
        for p in Precision::ALL {
            for v in [0.0, 1.0, -1.0, 123.456, -2047.5, 1e-4] {
                let n = encode_real(v, p, &mut b);
                let back = decode_real(&b[..n], p).unwrap();
                assert!((back - v).abs() <= p.resolution(v), "{p:?} {v} {back}");
                assert_eq!(Precision::from_bits(p.bits()), p);
            }
        }
        // Fixed point saturates instead of wrapping.
        let n = encode_real(5000.0, Precision::Fixed1220, &mut b);
        assert!(decode_real(&b[..n], Precision::Fixed1220).unwrap() > 2047.0);
    }

    #[test]
    fn the_item_walk_skips_unknown_ids_and_rejects_an_overrun() {
        // Unknown 0x7777 (3 bytes) between PacketCounter and StatusByte.
        let payload = hex("1020020007 7777 03 010203 e010 01 05");
        let items: Vec<_> = MtData2Items::new(&payload)
            .collect::<Result<_, _>>()
            .unwrap();
        assert_eq!(items.len(), 3);
        assert_eq!(items[0].value(), Ok(Value::U16(7)));
        assert_eq!(items[1].value(), Ok(Value::Bytes(&[1, 2, 3][..])));
        assert_eq!(items[2].value(), Ok(Value::U8(5)));
        // The last item claims 6 bytes, 5 remain.
        let mut bad = payload.clone();
        bad.extend(hex("4020060102030405"));
        let r: Vec<_> = MtData2Items::new(&bad).collect();
        assert_eq!(r.len(), 4);
        assert_eq!(r[3], Err(Malformed));
        // Two stray bytes at the end are malformed too.
        assert_eq!(
            MtData2Items::new(&[0x10, 0x20]).collect::<Vec<_>>(),
            [Err(Malformed)]
        );
        // A known item of the wrong size.
        let item = Item {
            id: DataId(0x4020),
            data: &[0; 11],
        };
        assert_eq!(item.value(), Err(Malformed));
        // As a frame: a good checksum, but bad content.
        let mut frame = [0u8; 64];
        let n = encode_frame(BID_MASTER, MID_MTDATA2, &bad, &mut frame).unwrap();
        let (s, c, _) = decode(&frame[..n], n, flu());
        assert!(s.is_empty());
        assert_eq!((c.frames, c.bad_frames, c.skipped_frames), (1, 1, 0));
    }

    #[test]
    fn frames_without_a_sample_are_skipped_not_bad() {
        let mut bytes = Vec::new();
        bytes.extend(encode_empty(MID_GOTO_CONFIG_ACK));
        // MTData2 with a quaternion but no acceleration (X5 of the notes).
        bytes.extend(hex("faff3626102002468210600401c4fc3e2010103f71ce6cbea56bcf3c613bd8bd691d25e020040040000312"));
        // MTData2 with an acceleration but no attitude.
        let mut f = [0u8; 64];
        let n = encode_frame(
            BID_MASTER,
            MID_MTDATA2,
            &hex("40200c000000000000000000000000"),
            &mut f,
        )
        .unwrap();
        bytes.extend(&f[..n]);
        let (s, c, d) = decode(&bytes, 3, flu());
        assert!(s.is_empty());
        assert_eq!(
            (c.frames, c.bad_frames, c.skipped_frames, c.skipped_bytes),
            (3, 0, 3, 0)
        );
        // X5's StatusWord 0x00400003 is still seen.
        assert_eq!(d.last_status().map(|s| s.bits), Some(0x0040_0003));
        assert!(d.last_status().unwrap().filter_valid());
    }

    #[test]
    fn impossible_extended_lengths_are_bad_and_the_next_frame_is_kept() {
        let good = stream(2);
        for ext in [0u16, 254, 2049, 0xFFFF] {
            let mut bytes = vec![PREAMBLE, BID_MASTER, MID_MTDATA2, LEN_EXTENDED];
            bytes.extend(ext.to_be_bytes());
            bytes.extend(&good);
            let (s, c, _) = decode(&bytes, 5, flu());
            assert_eq!((s.len(), c.bad_frames), (2, 1), "{ext}");
            assert_eq!(c.skipped_bytes, 6);
        }
        // 255 and 2048 are accepted.
        for len in [255usize, 2048] {
            let payload = vec![0u8; len];
            let mut f = vec![0u8; MAX_FRAME_LEN];
            let n = encode_frame(BID_MASTER, 0x77, &payload, &mut f).unwrap();
            assert_eq!(n, len + 7);
            let (_, c, _) = decode(&f[..n], 100, flu());
            assert_eq!((c.frames, c.skipped_frames, c.bad_frames), (1, 1, 0));
        }
        assert!(encode_frame(BID_MASTER, 0x77, &[0; 2049], &mut [0u8; 4096]).is_none());
    }

    #[test]
    fn a_frame_starting_inside_a_damaged_one_is_found() {
        let frames = stream(3);
        let len = frames.len() / 3;
        // The first frame's tail is lost: its header claims bytes that now
        // belong to the second frame, whose start lies inside it.
        let mut bytes = frames[..len - 10].to_vec();
        bytes.extend(&frames[len..]);
        for chunk in [1, 7, 1000] {
            let (s, c, _) = decode(&bytes, chunk, flu());
            assert_eq!((s.len(), c.bad_frames), (2, 1), "chunk {chunk}");
            assert_eq!(c.skipped_bytes as usize, len - 10);
        }
        // A false preamble claiming 2048 bytes before a good frame: the
        // good frame comes out once the claim is seen to fail (at the end
        // of input at the latest).
        let mut bytes = vec![PREAMBLE, BID_MASTER, 0x36, LEN_EXTENDED, 0x08, 0x00];
        bytes.extend(&frames);
        let (s, c, _) = decode(&bytes, 64, flu());
        assert_eq!(s.len(), 3);
        assert_eq!(c.frames, 3);
    }

    #[test]
    fn sample_time_fine_unwraps_at_one_day_and_at_2_32() {
        for (start, period) in [
            (SAMPLE_TIME_FINE_DAY - 1_050, SAMPLE_TIME_FINE_DAY),
            (SAMPLE_TIME_FINE_U32 - 1_050, SAMPLE_TIME_FINE_U32),
        ] {
            let mut bytes = Vec::new();
            for i in 0..40u64 {
                let raw = ((start + 100 * i) % period) as u32;
                bytes.extend(encode(
                    &body(0.0, 0.0, 0.0, [0.0, 0.0, 9.8]),
                    &flu(),
                    raw,
                    i as u16,
                    &EncodeOptions::default(),
                ));
            }
            let (s, c, d) = decode(&bytes, 13, flu());
            assert_eq!(c.samples, 40);
            assert_eq!(d.time_restarts(), 0);
            for (i, s) in s.iter().enumerate() {
                let expect = (start + 100 * i as u64) * 100_000;
                assert_eq!(
                    s.time,
                    DeviceTime::Clock(Timestamp(expect as i64)),
                    "{period} {i}"
                );
                assert_eq!(s.sample.t, Timestamp(expect as i64));
            }
        }
        // A 2^32 device seen below one day first: the step across one day
        // is forward, the later wrap at 2^32 is found.
        let mut u = SampleTimeUnwrapper::new();
        assert_eq!(u.push(863_999_950), 863_999_950);
        assert_eq!(u.push(864_000_050), 864_000_050);
        assert_eq!(u.period(), SAMPLE_TIME_FINE_U32);
        assert_eq!(u.push(u32::MAX - 49), u64::from(u32::MAX) - 49);
        assert_eq!(u.push(50), SAMPLE_TIME_FINE_U32 + 50);
    }

    #[test]
    fn a_device_restart_starts_a_new_epoch_without_a_jump() {
        let mut u = SampleTimeUnwrapper::new();
        assert_eq!(u.push(5_000_000), 5_000_000);
        assert_eq!(u.push(5_000_100), 5_000_100);
        // Back to near zero: the forward difference modulo a day is
        // almost a day, so this is a restart, not a wrap.
        assert_eq!(u.push(1_000), 5_000_200);
        assert_eq!(u.push(1_100), 5_000_300);
        assert_eq!(u.restarts(), 1);
        // A stamp 19 ticks older (a GNSS frame) is neither.
        assert_eq!(u.push(1_081), 5_000_281);
        assert_eq!(u.push(1_200), 5_000_400);
        assert_eq!(u.restarts(), 1);
        // A wrap 10 s after the period's end is still a wrap; 10 s and a
        // tick is a restart.
        let mut u = SampleTimeUnwrapper::new();
        u.push(863_999_000);
        assert_eq!(
            u.push((MAX_WRAP_GAP_TICKS - 1_000) as u32),
            SAMPLE_TIME_FINE_DAY + MAX_WRAP_GAP_TICKS - 1_000
        );
        let mut u = SampleTimeUnwrapper::new();
        u.push(863_999_000);
        u.push(863_999_100);
        assert_eq!(u.push((MAX_WRAP_GAP_TICKS - 899) as u32), 863_999_200);
        assert_eq!(u.restarts(), 1);
    }

    #[test]
    fn without_sample_time_fine_the_packet_counter_is_the_time() {
        let b = body(10.0, 1.0, 2.0, [0.0, 0.0, 9.8]);
        let full = encode(&b, &flu(), 0, 0, &EncodeOptions::default());
        // Drop the SampleTimeFine item (bytes 9..16) and re-frame.
        let payload: Vec<u8> = full[4..9]
            .iter()
            .chain(&full[16..full.len() - 1])
            .copied()
            .collect();
        let mut bytes = Vec::new();
        for counter in [65_534u16, 65_535, 0, 3] {
            let mut p = payload.clone();
            p[3..5].copy_from_slice(&counter.to_be_bytes());
            let mut f = [0u8; 256];
            let n = encode_frame(BID_MASTER, MID_MTDATA2, &p, &mut f).unwrap();
            bytes.extend(&f[..n]);
        }
        let (s, _, _) = decode(&bytes, 9, flu());
        let times: Vec<_> = s.iter().map(|s| s.time).collect();
        assert_eq!(
            times,
            [65_534, 65_535, 65_536, 65_539].map(DeviceTime::Counter)
        );
        assert!(s.iter().all(|s| s.sample.t == Timestamp(0)));
        // Neither: no device time.
        let p: Vec<u8> = full[16..full.len() - 1].to_vec();
        let mut f = [0u8; 256];
        let n = encode_frame(BID_MASTER, MID_MTDATA2, &p, &mut f).unwrap();
        let (s, _, _) = decode(&f[..n], n, flu());
        assert_eq!(s[0].time, DeviceTime::None);
    }

    #[test]
    fn a_status_byte_is_the_low_bits_and_a_status_word_wins() {
        let mut f = [0u8; 64];
        let n = encode_frame(BID_MASTER, MID_MTDATA2, &hex("e01001 07"), &mut f).unwrap();
        let mut d = XsensDecoder::new(flu(), ahrs::G0);
        d.feed(&f[..n], |_| {});
        assert_eq!(
            d.last_status(),
            Some(Status {
                bits: 7,
                full_word: false
            })
        );
        let n = encode_frame(
            BID_MASTER,
            MID_MTDATA2,
            &hex("e0200400080002e0100103"),
            &mut f,
        )
        .unwrap();
        d.feed(&f[..n], |_| {});
        let st = d.last_status().unwrap();
        assert_eq!(
            st,
            Status {
                bits: 0x0008_0002,
                full_word: true
            }
        );
        assert!(st.clipping() && st.filter_valid() && !st.self_test());
    }

    #[test]
    fn a_damaged_attitude_is_a_bad_frame() {
        // A quaternion of norm 2 in a frame with a good checksum.
        let payload = hex("2010104000000000000000000000000000000040200c000000000000000000000000");
        let mut f = [0u8; 64];
        let n = encode_frame(BID_MASTER, MID_MTDATA2, &payload, &mut f).unwrap();
        let (s, c, _) = decode(&f[..n], n, flu());
        assert!(s.is_empty());
        assert_eq!((c.frames, c.bad_frames), (1, 1));
    }

    fn attitude() -> impl Strategy<Value = Euler> {
        (0.0..360.0f64, -89.0..89.0f64, -179.0..179.0f64)
            .prop_map(|(h, p, r)| Euler::from_deg(h, p, r))
    }

    fn mounting() -> impl Strategy<Value = Matrix3<f64>> {
        prop::sample::select(vec![Mounting::Rfu, Mounting::Flu, Mounting::Frd])
            .prop_map(|m| m.c_s_b())
    }

    fn round_trip(body: &AhrsSample, c_s_b: &Matrix3<f64>, opts: &EncodeOptions) -> DeviceSample {
        let bytes = encode(body, c_s_b, 1234, 5, opts);
        let mut d = XsensDecoder::new(*c_s_b, opts.gravity);
        let mut out = Vec::new();
        d.feed(&bytes, |s| out.push(s));
        assert_eq!(out.len(), 1, "{:?}", d.counters());
        out[0]
    }

    /// The attitude bound of each format (the angle between the matrices,
    /// rad): float32 about 1e-7 per number, 12.20 5e-7 per number (a
    /// rotation matrix of nine such is not quite orthonormal), 1e-6 deg per
    /// Euler angle, 16.32 2e-10, float64 exact but for the Euler and quaternion
    /// conversions near gimbal lock.
    fn attitude_bound(p: Precision) -> f64 {
        match p {
            Precision::Float32 => 2e-6,
            Precision::Fixed1220 => 5e-6,
            Precision::Fixed1632 => 1e-8,
            Precision::Float64 => 1e-8,
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        #[test]
        fn arbitrary_bytes_never_panic_and_cost_linear_work(
            bytes in prop::collection::vec(any::<u8>(), 0..6000),
            chunk in 1usize..300,
            seeded in any::<bool>(),
        ) {
            // Seeded: make preambles and extended lengths frequent.
            let bytes: Vec<u8> = if seeded {
                bytes.iter().enumerate().map(|(i, &b)| match i % 7 {
                    0 => PREAMBLE, 1 => BID_MASTER, 3 if b & 1 == 0 => LEN_EXTENDED, _ => b,
                }).collect()
            } else { bytes };
            let mut d = XsensDecoder::new(flu(), ahrs::G0);
            for c in bytes.chunks(chunk) {
                d.feed(c, |_| {});
            }
            let fc = *d.framer_counters();
            prop_assert_eq!(fc.bytes, bytes.len() as u64);
            // Every byte is in a good frame, skipped, or still pending.
            prop_assert_eq!(fc.frame_bytes + fc.skipped_bytes + d.framer.pending() as u64, fc.bytes);
            prop_assert!(d.work() <= 8 * bytes.len() as u64, "work {} for {}", d.work(), bytes.len());
            d.finish(|_| {});
            let fc = *d.framer_counters();
            prop_assert_eq!(fc.frame_bytes + fc.skipped_bytes, fc.bytes);
            prop_assert!(d.work() <= 12 * bytes.len() as u64, "work {} for {}", d.work(), bytes.len());
            let c = d.counters();
            prop_assert_eq!(c.frames, c.samples + c.skipped_frames + d.assembler.bad_content);
        }

        #[test]
        fn valid_frames_spliced_into_garbage_are_recovered(
            garbage in prop::collection::vec(any::<u8>(), 1..300),
            at in 0usize..2000,
            chunk in 1usize..200,
        ) {
            let good = stream(30);
            let at = at % good.len();
            let mut bytes = good[..at].to_vec();
            bytes.extend(&garbage);
            bytes.extend(&good[at..]);
            let (s, _, _) = decode(&bytes, chunk, flu());
            // At most the frame the garbage cut is lost.
            prop_assert!(s.len() >= 29, "{} samples", s.len());
        }

        #[test]
        fn splitting_the_stream_anywhere_gives_the_same_samples(
            cuts in prop::collection::vec(0usize..3000, 0..20),
            garbage in prop::collection::vec(any::<u8>(), 0..100),
        ) {
            let mut bytes = stream(20);
            bytes.splice(700..700, garbage);
            let (whole, cw, _) = decode(&bytes, bytes.len(), flu());
            let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c % (bytes.len() + 1)).collect();
            cuts.sort_unstable();
            let mut d = XsensDecoder::new(flu(), ahrs::G0);
            let mut parts = Vec::new();
            let mut from = 0;
            for c in cuts.into_iter().chain([bytes.len()]) {
                d.feed(&bytes[from..c], |s| parts.push(s));
                from = c;
            }
            d.finish(|s| parts.push(s));
            prop_assert_eq!(&whole, &parts);
            prop_assert_eq!(&cw, d.counters());
        }

        #[test]
        fn encode_then_decode_gives_back_the_attitude_and_force(
            att in attitude(),
            f in prop::array::uniform3(-30.0..30.0f64),
            c_s_b in mounting(),
        ) {
            let body = AhrsSample { t: Timestamp(0), attitude: att, f_b: Vector3::from(f) };
            for precision in Precision::ALL {
                for attitude in [AttitudeItem::Quaternion, AttitudeItem::RotationMatrix, AttitudeItem::EulerAngles] {
                    let opts = EncodeOptions { precision, attitude, ..EncodeOptions::default() };
                    let got = round_trip(&body, &c_s_b, &opts);
                    let angle = rotation_angle_between(&got.sample.attitude.c_b_g(), &att.c_b_g());
                    prop_assert!(angle < attitude_bound(precision), "{:?} {:?}: {} rad", precision, attitude, angle);
                    prop_assert!((got.sample.attitude.c_b_g() - att.c_b_g()).amax() < attitude_bound(precision));
                    // Each axis within one step of the format (the
                    // mountings only permute and negate axes).
                    let err = (got.sample.f_b - body.f_b).amax();
                    prop_assert!(err <= precision.resolution(30.0), "{:?}: {}", precision, err);
                }
            }
        }

        #[test]
        fn free_acceleration_gives_the_same_force_as_acceleration(
            att in attitude(),
            f in prop::array::uniform3(-30.0..30.0f64),
            c_s_b in mounting(),
            gravity in 9.77..9.84f64,
        ) {
            let body = AhrsSample { t: Timestamp(0), attitude: att, f_b: Vector3::from(f) };
            for precision in [Precision::Fixed1632, Precision::Float64] {
                let acc = EncodeOptions { precision, gravity, ..EncodeOptions::default() };
                let free = EncodeOptions { force: ForceItem::FreeAcceleration, ..acc };
                let a = round_trip(&body, &c_s_b, &acc);
                let b = round_trip(&body, &c_s_b, &free);
                prop_assert!((a.sample.f_b - b.sample.f_b).amax() < 1e-7, "{:?}", a.sample.f_b - b.sample.f_b);
            }
            // Float32: the attitude's 1e-7 turns 40 m/s^2 by 4e-6.
            let free = EncodeOptions { force: ForceItem::FreeAcceleration, gravity, ..EncodeOptions::default() };
            let b = round_trip(&body, &c_s_b, &free);
            prop_assert!((b.sample.f_b - body.f_b).amax() < 2e-5);
        }

        #[test]
        fn ned_and_nwu_give_the_same_attitude_as_enu(
            att in attitude(),
            c_s_b in mounting(),
        ) {
            let body = AhrsSample { t: Timestamp(0), attitude: att, f_b: Vector3::new(0.1, 0.2, 9.8) };
            for attitude in [AttitudeItem::Quaternion, AttitudeItem::RotationMatrix, AttitudeItem::EulerAngles] {
                let enu = EncodeOptions { precision: Precision::Float64, attitude, ..EncodeOptions::default() };
                let reference = round_trip(&body, &c_s_b, &enu).sample.attitude.c_b_g();
                for coordinates in [Coordinates::Ned, Coordinates::Nwu] {
                    let opts = EncodeOptions { coordinates, ..enu };
                    let bytes = encode(&body, &c_s_b, 0, 0, &opts);
                    // The DataID carries the coordinate bits.
                    prop_assert_eq!(bytes[16..18].to_vec(), ((match attitude {
                        AttitudeItem::Quaternion => data_id::QUATERNION,
                        AttitudeItem::RotationMatrix => data_id::ROTATION_MATRIX,
                        AttitudeItem::EulerAngles => data_id::EULER_ANGLES,
                    }) | coordinates.bits() | 3).to_be_bytes().to_vec());
                    let got = round_trip(&body, &c_s_b, &opts).sample.attitude.c_b_g();
                    prop_assert!((got - reference).amax() < 1e-8, "{:?} {:?}", attitude, coordinates);
                }
                // Free acceleration is in ENU whatever the attitude's frame.
                let free = EncodeOptions { coordinates: Coordinates::Ned, force: ForceItem::FreeAcceleration, ..enu };
                prop_assert!((round_trip(&body, &c_s_b, &free).sample.f_b - body.f_b).amax() < 1e-8);
            }
        }
    }

    #[test]
    fn the_longest_encoded_frame_fits_its_bound() {
        let opts = EncodeOptions {
            precision: Precision::Float64,
            attitude: AttitudeItem::RotationMatrix,
            ..EncodeOptions::default()
        };
        let b = body(30.0, 5.0, -5.0, [0.0, 0.0, 9.8]);
        let bytes = encode(&b, &flu(), 7, 8, &opts);
        assert_eq!(bytes.len(), MTDATA2_ENCODED_MAX);
        assert!(frame_checksum_ok(&bytes));
        let default = encode(&b, &flu(), 7, 8, &EncodeOptions::default());
        // 4 + PacketCounter 5 + SampleTimeFine 7 + quaternion 19 +
        // acceleration 15 + rate 15 + StatusWord 7 + 1.
        assert_eq!(default.len(), 73);
    }

    #[test]
    fn a_level_device_facing_north_reads_heading_zero_with_flu() {
        // Xsens ENU yaw +90: the device x axis (forward with flu) points
        // North, so the eq. 7 heading is 0.
        let b = body(0.0, 0.0, 0.0, [0.0, 0.0, 9.8]);
        let (c_s_g, _) = ahrs::to_device(&b, &flu());
        let [r, p, y] = ahrs::zyx_from_c_s_g(&c_s_g).map(f64::to_degrees);
        assert!(
            r.abs() < 1e-9 && p.abs() < 1e-9 && (y - 90.0).abs() < 1e-9,
            "{r} {p} {y}"
        );
        let got = round_trip(&b, &flu(), &EncodeOptions::default());
        assert!(got.sample.attitude.heading.abs() < 1e-6);
        assert!((got.sample.f_b.z - 9.8).abs() < 1e-6);
    }
}
