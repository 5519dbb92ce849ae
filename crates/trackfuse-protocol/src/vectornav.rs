//! VectorNav VN-100 / VN-200 / VN-300 output, ASCII and binary on the same
//! port (`docs/protocol-vectornav.md`).
//!
//! Layers, each public so tests and fuzzing can reach it:
//!
//! - [`checksum8`], [`crc16`]: the two checks (8-bit XOR, CRC-16/XMODEM).
//! - ASCII: [`check_sentence`] verifies `$...*HH` / `$...*HHHH` and
//!   [`parse_sentence`] reads `$VNYMR`, `$VNQMR`, `$VNQAR` and `$VNYPR`;
//!   every other sentence with a good check is [`Sentence::Other`].
//! - Binary: [`binary_packet_len`] computes a packet's length from its
//!   group and field words (it is not transmitted), [`for_each_field`]
//!   walks the payload, [`parse_binary`] checks the CRC and picks the
//!   fields a sample needs.
//! - [`VectorNavDecoder`]: the stream decoder. Each frame is recognised by
//!   its first byte: `$` an ASCII sentence, `0xFA` a binary packet. It
//!   holds the frame being read in one fixed buffer; a frame that fails
//!   (bad check, impossible header, a byte an ASCII line cannot contain,
//!   too long) is counted and the bytes after its first byte are scanned
//!   again, so a false sync byte inside garbage or inside a payload costs
//!   no real frame behind it.
//! - [`VectorNavEncoder`]: what the simulated device sends for a body
//!   sample, into caller-given fixed buffers.
//!
//! Conventions: the device reports its attitude relative to NED, body axes
//! as printed on the case (x forward, y right, z down when mounted
//! normally). Yaw, pitch, roll are the Z-Y'-X'' sequence
//! (`C_s^ned = Rz(yaw) Ry(pitch) Rx(roll)`, [`c_s_g_from_zyx`]); the
//! quaternion is `(x, y, z, w)`, scalar last, in ASCII and binary alike.
//! `C_s^enu = C_NED_TO_ENU C_s^ned`, then [`to_body`] applies the mounting.
//! The accelerometer output is specific force in s (a level device reads
//! about -9.8 on its z, which points down), used as it is.

use std::io::Write;

use nalgebra::{Matrix3, Vector3};

use crate::ahrs::{
    C_NED_TO_ENU, DecoderCounters, DeviceSample, DeviceTime, c_s_g_from_quaternion, c_s_g_from_zyx,
    to_body, to_device, zyx_from_c_s_g,
};
use crate::line::number;
use trackfuse_core::conventions::quaternion_from_matrix;
use trackfuse_core::samples::AhrsSample;
use trackfuse_core::time::Timestamp;

/// First byte of a binary packet.
pub const SYNC: u8 = 0xFA;
/// First byte of an ASCII sentence.
pub const DOLLAR: u8 = b'$';

/// The longest ASCII sentence accepted, from `$` to the last check digit
/// (without CR LF): about twice the longest VectorNav output sentence
/// (`$VNRRG,27,...` is 130 bytes), so a line without its end is given up
/// after a bounded number of bytes.
pub const MAX_SENTENCE_LEN: usize = 256;

/// Field sizes in bytes by bit, per binary group (index 0 = group 1,
/// Common), from the vendor library's `BinaryGroupLengths`. Group 7
/// (GNSS2) has group 4's layout.
pub const FIELD_SIZES: [&[u8]; 7] = [
    &[8, 8, 8, 12, 16, 12, 24, 12, 12, 24, 20, 28, 2, 4, 8],
    &[8, 8, 8, 2, 8, 8, 8, 4, 4, 1],
    &[2, 12, 12, 12, 4, 4, 16, 12, 12, 12, 12, 2, 40],
    &[8, 8, 2, 1, 1, 24, 24, 12, 12, 12, 4, 4, 2, 28],
    &[2, 12, 16, 36, 12, 12, 12, 12, 12, 12, 28, 24, 12],
    &[2, 24, 24, 12, 12, 12, 12, 12, 12, 4, 4, 68, 64],
    &[8, 8, 2, 1, 1, 24, 24, 12, 12, 12, 4, 4, 2, 28],
];

const fn max_binary_len() -> usize {
    // Sync, group byte, one field word per group, every field, CRC.
    let mut n = 2 + 2 * 7 + 2;
    let mut g = 0;
    while g < 7 {
        let sizes = FIELD_SIZES[g];
        let mut i = 0;
        while i < sizes.len() {
            n += sizes[i] as usize;
            i += 1;
        }
        g += 1;
    }
    n
}

/// The longest binary packet the field table allows (every field of every
/// group selected).
pub const MAX_BINARY_LEN: usize = max_binary_len();

/// The decoder's frame buffer: room for the longest frame of either kind
/// (the ASCII one with its CR and LF).
const BUF_LEN: usize = if MAX_BINARY_LEN > MAX_SENTENCE_LEN + 2 {
    MAX_BINARY_LEN
} else {
    MAX_SENTENCE_LEN + 2
};

/// Common-group (group 1) field bits used here.
pub mod common {
    pub const TIME_STARTUP: u16 = 1 << 0;
    pub const YAW_PITCH_ROLL: u16 = 1 << 3;
    pub const QUATERNION: u16 = 1 << 4;
    pub const ANGULAR_RATE: u16 = 1 << 5;
    pub const ACCEL: u16 = 1 << 8;
}

/// 8-bit XOR of `data` (the bytes between `$` and `*`).
pub fn checksum8(data: &[u8]) -> u8 {
    data.iter().fold(0, |acc, b| acc ^ b)
}

const CRC_TABLE: [u16; 256] = {
    let mut t = [0u16; 256];
    let mut i = 0;
    while i < 256 {
        let mut crc = (i as u16) << 8;
        let mut k = 0;
        while k < 8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
            k += 1;
        }
        t[i] = crc;
        i += 1;
    }
    t
};

/// CRC-16/XMODEM (poly 0x1021, init 0, no reflection, no final XOR): the
/// ASCII 4-digit check, and the binary one over everything after the sync.
pub fn crc16(data: &[u8]) -> u16 {
    data.iter().fold(0u16, |crc, &b| {
        (crc << 8) ^ CRC_TABLE[usize::from((crc >> 8) as u8 ^ b)]
    })
}

/// The check an ASCII sentence carried.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AsciiCheck {
    /// Two hex digits: [`checksum8`].
    Xor8,
    /// Four hex digits: [`crc16`].
    Crc16,
}

/// Why a sentence was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SentenceError {
    /// No `$` start, no `*`, a check of the wrong length or not hex, or a
    /// check that does not match.
    Checksum,
    /// `*XX` or `*XXXX`: the device's "no check" form. Its integrity
    /// cannot be known, so it is refused like a bad check.
    Unchecked,
    /// Good check, but too few fields or a field that is not a finite
    /// number.
    Malformed,
}

fn hex_value(digits: &[u8]) -> Option<u16> {
    digits.iter().try_fold(0u16, |acc, &d| {
        let v = match d {
            b'0'..=b'9' => d - b'0',
            b'A'..=b'F' => d - b'A' + 10,
            b'a'..=b'f' => d - b'a' + 10,
            _ => return None,
        };
        Some(acc << 4 | u16::from(v))
    })
}

/// Verifies a sentence `$<data>*<check>` (no CR LF) and returns the check
/// used and `<data>`.
pub fn check_sentence(line: &[u8]) -> Result<(AsciiCheck, &[u8]), SentenceError> {
    let rest = line.strip_prefix(b"$").ok_or(SentenceError::Checksum)?;
    let star = memchr::memrchr(b'*', rest).ok_or(SentenceError::Checksum)?;
    let (data, digits) = (&rest[..star], &rest[star + 1..]);
    if digits == b"XX" || digits == b"XXXX" {
        return Err(SentenceError::Unchecked);
    }
    let value = hex_value(digits).ok_or(SentenceError::Checksum)?;
    let (check, good) = match digits.len() {
        2 => (AsciiCheck::Xor8, u16::from(checksum8(data)) == value),
        4 => (AsciiCheck::Crc16, crc16(data) == value),
        _ => return Err(SentenceError::Checksum),
    };
    if good {
        Ok((check, data))
    } else {
        Err(SentenceError::Checksum)
    }
}

