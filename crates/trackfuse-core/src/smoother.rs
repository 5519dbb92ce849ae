//! Fixed-interval smoothing of dead reckoning (`trackfuse replay
//! --smooth`): a position inside an occlusion tied to the fixes after it
//! as well as to those before it.
//!
//! The forward engine dead-reckons through an occlusion with the
//! error-state filter's covariance growing; the first fix after it
//! measures how far dead reckoning drifted. Looking back, the smoother
//! spreads that correction over the occlusion as the covariance says the
//! error grew: a modified Bryson-Frazier smoother (Bierman, *Factorization
//! Methods for Discrete Sequential Estimation*, 1977, ch. VIII), the
//! Rauch-Tung-Striebel smoother's result without inverting a covariance.
//! Going backwards from the end of a span with the adjoint `lambda` and its
//! information `Lambda` (both zero there):
//!
//! ```text
//! at a fix        lambda <- H^T S^-1 y + (I - K H)^T lambda
//!                 Lambda <- H^T S^-1 H + (I - K H)^T Lambda (I - K H)
//! at a step Phi   lambda <- Phi^T lambda,  Lambda <- Phi^T Lambda Phi
//! smoothed        dx = P lambda,  P_s = P - P Lambda P
//! ```
//!
//! with `P` the forward covariance after each step, `y`, `S`, `H` and `K`
//! what the forward filter had at each fix. `dx` is the error-state
//! correction of the forward solution (position, velocity, and the
//! attitude error that moves the reflector through the lever arm).
//!
//! Streaming, in bounded memory: rows pass through at once while the beam
//! is visible. An occlusion (a run of `dead_reckoning` rows) is held with
//! the covariance steps since the fix before it; after the reacquisition
//! the steps of [`SMOOTHING_TAIL_S`] more of tracking are taken in (their
//! fixes pin down the velocity and heading at the occlusion's end), then
//! the backward pass runs over the span and the rows go out in order. An
//! occlusion is at most `fusion.max_dead_reckoning_s` long (the output
//! turns `invalid` then), so that is what the memory is bounded by, not
//! the recording's length. The held rows and steps are kept in two
//! vectors that grow to the longest span and are reused after it: offline
//! post-processing, not the daemon's per-sample path.
//!
//! Rows are smoothed only inside occlusions that end in a reacquisition.
//! `tracker` rows are the fixes themselves and stay as they are; an
//! occlusion that ends `invalid` (no fix within the cap), at the end of the
//! recording, or in a restart that could not weigh its fix is left as the
//! forward filter had it ([`SmoothingStats`] counts them).

use crate::filter::{
    B, Cov, ErrorStateFilter, ErrorVector, FixMeasurement, HEADING, N, P, PSI, TAU, Transition, V,
    Weighed,
};
use crate::fused::{FusedState, Mode};
use crate::steps::StepObserver;
use crate::time::Timestamp;
use nalgebra::{Matrix3, SMatrix, Vector3};

/// How long after a reacquisition the backward pass starts, s: the fixes
/// of this much tracking after an occlusion take part in smoothing it.
pub const SMOOTHING_TAIL_S: f64 = 2.0;

/// A fix of the tail takes part in the backward pass only while its
/// normalised innovation squared is within this: chi-square with 3 degrees
/// of freedom at 99.9 % ([`crate::engine::NIS_BUCKET_BOUNDS`]'s last).
pub const CONSISTENT_NIS: f64 = 16.266;

