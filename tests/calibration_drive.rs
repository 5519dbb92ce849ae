//! `trackfuse calibrate --method drive` on simulated drives with known
//! truth: the targets of issue 15, part 2 (C_g^n at the 95th percentile
//! at most the turntable joint method's 0.074 deg on the same simulated
//! site, the lever arm within 2 mm, honest sigmas, the refusals and bad
//! input through the real binary).
//!
//! Figures quoted in docs/calibration.md come from
//! `TRACKFUSE_DRIVE_SEEDS=200 cargo test --release --test calibration_drive -- --nocapture`
//! (24 seeds without it).

mod support;
use std::path::Path;
use support::{scratch, trackfuse};
use trackfuse::cli::simulate::write_scenario;
use trackfuse::config::{AlignmentFile, AlignmentMethod};
use trackfuse::sim::scenario::Scenario;
use trackfuse::sim::trajectory::{Lissajous, SpeedProfile, Trajectory};
use trackfuse_core::calibration::drive::{
    DriveError, DriveOptions, DriveSolution, MissingManoeuvre, solve_drive,
};
use trackfuse_core::calibration::stats::{quantile, wrap_pi};
use trackfuse_core::conventions::{Table2Angles, rotation_angle_between};

const SCENARIO: &str = "calibration-drive";

/// What `calibrate --method drive` would be given for a scenario: its
/// site and the lever arm's z from its config.
fn options(scenario: &Scenario) -> DriveOptions {
    DriveOptions {
        lever_arm_z_m: scenario.lever_arm_b.z,
        ..DriveOptions::at_site(&scenario.earth())
    }
}

fn solve(scenario: &Scenario) -> (Result<DriveSolution, DriveError>, Vec<f64>) {
    let sim = scenario.run();
    let bias = sim.bias_b.iter().copied().collect();
    (
        solve_drive(&sim.ahrs, &sim.tracker, &options(scenario)),
        bias,
    )
}

