//! Time stamps: integer nanoseconds on one time line shared by the AHRS and
//! tracker samples. Integer time keeps replay exact: `t_s` is parsed from its
//! decimal text straight into nanoseconds, so differences of UNIX-epoch
//! stamps carry no floating-point rounding.

use std::fmt;

/// Nanoseconds on the samples' time line (any epoch).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Default)]
pub struct Timestamp(pub i64);

impl Timestamp {
    pub const fn from_nanos(ns: i64) -> Self {
        Self(ns)
    }

    pub fn from_secs_f64(s: f64) -> Self {
        Self((s * 1e9).round() as i64)
    }

    pub const fn nanos(self) -> i64 {
        self.0
    }

    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 * 1e-9
    }

    /// `self - earlier` in seconds.
    #[inline]
    pub fn secs_since(self, earlier: Timestamp) -> f64 {
        (self.0 - earlier.0) as f64 * 1e-9
    }

    pub fn add_secs(self, s: f64) -> Self {
        Self(self.0 + (s * 1e9).round() as i64)
    }
}

impl Timestamp {
    /// The decimal text of [`Display`](fmt::Display) into `buf`, returning
    /// its length: the allocation-free, `fmt`-free path the CSV writers use.
    pub fn format_into(self, buf: &mut [u8; 32]) -> usize {
        let abs = self.0.unsigned_abs();
        let (mut secs, frac) = (abs / 1_000_000_000, abs % 1_000_000_000);
        // Fraction: nine digits, trailing zeros trimmed, at least one kept.
        let mut f = [b'0'; 9];
        let mut x = frac;
        for d in f.iter_mut().rev() {
            *d = b'0' + (x % 10) as u8;
            x /= 10;
        }
        let mut flen = 9;
        while flen > 1 && f[flen - 1] == b'0' {
            flen -= 1;
        }
        // Integer part, written backwards into a scratch array.
        let mut int = [0u8; 20];
        let mut ilen = 0;
        loop {
            int[19 - ilen] = b'0' + (secs % 10) as u8;
            ilen += 1;
            secs /= 10;
            if secs == 0 {
                break;
            }
        }
        let mut n = 0;
        if self.0 < 0 {
            buf[0] = b'-';
            n = 1;
        }
        buf[n..n + ilen].copy_from_slice(&int[20 - ilen..]);
        n += ilen;
        buf[n] = b'.';
        n += 1;
        buf[n..n + flen].copy_from_slice(&f[..flen]);
        n + flen
    }
}

/// Seconds with nine decimals, trailing zeros trimmed (at least one
/// decimal): exact, and the form `t_s` is written in.
impl fmt::Display for Timestamp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut buf = [0u8; 32];
        let n = self.format_into(&mut buf);
        // ASCII by construction.
        f.write_str(std::str::from_utf8(&buf[..n]).map_err(|_| fmt::Error)?)
    }
}

/// Why a decimal seconds field is not a time stamp.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeParseError {
    Empty,
    NotDecimal,
    OutOfRange,
}

impl fmt::Display for TimeParseError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Empty => "empty time stamp",
            Self::NotDecimal => "expected decimal seconds such as 12.345",
            Self::OutOfRange => "time stamp out of range (more than 292 years from its epoch)",
        })
    }
}

