//! `trackfuse run`: wires the tasks together on one tokio thread and runs
//! until SIGTERM or SIGINT.
//!
//! One thread is enough and is the fastest: a sample costs one reactor
//! wake-up, one `read(2)`, the fusion and one `sendto(2)` per due
//! destination, with no cross-thread hand-off (the channels between the
//! tasks are bounded and never waited on by the sender). The recorder and
//! the simulated devices, which may block, have threads of their own.

use std::io::Read as _;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context as _, anyhow};
use tokio::signal::unix::{SignalKind, signal};
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;

use crate::config::{Config, OutputConfig};
use crate::error::CliError;
use crate::service::ahrs_serial::{self, AhrsSettings};
use crate::service::capture::{CaptureHeaders, CaptureRecorder, CaptureTap};
use crate::service::clock::HostClock;
use crate::service::fusion::{FusionSettings, FusionTask};
use crate::service::mqtt::MqttHandle;
use crate::service::notify::{Notifier, Watchdog};
use crate::service::publisher::{self, Publisher};
use crate::service::recorder::Recorder;
use crate::service::status::{Status, Totals, status_line};
use crate::service::tracker_tcp::{self, TrackerSettings};
use crate::service::{ESTIMATE_CHANNEL, SOURCE_CHANNEL, logging};
use crate::sim::devices::{DeviceOptions, SimulatedDevices};
use trackfuse_core::conventions::rotation_angle_between;
use trackfuse_core::engine::{Engine, Estimates};
use trackfuse_core::fused::Mode;
use trackfuse_core::rewind::RewindingEngine;
use trackfuse_protocol::subscriptions::SubscriptionTable;

/// Status line interval on a terminal; under systemd once a minute (the
/// journal is not a terminal to watch).
pub const STATUS_INTERVAL: Duration = Duration::from_secs(1);
pub const STATUS_INTERVAL_JOURNAL: Duration = Duration::from_secs(60);

/// What the daemon derives from a config before a task runs, and again at
/// every reload, in the units its tasks use. Every conversion is checked:
/// a config that passes validation always plans (its ranges see to it, and
/// a property test over generated configs checks it), and one that did not
/// would be refused here, never abort a task.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    pub engine: trackfuse_core::engine::EngineConfig,
    /// `[alignment]` and the timer period of the AHRS-silent stream.
    pub fusion: FusionSettings,
    pub tracker_latency_ns: i64,
    pub ahrs_latency_ns: i64,
}

/// The [`Plan`] of `config`, or what does not convert (a key and its
/// value). Also checks the conversions that tasks make themselves from the
/// config (the subscription lease, the telegram and MQTT periods).
pub fn plan(config: &Config) -> Result<Plan, String> {
    use crate::config::{nanos_from_ms, nanos_from_secs, period_of_rate, ranges};
    let engine = config.try_engine_config()?;
    let o = &config.output;
    let bad = |key: &str, value: f64| format!("{key} = {value:?} does not convert to a time");
    let period =
        period_of_rate(o.rate_hz).ok_or_else(|| bad(ranges::OUTPUT_RATE_HZ.key, o.rate_hz))?;
    // The subscription table converts the lease and the publisher the
    // period to nanoseconds themselves.
    nanos_from_secs(o.lease_s).ok_or_else(|| bad(ranges::OUTPUT_LEASE_S.key, o.lease_s))?;
    nanos_from_secs(period.as_secs_f64())
        .filter(|&ns| ns > 0)
        .ok_or_else(|| bad(ranges::OUTPUT_RATE_HZ.key, o.rate_hz))?;
    if let Some(m) = &config.mqtt {
        period_of_rate(m.rate_hz).ok_or_else(|| bad(ranges::MQTT_RATE_HZ.key, m.rate_hz))?;
    }
    let latency = |key: &str, ms: f64| nanos_from_ms(ms).ok_or_else(|| bad(key, ms));
    Ok(Plan {
        engine,
        fusion: FusionSettings {
            c_g_n: config.alignment.c_g_n,
            period,
        },
        tracker_latency_ns: latency(ranges::TRACKER_LATENCY_MS.key, config.tracker.latency_ms)?,
        ahrs_latency_ns: latency(ranges::AHRS_LATENCY_MS.key, config.ahrs.latency_ms)?,
    })
}

