//! The daemon's clock: monotonic, expressed as UNIX nanoseconds.
//!
//! Every time stamp in the daemon is `CLOCK_MONOTONIC` plus the offset to
//! `CLOCK_REALTIME` measured once at start. Intervals are therefore
//! immune to steps of the wall clock (an NTP correction never makes the
//! filter integrate over a negative or huge interval), and the telegram
//! time and the recorded `t_s` are ordinary UNIX times. A wall-clock step
//! after start does not move the daemon's time; a restart picks it up.

use std::time::{Instant, SystemTime, UNIX_EPOCH};

use trackfuse_core::time::Timestamp;

#[derive(Debug, Clone, Copy)]
pub struct HostClock {
    origin: Instant,
    origin_unix_ns: i64,
}

impl HostClock {
    pub fn new() -> Self {
        let origin = Instant::now();
        let unix = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos() as i64);
        Self {
            origin,
            origin_unix_ns: unix,
        }
    }

    /// Now, as UNIX nanoseconds on the monotonic clock.
    pub fn now(&self) -> Timestamp {
        self.at(Instant::now())
    }

    /// An instant as UNIX nanoseconds on the monotonic clock.
    pub fn at(&self, instant: Instant) -> Timestamp {
        let since = instant.saturating_duration_since(self.origin).as_nanos() as i64;
        Timestamp(self.origin_unix_ns.saturating_add(since))
    }

    /// The instant of a time stamp, for timers.
    pub fn instant(&self, t: Timestamp) -> Instant {
        let ns = t.0.saturating_sub(self.origin_unix_ns).max(0) as u64;
        self.origin + std::time::Duration::from_nanos(ns)
    }
}

impl Default for HostClock {
    fn default() -> Self {
        Self::new()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    #[test]
    fn round_trips_and_is_close_to_the_wall_clock() {
        let c = HostClock::new();
        let now = Instant::now() + Duration::from_millis(5);
        let t = c.at(now);
        let back = c.instant(t);
        assert!(back.max(now) - back.min(now) < Duration::from_micros(1));
        let wall = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap()
            .as_nanos() as i64;
        assert!((c.now().0 - wall).abs() < 50_000_000);
    }
}
