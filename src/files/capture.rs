//! Device captures: the bytes a device sent, as the daemon's reads
//! returned them, with the time of each read (`[record] raw = true`).
//!
//! A capture is what a field engineer sends with a bug report, what
//! `trackfuse decode` turns into replay rows, what `trackfuse simulate
//! --serve --play` plays back over a pseudo-terminal and TCP, and what the
//! golden replay suite is made of (`docs/golden.md`). It is text, so that
//! a diff of two captures reads:
//!
//! ```text
//! # trackfuse capture 1
//! # source ahrs
//! # protocol xsens-mtdata2
//! # recorded by trackfuse 0.1.0 ...        (any further `#` lines)
//! 1765552800.012345678 open
//! 1765552800.014823101 data fa ff 36 ...
//! 1765552801.5 close
//! ```
//!
//! Times are the daemon's stamps (CLOCK_MONOTONIC as UNIX seconds, to the
//! nanosecond, the same clock as its A.csv and T.csv), non-decreasing.
//! `open` is a device opened or a connection made, `close` one gone;
//! `data` carries the bytes of one read as two-digit hex separated by
//! single spaces (a read longer than [`MAX_DATA_PER_RECORD`] is split into
//! records of the same time).

use std::io::{self, BufRead, Write};
use std::path::Path;

use super::csv::{MAX_LINE_BYTES, check_time_range, read_line_limited};
use crate::error::{InputError, Location};
use trackfuse_core::time::{Timestamp, parse_seconds};

/// The first line of every capture.
pub const CAPTURE_MAGIC: &str = "# trackfuse capture 1";

/// Bytes in one `data` record at most (longer reads are split).
pub const MAX_DATA_PER_RECORD: usize = 256;

/// The largest capture [`read_capture`] takes, bytes: it is read whole
/// into memory (about its own size). An hour of a 400 Hz Xsens device is
/// about 250 MB; a larger recording is split, or decoded as a stream of
/// raw bytes.
pub const MAX_CAPTURE_BYTES: u64 = 1 << 30;

/// Which device a capture is of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CaptureSource {
    Ahrs,
    Tracker,
}

impl CaptureSource {
    pub fn as_str(self) -> &'static str {
        match self {
            CaptureSource::Ahrs => "ahrs",
            CaptureSource::Tracker => "tracker",
        }
    }

    /// The file name the daemon records it under.
    pub fn file_name(self) -> &'static str {
        match self {
            CaptureSource::Ahrs => "ahrs.cap",
            CaptureSource::Tracker => "tracker.cap",
        }
    }
}

/// What happened at a record's time.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CaptureEvent {
    /// The device was opened, or the connection made.
    Open,
    /// The device went away, or the connection was lost.
    Close,
    /// One read's bytes.
    Data(Vec<u8>),
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CaptureRecord {
    pub t: Timestamp,
    pub event: CaptureEvent,
}

/// A whole capture, read into memory (captures are for offline use; the
/// daemon only ever writes them).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Capture {
    pub source: CaptureSource,
    /// The protocol's config name (`xsens-mtdata2`, `emscon`, ...).
    pub protocol: String,
    /// The other `#` lines of the header, without the `# `.
    pub comments: Vec<String>,
    pub records: Vec<CaptureRecord>,
}

impl Capture {
    /// The time of the first record.
    pub fn start(&self) -> Option<Timestamp> {
        self.records.first().map(|r| r.t)
    }

    /// The bytes of every `data` record, concatenated.
    pub fn bytes(&self) -> Vec<u8> {
        self.records
            .iter()
            .filter_map(|r| match &r.event {
                CaptureEvent::Data(b) => Some(b.as_slice()),
                _ => None,
            })
            .flatten()
            .copied()
            .collect()
    }
}

/// Whether `head` (the first bytes of a file) starts a capture.
pub fn is_capture(head: &[u8]) -> bool {
    head.starts_with(CAPTURE_MAGIC.as_bytes())
}

/// Writes a capture. Nothing is allocated per record: the line is built in
/// a buffer made once.
#[derive(Debug)]
pub struct CaptureWriter<W: Write> {
    out: W,
    line: Vec<u8>,
}

