//! `trackfuse calibrate` on simulated sessions: the targets of issue 3.
//!
//! Figures quoted in docs/calibration.md come from
//! `cargo test --release --test calibration -- --nocapture`.

mod support;
use std::path::{Path, PathBuf};
use support::scratch;
use trackfuse::cli::calibrate::{CalibrateArgs, Method, calibrate, table2_listing};
use trackfuse::cli::session_sim::{SessionSimArgs, TurningArg, run_session_sim};
use trackfuse::config::AlignmentFile;
use trackfuse::error::CliError;
use trackfuse::sim::session::{Fault, SessionSimSpec, SimulatedSession, Turning, simulate_session};
use trackfuse_core::calibration::joint::{JointOptions, OutlierKind, solve_joint};
use trackfuse_core::calibration::paper::solve_paper;
use trackfuse_core::calibration::stats::{quantile, wrap_pi};
use trackfuse_core::calibration::{Phase, Session, so3};
use trackfuse_core::conventions::PAPER_TABLE2;
use trackfuse_core::conventions::{Table2Angles, rotation_angle_between};

fn args(input: &Path, output: &Path, method: Method) -> CalibrateArgs {
    CalibrateArgs {
        input: Some(input.to_path_buf()),
        output: output.to_path_buf(),
        method,
        ahrs: None,
        tracker: None,
        config: None,
        station: "drive".into(),
        report: None,
        target: None,
        rigid_tolerance_mm: 0.5,
        outlier_sigma: 5.0,
    }
}

/// The error of a run that must fail (without printing the whole output
/// when it does not).
fn rejected(r: Result<trackfuse::cli::calibrate::CalibrationOutput, CliError>) -> CliError {
    match r {
        Ok(_) => panic!("the input should be rejected"),
        Err(e) => e,
    }
}

fn deg(rad: f64) -> f64 {
    rad.to_degrees()
}

/// Writes a simulated session and returns its path.
fn write_session(dir: &Path, sim: &SimulatedSession) -> PathBuf {
    let path = dir.join("SESSION.csv");
    std::fs::write(&path, sim.to_csv()).unwrap();
    path
}

/// The file line of a simulated row (a comment and the header come first).
fn line_of(sim: &SimulatedSession, station: &str, phase: Phase, step: i64) -> usize {
    3 + sim
        .rows
        .iter()
        .position(|r| r.station == station && r.phase == phase && r.step == step)
        .unwrap()
}

#[test]
fn noiseless_sessions_both_methods_recover_c_t_b_and_c_g_n_to_1e_9_rad() {
    let turnings = [
        Turning::Counterclockwise,
        Turning::Clockwise,
        Turning::Random,
    ];
    let mut worst = [0.0f64; 4];
    for seed in 0..6u64 {
        let mut spec = SessionSimSpec::paper(seed).perfect();
        spec.turning = turnings[seed as usize % 3];
        let sim = simulate_session(&spec);
        let session = sim.to_session();
        let paper = solve_paper(&session, &sim.target).unwrap();
        let joint = solve_joint(&session, &sim.target, &JointOptions::default()).unwrap();
        let ex_p = rotation_angle_between(&paper.c_t_b, &sim.truth.c_t_b);
        let ex_j = rotation_angle_between(&joint.c_t_b, &sim.truth.c_t_b);
        worst[0] = worst[0].max(ex_p);
        worst[1] = worst[1].max(ex_j);
        assert!(ex_p < 1e-9, "seed {seed}: paper C_t^b off by {ex_p:e} rad");
        assert!(ex_j < 1e-9, "seed {seed}: joint C_t^b off by {ex_j:e} rad");
        assert!(paper.orthogonality_residual < 1e-9);
        assert!(joint.outliers.is_empty());
        for (s, (name, truth)) in sim.truth.stations.iter().enumerate() {
            let ep = rotation_angle_between(&paper.stations[s].c_g_n, truth);
            let ej = rotation_angle_between(&joint.stations[s].c_g_n, truth);
            worst[2] = worst[2].max(ep);
            worst[3] = worst[3].max(ej);
            assert!(
                ep < 1e-9,
                "seed {seed}: paper C_g^n of {name} off by {ep:e} rad"
            );
            assert!(
                ej < 1e-9,
                "seed {seed}: joint C_g^n of {name} off by {ej:e} rad"
            );
        }
        assert_eq!(paper.stations[0].poses, 0);
        assert_eq!(paper.stations[1].poses, 12);
        assert_eq!(joint.stations[1].poses, 12);
    }
    eprintln!(
        "noiseless: largest error, rad: paper C_t^b {:.1e}, joint C_t^b {:.1e}, paper C_g^n {:.1e}, joint C_g^n {:.1e}",
        worst[0], worst[1], worst[2], worst[3]
    );
}

