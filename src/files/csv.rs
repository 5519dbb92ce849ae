//! The line machinery shared by every CSV reader: one reused byte buffer,
//! `#` comments and blank lines skipped, LF or CRLF, a required header, and
//! fields split on `,` into a fixed-size array (no allocation per row).
//!
//! Errors carry the file, the 1-based line and the 1-based character column
//! where the offending field starts; columns are only counted when an error
//! is built, so the happy path never walks a line twice.

use std::io::{self, BufRead};
use std::path::{Path, PathBuf};
use trackfuse_protocol::line::{NumberError, parse_finite_f64};

use crate::error::{InputError, Location};
use trackfuse_core::time::{Timestamp, parse_seconds};

/// The longest line a reader takes, in bytes (its line end not counted).
/// A row of any of the formats is under 300 bytes; a longer line is not
/// one (a binary file, `/dev/zero`, a file of one 300 MB line), and reading
/// it whole would take memory without bound.
pub const MAX_LINE_BYTES: usize = 65_536;

/// The accepted range of `t_s`, seconds either side of the epoch (about
/// 126 years: UNIX time to the year 2096). Inside it the difference of any
/// two time stamps, in nanoseconds, fits an `i64` with room to spare, so no
/// arithmetic on time stamps can wrap.
pub const MAX_ABS_T_S: i64 = 4_000_000_000;

/// Reads the data rows of a CSV file with the exact header `columns`.
#[derive(Debug)]
pub(crate) struct CsvReader<R, const N: usize> {
    input: R,
    path: PathBuf,
    columns: &'static [&'static str; N],
    /// Lines that are not whole in the reader's buffer are copied here.
    buf: Vec<u8>,
    /// Whether the current line is read in place, in the reader's own
    /// buffer (the common case: no copy), rather than in `buf`.
    in_place: bool,
    /// Bytes of the reader's buffer to consume before the next line.
    pending_consume: usize,
    /// Byte range of the current line's text (no line ending).
    text: (usize, usize),
    line_no: usize,
    header_done: bool,
    /// Set after an I/O error or the end of the input: nothing more to read.
    done: bool,
}

