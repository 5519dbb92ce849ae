//! Accuracy targets of the navigation core, on simulated data with known
//! truth. Each test prints the figures it measures (run with --nocapture).

#[path = "accuracy/smoothing.rs"]
mod smoothing;
mod support;

use nalgebra::Vector3;
use support::*;
use trackfuse::sim::scenario::{Occlusion, OcclusionKind, Scenario, SensorSpec};
use trackfuse_core::fused::Mode;

/// Noiseless, 20 m/s curves, 40 s of dead reckoning after 10 s at rest: the
/// end position matches the exact solution to better than 1 mm.
#[test]
fn noiseless_40_s_dead_reckoning_at_20_mps_within_1_mm() {
    let s = Scenario::by_name("curves", 1).unwrap();
    let sim = s.run();
    let speed = sim.truth.iter().map(|t| t.v_g.norm()).fold(0.0, f64::max);
    assert!(speed > 19.0, "the scenario reaches {speed} m/s");
    let (out, _) = run_merged(engine_config(&s), &sim);
    let end = out.last().unwrap();
    assert_eq!(end.mode, Mode::DeadReckoning);
    let dr_s = (end.since_fix_ns.unwrap() as f64) * 1e-9;
    assert!(dr_s > 39.9, "dead reckoning for {dr_s} s");
    let err = (end.position - sim.truth.last().unwrap().reflector_n).norm();
    println!(
        "noiseless curves: {dr_s:.2} s of dead reckoning at up to {speed:.1} m/s, end error {:.4} mm",
        err * 1e3
    );
    assert!(err < 1e-3, "end error {err} m");

    // The same without Earth rate in the mechanization is off by metres.
    let mut cfg = engine_config(&s);
    cfg.earth.omega_ie = Vector3::zeros();
    let (out, _) = run_merged(cfg, &sim);
    let err_no_earth_rate =
        (out.last().unwrap().position - sim.truth.last().unwrap().reflector_n).norm();
    println!("ignoring Earth rate: end error {err_no_earth_rate:.2} m");
    assert!(err_no_earth_rate > 1.0);
}

/// Uneven sample spacing and dropped samples keep the noiseless solution
/// within the same millimetre.
#[test]
fn uneven_spacing_and_dropped_samples() {
    let mut s = Scenario::by_name("curves", 2).unwrap();
    s.sensors.ahrs_jitter = 0.3;
    s.sensors.ahrs_drop_probability = 0.02;
    let sim = s.run();
    let gaps = sim
        .ahrs
        .windows(2)
        .filter(|w| w[1].t.secs_since(w[0].t) > 0.0075)
        .count();
    assert!(gaps > 100, "{gaps} dropped samples");
    let (out, _) = run_merged(engine_config(&s), &sim);
    let err = (out.last().unwrap().position - sim.truth.last().unwrap().reflector_n).norm();
    println!(
        "30 % jitter, {gaps} dropped samples: end error {:.4} mm",
        err * 1e3
    );
    assert!(err < 1e-3, "end error {err} m");
}

/// With the beam visible (tracker 100 Hz, AHRS 200 Hz) the output's RMS
/// error at every AHRS sample is within twice the tracker's own noise.
#[test]
fn beam_visible_rms_within_twice_the_tracker_noise() {
    let s = Scenario::by_name("visible", 3).unwrap();
    let sim = s.run();
    let (out, engine) = run_merged(engine_config(&s), &sim);
    let tracker_rms = rms(sim.tracker.iter().filter_map(|r| {
        let z = r.position?;
        Some((z - s.truth_at(r.t.as_secs_f64()).reflector_n).norm())
    }));
    // Skip the first second (the filter's velocity is converging).
    let fused: Vec<f64> = out
        .iter()
        .zip(&sim.truth)
        .filter(|(o, t)| t.t_s > 1.0 && o.mode == Mode::Tracker)
        .map(|(o, t)| (o.position - t.reflector_n).norm())
        .collect();
    let n_after = sim.truth.iter().filter(|t| t.t_s > 1.0).count();
    assert_eq!(
        fused.len(),
        n_after,
        "every sample after the first second is in tracker mode"
    );
    let fused_rms = rms(fused.into_iter());
    println!(
        "beam visible: tracker RMS {:.1} um, fused RMS {:.1} um (ratio {:.2}); {:?}",
        tracker_rms * 1e6,
        fused_rms * 1e6,
        fused_rms / tracker_rms,
        engine.stats()
    );
    assert!(fused_rms <= 2.0 * tracker_rms);
    // The velocity (what dead reckoning starts from) is estimated, not
    // differenced: millimetres per second at most.
    let v_rms = rms(out
        .iter()
        .zip(&sim.truth)
        .filter(|(_, t)| t.t_s > 1.0)
        .map(|(o, t)| (o.velocity - t.reflector_v_n).norm()));
    println!("beam visible: velocity RMS {:.2} mm/s", v_rms * 1e3);
    assert!(v_rms < 5e-3, "velocity RMS {v_rms}");
    assert_eq!(engine.stats().fixes_rejected, 0, "no good fix is rejected");
}

