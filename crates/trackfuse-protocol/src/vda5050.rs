//! VDA 5050 messages for the fleet manager (`docs/mqtt.md`,
//! `docs/mqtt.md`): `visualization` and `connection`, as JSON, from the
//! fused estimate. Pure: no I/O, no clocks (the caller passes the times).
//!
//! Frames. The estimate is the reflector in the tracker frame n. The map
//! frame of VDA 5050 is right-handed with z up; a fixed 2D transform
//! ([`MapTransform`]: where n's origin and x axis lie in the map) takes n's
//! x-y plane into it, identity by default. `theta` is the heading of the
//! vehicle's forward axis (b's y axis, projected on the horizontal plane),
//! counter-clockwise from the map's x axis, in (-pi, pi]: the convention of
//! the SICK output (`crate::sick`), turned by the transform's angle.
//! `velocity` is in the vehicle frame of VDA 5050 (x forward, y left), from
//! the fused velocity in n; `omega` is the heading's rate between two
//! published messages ([`Visualizer`]).
//!
//! Quality. `localizationScore` is 1 in tracker mode; while dead
//! reckoning it falls with the filter's horizontal sigma as
//! `1 / (1 + sigma / SCORE_HALF_SIGMA_M)` (0.5 at 10 mm); 0 when invalid.
//! `deviationRange` is a radius that holds the position with at least 95 %
//! probability: `DEVIATION_K * max(sigma_x, sigma_y)` (2.45 sigma is the
//! 95 % radius of a circular 2D normal; the larger axis bounds an
//! elliptical one). When the mode is invalid `positionInitialized` (3.0:
//! `localized`) is false, x, y and theta are 0, and neither
//! `deviationRange` nor `velocity` is sent.

use std::fmt;
use std::str::FromStr;
use std::time::{Duration, UNIX_EPOCH};

use nalgebra::Vector3;
use serde::Serialize;
use serde::ser::{SerializeStruct, Serializer};

use trackfuse_core::fused::{FusedState, Mode};
use trackfuse_core::time::Timestamp;

/// Dead-reckoning sigma (horizontal, m) at which `localizationScore` is 0.5.
pub const SCORE_HALF_SIGMA_M: f64 = 0.01;

/// `deviationRange` per unit of the larger horizontal sigma: the 95 %
/// radius of a circular 2D normal, sqrt(-2 ln 0.05).
pub const DEVIATION_K: f64 = 2.447_746_830_680_816;

/// The longest gap between two published messages over which `omega` is
/// still computed (a longer one says nothing about the present turn rate).
pub const OMEGA_MAX_GAP_S: f64 = 1.0;

/// The VDA 5050 version spoken: the field names and the topic's major
/// version.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Version {
    /// 2.1.0: `agvPosition`, `positionInitialized`; topic `v2`.
    #[default]
    V2_1,
    /// 3.0.0: `mobileRobotPosition`, `localized`; topic `v3`.
    V3_0,
}

impl Version {
    /// The header's `version` field.
    pub fn as_str(self) -> &'static str {
        match self {
            Version::V2_1 => "2.1.0",
            Version::V3_0 => "3.0.0",
        }
    }

    /// The topic level, `v` and the major version.
    pub fn major(self) -> &'static str {
        match self {
            Version::V2_1 => "v2",
            Version::V3_0 => "v3",
        }
    }

    fn position_key(self) -> &'static str {
        match self {
            Version::V2_1 => "agvPosition",
            Version::V3_0 => "mobileRobotPosition",
        }
    }

    fn initialized_key(self) -> &'static str {
        match self {
            Version::V2_1 => "positionInitialized",
            Version::V3_0 => "localized",
        }
    }
}

impl FromStr for Version {
    type Err = String;

    /// "2.1" or "2.1.0", "3.0" or "3.0.0".
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "2.1" | "2.1.0" => Ok(Version::V2_1),
            "3.0" | "3.0.0" => Ok(Version::V3_0),
            other => Err(format!(
                "{other:?} is not a supported VDA 5050 version; expected \"2.1\" (or \"2.1.0\") or \"3.0\" (or \"3.0.0\")"
            )),
        }
    }
}

impl fmt::Display for Version {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Where the tracker frame n lies in the VDA 5050 map frame: n's origin at
/// (`x_m`, `y_m`) and n's x axis turned `theta_rad` counter-clockwise from
/// the map's x axis (about the common z axis).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MapTransform {
    pub x_m: f64,
    pub y_m: f64,
    pub theta_rad: f64,
}

