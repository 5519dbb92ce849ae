#![no_main]
//! The tracker `text` decoder on arbitrary bytes cut at a chosen point:
//! no panic, every fix finite.

use libfuzzer_sys::fuzz_target;
use trackfuse_protocol::tracker_text::LengthUnit;
use trackfuse_protocol::tracker_text::TrackerTextDecoder;

fuzz_target!(|data: &[u8]| {
    let Some((&cut, rest)) = data.split_first() else {
        return;
    };
    let cut = usize::from(cut).min(rest.len());
    let mut d = TrackerTextDecoder::new(LengthUnit::Millimetre);
    let check = |r: trackfuse_protocol::core::samples::TrackerReport| {
        if let Some(p) = r.position {
            assert!(p.iter().all(|v| v.is_finite()));
        }
    };
    d.feed(&rest[..cut], check);
    d.feed(&rest[cut..], check);
    let _ = d.finish();
});
