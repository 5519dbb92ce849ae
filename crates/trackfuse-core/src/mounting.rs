//! How an AHRS sits on the vehicle: the rotation `C_s^b` from the device's
//! axes s to the body frame b (x right, y forward, z up;
//! `docs/conventions.md`).

use nalgebra::Matrix3;

/// How an AHRS sits on the vehicle: a preset or the matrix `C_s^b`
/// (`v^b = C_s^b v^s`; its rows are the b axes written in device axes).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mounting {
    /// Device x right, y forward, z up: b itself.
    Rfu,
    /// Device x forward, y left, z up.
    Flu,
    /// Device x forward, y right, z down.
    Frd,
    /// Any proper rotation `C_s^b`.
    Matrix(Matrix3<f64>),
}

impl Mounting {
    pub const PRESETS: [(&'static str, Mounting); 3] = [
        ("rfu", Mounting::Rfu),
        ("flu", Mounting::Flu),
        ("frd", Mounting::Frd),
    ];

    /// A preset by name (`rfu`, `flu`, `frd`).
    pub fn preset(name: &str) -> Option<Self> {
        Self::PRESETS
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, m)| *m)
    }

    /// `C_s^b`.
    pub fn c_s_b(&self) -> Matrix3<f64> {
        match self {
            Mounting::Rfu => Matrix3::identity(),
            Mounting::Flu => Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0),
            Mounting::Frd => Matrix3::new(0.0, 1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, -1.0),
            Mounting::Matrix(m) => *m,
        }
    }
}
