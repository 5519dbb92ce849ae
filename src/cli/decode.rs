//! `trackfuse decode --protocol NAME [--input FILE] [--mounting M]
//! [--rate-hz R] [--gravity G]`: a raw device capture into replay rows on
//! stdout (`docs/trackfuse.1.md`, `docs/protocols.md`), the counterpart of gpsd's
//! gpsdecode. It drives the same decoders as the daemon, so a capture
//! decodes here exactly as it would live.
//!
//! AHRS protocols give `A.csv` rows, the tracker's `emscon` gives `T.csv`
//! rows. Damaged frames are counted and skipped; the exit code is 0
//! whenever the input could be read, and stderr ends with
//! `decoded N samples, B bad frames, S skipped frames`.
//!
//! The input may also be a capture the daemon recorded (`[record] raw`,
//! `files::capture`): its reads are decoded in order, and where the
//! device was closed or the connection lost the decoder starts afresh,
//! as the daemon's did. A tracker capture of the `text` protocol decodes
//! too (into T.csv rows in mm, from the unit its header names).

use std::io::{self, BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

use crate::config::Bounds;
use crate::error::CliError;
use crate::files::capture::{Capture, CaptureEvent, CaptureSource, is_capture, read_capture};
use crate::files::{AhrsWriter, TrackerWriter};
use trackfuse_core::mounting::Mounting;
use trackfuse_core::samples::{AhrsSample, TrackerReport};
use trackfuse_core::time::Timestamp;
use trackfuse_protocol::ahrs::{DecoderCounters, DeviceSample, DeviceTime, G0};
use trackfuse_protocol::device::AhrsDecoder;
use trackfuse_protocol::device::{AhrsProtocol, TrackerProtocol};
use trackfuse_protocol::emscon::{Decoded, EmsconDecoder, Packet};
use trackfuse_protocol::tracker_text::LengthUnit;
use trackfuse_protocol::tracker_text::TrackerTextDecoder;

#[derive(Debug, clap::Args)]
pub struct DecodeArgs {
    /// The device protocol: text, xsens-mtdata2, vectornav, witmotion (AHRS,
    /// A.csv rows) or emscon (tracker, T.csv rows).
    #[arg(long)]
    pub protocol: String,
    /// The raw capture; stdin when not given.
    #[arg(long)]
    pub input: Option<PathBuf>,
    /// How the device's axes sit on the vehicle: rfu, flu, frd or a 3x3
    /// matrix by rows (C_s^b); default: the protocol's.
    #[arg(long, value_parser = crate::config::parse_mounting)]
    pub mounting: Option<Mounting>,
    /// Sample rate for devices without their own time: t_s is the packet
    /// counter (or the sample index) divided by it; [0.1, 100000] Hz.
    #[arg(long, default_value_t = 100.0, value_parser = super::number_in(RATE_HZ))]
    pub rate_hz: f64,
    /// Gravity added back to a free acceleration, [0, 20] m/s^2.
    #[arg(long, default_value_t = G0, value_parser = super::number_in(GRAVITY))]
    pub gravity: f64,
}

/// `--rate-hz`: from a WIT-motion's slowest output to far above any AHRS.
pub const RATE_HZ: Bounds = Bounds::closed(0.1, 100_000.0, "Hz");

/// `--gravity`.
pub const GRAVITY: Bounds = Bounds::closed(0.0, 20.0, "m/s^2");

/// Read size: large enough to be quick, small enough that a pipe from a
/// live device shows rows as they come.
const CHUNK: usize = 64 * 1024;

pub fn run(args: &DecodeArgs) -> Result<(), CliError> {
    // Checked by the parser already; also for arguments built in code.
    for (flag, value, bounds) in [
        ("--rate-hz", args.rate_hz, RATE_HZ),
        ("--gravity", args.gravity, GRAVITY),
    ] {
        if !bounds.contains(value) {
            return Err(CliError::Usage(format!(
                "{flag} {value}: out of range; expected {}",
                bounds.describe()
            )));
        }
    }
    let reader: Box<dyn Read> = match &args.input {
        Some(path) => Box::new(
            std::fs::File::open(path)
                .map_err(|e| CliError::Usage(format!("{}: cannot open: {e}", path.display())))?,
        ),
        None => Box::new(io::stdin().lock()),
    };
    let source = args
        .input
        .as_ref()
        .map_or_else(|| "stdin".to_string(), |p| p.display().to_string());
    let mut reader = BufReader::with_capacity(CHUNK, reader);
    let head = reader
        .fill_buf()
        .map_err(|e| CliError::Runtime(anyhow::anyhow!("{source}: cannot read: {e}")))?;
    let mut input = if is_capture(head) {
        let capture =
            read_capture(&mut reader, Path::new(&source)).map_err(|e| CliError::Input(vec![e]))?;
        if capture.protocol != args.protocol {
            return Err(CliError::Usage(format!(
                "{source}: a capture of the {} protocol ({}), not {}",
                capture.protocol,
                capture.source.as_str(),
                args.protocol
            )));
        }
        Input::Capture(capture)
    } else {
        Input::Raw(Box::new(reader))
    };
    if let Input::Capture(c) = &input
        && c.source == CaptureSource::Tracker
        && args.protocol == TrackerProtocol::Text.as_str()
    {
        let unit = capture_unit(c, &source)?;
        return decode_tracker_text(unit, &mut input, &source);
    }
    if args.protocol == TrackerProtocol::Emscon.as_str() {
        return decode_emscon(args, &mut input, &source);
    }
    match AhrsProtocol::ALL
        .into_iter()
        .find(|p| p.as_str() == args.protocol)
    {
        Some(protocol) => decode_ahrs(args, protocol, &mut input, &source),
        None => Err(CliError::Usage(format!(
            "--protocol {:?}: expected one of {}",
            args.protocol,
            protocol_names().join(", ")
        ))),
    }
}

/// What is decoded: raw bytes, or a capture's reads.
enum Input {
    Raw(Box<dyn Read>),
    Capture(Capture),
}

/// A piece of the input: bytes, or a break where the device was closed
/// or the connection lost (a capture's `open` and `close` records).
enum Piece<'a> {
    Bytes(&'a [u8]),
    Break,
}

/// The length unit of a tracker capture of the `text` protocol, from its
/// header's `unit` line (mm when there is none).
fn capture_unit(c: &Capture, source: &str) -> Result<LengthUnit, CliError> {
    match c.comments.iter().find_map(|l| l.strip_prefix("unit ")) {
        None | Some("mm") => Ok(LengthUnit::Millimetre),
        Some("m") => Ok(LengthUnit::Metre),
        Some(other) => Err(CliError::Usage(format!(
            "{source}: unit {other:?} in the header: expected mm or m"
        ))),
    }
}

/// A tracker capture of the `text` protocol into T.csv rows (times as
/// the tracker sent them).
fn decode_tracker_text(unit: LengthUnit, input: &mut Input, source: &str) -> Result<(), CliError> {
    let mut decoder = TrackerTextDecoder::new(unit);
    let stdout = io::stdout().lock();
    let mut writer = match TrackerWriter::new(stdout) {
        Ok(w) => w,
        Err(e) => return write_failed(e),
    };
    let mut rows = 0u64;
    let mut write_error: Option<io::Error> = None;
    read_all(input, source, |piece| match piece {
        Piece::Bytes(bytes) => decoder.feed(bytes, |r| {
            rows += 1;
            if write_error.is_none()
                && let Err(e) = writer.write(&r)
            {
                write_error = Some(e);
            }
        }),
        Piece::Break => decoder.reset(),
    })?;
    let flushed = writer.flush();
    if let Some(e) = write_error.or(flushed.err()) {
        return write_failed(e);
    }
    let c = decoder.counters();
    summary(&DecoderCounters {
        samples: rows,
        bad_frames: c.errors(),
        skipped_frames: c.comments,
        ..DecoderCounters::default()
    });
    Ok(())
}

fn protocol_names() -> Vec<&'static str> {
    let mut names: Vec<&str> = AhrsProtocol::ALL.iter().map(|p| p.as_str()).collect();
    names.push(TrackerProtocol::Emscon.as_str());
    names
}

