//! The alignment file (`docs/calibration.md`): `ALIGN.toml`, which
//! `trackfuse calibrate` writes and the config's `alignment.file` names.

use std::path::Path;

use nalgebra::Matrix3;
use serde::{Deserialize, Serialize};
use toml::Spanned;

use super::diagnostics::{Checker, file_error, toml_error};
use super::rotation::rows_to_matrix;
use crate::error::InputError;

/// How `calibrate` estimated the alignment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AlignmentMethod {
    /// All stations and C_t^b by one least-squares fit.
    Joint,
    /// The paper's step-by-step procedure.
    Paper,
    /// One station's C_g^n from a drive (no C_t^b; a `[drive]` table).
    Drive,
}

impl AlignmentMethod {
    pub fn as_str(self) -> &'static str {
        match self {
            AlignmentMethod::Joint => "joint",
            AlignmentMethod::Paper => "paper",
            AlignmentMethod::Drive => "drive",
        }
    }
}

/// `ALIGN.toml`, the output of `trackfuse calibrate` and an input of the
/// config's `alignment.file`. Matrices are rows (`m[i][j]` = row i, column
/// j); `toml::to_string` writes every f64 with full (round-trip) precision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlignmentFile {
    pub method: AlignmentMethod,
    /// `C_t^b`: from the turntable methods; a drive does not estimate it.
    pub body: Option<AlignmentBody>,
    pub stations: Vec<AlignmentStation>,
    /// What a drive found besides `C_g^n` (method `drive` only).
    pub drive: Option<AlignmentDrive>,
}

/// `[drive]`: the by-products of `calibrate --method drive`, each with its
/// 1-sigma uncertainty.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlignmentDrive {
    /// The reflector relative to the accelerometer centre, in b, m (what
    /// `fusion.lever_arm_m` takes); z as given, not estimated (sigma 0).
    pub lever_arm_m: [f64; 3],
    pub lever_arm_sigma_m: [f64; 3],
    /// The accelerometer bias in b, m/s^2.
    pub accel_bias_mps2: [f64; 3],
    pub accel_bias_sigma_mps2: [f64; 3],
    /// A fix stamped t saw the reflector at t minus this, ms: to add to
    /// `tracker.latency_ms`.
    pub time_offset_ms: f64,
    pub time_offset_sigma_ms: f64,
}

/// `[body]`: the target-board-to-body rotation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlignmentBody {
    /// `C_t^b` by rows, a proper rotation.
    pub c_t_b: [[f64; 3]; 3],
    /// Orthogonality residual of the raw estimate, before projection.
    pub orthogonality_residual: f64,
}

/// One `[[stations]]` entry: one placement of the tracker.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AlignmentStation {
    pub name: String,
    /// `C_g^n` by rows, a proper rotation.
    pub c_g_n: [[f64; 3]; 3],
    /// Table 2 angles of `c_g_n` (docs/paper-notes.md), degrees.
    pub euler_deg: AnglesDeg,
    /// 1-sigma uncertainty of those angles, degrees.
    pub sigma_deg: AnglesDeg,
    /// Pose rows used (0: C_g^n from the turntable rows).
    pub poses: u32,
}

/// Yaw, pitch and roll in degrees (written as an inline table).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnglesDeg {
    pub yaw: f64,
    pub pitch: f64,
    pub roll: f64,
}

impl AlignmentStation {
    pub fn c_g_n_matrix(&self) -> Matrix3<f64> {
        rows_to_matrix(&self.c_g_n)
    }
}

impl AlignmentBody {
    pub fn c_t_b_matrix(&self) -> Matrix3<f64> {
        rows_to_matrix(&self.c_t_b)
    }
}

/// The serde mirror of the alignment file: what the user wrote, with the
/// spans of what is checked. (The names are serde's in its messages:
/// "expected struct Station".)
mod raw {
    use super::{AlignmentMethod, AnglesDeg};
    use serde::Deserialize;
    use toml::Spanned;

