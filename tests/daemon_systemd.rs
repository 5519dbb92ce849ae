//! The real daemon under a fake systemd: a datagram socket bound in a
//! temporary directory as `NOTIFY_SOCKET`, with `WATCHDOG_USEC` set
//! (`docs/operations.md`). READY=1 comes once the UDP port is bound,
//! STATUS= lines follow, WATCHDOG=1 pings keep coming at half the
//! watchdog interval with no sensor at all, SIGHUP reloads (a new rate, a
//! new alignment) without a gap in the stream, a broken config is logged
//! with its line and changes nothing, and SIGTERM sends STOPPING=1.
//!
//! Bounded: each test runs for about 10 s; figures are printed
//! (`--nocapture`).

mod support;

use std::net::{SocketAddr, TcpListener};
use std::os::unix::net::UnixDatagram;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};
use support::daemon::{Daemon, assert_sane, collect, config_for, loopback_listen};
use trackfuse::client::Received;
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::fused::Mode;

/// WATCHDOG_USEC given to the daemon: pings are due every 200 ms.
const WATCHDOG_USEC: u64 = 400_000;

/// A fake service manager: every datagram on the socket, with its arrival.
struct Manager {
    path: PathBuf,
    received: Arc<Mutex<Vec<(Instant, String)>>>,
}

impl Manager {
    fn bind(dir: &Path) -> Manager {
        let path = dir.join("notify.sock");
        let socket = UnixDatagram::bind(&path).unwrap();
        let received = Arc::new(Mutex::new(Vec::new()));
        let sink = received.clone();
        std::thread::spawn(move || {
            let mut buf = [0u8; 4096];
            while let Ok(n) = socket.recv(&mut buf) {
                let text = String::from_utf8_lossy(&buf[..n]).into_owned();
                sink.lock().unwrap().push((Instant::now(), text));
            }
        });
        Manager { path, received }
    }

