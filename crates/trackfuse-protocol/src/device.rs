//! One AHRS decoder for every `ahrs.protocol`: what the daemon's serial
//! reader and `trackfuse decode` both drive, so a capture decodes offline
//! exactly as it would live.
//!
//! Each protocol's own decoder stays in its module; this enum only gives
//! them one shape: bytes in, [`DeviceSample`]s out (in b after the
//! mounting, with the device's time if it sends one), and the counters in
//! the terms of `decode`'s summary line ([`DecoderCounters`]).

use std::fmt;

use nalgebra::Matrix3;
use trackfuse_core::mounting::Mounting;

use crate::ahrs::{DecoderCounters, DeviceSample, DeviceTime};
use crate::ahrs_text::{AhrsTextDecoder, DeviceMounting, encode_ahrs_line};
use crate::line::MAX_LINE_LEN;
use crate::vectornav::{BinaryAttitude, ENCODED_BINARY_CAP, VectorNavDecoder, VectorNavEncoder};
use crate::witmotion::{WitAdapter, WitAssembler, WitFramer, WitSample};
use crate::xsens::{EncodeOptions as XsensEncodeOptions, XsensDecoder, encode_mtdata2};
use trackfuse_core::samples::AhrsSample;
use trackfuse_core::time::Timestamp;

/// Tracker protocols by their config names (`docs/protocols.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum TrackerProtocol {
    Text,
    Emscon,
}

impl TrackerProtocol {
    pub const ALL: [TrackerProtocol; 2] = [TrackerProtocol::Text, TrackerProtocol::Emscon];

    pub fn as_str(self) -> &'static str {
        match self {
            TrackerProtocol::Text => "text",
            TrackerProtocol::Emscon => "emscon",
        }
    }

    /// The protocol with this config name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.as_str() == name)
    }
}

impl fmt::Display for TrackerProtocol {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// AHRS protocols by their config names (`docs/protocols.md`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum AhrsProtocol {
    Text,
    XsensMtData2,
    VectorNav,
    WitMotion,
}

impl AhrsProtocol {
    pub const ALL: [AhrsProtocol; 4] = [
        AhrsProtocol::Text,
        AhrsProtocol::XsensMtData2,
        AhrsProtocol::VectorNav,
        AhrsProtocol::WitMotion,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            AhrsProtocol::Text => "text",
            AhrsProtocol::XsensMtData2 => "xsens-mtdata2",
            AhrsProtocol::VectorNav => "vectornav",
            AhrsProtocol::WitMotion => "witmotion",
        }
    }

    /// The protocol with this config name.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.as_str() == name)
    }

    /// How the device's axes usually sit when nothing else is configured:
    /// `text` rfu (b itself), Xsens flu, VectorNav frd, WIT-motion rfu (the
    /// WT901 and JY61 datasheets; other WIT models differ).
    pub fn default_mounting(self) -> Mounting {
        match self {
            AhrsProtocol::Text | AhrsProtocol::WitMotion => Mounting::Rfu,
            AhrsProtocol::XsensMtData2 => Mounting::Flu,
            AhrsProtocol::VectorNav => Mounting::Frd,
        }
    }
}