impl MapTransform {
    /// A point of n's x-y plane in the map frame.
    pub fn point(&self, x_n: f64, y_n: f64) -> (f64, f64) {
        let (s, c) = self.theta_rad.sin_cos();
        (self.x_m + c * x_n - s * y_n, self.y_m + s * x_n + c * y_n)
    }

    /// A heading in n (counter-clockwise from n's x) as one in the map.
    pub fn heading(&self, theta_n: f64) -> f64 {
        wrap_pi(theta_n + self.theta_rad)
    }
}

/// An angle in (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let tau = std::f64::consts::TAU;
    let w = a - tau * (a / tau).round();
    if w <= -std::f64::consts::PI {
        w + tau
    } else if w > std::f64::consts::PI {
        w - tau
    } else {
        w
    }
}

/// Who publishes: the header fields and the topic levels.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Identity {
    pub interface_name: String,
    pub manufacturer: String,
    pub serial_number: String,
    pub version: Version,
}

impl Identity {
    /// `{interfaceName}/{majorVersion}/{manufacturer}/{serialNumber}/{topic}`.
    pub fn topic(&self, topic: &str) -> String {
        format!(
            "{}/{}/{}/{}/{topic}",
            self.interface_name,
            self.version.major(),
            self.manufacturer,
            self.serial_number
        )
    }
}

/// `connectionState`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ConnectionState {
    Online,
    Offline,
    ConnectionBroken,
}

impl ConnectionState {
    pub fn as_str(self) -> &'static str {
        match self {
            ConnectionState::Online => "ONLINE",
            ConnectionState::Offline => "OFFLINE",
            ConnectionState::ConnectionBroken => "CONNECTIONBROKEN",
        }
    }
}

/// ISO 8601 UTC with milliseconds, `2024-01-15T09:30:12.123Z`; times
/// before 1970 (never produced by the daemon's clock) as the epoch.
pub fn iso8601_millis(t: Timestamp) -> String {
    let ns = u64::try_from(t.0).unwrap_or(0);
    humantime::format_rfc3339_millis(UNIX_EPOCH + Duration::from_nanos(ns)).to_string()
}

/// The position object (`agvPosition` / `mobileRobotPosition`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Position {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
    pub initialized: bool,
    pub localization_score: f64,
    pub deviation_range: Option<f64>,
}

/// The `velocity` object, vehicle frame (x forward, y left, z up).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Velocity {
    pub vx: f64,
    pub vy: f64,
    pub omega: Option<f64>,
}

/// The forward axis of b (its y axis) projected on n's horizontal plane,
/// as a unit vector (x, y); `None` when b's y axis is vertical.
fn forward_n(state: &FusedState) -> Option<(f64, f64)> {
    let f: Vector3<f64> = state.c_b_n.column(1).into_owned();
    let h = f.x.hypot(f.y);
    (h.is_finite() && h > 1e-9).then(|| (f.x / h, f.y / h))
}

/// The heading of the vehicle in n, counter-clockwise from n's x axis, in
/// (-pi, pi]; 0 when b's y axis is vertical.
pub fn heading_n(state: &FusedState) -> f64 {
    forward_n(state).map_or(0.0, |(x, y)| wrap_pi(y.atan2(x)))
}

/// `localizationScore` for a mode and horizontal sigma (m).
pub fn localization_score(mode: Mode, sigma_h: f64) -> f64 {
    match mode {
        Mode::Tracker => 1.0,
        Mode::DeadReckoning if sigma_h.is_finite() && sigma_h >= 0.0 => {
            1.0 / (1.0 + sigma_h / SCORE_HALF_SIGMA_M)
        }
        _ => 0.0,
    }
}

/// The position object of an estimate in the map frame.
pub fn position(state: &FusedState, map: &MapTransform) -> Position {
    if state.mode == Mode::Invalid {
        return Position {
            x: 0.0,
            y: 0.0,
            theta: 0.0,
            initialized: false,
            localization_score: 0.0,
            deviation_range: None,
        };
    }
    let (x, y) = map.point(state.position.x, state.position.y);
    let sigma_max = state.sigma.x.max(state.sigma.y);
    Position {
        x,
        y,
        theta: map.heading(heading_n(state)),
        initialized: true,
        localization_score: localization_score(state.mode, state.sigma_horizontal()),
        deviation_range: sigma_max.is_finite().then_some(DEVIATION_K * sigma_max),
    }
}

