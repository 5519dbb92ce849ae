//! Bad offline input and configs that must not run, tried as an attacker
//! and a careless operator would, on the real binary (issue 13, "every
//! accepted config runs"): each case is an exit 2 with the file, line and
//! field (or a count, where asked for), never an abort, never memory
//! without bound, never an input destroyed, never a raw control character
//! on the terminal. The daemon case reloads a running daemon to edge and
//! refused configs over SIGHUP and checks that it keeps sending.
//!
//! Bounded: every run has a time limit, the memory-hungry ones a 100 MB
//! address-space limit (`ulimit -v`); the streams of hundreds of MB are
//! generated into a pipe, not written to disk. Each test prints how many
//! cases it tried (`--nocapture`).

mod support;

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use support::daemon::{Daemon, collect, loopback_listen};
use support::scratch;
use trackfuse_core::fused::Mode;

const LIMIT: Duration = Duration::from_secs(20);

/// The address space a run may take, KiB: replay of the shipped demo
/// needs under 60 MB; an input read whole would need far more.
const MEMORY_KIB: u64 = 100_000;

/// What a run gets on stdin.
enum Stdin {
    Null,
    Bytes(Vec<u8>),
    /// `head`, then `len` bytes of `fill`, written in 64 KiB chunks as the
    /// reader takes them (the writer stops when the reader goes away).
    Stream {
        head: Vec<u8>,
        fill: u8,
        len: usize,
    },
}

struct Out {
    status: ExitStatus,
    stdout: String,
    stderr: String,
    elapsed: Duration,
}

impl Out {
    fn code(&self) -> Option<i32> {
        self.status.code()
    }
}

fn bin() -> &'static str {
    env!("CARGO_BIN_EXE_trackfuse")
}

fn reader(mut r: impl Read + Send + 'static) -> std::thread::JoinHandle<Vec<u8>> {
    std::thread::spawn(move || {
        let mut buf = Vec::new();
        let _ = r.read_to_end(&mut buf);
        buf
    })
}

fn wait_bounded(child: &mut Child) -> (ExitStatus, Duration) {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return (status, start.elapsed());
        }
        if start.elapsed() > LIMIT {
            let _ = child.kill();
            let _ = child.wait();
            panic!("still running after {LIMIT:?}; killed");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}

/// Runs `trackfuse ARGS` within [`MEMORY_KIB`] of address space and
/// [`LIMIT`] of time.
fn run(args: &[&str], stdin: Stdin) -> Out {
    let mut cmd = Command::new("sh");
    cmd.arg("-c")
        .arg(format!("ulimit -v {MEMORY_KIB} && exec \"$0\" \"$@\""))
        .arg(bin())
        .args(args)
        .stdin(match stdin {
            Stdin::Null => Stdio::null(),
            _ => Stdio::piped(),
        })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = cmd.spawn().unwrap();
    let feeder = child.stdin.take().map(|mut input| {
        std::thread::spawn(move || match stdin {
            Stdin::Null => {}
            Stdin::Bytes(b) => {
                let _ = input.write_all(&b);
            }
            Stdin::Stream { head, fill, len } => {
                if input.write_all(&head).is_err() {
                    return;
                }
                let chunk = vec![fill; 1 << 16];
                let mut left = len;
                while left > 0 {
                    let n = left.min(chunk.len());
                    if input.write_all(&chunk[..n]).is_err() {
                        return;
                    }
                    left -= n;
                }
            }
        })
    });
    let out = reader(child.stdout.take().unwrap());
    let err = reader(child.stderr.take().unwrap());
    let (status, elapsed) = wait_bounded(&mut child);
    if let Some(f) = feeder {
        f.join().unwrap();
    }
    let o = Out {
        status,
        stdout: String::from_utf8_lossy(&out.join().unwrap()).into_owned(),
        stderr: String::from_utf8_lossy(&err.join().unwrap()).into_owned(),
        elapsed,
    };
    eprintln!(
        "trackfuse {args:?}: {:?} in {:.0} ms\n{}",
        o.status,
        o.elapsed.as_secs_f64() * 1e3,
        o.stderr.lines().take(6).collect::<Vec<_>>().join("\n")
    );
    o
}

