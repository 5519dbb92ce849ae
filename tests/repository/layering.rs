//! The layering, checked: no import circle between the files of a crate,
//! and the lower crates free of what their layer forbids
//! (`docs/architecture.md`). The direction between the crates needs no
//! test: `trackfuse-core` and `trackfuse-protocol` cannot name the crates
//! above them, as cargo builds them first.
//!
//! The module graph is read from the sources: every `crate::a::b` and
//! `super::x` path outside a `#[cfg(test)]` module is an edge from its file
//! to the file of the longest module prefix it names. A circle among those
//! edges is an error, with the files and the lines that close it.

use std::collections::{BTreeMap, BTreeSet};
use std::fs;
use std::path::{Path, PathBuf};

/// The files of a crate by module path (`["service", "health"]`), each
/// with its non-test text.
fn modules(src: &Path) -> BTreeMap<Vec<String>, (PathBuf, String)> {
    let mut out = BTreeMap::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let rel = path.strip_prefix(src).unwrap();
            let mut module: Vec<String> = rel
                .iter()
                .map(|c| c.to_string_lossy().trim_end_matches(".rs").to_string())
                .collect();
            if matches!(
                module.last().map(String::as_str),
                Some("mod" | "lib" | "main")
            ) {
                module.pop();
            }
            let text = fs::read_to_string(&path).unwrap();
            out.insert(module, (path, without_tests(&text)));
        }
    }
    out
}

