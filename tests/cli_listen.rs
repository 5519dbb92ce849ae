//! The real binary's `trackfuse listen` against an in-test daemon built
//! from the product's own subscription table and telegram encoder, on
//! loopback. Every run is bounded in time; a child that overstays is
//! killed and the test fails.

use std::io::{BufRead, BufReader, Read};
use std::net::{SocketAddr, UdpSocket};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use nalgebra::{Matrix3, Vector3};
use trackfuse::config::OutputConfig;
use trackfuse_core::fused::{FusedState, Mode};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::subscriptions::{
    SubscriptionCounters, SubscriptionParams, SubscriptionTable,
};
use trackfuse_protocol::telegram::{Flags, PoseTelegram};

// ---------------------------------------------------------------------------
// The in-test daemon.
// ---------------------------------------------------------------------------

#[derive(Debug, Clone, Copy)]
struct Scenario {
    mode: Mode,
    /// Flip one bit of the telegram with this sequence number after
    /// encoding (so its CRC is wrong).
    corrupt_seq: Option<u32>,
    rate_hz: f64,
}

impl Default for Scenario {
    fn default() -> Self {
        Self {
            mode: Mode::Tracker,
            corrupt_seq: None,
            rate_hz: 100.0,
        }
    }
}

struct Daemon {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    handle: JoinHandle<SubscriptionCounters>,
}

impl Daemon {
    fn start(sc: Scenario) -> Self {
        let sock = UdpSocket::bind("127.0.0.1:0").unwrap();
        sock.set_read_timeout(Some(Duration::from_millis(2)))
            .unwrap();
        let addr = sock.local_addr().unwrap();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::spawn(move || serve(&sock, sc, &flag));
        Self { addr, stop, handle }
    }

