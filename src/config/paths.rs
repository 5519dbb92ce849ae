//! The files a config names: paths resolved against the config file's
//! directory, files that must exist, and the rule for a file that holds a
//! secret (readable by its owner only).

use std::path::{Path, PathBuf};

use toml::Spanned;

use super::diagnostics::Checker;

/// `p` relative to the directory of `base_file`, unless absolute.
pub(super) fn resolve_relative(base_file: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        return p.to_path_buf();
    }
    match base_file.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir.join(p),
        _ => p.to_path_buf(),
    }
}

/// A file named by the config that must exist (resolved against the
/// config file's directory); `secret`: readable by its owner only
/// ([`secret_mode_problem`]). Problems are pushed at the value's span under
/// `field`; the path is returned whenever a value was given.
pub(super) fn checked_file(
    c: &mut Checker<'_>,
    config_path: &Path,
    v: &Option<Spanned<String>>,
    field: &str,
    secret: bool,
) -> Option<PathBuf> {
    let s = v.as_ref()?;
    let p = resolve_relative(config_path, Path::new(s.get_ref().trim()));
    match std::fs::metadata(&p) {
        Ok(meta) if meta.is_file() => {
            if let Some(problem) = secret.then(|| secret_mode_problem(&p, &meta)).flatten() {
                c.push(s.span(), field, problem);
            }
        }
        Ok(_) => c.push(
            s.span(),
            field,
            format!("{} is not a regular file", p.display()),
        ),
        Err(e) => c.push(s.span(), field, format!("cannot read {}: {e}", p.display())),
    }
    Some(p)
}

/// What is wrong with the permissions of a file that holds a secret: any
/// access by group or others.
pub(super) fn secret_mode_problem(p: &Path, meta: &std::fs::Metadata) -> Option<String> {
    use std::os::unix::fs::PermissionsExt as _;
    let mode = meta.permissions().mode() & 0o777;
    (mode & 0o077 != 0).then(|| format!("{} is readable or writable by group or others (mode {mode:04o}); it holds a secret: chmod 600 it, owned by the service user", p.display()))
}