fn seeds() -> u64 {
    std::env::var("TRACKFUSE_DRIVE_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(24)
}

/// Errors against the truth over many simulated drives.
#[derive(Default)]
struct Figures {
    c_g_n_deg: Vec<f64>,
    /// error / sigma of yaw, pitch, roll.
    normalized: [Vec<f64>; 3],
    lever_mm: Vec<f64>,
    lever_normalized: Vec<f64>,
    bias_ug: Vec<f64>,
    bias_normalized: Vec<f64>,
    time_offset_ms: Vec<f64>,
    time_offset_normalized: Vec<f64>,
    sigma_deg: [Vec<f64>; 3],
    /// The largest window's residual RMS over the median window's.
    window_ratio: Vec<f64>,
}

impl Figures {
    fn add(&mut self, scenario: &Scenario, sol: &DriveSolution, bias: &[f64]) {
        self.c_g_n_deg
            .push(rotation_angle_between(&sol.c_g_n, &scenario.c_g_n).to_degrees());
        let truth = Table2Angles::from_c_g_n(&scenario.c_g_n);
        let err = [
            sol.angles.yaw - truth.yaw,
            sol.angles.pitch - truth.pitch,
            sol.angles.roll - truth.roll,
        ]
        .map(wrap_pi);
        for ((e, sigma), (normalized, sigmas)) in err
            .iter()
            .zip(sol.angle_sigma)
            .zip(self.normalized.iter_mut().zip(&mut self.sigma_deg))
        {
            normalized.push(e / sigma);
            sigmas.push(sigma.to_degrees());
        }
        let dl = sol.lever_arm_b - scenario.lever_arm_b;
        self.lever_mm.push(dl.xy().norm() * 1e3);
        for i in 0..2 {
            self.lever_normalized.push(dl[i] / sol.lever_arm_sigma[i]);
        }
        for (i, b) in bias.iter().enumerate() {
            let e = sol.accel_bias_b[i] - b;
            self.bias_ug.push(e.abs() / 9.806_65 * 1e6);
            self.bias_normalized.push(e / sol.accel_bias_sigma[i]);
        }
        let mut rms: Vec<f64> = sol.windows.iter().map(|w| w.rms).collect();
        rms.sort_by(f64::total_cmp);
        self.window_ratio
            .push(rms[rms.len() - 1] / rms[rms.len() / 2]);
        let dt = sol.time_offset_s - scenario.imperfections.tracker_latency_s;
        self.time_offset_ms.push(dt.abs() * 1e3);
        self.time_offset_normalized
            .push(dt / sol.time_offset_sigma_s);
    }
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(0.0, f64::max)
}

#[test]
fn simulated_drives_meet_the_targets_with_honest_sigmas() {
    let mut f = Figures::default();
    let n = seeds();
    for seed in 1000..1000 + n {
        let scenario = Scenario::by_name(SCENARIO, seed).unwrap();
        let (sol, bias) = solve(&scenario);
        let sol = sol.unwrap_or_else(|e| panic!("seed {seed}: {e}"));
        assert!(sol.left_out.is_empty(), "seed {seed}: {:?}", sol.left_out);
        f.add(&scenario, &sol, &bias);
    }
    let p95 = quantile(&f.c_g_n_deg, 0.95);
    let z: [f64; 3] = std::array::from_fn(|i| rms(&f.normalized[i]));
    let sig: [f64; 3] = std::array::from_fn(|i| quantile(&f.sigma_deg[i], 0.5));
    println!(
        "{n} drives of 180 s (seeds 1000..{}): C_g^n error median {:.4} deg, 95th pct {p95:.4} deg, max {:.4} deg",
        1000 + n - 1,
        quantile(&f.c_g_n_deg, 0.5),
        max(&f.c_g_n_deg)
    );
    println!(
        "  median 1-sigma yaw {:.4} pitch {:.4} roll {:.4} deg; error / sigma RMS yaw {:.3} pitch {:.3} roll {:.3}",
        sig[0], sig[1], sig[2], z[0], z[1], z[2]
    );
    println!(
        "  lever arm (horizontal) error max {:.3} mm, RMS {:.3} mm, error / sigma RMS {:.3}",
        max(&f.lever_mm),
        rms(&f.lever_mm),
        rms(&f.lever_normalized)
    );
    println!(
        "  accelerometer bias error RMS {:.1} ug, max {:.1} ug, error / sigma RMS {:.3}",
        rms(&f.bias_ug),
        max(&f.bias_ug),
        rms(&f.bias_normalized)
    );
    println!(
        "  time offset (3 ms simulated) error RMS {:.3} ms, max {:.3} ms, error / sigma RMS {:.3}",
        rms(&f.time_offset_ms),
        max(&f.time_offset_ms),
        rms(&f.time_offset_normalized)
    );
    println!(
        "  largest window residual RMS / median: up to {:.2}",
        max(&f.window_ratio)
    );
    assert!(p95 <= 0.074, "C_g^n 95th percentile {p95} deg");
    assert!(max(&f.lever_mm) <= 2.0, "lever arm {} mm", max(&f.lever_mm));
    for (name, z) in ["yaw", "pitch", "roll"].iter().zip(z) {
        assert!((0.6..=1.6).contains(&z), "{name}: error / sigma RMS {z}");
    }
    for (name, z) in [
        ("lever arm", rms(&f.lever_normalized)),
        ("bias", rms(&f.bias_normalized)),
        ("time offset", rms(&f.time_offset_normalized)),
    ] {
        assert!((0.5..=1.8).contains(&z), "{name}: error / sigma RMS {z}");
    }
}

#[test]
fn a_gross_tracker_error_leaves_its_window_out() {
    let mut scenario = Scenario::by_name(SCENARIO, 11).unwrap();
    scenario.sensors.outliers = vec![(60.3, nalgebra::Vector3::new(0.05, 0.0, 0.0))];
    let (sol, _) = solve(&scenario);
    let sol = sol.unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(sol.left_out.len(), 1, "{:?}", sol.left_out);
    let w = sol.left_out[0];
    println!(
        "left out: {w:?}, {:.1} times the median",
        w.rms / w.median_rms
    );
    assert!(w.start_s <= 60.3 && 60.3 <= w.end_s, "{w:?}");
    assert!(w.rms > 6.0 * w.median_rms);
    let e = rotation_angle_between(&sol.c_g_n, &scenario.c_g_n).to_degrees();
    assert!(e < 0.074, "{e} deg");
}

/// The calibration drive's scenario with another trajectory, 60 s.
fn with_trajectory(trajectory: Trajectory) -> Scenario {
    Scenario {
        duration_s: 60.0,
        trajectory,
        ..Scenario::by_name(SCENARIO, 7).unwrap()
    }
}

/// A straight line at 1 m/s from the start (a Lissajous figure so slow
/// that it does not bend: under 1 um over the drive).
fn straight() -> Scenario {
    let base = Scenario::by_name(SCENARIO, 7).unwrap();
    with_trajectory(Trajectory {
        path: Lissajous {
            ax: 1.0e4,
            wx: 0.8e-4,
            phx: 0.0,
            ay: 1.0e4,
            wy: 0.6e-4,
            phy: 0.0,
        },
        speed: SpeedProfile {
            initial_rate: 1.0,
            changes: Vec::new(),
        },
        ..base.trajectory
    })
}

fn standing() -> Scenario {
    let base = Scenario::by_name(SCENARIO, 7).unwrap();
    with_trajectory(Trajectory {
        speed: SpeedProfile {
            initial_rate: 0.0,
            changes: Vec::new(),
        },
        ..base.trajectory
    })
}

#[test]
fn a_straight_drive_at_constant_speed_is_refused_naming_the_manoeuvres() {
    let (r, _) = solve(&straight());
    let e = r.expect_err("refused");
    let DriveError::Unobservable { missing, .. } = &e else {
        panic!("{e}");
    };
    assert_eq!(
        missing,
        &[MissingManoeuvre::Accelerations, MissingManoeuvre::Turns],
        "{e}"
    );
}

#[test]
fn standing_still_is_refused() {
    let (r, _) = solve(&standing());
    let e = r.expect_err("refused");
    assert!(matches!(e, DriveError::NoMotion { .. }), "{e}");
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// `calibrate --method drive` on the recording in `dir`; (exit code,
/// stdout, stderr).
fn calibrate_drive(dir: &Path, extra: &[&str]) -> (i32, String, String) {
    let (a, t, c, o) = (
        dir.join("A.csv"),
        dir.join("T.csv"),
        dir.join("config.toml"),
        dir.join("ALIGN.toml"),
    );
    let mut args = vec![
        "calibrate",
        "--method",
        "drive",
        "--ahrs",
        s(&a),
        "--tracker",
        s(&t),
        "--config",
        s(&c),
        "--output",
        s(&o),
    ];
    args.extend(extra);
    let out = trackfuse(&args);
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn the_binary_rehearses_a_drive_and_check_config_reads_the_result() {
    let dir = scratch("drive-binary");
    let sim = trackfuse(&[
        "simulate",
        "--scenario",
        SCENARIO,
        "--out",
        s(&dir),
        "--seed",
        "5",
    ]);
    assert!(
        sim.status.success(),
        "{}",
        String::from_utf8_lossy(&sim.stderr)
    );
    let report = dir.join("R.svg");
    let (code, stdout, stderr) =
        calibrate_drive(&dir, &["--report", s(&report), "--station", "hall"]);
    assert_eq!(code, 0, "{stderr}");
    assert!(
        stdout.contains("What each manoeuvre contributed"),
        "{stdout}"
    );
    let svg = std::fs::read_to_string(&report).unwrap();
    assert!(svg.contains("what each manoeuvre contributed"));
    let file = AlignmentFile::load(&dir.join("ALIGN.toml")).unwrap();
    assert_eq!(file.method, AlignmentMethod::Drive);
    assert!(file.body.is_none());
    let drive = file.drive.as_ref().expect("[drive]");
    let truth = Scenario::by_name(SCENARIO, 5).unwrap();
    let c_g_n = file.station("hall").unwrap().c_g_n_matrix();
    assert!(rotation_angle_between(&c_g_n, &truth.c_g_n).to_degrees() < 0.074);
    assert!((drive.lever_arm_m[0] - truth.lever_arm_b.x).abs() < 2e-3);
    assert!(
        (drive.time_offset_ms - 3.0).abs() < 1.0,
        "{}",
        drive.time_offset_ms
    );
    // A config using the file passes check-config.
    let config = std::fs::read_to_string(dir.join("config.toml")).unwrap();
    let start = config.find("[alignment]").unwrap();
    let end = start + config[start..].find("\n\n").unwrap();
    let config = format!(
        "{}[alignment]\nfile = \"ALIGN.toml\"\nstation = \"hall\"{}",
        &config[..start],
        &config[end..]
    );
    let path = dir.join("with-align.toml");
    std::fs::write(&path, config).unwrap();
    let check = trackfuse(&["check-config", s(&path)]);
    assert!(
        check.status.success(),
        "{}",
        String::from_utf8_lossy(&check.stderr)
    );
}

#[test]
fn the_binary_refuses_unobservable_drives_and_bad_input_with_exit_2() {
    let dir = scratch("drive-refusals");
    write_scenario(&straight(), &dir.join("straight")).unwrap();
    let (code, _, stderr) = calibrate_drive(&dir.join("straight"), &[]);
    println!("straight drive: {stderr}");
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("straight/A.csv and")
            && stderr.contains("no accelerations")
            && stderr.contains("starts and stops")
            && stderr.contains("no turns"),
        "{stderr}"
    );
    assert!(!dir.join("straight/ALIGN.toml").exists());

    write_scenario(&standing(), &dir.join("standing")).unwrap();
    let (code, _, stderr) = calibrate_drive(&dir.join("standing"), &[]);
    println!("standing still: {stderr}");
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("standing/T.csv: no motion") && stderr.contains("standing still"),
        "{stderr}"
    );

    // Too few fixes: the first 100 rows of the tracker's file.
    let few = dir.join("few");
    write_scenario(&standing(), &few).unwrap();
    let text = std::fs::read_to_string(few.join("T.csv")).unwrap();
    let head: Vec<&str> = text.lines().take(103).collect();
    std::fs::write(few.join("T.csv"), head.join("\n") + "\n").unwrap();
    let (code, _, stderr) = calibrate_drive(&few, &[]);
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains("few/T.csv: too few tracker fixes"),
        "{stderr}"
    );

    // Unsorted times: two rows swapped, an error at the line.
    let unsorted = dir.join("unsorted");
    write_scenario(&standing(), &unsorted).unwrap();
    let text = std::fs::read_to_string(unsorted.join("A.csv")).unwrap();
    let mut lines: Vec<&str> = text.lines().collect();
    let k = lines.iter().position(|l| l.starts_with("t_s")).unwrap() + 10;
    lines.swap(k, k + 1);
    std::fs::write(unsorted.join("A.csv"), lines.join("\n") + "\n").unwrap();
    let (code, _, stderr) = calibrate_drive(&unsorted, &[]);
    assert_eq!(code, 2, "{stderr}");
    assert!(
        stderr.contains(&format!("unsorted/A.csv:{}:", k + 2)),
        "{stderr}"
    );
}

