//! `[mqtt]` (`docs/mqtt.md`): the real daemon on simulated devices
//! publishing VDA 5050 to a real Mosquitto broker on loopback, read by a
//! rumqttc subscriber: positions against the UDP telegrams, the broker
//! killed and restarted, the last will, TLS with a CA made here, a wrong
//! password. And the load one broker takes from 50 vehicles.

mod support;

use std::os::unix::fs::PermissionsExt as _;
use std::path::Path;
use std::time::{Duration, Instant};

use serde_json::Value;
use support::daemon::{Daemon, collect, config_for};
use support::mosquitto::{Message, Mosquitto, Subscriber, unix_ns};
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::fused::Mode;

const PREFIX: &str = "uagv/v2/acme/agv-0001";

fn mqtt_section(port: u16, extra: &str) -> String {
    format!(
        "\n[mqtt]\nbroker = \"127.0.0.1:{port}\"\nmanufacturer = \"acme\"\nserial_number = \"agv-0001\"\nmap_id = \"hall-a\"\nrate_hz = 10.0\n{extra}\n"
    )
}

fn schema(name: &str) -> jsonschema::Validator {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/vda5050")
        .join(name);
    let schema: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    jsonschema::options()
        .should_validate_formats(true)
        .build(&schema)
        .unwrap()
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn connection_states(sub: &Subscriber) -> Vec<(String, bool)> {
    sub.on("connection")
        .iter()
        .map(|m| {
            (
                m.json()["connectionState"].as_str().unwrap().to_string(),
                m.retain,
            )
        })
        .collect()
}

/// Every message is valid 2.1 JSON, not retained, headerIds rise by one,
/// about 10 a second; returns their JSON.
fn valid_visualizations(messages: &[Message]) -> Vec<Value> {
    let v = schema("visualization.schema");
    let values: Vec<Value> = messages.iter().map(Message::json).collect();
    for value in &values {
        let errors: Vec<String> = v.iter_errors(value).map(|e| e.to_string()).collect();
        assert!(errors.is_empty(), "{value}: {errors:?}");
    }
    let ids: Vec<u64> = values
        .iter()
        .map(|v| v["headerId"].as_u64().unwrap())
        .collect();
    assert!(ids.windows(2).all(|w| w[1] == w[0] + 1), "{ids:?}");
    assert!(messages.iter().all(|m| !m.retain));
    let span_s =
        (messages.last().unwrap().received_unix_ns - messages[0].received_unix_ns) as f64 * 1e-9;
    let rate = (messages.len() - 1) as f64 / span_s;
    assert!(
        (8.0..=11.0).contains(&rate),
        "{rate} messages/s for rate_hz = 10"
    );
    values
}

#[test]
fn visualization_positions_match_the_udp_telegrams() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("mqtt-match");
    let broker = Mosquitto::start(&dir, "allow_anonymous true");
    let sub = Subscriber::start(broker.port, &format!("{PREFIX}/#"), None);
    let mut scenario = Scenario::by_name("visible", 5).unwrap();
    scenario.duration_s = 12.0;
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = support::daemon::loopback_listen();
    // Every estimate goes out over UDP, so each MQTT one has its telegram.
    let config = config_for(&scenario, &devices, listen, "rate_hz = 1000.0")
        + &mqtt_section(broker.port, "");
    let daemon = Daemon::start(&dir, &config, listen);
    daemon.wait_for_log("MQTT broker", Duration::from_secs(5));
    let mut udp = daemon.subscribe();
    let telegrams = collect(&mut udp, Duration::from_secs(6));
    let messages = sub.on("visualization");
    let (status, took) = daemon.stop();
    assert!(
        status.success() && took < Duration::from_secs(1),
        "{status:?} {took:?}"
    );

    let values = valid_visualizations(&messages);

    // Each initialized position is exactly that of the UDP telegram of its
    // estimate (the one whose time is the message's, to the millisecond).
    let mut udp_age_ms: Vec<f64> = telegrams
        .iter()
        .filter(|r| r.telegram.mode != Mode::Invalid)
        .map(|r| (r.received_unix_ns as f64 - r.telegram.time_unix_ns as f64) * 1e-6)
        .collect();
    let mut mqtt_age_ms = Vec::new();
    let mut matched = 0;
    let mut compared = 0;
    for (m, value) in messages.iter().zip(&values) {
        let p = &value["agvPosition"];
        if !p["positionInitialized"].as_bool().unwrap() {
            continue;
        }
        let (x, y) = (p["x"].as_f64().unwrap(), p["y"].as_f64().unwrap());
        let t = humantime::parse_rfc3339(value["timestamp"].as_str().unwrap()).unwrap();
        let t_ms = t.duration_since(std::time::UNIX_EPOCH).unwrap().as_millis() as u64;
        let Some(r) = telegrams.iter().find(|r| {
            r.telegram.time_unix_ns / 1_000_000 == t_ms && r.telegram.mode != Mode::Invalid
        }) else {
            continue; // before the UDP subscription started, or after it
        };
        compared += 1;
        let [tx, ty, _] = r.telegram.position_m;
        if (tx - x).abs() < 1e-9 && (ty - y).abs() < 1e-9 {
            matched += 1;
            mqtt_age_ms.push((m.received_unix_ns as f64 - r.telegram.time_unix_ns as f64) * 1e-6);
        }
    }
    assert!(
        compared >= 40,
        "only {compared} messages overlapped the UDP capture"
    );
    // A late fix rewinds the snapshot the MQTT task reads without a new
    // telegram: rare, so nearly all match exactly.
    assert!(
        matched * 100 >= compared * 95,
        "{matched} of {compared} matched"
    );
    eprintln!("{matched} of {compared} initialized positions equal to their UDP telegram's");
    udp_age_ms.sort_by(f64::total_cmp);
    mqtt_age_ms.sort_by(f64::total_cmp);
    eprintln!(
        "age at reception, estimate time to received: UDP median {:.3} ms p99 {:.3} ms ({} telegrams); MQTT median {:.3} ms p99 {:.3} ms ({} messages)",
        percentile(&udp_age_ms, 0.5),
        percentile(&udp_age_ms, 0.99),
        udp_age_ms.len(),
        percentile(&mqtt_age_ms, 0.5),
        percentile(&mqtt_age_ms, 0.99),
        mqtt_age_ms.len()
    );
    // MQTT publishes the newest estimate at its tick: at most an AHRS
    // interval old then, plus the broker's hop.
    assert!(percentile(&mqtt_age_ms, 0.5) < 20.0, "{mqtt_age_ms:?}");

    // connection: ONLINE at connect, OFFLINE at the clean stop, retained.
    sub.wait_for("OFFLINE", Duration::from_secs(2), |m| {
        m.iter().any(|m| {
            m.topic.ends_with("/connection") && m.payload.windows(7).any(|w| w == b"OFFLINE")
        })
    });
    let states = connection_states(&sub);
    let names: Vec<&str> = states.iter().map(|(s, _)| s.as_str()).collect();
    assert_eq!(names, ["ONLINE", "OFFLINE"], "{states:?}");
    let cv = schema("connection.schema");
    for m in sub.on("connection") {
        assert!(
            cv.is_valid(&m.json()),
            "{}",
            String::from_utf8_lossy(&m.payload)
        );
    }
    // Retained: a subscriber arriving now is told OFFLINE at once.
    let late = Subscriber::start(broker.port, &format!("{PREFIX}/connection"), None);
    let got = late.wait_for("retained OFFLINE", Duration::from_secs(3), |m| {
        !m.is_empty()
    });
    assert!(got[0].retain && got[0].json()["connectionState"] == "OFFLINE");
    drop(devices);
}

