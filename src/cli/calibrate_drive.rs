//! `trackfuse calibrate --method drive --ahrs A.csv --tracker T.csv
//! --config CONFIG.toml --output ALIGN.toml [--report REPORT.svg]
//! [--station NAME]`: one station's `C_g^n` (and the lever arm, the
//! accelerometer bias and the tracker's time offset) from a recording of a
//! drive with the beam visible (method in `docs/calibration.md`).

use super::calibrate_output::{alignment_station, fmt_matrix, with_comments};
use crate::config::{AlignmentDrive, AlignmentFile, AlignmentMethod};
use crate::error::CliError;
use crate::files::{AhrsReader, TrackerReader};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use trackfuse_core::calibration::drive::{
    DriveError, DriveOptions, DriveSolution, DriveSource, solve_drive,
};
use trackfuse_core::conventions::rotation_angle_between;
use trackfuse_core::earth::Earth;
use trackfuse_core::samples::{AhrsSample, TrackerReport};

/// The most AHRS samples (or tracker reports) read: 2 million is 83
/// minutes at 400 Hz, far more than a calibration drive, and what the
/// solver holds in memory (about 380 bytes per AHRS sample) stays under
/// 1 GB.
pub const MAX_DRIVE_ROWS: usize = 2_000_000;

/// What `calibrate --method drive` is given.
#[derive(Debug, Clone)]
pub struct DriveArgs {
    pub ahrs: PathBuf,
    pub tracker: PathBuf,
    pub config: PathBuf,
    /// The station name written to ALIGN.toml.
    pub station: String,
    /// Whether to draw the report.
    pub report: bool,
}

/// The drive's inputs, read.
pub struct DriveRecording {
    pub ahrs: Vec<AhrsSample>,
    pub tracker: Vec<TrackerReport>,
    pub options: DriveOptions,
}

/// What `calibrate --method drive` produces, before it is written.
pub struct DriveOutput {
    pub alignment: AlignmentFile,
    pub toml: String,
    pub listing: String,
    pub report_svg: Option<String>,
    pub solution: DriveSolution,
}

fn too_many(path: &Path) -> CliError {
    CliError::Usage(format!(
        "{}: more than {MAX_DRIVE_ROWS} rows, the most a drive may have (it is held in memory)",
        path.display()
    ))
}

fn cannot_open(path: &Path, e: &std::io::Error) -> CliError {
    CliError::Usage(format!("{}: cannot read: {e}", path.display()))
}

/// Reads A.csv: every sample, stopping at the first bad line.
pub fn read_ahrs(path: &Path) -> Result<Vec<AhrsSample>, CliError> {
    let mut reader = AhrsReader::open(path).map_err(|e| cannot_open(path, &e))?;
    let mut samples = Vec::new();
    while let Some(s) = reader.next_sample() {
        if samples.len() == MAX_DRIVE_ROWS {
            return Err(too_many(path));
        }
        samples.push(s.map_err(|e| CliError::Input(vec![e]))?);
    }
    Ok(samples)
}

/// Reads T.csv: every report, stopping at the first bad line.
pub fn read_tracker(path: &Path) -> Result<Vec<TrackerReport>, CliError> {
    let mut reader = TrackerReader::open(path).map_err(|e| cannot_open(path, &e))?;
    let mut reports = Vec::new();
    while let Some(r) = reader.next_report() {
        if reports.len() == MAX_DRIVE_ROWS {
            return Err(too_many(path));
        }
        reports.push(r.map_err(|e| CliError::Input(vec![e]))?);
    }
    Ok(reports)
}

/// Reads the recording and what the config says of the site and of the
/// lever arm's vertical component.
pub fn read_recording(
    ahrs: &Path,
    tracker: &Path,
    config: &Path,
) -> Result<DriveRecording, CliError> {
    let config = crate::config::load(config).map_err(CliError::Input)?;
    let site = &config.site;
    let earth = Earth::new(
        site.latitude_deg.to_radians(),
        site.height_m,
        site.gravity_mps2,
    );
    let options = DriveOptions {
        lever_arm_z_m: config.fusion.lever_arm_m.z,
        ..DriveOptions::at_site(&earth)
    };
    Ok(DriveRecording {
        ahrs: read_ahrs(ahrs)?,
        tracker: read_tracker(tracker)?,
        options,
    })
}

/// A drive problem as the CLI's error (exit code 2), naming the file it is
/// about, or both when it is about the drive as a whole.
fn drive_error(e: &DriveError, ahrs: &Path, tracker: &Path) -> CliError {
    let file = match e {
        DriveError::TooFewAhrsSamples { .. }
        | DriveError::Unsorted {
            source: DriveSource::Ahrs,
            ..
        } => ahrs.display().to_string(),
        DriveError::TooFewFixes { .. }
        | DriveError::NoMotion { .. }
        | DriveError::Unsorted {
            source: DriveSource::Tracker,
            ..
        } => tracker.display().to_string(),
        _ => format!("{} and {}", ahrs.display(), tracker.display()),
    };
    CliError::Usage(format!("{file}: {e}"))
}

/// Runs the drive calibration and prepares every output, writing nothing.
pub fn calibrate_drive(args: &DriveArgs) -> Result<DriveOutput, CliError> {
    let rec = read_recording(&args.ahrs, &args.tracker, &args.config)?;
    calibrate_recording(args, &rec)
}

