//! The real binary: `trackfuse replay`, `simulate` and `check-config`,
//! their exit codes and their error messages.

use std::path::Path;
use std::process::Output;

mod support;
use support::{scratch, trackfuse};

fn demo(file: &str) -> String {
    format!("{}/tests/data/demo/{file}", env!("CARGO_MANIFEST_DIR"))
}

fn replay(config: &str, ahrs: &str, tracker: &str, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "replay",
        "--config",
        config,
        "--ahrs",
        ahrs,
        "--tracker",
        tracker,
        "--output",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    trackfuse(&args)
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn replay_of_the_shipped_demo_is_deterministic_and_summarised() {
    let dir = scratch("demo");
    let (a, b) = (dir.join("a.csv"), dir.join("b.csv"));
    let plot = dir.join("plot.svg");
    let o = replay(
        &demo("config.toml"),
        &demo("A.csv"),
        &demo("T.csv"),
        &a,
        &[
            "--truth",
            &demo("truth.csv"),
            "--plot",
            plot.to_str().unwrap(),
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let summary = String::from_utf8_lossy(&o.stdout);
    println!("{summary}");
    assert!(summary.contains("12000 AHRS samples"));
    assert!(
        summary.contains("1 rejected by the gate"),
        "the demo's 50 mm outlier is rejected"
    );
    assert!(summary.contains("reacquisitions: 3"));
    assert!(summary.contains("against truth"));
    let o = replay(
        &demo("config.toml"),
        &demo("A.csv"),
        &demo("T.csv"),
        &b,
        &["--quiet"],
    );
    assert!(o.status.success() && o.stdout.is_empty());
    let (x, y) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    assert_eq!(x, y, "same input, byte-identical output");
    let text = String::from_utf8(x).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("t_s,mode,x_m,y_m,z_m,vx_mps,vy_mps,vz_mps,sigma_m")
    );
    assert_eq!(text.lines().count(), 12001);
    assert!(text.lines().any(|l| l.contains(",dead_reckoning,")));
    assert!(std::fs::read_to_string(&plot).unwrap().contains("<svg"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn simulate_writes_a_recording_that_replays() {
    let dir = scratch("sim");
    let out = dir.join("rec");
    let o = trackfuse(&[
        "simulate",
        "--scenario",
        "outliers",
        "--seed",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in ["A.csv", "T.csv", "truth.csv", "config.toml"] {
        assert!(out.join(f).exists(), "{f}");
    }
    let p = |f: &str| out.join(f).to_str().unwrap().to_string();
    let o = replay(
        &p("config.toml"),
        &p("A.csv"),
        &p("T.csv"),
        &dir.join("out.csv"),
        &["--truth", &p("truth.csv")],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("11 rejected by the gate"));
    // The same seed writes the same files.
    let again = dir.join("again");
    assert!(
        trackfuse(&[
            "simulate",
            "--scenario",
            "outliers",
            "--seed",
            "3",
            "--out",
            again.to_str().unwrap()
        ])
        .status
        .success()
    );
    assert_eq!(
        std::fs::read(out.join("A.csv")).unwrap(),
        std::fs::read(again.join("A.csv")).unwrap()
    );
    let o = trackfuse(&[
        "simulate",
        "--scenario",
        "nonesuch",
        "--out",
        again.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("unknown scenario"));
    let o = trackfuse(&["simulate", "--list"]);
    assert!(String::from_utf8_lossy(&o.stdout).contains("curves"));
    let _ = std::fs::remove_dir_all(&dir);
}

/// Writes `A.csv` with a given body after the header.
fn ahrs_file(dir: &Path, body: &str) -> String {
    let p = dir.join("A.csv");
    std::fs::write(
        &p,
        format!("t_s,heading_deg,pitch_deg,roll_deg,f_x,f_y,f_z\n{body}"),
    )
    .unwrap();
    p.to_str().unwrap().to_string()
}

fn expect_input_error(o: &Output, needles: &[&str]) {
    assert_eq!(o.status.code(), Some(2), "{}", stderr(o));
    let e = stderr(o);
    for n in needles {
        assert!(e.contains(n), "{n:?} not in {e:?}");
    }
}

#[test]
fn malformed_csv_rows_name_file_line_and_column() {
    let dir = scratch("badcsv");
    let out = dir.join("out.csv");
    let t = demo("T.csv");
    let cfg = demo("config.toml");
    let good = "0.0,10,0,0,0,0,9.8\n0.005,10,0,0,0,0,9.8\n";
    let a = ahrs_file(&dir, &format!("{good}0.01,10,abc,0,0,0,9.8\n"));
    expect_input_error(&replay(&cfg, &a, &t, &out, &[]), &["A.csv:4:", "pitch_deg"]);
    let a = ahrs_file(&dir, &format!("{good}0.01,10,0,0,NaN,0,9.8\n"));
    expect_input_error(&replay(&cfg, &a, &t, &out, &[]), &["A.csv:4:", "f_x"]);
    let a = ahrs_file(&dir, &format!("{good}0.001,10,0,0,0,0,9.8\n"));
    expect_input_error(&replay(&cfg, &a, &t, &out, &[]), &["A.csv:4:", "t_s"]);
    let a = ahrs_file(&dir, &format!("{good}0.01,10,0,0,0,9.8\n"));
    expect_input_error(&replay(&cfg, &a, &t, &out, &[]), &["A.csv:4:"]);
    let bad_t = dir.join("T.csv");
    std::fs::write(
        &bad_t,
        "t_s,x_mm,y_mm,z_mm,status\n0.001,1,2,3,ok\n0.002,1,2,inf,ok\n",
    )
    .unwrap();
    let a = ahrs_file(&dir, good);
    expect_input_error(
        &replay(&cfg, &a, bad_t.to_str().unwrap(), &out, &[]),
        &["T.csv:3:", "z_mm"],
    );
    let o = replay(
        &cfg,
        &dir.join("missing.csv").to_string_lossy(),
        &t,
        &out,
        &[],
    );
    expect_input_error(&o, &["missing.csv"]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_configs_are_errors_with_line_and_column() {
    let dir = scratch("badcfg");
    let write = |name: &str, text: &str| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    };
    let unknown = write(
        "unknown.toml",
        "[site]\nlatitude_deg = 39.1\nlatitud = 3\n[alignment]\nc_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n",
    );
    expect_input_error(
        &trackfuse(&["check-config", &unknown]),
        &["unknown.toml:3:1", "latitud"],
    );
    let wrong_type = write(
        "type.toml",
        "[site]\nlatitude_deg = \"north\"\n[alignment]\nc_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n",
    );
    expect_input_error(
        &trackfuse(&["check-config", &wrong_type]),
        &["type.toml:2:"],
    );
    let not_rotation = write(
        "rot.toml",
        "[site]\nlatitude_deg = 39.1\n[alignment]\nc_g_n = [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n",
    );
    expect_input_error(
        &trackfuse(&["check-config", &not_rotation]),
        &["rot.toml:4:", "c_g_n"],
    );
    // Replay reports the config error the same way, before touching the CSVs.
    let out = dir.join("out.csv");
    expect_input_error(
        &replay(&not_rotation, &demo("A.csv"), &demo("T.csv"), &out, &[]),
        &["rot.toml:4:"],
    );
    let shipped = format!("{}/config/trackfuse.toml", env!("CARGO_MANIFEST_DIR"));
    let o = trackfuse(&["check-config", &shipped]);
    assert!(o.status.success(), "{}", stderr(&o));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The mode column of an OUT.csv, and its header.
fn modes_and_header(path: &Path) -> (Vec<String>, String) {
    let text = std::fs::read_to_string(path).unwrap();
    let mut lines = text.lines();
    let header = lines.next().unwrap().to_string();
    let modes = lines
        .map(|l| l.split(',').nth(1).unwrap().to_string())
        .collect();
    (modes, header)
}

/// Simulates `scenario` into `dir/name`; returns a function naming its
/// files.
fn simulated(dir: &Path, name: &str, scenario: &str) -> impl Fn(&str) -> String {
    let rec = dir.join(name);
    let o = trackfuse(&[
        "simulate",
        "--scenario",
        scenario,
        "--out",
        rec.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    move |f: &str| rec.join(f).to_str().unwrap().to_string()
}

/// Replays the recording `p` names to `out`, `extra` added; asserts it
/// succeeded and returns its summary.
fn replay_ok(p: &impl Fn(&str) -> String, out: &Path, extra: &[&str]) -> String {
    let o = replay(&p("config.toml"), &p("A.csv"), &p("T.csv"), out, extra);
    assert!(o.status.success(), "{}", stderr(&o));
    String::from_utf8_lossy(&o.stdout).into_owned()
}

#[test]
fn replay_smooth_keeps_the_output_format_and_says_what_it_changed() {
    let dir = scratch("smooth");
    let p = simulated(&dir, "rec", "demo");
    let forward = dir.join("forward.csv");
    let smoothed = dir.join("smoothed.csv");
    let svg = dir.join("smoothed.svg");
    replay_ok(&p, &forward, &[]);
    let truth = p("truth.csv");
    let summary = replay_ok(
        &p,
        &smoothed,
        &[
            "--smooth",
            "--truth",
            &truth,
            "--plot",
            svg.to_str().unwrap(),
        ],
    );
    assert!(
        summary.contains("smoothing: 3 occlusions smoothed"),
        "{summary}"
    );
    assert!(
        summary.contains("against truth in smoothed occlusions"),
        "{summary}"
    );
    // Same columns, same rows, same modes; only dead-reckoned rows differ.
    let (f_modes, f_header) = modes_and_header(&forward);
    let (s_modes, s_header) = modes_and_header(&smoothed);
    assert_eq!((f_header, &f_modes), (s_header, &s_modes));
    let f = std::fs::read_to_string(&forward).unwrap();
    let s = std::fs::read_to_string(&smoothed).unwrap();
    let mut changed = 0;
    for ((a, b), mode) in f.lines().skip(1).zip(s.lines().skip(1)).zip(&f_modes) {
        if a != b {
            assert_eq!(mode, "dead_reckoning", "{a} / {b}");
            changed += 1;
        }
    }
    assert!(changed > 1000, "{changed} rows smoothed");
    let svg = std::fs::read_to_string(&svg).unwrap();
    assert!(svg.contains("before smoothing") && svg.contains("(smoothed)"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replay_smooth_without_a_reacquisition_writes_the_forward_output() {
    let dir = scratch("smooth-nothing");
    let p = simulated(&dir, "rec", "visible");
    let forward = dir.join("forward.csv");
    let smoothed = dir.join("smoothed.csv");
    replay_ok(&p, &forward, &[]);
    let summary = replay_ok(&p, &smoothed, &["--smooth"]);
    assert!(summary.contains("nothing to smooth"), "{summary}");
    assert_eq!(
        std::fs::read(&forward).unwrap(),
        std::fs::read(&smoothed).unwrap()
    );
    // An occlusion the recording ends in has no fix after it: left as the
    // forward filter had it, and the summary says so.
    let p = simulated(&dir, "curves", "curves");
    let summary = replay_ok(&p, &smoothed, &["--smooth"]);
    assert!(summary.contains("nothing to smooth"), "{summary}");
    assert!(
        summary.contains("1 at the end of the recording"),
        "{summary}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