/// Runs the daemon until a signal stops it.
pub fn run(config: Config, config_path: &Path) -> Result<(), CliError> {
    let plan =
        plan(&config).map_err(|e| CliError::Usage(format!("{}: {e}", config_path.display())))?;
    logging::init();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Runtime(anyhow!("cannot start the runtime: {e}")))?;
    let result = runtime.block_on(serve(config, plan, config_path.to_path_buf()));
    runtime.shutdown_timeout(Duration::from_millis(200));
    // The last lines out, unless stderr is stuck (then at most 0.5 s).
    logging::flush();
    result.map_err(CliError::Runtime)
}

/// A secret key for the subscription cookies, from the OS generator.
fn mac_key() -> anyhow::Result<[u8; 16]> {
    let mut key = [0u8; 16];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut key))
        .context("cannot read /dev/urandom for the cookie key")?;
    Ok(key)
}

/// The daemon's life: start every task, serve until SIGTERM or SIGINT
/// (reloading at SIGHUP), stop them in order.
async fn serve(config: Config, plan: Plan, config_path: PathBuf) -> anyhow::Result<()> {
    let clock = HostClock::new();
    let status = Arc::new(Status::default());
    let notifier = Arc::new(Notifier::from_env().unwrap_or_else(|e| {
        tracing::warn!("{e}; no systemd notifications");
        Notifier::disabled()
    }));

    let devices = start_simulated_devices(&config)?;
    let (tracker_addr, ahrs_path) = match &devices {
        Some(d) => (d.tracker_addr(), d.ahrs_path()),
        None => (config.tracker.connect, config.ahrs.device.clone()),
    };

    let socket = publisher::bind(&config.output)
        .with_context(|| format!("cannot open output.listen {}", config.output.listen))?;
    let table = SubscriptionTable::new(&(&config.output).into(), mac_key()?);
    let publisher = Publisher::new(socket, table, &config.output, clock, status.clone())?;
    let listen = publisher.local_addr()?;

    survive_file_size_limit()?;
    let recorders = start_recorders(&config, &plan, &config_path, &status)?;
    let sources = Sources {
        tracker_addr,
        ahrs_path,
    };
    let shared = Shared {
        clock,
        status: status.clone(),
        notifier: notifier.clone(),
    };
    let (tasks, capture) = spawn_tasks(&config, &plan, &shared, publisher, recorders, &sources)?;
    log_running(&config, &sources, listen);

    // READY=1 once every task runs: the UDP socket is bound (above), and
    // one yield lets the source tasks make their first attempt (the AHRS
    // device opened or found missing, the tracker connection started; its
    // outcome is not awaited: an absent tracker is not a failed start).
    tokio::task::yield_now().await;
    notifier.ready(&format!("running: telegrams on {listen}"));
    let status_task = tokio::spawn(status_loop(
        status.clone(),
        clock,
        devices.clone(),
        notifier.clone(),
    ));

    serve_signals(config, &config_path, &tasks, &notifier, listen).await?;
    notifier.stopping();
    stop(tasks, status_task, capture, devices).await;
    Ok(())
}

/// `[simulator]`: the simulated devices, started, or `None` to use the
/// configured ones.
fn start_simulated_devices(config: &Config) -> anyhow::Result<Option<Arc<SimulatedDevices>>> {
    let Some(sim) = &config.simulator else {
        return Ok(None);
    };
    let options = DeviceOptions {
        tracker_listen: SocketAddr::from(([127, 0, 0, 1], 0)),
        tracker_unit: config.tracker.unit,
        // The simulated devices speak what the config reads, and the AHRS
        // sits as the config says it is mounted.
        tracker_protocol: config.tracker.protocol,
        ahrs_protocol: config.ahrs.protocol,
        ahrs_c_s_b: config.ahrs.c_s_b(),
        ..DeviceOptions::default()
    };
    let d = SimulatedDevices::from_config(sim, options)
        .map_err(|e| anyhow!("cannot start the simulated devices: {e}"))?;
    tracing::info!(
        "simulator: scenario {:?} (seed {}), AHRS on {}, tracker on {}",
        sim.scenario,
        sim.seed,
        d.ahrs_path().display(),
        d.tracker_addr()
    );
    Ok(Some(Arc::new(d)))
}

/// A file-size limit (LimitFSIZE=, ulimit -f) sends SIGXFSZ to a write
/// past it, whose default action kills the process: handled, the write
/// fails with EFBIG instead, and the recorder counts and retries it like a
/// full disk.
fn survive_file_size_limit() -> anyhow::Result<()> {
    let mut xfsz =
        signal(SignalKind::from_raw(nix::libc::SIGXFSZ)).context("cannot handle SIGXFSZ")?;
    tokio::spawn(async move { while xfsz.recv().await.is_some() {} });
    Ok(())
}