fn demo(file: &str) -> String {
    format!("{}/tests/data/demo/{file}", env!("CARGO_MANIFEST_DIR"))
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Asserts an exit 2 whose stderr contains every one of `needles`.
fn assert_refused(o: &Out, needles: &[&str]) {
    assert_eq!(o.code(), Some(2), "{}", o.stderr);
    for n in needles {
        assert!(o.stderr.contains(n), "no {n:?} in:\n{}", o.stderr);
    }
    assert!(!o.stderr.contains("panicked"), "{}", o.stderr);
}

const MINIMAL: &str = "[site]\nlatitude_deg = 39.1\n\n[alignment]\nc_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n";

// ---------------------------------------------------------------------------
// 1. One range per key: check-config and run refuse the same, with a line.
// ---------------------------------------------------------------------------

#[test]
fn configs_that_would_abort_the_daemon_are_refused_by_check_config_and_run() {
    let dir = scratch("adv-config");
    let cases: &[(&str, &str)] = &[
        ("[output]\nrate_hz = 1e-300\n", "output.rate_hz"),
        ("[output]\nrate_hz = 1e300\n", "output.rate_hz"),
        ("[output]\nlease_s = 1e-300\n", "output.lease_s"),
        ("[output]\nlease_s = 1e300\n", "output.lease_s"),
        (
            "[fusion]\ntracker_noise_um = 1e300\n",
            "fusion.tracker_noise_um",
        ),
        (
            "[fusion]\naccel_noise_ug_per_rthz = 1e300\n",
            "fusion.accel_noise_ug_per_rthz",
        ),
        (
            "[fusion]\nmax_dead_reckoning_s = 1e300\n",
            "fusion.max_dead_reckoning_s",
        ),
        (
            "[fusion]\nreject_reset_s = 1e-300\n",
            "fusion.reject_reset_s",
        ),
        (
            "[fusion]\nlever_arm_m = [1e300, 0, 0]\n",
            "fusion.lever_arm_m",
        ),
        ("[tracker]\ntimeout_ms = 1e300\n", "tracker.timeout_ms"),
        ("[tracker]\nlatency_ms = 1e300\n", "tracker.latency_ms"),
        ("[ahrs]\nlatency_ms = 1e19\n", "ahrs.latency_ms"),
        ("[ahrs]\nbaud = 4000000000\n", "ahrs.baud"),
        (
            "[mqtt]\nmanufacturer = \"a\"\nserial_number = \"b\"\nmap_id = \"c\"\nrate_hz = 1e-300\n",
            "mqtt.rate_hz",
        ),
    ];
    let mut tried = 0;
    for (extra, field) in cases {
        let text = format!("{MINIMAL}{extra}");
        let path = dir.join("c.toml");
        std::fs::write(&path, &text).unwrap();
        let line = text.lines().count();
        let checked = run(&["check-config", s(&path)], Stdin::Null);
        assert_refused(
            &checked,
            &[&format!("c.toml:{line}:"), field, "out of range; expected"],
        );
        // `run` refuses it the same way (before any socket is opened).
        let ran = run(&["run", "--config", s(&path)], Stdin::Null);
        assert_eq!(ran.code(), Some(2), "{}", ran.stderr);
        assert_eq!(
            ran.stderr.lines().next(),
            checked.stderr.lines().next(),
            "run and check-config disagree"
        );
        tried += 2;
    }
    println!("configs that would abort or never serve: {tried} cases, all exit 2 with their line");
}

// ---------------------------------------------------------------------------
// 2. Numeric flags of every subcommand: ranges, exit 2.
// ---------------------------------------------------------------------------

#[test]
#[allow(
    clippy::too_many_lines,
    reason = "a table of 20 out-of-range flags, each case on the lines rustfmt gives it, then a 5-line loop over them; a function returning the table would be as long itself"
)]
fn numeric_flags_out_of_range_exit_2_with_the_range() {
    let dir = scratch("adv-flags");
    let session = dir.join("s.csv");
    let cases: &[(&[&str], &str)] = &[
        (
            &["listen", "127.0.0.1:9", "--duration", "1e19"],
            "[0, 1000000000] s",
        ),
        (
            &["listen", "127.0.0.1:9", "--duration", "nan"],
            "[0, 1000000000] s",
        ),
        (
            &["listen", "127.0.0.1:9", "--duration", "inf"],
            "[0, 1000000000] s",
        ),
        (
            &["listen", "127.0.0.1:9", "--renew-s", "1e19"],
            "[0.01, 3600] s",
        ),
        (
            &["listen", "127.0.0.1:9", "--renew-s", "0"],
            "[0.01, 3600] s",
        ),
        (
            &["listen", "127.0.0.1:9", "--renew-s", "1e-300"],
            "[0.01, 3600] s",
        ),
        (&["listen", "127.0.0.1:9", "--count", "1e30"], "--count"),
        (&["listen", "127.0.0.1:9", "--count", "-5"], "'-5'"),
        (
            &["decode", "--protocol", "text", "--rate-hz", "1e-300"],
            "[0.1, 100000] Hz",
        ),
        (
            &["decode", "--protocol", "text", "--rate-hz", "1e300"],
            "[0.1, 100000] Hz",
        ),
        (
            &["decode", "--protocol", "text", "--rate-hz", "nan"],
            "[0.1, 100000] Hz",
        ),
        (
            &["decode", "--protocol", "text", "--gravity", "1e300"],
            "[0, 20] m/s^2",
        ),
        (
            &[
                "calibrate",
                "--input",
                "x.csv",
                "--output",
                "y.toml",
                "--rigid-tolerance-mm",
                "1e300",
            ],
            "[0.001, 100] mm",
        ),
        (
            &[
                "calibrate",
                "--input",
                "x.csv",
                "--output",
                "y.toml",
                "--outlier-sigma",
                "0",
            ],
            "[1, 1000]",
        ),
        (
            &["simulate", "--serve", "--ahrs-rate-hz", "1e9"],
            "[1, 2000] Hz",
        ),
        (
            &["simulate", "--serve", "--tracker-rate-hz", "0"],
            "[1, 2000] Hz",
        ),
        (
            &[
                "simulate-session",
                "--session",
                s(&session),
                "--stops",
                "1000000000000000000",
            ],
            "[3, 3600]",
        ),
        (
            &[
                "simulate-session",
                "--session",
                s(&session),
                "--poses",
                "18446744073709551615",
            ],
            "[0, 10000]",
        ),
        (
            &[
                "simulate-session",
                "--session",
                s(&session),
                "--step-deg",
                "0",
            ],
            "[0.01, 360] deg",
        ),
        (
            &[
                "simulate-session",
                "--session",
                s(&session),
                "--placement-tilt-deg",
                "1e300",
            ],
            "[0, 10] deg",
        ),
    ];
    for (args, needle) in cases {
        let o = run(args, Stdin::Null);
        assert_refused(&o, &[needle]);
        assert!(o.elapsed < Duration::from_secs(3), "{args:?}");
    }
    assert!(
        !session.exists(),
        "a refused simulate-session wrote its file"
    );
    // The ends themselves are accepted: listen at its longest duration
    // gives up on the missing daemon (exit 1), it does not abort.
    let o = run(
        &[
            "listen",
            "127.0.0.1:9",
            "--duration",
            "1000000000",
            "--renew-s",
            "3600",
        ],
        Stdin::Null,
    );
    assert_eq!(o.code(), Some(1), "{}", o.stderr);
    println!(
        "numeric flags: {} cases exit 2 with the range, 1 at the ends runs",
        cases.len()
    );
}

