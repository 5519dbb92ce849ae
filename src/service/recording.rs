//! What the two recorders (`recorder`: A.csv and T.csv; `capture`: the
//! devices' bytes) share: the session directory, files that are never
//! followed through a symlink nor truncated, and writes that survive a
//! full disk.
//!
//! - **A new directory per start.** Each start of the daemon records into
//!   a new subdirectory of `[record] dir` named after the UTC time of its
//!   creation, `YYYYMMDDTHHMMSSZ` (`20261212T101503Z`; `-2`, `-3`, ... when
//!   that name is taken), made with `mkdir(2)`, which never follows a
//!   symlink nor reuses what exists. A crash's recording is never
//!   overwritten by the restart that follows it.
//! - **Files created, never opened.** `O_CREAT | O_EXCL | O_NOFOLLOW`
//!   (`create_new`): a file or a symlink already at the name is an error,
//!   never followed, never truncated.
//! - **Write errors are retried.** The rows are formatted into a buffer of
//!   at most [`PENDING_LIMIT`] bytes and written out once a second with
//!   `pwrite(2)` at the end of what is known to be on disk. A write that
//!   fails (ENOSPC, EFBIG from a file-size limit, EIO) is cut back to that
//!   length (`ftruncate`), so the file holds whole rows only, and tried
//!   again a second later with everything buffered since; rows that no
//!   longer fit the buffer are dropped and counted. When the disk takes
//!   the write again, recording resumes where it stopped. Failures are
//!   counted (`RecordMetrics`) and logged at once, then at most every
//!   [`ERROR_LOG_PERIOD_NS`].
//! - **A directory that cannot be made is not fatal.** The writer thread
//!   makes the directory and the files, and tries again every
//!   [`REOPEN_INTERVAL`] while it cannot (rows meanwhile are lost and
//!   counted); the daemon starts and positions regardless.
//!
//! All of this happens on the recorders' own threads; the fusion task and
//! the sources only ever `try_send` to them.

use std::cell::RefCell;
use std::fs::{DirBuilder, File, OpenOptions};
use std::io::{self, Write};
use std::os::unix::fs::{DirBuilderExt as _, FileExt as _, OpenOptionsExt as _};
use std::path::{Path, PathBuf};
use std::rc::Rc;
use std::sync::Mutex;
use std::sync::atomic::Ordering::Relaxed;
use std::time::{Duration, Instant, SystemTime};

use crate::service::ratelimit::RateLimit;
use crate::service::source::suppressed;
use crate::service::status::RecordMetrics;
use trackfuse_core::time::Timestamp;

/// Bytes a file holds in memory while its writes fail: about 15 s of A.csv
/// at 400 Hz. Rows beyond are dropped (and counted) until a write goes
/// through.
pub const PENDING_LIMIT: usize = 1 << 20;

/// How long to wait before trying again to make a directory or file that
/// could not be made.
pub const REOPEN_INTERVAL: Duration = Duration::from_secs(10);

/// A failing recorder logs at once, then at most this often.
pub const ERROR_LOG_PERIOD_NS: i64 = 10_000_000_000;

/// The session directory both recorders of one daemon write into: made on
/// first use by whichever recorder needs it first, then shared.
#[derive(Debug)]
pub struct Session {
    base: PathBuf,
    made: Mutex<Option<PathBuf>>,
}

impl Session {
    /// A session under `base` (`[record] dir`); nothing is made yet.
    pub fn new(base: &Path) -> Self {
        Self {
            base: base.to_path_buf(),
            made: Mutex::new(None),
        }
    }

    pub fn base(&self) -> &Path {
        &self.base
    }