    fn env(&self) -> [(&'static str, String); 2] {
        [
            ("NOTIFY_SOCKET", self.path.to_str().unwrap().to_string()),
            ("WATCHDOG_USEC", WATCHDOG_USEC.to_string()),
        ]
    }

    fn messages(&self) -> Vec<(Instant, String)> {
        self.received.lock().unwrap().clone()
    }

    /// Waits for a datagram with a line `line` (exactly, or as a prefix
    /// when it ends with `=`) after the first `skip` datagrams; returns
    /// its index and arrival.
    fn wait_for(&self, line: &str, skip: usize, timeout: Duration) -> (usize, Instant) {
        let deadline = Instant::now() + timeout;
        loop {
            let m = self.messages();
            let hit = m.iter().enumerate().skip(skip).find(|(_, (_, text))| {
                text.lines().any(|l| {
                    if line.ends_with('=') {
                        l.starts_with(line)
                    } else {
                        l == line
                    }
                })
            });
            if let Some((i, (t, _))) = hit {
                return (i, *t);
            }
            assert!(
                Instant::now() < deadline,
                "no {line:?} from the daemon within {timeout:?}; got {m:?}"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

fn start(dir: &Path, config: &str, listen: SocketAddr, manager: &Manager) -> Daemon {
    let env = manager.env();
    let env: Vec<(&str, &str)> = env.iter().map(|(k, v)| (*k, v.as_str())).collect();
    Daemon::start_with_env(dir, config, listen, &env)
}

fn hangup(daemon: &Daemon) {
    let status = Command::new("kill")
        .args(["-HUP", &daemon.pid().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
}

/// Waits for the `n`-th log line containing `needle` (1-based).
fn wait_for_nth_log(daemon: &Daemon, needle: &str, n: usize, timeout: Duration) -> String {
    let deadline = Instant::now() + timeout;
    loop {
        let log = daemon.log();
        if let Some(l) = log.iter().filter(|l| l.contains(needle)).nth(n - 1) {
            return l.clone();
        }
        assert!(
            Instant::now() < deadline,
            "no log line {n} with {needle:?} within {timeout:?}:\n{}",
            log.join("\n")
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn assert_contiguous(what: &str, telegrams: &[Received]) {
    let gaps: Vec<(u32, u32)> = telegrams
        .windows(2)
        .map(|w| (w[0].telegram.sequence, w[1].telegram.sequence))
        .filter(|(a, b)| a.wrapping_add(1) != *b)
        .collect();
    assert!(gaps.is_empty(), "{what}: sequence gaps {gaps:?}");
}

fn rate_hz(telegrams: &[Received]) -> f64 {
    let (first, last) = (&telegrams[0], &telegrams[telegrams.len() - 1]);
    let span = last
        .telegram
        .time_unix_ns
        .abs_diff(first.telegram.time_unix_ns) as f64
        * 1e-9;
    (telegrams.len() - 1) as f64 / span
}

fn max_reception_gap_ms(telegrams: &[Received]) -> f64 {
    telegrams
        .windows(2)
        .map(|w| (w[1].received_at - w[0].received_at).as_secs_f64() * 1e3)
        .fold(0.0, f64::max)
}

/// A config for no sensor at all: the AHRS device does not exist and
/// nobody listens on the tracker's port.
fn absent_config(dir: &Path, listen: SocketAddr, rate_hz: &str) -> String {
    let closed = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    format!(
        "[site]\nlatitude_deg = 39.1\n\n[alignment]\nc_g_n = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n\n\
         [tracker]\nconnect = \"{closed}\"\n\n[ahrs]\ndevice = \"{}\"\n\n\
         [output]\nlisten = \"{listen}\"\nallow = [\"127.0.0.0/8\"]\nrate_hz = {rate_hz}\n",
        dir.join("no-such-tty").display()
    )
}

/// The `WATCHDOG=1` messages from the `from`th on, received at `after`
/// or later: their times.
fn watchdog_pings(manager: &Manager, from: usize, after: Instant) -> Vec<Instant> {
    manager
        .messages()
        .into_iter()
        .skip(from)
        .filter(|(_, m)| m == "WATCHDOG=1\n")
        .map(|(t, _)| t)
        .filter(|t| *t >= after)
        .collect()
}

#[test]
fn without_sensors_it_notifies_pings_the_watchdog_and_reloads_the_rate() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("systemd-absent");
    let manager = Manager::bind(&dir);
    let listen = loopback_listen();
    let config = absent_config(&dir, listen, "20.0");
    let daemon = start(&dir, &config, listen, &manager);

    // READY=1, then at once a subscription: the port is bound.
    let (ready_i, ready_at) = manager.wait_for("READY=1", 0, Duration::from_secs(5));
    let mut sub = daemon.subscribe();
    let before = collect(&mut sub, Duration::from_millis(2500));
    assert_sane(&before, Duration::from_millis(500));
    assert!(before.iter().all(|r| r.telegram.mode == Mode::Invalid));
    let rate_before = rate_hz(&before);
    println!(
        "no sensors: READY=1, then {} mode-0 telegrams at {rate_before:.1} Hz",
        before.len()
    );
    assert!((18.0..22.0).contains(&rate_before), "{rate_before} Hz");

    // STATUS= lines, the status line shortened.
    let (_, _) = manager.wait_for("STATUS=mode=", ready_i + 1, Duration::from_secs(3));

    // The watchdog, fed by the fusion loop with nothing to fuse.
    let pings = watchdog_pings(&manager, ready_i, ready_at);
    let intervals: Vec<f64> = pings
        .windows(2)
        .map(|w| (w[1] - w[0]).as_secs_f64() * 1e3)
        .collect();
    let mut sorted = intervals.clone();
    sorted.sort_by(f64::total_cmp);
    assert!(
        sorted.len() >= 8,
        "{} pings in 2.5 s: {intervals:?}",
        pings.len()
    );
    let (min, median, max) = (
        sorted[0],
        sorted[sorted.len() / 2],
        sorted[sorted.len() - 1],
    );
    println!(
        "watchdog (WATCHDOG_USEC {} ms): {} pings, interval min {min:.0} median {median:.0} max {max:.0} ms",
        WATCHDOG_USEC / 1000,
        pings.len()
    );
    // At most every WATCHDOG_USEC/2 (a millisecond of timer rounding
    // allowed), and far within WATCHDOG_USEC. Measured at reception: a
    // ping this test's thread took late (a VM stall) makes the next
    // interval look short, so a short one counts together with a long one
    // before it.
    assert!(
        intervals.iter().enumerate().all(|(i, &d)| d >= 199.0
            || (i > 0 && intervals[i - 1] > 250.0 && intervals[i - 1] + d >= 2.0 * 199.0)),
        "{intervals:?} (min {min:.0} ms)"
    );
    assert!((199.0..260.0).contains(&median), "{intervals:?}");
    assert!(max < 350.0, "{intervals:?}");

    // A broken config: every error logged with its line, nothing changes.
    let broken = config.replace("rate_hz = 20.0", "rate_hz = -5.0");
    let line = broken.lines().position(|l| l == "rate_hz = -5.0").unwrap() + 1;
    std::fs::write(&daemon.config_path, &broken).unwrap();
    let skip = manager.messages().len();
    hangup(&daemon);
    let refused = wait_for_nth_log(&daemon, "not reloaded", 1, Duration::from_secs(3));
    let (reloading_i, _) = manager.wait_for("RELOADING=1", skip, Duration::from_secs(2));
    manager.wait_for("READY=1", reloading_i, Duration::from_secs(2));
    let error = daemon
        .log()
        .into_iter()
        .find(|l| l.contains("reload:") && l.contains("output.rate_hz"))
        .unwrap_or_else(|| panic!("no reload error in:\n{}", daemon.log().join("\n")));
    println!("broken config: {error}\n  {refused}");
    assert!(error.contains(&format!("config.toml:{line}:")), "{error}");
    let kept = collect(&mut sub, Duration::from_millis(1500));
    let rate_kept = rate_hz(&kept);
    assert!(
        (18.0..22.0).contains(&rate_kept),
        "{rate_kept} Hz after a broken reload"
    );

    // A valid change of output.rate_hz: the stream speeds up (the timer of
    // the fusion task and the publisher's schedule both follow).
    std::fs::write(
        &daemon.config_path,
        config.replace("rate_hz = 20.0", "rate_hz = 50.0"),
    )
    .unwrap();
    hangup(&daemon);
    let reloaded = wait_for_nth_log(&daemon, "SIGHUP: reloaded", 1, Duration::from_secs(3));
    assert!(reloaded.contains("output.rate_hz"), "{reloaded}");
    let _settle = collect(&mut sub, Duration::from_millis(200));
    let after = collect(&mut sub, Duration::from_millis(2000));
    let rate_after = rate_hz(&after);
    println!("reload of output.rate_hz 20 -> 50: {rate_after:.1} Hz; {reloaded}");
    assert!((47.0..53.0).contains(&rate_after), "{rate_after} Hz");
    let all: Vec<Received> = before
        .iter()
        .chain(&kept)
        .chain(&_settle)
        .chain(&after)
        .cloned()
        .collect();
    assert_contiguous("one subscriber across two reloads", &all);

    let skip = manager.messages().len();
    let (status, took) = daemon.stop();
    manager.wait_for("STOPPING=1", skip, Duration::from_secs(1));
    println!(
        "SIGTERM: {status:?} after {:.1} ms, STOPPING=1 sent",
        took.as_secs_f64() * 1e3
    );
    assert!(status.success(), "{status:?}");
    assert!(took < Duration::from_secs(1), "{took:?}");
}

/// The rotation between two telegram attitudes, `q_b q_a^-1` (C_b^n
/// turned on the left, as a change of C_g^n turns it).
fn turn(a: &Received, b: &Received) -> UnitQuaternion<f64> {
    let q = |r: &Received| {
        let [w, x, y, z] = r.telegram.attitude.map(f64::from);
        UnitQuaternion::from_quaternion(Quaternion::new(w, x, y, z))
    };
    q(b) * q(a).inverse()
}

/// The config line of the alignment `c`.
fn c_g_n_line(c: &Matrix3<f64>) -> String {
    let row = |i: usize| format!("[{:?}, {:?}, {:?}]", c[(i, 0)], c[(i, 1)], c[(i, 2)]);
    format!("c_g_n = [{}, {}, {}]", row(0), row(1), row(2))
}

/// The distance between each two successive telegrams' positions, mm.
fn position_steps_mm(telegrams: &[Received]) -> Vec<f64> {
    telegrams
        .windows(2)
        .map(|w| {
            let (a, b) = (w[0].telegram.position_m, w[1].telegram.position_m);
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt() * 1e3
        })
        .collect()
}

#[test]
fn a_reloaded_alignment_turns_the_attitude_and_keeps_the_stream() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("systemd-align");
    // The visible scenario with the vehicle at rest for the first 8 s:
    // any turn of the attitude then comes from the reload alone.
    let mut scenario = Scenario::by_name("visible", 7).unwrap();
    scenario.duration_s = 12.0;
    scenario.trajectory.speed.changes[0].0 = 8.0;
    let devices = support::daemon::play_once(&dir, &scenario);
    let listen = loopback_listen();
    let config = config_for(&scenario, &devices, listen, "rate_hz = 100.0");
    let manager = Manager::bind(&dir);
    let daemon = start(&dir, &config, listen, &manager);
    manager.wait_for("READY=1", 0, Duration::from_secs(5));
    let mut sub = daemon.subscribe();
    // Until the clock mapping and the filter have settled in mode 1.
    let mut before = collect(&mut sub, Duration::from_millis(1500));
    assert!(
        before
            .last()
            .is_some_and(|r| r.telegram.mode == Mode::Tracker)
    );

    // C_g^n turned by 2 degrees about n's vertical.
    let angle = 2.0f64.to_radians();
    let r = Rotation3::from_axis_angle(&Vector3::z_axis(), angle).into_inner();
    let old_line = config
        .lines()
        .find(|l| l.starts_with("c_g_n = "))
        .unwrap()
        .to_string();
    let new_line = c_g_n_line(&(r * scenario.c_g_n));
    std::fs::write(&daemon.config_path, config.replace(&old_line, &new_line)).unwrap();
    hangup(&daemon);
    let after = collect(&mut sub, Duration::from_millis(1500));
    let reloaded = wait_for_nth_log(&daemon, "SIGHUP: reloaded", 1, Duration::from_secs(1));
    println!("{reloaded}");
    assert!(
        reloaded.contains("alignment (C_g^n turned by 2.0000 deg)"),
        "{reloaded}"
    );

    before.extend(after);
    let all = before;
    assert_sane(&all, Duration::from_millis(500));
    // From the first mode-1 telegram on, no mode drop, no sequence gap, no
    // silence across the reload.
    let first = all
        .iter()
        .position(|r| r.telegram.mode == Mode::Tracker)
        .unwrap();
    let window = &all[first..];
    let modes: Vec<u8> = window.iter().map(|r| r.telegram.mode.code()).collect();
    // Mode 1 throughout; a mode 2 of a few telegrams only where the
    // simulated tracker's thread woke late (this VM delays a sleeping
    // thread by up to tens of ms now and then, past the 50 ms timeout),
    // never mode 0 and never for longer.
    let longest_2 = modes.split(|&m| m != 2).map(<[u8]>::len).max().unwrap_or(0);
    assert!(
        modes.iter().all(|&m| m == 1 || m == 2) && longest_2 <= 3,
        "mode changed across the reload: {modes:?}"
    );
    assert_contiguous("across the reload", window);
    let gap = max_reception_gap_ms(window);
    let gap_at = window
        .windows(2)
        .position(|w| (w[1].received_at - w[0].received_at).as_secs_f64() * 1e3 >= gap)
        .unwrap();
    assert!(gap < 150.0, "{gap} ms without a telegram");

    // Exactly one step turns the attitude, by the reload's rotation.
    let q_r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), angle);
    let steps: Vec<f64> = window
        .windows(2)
        .map(|w| turn(&w[0], &w[1]).angle().to_degrees())
        .collect();
    let k = (0..steps.len())
        .max_by(|&a, &b| steps[a].total_cmp(&steps[b]))
        .unwrap();
    let jump = turn(&window[k], &window[k + 1]);
    // The reload itself never costs the mode.
    let around = &modes[k.saturating_sub(3)..(k + 5).min(modes.len())];
    assert!(
        around.iter().all(|&m| m == 1),
        "mode around the reload (step {k}): {around:?}"
    );
    let off = jump.angle_to(&q_r).to_degrees();
    let others = steps
        .iter()
        .enumerate()
        .filter(|&(i, _)| i != k)
        .map(|(_, s)| *s)
        .fold(0.0, f64::max);
    // The reflector stays where the tracker sees it: the lever arm turned
    // with the alignment would have moved it by |(R - I) lever| (about
    // 10 mm here) had the engine not re-anchored its position.
    let step_mm = position_steps_mm(window);
    let max_step_mm = step_mm.iter().copied().fold(0.0, f64::max);
    println!(
        "alignment reload over {} mode-1 telegrams: attitude turned by {:.4} deg at one step ({off:.4} deg from the 2 deg turn; other steps at most {others:.4} deg); position step at the reload {:.3} mm, largest {max_step_mm:.3} mm; longest silence {gap:.1} ms (at telegram {gap_at}, the reload at {k})",
        window.len(),
        steps[k],
        step_mm[k]
    );
    assert!(
        off < 0.02,
        "the attitude turned by {jump:?}, not by 2 deg about z"
    );
    assert!(others < 0.05, "other steps turn up to {others} deg");
    assert!(max_step_mm < 1.0, "the position jumped by {max_step_mm} mm");
    let (status, took) = daemon.stop();
    assert!(
        status.success() && took < Duration::from_secs(1),
        "{status:?} {took:?}"
    );
}
