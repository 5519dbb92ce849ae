//! SICK LiDAR-LOC 2 compatible pose output (`docs/udp-output.md`, "SICK LiDAR-LOC 2 compatible output"): the
//! UDP "MOPS" message of type 5 version 2 (LocalizationControllerResult),
//! as SICK's open-source driver `sick_lidar_localization` encodes and
//! decodes it (sources in the same section).
//!
//! A message is a 16-byte header and a payload. The header's own byte
//! order follows its payload-type field (`0x06C2` little-endian payload,
//! `0x0642` big-endian); we send little-endian, as SICK's devices do, and
//! decode both (the driver's unit-test vectors come in both). There is no
//! checksum: UDP's own covers the datagram.
//!
//! The pose: x and y of the reflector in n, mm; the heading of the body y
//! axis projected on n's x-y plane, counter-clockwise from n's x axis,
//! millidegrees in (-180000, 180000]; the localisation status from the
//! mode ([`loc_status`]). SICK's `map_match_status` has no counterpart in a
//! tracker; we send 90 ("good") in tracker mode, 60 ("medium") while dead
//! reckoning and 0 ("none") when invalid, so a controller that gates on it
//! sees the same three levels as the mode.

use crate::telegram::PoseTelegram;
use trackfuse_core::fused::Mode;

/// Header length.
pub const HEADER_LEN: usize = 16;
/// Length of a type 5 version 2 payload.
pub const RESULT_PAYLOAD_LEN: usize = 40;
/// A whole result message.
pub const RESULT_LEN: usize = HEADER_LEN + RESULT_PAYLOAD_LEN;

/// `MOPS`.
pub const MAGIC: [u8; 4] = *b"MOPS";
/// The header version SICK's devices send.
pub const HEADER_VERSION: u16 = 2;
/// Payload type meaning "little-endian payload".
pub const PAYLOAD_LITTLE_ENDIAN: u16 = 0x06C2;
/// Payload type meaning "big-endian payload".
pub const PAYLOAD_BIG_ENDIAN: u16 = 0x0642;
/// Message type of the localisation result.
pub const TYPE_RESULT: u16 = 5;
/// Its version.
pub const RESULT_VERSION: u16 = 2;
/// Message type of odometry (an input to a SICK device; decoded here only
/// for the driver's test vectors).
pub const TYPE_ODOMETRY: u16 = 1;

/// `loc_status` values.
pub const LOC_OK: u8 = 10;
pub const LOC_WARNING: u8 = 20;
pub const LOC_NOT_LOCALISED: u8 = 30;
pub const LOC_SYSTEM_ERROR: u8 = 40;

/// `map_match_status` values.
pub const MATCH_GOOD: u8 = 90;
pub const MATCH_MEDIUM: u8 = 60;
pub const MATCH_NONE: u8 = 0;

/// The 16-byte header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    pub version: u16,
    pub payload_len: u16,
    /// [`PAYLOAD_LITTLE_ENDIAN`] or [`PAYLOAD_BIG_ENDIAN`].
    pub payload_type: u16,
    pub message_type: u16,
    pub message_version: u16,
    pub source_id: u16,
}

impl Header {
    pub fn little_endian(&self) -> bool {
        self.payload_type == PAYLOAD_LITTLE_ENDIAN
    }
}

/// A LocalizationControllerResult (type 5 version 2).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LocalizationResult {
    pub telegram_count: u64,
    /// Microseconds; ours are UNIX time.
    pub timestamp_us: u64,
    pub x_mm: i64,
    pub y_mm: i64,
    pub heading_mdeg: i32,
    pub loc_status: u8,
    pub map_match_status: u8,
}

/// An odometry message (type 1, version 4 velocity or 5 position).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Odometry {
    Velocity {
        telegram_count: u64,
        timestamp_us: u64,
        vx_mm_s: i16,
        vy_mm_s: i16,
        omega_mdeg_s: i32,
    },
    Position {
        telegram_count: u64,
        timestamp_us: u64,
        x_mm: i64,
        y_mm: i64,
        heading_mdeg: i64,
    },
}

