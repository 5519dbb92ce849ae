//! WIT-motion standard protocol (JY901, JY61, WT901, HWT901B, ...): 11-byte
//! packets `0x55 TYPE D0..D7 SUM`, `SUM` the low byte of the sum of the
//! first ten bytes, the data four little-endian `i16`
//! (`docs/protocols.md`, "WIT-motion").
//!
//! Two pure stages, fed with byte slices, allocation-free:
//!
//! - [`WitFramer`] finds packets: it synchronises on `0x55`, checks the
//!   sum, and on a bad one slides by one byte to the next `0x55` (what the
//!   vendor's SDK does; there is no escaping, so a `0x55` inside data can
//!   start a false frame, which the sum then rejects). Work is linear in
//!   the input: each byte is looked at a bounded number of times.
//! - [`WitAssembler`] turns packets into samples. A device sends one burst
//!   of packets of rising type per sample (0x51 acceleration, 0x52 rate,
//!   0x53 angles, 0x59 quaternion, ...); a sample needs an acceleration
//!   and an attitude (angles or quaternion), else it is dropped and
//!   counted. A burst ends at a packet whose type is not above the
//!   previous one (the next burst began), or, once the device's burst has
//!   been seen complete, at its last type, so a sample is not held back
//!   until the next one starts.
//!
//! - [`WitAdapter`] maps a sample to the paper's conventions
//!   (`docs/paper-notes.md`): attitude from the quaternion when the device sends
//!   one, else from the angles; the device's attitude is taken as `C_s^g`
//!   with g = ENU, angles in the Z-Y-X order the datasheets state
//!   (`C_s^g = Rz(yaw) Ry(pitch) Rx(roll)`) and the quaternion rotating
//!   device coordinates into ENU; then the mounting `C_s^b` gives
//!   `C_b^g = C_s^g (C_s^b)^T` and `f^b = C_s^b f^s`, and eq. 7's angles
//!   come from `C_b^g`. Both conventions are marked uncertain in the
//!   protocol notes (no public capture exists); a level device with yaw 0
//!   has x toward East, so a WT901 mounted rfu (its datasheet's axes) has
//!   heading 0 facing North.
//!
//! The daemon, `decode` and the simulated device use it through
//! `crate::device`.

use nalgebra::{Matrix3, Vector3};

use crate::ahrs::{c_s_g_from_quaternion, c_s_g_from_zyx, to_body, to_device, zyx_from_c_s_g};
use trackfuse_core::conventions::quaternion_from_matrix;
use trackfuse_core::samples::AhrsSample;
use trackfuse_core::time::Timestamp;

/// Length of every packet.
pub const PACKET_LEN: usize = 11;
/// First byte of every packet.
pub const HEADER: u8 = 0x55;

pub const TYPE_ACCEL: u8 = 0x51;
pub const TYPE_RATE: u8 = 0x52;
pub const TYPE_ANGLE: u8 = 0x53;
pub const TYPE_QUATERNION: u8 = 0x59;

/// Full scale of the acceleration packet, g (the SDK always decodes with
/// 16 g).
pub const ACCEL_FULL_SCALE_G: f64 = 16.0;
/// Full scale of the rate packet, deg/s.
pub const RATE_FULL_SCALE_DPS: f64 = 2000.0;
/// Full scale of the angle packet, deg.
pub const ANGLE_FULL_SCALE_DEG: f64 = 180.0;

/// One decoded packet.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Packet {
    /// Specific force along the device's x, y, z, g; the temperature raw
    /// value (its scale is model dependent).
    Accel { g: [f64; 3], temperature_raw: i16 },
    /// Rate of turn about x, y, z, deg/s.
    Rate { dps: [f64; 3] },
    /// Roll (about x), pitch (about y), yaw (about z), deg; the firmware
    /// version word.
    Angle {
        roll_deg: f64,
        pitch_deg: f64,
        yaw_deg: f64,
        version: u16,
    },
    /// Unit quaternion, scalar first.
    Quaternion { q: [f64; 4] },
    /// A valid packet of a type that carries no sample data here (time,
    /// magnetometer, pressure, GPS, register read-back).
    Other { kind: u8 },
}