    /// The session directory, made now if it is not yet: `base` (and its
    /// parents) if missing, then a new subdirectory named by the time.
    pub fn dir(&self) -> io::Result<PathBuf> {
        let mut made = self.made.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(d) = &*made {
            return Ok(d.clone());
        }
        DirBuilder::new()
            .recursive(true)
            .mode(0o750)
            .create(&self.base)?;
        let stamp = session_name(SystemTime::now());
        let mut last = None;
        for n in 1..=100 {
            let name = if n == 1 {
                stamp.clone()
            } else {
                format!("{stamp}-{n}")
            };
            let dir = self.base.join(&name);
            // mkdir(2): fails on anything already there, a symlink
            // included, which is never followed.
            match DirBuilder::new().mode(0o750).create(&dir) {
                Ok(()) => {
                    *made = Some(dir.clone());
                    return Ok(dir);
                }
                Err(e) if e.kind() == io::ErrorKind::AlreadyExists => last = Some(e),
                Err(e) => return Err(e),
            }
        }
        Err(last.unwrap_or_else(|| io::Error::other("no free session name")))
    }
}

/// `YYYYMMDDTHHMMSSZ`, the UTC time: ISO 8601's basic format, which sorts
/// in time order and needs no quoting in a shell.
pub fn session_name(t: SystemTime) -> String {
    humantime::format_rfc3339_seconds(t)
        .to_string()
        .chars()
        .filter(|c| *c != '-' && *c != ':')
        .collect()
}

/// Creates `dir/name` for writing: it must not exist (no symlink is
/// followed, nothing is truncated).
pub fn create_file(dir: &Path, name: &str) -> io::Result<File> {
    OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o640)
        .custom_flags(nix::libc::O_NOFOLLOW | nix::libc::O_CLOEXEC)
        .open(dir.join(name))
}

/// A recording file: what is written goes into a bounded buffer, and is
/// put on disk by [`Write::flush`] (see the module documentation).
#[derive(Debug)]
pub struct FileState {
    file: File,
    path: PathBuf,
    /// Bytes known to be on disk, whole rows only.
    good_len: u64,
    pending: Vec<u8>,
    /// Rows in `pending` (and in any writer buffering in front of it).
    pub rows_pending: u64,
}

/// The writer thread's handle on a [`FileState`], shared by the format
/// writer in front of it (as its `Write`) and the thread's loop (to count
/// rows and look at the buffer).
#[derive(Debug, Clone)]
pub struct RecordingFile(Rc<RefCell<FileState>>);

impl RecordingFile {
    pub fn create(dir: &Path, name: &str) -> io::Result<Self> {
        let file = create_file(dir, name)?;
        Ok(Self(Rc::new(RefCell::new(FileState {
            file,
            path: dir.join(name),
            good_len: 0,
            pending: Vec::with_capacity(64 * 1024),
            rows_pending: 0,
        }))))
    }

    /// Whether another row may be buffered.
    pub fn has_room(&self) -> bool {
        self.0.borrow().pending.len() < PENDING_LIMIT
    }

    /// Counts one row written into the buffer.
    pub fn note_row(&self) {
        self.0.borrow_mut().rows_pending += 1;
    }

    /// Rows written but not yet on disk.
    pub fn rows_pending(&self) -> u64 {
        self.0.borrow().rows_pending
    }

    pub fn path(&self) -> PathBuf {
        self.0.borrow().path.clone()
    }

    /// Syncs what is on disk (after a successful flush).
    pub fn sync(&self) -> io::Result<()> {
        self.0.borrow().file.sync_all()
    }
}

impl Write for RecordingFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        // Never refused here: the loop checks `has_room` before each row,
        // so the buffer exceeds its limit by one row at most.
        self.0.borrow_mut().pending.extend_from_slice(buf);
        Ok(buf.len())
    }

    /// Writes the buffer at the end of what is on disk; on failure cuts
    /// the file back to whole rows and keeps the buffer for the next try.
    fn flush(&mut self) -> io::Result<()> {
        let mut s = self.0.borrow_mut();
        if s.pending.is_empty() {
            return Ok(());
        }
        match s.file.write_all_at(&s.pending, s.good_len) {
            Ok(()) => {
                s.good_len += s.pending.len() as u64;
                s.pending.clear();
                s.rows_pending = 0;
                Ok(())
            }
            Err(e) => {
                // Part of the buffer may have gone out: a torn last row.
                let _ = s.file.set_len(s.good_len);
                Err(e)
            }
        }
    }
}

