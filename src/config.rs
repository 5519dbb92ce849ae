//! The TOML configuration (`docs/config.md`) and the alignment file
//! that `trackfuse calibrate` writes (section 6).
//!
//! Two layers, so that the rest of the program never sees an unchecked
//! value and the user always sees every mistake at once:
//!
//! - private `raw` serde structs mirror the file exactly: every table is
//!   `deny_unknown_fields`, and every value is wrapped in [`toml::Spanned`]
//!   so that a range check can name the line and column of the value;
//! - the public, validated [`Config`] holds typed values (socket addresses,
//!   protocol enums, rotation matrices) with the documented defaults filled
//!   in.
//!
//! [`load`] goes from text to [`Config`]. A TOML syntax error, an unknown key
//! or a value of the wrong type stops parsing and is reported alone (there is
//! no reliable document to check after it); otherwise every semantic problem
//! is collected and reported together, as `check-config` promises.

use std::fmt;
use std::net::{Ipv4Addr, Ipv6Addr, SocketAddr};
use std::ops::Range;
use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use toml::Spanned;

use crate::error::{InputError, Location};
use trackfuse_core::conventions::{nearest_rotation, orthonormality_error};
use trackfuse_core::earth::Earth;
use trackfuse_core::engine::EngineConfig;
use trackfuse_core::filter::NoiseModel;
use trackfuse_core::mounting::Mounting;
use trackfuse_core::time_offset::TimeOffsetModel;
use trackfuse_protocol::device::{AhrsProtocol, TrackerProtocol};
use trackfuse_protocol::ip_network::IpNetwork;
use trackfuse_protocol::subscriptions::SubscriptionParams;
use trackfuse_protocol::tracker_text::LengthUnit;

/// Standard gravity g0, m/s^2: the unit behind `ug` and `mg` in the noise
/// keys (a fixed conversion factor, not the site's gravity).
pub const STANDARD_GRAVITY: f64 = 9.806_65;

/// How far from a proper rotation a matrix given in a file may be, as the
/// largest entry of `C^T C - I` and as `|det C - 1|`. Files carry rotations
/// rounded to some digits; anything worse than this is a mistake, not
/// rounding, and is reported rather than silently projected.
pub const ROTATION_TOLERANCE: f64 = 1e-5;

// ---------------------------------------------------------------------------
// The range of every numeric key.
// ---------------------------------------------------------------------------

/// The documented range of a number (a config key's, a command-line
/// flag's): finite and between `min` and `max`, both included unless
/// `open`. A range is there so that every value accepted also runs: no
/// conversion to nanoseconds or to a `Duration` can overflow inside it, and
/// it leaves out what no device reports and no filter can use (a noise of
/// 1e300, a lease of 1e-300 s), not unusual devices.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bounds {
    pub min: f64,
    /// `f64::INFINITY` for "at least `min`".
    pub max: f64,
    /// Both ends excluded: `(min, max)` (the latitude's poles).
    pub open: bool,
    /// Unit after the range in messages ("s", "Hz"; "" for none).
    pub unit: &'static str,
}

impl Bounds {
    /// `[min, max]`.
    pub const fn closed(min: f64, max: f64, unit: &'static str) -> Self {
        Self {
            min,
            max,
            open: false,
            unit,
        }
    }

    /// `(min, max)`.
    pub const fn open(min: f64, max: f64, unit: &'static str) -> Self {
        Self {
            min,
            max,
            open: true,
            unit,
        }
    }

    /// `min` or more.
    pub const fn at_least(min: f64, unit: &'static str) -> Self {
        Self::closed(min, f64::INFINITY, unit)
    }

    /// Whether `x` is finite and inside.
    pub fn contains(&self, x: f64) -> bool {
        x.is_finite()
            && if self.open {
                x > self.min && x < self.max
            } else {
                x >= self.min && x <= self.max
            }
    }

    /// The interval as the docs write it: `[0.001, 3600]`, `(-90, 90)`,
    /// `at least 0`.
    pub fn interval(&self) -> String {
        if self.max == f64::INFINITY {
            format!("at least {}", self.min)
        } else if self.open {
            format!("({}, {})", self.min, self.max)
        } else {
            format!("[{}, {}]", self.min, self.max)
        }
    }

    /// The interval with its unit: `[0.001, 3600] s`.
    pub fn describe(&self) -> String {
        if self.unit.is_empty() {
            self.interval()
        } else {
            format!("{} {}", self.interval(), self.unit)
        }
    }
}

/// A numeric config key and its range. Every key is one constant of
/// [`ranges`], listed in [`ranges::ALL`]; validation takes its range from
/// there, and tests check `config/trackfuse.toml` and the docs against it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KeyRange {
    /// The dotted key, `fusion.gate_sigma`.
    pub key: &'static str,
    /// What the value is, for "expected {what} in {range}": "a time".
    pub what: &'static str,
    pub bounds: Bounds,
}

impl KeyRange {
    /// The message for a value outside the range.
    pub fn out_of_range(&self, value: impl fmt::Display) -> String {
        // "an integer, at least 0"; "a rate in [0.1, 10000] Hz".
        let join = if self.bounds.max == f64::INFINITY {
            ","
        } else {
            " in"
        };
        format!(
            "{value} is out of range; expected {}{join} {}",
            self.what,
            self.bounds.describe()
        )
    }
}

/// The range of every numeric key, one constant a key. A new key gets a
/// constant here and in [`ranges::ALL`], is read with [`Checker::real`] or
/// [`Checker::integer`], and has its range written next to it in
/// `config/trackfuse.toml` and in its docs table (tests check both).
pub mod ranges {
    use super::{Bounds, KeyRange};

    const fn key(key: &'static str, what: &'static str, bounds: Bounds) -> KeyRange {
        KeyRange { key, what, bounds }
    }

    // Durations: at least 1 ms where zero would make no sense, at most an
    // hour or a day, so that every one converts to nanoseconds exactly.
    const SECONDS: Bounds = Bounds::closed(0.001, 3600.0, "s");

    pub const SITE_LATITUDE_DEG: KeyRange = key(
        "site.latitude_deg",
        "a latitude",
        Bounds::open(-90.0, 90.0, "deg"),
    );
    pub const SITE_HEIGHT_M: KeyRange = key(
        "site.height_m",
        "a height",
        Bounds::closed(-1000.0, 10_000.0, "m"),
    );
    pub const SITE_GRAVITY_MPS2: KeyRange = key(
        "site.gravity_mps2",
        "a local gravity",
        Bounds::closed(9.7, 9.9, "m/s^2"),
    );
    pub const FUSION_MAX_DEAD_RECKONING_S: KeyRange =
        key("fusion.max_dead_reckoning_s", "a time", SECONDS);
    /// Each of the three components.
    pub const FUSION_LEVER_ARM_M: KeyRange = key(
        "fusion.lever_arm_m",
        "each component",
        Bounds::closed(-100.0, 100.0, "m"),
    );
    pub const FUSION_TRACKER_NOISE_UM: KeyRange = key(
        "fusion.tracker_noise_um",
        "a noise",
        Bounds::closed(0.01, 100_000.0, "um"),
    );
    pub const FUSION_TRACKER_NOISE_UM_PER_M: KeyRange = key(
        "fusion.tracker_noise_um_per_m",
        "a noise",
        Bounds::closed(0.0, 1000.0, "um/m"),
    );
    pub const FUSION_ACCEL_NOISE_UG_PER_RTHZ: KeyRange = key(
        "fusion.accel_noise_ug_per_rthz",
        "a noise density",
        Bounds::closed(0.01, 100_000.0, "ug/sqrt(Hz)"),
    );
    pub const FUSION_ATTITUDE_NOISE_DEG: KeyRange = key(
        "fusion.attitude_noise_deg",
        "an angle",
        Bounds::closed(0.000_001, 10.0, "deg"),
    );
    pub const FUSION_ACCEL_BIAS_MG: KeyRange = key(
        "fusion.accel_bias_mg",
        "an acceleration",
        Bounds::closed(0.001, 1000.0, "mg"),
    );
    pub const FUSION_ACCEL_BIAS_WALK_UG_PER_RTS: KeyRange = key(
        "fusion.accel_bias_walk_ug_per_rts",
        "a random walk",
        Bounds::closed(0.001, 100_000.0, "ug/sqrt(s)"),
    );
    pub const FUSION_TILT_WANDER_DEG: KeyRange = key(
        "fusion.tilt_wander_deg",
        "an angle",
        Bounds::closed(0.000_001, 10.0, "deg"),
    );
    pub const FUSION_TILT_WANDER_TIME_S: KeyRange = key(
        "fusion.tilt_wander_time_s",
        "a time",
        Bounds::closed(0.1, 1_000_000.0, "s"),
    );
    /// At most 10 deg, as the tilt's: the filter's attitude error is a
    /// small angle.
    pub const FUSION_HEADING_WANDER_DEG: KeyRange = key(
        "fusion.heading_wander_deg",
        "an angle",
        Bounds::closed(0.000_001, 10.0, "deg"),
    );
    pub const FUSION_HEADING_WANDER_TIME_S: KeyRange = key(
        "fusion.heading_wander_time_s",
        "a time",
        Bounds::closed(0.1, 1_000_000.0, "s"),
    );
    pub const FUSION_INITIAL_VELOCITY_SIGMA_MPS: KeyRange = key(
        "fusion.initial_velocity_sigma_mps",
        "a speed",
        Bounds::closed(0.001, 100.0, "m/s"),
    );
    pub const FUSION_GATE_SIGMA: KeyRange = key(
        "fusion.gate_sigma",
        "a Mahalanobis distance",
        Bounds::closed(1.0, 1000.0, ""),
    );
    pub const FUSION_REJECT_RESET_S: KeyRange = key("fusion.reject_reset_s", "a time", SECONDS);
    pub const TRACKER_TIMEOUT_MS: KeyRange = key(
        "tracker.timeout_ms",
        "a time",
        Bounds::closed(1.0, 60_000.0, "ms"),
    );
    /// The tracker's latency, its prior's uncertainty and the bound of
    /// its estimate: at most a second (a latency of seconds is a fault,
    /// not something to fuse through).
    pub const TRACKER_LATENCY_MS: KeyRange = key(
        "tracker.latency_ms",
        "a delay",
        Bounds::closed(0.0, 1000.0, "ms"),
    );
    pub const TRACKER_LATENCY_SIGMA_MS: KeyRange = key(
        "tracker.latency_sigma_ms",
        "an uncertainty",
        Bounds::closed(0.0, 1000.0, "ms"),
    );
    pub const TRACKER_LATENCY_BOUND_MS: KeyRange = key(
        "tracker.latency_bound_ms",
        "a bound",
        Bounds::closed(0.001, 1000.0, "ms"),
    );
    pub const AHRS_BAUD: KeyRange = key(
        "ahrs.baud",
        "a baud rate",
        Bounds::closed(50.0, 12_000_000.0, ""),
    );
    pub const AHRS_LATENCY_MS: KeyRange = key(
        "ahrs.latency_ms",
        "a delay",
        Bounds::closed(0.0, 1000.0, "ms"),
    );
    pub const OUTPUT_RATE_HZ: KeyRange = key(
        "output.rate_hz",
        "a rate",
        Bounds::closed(0.1, 10_000.0, "Hz"),
    );
    pub const OUTPUT_LEASE_S: KeyRange = key(
        "output.lease_s",
        "a time",
        Bounds::closed(1.0, 86_400.0, "s"),
    );
    pub const OUTPUT_MAX_SUBSCRIBERS: KeyRange = key(
        "output.max_subscribers",
        "an integer",
        Bounds::closed(
            1.0,
            trackfuse_protocol::subscriptions::MAX_SUBSCRIBERS as f64,
            "",
        ),
    );
    pub const OUTPUT_MAX_PER_HOST: KeyRange = key(
        "output.max_per_host",
        "an integer",
        Bounds::closed(
            1.0,
            trackfuse_protocol::subscriptions::MAX_SUBSCRIBERS as f64,
            "",
        ),
    );
    pub const OUTPUT_MULTICAST_TTL: KeyRange = key(
        "output.multicast_ttl",
        "an integer",
        Bounds::closed(1.0, 255.0, ""),
    );
    pub const SIMULATOR_SEED: KeyRange =
        key("simulator.seed", "an integer", Bounds::at_least(0.0, ""));
    /// The simulated devices' rates, also `simulate --serve`'s flags.
    pub const SIMULATOR_RATE: Bounds = Bounds::closed(1.0, 2000.0, "Hz");
    pub const SIMULATOR_AHRS_RATE_HZ: KeyRange =
        key("simulator.ahrs_rate_hz", "a rate", SIMULATOR_RATE);
    pub const SIMULATOR_TRACKER_RATE_HZ: KeyRange =
        key("simulator.tracker_rate_hz", "a rate", SIMULATOR_RATE);
    pub const SIMULATOR_TRACKER_LATENCY_MS: KeyRange = key(
        "simulator.tracker_latency_ms",
        "a delay",
        Bounds::closed(0.0, 100.0, "ms"),
    );
    pub const MQTT_RATE_HZ: KeyRange =
        key("mqtt.rate_hz", "a rate", Bounds::closed(0.1, 100.0, "Hz"));
    /// `x_m` and `y_m` of `map_transform`.
    pub const MQTT_MAP_TRANSFORM_XY: KeyRange = key(
        "mqtt.map_transform",
        "x_m and y_m each",
        Bounds::closed(-1_000_000.0, 1_000_000.0, "m"),
    );
    /// `theta_deg` of `map_transform`.
    pub const MQTT_MAP_TRANSFORM_THETA: KeyRange = key(
        "mqtt.map_transform",
        "theta_deg",
        Bounds::closed(-360.0, 360.0, "deg"),
    );

    /// Every numeric key of the config (the rotations `alignment.c_g_n`
    /// and `ahrs.mounting` are checked as rotations instead).
    pub const ALL: &[KeyRange] = &[
        SITE_LATITUDE_DEG,
        SITE_HEIGHT_M,
        SITE_GRAVITY_MPS2,
        FUSION_MAX_DEAD_RECKONING_S,
        FUSION_LEVER_ARM_M,
        FUSION_TRACKER_NOISE_UM,
        FUSION_TRACKER_NOISE_UM_PER_M,
        FUSION_ACCEL_NOISE_UG_PER_RTHZ,
        FUSION_ATTITUDE_NOISE_DEG,
        FUSION_ACCEL_BIAS_MG,
        FUSION_ACCEL_BIAS_WALK_UG_PER_RTS,
        FUSION_TILT_WANDER_DEG,
        FUSION_TILT_WANDER_TIME_S,
        FUSION_HEADING_WANDER_DEG,
        FUSION_HEADING_WANDER_TIME_S,
        FUSION_INITIAL_VELOCITY_SIGMA_MPS,
        FUSION_GATE_SIGMA,
        FUSION_REJECT_RESET_S,
        TRACKER_TIMEOUT_MS,
        TRACKER_LATENCY_MS,
        TRACKER_LATENCY_SIGMA_MS,
        TRACKER_LATENCY_BOUND_MS,
        AHRS_BAUD,
        AHRS_LATENCY_MS,
        OUTPUT_RATE_HZ,
        OUTPUT_LEASE_S,
        OUTPUT_MAX_SUBSCRIBERS,
        OUTPUT_MAX_PER_HOST,
        OUTPUT_MULTICAST_TTL,
        SIMULATOR_SEED,
        SIMULATOR_AHRS_RATE_HZ,
        SIMULATOR_TRACKER_RATE_HZ,
        SIMULATOR_TRACKER_LATENCY_MS,
        MQTT_RATE_HZ,
        MQTT_MAP_TRANSFORM_XY,
        MQTT_MAP_TRANSFORM_THETA,
    ];
}

