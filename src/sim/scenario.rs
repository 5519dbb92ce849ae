//! Simulated recordings with known truth: the physically exact specific
//! force of the corrected eq. 3 along a trajectory, measured by an AHRS with
//! noise, bias and a wandering tilt error, and a tracker with the noise of a
//! Leica AT901 (15 um + 5 um/m) that loses the beam in occlusion windows.

use super::trajectory::{Lissajous, SpeedProfile, Trajectory, Wobble};
use nalgebra::{Matrix3, Rotation3, Vector3};
use std::fmt::Write as _;
use trackfuse_core::conventions::{Euler, Table2Angles};
use trackfuse_core::earth::Earth;
use trackfuse_core::rng::Rng;
use trackfuse_core::samples::{AhrsSample, TrackerReport};
use trackfuse_core::time::Timestamp;

/// Standard gravity, for converting mg and ug figures.
pub const G0: f64 = 9.806_65;

/// How the tracker shows an occlusion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OcclusionKind {
    /// The tracker keeps reporting, with status `lost`.
    Lost,
    /// The tracker goes silent (no rows).
    Silent,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Occlusion {
    pub start_s: f64,
    pub end_s: f64,
    pub kind: OcclusionKind,
}

/// The sensors' error model.
#[derive(Debug, Clone, PartialEq)]
pub struct SensorSpec {
    pub ahrs_rate_hz: f64,
    /// Sample time jitter, uniform, as a fraction of the period.
    pub ahrs_jitter: f64,
    /// The grid the sample instants lie on, ns (0: none). A device whose
    /// time field is coarse samples on its own ticks: an Xsens on the
    /// 100 us of SampleTimeFine (`SimulatedDevices` sets it).
    pub ahrs_time_step_ns: i64,
    /// Probability that a sample is dropped.
    pub ahrs_drop_probability: f64,
    /// Accelerometer white noise density, ug/sqrt(Hz).
    pub accel_noise_ug_per_rthz: f64,
    /// Accelerometer bias, 1 sigma per axis, mg (drawn once per run).
    pub accel_bias_mg: f64,
    /// White noise on the pitch and roll angles and on the heading, deg.
    pub tilt_noise_deg: f64,
    pub heading_noise_deg: f64,
    /// Tilt error about east and north: first-order Gauss-Markov, deg and s.
    pub tilt_wander_deg: f64,
    pub tilt_wander_time_s: f64,
    /// What the config states about the heading's stability: the AHRS
    /// heading error's 1 sigma (deg; the config writes at least 0.01) and
    /// correlation time, or `None` to leave the config's defaults. The
    /// heading error itself is in [`Imperfections`].
    pub heading_wander_deg: Option<f64>,
    pub heading_wander_time_s: f64,
    pub tracker_rate_hz: f64,
    /// Offset of the tracker's sample times from the AHRS's, s.
    pub tracker_phase_s: f64,
    pub tracker_noise_um: f64,
    pub tracker_noise_um_per_m: f64,
    /// Fixes displaced by a gross error: (time, offset in n, m).
    pub outliers: Vec<(f64, Vector3<f64>)>,
}

impl SensorSpec {
    /// Perfect sensors at 200 Hz / 100 Hz.
    pub fn noiseless() -> Self {
        Self {
            ahrs_rate_hz: 200.0,
            ahrs_jitter: 0.0,
            ahrs_time_step_ns: 0,
            ahrs_drop_probability: 0.0,
            accel_noise_ug_per_rthz: 0.0,
            accel_bias_mg: 0.0,
            tilt_noise_deg: 0.0,
            heading_noise_deg: 0.0,
            tilt_wander_deg: 0.0,
            tilt_wander_time_s: 60.0,
            heading_wander_deg: Some(0.0),
            heading_wander_time_s: 30.0,
            tracker_rate_hz: 100.0,
            tracker_phase_s: 0.0021,
            tracker_noise_um: 0.0,
            tracker_noise_um_per_m: 0.0,
            outliers: Vec::new(),
        }
    }

    /// A good industrial AHRS and a laser tracker, as the issue describes a
    /// realistic AGV: 2 mg bias, 0.03 deg tilt wander, 100 ug/sqrt(Hz).
    pub fn realistic() -> Self {
        Self {
            ahrs_jitter: 0.02,
            accel_noise_ug_per_rthz: 100.0,
            accel_bias_mg: 2.0,
            // Sample-to-sample attitude noise of a gyro-stabilised AHRS is
            // small; its slow errors are the tilt wander below.
            tilt_noise_deg: 0.001,
            heading_noise_deg: 0.002,
            tilt_wander_deg: 0.03,
            tracker_noise_um: 15.0,
            tracker_noise_um_per_m: 5.0,
            ..Self::noiseless()
        }
    }
}