/// What the framer saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct FrameCounters {
    pub bytes: u64,
    /// Packets with a good sum.
    pub packets: u64,
    /// Candidate frames (starting with 0x55) whose sum was wrong.
    pub bad_checksum: u64,
    /// Bytes skipped while looking for a header.
    pub skipped_bytes: u64,
}

/// Finds packets in a byte stream.
#[derive(Debug, Clone)]
pub struct WitFramer {
    buf: [u8; PACKET_LEN],
    len: usize,
    counters: FrameCounters,
}

impl Default for WitFramer {
    fn default() -> Self {
        Self::new()
    }
}

fn i16_at(d: &[u8], i: usize) -> i16 {
    i16::from_le_bytes([d[2 * i], d[2 * i + 1]])
}

/// Decodes the payload of a packet whose sum is good.
pub fn decode_packet(frame: &[u8; PACKET_LEN]) -> Packet {
    let d = &frame[2..10];
    let v = |i: usize| f64::from(i16_at(d, i)) / 32768.0;
    match frame[1] {
        TYPE_ACCEL => Packet::Accel {
            g: [0, 1, 2].map(|i| v(i) * ACCEL_FULL_SCALE_G),
            temperature_raw: i16_at(d, 3),
        },
        TYPE_RATE => Packet::Rate {
            dps: [0, 1, 2].map(|i| v(i) * RATE_FULL_SCALE_DPS),
        },
        TYPE_ANGLE => Packet::Angle {
            roll_deg: v(0) * ANGLE_FULL_SCALE_DEG,
            pitch_deg: v(1) * ANGLE_FULL_SCALE_DEG,
            yaw_deg: v(2) * ANGLE_FULL_SCALE_DEG,
            version: i16_at(d, 3) as u16,
        },
        TYPE_QUATERNION => Packet::Quaternion {
            q: [0, 1, 2, 3].map(v),
        },
        kind => Packet::Other { kind },
    }
}

/// The sum a packet must end with.
pub fn checksum(first_ten: &[u8]) -> u8 {
    first_ten.iter().fold(0u8, |s, &b| s.wrapping_add(b))
}

/// Encodes a packet from its type and four raw values (the simulator's
/// and the tests' side).
pub fn encode_packet(kind: u8, raw: [i16; 4]) -> [u8; PACKET_LEN] {
    let mut p = [0u8; PACKET_LEN];
    p[0] = HEADER;
    p[1] = kind;
    for (i, v) in raw.iter().enumerate() {
        p[2 + 2 * i..4 + 2 * i].copy_from_slice(&v.to_le_bytes());
    }
    p[10] = checksum(&p[..10]);
    p
}

impl WitFramer {
    pub const fn new() -> Self {
        Self {
            buf: [0; PACKET_LEN],
            len: 0,
            counters: FrameCounters {
                bytes: 0,
                packets: 0,
                bad_checksum: 0,
                skipped_bytes: 0,
            },
        }
    }

    pub fn counters(&self) -> &FrameCounters {
        &self.counters
    }

    /// Drops a partial frame (the device went away).
    pub fn reset(&mut self) {
        self.len = 0;
    }

    /// Feeds bytes; `f` gets every packet with a good sum, in order.
    pub fn feed(&mut self, bytes: &[u8], mut f: impl FnMut(Packet)) {
        self.counters.bytes += bytes.len() as u64;
        for &b in bytes {
            if self.len == 0 && b != HEADER {
                self.counters.skipped_bytes += 1;
                continue;
            }
            self.buf[self.len] = b;
            self.len += 1;
            if self.len < PACKET_LEN {
                continue;
            }
            if checksum(&self.buf[..10]) == self.buf[10] {
                self.counters.packets += 1;
                self.len = 0;
                f(decode_packet(&self.buf));
            } else {
                self.counters.bad_checksum += 1;
                self.resync();
            }
        }
    }

