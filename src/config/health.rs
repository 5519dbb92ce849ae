//! `[health]`: the metrics endpoint (`docs/health.md`).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use toml::Spanned;

use super::diagnostics::Checker;
use super::paths::resolve_relative;
use super::raw;

/// `health.socket` when the key is absent, and where `trackfuse status`
/// looks by default (systemd's `RuntimeDirectory=trackfuse` makes the
/// directory).
pub const DEFAULT_HEALTH_SOCKET: &str = "/run/trackfuse/health.sock";

/// Longest Unix socket path the kernel takes (`sun_path` less its NUL).
pub const MAX_SOCKET_PATH: usize = 107;

/// `[health]`: the metrics endpoint, HTTP on a Unix socket and optionally
/// on a TCP address; at least one of the two.
#[derive(Debug, Clone, PartialEq)]
pub struct HealthConfig {
    /// `None` when `socket = ""`.
    pub socket: Option<PathBuf>,
    pub http: Option<SocketAddr>,
}

/// `[health]`: `socket` defaults to [`DEFAULT_HEALTH_SOCKET`] (`""` turns
/// it off, a relative path is relative to the config file); `http` is off
/// unless given; a table that turns both off is a mistake.
pub(super) fn validate(c: &mut Checker<'_>, h: &Spanned<raw::Health>, path: &Path) -> HealthConfig {
    let raw = h.get_ref();
    let socket = match &raw.socket {
        None => Some(PathBuf::from(DEFAULT_HEALTH_SOCKET)),
        Some(v) if v.get_ref().trim().is_empty() => None,
        Some(v) => {
            let p = resolve_relative(path, Path::new(v.get_ref().trim()));
            let len = p.as_os_str().len();
            if len > MAX_SOCKET_PATH {
                c.push(
                    v.span(),
                    "health.socket",
                    format!(
                        "{} is {len} bytes long; a Unix socket path may have at most {MAX_SOCKET_PATH}",
                        p.display()
                    ),
                );
            }
            Some(p)
        }
    };
    let http = match &raw.http {
        Some(v) if !v.get_ref().trim().is_empty() => c.socket_addr(v, "health.http"),
        _ => None,
    };
    let http_given = raw
        .http
        .as_ref()
        .is_some_and(|v| !v.get_ref().trim().is_empty());
    if socket.is_none() && !http_given {
        c.push(
            h.span(),
            "health",
            "socket = \"\" and no http: the endpoint would serve nothing; give one, or remove [health] to turn it off".to_string(),
        );
    }
    HealthConfig { socket, http }
}
