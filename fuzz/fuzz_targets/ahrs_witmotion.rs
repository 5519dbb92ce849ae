#![no_main]
//! The `witmotion` AHRS decoder on arbitrary bytes (see `fuzz/src/lib.rs`).

use libfuzzer_sys::fuzz_target;
use trackfuse_protocol::device::AhrsProtocol;

fuzz_target!(|data: &[u8]| trackfuse_fuzz::ahrs(AhrsProtocol::WitMotion, data));
