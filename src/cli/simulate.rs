//! `trackfuse simulate --scenario NAME --out DIR`: a simulated recording
//! with known truth, ready for `trackfuse replay`; `trackfuse simulate
//! --serve`: the same scenario played live by a simulated AHRS on a
//! pseudo-terminal and a simulated tracker on a TCP port
//! (`docs/simulator.md`).

use crate::error::CliError;
use crate::files::{AhrsWriter, TrackerWriter, TruthRow, TruthWriter};
use crate::sim::devices::{DeviceOptions, SimulatedDevices};
use crate::sim::player::{CapturePlayer, PlayerOptions};
use crate::sim::scenario::{SCENARIOS, Scenario};
use anyhow::Context;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;
use trackfuse_core::mounting::Mounting;
use trackfuse_protocol::device::{AhrsProtocol, TrackerProtocol};
use trackfuse_protocol::tracker_text::LengthUnit;

/// The scenario `--serve` plays when none is given.
pub const SERVE_DEFAULT_SCENARIO: &str = "demo";

#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// Scenario name (see --list; with --serve, default "demo").
    #[arg(long, required_unless_present_any = ["list", "serve"])]
    pub scenario: Option<String>,
    /// Output directory: A.csv, T.csv, truth.csv and config.toml are written there.
    #[arg(long, required_unless_present_any = ["list", "serve"])]
    pub out: Option<PathBuf>,
    /// Seed of the simulated noise (same seed, same files).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// List the scenarios and exit.
    #[arg(long)]
    pub list: bool,
    /// Play the scenario live in real time: a simulated AHRS on a
    /// pseudo-terminal and a simulated tracker on a TCP port, until SIGINT or
    /// SIGTERM (or the scenario's end with --no-loop).
    #[arg(long, conflicts_with_all = ["list", "out"])]
    pub serve: bool,
    /// With --serve: where the tracker listens (port 0: any free port).
    #[arg(
        long,
        value_name = "ADDR",
        default_value = "127.0.0.1:7000",
        conflicts_with = "out"
    )]
    pub tracker_listen: SocketAddr,
    /// With --serve: the tracker's length unit on the wire, mm or m.
    #[arg(long, value_name = "UNIT", default_value = "mm", value_parser = parse_unit, conflicts_with = "out")]
    pub tracker_unit: LengthUnit,
    /// With --serve: the tracker protocol on the socket: text or emscon.
    #[arg(long, value_name = "NAME", default_value = "text", value_parser = parse_tracker_protocol, conflicts_with = "out")]
    pub tracker_protocol: TrackerProtocol,
    /// With --serve: the AHRS protocol on the pty: text, xsens-mtdata2,
    /// vectornav or witmotion.
    #[arg(long, value_name = "NAME", default_value = "text", value_parser = parse_ahrs_protocol, conflicts_with = "out")]
    pub ahrs_protocol: AhrsProtocol,
    /// With --serve: how the simulated AHRS is mounted (rfu, flu, frd or a
    /// 3x3 matrix by rows); default: the protocol's default mounting.
    #[arg(long, value_name = "M", value_parser = crate::config::parse_mounting, conflicts_with = "out")]
    pub mounting: Option<Mounting>,
    /// With --serve: a symbolic link kept pointing at the AHRS pseudo-terminal.
    #[arg(long, value_name = "PATH", conflicts_with = "out")]
    pub ahrs_link: Option<PathBuf>,
    /// With --serve: override the scenario's AHRS rate, [1, 2000] Hz.
    #[arg(long, value_name = "HZ", value_parser = parse_rate, conflicts_with = "out")]
    pub ahrs_rate_hz: Option<f64>,
    /// With --serve: override the scenario's tracker rate, [1, 2000] Hz.
    #[arg(long, value_name = "HZ", value_parser = parse_rate, conflicts_with = "out")]
    pub tracker_rate_hz: Option<f64>,
    /// With --serve: play the scenario once and exit at its end (default: loop).
    #[arg(long, conflicts_with = "out")]
    pub no_loop: bool,
    /// With --serve: instead of a scenario, play the device captures in DIR
    /// (ahrs.cap and tracker.cap, recorded with `[record] raw = true`) once,
    /// as they were recorded, starting when a reader has both devices open.
    #[arg(long, value_name = "DIR", requires = "serve", conflicts_with_all = ["scenario", "ahrs_protocol", "tracker_protocol", "mounting", "ahrs_rate_hz", "tracker_rate_hz", "tracker_unit"])]
    pub play: Option<PathBuf>,
}

