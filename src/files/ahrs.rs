//! `A.csv`: one row per AHRS sample (`docs/replay.md`).

use std::fs::File;
use std::io::{self, BufRead, BufReader, BufWriter, Write};
use std::path::Path;

use nalgebra::Vector3;

use super::csv::{CsvReader, Row, RowPlace, TimeOrder};
use crate::error::InputError;
use trackfuse_core::conventions::Euler;
use trackfuse_core::samples::AhrsSample;

/// The header of `A.csv`.
pub const AHRS_COLUMNS: [&str; 7] = [
    "t_s",
    "heading_deg",
    "pitch_deg",
    "roll_deg",
    "f_x",
    "f_y",
    "f_z",
];

/// Streams [`AhrsSample`]s out of an `A.csv`: eq. 7 angles in degrees, the
/// specific force in b in m/s^2; `t_s` must increase strictly (the engine
/// fuses one state per sample and cannot order them itself).
#[derive(Debug)]
pub struct AhrsReader<R> {
    csv: CsvReader<R, 7>,
    order: TimeOrder,
}

impl AhrsReader<BufReader<File>> {
    /// Opens the file at `path`.
    pub fn open(path: &Path) -> io::Result<Self> {
        Ok(Self::new(BufReader::new(File::open(path)?), path))
    }
}

impl<R: BufRead> AhrsReader<R> {
    /// Reads from `input`; `path` names the file in error messages.
    pub fn new(input: R, path: &Path) -> Self {
        Self {
            csv: CsvReader::new(input, path, &AHRS_COLUMNS),
            order: TimeOrder::default(),
        }
    }

    pub fn path(&self) -> &Path {
        self.csv.path()
    }

    /// The next sample, or the error of the next bad line; `None` at the
    /// end. After an error the next call goes on with the following line.
    pub fn next_sample(&mut self) -> Option<Result<AhrsSample, InputError>> {
        Some(match self.csv.next_row()? {
            Ok(row) => parse(&row, &mut self.order),
            Err(e) => Err(e),
        })
    }

    /// [`Self::next_sample`] with where its row is (for an error found
    /// later: a sample the engine refuses).
    pub fn next_placed(&mut self) -> Option<Result<(AhrsSample, RowPlace<7>), InputError>> {
        Some(match self.csv.next_row()? {
            Ok(row) => parse(&row, &mut self.order).map(|s| (s, row.place())),
            Err(e) => Err(e),
        })
    }
}

fn parse(row: &Row<'_, 7>, order: &mut TimeOrder) -> Result<AhrsSample, InputError> {
    let t = row.time(0)?;
    order.check(row, 0, t, true)?;
    let attitude = Euler::from_deg(row.f64(1)?, row.f64(2)?, row.f64(3)?);
    let f_b = Vector3::new(row.f64(4)?, row.f64(5)?, row.f64(6)?);
    order.accept(t, row.line_no);
    Ok(AhrsSample { t, attitude, f_b })
}

impl<R: BufRead> Iterator for AhrsReader<R> {
    type Item = Result<AhrsSample, InputError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_sample()
    }
}

/// Writes an `A.csv` (the simulator's output): the header, then one row per
/// sample, heading in [0, 360) degrees, angles and forces to 1e-7.
#[derive(Debug)]
pub struct AhrsWriter<W: Write> {
    out: BufWriter<W>,
}

impl<W: Write> AhrsWriter<W> {
    /// Writes the header to `out`.
    pub fn new(out: W) -> io::Result<Self> {
        let mut out = BufWriter::new(out);
        writeln!(out, "{}", AHRS_COLUMNS.join(","))?;
        Ok(Self { out })
    }

    pub fn write(&mut self, s: &AhrsSample) -> io::Result<()> {
        // `+ 0.0` turns a negative zero into zero: `-0.0000000` in a
        // file reads as a sign that is not there.
        let [h, p, r] = s.attitude.to_deg().map(|x| x + 0.0);
        let f = s.f_b.map(|x| x + 0.0);
        // The resolution `trackfuse decode` writes device data with
        // (`docs/protocols.md`): 1e-7 deg and 1e-7 m/s^2, far below any
        // AHRS's noise, and what real recordings look like.
        writeln!(
            self.out,
            "{},{h:.7},{p:.7},{r:.7},{:.7},{:.7},{:.7}",
            s.t, f.x, f.y, f.z
        )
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
