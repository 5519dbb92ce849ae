//! The repository explains itself: every file a comment or a document
//! names is in the clone, and nothing names a file outside it.
//!
//! Scans the sources, manifests, docs, configs and deploy files for paths
//! such as `docs/udp-output.md`, `crates/trackfuse-core/src/engine.rs` or
//! `tests/data/protocols/test-vectors.json`, and for the forms that used to
//! point outside (the shared folder beside the project, the contract
//! document by its old name).

use std::fs;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The text files of the repository that can name other files.
fn files() -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack: Vec<PathBuf> = [
        "src", "crates", "tests", "benches", "fuzz", "docs", "config", "deploy", "man", ".ci",
    ]
    .iter()
    .map(|d| root().join(d))
    .collect();
    for f in ["README.md", "Cargo.toml"] {
        out.push(root().join(f));
    }
    while let Some(dir) = stack.pop() {
        let Ok(entries) = fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_string_lossy().to_string();
            if path.is_dir() {
                // Recorded data and build output name no files.
                if !matches!(name.as_str(), "target" | "data" | "corpus" | "artifacts") {
                    stack.push(path);
                }
                continue;
            }
            let text_like = [
                ".rs", ".md", ".toml", ".sh", ".service", ".rules", ".1", "run",
            ]
            .iter()
            .any(|e| name.ends_with(e))
                || path.parent().is_some_and(|p| p.ends_with("deploy/debian"));
            if text_like {
                out.push(path);
            }
        }
    }
    out
}

/// Repository-relative paths named in `text`: a known top-level directory
/// followed by path characters and ending in a file name with an extension.
fn named_paths(text: &str) -> Vec<(String, usize)> {
    const TOPS: [&str; 9] = [
        "docs/", "src/", "crates/", "tests/", "benches/", "fuzz/", "config/", "deploy/", "man/",
    ];
    let mut out = Vec::new();
    for (no, line) in text.lines().enumerate() {
        let bytes = line.as_bytes();
        for top in TOPS {
            for (start, _) in line.match_indices(top) {
                // Only at the start of a path: not `foo/docs/x.md`, not
                // `../docs/x.md` (relative links are checked as written).
                if start > 0 {
                    let b = bytes[start - 1];
                    if b.is_ascii_alphanumeric() || matches!(b, b'/' | b'_' | b'-' | b'.' | b'$') {
                        continue;
                    }
                }
                let end = line[start..]
                    .find(|c: char| !(c.is_ascii_alphanumeric() || "/._-".contains(c)))
                    .map_or(line.len(), |e| start + e);
                let path = line[start..end].trim_end_matches(['.', '/']);
                let file = path.rsplit('/').next().unwrap_or("");
                // A file with an extension; globs and placeholders are not paths.
                if file.contains('.') && !path.contains("..") && !path.contains('*') {
                    out.push((path.to_string(), no + 1));
                }
            }
        }
    }
    out
}

fn relative(p: &Path) -> String {
    p.strip_prefix(root()).unwrap().display().to_string()
}

#[test]
fn every_named_file_is_in_the_repository() {
    let mut missing = Vec::new();
    for f in files() {
        let Ok(text) = fs::read_to_string(&f) else {
            continue;
        };
        for (path, line) in named_paths(&text) {
            // Paths a user creates or the build makes are not ours to ship.
            let made =
                path.starts_with("target/") || path.contains("/target/") || path.ends_with(".new");
            let in_fuzz =
                f.starts_with(root().join("fuzz")) && root().join("fuzz").join(&path).exists();
            if !made && !in_fuzz && !root().join(&path).exists() {
                missing.push(format!("{}:{line}: {path}", relative(&f)));
            }
        }
    }
    assert!(
        missing.is_empty(),
        "files named but not in the repository:\n{}",
        missing.join("\n")
    );
}

#[test]
fn nothing_names_a_file_outside_the_repository() {
    // Spelled in pieces, so that this file matches no grep for them
    // either.
    let forbidden = [
        concat!("../", "shared"),
        concat!("shared/", "protocols"),
        concat!("shared/", "docs"),
        concat!("INTER", "FACES.md"),
    ];
    let mut found = Vec::new();
    for f in files() {
        let Ok(text) = fs::read_to_string(&f) else {
            continue;
        };
        for (no, line) in text.lines().enumerate() {
            for bad in forbidden {
                if line.contains(bad) {
                    found.push(format!("{}:{}: {}", relative(&f), no + 1, line.trim()));
                }
            }
        }
    }
    assert!(
        found.is_empty(),
        "references outside the repository:\n{}",
        found.join("\n")
    );
}

#[test]
fn the_scan_sees_paths() {
    let found = named_paths(
        "see `docs/udp-output.md`, \"x\"; crates/trackfuse-core/src/engine.rs and foo/docs/no.md ../docs/no2.md docs/*.md src/",
    );
    let paths: Vec<&str> = found.iter().map(|(p, _)| p.as_str()).collect();
    assert_eq!(
        paths,
        ["docs/udp-output.md", "crates/trackfuse-core/src/engine.rs"]
    );
}