/// A rate for `--ahrs-rate-hz` / `--tracker-rate-hz`: the range the
/// `[simulator]` config accepts.
fn parse_rate(s: &str) -> Result<f64, String> {
    super::number_in(crate::config::ranges::SIMULATOR_RATE)(s)
}

fn parse_tracker_protocol(s: &str) -> Result<TrackerProtocol, String> {
    TrackerProtocol::from_name(s.trim()).ok_or_else(|| {
        let names: Vec<&str> = TrackerProtocol::ALL.iter().map(|p| p.as_str()).collect();
        format!("{s:?}: expected one of {}", names.join(", "))
    })
}

fn parse_ahrs_protocol(s: &str) -> Result<AhrsProtocol, String> {
    AhrsProtocol::from_name(s.trim()).ok_or_else(|| {
        let names: Vec<&str> = AhrsProtocol::ALL.iter().map(|p| p.as_str()).collect();
        format!("{s:?}: expected one of {}", names.join(", "))
    })
}

fn parse_unit(s: &str) -> Result<LengthUnit, String> {
    LengthUnit::from_name(s.trim()).ok_or_else(|| format!("{s:?}: expected mm or m"))
}

fn scenario_by_name(name: &str, seed: u64) -> Result<Scenario, CliError> {
    Scenario::by_name(name, seed).ok_or_else(|| {
        let names: Vec<&str> = SCENARIOS.iter().map(|(n, _)| *n).collect();
        CliError::Usage(format!(
            "unknown scenario {name:?}; expected one of {}",
            names.join(", ")
        ))
    })
}

pub fn run(args: &SimulateArgs) -> Result<(), CliError> {
    if args.list {
        let list: String = SCENARIOS
            .iter()
            .map(|(name, about)| format!("{name:10} {about}\n"))
            .collect();
        return super::print_stdout(&list);
    }
    if let Some(dir) = &args.play {
        return play(args, dir);
    }
    if args.serve {
        return serve(args);
    }
    let (Some(name), Some(out)) = (&args.scenario, &args.out) else {
        return Err(CliError::Usage("--scenario and --out are required".into()));
    };
    let scenario = scenario_by_name(name, args.seed)?;
    write_scenario(&scenario, out)?;
    super::print_stdout(&format!(
        "wrote {0} ({1} s of scenario {2:?}, seed {3}): A.csv, T.csv, truth.csv, config.toml\n\
         replay it: trackfuse replay --config {0}/config.toml --ahrs {0}/A.csv --tracker {0}/T.csv \
         --truth {0}/truth.csv --output {0}/OUT.csv --plot {0}/plot.svg\n",
        out.display(),
        scenario.duration_s,
        scenario.name,
        scenario.seed
    ))
}

