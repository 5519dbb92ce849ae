//! The subscription table of the UDP pose stream (`docs/udp-output.md`) as a pure state machine: the daemon feeds it the datagrams that
//! reach its listen socket and asks it, at every estimate and on its timer,
//! which destinations are due. Time is an input (monotonic nanoseconds as a
//! [`Timestamp`]); nothing here reads a clock, touches a socket or
//! allocates after construction, so every rule can be tested exactly and
//! quickly.
//!
//! Handshake: a `TFS1` subscribe with a zero or wrong cookie is answered by
//! a `TFC1` carrying the right one; the cookie is SipHash-2-4 (128-bit,
//! keyed with a random key chosen at daemon start) of the source address
//! and a 60 s time slot, accepted in its own slot and the next, so it stays
//! valid between 60 and 120 s. Only a source that can receive at its
//! address learns its cookie, so a spoofed source never gets a stream
//! started, and the table keeps no state for sources that have not proven
//! that (a flood of forged subscribes costs one MAC each and fills nothing).
//! With `output.auth_key_file` the same handshake runs on the
//! authenticated `TFSA` / `TFCA` (docs/udp-output.md, "Authenticated
//! telegrams"): a request without the key's MAC is refused in silence, and
//! a lease remembers the client's session and its last request number, so
//! a replayed request is refused too.
//!
//! Fairness and cost: one host (IP address) holds at most
//! `output.max_per_host` leases; the allow-list is checked before anything
//! else; a source is found through a hash index, and leases lapse from a
//! list kept in order of expiry, so the work per datagram does not grow
//! with the number of leases (`benches/subscriptions.rs`).
//!
//! Refusals are silent and counted ([`SubscriptionCounters`]); the returned
//! [`Event`] says what happened so the daemon can log it, rate-limited.

use std::hash::{Hash, Hasher};
use std::net::{IpAddr, SocketAddr};

use siphasher::sip::SipHasher13;
use siphasher::sip128::SipHasher24;

use crate::auth::AuthKey;
use crate::ip_network::IpNetwork;
use crate::telegram::{
    AUTH_DATAGRAM_LEN, AuthDatagram, Cookie, CookieReply, DATAGRAM_LEN, Datagram, DecodeError,
    MalformedCounters, Op, PoseTelegram, RequestId, SubscriptionRequest,
};
use trackfuse_core::fused::Mode;
use trackfuse_core::time::Timestamp;

/// Length of one cookie time slot. A cookie is accepted in the slot it was
/// issued in and in the next one, so its lifetime is between one and two
/// slots: the 60..120 s of `docs/udp-output.md`, "The live stream".
pub const COOKIE_SLOT_NS: i64 = 60_000_000_000;

/// What the daemon does with a datagram: send `datagram` (a `TFC1`, or a
/// `TFCA` with a key) back to its source, or stay silent when it is
/// `None`. The event says why.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Reply {
    pub datagram: Option<ReplyDatagram>,
    pub event: Event,
}

/// A cookie reply to send: 96 bytes (`TFC1`) or 120 (`TFCA`). Derefs to
/// its bytes.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct ReplyDatagram {
    bytes: AuthDatagram,
    len: usize,
}

impl ReplyDatagram {
    fn plain(datagram: &Datagram) -> Self {
        let mut bytes = [0u8; AUTH_DATAGRAM_LEN];
        bytes[..DATAGRAM_LEN].copy_from_slice(datagram);
        Self {
            bytes,
            len: DATAGRAM_LEN,
        }
    }

    fn authenticated(bytes: AuthDatagram) -> Self {
        Self {
            bytes,
            len: AUTH_DATAGRAM_LEN,
        }
    }

    pub fn as_bytes(&self) -> &[u8] {
        &self.bytes[..self.len]
    }
}

impl std::ops::Deref for ReplyDatagram {
    type Target = [u8];

    fn deref(&self) -> &[u8] {
        self.as_bytes()
    }
}

impl std::fmt::Debug for ReplyDatagram {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_tuple("ReplyDatagram")
            .field(&self.as_bytes())
            .finish()
    }
}

/// What a datagram did to the table.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Event {
    /// A request with the zero cookie: answered with a `TFC1`.
    CookieIssued,
    /// A wrong or expired cookie: answered with a fresh `TFC1`; an existing
    /// lease is left as it is and runs on until it lapses.
    CookieRefreshed,
    /// A new lease: telegrams (sequence from 0) start at the next `due`.
    Subscribed,
    /// An existing lease extended to `lease_s` from now.
    Renewed,
    /// The lease ended at the client's request.
    Unsubscribed,
    /// A valid request from the address of a static destination, which
    /// receives the stream anyway: nothing changes (no duplicate stream).
    StaticDestination,
    /// Refused in silence.
    Refused(Refusal),
}

/// Why a datagram was refused (no reply is sent for any of these).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Refusal {
    /// The source address is in no network of `output.allow`.
    OutsideAllow,
    /// Not a valid `TFS1` request (with a key: not a valid `TFSA`, which
    /// includes a wrong MAC and an unauthenticated `TFS1`).
    Malformed(DecodeError),
    /// A subscribe from a newcomer while `max_subscribers` leases are held.
    TableFull,
    /// A subscribe from a newcomer whose host (IP address) already holds
    /// `max_per_host` leases.
    HostFull,
    /// An unsubscribe from a source that holds no lease.
    NotSubscribed,
    /// With a key: a request of the lease's session whose number is not
    /// above the last one accepted (a replay).
    Replayed,
}

/// Counters for the daemon's log and metrics. Every datagram counts in
/// exactly one of the request counters; `lapsed` and `telegrams` count
/// what time and `due` did.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct SubscriptionCounters {
    /// `TFC1` replies to requests with the zero cookie.
    pub cookies_issued: u64,
    /// Requests with a nonzero cookie that is wrong or expired (each also
    /// answered with a fresh `TFC1`).
    pub bad_cookie: u64,
    /// New leases.
    pub subscribed: u64,
    /// Leases renewed before they lapsed.
    pub renewed: u64,
    /// Leases ended by an unsubscribe.
    pub unsubscribed: u64,
    /// Requests from static destinations' addresses (valid, no effect).
    pub static_requests: u64,
    /// Refused: source outside `output.allow`.
    pub outside_allow: u64,
    /// Refused: malformed request, by kind (with a key, `bad_mac` counts
    /// forged ones and `unauthenticated` plain `TFS1`).
    pub malformed: MalformedCounters,
    /// Refused: newcomer while the table is full.
    pub table_full: u64,
    /// Refused: newcomer whose host holds `max_per_host` leases.
    pub host_full: u64,
    /// Refused: unsubscribe without a lease.
    pub not_subscribed: u64,
    /// Refused: a replayed authenticated request.
    pub replayed: u64,
    /// Leases that ran out without a renewal.
    pub lapsed: u64,
    /// Telegrams handed out by [`SubscriptionTable::due`].
    pub telegrams: u64,
}

impl SubscriptionCounters {
    /// Every refused request, whatever the reason.
    pub fn refused(&self) -> u64 {
        self.outside_allow
            + self.malformed.total()
            + self.table_full
            + self.host_full
            + self.not_subscribed
            + self.replayed
    }
}

/// One telegram to send: encode the estimate's telegram with this
/// sequence number and bit 0, and send it to `addr`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dispatch {
    /// Where to send (the address the subscription came from, exactly as
    /// the socket reported it, or the configured static address).
    pub addr: SocketAddr,
    pub sequence: u32,
    /// Flag bit 0 for this destination.
    pub reacquired: bool,
    /// With a key: the session of the client the lease belongs to, for
    /// [`PoseTelegram::encode_authenticated`]; 0 for a static destination
    /// and without a key.
    pub session: u64,
}

impl Dispatch {
    /// Puts this destination's sequence number and bit 0 into `telegram`.
    pub fn apply(&self, telegram: &mut PoseTelegram) {
        telegram.sequence = self.sequence;
        telegram.flags.reacquired = self.reacquired;
    }
}

/// Whether a destination is configured or subscribed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DestinationKind {
    /// From `output.destinations`: never lapses.
    Static,
    /// A subscriber whose lease lapses at this time unless renewed.
    Leased { expires: Timestamp },
}

/// A read-only view of one destination, for status lines.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DestinationInfo {
    pub addr: SocketAddr,
    pub kind: DestinationKind,
    /// The sequence number of the next telegram.
    pub next_sequence: u32,
    pub last_sent: Option<Timestamp>,
}

/// An address as the table compares it: an IPv4 address and its
/// IPv4-mapped IPv6 form (what a dual-stack socket reports) are the same
/// peer; the IPv6 flow label is not part of the identity, the scope is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct AddrKey {
    ip: [u8; 16],
    port: u16,
    scope: u32,
}

impl AddrKey {
    fn of(addr: SocketAddr) -> Self {
        match addr {
            SocketAddr::V4(a) => Self {
                ip: a.ip().to_ipv6_mapped().octets(),
                port: a.port(),
                scope: 0,
            },
            SocketAddr::V6(a) => Self {
                ip: a.ip().octets(),
                port: a.port(),
                scope: a.scope_id(),
            },
        }
    }

    /// The host: the address without the port.
    fn host(&self) -> HostKey {
        HostKey {
            ip: self.ip,
            scope: self.scope,
        }
    }
}

/// One host for `max_per_host`: an IP address (IPv4 as mapped) and, for a
/// link-local IPv6 address, its scope.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct HostKey {
    ip: [u8; 16],
    scope: u32,
}

/// No slot (the end of the expiry list).
const NIL: u32 = u32::MAX;

#[derive(Debug, Clone, Copy)]
struct Destination {
    addr: SocketAddr,
    key: AddrKey,
    /// Lapse time of the lease; `None` for a static destination.
    expires: Option<Timestamp>,
    /// Sequence number of the next telegram.
    sequence: u32,
    last_sent: Option<Timestamp>,
    /// Mode of the last telegram sent here (for bit 0).
    last_mode: Option<Mode>,
    /// The position jumped (see [`SubscriptionTable::note_jump`]) since the
    /// last telegram sent here.
    jumped: bool,
    /// With a key: the session of the lease's client and the number of
    /// its last request accepted (0 and 0 otherwise).
    session: u64,
    last_request: u64,
    /// The neighbours in the expiry list (slot indices, [`NIL`] at the
    /// ends); leases only.
    earlier: u32,
    later: u32,
}

impl Destination {
    fn new(addr: SocketAddr, expires: Option<Timestamp>) -> Self {
        Self {
            addr,
            key: AddrKey::of(addr),
            expires,
            sequence: 0,
            last_sent: None,
            last_mode: None,
            jumped: false,
            session: 0,
            last_request: 0,
            earlier: NIL,
            later: NIL,
        }
    }

    fn is_due(&self, now: Timestamp, period_ns: i64) -> bool {
        self.last_sent
            .is_none_or(|t| now.0.saturating_sub(t.0) >= period_ns)
    }
}

/// A hash map of fixed capacity: open addressing with linear probing at a
/// load of at most one half, deletion by backward shift (no tombstones, so
/// it never needs a rehash). Allocates once, at construction. Keyed
/// SipHash-1-3 with a secret key, so that sources cannot choose ports that
/// collide.
#[derive(Debug, Clone)]
struct FixedMap<K, V> {
    buckets: Vec<Option<(K, V)>>,
    mask: usize,
    len: usize,
    capacity: usize,
    hash_key: (u64, u64),
}

impl<K: Copy + Eq + Hash, V: Copy> FixedMap<K, V> {
    fn with_capacity(capacity: usize, hash_key: (u64, u64)) -> Self {
        let n = (2 * capacity).max(8).next_power_of_two();
        Self {
            buckets: vec![None; n],
            mask: n - 1,
            len: 0,
            capacity,
            hash_key,
        }
    }

