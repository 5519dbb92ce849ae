//! Reconnection delays: from 100 ms, doubling, capped at 2 s, with jitter
//! (`docs/udp-output.md`, "The live stream"), so that a fleet of daemons restarted
//! together does not hammer a tracker bridge in lockstep.

use std::time::Duration;

use trackfuse_core::rng::Rng;

/// First delay.
pub const INITIAL: Duration = Duration::from_millis(100);
/// Largest delay.
pub const CAP: Duration = Duration::from_secs(2);

/// Capped exponential backoff with "equal jitter": each delay is drawn
/// uniformly from [d/2, d] where d doubles from [`INITIAL`] to [`CAP`].
#[derive(Debug, Clone)]
pub struct Backoff {
    next: Duration,
    rng: Rng,
}

impl Backoff {
    pub fn new(seed: u64) -> Self {
        Self {
            next: INITIAL,
            rng: Rng::new(seed),
        }
    }

    /// The delay before the next attempt.
    pub fn next_delay(&mut self) -> Duration {
        let d = self.next;
        self.next = (self.next * 2).min(CAP);
        d.mul_f64(self.rng.range(0.5, 1.0))
    }

    /// After a connection that worked: start again from [`INITIAL`].
    pub fn reset(&mut self) {
        self.next = INITIAL;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn doubles_to_the_cap_with_jitter_and_resets() {
        let mut b = Backoff::new(7);
        let mut bounds = Vec::new();
        let mut d = INITIAL;
        for _ in 0..10 {
            bounds.push(d);
            d = (d * 2).min(CAP);
        }
        let delays: Vec<Duration> = (0..10).map(|_| b.next_delay()).collect();
        for (got, hi) in delays.iter().zip(&bounds) {
            assert!(*got <= *hi && *got >= *hi / 2, "{got:?} vs {hi:?}");
        }
        assert!(delays[9] >= CAP / 2);
        // Jitter: not all the capped delays are equal.
        assert!(delays[6..].windows(2).any(|w| w[0] != w[1]));
        b.reset();
        assert!(b.next_delay() <= INITIAL);
    }
}
