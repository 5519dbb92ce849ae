//! The SICK LiDAR-LOC 2 vectors of `test-vectors.json` (SICK's own driver's
//! unit-test messages and one built from its documented example) decode
//! byte-exactly, and our encoder reproduces the result message bit for bit.

mod support;

use support::vectors::vectors;
use trackfuse_protocol::sick::{
    LidarLoc1Error, LocalizationResult, Odometry, RESULT_LEN, decode_header,
    decode_lidarloc1_result, decode_odometry, decode_result,
};

#[test]
fn every_lidarloc2_vector_decodes_to_its_stated_values() {
    let all = vectors("sick-lidarloc2-udp");
    let mut results = 0;
    let mut odometry = 0;
    for v in &all {
        let (h, _) = decode_header(&v.bytes).unwrap_or_else(|e| panic!("{}: {e}", v.name));
        if let Some(want) = v.raw["header"].as_array() {
            let got = [
                h.version,
                h.payload_len,
                h.payload_type,
                h.message_type,
                h.message_version,
                h.source_id,
            ];
            let want: Vec<u16> = want.iter().map(|x| x.as_u64().unwrap() as u16).collect();
            assert_eq!(got.to_vec(), want, "{}: header", v.name);
        }
        if h.message_type == 5 {
            let (_, r) = decode_result(&v.bytes).unwrap();
            let d = &v.decoded;
            assert_eq!(r.telegram_count, d["telegram_count"].as_u64().unwrap());
            assert_eq!(r.timestamp_us, d["timestamp_us"].as_u64().unwrap());
            assert_eq!(r.x_mm, d["x_mm"].as_i64().unwrap());
            assert_eq!(r.y_mm, d["y_mm"].as_i64().unwrap());
            assert_eq!(
                i64::from(r.heading_mdeg),
                d["heading_mdeg"].as_i64().unwrap()
            );
            assert_eq!(u64::from(r.loc_status), d["loc_status"].as_u64().unwrap());
            assert_eq!(
                u64::from(r.map_match_status),
                d["map_match_status"].as_u64().unwrap()
            );
            // Our encoder gives the same bytes for the same values.
            let mut b = [0u8; RESULT_LEN];
            r.encode(h.source_id, &mut b);
            assert_eq!(b.to_vec(), v.bytes, "{}: re-encoded", v.name);
            results += 1;
        } else {
            let (_, o) = decode_odometry(&v.bytes).unwrap();
            let d: Vec<i64> = v
                .decoded
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_i64().unwrap())
                .collect();
            let got: Vec<i64> = match o {
                Odometry::Velocity {
                    telegram_count,
                    timestamp_us,
                    vx_mm_s,
                    vy_mm_s,
                    omega_mdeg_s,
                } => vec![
                    telegram_count as i64,
                    timestamp_us as i64,
                    vx_mm_s.into(),
                    vy_mm_s.into(),
                    omega_mdeg_s.into(),
                ],
                Odometry::Position {
                    telegram_count,
                    timestamp_us,
                    x_mm,
                    y_mm,
                    heading_mdeg,
                } => vec![
                    telegram_count as i64,
                    timestamp_us as i64,
                    x_mm,
                    y_mm,
                    heading_mdeg,
                ],
            };
            assert_eq!(got, d, "{}", v.name);
            odometry += 1;
        }
    }
    assert_eq!((results, odometry), (1, 3));
}

#[test]
fn a_truncated_or_extended_vector_is_refused() {
    for v in vectors("sick-lidarloc2-udp") {
        assert!(
            decode_header(&v.bytes[..v.bytes.len() - 1]).is_err(),
            "{}",
            v.name
        );
        let mut long = v.bytes.clone();
        long.push(0);
        assert!(decode_header(&long).is_err(), "{}", v.name);
    }
    // A result message is exactly 56 bytes.
    let r = LocalizationResult {
        telegram_count: 1,
        timestamp_us: 2,
        x_mm: 3,
        y_mm: 4,
        heading_mdeg: 5,
        loc_status: 10,
        map_match_status: 90,
    };
    let mut b = [0u8; RESULT_LEN];
    r.encode(1, &mut b);
    assert_eq!(decode_result(&b).unwrap().1, r);
}

#[test]
fn the_lidarloc1_result_telegram_vector_decodes_and_its_crc_checks() {
    let all = vectors("sick-lidarloc1-resultport");
    assert_eq!(all.len(), 1);
    let v = &all[0];
    let r = decode_lidarloc1_result(&v.bytes).unwrap();
    let d = &v.decoded;
    let n = |k: &str| d[k].as_i64().unwrap_or_else(|| panic!("{k}"));
    assert_eq!(i64::from(r.telegram_counter), n("telegramcounter"));
    assert_eq!(i64::from(r.scan_counter), n("scancounter"));
    assert_eq!(i64::from(r.timestamp_ms), n("timestamp_ms"));
    assert_eq!(i64::from(r.x_mm), n("x_mm"));
    assert_eq!(i64::from(r.y_mm), n("y_mm"));
    assert_eq!(i64::from(r.yaw_mdeg), n("yaw_mdeg"));
    assert_eq!(i64::from(r.quality), n("quality"));
    assert_eq!(i64::from(r.outliers_ratio), n("outliersratio"));
    assert_eq!(i64::from(r.cov_x_mm2), n("cov_x_mm2"));
    assert_eq!(i64::from(r.cov_y_mm2), n("cov_y_mm2"));
    assert_eq!(i64::from(r.cov_yaw_mdeg2), n("cov_yaw_mdeg2"));
    assert_eq!(i64::from(r.crc), n("crc"));
    // The version string is right-aligned in its 20 bytes, zero-padded.
    assert_eq!(&r.firmware[7..], b"LLS V0.1.9.xB");
    assert!(r.firmware[..7].iter().all(|&b| b == 0));
    // Any one byte changed fails the CRC (or the magic, or the length).
    for i in 0..v.bytes.len() {
        let mut bad = v.bytes.clone();
        bad[i] ^= 0x20;
        assert!(decode_lidarloc1_result(&bad).is_err(), "byte {i}");
    }
    assert_eq!(
        decode_lidarloc1_result(&v.bytes[..105]),
        Err(LidarLoc1Error::Length(105))
    );
}
