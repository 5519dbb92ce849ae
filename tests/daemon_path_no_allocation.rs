//! The daemon's per-sample path allocates nothing: what its tasks do with
//! each AHRS line and tracker fix — decode, map the device time onto the
//! host clock, hand over a bounded tokio channel, fuse (late fixes by
//! rewinding), schedule and encode telegrams for eight subscribers — under
//! a counting global allocator, over a minute of the demo scenario with
//! its occlusions and outlier.

#[path = "support/counting_alloc.rs"]
mod counting_alloc;

#[global_allocator]
static GLOBAL: counting_alloc::Counting = counting_alloc::Counting;

mod support;

use std::net::SocketAddr;

use trackfuse::config::OutputConfig;
use trackfuse::sim::scenario::{Scenario, Simulation};
use trackfuse_core::clock::ClockMap;
use trackfuse_core::engine::Engine;
use trackfuse_core::rewind::RewindingEngine;
use trackfuse_core::samples::{AhrsSample, TrackerReport};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::ahrs_text::{AhrsTextDecoder, encode_ahrs_line};
use trackfuse_protocol::line::MAX_LINE_LEN;
use trackfuse_protocol::subscriptions::{SubscriptionParams, SubscriptionTable};
use trackfuse_protocol::telegram::{
    Cookie, DATAGRAM_LEN, Flags, Op, PoseTelegram, SubscriptionRequest,
};
use trackfuse_protocol::tracker_text::LengthUnit;
use trackfuse_protocol::tracker_text::{TrackerTextDecoder, encode_tracker_line};

/// Host clock of the test: device time plus a fixed offset plus a small
/// varying delay, as the daemon sees arrivals.
const OFFSET_NS: i64 = 1_765_530_000_000_000_000;

/// The AHRS and tracker lines the simulated devices would write for `sim`.
fn device_lines(sim: &Simulation) -> (Vec<Vec<u8>>, Vec<Vec<u8>>) {
    let mut buf = [0u8; MAX_LINE_LEN + 1];
    let ahrs_lines: Vec<Vec<u8>> = sim
        .ahrs
        .iter()
        .map(|a| {
            let n = encode_ahrs_line(a, true, &mut buf).unwrap();
            buf[..n].to_vec()
        })
        .collect();
    let tracker_lines: Vec<Vec<u8>> = sim
        .tracker
        .iter()
        .map(|r| {
            let n = encode_tracker_line(r, LengthUnit::Millimetre, false, &mut buf).unwrap();
            buf[..n].to_vec()
        })
        .collect();
    (ahrs_lines, tracker_lines)
}

/// Eight subscribers on 127.0.0.1 at `t0`, each through the cookie
/// handshake of `table`.
fn subscribe_eight(table: &mut SubscriptionTable, t0: Timestamp) {
    for i in 0..8u16 {
        let src: SocketAddr = format!("127.0.0.1:{}", 41000 + i).parse().unwrap();
        let mut req = [0u8; DATAGRAM_LEN];
        SubscriptionRequest {
            op: Op::Subscribe,
            cookie: Cookie::ZERO,
        }
        .encode(&mut req);
        let reply = table.on_datagram(t0, src, &req).datagram.unwrap();
        let cookie = Cookie(reply[8..24].try_into().unwrap());
        SubscriptionRequest {
            op: Op::Subscribe,
            cookie,
        }
        .encode(&mut req);
        table.on_datagram(t0, src, &req);
    }
}

