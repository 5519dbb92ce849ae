//! Rehearse a calibration: write a simulated SESSION.csv and its truth
//! (the session simulator of `sim::session`), then run `trackfuse calibrate`
//! on it and compare ALIGN.toml with the truth.

use super::calibrate::read_target;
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
    /// Where to write the session (SESSION.csv, INTERFACES.md section 6).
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
    /// Largest angle between a placement's b axis and the vertical, deg.
    #[arg(long, value_name = "DEG", default_value_t = 1.0)]
    pub placement_tilt_deg: f64,
    /// Turntable stops per placement.
    #[arg(long, default_value_t = 40)]
    pub stops: usize,
    /// Turntable step, deg.
    #[arg(long, value_name = "DEG", default_value_t = 9.0)]
    pub step_deg: f64,
    #[arg(long, value_enum, default_value_t = TurningArg::Random)]
    pub turning: TurningArg,
    /// Poses measured from the second station.
    #[arg(long, default_value_t = 12)]
    pub poses: usize,
    /// Also bump the target at this pose (1-based step): its AHRS reading is
    /// off by 1 deg, an outlier for the joint method to name.
    #[arg(long, value_name = "STEP")]
    pub bump_pose: Option<i64>,
    /// Target geometry (TOML `points_mm`); default: the paper's Table 1.
    #[arg(long, value_name = "TARGET.toml")]
    pub target: Option<PathBuf>,
}

impl SessionSimArgs {
    /// The simulation these arguments describe.
    pub fn spec(&self) -> Result<SessionSimSpec, CliError> {
        let positive = |v: f64, name: &str| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(CliError::Usage(format!(
                    "--{name} {v} must be a positive number"
                )))
            }
        };
        positive(self.step_deg, "step-deg")?;
        if !(self.placement_tilt_deg.is_finite() && (0.0..=10.0).contains(&self.placement_tilt_deg))
        {
            return Err(CliError::Usage(format!(
                "--placement-tilt-deg {} must be between 0 and 10",
                self.placement_tilt_deg
            )));
        }
        if self.stops < 3 {
            return Err(CliError::Usage(format!(
                "--stops {} must be at least 3 (a circle)",
                self.stops
            )));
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
                phase: crate::core::calibration::Phase::Pose,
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
