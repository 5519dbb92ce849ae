//! `trackfuse listen ADDR`: subscribe to a daemon and print its pose
//! telegrams as JSON lines (`docs/trackfuse.1.md`; the fields and exit
//! codes are in docs/udp-output.md, "trackfuse listen").

use std::io::{self, BufWriter, Write};
use std::net::{SocketAddr, ToSocketAddrs};
use std::time::{Duration, Instant};

use crate::client::{ClientError, Received, Refused, Subscriber};
use crate::config::Bounds;
use crate::error::CliError;
use trackfuse_protocol::telegram::{MalformedCounters, PoseTelegram};

/// How long the subscription may take before `listen` gives up (exit 1).
pub const SUBSCRIBE_TIMEOUT: Duration = Duration::from_secs(5);

/// After this long without a telegram, one warning on stderr.
const SILENCE: Duration = Duration::from_secs(5);

/// Refused datagrams shown one by one on stderr before only counting.
const MAX_SHOWN_MALFORMED: u64 = 10;

#[derive(Debug, clap::Args)]
pub struct ListenArgs {
    /// The daemon's subscription socket (its output.listen), host:port. A
    /// host name resolving to several addresses is used by its first IPv4
    /// address (or the first of --bind's family).
    #[arg(value_name = "ADDR")]
    pub addr: String,
    /// Exit 0 after printing N telegrams (0 to 2^64 - 1).
    #[arg(long, value_name = "N")]
    pub count: Option<u64>,
    /// Exit this long after subscribing (fractions allowed), [0, 1000000000] s.
    #[arg(long, value_name = "SECONDS", value_parser = super::number_in(DURATION_S))]
    pub duration: Option<f64>,
    /// Local address of the receiving socket, ip:port (default: an
    /// ephemeral port on every interface of the daemon's address family).
    #[arg(long, value_name = "ADDR")]
    pub bind: Option<SocketAddr>,
    /// Renew the lease every S seconds, [0.01, 3600]; keep it well under
    /// the daemon's output.lease_s (10 s by default).
    #[arg(long = "renew-s", value_name = "S", default_value_t = 3.0, value_parser = super::number_in(RENEW_S))]
    pub renew_s: f64,
    /// The daemon's output.auth_key_file (readable by its owner only):
    /// speak the authenticated protocol and accept only telegrams with the
    /// key's MAC.
    #[arg(long = "auth-key-file", value_name = "PATH")]
    pub auth_key_file: Option<std::path::PathBuf>,
}

/// `--duration`: up to about 31 years, so that the end is a time the
/// clock can hold.
pub const DURATION_S: Bounds = Bounds::closed(0.0, 1e9, "s");

/// `--renew-s`: not a flood of renewals, and no longer than the longest
/// lease (`output.lease_s` is at most a day).
pub const RENEW_S: Bounds = Bounds::closed(0.01, 3600.0, "s");

/// `s` seconds of a flag already checked against `bounds`, as a Duration.
fn seconds(option: &str, s: f64, bounds: Bounds) -> Result<Duration, CliError> {
    bounds
        .contains(s)
        .then(|| Duration::try_from_secs_f64(s).ok())
        .flatten()
        .ok_or_else(|| {
            CliError::Usage(format!(
                "{option} {s}: out of range; expected {}",
                bounds.describe()
            ))
        })
}

/// The daemon's address: `addr` resolved, its first IPv4 address (the
/// daemon's default `output.listen` is IPv4 only, while `localhost` often
/// resolves to `::1` first), or the first of `bind`'s family.
fn resolve(addr: &str, bind: Option<SocketAddr>) -> Result<SocketAddr, CliError> {
    let found: Vec<SocketAddr> = addr
        .to_socket_addrs()
        .map_err(|e| CliError::Usage(format!("ADDR: cannot resolve {addr:?} as host:port: {e}")))?
        .collect();
    let pick = match bind {
        Some(b) => found.iter().find(|a| a.is_ipv4() == b.is_ipv4()),
        None => found.iter().find(|a| a.is_ipv4()).or(found.first()),
    };
    pick.copied().ok_or_else(|| {
        CliError::Usage(match bind {
            Some(b) => format!("ADDR: {addr} has no address of the family of --bind {b}"),
            None => format!("ADDR: {addr} resolves to no address"),
        })
    })
}

