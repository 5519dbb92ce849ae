//! ASCII line framing shared by the two `text` device protocols
//! (`docs/protocols.md`, "The text protocols"): a streaming line
//! splitter, the optional NMEA-style `*HH` checksum, `#` comments, field
//! splitting and the counters both decoders keep.
//!
//! Bytes arrive from a serial port or a TCP socket in pieces cut anywhere,
//! so the splitter keeps the unfinished line between calls. It holds at most
//! `N` bytes in a fixed array: a device that sends garbage without line ends
//! (a wrong baud rate, a binary protocol on a text port) cannot make it grow;
//! such a line is reported once as [`Piece::Oversize`] and the rest of it is
//! skipped up to the next LF, where decoding resynchronises.

use trackfuse_core::time::{Timestamp, parse_seconds};

/// The longest line content (without its LF or CRLF) the text protocols
/// accept: several times the longest valid line (about 120 bytes), small
/// enough to live on the stack.
pub const MAX_LINE_LEN: usize = 256;

/// What [`LineSplitter::next`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Piece<'a> {
    /// One complete line, without its LF and without one CR before it.
    Line(&'a [u8]),
    /// A line longer than the limit: reported as soon as the limit is
    /// passed, and its remaining bytes up to the next LF are dropped.
    Oversize,
}

/// Splits a byte stream into lines ending in LF (an optional CR before the
/// LF is removed), with a fixed buffer of `N` bytes for a line that spans
/// two reads. Lines whole inside one input slice are returned in place,
/// without a copy.
///
/// The output depends only on the bytes, never on where the stream was cut
/// into slices (a property test checks this).
#[derive(Debug, Clone)]
pub struct LineSplitter<const N: usize = MAX_LINE_LEN> {
    buf: [u8; N],
    /// Bytes of the unfinished line in `buf`.
    len: usize,
    /// `buf` is full and the byte after it was a CR: an LF next ends the
    /// line (the CR was its ending); anything else makes it oversize.
    cr_pending: bool,
    /// Dropping the rest of an oversize line, up to the next LF.
    discarding: bool,
    /// Bytes examined plus bytes copied, for the linear-cost test.
    work: u64,
}

impl<const N: usize> Default for LineSplitter<N> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const N: usize> LineSplitter<N> {
    pub const fn new() -> Self {
        Self {
            buf: [0; N],
            len: 0,
            cr_pending: false,
            discarding: false,
            work: 0,
        }
    }

    /// The next line or oversize report, consuming from `input` what it
    /// used; `None` once `input` is empty (its tail, an unfinished line, is
    /// kept for the next call). Every call either consumes at least one
    /// byte or returns `None`, so `while let Some(p) = s.next(&mut input)`
    /// always terminates.
    pub fn next<'r, 'i: 'r>(&'r mut self, input: &mut &'i [u8]) -> Option<Piece<'r>> {
        loop {
            let data: &'i [u8] = input;
            if data.is_empty() {
                return None;
            }
            let lf = memchr::memchr(b'\n', data);
            let take = lf.unwrap_or(data.len());
            let complete = lf.is_some();
            let consumed = take + usize::from(complete);
            self.work += consumed as u64;
            *input = &data[consumed..];
            let chunk = &data[..take];
            if self.discarding {
                self.discarding = !complete;
                continue;
            }
            if complete && self.len == 0 && !self.cr_pending {
                // The common case: the whole line is in this slice.
                let line = strip_cr(chunk);
                return Some(if line.len() > N {
                    Piece::Oversize
                } else {
                    Piece::Line(line)
                });
            }
            if !self.append(chunk) {
                self.len = 0;
                self.cr_pending = false;
                self.discarding = !complete;
                return Some(Piece::Oversize);
            }
            if complete {
                let n = self.len;
                let cr = self.cr_pending;
                self.len = 0;
                self.cr_pending = false;
                let line = &self.buf[..n];
                return Some(Piece::Line(if cr { line } else { strip_cr(line) }));
            }
        }
    }

    /// Adds `data` (no LF in it) to the unfinished line; `false` when the
    /// line no longer fits.
    fn append(&mut self, data: &[u8]) -> bool {
        if self.cr_pending {
            // Full, and a CR waiting for its LF: any further byte is one
            // too many.
            return data.is_empty();
        }
        let room = N - self.len;
        let n = data.len().min(room);
        self.buf[self.len..self.len + n].copy_from_slice(&data[..n]);
        self.len += n;
        self.work += n as u64;
        match &data[n..] {
            [] => true,
            // One CR past the limit may still be the CR of a CRLF.
            [b'\r'] => {
                self.cr_pending = true;
                true
            }
            _ => false,
        }
    }