/// `simulate --serve`: starts the devices, says where they are, and runs
/// until SIGINT or SIGTERM (or, with `--no-loop`, the scenario's end).
fn serve(args: &SimulateArgs) -> Result<(), CliError> {
    let name = args.scenario.as_deref().unwrap_or(SERVE_DEFAULT_SCENARIO);
    let mut scenario = scenario_by_name(name, args.seed)?;
    if let Some(r) = args.ahrs_rate_hz {
        scenario.sensors.ahrs_rate_hz = r;
    }
    if let Some(r) = args.tracker_rate_hz {
        scenario.sensors.tracker_rate_hz = r;
    }
    // Handlers first, so that a signal right after the devices are
    // announced is not missed.
    let stop = Arc::new(AtomicBool::new(false));
    let signals = watch_signals(Arc::clone(&stop))?;
    let options = DeviceOptions {
        tracker_listen: args.tracker_listen,
        ahrs_link: args.ahrs_link.clone(),
        looping: !args.no_loop,
        faults: Vec::new(),
        tracker_unit: args.tracker_unit,
        tracker_protocol: args.tracker_protocol,
        ahrs_protocol: args.ahrs_protocol,
        ahrs_c_s_b: args
            .mounting
            .unwrap_or_else(|| args.ahrs_protocol.default_mounting())
            .c_s_b(),
    };
    let devices = SimulatedDevices::start(scenario, options).map_err(|e| {
        CliError::Runtime(anyhow::anyhow!("cannot start the simulated devices: {e}"))
    })?;
    let slave = devices.slave_path();
    let ahrs_path = devices.ahrs_path();
    let ahrs_line = match &args.ahrs_link {
        Some(link) => format!("{} -> {}", slave.display(), link.display()),
        None => slave.display().to_string(),
    };
    let s = devices.scenario();
    let sp = &s.sensors;
    let mounting_text = crate::config::mounting_toml(
        &args
            .mounting
            .unwrap_or_else(|| args.ahrs_protocol.default_mounting()),
    );
    super::print_stdout(&format!(
        "AHRS ({ahrs_protocol} protocol) on {ahrs_line}\n\
         tracker ({tracker_protocol} protocol) on {addr}\n\
         scenario {name:?}, seed {seed}, {dur} s, AHRS {ar} Hz, tracker {tr} Hz, {looping}\n\
         point `trackfuse run` at them with, in its config:\n\
         \x20 [tracker]\n\
         \x20 connect = \"{addr}\"\n\
         \x20 protocol = \"{tracker_protocol}\"\n\
         \x20 unit = \"{unit}\"\n\
         \x20 [ahrs]\n\
         \x20 device = \"{device}\"\n\
         \x20 protocol = \"{ahrs_protocol}\"\n\
         \x20 mounting = {mounting}\n\
         (`trackfuse simulate --scenario {name} --seed {seed} --out DIR` writes the matching \
         [site], [alignment] and [fusion] to DIR/config.toml; or let `trackfuse run` start \
         the devices itself with a [simulator] table)\n",
        addr = devices.tracker_addr(),
        name = s.name,
        seed = s.seed,
        dur = s.duration_s,
        ar = sp.ahrs_rate_hz,
        tr = sp.tracker_rate_hz,
        looping = if devices.looping() {
            "looping"
        } else {
            "played once"
        },
        unit = args.tracker_unit.as_str(),
        ahrs_protocol = args.ahrs_protocol.as_str(),
        tracker_protocol = args.tracker_protocol.as_str(),
        mounting = mounting_text,
        device = ahrs_path.display(),
    ))?;
    while !stop.load(Ordering::Relaxed) && !devices.finished() {
        std::thread::sleep(Duration::from_millis(20));
    }
    devices.stop();
    signals.finish();
    Ok(())
}

/// `simulate --serve --play DIR`: plays the captures in DIR until their
/// end (or SIGINT or SIGTERM).
fn play(args: &SimulateArgs, dir: &Path) -> Result<(), CliError> {
    let stop = Arc::new(AtomicBool::new(false));
    let signals = watch_signals(Arc::clone(&stop))?;
    let options = PlayerOptions {
        ahrs_link: args.ahrs_link.clone(),
        tracker_listen: args.tracker_listen,
    };
    let player = CapturePlayer::start_dir(dir, options)
        .map_err(|e| CliError::Runtime(anyhow::anyhow!("cannot play the captures: {e}")))?;
    super::print_stdout(&format!(
        "playing the captures in {dir}: AHRS on {ahrs}, tracker on {addr}, {dur:.1} s from \
         when both are open\n\
         point `trackfuse run` at them (the recording's config, with \
         tracker.connect = \"{addr}\" and ahrs.device = \"{ahrs}\")\n",
        dir = dir.display(),
        ahrs = player.ahrs_path().display(),
        addr = player.tracker_addr(),
        dur = player.duration().as_secs_f64(),
    ))?;
    while !stop.load(Ordering::Relaxed) && !player.finished() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let stats = player.stats();
    player.stop();
    signals.finish();
    super::print_stdout(&format!(
        "played: AHRS {} reads ({} dropped), tracker {} reads ({} dropped)\n",
        stats.ahrs_records_played,
        stats.ahrs_records_dropped,
        stats.tracker_records_played,
        stats.tracker_records_dropped
    ))
}

