//! The emScon TPI example packets byte-exact: every `emscon-tpi` vector of
//! `test-vectors.json` decodes to the values it states and our encoders
//! reproduce its bytes; the command packets of tracker.md section 1.6 are
//! exactly what the client sends (all synthetic: no capture from a live
//! tracker exists).

mod support;

use nalgebra::Vector3;
use serde_json::Value;
use support::vectors::{Vector, vectors};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::emscon::{
    Command, Decoded, EmsconClient, EmsconDecoder, EmsconEvent, EmsconServer, EmsconSettings,
    Frame, Framer, MeasValue, MultiMeasHeader, Packet, STARTUP, encode_error_response,
    encode_multi_meas_result, encode_system_status_change,
};

fn hex(s: &str) -> Vec<u8> {
    let s: String = s.chars().filter(|c| !c.is_whitespace()).collect();
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

/// A number, or the value after `=` of an enum given as `"NAME=3"`.
fn int(v: &Value) -> i64 {
    match v {
        Value::Number(n) => n.as_i64().unwrap(),
        Value::String(s) => s.rsplit('=').next().unwrap().parse().unwrap(),
        other => panic!("not an integer: {other}"),
    }
}

fn float(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

/// The one packet a vector holds, decoded.
fn decode_one(v: &Vector, mut check: impl FnMut(Packet<'_>)) {
    let d = &v.decoded;
    assert_eq!(int(&d["lPacketSize"]) as usize, v.bytes.len(), "{}", v.name);
    // The type field as the JSON names it.
    if let Some(t) = d.get("type") {
        assert_eq!(
            i32::from_le_bytes(v.bytes[4..8].try_into().unwrap()) as i64,
            int(t),
            "{}",
            v.name
        );
    }
    let mut decoder = EmsconDecoder::new();
    let mut n = 0;
    decoder.feed(&v.bytes, |p| match p {
        Decoded::Packet(p) => {
            n += 1;
            check(p);
        }
        Decoded::Desync { size } => panic!("{}: desync at size {size}", v.name),
    });
    assert_eq!(n, 1, "{}", v.name);
    let c = decoder.counters();
    assert_eq!((c.bad_packets, c.skipped_packets), (0, 0), "{}", v.name);
}

fn check_multi_meas(v: &Vector) {
    let d = &v.decoded;
    let mut got = None;
    decode_one(v, |p| match p {
        Packet::MultiMeasResult(r) => got = Some((r.header, r.points().collect::<Vec<_>>())),
        other => panic!("{}: {other:?}", v.name),
    });
    let (header, points) = got.unwrap();
    assert_eq!(
        header,
        MultiMeasHeader {
            status: int(&d["status"]) as i32,
            meas_mode: int(&d["measMode"]) as i32,
            is_try_mode: int(&d["bIsTryMode"]) as i32,
            temperature: float(&d["dTemperature"]),
            pressure: float(&d["dPressure"]),
            humidity: float(&d["dHumidity"]),
        }
    );
    let want: Vec<MeasValue> = d["data"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| MeasValue {
            status: int(&p["status"]) as i32,
            time1: int(&p["lTime1"]) as i32,
            time2: int(&p["lTime2"]) as i32,
            value: Vector3::new(float(&p["dVal1"]), float(&p["dVal2"]), float(&p["dVal3"])),
        })
        .collect();
    assert_eq!(int(&d["lNumberOfResults"]) as usize, want.len());
    assert_eq!(points, want);
    let mut out = [0u8; 512];
    let n = encode_multi_meas_result(&header, &want, &mut out).unwrap();
    assert_eq!(out[..n], v.bytes[..], "{}", v.name);
}

fn check_error(v: &Vector) {
    let (command, status) = (
        int(&v.decoded["command"]) as i32,
        int(&v.decoded["status"]) as i32,
    );
    decode_one(v, |p| assert_eq!(p, Packet::Error { command, status }));
    assert_eq!(encode_error_response(command, status)[..], v.bytes[..]);
}

fn check_status_change(v: &Vector) {
    let change = int(&v.decoded["systemStatusChange"]) as i32;
    decode_one(v, |p| assert_eq!(p, Packet::SystemStatusChange { change }));
    assert_eq!(encode_system_status_change(change)[..], v.bytes[..]);
}

#[test]
fn every_emscon_vector_decodes_and_re_encodes_byte_exact() {
    let all = vectors("emscon-tpi");
    for v in &all {
        match v.name.split(' ').next().unwrap() {
            "MultiMeasResultT," => check_multi_meas(v),
            "ErrorResponseT" => check_error(v),
            "SystemStatusChangeT" => check_status_change(v),
            // A new vector must get its check here, not pass unseen.
            other => panic!("no check for vector {other:?} ({})", v.name),
        }
    }
    assert_eq!(all.len(), 3);
}

/// Every packet the client sends during a start-up against the simulated
/// tracker and the first status poll.
fn client_packets() -> Vec<Vec<u8>> {
    let mut client = EmsconClient::new(EmsconSettings::default());
    let mut server = EmsconServer::new();
    client.connected(Timestamp(0));
    let mut sent = Vec::new();
    let mut ready = false;
    for now_ms in [0i64, 250] {
        let now = Timestamp(now_ms * 1_000_000);
        let _ = client.tick(now);
        loop {
            let out = client.pending().to_vec();
            if out.is_empty() {
                break;
            }
            sent.extend_from_slice(&out);
            client.consumed(out.len());
            server.feed(&out);
            let answer = server.pending().to_vec();
            server.consumed(answer.len());
            client.feed(&answer, now, |e| ready |= e == EmsconEvent::Ready);
        }
    }
    assert!(ready);
    let mut framer = Framer::new();
    let mut packets = Vec::new();
    framer.feed(&sent, |f| match f {
        Frame::Packet(p) => packets.push(p.to_vec()),
        Frame::Desync { size } => panic!("client sent size {size}"),
    });
    packets
}

#[test]
fn the_clients_commands_are_the_notes_vectors() {
    let packets = client_packets();
    let code = |p: &Vec<u8>| i32::from_le_bytes(p[8..12].try_into().unwrap());
    let codes: Vec<i32> = packets.iter().map(code).collect();
    let mut want: Vec<i32> = STARTUP.iter().map(|c| c.code()).collect();
    want.push(Command::GetMeasurementStatusInfo.code());
    assert_eq!(codes, want);
    // tracker.md section 1.6, as the notes print them.
    for (command, bytes) in [
        (Command::StartMeasurement, "0c000000 00000000 31000000"),
        (
            Command::SetMeasurementMode,
            "10000000 00000000 18000000 01000000",
        ),
        (
            Command::GetMeasurementStatusInfo,
            "0c000000 00000000 7a000000",
        ),
    ] {
        let sent = packets.iter().find(|p| code(p) == command.code()).unwrap();
        assert_eq!(*sent, hex(bytes), "{command:?}");
    }
    // The rest of the sequence, from the header's layouts: SetUnits (m,
    // rad, deg C, mbar, RH), continuous time every 10 ms without end,
    // RHR, system settings (refraction from the weather station, no
    // transformations, keep last position, unsolicited messages and
    // reflector positions on).
    let by = |c: Command| packets.iter().find(|p| code(p) == c.code()).unwrap();
    assert_eq!(
        *by(Command::SetUnits),
        hex("20000000 00000000 05000000 00000000 00000000 00000000 00000000 00000000")
    );
    assert_eq!(*by(Command::Initialize), hex("0c000000 00000000 07000000"));
    assert_eq!(
        *by(Command::SetContinuousTimeModeParams),
        hex("1c000000 00000000 1e000000 0a000000 00000000 00000000 00000000")
    );
    assert_eq!(
        *by(Command::SetCoordinateSystemType),
        hex("10000000 00000000 1a000000 00000000")
    );
    assert_eq!(
        *by(Command::SetSystemSettings),
        hex(
            "30000000 00000000 2f000000 02000000 00000000 00000000 01000000 01000000 01000000 00000000 00000000 00000000"
        )
    );
}
