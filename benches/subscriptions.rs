//! Per-datagram cost of the subscription table (docs/performance.md,
//! "Subscription table") at 32, 256 and 4096 leases: the work of one
//! datagram at the listen socket must not grow with the number of leases
//! (issue 13: with 4000 leases a flood from outside `allow` took 97 % of a
//! core while every datagram scanned the table).
//!
//! - `renew`: a renewal with a valid cookie from one of the lease holders
//!   (cycling through them): the allow check, the index lookup, two cookie
//!   MACs, the lease moved to the end of the expiry list;
//! - `renew_authenticated`: the same as a `TFSA` with a key, timed with
//!   the encoding of the request (each needs a new number): two HMACs
//!   more than `renew`, one of them the client's;
//! - `outside_allow`: a datagram from outside `allow` (the flood of the
//!   issue): refused after the allow check alone;
//! - `malformed`: garbage from inside `allow`: expiry check and decode.
//!
//! And the per-destination cost of a pose telegram on the publisher's
//! per-sample path (`telegram`): `encode` (`TFP1`) against
//! `encode_authenticated` (`TFPA`, one HMAC), and the subscriber's
//! `decode_authenticated` (one HMAC and a constant-time compare).
//!
//! ```text
//! cargo bench --bench subscriptions -- --warm-up-time 1 --measurement-time 3
//! ```

use std::hint::black_box;
use std::net::SocketAddr;

use criterion::{BenchmarkId, Criterion, criterion_group, criterion_main};

use trackfuse::config::OutputConfig;
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::auth::AuthKey;
use trackfuse_protocol::subscriptions::MAX_SUBSCRIBERS;
use trackfuse_protocol::subscriptions::{Event, SubscriptionParams, SubscriptionTable};
use trackfuse_protocol::telegram::{
    AUTH_DATAGRAM_LEN, AuthDatagram, Cookie, CookieReply, DATAGRAM_LEN, Datagram, Flags, Op,
    PoseTelegram, RequestId, SubscriptionRequest,
};

const SIZES: [usize; 3] = [32, 256, 4096];

/// Lease holder `k`: 64 hosts in 127.0.1.0/26, many ports each.
fn holder(k: usize) -> SocketAddr {
    SocketAddr::from(([127, 0, 1, (k % 64) as u8], 10_000 + (k / 64) as u16))
}

fn config() -> OutputConfig {
    OutputConfig {
        // Nothing lapses during a run.
        lease_s: 1e6,
        max_subscribers: MAX_SUBSCRIBERS,
        max_per_host: MAX_SUBSCRIBERS,
        allow: vec!["127.0.0.0/8".parse().unwrap()],
        ..OutputConfig::default()
    }
}

/// A renewal to send: its source, its cookie, its next request number.
struct Holder {
    src: SocketAddr,
    cookie: Cookie,
    number: u64,
}

/// A table holding `n` leases, and the holders.
fn table(n: usize, key: Option<&AuthKey>) -> (SubscriptionTable, Vec<Holder>) {
    let cfg = OutputConfig {
        auth_key: key.cloned(),
        ..config()
    };
    let mut t = SubscriptionTable::new(&SubscriptionParams::from(&cfg), [7; 16]);
    let now = Timestamp(1_000_000_000);
    let mut holders = Vec::with_capacity(n);
    for k in 0..n {
        let mut h = Holder {
            src: holder(k),
            cookie: Cookie::ZERO,
            number: 1,
        };
        let reply = t.on_datagram(now, h.src, request(&mut h, key).as_slice());
        let bytes = reply.datagram.expect("a cookie");
        h.cookie = match key {
            None => CookieReply::decode(&bytes).unwrap().cookie,
            Some(k) => {
                CookieReply::decode_authenticated(&bytes, k)
                    .unwrap()
                    .0
                    .cookie
            }
        };
        let r = t.on_datagram(now, h.src, request(&mut h, key).as_slice());
        assert_eq!(r.event, Event::Subscribed);
        holders.push(h);
    }
    assert_eq!(t.subscribers(), n);
    (t, holders)
}

