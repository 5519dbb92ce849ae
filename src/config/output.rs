//! `[output]`: the UDP pose stream, its subscription table and the key
//! that authenticates it.

use std::net::{Ipv4Addr, SocketAddr};
use std::path::{Path, PathBuf};

use toml::Spanned;

use trackfuse_protocol::auth::AuthKey;
use trackfuse_protocol::ip_network::IpNetwork;
use trackfuse_protocol::subscriptions::SubscriptionParams;

use super::diagnostics::Checker;
use super::paths::{resolve_relative, secret_mode_problem};
use super::ranges;
use super::raw;

/// `[output]`: the UDP pose stream.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputConfig {
    pub listen: SocketAddr,
    pub rate_hz: f64,
    pub lease_s: f64,
    pub max_subscribers: usize,
    /// Most leases one host (IP address) holds at once, 1 to
    /// [`MAX_SUBSCRIBERS`](trackfuse_protocol::subscriptions::MAX_SUBSCRIBERS).
    pub max_per_host: usize,
    pub allow: Vec<IpNetwork>,
    pub destinations: Vec<SocketAddr>,
    pub sick_destinations: Vec<SocketAddr>,
    /// IP TTL (hop limit) of multicast telegrams; 1 keeps them on the
    /// local network.
    pub multicast_ttl: u32,
    /// The IPv4 address of the interface multicast telegrams leave by;
    /// `None` lets the routing table choose.
    pub multicast_interface: Option<Ipv4Addr>,
    /// Whether multicast telegrams loop back to listeners on this host.
    pub multicast_loop: bool,
    /// `auth_key_file`, resolved against the config file's directory: a
    /// file readable by its owner only holding the shared key.
    pub auth_key_file: Option<PathBuf>,
    /// The key read from `auth_key_file` when the config was loaded: with
    /// it every datagram of the stream is authenticated
    /// (docs/udp-output.md, "Authenticated telegrams").
    pub auth_key: Option<AuthKey>,
}

impl Default for OutputConfig {
    fn default() -> Self {
        // The subscription table's keys take the table's own defaults.
        let table = SubscriptionParams::default();
        Self {
            listen: SocketAddr::from(([0, 0, 0, 0], 7700)),
            rate_hz: 100.0,
            lease_s: table.lease_s,
            max_subscribers: table.max_subscribers,
            max_per_host: table.max_per_host,
            allow: table.allow,
            destinations: table.destinations,
            sick_destinations: Vec::new(),
            multicast_ttl: 1,
            multicast_interface: None,
            multicast_loop: true,
            auth_key_file: None,
            auth_key: table.auth_key,
        }
    }
}

impl OutputConfig {
    /// The table of the SICK destinations: those only, no subscribers
    /// (the SICK message has no subscription handshake).
    pub fn sick_table(&self) -> SubscriptionParams {
        SubscriptionParams {
            destinations: self.sick_destinations.clone(),
            max_subscribers: 0,
            ..SubscriptionParams::from(self)
        }
    }
}

/// The subscription table's part of `[output]`.
impl From<&OutputConfig> for SubscriptionParams {
    fn from(output: &OutputConfig) -> Self {
        Self {
            lease_s: output.lease_s,
            max_subscribers: output.max_subscribers,
            max_per_host: output.max_per_host,
            allow: output.allow.clone(),
            destinations: output.destinations.clone(),
            auth_key: output.auth_key.clone(),
        }
    }
}

/// `[output]`: every key its default unless given; the networks allowed to
/// subscribe, the destinations, the multicast interface and the key file
/// each checked.
pub(super) fn validate(c: &mut Checker<'_>, o: &raw::Output, path: &Path) -> OutputConfig {
    let d = OutputConfig::default();
    let listen = o
        .listen
        .as_ref()
        .and_then(|v| c.socket_addr(v, "output.listen"))
        .unwrap_or(d.listen);
    // The subscription table is reserved up front: its range bounds it.
    let max_subscribers = usize::try_from(c.integer(
        &o.max_subscribers,
        &ranges::OUTPUT_MAX_SUBSCRIBERS,
        d.max_subscribers as i64,
    ))
    .unwrap_or(d.max_subscribers);
    let allow = allow(c, &o.allow, &d.allow);
    let max_per_host = usize::try_from(c.integer(
        &o.max_per_host,
        &ranges::OUTPUT_MAX_PER_HOST,
        d.max_per_host as i64,
    ))
    .unwrap_or(d.max_per_host);
    // Read now, so check-config judges the key itself, not just the path.
    let (auth_key_file, auth_key) = auth_key(c, &o.auth_key_file, path);
    let output = OutputConfig {
        listen,
        rate_hz: c.real(&o.rate_hz, &ranges::OUTPUT_RATE_HZ, d.rate_hz),
        lease_s: c.real(&o.lease_s, &ranges::OUTPUT_LEASE_S, d.lease_s),
        max_subscribers,
        allow,
        max_per_host,
        destinations: c.socket_addrs(&o.destinations, "output.destinations"),
        sick_destinations: c.socket_addrs(&o.sick_destinations, "output.sick_destinations"),
        multicast_ttl: u32::try_from(c.integer(
            &o.multicast_ttl,
            &ranges::OUTPUT_MULTICAST_TTL,
            d.multicast_ttl.into(),
        ))
        .unwrap_or(d.multicast_ttl),
        multicast_interface: multicast_interface(c, &o.multicast_interface),
        multicast_loop: o.multicast_loop.unwrap_or(d.multicast_loop),
        auth_key_file,
        auth_key,
    };
    check_destinations(c, o, &output);
    output
}

