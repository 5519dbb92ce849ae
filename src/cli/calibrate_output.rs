//! What every `calibrate` method writes the same way: the `[[stations]]`
//! entries and the comments of ALIGN.toml, the matrices of the listing.

use crate::config::{AlignmentStation, AnglesDeg, matrix_to_rows};
use nalgebra::Matrix3;
use std::fmt::Write as _;
use trackfuse_core::conventions::Table2Angles;

/// One `[[stations]]` entry; every method reports a station the same way.
pub fn alignment_station(
    name: &str,
    c_g_n: &Matrix3<f64>,
    angles: &Table2Angles,
    sigma_rad: [f64; 3],
    poses: usize,
) -> AlignmentStation {
    let s = sigma_rad.map(f64::to_degrees);
    AlignmentStation {
        name: name.to_string(),
        c_g_n: matrix_to_rows(c_g_n),
        euler_deg: angles_deg(angles),
        sigma_deg: AnglesDeg {
            yaw: s[0],
            pitch: s[1],
            roll: s[2],
        },
        poses: poses as u32,
    }
}

pub fn angles_deg(a: &Table2Angles) -> AnglesDeg {
    let d = a.to_deg();
    AnglesDeg {
        yaw: d[0],
        pitch: d[1],
        roll: d[2],
    }
}

pub fn fmt_matrix(m: &Matrix3<f64>, indent: &str, decimals: usize) -> String {
    let mut s = String::new();
    for i in 0..3 {
        let _ = writeln!(
            s,
            "{indent}[ {:>w$.decimals$}  {:>w$.decimals$}  {:>w$.decimals$} ]",
            m[(i, 0)],
            m[(i, 1)],
            m[(i, 2)],
            w = decimals + 3
        );
    }
    s
}

/// ALIGN.toml: the alignment file's own header comment (its first line)
/// first, then `comments` (the session, the outliers left out), then the
/// rest. Control characters (a newline in a file name, a carriage return
/// in a station name) would end a comment line or make it invalid TOML, so
/// they are written as `?`.
pub fn with_comments(document: &str, comments: &[String]) -> String {
    let (head, rest) = match document.split_once('\n') {
        Some((head, rest)) if head.starts_with('#') => (Some(head), rest),
        _ => (None, document),
    };
    let mut out = String::with_capacity(document.len() + 80 * (comments.len() + 1));
    if let Some(head) = head {
        out.push_str(head);
        out.push('\n');
    }
    for c in comments {
        out.extend(c.chars().map(|ch| {
            if ch.is_control() && ch != '\t' {
                '?'
            } else {
                ch
            }
        }));
        out.push('\n');
    }
    out.push_str(rest);
    out
}