impl fmt::Display for AhrsProtocol {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An AHRS decoder of any supported protocol.
///
/// One lives per AHRS source for the life of the process, so the variants'
/// different sizes (a frame buffer each) cost nothing worth a box.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone)]
pub enum AhrsDecoder {
    /// `text`: lines with the device's own time.
    Text(AhrsTextDecoder),
    /// `witmotion`: 11-byte packets, no device time.
    Wit(WitDecoder),
    /// `vectornav`: ASCII sentences and binary packets on one port.
    VectorNav(VectorNavDecoder),
    /// `xsens-mtdata2`: Xbus frames, the device's SampleTimeFine.
    Xsens(XsensDecoder),
}

/// The three WIT-motion stages together.
#[derive(Debug, Clone)]
pub struct WitDecoder {
    framer: WitFramer,
    assembler: WitAssembler,
    adapter: WitAdapter,
    /// Samples whose attitude was unusable (a degenerate quaternion).
    unusable: u64,
}

/// Hands on a WIT sample with a usable attitude, counts one without.
fn emit(
    adapter: &WitAdapter,
    unusable: &mut u64,
    wit: WitSample,
    f: &mut impl FnMut(DeviceSample),
) {
    match adapter.to_ahrs(&wit, Timestamp(0)) {
        Some(sample) => f(DeviceSample {
            sample,
            time: DeviceTime::None,
        }),
        None => *unusable += 1,
    }
}

impl AhrsDecoder {
    /// A decoder for `protocol` with the mounting `c_s_b`. `gravity`
    /// (m/s^2) is what a device's free acceleration gets back.
    pub fn new(protocol: AhrsProtocol, c_s_b: Matrix3<f64>, gravity: f64) -> Self {
        match protocol {
            AhrsProtocol::XsensMtData2 => AhrsDecoder::Xsens(XsensDecoder::new(c_s_b, gravity)),
            AhrsProtocol::WitMotion => AhrsDecoder::Wit(WitDecoder {
                framer: WitFramer::new(),
                assembler: WitAssembler::new(),
                adapter: WitAdapter::new(c_s_b),
                unusable: 0,
            }),
            AhrsProtocol::VectorNav => AhrsDecoder::VectorNav(VectorNavDecoder::new(c_s_b)),
            AhrsProtocol::Text => AhrsDecoder::Text(AhrsTextDecoder::new(c_s_b)),
        }
    }

    /// The protocol's config name, for log lines.
    pub fn protocol_name(&self) -> &'static str {
        match self {
            AhrsDecoder::Text(_) => AhrsProtocol::Text.as_str(),
            AhrsDecoder::Wit(_) => AhrsProtocol::WitMotion.as_str(),
            AhrsDecoder::VectorNav(_) => AhrsProtocol::VectorNav.as_str(),
            AhrsDecoder::Xsens(_) => AhrsProtocol::XsensMtData2.as_str(),
        }
    }

    /// Feeds bytes cut anywhere; `f` gets every sample completed by them.
    pub fn feed(&mut self, bytes: &[u8], mut f: impl FnMut(DeviceSample)) {
        match self {
            AhrsDecoder::Text(d) => d.feed(bytes, |sample| {
                f(DeviceSample {
                    sample,
                    time: DeviceTime::Clock(sample.t),
                })
            }),
            AhrsDecoder::Wit(w) => {
                let WitDecoder {
                    framer,
                    assembler,
                    adapter,
                    unusable,
                } = w;
                framer.feed(bytes, |packet| {
                    if let Some(wit) = assembler.push(packet) {
                        emit(adapter, unusable, wit, &mut f);
                    }
                });
            }
            AhrsDecoder::VectorNav(d) => d.feed(bytes, f),
            AhrsDecoder::Xsens(d) => d.feed(bytes, f),
        }
    }

    /// The end of the input: a sample still being assembled is completed
    /// if it can be (a WIT burst, a text line without its line end).
    pub fn finish(&mut self, mut f: impl FnMut(DeviceSample)) {
        match self {
            AhrsDecoder::Text(d) => {
                if let Some(sample) = d.finish() {
                    f(DeviceSample {
                        sample,
                        time: DeviceTime::Clock(sample.t),
                    })
                }
            }
            AhrsDecoder::Wit(w) => {
                if let Some(s) = w.assembler.finish() {
                    emit(&w.adapter, &mut w.unusable, s, &mut f);
                }
            }
            AhrsDecoder::VectorNav(d) => d.finish(f),
            AhrsDecoder::Xsens(d) => d.finish(f),
        }
    }

    /// Forgets a partial frame (the device went away).
    pub fn reset(&mut self) {
        match self {
            AhrsDecoder::Text(d) => d.reset(),
            AhrsDecoder::Wit(w) => {
                w.framer.reset();
                let _ = w.assembler.finish();
            }
            AhrsDecoder::VectorNav(d) => d.reset(),
            AhrsDecoder::Xsens(d) => d.reset(),
        }
    }

