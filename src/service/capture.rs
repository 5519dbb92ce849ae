//! `[record] raw = true`: the devices' bytes as the daemon read them, into
//! the captures `ahrs.cap` and `tracker.cap` (format: `files::capture`).
//!
//! The source tasks hand each read over a bounded channel with
//! `try_send` (what does not fit is counted in `record_drops`, never
//! waited for); a thread of its own formats and writes, so a slow disk
//! never reaches a source. A read is copied into fixed-size chunks, so
//! nothing is allocated per read either.

use std::io;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::files::capture::{CaptureSource, CaptureWriter, MAX_DATA_PER_RECORD};
use crate::service::recorder::join_writer;
use crate::service::recording::{OpenFiles, REOPEN_INTERVAL, RecordingFile, Session, WriterHealth};
use crate::service::status::{Metrics, RECORD_RAW, Status};
use trackfuse_core::time::Timestamp;

/// Chunks the channel holds: 2048 x 256 bytes, half a megabyte, several
/// seconds of any device.
pub const CAPTURE_CHANNEL: usize = 2048;

#[derive(Debug, Clone, Copy)]
enum ChunkKind {
    Open,
    Close,
    Data,
}

#[derive(Clone, Copy)]
struct Chunk {
    source: CaptureSource,
    kind: ChunkKind,
    t: Timestamp,
    len: u16,
    bytes: [u8; MAX_DATA_PER_RECORD],
}

/// A source's end: cheap to clone, never blocks.
#[derive(Clone)]
pub struct CaptureTap {
    source: CaptureSource,
    tx: SyncSender<Chunk>,
    status: Arc<Status>,
}

impl std::fmt::Debug for CaptureTap {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("CaptureTap")
            .field("source", &self.source)
            .finish_non_exhaustive()
    }
}

impl CaptureTap {
    /// The device was opened, or the connection made, at `t`.
    pub fn open(&self, t: Timestamp) {
        self.send(ChunkKind::Open, t, &[]);
    }

    /// The device went away, or the connection was lost, at `t`.
    pub fn close(&self, t: Timestamp) {
        self.send(ChunkKind::Close, t, &[]);
    }

    /// One read's bytes, read at `t`.
    pub fn data(&self, t: Timestamp, bytes: &[u8]) {
        for part in bytes.chunks(MAX_DATA_PER_RECORD) {
            self.send(ChunkKind::Data, t, part);
        }
    }

    fn send(&self, kind: ChunkKind, t: Timestamp, part: &[u8]) {
        let mut chunk = Chunk {
            source: self.source,
            kind,
            t,
            len: part.len() as u16,
            bytes: [0; MAX_DATA_PER_RECORD],
        };
        chunk.bytes[..part.len()].copy_from_slice(part);
        match self.tx.try_send(chunk) {
            Ok(()) => {}
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                Metrics::add(&self.status.metrics.record_drops, 1);
            }
        }
    }
}

/// The writer thread and its files.
#[derive(Debug)]
pub struct CaptureRecorder {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<io::Result<()>>>,
}

/// What the capture files' headers say.
#[derive(Debug, Clone)]
pub struct CaptureHeaders {
    pub ahrs_protocol: String,
    pub tracker_protocol: String,
    /// The tracker's `text` unit, as a `unit` comment line.
    pub tracker_unit: String,
    pub provenance: String,
}

impl CaptureRecorder {
    /// Starts the writer, which makes `ahrs.cap` and `tracker.cap` in the
    /// session directory (see `recording`) with their headers
    /// (`provenance` as a comment line in each; the tracker's with a
    /// `unit` line for its `text` protocol); returns it with a tap for
    /// each source. Touches no disk itself.
    pub fn start(
        session: Arc<Session>,
        headers: CaptureHeaders,
        status: Arc<Status>,
    ) -> io::Result<(Self, CaptureTap, CaptureTap)> {
        let (tx, rx) = sync_channel(CAPTURE_CHANNEL);
        let stop = Arc::new(AtomicBool::new(false));
        let thread = {
            let (stop, status) = (stop.clone(), status.clone());
            std::thread::Builder::new()
                .name("trackfuse-capture".into())
                .spawn(move || write_chunks(rx, &stop, &session, &headers, &status))?
        };
        let tap = |source| CaptureTap {
            source,
            tx: tx.clone(),
            status: status.clone(),
        };
        Ok((
            Self {
                stop,
                thread: Some(thread),
            },
            tap(CaptureSource::Ahrs),
            tap(CaptureSource::Tracker),
        ))
    }

    /// Writes what is queued, flushes and syncs the files, stops the
    /// thread (whether or not the taps are still around).
    pub fn finish(mut self) -> io::Result<()> {
        self.stop_thread()
    }

    fn stop_thread(&mut self) -> io::Result<()> {
        self.stop.store(true, Ordering::Relaxed);
        join_writer(self.thread.take(), "capture")
    }
}

impl Drop for CaptureRecorder {
    fn drop(&mut self) {
        if let Err(e) = self.stop_thread() {
            tracing::error!("device capture incomplete: {e}");
        }
    }
}

/// The open captures of a session.
struct Files {
    dir: PathBuf,
    ahrs_file: RecordingFile,
    tracker_file: RecordingFile,
    ahrs: CaptureWriter<RecordingFile>,
    tracker: CaptureWriter<RecordingFile>,
}

