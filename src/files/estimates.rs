//! The filter's estimates in a recording: a comment line of `T.csv`.
//!
//! ```text
//! # trackfuse estimates: time_offset_ms=+8.123456 time_offset_sigma_ms=0.012345 heading_error_deg=+0.8312 heading_sigma_deg=0.0211 accel_noise_ug_per_rthz=104.20
//! ```
//!
//! The daemon writes one before the header (where its engine started) and
//! another every [`RECORD_INTERVAL_S`] seconds among the rows; readers that
//! do not know the line skip it like any comment. `trackfuse replay` starts
//! the time offset from the line before the first row, so that a replay of
//! a recording starts from the estimate the daemon had. The offset is
//! relative to the file's time stamps (the daemon's, which already had
//! `tracker.latency_ms` subtracted). Keys the reader does not know are
//! ignored; the two offset keys are required.

use std::fmt::Write as _;
use std::io::{BufRead, Read as _};
use std::path::Path;

use crate::config::STANDARD_GRAVITY;
use crate::error::{InputError, Location};
use trackfuse_core::engine::Estimates;

/// One microgravity, m/s^2.
const MICRO_G: f64 = 1e-6 * STANDARD_GRAVITY;

/// What starts the line.
pub const PREFIX: &str = "# trackfuse estimates:";

/// The daemon writes a line this often, s.
pub const RECORD_INTERVAL_S: f64 = 10.0;

/// Lines read at most for the line before the first row (a provenance
/// line, the estimates, the header, a few more comments).
const MAX_LEADING_LINES: usize = 64;

/// The time offset a recording holds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordedOffset {
    pub offset_s: f64,
    pub sigma_s: f64,
    /// 1-based line of the file it was read from.
    pub line: usize,
}

/// The line for `e` (without a line end).
pub fn format_line(e: &Estimates) -> String {
    let mut s = String::with_capacity(180);
    let _ = write!(
        s,
        "{PREFIX} time_offset_ms={:+.6} time_offset_sigma_ms={:.6} heading_error_deg={:+.4} heading_sigma_deg={:.4} accel_noise_ug_per_rthz={:.2}",
        e.time_offset_s * 1e3,
        e.time_offset_sigma_s * 1e3,
        e.heading_error_rad.to_degrees(),
        e.heading_sigma_rad.to_degrees(),
        e.accel_noise_density / MICRO_G,
    );
    s
}

/// The offset in one line that starts with [`PREFIX`]; `Err` says what is
/// wrong with it.
pub fn parse_line(line: &str) -> Result<(f64, f64), String> {
    let rest = line
        .trim()
        .strip_prefix(PREFIX)
        .ok_or_else(|| format!("expected a line starting {PREFIX:?}"))?;
    let mut offset = None;
    let mut sigma = None;
    for field in rest.split_whitespace() {
        let Some((key, value)) = field.split_once('=') else {
            return Err(format!("{field:?} is not key=value"));
        };
        let slot = match key {
            "time_offset_ms" => &mut offset,
            "time_offset_sigma_ms" => &mut sigma,
            _ => continue,
        };
        let x: f64 = value
            .parse()
            .ok()
            .filter(|x: &f64| x.is_finite())
            .ok_or_else(|| format!("{key}: {value:?} is not a finite number"))?;
        *slot = Some(x * 1e-3);
    }
    match (offset, sigma) {
        (Some(o), Some(s)) if s >= 0.0 && o.abs() <= 1.0 && s <= 1.0 => Ok((o, s)),
        (Some(_), Some(_)) => Err(
            "time_offset_ms beyond +-1000 or time_offset_sigma_ms outside [0, 1000]".to_string(),
        ),
        _ => Err("expected time_offset_ms=... and time_offset_sigma_ms=...".to_string()),
    }
}

