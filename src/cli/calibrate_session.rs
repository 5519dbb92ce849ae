//! SESSION.csv, the input of `trackfuse calibrate` (`docs/calibration.md`):
//! read into a [`Session`], every problem at its line, column and field,
//! and each row's columns kept so that the calibration's own errors can be
//! located too ([`ParsedSession::error_at`]).

use crate::error::{ErrorTally, InputError, Location};
use nalgebra::Vector3;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use trackfuse_core::calibration::{Observation, Phase, Session, TargetGeometry};
use trackfuse_core::conventions::Euler;

/// Column names of SESSION.csv, in the contract's order.
pub const COLUMNS: [&str; 15] = [
    "station",
    "phase",
    "step",
    "heading_deg",
    "pitch_deg",
    "roll_deg",
    "o_x",
    "o_y",
    "o_z",
    "x_x",
    "x_y",
    "x_z",
    "y_x",
    "y_y",
    "y_z",
];

/// A session read from a file, with where each row's fields were.
#[derive(Debug, Clone, PartialEq)]
pub struct ParsedSession {
    pub session: Session,
    /// Per row, the 1-based column of each of [`COLUMNS`].
    pub columns: Vec<[usize; 15]>,
    pub path: PathBuf,
}

impl ParsedSession {
    /// An error located at a row's field.
    pub fn error_at(&self, row: usize, field: usize, message: String) -> InputError {
        let line = self.session.rows[row].line;
        InputError {
            location: Location::new(&self.path, line, self.columns[row][field]),
            field: COLUMNS[field].to_string(),
            message,
        }
    }

    /// "line 57 (station poses, pose step 4)".
    pub fn describe_row(&self, row: usize) -> String {
        let r = &self.session.rows[row];
        format!(
            "line {} (station {}, {} step {})",
            r.line, self.session.stations[r.station], r.phase, r.step
        )
    }
}

pub(super) fn file_error(
    path: &Path,
    line: usize,
    column: usize,
    field: &str,
    message: String,
) -> InputError {
    InputError {
        location: Location::new(path, line, column),
        field: field.to_string(),
        message,
    }
}

/// Splits a CSV line at commas: (1-based column, field text).
fn split_fields(line: &str) -> Vec<(usize, &str)> {
    let mut out = Vec::new();
    let mut start = 0;
    for (i, c) in line.char_indices() {
        if c == ',' {
            out.push((start, &line[start..i]));
            start = i + 1;
        }
    }
    out.push((start, &line[start..]));
    out.into_iter()
        .map(|(b, f)| {
            let lead = f.len() - f.trim_start().len();
            (line[..b + lead].chars().count() + 1, f.trim())
        })
        .collect()
}

