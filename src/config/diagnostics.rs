//! Diagnostics: every problem of a file as an [`InputError`] at its line
//! and column. [`Checker`] collects the problems of one validation; the
//! rest turns a toml/serde error into an [`InputError`] at the dotted key it
//! concerns, and counts lines and characters.

use std::net::SocketAddr;
use std::ops::Range;
use std::path::Path;

use nalgebra::Matrix3;
use toml::Spanned;

use super::ranges::KeyRange;
use super::rotation::check_rotation;
use crate::error::{InputError, Location};

/// Collects problems with their locations in one file.
pub(super) struct Checker<'a> {
    path: &'a Path,
    text: &'a str,
    errors: Vec<InputError>,
}

impl<'a> Checker<'a> {
    pub(super) fn new(path: &'a Path, text: &'a str) -> Self {
        Self {
            path,
            text,
            errors: Vec::new(),
        }
    }

    pub(super) fn push(&mut self, span: Range<usize>, field: &str, message: String) {
        let (line, column) = line_column(self.text, span.start);
        self.errors.push(InputError {
            location: Location::new(self.path, line, column),
            field: field.to_string(),
            message,
        });
    }

    /// How many problems have been recorded so far.
    pub(super) fn error_count(&self) -> usize {
        self.errors.len()
    }

    /// Records problems found elsewhere (in a file this one refers to).
    pub(super) fn extend(&mut self, errors: Vec<InputError>) {
        self.errors.extend(errors);
    }

    /// A number key: the default when absent, else checked against its
    /// range (an error names the value as written).
    pub(super) fn real(&mut self, v: &Option<Spanned<f64>>, range: &KeyRange, default: f64) -> f64 {
        match v {
            None => default,
            Some(s) => self.in_range(s, range),
        }
    }

    /// A number that is there, checked against its range; returned as it
    /// is (a config with errors is never returned, so nothing uses it).
    pub(super) fn in_range(&mut self, s: &Spanned<f64>, range: &KeyRange) -> f64 {
        let x = *s.get_ref();
        if !range.bounds.contains(x) {
            self.out_of_range(s.span(), range);
        }
        x
    }

    /// An integer key: the default when absent or out of range (then with
    /// an error).
    pub(super) fn integer(
        &mut self,
        v: &Option<Spanned<i64>>,
        range: &KeyRange,
        default: i64,
    ) -> i64 {
        match v {
            None => default,
            Some(s) => {
                let x = *s.get_ref();
                // Exact: every integer range is far inside 2^53.
                if range.bounds.contains(x as f64) {
                    x
                } else {
                    self.out_of_range(s.span(), range);
                    default
                }
            }
        }
    }

    fn out_of_range(&mut self, span: Range<usize>, range: &KeyRange) {
        // The value as the file has it: `1e-300`, not 300 zeros.
        let written = self.text.get(span.clone()).unwrap_or("the value").trim();
        let message = range.out_of_range(written);
        self.push(span, range.key, message);
    }

    /// A 3x3 proper rotation, projected onto the nearest exact one.
    pub(super) fn rotation(
        &mut self,
        rows: &Spanned<Vec<Vec<f64>>>,
        field: &str,
    ) -> Option<Matrix3<f64>> {
        match check_rotation(rows.get_ref()) {
            Ok(m) => Some(m),
            Err(msg) => {
                self.push(rows.span(), field, msg);
                None
            }
        }
    }

    pub(super) fn socket_addr(&mut self, v: &Spanned<String>, field: &str) -> Option<SocketAddr> {
        match v.get_ref().trim().parse::<SocketAddr>() {
            Ok(a) => Some(a),
            Err(_) => {
                self.push(
                    v.span(),
                    field,
                    format!("{:?} is not a socket address; expected IP:PORT such as \"127.0.0.1:7000\" or \"[::1]:7000\"", v.get_ref()),
                );
                None
            }
        }
    }

    pub(super) fn socket_addrs(
        &mut self,
        v: &Option<Vec<Spanned<String>>>,
        field: &str,
    ) -> Vec<SocketAddr> {
        v.iter()
            .flatten()
            .filter_map(|s| self.socket_addr(s, field))
            .collect()
    }

    /// The value if nothing was wrong, else every error: those in this
    /// file first, in the order of the text (errors found in a file this one
    /// refers to, such as the alignment file, follow).
    pub(super) fn finish<T>(self, value: T) -> Result<T, Vec<InputError>> {
        if self.errors.is_empty() {
            Ok(value)
        } else {
            self.finish_err()
        }
    }

    pub(super) fn finish_err<T>(mut self) -> Result<T, Vec<InputError>> {
        let path = self.path;
        self.errors
            .sort_by_key(|e| (e.location.file != path, e.location.line, e.location.column));
        Err(self.errors)
    }
}

