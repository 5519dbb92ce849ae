//! Decoder throughput, MB/s of device bytes, for every protocol: a stream
//! of frames as the simulated device encodes them (the AHRS protocols at
//! their default mounting; emScon one point per result packet, as the
//! simulated tracker sends them), fed in 4 KiB reads as the daemon does.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use nalgebra::Vector3;
use std::hint::black_box;
use trackfuse_core::conventions::Euler;
use trackfuse_core::samples::AhrsSample;
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::device::AhrsProtocol;
use trackfuse_protocol::device::{AhrsDecoder, AhrsEncoder, MAX_DEVICE_FRAME};
use trackfuse_protocol::emscon::{
    EmsconDecoder, MeasValue, MultiMeasHeader, encode_multi_meas_result,
};

const FRAMES: usize = 20_000;
const READ: usize = 4096;

fn ahrs_stream(protocol: AhrsProtocol) -> Vec<u8> {
    let mut encoder = AhrsEncoder::new(protocol, protocol.default_mounting().c_s_b());
    let mut out = Vec::with_capacity(FRAMES * 100);
    let mut frame = [0u8; MAX_DEVICE_FRAME];
    for i in 0..FRAMES {
        let k = i as f64;
        let s = AhrsSample {
            t: Timestamp(1_000_000_000 + i as i64 * 2_500_000),
            attitude: Euler::from_deg(k * 0.013 % 360.0, 2.0 * (k * 0.01).sin(), -1.0),
            f_b: Vector3::new(0.2 * (k * 0.02).sin(), -0.1, 9.81),
        };
        let n = encoder.encode(&s, &mut frame);
        out.extend_from_slice(&frame[..n]);
    }
    out
}

fn emscon_stream() -> Vec<u8> {
    let header = MultiMeasHeader {
        status: 0,
        meas_mode: 1,
        is_try_mode: 0,
        temperature: 20.0,
        pressure: 1013.25,
        humidity: 50.0,
    };
    let mut out = Vec::new();
    let mut buf = [0u8; 256];
    for i in 0..FRAMES {
        let p = MeasValue {
            status: 0,
            time1: (i / 100) as i32,
            time2: (i % 100 * 10_000) as i32,
            value: Vector3::new(10.0 + i as f64 * 1e-4, -2.5, 0.75),
        };
        let n = encode_multi_meas_result(&header, &[p], &mut buf).unwrap();
        out.extend_from_slice(&buf[..n]);
    }
    out
}

fn decoders(c: &mut Criterion) {
    let mut g = c.benchmark_group("decode");
    for protocol in AhrsProtocol::ALL {
        let stream = ahrs_stream(protocol);
        g.throughput(Throughput::Bytes(stream.len() as u64));
        let c_s_b = protocol.default_mounting().c_s_b();
        g.bench_function(protocol.as_str(), |b| {
            b.iter(|| {
                let mut d = AhrsDecoder::new(protocol, c_s_b, 9.81);
                let mut n = 0usize;
                for chunk in stream.chunks(READ) {
                    d.feed(chunk, |s| {
                        n += 1;
                        black_box(s);
                    });
                }
                assert_eq!(n, FRAMES);
            })
        });
    }
    let stream = emscon_stream();
    g.throughput(Throughput::Bytes(stream.len() as u64));
    g.bench_function("emscon", |b| {
        b.iter(|| {
            let mut d = EmsconDecoder::new();
            let mut n = 0usize;
            for chunk in stream.chunks(READ) {
                d.feed(chunk, |p| {
                    n += 1;
                    black_box(p);
                });
            }
            assert_eq!(n, FRAMES);
        })
    });
    g.finish();
}

criterion_group!(benches, decoders);
criterion_main!(benches);