/// The velocity object of an estimate (`None` when invalid); `omega` is
/// passed in (see [`Visualizer`]).
pub fn velocity(state: &FusedState, omega: Option<f64>) -> Option<Velocity> {
    if state.mode == Mode::Invalid {
        return None;
    }
    let (fx, fy) = forward_n(state).unwrap_or((0.0, 1.0));
    let v = state.velocity;
    // Left is forward turned +90 degrees about z.
    Some(Velocity {
        vx: v.x * fx + v.y * fy,
        vy: -v.x * fy + v.y * fx,
        omega,
    })
}

struct Header<'a> {
    header_id: u64,
    timestamp: &'a str,
    identity: &'a Identity,
}

impl Header<'_> {
    fn write<S: SerializeStruct>(&self, s: &mut S) -> Result<(), S::Error> {
        s.serialize_field("headerId", &self.header_id)?;
        s.serialize_field("timestamp", self.timestamp)?;
        s.serialize_field("version", self.identity.version.as_str())?;
        s.serialize_field("manufacturer", &self.identity.manufacturer)?;
        s.serialize_field("serialNumber", &self.identity.serial_number)
    }
}

struct PositionJson<'a> {
    p: &'a Position,
    map_id: &'a str,
    version: Version,
}

impl Serialize for PositionJson<'_> {
    fn serialize<S: Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        let p = self.p;
        let mut s = ser.serialize_struct("position", 7)?;
        s.serialize_field("x", &p.x)?;
        s.serialize_field("y", &p.y)?;
        s.serialize_field("theta", &p.theta)?;
        s.serialize_field("mapId", self.map_id)?;
        s.serialize_field(self.version.initialized_key(), &p.initialized)?;
        s.serialize_field("localizationScore", &p.localization_score)?;
        if let Some(d) = p.deviation_range {
            s.serialize_field("deviationRange", &d)?;
        }
        s.end()
    }
}

impl Serialize for Velocity {
    fn serialize<S: Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        let mut s = ser.serialize_struct("velocity", 3)?;
        s.serialize_field("vx", &self.vx)?;
        s.serialize_field("vy", &self.vy)?;
        if let Some(w) = self.omega {
            s.serialize_field("omega", &w)?;
        }
        s.end()
    }
}

struct VisualizationJson<'a> {
    header: Header<'a>,
    position: PositionJson<'a>,
    velocity: Option<Velocity>,
}

impl Serialize for VisualizationJson<'_> {
    fn serialize<S: Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        let mut s = ser.serialize_struct("visualization", 7)?;
        self.header.write(&mut s)?;
        s.serialize_field(self.position.version.position_key(), &self.position)?;
        if let Some(v) = &self.velocity {
            s.serialize_field("velocity", v)?;
        }
        s.end()
    }
}

struct ConnectionJson<'a> {
    header: Header<'a>,
    state: ConnectionState,
}

impl Serialize for ConnectionJson<'_> {
    fn serialize<S: Serializer>(&self, ser: S) -> Result<S::Ok, S::Error> {
        let mut s = ser.serialize_struct("connection", 6)?;
        self.header.write(&mut s)?;
        s.serialize_field("connectionState", self.state.as_str())?;
        s.end()
    }
}

fn to_json<T: Serialize>(value: &T) -> Vec<u8> {
    // Serialising plain numbers, strings and booleans into a Vec cannot
    // fail; non-finite numbers become `null` (and never occur here: the
    // invalid mode's infinite sigma is not sent).
    serde_json::to_vec(value).unwrap_or_default()
}

/// Makes the messages of one vehicle: keeps the per-topic `headerId`
/// counters (+1 per message made, from 0) and the previous heading for
/// `omega`.
#[derive(Debug, Clone)]
pub struct Visualizer {
    identity: Identity,
    map_id: String,
    map: MapTransform,
    next_visualization_id: u64,
    next_connection_id: u64,
    /// Time and heading in n of the previous valid visualization.
    previous: Option<(Timestamp, f64)>,
}

impl Visualizer {
    pub fn new(identity: Identity, map_id: String, map: MapTransform) -> Self {
        Self {
            identity,
            map_id,
            map,
            next_visualization_id: 0,
            next_connection_id: 0,
            previous: None,
        }
    }

