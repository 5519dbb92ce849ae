//! A blocking subscriber of the UDP pose stream (`docs/udp-output.md`): the client side of the `TFS1` / `TFC1`
//! handshake, lease renewal, and decoding of the `TFP1` telegrams; with a
//! key ([`Subscriber::with_auth_key`]), the same over the authenticated
//! `TFSA` / `TFCA` / `TFPA`. It is what `trackfuse listen` runs on, and
//! what the integration tests use to talk to a daemon.
//!
//! One [`Subscriber`] owns one UDP socket; telegrams come to that socket's
//! address, so the requests go out from it too. Everything is blocking
//! with explicit timeouts, single-threaded, and allocates nothing per
//! datagram (one receive buffer, reused).
//!
//! ```no_run
//! use std::time::Duration;
//! use trackfuse::client::Subscriber;
//!
//! let mut sub = Subscriber::connect("127.0.0.1:7700".parse().unwrap(), None)?;
//! sub.subscribe(Duration::from_secs(5))?;
//! while let Some(rx) = sub.recv(Duration::from_secs(1))? {
//!     println!("{} {:?}", rx.telegram.sequence, rx.telegram.position_m);
//! }
//! # Ok::<(), trackfuse::client::ClientError>(())
//! ```
//!
//! What is accepted (docs/udp-output.md, "What a client accepts"):
//!
//! - only datagrams from the daemon's address (the one given to
//!   [`Subscriber::connect`], which its cookie replies must come from);
//!   anything from another address is counted as foreign and dropped,
//!   before it is even decoded;
//! - only a pose telegram whose time is later than that of the last one
//!   accepted (the daemon's times increase strictly, per destination), so
//!   a replayed or duplicated telegram is dropped;
//! - with a key, only authenticated datagrams whose MAC is right and
//!   which carry this subscriber's session (drawn at random when it is
//!   made), and only a cookie reply that answers a request sent and not
//!   answered yet: a forged or replayed one neither changes the cookie nor
//!   makes the subscriber send anything.

use std::io;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr, UdpSocket};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use trackfuse_protocol::auth::AuthKey;
use trackfuse_protocol::telegram::{
    AUTH_COOKIE_MAGIC, AUTH_DATAGRAM_LEN, COOKIE_MAGIC, Cookie, CookieReply, DATAGRAM_LEN,
    Datagram, DecodeError, MalformedCounters, Op, PoseTelegram, RequestId, SubscriptionRequest,
};

/// The renewal cadence unless set otherwise: well inside the default
/// 10 s lease (`output.lease_s`), so one lost renewal does no harm.
pub const DEFAULT_RENEW_INTERVAL: Duration = Duration::from_secs(3);

/// How often [`Subscriber::subscribe`] repeats an unanswered request
/// unless set otherwise ("retry at a modest rate", docs/udp-output.md).
pub const DEFAULT_RETRY_INTERVAL: Duration = Duration::from_millis(500);

/// Receive buffer: larger than a datagram, so an oversized datagram is
/// seen as too long rather than silently truncated to 96 bytes.
const RECV_BUF_LEN: usize = 2048;

/// Why [`Subscriber::subscribe`] failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// Nothing valid came back in time: no `TFC1`, no telegram. The address
    /// is wrong, the daemon is not running, this source is outside its
    /// `output.allow`, one side has a key and the other not (or another
    /// key), or the requests were lost.
    #[error("no answer from {daemon} within {} s", .timeout.as_secs_f64())]
    NoAnswer {
        daemon: SocketAddr,
        timeout: Duration,
    },
    /// The daemon sent a cookie, but no telegram followed the subscribe
    /// that echoed it: most likely its subscriber table is full
    /// (`output.max_subscribers`), or this host holds
    /// `output.max_per_host` leases already.
    #[error(
        "{daemon} sent a cookie but no telegram within {} s (is its subscriber table full, or does this host hold output.max_per_host subscriptions?)",
        .timeout.as_secs_f64()
    )]
    NoTelegram {
        daemon: SocketAddr,
        timeout: Duration,
    },
    /// The socket failed.
    #[error("UDP socket: {0}")]
    Io(#[from] io::Error),
}

/// One pose telegram as received.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Received {
    /// The decoded telegram (length, magic, CRC, mode, flags and reserved
    /// fields checked; with a key also MAC and session).
    pub telegram: PoseTelegram,
    /// Where it came from (always the daemon's address).
    pub from: SocketAddr,
    /// When `recv_from` returned it, on the monotonic clock.
    pub received_at: Instant,
    /// The same moment on the realtime clock, UNIX nanoseconds (0 if the
    /// clock is before 1970), comparable with the telegram's own time.
    pub received_unix_ns: u64,
}

/// What a [`Subscriber`] has seen. Every received datagram counts in
/// exactly one of `telegrams`, `cookies_received`, `crc_errors`,
/// `forged`, `replayed`, `foreign` and `other_malformed`; `malformed`
/// splits `crc_errors`, `forged` and `other_malformed` by kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct ClientCounters {
    /// Valid pose telegrams.
    pub telegrams: u64,
    /// Valid cookie replies.
    pub cookies_received: u64,
    /// Datagrams with a pose or cookie magic and a wrong CRC.
    pub crc_errors: u64,
    /// With a key: datagrams whose CRC was right but whose MAC was not
    /// (forged, altered, or made with another key).
    pub forged: u64,
    /// Authentic or well-formed datagrams that are not fresh: a telegram
    /// not later than the last one accepted, and with a key a telegram of
    /// another session or a cookie reply to no outstanding request.
    pub replayed: u64,
    /// Datagrams from any address but the daemon's.
    pub foreign: u64,
    /// Every other refused datagram (wrong length, unknown magic, bad
    /// mode, flags, reserved or padding bytes, an unauthenticated datagram
    /// while a key is set and the reverse).
    pub other_malformed: u64,
    /// The malformed datagrams by [`DecodeError`] kind (`bad_crc` equals
    /// `crc_errors`, `bad_mac` equals `forged`).
    pub malformed: MalformedCounters,
    /// `TFS1` requests sent (subscribe, renewal, unsubscribe).
    pub requests_sent: u64,
    /// Requests the automatic paths inside [`Subscriber::recv`] could not
    /// send (a transient network error); they are retried at the next
    /// renewal rather than ending the stream.
    pub send_errors: u64,
}

