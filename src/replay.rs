//! `trackfuse replay`: recorded samples through the fusion engine into
//! OUT.csv, with a summary a person can read. Deterministic: the output
//! depends on the input files and the config only.

use crate::error::{CliError, InputError, Location};
use crate::files::{
    AHRS_COLUMNS, AhrsReader, OutputWriter, RowPlace, TRACKER_COLUMNS, TrackerReader,
};
use crate::fusion_run::{Refusal, fuse_placed_streams};
use std::fmt;
use std::io::{BufRead, Write};
use std::path::Path;
use trackfuse_core::engine::{
    Engine, EngineStats, Estimates, MAX_FIX_RANGE_M, MAX_SPECIFIC_FORCE, Refused,
};
use trackfuse_core::fused::{FusedState, Mode};
use trackfuse_core::smoother::{RowFate, SmoothedRow, Smoother, SmoothingStats};
use trackfuse_core::steps::StepObserver;
use trackfuse_core::time::Timestamp;

/// What happened during a replay, for the closing summary.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ReplaySummary {
    pub samples: u64,
    pub tracker_samples: u64,
    pub dead_reckoning_samples: u64,
    pub invalid_samples: u64,
    /// Completed or open dead-reckoning spans: count and the longest, s.
    pub dead_reckoning_spans: u64,
    pub longest_dead_reckoning_s: f64,
    /// Position jumps reported at reacquisition, m.
    pub jumps_m: Vec<f64>,
    /// Horizontal sigma claimed at the end of each dead-reckoning span, m.
    pub sigma_at_span_end_m: Vec<f64>,
    pub first_t: Option<Timestamp>,
    pub last_t: Option<Timestamp>,
    pub engine: EngineStats,
    /// Rows the engine refused that were skipped (`--skip-bad-rows`).
    pub skipped: RefusedRows,
    pub truth: Option<TruthComparison>,
    /// What the filter found about the installation, at the end.
    pub estimates: Option<Estimates>,
    /// Where the time offset started: its value and 1 sigma, s, and the
    /// T.csv line it was read from (none: the config).
    pub offset_start: Option<(f64, f64, Option<usize>)>,
    /// With `--smooth`: what smoothing did.
    pub smoothing: Option<SmoothingSummary>,
    dr_start: Option<Timestamp>,
    last_state: Option<(Mode, f64)>,
}

/// Errors against a truth file, horizontal, m.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TruthComparison {
    pub tracker_sq_sum: f64,
    pub tracker_n: u64,
    pub dead_reckoning_sq_sum: f64,
    pub dead_reckoning_n: u64,
    pub dead_reckoning_max: f64,
    /// Error at the end of each dead-reckoning span.
    pub at_span_end: Vec<f64>,
    last_dr_error: Option<f64>,
}

/// What `--smooth` did, for the summary.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SmoothingSummary {
    /// The smoother's own counts, at the end.
    pub stats: SmoothingStats,
    /// With a truth file: one entry per smoothed occlusion.
    pub occlusions: Vec<SmoothedOcclusion>,
    /// Smoothed rows with a truth error: the sum of (error / sigma)^2,
    /// horizontal, and their count.
    pub normalised_sq_sum: f64,
    pub normalised_n: u64,
    open: Option<SmoothedOcclusion>,
}

/// One smoothed occlusion against truth, horizontal errors, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmoothedOcclusion {
    pub start: Timestamp,
    pub duration_s: f64,
    /// The forward filter's error at the occlusion's last row, and its
    /// largest inside it.
    pub forward_end_m: f64,
    pub forward_worst_m: f64,
    /// The smoothed output's largest error inside it.
    pub smoothed_worst_m: f64,
}

impl SmoothingSummary {
    /// Accounts for one output row, with the forward and the smoothed
    /// state's horizontal errors against truth when known.
    pub fn observe(&mut self, row: &SmoothedRow, forward_error: Option<f64>, error: Option<f64>) {
        if row.fate != RowFate::Smoothed {
            if let Some(o) = self.open.take() {
                self.occlusions.push(o);
            }
            return;
        }
        let (Some(fwd), Some(err)) = (forward_error, error) else {
            return;
        };
        let t = row.smoothed.t;
        let o = self.open.get_or_insert(SmoothedOcclusion {
            start: t,
            duration_s: 0.0,
            forward_end_m: 0.0,
            forward_worst_m: 0.0,
            smoothed_worst_m: 0.0,
        });
        o.duration_s = t.secs_since(o.start);
        o.forward_end_m = fwd;
        o.forward_worst_m = o.forward_worst_m.max(fwd);
        o.smoothed_worst_m = o.smoothed_worst_m.max(err);
        let sigma = row.smoothed.sigma_horizontal();
        if sigma > 0.0 {
            self.normalised_sq_sum += (err / sigma).powi(2);
            self.normalised_n += 1;
        }
    }