/// Parses SESSION.csv text. Every problem is reported with its line,
/// column and field: missing, unknown or repeated columns, a wrong number
/// of fields, a non-number or non-finite number, an unknown phase, a pitch
/// outside [-90, 90], a duplicate step, and points that are not the rigid
/// target (a distance off the geometry by more than `rigid_tolerance_m`).
pub fn parse_session(
    text: &str,
    path: &Path,
    target: &TargetGeometry,
    rigid_tolerance_m: f64,
) -> Result<ParsedSession, Vec<InputError>> {
    let mut errors = ErrorTally::default();
    let mut map: Option<[usize; 15]> = None;
    let mut width = 0;
    let mut session = Session::default();
    let mut columns = Vec::new();
    let mut seen: HashMap<(String, Phase, i64), usize> = HashMap::new();
    let mut last_line = 0;
    // A byte-order mark, as spreadsheet programs write, is not a column.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    for (i, raw) in text.lines().enumerate() {
        let lineno = i + 1;
        last_line = lineno;
        let line = raw.strip_suffix('\r').unwrap_or(raw);
        if line.len() > crate::files::MAX_LINE_BYTES {
            errors.push(file_error(
                path,
                lineno,
                crate::files::MAX_LINE_BYTES + 1,
                "",
                format!(
                    "line longer than {} bytes: not a session row",
                    crate::files::MAX_LINE_BYTES
                ),
            ));
            continue;
        }
        let t = line.trim();
        if t.is_empty() || t.starts_with('#') {
            continue;
        }
        let fields = split_fields(line);
        let Some(map) = map else {
            let m = read_header(path, lineno, line, &fields, &mut errors);
            if !errors.is_empty() {
                return Err(errors.into_errors());
            }
            width = fields.len();
            map = Some(m);
            continue;
        };
        if fields.len() != width {
            errors.push(width_error(path, lineno, line, &fields, &map, width));
            continue;
        }
        let before = errors.total();
        let row = read_row(path, lineno, &fields, &map, &mut errors);
        let station = row.station;
        if let (Some(phase), Some(step)) = (row.phase, row.step)
            && !station.is_empty()
            && let Some(first) = seen.insert((station.to_string(), phase, step), lineno)
        {
            errors.push(file_error(
                path,
                lineno,
                row.cols[2],
                "step",
                format!("duplicate step {step} of station {station:?}, phase {phase} (first on line {first})"),
            ));
        }
        if errors.total() > before {
            continue;
        }
        let v = &row.v;
        let points = [0, 1, 2].map(|p| Vector3::new(v[3 * p], v[3 * p + 1], v[3 * p + 2]) * 1e-3);
        if let Some(message) = rigidity_problem(target, &points, rigid_tolerance_m) {
            errors.push(file_error(path, lineno, row.cols[6], "o_x..y_z", message));
            continue;
        }
        push_row(&mut session, &row, points, lineno);
        columns.push(row.cols);
    }
    if map.is_none() {
        errors.push(file_error(
            path,
            last_line.max(1),
            1,
            "",
            format!("no header line; expected {}", COLUMNS.join(",")),
        ));
    } else if errors.is_empty() && session.rows.is_empty() {
        errors.push(file_error(
            path,
            last_line.max(1),
            1,
            "",
            "no data rows".into(),
        ));
    }
    if errors.is_empty() {
        Ok(ParsedSession {
            session,
            columns,
            path: path.to_path_buf(),
        })
    } else {
        Err(errors.into_errors())
    }
}

/// The header line: for each of [`COLUMNS`], the index of its field
/// (`usize::MAX` for a missing one); an unknown, repeated or missing column
/// is an error.
fn read_header(
    path: &Path,
    lineno: usize,
    line: &str,
    fields: &[(usize, &str)],
    errors: &mut ErrorTally,
) -> [usize; 15] {
    let mut m = [usize::MAX; 15];
    for (k, &(col, name)) in fields.iter().enumerate() {
        match COLUMNS.iter().position(|c| *c == name) {
            Some(c) if m[c] != usize::MAX => errors.push(file_error(
                path,
                lineno,
                col,
                name,
                "column appears twice in the header".into(),
            )),
            Some(c) => m[c] = k,
            None => errors.push(file_error(
                path,
                lineno,
                col,
                name,
                format!("unknown column; expected the columns {}", COLUMNS.join(",")),
            )),
        }
    }
    for (c, &k) in m.iter().enumerate() {
        if k == usize::MAX {
            errors.push(file_error(
                path,
                lineno,
                line.chars().count() + 1,
                COLUMNS[c],
                "missing column in the header".into(),
            ));
        }
    }
    m
}

/// A row with more or fewer fields than the header: at the first field
/// too many, or at the end of the line naming the first missing column.
fn width_error(
    path: &Path,
    lineno: usize,
    line: &str,
    fields: &[(usize, &str)],
    map: &[usize; 15],
    width: usize,
) -> InputError {
    let (col, field) = if fields.len() < width {
        let missing = (0..15).find(|&c| map[c] >= fields.len()).unwrap_or(0);
        (line.chars().count() + 1, COLUMNS[missing])
    } else {
        (fields[width].0, "")
    };
    file_error(
        path,
        lineno,
        col,
        field,
        format!("expected {width} fields, found {}", fields.len()),
    )
}

/// The values of one data row as far as they parse (each problem pushed);
/// `NaN` for a number that does not.
struct RowValues<'a> {
    station: &'a str,
    phase: Option<Phase>,
    step: Option<i64>,
    /// Heading, pitch and roll, degrees.
    angles: [f64; 3],
    /// The coordinates of o, x_t and y_t, mm (`o_x` to `y_z`).
    v: Vec<f64>,
    /// The 1-based column of each of [`COLUMNS`].
    cols: [usize; 15],
}