/// The last malformed datagram, for a listener that wants to say why.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Malformed {
    pub error: DecodeError,
    pub from: SocketAddr,
}

/// Why a datagram was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    /// Not a valid message (including a wrong CRC or MAC).
    #[error("{0}")]
    Malformed(DecodeError),
    /// Not from the daemon's address.
    #[error("not from the daemon's address {daemon}")]
    Foreign { daemon: SocketAddr },
    /// A telegram whose time is not later than the last one accepted.
    #[error(
        "a telegram of time {time_unix_ns} ns, not later than the last one accepted ({last_unix_ns} ns): a replay or a duplicate"
    )]
    NotNewer {
        time_unix_ns: u64,
        last_unix_ns: u64,
    },
    /// With a key: an authentic telegram or reply of another session.
    #[error("an authenticated datagram of another session ({0:016x}): a replay")]
    OtherSession(u64),
    /// With a key: an authentic cookie reply to a request that was not
    /// sent, or was answered already.
    #[error("a cookie reply to request {0}, which is not outstanding: a replay")]
    UnaskedReply(u64),
}

/// The last refused datagram of any kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Refused {
    pub refusal: Refusal,
    pub from: SocketAddr,
}

/// What [`Subscriber::poll`] decoded, before it is acted on.
enum Decoded {
    Pose(PoseTelegram),
    /// A cookie reply, with the request it answers when authenticated.
    Cookie(Cookie, Option<RequestId>),
    /// Authentic, but not for this subscriber.
    Stale(Refusal),
}

/// What one datagram turned out to be.
enum Incoming {
    Pose(Received),
    /// A valid `TFC1`; `changed` if its cookie differs from the one held.
    Cookie {
        changed: bool,
    },
    Refused,
}

/// A subscription to one daemon over one UDP socket. See the module
/// documentation.
#[derive(Debug)]
pub struct Subscriber {
    socket: UdpSocket,
    daemon: SocketAddr,
    cookie: Cookie,
    /// A telegram received but not yet returned: the acknowledgement that
    /// ended [`Self::subscribe`].
    pending: Option<Received>,
    /// Whether [`Self::recv`] renews the lease (between a successful
    /// subscribe and an unsubscribe).
    subscribed: bool,
    renew_interval: Duration,
    retry_interval: Duration,
    /// When the last subscribe or renewal went out.
    last_subscribe: Option<Instant>,
    /// When a changed cookie was last echoed at once from [`Self::recv`]:
    /// at most one such echo per retry interval, so that a stream of
    /// spoofed cookie replies cannot make this subscriber send a request
    /// for each.
    last_echo: Option<Instant>,
    /// The time of the last telegram accepted.
    last_time: Option<u64>,
    /// With a key: the key, this subscriber's session, the number of the
    /// last request sent and of the last one a reply was accepted for.
    auth: Option<AuthKey>,
    session: u64,
    requests: u64,
    answered: u64,
    counters: ClientCounters,
    last_malformed: Option<Malformed>,
    last_refused: Option<Refused>,
    buf: [u8; RECV_BUF_LEN],
}

/// The realtime clock in UNIX nanoseconds (0 before 1970, saturating far
/// in the future).
fn realtime_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// A read timeout the socket accepts: `set_read_timeout` refuses zero, and
/// a wait that has run out becomes the shortest poll instead.
fn poll_timeout(wait: Duration) -> Duration {
    wait.max(Duration::from_micros(1))
}

/// An address with an IPv4-mapped IPv6 address as plain IPv4, so that a
/// dual-stack socket's report of the daemon matches the address given.
fn canonical(addr: SocketAddr) -> (IpAddr, u16) {
    let ip = match addr.ip() {
        IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(IpAddr::V6(v6), IpAddr::V4),
        v4 => v4,
    };
    (ip, addr.port())
}

/// A random nonzero session number from the OS generator.
fn new_session() -> io::Result<u64> {
    use std::io::Read as _;
    let mut f = std::fs::File::open("/dev/urandom")?;
    loop {
        let mut b = [0u8; 8];
        f.read_exact(&mut b)?;
        let s = u64::from_le_bytes(b);
        if s != 0 {
            return Ok(s);
        }
    }
}

impl Subscriber {
    /// A subscriber of `daemon` (its `output.listen` address) on a socket
    /// bound to `local`, or, with `None`, to an ephemeral port on the
    /// unspecified address of `daemon`'s family. Sends nothing yet.
    pub fn connect(daemon: SocketAddr, local: Option<SocketAddr>) -> io::Result<Self> {
        let local = local.unwrap_or(match daemon {
            SocketAddr::V4(_) => SocketAddr::from((Ipv4Addr::UNSPECIFIED, 0)),
            SocketAddr::V6(_) => SocketAddr::from((Ipv6Addr::UNSPECIFIED, 0)),
        });
        let socket = UdpSocket::bind(local)?;
        Ok(Self {
            socket,
            daemon,
            cookie: Cookie::ZERO,
            pending: None,
            subscribed: false,
            renew_interval: DEFAULT_RENEW_INTERVAL,
            retry_interval: DEFAULT_RETRY_INTERVAL,
            last_subscribe: None,
            last_echo: None,
            last_time: None,
            auth: None,
            session: new_session()?,
            requests: 0,
            answered: 0,
            counters: ClientCounters::default(),
            last_malformed: None,
            last_refused: None,
            buf: [0; RECV_BUF_LEN],
        })
    }

    /// The same subscriber speaking the authenticated protocol with `key`
    /// (the daemon's `output.auth_key_file`): call before
    /// [`Self::subscribe`].
    pub fn with_auth_key(mut self, key: AuthKey) -> Self {
        self.auth = Some(key);
        self
    }

    /// Whether a key is set.
    pub fn is_authenticated(&self) -> bool {
        self.auth.is_some()
    }

    /// This subscriber's session (what its authenticated datagrams carry;
    /// drawn at random by [`Self::connect`]).
    pub fn session(&self) -> u64 {
        self.session
    }

    /// The daemon's address, as given to [`Self::connect`].
    pub fn daemon(&self) -> SocketAddr {
        self.daemon
    }