    /// Closes the occlusion still open at the end of the recording.
    pub fn finish(&mut self, stats: &SmoothingStats) {
        if let Some(o) = self.open.take() {
            self.occlusions.push(o);
        }
        self.stats = stats.clone();
    }

    /// RMS of the smoothed rows' error over their sigma (1 if honest).
    pub fn normalised_rms(&self) -> f64 {
        (self.normalised_sq_sum / self.normalised_n as f64).sqrt()
    }
}

impl fmt::Display for SmoothingSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = &self.stats;
        if s.smoothed == 0 {
            write!(
                f,
                "smoothing: no occlusion ended in a reacquisition, nothing to smooth; the output is the forward filter's"
            )?;
        } else {
            write!(
                f,
                "smoothing: {} occlusions smoothed ({} rows); correction worst {:.2} mm, median of each occlusion's worst {:.2} mm",
                s.smoothed,
                s.rows_smoothed,
                max(&s.worst_corrections_m) * 1e3,
                median(&s.worst_corrections_m) * 1e3
            )?;
        }
        if s.forward_only() > 0 {
            write!(
                f,
                "; left forward-only: {} ended invalid (no fix within fusion.max_dead_reckoning_s), {} at the end of the recording, {} in a restart",
                s.ended_invalid, s.ended_unfinished, s.ended_restart
            )?;
        }
        writeln!(f)?;
        if !self.occlusions.is_empty() {
            let worst: Vec<f64> = self.occlusions.iter().map(|o| o.smoothed_worst_m).collect();
            let end: Vec<f64> = self.occlusions.iter().map(|o| o.forward_end_m).collect();
            let ratio: Vec<f64> = self
                .occlusions
                .iter()
                .map(|o| o.smoothed_worst_m / o.forward_end_m)
                .collect();
            writeln!(
                f,
                "against truth in smoothed occlusions (horizontal): worst error median {:.2} mm, max {:.2} mm; forward error at the occlusion's end median {:.2} mm; smoothed worst / forward end median {:.3}; smoothed error/sigma RMS {:.2}",
                median(&worst) * 1e3,
                max(&worst) * 1e3,
                median(&end) * 1e3,
                median(&ratio),
                self.normalised_rms()
            )?;
        }
        Ok(())
    }
}

impl ReplaySummary {
    /// A summary to fill, comparing against truth with `with_truth`,
    /// reporting on smoothing with `smoothing`.
    pub fn new(with_truth: bool, smoothing: bool) -> Self {
        Self {
            truth: with_truth.then(TruthComparison::default),
            smoothing: smoothing.then(SmoothingSummary::default),
            ..Default::default()
        }
    }

    /// Accounts for one fused state; `error_h` is its horizontal error
    /// against truth when known.
    pub fn observe(&mut self, s: &FusedState, error_h: Option<f64>) {
        self.samples += 1;
        self.first_t.get_or_insert(s.t);
        self.last_t = Some(s.t);
        match s.mode {
            Mode::Tracker => self.tracker_samples += 1,
            Mode::DeadReckoning => self.dead_reckoning_samples += 1,
            Mode::Invalid => self.invalid_samples += 1,
        }
        if let Some(j) = s.reacquired_jump_m {
            self.jumps_m.push(j);
        }
        let was_dr = matches!(self.last_state, Some((Mode::DeadReckoning, _)));
        let is_dr = s.mode == Mode::DeadReckoning;
        if is_dr && !was_dr {
            self.dead_reckoning_spans += 1;
            self.dr_start = Some(s.t);
        }
        if is_dr && let Some(start) = self.dr_start {
            self.longest_dead_reckoning_s =
                self.longest_dead_reckoning_s.max(s.t.secs_since(start));
        }
        if was_dr && !is_dr {
            if let Some((_, sigma)) = self.last_state {
                self.sigma_at_span_end_m.push(sigma);
            }
            if let Some(t) = self.truth.as_mut()
                && let Some(e) = t.last_dr_error.take()
            {
                t.at_span_end.push(e);
            }
        }
        if let (Some(t), Some(e)) = (self.truth.as_mut(), error_h) {
            match s.mode {
                Mode::Tracker => {
                    t.tracker_sq_sum += e * e;
                    t.tracker_n += 1;
                }
                Mode::DeadReckoning => {
                    t.dead_reckoning_sq_sum += e * e;
                    t.dead_reckoning_n += 1;
                    t.dead_reckoning_max = t.dead_reckoning_max.max(e);
                    t.last_dr_error = Some(e);
                }
                Mode::Invalid => {}
            }
        }
        self.last_state = Some((s.mode, s.sigma_horizontal()));
    }
}

