//! Replay end to end: parse A.csv and T.csv, fuse, write OUT.csv, from and
//! to memory. Targets: at least 1 million AHRS samples per second on one
//! core forward, 0.3 million with `--smooth`.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::io::Cursor;
use std::path::Path;
use trackfuse::files::{AhrsReader, AhrsWriter, OutputWriter, TrackerReader, TrackerWriter};
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::engine::Engine;
use trackfuse_core::smoother::{SMOOTHING_TAIL_S, Smoother};

fn replay_end_to_end(c: &mut Criterion) {
    let s = Scenario::by_name("agv", 1).unwrap();
    let sim = s.run();
    let mut a = AhrsWriter::new(Vec::new()).unwrap();
    sim.ahrs.iter().for_each(|x| a.write(x).unwrap());
    let a_csv = a.finish().unwrap();
    let mut t = TrackerWriter::new(Vec::new()).unwrap();
    sim.tracker.iter().for_each(|x| t.write(x).unwrap());
    let t_csv = t.finish().unwrap();
    let dir = std::env::temp_dir().join(format!("trackfuse-bench-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("config.toml"), s.config_toml()).unwrap();
    let cfg = trackfuse::config::load(&dir.join("config.toml"))
        .unwrap()
        .engine_config();
    let _ = std::fs::remove_dir_all(&dir);

    let mut group = c.benchmark_group("replay");
    group.throughput(Throughput::Elements(sim.ahrs.len() as u64));
    group.sample_size(20);
    group.bench_function("parse_fuse_write_agv_330s_200Hz", |b| {
        let mut out_buf = Vec::with_capacity(8 << 20);
        b.iter(|| {
            out_buf.clear();
            let mut engine = Engine::new(cfg.clone());
            let mut ahrs = AhrsReader::new(Cursor::new(&a_csv[..]), Path::new("A.csv"));
            let mut tracker = TrackerReader::new(Cursor::new(&t_csv[..]), Path::new("T.csv"), None);
            let mut out = OutputWriter::new(&mut out_buf).unwrap();
            trackfuse::replay::replay(&mut engine, &mut ahrs, &mut tracker, &mut out, |_| {})
                .unwrap();
            out.finish().unwrap();
        })
    });
    group.bench_function("parse_fuse_smooth_write_agv_330s_200Hz", |b| {
        let mut out_buf = Vec::with_capacity(8 << 20);
        b.iter(|| {
            out_buf.clear();
            let smoother = Smoother::new(cfg.c_g_n, cfg.lever_arm_b, SMOOTHING_TAIL_S);
            let mut engine = Engine::with_observer(cfg.clone(), smoother);
            let mut ahrs = AhrsReader::new(Cursor::new(&a_csv[..]), Path::new("A.csv"));
            let mut tracker = TrackerReader::new(Cursor::new(&t_csv[..]), Path::new("T.csv"), None);
            let mut out = OutputWriter::new(&mut out_buf).unwrap();
            trackfuse::replay::replay_smoothed(
                &mut engine,
                &mut ahrs,
                &mut tracker,
                &mut out,
                |_| {},
                |_, e| Err(trackfuse::error::CliError::Input(vec![e])),
            )
            .unwrap();
            out.finish().unwrap();
            assert!(engine.observer().stats().smoothed > 0);
        })
    });
    group.finish();
}

criterion_group!(benches, replay_end_to_end);
criterion_main!(benches);
