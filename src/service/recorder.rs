//! `[record] dir`: what the daemon fused, as A.csv and T.csv (`docs/replay.md`) with the daemon's time stamps, so that `trackfuse replay`
//! on a recording reproduces the run.
//!
//! File writes can block (a slow disk, a full SD card), so they happen on
//! a thread of their own; the fusion task hands rows over a bounded
//! channel with `try_send` and counts what does not fit. The thread makes
//! the session directory and the files (`recording`: a new directory per
//! start, files never followed through a symlink nor truncated, write
//! errors retried), flushes once a second and on shutdown.

use std::io::{self, Write as _};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::files::{AhrsWriter, TrackerWriter};
use crate::service::recording::{OpenFiles, REOPEN_INTERVAL, RecordingFile, Session, WriterHealth};
use crate::service::status::{Metrics, RECORD_FUSED, Status};
use trackfuse_core::engine::Estimates;
use trackfuse_core::samples::{AhrsSample, TrackerReport};

/// Rows the channel holds: 10 s at 400 Hz.
pub const RECORD_CHANNEL: usize = 4096;

#[derive(Debug, Clone, Copy)]
pub enum Row {
    Ahrs(AhrsSample),
    Tracker(TrackerReport),
    /// The filter's estimates: a comment line of T.csv
    /// (`files::estimates`), so that a replay of the recording starts
    /// from them.
    Estimates(Estimates),
}

/// The fusion task's end of the recorder.
#[derive(Debug)]
pub struct Recorder {
    tx: Option<SyncSender<Row>>,
    thread: Option<JoinHandle<io::Result<()>>>,
    status: Arc<Status>,
    dir: PathBuf,
}

impl Recorder {
    /// Starts the writer thread, which makes the session directory under
    /// `session`'s base and the two files (a `#` provenance line, then the
    /// header). Touches no disk itself: a directory that cannot be made is
    /// the thread's warning, never an error here.
    /// `estimates` is the filter's starting point, written into T.csv
    /// before its header (`files::estimates`).
    pub fn start(
        session: Arc<Session>,
        provenance: &str,
        estimates: &Estimates,
        status: Arc<Status>,
    ) -> io::Result<Self> {
        let (tx, rx) = sync_channel(RECORD_CHANNEL);
        let dir = session.base().to_path_buf();
        let provenance = Provenance {
            line: provenance.to_string(),
            estimates: crate::files::estimates::format_line(estimates),
        };
        let thread = {
            let status = status.clone();
            std::thread::Builder::new()
                .name("trackfuse-record".into())
                .spawn(move || write_rows(rx, &session, &provenance, &status))?
        };
        Ok(Self {
            tx: Some(tx),
            thread: Some(thread),
            status,
            dir,
        })
    }

    /// `[record] dir` (the session directories are under it).
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Hands a row to the writer thread; never blocks.
    pub fn record(&self, row: Row) {
        if let Some(tx) = &self.tx {
            match tx.try_send(row) {
                Ok(()) => {}
                Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                    Metrics::add(&self.status.metrics.record_drops, 1);
                }
            }
        }
    }

    /// Flushes the files and stops the thread.
    pub fn finish(mut self) -> io::Result<()> {
        self.stop()
    }

    fn stop(&mut self) -> io::Result<()> {
        drop(self.tx.take());
        join_writer(self.thread.take(), "recorder")
    }
}

/// Waits for a writer thread (if it still runs) and hands on its result;
/// a panicked thread is an error naming `what`.
pub(crate) fn join_writer(
    thread: Option<JoinHandle<io::Result<()>>>,
    what: &str,
) -> io::Result<()> {
    match thread {
        Some(t) => t
            .join()
            .unwrap_or_else(|_| Err(io::Error::other(format!("the {what} thread failed")))),
        None => Ok(()),
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        if let Err(e) = self.stop() {
            tracing::error!("recording in {} incomplete: {e}", self.dir.display());
        }
    }
}

/// The open files of a session.
struct Files {
    dir: PathBuf,
    a: RecordingFile,
    t: RecordingFile,
    ahrs: AhrsWriter<RecordingFile>,
    tracker: TrackerWriter<RecordingFile>,
}

/// What heads the files: a provenance line in both, the filter's starting
/// estimates in T.csv.
struct Provenance {
    line: String,
    estimates: String,
}

impl Files {
    fn open(session: &Session, provenance: &Provenance) -> io::Result<Self> {
        let dir = session.dir()?;
        let file = |name: &str| -> io::Result<RecordingFile> {
            let mut f = RecordingFile::create(&dir, name)?;
            writeln!(f, "# {}", provenance.line)?;
            Ok(f)
        };
        let (a, mut t) = (file("A.csv")?, file("T.csv")?);
        writeln!(t, "{}", provenance.estimates)?;
        Ok(Self {
            ahrs: AhrsWriter::new(a.clone())?,
            tracker: TrackerWriter::new(t.clone())?,
            a,
            t,
            dir,
        })
    }
}

impl OpenFiles for Files {
    fn flush(&mut self) -> Result<(), (PathBuf, io::Error)> {
        let a = self.ahrs.flush().map_err(|e| (self.a.path(), e));
        let t = self.tracker.flush().map_err(|e| (self.t.path(), e));
        a.and(t)
    }

    fn files(&self) -> [&RecordingFile; 2] {
        [&self.a, &self.t]
    }
}

fn write_rows(
    rx: Receiver<Row>,
    session: &Session,
    provenance: &Provenance,
    status: &Status,
) -> io::Result<()> {
    let mut health = WriterHealth::new("recording", &status.metrics.record[RECORD_FUSED]);
    let mut files: Option<Files> = None;
    let mut next_open = Instant::now();
    let mut last_flush = Instant::now();
    loop {
        if files.is_none() && Instant::now() >= next_open {
            match Files::open(session, provenance) {
                Ok(f) => {
                    health.opened(&f.dir);
                    files = Some(f);
                }
                Err(e) => {
                    health.open_failed(session.base(), &e);
                    next_open = Instant::now() + REOPEN_INTERVAL;
                }
            }
        }
        let row = match rx.recv_timeout(Duration::from_millis(500)) {
            Ok(row) => Some(row),
            Err(RecvTimeoutError::Timeout) => None,
            Err(RecvTimeoutError::Disconnected) => break,
        };
        if let Some(row) = row {
            match &mut files {
                Some(f) => {
                    let (file, written) = match row {
                        Row::Ahrs(s) => (&f.a, f.a.has_room().then(|| f.ahrs.write(&s))),
                        Row::Tracker(r) => (&f.t, f.t.has_room().then(|| f.tracker.write(&r))),
                        Row::Estimates(e) => (
                            &f.t,
                            f.t.has_room().then(|| {
                                f.tracker.comment(&crate::files::estimates::format_line(&e))
                            }),
                        ),
                    };
                    match written {
                        Some(Ok(())) => file.note_row(),
                        // Formatting into memory does not fail; a full
                        // buffer drops the row.
                        _ => health.lost(1),
                    }
                }
                None => health.lost(1),
            }
        }
        health.flush_if_due(&mut files, &mut last_flush);
    }
    health.finish(files, "rows")
}
