//! Serving the exposition: HTTP/1.1 on a Unix stream socket and
//! optionally TCP, one request per connection. Binding (a stale socket
//! file replaced, its mode set without following a symlink), the accept
//! loop with the rate window's tick, the connection slots (at most
//! [`MAX_CONNECTIONS`], the oldest closed to make room), the request head
//! (at most [`MAX_REQUEST`] bytes within [`READ_TIMEOUT`]) and the
//! response.

use std::io;
use std::os::unix::fs::{FileTypeExt as _, MetadataExt as _};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt as _, AsyncWrite, AsyncWriteExt as _};
use tokio::net::{TcpListener, TcpStream, UnixListener, UnixStream};
use tokio::sync::oneshot;
use tokio::task::JoinHandle;

use super::exposition::CONTENT_TYPE;
use super::metrics::{Health, RATE_WINDOW};
use crate::config::HealthConfig;
use crate::service::clock::HostClock;
use crate::service::ratelimit::RateLimit;
use crate::service::status::Status;

/// Longest request head (request line and headers) read; a longer one is
/// answered 431.
pub const MAX_REQUEST: usize = 4096;

/// A client has this long to send its request head (else 408) and again
/// to take the response.
pub const READ_TIMEOUT: Duration = Duration::from_secs(2);

/// Bytes read and discarded after a response, at most (see
/// `serve_connection`).
const MAX_DRAIN: usize = 64 * 1024;

/// Connections served at once; a new one beyond closes the oldest.
pub const MAX_CONNECTIONS: usize = 8;

/// Binds what `config` asks for and spawns the endpoint on the current
/// runtime; `None` (after logging why) when there is nothing to serve.
/// The socket file is removed when the task is dropped (at shutdown).
pub fn start(
    config: Option<&HealthConfig>,
    status: Arc<Status>,
    clock: HostClock,
    static_destinations: usize,
) -> Option<JoinHandle<()>> {
    let config = config?;
    let unix = config
        .socket
        .as_deref()
        .and_then(|path| match bind_unix(path) {
            Ok(l) => {
                tracing::info!(
                    "health endpoint on {} (curl --unix-socket {} http://localhost/metrics)",
                    path.display(),
                    path.display()
                );
                Some(l)
            }
            Err(e) => {
                tracing::error!(
                    "health endpoint: cannot serve on {}: {e}; running without it",
                    path.display()
                );
                None
            }
        });
    let tcp = config.http.and_then(|addr| {
        let bound = std::net::TcpListener::bind(addr)
            .and_then(|l| l.set_nonblocking(true).map(|()| l))
            .and_then(TcpListener::from_std);
        match bound {
            Ok(l) => {
                let local = l.local_addr().map_or(addr, |a| a);
                tracing::info!("health endpoint on http://{local}/metrics");
                Some(l)
            }
            Err(e) => {
                tracing::error!(
                    "health endpoint: cannot listen on {addr}: {e}; running without it"
                );
                None
            }
        }
    });
    if unix.is_none() && tcp.is_none() {
        return None;
    }
    let health = Arc::new(Health::new(status, clock, static_destinations));
    Some(tokio::spawn(serve(health, unix, tcp)))
}

/// A bound Unix listener and the file it made: removed on drop, unless
/// something else has replaced it since.
struct UnixEndpoint {
    listener: UnixListener,
    path: PathBuf,
    inode: (u64, u64),
}