/// What `[record]` asks for, running on threads of their own.
struct Recorders {
    /// A.csv and T.csv, written with what the fusion task hands it.
    fused: Option<Recorder>,
    /// The device captures (`raw = true`) and the taps the two sources
    /// write their reads into.
    capture: Option<CaptureRecorder>,
    ahrs_tap: Option<CaptureTap>,
    tracker_tap: Option<CaptureTap>,
}

/// Starts the recorders. They make their session directory on their own
/// threads: a directory that cannot be made is their warning and a health
/// gauge, never a reason not to start.
fn start_recorders(
    config: &Config,
    plan: &Plan,
    config_path: &Path,
    status: &Arc<Status>,
) -> anyhow::Result<Recorders> {
    let session = config
        .record
        .as_ref()
        .map(|r| Arc::new(crate::service::recording::Session::new(&r.dir)));
    let fused = match &session {
        Some(session) => {
            let provenance = format!(
                "recorded by trackfuse {} run --config {}; times are the daemon's (UNIX s on the monotonic clock)",
                env!("CARGO_PKG_VERSION"),
                config_path.display()
            );
            Some(
                Recorder::start(
                    session.clone(),
                    &provenance,
                    &Estimates::prior(&plan.engine),
                    status.clone(),
                )
                .context("cannot start the recorder thread")?,
            )
        }
        None => None,
    };

    let (capture, ahrs_tap, tracker_tap) = match (&config.record, &session) {
        (Some(r), Some(session)) if r.raw => {
            let headers = CaptureHeaders {
                ahrs_protocol: config.ahrs.protocol.as_str().to_string(),
                tracker_protocol: config.tracker.protocol.as_str().to_string(),
                tracker_unit: config.tracker.unit.as_str().to_string(),
                provenance: format!(
                    "recorded by trackfuse {} run --config {}",
                    env!("CARGO_PKG_VERSION"),
                    config_path.display()
                ),
            };
            let (rec, a, t) = CaptureRecorder::start(session.clone(), headers, status.clone())
                .context("cannot start the capture thread")?;
            (Some(rec), Some(a), Some(t))
        }
        _ => (None, None, None),
    };
    Ok(Recorders {
        fused,
        capture,
        ahrs_tap,
        tracker_tap,
    })
}

/// Where the sources read from: the configured devices, or the simulated
/// ones.
struct Sources {
    tracker_addr: SocketAddr,
    ahrs_path: PathBuf,
}

/// What every task is given: the host clock, the counters, systemd.
struct Shared {
    clock: HostClock,
    status: Arc<Status>,
    notifier: Arc<Notifier>,
}

/// The running tasks, and the senders a reload goes through.
struct Tasks {
    publisher: JoinHandle<()>,
    /// Ends when its channel closes, handing back the recorder.
    fusion: JoinHandle<Option<Recorder>>,
    tracker: JoinHandle<()>,
    ahrs: JoinHandle<()>,
    /// Held for the daemon's life (the endpoint ends with the runtime).
    _health: Option<JoinHandle<()>>,
    mqtt: Option<MqttHandle>,
    fusion_reload: watch::Sender<FusionSettings>,
    output_reload: watch::Sender<OutputConfig>,
}

