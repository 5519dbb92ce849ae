//! `[site]`: where on Earth the tracker stands.

use super::diagnostics::Checker;
use super::ranges;
use super::raw;

/// `[site]`: where on Earth the tracker stands.
#[derive(Debug, Clone, PartialEq)]
pub struct SiteConfig {
    /// Geodetic latitude, degrees, in (-90, 90). Required.
    pub latitude_deg: f64,
    /// Ellipsoidal height, m (default 0).
    pub height_m: f64,
    /// Local gravity, m/s^2, overriding the normal-gravity model when given.
    pub gravity_mps2: Option<f64>,
}

/// `[site]`: `latitude_deg` required, `height_m` 0 unless given,
/// `gravity_mps2` the normal-gravity model's unless given.
pub(super) fn validate(c: &mut Checker<'_>, s: &raw::Site) -> SiteConfig {
    let latitude_deg = c.in_range(&s.latitude_deg, &ranges::SITE_LATITUDE_DEG);
    let height_m = c.real(&s.height_m, &ranges::SITE_HEIGHT_M, 0.0);
    let gravity_mps2 = s
        .gravity_mps2
        .as_ref()
        .map(|g| c.in_range(g, &ranges::SITE_GRAVITY_MPS2));
    SiteConfig {
        latitude_deg,
        height_m,
        gravity_mps2,
    }
}
