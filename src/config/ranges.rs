//! The range of every numeric key, one constant a key. A new key gets a
//! constant here and in [`ALL`], is read with `Checker::real` or
//! `Checker::integer` (`diagnostics.rs`), and has its range written next to
//! it in `config/trackfuse.toml` and in its docs table (tests check both).
//!
//! Also what a range is ([`Bounds`], [`KeyRange`]) and the conversions the
//! ranges keep exact: times to nanoseconds, rates to periods.

use std::fmt;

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

/// A numeric config key and its range. Every key is one constant of this
/// module, listed in [`ALL`]; validation takes its range from there, and tests check `config/trackfuse.toml` and the docs against it.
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
pub const SIMULATOR_SEED: KeyRange = key("simulator.seed", "an integer", Bounds::at_least(0.0, ""));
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
pub const MQTT_RATE_HZ: KeyRange = key("mqtt.rate_hz", "a rate", Bounds::closed(0.1, 100.0, "Hz"));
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
