//! The per-sample path allocates nothing: a counting global allocator
//! watches the engine (and the CSV writer) over thousands of samples.

#[path = "support/counting_alloc.rs"]
mod counting_alloc;

#[global_allocator]
static GLOBAL: counting_alloc::Counting = counting_alloc::Counting;

mod support;

use trackfuse::sim::scenario::Scenario;
use trackfuse_core::engine::Engine;

#[test]
fn the_fusion_step_allocates_nothing() {
    // One test in this binary, so no other thread allocates meanwhile.
    // The demo (latency and heading stated) and the installation scenario
    // (the latency, heading error and accelerometer noise all estimated,
    // agreeing-fix reacquisitions), over their first 120 s.
    for name in ["demo", "installation"] {
        let mut s = Scenario::by_name(name, 1).unwrap();
        s.duration_s = s.duration_s.min(120.0);
        let sim = s.run();
        let mut engine = Engine::new(support::engine_config(&s));
        let mut ti = 0;
        let feed = |engine: &mut Engine, range: std::ops::Range<usize>, ti: &mut usize| {
            let mut modes = [0u64; 3];
            for a in &sim.ahrs[range] {
                while *ti < sim.tracker.len() && sim.tracker[*ti].t <= a.t {
                    let _ = engine.on_tracker(sim.tracker[*ti]);
                    *ti += 1;
                }
                let st = engine.on_ahrs(*a).unwrap();
                modes[st.mode.code() as usize] += 1;
            }
            modes
        };
        feed(&mut engine, 0..1000, &mut ti);
        let before = counting_alloc::thread_allocations();
        // The rest: tracker mode, occlusions, outliers, reacquisitions.
        let modes = feed(&mut engine, 1000..sim.ahrs.len(), &mut ti);
        let allocations = counting_alloc::thread_allocations() - before;
        let estimated = engine.estimates().is_some_and(|e| e.time_offset_estimated);
        println!(
            "{name}: {} samples (modes invalid/tracker/dead reckoning {modes:?}, offset estimated: {estimated}): {allocations} allocations",
            sim.ahrs.len() - 1000
        );
        assert!(modes[1] > 0 && modes[2] > 0);
        assert_eq!(estimated, name == "installation");
        assert_eq!(allocations, 0);
    }
}
