//! What the engine does to its error covariance, step by step, for
//! whoever wants to look back over it: the fixed-interval smoother
//! (`crate::smoother`) of `trackfuse replay --smooth`.
//!
//! The engine calls a [`StepObserver`] at every covariance propagation,
//! every fix update and every re-initialisation. The daemon's engine has
//! [`NoObserver`], whose empty methods compile away (what is left of the
//! hook on the per-sample path is inlining it moved: about 1 % of a
//! replay's instructions, docs/performance.md).

use crate::filter::{Cov, Transition, Weighed};
use crate::time::Timestamp;

/// Told about every change of the engine's covariance, in order.
pub trait StepObserver {
    /// The covariance was propagated to `t` by `step`; `cov` is the result.
    fn propagated(&mut self, t: Timestamp, step: &Transition, cov: &Cov);
    /// A fix at `t`, weighed against the covariance just propagated to
    /// `t`, was applied; `cov` is the covariance after it.
    fn updated(&mut self, t: Timestamp, fix: &Weighed, cov: &Cov);
    /// The solution started again at `t`, not by a Kalman update: from a
    /// fix outside the gate (`fix`: how it weighed against the prediction
    /// before the reset, `None` if it could not be weighed), a first fix, a
    /// restart after an AHRS gap, or dropped after a numerical accident
    /// (`cov` is then `None`). Whatever the covariance was before says
    /// nothing about what comes after.
    fn restarted(&mut self, t: Timestamp, fix: Option<&Weighed>, cov: Option<&Cov>);
}

/// The observer of an engine nobody looks back over.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct NoObserver;

impl StepObserver for NoObserver {
    #[inline(always)]
    fn propagated(&mut self, _: Timestamp, _: &Transition, _: &Cov) {}
    #[inline(always)]
    fn updated(&mut self, _: Timestamp, _: &Weighed, _: &Cov) {}
    #[inline(always)]
    fn restarted(&mut self, _: Timestamp, _: Option<&Weighed>, _: Option<&Cov>) {}
}