#[test]
fn noiseless_roughly_levelled_sessions_joint_is_exact_paper_is_biased_by_the_misalignment() {
    let mut worst_joint: f64 = 0.0;
    for seed in 0..6u64 {
        let sim = simulate_session(&SessionSimSpec::paper(seed).noiseless());
        let session = sim.to_session();
        let joint = solve_joint(&session, &sim.target, &JointOptions::default()).unwrap();
        worst_joint = worst_joint.max(rotation_angle_between(&joint.c_t_b, &sim.truth.c_t_b));
        for (s, (_, truth)) in sim.truth.stations.iter().enumerate() {
            worst_joint = worst_joint.max(rotation_angle_between(&joint.stations[s].c_g_n, truth));
        }
        let paper = solve_paper(&session, &sim.target).unwrap();
        // The AHRS shows each placement's misalignment (to the few arcsec
        // by which the table itself is off the vertical).
        for f in &paper.phases {
            let truth = sim
                .truth
                .placements
                .iter()
                .find(|p| p.phase == f.phase)
                .unwrap();
            assert!(
                (f.misalignment - truth.misalignment).abs() <= sim.truth.turntable_tilt + 1e-9,
                "seed {seed} {}: AHRS misalignment {} truth {}",
                f.phase,
                deg(f.misalignment),
                deg(truth.misalignment)
            );
        }
        let mis: Vec<f64> = paper.phases.iter().map(|f| deg(f.misalignment)).collect();
        let ex = deg(rotation_angle_between(&paper.c_t_b, &sim.truth.c_t_b));
        let rss = mis.iter().map(|m| m * m).sum::<f64>().sqrt();
        eprintln!(
            "seed {seed}: misalignment x/y/z {:.3} {:.3} {:.3} deg (RSS {rss:.3}); paper C_t^b error {ex:.3} deg, raw matrix off orthogonal by {:.4}",
            mis[0], mis[1], mis[2], paper.orthogonality_residual
        );
        // Noise-free, the paper's error is the misalignment itself.
        assert!(ex > 0.2 * rss && ex < 1.2 * rss, "seed {seed}");
    }
    eprintln!("noiseless, roughly levelled: joint largest error {worst_joint:.1e} rad");
    assert!(worst_joint < 1e-9, "joint off by {worst_joint:e} rad");
}

#[test]
fn the_turning_sense_is_read_from_the_data() {
    let mut spec = SessionSimSpec::paper(21).perfect();
    spec.turning = Turning::Clockwise;
    let sim = simulate_session(&spec);
    let session = sim.to_session();
    let paper = solve_paper(&session, &sim.target).unwrap();
    for f in &paper.phases {
        let truth = sim
            .truth
            .placements
            .iter()
            .find(|p| p.phase == f.phase)
            .unwrap();
        let expected = f64::from(truth.turning) * if truth.axis_up { 1.0 } else { -1.0 };
        assert_eq!(f.ahrs_turn.signum(), expected, "{}", f.phase);
        assert_eq!(f.points_turn.signum(), expected, "{}", f.phase);
        assert!((deg(f.ahrs_turn).abs() - 351.0).abs() < 1e-6);
    }
    // Renumber the stops of every phase backwards: the same rows read in
    // the opposite order turn the other way, and the result is unchanged.
    let mut reversed: Session = session.clone();
    for row in &mut reversed.rows {
        if row.phase.is_turntable() {
            row.step = 41 - row.step;
        }
    }
    let back = solve_paper(&reversed, &sim.target).unwrap();
    for (a, b) in paper.phases.iter().zip(&back.phases) {
        assert_eq!(a.ahrs_turn.signum(), -b.ahrs_turn.signum());
        assert!((a.axis_n - b.axis_n).norm() < 1e-12);
    }
    assert!(rotation_angle_between(&back.c_t_b, &sim.truth.c_t_b) < 1e-9);
}

/// Number of seeds for the statistics: many, but quick even in an
/// unoptimised build.
const SEEDS: u64 = 200;

/// The figures of the noisy sessions: per seed, degrees.
struct NoisyFigures {
    /// C_t^b error, joint and paper.
    jx: Vec<f64>,
    px: Vec<f64>,
    /// C_g^n error of the pose station, joint and paper.
    jy: Vec<f64>,
    py: Vec<f64>,
    /// C_g^n error of the turntable station, joint.
    jy_tt: Vec<f64>,
    /// Error over claimed sigma: per angle of every station, and per body
    /// axis of C_t^b.
    z_station: Vec<f64>,
    z_body: Vec<f64>,
    /// Per-pose scatter (SD) of yaw, pitch, roll at the pose station.
    scatter_paper: Vec<[f64; 3]>,
    scatter_joint: Vec<[f64; 3]>,
    /// The AHRS noise the joint method estimated.
    tilt: Vec<f64>,
    heading: Vec<f64>,
    /// Rows of these clean sessions called outliers.
    false_outliers: usize,
}