pub fn run(args: &ListenArgs) -> Result<(), CliError> {
    let duration = args
        .duration
        .map(|s| seconds("--duration", s, DURATION_S))
        .transpose()?;
    let renew = seconds("--renew-s", args.renew_s, RENEW_S)?;
    let daemon = resolve(&args.addr, args.bind)?;
    let key = args
        .auth_key_file
        .as_deref()
        .map(|p| {
            crate::config::read_auth_key(p)
                .map_err(|e| CliError::Usage(format!("--auth-key-file: {e}")))
        })
        .transpose()?;
    let mut sub = Subscriber::connect(daemon, args.bind).map_err(|e| {
        let at = args.bind.map_or(String::new(), |b| format!(" on {b}"));
        CliError::Runtime(anyhow::anyhow!("cannot open a UDP socket{at}: {e}"))
    })?;
    if let Some(key) = key {
        sub = sub.with_auth_key(key);
    }
    sub.set_renew_interval(renew);
    match sub.subscribe(SUBSCRIBE_TIMEOUT) {
        Ok(()) => {}
        Err(ClientError::NoAnswer { timeout, .. }) => {
            return Err(CliError::Runtime(anyhow::anyhow!(
                "the daemon at {daemon} did not answer within {} s: check the address (the \
                 daemon's output.listen), that this host is inside its output.allow, that the \
                 daemon runs, and that --auth-key-file is given exactly when the daemon has an \
                 output.auth_key_file, with its key",
                timeout.as_secs_f64()
            )));
        }
        Err(e) => return Err(CliError::Runtime(anyhow::anyhow!("{e}"))),
    }
    if sub.is_authenticated() {
        eprintln!("subscribed to {daemon} (authenticated)");
    } else {
        eprintln!("subscribed to {daemon}");
    }

    let outcome = stream(&mut sub, args.count, duration);
    // Courtesy: end the lease now rather than let the daemon send for
    // another lease_s. Best effort; it lapses anyway.
    let _ = sub.unsubscribe();
    outcome?;

    let c = sub.counters();
    if c.other_malformed > 0 {
        eprintln!(
            "trackfuse: dropped {} other malformed datagram(s): {}",
            c.other_malformed,
            by_kind(&c.malformed)
        );
    }
    if c.foreign > 0 {
        eprintln!(
            "trackfuse: dropped {} datagram(s) from addresses other than {daemon}",
            c.foreign
        );
    }
    if c.replayed > 0 {
        eprintln!(
            "trackfuse: dropped {} replayed or duplicated datagram(s) (not later than the last \
             telegram, of another session, or answering no request)",
            c.replayed
        );
    }
    if c.forged > 0 {
        return Err(CliError::Runtime(anyhow::anyhow!(
            "{} datagram(s) with a wrong MAC arrived from {daemon} and were dropped (forged, \
             or made with another key){}",
            c.forged,
            if c.crc_errors > 0 {
                format!("; and {} with a bad CRC", c.crc_errors)
            } else {
                String::new()
            }
        )));
    }
    if c.crc_errors > 0 {
        return Err(CliError::Runtime(anyhow::anyhow!(
            "{} datagram(s) with a bad CRC arrived from the stream and were dropped (the \
             telegrams are being corrupted on the way, or something else sends to this port)",
            c.crc_errors
        )));
    }
    Ok(())
}

/// The refused datagrams by kind, nonzero kinds only, for the summary.
fn by_kind(m: &MalformedCounters) -> String {
    [
        (m.wrong_length, "wrong length"),
        (m.bad_magic, "unknown magic"),
        (m.bad_crc, "bad CRC"),
        (m.bad_mac, "wrong MAC"),
        (
            m.unauthenticated,
            "unauthenticated (no MAC; does the daemon have no output.auth_key_file?)",
        ),
        (m.needs_key, "authenticated (give --auth-key-file)"),
        (m.unknown_mode, "unknown mode"),
        (m.undefined_flags, "undefined flag bits"),
        (m.unknown_op, "unknown operation"),
        (m.nonzero_reserved, "nonzero reserved bytes"),
        (m.nonzero_padding, "nonzero padding"),
    ]
    .iter()
    .filter(|(n, _)| *n > 0)
    .map(|(n, what)| format!("{n} {what}"))
    .collect::<Vec<_>>()
    .join(", ")
}