/// The text before the file's `#[cfg(test)]` module, comments blanked
/// (a path in a doc comment is not an import).
fn without_tests(text: &str) -> String {
    let code = match text.find("#[cfg(test)]\nmod tests") {
        Some(i) => &text[..i],
        None => match text.find("#[cfg(test)]\npub(crate) mod tests") {
            Some(i) => &text[..i],
            None => text,
        },
    };
    code.lines()
        .map(|l| match l.find("//") {
            Some(i) => &l[..i],
            None => l,
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// The module paths a file's text names: `crate::a::b::C`, the items of
/// `use crate::{a::b, c}` groups, and `super::x` resolved against `here`.
fn named_paths(text: &str, here: &[String], is_dir_module: bool) -> Vec<(Vec<String>, usize)> {
    let mut out = Vec::new();
    for (no, line) in text.lines().enumerate() {
        for (start, _) in line.match_indices("crate::") {
            if start > 0 && is_ident_char(line.as_bytes()[start - 1]) {
                continue;
            }
            let rest = &line[start + "crate::".len()..];
            if let Some(group) = rest.strip_prefix('{') {
                let end = group.find('}').unwrap_or(group.len());
                for item in group[..end].split(',') {
                    out.push((segments(item.trim()), no + 1));
                }
            } else {
                out.push((segments(rest), no + 1));
            }
        }
        for (start, _) in line.match_indices("super::") {
            if start > 0
                && (is_ident_char(line.as_bytes()[start - 1]) || line.as_bytes()[start - 1] == b':')
            {
                continue;
            }
            let mut base: Vec<String> = here.to_vec();
            // In `a/mod.rs` (module a), `super` is a's parent; in `a/b.rs`
            // (module a::b) it is a.
            let _ = is_dir_module;
            base.pop();
            let mut rest = &line[start + "super::".len()..];
            while let Some(r) = rest.strip_prefix("super::") {
                base.pop();
                rest = r;
            }
            base.extend(segments(rest));
            out.push((base, no + 1));
        }
    }
    out
}

fn is_ident_char(b: u8) -> bool {
    b.is_ascii_alphanumeric() || b == b'_'
}

fn segments(path: &str) -> Vec<String> {
    path.split("::")
        .map(|s| {
            s.chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect::<String>()
        })
        .take_while(|s| !s.is_empty())
        .collect()
}

/// Circles among the files of the crate at `src`, each as the files and
/// the line of each edge.
fn circles(src: &Path) -> Vec<String> {
    let mods = modules(src);
    let mut edges: BTreeMap<Vec<String>, BTreeMap<Vec<String>, usize>> = BTreeMap::new();
    for (module, (path, text)) in &mods {
        let is_dir = path.file_name().is_some_and(|n| n == "mod.rs");
        for (named, line) in named_paths(text, module, is_dir) {
            // The longest prefix that is a file of the crate.
            let target = (1..=named.len())
                .rev()
                .map(|n| named[..n].to_vec())
                .find(|p| mods.contains_key(p));
            let Some(target) = target else { continue };
            // A module naming its own children or itself is not a circle.
            if target.starts_with(module) {
                continue;
            }
            edges
                .entry(module.clone())
                .or_default()
                .entry(target)
                .or_insert(line);
        }
    }
    // Every circle through each module, found by a depth-first search
    // from it to itself (the graphs are small).
    let mut found = BTreeSet::new();
    let mut report = Vec::new();
    for start in mods.keys() {
        let mut stack = vec![(start.clone(), vec![start.clone()])];
        while let Some((at, trail)) = stack.pop() {
            for next in edges.get(&at).into_iter().flat_map(|e| e.keys()) {
                if next == start {
                    let mut key: Vec<_> = trail.clone();
                    key.sort();
                    if found.insert(key) {
                        let mut text = String::new();
                        for w in trail.windows(2).chain(std::iter::once(
                            &[trail[trail.len() - 1].clone(), start.clone()][..],
                        )) {
                            let line = edges[&w[0]][&w[1]];
                            text += &format!(
                                "{} (line {line}) -> {}; ",
                                w[0].join("::"),
                                w[1].join("::")
                            );
                        }
                        report.push(text);
                    }
                } else if !trail.contains(next) && trail.len() < 8 {
                    let mut t = trail.clone();
                    t.push(next.clone());
                    stack.push((next.clone(), t));
                }
            }
        }
    }
    report
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn no_import_circle_inside_a_crate() {
    for src in [
        "src",
        "crates/trackfuse-core/src",
        "crates/trackfuse-protocol/src",
    ] {
        let c = circles(&root().join(src));
        assert!(c.is_empty(), "import circles in {src}:\n{}", c.join("\n"));
    }
}

/// The `[dependencies]` of a manifest, by name.
fn dependencies(manifest: &str) -> BTreeSet<String> {
    let text = fs::read_to_string(root().join(manifest)).unwrap();
    let value: toml::Table = toml::from_str(&text).unwrap();
    value
        .get("dependencies")
        .and_then(|d| d.as_table())
        .map(|d| d.keys().cloned().collect())
        .unwrap_or_default()
}

#[test]
fn the_core_depends_on_nalgebra_only() {
    assert_eq!(
        dependencies("crates/trackfuse-core/Cargo.toml"),
        BTreeSet::from(["nalgebra".to_string()])
    );
}

#[test]
fn the_protocols_have_no_io_runtime() {
    let deps = dependencies("crates/trackfuse-protocol/Cargo.toml");
    for io in [
        "tokio",
        "socket2",
        "serialport",
        "tracing",
        "nix",
        "rumqttc",
        "toml",
    ] {
        assert!(!deps.contains(io), "trackfuse-protocol depends on {io}");
    }
    assert!(deps.contains("trackfuse-core"));
}

/// The tool itself: a circle planted in a scratch crate is found.
#[test]
fn a_planted_circle_is_found() {
    let dir = std::env::temp_dir().join(format!("trackfuse-layering-{}", std::process::id()));
    let _ = fs::remove_dir_all(&dir);
    fs::create_dir_all(dir.join("b")).unwrap();
    fs::write(dir.join("lib.rs"), "pub mod a;\npub mod b;\n").unwrap();
    fs::write(dir.join("a.rs"), "use crate::b::c::Thing;\n").unwrap();
    fs::write(dir.join("b/mod.rs"), "pub mod c;\n").unwrap();
    fs::write(
        dir.join("b/c.rs"),
        "pub struct Thing;\nfn f() { super::super::a::g(); }\n#[cfg(test)]\nmod tests {}\n",
    )
    .unwrap();
    let c = circles(&dir);
    fs::remove_dir_all(&dir).unwrap();
    assert_eq!(c.len(), 1, "{c:?}");
    assert!(
        c[0].contains("a (line 1) -> b::c") && c[0].contains("b::c (line 2) -> a"),
        "{c:?}"
    );
}
