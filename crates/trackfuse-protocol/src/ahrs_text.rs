//! The AHRS `text` protocol (`docs/protocols.md`):
//! one ASCII line per sample,
//!
//! ```text
//! t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z[*HH]
//! ```
//!
//! in the device's own axes s: the eq. 7 angles of `C_s^g` in degrees and
//! the specific force `f^s` in m/s^2, `t_s` the device's clock in seconds.
//! The decoder turns them into the body frame b with the mounting `C_s^b`:
//!
//! ```text
//! C_b^g = C_s^g C_b^s = C_s^g (C_s^b)^T        f^b = C_s^b f^s
//! ```
//!
//! and the encoder (for the simulated device) does the inverse.

use nalgebra::{Matrix3, Vector3};

use super::line::{
    EncodeError, LineError, LineWriter, TextCounters, TextStream, number, split_fields, time,
};
use trackfuse_core::conventions::Euler;
use trackfuse_core::samples::AhrsSample;

/// Fields of an AHRS line.
pub const AHRS_FIELDS: usize = 7;

/// Decimals the encoder prints angles (deg) and forces (m/s^2) with: the
/// resolution of `A.csv` and `trackfuse decode`, far below any AHRS's
/// noise.
pub const AHRS_DECIMALS: usize = 7;

/// Streaming decoder of the AHRS `text` protocol: feed it bytes as they
/// arrive, get [`AhrsSample`]s in b. Damaged lines are counted in
/// [`TextCounters`] and skipped; the next good line decodes.
#[derive(Debug, Clone)]
pub struct AhrsTextDecoder {
    stream: TextStream,
    mounting: DeviceMounting,
}

impl Default for AhrsTextDecoder {
    /// The `text` protocol's default mounting, rfu (the device is b).
    fn default() -> Self {
        Self::new(Matrix3::identity())
    }
}

impl AhrsTextDecoder {
    /// A decoder for a device mounted with `c_s_b` (`v^b = C_s^b v^s`,
    /// a proper rotation, e.g. [`trackfuse_core::mounting::Mounting::c_s_b`]).
    pub fn new(c_s_b: Matrix3<f64>) -> Self {
        Self {
            stream: TextStream::default(),
            mounting: DeviceMounting::new(c_s_b),
        }
    }

    /// The next sample in `input`, consuming what it used; `None` when
    /// `input` is used up (an unfinished line is kept for the next call).
    pub fn next_sample(&mut self, input: &mut &[u8]) -> Option<AhrsSample> {
        let mounting = &self.mounting;
        self.stream
            .next(input, |data| parse_data(data).map(|s| mounting.to_body(&s)))
    }

    /// Decodes all of `bytes`, calling `f` with each sample in order.
    pub fn feed(&mut self, mut bytes: &[u8], mut f: impl FnMut(AhrsSample)) {
        while let Some(s) = self.next_sample(&mut bytes) {
            f(s);
        }
    }

    /// The end of a capture file: decodes a last line that has no LF.
    pub fn finish(&mut self) -> Option<AhrsSample> {
        let mounting = &self.mounting;
        self.stream
            .finish(|data| parse_data(data).map(|s| mounting.to_body(&s)))
    }

    /// Drops an unfinished line: call it when the device was reopened.
    pub fn reset(&mut self) {
        self.stream.reset();
    }

    pub fn counters(&self) -> &TextCounters {
        self.stream.counters()
    }

    /// Bytes examined, copied and parsed so far, a measure of the cost
    /// that grows linearly with the input (the property tests check it).
    pub fn work(&self) -> u64 {
        self.stream.work()
    }
}

/// One line's data (checksum already removed, see
/// [`super::line::content`]) as the device reports it, in its own axes s.
pub fn parse_data(data: &[u8]) -> Result<AhrsSample, LineError> {
    let (f, count) = split_fields::<AHRS_FIELDS>(data)?;
    if count != AHRS_FIELDS {
        return Err(LineError::FieldCount);
    }
    let t = time(f[0])?;
    let attitude = Euler::from_deg(number(f[1])?, number(f[2])?, number(f[3])?);
    let f_b = Vector3::new(number(f[4])?, number(f[5])?, number(f[6])?);
    Ok(AhrsSample { t, attitude, f_b })
}

/// The mounting `C_s^b` and how a sample changes frame with it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DeviceMounting {
    c_s_b: Matrix3<f64>,
    /// Exactly the identity (rfu): samples pass unchanged, so the angles
    /// keep their printed values instead of a trip through a matrix.
    identity: bool,
}

