//! The replay file formats (`docs/replay.md`): readers for `A.csv`
//! and `T.csv` (and the simulator's truth file), writers for all of them and
//! for `OUT.csv`.
//!
//! Common rules, chosen so that a recording from any tool reads the same:
//!
//! - a header line with the exact column names is required (surrounding
//!   whitespace, a trailing CR and a UTF-8 byte order mark are tolerated);
//!   lines whose first non-blank character is `#`, and blank lines, are
//!   skipped anywhere, also before the header; LF or CRLF line endings;
//! - fields are split on `,` and trimmed; numbers are `str::parse::<f64>`
//!   and must be finite (`nan` and `inf` are rejected); `t_s` is decimal
//!   seconds parsed exactly into nanoseconds;
//! - every error names the file, the 1-based line, the 1-based character
//!   column where the offending field starts, and the column name, e.g.
//!   `A.csv:17:12: pitch_deg: "abc" is not a number`;
//! - an error does not stop a reader: the next call reads the next line, so
//!   a caller may collect every error of a file or stop at the first.
//!
//! The readers reuse one line buffer and split into fixed-size arrays, the
//! writers format into a `BufWriter` with a reused `zmij::Buffer`: nothing
//! is allocated per row (except to build an error).

mod ahrs;
pub mod capture;
mod csv;
pub mod estimates;
mod output;
mod tracker;
mod truth;

pub use ahrs::{AHRS_COLUMNS, AhrsReader, AhrsWriter};
pub use csv::{MAX_ABS_T_S, MAX_LINE_BYTES, RowPlace};
pub use output::{OUTPUT_COLUMNS, OutputWriter};
pub use tracker::{TRACKER_COLUMNS, TrackerReader, TrackerWriter};
pub use truth::{TRUTH_COLUMNS, TruthReader, TruthRow, TruthWriter};

/// The largest config, alignment or target file read, bytes (the
/// annotated `config/trackfuse.toml` is about 12 KB).
pub const MAX_CONFIG_BYTES: u64 = 1 << 20;