impl<W: Write> CaptureWriter<W> {
    /// Writes the header: the magic line, source, protocol, then each of
    /// `comments` as a `#` line.
    pub fn new(
        mut out: W,
        source: CaptureSource,
        protocol: &str,
        comments: &[&str],
    ) -> io::Result<Self> {
        writeln!(out, "{CAPTURE_MAGIC}")?;
        writeln!(out, "# source {}", source.as_str())?;
        writeln!(out, "# protocol {protocol}")?;
        for c in comments {
            for line in c.lines() {
                writeln!(out, "# {line}")?;
            }
        }
        Ok(Self {
            out,
            line: Vec::with_capacity(32 + 3 * MAX_DATA_PER_RECORD),
        })
    }

    pub fn open(&mut self, t: Timestamp) -> io::Result<()> {
        self.event(t, b"open")
    }

    pub fn close(&mut self, t: Timestamp) -> io::Result<()> {
        self.event(t, b"close")
    }

    fn event(&mut self, t: Timestamp, name: &[u8]) -> io::Result<()> {
        self.start_line(t);
        self.line.extend_from_slice(name);
        self.line.push(b'\n');
        self.out.write_all(&self.line)
    }

    /// One read's bytes (split into records of [`MAX_DATA_PER_RECORD`]).
    pub fn data(&mut self, t: Timestamp, bytes: &[u8]) -> io::Result<()> {
        const HEX: &[u8; 16] = b"0123456789abcdef";
        for chunk in bytes.chunks(MAX_DATA_PER_RECORD) {
            self.start_line(t);
            self.line.extend_from_slice(b"data");
            for &b in chunk {
                self.line.extend_from_slice(&[
                    b' ',
                    HEX[usize::from(b >> 4)],
                    HEX[usize::from(b & 15)],
                ]);
            }
            self.line.push(b'\n');
            self.out.write_all(&self.line)?;
        }
        Ok(())
    }

    fn start_line(&mut self, t: Timestamp) {
        let mut buf = [0u8; 32];
        let n = t.format_into(&mut buf);
        self.line.clear();
        self.line.extend_from_slice(&buf[..n]);
        self.line.push(b' ');
    }

    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    pub fn into_inner(self) -> W {
        self.out
    }
}

/// Reads a whole capture; `file` names it in errors
/// (`ahrs.cap:12:22: data: "zz" is not a hex byte`). Reading stops at the
/// first error: a capture is a recording, and a damaged one should be
/// looked at, not half-used.
pub fn read_capture(mut input: impl BufRead, file: &Path) -> Result<Capture, InputError> {
    let mut header = Header::default();
    let mut records: Vec<CaptureRecord> = Vec::new();
    let mut buf = Vec::with_capacity(32 + 3 * MAX_DATA_PER_RECORD);
    let mut size: u64 = 0;
    for n in 1.. {
        let Some(line) = next_line(&mut input, &mut buf, &mut size, n, file)? else {
            break;
        };
        if n == 1 {
            if line != CAPTURE_MAGIC {
                return Err(error_at(
                    file,
                    1,
                    1,
                    "",
                    format!(
                        "not a trackfuse capture: expected {CAPTURE_MAGIC:?} as the first line"
                    ),
                ));
            }
            continue;
        }
        if let Some(comment) = line.strip_prefix('#') {
            // Only the header's `#` lines count; later ones are skipped.
            if records.is_empty() {
                header.note(comment, n, file)?;
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let record = parse_record(line, n, records.last().map(|r| r.t), file)?;
        records.push(record);
    }
    header.finish(records, file)
}

fn error_at(file: &Path, line: usize, column: usize, field: &str, message: String) -> InputError {
    InputError {
        location: Location::new(file, line, column),
        field: field.to_string(),
        message,
    }
}

/// Line `n` of the capture into `buf`, without its line end; `None` at
/// the end. Line by line, each bounded, the whole (`size` so far) bounded:
/// `/dev/zero` or a 300 MB line is an error, not memory without end.
fn next_line<'b>(
    input: &mut impl BufRead,
    buf: &'b mut Vec<u8>,
    size: &mut u64,
    n: usize,
    file: &Path,
) -> Result<Option<&'b str>, InputError> {
    let err = |column: usize, message: String| error_at(file, n, column, "", message);
    let too_long = || {
        err(
            MAX_LINE_BYTES + 1,
            format!("line longer than {MAX_LINE_BYTES} bytes: not a capture record"),
        )
    };
    buf.clear();
    let len = match read_line_limited(input, buf, MAX_LINE_BYTES + 2) {
        Ok(Some(0)) => return Ok(None),
        Ok(Some(len)) => len,
        Ok(None) => return Err(too_long()),
        Err(e) => return Err(err(1, format!("cannot read: {e}"))),
    };
    *size += len as u64;
    if *size > MAX_CAPTURE_BYTES {
        return Err(err(
            1,
            format!(
                "the capture is larger than {MAX_CAPTURE_BYTES} bytes (1 GiB), the most read into memory; split it, or decode its bytes as a raw stream"
            ),
        ));
    }
    let line =
        std::str::from_utf8(buf).map_err(|_| err(1, "invalid UTF-8; expected text".to_string()))?;
    let line = line.strip_suffix('\n').unwrap_or(line);
    let line = line.strip_suffix('\r').unwrap_or(line);
    if line.len() > MAX_LINE_BYTES {
        return Err(too_long());
    }
    Ok(Some(line))
}

