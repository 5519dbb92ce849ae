//! Pure maths and estimation: no I/O, no async, no clocks.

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
pub mod time;
pub mod time_offset;
