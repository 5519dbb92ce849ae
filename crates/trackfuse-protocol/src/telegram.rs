//! The UDP wire formats of `docs/udp-output.md`: the `TFP1` pose
//! telegram, the `TFS1` subscription request and the `TFC1` cookie reply;
//! and their authenticated forms `TFPA`, `TFSA` and `TFCA`
//! (docs/udp-output.md, "Authenticated telegrams"), used instead of them
//! when a key is set.
//!
//! All three are 96 bytes, little-endian, with a CRC-32 (IEEE, zlib's
//! `crc32`) of bytes 0..92 at offset 92. Equal sizes matter: a reply is
//! never larger than the request that caused it, so the daemon cannot be
//! used to amplify a spoofed flood.
//!
//! Encoders write into a caller's `[u8; 96]` and allocate nothing, so the
//! publisher can reuse one buffer for every destination. Decoders take any
//! byte slice, never panic, and name the first thing wrong with it (one
//! [`DecodeError`] variant per kind of fault), checked in this order:
//! length, magic, CRC, then the fields. Magic before CRC so a stray
//! datagram of some other protocol is reported as such; CRC before the
//! fields so line corruption is reported as corruption, not as a bogus
//! field value.
//!
//! An authenticated datagram is the 96-byte message of the same kind with
//! its own magic (CRC and all), followed by the session of the client it
//! belongs to (u64) and the MAC of everything before ([`AuthKey::mac`]):
//! 120 bytes. Its decoder checks length, magic, CRC, then the MAC, then
//! the fields, so corruption, forgery and nonsense are told apart. The
//! distinct magic and length mean a decoder of the other kind never takes
//! one for its own: each names the case ([`DecodeError::Unauthenticated`],
//! [`DecodeError::NeedsKey`]).

use crate::auth::{AuthKey, MAC_LEN};
use trackfuse_core::fused::{FusedState, Mode};

/// Every datagram of this protocol (pose, request, reply) is this long.
pub const DATAGRAM_LEN: usize = 96;
/// One encoded datagram.
pub type Datagram = [u8; DATAGRAM_LEN];
/// Offset of the CRC-32, which covers the bytes before it.
pub const CRC_OFFSET: usize = 92;

/// Magic of the pose telegram.
pub const POSE_MAGIC: [u8; 4] = *b"TFP1";
/// Magic of the subscription request (client to daemon).
pub const REQUEST_MAGIC: [u8; 4] = *b"TFS1";
/// Magic of the cookie reply (daemon to client).
pub const COOKIE_MAGIC: [u8; 4] = *b"TFC1";

/// Every authenticated datagram (pose, request, reply) is this long.
pub const AUTH_DATAGRAM_LEN: usize = 120;
/// One encoded authenticated datagram.
pub type AuthDatagram = [u8; AUTH_DATAGRAM_LEN];
/// Offset of the client's session (u64) in an authenticated datagram.
pub const SESSION_OFFSET: usize = DATAGRAM_LEN;
/// Offset of the MAC, which covers the bytes before it.
pub const MAC_OFFSET: usize = SESSION_OFFSET + 8;
/// Magic of the authenticated pose telegram.
pub const AUTH_POSE_MAGIC: [u8; 4] = *b"TFPA";
/// Magic of the authenticated subscription request.
pub const AUTH_REQUEST_MAGIC: [u8; 4] = *b"TFSA";
/// Magic of the authenticated cookie reply.
pub const AUTH_COOKIE_MAGIC: [u8; 4] = *b"TFCA";

const _: () = assert!(MAC_OFFSET + MAC_LEN == AUTH_DATAGRAM_LEN);

/// `since_fix_us` value meaning "no tracker fix accepted yet".
pub const NO_FIX: u32 = u32::MAX;
/// The largest age that is sent as a number (about 71.6 minutes): older
/// fixes saturate here rather than wrap, and never reach [`NO_FIX`], so a
/// controller cannot mistake "very old" for "never".
pub const MAX_SINCE_FIX_US: u32 = u32::MAX - 1;

// Pose telegram offsets (`docs/udp-output.md`).
const P_SEQUENCE: usize = 4;
const P_TIME: usize = 8;
const P_MODE: usize = 16;
const P_FLAGS: usize = 17;
const P_RESERVED_A: usize = 18; // u16
const P_SINCE_FIX: usize = 20;
const P_POSITION: usize = 24; // f64 x3
const P_VELOCITY: usize = 48; // f32 x3
const P_ATTITUDE: usize = 60; // f32 x4
const P_SIGMA: usize = 76; // f32 x3
const P_RESERVED_B: usize = 88; // u32

// Request / reply offsets.
const R_OP: usize = 4;
const R_RESERVED: usize = 5; // [u8; 3]
const R_COOKIE: usize = 8; // [u8; 16]
const R_PADDING: usize = 24; // [u8; 68]
// Authenticated request / reply: the request number, then zero padding.
const R_REQUEST_NUMBER: usize = 24; // u64
const R_AUTH_PADDING: usize = 32; // [u8; 60]

/// Why a datagram is not a valid message of the kind asked for. One
/// variant per kind of fault, so counters and logs can tell them apart.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Not 96 bytes long (120 authenticated): the length found.
    #[error("datagram is {0} bytes long, expected 96 (120 when authenticated)")]
    WrongLength(usize),
    /// The first four bytes are not the expected magic.
    #[error("unexpected magic {0:02x?}")]
    BadMagic([u8; 4]),
    /// The CRC-32 at offset 92 does not match bytes 0..92.
    #[error("CRC mismatch: stored {stored:08x}, computed {computed:08x}")]
    BadCrc { stored: u32, computed: u32 },
    /// Authenticated: the MAC does not match the bytes (forged, altered,
    /// or made with another key). The CRC was right, so it is not line
    /// corruption.
    #[error("MAC mismatch: forged, or made with another key")]
    BadMac,
    /// A key is set, but the datagram is the unauthenticated message of
    /// this magic (`TFP1`, `TFS1`, `TFC1`).
    #[error("unauthenticated {} datagram where a key is set", magic_name(.0))]
    Unauthenticated([u8; 4]),
    /// No key is set, but the datagram is the authenticated message of
    /// this magic (`TFPA`, `TFSA`, `TFCA`).
    #[error("authenticated {} datagram, but no key is set", magic_name(.0))]
    NeedsKey([u8; 4]),
    /// Pose telegram: a mode other than 0, 1 or 2.
    #[error("unknown mode {0}")]
    UnknownMode(u8),
    /// Pose telegram: flag bits beyond bit 2 are set.
    #[error("undefined flag bits set: {0:#04x}")]
    UndefinedFlags(u8),
    /// Request: an operation other than 1 (subscribe) or 2 (unsubscribe).
    #[error("unknown operation {0}")]
    UnknownOp(u8),
    /// A reserved field is not zero (offset of the first nonzero byte).
    #[error("reserved byte at offset {0} is not zero")]
    NonzeroReserved(usize),
    /// The zero padding of a request or reply is not zero (offset of the
    /// first nonzero byte).
    #[error("padding byte at offset {0} is not zero")]
    NonzeroPadding(usize),
}

/// How many datagrams were refused, by [`DecodeError`] kind: what the
/// daemon exports for its listen socket and `listen` for the stream.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct MalformedCounters {
    pub wrong_length: u64,
    pub bad_magic: u64,
    pub bad_crc: u64,
    pub bad_mac: u64,
    pub unauthenticated: u64,
    pub needs_key: u64,
    pub unknown_mode: u64,
    pub undefined_flags: u64,
    pub unknown_op: u64,
    pub nonzero_reserved: u64,
    pub nonzero_padding: u64,
}

