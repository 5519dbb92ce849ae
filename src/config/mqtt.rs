//! `[mqtt]`: VDA 5050 to a fleet manager through an MQTT broker
//! (`docs/mqtt.md`): the keys, and the files they name read and parsed as
//! the daemon will (`service::mqtt` builds its client from
//! [`MqttConfig::password`] and [`MqttConfig::tls_config`]), so that
//! `check-config` refuses what the daemon could not start with.

use std::net::Ipv6Addr;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use rustls::pki_types::pem::PemObject as _;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use toml::Spanned;

use trackfuse_protocol::vda5050::{MapTransform, Version};

use super::diagnostics::Checker;
use super::paths::checked_file;
use super::ranges;
use super::raw;

/// `[mqtt]`: VDA 5050 `visualization` and `connection` to a fleet manager
/// through an MQTT broker (`docs/mqtt.md`). Paths
/// are resolved against the config file's directory; the password itself
/// is read by the daemon at start, never kept here.
#[derive(Debug, Clone, PartialEq)]
pub struct MqttConfig {
    /// Host name or IP address of the broker, and its port (default 1883,
    /// 8883 with TLS).
    pub broker_host: String,
    pub broker_port: u16,
    /// Default `trackfuse-` and the serial number.
    pub client_id: String,
    pub username: Option<String>,
    /// Holds the password (one line); readable by its owner only.
    pub password_file: Option<PathBuf>,
    /// TLS when given: the CA that signed the broker's certificate (PEM).
    pub tls_ca: Option<PathBuf>,
    /// A client certificate and its key (PEM), both or neither.
    pub tls_cert: Option<PathBuf>,
    pub tls_key: Option<PathBuf>,
    pub interface_name: String,
    pub manufacturer: String,
    pub serial_number: String,
    pub map_id: String,
    pub version: Version,
    /// `visualization` messages per second.
    pub rate_hz: f64,
    /// Where n lies in the map frame (`map_transform = [x_m, y_m,
    /// theta_deg]`).
    pub map_transform: MapTransform,
}

/// `[mqtt]`: every key checked, every problem recorded (`docs/mqtt.md`).
/// `manufacturer`, `serial_number` and `map_id` are required: they name
/// the vehicle and its map to the fleet manager, and no default could be
/// right for two vehicles. A password or TLS key file readable by group or
/// others is refused (it holds a secret).
pub(super) fn validate(c: &mut Checker<'_>, m: &Spanned<raw::Mqtt>, path: &Path) -> MqttConfig {
    let raw = m.get_ref();
    let table = m.span();
    let interface_name = topic_level(
        c,
        &table,
        &raw.interface_name,
        "interface_name",
        Some("uagv"),
    );
    let manufacturer = topic_level(c, &table, &raw.manufacturer, "manufacturer", None);
    let serial_number = topic_level(c, &table, &raw.serial_number, "serial_number", None);
    if let Some(s) = &raw.serial_number {
        check_serial_number(c, s);
    }
    let map_id = match &raw.map_id {
        Some(s) => s.get_ref().clone(),
        None => {
            c.push(
                table.clone(),
                "mqtt.map_id",
                "map_id is required in [mqtt] (the map the positions are in)".to_string(),
            );
            String::new()
        }
    };
    let version = version(c, &raw.version);
    let rate_hz = c.real(&raw.rate_hz, &ranges::MQTT_RATE_HZ, 10.0);
    let map_transform = map_transform(c, &raw.map_transform);
    let files = Files::check(c, raw, path);
    let username = raw.username.as_ref().map(|s| s.get_ref().clone());
    check_pairs(c, raw);
    let default_port = if raw.tls_ca.is_some() { 8883 } else { 1883 };
    let (broker_host, broker_port) = match &raw.broker {
        None => ("127.0.0.1".to_string(), default_port),
        Some(s) => parse_broker(s.get_ref(), default_port).unwrap_or_else(|e| {
            c.push(s.span(), "mqtt.broker", e);
            (String::new(), default_port)
        }),
    };
    let client_id = client_id(c, &raw.client_id, &serial_number);
    let config = MqttConfig {
        broker_host,
        broker_port,
        client_id,
        username,
        password_file: files.password_file,
        tls_ca: files.tls_ca,
        tls_cert: files.tls_cert,
        tls_key: files.tls_key,
        interface_name,
        manufacturer,
        serial_number,
        map_id,
        version,
        rate_hz,
        map_transform,
    };
    // The files read and parsed as the daemon will (a CA that is not a
    // certificate fails here, not in a restart loop), each problem at its
    // key.
    if files.readable {
        for problem in config.check_files() {
            let span = match problem.key {
                "password_file" => &raw.password_file,
                "tls_ca" => &raw.tls_ca,
                "tls_cert" => &raw.tls_cert,
                _ => &raw.tls_key,
            }
            .as_ref()
            .map_or(table.clone(), |s| s.span());
            c.push(span, &format!("mqtt.{}", problem.key), problem.message);
        }
    }
    config
}

