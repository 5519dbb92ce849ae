//! Fusion on what a real installation has and its config does not state
//! (`sim::scenario::Imperfections`): an unknown tracker latency of either
//! sign, an AHRS heading that wanders and steps, vibration far above the
//! configured accelerometer noise, accelerometer scale and axis errors.
//! Each test prints what it measures (run with --nocapture).

mod support;

use support::*;
use trackfuse::core::engine::{Engine, EngineConfig, Mode};
use trackfuse::sim::scenario::{Imperfections, Scenario, Simulation};

/// What one run of the engine over a simulation measured.
#[derive(Debug, Clone, Default)]
pub struct Eval {
    /// Per occlusion: its length, the horizontal error at its end, the
    /// claimed horizontal sigma there, the AHRS rows after its end that
    /// were still dead-reckoned although fixes were coming (and the
    /// fixes those rows span).
    pub windows: Vec<Window>,
    /// RMS 3-D error of tracker-mode rows after `settle_s`, m.
    pub tracker_rms: f64,
    /// The time offset estimate (s) at each second, with its sigma.
    pub offsets: Vec<(f64, f64, f64)>,
    pub stats: trackfuse::core::engine::EngineStats,
    pub estimates: Option<trackfuse::core::engine::Estimates>,
}

#[derive(Debug, Clone, Copy, Default)]
pub struct Window {
    pub start_s: f64,
    pub duration: f64,
    pub error: f64,
    pub sigma: f64,
    pub late_rows: usize,
    pub late_fixes: usize,
}

/// Runs `cfg` over `sim`; truth is taken on the AHRS's time line (its
/// latency is what no tracker can see).
pub fn evaluate(s: &Scenario, sim: &Simulation, cfg: EngineConfig, settle_s: f64) -> Eval {
    let mut e = Engine::new(cfg);
    let ahrs_lag = s.imperfections.ahrs_latency_s;
    let truth = |t: f64| s.truth_at(t - ahrs_lag);
    let mut out = Vec::with_capacity(sim.ahrs.len());
    let mut offsets = Vec::new();
    let mut next_second = 1.0;
    let mut ti = 0;
    for a in &sim.ahrs {
        while ti < sim.tracker.len() && sim.tracker[ti].t <= a.t {
            let _ = e.on_tracker(sim.tracker[ti]);
            ti += 1;
        }
        let st = e.on_ahrs(*a).expect("simulated samples are valid");
        let t = a.t.as_secs_f64();
        if t >= next_second {
            if let Some(x) = e.estimates() {
                offsets.push((t, x.time_offset_s, x.time_offset_sigma_s));
            }
            next_second += 1.0;
        }
        out.push(st);
    }
    let mut sq = 0.0;
    let mut n = 0usize;
    for (o, a) in out.iter().zip(&sim.ahrs) {
        let t = a.t.as_secs_f64();
        if t > settle_s && o.mode == Mode::Tracker {
            sq += (o.position - truth(t).reflector_n).norm_squared();
            n += 1;
        }
    }
    let fix_times: Vec<f64> = sim
        .tracker
        .iter()
        .filter(|r| r.position.is_some())
        .map(|r| r.t.as_secs_f64())
        .collect();
    let mut windows = Vec::new();
    for o in &s.occlusions {
        let i1 = last_before(sim, o.end_s);
        let end = &out[i1];
        let t_end = sim.ahrs[i1].t.as_secs_f64();
        let err = (end.position - truth(t_end).reflector_n).xy().norm();
        // Rows after the beam is back that are still not in tracker mode.
        let mut late_rows = 0;
        let mut last_late = o.end_s;
        for (st, a) in out.iter().zip(&sim.ahrs).skip(i1 + 1) {
            if st.mode == Mode::Tracker {
                break;
            }
            late_rows += 1;
            last_late = a.t.as_secs_f64();
        }
        let late_fixes = fix_times
            .iter()
            .filter(|&&t| t >= o.end_s && t <= last_late)
            .count();
        windows.push(Window {
            start_s: o.start_s,
            duration: o.end_s - o.start_s,
            error: err,
            sigma: end.sigma_horizontal(),
            late_rows,
            late_fixes,
        });
    }
    Eval {
        windows,
        tracker_rms: (sq / n.max(1) as f64).sqrt(),
        offsets,
        stats: e.stats(),
        estimates: e.estimates(),
    }
}