struct WindowResult {
    duration: f64,
    ours: f64,
    oracle: f64,
    plain: f64,
    nees: f64,
}

fn occlusion_windows(s: &Scenario) -> Vec<WindowResult> {
    let sim = s.run();
    let (out, covs, _) = run_engine(engine_config(s), &sim);
    let mut results = Vec::new();
    for o in &s.occlusions {
        let i0 = last_before(&sim, o.start_s);
        let i1 = last_before(&sim, o.end_s);
        let truth_end = sim.truth[i1].reflector_n;
        assert_eq!(out[i1].mode, Mode::DeadReckoning);
        let e = (out[i1].position - truth_end).xy();
        // Oracle: true bias, true velocity and position at occlusion start.
        let t0 = &sim.truth[i0];
        let oracle = (dead_reckon(s, &sim, i0, i1, t0.acc_n, t0.v_g, sim.bias_b) - truth_end)
            .xy()
            .norm();
        // The paper's plain switch: velocity by differencing the last two
        // fixes, no bias or tilt correction.
        let fixes: Vec<_> = sim
            .tracker
            .iter()
            .filter(|r| r.position.is_some() && r.t <= sim.ahrs[i0].t)
            .rev()
            .take(2)
            .collect();
        let (z1, z0) = (fixes[0].position.unwrap(), fixes[1].position.unwrap());
        let v_n = (z1 - z0) / fixes[0].t.secs_since(fixes[1].t);
        let p_acc = z1 - s.c_g_n * sim.ahrs[i0].attitude.c_b_g() * s.lever_arm_b;
        let plain = (dead_reckon(
            s,
            &sim,
            i0,
            i1,
            p_acc,
            s.c_g_n.transpose() * v_n,
            Vector3::zeros(),
        ) - truth_end)
            .xy()
            .norm();
        let p = covs[i1].unwrap().fixed_view::<2, 2>(0, 0).into_owned();
        let nees = (e.transpose() * p.try_inverse().unwrap() * e)[(0, 0)];
        results.push(WindowResult {
            duration: o.end_s - o.start_s,
            ours: e.norm(),
            oracle,
            plain,
            nees,
        });
    }
    results
}

/// Realistic AGV (1.5 m/s, 2 mg bias, 0.03 deg tilt wander, 100 ug/sqrt(Hz)):
/// the dead-reckoning error at the end of 0.5-8 s occlusions is no larger
/// than an oracle's that knows the true bias and velocity (median over
/// windows), at least 10x better than the paper's plain switch, and the
/// claimed covariance is consistent with the error (NEES near 1).
#[test]
fn dead_reckoning_beats_the_oracle_and_the_plain_switch() {
    let mut all = Vec::new();
    for seed in 1..=6 {
        let s = Scenario::by_name("agv", seed).unwrap();
        all.extend(occlusion_windows(&s));
    }
    let ours = median(all.iter().map(|w| w.ours).collect());
    let oracle = median(all.iter().map(|w| w.oracle).collect());
    let plain = median(all.iter().map(|w| w.plain).collect());
    // NEES of a 2-D error, divided by its 2 degrees of freedom.
    let nees = all.iter().map(|w| w.nees).sum::<f64>() / all.len() as f64 / 2.0;
    println!(
        "{} occlusions of 0.5-8 s: median end error ours {:.2} mm, oracle {:.2} mm, plain switch {:.1} mm ({:.0}x ours); NEES/dof {:.2}",
        all.len(),
        ours * 1e3,
        oracle * 1e3,
        plain * 1e3,
        plain / ours,
        nees
    );
    for d in [0.5, 1.0, 2.0, 4.0, 8.0] {
        let sel: Vec<&WindowResult> = all
            .iter()
            .filter(|w| (w.duration - d).abs() < 1e-9)
            .collect();
        if !sel.is_empty() {
            println!(
                "  {d} s: ours {:.2} mm, oracle {:.2} mm, plain {:.1} mm",
                median(sel.iter().map(|w| w.ours).collect()) * 1e3,
                median(sel.iter().map(|w| w.oracle).collect()) * 1e3,
                median(sel.iter().map(|w| w.plain).collect()) * 1e3
            );
        }
    }
    assert!(ours <= oracle, "ours {ours} oracle {oracle}");
    assert!(plain >= 10.0 * ours, "plain {plain} ours {ours}");
    assert!((0.6..=1.6).contains(&nees), "NEES/dof {nees}");
}