#[test]
fn broker_killed_and_restarted_the_daemon_keeps_fusing_then_resumes() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("mqtt-restart");
    let mut broker = Mosquitto::start(&dir, "allow_anonymous true");
    let sub = Subscriber::start(broker.port, &format!("{PREFIX}/visualization"), None);
    let mut scenario = Scenario::by_name("visible", 6).unwrap();
    scenario.duration_s = 14.0;
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = support::daemon::loopback_listen();
    let config =
        config_for(&scenario, &devices, listen, "rate_hz = 50.0") + &mqtt_section(broker.port, "");
    let daemon = Daemon::start(&dir, &config, listen);
    let mut udp = daemon.subscribe();
    sub.wait_for("first visualization", Duration::from_secs(5), |m| {
        m.len() >= 5
    });

    broker.kill();
    let down_at = unix_ns();
    let during = collect(&mut udp, Duration::from_secs(2));
    // The UDP stream goes on at its rate while the broker is gone.
    assert!(
        during.len() >= 90,
        "{} telegrams in 2 s at 50 Hz",
        during.len()
    );
    assert!(
        during
            .iter()
            .filter(|r| r.telegram.mode != Mode::Invalid)
            .count()
            >= 90
    );
    daemon.wait_for_log("MQTT broker 127.0.0.1", Duration::from_secs(1));
    daemon.wait_for_log("lost", Duration::from_secs(2));
    for l in daemon.log().iter().filter(|l| l.contains("MQTT")) {
        eprintln!("{l}");
    }
    let before = sub.messages().len();

    broker.restart();
    let up_at = unix_ns();
    let all = sub.wait_for(
        "visualization after the restart",
        Duration::from_secs(8),
        |m| m.len() >= before + 10,
    );
    let after: Vec<&Message> = all.iter().filter(|m| m.received_unix_ns > up_at).collect();
    // Nothing from the outage is delivered late: every position is fresh
    // at reception (its estimate after the broker came back).
    for m in &after {
        let t = humantime::parse_rfc3339(m.json()["timestamp"].as_str().unwrap()).unwrap();
        let t_ns = t.duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64;
        assert!(
            t_ns + 50_000_000 > up_at,
            "a position from the outage: {:?}",
            m.json()
        );
        assert!(m.received_unix_ns - t_ns < 200_000_000, "{:?}", m.json());
    }
    // headerId goes on counting (messages not made while down).
    let ids: Vec<u64> = all
        .iter()
        .map(|m| m.json()["headerId"].as_u64().unwrap())
        .collect();
    assert!(ids.windows(2).all(|w| w[1] > w[0]), "{ids:?}");
    daemon.wait_for_log("connected again after", Duration::from_secs(1));
    let line = daemon
        .log()
        .into_iter()
        .find(|l| l.contains("connected again after"))
        .unwrap();
    eprintln!(
        "broker down {:.1} s; reconnected {:.2} s after it listened again; {line}",
        (up_at - down_at) as f64 * 1e-9,
        (after[0].received_unix_ns - up_at) as f64 * 1e-9
    );
    let (status, _) = daemon.stop();
    assert!(status.success());
    drop(devices);
}

