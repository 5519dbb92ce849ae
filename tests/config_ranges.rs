//! Every config that `check-config` accepts runs: a property test over
//! generated configs (every numeric key of `config::ranges::ALL` absent, at
//! an end of its range, inside it, just outside or absurd).
//!
//! For each one: the config is accepted exactly when every value is inside
//! its range, each value outside is an error at its key and line, and an
//! accepted config goes through what the daemon builds from it at start
//! and at a reload, without a panic: its checked plan
//! (`service::daemon::plan`), the engine behind the rewinding history fed
//! a short run (fixes, dead reckoning, an AHRS gap, a late fix), the
//! subscription table with a real handshake and the rate schedule, and
//! the table's reload from the defaults. A reload of the real daemon to
//! edge configs is in `tests/adversarial_input.rs`.
//!
//! Bounded: 4096 configs, a few seconds.

use std::net::SocketAddr;
use std::path::Path;

use nalgebra::Vector3;
use proptest::prelude::*;
use proptest::strategy::ValueTree;
use trackfuse::config::{KeyRange, OutputConfig, parse, ranges};
use trackfuse::service::daemon::plan;
use trackfuse_core::conventions::Euler;
use trackfuse_core::engine::Engine;
use trackfuse_core::fused::Mode;
use trackfuse_core::rewind::RewindingEngine;
use trackfuse_core::samples::{AhrsSample, TrackerReport};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::subscriptions::SubscriptionParams;
use trackfuse_protocol::subscriptions::{Event, SubscriptionTable};
use trackfuse_protocol::telegram::{Cookie, CookieReply, Op, SubscriptionRequest};

/// How a key's value is chosen.
#[derive(Debug, Clone, Copy)]
enum Pick {
    Absent,
    Min,
    Max,
    /// At this fraction of the way from min to max.
    Inside(f64),
    /// Just below min (or at it, for an open range).
    Below,
    /// Just above max.
    Above,
    /// One of the values no range takes.
    Absurd(usize),
}

const ABSURD: [f64; 6] = [1e-300, 1e300, -1e300, f64::NAN, f64::INFINITY, -1e-300];

fn is_integer(r: &KeyRange) -> bool {
    r.what == "an integer" || r.key == "ahrs.baud"
}

/// The value of a pick, or `None` when the key is left out.
fn value(r: &KeyRange, pick: Pick) -> Option<f64> {
    let b = r.bounds;
    let max = if b.max.is_finite() { b.max } else { 1e12 };
    let step = if is_integer(r) {
        1.0
    } else {
        (b.min.abs().max(1e-3)) * 1e-6
    };
    let x = match pick {
        Pick::Absent => return None,
        Pick::Min if b.open => b.min + step,
        Pick::Min => b.min,
        Pick::Max if b.open => max - step,
        Pick::Max => max,
        Pick::Inside(f) => b.min + (max - b.min) * f,
        Pick::Below if b.open => b.min,
        Pick::Below => b.min - step,
        Pick::Above => max + step.max(max.abs() * 1e-9),
        Pick::Absurd(i) => ABSURD[i],
    };
    Some(if is_integer(r) && x.is_finite() {
        x.round()
    } else {
        x
    })
}

fn toml_number(r: &KeyRange, x: f64) -> String {
    if x.is_nan() {
        "nan".into()
    } else if x.is_infinite() {
        if x > 0.0 { "inf" } else { "-inf" }.into()
    } else if is_integer(r) {
        format!("{}", x as i64)
    } else {
        format!("{x:?}")
    }
}

/// Whether a pick can be written at all (an integer key takes no NaN).
fn writable(r: &KeyRange, x: f64) -> bool {
    !is_integer(r) || (x.is_finite() && x.abs() < 9e18)
}

