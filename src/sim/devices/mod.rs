//! Simulated devices that speak the real protocols over real transports: an
//! AHRS writing `text` lines to a pseudo-terminal and a laser tracker
//! serving `text` lines on a TCP port, both played in real time from a
//! [`Scenario`]'s recording, with its occlusions, optional looping and
//! scheduled faults (`docs/simulator.md`).
//!
//! The simulator is not the product: it runs on two plain threads of its
//! own (never the daemon's runtime), each of which sleeps to the next
//! sample's deadline and checks a stop flag at least every
//! [`POLL_INTERVAL`], so [`SimulatedDevices::stop`] returns within a few
//! tens of milliseconds. Nothing blocks: the pty master is written only
//! when `poll` says it can take data, and the TCP client is nonblocking, so
//! a reader that does not read makes lines drop (and be counted) rather than
//! the schedule stall.
//!
//! One file per job: `mod.rs` the handle ([`SimulatedDevices`]) that
//! validates the options, builds the two devices and starts their
//! threads; `ahrs.rs` the pty and the AHRS thread; `tracker.rs` the TCP
//! port and the tracker thread; `faults.rs` what can be injected;
//! `timeline.rs` where each pass sits in device time; `shared.rs` what the
//! handle and the threads share (stop flag, logs, counters).

mod ahrs;
mod faults;
mod shared;
mod timeline;
mod tracker;

use std::io;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::{self, JoinHandle};
use std::time::Instant;

use nalgebra::Matrix3;

use super::scenario::{SCENARIOS, Scenario, SensorSpec, Simulation, Truth};
use crate::config::SimulatorConfig;
use trackfuse_protocol::device::{AhrsEncoder, AhrsProtocol, TrackerProtocol};
use trackfuse_protocol::tracker_text::LengthUnit;
use trackfuse_protocol::xsens::SAMPLE_TIME_FINE_HZ;

use ahrs::AhrsDevice;
use faults::split_schedule;
use shared::{Counters, PlayedLog, Shared, bump};
use timeline::{Timeline, truth_at};
use tracker::TrackerDevice;

pub use faults::{AppliedFault, DeviceFault, ScheduledFault};
pub use shared::{DeviceStats, POLL_INTERVAL, PlayedSample, SentReport};
// The plumbing the capture player (`super::player`) plays its devices on.
pub(super) use ahrs::{Pty, Sent, check_link_path, point_link, remove_link};
pub(super) use shared::{lock, unix_now_ns};
pub(super) use tracker::{Client, bind_listener};

/// How many [`PlayedSample`]s and [`SentReport`]s a looping run keeps (the
/// most recent ones).
pub const PLAYED_RING: usize = 100_000;

/// How the simulated devices are exposed.
#[derive(Debug, Clone, PartialEq)]
pub struct DeviceOptions {
    /// Where the tracker listens (port 0: an ephemeral port, see
    /// [`SimulatedDevices::tracker_addr`]).
    pub tracker_listen: SocketAddr,
    /// A symbolic link kept pointing at the current pty slave; replaced
    /// atomically (a temporary link renamed over it) whenever the pty is
    /// recreated, and removed on stop. A path that exists and is not a
    /// symbolic link is refused.
    pub ahrs_link: Option<PathBuf>,
    /// Play the scenario again when it ends, device time running on.
    pub looping: bool,
    /// Faults to inject, at device time since the start.
    pub faults: Vec<ScheduledFault>,
    /// The tracker's length unit on the wire.
    pub tracker_unit: LengthUnit,
    /// The tracker's protocol on the socket.
    pub tracker_protocol: TrackerProtocol,
    /// The AHRS's protocol on the pty.
    pub ahrs_protocol: AhrsProtocol,
    /// How the simulated AHRS is mounted (`C_s^b`): it sends its own axes.
    pub ahrs_c_s_b: Matrix3<f64>,
}

impl Default for DeviceOptions {
    /// Tracker on an ephemeral loopback port in mm, no link, looping (the
    /// `[simulator]` default), no faults.
    fn default() -> Self {
        Self {
            tracker_listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            ahrs_link: None,
            looping: true,
            faults: Vec::new(),
            tracker_unit: LengthUnit::Millimetre,
            tracker_protocol: TrackerProtocol::Text,
            ahrs_protocol: AhrsProtocol::Text,
            ahrs_c_s_b: Matrix3::identity(),
        }
    }
}

