//! The five einride/xsens-go recordings (`tests/data/protocols/xsens-go`,
//! MIT) decoded field for field against their golden files, and the
//! decoder's samples checked against an independent reading of the same
//! golden values.
//!
//! Every numeric value a golden file lists is compared: each vector
//! component, each integer, each GNSS PVT / satellite-info header field,
//! and each of the seven UTC fields (year .. nanoseconds). That is 15975
//! fields over the five files (3125, 3197, 3113, 3227, 3313), asserted
//! below so a field silently skipped fails the test. Reals are compared to
//! 1e-9 relative: the golden prints them exactly (shortest round-trip
//! decimals of the decoded f64).

mod support;

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};
use trackfuse_core::mounting::Mounting;
use trackfuse_protocol::ahrs::{DeviceSample, DeviceTime, G0};
use trackfuse_protocol::xsens::{
    Coordinates, DataId, MID_MTDATA2, MtData2Items, Precision, Value, XbusFramer, XsensDecoder,
    data_id,
};

/// One golden entry: `Name(qualifiers):` and its value lines, each
/// `Key:value` or a bare value.
#[derive(Debug)]
struct Entry {
    name: String,
    qualifier: String,
    values: Vec<(Option<String>, String)>,
}

fn golden_blocks(text: &str) -> Vec<Vec<Entry>> {
    text.trim()
        .split("\n\n")
        .map(|block| {
            let mut entries: Vec<Entry> = Vec::new();
            for line in block.lines() {
                if let Some(v) = line.strip_prefix("  ") {
                    // `2019-01-20T13:47:24.1219Z` has colons but no key.
                    let value = match v.split_once(':') {
                        Some((k, rest)) if k.chars().all(|c| c.is_ascii_alphanumeric()) => {
                            (Some(k.to_string()), rest.to_string())
                        }
                        _ => (None, v.to_string()),
                    };
                    entries
                        .last_mut()
                        .expect("value before a name")
                        .values
                        .push(value);
                } else {
                    let head = line.strip_suffix(':').expect("a name line ends with ':'");
                    let (name, qualifier) = match head.split_once('(') {
                        Some((n, q)) => (n, q.trim_end_matches(')')),
                        None => (head, ""),
                    };
                    entries.push(Entry {
                        name: name.to_string(),
                        qualifier: qualifier.to_string(),
                        values: Vec::new(),
                    });
                }
            }
            entries
        })
        .collect()
}

fn golden_name(kind: u16) -> Option<&'static str> {
    use data_id::*;
    Some(match kind {
        PACKET_COUNTER => "PacketCounter",
        SAMPLE_TIME_FINE => "SampleTimeFine",
        SAMPLE_TIME_COARSE => "SampleTimeCoarse",
        UTC_TIME => "UTCTime",
        STATUS_WORD => "StatusWord",
        STATUS_BYTE => "StatusByte",
        EULER_ANGLES => "EulerAngles",
        QUATERNION => "Quaternion",
        ROTATION_MATRIX => "RotationMatrix",
        DELTA_V => "DeltaV",
        ACCELERATION => "Acceleration",
        FREE_ACCELERATION => "FreeAcceleration",
        RATE_OF_TURN => "RateOfTurn",
        DELTA_Q => "DeltaQ",
        TEMPERATURE => "Temperature",
        MAGNETIC_FIELD => "MagneticField",
        VELOCITY_XYZ => "VelocityXYZ",
        LAT_LON => "LatLon",
        ALTITUDE_ELLIPSOID => "AltitudeEllipsoid",
        POSITION_ECEF => "PositionECEF",
        BARO_PRESSURE => "BaroPressure",
        GNSS_PVT_DATA => "GNSSPVTData",
        GNSS_SAT_INFO => "GNSSSatInfo",
        _ => return None,
    })
}

/// The keys the golden prints for a real-valued item, in data order.
fn real_keys(kind: u16) -> &'static [&'static str] {
    use data_id::*;
    match kind {
        QUATERNION | DELTA_Q => &["Q0", "Q1", "Q2", "Q3"],
        ROTATION_MATRIX => &["A", "B", "C", "D", "E", "F", "G", "H", "I"],
        LAT_LON => &["Lat", "Lon"],
        TEMPERATURE | ALTITUDE_ELLIPSOID => &[""],
        _ => &["X", "Y", "Z"],
    }
}

fn precision_name(p: Precision) -> &'static str {
    match p {
        Precision::Float32 => "Float32",
        Precision::Fixed1220 => "FP1220",
        Precision::Fixed1632 => "FP1632",
        Precision::Float64 => "Float64",
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-9 * a.abs().max(b.abs()) + 1e-300
}

