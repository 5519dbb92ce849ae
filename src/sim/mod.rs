//! Simulators with known truth, for tests, benchmarks and users without
//! hardware. The trajectory, scenario and session simulators are pure
//! (samples in memory; the CLI writes files); [`devices`] plays a scenario
//! in real time over a pseudo-terminal and a TCP socket, on threads of its
//! own.

pub mod devices;
pub mod player;
pub mod scenario;
pub mod session;
pub mod trajectory;
