//! Errors that reach the command line, and their exit codes.

use std::borrow::Cow;
use std::fmt;
use std::path::{Path, PathBuf};

/// How many problems of one input are listed; the others are counted
/// ("and 299980 more errors"): a file of a million bad rows gets a
/// screenful, not a million lines.
pub const MAX_LISTED_ERRORS: usize = 20;

/// `text` safe to print on a terminal: control characters (C0, DEL, C1)
/// and the bidirectional overrides, which could move the cursor, recolour
/// or clear the screen, or reorder what is shown, are written as escapes
/// (`\u{1b}`, `\n`, `\t`), as Rust's `{:?}` writes them. Every message
/// that can echo what a user wrote (a key, a field, a file name) goes
/// through it.
pub fn escape_controls(text: &str) -> Cow<'_, str> {
    fn unsafe_char(c: char) -> bool {
        c.is_control() || matches!(c, '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}')
    }
    if !text.chars().any(unsafe_char) {
        return Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len() + 8);
    for c in text.chars() {
        if unsafe_char(c) {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    Cow::Owned(out)
}

/// Where in an input file something is wrong (1-based line and column).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Location {
    pub file: PathBuf,
    pub line: usize,
    pub column: usize,
}

impl Location {
    pub fn new(file: &Path, line: usize, column: usize) -> Self {
        Self {
            file: file.to_path_buf(),
            line,
            column,
        }
    }
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let file = self.file.to_string_lossy();
        write!(
            f,
            "{}:{}:{}",
            escape_controls(&file),
            self.line,
            self.column
        )
    }
}

/// The problems of one input, as they are found: the first
/// [`MAX_LISTED_ERRORS`] kept, every one counted, so that a file of a
/// million bad rows costs neither a million messages nor their memory.
#[derive(Debug, Default)]
pub struct ErrorTally {
    kept: Vec<InputError>,
    total: usize,
    first_unkept: Option<Location>,
}

impl ErrorTally {
    pub fn push(&mut self, e: InputError) {
        self.total += 1;
        if self.kept.len() < MAX_LISTED_ERRORS {
            self.kept.push(e);
        } else if self.first_unkept.is_none() {
            self.first_unkept = Some(e.location);
        }
    }

    /// Every problem pushed, kept or not.
    pub fn total(&self) -> usize {
        self.total
    }

    pub fn is_empty(&self) -> bool {
        self.total == 0
    }

    /// The kept problems, then one line for the others:
    /// `FILE:LINE:COL: and 299980 more error(s), not listed (300000 in all; ...)`
    /// at the first of them.
    pub fn into_errors(self) -> Vec<InputError> {
        let mut errors = self.kept;
        if let Some(location) = self.first_unkept {
            errors.push(InputError {
                location,
                field: String::new(),
                message: more_errors(self.total - errors.len(), self.total),
            });
        }
        errors
    }
}

fn more_errors(more: usize, total: usize) -> String {
    format!(
        "and {more} more error(s), not listed ({total} in all; the first {MAX_LISTED_ERRORS} are above)"
    )
}

/// A problem with an input file: `FILE:LINE:COL: FIELD: MESSAGE`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InputError {
    pub location: Location,
    /// The field, column or key concerned (`t_s`, `alignment.c_g_n`, ...).
    pub field: String,
    pub message: String,
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let message = escape_controls(&self.message);
        if self.field.is_empty() {
            write!(f, "{}: {message}", self.location)
        } else {
            let field = escape_controls(&self.field);
            write!(f, "{}: {field}: {message}", self.location)
        }
    }
}

impl std::error::Error for InputError {}

/// What a subcommand can fail with; decides the exit code.
#[derive(Debug, thiserror::Error)]
pub enum CliError {
    /// Bad usage, config or input file: exit code 2. Every error is listed.
    #[error("{}", join_lines(.0))]
    Input(Vec<InputError>),
    /// Bad usage without a file location (a missing option, say): exit 2.
    #[error("{0}")]
    Usage(String),
    /// Anything else at run time: exit code 1.
    #[error(transparent)]
    Runtime(#[from] anyhow::Error),
}

/// One line per error, the first [`MAX_LISTED_ERRORS`] of them, then how
/// many more there are (at the first of those).
fn join_lines(errors: &[InputError]) -> String {
    let mut lines: Vec<String> = errors
        .iter()
        .take(MAX_LISTED_ERRORS)
        .map(|e| e.to_string())
        .collect();
    match errors.get(MAX_LISTED_ERRORS..) {
        // One more is shown as it is (an ErrorTally's closing line is that).
        Some([last]) => lines.push(last.to_string()),
        Some([first_unlisted, ..]) => lines.push(format!(
            "{}: {}",
            first_unlisted.location,
            more_errors(errors.len() - MAX_LISTED_ERRORS, errors.len())
        )),
        _ => {}
    }
    lines.join("\n")
}

impl CliError {
    pub fn exit_code(&self) -> i32 {
        match self {
            CliError::Input(_) | CliError::Usage(_) => 2,
            CliError::Runtime(_) => 1,
        }
    }
}

impl From<InputError> for CliError {
    fn from(e: InputError) -> Self {
        CliError::Input(vec![e])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn error(line: usize, message: &str) -> InputError {
        InputError {
            location: Location::new(Path::new("s.csv"), line, 1),
            field: "f".into(),
            message: message.into(),
        }
    }

    #[test]
    fn control_characters_are_escaped() {
        assert_eq!(escape_controls("plain ñ text"), "plain ñ text");
        assert_eq!(
            escape_controls("\u{1b}[2J\u{7}\u{9b}x\u{202e}\n\t"),
            "\\u{1b}[2J\\u{7}\\u{9b}x\\u{202e}\\n\\t"
        );
        let e = InputError {
            location: Location::new(Path::new("a\u{1b}.toml"), 2, 3),
            field: "fusion.\u{1b}[31m".into(),
            message: "\u{7}".into(),
        };
        assert_eq!(
            e.to_string(),
            "a\\u{1b}.toml:2:3: fusion.\\u{1b}[31m: \\u{7}"
        );
    }

    #[test]
    fn listings_stop_at_20_and_count_the_rest() {
        let mut tally = ErrorTally::default();
        for line in 1..=300_000 {
            tally.push(error(line, "bad"));
        }
        assert_eq!(tally.total(), 300_000);
        let errors = tally.into_errors();
        assert_eq!(errors.len(), MAX_LISTED_ERRORS + 1);
        let text = CliError::Input(errors).to_string();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 21);
        assert_eq!(
            lines[20],
            "s.csv:21:1: and 299980 more error(s), not listed (300000 in all; the first 20 are above)"
        );
        // A plain list of many: the same listing.
        let many: Vec<InputError> = (1..=25).map(|l| error(l, "bad")).collect();
        let text = CliError::Input(many).to_string();
        assert_eq!(text.lines().count(), 21);
        assert!(text.ends_with(
            "s.csv:21:1: and 5 more error(s), not listed (25 in all; the first 20 are above)"
        ));
        // 21 are listed whole.
        let text = CliError::Input((1..=21).map(|l| error(l, "bad")).collect()).to_string();
        assert_eq!(text.lines().count(), 21);
        assert!(!text.contains("more error"));
    }
}
