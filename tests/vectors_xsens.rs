//! Every `xsens-xbus` example of `test-vectors.json` (the notes' frames X1
//! to X6 and the commands): accepted with a good checksum, MTData2 items
//! decoded to the stated values, commands and acks counted as skipped
//! frames; and every copy with one byte changed rejected.

mod support;

use serde_json::Value as Json;
use support::vectors::{Vector, vectors};
use trackfuse_core::mounting::Mounting;
use trackfuse_protocol::ahrs::{DecoderCounters, G0};
use trackfuse_protocol::xsens::{
    DataId, LEN_EXTENDED, MID_MTDATA2, MtData2Items, Value, XbusFramer, XsensDecoder,
    frame_checksum_ok,
};

fn decode(bytes: &[u8]) -> (usize, DecoderCounters) {
    let mut d = XsensDecoder::new(Mounting::Flu.c_s_b(), G0);
    let mut n = 0;
    for chunk in bytes.chunks(11) {
        d.feed(chunk, |_| n += 1);
    }
    d.finish(|_| n += 1);
    (n, *d.counters())
}

fn payload(v: &Vector) -> (u8, Vec<u8>) {
    let mut framer = XbusFramer::new();
    let mut out = Vec::new();
    framer.feed(&v.bytes, |f| out.push((f.mid, f.payload.to_vec())));
    assert_eq!(out.len(), 1, "{}: one frame", v.name);
    out.pop().unwrap()
}

/// Compares one item with its `decoded` entry; returns the values compared.
fn check_item(name: &str, id: DataId, value: Value<'_>, expect: &Json) -> usize {
    let at = format!("{name} {:#06x}", id.0);
    match (value, expect) {
        (Value::Reals(r), Json::Array(e)) => {
            assert_eq!(r.as_slice().len(), e.len(), "{at}");
            for (v, e) in r.as_slice().iter().zip(e) {
                let e = e.as_f64().unwrap();
                assert!(
                    (v - e).abs() <= 1e-12 * e.abs().max(1.0),
                    "{at}: {v} vs {e}"
                );
            }
            e.len()
        }
        (Value::U8(v), Json::Number(e)) => {
            assert_eq!(Some(u64::from(v)), e.as_u64(), "{at}");
            1
        }
        (Value::U16(v), Json::Number(e)) => {
            assert_eq!(Some(u64::from(v)), e.as_u64(), "{at}");
            1
        }
        (Value::U32(v), Json::Number(e)) => {
            assert_eq!(Some(u64::from(v)), e.as_u64(), "{at}");
            1
        }
        (Value::Utc(u), Json::Object(e)) => {
            let got = [
                ("ns", u64::from(u.nanos)),
                ("year", u64::from(u.year)),
                ("month", u64::from(u.month)),
                ("day", u64::from(u.day)),
                ("hour", u64::from(u.hour)),
                ("minute", u64::from(u.minute)),
                ("second", u64::from(u.second)),
                ("flags", u64::from(u.flags)),
            ];
            assert_eq!(e.len(), got.len(), "{at}");
            for (k, v) in got {
                assert_eq!(e[k].as_u64(), Some(v), "{at} {k}");
            }
            got.len()
        }
        // The satellite info of the extended frame, stated as text.
        (Value::Bytes(b), Json::String(s)) => {
            let itow = u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
            assert_eq!(s, &format!("itow={itow} ms, numSvs={}", b[4]), "{at}");
            assert_eq!(b.len(), 8 + 4 * usize::from(b[4]), "{at}");
            2
        }
        (v, e) => panic!("{at}: {v:?} vs {e}"),
    }
}

#[test]
fn every_xbus_vector_is_accepted_and_decodes_to_its_stated_values() {
    let all = vectors("xsens-xbus");
    assert_eq!(all.len(), 14);
    let mut checked = 0;
    for v in &all {
        assert!(frame_checksum_ok(&v.bytes), "{}", v.name);
        let (samples, c) = decode(&v.bytes);
        assert_eq!(
            (c.frames, c.bad_frames, c.skipped_bytes),
            (1, 0, 0),
            "{}",
            v.name
        );
        let (mid, payload) = payload(v);
        if mid != MID_MTDATA2 {
            // Commands and acks carry no sample.
            assert!(v.decoded.is_null(), "{}", v.name);
            assert_eq!((samples, c.skipped_frames), (0, 1), "{}", v.name);
            continue;
        }
        let decoded = v.decoded.as_object().expect("MTData2 vectors state values");
        let mut seen = 0;
        for item in MtData2Items::new(&payload) {
            let item = item.unwrap();
            let key = format!("{:#06x}", item.id.0);
            if let Some(expect) = decoded.get(&key) {
                checked += check_item(&v.name, item.id, item.value().unwrap(), expect);
                seen += 1;
            }
        }
        assert_eq!(seen, decoded.len(), "{}: every stated item found", v.name);
        // X1..X4 carry an attitude and an acceleration; X5 (no
        // acceleration) and the extended frame (no attitude) do not.
        let expect_sample = decoded.keys().any(|k| k.starts_with("0x20"))
            && decoded
                .keys()
                .any(|k| k.starts_with("0x402") || k.starts_with("0x403"));
        assert_eq!(samples, usize::from(expect_sample), "{}", v.name);
        assert_eq!(c.skipped_frames, u64::from(!expect_sample), "{}", v.name);
    }
    let ext = all.iter().find(|v| v.name.starts_with("extended")).unwrap();
    assert_eq!(ext.bytes[3], LEN_EXTENDED);
    assert_eq!(ext.bytes.len(), 263);
    assert_eq!(checked, 123, "values compared");
}

#[test]
fn a_copy_with_one_byte_changed_is_rejected() {
    for v in vectors("xsens-xbus") {
        let header = if v.bytes[3] == LEN_EXTENDED { 6 } else { 4 };
        // Every byte after the preamble and BID (changing those makes the
        // frame unrecognisable: skipped bytes, not a frame).
        for i in 2..v.bytes.len() {
            let mut bad = v.bytes.clone();
            bad[i] ^= 0x01;
            let (samples, c) = decode(&bad);
            assert_eq!((samples, c.frames), (0, 0), "{} byte {i}", v.name);
            if !(3..header).contains(&i) {
                // A changed length instead leaves a frame that never
                // completes: the end of input drops it.
                assert_eq!(c.bad_frames, 1, "{} byte {i}", v.name);
            }
            assert!(!frame_checksum_ok(&bad) || (3..header).contains(&i));
        }
    }
}
