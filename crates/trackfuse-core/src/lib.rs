//! trackfuse-core: the pure maths and estimation of trackfuse. No I/O, no
//! async, no clocks, no allocation per sample; nalgebra only.
//!
//! The fusion: [`samples`] in (an AHRS sample, a tracker report), [`engine`]
//! (modes, gating, resets around the error-state [`filter`], with
//! [`mechanization`] on the [`earth`] model), [`fused`] states out;
//! [`rewind`] applies late fixes, [`smoother`] looks back over an
//! occlusion offline (through the engine's [`steps`]), [`time_offset`] and
//! [`noise_estimate`] find what the installation does not state,
//! [`ahrs_silent`] decides what goes out while the AHRS is silent. Around it: [`conventions`] (frames,
//! eq. 7, rotations), [`mounting`], [`time`] (integer nanoseconds),
//! [`clock`] (device time onto host time), [`calibration`] (C_t^b and
//! C_g^n from turntable sessions, C_g^n from a drive) and [`rng`] (the simulators' and tests'
//! deterministic random streams). `docs/architecture.md` has the layers.

pub mod ahrs_silent;
pub mod calibration;
pub mod clock;
pub mod conventions;
pub mod earth;
pub mod engine;
pub mod filter;
pub mod fused;
pub mod mechanization;
pub mod mounting;
pub mod noise_estimate;
pub mod rewind;
pub mod rng;
pub mod samples;
pub mod smoother;
pub mod steps;
pub mod time;
pub mod time_offset;