/// Everything that defines one simulated run.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    pub name: String,
    pub seed: u64,
    pub duration_s: f64,
    pub latitude_deg: f64,
    pub height_m: f64,
    pub c_g_n: Matrix3<f64>,
    /// Position in n of the trajectory's origin (the tracker sits at n's
    /// origin), m.
    pub origin_n: Vector3<f64>,
    pub lever_arm_b: Vector3<f64>,
    pub trajectory: Trajectory,
    pub sensors: SensorSpec,
    pub occlusions: Vec<Occlusion>,
    pub max_dead_reckoning_s: f64,
    pub tracker_timeout_ms: f64,
    /// What the installation does that the config does not state.
    pub imperfections: Imperfections,
}

/// What a real installation has and its config does not state: the
/// simulated sensors do it, `Scenario::config_toml` says nothing of it.
#[derive(Debug, Clone, PartialEq)]
pub struct Imperfections {
    /// A fix is stamped this long after the reflector was where it says
    /// (the tracker's processing and network), s.
    pub tracker_latency_s: f64,
    /// An AHRS sample (attitude and specific force) is stamped this long
    /// after it was true, s.
    pub ahrs_latency_s: f64,
    /// The AHRS attitude lags its specific force by this (the delay of
    /// its orientation filter), s.
    pub attitude_lag_s: f64,
    /// AHRS heading error: a first-order Gauss-Markov wander (1 sigma,
    /// deg; correlation time, s) plus steps (time s, deg).
    pub heading_wander_deg: f64,
    pub heading_wander_time_s: f64,
    pub heading_steps: Vec<(f64, f64)>,
    /// The accelerometer's white noise is this many times the density
    /// the config states.
    pub accel_noise_factor: f64,
    /// Vibration: coloured acceleration noise in b, first-order
    /// Gauss-Markov, rms per axis (mg) and correlation time (s).
    pub vibration_mg: f64,
    pub vibration_time_s: f64,
    /// Accelerometer scale-factor errors (1 sigma per axis, fraction) and
    /// axis misalignments (1 sigma per pair, deg), drawn once per run.
    pub accel_scale_error: f64,
    pub accel_axis_error_deg: f64,
}

impl Imperfections {
    /// An installation exactly as configured.
    pub fn none() -> Self {
        Self {
            tracker_latency_s: 0.0,
            ahrs_latency_s: 0.0,
            attitude_lag_s: 0.0,
            heading_wander_deg: 0.0,
            heading_wander_time_s: 30.0,
            heading_steps: Vec::new(),
            accel_noise_factor: 1.0,
            vibration_mg: 0.0,
            vibration_time_s: 0.005,
            accel_scale_error: 0.0,
            accel_axis_error_deg: 0.0,
        }
    }

    /// What the `installation` scenario has: 8 ms of tracker latency, a
    /// heading that wanders 1 deg (30 s) with three 2 deg steps (each while
    /// the beam is visible, as a motor starting near the unit would), vibration
    /// of 3 mg rms correlated over 5 ms (several times the stated noise density
    /// below a few hertz), 0.4 % scale and 0.15 deg axis errors.
    pub fn installation() -> Self {
        Self {
            tracker_latency_s: 0.008,
            heading_wander_deg: 1.0,
            heading_steps: vec![(95.0, 2.0), (215.0, -2.0), (275.0, 2.0)],
            vibration_mg: 3.0,
            accel_scale_error: 0.004,
            accel_axis_error_deg: 0.15,
            ..Self::none()
        }
    }

    /// The accelerometer's error matrix `I + S + M` drawn from `rng`.
    fn accel_matrix(&self, rng: &mut Rng) -> Option<Matrix3<f64>> {
        if self.accel_scale_error == 0.0 && self.accel_axis_error_deg == 0.0 {
            return None;
        }
        let mut m = Matrix3::identity();
        let axis = self.accel_axis_error_deg.to_radians();
        for i in 0..3 {
            for j in 0..3 {
                m[(i, j)] += if i == j {
                    self.accel_scale_error * rng.normal()
                } else {
                    axis * rng.normal()
                };
            }
        }
        Some(m)
    }

    /// The heading step in force at `t`, rad.
    fn heading_step(&self, t: f64) -> f64 {
        self.heading_steps
            .iter()
            .filter(|(ts, _)| t >= *ts)
            .map(|(_, deg)| deg.to_radians())
            .sum()
    }
}

