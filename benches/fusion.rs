//! The fusion step alone: one AHRS sample (with the tracker reports due by
//! its time) through the engine, on the realistic AGV scenario with its
//! occlusions: its ideal config (latency known, heading stable) and the
//! `installation` scenario's (everything the config does not state
//! estimated: latency, heading error, accelerometer noise). Target:
//! 500 ns per AHRS sample or less.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::engine::Engine;

fn engine_config(s: &Scenario) -> trackfuse_core::engine::EngineConfig {
    let dir = std::env::temp_dir().join(format!("trackfuse-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("config.toml");
    std::fs::write(&path, s.config_toml()).unwrap();
    let cfg = trackfuse::config::load(&path).unwrap().engine_config();
    let _ = std::fs::remove_dir_all(&dir);
    cfg
}

fn fusion_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("fusion");
    group.sample_size(20);
    for name in ["agv", "installation"] {
        let s = Scenario::by_name(name, 1).unwrap();
        let sim = s.run();
        let cfg = engine_config(&s);
        group.throughput(Throughput::Elements(sim.ahrs.len() as u64));
        group.bench_function(format!("engine_{name}_330s_200Hz"), |b| {
            b.iter(|| {
                let mut engine = Engine::new(cfg.clone());
                let mut ti = 0;
                for a in &sim.ahrs {
                    while ti < sim.tracker.len() && sim.tracker[ti].t <= a.t {
                        let _ = engine.on_tracker(sim.tracker[ti]);
                        ti += 1;
                    }
                    black_box(engine.on_ahrs(*a).unwrap());
                }
            })
        });
    }
    group.finish();
}

criterion_group!(benches, fusion_step);
criterion_main!(benches);
