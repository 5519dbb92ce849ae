//! The UDP stream under attack, on loopback against the real daemon
//! (docs/operations.md, "Threat model"; docs/udp-output.md): forged,
//! replayed and foreign-source telegrams and cookie replies sent to a
//! subscriber, with and without `output.auth_key_file`; forged,
//! unauthenticated and replayed requests sent to the daemon; one host
//! taking every slot; a flood from outside `allow` against 4096 leases.
//!
//! Attacks come from other local sockets, and, for an attacker on the path
//! (who can send from the daemon's address), from a relay between the
//! subscriber and the daemon that forwards the real traffic and injects
//! its own. Every case counts what it tried and asserts that none of it
//! was accepted; each test prints its count (`--nocapture`). Bounded: a
//! few thousand datagrams and a few seconds each.

mod support;

use std::io::{Read as _, Write as _};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::os::unix::fs::PermissionsExt as _;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use support::daemon::{Daemon, assert_sane, collect, config_for, free_udp_port};
use trackfuse::client::{ClientError, Received, Subscriber};
use trackfuse::sim::devices::SimulatedDevices;
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::fused::Mode;
use trackfuse_protocol::auth::AuthKey;
use trackfuse_protocol::telegram::{
    AUTH_DATAGRAM_LEN, Cookie, CookieReply, DATAGRAM_LEN, Flags, Op, PoseTelegram, RequestId,
    SubscriptionRequest, crc32,
};

const MAX_AGE: Duration = Duration::from_millis(500);
/// The key of the keyed daemons, as its file holds it.
const KEY_HEX: &str = "8f1c2a9b3e4d5f60718293a4b5c6d7e8f90a1b2c3d4e5f60718293a4b5c6d7e8";

fn key() -> AuthKey {
    AuthKey::from_hex_text(KEY_HEX).unwrap()
}

/// A daemon reading its own simulated devices (dropped first).
struct Rig {
    daemon: Daemon,
    _devices: SimulatedDevices,
    _dir: support::Scratch,
}

/// The "visible" scenario, 200 Hz AHRS, `duration_s` long.
fn scenario(duration_s: f64) -> Scenario {
    let mut s = Scenario::by_name("visible", 5).unwrap();
    s.duration_s = duration_s;
    s
}

/// A daemon on the devices of `scenario`; with `keyed`, its
/// `output.auth_key_file` holds [`KEY_HEX`] (mode 0600).
fn rig(name: &str, scenario: Scenario, keyed: bool, output_extra: &str) -> Rig {
    let dir = support::scratch(&format!("adversarial-{name}"));
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = SocketAddr::from(([127, 0, 0, 1], free_udp_port()));
    let mut extra = output_extra.to_string();
    if keyed {
        let path = dir.join("auth.key");
        std::fs::write(&path, format!("{KEY_HEX}\n")).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
        extra.push_str("\nauth_key_file = \"auth.key\"");
    }
    let mut config = config_for(&scenario, &devices, listen, &extra);
    if output_extra.contains("allow = ") {
        config = config.replacen("allow = [\"127.0.0.0/8\"]\n", "", 1);
    }
    let daemon = Daemon::start(&dir, &config, listen);
    Rig {
        daemon,
        _devices: devices,
        _dir: dir,
    }
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// A forged pose: tracker mode, sigma 1 um, at (999, 999, 0) m, stamped
/// `time_unix_ns`.
fn forged_pose(sequence: u32, time_unix_ns: u64) -> PoseTelegram {
    let mut t = PoseTelegram::invalid(Flags::default(), sequence, time_unix_ns, Some(0));
    t.mode = Mode::Tracker;
    t.position_m = [999.0, 999.0, 0.0];
    t.sigma_m = [1e-6; 3];
    t
}

fn plain(t: &PoseTelegram) -> Vec<u8> {
    let mut b = [0u8; DATAGRAM_LEN];
    t.encode(&mut b);
    b.to_vec()
}

fn signed(t: &PoseTelegram, key: &AuthKey, session: u64) -> Vec<u8> {
    let mut b = [0u8; AUTH_DATAGRAM_LEN];
    t.encode_authenticated(key, session, &mut b);
    b.to_vec()
}

fn plain_cookie(c: [u8; 16]) -> Vec<u8> {
    let mut b = [0u8; DATAGRAM_LEN];
    CookieReply { cookie: Cookie(c) }.encode(&mut b);
    b.to_vec()
}

fn signed_cookie(c: [u8; 16], key: &AuthKey, id: RequestId) -> Vec<u8> {
    let mut b = [0u8; AUTH_DATAGRAM_LEN];
    CookieReply { cookie: Cookie(c) }.encode_authenticated(key, id, &mut b);
    b.to_vec()
}

/// Nothing forged got through: every accepted telegram is the daemon's
/// (from its address, a plausible pose, never the forged one).
fn assert_none_forged(what: &str, telegrams: &[Received], daemon: SocketAddr) {
    for r in telegrams {
        assert_eq!(r.from, daemon, "{what}: a telegram from {}", r.from);
        assert_ne!(
            r.telegram.position_m[0], 999.0,
            "{what}: a forged pose accepted"
        );
    }
}

/// The sequence goes up by one throughout: no real telegram lost.
fn assert_continuous(what: &str, telegrams: &[Received]) {
    assert!(!telegrams.is_empty(), "{what}: no telegrams");
    for w in telegrams.windows(2) {
        assert_eq!(
            w[1].telegram.sequence,
            w[0].telegram.sequence.wrapping_add(1),
            "{what}: sequence {} then {}",
            w[0].telegram.sequence,
            w[1].telegram.sequence
        );
    }
}

/// Receives for `duration` on another thread while `attack` runs here;
/// returns what was received and the subscriber.
fn under_attack(
    mut sub: Subscriber,
    duration: Duration,
    attack: impl FnOnce(),
) -> (Vec<Received>, Subscriber) {
    std::thread::scope(|s| {
        let h = s.spawn(move || {
            let got = collect(&mut sub, duration);
            (got, sub)
        });
        std::thread::sleep(Duration::from_millis(200));
        attack();
        h.join().unwrap()
    })
}

/// Paces an attack of many datagrams: a pause after every 20, so that
/// what is measured is the client's judgement of each one, not the kernel
/// dropping datagrams (attacks and real telegrams alike) from a receive
/// buffer a burst has filled. (A flood can always do that: it is denial of
/// service, which nothing at this layer prevents.)
struct Pace(u64);

impl Pace {
    fn tick(&mut self) {
        self.0 += 1;
        if self.0.is_multiple_of(20) {
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

/// The subscriber's address as a sender on loopback sees it.
fn loopback_addr(sub: &Subscriber) -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], sub.local_addr().unwrap().port()))
}