/// Both methods on `seeds` simulated sessions of the setup.
fn noisy_figures(seeds: u64) -> NoisyFigures {
    let (mut jx, mut px, mut jy, mut py, mut jy_tt) = (vec![], vec![], vec![], vec![], vec![]);
    let (mut z_station, mut z_body) = (vec![], vec![]);
    let (mut scatter_paper, mut scatter_joint) = (vec![[0.0; 3]; 0], vec![[0.0; 3]; 0]);
    let (mut tilt, mut heading) = (vec![], vec![]);
    let mut false_outliers = 0;
    for seed in 0..seeds {
        let sim = simulate_session(&SessionSimSpec::paper(1000 + seed));
        let session = sim.to_session();
        let joint = solve_joint(&session, &sim.target, &JointOptions::default()).unwrap();
        let paper = solve_paper(&session, &sim.target).unwrap();
        let truth_x = sim.truth.c_t_b;
        let truth_y = sim.truth.stations[1].1;
        jx.push(deg(rotation_angle_between(&joint.c_t_b, &truth_x)));
        px.push(deg(rotation_angle_between(&paper.c_t_b, &truth_x)));
        jy.push(deg(rotation_angle_between(
            &joint.stations[1].c_g_n,
            &truth_y,
        )));
        py.push(deg(rotation_angle_between(
            &paper.stations[1].c_g_n,
            &truth_y,
        )));
        jy_tt.push(deg(rotation_angle_between(
            &joint.stations[0].c_g_n,
            &sim.truth.stations[0].1,
        )));
        // Honesty: error over claimed sigma, per angle of every station ...
        for (s, st) in joint.stations.iter().enumerate() {
            let t = Table2Angles::from_c_g_n(&sim.truth.stations[s].1);
            let e = [
                st.angles.yaw - t.yaw,
                st.angles.pitch - t.pitch,
                st.angles.roll - t.roll,
            ];
            for (e, sigma) in e.iter().zip(st.sigma) {
                z_station.push(wrap_pi(*e) / sigma);
            }
        }
        // ... and per body axis of C_t^b.
        let e_b = truth_x * so3::log(&(truth_x.transpose() * joint.c_t_b));
        for a in 0..3 {
            z_body.push(e_b[a] / joint.c_t_b_sigma[a]);
        }
        let sd = |st: &[trackfuse_core::calibration::stats::AngleStats; 3]| {
            st.map(|s| deg(s.sd_population))
        };
        scatter_paper.push(sd(&paper.stations[1].stats));
        let (_, js) = trackfuse_core::calibration::stats::table2_statistics(
            &joint.stations[1]
                .per_pose
                .iter()
                .map(|p| p.c_g_n)
                .collect::<Vec<_>>(),
        );
        scatter_joint.push(sd(&js));
        tilt.push(deg(joint.noise.ahrs_tilt));
        heading.push(deg(joint.noise.ahrs_heading));
        false_outliers += joint.outliers.len();
    }
    NoisyFigures {
        jx,
        px,
        jy,
        py,
        jy_tt,
        z_station,
        z_body,
        scatter_paper,
        scatter_joint,
        tilt,
        heading,
        false_outliers,
    }
}

#[test]
fn noisy_sessions_joint_meets_the_targets_beats_the_paper_5x_and_its_sigmas_are_honest() {
    let NoisyFigures {
        jx,
        px,
        jy,
        py,
        jy_tt,
        z_station,
        z_body,
        scatter_paper,
        scatter_joint,
        tilt,
        heading,
        false_outliers,
    } = noisy_figures(SEEDS);
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    let line = |name: &str, v: &[f64]| {
        eprintln!(
            "{name:<34} median {:.4}  p95 {:.4}  max {:.4}  rms {:.4} deg",
            quantile(v, 0.5),
            quantile(v, 0.95),
            v.iter().copied().fold(0.0, f64::max),
            rms(v)
        );
    };
    eprintln!("{SEEDS} noisy sessions (the issue's setup):");
    line("joint C_t^b error", &jx);
    line("paper C_t^b error", &px);
    line("joint C_g^n error, pose station", &jy);
    line("paper C_g^n error, pose station", &py);
    line("joint C_g^n error, turntable stn", &jy_tt);
    for (a, name) in ["yaw", "pitch", "roll"].iter().enumerate() {
        let p: Vec<f64> = scatter_paper.iter().map(|s| s[a]).collect();
        let j: Vec<f64> = scatter_joint.iter().map(|s| s[a]).collect();
        eprintln!(
            "per-pose scatter (SD) {name:<5}: paper median {:.3} (p95 {:.3}), joint median {:.3} (p95 {:.3}) deg; paper's Table 3: 0.029 / 0.233 / 0.171",
            quantile(&p, 0.5),
            quantile(&p, 0.95),
            quantile(&j, 0.5),
            quantile(&j, 0.95)
        );
    }
    eprintln!(
        "error/sigma RMS: station angles {:.3} ({} values), C_t^b axes {:.3}; AHRS noise estimated: tilt median {:.4}, heading median {:.4} deg; outliers in clean sessions {false_outliers}",
        rms(&z_station),
        z_station.len(),
        rms(&z_body),
        quantile(&tilt, 0.5),
        quantile(&heading, 0.5)
    );
    // Targets.
    assert!(
        quantile(&jx, 0.95) <= 0.03,
        "joint C_t^b p95 {}",
        quantile(&jx, 0.95)
    );
    assert!(
        quantile(&jy, 0.95) <= 0.1,
        "joint C_g^n p95 {}",
        quantile(&jy, 0.95)
    );
    for (name, j, p) in [("C_t^b", &jx, &px), ("C_g^n", &jy, &py)] {
        for q in [0.5, 0.95] {
            let ratio = quantile(p, q) / quantile(j, q);
            eprintln!(
                "{name}: paper / joint at the {:.0}th percentile: {ratio:.1}x",
                q * 100.0
            );
            assert!(
                ratio >= 5.0,
                "{name} quantile {q}: paper only {ratio:.2}x worse"
            );
        }
    }
    let (zs, zb) = (rms(&z_station), rms(&z_body));
    assert!(
        (0.8..1.25).contains(&zs),
        "station sigmas dishonest: error/sigma RMS {zs}"
    );
    assert!(
        (0.8..1.25).contains(&zb),
        "C_t^b sigmas dishonest: error/sigma RMS {zb}"
    );
    assert!((quantile(&tilt, 0.5) / 0.05 - 1.0).abs() < 0.1);
    assert!((quantile(&heading, 0.5) / 0.1 - 1.0).abs() < 0.1);
    assert!(
        false_outliers <= 3,
        "{false_outliers} rows of clean sessions called outliers"
    );
}