    /// The address of this subscriber's socket (where telegrams come).
    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.socket.local_addr()
    }

    /// The cookie currently echoed ([`Cookie::ZERO`] before the first
    /// `TFC1`).
    pub fn cookie(&self) -> Cookie {
        self.cookie
    }

    /// Whether [`Self::subscribe`] succeeded and no unsubscribe followed
    /// (the lease may still have lapsed on the daemon's side).
    pub fn is_subscribed(&self) -> bool {
        self.subscribed
    }

    pub fn counters(&self) -> &ClientCounters {
        &self.counters
    }

    /// The most recent malformed datagram, if any.
    pub fn last_malformed(&self) -> Option<Malformed> {
        self.last_malformed
    }

    /// The most recent refused datagram of any kind (malformed, foreign,
    /// replayed), if any.
    pub fn last_refused(&self) -> Option<Refused> {
        self.last_refused
    }

    pub fn renew_interval(&self) -> Duration {
        self.renew_interval
    }

    /// How often [`Self::recv`] renews the lease (default 3 s). Keep it
    /// well under the daemon's `output.lease_s`; a third of it is good.
    pub fn set_renew_interval(&mut self, interval: Duration) {
        self.renew_interval = interval;
    }

    pub fn retry_interval(&self) -> Duration {
        self.retry_interval
    }

    /// How often [`Self::subscribe`] repeats an unanswered request
    /// (default 500 ms).
    pub fn set_retry_interval(&mut self, interval: Duration) {
        self.retry_interval = interval;
    }

    /// Subscribes: a `TFS1` subscribe with the current cookie (zero at
    /// first), the `TFC1` answer's cookie echoed at once, the request
    /// repeated every [`Self::retry_interval`] while nothing comes back.
    /// Subscribed means a pose telegram arrived (the daemon's
    /// acknowledgement); that telegram is kept and returned by the next
    /// [`Self::recv`]. Fails after `timeout` without a telegram.
    pub fn subscribe(&mut self, timeout: Duration) -> Result<(), ClientError> {
        let start = Instant::now();
        let deadline = start + timeout;
        let cookies_before = self.counters.cookies_received;
        self.send_request(Op::Subscribe)?;
        let mut last_try = start;
        loop {
            let now = Instant::now();
            if now >= deadline {
                self.subscribed = false;
                return Err(if self.counters.cookies_received > cookies_before {
                    ClientError::NoTelegram {
                        daemon: self.daemon,
                        timeout,
                    }
                } else {
                    ClientError::NoAnswer {
                        daemon: self.daemon,
                        timeout,
                    }
                });
            }
            let next_try = last_try + self.retry_interval;
            if now >= next_try {
                self.send_request(Op::Subscribe)?;
                last_try = now;
                continue;
            }
            match self.poll(next_try.min(deadline) - now)? {
                Some(Incoming::Pose(rx)) => {
                    self.pending = Some(rx);
                    self.subscribed = true;
                    return Ok(());
                }
                // Echo a new cookie at once, then wait a full retry
                // interval for its telegram. The same cookie again means
                // the daemon refused it: echoing it at once would only
                // ping-pong, so the retry timer sends it.
                Some(Incoming::Cookie { changed: true }) => {
                    self.send_request(Op::Subscribe)?;
                    last_try = Instant::now();
                }
                Some(Incoming::Cookie { changed: false } | Incoming::Refused) | None => {}
            }
        }
    }

    /// Sends a renewal now: a subscribe with the current cookie. Should the
    /// cookie have expired, the daemon answers with a `TFC1`, which a later
    /// [`Self::recv`] handles by echoing the new cookie at once.
    pub fn renew(&mut self) -> io::Result<()> {
        self.send_request(Op::Subscribe)
    }

    /// Ends the lease: an unsubscribe with the current cookie. Automatic
    /// renewal stops. A `TFC1` in answer (the cookie had expired) is not
    /// followed up, so the lease then lapses on its own after `lease_s`.
    pub fn unsubscribe(&mut self) -> io::Result<()> {
        self.subscribed = false;
        self.send_request(Op::Unsubscribe)
    }

    /// Sends arbitrary bytes from this subscriber's socket to the daemon
    /// (for tests of the daemon's refusals).
    pub fn send_raw(&self, bytes: &[u8]) -> io::Result<()> {
        self.socket.send_to(bytes, self.daemon).map(drop)
    }

    /// The next pose telegram, or `None` if none arrived within `timeout`.
    ///
    /// Meanwhile: a `TFC1` updates the cookie and, while subscribed,
    /// re-sends the subscribe at once (an expired cookie or a restarted
    /// daemon; at most once per [`Self::retry_interval`], later ones wait
    /// for the renewal); the lease is renewed every
    /// [`Self::renew_interval`]; refused datagrams are counted
    /// ([`Self::counters`], [`Self::last_refused`]) and skipped. Send
    /// errors of the renewals are counted, not returned (a transient outage
    /// should not end a stream); an error of the socket's receive is
    /// returned.
    pub fn recv(&mut self, timeout: Duration) -> Result<Option<Received>, ClientError> {
        if let Some(rx) = self.pending.take() {
            return Ok(Some(rx));
        }
        let deadline = Instant::now() + timeout;
        loop {
            let now = Instant::now();
            let mut wake = deadline;
            if self.subscribed {
                let due = self.last_subscribe.map_or(now, |t| t + self.renew_interval);
                if now >= due {
                    self.send_request_tolerant(Op::Subscribe);
                    continue;
                }
                wake = wake.min(due);
            }
            if now >= deadline {
                return Ok(None);
            }
            match self.poll(wake - now)? {
                Some(Incoming::Pose(rx)) => return Ok(Some(rx)),
                // A new cookie (an expired one, or a restarted daemon):
                // echo it at once, unless one was echoed within the retry
                // interval. An unchanged one waits for the renewal timer,
                // as in `subscribe`.
                Some(Incoming::Cookie { changed: true }) if self.subscribed => {
                    let now = Instant::now();
                    if self
                        .last_echo
                        .is_none_or(|t| now.duration_since(t) >= self.retry_interval)
                    {
                        self.last_echo = Some(now);
                        self.send_request_tolerant(Op::Subscribe);
                    }
                }
                _ => {}
            }
        }
    }

    fn send_request(&mut self, op: Op) -> io::Result<()> {
        let request = SubscriptionRequest {
            op,
            cookie: self.cookie,
        };
        let number = self.requests + 1;
        match &self.auth {
            None => {
                let mut out: Datagram = [0; DATAGRAM_LEN];
                request.encode(&mut out);
                self.socket.send_to(&out, self.daemon)?;
            }
            Some(key) => {
                let mut out = [0u8; AUTH_DATAGRAM_LEN];
                let id = RequestId {
                    session: self.session,
                    number,
                };
                request.encode_authenticated(key, id, &mut out);
                self.socket.send_to(&out, self.daemon)?;
            }
        }
        self.requests = number;
        self.counters.requests_sent += 1;
        if op == Op::Subscribe {
            self.last_subscribe = Some(Instant::now());
        }
        Ok(())
    }

    /// A request from an automatic path: an error is counted, and the
    /// renewal timer restarts as if it had gone out (no tight retry loop).
    fn send_request_tolerant(&mut self, op: Op) {
        if self.send_request(op).is_err() {
            self.counters.send_errors += 1;
            if op == Op::Subscribe {
                self.last_subscribe = Some(Instant::now());
            }
        }
    }

    fn refuse(&mut self, refusal: Refusal, from: SocketAddr) -> Incoming {
        match refusal {
            Refusal::Malformed(error) => {
                self.counters.malformed.record(&error);
                match error {
                    DecodeError::BadCrc { .. } => self.counters.crc_errors += 1,
                    DecodeError::BadMac => self.counters.forged += 1,
                    _ => self.counters.other_malformed += 1,
                }
                self.last_malformed = Some(Malformed { error, from });
            }
            Refusal::Foreign { .. } => self.counters.foreign += 1,
            Refusal::NotNewer { .. } | Refusal::OtherSession(_) | Refusal::UnaskedReply(_) => {
                self.counters.replayed += 1
            }
        }
        self.last_refused = Some(Refused { refusal, from });
        Incoming::Refused
    }

    /// Takes a cookie reply's cookie (the caller decides whether to echo
    /// it).
    fn take_cookie(&mut self, cookie: Cookie) -> Incoming {
        self.counters.cookies_received += 1;
        let changed = !cookie.ct_eq(&self.cookie);
        self.cookie = cookie;
        Incoming::Cookie { changed }
    }

    /// Waits up to `wait` for one datagram, judges, decodes and counts it,
    /// and takes the cookie of a cookie reply (the caller decides whether
    /// to echo it). `None` when nothing arrived (or the wait was
    /// interrupted).
    fn poll(&mut self, wait: Duration) -> io::Result<Option<Incoming>> {
        self.socket.set_read_timeout(Some(poll_timeout(wait)))?;
        let (n, from) = match self.socket.recv_from(&mut self.buf) {
            Ok(r) => r,
            Err(e) => {
                return match e.kind() {
                    io::ErrorKind::WouldBlock
                    | io::ErrorKind::TimedOut
                    | io::ErrorKind::Interrupted
                    // Some systems report an ICMP "port unreachable" for an
                    // earlier send on the next receive; the caller retries.
                    | io::ErrorKind::ConnectionRefused
                    | io::ErrorKind::ConnectionReset => Ok(None),
                    _ => Err(e),
                };
            }
        };
        let received_at = Instant::now();
        let received_unix_ns = realtime_ns();
        if canonical(from) != canonical(self.daemon) {
            let daemon = self.daemon;
            return Ok(Some(self.refuse(Refusal::Foreign { daemon }, from)));
        }
        let n = n.min(RECV_BUF_LEN);
        let bytes = &self.buf[..n];
        let magic = bytes.get(..4);
        // Judged under shared borrows of the buffer and the key; acted on
        // below.
        let decoded = match &self.auth {
            None if n == DATAGRAM_LEN && magic == Some(&COOKIE_MAGIC[..]) => {
                CookieReply::decode(bytes).map(|r| Decoded::Cookie(r.cookie, None))
            }
            None => PoseTelegram::decode(bytes).map(Decoded::Pose),
            Some(key)
                if magic == Some(&AUTH_COOKIE_MAGIC[..]) || magic == Some(&COOKIE_MAGIC[..]) =>
            {
                CookieReply::decode_authenticated(bytes, key)
                    .map(|(r, id)| Decoded::Cookie(r.cookie, Some(id)))
            }
            Some(key) => PoseTelegram::decode_authenticated(bytes, key).map(|(t, session)| {
                if session == self.session {
                    Decoded::Pose(t)
                } else {
                    Decoded::Stale(Refusal::OtherSession(session))
                }
            }),
        };
        let incoming = match decoded {
            Err(e) => Err(Refusal::Malformed(e)),
            Ok(Decoded::Stale(refusal)) => Err(refusal),
            Ok(Decoded::Pose(t)) => Ok(t),
            Ok(Decoded::Cookie(cookie, None)) => return Ok(Some(self.take_cookie(cookie))),
            Ok(Decoded::Cookie(cookie, Some(id))) => {
                if id.session != self.session {
                    Err(Refusal::OtherSession(id.session))
                } else if id.number <= self.answered || id.number > self.requests {
                    Err(Refusal::UnaskedReply(id.number))
                } else {
                    self.answered = id.number;
                    return Ok(Some(self.take_cookie(cookie)));
                }
            }
        };
        let telegram = match incoming {
            Ok(t) => t,
            Err(refusal) => return Ok(Some(self.refuse(refusal, from))),
        };
        if let Some(last) = self.last_time
            && telegram.time_unix_ns <= last
        {
            let refusal = Refusal::NotNewer {
                time_unix_ns: telegram.time_unix_ns,
                last_unix_ns: last,
            };
            return Ok(Some(self.refuse(refusal, from)));
        }
        self.last_time = Some(telegram.time_unix_ns);
        self.counters.telegrams += 1;
        Ok(Some(Incoming::Pose(Received {
            telegram,
            from,
            received_at,
            received_unix_ns,
        })))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::OutputConfig;
    use trackfuse_core::fused::Mode;
    use trackfuse_core::time::Timestamp;
    use trackfuse_protocol::subscriptions::{Event, SubscriptionParams, SubscriptionTable};
    use trackfuse_protocol::telegram::{AuthDatagram, Flags, crc32};

    const STEP: Duration = Duration::from_secs(2);

    /// A socket playing the daemon, driven by hand.
    fn fake_daemon() -> (UdpSocket, SocketAddr) {
        let s = UdpSocket::bind("127.0.0.1:0").unwrap();
        s.set_read_timeout(Some(STEP)).unwrap();
        let a = s.local_addr().unwrap();
        (s, a)
    }

    fn request_from(s: &UdpSocket) -> (SubscriptionRequest, SocketAddr) {
        let mut b = [0u8; 200];
        let (n, from) = s.recv_from(&mut b).expect("a request in time");
        (SubscriptionRequest::decode(&b[..n]).unwrap(), from)
    }

    fn cookie_reply(c: [u8; 16]) -> Datagram {
        let mut d = [0; DATAGRAM_LEN];
        CookieReply { cookie: Cookie(c) }.encode(&mut d);
        d
    }

    fn pose(seq: u32) -> Datagram {
        let mut t = PoseTelegram::invalid(Flags::default(), seq, 1_000 + u64::from(seq), None);
        t.mode = Mode::Tracker;
        t.sigma_m = [0.01; 3];
        let mut d = [0; DATAGRAM_LEN];
        t.encode(&mut d);
        d
    }

    /// Plays the handshake from the daemon's side with cookie `c`.
    fn handshake(s: &UdpSocket, c: [u8; 16]) -> SocketAddr {
        let (r, from) = request_from(s);
        assert_eq!((r.op, r.cookie), (Op::Subscribe, Cookie::ZERO));
        s.send_to(&cookie_reply(c), from).unwrap();
        let (r, from2) = request_from(s);
        assert_eq!((r.op, r.cookie, from2), (Op::Subscribe, Cookie(c), from));
        s.send_to(&pose(0), from).unwrap();
        from
    }

    #[test]
    fn handshake_keeps_the_acknowledging_telegram() {
        let (d, daemon) = fake_daemon();
        let server = std::thread::spawn(move || {
            let from = handshake(&d, [7; 16]);
            d.send_to(&pose(1), from).unwrap();
        });
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        sub.subscribe(STEP).unwrap();
        server.join().unwrap();
        assert!(sub.is_subscribed());
        assert_eq!(sub.cookie(), Cookie([7; 16]));
        let first = sub.recv(STEP).unwrap().unwrap();
        assert_eq!(first.telegram.sequence, 0);
        assert_eq!(first.from, daemon);
        let second = sub.recv(STEP).unwrap().unwrap();
        assert_eq!(second.telegram.sequence, 1);
        assert!(second.received_at >= first.received_at);
        assert!(second.received_unix_ns > 1_600_000_000_000_000_000);
        let c = sub.counters();
        assert_eq!(
            (c.telegrams, c.cookies_received, c.requests_sent),
            (2, 1, 2)
        );
    }

    #[test]
    fn against_the_real_subscription_table() {
        let (d, daemon) = fake_daemon();
        let server = std::thread::spawn(move || {
            let mut table = SubscriptionTable::new(
                &SubscriptionParams::from(&OutputConfig::default()),
                [3; 16],
            );
            let start = Instant::now();
            let now = || Timestamp(start.elapsed().as_nanos() as i64);
            let mut b = [0u8; 200];
            d.set_read_timeout(Some(Duration::from_millis(5))).unwrap();
            let mut events = Vec::new();
            while start.elapsed() < STEP && !events.contains(&Event::Unsubscribed) {
                if let Ok((n, from)) = d.recv_from(&mut b) {
                    let r = table.on_datagram(now(), from, &b[..n]);
                    events.push(r.event);
                    if let Some(reply) = r.datagram {
                        d.send_to(reply.as_bytes(), from).unwrap();
                    }
                }
                let t = now();
                let due: Vec<_> = table.due(t, 100.0, Mode::Invalid).collect();
                for dispatch in due {
                    let mut tel = PoseTelegram::invalid(Flags::default(), 0, realtime_ns(), None);
                    dispatch.apply(&mut tel);
                    let mut out = [0; DATAGRAM_LEN];
                    tel.encode(&mut out);
                    d.send_to(&out, dispatch.addr).unwrap();
                }
            }
            events
        });
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        sub.set_renew_interval(Duration::from_millis(50));
        sub.subscribe(STEP).unwrap();
        let mut seqs = Vec::new();
        let until = Instant::now() + Duration::from_millis(300);
        while Instant::now() < until {
            if let Some(rx) = sub.recv(Duration::from_millis(100)).unwrap() {
                assert_eq!(rx.telegram.mode, Mode::Invalid);
                assert!(rx.telegram.sigma_m[0].is_infinite());
                seqs.push(rx.telegram.sequence);
            }
        }
        sub.unsubscribe().unwrap();
        let events = server.join().unwrap();
        assert_eq!(seqs[0], 0);
        assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
        assert!(seqs.len() > 5, "{seqs:?}");
        assert_eq!(events[..2], [Event::CookieIssued, Event::Subscribed]);
        let renewals = events.iter().filter(|e| **e == Event::Renewed).count();
        assert!(renewals >= 2, "{events:?}");
        assert_eq!(events.last(), Some(&Event::Unsubscribed));
    }

    #[test]
    fn a_cookie_inside_recv_is_echoed_at_once() {
        let (d, daemon) = fake_daemon();
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        let server = std::thread::spawn(move || {
            let from = handshake(&d, [1; 16]);
            // The cookie expired (or the daemon restarted): a fresh one.
            d.send_to(&cookie_reply([2; 16]), from).unwrap();
            let (r, _) = request_from(&d);
            assert_eq!((r.op, r.cookie), (Op::Subscribe, Cookie([2; 16])));
            // The same cookie again is not ping-ponged.
            d.send_to(&cookie_reply([2; 16]), from).unwrap();
            d.send_to(&pose(1), from).unwrap();
            d.set_read_timeout(Some(Duration::from_millis(200)))
                .unwrap();
            let mut b = [0u8; 200];
            assert!(
                d.recv_from(&mut b).is_err(),
                "no echo of an unchanged cookie"
            );
        });
        sub.subscribe(STEP).unwrap();
        assert_eq!(sub.recv(STEP).unwrap().unwrap().telegram.sequence, 0);
        assert_eq!(sub.recv(STEP).unwrap().unwrap().telegram.sequence, 1);
        assert_eq!(sub.cookie(), Cookie([2; 16]));
        server.join().unwrap();
        assert_eq!(sub.counters().cookies_received, 3);
    }

    #[test]
    fn automatic_renewal_and_unsubscribe() {
        let (d, daemon) = fake_daemon();
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        sub.set_renew_interval(Duration::from_millis(40));
        let server = std::thread::spawn(move || {
            let from = handshake(&d, [9; 16]);
            let start = Instant::now();
            let mut renewals = 0;
            loop {
                let (r, f) = request_from(&d);
                assert_eq!((r.cookie, f), (Cookie([9; 16]), from));
                match r.op {
                    Op::Subscribe => renewals += 1,
                    Op::Unsubscribe => break,
                }
            }
            (renewals, start.elapsed())
        });
        sub.subscribe(STEP).unwrap();
        assert!(sub.recv(STEP).unwrap().is_some());
        // Nothing more comes; recv waits out its timeout, renewing.
        let t = Instant::now();
        assert!(sub.recv(Duration::from_millis(300)).unwrap().is_none());
        assert!(t.elapsed() >= Duration::from_millis(300));
        sub.unsubscribe().unwrap();
        assert!(!sub.is_subscribed());
        let (renewals, _) = server.join().unwrap();
        assert!(
            (3..=9).contains(&renewals),
            "{renewals} renewals in 300 ms at 40 ms"
        );
        // No renewals after the unsubscribe.
        let sent = sub.counters().requests_sent;
        assert!(sub.recv(Duration::from_millis(100)).unwrap().is_none());
        assert_eq!(sub.counters().requests_sent, sent);
    }

    #[test]
    fn refused_datagrams_are_counted_by_kind() {
        let (d, daemon) = fake_daemon();
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        let me = sub.local_addr().unwrap();
        let me = SocketAddr::from(([127, 0, 0, 1], me.port()));
        let mut bad_crc = pose(5);
        bad_crc[30] ^= 1;
        let mut bad_cookie_crc = cookie_reply([4; 16]);
        bad_cookie_crc[10] ^= 1;
        let mut bad_mode = pose(6);
        bad_mode[16] = 9;
        let crc = crc32(&bad_mode[..92]);
        bad_mode[92..].copy_from_slice(&crc.to_le_bytes());
        let mut long = [0u8; 97];
        long[..96].copy_from_slice(&pose(7));
        for bytes in [
            &bad_crc[..],
            &bad_cookie_crc[..],
            &bad_mode[..],
            &long[..],
            &pose(8)[..95],
            b"hello",
            &[0u8; 96][..],
        ] {
            d.send_to(bytes, me).unwrap();
        }
        d.send_to(&pose(9), me).unwrap();
        let rx = sub.recv(STEP).unwrap().unwrap();
        assert_eq!(rx.telegram.sequence, 9);
        let c = *sub.counters();
        assert_eq!((c.telegrams, c.crc_errors, c.other_malformed), (1, 2, 5));
        assert_eq!(c.malformed.bad_crc, 2);
        assert_eq!(c.malformed.unknown_mode, 1);
        assert_eq!(c.malformed.wrong_length, 3);
        assert_eq!(c.malformed.bad_magic, 1);
        assert_eq!(c.cookies_received, 0);
        assert_eq!(sub.cookie(), Cookie::ZERO);
        assert!(matches!(
            sub.last_malformed(),
            Some(Malformed {
                error: DecodeError::BadMagic([0, 0, 0, 0]),
                ..
            })
        ));
        assert!(sub.recv(Duration::from_millis(50)).unwrap().is_none());
    }

    #[test]
    fn subscribe_gives_up_after_its_timeout() {
        let (d, daemon) = fake_daemon();
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        sub.set_retry_interval(Duration::from_millis(100));
        let t = Instant::now();
        let e = sub.subscribe(Duration::from_millis(450)).unwrap_err();
        let took = t.elapsed();
        assert!(matches!(e, ClientError::NoAnswer { .. }), "{e}");
        assert!(e.to_string().contains("no answer from 127.0.0.1:"), "{e}");
        assert!(
            took >= Duration::from_millis(450) && took < STEP,
            "{took:?}"
        );
        assert!(!sub.is_subscribed());
        // The first request and about one retry per 100 ms, all zero-cookie.
        let sent = sub.counters().requests_sent;
        assert!((2..=6).contains(&sent), "{sent} requests");
        for _ in 0..sent {
            assert_eq!(request_from(&d).0.cookie, Cookie::ZERO);
        }
    }

    #[test]
    fn a_cookie_without_a_telegram_is_told_apart() {
        let (d, daemon) = fake_daemon();
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        let server = std::thread::spawn(move || {
            let (_, from) = request_from(&d);
            d.send_to(&cookie_reply([5; 16]), from).unwrap();
        });
        let e = sub.subscribe(Duration::from_millis(300)).unwrap_err();
        server.join().unwrap();
        assert!(matches!(e, ClientError::NoTelegram { .. }), "{e}");
        assert!(e.to_string().contains("table full"), "{e}");
    }

    #[test]
    fn send_raw_and_a_given_local_address() {
        let (d, daemon) = fake_daemon();
        let sub = Subscriber::connect(daemon, Some("127.0.0.1:0".parse().unwrap())).unwrap();
        let local = sub.local_addr().unwrap();
        assert_eq!(local.ip(), std::net::IpAddr::from([127, 0, 0, 1]));
        assert_eq!(sub.daemon(), daemon);
        sub.send_raw(b"TFS1 nonsense").unwrap();
        let mut b = [0u8; 64];
        let (n, from) = d.recv_from(&mut b).unwrap();
        assert_eq!((&b[..n], from), (&b"TFS1 nonsense"[..], local));
    }

    #[test]
    fn ipv6_daemon_gets_an_ipv6_socket() {
        let Ok(d) = UdpSocket::bind("[::1]:0") else {
            return; // no IPv6 loopback on this machine
        };
        let sub = Subscriber::connect(d.local_addr().unwrap(), None).unwrap();
        assert!(sub.local_addr().unwrap().is_ipv6());
    }

    #[test]
    fn datagrams_from_another_address_are_dropped_unread() {
        let (d, daemon) = fake_daemon();
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        let me = SocketAddr::from(([127, 0, 0, 1], sub.local_addr().unwrap().port()));
        let stranger = UdpSocket::bind("127.0.0.1:0").unwrap();
        // Perfect datagrams, just from the wrong address.
        for k in 0..20 {
            stranger.send_to(&pose(100 + k), me).unwrap();
            stranger
                .send_to(&cookie_reply([k as u8 + 1; 16]), me)
                .unwrap();
        }
        d.send_to(&pose(1), me).unwrap();
        let rx = sub.recv(STEP).unwrap().unwrap();
        assert_eq!((rx.telegram.sequence, rx.from), (1, daemon));
        assert!(sub.recv(Duration::from_millis(50)).unwrap().is_none());
        let c = *sub.counters();
        assert_eq!((c.telegrams, c.foreign, c.cookies_received), (1, 40, 0));
        assert_eq!(
            sub.cookie(),
            Cookie::ZERO,
            "no cookie taken from a stranger"
        );
        assert!(matches!(
            sub.last_refused(),
            Some(Refused { refusal: Refusal::Foreign { daemon: a }, from })
                if a == daemon && from == stranger.local_addr().unwrap()
        ));
    }

    #[test]
    fn a_telegram_not_later_than_the_last_is_dropped() {
        let (d, daemon) = fake_daemon();
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        let me = SocketAddr::from(([127, 0, 0, 1], sub.local_addr().unwrap().port()));
        // pose(k) carries time 1000 + k.
        for k in [3, 3, 1, 4, 2, 4, 5] {
            d.send_to(&pose(k), me).unwrap();
        }
        let mut got = Vec::new();
        while let Some(rx) = sub.recv(Duration::from_millis(100)).unwrap() {
            got.push(rx.telegram.sequence);
        }
        assert_eq!(got, [3, 4, 5]);
        assert_eq!(sub.counters().replayed, 4);
        assert!(matches!(
            sub.last_refused().unwrap().refusal,
            Refusal::NotNewer {
                time_unix_ns: 1_004,
                last_unix_ns: 1_004
            }
        ));
    }

    #[test]
    fn a_spoofed_cookie_stream_is_echoed_at_most_once_per_retry_interval() {
        // Without a key nothing tells a cookie reply from the daemon's
        // address apart from a spoofed one; the echo is rate-limited so a
        // flood of them costs one request per retry interval.
        let (d, daemon) = fake_daemon();
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        sub.set_renew_interval(Duration::from_secs(30));
        let server = std::thread::spawn(move || {
            let from = handshake(&d, [1; 16]);
            for k in 0..200u8 {
                d.send_to(&cookie_reply([k.wrapping_add(2); 16]), from)
                    .unwrap();
            }
            d.send_to(&pose(1), from).unwrap();
            d.set_read_timeout(Some(Duration::from_millis(100)))
                .unwrap();
            let mut b = [0u8; 200];
            let mut echoes = 0;
            while d.recv_from(&mut b).is_ok() {
                echoes += 1;
            }
            echoes
        });
        sub.subscribe(STEP).unwrap();
        assert_eq!(sub.recv(STEP).unwrap().unwrap().telegram.sequence, 0);
        assert_eq!(sub.recv(STEP).unwrap().unwrap().telegram.sequence, 1);
        let echoes = server.join().unwrap();
        assert_eq!(echoes, 1, "one echo for 200 changed cookies");
        assert_eq!(sub.counters().cookies_received, 201);
    }

    fn test_key() -> AuthKey {
        AuthKey::new(std::array::from_fn(|i| i as u8 + 1))
    }

    fn auth_request_from(
        s: &UdpSocket,
        key: &AuthKey,
    ) -> (SubscriptionRequest, RequestId, SocketAddr) {
        let mut b = [0u8; 200];
        let (n, from) = s.recv_from(&mut b).expect("a request in time");
        let (r, id) = SubscriptionRequest::decode_authenticated(&b[..n], key).unwrap();
        (r, id, from)
    }

    fn auth_cookie_reply(key: &AuthKey, c: [u8; 16], id: RequestId) -> AuthDatagram {
        let mut d = [0; AUTH_DATAGRAM_LEN];
        CookieReply { cookie: Cookie(c) }.encode_authenticated(key, id, &mut d);
        d
    }

    fn auth_pose(key: &AuthKey, seq: u32, session: u64) -> AuthDatagram {
        let mut t = PoseTelegram::invalid(Flags::default(), seq, 1_000 + u64::from(seq), None);
        t.mode = Mode::Tracker;
        t.sigma_m = [0.01; 3];
        let mut d = [0; AUTH_DATAGRAM_LEN];
        t.encode_authenticated(key, session, &mut d);
        d
    }

    #[test]
    fn with_a_key_only_fresh_authentic_datagrams_of_this_session_count() {
        let key = test_key();
        let (d, daemon) = fake_daemon();
        let mut sub = Subscriber::connect(daemon, None)
            .unwrap()
            .with_auth_key(test_key());
        let session = sub.session();
        assert!(sub.is_authenticated() && session != 0);
        let k = key.clone();
        let server = std::thread::spawn(move || {
            let (r, id, from) = auth_request_from(&d, &k);
            assert_eq!(
                (r.op, r.cookie, id),
                (
                    Op::Subscribe,
                    Cookie::ZERO,
                    RequestId { session, number: 1 }
                )
            );
            let first_reply = auth_cookie_reply(&k, [7; 16], id);
            d.send_to(&first_reply, from).unwrap();
            let (r, id2, _) = auth_request_from(&d, &k);
            assert_eq!((r.cookie, id2.number), (Cookie([7; 16]), 2));
            d.send_to(&auth_pose(&k, 0, session), from).unwrap();
            // The attacks, each from the daemon's own address:
            let other = AuthKey::new([9; 32]);
            let attacks: Vec<Vec<u8>> = vec![
                // the genuine first reply again (request 1 was answered),
                first_reply.to_vec(),
                // a reply to a request never sent,
                auth_cookie_reply(
                    &k,
                    [8; 16],
                    RequestId {
                        session,
                        number: 99,
                    },
                )
                .to_vec(),
                // a reply of another session,
                auth_cookie_reply(
                    &k,
                    [8; 16],
                    RequestId {
                        session: session ^ 1,
                        number: 3,
                    },
                )
                .to_vec(),
                // a forged reply and telegram (another key),
                auth_cookie_reply(&other, [8; 16], RequestId { session, number: 3 }).to_vec(),
                auth_pose(&other, 5, session).to_vec(),
                // a telegram of another session,
                auth_pose(&k, 6, session ^ 0x55).to_vec(),
                // the acknowledging telegram again,
                auth_pose(&k, 0, session).to_vec(),
                // unauthenticated forms,
                pose(7).to_vec(),
                cookie_reply([8; 16]).to_vec(),
            ];
            for a in &attacks {
                d.send_to(a, from).unwrap();
            }
            d.send_to(&auth_pose(&k, 1, session), from).unwrap();
            // Nothing above may make the client send a request.
            d.set_read_timeout(Some(Duration::from_millis(150)))
                .unwrap();
            let mut b = [0u8; 200];
            assert!(
                d.recv_from(&mut b).is_err(),
                "a request in answer to an attack"
            );
            attacks.len()
        });
        sub.subscribe(STEP).unwrap();
        assert_eq!(sub.recv(STEP).unwrap().unwrap().telegram.sequence, 0);
        assert_eq!(sub.recv(STEP).unwrap().unwrap().telegram.sequence, 1);
        let attacks = server.join().unwrap() as u64;
        assert!(sub.recv(Duration::from_millis(50)).unwrap().is_none());
        let c = *sub.counters();
        assert_eq!(sub.cookie(), Cookie([7; 16]));
        assert_eq!(
            (c.telegrams, c.cookies_received, c.requests_sent),
            (2, 1, 2)
        );
        assert_eq!(c.forged, 2);
        assert_eq!(c.replayed, 5);
        assert_eq!(c.malformed.unauthenticated, 2);
        assert_eq!(c.forged + c.replayed + c.other_malformed, attacks);
    }

    #[test]
    fn with_a_key_against_the_real_table() {
        let (d, daemon) = fake_daemon();
        let server = std::thread::spawn(move || {
            let output = OutputConfig {
                auth_key: Some(test_key()),
                ..OutputConfig::default()
            };
            let mut table = SubscriptionTable::new(&SubscriptionParams::from(&output), [3; 16]);
            let key = table.auth_key().unwrap().clone();
            let start = Instant::now();
            let now = || Timestamp(start.elapsed().as_nanos() as i64);
            let mut b = [0u8; 200];
            d.set_read_timeout(Some(Duration::from_millis(5))).unwrap();
            let mut events = Vec::new();
            while start.elapsed() < STEP && !events.contains(&Event::Unsubscribed) {
                if let Ok((n, from)) = d.recv_from(&mut b) {
                    let r = table.on_datagram(now(), from, &b[..n]);
                    events.push(r.event);
                    if let Some(reply) = r.datagram {
                        d.send_to(reply.as_bytes(), from).unwrap();
                    }
                }
                let t = now();
                let due: Vec<_> = table.due(t, 100.0, Mode::Invalid).collect();
                for dispatch in due {
                    let mut tel = PoseTelegram::invalid(Flags::default(), 0, realtime_ns(), None);
                    dispatch.apply(&mut tel);
                    let mut out = [0; AUTH_DATAGRAM_LEN];
                    tel.encode_authenticated(&key, dispatch.session, &mut out);
                    d.send_to(&out, dispatch.addr).unwrap();
                }
            }
            events
        });
        let mut sub = Subscriber::connect(daemon, None)
            .unwrap()
            .with_auth_key(test_key());
        sub.set_renew_interval(Duration::from_millis(50));
        sub.subscribe(STEP).unwrap();
        let mut seqs = Vec::new();
        let until = Instant::now() + Duration::from_millis(300);
        while Instant::now() < until {
            if let Some(rx) = sub.recv(Duration::from_millis(100)).unwrap() {
                seqs.push(rx.telegram.sequence);
            }
        }
        sub.unsubscribe().unwrap();
        let events = server.join().unwrap();
        assert_eq!(seqs[0], 0);
        assert!(seqs.windows(2).all(|w| w[1] == w[0] + 1), "{seqs:?}");
        assert!(seqs.len() > 5, "{seqs:?}");
        assert_eq!(events[..2], [Event::CookieIssued, Event::Subscribed]);
        assert!(events.iter().filter(|e| **e == Event::Renewed).count() >= 2);
        assert_eq!(events.last(), Some(&Event::Unsubscribed));
        let c = sub.counters();
        assert_eq!(
            c.forged + c.replayed + c.foreign + c.other_malformed,
            0,
            "{c:?}"
        );
    }

    #[test]
    fn a_keyed_client_and_a_plain_daemon_do_not_talk() {
        // The plain table refuses TFSA as malformed; a plain client refuses
        // TFPA as needing a key: neither mistakes the other's datagrams.
        let mut plain =
            SubscriptionTable::new(&SubscriptionParams::from(&OutputConfig::default()), [3; 16]);
        let mut req = [0u8; AUTH_DATAGRAM_LEN];
        SubscriptionRequest {
            op: Op::Subscribe,
            cookie: Cookie::ZERO,
        }
        .encode_authenticated(
            &test_key(),
            RequestId {
                session: 1,
                number: 1,
            },
            &mut req,
        );
        let r = plain.on_datagram(Timestamp(0), "127.0.0.1:5000".parse().unwrap(), &req);
        assert_eq!(r.datagram, None);
        assert_eq!(plain.counters().malformed.needs_key, 1);
        let (d, daemon) = fake_daemon();
        let mut sub = Subscriber::connect(daemon, None).unwrap();
        let me = SocketAddr::from(([127, 0, 0, 1], sub.local_addr().unwrap().port()));
        d.send_to(&auth_pose(&test_key(), 0, sub.session()), me)
            .unwrap();
        assert!(sub.recv(Duration::from_millis(100)).unwrap().is_none());
        assert_eq!(sub.counters().malformed.needs_key, 1);
    }
}