/// The scenario names `simulate --scenario` accepts, with a description.
/// The names are also `config::SCENARIO_NAMES`, the list the config checks
/// `simulator.scenario` against (a test below keeps the two the same).
pub const SCENARIOS: [(&str, &str); 8] = [
    (
        "agv",
        "AGV at 1.5 m/s with stops, realistic sensors, occlusions of 0.5 to 8 s (330 s)",
    ),
    (
        "installation",
        "the agv scenario with what a real installation has and its config does not state: \
         8 ms of tracker latency, a heading wandering 1 deg with 2 deg steps, vibration, \
         accelerometer scale and axis errors (330 s)",
    ),
    (
        "demo",
        "a minute of the agv scenario with three occlusions and one gross tracker outlier",
    ),
    (
        "visible",
        "the agv scenario with the beam visible throughout (60 s)",
    ),
    (
        "curves",
        "noiseless: 10 s at rest, then 40 s of 20 m/s curves with the beam occluded",
    ),
    (
        "outliers",
        "the agv scenario with a 50 mm tracker outlier every 5 s (60 s)",
    ),
    (
        "golden",
        "14 s of the agv scenario for the golden replay suite: at rest, moving, \
         a 1.5 s beam break, a 0.6 s silent occlusion, a 50 mm outlier",
    ),
    (
        "calibration-drive",
        "a drive to rehearse `calibrate --method drive`: figure eights turning both ways, \
         starts and stops, the beam visible, AHRS at 400 Hz with the calibration \
         sessions' attitude noise, 3 ms of tracker latency (180 s)",
    ),
];

/// The tracker's orientation used by the scenarios: the paper's Table 3
/// mean (yaw -40.767, pitch 0.155, roll 1.745 deg).
pub fn paper_alignment() -> Matrix3<f64> {
    Table2Angles {
        yaw: (-40.767f64).to_radians(),
        pitch: 0.155f64.to_radians(),
        roll: 1.745f64.to_radians(),
    }
    .c_g_n()
}

fn agv_trajectory() -> Trajectory {
    Trajectory {
        // A figure of eight, 12 m by 6 m, at up to about 1.6 m/s.
        path: Lissajous {
            ax: 6.0,
            wx: 0.2,
            phx: 0.0,
            ay: 3.0,
            wy: 0.4,
            phy: 0.0,
        },
        speed: SpeedProfile {
            initial_rate: 0.0,
            changes: vec![
                (3.0, 3.0, 1.0),
                (60.0, 2.0, 0.0),
                (70.0, 3.0, 1.25),
                (150.0, 2.0, 0.0),
                (158.0, 2.0, 1.0),
                (240.0, 2.5, 0.0),
                (246.0, 2.5, 1.25),
            ],
        },
        wobble: Wobble {
            pitch_amp: 0.3f64.to_radians(),
            pitch_period: 7.0,
            roll_amp: 0.2f64.to_radians(),
            roll_period: 11.0,
        },
    }
}

/// Figure eights of 8 m by 4 m (loops of about 1.5 m radius, so turns of
/// both senses with up to 1 m/s^2 of centripetal acceleration), with a stop
/// every 30 s or so and speed changes between.
fn calibration_drive_trajectory() -> Trajectory {
    Trajectory {
        path: Lissajous {
            ax: 4.0,
            wx: 0.25,
            phx: 0.0,
            ay: 2.0,
            wy: 0.5,
            phy: 0.0,
        },
        speed: SpeedProfile {
            initial_rate: 0.0,
            changes: vec![
                (2.0, 2.0, 1.2),
                (25.0, 1.5, 0.0),
                (28.0, 1.5, 1.5),
                (50.0, 2.0, 0.8),
                (60.0, 1.5, 0.0),
                (63.0, 2.0, 1.3),
                (90.0, 1.5, 0.0),
                (93.0, 1.5, 1.5),
                (115.0, 2.0, 0.9),
                (125.0, 1.5, 0.0),
                (128.0, 2.0, 1.4),
                (155.0, 1.5, 0.0),
                (158.0, 2.0, 1.2),
                (176.0, 2.0, 0.0),
            ],
        },
        wobble: agv_trajectory().wobble,
    }
}

fn curves_trajectory() -> Trajectory {
    Trajectory {
        // Up to about 21 m/s on curves of 100 m to 300 m radius.
        path: Lissajous {
            ax: 300.0,
            wx: 0.06,
            phx: 0.0,
            ay: 100.0,
            wy: 0.12,
            phy: 0.0,
        },
        speed: SpeedProfile {
            initial_rate: 0.0,
            changes: vec![(10.0, 4.0, 1.0)],
        },
        wobble: Wobble {
            pitch_amp: 0.5f64.to_radians(),
            pitch_period: 5.0,
            roll_amp: 0.4f64.to_radians(),
            roll_period: 8.0,
        },
    }
}

impl Scenario {
    /// A named scenario (see [`SCENARIOS`]).
    pub fn by_name(name: &str, seed: u64) -> Option<Self> {
        let base = Self::visible(name, seed);
        let s = match name {
            "agv" => Self::agv(base),
            "demo" => Self::demo(base),
            "installation" => Self::installation(name, seed)?,
            "visible" => base,
            "golden" => Self::golden(base),
            "outliers" => Self::outliers(base),
            "curves" => Self::curves(base),
            "calibration-drive" => Self::calibration_drive(base),
            _ => return None,
        };
        Some(s)
    }