/// Two to the 63rd: the first magnitude that does not fit an `i64`.
const TWO_POW_63: f64 = 9_223_372_036_854_775_808.0;

/// `seconds` in whole nanoseconds (rounded), `None` when not finite or
/// beyond what an `i64` of nanoseconds holds (292 years).
pub fn nanos_from_secs(seconds: f64) -> Option<i64> {
    whole_nanos(seconds * 1e9)
}

/// `ms` milliseconds in whole nanoseconds, as [`nanos_from_secs`].
pub fn nanos_from_ms(ms: f64) -> Option<i64> {
    whole_nanos(ms * 1e6)
}

fn whole_nanos(ns: f64) -> Option<i64> {
    let ns = ns.round();
    // The range check makes the `as` exact: no saturation can hide.
    (ns.is_finite() && (-TWO_POW_63..TWO_POW_63).contains(&ns)).then_some(ns as i64)
}

/// The period of a rate, `1 / rate_hz`; `None` unless the rate is positive
/// and finite and its period a nonzero `Duration`.
pub fn period_of_rate(rate_hz: f64) -> Option<std::time::Duration> {
    if !(rate_hz.is_finite() && rate_hz > 0.0) {
        return None;
    }
    std::time::Duration::try_from_secs_f64(1.0 / rate_hz)
        .ok()
        .filter(|d| !d.is_zero())
}

// ---------------------------------------------------------------------------
// The validated configuration.
// ---------------------------------------------------------------------------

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

/// `[site]`: where on Earth the tracker stands.
#[derive(Debug, Clone, PartialEq)]
pub struct SiteConfig {
    /// Geodetic latitude, degrees, in (-90, 90). Required.
    pub latitude_deg: f64,
    /// Ellipsoidal height, m (default 0).
    pub height_m: f64,
    /// Local gravity, m/s^2, overriding the normal-gravity model when given.
    pub gravity_mps2: Option<f64>,
}

/// `[alignment]`: `C_g^n`, from the config itself or from an alignment file.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignmentConfig {
    /// `C_g^n`, projected onto the exact nearest proper rotation.
    pub c_g_n: Matrix3<f64>,
    pub source: AlignmentSource,
}

/// Where [`AlignmentConfig::c_g_n`] came from (the daemon re-reads a file on
/// reload).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AlignmentSource {
    /// `alignment.c_g_n` in the config.
    Inline,
    /// A station of an alignment file; `path` is resolved against the
    /// config file's directory.
    File { path: PathBuf, station: String },
}

/// `[fusion]`: dead-reckoning limits and the filter's noise model, in the
/// units of the file (see [`Config::engine_config`] for SI).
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

/// `[tracker]`: the laser tracker connection.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerConfig {
    /// TCP address the daemon connects to (the tracker or its bridge).
    pub connect: SocketAddr,
    pub protocol: TrackerProtocol,
    /// Unit of the coordinates the tracker sends.
    pub unit: LengthUnit,
    /// No fix for this long counts as an occlusion, ms.
    pub timeout_ms: f64,
    /// Delay from measurement to arrival subtracted from its time, ms: the
    /// prior of the estimated one.
    pub latency_ms: f64,
    /// 1 sigma of that prior, ms (0: known exactly, not estimated).
    pub latency_sigma_ms: f64,
    /// The estimate stays within `latency_ms` plus or minus this, ms.
    pub latency_bound_ms: f64,
    /// Estimate the latency (false: hold it at `latency_ms`).
    pub estimate_latency: bool,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            connect: SocketAddr::from(([127, 0, 0, 1], 7000)),
            protocol: TrackerProtocol::Text,
            unit: LengthUnit::Millimetre,
            timeout_ms: 50.0,
            latency_ms: 0.0,
            latency_sigma_ms: 10.0,
            latency_bound_ms: 50.0,
            estimate_latency: true,
        }
    }
}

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

/// `[output]`: the UDP pose stream.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputConfig {
    pub listen: SocketAddr,
    pub rate_hz: f64,
    pub lease_s: f64,
    pub max_subscribers: usize,
    /// Most leases one host (IP address) holds at once, 1 to
    /// [`MAX_SUBSCRIBERS`].
    pub max_per_host: usize,
    pub allow: Vec<IpNetwork>,
    pub destinations: Vec<SocketAddr>,
    pub sick_destinations: Vec<SocketAddr>,
    /// IP TTL (hop limit) of multicast telegrams; 1 keeps them on the
    /// local network.
    pub multicast_ttl: u32,
    /// The IPv4 address of the interface multicast telegrams leave by;
    /// `None` lets the routing table choose.
    pub multicast_interface: Option<Ipv4Addr>,
    /// Whether multicast telegrams loop back to listeners on this host.
    pub multicast_loop: bool,
    /// `auth_key_file`, resolved against the config file's directory: a
    /// file readable by its owner only holding the shared key.
    pub auth_key_file: Option<PathBuf>,
    /// The key read from `auth_key_file` when the config was loaded: with
    /// it every datagram of the stream is authenticated
    /// (docs/udp-output.md, "Authenticated telegrams").
    pub auth_key: Option<trackfuse_protocol::auth::AuthKey>,
}

impl Default for OutputConfig {
    fn default() -> Self {
        // The subscription table's keys take the table's own defaults.
        let table = SubscriptionParams::default();
        Self {
            listen: SocketAddr::from(([0, 0, 0, 0], 7700)),
            rate_hz: 100.0,
            lease_s: table.lease_s,
            max_subscribers: table.max_subscribers,
            max_per_host: table.max_per_host,
            allow: table.allow,
            destinations: table.destinations,
            sick_destinations: Vec::new(),
            multicast_ttl: 1,
            multicast_interface: None,
            multicast_loop: true,
            auth_key_file: None,
            auth_key: table.auth_key,
        }
    }
}

impl OutputConfig {
    /// The table of the SICK destinations: those only, no subscribers
    /// (the SICK message has no subscription handshake).
    pub fn sick_table(&self) -> SubscriptionParams {
        SubscriptionParams {
            destinations: self.sick_destinations.clone(),
            max_subscribers: 0,
            ..SubscriptionParams::from(self)
        }
    }
}

/// The subscription table's part of `[output]`.
impl From<&OutputConfig> for SubscriptionParams {
    fn from(output: &OutputConfig) -> Self {
        Self {
            lease_s: output.lease_s,
            max_subscribers: output.max_subscribers,
            max_per_host: output.max_per_host,
            allow: output.allow.clone(),
            destinations: output.destinations.clone(),
            auth_key: output.auth_key.clone(),
        }
    }
}

/// `[simulator]`: the built-in simulated devices (a pseudo-terminal AHRS
/// and a TCP tracker) driven by a named scenario of the simulator.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatorConfig {
    /// A scenario name of `trackfuse simulate --scenario` (default "demo").
    pub scenario: String,
    pub seed: u64,
    /// Overrides the scenario's AHRS rate, Hz.
    pub ahrs_rate_hz: Option<f64>,
    /// Overrides the scenario's tracker rate, Hz.
    pub tracker_rate_hz: Option<f64>,
    /// Makes the simulated tracker's fixes this late, ms: a latency the
    /// rest of the config does not state (`docs/fusion.md`, "Time offset").
    pub tracker_latency_ms: f64,
    /// Start the scenario again when it ends (default true).
    pub looping: bool,
}

impl Default for SimulatorConfig {
    fn default() -> Self {
        Self {
            scenario: "demo".to_string(),
            seed: 1,
            ahrs_rate_hz: None,
            tracker_rate_hz: None,
            tracker_latency_ms: 0.0,
            looping: true,
        }
    }
}

/// `[record]`: where the daemon records what it fused.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordConfig {
    /// Directory for A.csv and T.csv (created if missing; resolved against
    /// the config file's directory when relative).
    pub dir: PathBuf,
    /// `raw = true`: also the devices' bytes as they arrived, as the
    /// captures ahrs.cap and tracker.cap (`docs/golden.md`), which
    /// `trackfuse decode` reads and `simulate --serve --play` plays back.
    pub raw: bool,
}

/// `health.socket` when the key is absent, and where `trackfuse status`
/// looks by default (systemd's `RuntimeDirectory=trackfuse` makes the
/// directory).
pub const DEFAULT_HEALTH_SOCKET: &str = "/run/trackfuse/health.sock";

/// Longest Unix socket path the kernel takes (`sun_path` less its NUL).
pub const MAX_SOCKET_PATH: usize = 107;

/// `[health]`: the metrics endpoint, HTTP on a Unix socket and optionally
/// on a TCP address; at least one of the two.
#[derive(Debug, Clone, PartialEq)]
pub struct HealthConfig {
    /// `None` when `socket = ""`.
    pub socket: Option<PathBuf>,
    pub http: Option<SocketAddr>,
}

/// `[mqtt]`: VDA 5050 `visualization` and `connection` to a fleet manager
/// through an MQTT broker (`docs/mqtt.md`). Paths
/// are resolved against the config file's directory; the password itself
/// is read by the daemon at start, never kept here.
#[derive(Debug, Clone, PartialEq)]
pub struct MqttConfig {
    /// Host name or IP address of the broker, and its port (default 1883,
    /// 8883 with TLS).
    pub broker_host: String,
    pub broker_port: u16,
    /// Default `trackfuse-` and the serial number.
    pub client_id: String,
    pub username: Option<String>,
    /// Holds the password (one line); readable by its owner only.
    pub password_file: Option<PathBuf>,
    /// TLS when given: the CA that signed the broker's certificate (PEM).
    pub tls_ca: Option<PathBuf>,
    /// A client certificate and its key (PEM), both or neither.
    pub tls_cert: Option<PathBuf>,
    pub tls_key: Option<PathBuf>,
    pub interface_name: String,
    pub manufacturer: String,
    pub serial_number: String,
    pub map_id: String,
    pub version: trackfuse_protocol::vda5050::Version,
    /// `visualization` messages per second.
    pub rate_hz: f64,
    /// Where n lies in the map frame (`map_transform = [x_m, y_m,
    /// theta_deg]`).
    pub map_transform: trackfuse_protocol::vda5050::MapTransform,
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

// ---------------------------------------------------------------------------
// Loading.
// ---------------------------------------------------------------------------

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

impl TrackerConfig {
    /// The time offset the engine estimates, relative to time stamps that
    /// already had `latency_ms` subtracted, starting from `initial_s`
    /// (0 live; a recording's estimate in replay).
    pub fn time_offset_model(&self, initial_s: f64) -> TimeOffsetModel {
        let bound = self.latency_bound_ms * 1e-3;
        if self.estimate_latency && self.latency_sigma_ms > 0.0 {
            TimeOffsetModel {
                initial: initial_s.clamp(-bound, bound),
                sigma: self.latency_sigma_ms * 1e-3,
                walk: LATENCY_WALK_S_PER_RTS,
                bound,
            }
        } else {
            TimeOffsetModel::frozen(initial_s.clamp(-bound, bound))
        }
    }
}

/// Random walk of the estimated tracker latency, s/sqrt(s): 1 us/sqrt(s)
/// lets it follow a slow change (60 us an hour) without wandering on noise.
pub const LATENCY_WALK_S_PER_RTS: f64 = 1e-6;

/// The serde mirror of the file: what the user wrote, with its spans.
mod raw {
    use super::Spanned;
    use serde::Deserialize;

    type Num = Option<Spanned<f64>>;
    type Str = Option<Spanned<String>>;
    type Rows = Option<Spanned<Vec<Vec<f64>>>>;

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Config {
        pub site: Site,
        pub alignment: Spanned<Alignment>,
        #[serde(default)]
        pub fusion: Fusion,
        #[serde(default)]
        pub tracker: Tracker,
        #[serde(default)]
        pub ahrs: Ahrs,
        #[serde(default)]
        pub output: Output,
        pub simulator: Option<Simulator>,
        pub record: Option<Record>,
        pub health: Option<Spanned<Health>>,
        pub mqtt: Option<Spanned<Mqtt>>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Mqtt {
        pub broker: Str,
        pub client_id: Str,
        pub username: Str,
        pub password_file: Str,
        pub tls_ca: Str,
        pub tls_cert: Str,
        pub tls_key: Str,
        pub interface_name: Str,
        pub manufacturer: Str,
        pub serial_number: Str,
        pub map_id: Str,
        pub version: Str,
        pub rate_hz: Num,
        pub map_transform: Option<Spanned<Vec<f64>>>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Health {
        pub socket: Str,
        pub http: Str,
    }

    #[derive(Debug, Default, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Simulator {
        pub scenario: Str,
        pub seed: Option<Spanned<i64>>,
        pub ahrs_rate_hz: Num,
        pub tracker_rate_hz: Num,
        pub tracker_latency_ms: Num,
        #[serde(rename = "loop")]
        pub looping: Option<bool>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Record {
        pub dir: Spanned<String>,
        #[serde(default)]
        pub raw: bool,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Site {
        pub latitude_deg: Spanned<f64>,
        pub height_m: Num,
        pub gravity_mps2: Num,
    }

    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Alignment {
        pub c_g_n: Rows,
        pub file: Str,
        pub station: Str,
    }

    #[derive(Debug, Default, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Fusion {
        pub max_dead_reckoning_s: Num,
        pub lever_arm_m: Option<Spanned<Vec<f64>>>,
        pub tracker_noise_um: Num,
        pub tracker_noise_um_per_m: Num,
        pub accel_noise_ug_per_rthz: Num,
        pub attitude_noise_deg: Num,
        pub accel_bias_mg: Num,
        pub accel_bias_walk_ug_per_rts: Num,
        pub tilt_wander_deg: Num,
        pub tilt_wander_time_s: Num,
        pub heading_wander_deg: Num,
        pub heading_wander_time_s: Num,
        pub estimate_accel_noise: Option<bool>,
        pub initial_velocity_sigma_mps: Num,
        pub gate_sigma: Num,
        pub reject_reset_s: Num,
    }

    #[derive(Debug, Default, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Tracker {
        pub connect: Str,
        pub protocol: Str,
        pub unit: Str,
        pub timeout_ms: Num,
        pub latency_ms: Num,
        pub latency_sigma_ms: Num,
        pub latency_bound_ms: Num,
        pub estimate_latency: Option<bool>,
    }

    #[derive(Debug, Default, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Ahrs {
        pub device: Str,
        pub baud: Option<Spanned<i64>>,
        pub protocol: Str,
        pub latency_ms: Num,
        pub mounting: Option<Spanned<Mounting>>,
    }