#[test]
fn the_command_line_needs_the_inputs_of_its_method() {
    let dir = scratch("drive-usage");
    let out = dir.join("ALIGN.toml");
    // A session method without --input, a drive without --ahrs, a drive
    // with --input, drive flags without the drive, an output over an
    // input: usage errors, exit 2.
    let ahrs = dir.join("A.csv");
    for args in [
        vec![
            "calibrate",
            "--method",
            "drive",
            "--ahrs",
            s(&ahrs),
            "--tracker",
            "T.csv",
            "--config",
            "C.toml",
            "--output",
            s(&ahrs),
        ],
        vec!["calibrate", "--output", s(&out)],
        vec!["calibrate", "--method", "drive", "--output", s(&out)],
        vec![
            "calibrate",
            "--method",
            "drive",
            "--input",
            "S.csv",
            "--ahrs",
            "A.csv",
            "--tracker",
            "T.csv",
            "--config",
            "C.toml",
            "--output",
            s(&out),
        ],
        vec![
            "calibrate",
            "--ahrs",
            "A.csv",
            "--tracker",
            "T.csv",
            "--config",
            "C.toml",
            "--output",
            s(&out),
        ],
    ] {
        let r = trackfuse(&args);
        assert_eq!(
            r.status.code(),
            Some(2),
            "{args:?}: {}",
            String::from_utf8_lossy(&r.stderr)
        );
    }
    assert!(!out.exists());
}