/// Why a datagram is not a message we decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SickError {
    #[error("{0} bytes: shorter than the 16-byte header")]
    Short(usize),
    #[error("magic is not MOPS")]
    Magic,
    #[error("payload type {0:#06x} is neither 0x06c2 nor 0x0642")]
    PayloadType(u16),
    #[error("payload length {stated} in the header, {actual} bytes after it")]
    Length { stated: usize, actual: usize },
    #[error("message type {0} version {1} is not decoded")]
    Unsupported(u16, u16),
}

/// The localisation status for a mode; `ahrs_stale` in mode 0 means the
/// estimate is invalid because a sensor is silent, SICK's "system error".
pub fn loc_status(mode: Mode, ahrs_stale: bool) -> u8 {
    match mode {
        Mode::Tracker => LOC_OK,
        Mode::DeadReckoning => LOC_WARNING,
        Mode::Invalid if ahrs_stale => LOC_SYSTEM_ERROR,
        Mode::Invalid => LOC_NOT_LOCALISED,
    }
}

fn map_match_status(mode: Mode) -> u8 {
    match mode {
        Mode::Tracker => MATCH_GOOD,
        Mode::DeadReckoning => MATCH_MEDIUM,
        Mode::Invalid => MATCH_NONE,
    }
}

/// Millimetres, rounded; an out-of-range value (never a valid pose) is
/// clamped rather than wrapped.
fn mm(m: f64) -> i64 {
    let v = (m * 1000.0).round();
    if v.is_nan() {
        0
    } else {
        v.clamp(i64::MIN as f64, i64::MAX as f64) as i64
    }
}

/// The heading of the body y axis in n's x-y plane, counter-clockwise from
/// n's x axis, millidegrees in (-180000, 180000]; 0 when the y axis is
/// vertical (no horizontal direction).
pub fn heading_mdeg(attitude: [f32; 4]) -> i32 {
    let [w, x, y, z] = attitude.map(f64::from);
    // Second column of the rotation matrix of (w, x, y, z): R * (0, 1, 0).
    let yx = 2.0 * (x * y - w * z);
    let yy = w * w - x * x + y * y - z * z;
    if !(yx.is_finite() && yy.is_finite()) || yx.hypot(yy) < 1e-9 {
        return 0;
    }
    let mut mdeg = (yy.atan2(yx).to_degrees() * 1000.0).round() as i32;
    if mdeg <= -180_000 {
        mdeg += 360_000;
    }
    mdeg
}

impl LocalizationResult {
    /// The result message for a pose telegram (one already built for the
    /// UDP stream, so its checks apply: mode 0 carries zeros).
    pub fn from_telegram(t: &PoseTelegram, telegram_count: u64) -> Self {
        let valid = t.mode != Mode::Invalid;
        Self {
            telegram_count,
            timestamp_us: t.time_unix_ns / 1_000,
            x_mm: if valid { mm(t.position_m[0]) } else { 0 },
            y_mm: if valid { mm(t.position_m[1]) } else { 0 },
            heading_mdeg: if valid { heading_mdeg(t.attitude) } else { 0 },
            loc_status: loc_status(t.mode, t.flags.ahrs_stale),
            map_match_status: map_match_status(t.mode),
        }
    }

