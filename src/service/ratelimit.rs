//! At most one log line a second per kind of warning.
//!
//! A device that sends garbage at 400 Hz must not flood the journal: the
//! first occurrence is logged at once, later ones within the period are
//! counted, and the next line says how many were suppressed.

use trackfuse_core::time::Timestamp;

#[derive(Debug, Clone, Copy)]
pub struct RateLimit {
    period_ns: i64,
    last: Option<Timestamp>,
    suppressed: u64,
}

impl RateLimit {
    /// One line per `period_ns`.
    pub const fn new(period_ns: i64) -> Self {
        Self {
            period_ns,
            last: None,
            suppressed: 0,
        }
    }

    /// One line a second.
    pub const fn per_second() -> Self {
        Self::new(1_000_000_000)
    }

    /// `Some(n)` when a line may be written now, `n` being the number of
    /// occurrences suppressed since the last line; `None` to stay quiet.
    pub fn check(&mut self, now: Timestamp) -> Option<u64> {
        match self.last {
            Some(t) if now.0.saturating_sub(t.0) < self.period_ns => {
                self.suppressed += 1;
                None
            }
            _ => {
                self.last = Some(now);
                Some(std::mem::take(&mut self.suppressed))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_line_per_period_with_the_suppressed_count() {
        let mut r = RateLimit::per_second();
        let ms = |m: i64| Timestamp(m * 1_000_000);
        assert_eq!(r.check(ms(0)), Some(0));
        for i in 1..400 {
            assert_eq!(r.check(ms(i)), None);
        }
        assert_eq!(r.check(ms(1000)), Some(399));
        assert_eq!(r.check(ms(1999)), None);
        assert_eq!(r.check(ms(2000)), Some(1));
        assert_eq!(r.check(ms(9000)), Some(0));
    }
}
