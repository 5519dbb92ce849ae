//! trackfuse: fused laser-tracker / AHRS positioning for indoor vehicles.
//!
//! The top layer of three crates (`docs/architecture.md`): the pure maths
//! and estimation are `trackfuse-core`, the device and wire protocols
//! `trackfuse-protocol`; this crate holds what does I/O or knows the
//! application: [`config`] (the TOML file, composing the lower crates'
//! parameter types), [`files`] (the replay file formats), [`replay`] and
//! [`fusion_run`] (offline fusion), [`plot`], [`sim`] (the simulator with
//! known truth and its simulated devices), [`service`] (the daemon's tokio
//! tasks), [`client`] (a blocking UDP subscriber) and [`cli`] (the
//! subcommands of the one binary).

pub mod cli;
pub mod client;
pub mod config;
pub mod error;
pub mod files;
pub mod fusion_run;
pub(crate) mod plot;
pub mod replay;
pub mod service;
pub mod sim;