/// Spawns the fusion task, the publisher, the two sources, the health
/// endpoint and the MQTT publisher; returns them and the capture recorder
/// (finished at the stop).
fn spawn_tasks(
    config: &Config,
    plan: &Plan,
    shared: &Shared,
    publisher: Publisher,
    recorders: Recorders,
    sources: &Sources,
) -> anyhow::Result<(Tasks, Option<CaptureRecorder>)> {
    let Shared {
        clock,
        status,
        notifier,
    } = shared;
    let clock = *clock;
    let (source_tx, source_rx) = mpsc::channel(SOURCE_CHANNEL);
    let (estimate_tx, estimate_rx) = mpsc::channel(ESTIMATE_CHANNEL);
    let engine = RewindingEngine::new(Engine::new(plan.engine.clone()));
    let (fusion_reload, fusion_reload_rx) = watch::channel(plan.fusion);
    let (output_reload, output_reload_rx) = watch::channel(config.output.clone());
    let fusion = FusionTask::new(
        engine,
        clock,
        status.clone(),
        estimate_tx,
        recorders.fused,
        plan.fusion.period,
    )
    .with_reload(fusion_reload_rx)
    .with_watchdog(Watchdog::new(notifier.clone()))
    .with_latency_subtracted(config.tracker.latency_ms);
    let publisher = publisher.with_reload(output_reload_rx);

    let publisher_task = tokio::spawn(publisher.run(estimate_rx));
    let fusion_task = tokio::spawn(fusion.run(source_rx));
    let tracker = TrackerSettings {
        connect: sources.tracker_addr,
        protocol: config.tracker.protocol,
        unit: config.tracker.unit,
        latency_ns: plan.tracker_latency_ns,
        capture: recorders.tracker_tap,
    };
    let ahrs = AhrsSettings {
        path: sources.ahrs_path.clone(),
        baud: config.ahrs.baud,
        c_s_b: config.ahrs.c_s_b(),
        latency_ns: plan.ahrs_latency_ns,
        protocol: config.ahrs.protocol,
        gravity: plan.engine.earth.gravity,
        capture: recorders.ahrs_tap,
    };
    let tracker_task = tokio::spawn(tracker_tcp::run(
        tracker,
        source_tx.clone(),
        clock,
        status.clone(),
    ));
    let ahrs_task = tokio::spawn(ahrs_serial::run(ahrs, source_tx, clock, status.clone()));
    let health = crate::service::health::start(
        config.health.as_ref(),
        status.clone(),
        clock,
        config.output.destinations.len() + config.output.sick_destinations.len(),
    );
    let mqtt = match &config.mqtt {
        Some(m) => Some(crate::service::mqtt::start(m, status.clone(), clock)?),
        None => None,
    };
    let tasks = Tasks {
        publisher: publisher_task,
        fusion: fusion_task,
        tracker: tracker_task,
        ahrs: ahrs_task,
        _health: health,
        mqtt,
        fusion_reload,
        output_reload,
    };
    Ok((tasks, recorders.capture))
}

/// The line that says the daemon runs, and with what.
fn log_running(config: &Config, sources: &Sources, listen: SocketAddr) {
    tracing::info!(
        "trackfuse {} running: AHRS {} ({} baud), tracker {}, telegrams on {} at {} Hz{}{}",
        env!("CARGO_PKG_VERSION"),
        sources.ahrs_path.display(),
        config.ahrs.baud,
        sources.tracker_addr,
        listen,
        config.output.rate_hz,
        if config.output.auth_key.is_some() {
            " (authenticated)"
        } else {
            ""
        },
        static_destinations(config)
    );
}

/// Waits for SIGTERM or SIGINT; each SIGHUP in between re-reads the
/// config file and applies it ([`reload`]). `config` is what runs.
async fn serve_signals(
    config: Config,
    config_path: &Path,
    tasks: &Tasks,
    notifier: &Notifier,
    listen: SocketAddr,
) -> anyhow::Result<()> {
    let mut running = config;
    let mut sigterm = signal(SignalKind::terminate()).context("cannot handle SIGTERM")?;
    let mut sigint = signal(SignalKind::interrupt()).context("cannot handle SIGINT")?;
    let mut sighup = signal(SignalKind::hangup()).context("cannot handle SIGHUP")?;
    loop {
        tokio::select! {
            _ = sigterm.recv() => { tracing::info!("SIGTERM: stopping"); break; }
            _ = sigint.recv() => { tracing::info!("SIGINT: stopping"); break; }
            _ = sighup.recv() => {
                notifier.reloading();
                // Read and parsed off the runtime's one thread: the
                // fusion task never waits for the disk.
                let path = config_path.to_path_buf();
                let loaded = tokio::task::spawn_blocking(move || crate::config::load(&path))
                    .await
                    .unwrap_or_else(|e| Err(vec![crate::error::InputError {
                        location: crate::error::Location::new(config_path, 0, 0),
                        field: String::new(),
                        message: format!("the reload task failed: {e}"),
                    }]));
                reload(config_path, loaded, &mut running, &tasks.fusion_reload, &tasks.output_reload);
                notifier.ready(&format!("running: telegrams on {listen}"));
            }
        }
    }
    Ok(())
}

