//! A calibration session simulator with known truth (issue 3, item 6): the
//! paper's setup, for tests and for users who want to rehearse a
//! calibration before booking the tracker.
//!
//! - A levelled indexing turntable (a few arcsec of residual tilt) ~4 m from
//!   the tracker turns the assembly in `stops` stops of `step_deg`, once per
//!   placement with z_b, x_b and y_b vertical (up or down), in either
//!   turning sense. Each placement is only roughly levelled: the b axis is
//!   off the vertical by up to `placement_tilt_deg`, in a random direction.
//! - `poses` poses of the assembly at any heading and moderate tilts,
//!   measured from a second tracker station.
//! - Tracker noise `tracker_noise_um + tracker_noise_um_per_m * range`
//!   (1 sigma per coordinate, isotropic); AHRS noise as a small rotation in
//!   g: `ahrs_tilt_noise_deg` about east and about north, and
//!   `ahrs_heading_noise_deg` about up, independent per row.
//! - Any `C_t^b` (uniformly random by default) and station orientations.
//!
//! Pure: the session and its truth are produced in memory; the CLI writes
//! the files.

use nalgebra::{Matrix3, Quaternion, UnitQuaternion, Vector3};
use serde::Serialize;
use std::fmt::Write as _;
use trackfuse_core::calibration::{Observation, Phase, Session, TargetGeometry, so3};
use trackfuse_core::conventions::{Euler, Table2Angles, heading_deg_0_360, r_x, r_z};
use trackfuse_core::rng::Rng;

/// The turning sense of the turntable, seen from above.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Turning {
    /// Positive about up.
    Counterclockwise,
    Clockwise,
    /// Drawn per placement.
    Random,
}

/// A deliberate gross error in one row, to exercise outlier handling.
#[derive(Debug, Clone, PartialEq)]
pub enum Fault {
    /// The AHRS reading of a row is off by a rotation of `angle_deg` about a
    /// random axis: the target was bumped between the AHRS reading and the
    /// tracker measurement.
    BumpedTarget {
        station: usize,
        phase: Phase,
        step: i64,
        angle_deg: f64,
    },
    /// One point (0 = o, 1 = x_t, 2 = y_t) of a row is displaced by
    /// `offset_mm`, given in the target frame t (so an offset in the
    /// board's plane changes the point distances and one along z_t tilts
    /// the measured frame instead).
    MisMeasuredPoint {
        station: usize,
        phase: Phase,
        step: i64,
        point: usize,
        offset_mm: [f64; 3],
    },
}

/// Everything that defines a simulated session.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionSimSpec {
    pub seed: u64,
    /// Truth `C_t^b`; `None`: uniformly random from the seed.
    pub c_t_b: Option<Matrix3<f64>>,
    pub target: TargetGeometry,
    pub turntable_station: String,
    /// The station the poses are measured from (may equal the turntable's).
    pub pose_station: String,
    /// Truth `C_g^n` per station; `None`: random from the seed.
    pub c_g_n_turntable: Option<Matrix3<f64>>,
    pub c_g_n_poses: Option<Matrix3<f64>>,
    pub stops: usize,
    pub step_deg: f64,
    pub turning: Turning,
    /// Residual tilt of the turntable axis from the vertical.
    pub turntable_tilt_arcsec: f64,
    /// Largest angle between a placement's b axis and the vertical.
    pub placement_tilt_deg: f64,
    pub poses: usize,
    /// Pose pitch and roll are uniform in +-this.
    pub pose_tilt_deg: f64,
    pub tracker_noise_um: f64,
    pub tracker_noise_um_per_m: f64,
    pub ahrs_tilt_noise_deg: f64,
    pub ahrs_heading_noise_deg: f64,
    pub faults: Vec<Fault>,
}