/// Reads the whole text file at `path`, of at most `max_bytes` bytes
/// (`/dev/zero` or a FIFO that never ends are refused after that many,
/// not read into memory without end). `Err` says why not, for a message
/// that names the file.
pub fn read_text_bounded(path: &std::path::Path, max_bytes: u64) -> Result<String, String> {
    use std::io::Read as _;
    let file = std::fs::File::open(path).map_err(|e| format!("cannot read: {e}"))?;
    let mut bytes = Vec::new();
    file.take(max_bytes + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| format!("cannot read: {e}"))?;
    if bytes.len() as u64 > max_bytes {
        return Err(format!(
            "larger than {max_bytes} bytes, the most this file may have: is it the right file?"
        ));
    }
    String::from_utf8(bytes).map_err(|e| {
        format!(
            "invalid UTF-8 at byte {}; expected text",
            e.utf8_error().valid_up_to()
        )
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::InputError;
    use nalgebra::{Matrix3, Vector3};
    use proptest::prelude::*;
    use std::io::Cursor;
    use std::path::Path;
    use trackfuse_core::conventions::Euler;
    use trackfuse_core::fused::{FusedState, Mode};
    use trackfuse_core::samples::{AhrsSample, TrackerReport};
    use trackfuse_core::time::Timestamp;

    fn ahrs(text: &str) -> Vec<Result<AhrsSample, InputError>> {
        AhrsReader::new(Cursor::new(text.as_bytes()), Path::new("A.csv")).collect()
    }

    fn tracker(text: &str) -> Vec<Result<TrackerReport, InputError>> {
        TrackerReader::new(Cursor::new(text.as_bytes()), Path::new("T.csv"), None).collect()
    }

    fn truth(text: &str) -> Vec<Result<TruthRow, InputError>> {
        TruthReader::new(Cursor::new(text.as_bytes()), Path::new("truth.csv")).collect()
    }

    /// The only error of a read, as `FILE:LINE:COL: FIELD: MESSAGE`.
    fn only_error<T: std::fmt::Debug>(items: Vec<Result<T, InputError>>) -> String {
        let errors: Vec<String> = items
            .iter()
            .filter_map(|r| r.as_ref().err())
            .map(|e| e.to_string())
            .collect();
        assert_eq!(errors.len(), 1, "{items:?}");
        errors.into_iter().next().unwrap()
    }

    const A_HEADER: &str = "t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z\n";
    const T_HEADER: &str = "t_s,x_mm,y_mm,z_mm,status\n";

    #[test]
    fn ahrs_rows_parse() {
        let rows = ahrs(&format!(
            "{A_HEADER}1765530000.005,90,1.5,-2,0.1,-0.2,9.8\n"
        ));
        let s = rows[0].as_ref().unwrap();
        assert_eq!(s.t, Timestamp(1_765_530_000_005_000_000));
        assert_eq!(s.attitude, Euler::from_deg(90.0, 1.5, -2.0));
        assert_eq!(s.f_b, Vector3::new(0.1, -0.2, 9.8));
        assert_eq!(rows.len(), 1);
    }

    #[test]
    fn comments_blank_lines_crlf_bom_and_whitespace() {
        let text = "\u{feff}# recorded 2026-12-12 by trackfuse simulate\r\n\r\n  t_s , heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z  \r\n\
                    # a comment\r\n1.0,0,0,0,0,0,9.8\r\n   \r\n  # indented comment\n 2.0 , 1 ,2,3,4,5,6\n3.0,0,0,0,0,0,9.8";
        let rows: Vec<AhrsSample> = ahrs(text).into_iter().map(|r| r.unwrap()).collect();
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[1].t, Timestamp(2_000_000_000));
        assert_eq!(rows[1].f_b, Vector3::new(4.0, 5.0, 6.0));
        assert_eq!(rows[2].t, Timestamp(3_000_000_000));
        let reports: Vec<TrackerReport> = tracker(
            "# c\r\nt_s,x_mm,y_mm,z_mm,status\r\n1.0,1000,2000,-500,OK\r\n1.0,,,,Lost\r\n\r\n",
        )
        .into_iter()
        .map(|r| r.unwrap())
        .collect();
        assert_eq!(
            reports,
            [
                TrackerReport {
                    t: Timestamp(1_000_000_000),
                    position: Some(Vector3::new(1.0, 2.0, -0.5))
                },
                TrackerReport {
                    t: Timestamp(1_000_000_000),
                    position: None
                },
            ]
        );
    }

    #[test]
    fn header_errors_are_at_the_header_line() {
        assert_eq!(
            only_error(ahrs("1.0,0,0,0,0,0,9.8\n")),
            "A.csv:1:1: header: no header line; expected `t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z` before the first row"
        );
        assert_eq!(
            only_error(ahrs("t_s,heading_deg,pitch,roll_deg,f_x,f_y,f_z\n")),
            "A.csv:1:17: header: header column 3 is \"pitch\"; expected \"pitch_deg\" \
             (the header is `t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z`)"
        );
        assert_eq!(
            only_error(ahrs("")),
            "A.csv:1:1: no header line; expected `t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z`"
        );
        assert!(only_error(ahrs("# only a comment\n")).starts_with("A.csv:1:1: no header line"));
        assert!(
            only_error(tracker("t_s,x_mm,y_mm,z_mm\n"))
                .starts_with("T.csv:1:19: header: header has 4 columns, 5 expected")
        );
        assert!(
            only_error(tracker("t_s,x_mm,y_mm,z_mm,status,extra\n"))
                .starts_with("T.csv:1:27: header: header has more than 5")
        );
        // The header after leading comments is reported at its own line.
        assert!(
            only_error(tracker("# x\n\nt_s,x_m,y_mm,z_mm,status\n"))
                .starts_with("T.csv:3:5: header: header column 2 is \"x_m\"")
        );
    }

    #[test]
    fn field_errors_name_line_column_and_field() {
        let mut text = A_HEADER.to_string();
        for i in 0..15 {
            text.push_str(&format!("{i}.0,0,0,0,0,0,9.8\n"));
        }
        text.push_str("15.0,1.25,abc,0,0,0,9.8\n");
        assert_eq!(
            only_error(ahrs(&text)),
            "A.csv:17:11: pitch_deg: \"abc\" is not a number"
        );
        let cases = [
            (
                "1.0,0,nan,0,0,0,9.8",
                "A.csv:2:7: pitch_deg: \"nan\" is not a finite number",
            ),
            (
                "1.0,0,0,0,0,0,inf",
                "A.csv:2:15: f_z: \"inf\" is not a finite number",
            ),
            (
                "1.0,0,0,0,-infinity,0,1",
                "A.csv:2:11: f_x: \"-infinity\" is not a finite number",
            ),
            (
                "1.0,0,0, ,0,0,1",
                "A.csv:2:9: roll_deg: empty; expected a number",
            ),
            (
                "1.0,0,0,0,0,0",
                "A.csv:2:14: f_z: expected 7 fields (`t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z`), found 6",
            ),
            (
                "1.0,0,0,0,0,0,1,2",
                "A.csv:2:17: expected 7 fields (`t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z`), found 8",
            ),
            (
                "1.0,0,0,0,0,0,1,",
                "A.csv:2:17: expected 7 fields (`t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z`), found 8",
            ),
            (
                "12:00,0,0,0,0,0,1",
                "A.csv:2:1: t_s: \"12:00\" is not a time stamp: expected decimal seconds such as 12.345",
            ),
            (
                ",0,0,0,0,0,1",
                "A.csv:2:1: t_s: empty; expected a time in seconds",
            ),
            (
                "ñ1,0,0,0,0,0,1",
                "A.csv:2:1: t_s: \"ñ1\" is not a time stamp: expected decimal seconds such as 12.345",
            ),
            (
                "1,ñ,0,0,0,0,x",
                "A.csv:2:3: heading_deg: \"ñ\" is not a number",
            ),
            (
                "1,ñ,0,0,0,ñ,x,",
                "A.csv:2:15: expected 7 fields (`t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z`), found 8",
            ),
        ];
        for (row, expected) in cases {
            assert_eq!(
                only_error(ahrs(&format!("{A_HEADER}{row}\n"))),
                expected,
                "{row}"
            );
        }
        let long = "x".repeat(100);
        let e = only_error(ahrs(&format!("{A_HEADER}1,{long},0,0,0,0,0\n")));
        assert!(e.len() < 120 && e.ends_with("\"... is not a number"), "{e}");
    }

    #[test]
    fn invalid_utf8_is_an_error_at_its_column() {
        let mut bytes = format!("{A_HEADER}1,2,").into_bytes();
        bytes.extend_from_slice(b"\xff\xfe,0,0,0,0\n2,0,0,0,0,0,9.8\n");
        let rows: Vec<_> = AhrsReader::new(Cursor::new(bytes), Path::new("A.csv")).collect();
        assert_eq!(rows.len(), 2);
        assert_eq!(
            rows[0].as_ref().unwrap_err().to_string(),
            "A.csv:2:5: invalid UTF-8; expected text"
        );
        assert!(rows[1].is_ok());
    }

    #[test]
    fn time_order() {
        let e = only_error(ahrs(&format!(
            "{A_HEADER}1.5,0,0,0,0,0,1\n1.5,0,0,0,0,0,1\n"
        )));
        assert_eq!(
            e,
            "A.csv:3:1: t_s: 1.5 is not after the previous time stamp 1.5 (line 2); time stamps must increase strictly"
        );
        let e = only_error(ahrs(&format!(
            "{A_HEADER}2,0,0,0,0,0,1\n# c\n1.25,0,0,0,0,0,1\n"
        )));
        assert_eq!(
            e,
            "A.csv:4:1: t_s: 1.25 is not after the previous time stamp 2.0 (line 2); time stamps must increase strictly"
        );
        // T.csv: equal times are fine, going back is not.
        assert!(
            tracker(&format!("{T_HEADER}1,0,0,0,ok\n1,0,0,0,ok\n"))
                .iter()
                .all(|r| r.is_ok())
        );
        let e = only_error(tracker(&format!(
            "{T_HEADER}1,0,0,0,ok\n 0.999,0,0,0,lost\n"
        )));
        assert_eq!(
            e,
            "T.csv:3:2: t_s: 0.999 is before the previous time stamp 1.0 (line 2); rows must be in time order"
        );
        // A bad row does not move the time on: the next is checked against the last good one.
        let rows = ahrs(&format!(
            "{A_HEADER}1,0,0,0,0,0,1\n5,x,0,0,0,0,1\n2,0,0,0,0,0,1\n"
        ));
        assert!(rows[0].is_ok() && rows[1].is_err() && rows[2].is_ok());
    }

    #[test]
    fn tracker_status_and_units() {
        let rows = tracker(&format!(
            "{T_HEADER}1,1,2,3,ok\n2,garbage,,nan,LOST\n3,1,2,3,maybe\n4,x,2,3,ok\n5,1,2,3,\n"
        ));
        assert_eq!(
            rows[0].as_ref().unwrap().position,
            Some(Vector3::new(0.001, 0.002, 0.003))
        );
        assert_eq!(rows[1].as_ref().unwrap().position, None);
        assert_eq!(
            rows[2].as_ref().unwrap_err().to_string(),
            "T.csv:4:9: status: \"maybe\" is not a status; expected \"ok\" or \"lost\""
        );
        assert_eq!(
            rows[3].as_ref().unwrap_err().to_string(),
            "T.csv:5:3: x_mm: \"x\" is not a number"
        );
        assert_eq!(
            rows[4].as_ref().unwrap_err().to_string(),
            "T.csv:6:9: status: \"\" is not a status; expected \"ok\" or \"lost\""
        );
        let metres: Vec<_> = TrackerReader::new(
            Cursor::new(format!("{T_HEADER}1,1.5,2,3,ok\n")),
            Path::new("T.csv"),
            Some(1.0),
        )
        .collect();
        assert_eq!(
            metres[0].as_ref().unwrap().position,
            Some(Vector3::new(1.5, 2.0, 3.0))
        );
    }

    fn sample_states() -> Vec<FusedState> {
        let base = FusedState {
            t: Timestamp(1_765_530_000_010_000_000),
            mode: Mode::Tracker,
            position: Vector3::new(12.345678901, -0.1, 1e-9),
            velocity: Vector3::new(0.5, 0.0, -0.0),
            sigma: Vector3::new(3.0, 4.0, 1.0),
            c_b_n: Matrix3::identity(),
            since_fix_ns: Some(0),
            reacquired_jump_m: None,
        };
        vec![
            FusedState {
                mode: Mode::Invalid,
                position: Vector3::zeros(),
                velocity: Vector3::zeros(),
                sigma: Vector3::repeat(f64::INFINITY),
                ..base
            },
            base,
            FusedState {
                t: Timestamp(1_765_530_000_015_000_000),
                mode: Mode::DeadReckoning,
                ..base
            },
        ]
    }

    #[test]
    fn output_rows_are_exact() {
        let mut w = OutputWriter::new(Vec::new()).unwrap();
        for s in &sample_states() {
            w.write(s).unwrap();
        }
        let text = String::from_utf8(w.finish().unwrap()).unwrap();
        assert_eq!(
            text,
            "t_s,mode,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,sigma_m\n\
             1765530000.01,invalid,,,,,,,inf\n\
             1765530000.01,tracker,12.345678901,-0.1,1e-9,0.5,0.0,-0.0,5.0\n\
             1765530000.015,dead_reckoning,12.345678901,-0.1,1e-9,0.5,0.0,-0.0,5.0\n"
        );
        // Every number reads back exactly.
        let row = text.lines().nth(2).unwrap();
        let fields: Vec<&str> = row.split(',').collect();
        assert_eq!(fields[2].parse::<f64>().unwrap(), 12.345678901);
        assert_eq!(fields[4].parse::<f64>().unwrap(), 1e-9);
    }

    fn angles_close(a: &Euler, b: &Euler) -> bool {
        (a.c_b_g() - b.c_b_g()).amax() < 1e-12
    }

    /// Lines whole in the reader's buffer are read in place, the others
    /// copied: both paths must give the same rows, whatever the buffer size,
    /// including a last line without a line end.
    #[test]
    fn reading_does_not_depend_on_the_buffer_size() {
        let mut text =
            String::from("# comment\r\nt_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z\n");
        for k in 0..40 {
            text.push_str(&format!(
                "{}.{:03},{},0.5,-0.25,0.01,-0.02,9.80665\n",
                k / 10,
                (k % 10) * 100,
                k
            ));
            if k % 7 == 0 {
                text.push_str("   \n# note\n");
            }
        }
        text.push_str("4.5,1,2,3,4,5,6");
        let read = |cap: usize| -> Vec<AhrsSample> {
            let r = std::io::BufReader::with_capacity(cap, Cursor::new(text.as_bytes().to_vec()));
            AhrsReader::new(r, Path::new("A.csv"))
                .map(|x| x.unwrap())
                .collect()
        };
        let reference = read(1 << 16);
        assert_eq!(reference.len(), 41);
        for cap in [1, 7, 16, 33, 64, 100] {
            assert_eq!(read(cap), reference, "buffer of {cap} bytes");
        }
    }

    proptest! {
        #[test]
        fn ahrs_round_trip(rows in prop::collection::vec((1u64..10_000_000_000, -720.0f64..720.0, -89.0f64..89.0, -180.0f64..180.0, prop::array::uniform3(-100.0f64..100.0)), 0..20)) {
            let mut t = 1_765_530_000_000_000_000i64;
            let samples: Vec<AhrsSample> = rows.iter().map(|(dt, h, p, r, f)| {
                t += *dt as i64;
                AhrsSample { t: Timestamp(t), attitude: Euler::from_deg(*h, *p, *r), f_b: Vector3::from(*f) }
            }).collect();
            let mut w = AhrsWriter::new(Vec::new()).unwrap();
            for s in &samples {
                w.write(s).unwrap();
            }
            let bytes = w.finish().unwrap();
            let back: Vec<AhrsSample> = AhrsReader::new(Cursor::new(bytes), Path::new("A.csv")).map(|r| r.unwrap()).collect();
            prop_assert_eq!(back.len(), samples.len());
            // Written to 1e-7 deg and 1e-7 m/s^2, the time exactly.
            for (a, b) in samples.iter().zip(&back) {
                prop_assert_eq!(a.t, b.t);
                prop_assert!((a.f_b - b.f_b).amax() <= 0.51e-7, "{} vs {}", a.f_b, b.f_b);
                prop_assert!((a.attitude.c_b_g() - b.attitude.c_b_g()).amax() < 3e-9);
            }
        }

        #[test]
        fn tracker_round_trip(rows in prop::collection::vec((0u64..1_000_000_000, prop::option::of(prop::array::uniform3(-200.0f64..200.0))), 0..20)) {
            let mut t = -5_000_000_000i64;
            let reports: Vec<TrackerReport> = rows.iter().map(|(dt, p)| {
                t += *dt as i64;
                TrackerReport { t: Timestamp(t), position: p.map(Vector3::from) }
            }).collect();
            let mut w = TrackerWriter::new(Vec::new()).unwrap();
            for r in &reports {
                w.write(r).unwrap();
            }
            let bytes = w.finish().unwrap();
            let back: Vec<TrackerReport> = TrackerReader::new(Cursor::new(bytes), Path::new("T.csv"), None).map(|r| r.unwrap()).collect();
            prop_assert_eq!(back.len(), reports.len());
            for (a, b) in reports.iter().zip(&back) {
                prop_assert_eq!(a.t, b.t);
                match (a.position, b.position) {
                    // Written to 0.1 um.
                    (Some(p), Some(q)) => prop_assert!((p - q).amax() <= 0.51e-7, "{} vs {}", p, q),
                    (None, None) => {}
                    other => prop_assert!(false, "{:?}", other),
                }
            }
        }

        #[test]
        fn truth_round_trip(rows in prop::collection::vec((1u64..1_000_000_000, prop::array::uniform3(-1e3f64..1e3), prop::array::uniform3(-30.0f64..30.0), -180.0f64..180.0, -89.0f64..89.0, -180.0f64..180.0, any::<bool>()), 0..20)) {
            let mut t = 0i64;
            let truth_rows: Vec<TruthRow> = rows.iter().map(|(dt, p, v, h, pi, r, occ)| {
                t += *dt as i64;
                TruthRow { t: Timestamp(t), position: Vector3::from(*p), velocity: Vector3::from(*v), attitude: Euler::from_deg(*h, *pi, *r), occluded: *occ }
            }).collect();
            let mut w = TruthWriter::new(Vec::new()).unwrap();
            for r in &truth_rows {
                w.write(r).unwrap();
            }
            let bytes = w.finish().unwrap();
            let back: Vec<TruthRow> = TruthReader::new(Cursor::new(bytes), Path::new("truth.csv")).map(|r| r.unwrap()).collect();
            prop_assert_eq!(back.len(), truth_rows.len());
            for (a, b) in truth_rows.iter().zip(&back) {
                prop_assert_eq!((a.t, a.position, a.velocity, a.occluded), (b.t, b.position, b.velocity, b.occluded));
                prop_assert!(angles_close(&a.attitude, &b.attitude));
            }
        }

        /// Whatever the bytes, the readers neither panic nor loop: each call
        /// consumes a line, so they end within lines + 1 items.
        #[test]
        fn arbitrary_lines_never_panic(header in 0usize..4, lines in prop::collection::vec(prop::collection::vec(any::<u8>(), 0..60), 0..12), ascii in prop::collection::vec("[-0-9a-z.,# \\r]{0,40}", 0..12)) {
            let headers = ["", A_HEADER, T_HEADER, "t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,heading_deg,pitch_deg,roll_deg,occluded\n"];
            for body in [lines.join(&b'\n'), ascii.join("\n").into_bytes()] {
                let mut bytes = headers[header].as_bytes().to_vec();
                bytes.extend_from_slice(&body);
                let n = bytes.iter().filter(|&&b| b == b'\n').count() + 2;
                prop_assert!(AhrsReader::new(Cursor::new(&bytes), Path::new("A.csv")).take(n + 1).count() <= n);
                prop_assert!(TrackerReader::new(Cursor::new(&bytes), Path::new("T.csv"), None).take(n + 1).count() <= n);
                prop_assert!(TruthReader::new(Cursor::new(&bytes), Path::new("truth.csv")).take(n + 1).count() <= n);
            }
        }
    }

    /// A line without end (a repeating byte source, 300 MB of it) is an
    /// error at its line after 64 KiB, and the reader stops: nothing of
    /// the rest is read, whatever the buffer size.
    #[test]
    fn an_endless_line_is_an_error_not_memory() {
        use std::io::Read as _;
        for cap in [64, 1 << 16, 1 << 20] {
            let head = Cursor::new(format!("{A_HEADER}1,0,0,0,0,0,9.8\n"));
            let endless = head.chain(std::io::repeat(b'7').take(300_000_000));
            let counted = std::io::BufReader::with_capacity(cap, endless);
            let mut r = AhrsReader::new(counted, Path::new("A.csv"));
            assert!(r.next_sample().unwrap().is_ok());
            let e = r.next_sample().unwrap().unwrap_err().to_string();
            assert_eq!(
                e,
                format!(
                    "A.csv:3:65537: line longer than 65536 bytes: not a row of `{}`; reading stops here",
                    AHRS_COLUMNS.join(",")
                ),
                "buffer {cap}"
            );
            assert!(r.next_sample().is_none());
        }
        // The longest line allowed is read (a comment of 65536 bytes).
        let text = format!(
            "{A_HEADER}#{}\n1,0,0,0,0,0,9.8\n",
            "x".repeat(MAX_LINE_BYTES - 1)
        );
        let rows = ahrs(&text);
        assert_eq!(rows.len(), 1);
        assert!(rows[0].is_ok(), "{rows:?}");
        // One byte more is not.
        let text = format!(
            "{A_HEADER}#{}\r\n1,0,0,0,0,0,9.8\n",
            "x".repeat(MAX_LINE_BYTES)
        );
        assert!(only_error(ahrs(&text)).starts_with("A.csv:2:65537: line longer"));
        // /dev/zero as a tracker file: the header line is the long one.
        let zeros = std::io::BufReader::new(std::io::repeat(0).take(10_000_000));
        let mut r = TrackerReader::new(zeros, Path::new("/dev/zero"), None);
        assert!(
            r.next_report()
                .unwrap()
                .unwrap_err()
                .to_string()
                .starts_with("/dev/zero:1:65537:")
        );
        assert!(r.next_report().is_none());
    }

    #[test]
    fn time_stamps_outside_their_range_are_errors_at_their_column() {
        let ok = ahrs(&format!(
            "{A_HEADER}-4000000000,0,0,0,0,0,9.8\n4000000000,0,0,0,0,0,9.8\n"
        ));
        assert!(ok.iter().all(|r| r.is_ok()), "{ok:?}");
        for t in ["4000000000.000000001", "-9e9", "9223372036.854775807"] {
            let e = only_error(ahrs(&format!("{A_HEADER} {t},0,0,0,0,0,9.8\n")));
            assert_eq!(
                e,
                format!(
                    "A.csv:2:2: t_s: \"{t}\" is outside the accepted range of t_s, [-{MAX_ABS_T_S}, {MAX_ABS_T_S}] s (about 126 years either side of the epoch)"
                )
            );
        }
        let e = only_error(tracker(&format!(
            "{T_HEADER}1,0,0,0,ok\n9000000001,0,0,0,ok\n"
        )));
        assert!(
            e.starts_with("T.csv:3:1: t_s: \"9000000001\" is outside"),
            "{e}"
        );
    }

    #[test]
    fn whole_file_reads_are_bounded() {
        let e = read_text_bounded(Path::new("/dev/zero"), 1 << 20).unwrap_err();
        assert!(e.contains("larger than 1048576 bytes"), "{e}");
        let dir = std::env::temp_dir().join(format!("trackfuse-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("exact.toml");
        std::fs::write(&f, "x".repeat(1000)).unwrap();
        assert_eq!(read_text_bounded(&f, 1000).unwrap().len(), 1000);
        assert!(read_text_bounded(&f, 999).is_err());
        std::fs::write(&f, b"\xff\xfe").unwrap();
        assert!(
            read_text_bounded(&f, 1000)
                .unwrap_err()
                .contains("invalid UTF-8")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn truth_errors() {
        let h = "t_s,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,heading_deg,pitch_deg,roll_deg,occluded\n";
        assert_eq!(
            only_error(truth(&format!("{h}1,0,0,0,0,0,0,0,0,0,2\n"))),
            "truth.csv:2:21: occluded: \"2\" is not 0 or 1"
        );
        assert_eq!(
            only_error(truth(&format!(
                "{h}1,0,0,0,0,0,0,0,0,0,1\n1,0,0,0,0,0,0,0,0,0,0\n"
            )))
            .split(';')
            .next()
            .unwrap(),
            "truth.csv:3:1: t_s: 1.0 is not after the previous time stamp 1.0 (line 2)"
        );
        assert!(
            truth(&format!("{h}1,0,0,0,0,0,0,0,0,0,1\n"))[0]
                .as_ref()
                .unwrap()
                .occluded
        );
    }

    #[test]
    fn writers_write_the_headers() {
        let text = |b: Vec<u8>| String::from_utf8(b).unwrap();
        assert_eq!(
            text(AhrsWriter::new(Vec::new()).unwrap().finish().unwrap()),
            A_HEADER
        );
        assert_eq!(
            text(TrackerWriter::new(Vec::new()).unwrap().finish().unwrap()),
            T_HEADER
        );
        assert_eq!(
            text(OutputWriter::new(Vec::new()).unwrap().finish().unwrap()),
            "t_s,mode,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,sigma_m\n"
        );
        let mut w = TrackerWriter::new(Vec::new()).unwrap();
        w.write(&TrackerReport {
            t: Timestamp(1_500_000_000),
            position: None,
        })
        .unwrap();
        w.write(&TrackerReport {
            t: Timestamp(2_000_000_000),
            position: Some(Vector3::new(1.0, -0.5, 12.5)),
        })
        .unwrap();
        assert_eq!(
            text(w.finish().unwrap()),
            format!("{T_HEADER}1.5,,,,lost\n2.0,1000.0000,-500.0000,12500.0000,ok\n")
        );
    }
}