/// The health of one recorder's writer thread: its metrics, and what it
/// logs when writes fail and when they work again.
#[derive(Debug)]
pub struct WriterHealth<'a> {
    what: &'static str,
    metrics: &'a RecordMetrics,
    started: Instant,
    log: RateLimit,
    failing_since: Option<(Instant, u64)>,
}

/// What a recorder's writer thread holds open: two files and the format
/// writers in front of them (A.csv and T.csv, or the two captures).
pub trait OpenFiles {
    /// Puts both files' rows on disk; the first failure is returned with
    /// its file (the other is still tried).
    fn flush(&mut self) -> Result<(), (PathBuf, io::Error)>;

    /// The two files.
    fn files(&self) -> [&RecordingFile; 2];

    /// Rows written but not yet on disk, in both.
    fn rows_pending(&self) -> u64 {
        self.files().iter().map(|f| f.rows_pending()).sum()
    }
}

/// How often the writer threads put their rows on disk.
pub const FLUSH_INTERVAL: Duration = Duration::from_secs(1);

impl<'a> WriterHealth<'a> {
    /// `what` names the recorder in messages ("recording", "device
    /// capture").
    pub fn new(what: &'static str, metrics: &'a RecordMetrics) -> Self {
        metrics.enabled.store(true, Relaxed);
        metrics.ok.store(false, Relaxed);
        Self {
            what,
            metrics,
            started: Instant::now(),
            log: RateLimit::new(ERROR_LOG_PERIOD_NS),
            failing_since: None,
        }
    }

    fn now(&self) -> Timestamp {
        Timestamp(self.started.elapsed().as_nanos() as i64)
    }

    /// The directory and files could not be made.
    pub fn open_failed(&mut self, base: &Path, e: &io::Error) {
        self.failed();
        if let Some(n) = self.log.check(self.now()) {
            tracing::warn!(
                "{}: cannot record into {}: {e}; positioning goes on without it, trying again every {} s{}",
                self.what,
                base.display(),
                REOPEN_INTERVAL.as_secs(),
                suppressed(n)
            );
        }
    }

    /// The files are open in `dir`.
    pub fn opened(&mut self, dir: &Path) {
        tracing::info!("{} into {}", self.what, dir.display());
        self.worked();
    }

    /// A write of `path` failed.
    pub fn write_failed(&mut self, path: &Path, e: &io::Error) {
        self.failed();
        if let Some(n) = self.log.check(self.now()) {
            tracing::warn!(
                "{}: cannot write {}: {e}; rows are kept in memory (up to {} KiB a file) and written when the disk takes them again, the rest dropped and counted{}",
                self.what,
                path.display(),
                PENDING_LIMIT / 1024,
                suppressed(n)
            );
        }
    }

    /// A row could not be kept: counted as lost.
    pub fn lost(&self, rows: u64) {
        self.metrics.rows_lost.fetch_add(rows, Relaxed);
    }

    /// A flush went through.
    pub fn flushed(&mut self) {
        if let Some((since, lost_before)) = self.failing_since {
            tracing::info!(
                "{}: writing again after {:.1} s; {} rows lost meanwhile",
                self.what,
                since.elapsed().as_secs_f64(),
                self.metrics.rows_lost.load(Relaxed) - lost_before
            );
        }
        self.worked();
    }

