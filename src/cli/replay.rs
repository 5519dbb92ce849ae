//! `trackfuse replay --config FILE --ahrs A.csv --tracker T.csv --output OUT.csv
//! [--smooth] [--truth truth.csv] [--plot P.svg]`.

use crate::error::CliError;
use crate::files::{AhrsReader, OutputWriter, TrackerReader, TruthReader, TruthRow};
use crate::plot::{PlotDecimator, PlotPoint, write_replay_plot};
use crate::replay::{
    RefusedKind, RefusedRows, ReplaySummary, replay_rows, replay_smoothed, write_row,
};
use anyhow::Context;
use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};
use trackfuse_core::engine::{Engine, EngineConfig};
use trackfuse_core::filter::TimeOffsetModel;
use trackfuse_core::fused::{FusedState, Mode};
use trackfuse_core::smoother::{RowFate, SMOOTHING_TAIL_S, SmoothedRow, Smoother};
use trackfuse_core::time::Timestamp;

#[derive(Debug, clap::Args)]
pub struct ReplayArgs {
    /// The config (reads [site], [alignment], [fusion] and [tracker]'s
    /// timeout and latency estimate keys).
    #[arg(long)]
    pub config: PathBuf,
    /// AHRS samples (A.csv).
    #[arg(long)]
    pub ahrs: PathBuf,
    /// Tracker reports (T.csv).
    #[arg(long)]
    pub tracker: PathBuf,
    /// Fused output (OUT.csv), one row per AHRS sample.
    #[arg(long)]
    pub output: PathBuf,
    /// Draw the track, sigma and (with --truth) the error into an SVG file.
    #[arg(long)]
    pub plot: Option<PathBuf>,
    /// A truth file (as `trackfuse simulate` writes) to compare against.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Print no summary.
    #[arg(long, short)]
    pub quiet: bool,
    /// Smooth the dead reckoning over each occlusion with the fixes after
    /// it as well as before it (a fixed-interval smoother, offline only;
    /// docs/replay.md, "Smoothing"). OUT.csv keeps its columns and modes.
    #[arg(long)]
    pub smooth: bool,
    /// Skip the rows the fusion engine refuses (a pitch beyond +-90 deg, a
    /// specific force above 500 m/s^2, a fix more than 10 km away) and
    /// count them in the summary, instead of stopping with exit code 2.
    #[arg(long)]
    pub skip_bad_rows: bool,
}

/// Truth rows read into memory at most (14 hours at 200 Hz, about 1 GB).
pub const MAX_TRUTH_ROWS: usize = 10_000_000;

/// Skipped rows listed on stderr one by one before they are only counted.
const MAX_LISTED_SKIPPED: u64 = 10;

fn open(path: &Path) -> Result<BufReader<File>, CliError> {
    let f = File::open(path)
        .map_err(|e| CliError::Usage(format!("{}: cannot open: {e}", path.display())))?;
    Ok(BufReader::with_capacity(1 << 16, f))
}

/// Truth rows in memory, looked up by time with linear interpolation.
struct TruthTrack {
    rows: Vec<TruthRow>,
    cursor: usize,
}

impl TruthTrack {
    fn horizontal_error(&mut self, t: Timestamp, x: f64, y: f64) -> Option<f64> {
        let rows = &self.rows;
        while self.cursor + 1 < rows.len() && rows[self.cursor + 1].t <= t {
            self.cursor += 1;
        }
        let a = rows.get(self.cursor)?;
        if a.t > t {
            return None;
        }
        let p = if a.t == t {
            a.position
        } else {
            let b = rows.get(self.cursor + 1)?;
            let w = t.secs_since(a.t) / b.t.secs_since(a.t);
            a.position + (b.position - a.position) * w
        };
        Some((x - p.x).hypot(y - p.y))
    }
}

/// Where each output row goes besides OUT.csv: the summary, the truth
/// comparison and the plot.
struct RowObservers {
    summary: ReplaySummary,
    truth: Option<TruthTrack>,
    plot: Option<PlotDecimator>,
}

