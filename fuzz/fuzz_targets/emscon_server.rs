#![no_main]
//! The simulated emScon tracker fed arbitrary "commands": no panic, its
//! output bounded.

use libfuzzer_sys::fuzz_target;
use trackfuse_protocol::emscon::EmsconServer;

fuzz_target!(|data: &[u8]| {
    let mut server = EmsconServer::new();
    for piece in data.chunks(48) {
        server.feed(piece);
        let n = server.pending().len();
        server.consumed(n);
    }
});