#[test]
fn last_will_arrives_when_the_daemon_is_killed() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("mqtt-will");
    let broker = Mosquitto::start(&dir, "allow_anonymous true");
    let sub = Subscriber::start(broker.port, &format!("{PREFIX}/connection"), None);
    let mut scenario = Scenario::by_name("visible", 7).unwrap();
    scenario.duration_s = 8.0;
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = support::daemon::loopback_listen();
    let config = config_for(&scenario, &devices, listen, "") + &mqtt_section(broker.port, "");
    let daemon = Daemon::start(&dir, &config, listen);
    sub.wait_for("ONLINE", Duration::from_secs(5), |m| !m.is_empty());
    let pid = daemon.pid();
    let killed_at = Instant::now();
    std::process::Command::new("kill")
        .args(["-KILL", &pid.to_string()])
        .status()
        .unwrap();
    let got = sub.wait_for("CONNECTIONBROKEN", Duration::from_secs(3), |m| m.len() >= 2);
    let will = got[1].json();
    assert_eq!(will["connectionState"], "CONNECTIONBROKEN", "{will}");
    assert!(schema("connection.schema").is_valid(&will));
    eprintln!("last will received {:?} after SIGKILL", killed_at.elapsed());
    // Retained for whoever looks next.
    let late = Subscriber::start(broker.port, &format!("{PREFIX}/connection"), None);
    let got = late.wait_for("retained will", Duration::from_secs(3), |m| !m.is_empty());
    assert!(got[0].retain && got[0].json()["connectionState"] == "CONNECTIONBROKEN");
    drop(daemon);
    drop(devices);
}

