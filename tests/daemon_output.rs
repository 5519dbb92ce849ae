//! The real daemon's UDP output, end to end on loopback: refusals of
//! malformed and unauthorised requests, the subscriber limit, lapsing
//! leases, static (unicast and multicast) destinations, the rate limit,
//! recording and replay, and SIGTERM (`docs/replay.md`, `docs/config.md`,
//! `docs/udp-output.md`).
//!
//! Every test runs a short non-looping scenario on simulated devices and
//! is bounded to a few seconds; every stream of telegrams is checked with
//! `assert_sane`. Figures are printed for the record (`--nocapture`).

mod support;

use std::collections::HashMap;
use std::net::{Ipv4Addr, SocketAddr, UdpSocket};
use std::path::Path;
use std::sync::mpsc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use support::daemon::{Daemon, assert_sane, collect, config_for, free_udp_port};
use trackfuse::client::{ClientError, Received, Subscriber};
use trackfuse::sim::devices::{DeviceOptions, SimulatedDevices};
use trackfuse::sim::scenario::{Occlusion, OcclusionKind, Scenario};
use trackfuse_core::fused::Mode;
use trackfuse_core::time::parse_seconds;
use trackfuse_protocol::telegram::{
    Cookie, CookieReply, DATAGRAM_LEN, Op, PoseTelegram, SubscriptionRequest, crc32,
};

/// Telegrams older than this at reception fail `assert_sane` (the machine
/// running the tests is loaded; the daemon's own delay is far below).
const MAX_AGE: Duration = Duration::from_millis(500);

/// How long a request is given to draw an answer it must not draw.
const SILENCE: Duration = Duration::from_millis(300);

// ---------------------------------------------------------------------------
// Set-up.
// ---------------------------------------------------------------------------

/// A daemon reading its own simulated devices. Fields drop in order: the
/// daemon (killed) before the devices.
struct Rig {
    daemon: Daemon,
    devices: SimulatedDevices,
}

/// The "visible" scenario (the beam seen throughout, realistic sensors,
/// a 200 Hz AHRS), `duration_s` long.
fn scenario(duration_s: f64) -> Scenario {
    let mut s = Scenario::by_name("visible", 5).unwrap();
    s.duration_s = duration_s;
    s
}

fn listen_addr() -> SocketAddr {
    SocketAddr::from((Ipv4Addr::LOCALHOST, free_udp_port()))
}

/// Starts the devices of `scenario` and a daemon on them; `edit` may
/// rewrite the config text `config_for` produced (with `output_extra`).
fn rig_with(
    name: &str,
    scenario: Scenario,
    output_extra: &str,
    edit: impl FnOnce(String) -> String,
) -> Rig {
    let dir = support::scratch(&format!("output-{name}"));
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = listen_addr();
    let config = edit(config_for(&scenario, &devices, listen, output_extra));
    let daemon = Daemon::start(&dir, &config, listen);
    Rig { daemon, devices }
}

fn rig(name: &str, scenario: Scenario, output_extra: &str) -> Rig {
    rig_with(name, scenario, output_extra, |c| c)
}

// ---------------------------------------------------------------------------
// Raw datagrams.
// ---------------------------------------------------------------------------

/// Rewrites the CRC of bytes 0..92.
fn sealed(mut b: [u8; DATAGRAM_LEN]) -> [u8; DATAGRAM_LEN] {
    let crc = crc32(&b[..92]);
    b[92..].copy_from_slice(&crc.to_le_bytes());
    b
}

fn request(op: Op, cookie: Cookie) -> [u8; DATAGRAM_LEN] {
    let mut b = [0u8; DATAGRAM_LEN];
    SubscriptionRequest { op, cookie }.encode(&mut b);
    b
}

/// Every kind of malformed request docs/udp-output.md lists, built on a
/// subscribe (and an unsubscribe) carrying `cookie`, so that each would be
/// answered or acted on if it were not refused. Named for the messages.
fn malformed_requests(cookie: Cookie) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = Vec::new();
    for op in [Op::Subscribe, Op::Unsubscribe] {
        let good = request(op, cookie);
        let tag = format!("{op:?}");
        out.push((format!("{tag}: 0 bytes"), Vec::new()));
        out.push((format!("{tag}: 95 bytes"), good[..95].to_vec()));
        let mut long = good.to_vec();
        long.push(0);
        out.push((format!("{tag}: 97 bytes"), long));
        let mut huge = good.to_vec();
        huge.resize(1500, 0);
        out.push((format!("{tag}: 1500 bytes"), huge));
        let mut crc = good;
        crc[92] ^= 0x01;
        out.push((format!("{tag}: bad CRC (CRC byte flipped)"), crc.to_vec()));
        let mut body = good;
        body[40] = 0x55;
        out.push((
            format!("{tag}: bad CRC (padding changed, CRC kept)"),
            body.to_vec(),
        ));
        for magic in [*b"TFX1", *b"TFP1", *b"TFC1", *b"tfs1", *b"TFS2"] {
            let mut m = good;
            m[..4].copy_from_slice(&magic);
            out.push((
                format!("{tag}: magic {:?}", String::from_utf8_lossy(&magic)),
                sealed(m).to_vec(),
            ));
        }
        for (i, v) in [(5, 1u8), (6, 0x80), (7, 0xff)] {
            let mut r = good;
            r[i] = v;
            out.push((
                format!("{tag}: reserved byte {i} = {v:#x}"),
                sealed(r).to_vec(),
            ));
        }
        for i in [24, 60, 91] {
            let mut p = good;
            p[i] = 1;
            out.push((format!("{tag}: padding byte {i} = 1"), sealed(p).to_vec()));
        }
    }
    for code in [0u8, 3, 0x81, 0xff] {
        let mut u = request(Op::Subscribe, cookie);
        u[4] = code;
        out.push((format!("unknown op {code}"), sealed(u).to_vec()));
    }
    out
}

/// What a raw socket received.
#[derive(Debug)]
enum Incoming {
    Pose(PoseTelegram),
    Cookie(Cookie),
    /// Anything else (its bytes, for the failure message).
    #[allow(dead_code)]
    Other(Vec<u8>),
}

fn classify(bytes: &[u8]) -> Incoming {
    if let Ok(t) = PoseTelegram::decode(bytes) {
        Incoming::Pose(t)
    } else if let Ok(c) = CookieReply::decode(bytes) {
        Incoming::Cookie(c.cookie)
    } else {
        Incoming::Other(bytes.to_vec())
    }
}

