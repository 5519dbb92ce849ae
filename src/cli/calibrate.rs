//! `trackfuse calibrate --input SESSION.csv --output ALIGN.toml
//! [--method joint|paper] [--report REPORT.svg] [--target TARGET.toml]`:
//! `C_t^b` and every station's `C_g^n` from a calibration session
//! (formats and method in `docs/calibration.md`); `--method drive` takes a
//! drive's A.csv and T.csv instead (`calibrate_drive.rs`).

use super::calibrate_output::{alignment_station, fmt_matrix, with_comments};
use super::calibrate_session::file_error;
pub use super::calibrate_session::{COLUMNS, ParsedSession, parse_session};
use crate::config::{
    AlignmentBody, AlignmentFile, AlignmentMethod, Bounds, line_column, matrix_to_rows,
};
use crate::error::{CliError, InputError};
use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use trackfuse_core::calibration::joint::{JointOptions, JointSolution, OutlierKind, solve_joint};
use trackfuse_core::calibration::paper::{PaperSolution, solve_paper};
use trackfuse_core::calibration::stats::{AngleStats, table2_statistics};
use trackfuse_core::calibration::{CalibrationError, TargetGeometry, validate};
use trackfuse_core::conventions::rotation_angle_between;

/// Which estimator `calibrate` runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    /// All rows together by least squares on SO(3) (the default).
    Joint,
    /// The paper's turntable method, step by step.
    Paper,
    /// One station's C_g^n from a drive's A.csv and T.csv.
    Drive,
}

impl Method {
    fn alignment_method(self) -> AlignmentMethod {
        match self {
            Method::Joint => AlignmentMethod::Joint,
            Method::Paper => AlignmentMethod::Paper,
            Method::Drive => AlignmentMethod::Drive,
        }
    }
}

/// `trackfuse calibrate`.
#[derive(Debug, Clone, clap::Args)]
pub struct CalibrateArgs {
    /// The calibration session (SESSION.csv, docs/calibration.md); not
    /// with --method drive.
    #[arg(long, value_name = "SESSION.csv", required_unless_present = "ahrs")]
    pub input: Option<PathBuf>,
    /// Where to write the alignment file.
    #[arg(long, value_name = "ALIGN.toml")]
    pub output: PathBuf,
    /// Estimator: `joint` (all rows by least squares), `paper` (the
    /// paper's turntable method, with its Table 2 / Table 3 listing) or
    /// `drive` (C_g^n from a drive's A.csv and T.csv).
    #[arg(long, value_enum, default_value_t = Method::Joint)]
    pub method: Method,
    /// --method drive: the drive's AHRS recording (A.csv, docs/replay.md).
    #[arg(
        long,
        value_name = "A.csv",
        required_if_eq("method", "drive"),
        conflicts_with = "input"
    )]
    pub ahrs: Option<PathBuf>,
    /// --method drive: the drive's tracker recording (T.csv), the beam visible.
    #[arg(
        long,
        value_name = "T.csv",
        required_if_eq("method", "drive"),
        conflicts_with = "input"
    )]
    pub tracker: Option<PathBuf>,
    /// --method drive: the config the drive was recorded with: its [site]
    /// (gravity, Earth rate) and fusion.lever_arm_m's z (not estimated).
    #[arg(
        long,
        value_name = "CONFIG.toml",
        required_if_eq("method", "drive"),
        conflicts_with = "input"
    )]
    pub config: Option<PathBuf>,
    /// --method drive: the station name written to ALIGN.toml.
    #[arg(long, value_name = "NAME", default_value = "drive")]
    pub station: String,
    /// Also draw an SVG report: circles, residuals per row, per-pose
    /// scatter (a drive: the track, residuals over it, what each manoeuvre
    /// contributed).
    #[arg(long, value_name = "REPORT.svg")]
    pub report: Option<PathBuf>,
    /// Target geometry (TOML `points_mm = [[..], [..], [..]]`: o, x_t, y_t in
    /// t); default: the paper's Table 1.
    #[arg(long, value_name = "TARGET.toml")]
    pub target: Option<PathBuf>,
    /// A row whose three point distances differ from the target geometry's
    /// by more than this is rejected as not a rigid target, [0.001, 100] mm.
    #[arg(long, value_name = "MM", default_value_t = 0.5, value_parser = super::number_in(RIGID_TOLERANCE_MM))]
    pub rigid_tolerance_mm: f64,
    /// Joint method: rows whose normalised residual exceeds this are named
    /// and left out, [1, 1000].
    #[arg(long, value_name = "SIGMA", default_value_t = 5.0, value_parser = super::number_in(OUTLIER_SIGMA))]
    pub outlier_sigma: f64,
}

