//! trackfuse: fused laser-tracker / AHRS positioning for indoor vehicles.
//!
//! Layers (see `docs/architecture.md`): [`core`] holds the pure maths and
//! estimation, [`files`] the replay file formats, [`sim`] the simulator with
//! known truth, and [`cli`] the command-line front end.

pub mod cli;
pub mod client;
pub mod config;
pub mod error;
pub mod files;
pub mod fusion_run;
pub mod plot;
pub mod replay;
pub mod service;
pub mod sim;