    /// The whole datagram, little-endian, from `source_id`.
    pub fn encode(&self, source_id: u16, out: &mut [u8; RESULT_LEN]) {
        let header = Header {
            version: HEADER_VERSION,
            payload_len: RESULT_PAYLOAD_LEN as u16,
            payload_type: PAYLOAD_LITTLE_ENDIAN,
            message_type: TYPE_RESULT,
            message_version: RESULT_VERSION,
            source_id,
        };
        let (h, p) = out.split_at_mut(HEADER_LEN);
        encode_header(&header, h.try_into().expect("16 bytes"));
        p[0..8].copy_from_slice(&self.telegram_count.to_le_bytes());
        p[8..16].copy_from_slice(&self.timestamp_us.to_le_bytes());
        p[16..24].copy_from_slice(&self.x_mm.to_le_bytes());
        p[24..32].copy_from_slice(&self.y_mm.to_le_bytes());
        p[32..36].copy_from_slice(&self.heading_mdeg.to_le_bytes());
        p[36] = self.loc_status;
        p[37] = self.map_match_status;
        p[38] = 0;
        p[39] = 0;
    }
}

/// Writes a header in the byte order its payload type names.
pub fn encode_header(h: &Header, out: &mut [u8; HEADER_LEN]) {
    out[..4].copy_from_slice(&MAGIC);
    let le = h.little_endian();
    let fields = [
        h.version,
        h.payload_len,
        h.payload_type,
        h.message_type,
        h.message_version,
        h.source_id,
    ];
    for (i, v) in fields.into_iter().enumerate() {
        let b = if le { v.to_le_bytes() } else { v.to_be_bytes() };
        out[4 + 2 * i..6 + 2 * i].copy_from_slice(&b);
    }
}

/// Reads a header and returns it with the payload, checked for length.
pub fn decode_header(bytes: &[u8]) -> Result<(Header, &[u8]), SickError> {
    let Some((head, payload)) = bytes.split_first_chunk::<HEADER_LEN>() else {
        return Err(SickError::Short(bytes.len()));
    };
    // SICK's decoder accepts the magic reversed too.
    if head[..4] != MAGIC && head[..4] != *b"SPOM" {
        return Err(SickError::Magic);
    }
    let le = match [head[8], head[9]] {
        [0x06, 0xC2] | [0x06, 0x42] => false,
        [0xC2, 0x06] | [0x42, 0x06] => true,
        [a, b] => return Err(SickError::PayloadType(u16::from_be_bytes([a, b]))),
    };
    let field = |i: usize| {
        let b = [head[4 + 2 * i], head[5 + 2 * i]];
        if le {
            u16::from_le_bytes(b)
        } else {
            u16::from_be_bytes(b)
        }
    };
    let h = Header {
        version: field(0),
        payload_len: field(1),
        payload_type: field(2),
        message_type: field(3),
        message_version: field(4),
        source_id: field(5),
    };
    if h.payload_type != PAYLOAD_LITTLE_ENDIAN && h.payload_type != PAYLOAD_BIG_ENDIAN {
        return Err(SickError::PayloadType(h.payload_type));
    }
    if usize::from(h.payload_len) != payload.len() {
        return Err(SickError::Length {
            stated: usize::from(h.payload_len),
            actual: payload.len(),
        });
    }
    Ok((h, payload))
}

/// Reads fixed-size fields of one byte order from a payload.
struct Fields<'a> {
    bytes: &'a [u8],
    le: bool,
}

impl Fields<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let (head, rest) = self.bytes.split_first_chunk::<N>().expect("length checked");
        self.bytes = rest;
        let mut b = *head;
        if !self.le {
            b.reverse();
        }
        b
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn i64(&mut self) -> i64 {
        i64::from_le_bytes(self.take())
    }
    fn i32(&mut self) -> i32 {
        i32::from_le_bytes(self.take())
    }
    fn i16(&mut self) -> i16 {
        i16::from_le_bytes(self.take())
    }
    fn u8(&mut self) -> u8 {
        self.take::<1>()[0]
    }
}