    pub fn identity(&self) -> &Identity {
        &self.identity
    }

    /// The `visualization` message for `state`, stamped with the estimate's
    /// time.
    pub fn visualization(&mut self, state: &FusedState) -> Vec<u8> {
        let position = position(state, &self.map);
        let omega = if position.initialized {
            let heading = heading_n(state);
            let omega = self.previous.and_then(|(t, h)| {
                let dt = state.t.secs_since(t);
                (dt > 0.0 && dt <= OMEGA_MAX_GAP_S).then(|| wrap_pi(heading - h) / dt)
            });
            self.previous = Some((state.t, heading));
            omega
        } else {
            self.previous = None;
            None
        };
        let timestamp = iso8601_millis(state.t);
        let message = VisualizationJson {
            header: Header {
                header_id: self.next_visualization_id,
                timestamp: &timestamp,
                identity: &self.identity,
            },
            position: PositionJson {
                p: &position,
                map_id: &self.map_id,
                version: self.identity.version,
            },
            velocity: velocity(state, omega),
        };
        self.next_visualization_id += 1;
        to_json(&message)
    }

    /// A `connection` message stamped `now`.
    pub fn connection(&mut self, state: ConnectionState, now: Timestamp) -> Vec<u8> {
        let timestamp = iso8601_millis(now);
        let message = ConnectionJson {
            header: Header {
                header_id: self.next_connection_id,
                timestamp: &timestamp,
                identity: &self.identity,
            },
            state,
        };
        self.next_connection_id += 1;
        to_json(&message)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Rotation3};
    use serde_json::Value;
    use std::f64::consts::{FRAC_PI_2, PI};

    fn identity(version: Version) -> Identity {
        Identity {
            interface_name: "uagv".into(),
            manufacturer: "acme".into(),
            serial_number: "agv-0001".into(),
            version,
        }
    }

    /// A state with the vehicle's forward axis at `heading` (ccw from n's
    /// x): b's y axis starts along n's y (90 degrees), so b is turned by
    /// heading - 90 degrees about z.
    fn state(mode: Mode, heading: f64) -> FusedState {
        let c_b_n = *Rotation3::from_axis_angle(&Vector3::z_axis(), heading - FRAC_PI_2).matrix();
        FusedState {
            t: Timestamp(1_700_000_000_123_456_789),
            mode,
            position: Vector3::new(12.5, -3.25, 0.1),
            velocity: Vector3::new(1.0, 0.0, 0.0),
            sigma: Vector3::new(0.003, 0.004, 0.002),
            c_b_n,
            since_fix_ns: Some(0),
            reacquired_jump_m: None,
        }
    }

    fn schema(name: &str) -> jsonschema::Validator {
        // The schemas are the repository's (tests/data/vda5050), shared
        // with the daemon's MQTT test.
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../tests/data/vda5050")
            .join(name);
        let text = std::fs::read_to_string(&path).unwrap();
        let schema: Value = serde_json::from_str(&text).unwrap();
        jsonschema::options()
            .should_validate_formats(true)
            .build(&schema)
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
    }

    fn assert_valid(v: &jsonschema::Validator, json: &[u8]) -> Value {
        let value: Value = serde_json::from_slice(json).unwrap();
        let errors: Vec<String> = v.iter_errors(&value).map(|e| e.to_string()).collect();
        assert!(errors.is_empty(), "{value}: {errors:?}");
        value
    }

    #[test]
    fn visualization_validates_against_the_2_1_schema_in_every_mode() {
        let v = schema("visualization.schema");
        let mut viz = Visualizer::new(
            identity(Version::V2_1),
            "hall-a".into(),
            MapTransform::default(),
        );
        for mode in [Mode::Tracker, Mode::DeadReckoning, Mode::Invalid] {
            let mut s = state(mode, 0.3);
            if mode == Mode::Invalid {
                s.sigma = Vector3::repeat(f64::INFINITY);
            }
            let value = assert_valid(&v, &viz.visualization(&s));
            let p = &value["agvPosition"];
            assert_eq!(p["positionInitialized"], mode != Mode::Invalid, "{value}");
            assert_eq!(p["mapId"], "hall-a");
            assert_eq!(value.get("velocity").is_some(), mode != Mode::Invalid);
        }
    }

