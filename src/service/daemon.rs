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

use crate::config::Config;
use crate::core::engine::{Engine, Mode};
use crate::core::rewind::RewindingEngine;
use crate::error::CliError;
use crate::protocol::subscriptions::SubscriptionTable;
use crate::service::ahrs_serial::{self, AhrsSettings};
use crate::service::capture::CaptureRecorder;
use crate::service::clock::HostClock;
use crate::service::fusion::{FusionSettings, FusionTask};
use crate::service::notify::{Notifier, Watchdog};
use crate::service::publisher::{self, Publisher};
use crate::service::recorder::Recorder;
use crate::service::status::{Status, Totals, status_line};
use crate::service::tracker_tcp::{self, TrackerSettings};
use crate::service::{ESTIMATE_CHANNEL, SOURCE_CHANNEL, logging};
use crate::sim::devices::{DeviceOptions, SimulatedDevices};

/// Status line interval on a terminal; under systemd once a minute (the
/// journal is not a terminal to watch).
pub const STATUS_INTERVAL: Duration = Duration::from_secs(1);
pub const STATUS_INTERVAL_JOURNAL: Duration = Duration::from_secs(60);

/// Runs the daemon until a signal stops it.
pub fn run(config: Config, config_path: &Path) -> Result<(), CliError> {
    logging::init();
    if !ahrs_serial::supports(config.ahrs.protocol) {
        return Err(CliError::Usage(format!(
            "{}: ahrs.protocol {:?} is not supported by this version of the daemon yet; use \"text\" or \"witmotion\"",
            config_path.display(),
            config.ahrs.protocol.as_str()
        )));
    }
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Runtime(anyhow!("cannot start the runtime: {e}")))?;
    let result = runtime.block_on(serve(config, config_path.to_path_buf()));
    runtime.shutdown_timeout(Duration::from_millis(200));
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

