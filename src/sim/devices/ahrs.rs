//! The simulated AHRS: its pseudo-terminal ([`Pty`]), the symbolic link
//! kept pointing at the pty's slave, and the thread that writes the
//! samples on schedule and applies the AHRS's faults.

use std::fs;
use std::io::{self, Read, Write};
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::thread;
use std::time::{Duration, Instant};

use serialport::{ClearBuffer, SerialPort, TTYPort};

use super::faults::{DeviceFault, Schedule, garbage};
use super::shared::{
    POLL_INTERVAL, PlayedSample, RETRY_NS, Shared, bump, elapsed_ns, lock, sleep_until, unix_now_ns,
};
use super::timeline::Timeline;
use crate::sim::scenario::Simulation;
use trackfuse_core::rng::Rng;
use trackfuse_core::samples::AhrsSample;
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::device::{AhrsEncoder, MAX_DEVICE_FRAME};
use trackfuse_protocol::line::MAX_LINE_LEN;

/// How long after the last reader closed the pty the AHRS checks that the
/// slave can be opened again (see [`Pty::probe`]).
const PROBE_DELAY: Duration = Duration::from_millis(200);

/// Removes `link` if it is a symbolic link (never a file put there since).
pub(in crate::sim) fn remove_link(link: &Path) {
    if fs::symlink_metadata(link).is_ok_and(|m| m.file_type().is_symlink()) {
        let _ = fs::remove_file(link);
    }
}

pub(in crate::sim) fn check_link_path(link: &Path) -> io::Result<()> {
    match fs::symlink_metadata(link) {
        Ok(m) if !m.file_type().is_symlink() => Err(io::Error::new(
            io::ErrorKind::AlreadyExists,
            format!("{} exists and is not a symbolic link", link.display()),
        )),
        _ => Ok(()),
    }
}

/// Points `link` at `target` atomically: a temporary link beside it is
/// renamed over it, so a reader never finds the path missing.
pub(in crate::sim) fn point_link(link: &Path, target: &Path) -> io::Result<()> {
    static SEQ: AtomicU64 = AtomicU64::new(0);
    let name = link.file_name().ok_or_else(|| {
        io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("{}: not a file name", link.display()),
        )
    })?;
    let tmp = link.with_file_name(format!(
        ".{}.tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        SEQ.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = fs::remove_file(&tmp);
    std::os::unix::fs::symlink(target, &tmp)
        .and_then(|()| fs::rename(&tmp, link))
        .inspect_err(|_| {
            let _ = fs::remove_file(&tmp);
        })
        .map_err(|e| io::Error::new(e.kind(), format!("{}: {e}", link.display())))
}

/// The pty master (the device's end) and the slave's path. The slave fd
/// `TTYPort::pair` opens is closed at once: then the master sees a hangup
/// while nobody has the slave open, and lines are dropped instead of
/// piling up in the kernel for the next reader.
///
/// The master fd stays in blocking mode (serialport offers no safe way to
/// set `O_NONBLOCK`); with a zero timeout every write first polls, and the
/// kernel reports a pty master writable only when a whole line fits (no
/// partial write was ever seen in the tests, which fill the buffer). Should
/// one happen, the next write starts with an LF, so only that line is
/// damaged.
pub(in crate::sim) struct Pty {
    master: TTYPort,
    pub(in crate::sim) slave: PathBuf,
    /// A reader had the slave open at the last write.
    reader: bool,
    /// When the last reader was seen to leave (for [`Pty::probe`]).
    left_at: Option<Instant>,
    /// The last line went out in part: the next write starts with an LF.
    broken_line: bool,
}

/// What a write to a device came to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(in crate::sim) enum Sent {
    Whole,
    Dropped,
}

