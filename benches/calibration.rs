//! `calibrate --method drive`'s solve: the simulated 3-minute calibration
//! drive (`simulate --scenario calibration-drive`: 400 Hz AHRS, 100 Hz
//! tracker), from the samples in memory to the solution with its sigmas
//! and per-window contributions. Target: under 2 s.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::hint::black_box;
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::calibration::drive::{DriveOptions, solve_drive};

fn drive_solve(c: &mut Criterion) {
    let scenario = Scenario::by_name("calibration-drive", 1).unwrap();
    let sim = scenario.run();
    let opts = DriveOptions {
        lever_arm_z_m: scenario.lever_arm_b.z,
        ..DriveOptions::at_site(&scenario.earth())
    };
    let mut group = c.benchmark_group("calibration");
    group.throughput(Throughput::Elements(sim.ahrs.len() as u64));
    group.sample_size(10);
    group.bench_function("drive_solve_180s_400Hz", |b| {
        b.iter(|| solve_drive(black_box(&sim.ahrs), black_box(&sim.tracker), &opts).unwrap())
    });
    group.finish();
}

criterion_group!(benches, drive_solve);
criterion_main!(benches);