    /// The end of the input (the end of a capture file): the unfinished
    /// line, if there is one, as if an LF had followed it. A live stream
    /// should call [`reset`](Self::reset) instead, since a line cut by a
    /// disconnect is not a line.
    pub fn finish(&mut self) -> Option<Piece<'_>> {
        let mut lf: &[u8] = b"\n";
        if self.discarding {
            self.discarding = false;
            return None;
        }
        if self.len == 0 && !self.cr_pending {
            return None;
        }
        self.next(&mut lf)
    }

    /// Drops the unfinished line, e.g. after the device was reopened.
    pub fn reset(&mut self) {
        self.len = 0;
        self.cr_pending = false;
        self.discarding = false;
    }

    /// Bytes of an unfinished line held (0 while skipping an oversize one).
    pub fn pending(&self) -> usize {
        self.len + usize::from(self.cr_pending)
    }

    /// Bytes examined plus bytes copied so far: at most twice the bytes
    /// fed, which is what makes the cost linear in the input (tested).
    pub fn work(&self) -> u64 {
        self.work
    }
}

fn strip_cr(line: &[u8]) -> &[u8] {
    line.strip_suffix(b"\r").unwrap_or(line)
}

/// Why a text line was not decoded (each has its counter in
/// [`TextCounters`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LineError {
    /// `*` not followed by exactly two hex digits at the end of the line,
    /// or a checksum that does not match.
    Checksum,
    /// Too few or too many comma-separated fields.
    FieldCount,
    /// A field that is not a finite number (or `t_s` not a time stamp):
    /// empty, text, non-ASCII bytes, NaN, infinite.
    Number,
    /// A tracker status other than `ok` or `lost`.
    Status,
}

/// A line's content once comments, blanks and the checksum are dealt with.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Content<'a> {
    /// Empty or only ASCII white space (a keep-alive newline).
    Blank,
    /// First non-blank byte `#`.
    Comment,
    /// The data before a verified `*HH`, or the whole line without one.
    Data(&'a [u8]),
}

/// Classifies a line (as [`LineSplitter`] returns it) and checks and strips
/// its optional `*HH` checksum: the XOR of every byte before the `*` (the
/// whole line: these protocols have no `$` start byte to leave out), as
/// two hex digits of either case, ending the line.
pub fn content(line: &[u8]) -> Result<Content<'_>, LineError> {
    match line.iter().position(|b| !b.is_ascii_whitespace()) {
        None => return Ok(Content::Blank),
        Some(i) if line[i] == b'#' => return Ok(Content::Comment),
        Some(_) => {}
    }
    let Some(star) = memchr::memchr(b'*', line) else {
        return Ok(Content::Data(line));
    };
    let (data, tail) = (&line[..star], &line[star + 1..]);
    match tail {
        [h, l] => match (hex_digit(*h), hex_digit(*l)) {
            (Some(h), Some(l)) if h << 4 | l == checksum(data) => Ok(Content::Data(data)),
            _ => Err(LineError::Checksum),
        },
        _ => Err(LineError::Checksum),
    }
}

/// XOR of all bytes: the NMEA checksum.
pub fn checksum(data: &[u8]) -> u8 {
    data.iter().fold(0, |acc, b| acc ^ b)
}

fn hex_digit(b: u8) -> Option<u8> {
    match b {
        b'0'..=b'9' => Some(b - b'0'),
        b'a'..=b'f' => Some(b - b'a' + 10),
        b'A'..=b'F' => Some(b - b'A' + 10),
        _ => None,
    }
}

/// Splits `data` on `,` into at most `M` fields (not trimmed); the number
/// of fields, or [`LineError::FieldCount`] beyond `M`.
pub(crate) fn split_fields<const M: usize>(data: &[u8]) -> Result<([&[u8]; M], usize), LineError> {
    let mut fields: [&[u8]; M] = [&[]; M];
    let mut count = 0;
    for field in data.split(|&b| b == b',') {
        *fields.get_mut(count).ok_or(LineError::FieldCount)? = field;
        count += 1;
    }
    Ok((fields, count))
}

