//! `trackfuse decode` (`docs/trackfuse.1.md`, `docs/protocols.md`) run as the real
//! binary: captures in, A.csv rows out, the summary line on stderr, exit 0
//! whenever the input could be read.

mod support;

use std::io::Write;
use std::process::{Command, Output, Stdio};

use support::vectors::vectors;
use trackfuse::files::AhrsReader;
use trackfuse_core::conventions::Euler;
use trackfuse_core::mounting::Mounting;
use trackfuse_core::samples::AhrsSample;
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::witmotion::WitAdapter;

/// Runs `trackfuse decode ARGS` with `stdin` piped in.
fn decode(args: &[&str], stdin: &[u8]) -> Output {
    let mut child = Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .arg("decode")
        .args(args)
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut input = child.stdin.take().unwrap();
    let bytes = stdin.to_vec();
    let feeder = std::thread::spawn(move || {
        let _ = input.write_all(&bytes);
    });
    let out = child.wait_with_output().unwrap();
    feeder.join().unwrap();
    out
}

fn rows(out: &Output) -> Vec<AhrsSample> {
    let text = String::from_utf8(out.stdout.clone()).unwrap();
    AhrsReader::new(std::io::Cursor::new(text), std::path::Path::new("stdout"))
        .collect::<Result<Vec<_>, _>>()
        .unwrap_or_else(|e| panic!("decode's output is not A.csv: {e}"))
}

fn last_stderr_line(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr)
        .lines()
        .last()
        .unwrap_or("")
        .to_string()
}

#[test]
fn text_lines_become_rows_with_the_device_time() {
    let out = decode(
        &["--protocol", "text"],
        b"# a comment\n12.5,10,1,-2,0.1,0.2,9.8\ngarbage\n12.51,11,1,-2,0.1,0.2,9.8*00\n12.52,12,1,-2,0.1,0.2,9.8",
    );
    assert_eq!(out.status.code(), Some(0));
    let r = rows(&out);
    assert_eq!(
        r.len(),
        2,
        "the unterminated last line is decoded at the end"
    );
    assert_eq!(r[0].t, Timestamp(12_500_000_000));
    assert_eq!(r[1].t, Timestamp(12_520_000_000));
    assert!((r[1].attitude.heading.to_degrees() - 12.0).abs() < 1e-9);
    assert_eq!(
        last_stderr_line(&out),
        "decoded 2 samples, 2 bad frames, 1 skipped frames"
    );
}

#[test]
fn witmotion_bursts_become_rows_at_the_sample_rate() {
    // Three samples encoded by the simulated device's encoder from known
    // attitudes, with a damaged packet before the second.
    let adapter = WitAdapter::new(Mounting::Rfu.c_s_b());
    let mut bytes = Vec::new();
    let truth: Vec<AhrsSample> = (0..3)
        .map(|i| AhrsSample {
            t: Timestamp(0),
            attitude: Euler {
                heading: (30.0 + 10.0 * f64::from(i)).to_radians(),
                pitch: 2f64.to_radians(),
                roll: (-3f64).to_radians(),
            },
            f_b: nalgebra::Vector3::new(0.3, -0.2, 9.7),
        })
        .collect();
    for (i, s) in truth.iter().enumerate() {
        let mut out = [0u8; 33];
        let n = adapter.encode(s, true, &mut out);
        if i == 1 {
            let mut bad = out;
            bad[5] ^= 0x40;
            bytes.extend_from_slice(&bad[..11]);
        }
        bytes.extend_from_slice(&out[..n]);
    }
    let out = decode(&["--protocol", "witmotion", "--rate-hz", "200"], &bytes);
    assert_eq!(out.status.code(), Some(0));
    let r = rows(&out);
    assert_eq!(r.len(), 3, "{}", String::from_utf8_lossy(&out.stdout));
    for (i, (got, want)) in r.iter().zip(&truth).enumerate() {
        assert_eq!(got.t, Timestamp(i as i64 * 5_000_000), "index / rate");
        let e = (got.attitude.c_b_g() - want.attitude.c_b_g()).norm();
        assert!(e < 2e-4, "sample {i}: attitude off by {e}");
        assert!(
            (got.f_b - want.f_b).norm() < 0.01,
            "sample {i}: {:?}",
            got.f_b
        );
    }
    let summary = last_stderr_line(&out);
    assert!(
        summary.starts_with("decoded 3 samples, 1 bad frames"),
        "{summary}"
    );
}