fn payload_of<'a>(
    bytes: &'a [u8],
    message_type: u16,
    versions: &[(u16, usize)],
) -> Result<(Header, Fields<'a>), SickError> {
    let (h, payload) = decode_header(bytes)?;
    let Some(&(_, len)) = versions
        .iter()
        .find(|(v, _)| h.message_type == message_type && *v == h.message_version)
    else {
        return Err(SickError::Unsupported(h.message_type, h.message_version));
    };
    if payload.len() != len {
        return Err(SickError::Length {
            stated: len,
            actual: payload.len(),
        });
    }
    let le = h.little_endian();
    Ok((h, Fields { bytes: payload, le }))
}

/// Decodes a result message (either byte order).
pub fn decode_result(bytes: &[u8]) -> Result<(Header, LocalizationResult), SickError> {
    let (h, mut f) = payload_of(bytes, TYPE_RESULT, &[(RESULT_VERSION, RESULT_PAYLOAD_LEN)])?;
    let r = LocalizationResult {
        telegram_count: f.u64(),
        timestamp_us: f.u64(),
        x_mm: f.i64(),
        y_mm: f.i64(),
        heading_mdeg: f.i32(),
        loc_status: f.u8(),
        map_match_status: f.u8(),
    };
    Ok((h, r))
}

/// Decodes an odometry message (either byte order).
pub fn decode_odometry(bytes: &[u8]) -> Result<(Header, Odometry), SickError> {
    let (h, mut f) = payload_of(bytes, TYPE_ODOMETRY, &[(4, 24), (5, 40)])?;
    let telegram_count = f.u64();
    let timestamp_us = f.u64();
    let o = if h.message_version == 4 {
        Odometry::Velocity {
            telegram_count,
            timestamp_us,
            vx_mm_s: f.i16(),
            vy_mm_s: f.i16(),
            omega_mdeg_s: f.i32(),
        }
    } else {
        Odometry::Position {
            telegram_count,
            timestamp_us,
            x_mm: f.i64(),
            y_mm: f.i64(),
            heading_mdeg: f.i64(),
        }
    };
    Ok((h, o))
}

/// The LiDAR-LOC 1 result port telegram (TCP, 106 bytes, `SICK` magic,
/// CRC-16/CCITT-FALSE): SICK's older localisation output. trackfuse does
/// not send it; it is decoded so that the notes' vector is checked and so
/// a LiDAR-LOC 1 capture can be read beside ours.
pub const LIDARLOC1_LEN: usize = 106;

/// The fields of a LiDAR-LOC 1 result telegram.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LidarLoc1Result {
    pub payload_type: u16,
    pub payload_version: u16,
    pub order_number: u32,
    pub serial_number: u32,
    pub firmware: [u8; 20],
    pub telegram_counter: u32,
    pub system_time: u64,
    pub error_code: u16,
    pub scan_counter: u32,
    pub timestamp_ms: u32,
    pub x_mm: i32,
    pub y_mm: i32,
    pub yaw_mdeg: i32,
    pub quality: u8,
    pub outliers_ratio: u8,
    pub cov_x_mm2: i32,
    pub cov_y_mm2: i32,
    pub cov_yaw_mdeg2: i32,
    pub crc: u16,
}

/// CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no xor-out.
pub fn crc16_ccitt_false(bytes: &[u8]) -> u16 {
    let mut crc = 0xFFFFu16;
    for &b in bytes {
        crc ^= u16::from(b) << 8;
        for _ in 0..8 {
            crc = if crc & 0x8000 != 0 {
                (crc << 1) ^ 0x1021
            } else {
                crc << 1
            };
        }
    }
    crc
}

/// Why a LiDAR-LOC 1 telegram is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum LidarLoc1Error {
    #[error("{0} bytes; a result telegram has 106")]
    Length(usize),
    #[error("magic is not SICK")]
    Magic,
    #[error("payload type {0:#06x} is neither 0x0642 nor 0x06c2")]
    PayloadType(u16),
    #[error("CRC {stated:#06x} stated, {computed:#06x} computed")]
    Crc { stated: u16, computed: u16 },
}

