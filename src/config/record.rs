//! `[record]`: where the daemon records what it fused.

use std::path::{Path, PathBuf};

use super::diagnostics::Checker;
use super::paths::resolve_relative;
use super::raw;

/// `[record]`: where the daemon records what it fused.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordConfig {
    /// Directory for A.csv and T.csv (created if missing; resolved against
    /// the config file's directory when relative).
    pub dir: PathBuf,
    /// `raw = true`: also the devices' bytes as they arrived, as the
    /// captures ahrs.cap and tracker.cap (`docs/golden.md`), which
    /// `trackfuse decode` reads and `simulate --serve --play` plays back.
    pub raw: bool,
}

/// `[record]`: `dir` required and not empty, relative to the config file's
/// directory.
pub(super) fn validate(c: &mut Checker<'_>, r: &raw::Record, path: &Path) -> RecordConfig {
    let dir = r.dir.get_ref().trim();
    if dir.is_empty() {
        c.push(
            r.dir.span(),
            "record.dir",
            "the directory is empty; expected a path".to_string(),
        );
    }
    RecordConfig {
        dir: resolve_relative(path, Path::new(dir)),
        raw: r.raw,
    }
}