    /// What every named scenario starts from (and the `visible` one is):
    /// the AGV's figure of eight at the paper's site and alignment,
    /// realistic sensors, the beam visible throughout, 60 s.
    fn visible(name: &str, seed: u64) -> Self {
        Self {
            name: name.to_string(),
            seed,
            duration_s: 60.0,
            latitude_deg: 39.1,
            height_m: 50.0,
            c_g_n: paper_alignment(),
            origin_n: Vector3::new(12.0, 6.0, -0.8),
            lever_arm_b: Vector3::new(0.12, 0.25, 0.9),
            trajectory: agv_trajectory(),
            sensors: SensorSpec::realistic(),
            occlusions: Vec::new(),
            max_dead_reckoning_s: 10.0,
            tracker_timeout_ms: 50.0,
            imperfections: Imperfections::none(),
        }
    }

    fn agv(base: Self) -> Self {
        // Windows of 0.5 to 8 s, each after at least 25 s in view.
        let durations = [0.5, 8.0, 1.0, 6.0, 2.0, 5.0, 3.0, 4.0, 0.7, 1.5];
        let kinds = [OcclusionKind::Lost, OcclusionKind::Silent];
        let occlusions = durations
            .iter()
            .enumerate()
            .map(|(i, &d)| Occlusion {
                start_s: 30.0 + 30.0 * i as f64,
                end_s: 30.0 + 30.0 * i as f64 + d,
                kind: kinds[i % 2],
            })
            .collect();
        Self {
            duration_s: 330.0,
            occlusions,
            ..base
        }
    }

    fn demo(base: Self) -> Self {
        Self {
            occlusions: vec![
                Occlusion {
                    start_s: 15.0,
                    end_s: 17.0,
                    kind: OcclusionKind::Lost,
                },
                Occlusion {
                    start_s: 30.0,
                    end_s: 35.0,
                    kind: OcclusionKind::Silent,
                },
                Occlusion {
                    start_s: 45.0,
                    end_s: 53.0,
                    kind: OcclusionKind::Lost,
                },
            ],
            sensors: SensorSpec {
                outliers: vec![(25.0, Vector3::new(0.05, 0.0, 0.0))],
                ..SensorSpec::realistic()
            },
            ..base
        }
    }

    /// The agv scenario under its own name, with what its config does not
    /// state.
    fn installation(name: &str, seed: u64) -> Option<Self> {
        let agv = Self::by_name("agv", seed)?;
        Some(Self {
            name: name.to_string(),
            sensors: SensorSpec {
                heading_wander_deg: None,
                ..agv.sensors
            },
            imperfections: Imperfections::installation(),
            ..agv
        })
    }

    /// At rest to 3 s, accelerating to 6 s, then moving; occluded (beam
    /// break reported) 7.0-8.5 s, silent 11.0-11.6 s; one gross outlier at
    /// 10.2 s. Short, and the AHRS at 100 Hz, so that the golden sessions
    /// made of it stay small (docs/golden.md).
    fn golden(base: Self) -> Self {
        Self {
            duration_s: 14.0,
            occlusions: vec![
                Occlusion {
                    start_s: 7.0,
                    end_s: 8.5,
                    kind: OcclusionKind::Lost,
                },
                Occlusion {
                    start_s: 11.0,
                    end_s: 11.6,
                    kind: OcclusionKind::Silent,
                },
            ],
            sensors: SensorSpec {
                ahrs_rate_hz: 100.0,
                outliers: vec![(10.2, Vector3::new(0.05, 0.0, 0.0))],
                ..SensorSpec::realistic()
            },
            ..base
        }
    }

    fn outliers(base: Self) -> Self {
        let outliers = (1..12)
            .map(|i| (5.0 * i as f64 + 0.3, Vector3::new(0.03, -0.04, 0.0)))
            .collect();
        Self {
            sensors: SensorSpec {
                outliers,
                ..SensorSpec::realistic()
            },
            ..base
        }
    }

    fn curves(base: Self) -> Self {
        Self {
            duration_s: 50.0,
            origin_n: Vector3::new(20.0, 10.0, -0.8),
            trajectory: curves_trajectory(),
            sensors: SensorSpec::noiseless(),
            occlusions: vec![Occlusion {
                start_s: 10.0,
                end_s: 50.0 + 1.0,
                kind: OcclusionKind::Lost,
            }],
            max_dead_reckoning_s: 60.0,
            ..base
        }
    }