/// Gives decoded samples their `t_s` (`docs/protocols.md`): the
/// device's own time, else its packet counter over the rate, else the
/// sample index over the rate.
struct Timing {
    rate_hz: f64,
    index: u64,
    /// Samples whose counter over the rate is no time stamp (beyond 292
    /// years): left out and counted as bad frames.
    untimed: u64,
}

impl Timing {
    fn time_of(&mut self, d: &DeviceSample) -> Option<Timestamp> {
        let t = match d.time {
            DeviceTime::Clock(t) => Some(t),
            DeviceTime::Counter(c) => seconds_over_rate(c, self.rate_hz),
            DeviceTime::None => seconds_over_rate(self.index, self.rate_hz),
        };
        self.index += 1;
        if t.is_none() {
            self.untimed += 1;
        }
        t
    }
}

/// `n / rate_hz` seconds, `None` when that is beyond what nanoseconds hold.
fn seconds_over_rate(n: u64, rate_hz: f64) -> Option<Timestamp> {
    crate::config::nanos_from_secs(n as f64 / rate_hz).map(Timestamp)
}

fn decode_ahrs(
    args: &DecodeArgs,
    protocol: AhrsProtocol,
    input: &mut Input,
    source: &str,
) -> Result<(), CliError> {
    let mounting = args.mounting.unwrap_or_else(|| protocol.default_mounting());
    let mut decoder = AhrsDecoder::new(protocol, mounting.c_s_b(), args.gravity);
    let stdout = io::stdout().lock();
    let mut writer = match AhrsWriter::new(stdout) {
        Ok(w) => w,
        Err(e) => return write_failed(e),
    };
    let mut timing = Timing {
        rate_hz: args.rate_hz,
        index: 0,
        untimed: 0,
    };
    let mut write_error: Option<io::Error> = None;
    let mut write = |d: DeviceSample, writer: &mut AhrsWriter<_>| {
        if write_error.is_some() {
            return;
        }
        let Some(t) = timing.time_of(&d) else {
            return;
        };
        let sample = AhrsSample { t, ..d.sample };
        if let Err(e) = writer.write(&sample) {
            write_error = Some(e);
        }
    };
    read_all(input, source, |piece| match piece {
        Piece::Bytes(bytes) => decoder.feed(bytes, |d| write(d, &mut writer)),
        // A partial frame before the device went is dropped, as live.
        Piece::Break => decoder.reset(),
    })?;
    decoder.finish(|d| write(d, &mut writer));
    let flushed = writer.flush();
    if let Some(e) = write_error.or(flushed.err()) {
        return write_failed(e);
    }
    let mut counters = decoder.counters();
    counters.samples -= timing.untimed.min(counters.samples);
    counters.bad_frames += timing.untimed;
    summary(&counters);
    Ok(())
}