impl Pty {
    pub(in crate::sim) fn create() -> io::Result<Self> {
        let (mut master, slave) = TTYPort::pair().map_err(io::Error::from)?;
        // `pair()` opens the master without O_CLOEXEC: every process
        // spawned from here on (a daemon under test) would inherit it and
        // keep the pty alive, so closing ours would not hang up the slave.
        nix::fcntl::fcntl(
            master.as_raw_fd(),
            nix::fcntl::FcntlArg::F_SETFD(nix::fcntl::FdFlag::FD_CLOEXEC),
        )
        .map_err(io::Error::from)?;
        let name = slave
            .name()
            .ok_or_else(|| io::Error::other("the pty slave has no name"))?;
        // A zero timeout: a write polls once and fails with TimedOut when
        // the master cannot take data, instead of blocking.
        master.set_timeout(Duration::ZERO)?;
        drop(slave);
        Ok(Self {
            master,
            slave: PathBuf::from(name),
            reader: false,
            left_at: None,
            broken_line: false,
        })
    }

    /// Writes `line` (LF-terminated) in one `write`.
    pub(in crate::sim) fn write_line(&mut self, line: &[u8]) -> Sent {
        let mut buf = [0u8; MAX_LINE_LEN + 2];
        let bytes = if self.broken_line && line.len() < buf.len() {
            buf[0] = b'\n';
            buf[1..=line.len()].copy_from_slice(line);
            &buf[..=line.len()]
        } else {
            line
        };
        self.write(bytes)
    }

    pub(in crate::sim) fn write(&mut self, bytes: &[u8]) -> Sent {
        match self.master.write(bytes) {
            Ok(n) => {
                self.reader_present();
                if n == bytes.len() {
                    self.broken_line = false;
                    Sent::Whole
                } else {
                    // A part went out: the next write ends that line first.
                    self.broken_line |= n > 0;
                    Sent::Dropped
                }
            }
            // serialport's poll saw POLLHUP: nobody has the slave open.
            Err(e) if e.kind() == io::ErrorKind::BrokenPipe => {
                if self.reader {
                    self.reader = false;
                    self.left_at = Some(Instant::now());
                    // What the last reader left unread would reach the next
                    // one, stale: discard it.
                    let _ = self.master.clear(ClearBuffer::Output);
                    self.broken_line = false;
                }
                Sent::Dropped
            }
            // TimedOut: the buffer is full (a reader that does not read).
            Err(_) => Sent::Dropped,
        }
    }

    /// Whether a reader has the slave open now (a zero-length write
    /// polls: POLLHUP while nobody has).
    pub(in crate::sim) fn has_reader(&mut self) -> bool {
        match self.master.write(&[]) {
            Err(e) if e.kind() == io::ErrorKind::BrokenPipe => false,
            _ => {
                self.reader_present();
                true
            }
        }
    }

    fn reader_present(&mut self) {
        if !self.reader {
            self.reader = true;
            self.left_at = None;
        }
        // Discard what the reader sends (a real AHRS ignores it), so its
        // writes never block.
        let mut scratch = [0u8; 256];
        let _ = self.master.read(&mut scratch);
    }

    /// A reader that dies without closing the port properly (SIGKILL, an
    /// abort) may leave the exclusive-open flag (TIOCEXCL, which serialport
    /// sets) on the slave, and then only root can open it again. Some time
    /// after the last reader left, open the slave once (not exclusively):
    /// closing it clears the flag; if it cannot be opened, `false`: the pty
    /// must be replaced.
    pub(in crate::sim) fn probe(&mut self) -> bool {
        let Some(left) = self.left_at else {
            return true;
        };
        if self.reader || left.elapsed() < PROBE_DELAY {
            return true;
        }
        self.left_at = None;
        if self.has_reader() {
            return true;
        }
        let path = self.slave.to_string_lossy().into_owned();
        match serialport::new(path, 115_200)
            .exclusive(false)
            .timeout(Duration::ZERO)
            .open_native()
        {
            Ok(port) => {
                drop(port);
                true
            }
            Err(e) => e.kind() != serialport::ErrorKind::NoDevice,
        }
    }
}

/// The AHRS thread: writes the samples to the pty on schedule.
pub(super) struct AhrsDevice {
    pub(super) shared: Arc<Shared>,
    pub(super) sim: Arc<Simulation>,
    pub(super) timeline: Timeline,
    pub(super) faults: Schedule,
    pub(super) link: Option<PathBuf>,
    pub(super) start: Instant,
    pub(super) seed: u64,
    pub(super) encoder: AhrsEncoder,
}