    fn home(&self, key: &K) -> usize {
        let mut h = SipHasher13::new_with_keys(self.hash_key.0, self.hash_key.1);
        key.hash(&mut h);
        h.finish() as usize & self.mask
    }

    /// The bucket holding `key`, if any.
    fn position(&self, key: &K) -> Option<usize> {
        let mut i = self.home(key);
        loop {
            match &self.buckets[i] {
                None => return None,
                Some((k, _)) if k == key => return Some(i),
                Some(_) => i = (i + 1) & self.mask,
            }
        }
    }

    fn get(&self, key: &K) -> Option<V> {
        self.position(key)
            .and_then(|i| self.buckets[i].map(|(_, v)| v))
    }

    /// Inserts or replaces; `false` (and nothing changed) when a new key
    /// would exceed the capacity.
    fn insert(&mut self, key: K, value: V) -> bool {
        let mut i = self.home(&key);
        loop {
            match &mut self.buckets[i] {
                Some((k, v)) if *k == key => {
                    *v = value;
                    return true;
                }
                Some(_) => i = (i + 1) & self.mask,
                slot @ None => {
                    if self.len >= self.capacity {
                        return false;
                    }
                    *slot = Some((key, value));
                    self.len += 1;
                    return true;
                }
            }
        }
    }

    fn remove(&mut self, key: &K) -> Option<V> {
        let mut hole = self.position(key)?;
        let (_, value) = self.buckets[hole].take()?;
        self.len -= 1;
        // Backward shift: pull up every later entry of the probe run that
        // may live in the hole (its home is not cyclically inside
        // (hole, j]), so lookups never stop at a false gap.
        let mut j = hole;
        loop {
            j = (j + 1) & self.mask;
            let Some((k, _)) = &self.buckets[j] else {
                break;
            };
            let home = self.home(k);
            let stays = if hole <= j {
                hole < home && home <= j
            } else {
                hole < home || home <= j
            };
            if !stays {
                self.buckets[hole] = self.buckets[j].take();
                hole = j;
            }
        }
        Some(value)
    }

    fn clear(&mut self) {
        self.buckets.iter_mut().for_each(|b| *b = None);
        self.len = 0;
    }
}

/// Static destinations and subscriber leases, with their per-destination
/// stream state. Statics occupy the first slots and never move; leases
/// follow, in a vector pre-sized so it never grows. Two fixed-capacity
/// indexes (address to slot, host to its number of leases) and a list of
/// the leases in order of expiry, threaded through the slots, make every
/// datagram's work independent of the number of leases.
#[derive(Debug, Clone)]
pub struct SubscriptionTable {
    mac_key: [u8; 16],
    auth: Option<AuthKey>,
    allow: Vec<IpNetwork>,
    lease_ns: i64,
    max_subscribers: usize,
    max_per_host: usize,
    n_static: usize,
    slots: Vec<Destination>,
    by_addr: FixedMap<AddrKey, u32>,
    per_host: FixedMap<HostKey, u32>,
    /// The lease that lapses first and the one that lapses last ([`NIL`]
    /// without leases).
    earliest: u32,
    latest: u32,
    counters: SubscriptionCounters,
}

/// What a [`SubscriptionTable`] is set up from: the `[output]` keys it
/// keeps (the daemon's config builds it with `From`).
#[derive(Debug, Clone, PartialEq)]
pub struct SubscriptionParams {
    /// `output.lease_s`: how long a lease lasts after its last request.
    pub lease_s: f64,
    /// `output.max_subscribers`, at most [`MAX_SUBSCRIBERS`].
    pub max_subscribers: usize,
    /// `output.max_per_host`: most leases one IP address holds at once.
    pub max_per_host: usize,
    /// `output.allow`: the networks a subscription request may come from.
    pub allow: Vec<IpNetwork>,
    /// `output.destinations`: static destinations, sent to without a lease.
    pub destinations: Vec<SocketAddr>,
    /// The key of `output.auth_key_file`: with it every datagram of the
    /// stream is authenticated.
    pub auth_key: Option<AuthKey>,
}

/// The documented defaults of those keys (docs/udp-output.md): 10 s
/// leases, 32 subscribers, 4 per host, loopback only, no static
/// destinations, no key.
impl Default for SubscriptionParams {
    fn default() -> Self {
        Self {
            lease_s: 10.0,
            max_subscribers: 32,
            max_per_host: 4,
            allow: vec![
                IpNetwork::new(IpAddr::from([127, 0, 0, 0]), 8).expect("a /8 is an IPv4 prefix"),
            ],
            destinations: Vec::new(),
            auth_key: None,
        }
    }
}

/// Largest `output.max_subscribers`: the daemon reserves its table up front.
pub const MAX_SUBSCRIBERS: usize = 4096;

/// The slack of [`SubscriptionTable::due_with_slack`] is at most the
/// period divided by this (2 %).
pub const MAX_SLACK_DIVISOR: i64 = 50;

/// The spacing, ns, that keeps telegrams at least `1 / rate_hz` apart
/// (rounded up to the nanosecond so it never comes out shorter); `None`
/// for a rate that is not positive.
fn period_ns(rate_hz: f64) -> Option<i64> {
    // Float-to-int `as` saturates: an infinite rate gives 0 (every call).
    (rate_hz > 0.0).then(|| (1e9 / rate_hz).ceil() as i64)
}

fn lease_ns(output: &SubscriptionParams) -> i64 {
    ((output.lease_s * 1e9).round() as i64).max(1)
}

/// The SipHash key of the indexes, derived from the cookie key (so it is
/// as secret) under a label of its own (so no index hash is a cookie).
fn index_hash_key(mac_key: &[u8; 16]) -> (u64, u64) {
    let h = SipHasher24::new_with_key(mac_key)
        .hash(b"trackfuse subscription index")
        .as_bytes();
    let mut k0 = [0u8; 8];
    let mut k1 = [0u8; 8];
    k0.copy_from_slice(&h[..8]);
    k1.copy_from_slice(&h[8..]);
    (u64::from_le_bytes(k0), u64::from_le_bytes(k1))
}

impl SubscriptionTable {
    /// A table for `output`'s lease time, subscriber limits, allow-list,
    /// static destinations (duplicates merged) and authentication key.
    /// `mac_key` must be random and secret (16 bytes from the OS generator
    /// at daemon start): anyone who knows it can forge cookies for any
    /// address.
    pub fn new(output: &SubscriptionParams, mac_key: [u8; 16]) -> Self {
        let hash_key = index_hash_key(&mac_key);
        let statics = output.destinations.len();
        let mut t = Self {
            mac_key,
            auth: output.auth_key.clone(),
            allow: output.allow.clone(),
            lease_ns: lease_ns(output),
            max_subscribers: output.max_subscribers,
            max_per_host: output.max_per_host,
            n_static: 0,
            slots: Vec::with_capacity(statics + output.max_subscribers),
            by_addr: FixedMap::with_capacity(statics + output.max_subscribers, hash_key),
            per_host: FixedMap::with_capacity(output.max_subscribers, hash_key),
            earliest: NIL,
            latest: NIL,
            counters: SubscriptionCounters::default(),
        };
        for &addr in &output.destinations {
            let key = AddrKey::of(addr);
            if t.by_addr.get(&key).is_none() {
                t.by_addr.insert(key, t.slots.len() as u32);
                t.slots.push(Destination::new(addr, None));
            }
        }
        t.n_static = t.slots.len();
        t
    }

    pub fn counters(&self) -> &SubscriptionCounters {
        &self.counters
    }

    /// The key telegrams are authenticated with (`output.auth_key_file`),
    /// if any: the publisher then sends `TFPA`
    /// ([`PoseTelegram::encode_authenticated`] with [`Dispatch::session`]).
    pub fn auth_key(&self) -> Option<&AuthKey> {
        self.auth.as_ref()
    }

    /// Leases currently held (static destinations not included). Lapsed
    /// leases are dropped by the next [`Self::on_datagram`], [`Self::due`]
    /// or [`Self::expire`].
    pub fn subscribers(&self) -> usize {
        self.slots.len() - self.n_static
    }

