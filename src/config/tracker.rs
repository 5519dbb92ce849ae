//! `[tracker]`: the laser tracker connection, and the time offset the
//! engine estimates from its latency keys.

use std::net::SocketAddr;

use trackfuse_core::time_offset::TimeOffsetModel;
use trackfuse_protocol::device::TrackerProtocol;
use trackfuse_protocol::tracker_text::LengthUnit;

use super::diagnostics::{Checker, quoted};
use super::ranges;
use super::raw;

/// `[tracker]`: the laser tracker connection.
#[derive(Debug, Clone, PartialEq)]
pub struct TrackerConfig {
    /// TCP address the daemon connects to (the tracker or its bridge).
    pub connect: SocketAddr,
    pub protocol: TrackerProtocol,
    /// Unit of the coordinates the tracker sends.
    pub unit: LengthUnit,
    /// No fix for this long counts as an occlusion, ms.
    pub timeout_ms: f64,
    /// Delay from measurement to arrival subtracted from its time, ms: the
    /// prior of the estimated one.
    pub latency_ms: f64,
    /// 1 sigma of that prior, ms (0: known exactly, not estimated).
    pub latency_sigma_ms: f64,
    /// The estimate stays within `latency_ms` plus or minus this, ms.
    pub latency_bound_ms: f64,
    /// Estimate the latency (false: hold it at `latency_ms`).
    pub estimate_latency: bool,
}

impl Default for TrackerConfig {
    fn default() -> Self {
        Self {
            connect: SocketAddr::from(([127, 0, 0, 1], 7000)),
            protocol: TrackerProtocol::Text,
            unit: LengthUnit::Millimetre,
            timeout_ms: 50.0,
            latency_ms: 0.0,
            latency_sigma_ms: 10.0,
            latency_bound_ms: 50.0,
            estimate_latency: true,
        }
    }
}

impl TrackerConfig {
    /// The time offset the engine estimates, relative to time stamps that
    /// already had `latency_ms` subtracted, starting from `initial_s`
    /// (0 live; a recording's estimate in replay).
    pub fn time_offset_model(&self, initial_s: f64) -> TimeOffsetModel {
        let bound = self.latency_bound_ms * 1e-3;
        if self.estimate_latency && self.latency_sigma_ms > 0.0 {
            TimeOffsetModel {
                initial: initial_s.clamp(-bound, bound),
                sigma: self.latency_sigma_ms * 1e-3,
                walk: LATENCY_WALK_S_PER_RTS,
                bound,
            }
        } else {
            TimeOffsetModel::frozen(initial_s.clamp(-bound, bound))
        }
    }
}

/// Random walk of the estimated tracker latency, s/sqrt(s): 1 us/sqrt(s)
/// lets it follow a slow change (60 us an hour) without wandering on noise.
pub const LATENCY_WALK_S_PER_RTS: f64 = 1e-6;

/// `[tracker]`: every key its default unless given; the protocol and the
/// unit by name.
pub(super) fn validate(c: &mut Checker<'_>, t: &raw::Tracker) -> TrackerConfig {
    let d = TrackerConfig::default();
    let connect = t
        .connect
        .as_ref()
        .and_then(|v| c.socket_addr(v, "tracker.connect"))
        .unwrap_or(d.connect);
    let protocol = match &t.protocol {
        None => d.protocol,
        Some(v) => TrackerProtocol::from_name(v.get_ref()).unwrap_or_else(|| {
            let names: Vec<&str> = TrackerProtocol::ALL.iter().map(|p| p.as_str()).collect();
            c.push(
                v.span(),
                "tracker.protocol",
                format!(
                    "{:?} is not a tracker protocol; expected one of {}",
                    v.get_ref(),
                    quoted(&names)
                ),
            );
            d.protocol
        }),
    };
    let unit = match &t.unit {
        None => d.unit,
        Some(v) => LengthUnit::from_name(v.get_ref()).unwrap_or_else(|| {
            c.push(
                v.span(),
                "tracker.unit",
                format!("{:?} is not a unit; expected \"mm\" or \"m\"", v.get_ref()),
            );
            d.unit
        }),
    };
    TrackerConfig {
        connect,
        protocol,
        unit,
        timeout_ms: c.real(&t.timeout_ms, &ranges::TRACKER_TIMEOUT_MS, d.timeout_ms),
        latency_ms: c.real(&t.latency_ms, &ranges::TRACKER_LATENCY_MS, d.latency_ms),
        latency_sigma_ms: c.real(
            &t.latency_sigma_ms,
            &ranges::TRACKER_LATENCY_SIGMA_MS,
            d.latency_sigma_ms,
        ),
        latency_bound_ms: c.real(
            &t.latency_bound_ms,
            &ranges::TRACKER_LATENCY_BOUND_MS,
            d.latency_bound_ms,
        ),
        estimate_latency: t.estimate_latency.unwrap_or(d.estimate_latency),
    }
}
