//! The TOML configuration (`docs/config.md`) and the alignment file
//! that `trackfuse calibrate` writes (section 6).
//!
//! Two layers, so that the rest of the program never sees an unchecked
//! value and the user always sees every mistake at once:
//!
//! - private `raw` serde structs (`raw.rs`) mirror the file exactly: every
//!   table is `deny_unknown_fields`, and every value is wrapped in
//!   [`toml::Spanned`] so that a range check can name the line and column
//!   of the value;
//! - the public, validated [`Config`] holds typed values (socket addresses,
//!   protocol enums, rotation matrices) with the documented defaults filled
//!   in.
//!
//! [`load`] goes from text to [`Config`]. A TOML syntax error, an unknown key
//! or a value of the wrong type stops parsing and is reported alone (there is
//! no reliable document to check after it); otherwise every semantic problem
//! is collected and reported together, as `check-config` promises.
//!
//! One file a job, one file a section (each with its struct, its defaults
//! and its `validate`); this module is their façade, so the rest of the
//! program names everything as `config::X`:
//!
//! | file | what |
//! |---|---|
//! | `mod.rs` | [`Config`], [`load`], [`parse`], the validation of the whole file, [`Config::engine_config`] |
//! | `raw.rs` | the serde mirror of the file |
//! | `ranges.rs` | [`ranges`]: the range of every numeric key, [`Bounds`], [`KeyRange`], time and rate conversions |
//! | `diagnostics.rs` | the checker that collects every problem at its line and column; toml errors with their key path; [`line_column`] |
//! | `rotation.rs` | rotations by rows: checked, projected exactly |
//! | `paths.rs` | files the config names: resolved paths, secrets readable by their owner only |
//! | `site.rs`, `alignment.rs`, `fusion.rs`, `tracker.rs`, `ahrs.rs`, `output.rs`, `simulator.rs`, `record.rs`, `health.rs`, `mqtt.rs` | one section each |
//! | `alignment_file.rs` | [`AlignmentFile`]: `ALIGN.toml`, read and written |

mod ahrs;
mod alignment;
mod alignment_file;
mod diagnostics;
mod fusion;
mod health;
mod mqtt;
mod output;
mod paths;
pub mod ranges;
mod raw;
mod record;
mod rotation;
mod simulator;
mod site;
mod tracker;

use std::path::Path;

use trackfuse_core::earth::Earth;
use trackfuse_core::engine::EngineConfig;
use trackfuse_core::filter::NoiseModel;

use crate::error::InputError;
use diagnostics::{Checker, file_error, toml_error};

pub use ahrs::{AhrsConfig, mounting_toml, parse_mounting};
pub use alignment::{AlignmentConfig, AlignmentSource};
pub use alignment_file::{
    AlignmentBody, AlignmentDrive, AlignmentFile, AlignmentMethod, AlignmentStation, AnglesDeg,
};
pub use diagnostics::line_column;
pub use fusion::{FusionConfig, STANDARD_GRAVITY};
pub use health::{DEFAULT_HEALTH_SOCKET, HealthConfig, MAX_SOCKET_PATH};
pub use mqtt::{FileProblem, MqttConfig};
pub use output::{OutputConfig, read_auth_key};
pub use ranges::{Bounds, KeyRange, nanos_from_ms, nanos_from_secs, period_of_rate};
pub use record::RecordConfig;
pub use rotation::{ROTATION_TOLERANCE, matrix_to_rows, rows_to_matrix};
pub use simulator::{SCENARIO_NAMES, SimulatorConfig};
pub use site::SiteConfig;
pub use tracker::{LATENCY_WALK_S_PER_RTS, TrackerConfig};

/// A validated configuration, every default filled in.
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    pub site: SiteConfig,
    pub alignment: AlignmentConfig,
    pub fusion: FusionConfig,
    pub tracker: TrackerConfig,
    pub ahrs: AhrsConfig,
    pub output: OutputConfig,
    /// `[simulator]`: when present, `run` starts the built-in simulated
    /// devices and reads them instead of `tracker.connect` and
    /// `ahrs.device`.
    pub simulator: Option<SimulatorConfig>,
    /// `[record]`: when present, the daemon writes what it fused as
    /// A.csv / T.csv into `dir`.
    pub record: Option<RecordConfig>,
    /// `[health]`: when present, the daemon serves its metrics
    /// (`docs/health.md`).
    pub health: Option<HealthConfig>,
    /// `[mqtt]`: when present, the daemon publishes VDA 5050 to an MQTT
    /// broker (`docs/mqtt.md`).
    pub mqtt: Option<MqttConfig>,
}

/// Reads, parses and validates the config file at `path`. On failure every
/// problem found is returned, each with its line and column.
pub fn load(path: &Path) -> Result<Config, Vec<InputError>> {
    let text = crate::files::read_text_bounded(path, crate::files::MAX_CONFIG_BYTES)
        .map_err(|e| vec![file_error(path, format!("config file: {e}"))])?;
    parse(&text, path)
}