    /// `calibration-drive`: what `calibrate --method drive` needs, at the
    /// station of the simulated calibration session of the same seed
    /// (`sim::session`, its pose station's `C_g^n`), so that the drive and
    /// the turntable methods are compared on the same site. The AHRS has the
    /// session simulator's attitude noise (0.05 deg tilt, 0.1 deg heading,
    /// white) at 400 Hz, the realistic accelerometer; the tracker 15 um +
    /// 5 um/m at 100 Hz, 3 ms late.
    fn calibration_drive(base: Self) -> Self {
        let spec = super::session::SessionSimSpec::paper(base.seed);
        let session = super::session::simulate_session(&spec);
        let c_g_n = session
            .truth
            .c_g_n(&spec.pose_station)
            .unwrap_or_else(paper_alignment);
        Self {
            duration_s: 180.0,
            c_g_n,
            // The drive's centre 8 m east and 4 m north of the tracker
            // (in g), the floor 0.8 m below its head.
            origin_n: c_g_n * Vector3::new(8.0, 4.0, -0.8),
            trajectory: calibration_drive_trajectory(),
            sensors: SensorSpec {
                ahrs_rate_hz: 400.0,
                tilt_noise_deg: 0.05,
                heading_noise_deg: 0.1,
                tilt_wander_deg: 0.0,
                ..SensorSpec::realistic()
            },
            imperfections: Imperfections {
                tracker_latency_s: 0.003,
                ..Imperfections::none()
            },
            ..base
        }
    }

    pub fn earth(&self) -> Earth {
        Earth::new(self.latitude_deg.to_radians(), self.height_m, None)
    }

    pub fn is_occluded(&self, t: f64) -> bool {
        self.occlusions
            .iter()
            .any(|o| t >= o.start_s && t < o.end_s)
    }

    /// Exact truth at time t (seconds from the start).
    pub fn truth_at(&self, t: f64) -> Truth {
        let earth = self.earth();
        let k = self.trajectory.at(t);
        let c_b_g = k.attitude.c_b_g();
        // The reflector's velocity needs d/dt C_b^g: a central difference of
        // the analytic attitude is exact to far below a micrometre per second.
        let h = 1e-5;
        let dc = (self.trajectory.at(t + h).attitude.c_b_g()
            - self.trajectory.at(t - h).attitude.c_b_g())
            / (2.0 * h);
        let acc_n = self.origin_n + self.c_g_n * k.p_g;
        let reflector_n = acc_n + self.c_g_n * c_b_g * self.lever_arm_b;
        let reflector_v_n = self.c_g_n * (k.v_g + dc * self.lever_arm_b);
        // Exact specific force for eq. 3: f = dv/dt - kinematic(v).
        let f_g = k.a_g - earth.kinematic_acceleration(&k.v_g);
        Truth {
            t_s: t,
            acc_n,
            v_g: k.v_g,
            reflector_n,
            reflector_v_n,
            attitude: k.attitude,
            f_b: c_b_g.transpose() * f_g,
            occluded: self.is_occluded(t),
        }
    }

    /// Generates the recording.
    pub fn run(&self) -> Simulation {
        Simulation {
            tracker: self.tracker_reports(),
            ..self.ahrs_recording()
        }
    }

    /// The AHRS samples, their truth and the AHRS's errors (the tracker's
    /// reports left empty). Each kind of error draws from a random stream
    /// of its own, so that a scenario without some is otherwise the same.
    fn ahrs_recording(&self) -> Simulation {
        let sp = &self.sensors;
        let mut instants = SampleInstants::new(sp, self.seed);
        let mut wander = AhrsWander::new(sp, &self.imperfections, self.seed);
        let mut sensor = AhrsSensor::new(sp, &self.imperfections, self.seed);
        let n = (self.duration_s * sp.ahrs_rate_hz).floor() as usize;
        let mut sim = Simulation {
            ahrs: Vec::with_capacity(n),
            tracker: Vec::new(),
            truth: Vec::with_capacity(n),
            tilt_errors: Vec::with_capacity(n),
            heading_errors: Vec::with_capacity(n),
            bias_b: sensor.bias_b,
        };
        let mut last_t: Option<f64> = None;
        for k in 0..n {
            let Some(ns) = instants.at(k) else {
                continue;
            };
            let t = ns as f64 * 1e-9;
            if let Some(tp) = last_t {
                wander.advance(t - tp);
            }
            last_t = Some(t);
            let tr = self.truth_at(t);
            let (sample, heading_error) = self.measure_ahrs(&mut sensor, &wander, ns, &tr);
            sim.ahrs.push(sample);
            sim.truth.push(tr);
            sim.tilt_errors.push([wander.tilt.x, wander.tilt.y]);
            sim.heading_errors.push(heading_error);
        }
        sim
    }