impl RowObservers {
    fn error_of(&mut self, state: &FusedState) -> Option<f64> {
        match state.mode {
            Mode::Invalid => None,
            _ => self
                .truth
                .as_mut()
                .and_then(|t| t.horizontal_error(state.t, state.position.x, state.position.y)),
        }
    }

    /// A row as the forward filter wrote it.
    fn forward_row(&mut self, state: &FusedState) {
        let error_h = self.error_of(state);
        self.summary.observe(state, error_h);
        self.plot_point(state, error_h, None);
    }

    /// A row out of the smoother.
    fn smoothed_row(&mut self, row: &SmoothedRow) {
        let state = &row.smoothed;
        let error_h = self.error_of(state);
        let forward_error_h = match row.fate {
            RowFate::Smoothed => self.error_of(&row.forward),
            _ => None,
        };
        self.summary.observe(state, error_h);
        if let Some(s) = self.summary.smoothing.as_mut() {
            s.observe(row, forward_error_h, error_h);
        }
        self.plot_point(state, error_h, forward_error_h);
    }

    fn plot_point(
        &mut self,
        state: &FusedState,
        error_h: Option<f64>,
        forward_error_h: Option<f64>,
    ) {
        if let Some(p) = self.plot.as_mut() {
            p.push(PlotPoint {
                t_s: state.t.as_secs_f64(),
                mode: state.mode,
                x: state.position.x,
                y: state.position.y,
                sigma_h: state.sigma_horizontal(),
                error_h,
                forward_error_h,
            });
        }
    }
}

pub fn run(args: &ReplayArgs) -> Result<(), CliError> {
    let started = std::time::Instant::now();
    refuse_overwriting(args)?;
    let config = crate::config::load(&args.config).map_err(CliError::Input)?;
    let truth = args.truth.as_deref().map(read_truth).transpose()?;
    let mut ahrs = AhrsReader::new(open(&args.ahrs)?, &args.ahrs);
    let mut tracker = TrackerReader::new(open(&args.tracker)?, &args.tracker, None);
    let out_file = File::create(&args.output)
        .with_context(|| format!("cannot create {}", args.output.display()))?;
    let mut out = OutputWriter::new(out_file)
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    let (engine_config, recorded_line) = engine_config(&config, &args.tracker)?;
    let offset_start = engine_config.time_offset;
    let expected = truth.as_ref().map_or(100_000, |t| t.rows.len());
    let mut summary = ReplaySummary::new(truth.is_some(), args.smooth);
    summary.offset_start = Some((offset_start.initial, offset_start.sigma, recorded_line));
    let mut observers = RowObservers {
        summary,
        truth,
        plot: args
            .plot
            .as_ref()
            .map(|_| PlotDecimator::new(expected, 20_000)),
    };
    let mut skipped = RefusedRows::default();
    let on_refused = |kind, error| skip_or_stop(args.skip_bad_rows, &mut skipped, kind, error);
    if args.smooth {
        let smoother = Smoother::new(
            engine_config.c_g_n,
            engine_config.lever_arm_b,
            SMOOTHING_TAIL_S,
        );
        let mut engine = Engine::with_observer(engine_config, smoother);
        replay_smoothed(
            &mut engine,
            &mut ahrs,
            &mut tracker,
            &mut out,
            |row| observers.smoothed_row(row),
            on_refused,
        )?;
        if let Some(s) = observers.summary.smoothing.as_mut() {
            s.finish(engine.observer().stats());
        }
        observers.summary.engine = engine.stats();
        observers.summary.estimates = engine.estimates();
    } else {
        let mut engine = Engine::new(engine_config);
        replay_rows(
            &mut engine,
            &mut ahrs,
            &mut tracker,
            &mut out,
            |_, state, out| {
                write_row(out, state)?;
                observers.forward_row(state);
                Ok(())
            },
            on_refused,
        )?;
        observers.summary.engine = engine.stats();
        observers.summary.estimates = engine.estimates();
    }
    let RowObservers {
        mut summary, plot, ..
    } = observers;
    summary.skipped = skipped;
    out.finish()
        .with_context(|| format!("cannot write {}", args.output.display()))?;
    if let (Some(path), Some(p)) = (&args.plot, plot) {
        write_plot(args, path, &p)?;
    }
    if args.quiet {
        return Ok(());
    }
    super::print_stdout(&format!(
        "{summary}wrote {} in {:.2} s\n",
        args.output.display(),
        started.elapsed().as_secs_f64()
    ))
}