/// Prints telegrams until `count` are printed, `duration` has passed, or
/// the reader of stdout has gone away (all a normal end).
fn stream(
    sub: &mut Subscriber,
    count: Option<u64>,
    duration: Option<Duration>,
) -> Result<(), CliError> {
    let daemon = sub.daemon();
    // Within --duration's range the end always fits the clock; were it
    // not, there would be no end rather than a panic.
    let end = duration.and_then(|d| Instant::now().checked_add(d));
    let stdout = io::stdout();
    let mut out = BufWriter::new(stdout.lock());
    let mut numbers = zmij::Buffer::new();
    let mut printed = 0u64;
    let mut refused_seen = 0u64;
    let mut last_telegram = Instant::now();
    let mut silent = false;
    loop {
        if count.is_some_and(|n| printed >= n) {
            return Ok(());
        }
        let now = Instant::now();
        let wait = match end {
            Some(e) if now >= e => return Ok(()),
            Some(e) => (e - now).min(Duration::from_secs(1)),
            None => Duration::from_secs(1),
        };
        let rx = sub
            .recv(wait)
            .map_err(|e| CliError::Runtime(anyhow::anyhow!("receiving from {daemon}: {e}")))?;
        let c = sub.counters();
        let refused = c.crc_errors + c.forged + c.replayed + c.foreign + c.other_malformed;
        if refused > refused_seen {
            show_refused(sub.last_refused(), refused_seen, refused);
            refused_seen = refused;
        }
        let Some(rx) = rx else {
            if !silent && last_telegram.elapsed() >= SILENCE {
                eprintln!(
                    "trackfuse: no telegram from {daemon} for {} s; still listening",
                    SILENCE.as_secs()
                );
                silent = true;
            }
            continue;
        };
        last_telegram = rx.received_at;
        if silent {
            eprintln!("trackfuse: telegrams from {daemon} resumed");
            silent = false;
        }
        let written = write_json(&mut out, &rx, &mut numbers).and_then(|()| out.flush());
        match written {
            Ok(()) => printed += 1,
            // `listen ... | head`: the reader has all it wanted.
            Err(e) if e.kind() == io::ErrorKind::BrokenPipe => return Ok(()),
            Err(e) => {
                return Err(CliError::Runtime(anyhow::anyhow!(
                    "cannot write to stdout: {e}"
                )));
            }
        }
    }
}

/// One stderr line per refused datagram, for the first few.
fn show_refused(last: Option<Refused>, before: u64, now: u64) {
    if before >= MAX_SHOWN_MALFORMED {
        return;
    }
    if let Some(m) = last {
        let more = now - before - 1;
        let also = if more > 0 {
            format!(" (and {more} more)")
        } else {
            String::new()
        };
        eprintln!(
            "trackfuse: dropped a datagram from {}: {}{also}",
            m.from, m.refusal
        );
    }
    if now >= MAX_SHOWN_MALFORMED {
        eprintln!("trackfuse: further refused datagrams are counted, not shown");
    }
}

/// One telegram as one JSON line (with the newline). Numbers are in the
/// shortest form that reads back to the same f64 or f32; a non-finite
/// number (mode 0's infinite sigma, or whatever a sender put there) is
/// written as `null`, since JSON has no infinity or NaN.
pub fn write_json(
    out: &mut impl Write,
    rx: &Received,
    numbers: &mut zmij::Buffer,
) -> io::Result<()> {
    let t: &PoseTelegram = &rx.telegram;
    write!(
        out,
        "{{\"seq\":{},\"time_unix_ns\":{},\"time\":\"",
        t.sequence, t.time_unix_ns
    )?;
    write_iso8601(out, t.time_unix_ns)?;
    write!(
        out,
        "\",\"mode\":{},\"mode_name\":\"{}\",\"reacquired\":{},\"ahrs_stale\":{},\
         \"stationary\":{},\"since_fix_us\":",
        t.mode.code(),
        t.mode.as_str(),
        t.flags.reacquired,
        t.flags.ahrs_stale,
        t.flags.stationary
    )?;
    match t.since_fix() {
        Some(us) => write!(out, "{us}")?,
        None => out.write_all(b"null")?,
    }
    out.write_all(b",\"position_m\":")?;
    write_numbers(out, numbers, &t.position_m)?;
    out.write_all(b",\"velocity_mps\":")?;
    write_numbers(out, numbers, &t.velocity_mps)?;
    out.write_all(b",\"attitude_wxyz\":")?;
    write_numbers(out, numbers, &t.attitude)?;
    out.write_all(b",\"sigma_m\":")?;
    write_numbers(out, numbers, &t.sigma_m)?;
    // A socket address has no character JSON would need to escape.
    writeln!(
        out,
        ",\"from\":\"{}\",\"received_unix_ns\":{}}}",
        rx.from, rx.received_unix_ns
    )
}

/// `[a,b,c]`, non-finite entries as `null`.
fn write_numbers<F>(out: &mut impl Write, numbers: &mut zmij::Buffer, xs: &[F]) -> io::Result<()>
where
    F: zmij::Float + Copy + Into<f64>,
{
    out.write_all(b"[")?;
    for (i, &x) in xs.iter().enumerate() {
        if i > 0 {
            out.write_all(b",")?;
        }
        if x.into().is_finite() {
            out.write_all(numbers.format_finite(x).as_bytes())?;
        } else {
            out.write_all(b"null")?;
        }
    }
    out.write_all(b"]")
}