impl<R: BufRead, const N: usize> CsvReader<R, N> {
    pub(crate) fn new(input: R, path: &Path, columns: &'static [&'static str; N]) -> Self {
        Self {
            input,
            path: path.to_path_buf(),
            columns,
            buf: Vec::with_capacity(256),
            in_place: false,
            pending_consume: 0,
            text: (0, 0),
            line_no: 0,
            header_done: false,
            done: false,
        }
    }

    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    /// The next data row, `None` at the end of the input. An error in one
    /// row does not stop the reader: the next call reads the next line
    /// (after an I/O error, though, it returns `None`).
    pub(crate) fn next_row(&mut self) -> Option<Result<Row<'_, N>, InputError>> {
        if let Err(e) = self.advance()? {
            return Some(Err(e));
        }
        let (start, end) = self.text;
        let bytes = if self.in_place {
            // Still buffered and not consumed: no I/O happens here, and
            // `advance` has just had this very buffer.
            if let Err(e) = self.input.fill_buf() {
                return Some(Err(self.read_error(e)));
            }
            self.input.fill_buf().map_or(&[][..], |b| &b[start..end])
        } else {
            &self.buf[start..end]
        };
        // The one UTF-8 check of a data line.
        let text = match std::str::from_utf8(bytes) {
            Ok(t) => t,
            Err(e) => {
                let column = utf8_error_column(bytes, &e);
                return Some(Err(error_at(
                    &self.path,
                    self.line_no,
                    column,
                    "",
                    UTF8_MESSAGE.to_string(),
                )));
            }
        };
        Some(Row::split(text, &self.path, self.line_no, self.columns))
    }

    fn read_error(&mut self, e: io::Error) -> InputError {
        self.done = true;
        self.error_at(
            self.line_no + 1,
            1,
            "",
            format!("cannot read the file: {e}"),
        )
    }

    /// Reads lines until a data line is in `buf` (checking the header on
    /// the way), an error, or the end.
    fn advance(&mut self) -> Option<Result<(), InputError>> {
        loop {
            if self.pending_consume > 0 {
                self.input.consume(self.pending_consume);
                self.pending_consume = 0;
            }
            if self.done {
                return None;
            }
            // A line that is whole in the reader's buffer is used in place;
            // one that is split across a refill (or has no line end) is
            // copied into `buf`.
            let whole = match self.input.fill_buf() {
                Ok(avail) => memchr::memchr(b'\n', avail).map(|i| i + 1),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Some(Err(self.read_error(e))),
            };
            let len = match whole {
                Some(n) => {
                    self.in_place = true;
                    self.pending_consume = n;
                    n
                }
                None => {
                    self.in_place = false;
                    self.buf.clear();
                    // The line end may follow the longest line allowed.
                    match read_line_limited(&mut self.input, &mut self.buf, MAX_LINE_BYTES + 2) {
                        Ok(Some(n)) => n,
                        Ok(None) => return Some(Err(self.line_too_long())),
                        Err(e) => return Some(Err(self.read_error(e))),
                    }
                }
            };
            if len == 0 {
                self.done = true;
                if !self.header_done {
                    self.header_done = true;
                    let message = format!("no header line; expected `{}`", self.columns.join(","));
                    return Some(Err(self.error_at(1, 1, "", message)));
                }
                return None;
            }
            self.line_no += 1;
            let bytes: &[u8] = if self.in_place {
                match self.input.fill_buf() {
                    Ok(b) => &b[..len],
                    Err(e) => return Some(Err(self.read_error(e))),
                }
            } else {
                &self.buf[..len]
            };
            let mut end = len;
            if end > 0 && bytes[end - 1] == b'\n' {
                end -= 1;
            }
            if end > 0 && bytes[end - 1] == b'\r' {
                end -= 1;
            }
            if end > MAX_LINE_BYTES {
                // Whole in a large buffer, and still too long.
                self.line_no -= 1;
                return Some(Err(self.line_too_long()));
            }
            // A UTF-8 byte order mark (spreadsheets write one) on line 1.
            let start = if self.line_no == 1 && bytes[..end].starts_with(b"\xEF\xBB\xBF") {
                3
            } else {
                0
            };
            // Blank and comment lines, told apart on the bytes: data lines
            // are checked for UTF-8 once, in `next_row`.
            let line = &bytes[start..end];
            match line.iter().position(|b| !b.is_ascii_whitespace()) {
                None => continue,
                Some(i) if line[i] == b'#' => continue,
                Some(_) => {}
            }
            self.text = (start, end);
            if !self.header_done {
                self.header_done = true;
                let result = match std::str::from_utf8(line) {
                    Ok(text) => check_header(text, self.columns, &self.path, self.line_no),
                    Err(e) => {
                        let column = utf8_error_column(line, &e);
                        Err(error_at(
                            &self.path,
                            self.line_no,
                            column,
                            "",
                            UTF8_MESSAGE.to_string(),
                        ))
                    }
                };
                match result {
                    Ok(()) => continue,
                    Err(e) => return Some(Err(e)),
                }
            }
            return Some(Ok(()));
        }
    }

    fn error_at(&self, line: usize, column: usize, field: &str, message: String) -> InputError {
        error_at(&self.path, line, column, field, message)
    }

    /// The next line is longer than [`MAX_LINE_BYTES`]: an error at it,
    /// and the end of reading (what follows is no file of this format).
    fn line_too_long(&mut self) -> InputError {
        self.done = true;
        self.in_place = false;
        self.pending_consume = 0;
        self.line_no += 1;
        let message = format!(
            "line longer than {MAX_LINE_BYTES} bytes: not a row of `{}`; reading stops here",
            self.columns.join(",")
        );
        self.error_at(self.line_no, MAX_LINE_BYTES + 1, "", message)
    }
}

/// Appends the next line of `input` to `buf`, its `\n` included, reading
/// no more than `limit` bytes: `Some(bytes appended)` (0 at the end of the
/// input; a last line without a line end counts), `None` when `limit`
/// bytes came without a line end.
pub(crate) fn read_line_limited<R: BufRead>(
    input: &mut R,
    buf: &mut Vec<u8>,
    limit: usize,
) -> io::Result<Option<usize>> {
    let start = buf.len();
    loop {
        let avail = match input.fill_buf() {
            Ok(b) => b,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        };
        if avail.is_empty() {
            return Ok(Some(buf.len() - start));
        }
        let room = limit - (buf.len() - start);
        let take = avail.len().min(room);
        if let Some(i) = memchr::memchr(b'\n', &avail[..take]) {
            buf.extend_from_slice(&avail[..=i]);
            input.consume(i + 1);
            return Ok(Some(buf.len() - start));
        }
        buf.extend_from_slice(&avail[..take]);
        input.consume(take);
        if buf.len() - start >= limit {
            return Ok(None);
        }
    }
}