/// One checked ASCII sentence. Angles in degrees, magnetic field in Gauss,
/// acceleration (specific force) in m/s^2, rates in rad/s, all in device
/// axes; quaternions `(x, y, z, w)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sentence {
    /// `$VNYMR`: yaw, pitch, roll, mag, accel, gyro.
    Ymr {
        ypr_deg: [f64; 3],
        mag: [f64; 3],
        accel: [f64; 3],
        gyro: [f64; 3],
    },
    /// `$VNQMR`: quaternion, mag, accel, gyro.
    Qmr {
        q_xyzw: [f64; 4],
        mag: [f64; 3],
        accel: [f64; 3],
        gyro: [f64; 3],
    },
    /// `$VNQAR`: quaternion, accel, gyro.
    Qar {
        q_xyzw: [f64; 4],
        accel: [f64; 3],
        gyro: [f64; 3],
    },
    /// `$VNYPR`: yaw, pitch, roll only.
    Ypr { ypr_deg: [f64; 3] },
    /// Any other sentence with a good check (register replies `$VNRRG`,
    /// `$VNWRG`, errors `$VNERR`, other output types).
    Other,
}

/// The next `N` fields as finite numbers; fields after them are left
/// (some configurations append fields, e.g. `,T0000000543`).
fn numbers<'a, const N: usize>(
    fields: &mut impl Iterator<Item = &'a [u8]>,
) -> Result<[f64; N], SentenceError> {
    let mut out = [0.0; N];
    for v in &mut out {
        let field = fields.next().ok_or(SentenceError::Malformed)?;
        *v = number(field).map_err(|_| SentenceError::Malformed)?;
    }
    Ok(out)
}

fn split3<const N: usize>(v: &[f64; N], at: usize) -> [f64; 3] {
    [v[at], v[at + 1], v[at + 2]]
}

/// Checks and reads one sentence (as on the wire, without CR LF).
pub fn parse_sentence(line: &[u8]) -> Result<Sentence, SentenceError> {
    let (_, data) = check_sentence(line)?;
    let mut fields = data.split(|&b| b == b',');
    let header = fields.next().unwrap_or_default();
    Ok(match header {
        b"VNYMR" => {
            let v: [f64; 12] = numbers(&mut fields)?;
            Sentence::Ymr {
                ypr_deg: split3(&v, 0),
                mag: split3(&v, 3),
                accel: split3(&v, 6),
                gyro: split3(&v, 9),
            }
        }
        b"VNQMR" => {
            let v: [f64; 13] = numbers(&mut fields)?;
            Sentence::Qmr {
                q_xyzw: [v[0], v[1], v[2], v[3]],
                mag: split3(&v, 4),
                accel: split3(&v, 7),
                gyro: split3(&v, 10),
            }
        }
        b"VNQAR" => {
            let v: [f64; 10] = numbers(&mut fields)?;
            Sentence::Qar {
                q_xyzw: [v[0], v[1], v[2], v[3]],
                accel: split3(&v, 4),
                gyro: split3(&v, 7),
            }
        }
        b"VNYPR" => Sentence::Ypr {
            ypr_deg: numbers(&mut fields)?,
        },
        _ => Sentence::Other,
    })
}

/// Why a binary packet was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BinaryError {
    /// The first byte is not 0xFA.
    NoSync,
    /// Group byte 0, or bit 7 set (a second group byte: not produced by
    /// current firmware, layout unknown).
    UnsupportedGroups,
    /// A selected group with field word 0, bit 15 set (extension word,
    /// layout unknown) or a bit beyond the field table: the length cannot
    /// be known.
    UnsupportedFields,
    /// The packet is shorter or longer than its header says.
    Length,
    /// The CRC does not match.
    Crc,
}

fn group_payload_len(group: usize, fields: u16) -> Result<usize, BinaryError> {
    let sizes = FIELD_SIZES[group];
    if fields == 0 || fields >> sizes.len() != 0 {
        return Err(BinaryError::UnsupportedFields);
    }
    Ok(sizes
        .iter()
        .enumerate()
        .filter(|(bit, _)| fields & (1 << bit) != 0)
        .map(|(_, &s)| usize::from(s))
        .sum())
}

/// The whole length of the packet starting with `prefix` (sync to CRC), as
/// soon as its header is complete: `Ok(None)` while more header bytes are
/// needed, an error as soon as a byte makes the length unknowable.
pub fn binary_packet_len(prefix: &[u8]) -> Result<Option<usize>, BinaryError> {
    match prefix.first() {
        None => return Ok(None),
        Some(&SYNC) => {}
        Some(_) => return Err(BinaryError::NoSync),
    }
    let Some(&groups) = prefix.get(1) else {
        return Ok(None);
    };
    if groups == 0 || groups & 0x80 != 0 {
        return Err(BinaryError::UnsupportedGroups);
    }
    let mut total = 2 + 2 * groups.count_ones() as usize + 2;
    let mut word_at = 2;
    for group in 0..7 {
        if groups & (1 << group) == 0 {
            continue;
        }
        let (Some(&lo), Some(&hi)) = (prefix.get(word_at), prefix.get(word_at + 1)) else {
            return Ok(None);
        };
        total += group_payload_len(group, u16::from_le_bytes([lo, hi]))?;
        word_at += 2;
    }
    Ok(Some(total))
}

/// Calls `f(group, bit, bytes)` for every field of a packet (group 1..=7,
/// in wire order), after checking its header and length; the CRC is not
/// checked here.
pub fn for_each_field(packet: &[u8], mut f: impl FnMut(u8, u8, &[u8])) -> Result<(), BinaryError> {
    let len = binary_packet_len(packet)?.ok_or(BinaryError::Length)?;
    if len != packet.len() {
        return Err(BinaryError::Length);
    }
    let groups = packet[1];
    let mut word_at = 2;
    let mut at = 2 + 2 * groups.count_ones() as usize;
    for (group, sizes) in FIELD_SIZES.iter().enumerate() {
        if groups & (1 << group) == 0 {
            continue;
        }
        let fields = u16::from_le_bytes([packet[word_at], packet[word_at + 1]]);
        word_at += 2;
        for (bit, &size) in sizes.iter().enumerate() {
            if fields & (1 << bit) == 0 {
                continue;
            }
            let end = at + usize::from(size);
            // In range: the length check above summed these same sizes.
            let bytes = packet.get(at..end).ok_or(BinaryError::Length)?;
            f(group as u8 + 1, bit as u8, bytes);
            at = end;
        }
    }
    Ok(())
}

/// The fields of a binary packet a sample is made of, as sent (f32 in
/// device axes, degrees, rad/s, m/s^2, quaternion `(x, y, z, w)`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BinaryPacket {
    /// TimeStartup, ns since power-up.
    pub time_startup_ns: Option<u64>,
    pub ypr_deg: Option<[f32; 3]>,
    pub quaternion_xyzw: Option<[f32; 4]>,
    pub angular_rate: Option<[f32; 3]>,
    pub accel: Option<[f32; 3]>,
}

fn f32s<const N: usize>(bytes: &[u8]) -> Option<[f32; N]> {
    let mut out = [0f32; N];
    for (i, v) in out.iter_mut().enumerate() {
        let b = bytes.get(4 * i..4 * i + 4)?;
        *v = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    }
    Some(out)
}

/// Checks a whole packet (sync to CRC) and reads its sample fields. The
/// Common group's fields are used when present; else the same quantities
/// from the Time (TimeStartup), IMU (Accel, AngularRate) and Attitude
/// (YawPitchRoll, Quaternion) groups.
pub fn parse_binary(packet: &[u8]) -> Result<BinaryPacket, BinaryError> {
    let len = binary_packet_len(packet)?.ok_or(BinaryError::Length)?;
    if len != packet.len() {
        return Err(BinaryError::Length);
    }
    // A CRC over data followed by its own CRC (big-endian) is 0.
    if crc16(&packet[1..]) != 0 {
        return Err(BinaryError::Crc);
    }
    let mut p = BinaryPacket::default();
    for_each_field(packet, |group, bit, bytes| match (group, bit) {
        (1, 0) | (2, 0) => {
            p.time_startup_ns = p
                .time_startup_ns
                .or(bytes.try_into().ok().map(u64::from_le_bytes));
        }
        (1, 3) | (5, 1) => p.ypr_deg = p.ypr_deg.or(f32s(bytes)),
        (1, 4) | (5, 2) => p.quaternion_xyzw = p.quaternion_xyzw.or(f32s(bytes)),
        (1, 5) | (3, 10) => p.angular_rate = p.angular_rate.or(f32s(bytes)),
        (1, 8) | (3, 9) => p.accel = p.accel.or(f32s(bytes)),
        _ => {}
    })?;
    Ok(p)
}