/// UNIX nanoseconds as ISO 8601 UTC with microseconds,
/// `2025-12-12T09:00:00.005000Z` (truncated to the microsecond, as a clock
/// shows elapsed time; UNIX time has no leap seconds).
pub fn write_iso8601(out: &mut impl Write, unix_ns: u64) -> io::Result<()> {
    let secs = unix_ns / 1_000_000_000;
    let micros = (unix_ns % 1_000_000_000) / 1_000;
    // u64 nanoseconds reach the year 2554: every value fits an i64 day.
    let days = (secs / 86_400) as i64;
    let sod = secs % 86_400;
    let (y, m, d) = civil_from_days(days);
    write!(
        out,
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{micros:06}Z",
        sod / 3_600,
        sod / 60 % 60,
        sod % 60
    )
}

/// The proleptic Gregorian (year, month, day) of a day count from
/// 1970-01-01 (Howard Hinnant's `civil_from_days`).
pub fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097); // day of era, [0, 146096]
    let yoe = (doe - doe / 1_460 + doe / 36_524 - doe / 146_096) / 365; // [0, 399]
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100); // [0, 365], from March 1
    let mp = (5 * doy + 2) / 153; // [0, 11], March = 0
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    let y = yoe + era * 400 + i64::from(m <= 2);
    (y, m, d)
}

#[cfg(test)]
mod tests {
    use super::*;
    use trackfuse_core::fused::Mode;
    use trackfuse_protocol::telegram::Flags;

    fn iso(ns: u64) -> String {
        let mut v = Vec::new();
        write_iso8601(&mut v, ns).unwrap();
        String::from_utf8(v).unwrap()
    }

    /// Days from 1970-01-01 by counting, the slow and obvious way.
    fn days_by_counting(y: i64, m: u32, d: u32) -> i64 {
        let leap = |y: i64| (y % 4 == 0 && y % 100 != 0) || y % 400 == 0;
        let len = |y: i64, m: u32| match m {
            2 if leap(y) => 29,
            2 => 28,
            4 | 6 | 9 | 11 => 30,
            _ => 31,
        };
        let mut n: i64 = 0;
        if y >= 1970 {
            n += (1970..y)
                .map(|y| if leap(y) { 366 } else { 365 })
                .sum::<i64>();
        } else {
            n -= (y..1970)
                .map(|y| if leap(y) { 366 } else { 365 })
                .sum::<i64>();
        }
        n + (1..m).map(|m| i64::from(len(y, m))).sum::<i64>() + i64::from(d) - 1
    }

