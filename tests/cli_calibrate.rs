//! The real binary: `trackfuse simulate-session`, `calibrate` (both
//! methods) and `check-config` on the alignment file it writes; exit codes,
//! error locations, determinism and accuracy against the simulator's truth.

use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

mod support;
use support::{scratch, trackfuse};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// `simulate-session` with the paper's setup: (SESSION.csv, TRUTH.toml).
fn simulate(dir: &Path, seed: u64, extra: &[&str]) -> (PathBuf, PathBuf) {
    let (session, truth) = (dir.join("S.csv"), dir.join("T.toml"));
    let seed = seed.to_string();
    let mut args = vec![
        "simulate-session",
        "--session",
        s(&session),
        "--truth",
        s(&truth),
        "--seed",
        &seed,
    ];
    args.extend_from_slice(extra);
    let o = trackfuse(&args);
    assert!(o.status.success(), "simulate-session: {}", stderr(&o));
    assert!(stdout(&o).contains("(132 rows)"), "{}", stdout(&o));
    (session, truth)
}

fn calibrate(input: &Path, output: &Path, extra: &[&str]) -> Output {
    let mut args = vec!["calibrate", "--input", s(input), "--output", s(output)];
    args.extend_from_slice(extra);
    trackfuse(&args)
}

type Rows = [[f64; 3]; 3];

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Angles {
    yaw: f64,
    pitch: f64,
    roll: f64,
}

/// ALIGN.toml, exactly the layout of `docs/calibration.md`, "ALIGN.toml".
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Align {
    method: String,
    body: AlignBody,
    stations: Vec<AlignStation>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AlignBody {
    c_t_b: Rows,
    orthogonality_residual: f64,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct AlignStation {
    name: String,
    c_g_n: Rows,
    euler_deg: Angles,
    sigma_deg: Angles,
    poses: u32,
}

/// The truth file as `src/sim/session.rs` (`truth_toml`) writes it.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Truth {
    seed: u64,
    turntable_tilt_arcsec: f64,
    body: TruthBody,
    stations: Vec<TruthStation>,
    placements: Vec<Placement>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TruthBody {
    c_t_b: Rows,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct TruthStation {
    name: String,
    c_g_n: Rows,
    euler_deg: Angles,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Placement {
    phase: String,
    axis: String,
    turning: String,
    misalignment_deg: f64,
}

fn read_align(path: &Path) -> Align {
    let text = std::fs::read_to_string(path).unwrap();
    toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}\n{text}", path.display()))
}

fn read_truth(path: &Path) -> Truth {
    let text = std::fs::read_to_string(path).unwrap();
    toml::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}\n{text}", path.display()))
}

/// The rotation angle between two rotation matrices, deg:
/// `|A - B|_F = 2 sqrt(2) sin(theta / 2)`, accurate for small angles too.
fn angle_deg(a: &Rows, b: &Rows) -> f64 {
    let f: f64 = (0..3)
        .flat_map(|i| (0..3).map(move |j| (i, j)))
        .map(|(i, j)| (a[i][j] - b[i][j]).powi(2))
        .sum::<f64>()
        .sqrt();
    (2.0 * (f / 8f64.sqrt()).min(1.0).asin()).to_degrees()
}

/// Largest deviation of `m m^T` from the identity, and the determinant.
fn rotation_defect(m: &Rows) -> (f64, f64) {
    let mut worst: f64 = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            let d: f64 = (0..3).map(|k| m[i][k] * m[j][k]).sum();
            worst = worst.max((d - if i == j { 1.0 } else { 0.0 }).abs());
        }
    }
    let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
    (worst, det)
}

fn assert_proper_rotation(m: &Rows, what: &str) {
    let (defect, det) = rotation_defect(m);
    assert!(
        defect < 1e-12 && (det - 1.0).abs() < 1e-12,
        "{what}: not a proper rotation (|M M^T - I| {defect:e}, det {det})"
    );
}