// ---------------------------------------------------------------------------
// 3. Bounded offline readers.
// ---------------------------------------------------------------------------

/// `head`, then 300 MB of `fill`.
fn stream_300mb(head: Vec<u8>, fill: u8) -> Stdin {
    Stdin::Stream {
        head,
        fill,
        len: 300_000_000,
    }
}

/// `trackfuse replay` of `ahrs` and `tracker` with `config` (and the
/// `extra` arguments) into `out`.
fn replay(
    config: &str,
    ahrs: &str,
    tracker: &str,
    extra: &[&str],
    out: &Path,
    stdin: Stdin,
) -> Out {
    let mut args = vec![
        "replay",
        "--config",
        config,
        "--ahrs",
        ahrs,
        "--tracker",
        tracker,
    ];
    args.extend_from_slice(extra);
    args.extend(["--output", s(out)]);
    run(&args, stdin)
}

#[test]
fn endless_and_huge_inputs_are_errors_not_memory() {
    let dir = scratch("adv-bounded");
    let config = demo("config.toml");
    let out = dir.join("out.csv");
    let header = b"t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z\n".to_vec();
    let line_300mb = stream_300mb(header.clone(), b'7');
    let mut tried = 0;

    // replay: /dev/zero as A.csv, as T.csv, as the truth; a 300 MB line.
    for (flag, needle) in [
        ("--ahrs", "/dev/zero:1:65537"),
        ("--tracker", "/dev/zero:1:65537"),
    ] {
        let (a, t) = match flag {
            "--ahrs" => ("/dev/zero".to_string(), demo("T.csv")),
            _ => (demo("A.csv"), "/dev/zero".to_string()),
        };
        let o = replay(&config, &a, &t, &[], &out, Stdin::Null);
        assert_refused(&o, &[needle, "line longer than 65536 bytes"]);
        tried += 1;
    }
    let o = replay(
        &config,
        &demo("A.csv"),
        &demo("T.csv"),
        &["--truth", "/dev/zero"],
        &out,
        Stdin::Null,
    );
    assert_refused(&o, &["/dev/zero:1:65537", "line longer"]);
    tried += 1;
    let o = replay(&config, "/dev/stdin", &demo("T.csv"), &[], &out, line_300mb);
    assert_refused(&o, &["/dev/stdin:2:65537", "line longer than 65536 bytes"]);
    tried += 1;

    // A config, an alignment file, a target file of zeros.
    let o = run(&["check-config", "/dev/zero"], Stdin::Null);
    assert_refused(&o, &["/dev/zero:1:1", "larger than 1048576 bytes"]);
    let o = run(&["run", "--config", "/dev/zero"], Stdin::Null);
    assert_refused(&o, &["larger than 1048576 bytes"]);
    let aligned = dir.join("aligned.toml");
    std::fs::write(
        &aligned,
        "[site]\nlatitude_deg = 39.1\n[alignment]\nfile = \"/dev/zero\"\nstation = \"a\"\n",
    )
    .unwrap();
    let o = run(&["check-config", s(&aligned)], Stdin::Null);
    assert_refused(&o, &["alignment.file", "larger than 1048576 bytes"]);
    tried += 3;

    // calibrate: a session and a target of zeros; a 300 MB session line.
    let align = dir.join("align.toml");
    let o = run(
        &["calibrate", "--input", "/dev/zero", "--output", s(&align)],
        Stdin::Null,
    );
    assert_refused(&o, &["/dev/zero:1:1", "larger than 16777216 bytes"]);
    let o = run(
        &["calibrate", "--input", "/dev/stdin", "--output", s(&align)],
        stream_300mb(Vec::new(), b','),
    );
    assert_refused(&o, &["larger than 16777216 bytes"]);
    let o = run(
        &[
            "calibrate",
            "--input",
            "/dev/null",
            "--output",
            s(&align),
            "--target",
            "/dev/zero",
        ],
        Stdin::Null,
    );
    assert_refused(&o, &["/dev/zero:1:1", "larger than 1048576 bytes"]);
    assert!(!align.exists());
    tried += 3;

    // decode: a capture with a 300 MB record; a capture of endless
    // comment bytes. Raw bytes are a stream: 300 MB of zeros decode with
    // bounded memory to nothing and exit 0, as a device's garbage would.
    let capture_head = b"# trackfuse capture 1\n# source ahrs\n# protocol text\n1.0 data ".to_vec();
    let o = run(
        &["decode", "--protocol", "text"],
        stream_300mb(capture_head, b'a'),
    );
    assert_refused(&o, &["stdin:4:65537", "line longer than 65536 bytes"]);
    let o = run(
        &["decode", "--protocol", "text", "--input", "/dev/stdin"],
        stream_300mb(b"# trackfuse capture 1\n# ".to_vec(), b'#'),
    );
    assert_refused(&o, &["line longer than 65536 bytes"]);
    let o = run(
        &["decode", "--protocol", "text"],
        stream_300mb(Vec::new(), 0),
    );
    assert_eq!(o.code(), Some(0), "{}", o.stderr);
    assert!(o.stderr.contains("decoded 0 samples"), "{}", o.stderr);
    tried += 3;
    println!(
        "endless and huge inputs: {tried} cases, each an error at its line (or, raw, a bounded stream)"
    );
}

