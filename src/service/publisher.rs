//! The publisher: owns the UDP socket of `output.listen`, answers
//! subscriptions through the [`SubscriptionTable`] and sends a pose
//! telegram to every destination that is due.
//!
//! Sends are non-blocking: a destination whose packets the kernel will not
//! take (a full send buffer) loses that telegram, which is counted; it
//! never delays the others or the fusion. The socket is made with socket2
//! so that the multicast TTL, interface and loopback can be set, and an
//! IPv6 listen address is dual-stack (IPv4 subscribers and destinations
//! work on it as v4-mapped addresses).
//!
//! `output.sick_destinations` get the SICK LiDAR-LOC 2 result message
//! (`trackfuse_protocol::sick`) of the same estimate, on the same schedule, from the
//! same socket.
//!
//! With `output.auth_key_file` every pose telegram is the authenticated
//! `TFPA` of its destination's session: one HMAC per destination, on the
//! stack (`trackfuse_protocol::auth`). The SICK message has no room for a MAC and
//! goes out as it is (docs/operations.md, "Threat model").

use std::io;
use std::net::{IpAddr, Ipv4Addr, SocketAddr, SocketAddrV6};
use std::sync::Arc;
use std::time::Duration;

use socket2::{Domain, Protocol, Socket, Type};
use tokio::io::unix::AsyncFd;
use tokio::sync::mpsc::Receiver;
use tokio::sync::watch;

use crate::config::OutputConfig;
use crate::service::clock::HostClock;
use crate::service::fusion::Estimate;
use crate::service::ratelimit::RateLimit;
use crate::service::source::suppressed;
use crate::service::status::{Metrics, Status};
use trackfuse_protocol::auth::AuthKey;
use trackfuse_protocol::sick;
use trackfuse_protocol::subscriptions::{Event, Refusal, SubscriptionTable};
use trackfuse_protocol::telegram::{AUTH_DATAGRAM_LEN, DATAGRAM_LEN, Flags, PoseTelegram};

/// The `source id` of the SICK header: SICK's examples use 1 for a
/// vehicle.
const SICK_SOURCE_ID: u16 = 1;

/// Receive buffer: longer than any valid datagram, so an oversized one is
/// seen as such (the kernel truncates to the buffer) and refused.
const RECEIVE_BUFFER: usize = 2 * AUTH_DATAGRAM_LEN;

/// Kernel send buffer asked for: a burst to many subscribers fits.
const SEND_BUFFER_BYTES: usize = 1 << 20;

/// Creates the UDP socket of `output.listen`.
pub fn bind(output: &OutputConfig) -> io::Result<std::net::UdpSocket> {
    let addr = output.listen;
    let socket = Socket::new(Domain::for_address(addr), Type::DGRAM, Some(Protocol::UDP))?;
    if addr.is_ipv6() {
        socket.set_only_v6(false)?;
    }
    // Best effort: the kernel caps it at net.core.wmem_max.
    let _ = socket.set_send_buffer_size(SEND_BUFFER_BYTES);
    socket.set_nonblocking(true)?;
    socket.bind(&addr.into())?;
    match addr {
        SocketAddr::V4(_) => {
            socket.set_multicast_ttl_v4(output.multicast_ttl)?;
            socket.set_multicast_loop_v4(output.multicast_loop)?;
            if let Some(interface) = output.multicast_interface {
                socket.set_multicast_if_v4(&interface)?;
            }
        }
        SocketAddr::V6(_) => {
            socket.set_multicast_hops_v6(output.multicast_ttl)?;
            socket.set_multicast_loop_v6(output.multicast_loop)?;
        }
    }
    Ok(socket.into())
}

pub struct Publisher {
    /// Registered for read readiness only (see `reactor`); sends go
    /// straight to the non-blocking socket.
    socket: AsyncFd<std::net::UdpSocket>,
    table: SubscriptionTable,
    /// The table's key (`output.auth_key_file`), kept here so the telegrams
    /// can be signed while the table hands out the destinations.
    auth: Option<AuthKey>,
    /// `output.sick_destinations`, as static destinations of a table of
    /// their own: the same rate schedule, a message counter per target.
    sick: SubscriptionTable,
    rate_hz: f64,
    clock: HostClock,
    status: Arc<Status>,
    v6: bool,
    /// Time of the previous estimate: half the interval since it is the
    /// slack of the rate schedule (`SubscriptionTable::due_with_slack`).
    previous_t: Option<trackfuse_core::time::Timestamp>,
    refused: RateLimit,
    send_failed: RateLimit,
    /// A reloaded `[output]`; `None` when the daemon never reloads.
    reload: Option<watch::Receiver<OutputConfig>>,
}

