//! `[alignment]`: `C_g^n`, inline or a station of an alignment file.

use std::path::{Path, PathBuf};

use nalgebra::Matrix3;
use toml::Spanned;

use super::alignment_file::AlignmentFile;
use super::diagnostics::{Checker, quoted};
use super::paths::resolve_relative;
use super::raw;
use super::rotation::{exact_rotation, rows_to_matrix};

/// `[alignment]`: `C_g^n`, from the config itself or from an alignment file.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignmentConfig {
    /// `C_g^n`, projected onto the exact nearest proper rotation.
    pub c_g_n: Matrix3<f64>,
    pub source: AlignmentSource,
}

/// Where [`AlignmentConfig::c_g_n`] came from (the daemon re-reads a file on
/// reload).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum AlignmentSource {
    /// `alignment.c_g_n` in the config.
    Inline,
    /// A station of an alignment file; `path` is resolved against the
    /// config file's directory.
    File { path: PathBuf, station: String },
}

/// `[alignment]`: exactly one of `c_g_n` and `file` (with `station`).
/// Problems in the alignment file itself are reported against that file.
pub(super) fn validate(
    c: &mut Checker<'_>,
    al: &Spanned<raw::Alignment>,
    config_path: &Path,
) -> Option<AlignmentConfig> {
    let a = al.get_ref();
    match (&a.c_g_n, &a.file) {
        (Some(rows), None) => {
            if let Some(st) = &a.station {
                c.push(
                    st.span(),
                    "alignment.station",
                    "only valid together with alignment.file".to_string(),
                );
            }
            let c_g_n = c.rotation(rows, "alignment.c_g_n")?;
            Some(AlignmentConfig {
                c_g_n,
                source: AlignmentSource::Inline,
            })
        }
        (None, Some(file)) => from_file(c, file, &a.station, config_path),
        (Some(rows), Some(file)) => {
            let start = rows.span().start.max(file.span().start);
            c.push(
                start..start,
                "alignment",
                "both c_g_n and file are given; expected exactly one (c_g_n, or file with station)"
                    .to_string(),
            );
            None
        }
        (None, None) => {
            c.push(
                al.span(),
                "alignment",
                "expected exactly one of c_g_n, or file with station; found neither".to_string(),
            );
            None
        }
    }
}

/// `alignment.file` and `alignment.station`: the station's `C_g^n` from the
/// alignment file, resolved against the config file's directory.
fn from_file(
    c: &mut Checker<'_>,
    file: &Spanned<String>,
    station: &Option<Spanned<String>>,
    config_path: &Path,
) -> Option<AlignmentConfig> {
    let Some(station) = station else {
        c.push(
            file.span(),
            "alignment.station",
            "missing; alignment.file needs alignment.station, the name of the station to use"
                .to_string(),
        );
        return None;
    };
    let file_path = resolve_relative(config_path, Path::new(file.get_ref()));
    let text = match crate::files::read_text_bounded(&file_path, crate::files::MAX_CONFIG_BYTES) {
        Ok(t) => t,
        Err(e) => {
            c.push(
                file.span(),
                "alignment.file",
                format!("{}: {e}", file_path.display()),
            );
            return None;
        }
    };
    let af = match AlignmentFile::parse(&text, &file_path) {
        Ok(af) => af,
        Err(errs) => {
            c.extend(errs);
            return None;
        }
    };
    let Some(st) = af.station(station.get_ref()) else {
        let names: Vec<&str> = af.stations.iter().map(|s| s.name.as_str()).collect();
        c.push(
            station.span(),
            "alignment.station",
            format!(
                "no station {:?} in {}; it has {}",
                station.get_ref(),
                file_path.display(),
                quoted(&names)
            ),
        );
        return None;
    };
    // AlignmentFile::parse has checked it is a rotation; make it exact.
    let c_g_n = exact_rotation(&rows_to_matrix(&st.c_g_n));
    Some(AlignmentConfig {
        c_g_n,
        source: AlignmentSource::File {
            path: file_path,
            station: station.get_ref().clone(),
        },
    })
}