/// `--rigid-tolerance-mm`.
pub const RIGID_TOLERANCE_MM: Bounds = Bounds::closed(0.001, 100.0, "mm");

/// `--outlier-sigma`: below 1 sigma most good rows would be outliers.
pub const OUTLIER_SIGMA: Bounds = Bounds::closed(1.0, 1000.0, "");

/// Parses a target geometry file: `points_mm = [[..], [..], [..]]`.
pub fn parse_target(text: &str, path: &Path) -> Result<TargetGeometry, Vec<InputError>> {
    #[derive(Deserialize)]
    #[serde(deny_unknown_fields)]
    struct TargetFile {
        points_mm: toml::Spanned<[[f64; 3]; 3]>,
    }
    let file: TargetFile = toml::from_str(text).map_err(|e| {
        let (line, col) = line_column(text, e.span().map_or(0, |s| s.start));
        vec![file_error(
            path,
            line,
            col,
            "points_mm",
            e.message().to_string(),
        )]
    })?;
    let (line, col) = line_column(text, file.points_mm.span().start);
    let p = file.points_mm.get_ref();
    if p.iter().flatten().any(|v| !v.is_finite()) {
        return Err(vec![file_error(
            path,
            line,
            col,
            "points_mm",
            "every coordinate must be a finite number".into(),
        )]);
    }
    let points = p.map(|q| Vector3::from(q) * 1e-3);
    TargetGeometry::new(points).ok_or_else(|| {
        vec![file_error(
            path,
            line,
            col,
            "points_mm",
            "the three points are collinear or coincident; they do not define a frame".into(),
        )]
    })
}

/// The largest session file read, bytes: hundreds of rows are a session,
/// 16 MiB is about 100 000.
pub const MAX_SESSION_BYTES: u64 = 16 << 20;

fn read_text(path: &Path, max_bytes: u64) -> Result<String, CliError> {
    crate::files::read_text_bounded(path, max_bytes)
        .map_err(|e| CliError::Input(vec![file_error(path, 1, 1, "", e)]))
}

/// Reads `--target`, or the paper's Table 1 without one.
pub fn read_target(path: Option<&Path>) -> Result<TargetGeometry, CliError> {
    match path {
        None => Ok(TargetGeometry::paper()),
        Some(p) => {
            parse_target(&read_text(p, crate::files::MAX_CONFIG_BYTES)?, p).map_err(CliError::Input)
        }
    }
}

/// The column a located calibration error is reported at: the points for a
/// degenerate row, else the phase.
fn error_field(e: &CalibrationError) -> usize {
    match e {
        CalibrationError::DegenerateRow { .. } => 6,
        _ => 1,
    }
}

/// Turns a calibration failure into the CLI's error (exit code 2): at the
/// row's line when it has one, else naming the file.
fn calibration_error(parsed: &ParsedSession, e: &CalibrationError) -> CliError {
    match e.row() {
        Some(row) => CliError::Input(vec![parsed.error_at(row, error_field(e), e.to_string())]),
        None => CliError::Usage(format!("{}: {e}", parsed.path.display())),
    }
}

/// Everything `calibrate` produces, before it is written anywhere.
#[derive(Debug, Clone)]
pub struct CalibrationOutput {
    pub alignment: AlignmentFile,
    /// ALIGN.toml as written (the alignment file plus comment lines).
    pub toml: String,
    /// What `calibrate` prints.
    pub listing: String,
    /// The SVG report, when `--report` is given.
    pub report_svg: Option<String>,
    pub paper: Option<PaperSolution>,
    pub joint: Option<JointSolution>,
    pub parsed: ParsedSession,
}