/// A field as a finite number, by the rule of the replay CSV files
/// ([`parse_finite_f64`]) after trimming ASCII blanks.
pub(crate) fn number(field: &[u8]) -> Result<f64, LineError> {
    let text = std::str::from_utf8(field.trim_ascii()).map_err(|_| LineError::Number)?;
    parse_finite_f64(text).map_err(|_| LineError::Number)
}

/// A field as decimal seconds, exact to the nanosecond ([`parse_seconds`]).
pub(crate) fn time(field: &[u8]) -> Result<Timestamp, LineError> {
    let text = std::str::from_utf8(field).map_err(|_| LineError::Number)?;
    parse_seconds(text).map_err(|_| LineError::Number)
}

/// What a text decoder has seen, for the daemon's logs and `decode`'s
/// summary. Every complete line lands in exactly one of `decoded`,
/// `comments`, `blank` or an error counter, so the counters add up to
/// `lines`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct TextCounters {
    /// Bytes consumed.
    pub bytes: u64,
    /// Lines seen, including oversize ones.
    pub lines: u64,
    /// Lines decoded into a sample or report.
    pub decoded: u64,
    /// `#` lines.
    pub comments: u64,
    /// Empty or blank lines.
    pub blank: u64,
    /// Lines longer than the limit ([`MAX_LINE_LEN`]).
    pub oversize: u64,
    /// Malformed or mismatching `*HH`.
    pub bad_checksum: u64,
    /// Wrong number of fields.
    pub wrong_field_count: u64,
    /// Non-numeric, NaN or infinite fields.
    pub bad_number: u64,
    /// Unknown tracker status (always 0 for the AHRS).
    pub bad_status: u64,
}

impl TextCounters {
    /// Lines that were damaged or not understood.
    pub fn errors(&self) -> u64 {
        self.oversize
            + self.bad_checksum
            + self.wrong_field_count
            + self.bad_number
            + self.bad_status
    }

    fn record(&mut self, e: LineError) {
        match e {
            LineError::Checksum => self.bad_checksum += 1,
            LineError::FieldCount => self.wrong_field_count += 1,
            LineError::Number => self.bad_number += 1,
            LineError::Status => self.bad_status += 1,
        }
    }
}

/// The part both decoders share: a splitter, the counters, and the loop
/// that hands data lines to a protocol's parser.
#[derive(Debug, Clone, Default)]
pub(crate) struct TextStream {
    split: LineSplitter,
    counters: TextCounters,
    /// Bytes of the lines classified and parsed, each read a bounded
    /// number of times: with the splitter's work, the cost of decoding.
    parsed: u64,
}

impl TextStream {
    /// The first data line of `input` that `parse` accepts, counting
    /// everything on the way; `None` when `input` is used up.
    pub(crate) fn next<T>(
        &mut self,
        input: &mut &[u8],
        mut parse: impl FnMut(&[u8]) -> Result<T, LineError>,
    ) -> Option<T> {
        loop {
            let before = input.len();
            let piece = self.split.next(input);
            self.counters.bytes += (before - input.len()) as u64;
            if let Some(t) = count_piece(piece?, &mut self.counters, &mut self.parsed, &mut parse) {
                return Some(t);
            }
        }
    }

    /// The end of a capture: the unfinished line decoded as if an LF
    /// followed.
    pub(crate) fn finish<T>(
        &mut self,
        mut parse: impl FnMut(&[u8]) -> Result<T, LineError>,
    ) -> Option<T> {
        let piece = self.split.finish()?;
        count_piece(piece, &mut self.counters, &mut self.parsed, &mut parse)
    }

    pub(crate) fn reset(&mut self) {
        self.split.reset();
    }

    pub(crate) fn counters(&self) -> &TextCounters {
        &self.counters
    }

    pub(crate) fn work(&self) -> u64 {
        self.split.work() + self.parsed
    }
}