/// Encodes `p`'s fields in the Common group (sync to CRC) into `out`;
/// returns the length. The inverse of [`parse_binary`] for packets that
/// use only the Common group.
pub fn encode_binary(p: &BinaryPacket, out: &mut [u8; ENCODED_BINARY_CAP]) -> usize {
    let mut fields = 0u16;
    let mut at = 4;
    let mut put = |bytes: &[u8], at: &mut usize| {
        out[*at..*at + bytes.len()].copy_from_slice(bytes);
        *at += bytes.len();
    };
    if let Some(t) = p.time_startup_ns {
        fields |= common::TIME_STARTUP;
        put(&t.to_le_bytes(), &mut at);
    }
    for (bit, values) in [
        (common::YAW_PITCH_ROLL, p.ypr_deg.as_ref().map(|v| &v[..])),
        (
            common::QUATERNION,
            p.quaternion_xyzw.as_ref().map(|v| &v[..]),
        ),
        (
            common::ANGULAR_RATE,
            p.angular_rate.as_ref().map(|v| &v[..]),
        ),
        (common::ACCEL, p.accel.as_ref().map(|v| &v[..])),
    ] {
        if let Some(values) = values {
            fields |= bit;
            for v in values {
                put(&v.to_le_bytes(), &mut at);
            }
        }
    }
    out[0] = SYNC;
    out[1] = 0x01;
    out[2..4].copy_from_slice(&fields.to_le_bytes());
    let crc = crc16(&out[1..at]);
    out[at..at + 2].copy_from_slice(&crc.to_be_bytes());
    at + 2
}

/// Room for the longest packet [`encode_binary`] writes: header, 8-byte
/// time, YawPitchRoll, Quaternion, AngularRate, Accel, CRC.
pub const ENCODED_BINARY_CAP: usize = 4 + 8 + 12 + 16 + 12 + 12 + 2;
/// Room for the longest sentence the encoder writes, with CR LF.
pub const ENCODED_SENTENCE_CAP: usize = MAX_SENTENCE_LEN + 2;

/// What a checked frame gave.
enum Outcome {
    Sample(DeviceSample),
    /// A good frame that carries no sample.
    Skipped,
    /// A good check but unusable content.
    Malformed,
}

fn outcome(
    c_s_ned: Option<Matrix3<f64>>,
    accel: Option<[f64; 3]>,
    time: DeviceTime,
    c_s_b: &Matrix3<f64>,
) -> Outcome {
    let (Some(c_s_ned), Some(accel)) = (c_s_ned, accel) else {
        return Outcome::Skipped;
    };
    let t = match time {
        DeviceTime::Clock(t) => t,
        _ => Timestamp(0),
    };
    match to_body(&(C_NED_TO_ENU * c_s_ned), &Vector3::from(accel), c_s_b, t) {
        Some(sample) => Outcome::Sample(DeviceSample { sample, time }),
        None => Outcome::Malformed,
    }
}

fn c_s_ned_from_ypr_deg([yaw, pitch, roll]: [f64; 3]) -> Matrix3<f64> {
    c_s_g_from_zyx(roll.to_radians(), pitch.to_radians(), yaw.to_radians())
}

/// `None` marks a quaternion that is not a rotation (damaged content).
fn c_s_ned_from_xyzw([x, y, z, w]: [f64; 4]) -> Option<Matrix3<f64>> {
    c_s_g_from_quaternion([w, x, y, z])
}

fn sentence_outcome(s: Sentence, c_s_b: &Matrix3<f64>) -> Outcome {
    let (att, accel) = match s {
        Sentence::Ymr { ypr_deg, accel, .. } => (Some(c_s_ned_from_ypr_deg(ypr_deg)), accel),
        Sentence::Qmr { q_xyzw, accel, .. } | Sentence::Qar { q_xyzw, accel, .. } => {
            match c_s_ned_from_xyzw(q_xyzw) {
                Some(c) => (Some(c), accel),
                None => return Outcome::Malformed,
            }
        }
        // Attitude only: a sample needs a specific force.
        Sentence::Ypr { .. } | Sentence::Other => return Outcome::Skipped,
    };
    outcome(att, Some(accel), DeviceTime::None, c_s_b)
}

fn widen<const N: usize>(v: [f32; N]) -> [f64; N] {
    v.map(f64::from)
}

fn binary_outcome(p: &BinaryPacket, c_s_b: &Matrix3<f64>) -> Outcome {
    let Some(accel) = p.accel else {
        return Outcome::Skipped;
    };
    let att = match (p.quaternion_xyzw, p.ypr_deg) {
        (Some(q), _) => match c_s_ned_from_xyzw(widen(q)) {
            Some(c) => c,
            None => return Outcome::Malformed,
        },
        (None, Some(ypr)) => c_s_ned_from_ypr_deg(widen(ypr)),
        (None, None) => return Outcome::Skipped,
    };
    let time = match p.time_startup_ns.map(i64::try_from) {
        Some(Ok(ns)) => DeviceTime::Clock(Timestamp(ns)),
        // Beyond 292 years of uptime: damaged.
        Some(Err(_)) => return Outcome::Malformed,
        None => DeviceTime::None,
    };
    outcome(Some(att), Some(widen(accel)), time, c_s_b)
}

fn is_sync(b: u8) -> bool {
    b == DOLLAR || b == SYNC
}

/// What the newest byte of the frame being read did.
enum Step {
    More,
    /// An ASCII line ended (its LF is the byte examined).
    AsciiEnd,
    /// A binary packet is complete and its CRC good.
    BinaryEnd,
    Fail,
}

/// The stream decoder (see the module documentation).
#[derive(Debug, Clone)]
pub struct VectorNavDecoder {
    c_s_b: Matrix3<f64>,
    /// The frame being read: `buf[0]` is `$` or 0xFA whenever `len > 0`;
    /// after a failure it may also hold bytes not yet examined.
    buf: [u8; BUF_LEN],
    len: usize,
    /// Bytes of `buf` examined for the current frame.
    pos: usize,
    /// A binary frame's whole length once its header is read, else 0.
    need: usize,
    counters: DecoderCounters,
    work: u64,
}

impl VectorNavDecoder {
    /// A decoder for a device mounted with `c_s_b` (`frd` is the default
    /// for this protocol, `trackfuse_core::mounting::Mounting::Frd`).
    pub fn new(c_s_b: Matrix3<f64>) -> Self {
        Self {
            c_s_b,
            buf: [0; BUF_LEN],
            len: 0,
            pos: 0,
            need: 0,
            counters: DecoderCounters::default(),
            work: 0,
        }
    }

    /// Every frame with a good check counts in `frames` and then in exactly
    /// one of `samples`, `skipped_frames` or `bad_frames` (malformed
    /// content); `bad_frames` also counts failed checks and abandoned
    /// frames.
    pub fn counters(&self) -> &DecoderCounters {
        &self.counters
    }

    /// Bytes examined, copied or checked so far: at most a constant times
    /// the input length (the constant is about four times the longest
    /// binary packet, reached only by input built to fail late).
    pub fn work(&self) -> u64 {
        self.work
    }

    /// Drops a partial frame (the device went away); counters stay.
    pub fn reset(&mut self) {
        self.len = 0;
        self.pos = 0;
        self.need = 0;
    }

    /// Feeds bytes cut anywhere; `f` gets every sample, in order.
    pub fn feed(&mut self, bytes: &[u8], mut f: impl FnMut(DeviceSample)) {
        self.counters.bytes += bytes.len() as u64;
        for &b in bytes {
            self.work += 1;
            while self.len >= BUF_LEN {
                // Not reached: every frame ends or fails within BUF_LEN
                // bytes. Kept so no input can index past the buffer.
                self.fail(&mut f);
            }
            if self.len == 0 && !is_sync(b) {
                self.counters.skipped_bytes += 1;
                continue;
            }
            self.buf[self.len] = b;
            self.len += 1;
            self.run(&mut f);
        }
    }

