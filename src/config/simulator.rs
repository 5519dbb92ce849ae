//! `[simulator]`: the built-in simulated devices, and the names of the
//! scenarios they can play.

use super::diagnostics::{Checker, quoted};
use super::ranges;
use super::raw;

/// `[simulator]`: the built-in simulated devices (a pseudo-terminal AHRS
/// and a TCP tracker) driven by a named scenario of the simulator.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulatorConfig {
    /// One of [`SCENARIO_NAMES`] (default "demo").
    pub scenario: String,
    pub seed: u64,
    /// Overrides the scenario's AHRS rate, Hz.
    pub ahrs_rate_hz: Option<f64>,
    /// Overrides the scenario's tracker rate, Hz.
    pub tracker_rate_hz: Option<f64>,
    /// Makes the simulated tracker's fixes this late, ms: a latency the
    /// rest of the config does not state (`docs/fusion.md`, "Time offset").
    pub tracker_latency_ms: f64,
    /// Start the scenario again when it ends (default true).
    pub looping: bool,
}

impl Default for SimulatorConfig {
    fn default() -> Self {
        Self {
            scenario: "demo".to_string(),
            seed: 1,
            ahrs_rate_hz: None,
            tracker_rate_hz: None,
            tracker_latency_ms: 0.0,
            looping: true,
        }
    }
}

/// The names of the simulator's scenarios, as `simulator.scenario` and
/// `trackfuse simulate --scenario` take them. The config owns the list so
/// that it can check a name without the simulator; `sim::scenario`'s
/// `SCENARIOS` gives each a description, and a test there keeps the two
/// the same.
pub const SCENARIO_NAMES: [&str; 8] = [
    "agv",
    "installation",
    "demo",
    "visible",
    "curves",
    "outliers",
    "golden",
    "calibration-drive",
];

/// `[simulator]`: the scenario by name, every other key its default unless
/// given.
pub(super) fn validate(c: &mut Checker<'_>, sim: &raw::Simulator) -> SimulatorConfig {
    let d = SimulatorConfig::default();
    let scenario = match &sim.scenario {
        None => d.scenario.clone(),
        Some(v) => {
            let name = v.get_ref().trim();
            if !SCENARIO_NAMES.contains(&name) {
                c.push(
                    v.span(),
                    "simulator.scenario",
                    format!(
                        "{name:?} is not a scenario; expected one of {}",
                        quoted(&SCENARIO_NAMES)
                    ),
                );
            }
            name.to_string()
        }
    };
    // The default seed is 1: it fits an i64.
    let seed = u64::try_from(c.integer(&sim.seed, &ranges::SIMULATOR_SEED, d.seed as i64))
        .unwrap_or(d.seed);
    SimulatorConfig {
        scenario,
        seed,
        ahrs_rate_hz: sim
            .ahrs_rate_hz
            .as_ref()
            .map(|v| c.in_range(v, &ranges::SIMULATOR_AHRS_RATE_HZ)),
        tracker_rate_hz: sim
            .tracker_rate_hz
            .as_ref()
            .map(|v| c.in_range(v, &ranges::SIMULATOR_TRACKER_RATE_HZ)),
        tracker_latency_ms: c.real(
            &sim.tracker_latency_ms,
            &ranges::SIMULATOR_TRACKER_LATENCY_MS,
            d.tracker_latency_ms,
        ),
        looping: sim.looping.unwrap_or(d.looping),
    }
}