    /// What was decoded, skipped and refused so far.
    pub fn counters(&self) -> DecoderCounters {
        match self {
            AhrsDecoder::Text(d) => {
                let c = d.counters();
                DecoderCounters {
                    bytes: c.bytes,
                    frames: c.decoded + c.comments + c.blank,
                    bad_frames: c.errors(),
                    skipped_frames: c.comments,
                    skipped_bytes: 0,
                    samples: c.decoded,
                }
            }
            AhrsDecoder::Wit(w) => {
                let f = w.framer.counters();
                let a = w.assembler.counters();
                DecoderCounters {
                    bytes: f.bytes,
                    frames: f.packets,
                    bad_frames: f.bad_checksum,
                    skipped_frames: a.incomplete + w.unusable,
                    skipped_bytes: f.skipped_bytes,
                    samples: a.samples - w.unusable,
                }
            }
            AhrsDecoder::VectorNav(d) => *d.counters(),
            AhrsDecoder::Xsens(d) => *d.counters(),
        }
    }
}

/// The longest frame any [`AhrsEncoder`] writes for one sample.
pub const MAX_DEVICE_FRAME: usize = 512;

/// What a device of each protocol sends for a body sample: the other half
/// of [`AhrsDecoder`], used by the simulated devices (and by the tests that
/// decode what a device encoded from a known attitude).
#[derive(Debug, Clone)]
pub struct AhrsEncoder {
    protocol: AhrsProtocol,
    c_s_b: Matrix3<f64>,
    text: DeviceMounting,
    wit: WitAdapter,
    vectornav: VectorNavEncoder,
    /// Frames written, the device's packet counter.
    counter: u64,
}

impl AhrsEncoder {
    /// An encoder for a device of `protocol` mounted with `c_s_b`.
    pub fn new(protocol: AhrsProtocol, c_s_b: Matrix3<f64>) -> Self {
        Self {
            protocol,
            c_s_b,
            text: DeviceMounting::new(c_s_b),
            wit: WitAdapter::new(c_s_b),
            vectornav: VectorNavEncoder::new(c_s_b),
            counter: 0,
        }
    }

    /// The frame(s) of one sample at device time `body.t` into `out`;
    /// returns the length, 0 if the sample cannot be encoded (a value out
    /// of the protocol's range or not finite).
    pub fn encode(&mut self, body: &AhrsSample, out: &mut [u8; MAX_DEVICE_FRAME]) -> usize {
        self.counter += 1;
        match self.protocol {
            // SampleTimeFine is the simulation's time in 100 us ticks
            // (wrapping at 2^32 as an MTi-600 does), the counter the
            // frame count.
            AhrsProtocol::XsensMtData2 => {
                let ticks = (body.t.0.max(0) / 100_000) as u64;
                encode_mtdata2(
                    out,
                    body,
                    &self.c_s_b,
                    ticks as u32,
                    self.counter as u16,
                    &XsensEncodeOptions::default(),
                )
            }
            // Binary: it carries the device's time (TimeStartup, here the
            // simulation's time since its start).
            AhrsProtocol::VectorNav => {
                let mut b = [0u8; ENCODED_BINARY_CAP];
                match self
                    .vectornav
                    .binary(body, BinaryAttitude::Quaternion, &mut b)
                {
                    Ok(n) => {
                        out[..n].copy_from_slice(&b[..n]);
                        n
                    }
                    Err(_) => 0,
                }
            }
            AhrsProtocol::WitMotion => {
                let mut b = [0u8; 33];
                let n = self.wit.encode(body, true, &mut b);
                out[..n].copy_from_slice(&b[..n]);
                n
            }
            _ => {
                let device = self.text.to_device(body);
                let mut b = [0u8; MAX_LINE_LEN + 1];
                match encode_ahrs_line(&device, true, &mut b) {
                    Ok(n) => {
                        out[..n].copy_from_slice(&b[..n]);
                        n
                    }
                    Err(_) => 0,
                }
            }
        }
    }

    /// Whether the frames are lines (the pty writer ends a line cut by a
    /// short write before the next one).
    pub fn is_text(&self) -> bool {
        self.protocol == AhrsProtocol::Text
    }
}
