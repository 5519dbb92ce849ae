//! What every fuzz target checks of an AHRS decoder: bytes cut at a point
//! the input chooses decode without a panic, every sample is finite, and
//! the counters add up.

use trackfuse_protocol::device::AhrsProtocol;
use trackfuse_protocol::device::AhrsDecoder;

/// Feeds `data` (its first byte picks where the stream is cut) to a fresh
/// decoder of `protocol` with the identity mounting.
pub fn ahrs(protocol: AhrsProtocol, data: &[u8]) {
    let Some((&cut, rest)) = data.split_first() else {
        return;
    };
    let cut = usize::from(cut).min(rest.len());
    let mut d = AhrsDecoder::new(protocol, nalgebra::Matrix3::identity(), 9.81);
    let mut samples = 0u64;
    let mut check = |s: trackfuse_protocol::ahrs::DeviceSample| {
        samples += 1;
        let a = s.sample.attitude;
        assert!(a.heading.is_finite() && a.pitch.is_finite() && a.roll.is_finite());
        assert!(s.sample.f_b.iter().all(|v| v.is_finite()));
    };
    d.feed(&rest[..cut], &mut check);
    d.feed(&rest[cut..], &mut check);
    d.finish(&mut check);
    let c = d.counters();
    assert_eq!(c.samples, samples);
    assert_eq!(c.bytes, rest.len() as u64);
}
