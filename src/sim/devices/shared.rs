//! What the handle ([`SimulatedDevices`](super::SimulatedDevices)) and
//! its two device threads share: the stop flag and the sleep that watches
//! it, the logs of what was written (with the records they hold), the
//! counters, and the clocks the records are stamped with.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};
use std::thread;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use super::faults::{AppliedFault, DeviceFault};

/// The longest the device threads sleep between looks at the stop flag
/// (and, for the tracker, at its listening socket).
pub const POLL_INTERVAL: Duration = Duration::from_millis(10);

/// A retry interval for re-creating a pty or re-binding the tracker port.
pub(super) const RETRY_NS: i64 = 100_000_000;

/// One AHRS line that was written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlayedSample {
    /// Index into [`Simulation::ahrs`](crate::sim::scenario::Simulation::ahrs)
    /// (and [`Simulation::truth`](crate::sim::scenario::Simulation::truth)).
    pub index: usize,
    /// The time on the line: scenario time plus the loop offset, s.
    pub device_t_s: f64,
    /// CLOCK_REALTIME just after the `write` returned, UNIX ns.
    pub written_unix_ns: i64,
}

/// A tracker report (a fix, or `lost`: a beam break) that was sent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SentReport {
    /// Its time: scenario time plus the loop offset, s.
    pub device_t_s: f64,
    /// CLOCK_REALTIME just after it was written, UNIX ns: later than its
    /// time when the tracker's thread woke late.
    pub written_unix_ns: i64,
    pub lost: bool,
}

/// What the devices did so far.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DeviceStats {
    pub ahrs_lines_written: u64,
    /// Lines not written: nobody had the pty open, its buffer was full
    /// (nobody read), or the device was closed by a fault.
    pub ahrs_lines_dropped: u64,
    pub ahrs_garbage_bytes: u64,
    /// Ptys created, the first one included.
    pub ahrs_ptys_created: u64,
    /// Passes of the scenario's AHRS samples completed.
    pub ahrs_passes: u64,
    pub tracker_lines_sent: u64,
    /// Reports not sent: no client connected, a silent or down fault, or
    /// the client's socket buffer full.
    pub tracker_lines_dropped: u64,
    pub tracker_connections_accepted: u64,
    pub faults_applied: u64,
}

/// [`DeviceStats`] as the threads count them: atomics, bumped without a
/// lock from either thread and read by the handle at any time.
#[derive(Debug, Default)]
pub(super) struct Counters {
    pub(super) ahrs_lines_written: AtomicU64,
    pub(super) ahrs_lines_dropped: AtomicU64,
    pub(super) ahrs_garbage_bytes: AtomicU64,
    pub(super) ahrs_ptys_created: AtomicU64,
    pub(super) ahrs_passes: AtomicU64,
    pub(super) tracker_lines_sent: AtomicU64,
    pub(super) tracker_lines_dropped: AtomicU64,
    pub(super) tracker_connections_accepted: AtomicU64,
    pub(super) faults_applied: AtomicU64,
}

pub(super) fn bump(c: &AtomicU64, n: u64) {
    c.fetch_add(n, Ordering::Relaxed);
}

impl Counters {
    pub(super) fn snapshot(&self) -> DeviceStats {
        let g = |c: &AtomicU64| c.load(Ordering::Relaxed);
        DeviceStats {
            ahrs_lines_written: g(&self.ahrs_lines_written),
            ahrs_lines_dropped: g(&self.ahrs_lines_dropped),
            ahrs_garbage_bytes: g(&self.ahrs_garbage_bytes),
            ahrs_ptys_created: g(&self.ahrs_ptys_created),
            ahrs_passes: g(&self.ahrs_passes),
            tracker_lines_sent: g(&self.tracker_lines_sent),
            tracker_lines_dropped: g(&self.tracker_lines_dropped),
            tracker_connections_accepted: g(&self.tracker_connections_accepted),
            faults_applied: g(&self.faults_applied),
        }
    }
}

/// What the devices wrote (samples, reports): all of it (capacity reserved
/// up front), or the last `cap` of a looping run in a ring.
#[derive(Debug)]
pub(super) struct PlayedLog<T> {
    buf: Vec<T>,
    cap: usize,
    /// Once full: the index of the oldest entry.
    next: usize,
}

impl<T: Copy> PlayedLog<T> {
    pub(super) fn new(cap: usize) -> Self {
        let cap = cap.max(1);
        Self {
            buf: Vec::with_capacity(cap),
            cap,
            next: 0,
        }
    }

    pub(super) fn push(&mut self, s: T) {
        if self.buf.len() < self.cap {
            self.buf.push(s);
        } else {
            self.buf[self.next] = s;
            self.next = (self.next + 1) % self.cap;
        }
    }

    pub(super) fn to_vec(&self) -> Vec<T> {
        let mut v = Vec::with_capacity(self.buf.len());
        v.extend_from_slice(&self.buf[self.next..]);
        v.extend_from_slice(&self.buf[..self.next]);
        v
    }
}

/// Everything the device threads and the handle share.
#[derive(Debug)]
pub(super) struct Shared {
    pub(super) stop: AtomicBool,
    pub(super) ahrs_done: AtomicBool,
    pub(super) tracker_done: AtomicBool,
    pub(super) slave_path: Mutex<PathBuf>,
    pub(super) played: Mutex<PlayedLog<PlayedSample>>,
    pub(super) applied: Mutex<Vec<AppliedFault>>,
    pub(super) tracker_sent: Mutex<PlayedLog<SentReport>>,
    pub(super) counters: Counters,
}

impl Shared {
    /// Notes a fault as applied now (after its effect, so a reader that
    /// compares times sees the fault's real instant, however late the
    /// device thread woke for it).
    pub(super) fn applied(&self, at_ns: i64, fault: &DeviceFault) {
        lock(&self.applied).push(AppliedFault {
            at_s: at_ns as f64 * 1e-9,
            fault: fault.clone(),
            applied_unix_ns: unix_now_ns(),
        });
    }
}

pub(in crate::sim) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

pub(in crate::sim) fn unix_now_ns() -> i64 {
    match SystemTime::now().duration_since(UNIX_EPOCH) {
        Ok(d) => d.as_nanos() as i64,
        Err(e) => -(e.duration().as_nanos() as i64),
    }
}

pub(super) fn elapsed_ns(start: Instant) -> i64 {
    start.elapsed().as_nanos() as i64
}

/// Sleeps until `start + at_ns` (device time), looking at `stop` at least
/// every [`POLL_INTERVAL`]; `false` when stopped.
pub(super) fn sleep_until(start: Instant, at_ns: i64, stop: &AtomicBool) -> bool {
    let deadline = start + Duration::from_nanos(at_ns.max(0) as u64);
    loop {
        if stop.load(Ordering::Relaxed) {
            return false;
        }
        let now = Instant::now();
        if now >= deadline {
            return true;
        }
        thread::sleep((deadline - now).min(POLL_INTERVAL));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_played_ring_keeps_the_latest_in_order() {
        let s = |i| PlayedSample {
            index: i,
            device_t_s: i as f64,
            written_unix_ns: i as i64,
        };
        let mut log = PlayedLog::new(3);
        log.push(s(0));
        log.push(s(1));
        assert_eq!(log.to_vec(), vec![s(0), s(1)]);
        for i in 2..8 {
            log.push(s(i));
        }
        assert_eq!(log.to_vec(), vec![s(5), s(6), s(7)]);
        assert_eq!(log.buf.capacity(), 3);
    }
}