/// Station names of SESSION.csv, in order of first appearance.
fn session_stations(session: &Path) -> Vec<String> {
    let text = std::fs::read_to_string(session).unwrap();
    let mut names: Vec<String> = Vec::new();
    for line in text.lines().filter(|l| !l.starts_with('#')).skip(1) {
        let name = line.split(',').next().unwrap().to_string();
        if !names.contains(&name) {
            names.push(name);
        }
    }
    names
}

/// A replay-style config whose alignment is station `station` of `file`.
fn replay_config(dir: &Path, name: &str, file: &str, station: &str) -> PathBuf {
    let path = dir.join(name);
    std::fs::write(
        &path,
        format!(
            "[site]\nlatitude_deg = 39.1\n\n[alignment]\nfile = \"{file}\"\nstation = \"{station}\"\n\n[fusion]\nmax_dead_reckoning_s = 10.0\n\n[tracker]\ntimeout_ms = 50\n"
        ),
    )
    .unwrap();
    path
}

#[test]
fn joint_calibration_writes_the_alignment_file_that_check_config_loads() {
    let dir = scratch("joint");
    let (session, truth_path) = simulate(&dir, 7, &[]);
    let (align_path, report) = (dir.join("ALIGN.toml"), dir.join("R.svg"));
    let o = calibrate(&session, &align_path, &["--report", s(&report)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let listing = stdout(&o);
    println!("{listing}");
    assert!(listing.contains("method joint"), "{listing}");
    assert!(listing.contains("132 rows, 2 station(s)"), "{listing}");
    assert!(listing.contains("No outlier rows"), "{listing}");
    assert!(listing.contains(&format!("wrote {}", align_path.display())));
    assert!(listing.contains(&format!("wrote {}", report.display())));

    // The first lines: the file's own header, then the session, then TOML.
    let text = std::fs::read_to_string(&align_path).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0], "# trackfuse alignment file, written by `trackfuse calibrate`.",
        "{text}"
    );
    assert_eq!(
        lines[1],
        format!("# session {} (132 rows), method joint", session.display())
    );
    assert_eq!(lines[2], "method = \"joint\"", "{text}");
    assert_eq!(text.matches("\n[body]\n").count(), 1, "{text}");

    let align = read_align(&align_path);
    let truth = read_truth(&truth_path);
    assert_eq!(align.method, "joint");
    assert_eq!(align.body.orthogonality_residual, 0.0);
    assert_proper_rotation(&align.body.c_t_b, "c_t_b");
    let names = session_stations(&session);
    assert_eq!(names, ["turntable", "poses"]);
    let written: Vec<&str> = align.stations.iter().map(|st| st.name.as_str()).collect();
    assert_eq!(written, names, "one [[stations]] per station, in order");
    for st in &align.stations {
        assert_proper_rotation(&st.c_g_n, &st.name);
        let sg = [st.sigma_deg.yaw, st.sigma_deg.pitch, st.sigma_deg.roll];
        assert!(
            sg.iter().all(|v| v.is_finite() && *v > 0.0 && *v < 0.2),
            "{}: sigma_deg {sg:?}",
            st.name
        );
        let e = [st.euler_deg.yaw, st.euler_deg.pitch, st.euler_deg.roll];
        assert!(e.iter().all(|v| v.is_finite() && v.abs() <= 180.0));
    }
    let poses = align.stations.iter().find(|st| st.name == "poses").unwrap();
    let turntable = align.stations.iter().find(|st| st.name == "turntable");
    assert_eq!(poses.poses, 12);
    assert_eq!(turntable.unwrap().poses, 0);

    // Against the truth: C_g^n of the pose station within 0.3 deg (the
    // joint method's 95th percentile is 0.074 deg), C_t^b within 0.1 deg.
    assert_eq!(truth.seed, 7);
    assert_eq!(truth.turntable_tilt_arcsec, 3.0);
    assert_eq!(truth.placements.len(), 3);
    for p in &truth.placements {
        assert!(p.phase.starts_with("turntable-"), "{p:?}");
        assert!(["up", "down"].contains(&p.axis.as_str()), "{p:?}");
        assert!(p.turning.ends_with("clockwise"), "{p:?}");
        assert!((0.0..=1.01).contains(&p.misalignment_deg), "{p:?}");
    }
    let truth_poses = truth.stations.iter().find(|t| t.name == "poses").unwrap();
    let e_gn = angle_deg(&poses.c_g_n, &truth_poses.c_g_n);
    let e_tb = angle_deg(&align.body.c_t_b, &truth.body.c_t_b);
    let truth_tt = truth
        .stations
        .iter()
        .find(|t| t.name == "turntable")
        .unwrap();
    let e_tt = angle_deg(&turntable.unwrap().c_g_n, &truth_tt.c_g_n);
    println!(
        "joint, seed 7: C_g^n (poses) off by {e_gn:.4} deg, C_g^n (turntable) {e_tt:.4} deg, C_t^b {e_tb:.4} deg"
    );
    assert!(e_gn < 0.3, "pose station C_g^n off by {e_gn} deg");
    assert!(e_tt < 0.3, "turntable station C_g^n off by {e_tt} deg");
    assert!(e_tb < 0.1, "C_t^b off by {e_tb} deg");
    // The Table 2 angles of the truth agree with its matrix.
    let dyaw = (poses.euler_deg.yaw - truth_poses.euler_deg.yaw + 540.0) % 360.0 - 180.0;
    assert!(dyaw.abs() < 0.3, "yaw {dyaw}");
    assert!((poses.euler_deg.pitch - truth_poses.euler_deg.pitch).abs() < 0.3);

    // The report: one SVG page.
    let svg = std::fs::read_to_string(&report).unwrap();
    assert!(svg.starts_with("<svg"), "{}", &svg[..svg.len().min(200)]);
    assert!(svg.contains("width=\"1500\"") && svg.contains("height=\"1720\""));
    assert!(svg.trim_end().ends_with("</svg>"));
    assert!(svg.contains("turntable-z"), "the circles are labelled");

    // A replay config that names a station of the file (relative to the
    // config's directory, not the working directory) is valid ...
    for name in &names {
        let cfg = replay_config(&dir, &format!("replay-{name}.toml"), "ALIGN.toml", name);
        let o = trackfuse(&["check-config", s(&cfg)]);
        assert!(o.status.success(), "{name}: {}", stderr(&o));
        assert_eq!(o.status.code(), Some(0));
        assert_eq!(stdout(&o).trim(), format!("{}: ok", cfg.display()));
    }
    // ... and one that names a station the file does not have is not: exit
    // 2 at the station key's line and column, listing the names it has.
    let cfg = replay_config(&dir, "replay-bad.toml", "ALIGN.toml", "hall-c");
    let o = trackfuse(&["check-config", s(&cfg)]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    let err = stderr(&o);
    println!("{err}");
    assert!(
        err.starts_with(&format!("{}:6:11: alignment.station: ", cfg.display())),
        "{err}"
    );
    assert!(err.contains("\"hall-c\""), "{err}");
    assert!(err.contains("\"turntable\", \"poses\""), "{err}");
}

/// A circle row for each turntable phase in the `listing`, each with
/// both turning angles: 40 stops of 9 degrees.
fn assert_circle_rows(listing: &str) {
    for phase in ["turntable-x", "turntable-y", "turntable-z"] {
        let row = listing
            .lines()
            .find(|l| l.trim_start().starts_with(phase))
            .unwrap_or_else(|| panic!("no circle row for {phase}\n{listing}"));
        let turned: Vec<f64> = row
            .split_whitespace()
            .filter(|w| w.starts_with('+') || w.starts_with('-'))
            .take(2)
            .map(|w| w.parse().unwrap())
            .collect();
        assert_eq!(turned.len(), 2, "{row}");
        for t in turned {
            assert!((t.abs() - 351.0).abs() < 1.0, "40 stops of 9 deg: {row}");
        }
    }
}

/// Table 2 (`table`, from its title on) of the 12 poses of `session`: per
/// pose a label "k line L" and three matrix rows ending in the Yaw, Pitch
/// and Roll angles.
fn assert_table2(table: &str, session: &Path) {
    let text = std::fs::read_to_string(session).unwrap();
    let pose_lines: Vec<usize> = text
        .lines()
        .enumerate()
        .filter(|(_, l)| l.starts_with("poses,pose,"))
        .map(|(i, _)| i + 1)
        .collect();
    assert_eq!(pose_lines.len(), 12);
    let table2: Vec<&str> = table.lines().skip(2).take(36).collect();
    for (k, &line) in pose_lines.iter().enumerate() {
        let rows = &table2[3 * k..3 * k + 3];
        assert!(
            rows[0]
                .trim_start()
                .starts_with(&format!("{} line {line} ", k + 1)),
            "pose {}: {rows:?}",
            k + 1
        );
        for (row, name) in rows.iter().zip(["Yaw", "Pitch", "Roll"]) {
            let w: Vec<&str> = row.split_whitespace().collect();
            assert_eq!(*w.last().unwrap(), name, "{row}");
            // Three matrix entries and the angle before the name.
            let nums: Vec<f64> = w[w.len() - 5..w.len() - 1]
                .iter()
                .map(|v| v.parse().unwrap())
                .collect();
            assert!(nums[..3].iter().all(|v| v.abs() <= 1.0), "{row}");
            assert!(nums[3].abs() <= 180.0, "{row}");
        }
    }
}

#[test]
fn paper_method_writes_paper_and_prints_tables_2_and_3() {
    let dir = scratch("paper");
    let (session, truth_path) = simulate(&dir, 7, &[]);
    let align_path = dir.join("ALIGN.toml");
    let report = dir.join("P.svg");
    let o = calibrate(
        &session,
        &align_path,
        &["--method", "paper", "--report", s(&report)],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let listing = stdout(&o);
    println!("{listing}");
    assert!(listing.contains("method paper"), "{listing}");

    // The circle of each turntable phase, with both turning angles.
    assert_circle_rows(&listing);
    assert!(listing.contains("orthogonality residual"), "{listing}");

    // Table 2 for the pose station: per pose a label "k line L" and three
    // matrix rows ending in the Yaw, Pitch and Roll angles.
    let t2 = listing
        .find("Table 2: per-pose C_g^n and Euler angles (deg)")
        .unwrap_or_else(|| panic!("no Table 2\n{listing}"));
    assert!(
        listing[..t2].contains("Station poses: 12 poses"),
        "{listing}"
    );
    assert_table2(&listing[t2..], &session);

    // Table 3 for both stations (the turntable station gets it alone):
    // Max, Min, Average and both standard deviations of yaw, pitch, roll.
    assert_eq!(
        listing
            .matches("Table 3: statistics of the Euler angles (deg)")
            .count(),
        2,
        "{listing}"
    );
    let t3 = listing[t2..].find("Table 3").unwrap() + t2;
    let table3: Vec<&str> = listing[t3..].lines().skip(1).take(4).collect();
    let head: Vec<&str> = table3[0].split_whitespace().collect();
    assert_eq!(head, ["Name", "Max", "Min", "Average", "SD(n)", "SD(n-1)"]);
    for (row, name) in table3[1..].iter().zip(["Yaw", "Pitch", "Roll"]) {
        let w: Vec<&str> = row.split_whitespace().collect();
        assert_eq!(w[0], name, "{row}");
        let v: Vec<f64> = w[1..].iter().map(|x| x.parse().unwrap()).collect();
        assert_eq!(v.len(), 5, "{row}");
        let (max, min, mean, sd_n, sd_n1) = (v[0], v[1], v[2], v[3], v[4]);
        assert!(min <= mean && mean <= max, "{row}");
        assert!(sd_n > 0.0 && sd_n < sd_n1 && sd_n1 < 2.0, "{row}");
        // SD(n-1) = SD(n) sqrt(n / (n - 1)) for the 12 poses.
        assert!(
            (sd_n1 / sd_n - (12.0f64 / 11.0).sqrt()).abs() < 2e-3,
            "{row}"
        );
    }

    // ALIGN.toml: method = "paper", every station, sigma = SD(n-1).
    let text = std::fs::read_to_string(&align_path).unwrap();
    assert!(
        text.starts_with(
            "# trackfuse alignment file, written by `trackfuse calibrate`.\n# session "
        )
    );
    let align = read_align(&align_path);
    assert_eq!(align.method, "paper");
    assert_proper_rotation(&align.body.c_t_b, "c_t_b");
    assert!(
        align.body.orthogonality_residual > 0.0 && align.body.orthogonality_residual < 0.05,
        "the raw matrix is off orthogonal by about the misalignment: {}",
        align.body.orthogonality_residual
    );
    let names: Vec<&str> = align.stations.iter().map(|st| st.name.as_str()).collect();
    assert_eq!(names, ["turntable", "poses"]);
    let poses = &align.stations[1];
    assert_eq!(poses.poses, 12);
    assert_proper_rotation(&poses.c_g_n, "poses");
    let yaw_sd: f64 = table3[1]
        .split_whitespace()
        .nth(5)
        .unwrap()
        .parse()
        .unwrap();
    assert!((poses.sigma_deg.yaw - yaw_sd).abs() < 1e-5);

    // The paper method is biased by the placements' misalignment (about
    // 1 deg): its errors are much larger than the joint method's, but
    // still of that order.
    let truth = read_truth(&truth_path);
    let e_gn = angle_deg(&poses.c_g_n, &truth.stations[1].c_g_n);
    let e_tb = angle_deg(&align.body.c_t_b, &truth.body.c_t_b);
    println!("paper, seed 7: C_g^n (poses) off by {e_gn:.4} deg, C_t^b {e_tb:.4} deg");
    assert!(e_gn < 1.5 && e_tb < 1.5, "{e_gn} {e_tb}");

    let svg = std::fs::read_to_string(&report).unwrap();
    assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
}

#[test]
fn the_same_session_gives_byte_identical_alignment_files() {
    let dir = scratch("determinism");
    let (session, truth) = simulate(&dir, 11, &[]);
    // The simulator is deterministic too.
    let (s2, t2) = (dir.join("S2.csv"), dir.join("T2.toml"));
    let o = trackfuse(&[
        "simulate-session",
        "--session",
        s(&s2),
        "--truth",
        s(&t2),
        "--seed",
        "11",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read(&session).unwrap(),
        std::fs::read(&s2).unwrap()
    );
    assert_eq!(std::fs::read(&truth).unwrap(), std::fs::read(&t2).unwrap());

    for method in ["joint", "paper"] {
        let (a, b) = (dir.join("A.toml"), dir.join("B.toml"));
        for out in [&a, &b] {
            let o = calibrate(&session, out, &["--method", method]);
            assert!(o.status.success(), "{method}: {}", stderr(&o));
        }
        let (x, y) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
        assert!(!x.is_empty());
        assert!(x == y, "{method}: two runs differ");
    }
}

#[test]
fn a_bumped_pose_is_named_in_the_listing_and_at_the_top_of_the_file() {
    let dir = scratch("bump");
    let (session, truth_path) = simulate(&dir, 7, &["--bump-pose", "4"]);
    let align_path = dir.join("ALIGN.toml");
    let o = calibrate(&session, &align_path, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(&session).unwrap();
    let line = text
        .lines()
        .position(|l| l.starts_with("poses,pose,4,"))
        .unwrap()
        + 1;
    let named = format!("line {line} (station poses, pose step 4): attitude residual");
    assert!(stdout(&o).contains(&named), "{}", stdout(&o));
    let align_text = std::fs::read_to_string(&align_path).unwrap();
    let lines: Vec<&str> = align_text.lines().collect();
    assert!(
        lines[0].starts_with("# trackfuse alignment file"),
        "{align_text}"
    );
    assert!(lines[1].starts_with("# session "), "{align_text}");
    assert!(
        lines[2].starts_with(&format!("# outlier, left out: {named}")),
        "{align_text}"
    );
    assert_eq!(lines[3], "method = \"joint\"");
    let align = read_align(&align_path);
    let poses = align.stations.iter().find(|st| st.name == "poses").unwrap();
    assert_eq!(poses.poses, 11, "the bumped pose is not counted");
    let truth = read_truth(&truth_path);
    let e = angle_deg(&poses.c_g_n, &truth.stations[1].c_g_n);
    println!("joint with a 1 deg bump left out: C_g^n (poses) off by {e:.4} deg");
    assert!(e < 0.3, "{e}");
    // The comment lines do not stop the daemon's loader.
    let cfg = replay_config(&dir, "replay.toml", "ALIGN.toml", "poses");
    let o = trackfuse(&["check-config", s(&cfg)]);
    assert!(o.status.success(), "{}", stderr(&o));
}

/// 1-based column of field `k` of a comma-separated line without spaces.
fn column_of(line: &str, k: usize) -> usize {
    line.split(',')
        .take(k)
        .map(|f| f.chars().count() + 1)
        .sum::<usize>()
        + 1
}

/// Replaces field `k` of line `lineno` (1-based) of `text`.
fn with_field(text: &str, lineno: usize, k: usize, value: &str) -> String {
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    let mut fields: Vec<&str> = lines[lineno - 1].split(',').collect();
    fields[k] = value;
    lines[lineno - 1] = fields.join(",");
    lines.join("\n") + "\n"
}

/// Writes `text` as `name`, calibrates it: exit 2, no output file, and
/// stderr's first line starts with `FILE:LINE:COL: FIELD: `.
fn assert_rejected(dir: &Path, name: &str, text: &str, line: usize, col: usize, field: &str) {
    let input = dir.join(name);
    std::fs::write(&input, text).unwrap();
    let out = dir.join(format!("{name}.toml"));
    let o = calibrate(&input, &out, &[]);
    let err = stderr(&o);
    println!("{err}");
    assert_eq!(o.status.code(), Some(2), "{name}: {err}");
    assert!(o.stdout.is_empty(), "{name}: {}", stdout(&o));
    assert!(!out.exists(), "{name}: nothing is written");
    let prefix = format!("{}:{line}:{col}: {field}: ", input.display());
    assert!(
        err.lines().any(|l| l.starts_with(&prefix)),
        "{name}: expected {prefix:?} in\n{err}"
    );
}

#[test]
fn bad_session_files_exit_2_with_file_line_column_and_field() {
    let dir = scratch("bad");
    let (session, _) = simulate(&dir, 3, &[]);
    let text = std::fs::read_to_string(&session).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert!(lines[0].starts_with('#') && lines[1].starts_with("station,phase,step,"));
    // Line 3 is turntable-z step 1, line 4 step 2, and so on.
    assert!(lines[2].starts_with("turntable,turntable-z,1,"));
    assert!(lines[3].starts_with("turntable,turntable-z,2,"));

    // A non-numeric value.
    let bad = with_field(&text, 3, 3, "abc");
    let col = column_of(bad.lines().nth(2).unwrap(), 3);
    assert_rejected(&dir, "word.csv", &bad, 3, col, "heading_deg");
    let err = stderr(&calibrate(&dir.join("word.csv"), &dir.join("x.toml"), &[]));
    assert!(err.contains("\"abc\" is not a number"), "{err}");

    // NaN and infinity are not numbers a session can hold.
    let bad = with_field(&text, 4, 4, "NaN");
    let col = column_of(bad.lines().nth(3).unwrap(), 4);
    assert_rejected(&dir, "nan.csv", &bad, 4, col, "pitch_deg");
    let bad = with_field(&text, 10, 8, "inf");
    let col = column_of(bad.lines().nth(9).unwrap(), 8);
    assert_rejected(&dir, "inf.csv", &bad, 10, col, "o_z");

    // An empty field, and a step that is not an integer.
    let bad = with_field(&text, 7, 14, "");
    assert_rejected(
        &dir,
        "empty.csv",
        &bad,
        7,
        column_of(bad.lines().nth(6).unwrap(), 14),
        "y_z",
    );
    let bad = with_field(&text, 8, 2, "6.5");
    assert_rejected(
        &dir,
        "step.csv",
        &bad,
        8,
        column_of(bad.lines().nth(7).unwrap(), 2),
        "step",
    );

    // An unknown phase.
    let bad = with_field(&text, 5, 1, "turntable-q");
    assert_rejected(&dir, "phase.csv", &bad, 5, 11, "phase");

    // A duplicate step (step 4 on line 6 renumbered to line 5's step 3).
    let bad = with_field(&text, 6, 2, "3");
    let col = column_of(bad.lines().nth(5).unwrap(), 2);
    assert_rejected(&dir, "dup.csv", &bad, 6, col, "step");
    let err = stderr(&calibrate(&dir.join("dup.csv"), &dir.join("x.toml"), &[]));
    assert!(err.contains("first on line 5"), "{err}");

    // A wrong header: an unknown column (and so a missing one).
    let bad = with_field(&text, 2, 6, "ox");
    assert_rejected(&dir, "header.csv", &bad, 2, column_of(lines[1], 6), "ox");
    let err = stderr(&calibrate(
        &dir.join("header.csv"),
        &dir.join("x.toml"),
        &[],
    ));
    assert!(err.contains("o_x: missing column in the header"), "{err}");
    // A repeated column.
    let bad = with_field(&text, 2, 7, "o_x");
    assert_rejected(&dir, "twice.csv", &bad, 2, column_of(lines[1], 7), "o_x");
    // No header at all: the first line is data.
    let bad: String = lines[2..].iter().map(|l| format!("{l}\n")).collect();
    let o = calibrate(
        &{
            let p = dir.join("noheader.csv");
            std::fs::write(&p, &bad).unwrap();
            p
        },
        &dir.join("x.toml"),
        &[],
    );
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(
        stderr(&o).starts_with(&format!("{}:1:", dir.join("noheader.csv").display())),
        "{}",
        stderr(&o)
    );

    // Every problem is reported, not only the first.
    let bad = with_field(&with_field(&text, 3, 3, "abc"), 9, 1, "spin");
    std::fs::write(dir.join("two.csv"), &bad).unwrap();
    let o = calibrate(&dir.join("two.csv"), &dir.join("x.toml"), &[]);
    assert_eq!(o.status.code(), Some(2));
    let err = stderr(&o);
    assert_eq!(err.lines().count(), 2, "{err}");
    assert!(
        err.lines().nth(1).unwrap().contains(":9:11: phase: "),
        "{err}"
    );

    // A missing input file is a bad input file: exit 2, naming it.
    let missing = dir.join("no-such-session.csv");
    let o = calibrate(&missing, &dir.join("x.toml"), &[]);
    let err = stderr(&o);
    println!("{err}");
    assert_eq!(o.status.code(), Some(2), "{err}");
    assert!(err.starts_with(&format!("{}:", missing.display())), "{err}");
    assert!(err.contains("cannot read"), "{err}");
    assert!(!dir.join("x.toml").exists());

    // An unknown method is bad usage.
    let o = calibrate(&session, &dir.join("x.toml"), &["--method", "magic"]);
    assert_eq!(o.status.code(), Some(2));
    assert!(!dir.join("x.toml").exists());
}

#[test]
fn a_reader_that_stops_early_does_not_make_calibrate_fail() {
    let dir = scratch("pipe");
    let (session, _) = simulate(&dir, 5, &[]);
    let out = dir.join("ALIGN.toml");
    let mut child = Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .args([
            "calibrate",
            "--input",
            s(&session),
            "--output",
            s(&out),
            "--method",
            "paper",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // `| head -0`: the reading end is closed before the listing is written
    // (the calibration takes milliseconds), so the write meets EPIPE.
    drop(child.stdout.take());
    let o = child.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(o.stderr.is_empty(), "{}", stderr(&o));
    assert!(read_align(&out).method == "paper");
}
