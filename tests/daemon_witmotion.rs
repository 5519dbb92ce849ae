//! The daemon reading a WIT-motion AHRS (11-byte packets, no device time)
//! over a real pseudo-terminal, the tracker simulated over TCP: telegrams
//! judged against the simulator's truth.

mod support;

use std::io::Write as _;
use std::time::{SystemTime, UNIX_EPOCH};

use serialport::SerialPort as _;
use std::os::fd::AsRawFd as _;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};
use trackfuse::sim::devices::PlayedSample;

use nalgebra::{Matrix3, UnitQuaternion};
use support::daemon::{Daemon, assert_sane, collect, config_for, loopback_listen, play_once};
use trackfuse::sim::scenario::Scenario;
use trackfuse_core::conventions::rotation_angle_between;
use trackfuse_core::fused::Mode;
use trackfuse_protocol::witmotion::WitAdapter;

#[test]
fn a_witmotion_ahrs_is_fused_end_to_end() {
    let _one_at_a_time = support::daemon::exclusive();
    let dir = support::scratch("witmotion");
    let mut scenario = Scenario::by_name("visible", 21).unwrap();
    scenario.duration_s = 8.0;
    // The simulated devices serve the tracker; their text AHRS goes unread.
    let devices = play_once(&dir, &scenario);
    let start = Instant::now();
    let (mut master, slave) = serialport::TTYPort::pair().unwrap();
    // Not inherited by the daemon: its own open of the slave is the one
    // that counts.
    for fd in [master.as_raw_fd(), slave.as_raw_fd()] {
        nix::fcntl::fcntl(
            fd,
            nix::fcntl::FcntlArg::F_SETFD(nix::fcntl::FdFlag::FD_CLOEXEC),
        )
        .unwrap();
    }
    let slave_path = slave.name().unwrap();
    // The WIT device: acceleration, angles and quaternion per sample, at
    // the simulation's times (the same clock as the tracker's).
    let stop = Arc::new(AtomicBool::new(false));
    let writer = {
        let stop = stop.clone();
        let ahrs = devices.simulation().ahrs.clone();
        std::thread::spawn(move || {
            let adapter = WitAdapter::new(Matrix3::identity());
            let mut buf = [0u8; 33];
            let mut played = Vec::with_capacity(ahrs.len());
            for (index, a) in ahrs.iter().enumerate() {
                if stop.load(Ordering::Relaxed) {
                    break;
                }
                // (Jitter can put the first sample a little before 0.)
                let due = start + Duration::from_nanos(a.t.0.max(0) as u64);
                if let Some(wait) = due.checked_duration_since(Instant::now()) {
                    std::thread::sleep(wait);
                }
                let n = adapter.encode(a, true, &mut buf);
                let _ = master.write_all(&buf[..n]);
                played.push(PlayedSample {
                    index,
                    device_t_s: a.t.as_secs_f64(),
                    written_unix_ns: SystemTime::now()
                        .duration_since(UNIX_EPOCH)
                        .unwrap()
                        .as_nanos() as i64,
                });
            }
            played
        })
    };

    let listen = loopback_listen();
    let config = config_for(&scenario, &devices, listen, "rate_hz = 1000.0").replace(
        &format!("device = \"{}\"", devices.ahrs_path().display()),
        &format!("device = \"{slave_path}\"\nprotocol = \"witmotion\""),
    );
    assert!(config.contains("witmotion"));
    let daemon = Daemon::start(&dir, &config, listen);

    let mut sub = daemon.subscribe();
    let telegrams = collect(&mut sub, Duration::from_secs(4));
    stop.store(true, Ordering::Relaxed);
    let played = writer.join().unwrap();
    drop(slave);
    assert_sane(&telegrams, Duration::from_millis(500));

    // Each mode-1 telegram against the truth of the sample it was fused
    // at (found by time among the samples this test wrote).
    let sim = devices.simulation();
    let c_g_n = scenario.c_g_n;
    let mut position_errors = Vec::new();
    let mut attitude_errors = Vec::new();
    let index = support::daemon::SampleIndex::new(played);
    for r in telegrams
        .iter()
        .filter(|r| r.telegram.mode == Mode::Tracker && !r.telegram.flags.ahrs_stale)
    {
        let Some(p) = index.at(r.telegram.time_unix_ns) else {
            continue;
        };
        let truth = devices.truth_at_device_time(p.device_t_s).unwrap();
        let position = nalgebra::Vector3::from(r.telegram.position_m);
        let e = (position - truth.reflector_n).norm();
        position_errors.push(e);
        let [w, x, y, z] = r.telegram.attitude.map(f64::from);
        let c_b_n = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z))
            .to_rotation_matrix()
            .into_inner();
        // The attitude the WIT device reported at that sample, in n.
        let sent = c_g_n * sim.ahrs[p.index].attitude.c_b_g();
        attitude_errors.push(rotation_angle_between(&c_b_n, &sent).to_degrees());
    }
    let n = position_errors.len();
    assert!(n > 200, "{n} mode-1 telegrams");
    let median = support::median(position_errors.clone());
    let attitude = support::percentile(attitude_errors.clone(), 0.95);
    println!(
        "witmotion over a pty: {n} mode-1 telegrams, position error median {:.1} um, 95th {:.1} um; attitude vs what the device sent 95th {attitude:.4} deg",
        median * 1e6,
        support::percentile(position_errors.clone(), 0.95) * 1e6
    );
    // Stamped on arrival (the protocol has no time): a few tens of us of
    // arrival jitter at 1.5 m/s, plus the tracker's 85 um noise.
    assert!(median < 0.5e-3, "median {median}");
    // No valid pose far off: samples read in one chunk share their arrival
    // time, which once bent the force interpolation into metres of error.
    let p95 = support::percentile(position_errors.clone(), 0.95);
    assert!(p95 < 1e-3, "95th {p95}");
    // Quantisation (0.002 deg for the quaternion) plus the filter's tilt
    // correction (the simulated AHRS wanders by 0.03 deg).
    assert!(attitude < 0.1, "attitude {attitude} deg");
    let (status, _) = daemon.stop();
    assert!(status.success());
}