    /// The end of a capture: an ASCII line still open is decoded as if its
    /// LF followed; an unfinished binary packet is a bad frame, and the
    /// bytes after its sync are scanned again.
    pub fn finish(&mut self, mut f: impl FnMut(DeviceSample)) {
        while self.len > 0 {
            if self.pos < self.len {
                self.run(&mut f);
                continue;
            }
            if self.buf[0] == DOLLAR {
                let n = self.len;
                self.ascii_frame(n, &mut f);
                self.drop_front(n, false);
            } else {
                self.fail(&mut f);
            }
        }
    }

    fn fail(&mut self, f: &mut impl FnMut(DeviceSample)) {
        self.counters.bad_frames += 1;
        self.drop_front(1, true);
        self.run(f);
    }

    /// Examines the bytes of `buf` not yet examined.
    fn run(&mut self, f: &mut impl FnMut(DeviceSample)) {
        while self.pos < self.len {
            let i = self.pos;
            self.pos += 1;
            self.work += 1;
            match self.step(i) {
                Step::More => {}
                Step::AsciiEnd => {
                    self.ascii_frame(i, f);
                    self.drop_front(i + 1, false);
                }
                Step::BinaryEnd => {
                    self.binary_frame(i + 1, f);
                    self.drop_front(i + 1, false);
                }
                Step::Fail => {
                    self.counters.bad_frames += 1;
                    self.drop_front(1, true);
                }
            }
        }
    }

    fn step(&mut self, i: usize) -> Step {
        if i == 0 {
            return Step::More;
        }
        let b = self.buf[i];
        if self.buf[0] == DOLLAR {
            return match b {
                b'\n' => Step::AsciiEnd,
                // The sentence is `buf[..MAX_SENTENCE_LEN]` at most, then
                // CR LF: a longer line is given up at its first byte too many.
                b'\r' if i <= MAX_SENTENCE_LEN => Step::More,
                // A sentence is printable ASCII without a second `$`; any
                // other byte (a binary packet's sync, noise) ends it, and
                // is examined again as a possible frame start.
                0x20..=0x7E if b != DOLLAR && i < MAX_SENTENCE_LEN => Step::More,
                _ => Step::Fail,
            };
        }
        if self.need == 0 {
            self.work += i as u64 + 1;
            return match binary_packet_len(&self.buf[..=i]) {
                Ok(None) => Step::More,
                Ok(Some(n)) if n <= BUF_LEN => {
                    self.need = n;
                    Step::More
                }
                _ => Step::Fail,
            };
        }
        if i + 1 < self.need {
            return Step::More;
        }
        self.work += self.need as u64;
        if crc16(&self.buf[1..self.need]) == 0 {
            Step::BinaryEnd
        } else {
            Step::Fail
        }
    }

    /// Drops the first `n` bytes of `buf` (counted as skipped when
    /// `skipped`), then everything up to the next sync byte, and starts
    /// examining the new frame from its first byte.
    fn drop_front(&mut self, n: usize, skipped: bool) {
        let n = n.min(self.len);
        if skipped {
            self.counters.skipped_bytes += n as u64;
        }
        let rest = &self.buf[n..self.len];
        let next = rest.iter().position(|&b| is_sync(b));
        self.work += next.map_or(rest.len(), |j| j + 1) as u64;
        match next {
            Some(j) => {
                let start = n + j;
                self.counters.skipped_bytes += j as u64;
                self.buf.copy_within(start..self.len, 0);
                self.work += (self.len - start) as u64;
                self.len -= start;
            }
            None => {
                self.counters.skipped_bytes += rest.len() as u64;
                self.len = 0;
            }
        }
        self.pos = 0;
        self.need = 0;
    }

    /// Decodes the line `buf[..end]` (its LF excluded).
    fn ascii_frame(&mut self, end: usize, f: &mut impl FnMut(DeviceSample)) {
        let line = &self.buf[..end];
        let line = line.strip_suffix(b"\r").unwrap_or(line);
        self.work += line.len() as u64;
        match parse_sentence(line) {
            Err(SentenceError::Checksum | SentenceError::Unchecked) => {
                self.counters.bad_frames += 1;
            }
            Err(SentenceError::Malformed) => {
                self.counters.frames += 1;
                self.counters.bad_frames += 1;
            }
            Ok(s) => {
                self.counters.frames += 1;
                let o = sentence_outcome(s, &self.c_s_b);
                self.emit(o, f);
            }
        }
    }

    /// Decodes the packet `buf[..end]`, whose CRC is good.
    fn binary_frame(&mut self, end: usize, f: &mut impl FnMut(DeviceSample)) {
        self.work += end as u64;
        self.counters.frames += 1;
        match parse_binary(&self.buf[..end]) {
            Ok(p) => {
                let o = binary_outcome(&p, &self.c_s_b);
                self.emit(o, f);
            }
            // Not reached (length and CRC were checked); counted if it were.
            Err(_) => self.counters.bad_frames += 1,
        }
    }

    fn emit(&mut self, o: Outcome, f: &mut impl FnMut(DeviceSample)) {
        match o {
            Outcome::Sample(s) => {
                self.counters.samples += 1;
                f(s);
            }
            Outcome::Skipped => self.counters.skipped_frames += 1,
            Outcome::Malformed => self.counters.bad_frames += 1,
        }
    }
}

/// Why the encoder wrote nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncodeError {
    /// A NaN or infinite value: the decoder would refuse the frame.
    NotFinite,
    /// The sentence would be longer than [`MAX_SENTENCE_LEN`] (values far
    /// outside any device's range).
    TooLong,
    /// A time before the device's power-up (TimeStartup is unsigned).
    NegativeTime,
}

impl std::fmt::Display for EncodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::NotFinite => "a value is NaN or infinite",
            Self::TooLong => "the sentence would be longer than the protocol allows",
            Self::NegativeTime => "a negative time cannot be a VectorNav TimeStartup",
        })
    }
}

impl std::error::Error for EncodeError {}

/// Which attitude field the binary encoder sends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BinaryAttitude {
    Quaternion,
    YawPitchRoll,
}

/// The magnetic field the simulated device reports, NED, Gauss: a
/// mid-latitude field (north and down); the decoder does not use it.
const MAG_NED: [f64; 3] = [0.20, 0.0, 0.45];

/// A sentence being written into a fixed buffer.
struct SentenceWriter<'a> {
    buf: &'a mut [u8; ENCODED_SENTENCE_CAP],
    len: usize,
}

impl<'a> SentenceWriter<'a> {
    fn new(buf: &'a mut [u8; ENCODED_SENTENCE_CAP], header: &[u8]) -> Result<Self, EncodeError> {
        let mut w = Self { buf, len: 0 };
        w.bytes(b"$")?;
        w.bytes(header)?;
        Ok(w)
    }

    fn bytes(&mut self, b: &[u8]) -> Result<(), EncodeError> {
        let end = self.len + b.len();
        self.buf
            .get_mut(self.len..end)
            .ok_or(EncodeError::TooLong)?
            .copy_from_slice(b);
        self.len = end;
        Ok(())
    }

    fn fmt(&mut self, args: std::fmt::Arguments<'_>) -> Result<(), EncodeError> {
        let mut rest = &mut self.buf[self.len..];
        let room = rest.len();
        rest.write_fmt(args).map_err(|_| EncodeError::TooLong)?;
        self.len += room - rest.len();
        Ok(())
    }

    /// `,+0dd.ddd`: sign always, zero padded to `width`, as the device
    /// prints.
    fn fields(&mut self, values: &[f64], width: usize, decimals: usize) -> Result<(), EncodeError> {
        for &x in values {
            if !x.is_finite() {
                return Err(EncodeError::NotFinite);
            }
            // -0.0 + 0.0 is +0.0: a level device prints +000.000.
            let x = x + 0.0;
            self.fmt(format_args!(",{x:+0width$.decimals$}"))?;
        }
        Ok(())
    }

    fn finish(mut self, check: AsciiCheck) -> Result<usize, EncodeError> {
        let data = &self.buf[1..self.len];
        match check {
            AsciiCheck::Xor8 => {
                let c = checksum8(data);
                self.fmt(format_args!("*{c:02X}"))?;
            }
            AsciiCheck::Crc16 => {
                let c = crc16(data);
                self.fmt(format_args!("*{c:04X}"))?;
            }
        }
        if self.len > MAX_SENTENCE_LEN {
            return Err(EncodeError::TooLong);
        }
        self.bytes(b"\r\n")?;
        Ok(self.len)
    }
}