fn invalid(msg: String) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, msg)
}

/// The simulated AHRS and tracker, running. Dropping it stops them.
pub struct SimulatedDevices {
    scenario: Scenario,
    simulation: Arc<Simulation>,
    timeline: Timeline,
    link: Option<PathBuf>,
    tracker_addr: SocketAddr,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    start: Instant,
}

impl std::fmt::Debug for SimulatedDevices {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SimulatedDevices")
            .field("scenario", &self.scenario.name)
            .field("ahrs_path", &self.ahrs_path())
            .field("tracker_addr", &self.tracker_addr)
            .field("looping", &self.timeline.looping)
            .finish_non_exhaustive()
    }
}

impl SimulatedDevices {
    /// Runs the scenario's recording, binds the tracker's port, creates the
    /// pty (and the link) and starts the two device threads; returns once
    /// both devices can be connected to. Sample times are counted from this
    /// call: AHRS sample `k` is written at the start plus its scenario time.
    pub fn start(mut scenario: Scenario, options: DeviceOptions) -> io::Result<Self> {
        validate(&scenario, &options)?;
        sample_as_the_device_does(&mut scenario.sensors, options.ahrs_protocol);
        let simulation = Arc::new(scenario.run());
        if simulation.ahrs.is_empty() {
            return Err(invalid(format!(
                "scenario {:?} has no AHRS samples (duration {} s)",
                scenario.name, scenario.duration_s
            )));
        }
        let sp = &scenario.sensors;
        let timeline = Timeline::new(
            &simulation.ahrs,
            &simulation.tracker,
            sp.ahrs_rate_hz,
            sp.tracker_rate_hz,
            options.looping,
        );
        let listener = bind_listener(options.tracker_listen)?;
        let tracker_addr = listener.local_addr()?;
        if let Some(link) = &options.ahrs_link {
            check_link_path(link)?;
        }
        let pty = Pty::create()?;
        if let Some(link) = &options.ahrs_link {
            point_link(link, &pty.slave)?;
        }
        let cap = |non_looping: usize| {
            if options.looping {
                PLAYED_RING
            } else {
                non_looping
            }
        };
        let shared = Arc::new(Shared {
            stop: AtomicBool::new(false),
            ahrs_done: AtomicBool::new(false),
            tracker_done: AtomicBool::new(false),
            slave_path: Mutex::new(pty.slave.clone()),
            played: Mutex::new(PlayedLog::new(cap(simulation.ahrs.len()))),
            applied: Mutex::new(Vec::with_capacity(options.faults.len())),
            tracker_sent: Mutex::new(PlayedLog::new(cap(simulation.tracker.len()))),
            counters: Counters::default(),
        });
        bump(&shared.counters.ahrs_ptys_created, 1);

        let (ahrs_faults, tracker_faults) = split_schedule(&options.faults);
        let start = Instant::now();
        let mut devices = Self {
            start,
            scenario,
            simulation: Arc::clone(&simulation),
            timeline,
            link: options.ahrs_link.clone(),
            tracker_addr,
            shared: Arc::clone(&shared),
            threads: Vec::with_capacity(2),
        };
        let ahrs = AhrsDevice {
            shared: Arc::clone(&shared),
            sim: Arc::clone(&simulation),
            timeline,
            faults: ahrs_faults,
            link: options.ahrs_link,
            start,
            seed: devices.scenario.seed,
            encoder: AhrsEncoder::new(options.ahrs_protocol, options.ahrs_c_s_b),
        };
        devices.threads.push(
            thread::Builder::new()
                .name("sim-ahrs".into())
                .spawn(move || ahrs.run(pty))?,
        );
        let tracker = TrackerDevice {
            shared,
            sim: simulation,
            timeline,
            faults: tracker_faults,
            start,
            addr: tracker_addr,
            unit: options.tracker_unit,
            protocol: options.tracker_protocol,
        };
        // On failure `devices` is dropped here, which stops the AHRS thread.
        devices.threads.push(
            thread::Builder::new()
                .name("sim-tracker".into())
                .spawn(move || tracker.run(listener))?,
        );
        Ok(devices)
    }