/// The paper's Table 2 (each pose's `C_g^n` and its Euler angles) and
/// Table 3 (max, min, average, standard deviations) for `C_g^n` matrices
/// labelled by pose. The angles follow the Table 2 rule applied to each
/// matrix as given, so the paper's own printed matrices reproduce its
/// printed angles and statistics. Both deviations are listed: the paper
/// quotes the population deviation for yaw and pitch and the sample
/// deviation for roll.
pub fn table2_listing(poses: &[(String, Matrix3<f64>)]) -> String {
    let matrices: Vec<Matrix3<f64>> = poses.iter().map(|p| p.1).collect();
    let (angles, stats) = table2_statistics(&matrices);
    let mut s = String::new();
    let _ = writeln!(s, "Table 2: per-pose C_g^n and Euler angles (deg)");
    let _ = writeln!(
        s,
        "  {:>12}  {:>10} {:>10} {:>10}  {:>10}",
        "No.", "", "matrix", "", "angle"
    );
    let names = ["Yaw", "Pitch", "Roll"];
    for ((label, m), a) in poses.iter().zip(&angles) {
        let d = a.to_deg();
        for i in 0..3 {
            let _ = writeln!(
                s,
                "  {:>12}  {:>10.6} {:>10.6} {:>10.6}  {:>10.4} {}",
                if i == 0 { label.as_str() } else { "" },
                m[(i, 0)],
                m[(i, 1)],
                m[(i, 2)],
                d[i],
                names[i]
            );
        }
    }
    s.push_str(&table3_listing(&stats));
    s
}

/// Table 3 alone: max, min, average and both standard deviations of the
/// per-pose yaw, pitch and roll.
pub fn table3_listing(stats: &[AngleStats; 3]) -> String {
    let mut s = String::new();
    let names = ["Yaw", "Pitch", "Roll"];
    let _ = writeln!(s, "Table 3: statistics of the Euler angles (deg)");
    let _ = writeln!(
        s,
        "  {:<6} {:>10} {:>10} {:>10} {:>10} {:>10}",
        "Name", "Max", "Min", "Average", "SD(n)", "SD(n-1)"
    );
    for (name, st) in names.iter().zip(stats) {
        let st = st.to_deg();
        let _ = writeln!(
            s,
            "  {:<6} {:>10.4} {:>10.4} {:>10.5} {:>10.5} {:>10.5}",
            name, st.max, st.min, st.mean, st.sd_population, st.sd_sample
        );
    }
    s
}

fn paper_listing(parsed: &ParsedSession, sol: &PaperSolution) -> String {
    let session = &parsed.session;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Turntable axes: circles traced by o, signed by the turning sense"
    );
    let _ = writeln!(
        s,
        "  {:<12} {:<12} {:>4} {:>11} {:>8} {:>11} {:>11} {:>10}   b axis in n",
        "phase", "station", "rows", "radius_mm", "rms_um", "ahrs_deg", "points_deg", "misalign"
    );
    for f in &sol.phases {
        let a = f.axis_n;
        let _ = writeln!(
            s,
            "  {:<12} {:<12} {:>4} {:>11.3} {:>8.1} {:>+11.3} {:>+11.3} {:>8.4}deg   [{:.9}, {:.9}, {:.9}]",
            f.phase.as_str(),
            session.stations[f.station],
            f.rows.len(),
            f.circle.radius * 1e3,
            f.circle.rms * 1e6,
            f.ahrs_turn.to_degrees(),
            f.points_turn.to_degrees(),
            f.misalignment.to_degrees(),
            a.x,
            a.y,
            a.z
        );
    }
    let _ = writeln!(
        s,
        "  (ahrs_deg, points_deg: the angle turned about +b axis by the AHRS and by o; misalign: mean angle\n   between the b axis and the vertical by the AHRS, which this method takes to be 0)"
    );
    let _ = writeln!(
        s,
        "\nDirection cosines (raw C_t^b, rows x_b, y_b, z_b against x_t, y_t, z_t):"
    );
    s.push_str(&fmt_matrix(&sol.c_t_b_raw, "  ", 9));
    let _ = writeln!(
        s,
        "orthogonality residual {:.6}; nearest rotation, C_t^b:",
        sol.orthogonality_residual
    );
    s.push_str(&fmt_matrix(&sol.c_t_b, "  ", 12));
    for st in &sol.stations {
        let name = &session.stations[st.station];
        let _ = writeln!(
            s,
            "\nStation {name}: {} {}",
            st.per_pose.len(),
            if st.poses > 0 {
                "poses"
            } else {
                "turntable rows (no pose rows)"
            }
        );
        let poses: Vec<(String, Matrix3<f64>)> = st
            .per_pose
            .iter()
            .enumerate()
            .map(|(k, p)| {
                (
                    format!("{} line {}", k + 1, session.rows[p.row].line),
                    p.c_g_n,
                )
            })
            .collect();
        if st.poses > 0 {
            s.push_str(&table2_listing(&poses));
        } else {
            // Hundreds of turntable rows: their statistics, not each matrix.
            let (_, stats) =
                table2_statistics(&st.per_pose.iter().map(|p| p.c_g_n).collect::<Vec<_>>());
            s.push_str(&table3_listing(&stats));
        }
        let _ = writeln!(
            s,
            "Station C_g^n: mean of the {} matrices, projected onto a rotation (orthogonality residual {:.3e}):",
            st.per_pose.len(),
            st.orthogonality_residual
        );
        s.push_str(&fmt_matrix(&st.c_g_n, "  ", 12));
        let d = st.angles.to_deg();
        let sg = st.sigma.map(f64::to_degrees);
        let _ = writeln!(
            s,
            "  yaw {:.6} pitch {:.6} roll {:.6} deg; sigma (SD(n-1) of the per-pose angles) {:.4} {:.4} {:.4} deg",
            d[0], d[1], d[2], sg[0], sg[1], sg[2]
        );
    }
    s
}