    /// After a bad sum: keep what follows the next header inside the
    /// rejected frame (it may be the start of a good one).
    fn resync(&mut self) {
        let next = self.buf[1..]
            .iter()
            .position(|&b| b == HEADER)
            .map(|i| i + 1);
        match next {
            Some(i) => {
                self.counters.skipped_bytes += i as u64;
                self.buf.copy_within(i.., 0);
                self.len = PACKET_LEN - i;
                // The kept bytes may themselves end a complete frame only
                // once more bytes arrive (len < PACKET_LEN here).
            }
            None => {
                self.counters.skipped_bytes += PACKET_LEN as u64;
                self.len = 0;
            }
        }
    }
}

/// One WIT-motion sample in the device's axes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WitSample {
    pub accel_g: [f64; 3],
    pub rate_dps: Option<[f64; 3]>,
    /// Roll, pitch, yaw, deg.
    pub angles_deg: Option<[f64; 3]>,
    /// Scalar first.
    pub quaternion: Option<[f64; 4]>,
}

/// What the assembler did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AssemblyCounters {
    pub samples: u64,
    /// Bursts without an acceleration or without an attitude.
    pub incomplete: u64,
    /// Packets of types that carry nothing for a sample.
    pub other_packets: u64,
}

/// Groups packets into samples.
#[derive(Debug, Clone, Default)]
pub struct WitAssembler {
    last_type: Option<u8>,
    /// The last type of a complete burst, once seen.
    burst_end: Option<u8>,
    accel: Option<[f64; 3]>,
    rate: Option<[f64; 3]>,
    angles: Option<[f64; 3]>,
    quaternion: Option<[f64; 4]>,
    counters: AssemblyCounters,
}

impl WitAssembler {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn counters(&self) -> &AssemblyCounters {
        &self.counters
    }

    /// Feeds one packet; returns a sample when one is complete.
    pub fn push(&mut self, packet: Packet) -> Option<WitSample> {
        let kind = match packet {
            Packet::Accel { .. } => TYPE_ACCEL,
            Packet::Rate { .. } => TYPE_RATE,
            Packet::Angle { .. } => TYPE_ANGLE,
            Packet::Quaternion { .. } => TYPE_QUATERNION,
            Packet::Other { kind } => kind,
        };
        let mut out = None;
        if self.last_type.is_some_and(|t| kind <= t) {
            // A new burst began: the previous one ends here.
            let end = self.last_type;
            out = self.finish();
            if out.is_some() {
                self.burst_end = end;
            }
        }
        match packet {
            Packet::Accel { g, .. } => self.accel = Some(g),
            Packet::Rate { dps } => self.rate = Some(dps),
            Packet::Angle {
                roll_deg,
                pitch_deg,
                yaw_deg,
                ..
            } => self.angles = Some([roll_deg, pitch_deg, yaw_deg]),
            Packet::Quaternion { q } => self.quaternion = Some(q),
            Packet::Other { .. } => self.counters.other_packets += 1,
        }
        self.last_type = Some(kind);
        if out.is_none() && self.burst_end == Some(kind) {
            out = self.finish();
        }
        out
    }

    /// Ends the current burst (end of input, or the device went away).
    pub fn finish(&mut self) -> Option<WitSample> {
        let had_any = self.last_type.is_some();
        let sample = match (
            self.accel,
            self.angles.is_some() || self.quaternion.is_some(),
        ) {
            (Some(accel_g), true) => Some(WitSample {
                accel_g,
                rate_dps: self.rate,
                angles_deg: self.angles,
                quaternion: self.quaternion,
            }),
            _ => None,
        };
        match sample {
            Some(_) => self.counters.samples += 1,
            None if had_any => self.counters.incomplete += 1,
            None => {}
        }
        self.last_type = None;
        self.accel = None;
        self.rate = None;
        self.angles = None;
        self.quaternion = None;
        sample
    }
}

/// The acceleration packet's unit: standard gravity (the datasheets give
/// g without a site value).
pub use crate::ahrs::G0;

/// Maps WIT-motion samples to the engine's [`AhrsSample`] (see the module
/// documentation for the conventions).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WitAdapter {
    c_s_b: Matrix3<f64>,
}

impl WitAdapter {
    pub fn new(c_s_b: Matrix3<f64>) -> Self {
        Self { c_s_b }
    }