    #[test]
    fn a_message_missing_a_required_field_is_refused_by_the_schema() {
        // The validation above means something only if the schema can
        // fail: drop a required field and it must.
        let v = schema("visualization.schema");
        let mut viz = Visualizer::new(identity(Version::V2_1), "m".into(), MapTransform::default());
        let mut value: Value =
            serde_json::from_slice(&viz.visualization(&state(Mode::Tracker, 0.0))).unwrap();
        value["agvPosition"]
            .as_object_mut()
            .unwrap()
            .remove("theta");
        assert!(!v.is_valid(&value));
        value["agvPosition"]["theta"] = Value::from(0.0);
        value["timestamp"] = Value::from("yesterday");
        assert!(!v.is_valid(&value), "date-time format is checked");
    }

    #[test]
    fn connection_messages_validate_and_count_their_own_header_ids() {
        let v = schema("connection.schema");
        let mut viz = Visualizer::new(identity(Version::V2_1), "m".into(), MapTransform::default());
        let _ = viz.visualization(&state(Mode::Tracker, 0.0));
        let t = Timestamp(1_700_000_000_000_000_000);
        for (i, c) in [
            ConnectionState::ConnectionBroken,
            ConnectionState::Online,
            ConnectionState::Offline,
        ]
        .into_iter()
        .enumerate()
        {
            let value = assert_valid(&v, &viz.connection(c, t));
            assert_eq!(value["connectionState"], c.as_str());
            assert_eq!(value["headerId"], i as u64, "per topic, from 0");
            assert_eq!(value["version"], "2.1.0");
            assert_eq!(value["manufacturer"], "acme");
            assert_eq!(value["serialNumber"], "agv-0001");
            assert_eq!(value["timestamp"], "2023-11-14T22:13:20.000Z");
        }
    }

    #[test]
    fn header_ids_increase_and_the_timestamp_is_the_estimates_in_ms() {
        let mut viz = Visualizer::new(identity(Version::V2_1), "m".into(), MapTransform::default());
        for i in 0..3u64 {
            let value: Value =
                serde_json::from_slice(&viz.visualization(&state(Mode::Tracker, 0.0))).unwrap();
            assert_eq!(value["headerId"], i);
            // 1_700_000_000.123456789 s: milliseconds truncated, UTC.
            assert_eq!(value["timestamp"], "2023-11-14T22:13:20.123Z");
        }
    }

    #[test]
    fn identity_transform_keeps_n_and_theta_is_the_forward_axis_ccw_from_x() {
        let map = MapTransform::default();
        for deg in [-179.0, -90.0, 0.0, 30.0, 90.0, 180.0] {
            let p = position(&state(Mode::Tracker, f64::to_radians(deg)), &map);
            assert_eq!((p.x, p.y), (12.5, -3.25));
            let want = wrap_pi(f64::to_radians(deg));
            assert!((p.theta - want).abs() < 1e-12, "{deg}: {}", p.theta);
            assert!(p.theta > -PI && p.theta <= PI);
        }
    }

    #[test]
    fn map_transform_moves_and_turns_n_into_the_map() {
        // n's origin at (10, 20) in the map, n's x along the map's y.
        let map = MapTransform {
            x_m: 10.0,
            y_m: 20.0,
            theta_rad: FRAC_PI_2,
        };
        let p = position(&state(Mode::Tracker, 0.0), &map);
        // (12.5, -3.25) in n turned +90 degrees: (3.25, 12.5).
        assert!(
            (p.x - 13.25).abs() < 1e-12 && (p.y - 32.5).abs() < 1e-12,
            "{p:?}"
        );
        assert!((p.theta - FRAC_PI_2).abs() < 1e-12);
        // Heading near the seam wraps into (-pi, pi].
        let p = position(&state(Mode::Tracker, 3.0), &map);
        assert!((p.theta - wrap_pi(3.0 + FRAC_PI_2)).abs() < 1e-12);
        assert!(p.theta < 0.0);
    }