/// Whether a fix after the reacquisition may take part in the backward
/// pass: its innovation is consistent ([`CONSISTENT_NIS`]), what the time
/// offset's uncertainty adds to it (the reflector's velocity times the
/// offset's sigma) is no more than the fix's own noise, and the filter
/// took it with its optimal gain.
///
/// The recursion is exact only for optimal gains. A fix taken while the
/// vehicle stands has its heading gain zeroed by the filter
/// (`FixModel::hold_heading`): through a run of them, with a heading off
/// by degrees, the backward pass claimed more than the covariance allows
/// (smoothed variances below zero) and moved a simulated occlusion by
/// decimetres.
///
/// The time offset is the same for every fix, and the filter holds it as
/// a consider state (`crate::filter`): its uncertainty is in each fix's
/// `S`, as if independent from fix to fix. While it is large (the offset
/// still settling, the vehicle moving), consecutive fixes share an error
/// of up to a millimetre that the backward pass would add up over the
/// tail as information it is not: a few hundred fixes of it pulled a
/// simulated occlusion by decimetres. The reacquisition itself always
/// counts (one fix, its noise honestly stated).
fn independent_enough(fix: &Weighed, cov: &Cov) -> bool {
    let m = fix.measurement();
    let offset_var = m.model.h_tau.norm_squared() * cov[(TAU, TAU)].max(0.0);
    fix.innovation.d2 <= CONSISTENT_NIS && offset_var <= m.noise_var.min() && !m.model.hold_heading
}

/// Covariance steps held at most (a guard: an occlusion ends at
/// `fusion.max_dead_reckoning_s`, 100 steps a second, long before this).
pub const MAX_HELD_STEPS: usize = 1 << 20;

/// What became of one output row.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowFate {
    /// Outside an occlusion: as the forward filter had it.
    Passed,
    /// Inside an occlusion that ended in a reacquisition: smoothed.
    Smoothed,
    /// Inside an occlusion that could not be smoothed: as the forward
    /// filter had it.
    ForwardOnly,
}

/// One output row, forward and smoothed (the same but in a smoothed
/// occlusion).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SmoothedRow {
    pub forward: FusedState,
    pub smoothed: FusedState,
    pub fate: RowFate,
}

/// What smoothing did over a recording.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SmoothingStats {
    /// Occlusions that ended in a reacquisition and were smoothed.
    pub smoothed: u64,
    /// Occlusions left forward-only: they ended `invalid` (no fix within
    /// `fusion.max_dead_reckoning_s`), at the end of the recording, or in
    /// a restart without a weighed fix.
    pub ended_invalid: u64,
    pub ended_unfinished: u64,
    pub ended_restart: u64,
    /// Each smoothed occlusion's largest horizontal correction, m.
    pub worst_corrections_m: Vec<f64>,
    /// Rows smoothed.
    pub rows_smoothed: u64,
}

impl SmoothingStats {
    /// Occlusions left as the forward filter had them.
    pub fn forward_only(&self) -> u64 {
        self.ended_invalid + self.ended_unfinished + self.ended_restart
    }
}

#[derive(Debug, Clone, Copy)]
#[allow(
    clippy::large_enum_variant,
    reason = "held beside a 13x13 covariance, which dwarfs the difference"
)]
enum StepKind {
    Propagated(Transition),
    Updated {
        fix: FixMeasurement,
        gain: SMatrix<f64, N, 3>,
    },
    /// The span ends here: the solution restarted, or a fix the
    /// recursion cannot go back through. With a fix weighed against the
    /// prediction before it, that fix is the span's last measurement.
    /// (As a span's first step: where the next occlusion's span starts.)
    Ended(Option<FixMeasurement>),
}

#[derive(Debug, Clone, Copy)]
struct Step {
    t: Timestamp,
    kind: StepKind,
    /// The covariance after the step (`None`: the solution was dropped).
    cov: Option<Cov>,
}

#[derive(Debug, Clone, Copy)]
struct HeldRow {
    /// What goes out for it: the forward row, and once decided the
    /// smoothed one.
    out: SmoothedRow,
    /// Steps recorded before the row: it lies between step
    /// `steps_before - 1` and step `steps_before`.
    steps_before: usize,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// The beam is visible: rows go out at once.
    Passing,
    /// Inside an occlusion.
    Occluded,
    /// Reacquired; taking in the fixes until `until`.
    Tail { until: Timestamp },
}