/// The header's `#` lines after the magic one: the first `source` and
/// `protocol` lines, and every other line as a comment.
#[derive(Default)]
struct Header {
    source: Option<CaptureSource>,
    protocol: Option<String>,
    comments: Vec<String>,
}

impl Header {
    /// Takes the text after the `#` of line `n`.
    fn note(&mut self, comment: &str, n: usize, file: &Path) -> Result<(), InputError> {
        let comment = comment.strip_prefix(' ').unwrap_or(comment);
        if self.source.is_none()
            && let Some(s) = comment.strip_prefix("source ")
        {
            self.source = Some(match s.trim() {
                "ahrs" => CaptureSource::Ahrs,
                "tracker" => CaptureSource::Tracker,
                other => {
                    return Err(error_at(
                        file,
                        n,
                        10,
                        "source",
                        format!("{other:?}: expected ahrs or tracker"),
                    ));
                }
            });
        } else if self.protocol.is_none()
            && let Some(p) = comment.strip_prefix("protocol ")
        {
            self.protocol = Some(p.trim().to_string());
        } else {
            self.comments.push(comment.to_string());
        }
        Ok(())
    }

    /// The capture of these records; an error if a `source` or `protocol`
    /// line is missing.
    fn finish(self, records: Vec<CaptureRecord>, file: &Path) -> Result<Capture, InputError> {
        let source = self
            .source
            .ok_or_else(|| error_at(file, 2, 1, "source", "no `# source` line".to_string()))?;
        let protocol = self
            .protocol
            .ok_or_else(|| error_at(file, 3, 1, "protocol", "no `# protocol` line".to_string()))?;
        Ok(Capture {
            source,
            protocol,
            comments: self.comments,
            records,
        })
    }
}

/// Record line `n`: its time (not before `prev`, the record above's) and
/// event.
fn parse_record(
    line: &str,
    n: usize,
    prev: Option<Timestamp>,
    file: &Path,
) -> Result<CaptureRecord, InputError> {
    let err =
        |column: usize, field: &str, message: String| error_at(file, n, column, field, message);
    let (t_text, rest) = line.split_once(' ').unwrap_or((line, ""));
    let t = parse_seconds(t_text)
        .map_err(|e| format!("{t_text:?}: {e}"))
        .and_then(|t| check_time_range(t).map_err(|e| format!("{t_text} {e}")))
        .map_err(|message| err(1, "t_s", message))?;
    if let Some(prev) = prev
        && t < prev
    {
        return Err(err(
            1,
            "t_s",
            format!("{t_text} is before the record above ({prev})"),
        ));
    }
    let kind_col = t_text.len() + 2;
    let (kind, hex) = rest.split_once(' ').unwrap_or((rest, ""));
    let event = match kind {
        "open" | "close" if !hex.trim().is_empty() => {
            return Err(err(
                kind_col + kind.len() + 1,
                kind,
                "unexpected text after the event".to_string(),
            ));
        }
        "open" => CaptureEvent::Open,
        "close" => CaptureEvent::Close,
        "data" => CaptureEvent::Data(parse_hex(hex, kind_col + kind.len() + 1, &err)?),
        other => {
            return Err(err(
                kind_col,
                "event",
                format!("{other:?}: expected open, close or data"),
            ));
        }
    };
    Ok(CaptureRecord { t, event })
}