    #[derive(Debug, Deserialize)]
    #[serde(
        untagged,
        expecting = "expected a mounting preset (\"rfu\", \"flu\", \"frd\") or a 3x3 matrix by rows"
    )]
    pub enum Mounting {
        Preset(String),
        Matrix(Vec<Vec<f64>>),
    }

    #[derive(Debug, Default, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Output {
        pub listen: Str,
        pub rate_hz: Num,
        pub lease_s: Num,
        pub max_subscribers: Option<Spanned<i64>>,
        pub max_per_host: Option<Spanned<i64>>,
        pub allow: Option<Vec<Spanned<String>>>,
        pub destinations: Option<Vec<Spanned<String>>>,
        pub sick_destinations: Option<Vec<Spanned<String>>>,
        pub multicast_ttl: Option<Spanned<i64>>,
        pub multicast_interface: Str,
        pub multicast_loop: Option<bool>,
        pub auth_key_file: Str,
    }

    /// The alignment file, as written.
    #[derive(Debug, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct AlignmentFile {
        pub method: super::AlignmentMethod,
        pub body: Body,
        pub stations: Vec<Station>,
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
        pub euler_deg: super::AnglesDeg,
        pub sigma_deg: super::AnglesDeg,
        pub poses: u32,
    }
}

/// Collects problems with their locations in one file.
struct Checker<'a> {
    path: &'a Path,
    text: &'a str,
    errors: Vec<InputError>,
}

impl<'a> Checker<'a> {
    fn new(path: &'a Path, text: &'a str) -> Self {
        Self {
            path,
            text,
            errors: Vec::new(),
        }
    }

    fn push(&mut self, span: Range<usize>, field: &str, message: String) {
        let (line, column) = line_column(self.text, span.start);
        self.errors.push(InputError {
            location: Location::new(self.path, line, column),
            field: field.to_string(),
            message,
        });
    }

    /// A number key: the default when absent, else checked against its
    /// range (an error names the value as written).
    fn real(&mut self, v: &Option<Spanned<f64>>, range: &KeyRange, default: f64) -> f64 {
        match v {
            None => default,
            Some(s) => self.in_range(s, range),
        }
    }

    /// A number that is there, checked against its range; returned as it
    /// is (a config with errors is never returned, so nothing uses it).
    fn in_range(&mut self, s: &Spanned<f64>, range: &KeyRange) -> f64 {
        let x = *s.get_ref();
        if !range.bounds.contains(x) {
            self.out_of_range(s.span(), range);
        }
        x
    }

    /// An integer key: the default when absent or out of range (then with
    /// an error).
    fn integer(&mut self, v: &Option<Spanned<i64>>, range: &KeyRange, default: i64) -> i64 {
        match v {
            None => default,
            Some(s) => {
                let x = *s.get_ref();
                // Exact: every integer range is far inside 2^53.
                if range.bounds.contains(x as f64) {
                    x
                } else {
                    self.out_of_range(s.span(), range);
                    default
                }
            }
        }
    }

    fn out_of_range(&mut self, span: Range<usize>, range: &KeyRange) {
        // The value as the file has it: `1e-300`, not 300 zeros.
        let written = self.text.get(span.clone()).unwrap_or("the value").trim();
        let message = range.out_of_range(written);
        self.push(span, range.key, message);
    }

    /// A 3x3 proper rotation, projected onto the nearest exact one.
    fn rotation(&mut self, rows: &Spanned<Vec<Vec<f64>>>, field: &str) -> Option<Matrix3<f64>> {
        match check_rotation(rows.get_ref()) {
            Ok(m) => Some(m),
            Err(msg) => {
                self.push(rows.span(), field, msg);
                None
            }
        }
    }

    fn socket_addr(&mut self, v: &Spanned<String>, field: &str) -> Option<SocketAddr> {
        match v.get_ref().trim().parse::<SocketAddr>() {
            Ok(a) => Some(a),
            Err(_) => {
                self.push(
                    v.span(),
                    field,
                    format!("{:?} is not a socket address; expected IP:PORT such as \"127.0.0.1:7000\" or \"[::1]:7000\"", v.get_ref()),
                );
                None
            }
        }
    }

    fn socket_addrs(&mut self, v: &Option<Vec<Spanned<String>>>, field: &str) -> Vec<SocketAddr> {
        v.iter()
            .flatten()
            .filter_map(|s| self.socket_addr(s, field))
            .collect()
    }

    /// The value if nothing was wrong, else every error: those in this
    /// file first, in the order of the text (errors found in a file this one
    /// refers to, such as the alignment file, follow).
    fn finish<T>(self, value: T) -> Result<T, Vec<InputError>> {
        if self.errors.is_empty() {
            Ok(value)
        } else {
            self.finish_err()
        }
    }

    fn finish_err<T>(mut self) -> Result<T, Vec<InputError>> {
        let path = self.path;
        self.errors
            .sort_by_key(|e| (e.location.file != path, e.location.line, e.location.column));
        Err(self.errors)
    }
}

/// The nearest proper rotation to `m`, or `m` itself when it is already at
/// least as orthonormal as that (the SVD rounds in the last bit).
fn exact_rotation(m: &Matrix3<f64>) -> Matrix3<f64> {
    let r = nearest_rotation(m).rotation;
    if orthonormality_error(&r) < orthonormality_error(m) {
        r
    } else {
        *m
    }
}

/// Checks that `rows` is a 3x3 proper rotation within
/// [`ROTATION_TOLERANCE`] and returns the exact nearest rotation.
fn check_rotation(rows: &[Vec<f64>]) -> Result<Matrix3<f64>, String> {
    if rows.len() != 3 || rows.iter().any(|r| r.len() != 3) {
        let shape: Vec<String> = rows.iter().map(|r| r.len().to_string()).collect();
        return Err(format!(
            "expected a 3x3 matrix given by rows, [[a, b, c], [d, e, f], [g, h, i]]; found {} rows of [{}] numbers",
            rows.len(),
            shape.join(", ")
        ));
    }
    for (i, r) in rows.iter().enumerate() {
        for (j, x) in r.iter().enumerate() {
            if !x.is_finite() {
                return Err(format!(
                    "row {}, column {} is {x}; expected finite numbers",
                    i + 1,
                    j + 1
                ));
            }
        }
    }
    let m = Matrix3::from_fn(|i, j| rows[i][j]);
    let ortho = orthonormality_error(&m);
    let det = m.determinant();
    let skewed = ortho > ROTATION_TOLERANCE;
    let off = format!(
        "C^T C differs from the identity by up to {ortho:.3e} (at most {ROTATION_TOLERANCE:e} allowed)"
    );
    if det < 0.0 {
        let also = if skewed {
            format!("; also, {off}")
        } else {
            String::new()
        };
        return Err(format!(
            "a reflection, not a rotation: the determinant is {det:.9} (expected 1){also}"
        ));
    }
    if skewed || (det - 1.0).abs() > ROTATION_TOLERANCE {
        return Err(format!(
            "not a proper rotation: {off}, and the determinant is {det:.9} (expected 1)"
        ));
    }
    Ok(exact_rotation(&m))
}

fn validate(raw: raw::Config, text: &str, path: &Path) -> Result<Config, Vec<InputError>> {
    let mut c = Checker::new(path, text);

    // [site]
    let s = &raw.site;
    let latitude_deg = c.in_range(&s.latitude_deg, &ranges::SITE_LATITUDE_DEG);
    let height_m = c.real(&s.height_m, &ranges::SITE_HEIGHT_M, 0.0);
    let gravity_mps2 = s
        .gravity_mps2
        .as_ref()
        .map(|g| c.in_range(g, &ranges::SITE_GRAVITY_MPS2));
    let site = SiteConfig {
        latitude_deg,
        height_m,
        gravity_mps2,
    };

    // [alignment]
    let alignment = validate_alignment(&mut c, &raw.alignment, path);

    // [fusion]
    let f = &raw.fusion;
    let d = FusionConfig::default();
    let lever_arm_m = match &f.lever_arm_m {
        None => d.lever_arm_m,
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
                d.lever_arm_m
            } else if let Some(x) = xs.iter().find(|x| !range.bounds.contains(**x)) {
                c.push(v.span(), range.key, range.out_of_range(format!("{x:?}")));
                d.lever_arm_m
            } else {
                Vector3::new(xs[0], xs[1], xs[2])
            }
        }
    };
    let fusion = FusionConfig {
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
    };

    // [tracker]
    let t = &raw.tracker;
    let d = TrackerConfig::default();
    let connect = t
        .connect
        .as_ref()
        .and_then(|v| c.socket_addr(v, "tracker.connect"))
        .unwrap_or(d.connect);
    let protocol = match &t.protocol {
        None => d.protocol,
        Some(v) => TrackerProtocol::from_name(v.get_ref()).unwrap_or_else(|| {
            let names: Vec<&str> = TrackerProtocol::ALL.iter().map(|p| p.as_str()).collect();
            c.push(
                v.span(),
                "tracker.protocol",
                format!(
                    "{:?} is not a tracker protocol; expected one of {}",
                    v.get_ref(),
                    quoted(&names)
                ),
            );
            d.protocol
        }),
    };
    let unit = match &t.unit {
        None => d.unit,
        Some(v) => LengthUnit::from_name(v.get_ref()).unwrap_or_else(|| {
            c.push(
                v.span(),
                "tracker.unit",
                format!("{:?} is not a unit; expected \"mm\" or \"m\"", v.get_ref()),
            );
            d.unit
        }),
    };
    let tracker = TrackerConfig {
        connect,
        protocol,
        unit,
        timeout_ms: c.real(&t.timeout_ms, &ranges::TRACKER_TIMEOUT_MS, d.timeout_ms),
        latency_ms: c.real(&t.latency_ms, &ranges::TRACKER_LATENCY_MS, d.latency_ms),
        latency_sigma_ms: c.real(
            &t.latency_sigma_ms,
            &ranges::TRACKER_LATENCY_SIGMA_MS,
            d.latency_sigma_ms,
        ),
        latency_bound_ms: c.real(
            &t.latency_bound_ms,
            &ranges::TRACKER_LATENCY_BOUND_MS,
            d.latency_bound_ms,
        ),
        estimate_latency: t.estimate_latency.unwrap_or(d.estimate_latency),
    };

    // [ahrs]
    let a = &raw.ahrs;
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
    let mounting = match &a.mounting {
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
    };
    let ahrs = AhrsConfig {
        device,
        baud,
        protocol,
        latency_ms: c.real(&a.latency_ms, &ranges::AHRS_LATENCY_MS, d.latency_ms),
        mounting,
    };

    // [output]
    let o = &raw.output;
    let d = OutputConfig::default();
    let listen = o
        .listen
        .as_ref()
        .and_then(|v| c.socket_addr(v, "output.listen"))
        .unwrap_or(d.listen);
    // The subscription table is reserved up front: its range bounds it.
    let max_subscribers = usize::try_from(c.integer(
        &o.max_subscribers,
        &ranges::OUTPUT_MAX_SUBSCRIBERS,
        d.max_subscribers as i64,
    ))
    .unwrap_or(d.max_subscribers);
    let allow = match &o.allow {
        None => d.allow.clone(),
        Some(list) => list
            .iter()
            .filter_map(|v| match v.get_ref().trim().parse::<IpNetwork>() {
                Ok(n) => Some(n),
                Err(why) => {
                    c.push(
                        v.span(),
                        "output.allow",
                        format!("{:?} is not a network: {why}; expected CIDR notation such as \"192.168.0.0/16\"", v.get_ref()),
                    );
                    None
                }
            })
            .collect(),
    };
    let max_per_host = usize::try_from(c.integer(
        &o.max_per_host,
        &ranges::OUTPUT_MAX_PER_HOST,
        d.max_per_host as i64,
    ))
    .unwrap_or(d.max_per_host);
    // Read now, so check-config judges the key itself, not just the path.
    let auth_key_file = o
        .auth_key_file
        .as_ref()
        .map(|v| resolve_relative(path, Path::new(v.get_ref().trim())));
    let auth_key = auth_key_file
        .as_ref()
        .zip(o.auth_key_file.as_ref())
        .and_then(|(p, v)| {
            read_auth_key(p)
                .map_err(|e| c.push(v.span(), "output.auth_key_file", e))
                .ok()
        });
    let output = OutputConfig {
        listen,
        rate_hz: c.real(&o.rate_hz, &ranges::OUTPUT_RATE_HZ, d.rate_hz),
        lease_s: c.real(&o.lease_s, &ranges::OUTPUT_LEASE_S, d.lease_s),
        max_subscribers,
        allow,
        max_per_host,
        destinations: c.socket_addrs(&o.destinations, "output.destinations"),
        sick_destinations: c.socket_addrs(&o.sick_destinations, "output.sick_destinations"),
        multicast_ttl: u32::try_from(c.integer(
            &o.multicast_ttl,
            &ranges::OUTPUT_MULTICAST_TTL,
            d.multicast_ttl.into(),
        ))
        .unwrap_or(d.multicast_ttl),
        multicast_interface: o.multicast_interface.as_ref().and_then(|v| {
            match v.get_ref().trim().parse::<Ipv4Addr>() {
                Ok(a) => Some(a),
                Err(_) => {
                    c.push(
                        v.span(),
                        "output.multicast_interface",
                        format!("{:?} is not an IPv4 address; expected the address of the interface, such as \"192.168.1.20\"", v.get_ref()),
                    );
                    None
                }
            }
        }),
        multicast_loop: o.multicast_loop.unwrap_or(d.multicast_loop),
        auth_key_file,
        auth_key,
    };
    for (addr, field) in output
        .destinations
        .iter()
        .map(|a| (a, "output.destinations"))
        .chain(
            output
                .sick_destinations
                .iter()
                .map(|a| (a, "output.sick_destinations")),
        )
    {
        if addr.port() == 0 || addr.ip().is_unspecified() {
            let span = o
                .destinations
                .iter()
                .chain(o.sick_destinations.iter())
                .flatten()
                .find(|v| v.get_ref().trim().parse::<SocketAddr>().ok() == Some(*addr))
                .map_or(0..0, |v| v.span());
            c.push(
                span,
                field,
                format!("{addr} cannot receive telegrams; expected a destination with a nonzero port and a specific address"),
            );
        }
    }

    // [simulator]
    let simulator = raw.simulator.as_ref().map(|sim| {
        let d = SimulatorConfig::default();
        let scenario = match &sim.scenario {
            None => d.scenario.clone(),
            Some(v) => {
                let name = v.get_ref().trim();
                if !crate::sim::scenario::SCENARIOS
                    .iter()
                    .any(|(n, _)| *n == name)
                {
                    let names: Vec<&str> = crate::sim::scenario::SCENARIOS
                        .iter()
                        .map(|(n, _)| *n)
                        .collect();
                    c.push(
                        v.span(),
                        "simulator.scenario",
                        format!(
                            "{name:?} is not a scenario; expected one of {}",
                            quoted(&names)
                        ),
                    );
                }
                name.to_string()
            }
        };
        // The default seed is 1: it fits an i64.
        let seed = u64::try_from(c.integer(&sim.seed, &ranges::SIMULATOR_SEED, d.seed as i64))
            .unwrap_or(d.seed);
        SimulatorConfig {
            scenario,
            seed,
            ahrs_rate_hz: sim
                .ahrs_rate_hz
                .as_ref()
                .map(|v| c.in_range(v, &ranges::SIMULATOR_AHRS_RATE_HZ)),
            tracker_rate_hz: sim
                .tracker_rate_hz
                .as_ref()
                .map(|v| c.in_range(v, &ranges::SIMULATOR_TRACKER_RATE_HZ)),
            tracker_latency_ms: c.real(
                &sim.tracker_latency_ms,
                &ranges::SIMULATOR_TRACKER_LATENCY_MS,
                d.tracker_latency_ms,
            ),
            looping: sim.looping.unwrap_or(d.looping),
        }
    });

    // [record]
    let record = raw.record.as_ref().map(|r| {
        let dir = r.dir.get_ref().trim();
        if dir.is_empty() {
            c.push(
                r.dir.span(),
                "record.dir",
                "the directory is empty; expected a path".to_string(),
            );
        }
        RecordConfig {
            dir: resolve_relative(path, Path::new(dir)),
            raw: r.raw,
        }
    });

    let health = raw
        .health
        .as_ref()
        .map(|h| validate_health(&mut c, h, path));

    let mqtt = raw.mqtt.as_ref().map(|m| validate_mqtt(&mut c, m, path));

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
        // validate_alignment always records why it has no alignment.
        None => c.finish_err(),
    }
}