#[test]
fn the_mounting_option_turns_the_axes() {
    // The same packets decoded as from a device mounted rfu and flu.
    let angle = vectors("witmotion")
        .into_iter()
        .filter(|v| v.name == "accel" || v.name == "angle")
        .flat_map(|v| v.bytes)
        .collect::<Vec<u8>>();
    let rfu = rows(&decode(&["--protocol", "witmotion"], &angle));
    let flu = rows(&decode(
        &["--protocol", "witmotion", "--mounting", "flu"],
        &angle,
    ));
    let matrix = rows(&decode(
        &[
            "--protocol",
            "witmotion",
            "--mounting",
            "[[0, -1, 0], [1, 0, 0], [0, 0, 1]]",
        ],
        &angle,
    ));
    assert_eq!((rfu.len(), flu.len()), (1, 1));
    assert_eq!(flu, matrix, "the preset and its matrix agree");
    // C_b^g = C_s^g (C_s^b)^T and f^b = C_s^b f^s, with rfu = identity.
    let c = Mounting::Flu.c_s_b();
    let e = (flu[0].attitude.c_b_g() - rfu[0].attitude.c_b_g() * c.transpose()).norm();
    assert!(e < 1e-6, "{e}");
    assert!((flu[0].f_b - c * rfu[0].f_b).norm() < 1e-6);
}