/// The next datagram within `timeout`, if any.
fn recv_raw(socket: &UdpSocket, timeout: Duration) -> Option<(Incoming, SocketAddr)> {
    socket
        .set_read_timeout(Some(timeout.max(Duration::from_micros(1))))
        .unwrap();
    let mut buf = [0u8; 2048];
    match socket.recv_from(&mut buf) {
        Ok((n, from)) => Some((classify(&buf[..n]), from)),
        Err(e)
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ) =>
        {
            None
        }
        Err(e) => panic!("recv: {e}"),
    }
}

/// Everything that arrives within `window`.
fn drain_raw(socket: &UdpSocket, window: Duration) -> Vec<Incoming> {
    let deadline = Instant::now() + window;
    let mut out = Vec::new();
    loop {
        let now = Instant::now();
        if now >= deadline {
            return out;
        }
        if let Some((i, _)) = recv_raw(socket, deadline - now) {
            out.push(i);
        }
    }
}

/// A raw telegram as the support helpers take it.
fn received(telegram: PoseTelegram, from: SocketAddr) -> Received {
    Received {
        telegram,
        from,
        received_at: Instant::now(),
        received_unix_ns: unix_ns(),
    }
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

// ---------------------------------------------------------------------------
// Stream checks.
// ---------------------------------------------------------------------------

/// Asserts that the sequence numbers go up by one throughout (no telegram
/// lost, none repeated); `first`, if given, is the first one's.
fn assert_continuous(what: &str, telegrams: &[Received], first: Option<u32>) {
    assert!(!telegrams.is_empty(), "{what}: no telegrams");
    if let Some(f) = first {
        assert_eq!(telegrams[0].telegram.sequence, f, "{what}: first sequence");
    }
    let gaps: Vec<(u32, u32)> = telegrams
        .windows(2)
        .map(|w| (w[0].telegram.sequence, w[1].telegram.sequence))
        .filter(|(a, b)| a.wrapping_add(1) != *b)
        .collect();
    assert!(
        gaps.is_empty(),
        "{what}: sequence not continuous over {} telegrams: {gaps:?}",
        telegrams.len()
    );
}

/// The longest time between two receptions, ms.
fn max_reception_gap_ms(telegrams: &[Received]) -> f64 {
    telegrams
        .windows(2)
        .map(|w| (w[1].received_at - w[0].received_at).as_secs_f64() * 1e3)
        .fold(0.0, f64::max)
}

/// Telegrams per second by telegram time, and the smallest spacing (ms).
fn rate_and_min_spacing(telegrams: &[Received]) -> (f64, f64) {
    let t: Vec<u64> = telegrams.iter().map(|r| r.telegram.time_unix_ns).collect();
    let span_s = (t[t.len() - 1] - t[0]) as f64 * 1e-9;
    let min_ms = t
        .windows(2)
        .map(|w| (w[1] as i64 - w[0] as i64) as f64 * 1e-6)
        .fold(f64::INFINITY, f64::min);
    ((t.len() - 1) as f64 / span_s, min_ms)
}

// ---------------------------------------------------------------------------
// 1. Malformed datagrams and cookies.
// ---------------------------------------------------------------------------

#[test]
fn malformed_requests_get_no_reply_and_do_not_disturb_the_stream() {
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig("malformed", scenario(14.0), "rate_hz = 100.0");
    let daemon = &rig.daemon;
    let mut sub = daemon.subscribe();
    let raw = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut telegrams = collect(&mut sub, Duration::from_millis(300));
    let cookies_before = sub.counters().cookies_received;

    // From a stranger (zero cookie) and from the subscriber itself (its
    // valid cookie: a malformed unsubscribe must not end its lease).
    let from_raw = malformed_requests(Cookie::ZERO);
    let from_sub = malformed_requests(sub.cookie());
    let t0 = Instant::now();
    for ((_, a), (_, b)) in from_raw.iter().zip(&from_sub) {
        raw.send_to(a, daemon.listen).unwrap();
        sub.send_raw(b).unwrap();
        // Keep receiving meanwhile, so nothing piles up in the socket.
        telegrams.extend(collect(&mut sub, Duration::from_millis(15)));
    }
    telegrams.extend(collect(&mut sub, SILENCE));
    let barrage = t0.elapsed();
    let replies = drain_raw(&raw, Duration::from_millis(10));
    assert!(
        replies.is_empty(),
        "malformed requests were answered: {replies:?}"
    );
    let c = *sub.counters();
    assert_eq!(
        c.cookies_received, cookies_before,
        "the subscriber's malformed requests drew a TFC1: {c:?}"
    );
    assert_eq!(c.other_malformed + c.crc_errors, 0, "{c:?}");
    assert!(sub.is_subscribed());
    telegrams.extend(collect(&mut sub, Duration::from_millis(300)));
    assert_sane(&telegrams, MAX_AGE);
    assert_continuous("subscriber during the barrage", &telegrams, Some(0));
    let gap = max_reception_gap_ms(&telegrams);
    println!(
        "malformed: {} kinds x 2 sockets sent over {:.0} ms, no reply; the subscriber got {} telegrams, sequence 0..={} without a gap, longest pause {gap:.1} ms",
        from_raw.len(),
        barrage.as_secs_f64() * 1e3,
        telegrams.len(),
        telegrams.last().unwrap().telegram.sequence
    );

    // Meanwhile the raw socket goes through the handshake; the subscriber
    // keeps receiving (and renewing) all along.
    std::thread::scope(|s| {
        let h = s.spawn(|| raw_handshake(&raw, daemon.listen));
        while !h.is_finished() {
            telegrams.extend(collect(&mut sub, Duration::from_millis(50)));
        }
        h.join().unwrap()
    });

    // The first subscriber never noticed.
    let tail = collect(&mut sub, Duration::from_millis(200));
    telegrams.extend(tail);
    assert_sane(&telegrams, MAX_AGE);
    assert_continuous("subscriber to the end", &telegrams, Some(0));
    let log = daemon.log();
    let refusals = log.iter().filter(|l| l.contains("refused")).count();
    println!(
        "malformed: {refusals} rate-limited \"refused\" log lines for {} malformed requests",
        2 * from_raw.len() + 1
    );
    assert!(log.iter().any(|l| l.contains("malformed request")));
}

/// The handshake from a raw socket: a zero cookie draws a `TFC1`, a wrong
/// cookie a fresh `TFC1` and no stream, an unsubscribe without a lease
/// nothing, the right cookie the stream from sequence 0, an unsubscribe
/// its end.
fn raw_handshake(raw: &UdpSocket, listen: SocketAddr) {
    raw.send_to(&request(Op::Subscribe, Cookie::ZERO), listen)
        .unwrap();
    let cookie = match recv_raw(raw, Duration::from_secs(2)) {
        Some((Incoming::Cookie(c), from)) => {
            assert_eq!(from, listen);
            c
        }
        other => panic!("a zero-cookie subscribe drew {other:?}"),
    };
    assert!(!cookie.is_zero());
    // A wrong nonzero cookie: a fresh TFC1 (the right cookie again) and no
    // stream.
    let mut wrong = cookie;
    wrong.0[0] ^= 0x5a;
    wrong.0[15] ^= 0x01;
    raw.send_to(&request(Op::Subscribe, wrong), listen).unwrap();
    let answer = drain_raw(raw, SILENCE);
    // The same cookie again, unless a 60 s cookie slot began meanwhile
    // (then the fresh one, which is as good).
    let cookie = match answer.as_slice() {
        [Incoming::Cookie(c)] if !c.is_zero() => *c,
        _ => panic!("a wrong cookie drew {answer:?} (the cookie is {cookie:?})"),
    };
    // An unsubscribe without a lease, even with the right cookie: silence.
    raw.send_to(&request(Op::Unsubscribe, cookie), listen)
        .unwrap();
    let answer = drain_raw(raw, SILENCE);
    assert!(answer.is_empty(), "unsubscribe without a lease: {answer:?}");
    // The right cookie: the stream, from sequence 0.
    let sent = Instant::now();
    raw.send_to(&request(Op::Subscribe, cookie), listen)
        .unwrap();
    let mut stream = Vec::new();
    while stream.len() < 30 && sent.elapsed() < Duration::from_secs(3) {
        match recv_raw(raw, Duration::from_millis(200)) {
            Some((Incoming::Pose(t), from)) => stream.push(received(t, from)),
            Some((other, _)) => panic!("after the right cookie: {other:?}"),
            None => {}
        }
    }
    assert_eq!(stream.len(), 30, "the right cookie started no stream");
    assert_sane(&stream, MAX_AGE);
    assert_continuous("raw subscriber", &stream, Some(0));
    // And the unsubscribe ends it.
    raw.send_to(&request(Op::Unsubscribe, cookie), listen)
        .unwrap();
    let _ = drain_raw(raw, Duration::from_millis(150));
    let after = drain_raw(raw, SILENCE);
    assert!(after.is_empty(), "after the unsubscribe: {after:?}");
}

// ---------------------------------------------------------------------------
// 2. output.allow.
// ---------------------------------------------------------------------------

#[test]
fn sources_outside_allow_get_no_reply() {
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig_with("allow", scenario(12.0), "rate_hz = 100.0", |c| {
        let from = "allow = [\"127.0.0.0/8\"]";
        assert!(c.contains(from));
        c.replace(from, "allow = [\"127.0.0.1/32\"]")
    });
    let daemon = &rig.daemon;
    let outside: SocketAddr = "127.0.0.2:0".parse().unwrap();
    // A burst of subscribes from an outside address: no reply; one log line.
    let raw = UdpSocket::bind(outside).unwrap();
    let burst = 50;
    let t0 = Instant::now();
    for _ in 0..burst {
        raw.send_to(&request(Op::Subscribe, Cookie::ZERO), daemon.listen)
            .unwrap();
    }
    let answer = drain_raw(&raw, SILENCE);
    assert!(answer.is_empty(), "outside allow: {answer:?}");
    // The client library's subscribe from another outside port: no answer
    // at all (its retries, 0.5 s apart, cross the rate limit's second, so
    // a later line counts the suppressed ones).
    let mut stranger = Subscriber::connect(daemon.listen, Some(outside)).unwrap();
    match stranger.subscribe(Duration::from_millis(1500)) {
        Err(ClientError::NoAnswer { .. }) => {}
        other => panic!("a source outside allow: {other:?}"),
    }
    let c = *stranger.counters();
    assert_eq!((c.telegrams, c.cookies_received), (0, 0), "{c:?}");
    assert!(drain_raw(&raw, Duration::from_millis(10)).is_empty());
    daemon.wait_for_log("similar suppressed", Duration::from_secs(3));
    let requests = c.requests_sent + burst;
    let refused: Vec<String> = daemon
        .log()
        .into_iter()
        .filter(|l| l.contains("refused"))
        .collect();
    println!(
        "allow: {requests} requests from 127.0.0.2 over {:.1} s, no reply; {} log lines:\n  {}",
        t0.elapsed().as_secs_f64(),
        refused.len(),
        refused.join("\n  ")
    );
    assert!(refused.iter().all(|l| l.contains("WARN")
        && l.contains("127.0.0.2")
        && l.contains("outside output.allow")));
    // Rate-limited: one line a second, not one per request; the second
    // line counts the burst.
    assert!(
        (2..=3).contains(&refused.len()),
        "{} refusal lines for {requests} requests",
        refused.len()
    );
    let suppressed: u64 = refused
        .iter()
        .find_map(|l| l.split(" (").nth(1)?.split(' ').next()?.parse().ok())
        .unwrap();
    assert!(suppressed >= burst, "{suppressed} suppressed");

    // 127.0.0.1 is inside.
    let mut sub = Subscriber::connect(daemon.listen, Some("127.0.0.1:0".parse().unwrap())).unwrap();
    sub.subscribe(Duration::from_secs(5))
        .expect("127.0.0.1 subscribes");
    let telegrams = collect(&mut sub, Duration::from_millis(800));
    assert_sane(&telegrams, MAX_AGE);
    assert_continuous("subscriber on 127.0.0.1", &telegrams, Some(0));
    assert!(telegrams.len() > 30, "{} telegrams", telegrams.len());
    // The stranger still gets nothing.
    assert_eq!(stranger.recv(Duration::from_millis(100)).unwrap(), None);
}

// ---------------------------------------------------------------------------
// 3. output.max_subscribers.
// ---------------------------------------------------------------------------

#[test]
fn a_full_table_refuses_newcomers_and_never_evicts() {
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig(
        "max-subscribers",
        scenario(14.0),
        "rate_hz = 100.0\nmax_subscribers = 2",
    );
    let daemon = &rig.daemon;
    let mut a = daemon.subscribe();
    let mut b = daemon.subscribe();
    let (go_tx, go_rx) = mpsc::channel::<()>();
    let (left_tx, left_rx) = mpsc::channel::<Instant>();
    let (a_telegrams, b_telegrams) = std::thread::scope(|s| {
        let ha = s.spawn(|| collect(&mut a, Duration::from_millis(4500)));
        let b = &mut b;
        let hb = s.spawn(move || {
            let mut got = Vec::new();
            while go_rx.try_recv().is_err() {
                got.extend(collect(b, Duration::from_millis(50)));
            }
            b.unsubscribe().unwrap();
            left_tx.send(Instant::now()).unwrap();
            // What was in flight before the unsubscribe, then silence.
            let late = collect(b, Duration::from_millis(150));
            let after = collect(b, Duration::from_millis(400));
            (got, late, after)
        });

        // The third: no reply at all while the table is full (docs: a full
        // table answers a newcomer with silence, not even a TFC1).
        std::thread::sleep(Duration::from_millis(300));
        let mut c = daemon_subscriber(daemon);
        let refused = c.subscribe(Duration::from_millis(1500));
        let counters = *c.counters();
        println!(
            "max_subscribers: third subscriber while full: {refused:?}, {} requests, {} cookies, {} telegrams",
            counters.requests_sent, counters.cookies_received, counters.telegrams
        );
        assert!(
            matches!(refused, Err(ClientError::NoAnswer { .. })),
            "third subscriber while the table is full: {refused:?}"
        );
        assert_eq!(counters.telegrams, 0);
        assert_eq!(counters.cookies_received, 0, "a full table sent a TFC1");
        // A raw subscribe with a zero cookie is not answered either.
        let raw = UdpSocket::bind("127.0.0.1:0").unwrap();
        raw.send_to(&request(Op::Subscribe, Cookie::ZERO), daemon.listen)
            .unwrap();
        let answer = drain_raw(&raw, SILENCE);
        assert!(answer.is_empty(), "newcomer to a full table: {answer:?}");

        // One leaves; the third gets in.
        go_tx.send(()).unwrap();
        let left = left_rx.recv().unwrap();
        c.subscribe(Duration::from_secs(3))
            .expect("the third subscribes once one left");
        println!(
            "max_subscribers: third subscribed {:.0} ms after the unsubscribe",
            left.elapsed().as_secs_f64() * 1e3
        );
        let c_telegrams = collect(&mut c, Duration::from_millis(700));
        assert_sane(&c_telegrams, MAX_AGE);
        assert_continuous("third subscriber", &c_telegrams, Some(0));
        // The raw newcomer is still refused: the table is full again.
        raw.send_to(&request(Op::Subscribe, Cookie::ZERO), daemon.listen)
            .unwrap();
        let answer = drain_raw(&raw, SILENCE);
        assert!(answer.is_empty(), "newcomer to a full table: {answer:?}");
        (ha.join().unwrap(), hb.join().unwrap())
    });
    let (b_before, b_late, b_after) = b_telegrams;
    assert_sane(&a_telegrams, MAX_AGE);
    assert_continuous("first subscriber", &a_telegrams, Some(0));
    let mut b_all = b_before.clone();
    b_all.extend(b_late.iter().copied());
    assert_sane(&b_all, MAX_AGE);
    assert_continuous("second subscriber until it left", &b_all, Some(0));
    assert!(
        b_after.is_empty(),
        "{} telegrams after the unsubscribe",
        b_after.len()
    );
    let (rate_a, _) = rate_and_min_spacing(&a_telegrams);
    println!(
        "max_subscribers: first {} telegrams ({rate_a:.1}/s) without a gap over {:.1} s, longest pause {:.1} ms; second {} until it left",
        a_telegrams.len(),
        (a_telegrams.last().unwrap().received_at - a_telegrams[0].received_at).as_secs_f64(),
        max_reception_gap_ms(&a_telegrams),
        b_all.len()
    );
    assert!(a_telegrams.len() > 200, "{}", a_telegrams.len());
}

fn daemon_subscriber(daemon: &Daemon) -> Subscriber {
    Subscriber::connect(daemon.listen, None).unwrap()
}

// ---------------------------------------------------------------------------
// 4. Leases.
// ---------------------------------------------------------------------------

#[test]
fn a_lease_lapses_without_renewal_and_restarts_at_sequence_0() {
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig("lease", scenario(14.0), "rate_hz = 100.0\nlease_s = 1.0");
    let daemon = &rig.daemon;
    let mut lapsing = daemon_subscriber(daemon);
    lapsing.set_renew_interval(Duration::from_secs(3600));
    let mut renewing = daemon_subscriber(daemon);
    renewing.set_renew_interval(Duration::from_millis(300));
    // The lease starts when the daemon accepts the request, which lies
    // between sending it and the first telegram; on a loaded machine that
    // first telegram can come 100 ms and more after the acceptance, so the
    // lapse is timed from the request.
    let requested = Instant::now();
    lapsing.subscribe(Duration::from_secs(5)).unwrap();
    let subscribed = Instant::now();
    renewing.subscribe(Duration::from_secs(5)).unwrap();
    let window = Duration::from_millis(3200);
    let (lapsed, renewed) = std::thread::scope(|s| {
        let h = s.spawn(|| collect(&mut renewing, window));
        (collect(&mut lapsing, window), h.join().unwrap())
    });
    let watched = subscribed.elapsed();
    assert_sane(&lapsed, MAX_AGE);
    assert_sane(&renewed, MAX_AGE);
    assert_continuous("lapsing subscriber", &lapsed, Some(0));
    assert_continuous("renewing subscriber", &renewed, Some(0));
    let first = &lapsed[0];
    let last = lapsed.last().unwrap();
    let by_time = (last.telegram.time_unix_ns - first.telegram.time_unix_ns) as f64 * 1e-9;
    let by_reception = (last.received_at - requested).as_secs_f64();
    let first_after = (first.received_at - requested).as_secs_f64();
    let silent = watched.as_secs_f64() - (last.received_at - subscribed).as_secs_f64();
    println!(
        "lease 1.0 s, no renewal: {} telegrams, the first {first_after:.3} s and the last {by_reception:.3} s after the request ({by_time:.3} s apart by telegram time), then {silent:.2} s of silence",
        lapsed.len()
    );
    assert!(
        (0.95..=2.2).contains(&by_reception),
        "the lease lapsed {by_reception} s after the request ({by_time} s of telegrams)"
    );
    assert!(silent > 0.8, "only {silent} s of silence after the lapse");
    let span = (renewed.last().unwrap().received_at - renewed[0].received_at).as_secs_f64();
    println!(
        "renewing every 0.3 s: {} telegrams without a gap over {span:.2} s ({} requests sent), longest pause {:.1} ms",
        renewed.len(),
        renewing.counters().requests_sent,
        max_reception_gap_ms(&renewed)
    );
    assert!(span > 2.9, "the renewed stream spans only {span} s");

    // Subscribing again after the lapse is a new lease: sequence from 0.
    lapsing.subscribe(Duration::from_secs(3)).unwrap();
    let again = collect(&mut lapsing, Duration::from_millis(500));
    assert_sane(&again, MAX_AGE);
    assert_continuous("re-subscribed after the lapse", &again, Some(0));
    println!(
        "re-subscribed after the lapse: sequence {}..={}",
        again[0].telegram.sequence,
        again.last().unwrap().telegram.sequence
    );
}

// ---------------------------------------------------------------------------
// 5. Static destinations.
// ---------------------------------------------------------------------------

/// Whether a multicast datagram sent on loopback reaches a socket that
/// joined the group there; the receiving socket if so.
fn multicast_receiver(group: Ipv4Addr, port: u16) -> Result<UdpSocket, String> {
    use socket2::{Domain, Protocol, Socket, Type};
    let rx = UdpSocket::bind((group, port))
        .or_else(|_| UdpSocket::bind((Ipv4Addr::UNSPECIFIED, port)))
        .map_err(|e| format!("bind: {e}"))?;
    rx.join_multicast_v4(&group, &Ipv4Addr::LOCALHOST)
        .map_err(|e| format!("join on 127.0.0.1: {e}"))?;
    let tx = Socket::new(Domain::IPV4, Type::DGRAM, Some(Protocol::UDP))
        .map_err(|e| format!("socket: {e}"))?;
    tx.set_multicast_if_v4(&Ipv4Addr::LOCALHOST)
        .and_then(|()| tx.set_multicast_loop_v4(true))
        .and_then(|()| tx.set_multicast_ttl_v4(1))
        .map_err(|e| format!("multicast options: {e}"))?;
    tx.send_to(b"probe", &SocketAddr::from((group, port)).into())
        .map_err(|e| format!("send: {e}"))?;
    rx.set_read_timeout(Some(Duration::from_millis(500)))
        .unwrap();
    let mut buf = [0u8; 64];
    match rx.recv_from(&mut buf) {
        Ok((5, _)) if &buf[..5] == b"probe" => Ok(rx),
        Ok((n, from)) => Err(format!("probe: {n} unexpected bytes from {from}")),
        Err(e) => Err(format!("probe not received: {e}")),
    }
}

/// Receives telegrams on a plain socket for `duration`; panics on
/// anything else.
fn collect_raw(socket: &UdpSocket, duration: Duration) -> Vec<Received> {
    let deadline = Instant::now() + duration;
    let mut out = Vec::new();
    loop {
        let now = Instant::now();
        if now >= deadline {
            return out;
        }
        match recv_raw(socket, (deadline - now).min(Duration::from_millis(100))) {
            Some((Incoming::Pose(t), from)) => out.push(received(t, from)),
            Some((other, from)) => panic!("from {from}: {other:?}"),
            None => {}
        }
    }
}

#[test]
fn static_destinations_receive_without_subscribing() {
    let _one_at_a_time = support::daemon::exclusive();
    let rate_hz = 50.0;
    let unicast = UdpSocket::bind("127.0.0.1:0").unwrap();
    let unicast_addr = unicast.local_addr().unwrap();
    let group = Ipv4Addr::new(239, 255, 77, 1);
    let group_port = free_udp_port();
    let multicast = multicast_receiver(group, group_port);
    if let Err(why) = &multicast {
        println!("NOTE: multicast on loopback is not possible here ({why}); that part is skipped");
    }
    let destinations = match &multicast {
        Ok(_) => format!("\"{unicast_addr}\", \"{group}:{group_port}\""),
        Err(_) => format!("\"{unicast_addr}\""),
    };
    // The multicast telegrams leave by loopback (the default route would
    // take them out of eth0, and the daemon's socket is bound to
    // 127.0.0.1).
    let extra = format!(
        "rate_hz = {rate_hz:?}\ndestinations = [{destinations}]\nmulticast_loop = true\nmulticast_ttl = 1\nmulticast_interface = \"127.0.0.1\""
    );
    let rig = rig("static", scenario(12.0), &extra);
    let daemon = &rig.daemon;
    daemon.wait_for_log("static destinations", Duration::from_secs(1));
    let window = Duration::from_millis(2500);
    let (uni, multi) = std::thread::scope(|s| {
        let h = multicast
            .as_ref()
            .ok()
            .map(|m| s.spawn(move || collect_raw(m, window)));
        (collect_raw(&unicast, window), h.map(|h| h.join().unwrap()))
    });
    assert_sane(&uni, MAX_AGE);
    // The socket was bound before the daemon started: every telegram from
    // the first (sequence 0: static destinations count from daemon start).
    assert_continuous("static unicast destination", &uni, Some(0));
    assert!(uni.iter().all(|r| r.from == daemon.listen));
    let (rate, min_ms) = rate_and_min_spacing(&uni);
    println!(
        "static unicast {unicast_addr}: {} telegrams, {rate:.1}/s by telegram time at rate_hz {rate_hz}, min spacing {min_ms:.3} ms, modes {:?}",
        uni.len(),
        mode_counts(&uni)
    );
    assert!(
        rate > 0.8 * rate_hz && rate <= rate_hz * 1.001,
        "{rate} telegrams/s at rate_hz {rate_hz}"
    );
    if let Some(multi) = multi {
        assert_sane(&multi, MAX_AGE);
        assert_continuous("multicast destination", &multi, Some(0));
        let (rate_m, _) = rate_and_min_spacing(&multi);
        println!(
            "static multicast {group}:{group_port}: {} telegrams, {rate_m:.1}/s",
            multi.len()
        );
        assert!(
            rate_m > 0.8 * rate_hz && rate_m <= rate_hz * 1.001,
            "{rate_m}"
        );
        // Both destinations got the same estimates.
        let same = multi
            .iter()
            .filter(|m| {
                uni.iter().any(|u| {
                    u.telegram.time_unix_ns == m.telegram.time_unix_ns
                        && u.telegram.position_m == m.telegram.position_m
                })
            })
            .count();
        assert!(same * 10 >= multi.len() * 9, "{same} of {}", multi.len());
    }

    // A subscription from the static address changes nothing: the cookie
    // handshake is answered, but no second stream (no duplicates, no
    // sequence restart).
    unicast
        .send_to(&request(Op::Subscribe, Cookie::ZERO), daemon.listen)
        .unwrap();
    let mut stream = Vec::new();
    let mut cookie = None;
    let deadline = Instant::now() + Duration::from_secs(1);
    while Instant::now() < deadline {
        match recv_raw(&unicast, Duration::from_millis(50)) {
            Some((Incoming::Pose(t), from)) => stream.push(received(t, from)),
            Some((Incoming::Cookie(c), _)) if cookie.is_none() => {
                cookie = Some(c);
                unicast
                    .send_to(&request(Op::Subscribe, c), daemon.listen)
                    .unwrap();
            }
            None => {}
            other => panic!("static address subscribing: {other:?}"),
        }
    }
    assert!(cookie.is_some(), "no TFC1 for the static address");
    assert_sane(&stream, MAX_AGE);
    let mut all = uni.clone();
    all.extend(stream.iter().copied());
    assert_continuous("static destination after subscribing", &all, Some(0));
    let (rate_after, _) = rate_and_min_spacing(&stream);
    println!("static address after a subscribe: {rate_after:.1}/s, sequence runs on");
    assert!(rate_after <= rate_hz * 1.001, "{rate_after}");
}

fn mode_counts(telegrams: &[Received]) -> [usize; 3] {
    let mut n = [0; 3];
    for r in telegrams {
        n[r.telegram.mode.code() as usize] += 1;
    }
    n
}

// ---------------------------------------------------------------------------
// 6. Rate.
// ---------------------------------------------------------------------------

#[test]
fn rate_hz_limits_each_subscriber() {
    let _one_at_a_time = support::daemon::exclusive();
    let rate_hz = 50.0;
    let rig = rig("rate", scenario(12.0), "rate_hz = 50.0");
    assert_eq!(rig.devices.scenario().sensors.ahrs_rate_hz, 200.0);
    let daemon = &rig.daemon;
    let mut a = daemon.subscribe();
    std::thread::sleep(Duration::from_millis(7));
    let mut b = daemon.subscribe();
    let window = Duration::from_secs(3);
    let (ta, tb) = std::thread::scope(|s| {
        let h = s.spawn(|| collect(&mut b, window));
        (collect(&mut a, window), h.join().unwrap())
    });
    let period_ms = 1e3 / rate_hz;
    let mut results = Vec::new();
    for (name, t) in [("a", &ta), ("b", &tb)] {
        assert_sane(t, MAX_AGE);
        assert_continuous(name, t, Some(0));
        let (rate, min_ms) = rate_and_min_spacing(t);
        // Per whole second of telegram time.
        let t0 = t[0].telegram.time_unix_ns;
        let mut per_second = [0usize; 3];
        for r in t.iter() {
            let k = ((r.telegram.time_unix_ns - t0) / 1_000_000_000) as usize;
            if k < 3 {
                per_second[k] += 1;
            }
        }
        let mut spacings: Vec<f64> = t
            .windows(2)
            .map(|w| (w[1].telegram.time_unix_ns - w[0].telegram.time_unix_ns) as f64 * 1e-6)
            .collect();
        spacings.sort_by(f64::total_cmp);
        let share_at_period = spacings
            .iter()
            .filter(|s| (**s - period_ms).abs() < 1.0)
            .count() as f64
            / spacings.len() as f64;
        println!(
            "rate_hz 50, 200 Hz AHRS, subscriber {name}: {} telegrams, {rate:.1}/s by telegram time, per second {per_second:?}, spacing min {min_ms:.3} ms / median {:.3} ms / max {:.3} ms, {:.0} % at 20 ms (the rest 25 ms or more)",
            t.len(),
            support::median(spacings.clone()),
            spacings.last().unwrap(),
            share_at_period * 100.0
        );
        // The schedule's slack: half an AHRS interval, at most 2 % of the
        // period (docs/udp-output.md, "Rate").
        let floor_ms = period_ms * 0.98;
        let short = spacings.iter().filter(|s| **s < period_ms).count();
        println!(
            "  subscriber {name}: {short} of {} spacings below {period_ms:.1} ms (floor {floor_ms:.1} ms)",
            spacings.len(),
        );
        results.push((name, rate, min_ms, short));
    }
    for (name, rate, min_ms, short) in results {
        assert!(
            (rate_hz - 5.0..=rate_hz + 5.0).contains(&rate),
            "subscriber {name}: {rate} telegrams/s at rate_hz {rate_hz}"
        );
        // docs/udp-output.md, "The live stream": a telegram "when at least 1/rate_hz has passed
        // since its last one", with the schedule's slack of at most 2 %.
        assert!(
            min_ms >= period_ms * 0.98 - 1e-6,
            "subscriber {name}: telegrams {min_ms} ms apart by telegram time at rate_hz {rate_hz} ({short} spacings below {period_ms} ms)",
        );
    }
}

// ---------------------------------------------------------------------------
// 7. Recording and replay.
// ---------------------------------------------------------------------------

/// One row of OUT.csv.
#[derive(Debug, Clone, Copy)]
struct OutRow {
    t_ns: i64,
    mode: Mode,
    position: Option<[f64; 3]>,
}

fn read_out_csv(path: &Path) -> Vec<OutRow> {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text
        .lines()
        .filter(|l| !l.starts_with('#') && !l.is_empty());
    assert_eq!(
        lines.next(),
        Some("t_s,mode,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,sigma_m")
    );
    lines
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            assert_eq!(f.len(), 9, "{l}");
            let mode = match f[1] {
                "tracker" => Mode::Tracker,
                "dead_reckoning" => Mode::DeadReckoning,
                "invalid" => Mode::Invalid,
                m => panic!("mode {m:?} in {l}"),
            };
            let position =
                (mode != Mode::Invalid).then(|| [2, 3, 4].map(|i| f[i].parse::<f64>().unwrap()));
            OutRow {
                t_ns: parse_seconds(f[0]).unwrap().0,
                mode,
                position,
            }
        })
        .collect()
}