async fn serve(config: Config, config_path: PathBuf) -> anyhow::Result<()> {
    let clock = HostClock::new();
    let status = Arc::new(Status::default());
    let notifier = Arc::new(Notifier::from_env().unwrap_or_else(|e| {
        tracing::warn!("{e}; no systemd notifications");
        Notifier::disabled()
    }));

    let devices = match &config.simulator {
        Some(sim) => {
            let options = DeviceOptions {
                tracker_listen: SocketAddr::from(([127, 0, 0, 1], 0)),
                tracker_unit: config.tracker.unit,
                // The simulated devices speak what the config reads, and
                // the AHRS sits as the config says it is mounted.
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
            Some(Arc::new(d))
        }
        None => None,
    };
    let (tracker_addr, ahrs_path) = match &devices {
        Some(d) => (d.tracker_addr(), d.ahrs_path()),
        None => (config.tracker.connect, config.ahrs.device.clone()),
    };

    let socket = publisher::bind(&config.output)
        .with_context(|| format!("cannot open output.listen {}", config.output.listen))?;
    let table = SubscriptionTable::new(&config.output, mac_key()?);
    let publisher = Publisher::new(socket, table, &config.output, clock, status.clone())?;
    let listen = publisher.local_addr()?;

    let recorder = match &config.record {
        Some(r) => {
            let provenance = format!(
                "recorded by trackfuse {} run --config {}; times are the daemon's (UNIX s on the monotonic clock)",
                env!("CARGO_PKG_VERSION"),
                config_path.display()
            );
            let rec = Recorder::start(&r.dir, &provenance, status.clone())
                .with_context(|| format!("cannot record into {}", r.dir.display()))?;
            tracing::info!("recording into {}", r.dir.display());
            Some(rec)
        }
        None => None,
    };

    let (capture, ahrs_tap, tracker_tap) = match &config.record {
        Some(r) if r.raw => {
            let provenance = format!(
                "recorded by trackfuse {} run --config {}",
                env!("CARGO_PKG_VERSION"),
                config_path.display()
            );
            let (rec, a, t) = CaptureRecorder::start(
                &r.dir,
                config.ahrs.protocol.as_str(),
                config.tracker.protocol.as_str(),
                config.tracker.unit.as_str(),
                &provenance,
                status.clone(),
            )
            .with_context(|| format!("cannot record captures into {}", r.dir.display()))?;
            (Some(rec), Some(a), Some(t))
        }
        _ => (None, None, None),
    };

    let (source_tx, source_rx) = mpsc::channel(SOURCE_CHANNEL);
    let (estimate_tx, estimate_rx) = mpsc::channel(ESTIMATE_CHANNEL);
    let engine = RewindingEngine::new(Engine::new(config.engine_config()));
    let (fusion_reload, fusion_reload_rx) = watch::channel(fusion_settings(&config));
    let (output_reload, output_reload_rx) = watch::channel(config.output.clone());
    let fusion = FusionTask::new(
        engine,
        clock,
        status.clone(),
        estimate_tx,
        recorder,
        config.output.rate_hz,
    )
    .with_reload(fusion_reload_rx)
    .with_watchdog(Watchdog::new(notifier.clone()));
    let publisher = publisher.with_reload(output_reload_rx);

    let publisher_task = tokio::spawn(publisher.run(estimate_rx));
    let fusion_task = tokio::spawn(fusion.run(source_rx));
    let tracker = TrackerSettings {
        connect: tracker_addr,
        protocol: config.tracker.protocol,
        unit: config.tracker.unit,
        latency_ns: (config.tracker.latency_ms * 1e6).round() as i64,
        capture: tracker_tap,
    };
    let ahrs = AhrsSettings {
        path: ahrs_path.clone(),
        baud: config.ahrs.baud,
        c_s_b: config.ahrs.c_s_b(),
        latency_ns: (config.ahrs.latency_ms * 1e6).round() as i64,
        protocol: config.ahrs.protocol,
        gravity: config.engine_config().earth.gravity,
        capture: ahrs_tap,
    };
    let tracker_task = tokio::spawn(tracker_tcp::run(
        tracker,
        source_tx.clone(),
        clock,
        status.clone(),
    ));
    let ahrs_task = tokio::spawn(ahrs_serial::run(ahrs, source_tx, clock, status.clone()));
    let _health = crate::service::health::start(
        config.health.as_ref(),
        status.clone(),
        clock,
        config.output.destinations.len() + config.output.sick_destinations.len(),
    );
    let mqtt = match &config.mqtt {
        Some(m) => Some(crate::service::mqtt::start(m, status.clone(), clock)?),
        None => None,
    };

    tracing::info!(
        "trackfuse {} running: AHRS {} ({} baud), tracker {}, telegrams on {} at {} Hz{}{}",
        env!("CARGO_PKG_VERSION"),
        ahrs_path.display(),
        config.ahrs.baud,
        tracker_addr,
        listen,
        config.output.rate_hz,
        if config.output.auth_key.is_some() {
            " (authenticated)"
        } else {
            ""
        },
        static_destinations(&config)
    );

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
                let path = config_path.clone();
                let loaded = tokio::task::spawn_blocking(move || crate::config::load(&path))
                    .await
                    .unwrap_or_else(|e| Err(vec![crate::error::InputError {
                        location: crate::error::Location::new(&config_path, 0, 0),
                        field: String::new(),
                        message: format!("the reload task failed: {e}"),
                    }]));
                reload(&config_path, loaded, &mut running, &fusion_reload, &output_reload);
                notifier.ready(&format!("running: telegrams on {listen}"));
            }
        }
    }
    notifier.stopping();
    // Asked first: OFFLINE goes out to the broker while the rest stops.
    let mqtt_stopped = mqtt.map(|m| m.stop(Duration::from_millis(500)));

    // Stop the sources; the fusion task then ends (its channel closes) and
    // hands back the recorder, which flushes.
    tracker_task.abort();
    ahrs_task.abort();
    status_task.abort();
    let recorder = tokio::time::timeout(Duration::from_millis(300), fusion_task)
        .await
        .ok()
        .and_then(Result::ok)
        .flatten();
    publisher_task.abort();
    if let Some(r) = recorder {
        let dir = r.dir().to_path_buf();
        r.finish()
            .with_context(|| format!("recording into {} incomplete", dir.display()))?;
    }
    if let Some(c) = capture {
        c.finish().context("device captures incomplete")?;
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
    Ok(())
}

fn fusion_settings(config: &Config) -> FusionSettings {
    FusionSettings {
        c_g_n: config.alignment.c_g_n,
        rate_hz: config.output.rate_hz,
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
    output: &watch::Sender<crate::config::OutputConfig>,
) {
    let new = match loaded {
        Ok(c) => c,
        Err(errors) => {
            for e in &errors {
                tracing::error!("reload: {e}");
            }
            tracing::error!(
                "SIGHUP: {} not reloaded ({} error(s)); running unchanged",
                path.display(),
                errors.len()
            );
            return;
        }
    };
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
    let mut changed = Vec::new();
    if new.alignment != running.alignment {
        let turn = new.alignment.c_g_n * running.alignment.c_g_n.transpose();
        let angle = ((turn.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
        changed.push(format!(
            "alignment (C_g^n turned by {:.4} deg)",
            angle.to_degrees()
        ));
        running.alignment = new.alignment;
    }
    let mut out = new.output;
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
    fusion.send_if_modified(|s| {
        let new = fusion_settings(running);
        let modified = *s != new;
        *s = new;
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