    /// The alignment file, as written.
    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct AlignmentFile {
        pub method: Spanned<AlignmentMethod>,
        pub body: Option<Spanned<Body>>,
        pub stations: Vec<Station>,
        pub drive: Option<Spanned<super::AlignmentDrive>>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Body {
        pub c_t_b: Spanned<Vec<Vec<f64>>>,
        pub orthogonality_residual: Spanned<f64>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Station {
        pub name: Spanned<String>,
        pub c_g_n: Spanned<Vec<Vec<f64>>>,
        pub euler_deg: AnglesDeg,
        pub sigma_deg: AnglesDeg,
        pub poses: u32,
    }
}

/// The turntable methods write `[body]` and no `[drive]`; a drive the
/// other way round.
fn check_method_tables(c: &mut Checker<'_>, raw: &raw::AlignmentFile, method: AlignmentMethod) {
    let span = raw.method.span();
    match (method, &raw.body, &raw.drive) {
        (AlignmentMethod::Drive, Some(body), _) => c.push(
            body.span(),
            "body",
            "a drive does not estimate C_t^b; method \"drive\" has no [body]".to_string(),
        ),
        (AlignmentMethod::Drive, None, None) => c.push(
            span,
            "drive",
            "missing; method \"drive\" needs a [drive] table".to_string(),
        ),
        (AlignmentMethod::Joint | AlignmentMethod::Paper, None, _) => c.push(
            span,
            "body",
            format!("missing; method {:?} needs a [body] table", method.as_str()),
        ),
        (AlignmentMethod::Joint | AlignmentMethod::Paper, Some(_), Some(drive)) => c.push(
            drive.span(),
            "drive",
            format!("only for method \"drive\", not {:?}", method.as_str()),
        ),
        _ => {}
    }
    if let Some(d) = &raw.drive {
        let d = d.get_ref();
        let numbers = d
            .lever_arm_m
            .iter()
            .chain(&d.lever_arm_sigma_m)
            .chain(&d.accel_bias_mps2)
            .chain(&d.accel_bias_sigma_mps2)
            .chain([&d.time_offset_ms, &d.time_offset_sigma_ms]);
        if numbers.into_iter().any(|v| !v.is_finite()) {
            c.push(
                raw.drive.as_ref().map_or(0..0, Spanned::span),
                "drive",
                "every value must be a finite number".to_string(),
            );
        }
    }
}

impl AlignmentFile {
    /// Reads and checks an alignment file: valid TOML of this layout, every
    /// matrix a proper rotation within [`ROTATION_TOLERANCE`](super::ROTATION_TOLERANCE), station names
    /// unique and not empty. Errors name the file and line.
    pub fn load(path: &Path) -> Result<AlignmentFile, Vec<InputError>> {
        let text = crate::files::read_text_bounded(path, crate::files::MAX_CONFIG_BYTES)
            .map_err(|e| vec![file_error(path, format!("alignment file: {e}"))])?;
        Self::parse(&text, path)
    }

    /// [`AlignmentFile::load`] from text; `path` names the file in messages.
    pub fn parse(text: &str, path: &Path) -> Result<AlignmentFile, Vec<InputError>> {
        let raw: raw::AlignmentFile =
            toml::from_str(text).map_err(|e| vec![toml_error(&e, text, path)])?;
        let mut c = Checker::new(path, text);
        // Keep the matrices as written (only checked): the file is the
        // record of what calibrate produced.
        fn keep(c: &mut Checker<'_>, rows: &Spanned<Vec<Vec<f64>>>, field: &str) -> [[f64; 3]; 3] {
            match c.rotation(rows, field) {
                Some(_) => std::array::from_fn(|i| std::array::from_fn(|j| rows.get_ref()[i][j])),
                None => [[0.0; 3]; 3],
            }
        }
        let body = raw.body.as_ref().map(|b| {
            let b = b.get_ref();
            let c_t_b = keep(&mut c, &b.c_t_b, "body.c_t_b");
            let res = &b.orthogonality_residual;
            if !(res.get_ref().is_finite() && *res.get_ref() >= 0.0) {
                c.push(
                    res.span(),
                    "body.orthogonality_residual",
                    format!(
                        "{} is out of range; expected a finite number >= 0",
                        res.get_ref()
                    ),
                );
            }
            AlignmentBody {
                c_t_b,
                orthogonality_residual: *res.get_ref(),
            }
        });
        let method = *raw.method.get_ref();
        check_method_tables(&mut c, &raw, method);
        if raw.stations.is_empty() {
            c.push(
                0..0,
                "stations",
                "no stations; expected at least one [[stations]] table".to_string(),
            );
        }
        let mut stations = Vec::with_capacity(raw.stations.len());
        for (i, st) in raw.stations.iter().enumerate() {
            let name = st.name.get_ref();
            if name.trim().is_empty() {
                c.push(
                    st.name.span(),
                    &format!("stations[{i}].name"),
                    "empty; expected a station name".to_string(),
                );
            } else if raw.stations[..i].iter().any(|o| o.name.get_ref() == name) {
                c.push(
                    st.name.span(),
                    &format!("stations[{i}].name"),
                    format!("station {name:?} appears more than once"),
                );
            }
            let c_g_n = keep(&mut c, &st.c_g_n, &format!("stations[{i}].c_g_n"));
            stations.push(AlignmentStation {
                name: name.clone(),
                c_g_n,
                euler_deg: st.euler_deg,
                sigma_deg: st.sigma_deg,
                poses: st.poses,
            });
        }
        c.finish(AlignmentFile {
            method,
            body,
            stations,
            drive: raw.drive.map(Spanned::into_inner),
        })
    }

    /// The station called `name`.
    pub fn station(&self, name: &str) -> Option<&AlignmentStation> {
        self.stations.iter().find(|s| s.name == name)
    }

    /// The file in exactly the layout of `docs/calibration.md`, "ALIGN.toml", with the
    /// angle tables inline and a comment per key. (`toml::to_string` of this
    /// struct gives the same document, but writes `euler_deg` and
    /// `sigma_deg` as `[stations.euler_deg]` sub-tables, since the toml
    /// serializer never inlines a struct.) Every value goes through the toml
    /// value serializer, so strings are escaped and floats keep full
    /// round-trip precision.
    pub fn to_toml_string(&self) -> String {
        use std::fmt::Write;

        // A matrix one row per line, so that a diff shows which row moved.
        let matrix = |m: &[[f64; 3]; 3]| {
            let rows: Vec<String> = m
                .iter()
                .map(|r| format!("    {},\n", toml_value(r)))
                .collect();
            format!("[\n{}]", rows.concat())
        };
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# trackfuse alignment file, written by `trackfuse calibrate`."
        );
        let _ = writeln!(s, "method = {}", toml_value(self.method.as_str()));
        if let Some(body) = &self.body {
            let _ = writeln!(s, "\n[body]");
            let _ = writeln!(s, "# C_t^b by rows, a proper rotation.");
            let _ = writeln!(s, "c_t_b = {}", matrix(&body.c_t_b));
            let _ = writeln!(
                s,
                "# Orthogonality residual of the raw estimate, before projection."
            );
            let _ = writeln!(
                s,
                "orthogonality_residual = {}",
                toml_value(&body.orthogonality_residual)
            );
        }
        if let Some(d) = &self.drive {
            write_drive(&mut s, d);
        }
        for st in &self.stations {
            let _ = writeln!(s, "\n[[stations]]");
            let _ = writeln!(s, "name = {}", toml_value(st.name.as_str()));
            let _ = writeln!(s, "# C_g^n by rows, a proper rotation.");
            let _ = writeln!(s, "c_g_n = {}", matrix(&st.c_g_n));
            let _ = writeln!(
                s,
                "# Its Table 2 angles (paper-notes.md) and their 1-sigma uncertainty, degrees."
            );
            let _ = writeln!(s, "euler_deg = {}", toml_value(&st.euler_deg));
            let _ = writeln!(s, "sigma_deg = {}", toml_value(&st.sigma_deg));
            let _ = writeln!(
                s,
                "{}",
                if self.method == AlignmentMethod::Drive {
                    "# Pose rows used (0: C_g^n from a drive)."
                } else {
                    "# Pose rows used (0: C_g^n from the turntable rows)."
                }
            );
            let _ = writeln!(s, "poses = {}", st.poses);
        }
        s
    }
}

/// `[drive]` in the layout of `docs/calibration.md`, "ALIGN.toml".
fn write_drive(s: &mut String, d: &AlignmentDrive) {
    use std::fmt::Write;

    let _ = writeln!(s, "\n[drive]");
    let _ = writeln!(
        s,
        "# The reflector relative to the accelerometer centre, in b, m (fusion.lever_arm_m),\n# and its 1-sigma; z as given to calibrate, not estimated."
    );
    let _ = writeln!(s, "lever_arm_m = {}", toml_value(&d.lever_arm_m));
    let _ = writeln!(
        s,
        "lever_arm_sigma_m = {}",
        toml_value(&d.lever_arm_sigma_m)
    );
    let _ = writeln!(s, "# The accelerometer bias in b, m/s^2, and its 1-sigma.");
    let _ = writeln!(s, "accel_bias_mps2 = {}", toml_value(&d.accel_bias_mps2));
    let _ = writeln!(
        s,
        "accel_bias_sigma_mps2 = {}",
        toml_value(&d.accel_bias_sigma_mps2)
    );
    let _ = writeln!(
        s,
        "# A fix stamped t saw the reflector at t minus this (add it to tracker.latency_ms), ms."
    );
    let _ = writeln!(s, "time_offset_ms = {}", toml_value(&d.time_offset_ms));
    let _ = writeln!(
        s,
        "time_offset_sigma_ms = {}",
        toml_value(&d.time_offset_sigma_ms)
    );
}

/// One value as TOML, through the toml value serializer: strings escaped,
/// floats with full round-trip precision.
fn toml_value<T: Serialize + ?Sized>(v: &T) -> String {
    let mut s = String::new();
    // Serialising plain numbers, strings and arrays cannot fail.
    let _ = v.serialize(toml::ser::ValueSerializer::new(&mut s));
    s
}