#[test]
fn bad_usage_exits_2_with_a_message() {
    let out = decode(&["--protocol", "nmea"], b"");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("expected one of text, xsens-mtdata2"));
    let out = decode(
        &["--protocol", "text", "--input", "/nonexistent/capture.bin"],
        b"",
    );
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/capture.bin: cannot open"));
    let out = decode(&["--protocol", "text", "--mounting", "sideways"], b"");
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("sideways"));
    let out = decode(&["--protocol", "text", "--rate-hz", "0"], b"");
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn garbage_is_counted_not_fatal() {
    let garbage: Vec<u8> = (0..20_000u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    for protocol in ["text", "witmotion"] {
        let out = decode(&["--protocol", protocol], &garbage);
        assert_eq!(out.status.code(), Some(0), "{protocol}");
        assert!(last_stderr_line(&out).starts_with("decoded "), "{protocol}");
    }
}

#[test]
fn the_xsens_recordings_decode_to_a_row_per_sample() {
    // einride/xsens-go's five recordings: 100 MTData2 frames each, some
    // without an attitude yet (the filter starting) or without an
    // acceleration, which are skipped frames.
    for (n, want) in [(1, 95), (2, 95), (3, 95), (4, 95), (5, 92)] {
        let path = support::vectors::data_dir().join(format!("xsens-go/testdata-{n}.output.bin"));
        let out = decode(
            &[
                "--protocol",
                "xsens-mtdata2",
                "--input",
                path.to_str().unwrap(),
            ],
            b"",
        );
        assert_eq!(out.status.code(), Some(0));
        let r = rows(&out);
        assert_eq!(r.len(), want, "testdata-{n}");
        assert_eq!(
            last_stderr_line(&out),
            format!(
                "decoded {want} samples, 0 bad frames, {} skipped frames",
                100 - want
            )
        );
        // SampleTimeFine: 100 Hz, 100 ticks of 100 us apart, never back.
        for w in r.windows(2) {
            let dt = w[1].t.0 - w[0].t.0;
            assert!(dt > 0 && dt % 10_000_000 == 0, "testdata-{n}: step {dt} ns");
        }
    }
}

/// A body trajectory with known attitudes, as every simulated device
/// encodes it, decodes back to itself through `decode` for every adapter
/// and mounting (the mapping to eq. 7, end to end through the binary).
#[test]
fn what_each_simulated_device_encodes_decodes_to_the_known_attitude() {
    use trackfuse_protocol::device::AhrsProtocol;
    use trackfuse_protocol::device::{AhrsEncoder, MAX_DEVICE_FRAME};
    let truth: Vec<AhrsSample> = (0..200)
        .map(|i| {
            let k = f64::from(i);
            AhrsSample {
                t: Timestamp(10_000_000_000 + i64::from(i) * 5_000_000),
                attitude: Euler {
                    heading: (k * 1.77).rem_euclid(360.0).to_radians(),
                    pitch: (40.0 * (k * 0.05).sin()).to_radians(),
                    roll: (120.0 * (k * 0.031).cos()).to_radians(),
                },
                f_b: nalgebra::Vector3::new(0.5 * (k * 0.1).sin(), -0.3, 9.8),
            }
        })
        .collect();
    let mut report = Vec::new();
    for protocol in AhrsProtocol::ALL {
        for mounting in [Mounting::Rfu, Mounting::Flu, Mounting::Frd] {
            let mut encoder = AhrsEncoder::new(protocol, mounting.c_s_b());
            let mut bytes = Vec::new();
            for s in &truth {
                let mut frame = [0u8; MAX_DEVICE_FRAME];
                let n = encoder.encode(s, &mut frame);
                assert!(n > 0, "{protocol:?}: nothing encoded");
                bytes.extend_from_slice(&frame[..n]);
            }
            let name = match mounting {
                Mounting::Rfu => "rfu",
                Mounting::Flu => "flu",
                _ => "frd",
            };
            let out = decode(
                &[
                    "--protocol",
                    protocol.as_str(),
                    "--mounting",
                    name,
                    "--rate-hz",
                    "200",
                ],
                &bytes,
            );
            assert_eq!(out.status.code(), Some(0));
            let got = rows(&out);
            assert_eq!(got.len(), truth.len(), "{protocol:?} {name}");
            let mut worst_att = 0f64;
            let mut worst_f = 0f64;
            for (g, w) in got.iter().zip(&truth) {
                worst_att = worst_att.max(trackfuse_core::conventions::rotation_angle_between(
                    &g.attitude.c_b_g(),
                    &w.attitude.c_b_g(),
                ));
                worst_f = worst_f.max((g.f_b - w.f_b).norm());
            }
            // The coarsest format: WIT's 16-bit angles (0.0055 deg) and
            // accelerations (4.8 mm/s^2).
            assert!(
                worst_att.to_degrees() < 0.02,
                "{protocol:?} {name}: {worst_att}"
            );
            assert!(worst_f < 0.01, "{protocol:?} {name}: {worst_f}");
            report.push(format!(
                "{} {name}: attitude {:.2e} deg, force {:.1e} m/s^2",
                protocol.as_str(),
                worst_att.to_degrees(),
                worst_f
            ));
        }
    }
    println!("{}", report.join("\n"));
}

#[test]
fn an_emscon_capture_becomes_tracker_rows() {
    let mut capture = Vec::new();
    for v in vectors("emscon-tpi") {
        capture.extend_from_slice(&v.bytes);
    }
    let out = decode(&["--protocol", "emscon"], &capture);
    assert_eq!(out.status.code(), Some(0));
    let text = String::from_utf8(out.stdout.clone()).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    // The header, the AllOK point of the 2-point result (the second has a
    // SpeedWarning), then the error packet as a beam break.
    assert_eq!(lines[0], "t_s,x_mm,y_mm,z_mm,status");
    assert_eq!(lines[1], "10.5,1234.5000,-2500.0000,750.0000,ok");
    assert_eq!(lines[2], "10.500001,,,,lost");
    assert_eq!(lines.len(), 3);
    assert_eq!(
        last_stderr_line(&out),
        "decoded 2 samples, 0 bad frames, 1 skipped frames"
    );
}

#[test]
fn a_capture_decodes_read_by_read_and_restarts_where_the_device_went() {
    // Two lines, the second split over two reads, then a line cut by the
    // device going away, and one after it came back.
    let capture = "# trackfuse capture 1\n# source ahrs\n# protocol text\n# a test\n\
        10.0 open\n\
        10.1 data 31 2e 30 2c 31 30 2c 31 2c 2d 32 2c 30 2e 31 2c 30 2e 32 2c 39 2e 38 0a\n\
        10.2 data 31 2e 31 2c 31 31 2c 31\n\
        10.3 data 2c 2d 32 2c 30 2e 31 2c 30 2e 32 2c 39 2e 38 0a 31 2e 32 2c 31\n\
        10.4 close\n\
        11.0 open\n\
        11.1 data 32 2c 31 32 2c 31 2c 2d 32 2c 30 2e 31 2c 30 2e 32 2c 39 2e 38 0a\n";
    let out = decode(&["--protocol", "text"], capture.as_bytes());
    assert_eq!(out.status.code(), Some(0), "{out:?}");
    let r = rows(&out);
    // "1.0,...", "1.1,...", then "1.2,1" is dropped at the close, and
    // "2,12,..." after the reopen is a line of its own.
    let times: Vec<f64> = r.iter().map(|s| s.t.as_secs_f64()).collect();
    assert_eq!(times, [1.0, 1.1, 2.0]);
    assert_eq!(r[2].attitude.heading.to_degrees().round(), 12.0);
    assert_eq!(
        last_stderr_line(&out),
        "decoded 3 samples, 0 bad frames, 0 skipped frames"
    );
}

#[test]
fn a_capture_of_another_protocol_or_a_damaged_one_is_refused() {
    let capture =
        "# trackfuse capture 1\n# source ahrs\n# protocol xsens-mtdata2\n1.0 data fa ff\n";
    let out = decode(&["--protocol", "text"], capture.as_bytes());
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr)
            .contains("stdin: a capture of the xsens-mtdata2 protocol (ahrs), not text"),
        "{out:?}"
    );
    let damaged =
        "# trackfuse capture 1\n# source ahrs\n# protocol text\n1.0 data 0a\n2.0 data zz\n";
    let out = decode(&["--protocol", "text"], damaged.as_bytes());
    assert_eq!(out.status.code(), Some(2));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("stdin:5:10: data: \"zz\" is not a hex byte"),
        "{out:?}"
    );
}
