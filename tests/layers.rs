//! The crate's layers, kept: every `crate::` and `super::` path in the library's code (test
//! modules aside) goes to a lower layer or within its own module, and no two files import
//! each other, however indirectly. A module's `mod.rs` owning its children (declaring and
//! re-exporting them) is not an import.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The top-level modules, lowest first: each may use only those before it.
const LAYERS: &[&str] = &[
    "error",
    "rng",
    "stats",
    "fsutil",
    "profile",
    "allocator",
    "backend",
    "plot",
    "data",
    "sim",
    "ops",
    "model",
    "eval",
    "learn",
    "ros",
    "inspect",
    "localize",
    "experiment",
    "deploy",
    "bench",
    "cli",
];

/// Every `.rs` file under `dir`.
fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// `src/a/b.rs` and `src/a/b/mod.rs` → `a::b`.
fn module_of(src: &Path, file: &Path) -> String {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Vec<String> = rel
        .iter()
        .map(|p| p.to_string_lossy().into_owned())
        .collect();
    if parts.last().is_some_and(|p| p == "mod") {
        parts.pop();
    }
    parts.join("::")
}

/// The paths a file's code names, as module paths from the crate root: `crate::a::b`, and
/// `super::x` resolved against the file's module; braced groups expanded one level. Lines
/// from the first `#[cfg(test)]` on (test modules come last in every file) and comments are
/// left out.
fn paths(module: &str, text: &str) -> Vec<Vec<String>> {
    // `super` is the module's parent, from `a/b.rs` and from `a/b/mod.rs` alike.
    let mut parent: Vec<String> = module.split("::").map(String::from).collect();
    parent.pop();
    let mut out = vec![];
    for line in text.lines() {
        let line = line.trim();
        if line.starts_with("#[cfg(test)]") {
            break;
        }
        if line.starts_with("//") {
            continue;
        }
        for (prefix, base) in [("crate::", vec![]), ("super::", parent.clone())] {
            let mut rest = line;
            while let Some(at) = rest.find(prefix) {
                // Only whole path starts: not the tail of another identifier.
                let before = rest[..at].chars().last();
                rest = &rest[at + prefix.len()..];
                if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
                    continue;
                }
                let head: String = rest
                    .chars()
                    .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
                    .collect();
                let segments: Vec<String> = head
                    .split("::")
                    .filter(|s| !s.is_empty())
                    .map(String::from)
                    .collect();
                let mut path = base.clone();
                path.extend(segments);
                let after = &rest[head.len()..];
                if (head.is_empty() || head.ends_with("::")) && after.starts_with('{') {
                    let group: String = after[1..].chars().take_while(|&c| c != '}').collect();
                    for item in group.split(',') {
                        let first = item.trim().split("::").next().unwrap_or("").trim();
                        if !first.is_empty() && first != "self" {
                            let mut p = path.clone();
                            p.push(first.to_string());
                            out.push(p);
                        }
                    }
                }
                out.push(path);
            }
        }
    }
    out
}

struct Crate {
    modules: BTreeSet<String>,
    /// Module → the modules its code imports (the longest module prefix of each path).
    imports: BTreeMap<String, BTreeSet<String>>,
}

fn read_crate() -> Crate {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = vec![];
    sources(&src, &mut files);
    let modules: BTreeSet<String> = files.iter().map(|f| module_of(&src, f)).collect();
    let mut imports = BTreeMap::new();
    for file in &files {
        let module = module_of(&src, file);
        if module == "main" || module == "lib" {
            continue;
        }
        let text = std::fs::read_to_string(file).unwrap();
        let mut targets = BTreeSet::new();
        for path in paths(&module, &text) {
            let resolved = (1..=path.len())
                .rev()
                .map(|n| path[..n].join("::"))
                .find(|p| modules.contains(p));
            if let Some(target) = resolved {
                let owned = target.starts_with(&format!("{module}::"));
                if target != module && !owned {
                    targets.insert(target);
                }
            }
        }
        imports.insert(module, targets);
    }
    Crate { modules, imports }
}

fn layer(module: &str) -> usize {
    let top = module.split("::").next().unwrap();
    LAYERS
        .iter()
        .position(|l| *l == top)
        .unwrap_or_else(|| panic!("`{top}` is in no layer: add it to LAYERS"))
}

#[test]
fn every_import_runs_down_the_layers() {
    let c = read_crate();
    let mut upward = vec![];
    for (module, targets) in &c.imports {
        for t in targets {
            let (a, b) = (layer(module), layer(t));
            if b > a {
                upward.push(format!("{module} → {t}"));
            }
        }
    }
    assert!(
        c.modules.len() > 50,
        "only {} modules read",
        c.modules.len()
    );
    assert!(
        upward.is_empty(),
        "imports up the layers:\n{}",
        upward.join("\n")
    );
}

#[test]
fn no_two_files_import_each_other() {
    let c = read_crate();
    // Depth-first search for a back edge; the first cycle found is reported whole.
    fn visit(
        m: &str,
        c: &Crate,
        state: &mut BTreeMap<String, u8>,
        stack: &mut Vec<String>,
    ) -> Option<Vec<String>> {
        state.insert(m.to_string(), 1);
        stack.push(m.to_string());
        for t in c.imports.get(m).into_iter().flatten() {
            match state.get(t.as_str()).copied().unwrap_or(0) {
                1 => {
                    let from = stack.iter().position(|s| s == t).unwrap();
                    let mut cycle = stack[from..].to_vec();
                    cycle.push(t.clone());
                    return Some(cycle);
                }
                0 => {
                    if let Some(cycle) = visit(t, c, state, stack) {
                        return Some(cycle);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(m.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for m in c.imports.keys() {
        if !state.contains_key(m.as_str()) {
            if let Some(cycle) = visit(m, &c, &mut state, &mut vec![]) {
                panic!("import circle: {}", cycle.join(" → "));
            }
        }
    }
}

#[test]
fn the_reading_sees_imports_of_every_form() {
    let text = "use super::{a, b::c};\nuse crate::x::{self, y};\nlet v = crate::z::w::f();\n// crate::not::this\n#[cfg(test)]\nuse crate::tests_only;";
    let got: Vec<String> = paths("m::n", text)
        .into_iter()
        .map(|p| p.join("::"))
        .collect();
    for want in ["m::a", "m::b", "x::y", "z::w::f", "x"] {
        assert!(got.iter().any(|g| g == want), "{want}: {got:?}");
    }
    assert!(
        !got.iter()
            .any(|g| g.contains("not") || g.contains("tests_only")),
        "{got:?}"
    );
}