/// Parses decimal seconds (`[-]digits[.digits]`, optionally with an
/// exponent) into nanoseconds; plain decimals are converted exactly, with
/// digits beyond the ninth decimal rounded half away from zero.
pub fn parse_seconds(text: &str) -> Result<Timestamp, TimeParseError> {
    let s = text.trim();
    let b = s.as_bytes();
    if b.is_empty() {
        return Err(TimeParseError::Empty);
    }
    // One pass over the bytes: sign, integer digits, fraction digits.
    let (neg, mut i) = match b[0] {
        b'-' => (true, 1),
        b'+' => (false, 1),
        _ => (false, 0),
    };
    let mut secs: i64 = 0;
    let int_start = i;
    while i < b.len() && b[i].is_ascii_digit() {
        secs = secs
            .checked_mul(10)
            .and_then(|x| x.checked_add((b[i] - b'0') as i64))
            .ok_or(TimeParseError::OutOfRange)?;
        i += 1;
    }
    let int_digits = i - int_start;
    let mut frac: i64 = 0;
    let mut frac_digits = 0;
    if i < b.len() && b[i] == b'.' {
        i += 1;
        while i < b.len() && b[i].is_ascii_digit() {
            if frac_digits < 9 {
                frac = frac * 10 + (b[i] - b'0') as i64;
            } else if frac_digits == 9 && b[i] >= b'5' {
                // Digits beyond the nanosecond round half away from zero.
                frac += 1;
            }
            frac_digits += 1;
            i += 1;
        }
    }
    if i < b.len() {
        if b[i] == b'e' || b[i] == b'E' {
            return parse_seconds_via_f64(s);
        }
        return Err(TimeParseError::NotDecimal);
    }
    if int_digits == 0 && frac_digits == 0 {
        return Err(TimeParseError::NotDecimal);
    }
    for _ in frac_digits.min(9)..9 {
        frac *= 10;
    }
    let ns = secs
        .checked_mul(1_000_000_000)
        .and_then(|x| x.checked_add(frac))
        .ok_or(TimeParseError::OutOfRange)?;
    Ok(Timestamp(if neg { -ns } else { ns }))
}

/// Exponent notation is rare in practice: it goes through f64, still
/// rejecting NaN, infinities and times beyond the range.
fn parse_seconds_via_f64(s: &str) -> Result<Timestamp, TimeParseError> {
    let v: f64 = s.parse().map_err(|_| TimeParseError::NotDecimal)?;
    if !v.is_finite() {
        return Err(TimeParseError::NotDecimal);
    }
    if v.abs() > 9.2e9 {
        return Err(TimeParseError::OutOfRange);
    }
    Ok(Timestamp::from_secs_f64(v))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn parses_exactly() {
        assert_eq!(
            parse_seconds("1765530000.005").unwrap().0,
            1_765_530_000_005_000_000
        );
        assert_eq!(parse_seconds("0.000000001").unwrap().0, 1);
        assert_eq!(parse_seconds("-1.5").unwrap().0, -1_500_000_000);
        assert_eq!(parse_seconds("12").unwrap().0, 12_000_000_000);
        assert_eq!(parse_seconds(".25").unwrap().0, 250_000_000);
        assert_eq!(parse_seconds("1.0000000005").unwrap().0, 1_000_000_001);
        assert_eq!(parse_seconds("1e-3").unwrap().0, 1_000_000);
        assert_eq!(parse_seconds("+2.").unwrap().0, 2_000_000_000);
        assert_eq!(parse_seconds("0.9999999995").unwrap().0, 1_000_000_000);
        assert_eq!(parse_seconds("-0.0000000015").unwrap().0, -2);
    }

    #[test]
    fn rejects_garbage() {
        for bad in [
            "",
            "abc",
            "1.2.3",
            "nan",
            "inf",
            "1e400",
            "-",
            ".",
            "1,5",
            "99999999999999999999",
        ] {
            assert!(parse_seconds(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn display_trims_and_keeps_one_decimal() {
        assert_eq!(Timestamp(1_500_000_000).to_string(), "1.5");
        assert_eq!(Timestamp(2_000_000_000).to_string(), "2.0");
        assert_eq!(Timestamp(-5_000_001).to_string(), "-0.005000001");
        assert_eq!(Timestamp(i64::MIN).to_string(), "-9223372036.854775808");
        assert_eq!(Timestamp(0).to_string(), "0.0");
    }

    proptest! {
        #[test]
        fn display_round_trips(ns in -4_000_000_000_000_000_000i64..4_000_000_000_000_000_000i64) {
            let t = Timestamp(ns);
            prop_assert_eq!(parse_seconds(&t.to_string()).unwrap(), t);
        }
    }
}