// ---------------------------------------------------------------------------
// 4. Rows the engine refuses: exit 2 at the row, or counted when skipped.
// ---------------------------------------------------------------------------

fn write_recording(dir: &Path, a_rows: &[String], t_rows: &[String]) -> (PathBuf, PathBuf) {
    let a = dir.join("A.csv");
    let t = dir.join("T.csv");
    let mut a_text = "t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z\n".to_string();
    for r in a_rows {
        a_text.push_str(r);
        a_text.push('\n');
    }
    let mut t_text = "t_s,x_mm,y_mm,z_mm,status\n".to_string();
    for r in t_rows {
        t_text.push_str(r);
        t_text.push('\n');
    }
    std::fs::write(&a, a_text).unwrap();
    std::fs::write(&t, t_text).unwrap();
    (a, t)
}

/// 200 AHRS rows at 200 Hz, level and at rest; fixes at 100 Hz.
fn rows(bad_ahrs: &[(usize, &str)], bad_fix: &[(usize, &str)]) -> (Vec<String>, Vec<String>) {
    let a = (0..200)
        .map(|k| {
            let t = 100.0 + k as f64 * 0.005;
            match bad_ahrs.iter().find(|(i, _)| *i == k) {
                Some((_, row)) => format!("{t:.3},{row}"),
                None => format!("{t:.3},0,0,0,0,0,9.80"),
            }
        })
        .collect();
    let t = (0..100)
        .map(|k| {
            let t = 100.0 + k as f64 * 0.01 - 0.001;
            match bad_fix.iter().find(|(i, _)| *i == k) {
                Some((_, row)) => format!("{t:.3},{row}"),
                None => format!("{t:.3},1000,2000,500,ok"),
            }
        })
        .collect();
    (a, t)
}