/// The thread that waits for SIGINT or SIGTERM.
struct SignalWatch {
    done: tokio::sync::oneshot::Sender<()>,
    thread: std::thread::JoinHandle<()>,
}

impl SignalWatch {
    /// Ends the thread (if no signal came) and waits for it.
    fn finish(self) {
        let _ = self.done.send(());
        let _ = self.thread.join();
    }
}

/// Sets `stop` on SIGINT or SIGTERM, from a tiny current-thread tokio
/// runtime on a thread of its own (the handlers are installed before this
/// returns).
fn watch_signals(stop: Arc<AtomicBool>) -> Result<SignalWatch, CliError> {
    use tokio::signal::unix::{SignalKind, signal};
    let runtime_error =
        |e: std::io::Error| CliError::Runtime(anyhow::anyhow!("cannot watch for signals: {e}"));
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_io()
        .build()
        .map_err(runtime_error)?;
    let (mut int, mut term) = {
        let _guard = rt.enter();
        (
            signal(SignalKind::interrupt()).map_err(runtime_error)?,
            signal(SignalKind::terminate()).map_err(runtime_error)?,
        )
    };
    let (done, mut done_rx) = tokio::sync::oneshot::channel::<()>();
    let thread = std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            rt.block_on(async {
                tokio::select! {
                    _ = int.recv() => {}
                    _ = term.recv() => {}
                    _ = &mut done_rx => return,
                }
                stop.store(true, Ordering::Relaxed);
            });
        })
        .map_err(runtime_error)?;
    Ok(SignalWatch { done, thread })
}

/// A file that starts with a `#` provenance line (the readers skip it).
fn create(path: &Path, provenance: &str) -> anyhow::Result<BufWriter<File>> {
    let mut w = BufWriter::new(
        File::create(path).with_context(|| format!("cannot create {}", path.display()))?,
    );
    writeln!(w, "{provenance}")?;
    Ok(w)
}

/// Writes the scenario's recording, truth and config into `dir`.
pub fn write_scenario(scenario: &Scenario, dir: &Path) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let sim = scenario.run();
    let header = format!(
        "# simulated by trackfuse {} (scenario {}, seed {})",
        env!("CARGO_PKG_VERSION"),
        scenario.name,
        scenario.seed
    );
    let mut a = AhrsWriter::new(create(&dir.join("A.csv"), &header)?)?;
    for s in &sim.ahrs {
        a.write(s)?;
    }
    a.finish()?;
    let mut t = TrackerWriter::new(create(&dir.join("T.csv"), &header)?)?;
    for r in &sim.tracker {
        t.write(r)?;
    }
    t.finish()?;
    let mut w = TruthWriter::new(create(&dir.join("truth.csv"), &header)?)?;
    for (s, tr) in sim.ahrs.iter().zip(&sim.truth) {
        w.write(&TruthRow {
            t: s.t,
            position: tr.reflector_n,
            velocity: tr.reflector_v_n,
            attitude: tr.attitude,
            occluded: tr.occluded,
        })?;
    }
    w.finish()?;
    std::fs::write(dir.join("config.toml"), scenario.config_toml())
        .with_context(|| format!("cannot write {}/config.toml", dir.display()))?;
    Ok(())
}