impl MalformedCounters {
    /// Counts one refused datagram under its kind.
    pub fn record(&mut self, error: &DecodeError) {
        let c = match error {
            DecodeError::WrongLength(_) => &mut self.wrong_length,
            DecodeError::BadMagic(_) => &mut self.bad_magic,
            DecodeError::BadCrc { .. } => &mut self.bad_crc,
            DecodeError::BadMac => &mut self.bad_mac,
            DecodeError::Unauthenticated(_) => &mut self.unauthenticated,
            DecodeError::NeedsKey(_) => &mut self.needs_key,
            DecodeError::UnknownMode(_) => &mut self.unknown_mode,
            DecodeError::UndefinedFlags(_) => &mut self.undefined_flags,
            DecodeError::UnknownOp(_) => &mut self.unknown_op,
            DecodeError::NonzeroReserved(_) => &mut self.nonzero_reserved,
            DecodeError::NonzeroPadding(_) => &mut self.nonzero_padding,
        };
        *c += 1;
    }

    /// All refused datagrams.
    pub fn total(&self) -> u64 {
        self.wrong_length
            + self.bad_magic
            + self.bad_crc
            + self.bad_mac
            + self.unauthenticated
            + self.needs_key
            + self.unknown_mode
            + self.undefined_flags
            + self.unknown_op
            + self.nonzero_reserved
            + self.nonzero_padding
    }
}

/// CRC-32 as zlib computes it (IEEE polynomial, reflected, init and final
/// XOR 0xFFFFFFFF): what every language's standard library offers, so a
/// controller needs no special code to check a telegram.
pub fn crc32(bytes: &[u8]) -> u32 {
    crc32fast::hash(bytes)
}

/// Writes the CRC of bytes 0..92 into bytes 92..96.
fn seal(buf: &mut Datagram) {
    let crc = crc32(&buf[..CRC_OFFSET]);
    buf[CRC_OFFSET..].copy_from_slice(&crc.to_le_bytes());
}

/// A magic as text when it is printable ASCII (`TFP1`), else its bytes.
fn magic_name(magic: &[u8; 4]) -> String {
    if magic.iter().all(|b| b.is_ascii_graphic()) {
        magic.iter().map(|&b| b as char).collect()
    } else {
        format!("{magic:02x?}")
    }
}

/// The magic of the other form of a message: the authenticated one's for
/// an unauthenticated magic and back; `None` for anything else.
fn counterpart(magic: &[u8; 4]) -> Option<[u8; 4]> {
    [
        (POSE_MAGIC, AUTH_POSE_MAGIC),
        (REQUEST_MAGIC, AUTH_REQUEST_MAGIC),
        (COOKIE_MAGIC, AUTH_COOKIE_MAGIC),
    ]
    .iter()
    .find_map(|(plain, auth)| {
        if magic == plain {
            Some(*auth)
        } else if magic == auth {
            Some(*plain)
        } else {
            None
        }
    })
}

/// Whether `bytes` has the length and magic of the other form of a
/// message with `magic` (checked before the length, so that a datagram of
/// the wrong kind is named as such rather than as a wrong length).
fn is_counterpart(bytes: &[u8], magic: &[u8; 4], len: usize) -> bool {
    bytes.len() == len && bytes.get(..4) == counterpart(magic).as_ref().map(|m| &m[..])
}

/// The CRC check every message shares.
fn check_crc(buf: &Datagram) -> Result<(), DecodeError> {
    let stored = u32::from_le_bytes(get(buf, CRC_OFFSET));
    let computed = crc32(&buf[..CRC_OFFSET]);
    if stored != computed {
        return Err(DecodeError::BadCrc { stored, computed });
    }
    Ok(())
}

/// Length, magic and CRC: the checks every message shares.
fn frame<'a>(bytes: &'a [u8], magic: &[u8; 4]) -> Result<&'a Datagram, DecodeError> {
    if is_counterpart(bytes, magic, AUTH_DATAGRAM_LEN) {
        let mut m = [0u8; 4];
        m.copy_from_slice(&bytes[..4]);
        return Err(DecodeError::NeedsKey(m));
    }
    let buf: &Datagram = bytes
        .try_into()
        .map_err(|_| DecodeError::WrongLength(bytes.len()))?;
    let found = get::<4>(buf, 0);
    if &found != magic {
        return Err(DecodeError::BadMagic(found));
    }
    check_crc(buf)?;
    Ok(buf)
}

/// Length, magic, CRC and MAC of an authenticated message: its first 96
/// bytes (laid out as the unauthenticated message's, with this magic) and
/// the session.
fn frame_authenticated<'a>(
    bytes: &'a [u8],
    magic: &[u8; 4],
    key: &AuthKey,
) -> Result<(&'a Datagram, u64), DecodeError> {
    if is_counterpart(bytes, magic, DATAGRAM_LEN) {
        let mut m = [0u8; 4];
        m.copy_from_slice(&bytes[..4]);
        return Err(DecodeError::Unauthenticated(m));
    }
    let buf: &AuthDatagram = bytes
        .try_into()
        .map_err(|_| DecodeError::WrongLength(bytes.len()))?;
    let (body, trailer) = buf.split_at(DATAGRAM_LEN);
    let body: &Datagram = body.try_into().expect("96 bytes by construction");
    let found = get::<4>(body, 0);
    if &found != magic {
        return Err(DecodeError::BadMagic(found));
    }
    check_crc(body)?;
    if !key.verify(&buf[..MAC_OFFSET], &buf[MAC_OFFSET..]) {
        return Err(DecodeError::BadMac);
    }
    let mut session = [0u8; 8];
    session.copy_from_slice(&trailer[..8]);
    Ok((body, u64::from_le_bytes(session)))
}

/// Makes an authenticated datagram of an encoded (sealed) message: its
/// magic replaced by `magic` and resealed, the session, the MAC.
fn authenticate(
    body: &Datagram,
    magic: &[u8; 4],
    session: u64,
    key: &AuthKey,
    out: &mut AuthDatagram,
) {
    out[..DATAGRAM_LEN].copy_from_slice(body);
    out[..4].copy_from_slice(magic);
    let crc = crc32(&out[..CRC_OFFSET]);
    out[CRC_OFFSET..DATAGRAM_LEN].copy_from_slice(&crc.to_le_bytes());
    out[SESSION_OFFSET..MAC_OFFSET].copy_from_slice(&session.to_le_bytes());
    let mac = key.mac(&out[..MAC_OFFSET]);
    out[MAC_OFFSET..].copy_from_slice(&mac);
}

/// `N` bytes at a constant offset inside the datagram (in bounds by
/// construction: every caller passes a layout offset).
fn get<const N: usize>(buf: &Datagram, offset: usize) -> [u8; N] {
    let mut a = [0u8; N];
    a.copy_from_slice(&buf[offset..offset + N]);
    a
}

fn put(buf: &mut Datagram, offset: usize, bytes: &[u8]) {
    buf[offset..offset + bytes.len()].copy_from_slice(bytes);
}

/// Offset of the first nonzero byte in `range`, if any.
fn first_nonzero(buf: &Datagram, range: std::ops::Range<usize>) -> Option<usize> {
    let start = range.start;
    buf[range].iter().position(|&b| b != 0).map(|i| start + i)
}