/// `[health]`: `socket` defaults to [`DEFAULT_HEALTH_SOCKET`] (`""` turns
/// it off, a relative path is relative to the config file); `http` is off
/// unless given; a table that turns both off is a mistake.
fn validate_health(c: &mut Checker<'_>, h: &Spanned<raw::Health>, path: &Path) -> HealthConfig {
    let raw = h.get_ref();
    let socket = match &raw.socket {
        None => Some(PathBuf::from(DEFAULT_HEALTH_SOCKET)),
        Some(v) if v.get_ref().trim().is_empty() => None,
        Some(v) => {
            let p = resolve_relative(path, Path::new(v.get_ref().trim()));
            let len = p.as_os_str().len();
            if len > MAX_SOCKET_PATH {
                c.push(
                    v.span(),
                    "health.socket",
                    format!(
                        "{} is {len} bytes long; a Unix socket path may have at most {MAX_SOCKET_PATH}",
                        p.display()
                    ),
                );
            }
            Some(p)
        }
    };
    let http = match &raw.http {
        Some(v) if !v.get_ref().trim().is_empty() => c.socket_addr(v, "health.http"),
        _ => None,
    };
    let http_given = raw
        .http
        .as_ref()
        .is_some_and(|v| !v.get_ref().trim().is_empty());
    if socket.is_none() && !http_given {
        c.push(
            h.span(),
            "health",
            "socket = \"\" and no http: the endpoint would serve nothing; give one, or remove [health] to turn it off".to_string(),
        );
    }
    HealthConfig { socket, http }
}

/// `[mqtt]`: every key checked, every problem recorded (`docs/mqtt.md`).
/// `manufacturer`, `serial_number` and `map_id` are required: they name
/// the vehicle and its map to the fleet manager, and no default could be
/// right for two vehicles. A password or TLS key file readable by group or
/// others is refused (it holds a secret).
fn validate_mqtt(c: &mut Checker<'_>, m: &Spanned<raw::Mqtt>, path: &Path) -> MqttConfig {
    let raw = m.get_ref();
    let table = m.span();
    // A topic level: no MQTT wildcard or separator, no control characters.
    let level = |c: &mut Checker<'_>,
                 v: &Option<Spanned<String>>,
                 key: &str,
                 default: Option<&str>| {
        let field = format!("mqtt.{key}");
        match v {
            None => match default {
                Some(d) => d.to_string(),
                None => {
                    c.push(table.clone(), &field, format!("{key} is required in [mqtt] (the fleet manager tells vehicles and maps apart by it)"));
                    String::new()
                }
            },
            Some(s) => {
                let text = s.get_ref();
                if text.is_empty()
                    || text.chars().any(|ch| {
                        matches!(ch, '/' | '+' | '#') || ch.is_control() || ch.is_whitespace()
                    })
                {
                    c.push(s.span(), &field, format!("{text:?} cannot be an MQTT topic level; expected a non-empty name without '/', '+', '#', spaces or control characters"));
                }
                text.clone()
            }
        }
    };
    let interface_name = level(c, &raw.interface_name, "interface_name", Some("uagv"));
    let manufacturer = level(c, &raw.manufacturer, "manufacturer", None);
    let serial_number = level(c, &raw.serial_number, "serial_number", None);
    if let Some(s) = &raw.serial_number {
        // VDA 5050: A-Z, a-z, 0-9, underscore, dot, colon and minus only
        // (what the topic-level check refused is not reported twice).
        let text = s.get_ref();
        let level_ok = !text
            .chars()
            .any(|ch| matches!(ch, '/' | '+' | '#') || ch.is_control() || ch.is_whitespace());
        if !text.is_empty()
            && level_ok
            && !text
                .chars()
                .all(|ch| ch.is_ascii_alphanumeric() || matches!(ch, '_' | '.' | ':' | '-'))
        {
            c.push(s.span(), "mqtt.serial_number", format!("{text:?} has characters VDA 5050 does not allow in a serial number; expected only A-Z, a-z, 0-9, '_', '.', ':' and '-'"));
        }
    }
    let map_id = match &raw.map_id {
        Some(s) => s.get_ref().clone(),
        None => {
            c.push(
                table.clone(),
                "mqtt.map_id",
                "map_id is required in [mqtt] (the map the positions are in)".to_string(),
            );
            String::new()
        }
    };
    let version = match &raw.version {
        None => trackfuse_protocol::vda5050::Version::default(),
        Some(s) => s.get_ref().parse().unwrap_or_else(|e: String| {
            c.push(s.span(), "mqtt.version", e);
            trackfuse_protocol::vda5050::Version::default()
        }),
    };
    let rate_hz = c.real(&raw.rate_hz, &ranges::MQTT_RATE_HZ, 10.0);
    let map_transform = match &raw.map_transform {
        None => trackfuse_protocol::vda5050::MapTransform::default(),
        Some(v) => match v.get_ref().as_slice() {
            &[x_m, y_m, theta_deg]
                if ranges::MQTT_MAP_TRANSFORM_XY.bounds.contains(x_m)
                    && ranges::MQTT_MAP_TRANSFORM_XY.bounds.contains(y_m)
                    && ranges::MQTT_MAP_TRANSFORM_THETA.bounds.contains(theta_deg) =>
            {
                trackfuse_protocol::vda5050::MapTransform {
                    x_m,
                    y_m,
                    theta_rad: theta_deg.to_radians(),
                }
            }
            other => {
                c.push(
                    v.span(),
                    "mqtt.map_transform",
                    format!(
                        "{other:?} is not a transform; expected [x_m, y_m, theta_deg] (n's origin and x axis in the map frame), x_m and y_m in {}, theta_deg in {}",
                        ranges::MQTT_MAP_TRANSFORM_XY.bounds.describe(),
                        ranges::MQTT_MAP_TRANSFORM_THETA.bounds.describe()
                    ),
                );
                trackfuse_protocol::vda5050::MapTransform::default()
            }
        },
    };
    let file = |c: &mut Checker<'_>, v: &Option<Spanned<String>>, key: &str, secret: bool| {
        checked_file(c, path, v, &format!("mqtt.{key}"), secret)
    };
    let errors_before = c.errors.len();
    let password_file = file(c, &raw.password_file, "password_file", true);
    let tls_ca = file(c, &raw.tls_ca, "tls_ca", false);
    let tls_cert = file(c, &raw.tls_cert, "tls_cert", false);
    let tls_key = file(c, &raw.tls_key, "tls_key", true);
    let files_readable = c.errors.len() == errors_before;
    let username = raw.username.as_ref().map(|s| s.get_ref().clone());
    if let (Some(s), None) = (&raw.password_file, &username) {
        c.push(
            s.span(),
            "mqtt.password_file",
            "a password without a username; add mqtt.username".to_string(),
        );
    }
    match (&raw.tls_cert, &raw.tls_key) {
        (Some(s), None) => c.push(
            s.span(),
            "mqtt.tls_cert",
            "a client certificate without its key; add mqtt.tls_key".to_string(),
        ),
        (None, Some(s)) => c.push(
            s.span(),
            "mqtt.tls_key",
            "a client key without its certificate; add mqtt.tls_cert".to_string(),
        ),
        _ => {}
    }
    if let (None, Some(s)) = (&raw.tls_ca, raw.tls_cert.as_ref().or(raw.tls_key.as_ref())) {
        c.push(s.span(), "mqtt.tls_ca", "a client certificate needs TLS, which mqtt.tls_ca turns on; add the CA that signed the broker's certificate".to_string());
    }
    let default_port = if raw.tls_ca.is_some() { 8883 } else { 1883 };
    let (broker_host, broker_port) = match &raw.broker {
        None => ("127.0.0.1".to_string(), default_port),
        Some(s) => parse_broker(s.get_ref(), default_port).unwrap_or_else(|e| {
            c.push(s.span(), "mqtt.broker", e);
            (String::new(), default_port)
        }),
    };
    let client_id = match &raw.client_id {
        None => format!("trackfuse-{serial_number}"),
        Some(s) => {
            let text = s.get_ref();
            if text.is_empty() || text.len() > 65_535 || text.chars().any(char::is_control) {
                c.push(s.span(), "mqtt.client_id", format!("{text:?} cannot be an MQTT client id; expected 1 to 65535 bytes without control characters"));
            }
            text.clone()
        }
    };
    let config = MqttConfig {
        broker_host,
        broker_port,
        client_id,
        username,
        password_file,
        tls_ca,
        tls_cert,
        tls_key,
        interface_name,
        manufacturer,
        serial_number,
        map_id,
        version,
        rate_hz,
        map_transform,
    };
    // The files read and parsed as the daemon will (a CA that is not a
    // certificate fails here, not in a restart loop), each problem at its
    // key.
    if files_readable {
        for problem in crate::service::mqtt::check_files(&config) {
            let span = match problem.key {
                "password_file" => &raw.password_file,
                "tls_ca" => &raw.tls_ca,
                "tls_cert" => &raw.tls_cert,
                _ => &raw.tls_key,
            }
            .as_ref()
            .map_or(table.clone(), |s| s.span());
            c.push(span, &format!("mqtt.{}", problem.key), problem.message);
        }
    }
    config
}

/// A file named by the config that must exist (resolved against the
/// config file's directory); `secret`: readable by its owner only
/// ([`secret_mode_problem`]). Problems are pushed at the value's span under
/// `field`; the path is returned whenever a value was given.
fn checked_file(
    c: &mut Checker<'_>,
    config_path: &Path,
    v: &Option<Spanned<String>>,
    field: &str,
    secret: bool,
) -> Option<PathBuf> {
    let s = v.as_ref()?;
    let p = resolve_relative(config_path, Path::new(s.get_ref().trim()));
    match std::fs::metadata(&p) {
        Ok(meta) if meta.is_file() => {
            if let Some(problem) = secret.then(|| secret_mode_problem(&p, &meta)).flatten() {
                c.push(s.span(), field, problem);
            }
        }
        Ok(_) => c.push(
            s.span(),
            field,
            format!("{} is not a regular file", p.display()),
        ),
        Err(e) => c.push(s.span(), field, format!("cannot read {}: {e}", p.display())),
    }
    Some(p)
}

/// What is wrong with the permissions of a file that holds a secret: any
/// access by group or others.
fn secret_mode_problem(p: &Path, meta: &std::fs::Metadata) -> Option<String> {
    use std::os::unix::fs::PermissionsExt as _;
    let mode = meta.permissions().mode() & 0o777;
    (mode & 0o077 != 0).then(|| format!("{} is readable or writable by group or others (mode {mode:04o}); it holds a secret: chmod 600 it, owned by the service user", p.display()))
}

/// The key of an `output.auth_key_file` (or `listen --auth-key-file`):
/// a regular file readable by its owner only, as for
/// `mqtt.password_file`, holding 64 hexadecimal digits
/// ([`trackfuse_protocol::auth::AuthKey::from_hex_text`]). The error names
/// the file and what is wrong.
pub fn read_auth_key(p: &Path) -> Result<trackfuse_protocol::auth::AuthKey, String> {
    use std::io::Read as _;
    let meta = std::fs::metadata(p).map_err(|e| format!("cannot read {}: {e}", p.display()))?;
    if !meta.is_file() {
        return Err(format!("{} is not a regular file", p.display()));
    }
    if let Some(problem) = secret_mode_problem(p, &meta) {
        return Err(problem);
    }
    // A key file is 64 digits and a newline; read a little more than that
    // at most, so a wrong path (a log, /dev/zero) is refused, not slurped.
    let mut text = String::new();
    std::fs::File::open(p)
        .and_then(|f| f.take(256).read_to_string(&mut text))
        .map_err(|e| format!("cannot read {}: {e}", p.display()))?;
    trackfuse_protocol::auth::AuthKey::from_hex_text(&text)
        .map_err(|e| format!("{}: {e}", p.display()))
}

/// `host`, `host:port`, `[v6]` or `[v6]:port`.
fn parse_broker(text: &str, default_port: u16) -> Result<(String, u16), String> {
    let t = text.trim();
    let bad = || {
        format!(
            "{text:?} is not a broker address; expected HOST or HOST:PORT such as \"broker.local:1883\", \"127.0.0.1:1883\" or \"[::1]:1883\""
        )
    };
    let (host, port) = if let Some(rest) = t.strip_prefix('[') {
        let (h, after) = rest.split_once(']').ok_or_else(bad)?;
        h.parse::<Ipv6Addr>().map_err(|_| bad())?;
        match after {
            "" => (h, None),
            p => (h, Some(p.strip_prefix(':').ok_or_else(bad)?)),
        }
    } else {
        match t.rsplit_once(':') {
            Some((h, p)) if !h.contains(':') => (h, Some(p)),
            Some(_) => return Err(bad()),
            None => (t, None),
        }
    };
    if host.is_empty()
        || host
            .chars()
            .any(|ch| ch.is_whitespace() || ch.is_control() || ch == '/')
    {
        return Err(bad());
    }
    let port = match port {
        None => default_port,
        Some(p) => p.parse::<u16>().ok().filter(|&p| p > 0).ok_or_else(bad)?,
    };
    Ok((host.to_string(), port))
}

