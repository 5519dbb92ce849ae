//! The truth file the simulator writes beside its `A.csv` and `T.csv`, read
//! by `replay --truth` for error statistics and plots: one row per AHRS
//! sample, at that sample's time.
//!
//! ```text
//! t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,heading_deg,pitch_deg,roll_deg,occluded
//! ```
//!
//! Position and velocity of the reflector in n (what OUT.csv estimates),
//! the eq. 7 attitude, and `occluded` 1 while the simulated beam is broken.

use std::fs::File;
use std::io::{self, BufRead, BufReader, BufWriter, Write};
use std::path::Path;

use nalgebra::Vector3;

use super::csv::{CsvReader, Numbers, Row, TimeOrder, show};
use crate::error::InputError;
use trackfuse_core::conventions::Euler;
use trackfuse_core::time::Timestamp;

/// The header of the truth file.
pub const TRUTH_COLUMNS: [&str; 11] = [
    "t_s",
    "x_m",
    "y_m",
    "z_m",
    "vx_mps",
    "vy_mps",
    "vz_mps",
    "heading_deg",
    "pitch_deg",
    "roll_deg",
    "occluded",
];

/// One row of the truth file.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthRow {
    pub t: Timestamp,
    /// Reflector position in n, m.
    pub position: Vector3<f64>,
    /// Reflector velocity in n, m/s.
    pub velocity: Vector3<f64>,
    /// Eq. 7 attitude of b in g.
    pub attitude: Euler,
    /// Whether the beam was broken.
    pub occluded: bool,
}

/// Streams [`TruthRow`]s; `t_s` must increase strictly, as in `A.csv`.
#[derive(Debug)]
pub struct TruthReader<R> {
    csv: CsvReader<R, 11>,
    order: TimeOrder,
}

impl TruthReader<BufReader<File>> {
    /// Opens the file at `path`.
    pub fn open(path: &Path) -> io::Result<Self> {
        Ok(Self::new(BufReader::new(File::open(path)?), path))
    }
}

impl<R: BufRead> TruthReader<R> {
    /// Reads from `input`; `path` names the file in error messages.
    pub fn new(input: R, path: &Path) -> Self {
        Self {
            csv: CsvReader::new(input, path, &TRUTH_COLUMNS),
            order: TimeOrder::default(),
        }
    }

    pub fn path(&self) -> &Path {
        self.csv.path()
    }

    /// The next row, or the error of the next bad line; `None` at the end.
    /// After an error the next call goes on with the following line.
    pub fn next_row(&mut self) -> Option<Result<TruthRow, InputError>> {
        Some(match self.csv.next_row()? {
            Ok(row) => parse(&row, &mut self.order),
            Err(e) => Err(e),
        })
    }
}

fn parse(row: &Row<'_, 11>, order: &mut TimeOrder) -> Result<TruthRow, InputError> {
    let t = row.time(0)?;
    order.check(row, 0, t, true)?;
    let position = Vector3::new(row.f64(1)?, row.f64(2)?, row.f64(3)?);
    let velocity = Vector3::new(row.f64(4)?, row.f64(5)?, row.f64(6)?);
    let attitude = Euler::from_deg(row.f64(7)?, row.f64(8)?, row.f64(9)?);
    let occluded = match row.str(10) {
        "0" => false,
        "1" => true,
        s => return Err(row.error(10, format!("{} is not 0 or 1", show(s)))),
    };
    order.accept(t, row.line_no);
    Ok(TruthRow {
        t,
        position,
        velocity,
        attitude,
        occluded,
    })
}

impl<R: BufRead> Iterator for TruthReader<R> {
    type Item = Result<TruthRow, InputError>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_row()
    }
}

/// Writes the truth file: the header, then one row per [`TruthRow`].
#[derive(Debug)]
pub struct TruthWriter<W: Write> {
    out: BufWriter<W>,
    num: Numbers,
}

impl<W: Write> TruthWriter<W> {
    /// Writes the header to `out`.
    pub fn new(out: W) -> io::Result<Self> {
        let mut out = BufWriter::new(out);
        writeln!(out, "{}", TRUTH_COLUMNS.join(","))?;
        Ok(Self {
            out,
            num: Numbers::default(),
        })
    }

    pub fn write(&mut self, r: &TruthRow) -> io::Result<()> {
        let [h, p, roll] = r.attitude.to_deg();
        let (x, v) = (&r.position, &r.velocity);
        write!(self.out, "{}", r.t)?;
        self.num
            .write_fields(&mut self.out, &[x.x, x.y, x.z, v.x, v.y, v.z, h, p, roll])?;
        self.out
            .write_all(if r.occluded { b",1\n" } else { b",0\n" })
    }

    /// Flushes and returns the underlying writer.
    pub fn finish(self) -> io::Result<W> {
        self.out.into_inner().map_err(|e| e.into_error())
    }
}
