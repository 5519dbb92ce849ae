//! The Prometheus text exposition format (version 0.0.4), both ways: the
//! writer the metrics are rendered with (`# HELP`, `# TYPE`, then
//! `name{labels} value`, with the format's escapes) and the parser
//! `trackfuse status` and the tests read a scrape back with.

use std::fmt::Write as _;

/// The content type of the text exposition format.
pub const CONTENT_TYPE: &str = "text/plain; version=0.0.4; charset=utf-8";

/// Writes the text format: `# HELP`, `# TYPE`, then `name{labels} value`.
#[derive(Default)]
pub(super) struct Exposition {
    out: String,
}

impl Exposition {
    pub(super) fn family(&mut self, name: &str, kind: &str, help: &str) {
        // HELP text escapes backslash and newline only.
        let help = help.replace('\\', "\\\\").replace('\n', "\\n");
        let _ = writeln!(self.out, "# HELP {name} {help}\n# TYPE {name} {kind}");
    }

    fn labels(&mut self, name: &str, labels: &[(&str, &str)]) {
        self.out.push_str(name);
        if labels.is_empty() {
            return;
        }
        self.out.push('{');
        for (i, (k, v)) in labels.iter().enumerate() {
            if i > 0 {
                self.out.push(',');
            }
            let _ = write!(self.out, "{k}=\"");
            for c in v.chars() {
                match c {
                    '\\' => self.out.push_str("\\\\"),
                    '"' => self.out.push_str("\\\""),
                    '\n' => self.out.push_str("\\n"),
                    c => self.out.push(c),
                }
            }
            self.out.push('"');
        }
        self.out.push('}');
    }

    pub(super) fn sample(&mut self, name: &str, labels: &[(&str, &str)], value: f64) {
        self.labels(name, labels);
        self.out.push(' ');
        push_value(&mut self.out, value);
        self.out.push('\n');
    }

    /// A counter as an exact integer (an f64 would round beyond 2^53).
    pub(super) fn counter(&mut self, name: &str, labels: &[(&str, &str)], value: u64) {
        self.labels(name, labels);
        let _ = writeln!(self.out, " {value}");
    }

    /// The text written.
    pub(super) fn into_text(self) -> String {
        self.out
    }
}

/// A value as the format spells it: `NaN`, `+Inf`, `-Inf`, or a number
/// that parses back to the same f64.
fn push_value(out: &mut String, v: f64) {
    if v.is_nan() {
        out.push_str("NaN");
    } else if v == f64::INFINITY {
        out.push_str("+Inf");
    } else if v == f64::NEG_INFINITY {
        out.push_str("-Inf");
    } else {
        let _ = write!(out, "{v}");
    }
}

/// One sample of an exposition: `name{labels} value`.
#[derive(Debug, Clone, PartialEq)]
pub struct Sample {
    pub name: String,
    pub labels: Vec<(String, String)>,
    pub value: f64,
}

impl Sample {
    pub fn label(&self, key: &str) -> Option<&str> {
        self.labels
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }
}

/// Parses the samples of a text exposition (comments and blank lines
/// skipped; an optional time stamp after the value ignored); the error
/// names the line.
pub fn parse_exposition(text: &str) -> Result<Vec<Sample>, String> {
    let mut samples = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim_end();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let bad = |why: &str| format!("line {}: {why}: {line:?}", i + 1);
        let name_end = line
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_' || c == ':'))
            .unwrap_or(line.len());
        let name = &line[..name_end];
        if name.is_empty() || name.starts_with(|c: char| c.is_ascii_digit()) {
            return Err(bad("no metric name"));
        }
        let mut rest = &line[name_end..];
        let mut labels = Vec::new();
        if let Some(body) = rest.strip_prefix('{') {
            let mut chars = body.char_indices();
            let mut key = String::new();
            let end;
            loop {
                let Some((j, c)) = chars.next() else {
                    return Err(bad("unterminated labels"));
                };
                match c {
                    '}' if key.trim().is_empty() => {
                        end = j + 1;
                        break;
                    }
                    ',' if key.trim().is_empty() => {}
                    '=' => {
                        if chars.next().map(|(_, c)| c) != Some('"') {
                            return Err(bad("a label value must be quoted"));
                        }
                        let mut value = String::new();
                        loop {
                            match chars.next() {
                                Some((_, '"')) => break,
                                Some((_, '\\')) => match chars.next() {
                                    Some((_, 'n')) => value.push('\n'),
                                    Some((_, c)) => value.push(c),
                                    None => return Err(bad("unterminated label value")),
                                },
                                Some((_, c)) => value.push(c),
                                None => return Err(bad("unterminated label value")),
                            }
                        }
                        labels.push((key.trim().to_string(), value));
                        key.clear();
                    }
                    c => key.push(c),
                }
            }
            rest = &body[end..];
        }
        let value_text = rest
            .split_whitespace()
            .next()
            .ok_or_else(|| bad("no value"))?;
        let value = match value_text {
            "+Inf" | "Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            "NaN" => f64::NAN,
            v => v
                .parse::<f64>()
                .map_err(|_| bad("the value is not a number"))?,
        };
        samples.push(Sample {
            name: name.to_string(),
            labels,
            value,
        });
    }
    Ok(samples)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_values_are_escaped_and_parse_back() {
        let mut x = Exposition::default();
        x.family("a", "gauge", "h");
        x.sample("a", &[("k", "q\"b\\n\nz"), ("j", "")], -1.5e-7);
        x.sample("a", &[], f64::NEG_INFINITY);
        let s = parse_exposition(&x.out).unwrap();
        assert_eq!(
            s[0].labels,
            [
                ("k".into(), "q\"b\\n\nz".into()),
                ("j".into(), String::new())
            ]
        );
        assert_eq!(s[0].value, -1.5e-7);
        assert_eq!(s[1].value, f64::NEG_INFINITY);
        assert!(parse_exposition("a{k=v} 1").is_err());
        assert!(parse_exposition("a{k=\"v\" 1").is_err());
        assert!(parse_exposition("a 1x").is_err());
        assert!(parse_exposition("{k=\"v\"} 1").is_err());
    }
}