/// The bytes of a `data` record: two-digit hex separated by single
/// spaces, the first at column `col`.
fn parse_hex(
    hex: &str,
    mut col: usize,
    err: &impl Fn(usize, &str, String) -> InputError,
) -> Result<Vec<u8>, InputError> {
    let mut bytes = Vec::with_capacity(hex.len() / 3 + 1);
    for byte in hex.split(' ') {
        let ok = byte.len() == 2 && byte.bytes().all(|c| c.is_ascii_hexdigit());
        let value = ok.then(|| u8::from_str_radix(byte, 16).ok()).flatten();
        match value {
            Some(v) => bytes.push(v),
            None => return Err(err(col, "data", format!("{byte:?} is not a hex byte"))),
        }
        col += byte.len() + 1;
    }
    Ok(bytes)
}

/// Reads the capture at `path`.
pub fn read_capture_file(path: &Path) -> Result<Capture, InputError> {
    let file = std::fs::File::open(path).map_err(|e| InputError {
        location: Location::new(path, 0, 0),
        field: String::new(),
        message: format!("cannot open: {e}"),
    })?;
    read_capture(io::BufReader::new(file), path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use std::io::Cursor;

    fn write(records: &[CaptureRecord]) -> String {
        let mut w = CaptureWriter::new(
            Vec::new(),
            CaptureSource::Tracker,
            "emscon",
            &["recorded by a test", "second line"],
        )
        .unwrap();
        for r in records {
            match &r.event {
                CaptureEvent::Open => w.open(r.t).unwrap(),
                CaptureEvent::Close => w.close(r.t).unwrap(),
                CaptureEvent::Data(b) => w.data(r.t, b).unwrap(),
            }
        }
        String::from_utf8(w.into_inner()).unwrap()
    }

    fn read(text: &str) -> Result<Capture, InputError> {
        read_capture(Cursor::new(text.as_bytes()), Path::new("t.cap"))
    }

    fn error(text: &str) -> String {
        read(text).unwrap_err().to_string()
    }

    #[test]
    fn a_capture_reads_back_as_written() {
        let records = vec![
            CaptureRecord {
                t: Timestamp(1_765_552_800_012_345_678),
                event: CaptureEvent::Open,
            },
            CaptureRecord {
                t: Timestamp(1_765_552_800_014_823_101),
                event: CaptureEvent::Data(vec![0xfa, 0xff, 0x36, 0x00, 0x0a]),
            },
            CaptureRecord {
                t: Timestamp(1_765_552_801_500_000_000),
                event: CaptureEvent::Close,
            },
        ];
        let text = write(&records);
        assert_eq!(
            text,
            "# trackfuse capture 1\n# source tracker\n# protocol emscon\n\
             # recorded by a test\n# second line\n\
             1765552800.012345678 open\n1765552800.014823101 data fa ff 36 00 0a\n\
             1765552801.5 close\n"
        );
        let c = read(&text).unwrap();
        assert_eq!(c.source, CaptureSource::Tracker);
        assert_eq!(c.protocol, "emscon");
        assert_eq!(c.comments, ["recorded by a test", "second line"]);
        assert_eq!(c.records, records);
        assert_eq!(c.bytes(), [0xfa, 0xff, 0x36, 0x00, 0x0a]);
        assert!(is_capture(text.as_bytes()));
        assert!(!is_capture(b"\xfa\xff\x36"));
    }

    #[test]
    fn a_long_read_is_split_into_records_of_the_same_time() {
        let bytes: Vec<u8> = (0..=255u8).cycle().take(600).collect();
        let text = write(&[CaptureRecord {
            t: Timestamp(5_000_000_000),
            event: CaptureEvent::Data(bytes.clone()),
        }]);
        let c = read(&text).unwrap();
        assert_eq!(c.records.len(), 3);
        assert!(c.records.iter().all(|r| r.t == Timestamp(5_000_000_000)));
        assert_eq!(c.bytes(), bytes);
    }

    const HEAD: &str = "# trackfuse capture 1\n# source ahrs\n# protocol text\n";

    /// A record without end (300 MB from a repeating byte source) is an
    /// error at its line after 64 KiB, not memory without end; a time
    /// stamp beyond the range of `t_s` is an error at its line.
    #[test]
    fn an_endless_record_and_a_time_beyond_the_range_are_errors() {
        use std::io::Read as _;
        let head = Cursor::new(format!("{HEAD}1.0 data "));
        let endless = io::BufReader::new(head.chain(io::repeat(b'a').take(300_000_000)));
        let e = read_capture(endless, Path::new("ahrs.cap")).unwrap_err();
        assert_eq!(
            e.to_string(),
            "ahrs.cap:4:65537: line longer than 65536 bytes: not a capture record"
        );
        assert_eq!(
            error(&format!("{HEAD}9000000000.5 open\n")),
            "t.cap:4:1: t_s: 9000000000.5 is outside the accepted range of t_s, [-4000000000, 4000000000] s (about 126 years either side of the epoch)"
        );
    }

    #[test]
    fn errors_name_the_line_the_column_and_the_field() {
        assert_eq!(
            error("fa ff\n"),
            "t.cap:1:1: not a trackfuse capture: expected \"# trackfuse capture 1\" as the first line"
        );
        assert_eq!(
            error(&format!("{HEAD}1.0 data 0a 0g\n")),
            "t.cap:4:13: data: \"0g\" is not a hex byte"
        );
        assert_eq!(
            error(&format!("{HEAD}1.0 data 0a  0b\n")),
            "t.cap:4:13: data: \"\" is not a hex byte"
        );
        assert_eq!(
            error(&format!("{HEAD}x.5 open\n")),
            format!(
                "t.cap:4:1: t_s: \"x.5\": {}",
                parse_seconds("x.5").unwrap_err()
            )
        );
        assert_eq!(
            error(&format!("{HEAD}2.0 open\n1.0 close\n")),
            "t.cap:5:1: t_s: 1.0 is before the record above (2.0)"
        );
        assert_eq!(
            error(&format!("{HEAD}1.0 shut\n")),
            "t.cap:4:5: event: \"shut\": expected open, close or data"
        );
        assert_eq!(
            error(&format!("{HEAD}1.0 open 0a\n")),
            "t.cap:4:10: open: unexpected text after the event"
        );
        assert_eq!(
            error("# trackfuse capture 1\n# source gps\n"),
            "t.cap:2:10: source: \"gps\": expected ahrs or tracker"
        );
        assert_eq!(
            error("# trackfuse capture 1\n# protocol text\n"),
            "t.cap:2:1: source: no `# source` line"
        );
    }

    proptest! {
        #[test]
        fn any_reads_round_trip(
            reads in proptest::collection::vec(
                (0i64..1_000_000_000, proptest::collection::vec(any::<u8>(), 0..700), 0u8..4),
                0..20
            )
        ) {
            let mut t = 1_700_000_000_000_000_000i64;
            let mut records = Vec::new();
            for (dt, bytes, kind) in reads {
                t += dt;
                let event = match kind {
                    0 => CaptureEvent::Open,
                    1 => CaptureEvent::Close,
                    _ => CaptureEvent::Data(bytes),
                };
                records.push(CaptureRecord { t: Timestamp(t), event });
            }
            let c = read(&write(&records)).unwrap();
            let expected: Vec<u8> = records
                .iter()
                .filter_map(|r| match &r.event {
                    CaptureEvent::Data(b) => Some(b.clone()),
                    _ => None,
                })
                .flatten()
                .collect();
            prop_assert_eq!(c.bytes(), expected);
            // Open and close records keep their times and order.
            let events = |rs: &[CaptureRecord]| -> Vec<(i64, bool)> {
                rs.iter()
                    .filter(|r| !matches!(r.event, CaptureEvent::Data(_)))
                    .map(|r| (r.t.0, r.event == CaptureEvent::Open))
                    .collect()
            };
            prop_assert_eq!(events(&c.records), events(&records));
        }
    }
}