fn median(v: &[f64]) -> f64 {
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    match v.len() {
        0 => f64::NAN,
        n if n % 2 == 1 => v[n / 2],
        n => 0.5 * (v[n / 2 - 1] + v[n / 2]),
    }
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(f64::NAN, f64::max)
}

fn pct(part: u64, whole: u64) -> f64 {
    if whole == 0 {
        0.0
    } else {
        100.0 * part as f64 / whole as f64
    }
}

impl fmt::Display for ReplaySummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let span = match (self.first_t, self.last_t) {
            (Some(a), Some(b)) => b.secs_since(a),
            _ => 0.0,
        };
        let e = &self.engine;
        writeln!(f, "{} AHRS samples over {:.2} s", self.samples, span)?;
        writeln!(
            f,
            "modes: tracker {:.1} %, dead_reckoning {:.1} % ({} spans, longest {:.2} s), invalid {:.1} %",
            pct(self.tracker_samples, self.samples),
            pct(self.dead_reckoning_samples, self.samples),
            self.dead_reckoning_spans,
            self.longest_dead_reckoning_s,
            pct(self.invalid_samples, self.samples)
        )?;
        writeln!(
            f,
            "fixes: {} accepted, {} rejected by the gate, {} lost reports, {} late; {} position resets ({} from agreeing fixes)",
            e.fixes_accepted,
            e.fixes_rejected,
            e.lost_reports,
            e.reports_late,
            e.resets,
            e.run_resets
        )?;
        if !self.jumps_m.is_empty() {
            writeln!(
                f,
                "reacquisitions: {}, jump median {:.2} mm, max {:.2} mm",
                self.jumps_m.len(),
                median(&self.jumps_m) * 1e3,
                max(&self.jumps_m) * 1e3
            )?;
        }
        if !self.sigma_at_span_end_m.is_empty() {
            writeln!(
                f,
                "sigma_m at the end of dead reckoning: median {:.2} mm, max {:.2} mm",
                median(&self.sigma_at_span_end_m) * 1e3,
                max(&self.sigma_at_span_end_m) * 1e3
            )?;
        }
        if e.ahrs_rejected + e.ahrs_gaps + e.reports_rejected + e.reports_overflowed > 0 {
            writeln!(
                f,
                "input: {} AHRS samples refused, {} AHRS gaps over 0.1 s, {} reports refused, {} overflowed",
                e.ahrs_rejected, e.ahrs_gaps, e.reports_rejected, e.reports_overflowed
            )?;
        }
        if let Some(x) = &self.estimates {
            write_estimates(f, x, self.offset_start)?;
        }
        if self.skipped.total() > 0 {
            writeln!(f, "skipped rows (--skip-bad-rows): {}", self.skipped)?;
        }
        if let Some(s) = &self.smoothing {
            write!(f, "{s}")?;
        }
        if let Some(t) = &self.truth {
            let rms = |s: f64, n: u64| {
                if n == 0 {
                    f64::NAN
                } else {
                    (s / n as f64).sqrt()
                }
            };
            write!(
                f,
                "against truth (horizontal): tracker RMS {:.3} mm",
                rms(t.tracker_sq_sum, t.tracker_n) * 1e3
            )?;
            if t.dead_reckoning_n > 0 {
                write!(
                    f,
                    "; dead reckoning RMS {:.2} mm, max {:.2} mm, at span end median {:.2} mm",
                    rms(t.dead_reckoning_sq_sum, t.dead_reckoning_n) * 1e3,
                    t.dead_reckoning_max * 1e3,
                    median(&t.at_span_end) * 1e3
                )?;
            }
            writeln!(f)?;
        }
        Ok(())
    }
}

