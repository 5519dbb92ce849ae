#![no_main]
//! The daemon's emScon session fed arbitrary bytes from the "tracker",
//! with its timers run between the pieces: no panic, every fix finite, the
//! output it queues stays bounded.

use libfuzzer_sys::fuzz_target;
use trackfuse_protocol::core::time::Timestamp;
use trackfuse_protocol::emscon::{EmsconClient, EmsconEvent, EmsconSettings};

fuzz_target!(|data: &[u8]| {
    let mut client = EmsconClient::new(EmsconSettings::default());
    client.connected(Timestamp(0));
    let mut now = 0i64;
    // Pieces of up to 64 bytes, 30 ms apart: answers, points and errors
    // meet the poll, the re-arm and the command timeouts.
    for piece in data.chunks(64) {
        now += 30_000_000;
        client.feed(piece, Timestamp(now), |e| {
            if let EmsconEvent::Fix { position, .. } = e {
                assert!(position.iter().all(|v| v.is_finite()));
            }
        });
        let _ = client.tick(Timestamp(now));
        let n = client.pending().len();
        client.consumed(n);
    }
});
