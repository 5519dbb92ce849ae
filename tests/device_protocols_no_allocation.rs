//! The binary device protocols' per-frame path allocates nothing: a
//! counting global allocator watches every AHRS encoder and decoder (the
//! simulated devices' and the daemon's), the emScon session both ways and
//! the SICK message, over thousands of frames fed in reads cut at odd
//! places with garbage among them.

#[path = "support/counting_alloc.rs"]
mod counting_alloc;

#[global_allocator]
static GLOBAL: counting_alloc::Counting = counting_alloc::Counting;

use nalgebra::Vector3;
use trackfuse_core::conventions::Euler;
use trackfuse_core::fused::Mode;
use trackfuse_core::samples::AhrsSample;
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::device::AhrsProtocol;
use trackfuse_protocol::device::{AhrsDecoder, AhrsEncoder, MAX_DEVICE_FRAME};
use trackfuse_protocol::emscon::{
    EmsconClient, EmsconServer, EmsconSettings, MeasValue, MultiMeasHeader,
};
use trackfuse_protocol::sick::{LocalizationResult, RESULT_LEN};
use trackfuse_protocol::telegram::{Flags, PoseTelegram};

const FRAMES: usize = 3000;

/// Encodes `FRAMES` samples in `protocol`, with `garbage` among them, and
/// decodes them in odd chunks; asserts that neither side allocates and
/// returns the report line.
fn ahrs_protocol(protocol: AhrsProtocol, garbage: &[u8]) -> String {
    let c_s_b = protocol.default_mounting().c_s_b();
    let mut stream = Vec::with_capacity(FRAMES * 200);
    let mut encoder = AhrsEncoder::new(protocol, c_s_b);
    let mut decoder = AhrsDecoder::new(protocol, c_s_b, 9.81);
    let mut frame = [0u8; MAX_DEVICE_FRAME];
    let before = counting_alloc::thread_allocations();
    let mut encoded = 0;
    for i in 0..FRAMES {
        let k = i as f64;
        let sample = AhrsSample {
            t: Timestamp(5_000_000_000 + i as i64 * 2_500_000),
            attitude: Euler::from_deg(k * 0.17 % 360.0, 3.0, -2.0),
            f_b: Vector3::new(0.01 * (k * 0.1).sin(), -0.2, 9.8),
        };
        let n = encoder.encode(&sample, &mut frame);
        encoded += usize::from(n > 0);
        // The Vec had its capacity reserved: no allocation here.
        stream.extend_from_slice(&frame[..n]);
        if i % 97 == 0 {
            stream.extend_from_slice(garbage);
        }
    }
    let encode_allocations = counting_alloc::thread_allocations() - before;
    let before = counting_alloc::thread_allocations();
    let mut samples = 0usize;
    let mut heading_sum = 0.0;
    for chunk in stream.chunks(61) {
        decoder.feed(chunk, |s| {
            samples += 1;
            heading_sum += s.sample.attitude.heading;
        });
    }
    decoder.finish(|_| samples += 1);
    let decode_allocations = counting_alloc::thread_allocations() - before;
    let line = format!(
        "{}: {encoded} frames encoded ({encode_allocations} allocations), {samples} decoded ({decode_allocations} allocations)",
        protocol.as_str()
    );
    assert_eq!(encoded, FRAMES, "{protocol:?}");
    // Garbage may cost the frame it cut, never more.
    assert!(
        samples + FRAMES / 97 + 1 >= FRAMES,
        "{protocol:?}: {samples}"
    );
    assert!(heading_sum.is_finite());
    assert_eq!(encode_allocations, 0, "{protocol:?} encoder");
    assert_eq!(decode_allocations, 0, "{protocol:?} decoder");
    line
}