/// The estimates lines of the summary.
fn write_estimates(
    f: &mut fmt::Formatter<'_>,
    x: &Estimates,
    start: Option<(f64, f64, Option<usize>)>,
) -> fmt::Result {
    let deg = f64::to_degrees;
    let micro_g = 1e-6 * crate::config::STANDARD_GRAVITY;
    if x.time_offset_estimated {
        write!(
            f,
            "tracker time offset: {:+.3} ms (1 sigma {:.3} ms) after T.csv's times",
            x.time_offset_s * 1e3,
            x.time_offset_sigma_s * 1e3
        )?;
    } else {
        write!(
            f,
            "tracker time offset: {:+.3} ms after T.csv's times, held (not estimated)",
            x.time_offset_s * 1e3
        )?;
    }
    match start {
        Some((o, s, Some(line))) => writeln!(
            f,
            "; started from {:+.3} ms +-{:.3} ms (T.csv line {line})",
            o * 1e3,
            s * 1e3
        )?,
        Some((o, s, None)) => writeln!(
            f,
            "; started from {:+.3} ms +-{:.3} ms (the config)",
            o * 1e3,
            s * 1e3
        )?,
        None => writeln!(f)?,
    }
    writeln!(
        f,
        "AHRS heading error {:+.3} deg (1 sigma {:.3} deg), tilt east {:+.4} north {:+.4} deg, accelerometer bias x {:+.3} y {:+.3} z {:+.3} mg",
        deg(x.heading_error_rad),
        deg(x.heading_sigma_rad),
        deg(x.tilt_rad[0]),
        deg(x.tilt_rad[1]),
        x.bias_mps2.x / micro_g * 1e-3,
        x.bias_mps2.y / micro_g * 1e-3,
        x.bias_mps2.z / micro_g * 1e-3,
    )?;
    writeln!(
        f,
        "accelerometer noise in use {:.0} ug/sqrt(Hz) (configured {:.0}; {} virtual occlusions)",
        x.accel_noise_density / micro_g,
        x.accel_noise_configured / micro_g,
        x.accel_noise_probes
    )
}

/// Replays two sample streams through `engine` into `out`, calling
/// `observe` with every fused state after it is written. Stops at the first
/// malformed row (an input error naming file, line and column), at the
/// first row the engine refuses (the same, saying what was refused), or at
/// a write error.
pub fn replay<RA: BufRead, RT: BufRead, W: Write>(
    engine: &mut Engine,
    ahrs: &mut AhrsReader<RA>,
    tracker: &mut TrackerReader<RT>,
    out: &mut OutputWriter<W>,
    mut observe: impl FnMut(&FusedState),
) -> Result<(), CliError> {
    replay_rows(
        engine,
        ahrs,
        tracker,
        out,
        |_, state, out| {
            write_row(out, state)?;
            observe(state);
            Ok(())
        },
        |_, e| Err(CliError::Input(vec![e])),
    )
}

/// [`replay_rows`] through the smoother: `engine`'s observer holds each
/// occlusion until it is smoothed, and every row goes out (to `out`, then
/// to `observe`) in order, smoothed or as it was; the rows still held at
/// the end of the input go out too.
pub fn replay_smoothed<RA: BufRead, RT: BufRead, W: Write>(
    engine: &mut Engine<Smoother>,
    ahrs: &mut AhrsReader<RA>,
    tracker: &mut TrackerReader<RT>,
    out: &mut OutputWriter<W>,
    mut observe: impl FnMut(&SmoothedRow),
    on_refused: impl FnMut(RefusedKind, InputError) -> Result<(), CliError>,
) -> Result<(), CliError> {
    let mut deliver =
        |row: &SmoothedRow, out: &mut OutputWriter<W>, written: &mut Result<(), CliError>| {
            if written.is_ok() {
                *written = write_row(out, &row.smoothed);
            }
            observe(row);
        };
    replay_rows(
        engine,
        ahrs,
        tracker,
        out,
        |smoother, state, out| {
            let mut written = Ok(());
            smoother.push_row(state, |row| deliver(row, out, &mut written));
            written
        },
        on_refused,
    )?;
    let mut written = Ok(());
    engine
        .observer_mut()
        .finish(|row| deliver(row, out, &mut written));
    written
}