/// The smoother: a [`StepObserver`] of the replay's engine, fed every
/// output row with [`Smoother::push_row`].
#[derive(Debug, Clone)]
pub struct Smoother {
    c_g_n: Matrix3<f64>,
    lever_arm_b: Vector3<f64>,
    tail_ns: i64,
    steps: Vec<Step>,
    rows: Vec<HeldRow>,
    phase: Phase,
    /// `rows[..decided]` are decided and go out next.
    decided: usize,
    stats: SmoothingStats,
}

impl StepObserver for Smoother {
    fn propagated(&mut self, t: Timestamp, step: &Transition, cov: &Cov) {
        self.hold(Step {
            t,
            kind: StepKind::Propagated(*step),
            cov: Some(without_time_offset(cov)),
        });
    }

    fn updated(&mut self, t: Timestamp, fix: &Weighed, cov: &Cov) {
        let update = Step {
            t,
            kind: StepKind::Updated {
                fix: fix.measurement(),
                gain: fix.gain(),
            },
            cov: Some(without_time_offset(cov)),
        };
        match self.phase {
            // Only the steps since the last fix can start an occlusion.
            Phase::Passing => self.steps.clear(),
            Phase::Occluded => {
                self.phase = Phase::Tail {
                    until: Timestamp(t.0.saturating_add(self.tail_ns)),
                };
            }
            Phase::Tail { .. } if !independent_enough(fix, cov) => {
                // The fixes from here on would be weighed as far more than
                // they are; the span ends before this one.
                self.smooth_held();
                self.steps.clear();
            }
            Phase::Tail { .. } => {}
        }
        self.hold(update);
    }

    fn restarted(&mut self, t: Timestamp, fix: Option<&Weighed>, cov: Option<&Cov>) {
        let fix = fix.map(Weighed::measurement);
        match self.phase {
            Phase::Passing => {}
            Phase::Occluded if fix.is_some() => {
                // Reacquired by a reset: the fix weighed against the
                // prediction is the occlusion's last measurement.
                self.steps.push(Step {
                    t,
                    kind: StepKind::Ended(fix),
                    cov: None,
                });
                self.smooth_held();
            }
            Phase::Occluded => self.leave_forward_only(Ending::Restart),
            Phase::Tail { .. } => self.smooth_held(),
        }
        // The new solution's covariance starts the next span.
        self.steps.clear();
        self.steps.push(Step {
            t,
            kind: StepKind::Ended(None),
            cov: cov.map(without_time_offset),
        });
    }
}

/// Why an occlusion is left forward-only.
#[derive(Debug, Clone, Copy)]
enum Ending {
    Invalid,
    Unfinished,
    Restart,
}

impl Smoother {
    /// A smoother for an engine with alignment `c_g_n` and lever arm
    /// `lever_arm_b` (m, in b), taking in `tail_s` of tracking after each
    /// reacquisition ([`SMOOTHING_TAIL_S`]).
    pub fn new(c_g_n: Matrix3<f64>, lever_arm_b: Vector3<f64>, tail_s: f64) -> Self {
        Self {
            c_g_n,
            lever_arm_b,
            tail_ns: (tail_s.max(0.0) * 1e9) as i64,
            steps: Vec::new(),
            rows: Vec::new(),
            phase: Phase::Passing,
            decided: 0,
            stats: SmoothingStats::default(),
        }
    }

    pub fn stats(&self) -> &SmoothingStats {
        &self.stats
    }

    /// Rows held now (for the memory bound's tests).
    pub fn held(&self) -> (usize, usize) {
        (self.rows.len(), self.steps.len())
    }

    fn hold(&mut self, step: Step) {
        if self.steps.len() >= MAX_HELD_STEPS {
            // Never reached through the engine (an occlusion ends at the
            // dead-reckoning cap); kept so that no input can grow it.
            self.leave_forward_only(Ending::Unfinished);
            self.steps.clear();
        }
        self.steps.push(step);
    }

