//! The daemon, `trackfuse run`: tokio tasks that own the sockets and the
//! serial port and pass decoded samples over bounded channels (see
//! `docs/daemon.md`).
//!
//! - [`ahrs_serial`]: reads the AHRS device, decodes, stamps, sends;
//!   reopens the device every second while it is missing.
//! - [`tracker_tcp`]: connects to the tracker, decodes, stamps, sends;
//!   reconnects with capped exponential backoff and jitter.
//! - [`fusion`]: the one owner of the fusion engine; applies late fixes by
//!   rewinding; keeps the stream going on a timer while the AHRS is silent.
//! - [`publisher`]: the UDP socket: subscriptions and pose telegrams.
//! - [`recorder`]: a thread that writes what was fused as A.csv / T.csv.
//! - [`recording`]: what both share: a new session directory per start,
//!   files created with no-follow and exclusive flags, write errors retried.
//! - [`capture`]: a thread that writes the devices' bytes as captures
//!   (`[record] raw`).
//! - [`status`]: shared counters and the once-a-second status line.
//! - [`health`]: the metrics endpoint (Prometheus text over HTTP on a
//!   Unix socket and optionally TCP).
//! - [`notify`]: systemd readiness, status, reload and watchdog messages.
//!
//! Every task maps its events into calls of the pure layers (`core`,
//! `protocol`) and carries out what they return. Nothing on the
//! per-sample path allocates or blocks: channels are bounded and written
//! with `try_send` (a full channel drops and counts), sockets are
//! non-blocking, the recorder's file writes happen on its own thread.

pub(crate) mod ahrs_serial;
pub(crate) mod backoff;
pub(crate) mod capture;
pub(crate) mod clock;
pub mod daemon;
pub(crate) mod fusion;
pub mod health;
pub(crate) mod logging;
pub(crate) mod mqtt;
pub(crate) mod notify;
pub(crate) mod publisher;
pub(crate) mod ratelimit;
pub(crate) mod reactor;
pub(crate) mod recorder;
pub mod recording;
pub(crate) mod source;
pub(crate) mod status;
pub(crate) mod tracker_tcp;

use trackfuse_core::samples::{AhrsSample, TrackerReport};
use trackfuse_core::time::Timestamp;

/// What the source tasks send to the fusion task, in arrival order.
#[derive(Debug, Clone, Copy)]
pub enum SourceEvent {
    /// An AHRS sample with its host time (`sample.t`) and the device's own
    /// time (kept for the simulator's truth and for diagnostics).
    Ahrs {
        sample: AhrsSample,
        device_t: Timestamp,
    },
    /// A tracker report with its host time.
    Tracker(TrackerReport),
    /// The AHRS device went away (it is being reopened).
    AhrsDown,
}

/// Capacity of the channel from the sources to the fusion task: a second
/// of samples at 400 Hz would need 400; a stall that long is a fault, and
/// the sources drop (and count) rather than wait.
pub const SOURCE_CHANNEL: usize = 1024;

/// Capacity of the channel from the fusion task to the publisher.
pub const ESTIMATE_CHANNEL: usize = 256;