/// `[alignment]`: exactly one of `c_g_n` and `file` (with `station`).
/// Problems in the alignment file itself are reported against that file.
fn validate_alignment(
    c: &mut Checker<'_>,
    al: &Spanned<raw::Alignment>,
    config_path: &Path,
) -> Option<AlignmentConfig> {
    let a = al.get_ref();
    match (&a.c_g_n, &a.file) {
        (Some(rows), None) => {
            if let Some(st) = &a.station {
                c.push(
                    st.span(),
                    "alignment.station",
                    "only valid together with alignment.file".to_string(),
                );
            }
            let c_g_n = c.rotation(rows, "alignment.c_g_n")?;
            Some(AlignmentConfig {
                c_g_n,
                source: AlignmentSource::Inline,
            })
        }
        (None, Some(file)) => {
            let Some(station) = &a.station else {
                c.push(
                    file.span(),
                    "alignment.station",
                    "missing; alignment.file needs alignment.station, the name of the station to use".to_string(),
                );
                return None;
            };
            let file_path = resolve_relative(config_path, Path::new(file.get_ref()));
            let text =
                match crate::files::read_text_bounded(&file_path, crate::files::MAX_CONFIG_BYTES) {
                    Ok(t) => t,
                    Err(e) => {
                        c.push(
                            file.span(),
                            "alignment.file",
                            format!("{}: {e}", file_path.display()),
                        );
                        return None;
                    }
                };
            let af = match AlignmentFile::parse(&text, &file_path) {
                Ok(af) => af,
                Err(errs) => {
                    c.errors.extend(errs);
                    return None;
                }
            };
            let Some(st) = af.station(station.get_ref()) else {
                let names: Vec<&str> = af.stations.iter().map(|s| s.name.as_str()).collect();
                c.push(
                    station.span(),
                    "alignment.station",
                    format!(
                        "no station {:?} in {}; it has {}",
                        station.get_ref(),
                        file_path.display(),
                        quoted(&names)
                    ),
                );
                return None;
            };
            // AlignmentFile::parse has checked it is a rotation; make it exact.
            let c_g_n = exact_rotation(&rows_to_matrix(&st.c_g_n));
            Some(AlignmentConfig {
                c_g_n,
                source: AlignmentSource::File {
                    path: file_path,
                    station: station.get_ref().clone(),
                },
            })
        }
        (Some(rows), Some(file)) => {
            let start = rows.span().start.max(file.span().start);
            c.push(
                start..start,
                "alignment",
                "both c_g_n and file are given; expected exactly one (c_g_n, or file with station)"
                    .to_string(),
            );
            None
        }
        (None, None) => {
            c.push(
                al.span(),
                "alignment",
                "expected exactly one of c_g_n, or file with station; found neither".to_string(),
            );
            None
        }
    }
}

/// `p` relative to the directory of `base_file`, unless absolute.
fn resolve_relative(base_file: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        return p.to_path_buf();
    }
    match base_file.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir.join(p),
        _ => p.to_path_buf(),
    }
}

fn quoted(names: &[&str]) -> String {
    if names.is_empty() {
        return "none".to_string();
    }
    names
        .iter()
        .map(|n| format!("{n:?}"))
        .collect::<Vec<_>>()
        .join(", ")
}

/// An error about a whole file (it could not be read): line 1, column 1.
fn file_error(path: &Path, message: String) -> InputError {
    InputError {
        location: Location::new(path, 1, 1),
        field: String::new(),
        message,
    }
}

/// 1-based line and character column of byte offset `pos` in `text`.
pub(crate) fn line_column(text: &str, pos: usize) -> (usize, usize) {
    let mut pos = pos.min(text.len());
    while !text.is_char_boundary(pos) {
        pos -= 1;
    }
    let before = &text[..pos];
    let line_start = before.rfind('\n').map_or(0, |i| i + 1);
    let line = before.bytes().filter(|&b| b == b'\n').count() + 1;
    (line, before[line_start..].chars().count() + 1)
}

/// Turns a toml/serde error into an [`InputError`] at its span, with the
/// dotted key path found from the span and serde's wording adapted to TOML.
fn toml_error(e: &toml::de::Error, text: &str, path: &Path) -> InputError {
    let span = e.span().unwrap_or(0..0);
    let (line, column) = line_column(text, span.start);
    // An empty span is the document itself (a missing top-level key).
    let mut field = if span.is_empty() {
        String::new()
    } else {
        key_path_at(text, span.start).unwrap_or_default()
    };
    let raw_msg = e.message().trim();
    let message = if let Some(rest) = raw_msg.strip_prefix("missing field `") {
        // The span is that of the table missing the key: name the key.
        let key = rest.split('`').next().unwrap_or_default();
        field = if field.is_empty() {
            key.to_string()
        } else {
            format!("{field}.{key}")
        };
        "required key is missing".to_string()
    } else if let Some(rest) = raw_msg.strip_prefix("unknown field `") {
        let expected = rest.split_once(", expected ").map_or("", |(_, x)| x);
        if expected.is_empty() {
            "unknown key".to_string()
        } else {
            format!("unknown key; expected {expected}")
        }
    } else {
        raw_msg
            .replace("expected f64", "expected a number")
            .replace("expected i64", "expected an integer")
            .replace("expected u32", "expected a non-negative integer")
            .replace("expected a sequence", "expected an array")
    };
    InputError {
        location: Location::new(path, line, column),
        field,
        message,
    }
}

/// The dotted key path (`fusion.gate_sigma`, `stations[1].c_g_n`) of the key
/// or value at byte offset `pos`, or of the innermost table whose header is
/// there. `None` if the text does not parse or nothing is there.
fn key_path_at(text: &str, pos: usize) -> Option<String> {
    use toml::de::{DeTable, DeValue};

    fn contains(span: &Range<usize>, pos: usize) -> bool {
        span.contains(&pos) || (span.is_empty() && span.start == pos)
    }

    fn in_value(v: &Spanned<DeValue<'_>>, pos: usize, path: &mut Vec<String>) -> bool {
        match v.get_ref() {
            DeValue::Table(t) => in_table(t, pos, path) || contains(&v.span(), pos),
            DeValue::Array(items) => {
                for (i, item) in items.iter().enumerate() {
                    if let DeValue::Table(t) = item.get_ref() {
                        path.push(format!("[{i}]"));
                        if in_table(t, pos, path) || contains(&item.span(), pos) {
                            return true;
                        }
                        path.pop();
                    }
                }
                contains(&v.span(), pos)
            }
            _ => contains(&v.span(), pos),
        }
    }

    fn in_table(t: &DeTable<'_>, pos: usize, path: &mut Vec<String>) -> bool {
        for (k, v) in t.iter() {
            path.push(k.get_ref().to_string());
            if contains(&k.span(), pos) || in_value(v, pos, path) {
                return true;
            }
            path.pop();
        }
        false
    }

    let doc = DeTable::parse(text).ok()?;
    let mut path = Vec::new();
    if !in_table(doc.get_ref(), pos, &mut path) {
        return None;
    }
    let mut out = String::new();
    for p in path {
        if !out.is_empty() && !p.starts_with('[') {
            out.push('.');
        }
        out.push_str(&p);
    }
    Some(out)
}

// ---------------------------------------------------------------------------
// The alignment file (`docs/calibration.md`).
// ---------------------------------------------------------------------------

/// How `calibrate` estimated the alignment.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AlignmentMethod {
    /// All stations and C_t^b by one least-squares fit.
    Joint,
    /// The paper's step-by-step procedure.
    Paper,
}

impl AlignmentMethod {
    pub fn as_str(self) -> &'static str {
        match self {
            AlignmentMethod::Joint => "joint",
            AlignmentMethod::Paper => "paper",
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
    pub body: AlignmentBody,
    pub stations: Vec<AlignmentStation>,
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

/// A matrix from its rows.
pub fn rows_to_matrix(rows: &[[f64; 3]; 3]) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| rows[i][j])
}

/// The rows of a matrix.
pub fn matrix_to_rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