fn mode_from_code(code: u8) -> Option<Mode> {
    match code {
        0 => Some(Mode::Invalid),
        1 => Some(Mode::Tracker),
        2 => Some(Mode::DeadReckoning),
        _ => None,
    }
}

// ---------------------------------------------------------------------------
// Pose telegram.
// ---------------------------------------------------------------------------

/// The flag byte (offset 17) of the pose telegram.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Flags {
    /// Bit 0: a fix was reacquired at this telegram, the position may jump.
    /// Per destination (the subscription table sets it): the first mode-1
    /// telegram after a mode-0 or mode-2 one to that destination.
    pub reacquired: bool,
    /// Bit 1: the AHRS is silent; the attitude is the last one received.
    pub ahrs_stale: bool,
    /// Bit 2: the vehicle is stationary.
    pub stationary: bool,
}

impl Flags {
    pub const REACQUIRED: u8 = 1 << 0;
    pub const AHRS_STALE: u8 = 1 << 1;
    pub const STATIONARY: u8 = 1 << 2;
    /// Every bit version 1 defines.
    pub const DEFINED: u8 = Self::REACQUIRED | Self::AHRS_STALE | Self::STATIONARY;

    pub fn bits(self) -> u8 {
        let bit = |set: bool, mask: u8| if set { mask } else { 0 };
        bit(self.reacquired, Self::REACQUIRED)
            | bit(self.ahrs_stale, Self::AHRS_STALE)
            | bit(self.stationary, Self::STATIONARY)
    }

    /// The flags of a flag byte; `None` if it sets bits v1 does not define.
    pub fn from_bits(bits: u8) -> Option<Self> {
        (bits & !Self::DEFINED == 0).then_some(Self {
            reacquired: bits & Self::REACQUIRED != 0,
            ahrs_stale: bits & Self::AHRS_STALE != 0,
            stationary: bits & Self::STATIONARY != 0,
        })
    }
}

/// Every field of the `TFP1` pose telegram (the reserved fields are always
/// zero and have no field here).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseTelegram {
    /// Per destination: 0 for the first telegram of a lease, +1 per
    /// telegram sent to that destination (wrapping after 2^32).
    pub sequence: u32,
    /// Time of the estimate (the AHRS sample it was fused at), UNIX ns.
    pub time_unix_ns: u64,
    pub mode: Mode,
    pub flags: Flags,
    /// Microseconds since the last accepted tracker fix, [`NO_FIX`] if none.
    pub since_fix_us: u32,
    /// Reflector position in n, m.
    pub position_m: [f64; 3],
    /// Reflector velocity in n, m/s.
    pub velocity_mps: [f32; 3],
    /// Attitude of b in n, Hamilton unit quaternion `[w, x, y, z]` whose
    /// rotation matrix is C_b^n.
    pub attitude: [f32; 4],
    /// 1-sigma position uncertainty per axis of n, m.
    pub sigma_m: [f32; 3],
}

/// The age field of a fix `since_fix_ns` ago: whole microseconds rounded
/// down (as a clock shows elapsed time), [`NO_FIX`] without a fix,
/// saturating at [`MAX_SINCE_FIX_US`]; a negative age (a fix stamped a
/// little after the estimate it is carried to) counts as 0.
pub fn since_fix_field(since_fix_ns: Option<i64>) -> u32 {
    match since_fix_ns {
        None => NO_FIX,
        Some(ns) => {
            let us = ns.max(0) / 1_000;
            u32::try_from(us).map_or(MAX_SINCE_FIX_US, |u| u.min(MAX_SINCE_FIX_US))
        }
    }
}

impl PoseTelegram {
    /// A mode-0 telegram as `docs/udp-output.md`, "The live stream", prescribes: zero
    /// position and velocity, the quaternion (1, 0, 0, 0) and infinite
    /// sigma. The daemon sends these when it has no valid pose (or no
    /// estimate at all yet), so controllers see the loss instead of silence.
    /// Bit 0 is cleared: nothing is reacquired in mode 0.
    pub fn invalid(
        flags: Flags,
        sequence: u32,
        time_unix_ns: u64,
        since_fix_ns: Option<i64>,
    ) -> Self {
        Self {
            sequence,
            time_unix_ns,
            mode: Mode::Invalid,
            flags: Flags {
                reacquired: false,
                ..flags
            },
            since_fix_us: since_fix_field(since_fix_ns),
            position_m: [0.0; 3],
            velocity_mps: [0.0; 3],
            attitude: [1.0, 0.0, 0.0, 0.0],
            sigma_m: [f32::INFINITY; 3],
        }
    }

    /// The telegram of a fused state. `since_fix_ns` is passed in rather
    /// than taken from the state because a telegram sent on the timer while
    /// the AHRS is silent is later than the state's own time.
    ///
    /// An invalid state gives the mode-0 telegram of [`Self::invalid`]. So
    /// does a tracker or dead-reckoning state with any number that is not
    /// finite after narrowing to the wire types, or an attitude matrix with
    /// an entry outside [-1, 1]: a controller must never receive mode 1 or
    /// 2 with a NaN or infinite pose. The quaternion is
    /// normalised with `w >= 0` (q and -q are the same rotation; one sign
    /// makes telegrams comparable byte for byte). Bit 0 is only kept in
    /// mode 1.
    pub fn from_state(
        state: &FusedState,
        flags: Flags,
        sequence: u32,
        time_unix_ns: u64,
        since_fix_ns: Option<i64>,
    ) -> Self {
        // Entries of a rotation matrix lie in [-1, 1]; anything else (NaN,
        // infinities, garbage) is not handed to the iterative matrix-to-
        // quaternion conversion, which need not terminate on such input.
        let rotation_like = state.c_b_n.iter().all(|x| x.abs() <= 1.0 + 1e-6);
        if state.mode == Mode::Invalid || !rotation_like {
            return Self::invalid(flags, sequence, time_unix_ns, since_fix_ns);
        }
        let q = state.attitude();
        let s = if q.w < 0.0 { -1.0 } else { 1.0 };
        let p = &state.position;
        let v = &state.velocity;
        let sg = &state.sigma;
        let t = Self {
            sequence,
            time_unix_ns,
            mode: state.mode,
            flags: Flags {
                reacquired: flags.reacquired && state.mode == Mode::Tracker,
                ..flags
            },
            since_fix_us: since_fix_field(since_fix_ns),
            position_m: [p.x, p.y, p.z],
            velocity_mps: [v.x as f32, v.y as f32, v.z as f32],
            attitude: [
                (s * q.w) as f32,
                (s * q.i) as f32,
                (s * q.j) as f32,
                (s * q.k) as f32,
            ],
            sigma_m: [sg.x as f32, sg.y as f32, sg.z as f32],
        };
        if t.is_finite() {
            t
        } else {
            Self::invalid(flags, sequence, time_unix_ns, since_fix_ns)
        }
    }

    /// Whether every number is finite (mode 0's infinite sigma excepted,
    /// which is what it is meant to carry).
    fn is_finite(&self) -> bool {
        self.position_m.iter().all(|x| x.is_finite())
            && self.velocity_mps.iter().all(|x| x.is_finite())
            && self.attitude.iter().all(|x| x.is_finite())
            && (self.mode == Mode::Invalid || self.sigma_m.iter().all(|x| x.is_finite()))
    }

    /// The age of the last fix in microseconds, `None` if there was none.
    pub fn since_fix(&self) -> Option<u32> {
        (self.since_fix_us != NO_FIX).then_some(self.since_fix_us)
    }