/// The estimates line before the first row of `path` (a `T.csv`), if it
/// has one. Reads only the leading comment and header lines.
pub fn leading_offset(path: &Path) -> Result<Option<RecordedOffset>, InputError> {
    let error = |line: usize, message: String| InputError {
        location: Location::new(path, line, 1),
        field: "estimates".to_string(),
        message,
    };
    let file = std::fs::File::open(path).map_err(|e| error(0, format!("cannot open: {e}")))?;
    let mut reader = std::io::BufReader::new(file);
    let mut buf = Vec::new();
    for line_no in 1..=MAX_LEADING_LINES {
        buf.clear();
        let n = (&mut reader)
            .take(crate::files::MAX_LINE_BYTES as u64 + 1)
            .read_until(b'\n', &mut buf)
            .map_err(|e| error(line_no, format!("cannot read: {e}")))?;
        if n == 0 {
            return Ok(None);
        }
        let text = String::from_utf8_lossy(&buf);
        let trimmed = text.trim();
        if trimmed.starts_with(PREFIX) {
            let (offset_s, sigma_s) = parse_line(trimmed).map_err(|m| error(line_no, m))?;
            return Ok(Some(RecordedOffset {
                offset_s,
                sigma_s,
                line: line_no,
            }));
        }
        let is_header = trimmed.trim_start_matches('\u{feff}').starts_with("t_s");
        if !(trimmed.is_empty() || trimmed.starts_with('#') || is_header) {
            // The first row: no line before it.
            return Ok(None);
        }
    }
    Ok(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn estimates() -> Estimates {
        Estimates {
            time_offset_s: 0.008_123_456,
            time_offset_sigma_s: 0.000_012_345,
            time_offset_estimated: true,
            heading_error_rad: 0.8312f64.to_radians(),
            heading_sigma_rad: 0.0211f64.to_radians(),
            tilt_rad: [0.0; 2],
            tilt_sigma_rad: [0.0; 2],
            bias_mps2: Vector3::zeros(),
            bias_sigma_mps2: Vector3::zeros(),
            accel_noise_density: 104.2 * MICRO_G,
            accel_noise_configured: 100.0 * MICRO_G,
            accel_noise_probes: 3,
        }
    }

    #[test]
    fn a_line_reads_back() {
        let line = format_line(&estimates());
        assert_eq!(
            line,
            "# trackfuse estimates: time_offset_ms=+8.123456 time_offset_sigma_ms=0.012345 heading_error_deg=+0.8312 heading_sigma_deg=0.0211 accel_noise_ug_per_rthz=104.20"
        );
        let (o, s) = parse_line(&line).unwrap();
        assert!((o - 0.008_123_456).abs() < 1e-12 && (s - 0.000_012_345).abs() < 1e-12);
    }

    #[test]
    fn a_bad_line_says_what_is_wrong() {
        for (line, says) in [
            (
                "# trackfuse estimates: time_offset_ms=1",
                "expected time_offset_ms",
            ),
            (
                "# trackfuse estimates: time_offset_ms=nan time_offset_sigma_ms=1",
                "finite",
            ),
            (
                "# trackfuse estimates: time_offset_ms=2000 time_offset_sigma_ms=1",
                "beyond",
            ),
            ("# trackfuse estimates: time_offset_ms", "key=value"),
        ] {
            let e = parse_line(line).unwrap_err();
            assert!(e.contains(says), "{line}: {e}");
        }
    }

    #[test]
    fn the_line_before_the_first_row_is_found() {
        let dir = std::env::temp_dir().join(format!("trackfuse-estimates-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("T.csv");
        let line = format_line(&estimates());
        std::fs::write(
            &path,
            format!("# recorded by trackfuse\n{line}\nt_s,x_mm,y_mm,z_mm,status\n1.0,1,2,3,ok\n"),
        )
        .unwrap();
        let got = leading_offset(&path).unwrap().unwrap();
        assert_eq!(got.line, 2);
        // Only before the first row.
        std::fs::write(
            &path,
            format!("t_s,x_mm,y_mm,z_mm,status\n1.0,1,2,3,ok\n{line}\n"),
        )
        .unwrap();
        assert_eq!(leading_offset(&path).unwrap(), None);
        std::fs::write(
            &path,
            "# trackfuse estimates: nonsense\nt_s,x_mm,y_mm,z_mm,status\n",
        )
        .unwrap();
        let e = leading_offset(&path).unwrap_err();
        assert_eq!((e.location.line, e.field.as_str()), (1, "estimates"));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