fn joint_listing(parsed: &ParsedSession, sol: &JointSolution, threshold: f64) -> String {
    let session = &parsed.session;
    let mut s = String::new();
    let n = &sol.noise;
    let tracker: Vec<String> = n
        .tracker
        .iter()
        .zip(&session.stations)
        .map(|(t, name)| format!("{:.1} um ({name})", t * 1e6))
        .collect();
    let _ = writeln!(
        s,
        "Noise from the residuals (1 sigma): AHRS tilt {:.4} deg, heading {:.4} deg; tracker {}; {} degrees of freedom",
        n.ahrs_tilt.to_degrees(),
        n.ahrs_heading.to_degrees(),
        tracker.join(", "),
        n.redundancy
    );
    let _ = writeln!(
        s,
        "Closed-form start {:.4} deg from the solution; {} Levenberg-Marquardt iterations",
        rotation_angle_between(&sol.start_c_t_b, &sol.c_t_b).to_degrees(),
        sol.iterations
    );
    let _ = writeln!(s, "\nC_t^b (rows x_b, y_b, z_b in t):");
    s.push_str(&fmt_matrix(&sol.c_t_b, "  ", 12));
    let sg = sol.c_t_b_sigma.map(f64::to_degrees);
    let _ = writeln!(
        s,
        "  1-sigma about x_b {:.4} deg, y_b {:.4} deg, z_b {:.4} deg",
        sg.x, sg.y, sg.z
    );
    for st in &sol.stations {
        let _ = writeln!(
            s,
            "\nStation {}: {} rows used, {} poses",
            session.stations[st.station], st.rows_used, st.poses
        );
        let _ = writeln!(s, "  C_g^n:");
        s.push_str(&fmt_matrix(&st.c_g_n, "  ", 12));
        let d = st.angles.to_deg();
        let sg = st.sigma.map(f64::to_degrees);
        let _ = writeln!(
            s,
            "  yaw {:.6} +- {:.4}, pitch {:.6} +- {:.4}, roll {:.6} +- {:.4} deg (1 sigma)",
            d[0], sg[0], d[1], sg[1], d[2], sg[2]
        );
        let (_, stats) =
            table2_statistics(&st.per_pose.iter().map(|p| p.c_g_n).collect::<Vec<_>>());
        let _ = writeln!(
            s,
            "  per-{} scatter of C_g^n (SD(n-1)): yaw {:.4}, pitch {:.4}, roll {:.4} deg",
            if st.poses > 0 { "pose" } else { "row" },
            stats[0].sd_sample.to_degrees(),
            stats[1].sd_sample.to_degrees(),
            stats[2].sd_sample.to_degrees()
        );
    }
    if sol.outliers.is_empty() {
        let _ = writeln!(s, "\nNo outlier rows (threshold {threshold} sigma).");
    } else {
        let _ = writeln!(
            s,
            "\nOutlier rows, left out of the fit (threshold {threshold} sigma):"
        );
        for line in outlier_lines(parsed, sol) {
            let _ = writeln!(s, "  {line}");
        }
    }
    s
}