/// What a VectorNav mounted with `c_s_b` sends for body samples (the
/// simulated device's side): the inverse of [`VectorNavDecoder`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VectorNavEncoder {
    c_s_b: Matrix3<f64>,
}

impl VectorNavEncoder {
    pub fn new(c_s_b: Matrix3<f64>) -> Self {
        Self { c_s_b }
    }

    /// `(C_s^ned, f^s, mag^s)` of a body sample.
    fn device(&self, body: &AhrsSample) -> (Matrix3<f64>, Vector3<f64>, Vector3<f64>) {
        let (c_s_enu, f_s) = to_device(body, &self.c_s_b);
        // C_NED_TO_ENU is its own inverse.
        let c_s_ned = C_NED_TO_ENU * c_s_enu;
        let mag_s = c_s_ned.transpose() * Vector3::from(MAG_NED);
        (c_s_ned, f_s, mag_s)
    }

    fn ypr_deg(c_s_ned: &Matrix3<f64>) -> [f64; 3] {
        let [roll, pitch, yaw] = zyx_from_c_s_g(c_s_ned);
        [yaw, pitch, roll].map(f64::to_degrees)
    }

    fn xyzw(c_s_ned: &Matrix3<f64>) -> [f64; 4] {
        let q = quaternion_from_matrix(c_s_ned);
        // One of the two signs, the scalar non-negative as the device does.
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        [q.i, q.j, q.k, q.w].map(|v| s * v)
    }

    /// A `$VNYMR` sentence with CR LF (gyro zero: a body sample carries no
    /// rate); returns its length.
    pub fn ymr(
        &self,
        body: &AhrsSample,
        check: AsciiCheck,
        out: &mut [u8; ENCODED_SENTENCE_CAP],
    ) -> Result<usize, EncodeError> {
        let (c_s_ned, f_s, mag_s) = self.device(body);
        let mut w = SentenceWriter::new(out, b"VNYMR")?;
        w.fields(&Self::ypr_deg(&c_s_ned), 8, 3)?;
        w.fields(mag_s.as_slice(), 8, 4)?;
        w.fields(f_s.as_slice(), 7, 3)?;
        w.fields(&[0.0; 3], 10, 6)?;
        w.finish(check)
    }

    /// A `$VNQMR` sentence with CR LF; returns its length.
    pub fn qmr(
        &self,
        body: &AhrsSample,
        check: AsciiCheck,
        out: &mut [u8; ENCODED_SENTENCE_CAP],
    ) -> Result<usize, EncodeError> {
        let (c_s_ned, f_s, mag_s) = self.device(body);
        let mut w = SentenceWriter::new(out, b"VNQMR")?;
        w.fields(&Self::xyzw(&c_s_ned), 9, 6)?;
        w.fields(mag_s.as_slice(), 7, 4)?;
        w.fields(f_s.as_slice(), 7, 3)?;
        w.fields(&[0.0; 3], 10, 6)?;
        w.finish(check)
    }