fn be_int(b: &[u8], signed: bool) -> i64 {
    let u = b.iter().fold(0u64, |v, &x| (v << 8) | u64::from(x));
    let bits = 8 * b.len() as u32;
    if signed && bits < 64 && u >> (bits - 1) == 1 {
        u as i64 - (1i64 << bits)
    } else {
        u as i64
    }
}

/// GNSS PVT data (0x7010, 94 bytes, [S1] table 25): field sizes and
/// signedness in the golden's key order.
const PVT_LAYOUT: [(&str, usize, bool); 35] = [
    ("ITOW", 4, false),
    ("Year", 2, false),
    ("Month", 1, false),
    ("Day", 1, false),
    ("Hour", 1, false),
    ("Min", 1, false),
    ("Sec", 1, false),
    ("Valid", 1, false),
    ("TAcc", 4, false),
    ("Nano", 4, true),
    ("FixType", 1, false),
    ("Flags", 1, false),
    ("NumSV", 1, false),
    ("Reserved1", 1, false),
    ("Lon", 4, true),
    ("Lat", 4, true),
    ("Height", 4, true),
    ("HMSL", 4, true),
    ("HAcc", 4, false),
    ("VAcc", 4, false),
    ("VelN", 4, true),
    ("VelE", 4, true),
    ("VelD", 4, true),
    ("GSpeed", 4, true),
    ("HeadMot", 4, true),
    ("SAcc", 4, false),
    ("HeadAcc", 4, false),
    ("HeadVeh", 4, true),
    ("GDOP", 2, false),
    ("PDOP", 2, false),
    ("TDOP", 2, false),
    ("VDOP", 2, false),
    ("HDOP", 2, false),
    ("NDOP", 2, false),
    ("EDOP", 2, false),
];

/// GNSS satellite info header (0x7020): then 4 bytes per satellite.
const SAT_INFO_LAYOUT: [(&str, usize, bool); 5] = [
    ("ITOW", 4, false),
    ("NumSVS", 1, false),
    ("Res1", 1, false),
    ("Res2", 1, false),
    ("Res3", 1, false),
];

/// Compares a structured item field by field; returns the count.
fn compare_layout(layout: &[(&str, usize, bool)], data: &[u8], entry: &Entry, at: &str) -> usize {
    assert_eq!(entry.values.len(), layout.len(), "{at}");
    let mut off = 0;
    for ((key, size, signed), (gk, gv)) in layout.iter().zip(&entry.values) {
        assert_eq!(gk.as_deref(), Some(*key), "{at}");
        let v = be_int(&data[off..off + size], *signed);
        assert_eq!(v, gv.parse::<i64>().unwrap(), "{at} {key}");
        off += size;
    }
    layout.len()
}

/// `2019-01-20T13:47:24.1219Z` as (year, month, day, hour, minute,
/// second, nanoseconds).
fn parse_utc(s: &str) -> [i64; 7] {
    let s = s.strip_suffix('Z').unwrap();
    let (date, time) = s.split_once('T').unwrap();
    let d: Vec<i64> = date.split('-').map(|x| x.parse().unwrap()).collect();
    let (hms, frac) = time.split_once('.').unwrap_or((time, ""));
    let t: Vec<i64> = hms.split(':').map(|x| x.parse().unwrap()).collect();
    let nanos = if frac.is_empty() {
        0
    } else {
        format!("{frac:0<9}").parse().unwrap()
    };
    [d[0], d[1], d[2], t[0], t[1], t[2], nanos]
}

/// Compares the reals of an item `id` with its golden entry; returns the
/// count.
fn compare_reals(id: DataId, reals: &[f64], entry: &Entry, at: &str) -> usize {
    // The qualifier names the format, and ENU where the item has a local
    // frame.
    let q: Vec<&str> = entry.qualifier.split(',').collect();
    assert_eq!(
        q.last().copied(),
        Some(precision_name(id.precision())),
        "{at}"
    );
    if q.len() == 2 {
        assert_eq!(q[0], "EastNorthUp", "{at}");
        assert_eq!(id.coordinates(), Some(Coordinates::Enu), "{at}");
    }
    let keys = real_keys(id.kind());
    assert_eq!(reals.len(), keys.len(), "{at}");
    assert_eq!(entry.values.len(), keys.len(), "{at}");
    let mut fields = 0;
    for ((v, key), (gk, gv)) in reals.iter().zip(keys).zip(&entry.values) {
        assert_eq!(gk.as_deref().unwrap_or(""), *key, "{at}");
        let g: f64 = gv.parse().unwrap();
        assert!(close(*v, g), "{at} {key}: {v} vs {g}");
        fields += 1;
    }
    fields
}