/// A topic level: no MQTT wildcard or separator, no control characters;
/// `default` when absent, else required (an error at the `[mqtt]` header).
fn topic_level(
    c: &mut Checker<'_>,
    table: &Range<usize>,
    v: &Option<Spanned<String>>,
    key: &str,
    default: Option<&str>,
) -> String {
    let field = format!("mqtt.{key}");
    match v {
        None => match default {
            Some(d) => d.to_string(),
            None => {
                c.push(table.clone(), &field, format!("{key} is required in [mqtt] (the fleet manager tells vehicles and maps apart by it)"));
                String::new()
            }
        },
        Some(s) => {
            let text = s.get_ref();
            if text.is_empty()
                || text.chars().any(|ch| {
                    matches!(ch, '/' | '+' | '#') || ch.is_control() || ch.is_whitespace()
                })
            {
                c.push(s.span(), &field, format!("{text:?} cannot be an MQTT topic level; expected a non-empty name without '/', '+', '#', spaces or control characters"));
            }
            text.clone()
        }
    }
}

/// VDA 5050: A-Z, a-z, 0-9, underscore, dot, colon and minus only in a
/// serial number (what the topic-level check refused is not reported
/// twice).
fn check_serial_number(c: &mut Checker<'_>, s: &Spanned<String>) {
    let text = s.get_ref();
    let level_ok = !text
        .chars()
        .any(|ch| matches!(ch, '/' | '+' | '#') || ch.is_control() || ch.is_whitespace());
    if !text.is_empty()
        && level_ok
        && !text
            .chars()
            .all(|ch| ch.is_ascii_alphanumeric() || matches!(ch, '_' | '.' | ':' | '-'))
    {
        c.push(s.span(), "mqtt.serial_number", format!("{text:?} has characters VDA 5050 does not allow in a serial number; expected only A-Z, a-z, 0-9, '_', '.', ':' and '-'"));
    }
}

/// `version`: a VDA 5050 version; the default when absent.
fn version(c: &mut Checker<'_>, v: &Option<Spanned<String>>) -> Version {
    match v {
        None => Version::default(),
        Some(s) => s.get_ref().parse().unwrap_or_else(|e: String| {
            c.push(s.span(), "mqtt.version", e);
            Version::default()
        }),
    }
}

/// `map_transform = [x_m, y_m, theta_deg]`, each in its range; the
/// identity when absent.
fn map_transform(c: &mut Checker<'_>, v: &Option<Spanned<Vec<f64>>>) -> MapTransform {
    match v {
        None => MapTransform::default(),
        Some(v) => match v.get_ref().as_slice() {
            &[x_m, y_m, theta_deg]
                if ranges::MQTT_MAP_TRANSFORM_XY.bounds.contains(x_m)
                    && ranges::MQTT_MAP_TRANSFORM_XY.bounds.contains(y_m)
                    && ranges::MQTT_MAP_TRANSFORM_THETA.bounds.contains(theta_deg) =>
            {
                MapTransform {
                    x_m,
                    y_m,
                    theta_rad: theta_deg.to_radians(),
                }
            }
            other => {
                c.push(
                    v.span(),
                    "mqtt.map_transform",
                    format!(
                        "{other:?} is not a transform; expected [x_m, y_m, theta_deg] (n's origin and x axis in the map frame), x_m and y_m in {}, theta_deg in {}",
                        ranges::MQTT_MAP_TRANSFORM_XY.bounds.describe(),
                        ranges::MQTT_MAP_TRANSFORM_THETA.bounds.describe()
                    ),
                );
                MapTransform::default()
            }
        },
    }
}