fn count_piece<T>(
    piece: Piece<'_>,
    counters: &mut TextCounters,
    parsed: &mut u64,
    parse: &mut impl FnMut(&[u8]) -> Result<T, LineError>,
) -> Option<T> {
    counters.lines += 1;
    let line = match piece {
        Piece::Oversize => {
            counters.oversize += 1;
            return None;
        }
        Piece::Line(line) => line,
    };
    *parsed += line.len() as u64;
    match content(line).and_then(|c| match c {
        Content::Blank => {
            counters.blank += 1;
            Ok(None)
        }
        Content::Comment => {
            counters.comments += 1;
            Ok(None)
        }
        Content::Data(data) => parse(data).map(Some),
    }) {
        Ok(Some(t)) => {
            counters.decoded += 1;
            Some(t)
        }
        Ok(None) => None,
        Err(e) => {
            counters.record(e);
            None
        }
    }
}

/// Why an encoder wrote nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncodeError {
    /// A NaN or infinite value: the decoder would refuse the line.
    NotFinite,
    /// The line would be longer than [`MAX_LINE_LEN`] (values far outside
    /// any device's range) or than the buffer.
    TooLong,
}

impl std::fmt::Display for EncodeError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::NotFinite => "a value is NaN or infinite",
            Self::TooLong => "the line would be longer than the protocol allows",
        })
    }
}

impl std::error::Error for EncodeError {}

/// Builds one line in a caller's fixed buffer: formatting goes through
/// `core::fmt` into the slice, which allocates nothing.
pub(crate) struct LineWriter<'a> {
    buf: &'a mut [u8],
    len: usize,
}

impl<'a> LineWriter<'a> {
    pub(crate) fn new(buf: &'a mut [u8]) -> Self {
        Self { buf, len: 0 }
    }

    pub(crate) fn bytes(&mut self, b: &[u8]) -> Result<(), EncodeError> {
        let end = self.len + b.len();
        self.buf
            .get_mut(self.len..end)
            .ok_or(EncodeError::TooLong)?
            .copy_from_slice(b);
        self.len = end;
        Ok(())
    }

    pub(crate) fn time(&mut self, t: Timestamp) -> Result<(), EncodeError> {
        let mut tmp = [0u8; 32];
        let n = t.format_into(&mut tmp);
        self.bytes(&tmp[..n])
    }

    /// `,x` with `decimals` decimals.
    pub(crate) fn field(&mut self, x: f64, decimals: usize) -> Result<(), EncodeError> {
        use std::io::Write;
        if !x.is_finite() {
            return Err(EncodeError::NotFinite);
        }
        self.bytes(b",")?;
        let mut rest = &mut self.buf[self.len..];
        let room = rest.len();
        write!(rest, "{x:.decimals$}").map_err(|_| EncodeError::TooLong)?;
        self.len += room - rest.len();
        Ok(())
    }

    /// Appends `*HH` when asked and the LF, checking the content limit.
    pub(crate) fn finish(mut self, with_checksum: bool) -> Result<usize, EncodeError> {
        if with_checksum {
            let sum = checksum(&self.buf[..self.len]);
            const HEX: &[u8; 16] = b"0123456789ABCDEF";
            self.bytes(&[b'*', HEX[usize::from(sum >> 4)], HEX[usize::from(sum & 15)]])?;
        }
        if self.len > MAX_LINE_LEN {
            return Err(EncodeError::TooLong);
        }
        self.bytes(b"\n")?;
        Ok(self.len)
    }
}

/// Why a field is not a finite number.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NumberError {
    Empty,
    NotANumber,
    /// `nan`, `inf` or a value beyond the f64 range.
    NotFinite,
}

