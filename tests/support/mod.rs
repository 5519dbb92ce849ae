//! Shared helpers for the integration tests: running scenarios through the
//! engine and the reference dead-reckoning solutions the filter is judged
//! against.
#![allow(dead_code)]

pub mod daemon;
pub mod freeze;
pub mod mosquitto;
pub mod vectors;

use nalgebra::{Matrix3, Vector3};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use trackfuse::fusion_run::fuse_streams;
use trackfuse::sim::scenario::{Scenario, Simulation};
use trackfuse_core::engine::{Engine, EngineConfig};
use trackfuse_core::fused::FusedState;
use trackfuse_core::mechanization::{ForcePolynomial, NavState, advance};

/// The engine config of a scenario, through the same TOML a user replays
/// with (`Scenario::config_toml`), so the tests also check that file.
pub fn engine_config(s: &Scenario) -> EngineConfig {
    let dir = std::env::temp_dir().join(format!(
        "trackfuse-test-{}-{}-{}",
        std::process::id(),
        s.name,
        s.seed
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("config.toml");
    std::fs::write(&path, s.config_toml()).unwrap();
    let cfg = trackfuse::config::load(&path)
        .unwrap_or_else(|e| panic!("scenario config does not load: {e:?}"));
    let _ = std::fs::remove_dir_all(&dir);
    cfg.engine_config()
}

/// Runs the engine over a simulation; returns the state at every AHRS
/// sample and the reflector covariance there.
pub fn run_engine(
    cfg: EngineConfig,
    sim: &Simulation,
) -> (Vec<FusedState>, Vec<Option<Matrix3<f64>>>, Engine) {
    let mut engine = Engine::new(cfg);
    let mut states = Vec::with_capacity(sim.ahrs.len());
    let mut covs = Vec::with_capacity(sim.ahrs.len());
    let mut ti = 0;
    for a in &sim.ahrs {
        while ti < sim.tracker.len() && sim.tracker[ti].t <= a.t {
            let _ = engine.on_tracker(sim.tracker[ti]);
            ti += 1;
        }
        let st = engine.on_ahrs(*a).expect("simulated samples are valid");
        states.push(st);
        covs.push(engine.reflector_covariance());
    }
    (states, covs, engine)
}

/// The same through the library's stream merge (what replay uses).
pub fn run_merged(cfg: EngineConfig, sim: &Simulation) -> (Vec<FusedState>, Engine) {
    let mut engine = Engine::new(cfg);
    let mut out = Vec::with_capacity(sim.ahrs.len());
    fuse_streams::<(), _>(
        &mut engine,
        sim.ahrs.iter().map(|a| Ok(*a)),
        sim.tracker.iter().map(|r| Ok(*r)),
        |st| {
            out.push(*st);
            Ok(())
        },
    )
    .unwrap();
    (out, engine)
}

/// Dead reckoning over AHRS samples `i0..=i1` from a given accelerometer
/// centre position (n) and velocity (g), removing a given bias; returns the
/// reflector position at `i1`. Uses the measured attitude as it is.
pub fn dead_reckon(
    s: &Scenario,
    sim: &Simulation,
    i0: usize,
    i1: usize,
    p_acc: Vector3<f64>,
    v_g: Vector3<f64>,
    bias: Vector3<f64>,
) -> Vector3<f64> {
    let earth = s.earth();
    let f_g = |i: usize| {
        let c = sim.ahrs[i].attitude.c_b_g();
        c * (sim.ahrs[i].f_b - bias)
    };
    let mut nav = NavState { p_n: p_acc, v_g };
    for k in i0..i1 {
        let h = sim.ahrs[k + 1].t.secs_since(sim.ahrs[k].t);
        let poly = if k == 0 {
            ForcePolynomial::linear(f_g(k), f_g(k + 1), h)
        } else {
            let hp = sim.ahrs[k].t.secs_since(sim.ahrs[k - 1].t);
            ForcePolynomial::quadratic(f_g(k - 1), hp, f_g(k), f_g(k + 1), h)
        };
        advance(&earth, &s.c_g_n, &mut nav, &poly, 0.0, h);
    }
    nav.p_n + s.c_g_n * sim.ahrs[i1].attitude.c_b_g() * s.lever_arm_b
}

/// Index of the last AHRS sample before time `t_s`.
pub fn last_before(sim: &Simulation, t_s: f64) -> usize {
    sim.truth
        .iter()
        .position(|t| t.t_s >= t_s)
        .unwrap_or(sim.truth.len())
        - 1
}

pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

pub fn percentile(mut v: Vec<f64>, p: f64) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    let i = ((v.len() - 1) as f64 * p).round() as usize;
    v[i]
}

pub fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (mut s, mut n) = (0.0, 0usize);
    for x in v {
        s += x * x;
        n += 1;
    }
    (s / n as f64).sqrt()
}

/// The one session directory a daemon recorded into under `[record] dir`
/// = `base` (each start makes a new one, docs/daemon.md "Recording").
pub fn recording_session(base: &Path) -> PathBuf {
    let dirs: Vec<PathBuf> = std::fs::read_dir(base)
        .unwrap_or_else(|e| panic!("{}: {e}", base.display()))
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.is_dir())
        .collect();
    assert_eq!(dirs.len(), 1, "one session in {}: {dirs:?}", base.display());
    dirs.into_iter().next().unwrap()
}

/// Runs the real `trackfuse` binary with `args`.
pub fn trackfuse(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .args(args)
        .output()
        .expect("the binary runs")
}

/// A fresh scratch directory unique to one test and one run.
pub fn scratch(name: &str) -> Scratch {
    let dir = std::env::temp_dir().join(format!("trackfuse-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    Scratch(dir)
}

/// A test's scratch directory, removed when the test passes and kept when it
/// fails (the path is printed), so a full run leaves nothing behind in the
/// temporary directory but what a failure needs looking at.
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("test files kept in {}", self.0.display());
        } else {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}
