//! Fusion on what a real installation has and its config does not state
//! (`sim::scenario::Imperfections`): an unknown tracker latency of either
//! sign, an AHRS heading that wanders and steps, vibration far above the
//! configured accelerometer noise, accelerometer scale and axis errors.
//! Each test prints what it measures (run with --nocapture).

mod support;

use support::*;
use trackfuse::sim::scenario::{Imperfections, Scenario, Simulation};
use trackfuse_core::engine::{Engine, EngineConfig, EngineStats, Estimates};
use trackfuse_core::fused::Mode;
use trackfuse_core::time_offset::TimeOffsetModel;

/// What one run of the engine over a simulation measured.
#[derive(Debug, Clone)]
struct Eval {
    windows: Vec<Window>,
    /// RMS 3-D error of the tracker-mode rows after `settle_s`, m.
    tracker_rms: f64,
    /// The time offset estimate at each second: (t, offset, sigma), s.
    offsets: Vec<(f64, f64, f64)>,
    /// The estimates at each second.
    estimates: Vec<(f64, Estimates)>,
    stats: EngineStats,
}

/// One occlusion: its length, the horizontal error and the claimed sigma
/// at its end, and the fixes after it that came while the output was not
/// yet back in tracker mode.
#[derive(Debug, Clone, Copy)]
struct Window {
    duration: f64,
    error: f64,
    sigma: f64,
    late_fixes: usize,
}

/// Runs `cfg` over `sim`. Truth is taken on the AHRS's time line: its own
/// latency is what no tracker can show (docs/fusion.md, "Time offset").
fn evaluate(s: &Scenario, sim: &Simulation, cfg: EngineConfig, settle_s: f64) -> Eval {
    let mut e = Engine::new(cfg);
    let ahrs_lag = s.imperfections.ahrs_latency_s;
    let truth = |t: f64| s.truth_at(t - ahrs_lag);
    let mut out = Vec::with_capacity(sim.ahrs.len());
    let mut offsets = Vec::new();
    let mut estimates = Vec::new();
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
                estimates.push((t, x));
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
    let windows = s
        .occlusions
        .iter()
        .map(|o| {
            let i1 = last_before(sim, o.end_s);
            let end = &out[i1];
            let t_end = sim.ahrs[i1].t.as_secs_f64();
            let mut last_late = None;
            for (st, a) in out.iter().zip(&sim.ahrs).skip(i1 + 1) {
                if st.mode == Mode::Tracker {
                    break;
                }
                last_late = Some(a.t.as_secs_f64());
            }
            let late_fixes = last_late.map_or(0, |last| {
                fix_times
                    .iter()
                    .filter(|&&t| t >= o.end_s && t <= last)
                    .count()
            });
            Window {
                duration: o.end_s - o.start_s,
                error: (end.position - truth(t_end).reflector_n).xy().norm(),
                sigma: end.sigma_horizontal(),
                late_fixes,
            }
        })
        .collect();
    Eval {
        windows,
        tracker_rms: (sq / n.max(1) as f64).sqrt(),
        offsets,
        estimates,
        stats: e.stats(),
    }
}

/// The agv scenario (330 s, ten occlusions of 0.5-8 s, stops) with the
/// given imperfections and the config a user would write for it: the
/// datasheet noise, the defaults for what the datasheet does not state.
fn agv_with(seed: u64, imperfections: Imperfections) -> Scenario {
    let mut s = Scenario::by_name("installation", seed).unwrap();
    s.imperfections = imperfections;
    s
}

/// The config of `s` with the time offset estimated from the default prior
/// (0 +- 10 ms), whatever the scenario's latency.
fn estimating(s: &Scenario) -> EngineConfig {
    let mut cfg = engine_config(s);
    cfg.time_offset = trackfuse::config::TrackerConfig::default().time_offset_model(0.0);
    cfg
}

fn offset_at(ev: &Eval, t: f64) -> (f64, f64) {
    ev.offsets
        .iter()
        .find(|o| o.0 >= t)
        .map(|o| (o.1, o.2))
        .expect("an estimate by then")
}