/// The number rule of every text input, the CSV files and the devices'
/// text protocols alike, so a value reads the same wherever it is written:
/// `str::parse::<f64>` on the already trimmed text (`12`, `-1.5`, `.5`,
/// `1e-3`), and NaN and infinities refused, since no sample or coordinate
/// can be one and they would poison the filter.
#[inline]
pub fn parse_finite_f64(s: &str) -> Result<f64, NumberError> {
    match s.parse::<f64>() {
        Ok(x) if x.is_finite() => Ok(x),
        Ok(_) => Err(NumberError::NotFinite),
        Err(_) if s.is_empty() => Err(NumberError::Empty),
        Err(_) => Err(NumberError::NotANumber),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Every piece of `stream` fed in slices cut at `cuts`, as owned lines
    /// (`None` for oversize), with the finishing piece last.
    fn split_all<const N: usize>(stream: &[u8], cuts: &[usize]) -> (Vec<Option<Vec<u8>>>, u64) {
        let mut s = LineSplitter::<N>::new();
        let mut out = Vec::new();
        let mut bounds: Vec<usize> = cuts.iter().map(|&c| c.min(stream.len())).collect();
        bounds.push(0);
        bounds.push(stream.len());
        bounds.sort_unstable();
        let mut calls = 0u64;
        for w in bounds.windows(2) {
            let mut input = &stream[w[0]..w[1]];
            loop {
                calls += 1;
                let before = input.len();
                match s.next(&mut input) {
                    Some(p) => {
                        assert!(input.len() < before, "a piece must consume input");
                        out.push(match p {
                            Piece::Line(l) => Some(l.to_vec()),
                            Piece::Oversize => None,
                        });
                    }
                    None => break,
                }
            }
        }
        if let Some(p) = s.finish() {
            out.push(match p {
                Piece::Line(l) => Some(l.to_vec()),
                Piece::Oversize => None,
            });
        }
        assert!(s.work() <= 2 * stream.len() as u64 + 1);
        // One call per piece plus one ending call per slice: linear.
        assert!(calls <= out.len() as u64 + bounds.len() as u64);
        (out, calls)
    }

    fn lines(v: &[&[u8]]) -> Vec<Option<Vec<u8>>> {
        v.iter().map(|l| Some(l.to_vec())).collect()
    }

    #[test]
    fn splits_lf_and_crlf_and_keeps_a_lone_cr() {
        let (out, _) = split_all::<16>(b"a,b\r\nc\n\r\nx\ry\n\n", &[]);
        assert_eq!(out, lines(&[b"a,b", b"c", b"", b"x\ry", b""]));
    }

    #[test]
    fn a_line_cut_anywhere_is_reassembled() {
        let stream = b"12.5,1,2,3\r\nnext\n";
        for cut in 0..=stream.len() {
            let (out, _) = split_all::<16>(stream, &[cut]);
            assert_eq!(out, lines(&[b"12.5,1,2,3", b"next"]), "cut at {cut}");
        }
    }

    #[test]
    fn the_limit_is_on_the_content_not_the_ending() {
        // Exactly N bytes fit, with LF or CRLF; N + 1 do not.
        for cut in 0..12 {
            let (out, _) = split_all::<4>(b"abcd\nabcd\r\nabcde\nok\n", &[cut, cut + 3]);
            assert_eq!(
                out,
                vec![
                    Some(b"abcd".to_vec()),
                    Some(b"abcd".to_vec()),
                    None,
                    Some(b"ok".to_vec())
                ],
                "cut at {cut}"
            );
        }
        // A CR past the limit that is not the CR of a CRLF.
        let (out, _) = split_all::<4>(b"abcd\rx\nabcd\r\r\nok\n", &[2, 5]);
        assert_eq!(out, vec![None, None, Some(b"ok".to_vec())]);
    }

    #[test]
    fn garbage_without_newlines_is_reported_once_and_held_in_no_memory() {
        let mut s = LineSplitter::<8>::new();
        let garbage = [0x55u8; 1000];
        let mut oversize = 0;
        for _ in 0..100 {
            let mut input = &garbage[..];
            while let Some(p) = s.next(&mut input) {
                assert_eq!(p, Piece::Oversize);
                oversize += 1;
            }
            assert_eq!(s.pending(), 0);
        }
        assert_eq!(oversize, 1);
        let mut input = &b"tail\nnext\n"[..];
        assert_eq!(s.next(&mut input), Some(Piece::Line(b"next")));
        assert_eq!(s.finish(), None);
    }

    #[test]
    fn finish_and_reset() {
        let mut s = LineSplitter::<8>::new();
        let mut input = &b"a\nbc"[..];
        assert_eq!(s.next(&mut input), Some(Piece::Line(b"a")));
        assert_eq!(s.next(&mut input), None);
        assert_eq!(s.pending(), 2);
        assert_eq!(s.finish(), Some(Piece::Line(b"bc")));
        assert_eq!(s.finish(), None);
        let mut input = &b"half"[..];
        assert_eq!(s.next(&mut input), None);
        s.reset();
        let mut input = &b"whole\n"[..];
        assert_eq!(s.next(&mut input), Some(Piece::Line(b"whole")));
    }

    #[test]
    fn checksum_rules() {
        // XOR of "A,B" = 0x41 ^ 0x2C ^ 0x42 = 0x2F.
        assert_eq!(checksum(b"A,B"), 0x2F);
        assert_eq!(content(b"A,B*2F"), Ok(Content::Data(b"A,B")));
        assert_eq!(content(b"A,B*2f"), Ok(Content::Data(b"A,B")));
        assert_eq!(content(b"A,B"), Ok(Content::Data(b"A,B")));
        for bad in [
            &b"A,B*2E"[..],
            b"A,B*2",
            b"A,B*2F0",
            b"A,B*",
            b"A,B*g0",
            b"A,B*2F ",
        ] {
            assert_eq!(content(bad), Err(LineError::Checksum), "{bad:?}");
        }
        assert_eq!(content(b"  # a comment *00"), Ok(Content::Comment));
        assert_eq!(content(b" \t "), Ok(Content::Blank));
        assert_eq!(content(b""), Ok(Content::Blank));
    }

    #[test]
    fn fields_and_numbers() {
        let (f, n) = split_fields::<3>(b"1, 2 ,").unwrap();
        assert_eq!(n, 3);
        assert_eq!(number(f[1]), Ok(2.0));
        assert_eq!(number(f[2]), Err(LineError::Number));
        assert_eq!(split_fields::<2>(b"1,2,3"), Err(LineError::FieldCount));
        for bad in [
            &b"nan"[..],
            b"inf",
            b"-infinity",
            b"1e999",
            b"0x10",
            b"1,5",
            b"\xff",
        ] {
            assert_eq!(number(bad), Err(LineError::Number), "{bad:?}");
        }
        assert_eq!(number(b" 1e-3 "), Ok(1e-3));
        assert_eq!(time(b" 12.000000001 "), Ok(Timestamp(12_000_000_001)));
        assert_eq!(time(b"nan"), Err(LineError::Number));
    }

    #[test]
    fn line_writer_refuses_what_does_not_fit() {
        let mut buf = [0u8; 8];
        let mut w = LineWriter::new(&mut buf);
        assert_eq!(w.field(1e300, 1), Err(EncodeError::TooLong));
        let mut w = LineWriter::new(&mut buf);
        assert_eq!(w.field(f64::NAN, 1), Err(EncodeError::NotFinite));
        let mut w = LineWriter::new(&mut buf);
        w.field(1.0, 1).unwrap();
        // ',' ^ '1' ^ '.' ^ '0' = 0x2C ^ 0x31 ^ 0x2E ^ 0x30 = 0x03.
        assert_eq!(w.finish(true), Ok(8));
        assert_eq!(&buf, b",1.0*03\n");
    }

    fn stream_strategy() -> impl Strategy<Value = Vec<u8>> {
        // Bytes biased towards line ends, so short and long lines both occur.
        prop::collection::vec(
            prop_oneof![
                4 => any::<u8>(),
                1 => Just(b'\n'),
                1 => Just(b'\r'),
            ],
            0..600,
        )
    }

    proptest! {
        #[test]
        fn output_does_not_depend_on_the_cuts(
            stream in stream_strategy(),
            cuts in prop::collection::vec(0usize..600, 0..12),
        ) {
            let (whole, _) = split_all::<16>(&stream, &[]);
            let (cut, _) = split_all::<16>(&stream, &cuts);
            prop_assert_eq!(&whole, &cut);
            // Byte at a time: the slowest way in.
            let every: Vec<usize> = (0..stream.len()).collect();
            let (bytewise, _) = split_all::<16>(&stream, &every);
            prop_assert_eq!(&whole, &bytewise);
        }

        #[test]
        fn output_matches_a_naive_model(stream in stream_strategy()) {
            let (out, _) = split_all::<16>(&stream, &[]);
            // The model: split on LF, strip one CR, long lines are `None`;
            // the tail counts as a line when non-empty.
            let mut model = Vec::new();
            let mut parts: Vec<&[u8]> = stream.split(|&b| b == b'\n').collect();
            let tail = parts.pop().unwrap_or(&[]);
            for p in parts {
                let l = strip_cr(p);
                model.push((l.len() <= 16).then(|| l.to_vec()));
            }
            if !tail.is_empty() {
                let l = strip_cr(tail);
                // An unterminated long tail is reported; a short one is
                // finished as a line (with its CR, which no LF followed,
                // removed as well).
                model.push((l.len() <= 16).then(|| l.to_vec()));
            }
            prop_assert_eq!(out, model);
        }
    }
}