    /// The AHRS sample stamped `ns` whose truth is `tr`, and its heading
    /// error.
    fn measure_ahrs(
        &self,
        sensor: &mut AhrsSensor,
        wander: &AhrsWander,
        ns: i64,
        tr: &Truth,
    ) -> (AhrsSample, f64) {
        let sp = &self.sensors;
        let imp = &self.imperfections;
        let t = ns as f64 * 1e-9;
        // What the AHRS measured: the truth when the sample was true
        // (its latency), the attitude a little earlier (its lag).
        let t_true = t - imp.ahrs_latency_s;
        let (f_true, attitude_true) = if t_true == t && imp.attitude_lag_s == 0.0 {
            (tr.f_b, tr.attitude)
        } else {
            let at = self.truth_at(t_true);
            let lagged = self.truth_at(t_true - imp.attitude_lag_s).attitude;
            // The force in b of the instant, seen through the lagged
            // attitude's b: what a sensor whose orientation output is
            // late reports against it.
            (
                at.f_b,
                if imp.attitude_lag_s == 0.0 {
                    at.attitude
                } else {
                    lagged
                },
            )
        };
        // The AHRS reports C_meas = exp([psi x]) C_true, so that
        // C_true = (I - [psi x]) C_meas to first order (filter.rs);
        // psi's third component is the heading error.
        let heading_error = wander.heading + imp.heading_step(t_true);
        let psi = Vector3::new(wander.tilt.x, wander.tilt.y, heading_error);
        let c_meas = Rotation3::new(psi).matrix() * attitude_true.c_b_g();
        let mut e = Euler::from_c_b_g(&c_meas);
        let attitude_rng = &mut sensor.attitude_rng;
        e.pitch += attitude_rng.normal() * sp.tilt_noise_deg.to_radians();
        e.roll += attitude_rng.normal() * sp.tilt_noise_deg.to_radians();
        e.heading += attitude_rng.normal() * sp.heading_noise_deg.to_radians();
        let accel_rng = &mut sensor.accel_rng;
        let noise = Vector3::new(accel_rng.normal(), accel_rng.normal(), accel_rng.normal())
            * sensor.accel_sigma;
        let sensed = match sensor.accel_matrix {
            Some(m) => m * f_true,
            None => f_true,
        };
        let f_b = if wander.vibration_sigma > 0.0 {
            sensed + sensor.bias_b + noise + wander.vibration
        } else {
            sensed + sensor.bias_b + noise
        };
        let sample = AhrsSample {
            t: Timestamp(ns),
            attitude: e,
            f_b,
        };
        (sample, heading_error)
    }

    /// The tracker's reports: fixes with noise and outliers, `lost` or
    /// nothing in the occlusions.
    fn tracker_reports(&self) -> Vec<TrackerReport> {
        let sp = &self.sensors;
        let imp = &self.imperfections;
        let mut tracker_rng = Rng::stream(self.seed, 6);
        let mut tracker = Vec::new();
        let tperiod = 1.0 / sp.tracker_rate_hz;
        let m = ((self.duration_s - sp.tracker_phase_s) * sp.tracker_rate_hz).floor() as usize;
        for k in 0..m {
            let ns = ((k as f64 * tperiod + sp.tracker_phase_s) * 1e9).round() as i64;
            let t = ns as f64 * 1e-9;
            match self
                .occlusions
                .iter()
                .find(|o| t >= o.start_s && t < o.end_s)
            {
                Some(o) if o.kind == OcclusionKind::Silent => continue,
                Some(_) => {
                    tracker.push(TrackerReport {
                        t: Timestamp(ns),
                        position: None,
                    });
                    continue;
                }
                None => {}
            }
            // The fix stamped `t` saw the reflector its latency earlier.
            let tr = self.truth_at(t - imp.tracker_latency_s);
            let sigma =
                (sp.tracker_noise_um + sp.tracker_noise_um_per_m * tr.reflector_n.norm()) * 1e-6;
            let mut z = tr.reflector_n
                + Vector3::new(
                    tracker_rng.normal(),
                    tracker_rng.normal(),
                    tracker_rng.normal(),
                ) * sigma;
            for (to, off) in &sp.outliers {
                if (t - to).abs() < 0.5 * tperiod {
                    z += off;
                }
            }
            tracker.push(TrackerReport {
                t: Timestamp(ns),
                position: Some(z),
            });
        }
        tracker
    }