/// The four files of `[mqtt]`, each resolved and checked to exist (the
/// password and the TLS key readable by their owner only).
struct Files {
    password_file: Option<PathBuf>,
    tls_ca: Option<PathBuf>,
    tls_cert: Option<PathBuf>,
    tls_key: Option<PathBuf>,
    /// No problem with any of them: they can be read and parsed next.
    readable: bool,
}

impl Files {
    fn check(c: &mut Checker<'_>, raw: &raw::Mqtt, path: &Path) -> Self {
        let file = |c: &mut Checker<'_>, v: &Option<Spanned<String>>, key: &str, secret: bool| {
            checked_file(c, path, v, &format!("mqtt.{key}"), secret)
        };
        let errors_before = c.error_count();
        let password_file = file(c, &raw.password_file, "password_file", true);
        let tls_ca = file(c, &raw.tls_ca, "tls_ca", false);
        let tls_cert = file(c, &raw.tls_cert, "tls_cert", false);
        let tls_key = file(c, &raw.tls_key, "tls_key", true);
        Self {
            password_file,
            tls_ca,
            tls_cert,
            tls_key,
            readable: c.error_count() == errors_before,
        }
    }
}

/// The keys that need another: a password its username, a client
/// certificate its key (and the reverse) and TLS.
fn check_pairs(c: &mut Checker<'_>, raw: &raw::Mqtt) {
    if let (Some(s), None) = (&raw.password_file, &raw.username) {
        c.push(
            s.span(),
            "mqtt.password_file",
            "a password without a username; add mqtt.username".to_string(),
        );
    }
    match (&raw.tls_cert, &raw.tls_key) {
        (Some(s), None) => c.push(
            s.span(),
            "mqtt.tls_cert",
            "a client certificate without its key; add mqtt.tls_key".to_string(),
        ),
        (None, Some(s)) => c.push(
            s.span(),
            "mqtt.tls_key",
            "a client key without its certificate; add mqtt.tls_cert".to_string(),
        ),
        _ => {}
    }
    if let (None, Some(s)) = (&raw.tls_ca, raw.tls_cert.as_ref().or(raw.tls_key.as_ref())) {
        c.push(s.span(), "mqtt.tls_ca", "a client certificate needs TLS, which mqtt.tls_ca turns on; add the CA that signed the broker's certificate".to_string());
    }
}

/// `client_id`: 1 to 65535 bytes without control characters; default
/// `trackfuse-` and the serial number.
fn client_id(c: &mut Checker<'_>, v: &Option<Spanned<String>>, serial_number: &str) -> String {
    match v {
        None => format!("trackfuse-{serial_number}"),
        Some(s) => {
            let text = s.get_ref();
            if text.is_empty() || text.len() > 65_535 || text.chars().any(char::is_control) {
                c.push(s.span(), "mqtt.client_id", format!("{text:?} cannot be an MQTT client id; expected 1 to 65535 bytes without control characters"));
            }
            text.clone()
        }
    }
}

/// `host`, `host:port`, `[v6]` or `[v6]:port`.
pub(super) fn parse_broker(text: &str, default_port: u16) -> Result<(String, u16), String> {
    let t = text.trim();
    let bad = || {
        format!(
            "{text:?} is not a broker address; expected HOST or HOST:PORT such as \"broker.local:1883\", \"127.0.0.1:1883\" or \"[::1]:1883\""
        )
    };
    let (host, port) = if let Some(rest) = t.strip_prefix('[') {
        let (h, after) = rest.split_once(']').ok_or_else(bad)?;
        h.parse::<Ipv6Addr>().map_err(|_| bad())?;
        match after {
            "" => (h, None),
            p => (h, Some(p.strip_prefix(':').ok_or_else(bad)?)),
        }
    } else {
        match t.rsplit_once(':') {
            Some((h, p)) if !h.contains(':') => (h, Some(p)),
            Some(_) => return Err(bad()),
            None => (t, None),
        }
    };
    if host.is_empty()
        || host
            .chars()
            .any(|ch| ch.is_whitespace() || ch.is_control() || ch == '/')
    {
        return Err(bad());
    }
    let port = match port {
        None => default_port,
        Some(p) => p.parse::<u16>().ok().filter(|&p| p > 0).ok_or_else(bad)?,
    };
    Ok((host.to_string(), port))
}

/// A problem with one of `[mqtt]`'s files: its key (without `mqtt.`) and
/// what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FileProblem {
    pub key: &'static str,
    pub message: String,
}