    /// Every destination, static ones first.
    pub fn destinations(&self) -> impl Iterator<Item = DestinationInfo> + '_ {
        self.slots.iter().map(|d| DestinationInfo {
            addr: d.addr,
            kind: match d.expires {
                None => DestinationKind::Static,
                Some(expires) => DestinationKind::Leased { expires },
            },
            next_sequence: d.sequence,
            last_sent: d.last_sent,
        })
    }

    fn allowed(&self, source: SocketAddr) -> bool {
        let ip = source.ip();
        self.allow.iter().any(|n| n.contains(ip))
    }

    fn leases_of(&self, host: &HostKey) -> usize {
        self.per_host.get(host).map_or(0, |n| n as usize)
    }

    /// The cookie of `key` in time slot `slot`.
    fn cookie_in_slot(&self, key: AddrKey, slot: i64) -> Cookie {
        let mut msg = [0u8; 30];
        msg[..16].copy_from_slice(&key.ip);
        msg[16..18].copy_from_slice(&key.port.to_le_bytes());
        msg[18..22].copy_from_slice(&key.scope.to_le_bytes());
        msg[22..].copy_from_slice(&slot.to_le_bytes());
        Cookie(
            SipHasher24::new_with_key(&self.mac_key)
                .hash(&msg)
                .as_bytes(),
        )
    }

    fn slot(now: Timestamp) -> i64 {
        now.0.div_euclid(COOKIE_SLOT_NS)
    }

    /// The cookie a `TFC1` to `source` carries at `now`.
    fn cookie(&self, now: Timestamp, source: SocketAddr) -> Cookie {
        self.cookie_in_slot(AddrKey::of(source), Self::slot(now))
    }

    /// Whether `cookie` is `source`'s, issued in this slot or the last.
    fn cookie_valid(&self, now: Timestamp, key: AddrKey, cookie: &Cookie) -> bool {
        let slot = Self::slot(now);
        // Both compared, no early exit: constant time either way.
        let current = cookie.ct_eq(&self.cookie_in_slot(key, slot));
        let previous = cookie.ct_eq(&self.cookie_in_slot(key, slot - 1));
        current | previous
    }

    // -- The expiry list ----------------------------------------------------

    /// Takes lease `i` out of the expiry list.
    fn unlink(&mut self, i: u32) {
        let (earlier, later) = {
            let d = &self.slots[i as usize];
            (d.earlier, d.later)
        };
        match earlier {
            NIL => self.earliest = later,
            e => self.slots[e as usize].later = later,
        }
        match later {
            NIL => self.latest = earlier,
            l => self.slots[l as usize].earlier = earlier,
        }
        let d = &mut self.slots[i as usize];
        d.earlier = NIL;
        d.later = NIL;
    }

    /// Puts lease `i` into the expiry list at its place. Searched from the
    /// end: with one `lease_s` for all, a lease just granted or renewed
    /// lapses last, so the search stops at once (it walks only after a
    /// reload shortened `lease_s`, past leases granted under the old one).
    fn link(&mut self, i: u32) {
        let expires = self.slots[i as usize].expires;
        let mut before = self.latest;
        while before != NIL && self.slots[before as usize].expires > expires {
            before = self.slots[before as usize].earlier;
        }
        let after = match before {
            NIL => self.earliest,
            b => self.slots[b as usize].later,
        };
        {
            let d = &mut self.slots[i as usize];
            d.earlier = before;
            d.later = after;
        }
        match before {
            NIL => self.earliest = i,
            b => self.slots[b as usize].later = i,
        }
        match after {
            NIL => self.latest = i,
            a => self.slots[a as usize].earlier = i,
        }
    }

    /// Ends lease `i`: out of the list and the indexes, its slot taken by
    /// the last lease (whose links and index entry follow it).
    fn remove_lease(&mut self, i: u32) {
        self.unlink(i);
        let key = self.slots[i as usize].key;
        self.by_addr.remove(&key);
        let host = key.host();
        match self.leases_of(&host) {
            0 | 1 => {
                self.per_host.remove(&host);
            }
            n => {
                self.per_host.insert(host, n as u32 - 1);
            }
        }
        let last = (self.slots.len() - 1) as u32;
        self.slots.swap_remove(i as usize);
        if i != last {
            // The lease that was last now lives at `i`.
            let (earlier, later, moved) = {
                let d = &self.slots[i as usize];
                (d.earlier, d.later, d.key)
            };
            match earlier {
                NIL => self.earliest = i,
                e => self.slots[e as usize].later = i,
            }
            match later {
                NIL => self.latest = i,
                l => self.slots[l as usize].earlier = i,
            }
            self.by_addr.insert(moved, i);
        }
    }

    /// Drops every lease that has lapsed by `now` (a lease holds while
    /// `now < expires`): from the front of the expiry list, so the cost is
    /// the number of leases that lapse, not of leases held.
    pub fn expire(&mut self, now: Timestamp) {
        while self.earliest != NIL
            && self.slots[self.earliest as usize]
                .expires
                .is_some_and(|e| now >= e)
        {
            self.remove_lease(self.earliest);
            self.counters.lapsed += 1;
        }
    }

    fn silent(event: Event) -> Reply {
        Reply {
            datagram: None,
            event,
        }
    }

    fn refuse(&mut self, refusal: Refusal) -> Reply {
        match refusal {
            Refusal::OutsideAllow => self.counters.outside_allow += 1,
            Refusal::Malformed(e) => self.counters.malformed.record(&e),
            Refusal::TableFull => self.counters.table_full += 1,
            Refusal::HostFull => self.counters.host_full += 1,
            Refusal::NotSubscribed => self.counters.not_subscribed += 1,
            Refusal::Replayed => self.counters.replayed += 1,
        }
        Self::silent(Event::Refused(refusal))
    }

    /// The request in `bytes`: a `TFS1`, or with a key a `TFSA` and what
    /// ties it to its client.
    fn decode(
        &self,
        bytes: &[u8],
    ) -> Result<(SubscriptionRequest, Option<RequestId>), DecodeError> {
        match &self.auth {
            None => SubscriptionRequest::decode(bytes).map(|r| (r, None)),
            Some(key) => {
                SubscriptionRequest::decode_authenticated(bytes, key).map(|(r, id)| (r, Some(id)))
            }
        }
    }

    /// Handles one datagram from `source` that arrived at `now`.
    ///
    /// In order: a source outside the allow-list is refused before
    /// anything else is done; lapsed leases are dropped; a malformed (with
    /// a key: unauthenticated or forged) request, a newcomer's subscribe to
    /// a full table or from a host at `max_per_host`, an unsubscribe
    /// without a lease and a replayed request are refused in silence
    /// (before any cookie is looked at: a cookie would not change the
    /// answer); a zero, wrong or expired cookie gets a `TFC1` (`TFCA`); a
    /// valid cookie starts, renews or ends the lease.
    pub fn on_datagram(&mut self, now: Timestamp, source: SocketAddr, bytes: &[u8]) -> Reply {
        if !self.allowed(source) {
            return self.refuse(Refusal::OutsideAllow);
        }
        self.expire(now);
        let (request, id) = match self.decode(bytes) {
            Ok(r) => r,
            Err(e) => return self.refuse(Refusal::Malformed(e)),
        };
        let key = AddrKey::of(source);
        let index = self.by_addr.get(&key);
        match (request.op, index) {
            (Op::Subscribe, None) if self.subscribers() >= self.max_subscribers => {
                return self.refuse(Refusal::TableFull);
            }
            (Op::Subscribe, None) if self.leases_of(&key.host()) >= self.max_per_host => {
                return self.refuse(Refusal::HostFull);
            }
            (Op::Unsubscribe, None) => return self.refuse(Refusal::NotSubscribed),
            _ => {}
        }
        if let (Some(id), Some(i)) = (id, index) {
            let d = &self.slots[i as usize];
            if d.expires.is_some() && id.session == d.session && id.number <= d.last_request {
                return self.refuse(Refusal::Replayed);
            }
        }
        if !self.cookie_valid(now, key, &request.cookie) {
            let event = if request.cookie.is_zero() {
                self.counters.cookies_issued += 1;
                Event::CookieIssued
            } else {
                self.counters.bad_cookie += 1;
                Event::CookieRefreshed
            };
            let reply = CookieReply {
                cookie: self.cookie(now, source),
            };
            let datagram = match (&self.auth, id) {
                (Some(k), Some(id)) => {
                    let mut out = [0u8; AUTH_DATAGRAM_LEN];
                    reply.encode_authenticated(k, id, &mut out);
                    ReplyDatagram::authenticated(out)
                }
                _ => {
                    let mut out = [0u8; DATAGRAM_LEN];
                    reply.encode(&mut out);
                    ReplyDatagram::plain(&out)
                }
            };
            return Reply {
                datagram: Some(datagram),
                event,
            };
        }
        let (session, number) = id.map_or((0, 0), |id| (id.session, id.number));
        let expires = Timestamp(now.0.saturating_add(self.lease_ns));
        let event = match (request.op, index) {
            (_, Some(i)) if (i as usize) < self.n_static => {
                self.counters.static_requests += 1;
                Event::StaticDestination
            }
            (Op::Subscribe, Some(i)) => {
                let d = &mut self.slots[i as usize];
                d.expires = Some(expires);
                d.addr = source;
                d.session = session;
                d.last_request = number;
                self.unlink(i);
                self.link(i);
                self.counters.renewed += 1;
                Event::Renewed
            }
            (Op::Subscribe, None) => {
                // Room is guaranteed by the checks above and the capacity
                // reserved at construction: no allocation here.
                let i = self.slots.len() as u32;
                self.slots.push(Destination {
                    session,
                    last_request: number,
                    ..Destination::new(source, Some(expires))
                });
                self.by_addr.insert(key, i);
                let host = key.host();
                let n = self.leases_of(&host) as u32;
                self.per_host.insert(host, n + 1);
                self.link(i);
                self.counters.subscribed += 1;
                Event::Subscribed
            }
            (Op::Unsubscribe, Some(i)) => {
                self.remove_lease(i);
                self.counters.unsubscribed += 1;
                Event::Unsubscribed
            }
            // Refused above; kept total rather than unreachable.
            (Op::Unsubscribe, None) => return self.refuse(Refusal::NotSubscribed),
        };
        Self::silent(event)
    }

    /// Records that the estimate's position jumped without a mode change
    /// (the engine re-initialised on the tracker while in mode 1, reported
    /// as `FusedState::reacquired_jump_m`): each destination gets bit 0 on
    /// its next mode-1 telegram, even if the estimate that jumped was not
    /// sent to it because of its rate.
    pub fn note_jump(&mut self) {
        for d in &mut self.slots {
            d.jumped = true;
        }
    }

    /// The destinations due a telegram at `now`: those never sent to, and
    /// those whose last telegram is at least `1 / rate_hz` old. `mode` is
    /// the mode of the telegram about to be sent (after
    /// [`PoseTelegram::from_state`], which may demote to mode 0).
    ///
    /// Each item the iterator yields is a telegram sent: the destination's
    /// sequence number advances and its send time and mode are recorded.
    /// Destinations the iterator does not reach (dropped early) stay due.
    /// A rate that is not positive makes nothing due.
    pub fn due(&mut self, now: Timestamp, rate_hz: f64, mode: Mode) -> Due<'_> {
        self.due_with_slack(now, rate_hz, 0, mode)
    }

    /// As [`Self::due`], but a destination is also due when its last
    /// telegram is `1 / rate_hz - slack_ns` old, the slack clamped to
    /// [0, 2 % of the period]. The daemon passes half the interval between
    /// the estimate and the one before, so the estimate nearest to each
    /// nominal send time is the one sent and a rate that divides the AHRS
    /// rate is met exactly although sample times jitter: taken to the
    /// nanosecond, "at least 1/rate_hz" would skip to the next sample
    /// whenever the spacing fell a hair short, and 100 Hz from a 400 Hz
    /// AHRS would come out anywhere between 80 and 100 Hz. The clamp keeps
    /// every spacing within 2 % of `1 / rate_hz`.
    pub fn due_with_slack(
        &mut self,
        now: Timestamp,
        rate_hz: f64,
        slack_ns: i64,
        mode: Mode,
    ) -> Due<'_> {
        self.expire(now);
        let period_ns = period_ns(rate_hz).map(|p| p - slack_ns.clamp(0, p / MAX_SLACK_DIVISOR));
        Due {
            period_ns,
            table: self,
            next: 0,
            now,
            mode,
        }
    }

    /// Applies a reloaded `[output]` (lease time, subscriber limits,
    /// allow-list, static destinations) and keeps the stream state
    /// (sequence, last send, bit 0) of every destination that stays, so a
    /// reload shows no gap and no sequence restart. A new `lease_s` applies
    /// from each lease's next renewal; leases above a lowered
    /// `max_subscribers` or `max_per_host` run on until they lapse (the
    /// table never evicts); leases whose source the new `allow` no longer
    /// admits end now, as do static destinations no longer listed; a
    /// subscriber that becomes a static destination keeps its sequence.
    /// The key is not changed (the daemon needs a restart for a new one).
    /// Returns how many leases ended. Allocates (once per reload, never per
    /// telegram).
    pub fn reconfigure(&mut self, output: &SubscriptionParams) -> usize {
        let old = std::mem::take(&mut self.slots);
        let mut slots = Vec::with_capacity(output.destinations.len() + output.max_subscribers);
        for &addr in &output.destinations {
            let key = AddrKey::of(addr);
            if slots.iter().any(|d: &Destination| d.key == key) {
                continue;
            }
            let kept = old.iter().find(|d| d.key == key).copied();
            slots.push(Destination {
                addr,
                expires: None,
                session: 0,
                last_request: 0,
                ..kept.unwrap_or_else(|| Destination::new(addr, None))
            });
        }
        self.n_static = slots.len();
        self.allow = output.allow.clone();
        let mut ended = 0;
        for d in old.into_iter().filter(|d| d.expires.is_some()) {
            if slots.iter().any(|s| s.key == d.key) {
                continue;
            }
            if self.allowed(d.addr) {
                slots.push(d);
            } else {
                ended += 1;
            }
        }
        // Room for the leases kept above a lowered limit as well, so that
        // `on_datagram` still never grows the vector or an index.
        let leases = slots.len() - self.n_static;
        let room = output.max_subscribers.max(leases);
        slots.reserve(room - leases);
        let hash_key = index_hash_key(&self.mac_key);
        self.by_addr = FixedMap::with_capacity(self.n_static + room, hash_key);
        self.per_host = FixedMap::with_capacity(room, hash_key);
        self.slots = slots;
        self.lease_ns = lease_ns(output);
        self.max_subscribers = output.max_subscribers;
        self.max_per_host = output.max_per_host;
        self.reindex();
        ended
    }

    /// Rebuilds both indexes and the expiry list from the slots.
    fn reindex(&mut self) {
        self.by_addr.clear();
        self.per_host.clear();
        self.earliest = NIL;
        self.latest = NIL;
        let mut leases: Vec<u32> = Vec::with_capacity(self.slots.len());
        for i in 0..self.slots.len() {
            let d = &mut self.slots[i];
            d.earlier = NIL;
            d.later = NIL;
            let key = d.key;
            self.by_addr.insert(key, i as u32);
            if d.expires.is_some() {
                leases.push(i as u32);
                let host = key.host();
                let n = self.leases_of(&host) as u32;
                self.per_host.insert(host, n + 1);
            }
        }
        leases.sort_by_key(|&i| self.slots[i as usize].expires);
        for i in leases {
            self.link(i);
        }
    }

    /// The earliest time a destination becomes due at `rate_hz` (in the
    /// past when one is due now), for the timer that keeps the stream going
    /// while the AHRS is silent; `None` with no destinations or no rate.
    pub fn next_due(&self, rate_hz: f64) -> Option<Timestamp> {
        let period = period_ns(rate_hz)?;
        self.slots
            .iter()
            .map(|d| d.last_sent.map_or(i64::MIN, |t| t.0.saturating_add(period)))
            .min()
            .map(Timestamp)
    }
}