// ---------------------------------------------------------------------------
// A relay on the path: the subscriber talks to it as to the daemon.
// ---------------------------------------------------------------------------

/// Forwards one client's datagrams to the daemon and the daemon's back,
/// keeps a copy of everything the daemon sent, and injects datagrams of
/// its own to the client from the address the client takes for the
/// daemon's.
struct Relay {
    /// What the client sends to.
    addr: SocketAddr,
    front: UdpSocket,
    client: Arc<Mutex<Option<SocketAddr>>>,
    captured: Arc<Mutex<Vec<Vec<u8>>>>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
}

impl Relay {
    fn start(daemon: SocketAddr) -> Self {
        let front = UdpSocket::bind("127.0.0.1:0").unwrap();
        let back = UdpSocket::bind("127.0.0.1:0").unwrap();
        for s in [&front, &back] {
            s.set_read_timeout(Some(Duration::from_millis(20))).unwrap();
        }
        let addr = front.local_addr().unwrap();
        let client = Arc::new(Mutex::new(None));
        let captured = Arc::new(Mutex::new(Vec::new()));
        let stop = Arc::new(AtomicBool::new(false));
        let up = {
            let (front, back) = (front.try_clone().unwrap(), back.try_clone().unwrap());
            let (client, stop) = (client.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut b = [0u8; 2048];
                while !stop.load(Ordering::Relaxed) {
                    if let Ok((n, from)) = front.recv_from(&mut b) {
                        *client.lock().unwrap() = Some(from);
                        let _ = back.send_to(&b[..n], daemon);
                    }
                }
            })
        };
        let down = {
            let (front, back) = (front.try_clone().unwrap(), back);
            let (client, captured, stop) = (client.clone(), captured.clone(), stop.clone());
            std::thread::spawn(move || {
                let mut b = [0u8; 2048];
                while !stop.load(Ordering::Relaxed) {
                    if let Ok((n, _)) = back.recv_from(&mut b) {
                        // Forwarded before it is kept: a copy the test
                        // replays has always reached the client first.
                        if let Some(c) = *client.lock().unwrap() {
                            let _ = front.send_to(&b[..n], c);
                        }
                        captured.lock().unwrap().push(b[..n].to_vec());
                    }
                }
            })
        };
        Self {
            addr,
            front,
            client,
            captured,
            stop,
            threads: vec![up, down],
        }
    }

    /// Sends `bytes` to the client as if from the daemon.
    fn inject(&self, bytes: &[u8]) {
        let c = self.client.lock().unwrap().expect("a client");
        self.front.send_to(bytes, c).unwrap();
    }

    /// Copies of what the daemon sent with this magic.
    fn captured(&self, magic: &[u8; 4]) -> Vec<Vec<u8>> {
        let c = self.captured.lock().unwrap();
        c.iter().filter(|d| d.starts_with(magic)).cloned().collect()
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

// ---------------------------------------------------------------------------
// Without a key.
// ---------------------------------------------------------------------------

#[test]
fn without_a_key_forged_replayed_and_foreign_datagrams_are_not_accepted() {
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig("plain", scenario(20.0), false, "rate_hz = 100.0");
    let daemon = &rig.daemon;
    let victim = daemon.subscribe();
    let victim_addr = loopback_addr(&victim);
    let mut eavesdropper = daemon.subscribe();
    // Genuine telegrams, to be replayed: the eavesdropper's own.
    let genuine: Vec<Received> = collect(&mut eavesdropper, Duration::from_millis(300));
    assert!(genuine.len() > 10);
    let attacker = UdpSocket::bind("127.0.0.1:0").unwrap();
    let requests_before = victim.counters().requests_sent;
    let mut tried = 0u64;
    let (got, victim) = under_attack(victim, Duration::from_millis(2500), || {
        let far = unix_ns() + 3_600_000_000_000;
        let mut pace = Pace(0);
        // The 50 forged TFP1 (newer than anything real), 2000
        // forged TFC1 with changing cookies, and genuine telegrams replayed.
        for k in 0..50u32 {
            attacker
                .send_to(&plain(&forged_pose(k, far + u64::from(k))), victim_addr)
                .unwrap();
            tried += 1;
            pace.tick();
        }
        for k in 0..2000u32 {
            let mut c = [0u8; 16];
            c[..4].copy_from_slice(&k.to_le_bytes());
            c[15] = 1;
            attacker.send_to(&plain_cookie(c), victim_addr).unwrap();
            tried += 1;
            pace.tick();
        }
        for r in &genuine {
            attacker.send_to(&plain(&r.telegram), victim_addr).unwrap();
            tried += 1;
            pace.tick();
        }
    });
    let c = *victim.counters();
    println!(
        "without a key, from another socket: {tried} attacks; victim accepted {} real telegrams, refused {} foreign; requests {} (before {requests_before}), cookies taken {}",
        got.len(),
        c.foreign,
        c.requests_sent,
        c.cookies_received
    );
    assert_eq!(c.foreign, tried, "{c:?}");
    assert_none_forged("victim", &got, daemon.listen);
    assert_continuous("victim", &got);
    assert_sane(&got, MAX_AGE);
    assert!(got.len() > 200, "{}", got.len());
    // The cookie flood made it send nothing beyond its renewals (every
    // 3 s: none or one in 2.5 s).
    assert!(c.requests_sent - requests_before <= 1, "{c:?}");
    assert_eq!(c.cookies_received, 1, "only the daemon's own cookie");
}

#[test]
fn without_a_key_an_attacker_on_the_path_cannot_replay_nor_make_the_client_flood() {
    // On the path an attacker sends from the daemon's address. Without a
    // key it can forge a fresh pose (docs/operations.md says so; that is
    // what the key is for), but replays of real telegrams are refused by
    // their time, and a flood of cookie replies costs at most one request
    // per retry interval.
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig("plain-path", scenario(20.0), false, "rate_hz = 100.0");
    let relay = Relay::start(rig.daemon.listen);
    let mut victim = Subscriber::connect(relay.addr, None).unwrap();
    victim.subscribe(Duration::from_secs(5)).unwrap();
    let before = collect(&mut victim, Duration::from_millis(300));
    let requests_before = victim.counters().requests_sent;
    let mut tried = 0u64;
    let (got, victim) = under_attack(victim, Duration::from_millis(2500), || {
        let mut pace = Pace(0);
        let captured = relay.captured(b"TFP1");
        for d in &captured {
            relay.inject(d);
            tried += 1;
            pace.tick();
        }
        for k in 0..2000u32 {
            let mut c = [0u8; 16];
            c[..4].copy_from_slice(&k.to_le_bytes());
            c[15] = 2;
            relay.inject(&plain_cookie(c));
            tried += 1;
            pace.tick();
        }
    });
    let c = *victim.counters();
    let echoes = c.requests_sent - requests_before;
    println!(
        "without a key, on the path: {tried} attacks ({} replays, 2000 cookie replies); {} replays refused, {echoes} requests sent in answer, {} real telegrams",
        tried - 2000,
        c.replayed,
        got.len()
    );
    assert_eq!(c.replayed, tried - 2000, "{c:?}");
    assert_none_forged("victim", &got, relay.addr);
    let mut all = before;
    all.extend(got.iter().copied());
    assert_continuous("victim", &all);
    // At most one echo per 0.5 s retry interval over 2.3 s of flood, plus
    // a renewal.
    assert!(echoes <= 7, "{echoes} requests for 2000 cookie replies");
}

#[test]
fn one_host_cannot_take_every_slot() {
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig("per-host", scenario(15.0), false, "rate_hz = 50.0");
    let daemon = &rig.daemon;
    // 31 source ports of 127.0.0.1 against the default 32 slots.
    let mut hog = Vec::new();
    let mut refused = 0;
    for _ in 0..31 {
        let mut s =
            Subscriber::connect(daemon.listen, Some("127.0.0.1:0".parse().unwrap())).unwrap();
        s.set_retry_interval(Duration::from_millis(50));
        // The first four must get in (time enough on a loaded machine);
        // the rest are refused in silence (a newcomer from a full host
        // gets not even a cookie).
        let wait = if hog.len() < 4 { 3000 } else { 150 };
        match s.subscribe(Duration::from_millis(wait)) {
            Ok(()) => hog.push(s),
            Err(ClientError::NoAnswer { .. }) if hog.len() == 4 => refused += 1,
            Err(e) => panic!("hog port {}: {e}", hog.len() + refused + 1),
        }
    }
    println!(
        "one host: 31 ports, {} leases, {refused} refused",
        hog.len()
    );
    assert_eq!((hog.len(), refused), (4, 27));
    // A controller on another host gets in at once and streams.
    let mut controller =
        Subscriber::connect(daemon.listen, Some("127.0.0.2:0".parse().unwrap())).unwrap();
    controller
        .subscribe(Duration::from_secs(2))
        .expect("a controller on another host subscribes");
    let got = collect(&mut controller, Duration::from_millis(500));
    assert_continuous("controller", &got);
    assert_sane(&got, MAX_AGE);
    daemon.wait_for_log("output.max_per_host", Duration::from_secs(2));
}

// ---------------------------------------------------------------------------
// With a key.
// ---------------------------------------------------------------------------

fn keyed_subscriber(to: SocketAddr) -> Subscriber {
    let mut s = Subscriber::connect(to, None).unwrap().with_auth_key(key());
    s.subscribe(Duration::from_secs(5))
        .expect("subscribed with the key");
    s
}

/// Every kind of attack on the keyed client behind `relay` (of
/// `session`), paced; returns how many of each kind were sent: 0 forged
/// with another key, 1 unauthenticated, 2 genuine telegrams of another
/// session (`others`, of `other_session`), 3 this session's replayed, 4
/// a genuine one altered, 5 the handshake's cookie reply replayed, 6
/// forged cookie replies, 7 genuine telegrams from another local socket,
/// 8 a plain cookie reply.
fn attack_from_the_path(
    relay: &Relay,
    session: u64,
    others: &[Received],
    other_session: u64,
) -> [u64; 9] {
    let wrong_key = AuthKey::new([0x5a; 32]);
    let stranger = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut tried = [0u64; 9];
    let far = unix_ns() + 3_600_000_000_000;
    let mut pace = Pace(0);
    for k in 0..200u32 {
        let t = forged_pose(k, far + u64::from(k));
        // 0: forged with another key; 1: unauthenticated.
        relay.inject(&signed(&t, &wrong_key, session));
        relay.inject(&plain(&t));
        tried[0] += 1;
        pace.tick();
        tried[1] += 1;
        pace.tick();
    }
    // 2: genuine telegrams of another session: the other client's,
    // byte for byte as the daemon signed them.
    for r in others {
        relay.inject(&signed(&r.telegram, &key(), other_session));
        tried[2] += 1;
        pace.tick();
    }
    // 3: captured genuine telegrams of this very session, replayed.
    for d in relay.captured(b"TFPA") {
        relay.inject(&d);
        tried[3] += 1;
        pace.tick();
    }
    // 4: a genuine telegram altered (a position byte, CRC made right).
    if let Some(mut d) = relay.captured(b"TFPA").pop() {
        for bit in 0..50 {
            d[24 + bit % 8] ^= 1 << (bit % 7);
            let crc = crc32(&d[..92]);
            d[92..96].copy_from_slice(&crc.to_le_bytes());
            relay.inject(&d);
            tried[4] += 1;
            pace.tick();
        }
    }
    // 5: the genuine cookie reply of the handshake, replayed; 6: 2000
    // forged cookie replies answering plausible request numbers.
    for d in relay.captured(b"TFCA") {
        for _ in 0..10 {
            relay.inject(&d);
            tried[5] += 1;
            pace.tick();
        }
    }
    for k in 0..2000u64 {
        let id = RequestId {
            session,
            number: k % 8,
        };
        relay.inject(&signed_cookie([(k % 251) as u8 + 1; 16], &wrong_key, id));
        tried[6] += 1;
        pace.tick();
    }
    // 7: all of it once more from another local socket.
    let to = *relay.client.lock().unwrap();
    for d in relay.captured(b"TFPA").iter().take(100) {
        stranger.send_to(d, to.unwrap()).unwrap();
        tried[7] += 1;
        pace.tick();
    }
    // 8: a plain cookie reply from the path.
    for k in 0..100u8 {
        relay.inject(&plain_cookie([k + 1; 16]));
        tried[8] += 1;
        pace.tick();
    }
    tried
}

#[test]
fn with_a_key_nothing_forged_or_replayed_is_accepted_even_from_the_path() {
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig("keyed-path", scenario(20.0), true, "rate_hz = 100.0");
    let daemon = &rig.daemon;
    daemon.wait_for_log("(authenticated)", Duration::from_secs(1));
    // Another keyed client's genuine telegrams (another session).
    let mut other = keyed_subscriber(daemon.listen);
    let other_session = other.session();
    let others: Vec<Received> = collect(&mut other, Duration::from_millis(200));
    assert!(!others.is_empty());
    let relay = Relay::start(daemon.listen);
    let mut victim = Subscriber::connect(relay.addr, None)
        .unwrap()
        .with_auth_key(key());
    victim.subscribe(Duration::from_secs(5)).unwrap();
    let session = victim.session();
    let before = collect(&mut victim, Duration::from_millis(300));
    assert_none_forged("victim before", &before, relay.addr);
    let requests_before = victim.counters().requests_sent;
    let cookie_before = victim.cookie();
    let mut tried = [0u64; 9];
    let (got, victim) = under_attack(victim, Duration::from_millis(2500), || {
        tried = attack_from_the_path(&relay, session, &others, other_session);
    });
    let c = *victim.counters();
    let total: u64 = tried.iter().sum();
    println!(
        "with a key, on the path: {total} attacks by kind {tried:?}; victim: {} real telegrams, refused {} forged, {} replayed, {} foreign, {} malformed; requests {} -> {}",
        got.len(),
        c.forged,
        c.replayed,
        c.foreign,
        c.other_malformed,
        requests_before,
        c.requests_sent
    );
    assert_eq!(c.forged, tried[0] + tried[4] + tried[6], "{c:?}");
    assert_eq!(c.replayed, tried[2] + tried[3] + tried[5], "{c:?}");
    assert_eq!(c.foreign, tried[7], "{c:?}");
    assert_eq!(c.other_malformed, tried[1] + tried[8], "{c:?}");
    assert_eq!(c.forged + c.replayed + c.foreign + c.other_malformed, total);
    assert_none_forged("victim", &got, relay.addr);
    let mut all = before;
    all.extend(got.iter().copied());
    assert_continuous("victim", &all);
    assert_sane(&all, MAX_AGE);
    assert_eq!(
        victim.cookie(),
        cookie_before,
        "the cookie was not replaced"
    );
    assert!(c.requests_sent - requests_before <= 1, "{c:?}");
    assert_eq!(c.cookies_received, 1);
}

/// A raw keyed client: `TFSA` requests with numbers of its choosing.
struct RawClient {
    socket: UdpSocket,
    daemon: SocketAddr,
    session: u64,
    cookie: Cookie,
}

impl RawClient {
    fn new(daemon: SocketAddr) -> Self {
        let socket = UdpSocket::bind("127.0.0.1:0").unwrap();
        socket
            .set_read_timeout(Some(Duration::from_millis(300)))
            .unwrap();
        Self {
            socket,
            daemon,
            session: 0x5e55_1011,
            cookie: Cookie::ZERO,
        }
    }

    fn request(&self, op: Op, number: u64) -> Vec<u8> {
        let mut b = [0u8; AUTH_DATAGRAM_LEN];
        SubscriptionRequest {
            op,
            cookie: self.cookie,
        }
        .encode_authenticated(
            &key(),
            RequestId {
                session: self.session,
                number,
            },
            &mut b,
        );
        b.to_vec()
    }

    fn send(&self, bytes: &[u8]) {
        self.socket.send_to(bytes, self.daemon).unwrap();
    }

    /// Telegrams of this session that arrive within `window`.
    fn telegrams(&self, window: Duration) -> usize {
        let deadline = Instant::now() + window;
        let mut b = [0u8; 2048];
        let mut n = 0;
        while Instant::now() < deadline {
            if let Ok((len, _)) = self.socket.recv_from(&mut b)
                && let Ok((_, s)) = PoseTelegram::decode_authenticated(&b[..len], &key())
            {
                n += usize::from(s == self.session);
            }
        }
        n
    }

    /// Everything that arrives within `window`.
    fn drain(&self, window: Duration) -> usize {
        let deadline = Instant::now() + window;
        let mut b = [0u8; 2048];
        let mut n = 0;
        while Instant::now() < deadline {
            n += usize::from(self.socket.recv_from(&mut b).is_ok());
        }
        n
    }
}

#[test]
fn with_a_key_the_daemon_refuses_forged_unauthenticated_and_replayed_requests() {
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig("keyed-daemon", scenario(15.0), true, "rate_hz = 50.0");
    let daemon = &rig.daemon;
    let mut tried = 0;
    // Forged (another key) and unauthenticated subscribes: no answer at
    // all, from a raw socket and from the client library.
    let raw = RawClient::new(daemon.listen);
    let mut forged = [0u8; AUTH_DATAGRAM_LEN];
    SubscriptionRequest {
        op: Op::Subscribe,
        cookie: Cookie::ZERO,
    }
    .encode_authenticated(
        &AuthKey::new([3; 32]),
        RequestId {
            session: 9,
            number: 1,
        },
        &mut forged,
    );
    let mut unauthenticated = [0u8; DATAGRAM_LEN];
    SubscriptionRequest {
        op: Op::Subscribe,
        cookie: Cookie::ZERO,
    }
    .encode(&mut unauthenticated);
    for _ in 0..100 {
        raw.send(&forged);
        raw.send(&unauthenticated);
        tried += 2;
    }
    assert_eq!(
        raw.drain(Duration::from_millis(300)),
        0,
        "an answer to a forged request"
    );
    let mut plain_client = Subscriber::connect(daemon.listen, None).unwrap();
    plain_client.set_retry_interval(Duration::from_millis(200));
    assert!(matches!(
        plain_client.subscribe(Duration::from_millis(700)),
        Err(ClientError::NoAnswer { .. })
    ));
    tried += plain_client.counters().requests_sent;

    // The keyed handshake by hand: 1 (zero cookie), 2 (the cookie).
    let mut k = RawClient::new(daemon.listen);
    k.send(&k.request(Op::Subscribe, 1));
    let mut b = [0u8; 2048];
    let (n, _) = k.socket.recv_from(&mut b).expect("a TFCA");
    let (reply, id) = CookieReply::decode_authenticated(&b[..n], &key()).unwrap();
    assert_eq!(
        id,
        RequestId {
            session: k.session,
            number: 1
        }
    );
    k.cookie = reply.cookie;
    k.send(&k.request(Op::Subscribe, 2));
    assert!(k.telegrams(Duration::from_millis(300)) > 5);
    // It unsubscribes (3), subscribes again (4); its captured unsubscribe
    // replayed, and every older request, must not cut the new lease.
    let unsubscribe = k.request(Op::Unsubscribe, 3);
    k.send(&unsubscribe);
    k.drain(Duration::from_millis(200));
    assert_eq!(
        k.telegrams(Duration::from_millis(200)),
        0,
        "the lease ended"
    );
    k.send(&k.request(Op::Subscribe, 4));
    assert!(k.telegrams(Duration::from_millis(300)) > 5);
    // A second after the last refusal, so the log's rate limit shows the
    // replays' line.
    std::thread::sleep(Duration::from_millis(1100));
    for replay in [
        unsubscribe.clone(),
        k.request(Op::Unsubscribe, 4),
        k.request(Op::Unsubscribe, 1),
    ] {
        for _ in 0..20 {
            k.send(&replay);
            tried += 1;
        }
    }
    let after = k.telegrams(Duration::from_millis(600));
    println!(
        "keyed daemon: {tried} forged, unauthenticated or replayed requests; the replayed unsubscribes left the lease streaming ({after} telegrams in 0.6 s)"
    );
    assert!(after > 15, "{after} telegrams after the replays");
    daemon.wait_for_log("replayed request", Duration::from_secs(2));
    daemon.wait_for_log("MAC mismatch", Duration::from_secs(2));
}

#[test]
fn a_reload_with_a_new_key_keeps_the_running_one() {
    // Every subscriber holds the running key: a reload that changes it is
    // refused with a warning (the rest of [output] applies), and the
    // stream goes on, authenticated with the old key.
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig("keyed-reload", scenario(15.0), true, "rate_hz = 50.0");
    let daemon = &rig.daemon;
    let mut sub = keyed_subscriber(daemon.listen);
    let before = collect(&mut sub, Duration::from_millis(300));
    let key_file = daemon.config_path.with_file_name("auth.key");
    std::fs::write(&key_file, "ff".repeat(32)).unwrap();
    let config = std::fs::read_to_string(&daemon.config_path).unwrap();
    std::fs::write(
        &daemon.config_path,
        config.replace("rate_hz = 50.0", "rate_hz = 50.0\nmax_per_host = 2"),
    )
    .unwrap();
    let hup = std::process::Command::new("kill")
        .args(["-HUP", &daemon.pid().to_string()])
        .status()
        .unwrap();
    assert!(hup.success());
    daemon.wait_for_log("SIGHUP: reloaded", Duration::from_secs(3));
    let log = daemon.log();
    let reloaded = log.iter().find(|l| l.contains("SIGHUP: reloaded")).unwrap();
    assert!(reloaded.contains("output.max_per_host"), "{reloaded}");
    assert!(
        log.iter()
            .any(|l| l.contains("WARN") && l.contains("output.auth_key_file")),
        "{}",
        log.join("\n")
    );
    let after = collect(&mut sub, Duration::from_millis(500));
    let mut all = before;
    all.extend(after.iter().copied());
    assert_continuous("across the reload", &all);
    assert!(
        after.len() > 15,
        "{} telegrams after the reload",
        after.len()
    );
    assert_eq!(sub.counters().forged, 0);
    // A newcomer with the new key gets nothing; the old key still works.
    let mut new_key = Subscriber::connect(daemon.listen, None)
        .unwrap()
        .with_auth_key(AuthKey::from_hex_text(&"ff".repeat(32)).unwrap());
    new_key.set_retry_interval(Duration::from_millis(100));
    assert!(matches!(
        new_key.subscribe(Duration::from_millis(400)),
        Err(ClientError::NoAnswer { .. })
    ));
    keyed_subscriber(daemon.listen);
}

// ---------------------------------------------------------------------------
// 4096 leases and a flood from outside allow.
// ---------------------------------------------------------------------------

/// A tiny HTTP GET of the health endpoint's metrics; the value of one
/// metric without labels.
fn metric(http: SocketAddr, name: &str) -> f64 {
    let mut s = TcpStream::connect(http).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .unwrap();
    let mut text = String::new();
    s.read_to_string(&mut text).unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
        .unwrap_or_else(|| panic!("no {name} in\n{text}"))
}

fn cpu_ticks(pid: u32) -> u64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let after = &stat[stat.rfind(')').unwrap() + 2..];
    let f: Vec<&str> = after.split(' ').collect();
    // utime and stime: fields 14 and 15 of stat, 12 and 13 after the name.
    f[11].parse::<u64>().unwrap() + f[12].parse::<u64>().unwrap()
}