/// Stops every task in order: the MQTT publisher asked first (OFFLINE goes
/// out to the broker while the rest stops), then the sources, so that the
/// fusion task ends and hands back the recorder, which flushes.
async fn stop(
    tasks: Tasks,
    status_task: JoinHandle<()>,
    capture: Option<CaptureRecorder>,
    devices: Option<Arc<SimulatedDevices>>,
) {
    let mqtt_stopped = tasks.mqtt.map(|m| m.stop(Duration::from_millis(500)));

    tasks.tracker.abort();
    tasks.ahrs.abort();
    status_task.abort();
    let recorder = tokio::time::timeout(Duration::from_millis(300), tasks.fusion)
        .await
        .ok()
        .and_then(Result::ok)
        .flatten();
    tasks.publisher.abort();
    // A recording that could not be completed (the disk still full) is
    // logged with what was lost; it does not make the stop a failure.
    if let Some(r) = recorder {
        let dir = r.dir().to_path_buf();
        if let Err(e) = r.finish() {
            tracing::error!("recording in {} incomplete: {e}", dir.display());
        }
    }
    if let Some(c) = capture
        && let Err(e) = c.finish()
    {
        tracing::error!("device captures incomplete: {e}");
    }
    if let Some(Ok(d)) = devices.map(Arc::try_unwrap) {
        d.stop();
    }
    if let Some(stopped) = mqtt_stopped
        && !stopped.await
    {
        tracing::warn!(
            "MQTT: no clean disconnect within 500 ms; the broker will send the last will"
        );
    }
}

/// SIGHUP: takes the re-read config file and applies what can change while
/// running (`docs/operations.md`, "Reloading"): the alignment to the
/// engine (filter state kept) and `[output]` except `listen` to the
/// publisher (subscribers kept), over the watch channels. A file that does
/// not load changes nothing; changed sections that need a restart are
/// named and left as they run. `running` becomes what now runs.
fn reload(
    path: &Path,
    loaded: Result<Config, Vec<crate::error::InputError>>,
    running: &mut Config,
    fusion: &watch::Sender<FusionSettings>,
    output: &watch::Sender<OutputConfig>,
) {
    let Some((new, new_plan)) = plan_reload(path, loaded) else {
        return;
    };
    warn_restart_only(&new, running);
    let mut changed = Vec::new();
    if new.alignment != running.alignment {
        let angle = rotation_angle_between(&running.alignment.c_g_n, &new.alignment.c_g_n);
        changed.push(format!(
            "alignment (C_g^n turned by {:.4} deg)",
            angle.to_degrees()
        ));
        running.alignment = new.alignment;
    }
    apply_output(new.output, running, output, &mut changed);
    // The new alignment (now running's) and the new output's period.
    fusion.send_if_modified(|s| {
        let modified = *s != new_plan.fusion;
        *s = new_plan.fusion;
        modified
    });
    tracing::info!(
        "SIGHUP: reloaded {}: {}",
        path.display(),
        if changed.is_empty() {
            "nothing to apply".to_string()
        } else {
            format!("applied {}", changed.join(", "))
        }
    );
}

/// The re-read config and its [`Plan`]; `None`, after logging why, when
/// it does not load or would not start (what a reload applies is planned
/// like a start).
fn plan_reload(
    path: &Path,
    loaded: Result<Config, Vec<crate::error::InputError>>,
) -> Option<(Config, Plan)> {
    let planned = loaded.and_then(|c| match plan(&c) {
        Ok(p) => Ok((c, p)),
        Err(e) => Err(vec![crate::error::InputError {
            location: crate::error::Location::new(path, 1, 1),
            field: String::new(),
            message: e,
        }]),
    });
    match planned {
        Ok(c) => Some(c),
        Err(errors) => {
            // The first few: a file of a million mistakes must not flood
            // the journal.
            let listed = crate::error::MAX_LISTED_ERRORS;
            for e in errors.iter().take(listed) {
                tracing::error!("reload: {e}");
            }
            if errors.len() > listed {
                tracing::error!("reload: {} more error(s) not listed", errors.len() - listed);
            }
            tracing::error!(
                "SIGHUP: {} not reloaded ({} error(s)); running unchanged",
                path.display(),
                errors.len()
            );
            None
        }
    }
}