/// The times (ns) of the `ok` rows of a T.csv.
fn fix_times(path: &Path) -> Vec<i64> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .skip_while(|l| l.starts_with('#'))
        .skip(1)
        .filter(|l| l.ends_with(",ok"))
        .map(|l| parse_seconds(l.split(',').next().unwrap()).unwrap().0)
        .collect()
}

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "one recorded daemon run, then its replay compared telegram by telegram: the run's telegrams, the recording's files and the comparison's tallies all feed the asserts at the end"
)]
fn a_recording_replays_to_the_telegrams_sent() {
    let _one_at_a_time = support::daemon::exclusive();
    let mut s = scenario(9.0);
    s.occlusions = vec![Occlusion {
        start_s: 2.5,
        end_s: 3.5,
        kind: OcclusionKind::Silent,
    }];
    let dir = support::scratch("output-record");
    let rec = dir.join("rec");
    let extra = format!("rate_hz = 1000.0\n\n[record]\ndir = \"{}\"", rec.display());
    let devices = SimulatedDevices::start(
        s.clone(),
        DeviceOptions {
            ahrs_link: Some(dir.join("ahrs")),
            looping: false,
            ..DeviceOptions::default()
        },
    )
    .unwrap();
    let listen = listen_addr();
    let config = config_for(&s, &devices, listen, &extra);
    let daemon = Daemon::start(&dir, &config, listen);
    daemon.wait_for_log("recording into", Duration::from_secs(1));
    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, Duration::from_millis(5800));
    let log = daemon.log();
    let (status, took) = daemon.stop();
    println!(
        "record: SIGTERM with the recorder running: {status:?} after {:.1} ms",
        took.as_secs_f64() * 1e3
    );
    assert!(status.success(), "{status:?}\n{}", log.join("\n"));
    assert!(took < Duration::from_secs(1), "{took:?}");
    drop(devices);
    assert_sane(&telegrams, MAX_AGE);
    assert_continuous("recorded run", &telegrams, Some(0));
    let modes = mode_counts(&telegrams);
    println!("record: {} telegrams, modes {modes:?}", telegrams.len());
    assert!(
        modes[2] > 50,
        "no dead reckoning through the occlusion: {modes:?}"
    );

    let session = support::recording_session(&rec);
    let (a_csv, t_csv) = (session.join("A.csv"), session.join("T.csv"));
    for (f, header) in [
        (&a_csv, "t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z"),
        (&t_csv, "t_s,x_mm,y_mm,z_mm,status"),
    ] {
        let text = std::fs::read_to_string(f).unwrap();
        let mut lines = text.lines();
        let first = lines.next().unwrap_or_default();
        assert!(
            first.starts_with('#'),
            "{}: first line {first:?}",
            f.display()
        );
        // T.csv's second line holds the filter's starting estimates
        // (docs/replay.md); replay starts from them.
        let mut second = lines.next();
        if f == &t_csv {
            let estimates = second.unwrap_or_default();
            assert!(
                estimates.starts_with(trackfuse::files::estimates::PREFIX),
                "{}: second line {estimates:?}",
                f.display()
            );
            second = lines.next();
        }
        assert_eq!(second, Some(header), "{}", f.display());
        println!(
            "record: {} has {} rows; {first}",
            f.display(),
            text.lines().filter(|l| !l.starts_with('#')).count() - 1
        );
    }

    // Replay with the daemon's own config, [record] and all.
    let out = dir.join("OUT.csv");
    let config_path = dir.join("config.toml");
    let args = [
        "replay",
        "--config",
        config_path.to_str().unwrap(),
        "--ahrs",
        a_csv.to_str().unwrap(),
        "--tracker",
        t_csv.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ];
    let o = support::trackfuse(&args);
    assert!(
        o.status.success(),
        "replay of the recording: {:?}\n{}\n{}",
        o.status,
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    let rows = read_out_csv(&out);
    let fixes = fix_times(&t_csv);
    let mut by_time: HashMap<i64, OutRow> = HashMap::with_capacity(rows.len());
    for r in &rows {
        by_time.insert(r.t_ns, *r);
    }
    let times: Vec<i64> = rows.iter().map(|r| r.t_ns).collect();
    let nearest = |t: i64| -> Option<OutRow> {
        if let Some(r) = by_time.get(&t) {
            return Some(*r);
        }
        let i = times.partition_point(|&x| x < t);
        [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|j| rows.get(j))
            .find(|r| (r.t_ns - t).abs() <= 1_000)
            .copied()
    };
    let (mut matched, mut exact, mut unmatched_stale, mut unmatched) = (0, 0, 0, 0);
    let mut mismatches = Vec::new();
    let mut max_exact_diff = 0.0f64;
    for r in &telegrams {
        let t = &r.telegram;
        let Some(row) = nearest(t.time_unix_ns as i64) else {
            // Timer estimates while the AHRS was silent have no row.
            if t.flags.ahrs_stale {
                unmatched_stale += 1;
            } else {
                unmatched += 1;
            }
            continue;
        };
        matched += 1;
        let diff = match (row.position, t.mode) {
            (None, Mode::Invalid) => Some(0.0),
            (Some(p), m) if m != Mode::Invalid => Some(
                (0..3)
                    .map(|i| (p[i] - t.position_m[i]).abs())
                    .fold(0.0, f64::max),
            ),
            _ => None,
        };
        match diff {
            Some(d) if row.mode == t.mode && d <= 1e-6 => {
                exact += 1;
                max_exact_diff = max_exact_diff.max(d);
            }
            _ => {
                // How long before the telegram's time the newest fix was
                // taken: a fix that came late (applied by rewinding after
                // this telegram was sent) is recent.
                let i = fixes.partition_point(|&f| f <= t.time_unix_ns as i64);
                let since_fix_ms = i
                    .checked_sub(1)
                    .map(|j| (t.time_unix_ns as i64 - fixes[j]) as f64 * 1e-6);
                mismatches.push((t.sequence, t.mode, row.mode, diff, since_fix_ms));
            }
        }
    }
    let rewound = log
        .iter()
        .rev()
        .find_map(|l| l.split("rewound ").nth(1))
        .and_then(|s| s.split_whitespace().next())
        .unwrap_or("0")
        .to_string();
    let fraction = exact as f64 / matched as f64;
    println!(
        "replay: {} OUT rows; {} telegrams: {matched} matched by time, {unmatched_stale} timer telegrams (AHRS stale) and {unmatched} others without a row; {exact} of {matched} ({:.2} %) equal (mode, position within 1e-6 m; largest difference among them {:.1e} m); {} mismatches; the daemon's last status line counts {rewound} rewinds",
        rows.len(),
        telegrams.len(),
        fraction * 100.0,
        max_exact_diff,
        mismatches.len()
    );
    for m in mismatches.iter().take(20) {
        println!(
            "  mismatch: seq {} telegram {:?} vs replay {:?}, position difference {:?} m, newest fix {:?} ms before",
            m.0, m.1, m.2, m.3, m.4
        );
    }
    // A late fix applied by rewinding changes the telegrams from the fix's
    // time until it arrived: runs of consecutive telegrams, each a short
    // stretch, the stream equal to the replay again after it.
    let mut runs: Vec<(u32, u32)> = Vec::new();
    for m in &mismatches {
        match runs.last_mut() {
            Some((_, end)) if *end + 1 == m.0 => *end = m.0,
            _ => runs.push((m.0, m.0)),
        }
    }
    let by_seq: HashMap<u32, u64> = telegrams
        .iter()
        .map(|r| (r.telegram.sequence, r.telegram.time_unix_ns))
        .collect();
    let run_ms: Vec<f64> = runs
        .iter()
        .map(|(a, b)| (by_seq[b] - by_seq[a]) as f64 * 1e-6)
        .collect();
    let mode_changes = mismatches.iter().filter(|m| m.1 != m.2).count();
    println!(
        "replay: the mismatches form {} runs of consecutive telegrams spanning at most {:.0} ms ({run_ms:.0?} ms); {mode_changes} of them differ in mode (a fix that came too late for the daemon's mode decision)",
        runs.len(),
        run_ms.iter().copied().fold(0.0, f64::max)
    );
    assert!(matched * 10 >= telegrams.len() * 9, "{matched} matched");
    assert_eq!(unmatched, 0, "telegrams with a fresh AHRS but no OUT row");
    // Every difference is explained by a late fix: one taken shortly
    // before the telegram (and applied by rewinding after it was sent).
    // How many there are depends on how often the simulator's tracker
    // thread is delayed, i.e. on the machine's load (1-3 % here).
    for m in &mismatches {
        assert!(
            m.4.is_some_and(|ms| ms < 50.0),
            "a difference not explained by a late fix: {m:?}"
        );
    }
    assert!(fraction >= 0.8, "only {exact} of {matched} equal");
}

