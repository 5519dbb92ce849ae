//! Driving the engine from two time-ordered streams: the merge that replay,
//! the benchmarks and the accuracy tests share.

use crate::core::engine::{AhrsSample, Engine, FusedState, TrackerReport};

/// Feeds `engine` the AHRS samples and tracker reports of two time-ordered
/// streams, each report before the first AHRS sample at or after its time,
/// and hands every fused state to `on_state`. Stops at the first error of
/// either stream or of `on_state`. Samples the engine refuses (which a
/// validated file never contains) are counted by the engine and skipped.
pub fn fuse_streams<E>(
    engine: &mut Engine,
    ahrs: impl IntoIterator<Item = Result<AhrsSample, E>>,
    tracker: impl IntoIterator<Item = Result<TrackerReport, E>>,
    mut on_state: impl FnMut(&FusedState) -> Result<(), E>,
) -> Result<(), E> {
    let mut tracker = tracker.into_iter().peekable();
    for sample in ahrs {
        let sample = sample?;
        while let Some(next) = tracker.peek() {
            match next {
                Ok(r) if r.t <= sample.t => {
                    let _ = engine.on_tracker(*r);
                    tracker.next();
                }
                Ok(_) => break,
                Err(_) => {
                    if let Some(Err(e)) = tracker.next() {
                        return Err(e);
                    }
                }
            }
        }
        if let Ok(state) = engine.on_ahrs(sample) {
            on_state(&state)?;
        }
    }
    // Reports after the last AHRS sample produce no output; surface their
    // errors all the same, so a damaged file is never silently accepted.
    for r in tracker {
        r?;
    }
    Ok(())
}