/// Reads `input` to its end in chunks (a capture: read by read), handing
/// each to `feed`.
fn read_all(
    input: &mut Input,
    source: &str,
    mut feed: impl FnMut(Piece<'_>),
) -> Result<(), CliError> {
    let input = match input {
        Input::Capture(c) => {
            for r in &c.records {
                match &r.event {
                    CaptureEvent::Data(bytes) => feed(Piece::Bytes(bytes)),
                    CaptureEvent::Open | CaptureEvent::Close => feed(Piece::Break),
                }
            }
            return Ok(());
        }
        Input::Raw(input) => input,
    };
    let mut buf = vec![0u8; CHUNK];
    loop {
        match input.read(&mut buf) {
            Ok(0) => return Ok(()),
            Ok(n) => feed(Piece::Bytes(&buf[..n])),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => {
                return Err(CliError::Runtime(anyhow::anyhow!(
                    "{source}: cannot read: {e}"
                )));
            }
        }
    }
}

/// An emScon capture (what the tracker sent) into `T.csv` rows: every
/// AllOK point a fix, every error packet a `lost` row (the daemon's view
/// of a beam break). `t_s` is the points' own time read as seconds and
/// microseconds (`lTime1`, `lTime2`; UNCERTAIN, docs/protocol-emscon.md),
/// else the point index over `--rate-hz`; a `lost` row takes the time of
/// the point before it, plus 1 us.
fn decode_emscon(args: &DecodeArgs, input: &mut Input, source: &str) -> Result<(), CliError> {
    let mut decoder = EmsconDecoder::new();
    let stdout = io::stdout().lock();
    let mut writer = match TrackerWriter::new(stdout) {
        Ok(w) => w,
        Err(e) => return write_failed(e),
    };
    let mut rows = 0u64;
    let mut points = 0u64;
    let mut desyncs = 0u64;
    // Good packets that give no row: command answers, status changes,
    // reflector positions, results with a failed status.
    let mut without_rows = 0u64;
    let mut last_t: Option<Timestamp> = None;
    let mut untimed = 0u64;
    let mut write_error: Option<io::Error> = None;
    read_all(input, source, |piece| {
        let bytes = match piece {
            Piece::Bytes(bytes) => bytes,
            // A new connection, a new session.
            Piece::Break => {
                decoder.reset();
                return;
            }
        };
        decoder.feed(bytes, |d| {
            let mut reports = [None, None];
            match d {
                Decoded::Packet(Packet::MultiMeasResult(r)) if r.header.status == 0 => {
                    for point in r.points() {
                        let index = points;
                        points += 1;
                        if point.status != 0 || !point.value.iter().all(|v| v.is_finite()) {
                            continue;
                        }
                        let t = if (0..1_000_000).contains(&point.time2) && point.time1 >= 0 {
                            Timestamp(
                                i64::from(point.time1) * 1_000_000_000
                                    + i64::from(point.time2) * 1_000,
                            )
                        } else if let Some(t) = seconds_over_rate(index, args.rate_hz) {
                            t
                        } else {
                            // No time stamp: left out, as a bad point.
                            untimed += 1;
                            continue;
                        };
                        last_t = Some(t);
                        rows += 1;
                        if write_error.is_none() {
                            let r = TrackerReport {
                                t,
                                position: Some(point.value),
                            };
                            if let Err(e) = writer.write(&r) {
                                write_error = Some(e);
                            }
                        }
                    }
                }
                Decoded::Packet(Packet::Error { .. }) => {
                    let t = Timestamp(last_t.map_or(0, |t| t.0.saturating_add(1_000)));
                    last_t = Some(t);
                    reports[0] = Some(TrackerReport { t, position: None });
                }
                Decoded::Desync { .. } => desyncs += 1,
                Decoded::Packet(_) => without_rows += 1,
            }
            for r in reports.into_iter().flatten() {
                rows += 1;
                if write_error.is_none()
                    && let Err(e) = writer.write(&r)
                {
                    write_error = Some(e);
                }
            }
        });
        // An unframeable stream: count it and try again from the next
        // bytes (a capture may be cut mid-packet at its start).
        if decoder.desynced() {
            decoder.reset();
        }
    })?;
    let flushed = writer.flush();
    if let Some(e) = write_error.or(flushed.err()) {
        return write_failed(e);
    }
    let c = decoder.counters();
    summary(&DecoderCounters {
        samples: rows,
        bad_frames: c.bad_packets + desyncs + untimed,
        skipped_frames: c.skipped_packets + without_rows,
        ..DecoderCounters::default()
    });
    Ok(())
}

/// A closed pipe (`decode ... | head`) ends the output quietly; any other
/// write error is a failure.
fn write_failed(e: io::Error) -> Result<(), CliError> {
    if e.kind() == io::ErrorKind::BrokenPipe {
        Ok(())
    } else {
        Err(CliError::Runtime(anyhow::anyhow!(
            "cannot write to stdout: {e}"
        )))
    }
}

fn summary(c: &DecoderCounters) {
    let _ = writeln!(
        io::stderr(),
        "decoded {} samples, {} bad frames, {} skipped frames",
        c.samples,
        c.bad_frames,
        c.skipped_frames
    );
}