// ---------------------------------------------------------------------------
// 8. SIGTERM.
// ---------------------------------------------------------------------------

#[test]
fn sigterm_stops_the_daemon_within_a_second_while_streaming() {
    let _one_at_a_time = support::daemon::exclusive();
    let rig = rig("sigterm", scenario(12.0), "rate_hz = 200.0");
    let Rig { daemon, devices } = rig;
    let mut sub = daemon.subscribe();
    let (stopped_tx, stopped_rx) = mpsc::channel::<u64>();
    let (telegrams, status, took) = std::thread::scope(|s| {
        let sub = &mut sub;
        let h = s.spawn(move || {
            let mut got = Vec::new();
            loop {
                got.extend(collect(sub, Duration::from_millis(50)));
                if let Ok(at) = stopped_rx.try_recv() {
                    // Drain what was sent before the exit.
                    got.extend(collect(sub, Duration::from_millis(300)));
                    return (got, at);
                }
            }
        });
        std::thread::sleep(Duration::from_millis(1500));
        assert!(!devices.finished(), "the devices stopped streaming");
        let (status, took) = daemon.stop();
        stopped_tx.send(unix_ns()).unwrap();
        let (got, stopped_at) = h.join().unwrap();
        let after = got
            .iter()
            .filter(|r| r.telegram.time_unix_ns > stopped_at)
            .count();
        assert_eq!(after, 0, "telegrams stamped after the daemon exited");
        (got, status, took)
    });
    println!(
        "SIGTERM with a subscriber active and the devices streaming: {status:?} after {:.1} ms ({} telegrams received before)",
        took.as_secs_f64() * 1e3,
        telegrams.len()
    );
    assert_sane(&telegrams, MAX_AGE);
    assert_continuous("subscriber until SIGTERM", &telegrams, Some(0));
    assert!(telegrams.len() > 100, "{}", telegrams.len());
    assert!(status.success(), "{status:?}");
    assert!(took < Duration::from_secs(1), "{took:?}");
}

