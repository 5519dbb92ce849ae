//! Driving the engine from two time-ordered streams: the merge that replay,
//! the benchmarks and the accuracy tests share.

use trackfuse_core::engine::{Engine, Refused};
use trackfuse_core::fused::FusedState;
use trackfuse_core::samples::{AhrsSample, TrackerReport};
use trackfuse_core::steps::StepObserver;

/// An input the engine refused, with where it came from (`PA`, `PT`: a
/// row's place in its file, or `()`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Refusal<PA, PT> {
    Ahrs {
        sample: AhrsSample,
        place: PA,
        why: Refused,
    },
    Tracker {
        report: TrackerReport,
        place: PT,
        why: Refused,
    },
}

/// Feeds `engine` the AHRS samples and tracker reports of two time-ordered
/// streams, each report before the first AHRS sample at or after its time,
/// and hands every fused state to `on_state`. Stops at the first error of
/// either stream or of `on_state`. Samples the engine refuses are counted
/// by the engine and skipped ([`fuse_placed_streams`] reports them).
pub fn fuse_streams<E, O: StepObserver + Clone>(
    engine: &mut Engine<O>,
    ahrs: impl IntoIterator<Item = Result<AhrsSample, E>>,
    tracker: impl IntoIterator<Item = Result<TrackerReport, E>>,
    mut on_state: impl FnMut(&FusedState) -> Result<(), E>,
) -> Result<(), E> {
    fuse_placed_streams(
        engine,
        ahrs.into_iter().map(|r| r.map(|s| (s, ()))),
        tracker.into_iter().map(|r| r.map(|t| (t, ()))),
        |_, state| on_state(state),
        |_: Refusal<(), ()>| Ok(()),
    )
}

/// [`fuse_streams`] over items that carry where they came from: each
/// input the engine refuses goes to `on_refused` with its place, which may
/// stop the run with an error (replay without `--skip-bad-rows`) or count
/// it and go on. `on_state` also gets the engine's step observer (the
/// smoother takes each state after the steps that led to it).
pub fn fuse_placed_streams<E, PA, PT, O: StepObserver + Clone>(
    engine: &mut Engine<O>,
    ahrs: impl IntoIterator<Item = Result<(AhrsSample, PA), E>>,
    tracker: impl IntoIterator<Item = Result<(TrackerReport, PT), E>>,
    mut on_state: impl FnMut(&mut O, &FusedState) -> Result<(), E>,
    mut on_refused: impl FnMut(Refusal<PA, PT>) -> Result<(), E>,
) -> Result<(), E> {
    let mut tracker = tracker.into_iter().peekable();
    for item in ahrs {
        let (sample, place) = item?;
        while let Some(next) = tracker.peek() {
            match next {
                Ok((r, _)) if r.t <= sample.t => {
                    if let Some(Ok((report, place))) = tracker.next()
                        && let Err(why) = engine.on_tracker(report)
                    {
                        on_refused(Refusal::Tracker { report, place, why })?;
                    }
                }
                Ok(_) => break,
                Err(_) => {
                    if let Some(Err(e)) = tracker.next() {
                        return Err(e);
                    }
                }
            }
        }
        match engine.on_ahrs(sample) {
            Ok(state) => on_state(engine.observer_mut(), &state)?,
            Err(why) => on_refused(Refusal::Ahrs { sample, place, why })?,
        }
    }
    // Reports after the last AHRS sample produce no output; surface their
    // errors all the same, so a damaged file is never silently accepted.
    // What the engine would refuse of them, a copy of it tells (the
    // engine's own counters stay those of the fused reports).
    let mut probe: Option<Engine<O>> = None;
    for item in tracker {
        let (report, place) = item?;
        let probe = probe.get_or_insert_with(|| engine.clone());
        if let Err(why) = probe.on_tracker(report) {
            on_refused(Refusal::Tracker { report, place, why })?;
        }
    }
    Ok(())
}