impl SessionSimSpec {
    /// The setup: 40 stops of 9 deg per placement, 3 arcsec table
    /// tilt, placements levelled to within 1 deg, 12 poses from a second
    /// station, tracker 15 um + 5 um/m, AHRS 0.05 deg tilt and 0.1 deg
    /// heading.
    pub fn paper(seed: u64) -> Self {
        Self {
            seed,
            c_t_b: None,
            target: TargetGeometry::paper(),
            turntable_station: "turntable".into(),
            pose_station: "poses".into(),
            c_g_n_turntable: None,
            c_g_n_poses: None,
            stops: 40,
            step_deg: 9.0,
            turning: Turning::Random,
            turntable_tilt_arcsec: 3.0,
            placement_tilt_deg: 1.0,
            poses: 12,
            pose_tilt_deg: 30.0,
            tracker_noise_um: 15.0,
            tracker_noise_um_per_m: 5.0,
            ahrs_tilt_noise_deg: 0.05,
            ahrs_heading_noise_deg: 0.1,
            faults: Vec::new(),
        }
    }

    /// The same session without measurement noise (tilts kept).
    pub fn noiseless(mut self) -> Self {
        self.tracker_noise_um = 0.0;
        self.tracker_noise_um_per_m = 0.0;
        self.ahrs_tilt_noise_deg = 0.0;
        self.ahrs_heading_noise_deg = 0.0;
        self
    }

    /// No noise, a perfectly level table and perfectly levelled
    /// placements: the paper method's assumptions hold exactly.
    pub fn perfect(mut self) -> Self {
        self = self.noiseless();
        self.turntable_tilt_arcsec = 0.0;
        self.placement_tilt_deg = 0.0;
        self
    }
}

/// One row as written to SESSION.csv (values already rounded to the
/// digits the file carries, so the file and [`SimulatedSession::to_session`]
/// agree exactly).
#[derive(Debug, Clone, PartialEq)]
pub struct SimRow {
    pub station: String,
    pub phase: Phase,
    pub step: i64,
    /// heading (in [0, 360)), pitch, roll: the eq. 7 angles, degrees.
    pub euler_deg: [f64; 3],
    /// o, x_t, y_t in n, millimetres.
    pub points_mm: [[f64; 3]; 3],
}

/// How one turntable placement really was.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlacementTruth {
    pub phase: Phase,
    /// Whether the b axis pointed up (else down).
    pub axis_up: bool,
    /// +1 counterclockwise seen from above, -1 clockwise.
    pub turning: i8,
    /// Angle between the b axis and the turntable axis, rad.
    pub misalignment: f64,
}

#[derive(Debug, Clone, PartialEq)]
pub struct SessionTruth {
    pub c_t_b: Matrix3<f64>,
    /// Station names and their `C_g^n`, in the order of the session.
    pub stations: Vec<(String, Matrix3<f64>)>,
    pub placements: Vec<PlacementTruth>,
    /// Tilt of the turntable axis from the vertical, rad.
    pub turntable_tilt: f64,
}