/// Writes one row of OUT.csv.
pub fn write_row<W: Write>(out: &mut OutputWriter<W>, state: &FusedState) -> Result<(), CliError> {
    out.write(state)
        .map_err(|e| CliError::Runtime(anyhow::anyhow!("cannot write the output: {e}")))
}

/// [`replay`], with `deliver` taking each fused state (with the engine's
/// step observer, and the output to write to), and `on_refused` deciding
/// about each row the engine refuses: an error stops the replay, `Ok`
/// skips the row (`--skip-bad-rows`).
pub fn replay_rows<O: StepObserver + Clone, RA: BufRead, RT: BufRead, W: Write>(
    engine: &mut Engine<O>,
    ahrs: &mut AhrsReader<RA>,
    tracker: &mut TrackerReader<RT>,
    out: &mut OutputWriter<W>,
    mut deliver: impl FnMut(&mut O, &FusedState, &mut OutputWriter<W>) -> Result<(), CliError>,
    mut on_refused: impl FnMut(RefusedKind, InputError) -> Result<(), CliError>,
) -> Result<(), CliError> {
    let ahrs_path = ahrs.path().to_path_buf();
    let tracker_path = tracker.path().to_path_buf();
    fuse_placed_streams::<CliError, _, _, O>(
        engine,
        std::iter::from_fn(|| ahrs.next_placed()).map(|r| r.map_err(CliError::from)),
        std::iter::from_fn(|| tracker.next_placed()).map(|r| r.map_err(CliError::from)),
        |observer, state| deliver(observer, state, out),
        |refusal| {
            let (kind, error) = refused_row(&refusal, &ahrs_path, &tracker_path);
            on_refused(kind, error)
        },
    )
}

/// What was wrong with a row the engine refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RefusedKind {
    /// A pitch beyond +-90 deg.
    Pitch,
    /// A specific force above the engine's 500 m/s^2.
    SpecificForce,
    AhrsNonFinite,
    AhrsNotAfterPrevious,
    /// A fix more than 10 km from the tracker.
    FixRange,
    FixNonFinite,
    /// A report older than the engine's state.
    ReportLate,
}

impl RefusedKind {
    pub const ALL: [RefusedKind; 7] = [
        RefusedKind::Pitch,
        RefusedKind::SpecificForce,
        RefusedKind::AhrsNonFinite,
        RefusedKind::AhrsNotAfterPrevious,
        RefusedKind::FixRange,
        RefusedKind::FixNonFinite,
        RefusedKind::ReportLate,
    ];

    /// Whether it is an A.csv row (else a T.csv row).
    pub fn is_ahrs(self) -> bool {
        matches!(
            self,
            RefusedKind::Pitch
                | RefusedKind::SpecificForce
                | RefusedKind::AhrsNonFinite
                | RefusedKind::AhrsNotAfterPrevious
        )
    }

    /// For the summary: "a pitch beyond +-90 deg".
    pub fn describe(self) -> &'static str {
        match self {
            RefusedKind::Pitch => "a pitch beyond +-90 deg",
            RefusedKind::SpecificForce => "a specific force above 500 m/s^2",
            RefusedKind::AhrsNonFinite => "a non-finite value",
            RefusedKind::AhrsNotAfterPrevious => "a time not after the previous sample",
            RefusedKind::FixRange => "a fix more than 10 km from the tracker",
            RefusedKind::FixNonFinite => "a non-finite fix",
            RefusedKind::ReportLate => "a time before the engine's state (late)",
        }
    }

    fn index(self) -> usize {
        self as usize
    }
}

/// Refused rows, counted by kind.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RefusedRows {
    counts: [u64; 7],
}

impl RefusedRows {
    pub fn add(&mut self, kind: RefusedKind) {
        self.counts[kind.index()] += 1;
    }

    pub fn count(&self, kind: RefusedKind) -> u64 {
        self.counts[kind.index()]
    }

    pub fn total(&self) -> u64 {
        self.counts.iter().sum()
    }
}

