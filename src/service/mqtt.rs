//! `[mqtt]`: VDA 5050 to a fleet manager through an MQTT broker
//! (`docs/mqtt.md`; the messages are `crate::vda5050`).
//!
//! The task runs on a thread of its own with its own current-thread
//! runtime: TLS handshakes, JSON and the broker's pace never take time
//! from the fusion thread. It reads the newest estimate from the shared
//! status snapshot (the one the fusion task writes at every sample; a
//! copy under a lock held for nanoseconds), so the fusion never waits for
//! it and nothing queues: at each tick of `mqtt.rate_hz` the newest
//! estimate is published (QoS 0, not retained), or, while the broker is
//! unreachable, dropped and counted.
//!
//! Two tasks: one drives rumqttc's event loop (connects, reconnects with
//! the daemon's backoff, 100 ms doubling to 2 s with jitter, started again
//! only after a connection stayed up for [`STABLE_AFTER`], and publishes
//! `connection` ONLINE at every connection acknowledgement); the other
//! ticks and publishes. `connection` is retained at QoS 1: ONLINE on
//! connect, OFFLINE on a clean stop ([`MqttHandle::stop`], the SIGTERM
//! path), CONNECTIONBROKEN as the last will the broker sends when the
//! connection ends otherwise. Refused credentials are logged as such
//! (rate-limited) and retried like any other failure: never fatal.

use std::sync::atomic::{AtomicBool, Ordering::Relaxed};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::Context as _;
use rumqttc::{
    AsyncClient, ConnectReturnCode, ConnectionError, Event, EventLoop, LastWill, MqttOptions,
    Outgoing, Packet, QoS, TlsConfiguration, Transport,
};
use tokio::sync::{Notify, oneshot};

use crate::config::MqttConfig;
use crate::service::backoff::Backoff;
use crate::service::clock::HostClock;
use crate::service::ratelimit::RateLimit;
use crate::service::source::suppressed;
use crate::service::status::Status;
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::vda5050::{ConnectionState, Identity, Visualizer};

/// The task's counters; they live in `status` with the daemon's others, so
/// that `status` (and the health endpoint) need not name this module.
pub use crate::service::status::MqttMetrics;

/// Requests rumqttc may hold between the publisher and the socket: enough
/// for a visualization message, a connection message and a disconnect;
/// a full channel drops (and counts) the visualization message.
const REQUEST_CHANNEL: usize = 8;

/// MQTT keep-alive: a silent broker is taken as lost after 1.5 times this.
const KEEP_ALIVE: Duration = Duration::from_secs(5);

/// A failed connection attempt is logged at once, then at most this often
/// (with the count of those suppressed); so are losses of a connection
/// and the reconnections after them.
const CONNECT_LOG_PERIOD_NS: i64 = 10_000_000_000;

/// A connection counts as working, and the backoff starts again from its
/// first delay, once it has stayed up this long. Resetting at every
/// CONNACK would let a broker that accepts and then drops each connection
/// (a broken ACL, an overloaded bridge) draw a reconnection every 100 ms.
pub const STABLE_AFTER: Duration = Duration::from_secs(10);

/// The running task; [`MqttHandle::stop`] ends it.
pub struct MqttHandle {
    stop: oneshot::Sender<()>,
    done: oneshot::Receiver<()>,
}

impl MqttHandle {
    /// Publishes OFFLINE (when connected), disconnects cleanly, and waits
    /// at most `wait` for that; returns whether it finished in time. The
    /// stop is requested at once, when this is called.
    pub fn stop(self, wait: Duration) -> impl Future<Output = bool> {
        let _ = self.stop.send(());
        let done = self.done;
        async move { tokio::time::timeout(wait, done).await.is_ok() }
    }
}

/// What the two tasks share.
struct Shared {
    viz: Mutex<Visualizer>,
    metrics: Arc<MqttMetrics>,
    /// Set when the event loop has sent the DISCONNECT of a clean stop.
    disconnected: Notify,
    stopping: AtomicBool,
}