#[test]
fn outlier_rows_are_named_and_left_out() {
    let mut spec = SessionSimSpec::paper(5);
    spec.faults = vec![
        Fault::BumpedTarget {
            station: 1,
            phase: Phase::Pose,
            step: 5,
            angle_deg: 1.0,
        },
        // In the board's plane: |x_t - o| grows by 0.3 mm, inside the
        // 0.5 mm rigidity tolerance but far outside the tracker noise.
        Fault::MisMeasuredPoint {
            station: 0,
            phase: Phase::TurntableX,
            step: 7,
            point: 1,
            offset_mm: [0.3, 0.0, 0.0],
        },
        // Out of the plane: the distances hardly change, the frame tilts.
        Fault::MisMeasuredPoint {
            station: 0,
            phase: Phase::TurntableZ,
            step: 12,
            point: 2,
            offset_mm: [0.0, 0.0, 0.6],
        },
    ];
    let sim = simulate_session(&spec);
    let dir = scratch("outliers");
    let input = write_session(&dir, &sim);
    let out = calibrate(&args(&input, &dir.join("ALIGN.toml"), Method::Joint)).unwrap();
    let joint = out.joint.as_ref().unwrap();
    let found: Vec<(usize, OutlierKind)> = joint
        .outliers
        .iter()
        .map(|o| (out.parsed.session.rows[o.row].line, o.kind))
        .collect();
    let bumped = line_of(&sim, "poses", Phase::Pose, 5);
    let stretched = line_of(&sim, "turntable", Phase::TurntableX, 7);
    let lifted = line_of(&sim, "turntable", Phase::TurntableZ, 12);
    let mut expected = vec![
        (bumped, OutlierKind::Attitude),
        (stretched, OutlierKind::PointFit),
        (lifted, OutlierKind::Attitude),
    ];
    expected.sort();
    let mut found_sorted = found.clone();
    found_sorted.sort();
    assert_eq!(found_sorted, expected, "{}", out.listing);
    for (line, _) in &expected {
        assert!(
            out.listing.contains(&format!("line {line} ")),
            "listing does not name line {line}:\n{}",
            out.listing
        );
        assert!(
            out.toml
                .contains(&format!("# outlier, left out: line {line} ")),
            "{}",
            out.toml
        );
    }
    assert!(out.listing.contains("station poses, pose step 5"));
    // Left out, they do not spoil the result.
    assert!(deg(rotation_angle_between(&joint.c_t_b, &sim.truth.c_t_b)) < 0.03);
    assert!(
        deg(rotation_angle_between(
            &joint.stations[1].c_g_n,
            &sim.truth.stations[1].1
        )) < 0.1
    );
    assert_eq!(joint.stations[1].poses, 11);
    assert!(out.alignment.stations[1].poses == 11);
}

fn numbers(line: &str) -> Vec<f64> {
    line.split_whitespace()
        .filter_map(|w| w.parse().ok())
        .collect()
}

#[test]
fn the_listing_reproduces_table_2_angles_and_table_3_statistics_from_the_printed_matrices() {
    let poses: Vec<(String, nalgebra::Matrix3<f64>)> = PAPER_TABLE2
        .iter()
        .enumerate()
        .map(|(k, (m, _))| {
            (
                format!("{}", k + 1),
                nalgebra::Matrix3::from_fn(|i, j| m[i][j]),
            )
        })
        .collect();
    let listing = table2_listing(&poses);
    // Table 2: each angle is printed at the end of its matrix row.
    let names = ["Yaw", "Pitch", "Roll"];
    let mut k = 0;
    let mut worst: f64 = 0.0;
    for line in listing
        .lines()
        .filter(|l| names.iter().any(|n| l.trim_end().ends_with(n)) && numbers(l).len() >= 4)
    {
        let v = numbers(line);
        let angle = *v.last().unwrap();
        let printed = PAPER_TABLE2[k / 3].1[k % 3];
        // The printed matrices carry 6 decimals, which fix the angles to a
        // few 1e-4 deg; the paper computed its angles before rounding.
        assert!(
            (angle - printed).abs() <= 5e-4,
            "pose {} {}: {angle} vs {printed}",
            k / 3 + 1,
            names[k % 3]
        );
        worst = worst.max((angle - printed).abs());
        k += 1;
    }
    assert_eq!(k, 36);
    eprintln!("largest difference from the printed Table 2 angles: {worst:.4} deg");
    // Table 3: Max, Min, Average, SD(n), SD(n-1); the paper prints the
    // population deviation for yaw and pitch and the sample one for roll.
    let table3 = listing.split("Table 3").nth(1).unwrap();
    let row = |name: &str| {
        numbers(
            table3
                .lines()
                .find(|l| l.trim_start().starts_with(name))
                .unwrap(),
        )
    };
    let (yaw, pitch, roll) = (row("Yaw"), row("Pitch"), row("Roll"));
    // Max and min as the paper prints them (4 decimals); average and
    // deviations rounded to the paper's 3 decimals.
    let close = |a: f64, b: f64| assert!((a - b).abs() <= 1e-4 + 1e-9, "{a} vs {b}\n{listing}");
    let same3 = |a: f64, b: f64| {
        assert!(
            ((a * 1e3).round() - b * 1e3).abs() < 1e-6,
            "{a} vs {b}\n{listing}"
        )
    };
    close(yaw[0], -40.7212);
    close(yaw[1], -40.8119);
    same3(yaw[2], -40.767);
    same3(yaw[3], 0.029);
    close(pitch[0], 0.5180);
    close(pitch[1], -0.0963);
    same3(pitch[2], 0.155);
    same3(pitch[3], 0.233);
    close(roll[0], 1.9446);
    close(roll[1], 1.4261);
    same3(roll[2], 1.745);
    same3(roll[4], 0.171);
    eprintln!("{listing}");
}