fn median_window_error(ev: &Eval) -> f64 {
    median(ev.windows.iter().map(|w| w.error).collect())
}

/// What no estimator can avoid in an occlusion: the AHRS heading error's
/// change inside it, which nothing observes, integrated over the true
/// acceleration it turns (and on the lever arm at its end), horizontal, m.
/// The best a filter can do is hold the heading error it had at the start.
fn unobservable_heading_drift(sim: &Simulation, start_s: f64, end_s: f64) -> f64 {
    let (i0, i1) = (last_before(sim, start_s), last_before(sim, end_s));
    let psi0 = sim.heading_errors[i0];
    let up = nalgebra::Vector3::z();
    let (mut v, mut p) = (nalgebra::Vector3::zeros(), nalgebra::Vector3::zeros());
    for i in i0..i1 {
        let d = sim.truth[i + 1].t_s - sim.truth[i].t_s;
        let a = (sim.truth[i + 1].reflector_v_n - sim.truth[i].reflector_v_n) / d;
        let dpsi = sim.heading_errors[i] - psi0;
        p += v * d;
        v += up.cross(&a) * dpsi * d;
    }
    let lever = sim.truth[i1].reflector_n - sim.truth[i1].acc_n;
    p += up.cross(&lever) * (sim.heading_errors[i1] - psi0);
    p.xy().norm()
}

/// The vehicle of the agv scenario starts moving at 3 s.
const MOTION_STARTS_S: f64 = 3.0;

#[test]
fn an_unknown_latency_of_either_sign_is_found() {
    // (tracker latency, AHRS latency) in ms: the offset is their difference.
    let cases = [
        (0.0, 0.0),
        (4.0, 0.0),
        (8.0, 0.0),
        (16.0, 0.0),
        (20.0, 0.0),
        (0.0, 6.0),
        (2.0, 10.0),
    ];
    let seeds = 1..=2u64;
    let mut normalised = Vec::new();
    let mut after_20 = Vec::new();
    let mut at_end = Vec::new();
    let mut rms_ratio = Vec::new();
    let mut dr_ratio = Vec::new();
    for seed in seeds {
        let mut zero = None;
        for &(tracker_ms, ahrs_ms) in &cases {
            let imp = Imperfections {
                tracker_latency_s: tracker_ms * 1e-3,
                ahrs_latency_s: ahrs_ms * 1e-3,
                ..Imperfections::none()
            };
            let s = agv_with(seed, imp);
            let sim = s.run();
            let truth = (tracker_ms - ahrs_ms) * 1e-3;
            let ev = evaluate(&s, &sim, estimating(&s), 20.0);
            for &(t, o, sigma) in &ev.offsets {
                if t > MOTION_STARTS_S + 10.0 {
                    normalised.push((o - truth) / sigma);
                }
            }
            let (o20, s20) = offset_at(&ev, MOTION_STARTS_S + 20.0);
            let (o_end, s_end) = ev.offsets.last().map(|o| (o.1, o.2)).unwrap();
            after_20.push((o20 - truth).abs());
            at_end.push((o_end - truth).abs());
            let dr = median_window_error(&ev);
            let zero_case = *zero.get_or_insert((ev.tracker_rms, dr));
            rms_ratio.push(ev.tracker_rms / zero_case.0);
            dr_ratio.push(dr / zero_case.1);
            println!(
                "seed {seed}, offset {:+5.1} ms: after 20 s of motion {:+.2} ms (1 sigma {:.2}), at the end {:+.3} ms ({:.3}); tracker-mode RMS {:.0} um, dead-reckoning median {:.1} mm; accelerometer noise in use {:.0} ug/sqrt(Hz)",
                truth * 1e3,
                (o20 - truth) * 1e3,
                s20 * 1e3,
                (o_end - truth) * 1e3,
                s_end * 1e3,
                ev.tracker_rms * 1e6,
                dr * 1e3,
                ev.estimates.last().map_or(0.0, |e| e.1.accel_noise_density) / 9.80665e-6
            );
        }
    }
    let z = rms(normalised.iter().copied());
    println!(
        "offset error after 20 s of motion: median {:.2} ms, max {:.2} ms; after 5 min: median {:.3} ms, max {:.3} ms; normalised error RMS {z:.2}",
        median(after_20.clone()) * 1e3,
        after_20.iter().copied().fold(0.0, f64::max) * 1e3,
        median(at_end.clone()) * 1e3,
        at_end.iter().copied().fold(0.0, f64::max) * 1e3,
    );
    println!(
        "against the zero-offset case with the same config: tracker-mode RMS median {:.2}x (max {:.2}x), dead-reckoning median {:.2}x (max {:.2}x)",
        median(rms_ratio.clone()),
        rms_ratio.iter().copied().fold(0.0, f64::max),
        median(dr_ratio.clone()),
        dr_ratio.iter().copied().fold(0.0, f64::max),
    );
    // The claimed sigma is honest, and five minutes of driving find the
    // offset to a fraction of a millisecond.
    assert!(z < 1.5, "normalised error RMS {z}");
    assert!(median(at_end.clone()) < 0.3e-3, "{at_end:?}");
    assert!(at_end.iter().all(|e| *e < 0.8e-3), "{at_end:?}");
    // An unknown offset costs about what a zero one does with the same
    // config: the estimate, not the offset, sets the error.
    assert!(median(rms_ratio.clone()) <= 1.5, "{rms_ratio:?}");
    assert!(median(dr_ratio.clone()) <= 1.3, "{dr_ratio:?}");
}