    /// Flushes `files` when [`FLUSH_INTERVAL`] has passed since
    /// `last_flush`, and notes how it went.
    pub fn flush_if_due(&mut self, files: &mut Option<impl OpenFiles>, last_flush: &mut Instant) {
        if last_flush.elapsed() < FLUSH_INTERVAL {
            return;
        }
        if let Some(f) = files {
            match f.flush() {
                Ok(()) => self.flushed(),
                Err((path, e)) => self.write_failed(&path, &e),
            }
        }
        *last_flush = Instant::now();
    }

    /// The last flush and sync as the thread ends; what could not be
    /// written is counted as lost and named in the error (`rows` says
    /// what they are: "rows", "records").
    pub fn finish(&mut self, files: Option<impl OpenFiles>, rows: &str) -> io::Result<()> {
        let Some(mut f) = files else { return Ok(()) };
        match f.flush() {
            Ok(()) => {
                let [a, b] = f.files();
                a.sync()?;
                b.sync()
            }
            Err((path, e)) => {
                self.lost(f.rows_pending());
                Err(io::Error::new(
                    e.kind(),
                    format!(
                        "{}: {e}; {} {rows} not written",
                        path.display(),
                        f.rows_pending()
                    ),
                ))
            }
        }
    }

    fn failed(&mut self) {
        self.metrics.write_errors.fetch_add(1, Relaxed);
        self.metrics.ok.store(false, Relaxed);
        if self.failing_since.is_none() {
            self.failing_since = Some((Instant::now(), self.metrics.rows_lost.load(Relaxed)));
        }
    }

    fn worked(&mut self) {
        self.failing_since = None;
        self.metrics.ok.store(true, Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let d =
            std::env::temp_dir().join(format!("trackfuse-recording-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn session_names_are_utc_basic_iso_8601() {
        let t = SystemTime::UNIX_EPOCH + Duration::from_secs(1_797_082_923);
        assert_eq!(session_name(t), "20261212T134203Z");
    }

    #[test]
    fn every_session_is_a_new_directory_and_files_are_never_reused() {
        let base = scratch("sessions");
        let a = Session::new(&base).dir().unwrap();
        let b = Session::new(&base).dir().unwrap();
        assert_ne!(a, b);
        assert!(a.starts_with(&base) && b.starts_with(&base));
        let again = Session::new(&base);
        assert_eq!(
            again.dir().unwrap(),
            again.dir().unwrap(),
            "one per session"
        );
        std::fs::write(a.join("A.csv"), "old\n").unwrap();
        let e = create_file(&a, "A.csv").unwrap_err();
        assert_eq!(e.kind(), io::ErrorKind::AlreadyExists);
        assert_eq!(std::fs::read_to_string(a.join("A.csv")).unwrap(), "old\n");
        // A symlink at the name is not followed.
        let target = base.join("target");
        std::fs::write(&target, "keep\n").unwrap();
        std::os::unix::fs::symlink(&target, b.join("T.csv")).unwrap();
        assert!(create_file(&b, "T.csv").is_err());
        assert_eq!(std::fs::read_to_string(&target).unwrap(), "keep\n");
        std::fs::remove_dir_all(&base).unwrap();
    }

    #[test]
    fn a_failed_write_leaves_whole_rows_and_is_retried() {
        let base = scratch("retry");
        std::fs::create_dir_all(&base).unwrap();
        let mut f = RecordingFile::create(&base, "x.csv").unwrap();
        f.write_all(b"row 1\n").unwrap();
        f.note_row();
        f.flush().unwrap();
        assert_eq!(f.rows_pending(), 0);
        f.write_all(b"row 2\n").unwrap();
        f.note_row();
        // The file replaced by one opened read-only: the write fails.
        let path = f.path();
        let good = std::mem::replace(&mut f.0.borrow_mut().file, File::open(&path).unwrap());
        assert!(f.flush().is_err());
        assert_eq!(f.rows_pending(), 1, "kept for the next try");
        f.0.borrow_mut().file = good;
        f.flush().unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "row 1\nrow 2\n");
        std::fs::remove_dir_all(&base).unwrap();
    }
}