#[test]
fn the_daemon_per_sample_path_allocates_nothing() {
    // One test in this binary, so no other thread allocates meanwhile.
    let s = Scenario::by_name("demo", 2).unwrap();
    let sim = s.run();
    // The device streams, encoded up front (that is the devices' work).
    let (ahrs_lines, tracker_lines) = device_lines(&sim);

    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let (tx, mut rx) =
        tokio::sync::mpsc::channel::<(Option<AhrsSample>, Option<TrackerReport>)>(1024);
    let mut ahrs_decoder = AhrsTextDecoder::new(nalgebra::Matrix3::identity());
    let mut tracker_decoder = TrackerTextDecoder::new(LengthUnit::Millimetre);
    let mut ahrs_clock = ClockMap::default();
    let mut tracker_clock = ClockMap::default();
    let mut engine = RewindingEngine::new(Engine::new(support::engine_config(&s)));
    let output = OutputConfig {
        max_subscribers: 8,
        // All eight are on 127.0.0.1.
        max_per_host: 8,
        // The leases outlast the run (renewals are not per-sample work).
        lease_s: 1e6,
        ..OutputConfig::default()
    };
    let mut table = SubscriptionTable::new(&SubscriptionParams::from(&output), [7; 16]);
    let mut datagram = [0u8; DATAGRAM_LEN];
    let mut sent = 0u64;
    let mut rewound = 0u64;
    let mut previous_t: Option<Timestamp> = None;

    let mut step = |k: usize,
                    ti: &mut usize,
                    table: &mut SubscriptionTable,
                    sent: &mut u64,
                    rewound: &mut u64| {
        let a = &sim.ahrs[k];
        // Fixes arrive 7 ms after their time: after one or two later
        // samples, so most are applied by rewinding.
        while *ti < sim.tracker.len() && sim.tracker[*ti].t.0 + 7_000_000 <= a.t.0 {
            let arrival = Timestamp(sim.tracker[*ti].t.0 + OFFSET_NS + 7_000_000);
            tracker_decoder.feed(&tracker_lines[*ti], |r| {
                // tracker.latency_ms = 7, subtracted as the daemon does.
                let t = Timestamp(tracker_clock.map(r.t, arrival).0 - 7_000_000);
                let _ = tx.try_send((None, Some(TrackerReport { t, ..r })));
            });
            *ti += 1;
        }
        let arrival = Timestamp(a.t.0 + OFFSET_NS + 40_000 + (k as i64 % 7) * 9_000);
        ahrs_decoder.feed(&ahrs_lines[k], |sample| {
            let t = ahrs_clock.map(sample.t, arrival);
            let _ = tx.try_send((Some(AhrsSample { t, ..sample }), None));
        });
        while let Ok(event) = rx.try_recv() {
            match event {
                (Some(sample), _) => {
                    let state = engine.on_ahrs(sample).unwrap();
                    if state.reacquired_jump_m.is_some() {
                        table.note_jump();
                    }
                    let telegram = PoseTelegram::from_state(
                        &state,
                        Flags::default(),
                        0,
                        state.t.0 as u64,
                        state.since_fix_ns,
                    );
                    // As the publisher does: half the estimate interval as
                    // the rate schedule's slack.
                    let slack = previous_t.map_or(0, |p| (state.t.0 - p.0) / 2);
                    previous_t = Some(state.t);
                    for d in table.due_with_slack(state.t, 100.0, slack, telegram.mode) {
                        let mut t = telegram;
                        d.apply(&mut t);
                        t.encode(&mut datagram);
                        *sent += 1;
                    }
                }
                (None, Some(report)) => {
                    if let Ok(Some(_)) = engine.on_tracker(report) {
                        *rewound += 1;
                    }
                }
                _ => {}
            }
        }
    };

    runtime.block_on(async {
        // Eight subscribers (cookie handshake through the real table).
        subscribe_eight(&mut table, Timestamp(OFFSET_NS));
        assert_eq!(table.subscribers(), 8);
        let mut ti = 0;
        for k in 0..2000 {
            step(k, &mut ti, &mut table, &mut sent, &mut rewound);
        }
        let before = counting_alloc::thread_allocations();
        let (sent0, rewound0) = (sent, rewound);
        let n = sim.ahrs.len().min(11_000);
        for k in 2000..n {
            step(k, &mut ti, &mut table, &mut sent, &mut rewound);
        }
        let allocations = counting_alloc::thread_allocations() - before;
        println!(
            "{} samples, {} telegrams, {} late fixes rewound: {allocations} allocations",
            n - 2000,
            sent - sent0,
            rewound - rewound0
        );
        // 100 Hz for 8 subscribers from a 200 Hz AHRS: every other sample.
        assert!(sent - sent0 > 35_000, "{}", sent - sent0);
        assert!(rewound - rewound0 > 1000, "{}", rewound - rewound0);
        assert_eq!(allocations, 0);
    });
}