impl AlignmentFile {
    /// Reads and checks an alignment file: valid TOML of this layout, every
    /// matrix a proper rotation within [`ROTATION_TOLERANCE`], station names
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
        let c_t_b = keep(&mut c, &raw.body.c_t_b, "body.c_t_b");
        let res = &raw.body.orthogonality_residual;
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
        let body = AlignmentBody {
            c_t_b,
            orthogonality_residual: *res.get_ref(),
        };
        c.finish(AlignmentFile {
            method: raw.method,
            body,
            stations,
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
        fn value<T: Serialize + ?Sized>(v: &T) -> String {
            let mut s = String::new();
            // Serialising plain numbers, strings and arrays cannot fail.
            let _ = v.serialize(toml::ser::ValueSerializer::new(&mut s));
            s
        }
        // A matrix one row per line, so that a diff shows which row moved.
        let matrix = |m: &[[f64; 3]; 3]| {
            let rows: Vec<String> = m.iter().map(|r| format!("    {},\n", value(r))).collect();
            format!("[\n{}]", rows.concat())
        };
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# trackfuse alignment file, written by `trackfuse calibrate`."
        );
        let _ = writeln!(s, "method = {}", value(self.method.as_str()));
        let _ = writeln!(s, "\n[body]");
        let _ = writeln!(s, "# C_t^b by rows, a proper rotation.");
        let _ = writeln!(s, "c_t_b = {}", matrix(&self.body.c_t_b));
        let _ = writeln!(
            s,
            "# Orthogonality residual of the raw estimate, before projection."
        );
        let _ = writeln!(
            s,
            "orthogonality_residual = {}",
            value(&self.body.orthogonality_residual)
        );
        for st in &self.stations {
            let _ = writeln!(s, "\n[[stations]]");
            let _ = writeln!(s, "name = {}", value(st.name.as_str()));
            let _ = writeln!(s, "# C_g^n by rows, a proper rotation.");
            let _ = writeln!(s, "c_g_n = {}", matrix(&st.c_g_n));
            let _ = writeln!(
                s,
                "# Its Table 2 angles (paper-notes.md) and their 1-sigma uncertainty, degrees."
            );
            let _ = writeln!(s, "euler_deg = {}", value(&st.euler_deg));
            let _ = writeln!(s, "sigma_deg = {}", value(&st.sigma_deg));
            let _ = writeln!(s, "# Pose rows used (0: C_g^n from the turntable rows).");
            let _ = writeln!(s, "poses = {}", st.poses);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trackfuse_core::conventions::{Euler, Table2Angles};

    const MINIMAL: &str = "[site]\nlatitude_deg = 39.1\n\n[alignment]\nc_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n";

    fn p() -> &'static Path {
        Path::new("test.toml")
    }

    fn errors(text: &str) -> Vec<InputError> {
        parse(text, p()).expect_err("config should be rejected")
    }

    fn one_error(text: &str) -> InputError {
        let e = errors(text);
        assert_eq!(e.len(), 1, "{e:#?}");
        e.into_iter().next().unwrap()
    }

    /// A scratch directory unique to one test.
    fn scratch_dir(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("trackfuse-config-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn minimal_replay_config_loads_with_defaults() {
        let c = parse(MINIMAL, p()).unwrap();
        assert_eq!(
            c.site,
            SiteConfig {
                latitude_deg: 39.1,
                height_m: 0.0,
                gravity_mps2: None
            }
        );
        assert!((c.alignment.c_g_n - Matrix3::identity()).amax() < 1e-15);
        assert_eq!(c.alignment.source, AlignmentSource::Inline);
        assert_eq!(c.fusion, FusionConfig::default());
        assert_eq!(c.tracker, TrackerConfig::default());
        assert_eq!(c.ahrs, AhrsConfig::default());
        assert_eq!(c.output, OutputConfig::default());
    }

    #[test]
    fn defaults_are_the_documented_ones() {
        let f = FusionConfig::default();
        assert_eq!(f.max_dead_reckoning_s, 10.0);
        assert_eq!(f.lever_arm_m, Vector3::zeros());
        assert_eq!(
            [
                f.tracker_noise_um,
                f.tracker_noise_um_per_m,
                f.accel_noise_ug_per_rthz,
                f.attitude_noise_deg,
                f.accel_bias_mg,
                f.accel_bias_walk_ug_per_rts,
                f.tilt_wander_deg,
                f.tilt_wander_time_s,
                f.initial_velocity_sigma_mps,
                f.gate_sigma,
                f.reject_reset_s
            ],
            [15.0, 5.0, 100.0, 0.01, 5.0, 10.0, 0.03, 60.0, 5.0, 5.0, 0.5]
        );
        let t = TrackerConfig::default();
        assert_eq!(t.connect.to_string(), "127.0.0.1:7000");
        assert_eq!(
            (t.protocol, t.unit, t.timeout_ms, t.latency_ms),
            (TrackerProtocol::Text, LengthUnit::Millimetre, 50.0, 0.0)
        );
        let a = AhrsConfig::default();
        assert_eq!(a.device, PathBuf::from("/dev/ttyUSB0"));
        assert_eq!(
            (a.baud, a.protocol, a.latency_ms, a.mounting),
            (115_200, AhrsProtocol::Text, 0.0, None)
        );
        assert_eq!(a.c_s_b(), Matrix3::identity());
        let o = OutputConfig::default();
        assert_eq!(o.listen.to_string(), "0.0.0.0:7700");
        assert_eq!((o.rate_hz, o.lease_s, o.max_subscribers), (100.0, 10.0, 32));
        assert_eq!(o.allow, vec!["127.0.0.0/8".parse::<IpNetwork>().unwrap()]);
        assert!(o.destinations.is_empty() && o.sick_destinations.is_empty());
    }

    #[test]
    fn shipped_annotated_config_matches_the_defaults() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/trackfuse.toml");
        let c = load(&path).unwrap_or_else(|e| {
            panic!(
                "{}",
                e.iter()
                    .map(|e| e.to_string())
                    .collect::<Vec<_>>()
                    .join("\n")
            )
        });
        assert_eq!(c.fusion, FusionConfig::default());
        assert_eq!(c.tracker, TrackerConfig::default());
        assert_eq!(c.ahrs, AhrsConfig::default());
        assert_eq!(c.output, OutputConfig::default());
        assert_eq!(c.site.height_m, 0.0);
        assert_eq!(c.site.gravity_mps2, None);
    }

    #[test]
    fn daemon_sections_parse_and_default() {
        let c = parse(MINIMAL, p()).unwrap();
        assert_eq!(c.simulator, None);
        assert_eq!(c.record, None);
        let text = format!(
            "{MINIMAL}\n[output]\nmulticast_ttl = 4\nmulticast_interface = \"192.168.1.20\"\nmulticast_loop = false\ndestinations = [\"239.255.77.1:7701\"]\n\n[simulator]\nscenario = \"agv\"\nseed = 7\nahrs_rate_hz = 400.0\nloop = false\n\n[record]\ndir = \"rec\"\n"
        );
        let c = parse(&text, Path::new("/etc/trackfuse/run.toml")).unwrap();
        assert_eq!(c.output.multicast_ttl, 4);
        assert_eq!(
            c.output.multicast_interface,
            Some(Ipv4Addr::new(192, 168, 1, 20))
        );
        assert!(!c.output.multicast_loop);
        let sim = c.simulator.unwrap();
        assert_eq!(
            sim,
            SimulatorConfig {
                scenario: "agv".into(),
                seed: 7,
                ahrs_rate_hz: Some(400.0),
                tracker_rate_hz: None,
                tracker_latency_ms: 0.0,
                looping: false,
            }
        );
        // A relative recording directory is relative to the config file.
        assert_eq!(c.record.unwrap().dir, PathBuf::from("/etc/trackfuse/rec"));
        // An empty [simulator] table means the defaults.
        let c = parse(&format!("{MINIMAL}\n[simulator]\n"), p()).unwrap();
        assert_eq!(c.simulator, Some(SimulatorConfig::default()));
    }

    #[test]
    fn daemon_section_errors_name_line_and_field() {
        let text = format!(
            "{MINIMAL}[output]\nmulticast_ttl = 0\nmulticast_interface = \"x\"\ndestinations = [\"127.0.0.1:0\"]\n[simulator]\nscenario = \"nope\"\nseed = -1\nahrs_rate_hz = 0.5\n[record]\ndir = \"\"\n"
        );
        let e = errors(&text);
        let fields: Vec<(&str, usize)> = e
            .iter()
            .map(|e| (e.field.as_str(), e.location.line))
            .collect();
        assert_eq!(
            fields,
            [
                ("output.multicast_ttl", 7),
                ("output.multicast_interface", 8),
                ("output.destinations", 9),
                ("simulator.scenario", 11),
                ("simulator.seed", 12),
                ("simulator.ahrs_rate_hz", 13),
                ("record.dir", 15),
            ]
        );
        assert_eq!(
            one_error(&format!("{MINIMAL}[record]\n")).field,
            "record.dir"
        );
        assert_eq!(
            one_error(&format!("{MINIMAL}[simulator]\nspeed = 2\n")).field,
            "simulator.speed"
        );
    }

    #[test]
    fn health_section_parses_defaults_and_errors() {
        assert_eq!(parse(MINIMAL, p()).unwrap().health, None);
        let c = parse(&format!("{MINIMAL}[health]\n"), p()).unwrap();
        assert_eq!(
            c.health,
            Some(HealthConfig {
                socket: Some(PathBuf::from(DEFAULT_HEALTH_SOCKET)),
                http: None
            })
        );
        let c = parse(
            &format!("{MINIMAL}[health]\nsocket = \"run/h.sock\"\nhttp = \"127.0.0.1:9700\"\n"),
            Path::new("/etc/trackfuse/t.toml"),
        )
        .unwrap();
        assert_eq!(
            c.health,
            Some(HealthConfig {
                socket: Some(PathBuf::from("/etc/trackfuse/run/h.sock")),
                http: Some("127.0.0.1:9700".parse().unwrap())
            })
        );
        let c = parse(
            &format!("{MINIMAL}[health]\nsocket = \"\"\nhttp = \"[::1]:9700\"\n"),
            p(),
        )
        .unwrap();
        assert_eq!(c.health.unwrap().socket, None);

        let long = format!("/{}", "s".repeat(MAX_SOCKET_PATH));
        let text = format!("{MINIMAL}[health]\nsocket = \"{long}\"\nhttp = \"localhost:9700\"\n");
        let fields: Vec<(String, usize)> = errors(&text)
            .into_iter()
            .map(|e| (e.field, e.location.line))
            .collect();
        assert_eq!(
            fields,
            [
                ("health.socket".to_string(), 7),
                ("health.http".to_string(), 8)
            ]
        );
        let e = one_error(&format!("{MINIMAL}[health]\nsocket = \"\"\n"));
        assert_eq!((e.field.as_str(), e.location.line), ("health", 6), "{e}");
        assert!(e.message.contains("serve nothing"), "{e}");
        assert_eq!(
            one_error(&format!("{MINIMAL}[health]\nport = 9700\n")).field,
            "health.port"
        );
    }

    #[test]
    fn shipped_demo_config_matches_the_demo_scenario() {
        // `run --config config/demo.toml` compares the fused output with
        // the simulator's truth: the world it describes must be the
        // scenario's.
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/demo.toml");
        let demo = load(&path).unwrap();
        let sim = demo.simulator.clone().unwrap();
        let scenario = crate::sim::scenario::Scenario::by_name(&sim.scenario, sim.seed).unwrap();
        let expected = parse(&scenario.config_toml(), p()).unwrap();
        assert_eq!(demo.site, expected.site);
        assert_eq!(demo.alignment.c_g_n, expected.alignment.c_g_n);
        assert_eq!(demo.fusion, expected.fusion);
        assert_eq!(demo.tracker.timeout_ms, expected.tracker.timeout_ms);
    }

    #[test]
    fn full_config_parses_every_key() {
        let text = r#"
[site]
latitude_deg = -33.9
height_m = 120.5
gravity_mps2 = 9.797

[alignment]
c_g_n = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]

[fusion]
max_dead_reckoning_s = 4
lever_arm_m = [0.1, -0.2, 1.5]
tracker_noise_um = 20
gate_sigma = 4.5

[tracker]
connect = "[::1]:7001"
protocol = "emscon"
unit = "m"
timeout_ms = 80.0
latency_ms = 2.5

[ahrs]
device = "/dev/pts/7"
baud = 921600
protocol = "xsens-mtdata2"
latency_ms = 1.0

[output]
listen = "127.0.0.1:7701"
rate_hz = 50
lease_s = 5
max_subscribers = 4
allow = ["10.1.2.3/8", "::1", "fd00::/8"]
destinations = ["239.1.2.3:7800"]
sick_destinations = ["192.168.0.10:5010", "192.168.0.11:5010"]
"#;
        let c = parse(text, p()).unwrap();
        assert_eq!(c.site.gravity_mps2, Some(9.797));
        assert!(
            (c.alignment.c_g_n - Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)).amax()
                < 1e-15
        );
        assert_eq!(c.fusion.lever_arm_m, Vector3::new(0.1, -0.2, 1.5));
        assert_eq!(c.fusion.max_dead_reckoning_s, 4.0);
        assert_eq!(c.fusion.tracker_noise_um_per_m, 5.0);
        assert_eq!(c.tracker.connect.to_string(), "[::1]:7001");
        assert_eq!(c.tracker.protocol, TrackerProtocol::Emscon);
        assert_eq!(c.tracker.unit.metres_per_unit(), 1.0);
        assert_eq!(c.ahrs.baud, 921_600);
        assert_eq!(c.ahrs.mounting(), Mounting::Flu);
        assert_eq!(c.output.max_subscribers, 4);
        assert_eq!(c.output.allow[0].to_string(), "10.0.0.0/8");
        assert_eq!(c.output.allow[1].to_string(), "::1/128");
        assert_eq!(c.output.destinations.len(), 1);
        assert_eq!(c.output.sick_destinations.len(), 2);
    }

    #[test]
    fn output_max_per_host_range() {
        let c = parse(&format!("{MINIMAL}[output]\nmax_per_host = 4096\n"), p()).unwrap();
        assert_eq!(c.output.max_per_host, 4096);
        assert_eq!(parse(MINIMAL, p()).unwrap().output.max_per_host, 4);
        for bad in ["0", "-1", "4097", "99999999999"] {
            let e = one_error(&format!("{MINIMAL}[output]\nmax_per_host = {bad}\n"));
            assert_eq!(
                (e.field.as_str(), e.location.line, e.location.column),
                ("output.max_per_host", 7, 16),
                "{e}"
            );
            assert!(e.message.contains("[1, 4096]"), "{e}");
        }
    }

    #[test]
    fn output_auth_key_file_is_secret_and_holds_a_key() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = scratch_dir("auth-key");
        let key = dir.join("auth.key");
        let config = dir.join("trackfuse.toml");
        // Relative to the config file's directory; value at line 7, column 17.
        let text = format!("{MINIMAL}[output]\nauth_key_file = \"auth.key\"\n");
        let hex = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";
        std::fs::write(&key, format!("{hex}\n")).unwrap();
        let at = |e: &InputError| (e.field.clone(), e.location.line, e.location.column);
        let expected = ("output.auth_key_file".to_string(), 7, 17);
        // The same rule, and message, as mqtt.password_file.
        for mode in [0o644, 0o640, 0o604, 0o660] {
            std::fs::set_permissions(&key, std::fs::Permissions::from_mode(mode)).unwrap();
            let e = parse(&text, &config).expect_err("readable by others");
            assert_eq!(e.len(), 1, "{e:#?}");
            assert_eq!(at(&e[0]), expected);
            assert!(
                e[0].message.contains(&format!("{mode:04o}")) && e[0].message.contains("chmod 600"),
                "{}",
                e[0]
            );
        }
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
        let o = parse(&text, &config).unwrap().output;
        assert_eq!(o.auth_key_file.as_deref(), Some(key.as_path()));
        assert_eq!(
            o.auth_key,
            Some(trackfuse_protocol::auth::AuthKey::from_hex_text(hex).unwrap())
        );
        // What the file holds is judged too, naming the file.
        for (content, why) in [
            ("", "found 0 characters"),
            ("0011", "found 4 characters"),
            (&"0".repeat(64), "all zeros"),
            (&format!("{}zz", &hex[..62]), "not a hexadecimal digit"),
            (&"a".repeat(300), "found 256 characters"),
        ] {
            std::fs::write(&key, content).unwrap();
            let e = parse(&text, &config).expect_err("a bad key");
            assert_eq!(e.len(), 1, "{e:#?}");
            assert_eq!(at(&e[0]), expected);
            assert!(
                e[0].message.contains(why) && e[0].message.contains("auth.key"),
                "{}",
                e[0]
            );
        }
        // Missing, or not a file.
        std::fs::remove_file(&key).unwrap();
        let e = parse(&text, &config).expect_err("missing");
        assert!(e[0].message.contains("cannot read"), "{}", e[0]);
        std::fs::create_dir(&key).unwrap();
        let e = parse(&text, &config).expect_err("a directory");
        assert!(e[0].message.contains("not a regular file"), "{}", e[0]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn unknown_key_names_its_line_and_column() {
        let e = one_error(&format!("{MINIMAL}\n[fusion]\n  gate_sigmaa = 3.0\n"));
        assert_eq!((e.location.line, e.location.column), (8, 3), "{e}");
        assert_eq!(e.field, "fusion.gate_sigmaa");
        assert!(
            e.message.contains("unknown key") && e.message.contains("`gate_sigma`"),
            "{e}"
        );
        assert_eq!(e.location.file, PathBuf::from("test.toml"));
        // An unknown table, and an invented section.
        let e = one_error(&format!("{MINIMAL}[simulation]\nx = 1\n"));
        assert_eq!(
            (e.location.line, e.location.column, e.field.as_str()),
            (6, 2, "simulation"),
            "{e}"
        );
    }

    #[test]
    fn wrong_type_names_its_line_and_column() {
        let e = one_error(
            "[site]\nlatitude_deg = \"north\"\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,1]]\n",
        );
        assert_eq!((e.location.line, e.location.column), (2, 16), "{e}");
        assert_eq!(e.field, "site.latitude_deg");
        assert!(e.message.contains("expected a number"), "{e}");
        // Inside a matrix.
        let e = one_error(
            "[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,\"z\"]] \n",
        );
        assert_eq!(
            (e.location.line, e.location.column, e.field.as_str()),
            (4, 31, "alignment.c_g_n"),
            "{e}"
        );
        // In an inline table, after a multi-byte character: columns count characters.
        let e =
            one_error("alignment = { station = \"é\", c_g_n = \"x\" }\n[site]\nlatitude_deg = 1\n");
        assert_eq!(
            (e.location.line, e.location.column, e.field.as_str()),
            (1, 38, "alignment.c_g_n"),
            "{e}"
        );
        assert!(e.message.contains("expected an array"), "{e}");
    }

    #[test]
    fn syntax_error_and_missing_keys() {
        let e = one_error("[site]\nlatitude_deg = = 1\n");
        assert_eq!((e.location.line, e.location.column), (2, 16), "{e}");
        let e = one_error("[site]\nheight_m = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,1]]\n");
        assert_eq!(e.field, "site.latitude_deg", "{e}");
        assert_eq!(e.location.line, 1);
        assert!(e.message.contains("required"), "{e}");
        let e = one_error("[site]\nlatitude_deg = 1\n");
        assert_eq!(e.field, "alignment", "{e}");
    }

    #[test]
    fn non_rotation_is_reported_with_its_line_and_how_far_off() {
        // Table 2 row 1 of the paper: off orthogonality by about 0.005.
        let text = "[site]\nlatitude_deg = 39.1\n[alignment]\n\nc_g_n = [[0.757416, -0.651733, 0.024910], [0.654029, 0.758383, 0.001283], [-0.019009, 0.021026, 1.000554]]\n";
        let e = one_error(text);
        assert_eq!(
            (e.location.line, e.location.column, e.field.as_str()),
            (5, 9, "alignment.c_g_n"),
            "{e}"
        );
        assert!(
            e.message.contains("not a proper rotation") && e.message.contains("determinant is "),
            "{e}"
        );
        let shown = e.to_string();
        assert!(
            shown.starts_with(
                "test.toml:5:9: alignment.c_g_n: not a proper rotation: C^T C differs"
            ),
            "{shown}"
        );
        // A reflection.
        let e = one_error(
            "[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,-1]]\n",
        );
        assert!(
            e.message.contains("reflection") && e.message.contains("-1.0"),
            "{e}"
        );
        // Wrong shape.
        let e = one_error("[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0]]\n");
        assert!(e.message.contains("3x3"), "{e}");
        // NaN.
        let e = one_error(
            "[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,nan]]\n",
        );
        assert!(e.message.contains("finite"), "{e}");
    }

    #[test]
    fn near_rotation_is_projected_exactly() {
        let r = Euler::from_deg(-40.77, 0.155, 1.745).c_g_b();
        let rows: Vec<String> = (0..3)
            .map(|i| format!("[{:.7}, {:.7}, {:.7}]", r[(i, 0)], r[(i, 1)], r[(i, 2)]))
            .collect();
        let text = format!(
            "[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [{}]\n",
            rows.join(", ")
        );
        let c = parse(&text, p()).unwrap();
        assert!(orthonormality_error(&c.alignment.c_g_n) < 1e-15);
        assert!((c.alignment.c_g_n - r).amax() < 1e-7);
    }

    #[test]
    fn every_semantic_problem_is_reported_together() {
        let text = r#"[site]
latitude_deg = 95
height_m = inf
gravity_mps2 = 10.5

[alignment]
c_g_n = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
station = "hall-a"

[fusion]
max_dead_reckoning_s = 0
lever_arm_m = [1, 2]
gate_sigma = -1
tilt_wander_time_s = nan

[tracker]
connect = "localhost"
protocol = "leica"
unit = "cm"
timeout_ms = 0

[ahrs]
baud = -9600
protocol = "mti"
mounting = "up"

[output]
rate_hz = 0
lease_s = -1
max_subscribers = 0
allow = ["127.0.0.0/8", "10.0.0.0/33", "example.net"]
destinations = ["1.2.3.4"]
"#;
        let errs = errors(text);
        let expected = [
            ("site.latitude_deg", 2),
            ("site.height_m", 3),
            ("site.gravity_mps2", 4),
            ("alignment.c_g_n", 7),
            ("alignment.station", 8),
            ("fusion.max_dead_reckoning_s", 11),
            ("fusion.lever_arm_m", 12),
            ("fusion.gate_sigma", 13),
            ("fusion.tilt_wander_time_s", 14),
            ("tracker.connect", 17),
            ("tracker.protocol", 18),
            ("tracker.unit", 19),
            ("tracker.timeout_ms", 20),
            ("ahrs.baud", 23),
            ("ahrs.protocol", 24),
            ("ahrs.mounting", 25),
            ("output.rate_hz", 28),
            ("output.lease_s", 29),
            ("output.max_subscribers", 30),
            ("output.allow", 31),
            ("output.allow", 31),
            ("output.destinations", 32),
        ];
        let found: Vec<(&str, usize)> = errs
            .iter()
            .map(|e| (e.field.as_str(), e.location.line))
            .collect();
        assert_eq!(found, expected, "{errs:#?}");
        assert_eq!(
            errs[0].to_string(),
            "test.toml:2:16: site.latitude_deg: 95 is out of range; expected a latitude in (-90, 90) deg"
        );
        // The value as written, not as a float prints.
        assert!(
            errs[8].to_string().ends_with(
                "fusion.tilt_wander_time_s: nan is out of range; expected a time in [0.1, 1000000] s"
            ),
            "{}",
            errs[8]
        );
        assert!(errs[19].location.column < errs[20].location.column);
        assert!(
            errs[10].message.contains("\"text\", \"emscon\""),
            "{}",
            errs[10]
        );
        assert!(
            errs[14].message.contains("\"xsens-mtdata2\""),
            "{}",
            errs[14]
        );
    }

    #[test]
    fn alignment_needs_exactly_one_source() {
        let e = one_error("[site]\nlatitude_deg = 1\n[alignment]\n");
        assert!(e.message.contains("neither"), "{e}");
        assert_eq!(e.location.line, 3);
        let e = one_error(
            "[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,1]]\nfile = \"a.toml\"\nstation = \"x\"\n",
        );
        assert!(e.message.contains("both"), "{e}");
        let e = one_error("[site]\nlatitude_deg = 1\n[alignment]\nfile = \"a.toml\"\n");
        assert_eq!(e.field, "alignment.station", "{e}");
    }

    fn sample_alignment() -> AlignmentFile {
        let a = Euler::from_deg(-40.7667, 0.155, 1.745).c_g_b();
        let b = Euler::from_deg(12.0, -0.5, 0.25).c_g_b();
        let body = Euler::from_deg(0.3, 0.1, -0.2).c_g_b();
        let station = |name: &str, m: &Matrix3<f64>, poses| {
            let ang = Table2Angles::from_c_g_n(m).to_deg();
            AlignmentStation {
                name: name.to_string(),
                c_g_n: matrix_to_rows(m),
                euler_deg: AnglesDeg {
                    yaw: ang[0],
                    pitch: ang[1],
                    roll: ang[2],
                },
                sigma_deg: AnglesDeg {
                    yaw: 0.029,
                    pitch: 0.233,
                    roll: 0.171,
                },
                poses,
            }
        };
        AlignmentFile {
            method: AlignmentMethod::Joint,
            body: AlignmentBody {
                c_t_b: matrix_to_rows(&body),
                orthogonality_residual: 0.0051,
            },
            stations: vec![station("hall-a", &a, 12), station("hall \"b\"", &b, 0)],
        }
    }

    #[test]
    fn alignment_file_round_trips_with_full_precision() {
        let af = sample_alignment();
        for text in [toml::to_string(&af).unwrap(), af.to_toml_string()] {
            let back = AlignmentFile::parse(&text, Path::new("ALIGN.toml"))
                .unwrap_or_else(|e| panic!("{e:?}\n{text}"));
            assert_eq!(back, af, "{text}");
        }
        let text = af.to_toml_string();
        assert!(
            text.contains("\n[[stations]]\nname = \"hall-a\"\n# C_g^n by rows, a proper rotation.\nc_g_n = [\n    [0."),
            "{text}"
        );
        assert!(text.contains("euler_deg = { yaw = "), "{text}");
        assert!(
            text.contains("method = \"joint\"\n\n[body]\n# C_t^b by rows, a proper rotation.\nc_t_b = [\n    ["),
            "{text}"
        );
    }

    #[test]
    fn config_loads_a_station_from_a_relative_alignment_file() {
        let dir = scratch_dir("relative");
        std::fs::create_dir_all(dir.join("cal")).unwrap();
        let af = sample_alignment();
        std::fs::write(dir.join("cal/align.toml"), af.to_toml_string()).unwrap();
        let cfg = dir.join("trackfuse.toml");
        std::fs::write(&cfg, "[site]\nlatitude_deg = 39.1\n[alignment]\nfile = \"cal/align.toml\"\nstation = \"hall-a\"\n").unwrap();
        let c = load(&cfg).unwrap();
        let expected = exact_rotation(&af.stations[0].c_g_n_matrix());
        assert_eq!(c.alignment.c_g_n, expected);
        assert_eq!(
            c.alignment.source,
            AlignmentSource::File {
                path: dir.join("cal/align.toml"),
                station: "hall-a".into()
            }
        );

        // A station that is not there: the config's line, and the names.
        std::fs::write(&cfg, "[site]\nlatitude_deg = 39.1\n[alignment]\nfile = \"cal/align.toml\"\nstation = \"hall-c\"\n").unwrap();
        let e = load(&cfg).unwrap_err();
        assert_eq!(e.len(), 1);
        assert_eq!(
            (
                e[0].location.file.clone(),
                e[0].location.line,
                e[0].field.as_str()
            ),
            (cfg.clone(), 5, "alignment.station")
        );
        assert!(
            e[0].message.contains("\"hall-a\", \"hall \\\"b\\\"\""),
            "{}",
            e[0]
        );

        // A broken alignment file: errors name that file and line.
        let broken =
            af.to_toml_string()
                .replacen("c_g_n = [\n", "c_g_n = [\n    [1.5, 0, 0],\n", 1);
        std::fs::write(dir.join("cal/align.toml"), &broken).unwrap();
        std::fs::write(&cfg, "[site]\nlatitude_deg = 39.1\n[alignment]\nfile = \"cal/align.toml\"\nstation = \"hall-a\"\n").unwrap();
        let e = load(&cfg).unwrap_err();
        assert_eq!(e[0].location.file, dir.join("cal/align.toml"), "{e:?}");
        assert!(e[0].location.line > 1);

        // A missing file: reported at alignment.file in the config.
        std::fs::write(&cfg, "[site]\nlatitude_deg = 39.1\n[alignment]\nfile = \"nope.toml\"\nstation = \"hall-a\"\n").unwrap();
        let e = load(&cfg).unwrap_err();
        assert_eq!(
            (e[0].location.line, e[0].field.as_str()),
            (4, "alignment.file"),
            "{e:?}"
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn alignment_file_errors_have_lines() {
        let mut af = sample_alignment();
        af.stations[1].name = "hall-a".into();
        let text = af.to_toml_string();
        let e = AlignmentFile::parse(&text, Path::new("A.toml")).unwrap_err();
        assert_eq!(e.len(), 1, "{e:?}");
        assert_eq!(e[0].field, "stations[1].name");
        let line = text
            .lines()
            .enumerate()
            .filter(|(_, l)| l.starts_with("name = \"hall-a\""))
            .nth(1)
            .unwrap()
            .0
            + 1;
        assert_eq!(e[0].location.line, line);
        assert!(
            e[0].to_string().starts_with(&format!(
                "A.toml:{line}:8: stations[1].name: station \"hall-a\" appears"
            )),
            "{}",
            e[0]
        );
        let af = sample_alignment();
        // An unknown key inside the second station.
        let text = af.to_toml_string() + "colour = \"red\"\n";
        let e = AlignmentFile::parse(&text, Path::new("A.toml")).unwrap_err();
        assert_eq!(e[0].field, "stations[1].colour", "{e:?}");
        assert_eq!(e[0].location.line, text.lines().count());
    }

    #[test]
    fn engine_config_converts_to_si() {
        let text = format!(
            "{MINIMAL}[fusion]\nmax_dead_reckoning_s = 2.5\nlever_arm_m = [0.1, 0.2, 0.3]\n\
             tracker_noise_um = 20\ntracker_noise_um_per_m = 4\naccel_noise_ug_per_rthz = 50\nattitude_noise_deg = 0.02\n\
             accel_bias_mg = 2\naccel_bias_walk_ug_per_rts = 30\ntilt_wander_deg = 0.05\ntilt_wander_time_s = 120\n\
             initial_velocity_sigma_mps = 3\ngate_sigma = 6\nreject_reset_s = 0.25\n[tracker]\ntimeout_ms = 40\n"
        );
        let c = parse(&text, p()).unwrap();
        let e = c.engine_config();
        assert_eq!(e.earth, Earth::new(39.1f64.to_radians(), 0.0, None));
        assert!((e.c_g_n - Matrix3::identity()).amax() < 1e-15);
        assert_eq!(e.lever_arm_b, Vector3::new(0.1, 0.2, 0.3));
        assert_eq!(e.tracker_timeout_ns, 40_000_000);
        assert_eq!(e.max_dead_reckoning_ns, 2_500_000_000);
        assert_eq!(e.reject_reset_ns, 250_000_000);
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-15 * b.abs().max(1e-300);
        assert!(close(e.tracker_noise_m, 20e-6) && close(e.tracker_noise_per_m, 4e-6));
        assert_eq!(e.gate, 6.0);
        let n = e.noise;
        assert!(
            close(n.accel_density, 50e-6 * 9.80665),
            "{}",
            n.accel_density
        );
        assert!(close(n.attitude_white, 0.02f64.to_radians()));
        assert!(close(n.bias_initial, 2e-3 * 9.80665));
        assert!(close(n.bias_walk, 30e-6 * 9.80665));
        assert!(close(n.tilt_sigma, 0.05f64.to_radians()));
        assert_eq!((n.tilt_time, n.velocity_initial), (120.0, 3.0));
        // A gravity override reaches the Earth model.
        let c = parse(
            &MINIMAL.replace(
                "latitude_deg = 39.1",
                "latitude_deg = 39.1\ngravity_mps2 = 9.8",
            ),
            p(),
        )
        .unwrap();
        assert_eq!(c.engine_config().earth.gravity, 9.8);
    }

    #[test]
    fn networks_and_mountings() {
        let n: IpNetwork = "192.168.1.77/24".parse().unwrap();
        assert_eq!(n.to_string(), "192.168.1.0/24");
        assert!(n.contains("192.168.1.200".parse().unwrap()));
        assert!(!n.contains("192.168.2.1".parse().unwrap()));
        assert!(n.contains("::ffff:192.168.1.9".parse().unwrap()));
        assert!(
            "0.0.0.0/0"
                .parse::<IpNetwork>()
                .unwrap()
                .contains("8.8.8.8".parse().unwrap())
        );
        assert!(
            "fd00::/8"
                .parse::<IpNetwork>()
                .unwrap()
                .contains("fd12::1".parse().unwrap())
        );
        for bad in ["10.0.0.0/33", "10.0.0/8", "x", "::/129", "1.2.3.4/"] {
            assert!(bad.parse::<IpNetwork>().is_err(), "{bad}");
        }
        assert_eq!(parse_mounting("flu").unwrap(), Mounting::Flu);
        let m = parse_mounting("[[0, 1, 0], [1, 0, 0], [0, 0, -1]]").unwrap();
        assert_eq!(m.c_s_b(), Mounting::Frd.c_s_b());
        assert!(parse_mounting("[[1, 1, 0], [1, 0, 0], [0, 0, -1]]").is_err());
        assert!(parse_mounting("down").is_err());
        // Every preset is a proper rotation; flu maps device forward (x) to b's y.
        for (_, m) in Mounting::PRESETS {
            let c = m.c_s_b();
            assert!(orthonormality_error(&c) == 0.0 && c.determinant() == 1.0);
        }
        assert_eq!(Mounting::Flu.c_s_b() * Vector3::x(), Vector3::y());
        assert_eq!(Mounting::Frd.c_s_b() * Vector3::z(), -Vector3::z());
        let c = parse(
            &format!(
                "{MINIMAL}[ahrs]\nprotocol = \"vectornav\"\nmounting = [[1,0,0],[0,1,0],[0,0,1]]\n"
            ),
            p(),
        )
        .unwrap();
        assert_eq!(c.ahrs.c_s_b(), Matrix3::identity());
        let c = parse(&format!("{MINIMAL}[ahrs]\nprotocol = \"vectornav\"\n"), p()).unwrap();
        assert_eq!(c.ahrs.mounting(), Mounting::Frd);
    }

    #[test]
    fn line_column_counts_characters() {
        assert_eq!(line_column("ab\ncé=x", 6), (2, 3));
        assert_eq!(line_column("", 0), (1, 1));
        assert_eq!(line_column("a\n", 99), (2, 1));
    }

    // [mqtt]
    const MQTT: &str =
        "[mqtt]\nmanufacturer = \"acme\"\nserial_number = \"agv-0001\"\nmap_id = \"hall-a\"\n";

    #[test]
    fn mqtt_is_off_by_default_and_takes_its_documented_defaults() {
        assert_eq!(parse(MINIMAL, p()).unwrap().mqtt, None);
        let m = parse(&format!("{MINIMAL}{MQTT}"), p())
            .unwrap()
            .mqtt
            .unwrap();
        assert_eq!((m.broker_host.as_str(), m.broker_port), ("127.0.0.1", 1883));
        assert_eq!(m.client_id, "trackfuse-agv-0001");
        assert_eq!(
            (
                m.interface_name.as_str(),
                m.manufacturer.as_str(),
                m.serial_number.as_str(),
                m.map_id.as_str()
            ),
            ("uagv", "acme", "agv-0001", "hall-a")
        );
        assert_eq!(m.version, trackfuse_protocol::vda5050::Version::V2_1);
        assert_eq!(m.rate_hz, 10.0);
        assert_eq!(
            m.map_transform,
            trackfuse_protocol::vda5050::MapTransform::default()
        );
        assert_eq!((m.username, m.password_file, m.tls_ca), (None, None, None));
    }

    #[test]
    fn mqtt_keys_parse() {
        let c = parse(
            &format!(
                "{MINIMAL}{MQTT}broker = \"[::1]:1884\"\nclient_id = \"x\"\nversion = \"3.0.0\"\nrate_hz = 25\nmap_transform = [1.5, -2.0, 90.0]\ninterface_name = \"fleet\"\n"
            ),
            p(),
        )
        .unwrap();
        let m = c.mqtt.unwrap();
        assert_eq!((m.broker_host.as_str(), m.broker_port), ("::1", 1884));
        assert_eq!(
            (m.client_id.as_str(), m.interface_name.as_str()),
            ("x", "fleet")
        );
        assert_eq!(m.version, trackfuse_protocol::vda5050::Version::V3_0);
        assert_eq!(m.rate_hz, 25.0);
        assert_eq!((m.map_transform.x_m, m.map_transform.y_m), (1.5, -2.0));
        assert!((m.map_transform.theta_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
        assert_eq!(
            parse_broker("broker.local", 8883),
            Ok(("broker.local".to_string(), 8883))
        );
        assert_eq!(
            parse_broker("10.0.0.1:1", 1883),
            Ok(("10.0.0.1".to_string(), 1))
        );
        for bad in [
            "", ":1883", "a:0", "a:b", "::1:1883", "[::1", "[x]:1", "a b:1",
        ] {
            assert!(parse_broker(bad, 1883).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn mqtt_errors_name_the_key_line_and_column() {
        // Required keys, reported at the [mqtt] header (line 6).
        let e = errors(&format!("{MINIMAL}[mqtt]\n"));
        let got: Vec<_> = e
            .iter()
            .map(|e| (e.field.as_str(), e.location.line, e.location.column))
            .collect();
        assert_eq!(
            got,
            [
                ("mqtt.manufacturer", 6, 1),
                ("mqtt.serial_number", 6, 1),
                ("mqtt.map_id", 6, 1)
            ],
            "{e:#?}"
        );
        // Bad values, each at its own line.
        let e = errors(&format!(
            "{MINIMAL}{MQTT}broker = \"host:99999\"\nversion = \"2.0\"\nrate_hz = 0\nmap_transform = [1.0, 2.0]\ninterface_name = \"a/b\"\n"
        ));
        let got: Vec<_> = e
            .iter()
            .map(|e| (e.field.as_str(), e.location.line, e.location.column))
            .collect();
        assert_eq!(
            got,
            [
                ("mqtt.broker", 10, 10),
                ("mqtt.version", 11, 11),
                ("mqtt.rate_hz", 12, 11),
                ("mqtt.map_transform", 13, 17),
                ("mqtt.interface_name", 14, 18),
            ],
            "{e:#?}"
        );
        assert!(e[1].message.contains("\"2.1\""), "{}", e[1]);
        let e = one_error(&format!(
            "{MINIMAL}[mqtt]\nmanufacturer = \"acme\"\nserial_number = \"agv 1\"\nmap_id = \"m\"\n"
        ));
        assert_eq!(
            (e.field.as_str(), e.location.line),
            ("mqtt.serial_number", 8),
            "{e}"
        );
        let e = one_error(&format!("{MINIMAL}{MQTT}port = 1883\n"));
        assert_eq!(e.location.line, 10, "unknown keys are errors: {e}");
        let e = one_error(&format!(
            "{MINIMAL}{MQTT}tls_ca = \"/nonexistent/ca.pem\"\n"
        ));
        assert_eq!(e.field, "mqtt.tls_ca", "{e}");
        assert!(e.message.contains("/nonexistent/ca.pem"), "{e}");
    }

    #[test]
    fn mqtt_refuses_a_password_file_others_can_read() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir = scratch_dir("mqtt-password");
        let pw = dir.join("mqtt.password");
        std::fs::write(&pw, "secret\n").unwrap();
        let config = dir.join("trackfuse.toml");
        // Relative to the config file's directory.
        let text =
            format!("{MINIMAL}{MQTT}username = \"agv\"\npassword_file = \"mqtt.password\"\n");
        for mode in [0o644, 0o640, 0o604] {
            std::fs::set_permissions(&pw, std::fs::Permissions::from_mode(mode)).unwrap();
            let e = parse(&text, &config).expect_err("readable by others");
            assert_eq!(e.len(), 1, "{e:#?}");
            assert_eq!(
                (
                    e[0].field.as_str(),
                    e[0].location.line,
                    e[0].location.column
                ),
                ("mqtt.password_file", 11, 17)
            );
            assert!(
                e[0].message.contains(&format!("{mode:04o}")) && e[0].message.contains("chmod 600"),
                "{}",
                e[0]
            );
        }
        std::fs::set_permissions(&pw, std::fs::Permissions::from_mode(0o600)).unwrap();
        let m = parse(&text, &config).unwrap().mqtt.unwrap();
        assert_eq!(m.password_file.as_deref(), Some(pw.as_path()));
        assert_eq!(m.username.as_deref(), Some("agv"));
        // A password needs a username; a certificate needs its key and TLS.
        let e = one_error(&format!(
            "{MINIMAL}{MQTT}password_file = \"{}\"\n",
            pw.display()
        ));
        assert_eq!(e.field, "mqtt.password_file", "{e}");
        let e = errors(&format!("{MINIMAL}{MQTT}tls_cert = \"{}\"\n", pw.display()));
        let fields: Vec<_> = e.iter().map(|e| e.field.as_str()).collect();
        assert_eq!(fields, ["mqtt.tls_cert", "mqtt.tls_ca"], "{e:#?}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// A valid config (every section, `[mqtt]` with its required keys)
    /// with `key = value` set; and the line it is on.
    fn config_with(key: &str, value: &str) -> (String, usize) {
        let (section, name) = key.split_once('.').unwrap();
        let mut sections: Vec<(&str, Vec<String>)> = vec![
            ("site", vec!["latitude_deg = 39.1".into()]),
            (
                "alignment",
                vec!["c_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]".into()],
            ),
            ("fusion", vec![]),
            ("tracker", vec![]),
            ("ahrs", vec![]),
            ("output", vec![]),
            ("simulator", vec![]),
            (
                "mqtt",
                vec![
                    "manufacturer = \"acme\"".into(),
                    "serial_number = \"agv-1\"".into(),
                    "map_id = \"hall-a\"".into(),
                ],
            ),
        ];
        let keys = &mut sections.iter_mut().find(|(s, _)| *s == section).unwrap().1;
        keys.retain(|k| !k.starts_with(&format!("{name} =")));
        keys.push(format!("{name} = {value}"));
        let mut text = String::new();
        let mut line = 0;
        for (s, keys) in &sections {
            text.push_str(&format!("[{s}]\n"));
            for k in keys {
                text.push_str(k);
                text.push('\n');
                if *k == format!("{name} = {value}") && *s == section {
                    line = text.lines().count();
                }
            }
        }
        (text, line)
    }

    /// The value of `range` as TOML text: arrays for the array keys (the
    /// other components valid), integers for the integer keys.
    fn value_text(range: &KeyRange, x: f64) -> String {
        let number = if x.is_nan() {
            "nan".to_string()
        } else if x.is_infinite() {
            if x > 0.0 { "inf" } else { "-inf" }.to_string()
        } else if range.what == "an integer" || range.key == "ahrs.baud" {
            format!("{}", x as i64)
        } else {
            format!("{x:?}")
        };
        if range == &ranges::FUSION_LEVER_ARM_M || range == &ranges::MQTT_MAP_TRANSFORM_XY {
            format!("[{number}, 0.0, 0.0]")
        } else if range == &ranges::MQTT_MAP_TRANSFORM_THETA {
            format!("[0.0, 0.0, {number}]")
        } else {
            number
        }
    }

    /// Each range is enforced where it says: both ends accepted (or, open,
    /// just inside), just outside and the absurd values refused with the
    /// key, its line and the range in the message.
    #[test]
    fn every_range_is_enforced_at_its_ends() {
        let mut checked = 0;
        for r in ranges::ALL {
            let b = r.bounds;
            let integer = r.what == "an integer" || r.key == "ahrs.baud";
            let step = if integer {
                1.0
            } else {
                (b.max - b.min).min(1.0).max(b.min.abs()) * 1e-6
            };
            let max = if b.max.is_finite() { b.max } else { 1e15 };
            let inside = if b.open {
                vec![b.min + step, max - step]
            } else {
                vec![b.min, max]
            };
            let mut outside = vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -1e300];
            if b.open {
                outside.extend([b.min, b.max]);
            } else {
                outside.push(b.min - step.max(b.min.abs() * 1e-9));
            }
            if b.max.is_finite() {
                outside.extend([b.max + step.max(b.max.abs() * 1e-9), 1e300]);
            }
            for x in inside {
                let (text, _) = config_with(r.key, &value_text(r, x));
                if let Err(e) = parse(&text, p()) {
                    panic!("{} = {x:?} refused: {e:?}\n{text}", r.key);
                }
                checked += 1;
            }
            for x in outside {
                if integer && !x.is_finite() {
                    continue; // not an integer: a type error, tested elsewhere
                }
                if integer && x.abs() > 9e18 {
                    continue;
                }
                let (text, line) = config_with(r.key, &value_text(r, x));
                let e = errors(&text);
                assert_eq!(e.len(), 1, "{} = {x:?}: {e:#?}", r.key);
                assert_eq!(
                    (e[0].field.as_str(), e[0].location.line),
                    (r.key, line),
                    "{} = {x:?}: {}",
                    r.key,
                    e[0]
                );
                assert!(
                    e[0].message.contains(&b.interval()),
                    "{} = {x:?}: {}",
                    r.key,
                    e[0]
                );
                checked += 1;
            }
        }
        println!("{checked} edge values over {} keys", ranges::ALL.len());
        assert!(checked > 150, "{checked}");
    }

    /// The numeric keys `config/trackfuse.toml` shows (set or commented
    /// out), with the text of the comment block above each and its own
    /// line: `(key, text)`.
    fn annotated_numeric_keys() -> Vec<(String, String)> {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/trackfuse.toml");
        let text = std::fs::read_to_string(path).unwrap();
        let mut out = Vec::new();
        let mut section = String::new();
        let mut comments = String::new();
        for line in text.lines() {
            let bare = line.trim_start_matches('#').trim();
            if bare.starts_with('[') && bare.ends_with(']') && !bare.contains('=') {
                section = bare.trim_matches(['[', ']']).to_string();
                comments.clear();
                continue;
            }
            if let Some((k, v)) = bare.split_once(" = ") {
                let k = k.trim();
                // A number, or an array of numbers (not an empty one).
                let numeric = v
                    .trim_start_matches(|c: char| c == '[' || c.is_whitespace())
                    .starts_with(|c: char| c.is_ascii_digit() || c == '-' || c == '.')
                    && !v.contains('"');
                if numeric && k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
                    out.push((format!("{section}.{k}"), format!("{comments}\n{line}")));
                }
                comments.clear();
            } else if line.starts_with('#') {
                comments.push_str(line);
                comments.push('\n');
            } else {
                comments.clear();
            }
        }
        out
    }

    /// Every numeric key has a range, written next to the key in
    /// `config/trackfuse.toml` and in its docs table: a key added without
    /// one fails here, naming it.
    #[test]
    fn every_numeric_key_has_its_range_documented() {
        // Checked as rotations, not ranges.
        const ROTATIONS: [&str; 2] = ["alignment.c_g_n", "ahrs.mounting"];
        let annotated = annotated_numeric_keys();
        for (key, _) in &annotated {
            if ROTATIONS.contains(&key.as_str()) {
                continue;
            }
            assert!(
                ranges::ALL.iter().any(|r| r.key == key),
                "{key} is a numeric key of config/trackfuse.toml without a range in config::ranges::ALL"
            );
        }
        let docs = |name: &str| {
            std::fs::read_to_string(
                Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("docs")
                    .join(name),
            )
            .unwrap()
        };
        for r in ranges::ALL {
            let interval = r.bounds.interval();
            let (_, around) = annotated
                .iter()
                .find(|(k, _)| k == r.key)
                .unwrap_or_else(|| panic!("{} is not in config/trackfuse.toml", r.key));
            assert!(
                around.contains(&interval),
                "config/trackfuse.toml does not give {} its range {interval}:\n{around}",
                r.key
            );
            let (section, name) = r.key.split_once('.').unwrap();
            let file = match section {
                "site" | "fusion" => "fusion.md",
                "output" => "udp-output.md",
                "mqtt" => "mqtt.md",
                _ => "daemon.md",
            };
            let text = docs(file);
            let row = text
                .lines()
                .find(|l| l.starts_with(&format!("| `{name}`")))
                .unwrap_or_else(|| panic!("docs/{file} has no table row for {}", r.key));
            assert!(
                row.contains(&interval),
                "docs/{file} does not give {} its range {interval}: {row}",
                r.key
            );
        }
    }

    #[test]
    fn messages_say_the_range() {
        let e = one_error(&format!("{MINIMAL}[simulator]\nseed = -1\n"));
        assert_eq!(
            e.message,
            "-1 is out of range; expected an integer, at least 0"
        );
        let e = one_error(&format!("{MINIMAL}[output]\nrate_hz = 1e-300\n"));
        assert_eq!(
            e.to_string(),
            "test.toml:7:11: output.rate_hz: 1e-300 is out of range; expected a rate in [0.1, 10000] Hz"
        );
    }

    #[test]
    fn conversions_are_checked() {
        assert_eq!(nanos_from_secs(1.5), Some(1_500_000_000));
        assert_eq!(nanos_from_ms(50.0), Some(50_000_000));
        assert_eq!(nanos_from_secs(9.3e9), None);
        assert_eq!(nanos_from_secs(f64::NAN), None);
        assert_eq!(nanos_from_ms(-1e300), None);
        assert_eq!(
            period_of_rate(100.0),
            Some(std::time::Duration::from_millis(10))
        );
        for bad in [0.0, -1.0, 1e-300, f64::INFINITY, f64::NAN, 1e300] {
            assert_eq!(period_of_rate(bad), None, "{bad}");
        }
        // Every range's ends convert (the daemon's plan relies on it).
        for r in [
            ranges::OUTPUT_RATE_HZ,
            ranges::MQTT_RATE_HZ,
            ranges::SIMULATOR_AHRS_RATE_HZ,
        ] {
            assert!(
                period_of_rate(r.bounds.min).is_some() && period_of_rate(r.bounds.max).is_some()
            );
        }
        for r in [
            ranges::FUSION_MAX_DEAD_RECKONING_S,
            ranges::FUSION_REJECT_RESET_S,
            ranges::OUTPUT_LEASE_S,
        ] {
            assert!(nanos_from_secs(r.bounds.max).is_some());
        }
        // A config built in code, past any range: refused, not saturated.
        let mut c = parse(MINIMAL, p()).unwrap();
        c.fusion.max_dead_reckoning_s = 1e300;
        let e = c.try_engine_config().unwrap_err();
        assert!(e.contains("fusion.max_dead_reckoning_s"), "{e}");
        assert_eq!(c.engine_config().max_dead_reckoning_ns, i64::MAX);
    }
}