/// Names what changed in the file but only a restart applies.
fn warn_restart_only(new: &Config, running: &Config) {
    let restart_only: Vec<&str> = [
        ("[site]", new.site != running.site),
        ("[fusion]", new.fusion != running.fusion),
        ("[tracker]", new.tracker != running.tracker),
        ("[ahrs]", new.ahrs != running.ahrs),
        ("[simulator]", new.simulator != running.simulator),
        ("[record]", new.record != running.record),
        ("[mqtt]", new.mqtt != running.mqtt),
    ]
    .into_iter()
    .filter_map(|(name, differs)| differs.then_some(name))
    .collect();
    if !restart_only.is_empty() {
        tracing::warn!(
            "reload: {} changed in the file but cannot change while running; the old values stay until a restart",
            restart_only.join(", ")
        );
    }
    if new.output.listen != running.output.listen {
        tracing::warn!(
            "reload: output.listen changed to {}, but re-binding would drop every subscriber; still on {} until a restart",
            new.output.listen,
            running.output.listen
        );
    }
    if (&new.output.auth_key_file, &new.output.auth_key)
        != (&running.output.auth_key_file, &running.output.auth_key)
    {
        tracing::warn!(
            "reload: output.auth_key_file or its key changed, but every subscriber holds the running key; it stays until a restart"
        );
    }
}

/// Hands the publisher the new `[output]`, but for `listen` and the key
/// (which keep running's), and notes each key that changed in `changed`.
fn apply_output(
    new: OutputConfig,
    running: &mut Config,
    output: &watch::Sender<OutputConfig>,
    changed: &mut Vec<String>,
) {
    let mut out = new;
    out.listen = running.output.listen;
    out.auth_key_file = running.output.auth_key_file.clone();
    out.auth_key = running.output.auth_key.clone();
    let (o, r) = (&out, &running.output);
    for (key, differs) in [
        ("rate_hz", o.rate_hz != r.rate_hz),
        ("lease_s", o.lease_s != r.lease_s),
        ("max_subscribers", o.max_subscribers != r.max_subscribers),
        ("max_per_host", o.max_per_host != r.max_per_host),
        ("allow", o.allow != r.allow),
        ("destinations", o.destinations != r.destinations),
        (
            "sick_destinations",
            o.sick_destinations != r.sick_destinations,
        ),
        ("multicast_ttl", o.multicast_ttl != r.multicast_ttl),
        (
            "multicast_interface",
            o.multicast_interface != r.multicast_interface,
        ),
        ("multicast_loop", o.multicast_loop != r.multicast_loop),
    ] {
        if differs {
            changed.push(format!("output.{key}"));
        }
    }
    if out != running.output {
        running.output = out;
        output.send_replace(running.output.clone());
    }
}

fn static_destinations(config: &Config) -> String {
    let d = &config.output.destinations;
    if d.is_empty() {
        return String::new();
    }
    let list: Vec<String> = d
        .iter()
        .map(|a| {
            if publisher::is_multicast(a) {
                format!("{a} (multicast, TTL {})", config.output.multicast_ttl)
            } else {
                a.to_string()
            }
        })
        .collect();
    format!(", static destinations {}", list.join(", "))
}

async fn status_loop(
    status: Arc<Status>,
    clock: HostClock,
    devices: Option<Arc<SimulatedDevices>>,
    notifier: Arc<Notifier>,
) {
    let interval = if std::env::var_os("JOURNAL_STREAM").is_some() {
        STATUS_INTERVAL_JOURNAL
    } else {
        STATUS_INTERVAL
    };
    let mut ticker = tokio::time::interval(interval);
    ticker.tick().await;
    let mut before = Totals::read(&status.metrics, clock.now());
    loop {
        ticker.tick().await;
        let now = Totals::read(&status.metrics, clock.now());
        let snap = status.snapshot();
        let truth_error = match (&devices, snap.state, snap.ahrs_device_t) {
            (Some(d), Some(s), Some(t)) if s.mode != Mode::Invalid => {
                // A device without a clock of its own (WIT-motion) is
                // stamped on arrival: its device time is then the host
                // time since the simulator started playing.
                let device_s = if status
                    .metrics
                    .ahrs_clock_mapped
                    .load(std::sync::atomic::Ordering::Relaxed)
                {
                    t.as_secs_f64()
                } else {
                    t.secs_since(clock.at(d.started()))
                };
                d.truth_at_device_time(device_s)
                    .map(|truth| (truth.reflector_n - s.position).norm())
            }
            _ => None,
        };
        let line = status_line(&status, now, before, truth_error);
        tracing::info!("{line}");
        // `systemctl status` shows one line: mode and position, input
        // rates, subscribers.
        notifier.status(&line.split(" | ").take(3).collect::<Vec<_>>().join(" | "));
        before = now;
    }
}
