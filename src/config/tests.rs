//! The config as `check-config` and the daemon see it: text in, a
//! [`Config`] or every problem with its line and column out. (The tests of
//! one helper are next to it; the simulator's demo config is checked
//! against its scenario in `sim::scenario`.)

use super::*;

use std::net::Ipv4Addr;
use std::path::PathBuf;

use nalgebra::{Matrix3, Vector3};

use super::mqtt::parse_broker;
use super::rotation::exact_rotation;
use trackfuse_core::conventions::orthonormality_error;
use trackfuse_core::conventions::{Euler, Table2Angles};
use trackfuse_core::mounting::Mounting;
use trackfuse_protocol::device::{AhrsProtocol, TrackerProtocol};
use trackfuse_protocol::ip_network::IpNetwork;
use trackfuse_protocol::tracker_text::LengthUnit;

const MINIMAL: &str = "[site]\nlatitude_deg = 39.1\n\n[alignment]\nc_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n";

fn p() -> &'static Path {
    Path::new("test.toml")
}

fn errors(text: &str) -> Vec<InputError> {
    parse(text, p()).expect_err("config should be rejected")
}

fn one_error(text: &str) -> InputError {
    let e = errors(text);
    assert_eq!(e.len(), 1, "{e:#?}");
    e.into_iter().next().unwrap()
}

/// A scratch directory unique to one test.
fn scratch_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("trackfuse-config-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn minimal_replay_config_loads_with_defaults() {
    let c = parse(MINIMAL, p()).unwrap();
    assert_eq!(
        c.site,
        SiteConfig {
            latitude_deg: 39.1,
            height_m: 0.0,
            gravity_mps2: None
        }
    );
    assert!((c.alignment.c_g_n - Matrix3::identity()).amax() < 1e-15);
    assert_eq!(c.alignment.source, AlignmentSource::Inline);
    assert_eq!(c.fusion, FusionConfig::default());
    assert_eq!(c.tracker, TrackerConfig::default());
    assert_eq!(c.ahrs, AhrsConfig::default());
    assert_eq!(c.output, OutputConfig::default());
}

#[test]
fn defaults_are_the_documented_ones() {
    let f = FusionConfig::default();
    assert_eq!(f.max_dead_reckoning_s, 10.0);
    assert_eq!(f.lever_arm_m, Vector3::zeros());
    assert_eq!(
        [
            f.tracker_noise_um,
            f.tracker_noise_um_per_m,
            f.accel_noise_ug_per_rthz,
            f.attitude_noise_deg,
            f.accel_bias_mg,
            f.accel_bias_walk_ug_per_rts,
            f.tilt_wander_deg,
            f.tilt_wander_time_s,
            f.initial_velocity_sigma_mps,
            f.gate_sigma,
            f.reject_reset_s
        ],
        [15.0, 5.0, 100.0, 0.01, 5.0, 10.0, 0.03, 60.0, 5.0, 5.0, 0.5]
    );
    let t = TrackerConfig::default();
    assert_eq!(t.connect.to_string(), "127.0.0.1:7000");
    assert_eq!(
        (t.protocol, t.unit, t.timeout_ms, t.latency_ms),
        (TrackerProtocol::Text, LengthUnit::Millimetre, 50.0, 0.0)
    );
    let a = AhrsConfig::default();
    assert_eq!(a.device, PathBuf::from("/dev/ttyUSB0"));
    assert_eq!(
        (a.baud, a.protocol, a.latency_ms, a.mounting),
        (115_200, AhrsProtocol::Text, 0.0, None)
    );
    assert_eq!(a.c_s_b(), Matrix3::identity());
    let o = OutputConfig::default();
    assert_eq!(o.listen.to_string(), "0.0.0.0:7700");
    assert_eq!((o.rate_hz, o.lease_s, o.max_subscribers), (100.0, 10.0, 32));
    assert_eq!(o.allow, vec!["127.0.0.0/8".parse::<IpNetwork>().unwrap()]);
    assert!(o.destinations.is_empty() && o.sick_destinations.is_empty());
}

#[test]
fn shipped_annotated_config_matches_the_defaults() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/trackfuse.toml");
    let c = load(&path).unwrap_or_else(|e| {
        panic!(
            "{}",
            e.iter()
                .map(|e| e.to_string())
                .collect::<Vec<_>>()
                .join("\n")
        )
    });
    assert_eq!(c.fusion, FusionConfig::default());
    assert_eq!(c.tracker, TrackerConfig::default());
    assert_eq!(c.ahrs, AhrsConfig::default());
    assert_eq!(c.output, OutputConfig::default());
    assert_eq!(c.site.height_m, 0.0);
    assert_eq!(c.site.gravity_mps2, None);
}

#[test]
fn daemon_sections_parse_and_default() {
    let c = parse(MINIMAL, p()).unwrap();
    assert_eq!(c.simulator, None);
    assert_eq!(c.record, None);
    let text = format!(
        "{MINIMAL}\n[output]\nmulticast_ttl = 4\nmulticast_interface = \"192.168.1.20\"\nmulticast_loop = false\ndestinations = [\"239.255.77.1:7701\"]\n\n[simulator]\nscenario = \"agv\"\nseed = 7\nahrs_rate_hz = 400.0\nloop = false\n\n[record]\ndir = \"rec\"\n"
    );
    let c = parse(&text, Path::new("/etc/trackfuse/run.toml")).unwrap();
    assert_eq!(c.output.multicast_ttl, 4);
    assert_eq!(
        c.output.multicast_interface,
        Some(Ipv4Addr::new(192, 168, 1, 20))
    );
    assert!(!c.output.multicast_loop);
    let sim = c.simulator.unwrap();
    assert_eq!(
        sim,
        SimulatorConfig {
            scenario: "agv".into(),
            seed: 7,
            ahrs_rate_hz: Some(400.0),
            tracker_rate_hz: None,
            tracker_latency_ms: 0.0,
            looping: false,
        }
    );
    // A relative recording directory is relative to the config file.
    assert_eq!(c.record.unwrap().dir, PathBuf::from("/etc/trackfuse/rec"));
    // An empty [simulator] table means the defaults.
    let c = parse(&format!("{MINIMAL}\n[simulator]\n"), p()).unwrap();
    assert_eq!(c.simulator, Some(SimulatorConfig::default()));
}