/// Iterator of [`SubscriptionTable::due`].
#[derive(Debug)]
pub struct Due<'a> {
    table: &'a mut SubscriptionTable,
    next: usize,
    now: Timestamp,
    period_ns: Option<i64>,
    mode: Mode,
}

impl Iterator for Due<'_> {
    type Item = Dispatch;

    fn next(&mut self) -> Option<Dispatch> {
        let period = self.period_ns?;
        while self.next < self.table.slots.len() {
            let d = &mut self.table.slots[self.next];
            self.next += 1;
            if !d.is_due(self.now, period) {
                continue;
            }
            let after_loss = matches!(d.last_mode, Some(Mode::Invalid | Mode::DeadReckoning));
            let reacquired = self.mode == Mode::Tracker && (after_loss || d.jumped);
            let dispatch = Dispatch {
                addr: d.addr,
                sequence: d.sequence,
                reacquired,
                session: d.session,
            };
            d.sequence = d.sequence.wrapping_add(1);
            d.last_sent = Some(self.now);
            d.last_mode = Some(self.mode);
            d.jumped = false;
            self.table.counters.telegrams += 1;
            return Some(dispatch);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::telegram::{COOKIE_MAGIC, Flags, hex_dump};
    use proptest::prelude::*;
    use std::collections::HashMap;
    use std::net::{IpAddr, Ipv6Addr};

    const KEY: [u8; 16] = [
        0x00, 0x01, 0x02, 0x03, 0x04, 0x05, 0x06, 0x07, 0x08, 0x09, 0x0a, 0x0b, 0x0c, 0x0d, 0x0e,
        0x0f,
    ];
    const S: i64 = 1_000_000_000;
    const MS: i64 = 1_000_000;
    /// `output.rate_hz` unless set: the rate of the documented examples.
    const DEFAULT_RATE_HZ: f64 = 100.0;

    fn addr(s: &str) -> SocketAddr {
        s.parse().unwrap()
    }

    fn config(max: usize, lease_s: f64, statics: &[&str]) -> SubscriptionParams {
        SubscriptionParams {
            lease_s,
            max_subscribers: max,
            allow: vec!["127.0.0.0/8".parse().unwrap(), "::1/128".parse().unwrap()],
            destinations: statics.iter().map(|s| addr(s)).collect(),
            ..SubscriptionParams::default()
        }
    }

    fn request(op: Op, cookie: Cookie) -> Datagram {
        let mut b = [0u8; 96];
        SubscriptionRequest { op, cookie }.encode(&mut b);
        b
    }

    fn cookie_of(reply: &Reply) -> Cookie {
        CookieReply::decode(&reply.datagram.expect("a TFC1"))
            .unwrap()
            .cookie
    }

    /// The two-step handshake; returns the cookie used.
    fn subscribe(t: &mut SubscriptionTable, now: Timestamp, src: SocketAddr) -> Cookie {
        let r = t.on_datagram(now, src, &request(Op::Subscribe, Cookie::ZERO));
        assert_eq!(r.event, Event::CookieIssued);
        let cookie = cookie_of(&r);
        let r = t.on_datagram(now, src, &request(Op::Subscribe, cookie));
        assert_eq!(
            r,
            Reply {
                datagram: None,
                event: Event::Subscribed
            }
        );
        cookie
    }

    fn sent(t: &mut SubscriptionTable, now: Timestamp, mode: Mode) -> Vec<Dispatch> {
        t.due(now, 100.0, mode).collect()
    }

    #[test]
    fn handshake_then_first_telegram_acknowledges() {
        let mut t = SubscriptionTable::new(&config(4, 10.0, &[]), KEY);
        let src = addr("127.0.0.1:40000");
        let now = Timestamp(1_000 * S);
        let r = t.on_datagram(now, src, &request(Op::Subscribe, Cookie::ZERO));
        let reply = r.datagram.unwrap();
        assert_eq!(&reply[..4], &COOKIE_MAGIC);
        assert_eq!(reply[4], 0);
        let cookie = cookie_of(&r);
        assert!(!cookie.is_zero());
        assert_eq!(t.subscribers(), 0, "no state before the cookie is proven");
        assert!(sent(&mut t, now, Mode::Tracker).is_empty());
        let r = t.on_datagram(now, src, &request(Op::Subscribe, cookie));
        assert_eq!(r.event, Event::Subscribed);
        assert!(r.datagram.is_none());
        assert_eq!(t.subscribers(), 1);
        let d = sent(&mut t, now, Mode::Tracker);
        assert_eq!(
            d,
            [Dispatch {
                addr: src,
                sequence: 0,
                reacquired: false,
                session: 0,
            }]
        );
        let c = t.counters();
        assert_eq!((c.cookies_issued, c.subscribed, c.telegrams), (1, 1, 1));
    }

    #[test]
    fn cookies_are_per_address_and_keyed() {
        let t = SubscriptionTable::new(&config(4, 10.0, &[]), KEY);
        let other = SubscriptionTable::new(&config(4, 10.0, &[]), [7; 16]);
        let now = Timestamp(5 * S);
        let a = addr("127.0.0.1:40000");
        let b = addr("127.0.0.1:40001");
        let c = addr("127.0.0.2:40000");
        assert_ne!(t.cookie(now, a), t.cookie(now, b));
        assert_ne!(t.cookie(now, a), t.cookie(now, c));
        assert_ne!(t.cookie(now, a), other.cookie(now, a));
        // The IPv4-mapped form is the same peer, with the same cookie.
        assert_eq!(
            t.cookie(now, a),
            t.cookie(now, addr("[::ffff:127.0.0.1]:40000"))
        );
    }

    #[test]
    fn reconfigure_keeps_the_streams_that_stay() {
        let mut t = SubscriptionTable::new(&config(4, 10.0, &["127.0.0.9:9000"]), KEY);
        let now = Timestamp(100 * S);
        let [a, b, c] = ["127.0.0.1:40000", "127.0.0.2:40000", "127.0.0.3:40000"].map(addr);
        let cookie_a = subscribe(&mut t, now, a);
        subscribe(&mut t, now, b);
        subscribe(&mut t, now, c);
        for i in 0..3 {
            assert_eq!(
                sent(&mut t, Timestamp(now.0 + i * 10 * MS), Mode::Tracker).len(),
                4
            );
        }
        let new = SubscriptionParams {
            allow: vec![
                "127.0.0.1/32".parse().unwrap(),
                "127.0.0.3/32".parse().unwrap(),
            ],
            ..config(1, 2.0, &["127.0.0.3:40000", "127.0.0.8:8000"])
        };
        // b is no longer allowed; the static 9000 is no longer listed.
        assert_eq!(t.reconfigure(&new), 1);
        assert_eq!(t.subscribers(), 1);
        let later = Timestamp(now.0 + 30 * MS);
        let mut d = sent(&mut t, later, Mode::Tracker);
        d.sort_by_key(|d| d.addr.to_string());
        let seq: Vec<(String, u32)> = d.iter().map(|d| (d.addr.to_string(), d.sequence)).collect();
        assert_eq!(
            seq,
            [
                ("127.0.0.1:40000".to_string(), 3),
                ("127.0.0.3:40000".to_string(), 3),
                ("127.0.0.8:8000".to_string(), 0),
            ]
        );
        assert!(
            t.destinations()
                .any(|i| i.addr == c && i.kind == DestinationKind::Static)
        );
        // The new limit holds newcomers out; the new lease time applies at
        // the next renewal.
        let r = t.on_datagram(
            later,
            addr("127.0.0.1:40001"),
            &request(Op::Subscribe, Cookie::ZERO),
        );
        assert_eq!(r.event, Event::Refused(Refusal::TableFull));
        let r = t.on_datagram(later, a, &request(Op::Subscribe, cookie_a));
        assert_eq!(r.event, Event::Renewed);
        let lease = t.destinations().find(|i| i.addr == a).unwrap().kind;
        assert_eq!(
            lease,
            DestinationKind::Leased {
                expires: Timestamp(later.0 + 2 * S)
            }
        );
    }

    #[test]
    fn wrong_cookie_gets_a_fresh_tfc1_and_no_lease() {
        let mut t = SubscriptionTable::new(&config(4, 10.0, &[]), KEY);
        let src = addr("127.0.0.1:40000");
        let now = Timestamp(S);
        let r = t.on_datagram(now, src, &request(Op::Subscribe, Cookie([1; 16])));
        assert_eq!(r.event, Event::CookieRefreshed);
        assert_eq!(cookie_of(&r), t.cookie(now, src));
        // Another address's cookie is wrong for this one.
        let stolen = t.cookie(now, addr("127.0.0.1:40001"));
        let r = t.on_datagram(now, src, &request(Op::Subscribe, stolen));
        assert_eq!(r.event, Event::CookieRefreshed);
        assert_eq!(t.subscribers(), 0);
        assert_eq!(t.counters().bad_cookie, 2);
    }

    #[test]
    fn cookie_lives_between_60_and_120_seconds() {
        let t = SubscriptionTable::new(&config(4, 10.0, &[]), KEY);
        let src = addr("127.0.0.1:40000");
        let key = AddrKey::of(src);
        // Issued at various points of a slot (including its first and last
        // nanosecond): find the first instant it is refused.
        let base = 7 * COOKIE_SLOT_NS;
        for offset in [0, 1, S, 30 * S, 59 * S, COOKIE_SLOT_NS - 1] {
            let issued = Timestamp(base + offset);
            let c = t.cookie(issued, src);
            let lifetime = 2 * COOKIE_SLOT_NS - offset;
            assert!((60 * S..=120 * S).contains(&lifetime));
            assert!(t.cookie_valid(issued, key, &c));
            assert!(t.cookie_valid(Timestamp(issued.0 + lifetime - 1), key, &c));
            assert!(!t.cookie_valid(Timestamp(issued.0 + lifetime), key, &c));
            assert!(t.cookie_valid(Timestamp(issued.0 + 60 * S - 1), key, &c));
            assert!(!t.cookie_valid(Timestamp(issued.0 + 120 * S), key, &c));
        }
        // Negative monotonic times slot correctly too.
        let c = t.cookie(Timestamp(-1), src);
        assert!(t.cookie_valid(Timestamp(COOKIE_SLOT_NS - 1), key, &c));
        assert!(!t.cookie_valid(Timestamp(COOKIE_SLOT_NS), key, &c));
    }

    #[test]
    fn renewal_with_expired_cookie_keeps_the_lease_running() {
        let mut t = SubscriptionTable::new(&config(4, 10.0, &[]), KEY);
        let src = addr("127.0.0.1:40000");
        let t0 = Timestamp(0);
        let old = subscribe(&mut t, t0, src);
        sent(&mut t, t0, Mode::Tracker);
        // Renew every 3 s with the same cookie while it is valid.
        let mut now = t0;
        for _ in 0..39 {
            now = Timestamp(now.0 + 3 * S);
            let r = t.on_datagram(now, src, &request(Op::Subscribe, old));
            assert_eq!(r.event, Event::Renewed);
        }
        // 120 s: the cookie of slot 0 is no longer accepted.
        now = Timestamp(120 * S);
        let r = t.on_datagram(now, src, &request(Op::Subscribe, old));
        assert_eq!(r.event, Event::CookieRefreshed);
        let fresh = cookie_of(&r);
        assert_ne!(fresh, old);
        // The lease (renewed at 117 s) still holds; the stream goes on with
        // its sequence.
        assert_eq!(t.subscribers(), 1);
        let d = sent(&mut t, Timestamp(126 * S), Mode::Tracker);
        assert_eq!(d[0].sequence, 1);
        let r = t.on_datagram(Timestamp(126 * S), src, &request(Op::Subscribe, fresh));
        assert_eq!(r.event, Event::Renewed);
        let d = sent(&mut t, Timestamp(130 * S), Mode::Tracker);
        assert_eq!(d[0].sequence, 2);
        // Without the fresh cookie it would have lapsed at 127 s.
        assert_eq!(t.counters().lapsed, 0);
    }

    #[test]
    fn lease_lapses_and_sequence_restarts() {
        let mut t = SubscriptionTable::new(&config(4, 10.0, &[]), KEY);
        let src = addr("127.0.0.1:40000");
        let cookie = subscribe(&mut t, Timestamp(0), src);
        for k in 0..5 {
            let d = sent(&mut t, Timestamp(k * S), Mode::Tracker);
            assert_eq!(d[0].sequence, k as u32);
        }
        // Still held 1 ns before the lease ends, gone at its end.
        assert_eq!(sent(&mut t, Timestamp(10 * S - 1), Mode::Tracker).len(), 1);
        assert!(sent(&mut t, Timestamp(10 * S), Mode::Tracker).is_empty());
        assert_eq!(t.subscribers(), 0);
        assert_eq!(t.counters().lapsed, 1);
        // A renewal after the lapse is a new lease: sequence from 0.
        let r = t.on_datagram(Timestamp(11 * S), src, &request(Op::Subscribe, cookie));
        assert_eq!(r.event, Event::Subscribed);
        assert_eq!(
            sent(&mut t, Timestamp(11 * S), Mode::Tracker)[0].sequence,
            0
        );
    }

    #[test]
    fn renewals_continue_the_sequence() {
        let mut t = SubscriptionTable::new(&config(4, 2.0, &[]), KEY);
        let src = addr("127.0.0.1:40000");
        let cookie = subscribe(&mut t, Timestamp(0), src);
        for k in 0..20 {
            let now = Timestamp(k * S);
            assert_eq!(
                t.on_datagram(now, src, &request(Op::Subscribe, cookie))
                    .event,
                Event::Renewed
            );
            assert_eq!(sent(&mut t, now, Mode::Tracker)[0].sequence, k as u32);
        }
    }

    #[test]
    fn unsubscribe_ends_the_lease_and_needs_the_cookie() {
        let mut t = SubscriptionTable::new(&config(4, 10.0, &[]), KEY);
        let src = addr("127.0.0.1:40000");
        let cookie = subscribe(&mut t, Timestamp(0), src);
        sent(&mut t, Timestamp(0), Mode::Tracker);
        sent(&mut t, Timestamp(S), Mode::Tracker);
        // A forged unsubscribe (no cookie) cannot cut the stream.
        let r = t.on_datagram(Timestamp(S), src, &request(Op::Unsubscribe, Cookie::ZERO));
        assert_eq!(r.event, Event::CookieIssued);
        assert_eq!(t.subscribers(), 1);
        let r = t.on_datagram(Timestamp(S), src, &request(Op::Unsubscribe, cookie));
        assert_eq!(
            r,
            Reply {
                datagram: None,
                event: Event::Unsubscribed
            }
        );
        assert_eq!(t.subscribers(), 0);
        assert!(sent(&mut t, Timestamp(2 * S), Mode::Tracker).is_empty());
        // Again: no lease, silence.
        let r = t.on_datagram(Timestamp(S), src, &request(Op::Unsubscribe, cookie));
        assert_eq!(r.event, Event::Refused(Refusal::NotSubscribed));
        assert!(r.datagram.is_none());
        // Subscribing again restarts the sequence.
        let r = t.on_datagram(Timestamp(3 * S), src, &request(Op::Subscribe, cookie));
        assert_eq!(r.event, Event::Subscribed);
        assert_eq!(sent(&mut t, Timestamp(3 * S), Mode::Tracker)[0].sequence, 0);
        let c = t.counters();
        assert_eq!((c.unsubscribed, c.not_subscribed, c.lapsed), (1, 1, 0));
    }

    #[test]
    fn allow_list_and_mapped_addresses() {
        let mut t = SubscriptionTable::new(&config(4, 10.0, &[]), KEY);
        let now = Timestamp(0);
        for outside in ["10.0.0.1:5000", "[::2]:5000", "[::ffff:10.0.0.1]:5000"] {
            let r = t.on_datagram(now, addr(outside), &request(Op::Subscribe, Cookie::ZERO));
            assert_eq!(
                r,
                Reply {
                    datagram: None,
                    event: Event::Refused(Refusal::OutsideAllow)
                }
            );
        }
        // Even a perfect request from outside is ignored, and garbage from
        // outside counts as outside, not as malformed.
        let r = t.on_datagram(now, addr("10.0.0.1:5000"), b"junk");
        assert_eq!(r.event, Event::Refused(Refusal::OutsideAllow));
        assert_eq!(t.counters().outside_allow, 4);
        assert_eq!(t.counters().malformed.total(), 0);
        // A dual-stack socket's IPv4-mapped source matches 127.0.0.0/8.
        subscribe(&mut t, now, addr("[::ffff:127.0.0.5]:5000"));
        subscribe(&mut t, now, addr("[::1]:5000"));
        let d = sent(&mut t, now, Mode::Tracker);
        // Telegrams go back to the address as the socket reported it.
        assert_eq!(d[0].addr, addr("[::ffff:127.0.0.5]:5000"));
        assert_eq!(d[1].addr.ip(), IpAddr::V6(Ipv6Addr::LOCALHOST));
    }

    #[test]
    fn mapped_and_plain_forms_are_one_destination() {
        let mut t = SubscriptionTable::new(&config(4, 10.0, &["127.0.0.9:7000"]), KEY);
        let mapped = addr("[::ffff:127.0.0.9]:7000");
        let r = t.on_datagram(Timestamp(0), mapped, &request(Op::Subscribe, Cookie::ZERO));
        let r = t.on_datagram(Timestamp(0), mapped, &request(Op::Subscribe, cookie_of(&r)));
        assert_eq!(r.event, Event::StaticDestination);
        assert_eq!(t.subscribers(), 0);
        assert_eq!(sent(&mut t, Timestamp(0), Mode::Tracker).len(), 1);
        assert_eq!(t.counters().static_requests, 1);
    }

    #[test]
    fn full_table_refuses_newcomers_in_silence_and_never_evicts() {
        let mut t = SubscriptionTable::new(&config(2, 10.0, &[]), KEY);
        let a = addr("127.0.0.1:1");
        let b = addr("127.0.0.1:2");
        let c = addr("127.0.0.1:3");
        let ca = subscribe(&mut t, Timestamp(0), a);
        subscribe(&mut t, Timestamp(0), b);
        // The newcomer gets nothing, not even a cookie, with any cookie.
        let valid_for_c = t.cookie(Timestamp(0), c);
        for cookie in [Cookie::ZERO, Cookie([9; 16]), valid_for_c] {
            let r = t.on_datagram(Timestamp(S), c, &request(Op::Subscribe, cookie));
            assert_eq!(
                r,
                Reply {
                    datagram: None,
                    event: Event::Refused(Refusal::TableFull)
                }
            );
        }
        assert_eq!(t.counters().table_full, 3);
        // Members renew fine while full.
        let r = t.on_datagram(Timestamp(S), a, &request(Op::Subscribe, ca));
        assert_eq!(r.event, Event::Renewed);
        let addrs: Vec<_> = sent(&mut t, Timestamp(S), Mode::Tracker)
            .iter()
            .map(|d| d.addr)
            .collect();
        assert_eq!(addrs.len(), 2);
        assert!(addrs.contains(&a) && addrs.contains(&b));
        // Once one leaves, the newcomer gets in.
        t.on_datagram(Timestamp(2 * S), a, &request(Op::Unsubscribe, ca));
        let r = t.on_datagram(Timestamp(2 * S), c, &request(Op::Subscribe, valid_for_c));
        assert_eq!(r.event, Event::Subscribed);
        // A lapsed lease frees its place too (b lapses at 10 s).
        let d = addr("127.0.0.1:4");
        let r = t.on_datagram(Timestamp(10 * S), d, &request(Op::Subscribe, Cookie::ZERO));
        assert_eq!(r.event, Event::CookieIssued);
    }

    #[test]
    fn malformed_requests_are_silent_and_counted_by_kind() {
        let mut t = SubscriptionTable::new(&config(2, 10.0, &[]), KEY);
        let src = addr("127.0.0.1:1");
        let good = request(Op::Subscribe, Cookie::ZERO);
        let reseal = |f: &dyn Fn(&mut Datagram)| {
            let mut b = good;
            f(&mut b);
            let crc = crate::telegram::crc32(&b[..92]);
            b[92..].copy_from_slice(&crc.to_le_bytes());
            b
        };
        let mut long = [0u8; 200];
        long[..96].copy_from_slice(&good);
        let mut bad_crc = good;
        bad_crc[93] ^= 0xff;
        let mut pose = [0u8; 96];
        crate::telegram::PoseTelegram::invalid(Flags::default(), 0, 0, None).encode(&mut pose);
        let cases: Vec<(Vec<u8>, DecodeError)> = vec![
            (good[..95].to_vec(), DecodeError::WrongLength(95)),
            (long.to_vec(), DecodeError::WrongLength(200)),
            (Vec::new(), DecodeError::WrongLength(0)),
            (pose.to_vec(), DecodeError::BadMagic(*b"TFP1")),
            (
                bad_crc.to_vec(),
                DecodeError::BadCrc {
                    stored: u32::from_le_bytes([
                        bad_crc[92],
                        bad_crc[93],
                        bad_crc[94],
                        bad_crc[95],
                    ]),
                    computed: crate::telegram::crc32(&good[..92]),
                },
            ),
            (reseal(&|b| b[4] = 3).to_vec(), DecodeError::UnknownOp(3)),
            (
                reseal(&|b| b[6] = 1).to_vec(),
                DecodeError::NonzeroReserved(6),
            ),
            (
                reseal(&|b| b[40] = 1).to_vec(),
                DecodeError::NonzeroPadding(40),
            ),
        ];
        for (bytes, error) in &cases {
            let r = t.on_datagram(Timestamp(0), src, bytes);
            assert_eq!(
                r,
                Reply {
                    datagram: None,
                    event: Event::Refused(Refusal::Malformed(*error))
                }
            );
        }
        let m = t.counters().malformed;
        assert_eq!(
            (
                m.wrong_length,
                m.bad_magic,
                m.bad_crc,
                m.unknown_op,
                m.nonzero_reserved,
                m.nonzero_padding
            ),
            (3, 1, 1, 1, 1, 1)
        );
        assert_eq!(t.counters().refused(), 8);
        assert_eq!(t.subscribers(), 0);
    }

    #[test]
    fn static_destinations_stream_without_subscribing() {
        let statics = ["239.1.2.3:7701", "192.0.2.1:7702", "192.0.2.1:7702"];
        let mut t = SubscriptionTable::new(&config(1, 1.0, &statics), KEY);
        // Duplicates merged; statics are not subscribers.
        assert_eq!(t.subscribers(), 0);
        assert_eq!(t.destinations().count(), 2);
        // The one subscriber place is still free.
        subscribe(&mut t, Timestamp(0), addr("127.0.0.1:1"));
        for k in 0..100 {
            let d = sent(&mut t, Timestamp(k * S), Mode::DeadReckoning);
            let statics: Vec<_> = d.iter().filter(|d| d.addr.port() != 1).collect();
            assert_eq!(statics.len(), 2, "statics never lapse");
            assert!(statics.iter().all(|d| d.sequence == k as u32));
        }
        assert_eq!(t.counters().lapsed, 1);
        assert!(
            t.destinations()
                .take(2)
                .all(|d| d.kind == DestinationKind::Static)
        );
    }

    #[test]
    fn half_an_interval_of_slack_meets_the_rate_despite_jitter() {
        // 400 Hz estimates with +-80 us of jitter, asking for 100 Hz: the
        // strict minimum skips to the fifth sample whenever the fourth is a
        // little early; half an estimate interval of slack (at most 2 % of
        // the period) sends every fourth, never closer than 98 % of the
        // period.
        let jitter = |k: i64| ((k * 7919) % 161 - 80) * 1_000; // +-80 us
        let times: Vec<i64> = (0..4000).map(|k| k * 2_500_000 + jitter(k)).collect();
        let run = |slack: bool| {
            let mut t = SubscriptionTable::new(&config(4, 100.0, &["192.0.2.1:1"]), KEY);
            let mut sends = Vec::new();
            for (i, &now) in times.iter().enumerate() {
                let s = if slack && i > 0 {
                    (now - times[i - 1]) / 2
                } else {
                    0
                };
                if t.due_with_slack(Timestamp(now), 100.0, s, Mode::Tracker)
                    .next()
                    .is_some()
                {
                    sends.push(now);
                }
            }
            sends
        };
        let strict = run(false);
        let slack = run(true);
        // 10 s of estimates.
        assert_eq!(slack.len(), 1000);
        assert!(slack.windows(2).all(|w| w[1] - w[0] >= 10 * MS - 200_000));
        assert!(strict.len() < 900, "{}", strict.len());
        assert!(strict.windows(2).all(|w| w[1] - w[0] >= 10 * MS));
        // The slack is clamped to 2 % of the period.
        let mut t = SubscriptionTable::new(&config(4, 100.0, &["192.0.2.1:1"]), KEY);
        assert_eq!(t.due(Timestamp(0), 100.0, Mode::Tracker).count(), 1);
        let early = Timestamp(9_800_000 - 1);
        assert_eq!(
            t.due_with_slack(early, 100.0, i64::MAX, Mode::Tracker)
                .count(),
            0
        );
        let edge = Timestamp(9_800_000);
        assert_eq!(
            t.due_with_slack(edge, 100.0, i64::MAX, Mode::Tracker)
                .count(),
            1
        );
    }

    #[test]
    fn rate_spacing_and_next_due() {
        let mut t = SubscriptionTable::new(&config(4, 100.0, &["192.0.2.1:1"]), KEY);
        assert_eq!(t.next_due(100.0), Some(Timestamp(i64::MIN)));
        // 400 Hz estimates at 100 Hz: every fourth.
        let mut sends = Vec::new();
        for k in 0..400 {
            let now = Timestamp(k * 2_500_000);
            if t.due(now, 100.0, Mode::Tracker).next().is_some() {
                sends.push(now.0);
            }
        }
        assert_eq!(sends.len(), 100);
        assert!(sends.windows(2).all(|w| w[1] - w[0] == 10 * MS));
        assert_eq!(t.next_due(100.0), Some(Timestamp(sends[99] + 10 * MS)));
        // A jittery estimate just short of the period waits for the next.
        let last = sends[99];
        assert_eq!(
            t.due(Timestamp(last + 10 * MS - 1), 100.0, Mode::Tracker)
                .count(),
            0
        );
        assert_eq!(
            t.due(Timestamp(last + 10 * MS), 100.0, Mode::Tracker)
                .count(),
            1
        );
        // A rate that does not divide 1 s exactly rounds the period up.
        let t0 = Timestamp(10 * S);
        assert_eq!(t.due(t0, 3.0, Mode::Tracker).count(), 1);
        assert_eq!(
            t.due(Timestamp(t0.0 + 333_333_333), 3.0, Mode::Tracker)
                .count(),
            0
        );
        assert_eq!(
            t.due(Timestamp(t0.0 + 333_333_334), 3.0, Mode::Tracker)
                .count(),
            1
        );
        // No rate, no telegrams.
        for bad in [0.0, -1.0, f64::NAN] {
            assert_eq!(t.due(Timestamp(100 * S), bad, Mode::Tracker).count(), 0);
            assert_eq!(t.next_due(bad), None);
        }
    }

    #[test]
    fn stopping_early_leaves_the_rest_due() {
        let mut t = SubscriptionTable::new(&config(4, 100.0, &["192.0.2.1:1", "192.0.2.1:2"]), KEY);
        let first = t.due(Timestamp(0), 100.0, Mode::Tracker).next().unwrap();
        let rest: Vec<_> = t.due(Timestamp(1), 100.0, Mode::Tracker).collect();
        assert_eq!(rest.len(), 1);
        assert_ne!(rest[0].addr, first.addr);
        assert_eq!(rest[0].sequence, 0);
    }

    #[test]
    fn reacquired_bit_per_destination() {
        let mut t = SubscriptionTable::new(&config(4, 100.0, &["192.0.2.1:1"]), KEY);
        // One estimate a second; returns each due destination's bit 0.
        let step = |t: &mut SubscriptionTable, mode| {
            let now = Timestamp(t.counters().telegrams as i64 * S + S);
            let d: Vec<_> = t.due(now, 100.0, mode).collect();
            d.iter().map(|d| d.reacquired).collect::<Vec<_>>()
        };
        // The first telegram ever has nothing to reacquire from.
        assert_eq!(step(&mut t, Mode::Tracker), [false]);
        assert_eq!(step(&mut t, Mode::Tracker), [false]);
        assert_eq!(step(&mut t, Mode::DeadReckoning), [false]);
        assert_eq!(step(&mut t, Mode::DeadReckoning), [false]);
        assert_eq!(step(&mut t, Mode::Tracker), [true]);
        assert_eq!(step(&mut t, Mode::Tracker), [false]);
        assert_eq!(step(&mut t, Mode::Invalid), [false]);
        assert_eq!(step(&mut t, Mode::Tracker), [true]);
        // A subscriber that joins during the occlusion sees its own story.
        assert_eq!(step(&mut t, Mode::DeadReckoning), [false]);
        let now = Timestamp(t.counters().telegrams as i64 * S);
        subscribe(&mut t, now, addr("127.0.0.1:9"));
        assert_eq!(step(&mut t, Mode::Tracker), [true, false]);
        // A jump inside mode 1 sets bit 0 on each destination's next mode-1
        // telegram, however late that is.
        t.note_jump();
        assert_eq!(step(&mut t, Mode::Tracker), [true, true]);
        assert_eq!(step(&mut t, Mode::Tracker), [false, false]);
    }

    #[test]
    fn reacquired_counts_only_telegrams_actually_sent() {
        // At 1 Hz, a short mode-2 spell between two sends is never sent to
        // this destination, so its next mode-1 telegram carries no bit 0.
        let mut t = SubscriptionTable::new(&config(4, 100.0, &["192.0.2.1:1"]), KEY);
        assert_eq!(t.due(Timestamp(0), 1.0, Mode::Tracker).count(), 1);
        assert_eq!(t.due(Timestamp(S / 2), 1.0, Mode::DeadReckoning).count(), 0);
        let d: Vec<_> = t.due(Timestamp(S), 1.0, Mode::Tracker).collect();
        assert!(!d[0].reacquired);
    }

    #[test]
    fn dispatch_applies_sequence_and_bit0() {
        let mut tel = PoseTelegram::invalid(Flags::default(), 0, 0, None);
        tel.mode = Mode::Tracker;
        Dispatch {
            addr: addr("127.0.0.1:1"),
            sequence: 77,
            reacquired: true,
            session: 0,
        }
        .apply(&mut tel);
        assert_eq!((tel.sequence, tel.flags.reacquired), (77, true));
    }

    #[test]
    fn table_never_grows() {
        let cfg = SubscriptionParams {
            max_per_host: 40,
            ..config(8, 1.0, &["192.0.2.1:1"])
        };
        let mut t = SubscriptionTable::new(&cfg, KEY);
        let cap = t.slots.capacity();
        assert!(cap >= 9);
        for k in 0..2_000i64 {
            let now = Timestamp(k * 100 * MS);
            let src = addr(&format!("127.0.0.1:{}", 1000 + k % 40));
            let r = t.on_datagram(now, src, &request(Op::Subscribe, Cookie::ZERO));
            if let Some(reply) = r.datagram {
                let c = CookieReply::decode(&reply).unwrap().cookie;
                t.on_datagram(now, src, &request(Op::Subscribe, c));
            }
            t.due(now, 50.0, Mode::Tracker).for_each(drop);
            assert!(t.subscribers() <= 8);
        }
        assert!(t.counters().table_full > 0 && t.counters().lapsed > 0);
        assert_eq!(t.slots.capacity(), cap);
    }

    /// The worked example of docs/udp-output.md: the exact datagrams of one
    /// handshake and of the first telegram, as the doc shows them.
    #[test]
    fn documented_example_matches() {
        let doc = include_str!("../../../docs/udp-output.md");
        let cfg = SubscriptionParams {
            allow: vec!["192.0.2.0/24".parse().unwrap()],
            ..SubscriptionParams::default()
        };
        let mut t = SubscriptionTable::new(&cfg, KEY);
        let src = addr("192.0.2.10:40000");
        let now = Timestamp(1_000 * S);
        let first = request(Op::Subscribe, Cookie::ZERO);
        let r = t.on_datagram(now, src, &first);
        let tfc1: Datagram = r.datagram.unwrap().as_bytes().try_into().unwrap();
        let second = request(Op::Subscribe, cookie_of(&r));
        assert_eq!(t.on_datagram(now, src, &second).event, Event::Subscribed);
        let d: Vec<_> = t.due(now, DEFAULT_RATE_HZ, Mode::Tracker).collect();
        let mut tel = PoseTelegram {
            sequence: 0,
            flags: Flags {
                reacquired: false,
                ..crate::telegram::sample_telegram().flags
            },
            ..crate::telegram::sample_telegram()
        };
        d[0].apply(&mut tel);
        let mut tfp1 = [0u8; 96];
        tel.encode(&mut tfp1);
        // On failure, every expected block is printed, ready to paste.
        let mut missing = String::new();
        for (name, bytes) in [
            ("1. TFS1 subscribe, zero cookie", first),
            ("2. TFC1 reply", tfc1),
            ("3. TFS1 subscribe with the cookie", second),
            ("4. TFP1 first telegram", tfp1),
        ] {
            let block = format!("```\n{}```", hex_dump(&bytes));
            if !doc.contains(&block) {
                missing.push_str(&format!("{name}:\n{block}\n"));
            }
        }
        assert!(missing.is_empty(), "docs/udp-output.md lacks:\n{missing}");
    }

    // -----------------------------------------------------------------
    // max_per_host, the indexes and the expiry list.
    // -----------------------------------------------------------------

    fn config_per_host(max: usize, per_host: usize) -> SubscriptionParams {
        SubscriptionParams {
            max_per_host: per_host,
            ..config(max, 10.0, &["127.0.0.9:7000"])
        }
    }

    #[test]
    fn one_host_holds_at_most_max_per_host_leases() {
        let mut t = SubscriptionTable::new(&config_per_host(32, 4), KEY);
        let now = Timestamp(S);
        let hog = |port: u16| addr(&format!("127.0.0.1:{port}"));
        for port in 1..=4 {
            subscribe(&mut t, now, hog(port));
        }
        // The fifth port of the same host gets nothing, whatever its
        // cookie, and its mapped form is the same host.
        for src in [hog(5), addr("[::ffff:127.0.0.1]:6")] {
            for cookie in [Cookie::ZERO, t.cookie(now, src)] {
                let r = t.on_datagram(now, src, &request(Op::Subscribe, cookie));
                assert_eq!(
                    r,
                    Reply {
                        datagram: None,
                        event: Event::Refused(Refusal::HostFull)
                    }
                );
            }
        }
        assert_eq!(t.counters().host_full, 4);
        // Another host gets in; the static destination on 127.0.0.9 does
        // not count for its host.
        subscribe(&mut t, now, addr("127.0.0.2:1"));
        for port in 1..=4 {
            subscribe(&mut t, now, addr(&format!("127.0.0.9:{port}")));
        }
        assert_eq!(t.subscribers(), 9);
        // Members of a full host renew; one leaving makes room.
        let c1 = t.cookie(now, hog(1));
        assert_eq!(
            t.on_datagram(now, hog(1), &request(Op::Subscribe, c1))
                .event,
            Event::Renewed
        );
        assert_eq!(
            t.on_datagram(
                now,
                hog(2),
                &request(Op::Unsubscribe, t.cookie(now, hog(2)))
            )
            .event,
            Event::Unsubscribed
        );
        subscribe(&mut t, now, hog(5));
        // And a lapse does too.
        let later = Timestamp(now.0 + 10 * S);
        let c6 = t.cookie(later, hog(6));
        assert_eq!(
            t.on_datagram(later, hog(6), &request(Op::Subscribe, c6))
                .event,
            Event::Subscribed
        );
        assert_eq!(t.subscribers(), 1);
    }

    #[test]
    fn thirty_one_ports_of_one_host_leave_room_for_a_controller() {
        // The case of the issue: one host with 31 source ports against a
        // 32-slot table; a new controller must get in.
        let mut t = SubscriptionTable::new(&config(32, 10.0, &[]), KEY);
        let now = Timestamp(S);
        let mut held = 0;
        for port in 1..=31u16 {
            let src = addr(&format!("127.0.0.1:{port}"));
            let r = t.on_datagram(now, src, &request(Op::Subscribe, t.cookie(now, src)));
            held += usize::from(r.event == Event::Subscribed);
        }
        assert_eq!((held, t.subscribers()), (4, 4));
        assert_eq!(t.counters().host_full, 27);
        subscribe(&mut t, now, addr("127.0.0.2:40000"));
        assert_eq!(t.subscribers(), 5);
    }

    #[test]
    fn outside_sources_cost_no_table_work() {
        let mut t = SubscriptionTable::new(&config(4, 10.0, &[]), KEY);
        subscribe(&mut t, Timestamp(0), addr("127.0.0.1:1"));
        // Past the lapse, a datagram from outside neither expires the lease
        // nor is decoded: only the allow check ran.
        let r = t.on_datagram(Timestamp(11 * S), addr("10.0.0.1:1"), b"junk");
        assert_eq!(r.event, Event::Refused(Refusal::OutsideAllow));
        assert_eq!((t.subscribers(), t.counters().lapsed), (1, 0));
        t.expire(Timestamp(11 * S));
        assert_eq!((t.subscribers(), t.counters().lapsed), (0, 1));
    }

    #[test]
    fn a_shortened_lease_lapses_on_time_behind_longer_ones() {
        // Leases granted under the old lease_s stay in the expiry list;
        // one renewed under a shorter one must still lapse at its own time.
        let mut t = SubscriptionTable::new(&config(8, 10.0, &[]), KEY);
        let [a, b, c] = ["127.0.0.1:1", "127.0.0.2:1", "127.0.0.3:1"].map(addr);
        let ca = subscribe(&mut t, Timestamp(0), a);
        subscribe(&mut t, Timestamp(S), b);
        t.reconfigure(&config(8, 2.0, &[]));
        let r = t.on_datagram(Timestamp(2 * S), a, &request(Op::Subscribe, ca));
        assert_eq!(r.event, Event::Renewed);
        subscribe(&mut t, Timestamp(3 * S), c);
        let alive = |t: &SubscriptionTable| {
            let mut v: Vec<_> = t.destinations().map(|d| d.addr).collect();
            v.sort();
            v
        };
        t.expire(Timestamp(4 * S - 1));
        assert_eq!(alive(&t), [a, b, c]);
        t.expire(Timestamp(4 * S));
        assert_eq!(alive(&t), [b, c]);
        t.expire(Timestamp(5 * S));
        assert_eq!(alive(&t), [b]);
        t.expire(Timestamp(11 * S));
        assert!(alive(&t).is_empty());
        assert_eq!(t.counters().lapsed, 3);
    }

    #[test]
    fn four_thousand_leases_and_a_flood_allocate_nothing_and_stay_consistent() {
        let max = MAX_SUBSCRIBERS;
        let mut t = SubscriptionTable::new(&config_per_host(max, max), KEY);
        let cap = (
            t.slots.capacity(),
            t.by_addr.buckets.len(),
            t.per_host.buckets.len(),
        );
        // 4096 leases from 64 hosts, granted over 4 s.
        let src =
            |k: usize| SocketAddr::from(([127, 0, 1, (k % 64) as u8], 1_000 + (k / 64) as u16));
        for k in 0..max {
            let now = Timestamp((k as i64) * MS);
            let r = t.on_datagram(now, src(k), &request(Op::Subscribe, t.cookie(now, src(k))));
            assert_eq!(r.event, Event::Subscribed, "{k}");
        }
        assert_eq!(t.subscribers(), max);
        // Half of them renew, in another order; the rest lapse in order.
        for k in (0..max).rev().filter(|k| k % 2 == 0) {
            let now = Timestamp(5 * S);
            assert_eq!(
                t.on_datagram(now, src(k), &request(Op::Subscribe, t.cookie(now, src(k))))
                    .event,
                Event::Renewed
            );
        }
        // The others lapse (at 10 s + k ms, before the renewed ones).
        t.expire(Timestamp(14_500 * MS));
        assert_eq!(t.subscribers(), max / 2);
        for k in 0..max {
            let held = t.by_addr.get(&AddrKey::of(src(k)));
            assert_eq!(held.is_some(), k % 2 == 0, "{k}");
            if let Some(i) = held {
                assert_eq!(t.slots[i as usize].key, AddrKey::of(src(k)));
            }
        }
        assert_eq!(t.leases_of(&AddrKey::of(src(0)).host()), 64);
        assert_eq!(t.leases_of(&AddrKey::of(src(1)).host()), 0);
        t.expire(Timestamp(15 * S));
        assert_eq!((t.subscribers(), t.by_addr.len, t.per_host.len), (0, 1, 0));
        assert_eq!(
            cap,
            (
                t.slots.capacity(),
                t.by_addr.buckets.len(),
                t.per_host.buckets.len()
            )
        );
    }

    #[test]
    fn fixed_map_keeps_every_key_through_removals() {
        // Keys crowded into few buckets (a tiny map at full load) and
        // removed in every order exercise the backward shift.
        let mut m: FixedMap<u32, u32> = FixedMap::with_capacity(4, (1, 2));
        let mut model: HashMap<u32, u32> = HashMap::new();
        let mut x: u32 = 12345;
        for step in 0..20_000u32 {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            let k = x % 11;
            if x.is_multiple_of(3) {
                assert_eq!(m.remove(&k), model.remove(&k), "step {step}");
            } else {
                let fits = model.len() < 4 || model.contains_key(&k);
                assert_eq!(m.insert(k, step), fits, "step {step}");
                if fits {
                    model.insert(k, step);
                }
            }
            assert_eq!(m.len, model.len());
            for k in 0..11 {
                assert_eq!(m.get(&k), model.get(&k).copied(), "step {step} key {k}");
            }
        }
    }

    // -----------------------------------------------------------------
    // Authenticated requests.
    // -----------------------------------------------------------------

    /// The key of the authenticated worked example: bytes 0x00..0x1f.
    fn auth_key() -> AuthKey {
        AuthKey::new(std::array::from_fn(|i| i as u8))
    }

    fn auth_config() -> SubscriptionParams {
        SubscriptionParams {
            auth_key: Some(auth_key()),
            ..config(4, 10.0, &[])
        }
    }

    fn auth_request(op: Op, cookie: Cookie, session: u64, number: u64) -> AuthDatagram {
        let mut b = [0u8; AUTH_DATAGRAM_LEN];
        SubscriptionRequest { op, cookie }.encode_authenticated(
            &auth_key(),
            RequestId { session, number },
            &mut b,
        );
        b
    }

    fn auth_cookie_of(reply: &Reply) -> (Cookie, RequestId) {
        let (r, id) =
            CookieReply::decode_authenticated(&reply.datagram.expect("a TFCA"), &auth_key())
                .unwrap();
        (r.cookie, id)
    }

    #[test]
    fn authenticated_handshake_refusals_and_replays() {
        let mut t = SubscriptionTable::new(&auth_config(), KEY);
        let src = addr("127.0.0.1:40000");
        let now = Timestamp(1_000 * S);
        let r = t.on_datagram(now, src, &auth_request(Op::Subscribe, Cookie::ZERO, 77, 1));
        assert_eq!(r.event, Event::CookieIssued);
        assert_eq!(r.datagram.unwrap().len(), AUTH_DATAGRAM_LEN);
        let (cookie, id) = auth_cookie_of(&r);
        assert_eq!(
            (cookie, id),
            (
                t.cookie(now, src),
                RequestId {
                    session: 77,
                    number: 1
                }
            )
        );
        // Unauthenticated and forged requests get nothing, even with the
        // right cookie.
        let plain = request(Op::Subscribe, cookie);
        let mut forged = [0u8; AUTH_DATAGRAM_LEN];
        SubscriptionRequest {
            op: Op::Subscribe,
            cookie,
        }
        .encode_authenticated(
            &AuthKey::new([5; 32]),
            RequestId {
                session: 77,
                number: 2,
            },
            &mut forged,
        );
        let mut altered = auth_request(Op::Subscribe, cookie, 77, 2);
        altered[100] ^= 1; // the session, after the CRC: only the MAC sees it
        for bad in [&plain[..], &forged[..], &altered[..]] {
            let r = t.on_datagram(now, src, bad);
            assert_eq!(r.datagram, None);
            assert!(
                matches!(r.event, Event::Refused(Refusal::Malformed(_))),
                "{r:?}"
            );
        }
        let m = t.counters().malformed;
        assert_eq!((m.unauthenticated, m.bad_mac), (1, 2));
        assert_eq!(t.subscribers(), 0);
        // The real one subscribes; its replay, and any older number, is
        // refused; a newer one renews.
        let second = auth_request(Op::Subscribe, cookie, 77, 2);
        assert_eq!(t.on_datagram(now, src, &second).event, Event::Subscribed);
        assert_eq!(t.due(now, 100.0, Mode::Tracker).next().unwrap().session, 77);
        for replay in [second, auth_request(Op::Unsubscribe, cookie, 77, 1)] {
            let r = t.on_datagram(now, src, &replay);
            assert_eq!(
                r,
                Reply {
                    datagram: None,
                    event: Event::Refused(Refusal::Replayed)
                }
            );
        }
        assert_eq!(t.counters().replayed, 2);
        assert_eq!(t.subscribers(), 1);
        assert_eq!(
            t.on_datagram(now, src, &auth_request(Op::Subscribe, cookie, 77, 3))
                .event,
            Event::Renewed
        );
        // A restarted client (new session) on the same port takes the lease
        // over, sequence and all.
        assert_eq!(
            t.on_datagram(now, src, &auth_request(Op::Subscribe, cookie, 78, 1))
                .event,
            Event::Renewed
        );
        let d = t
            .due(Timestamp(now.0 + S), 100.0, Mode::Tracker)
            .next()
            .unwrap();
        assert_eq!((d.session, d.sequence), (78, 1));
        // An expired cookie gets a TFCA answering that very request.
        let later = Timestamp(now.0 + 130 * S);
        let r = t.on_datagram(later, src, &auth_request(Op::Subscribe, cookie, 78, 2));
        assert_eq!(r.event, Event::CookieRefreshed);
        assert_eq!(
            auth_cookie_of(&r).1,
            RequestId {
                session: 78,
                number: 2
            }
        );
    }

    /// The authenticated worked example of docs/udp-output.md, byte for
    /// byte, with each MAC.
    #[test]
    fn documented_authenticated_example_matches() {
        let doc = include_str!("../../../docs/udp-output.md");
        let cfg = SubscriptionParams {
            allow: vec!["192.0.2.0/24".parse().unwrap()],
            auth_key: Some(auth_key()),
            ..SubscriptionParams::default()
        };
        let mut t = SubscriptionTable::new(&cfg, KEY);
        let src = addr("192.0.2.10:40000");
        let now = Timestamp(1_000 * S);
        let session = 0x0123_4567_89ab_cdef;
        let first = auth_request(Op::Subscribe, Cookie::ZERO, session, 1);
        let r = t.on_datagram(now, src, &first);
        let tfca: AuthDatagram = r.datagram.unwrap().as_bytes().try_into().unwrap();
        let second = auth_request(Op::Subscribe, auth_cookie_of(&r).0, session, 2);
        assert_eq!(t.on_datagram(now, src, &second).event, Event::Subscribed);
        let d: Vec<_> = t.due(now, DEFAULT_RATE_HZ, Mode::Tracker).collect();
        let mut tel = PoseTelegram {
            sequence: 0,
            flags: Flags {
                reacquired: false,
                ..crate::telegram::sample_telegram().flags
            },
            ..crate::telegram::sample_telegram()
        };
        d[0].apply(&mut tel);
        let mut tfpa = [0u8; AUTH_DATAGRAM_LEN];
        tel.encode_authenticated(&auth_key(), d[0].session, &mut tfpa);
        assert!(doc.contains("`000102030405060708090a0b0c0d0e0f101112131415161718191a1b1c1d1e1f`"));
        let mut missing = String::new();
        for (name, bytes) in [
            ("1. TFSA subscribe, zero cookie", first),
            ("2. TFCA reply", tfca),
            ("3. TFSA subscribe with the cookie", second),
            ("4. TFPA first telegram", tfpa),
        ] {
            let mac: String = bytes[104..].iter().map(|b| format!("{b:02x}")).collect();
            let block = format!("MAC `{mac}`:\n\n```\n{}```", hex_dump(&bytes));
            if !doc.contains(&block) {
                missing.push_str(&format!("{name}:\n{block}\n"));
            }
        }
        assert!(missing.is_empty(), "docs/udp-output.md lacks:\n{missing}");
    }

    // -----------------------------------------------------------------
    // Model-based property test: a straightforward reference model of
    // the rules (hash maps, no cleverness) against the table.
    // -----------------------------------------------------------------

    #[derive(Debug, Clone)]
    enum Step {
        Advance(i64),
        /// Source index, op, which cookie.
        Request(usize, bool, CookieChoice),
        Garbage(usize, Vec<u8>),
        Due(u8),
        Jump,
    }

    #[derive(Debug, Clone, Copy)]
    enum CookieChoice {
        Zero,
        Current,
        Stale,
        Random([u8; 16]),
    }

    const SOURCES: [&str; 6] = [
        "127.0.0.1:1",
        "127.0.0.1:2",
        "[::ffff:127.0.0.3]:3",
        "[::1]:4",
        "10.1.1.1:5",  // outside allow
        "192.0.2.1:6", // outside allow, and a static destination
    ];

    fn arb_step() -> impl Strategy<Value = Step> {
        let cookie = prop_oneof![
            1 => Just(CookieChoice::Zero),
            4 => Just(CookieChoice::Current),
            1 => Just(CookieChoice::Stale),
            1 => any::<[u8; 16]>().prop_map(CookieChoice::Random),
        ];
        prop_oneof![
            3 => prop_oneof![0i64..20 * MS, 0i64..3 * S, 0i64..150 * S].prop_map(Step::Advance),
            4 => (0..SOURCES.len(), proptest::bool::weighted(0.8), cookie)
                .prop_map(|(s, sub, c)| Step::Request(s, sub, c)),
            1 => (0..SOURCES.len(), proptest::collection::vec(any::<u8>(), 0..120))
                .prop_map(|(s, b)| Step::Garbage(s, b)),
            4 => (0u8..3).prop_map(Step::Due),
            1 => Just(Step::Jump),
        ]
    }

    #[derive(Debug, Clone, Copy)]
    struct ModelDest {
        expires: Option<i64>,
        seq: u32,
        last_sent: Option<i64>,
        last_mode: Option<u8>,
        jumped: bool,
    }

    fn mode_of(code: u8) -> Mode {
        [Mode::Invalid, Mode::Tracker, Mode::DeadReckoning][code as usize]
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 128, ..ProptestConfig::default() })]

        #[test]
        fn table_follows_the_rules(steps in proptest::collection::vec(arb_step(), 1..150)) {
            const MAX: usize = 2;
            const LEASE: i64 = 2 * S;
            const RATE: f64 = 100.0;
            let cfg = config(MAX, 2.0, &["192.0.2.1:6", "239.0.0.1:7"]);
            let mut t = SubscriptionTable::new(&cfg, KEY);
            let srcs: Vec<SocketAddr> = SOURCES.iter().map(|s| addr(s)).collect();
            let allowed = |i: usize| i < 4;
            let statics = [addr("192.0.2.1:6"), addr("239.0.0.1:7")];
            let mut model: HashMap<SocketAddr, ModelDest> = statics
                .iter()
                .map(|&a| (a, ModelDest { expires: None, seq: 0, last_sent: None, last_mode: None, jumped: false }))
                .collect();
            let mut now: i64 = 5 * S;
            for step in steps {
                // Lapse in the model.
                model.retain(|_, d| d.expires.is_none_or(|e| now < e));
                match step {
                    Step::Advance(dt) => now += dt,
                    Step::Jump => {
                        t.note_jump();
                        model.values_mut().for_each(|d| d.jumped = true);
                    }
                    Step::Garbage(i, bytes) => {
                        let r = t.on_datagram(Timestamp(now), srcs[i], &bytes);
                        if SubscriptionRequest::decode(&bytes).is_err() || !allowed(i) {
                            prop_assert!(r.datagram.is_none());
                            prop_assert!(matches!(r.event, Event::Refused(_)));
                        }
                    }
                    Step::Request(i, sub, choice) => {
                        let src = srcs[i];
                        let slot = now.div_euclid(COOKIE_SLOT_NS);
                        let cookie = match choice {
                            CookieChoice::Zero => Cookie::ZERO,
                            CookieChoice::Current => t.cookie(Timestamp(now), src),
                            CookieChoice::Stale => t.cookie_in_slot(AddrKey::of(src), slot - 2),
                            CookieChoice::Random(b) => Cookie(b),
                        };
                        let op = if sub { Op::Subscribe } else { Op::Unsubscribe };
                        let r = t.on_datagram(Timestamp(now), src, &request(op, cookie));
                        let valid = matches!(choice, CookieChoice::Current);
                        let dynamic = model.values().filter(|d| d.expires.is_some()).count();
                        let known = model.contains_key(&src);
                        let expected = if !allowed(i) {
                            Event::Refused(Refusal::OutsideAllow)
                        } else if sub && !known && dynamic >= MAX {
                            Event::Refused(Refusal::TableFull)
                        } else if !sub && !known {
                            Event::Refused(Refusal::NotSubscribed)
                        } else if !valid {
                            if cookie.is_zero() { Event::CookieIssued } else { Event::CookieRefreshed }
                        } else if sub && known {
                            model.get_mut(&src).unwrap().expires = Some(now + LEASE);
                            Event::Renewed
                        } else if sub {
                            model.insert(src, ModelDest { expires: Some(now + LEASE), seq: 0, last_sent: None, last_mode: None, jumped: false });
                            Event::Subscribed
                        } else {
                            model.remove(&src);
                            Event::Unsubscribed
                        };
                        prop_assert_eq!(r.event, expected);
                        let replies = matches!(expected, Event::CookieIssued | Event::CookieRefreshed);
                        prop_assert_eq!(r.datagram.is_some(), replies);
                        if let Some(d) = r.datagram {
                            prop_assert_eq!(CookieReply::decode(&d).unwrap().cookie, t.cookie(Timestamp(now), src));
                        }
                    }
                    Step::Due(code) => {
                        let mode = mode_of(code);
                        let got: Vec<Dispatch> = t.due(Timestamp(now), RATE, mode).collect();
                        let period = 10 * MS;
                        let mut expected: Vec<Dispatch> = Vec::new();
                        for (&a, d) in model.iter_mut() {
                            if d.last_sent.is_none_or(|l| now - l >= period) {
                                let lost = matches!(d.last_mode, Some(0 | 2));
                                expected.push(Dispatch {
                                    addr: a,
                                    sequence: d.seq,
                                    reacquired: code == 1 && (lost || d.jumped),
                                    session: 0,
                                });
                                d.seq += 1;
                                d.last_sent = Some(now);
                                d.last_mode = Some(code);
                                d.jumped = false;
                            }
                        }
                        let key = |d: &Dispatch| (d.addr.to_string(), d.sequence);
                        let mut got_sorted = got.clone();
                        got_sorted.sort_by_key(key);
                        expected.sort_by_key(key);
                        prop_assert_eq!(got_sorted, expected);
                    }
                }
                prop_assert!(t.subscribers() <= MAX);
                t.expire(Timestamp(now));
                let dynamic = model.values().filter(|d| d.expires.is_some_and(|e| now < e)).count();
                prop_assert_eq!(t.subscribers(), dynamic);
            }
        }

        #[test]
        fn arbitrary_datagrams_never_panic_nor_reply_unless_well_formed(
            bytes in proptest::collection::vec(any::<u8>(), 0..200),
            port in any::<u16>(),
            now in any::<i64>(),
        ) {
            let mut t = SubscriptionTable::new(&config(2, 10.0, &[]), KEY);
            let r = t.on_datagram(Timestamp(now), SocketAddr::from(([127, 0, 0, 1], port)), &bytes);
            if SubscriptionRequest::decode(&bytes).is_err() {
                prop_assert!(r.datagram.is_none());
            }
            let _ = t.due(Timestamp(now), 100.0, Mode::Tracker).count();
            let _ = t.next_due(100.0);
        }
    }
}
