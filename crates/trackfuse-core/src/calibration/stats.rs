//! Statistics of the per-pose angles (the paper's Table 3) and small
//! helpers on angles.

use crate::conventions::Table2Angles;
use nalgebra::Matrix3;

/// An angle wrapped to (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let w = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if w <= -std::f64::consts::PI {
        w + std::f64::consts::TAU
    } else {
        w
    }
}

/// Table 3's columns for one angle, plus both standard deviations (the
/// paper uses the population deviation for yaw and pitch and the sample
/// deviation for roll).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AngleStats {
    pub n: usize,
    pub max: f64,
    pub min: f64,
    pub mean: f64,
    /// Divides by n.
    pub sd_population: f64,
    /// Divides by n - 1 (NaN for a single value).
    pub sd_sample: f64,
}

impl AngleStats {
    /// Statistics of angles (radians) that may straddle +-pi: they are
    /// unwrapped around the first value before anything is computed.
    pub fn of(values: &[f64]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self {
                n,
                max: f64::NAN,
                min: f64::NAN,
                mean: f64::NAN,
                sd_population: f64::NAN,
                sd_sample: f64::NAN,
            };
        }
        let r = values[0];
        let v: Vec<f64> = values.iter().map(|&a| r + wrap_pi(a - r)).collect();
        let mean = v.iter().sum::<f64>() / n as f64;
        let ss: f64 = v.iter().map(|a| (a - mean).powi(2)).sum();
        let sd_sample = if n > 1 {
            (ss / (n - 1) as f64).sqrt()
        } else {
            f64::NAN
        };
        Self {
            n,
            max: v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            min: v.iter().copied().fold(f64::INFINITY, f64::min),
            mean: wrap_pi(mean),
            sd_population: (ss / n as f64).sqrt(),
            sd_sample,
        }
    }

    /// The same statistics with every angle in degrees.
    pub fn to_deg(self) -> Self {
        Self {
            n: self.n,
            max: self.max.to_degrees(),
            min: self.min.to_degrees(),
            mean: self.mean.to_degrees(),
            sd_population: self.sd_population.to_degrees(),
            sd_sample: self.sd_sample.to_degrees(),
        }
    }
}

/// The Table 2 angles of each matrix (as given, orthogonal or not) and
/// Table 3's statistics of yaw, pitch and roll.
pub fn table2_statistics(matrices: &[Matrix3<f64>]) -> (Vec<Table2Angles>, [AngleStats; 3]) {
    let angles: Vec<Table2Angles> = matrices.iter().map(Table2Angles::from_c_g_n).collect();
    let col =
        |f: fn(&Table2Angles) -> f64| AngleStats::of(&angles.iter().map(f).collect::<Vec<_>>());
    let stats = [col(|a| a.yaw), col(|a| a.pitch), col(|a| a.roll)];
    (angles, stats)
}

/// The q-quantile (0..=1) of values, by linear interpolation between order
/// statistics (NaN for no values).
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return f64::NAN;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    v[lo] + (v[hi] - v[lo]) * (pos - lo as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_and_straddling_statistics() {
        assert!((wrap_pi(3.0 * std::f64::consts::PI) - std::f64::consts::PI).abs() < 1e-12);
        assert!((wrap_pi(-0.5) + 0.5).abs() < 1e-15);
        let a = [179.0f64, -179.0, 178.0].map(f64::to_radians);
        let s = AngleStats::of(&a).to_deg();
        assert!((s.mean - 179.333_333_333).abs() < 1e-6, "{}", s.mean);
        assert!((s.max - 181.0).abs() < 1e-9 && (s.min - 178.0).abs() < 1e-9);
    }

    #[test]
    fn deviations_population_and_sample() {
        let s = AngleStats::of(&[1.0, 2.0, 3.0, 4.0]);
        assert!((s.sd_population - 1.25f64.sqrt()).abs() < 1e-15);
        assert!((s.sd_sample - (5.0f64 / 3.0).sqrt()).abs() < 1e-15);
        assert!(AngleStats::of(&[1.0]).sd_sample.is_nan());
    }

    #[test]
    fn quantiles() {
        let v: Vec<f64> = (0..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.95), 95.0);
        assert_eq!(quantile(&[3.0, 1.0], 0.5), 2.0);
    }
}