/// Decodes a LiDAR-LOC 1 result telegram (header big-endian, payload in
/// the order its payload type names, CRC big-endian over bytes 0..104).
pub fn decode_lidarloc1_result(b: &[u8]) -> Result<LidarLoc1Result, LidarLoc1Error> {
    let b: &[u8; LIDARLOC1_LEN] = b.try_into().map_err(|_| LidarLoc1Error::Length(b.len()))?;
    if &b[..4] != b"SICK" {
        return Err(LidarLoc1Error::Magic);
    }
    let stated = u16::from_be_bytes([b[104], b[105]]);
    let computed = crc16_ccitt_false(&b[..104]);
    if stated != computed {
        return Err(LidarLoc1Error::Crc { stated, computed });
    }
    let be = |i: usize, n: usize| b[i..i + n].iter().fold(0u64, |a, &x| a << 8 | u64::from(x));
    let payload_type = be(8, 2) as u16;
    let le = match payload_type {
        PAYLOAD_BIG_ENDIAN => false,
        PAYLOAD_LITTLE_ENDIAN => true,
        other => return Err(LidarLoc1Error::PayloadType(other)),
    };
    let p = |i: usize, n: usize| {
        let s = &b[52 + i..52 + i + n];
        if le {
            s.iter().rev().fold(0u64, |a, &x| a << 8 | u64::from(x))
        } else {
            s.iter().fold(0u64, |a, &x| a << 8 | u64::from(x))
        }
    };
    let mut firmware = [0u8; 20];
    firmware.copy_from_slice(&b[20..40]);
    Ok(LidarLoc1Result {
        payload_type,
        payload_version: be(10, 2) as u16,
        order_number: be(12, 4) as u32,
        serial_number: be(16, 4) as u32,
        firmware,
        telegram_counter: be(40, 4) as u32,
        system_time: be(44, 8),
        error_code: p(0, 2) as u16,
        scan_counter: p(2, 4) as u32,
        timestamp_ms: p(6, 4) as u32,
        x_mm: p(10, 4) as u32 as i32,
        y_mm: p(14, 4) as u32 as i32,
        yaw_mdeg: p(18, 4) as u32 as i32,
        quality: p(30, 1) as u8,
        outliers_ratio: p(31, 1) as u8,
        cov_x_mm2: p(32, 4) as u32 as i32,
        cov_y_mm2: p(36, 4) as u32 as i32,
        cov_yaw_mdeg2: p(40, 4) as u32 as i32,
        crc: stated,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::telegram::Flags;
    use nalgebra::{UnitQuaternion, Vector3};
    use proptest::prelude::*;

    fn telegram(mode: Mode, heading_ccw_deg: f64) -> PoseTelegram {
        // Body y axis at `heading_ccw_deg` from n's x: rotate b about z by
        // heading - 90 deg (b's y starts along n's y at 90 deg).
        let q = UnitQuaternion::from_axis_angle(
            &Vector3::z_axis(),
            (heading_ccw_deg - 90.0).to_radians(),
        );
        PoseTelegram {
            sequence: 0,
            time_unix_ns: 1_700_000_000_123_456_789,
            mode,
            flags: Flags::default(),
            since_fix_us: 0,
            position_m: [12.3456, -7.0004, 1.5],
            velocity_mps: [0.0; 3],
            attitude: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
            sigma_m: [1e-5; 3],
        }
    }

    #[test]
    fn a_tracker_pose_becomes_a_result_in_mm_and_mdeg() {
        let r = LocalizationResult::from_telegram(&telegram(Mode::Tracker, 30.0), 7);
        assert_eq!(r.telegram_count, 7);
        assert_eq!(r.timestamp_us, 1_700_000_000_123_456);
        assert_eq!((r.x_mm, r.y_mm), (12346, -7000));
        assert!((r.heading_mdeg - 30_000).abs() <= 1, "{}", r.heading_mdeg);
        assert_eq!((r.loc_status, r.map_match_status), (LOC_OK, MATCH_GOOD));
        let mut b = [0u8; RESULT_LEN];
        r.encode(1, &mut b);
        let (h, back) = decode_result(&b).unwrap();
        assert_eq!(back, r);
        assert_eq!((h.message_type, h.message_version, h.source_id), (5, 2, 1));
    }

    #[test]
    fn modes_map_to_sick_statuses() {
        let dr = LocalizationResult::from_telegram(&telegram(Mode::DeadReckoning, 0.0), 0);
        assert_eq!(
            (dr.loc_status, dr.map_match_status),
            (LOC_WARNING, MATCH_MEDIUM)
        );
        let invalid = PoseTelegram::invalid(Flags::default(), 0, 5_000, None);
        let r = LocalizationResult::from_telegram(&invalid, 0);
        assert_eq!(
            (r.loc_status, r.map_match_status),
            (LOC_NOT_LOCALISED, MATCH_NONE)
        );
        assert_eq!((r.x_mm, r.y_mm, r.heading_mdeg), (0, 0, 0));
        let stale = PoseTelegram::invalid(
            Flags {
                ahrs_stale: true,
                ..Flags::default()
            },
            0,
            5_000,
            None,
        );
        assert_eq!(
            LocalizationResult::from_telegram(&stale, 0).loc_status,
            LOC_SYSTEM_ERROR
        );
    }

    #[test]
    fn headings_at_the_quadrants_and_the_seam() {
        for (deg, want) in [
            (0.0, 0),
            (90.0, 90_000),
            (-90.0, -90_000),
            (180.0, 180_000),
            (-179.9995, -179_999),
        ] {
            let got = heading_mdeg(telegram(Mode::Tracker, deg).attitude);
            assert!(
                (got - want).abs() <= 2 || (want == 180_000 && got == 180_000),
                "{deg}: {got} vs {want}"
            );
            assert!((-179_999..=180_000).contains(&got), "{got}");
        }
        // Body y pointing straight up: no horizontal direction.
        let q = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 90f64.to_radians());
        assert_eq!(
            heading_mdeg([q.w as f32, q.i as f32, q.j as f32, q.k as f32]),
            0
        );
        assert_eq!(heading_mdeg([f32::NAN, 0.0, 0.0, 0.0]), 0);
    }

    #[test]
    fn crc16_ccitt_false_check_value() {
        assert_eq!(crc16_ccitt_false(b"123456789"), 0x29B1);
    }

    #[test]
    fn damaged_datagrams_are_refused_by_name() {
        let mut b = [0u8; RESULT_LEN];
        LocalizationResult::from_telegram(&telegram(Mode::Tracker, 0.0), 1).encode(1, &mut b);
        assert_eq!(decode_result(&b[..10]), Err(SickError::Short(10)));
        assert_eq!(
            decode_result(&b[..50]),
            Err(SickError::Length {
                stated: 40,
                actual: 34
            })
        );
        let mut m = b;
        m[0] = b'X';
        assert_eq!(decode_result(&m), Err(SickError::Magic));
        let mut m = b;
        m[8] = 0x11;
        assert!(matches!(decode_result(&m), Err(SickError::PayloadType(_))));
        assert_eq!(decode_odometry(&b), Err(SickError::Unsupported(5, 2)));
    }

    proptest! {
        #[test]
        fn arbitrary_datagrams_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..120)) {
            let _ = decode_result(&bytes);
            let _ = decode_odometry(&bytes);
            let _ = decode_lidarloc1_result(&bytes);
        }

        #[test]
        fn heading_follows_the_body_y_axis(deg in -179.9..180.0f64) {
            let got = heading_mdeg(telegram(Mode::Tracker, deg).attitude);
            let want = (deg * 1000.0).round();
            prop_assert!((f64::from(got) - want).abs() <= 2.0, "{} {}", got, want);
        }
    }
}