/// Refuses outputs that would overwrite an input (or each other).
fn refuse_overwriting(args: &ReplayArgs) -> Result<(), CliError> {
    let mut inputs = vec![
        ("--config", args.config.as_path()),
        ("--ahrs", args.ahrs.as_path()),
        ("--tracker", args.tracker.as_path()),
    ];
    if let Some(t) = &args.truth {
        inputs.push(("--truth", t.as_path()));
    }
    let mut outputs = vec![("--output", args.output.as_path())];
    if let Some(p) = &args.plot {
        outputs.push(("--plot", p.as_path()));
    }
    super::refuse_overwriting(&outputs, &inputs)
}

/// The truth file, read into memory (at most [`MAX_TRUTH_ROWS`] rows).
fn read_truth(path: &Path) -> Result<TruthTrack, CliError> {
    let mut rows = Vec::new();
    let mut reader = TruthReader::new(open(path)?, path);
    while let Some(row) = reader.next_row() {
        if rows.len() == MAX_TRUTH_ROWS {
            return Err(CliError::Usage(format!(
                "{}: more than {MAX_TRUTH_ROWS} rows, the most a truth file may have (it is held in memory)",
                path.display()
            )));
        }
        rows.push(row?);
    }
    Ok(TruthTrack { rows, cursor: 0 })
}

/// The engine's config, its time offset starting where the recording
/// `tracker` (a T.csv) says the daemon's started, if it says; and the line
/// that said so.
fn engine_config(
    config: &crate::config::Config,
    tracker: &Path,
) -> Result<(EngineConfig, Option<usize>), CliError> {
    let recorded =
        crate::files::estimates::leading_offset(tracker).map_err(|e| CliError::Input(vec![e]))?;
    let mut engine_config = config.engine_config();
    if let Some(r) = recorded {
        let mut model = config.tracker.time_offset_model(r.offset_s);
        if model.is_estimated() {
            if r.sigma_s > 0.0 {
                model.sigma = r.sigma_s;
            } else {
                model = TimeOffsetModel::frozen(model.initial);
            }
        }
        engine_config.time_offset = model;
    }
    Ok((engine_config, recorded.map(|r| r.line)))
}

/// A row the engine refuses: an error, or with `--skip-bad-rows` counted
/// in `skipped` (and listed on stderr, the first [`MAX_LISTED_SKIPPED`]).
fn skip_or_stop(
    skip_bad_rows: bool,
    skipped: &mut RefusedRows,
    kind: RefusedKind,
    error: crate::error::InputError,
) -> Result<(), CliError> {
    if !skip_bad_rows {
        return Err(CliError::Input(vec![error]));
    }
    skipped.add(kind);
    let n = skipped.total();
    if n <= MAX_LISTED_SKIPPED {
        eprintln!("trackfuse: skipped {error}");
    }
    if n == MAX_LISTED_SKIPPED {
        eprintln!("trackfuse: further refused rows are skipped and counted, not listed");
    }
    Ok(())
}

/// `--plot`: the track, titled with the recording's directory name.
fn write_plot(args: &ReplayArgs, path: &Path, plot: &PlotDecimator) -> Result<(), CliError> {
    let name = args.ahrs.parent().and_then(|d| d.file_name()).map_or_else(
        || args.ahrs.display().to_string(),
        |d| d.to_string_lossy().into_owned(),
    );
    let title = format!("trackfuse replay: {name}");
    write_replay_plot(path, &title, &plot.points)
        .map_err(|e| anyhow::anyhow!("cannot draw {}: {e}", path.display()))?;
    Ok(())
}