    /// A binary Common-group packet: TimeStartup (`body.t` in ns), the
    /// chosen attitude field, AngularRate (zero), Accel; returns its length.
    pub fn binary(
        &self,
        body: &AhrsSample,
        attitude: BinaryAttitude,
        out: &mut [u8; ENCODED_BINARY_CAP],
    ) -> Result<usize, EncodeError> {
        let t = u64::try_from(body.t.0).map_err(|_| EncodeError::NegativeTime)?;
        let (c_s_ned, f_s, _) = self.device(body);
        let narrow = |v: &[f64]| -> Result<[f32; 4], EncodeError> {
            let mut o = [0f32; 4];
            for (o, &x) in o.iter_mut().zip(v) {
                *o = x as f32;
                if !o.is_finite() {
                    return Err(EncodeError::NotFinite);
                }
            }
            Ok(o)
        };
        let three = |a: [f32; 4]| [a[0], a[1], a[2]];
        let mut p = BinaryPacket {
            time_startup_ns: Some(t),
            angular_rate: Some([0.0; 3]),
            accel: Some(three(narrow(f_s.as_slice())?)),
            ..BinaryPacket::default()
        };
        match attitude {
            BinaryAttitude::Quaternion => {
                p.quaternion_xyzw = Some(narrow(&Self::xyzw(&c_s_ned))?);
            }
            BinaryAttitude::YawPitchRoll => {
                p.ypr_deg = Some(three(narrow(&Self::ypr_deg(&c_s_ned))?));
            }
        }
        Ok(encode_binary(&p, out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ahrs::G0;
    use proptest::prelude::*;
    use trackfuse_core::conventions::{Euler, heading_deg_0_360, rotation_angle_between};
    use trackfuse_core::mounting::Mounting;

    const V_A1: &str = "$VNYMR,+100.949,-007.330,+000.715,-00.0049,-00.2449,+00.5397,-01.258,-00.100,-09.701,-00.000018,+00.001122,-00.000551*69";
    const V_A6: &str = "$VNQMR,+0.004183,+0.001149,+0.089285,+0.995997,+00.0113,-00.2384,+00.1800,+00.020,-00.092,-09.683,-00.000272,+00.000824,+00.000073,T0000000543*3D";
    const V_A8: &str = "$VNYPR,+006.271,+000.031,-002.000*9F2A";
    const NEG: &str = "$VNQMR,-0.017057,-0.000767,+0.056534,+0.998255,+1.0670,-0.2568,+3.0696,-00.019,+00.320,-09.802,-0.002801,-0.001186,-0.001582*65";
    const V_B1: &str = "fa010900700500030a000000480e2c42084c37c110388bc2d4cb";
    const V_B3: &str = "fa01390100ca9a3b000000000000b4420000c03f000000bfb6304abcae32ca3b2f03353fe4fd343f0ad7233c0ad7a3bccdcccc3db81e853e0ad7a3bdcdcc1cc15596";

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    fn line(s: &str) -> Vec<u8> {
        let mut v = s.as_bytes().to_vec();
        v.extend_from_slice(b"\r\n");
        v
    }

    /// A sentence `$<data>*HH\r\n` with its XOR computed here.
    fn with_xor(data: &str) -> Vec<u8> {
        line(&format!("${data}*{:02X}", checksum8(data.as_bytes())))
    }

    struct Run {
        samples: Vec<DeviceSample>,
        counters: DecoderCounters,
        work: u64,
    }

    /// Decodes `bytes` fed in slices ending at `cuts`, then finishes.
    fn decode_cut(bytes: &[u8], cuts: &[usize], c_s_b: Matrix3<f64>) -> Run {
        let mut d = VectorNavDecoder::new(c_s_b);
        let mut samples = Vec::new();
        let mut bounds: Vec<usize> = cuts.iter().map(|&c| c.min(bytes.len())).collect();
        bounds.extend([0, bytes.len()]);
        bounds.sort_unstable();
        for w in bounds.windows(2) {
            d.feed(&bytes[w[0]..w[1]], |s| samples.push(s));
        }
        d.finish(|s| samples.push(s));
        Run {
            samples,
            counters: *d.counters(),
            work: d.work(),
        }
    }

    fn decode(bytes: &[u8]) -> Run {
        decode_cut(bytes, &[], Mounting::Frd.c_s_b())
    }

    #[test]
    fn checks_have_their_documented_values() {
        assert_eq!(crc16(b"123456789"), 0x31C3);
        let a1 = V_A1.as_bytes();
        assert_eq!(checksum8(&a1[1..a1.len() - 3]), 0x69);
        assert_eq!(
            check_sentence(V_A8.as_bytes()).map(|(c, _)| c),
            Ok(AsciiCheck::Crc16)
        );
        assert_eq!(check_sentence(a1).map(|(c, _)| c), Ok(AsciiCheck::Xor8));
        // Lower-case digits are the same number.
        assert!(check_sentence(b"$VNERR,12*72").is_ok());
        assert!(check_sentence(b"$VNRRG,01,VN-200T-CR*31").is_ok());
        assert!(
            check_sentence(
                V_A8.to_ascii_lowercase()
                    .replace("vnypr", "VNYPR")
                    .as_bytes()
            )
            .is_ok()
        );
        for bad in [
            &b"$VNERR,12*73"[..],
            b"$VNERR,12*7",
            b"$VNERR,12*722",
            b"$VNERR,12",
            b"VNERR,12*72",
            b"$VNERR,12*7G",
            b"$VNYPR,+006.271,+000.031,-002.000*9F2B",
            NEG.as_bytes(),
        ] {
            assert_eq!(
                check_sentence(bad).map(|_| ()),
                Err(SentenceError::Checksum),
                "{bad:?}"
            );
        }
        assert_eq!(
            check_sentence(b"$VNERR,12*XX").map(|_| ()),
            Err(SentenceError::Unchecked)
        );
        assert_eq!(
            check_sentence(b"$VNERR,12*XXXX").map(|_| ()),
            Err(SentenceError::Unchecked)
        );
    }

    #[test]
    fn sentences_parse_to_their_fields() {
        assert_eq!(
            parse_sentence(V_A1.as_bytes()),
            Ok(Sentence::Ymr {
                ypr_deg: [100.949, -7.330, 0.715],
                mag: [-0.0049, -0.2449, 0.5397],
                accel: [-1.258, -0.100, -9.701],
                gyro: [-0.000018, 0.001122, -0.000551],
            })
        );
        // The appended T field is tolerated (and not used).
        assert_eq!(
            parse_sentence(V_A6.as_bytes()),
            Ok(Sentence::Qmr {
                q_xyzw: [0.004183, 0.001149, 0.089285, 0.995997],
                mag: [0.0113, -0.2384, 0.1800],
                accel: [0.020, -0.092, -9.683],
                gyro: [-0.000272, 0.000824, 0.000073],
            })
        );
        assert_eq!(
            parse_sentence(V_A8.as_bytes()),
            Ok(Sentence::Ypr {
                ypr_deg: [6.271, 0.031, -2.0]
            })
        );
        assert_eq!(
            parse_sentence(b"$VNRRG,01,VN-200T-CR*31"),
            Ok(Sentence::Other)
        );
        // Good check, too few or bad numbers.
        let short = with_xor("VNYMR,+1.0,+2.0");
        assert_eq!(
            parse_sentence(&short[..short.len() - 2]),
            Err(SentenceError::Malformed)
        );
        let nan = with_xor("VNYPR,nan,+0.0,+0.0");
        assert_eq!(
            parse_sentence(&nan[..nan.len() - 2]),
            Err(SentenceError::Malformed)
        );
    }

    #[test]
    fn binary_lengths_come_from_the_group_and_field_words() {
        let b1 = hex(V_B1);
        assert_eq!(binary_packet_len(&b1), Ok(Some(26)));
        assert_eq!(binary_packet_len(&hex(V_B3)), Ok(Some(66)));
        // Header incomplete: not yet known; every prefix agrees.
        for n in 0..4 {
            assert_eq!(binary_packet_len(&b1[..n]), Ok(None), "{n}");
        }
        assert_eq!(binary_packet_len(&[0xFA, 0x05, 0x08, 0x00]), Ok(None));
        assert_eq!(
            binary_packet_len(&[0xFA, 0x05, 0x08, 0x00, 0x20, 0x00]),
            Ok(Some(24))
        );
        assert_eq!(binary_packet_len(&[0x00]), Err(BinaryError::NoSync));
        assert_eq!(
            binary_packet_len(&[0xFA, 0x00]),
            Err(BinaryError::UnsupportedGroups)
        );
        assert_eq!(
            binary_packet_len(&[0xFA, 0x81]),
            Err(BinaryError::UnsupportedGroups)
        );
        // Bit 15 (extension), a bit beyond the table, an empty group: all
        // refused as soon as the word is complete.
        for word in [0x8001u16, 1 << 15, 1 << 10, 0] {
            let [lo, hi] = word.to_le_bytes();
            assert_eq!(
                binary_packet_len(&[0xFA, 0x02, lo, hi]),
                Err(BinaryError::UnsupportedFields),
                "{word:#x}"
            );
        }
        // Group 1's last bit (14) is known, bit 15 is not.
        assert_eq!(
            binary_packet_len(&[0xFA, 0x01, 0x00, 0x40]),
            Ok(Some(4 + 2 + 8))
        );
        assert_eq!(
            MAX_BINARY_LEN,
            16 + 2 + 198 + 59 + 152 + 142 + 202 + 262 + 142
        );
    }

    #[test]
    fn binary_vectors_parse_and_re_encode_byte_exactly() {
        let p = parse_binary(&hex(V_B1)).unwrap();
        assert_eq!(p.time_startup_ns, Some(43_000_006_000));
        assert_eq!(p.ypr_deg, Some([43.013947, -11.456062, -69.6095]));
        assert_eq!((p.quaternion_xyzw, p.accel), (None, None));

        let b3 = hex(V_B3);
        let p = parse_binary(&b3).unwrap();
        assert_eq!(p.time_startup_ns, Some(1_000_000_000));
        assert_eq!(p.ypr_deg, Some([90.0, 1.5, -0.5]));
        assert_eq!(p.angular_rate, Some([0.01, -0.02, 0.1]));
        assert_eq!(p.accel, Some([0.26, -0.08, -9.8]));
        let mut out = [0u8; ENCODED_BINARY_CAP];
        let n = encode_binary(&p, &mut out);
        assert_eq!(&out[..n], &b3[..]);
        let n = encode_binary(&parse_binary(&hex(V_B1)).unwrap(), &mut out);
        assert_eq!(&out[..n], &hex(V_B1)[..]);

        // The quaternion is scalar last: it gives the YPR's matrix.
        let q = c_s_ned_from_xyzw(widen(p.quaternion_xyzw.unwrap())).unwrap();
        let e = c_s_ned_from_ypr_deg(widen(p.ypr_deg.unwrap()));
        assert!(rotation_angle_between(&q, &e) < 1e-6);

        // Every one-byte change is refused (CRC or header).
        for i in 0..b3.len() {
            let mut bad = b3.clone();
            bad[i] ^= 0x10;
            assert!(parse_binary(&bad).is_err(), "byte {i}");
        }
        assert_eq!(parse_binary(&b3[..65]), Err(BinaryError::Length));
    }

    #[test]
    fn a_level_vn100_at_rest_reads_its_yaw_and_gravity_up() {
        for yaw in [0.0f64, 45.0, 100.949, -90.0, 179.5] {
            let data = format!(
                "VNYMR,{yaw:+08.3},+000.000,+000.000,+00.2000,+00.0000,+00.4500,+00.000,+00.000,{:+07.3},+00.000000,+00.000000,+00.000000",
                -G0
            );
            let r = decode(&with_xor(&data));
            assert_eq!(r.samples.len(), 1, "{data}");
            let s = r.samples[0];
            assert_eq!(s.time, DeviceTime::None);
            let [h, p, ro] = s.sample.attitude.to_deg();
            assert!(
                (h - heading_deg_0_360(yaw.to_radians())).abs() < 1e-9,
                "{h} vs {yaw}"
            );
            assert!(p.abs() < 1e-9 && ro.abs() < 1e-9, "{p} {ro}");
            assert!((s.sample.f_b - Vector3::new(0.0, 0.0, 9.807)).norm() < 1e-12);
        }
        // The binary form, with its clock.
        let p = BinaryPacket {
            time_startup_ns: Some(5_000_000_123),
            ypr_deg: Some([30.0, 0.0, 0.0]),
            accel: Some([0.0, 0.0, -9.81]),
            ..BinaryPacket::default()
        };
        let mut out = [0u8; ENCODED_BINARY_CAP];
        let n = encode_binary(&p, &mut out);
        let r = decode(&out[..n]);
        assert_eq!(r.samples.len(), 1);
        let s = r.samples[0];
        assert_eq!(s.time, DeviceTime::Clock(Timestamp(5_000_000_123)));
        assert_eq!(s.sample.t, Timestamp(5_000_000_123));
        let [h, p, ro] = s.sample.attitude.to_deg();
        assert!((h - 30.0).abs() < 1e-5 && p.abs() < 1e-9 && ro.abs() < 1e-9);
        assert!((s.sample.f_b.z - 9.81).abs() < 1e-6 && s.sample.f_b.xy().norm() < 1e-9);
    }

    #[test]
    fn frd_angles_are_eq_7_angles() {
        // The notes: mounted frd, psi = yaw, theta = pitch, gamma = roll.
        let r = decode(&line(V_A1));
        let [h, p, ro] = r.samples[0].sample.attitude.to_deg();
        assert!((h - 100.949).abs() < 1e-9 && (p + 7.33).abs() < 1e-9 && (ro - 0.715).abs() < 1e-9);
        // f_b = (f_y, f_x, -f_z) for frd.
        assert!((r.samples[0].sample.f_b - Vector3::new(-0.1, -1.258, 9.701)).norm() < 1e-12);
    }

    #[test]
    fn frames_without_a_sample_are_skipped_and_damaged_ones_are_bad() {
        let mut stream = Vec::new();
        for s in [
            "$VNRRG,27,+006.380,+000.023,-001.953,+1.0640,-0.2531,+3.0614,+00.005,+00.344,-09.758,-0.001222,-0.000450,-0.001218*4F",
            "$VNRRG,8,+006.271,+000.031,-002.000*66",
            "$VNRRG,01,VN-200T-CR*31",
            "$VNWRG,07,2*6F",
            "$VNERR,12*72",
            V_A8,
        ] {
            stream.extend(line(s));
        }
        stream.extend(hex(V_B1)); // YPR without Accel.
        let r = decode(&stream);
        assert_eq!(r.samples.len(), 0);
        assert_eq!(
            (
                r.counters.frames,
                r.counters.skipped_frames,
                r.counters.bad_frames
            ),
            (7, 7, 0)
        );
        assert_eq!(r.counters.skipped_bytes, 0);

        let mut stream = line(NEG);
        stream.extend(line("$VNYMR,+1*XX"));
        stream.extend(with_xor("VNYMR,+1.0,+2.0"));
        stream.extend(with_xor(
            "VNQMR,+0.0,+0.0,+0.0,+0.5,+0.0,+0.0,+0.0,+0.0,+0.0,-9.8,+0.0,+0.0,+0.0",
        ));
        stream.extend(line(V_A6));
        let r = decode(&stream);
        // Only the last one is a sample; the non-unit quaternion and the
        // short sentence have good checks but are malformed.
        assert_eq!(r.samples.len(), 1);
        assert_eq!(
            (
                r.counters.frames,
                r.counters.bad_frames,
                r.counters.skipped_frames
            ),
            (3, 4, 0)
        );
    }

    #[test]
    fn qar_sentences_are_samples() {
        let r = decode(&with_xor(
            "VNQAR,+0.000000,+0.000000,+0.707107,+0.707107,+00.000,+00.000,-09.800,+00.0,+00.0,+00.0",
        ));
        assert_eq!(r.samples.len(), 1);
        // Yaw 90: the frd device's x (forward) points East.
        let h = r.samples[0].sample.attitude.to_deg()[0];
        assert!((h - 90.0).abs() < 1e-4, "{h}");
    }

    #[test]
    fn an_overlong_line_is_one_bad_frame_and_decoding_goes_on() {
        let mut stream = b"$VNYMR,".to_vec();
        stream.extend(std::iter::repeat_n(b'1', 5000));
        stream.extend(line(V_A1));
        stream.extend(b"12345678\r\n");
        stream.extend(line(V_A1));
        let r = decode(&stream);
        assert_eq!(r.samples.len(), 2);
        assert_eq!(r.counters.bad_frames, 1);
        assert_eq!(r.counters.skipped_bytes, 5007 + 10);
    }

    #[test]
    fn the_sentence_limit_is_exact() {
        // `$` + data + `*HH` = MAX_SENTENCE_LEN bytes fits, with CR LF or LF.
        let data = |n: usize| format!("VNERR,{}", "1".repeat(n - 6));
        let fits = with_xor(&data(MAX_SENTENCE_LEN - 4));
        assert_eq!(fits.len(), MAX_SENTENCE_LEN + 2);
        let r = decode(&fits);
        assert_eq!((r.counters.skipped_frames, r.counters.bad_frames), (1, 0));
        let r = decode(
            &fits[..fits.len() - 2]
                .iter()
                .chain(b"\n")
                .copied()
                .collect::<Vec<_>>(),
        );
        assert_eq!((r.counters.skipped_frames, r.counters.bad_frames), (1, 0));
        let r = decode(&with_xor(&data(MAX_SENTENCE_LEN - 3)));
        assert_eq!((r.counters.skipped_frames, r.counters.bad_frames), (0, 1));
    }

    #[test]
    fn a_line_cut_by_a_binary_packet_or_a_new_sentence_costs_only_itself() {
        let a1 = line(V_A1);
        let b3 = hex(V_B3);
        let mut stream = a1[..40].to_vec();
        stream.extend(&b3);
        stream.extend(&a1[..20]);
        stream.extend(&a1);
        stream.extend(&b3[..30]);
        stream.extend(&b3);
        let r = decode(&stream);
        assert_eq!(r.samples.len(), 3);
        assert_eq!(r.counters.bad_frames, 3, "{:?}", r.counters);
        // The binary one comes with its clock, the ASCII ones without.
        assert_eq!(
            r.samples[0].time,
            DeviceTime::Clock(Timestamp(1_000_000_000))
        );
        assert_eq!(r.samples[1].time, DeviceTime::None);
    }

    #[test]
    fn finish_decodes_an_unterminated_line_and_rescans_a_truncated_packet() {
        let r = decode(V_A1.as_bytes());
        assert_eq!(r.samples.len(), 1);
        // A false sync whose claimed length runs past the end of the
        // capture hides a whole packet until the end.
        let mut stream = vec![0xFA, 0x01, 0xFF, 0x7F];
        stream.extend(hex(V_B3));
        let mut d = VectorNavDecoder::new(Matrix3::identity());
        let mut n = 0;
        d.feed(&stream, |_| n += 1);
        assert_eq!(n, 0);
        d.finish(|_| n += 1);
        assert_eq!(n, 1);
        assert_eq!(d.counters().bad_frames, 1);
        assert_eq!(d.counters().skipped_bytes, 4);
    }

    #[test]
    fn reset_drops_a_partial_frame() {
        let a1 = line(V_A1);
        let mut d = VectorNavDecoder::new(Matrix3::identity());
        let mut n = 0;
        d.feed(&a1[..50], |_| n += 1);
        d.reset();
        d.feed(&a1[50..], |_| n += 1);
        d.feed(&a1, |_| n += 1);
        assert_eq!(n, 1);
    }

    /// One frame of each kind the tests mix, for sample `k`.
    fn frame(enc: &VectorNavEncoder, k: u32) -> Vec<u8> {
        let kf = f64::from(k);
        let body = AhrsSample {
            t: Timestamp(i64::from(k) * 2_500_000 + 17),
            attitude: Euler::from_deg(
                (kf * 37.0) % 360.0,
                (kf * 7.0) % 80.0 - 40.0,
                (kf * 13.0) % 300.0 - 150.0,
            ),
            f_b: Vector3::new(0.1 * kf % 3.0, -0.2, 9.8),
        };
        let mut a = [0u8; ENCODED_SENTENCE_CAP];
        let mut b = [0u8; ENCODED_BINARY_CAP];
        let (n, binary) = match k % 6 {
            0 => (enc.ymr(&body, AsciiCheck::Xor8, &mut a).unwrap(), false),
            1 => (enc.ymr(&body, AsciiCheck::Crc16, &mut a).unwrap(), false),
            2 => (enc.qmr(&body, AsciiCheck::Xor8, &mut a).unwrap(), false),
            3 => (
                enc.binary(&body, BinaryAttitude::Quaternion, &mut b)
                    .unwrap(),
                true,
            ),
            4 => (
                enc.binary(&body, BinaryAttitude::YawPitchRoll, &mut b)
                    .unwrap(),
                true,
            ),
            _ => (enc.qmr(&body, AsciiCheck::Crc16, &mut a).unwrap(), false),
        };
        if binary {
            b[..n].to_vec()
        } else {
            a[..n].to_vec()
        }
    }

    fn mixed_stream(frames: u32) -> Vec<u8> {
        let enc = VectorNavEncoder::new(Mounting::Frd.c_s_b());
        (0..frames).flat_map(|k| frame(&enc, k)).collect()
    }

    /// Whether `got` is `want` with some elements left out.
    fn is_subsequence(got: &[DeviceSample], want: &[DeviceSample]) -> bool {
        let mut it = want.iter();
        got.iter().all(|g| it.any(|w| w == g))
    }

    /// The bound on `work()` (see its documentation): each byte is
    /// examined by at most BUF_LEN + 1 frame candidates, and each of the at
    /// most one candidate per input byte costs a header read, a CRC, a
    /// copy and a scan of at most BUF_LEN bytes each.
    const WORK_PER_BYTE: u64 = 4 * BUF_LEN as u64 + 400;

    #[test]
    fn work_per_byte_measured() {
        // Random bytes, a clean mixed stream, and input built to fail
        // late: false headers claiming the longest packet, back to back.
        let mut rng = trackfuse_core::rng::Rng::new(3);
        let random: Vec<u8> = (0..200_000).map(|_| rng.next_u64() as u8).collect();
        let clean = mixed_stream(2000);
        let mut hostile = Vec::new();
        while hostile.len() < 200_000 {
            hostile.extend([0xFA, 0x7F]);
            for g in FIELD_SIZES {
                hostile.extend(((1u16 << g.len()) - 1).to_le_bytes());
            }
        }
        for (name, bytes, bound) in [
            ("random", &random, 8.0),
            ("clean", &clean, 4.0),
            ("hostile", &hostile, WORK_PER_BYTE as f64),
        ] {
            let r = decode(bytes);
            let per_byte = r.work as f64 / bytes.len() as f64;
            println!("{name}: {per_byte:.2} work per byte");
            assert!(per_byte <= bound, "{name}: {per_byte}");
        }
    }

    fn attitude() -> impl Strategy<Value = Euler> {
        (0.0..360.0f64, -89.0..89.0f64, -179.0..179.0f64)
            .prop_map(|(h, p, r)| Euler::from_deg(h, p, r))
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

        #[test]
        fn arbitrary_bytes_never_panic_and_cost_linear_work(
            bytes in prop::collection::vec(
                prop_oneof![
                    6 => any::<u8>(),
                    1 => Just(SYNC),
                    1 => Just(DOLLAR),
                    1 => Just(b'\n'),
                    1 => Just(0x01u8),
                ],
                0..3000,
            ),
            cuts in prop::collection::vec(0usize..3000, 0..8),
        ) {
            let r = decode_cut(&bytes, &cuts, Matrix3::identity());
            prop_assert_eq!(r.counters.bytes, bytes.len() as u64);
            prop_assert!(r.work <= WORK_PER_BYTE * bytes.len() as u64);
            prop_assert!(r.counters.skipped_bytes <= bytes.len() as u64);
            prop_assert!(r.counters.samples + r.counters.skipped_frames <= r.counters.frames);
            let whole = decode_cut(&bytes, &[], Matrix3::identity());
            prop_assert_eq!(&whole.samples, &r.samples);
            prop_assert_eq!(whole.counters, r.counters);
        }

        #[test]
        fn the_cuts_change_nothing(cuts in prop::collection::vec(0usize..4000, 0..30)) {
            let stream = mixed_stream(40);
            let whole = decode(&stream);
            let cut = decode_cut(&stream, &cuts, Mounting::Frd.c_s_b());
            prop_assert_eq!(whole.samples.len(), 40);
            prop_assert_eq!(&whole.samples, &cut.samples);
            prop_assert_eq!(whole.counters, cut.counters);
            prop_assert_eq!(whole.work, cut.work);
        }

        #[test]
        fn frames_spliced_into_garbage_are_recovered(
            garbage in prop::collection::vec(
                prop_oneof![4 => any::<u8>(), 1 => Just(SYNC), 1 => Just(DOLLAR), 1 => Just(0x01u8)],
                0..80,
            ),
            at in 0usize..4000,
            cuts in prop::collection::vec(0usize..4000, 0..6),
        ) {
            let clean = mixed_stream(40);
            let reference = decode(&clean).samples;
            let at = at % clean.len();
            let mut stream = clean[..at].to_vec();
            stream.extend(&garbage);
            stream.extend(&clean[at..]);
            let r = decode_cut(&stream, &cuts, Mounting::Frd.c_s_b());
            // At most the frame the garbage was put into is lost, and
            // nothing that was not sent comes out.
            prop_assert!(r.samples.len() >= reference.len() - 1, "{} samples", r.samples.len());
            prop_assert!(is_subsequence(&r.samples, &reference));
        }

        #[test]
        fn encoded_samples_decode_to_themselves(
            att in attitude(),
            f in prop::array::uniform3(-30.0..30.0f64),
            t in 0i64..1_000_000_000_000_000,
            m in prop::sample::select(vec![Mounting::Rfu, Mounting::Flu, Mounting::Frd]),
            kind in 0usize..5,
        ) {
            let c_s_b = m.c_s_b();
            let enc = VectorNavEncoder::new(c_s_b);
            let body = AhrsSample { t: Timestamp(t), attitude: att, f_b: Vector3::from(f) };
            let mut a = [0u8; ENCODED_SENTENCE_CAP];
            let mut b = [0u8; ENCODED_BINARY_CAP];
            // Resolution: ASCII angles 0.0005 deg each (three of them),
            // quaternion components 5e-7, accel 0.0005 m/s^2; binary f32.
            let (n, angle_deg, force, binary) = match kind {
                0 => (enc.ymr(&body, AsciiCheck::Xor8, &mut a).unwrap(), 0.0015, 0.0005, false),
                1 => (enc.ymr(&body, AsciiCheck::Crc16, &mut a).unwrap(), 0.0015, 0.0005, false),
                2 => (enc.qmr(&body, AsciiCheck::Xor8, &mut a).unwrap(), 2e-4, 0.0005, false),
                3 => (enc.binary(&body, BinaryAttitude::Quaternion, &mut b).unwrap(), 1e-4, 1e-5, true),
                _ => (enc.binary(&body, BinaryAttitude::YawPitchRoll, &mut b).unwrap(), 1e-4, 1e-5, true),
            };
            let bytes = if binary { &b[..n] } else { &a[..n] };
            let r = decode_cut(bytes, &[], c_s_b);
            prop_assert_eq!(r.samples.len(), 1, "{:?}", r.counters);
            let s = r.samples[0];
            let err = rotation_angle_between(&s.sample.attitude.c_b_g(), &att.c_b_g()).to_degrees();
            prop_assert!(err <= angle_deg * 1.001, "{} deg", err);
            prop_assert!((s.sample.f_b - body.f_b).amax() <= force * 1.001 + 1e-12, "{:?}", s.sample.f_b - body.f_b);
            if binary {
                prop_assert_eq!(s.time, DeviceTime::Clock(Timestamp(t)));
                prop_assert_eq!(s.sample.t, Timestamp(t));
            } else {
                prop_assert_eq!(s.time, DeviceTime::None);
            }
        }
    }

    #[test]
    fn encoders_refuse_what_the_decoder_would() {
        let enc = VectorNavEncoder::new(Matrix3::identity());
        let mut a = [0u8; ENCODED_SENTENCE_CAP];
        let mut b = [0u8; ENCODED_BINARY_CAP];
        let body = AhrsSample {
            t: Timestamp(-1),
            attitude: Euler::default(),
            f_b: Vector3::new(0.0, 0.0, 9.8),
        };
        assert_eq!(
            enc.binary(&body, BinaryAttitude::Quaternion, &mut b),
            Err(EncodeError::NegativeTime)
        );
        let huge = AhrsSample {
            f_b: Vector3::new(1e300, 0.0, 0.0),
            ..body
        };
        assert_eq!(
            enc.ymr(&huge, AsciiCheck::Xor8, &mut a),
            Err(EncodeError::TooLong)
        );
        let nan = AhrsSample {
            f_b: Vector3::new(f64::NAN, 0.0, 0.0),
            ..body
        };
        assert_eq!(
            enc.qmr(&nan, AsciiCheck::Xor8, &mut a),
            Err(EncodeError::NotFinite)
        );
        assert_eq!(
            enc.binary(
                &AhrsSample {
                    t: Timestamp(0),
                    ..nan
                },
                BinaryAttitude::YawPitchRoll,
                &mut b
            ),
            Err(EncodeError::NotFinite)
        );
        // The device's number format.
        let level = AhrsSample {
            t: Timestamp(0),
            ..body
        };
        let n = VectorNavEncoder::new(Mounting::Frd.c_s_b())
            .ymr(&level, AsciiCheck::Xor8, &mut a)
            .unwrap();
        let text = std::str::from_utf8(&a[..n]).unwrap();
        assert!(text.starts_with("$VNYMR,+000.000,+000.000,+000.000,+00.2000,+00.0000,+00.4500,+00.000,+00.000,-09.800,+00.000000,"), "{text}");
        assert!(text.ends_with("\r\n"));
    }
}
