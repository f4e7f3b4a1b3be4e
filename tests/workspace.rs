//! The workspace's own hygiene: every dependency a crate declares is used by that crate's
//! code, so that a dependency left behind by a refactor fails here instead of compiling on
//! every build.

use std::path::{Path, PathBuf};

/// Dependencies declared for what they switch on, not for names the code uses.
const FOR_FEATURES_ONLY: &[(&str, &str, &str)] = &[(
    "usg-policy",
    "burn-flex",
    "turns on burn-flex's SIMD kernels and rayon (burn's own flex feature leaves them off)",
)];

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The names under `[dependencies]` and `[dev-dependencies]` of a Cargo.toml.
fn declared(manifest: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut inside = false;
    for line in manifest.lines().map(str::trim) {
        if line.starts_with('[') {
            inside = line == "[dependencies]" || line == "[dev-dependencies]";
            continue;
        }
        if !inside || line.is_empty() || line.starts_with('#') {
            continue;
        }
        if let Some(name) = line.split(['=', '.', ' ']).next()
            && !name.is_empty()
        {
            out.push(name.to_string());
        }
    }
    out
}

/// Every `.rs` file under `dir`, recursively.
fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// Whether `text` names the crate `ident` as code does: a path `ident::`, a `use ident`,
/// or `extern crate ident`.
fn names(text: &str, ident: &str) -> bool {
    let bytes = text.as_bytes();
    text.match_indices(ident).any(|(at, _)| {
        let before = at.checked_sub(1).map(|i| bytes[i]);
        let after = &text[at + ident.len()..];
        let starts_word = before.is_none_or(|b| !(b.is_ascii_alphanumeric() || b == b'_'));
        starts_word
            && (after.starts_with("::")
                || text[..at].ends_with("use ")
                || text[..at].ends_with("extern crate "))
    })
}

#[test]
fn every_declared_dependency_is_used() {
    let root = root();
    let workspace = std::fs::read_to_string(root.join("Cargo.toml")).unwrap();
    let members: Vec<String> = workspace
        .lines()
        .find(|l| l.trim_start().starts_with("members"))
        .expect("the workspace lists its members")
        .split('"')
        .skip(1)
        .step_by(2)
        .map(String::from)
        .collect();
    assert!(members.len() >= 7, "members: {members:?}");
    let mut unused = Vec::new();
    for m in &members {
        let dir = root.join(m);
        let manifest = std::fs::read_to_string(dir.join("Cargo.toml")).unwrap();
        let package = manifest
            .lines()
            .find_map(|l| l.strip_prefix("name = \""))
            .and_then(|l| l.strip_suffix('"'))
            .expect("a package name")
            .to_string();
        let mut files = Vec::new();
        for sub in ["src", "tests", "benches", "examples"] {
            sources(&dir.join(sub), &mut files);
        }
        // The usg package's integration tests live in the top-level tests/ folder.
        for l in manifest.lines().filter_map(|l| l.strip_prefix("path = \"")) {
            if let Some(p) = l.strip_suffix('"') {
                files.push(dir.join(p));
            }
        }
        let text: String = files
            .iter()
            .filter_map(|f| std::fs::read_to_string(f).ok())
            .collect::<Vec<_>>()
            .join("\n");
        for dep in declared(&manifest) {
            let excused = FOR_FEATURES_ONLY
                .iter()
                .any(|(p, d, _)| *p == package && *d == dep);
            if !excused && !names(&text, &dep.replace('-', "_")) {
                unused.push(format!("{package}: {dep}"));
            }
        }
    }
    assert!(
        unused.is_empty(),
        "dependencies declared but never named in their crate's code: {unused:?}"
    );
}

#[test]
fn the_check_sees_a_path_a_use_and_nothing_else() {
    assert!(names("let x = tokio::spawn(f);", "tokio"));
    assert!(names("use serde_json;", "serde_json"));
    assert!(!names("let my_tokio::x = 1; // not_tokio::", "tokio"));
    assert!(!names("// tokio is not used here", "tokio"));
    let m = "[package]\nname = \"x\"\n[dependencies]\nserde.workspace = true\nlibc = \"0.2\"\n\
             # a comment\n[dev-dependencies]\ntoml = { version = \"0.8\" }\n[features]\nndarray = []\n";
    assert_eq!(declared(m), ["serde", "libc", "toml"]);
}