impl SessionTruth {
    /// `C_g^n` of a station by name.
    pub fn c_g_n(&self, name: &str) -> Option<Matrix3<f64>> {
        self.stations
            .iter()
            .find(|(n, _)| n == name)
            .map(|(_, m)| *m)
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct SimulatedSession {
    pub seed: u64,
    pub target: TargetGeometry,
    pub rows: Vec<SimRow>,
    pub truth: SessionTruth,
}

/// The SESSION.csv header (`docs/calibration.md`).
pub const SESSION_HEADER: &str =
    "station,phase,step,heading_deg,pitch_deg,roll_deg,o_x,o_y,o_z,x_x,x_y,x_z,y_x,y_y,y_z";

/// Decimals written for angles (deg) and for coordinates (mm).
const ANGLE_DECIMALS: usize = 12;
const MM_DECIMALS: usize = 9;

fn rounded(x: f64, decimals: usize) -> f64 {
    let r: f64 = format!("{x:.decimals$}")
        .parse()
        .expect("a formatted f64 parses");
    if r == 0.0 { 0.0 } else { r }
}

/// The eq. 7 angles of `C_b^g`, robust near pitch +-90 deg (where a b axis
/// y_b is vertical, as in the turntable-y placement): pitch by atan2, then
/// roll solved for the heading actually used, so the angles reproduce the
/// matrix to rounding even where heading and roll are nearly inseparable.
pub fn euler_of(c_b_g: &Matrix3<f64>) -> Euler {
    let first = Euler::from_c_b_g(c_b_g);
    let g = c_b_g.transpose();
    let pitch = g[(1, 2)].atan2(g[(1, 0)].hypot(g[(1, 1)]));
    let heading = first.heading;
    // C_g^b = R_y(roll) R_x(pitch) R_z(heading), so this is R_y(roll).
    let m = g * (r_x(pitch) * r_z(heading)).transpose();
    let roll = (-m[(0, 2)]).atan2(m[(0, 0)]);
    Euler::new(heading, pitch, roll)
}

fn random_rotation(rng: &mut Rng) -> Matrix3<f64> {
    let q = Quaternion::new(rng.normal(), rng.normal(), rng.normal(), rng.normal());
    UnitQuaternion::from_quaternion(q)
        .to_rotation_matrix()
        .into_inner()
}

/// A unit vector perpendicular to `u`, at a random angle about it.
fn random_perpendicular(rng: &mut Rng, u: &Vector3<f64>) -> Vector3<f64> {
    let helper = if u.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = u.cross(&helper).normalize();
    let e2 = u.cross(&e1);
    let a = rng.range(0.0, std::f64::consts::TAU);
    e1 * a.cos() + e2 * a.sin()
}

/// The smallest rotation taking unit vector `a` to unit vector `b`.
fn align(a: &Vector3<f64>, b: &Vector3<f64>) -> Matrix3<f64> {
    let axis = a.cross(b);
    let s = axis.norm();
    let c = a.dot(b);
    if s < 1e-15 {
        if c > 0.0 {
            return Matrix3::identity();
        }
        let p = random_free_perpendicular(a);
        return so3::exp(&(p * std::f64::consts::PI));
    }
    so3::exp(&(axis / s * s.atan2(c)))
}

fn random_free_perpendicular(a: &Vector3<f64>) -> Vector3<f64> {
    let helper = if a.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    a.cross(&helper).normalize()
}

/// One noiseless row before measurement: attitude and points in g
/// (relative to the station's tracker).
struct TrueRow {
    station: usize,
    phase: Phase,
    step: i64,
    c_b_g: Matrix3<f64>,
    points_g: [Vector3<f64>; 3],
}

/// The random streams the measurement of the rows draws from, one per
/// kind of error, so that each is independent of how many of the others
/// a spec turns on.
struct MeasurementRngs {
    tracker: Rng,
    ahrs: Rng,
    fault: Rng,
}

/// Simulates a session.
pub fn simulate_session(spec: &SessionSimSpec) -> SimulatedSession {
    let mut geo = Rng::stream(spec.seed, 0x5E55_0001);
    let mut rngs = MeasurementRngs {
        tracker: Rng::stream(spec.seed, 0x5E55_0002),
        ahrs: Rng::stream(spec.seed, 0x5E55_0003),
        fault: Rng::stream(spec.seed, 0x5E55_0004),
    };

    // The geometry draws from `geo` in this order (the body, the stations,
    // the turntable, its placements, the poses): a seed's session stays
    // what it was.
    let c_t_b = spec.c_t_b.unwrap_or_else(|| random_rotation(&mut geo));
    let (stations, pose_station) = session_stations(spec, &mut geo);

    // Target points in b: the board sits at a lever arm from the body origin.
    let lever_b = Vector3::new(0.06, -0.04, 0.09);
    let target_b = spec.target.points.map(|p| lever_b + c_t_b * p);

    let turntable = turntable_rows(spec, &mut geo, &target_b);
    let mut rows = turntable.rows;
    rows.extend(pose_rows(spec, &mut geo, &target_b, pose_station));

    let out: Vec<SimRow> = rows
        .iter()
        .map(|row| measure_row(spec, row, &stations, &c_t_b, &mut rngs))
        .collect();
    SimulatedSession {
        seed: spec.seed,
        target: spec.target,
        rows: out,
        truth: SessionTruth {
            c_t_b,
            stations,
            placements: turntable.placements,
            turntable_tilt: turntable.tilt,
        },
    }
}

/// The stations (name and truth `C_g^n`): the turntable's, and the poses'
/// when it is another one with poses to measure; and the index of the
/// poses' station.
fn session_stations(spec: &SessionSimSpec, geo: &mut Rng) -> (Vec<(String, Matrix3<f64>)>, usize) {
    let c_g_n_tt = spec.c_g_n_turntable.unwrap_or_else(|| random_rotation(geo));
    let c_g_n_poses = spec.c_g_n_poses.unwrap_or_else(|| random_rotation(geo));
    let mut stations = vec![(spec.turntable_station.clone(), c_g_n_tt)];
    if spec.pose_station != spec.turntable_station && spec.poses > 0 {
        stations.push((spec.pose_station.clone(), c_g_n_poses));
    }
    let pose_station = stations
        .iter()
        .position(|(n, _)| *n == spec.pose_station)
        .unwrap_or(0);
    (stations, pose_station)
}

/// The turntable phases' rows and what the placements really were.
struct TurntableRows {
    rows: Vec<TrueRow>,
    placements: Vec<PlacementTruth>,
    /// Tilt of the turntable axis from the vertical, rad.
    tilt: f64,
}

/// The turntable ~4 m from its station's tracker, and on it the assembly
/// in each placement (z_b, x_b, y_b vertical) at each stop.
fn turntable_rows(
    spec: &SessionSimSpec,
    geo: &mut Rng,
    target_b: &[Vector3<f64>; 3],
) -> TurntableRows {
    let up = Vector3::z();
    // The turntable, relative to its station's tracker, in g.
    let azimuth = geo.range(0.0, std::f64::consts::TAU);
    let table_centre = Vector3::new(4.0 * azimuth.sin(), 4.0 * azimuth.cos(), -0.6);
    let tilt = (spec.turntable_tilt_arcsec / 3600.0).to_radians();
    let table_axis = so3::exp(&(random_perpendicular(geo, &up) * tilt)) * up;

    let mut rows: Vec<TrueRow> = Vec::new();
    let mut placements = Vec::new();
    for phase in [Phase::TurntableZ, Phase::TurntableX, Phase::TurntableY] {
        let (c0, placement) = place_on_turntable(spec, geo, phase, &table_axis);
        let turning = placement.turning;
        placements.push(placement);
        // Body origin on the table: 0.2 m off the axis, 0.15 m above it.
        let radial = random_perpendicular(geo, &table_axis);
        let origin0 = table_centre + table_axis * 0.15 + radial * 0.2;
        for k in 0..spec.stops {
            let q = so3::exp(
                &(table_axis * (f64::from(turning) * (spec.step_deg * k as f64).to_radians())),
            );
            let c_b_g = q * c0;
            let origin = table_centre + q * (origin0 - table_centre);
            rows.push(TrueRow {
                station: 0,
                phase,
                step: k as i64 + 1,
                c_b_g,
                points_g: target_b.map(|p| origin + c_b_g * p),
            });
        }
    }
    TurntableRows {
        rows,
        placements,
        tilt,
    }
}

/// One placement of a turntable phase: the body's attitude at the first
/// stop (`C_b^g`) and the placement's truth.
fn place_on_turntable(
    spec: &SessionSimSpec,
    geo: &mut Rng,
    phase: Phase,
    table_axis: &Vector3<f64>,
) -> (Matrix3<f64>, PlacementTruth) {
    let axis = phase.body_axis().expect("turntable phase");
    let mut a_b = Vector3::zeros();
    a_b[axis] = 1.0;
    let axis_up = geo.uniform() < 0.5;
    let vertical = if axis_up { *table_axis } else { -table_axis };
    // Roughly levelled: off the table axis by up to placement_tilt_deg,
    // uniformly over that disc of directions.
    let off = spec.placement_tilt_deg.to_radians() * geo.uniform().sqrt();
    let dir = so3::exp(&(random_perpendicular(geo, &vertical) * off)) * vertical;
    let spin = geo.range(0.0, std::f64::consts::TAU);
    let c0 = so3::exp(&(dir * spin)) * align(&a_b, &dir);
    let turning: i8 = match spec.turning {
        Turning::Counterclockwise => 1,
        Turning::Clockwise => -1,
        Turning::Random => {
            if geo.uniform() < 0.5 {
                1
            } else {
                -1
            }
        }
    };
    let placement = PlacementTruth {
        phase,
        axis_up,
        turning,
        misalignment: (c0 * a_b).dot(table_axis).abs().min(1.0).acos(),
    };
    (c0, placement)
}

/// The free poses, measured from the poses' station.
fn pose_rows(
    spec: &SessionSimSpec,
    geo: &mut Rng,
    target_b: &[Vector3<f64>; 3],
    pose_station: usize,
) -> Vec<TrueRow> {
    let mut rows = Vec::with_capacity(spec.poses);
    for k in 0..spec.poses {
        let heading = geo.range(0.0, 360.0);
        let pitch = geo.range(-spec.pose_tilt_deg, spec.pose_tilt_deg);
        let roll = geo.range(-spec.pose_tilt_deg, spec.pose_tilt_deg);
        let c_b_g = Euler::from_deg(heading, pitch, roll).c_b_g();
        let az = geo.range(-0.5, 0.5);
        let dist = geo.range(3.0, 5.0);
        let origin = Vector3::new(dist * az.sin(), dist * az.cos(), geo.range(-0.8, 0.2));
        rows.push(TrueRow {
            station: pose_station,
            phase: Phase::Pose,
            step: k as i64 + 1,
            c_b_g,
            points_g: target_b.map(|p| origin + c_b_g * p),
        });
    }
    rows
}

/// One row as measured: the points in n with the tracker's noise, the
/// AHRS's attitude with its noise, the spec's faults of that row, rounded
/// to what the CSV carries.
fn measure_row(
    spec: &SessionSimSpec,
    row: &TrueRow,
    stations: &[(String, Matrix3<f64>)],
    c_t_b: &Matrix3<f64>,
    rngs: &mut MeasurementRngs,
) -> SimRow {
    let t_rad = spec.ahrs_tilt_noise_deg.to_radians();
    let h_rad = spec.ahrs_heading_noise_deg.to_radians();
    let c_g_n = stations[row.station].1;
    let mut points_n = row.points_g.map(|p| c_g_n * p);
    for p in &mut points_n {
        let sigma = (spec.tracker_noise_um + spec.tracker_noise_um_per_m * p.norm()) * 1e-6;
        *p += Vector3::new(
            rngs.tracker.normal(),
            rngs.tracker.normal(),
            rngs.tracker.normal(),
        ) * sigma;
    }
    let noise = Vector3::new(
        rngs.ahrs.normal() * t_rad,
        rngs.ahrs.normal() * t_rad,
        rngs.ahrs.normal() * h_rad,
    );
    let mut c_meas = so3::exp(&noise) * row.c_b_g;
    for f in &spec.faults {
        match *f {
            Fault::BumpedTarget {
                station,
                phase,
                step,
                angle_deg,
            } if (station, phase, step) == (row.station, row.phase, row.step) => {
                let axis =
                    random_perpendicular(&mut rngs.fault, &Vector3::new(0.3, 0.5, 0.8).normalize());
                c_meas = so3::exp(&(axis * angle_deg.to_radians())) * c_meas;
            }
            Fault::MisMeasuredPoint {
                station,
                phase,
                step,
                point,
                offset_mm,
            } if (station, phase, step) == (row.station, row.phase, row.step) => {
                points_n[point] += c_g_n * row.c_b_g * c_t_b * Vector3::from(offset_mm) * 1e-3;
            }
            _ => {}
        }
    }
    let e = euler_of(&c_meas);
    SimRow {
        station: stations[row.station].0.clone(),
        phase: row.phase,
        step: row.step,
        euler_deg: [
            // Rounding may carry 359.99... up to 360.
            rounded(heading_deg_0_360(e.heading), ANGLE_DECIMALS) % 360.0,
            rounded(e.pitch.to_degrees(), ANGLE_DECIMALS),
            rounded(e.roll.to_degrees(), ANGLE_DECIMALS),
        ],
        points_mm: points_n.map(|p| [p.x, p.y, p.z].map(|v| rounded(v * 1e3, MM_DECIMALS))),
    }
}

impl SimulatedSession {
    /// The session as the calibration code sees it after reading the CSV.
    pub fn to_session(&self) -> Session {
        let mut stations: Vec<String> = Vec::new();
        let rows = self
            .rows
            .iter()
            .enumerate()
            .map(|(i, r)| {
                let station = match stations.iter().position(|s| *s == r.station) {
                    Some(s) => s,
                    None => {
                        stations.push(r.station.clone());
                        stations.len() - 1
                    }
                };
                let [h, p, g] = r.euler_deg;
                Observation {
                    station,
                    phase: r.phase,
                    step: r.step,
                    c_b_g: Euler::from_deg(h, p, g).c_b_g(),
                    points: r.points_mm.map(|q| Vector3::from(q) * 1e-3),
                    // The CSV has the header on line 2 (after a comment).
                    line: i + 3,
                }
            })
            .collect();
        Session { stations, rows }
    }

    /// SESSION.csv (`docs/calibration.md`): a comment, the header, rows.
    pub fn to_csv(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# simulated calibration session, seed {} (trackfuse session simulator)",
            self.seed
        );
        let _ = writeln!(s, "{SESSION_HEADER}");
        for r in &self.rows {
            let _ = write!(s, "{},{},{}", r.station, r.phase, r.step);
            for a in r.euler_deg {
                let _ = write!(s, ",{a:.ANGLE_DECIMALS$}");
            }
            for p in r.points_mm {
                for v in p {
                    let _ = write!(s, ",{v:.MM_DECIMALS$}");
                }
            }
            s.push('\n');
        }
        s
    }

    /// The truth as TOML: `C_t^b`, each station's `C_g^n` with its Table 2
    /// angles, and each placement's misalignment and turning sense.
    pub fn truth_toml(&self) -> String {
        #[derive(Serialize)]
        struct Angles {
            yaw: f64,
            pitch: f64,
            roll: f64,
        }
        #[derive(Serialize)]
        struct Body {
            c_t_b: [[f64; 3]; 3],
        }
        #[derive(Serialize)]
        struct Station {
            name: String,
            c_g_n: [[f64; 3]; 3],
            euler_deg: Angles,
        }
        #[derive(Serialize)]
        struct Placement {
            phase: &'static str,
            axis: &'static str,
            turning: &'static str,
            misalignment_deg: f64,
        }
        #[derive(Serialize)]
        struct Truth {
            seed: u64,
            turntable_tilt_arcsec: f64,
            body: Body,
            stations: Vec<Station>,
            placements: Vec<Placement>,
        }
        let rows = |m: &Matrix3<f64>| std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]));
        let truth = Truth {
            seed: self.seed,
            turntable_tilt_arcsec: self.truth.turntable_tilt.to_degrees() * 3600.0,
            body: Body {
                c_t_b: rows(&self.truth.c_t_b),
            },
            stations: self
                .truth
                .stations
                .iter()
                .map(|(name, m)| {
                    let a = Table2Angles::from_c_g_n(m).to_deg();
                    Station {
                        name: name.clone(),
                        c_g_n: rows(m),
                        euler_deg: Angles {
                            yaw: a[0],
                            pitch: a[1],
                            roll: a[2],
                        },
                    }
                })
                .collect(),
            placements: self
                .truth
                .placements
                .iter()
                .map(|p| Placement {
                    phase: p.phase.as_str(),
                    axis: if p.axis_up { "up" } else { "down" },
                    turning: if p.turning > 0 {
                        "counterclockwise"
                    } else {
                        "clockwise"
                    },
                    misalignment_deg: p.misalignment.to_degrees(),
                })
                .collect(),
        };
        let body = toml::to_string(&truth).expect("the truth serialises");
        format!("# truth of a simulated calibration session (trackfuse session simulator)\n{body}")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use trackfuse_core::calibration::axis_tilt_from_vertical;
    use trackfuse_core::conventions::rotation_angle_between;

    #[test]
    fn euler_of_round_trips_near_gimbal_lock() {
        for &pitch in &[
            0.0,
            45.0,
            89.0,
            89.999_999,
            89.999_999_999,
            90.0,
            -90.0,
            -89.9999,
        ] {
            let c = Euler::from_deg(123.4, pitch, -33.0).c_b_g();
            let e = euler_of(&c);
            assert!(
                rotation_angle_between(&e.c_b_g(), &c) < 1e-13,
                "pitch {pitch}"
            );
            let c = so3::exp(&Vector3::new(1e-9, -2e-9, 3e-9)) * c;
            let e = euler_of(&c);
            assert!(
                rotation_angle_between(&e.c_b_g(), &c) < 1e-13,
                "pitch {pitch} perturbed"
            );
        }
    }

    #[test]
    fn perfect_session_has_the_b_axes_vertical_and_the_layout_of_the_paper() {
        let sim = simulate_session(&SessionSimSpec::paper(3).perfect());
        assert_eq!(sim.rows.len(), 3 * 40 + 12);
        let session = sim.to_session();
        assert_eq!(
            session.stations,
            vec!["turntable".to_string(), "poses".to_string()]
        );
        for row in &session.rows {
            if let Some(axis) = row.phase.body_axis() {
                assert!(axis_tilt_from_vertical(&row.c_b_g, axis) < 1e-12);
            }
        }
        for p in &sim.truth.placements {
            assert!(p.misalignment < 1e-12);
        }
        // Every row satisfies the chain exactly.
        for row in &session.rows {
            let c_g_n = sim.truth.stations[row.station].1;
            let c_t_n = sim.target.c_t_n_eq8(&row.points).unwrap();
            let lhs = row.c_b_g * sim.truth.c_t_b;
            let rhs = c_g_n.transpose() * c_t_n;
            assert!(rotation_angle_between(&lhs, &rhs) < 1e-9);
        }
    }

    #[test]
    fn csv_and_memory_agree_and_the_simulator_is_deterministic() {
        let a = simulate_session(&SessionSimSpec::paper(11));
        let b = simulate_session(&SessionSimSpec::paper(11));
        assert_eq!(a.to_csv(), b.to_csv());
        let csv = a.to_csv();
        let mut lines = csv.lines().skip(2);
        let first: Vec<f64> = lines
            .next()
            .unwrap()
            .split(',')
            .skip(3)
            .map(|v| v.parse().unwrap())
            .collect();
        assert_eq!(first[..3], a.rows[0].euler_deg[..]);
        assert_eq!(first[3..6], a.rows[0].points_mm[0][..]);
        assert_ne!(simulate_session(&SessionSimSpec::paper(12)).to_csv(), csv);
        let truth: toml::Table = toml::from_str(&a.truth_toml()).unwrap();
        assert!(truth.contains_key("body") && truth.contains_key("placements"));
    }

    #[test]
    fn placements_are_roughly_levelled_within_the_spec() {
        for seed in 0..20 {
            let sim = simulate_session(&SessionSimSpec::paper(seed).noiseless());
            for p in &sim.truth.placements {
                assert!(p.misalignment.to_degrees() <= 1.0 + 0.01);
            }
        }
    }
}