    #[test]
    fn civil_dates() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        assert_eq!(civil_from_days(-1), (1969, 12, 31));
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
        assert_eq!(civil_from_days(11_017), (2000, 3, 1));
        assert_eq!(civil_from_days(47_540), (2100, 2, 28));
        assert_eq!(civil_from_days(47_541), (2100, 3, 1));
        // Every day from 1900 to 2600 against counting.
        let mut expected = days_by_counting(1900, 1, 1);
        for y in 1900..2600 {
            for m in 1..=12 {
                for d in 1..=31 {
                    if civil_from_days(expected) == (y, m, d) {
                        assert_eq!(days_by_counting(y, m, d), expected);
                        expected += 1;
                    }
                }
            }
        }
        assert_eq!(expected, days_by_counting(2600, 1, 1));
    }

    #[test]
    fn iso8601_times() {
        assert_eq!(iso(0), "1970-01-01T00:00:00.000000Z");
        // The worked example of docs/udp-output.md.
        assert_eq!(
            iso(1_765_530_000_005_000_000),
            "2025-12-12T09:00:00.005000Z"
        );
        // Truncated, not rounded, to the microsecond.
        assert_eq!(iso(951_868_799_999_999_999), "2000-02-29T23:59:59.999999Z");
        assert_eq!(iso(u64::MAX), "2554-07-21T23:34:33.709551Z");
    }

    fn line(t: PoseTelegram) -> String {
        let rx = Received {
            telegram: t,
            from: "127.0.0.1:7700".parse().unwrap(),
            received_at: Instant::now(),
            received_unix_ns: 1_765_530_000_006_000_000,
        };
        let mut v = Vec::new();
        write_json(&mut v, &rx, &mut zmij::Buffer::new()).unwrap();
        String::from_utf8(v).unwrap()
    }

    #[test]
    fn json_line_of_the_documented_telegram() {
        let t = PoseTelegram {
            sequence: 0,
            flags: Flags {
                reacquired: false,
                ..trackfuse_protocol::telegram::sample_telegram().flags
            },
            ..trackfuse_protocol::telegram::sample_telegram()
        };
        let expected = concat!(
            r#"{"seq":0,"time_unix_ns":1765530000005000000,"time":"2025-12-12T09:00:00.005000Z","#,
            r#""mode":1,"mode_name":"tracker","reacquired":false,"ahrs_stale":false,"#,
            r#""stationary":true,"since_fix_us":1250,"position_m":[12.345678,-3.5,0.75],"#,
            r#""velocity_mps":[0.5,-0.25,0.0],"attitude_wxyz":[0.70710677,0.0,0.0,0.70710677],"#,
            r#""sigma_m":[0.000015,0.00002,0.00003],"from":"127.0.0.1:7700","#,
            r#""received_unix_ns":1765530000006000000}"#,
            "\n"
        );
        assert_eq!(line(t), expected);
        // docs/udp-output.md shows this line, broken for the page.
        let doc = include_str!("../../docs/udp-output.md");
        let block = doc
            .split("```json\n")
            .nth(1)
            .and_then(|rest| rest.split("```").next())
            .expect("a json block in docs/udp-output.md");
        assert_eq!(block.replace("\n ", ""), expected);
        // f32 values read back exactly from their text.
        assert_eq!("0.70710677".parse::<f32>().unwrap(), t.attitude[0]);
    }

    #[test]
    fn non_finite_numbers_are_null() {
        let mut t = PoseTelegram::invalid(
            Flags {
                ahrs_stale: true,
                ..Flags::default()
            },
            41,
            0,
            None,
        );
        let s = line(t);
        assert!(s.contains(r#""mode":0,"mode_name":"invalid""#), "{s}");
        assert!(s.contains(r#""ahrs_stale":true"#), "{s}");
        assert!(s.contains(r#""since_fix_us":null"#), "{s}");
        assert!(s.contains(r#""sigma_m":[null,null,null]"#), "{s}");
        assert!(s.contains(r#""attitude_wxyz":[1.0,0.0,0.0,0.0]"#), "{s}");
        t.mode = Mode::DeadReckoning;
        t.position_m = [f64::NAN, f64::NEG_INFINITY, 1e300];
        t.velocity_mps = [f32::NAN, -0.0, f32::MIN_POSITIVE];
        let s = line(t);
        assert!(s.contains(r#""mode_name":"dead_reckoning""#), "{s}");
        assert!(s.contains(r#""position_m":[null,null,1e+300]"#), "{s}");
        assert!(
            s.contains(r#""velocity_mps":[null,-0.0,1.1754944e-38]"#),
            "{s}"
        );
        assert!(!s.contains("inf") && !s.contains("NaN"), "{s}");
        t.position_m = [1e-7, 123_456.789, -0.0];
        let s = line(t);
        assert!(s.contains(r#""position_m":[1e-7,123456.789,-0.0]"#), "{s}");
    }

    #[test]
    fn usage_checks() {
        assert!(seconds("--duration", 0.0, DURATION_S).is_ok());
        assert!(seconds("--duration", 1e9, DURATION_S).is_ok());
        assert!(seconds("--renew-s", 0.0, RENEW_S).is_err());
        for bad in [-1.0, f64::NAN, f64::INFINITY, 1e300, 1e19, 1.000001e9] {
            let e = seconds("--duration", bad, DURATION_S).unwrap_err();
            assert_eq!(e.exit_code(), 2);
        }
        // The parser clap runs: the same ranges, the range in the message.
        let parse = crate::cli::number_in(DURATION_S);
        assert_eq!(parse("2.5"), Ok(2.5));
        assert!(parse("1e19").unwrap_err().contains("[0, 1000000000] s"));
        assert!(parse("nan").is_err() && parse("x").is_err());
        assert_eq!(
            resolve("127.0.0.1:7700", None).unwrap(),
            "127.0.0.1:7700".parse().unwrap()
        );
        assert_eq!(resolve("nonsense", None).unwrap_err().exit_code(), 2);
        assert_eq!(resolve("127.0.0.1:99999", None).unwrap_err().exit_code(), 2);
        let v6_bind = Some("[::]:0".parse().unwrap());
        assert_eq!(
            resolve("127.0.0.1:7700", v6_bind).unwrap_err().exit_code(),
            2
        );
        assert_eq!(
            resolve("[::1]:7700", v6_bind).unwrap(),
            "[::1]:7700".parse().unwrap()
        );
    }
}