/// A CA, a server certificate for 127.0.0.1 and a client certificate,
/// as PEM files in `dir`.
fn make_pki(dir: &Path) {
    use rcgen::{BasicConstraints, CertificateParams, DnType, IsCa, KeyPair};
    let ca_key = KeyPair::generate().unwrap();
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(DnType::CommonName, "trackfuse test CA");
    let ca = ca_params.self_signed(&ca_key).unwrap();
    let issuer = rcgen::Issuer::new(ca_params, ca_key);
    let write = |name: &str, text: String, mode: u32| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(mode)).unwrap();
    };
    write("ca.pem", ca.pem(), 0o644);
    for (name, san) in [("server", "127.0.0.1"), ("client", "agv-0001")] {
        let key = KeyPair::generate().unwrap();
        let mut params = CertificateParams::new(vec![san.to_string()]).unwrap();
        params.distinguished_name.push(DnType::CommonName, san);
        let cert = params.signed_by(&key, &issuer).unwrap();
        write(&format!("{name}.pem"), cert.pem(), 0o644);
        write(&format!("{name}.key"), key.serialize_pem(), 0o600);
    }
}

#[test]
fn tls_with_a_client_certificate_from_a_test_ca() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("mqtt-tls");
    make_pki(&dir);
    let tls_port = support::mosquitto::free_tcp_port();
    // A plain listener for the test's subscriber, a TLS one (client
    // certificate required) for the daemon.
    let d = dir.display();
    let broker = Mosquitto::start(
        &dir,
        &format!(
            "allow_anonymous true\nlistener {tls_port} 127.0.0.1\ncafile {d}/ca.pem\ncertfile {d}/server.pem\nkeyfile {d}/server.key\nrequire_certificate true\n"
        ),
    );
    let sub = Subscriber::start(broker.port, &format!("{PREFIX}/#"), None);
    let mut scenario = Scenario::by_name("visible", 8).unwrap();
    scenario.duration_s = 8.0;
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = support::daemon::loopback_listen();
    let tls = format!(
        "tls_ca = \"{d}/ca.pem\"\ntls_cert = \"{d}/client.pem\"\ntls_key = \"{d}/client.key\"\n"
    );
    let config = config_for(&scenario, &devices, listen, "") + &mqtt_section(tls_port, &tls);
    let daemon = Daemon::start(&dir, &config, listen);
    sub.wait_for("visualization over TLS", Duration::from_secs(5), |m| {
        m.iter()
            .filter(|m| m.topic.ends_with("/visualization"))
            .count()
            >= 5
    });
    assert!(
        broker.log().contains("trackfuse-agv-0001"),
        "the daemon connected on the TLS listener:\n{}",
        broker.log()
    );
    let (status, _) = daemon.stop();
    assert!(status.success());

    // Without the client certificate the broker refuses the handshake:
    // reported, retried, not fatal.
    let tls = format!("tls_ca = \"{d}/ca.pem\"\n");
    let config = config_for(&scenario, &devices, listen, "") + &mqtt_section(tls_port, &tls);
    let daemon = Daemon::start(&dir, &config, listen);
    daemon.wait_for_log("MQTT: cannot connect to broker", Duration::from_secs(5));
    let mut udp = daemon.subscribe();
    assert!(!collect(&mut udp, Duration::from_millis(500)).is_empty());
    drop(daemon);
    drop(devices);
}