fn check_header<const N: usize>(
    text: &str,
    columns: &[&str; N],
    path: &Path,
    line_no: usize,
) -> Result<(), InputError> {
    let expected = columns.join(",");
    let mut pos = 0;
    let mut count = 0;
    for (i, part) in text.split(',').enumerate() {
        let name = part.trim();
        let want = columns.get(i).copied();
        if want != Some(name) {
            let column = char_column(text, pos + leading_space(part));
            let message = if i == 0 && looks_numeric(name) {
                format!("no header line; expected `{expected}` before the first row")
            } else if let Some(want) = want {
                format!(
                    "header column {} is {name:?}; expected {want:?} (the header is `{expected}`)",
                    i + 1
                )
            } else {
                format!("header has more than {N} columns; expected `{expected}`")
            };
            return Err(error_at(path, line_no, column, "header", message));
        }
        pos += part.len() + 1;
        count += 1;
    }
    if count < N {
        let message = format!("header has {count} columns, {N} expected: `{expected}`");
        return Err(error_at(
            path,
            line_no,
            text.chars().count() + 1,
            "header",
            message,
        ));
    }
    Ok(())
}

const UTF8_MESSAGE: &str = "invalid UTF-8; expected text";

/// 1-based character column of the first invalid byte.
fn utf8_error_column(bytes: &[u8], e: &std::str::Utf8Error) -> usize {
    std::str::from_utf8(&bytes[..e.valid_up_to()]).map_or(1, |v| v.chars().count() + 1)
}

fn error_at(path: &Path, line: usize, column: usize, field: &str, message: String) -> InputError {
    InputError {
        location: Location::new(path, line, column),
        field: field.to_string(),
        message,
    }
}

/// Whether a would-be header name is really a number (a file without header).
fn looks_numeric(s: &str) -> bool {
    !s.is_empty() && (s.parse::<f64>().is_ok() || parse_seconds(s).is_ok())
}

/// Bytes of white space before a field's text (0 for a blank field, whose
/// column is then where the field starts).
fn leading_space(part: &str) -> usize {
    let rest = part.trim_start();
    if rest.is_empty() {
        0
    } else {
        part.len() - rest.len()
    }
}

/// 1-based character column of byte offset `pos` in `line`.
pub(crate) fn char_column(line: &str, pos: usize) -> usize {
    line.get(..pos).map_or(pos, |s| s.chars().count()) + 1
}

/// A field value for a message: quoted, and cut short if it is long.
pub(crate) fn show(s: &str) -> String {
    const MAX: usize = 40;
    match s.char_indices().nth(MAX) {
        Some((i, _)) => format!("{:?}...", &s[..i]),
        None => format!("{s:?}"),
    }
}

/// Where a row that was read stands in its file: the line and the 1-based
/// column of each field, for an error found after the row was read (a
/// sample the engine refuses).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RowPlace<const N: usize> {
    pub line: usize,
    pub columns: [usize; N],
}

/// One data line split into its `N` fields (trimmed), with their positions.
#[derive(Debug)]
pub(crate) struct Row<'a, const N: usize> {
    path: &'a Path,
    pub(crate) line_no: usize,
    line: &'a str,
    fields: [&'a str; N],
    /// Byte offset in `line` where each trimmed field starts.
    starts: [usize; N],
    columns: &'static [&'static str; N],
}

impl<'a, const N: usize> Row<'a, N> {
    fn split(
        line: &'a str,
        path: &'a Path,
        line_no: usize,
        columns: &'static [&'static str; N],
    ) -> Result<Self, InputError> {
        let mut fields = [""; N];
        let mut starts = [0; N];
        let mut count = 0;
        let mut pos = 0;
        let mut extra_at = None;
        // Split on the byte: ',' is ASCII, so every piece is valid UTF-8,
        // and a byte search is much cheaper than the char searcher.
        let bytes = line.as_bytes();
        let mut from = 0;
        // Split at the byte: ',' is ASCII, so every cut is a char boundary,
        // and a byte scan is much cheaper than the char searcher.
        let pieces = std::iter::from_fn(|| {
            if from > bytes.len() {
                return None;
            }
            let end = memchr::memchr(b',', &bytes[from..]).map_or(bytes.len(), |i| from + i);
            let piece = &line[from..end];
            from = end + 1;
            Some(piece)
        });
        for part in pieces {
            let lead = leading_space(part);
            if count < N {
                // ASCII blanks only: cheaper than the Unicode trim, and a
                // number never ends in other white space.
                fields[count] = part.trim_ascii();
                starts[count] = pos + lead;
            } else if extra_at.is_none() {
                extra_at = Some(pos + lead);
            }
            count += 1;
            pos += part.len() + 1;
        }
        let row = Self {
            path,
            line_no,
            line,
            fields,
            starts,
            columns,
        };
        if count < N {
            let message = format!(
                "expected {N} fields (`{}`), found {count}",
                columns.join(",")
            );
            let column = line.chars().count() + 1;
            return Err(row.error_with_column(column, columns[count], message));
        }
        if let Some(at) = extra_at {
            let message = format!(
                "expected {N} fields (`{}`), found {count}",
                columns.join(",")
            );
            return Err(row.error_with_column(char_column(line, at), "", message));
        }
        Ok(row)
    }

    /// Where this row is: its line and the column of each field.
    pub(crate) fn place(&self) -> RowPlace<N> {
        RowPlace {
            line: self.line_no,
            // Byte offsets: exact as columns up to the first non-ASCII
            // character, and a row whose fields parse as numbers is ASCII.
            columns: self.starts.map(|b| b + 1),
        }
    }

    /// The trimmed text of field `i`.
    pub(crate) fn str(&self, i: usize) -> &'a str {
        self.fields[i]
    }

    /// An error about field `i`.
    pub(crate) fn error(&self, i: usize, message: String) -> InputError {
        self.error_with_column(
            char_column(self.line, self.starts[i]),
            self.columns[i],
            message,
        )
    }

    fn error_with_column(&self, column: usize, field: &str, message: String) -> InputError {
        InputError {
            location: Location::new(self.path, self.line_no, column),
            field: field.to_string(),
            message,
        }
    }

    /// Field `i` as a finite number.
    pub(crate) fn f64(&self, i: usize) -> Result<f64, InputError> {
        let s = self.fields[i];
        parse_finite_f64(s).map_err(|e| match e {
            NumberError::NotFinite => self.error(i, format!("{} is not a finite number", show(s))),
            NumberError::Empty => self.error(i, "empty; expected a number".to_string()),
            NumberError::NotANumber => self.error(i, format!("{} is not a number", show(s))),
        })
    }

    /// Field `i` as a time stamp (decimal seconds, exact to the
    /// nanosecond) within [`MAX_ABS_T_S`] of the epoch.
    pub(crate) fn time(&self, i: usize) -> Result<Timestamp, InputError> {
        let s = self.fields[i];
        let t = parse_seconds(s).map_err(|e| {
            if s.is_empty() {
                self.error(i, "empty; expected a time in seconds".to_string())
            } else {
                self.error(i, format!("{} is not a time stamp: {e}", show(s)))
            }
        })?;
        check_time_range(t).map_err(|message| self.error(i, format!("{} {message}", show(s))))
    }
}