impl Drop for UnixEndpoint {
    fn drop(&mut self) {
        let ours =
            std::fs::symlink_metadata(&self.path).is_ok_and(|m| (m.dev(), m.ino()) == self.inode);
        if ours {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Binds `path`, replacing a stale socket file (one nobody answers on, as
/// a daemon that was killed leaves); a live socket or any other kind of
/// file is left alone and reported.
fn bind_unix(path: &Path) -> io::Result<UnixEndpoint> {
    if let Ok(meta) = std::fs::symlink_metadata(path) {
        if !meta.file_type().is_socket() {
            return Err(io::Error::new(
                io::ErrorKind::AlreadyExists,
                "the path exists and is not a socket",
            ));
        }
        match std::os::unix::net::UnixStream::connect(path) {
            Ok(_) => {
                return Err(io::Error::new(
                    io::ErrorKind::AddrInUse,
                    "another process is serving on it",
                ));
            }
            Err(_) => std::fs::remove_file(path)?,
        }
    }
    let listener = UnixListener::bind(path)?;
    // The endpoint is read-only: who may connect is decided by the
    // directory's permissions (systemd's RuntimeDirectoryMode).
    chmod_socket(path, 0o666)?;
    let meta = std::fs::symlink_metadata(path)?;
    Ok(UnixEndpoint {
        listener,
        path: path.to_path_buf(),
        inode: (meta.dev(), meta.ino()),
    })
}

/// Sets the mode of the socket file at `path` without following a
/// symlink: whatever replaced the socket between `bind` and here (the
/// directory may be writable by others), the mode of no other file is
/// changed. (`fchmod` on the socket's descriptor would not do: it changes
/// the socket, not the file `bind` made.)
fn chmod_socket(path: &Path, mode: u32) -> io::Result<()> {
    use nix::sys::stat::{FchmodatFlags, Mode, fchmodat};
    let meta = std::fs::symlink_metadata(path)?;
    if !meta.file_type().is_socket() {
        return Err(io::Error::new(
            io::ErrorKind::AlreadyExists,
            "the path was replaced by something that is not a socket",
        ));
    }
    fchmodat(
        None,
        path,
        Mode::from_bits_truncate(mode),
        FchmodatFlags::NoFollowSymlink,
    )
    .map_err(io::Error::from)
}

async fn accept_unix(l: &Option<UnixEndpoint>) -> io::Result<UnixStream> {
    match l {
        Some(e) => e.listener.accept().await.map(|(s, _)| s),
        None => std::future::pending().await,
    }
}

async fn accept_tcp(l: &Option<TcpListener>) -> io::Result<TcpStream> {
    match l {
        Some(l) => l.accept().await.map(|(s, _)| s),
        None => std::future::pending().await,
    }
}

async fn serve(health: Arc<Health>, unix: Option<UnixEndpoint>, tcp: Option<TcpListener>) {
    let mut slots = Slots::default();
    let mut window = tokio::time::interval(RATE_WINDOW);
    window.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    window.tick().await;
    let mut accept_failed = RateLimit::per_second();
    loop {
        tokio::select! {
            _ = window.tick() => health.roll_window(),
            s = accept_unix(&unix) => match s {
                Ok(s) => slots.dispatch(&health, s),
                Err(e) => accept_error(&mut accept_failed, &health, e).await,
            },
            s = accept_tcp(&tcp) => match s {
                Ok(s) => slots.dispatch(&health, s),
                Err(e) => accept_error(&mut accept_failed, &health, e).await,
            },
        }
    }
}

/// Out of descriptors, say: logged, and a pause so the loop does not spin.
async fn accept_error(limit: &mut RateLimit, health: &Health, e: io::Error) {
    if let Some(n) = limit.check(health.clock.now()) {
        tracing::warn!(
            "health endpoint: accept failed: {e}{}",
            crate::service::source::suppressed(n)
        );
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
}

/// The connections being served, oldest first, each by its id and the
/// sender whose drop closes it.
type Active = std::collections::VecDeque<(u64, oneshot::Sender<()>)>;

#[derive(Default)]
struct Slots {
    next_id: u64,
    active: Arc<Mutex<Active>>,
}

impl Slots {
    /// Serves `stream` in a task of its own. With [`MAX_CONNECTIONS`]
    /// already open, the oldest is closed first: a scrape is over in well
    /// under a millisecond, so the oldest is a client that connected and
    /// then sent or read nothing, and however many of those there are,
    /// they can never keep a scrape out (each holds at most a request
    /// buffer of [`MAX_REQUEST`] bytes, and at most [`MAX_CONNECTIONS`] are
    /// held).
    fn dispatch<S>(&mut self, health: &Arc<Health>, stream: S)
    where
        S: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    {
        let id = self.next_id;
        self.next_id += 1;
        let (close, closed) = oneshot::channel();
        {
            let mut active = lock(&self.active);
            while active.len() >= MAX_CONNECTIONS {
                // Dropping the sender wakes the task, which drops the
                // stream unanswered.
                active.pop_front();
            }
            active.push_back((id, close));
        }
        let (health, active) = (health.clone(), self.active.clone());
        tokio::spawn(async move {
            tokio::select! {
                () = serve_connection(&health, stream) => {}
                _ = closed => {}
            }
            lock(&active).retain(|(i, _)| *i != id);
        });
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// What a request head asks for.
#[derive(Debug, PartialEq, Eq)]
enum Request {
    Metrics { head_only: bool },
    Error(u16, &'static str, &'static str),
}

/// Reads one request head and answers it.
async fn serve_connection<S>(health: &Health, mut stream: S)
where
    S: AsyncRead + AsyncWrite + Unpin,
{
    let mut buf = vec![0u8; MAX_REQUEST];
    let request = match tokio::time::timeout(READ_TIMEOUT, read_head(&mut stream, &mut buf)).await {
        Err(_) => Request::Error(408, "Request Timeout", "no complete request within 2 s\n"),
        Ok(Err(_)) | Ok(Ok(Head::Closed)) => return,
        Ok(Ok(Head::TooLarge)) => Request::Error(
            431,
            "Request Header Fields Too Large",
            "the request head is longer than 4096 bytes\n",
        ),
        Ok(Ok(Head::Complete(n))) => parse_request(&buf[..n]),
    };
    let bytes = match request {
        Request::Metrics { head_only } => {
            let body = health.render();
            let mut r = response(200, "OK", &body, false);
            if head_only {
                r.truncate(r.len() - body.len());
            }
            r
        }
        Request::Error(code, reason, body) => response(code, reason, body, true),
    };
    let _ = tokio::time::timeout(READ_TIMEOUT, async {
        stream.write_all(&bytes).await?;
        stream.shutdown().await?;
        // Read what the client still sends until it closes: closing with
        // unread input resets the connection, which can destroy the
        // response before the client reads it (a 431 to an oversized head).
        let mut left = MAX_DRAIN;
        while left > 0 {
            let n = stream.read(&mut buf).await?;
            if n == 0 {
                break;
            }
            left = left.saturating_sub(n);
        }
        Ok::<(), io::Error>(())
    })
    .await;
}

enum Head {
    /// The head, including its blank line, is `buf[..n]`.
    Complete(usize),
    TooLarge,
    /// The peer closed (or sent an incomplete head and closed).
    Closed,
}

async fn read_head<S: AsyncRead + Unpin>(stream: &mut S, buf: &mut [u8]) -> io::Result<Head> {
    let mut n = 0;
    loop {
        if n == buf.len() {
            return Ok(Head::TooLarge);
        }
        let got = stream.read(&mut buf[n..]).await?;
        if got == 0 {
            return Ok(Head::Closed);
        }
        let from = n.saturating_sub(3);
        n += got;
        if let Some(end) = head_end(&buf[from..n]) {
            return Ok(Head::Complete(from + end));
        }
    }
}

/// End of the head (after the blank line), tolerating bare LF line ends.
fn head_end(b: &[u8]) -> Option<usize> {
    (0..b.len()).find_map(|i| {
        if b[i..].starts_with(b"\r\n\r\n") {
            Some(i + 4)
        } else if b[i..].starts_with(b"\n\n") {
            Some(i + 2)
        } else {
            None
        }
    })
}

fn parse_request(head: &[u8]) -> Request {
    let bad = Request::Error(400, "Bad Request", "expected \"GET /metrics HTTP/1.1\"\n");
    let Ok(text) = std::str::from_utf8(head) else {
        return bad;
    };
    let line = text.lines().next().unwrap_or("");
    let mut parts = line.split(' ');
    let (Some(method), Some(target), Some(version), None) =
        (parts.next(), parts.next(), parts.next(), parts.next())
    else {
        return bad;
    };
    if version != "HTTP/1.1" && version != "HTTP/1.0" {
        return bad;
    }
    let head_only = match method {
        "GET" => false,
        "HEAD" => true,
        _ => return Request::Error(405, "Method Not Allowed", "only GET and HEAD\n"),
    };
    let path = target.split('?').next().unwrap_or("");
    match path {
        "/" | "/metrics" => Request::Metrics { head_only },
        _ => Request::Error(404, "Not Found", "try /metrics\n"),
    }
}

/// A whole HTTP/1.1 response; `Connection: close`, as every connection
/// serves one request.
fn response(code: u16, reason: &str, body: &str, plain_text: bool) -> Vec<u8> {
    let content_type = if plain_text {
        "text/plain; charset=utf-8"
    } else {
        CONTENT_TYPE
    };
    let mut r = format!(
        "HTTP/1.1 {code} {reason}\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n",
        body.len()
    );
    if code == 405 {
        r.push_str("Allow: GET, HEAD\r\n");
    }
    r.push_str("\r\n");
    r.push_str(body);
    r.into_bytes()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_socket_mode_is_never_set_through_a_symlink() {
        use std::os::unix::fs::PermissionsExt as _;
        let dir =
            std::env::temp_dir().join(format!("trackfuse-health-chmod-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let victim = dir.join("victim");
        std::fs::write(&victim, "secret\n").unwrap();
        std::fs::set_permissions(&victim, std::fs::Permissions::from_mode(0o600)).unwrap();
        let link = dir.join("health.sock");
        std::os::unix::fs::symlink(&victim, &link).unwrap();
        assert!(chmod_socket(&link, 0o666).is_err());
        let mode = std::fs::metadata(&victim).unwrap().permissions().mode() & 0o777;
        assert_eq!(mode, 0o600);
        // And a real socket gets its mode.
        std::fs::remove_file(&link).unwrap();
        let _l = std::os::unix::net::UnixListener::bind(&link).unwrap();
        chmod_socket(&link, 0o666).unwrap();
        let mode = std::fs::symlink_metadata(&link)
            .unwrap()
            .permissions()
            .mode()
            & 0o777;
        assert_eq!(mode, 0o666);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn requests_are_routed_and_malformed_ones_refused() {
        let code = |r: &[u8]| match parse_request(r) {
            Request::Metrics { head_only } => 200 + u16::from(head_only),
            Request::Error(c, _, _) => c,
        };
        assert_eq!(code(b"GET /metrics HTTP/1.1\r\nHost: x\r\n\r\n"), 200);
        assert_eq!(code(b"GET / HTTP/1.0\r\n\r\n"), 200);
        assert_eq!(code(b"GET /metrics?x=1 HTTP/1.1\r\n\r\n"), 200);
        assert_eq!(code(b"HEAD /metrics HTTP/1.1\r\n\r\n"), 201);
        assert_eq!(code(b"POST /metrics HTTP/1.1\r\n\r\n"), 405);
        assert_eq!(code(b"GET /other HTTP/1.1\r\n\r\n"), 404);
        assert_eq!(code(b"GET /metrics\r\n\r\n"), 400);
        assert_eq!(code(b"GET /metrics HTTP/2.0\r\n\r\n"), 400);
        assert_eq!(code(b"\xff\xfe /metrics HTTP/1.1\r\n\r\n"), 400);
        assert_eq!(head_end(b"GET / HTTP/1.1\r\n\r\nrest"), Some(18));
        assert_eq!(head_end(b"GET / HTTP/1.1\n\n"), Some(16));
        assert_eq!(head_end(b"GET / HTTP/1.1\r\n"), None);
    }
}
