//! The UDP output path allocates nothing after construction: a counting
//! global allocator watches the subscription table through handshakes,
//! renewals, refusals (outside `allow`, malformed, table full, host at
//! `max_per_host`, replayed), lapses and thousands of telegrams encoded per
//! destination; once plain (`TFS1` / `TFC1` / `TFP1`) and once
//! authenticated (`TFSA` / `TFCA` / `TFPA`, every MAC computed and
//! checked, the client's decoding included).

use std::net::SocketAddr;

use nalgebra::{Matrix3, Vector3};
use trackfuse::config::OutputConfig;
use trackfuse_core::fused::{FusedState, Mode};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::auth::AuthKey;
use trackfuse_protocol::subscriptions::{
    SubscriptionCounters, SubscriptionParams, SubscriptionTable,
};
use trackfuse_protocol::telegram::{
    AUTH_DATAGRAM_LEN, Cookie, CookieReply, Flags, Op, PoseTelegram, RequestId, SubscriptionRequest,
};

#[path = "support/counting_alloc.rs"]
mod counting_alloc;

#[global_allocator]
static GLOBAL: counting_alloc::Counting = counting_alloc::Counting;

/// The estimate the telegrams are made of (its mode changed as they go).
fn standing_fix() -> FusedState {
    FusedState {
        t: Timestamp(0),
        mode: Mode::Tracker,
        position: Vector3::new(1.0, 2.0, 3.0),
        velocity: Vector3::zeros(),
        sigma: Vector3::repeat(1e-5),
        c_b_n: Matrix3::identity(),
        since_fix_ns: Some(0),
        reacquired_jump_m: None,
    }
}

/// Runs 50 s of 400 Hz estimates with requests every 50 ms against a
/// table (with `key`: authenticated); returns the telegrams sent, the
/// counters and the allocations counted on this thread.
fn exercise(key: Option<AuthKey>) -> (u64, SubscriptionCounters, u64) {
    let cfg = OutputConfig {
        max_subscribers: 4,
        max_per_host: 3,
        lease_s: 0.5,
        destinations: vec!["239.1.2.3:7701".parse().unwrap()],
        auth_key: key.clone(),
        ..OutputConfig::default()
    };
    let mut table = SubscriptionTable::new(&SubscriptionParams::from(&cfg), [0x5a; 16]);
    // Four ports of one host, three of another.
    let sources: Vec<SocketAddr> = (0..7)
        .map(|i| SocketAddr::from(([127, 0, 0, 1 + (i / 4) as u8], 40_000 + i)))
        .collect();
    let outside = SocketAddr::from(([10, 0, 0, 1], 40_000));
    let mut state = standing_fix();
    let mut cookies = [Cookie::ZERO; 7];
    let mut numbers = [0u64; 7];
    let mut buf = [0u8; 96];
    let mut signed = [0u8; AUTH_DATAGRAM_LEN];
    let mut req = [0u8; AUTH_DATAGRAM_LEN];
    let mut sent = 0u64;
    let mut decoded = 0u64;

    let before = counting_alloc::thread_allocations();
    for k in 0..20_000i64 {
        let now = Timestamp(k * 2_500_000); // 400 Hz estimates, 50 s
        // Every 50 ms one source sends a request (some renew, some join a
        // full table or a full host, some send garbage, come from outside,
        // or replay their last request).
        if k % 20 == 0 {
            let i = (k / 20) as usize % sources.len();
            let op = if k % 1000 == 0 {
                Op::Unsubscribe
            } else {
                Op::Subscribe
            };
            let r = SubscriptionRequest {
                op,
                cookie: cookies[i],
            };
            let len = match &key {
                None => {
                    let mut plain = [0u8; 96];
                    r.encode(&mut plain);
                    req[..96].copy_from_slice(&plain);
                    96
                }
                Some(key) => {
                    numbers[i] += 1;
                    let id = RequestId {
                        session: 1 + i as u64,
                        number: numbers[i],
                    };
                    r.encode_authenticated(key, id, &mut req);
                    AUTH_DATAGRAM_LEN
                }
            };
            if let Some(reply) = table.on_datagram(now, sources[i], &req[..len]).datagram {
                cookies[i] = match &key {
                    None => CookieReply::decode(&reply).unwrap().cookie,
                    Some(key) => {
                        CookieReply::decode_authenticated(&reply, key)
                            .unwrap()
                            .0
                            .cookie
                    }
                };
            }
            if k % 100 == 0 {
                table.on_datagram(now, sources[i], &req[..len]);
            }
            table.on_datagram(now, outside, &req[..len]);
            table.on_datagram(now, sources[i], &req[..50]);
        }
        state.mode = match (k / 4000) % 3 {
            0 => Mode::Tracker,
            1 => Mode::DeadReckoning,
            _ => Mode::Invalid,
        };
        let mut telegram =
            PoseTelegram::from_state(&state, Flags::default(), 0, k as u64, state.since_fix_ns);
        for d in table.due(now, 100.0, telegram.mode) {
            d.apply(&mut telegram);
            match &key {
                None => telegram.encode(&mut buf),
                Some(key) => {
                    telegram.encode_authenticated(key, d.session, &mut signed);
                    // What the subscriber does with it.
                    let (t, session) = PoseTelegram::decode_authenticated(&signed, key).unwrap();
                    decoded += u64::from(session == d.session && t.sequence == d.sequence);
                }
            }
            sent += 1;
        }
        let _ = table.next_due(100.0);
    }
    let allocations = counting_alloc::thread_allocations() - before;
    if key.is_some() {
        assert_eq!(decoded, sent);
    }
    (sent, *table.counters(), allocations)
}

#[test]
fn the_output_path_allocates_nothing() {
    // One test in this binary, so no other thread allocates meanwhile.
    for key in [None, Some(AuthKey::new([0x17; 32]))] {
        let authenticated = key.is_some();
        let (sent, c, allocations) = exercise(key);
        println!(
            "authenticated {authenticated}: {sent} telegrams, {c:?}: {allocations} allocations"
        );
        assert!(sent > 5_000 && c.table_full > 0 && c.lapsed + c.unsubscribed > 0);
        assert!(c.cookies_issued > 0 && c.renewed > 0 && c.outside_allow > 0);
        assert!(c.host_full > 0, "{c:?}");
        if authenticated {
            assert!(c.replayed > 0, "{c:?}");
        }
        assert_eq!(allocations, 0);
    }
}