/// A fix 50 mm off is rejected and counted, not followed.
#[test]
fn outliers_are_rejected_and_counted() {
    let s = Scenario::by_name("outliers", 4).unwrap();
    let n_outliers = s.sensors.outliers.len() as u64;
    let sim = s.run();
    let (out, engine) = run_merged(engine_config(&s), &sim);
    let worst = out
        .iter()
        .zip(&sim.truth)
        .filter(|(o, t)| t.t_s > 1.0 && o.mode != Mode::Invalid)
        .map(|(o, t)| (o.position - t.reflector_n).norm())
        .fold(0.0, f64::max);
    println!(
        "{n_outliers} outliers of 50 mm: {:?}; worst error {:.3} mm",
        engine.stats(),
        worst * 1e3
    );
    assert_eq!(engine.stats().fixes_rejected, n_outliers);
    assert!(worst < 1e-3, "worst error {worst}");
    assert!(
        out.iter()
            .all(|o| o.reacquired_jump_m.is_none() || o.t.as_secs_f64() < 1.0)
    );
}

/// A reflector that really moved (a persistent offset) is followed after
/// `fusion.reject_reset_s`, reported as a jump.
#[test]
fn a_persistent_offset_resets_the_position() {
    let mut s = Scenario::by_name("visible", 5).unwrap();
    // From 20 s on every fix is 50 mm off.
    s.sensors.outliers = (0..4000)
        .map(|i| (20.0 + i as f64 * 0.01, Vector3::new(0.05, 0.0, 0.0)))
        .collect();
    let sim = s.run();
    let (out, engine) = run_merged(engine_config(&s), &sim);
    let stats = engine.stats();
    assert_eq!(stats.resets, 1, "{stats:?}");
    let jump = out
        .iter()
        .find_map(|o| o.reacquired_jump_m.filter(|_| o.t.as_secs_f64() > 10.0))
        .unwrap();
    assert!((jump - 0.05).abs() < 0.01, "jump {jump}");
    let end = out.last().unwrap();
    let offset = (end.position - sim.truth.last().unwrap().reflector_n).x;
    assert!((offset - 0.05).abs() < 1e-3 && end.mode == Mode::Tracker);
}

/// Beyond `max_dead_reckoning_s` the output is invalid (zero position,
/// infinite sigma); the next fix brings it back and reports the jump.
#[test]
fn long_occlusion_turns_invalid_and_recovers() {
    let mut s = Scenario::by_name("visible", 6).unwrap();
    s.occlusions = vec![Occlusion {
        start_s: 20.0,
        end_s: 32.0,
        kind: OcclusionKind::Silent,
    }];
    let sim = s.run();
    let (out, engine) = run_merged(engine_config(&s), &sim);
    for (o, t) in out.iter().zip(&sim.truth) {
        let tt = t.t_s;
        if tt > 20.06 && tt < 29.98 {
            assert_eq!(o.mode, Mode::DeadReckoning, "t={tt}");
        } else if tt > 29.995 && tt < 32.0 {
            assert_eq!(o.mode, Mode::Invalid, "t={tt}");
            assert_eq!(o.position, Vector3::zeros());
            assert!(o.sigma.iter().all(|x| x.is_infinite()));
        } else if tt > 32.01 {
            assert_eq!(o.mode, Mode::Tracker, "t={tt}");
        }
    }
    let back = out
        .iter()
        .find(|o| o.t.as_secs_f64() > 32.0 && o.reacquired_jump_m.is_some())
        .unwrap();
    println!(
        "after 12 s without fixes: reacquired with a jump of {:.3} m; {:?}",
        back.reacquired_jump_m.unwrap(),
        engine.stats()
    );
    assert!(back.t.as_secs_f64() < 32.011);
}