/// emScon: a whole session in memory, client and simulated tracker;
/// asserts that it allocates nothing and returns the report line.
fn emscon_session() -> String {
    let mut client = EmsconClient::new(EmsconSettings::default());
    let mut server = EmsconServer::new();
    let header = MultiMeasHeader {
        status: 0,
        meas_mode: 1,
        is_try_mode: 0,
        temperature: 20.0,
        pressure: 1013.25,
        humidity: 50.0,
    };
    let mut fixes = 0usize;
    let mut now = Timestamp(0);
    let mut buf = [0u8; 4096];
    client.connected(now);
    let before = counting_alloc::thread_allocations();
    for i in 0..FRAMES {
        now = Timestamp(now.0 + 10_000_000);
        let n = client.pending().len().min(buf.len());
        buf[..n].copy_from_slice(&client.pending()[..n]);
        client.consumed(n);
        server.feed(&buf[..n]);
        // A beam break every 500 points, 60 points long.
        server.set_beam_broken(i % 500 >= 440);
        let point = MeasValue {
            status: 0,
            time1: (i / 100) as i32,
            time2: (i % 100 * 10_000) as i32,
            value: Vector3::new(1.0 + i as f64 * 1e-4, -2.5, 0.75),
        };
        let _ = server.push_points(&header, &[point]);
        let n = server.pending().len().min(buf.len());
        buf[..n].copy_from_slice(&server.pending()[..n]);
        server.consumed(n);
        for piece in buf[..n].chunks(37) {
            client.feed(piece, now, |e| {
                if e.tracker_report(now).is_some_and(|r| r.position.is_some()) {
                    fixes += 1;
                }
            });
        }
        let _ = client.tick(now);
    }
    let emscon_allocations = counting_alloc::thread_allocations() - before;
    let line = format!(
        "emscon: {FRAMES} points offered, {fixes} fixes ({emscon_allocations} allocations)"
    );
    assert!(fixes > FRAMES / 2, "{fixes}");
    assert_eq!(emscon_allocations, 0);
    line
}

/// The SICK message of every telegram; asserts that it allocates nothing
/// and returns the report line.
fn sick_messages() -> String {
    let before = counting_alloc::thread_allocations();
    let mut out = [0u8; RESULT_LEN];
    let mut checksum = 0u64;
    for i in 0..FRAMES {
        let t = PoseTelegram {
            sequence: i as u32,
            time_unix_ns: 1_700_000_000_000_000_000 + i as u64 * 10_000_000,
            mode: Mode::Tracker,
            flags: Flags::default(),
            since_fix_us: 0,
            position_m: [i as f64 * 1e-3, 2.0, 0.5],
            velocity_mps: [0.0; 3],
            attitude: [1.0, 0.0, 0.0, 0.0],
            sigma_m: [1e-5; 3],
        };
        LocalizationResult::from_telegram(&t, i as u64).encode(1, &mut out);
        checksum = checksum.wrapping_add(u64::from(out[40]));
    }
    let sick_allocations = counting_alloc::thread_allocations() - before;
    assert_eq!(sick_allocations, 0);
    format!("sick: {FRAMES} messages ({sick_allocations} allocations, {checksum})")
}

#[test]
fn device_protocols_allocate_nothing_per_frame() {
    // Counted on this thread: the harness's own threads may allocate
    // meanwhile (4 allocations were seen once on a loaded CI machine).
    // The counter sees this thread's allocations.
    let before = counting_alloc::thread_allocations();
    let probe = std::hint::black_box(vec![1u8; 10]);
    assert_eq!(counting_alloc::thread_allocations() - before, 1);
    drop(probe);
    let garbage = [0x55u8, 0xFA, 0xFF, 0x36, 0x24, b'$', b'V', 0xA5, 0x00, 0x13];
    let mut report = Vec::new();
    for protocol in AhrsProtocol::ALL {
        report.push(ahrs_protocol(protocol, &garbage));
    }
    report.push(emscon_session());
    report.push(sick_messages());
    println!("{}", report.join("\n"));
}