    /// Takes the engine's output row `state` (after the engine's steps up
    /// to it were observed) and hands every row that is ready to `emit`,
    /// in order.
    pub fn push_row(&mut self, state: &FusedState, mut emit: impl FnMut(&SmoothedRow)) {
        let row = HeldRow {
            out: passed(state),
            steps_before: self.steps.len(),
        };
        match (self.phase, state.mode) {
            (Phase::Passing, Mode::DeadReckoning) => {
                self.phase = Phase::Occluded;
                self.rows.push(row);
            }
            (Phase::Passing, mode) if self.rows.is_empty() => {
                if mode == Mode::Invalid {
                    // No occlusion starts from the steps before an invalid
                    // row (the next needs a fix first, which restarts):
                    // a long invalid stretch must not pile them up.
                    self.steps.clear();
                }
                emit(&row.out);
            }
            (Phase::Passing, _) => {
                self.rows.push(row);
                self.decided = self.rows.len();
            }
            (Phase::Occluded, Mode::DeadReckoning) => self.rows.push(row),
            (Phase::Occluded, _) => {
                // `invalid`: no fix within the cap. (A `tracker` row comes
                // only after an update, which ends the occlusion first.)
                self.rows.push(row);
                self.leave_forward_only(Ending::Invalid);
            }
            (Phase::Tail { until }, mode) => {
                if mode == Mode::DeadReckoning {
                    // The next occlusion began within the tail.
                    self.smooth_held();
                    self.phase = Phase::Occluded;
                    self.rows.push(HeldRow {
                        steps_before: self.steps.len(),
                        ..row
                    });
                } else {
                    self.rows.push(row);
                    if mode == Mode::Invalid || state.t >= until {
                        self.smooth_held();
                    }
                }
            }
        }
        self.emit_ready(&mut emit);
    }

    /// The end of the recording: what is still held goes out (an
    /// occlusion without a reacquisition forward-only).
    pub fn finish(&mut self, mut emit: impl FnMut(&SmoothedRow)) {
        match self.phase {
            Phase::Passing => {}
            Phase::Occluded => self.leave_forward_only(Ending::Unfinished),
            Phase::Tail { .. } => self.smooth_held(),
        }
        self.emit_ready(&mut emit);
    }

    /// Hands out the rows decided so far (the front of `rows`).
    fn emit_ready(&mut self, emit: &mut impl FnMut(&SmoothedRow)) {
        for r in self.rows.drain(..self.decided) {
            emit(&r.out);
        }
        self.decided = 0;
    }

    /// Every held row undecided so far goes out as the forward filter had
    /// it; the occlusion is counted as left forward-only.
    fn leave_forward_only(&mut self, why: Ending) {
        match why {
            Ending::Invalid => self.stats.ended_invalid += 1,
            Ending::Unfinished => self.stats.ended_unfinished += 1,
            Ending::Restart => self.stats.ended_restart += 1,
        }
        for r in &mut self.rows[self.decided..] {
            r.out.fate = if r.out.forward.mode == Mode::DeadReckoning {
                RowFate::ForwardOnly
            } else {
                RowFate::Passed
            };
        }
        self.decided = self.rows.len();
        self.phase = Phase::Passing;
        self.keep_steps_since_last_fix();
    }