    /// The devices of a `[simulator]` config: its scenario and seed, its
    /// rate overrides and `loop` (which replaces `options.looping`).
    pub fn from_config(cfg: &SimulatorConfig, mut options: DeviceOptions) -> Result<Self, String> {
        let scenario = configured_scenario(cfg)?;
        options.looping = cfg.looping;
        Self::start(scenario, options).map_err(|e| {
            format!(
                "cannot start the simulated devices (scenario {:?}): {e}",
                cfg.scenario
            )
        })
    }

    /// The path to open the AHRS at: the link when one was given, else the
    /// current pty slave (`/dev/pts/N`).
    pub fn ahrs_path(&self) -> PathBuf {
        match &self.link {
            Some(link) => link.clone(),
            None => self.slave_path(),
        }
    }

    /// The current pty slave (it changes when an [`DeviceFault::AhrsClose`]
    /// recreates the pty).
    pub fn slave_path(&self) -> PathBuf {
        lock(&self.shared.slave_path).clone()
    }

    /// The address the tracker actually listens on.
    pub fn tracker_addr(&self) -> SocketAddr {
        self.tracker_addr
    }

    /// The scenario as played: its sensors sample as the device does
    /// (`sample_as_the_device_does`).
    pub fn scenario(&self) -> &Scenario {
        &self.scenario
    }

    /// The recording being played (scenario times, one pass).
    pub fn simulation(&self) -> &Simulation {
        &self.simulation
    }

    /// Whether the run loops.
    pub fn looping(&self) -> bool {
        self.timeline.looping
    }

    /// The loop period: device time advances by this from one pass to the
    /// next (one sample period after the pass's last sample), s.
    pub fn loop_period_s(&self) -> f64 {
        self.timeline.period_ns as f64 * 1e-9
    }

    /// When the devices started playing: sample `k` is written at this
    /// instant plus its device time.
    pub fn started(&self) -> Instant {
        self.start
    }

    /// The exact truth at device time `t_s` (the loop offset removed); its
    /// `t_s` field is the device time asked for. `None` before the start
    /// and, without looping, after the end of the scenario's loop period.
    /// For a written sample, `simulation().truth[played.index]` is the same
    /// truth (up to the `t_s` field).
    pub fn truth_at_device_time(&self, t_s: f64) -> Option<Truth> {
        truth_at(&self.scenario, &self.timeline, t_s)
    }

    /// The AHRS lines written so far, in order (the last [`PLAYED_RING`] of
    /// a looping run). Dropped lines are not in it.
    pub fn played(&self) -> Vec<PlayedSample> {
        lock(&self.shared.played).to_vec()
    }

    /// The faults applied so far, in the order they took effect (each
    /// fault of the schedule happens once, so this stays bounded).
    pub fn applied_faults(&self) -> Vec<AppliedFault> {
        lock(&self.shared.applied).clone()
    }

    /// The tracker reports sent so far, in order (the last [`PLAYED_RING`]
    /// of a looping run): when a fix really went out, for tests that time
    /// the daemon from it.
    pub fn tracker_sent(&self) -> Vec<SentReport> {
        lock(&self.shared.tracker_sent).to_vec()
    }

    /// The `lost` reports among [`Self::tracker_sent`].
    pub fn lost_sent(&self) -> Vec<SentReport> {
        let mut sent = self.tracker_sent();
        sent.retain(|r| r.lost);
        sent
    }

    pub fn stats(&self) -> DeviceStats {
        self.shared.counters.snapshot()
    }

    /// True once a run without looping has played all its samples (the
    /// devices stay open, silent, until stopped).
    pub fn finished(&self) -> bool {
        !self.timeline.looping
            && self.shared.ahrs_done.load(Ordering::Relaxed)
            && self.shared.tracker_done.load(Ordering::Relaxed)
    }

    /// Stops both devices (within about [`POLL_INTERVAL`]), closes the pty
    /// and the port and removes the link.
    pub fn stop(self) {
        drop(self);
    }
}

impl Drop for SimulatedDevices {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
        if let Some(link) = &self.link {
            remove_link(link);
        }
    }
}