pub(super) fn quoted(names: &[&str]) -> String {
    if names.is_empty() {
        return "none".to_string();
    }
    names
        .iter()
        .map(|n| format!("{n:?}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// An error about a whole file (it could not be read): line 1, column 1.
pub(super) fn file_error(path: &Path, message: String) -> InputError {
    InputError {
        location: Location::new(path, 1, 1),
        field: String::new(),
        message,
    }
}

/// 1-based line and character column of byte offset `pos` in `text`. An
/// offset past the end is the end; one inside a character is that
/// character's.
pub fn line_column(text: &str, pos: usize) -> (usize, usize) {
    let mut pos = pos.min(text.len());
    while !text.is_char_boundary(pos) {
        pos -= 1;
    }
    let before = &text[..pos];
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let line = before.bytes().filter(|&b| b == b'\n').count() + 1;
    (line, before[line_start..].chars().count() + 1)
}

/// Turns a toml/serde error into an [`InputError`] at its span, with the
/// dotted key path found from the span and serde's wording adapted to TOML.
pub(super) fn toml_error(e: &toml::de::Error, text: &str, path: &Path) -> InputError {
    let span = e.span().unwrap_or(0..0);
    let (line, column) = line_column(text, span.start);
    // An empty span is the document itself (a missing top-level key).
    let mut field = if span.is_empty() {
        String::new()
    } else {
        key_path_at(text, span.start).unwrap_or_default()
    };
    let raw_msg = e.message().trim();
    let message = if let Some(rest) = raw_msg.strip_prefix("missing field `") {
        // The span is that of the table missing the key: name the key.
        let key = rest.split('`').next().unwrap_or_default();
        field = if field.is_empty() {
            key.to_string()
        } else {
            format!("{field}.{key}")
        };
        "required key is missing".to_string()
    } else if let Some(rest) = raw_msg.strip_prefix("unknown field `") {
        let expected = rest.split_once(", expected ").map_or("", |(_, x)| x);
        if expected.is_empty() {
            "unknown key".to_string()
        } else {
            format!("unknown key; expected {expected}")
        }
    } else {
        raw_msg
            .replace("expected f64", "expected a number")
            .replace("expected i64", "expected an integer")
            .replace("expected u32", "expected a non-negative integer")
            .replace("expected a sequence", "expected an array")
    };
    InputError {
        location: Location::new(path, line, column),
        field,
        message,
    }
}

/// The dotted key path (`fusion.gate_sigma`, `stations[1].c_g_n`) of the key
/// or value at byte offset `pos`, or of the innermost table whose header is
/// there. `None` if the text does not parse or nothing is there.
fn key_path_at(text: &str, pos: usize) -> Option<String> {
    use toml::de::{DeTable, DeValue};

    fn contains(span: &Range<usize>, pos: usize) -> bool {
        span.contains(&pos) || (span.is_empty() && span.start == pos)
    }

    fn in_value(v: &Spanned<DeValue<'_>>, pos: usize, path: &mut Vec<String>) -> bool {
        match v.get_ref() {
            DeValue::Table(t) => in_table(t, pos, path) || contains(&v.span(), pos),
            DeValue::Array(items) => {
                for (i, item) in items.iter().enumerate() {
                    if let DeValue::Table(t) = item.get_ref() {
                        path.push(format!("[{i}]"));
                        if in_table(t, pos, path) || contains(&item.span(), pos) {
                            return true;
                        }
                        path.pop();
                    }
                }
                contains(&v.span(), pos)
            }
            _ => contains(&v.span(), pos),
        }
    }

    fn in_table(t: &DeTable<'_>, pos: usize, path: &mut Vec<String>) -> bool {
        for (k, v) in t.iter() {
            path.push(k.get_ref().to_string());
            if contains(&k.span(), pos) || in_value(v, pos, path) {
                return true;
            }
            path.pop();
        }
        false
    }

    let doc = DeTable::parse(text).ok()?;
    let mut path = Vec::new();
    if !in_table(doc.get_ref(), pos, &mut path) {
        return None;
    }
    let mut out = String::new();
    for p in path {
        if !out.is_empty() && !p.starts_with('[') {
            out.push('.');
        }
        out.push_str(&p);
    }
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn line_column_counts_characters() {
        assert_eq!(line_column("ab\ncé=x", 6), (2, 3));
        assert_eq!(line_column("", 0), (1, 1));
        assert_eq!(line_column("a\n", 99), (2, 1));
    }

    #[test]
    fn an_offset_inside_a_character_is_that_character() {
        // "é" is two bytes: offset 1 is inside it, offset 5 inside the
        // second line's.
        assert_eq!(line_column("é", 1), (1, 1));
        assert_eq!(line_column("ab\ncé=x", 5), (2, 2));
        assert_eq!(line_column("ab\ncé=x", 6), (2, 3));
        for pos in 0..=10 {
            let _ = line_column("€\n€", pos);
        }
    }
}