    /// The backward pass over the held steps, from the last one (the end
    /// of the tail, or a restart from a weighed fix) to the first (the fix
    /// before the occlusion); smooths the occlusion's rows.
    fn smooth_held(&mut self) {
        let mut adjoint = Backward::new();
        let mut worst = 0.0f64;
        let mut r = self.rows.len();
        // The smoothed correction at the step after the rows being done.
        let mut later: Option<(Timestamp, ErrorVector)> = None;
        for j in (0..self.steps.len()).rev() {
            let step = self.steps[j];
            let terminal = j + 1 == self.steps.len();
            let dx = match (step.kind, step.cov) {
                // After the span's end: the rows before it are done with
                // the steps before it.
                (StepKind::Ended(_), _) if terminal => None,
                (_, None) => None,
                (_, Some(cov)) => Some(cov * adjoint.lambda),
            };
            while r > self.decided && self.rows[r - 1].steps_before > j {
                r -= 1;
                let row = &mut self.rows[r];
                if row.out.forward.mode != Mode::DeadReckoning {
                    row.out.fate = RowFate::Passed;
                    continue;
                }
                match (dx, step.cov) {
                    (Some(dx_j), Some(cov)) => {
                        let dx_row = interpolate(step.t, dx_j, later, row.out.forward.t);
                        row.out = smoothed_row(
                            &row.out.forward,
                            &dx_row,
                            &cov,
                            &adjoint.info,
                            &self.c_g_n,
                            &self.lever_arm_b,
                        );
                        let h = row.out.smoothed.position - row.out.forward.position;
                        worst = worst.max(h.x.hypot(h.y));
                        self.stats.rows_smoothed += 1;
                    }
                    _ => row.out.fate = RowFate::ForwardOnly,
                }
            }
            later = dx.map(|d| (step.t, d));
            match step.kind {
                StepKind::Propagated(tr) => adjoint.through_step(&tr),
                StepKind::Updated { fix, gain } => adjoint.through_fix(&fix, Some(&gain)),
                StepKind::Ended(Some(fix)) if terminal => adjoint.through_fix(&fix, None),
                // The start of the held span.
                StepKind::Ended(_) => break,
            }
        }
        for row in &mut self.rows[self.decided..r] {
            // Before the first held step (cannot happen: the span starts
            // at the fix before the occlusion); forward-only.
            row.out.fate = if row.out.forward.mode == Mode::DeadReckoning {
                RowFate::ForwardOnly
            } else {
                RowFate::Passed
            };
        }
        self.stats.smoothed += 1;
        self.stats.worst_corrections_m.push(worst);
        self.decided = self.rows.len();
        self.phase = Phase::Passing;
        self.keep_steps_since_last_fix();
    }

    /// Drops the held steps before the last fix or restart: only the steps
    /// since can start the next occlusion.
    fn keep_steps_since_last_fix(&mut self) {
        let last = self
            .steps
            .iter()
            .rposition(|s| !matches!(s.kind, StepKind::Propagated(_)));
        match last {
            Some(i) => {
                self.steps.drain(..i);
            }
            None => self.steps.clear(),
        }
    }
}

/// The backward recursion's adjoint `lambda` and its information `Lambda`.
struct Backward {
    lambda: ErrorVector,
    info: Cov,
}

impl Backward {
    fn new() -> Self {
        Self {
            lambda: ErrorVector::zeros(),
            info: Cov::zeros(),
        }
    }

    /// Back through a covariance step: `Phi^T lambda`, `Phi^T Lambda Phi`,
    /// with `Phi`'s sparsity spelled out (a dense product is six times the
    /// work, and this runs at every 10 ms step of every span).
    fn through_step(&mut self, tr: &Transition) {
        let mut row = self.lambda.transpose();
        times_transition(row.as_mut_slice(), 1, tr);
        self.lambda = row.transpose();
        // Phi^T Lambda Phi = ((Lambda Phi)^T Phi)^T, Lambda symmetric.
        times_transition(self.info.as_mut_slice(), N, tr);
        self.info.transpose_mut();
        times_transition(self.info.as_mut_slice(), N, tr);
    }

    /// Back through a fix with gain `gain` (`None`: the fix ends the span,
    /// nothing after it counts). The time offset is a consider state of
    /// the filter, never updated by a fix, and it is not smoothed either:
    /// its column of `H` is left out (its uncertainty stays in `S`).
    fn through_fix(&mut self, fix: &FixMeasurement, gain: Option<&SMatrix<f64, N, 3>>) {
        let mut h = fix.model.matrix();
        h.column_mut(TAU).fill(0.0);
        let hts = h.transpose() * fix.s_inv;
        let own = hts * h;
        match gain {
            Some(k) => {
                let a = Cov::identity() - k * h;
                self.lambda = hts * fix.residual + a.transpose() * self.lambda;
                self.info = own + a.transpose() * self.info * a;
            }
            None => {
                self.lambda = hts * fix.residual;
                self.info = own;
            }
        }
    }
}