    #[test]
    fn wrap_pi_is_half_open_at_minus_pi() {
        assert_eq!(wrap_pi(PI), PI);
        assert_eq!(wrap_pi(-PI), PI);
        assert!((wrap_pi(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_pi(-0.5 - 4.0 * PI) + 0.5).abs() < 1e-12);
    }

    #[test]
    fn velocity_is_in_the_vehicle_frame() {
        // Moving along n's +x while facing +x: all forward.
        let v = velocity(&state(Mode::Tracker, 0.0), None).unwrap();
        assert!((v.vx - 1.0).abs() < 1e-12 && v.vy.abs() < 1e-12, "{v:?}");
        // Facing +y (90 degrees) while moving +x: the motion is to the right,
        // negative y of the vehicle (y points left).
        let v = velocity(&state(Mode::Tracker, FRAC_PI_2), None).unwrap();
        assert!(v.vx.abs() < 1e-12 && (v.vy + 1.0).abs() < 1e-12, "{v:?}");
        assert_eq!(velocity(&state(Mode::Invalid, 0.0), None), None);
    }

    #[test]
    fn omega_is_the_heading_rate_between_messages() {
        let mut viz = Visualizer::new(identity(Version::V2_1), "m".into(), MapTransform::default());
        let mut s = state(Mode::Tracker, 3.1);
        let first: Value = serde_json::from_slice(&viz.visualization(&s)).unwrap();
        assert!(
            first["velocity"].get("omega").is_none(),
            "no previous heading"
        );
        // 0.1 s later, turned by +0.1 rad across the +-pi seam.
        s.t = Timestamp(s.t.0 + 100_000_000);
        s.c_b_n = *Rotation3::from_axis_angle(&Vector3::z_axis(), 3.2 - FRAC_PI_2).matrix();
        let second: Value = serde_json::from_slice(&viz.visualization(&s)).unwrap();
        let omega = second["velocity"]["omega"].as_f64().unwrap();
        assert!((omega - 1.0).abs() < 1e-9, "{omega}");
        // After an invalid estimate the turn rate starts afresh.
        let _ = viz.visualization(&state(Mode::Invalid, 0.0));
        let third: Value = serde_json::from_slice(&viz.visualization(&s)).unwrap();
        assert!(third["velocity"].get("omega").is_none());
    }

    #[test]
    fn score_and_deviation_follow_the_sigma() {
        let map = MapTransform::default();
        let mut s = state(Mode::DeadReckoning, 0.0);
        s.sigma = Vector3::new(0.006, 0.008, 0.001);
        let p = position(&s, &map);
        // sigma_h = 10 mm: score 0.5; deviation from the larger axis.
        assert!((p.localization_score - 0.5).abs() < 1e-12, "{p:?}");
        assert!((p.deviation_range.unwrap() - DEVIATION_K * 0.008).abs() < 1e-15);
        s.sigma = Vector3::new(0.1, 0.1, 0.1);
        let worse = position(&s, &map).localization_score;
        assert!(worse < 0.1 && worse > 0.0, "{worse}");
        assert_eq!(
            position(&state(Mode::Tracker, 0.0), &map).localization_score,
            1.0
        );
        let invalid = position(&state(Mode::Invalid, 0.0), &map);
        assert_eq!(
            (
                invalid.initialized,
                invalid.localization_score,
                invalid.deviation_range
            ),
            (false, 0.0, None)
        );
    }

    #[test]
    fn version_3_uses_its_field_names_and_topic() {
        let mut viz = Visualizer::new(identity(Version::V3_0), "m".into(), MapTransform::default());
        let value: Value =
            serde_json::from_slice(&viz.visualization(&state(Mode::Tracker, 0.0))).unwrap();
        assert!(value.get("agvPosition").is_none());
        assert_eq!(value["mobileRobotPosition"]["localized"], true);
        assert!(
            value["mobileRobotPosition"]
                .get("positionInitialized")
                .is_none()
        );
        assert_eq!(value["version"], "3.0.0");
        assert_eq!(
            viz.identity().topic("connection"),
            "uagv/v3/acme/agv-0001/connection"
        );
        assert_eq!(
            identity(Version::V2_1).topic("visualization"),
            "uagv/v2/acme/agv-0001/visualization"
        );
    }

    #[test]
    fn versions_parse_short_and_long() {
        assert_eq!("2.1".parse::<Version>(), Ok(Version::V2_1));
        assert_eq!("2.1.0".parse::<Version>(), Ok(Version::V2_1));
        assert_eq!("3.0.0".parse::<Version>(), Ok(Version::V3_0));
        assert!("2.0".parse::<Version>().unwrap_err().contains("\"2.1\""));
    }

    #[test]
    fn a_vertical_forward_axis_gives_heading_zero() {
        let mut s = state(Mode::Tracker, 0.0);
        // b's y axis along n's z.
        s.c_b_n = Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0);
        assert_eq!(heading_n(&s), 0.0);
    }
}