fn outlier_lines(parsed: &ParsedSession, sol: &JointSolution) -> Vec<String> {
    sol.outliers
        .iter()
        .map(|o| match o.kind {
            OutlierKind::Attitude => format!(
                "{}: attitude residual {:.3} deg ({:.1} sigma): a bumped target or a wrong AHRS reading?",
                parsed.describe_row(o.row),
                o.magnitude.to_degrees(),
                o.normalized
            ),
            OutlierKind::PointFit => format!(
                "{}: point fit residual {:.3} mm RMS ({:.1} sigma): a mis-measured point?",
                parsed.describe_row(o.row),
                o.magnitude * 1e3,
                o.normalized
            ),
        })
        .collect()
}

/// `--input` of a session method; `--method drive` and the drive's flags
/// are another command line (clap holds most of this; also for arguments
/// built in code).
fn session_path(args: &CalibrateArgs) -> Result<&Path, CliError> {
    if args.method == Method::Drive {
        return Err(CliError::Usage(
            "--method drive reads --ahrs, --tracker and --config, not a session".into(),
        ));
    }
    if args.ahrs.is_some() || args.tracker.is_some() || args.config.is_some() {
        return Err(CliError::Usage(
            "--ahrs, --tracker and --config are for --method drive".into(),
        ));
    }
    args.input.as_deref().ok_or_else(|| {
        CliError::Usage("--input SESSION.csv is required (unless --method drive)".into())
    })
}

/// The drive method's arguments.
pub fn drive_args(args: &CalibrateArgs) -> Result<super::calibrate_drive::DriveArgs, CliError> {
    match (&args.ahrs, &args.tracker, &args.config) {
        (Some(a), Some(t), Some(c)) if args.input.is_none() => {
            Ok(super::calibrate_drive::DriveArgs {
                ahrs: a.clone(),
                tracker: t.clone(),
                config: c.clone(),
                station: args.station.clone(),
                report: args.report.is_some(),
            })
        }
        _ => Err(CliError::Usage(
            "--method drive needs --ahrs A.csv, --tracker T.csv and --config CONFIG.toml, and no --input"
                .into(),
        )),
    }
}

/// Runs the calibration and prepares every output, writing nothing.
pub fn calibrate(args: &CalibrateArgs) -> Result<CalibrationOutput, CliError> {
    // Checked by the parser already; also for arguments built in code.
    for (flag, value, bounds) in [
        (
            "--rigid-tolerance-mm",
            args.rigid_tolerance_mm,
            RIGID_TOLERANCE_MM,
        ),
        ("--outlier-sigma", args.outlier_sigma, OUTLIER_SIGMA),
    ] {
        if !bounds.contains(value) {
            return Err(CliError::Usage(format!(
                "{flag} {value}: out of range; expected {}",
                bounds.describe()
            )));
        }
    }
    let input = session_path(args)?;
    let target = read_target(args.target.as_deref())?;
    let text = read_text(input, MAX_SESSION_BYTES)?;
    let parsed = parse_session(&text, input, &target, args.rigid_tolerance_mm * 1e-3)
        .map_err(CliError::Input)?;
    if let Err(errors) = validate(&parsed.session) {
        let located: Vec<InputError> = errors
            .iter()
            .filter_map(|e| {
                e.row()
                    .map(|row| parsed.error_at(row, error_field(e), e.to_string()))
            })
            .collect();
        if located.len() == errors.len() {
            return Err(CliError::Input(located));
        }
        return Err(calibration_error(&parsed, &errors[0]));
    }
    calibrate_parsed(parsed, &target, args)
}