/// Replaces the `rows` x N column-major matrix `m` by `m Phi`: column
/// `v_i` gains `d` times column `p_i`, each bias and attitude-error column
/// `k` gains the velocity columns weighted by column `k` of `g`, and the
/// attitude-error columns decay (`Phi` as [`Transition::matrix`] has it).
fn times_transition(m: &mut [f64], rows: usize, tr: &Transition) {
    let col = |j: usize| j * rows..(j + 1) * rows;
    for k in 0..6 {
        let decay = match B + k {
            j if j == HEADING => tr.heading_decay,
            j if j >= PSI => tr.tilt_decay,
            _ => 1.0,
        };
        let mut acc = [0.0f64; N];
        let acc = &mut acc[..rows];
        for i in 0..3 {
            let w = tr.g[(i, k)];
            for (a, x) in acc.iter_mut().zip(&m[col(V + i)]) {
                *a += w * x;
            }
        }
        for (x, a) in m[col(B + k)].iter_mut().zip(acc.iter()) {
            *x = *x * decay + a;
        }
    }
    for i in 0..3 {
        let (head, tail) = m.split_at_mut(col(V + i).start);
        for (v, p) in tail[..rows].iter_mut().zip(&head[col(P + i)]) {
            *v += tr.d * p;
        }
    }
}

/// The correction at a row at `t`, between the step at `t_j` and the one
/// after it: linear in time between their corrections.
fn interpolate(
    t_j: Timestamp,
    dx_j: ErrorVector,
    later: Option<(Timestamp, ErrorVector)>,
    t: Timestamp,
) -> ErrorVector {
    match later {
        Some((t_next, dx_next)) if t_next > t_j => {
            let w = (t.secs_since(t_j) / t_next.secs_since(t_j)).clamp(0.0, 1.0);
            dx_j + (dx_next - dx_j) * w
        }
        _ => dx_j,
    }
}

/// A dead-reckoned row corrected by `dx`, with the smoothed covariance
/// `cov - cov Lambda cov` as its sigma.
fn smoothed_row(
    state: &FusedState,
    dx: &ErrorVector,
    cov: &Cov,
    info: &Cov,
    c_g_n: &Matrix3<f64>,
    lever_arm_b: &Vector3<f64>,
) -> SmoothedRow {
    // The lever arm in g as the row's (corrected) attitude has it.
    let lever_g = c_g_n.transpose() * state.c_b_n * lever_arm_b;
    let cols = ErrorStateFilter::lever_columns(c_g_n, &lever_g);
    // H of the reflector position: [I, 0, 0, L, 0].
    let mut m: SMatrix<f64, 3, N> = cov.fixed_rows::<3>(P).into_owned();
    m += cols * cov.fixed_rows::<3>(PSI);
    let forward_cov = m.fixed_columns::<3>(P) + m.fixed_columns::<3>(PSI) * cols.transpose();
    let removed = m * info * m.transpose();
    let mut smoothed = *state;
    smoothed.position += dx.fixed_rows::<3>(P) + cols * dx.fixed_rows::<3>(PSI);
    smoothed.velocity += dx.fixed_rows::<3>(V);
    for a in 0..3 {
        let var = forward_cov[(a, a)] - removed[(a, a)];
        // Rounding can take a variance the fixes pinned down below zero:
        // the forward one is then the honest bound.
        if var > 0.0 && var.is_finite() {
            smoothed.sigma[a] = var.sqrt();
        }
    }
    SmoothedRow {
        forward: *state,
        smoothed,
        fate: RowFate::Smoothed,
    }
}

/// `cov` without the time offset's row and column.
fn without_time_offset(cov: &Cov) -> Cov {
    let mut c = *cov;
    c.row_mut(TAU).fill(0.0);
    c.column_mut(TAU).fill(0.0);
    c
}

