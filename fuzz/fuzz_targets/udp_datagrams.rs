#![no_main]
//! Everything the daemon decodes from a UDP datagram: subscription
//! requests (through the subscription table, as the publisher does, plain
//! and with a key), pose telegrams (`listen`), cookie replies, their
//! authenticated forms, and SICK messages. No panic.

use libfuzzer_sys::fuzz_target;
use std::net::SocketAddr;
use trackfuse_protocol::core::time::Timestamp;
use trackfuse_protocol::auth::AuthKey;
use trackfuse_protocol::sick;
use trackfuse_protocol::subscriptions::{SubscriptionParams, SubscriptionTable};
use trackfuse_protocol::telegram::{CookieReply, PoseTelegram, SubscriptionRequest};

fuzz_target!(|data: &[u8]| {
    let key = AuthKey::new([9; 32]);
    let _ = PoseTelegram::decode(data);
    let _ = SubscriptionRequest::decode(data);
    let _ = CookieReply::decode(data);
    let _ = PoseTelegram::decode_authenticated(data, &key);
    let _ = SubscriptionRequest::decode_authenticated(data, &key);
    let _ = CookieReply::decode_authenticated(data, &key);
    let _ = sick::decode_result(data);
    let _ = sick::decode_odometry(data);
    let from: SocketAddr = "127.0.0.1:40000".parse().unwrap();
    let mut table = SubscriptionTable::new(&SubscriptionParams::default(), [7; 16]);
    let _ = table.on_datagram(Timestamp(1_000_000_000), from, data);
    let keyed = SubscriptionParams {
        auth_key: Some(key),
        ..SubscriptionParams::default()
    };
    let mut table = SubscriptionTable::new(&keyed, [7; 16]);
    let _ = table.on_datagram(Timestamp(1_000_000_000), from, data);
});