#[test]
fn daemon_section_errors_name_line_and_field() {
    let text = format!(
        "{MINIMAL}[output]\nmulticast_ttl = 0\nmulticast_interface = \"x\"\ndestinations = [\"127.0.0.1:0\"]\n[simulator]\nscenario = \"nope\"\nseed = -1\nahrs_rate_hz = 0.5\n[record]\ndir = \"\"\n"
    );
    let e = errors(&text);
    let fields: Vec<(&str, usize)> = e
        .iter()
        .map(|e| (e.field.as_str(), e.location.line))
        .collect();
    assert_eq!(
        fields,
        [
            ("output.multicast_ttl", 7),
            ("output.multicast_interface", 8),
            ("output.destinations", 9),
            ("simulator.scenario", 11),
            ("simulator.seed", 12),
            ("simulator.ahrs_rate_hz", 13),
            ("record.dir", 15),
        ]
    );
    assert_eq!(
        one_error(&format!("{MINIMAL}[record]\n")).field,
        "record.dir"
    );
    assert_eq!(
        one_error(&format!("{MINIMAL}[simulator]\nspeed = 2\n")).field,
        "simulator.speed"
    );
}

#[test]
fn health_section_parses_defaults_and_errors() {
    assert_eq!(parse(MINIMAL, p()).unwrap().health, None);
    let c = parse(&format!("{MINIMAL}[health]\n"), p()).unwrap();
    assert_eq!(
        c.health,
        Some(HealthConfig {
            socket: Some(PathBuf::from(DEFAULT_HEALTH_SOCKET)),
            http: None
        })
    );
    let c = parse(
        &format!("{MINIMAL}[health]\nsocket = \"run/h.sock\"\nhttp = \"127.0.0.1:9700\"\n"),
        Path::new("/etc/trackfuse/t.toml"),
    )
    .unwrap();
    assert_eq!(
        c.health,
        Some(HealthConfig {
            socket: Some(PathBuf::from("/etc/trackfuse/run/h.sock")),
            http: Some("127.0.0.1:9700".parse().unwrap())
        })
    );
    let c = parse(
        &format!("{MINIMAL}[health]\nsocket = \"\"\nhttp = \"[::1]:9700\"\n"),
        p(),
    )
    .unwrap();
    assert_eq!(c.health.unwrap().socket, None);

    let long = format!("/{}", "s".repeat(MAX_SOCKET_PATH));
    let text = format!("{MINIMAL}[health]\nsocket = \"{long}\"\nhttp = \"localhost:9700\"\n");
    let fields: Vec<(String, usize)> = errors(&text)
        .into_iter()
        .map(|e| (e.field, e.location.line))
        .collect();
    assert_eq!(
        fields,
        [
            ("health.socket".to_string(), 7),
            ("health.http".to_string(), 8)
        ]
    );
    let e = one_error(&format!("{MINIMAL}[health]\nsocket = \"\"\n"));
    assert_eq!((e.field.as_str(), e.location.line), ("health", 6), "{e}");
    assert!(e.message.contains("serve nothing"), "{e}");
    assert_eq!(
        one_error(&format!("{MINIMAL}[health]\nport = 9700\n")).field,
        "health.port"
    );
}

#[test]
fn full_config_parses_every_key() {
    let text = r#"
[site]
latitude_deg = -33.9
height_m = 120.5
gravity_mps2 = 9.797

[alignment]
c_g_n = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]

[fusion]
max_dead_reckoning_s = 4
lever_arm_m = [0.1, -0.2, 1.5]
tracker_noise_um = 20
gate_sigma = 4.5

[tracker]
connect = "[::1]:7001"
protocol = "emscon"
unit = "m"
timeout_ms = 80.0
latency_ms = 2.5

[ahrs]
device = "/dev/pts/7"
baud = 921600
protocol = "xsens-mtdata2"
latency_ms = 1.0

[output]
listen = "127.0.0.1:7701"
rate_hz = 50
lease_s = 5
max_subscribers = 4
allow = ["10.1.2.3/8", "::1", "fd00::/8"]
destinations = ["239.1.2.3:7800"]
sick_destinations = ["192.168.0.10:5010", "192.168.0.11:5010"]
"#;
    let c = parse(text, p()).unwrap();
    assert_eq!(c.site.gravity_mps2, Some(9.797));
    assert!(
        (c.alignment.c_g_n - Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0)).amax()
            < 1e-15
    );
    assert_eq!(c.fusion.lever_arm_m, Vector3::new(0.1, -0.2, 1.5));
    assert_eq!(c.fusion.max_dead_reckoning_s, 4.0);
    assert_eq!(c.fusion.tracker_noise_um_per_m, 5.0);
    assert_eq!(c.tracker.connect.to_string(), "[::1]:7001");
    assert_eq!(c.tracker.protocol, TrackerProtocol::Emscon);
    assert_eq!(c.tracker.unit.metres_per_unit(), 1.0);
    assert_eq!(c.ahrs.baud, 921_600);
    assert_eq!(c.ahrs.mounting(), Mounting::Flu);
    assert_eq!(c.output.max_subscribers, 4);
    assert_eq!(c.output.allow[0].to_string(), "10.0.0.0/8");
    assert_eq!(c.output.allow[1].to_string(), "::1/128");
    assert_eq!(c.output.destinations.len(), 1);
    assert_eq!(c.output.sick_destinations.len(), 2);
}

#[test]
fn output_max_per_host_range() {
    let c = parse(&format!("{MINIMAL}[output]\nmax_per_host = 4096\n"), p()).unwrap();
    assert_eq!(c.output.max_per_host, 4096);
    assert_eq!(parse(MINIMAL, p()).unwrap().output.max_per_host, 4);
    for bad in ["0", "-1", "4097", "99999999999"] {
        let e = one_error(&format!("{MINIMAL}[output]\nmax_per_host = {bad}\n"));
        assert_eq!(
            (e.field.as_str(), e.location.line, e.location.column),
            ("output.max_per_host", 7, 16),
            "{e}"
        );
        assert!(e.message.contains("[1, 4096]"), "{e}");
    }
}