impl Publisher {
    pub fn new(
        socket: std::net::UdpSocket,
        table: SubscriptionTable,
        output: &OutputConfig,
        clock: HostClock,
        status: Arc<Status>,
    ) -> io::Result<Self> {
        let v6 = socket.local_addr()?.is_ipv6();
        Ok(Self {
            socket: crate::service::reactor::register_readable(socket)?,
            auth: table.auth_key().cloned(),
            table,
            // Never fed a datagram, so the key signs nothing.
            sick: SubscriptionTable::new(&output.sick_table(), [0; 16]),
            rate_hz: output.rate_hz,
            clock,
            status,
            v6,
            previous_t: None,
            refused: RateLimit::per_second(),
            send_failed: RateLimit::per_second(),
            reload: None,
        })
    }

    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.get_ref().local_addr()
    }

    /// Takes reloaded `[output]` sections from `reload` (see
    /// [`Self::reconfigure`]).
    pub fn with_reload(mut self, reload: watch::Receiver<OutputConfig>) -> Self {
        self.reload = Some(reload);
        self
    }

    /// Applies a reloaded `[output]` without dropping a subscriber:
    /// `rate_hz`, the subscription table's `lease_s`, `max_subscribers`,
    /// `allow` and `destinations` ([`SubscriptionTable::reconfigure`]),
    /// `sick_destinations` and the multicast options. `listen` is not
    /// looked at: the socket stays (the daemon refuses that change).
    pub fn reconfigure(&mut self, output: &OutputConfig) -> io::Result<()> {
        self.rate_hz = output.rate_hz;
        let ended = self.table.reconfigure(&output.into());
        if ended > 0 {
            tracing::warn!("reload: {ended} subscriber(s) outside the new output.allow dropped");
        }
        self.sick.reconfigure(&output.sick_table());
        let socket = socket2::SockRef::from(self.socket.get_ref());
        if self.v6 {
            socket.set_multicast_hops_v6(output.multicast_ttl)?;
            socket.set_multicast_loop_v6(output.multicast_loop)?;
        } else {
            socket.set_multicast_ttl_v4(output.multicast_ttl)?;
            socket.set_multicast_loop_v4(output.multicast_loop)?;
            socket.set_multicast_if_v4(
                &output.multicast_interface.unwrap_or(Ipv4Addr::UNSPECIFIED),
            )?;
        }
        self.update_counters();
        Ok(())
    }

    /// Runs until the fusion task hangs up.
    pub async fn run(mut self, mut rx: Receiver<Estimate>) {
        let mut reload = self.reload.take();
        let mut buf = [0u8; RECEIVE_BUFFER];
        let mut housekeeping = tokio::time::interval(Duration::from_secs(1));
        housekeeping.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        loop {
            tokio::select! {
                biased;
                estimate = rx.recv() => match estimate {
                    Some(e) => self.publish(&e),
                    None => break,
                },
                ready = self.socket.readable() => {
                    // Errors of an unconnected UDP socket are transient
                    // (an ICMP error of an earlier send): nothing to do.
                    let received = match ready {
                        Ok(mut guard) => guard
                            .try_io(|s| s.get_ref().recv_from(&mut buf))
                            .ok()
                            .and_then(Result::ok),
                        Err(_) => None,
                    };
                    if let Some((n, source)) = received {
                        self.on_datagram(source, n, &buf);
                    }
                }
                _ = housekeeping.tick() => {
                    self.table.expire(self.clock.now());
                    self.update_counters();
                }
                output = next_output(&mut reload) => {
                    if let Err(e) = self.reconfigure(&output) {
                        tracing::warn!("reload: multicast options of output not applied: {e}");
                    }
                }
            }
        }
    }

    fn update_counters(&self) {
        let m = &self.status.metrics;
        m.subscribers.store(
            self.table.subscribers() as u64,
            std::sync::atomic::Ordering::Relaxed,
        );
        m.subscriptions_refused.store(
            self.table.counters().refused(),
            std::sync::atomic::Ordering::Relaxed,
        );
    }

    fn on_datagram(&mut self, source: SocketAddr, n: usize, buf: &[u8]) {
        let now = self.clock.now();
        let reply = self.table.on_datagram(now, source, &buf[..n]);
        if let Some(datagram) = reply.datagram {
            let _ = self.socket.get_ref().send_to(datagram.as_bytes(), source);
        }
        match reply.event {
            Event::Subscribed => tracing::info!("subscriber {source} joined"),
            Event::Unsubscribed => tracing::info!("subscriber {source} left"),
            Event::Refused(why) => {
                if let Some(n) = self.refused.check(now) {
                    let why = match why {
                        Refusal::OutsideAllow => "source outside output.allow".to_string(),
                        Refusal::Malformed(e) => format!("malformed request: {e}"),
                        Refusal::TableFull => {
                            "subscriber table full (output.max_subscribers)".to_string()
                        }
                        Refusal::HostFull => {
                            "this host holds output.max_per_host subscriptions".to_string()
                        }
                        Refusal::NotSubscribed => "unsubscribe without a subscription".to_string(),
                        Refusal::Replayed => {
                            "replayed request (its number is not above the last one accepted)"
                                .to_string()
                        }
                    };
                    tracing::warn!("subscription from {source} refused: {why}{}", suppressed(n));
                }
            }
            _ => {}
        }
        self.update_counters();
    }

    fn publish(&mut self, estimate: &Estimate) {
        let state = &estimate.state;
        if state.reacquired_jump_m.is_some() {
            self.table.note_jump();
        }
        let flags = Flags {
            reacquired: false,
            ahrs_stale: estimate.ahrs_stale,
            stationary: estimate.stationary,
        };
        let time_unix_ns = u64::try_from(state.t.0).unwrap_or(0);
        let telegram = PoseTelegram::from_state(state, flags, 0, time_unix_ns, state.since_fix_ns);
        let mut plain = [0u8; DATAGRAM_LEN];
        let mut authenticated = [0u8; AUTH_DATAGRAM_LEN];
        let mut sent = 0;
        let mut failed = 0;
        let slack_ns = self
            .previous_t
            .map_or(0, |p| state.t.0.saturating_sub(p.0).max(0) / 2);
        self.previous_t = Some(state.t);
        for dispatch in self
            .table
            .due_with_slack(state.t, self.rate_hz, slack_ns, telegram.mode)
        {
            let mut t = telegram;
            dispatch.apply(&mut t);
            let bytes: &[u8] = match &self.auth {
                None => {
                    t.encode(&mut plain);
                    &plain
                }
                Some(key) => {
                    t.encode_authenticated(key, dispatch.session, &mut authenticated);
                    &authenticated
                }
            };
            let to = if self.v6 {
                v4_mapped(dispatch.addr)
            } else {
                dispatch.addr
            };
            match self.socket.get_ref().send_to(bytes, to) {
                Ok(_) => sent += 1,
                Err(e) => {
                    failed += 1;
                    if let Some(n) = self.send_failed.check(state.t) {
                        tracing::warn!("telegram to {to} not sent: {e}{}", suppressed(n));
                    }
                }
            }
        }
        let mut sick = [0u8; sick::RESULT_LEN];
        for dispatch in self
            .sick
            .due_with_slack(state.t, self.rate_hz, slack_ns, telegram.mode)
        {
            sick::LocalizationResult::from_telegram(&telegram, u64::from(dispatch.sequence))
                .encode(SICK_SOURCE_ID, &mut sick);
            let to = if self.v6 {
                v4_mapped(dispatch.addr)
            } else {
                dispatch.addr
            };
            match self.socket.get_ref().send_to(&sick, to) {
                Ok(_) => sent += 1,
                Err(e) => {
                    failed += 1;
                    if let Some(n) = self.send_failed.check(state.t) {
                        tracing::warn!("SICK message to {to} not sent: {e}{}", suppressed(n));
                    }
                }
            }
        }
        let m = &self.status.metrics;
        Metrics::add(&m.telegrams_sent, sent);
        Metrics::add(&m.send_errors, failed);
    }
}

/// The next `[output]` a reload sent; pending forever without a reload
/// channel or once the daemon dropped its end.
async fn next_output(reload: &mut Option<watch::Receiver<OutputConfig>>) -> OutputConfig {
    if let Some(rx) = reload {
        if rx.changed().await.is_ok() {
            return rx.borrow_and_update().clone();
        }
        *reload = None;
    }
    std::future::pending().await
}

/// An IPv4 destination as the v4-mapped address a dual-stack IPv6 socket
/// sends to.
fn v4_mapped(addr: SocketAddr) -> SocketAddr {
    match addr {
        SocketAddr::V4(a) => {
            SocketAddr::V6(SocketAddrV6::new(a.ip().to_ipv6_mapped(), a.port(), 0, 0))
        }
        v6 => v6,
    }
}

/// Whether an address is multicast (for the log line at start).
pub fn is_multicast(addr: &SocketAddr) -> bool {
    match addr.ip() {
        IpAddr::V4(a) => a.is_multicast(),
        IpAddr::V6(a) => a.is_multicast(),
    }
}