/// `t` if it is within [`MAX_ABS_T_S`] of the epoch, else the rest of a
/// message ("is outside ...") to follow the value.
pub(crate) fn check_time_range(t: Timestamp) -> Result<Timestamp, String> {
    const MAX_ABS_NS: u64 = MAX_ABS_T_S.unsigned_abs() * 1_000_000_000;
    if t.0.unsigned_abs() <= MAX_ABS_NS {
        Ok(t)
    } else {
        Err(format!(
            "is outside the accepted range of t_s, [-{MAX_ABS_T_S}, {MAX_ABS_T_S}] s (about 126 years either side of the epoch)"
        ))
    }
}

/// Time-order bookkeeping: the last good row's time and line.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct TimeOrder {
    last: Option<(Timestamp, usize)>,
}

impl TimeOrder {
    /// Checks `t` of field `i` against the previous row: strictly later
    /// when `strict`, else not earlier.
    pub(crate) fn check<const N: usize>(
        &self,
        row: &Row<'_, N>,
        i: usize,
        t: Timestamp,
        strict: bool,
    ) -> Result<(), InputError> {
        if let Some((prev, line)) = self.last {
            if strict && t <= prev {
                let message = format!(
                    "{t} is not after the previous time stamp {prev} (line {line}); time stamps must increase strictly"
                );
                return Err(row.error(i, message));
            }
            if t < prev {
                let message = format!(
                    "{t} is before the previous time stamp {prev} (line {line}); rows must be in time order"
                );
                return Err(row.error(i, message));
            }
        }
        Ok(())
    }

    /// Records the time of a row that was read without error.
    pub(crate) fn accept(&mut self, t: Timestamp, line: usize) {
        self.last = Some((t, line));
    }
}

/// Formats numbers for the writers: shortest round-trip form (`zmij`, dtolnay's successor to `ryu`), so
/// the text is exact and the same on every platform; `inf` and `NaN` as
/// `zmij` spells them. The buffer is reused, nothing is allocated.
#[derive(Default)]
pub(crate) struct Numbers(zmij::Buffer);

impl Numbers {
    #[inline]
    pub(crate) fn write(&mut self, out: &mut impl io::Write, x: f64) -> io::Result<()> {
        out.write_all(self.0.format(x).as_bytes())
    }

    /// The text of `x`, borrowed from the reused buffer.
    #[inline]
    pub(crate) fn format(&mut self, x: f64) -> &str {
        self.0.format(x)
    }

    /// `,x` for each `x`.
    #[inline]
    pub(crate) fn write_fields(&mut self, out: &mut impl io::Write, xs: &[f64]) -> io::Result<()> {
        for &x in xs {
            out.write_all(b",")?;
            self.write(out, x)?;
        }
        Ok(())
    }
}

impl std::fmt::Debug for Numbers {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Numbers")
    }
}