/// `3 A.csv rows (2 with a pitch beyond +-90 deg, 1 with a specific force
/// above 500 m/s^2), 1 T.csv row (1 with a fix more than 10 km from the
/// tracker)`.
impl fmt::Display for RefusedRows {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut parts = Vec::new();
        for (ahrs, file) in [(true, "A.csv"), (false, "T.csv")] {
            let kinds: Vec<String> = RefusedKind::ALL
                .iter()
                .filter(|k| k.is_ahrs() == ahrs && self.count(**k) > 0)
                .map(|k| format!("{} with {}", self.count(*k), k.describe()))
                .collect();
            let n: u64 = RefusedKind::ALL
                .iter()
                .filter(|k| k.is_ahrs() == ahrs)
                .map(|k| self.count(*k))
                .sum();
            if n > 0 {
                let rows = if n == 1 { "row" } else { "rows" };
                parts.push(format!("{n} {file} {rows} ({})", kinds.join(", ")));
            }
        }
        f.write_str(&parts.join(", "))
    }
}

/// A number for a message: plain while short, else in exponent form.
fn short(x: f64) -> String {
    if x.abs() < 1e6 {
        format!("{x:.3}")
    } else {
        format!("{x:.3e}")
    }
}

/// `|v|`, finite for any finite `v` (1e308 squared is not).
fn norm_without_overflow(v: &nalgebra::Vector3<f64>) -> f64 {
    let m = v.amax();
    if m == 0.0 { 0.0 } else { m * (v / m).norm() }
}

/// What the engine refused, as an error at the row and field concerned.
fn refused_row(
    refusal: &Refusal<RowPlace<7>, RowPlace<5>>,
    ahrs_path: &Path,
    tracker_path: &Path,
) -> (RefusedKind, InputError) {
    let at = |path: &Path, line: usize, column: usize, field: &str, message: String| InputError {
        location: Location::new(path, line, column),
        field: field.to_string(),
        message,
    };
    match *refusal {
        Refusal::Ahrs { sample, place, why } => {
            let col = |name: &str| AHRS_COLUMNS.iter().position(|c| *c == name).unwrap_or(0);
            let (kind, field, message) = match why {
                // The engine's own test: beyond 90 deg by more than rounding.
                Refused::OutOfRange
                    if sample.attitude.pitch.abs() > std::f64::consts::FRAC_PI_2 + 1e-9 =>
                {
                    (
                        RefusedKind::Pitch,
                        "pitch_deg",
                        format!(
                            "{} deg: the engine refuses a pitch beyond +-90 deg (the eq. 7 angles have pitch in [-90, 90])",
                            short(sample.attitude.pitch.to_degrees())
                        ),
                    )
                }
                Refused::OutOfRange => (
                    RefusedKind::SpecificForce,
                    // The largest component's column.
                    ["f_x", "f_y", "f_z"][sample.f_b.iamax()],
                    format!(
                        "|f| = {} m/s^2: the engine refuses a specific force above {MAX_SPECIFIC_FORCE} m/s^2 (51 g; no AHRS on a vehicle measures that)",
                        short(norm_without_overflow(&sample.f_b))
                    ),
                ),
                Refused::NonFinite => (
                    RefusedKind::AhrsNonFinite,
                    "t_s",
                    "the engine refuses a sample with a non-finite value".to_string(),
                ),
                Refused::NotAfterPrevious => (
                    RefusedKind::AhrsNotAfterPrevious,
                    "t_s",
                    "the engine refuses a sample not after the previous one".to_string(),
                ),
            };
            let column = place.columns[col(field)];
            (kind, at(ahrs_path, place.line, column, field, message))
        }
        Refusal::Tracker { report, place, why } => {
            let col = |name: &str| TRACKER_COLUMNS.iter().position(|c| *c == name).unwrap_or(0);
            let (kind, field, message) = match why {
                Refused::OutOfRange => (
                    RefusedKind::FixRange,
                    "x_mm",
                    format!(
                        "the fix is {} m from the tracker: the engine refuses fixes more than {} km away",
                        short(report.position.map_or(f64::NAN, |p| p.norm())),
                        MAX_FIX_RANGE_M / 1000.0
                    ),
                ),
                Refused::NonFinite => (
                    RefusedKind::FixNonFinite,
                    "x_mm",
                    "the engine refuses a fix with a non-finite coordinate".to_string(),
                ),
                Refused::NotAfterPrevious => (
                    RefusedKind::ReportLate,
                    "t_s",
                    "the engine refuses a report older than its state (late)".to_string(),
                ),
            };
            let column = place.columns[col(field)];
            (kind, at(tracker_path, place.line, column, field, message))
        }
    }
}