/// A fix that arrives between AHRS samples is carried forward to the
/// sample's time by the inertial solution, not held.
#[test]
fn an_older_fix_is_carried_to_the_sample_time() {
    let mut s = Scenario::by_name("visible", 7).unwrap();
    s.sensors = SensorSpec {
        tracker_rate_hz: 50.0,
        tracker_phase_s: 0.0037,
        ..SensorSpec::noiseless()
    };
    let sim = s.run();
    let (out, _) = run_merged(engine_config(&s), &sim);
    // Moving at more than 1 m/s, a fix held for up to 20 ms would be 20 mm
    // off; carried, it stays within micrometres.
    let worst = out
        .iter()
        .zip(&sim.truth)
        .filter(|(_, t)| t.t_s > 2.0 && t.v_g.norm() > 1.0)
        .map(|(o, t)| (o.position - t.reflector_n).norm())
        .fold(0.0, f64::max);
    println!("fix carried up to 20 ms: worst error {:.2} um", worst * 1e6);
    assert!(worst < 20e-6, "worst {worst}");
}

/// The lever arm matters and is applied: ignoring it in the engine makes
/// dead reckoning in a turning vehicle far worse.
#[test]
fn lever_arm_is_applied() {
    let mut s = Scenario::by_name("agv", 8).unwrap();
    s.sensors = SensorSpec::noiseless();
    let sim = s.run();
    let (with, _) = run_merged(engine_config(&s), &sim);
    let mut cfg = engine_config(&s);
    cfg.lever_arm_b = Vector3::zeros();
    let (without, _) = run_merged(cfg, &sim);
    let worst = |out: &[trackfuse_core::fused::FusedState]| {
        out.iter()
            .zip(&sim.truth)
            .filter(|(o, t)| t.t_s > 5.0 && o.mode != Mode::Invalid)
            .map(|(o, t)| (o.position - t.reflector_n).norm())
            .fold(0.0, f64::max)
    };
    let (a, b) = (worst(&with), worst(&without));
    println!(
        "noiseless AGV, lever arm 0.94 m: worst error {:.3} mm with it, {:.1} mm without",
        a * 1e3,
        b * 1e3
    );
    assert!(a < 1e-3 && b > 10.0 * a);
}

/// The engine and the rewinding engine on simulated drives: properties of
/// the pure core (`trackfuse-core`) that need the simulator's data, which
/// lives in the `trackfuse` crate above it.
mod engine_on_simulation {

    use std::path::Path;

    use trackfuse::sim::scenario::Scenario;
    use trackfuse_core::engine::{Engine, EngineConfig};
    use trackfuse_core::fused::FusedState;
    use trackfuse_core::rewind::RewindingEngine;
    use trackfuse_core::samples::{AhrsSample, TrackerReport};
    use trackfuse_core::time::Timestamp;

    fn config(s: &Scenario) -> EngineConfig {
        let text = s.config_toml();
        trackfuse::config::parse(&text, Path::new("scenario.toml"))
            .unwrap()
            .engine_config()
    }

    /// In-order fusion of a simulation (reports queued before the first
    /// sample after them): the reference.
    fn in_order(
        cfg: &EngineConfig,
        ahrs: &[AhrsSample],
        fixes: &[TrackerReport],
    ) -> Vec<FusedState> {
        let mut e = Engine::new(cfg.clone());
        let mut k = 0;
        let mut out = Vec::new();
        for a in ahrs {
            while k < fixes.len() && fixes[k].t <= a.t {
                let _ = e.on_tracker(fixes[k]);
                k += 1;
            }
            out.push(e.on_ahrs(*a).unwrap());
        }
        out
    }

    #[test]
    fn late_fixes_give_exactly_the_in_order_result() {
        let mut s = Scenario::by_name("demo", 3).unwrap();
        s.duration_s = 20.0;
        let sim = s.run();
        let cfg = config(&s);

        // Every fix arrives 12 ms after its time, after two or three later
        // samples at 200 Hz: every one is applied by rewinding.
        let delay = 12_000_000;
        let mut r = RewindingEngine::new(Engine::new(cfg.clone()));
        let mut k = 0;
        for a in &sim.ahrs {
            while k < sim.tracker.len() && sim.tracker[k].t.0 + delay <= a.t.0 {
                let _ = r.on_tracker(sim.tracker[k]);
                k += 1;
            }
            r.on_ahrs(*a).unwrap();
        }
        for f in &sim.tracker[k..] {
            let _ = r.on_tracker(*f);
        }
        assert!(r.stats().rewinds > 1000, "{:?}", r.stats());
        assert_eq!(r.stats().beyond_history, 0);

        // In order, every fix queued before the first sample after it.
        let mut reference = Engine::new(cfg);
        let mut k = 0;
        for a in &sim.ahrs {
            while k < sim.tracker.len() && sim.tracker[k].t <= a.t {
                let _ = reference.on_tracker(sim.tracker[k]);
                k += 1;
            }
            reference.on_ahrs(*a).unwrap();
        }
        for f in &sim.tracker[k..] {
            let _ = reference.on_tracker(*f);
        }
        // Same state, bit for bit: the same output at the next sample and
        // the same counters.
        let tail = *sim.ahrs.last().unwrap();
        let next = AhrsSample {
            t: Timestamp(tail.t.0 + 5_000_000),
            ..tail
        };
        let mut live = r.engine().clone();
        assert_eq!(live.on_ahrs(next), reference.on_ahrs(next));
        assert_eq!(live.stats(), reference.stats());
        assert!(live.stats().fixes_accepted > 1000);
    }