/// [`calibrate_drive`] on a recording already read.
pub fn calibrate_recording(
    args: &DriveArgs,
    rec: &DriveRecording,
) -> Result<DriveOutput, CliError> {
    let (ahrs, tracker) = (args.ahrs.as_path(), args.tracker.as_path());
    let sol = solve_drive(&rec.ahrs, &rec.tracker, &rec.options)
        .map_err(|e| drive_error(&e, ahrs, tracker))?;
    let station = alignment_station(&args.station, &sol.c_g_n, &sol.angles, sol.angle_sigma, 0);
    let alignment = AlignmentFile {
        method: AlignmentMethod::Drive,
        body: None,
        stations: vec![station],
        drive: Some(AlignmentDrive {
            lever_arm_m: sol.lever_arm_b.into(),
            lever_arm_sigma_m: sol.lever_arm_sigma.into(),
            accel_bias_mps2: sol.accel_bias_b.into(),
            accel_bias_sigma_mps2: sol.accel_bias_sigma.into(),
            time_offset_ms: sol.time_offset_s * 1e3,
            time_offset_sigma_ms: sol.time_offset_sigma_s * 1e3,
        }),
    };
    let mut comments = vec![format!(
        "# drive {} ({} samples) and {} ({} fixes used in {} windows), method drive",
        ahrs.display(),
        rec.ahrs.len(),
        tracker.display(),
        sol.fixes_used,
        sol.windows.len()
    )];
    for line in left_out_lines(&sol) {
        comments.push(format!("# window left out: {line}"));
    }
    let toml = with_comments(&alignment.to_toml_string(), &comments);
    let mut listing = String::new();
    let _ = writeln!(
        listing,
        "trackfuse calibrate: method drive, {} ({} samples), {} ({} reports)\n",
        ahrs.display(),
        rec.ahrs.len(),
        tracker.display(),
        rec.tracker.len()
    );
    listing.push_str(&drive_listing(&args.station, &sol));
    let report_svg = match args.report {
        false => None,
        true => Some(
            super::calibrate_drive_report::render(&rec.tracker, &sol, ahrs)
                .map_err(|e| CliError::Runtime(anyhow::anyhow!("drawing the report: {e}")))?,
        ),
    };
    Ok(DriveOutput {
        alignment,
        toml,
        listing,
        report_svg,
        solution: sol,
    })
}

/// The windows left out as outliers, one line each.
fn left_out_lines(sol: &DriveSolution) -> Vec<String> {
    sol.left_out
        .iter()
        .map(|w| {
            format!(
                "{:.2} s to {:.2} s ({} fixes): residual RMS {:.3} mm, {:.1} times the median window's: a gross tracker error or a jolt?",
                w.start_s,
                w.end_s,
                w.fixes,
                w.rms * 1e3,
                w.rms / w.median_rms
            )
        })
        .collect()
}

/// What `calibrate --method drive` prints.
pub fn drive_listing(station: &str, sol: &DriveSolution) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "Drive: {}", sol.manoeuvres);
    let _ = writeln!(
        s,
        "{} fixes in {} windows; residual RMS x {:.3} y {:.3} z {:.3} mm (n)",
        sol.fixes_used,
        sol.windows.len(),
        sol.rms.x * 1e3,
        sol.rms.y * 1e3,
        sol.rms.z * 1e3
    );
    if sol.left_out.is_empty() {
        let _ = writeln!(s, "No window left out as an outlier.");
    } else {
        let _ = writeln!(
            s,
            "Windows left out as outliers (times from the first AHRS sample):"
        );
        for line in left_out_lines(sol) {
            let _ = writeln!(s, "  {line}");
        }
    }
    let _ = writeln!(
        s,
        "Closed-form start {:.4} deg from the solution; {} Gauss-Newton iterations",
        rotation_angle_between(&sol.start_c_g_n, &sol.c_g_n).to_degrees(),
        sol.iterations
    );
    let _ = writeln!(s, "\nStation {station}: C_g^n:");
    s.push_str(&fmt_matrix(&sol.c_g_n, "  ", 12));
    let d = sol.angles.to_deg();
    let sg = sol.angle_sigma.map(f64::to_degrees);
    let _ = writeln!(
        s,
        "  yaw {:.6} +- {:.4}, pitch {:.6} +- {:.4}, roll {:.6} +- {:.4} deg (1 sigma)",
        d[0], sg[0], d[1], sg[1], d[2], sg[2]
    );
    let (l, ls) = (sol.lever_arm_b * 1e3, sol.lever_arm_sigma * 1e3);
    let _ = writeln!(
        s,
        "Lever arm (reflector from the accelerometer centre, b): x {:.2} +- {:.2}, y {:.2} +- {:.2} mm, z {:.2} mm (as configured)",
        l.x, ls.x, l.y, ls.y, l.z
    );
    let (b, bs) = (
        sol.accel_bias_b / 9.806_65 * 1e3,
        sol.accel_bias_sigma / 9.806_65 * 1e3,
    );
    let _ = writeln!(
        s,
        "Accelerometer bias (b): x {:+.3} +- {:.3}, y {:+.3} +- {:.3}, z {:+.3} +- {:.3} mg",
        b.x, bs.x, b.y, bs.y, b.z, bs.z
    );
    let _ = writeln!(
        s,
        "Tracker time offset: {:+.3} +- {:.3} ms (a fix stamped t saw the reflector at t minus this)",
        sol.time_offset_s * 1e3,
        sol.time_offset_sigma_s * 1e3
    );
    let _ = writeln!(
        s,
        "\nWhat each manoeuvre contributed (share of what is known of each angle):"
    );
    let _ = writeln!(
        s,
        "  {:<14} {:>7} {:>7} {:>7} {:>7}",
        "", "windows", "yaw", "pitch", "roll"
    );
    for (kind, n, share) in sol.shares_by_kind() {
        let _ = writeln!(
            s,
            "  {:<14} {:>7} {:>6.1}% {:>6.1}% {:>6.1}%",
            kind.as_str(),
            n,
            share[0] * 100.0,
            share[1] * 100.0,
            share[2] * 100.0
        );
    }
    s
}