impl AhrsDevice {
    pub(super) fn run(mut self, pty: Pty) {
        let mut pty = Some(pty);
        let mut reopen_at: Option<i64> = None;
        let mut next_fault = 0;
        let mut garbage_rng = Rng::stream(self.seed, 0x5ede_71ce);
        let c = &self.shared.counters;
        let stop = &self.shared.stop;
        let mut pass = 0u64;
        loop {
            let offset = self.timeline.offset_ns(pass);
            for (index, sample) in self.sim.ahrs.iter().enumerate() {
                let t_ns = sample.t.0.saturating_add(offset);
                if !sleep_until(self.start, t_ns, stop) {
                    return;
                }
                while let Some((at, fault)) = self.faults.get(next_fault)
                    && *at <= t_ns
                {
                    next_fault += 1;
                    bump(&c.faults_applied, 1);
                    match *fault {
                        DeviceFault::AhrsGarbage { bytes } => {
                            if let Some(p) = &mut pty
                                && p.write(&garbage(&mut garbage_rng, bytes)) == Sent::Whole
                            {
                                bump(&c.ahrs_garbage_bytes, bytes as u64);
                            }
                        }
                        DeviceFault::AhrsClose { duration_s } => {
                            pty = None;
                            // Gone like an unplugged USB device, whose udev
                            // links go too: never a dangling link that a
                            // new, unrelated pty could come to fill.
                            if let Some(link) = &self.link {
                                remove_link(link);
                            }
                            let until =
                                at.saturating_add(Timestamp::from_secs_f64(duration_s).nanos());
                            reopen_at = Some(reopen_at.map_or(until, |r| r.max(until)));
                        }
                        _ => {}
                    }
                    self.shared.applied(*at, fault);
                }
                self.maintain(&mut pty, &mut reopen_at, t_ns);
                let Some(p) = &mut pty else {
                    bump(&c.ahrs_lines_dropped, 1);
                    continue;
                };
                let line_sample = AhrsSample {
                    t: Timestamp(t_ns),
                    ..*sample
                };
                let mut buf = [0u8; MAX_DEVICE_FRAME];
                let sent = match self.encoder.encode(&line_sample, &mut buf) {
                    0 => Sent::Dropped,
                    n if self.encoder.is_text() => p.write_line(&buf[..n]),
                    n => p.write(&buf[..n]),
                };
                if sent == Sent::Whole {
                    let written_unix_ns = unix_now_ns();
                    bump(&c.ahrs_lines_written, 1);
                    lock(&self.shared.played).push(PlayedSample {
                        index,
                        device_t_s: t_ns as f64 * 1e-9,
                        written_unix_ns,
                    });
                } else {
                    bump(&c.ahrs_lines_dropped, 1);
                }
            }
            pass += 1;
            bump(&c.ahrs_passes, 1);
            if !self.timeline.looping {
                break;
            }
        }
        self.shared.ahrs_done.store(true, Ordering::Relaxed);
        // Played out: keep the device open, silent, until stopped.
        while !stop.load(Ordering::Relaxed) {
            thread::sleep(POLL_INTERVAL);
            self.maintain(&mut pty, &mut reopen_at, elapsed_ns(self.start));
        }
    }

    /// Recreates a closed pty when it is due, and a pty whose slave can no
    /// longer be opened.
    fn maintain(&self, pty: &mut Option<Pty>, reopen_at: &mut Option<i64>, now_ns: i64) {
        if let Some(p) = pty
            && !p.probe()
        {
            *pty = None;
            *reopen_at = Some(now_ns);
        }
        let Some(at) = *reopen_at else {
            return;
        };
        if now_ns < at {
            return;
        }
        match Pty::create() {
            Ok(p) => {
                if let Some(link) = &self.link {
                    let _ = point_link(link, &p.slave);
                }
                *lock(&self.shared.slave_path) = p.slave.clone();
                bump(&self.shared.counters.ahrs_ptys_created, 1);
                *pty = Some(p);
                *reopen_at = None;
            }
            Err(_) => *reopen_at = Some(now_ns + RETRY_NS),
        }
    }
}