/// A generated config: its text, whether every value is inside its range,
/// and the line of each value that is not.
struct Generated {
    text: String,
    outside: Vec<(&'static str, usize)>,
}

fn generate(picks: &[Pick], with_mqtt: bool, with_simulator: bool) -> Generated {
    // Each table's lines, each with the key it sets outside its range.
    type Lines = Vec<(String, Option<&'static str>)>;
    let mut sections: Vec<(&str, Lines)> = vec![
        ("site", vec![]),
        (
            "alignment",
            vec![(
                "c_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]".into(),
                None,
            )],
        ),
        ("fusion", vec![]),
        ("tracker", vec![]),
        ("ahrs", vec![]),
        ("output", vec![]),
    ];
    if with_simulator {
        sections.push(("simulator", vec![]));
    }
    if with_mqtt {
        sections.push((
            "mqtt",
            vec![
                ("manufacturer = \"acme\"".into(), None),
                ("serial_number = \"agv-1\"".into(), None),
                ("map_id = \"hall-a\"".into(), None),
            ],
        ));
    }
    let mut map_transform = [0.0f64; 3];
    let mut map_transform_outside: Option<&'static str> = None;
    let mut map_transform_given = false;
    for (r, pick) in ranges::ALL.iter().zip(picks) {
        let (section, name) = r.key.split_once('.').unwrap();
        let Some(keys) = sections.iter_mut().find(|(s, _)| *s == section) else {
            continue;
        };
        // The required latitude is always there.
        let pick = match (r.key, pick) {
            ("site.latitude_deg", Pick::Absent) => Pick::Inside(0.5),
            _ => *pick,
        };
        let Some(x) = value(r, pick) else {
            continue;
        };
        if !writable(r, x) {
            continue;
        }
        let inside = r.bounds.contains(x);
        let outside = (!inside).then_some(r.key);
        if r.key == "mqtt.map_transform" {
            map_transform_given = true;
            if r.what == "theta_deg" {
                map_transform[2] = x;
            } else {
                map_transform[0] = x;
                map_transform[1] = x;
            }
            map_transform_outside = map_transform_outside.or(outside);
            continue;
        }
        let text = match r.key {
            "fusion.lever_arm_m" => {
                let v = toml_number(r, x);
                format!("{name} = [{v}, {v}, {v}]")
            }
            _ => format!("{name} = {}", toml_number(r, x)),
        };
        keys.1.push((text, outside));
    }
    if map_transform_given && let Some((_, keys)) = sections.iter_mut().find(|(s, _)| *s == "mqtt")
    {
        let r = &ranges::MQTT_MAP_TRANSFORM_XY;
        let v: Vec<String> = map_transform.iter().map(|x| toml_number(r, *x)).collect();
        keys.push((
            format!("map_transform = [{}]", v.join(", ")),
            map_transform_outside,
        ));
    }
    let mut text = String::new();
    let mut outside = Vec::new();
    let mut line = 0;
    for (name, keys) in &sections {
        text.push_str(&format!("[{name}]\n"));
        line += 1;
        for (k, out) in keys {
            text.push_str(k);
            text.push('\n');
            line += 1;
            if let Some(key) = out {
                outside.push((*key, line));
            }
        }
    }
    Generated { text, outside }
}

fn pick() -> impl Strategy<Value = Pick> {
    prop_oneof![
        3 => Just(Pick::Absent),
        2 => Just(Pick::Min),
        2 => Just(Pick::Max),
        3 => (0.0f64..=1.0).prop_map(Pick::Inside),
    ]
}

fn bad_pick() -> impl Strategy<Value = Pick> {
    prop_oneof![
        Just(Pick::Below),
        Just(Pick::Above),
        (0..ABSURD.len()).prop_map(Pick::Absurd),
    ]
}

/// Picks for every key: all inside in half the configs, else each key
/// outside with a chance of one in ten.
fn picks() -> impl Strategy<Value = Vec<Pick>> {
    let n = ranges::ALL.len();
    prop_oneof![
        prop::collection::vec(pick(), n),
        prop::collection::vec(prop_oneof![9 => pick(), 1 => bad_pick()], n),
    ]
}

/// What the daemon's engine sees: a vehicle at rest, fixes at 100 Hz and
/// AHRS samples at 200 Hz, an occlusion, a 0.3 s AHRS gap, and a late fix
/// applied by rewinding. Every output is invalid or finite.
fn run_engine(engine: Engine) -> usize {
    let g = engine.config().earth.gravity;
    let mut e = RewindingEngine::new(engine);
    let t0 = 1_765_530_000_000_000_000i64;
    let ms = 1_000_000i64;
    let p = Vector3::new(3.0, 2.0, 0.5);
    let mut valid = 0;
    let mut check = |s: trackfuse_core::fused::FusedState| {
        if s.mode != Mode::Invalid {
            assert!(
                s.position
                    .iter()
                    .chain(&s.velocity)
                    .chain(&s.sigma)
                    .all(|x| x.is_finite()),
                "{s:?}"
            );
            assert!(s.sigma.iter().all(|x| *x >= 0.0), "{s:?}");
            valid += 1;
        }
    };
    let mut t = t0;
    for k in 0..200 {
        t = t0 + 5 * ms * k + if k > 120 { 300 * ms } else { 0 };
        let occluded = (60..100).contains(&k);
        if k % 2 == 0 && !occluded {
            let _ = e.on_tracker(TrackerReport {
                t: Timestamp(t - ms),
                position: Some(p),
            });
        }
        let sample = AhrsSample {
            t: Timestamp(t),
            attitude: Euler::from_deg(30.0, 0.5, -0.3),
            f_b: Vector3::new(0.0, 0.0, g),
        };
        if let Ok(s) = e.on_ahrs(sample) {
            check(s);
        }
        if k == 150 {
            // 12 ms late: rewound.
            if let Ok(Some(s)) = e.on_tracker(TrackerReport {
                t: Timestamp(t - 12 * ms),
                position: Some(p),
            }) {
                check(s);
            }
        }
    }
    let _ = t;
    valid
}

/// The subscription table the publisher builds from `output`: a real
/// handshake, the rate schedule over a second of estimates at 200 Hz, and
/// a reload from the defaults to `output` and back.
fn run_table(output: &OutputConfig) {
    let key = [7u8; 16];
    let params = SubscriptionParams::from(output);
    let defaults = SubscriptionParams::from(&OutputConfig::default());
    let mut table = SubscriptionTable::new(&params, key);
    let client: SocketAddr = "127.0.0.1:40000".parse().unwrap();
    let t0 = 1_765_530_000_000_000_000i64;
    let mut request = [0u8; 96];
    SubscriptionRequest {
        op: Op::Subscribe,
        cookie: Cookie::ZERO,
    }
    .encode(&mut request);
    let reply = table.on_datagram(Timestamp(t0), client, &request);
    let allowed = output.allow.iter().any(|n| n.contains(client.ip()));
    if allowed {
        let cookie = CookieReply::decode(&reply.datagram.expect("a cookie reply"))
            .unwrap()
            .cookie;
        SubscriptionRequest {
            op: Op::Subscribe,
            cookie,
        }
        .encode(&mut request);
        let r = table.on_datagram(Timestamp(t0 + 1_000), client, &request);
        assert_eq!(r.event, Event::Subscribed, "{output:?}");
    }
    let mut sent = 0usize;
    for k in 0..200i64 {
        let now = Timestamp(t0 + 2_000_000 + 5_000_000 * k);
        sent += table
            .due_with_slack(now, output.rate_hz, 2_500_000, Mode::Tracker)
            .count();
        let _ = table.next_due(output.rate_hz);
    }
    // A second at `rate_hz`: never more than the rate allows (2 % slack),
    // and at least one telegram when there is a destination.
    let destinations = output.destinations.len() + usize::from(allowed);
    let most = (output.rate_hz * 1.03).ceil() as usize + 1;
    assert!(
        sent <= destinations * most,
        "{sent} > {destinations} x {most}"
    );
    if destinations > 0 {
        assert!(sent >= 1, "{output:?}");
    }
    let mut reloaded = SubscriptionTable::new(&defaults, key);
    reloaded.reconfigure(&params);
    reloaded.reconfigure(&defaults);
    table.reconfigure(&params);
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(4096))]