    /// Encodes into `out` (every byte written: reserved zero, CRC last).
    pub fn encode(&self, out: &mut Datagram) {
        *out = [0; DATAGRAM_LEN];
        put(out, 0, &POSE_MAGIC);
        put(out, P_SEQUENCE, &self.sequence.to_le_bytes());
        put(out, P_TIME, &self.time_unix_ns.to_le_bytes());
        out[P_MODE] = self.mode.code();
        out[P_FLAGS] = self.flags.bits();
        put(out, P_SINCE_FIX, &self.since_fix_us.to_le_bytes());
        for (i, x) in self.position_m.iter().enumerate() {
            put(out, P_POSITION + 8 * i, &x.to_le_bytes());
        }
        for (i, x) in self.velocity_mps.iter().enumerate() {
            put(out, P_VELOCITY + 4 * i, &x.to_le_bytes());
        }
        for (i, x) in self.attitude.iter().enumerate() {
            put(out, P_ATTITUDE + 4 * i, &x.to_le_bytes());
        }
        for (i, x) in self.sigma_m.iter().enumerate() {
            put(out, P_SIGMA + 4 * i, &x.to_le_bytes());
        }
        seal(out);
    }

    /// Decodes and validates a received datagram: length, magic, CRC, mode,
    /// flags, reserved fields. Float values are not judged (a listener
    /// shows what was sent).
    pub fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        Self::decode_fields(frame(bytes, &POSE_MAGIC)?)
    }

    /// Encodes the authenticated telegram `TFPA` for the client whose
    /// session is `session` (0 for a static destination) into `out`.
    pub fn encode_authenticated(&self, key: &AuthKey, session: u64, out: &mut AuthDatagram) {
        let mut body = [0u8; DATAGRAM_LEN];
        self.encode(&mut body);
        authenticate(&body, &AUTH_POSE_MAGIC, session, key, out);
    }

    /// Decodes a `TFPA`: length, magic, CRC, MAC, then the fields as
    /// [`Self::decode`] does. Returns the telegram and its session; whether
    /// it is fresh (the session this client's, the time later than the last
    /// one's) is the client's judgement.
    pub fn decode_authenticated(bytes: &[u8], key: &AuthKey) -> Result<(Self, u64), DecodeError> {
        let (b, session) = frame_authenticated(bytes, &AUTH_POSE_MAGIC, key)?;
        Ok((Self::decode_fields(b)?, session))
    }

    fn decode_fields(b: &Datagram) -> Result<Self, DecodeError> {
        let mode = mode_from_code(b[P_MODE]).ok_or(DecodeError::UnknownMode(b[P_MODE]))?;
        let flags = Flags::from_bits(b[P_FLAGS]).ok_or(DecodeError::UndefinedFlags(b[P_FLAGS]))?;
        if let Some(o) = first_nonzero(b, P_RESERVED_A..P_RESERVED_A + 2)
            .or_else(|| first_nonzero(b, P_RESERVED_B..P_RESERVED_B + 4))
        {
            return Err(DecodeError::NonzeroReserved(o));
        }
        let f64_at = |o: usize| f64::from_le_bytes(get(b, o));
        let f32_at = |o: usize| f32::from_le_bytes(get(b, o));
        Ok(Self {
            sequence: u32::from_le_bytes(get(b, P_SEQUENCE)),
            time_unix_ns: u64::from_le_bytes(get(b, P_TIME)),
            mode,
            flags,
            since_fix_us: u32::from_le_bytes(get(b, P_SINCE_FIX)),
            position_m: [0, 1, 2].map(|i| f64_at(P_POSITION + 8 * i)),
            velocity_mps: [0, 1, 2].map(|i| f32_at(P_VELOCITY + 4 * i)),
            attitude: [0, 1, 2, 3].map(|i| f32_at(P_ATTITUDE + 4 * i)),
            sigma_m: [0, 1, 2].map(|i| f32_at(P_SIGMA + 4 * i)),
        })
    }
}

// ---------------------------------------------------------------------------
// Subscription request and cookie reply.
// ---------------------------------------------------------------------------

/// The 16-byte subscription cookie. Compared in constant time
/// ([`Cookie::ct_eq`]) so response timing does not reveal how many leading
/// bytes of a guess were right.
#[derive(Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct Cookie(pub [u8; 16]);

impl Cookie {
    /// What a client sends before it has a cookie.
    pub const ZERO: Cookie = Cookie([0; 16]);

    pub fn is_zero(&self) -> bool {
        self.0.iter().fold(0u8, |acc, &b| acc | b) == 0
    }

    /// Equality without an early exit.
    pub fn ct_eq(&self, other: &Cookie) -> bool {
        self.0
            .iter()
            .zip(other.0.iter())
            .fold(0u8, |acc, (a, b)| acc | (a ^ b))
            == 0
    }
}

impl std::fmt::Debug for Cookie {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Cookie(")?;
        for b in self.0 {
            write!(f, "{b:02x}")?;
        }
        f.write_str(")")
    }
}

/// Operation of a subscription request (byte 4).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Op {
    /// 1: start or renew a lease.
    Subscribe,
    /// 2: end the lease now.
    Unsubscribe,
}

impl Op {
    pub fn code(self) -> u8 {
        match self {
            Op::Subscribe => 1,
            Op::Unsubscribe => 2,
        }
    }

    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            1 => Some(Op::Subscribe),
            2 => Some(Op::Unsubscribe),
            _ => None,
        }
    }
}

/// The `TFS1` request a controller sends to the daemon's listen socket.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct SubscriptionRequest {
    pub op: Op,
    /// [`Cookie::ZERO`] in the first request, then the one from `TFC1`.
    pub cookie: Cookie,
}

/// What ties an authenticated request, and the reply to it, to one
/// client: the session it drew at start (offset 96) and the number of the
/// request within it (offset 24), which the reply echoes. The client
/// numbers its requests from 1 and takes a reply only to one it sent and
/// has not had a reply to yet, so a replayed reply is refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct RequestId {
    pub session: u64,
    pub number: u64,
}

impl SubscriptionRequest {
    pub fn encode(&self, out: &mut Datagram) {
        *out = [0; DATAGRAM_LEN];
        put(out, 0, &REQUEST_MAGIC);
        out[R_OP] = self.op.code();
        put(out, R_COOKIE, &self.cookie.0);
        seal(out);
    }

    /// Validates length, magic, CRC, operation, reserved bytes 5..8 and
    /// padding 24..92. Strict on purpose: anything else is malformed and
    /// gets no answer (`docs/udp-output.md`, "The live stream").
    pub fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        Self::decode_fields(frame(bytes, &REQUEST_MAGIC)?, R_PADDING)
    }

    /// Encodes the authenticated request `TFSA` into `out`.
    pub fn encode_authenticated(&self, key: &AuthKey, id: RequestId, out: &mut AuthDatagram) {
        let mut body = [0u8; DATAGRAM_LEN];
        self.encode(&mut body);
        put(&mut body, R_REQUEST_NUMBER, &id.number.to_le_bytes());
        authenticate(&body, &AUTH_REQUEST_MAGIC, id.session, key, out);
    }

    /// Decodes a `TFSA`: length, magic, CRC, MAC, then the fields as
    /// [`Self::decode`] does (padding from offset 32, after the request
    /// number).
    pub fn decode_authenticated(
        bytes: &[u8],
        key: &AuthKey,
    ) -> Result<(Self, RequestId), DecodeError> {
        let (b, session) = frame_authenticated(bytes, &AUTH_REQUEST_MAGIC, key)?;
        let request = Self::decode_fields(b, R_AUTH_PADDING)?;
        let number = u64::from_le_bytes(get(b, R_REQUEST_NUMBER));
        Ok((request, RequestId { session, number }))
    }

    fn decode_fields(b: &Datagram, padding: usize) -> Result<Self, DecodeError> {
        let op = Op::from_code(b[R_OP]).ok_or(DecodeError::UnknownOp(b[R_OP]))?;
        if let Some(o) = first_nonzero(b, R_RESERVED..R_COOKIE) {
            return Err(DecodeError::NonzeroReserved(o));
        }
        if let Some(o) = first_nonzero(b, padding..CRC_OFFSET) {
            return Err(DecodeError::NonzeroPadding(o));
        }
        Ok(Self {
            op,
            cookie: Cookie(get(b, R_COOKIE)),
        })
    }
}