    /// The device's attitude `C_s^g` of a sample (the datasheets' Z-Y-X
    /// angles, or the quaternion when the burst has one), or `None` if its
    /// quaternion is degenerate.
    pub fn c_s_g(sample: &WitSample) -> Option<Matrix3<f64>> {
        if let Some(q) = sample.quaternion {
            return c_s_g_from_quaternion(q);
        }
        let [r, p, y] = sample.angles_deg?;
        Some(c_s_g_from_zyx(
            r.to_radians(),
            p.to_radians(),
            y.to_radians(),
        ))
    }

    /// The sample at time `t` in b and eq. 7 angles; `None` without a
    /// usable attitude.
    pub fn to_ahrs(&self, sample: &WitSample, t: Timestamp) -> Option<AhrsSample> {
        let c_s_g = Self::c_s_g(sample)?;
        to_body(
            &c_s_g,
            &(Vector3::from(sample.accel_g) * G0),
            &self.c_s_b,
            t,
        )
    }

    /// What a device mounted with this `C_s^b` sends for a body sample: an
    /// acceleration, an angle and (with `with_quaternion`) a quaternion
    /// packet, in the first 22 or 33 bytes of `out`; returns the length. Values
    /// are rounded to the protocol's resolution and clamped to its range.
    pub fn encode(&self, body: &AhrsSample, with_quaternion: bool, out: &mut [u8; 33]) -> usize {
        let (c_s_g, f_s) = to_device(body, &self.c_s_b);
        let f_s = f_s / G0;
        let raw = |x: f64, full: f64| (x / full * 32768.0).round().clamp(-32768.0, 32767.0) as i16;
        let accel = encode_packet(
            TYPE_ACCEL,
            [
                raw(f_s.x, ACCEL_FULL_SCALE_G),
                raw(f_s.y, ACCEL_FULL_SCALE_G),
                raw(f_s.z, ACCEL_FULL_SCALE_G),
                2500,
            ],
        );
        let [r, p, y] = zyx_from_c_s_g(&c_s_g).map(f64::to_degrees);
        let angle = encode_packet(
            TYPE_ANGLE,
            [
                raw(r, ANGLE_FULL_SCALE_DEG),
                raw(p, ANGLE_FULL_SCALE_DEG),
                raw(y, ANGLE_FULL_SCALE_DEG),
                0,
            ],
        );
        out[..11].copy_from_slice(&accel);
        out[11..22].copy_from_slice(&angle);
        if !with_quaternion {
            return 22;
        }
        let q = quaternion_from_matrix(&c_s_g);
        let quat = encode_packet(TYPE_QUATERNION, [q.w, q.i, q.j, q.k].map(|v| raw(v, 1.0)));
        out[22..33].copy_from_slice(&quat);
        33
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use trackfuse_core::conventions::Euler;

    fn hex(s: &str) -> Vec<u8> {
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    fn packets(bytes: &[u8]) -> (Vec<Packet>, FrameCounters) {
        let mut f = WitFramer::new();
        let mut out = Vec::new();
        f.feed(bytes, |p| out.push(p));
        (out, *f.counters())
    }

    /// The vectors of `tests/data/protocols/test-vectors.json` (synthetic:
    /// built from the documented formulas; no public capture exists).
    #[test]
    fn documented_vectors_decode_exactly() {
        let (p, _) = packets(&hex("55511000f0ff0008c4097a"));
        assert_eq!(
            p,
            [Packet::Accel {
                g: [0.0078125, -0.0078125, 1.0],
                temperature_raw: 2500
            }]
        );
        let (p, _) = packets(&hex("5552000000001000c40984"));
        assert_eq!(
            p,
            [Packet::Rate {
                dps: [0.0, 0.0, 0.9765625]
            }]
        );
        let (p, _) = packets(&hex("5553b6004aff004034122d"));
        assert_eq!(
            p,
            [Packet::Angle {
                roll_deg: 0.999755859375,
                pitch_deg: -0.999755859375,
                yaw_deg: 90.0,
                version: 4660
            }]
        );
        let (p, _) = packets(&hex("5559825a00000000825a66"));
        assert_eq!(
            p,
            [Packet::Quaternion {
                q: [0.70709228515625, 0.0, 0.0, 0.70709228515625]
            }]
        );
        // The corrupted sum is rejected.
        let (p, c) = packets(&hex("5553b6004aff004034122c"));
        assert!(p.is_empty());
        assert_eq!(c.bad_checksum, 1);
    }

    #[test]
    fn encode_round_trips_and_matches_the_vectors() {
        assert_eq!(
            encode_packet(TYPE_ANGLE, [182, -182, 16384, 0x1234]).to_vec(),
            hex("5553b6004aff004034122d")
        );
        assert_eq!(
            encode_packet(TYPE_ACCEL, [16, -16, 2048, 2500]).to_vec(),
            hex("55511000f0ff0008c4097a")
        );
    }

    fn burst(k: i16) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend(encode_packet(TYPE_ACCEL, [k, -k, 2048, 2500]));
        b.extend(encode_packet(TYPE_RATE, [0, 0, k, 2500]));
        b.extend(encode_packet(TYPE_ANGLE, [k, 2 * k, 3 * k, 1]));
        b
    }

    fn samples(bytes: &[u8], chunk: usize) -> (Vec<WitSample>, AssemblyCounters, FrameCounters) {
        let mut f = WitFramer::new();
        let mut a = WitAssembler::new();
        let mut out = Vec::new();
        for c in bytes.chunks(chunk.max(1)) {
            f.feed(c, |p| out.extend(a.push(p)));
        }
        out.extend(a.finish());
        (out, *a.counters(), *f.counters())
    }

    #[test]
    fn bursts_become_samples_without_waiting_for_the_next_burst() {
        let mut stream = Vec::new();
        for k in 0..50 {
            stream.extend(burst(k));
        }
        // Fed burst by burst: after the first complete burst, each sample
        // comes out with its own last packet.
        let mut f = WitFramer::new();
        let mut a = WitAssembler::new();
        let mut per_burst = Vec::new();
        for k in 0..50 {
            let mut n = 0;
            f.feed(&burst(k), |p| n += usize::from(a.push(p).is_some()));
            per_burst.push(n);
        }
        assert_eq!(per_burst[0], 0, "the first burst's end is not known yet");
        assert!(per_burst[2..].iter().all(|&n| n == 1), "{per_burst:?}");
        let (s, c, _) = samples(&stream, 7);
        assert_eq!(s.len(), 50);
        assert_eq!(c.incomplete, 0);
        for (k, s) in s.iter().enumerate() {
            let k = k as f64;
            assert_eq!(s.accel_g[0], k / 32768.0 * 16.0);
            assert_eq!(s.angles_deg.unwrap()[2], 3.0 * k / 32768.0 * 180.0);
            assert_eq!(s.rate_dps.unwrap()[2], k / 32768.0 * 2000.0);
        }
    }

    #[test]
    fn a_burst_without_attitude_is_dropped_and_counted() {
        let mut stream = Vec::new();
        stream.extend(burst(1));
        stream.extend(encode_packet(TYPE_ACCEL, [1, 1, 1, 1]));
        stream.extend(encode_packet(TYPE_RATE, [1, 1, 1, 1]));
        stream.extend(burst(2));
        let (s, c, _) = samples(&stream, 11);
        assert_eq!(s.len(), 2);
        assert_eq!(c.incomplete, 1);
    }

    #[test]
    fn garbage_costs_at_most_the_burst_it_cut() {
        let mut stream = Vec::new();
        for k in 0..20 {
            stream.extend(burst(k));
            if k % 5 == 2 {
                // Garbage with headers and a frame-looking start.
                stream.extend([0x55, 0x53, 0x00, 0x55, 0x55, 0x51, 0xff, 0x10]);
            }
        }
        let (s, c, fc) = samples(&stream, 13);
        // 4 garbage runs, each may cut at most one burst.
        assert!(s.len() >= 16, "{} samples", s.len());
        assert!(fc.bad_checksum > 0);
        assert_eq!(c.samples as usize, s.len());
    }

    /// Decodes what the adapter encoded.
    fn round_trip(adapter: &WitAdapter, body: &AhrsSample, quaternion: bool) -> AhrsSample {
        let mut buf = [0u8; 33];
        let n = adapter.encode(body, quaternion, &mut buf);
        let (s, c, _) = samples(&buf[..n], n);
        assert_eq!((s.len(), c.incomplete), (1, 0));
        adapter.to_ahrs(&s[0], body.t).unwrap()
    }

    #[test]
    fn a_level_device_facing_north_has_heading_zero() {
        // WIT yaw 0, level, mounted rfu: x right = East, y forward = North.
        let a = WitAdapter::new(Matrix3::identity());
        let s = WitSample {
            accel_g: [0.0, 0.0, 1.0],
            rate_dps: None,
            angles_deg: Some([0.0, 0.0, 0.0]),
            quaternion: None,
        };
        let out = a.to_ahrs(&s, Timestamp(0)).unwrap();
        assert!(out.attitude.heading.abs() < 1e-12);
        assert!((out.f_b.z - G0).abs() < 1e-12);
        // Yaw +90 (counter-clockwise seen from above): facing West.
        let s = WitSample {
            angles_deg: Some([0.0, 0.0, 90.0]),
            ..s
        };
        let h = a
            .to_ahrs(&s, Timestamp(0))
            .unwrap()
            .attitude
            .heading
            .to_degrees();
        assert!((h.rem_euclid(360.0) - 270.0).abs() < 1e-9, "{h}");
    }

    #[test]
    fn random_attitudes_map_to_eq_7_for_every_mounting() {
        let mut rng = trackfuse_core::rng::Rng::new(11);
        let mountings = trackfuse_core::mounting::Mounting::PRESETS.map(|(_, m)| m.c_s_b());
        for c_s_b in mountings {
            let adapter = WitAdapter::new(c_s_b);
            for _ in 0..300 {
                let attitude = Euler::from_deg(
                    rng.range(0.0, 360.0),
                    rng.range(-60.0, 60.0),
                    rng.range(-170.0, 170.0),
                );
                let body = AhrsSample {
                    t: Timestamp(0),
                    attitude,
                    f_b: Vector3::new(
                        rng.range(-20.0, 20.0),
                        rng.range(-20.0, 20.0),
                        rng.range(-20.0, 20.0),
                    ),
                };
                for quaternion in [false, true] {
                    let got = round_trip(&adapter, &body, quaternion);
                    let angle = trackfuse_core::conventions::rotation_angle_between(
                        &got.attitude.c_b_g(),
                        &body.attitude.c_b_g(),
                    );
                    // Resolution: 180/32768 deg per angle (0.0055 deg),
                    // 1/32768 per quaternion component.
                    let bound = if quaternion { 0.01 } else { 0.02 };
                    assert!(
                        angle.to_degrees() < bound,
                        "{quaternion}: {} deg",
                        angle.to_degrees()
                    );
                    // 16 g / 32768 per axis: 4.8 mm/s^2.
                    assert!(
                        (got.f_b - body.f_b).amax() < 0.0025 * 1.01,
                        "{:?}",
                        got.f_b - body.f_b
                    );
                }
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]
        #[test]
        fn arbitrary_bytes_never_panic_and_cost_linear_work(
            bytes in proptest::collection::vec(any::<u8>(), 0..4096),
            chunk in 1usize..64,
        ) {
            let (_, _, fc) = samples(&bytes, chunk);
            prop_assert_eq!(fc.bytes, bytes.len() as u64);
            // Every byte is skipped, or part of a good packet, or of a
            // rejected frame: nothing is counted more than the input has.
            prop_assert!(fc.packets * PACKET_LEN as u64 <= fc.bytes);
        }

        #[test]
        fn valid_bursts_spliced_into_garbage_are_recovered(
            garbage in proptest::collection::vec(any::<u8>(), 0..40),
            at in 0usize..10,
        ) {
            let mut stream = Vec::new();
            for k in 0..10i16 {
                stream.extend(burst(k));
                if k as usize == at {
                    stream.extend(&garbage);
                }
            }
            let (s, _, _) = samples(&stream, 5);
            // The garbage may cut into the burst after it (a false header
            // can swallow up to one packet), never more.
            prop_assert!(s.len() >= 8, "{} samples", s.len());
        }
    }
}