#[test]
fn rows_the_engine_refuses_stop_replay_at_their_line_or_are_counted() {
    let dir = scratch("adv-refused");
    let config = dir.join("config.toml");
    std::fs::write(&config, MINIMAL).unwrap();
    let out = dir.join("out.csv");
    let replay = |a: &Path, t: &Path, extra: &[&str]| {
        let mut args = vec![
            "replay",
            "--config",
            s(&config),
            "--ahrs",
            s(a),
            "--tracker",
            s(t),
            "--output",
            s(&out),
        ];
        args.extend_from_slice(extra);
        run(&args, Stdin::Null)
    };
    // Header line 1, row k on line k + 2.
    // (bad A.csv rows, bad T.csv rows, what stderr must say)
    type Case<'a> = (&'a [(usize, &'a str)], &'a [(usize, &'a str)], &'a str);
    let cases: &[Case] = &[
        (
            &[(10, "0,95,0,0,0,9.8")],
            &[],
            "A.csv:12:11: pitch_deg: 95.000 deg: the engine refuses a pitch beyond +-90 deg",
        ),
        (
            &[(20, "0,-90.5,0,0,0,9.8")],
            &[],
            "A.csv:22:11: pitch_deg: -90.500 deg",
        ),
        (
            &[(30, "0,0,0,1e308,0,0")],
            &[],
            "A.csv:32:15: f_x: |f| = 1.000e308 m/s^2: the engine refuses a specific force above 500 m/s^2",
        ),
        (
            &[(40, "0,0,0,0,0,-501")],
            &[],
            "A.csv:42:19: f_z: |f| = 501.000 m/s^2",
        ),
        (
            &[],
            &[(15, "20000000,0,0,ok")],
            "T.csv:17:9: x_mm: the fix is 20000.000 m from the tracker",
        ),
        (
            &[],
            &[(99, "0,0,-20000001,ok")],
            "T.csv:101:9: x_mm: the fix is 20000.001 m",
        ),
    ];
    for (bad_a, bad_t, needle) in cases {
        let (a_rows, t_rows) = rows(bad_a, bad_t);
        let (a, t) = write_recording(&dir, &a_rows, &t_rows);
        let o = replay(&a, &t, &[]);
        assert_refused(&o, &[needle]);
        if !bad_t.is_empty() {
            assert_refused(&o, &["more than 10 km away"]);
        }
    }
    // All of them at once, skipped: exit 0, counted by kind, the rest fused.
    let (a_rows, t_rows) = rows(
        &[
            (10, "0,95,0,0,0,9.8"),
            (20, "0,-90.5,0,0,0,9.8"),
            (30, "0,0,0,1e308,0,0"),
        ],
        &[(15, "20000000,0,0,ok"), (99, "0,0,-20000001,ok")],
    );
    let (a, t) = write_recording(&dir, &a_rows, &t_rows);
    let o = replay(&a, &t, &["--skip-bad-rows"]);
    assert_eq!(o.code(), Some(0), "{}", o.stderr);
    assert!(
        o.stdout.contains(
            "skipped rows (--skip-bad-rows): 3 A.csv rows (2 with a pitch beyond +-90 deg, 1 with a specific force above 500 m/s^2), 2 T.csv rows (2 with a fix more than 10 km from the tracker)"
        ),
        "{}",
        o.stdout
    );
    assert!(o.stdout.contains("197 AHRS samples"), "{}", o.stdout);
    assert_eq!(
        o.stderr.matches("trackfuse: skipped ").count(),
        5,
        "{}",
        o.stderr
    );
    let written = std::fs::read_to_string(&out).unwrap();
    assert_eq!(written.lines().count(), 198, "header and 197 rows");
    println!(
        "rows the engine refuses: {} cases exit 2 at their row, 1 skipped and counted",
        cases.len()
    );
}

// ---------------------------------------------------------------------------
// 5. Time stamps at the ends of their range; outputs over inputs; control
//    characters; a listing of 300 000 errors.
// ---------------------------------------------------------------------------

#[test]
fn time_stamps_beyond_their_range_are_refused_at_parse_time() {
    let dir = scratch("adv-time");
    let config = dir.join("config.toml");
    std::fs::write(&config, MINIMAL).unwrap();
    let out = dir.join("out.csv");
    let cases: &[(&[&str], &[&str], &str)] = &[
        // A tracker row 1.8e10 s after the only fix: the difference would
        // wrap an i64 of nanoseconds.
        (
            &["1.0,0,0,0,0,0,9.8", "2.0,0,0,0,0,0,9.8"],
            &["-9000000000,1000,0,0,ok", "9000000000,1000,0,0,ok"],
            "T.csv:2:1: t_s: \"-9000000000\" is outside the accepted range of t_s, [-4000000000, 4000000000] s",
        ),
        (
            &["4000000000.000000001,0,0,0,0,0,9.8"],
            &[],
            "A.csv:2:1: t_s: \"4000000000.000000001\" is outside",
        ),
        (
            &["-9.2e9,0,0,0,0,0,9.8"],
            &[],
            "A.csv:2:1: t_s: \"-9.2e9\" is outside",
        ),
        (
            &["9223372036.854775807,0,0,0,0,0,9.8"],
            &[],
            "A.csv:2:1: t_s",
        ),
    ];
    for (a_rows, t_rows, needle) in cases {
        let a_rows: Vec<String> = a_rows.iter().map(|r| r.to_string()).collect();
        let t_rows: Vec<String> = t_rows.iter().map(|r| r.to_string()).collect();
        let (a, t) = write_recording(&dir, &a_rows, &t_rows);
        let o = run(
            &[
                "replay",
                "--config",
                s(&config),
                "--ahrs",
                s(&a),
                "--tracker",
                s(&t),
                "--output",
                s(&out),
            ],
            Stdin::Null,
        );
        assert_refused(&o, &[needle]);
    }
    // The ends themselves replay.
    let (a, t) = write_recording(
        &dir,
        &[
            "3999999999.99,0,0,0,0,0,9.8".into(),
            "4000000000,0,0,0,0,0,9.8".into(),
        ],
        &["-4000000000,1000,0,0,ok".into()],
    );
    let o = run(
        &[
            "replay",
            "--config",
            s(&config),
            "--ahrs",
            s(&a),
            "--tracker",
            s(&t),
            "--output",
            s(&out),
        ],
        Stdin::Null,
    );
    assert_eq!(o.code(), Some(0), "{}", o.stderr);
    // A capture record the same.
    let o = run(
        &["decode", "--protocol", "text"],
        Stdin::Bytes(
            b"# trackfuse capture 1\n# source ahrs\n# protocol text\n9000000000.5 open\n".to_vec(),
        ),
    );
    assert_refused(
        &o,
        &["stdin:4:1: t_s: 9000000000.5 is outside the accepted range of t_s"],
    );
    println!(
        "time stamps: {} cases refused with line and column, the range's ends accepted",
        cases.len() + 1
    );
}

#[test]
fn an_output_that_is_an_input_is_refused_and_the_input_kept() {
    let dir = scratch("adv-overwrite");
    let config = dir.join("config.toml");
    std::fs::copy(demo("config.toml"), &config).unwrap();
    let a = dir.join("A.csv");
    let t = dir.join("T.csv");
    std::fs::copy(demo("A.csv"), &a).unwrap();
    std::fs::copy(demo("T.csv"), &t).unwrap();
    let link = dir.join("link.csv");
    std::os::unix::fs::symlink(&a, &link).unwrap();
    let hard = dir.join("hard.csv");
    std::fs::hard_link(&t, &hard).unwrap();
    let dotted = format!("{}/./A.csv", dir.display());
    let before = (
        std::fs::read(&a).unwrap(),
        std::fs::read(&t).unwrap(),
        std::fs::read(&config).unwrap(),
    );
    let cases: &[(&str, &str, &str)] = &[
        ("--output", s(&a), "--output"),
        ("--output", &dotted, "--ahrs"),
        ("--output", s(&link), "--ahrs"),
        ("--output", s(&hard), "--tracker"),
        ("--output", s(&config), "--config"),
        ("--plot", s(&t), "--tracker"),
    ];
    for (flag, path, needle) in cases {
        let out = dir.join("out.csv");
        let mut args = vec![
            "replay",
            "--config",
            s(&config),
            "--ahrs",
            s(&a),
            "--tracker",
            s(&t),
        ];
        if *flag == "--output" {
            args.extend(["--output", path]);
        } else {
            args.extend(["--output", s(&out), "--plot", path]);
        }
        let o = run(&args, Stdin::Null);
        assert_refused(&o, &["is the same file as", needle]);
    }
    // --plot over --output, before and after the output exists.
    let out = dir.join("out.csv");
    let dotted_out = format!("{}/./out.csv", dir.display());
    for plot in [dotted_out.as_str(), s(&out)] {
        let o = run(
            &[
                "replay",
                "--config",
                s(&config),
                "--ahrs",
                s(&a),
                "--tracker",
                s(&t),
                "--output",
                s(&out),
                "--plot",
                plot,
            ],
            Stdin::Null,
        );
        assert_refused(&o, &["--plot", "is the same file as --output"]);
        if plot == dotted_out {
            assert!(!out.exists(), "a refused replay wrote its output");
            std::fs::write(&out, "x").unwrap();
        }
    }
    // calibrate's output over its session.
    let session = dir.join("session.csv");
    assert_eq!(
        run(&["simulate-session", "--session", s(&session)], Stdin::Null).code(),
        Some(0)
    );
    let kept = std::fs::read(&session).unwrap();
    let o = run(
        &["calibrate", "--input", s(&session), "--output", s(&session)],
        Stdin::Null,
    );
    assert_refused(&o, &["--output", "is the same file as --input"]);
    assert_eq!(std::fs::read(&session).unwrap(), kept);
    let after = (
        std::fs::read(&a).unwrap(),
        std::fs::read(&t).unwrap(),
        std::fs::read(&config).unwrap(),
    );
    assert!(before == after, "an input changed");
    println!(
        "outputs over inputs: {} cases refused, every input byte-identical",
        cases.len() + 3
    );
}

#[test]
fn control_characters_never_reach_the_terminal_raw() {
    let dir = scratch("adv-controls");
    let path = dir.join("c.toml");
    let cases: &[&str] = &[
        // A key: unknown, with an escape sequence that would clear the screen.
        "[fusion]\n\"\\u001b[2J\\u001b[31mgate\" = 5\n",
        // A table name.
        "[\"\\u001b]0;pwned\\u0007\"]\nx = 1\n",
        // Values echoed in messages.
        "[tracker]\nprotocol = \"\\u001b[31mleica\"\n",
        "[tracker]\nconnect = \"\\u009b31m\"\n",
        // Bidirectional override in a key.
        "[output]\n\"rate\\u202e_hz\" = 1\n",
    ];
    for extra in cases {
        std::fs::write(&path, format!("{MINIMAL}{extra}")).unwrap();
        let o = run(&["check-config", s(&path)], Stdin::Null);
        assert_eq!(o.code(), Some(2), "{}", o.stderr);
        assert!(
            !o.stderr
                .chars()
                .any(|c| (c.is_control() && c != '\n') || ('\u{202a}'..='\u{202e}').contains(&c)),
            "a raw control character in: {:?}",
            o.stderr
        );
        assert!(o.stderr.contains("\\u{"), "{:?}", o.stderr);
    }
    // A file name and a flag value with control characters.
    let evil = dir.join("bad\u{1b}[2Jname.toml");
    let o = run(&["check-config", s(&evil)], Stdin::Null);
    assert_refused(&o, &["bad\\u{1b}[2Jname.toml"]);
    assert!(!o.stderr.contains('\u{1b}'), "{:?}", o.stderr);
    // clap quotes a bad value; its plain text leaves escape sequences out,
    // and what else is a control character is escaped.
    for value in ["\u{1b}[2J", "\u{7}\u{9b}1m"] {
        let o = run(&["listen", "127.0.0.1:9", "--duration", value], Stdin::Null);
        assert_refused(&o, &["--duration"]);
        assert!(
            !o.stderr.chars().any(|c| c.is_control() && c != '\n'),
            "{:?}",
            o.stderr
        );
    }
    // A CSV file name in a replay error.
    let a = dir.join("A\u{7}.csv");
    std::fs::write(&a, "not a header\n").unwrap();
    let config = dir.join("config.toml");
    std::fs::write(&config, MINIMAL).unwrap();
    let o = run(
        &[
            "replay",
            "--config",
            s(&config),
            "--ahrs",
            s(&a),
            "--tracker",
            "/dev/null",
            "--output",
            s(&dir.join("o.csv")),
        ],
        Stdin::Null,
    );
    assert_refused(&o, &["A\\u{7}.csv:1:1"]);
    assert!(!o.stderr.contains('\u{7}'), "{:?}", o.stderr);
    println!(
        "control characters: {} cases, every one escaped",
        cases.len() + 4
    );
}

#[test]
fn a_file_of_300000_bad_rows_lists_20_and_counts_the_rest() {
    let mut session = String::from(
        "station,phase,step,heading_deg,pitch_deg,roll_deg,o_x,o_y,o_z,x_x,x_y,x_z,y_x,y_y,y_z\n",
    );
    for _ in 0..300_000 {
        session.push_str("a,pose,1,x\n");
    }
    let dir = scratch("adv-listing");
    let align = dir.join("align.toml");
    let o = run(
        &["calibrate", "--input", "/dev/stdin", "--output", s(&align)],
        Stdin::Bytes(session.into_bytes()),
    );
    assert_eq!(o.code(), Some(2), "{}", o.stderr);
    let took = o.elapsed;
    let lines: Vec<&str> = o.stderr.lines().collect();
    assert_eq!(lines.len(), 21, "{}", o.stderr);
    assert!(lines[0].starts_with("/dev/stdin:2:"), "{}", lines[0]);
    assert!(
        lines[20].contains(
            "and 299980 more error(s), not listed (300000 in all; the first 20 are above)"
        ),
        "{}",
        lines[20]
    );
    assert!(lines[20].starts_with("/dev/stdin:22:"), "{}", lines[20]);
    // A config with 5000 errors: the same listing.
    let bad: Vec<&str> = vec!["\"not-a-network\""; 5000];
    let path = dir.join("c.toml");
    std::fs::write(
        &path,
        format!("{MINIMAL}[output]\nallow = [{}]\n", bad.join(", ")),
    )
    .unwrap();
    let o = run(&["check-config", s(&path)], Stdin::Null);
    assert_eq!(o.code(), Some(2), "{}", o.stderr);
    assert_eq!(o.stderr.lines().count(), 21, "{}", o.stderr);
    assert!(
        o.stderr
            .contains("and 4980 more error(s), not listed (5000 in all"),
        "{}",
        o.stderr
    );
    println!(
        "300000 bad session rows: {} lines on stderr, in {:.0} ms; 5000 config errors: 21 lines",
        lines.len(),
        took.as_secs_f64() * 1e3
    );
}

// ---------------------------------------------------------------------------
// The running daemon: reloads to edge configs and to refused ones.
// ---------------------------------------------------------------------------

fn hangup(daemon: &Daemon) {
    let status = Command::new("kill")
        .args(["-HUP", &daemon.pid().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
}

/// Waits for the `n`-th log line containing `needle`.
fn nth_log(daemon: &Daemon, needle: &str, n: usize) -> String {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        if let Some(l) = daemon
            .log()
            .iter()
            .filter(|l| l.contains(needle))
            .nth(n - 1)
        {
            return l.clone();
        }
        assert!(
            Instant::now() < deadline,
            "no log line {n} with {needle:?}:\n{}",
            daemon.log().join("\n")
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn reloads_to_edge_and_refused_configs_keep_the_daemon_sending() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = scratch("adv-reload");
    let listen = loopback_listen();
    let closed = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let config = |output: &str, fusion: &str| {
        format!(
            "{MINIMAL}\n[fusion]\n{fusion}\n[tracker]\nconnect = \"{closed}\"\n\n[ahrs]\ndevice = \"{}\"\n\n[output]\nlisten = \"{listen}\"\nallow = [\"127.0.0.0/8\"]\n{output}\n",
            dir.join("no-such-tty").display()
        )
    };
    let daemon = Daemon::start(&dir, &config("rate_hz = 50.0", ""), listen);
    // (output keys, fusion keys, applied)
    let steps: &[(&str, &str, bool)] = &[
        ("rate_hz = 10000.0", "", true),
        ("rate_hz = 0.1", "", true),
        ("rate_hz = 1e-300", "", false),
        ("rate_hz = 50.0\nlease_s = 1.0", "", true),
        (
            "rate_hz = 50.0\nlease_s = 86400.0\nmax_subscribers = 4096",
            "",
            true,
        ),
        ("rate_hz = 50.0\nlease_s = 1e-300", "", false),
        (
            "rate_hz = 50.0\nmax_subscribers = 1",
            "gate_sigma = 1000.0\ntracker_noise_um = 100000.0",
            true,
        ),
        ("rate_hz = 50.0", "tracker_noise_um = 1e300", false),
        (
            "rate_hz = 50.0",
            "max_dead_reckoning_s = 3600.0\naccel_noise_ug_per_rthz = 0.01",
            true,
        ),
        ("rate_hz = 50.0", "", true),
    ];
    let (mut reloaded, mut refused) = (0, 0);
    for (i, (output, fusion, applied)) in steps.iter().enumerate() {
        std::fs::write(&daemon.config_path, config(output, fusion)).unwrap();
        // What ExecReload would run first: check-config agrees.
        let checked = run(&["check-config", s(&daemon.config_path)], Stdin::Null);
        assert_eq!(
            checked.code(),
            Some(if *applied { 0 } else { 2 }),
            "{}",
            checked.stderr
        );
        hangup(&daemon);
        let line = nth_log(&daemon, "SIGHUP:", i + 1);
        if *applied {
            assert!(line.contains("SIGHUP: reloaded"), "{output}: {line}");
            reloaded += 1;
        } else {
            assert!(line.contains("not reloaded"), "{output}: {line}");
            refused += 1;
        }
    }
    // Still sending, at the rate of the last reload.
    let mut sub = daemon.subscribe();
    let got = collect(&mut sub, Duration::from_millis(1500));
    assert!(got.iter().all(|r| r.telegram.mode == Mode::Invalid));
    let span = (got.last().unwrap().received_at - got[0].received_at).as_secs_f64();
    let rate = (got.len() - 1) as f64 / span;
    assert!((40.0..60.0).contains(&rate), "{rate} Hz");
    let (status, _) = daemon.stop();
    assert!(status.success(), "{status:?}");
    println!(
        "reloads: {reloaded} edge configs applied, {refused} refused (check-config agreeing each time); then {rate:.1} telegrams/s"
    );
}