/// A valid session's CSV text, for mutation by the bad-input tests.
fn valid_csv() -> (SimulatedSession, String) {
    let sim = simulate_session(&SessionSimSpec::paper(8));
    let csv = sim.to_csv();
    (sim, csv)
}

fn run_on(name: &str, text: &str, method: Method) -> Result<String, CliError> {
    let dir = scratch(name);
    let input = dir.join("SESSION.csv");
    std::fs::write(&input, text).unwrap();
    calibrate(&args(&input, &dir.join("ALIGN.toml"), method)).map(|o| o.listing)
}

/// Expects exit code 2 and a message containing every needle.
fn expect_bad(name: &str, text: &str, method: Method, needles: &[&str]) {
    let e = run_on(name, text, method).expect_err("the session should be rejected");
    assert_eq!(e.exit_code(), 2, "{e}");
    let msg = e.to_string();
    for n in needles {
        assert!(msg.contains(n), "{name}: {msg:?} lacks {n:?}");
    }
}

fn replace_field(csv: &str, line: usize, field: usize, value: &str) -> String {
    csv.lines()
        .enumerate()
        .map(|(i, l)| {
            if i + 1 == line {
                let mut f: Vec<&str> = l.split(',').collect();
                f[field] = value;
                f.join(",")
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

fn column_of(csv: &str, line: usize, field: usize) -> usize {
    let l = csv.lines().nth(line - 1).unwrap();
    l.split(',').take(field).map(|f| f.len() + 1).sum::<usize>() + 1
}

/// `csv` with the last field of line `line` (1-based) cut off.
fn without_last_field(csv: &str, line: usize) -> String {
    csv.lines()
        .enumerate()
        .map(|(i, s)| {
            if i + 1 == line {
                s.rsplit_once(',').unwrap().0.to_string()
            } else {
                s.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// `csv` with the point x_t of line `line` (1-based) measured on top of o.
fn x_t_on_o(csv: &str, line: usize) -> String {
    let fields: Vec<String> = csv
        .lines()
        .nth(line - 1)
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    let mut moved = csv.to_string();
    for k in 0..3 {
        moved = replace_field(&moved, line, 9 + k, &fields[6 + k]);
    }
    moved
}

/// `csv` without the lines holding `phase` (`,turntable-y,`), but for
/// the lines `keep` (1-based).
fn keeping_of_phase(csv: &str, phase: &str, keep: &[usize]) -> String {
    csv.lines()
        .enumerate()
        .filter(|(i, s)| !s.contains(phase) || keep.contains(&(i + 1)))
        .map(|(_, s)| s)
        .collect::<Vec<_>>()
        .join("\n")
}

/// Every way one row of the valid session `csv` of `sim` can be wrong (a
/// field not a number, not finite, empty, out of range; an unknown phase,
/// a duplicate or fractional step; a field missing; points that are not
/// the rigid target), each refused at the row's line.
fn expect_bad_rows(sim: &SimulatedSession, csv: &str) {
    // A non-number, NaN and inf.
    let l = line_of(sim, "turntable", Phase::TurntableX, 4);
    let col = column_of(csv, l, 6);
    expect_bad(
        "non-number",
        &replace_field(csv, l, 6, "12.3.4"),
        Method::Joint,
        &[&format!("SESSION.csv:{l}:{col}: o_x"), "not a number"],
    );
    expect_bad(
        "nan",
        &replace_field(csv, l, 3, "NaN"),
        Method::Joint,
        &[&format!(":{l}:"), "heading_deg", "not a finite number"],
    );
    expect_bad(
        "inf",
        &replace_field(csv, l, 11, "inf"),
        Method::Paper,
        &[&format!(":{l}:"), "x_z", "not a finite number"],
    );
    expect_bad(
        "empty",
        &replace_field(csv, l, 8, ""),
        Method::Joint,
        &[&format!(":{l}:"), "o_z", "empty"],
    );
    expect_bad(
        "pitch",
        &replace_field(csv, l, 4, "95"),
        Method::Joint,
        &[&format!(":{l}:"), "pitch_deg", "out of range"],
    );
    // An unknown phase.
    expect_bad(
        "phase",
        &replace_field(csv, l, 1, "turntable-w"),
        Method::Joint,
        &[&format!(":{l}:"), "phase", "unknown phase \"turntable-w\""],
    );
    // A duplicate step.
    let first = line_of(sim, "turntable", Phase::TurntableX, 3);
    expect_bad(
        "duplicate",
        &replace_field(csv, l, 2, "3"),
        Method::Joint,
        &[
            &format!(":{l}:"),
            "step",
            &format!(
                "duplicate step 3 of station \"turntable\", phase turntable-x (first on line {first})"
            ),
        ],
    );
    expect_bad(
        "step",
        &replace_field(csv, l, 2, "3.5"),
        Method::Joint,
        &[&format!(":{l}:"), "step", "not an integer"],
    );
    // A row with a field missing.
    expect_bad(
        "short",
        &without_last_field(csv, l),
        Method::Joint,
        &[&format!(":{l}:"), "y_z", "expected 15 fields, found 14"],
    );
    // Points that are not the rigid target: x_t measured on top of o.
    expect_bad(
        "rigid",
        &x_t_on_o(csv, l),
        Method::Joint,
        &[
            &format!(":{l}:"),
            "not the rigid target",
            "|x_t - o| = 0.0000 mm",
            "tolerance 0.500 mm",
        ],
    );
}

#[test]
fn bad_session_files_are_rejected_with_line_column_and_field() {
    let (sim, csv) = valid_csv();
    // A missing column in the header.
    let no_yz = csv.replacen(",y_z", "", 1);
    expect_bad(
        "missing-column",
        &no_yz,
        Method::Joint,
        &["SESSION.csv:2:", "y_z", "missing column"],
    );
    // One field or the points of a row wrong: refused at its line.
    expect_bad_rows(&sim, &csv);
    // A turntable phase with too few rows for a circle.
    let keep: Vec<usize> = (1..=2)
        .map(|s| line_of(&sim, "turntable", Phase::TurntableY, s))
        .collect();
    let few = keeping_of_phase(&csv, ",turntable-y,", &keep);
    for method in [Method::Joint, Method::Paper] {
        expect_bad(
            "few",
            &few,
            method,
            &[
                &format!(":{}:", keep[0]),
                "phase turntable-y of station turntable has 2 row(s); a circle needs at least 3",
            ],
        );
    }
    let dup = csv.replace(",turntable-y,", ",turntable-z-dup,");
    expect_bad(
        "dup-phase",
        &dup,
        Method::Joint,
        &["unknown phase \"turntable-z-dup\""],
    );
    // No header at all, and no rows.
    expect_bad(
        "empty-file",
        "# nothing\n",
        Method::Joint,
        &["no header line"],
    );
    let header_only: String = csv.lines().take(2).collect::<Vec<_>>().join("\n");
    expect_bad("no-rows", &header_only, Method::Joint, &["no data rows"]);
}

#[test]
fn rows_of_a_phase_whose_axis_is_not_vertical_are_rejected() {
    let (sim, csv) = valid_csv();
    // Call the turntable-x rows turntable-z: x_b is vertical, z_b is not.
    let wrong = csv
        .replace(",turntable-z,", ",turntable-q,")
        .replace(",turntable-x,", ",turntable-z,")
        .replace(",turntable-q,", ",turntable-x,");
    let l = line_of(&sim, "turntable", Phase::TurntableX, 1);
    expect_bad(
        "axis",
        &wrong,
        Method::Paper,
        &[
            &format!(":{l}:"),
            "phase turntable-z",
            "z_b axis",
            "from the vertical",
        ],
    );
}

#[test]
fn degenerate_sessions_are_reported_as_unobservable() {
    // Twelve poses all at one attitude (noise only): C_t^b and C_g^n cannot
    // be told apart.
    let (sim, _) = valid_csv();
    let pose_lines: Vec<String> = sim
        .to_csv()
        .lines()
        .filter(|l| l.contains(",pose,"))
        .map(str::to_string)
        .collect();
    let first = pose_lines[0].clone();
    let mut text = String::from(
        "station,phase,step,heading_deg,pitch_deg,roll_deg,o_x,o_y,o_z,x_x,x_y,x_z,y_x,y_y,y_z\n",
    );
    for k in 1..=12 {
        let mut f: Vec<String> = first.split(',').map(str::to_string).collect();
        f[2] = k.to_string();
        // A little AHRS and tracker noise.
        let h: f64 = f[3].parse().unwrap();
        f[3] = format!("{}", h + 0.01 * (k as f64 - 6.0));
        let ox: f64 = f[6].parse().unwrap();
        f[6] = format!("{}", ox + 0.003 * (k % 3) as f64);
        text.push_str(&f.join(","));
        text.push('\n');
    }
    expect_bad(
        "one-attitude",
        &text,
        Method::Joint,
        &["SESSION.csv", "unobservable"],
    );
    // One turntable phase only: every change of attitude is about one axis.
    let one_phase: String = sim
        .to_csv()
        .lines()
        .filter(|l| {
            !l.contains(",turntable-x,") && !l.contains(",turntable-y,") && !l.contains(",pose,")
        })
        .collect::<Vec<_>>()
        .join("\n");
    expect_bad(
        "one-phase",
        &one_phase,
        Method::Joint,
        &["unobservable", "one and the same axis"],
    );
    // The paper method needs all three turntable phases.
    let no_y: String = sim
        .to_csv()
        .lines()
        .filter(|l| !l.contains(",turntable-y,"))
        .collect::<Vec<_>>()
        .join("\n");
    expect_bad("no-y", &no_y, Method::Paper, &["needs a turntable-y phase"]);
    // The joint method does not: two turntable phases and the poses suffice.
    assert!(run_on("no-y-joint", &no_y, Method::Joint).is_ok());
}

#[test]
fn align_toml_loads_in_the_daemon_config_with_full_precision() {
    let sim = simulate_session(&SessionSimSpec::paper(31));
    let dir = scratch("align");
    let input = write_session(&dir, &sim);
    for (method, name) in [(Method::Joint, "joint"), (Method::Paper, "paper")] {
        let output = dir.join(format!("ALIGN-{name}.toml"));
        let mut a = args(&input, &output, method);
        a.report = Some(dir.join(format!("REPORT-{name}.svg")));
        trackfuse::cli::calibrate::run(&a).unwrap();
        let text = std::fs::read_to_string(&output).unwrap();
        assert!(text.contains(&format!("method = \"{name}\"")));
        let file = AlignmentFile::parse(&text, &output).unwrap();
        let out = calibrate(&a).unwrap();
        assert_eq!(file, out.alignment);
        // The daemon's config reads a station of it.
        for station in ["turntable", "poses"] {
            let config = dir.join(format!("config-{name}-{station}.toml"));
            std::fs::write(
                &config,
                format!(
                    "[site]\nlatitude_deg = 39.1\n\n[alignment]\nfile = \"{}\"\nstation = \"{station}\"\n",
                    output.file_name().unwrap().to_str().unwrap()
                ),
            )
            .unwrap();
            let c = trackfuse::config::load(&config).unwrap_or_else(|e| panic!("{e:?}"));
            let expected = file.station(station).unwrap().c_g_n_matrix();
            assert!(
                (c.alignment.c_g_n - expected).amax() < 1e-12,
                "{name} {station}"
            );
            let truth = sim.truth.c_g_n(station).unwrap();
            let limit = if method == Method::Joint { 0.1 } else { 2.0 };
            assert!(deg(rotation_angle_between(&c.alignment.c_g_n, &truth)) < limit);
        }
        // At least 12 significant digits: the file keeps the estimate.
        let (c_t_b, estimate) = match method {
            Method::Joint => (
                file.body.as_ref().unwrap().c_t_b_matrix(),
                out.joint.as_ref().unwrap().c_t_b,
            ),
            Method::Paper => (
                file.body.as_ref().unwrap().c_t_b_matrix(),
                out.paper.as_ref().unwrap().c_t_b,
            ),
            Method::Drive => unreachable!("a session method"),
        };
        assert!((c_t_b - estimate).amax() < 1e-12);
        assert_eq!(file.stations.len(), 2);
        assert_eq!(file.stations[0].poses, 0);
        assert_eq!(file.stations[1].poses, 12);
        for st in &file.stations {
            assert!(st.sigma_deg.yaw > 0.0 && st.sigma_deg.pitch > 0.0 && st.sigma_deg.roll > 0.0);
        }
        if method == Method::Paper {
            assert!(file.body.as_ref().unwrap().orthogonality_residual > 1e-4);
            assert!(out.listing.contains("Table 2") && out.listing.contains("Table 3"));
            assert!(out.listing.contains("misalign"));
        }
        // The report.
        let svg = std::fs::read_to_string(dir.join(format!("REPORT-{name}.svg"))).unwrap();
        assert!(svg.starts_with("<svg"), "{}", &svg[..100.min(svg.len())]);
        assert!(svg.contains("turntable-z (turntable)"));
        assert!(svg.contains("attitude residual per row"));
        assert!(svg.contains("per-pose pitch minus the station"));
        assert!(svg.matches("<circle").count() > 3 * 40 + 2 * 132);
    }
}

#[test]
fn a_rehearsal_session_from_the_simulator_command_calibrates_to_its_truth() {
    let dir = scratch("rehearsal");
    let session = dir.join("SESSION.csv");
    let sim_args = SessionSimArgs {
        session: session.clone(),
        truth: None,
        seed: 4,
        noiseless: false,
        levelled: false,
        placement_tilt_deg: 1.0,
        stops: 40,
        step_deg: 9.0,
        turning: TurningArg::Cw,
        poses: 12,
        bump_pose: Some(3),
        target: None,
    };
    run_session_sim(&sim_args).unwrap();
    let truth: toml::Table =
        toml::from_str(&std::fs::read_to_string(dir.join("SESSION.truth.toml")).unwrap()).unwrap();
    let rows = |v: &toml::Value| -> nalgebra::Matrix3<f64> {
        let r = v.as_array().unwrap();
        nalgebra::Matrix3::from_fn(|i, j| r[i].as_array().unwrap()[j].as_float().unwrap())
    };
    let c_t_b = rows(&truth["body"]["c_t_b"]);
    let out = calibrate(&args(&session, &dir.join("ALIGN.toml"), Method::Joint)).unwrap();
    assert!(
        deg(rotation_angle_between(
            &out.joint.as_ref().unwrap().c_t_b,
            &c_t_b
        )) < 0.03
    );
    let stations = truth["stations"].as_array().unwrap();
    let poses = rows(&stations[1]["c_g_n"]);
    assert!(
        deg(rotation_angle_between(
            &out.alignment.stations[1].c_g_n_matrix(),
            &poses
        )) < 0.1
    );
    // The bumped pose is named.
    assert!(
        out.listing.contains("station poses, pose step 3"),
        "{}",
        out.listing
    );
    let placements = truth["placements"].as_array().unwrap();
    assert_eq!(placements.len(), 3);
    assert!(
        placements
            .iter()
            .all(|p| p["turning"].as_str() == Some("clockwise"))
    );
}

#[test]
fn another_target_geometry_through_the_target_file() {
    let mut spec = SessionSimSpec::paper(9).perfect();
    spec.target = trackfuse_core::calibration::TargetGeometry::new([
        nalgebra::Vector3::new(0.010, 0.005, 0.0),
        nalgebra::Vector3::new(0.070, 0.0, 0.002),
        nalgebra::Vector3::new(0.0, 0.060, -0.001),
    ])
    .unwrap();
    let sim = simulate_session(&spec);
    let dir = scratch("target");
    let input = write_session(&dir, &sim);
    let target = dir.join("TARGET.toml");
    std::fs::write(
        &target,
        "# o, x_t, y_t in t, mm\npoints_mm = [[10, 5, 0], [70, 0, 2], [0, 60, -1]]\n",
    )
    .unwrap();
    // Without the file the points are not the paper's target.
    let e = rejected(calibrate(&args(&input, &dir.join("A.toml"), Method::Joint)));
    assert_eq!(e.exit_code(), 2);
    assert!(e.to_string().contains("not the rigid target"));
    for method in [Method::Joint, Method::Paper] {
        let mut a = args(&input, &dir.join("A.toml"), method);
        a.target = Some(target.clone());
        let out = calibrate(&a).unwrap();
        let c_t_b = out.alignment.body.as_ref().unwrap().c_t_b_matrix();
        assert!(
            rotation_angle_between(&c_t_b, &sim.truth.c_t_b) < 1e-9,
            "{method:?}"
        );
        for (s, (_, truth)) in sim.truth.stations.iter().enumerate() {
            assert!(
                rotation_angle_between(&out.alignment.stations[s].c_g_n_matrix(), truth) < 1e-9
            );
        }
    }
    // A bad target file: line and column of the problem.
    std::fs::write(
        &target,
        "\npoints_mm = [[10, 5], [70, 0, 2], [0, 60, -1]]\n",
    )
    .unwrap();
    let mut a = args(&input, &dir.join("A.toml"), Method::Joint);
    a.target = Some(target.clone());
    let e = rejected(calibrate(&a));
    assert_eq!(e.exit_code(), 2);
    assert!(e.to_string().contains("TARGET.toml:2:"), "{e}");
    std::fs::write(&target, "points_mm = [[0, 0, 0], [1, 0, 0], [2, 0, 0]]\n").unwrap();
    let e = rejected(calibrate(&a));
    assert!(e.to_string().contains("collinear"), "{e}");
}

#[test]
fn crlf_bom_comments_and_any_column_order_are_accepted() {
    let (_, csv) = valid_csv();
    let reference = {
        let dir = scratch("plain");
        let input = dir.join("SESSION.csv");
        std::fs::write(&input, &csv).unwrap();
        calibrate(&args(&input, &dir.join("A.toml"), Method::Joint))
            .unwrap()
            .alignment
    };
    // Swap the station and y_z columns, add comments, CRLF and a BOM.
    let mut text = String::from("\u{feff}");
    for (i, line) in csv.lines().enumerate() {
        if line.starts_with('#') {
            text.push_str(line);
        } else {
            let mut f: Vec<&str> = line.split(',').collect();
            f.swap(0, 14);
            text.push_str(&f.join(" , "));
        }
        text.push_str("\r\n");
        if i % 40 == 7 {
            text.push_str("# a remark in the middle\r\n\r\n");
        }
    }
    let dir = scratch("crlf");
    let input = dir.join("SESSION.csv");
    std::fs::write(&input, &text).unwrap();
    let out = calibrate(&args(&input, &dir.join("A.toml"), Method::Joint)).unwrap();
    assert_eq!(out.alignment, reference);
    // Lines keep their numbers, comments included.
    let bad = text.replacen(" , turntable-z , 5 , ", " , turntable-z , x5 , ", 1);
    std::fs::write(&input, &bad).unwrap();
    let e = rejected(calibrate(&args(&input, &dir.join("A.toml"), Method::Joint)));
    let line = bad.lines().position(|l| l.contains("x5")).unwrap() + 1;
    assert!(
        e.to_string().contains(&format!("SESSION.csv:{line}:")),
        "{e}"
    );
}
