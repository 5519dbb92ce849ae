//! Logging with `tracing`: human-readable on a terminal; under systemd
//! (stderr connected to the journal, `JOURNAL_STREAM` set) no time stamps
//! (the journal adds its own) and the `<N>` priority prefixes of
//! sd-daemon(3), so `journalctl -p warning` works.
//!
//! The level comes from `TRACKFUSE_LOG` (an `EnvFilter` directive such as
//! `debug` or `trackfuse=debug`), default `info`.
//!
//! Nothing that logs ever waits for stderr. A write to stderr blocks when
//! its reader does not read (a terminal paused with Ctrl-S, `| less`, a
//! stuck journald), and the daemon's one runtime thread logs: a blocking
//! write there would stop the telegram stream. So each formatted line is
//! handed with `try_send` to a bounded queue of [`QUEUE_LINES`] lines, and
//! a thread of its own writes them; a line that does not fit is dropped
//! and counted ([`dropped_lines`], on the health endpoint as
//! `trackfuse_dropped_total{reason="log_line"}`), and once stderr takes
//! lines again the writer says how many were lost.

use std::fmt;
use std::io::Write as _;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::time::{Duration, Instant};

use tracing::{Event, Level, Subscriber};
use tracing_subscriber::EnvFilter;
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields, MakeWriter};
use tracing_subscriber::registry::LookupSpan;

/// Environment variable with the log filter.
pub const LOG_ENV: &str = "TRACKFUSE_LOG";

/// Lines the queue to the writer thread holds. The daemon logs a status
/// line a second and rate-limited warnings (a few lines a second at
/// worst), so this is minutes of a stalled reader; a line is a few hundred
/// bytes, so the queue stays well under a megabyte.
pub const QUEUE_LINES: usize = 1024;

/// How long [`flush`] waits for the queue to drain at exit.
pub const FLUSH_TIMEOUT: Duration = Duration::from_millis(500);

/// The queue and its counters, shared by every writer handle.
struct Queue {
    tx: SyncSender<Vec<u8>>,
    /// Lines handed to the queue.
    queued: AtomicU64,
    /// Lines written to stderr, or given up on (a write error).
    done: AtomicU64,
    /// Lines dropped: the queue was full.
    dropped: AtomicU64,
}

static QUEUE: OnceLock<Queue> = OnceLock::new();

/// Log lines dropped so far because stderr did not keep up.
pub fn dropped_lines() -> u64 {
    QUEUE.get().map_or(0, |q| q.dropped.load(Relaxed))
}

/// Waits (at most [`FLUSH_TIMEOUT`]) until every queued line is written:
/// at exit, so that the last lines are not lost when stderr is alive, and
/// the exit is not held up when it is not.
pub fn flush() {
    let Some(q) = QUEUE.get() else { return };
    let deadline = Instant::now() + FLUSH_TIMEOUT;
    while q.done.load(Relaxed) < q.queued.load(Relaxed) && Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Makes the queue and starts its writer thread (once).
fn start_queue() {
    if QUEUE.get().is_some() {
        return;
    }
    let (tx, rx) = sync_channel(QUEUE_LINES);
    let q = QUEUE.get_or_init(|| Queue {
        tx,
        queued: AtomicU64::new(0),
        done: AtomicU64::new(0),
        dropped: AtomicU64::new(0),
    });
    // Without the thread every line counts as dropped (the queue's
    // receiver is gone), which is what it is.
    let _ = std::thread::Builder::new()
        .name("trackfuse-log".into())
        .spawn(move || write_lines(rx, q));
}

/// The writer thread: stderr, one line per write, for ever (it ends with
/// the process). After a drop, the next line that goes through is followed
/// by one saying how many were lost.
fn write_lines(rx: Receiver<Vec<u8>>, q: &'static Queue) {
    let mut reported = 0;
    while let Ok(line) = rx.recv() {
        // A write error (stderr closed) cannot be reported anywhere; the
        // line is given up on, never retried for ever.
        let _ = std::io::stderr().lock().write_all(&line);
        q.done.fetch_add(1, Relaxed);
        let dropped = q.dropped.load(Relaxed);
        if dropped > reported {
            tracing::warn!(
                "{} log line(s) dropped: stderr was not keeping up (the reader of the daemon's output stalled); {dropped} since start",
                dropped - reported
            );
            reported = dropped;
        }
    }
}

/// The `MakeWriter` of the subscriber: a [`LineWriter`] per event.
#[derive(Debug, Clone, Copy)]
struct LossyStderr;

impl<'a> MakeWriter<'a> for LossyStderr {
    type Writer = LineWriter;

    fn make_writer(&'a self) -> Self::Writer {
        LineWriter(Vec::new())
    }
}

/// Collects one event's formatted text and queues it as one line when
/// dropped (the formatter makes a writer per event).
struct LineWriter(Vec<u8>);

impl std::io::Write for LineWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for LineWriter {
    fn drop(&mut self) {
        if self.0.is_empty() {
            return;
        }
        let Some(q) = QUEUE.get() else { return };
        let line = std::mem::take(&mut self.0);
        match q.tx.try_send(line) {
            Ok(()) => {
                q.queued.fetch_add(1, Relaxed);
            }
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                q.dropped.fetch_add(1, Relaxed);
            }
        }
    }
}

/// Installs the global subscriber (once; later calls do nothing).
pub fn init() {
    start_queue();
    let filter = EnvFilter::try_from_env(LOG_ENV).unwrap_or_else(|_| EnvFilter::new("info"));
    let journal = std::env::var_os("JOURNAL_STREAM").is_some();
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(LossyStderr);
    let _ = if journal {
        builder.event_format(JournalFormat).try_init()
    } else {
        builder
            .with_target(false)
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .try_init()
    };
}

/// `<prio>message key=value...`, one line per event.
struct JournalFormat;

/// sd-daemon(3) priority of a tracing level.
pub fn journal_priority(level: &Level) -> u8 {
    match *level {
        Level::ERROR => 3,
        Level::WARN => 4,
        Level::INFO => 6,
        _ => 7,
    }
}

impl<S, N> FormatEvent<S, N> for JournalFormat
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut writer: Writer<'_>,
        event: &Event<'_>,
    ) -> fmt::Result {
        write!(writer, "<{}>", journal_priority(event.metadata().level()))?;
        ctx.field_format().format_fields(writer.by_ref(), event)?;
        writeln!(writer)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn priorities_are_those_of_sd_daemon() {
        assert_eq!(journal_priority(&Level::ERROR), 3);
        assert_eq!(journal_priority(&Level::WARN), 4);
        assert_eq!(journal_priority(&Level::INFO), 6);
        assert_eq!(journal_priority(&Level::DEBUG), 7);
    }
}