#[test]
fn a_frozen_latency_is_held_where_the_config_puts_it() {
    let imp = Imperfections {
        tracker_latency_s: 0.008,
        ..Imperfections::none()
    };
    let s = agv_with(3, imp);
    let sim = s.run();
    let mut cfg = engine_config(&s);
    cfg.time_offset = TimeOffsetModel::frozen(0.008);
    let ev = evaluate(&s, &sim, cfg, 20.0);
    assert!(ev.offsets.iter().all(|o| o.1 == 0.008 && o.2 == 0.0));
    let known = ev.tracker_rms;
    println!(
        "latency 8 ms stated exactly: tracker-mode RMS {:.0} um",
        known * 1e6
    );
    assert!(known < 200e-6, "{known}");
}

#[test]
fn a_wandering_and_stepping_heading_is_followed() {
    let mut ratio = Vec::new();
    let mut late = Vec::new();
    let mut cover = (0, 0);
    let mut early_late = (Vec::new(), Vec::new());
    let mut floors = Vec::new();
    for seed in 1..=6u64 {
        let disturbed = Imperfections {
            heading_wander_deg: 1.0,
            heading_steps: Imperfections::installation().heading_steps,
            ..Imperfections::none()
        };
        let s_d = agv_with(seed, disturbed.clone());
        let sim_d = s_d.run();
        let d = evaluate(&s_d, &sim_d, engine_config(&s_d), 20.0);
        let s_u = agv_with(seed, Imperfections::none());
        let u = evaluate(&s_u, &s_u.run(), engine_config(&s_u), 20.0);
        let (md, mu) = (median_window_error(&d), median_window_error(&u));
        ratio.push(md / mu);
        // The undisturbed error with what the wander inside each
        // occlusion adds, which nothing can observe.
        let floor: Vec<f64> = s_d
            .occlusions
            .iter()
            .zip(&u.windows)
            .map(|(o, w)| {
                let e = unobservable_heading_drift(&sim_d, o.start_s, o.end_s);
                (w.error.powi(2) + e * e).sqrt()
            })
            .collect();
        floors.push(median(floor.clone()) / mu);
        late.extend(d.windows.iter().map(|w| w.late_fixes));
        for w in &d.windows {
            cover.1 += 1;
            if w.error <= 2.0 * w.sigma {
                cover.0 += 1;
            }
        }
        // Later occlusions against the earlier, each as its error over
        // what the undisturbed drive and the wander inside it make: a
        // heading estimate corrupted by an earlier occlusion would show
        // as later occlusions further above it.
        let r: Vec<f64> = d
            .windows
            .iter()
            .zip(&floor)
            .map(|(a, f)| a.error / f.max(1e-4))
            .collect();
        early_late.0.extend_from_slice(&r[..5]);
        early_late.1.extend_from_slice(&r[5..]);
        println!(
            "seed {seed}: dead-reckoning median {:.1} mm disturbed, {:.1} mm undisturbed; fixes not used after reacquisition {:?}; agreeing resets {}; {}",
            md * 1e3,
            mu * 1e3,
            d.windows.iter().map(|w| w.late_fixes).collect::<Vec<_>>(),
            d.stats.run_resets,
            d.windows
                .iter()
                .zip(&u.windows)
                .map(|(a, b)| format!(
                    "{:.1}s {:.1}/{:.1}",
                    a.duration,
                    a.error * 1e3,
                    b.error * 1e3
                ))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    let (early, later) = (median(early_late.0), median(early_late.1));
    println!(
        "heading 1 deg / 30 s with 2 deg steps: dead-reckoning median {:.2}x the undisturbed (max {:.2}x; the unobservable wander inside the occlusions alone makes it {:.2}x); at most {} fixes unused after reacquisition; within 2 sigma {}/{}; later occlusions {:.2}x, earlier {:.2}x that",
        median(ratio.clone()),
        ratio.iter().copied().fold(0.0, f64::max),
        median(floors.clone()),
        late.iter().max().unwrap(),
        cover.0,
        cover.1,
        later,
        early
    );
    // The target is 1.5x the undisturbed, or (where the wander inside the
    // occlusions alone makes more) within 15 % of that floor.
    let floor = median(floors.clone());
    assert!(
        median(ratio.clone()) <= 1.5f64.max(1.15 * floor),
        "{ratio:?} {floors:?}"
    );
    assert!(*late.iter().max().unwrap() <= 3, "{late:?}");
    assert!(
        later <= early.max(1.0) * 1.1,
        "later {later} earlier {early}"
    );
    assert!(cover.0 as f64 >= 0.8 * cover.1 as f64, "{cover:?}");
}

#[test]
fn an_accelerometer_twenty_times_noisier_than_configured_gets_an_honest_sigma() {
    let mut within = (0, 0);
    let mut right = Vec::new();
    for seed in 1..=3u64 {
        let s = agv_with(
            seed,
            Imperfections {
                accel_noise_factor: 20.0,
                ..Imperfections::none()
            },
        );
        let sim = s.run();
        let ev = evaluate(&s, &sim, engine_config(&s), 20.0);
        for w in &ev.windows {
            within.1 += 1;
            if w.error <= 2.0 * w.sigma {
                within.0 += 1;
            }
        }
        let x = ev.estimates.last().unwrap().1;
        let mut cfg = engine_config(&s);
        cfg.estimate_accel_noise = false;
        let fixed = evaluate(&s, &sim, cfg, 20.0);
        let fixed_within = fixed
            .windows
            .iter()
            .filter(|w| w.error <= 2.0 * w.sigma)
            .count();
        // With the configured value right, the sigma is not inflated.
        let s1 = agv_with(seed, Imperfections::none());
        let sim1 = s1.run();
        let ev1 = evaluate(&s1, &sim1, engine_config(&s1), 20.0);
        right.extend(ev1.windows.iter().map(|w| w.sigma / w.error.max(1e-5)));
        println!(
            "seed {seed}: noise in use {:.0} ug/sqrt(Hz) (configured {:.0}, true 2000); within 2 sigma {}/{} (with the configured noise only: {}/{}); configured right: in use {:.0}",
            x.accel_noise_density / 9.80665e-6,
            x.accel_noise_configured / 9.80665e-6,
            ev.windows
                .iter()
                .filter(|w| w.error <= 2.0 * w.sigma)
                .count(),
            ev.windows.len(),
            fixed_within,
            fixed.windows.len(),
            ev1.estimates.last().unwrap().1.accel_noise_density / 9.80665e-6,
        );
    }
    let ratio = median(right);
    println!(
        "20x noise: |error| <= 2 sigma at {}/{} window ends; configured right: sigma / error median {ratio:.2}",
        within.0, within.1
    );
    assert!(within.0 as f64 >= 0.8 * within.1 as f64, "{within:?}");
    assert!(ratio <= 2.0, "{ratio}");
}

#[test]
fn scale_and_axis_errors_are_absorbed() {
    let mut errs = Vec::new();
    let mut clean = Vec::new();
    for seed in 1..=3u64 {
        let imp = Imperfections {
            accel_scale_error: 0.004,
            accel_axis_error_deg: 0.15,
            ..Imperfections::none()
        };
        let s = agv_with(seed, imp);
        let sim = s.run();
        let ev = evaluate(&s, &sim, engine_config(&s), 20.0);
        let s0 = agv_with(seed, Imperfections::none());
        let sim0 = s0.run();
        let ev0 = evaluate(&s0, &sim0, engine_config(&s0), 20.0);
        errs.push(median_window_error(&ev));
        clean.push(median_window_error(&ev0));
        let cover = ev
            .windows
            .iter()
            .filter(|w| w.error <= 2.0 * w.sigma)
            .count();
        println!(
            "seed {seed}: 0.4 % scale, 0.15 deg axis errors: dead-reckoning median {:.1} mm (without them {:.1} mm), within 2 sigma {cover}/{}",
            median_window_error(&ev) * 1e3,
            median_window_error(&ev0) * 1e3,
            ev.windows.len()
        );
        assert!(cover >= 8, "{:?}", ev.windows);
    }
    // The filter before the heading state had 2.3x here (11.7 against
    // 5.0 mm, with 6-8 of 10 within 2 sigma); the default 1 deg heading
    // wander it now allows for costs a little of that.
    assert!(
        median(errs.clone()) <= 2.75 * median(clean.clone()),
        "{errs:?} {clean:?}"
    );
}

#[test]
fn standing_still_the_estimates_are_held() {
    // The agv scenario stands still from 152 s to 158 s, with the beam
    // visible from 152 s (the stop at 62-70 s ends an occlusion, whose
    // reacquisition rightly corrects the heading: the vehicle moved in it).
    let imp = Imperfections {
        tracker_latency_s: 0.008,
        ..Imperfections::none()
    };
    let s = agv_with(2, imp);
    let sim = s.run();
    let ev = evaluate(&s, &sim, estimating(&s), 20.0);
    let at = |t: f64| ev.estimates.iter().find(|e| e.0 >= t).unwrap().1;
    let speed = |t: f64| s.truth_at(t).v_g.norm();
    assert!(speed(153.0) < 1e-6 && speed(157.5) < 1e-6);
    let (a, b) = (at(153.0), at(157.5));
    println!(
        "standing 153-157.5 s: offset {:+.4} -> {:+.4} ms, heading error {:+.4} -> {:+.4} deg (sigma {:.4} -> {:.4}), noise {:.1} -> {:.1} ug/sqrt(Hz)",
        a.time_offset_s * 1e3,
        b.time_offset_s * 1e3,
        a.heading_error_rad.to_degrees(),
        b.heading_error_rad.to_degrees(),
        a.heading_sigma_rad.to_degrees(),
        b.heading_sigma_rad.to_degrees(),
        a.accel_noise_density / 9.80665e-6,
        b.accel_noise_density / 9.80665e-6,
    );
    // Nothing to observe: the offset moves by less than a microsecond, the
    // heading error by less than a thousandth of a degree, the noise not at
    // all, and none of them becomes more certain.
    assert!((a.time_offset_s - b.time_offset_s).abs() < 1e-6);
    assert_eq!(a.accel_noise_density, b.accel_noise_density);
    assert!((a.heading_error_rad - b.heading_error_rad).abs() < 1e-3f64.to_radians());
    assert!(b.heading_sigma_rad >= a.heading_sigma_rad);
    assert!(b.time_offset_sigma_s >= 0.999 * a.time_offset_sigma_s);
}
