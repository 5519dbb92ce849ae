//! The systemd service-manager protocol (sd_notify(3)): READY, STATUS,
//! RELOADING, STOPPING and the watchdog pings (`docs/operations.md`).
//!
//! Everything is a no-op when `NOTIFY_SOCKET` is unset (a terminal, a
//! test). The messages are formatted by the `sd-notify` crate's
//! [`NotifyState`]; the socket is our own, because the crate's `notify`
//! opens a new blocking socket and re-reads the environment at every
//! call. Ours is opened once at start, connected and non-blocking, so a
//! ping from the fusion task is one `send(2)` of a constant buffer that
//! never waits: when the service manager does not drain its queue the
//! message is dropped (and counted), which is what a datagram would suffer
//! anyway.
//!
//! The watchdog interval comes from `WATCHDOG_USEC` (and `WATCHDOG_PID`,
//! when set, must be this process) through `sd_notify::watchdog_enabled`;
//! the daemon pings at most every half of it ([`Watchdog::feed`]), from
//! the fusion loop, so the pings prove that the loop which produces the
//! telegrams still turns. A missing sensor does not stop them: the fusion
//! task's timer keeps the loop turning (and the stream going) without
//! input.

use std::io;
use std::os::unix::net::UnixDatagram;
use std::sync::atomic::{AtomicU64, Ordering::Relaxed};
use std::time::Duration;

use sd_notify::NotifyState;

use trackfuse_core::time::Timestamp;

/// Environment variable naming the service manager's socket.
pub const NOTIFY_SOCKET: &str = "NOTIFY_SOCKET";

/// Longest STATUS= text sent (`systemctl status` shows one line; the
/// datagram stays far below any socket limit).
pub const STATUS_MAX: usize = 200;

/// The connection to the service manager, shared by the tasks.
#[derive(Debug)]
pub struct Notifier {
    socket: Option<UnixDatagram>,
    watchdog_usec: Option<Duration>,
    /// `WATCHDOG=1\n`, formatted once.
    ping: Vec<u8>,
    /// Messages the socket would not take (queue full) or refused.
    failed: AtomicU64,
}

impl Notifier {
    /// The notifier the environment asks for: connected to
    /// `NOTIFY_SOCKET` (a path, or `@name` in the abstract namespace),
    /// with the watchdog of `WATCHDOG_USEC`. A socket that cannot be
    /// opened is an error, for the caller to log (under `Type=notify` the
    /// start then times out, and the log says why).
    pub fn from_env() -> io::Result<Self> {
        let Some(path) = std::env::var_os(NOTIFY_SOCKET) else {
            return Ok(Self::disabled());
        };
        let socket = connect(&path).map_err(|e| {
            io::Error::new(
                e.kind(),
                format!(
                    "cannot connect to {NOTIFY_SOCKET}={}: {e}",
                    path.to_string_lossy()
                ),
            )
        })?;
        Ok(Self {
            socket: Some(socket),
            watchdog_usec: sd_notify::watchdog_enabled().filter(|d| !d.is_zero()),
            ..Self::disabled()
        })
    }

    /// A notifier that sends nothing.
    pub fn disabled() -> Self {
        Self {
            socket: None,
            watchdog_usec: None,
            ping: format!("{}\n", NotifyState::Watchdog).into_bytes(),
            failed: AtomicU64::new(0),
        }
    }

    /// Whether messages go anywhere.
    pub fn is_enabled(&self) -> bool {
        self.socket.is_some()
    }

    /// `WATCHDOG_USEC`, when the service manager wants pings.
    pub fn watchdog_usec(&self) -> Option<Duration> {
        self.watchdog_usec.filter(|_| self.is_enabled())
    }

    /// Messages that could not be sent so far (the tests' view; the
    /// daemon logs each failure).
    #[cfg(test)]
    pub fn failed(&self) -> u64 {
        self.failed.load(Relaxed)
    }

    /// READY=1 (after start-up, and after a reload), with the status text.
    pub fn ready(&self, status: &str) {
        self.send_states(&[NotifyState::Ready, NotifyState::Status(&clean(status))]);
    }

    /// RELOADING=1 with the monotonic time systemd 253 and later ask for
    /// (older ones ignore it); READY=1 must follow.
    pub fn reloading(&self) {
        match NotifyState::monotonic_usec_now() {
            Ok(t) => self.send_states(&[NotifyState::Reloading, t]),
            Err(_) => self.send_states(&[NotifyState::Reloading]),
        }
    }

    /// STOPPING=1.
    pub fn stopping(&self) {
        self.send_states(&[NotifyState::Stopping, NotifyState::Status("stopping")]);
    }

    /// STATUS=, one line of at most [`STATUS_MAX`] bytes.
    pub fn status(&self, line: &str) {
        self.send_states(&[NotifyState::Status(&clean(line))]);
    }

    /// WATCHDOG=1: one non-blocking send of a constant buffer (no
    /// allocation: this runs on the fusion task).
    pub fn ping_watchdog(&self) {
        self.send(&self.ping);
    }

    fn send_states(&self, states: &[NotifyState]) {
        if !self.is_enabled() {
            return;
        }
        let mut msg = String::new();
        for s in states {
            msg.push_str(&s.to_string());
            msg.push('\n');
        }
        self.send(msg.as_bytes());
    }

    fn send(&self, bytes: &[u8]) {
        if let Some(socket) = &self.socket
            && socket.send(bytes).is_err()
        {
            self.failed.fetch_add(1, Relaxed);
        }
    }
}

