//! `T.csv`: one row per tracker report (`docs/replay.md`).

use std::fs::File;
use std::io::{self, BufRead, BufReader, BufWriter, Write};
use std::path::Path;

use nalgebra::Vector3;

use super::csv::{CsvReader, Row, RowPlace, TimeOrder, show};
use crate::error::InputError;
use trackfuse_core::samples::TrackerReport;

/// The header of `T.csv`.
pub const TRACKER_COLUMNS: [&str; 5] = ["t_s", "x_mm", "y_mm", "z_mm", "status"];

/// Millimetres per metre: `T.csv` is in mm. Dividing by it (rather than
/// multiplying by 0.001) converts a decimal millimetre value with a single
/// rounding.
const MM_PER_M: f64 = 1000.0;

/// Streams [`TrackerReport`]s out of a `T.csv`. `status` is `ok` or `lost`
/// (any case); a `lost` row's coordinates may be empty or anything and are
/// ignored. `t_s` must not decrease (two reports may share a time).
#[derive(Debug)]
pub struct TrackerReader<R> {
    csv: CsvReader<R, 5>,
    order: TimeOrder,
    units_per_metre: f64,
}

impl TrackerReader<BufReader<File>> {
    /// Opens the file at `path` (coordinates in mm).
    pub fn open(path: &Path) -> io::Result<Self> {
        Ok(Self::new(BufReader::new(File::open(path)?), path, None))
    }
}

impl<R: BufRead> TrackerReader<R> {
    /// Reads from `input`; `path` names the file in error messages.
    /// `metres_per_unit` is the unit of the coordinates (positive), `None`
    /// for the file format's millimetres.
    pub fn new(input: R, path: &Path, metres_per_unit: Option<f64>) -> Self {
        let units_per_metre = metres_per_unit.map_or(MM_PER_M, |m| 1.0 / m);
        debug_assert!(units_per_metre.is_finite() && units_per_metre > 0.0);
        Self {
            csv: CsvReader::new(input, path, &TRACKER_COLUMNS),
            order: TimeOrder::default(),
            units_per_metre,
        }
    }

    pub fn path(&self) -> &Path {
        self.csv.path()
    }

    /// The next report, or the error of the next bad line; `None` at the
    /// end. After an error the next call goes on with the following line.
    pub fn next_report(&mut self) -> Option<Result<TrackerReport, InputError>> {
        Some(match self.csv.next_row()? {
            Ok(row) => parse(&row, &mut self.order, self.units_per_metre),
            Err(e) => Err(e),
        })
    }

    /// [`Self::next_report`] with where its row is.
    pub fn next_placed(&mut self) -> Option<Result<(TrackerReport, RowPlace<5>), InputError>> {
        Some(match self.csv.next_row()? {
            Ok(row) => parse(&row, &mut self.order, self.units_per_metre).map(|r| (r, row.place())),
            Err(e) => Err(e),
        })
    }
}

fn parse(
    row: &Row<'_, 5>,
    order: &mut TimeOrder,
    units_per_metre: f64,
) -> Result<TrackerReport, InputError> {
    let t = row.time(0)?;
    order.check(row, 0, t, false)?;
    let status = row.str(4);
    let position = if status.eq_ignore_ascii_case("ok") {
        let k = units_per_metre;
        Some(Vector3::new(
            row.f64(1)? / k,
            row.f64(2)? / k,
            row.f64(3)? / k,
        ))
    } else if status.eq_ignore_ascii_case("lost") {
        None
    } else {
        return Err(row.error(
            4,
            format!(
                "{} is not a status; expected \"ok\" or \"lost\"",
                show(status)
            ),
        ));
    };
    order.accept(t, row.line_no);
    Ok(TrackerReport { t, position })
}

impl<R: BufRead> Iterator for TrackerReader<R> {
    type Item = Result<TrackerReport, InputError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_report()
    }
}

/// Writes a `T.csv` (the simulator's output): the header, then one row per
/// report in mm, `lost` rows with empty coordinates.
#[derive(Debug)]
pub struct TrackerWriter<W: Write> {
    out: BufWriter<W>,
}

impl<W: Write> TrackerWriter<W> {
    /// Writes the header to `out`.
    pub fn new(out: W) -> io::Result<Self> {
        let mut out = BufWriter::new(out);
        writeln!(out, "{}", TRACKER_COLUMNS.join(","))?;
        Ok(Self { out })
    }

    pub fn write(&mut self, r: &TrackerReport) -> io::Result<()> {
        write!(self.out, "{}", r.t)?;
        match r.position {
            // 0.1 um: below a laser tracker's resolution.
            Some(p) => writeln!(
                self.out,
                ",{:.4},{:.4},{:.4},ok",
                p.x * MM_PER_M,
                p.y * MM_PER_M,
                p.z * MM_PER_M
            ),
            None => self.out.write_all(b",,,,lost\n"),
        }
    }

    /// Writes a comment line (`line` starts with `#`).
    pub fn comment(&mut self, line: &str) -> io::Result<()> {
        writeln!(self.out, "{line}")
    }

    /// Writes out what is buffered.
    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    /// Flushes and returns the underlying writer.
    pub fn finish(self) -> io::Result<W> {
        self.out.into_inner().map_err(|e| e.into_error())
    }
}
