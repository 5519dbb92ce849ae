//! The serde mirror of the file: what the user wrote, with its spans.
//! Every table is `deny_unknown_fields`, and every value is wrapped in
//! [`Spanned`] so that a check can name the line and column of the value.

use serde::Deserialize;
use toml::Spanned;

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
