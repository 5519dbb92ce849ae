//! The AHRS source: a serial device (a pseudo-terminal in tests and in the
//! simulator) read through the tokio reactor.
//!
//! The port is opened with the serialport crate (which sets the line
//! discipline raw, the baud rate and exclusive access), made non-blocking,
//! and registered with the reactor, so a sample costs one wake-up and one
//! `read(2)` on the daemon's thread and never crosses a thread boundary
//! before it is fused.
//!
//! When the device disappears (a read returns 0 bytes or an error: a USB
//! adapter unplugged, a pseudo-terminal closed), the source reports it,
//! waits a second, and tries to open the device path again, once a second,
//! until it is back; the path may point somewhere new by then (a udev or
//! test symlink). Nothing here spins: the waits are timers.

use std::io;
use std::os::fd::{AsRawFd, RawFd};
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::Ordering::Relaxed;
use std::time::Duration;

use nalgebra::Matrix3;
use serialport::{SerialPort, TTYPort};
use tokio::io::unix::AsyncFd;
use tokio::sync::mpsc::Sender;

use crate::service::SourceEvent;
use crate::service::capture::CaptureTap;
use crate::service::clock::HostClock;
use crate::service::ratelimit::RateLimit;
use crate::service::reactor;
use crate::service::source::{SourceLog, suppressed};
use crate::service::status::{Metrics, Status};
use trackfuse_core::clock::{ArrivalStamper, ClockMap};
use trackfuse_core::samples::AhrsSample;
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::ahrs::DeviceTime;
use trackfuse_protocol::device::AhrsDecoder;
use trackfuse_protocol::device::AhrsProtocol;

/// How long to wait before opening a missing device again.
pub const REOPEN_INTERVAL: Duration = Duration::from_secs(1);

/// Settings of the AHRS source.
#[derive(Debug, Clone)]
pub struct AhrsSettings {
    pub path: PathBuf,
    pub baud: u32,
    /// `C_s^b` of the mounting.
    pub c_s_b: Matrix3<f64>,
    /// `ahrs.latency_ms` in ns, subtracted from each sample's host time.
    pub latency_ns: i64,
    pub protocol: AhrsProtocol,
    /// The site's gravity, given back to a device's free acceleration.
    pub gravity: f64,
    /// `[record] raw`: where every read goes as it is.
    pub capture: Option<CaptureTap>,
}

fn open(settings: &AhrsSettings) -> io::Result<AsyncFd<TTYPort>> {
    let path = settings.path.to_string_lossy();
    let port = serialport::new(path.as_ref(), settings.baud)
        .timeout(Duration::ZERO)
        .open_native()
        .map_err(io::Error::from)?;
    // What a device sent while nobody listened is old: start fresh.
    let _ = port.clear(serialport::ClearBuffer::Input);
    let fd = port.as_raw_fd();
    let flags = nix::fcntl::fcntl(fd, nix::fcntl::FcntlArg::F_GETFL)?;
    let flags = nix::fcntl::OFlag::from_bits_truncate(flags) | nix::fcntl::OFlag::O_NONBLOCK;
    nix::fcntl::fcntl(fd, nix::fcntl::FcntlArg::F_SETFL(flags))?;
    reactor::register_readable(port)
}

/// The AHRS task: runs until the daemon stops.
pub async fn run(
    settings: AhrsSettings,
    tx: Sender<SourceEvent>,
    clock: HostClock,
    status: Arc<Status>,
) {
    let mut source = AhrsSource::new(&settings, tx, clock, status);
    let mut open_failures = RateLimit::new(60_000_000_000);
    loop {
        match open(&settings) {
            Ok(port) => {
                tracing::info!("AHRS device {} open", settings.path.display());
                Metrics::add(&source.status.metrics.ahrs_opens, 1);
                source.status.metrics.ahrs_open.store(true, Relaxed);
                if let Some(tap) = &source.capture {
                    tap.open(source.clock.now());
                }
                open_failures = RateLimit::new(60_000_000_000);
                let why = source.read_until_gone(&port).await;
                source.status.metrics.ahrs_open.store(false, Relaxed);
                drop(port);
                source.gone();
                tracing::warn!(
                    "AHRS device {} gone ({why}); reopening every {} s",
                    settings.path.display(),
                    REOPEN_INTERVAL.as_secs()
                );
            }
            Err(e) => {
                // The first failure at once, then once a minute.
                if let Some(n) = open_failures.check(source.clock.now()) {
                    tracing::warn!(
                        "cannot open AHRS device {}: {e}; retrying every {} s{}",
                        settings.path.display(),
                        REOPEN_INTERVAL.as_secs(),
                        suppressed(n)
                    );
                }
            }
        }
        tokio::time::sleep(REOPEN_INTERVAL).await;
    }
}

struct AhrsSource {
    decoder: AhrsDecoder,
    /// Stamps for samples without a device clock (see
    /// [`ArrivalStamper`]), and the samples of the current read waiting
    /// for theirs.
    stamper: ArrivalStamper,
    unstamped: [AhrsSample; UNSTAMPED_MAX],
    clock_map: ClockMap,
    latency_ns: i64,
    capture: Option<CaptureTap>,
    tx: Sender<SourceEvent>,
    clock: HostClock,
    status: Arc<Status>,
    log: SourceLog,
}