    /// Stops the daemon and returns its table's counters.
    fn finish(self) -> SubscriptionCounters {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.join().unwrap()
    }
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

fn serve(sock: &UdpSocket, sc: Scenario, stop: &AtomicBool) -> SubscriptionCounters {
    let output = OutputConfig {
        lease_s: 10.0,
        ..OutputConfig::default()
    };
    let mut table = SubscriptionTable::new(&SubscriptionParams::from(&output), [0x42; 16]);
    let state = FusedState {
        t: Timestamp(0),
        mode: Mode::Tracker,
        position: Vector3::new(1.25, -2.5, 0.125),
        velocity: Vector3::new(0.5, 0.0, -0.25),
        sigma: Vector3::new(1e-4, 2e-4, 5e-4),
        c_b_n: Matrix3::identity(),
        since_fix_ns: Some(2_000_000),
        reacquired_jump_m: None,
    };
    let start = Instant::now();
    let mut buf = [0u8; 512];
    // A hard limit too, should a test forget to stop its daemon.
    while !stop.load(Ordering::Relaxed) && start.elapsed() < Duration::from_secs(60) {
        let now = || Timestamp(start.elapsed().as_nanos() as i64);
        if let Ok((n, from)) = sock.recv_from(&mut buf)
            && let Some(reply) = table.on_datagram(now(), from, &buf[..n]).datagram
        {
            sock.send_to(&reply, from).unwrap();
        }
        let mut tel = match sc.mode {
            Mode::Invalid => PoseTelegram::invalid(Flags::default(), 0, unix_ns(), None),
            _ => {
                let mut tel = PoseTelegram::from_state(
                    &state,
                    Flags::default(),
                    0,
                    unix_ns(),
                    state.since_fix_ns,
                );
                tel.mode = sc.mode;
                tel
            }
        };
        for dispatch in table.due(now(), sc.rate_hz, sc.mode) {
            dispatch.apply(&mut tel);
            let mut out = [0u8; 96];
            tel.encode(&mut out);
            if sc.corrupt_seq == Some(tel.sequence) {
                out[30] ^= 0x01;
            }
            sock.send_to(&out, dispatch.addr).unwrap();
        }
    }
    *table.counters()
}

// ---------------------------------------------------------------------------
// Running the binary, bounded.
// ---------------------------------------------------------------------------

struct Run {
    status: ExitStatus,
    stdout: String,
    stderr: String,
    elapsed: Duration,
}

fn reader(mut r: impl Read + Send + 'static) -> JoinHandle<String> {
    std::thread::spawn(move || {
        let mut s = String::new();
        let _ = r.read_to_string(&mut s);
        s
    })
}

fn spawn_listen(args: &[&str]) -> Child {
    Command::new(env!("CARGO_BIN_EXE_trackfuse"))
        .arg("listen")
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("the binary runs")
}

/// Waits for `child` at most `limit`; kills it and fails the test if it
/// overstays.
fn wait_bounded(child: &mut Child, limit: Duration) -> (ExitStatus, Duration) {
    let start = Instant::now();
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return (status, start.elapsed());
        }
        if start.elapsed() > limit {
            let _ = child.kill();
            let _ = child.wait();
            let mut err = String::new();
            if let Some(mut e) = child.stderr.take() {
                let _ = e.read_to_string(&mut err);
            }
            panic!("listen still running after {limit:?}; killed. stderr:\n{err}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn listen(args: &[&str], limit: Duration) -> Run {
    let mut child = spawn_listen(args);
    let out = reader(child.stdout.take().unwrap());
    let err = reader(child.stderr.take().unwrap());
    let (status, elapsed) = wait_bounded(&mut child, limit);
    let run = Run {
        status,
        stdout: out.join().unwrap(),
        stderr: err.join().unwrap(),
        elapsed,
    };
    eprintln!("stderr of listen {args:?}:\n{}", run.stderr);
    run
}

// ---------------------------------------------------------------------------
// A small strict JSON parser: enough to show each line is valid JSON.
// ---------------------------------------------------------------------------

#[derive(Debug, Clone, PartialEq)]
enum Json {
    Null,
    Bool(bool),
    Num(f64),
    Str(String),
    Arr(Vec<Json>),
    Obj(Vec<(String, Json)>),
}

impl Json {
    fn get(&self, key: &str) -> &Json {
        match self {
            Json::Obj(fields) => {
                &fields
                    .iter()
                    .find(|(k, _)| k == key)
                    .unwrap_or_else(|| panic!("no field {key}"))
                    .1
            }
            _ => panic!("not an object"),
        }
    }

    fn num(&self) -> f64 {
        match self {
            Json::Num(x) => *x,
            other => panic!("not a number: {other:?}"),
        }
    }

    fn nums(&self) -> Vec<Option<f64>> {
        match self {
            Json::Arr(v) => v
                .iter()
                .map(|x| match x {
                    Json::Null => None,
                    x => Some(x.num()),
                })
                .collect(),
            other => panic!("not an array: {other:?}"),
        }
    }

    fn str(&self) -> &str {
        match self {
            Json::Str(s) => s,
            other => panic!("not a string: {other:?}"),
        }
    }
}

struct Parser<'a> {
    b: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn parse(text: &str) -> Result<Json, String> {
        let mut p = Parser {
            b: text.as_bytes(),
            i: 0,
        };
        let v = p.value()?;
        p.ws();
        if p.i != p.b.len() {
            return Err(format!("trailing text at {}", p.i));
        }
        Ok(v)
    }

    fn ws(&mut self) {
        while self.i < self.b.len() && b" \t\r\n".contains(&self.b[self.i]) {
            self.i += 1;
        }
    }

    fn peek(&self) -> Option<u8> {
        self.b.get(self.i).copied()
    }

    fn eat(&mut self, c: u8) -> Result<(), String> {
        self.ws();
        if self.peek() == Some(c) {
            self.i += 1;
            Ok(())
        } else {
            Err(format!("expected {:?} at {}", c as char, self.i))
        }
    }

    fn literal(&mut self, word: &str, v: Json) -> Result<Json, String> {
        if self.b[self.i..].starts_with(word.as_bytes()) {
            self.i += word.len();
            Ok(v)
        } else {
            Err(format!("bad literal at {}", self.i))
        }
    }

    fn digits(&mut self) -> usize {
        let s = self.i;
        while self.peek().is_some_and(|c| c.is_ascii_digit()) {
            self.i += 1;
        }
        self.i - s
    }

    fn value(&mut self) -> Result<Json, String> {
        self.ws();
        match self.peek().ok_or("unexpected end")? {
            b'n' => self.literal("null", Json::Null),
            b't' => self.literal("true", Json::Bool(true)),
            b'f' => self.literal("false", Json::Bool(false)),
            b'"' => self.string().map(Json::Str),
            b'[' => {
                self.i += 1;
                let mut v = Vec::new();
                self.ws();
                if self.peek() == Some(b']') {
                    self.i += 1;
                    return Ok(Json::Arr(v));
                }
                loop {
                    v.push(self.value()?);
                    self.ws();
                    match self.peek() {
                        Some(b',') => self.i += 1,
                        Some(b']') => {
                            self.i += 1;
                            return Ok(Json::Arr(v));
                        }
                        _ => return Err(format!("bad array at {}", self.i)),
                    }
                }
            }
            b'{' => {
                self.i += 1;
                let mut v = Vec::new();
                self.ws();
                if self.peek() == Some(b'}') {
                    self.i += 1;
                    return Ok(Json::Obj(v));
                }
                loop {
                    self.ws();
                    let k = self.string()?;
                    self.eat(b':')?;
                    v.push((k, self.value()?));
                    self.ws();
                    match self.peek() {
                        Some(b',') => self.i += 1,
                        Some(b'}') => {
                            self.i += 1;
                            return Ok(Json::Obj(v));
                        }
                        _ => return Err(format!("bad object at {}", self.i)),
                    }
                }
            }
            _ => self.number(),
        }
    }

    /// Strings without escapes (`listen` writes none).
    fn string(&mut self) -> Result<String, String> {
        self.eat(b'"')?;
        let s = self.i;
        while let Some(c) = self.peek() {
            match c {
                b'"' => {
                    self.i += 1;
                    return Ok(String::from_utf8(self.b[s..self.i - 1].to_vec()).unwrap());
                }
                b'\\' | 0..0x20 => return Err(format!("escape or control at {}", self.i)),
                _ => self.i += 1,
            }
        }
        Err("unterminated string".into())
    }

    /// The JSON number grammar exactly: `-? (0 | [1-9][0-9]*) (. [0-9]+)?
    /// ([eE] [+-]? [0-9]+)?`.
    fn number(&mut self) -> Result<Json, String> {
        let s = self.i;
        if self.peek() == Some(b'-') {
            self.i += 1;
        }
        match self.peek() {
            Some(b'0') => self.i += 1,
            Some(b'1'..=b'9') => {
                self.digits();
            }
            _ => return Err(format!("bad number at {s}")),
        }
        if self.peek() == Some(b'.') {
            self.i += 1;
            if self.digits() == 0 {
                return Err(format!("bad fraction at {s}"));
            }
        }
        if matches!(self.peek(), Some(b'e' | b'E')) {
            self.i += 1;
            if matches!(self.peek(), Some(b'+' | b'-')) {
                self.i += 1;
            }
            if self.digits() == 0 {
                return Err(format!("bad exponent at {s}"));
            }
        }
        let text = std::str::from_utf8(&self.b[s..self.i]).unwrap();
        Ok(Json::Num(text.parse().unwrap()))
    }
}

#[test]
fn the_json_parser_is_strict() {
    assert!(Parser::parse(r#"{"a":[1,-0.5e-3,null,true],"b":"x"}"#).is_ok());
    for bad in [
        "[inf]",
        "[NaN]",
        "[.5]",
        "[1.]",
        "[01]",
        "[1e]",
        "{\"a\":1,}",
        "[1] x",
    ] {
        assert!(Parser::parse(bad).is_err(), "{bad}");
    }
}

fn lines(run: &Run) -> Vec<Json> {
    run.stdout
        .lines()
        .map(|l| Parser::parse(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect()
}

fn seqs(js: &[Json]) -> Vec<u32> {
    js.iter().map(|j| j.get("seq").num() as u32).collect()
}

/// `YYYY-MM-DDTHH:MM:SS.ffffffZ`.
fn is_iso8601_micros(s: &str) -> bool {
    let b = s.as_bytes();
    b.len() == 27
        && b.iter().enumerate().all(|(i, &c)| match i {
            4 | 7 => c == b'-',
            10 => c == b'T',
            13 | 16 => c == b':',
            19 => c == b'.',
            26 => c == b'Z',
            _ => c.is_ascii_digit(),
        })
}

// ---------------------------------------------------------------------------
// The cases.
// ---------------------------------------------------------------------------

const LIMIT: Duration = Duration::from_secs(15);

#[test]
fn count_prints_that_many_json_lines_then_unsubscribes() {
    let daemon = Daemon::start(Scenario::default());
    let addr = daemon.addr.to_string();
    let run = listen(&[&addr, "--count", "5"], LIMIT);
    let counters = daemon.finish();
    assert!(run.status.success(), "{:?}\n{}", run.status, run.stderr);
    assert_eq!(
        run.stderr.lines().next(),
        Some(&*format!("subscribed to {addr}"))
    );
    let js = lines(&run);
    assert_eq!(seqs(&js), [0, 1, 2, 3, 4], "{}", run.stdout);
    let now = unix_ns() as f64;
    for j in &js {
        assert_eq!(j.get("mode").num(), 1.0);
        assert_eq!(j.get("mode_name").str(), "tracker");
        assert_eq!(j.get("reacquired"), &Json::Bool(false));
        assert_eq!(j.get("ahrs_stale"), &Json::Bool(false));
        assert_eq!(j.get("stationary"), &Json::Bool(false));
        assert_eq!(j.get("since_fix_us").num(), 2_000.0);
        let t = j.get("time_unix_ns").num();
        assert!((now - t).abs() < 30e9, "{t}");
        assert!(
            is_iso8601_micros(j.get("time").str()),
            "{:?}",
            j.get("time")
        );
        assert!(j.get("time").str().starts_with("20"));
        assert_eq!(
            j.get("position_m").nums(),
            [Some(1.25), Some(-2.5), Some(0.125)]
        );
        assert_eq!(
            j.get("velocity_mps").nums(),
            [Some(0.5), Some(0.0), Some(-0.25)]
        );
        assert_eq!(
            j.get("attitude_wxyz").nums(),
            [Some(1.0), Some(0.0), Some(0.0), Some(0.0)]
        );
        // f32 sigmas, printed so they read back to the same f32.
        let sigma: Vec<f32> = j
            .get("sigma_m")
            .nums()
            .iter()
            .map(|x| x.unwrap() as f32)
            .collect();
        assert_eq!(sigma, [1e-4f32, 2e-4, 5e-4]);
        let rx = j.get("received_unix_ns").num();
        assert!(rx >= t, "received {rx} before sent {t}");
    }
    assert_eq!(counters.cookies_issued, 1);
    assert_eq!(counters.subscribed, 1);
    assert_eq!(counters.unsubscribed, 1, "listen ends its lease on exit");
}

#[test]
fn a_bad_crc_is_reported_and_exits_1_at_the_end() {
    let daemon = Daemon::start(Scenario {
        corrupt_seq: Some(2),
        ..Scenario::default()
    });
    let addr = daemon.addr.to_string();
    let run = listen(&[&addr, "--count", "5"], LIMIT);
    daemon.finish();
    assert_eq!(run.status.code(), Some(1), "{}", run.stderr);
    // The stream went on to the end condition, without the bad telegram.
    assert_eq!(seqs(&lines(&run)), [0, 1, 3, 4, 5], "{}", run.stdout);
    assert!(
        run.stderr.contains("dropped a datagram from") && run.stderr.contains("CRC mismatch"),
        "{}",
        run.stderr
    );
    assert!(
        run.stderr
            .contains("trackfuse: 1 datagram(s) with a bad CRC arrived"),
        "{}",
        run.stderr
    );
}

#[test]
fn mode_0_prints_null_for_the_infinite_sigma() {
    let daemon = Daemon::start(Scenario {
        mode: Mode::Invalid,
        ..Scenario::default()
    });
    let run = listen(&[&daemon.addr.to_string(), "--count", "3"], LIMIT);
    daemon.finish();
    assert!(run.status.success(), "{}", run.stderr);
    let js = lines(&run);
    assert_eq!(seqs(&js), [0, 1, 2]);
    for j in &js {
        assert_eq!(j.get("mode").num(), 0.0);
        assert_eq!(j.get("mode_name").str(), "invalid");
        assert_eq!(j.get("sigma_m").nums(), [None, None, None]);
        assert_eq!(j.get("since_fix_us"), &Json::Null);
        assert_eq!(
            j.get("position_m").nums(),
            [Some(0.0), Some(0.0), Some(0.0)]
        );
        assert_eq!(
            j.get("attitude_wxyz").nums(),
            [Some(1.0), Some(0.0), Some(0.0), Some(0.0)]
        );
    }
    assert!(run.stdout.contains(r#""sigma_m":[null,null,null]"#));
}

#[test]
fn nobody_answering_exits_1_within_6_s() {
    // A bound socket that never answers (and a port nobody else takes).
    let silent = UdpSocket::bind("127.0.0.1:0").unwrap();
    let addr = silent.local_addr().unwrap().to_string();
    let run = listen(&[&addr], Duration::from_secs(10));
    drop(silent);
    assert_eq!(run.status.code(), Some(1), "{}", run.stderr);
    assert!(run.stdout.is_empty());
    assert!(
        run.elapsed >= Duration::from_millis(4_900) && run.elapsed < Duration::from_secs(6),
        "{:?}",
        run.elapsed
    );
    for part in ["did not answer", "output.allow", "the daemon runs", &addr] {
        assert!(run.stderr.contains(part), "{part:?} in {}", run.stderr);
    }
    assert!(!run.stderr.contains("subscribed to"));
}

#[test]
fn duration_ends_the_stream_and_the_lease_is_renewed() {
    let daemon = Daemon::start(Scenario {
        rate_hz: 50.0,
        ..Scenario::default()
    });
    let addr = daemon.addr.to_string();
    let run = listen(&[&addr, "--duration", "1.0", "--renew-s", "0.2"], LIMIT);
    let counters = daemon.finish();
    assert!(run.status.success(), "{}", run.stderr);
    assert!(
        run.elapsed >= Duration::from_secs(1) && run.elapsed < Duration::from_secs(4),
        "{:?}",
        run.elapsed
    );
    let s = seqs(&lines(&run));
    assert!(
        s.len() >= 25 && s.len() <= 60,
        "{} telegrams at 50 Hz in 1 s",
        s.len()
    );
    assert!(s.windows(2).all(|w| w[1] == w[0] + 1), "{s:?}");
    assert!(counters.renewed >= 3, "{counters:?}");
    assert_eq!(counters.unsubscribed, 1);
}

#[test]
fn a_closed_pipe_is_a_clean_exit() {
    let daemon = Daemon::start(Scenario::default());
    let mut child = spawn_listen(&[&daemon.addr.to_string()]);
    let err = reader(child.stderr.take().unwrap());
    {
        // `listen ADDR | head -n 1`.
        let mut out = BufReader::new(child.stdout.take().unwrap());
        let mut first = String::new();
        out.read_line(&mut first).unwrap();
        assert!(Parser::parse(first.trim_end()).is_ok(), "{first}");
    }
    let (status, _) = wait_bounded(&mut child, LIMIT);
    let counters = daemon.finish();
    let stderr = err.join().unwrap();
    assert!(status.success(), "{status:?}\n{stderr}");
    assert_eq!(counters.unsubscribed, 1);
}

#[test]
fn bad_usage_exits_2() {
    for args in [
        &["no-port-here"][..],
        &["127.0.0.1:99999"],
        &["127.0.0.1:7700", "--duration", "-1"],
        &["127.0.0.1:7700", "--renew-s", "0"],
        &["127.0.0.1:7700", "--count", "many"],
        &["127.0.0.1:7700", "--bind", "nonsense"],
        &["127.0.0.1:7700", "--bind", "[::]:0"],
        &[],
    ] {
        let run = listen(args, LIMIT);
        assert_eq!(run.status.code(), Some(2), "{args:?}: {}", run.stderr);
        assert!(run.elapsed < Duration::from_secs(3), "{args:?}");
        assert!(!run.stderr.is_empty(), "{args:?}");
    }
}
