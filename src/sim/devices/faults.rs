//! The faults a run injects: what they are ([`DeviceFault`]), when they
//! happen ([`ScheduledFault`]), how they went ([`AppliedFault`]), and the
//! bytes of an AHRS garbage burst. Each device thread applies its own.

use trackfuse_core::rng::Rng;
use trackfuse_core::time::Timestamp;

/// A device failure to inject.
#[derive(Debug, Clone, PartialEq)]
pub enum DeviceFault {
    /// Abort the tracker's client connection (`SO_LINGER` 0: the client
    /// sees a reset); new connections are accepted at once.
    TrackerReset,
    /// The connection stays open but the tracker sends nothing for this
    /// long (reports falling in the window are dropped).
    TrackerSilent { duration_s: f64 },
    /// The tracker goes away: its client connection is closed and its port
    /// refuses connections for this long, then it listens again on the same
    /// port.
    TrackerDown { duration_s: f64 },
    /// This many random bytes (starting with `$`, ending with LF, with LFs,
    /// `$`, `*` and commas among them) are written between two AHRS lines.
    AhrsGarbage { bytes: usize },
    /// The AHRS device disappears: the pty is closed (a reader sees a hangup:
    /// EOF, EIO or a poll error) and the link removed; after this long a new
    /// pty is created and the link made again, pointing at it.
    AhrsClose { duration_s: f64 },
}

impl DeviceFault {
    pub(super) fn is_ahrs(&self) -> bool {
        matches!(
            self,
            DeviceFault::AhrsGarbage { .. } | DeviceFault::AhrsClose { .. }
        )
    }

    pub(super) fn duration_s(&self) -> Option<f64> {
        match *self {
            DeviceFault::TrackerSilent { duration_s }
            | DeviceFault::TrackerDown { duration_s }
            | DeviceFault::AhrsClose { duration_s } => Some(duration_s),
            DeviceFault::TrackerReset | DeviceFault::AhrsGarbage { .. } => None,
        }
    }
}

/// A fault and when it happens.
#[derive(Debug, Clone, PartialEq)]
pub struct ScheduledFault {
    /// Device time since the start, s (in a looping run it keeps counting
    /// across passes; each fault happens once). It takes effect at the first
    /// sample of the device concerned due at or after this time (for the
    /// tracker's connection faults: within [`POLL_INTERVAL`](super::POLL_INTERVAL)
    /// of it).
    pub at_s: f64,
    pub fault: DeviceFault,
}

/// A fault as it happened.
#[derive(Debug, Clone, PartialEq)]
pub struct AppliedFault {
    /// When it was scheduled: device time since the start, s.
    pub at_s: f64,
    pub fault: DeviceFault,
    /// CLOCK_REALTIME just after it took effect, UNIX ns: later than
    /// scheduled when the device thread woke late.
    pub applied_unix_ns: i64,
}

/// A device's faults: (device time since the start, ns; the fault).
pub(super) type Schedule = Vec<(i64, DeviceFault)>;

/// The schedule split into the AHRS's faults and the tracker's, each in
/// time order (a stable sort: faults at the same time keep the order
/// given), so that each device thread walks its own with one index.
///
/// Seconds become ns as everywhere in the simulator,
/// `Timestamp::from_secs_f64` (`(s * 1e9).round() as i64`); the options'
/// validation keeps every time finite and below 1e9 s, so no cast
/// saturates.
pub(super) fn split_schedule(faults: &[ScheduledFault]) -> (Schedule, Schedule) {
    let (ahrs, tracker): (Schedule, Schedule) = faults
        .iter()
        .map(|f| (Timestamp::from_secs_f64(f.at_s).nanos(), f.fault.clone()))
        .partition(|(_, f)| f.is_ahrs());
    let sorted = |mut v: Schedule| {
        v.sort_by_key(|(at, _)| *at);
        v
    };
    (sorted(ahrs), sorted(tracker))
}

/// The bytes of an [`DeviceFault::AhrsGarbage`]: `$` first, LF last (so
/// the next line is whole), random bytes with LFs, `$`, `*` and commas
/// between.
pub(super) fn garbage(rng: &mut Rng, bytes: usize) -> Vec<u8> {
    let mut v: Vec<u8> = (0..bytes)
        .map(|_| {
            let r = rng.next_u64();
            match r % 16 {
                0 => b'\n',
                1 => b'$',
                2 => b'*',
                3 => b',',
                _ => (r >> 8) as u8,
            }
        })
        .collect();
    if let Some(first) = v.first_mut() {
        *first = b'$';
    }
    if bytes >= 2 {
        v[bytes - 1] = b'\n';
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn garbage_is_framed_and_damages_lines() {
        let mut rng = Rng::new(9);
        for n in [1, 2, 5, 300] {
            let g = garbage(&mut rng, n);
            assert_eq!(g.len(), n);
            assert_eq!(g[0], b'$');
            if n >= 2 {
                assert_eq!(g[n - 1], b'\n');
            }
        }
        let g = garbage(&mut rng, 400);
        assert!(g.iter().filter(|&&b| b == b'\n').count() > 5);
        let mut dec = trackfuse_protocol::ahrs_text::AhrsTextDecoder::default();
        let mut out = 0;
        dec.feed(&g, |_| out += 1);
        assert_eq!(out, 0);
        assert!(dec.counters().errors() >= 1);
    }
}
