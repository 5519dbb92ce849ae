//! What the two source tasks share: handing events to the fusion task
//! without waiting, and reporting the decoder's bad lines, both counted
//! and logged at most once a second.

use std::sync::atomic::AtomicU64;

use tokio::sync::mpsc::Sender;
use tokio::sync::mpsc::error::TrySendError;

use crate::service::SourceEvent;
use crate::service::ratelimit::RateLimit;
use crate::service::status::{Metrics, Status};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::line::TextCounters;

/// " (N similar suppressed)" or nothing.
pub fn suppressed(n: u64) -> String {
    if n == 0 {
        String::new()
    } else {
        format!(" ({n} similar suppressed)")
    }
}

/// The counting and logging of one source ("AHRS", "tracker").
#[derive(Debug)]
pub struct SourceLog {
    name: &'static str,
    errors_seen: u64,
    bad_lines: RateLimit,
    drops: RateLimit,
}

impl SourceLog {
    pub fn new(name: &'static str) -> Self {
        Self {
            name,
            errors_seen: 0,
            bad_lines: RateLimit::per_second(),
            drops: RateLimit::per_second(),
        }
    }

    /// Hands `event` to the fusion task; a full channel drops it (counted,
    /// logged at most once a second): the source never waits.
    pub fn forward(
        &mut self,
        tx: &Sender<SourceEvent>,
        event: SourceEvent,
        status: &Status,
        now: Timestamp,
    ) {
        if let Err(TrySendError::Full(_)) = tx.try_send(event) {
            Metrics::add(&status.metrics.source_drops, 1);
            if let Some(n) = self.drops.check(now) {
                tracing::warn!(
                    "fusion is not keeping up: {} input dropped{}",
                    self.name,
                    suppressed(n)
                );
            }
        }
    }

    /// Counts the lines the decoder skipped since the last call into
    /// `bad_lines` and logs them, at most once a second.
    pub fn note_decoder(&mut self, c: &TextCounters, bad_lines: &AtomicU64, now: Timestamp) {
        if let Some(n) = self.note_errors(c.errors(), bad_lines, now) {
            tracing::warn!(
                "{}: bad lines skipped (so far: {} bad checksum, {} wrong field count, {} bad number, {} bad status, {} oversize){}",
                self.name,
                c.bad_checksum,
                c.wrong_field_count,
                c.bad_number,
                c.bad_status,
                c.oversize,
                suppressed(n)
            );
        }
    }

    /// Counts a decoder's new errors (`total` so far) into `bad`; returns
    /// `Some(suppressed)` when a warning line may be written now.
    pub fn note_errors(&mut self, total: u64, bad: &AtomicU64, now: Timestamp) -> Option<u64> {
        if total <= self.errors_seen {
            return None;
        }
        Metrics::add(bad, total - self.errors_seen);
        self.errors_seen = total;
        self.bad_lines.check(now)
    }
}