/// Compares one frame's items with its golden block; returns the number
/// of fields compared.
fn compare_frame(payload: &[u8], block: &[Entry], at: &str) -> usize {
    let mut fields = 0;
    let mut matched = vec![false; block.len()];
    for item in MtData2Items::new(payload) {
        let item = item.expect("recorded frames parse");
        let kind = item.id.kind();
        let name =
            golden_name(kind).unwrap_or_else(|| panic!("{at}: unknown id {:#06x}", item.id.0));
        let (i, entry) = block
            .iter()
            .enumerate()
            .find(|(i, e)| e.name == name && !matched[*i])
            .unwrap_or_else(|| panic!("{at}: {name} not in the golden block"));
        matched[i] = true;
        let at = format!("{at} {name}");
        match item.value().expect("recorded items have their sizes") {
            Value::Reals(r) => fields += compare_reals(item.id, r.as_slice(), entry, &at),
            Value::U16(v) => {
                assert_eq!(
                    i64::from(v),
                    entry.values[0].1.parse::<i64>().unwrap(),
                    "{at}"
                );
                fields += 1;
            }
            Value::U32(v) if kind == data_id::STATUS_WORD => {
                assert_eq!(entry.values[0].1.len(), 32, "{at}");
                assert_eq!(
                    v,
                    u32::from_str_radix(&entry.values[0].1, 2).unwrap(),
                    "{at}"
                );
                fields += 1;
            }
            Value::U32(v) => {
                assert_eq!(
                    i64::from(v),
                    entry.values[0].1.parse::<i64>().unwrap(),
                    "{at}"
                );
                fields += 1;
            }
            Value::U8(v) => {
                assert_eq!(kind, data_id::STATUS_BYTE);
                assert_eq!(entry.values[0].1.len(), 8, "{at}");
                assert_eq!(
                    v,
                    u8::from_str_radix(&entry.values[0].1, 2).unwrap(),
                    "{at}"
                );
                fields += 1;
            }
            Value::Utc(u) => {
                let g = parse_utc(&entry.values[0].1);
                let got = [
                    i64::from(u.year),
                    i64::from(u.month),
                    i64::from(u.day),
                    i64::from(u.hour),
                    i64::from(u.minute),
                    i64::from(u.second),
                    i64::from(u.nanos),
                ];
                assert_eq!(got, g, "{at}");
                fields += 7;
            }
            Value::Bytes(b) if kind == data_id::GNSS_PVT_DATA => {
                assert_eq!(b.len(), 94, "{at}");
                fields += compare_layout(&PVT_LAYOUT, b, entry, &at);
            }
            Value::Bytes(b) if kind == data_id::GNSS_SAT_INFO => {
                fields += compare_layout(&SAT_INFO_LAYOUT, b, entry, &at);
                assert_eq!(b.len(), 8 + 4 * usize::from(b[4]), "{at}");
            }
            Value::Bytes(_) => panic!("{at}: no layout to compare"),
        }
    }
    assert!(
        matched.iter().all(|&m| m),
        "{at}: golden entries without an item"
    );
    fields
}

/// The specific force and attitude the golden values imply, computed
/// without the decoder's code: nalgebra's roll-pitch-yaw (Rz Ry Rx) and
/// quaternion, then the flu mounting.
fn expected_sample(block: &[Entry], c_s_b: &Matrix3<f64>) -> Option<(Matrix3<f64>, Vector3<f64>)> {
    let get = |name: &str| -> Option<Vec<f64>> {
        block
            .iter()
            .find(|e| e.name == name)
            .map(|e| e.values.iter().map(|(_, v)| v.parse().unwrap()).collect())
    };
    let c_s_g = if let Some(q) = get("Quaternion") {
        UnitQuaternion::from_quaternion(Quaternion::new(q[0], q[1], q[2], q[3]))
            .to_rotation_matrix()
            .into_inner()
    } else if let Some(e) = get("EulerAngles") {
        Rotation3::from_euler_angles(e[0].to_radians(), e[1].to_radians(), e[2].to_radians())
            .into_inner()
    } else {
        return None;
    };
    let f_s = if let Some(a) = get("Acceleration") {
        Vector3::new(a[0], a[1], a[2])
    } else if let Some(a) = get("FreeAcceleration") {
        c_s_g.transpose() * (Vector3::new(a[0], a[1], a[2]) + Vector3::new(0.0, 0.0, G0))
    } else {
        return None;
    };
    if let Some(m) = get("RotationMatrix") {
        // The matrix item, read column-major, is the quaternion's matrix.
        let m = Matrix3::from_column_slice(&m);
        assert!((m - c_s_g).amax() < 1e-4, "{m} vs {c_s_g}");
    }
    Some((c_s_g * c_s_b.transpose(), c_s_b * f_s))
}

