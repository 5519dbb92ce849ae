//! The engine and the rewinding engine on simulated drives: properties of
//! the pure core (`trackfuse-core`) that need the simulator's data, which
//! lives in the `trackfuse` crate above it.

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
fn in_order(cfg: &EngineConfig, ahrs: &[AhrsSample], fixes: &[TrackerReport]) -> Vec<FusedState> {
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
