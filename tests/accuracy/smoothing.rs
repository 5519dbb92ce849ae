//! `replay --smooth` against truth: the smoother (`trackfuse_core::smoother`)
//! over whole simulated recordings, each row compared with the truth at its
//! AHRS sample. Prints its figures (run with --nocapture).

use super::support::engine_config;
use trackfuse::fusion_run::fuse_placed_streams;
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::engine::Engine;
use trackfuse_core::fused::Mode;
use trackfuse_core::smoother::{RowFate, SMOOTHING_TAIL_S, SmoothedRow, Smoother};

/// One smoothed occlusion: its length, the forward filter's error at its
/// last row and the smoothed output's largest error in it (horizontal, m).
#[derive(Debug, Clone, Copy)]
struct Occlusion {
    duration_s: f64,
    forward_end: f64,
    smoothed_worst: f64,
}

#[derive(Debug, Default)]
struct Figures {
    occlusions: Vec<Occlusion>,
    /// Sum of (error / sigma)^2 over the smoothed rows, and their count.
    normalised_sq: f64,
    normalised_n: u64,
    tracker_rows: u64,
    most_held_rows: usize,
    forward_only: u64,
}

impl Figures {
    fn ratios(&self) -> Vec<f64> {
        self.occlusions
            .iter()
            .map(|o| o.smoothed_worst / o.forward_end)
            .collect()
    }

    fn normalised_rms(&self) -> f64 {
        (self.normalised_sq / self.normalised_n as f64).sqrt()
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Smooths scenario `name` at `seed` and adds what it measures to `fig`.
fn smooth(name: &str, seed: u64, fig: &mut Figures) {
    let s = Scenario::by_name(name, seed).unwrap();
    let sim = s.run();
    let cfg = engine_config(&s);
    let smoother = Smoother::new(cfg.c_g_n, cfg.lever_arm_b, SMOOTHING_TAIL_S);
    let mut engine = Engine::with_observer(cfg, smoother);
    let mut rows: Vec<SmoothedRow> = Vec::with_capacity(sim.ahrs.len());
    let mut most_held = 0;
    fuse_placed_streams::<(), _, _, Smoother>(
        &mut engine,
        sim.ahrs.iter().map(|a| Ok((*a, ()))),
        sim.tracker.iter().map(|r| Ok((*r, ()))),
        |smoother, state| {
            smoother.push_row(state, |r| rows.push(*r));
            most_held = most_held.max(smoother.held().0);
            Ok(())
        },
        |_| Ok(()),
    )
    .unwrap();
    engine.observer_mut().finish(|r| rows.push(*r));
    assert_eq!(rows.len(), sim.truth.len(), "one row per AHRS sample");
    fig.most_held_rows = fig.most_held_rows.max(most_held);
    fig.forward_only += engine.observer().stats().forward_only();
    let mut open: Option<(f64, Occlusion)> = None;
    for (row, truth) in rows.iter().zip(&sim.truth) {
        let err = |p: nalgebra::Vector3<f64>| {
            (p.x - truth.reflector_n.x).hypot(p.y - truth.reflector_n.y)
        };
        assert_eq!(row.smoothed.mode, row.forward.mode);
        if row.forward.mode == Mode::Tracker {
            // A tracker row is the fix: smoothing leaves it exactly.
            assert_eq!(row.smoothed, row.forward);
            fig.tracker_rows += 1;
        }
        if row.fate != RowFate::Smoothed {
            if let Some((_, o)) = open.take() {
                fig.occlusions.push(o);
            }
            continue;
        }
        let t = row.smoothed.t.as_secs_f64();
        let (start, o) = open.get_or_insert((
            t,
            Occlusion {
                duration_s: 0.0,
                forward_end: 0.0,
                smoothed_worst: 0.0,
            },
        ));
        o.duration_s = t - *start;
        o.forward_end = err(row.forward.position);
        let e = err(row.smoothed.position);
        o.smoothed_worst = o.smoothed_worst.max(e);
        fig.normalised_sq += (e / row.smoothed.sigma_horizontal()).powi(2);
        fig.normalised_n += 1;
    }
    if let Some((_, o)) = open.take() {
        fig.occlusions.push(o);
    }
}

#[test]
fn smoothing_the_agv_scenario_meets_its_targets() {
    let mut fig = Figures::default();
    for seed in 1..=6 {
        smooth("agv", seed, &mut fig);
    }
    let ratios = fig.ratios();
    let long: Vec<f64> = fig
        .occlusions
        .iter()
        .filter(|o| o.duration_s > 7.5)
        .map(|o| o.smoothed_worst / o.forward_end)
        .collect();
    let rms = fig.normalised_rms();
    println!(
        "agv, 6 seeds: {} occlusions smoothed, {} left forward-only; smoothed worst / forward end: median {:.3}, max {:.3}; at the 8 s occlusions {:?}; smoothed error/sigma RMS {rms:.2}; at most {} rows held",
        fig.occlusions.len(),
        fig.forward_only,
        median(ratios.clone()),
        ratios.iter().copied().fold(0.0, f64::max),
        long.iter().map(|r| format!("{r:.3}")).collect::<Vec<_>>(),
        fig.most_held_rows
    );
    assert_eq!(
        fig.occlusions.len(),
        60,
        "10 occlusions a seed, all smoothed"
    );
    assert_eq!(fig.forward_only, 0);
    assert!(median(ratios) <= 0.25);
    assert_eq!(long.len(), 6);
    assert!(long.iter().all(|&r| r <= 0.5), "{long:?}");
    assert!((0.7..=1.4).contains(&rms), "error/sigma RMS {rms}");
    assert!(fig.tracker_rows > 300_000);
    // The longest occlusion (8 s), the tail and the timeout, at 200 Hz.
    let bound = ((8.0 + SMOOTHING_TAIL_S + 0.2) * 200.0) as usize;
    assert!(
        fig.most_held_rows <= bound,
        "{} rows held",
        fig.most_held_rows
    );
}

/// The installation scenario: what a real installation has and its config
/// does not state (8 ms of tracker latency the filter estimates, a heading
/// wandering a degree with 2 degree steps, vibration, scale errors). While
/// the time offset settles the fixes themselves are millimetres off, and
/// smoothing ties the occlusions to them: the figures are weaker than the
/// agv scenario's, and still a fraction of the forward filter's.
#[test]
fn smoothing_the_installation_scenario_stays_honest() {
    let mut fig = Figures::default();
    for seed in 2..=5 {
        smooth("installation", seed, &mut fig);
    }
    let ratios = fig.ratios();
    let rms = fig.normalised_rms();
    let forward_end = median(fig.occlusions.iter().map(|o| o.forward_end).collect());
    let smoothed_worst = median(fig.occlusions.iter().map(|o| o.smoothed_worst).collect());
    println!(
        "installation, 4 seeds: {} occlusions smoothed; forward error at the end median {:.2} mm, smoothed worst median {:.2} mm; ratio median {:.3}; smoothed error/sigma RMS {rms:.2}",
        fig.occlusions.len(),
        forward_end * 1e3,
        smoothed_worst * 1e3,
        median(ratios.clone()),
    );
    assert_eq!(fig.occlusions.len(), 40);
    assert!(median(ratios) <= 0.4);
    assert!((0.7..=1.6).contains(&rms), "error/sigma RMS {rms}");
}