/// Reads the fields of one data row: a station name, a phase, an integer
/// step, finite numbers, a pitch in [-90, 90].
fn read_row<'a>(
    path: &Path,
    lineno: usize,
    fields: &[(usize, &'a str)],
    map: &[usize; 15],
    errors: &mut ErrorTally,
) -> RowValues<'a> {
    let at = |c: usize| fields[map[c]];
    let cols: [usize; 15] = std::array::from_fn(|c| at(c).0);
    let number = |c: usize, errors: &mut ErrorTally| -> f64 {
        let (col, s) = at(c);
        match s.parse::<f64>() {
            Ok(v) if v.is_finite() => v,
            Ok(_) => {
                errors.push(file_error(
                    path,
                    lineno,
                    col,
                    COLUMNS[c],
                    format!("{s:?} is not a finite number"),
                ));
                f64::NAN
            }
            Err(_) => {
                let what = if s.is_empty() {
                    "empty; expected a number".to_string()
                } else {
                    format!("{s:?} is not a number")
                };
                errors.push(file_error(path, lineno, col, COLUMNS[c], what));
                f64::NAN
            }
        }
    };
    let (scol, station) = at(0);
    if station.is_empty() {
        errors.push(file_error(
            path,
            lineno,
            scol,
            "station",
            "empty; expected a station name".into(),
        ));
    }
    let (pcol, phase_s) = at(1);
    let phase = Phase::parse(phase_s);
    if phase.is_none() {
        errors.push(file_error(
            path,
            lineno,
            pcol,
            "phase",
            format!(
                "unknown phase {phase_s:?}; expected turntable-z, turntable-x, turntable-y or pose"
            ),
        ));
    }
    let (stcol, step_s) = at(2);
    let step = match step_s.parse::<i64>() {
        Ok(v) => Some(v),
        Err(_) => {
            errors.push(file_error(
                path,
                lineno,
                stcol,
                "step",
                format!("{step_s:?} is not an integer"),
            ));
            None
        }
    };
    let heading = number(3, &mut *errors);
    let pitch = number(4, &mut *errors);
    let roll = number(5, &mut *errors);
    if pitch.abs() > 90.0 {
        errors.push(file_error(
            path,
            lineno,
            at(4).0,
            "pitch_deg",
            format!("{pitch} is out of range; expected -90 to 90"),
        ));
    }
    let v: Vec<f64> = (6..15).map(|c| number(c, &mut *errors)).collect();
    RowValues {
        station,
        phase,
        step,
        angles: [heading, pitch, roll],
        v,
        cols,
    }
}

/// Adds a row that passed every check to the session, its station numbered
/// in the order stations first appear.
fn push_row(session: &mut Session, row: &RowValues<'_>, points: [Vector3<f64>; 3], line: usize) {
    let station = row.station;
    let station_index = match session.stations.iter().position(|s| s == station) {
        Some(k) => k,
        None => {
            session.stations.push(station.to_string());
            session.stations.len() - 1
        }
    };
    let [heading, pitch, roll] = row.angles;
    session.rows.push(Observation {
        station: station_index,
        phase: row.phase.expect("checked"),
        step: row.step.expect("checked"),
        c_b_g: Euler::from_deg(heading, pitch, roll).c_b_g(),
        points,
        line,
    });
}

/// What is wrong when the three points are not the rigid target: each
/// distance off the geometry by more than `rigid_tolerance_m` (or not a
/// number), with the target's.
fn rigidity_problem(
    target: &TargetGeometry,
    points: &[Vector3<f64>; 3],
    rigid_tolerance_m: f64,
) -> Option<String> {
    let dev = target.rigidity_errors(points);
    let off = |d: f64| d.is_nan() || d.abs() > rigid_tolerance_m;
    if !dev.iter().any(|&d| off(d)) {
        return None;
    }
    let names = ["|x_t - o|", "|y_t - o|", "|y_t - x_t|"];
    let nominal = target.distances();
    let bad: Vec<String> = (0..3)
        .filter(|&k| off(dev[k]))
        .map(|k| {
            format!(
                "{} = {:.4} mm where the target has {:.4} mm",
                names[k],
                (nominal[k] + dev[k]) * 1e3,
                nominal[k] * 1e3
            )
        })
        .collect();
    Some(format!(
        "the points are not the rigid target: {} (tolerance {:.3} mm)",
        bad.join(", "),
        rigid_tolerance_m * 1e3
    ))
}
