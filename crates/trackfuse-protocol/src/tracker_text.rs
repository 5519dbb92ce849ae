//! The tracker `text` protocol (`docs/protocols.md`,
//! `docs/protocols.md`): one ASCII line per report,
//!
//! ```text
//! t_s,x,y,z[,status][*HH]
//! ```
//!
//! the reflector position in n in the configured unit (`tracker.unit`, mm
//! or m), `t_s` the tracker's clock in seconds, `status` `ok` (the default
//! when left out or empty) or `lost` (beam broken: whatever the coordinate
//! fields hold, empty or stale, is ignored). The optional `*HH` checksum is
//! the AHRS protocol's: the live stream's rules (`docs/udp-output.md`) have both text protocols accept it.

use nalgebra::Vector3;

use super::line::{
    EncodeError, LineError, LineWriter, TextCounters, TextStream, number, split_fields, time,
};
use trackfuse_core::samples::TrackerReport;

/// Decimals the encoder prints coordinates with: 0.1 um in either unit,
/// below a laser tracker's resolution (as `T.csv`).
pub fn tracker_decimals(unit: LengthUnit) -> usize {
    match unit {
        LengthUnit::Millimetre => 4,
        LengthUnit::Metre => 7,
    }
}

/// Units per metre, exact: a decimal value in the unit is divided by it,
/// one rounding, as the `T.csv` reader does (multiplying by 0.001 would
/// round twice).
fn units_per_metre(unit: LengthUnit) -> f64 {
    match unit {
        LengthUnit::Millimetre => 1000.0,
        LengthUnit::Metre => 1.0,
    }
}

/// Streaming decoder of the tracker `text` protocol: bytes in,
/// [`TrackerReport`]s out (position in metres in n, `None` when lost).
/// Damaged lines are counted in [`TextCounters`] and skipped.
#[derive(Debug, Clone)]
pub struct TrackerTextDecoder {
    stream: TextStream,
    unit: LengthUnit,
}

impl TrackerTextDecoder {
    pub fn new(unit: LengthUnit) -> Self {
        Self {
            stream: TextStream::default(),
            unit,
        }
    }

    /// The next report in `input`, consuming what it used; `None` when
    /// `input` is used up (an unfinished line is kept for the next call).
    pub fn next_report(&mut self, input: &mut &[u8]) -> Option<TrackerReport> {
        let unit = self.unit;
        self.stream.next(input, |data| parse_data(data, unit))
    }

    /// Decodes all of `bytes`, calling `f` with each report in order.
    pub fn feed(&mut self, mut bytes: &[u8], mut f: impl FnMut(TrackerReport)) {
        while let Some(r) = self.next_report(&mut bytes) {
            f(r);
        }
    }

    /// The end of a capture file: decodes a last line that has no LF.
    pub fn finish(&mut self) -> Option<TrackerReport> {
        let unit = self.unit;
        self.stream.finish(|data| parse_data(data, unit))
    }

    /// Drops an unfinished line: call it after a reconnect.
    pub fn reset(&mut self) {
        self.stream.reset();
    }

    pub fn counters(&self) -> &TextCounters {
        self.stream.counters()
    }

    /// Bytes examined, copied and parsed so far (linear in the input).
    pub fn work(&self) -> u64 {
        self.stream.work()
    }
}

/// One line's data (checksum already removed, see
/// [`super::line::content`]). `t_s` must always be valid; the coordinates
/// only when the status is `ok`. Status matching ignores ASCII case, as the
/// `T.csv` reader does.
pub fn parse_data(data: &[u8], unit: LengthUnit) -> Result<TrackerReport, LineError> {
    let (f, count) = split_fields::<5>(data)?;
    if count < 4 {
        return Err(LineError::FieldCount);
    }
    let t = time(f[0])?;
    let status = f[4].trim_ascii();
    let lost = if count == 4 || status.is_empty() || status.eq_ignore_ascii_case(b"ok") {
        false
    } else if status.eq_ignore_ascii_case(b"lost") {
        true
    } else {
        return Err(LineError::Status);
    };
    let position = if lost {
        None
    } else {
        let k = units_per_metre(unit);
        Some(Vector3::new(
            number(f[1])? / k,
            number(f[2])? / k,
            number(f[3])? / k,
        ))
    };
    Ok(TrackerReport { t, position })
}

/// Writes `report` as one tracker line, LF-terminated, into `buf` and
/// returns its length: `t_s,x,y,z` (status left at its default `ok`) to
/// 0.1 um in `unit`, or `t_s,,,,lost`; with `with_checksum` an upper-case
/// `*HH`. Allocates nothing; fails on NaN or infinite coordinates and on a
/// line longer than the protocol's limit.
pub fn encode_tracker_line<const N: usize>(
    report: &TrackerReport,
    unit: LengthUnit,
    with_checksum: bool,
    buf: &mut [u8; N],
) -> Result<usize, EncodeError> {
    let mut w = LineWriter::new(buf);
    w.time(report.t)?;
    match report.position {
        Some(p) => {
            let k = units_per_metre(unit);
            for x in [p.x, p.y, p.z] {
                w.field(x * k, tracker_decimals(unit))?;
            }
        }
        None => w.bytes(b",,,,lost")?,
    }
    w.finish(with_checksum)
}