/// A lease holder's socket: a small receive buffer, so the telegrams it
/// never reads cost little kernel memory.
fn holder_socket(addr: SocketAddr) -> Option<UdpSocket> {
    let s = socket2::Socket::new(socket2::Domain::IPV4, socket2::Type::DGRAM, None).ok()?;
    s.set_recv_buffer_size(2048).ok()?;
    s.bind(&addr.into()).ok()?;
    let s: UdpSocket = s.into();
    s.set_read_timeout(Some(Duration::from_millis(500))).ok()?;
    Some(s)
}

/// A subscribe request with `cookie`.
fn subscribe_datagram(cookie: Cookie) -> [u8; DATAGRAM_LEN] {
    let mut req = [0u8; DATAGRAM_LEN];
    SubscriptionRequest {
        op: Op::Subscribe,
        cookie,
    }
    .encode(&mut req);
    req
}

/// `n` leases of the daemon at `listen`, from 64 hosts of 127.0.2.0/24,
/// each through the cookie handshake; returns the holders' sockets.
fn hold_leases(listen: SocketAddr, n: usize) -> Vec<UdpSocket> {
    let mut holders = Vec::new();
    for attempt in 0..8192u16 {
        if holders.len() == n {
            break;
        }
        let host = 1 + (attempt % 64) as u8;
        let port = 20_000 + attempt / 64;
        let Some(s) = holder_socket(SocketAddr::from(([127, 0, 2, host], port))) else {
            continue;
        };
        s.send_to(&subscribe_datagram(Cookie::ZERO), listen)
            .unwrap();
        let mut b = [0u8; 256];
        let cookie = loop {
            let (n, _) = s.recv_from(&mut b).expect("a cookie for a holder");
            if let Ok(r) = CookieReply::decode(&b[..n]) {
                break r.cookie;
            }
        };
        s.send_to(&subscribe_datagram(cookie), listen).unwrap();
        holders.push(s);
    }
    holders
}