#[test]
fn a_wrong_password_is_reported_and_retried_not_fatal() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("mqtt-password");
    let passwords = dir.join("broker.passwd");
    let made = std::process::Command::new("mosquitto_passwd")
        .args(["-b", "-c"])
        .arg(&passwords)
        .args(["agv-0001", "right-password"])
        .status()
        .expect("mosquitto_passwd (package mosquitto) runs");
    assert!(made.success());
    let broker = Mosquitto::start(
        &dir,
        &format!(
            "allow_anonymous false\npassword_file {}\n",
            passwords.display()
        ),
    );
    let secret = dir.join("mqtt.password");
    std::fs::write(&secret, "wrong-password\n").unwrap();
    std::fs::set_permissions(&secret, std::fs::Permissions::from_mode(0o600)).unwrap();
    let mut scenario = Scenario::by_name("visible", 9).unwrap();
    scenario.duration_s = 8.0;
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = support::daemon::loopback_listen();
    let extra = format!(
        "username = \"agv-0001\"\npassword_file = \"{}\"\n",
        secret.display()
    );
    let config = config_for(&scenario, &devices, listen, "") + &mqtt_section(broker.port, &extra);
    let daemon = Daemon::start(&dir, &config, listen);
    daemon.wait_for_log("refused the credentials", Duration::from_secs(5));
    let line = daemon
        .log()
        .into_iter()
        .find(|l| l.contains("refused the credentials"))
        .unwrap();
    assert!(
        line.contains("mqtt.password_file") && line.contains("agv-0001"),
        "{line}"
    );
    assert!(
        !line.contains("wrong-password"),
        "the password is never logged: {line}"
    );
    // Retried (backoff from 100 ms) while the UDP output goes on; logged
    // once, not once per attempt.
    let mut udp = daemon.subscribe();
    let telegrams = collect(&mut udp, Duration::from_secs(2));
    assert!(telegrams.len() > 100, "{}", telegrams.len());
    let attempts = broker.log().matches("not authorised").count();
    assert!(
        attempts >= 3,
        "attempts seen by the broker: {attempts}\n{}",
        broker.log()
    );
    let logged = daemon
        .log()
        .iter()
        .filter(|l| l.contains("refused the credentials"))
        .count();
    assert_eq!(logged, 1, "rate-limited to one line per 10 s");
    let (status, _) = daemon.stop();
    assert!(status.success(), "not fatal: {status:?}");
    drop(devices);

    // A password file others can read is a config error naming the key.
    std::fs::set_permissions(&secret, std::fs::Permissions::from_mode(0o644)).unwrap();
    let path = dir.join("check.toml");
    std::fs::write(&path, &config).unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .arg("check-config")
        .arg(&path)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains("mqtt.password_file") && stderr.contains("0644"),
        "{stderr}"
    );
}