    #[test]
    fn a_rewind_reproduces_the_in_order_state_bit_for_bit() {
        let mut s = Scenario::by_name("demo", 4).unwrap();
        s.duration_s = 6.0;
        let sim = s.run();
        let cfg = config(&s);
        // Fuse everything in order except one fix, which arrives late;
        // after it, fusing one more sample must give the same state as the
        // in-order engine does at that sample.
        let late_index = sim.tracker.len() / 2;
        let late = sim.tracker[late_index];
        let reference = in_order(&cfg, &sim.ahrs, &sim.tracker);
        let mut r = RewindingEngine::new(Engine::new(cfg.clone()));
        let mut k = 0;
        // The sample index at which the late fix finally arrives: 5 samples
        // after its own time.
        let first_after = sim.ahrs.iter().position(|a| a.t > late.t).unwrap();
        let arrive_before = first_after + 5;
        let mut outputs = Vec::new();
        for (i, a) in sim.ahrs.iter().enumerate() {
            if i == arrive_before {
                let replayed = r.on_tracker(late).unwrap().expect("a rewind");
                assert_eq!(replayed, reference[i - 1]);
            }
            while k < sim.tracker.len() && sim.tracker[k].t <= a.t {
                if k != late_index {
                    let _ = r.on_tracker(sim.tracker[k]);
                }
                k += 1;
            }
            outputs.push(r.on_ahrs(*a).unwrap());
        }
        for i in arrive_before..sim.ahrs.len() {
            assert_eq!(outputs[i], reference[i], "sample {i}");
        }
        // Before the rewind the live output differs (the fix was missing).
        assert!((first_after..arrive_before).any(|i| outputs[i] != reference[i]));
        assert_eq!(r.stats().rewinds, 1);
        assert_eq!(r.stats().replayed_samples, 5);
    }

    #[test]
    fn innovations_of_an_honest_filter_follow_chi_square_3() {
        let mut s = Scenario::by_name("visible", 5).unwrap();
        s.duration_s = 20.0;
        let sim = s.run();
        let cfg = trackfuse::config::parse(&s.config_toml(), Path::new("s.toml"))
            .unwrap()
            .engine_config();
        let mut e = Engine::new(cfg);
        let mut k = 0;
        for a in &sim.ahrs {
            while k < sim.tracker.len() && sim.tracker[k].t <= a.t {
                let _ = e.on_tracker(sim.tracker[k]);
                k += 1;
            }
            e.on_ahrs(*a).unwrap();
        }
        let st = e.stats();
        let i = st.innovations;
        // Every accepted fix but the first (which initialises) went
        // through the gate.
        assert_eq!(i.count, st.fixes_accepted - 1 - st.resets, "{st:?}");
        assert!(i.count > 1500, "{st:?}");
        let mean = i.sum() / i.count as f64;
        let below_median = i.le[2] as f64 / i.count as f64;
        let below_95 = i.le[5] as f64 / i.count as f64;
        println!(
            "NIS of {} fixes: mean {mean:.2}, {:.1} % at or below the median, {:.1} % at or below the 95th percentile",
            i.count,
            below_median * 100.0,
            below_95 * 100.0
        );
        // Chi-square with 3 degrees of freedom: mean 3, median 2.37.
        assert!((2.0..4.5).contains(&mean), "mean NIS {mean}, {i:?}");
        assert!((0.35..0.7).contains(&below_median), "{below_median}, {i:?}");
        assert!(below_95 > 0.85, "{below_95}, {i:?}");
    }
}