#[test]
fn output_auth_key_file_is_secret_and_holds_a_key() {
    use std::os::unix::fs::PermissionsExt as _;
    let dir = scratch_dir("auth-key");
    let key = dir.join("auth.key");
    let config = dir.join("trackfuse.toml");
    // Relative to the config file's directory; value at line 7, column 17.
    let text = format!("{MINIMAL}[output]\nauth_key_file = \"auth.key\"\n");
    let hex = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";
    std::fs::write(&key, format!("{hex}\n")).unwrap();
    let at = |e: &InputError| (e.field.clone(), e.location.line, e.location.column);
    let expected = ("output.auth_key_file".to_string(), 7, 17);
    // The same rule, and message, as mqtt.password_file.
    for mode in [0o644, 0o640, 0o604, 0o660] {
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(mode)).unwrap();
        let e = parse(&text, &config).expect_err("readable by others");
        assert_eq!(e.len(), 1, "{e:#?}");
        assert_eq!(at(&e[0]), expected);
        assert!(
            e[0].message.contains(&format!("{mode:04o}")) && e[0].message.contains("chmod 600"),
            "{}",
            e[0]
        );
    }
    std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
    let o = parse(&text, &config).unwrap().output;
    assert_eq!(o.auth_key_file.as_deref(), Some(key.as_path()));
    assert_eq!(
        o.auth_key,
        Some(trackfuse_protocol::auth::AuthKey::from_hex_text(hex).unwrap())
    );
    // What the file holds is judged too, naming the file.
    for (content, why) in [
        ("", "found 0 characters"),
        ("0011", "found 4 characters"),
        (&"0".repeat(64), "all zeros"),
        (&format!("{}zz", &hex[..62]), "not a hexadecimal digit"),
        (&"a".repeat(300), "found 256 characters"),
    ] {
        std::fs::write(&key, content).unwrap();
        let e = parse(&text, &config).expect_err("a bad key");
        assert_eq!(e.len(), 1, "{e:#?}");
        assert_eq!(at(&e[0]), expected);
        assert!(
            e[0].message.contains(why) && e[0].message.contains("auth.key"),
            "{}",
            e[0]
        );
    }
    // Missing, or not a file.
    std::fs::remove_file(&key).unwrap();
    let e = parse(&text, &config).expect_err("missing");
    assert!(e[0].message.contains("cannot read"), "{}", e[0]);
    std::fs::create_dir(&key).unwrap();
    let e = parse(&text, &config).expect_err("a directory");
    assert!(e[0].message.contains("not a regular file"), "{}", e[0]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn unknown_key_names_its_line_and_column() {
    let e = one_error(&format!("{MINIMAL}\n[fusion]\n  gate_sigmaa = 3.0\n"));
    assert_eq!((e.location.line, e.location.column), (8, 3), "{e}");
    assert_eq!(e.field, "fusion.gate_sigmaa");
    assert!(
        e.message.contains("unknown key") && e.message.contains("`gate_sigma`"),
        "{e}"
    );
    assert_eq!(e.location.file, PathBuf::from("test.toml"));
    // An unknown table, and an invented section.
    let e = one_error(&format!("{MINIMAL}[simulation]\nx = 1\n"));
    assert_eq!(
        (e.location.line, e.location.column, e.field.as_str()),
        (6, 2, "simulation"),
        "{e}"
    );
}

#[test]
fn wrong_type_names_its_line_and_column() {
    let e = one_error(
        "[site]\nlatitude_deg = \"north\"\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,1]]\n",
    );
    assert_eq!((e.location.line, e.location.column), (2, 16), "{e}");
    assert_eq!(e.field, "site.latitude_deg");
    assert!(e.message.contains("expected a number"), "{e}");
    // Inside a matrix.
    let e = one_error(
        "[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,\"z\"]] \n",
    );
    assert_eq!(
        (e.location.line, e.location.column, e.field.as_str()),
        (4, 31, "alignment.c_g_n"),
        "{e}"
    );
    // In an inline table, after a multi-byte character: columns count characters.
    let e = one_error("alignment = { station = \"é\", c_g_n = \"x\" }\n[site]\nlatitude_deg = 1\n");
    assert_eq!(
        (e.location.line, e.location.column, e.field.as_str()),
        (1, 38, "alignment.c_g_n"),
        "{e}"
    );
    assert!(e.message.contains("expected an array"), "{e}");
}

#[test]
fn syntax_error_and_missing_keys() {
    let e = one_error("[site]\nlatitude_deg = = 1\n");
    assert_eq!((e.location.line, e.location.column), (2, 16), "{e}");
    let e = one_error("[site]\nheight_m = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,1]]\n");
    assert_eq!(e.field, "site.latitude_deg", "{e}");
    assert_eq!(e.location.line, 1);
    assert!(e.message.contains("required"), "{e}");
    let e = one_error("[site]\nlatitude_deg = 1\n");
    assert_eq!(e.field, "alignment", "{e}");
}

#[test]
fn non_rotation_is_reported_with_its_line_and_how_far_off() {
    // Table 2 row 1 of the paper: off orthogonality by about 0.005.
    let text = "[site]\nlatitude_deg = 39.1\n[alignment]\n\nc_g_n = [[0.757416, -0.651733, 0.024910], [0.654029, 0.758383, 0.001283], [-0.019009, 0.021026, 1.000554]]\n";
    let e = one_error(text);
    assert_eq!(
        (e.location.line, e.location.column, e.field.as_str()),
        (5, 9, "alignment.c_g_n"),
        "{e}"
    );
    assert!(
        e.message.contains("not a proper rotation") && e.message.contains("determinant is "),
        "{e}"
    );
    let shown = e.to_string();
    assert!(
        shown.starts_with("test.toml:5:9: alignment.c_g_n: not a proper rotation: C^T C differs"),
        "{shown}"
    );
    // A reflection.
    let e =
        one_error("[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,-1]]\n");
    assert!(
        e.message.contains("reflection") && e.message.contains("-1.0"),
        "{e}"
    );
    // Wrong shape.
    let e = one_error("[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0]]\n");
    assert!(e.message.contains("3x3"), "{e}");
    // NaN.
    let e =
        one_error("[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,nan]]\n");
    assert!(e.message.contains("finite"), "{e}");
}

#[test]
fn near_rotation_is_projected_exactly() {
    let r = Euler::from_deg(-40.77, 0.155, 1.745).c_g_b();
    let rows: Vec<String> = (0..3)
        .map(|i| format!("[{:.7}, {:.7}, {:.7}]", r[(i, 0)], r[(i, 1)], r[(i, 2)]))
        .collect();
    let text = format!(
        "[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [{}]\n",
        rows.join(", ")
    );
    let c = parse(&text, p()).unwrap();
    assert!(orthonormality_error(&c.alignment.c_g_n) < 1e-15);
    assert!((c.alignment.c_g_n - r).amax() < 1e-7);
}

#[test]
fn every_semantic_problem_is_reported_together() {
    let text = r#"[site]
latitude_deg = 95
height_m = inf
gravity_mps2 = 10.5

[alignment]
c_g_n = [[2, 0, 0], [0, 1, 0], [0, 0, 1]]
station = "hall-a"

[fusion]
max_dead_reckoning_s = 0
lever_arm_m = [1, 2]
gate_sigma = -1
tilt_wander_time_s = nan

[tracker]
connect = "localhost"
protocol = "leica"
unit = "cm"
timeout_ms = 0

[ahrs]
baud = -9600
protocol = "mti"
mounting = "up"

[output]
rate_hz = 0
lease_s = -1
max_subscribers = 0
allow = ["127.0.0.0/8", "10.0.0.0/33", "example.net"]
destinations = ["1.2.3.4"]
"#;
    let errs = errors(text);
    let expected = [
        ("site.latitude_deg", 2),
        ("site.height_m", 3),
        ("site.gravity_mps2", 4),
        ("alignment.c_g_n", 7),
        ("alignment.station", 8),
        ("fusion.max_dead_reckoning_s", 11),
        ("fusion.lever_arm_m", 12),
        ("fusion.gate_sigma", 13),
        ("fusion.tilt_wander_time_s", 14),
        ("tracker.connect", 17),
        ("tracker.protocol", 18),
        ("tracker.unit", 19),
        ("tracker.timeout_ms", 20),
        ("ahrs.baud", 23),
        ("ahrs.protocol", 24),
        ("ahrs.mounting", 25),
        ("output.rate_hz", 28),
        ("output.lease_s", 29),
        ("output.max_subscribers", 30),
        ("output.allow", 31),
        ("output.allow", 31),
        ("output.destinations", 32),
    ];
    let found: Vec<(&str, usize)> = errs
        .iter()
        .map(|e| (e.field.as_str(), e.location.line))
        .collect();
    assert_eq!(found, expected, "{errs:#?}");
    assert_eq!(
        errs[0].to_string(),
        "test.toml:2:16: site.latitude_deg: 95 is out of range; expected a latitude in (-90, 90) deg"
    );
    // The value as written, not as a float prints.
    assert!(
        errs[8].to_string().ends_with(
            "fusion.tilt_wander_time_s: nan is out of range; expected a time in [0.1, 1000000] s"
        ),
        "{}",
        errs[8]
    );
    assert!(errs[19].location.column < errs[20].location.column);
    assert!(
        errs[10].message.contains("\"text\", \"emscon\""),
        "{}",
        errs[10]
    );
    assert!(
        errs[14].message.contains("\"xsens-mtdata2\""),
        "{}",
        errs[14]
    );
}

#[test]
fn alignment_needs_exactly_one_source() {
    let e = one_error("[site]\nlatitude_deg = 1\n[alignment]\n");
    assert!(e.message.contains("neither"), "{e}");
    assert_eq!(e.location.line, 3);
    let e = one_error(
        "[site]\nlatitude_deg = 1\n[alignment]\nc_g_n = [[1,0,0],[0,1,0],[0,0,1]]\nfile = \"a.toml\"\nstation = \"x\"\n",
    );
    assert!(e.message.contains("both"), "{e}");
    let e = one_error("[site]\nlatitude_deg = 1\n[alignment]\nfile = \"a.toml\"\n");
    assert_eq!(e.field, "alignment.station", "{e}");
}

fn sample_alignment() -> AlignmentFile {
    let a = Euler::from_deg(-40.7667, 0.155, 1.745).c_g_b();
    let b = Euler::from_deg(12.0, -0.5, 0.25).c_g_b();
    let body = Euler::from_deg(0.3, 0.1, -0.2).c_g_b();
    let station = |name: &str, m: &Matrix3<f64>, poses| {
        let ang = Table2Angles::from_c_g_n(m).to_deg();
        AlignmentStation {
            name: name.to_string(),
            c_g_n: matrix_to_rows(m),
            euler_deg: AnglesDeg {
                yaw: ang[0],
                pitch: ang[1],
                roll: ang[2],
            },
            sigma_deg: AnglesDeg {
                yaw: 0.029,
                pitch: 0.233,
                roll: 0.171,
            },
            poses,
        }
    };
    AlignmentFile {
        method: AlignmentMethod::Joint,
        body: Some(AlignmentBody {
            c_t_b: matrix_to_rows(&body),
            orthogonality_residual: 0.0051,
        }),
        stations: vec![station("hall-a", &a, 12), station("hall \"b\"", &b, 0)],
        drive: None,
    }
}

#[test]
fn alignment_file_round_trips_with_full_precision() {
    let af = sample_alignment();
    for text in [toml::to_string(&af).unwrap(), af.to_toml_string()] {
        let back = AlignmentFile::parse(&text, Path::new("ALIGN.toml"))
            .unwrap_or_else(|e| panic!("{e:?}\n{text}"));
        assert_eq!(back, af, "{text}");
    }
    let text = af.to_toml_string();
    assert!(
            text.contains("\n[[stations]]\nname = \"hall-a\"\n# C_g^n by rows, a proper rotation.\nc_g_n = [\n    [0."),
            "{text}"
        );
    assert!(text.contains("euler_deg = { yaw = "), "{text}");
    assert!(
        text.contains(
            "method = \"joint\"\n\n[body]\n# C_t^b by rows, a proper rotation.\nc_t_b = [\n    ["
        ),
        "{text}"
    );
}

/// A drive's file: no `[body]`, a `[drive]` table.
fn sample_drive_alignment() -> AlignmentFile {
    let mut af = sample_alignment();
    af.method = AlignmentMethod::Drive;
    af.body = None;
    af.stations.truncate(1);
    af.stations[0].poses = 0;
    af.drive = Some(AlignmentDrive {
        lever_arm_m: [0.1199, 0.2501, 0.9],
        lever_arm_sigma_m: [2.4e-4, 2.0e-4, 0.0],
        accel_bias_mps2: [0.0123, -0.0486, -0.0055],
        accel_bias_sigma_mps2: [1.1e-4, 1.0e-4, 8.4e-5],
        time_offset_ms: 3.124,
        time_offset_sigma_ms: 0.172,
    });
    af
}

#[test]
fn a_drive_alignment_file_round_trips_and_its_tables_are_checked() {
    let af = sample_drive_alignment();
    let text = af.to_toml_string();
    let back = AlignmentFile::parse(&text, Path::new("ALIGN.toml"))
        .unwrap_or_else(|e| panic!("{e:?}\n{text}"));
    assert_eq!(back, af, "{text}");
    assert!(
        !text.contains("[body]")
            && text.contains("\n[drive]\n")
            && text.contains("\nlever_arm_m = ["),
        "{text}"
    );
    // A turntable method needs [body]; a drive refuses one and needs [drive].
    let field = |text: &str| {
        let e = AlignmentFile::parse(text, Path::new("ALIGN.toml")).unwrap_err();
        (e[0].field.clone(), e[0].message.clone())
    };
    let joint = text.replace("method = \"drive\"", "method = \"joint\"");
    assert_eq!(field(&joint).0, "body");
    let no_drive = text[..text.find("[drive]").unwrap()].to_string()
        + &text[text.find("[[stations]]").unwrap()..];
    assert_eq!(field(&no_drive).0, "drive");
    let with_body = sample_alignment()
        .to_toml_string()
        .replace("method = \"joint\"", "method = \"drive\"");
    assert!(field(&with_body).1.contains("has no [body]"));
}

#[test]
fn config_loads_a_station_from_a_relative_alignment_file() {
    let dir = scratch_dir("relative");
    std::fs::create_dir_all(dir.join("cal")).unwrap();
    let af = sample_alignment();
    std::fs::write(dir.join("cal/align.toml"), af.to_toml_string()).unwrap();
    let cfg = dir.join("trackfuse.toml");
    std::fs::write(&cfg, "[site]\nlatitude_deg = 39.1\n[alignment]\nfile = \"cal/align.toml\"\nstation = \"hall-a\"\n").unwrap();
    let c = load(&cfg).unwrap();
    let expected = exact_rotation(&af.stations[0].c_g_n_matrix());
    assert_eq!(c.alignment.c_g_n, expected);
    assert_eq!(
        c.alignment.source,
        AlignmentSource::File {
            path: dir.join("cal/align.toml"),
            station: "hall-a".into()
        }
    );

    // A station that is not there: the config's line, and the names.
    std::fs::write(&cfg, "[site]\nlatitude_deg = 39.1\n[alignment]\nfile = \"cal/align.toml\"\nstation = \"hall-c\"\n").unwrap();
    let e = load(&cfg).unwrap_err();
    assert_eq!(e.len(), 1);
    assert_eq!(
        (
            e[0].location.file.clone(),
            e[0].location.line,
            e[0].field.as_str()
        ),
        (cfg.clone(), 5, "alignment.station")
    );
    assert!(
        e[0].message.contains("\"hall-a\", \"hall \\\"b\\\"\""),
        "{}",
        e[0]
    );

    // A broken alignment file: errors name that file and line.
    let broken = af
        .to_toml_string()
        .replacen("c_g_n = [\n", "c_g_n = [\n    [1.5, 0, 0],\n", 1);
    std::fs::write(dir.join("cal/align.toml"), &broken).unwrap();
    std::fs::write(&cfg, "[site]\nlatitude_deg = 39.1\n[alignment]\nfile = \"cal/align.toml\"\nstation = \"hall-a\"\n").unwrap();
    let e = load(&cfg).unwrap_err();
    assert_eq!(e[0].location.file, dir.join("cal/align.toml"), "{e:?}");
    assert!(e[0].location.line > 1);

    // A missing file: reported at alignment.file in the config.
    std::fs::write(
        &cfg,
        "[site]\nlatitude_deg = 39.1\n[alignment]\nfile = \"nope.toml\"\nstation = \"hall-a\"\n",
    )
    .unwrap();
    let e = load(&cfg).unwrap_err();
    assert_eq!(
        (e[0].location.line, e[0].field.as_str()),
        (4, "alignment.file"),
        "{e:?}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn alignment_file_errors_have_lines() {
    let mut af = sample_alignment();
    af.stations[1].name = "hall-a".into();
    let text = af.to_toml_string();
    let e = AlignmentFile::parse(&text, Path::new("A.toml")).unwrap_err();
    assert_eq!(e.len(), 1, "{e:?}");
    assert_eq!(e[0].field, "stations[1].name");
    let line = text
        .lines()
        .enumerate()
        .filter(|(_, l)| l.starts_with("name = \"hall-a\""))
        .nth(1)
        .unwrap()
        .0
        + 1;
    assert_eq!(e[0].location.line, line);
    assert!(
        e[0].to_string().starts_with(&format!(
            "A.toml:{line}:8: stations[1].name: station \"hall-a\" appears"
        )),
        "{}",
        e[0]
    );
    let af = sample_alignment();
    // An unknown key inside the second station.
    let text = af.to_toml_string() + "colour = \"red\"\n";
    let e = AlignmentFile::parse(&text, Path::new("A.toml")).unwrap_err();
    assert_eq!(e[0].field, "stations[1].colour", "{e:?}");
    assert_eq!(e[0].location.line, text.lines().count());
}

#[test]
fn engine_config_converts_to_si() {
    let text = format!(
        "{MINIMAL}[fusion]\nmax_dead_reckoning_s = 2.5\nlever_arm_m = [0.1, 0.2, 0.3]\n\
             tracker_noise_um = 20\ntracker_noise_um_per_m = 4\naccel_noise_ug_per_rthz = 50\nattitude_noise_deg = 0.02\n\
             accel_bias_mg = 2\naccel_bias_walk_ug_per_rts = 30\ntilt_wander_deg = 0.05\ntilt_wander_time_s = 120\n\
             initial_velocity_sigma_mps = 3\ngate_sigma = 6\nreject_reset_s = 0.25\n[tracker]\ntimeout_ms = 40\n"
    );
    let c = parse(&text, p()).unwrap();
    let e = c.engine_config();
    assert_eq!(e.earth, Earth::new(39.1f64.to_radians(), 0.0, None));
    assert!((e.c_g_n - Matrix3::identity()).amax() < 1e-15);
    assert_eq!(e.lever_arm_b, Vector3::new(0.1, 0.2, 0.3));
    assert_eq!(e.tracker_timeout_ns, 40_000_000);
    assert_eq!(e.max_dead_reckoning_ns, 2_500_000_000);
    assert_eq!(e.reject_reset_ns, 250_000_000);
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-15 * b.abs().max(1e-300);
    assert!(close(e.tracker_noise_m, 20e-6) && close(e.tracker_noise_per_m, 4e-6));
    assert_eq!(e.gate, 6.0);
    let n = e.noise;
    assert!(
        close(n.accel_density, 50e-6 * 9.80665),
        "{}",
        n.accel_density
    );
    assert!(close(n.attitude_white, 0.02f64.to_radians()));
    assert!(close(n.bias_initial, 2e-3 * 9.80665));
    assert!(close(n.bias_walk, 30e-6 * 9.80665));
    assert!(close(n.tilt_sigma, 0.05f64.to_radians()));
    assert_eq!((n.tilt_time, n.velocity_initial), (120.0, 3.0));
    // A gravity override reaches the Earth model.
    let c = parse(
        &MINIMAL.replace(
            "latitude_deg = 39.1",
            "latitude_deg = 39.1\ngravity_mps2 = 9.8",
        ),
        p(),
    )
    .unwrap();
    assert_eq!(c.engine_config().earth.gravity, 9.8);
}

#[test]
fn networks_and_mountings() {
    let n: IpNetwork = "192.168.1.77/24".parse().unwrap();
    assert_eq!(n.to_string(), "192.168.1.0/24");
    assert!(n.contains("192.168.1.200".parse().unwrap()));
    assert!(!n.contains("192.168.2.1".parse().unwrap()));
    assert!(n.contains("::ffff:192.168.1.9".parse().unwrap()));
    assert!(
        "0.0.0.0/0"
            .parse::<IpNetwork>()
            .unwrap()
            .contains("8.8.8.8".parse().unwrap())
    );
    assert!(
        "fd00::/8"
            .parse::<IpNetwork>()
            .unwrap()
            .contains("fd12::1".parse().unwrap())
    );
    for bad in ["10.0.0.0/33", "10.0.0/8", "x", "::/129", "1.2.3.4/"] {
        assert!(bad.parse::<IpNetwork>().is_err(), "{bad}");
    }
    assert_eq!(parse_mounting("flu").unwrap(), Mounting::Flu);
    let m = parse_mounting("[[0, 1, 0], [1, 0, 0], [0, 0, -1]]").unwrap();
    assert_eq!(m.c_s_b(), Mounting::Frd.c_s_b());
    assert!(parse_mounting("[[1, 1, 0], [1, 0, 0], [0, 0, -1]]").is_err());
    assert!(parse_mounting("down").is_err());
    // Every preset is a proper rotation; flu maps device forward (x) to b's y.
    for (_, m) in Mounting::PRESETS {
        let c = m.c_s_b();
        assert!(orthonormality_error(&c) == 0.0 && c.determinant() == 1.0);
    }
    assert_eq!(Mounting::Flu.c_s_b() * Vector3::x(), Vector3::y());
    assert_eq!(Mounting::Frd.c_s_b() * Vector3::z(), -Vector3::z());
    let c = parse(
        &format!(
            "{MINIMAL}[ahrs]\nprotocol = \"vectornav\"\nmounting = [[1,0,0],[0,1,0],[0,0,1]]\n"
        ),
        p(),
    )
    .unwrap();
    assert_eq!(c.ahrs.c_s_b(), Matrix3::identity());
    let c = parse(&format!("{MINIMAL}[ahrs]\nprotocol = \"vectornav\"\n"), p()).unwrap();
    assert_eq!(c.ahrs.mounting(), Mounting::Frd);
}

// [mqtt]
const MQTT: &str =
    "[mqtt]\nmanufacturer = \"acme\"\nserial_number = \"agv-0001\"\nmap_id = \"hall-a\"\n";

#[test]
fn mqtt_is_off_by_default_and_takes_its_documented_defaults() {
    assert_eq!(parse(MINIMAL, p()).unwrap().mqtt, None);
    let m = parse(&format!("{MINIMAL}{MQTT}"), p())
        .unwrap()
        .mqtt
        .unwrap();
    assert_eq!((m.broker_host.as_str(), m.broker_port), ("127.0.0.1", 1883));
    assert_eq!(m.client_id, "trackfuse-agv-0001");
    assert_eq!(
        (
            m.interface_name.as_str(),
            m.manufacturer.as_str(),
            m.serial_number.as_str(),
            m.map_id.as_str()
        ),
        ("uagv", "acme", "agv-0001", "hall-a")
    );
    assert_eq!(m.version, trackfuse_protocol::vda5050::Version::V2_1);
    assert_eq!(m.rate_hz, 10.0);
    assert_eq!(
        m.map_transform,
        trackfuse_protocol::vda5050::MapTransform::default()
    );
    assert_eq!((m.username, m.password_file, m.tls_ca), (None, None, None));
}

#[test]
fn mqtt_keys_parse() {
    let c = parse(
            &format!(
                "{MINIMAL}{MQTT}broker = \"[::1]:1884\"\nclient_id = \"x\"\nversion = \"3.0.0\"\nrate_hz = 25\nmap_transform = [1.5, -2.0, 90.0]\ninterface_name = \"fleet\"\n"
            ),
            p(),
        )
        .unwrap();
    let m = c.mqtt.unwrap();
    assert_eq!((m.broker_host.as_str(), m.broker_port), ("::1", 1884));
    assert_eq!(
        (m.client_id.as_str(), m.interface_name.as_str()),
        ("x", "fleet")
    );
    assert_eq!(m.version, trackfuse_protocol::vda5050::Version::V3_0);
    assert_eq!(m.rate_hz, 25.0);
    assert_eq!((m.map_transform.x_m, m.map_transform.y_m), (1.5, -2.0));
    assert!((m.map_transform.theta_rad - std::f64::consts::FRAC_PI_2).abs() < 1e-15);
    assert_eq!(
        parse_broker("broker.local", 8883),
        Ok(("broker.local".to_string(), 8883))
    );
    assert_eq!(
        parse_broker("10.0.0.1:1", 1883),
        Ok(("10.0.0.1".to_string(), 1))
    );
    for bad in [
        "", ":1883", "a:0", "a:b", "::1:1883", "[::1", "[x]:1", "a b:1",
    ] {
        assert!(parse_broker(bad, 1883).is_err(), "{bad:?}");
    }
}

#[test]
fn mqtt_errors_name_the_key_line_and_column() {
    // Required keys, reported at the [mqtt] header (line 6).
    let e = errors(&format!("{MINIMAL}[mqtt]\n"));
    let got: Vec<_> = e
        .iter()
        .map(|e| (e.field.as_str(), e.location.line, e.location.column))
        .collect();
    assert_eq!(
        got,
        [
            ("mqtt.manufacturer", 6, 1),
            ("mqtt.serial_number", 6, 1),
            ("mqtt.map_id", 6, 1)
        ],
        "{e:#?}"
    );
    // Bad values, each at its own line.
    let e = errors(&format!(
        "{MINIMAL}{MQTT}broker = \"host:99999\"\nversion = \"2.0\"\nrate_hz = 0\nmap_transform = [1.0, 2.0]\ninterface_name = \"a/b\"\n"
    ));
    let got: Vec<_> = e
        .iter()
        .map(|e| (e.field.as_str(), e.location.line, e.location.column))
        .collect();
    assert_eq!(
        got,
        [
            ("mqtt.broker", 10, 10),
            ("mqtt.version", 11, 11),
            ("mqtt.rate_hz", 12, 11),
            ("mqtt.map_transform", 13, 17),
            ("mqtt.interface_name", 14, 18),
        ],
        "{e:#?}"
    );
    assert!(e[1].message.contains("\"2.1\""), "{}", e[1]);
    let e = one_error(&format!(
        "{MINIMAL}[mqtt]\nmanufacturer = \"acme\"\nserial_number = \"agv 1\"\nmap_id = \"m\"\n"
    ));
    assert_eq!(
        (e.field.as_str(), e.location.line),
        ("mqtt.serial_number", 8),
        "{e}"
    );
    let e = one_error(&format!("{MINIMAL}{MQTT}port = 1883\n"));
    assert_eq!(e.location.line, 10, "unknown keys are errors: {e}");
    let e = one_error(&format!(
        "{MINIMAL}{MQTT}tls_ca = \"/nonexistent/ca.pem\"\n"
    ));
    assert_eq!(e.field, "mqtt.tls_ca", "{e}");
    assert!(e.message.contains("/nonexistent/ca.pem"), "{e}");
}

#[test]
fn mqtt_refuses_a_password_file_others_can_read() {
    use std::os::unix::fs::PermissionsExt as _;
    let dir = scratch_dir("mqtt-password");
    let pw = dir.join("mqtt.password");
    std::fs::write(&pw, "secret\n").unwrap();
    let config = dir.join("trackfuse.toml");
    // Relative to the config file's directory.
    let text = format!("{MINIMAL}{MQTT}username = \"agv\"\npassword_file = \"mqtt.password\"\n");
    for mode in [0o644, 0o640, 0o604] {
        std::fs::set_permissions(&pw, std::fs::Permissions::from_mode(mode)).unwrap();
        let e = parse(&text, &config).expect_err("readable by others");
        assert_eq!(e.len(), 1, "{e:#?}");
        assert_eq!(
            (
                e[0].field.as_str(),
                e[0].location.line,
                e[0].location.column
            ),
            ("mqtt.password_file", 11, 17)
        );
        assert!(
            e[0].message.contains(&format!("{mode:04o}")) && e[0].message.contains("chmod 600"),
            "{}",
            e[0]
        );
    }
    std::fs::set_permissions(&pw, std::fs::Permissions::from_mode(0o600)).unwrap();
    let m = parse(&text, &config).unwrap().mqtt.unwrap();
    assert_eq!(m.password_file.as_deref(), Some(pw.as_path()));
    assert_eq!(m.username.as_deref(), Some("agv"));
    // A password needs a username; a certificate needs its key and TLS.
    let e = one_error(&format!(
        "{MINIMAL}{MQTT}password_file = \"{}\"\n",
        pw.display()
    ));
    assert_eq!(e.field, "mqtt.password_file", "{e}");
    let e = errors(&format!("{MINIMAL}{MQTT}tls_cert = \"{}\"\n", pw.display()));
    let fields: Vec<_> = e.iter().map(|e| e.field.as_str()).collect();
    assert_eq!(fields, ["mqtt.tls_cert", "mqtt.tls_ca"], "{e:#?}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A valid config (every section, `[mqtt]` with its required keys)
/// with `key = value` set; and the line it is on.
fn config_with(key: &str, value: &str) -> (String, usize) {
    let (section, name) = key.split_once('.').unwrap();
    let mut sections: Vec<(&str, Vec<String>)> = vec![
        ("site", vec!["latitude_deg = 39.1".into()]),
        (
            "alignment",
            vec!["c_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]".into()],
        ),
        ("fusion", vec![]),
        ("tracker", vec![]),
        ("ahrs", vec![]),
        ("output", vec![]),
        ("simulator", vec![]),
        (
            "mqtt",
            vec![
                "manufacturer = \"acme\"".into(),
                "serial_number = \"agv-1\"".into(),
                "map_id = \"hall-a\"".into(),
            ],
        ),
    ];
    let keys = &mut sections.iter_mut().find(|(s, _)| *s == section).unwrap().1;
    keys.retain(|k| !k.starts_with(&format!("{name} =")));
    keys.push(format!("{name} = {value}"));
    let mut text = String::new();
    let mut line = 0;
    for (s, keys) in &sections {
        text.push_str(&format!("[{s}]\n"));
        for k in keys {
            text.push_str(k);
            text.push('\n');
            if *k == format!("{name} = {value}") && *s == section {
                line = text.lines().count();
            }
        }
    }
    (text, line)
}

/// The value of `range` as TOML text: arrays for the array keys (the
/// other components valid), integers for the integer keys.
fn value_text(range: &KeyRange, x: f64) -> String {
    let number = if x.is_nan() {
        "nan".to_string()
    } else if x.is_infinite() {
        if x > 0.0 { "inf" } else { "-inf" }.to_string()
    } else if range.what == "an integer" || range.key == "ahrs.baud" {
        format!("{}", x as i64)
    } else {
        format!("{x:?}")
    };
    if range == &ranges::FUSION_LEVER_ARM_M || range == &ranges::MQTT_MAP_TRANSFORM_XY {
        format!("[{number}, 0.0, 0.0]")
    } else if range == &ranges::MQTT_MAP_TRANSFORM_THETA {
        format!("[0.0, 0.0, {number}]")
    } else {
        number
    }
}

/// Each range is enforced where it says: both ends accepted (or, open,
/// just inside), just outside and the absurd values refused with the
/// key, its line and the range in the message.
#[test]
fn every_range_is_enforced_at_its_ends() {
    let mut checked = 0;
    for r in ranges::ALL {
        let b = r.bounds;
        let integer = r.what == "an integer" || r.key == "ahrs.baud";
        let step = if integer {
            1.0
        } else {
            (b.max - b.min).min(1.0).max(b.min.abs()) * 1e-6
        };
        let max = if b.max.is_finite() { b.max } else { 1e15 };
        let inside = if b.open {
            vec![b.min + step, max - step]
        } else {
            vec![b.min, max]
        };
        let mut outside = vec![f64::NAN, f64::INFINITY, f64::NEG_INFINITY, -1e300];
        if b.open {
            outside.extend([b.min, b.max]);
        } else {
            outside.push(b.min - step.max(b.min.abs() * 1e-9));
        }
        if b.max.is_finite() {
            outside.extend([b.max + step.max(b.max.abs() * 1e-9), 1e300]);
        }
        for x in inside {
            let (text, _) = config_with(r.key, &value_text(r, x));
            if let Err(e) = parse(&text, p()) {
                panic!("{} = {x:?} refused: {e:?}\n{text}", r.key);
            }
            checked += 1;
        }
        for x in outside {
            if integer && !x.is_finite() {
                continue; // not an integer: a type error, tested elsewhere
            }
            if integer && x.abs() > 9e18 {
                continue;
            }
            let (text, line) = config_with(r.key, &value_text(r, x));
            let e = errors(&text);
            assert_eq!(e.len(), 1, "{} = {x:?}: {e:#?}", r.key);
            assert_eq!(
                (e[0].field.as_str(), e[0].location.line),
                (r.key, line),
                "{} = {x:?}: {}",
                r.key,
                e[0]
            );
            assert!(
                e[0].message.contains(&b.interval()),
                "{} = {x:?}: {}",
                r.key,
                e[0]
            );
            checked += 1;
        }
    }
    println!("{checked} edge values over {} keys", ranges::ALL.len());
    assert!(checked > 150, "{checked}");
}

/// The numeric keys `config/trackfuse.toml` shows (set or commented
/// out), with the text of the comment block above each and its own
/// line: `(key, text)`.
fn annotated_numeric_keys() -> Vec<(String, String)> {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("config/trackfuse.toml");
    let text = std::fs::read_to_string(path).unwrap();
    let mut out = Vec::new();
    let mut section = String::new();
    let mut comments = String::new();
    for line in text.lines() {
        let bare = line.trim_start_matches('#').trim();
        if bare.starts_with('[') && bare.ends_with(']') && !bare.contains('=') {
            section = bare.trim_matches(['[', ']']).to_string();
            comments.clear();
            continue;
        }
        if let Some((k, v)) = bare.split_once(" = ") {
            let k = k.trim();
            // A number, or an array of numbers (not an empty one).
            let numeric = v
                .trim_start_matches(|c: char| c == '[' || c.is_whitespace())
                .starts_with(|c: char| c.is_ascii_digit() || c == '-' || c == '.')
                && !v.contains('"');
            if numeric && k.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
                out.push((format!("{section}.{k}"), format!("{comments}\n{line}")));
            }
            comments.clear();
        } else if line.starts_with('#') {
            comments.push_str(line);
            comments.push('\n');
        } else {
            comments.clear();
        }
    }
    out
}

/// Every numeric key has a range, written next to the key in
/// `config/trackfuse.toml` and in its docs table: a key added without
/// one fails here, naming it.
#[test]
fn every_numeric_key_has_its_range_documented() {
    // Checked as rotations, not ranges.
    const ROTATIONS: [&str; 2] = ["alignment.c_g_n", "ahrs.mounting"];
    let annotated = annotated_numeric_keys();
    for (key, _) in &annotated {
        if ROTATIONS.contains(&key.as_str()) {
            continue;
        }
        assert!(
            ranges::ALL.iter().any(|r| r.key == key),
            "{key} is a numeric key of config/trackfuse.toml without a range in config::ranges::ALL"
        );
    }
    let docs = |name: &str| {
        std::fs::read_to_string(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("docs")
                .join(name),
        )
        .unwrap()
    };
    for r in ranges::ALL {
        let interval = r.bounds.interval();
        let (_, around) = annotated
            .iter()
            .find(|(k, _)| k == r.key)
            .unwrap_or_else(|| panic!("{} is not in config/trackfuse.toml", r.key));
        assert!(
            around.contains(&interval),
            "config/trackfuse.toml does not give {} its range {interval}:\n{around}",
            r.key
        );
        let (section, name) = r.key.split_once('.').unwrap();
        let file = match section {
            "site" | "fusion" => "fusion.md",
            "output" => "udp-output.md",
            "mqtt" => "mqtt.md",
            _ => "daemon.md",
        };
        let text = docs(file);
        let row = text
            .lines()
            .find(|l| l.starts_with(&format!("| `{name}`")))
            .unwrap_or_else(|| panic!("docs/{file} has no table row for {}", r.key));
        assert!(
            row.contains(&interval),
            "docs/{file} does not give {} its range {interval}: {row}",
            r.key
        );
    }
}

#[test]
fn messages_say_the_range() {
    let e = one_error(&format!("{MINIMAL}[simulator]\nseed = -1\n"));
    assert_eq!(
        e.message,
        "-1 is out of range; expected an integer, at least 0"
    );
    let e = one_error(&format!("{MINIMAL}[output]\nrate_hz = 1e-300\n"));
    assert_eq!(
        e.to_string(),
        "test.toml:7:11: output.rate_hz: 1e-300 is out of range; expected a rate in [0.1, 10000] Hz"
    );
}

#[test]
fn conversions_are_checked() {
    assert_eq!(nanos_from_secs(1.5), Some(1_500_000_000));
    assert_eq!(nanos_from_ms(50.0), Some(50_000_000));
    assert_eq!(nanos_from_secs(9.3e9), None);
    assert_eq!(nanos_from_secs(f64::NAN), None);
    assert_eq!(nanos_from_ms(-1e300), None);
    assert_eq!(
        period_of_rate(100.0),
        Some(std::time::Duration::from_millis(10))
    );
    for bad in [0.0, -1.0, 1e-300, f64::INFINITY, f64::NAN, 1e300] {
        assert_eq!(period_of_rate(bad), None, "{bad}");
    }
    // Every range's ends convert (the daemon's plan relies on it).
    for r in [
        ranges::OUTPUT_RATE_HZ,
        ranges::MQTT_RATE_HZ,
        ranges::SIMULATOR_AHRS_RATE_HZ,
    ] {
        assert!(period_of_rate(r.bounds.min).is_some() && period_of_rate(r.bounds.max).is_some());
    }
    for r in [
        ranges::FUSION_MAX_DEAD_RECKONING_S,
        ranges::FUSION_REJECT_RESET_S,
        ranges::OUTPUT_LEASE_S,
    ] {
        assert!(nanos_from_secs(r.bounds.max).is_some());
    }
    // A config built in code, past any range: refused, not saturated.
    let mut c = parse(MINIMAL, p()).unwrap();
    c.fusion.max_dead_reckoning_s = 1e300;
    let e = c.try_engine_config().unwrap_err();
    assert!(e.contains("fusion.max_dead_reckoning_s"), "{e}");
    assert_eq!(c.engine_config().max_dead_reckoning_ns, i64::MAX);
}
