//! `OUT.csv`: one row per fused state (INTERFACES.md section 2).

use std::io::{self, BufWriter, Write};

use super::csv::Numbers;
use crate::core::engine::{FusedState, Mode};

/// The header of `OUT.csv`.
pub const OUTPUT_COLUMNS: [&str; 9] = [
    "t_s", "mode", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps", "sigma_m",
];

/// Writes `OUT.csv`. Deterministic text: `t_s` exact from the integer
/// time stamp, numbers in `ryu`'s shortest round-trip form, so a replay of
/// the same input gives the same bytes. An `invalid` row leaves position
/// and velocity empty (there is no estimate) and has `sigma_m` `inf`. No
/// allocation per row.
#[derive(Debug)]
pub struct OutputWriter<W: Write> {
    out: BufWriter<W>,
    num: Numbers,
}

impl<W: Write> OutputWriter<W> {
    /// Writes the header to `out`.
    pub fn new(out: W) -> io::Result<Self> {
        let mut out = BufWriter::new(out);
        writeln!(out, "{}", OUTPUT_COLUMNS.join(","))?;
        Ok(Self {
            out,
            num: Numbers::default(),
        })
    }

    pub fn write(&mut self, s: &FusedState) -> io::Result<()> {
        write!(self.out, "{},{}", s.t, s.mode.as_str())?;
        if s.mode == Mode::Invalid {
            return self.out.write_all(b",,,,,,,inf\n");
        }
        let (p, v) = (&s.position, &s.velocity);
        self.num.write_fields(
            &mut self.out,
            &[p.x, p.y, p.z, v.x, v.y, v.z, s.sigma_horizontal()],
        )?;
        self.out.write_all(b"\n")
    }

    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    /// Flushes and returns the underlying writer.
    pub fn finish(self) -> io::Result<W> {
        self.out.into_inner().map_err(|e| e.into_error())
    }
}