impl DeviceMounting {
    pub fn new(c_s_b: Matrix3<f64>) -> Self {
        Self {
            c_s_b,
            identity: c_s_b == Matrix3::identity(),
        }
    }

    pub fn c_s_b(&self) -> &Matrix3<f64> {
        &self.c_s_b
    }

    /// A device sample (attitude `C_s^g`, force `f^s`) in b:
    /// `C_b^g = C_s^g (C_s^b)^T`, `f^b = C_s^b f^s`. The angles of `C_b^g`
    /// come from [`Euler::from_c_b_g`] (heading and roll in (-180, 180]).
    pub fn to_body(&self, device: &AhrsSample) -> AhrsSample {
        if self.identity {
            return *device;
        }
        let c_b_g = device.attitude.c_b_g() * self.c_s_b.transpose();
        AhrsSample {
            t: device.t,
            attitude: Euler::from_c_b_g(&c_b_g),
            f_b: self.c_s_b * device.f_b,
        }
    }

    /// The inverse of [`to_body`](Self::to_body): what a device mounted so
    /// reports for a body sample, `C_s^g = C_b^g C_s^b`,
    /// `f^s = (C_s^b)^T f^b` (the simulated device's side).
    pub fn to_device(&self, body: &AhrsSample) -> AhrsSample {
        if self.identity {
            return *body;
        }
        let c_s_g = body.attitude.c_b_g() * self.c_s_b;
        AhrsSample {
            t: body.t,
            attitude: Euler::from_c_b_g(&c_s_g),
            f_b: self.c_s_b.transpose() * body.f_b,
        }
    }
}