/// Parses and validates config text; `path` names the file in messages and
/// is the base for a relative `alignment.file`.
pub fn parse(text: &str, path: &Path) -> Result<Config, Vec<InputError>> {
    let raw: raw::Config = toml::from_str(text).map_err(|e| vec![toml_error(&e, text, path)])?;
    validate(raw, text, path)
}

/// Every section checked, in the order of the file's documentation, every
/// problem recorded; the config only if there were none.
fn validate(raw: raw::Config, text: &str, path: &Path) -> Result<Config, Vec<InputError>> {
    let mut c = Checker::new(path, text);
    let site = site::validate(&mut c, &raw.site);
    let alignment = alignment::validate(&mut c, &raw.alignment, path);
    let fusion = fusion::validate(&mut c, &raw.fusion);
    let tracker = tracker::validate(&mut c, &raw.tracker);
    let ahrs = ahrs::validate(&mut c, &raw.ahrs);
    let output = output::validate(&mut c, &raw.output, path);
    let simulator = raw
        .simulator
        .as_ref()
        .map(|s| simulator::validate(&mut c, s));
    let record = raw
        .record
        .as_ref()
        .map(|r| record::validate(&mut c, r, path));
    let health = raw
        .health
        .as_ref()
        .map(|h| health::validate(&mut c, h, path));
    let mqtt = raw.mqtt.as_ref().map(|m| mqtt::validate(&mut c, m, path));
    match alignment {
        Some(alignment) => c.finish(Config {
            site,
            alignment,
            fusion,
            tracker,
            ahrs,
            output,
            simulator,
            record,
            health,
            mqtt,
        }),
        // alignment::validate always records why it has no alignment.
        None => c.finish_err(),
    }
}

impl Config {
    /// The engine's configuration in SI units. The time keys of a
    /// validated config convert to nanoseconds exactly (their ranges see to
    /// it); [`Config::try_engine_config`] says so for any other.
    pub fn engine_config(&self) -> EngineConfig {
        self.engine_config_and_overflow().0
    }

    /// [`Config::engine_config`], or the key whose time does not convert
    /// to nanoseconds (only a config built in code, never a validated one).
    pub fn try_engine_config(&self) -> Result<EngineConfig, String> {
        match self.engine_config_and_overflow() {
            (cfg, None) => Ok(cfg),
            (_, Some(key)) => Err(format!(
                "{key} does not convert to nanoseconds (expected {})",
                ranges::ALL
                    .iter()
                    .find(|r| r.key == key)
                    .map_or_else(String::new, |r| r.bounds.describe())
            )),
        }
    }

    /// The engine config, times that do not convert set to `i64::MAX`
    /// (the longest), and the first key that did not.
    fn engine_config_and_overflow(&self) -> (EngineConfig, Option<&'static str>) {
        let f = &self.fusion;
        let micro_g = 1e-6 * STANDARD_GRAVITY;
        let mut overflow = None;
        let mut ns = |key: &'static str, converted: Option<i64>| {
            converted.unwrap_or_else(|| {
                overflow.get_or_insert(key);
                i64::MAX
            })
        };
        let cfg = EngineConfig {
            earth: Earth::new(
                self.site.latitude_deg.to_radians(),
                self.site.height_m,
                self.site.gravity_mps2,
            ),
            c_g_n: self.alignment.c_g_n,
            lever_arm_b: f.lever_arm_m,
            tracker_timeout_ns: ns(
                ranges::TRACKER_TIMEOUT_MS.key,
                nanos_from_ms(self.tracker.timeout_ms),
            ),
            max_dead_reckoning_ns: ns(
                ranges::FUSION_MAX_DEAD_RECKONING_S.key,
                nanos_from_secs(f.max_dead_reckoning_s),
            ),
            tracker_noise_m: f.tracker_noise_um * 1e-6,
            tracker_noise_per_m: f.tracker_noise_um_per_m * 1e-6,
            gate: f.gate_sigma,
            reject_reset_ns: ns(
                ranges::FUSION_REJECT_RESET_S.key,
                nanos_from_secs(f.reject_reset_s),
            ),
            noise: NoiseModel {
                accel_density: f.accel_noise_ug_per_rthz * micro_g,
                attitude_white: f.attitude_noise_deg.to_radians(),
                bias_initial: f.accel_bias_mg * 1e-3 * STANDARD_GRAVITY,
                bias_walk: f.accel_bias_walk_ug_per_rts * micro_g,
                tilt_sigma: f.tilt_wander_deg.to_radians(),
                tilt_time: f.tilt_wander_time_s,
                heading_sigma: f.heading_wander_deg.to_radians(),
                heading_time: f.heading_wander_time_s,
                velocity_initial: f.initial_velocity_sigma_mps,
            },
            time_offset: self.tracker.time_offset_model(0.0),
            estimate_accel_noise: f.estimate_accel_noise,
        };
        (cfg, overflow)
    }
}

#[cfg(test)]
mod tests;
