//! `[fusion]`: dead-reckoning limits and the filter's noise model.

use nalgebra::Vector3;
use toml::Spanned;

use super::diagnostics::Checker;
use super::ranges;
use super::raw;

/// Standard gravity g0, m/s^2: the unit behind `ug` and `mg` in the noise
/// keys (a fixed conversion factor, not the site's gravity).
pub const STANDARD_GRAVITY: f64 = 9.806_65;

/// `[fusion]`: dead-reckoning limits and the filter's noise model, in the
/// units of the file (see [`Config::engine_config`](super::Config::engine_config) for SI).
#[derive(Debug, Clone, PartialEq)]
pub struct FusionConfig {
    pub max_dead_reckoning_s: f64,
    /// Reflector position in b relative to the accelerometer centre, m.
    pub lever_arm_m: Vector3<f64>,
    pub tracker_noise_um: f64,
    pub tracker_noise_um_per_m: f64,
    pub accel_noise_ug_per_rthz: f64,
    pub attitude_noise_deg: f64,
    pub accel_bias_mg: f64,
    pub accel_bias_walk_ug_per_rts: f64,
    pub tilt_wander_deg: f64,
    pub tilt_wander_time_s: f64,
    /// The AHRS heading error's 1 sigma (deg) and correlation time (s).
    pub heading_wander_deg: f64,
    pub heading_wander_time_s: f64,
    /// Raise the accelerometer noise above `accel_noise_ug_per_rthz` to
    /// what the vehicle shows (docs/fusion.md).
    pub estimate_accel_noise: bool,
    pub initial_velocity_sigma_mps: f64,
    pub gate_sigma: f64,
    pub reject_reset_s: f64,
}

impl Default for FusionConfig {
    /// The defaults documented in `config/trackfuse.toml`.
    fn default() -> Self {
        Self {
            max_dead_reckoning_s: 10.0,
            lever_arm_m: Vector3::zeros(),
            tracker_noise_um: 15.0,
            tracker_noise_um_per_m: 5.0,
            accel_noise_ug_per_rthz: 100.0,
            attitude_noise_deg: 0.01,
            accel_bias_mg: 5.0,
            accel_bias_walk_ug_per_rts: 10.0,
            tilt_wander_deg: 0.03,
            tilt_wander_time_s: 60.0,
            heading_wander_deg: 1.0,
            heading_wander_time_s: 30.0,
            estimate_accel_noise: true,
            initial_velocity_sigma_mps: 5.0,
            gate_sigma: 5.0,
            reject_reset_s: 0.5,
        }
    }
}

/// `[fusion]`: every key its default unless given, each checked against
/// its range.
pub(super) fn validate(c: &mut Checker<'_>, f: &raw::Fusion) -> FusionConfig {
    let d = FusionConfig::default();
    let lever_arm_m = lever_arm(c, &f.lever_arm_m, d.lever_arm_m);
    FusionConfig {
        max_dead_reckoning_s: c.real(
            &f.max_dead_reckoning_s,
            &ranges::FUSION_MAX_DEAD_RECKONING_S,
            d.max_dead_reckoning_s,
        ),
        lever_arm_m,
        tracker_noise_um: c.real(
            &f.tracker_noise_um,
            &ranges::FUSION_TRACKER_NOISE_UM,
            d.tracker_noise_um,
        ),
        tracker_noise_um_per_m: c.real(
            &f.tracker_noise_um_per_m,
            &ranges::FUSION_TRACKER_NOISE_UM_PER_M,
            d.tracker_noise_um_per_m,
        ),
        accel_noise_ug_per_rthz: c.real(
            &f.accel_noise_ug_per_rthz,
            &ranges::FUSION_ACCEL_NOISE_UG_PER_RTHZ,
            d.accel_noise_ug_per_rthz,
        ),
        attitude_noise_deg: c.real(
            &f.attitude_noise_deg,
            &ranges::FUSION_ATTITUDE_NOISE_DEG,
            d.attitude_noise_deg,
        ),
        accel_bias_mg: c.real(
            &f.accel_bias_mg,
            &ranges::FUSION_ACCEL_BIAS_MG,
            d.accel_bias_mg,
        ),
        accel_bias_walk_ug_per_rts: c.real(
            &f.accel_bias_walk_ug_per_rts,
            &ranges::FUSION_ACCEL_BIAS_WALK_UG_PER_RTS,
            d.accel_bias_walk_ug_per_rts,
        ),
        tilt_wander_deg: c.real(
            &f.tilt_wander_deg,
            &ranges::FUSION_TILT_WANDER_DEG,
            d.tilt_wander_deg,
        ),
        tilt_wander_time_s: c.real(
            &f.tilt_wander_time_s,
            &ranges::FUSION_TILT_WANDER_TIME_S,
            d.tilt_wander_time_s,
        ),
        heading_wander_deg: c.real(
            &f.heading_wander_deg,
            &ranges::FUSION_HEADING_WANDER_DEG,
            d.heading_wander_deg,
        ),
        heading_wander_time_s: c.real(
            &f.heading_wander_time_s,
            &ranges::FUSION_HEADING_WANDER_TIME_S,
            d.heading_wander_time_s,
        ),
        estimate_accel_noise: f.estimate_accel_noise.unwrap_or(d.estimate_accel_noise),
        initial_velocity_sigma_mps: c.real(
            &f.initial_velocity_sigma_mps,
            &ranges::FUSION_INITIAL_VELOCITY_SIGMA_MPS,
            d.initial_velocity_sigma_mps,
        ),
        gate_sigma: c.real(&f.gate_sigma, &ranges::FUSION_GATE_SIGMA, d.gate_sigma),
        reject_reset_s: c.real(
            &f.reject_reset_s,
            &ranges::FUSION_REJECT_RESET_S,
            d.reject_reset_s,
        ),
    }
}

/// `lever_arm_m`: three numbers, each in its range; the default (with an
/// error) otherwise.
fn lever_arm(
    c: &mut Checker<'_>,
    lever_arm_m: &Option<Spanned<Vec<f64>>>,
    default: Vector3<f64>,
) -> Vector3<f64> {
    match lever_arm_m {
        None => default,
        Some(v) => {
            let xs = v.get_ref();
            let range = &ranges::FUSION_LEVER_ARM_M;
            if xs.len() != 3 {
                c.push(
                    v.span(),
                    range.key,
                    format!(
                        "expected 3 numbers [x, y, z] in metres; found {} numbers",
                        xs.len()
                    ),
                );
                default
            } else if let Some(x) = xs.iter().find(|x| !range.bounds.contains(**x)) {
                c.push(v.span(), range.key, range.out_of_range(format!("{x:?}")));
                default
            } else {
                Vector3::new(xs[0], xs[1], xs[2])
            }
        }
    }
}
