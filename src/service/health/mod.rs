//! The health endpoint: the daemon's counters and newest estimate in the
//! Prometheus text exposition format (version 0.0.4), served over HTTP/1.1
//! on a Unix stream socket (`health.socket`) and optionally on a TCP
//! address (`health.http`); `docs/health.md` lists every metric.
//!
//! It reads what the other tasks already keep in
//! [`Status`](crate::service::status::Status) (relaxed atomics and the
//! snapshot the fusion task writes), so serving a scrape never touches the
//! fusion task: the per-sample path is not changed by it. One request per
//! connection (`Connection: close`), `GET` or `HEAD` of `/metrics` or `/`,
//! a request head of at most [`MAX_REQUEST`] bytes read within
//! [`READ_TIMEOUT`], at most [`MAX_CONNECTIONS`] at once (a new connection
//! beyond closes the oldest, so idle clients cannot keep a scrape out):
//! whatever a local client does costs the daemon a bounded amount of work
//! and memory. A socket that cannot be made is logged and the daemon runs
//! on without it: monitoring must never take the positioning down.
//!
//! Three parts, each arrow pointing one way (`http` -> `metrics` ->
//! `exposition`):
//!
//! - `metrics`: what is served: [`Health`], the rate window, and one
//!   function per group of metrics (`docs/health.md`, "The metrics").
//! - `exposition`: the text format itself, written and parsed back
//!   ([`parse_exposition`], which `trackfuse status` reads with).
//! - `http`: serving it: binding the sockets, accepting, the connection
//!   slots, the request head and its timeouts, the response.

mod exposition;
mod http;
mod metrics;

pub use exposition::{CONTENT_TYPE, Sample, parse_exposition};
pub use http::{MAX_CONNECTIONS, MAX_REQUEST, READ_TIMEOUT, start};
pub use metrics::{Health, RATE_WINDOW};