/// Vehicle `i` of the load: a client of its own to the broker on `port`,
/// publishing its visualization at `hz` (as fast as it can when `None`)
/// for `secs`; returns how many it published.
async fn vehicle(i: usize, port: u16, hz: Option<f64>, secs: f64) -> u64 {
    use rumqttc::{AsyncClient, MqttOptions, QoS};
    use trackfuse_protocol::vda5050::{Identity, MapTransform, Version, Visualizer};
    let mut o = MqttOptions::new(format!("load-{i}"), "127.0.0.1", port);
    o.set_keep_alive(Duration::from_secs(5));
    let (client, mut ev) = AsyncClient::new(o, 64);
    let driver = tokio::spawn(async move { while ev.poll().await.is_ok() {} });
    let id = Identity {
        interface_name: "uagv".into(),
        manufacturer: "load".into(),
        serial_number: format!("agv-{i:02}"),
        version: Version::V2_1,
    };
    let topic = id.topic("visualization");
    let mut viz = Visualizer::new(id, "m".into(), MapTransform::default());
    let state = trackfuse_core::fused::FusedState {
        t: trackfuse_core::time::Timestamp(unix_ns() as i64),
        mode: Mode::Tracker,
        position: nalgebra::Vector3::new(1.0, 2.0, 0.0),
        velocity: nalgebra::Vector3::new(1.0, 0.0, 0.0),
        sigma: nalgebra::Vector3::repeat(1e-4),
        c_b_n: nalgebra::Matrix3::identity(),
        since_fix_ns: Some(0),
        reacquired_jump_m: None,
    };
    let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(secs);
    let mut n = 0u64;
    let mut tick = hz.map(|hz| tokio::time::interval(Duration::from_secs_f64(1.0 / hz)));
    while tokio::time::Instant::now() < deadline {
        if let Some(t) = tick.as_mut() {
            t.tick().await;
        }
        if client
            .publish(
                topic.as_str(),
                QoS::AtMostOnce,
                false,
                viz.visualization(&state),
            )
            .await
            .is_ok()
        {
            n += 1;
        }
    }
    let _ = client.disconnect().await;
    let _ = tokio::time::timeout(Duration::from_secs(1), driver).await;
    n
}

/// 50 vehicles, one process, one client each, against one broker: first
/// at the nominal 10 Hz each, then as fast as they can for 3 s; what the
/// broker delivered to one subscriber of everything, and its CPU.
#[test]
fn one_broker_takes_fifty_vehicles() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("mqtt-load");
    let broker = Mosquitto::start(&dir, "allow_anonymous true\nmax_queued_messages 100000");
    let sub = Subscriber::counting(broker.port, "uagv/v2/load/+/visualization");
    std::thread::sleep(Duration::from_millis(300));
    let runtime = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let port = broker.port;
    let run = |hz: Option<f64>, secs: f64| -> (u64, f64, f64, f64) {
        let before = sub.count.load(std::sync::atomic::Ordering::Relaxed);
        let cpu0 = broker.cpu_seconds();
        let t0 = Instant::now();
        let sent = runtime.block_on(async move {
            let mut tasks = Vec::new();
            for i in 0..50 {
                tasks.push(tokio::spawn(vehicle(i, port, hz, secs)));
            }
            let mut total = 0;
            for t in tasks {
                total += t.await.unwrap();
            }
            total
        });
        // Let the subscriber drain.
        let mut last = 0;
        loop {
            std::thread::sleep(Duration::from_millis(300));
            let now = sub.count.load(std::sync::atomic::Ordering::Relaxed);
            if now == last {
                break;
            }
            last = now;
        }
        let elapsed = t0.elapsed().as_secs_f64();
        let received = sub.count.load(std::sync::atomic::Ordering::Relaxed) - before;
        let cpu = broker.cpu_seconds() - cpu0;
        eprintln!(
            "50 vehicles {}: {sent} sent, {received} delivered in {elapsed:.1} s; broker CPU {cpu:.2} s ({:.0} % of one core over the run)",
            hz.map_or("as fast as they can".to_string(), |h| format!("at {h} Hz")),
            100.0 * cpu / elapsed
        );
        (received, sent as f64 / secs, cpu / elapsed, elapsed)
    };
    let (received, offered, cpu_share, _) = run(Some(10.0), 3.0);
    assert!(
        received as f64 >= 0.95 * offered * 3.0,
        "{received} of {offered}/s for 3 s"
    );
    assert!(
        cpu_share < 0.5,
        "the broker used {cpu_share} of a core for 500 messages/s"
    );
    let (received, offered, _, elapsed) = run(None, 3.0);
    eprintln!(
        "flat out: offered {offered:.0} messages/s, delivered {:.0} messages/s over the run (publishing, then the subscriber draining)",
        received as f64 / elapsed
    );
    assert!(received as f64 / 3.0 > 2000.0, "{received} in 3 s");
}