    /// The replay config matching this scenario (`docs/config.md`).
    pub fn config_toml(&self) -> String {
        let sp = &self.sensors;
        let mut s = String::new();
        let _ = writeln!(
            s,
            "# trackfuse replay config written by `trackfuse simulate --scenario {}`",
            self.name
        );
        let _ = writeln!(
            s,
            "[site]\nlatitude_deg = {:?}\nheight_m = {:?}\n",
            self.latitude_deg, self.height_m
        );
        let r = &self.c_g_n;
        let _ = writeln!(
            s,
            "[alignment]\nc_g_n = [[{:?}, {:?}, {:?}], [{:?}, {:?}, {:?}], [{:?}, {:?}, {:?}]]\n",
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)]
        );
        let l = &self.lever_arm_b;
        let _ = writeln!(
            s,
            "[fusion]\nmax_dead_reckoning_s = {:?}\nlever_arm_m = [{:?}, {:?}, {:?}]",
            self.max_dead_reckoning_s, l.x, l.y, l.z
        );
        // The filter's noise model, matched to the simulated sensors (with
        // floors: a noiseless simulation still needs a well-posed filter).
        let _ = writeln!(s, "tracker_noise_um = {:?}", sp.tracker_noise_um.max(1.0));
        let _ = writeln!(
            s,
            "tracker_noise_um_per_m = {:?}",
            sp.tracker_noise_um_per_m
        );
        let _ = writeln!(
            s,
            "accel_noise_ug_per_rthz = {:?}",
            sp.accel_noise_ug_per_rthz.max(1.0)
        );
        let _ = writeln!(
            s,
            "attitude_noise_deg = {:?}",
            sp.tilt_noise_deg.max(sp.heading_noise_deg).max(1e-4)
        );
        let _ = writeln!(s, "tilt_wander_deg = {:?}", sp.tilt_wander_deg.max(1e-4));
        let _ = writeln!(s, "tilt_wander_time_s = {:?}", sp.tilt_wander_time_s);
        if let Some(h) = sp.heading_wander_deg {
            let _ = writeln!(s, "heading_wander_deg = {:?}", h.max(0.01));
            let _ = writeln!(s, "heading_wander_time_s = {:?}", sp.heading_wander_time_s);
        }
        s.push('\n');
        let _ = writeln!(s, "[tracker]\ntimeout_ms = {:?}", self.tracker_timeout_ms);
        // The simulated fixes are stamped exactly when they were true: a
        // config that says so. An installation's latency is one of the
        // things its config does not state.
        let imp = &self.imperfections;
        if imp.tracker_latency_s == 0.0 && imp.ahrs_latency_s == 0.0 {
            let _ = writeln!(s, "latency_sigma_ms = 0.0");
        }
        s
    }
}

/// The AHRS's sample instants: the nominal grid with its jitter, on the
/// device's time step, less the dropped samples (and any that would not
/// come after the previous one).
struct SampleInstants {
    period: f64,
    jitter: f64,
    time_step_ns: i64,
    drop_probability: f64,
    jitter_rng: Rng,
    drop_rng: Rng,
    last_ns: i64,
}

impl SampleInstants {
    fn new(sp: &SensorSpec, seed: u64) -> Self {
        Self {
            period: 1.0 / sp.ahrs_rate_hz,
            jitter: sp.ahrs_jitter,
            time_step_ns: sp.ahrs_time_step_ns,
            drop_probability: sp.ahrs_drop_probability,
            jitter_rng: Rng::stream(seed, 1),
            drop_rng: Rng::stream(seed, 2),
            last_ns: i64::MIN,
        }
    }

    /// The time stamp of sample `k`, ns; `None` when it is dropped.
    /// Called for every `k` in order: the jitter and the drop are drawn
    /// for each, dropped or not.
    fn at(&mut self, k: usize) -> Option<i64> {
        let jitter = if self.jitter > 0.0 {
            self.jitter_rng.range(-self.jitter, self.jitter) * self.period
        } else {
            0.0
        };
        let mut ns = (((k as f64) * self.period + jitter) * 1e9).round() as i64;
        if self.time_step_ns > 1 {
            let step = self.time_step_ns;
            ns = (ns + step / 2).div_euclid(step) * step;
        }
        let dropped =
            self.drop_probability > 0.0 && self.drop_rng.uniform() < self.drop_probability;
        if ns <= self.last_ns || dropped {
            return None;
        }
        self.last_ns = ns;
        Some(ns)
    }
}

/// The AHRS's slowly varying errors, each a first-order Gauss-Markov
/// process: the tilt about east and north, the heading wander, the
/// vibration in b.
struct AhrsWander {
    tilt: Vector3<f64>,
    tilt_sigma: f64,
    tilt_time_s: f64,
    tilt_rng: Rng,
    heading: f64,
    heading_sigma: f64,
    heading_time_s: f64,
    heading_rng: Rng,
    vibration: Vector3<f64>,
    vibration_sigma: f64,
    vibration_time_s: f64,
    vibration_rng: Rng,
}