/// The agv scenario with the given imperfections.
pub fn agv_with(seed: u64, imperfections: Imperfections) -> Scenario {
    let mut s = Scenario::by_name("installation", seed).unwrap();
    s.imperfections = imperfections;
    s
}

#[test]
fn explore() {
    let lat: f64 = std::env::var("LAT")
        .map(|x| x.parse().unwrap())
        .unwrap_or(0.0);
    let alat: f64 = std::env::var("ALAT")
        .map(|x| x.parse().unwrap())
        .unwrap_or(0.0);
    let which = std::env::var("IMP").unwrap_or("none".into());
    for seed in 1..=std::env::var("SEEDS")
        .map(|x| x.parse().unwrap())
        .unwrap_or(3u64)
    {
        let mut imp = match which.as_str() {
            "inst" => Imperfections::installation(),
            _ => Imperfections::none(),
        };
        if std::env::var("LAT").is_ok() {
            imp.tracker_latency_s = lat * 1e-3;
        }
        imp.ahrs_latency_s = alat * 1e-3;
        if let Ok(h) = std::env::var("HEAD") {
            imp.heading_wander_deg = h.parse().unwrap();
            if h == "0" {
                imp.heading_steps.clear();
            }
        }
        if let Ok(f) = std::env::var("NOISEX") {
            imp.accel_noise_factor = f.parse().unwrap();
        }
        if let Ok(f) = std::env::var("VIB") {
            imp.vibration_mg = f.parse().unwrap();
        }
        let s = agv_with(seed, imp);
        let sim = s.run();
        let mut cfg = engine_config(&s);
        if std::env::var_os("EST").is_some() {
            cfg.time_offset = trackfuse::config::TrackerConfig::default().time_offset_model(0.0);
        }
        if std::env::var_os("FREEZE").is_some() {
            cfg.time_offset =
                trackfuse::core::filter::TimeOffsetModel::frozen(lat * 1e-3 - alat * 1e-3);
        }
        if std::env::var_os("NOEST").is_some() {
            cfg.estimate_accel_noise = false;
        }
        if let Ok(h) = std::env::var("HPRIOR") {
            cfg.noise.heading_sigma = h.parse::<f64>().unwrap().to_radians();
        }
        let ev = evaluate(&s, &sim, cfg, 20.0);
        let truth_tau = (lat - alat) * 1e-3;
        let at = |t: f64| {
            ev.offsets
                .iter()
                .find(|o| o.0 >= t)
                .map(|o| (o.1 - truth_tau) * 1e3)
                .unwrap_or(f64::NAN)
        };
        let errs: Vec<String> = ev
            .windows
            .iter()
            .map(|w| {
                format!(
                    "{:.1}s:{:.1}/{:.1}mm{}",
                    w.duration,
                    w.error * 1e3,
                    w.sigma * 1e3,
                    if w.late_fixes > 0 {
                        format!(" late{}", w.late_fixes)
                    } else {
                        String::new()
                    }
                )
            })
            .collect();
        let med = median(ev.windows.iter().map(|w| w.error).collect());
        let cover = ev
            .windows
            .iter()
            .filter(|w| w.error <= 2.0 * w.sigma)
            .count();
        let x = ev.estimates.unwrap();
        println!(
            "seed {seed}: trk rms {:.1} um | tau err 25s {:+.2} 60s {:+.2} 330s {:+.2} ms | DR median {:.2} mm cover {}/{} | heading est {:.3} deg k {:.2} | {}",
            ev.tracker_rms * 1e6,
            at(25.0),
            at(60.0),
            at(329.0),
            med * 1e3,
            cover,
            ev.windows.len(),
            x.heading_error_rad.to_degrees(),
            x.accel_noise_density / x.accel_noise_configured,
            errs.join(" ")
        );
        println!(
            "   stats resets {} run {} rejected {}",
            ev.stats.resets, ev.stats.run_resets, ev.stats.fixes_rejected
        );
    }
}