/// Subscribe requests to `listen` from outside allow (127.0.3.1),
/// `per_s` a second on schedule from `start` for `span`; returns how many
/// were sent.
fn flood_from_outside(listen: SocketAddr, start: Instant, span: Duration, per_s: f64) -> u64 {
    let sock = UdpSocket::bind("127.0.3.1:0").unwrap();
    let req = subscribe_datagram(Cookie::ZERO);
    let mut n = 0u64;
    while start.elapsed() < span {
        // `per_s` a second, on schedule (the datagrams due by now).
        let due = (start.elapsed().as_secs_f64() * per_s) as u64;
        while n < due {
            if sock.send_to(&req, listen).is_ok() {
                n += 1;
            }
        }
        std::thread::sleep(Duration::from_micros(500));
    }
    n
}

struct Window {
    fused_hz: f64,
    victim_hz: f64,
    max_gap_ms: f64,
    cpu: f64,
}

#[test]
fn a_flood_from_outside_allow_leaves_4096_leases_and_the_stream_alone() {
    let _one_at_a_time = support::daemon::exclusive();
    let http = {
        let l = TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    };
    const RATE: f64 = 10.0;
    const FLOOD_PER_S: f64 = 50_000.0;
    let rig = rig(
        "flood",
        scenario(40.0),
        false,
        &format!(
            "rate_hz = {RATE:?}\nlease_s = 600.0\nmax_subscribers = 4096\nmax_per_host = 128\nallow = [\"127.0.0.1/32\", \"127.0.2.0/24\"]\n\n[health]\nsocket = \"\"\nhttp = \"{http}\""
        ),
    );
    let daemon = &rig.daemon;
    let pid = daemon.pid();
    // The victim, then 4095 leases from 64 hosts of 127.0.2.0/24.
    let mut victim = daemon.subscribe();
    let t0 = Instant::now();
    let holders = hold_leases(daemon.listen, 4095);
    let deadline = Instant::now() + Duration::from_secs(5);
    while metric(http, "trackfuse_subscribers") < 4096.0 {
        assert!(
            Instant::now() < deadline,
            "leases: {}",
            metric(http, "trackfuse_subscribers")
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    println!(
        "flood: 4096 leases held after {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    // What queued for the victim meanwhile is read before measuring.
    collect(&mut victim, Duration::from_millis(500));

    // Two windows of 3 s: quiet, then a flood of subscribes from outside
    // allow (127.0.3.1) at 50 000 a second, where the old table, scanning
    // 4096 leases per datagram, spent 10-16 us on each.
    let measure = |victim: &mut Subscriber, flood: bool| -> (Window, u64) {
        let fused0 = metric(http, "trackfuse_fused_samples_total");
        let cpu0 = cpu_ticks(pid);
        let start = Instant::now();
        let span = Duration::from_secs(3);
        let (got, sent) = std::thread::scope(|s| {
            let flooder = s.spawn(move || {
                if !flood {
                    return 0u64;
                }
                flood_from_outside(daemon.listen, start, span, FLOOD_PER_S)
            });
            let got = collect(victim, span);
            (got, flooder.join().unwrap())
        });
        let secs = start.elapsed().as_secs_f64();
        let fused = metric(http, "trackfuse_fused_samples_total") - fused0;
        let ticks = (cpu_ticks(pid) - cpu0) as f64;
        assert_continuous("victim", &got);
        assert_sane(&got, MAX_AGE);
        let max_gap_ms = got
            .windows(2)
            .map(|w| (w[1].received_at - w[0].received_at).as_secs_f64() * 1e3)
            .fold(0.0, f64::max);
        let w = Window {
            fused_hz: fused / secs,
            victim_hz: got.len() as f64 / secs,
            max_gap_ms,
            cpu: ticks / 100.0 / secs,
        };
        (w, sent)
    };
    let (quiet, _) = measure(&mut victim, false);
    let refused0 = metric(http, "trackfuse_subscriptions_refused_total");
    let (flooded, sent) = measure(&mut victim, true);
    let refused = metric(http, "trackfuse_subscriptions_refused_total") - refused0;
    for (name, w) in [("quiet", &quiet), ("flood", &flooded)] {
        println!(
            "flood: {name}: fused {:.1} samples/s, victim {:.2} telegrams/s, longest gap {:.0} ms, daemon CPU {:.0} % of a core",
            w.fused_hz,
            w.victim_hz,
            w.max_gap_ms,
            w.cpu * 100.0
        );
    }
    println!(
        "flood: {sent} datagrams from outside allow in 3 s ({:.0}/s), {refused} refused by the daemon (the rest dropped by the kernel)",
        sent as f64 / 3.0
    );
    assert!(
        sent as f64 > 0.9 * 3.0 * FLOOD_PER_S,
        "the flood sent {sent}"
    );
    assert!(refused > 0.5 * sent as f64, "{refused} of {sent} refused");
    // The fused rate is the AHRS's (200 Hz) in both; the victim's stream
    // keeps its rate without a gap of more than two periods plus the
    // scheduler's allowance on a shared machine.
    assert!(quiet.fused_hz > 190.0, "quiet: {} Hz", quiet.fused_hz);
    assert!(
        flooded.fused_hz > 190.0,
        "flood: fused {} Hz",
        flooded.fused_hz
    );
    assert!(flooded.fused_hz > 0.95 * quiet.fused_hz);
    assert!(flooded.victim_hz > 0.9 * RATE, "{}", flooded.victim_hz);
    assert!(flooded.max_gap_ms < 250.0, "{} ms", flooded.max_gap_ms);
    assert_eq!(metric(http, "trackfuse_subscribers"), 4096.0);
    drop(holders);
}
