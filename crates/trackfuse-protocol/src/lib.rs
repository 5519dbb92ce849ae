//! trackfuse-protocol: the device and wire protocols of trackfuse as pure
//! decoders and encoders, bytes to samples and back. No I/O, no clocks, no
//! allocation per frame; every decoder is a state machine fed with byte
//! slices that counts what it skips and never panics (see the property
//! tests and `fuzz/`, which depends on this crate alone).
//!
//! AHRS: [`ahrs_text`], [`xsens`], [`vectornav`], [`witmotion`], one
//! decoder over all of them in [`device`] ([`ahrs`] has the shared sample
//! and counter types). Tracker: [`tracker_text`], [`emscon`] (client and
//! simulated server sessions). Both text protocols share [`line`]. Output:
//! the UDP telegrams ([`telegram`], [`auth`]), the [`subscriptions`]
//! table with its allow-list ([`ip_network`]), [`sick`] and [`vda5050`]
//! messages. Each module owns its parameter types; the daemon's config
//! builds them (`docs/architecture.md`).

pub mod ahrs;
pub mod ahrs_text;
pub mod auth;
pub mod device;
pub mod emscon;
pub mod ip_network;
pub mod line;
pub mod sick;
pub mod subscriptions;
pub mod telegram;
pub mod tracker_text;
pub mod vda5050;
pub mod vectornav;
pub mod witmotion;
pub mod xsens;

/// The core's types this crate's API speaks (time stamps, samples, modes),
/// so that a user of the protocols alone (`fuzz/`) names them from here.
pub use trackfuse_core as core;