impl Files {
    fn open(session: &Session, h: &CaptureHeaders) -> io::Result<Self> {
        let dir = session.dir()?;
        let ahrs_file = RecordingFile::create(&dir, CaptureSource::Ahrs.file_name())?;
        let tracker_file = RecordingFile::create(&dir, CaptureSource::Tracker.file_name())?;
        let unit = format!("unit {}", h.tracker_unit);
        Ok(Self {
            ahrs: CaptureWriter::new(
                ahrs_file.clone(),
                CaptureSource::Ahrs,
                &h.ahrs_protocol,
                &[&h.provenance],
            )?,
            tracker: CaptureWriter::new(
                tracker_file.clone(),
                CaptureSource::Tracker,
                &h.tracker_protocol,
                &[&h.provenance, &unit],
            )?,
            ahrs_file,
            tracker_file,
            dir,
        })
    }

    fn write(&mut self, chunk: &Chunk) -> bool {
        let (w, file) = match chunk.source {
            CaptureSource::Ahrs => (&mut self.ahrs, &self.ahrs_file),
            CaptureSource::Tracker => (&mut self.tracker, &self.tracker_file),
        };
        if !file.has_room() {
            return false;
        }
        let written = match chunk.kind {
            ChunkKind::Open => w.open(chunk.t),
            ChunkKind::Close => w.close(chunk.t),
            ChunkKind::Data => w.data(chunk.t, &chunk.bytes[..usize::from(chunk.len)]),
        };
        if written.is_ok() {
            file.note_row();
        }
        written.is_ok()
    }
}

impl OpenFiles for Files {
    fn flush(&mut self) -> Result<(), (PathBuf, io::Error)> {
        let a = self.ahrs.flush().map_err(|e| (self.ahrs_file.path(), e));
        let t = self
            .tracker
            .flush()
            .map_err(|e| (self.tracker_file.path(), e));
        a.and(t)
    }

    fn files(&self) -> [&RecordingFile; 2] {
        [&self.ahrs_file, &self.tracker_file]
    }
}

fn write_chunks(
    rx: Receiver<Chunk>,
    stop: &AtomicBool,
    session: &Session,
    headers: &CaptureHeaders,
    status: &Status,
) -> io::Result<()> {
    let mut health = WriterHealth::new("device capture", &status.metrics.record[RECORD_RAW]);
    let mut files: Option<Files> = None;
    let mut next_open = Instant::now();
    let mut last_flush = Instant::now();
    let put = |chunk: Chunk, files: &mut Option<Files>, health: &mut WriterHealth<'_>| {
        if !files.as_mut().is_some_and(|f| f.write(&chunk)) {
            health.lost(1);
        }
    };
    loop {
        if files.is_none() && Instant::now() >= next_open {
            match Files::open(session, headers) {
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
        if stop.load(Ordering::Relaxed) {
            // What is queued, then no more.
            while let Ok(chunk) = rx.try_recv() {
                put(chunk, &mut files, &mut health);
            }
            break;
        }
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(chunk) => put(chunk, &mut files, &mut health),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        health.flush_if_due(&mut files, &mut last_flush);
    }
    health.finish(files, "records")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::files::capture::{CaptureEvent, read_capture_file};

    #[test]
    fn reads_become_records_and_a_full_channel_is_counted() {
        let base = std::env::temp_dir().join(format!("trackfuse-capture-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let status = Arc::new(Status::default());
        let session = Arc::new(Session::new(&base));
        let headers = CaptureHeaders {
            ahrs_protocol: "xsens-mtdata2".into(),
            tracker_protocol: "text".into(),
            tracker_unit: "mm".into(),
            provenance: "a test".into(),
        };
        let (rec, ahrs, tracker) =
            CaptureRecorder::start(session.clone(), headers, status.clone()).unwrap();
        ahrs.open(Timestamp(1_000));
        let long: Vec<u8> = (0..=255u8).cycle().take(700).collect();
        ahrs.data(Timestamp(2_000), &long);
        tracker.open(Timestamp(1_500));
        tracker.data(Timestamp(2_500), b"1.0,2.0,3.0,4.0\n");
        tracker.close(Timestamp(3_000));
        ahrs.close(Timestamp(4_000));
        rec.finish().unwrap();
        let dir = session.dir().unwrap();
        let a = read_capture_file(&dir.join("ahrs.cap")).unwrap();
        assert_eq!(a.protocol, "xsens-mtdata2");
        assert_eq!(a.comments, ["a test"]);
        assert_eq!(a.bytes(), long);
        assert_eq!(a.records.len(), 5, "open, 3 data, close");
        assert_eq!(a.records[4].event, CaptureEvent::Close);
        let t = read_capture_file(&dir.join("tracker.cap")).unwrap();
        assert_eq!(t.source, CaptureSource::Tracker);
        assert_eq!(t.comments, ["a test", "unit mm"]);
        assert_eq!(t.bytes(), b"1.0,2.0,3.0,4.0\n");
        assert_eq!(
            t.records.iter().map(|r| r.t.0).collect::<Vec<_>>(),
            [1_500, 2_500, 3_000]
        );
        assert_eq!(Metrics::get(&status.metrics.record_drops), 0);
        // The writer gone, a tap counts instead of blocking.
        ahrs.data(Timestamp(5_000), b"late");
        assert_eq!(Metrics::get(&status.metrics.record_drops), 1);
        std::fs::remove_dir_all(&base).unwrap();
    }
}
