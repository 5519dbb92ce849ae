//! `[ahrs]`: the AHRS serial device and how it is mounted; the text form
//! of a mounting (`decode --mounting`, `simulate`'s config).

use std::path::PathBuf;

use nalgebra::Matrix3;
use serde::Deserialize;
use toml::Spanned;

use trackfuse_core::mounting::Mounting;
use trackfuse_protocol::device::AhrsProtocol;

use super::diagnostics::{Checker, quoted};
use super::ranges;
use super::raw;
use super::rotation::check_rotation;

/// `[ahrs]`: the AHRS serial device.
#[derive(Debug, Clone, PartialEq)]
pub struct AhrsConfig {
    pub device: PathBuf,
    pub baud: u32,
    pub protocol: AhrsProtocol,
    pub latency_ms: f64,
    /// The mounting given in the config; `None` means the protocol's
    /// default (see [`AhrsConfig::c_s_b`]).
    pub mounting: Option<Mounting>,
}

impl Default for AhrsConfig {
    fn default() -> Self {
        Self {
            device: PathBuf::from("/dev/ttyUSB0"),
            baud: 115_200,
            protocol: AhrsProtocol::Text,
            latency_ms: 0.0,
            mounting: None,
        }
    }
}

impl AhrsConfig {
    /// The mounting in effect: the configured one, else the protocol's
    /// default.
    pub fn mounting(&self) -> Mounting {
        self.mounting
            .unwrap_or_else(|| self.protocol.default_mounting())
    }

    /// `C_s^b` of the mounting in effect: `v^b = C_s^b v^s`.
    pub fn c_s_b(&self) -> Matrix3<f64> {
        self.mounting().c_s_b()
    }
}

/// Parses what `decode --mounting` takes: a preset name, or a matrix by rows
/// in TOML array syntax such as `[[0, -1, 0], [1, 0, 0], [0, 0, 1]]`, which
/// must be a proper rotation (it is projected onto the nearest one).
pub fn parse_mounting(s: &str) -> Result<Mounting, String> {
    let s = s.trim();
    if let Some(m) = Mounting::preset(s) {
        return Ok(m);
    }
    #[derive(Deserialize)]
    struct Wrapper {
        m: Vec<Vec<f64>>,
    }
    let rows = toml::from_str::<Wrapper>(&format!("m = {s}"))
        .map_err(|_| {
            format!("{s:?} is not a mounting; expected rfu, flu, frd or a 3x3 matrix by rows")
        })?
        .m;
    check_rotation(&rows).map(Mounting::Matrix)
}

/// The value of an `ahrs.mounting` key that gives this mounting: a quoted
/// preset name, or the matrix by rows.
pub fn mounting_toml(mounting: &Mounting) -> String {
    if let Some((name, _)) = Mounting::PRESETS.iter().find(|(_, m)| m == mounting) {
        return format!("\"{name}\"");
    }
    let m = mounting.c_s_b();
    let row = |i: usize| format!("[{:?}, {:?}, {:?}]", m[(i, 0)], m[(i, 1)], m[(i, 2)]);
    format!("[{}, {}, {}]", row(0), row(1), row(2))
}

/// `[ahrs]`: every key its default unless given; the protocol by name, the
/// mounting a preset or a proper rotation.
pub(super) fn validate(c: &mut Checker<'_>, a: &raw::Ahrs) -> AhrsConfig {
    let d = AhrsConfig::default();
    let device = match &a.device {
        None => d.device.clone(),
        Some(v) => {
            if v.get_ref().trim().is_empty() {
                c.push(
                    v.span(),
                    "ahrs.device",
                    "empty; expected the path of a serial device".to_string(),
                );
            }
            PathBuf::from(v.get_ref())
        }
    };
    let baud =
        u32::try_from(c.integer(&a.baud, &ranges::AHRS_BAUD, d.baud.into())).unwrap_or(d.baud);
    let protocol = match &a.protocol {
        None => d.protocol,
        Some(v) => AhrsProtocol::from_name(v.get_ref()).unwrap_or_else(|| {
            let names: Vec<&str> = AhrsProtocol::ALL.iter().map(|p| p.as_str()).collect();
            c.push(
                v.span(),
                "ahrs.protocol",
                format!(
                    "{:?} is not an AHRS protocol; expected one of {}",
                    v.get_ref(),
                    quoted(&names)
                ),
            );
            d.protocol
        }),
    };
    let mounting = mounting(c, &a.mounting);
    AhrsConfig {
        device,
        baud,
        protocol,
        latency_ms: c.real(&a.latency_ms, &ranges::AHRS_LATENCY_MS, d.latency_ms),
        mounting,
    }
}

/// `mounting`: a preset name or a 3x3 proper rotation by rows; `None`
/// (the protocol's default) when absent or wrong (then with an error).
fn mounting(c: &mut Checker<'_>, mounting: &Option<Spanned<raw::Mounting>>) -> Option<Mounting> {
    match mounting {
        None => None,
        Some(v) => match v.get_ref() {
            raw::Mounting::Preset(name) => Mounting::preset(name).or_else(|| {
                c.push(
                    v.span(),
                    "ahrs.mounting",
                    format!("{name:?} is not a mounting preset; expected \"rfu\", \"flu\", \"frd\" or a 3x3 matrix by rows"),
                );
                None
            }),
            raw::Mounting::Matrix(rows) => match check_rotation(rows) {
                Ok(m) => Some(Mounting::Matrix(m)),
                Err(msg) => {
                    c.push(v.span(), "ahrs.mounting", msg);
                    None
                }
            },
        },
    }
}