/// A connected, non-blocking datagram socket to the service manager.
fn connect(path: &std::ffi::OsStr) -> io::Result<UnixDatagram> {
    use std::os::unix::ffi::OsStrExt as _;
    let socket = UnixDatagram::unbound()?;
    match path.as_bytes() {
        [b'@', name @ ..] => {
            use std::os::linux::net::SocketAddrExt as _;
            let addr = std::os::unix::net::SocketAddr::from_abstract_name(name)?;
            socket.connect_addr(&addr)?;
        }
        _ => socket.connect(path)?,
    }
    socket.set_nonblocking(true)?;
    Ok(socket)
}

/// One line (a newline would start a new assignment), at most
/// [`STATUS_MAX`] bytes, cut at a character boundary.
fn clean(line: &str) -> String {
    let mut s: String = line
        .chars()
        .map(|c| if c.is_control() { ' ' } else { c })
        .collect();
    if s.len() > STATUS_MAX {
        let mut end = STATUS_MAX;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        s.truncate(end);
    }
    s
}

/// The fusion task's side of the watchdog: pings at most every half of
/// `WATCHDOG_USEC`, whenever the loop turns.
#[derive(Debug)]
pub struct Watchdog {
    notifier: std::sync::Arc<Notifier>,
    /// Half of `WATCHDOG_USEC`, ns; `None`: no watchdog, never pings.
    interval_ns: Option<i64>,
    last: Option<Timestamp>,
}

impl Watchdog {
    pub fn new(notifier: std::sync::Arc<Notifier>) -> Self {
        let interval_ns = notifier
            .watchdog_usec()
            .map(|d| (d.as_nanos() / 2).max(1) as i64);
        Self {
            notifier,
            interval_ns,
            last: None,
        }
    }

    /// A watchdog that never pings.
    pub fn disabled() -> Self {
        Self::new(std::sync::Arc::new(Notifier::disabled()))
    }

    /// How often the loop must at least wake for the pings to keep
    /// within `WATCHDOG_USEC` (a quarter of it: a ping is due half of it
    /// after the last, and a wake-up may come just before that).
    pub fn wake_interval(&self) -> Option<Duration> {
        self.interval_ns
            .map(|i| Duration::from_nanos((i / 2).max(1) as u64))
    }

    /// Called at every turn of the fusion loop: pings when half of
    /// `WATCHDOG_USEC` has passed since the last ping.
    pub fn feed(&mut self, now: Timestamp) {
        let Some(interval) = self.interval_ns else {
            return;
        };
        if self
            .last
            .is_none_or(|l| now.0.saturating_sub(l.0) >= interval)
        {
            self.last = Some(now);
            self.notifier.ping_watchdog();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    fn pair(dir: &std::path::Path) -> (UnixDatagram, Notifier) {
        let path = dir.join("notify");
        let server = UnixDatagram::bind(&path).unwrap();
        let notifier = Notifier {
            socket: Some(connect(path.as_os_str()).unwrap()),
            watchdog_usec: Some(Duration::from_millis(100)),
            ..Notifier::disabled()
        };
        (server, notifier)
    }

    fn recv(server: &UnixDatagram) -> String {
        server
            .set_read_timeout(Some(Duration::from_secs(1)))
            .unwrap();
        let mut buf = [0u8; 512];
        let n = server.recv(&mut buf).unwrap();
        String::from_utf8(buf[..n].to_vec()).unwrap()
    }

    fn scratch(name: &str) -> std::path::PathBuf {
        let dir =
            std::env::temp_dir().join(format!("trackfuse-notify-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn messages_are_sd_notify_assignments() {
        let dir = scratch("messages");
        let (server, n) = pair(&dir);
        n.ready("mode=tracker\nx=1");
        assert_eq!(recv(&server), "READY=1\nSTATUS=mode=tracker x=1\n");
        n.reloading();
        let m = recv(&server);
        assert!(m.starts_with("RELOADING=1\nMONOTONIC_USEC="), "{m}");
        n.stopping();
        assert_eq!(recv(&server), "STOPPING=1\nSTATUS=stopping\n");
        n.status(&"é".repeat(150));
        let m = recv(&server);
        assert!(m.len() <= "STATUS=\n".len() + STATUS_MAX, "{}", m.len());
        assert!(m.ends_with("é\n"));
        n.ping_watchdog();
        assert_eq!(recv(&server), "WATCHDOG=1\n");
        assert_eq!(n.failed(), 0);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn the_watchdog_pings_at_most_every_half_interval() {
        let dir = scratch("watchdog");
        let (server, n) = pair(&dir);
        server.set_nonblocking(true).unwrap();
        let mut w = Watchdog::new(Arc::new(n));
        assert_eq!(w.wake_interval(), Some(Duration::from_millis(25)));
        let ms = 1_000_000;
        let mut pings = Vec::new();
        let mut buf = [0u8; 64];
        for t in (0..=200).map(|i| Timestamp(i * ms)) {
            w.feed(t);
            if server.recv(&mut buf).is_ok() {
                pings.push(t.0 / ms);
            }
        }
        assert_eq!(pings, vec![0, 50, 100, 150, 200]);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn without_notify_socket_nothing_is_sent() {
        let n = Notifier::disabled();
        assert!(!n.is_enabled());
        assert_eq!(n.watchdog_usec(), None);
        n.ready("x");
        n.ping_watchdog();
        assert_eq!(n.failed(), 0);
        let mut w = Watchdog::disabled();
        assert_eq!(w.wake_interval(), None);
        w.feed(Timestamp(0));
    }

    #[test]
    fn a_full_queue_drops_instead_of_blocking() {
        let dir = scratch("full");
        let (_server, n) = pair(&dir);
        let t0 = std::time::Instant::now();
        for _ in 0..100_000 {
            n.ping_watchdog();
            if n.failed() > 0 {
                break;
            }
        }
        assert!(n.failed() > 0, "the receiver's queue never filled");
        assert!(t0.elapsed() < Duration::from_secs(2));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