/// Writes `sample` (already in the device's axes: see
/// [`DeviceMounting::to_device`]) as one AHRS line, LF-terminated, into
/// `buf`, and returns its length. Heading in [0, 360), angles and forces to
/// [`AHRS_DECIMALS`] decimals, `t_s` exact; with `with_checksum` the `*HH`
/// in upper-case hex. Allocates nothing. Fails on NaN or infinite values
/// and on a line longer than the protocol's limit, rather than writing one
/// the decoder would refuse.
pub fn encode_ahrs_line<const N: usize>(
    sample: &AhrsSample,
    with_checksum: bool,
    buf: &mut [u8; N],
) -> Result<usize, EncodeError> {
    let [mut h, p, r] = sample.attitude.to_deg();
    if !(h.is_finite() && p.is_finite() && r.is_finite()) {
        return Err(EncodeError::NotFinite);
    }
    // A heading within half a print step of 360 would print as
    // 360.0000000; keep the printed text in [0, 360) too. The margin, far
    // above the ulp there, keeps the f64 threshold from landing just past
    // the decimal midpoint.
    const WRAP_DEG: f64 = 360.0 - 0.5e-7 - 1e-12;
    if h >= WRAP_DEG {
        h = 0.0;
    }
    let mut w = LineWriter::new(buf);
    w.time(sample.t)?;
    for x in [h, p, r, sample.f_b.x, sample.f_b.y, sample.f_b.z] {
        w.field(x, AHRS_DECIMALS)?;
    }
    w.finish(with_checksum)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::line::{MAX_LINE_LEN, checksum};
    use proptest::prelude::*;
    use trackfuse_core::conventions::rotation_angle_between;
    use trackfuse_core::mounting::Mounting;
    use trackfuse_core::time::Timestamp;

    fn decode_all(dec: &mut AhrsTextDecoder, stream: &[u8]) -> Vec<AhrsSample> {
        let mut out = Vec::new();
        dec.feed(stream, |s| out.push(s));
        out
    }

    fn sample(t_ns: i64, h: f64, p: f64, r: f64, f: [f64; 3]) -> AhrsSample {
        AhrsSample {
            t: Timestamp(t_ns),
            attitude: Euler::from_deg(h, p, r),
            f_b: Vector3::from(f),
        }
    }

    fn encode(s: &AhrsSample, with_checksum: bool) -> Vec<u8> {
        let mut buf = [0u8; MAX_LINE_LEN + 1];
        let n = encode_ahrs_line(s, with_checksum, &mut buf).unwrap();
        buf[..n].to_vec()
    }

    /// The checksum example of `docs/protocols.md`, computed here.
    const DOC_LINE: &str = "1765530000.005,90.0,1.5,-0.25,0.1,0.2,9.80665";
    const DOC_CHECKSUM: &str = "*38";

    #[test]
    fn documented_checksum_example() {
        assert_eq!(
            format!("*{:02X}", checksum(DOC_LINE.as_bytes())),
            DOC_CHECKSUM
        );
        let doc = include_str!("../../../docs/protocols.md");
        let with_sum = format!("{DOC_LINE}{DOC_CHECKSUM}");
        assert!(
            doc.contains(&with_sum),
            "docs/protocols.md lacks {with_sum}"
        );
        let mut dec = AhrsTextDecoder::default();
        let line = format!("{with_sum}\r\n{DOC_LINE}{}\n", DOC_CHECKSUM.to_lowercase());
        let out = decode_all(&mut dec, line.as_bytes());
        assert_eq!(out.len(), 2);
        assert_eq!(out[0], out[1]);
        assert_eq!(
            out[0],
            sample(
                1_765_530_000_005_000_000,
                90.0,
                1.5,
                -0.25,
                [0.1, 0.2, 9.80665]
            )
        );
    }

    #[test]
    fn counts_every_kind_of_bad_line() {
        let stream = b"# AHRS v1\n\
            \n\
            1.0,0,0,0,0,0,9.8*00\n\
            1.0,0,0,0,0,0,9.8*zz\n\
            1.0,0,0,0,0,9.8\n\
            1.0,0,0,0,0,0,9.8,1\n\
            1.0,0,0,0,0,nan,9.8\n\
            1.0,0,inf,0,0,0,9.8\n\
            1.0,0,0,0,0,,9.8\n\
            x1.0,0,0,0,0,0,9.8\n\
            2.0, 10 ,0,0,0,0,9.8 \r\n";
        let mut dec = AhrsTextDecoder::default();
        let mut long = vec![b'7'; 300];
        long.push(b'\n');
        let mut out = decode_all(&mut dec, stream);
        out.extend(decode_all(&mut dec, &long));
        assert_eq!(
            out,
            vec![sample(2_000_000_000, 10.0, 0.0, 0.0, [0.0, 0.0, 9.8])]
        );
        let c = dec.counters();
        assert_eq!(
            (
                c.comments,
                c.blank,
                c.bad_checksum,
                c.wrong_field_count,
                c.bad_number,
                c.oversize
            ),
            (1, 1, 2, 2, 4, 1)
        );
        assert_eq!(
            (c.decoded, c.lines, c.errors(), c.bad_status),
            (1, 12, 9, 0)
        );
        assert_eq!(c.bytes, (stream.len() + long.len()) as u64);
    }

    #[test]
    fn a_last_line_without_lf_decodes_on_finish() {
        let mut dec = AhrsTextDecoder::default();
        assert!(decode_all(&mut dec, b"1.5,0,0,0,0,0,9.8").is_empty());
        assert_eq!(
            dec.finish(),
            Some(sample(1_500_000_000, 0.0, 0.0, 0.0, [0.0, 0.0, 9.8]))
        );
        assert_eq!(dec.finish(), None);
    }

    /// The mounting math with attitudes worked out by hand.
    #[test]
    fn mounting_flu_known_attitude() {
        // Vehicle level, forward (b's y) east: heading 90 deg, and
        // accelerating forward at 1 m/s^2. An flu device has its x
        // forward (east) and y left (north): its own eq. 7 heading, that of
        // its y axis, is 0; it reads f^s = (1, 0, 9.8).
        let flu = Mounting::Flu.c_s_b();
        let mut dec = AhrsTextDecoder::new(flu);
        let out = decode_all(&mut dec, b"3.0,0.0,0.0,0.0,1.0,0.0,9.8\n");
        let expect = sample(3_000_000_000, 90.0, 0.0, 0.0, [0.0, 1.0, 9.8]);
        assert_eq!(out.len(), 1);
        assert!(rotation_angle_between(&out[0].attitude.c_b_g(), &expect.attitude.c_b_g()) < 1e-12);
        assert!((out[0].attitude.heading - 90f64.to_radians()).abs() < 1e-12);
        assert!((out[0].f_b - expect.f_b).norm() < 1e-12);
    }

    #[test]
    fn mounting_frd_known_attitude() {
        // Vehicle level, forward north (heading 0), at rest. An frd device
        // has x forward (north), y right (east), z down: its y axis points
        // east (heading 90) and it is upside down about that axis (roll
        // 180); it reads f^s = (0, 0, -9.8).
        let frd = Mounting::Frd.c_s_b();
        let device = Euler::from_deg(90.0, 0.0, 180.0).c_b_g();
        // Check the hand-worked device attitude: its axes in g (ENU).
        let axes = Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0);
        assert!((device - axes).amax() < 1e-15);
        let mut dec = AhrsTextDecoder::new(frd);
        let out = decode_all(&mut dec, b"3.0,90,0,180,0,0,-9.8\n");
        assert_eq!(out.len(), 1);
        assert!(rotation_angle_between(&out[0].attitude.c_b_g(), &Matrix3::identity()) < 1e-12);
        assert!((out[0].f_b - Vector3::new(0.0, 0.0, 9.8)).norm() < 1e-12);
    }

    #[test]
    fn rfu_passes_the_angles_through() {
        let mut dec = AhrsTextDecoder::new(Mounting::Rfu.c_s_b());
        let out = decode_all(&mut dec, b"0,-10,95,200,1,2,3\n");
        assert_eq!(out, vec![sample(0, -10.0, 95.0, 200.0, [1.0, 2.0, 3.0])]);
    }

    #[test]
    fn encoder_output_and_its_limits() {
        let s = sample(-1_500_000_000, -90.0, 1.0, 2.0, [0.0, -0.5, 9.80665]);
        assert_eq!(
            encode(&s, false),
            b"-1.5,270.0000000,1.0000000,2.0000000,0.0000000,-0.5000000,9.8066500\n"
        );
        let with = encode(&s, true);
        let text = std::str::from_utf8(&with).unwrap();
        let (data, sum) = text.trim_end().split_once('*').unwrap();
        assert_eq!(sum, format!("{:02X}", checksum(data.as_bytes())));
        // Never "360.0000000".
        let near = AhrsSample {
            attitude: Euler::new((360.0f64 - 1e-8).to_radians(), 0.0, 0.0),
            ..s
        };
        assert!(encode(&near, false).starts_with(b"-1.5,0.0000000,"));
        let below = AhrsSample {
            attitude: Euler::new(359.99999994f64.to_radians(), 0.0, 0.0),
            ..s
        };
        assert!(encode(&below, false).starts_with(b"-1.5,359.9999999,"));
        let mut buf = [0u8; MAX_LINE_LEN + 1];
        let huge = AhrsSample {
            f_b: Vector3::new(1e300, 0.0, 0.0),
            ..s
        };
        assert_eq!(
            encode_ahrs_line(&huge, false, &mut buf),
            Err(EncodeError::TooLong)
        );
        let nan = AhrsSample {
            f_b: Vector3::new(f64::NAN, 0.0, 0.0),
            ..s
        };
        assert_eq!(
            encode_ahrs_line(&nan, false, &mut buf),
            Err(EncodeError::NotFinite)
        );
        let mut small = [0u8; 10];
        assert_eq!(
            encode_ahrs_line(&s, false, &mut small),
            Err(EncodeError::TooLong)
        );
    }

    fn angle_diff_deg(a: f64, b: f64) -> f64 {
        let d = (a - b).rem_euclid(360.0);
        d.min(360.0 - d)
    }

    /// Same sample to the printed precision: time exact, angles 1e-7 deg,
    /// forces 1e-7 m/s^2.
    fn same_to_print(a: &AhrsSample, b: &AhrsSample) -> bool {
        let (da, db) = (a.attitude.to_deg(), b.attitude.to_deg());
        a.t == b.t
            && (0..3).all(|i| angle_diff_deg(da[i], db[i]) <= 1e-7)
            && (a.f_b - b.f_b).amax() <= 1e-7
    }

    fn sample_strategy() -> impl Strategy<Value = AhrsSample> {
        (
            -4_000_000_000_000_000_000i64..4_000_000_000_000_000_000,
            -720.0..720.0f64,
            -90.0..90.0f64,
            -180.0..180.0f64,
            prop::array::uniform3(-200.0..200.0f64),
        )
            .prop_map(|(t, h, p, r, f)| sample(t, h, p, r, f))
    }

    /// Garbage that cannot hold a valid line: no digit, so no `t_s`.
    fn digitless_garbage() -> impl Strategy<Value = Vec<u8>> {
        prop::collection::vec(
            prop_oneof![
                4 => any::<u8>().prop_filter("no digits", |b| !b.is_ascii_digit()),
                1 => Just(b'\n'),
                1 => Just(b','),
            ],
            0..400,
        )
    }

    fn feed_in_pieces(dec: &mut AhrsTextDecoder, stream: &[u8], cuts: &[usize]) -> Vec<AhrsSample> {
        let mut bounds: Vec<usize> = cuts.iter().map(|&c| c.min(stream.len())).collect();
        bounds.extend([0, stream.len()]);
        bounds.sort_unstable();
        let mut out = Vec::new();
        let mut calls = 0u64;
        for w in bounds.windows(2) {
            let mut input = &stream[w[0]..w[1]];
            loop {
                calls += 1;
                match dec.next_sample(&mut input) {
                    Some(s) => out.push(s),
                    None => break,
                }
            }
            assert!(input.is_empty());
        }
        // Never loops: one call per sample plus one per piece fed.
        assert!(calls <= out.len() as u64 + bounds.len() as u64);
        out
    }

    proptest! {
        #[test]
        fn round_trips_through_arbitrary_cuts(
            samples in prop::collection::vec(sample_strategy(), 1..8),
            sums in prop::collection::vec(any::<bool>(), 8),
            crlf in any::<bool>(),
            cuts in prop::collection::vec(0usize..1000, 0..10),
        ) {
            let mut stream = Vec::new();
            for (s, &sum) in samples.iter().zip(&sums) {
                let mut line = encode(s, sum);
                if crlf {
                    line.insert(line.len() - 1, b'\r');
                }
                stream.extend(line);
            }
            let mut dec = AhrsTextDecoder::default();
            let out = feed_in_pieces(&mut dec, &stream, &cuts);
            prop_assert_eq!(out.len(), samples.len());
            for (a, b) in out.iter().zip(&samples) {
                prop_assert!(same_to_print(a, b), "{:?} vs {:?}", a, b);
            }
            prop_assert_eq!(dec.counters().errors(), 0);
        }

        #[test]
        fn mounting_round_trips(
            s in sample_strategy(),
            m in (-180.0..180.0f64, -89.0..89.0f64, -180.0..180.0f64),
        ) {
            let mounting = DeviceMounting::new(Euler::from_deg(m.0, m.1, m.2).c_b_g());
            let back = mounting.to_body(&mounting.to_device(&s));
            prop_assert!(rotation_angle_between(&back.attitude.c_b_g(), &s.attitude.c_b_g()) < 1e-9);
            prop_assert!((back.f_b - s.f_b).norm() < 1e-9);
            // And through the text, with the decoder doing the mounting.
            let mut dec = AhrsTextDecoder::new(*mounting.c_s_b());
            let out = decode_all(&mut dec, &encode(&mounting.to_device(&s), true));
            prop_assert_eq!(out.len(), 1);
            prop_assert!(rotation_angle_between(&out[0].attitude.c_b_g(), &s.attitude.c_b_g()) < 1e-8);
            prop_assert!((out[0].f_b - s.f_b).norm() < 1e-6);
        }

        #[test]
        fn arbitrary_bytes_never_panic_and_cost_is_linear(
            stream in prop::collection::vec(any::<u8>(), 0..2000),
            cuts in prop::collection::vec(0usize..2000, 0..10),
        ) {
            let mut dec = AhrsTextDecoder::default();
            feed_in_pieces(&mut dec, &stream, &cuts);
            let _ = dec.finish();
            let c = *dec.counters();
            prop_assert_eq!(c.bytes, stream.len() as u64);
            prop_assert!(dec.work() <= 3 * stream.len() as u64 + 1);
            prop_assert_eq!(c.lines, c.decoded + c.comments + c.blank + c.errors());
        }

        #[test]
        fn valid_lines_after_garbage_are_all_recovered(
            items in prop::collection::vec(
                (digitless_garbage(), sample_strategy(), any::<bool>()), 1..6),
            cuts in prop::collection::vec(0usize..4000, 0..10),
        ) {
            let mut stream = Vec::new();
            for (garbage, s, sum) in &items {
                stream.extend(garbage);
                stream.push(b'\n');
                stream.extend(encode(s, *sum));
            }
            let mut whole = AhrsTextDecoder::default();
            let out = feed_in_pieces(&mut whole, &stream, &[]);
            prop_assert_eq!(out.len(), items.len());
            for (a, (_, b, _)) in out.iter().zip(&items) {
                prop_assert!(same_to_print(a, b));
            }
            // Cut anywhere: the same samples and the same counts.
            let mut cut = AhrsTextDecoder::default();
            prop_assert_eq!(feed_in_pieces(&mut cut, &stream, &cuts), out);
            prop_assert_eq!(cut.counters(), whole.counters());
        }

        #[test]
        fn valid_lines_survive_arbitrary_garbage(
            items in prop::collection::vec(
                (prop::collection::vec(any::<u8>(), 0..400), sample_strategy()), 1..6),
        ) {
            // Random bytes could by chance hold a valid line, so here the
            // claim is only that every valid line comes out, in order.
            let mut stream = Vec::new();
            for (garbage, s) in &items {
                stream.extend(garbage);
                stream.push(b'\n');
                stream.extend(encode(s, true));
            }
            let mut dec = AhrsTextDecoder::default();
            let out = decode_all(&mut dec, &stream);
            let mut rest = out.iter();
            for (_, s) in &items {
                prop_assert!(rest.any(|o| same_to_print(o, s)), "lost {:?}", s);
            }
        }
    }
}
