//! `OUT.csv`: one row per fused state (`docs/replay.md`).

use std::io::{self, BufWriter, Write};

use super::csv::Numbers;
use trackfuse_core::fused::{FusedState, Mode};

/// The header of `OUT.csv`.
pub const OUTPUT_COLUMNS: [&str; 9] = [
    "t_s", "mode", "x_m", "y_m", "z_m", "vx_mps", "vy_mps", "vz_mps", "sigma_m",
];

/// Writes `OUT.csv`. Deterministic text: `t_s` exact from the integer
/// time stamp, numbers in the shortest round-trip form (`zmij`), so a replay of
/// the same input gives the same bytes. An `invalid` row leaves position
/// and velocity empty (there is no estimate) and has `sigma_m` `inf`. No
/// allocation per row.
#[derive(Debug)]
pub struct OutputWriter<W: Write> {
    out: BufWriter<W>,
    num: Numbers,
    line: Line,
}

impl<W: Write> OutputWriter<W> {
    /// Writes the header to `out`.
    pub fn new(out: W) -> io::Result<Self> {
        // 64 KiB: a replay writes about 160 bytes per AHRS sample.
        let mut out = BufWriter::with_capacity(1 << 16, out);
        writeln!(out, "{}", OUTPUT_COLUMNS.join(","))?;
        Ok(Self {
            out,
            num: Numbers::default(),
            line: Line::default(),
        })
    }

    pub fn write(&mut self, s: &FusedState) -> io::Result<()> {
        // The row is assembled on the stack and written once: many tiny
        // writes into the BufWriter cost more than the formatting.
        let line = &mut self.line;
        line.len = 0;
        let mut t = [0u8; 32];
        let n = s.t.format_into(&mut t);
        line.push(&t[..n]);
        line.push(b",");
        line.push(s.mode.as_str().as_bytes());
        if s.mode == Mode::Invalid {
            line.push(b",,,,,,,inf\n");
        } else {
            let (p, v) = (&s.position, &s.velocity);
            for x in [p.x, p.y, p.z, v.x, v.y, v.z, s.sigma_horizontal()] {
                line.push(b",");
                line.push(self.num.format(x).as_bytes());
            }
            line.push(b"\n");
        }
        self.out.write_all(line.as_bytes())
    }

    pub fn flush(&mut self) -> io::Result<()> {
        self.out.flush()
    }

    /// Flushes and returns the underlying writer.
    pub fn finish(self) -> io::Result<W> {
        self.out.into_inner().map_err(|e| e.into_error())
    }
}

/// A fixed buffer for one output row: 9 fields of at most 25 bytes.
#[derive(Debug)]
struct Line {
    buf: [u8; 320],
    len: usize,
}

impl Default for Line {
    fn default() -> Self {
        Self {
            buf: [0; 320],
            len: 0,
        }
    }
}

impl Line {
    #[inline]
    fn push(&mut self, bytes: &[u8]) {
        // Cannot overflow: the longest number zmij writes is 24 bytes.
        let end = (self.len + bytes.len()).min(self.buf.len());
        self.buf[self.len..end].copy_from_slice(&bytes[..end - self.len]);
        self.len = end;
    }

    fn as_bytes(&self) -> &[u8] {
        &self.buf[..self.len]
    }
}