/// `allow`: networks in CIDR notation; the default when absent.
fn allow(
    c: &mut Checker<'_>,
    allow: &Option<Vec<Spanned<String>>>,
    default: &[IpNetwork],
) -> Vec<IpNetwork> {
    match allow {
        None => default.to_vec(),
        Some(list) => list
            .iter()
            .filter_map(|v| match v.get_ref().trim().parse::<IpNetwork>() {
                Ok(n) => Some(n),
                Err(why) => {
                    c.push(
                        v.span(),
                        "output.allow",
                        format!("{:?} is not a network: {why}; expected CIDR notation such as \"192.168.0.0/16\"", v.get_ref()),
                    );
                    None
                }
            })
            .collect(),
    }
}

/// `auth_key_file`, resolved against the config file's directory, and the
/// key read from it ([`read_auth_key`]; `None`, with an error, when it
/// cannot be).
fn auth_key(
    c: &mut Checker<'_>,
    auth_key_file: &Option<Spanned<String>>,
    path: &Path,
) -> (Option<PathBuf>, Option<AuthKey>) {
    let resolved = auth_key_file
        .as_ref()
        .map(|v| resolve_relative(path, Path::new(v.get_ref().trim())));
    let auth_key = resolved
        .as_ref()
        .zip(auth_key_file.as_ref())
        .and_then(|(p, v)| {
            read_auth_key(p)
                .map_err(|e| c.push(v.span(), "output.auth_key_file", e))
                .ok()
        });
    (resolved, auth_key)
}

/// `multicast_interface`: an IPv4 address.
fn multicast_interface(c: &mut Checker<'_>, v: &Option<Spanned<String>>) -> Option<Ipv4Addr> {
    v.as_ref().and_then(|v| {
            match v.get_ref().trim().parse::<Ipv4Addr>() {
                Ok(a) => Some(a),
                Err(_) => {
                    c.push(
                        v.span(),
                        "output.multicast_interface",
                        format!("{:?} is not an IPv4 address; expected the address of the interface, such as \"192.168.1.20\"", v.get_ref()),
                    );
                    None
                }
            }
    })
}

/// Every destination must be able to receive: a nonzero port and a
/// specific address.
fn check_destinations(c: &mut Checker<'_>, o: &raw::Output, output: &OutputConfig) {
    for (addr, field) in output
        .destinations
        .iter()
        .map(|a| (a, "output.destinations"))
        .chain(
            output
                .sick_destinations
                .iter()
                .map(|a| (a, "output.sick_destinations")),
        )
    {
        if addr.port() == 0 || addr.ip().is_unspecified() {
            let span = o
                .destinations
                .iter()
                .chain(o.sick_destinations.iter())
                .flatten()
                .find(|v| v.get_ref().trim().parse::<SocketAddr>().ok() == Some(*addr))
                .map_or(0..0, |v| v.span());
            c.push(
                span,
                field,
                format!("{addr} cannot receive telegrams; expected a destination with a nonzero port and a specific address"),
            );
        }
    }
}

/// The key of an `output.auth_key_file` (or `listen --auth-key-file`):
/// a regular file readable by its owner only, as for
/// `mqtt.password_file`, holding 64 hexadecimal digits
/// ([`trackfuse_protocol::auth::AuthKey::from_hex_text`]). The error names
/// the file and what is wrong.
pub fn read_auth_key(p: &Path) -> Result<AuthKey, String> {
    use std::io::Read as _;
    let meta = std::fs::metadata(p).map_err(|e| format!("cannot read {}: {e}", p.display()))?;
    if !meta.is_file() {
        return Err(format!("{} is not a regular file", p.display()));
    }
    if let Some(problem) = secret_mode_problem(p, &meta) {
        return Err(problem);
    }
    // A key file is 64 digits and a newline; read a little more than that
    // at most, so a wrong path (a log, /dev/zero) is refused, not slurped.
    let mut text = String::new();
    std::fs::File::open(p)
        .and_then(|f| f.take(256).read_to_string(&mut text))
        .map_err(|e| format!("cannot read {}: {e}", p.display()))?;
    AuthKey::from_hex_text(&text).map_err(|e| format!("{}: {e}", p.display()))
}