/// The `TFC1` reply carrying the cookie a client must echo.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct CookieReply {
    pub cookie: Cookie,
}

impl CookieReply {
    pub fn encode(&self, out: &mut Datagram) {
        *out = [0; DATAGRAM_LEN];
        put(out, 0, &COOKIE_MAGIC);
        put(out, R_COOKIE, &self.cookie.0);
        seal(out);
    }

    /// Validates length, magic, CRC, bytes 4..8 (byte 4, the request's
    /// operation byte, and the reserved bytes: all zero) and padding.
    pub fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        Self::decode_fields(frame(bytes, &COOKIE_MAGIC)?, R_PADDING)
    }

    /// Encodes the authenticated reply `TFCA` to the request `id` into
    /// `out`.
    pub fn encode_authenticated(&self, key: &AuthKey, id: RequestId, out: &mut AuthDatagram) {
        let mut body = [0u8; DATAGRAM_LEN];
        self.encode(&mut body);
        put(&mut body, R_REQUEST_NUMBER, &id.number.to_le_bytes());
        authenticate(&body, &AUTH_COOKIE_MAGIC, id.session, key, out);
    }

    /// Decodes a `TFCA`: length, magic, CRC, MAC, then the fields as
    /// [`Self::decode`] does (padding from offset 32). Returns the request
    /// it answers.
    pub fn decode_authenticated(
        bytes: &[u8],
        key: &AuthKey,
    ) -> Result<(Self, RequestId), DecodeError> {
        let (b, session) = frame_authenticated(bytes, &AUTH_COOKIE_MAGIC, key)?;
        let reply = Self::decode_fields(b, R_AUTH_PADDING)?;
        let number = u64::from_le_bytes(get(b, R_REQUEST_NUMBER));
        Ok((reply, RequestId { session, number }))
    }

    fn decode_fields(b: &Datagram, padding: usize) -> Result<Self, DecodeError> {
        if let Some(o) = first_nonzero(b, R_OP..R_COOKIE) {
            return Err(DecodeError::NonzeroReserved(o));
        }
        if let Some(o) = first_nonzero(b, padding..CRC_OFFSET) {
            return Err(DecodeError::NonzeroPadding(o));
        }
        Ok(Self {
            cookie: Cookie(get(b, R_COOKIE)),
        })
    }
}

/// A hex dump of one datagram, 16 bytes a line with the offset in front
/// (`0000  54 46 50 31 ...`): the form docs/udp-output.md shows, produced
/// here so the documentation test and a curious operator see the same.
pub fn hex_dump(bytes: &[u8]) -> String {
    let mut s = String::new();
    for (i, line) in bytes.chunks(16).enumerate() {
        s.push_str(&format!("{:04x} ", i * 16));
        for (j, b) in line.iter().enumerate() {
            s.push_str(if j == 8 { "  " } else { " " });
            s.push_str(&format!("{b:02x}"));
        }
        s.push('\n');
    }
    s
}