/// Puts the simulated AHRS's sample instants where the real device takes
/// them, so that what it reports is their truth. The scenario's jitter
/// models a device whose sample intervals vary and whose time field says
/// so (the text protocol's time, VectorNav's TimeStartup in ns). A
/// WIT-motion has no time field and samples on its own crystal: jittered
/// instants would be unknowable to any receiver, and the daemon, which
/// counts samples on the regular grid and maps them along the earliest
/// arrivals, would come out early by the largest jitter (about 100 us at
/// 200 Hz, 0.15 mm at 1.5 m/s). An Xsens samples on the 100 us ticks of
/// its SampleTimeFine.
fn sample_as_the_device_does(sensors: &mut SensorSpec, protocol: AhrsProtocol) {
    match protocol {
        AhrsProtocol::WitMotion => sensors.ahrs_jitter = 0.0,
        AhrsProtocol::XsensMtData2 => {
            sensors.ahrs_time_step_ns = (1e9 / SAMPLE_TIME_FINE_HZ as f64) as i64;
        }
        _ => {}
    }
}

/// The scenario of a `[simulator]` config, with its rate overrides.
pub fn configured_scenario(cfg: &SimulatorConfig) -> Result<Scenario, String> {
    let mut scenario = Scenario::by_name(&cfg.scenario, cfg.seed).ok_or_else(|| {
        let names: Vec<&str> = SCENARIOS.iter().map(|(n, _)| *n).collect();
        format!(
            "unknown scenario {:?}; expected one of {}",
            cfg.scenario,
            names.join(", ")
        )
    })?;
    if let Some(r) = cfg.ahrs_rate_hz {
        scenario.sensors.ahrs_rate_hz = r;
    }
    if let Some(r) = cfg.tracker_rate_hz {
        scenario.sensors.tracker_rate_hz = r;
    }
    if cfg.tracker_latency_ms > 0.0 {
        scenario.imperfections.tracker_latency_s = cfg.tracker_latency_ms * 1e-3;
    }
    Ok(scenario)
}

fn validate(scenario: &Scenario, options: &DeviceOptions) -> io::Result<()> {
    let sp = &scenario.sensors;
    for (name, rate) in [
        ("AHRS rate", sp.ahrs_rate_hz),
        ("tracker rate", sp.tracker_rate_hz),
    ] {
        if !(rate.is_finite() && rate > 0.0 && rate <= 1e6) {
            return Err(invalid(format!(
                "the {name} must be a positive number of Hz, got {rate}"
            )));
        }
    }
    if !(scenario.duration_s.is_finite() && scenario.duration_s > 0.0) {
        return Err(invalid(format!(
            "the scenario's duration must be positive, got {} s",
            scenario.duration_s
        )));
    }
    for f in &options.faults {
        let bad_duration = f
            .fault
            .duration_s()
            .is_some_and(|d| !(d.is_finite() && (0.0..1e9).contains(&d)));
        if !(f.at_s.is_finite() && (0.0..1e9).contains(&f.at_s)) || bad_duration {
            return Err(invalid(format!(
                "fault {f:?}: times must be finite, >= 0 and below 1e9 s"
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_options_are_refused() {
        let mut scenario = Scenario::by_name("visible", 1).unwrap();
        let bad_fault = DeviceOptions {
            faults: vec![ScheduledFault {
                at_s: 1.0,
                fault: DeviceFault::TrackerDown {
                    duration_s: f64::NAN,
                },
            }],
            ..DeviceOptions::default()
        };
        assert!(validate(&scenario, &bad_fault).is_err());
        assert!(validate(&scenario, &DeviceOptions::default()).is_ok());
        scenario.sensors.ahrs_rate_hz = 0.0;
        assert!(validate(&scenario, &DeviceOptions::default()).is_err());
    }

    #[test]
    fn the_config_picks_the_scenario_and_its_rates() {
        let cfg = SimulatorConfig {
            scenario: "visible".into(),
            seed: 4,
            ahrs_rate_hz: Some(50.0),
            tracker_rate_hz: None,
            tracker_latency_ms: 0.0,
            looping: false,
        };
        let s = configured_scenario(&cfg).unwrap();
        assert_eq!(s.seed, 4);
        assert_eq!(s.sensors.ahrs_rate_hz, 50.0);
        assert_eq!(s.sensors.tracker_rate_hz, 100.0);
        let bad = SimulatorConfig {
            scenario: "nope".into(),
            ..cfg
        };
        assert!(configured_scenario(&bad).unwrap_err().contains("visible"));
    }
}