/// [`calibrate`] on an already parsed session.
pub fn calibrate_parsed(
    parsed: ParsedSession,
    target: &TargetGeometry,
    args: &CalibrateArgs,
) -> Result<CalibrationOutput, CliError> {
    let session = &parsed.session;
    let mut listing = String::new();
    let _ = writeln!(
        listing,
        "trackfuse calibrate: method {}, {}: {} rows, {} station(s)\n",
        args.method.alignment_method().as_str(),
        parsed.path.display(),
        session.rows.len(),
        session.stations.len()
    );
    let mut comments = vec![format!(
        "# session {} ({} rows), method {}",
        parsed.path.display(),
        session.rows.len(),
        args.method.alignment_method().as_str()
    )];
    let (body, stations, paper, joint) = match args.method {
        Method::Paper => {
            let sol = solve_paper(session, target).map_err(|e| calibration_error(&parsed, &e))?;
            listing.push_str(&paper_listing(&parsed, &sol));
            let stations = sol
                .stations
                .iter()
                .map(|st| {
                    alignment_station(
                        &session.stations[st.station],
                        &st.c_g_n,
                        &st.angles,
                        st.sigma,
                        st.poses,
                    )
                })
                .collect();
            let body = Some(AlignmentBody {
                c_t_b: matrix_to_rows(&sol.c_t_b),
                orthogonality_residual: sol.orthogonality_residual,
            });
            (body, stations, Some(sol), None)
        }
        Method::Drive => {
            return Err(CliError::Usage(
                "--method drive reads --ahrs, --tracker and --config, not a session".into(),
            ));
        }
        Method::Joint => {
            let opts = JointOptions {
                outlier_threshold: args.outlier_sigma,
                ..JointOptions::default()
            };
            let sol =
                solve_joint(session, target, &opts).map_err(|e| calibration_error(&parsed, &e))?;
            listing.push_str(&joint_listing(&parsed, &sol, args.outlier_sigma));
            for line in outlier_lines(&parsed, &sol) {
                comments.push(format!("# outlier, left out: {line}"));
            }
            let stations = sol
                .stations
                .iter()
                .map(|st| {
                    alignment_station(
                        &session.stations[st.station],
                        &st.c_g_n,
                        &st.angles,
                        st.sigma,
                        st.poses,
                    )
                })
                .collect();
            // Estimated on SO(3) throughout: there is no raw matrix to project.
            let body = Some(AlignmentBody {
                c_t_b: matrix_to_rows(&sol.c_t_b),
                orthogonality_residual: 0.0,
            });
            (body, stations, None, Some(sol))
        }
    };
    let alignment = AlignmentFile {
        method: args.method.alignment_method(),
        body,
        stations,
        drive: None,
    };
    let toml = with_comments(&alignment.to_toml_string(), &comments);
    let report_svg = match &args.report {
        None => None,
        Some(_) => Some(
            super::calibrate_report::render(&parsed, target, paper.as_ref(), joint.as_ref())
                .map_err(|e| CliError::Runtime(anyhow::anyhow!("drawing the report: {e}")))?,
        ),
    };
    Ok(CalibrationOutput {
        alignment,
        toml,
        listing,
        report_svg,
        paper,
        joint,
        parsed,
    })
}

fn write_file(path: &Path, contents: &str) -> Result<(), CliError> {
    std::fs::write(path, contents)
        .map_err(|e| CliError::Runtime(anyhow::anyhow!("cannot write {}: {e}", path.display())))
}

/// `trackfuse calibrate`: reads the session, writes ALIGN.toml (and the
/// report), prints the listing.
pub fn run(args: &CalibrateArgs) -> Result<(), CliError> {
    let mut inputs = Vec::new();
    for (flag, path) in [
        ("--input", &args.input),
        ("--target", &args.target),
        ("--ahrs", &args.ahrs),
        ("--tracker", &args.tracker),
        ("--config", &args.config),
    ] {
        if let Some(p) = path {
            inputs.push((flag, p.as_path()));
        }
    }
    let mut outputs = vec![("--output", args.output.as_path())];
    if let Some(r) = &args.report {
        outputs.push(("--report", r.as_path()));
    }
    super::refuse_overwriting(&outputs, &inputs)?;
    let (toml, report_svg, listing) = if args.method == Method::Drive {
        let out = super::calibrate_drive::calibrate_drive(&drive_args(args)?)?;
        (out.toml, out.report_svg, out.listing)
    } else {
        let out = calibrate(args)?;
        (out.toml, out.report_svg, out.listing)
    };
    write_file(&args.output, &toml)?;
    if let (Some(path), Some(svg)) = (&args.report, &report_svg) {
        write_file(path, svg)?;
    }
    let mut listing = listing;
    let _ = writeln!(listing, "\nwrote {}", args.output.display());
    if let Some(path) = &args.report {
        let _ = writeln!(listing, "wrote {}", path.display());
    }
    // The files are written; a reader that stops early (`| head`) is not a
    // failure.
    super::print_stdout(&listing)
}