/// The pose telegram of the worked examples in docs/udp-output.md: a
/// fixture for this crate's tests and the daemon's (feature
/// `test-support`).
#[cfg(any(test, feature = "test-support"))]
pub fn sample_telegram() -> PoseTelegram {
    PoseTelegram {
        sequence: 7,
        time_unix_ns: 1_765_530_000_005_000_000,
        mode: Mode::Tracker,
        flags: Flags {
            reacquired: true,
            ahrs_stale: false,
            stationary: true,
        },
        since_fix_us: 1_250,
        position_m: [12.345_678, -3.5, 0.75],
        velocity_mps: [0.5, -0.25, 0.0],
        attitude: [
            std::f32::consts::FRAC_1_SQRT_2,
            0.0,
            0.0,
            std::f32::consts::FRAC_1_SQRT_2,
        ],
        sigma_m: [1.5e-5, 2.0e-5, 3.0e-5],
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Rotation3, Vector3};
    use proptest::prelude::*;
    use trackfuse_core::time::Timestamp;

    fn state(mode: Mode) -> FusedState {
        FusedState {
            t: Timestamp(5_000_000_000),
            mode,
            position: Vector3::new(1.0, 2.0, 3.0),
            velocity: Vector3::new(0.1, -0.2, 0.3),
            sigma: Vector3::new(1e-5, 2e-5, 4e-5),
            // 90 degrees about n's z: b's x axis points along n's y.
            c_b_n: *Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2)
                .matrix(),
            since_fix_ns: Some(1_000_000),
            reacquired_jump_m: None,
        }
    }

    fn encoded(t: &PoseTelegram) -> Datagram {
        let mut b = [0u8; DATAGRAM_LEN];
        t.encode(&mut b);
        b
    }

    /// A datagram with `f` applied and the CRC made right again, so the
    /// field checks behind the CRC are reached.
    fn resealed(mut b: Datagram, f: impl FnOnce(&mut Datagram)) -> Datagram {
        f(&mut b);
        seal(&mut b);
        b
    }

    #[test]
    fn crc_is_zlibs() {
        // The standard check value of CRC-32/ISO-HDLC (zlib.crc32).
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn layout_matches_the_table() {
        let t = sample_telegram();
        let b = encoded(&t);
        assert_eq!(&b[0..4], b"TFP1");
        assert_eq!(u32::from_le_bytes(get(&b, 4)), 7);
        assert_eq!(u64::from_le_bytes(get(&b, 8)), t.time_unix_ns);
        assert_eq!(b[16], 1);
        assert_eq!(b[17], 0b101);
        assert_eq!(&b[18..20], &[0, 0]);
        assert_eq!(u32::from_le_bytes(get(&b, 20)), 1_250);
        assert_eq!(f64::from_le_bytes(get(&b, 24)), 12.345_678);
        assert_eq!(f64::from_le_bytes(get(&b, 32)), -3.5);
        assert_eq!(f64::from_le_bytes(get(&b, 40)), 0.75);
        assert_eq!(f32::from_le_bytes(get(&b, 48)), 0.5);
        assert_eq!(f32::from_le_bytes(get(&b, 52)), -0.25);
        assert_eq!(f32::from_le_bytes(get(&b, 56)), 0.0);
        assert_eq!(f32::from_le_bytes(get(&b, 60)), t.attitude[0]);
        assert_eq!(f32::from_le_bytes(get(&b, 72)), t.attitude[3]);
        assert_eq!(f32::from_le_bytes(get(&b, 76)), 1.5e-5);
        assert_eq!(f32::from_le_bytes(get(&b, 84)), 3.0e-5);
        assert_eq!(&b[88..92], &[0; 4]);
        assert_eq!(u32::from_le_bytes(get(&b, 92)), crc32(&b[..92]));
        assert_eq!(PoseTelegram::decode(&b), Ok(t));
    }

    #[test]
    fn every_malformed_pose_has_its_own_error() {
        let good = encoded(&sample_telegram());
        assert_eq!(
            PoseTelegram::decode(&good[..95]),
            Err(DecodeError::WrongLength(95))
        );
        let mut long = [0u8; 97];
        long[..96].copy_from_slice(&good);
        assert_eq!(
            PoseTelegram::decode(&long),
            Err(DecodeError::WrongLength(97))
        );
        assert_eq!(PoseTelegram::decode(&[]), Err(DecodeError::WrongLength(0)));
        let b = resealed(good, |b| b[3] = b'2');
        assert_eq!(
            PoseTelegram::decode(&b),
            Err(DecodeError::BadMagic(*b"TFP2"))
        );
        let mut b = good;
        b[30] ^= 0x10;
        assert!(matches!(
            PoseTelegram::decode(&b),
            Err(DecodeError::BadCrc { .. })
        ));
        let b = resealed(good, |b| b[16] = 3);
        assert_eq!(PoseTelegram::decode(&b), Err(DecodeError::UnknownMode(3)));
        let b = resealed(good, |b| b[17] = 0x09);
        assert_eq!(
            PoseTelegram::decode(&b),
            Err(DecodeError::UndefinedFlags(0x09))
        );
        let b = resealed(good, |b| b[19] = 1);
        assert_eq!(
            PoseTelegram::decode(&b),
            Err(DecodeError::NonzeroReserved(19))
        );
        let b = resealed(good, |b| b[90] = 1);
        assert_eq!(
            PoseTelegram::decode(&b),
            Err(DecodeError::NonzeroReserved(90))
        );
        // A request or reply is not a pose telegram.
        let mut r = [0u8; 96];
        SubscriptionRequest {
            op: Op::Subscribe,
            cookie: Cookie::ZERO,
        }
        .encode(&mut r);
        assert_eq!(
            PoseTelegram::decode(&r),
            Err(DecodeError::BadMagic(*b"TFS1"))
        );
    }

    #[test]
    fn request_round_trips_and_rejects_each_fault() {
        for op in [Op::Subscribe, Op::Unsubscribe] {
            let req = SubscriptionRequest {
                op,
                cookie: Cookie([0xA5; 16]),
            };
            let mut b = [0u8; 96];
            req.encode(&mut b);
            assert_eq!(&b[0..4], b"TFS1");
            assert_eq!(b[4], op.code());
            assert_eq!(&b[8..24], &[0xA5; 16]);
            assert_eq!(SubscriptionRequest::decode(&b), Ok(req));
        }
        let mut good = [0u8; 96];
        SubscriptionRequest {
            op: Op::Subscribe,
            cookie: Cookie::ZERO,
        }
        .encode(&mut good);
        assert_eq!(
            SubscriptionRequest::decode(&good[..64]),
            Err(DecodeError::WrongLength(64))
        );
        let b = resealed(good, |b| b[0] = b'X');
        assert_eq!(
            SubscriptionRequest::decode(&b),
            Err(DecodeError::BadMagic(*b"XFS1"))
        );
        let mut b = good;
        b[92] ^= 1;
        assert!(matches!(
            SubscriptionRequest::decode(&b),
            Err(DecodeError::BadCrc { .. })
        ));
        for op in [0u8, 3, 255] {
            let b = resealed(good, |b| b[4] = op);
            assert_eq!(
                SubscriptionRequest::decode(&b),
                Err(DecodeError::UnknownOp(op))
            );
        }
        for o in 5..8 {
            let b = resealed(good, |b| b[o] = 0x80);
            assert_eq!(
                SubscriptionRequest::decode(&b),
                Err(DecodeError::NonzeroReserved(o))
            );
        }
        for o in [24, 50, 91] {
            let b = resealed(good, |b| b[o] = 1);
            assert_eq!(
                SubscriptionRequest::decode(&b),
                Err(DecodeError::NonzeroPadding(o))
            );
        }
    }

    #[test]
    fn cookie_reply_round_trips_and_rejects_each_fault() {
        let reply = CookieReply {
            cookie: Cookie(*b"0123456789abcdef"),
        };
        let mut good = [0u8; 96];
        reply.encode(&mut good);
        assert_eq!(&good[0..4], b"TFC1");
        assert_eq!(&good[4..8], &[0; 4]);
        assert_eq!(&good[8..24], b"0123456789abcdef");
        assert!(good[24..92].iter().all(|&b| b == 0));
        assert_eq!(CookieReply::decode(&good), Ok(reply));
        assert_eq!(
            CookieReply::decode(&good[1..]),
            Err(DecodeError::WrongLength(95))
        );
        let b = resealed(good, |b| b[2] = b'S');
        assert_eq!(
            CookieReply::decode(&b),
            Err(DecodeError::BadMagic(*b"TFS1"))
        );
        let mut b = good;
        b[10] ^= 4;
        assert!(matches!(
            CookieReply::decode(&b),
            Err(DecodeError::BadCrc { .. })
        ));
        for o in 4..8 {
            let b = resealed(good, |b| b[o] = 1);
            assert_eq!(
                CookieReply::decode(&b),
                Err(DecodeError::NonzeroReserved(o))
            );
        }
        let b = resealed(good, |b| b[70] = 1);
        assert_eq!(
            CookieReply::decode(&b),
            Err(DecodeError::NonzeroPadding(70))
        );
    }

    #[test]
    fn counters_count_by_kind() {
        let mut c = MalformedCounters::default();
        c.record(&DecodeError::WrongLength(3));
        c.record(&DecodeError::BadCrc {
            stored: 0,
            computed: 1,
        });
        c.record(&DecodeError::BadCrc {
            stored: 2,
            computed: 1,
        });
        c.record(&DecodeError::NonzeroPadding(30));
        assert_eq!(c.wrong_length, 1);
        assert_eq!(c.bad_crc, 2);
        assert_eq!(c.nonzero_padding, 1);
        assert_eq!(c.total(), 4);
    }

    #[test]
    fn flags_bits() {
        let all = Flags {
            reacquired: true,
            ahrs_stale: true,
            stationary: true,
        };
        assert_eq!(all.bits(), 7);
        assert_eq!(Flags::default().bits(), 0);
        for bits in 0..=7u8 {
            assert_eq!(Flags::from_bits(bits).unwrap().bits(), bits);
        }
        assert_eq!(Flags::from_bits(8), None);
        assert_eq!(Flags::from_bits(0x80), None);
    }

    #[test]
    fn since_fix_rules() {
        assert_eq!(since_fix_field(None), NO_FIX);
        assert_eq!(since_fix_field(Some(0)), 0);
        assert_eq!(since_fix_field(Some(999)), 0);
        assert_eq!(since_fix_field(Some(1_999)), 1);
        assert_eq!(since_fix_field(Some(-5_000)), 0);
        assert_eq!(since_fix_field(Some(i64::MAX)), MAX_SINCE_FIX_US);
        assert_eq!(
            since_fix_field(Some(u32::MAX as i64 * 1_000)),
            MAX_SINCE_FIX_US
        );
        assert_eq!(
            since_fix_field(Some((u32::MAX as i64 - 2) * 1_000)),
            u32::MAX - 2
        );
    }

    #[test]
    fn from_state_tracker() {
        let s = state(Mode::Tracker);
        let flags = Flags {
            reacquired: true,
            ahrs_stale: true,
            stationary: false,
        };
        let t = PoseTelegram::from_state(&s, flags, 42, 1_000, Some(2_500_000));
        assert_eq!(t.mode, Mode::Tracker);
        assert_eq!(t.sequence, 42);
        assert_eq!(t.time_unix_ns, 1_000);
        assert_eq!(t.flags, flags);
        assert_eq!(t.since_fix_us, 2_500);
        assert_eq!(t.position_m, [1.0, 2.0, 3.0]);
        assert_eq!(t.velocity_mps, [0.1, -0.2, 0.3]);
        assert_eq!(t.sigma_m, [1e-5, 2e-5, 4e-5]);
        let h = std::f32::consts::FRAC_1_SQRT_2;
        let q = t.attitude;
        assert!((q[0] - h).abs() < 1e-7 && q[1].abs() < 1e-7 && q[2].abs() < 1e-7);
        assert!((q[3] - h).abs() < 1e-7, "{q:?}");
    }

    #[test]
    fn from_state_dead_reckoning_drops_bit0() {
        let s = state(Mode::DeadReckoning);
        let flags = Flags {
            reacquired: true,
            ..Flags::default()
        };
        let t = PoseTelegram::from_state(&s, flags, 0, 0, None);
        assert_eq!(t.mode, Mode::DeadReckoning);
        assert!(!t.flags.reacquired);
        assert_eq!(t.since_fix(), None);
        assert_eq!(t.since_fix_us, u32::MAX);
    }

    #[test]
    fn mode0_rules() {
        let mut s = state(Mode::Invalid);
        // Whatever the state holds, mode 0 carries the fixed values.
        s.position = Vector3::new(9.0, 9.0, 9.0);
        let flags = Flags {
            reacquired: true,
            ahrs_stale: true,
            stationary: true,
        };
        let t = PoseTelegram::from_state(&s, flags, 3, 77, Some(12_000_000));
        assert_eq!(t.mode, Mode::Invalid);
        assert_eq!(t.position_m, [0.0; 3]);
        assert_eq!(t.velocity_mps, [0.0; 3]);
        assert_eq!(t.attitude, [1.0, 0.0, 0.0, 0.0]);
        assert!(t.sigma_m.iter().all(|x| *x == f32::INFINITY));
        assert_eq!(t.since_fix_us, 12_000);
        assert!(!t.flags.reacquired && t.flags.ahrs_stale && t.flags.stationary);
        assert_eq!(t.sequence, 3);
        let b = encoded(&t);
        assert_eq!(PoseTelegram::decode(&b), Ok(t));
        assert_eq!(&b[76..80], &f32::INFINITY.to_le_bytes());
    }

    #[test]
    fn non_finite_states_are_sent_as_mode0() {
        let cases: [fn(&mut FusedState); 4] = [
            |s| s.position.x = f64::NAN,
            |s| s.velocity.y = 1e39, // finite in f64, infinite in f32
            |s| s.sigma.z = f64::NAN,
            |s| s.c_b_n = Matrix3::from_element(f64::NAN),
        ];
        for (i, f) in cases.iter().enumerate() {
            let mut s = state(Mode::Tracker);
            f(&mut s);
            let t = PoseTelegram::from_state(&s, Flags::default(), 1, 2, Some(0));
            assert_eq!(t.mode, Mode::Invalid, "case {i}");
            assert_eq!(t.attitude, [1.0, 0.0, 0.0, 0.0]);
        }
    }

    #[test]
    fn quaternion_sign_is_canonical() {
        // 270 degrees about z: nalgebra may give w < 0; the wire has w >= 0.
        let mut s = state(Mode::Tracker);
        for angle in [0.0, 1.0, 3.0, 3.2, 4.7, 6.2] {
            s.c_b_n = *Rotation3::from_axis_angle(&Vector3::x_axis(), angle).matrix();
            let t = PoseTelegram::from_state(&s, Flags::default(), 0, 0, None);
            assert!(t.attitude[0] >= 0.0, "{angle}: {:?}", t.attitude);
            let n: f32 = t.attitude.iter().map(|x| x * x).sum();
            assert!((n - 1.0).abs() < 1e-6);
        }
    }

    #[test]
    fn hex_dump_format() {
        let d = hex_dump(&(0u8..20).collect::<Vec<_>>());
        assert_eq!(
            d,
            "0000  00 01 02 03 04 05 06 07  08 09 0a 0b 0c 0d 0e 0f\n\
             0010  10 11 12 13\n"
        );
    }

    fn arb_mode() -> impl Strategy<Value = Mode> {
        prop_oneof![
            Just(Mode::Invalid),
            Just(Mode::Tracker),
            Just(Mode::DeadReckoning)
        ]
    }

    prop_compose! {
        fn arb_telegram()(
            sequence in any::<u32>(),
            time_unix_ns in any::<u64>(),
            mode in arb_mode(),
            bits in 0u8..8,
            since_fix_us in any::<u32>(),
            p in any::<[u64; 3]>(),
            v in any::<[u32; 3]>(),
            q in any::<[u32; 4]>(),
            s in any::<[u32; 3]>(),
        ) -> PoseTelegram {
            // Floats from raw bits: NaNs, infinities, subnormals included.
            PoseTelegram {
                sequence,
                time_unix_ns,
                mode,
                flags: Flags::from_bits(bits).unwrap(),
                since_fix_us,
                position_m: p.map(f64::from_bits),
                velocity_mps: v.map(f32::from_bits),
                attitude: q.map(f32::from_bits),
                sigma_m: s.map(f32::from_bits),
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

        #[test]
        fn decoders_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200)) {
            let _ = PoseTelegram::decode(&bytes);
            let _ = SubscriptionRequest::decode(&bytes);
            let _ = CookieReply::decode(&bytes);
            let key = AuthKey::new([0x33; 32]);
            let _ = PoseTelegram::decode_authenticated(&bytes, &key);
            let _ = SubscriptionRequest::decode_authenticated(&bytes, &key);
            let _ = CookieReply::decode_authenticated(&bytes, &key);
        }

        #[test]
        fn without_the_key_nothing_authenticates(
            body in proptest::collection::vec(any::<u8>(), 104),
            mac in any::<[u8; 16]>(),
            magic in prop_oneof![Just(AUTH_POSE_MAGIC), Just(AUTH_REQUEST_MAGIC), Just(AUTH_COOKIE_MAGIC)],
        ) {
            // A forger's best: the right magic and CRC, any session and
            // fields, a MAC guessed (or made with another key).
            let mut b = [0u8; AUTH_DATAGRAM_LEN];
            b[..104].copy_from_slice(&body);
            b[..4].copy_from_slice(&magic);
            let crc = crc32(&b[..CRC_OFFSET]);
            b[CRC_OFFSET..DATAGRAM_LEN].copy_from_slice(&crc.to_le_bytes());
            b[MAC_OFFSET..].copy_from_slice(&mac);
            let key = AuthKey::new([0x33; 32]);
            let expected = if magic == AUTH_POSE_MAGIC { DecodeError::BadMac } else { DecodeError::BadMagic(magic) };
            prop_assert_eq!(PoseTelegram::decode_authenticated(&b, &key).err(), Some(expected));
            let expected = if magic == AUTH_REQUEST_MAGIC { DecodeError::BadMac } else { DecodeError::BadMagic(magic) };
            prop_assert_eq!(SubscriptionRequest::decode_authenticated(&b, &key).err(), Some(expected));
            let expected = if magic == AUTH_COOKIE_MAGIC { DecodeError::BadMac } else { DecodeError::BadMagic(magic) };
            prop_assert_eq!(CookieReply::decode_authenticated(&b, &key).err(), Some(expected));
            let other = AuthKey::new([0x34; 32]);
            let signed = other.mac(&b[..MAC_OFFSET]);
            b[MAC_OFFSET..].copy_from_slice(&signed);
            prop_assert!(PoseTelegram::decode_authenticated(&b, &key).is_err());
            prop_assert!(SubscriptionRequest::decode_authenticated(&b, &key).is_err());
            prop_assert!(CookieReply::decode_authenticated(&b, &key).is_err());
        }

        #[test]
        fn authenticated_round_trips_and_any_bit_flip_is_caught(
            t in arb_telegram(),
            session in any::<u64>(),
            number in any::<u64>(),
            cookie in any::<[u8; 16]>(),
            unsub in any::<bool>(),
            bit in 0usize..(AUTH_DATAGRAM_LEN * 8),
        ) {
            let key = AuthKey::new([0x33; 32]);
            let mut b = [0u8; AUTH_DATAGRAM_LEN];
            t.encode_authenticated(&key, session, &mut b);
            let (d, s) = PoseTelegram::decode_authenticated(&b, &key).unwrap();
            prop_assert_eq!((encoded(&d), s), (encoded(&t), session));
            // The plain decoder names it and does not take it.
            prop_assert_eq!(PoseTelegram::decode(&b), Err(DecodeError::NeedsKey(AUTH_POSE_MAGIC)));
            let mut flipped = b;
            flipped[bit / 8] ^= 1 << (bit % 8);
            prop_assert!(PoseTelegram::decode_authenticated(&flipped, &key).is_err());

            let id = RequestId { session, number };
            let op = if unsub { Op::Unsubscribe } else { Op::Subscribe };
            let r = SubscriptionRequest { op, cookie: Cookie(cookie) };
            r.encode_authenticated(&key, id, &mut b);
            prop_assert_eq!(SubscriptionRequest::decode_authenticated(&b, &key), Ok((r, id)));
            prop_assert!(CookieReply::decode_authenticated(&b, &key).is_err());
            flipped = b;
            flipped[bit / 8] ^= 1 << (bit % 8);
            prop_assert!(SubscriptionRequest::decode_authenticated(&flipped, &key).is_err());
            let c = CookieReply { cookie: Cookie(cookie) };
            c.encode_authenticated(&key, id, &mut b);
            prop_assert_eq!(CookieReply::decode_authenticated(&b, &key), Ok((c, id)));
            prop_assert!(SubscriptionRequest::decode_authenticated(&b, &key).is_err());
            // The unauthenticated form is named as such.
            let mut plain = [0u8; DATAGRAM_LEN];
            c.encode(&mut plain);
            prop_assert_eq!(CookieReply::decode_authenticated(&plain, &key), Err(DecodeError::Unauthenticated(COOKIE_MAGIC)));
        }

        #[test]
        fn decoders_never_panic_on_sealed_96_bytes(
            body in proptest::collection::vec(any::<u8>(), 92),
            magic in prop_oneof![Just(POSE_MAGIC), Just(REQUEST_MAGIC), Just(COOKIE_MAGIC)],
        ) {
            // Past the length, magic and CRC checks: the field checks see
            // arbitrary values. Whatever decodes re-encodes to the same bytes.
            let mut b = [0u8; 96];
            b[..92].copy_from_slice(&body);
            b[..4].copy_from_slice(&magic);
            seal(&mut b);
            let mut again = [0u8; 96];
            if let Ok(t) = PoseTelegram::decode(&b) {
                t.encode(&mut again);
                prop_assert_eq!(again, b);
            }
            if let Ok(r) = SubscriptionRequest::decode(&b) {
                r.encode(&mut again);
                prop_assert_eq!(again, b);
            }
            if let Ok(r) = CookieReply::decode(&b) {
                r.encode(&mut again);
                prop_assert_eq!(again, b);
            }
        }

        #[test]
        fn pose_round_trips_bit_for_bit(t in arb_telegram()) {
            let b = encoded(&t);
            let d = PoseTelegram::decode(&b).unwrap();
            prop_assert_eq!(encoded(&d), b);
            prop_assert_eq!(d.sequence, t.sequence);
            prop_assert_eq!(d.time_unix_ns, t.time_unix_ns);
            prop_assert_eq!(d.mode, t.mode);
            prop_assert_eq!(d.flags, t.flags);
            prop_assert_eq!(d.since_fix_us, t.since_fix_us);
            prop_assert_eq!(d.position_m.map(f64::to_bits), t.position_m.map(f64::to_bits));
        }

        #[test]
        fn any_single_bit_flip_is_caught(t in arb_telegram(), bit in 0usize..(96 * 8)) {
            let mut b = encoded(&t);
            b[bit / 8] ^= 1 << (bit % 8);
            prop_assert!(PoseTelegram::decode(&b).is_err());
        }

        #[test]
        fn request_round_trips(unsub in any::<bool>(), cookie in any::<[u8; 16]>()) {
            let op = if unsub { Op::Unsubscribe } else { Op::Subscribe };
            let r = SubscriptionRequest { op, cookie: Cookie(cookie) };
            let mut b = [0u8; 96];
            r.encode(&mut b);
            prop_assert_eq!(SubscriptionRequest::decode(&b), Ok(r));
            prop_assert!(CookieReply::decode(&b).is_err());
            let c = CookieReply { cookie: Cookie(cookie) };
            c.encode(&mut b);
            prop_assert_eq!(CookieReply::decode(&b), Ok(c));
            prop_assert!(SubscriptionRequest::decode(&b).is_err());
        }

        #[test]
        fn from_state_never_sends_a_non_finite_pose(
            mode in arb_mode(),
            p in any::<[u64; 3]>(),
            v in any::<[u64; 3]>(),
            s in any::<[u64; 3]>(),
            m in any::<[u64; 9]>(),
            angle in -10.0f64..10.0,
            pick in 0u8..5,
        ) {
            let mut st = state(mode);
            // Either arbitrary bits or ordinary numbers with one odd field.
            match pick {
                0 => st.position = Vector3::from(p.map(f64::from_bits)),
                1 => st.velocity = Vector3::from(v.map(f64::from_bits)),
                2 => st.sigma = Vector3::from(s.map(f64::from_bits)),
                3 => st.c_b_n = Matrix3::from_iterator(m.map(f64::from_bits)),
                _ => st.c_b_n = *Rotation3::from_axis_angle(&Vector3::y_axis(), angle).matrix(),
            }
            let t = PoseTelegram::from_state(&st, Flags::default(), 0, 0, st.since_fix_ns);
            if t.mode == Mode::Invalid {
                prop_assert_eq!(t.position_m, [0.0; 3]);
                prop_assert_eq!(t.velocity_mps, [0.0; 3]);
                prop_assert_eq!(t.attitude, [1.0, 0.0, 0.0, 0.0]);
                prop_assert!(t.sigma_m.iter().all(|x| *x == f32::INFINITY));
            } else {
                prop_assert_eq!(t.mode, mode);
                prop_assert!(t.position_m.iter().all(|x| x.is_finite()));
                prop_assert!(t.velocity_mps.iter().all(|x| x.is_finite()));
                prop_assert!(t.sigma_m.iter().all(|x| x.is_finite()));
                prop_assert!(t.attitude.iter().all(|x| x.is_finite()));
                prop_assert!(t.attitude[0] >= 0.0);
            }
            prop_assert_eq!(PoseTelegram::decode(&encoded(&t)), Ok(t));
        }
    }
}