fn passed(state: &FusedState) -> SmoothedRow {
    SmoothedRow {
        forward: *state,
        smoothed: *state,
        fate: RowFate::Passed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::Engine;
    use crate::engine::tests::{level, test_config};
    use crate::samples::TrackerReport;

    /// What one run of the engine and the smoother gave.
    struct Run {
        forward: Vec<FusedState>,
        rows: Vec<SmoothedRow>,
        stats: SmoothingStats,
        most_held_rows: usize,
        most_held_steps: usize,
        fix: Vector3<f64>,
    }

    /// A vehicle standing at one place, 200 Hz AHRS, 100 Hz fixes but in
    /// the `occluded` windows (ms); from `bias_from_ms` on, the
    /// accelerometer reads 5 mm/s^2 more along x than the filter knows.
    fn run(occluded: &[(i64, i64)], end_ms: i64, bias_from_ms: i64) -> Run {
        let cfg = test_config();
        let smoother = Smoother::new(cfg.c_g_n, cfg.lever_arm_b, SMOOTHING_TAIL_S);
        let mut engine = Engine::with_observer(cfg, smoother);
        let fix = Vector3::new(12.0, -3.0, 0.5);
        let (mut forward, mut rows) = (Vec::new(), Vec::new());
        let (mut most_held_rows, mut most_held_steps) = (0, 0);
        for t_ms in (0..end_ms).step_by(5) {
            let visible = !occluded.iter().any(|&(a, b)| (a..b).contains(&t_ms));
            if t_ms % 10 == 0 && visible {
                engine
                    .on_tracker(TrackerReport {
                        t: Timestamp(t_ms * 1_000_000),
                        position: Some(fix),
                    })
                    .unwrap();
            }
            let mut sample = level(t_ms);
            if t_ms >= bias_from_ms {
                sample.f_b.x += 0.005;
            }
            let state = engine.on_ahrs(sample).unwrap();
            forward.push(state);
            engine.observer_mut().push_row(&state, |r| rows.push(*r));
            let (held_rows, held_steps) = engine.observer().held();
            most_held_rows = most_held_rows.max(held_rows);
            most_held_steps = most_held_steps.max(held_steps);
        }
        engine.observer_mut().finish(|r| rows.push(*r));
        Run {
            forward,
            stats: engine.observer().stats().clone(),
            rows,
            most_held_rows,
            most_held_steps,
            fix,
        }
    }

    fn horizontal(v: Vector3<f64>) -> f64 {
        v.x.hypot(v.y)
    }

    /// Every row goes out once, in order, its forward part as the engine
    /// gave it; nothing but dead-reckoned rows changes.
    fn assert_rows_kept(r: &Run) {
        assert_eq!(r.rows.len(), r.forward.len());
        for (row, f) in r.rows.iter().zip(&r.forward) {
            assert_eq!(row.forward, *f);
            if row.fate != RowFate::Smoothed {
                assert_eq!(row.smoothed, *f);
            }
            assert_eq!(row.smoothed.mode, f.mode);
            assert_eq!(row.smoothed.t, f.t);
        }
    }

    #[test]
    fn the_structured_transition_matches_the_dense_one() {
        let mut g = SMatrix::<f64, 3, 6>::zeros();
        for (i, x) in g.iter_mut().enumerate() {
            *x = (i as f64 * 0.37).sin() * 0.01;
        }
        let tr = Transition {
            d: 0.01,
            g,
            tilt_decay: 0.9998,
            heading_decay: 0.9995,
        };
        let phi = tr.matrix();
        let mut info = Cov::from_fn(|i, j| ((i * N + j) as f64 * 0.11).cos());
        info = info * info.transpose();
        let lambda = ErrorVector::from_fn(|i, _| (i as f64 * 0.7).sin());
        let mut b = Backward { lambda, info };
        b.through_step(&tr);
        let dense_info = phi.transpose() * info * phi;
        assert!((b.lambda - phi.transpose() * lambda).amax() < 1e-14);
        assert!((b.info - dense_info).amax() < 1e-12 * dense_info.amax());
    }

    #[test]
    fn an_occlusion_is_tied_to_the_fix_after_it() {
        let r = run(&[(5_000, 8_000)], 12_000, 5_000);
        assert_rows_kept(&r);
        assert_eq!(r.stats.smoothed, 1);
        assert_eq!(r.stats.forward_only(), 0);
        let dr: Vec<&SmoothedRow> = r
            .rows
            .iter()
            .filter(|x| x.forward.mode == Mode::DeadReckoning)
            .collect();
        assert!(dr.len() > 500, "{} dead-reckoned rows", dr.len());
        assert!(dr.iter().all(|x| x.fate == RowFate::Smoothed));
        let last = dr.last().unwrap();
        let forward_end = horizontal(last.forward.position - r.fix);
        // Half the bias over 3 s squared: about 22 mm.
        assert!(forward_end > 0.01, "forward error at the end {forward_end}");
        let worst = dr
            .iter()
            .map(|x| horizontal(x.smoothed.position - r.fix))
            .fold(0.0, f64::max);
        assert!(
            worst <= 0.25 * forward_end,
            "smoothed worst {worst} against forward end {forward_end}"
        );
        // The smoothed sigma is never above the forward one, and honest
        // about the error left.
        for x in &dr {
            for a in 0..2 {
                assert!(x.smoothed.sigma[a] > 0.0);
                assert!(x.smoothed.sigma[a] <= x.forward.sigma[a] * (1.0 + 1e-9));
            }
            let e = horizontal(x.smoothed.position - r.fix);
            assert!(
                e <= 5.0 * x.smoothed.sigma_horizontal(),
                "{e} {:?}",
                x.smoothed.sigma
            );
        }
        assert_eq!(r.stats.rows_smoothed, dr.len() as u64);
        assert_eq!(r.stats.worst_corrections_m.len(), 1);
    }

    #[test]
    fn an_occlusion_past_the_dead_reckoning_cap_is_left_forward_only() {
        // test_config: 10 s of dead reckoning at most.
        let r = run(&[(2_000, 14_000)], 16_000, 2_000);
        assert_rows_kept(&r);
        assert!(r.rows.iter().any(|x| x.forward.mode == Mode::Invalid));
        assert_eq!((r.stats.smoothed, r.stats.ended_invalid), (0, 1));
        for x in r
            .rows
            .iter()
            .filter(|x| x.forward.mode == Mode::DeadReckoning)
        {
            assert_eq!(x.fate, RowFate::ForwardOnly);
        }
    }

    #[test]
    fn a_long_invalid_stretch_holds_nothing() {
        // 10 s of dead reckoning, then 28 s invalid while the engine keeps
        // propagating its covariance.
        let r = run(&[(2_000, 40_000)], 42_000, 2_000);
        assert_rows_kept(&r);
        assert_eq!(r.stats.ended_invalid, 1);
        // The occlusion's 10 s of steps (one per 10 ms) at most.
        assert!(
            r.most_held_steps <= 1_010,
            "{} steps held",
            r.most_held_steps
        );
        assert!(r.most_held_rows <= 2_010, "{} rows held", r.most_held_rows);
    }

    #[test]
    fn an_occlusion_at_the_end_of_the_recording_is_left_forward_only() {
        let r = run(&[(3_000, 6_000)], 5_000, 3_000);
        assert_rows_kept(&r);
        assert_eq!((r.stats.smoothed, r.stats.ended_unfinished), (0, 1));
        assert!(r.rows.iter().all(|x| x.fate != RowFate::Smoothed));
    }

    #[test]
    fn memory_is_bounded_by_the_occlusion_and_the_tail() {
        // A minute with a 1 s occlusion every 6 s, one starting within the
        // tail of another.
        let mut windows: Vec<(i64, i64)> =
            (1..10).map(|i| (i * 6_000, i * 6_000 + 1_000)).collect();
        windows.push((56_000, 56_500));
        let r = run(&windows, 60_000, 0);
        assert_rows_kept(&r);
        assert_eq!(r.stats.smoothed, 10);
        // 1 s of occlusion, the 2 s tail and the timeout before the first
        // dead-reckoned row, at 200 Hz, and a few rows of slack.
        let bound = ((1.0 + SMOOTHING_TAIL_S + 0.1) * 200.0) as usize;
        assert!(r.most_held_rows <= bound, "{} rows held", r.most_held_rows);
    }
}
