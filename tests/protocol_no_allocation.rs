//! The text protocols' per-line path allocates nothing: a counting global
//! allocator watches the decoders and encoders over thousands of lines, fed
//! in reads cut at odd places (so lines also span reads) with garbage and
//! oversize lines among them.

#[path = "support/counting_alloc.rs"]
mod counting_alloc;

#[global_allocator]
static GLOBAL: counting_alloc::Counting = counting_alloc::Counting;

use nalgebra::{Matrix3, Vector3};
use trackfuse_core::conventions::Euler;
use trackfuse_core::mounting::Mounting;
use trackfuse_core::samples::{AhrsSample, TrackerReport};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::ahrs_text::{AhrsTextDecoder, DeviceMounting, encode_ahrs_line};
use trackfuse_protocol::line::MAX_LINE_LEN;
use trackfuse_protocol::tracker_text::LengthUnit;
use trackfuse_protocol::tracker_text::{TrackerTextDecoder, encode_tracker_line};

#[test]
fn text_protocols_allocate_nothing_per_line() {
    // One test in this binary, so no other thread allocates meanwhile.
    const LINES: usize = 2000;
    let mut ahrs_stream = Vec::with_capacity(LINES * 200);
    let mut tracker_stream = Vec::with_capacity(LINES * 200);
    let mut buf = [0u8; MAX_LINE_LEN + 1];
    let garbage = [0xA5u8; 700];
    let mounting = DeviceMounting::new(Mounting::Flu.c_s_b());
    let mut decoder = AhrsTextDecoder::new(*mounting.c_s_b());
    let mut tracker = TrackerTextDecoder::new(LengthUnit::Millimetre);

    let before = counting_alloc::thread_allocations();
    for i in 0..LINES {
        let k = i as f64;
        let sample = AhrsSample {
            t: Timestamp(1_765_530_000_000_000_000 + i as i64 * 2_500_000),
            attitude: Euler::from_deg(k * 0.17, 3.0, -2.0),
            f_b: Vector3::new(0.01 * k, -0.2, 9.8),
        };
        let n = encode_ahrs_line(&mounting.to_device(&sample), i % 2 == 0, &mut buf).unwrap();
        ahrs_stream.extend_from_slice(&buf[..n]);
        let report = TrackerReport {
            t: sample.t,
            position: (i % 7 != 0).then(|| Vector3::new(k * 1e-3, 2.0, -0.5)),
        };
        let n = encode_tracker_line(&report, LengthUnit::Millimetre, i % 3 == 0, &mut buf).unwrap();
        tracker_stream.extend_from_slice(&buf[..n]);
        if i % 100 == 0 {
            ahrs_stream.extend_from_slice(&garbage);
            ahrs_stream.push(b'\n');
            tracker_stream.extend_from_slice(b"# comment\r\n");
        }
    }
    let encode_allocations = counting_alloc::thread_allocations() - before;

    let before = counting_alloc::thread_allocations();
    let (mut samples, mut reports) = (0usize, 0usize);
    let mut rotation_sum = Matrix3::zeros();
    for chunk in ahrs_stream.chunks(61) {
        decoder.feed(chunk, |s| {
            samples += 1;
            rotation_sum += s.attitude.c_b_g();
        });
    }
    for chunk in tracker_stream.chunks(37) {
        tracker.feed(chunk, |_| reports += 1);
    }
    let decode_allocations = counting_alloc::thread_allocations() - before;

    println!(
        "{samples} samples, {reports} reports: {encode_allocations} allocations encoding, \
         {decode_allocations} decoding"
    );
    assert_eq!(samples, LINES);
    assert_eq!(reports, LINES);
    assert_eq!(decoder.counters().oversize, (LINES / 100) as u64);
    assert!(rotation_sum.iter().all(|x| x.is_finite()));
    assert_eq!(encode_allocations, 0);
    assert_eq!(decode_allocations, 0);
}