    #[test]
    fn every_accepted_config_runs(picks in picks(), with_mqtt in any::<bool>(), with_simulator in any::<bool>(), destination in any::<bool>()) {
        let g = generate(&picks, with_mqtt, with_simulator);
        let parsed = parse(&g.text, Path::new("generated.toml"));
        match parsed {
            Err(errors) => {
                // Refused: exactly for the values outside their ranges,
                // each at its key and line.
                prop_assert!(!g.outside.is_empty(), "a config with every value in range refused:\n{}\n{errors:#?}", g.text);
                for (key, line) in &g.outside {
                    prop_assert!(
                        errors.iter().any(|e| e.field == *key && e.location.line == *line),
                        "{key} at line {line} not reported:\n{}\n{errors:#?}", g.text
                    );
                }
                for e in &errors {
                    prop_assert!(
                        g.outside.iter().any(|(k, l)| e.field == *k && e.location.line == *l),
                        "an error for a value in range: {e}\n{}", g.text
                    );
                }
            }
            Ok(mut config) => {
                prop_assert!(g.outside.is_empty(), "accepted with {:?} outside:\n{}", g.outside, g.text);
                if destination {
                    config.output.destinations.push("127.0.0.1:9".parse().unwrap());
                }
                // What `run` and a reload build first: every conversion checked.
                let plan = plan(&config);
                prop_assert!(plan.is_ok(), "{:?}\n{}", plan, g.text);
                let plan = plan.unwrap();
                prop_assert_eq!(&plan.engine, &config.engine_config());
                prop_assert!(!plan.fusion.period.is_zero());
                run_engine(Engine::new(plan.engine.clone()));
                run_table(&config.output);
            }
        }
    }
}

/// The generator reaches both sides: in a run of this size, thousands of
/// accepted configs and hundreds refused, every key at both ends.
#[test]
fn the_generator_covers_accepted_and_refused_configs() {
    let mut runner = proptest::test_runner::TestRunner::deterministic();
    let strategy = (picks(), any::<bool>(), any::<bool>());
    let (mut accepted, mut refused) = (0, 0);
    for _ in 0..4096 {
        let (p, mqtt, sim) = strategy.new_tree(&mut runner).unwrap().current();
        let g = generate(&p, mqtt, sim);
        match parse(&g.text, Path::new("generated.toml")) {
            Ok(_) => accepted += 1,
            Err(_) => refused += 1,
        }
    }
    println!("of 4096 generated configs: {accepted} accepted, {refused} refused");
    assert!(accepted > 1500 && refused > 500, "{accepted} / {refused}");
    // Each end of each range is a valid config of its own.
    for (i, r) in ranges::ALL.iter().enumerate() {
        for end in [Pick::Min, Pick::Max] {
            let mut p = vec![Pick::Absent; ranges::ALL.len()];
            p[i] = end;
            let g = generate(&p, true, true);
            let c = parse(&g.text, Path::new("edge.toml"))
                .unwrap_or_else(|e| panic!("{} at {end:?}: {e:?}\n{}", r.key, g.text));
            let plan = plan(&c).unwrap();
            let valid = run_engine(Engine::new(plan.engine));
            run_table(&c.output);
            // The engine works at every end: fixes make it valid.
            assert!(valid > 0, "{} at {end:?}: never valid", r.key);
        }
    }
}
