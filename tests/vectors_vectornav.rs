//! The VectorNav example frames of `tests/data/protocols/test-vectors.json`
//! (`vectornav-ascii`, `vectornav-binary`), byte-exact, through the public
//! decoder layers and the stream decoder.

mod support;

use nalgebra::Matrix3;
use serde_json::Value;
use support::vectors::{Vector, vectors};
use trackfuse_core::mounting::Mounting;
use trackfuse_protocol::ahrs::{DecoderCounters, DeviceSample, DeviceTime};
use trackfuse_protocol::vectornav::{
    BinaryPacket, Sentence, SentenceError, VectorNavDecoder, check_sentence, checksum8,
    for_each_field, parse_binary, parse_sentence,
};

fn decode(bytes: &[u8]) -> (Vec<DeviceSample>, DecoderCounters) {
    let mut d = VectorNavDecoder::new(Mounting::Frd.c_s_b());
    let mut out = Vec::new();
    d.feed(bytes, |s| out.push(s));
    d.finish(|s| out.push(s));
    (out, *d.counters())
}

fn with_crlf(v: &Vector) -> Vec<u8> {
    let mut b = v.bytes.clone();
    b.extend_from_slice(b"\r\n");
    b
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

/// `got` equals the JSON's numbers to the precision they are given in
/// (the vendor's manual prints 8 significant digits) or f32's.
fn assert_close(name: &str, field: &str, got: &[f32], want: &Value) {
    let want = floats(want);
    assert_eq!(got.len(), want.len(), "{name}: {field}");
    for (g, w) in got.iter().zip(&want) {
        let tol = 1e-7 * w.abs().max(1.0);
        assert!(
            (f64::from(*g) - w).abs() <= tol,
            "{name}: {field} {g} vs {w}"
        );
    }
}

#[test]
fn ascii_vectors_check_and_decode() {
    let all = vectors("vectornav-ascii");
    assert_eq!(all.len(), 10);
    for v in &all {
        let valid = v.checksum_valid.expect("every ASCII vector states it");
        assert_eq!(
            check_sentence(&v.bytes).is_ok(),
            valid,
            "{}: checksum verdict",
            v.name
        );
        let parsed = parse_sentence(&v.bytes);
        let (samples, c) = decode(&with_crlf(v));
        assert_eq!(c.bytes, v.bytes.len() as u64 + 2);
        if !valid {
            assert_eq!(parsed, Err(SentenceError::Checksum), "{}", v.name);
            assert!(samples.is_empty(), "{}", v.name);
            assert_eq!((c.frames, c.bad_frames), (0, 1), "{}", v.name);
            continue;
        }
        let header = &v.bytes[1..6];
        let is_sample = matches!(header, b"VNYMR" | b"VNQMR");
        assert_eq!(samples.len(), usize::from(is_sample), "{}", v.name);
        assert_eq!(
            (c.frames, c.bad_frames, c.skipped_frames, c.skipped_bytes),
            (1, 0, u64::from(!is_sample), 0),
            "{}",
            v.name
        );
        for s in &samples {
            // ASCII output carries no clock (the `T` field's unit is not
            // documented; it is ignored).
            assert_eq!(s.time, DeviceTime::None, "{}", v.name);
            // Every example is a device near level with z down: the
            // specific force points up in b.
            assert!(s.sample.f_b.z > 8.0, "{}: {:?}", v.name, s.sample.f_b);
        }
        match parsed.unwrap() {
            Sentence::Ymr { ypr_deg, .. } => {
                let [h, p, r] = samples[0].sample.attitude.to_deg();
                // Mounted frd, eq. 7's angles are the device's yaw, pitch, roll.
                let yaw = ypr_deg[0].rem_euclid(360.0);
                assert!((h - yaw).abs() < 1e-9, "{}: heading {h}", v.name);
                assert!((p - ypr_deg[1]).abs() < 1e-9 && (r - ypr_deg[2]).abs() < 1e-9);
            }
            Sentence::Qmr { q_xyzw, .. } => {
                assert!(
                    (q_xyzw.iter().map(|x| x * x).sum::<f64>() - 1.0).abs() < 1e-5,
                    "{}",
                    v.name
                );
            }
            Sentence::Ypr { ypr_deg } => assert_eq!(ypr_deg, [6.271, 0.031, -2.0]),
            Sentence::Qar { .. } => panic!("{}: no VNQAR vector", v.name),
            Sentence::Other => assert!(!is_sample, "{}", v.name),
        }
    }
}

#[test]
fn the_negative_vector_fails_only_because_of_its_header() {
    let neg = vectors("vectornav-ascii")
        .into_iter()
        .find(|v| v.name.starts_with("NEGATIVE"))
        .unwrap();
    let star = neg.bytes.len() - 3;
    // The notes: with the VNQMR header the XOR is 0x44, not 0x65.
    assert_eq!(checksum8(&neg.bytes[1..star]), 0x44);
    let mut fixed = neg.bytes[..star].to_vec();
    fixed.extend_from_slice(b"*44\r\n");
    assert_eq!(decode(&fixed).0.len(), 1);
}

fn good_binary() -> Vec<Vector> {
    let all = vectors("vectornav-binary");
    assert_eq!(all.len(), 3);
    all
}

#[test]
fn binary_vectors_decode_to_their_stated_values() {
    for v in &good_binary() {
        let p: BinaryPacket =
            parse_binary(&v.bytes).unwrap_or_else(|e| panic!("{}: {e:?}", v.name));
        let d = &v.decoded;
        assert_eq!(
            p.time_startup_ns,
            d["TimeStartup_ns"].as_u64(),
            "{}",
            v.name
        );
        for (field, got) in [
            ("YawPitchRoll_deg", p.ypr_deg.as_ref().map(|a| &a[..])),
            (
                "Quaternion_xyzw",
                p.quaternion_xyzw.as_ref().map(|a| &a[..]),
            ),
            ("AngularRate_rad_s", p.angular_rate.as_ref().map(|a| &a[..])),
            ("Accel_m_s2", p.accel.as_ref().map(|a| &a[..])),
        ] {
            match (got, d.get(field)) {
                (Some(got), Some(want)) => assert_close(&v.name, field, got, want),
                (None, None) => {}
                (got, want) => panic!("{}: {field}: {got:?} vs {want:?}", v.name),
            }
        }
        if let Some(want) = d.get("group3_field_value") {
            // V-B2 (corrected): group 3, field word 0x0020 = bit 5.
            let mut seen = Vec::new();
            for_each_field(&v.bytes, |group, bit, bytes| {
                if group == 3 {
                    seen.push((bit, f32::from_le_bytes(bytes.try_into().unwrap())));
                }
            })
            .unwrap();
            assert_eq!(seen.len(), 1);
            assert_eq!(seen[0].0, 5);
            assert_close(
                &v.name,
                "group3",
                &[seen[0].1],
                &Value::from(vec![want.clone()]),
            );
        }
        // Through the stream decoder: only the packet with Accel is a
        // sample; the others are good frames without one.
        let (samples, c) = decode(&v.bytes);
        let has_accel = p.accel.is_some();
        assert_eq!(samples.len(), usize::from(has_accel), "{}", v.name);
        assert_eq!(
            (c.frames, c.bad_frames, c.skipped_frames, c.skipped_bytes),
            (1, 0, u64::from(!has_accel), 0),
            "{}",
            v.name
        );
        for s in &samples {
            let ns = p.time_startup_ns.unwrap() as i64;
            assert_eq!(
                s.time,
                DeviceTime::Clock(trackfuse_core::time::Timestamp(ns))
            );
            assert_eq!(s.sample.t.0, ns);
            // V-B3: yaw 90, pitch 1.5, roll -0.5 with frd mounting.
            let [h, pi, r] = s.sample.attitude.to_deg();
            assert!((h - 90.0).abs() < 1e-4 && (pi - 1.5).abs() < 1e-4 && (r + 0.5).abs() < 1e-4);
        }
    }
}

#[test]
fn every_one_byte_corruption_of_a_binary_vector_is_rejected() {
    for v in &good_binary() {
        for i in 0..v.bytes.len() {
            for mask in [0x01u8, 0x10, 0x80, 0xFF] {
                let mut bad = v.bytes.clone();
                bad[i] ^= mask;
                assert!(
                    parse_binary(&bad).is_err(),
                    "{}: byte {i} ^ {mask:#x}",
                    v.name
                );
                let (samples, c) = decode(&bad);
                assert!(samples.is_empty(), "{}: byte {i}", v.name);
                assert_eq!(c.frames, 0, "{}: byte {i} ^ {mask:#x}", v.name);
            }
        }
    }
}

#[test]
fn all_vectors_in_one_stream_cut_anywhere() {
    let mut stream = Vec::new();
    for v in vectors("vectornav-ascii") {
        stream.extend(with_crlf(&v));
    }
    for v in good_binary() {
        stream.extend(&v.bytes);
    }
    let (whole, c) = decode(&stream);
    // VNYMR x2, VNQMR x2, the binary packet with Accel.
    assert_eq!(whole.len(), 5);
    assert_eq!((c.bad_frames, c.skipped_frames, c.frames), (1, 7, 12));
    for chunk in [1, 2, 3, 7, 61] {
        let mut d = VectorNavDecoder::new(Mounting::Frd.c_s_b());
        let mut out = Vec::new();
        for piece in stream.chunks(chunk) {
            d.feed(piece, |s| out.push(s));
        }
        assert_eq!(out, whole, "chunk {chunk}");
        assert_eq!(*d.counters(), c);
    }
    // Any mounting gives the same number of samples; the identity one
    // leaves the device axes as they are (z down: force -g on z).
    let mut d = VectorNavDecoder::new(Matrix3::identity());
    let mut zs = Vec::new();
    d.feed(&stream, |s| zs.push(s.sample.f_b.z));
    assert_eq!(zs.len(), 5);
    assert!(zs.iter().all(|&z| z < -8.0), "{zs:?}");
}