/// `tracker.unit`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LengthUnit {
    Millimetre,
    Metre,
}

impl LengthUnit {
    pub fn as_str(self) -> &'static str {
        match self {
            LengthUnit::Millimetre => "mm",
            LengthUnit::Metre => "m",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "mm" => Some(LengthUnit::Millimetre),
            "m" => Some(LengthUnit::Metre),
            _ => None,
        }
    }

    /// Metres per unit: multiply a value in this unit by it to get metres.
    pub fn metres_per_unit(self) -> f64 {
        match self {
            LengthUnit::Millimetre => 1e-3,
            LengthUnit::Metre => 1.0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::line::MAX_LINE_LEN;
    use proptest::prelude::*;
    use trackfuse_core::time::Timestamp;

    fn decode_all(dec: &mut TrackerTextDecoder, stream: &[u8]) -> Vec<TrackerReport> {
        let mut out = Vec::new();
        dec.feed(stream, |r| out.push(r));
        out
    }

    fn ok(t_ns: i64, p: [f64; 3]) -> TrackerReport {
        TrackerReport {
            t: Timestamp(t_ns),
            position: Some(Vector3::from(p)),
        }
    }

    fn lost(t_ns: i64) -> TrackerReport {
        TrackerReport {
            t: Timestamp(t_ns),
            position: None,
        }
    }

    fn encode(r: &TrackerReport, unit: LengthUnit, with_checksum: bool) -> Vec<u8> {
        let mut buf = [0u8; MAX_LINE_LEN + 1];
        let n = encode_tracker_line(r, unit, with_checksum, &mut buf).unwrap();
        buf[..n].to_vec()
    }

    #[test]
    fn statuses_units_and_lost_lines() {
        let stream = b"# tracker\n\
            1.0,1000,-2500.5,3\n\
            1.1,1000,-2500.5,3,ok\r\n\
            1.2,1000,-2500.5,3,OK\n\
            1.3,1000,-2500.5,3,\n\
            1.4,,,,lost\n\
            1.5,999,stale,,LOST*00\n\
            1.5,999,stale,,LOST\n\
            1.6,1,2,3,gone\n\
            1.7,1,2\n\
            1.8,1,2,3,ok,extra\n\
            ,1,2,3\n\
            1.9,1,2,nan\n";
        let mut dec = TrackerTextDecoder::new(LengthUnit::Millimetre);
        let out = decode_all(&mut dec, stream);
        let p = [1.0, -2.5005, 0.003];
        assert_eq!(
            out,
            vec![
                ok(1_000_000_000, p),
                ok(1_100_000_000, p),
                ok(1_200_000_000, p),
                ok(1_300_000_000, p),
                lost(1_400_000_000),
                lost(1_500_000_000),
            ]
        );
        let c = dec.counters();
        assert_eq!(
            (
                c.comments,
                c.bad_checksum,
                c.bad_status,
                c.wrong_field_count,
                c.bad_number
            ),
            (1, 1, 1, 2, 2)
        );
        assert_eq!((c.decoded, c.lines), (6, 13));

        let mut metres = TrackerTextDecoder::new(LengthUnit::Metre);
        assert_eq!(
            decode_all(&mut metres, b"2,1.5,-2,0.25\n"),
            vec![ok(2_000_000_000, [1.5, -2.0, 0.25])]
        );
    }

    #[test]
    fn millimetres_convert_with_one_rounding() {
        // 0.9 mm: 0.9 / 1000 is the f64 nearest 0.0009, 0.9 * 0.001 is not.
        let mut dec = TrackerTextDecoder::new(LengthUnit::Millimetre);
        let out = decode_all(&mut dec, b"0,0.9,0,0\n");
        assert_eq!(out[0].position.unwrap().x, 0.0009);
        assert_ne!(0.9 * 0.001, 0.0009);
    }

    #[test]
    fn encoder_output() {
        let r = ok(12_345_000_000, [1.0, -2.0000001, 0.5]);
        assert_eq!(
            encode(&r, LengthUnit::Millimetre, false),
            b"12.345,1000.0000,-2000.0001,500.0000\n"
        );
        assert_eq!(
            encode(&r, LengthUnit::Metre, false),
            b"12.345,1.0000000,-2.0000001,0.5000000\n"
        );
        assert_eq!(encode(&lost(0), LengthUnit::Metre, false), b"0.0,,,,lost\n");
        // "0.0,,,,lost": the commas cancel; '0' ^ '.' ^ '0' = 0x2E and
        // 'l' ^ 'o' ^ 's' ^ 't' = 0x04, so 0x2A.
        assert_eq!(
            encode(&lost(0), LengthUnit::Metre, true),
            b"0.0,,,,lost*2A\n"
        );
        let mut buf = [0u8; MAX_LINE_LEN + 1];
        let nan = ok(0, [f64::NAN, 0.0, 0.0]);
        assert_eq!(
            encode_tracker_line(&nan, LengthUnit::Metre, true, &mut buf),
            Err(EncodeError::NotFinite)
        );
        let far = ok(0, [1e250, 0.0, 0.0]);
        assert_eq!(
            encode_tracker_line(&far, LengthUnit::Metre, true, &mut buf),
            Err(EncodeError::TooLong)
        );
    }

    fn same_to_print(a: &TrackerReport, b: &TrackerReport) -> bool {
        a.t == b.t
            && match (a.position, b.position) {
                (Some(p), Some(q)) => (p - q).amax() <= 1e-7,
                (None, None) => true,
                _ => false,
            }
    }

    fn report_strategy() -> impl Strategy<Value = TrackerReport> {
        (
            -4_000_000_000_000_000_000i64..4_000_000_000_000_000_000,
            prop::option::weighted(0.8, prop::array::uniform3(-200.0..200.0f64)),
        )
            .prop_map(|(t, p)| TrackerReport {
                t: Timestamp(t),
                position: p.map(Vector3::from),
            })
    }

    fn unit_strategy() -> impl Strategy<Value = LengthUnit> {
        prop_oneof![Just(LengthUnit::Millimetre), Just(LengthUnit::Metre)]
    }

    fn feed_in_pieces(
        dec: &mut TrackerTextDecoder,
        stream: &[u8],
        cuts: &[usize],
    ) -> Vec<TrackerReport> {
        let mut bounds: Vec<usize> = cuts.iter().map(|&c| c.min(stream.len())).collect();
        bounds.extend([0, stream.len()]);
        bounds.sort_unstable();
        let mut out = Vec::new();
        let mut calls = 0u64;
        for w in bounds.windows(2) {
            let mut input = &stream[w[0]..w[1]];
            loop {
                calls += 1;
                match dec.next_report(&mut input) {
                    Some(r) => out.push(r),
                    None => break,
                }
            }
            assert!(input.is_empty());
        }
        assert!(calls <= out.len() as u64 + bounds.len() as u64);
        out
    }

    proptest! {
        #[test]
        fn round_trips_through_arbitrary_cuts(
            reports in prop::collection::vec(report_strategy(), 1..8),
            unit in unit_strategy(),
            sums in prop::collection::vec(any::<bool>(), 8),
            crlf in any::<bool>(),
            cuts in prop::collection::vec(0usize..800, 0..10),
        ) {
            let mut stream = Vec::new();
            for (r, &sum) in reports.iter().zip(&sums) {
                let mut line = encode(r, unit, sum);
                if crlf {
                    line.insert(line.len() - 1, b'\r');
                }
                stream.extend(line);
            }
            let mut dec = TrackerTextDecoder::new(unit);
            let out = feed_in_pieces(&mut dec, &stream, &cuts);
            prop_assert_eq!(out.len(), reports.len());
            for (a, b) in out.iter().zip(&reports) {
                prop_assert!(same_to_print(a, b), "{:?} vs {:?}", a, b);
            }
            prop_assert_eq!(dec.counters().errors(), 0);
        }

        #[test]
        fn arbitrary_bytes_never_panic_and_cost_is_linear(
            stream in prop::collection::vec(any::<u8>(), 0..2000),
            cuts in prop::collection::vec(0usize..2000, 0..10),
        ) {
            let mut dec = TrackerTextDecoder::new(LengthUnit::Millimetre);
            feed_in_pieces(&mut dec, &stream, &cuts);
            let _ = dec.finish();
            let c = *dec.counters();
            prop_assert_eq!(c.bytes, stream.len() as u64);
            prop_assert!(dec.work() <= 3 * stream.len() as u64 + 1);
            prop_assert_eq!(c.lines, c.decoded + c.comments + c.blank + c.errors());
        }

        #[test]
        fn valid_lines_after_garbage_are_all_recovered(
            items in prop::collection::vec((
                prop::collection::vec(
                    prop_oneof![
                        4 => any::<u8>().prop_filter("no digits", |b| !b.is_ascii_digit()),
                        1 => Just(b'\n'),
                        1 => Just(b','),
                    ],
                    0..400,
                ),
                report_strategy(),
                any::<bool>(),
            ), 1..6),
            cuts in prop::collection::vec(0usize..3000, 0..10),
        ) {
            let mut stream = Vec::new();
            for (garbage, r, sum) in &items {
                stream.extend(garbage);
                stream.push(b'\n');
                stream.extend(encode(r, LengthUnit::Millimetre, *sum));
            }
            let mut whole = TrackerTextDecoder::new(LengthUnit::Millimetre);
            let out = feed_in_pieces(&mut whole, &stream, &[]);
            prop_assert_eq!(out.len(), items.len());
            for (a, (_, b, _)) in out.iter().zip(&items) {
                prop_assert!(same_to_print(a, b));
            }
            let mut cut = TrackerTextDecoder::new(LengthUnit::Millimetre);
            prop_assert_eq!(feed_in_pieces(&mut cut, &stream, &cuts), out);
            prop_assert_eq!(cut.counters(), whole.counters());
        }
    }
}
