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
pub const SCENARIOS: [(&str, &str); 7] = [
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

impl Scenario {
    /// A named scenario (see [`SCENARIOS`]).
    pub fn by_name(name: &str, seed: u64) -> Option<Self> {
        let base = Self {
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
        };
        let s = match name {
            "agv" => {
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
            "demo" => Self {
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
            },
            "installation" => {
                let agv = Self::by_name("agv", seed)?;
                Self {
                    name: name.to_string(),
                    sensors: SensorSpec {
                        heading_wander_deg: None,
                        ..agv.sensors
                    },
                    imperfections: Imperfections::installation(),
                    ..agv
                }
            }
            "visible" => base,
            // At rest to 3 s, accelerating to 6 s, then moving; occluded
            // (beam break reported) 7.0-8.5 s, silent 11.0-11.6 s; one
            // gross outlier at 10.2 s. Short, and the AHRS at 100 Hz, so
            // that the golden sessions made of it stay small
            // (docs/golden.md).
            "golden" => Self {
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
            },
            "outliers" => {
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
            "curves" => Self {
                duration_s: 50.0,
                origin_n: Vector3::new(20.0, 10.0, -0.8),
                trajectory: Trajectory {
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
                },
                sensors: SensorSpec::noiseless(),
                occlusions: vec![Occlusion {
                    start_s: 10.0,
                    end_s: 50.0 + 1.0,
                    kind: OcclusionKind::Lost,
                }],
                max_dead_reckoning_s: 60.0,
                ..base
            },
            _ => return None,
        };
        Some(s)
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
        let sp = &self.sensors;
        let mut jitter_rng = Rng::stream(self.seed, 1);
        let mut drop_rng = Rng::stream(self.seed, 2);
        let mut accel_rng = Rng::stream(self.seed, 3);
        let mut attitude_rng = Rng::stream(self.seed, 4);
        let mut tilt_rng = Rng::stream(self.seed, 5);
        let mut tracker_rng = Rng::stream(self.seed, 6);
        let mut bias_rng = Rng::stream(self.seed, 7);
        // The imperfections draw from streams of their own, so that a
        // scenario without them is exactly what it was before they existed.
        let mut heading_rng = Rng::stream(self.seed, 8);
        let mut vibration_rng = Rng::stream(self.seed, 9);
        let mut scale_rng = Rng::stream(self.seed, 10);
        let bias_b = Vector3::new(bias_rng.normal(), bias_rng.normal(), bias_rng.normal())
            * (sp.accel_bias_mg * 1e-3 * G0);
        let imp = &self.imperfections;
        let accel_matrix = imp.accel_matrix(&mut scale_rng);
        let heading_sigma = imp.heading_wander_deg.to_radians();
        let mut heading_wander = heading_rng.normal() * heading_sigma;
        let vibration_sigma = imp.vibration_mg * 1e-3 * G0;
        let mut vibration = Vector3::new(
            vibration_rng.normal(),
            vibration_rng.normal(),
            vibration_rng.normal(),
        ) * vibration_sigma;

        let period = 1.0 / sp.ahrs_rate_hz;
        let n = (self.duration_s * sp.ahrs_rate_hz).floor() as usize;
        let accel_sigma = sp.accel_noise_ug_per_rthz
            * imp.accel_noise_factor
            * 1e-6
            * G0
            * sp.ahrs_rate_hz.sqrt();
        let tilt_sigma = sp.tilt_wander_deg.to_radians();
        let mut tilt = Vector3::new(
            tilt_rng.normal() * tilt_sigma,
            tilt_rng.normal() * tilt_sigma,
            0.0,
        );
        let mut ahrs = Vec::with_capacity(n);
        let mut truth = Vec::with_capacity(n);
        let mut tilt_errors = Vec::with_capacity(n);
        let mut heading_errors = Vec::with_capacity(n);
        let mut last_t: Option<f64> = None;
        let mut last_ns = i64::MIN;
        for k in 0..n {
            let jitter = if sp.ahrs_jitter > 0.0 {
                jitter_rng.range(-sp.ahrs_jitter, sp.ahrs_jitter) * period
            } else {
                0.0
            };
            let mut ns = (((k as f64) * period + jitter) * 1e9).round() as i64;
            if sp.ahrs_time_step_ns > 1 {
                let step = sp.ahrs_time_step_ns;
                ns = (ns + step / 2).div_euclid(step) * step;
            }
            let dropped =
                sp.ahrs_drop_probability > 0.0 && drop_rng.uniform() < sp.ahrs_drop_probability;
            if ns <= last_ns || dropped {
                continue;
            }
            last_ns = ns;
            let t = ns as f64 * 1e-9;
            // Tilt error: exact discretisation of the Gauss-Markov process.
            if let Some(tp) = last_t {
                let decay = (-(t - tp) / sp.tilt_wander_time_s).exp();
                let q = tilt_sigma * (1.0 - decay * decay).sqrt();
                tilt.x = tilt.x * decay + q * tilt_rng.normal();
                tilt.y = tilt.y * decay + q * tilt_rng.normal();
                if heading_sigma > 0.0 {
                    let decay = (-(t - tp) / imp.heading_wander_time_s).exp();
                    let q = heading_sigma * (1.0 - decay * decay).sqrt();
                    heading_wander = heading_wander * decay + q * heading_rng.normal();
                }
                if vibration_sigma > 0.0 {
                    let decay = (-(t - tp) / imp.vibration_time_s).exp();
                    let q = vibration_sigma * (1.0 - decay * decay).sqrt();
                    vibration = vibration * decay
                        + Vector3::new(
                            vibration_rng.normal(),
                            vibration_rng.normal(),
                            vibration_rng.normal(),
                        ) * q;
                }
            }
            last_t = Some(t);
            let tr = self.truth_at(t);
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
            let heading_error = heading_wander + imp.heading_step(t_true);
            let psi = Vector3::new(tilt.x, tilt.y, heading_error);
            let c_meas = Rotation3::new(psi).matrix() * attitude_true.c_b_g();
            let mut e = Euler::from_c_b_g(&c_meas);
            e.pitch += attitude_rng.normal() * sp.tilt_noise_deg.to_radians();
            e.roll += attitude_rng.normal() * sp.tilt_noise_deg.to_radians();
            e.heading += attitude_rng.normal() * sp.heading_noise_deg.to_radians();
            let noise = Vector3::new(accel_rng.normal(), accel_rng.normal(), accel_rng.normal())
                * accel_sigma;
            let sensed = match accel_matrix {
                Some(m) => m * f_true,
                None => f_true,
            };
            let f_b = if vibration_sigma > 0.0 {
                sensed + bias_b + noise + vibration
            } else {
                sensed + bias_b + noise
            };
            ahrs.push(AhrsSample {
                t: Timestamp(ns),
                attitude: e,
                f_b,
            });
            truth.push(tr);
            tilt_errors.push([tilt.x, tilt.y]);
            heading_errors.push(heading_error);
        }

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
        Simulation {
            ahrs,
            tracker,
            truth,
            tilt_errors,
            heading_errors,
            bias_b,
        }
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