impl FileProblem {
    fn new(key: &'static str, message: String) -> Self {
        Self { key, message }
    }
}

impl std::fmt::Display for FileProblem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "mqtt.{}: {}", self.key, self.message)
    }
}

impl std::error::Error for FileProblem {}

impl MqttConfig {
    /// Reads the password file and loads the TLS files exactly as the
    /// daemon does when it starts ([`MqttConfig::password`],
    /// [`MqttConfig::tls_config`]), and says what would fail: the
    /// validation (and so `check-config`) refuses a config whose CA,
    /// certificate or key does not parse, instead of a daemon that starts
    /// and fails.
    pub fn check_files(&self) -> Vec<FileProblem> {
        let mut problems = Vec::new();
        if self.username.is_some()
            && let Some(p) = &self.password_file
            && let Err(e) = read_password(p)
        {
            problems.push(e);
        }
        if let Err(e) = self.tls_config() {
            problems.push(e);
        }
        problems
    }

    /// The password sent with `username`: the first line of
    /// `password_file`, or empty without one.
    pub fn password(&self) -> Result<String, FileProblem> {
        match &self.password_file {
            Some(p) => read_password(p),
            None => Ok(String::new()),
        }
    }

    /// rustls with the ring provider, the CA of `tls_ca` as the only root,
    /// and the client certificate when given; `None` without `tls_ca`.
    pub fn tls_config(&self) -> Result<Option<rustls::ClientConfig>, FileProblem> {
        let Some(ca) = &self.tls_ca else {
            return Ok(None);
        };
        let certs =
            |key: &'static str, path: &Path| -> Result<Vec<CertificateDer<'static>>, FileProblem> {
                let list = CertificateDer::pem_file_iter(path)
                    .and_then(|i| i.collect::<Result<Vec<_>, _>>())
                    .map_err(|e| {
                        FileProblem::new(
                            key,
                            format!("cannot read certificates from {}: {e}", path.display()),
                        )
                    })?;
                if list.is_empty() {
                    return Err(FileProblem::new(
                        key,
                        format!("{} holds no PEM certificate", path.display()),
                    ));
                }
                Ok(list)
            };
        let mut roots = rustls::RootCertStore::empty();
        for cert in certs("tls_ca", ca)? {
            roots.add(cert).map_err(|e| {
                FileProblem::new(
                    "tls_ca",
                    format!("{}: not a usable CA certificate: {e}", ca.display()),
                )
            })?;
        }
        // rustls 0.23.48 deprecates ring for lacking post-quantum key
        // exchange; its other provider, aws-lc, needs cmake to build, which a
        // plain Debian machine lacks. The classical suites are what Mosquitto
        // and the usual brokers offer.
        #[allow(deprecated)]
        let provider = rustls::crypto::ring::default_provider();
        let builder = rustls::ClientConfig::builder_with_provider(Arc::new(provider))
            .with_safe_default_protocol_versions()
            .map_err(|e| FileProblem::new("tls_ca", format!("TLS for [mqtt]: {e}")))?
            .with_root_certificates(roots);
        let config = match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => {
                let chain = certs("tls_cert", cert)?;
                let key_der = PrivateKeyDer::from_pem_file(key).map_err(|e| {
                    FileProblem::new(
                        "tls_key",
                        format!("cannot read a private key from {}: {e}", key.display()),
                    )
                })?;
                builder.with_client_auth_cert(chain, key_der).map_err(|e| {
                    FileProblem::new(
                        "tls_key",
                        format!(
                            "{} and {} (mqtt.tls_cert) do not make a client certificate: {e}",
                            key.display(),
                            cert.display()
                        ),
                    )
                })?
            }
            _ => builder.with_no_client_auth(),
        };
        Ok(Some(config))
    }
}

/// The first line of the password file, without its line end.
fn read_password(path: &Path) -> Result<String, FileProblem> {
    let text = std::fs::read_to_string(path).map_err(|e| {
        FileProblem::new(
            "password_file",
            format!("cannot read {}: {e}", path.display()),
        )
    })?;
    let line = text.lines().next().unwrap_or("");
    if line.is_empty() {
        return Err(FileProblem::new(
            "password_file",
            format!(
                "{} is empty; expected the password on its first line",
                path.display()
            ),
        ));
    }
    Ok(line.to_string())
}
