//! The real daemon under test: its config, the process, the subscriber.

use std::io::{BufRead, BufReader};
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use trackfuse::client::{Received, Subscriber};
use trackfuse::sim::devices::{DeviceOptions, PlayedSample, SimulatedDevices};
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::fused::Mode;

/// Held by each daemon test for its whole run: the tests of one binary
/// then run one at a time. They measure timing against truth, and two
/// daemons with their simulated devices and subscribers on a 2-core
/// machine stall each other's threads by tens of milliseconds.
pub fn exclusive() -> std::sync::MutexGuard<'static, ()> {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    ONE_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner())
}

/// A loopback UDP port that was free a moment ago.
pub fn free_udp_port() -> u16 {
    UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A loopback UDP address for the daemon's `output.listen`.
pub fn loopback_listen() -> SocketAddr {
    SocketAddr::from(([127, 0, 0, 1], free_udp_port()))
}

/// The simulated devices playing `scenario` once, the AHRS behind the link
/// `dir/ahrs`.
pub fn play_once(dir: &Path, scenario: &Scenario) -> SimulatedDevices {
    SimulatedDevices::start(
        scenario.clone(),
        DeviceOptions {
            ahrs_link: Some(dir.join("ahrs")),
            looping: false,
            ..DeviceOptions::default()
        },
    )
    .expect("the simulated devices start")
}

/// A daemon config for `scenario` (site, alignment, fusion from the
/// scenario) reading `devices`, publishing on `listen`; `extra` is
/// appended inside the `[output]` table's position (so it may add keys to
/// `[output]` and then further tables).
pub fn config_for(
    scenario: &Scenario,
    devices: &SimulatedDevices,
    listen: SocketAddr,
    output_extra: &str,
) -> String {
    format!(
        "{}connect = \"{}\"\nprotocol = \"text\"\n\n[ahrs]\ndevice = \"{}\"\n\n[output]\nlisten = \"{}\"\nallow = [\"127.0.0.0/8\"]\n{}\n",
        scenario.config_toml(),
        devices.tracker_addr(),
        devices.ahrs_path().display(),
        listen,
        output_extra
    )
}

/// The daemon process; killed on drop.
pub struct Daemon {
    child: Option<Child>,
    pub listen: SocketAddr,
    stderr: Arc<Mutex<Vec<String>>>,
    pub config_path: PathBuf,
}

impl Daemon {
    /// Writes `config` into `dir/config.toml`, starts `trackfuse run` and
    /// waits (at most 10 s) for its "running" line.
    pub fn start(dir: &Path, config: &str, listen: SocketAddr) -> Daemon {
        Self::start_with_env(dir, config, listen, &[])
    }

    /// As [`Daemon::start`], with extra environment variables.
    pub fn start_with_env(
        dir: &Path,
        config: &str,
        listen: SocketAddr,
        env: &[(&str, &str)],
    ) -> Daemon {
        let config_path = dir.join("config.toml");
        std::fs::write(&config_path, config).unwrap();
        let mut child = Command::new(env!("CARGO_BIN_EXE_trackfuse"))
            .args(["run", "--config"])
            .arg(&config_path)
            .env("TRACKFUSE_LOG", "info")
            .env_remove("JOURNAL_STREAM")
            .envs(env.iter().copied())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .expect("the daemon starts");
        let stderr = Arc::new(Mutex::new(Vec::new()));
        let lines = stderr.clone();
        let pipe = child.stderr.take().unwrap();
        std::thread::spawn(move || {
            for line in BufReader::new(pipe).lines().map_while(Result::ok) {
                lines.lock().unwrap().push(line);
            }
        });
        let d = Daemon {
            child: Some(child),
            listen,
            stderr,
            config_path,
        };
        d.wait_for_log("running", Duration::from_secs(10));
        d
    }

    /// The daemon's process id.
    pub fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// The daemon's log so far.
    pub fn log(&self) -> Vec<String> {
        self.stderr.lock().unwrap().clone()
    }

    /// Waits until a log line contains `needle`; panics with the log after
    /// `timeout`.
    pub fn wait_for_log(&self, needle: &str, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if self.log().iter().any(|l| l.contains(needle)) {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        panic!(
            "no log line with {needle:?} within {timeout:?}:\n{}",
            self.log().join("\n")
        );
    }

    /// Sends SIGTERM and waits for the exit; returns the status and how
    /// long it took.
    pub fn stop(mut self) -> (ExitStatus, Duration) {
        let mut child = self.child.take().unwrap();
        let t0 = Instant::now();
        let _ = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status();
        let deadline = t0 + Duration::from_secs(5);
        loop {
            if let Some(status) = child.try_wait().unwrap() {
                return (status, t0.elapsed());
            }
            if Instant::now() > deadline {
                let _ = child.kill();
                panic!("the daemon did not stop within 5 s of SIGTERM");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Subscribes a new client (5 s to get the first telegram).
    pub fn subscribe(&self) -> Subscriber {
        let mut s = Subscriber::connect(self.listen, None).unwrap();
        s.subscribe(Duration::from_secs(5)).expect("subscribed");
        s
    }
}

impl Drop for Daemon {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Receives telegrams for `duration`.
pub fn collect(sub: &mut Subscriber, duration: Duration) -> Vec<Received> {
    let deadline = Instant::now() + duration;
    let mut out = Vec::new();
    while Instant::now() < deadline {
        if let Some(r) = sub.recv(Duration::from_millis(100)).unwrap() {
            out.push(r);
        }
    }
    out
}

/// The rule every test checks on every telegram: mode 1 and 2 carry a
/// finite pose, a unit quaternion, finite sigma, and a time no older than
/// `max_age` at reception; mode 0 carries the documented invalid values.
pub fn assert_sane(telegrams: &[Received], max_age: Duration) {
    for r in telegrams {
        let t = &r.telegram;
        match t.mode {
            Mode::Invalid => {
                assert_eq!(t.position_m, [0.0; 3], "{t:?}");
                assert_eq!(t.velocity_mps, [0.0; 3], "{t:?}");
                assert_eq!(t.attitude, [1.0, 0.0, 0.0, 0.0], "{t:?}");
                assert!(t.sigma_m.iter().all(|s| s.is_infinite()), "{t:?}");
            }
            _ => {
                assert!(
                    t.position_m.iter().all(|x| x.is_finite() && x.abs() < 1e4),
                    "{t:?}"
                );
                assert!(
                    t.velocity_mps
                        .iter()
                        .all(|x| x.is_finite() && x.abs() < 100.0),
                    "{t:?}"
                );
                assert!(
                    t.sigma_m.iter().all(|x| x.is_finite() && *x >= 0.0),
                    "{t:?}"
                );
                let q = t.attitude;
                let n = q.iter().map(|x| x * x).sum::<f32>().sqrt();
                assert!((n - 1.0).abs() < 1e-4, "{t:?}");
                let age_ns = r.received_unix_ns as i64 - t.time_unix_ns as i64;
                assert!(
                    age_ns < max_age.as_nanos() as i64,
                    "a mode-{} telegram {} ms old at reception: {t:?}",
                    t.mode.code(),
                    age_ns as f64 * 1e-6
                );
            }
        }
    }
}

/// Finds the played AHRS sample a telegram was fused at, by device time:
/// telegram times are the samples' device times mapped onto the host
/// clock along the earliest arrivals, so the smallest `written - device`
/// over the run is the mapping's offset (to a few tens of microseconds).
/// Write times alone would mislead: a simulator thread descheduled for a
/// while writes a burst of samples late, all at nearly the same time.
pub struct SampleIndex {
    played: Vec<PlayedSample>,
    offset_ns: i64,
}

impl SampleIndex {
    pub fn new(played: Vec<PlayedSample>) -> Self {
        let offset_ns = played
            .iter()
            .map(|p| p.written_unix_ns - (p.device_t_s * 1e9).round() as i64)
            .min()
            .unwrap_or(0);
        Self { played, offset_ns }
    }

    /// The sample nearest in device time to a telegram time.
    pub fn at(&self, time_unix_ns: u64) -> Option<PlayedSample> {
        let device_s = (time_unix_ns as i64 - self.offset_ns) as f64 * 1e-9;
        let i = self.played.partition_point(|p| p.device_t_s <= device_s);
        [i.checked_sub(1), Some(i)]
            .into_iter()
            .flatten()
            .filter_map(|j| self.played.get(j))
            .min_by(|a, b| {
                (a.device_t_s - device_s)
                    .abs()
                    .total_cmp(&(b.device_t_s - device_s).abs())
            })
            .copied()
    }

    /// How late the sample behind a telegram was written, ns (the
    /// simulator's own scheduling delay).
    pub fn write_delay_ns(&self, p: &PlayedSample) -> i64 {
        p.written_unix_ns - (p.device_t_s * 1e9).round() as i64 - self.offset_ns
    }
}