impl AhrsSource {
    fn new(
        settings: &AhrsSettings,
        tx: Sender<SourceEvent>,
        clock: HostClock,
        status: Arc<Status>,
    ) -> Self {
        Self {
            decoder: AhrsDecoder::new(settings.protocol, settings.c_s_b, settings.gravity),
            stamper: ArrivalStamper::default(),
            unstamped: [AhrsSample {
                t: Timestamp(0),
                attitude: trackfuse_core::conventions::Euler::default(),
                f_b: nalgebra::Vector3::zeros(),
            }; UNSTAMPED_MAX],
            clock_map: ClockMap::default(),
            latency_ns: settings.latency_ns,
            capture: settings.capture.clone(),
            tx,
            clock,
            status,
            log: SourceLog::new("AHRS"),
        }
    }

    /// Reads until the device goes away; returns why.
    async fn read_until_gone(&mut self, port: &AsyncFd<TTYPort>) -> String {
        let mut buf = [0u8; 4096];
        loop {
            let mut guard = match port.readable().await {
                Ok(g) => g,
                Err(e) => return e.to_string(),
            };
            match guard.try_io(|p| read_fd(p.get_ref().as_raw_fd(), &mut buf)) {
                Ok(Ok(0)) => return "end of file".to_string(),
                Ok(Ok(n)) => {
                    // A short read drained the device: wait for readiness
                    // again instead of paying a read that returns EAGAIN.
                    if n < buf.len() {
                        guard.clear_ready();
                    }
                    self.on_bytes(&buf[..n]);
                }
                Ok(Err(e)) => return e.to_string(),
                Err(_would_block) => continue,
            }
        }
    }

    fn on_bytes(&mut self, bytes: &[u8]) {
        let arrival = self.clock.now();
        if let Some(tap) = &self.capture {
            tap.data(arrival, bytes);
        }
        let Self {
            decoder,
            stamper,
            unstamped,
            clock_map,
            latency_ns,
            tx,
            status,
            log,
            ..
        } = self;
        let latency_ns = *latency_ns;
        let base = Timestamp(arrival.0.saturating_sub(latency_ns));
        let mut mapped = false;
        let mut waiting = 0usize;
        decoder.feed(bytes, |d| match d.time {
            // The device's clock, mapped onto the host's by the
            // offset-and-drift estimate.
            DeviceTime::Clock(device_t) => {
                mapped = true;
                let host = clock_map.map(device_t, arrival);
                let t = Timestamp(host.0.saturating_sub(latency_ns));
                let sample = AhrsSample { t, ..d.sample };
                Metrics::add(&status.metrics.ahrs_samples, 1);
                log.forward(tx, SourceEvent::Ahrs { sample, device_t }, status, arrival);
            }
            // No clock: stamped once the read's samples are counted.
            DeviceTime::Counter(_) | DeviceTime::None => {
                if waiting == UNSTAMPED_MAX {
                    // More than a read can hold of any protocol's frames:
                    // hand on what waits, stamped as one read.
                    forward_stamped(
                        stamper,
                        &unstamped[..waiting],
                        base,
                        tx,
                        status,
                        log,
                        arrival,
                    );
                    waiting = 0;
                }
                unstamped[waiting] = d.sample;
                waiting += 1;
            }
        });
        forward_stamped(
            stamper,
            &unstamped[..waiting],
            base,
            tx,
            status,
            log,
            arrival,
        );
        if mapped {
            let m = &status.metrics;
            m.ahrs_clock_offset_ns.store(clock_map.offset_ns(), Relaxed);
            m.ahrs_clock_drift_ppb
                .store((clock_map.drift_ppm() * 1e3).round() as i64, Relaxed);
            m.ahrs_clock_settled.store(clock_map.is_settled(), Relaxed);
            m.ahrs_clock_mapped.store(true, Relaxed);
        }
        if let AhrsDecoder::Text(d) = decoder {
            log.note_decoder(d.counters(), &status.metrics.ahrs_bad_lines, arrival);
            return;
        }
        let c = decoder.counters();
        if let Some(n) = log.note_errors(c.bad_frames, &status.metrics.ahrs_bad_lines, arrival) {
            tracing::warn!(
                "AHRS: bad {} frames skipped (so far: {} bad, {} without a sample, {} bytes skipped){}",
                decoder.protocol_name(),
                c.bad_frames,
                c.skipped_frames,
                c.skipped_bytes,
                suppressed(n)
            );
        }
    }

    /// The device went away: a partial line is dropped, the fusion task is
    /// told.
    fn gone(&mut self) {
        if let Some(tap) = &self.capture {
            tap.close(self.clock.now());
        }
        self.decoder.reset();
        self.stamper.clear();
        let _ = self.tx.try_send(SourceEvent::AhrsDown);
    }
}

/// The most samples without a device clock one read can give (a 4 KiB
/// read of the smallest frames, WIT-motion's 22-byte bursts, is 187).
const UNSTAMPED_MAX: usize = 256;

/// Stamps the clockless samples of one read and hands them on.
fn forward_stamped(
    stamper: &mut ArrivalStamper,
    samples: &[AhrsSample],
    base: Timestamp,
    tx: &Sender<SourceEvent>,
    status: &Arc<Status>,
    log: &mut SourceLog,
    arrival: Timestamp,
) {
    stamper.stamp(base, samples.len(), |k, t| {
        let sample = AhrsSample { t, ..samples[k] };
        Metrics::add(&status.metrics.ahrs_samples, 1);
        log.forward(
            tx,
            SourceEvent::Ahrs {
                sample,
                device_t: t,
            },
            status,
            arrival,
        );
    });
}

/// One non-blocking `read(2)`.
fn read_fd(fd: RawFd, buf: &mut [u8]) -> io::Result<usize> {
    nix::unistd::read(fd, buf).map_err(io::Error::from)
}