impl AhrsWander {
    /// The processes at their first sample, drawn from their stationary
    /// distributions.
    fn new(sp: &SensorSpec, imp: &Imperfections, seed: u64) -> Self {
        let mut tilt_rng = Rng::stream(seed, 5);
        let mut heading_rng = Rng::stream(seed, 8);
        let mut vibration_rng = Rng::stream(seed, 9);
        let heading_sigma = imp.heading_wander_deg.to_radians();
        let heading = heading_rng.normal() * heading_sigma;
        let vibration_sigma = imp.vibration_mg * 1e-3 * G0;
        let vibration = Vector3::new(
            vibration_rng.normal(),
            vibration_rng.normal(),
            vibration_rng.normal(),
        ) * vibration_sigma;
        let tilt_sigma = sp.tilt_wander_deg.to_radians();
        let tilt = Vector3::new(
            tilt_rng.normal() * tilt_sigma,
            tilt_rng.normal() * tilt_sigma,
            0.0,
        );
        Self {
            tilt,
            tilt_sigma,
            tilt_time_s: sp.tilt_wander_time_s,
            tilt_rng,
            heading,
            heading_sigma,
            heading_time_s: imp.heading_wander_time_s,
            heading_rng,
            vibration,
            vibration_sigma,
            vibration_time_s: imp.vibration_time_s,
            vibration_rng,
        }
    }

    /// Advances the processes by `dt` s: the exact discretisation of each
    /// Gauss-Markov process. The heading wander and the vibration draw
    /// only when they exist (sigma not zero); the tilt always draws.
    fn advance(&mut self, dt: f64) {
        let decay = (-dt / self.tilt_time_s).exp();
        let q = self.tilt_sigma * (1.0 - decay * decay).sqrt();
        self.tilt.x = self.tilt.x * decay + q * self.tilt_rng.normal();
        self.tilt.y = self.tilt.y * decay + q * self.tilt_rng.normal();
        if self.heading_sigma > 0.0 {
            let decay = (-dt / self.heading_time_s).exp();
            let q = self.heading_sigma * (1.0 - decay * decay).sqrt();
            self.heading = self.heading * decay + q * self.heading_rng.normal();
        }
        if self.vibration_sigma > 0.0 {
            let decay = (-dt / self.vibration_time_s).exp();
            let q = self.vibration_sigma * (1.0 - decay * decay).sqrt();
            let rng = &mut self.vibration_rng;
            self.vibration =
                self.vibration * decay + Vector3::new(rng.normal(), rng.normal(), rng.normal()) * q;
        }
    }
}

/// The AHRS's errors drawn once per run (the accelerometer's bias and its
/// scale and axis errors) and the white noise it adds to every sample.
struct AhrsSensor {
    bias_b: Vector3<f64>,
    accel_matrix: Option<Matrix3<f64>>,
    accel_sigma: f64,
    accel_rng: Rng,
    attitude_rng: Rng,
}

impl AhrsSensor {
    fn new(sp: &SensorSpec, imp: &Imperfections, seed: u64) -> Self {
        let mut bias_rng = Rng::stream(seed, 7);
        let mut scale_rng = Rng::stream(seed, 10);
        let bias_b = Vector3::new(bias_rng.normal(), bias_rng.normal(), bias_rng.normal())
            * (sp.accel_bias_mg * 1e-3 * G0);
        Self {
            bias_b,
            accel_matrix: imp.accel_matrix(&mut scale_rng),
            accel_sigma: sp.accel_noise_ug_per_rthz
                * imp.accel_noise_factor
                * 1e-6
                * G0
                * sp.ahrs_rate_hz.sqrt(),
            accel_rng: Rng::stream(seed, 3),
            attitude_rng: Rng::stream(seed, 4),
        }
    }
}

/// Truth at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    pub t_s: f64,
    /// Accelerometer centre in n, and its velocity in g.
    pub acc_n: Vector3<f64>,
    pub v_g: Vector3<f64>,
    /// Reflector position and velocity in n (what the output estimates).
    pub reflector_n: Vector3<f64>,
    pub reflector_v_n: Vector3<f64>,
    pub attitude: Euler,
    /// The exact specific force in b.
    pub f_b: Vector3<f64>,
    pub occluded: bool,
}

/// A generated recording and its truth.
#[derive(Debug, Clone)]
pub struct Simulation {
    pub ahrs: Vec<AhrsSample>,
    pub tracker: Vec<TrackerReport>,
    /// Truth at each AHRS sample, index for index.
    pub truth: Vec<Truth>,
    /// The AHRS tilt error (east, north), rad, at each AHRS sample.
    pub tilt_errors: Vec<[f64; 2]>,
    /// The AHRS heading error, rad, at each AHRS sample (positive: the
    /// AHRS's heading turned counter-clockwise about up).
    pub heading_errors: Vec<f64>,
    pub bias_b: Vector3<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{SCENARIO_NAMES, load, parse};
    use std::path::Path;

    fn p() -> &'static Path {
        Path::new("test.toml")
    }

    /// The config checks `simulator.scenario` against a list of its own
    /// (it does not name the simulator): the names must be these.
    #[test]
    fn the_config_knows_every_scenario_by_name() {
        let names: Vec<&str> = SCENARIOS.iter().map(|(n, _)| *n).collect();
        assert_eq!(names, SCENARIO_NAMES);
        for name in SCENARIO_NAMES {
            assert!(Scenario::by_name(name, 1).is_some(), "{name}");
        }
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
}