/// The holder's subscribe (a `TFS1`, or a `TFSA` with the next number).
fn request(h: &mut Holder, key: Option<&AuthKey>) -> Request {
    let r = SubscriptionRequest {
        op: Op::Subscribe,
        cookie: h.cookie,
    };
    match key {
        None => {
            let mut b = [0u8; DATAGRAM_LEN];
            r.encode(&mut b);
            Request::Plain(b)
        }
        Some(k) => {
            let mut b = [0u8; AUTH_DATAGRAM_LEN];
            let id = RequestId {
                session: 1,
                number: h.number,
            };
            h.number += 1;
            r.encode_authenticated(k, id, &mut b);
            Request::Authenticated(b)
        }
    }
}

enum Request {
    Plain(Datagram),
    Authenticated(AuthDatagram),
}

impl Request {
    fn as_slice(&self) -> &[u8] {
        match self {
            Request::Plain(b) => b,
            Request::Authenticated(b) => b,
        }
    }
}

fn per_datagram(c: &mut Criterion) {
    let mut group = c.benchmark_group("subscriptions");
    for n in SIZES {
        let key = AuthKey::new([0x42; 32]);
        for (name, key) in [("renew", None), ("renew_authenticated", Some(&key))] {
            let (mut t, mut holders) = table(n, key);
            // Plain renewals may repeat; authenticated ones are encoded
            // anew (a number may not).
            let plain: Vec<Request> = holders.iter_mut().map(|h| request(h, None)).collect();
            let mut i = 0usize;
            let mut now = 1_000_000_000i64;
            group.bench_with_input(BenchmarkId::new(name, n), &n, |b, _| {
                b.iter(|| {
                    i = (i + 7919) % holders.len();
                    now += 1_000;
                    let r = match key {
                        None => t.on_datagram(Timestamp(now), holders[i].src, plain[i].as_slice()),
                        Some(_) => {
                            let req = request(&mut holders[i], key);
                            t.on_datagram(Timestamp(now), holders[i].src, req.as_slice())
                        }
                    };
                    debug_assert_eq!(r.event, Event::Renewed);
                    black_box(r)
                })
            });
            // Every datagram timed was a renewal.
            assert_eq!(t.counters().refused(), 0);
            assert_eq!(t.subscribers(), n);
        }
        let (mut t, _) = table(n, None);
        let outside: SocketAddr = "10.9.8.7:4000".parse().unwrap();
        let mut junk = [0u8; 96];
        SubscriptionRequest {
            op: Op::Subscribe,
            cookie: Default::default(),
        }
        .encode(&mut junk);
        let mut now = 1_000_000_000i64;
        group.bench_with_input(BenchmarkId::new("outside_allow", n), &n, |b, _| {
            b.iter(|| {
                now += 1_000;
                black_box(t.on_datagram(Timestamp(now), outside, &junk))
            })
        });
        let inside: SocketAddr = "127.0.0.200:4000".parse().unwrap();
        junk[50] ^= 1;
        group.bench_with_input(BenchmarkId::new("malformed", n), &n, |b, _| {
            b.iter(|| {
                now += 1_000;
                black_box(t.on_datagram(Timestamp(now), inside, &junk))
            })
        });
        assert_eq!(t.subscribers(), n);
    }
    group.finish();
}

fn telegram(c: &mut Criterion) {
    let key = AuthKey::new([0x42; 32]);
    let mut t = PoseTelegram::invalid(Flags::default(), 7, 1_765_530_000_005_000_000, Some(0));
    t.mode = trackfuse_core::fused::Mode::Tracker;
    t.position_m = [12.345678, -3.5, 0.75];
    t.sigma_m = [1.5e-5, 2e-5, 3e-5];
    let mut group = c.benchmark_group("telegram");
    let mut plain = [0u8; DATAGRAM_LEN];
    group.bench_function("encode", |b| {
        b.iter(|| {
            black_box(&t).encode(&mut plain);
            black_box(&plain);
        })
    });
    let mut signed = [0u8; AUTH_DATAGRAM_LEN];
    group.bench_function("encode_authenticated", |b| {
        b.iter(|| {
            black_box(&t).encode_authenticated(&key, black_box(0x0123_4567), &mut signed);
            black_box(&signed);
        })
    });
    group.bench_function("decode_authenticated", |b| {
        b.iter(|| black_box(PoseTelegram::decode_authenticated(black_box(&signed), &key)))
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default()
        .warm_up_time(std::time::Duration::from_secs(1))
        .measurement_time(std::time::Duration::from_secs(3))
        .without_plots();
    targets = per_datagram, telegram
}
criterion_main!(benches);