impl Shared {
    fn viz(&self) -> std::sync::MutexGuard<'_, Visualizer> {
        self.viz.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The broker as `host:port` for messages.
fn broker_name(c: &MqttConfig) -> String {
    if c.broker_host.contains(':') {
        format!("[{}]:{}", c.broker_host, c.broker_port)
    } else {
        format!("{}:{}", c.broker_host, c.broker_port)
    }
}

/// Reads the password and the TLS files and starts the task on its own
/// thread. An unreadable password file or a CA, certificate or key that
/// does not parse is an error naming the key and the file.
pub fn start(
    config: &MqttConfig,
    status: Arc<Status>,
    clock: HostClock,
) -> anyhow::Result<MqttHandle> {
    let options = mqtt_options(config)?;
    if password_in_clear(config) {
        tracing::warn!(
            "MQTT: mqtt.password_file is sent to broker {} in clear (no mqtt.tls_ca): anyone on the network path can read it",
            broker_name(config)
        );
    }
    let identity = Identity {
        interface_name: config.interface_name.clone(),
        manufacturer: config.manufacturer.clone(),
        serial_number: config.serial_number.clone(),
        version: config.version,
    };
    let viz = Visualizer::new(identity, config.map_id.clone(), config.map_transform);
    let metrics = Arc::new(MqttMetrics::default());
    // For the health endpoint.
    let _ = status.metrics.mqtt.set(metrics.clone());
    let shared = Arc::new(Shared {
        viz: Mutex::new(viz),
        metrics,
        disconnected: Notify::new(),
        stopping: AtomicBool::new(false),
    });
    let (stop_tx, stop_rx) = oneshot::channel();
    let (done_tx, done_rx) = oneshot::channel();
    let period = Duration::from_secs_f64(1.0 / config.rate_hz);
    let broker = broker_name(config);
    let username = config.username.clone();
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the MQTT runtime")?;
    std::thread::Builder::new()
        .name("trackfuse-mqtt".into())
        .spawn(move || {
            runtime.block_on(async move {
                let (client, eventloop) = AsyncClient::new(options, REQUEST_CHANNEL);
                let driver = tokio::spawn(drive(
                    eventloop,
                    client.clone(),
                    shared.clone(),
                    clock,
                    broker,
                    username,
                ));
                publish_loop(client, shared, status, clock, period, stop_rx).await;
                driver.abort();
                let _ = done_tx.send(());
            });
        })
        .context("cannot start the MQTT thread")?;
    Ok(MqttHandle {
        stop: stop_tx,
        done: done_rx,
    })
}

/// Whether the password goes to the broker in clear: a password and no
/// TLS (`mqtt.tls_ca`).
pub fn password_in_clear(c: &MqttConfig) -> bool {
    c.username.is_some() && c.password_file.is_some() && c.tls_ca.is_none()
}

/// The client options: broker, identity, keep-alive, credentials, TLS.
/// The last will is set by [`drive`] before every connection attempt.
fn mqtt_options(c: &MqttConfig) -> anyhow::Result<MqttOptions> {
    let mut o = MqttOptions::new(c.client_id.clone(), c.broker_host.clone(), c.broker_port);
    o.set_keep_alive(KEEP_ALIVE);
    // A new session each time: nothing from before a disconnection is
    // delivered after it (positions are never sent late).
    o.set_clean_session(true);
    if let Some(user) = &c.username {
        o.set_credentials(user.clone(), c.password()?);
    }
    if let Some(tls) = c.tls_config()? {
        o.set_transport(Transport::Tls(TlsConfiguration::Rustls(Arc::new(tls))));
    }
    Ok(o)
}

/// The CONNECTIONBROKEN last will, with the next `connection` headerId.
fn last_will(shared: &Shared, now: Timestamp) -> LastWill {
    let mut viz = shared.viz();
    let topic = viz.identity().topic("connection");
    let payload = viz.connection(ConnectionState::ConnectionBroken, now);
    LastWill::new(topic, payload, QoS::AtLeastOnce, true)
}

/// Why a connection failed, for a person.
fn describe(e: &ConnectionError, username: Option<&str>) -> String {
    match e {
        ConnectionError::ConnectionRefused(
            code @ (ConnectReturnCode::BadUserNamePassword | ConnectReturnCode::NotAuthorized),
        ) => format!(
            "the broker refused the credentials ({}) for mqtt.username {:?}; check mqtt.username and mqtt.password_file",
            if *code == ConnectReturnCode::NotAuthorized {
                "not authorized"
            } else {
                "bad username or password"
            },
            username.unwrap_or("")
        ),
        ConnectionError::ConnectionRefused(code) => {
            format!("the broker refused the connection: {code:?}")
        }
        ConnectionError::Tls(e) => format!("TLS with the broker failed: {e}"),
        ConnectionError::NetworkTimeout => "no answer from the broker in 5 s".to_string(),
        other => other.to_string(),
    }
}

/// Drives the connection: every event of rumqttc's loop; after a failure
/// waits out the backoff and tries again.
async fn drive(
    mut eventloop: EventLoop,
    client: AsyncClient,
    shared: Arc<Shared>,
    clock: HostClock,
    broker: String,
    username: Option<String>,
) {
    let mut backoff = Backoff::new(clock.now().0 as u64 ^ u64::from(std::process::id()));
    let mut log = RateLimit::new(CONNECT_LOG_PERIOD_NS);
    // Losses and reconnections each at most once per period: a broker
    // that accepts and drops every connection would otherwise log two
    // lines a connection.
    let mut lost_log = RateLimit::new(CONNECT_LOG_PERIOD_NS);
    let mut reconnect_log = RateLimit::new(CONNECT_LOG_PERIOD_NS);
    let mut connected_at: Option<Timestamp> = None;
    let mut down_since: Option<(Timestamp, u64)> = None;
    let mut ever_connected = false;
    eventloop
        .mqtt_options
        .set_last_will(last_will(&shared, clock.now()));
    let metrics = &shared.metrics;
    loop {
        match eventloop.poll().await {
            Ok(Event::Incoming(Packet::ConnAck(_))) => {
                connected_at = Some(clock.now());
                metrics.connects.fetch_add(1, Relaxed);
                let mut viz = shared.viz();
                let topic = viz.identity().topic("connection");
                let online = viz.connection(ConnectionState::Online, clock.now());
                let prefix = viz.identity().topic("");
                drop(viz);
                if client
                    .try_publish(topic, QoS::AtLeastOnce, true, online)
                    .is_err()
                {
                    tracing::warn!("MQTT: the ONLINE connection message could not be queued");
                }
                metrics.connected.store(true, Relaxed);
                let again = std::mem::replace(&mut ever_connected, true);
                match down_since.take().filter(|_| again) {
                    Some((at, dropped_before)) => {
                        if let Some(n) = reconnect_log.check(clock.now()) {
                            tracing::info!(
                                "MQTT broker {broker} connected again after {:.1} s; {} visualization messages dropped meanwhile{}",
                                clock.now().secs_since(at),
                                metrics.dropped.load(Relaxed).saturating_sub(dropped_before),
                                suppressed(n)
                            );
                        }
                    }
                    None => tracing::info!(
                        "MQTT broker {broker} connected: VDA 5050 on {prefix}{{visualization,connection}}"
                    ),
                }
            }
            Ok(Event::Outgoing(Outgoing::Disconnect)) => {
                metrics.connected.store(false, Relaxed);
                shared.disconnected.notify_one();
                return;
            }
            Ok(_) => {}
            Err(e) => {
                if shared.stopping.load(Relaxed) {
                    shared.disconnected.notify_one();
                    return;
                }
                let now = clock.now();
                let was_connected = metrics.connected.swap(false, Relaxed);
                metrics.connection_errors.fetch_add(1, Relaxed);
                if down_since.is_none() {
                    down_since = Some((now, metrics.dropped.load(Relaxed)));
                }
                // Only a connection that stayed up earns a fresh backoff.
                if connected_at
                    .take()
                    .is_some_and(|at| now.0 - at.0 >= STABLE_AFTER.as_nanos() as i64)
                {
                    backoff.reset();
                }
                if was_connected {
                    if let Some(n) = lost_log.check(now) {
                        tracing::warn!(
                            "MQTT broker {broker} lost: {}; reconnecting, visualization messages dropped until then{}",
                            describe(&e, username.as_deref()),
                            suppressed(n)
                        );
                    }
                } else if let Some(n) = log.check(now) {
                    tracing::warn!(
                        "MQTT: cannot connect to broker {broker}: {}; retrying{}",
                        describe(&e, username.as_deref()),
                        suppressed(n)
                    );
                }
                // Nothing from before the failure is sent after it.
                eventloop.pending.clear();
                eventloop
                    .mqtt_options
                    .set_last_will(last_will(&shared, now));
                tokio::time::sleep(backoff.next_delay()).await;
            }
        }
    }
}

/// Publishes the newest estimate at every tick until told to stop; then
/// OFFLINE and a clean disconnect.
async fn publish_loop(
    client: AsyncClient,
    shared: Arc<Shared>,
    status: Arc<Status>,
    clock: HostClock,
    period: Duration,
    mut stop: oneshot::Receiver<()>,
) {
    let mut ticker = tokio::time::interval(period);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let metrics = &shared.metrics;
    let mut last_t: Option<Timestamp> = None;
    let topic = shared.viz().identity().topic("visualization");
    let mut full = RateLimit::per_second();
    loop {
        tokio::select! {
            _ = &mut stop => break,
            _ = ticker.tick() => {
                let Some(state) = status.snapshot().state else { continue };
                // The same estimate twice would repeat a headerId's data:
                // only new ones are sent.
                if last_t == Some(state.t) {
                    continue;
                }
                last_t = Some(state.t);
                if !metrics.connected.load(Relaxed) {
                    metrics.dropped.fetch_add(1, Relaxed);
                    continue;
                }
                let payload = shared.viz().visualization(&state);
                match client.try_publish(topic.as_str(), QoS::AtMostOnce, false, payload) {
                    Ok(()) => {
                        metrics.published.fetch_add(1, Relaxed);
                    }
                    Err(_) => {
                        metrics.dropped.fetch_add(1, Relaxed);
                        if let Some(n) = full.check(clock.now()) {
                            tracing::warn!("MQTT connection is not keeping up: visualization message dropped{}", suppressed(n));
                        }
                    }
                }
            }
        }
    }
    shared.stopping.store(true, Relaxed);
    if metrics.connected.load(Relaxed) {
        let (topic, offline) = {
            let mut viz = shared.viz();
            let topic = viz.identity().topic("connection");
            (topic, viz.connection(ConnectionState::Offline, clock.now()))
        };
        let queued = client
            .try_publish(topic, QoS::AtLeastOnce, true, offline)
            .is_ok()
            && client.try_disconnect().is_ok();
        if queued {
            // The event loop writes OFFLINE, then DISCONNECT, in order.
            shared.disconnected.notified().await;
        }
    }
}