#[test]
fn recordings_decode_field_for_field_like_the_golden_files() {
    let dir = support::vectors::data_dir().join("xsens-go");
    let c_s_b = Mounting::Flu.c_s_b();
    let expected_fields = [3125, 3197, 3113, 3227, 3313];
    let expected_samples = [95, 95, 95, 95, 92];
    let mut total_fields = 0;
    for n in 1..=5 {
        let bytes = std::fs::read(dir.join(format!("testdata-{n}.output.bin"))).unwrap();
        let golden =
            std::fs::read_to_string(dir.join(format!("testdata-{n}.output.golden"))).unwrap();
        let blocks = golden_blocks(&golden);

        // The frames, through the framer alone.
        let mut framer = XbusFramer::new();
        let mut payloads = Vec::new();
        for chunk in bytes.chunks(97) {
            framer.feed(chunk, |f| {
                assert_eq!(f.mid, MID_MTDATA2);
                payloads.push(f.payload.to_vec());
            });
        }
        assert_eq!(
            payloads.len(),
            blocks.len(),
            "testdata-{n}: one frame per golden block"
        );
        assert_eq!(framer.counters().bad_frames, 0);
        assert_eq!(framer.counters().skipped_bytes, 0);
        assert_eq!(framer.pending(), 0);

        let mut fields = 0;
        for (k, (p, block)) in payloads.iter().zip(&blocks).enumerate() {
            fields += compare_frame(p, block, &format!("testdata-{n} frame {k}"));
        }
        assert_eq!(
            fields,
            expected_fields[n - 1],
            "testdata-{n}: fields compared"
        );
        total_fields += fields;

        // The samples, through the decoder fed in odd-sized reads.
        let mut decoder = XsensDecoder::new(c_s_b, G0);
        let mut samples: Vec<DeviceSample> = Vec::new();
        for chunk in bytes.chunks(61) {
            decoder.feed(chunk, |s| samples.push(s));
        }
        decoder.finish(|s| samples.push(s));
        let c = decoder.counters();
        assert_eq!(samples.len(), expected_samples[n - 1], "testdata-{n}");
        assert_eq!(c.samples as usize, samples.len());
        assert_eq!(
            (c.frames, c.bad_frames, c.skipped_bytes),
            (100, 0, 0),
            "testdata-{n}"
        );
        assert_eq!(c.skipped_frames, 100 - c.samples, "testdata-{n}");
        assert_eq!(c.bytes, bytes.len() as u64);
        // GNSS frames are stamped up to a few ms before the frame ahead of
        // them: not a restart.
        assert_eq!(decoder.time_restarts(), 0);

        let mut next = samples.iter();
        for (k, block) in blocks.iter().enumerate() {
            let Some((c_b_g, f_b)) = expected_sample(block, &c_s_b) else {
                continue;
            };
            let s = next
                .next()
                .unwrap_or_else(|| panic!("testdata-{n} frame {k}: no sample"));
            let fine: i64 = block
                .iter()
                .find(|e| e.name == "SampleTimeFine")
                .map(|e| e.values[0].1.parse().unwrap())
                .unwrap();
            assert_eq!(
                s.time,
                DeviceTime::Clock(trackfuse_core::time::Timestamp(fine * 100_000))
            );
            assert_eq!(s.sample.t.0, fine * 100_000);
            let err = (s.sample.attitude.c_b_g() - c_b_g).amax();
            assert!(err < 1e-9, "testdata-{n} frame {k}: attitude off by {err}");
            let err = (s.sample.f_b - f_b).amax();
            assert!(err < 1e-9, "testdata-{n} frame {k}: f_b off by {err}");
        }
        assert!(
            next.next().is_none(),
            "testdata-{n}: more samples than frames with one"
        );
        // The StatusWord / StatusByte of the last frame.
        assert!(decoder.last_status().is_some_and(|s| s.self_test()));
    }
    assert_eq!(total_fields, 15975);
}
