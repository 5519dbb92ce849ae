//! Leica emScon TPI, binary (`tracker.protocol = "emscon"`): the raw C
//! structs of Leica's `ES_C_API_Def.h` over TCP (port 700), little-endian,
//! `#pragma pack(4)` (doubles 4-aligned, so no padding after three `i32`),
//! every packet `{ i32 lPacketSize (total, header included), i32 type }`
//! first (`docs/protocol-emscon.md`, "Sources and struct reference";
//! `docs/protocol-emscon.md`). Offsets are written out explicitly, never
//! through `repr(C)`.
//!
//! Three pure parts, fed with byte slices cut anywhere, no sockets, no
//! clocks (the caller passes `now`), no allocation; one file each, all
//! re-exported here (`emscon::EmsconClient`, not `emscon::client::...`):
//!
//! - `wire.rs`: [`Framer`] and [`EmsconDecoder`]: the size-prefixed
//!   framing into one fixed buffer of [`BUFFER_LEN`] bytes, and the
//!   decoding of the packets the daemon uses; the packet layouts, their
//!   encoders and the protocol's numbers. A size below 8 or above
//!   [`MAX_PACKET_LEN`] makes the stream unframeable: TCP has no frame
//!   marks to resynchronise on, so the decoder reports [`Frame::Desync`]
//!   once and ignores the rest until [`Framer::reset`] (the caller
//!   reconnects). A well-formed packet larger than the buffer is skipped by
//!   its size, never buffered.
//! - `client.rs`: [`EmsconClient`]: the daemon's session: the start-up
//!   sequence, one command at a time, then points as fixes, beam-break
//!   detection (unsolicited error packets, the polled `ReflectorFound` bit)
//!   and the re-arm.
//! - `server.rs`: [`EmsconServer`]: the simulated tracker's side,
//!   answering commands and streaming points, with a beam-broken flag for
//!   occlusions.
//!
//! The client and the server depend on the wire format only, never on
//! each other (their tests join them).
//!
//! What the notes mark UNCERTAIN (no capture from a live tracker exists:
//! the layouts come from the SDK header and two open-source clients) and
//! the behaviour chosen for each is in `docs/protocol-emscon.md`.

mod client;
mod server;
mod wire;

pub use client::{
    BeamBreak, ClientCounters, ClientPhase, EmsconClient, EmsconEvent, EmsconSettings, REARM,
    STARTUP, STATUS_TIMEOUT,
};
pub use server::{BEAM_BREAK_ERROR, EmsconServer, SERVER_OUT_LEN, ServerCounters, ServerView};
pub use wire::{
    BUFFER_LEN, CS_RHR, Command, CommandPacket, Decoded, DecoderCounters, EmsconDecoder, Frame,
    FrameCounters, Framer, HEADER_LEN, MAX_COMMAND_LEN, MAX_PACKET_LEN, MAX_POINTS, MEAS_ALL_OK,
    MEAS_VALUE_LEN, MEAS_VALUE2_LEN, MODE_CONTINUOUS_TIME, MULTI_HEADER_LEN, MeasValue,
    MultiMeasHeader, MultiMeasResult, Packet, STATUS_OK, SystemSettings, data_type, decode_packet,
    encode_command_answer, encode_error_response, encode_measurement_status_info,
    encode_multi_meas_result, encode_system_status_change, msi, ssc,
};
