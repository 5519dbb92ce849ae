//! Rehearse a calibration: write a simulated SESSION.csv and its truth
//! (the session simulator of `sim::session`), then run `trackfuse calibrate`
//! on it and compare ALIGN.toml with the truth.

use super::calibrate::read_target;
use crate::config::Bounds;
use crate::error::CliError;
use crate::sim::session::{Fault, SessionSimSpec, SimulatedSession, Turning, simulate_session};
use std::path::PathBuf;

/// Turning sense of the simulated turntable.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum TurningArg {
    /// Counterclockwise seen from above.
    Ccw,
    /// Clockwise seen from above.
    Cw,
    /// Drawn per placement.
    Random,
}

/// A simulated calibration session (the paper's setup).
#[derive(Debug, Clone, clap::Args)]
pub struct SessionSimArgs {
    /// Where to write the session (SESSION.csv, docs/calibration.md).
    #[arg(long, value_name = "SESSION.csv")]
    pub session: PathBuf,
    /// Where to write the truth (TOML: C_t^b, each station's C_g^n, each
    /// placement's misalignment); default: the session path with
    /// `.truth.toml`.
    #[arg(long, value_name = "TRUTH.toml")]
    pub truth: Option<PathBuf>,
    /// Seed of the simulation (the same seed gives the same files).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// No tracker or AHRS noise.
    #[arg(long)]
    pub noiseless: bool,
    /// A perfectly level turntable and perfectly levelled placements (with
    /// --noiseless the paper method is then exact).
    #[arg(long)]
    pub levelled: bool,
    /// Largest angle between a placement's b axis and the vertical,
    /// [0, 10] deg.
    #[arg(long, value_name = "DEG", default_value_t = 1.0, value_parser = super::number_in(PLACEMENT_TILT_DEG))]
    pub placement_tilt_deg: f64,
    /// Turntable stops per placement, 3 to 3600.
    #[arg(long, default_value_t = 40, value_parser = super::count_in(MIN_STOPS, MAX_STOPS))]
    pub stops: usize,
    /// Turntable step, [0.01, 360] deg.
    #[arg(long, value_name = "DEG", default_value_t = 9.0, value_parser = super::number_in(STEP_DEG))]
    pub step_deg: f64,
    #[arg(long, value_enum, default_value_t = TurningArg::Random)]
    pub turning: TurningArg,
    /// Poses measured from the second station, 0 to 10000.
    #[arg(long, default_value_t = 12, value_parser = super::count_in(0, MAX_POSES))]
    pub poses: usize,
    /// Also bump the target at this pose (1-based step): its AHRS reading is
    /// off by 1 deg, an outlier for the joint method to name.
    #[arg(long, value_name = "STEP")]
    pub bump_pose: Option<i64>,
    /// Target geometry (TOML `points_mm`); default: the paper's Table 1.
    #[arg(long, value_name = "TARGET.toml")]
    pub target: Option<PathBuf>,
}

/// `--placement-tilt-deg`.
pub const PLACEMENT_TILT_DEG: Bounds = Bounds::closed(0.0, 10.0, "deg");
/// `--step-deg`.
pub const STEP_DEG: Bounds = Bounds::closed(0.01, 360.0, "deg");
/// `--stops`: at least a circle's three points; at most a stop every 0.1
/// deg (the session is held in memory).
pub const MIN_STOPS: usize = 3;
pub const MAX_STOPS: usize = 3600;
/// `--poses`.
pub const MAX_POSES: usize = 10_000;

impl SessionSimArgs {
    /// The simulation these arguments describe.
    pub fn spec(&self) -> Result<SessionSimSpec, CliError> {
        // Checked by the parser already; also for arguments built in code.
        for (flag, value, bounds) in [
            ("--step-deg", self.step_deg, STEP_DEG),
            (
                "--placement-tilt-deg",
                self.placement_tilt_deg,
                PLACEMENT_TILT_DEG,
            ),
        ] {
            if !bounds.contains(value) {
                return Err(CliError::Usage(format!(
                    "{flag} {value}: out of range; expected {}",
                    bounds.describe()
                )));
            }
        }
        for (flag, value, min, max) in [
            ("--stops", self.stops, MIN_STOPS, MAX_STOPS),
            ("--poses", self.poses, 0, MAX_POSES),
        ] {
            if !(min..=max).contains(&value) {
                return Err(CliError::Usage(format!(
                    "{flag} {value}: out of range; expected an integer in [{min}, {max}]"
                )));
            }
        }
        let mut spec = SessionSimSpec::paper(self.seed);
        spec.target = read_target(self.target.as_deref())?;
        spec.stops = self.stops;
        spec.step_deg = self.step_deg;
        spec.poses = self.poses;
        spec.placement_tilt_deg = self.placement_tilt_deg;
        spec.turning = match self.turning {
            TurningArg::Ccw => Turning::Counterclockwise,
            TurningArg::Cw => Turning::Clockwise,
            TurningArg::Random => Turning::Random,
        };
        if self.noiseless {
            spec = spec.noiseless();
        }
        if self.levelled {
            spec.turntable_tilt_arcsec = 0.0;
            spec.placement_tilt_deg = 0.0;
        }
        if let Some(step) = self.bump_pose {
            if !(1..=self.poses as i64).contains(&step) {
                return Err(CliError::Usage(format!(
                    "--bump-pose {step}: there are poses 1 to {}",
                    self.poses
                )));
            }
            spec.faults.push(Fault::BumpedTarget {
                station: 1,
                phase: trackfuse_core::calibration::Phase::Pose,
                step,
                angle_deg: 1.0,
            });
        }
        Ok(spec)
    }
}

/// Simulates the session these arguments describe.
pub fn simulate(args: &SessionSimArgs) -> Result<SimulatedSession, CliError> {
    Ok(simulate_session(&args.spec()?))
}

/// Writes SESSION.csv and the truth TOML.
pub fn run_session_sim(args: &SessionSimArgs) -> Result<(), CliError> {
    let truth = args
        .truth
        .clone()
        .unwrap_or_else(|| args.session.with_extension("truth.toml"));
    if truth == args.session {
        return Err(CliError::Usage(format!(
            "--truth {} is the session file; the truth would overwrite the session",
            truth.display()
        )));
    }
    let sim = simulate(args)?;
    let write = |path: &PathBuf, text: &str| {
        std::fs::write(path, text)
            .map_err(|e| CliError::Runtime(anyhow::anyhow!("cannot write {}: {e}", path.display())))
    };
    write(&args.session, &sim.to_csv())?;
    write(&truth, &sim.truth_toml())?;
    super::print_stdout(&format!(
        "wrote {} ({} rows) and {}\n",
        args.session.display(),
        sim.rows.len(),
        truth.display()
    ))
}