// ---------------------------------------------------------------------------
// 6. SICK LiDAR-LOC 2 compatible destinations.
// ---------------------------------------------------------------------------

#[test]
fn sick_destinations_receive_the_lidarloc2_result_of_each_telegram() {
    use trackfuse_protocol::sick::{self, decode_result};
    let _one_at_a_time = support::daemon::exclusive();
    let rate_hz = 50.0;
    let tfp = UdpSocket::bind("127.0.0.1:0").unwrap();
    let sick_rx = UdpSocket::bind("127.0.0.1:0").unwrap();
    let extra = format!(
        "rate_hz = {rate_hz:?}\ndestinations = [\"{}\"]\nsick_destinations = [\"{}\"]",
        tfp.local_addr().unwrap(),
        sick_rx.local_addr().unwrap()
    );
    let rig = rig("sick", scenario(10.0), &extra);
    let daemon = &rig.daemon;
    let window = Duration::from_millis(2000);
    let (poses, messages) = std::thread::scope(|s| {
        let h = s.spawn(|| {
            let deadline = Instant::now() + window;
            let mut out = Vec::new();
            let mut buf = [0u8; 256];
            sick_rx
                .set_read_timeout(Some(Duration::from_millis(100)))
                .unwrap();
            while Instant::now() < deadline {
                if let Ok((n, from)) = sick_rx.recv_from(&mut buf) {
                    assert_eq!(from, daemon.listen);
                    let (h, r) = decode_result(&buf[..n])
                        .unwrap_or_else(|e| panic!("a {n}-byte SICK datagram: {e}"));
                    assert_eq!((h.message_type, h.message_version, h.source_id), (5, 2, 1));
                    out.push(r);
                }
            }
            out
        });
        (collect_raw(&tfp, window), h.join().unwrap())
    });
    assert_sane(&poses, MAX_AGE);
    assert!(
        messages.len() as f64 > 0.8 * rate_hz * 2.0,
        "{} messages",
        messages.len()
    );
    for (i, m) in messages.iter().enumerate() {
        assert_eq!(
            m.telegram_count, i as u64,
            "SICK telegram_count runs from 0"
        );
    }
    // Each SICK message carries the estimate of a TFP1 telegram.
    let by_time: HashMap<u64, &PoseTelegram> = poses
        .iter()
        .map(|r| (r.telegram.time_unix_ns / 1000, &r.telegram))
        .collect();
    let mut matched = 0;
    for m in &messages {
        let Some(t) = by_time.get(&m.timestamp_us) else {
            continue;
        };
        matched += 1;
        assert_eq!(m.loc_status, sick::loc_status(t.mode, t.flags.ahrs_stale));
        if t.mode == Mode::Invalid {
            assert_eq!((m.x_mm, m.y_mm), (0, 0));
            continue;
        }
        assert_eq!(m.x_mm, (t.position_m[0] * 1000.0).round() as i64);
        assert_eq!(m.y_mm, (t.position_m[1] * 1000.0).round() as i64);
        assert_eq!(m.heading_mdeg, sick::heading_mdeg(t.attitude));
    }
    let tracker = messages
        .iter()
        .filter(|m| m.loc_status == sick::LOC_OK)
        .count();
    println!(
        "SICK destination: {} messages in {:.1} s, {matched} matched to a TFP1 telegram, {tracker} with loc_status 10",
        messages.len(),
        window.as_secs_f64()
    );
    assert!(
        matched * 10 >= messages.len() * 9,
        "{matched} of {}",
        messages.len()
    );
    assert!(
        tracker * 10 >= messages.len() * 8,
        "{tracker} in tracker mode"
    );
}
