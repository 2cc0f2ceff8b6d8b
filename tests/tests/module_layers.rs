//! The layering of the source tree: within every crate of the workspace no module uses a
//! module that uses it back (directly or through others), and the contract crate
//! (`se3-core`) depends on iceoryx2, nalgebra, serde and libc only.
//!
//! A module "uses" another when its non-test code names it by a `crate::` or `super::`
//! path, or declares it as a child (`mod x;`). Test modules (`#[cfg(test)] mod tests`)
//! are left out (they may reach anywhere in their crate), and so is the crate root: it
//! declares every top-level module and re-exports a few names (`se3_core::RigidBodyState`).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const CRATES: [&str; 8] = [
    "core",
    "node",
    "controller",
    "plant",
    "estimator",
    "tools",
    "tests",
    "mavlink",
];

fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ sits in the workspace")
        .to_path_buf()
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.flatten() {
        let p = e.path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// `a/b/mod.rs` and `a/b.rs` are module `a::b`; `lib.rs`, `main.rs` and binaries the root.
fn module_path(src: &Path, file: &Path) -> Vec<String> {
    let rel = file.strip_prefix(src).expect("under src");
    let mut parts: Vec<String> = rel
        .iter()
        .map(|s| s.to_string_lossy().trim_end_matches(".rs").to_string())
        .collect();
    if parts.first().is_some_and(|p| p == "bin") || parts == ["lib"] || parts == ["main"] {
        return Vec::new();
    }
    if parts.last().is_some_and(|p| p == "mod") {
        parts.pop();
    }
    parts
}

/// The text of a file without its test module and without comments.
fn code_of(text: &str) -> String {
    let text = match text.find("#[cfg(test)]\nmod tests") {
        Some(i) => &text[..i],
        None => text,
    };
    text.lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The identifier path that follows `prefix` at each of its occurrences (`crate::a::b::C` → `[a, b, C]`).
fn paths_after<'a>(code: &'a str, prefix: &'a str) -> impl Iterator<Item = Vec<&'a str>> + 'a {
    code.match_indices(prefix).filter_map(move |(i, _)| {
        let before = code[..i].chars().next_back();
        if before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':') {
            return None;
        }
        let rest = &code[i + prefix.len()..];
        let end = rest
            .find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':'))
            .unwrap_or(rest.len());
        let segs: Vec<&str> = rest[..end].split("::").filter(|s| !s.is_empty()).collect();
        (!segs.is_empty()).then_some(segs)
    })
}

/// The longest prefix of `segs` (after `base`) that is a module of the crate.
fn resolve(modules: &BTreeSet<Vec<String>>, base: &[String], segs: &[&str]) -> Option<Vec<String>> {
    (1..=segs.len()).rev().find_map(|k| {
        let mut m = base.to_vec();
        m.extend(segs[..k].iter().map(|s| s.to_string()));
        modules.contains(&m).then_some(m)
    })
}

/// Module → modules it uses, for one crate.
fn edges_of(crate_dir: &Path) -> BTreeMap<Vec<String>, BTreeSet<Vec<String>>> {
    let src = crate_dir.join("src");
    let mut files = Vec::new();
    rust_files(&src, &mut files);
    let modules: BTreeSet<Vec<String>> = files.iter().map(|f| module_path(&src, f)).collect();
    let mut edges: BTreeMap<Vec<String>, BTreeSet<Vec<String>>> = BTreeMap::new();
    for f in &files {
        let me = module_path(&src, f);
        let code = code_of(&std::fs::read_to_string(f).expect("readable source"));
        let mut used = BTreeSet::new();
        for segs in paths_after(&code, "crate::") {
            if let Some(m) = resolve(&modules, &[], &segs) {
                used.insert(m);
            }
        }
        if let Some((_, parent)) = me.split_last() {
            for segs in paths_after(&code, "super::") {
                if segs[0] == "super" {
                    continue;
                }
                let m = resolve(&modules, parent, &segs).unwrap_or_else(|| parent.to_vec());
                used.insert(m);
            }
        }
        for line in code.lines() {
            let l = line.trim_start();
            let l = l
                .strip_prefix("pub ")
                .or_else(|| l.strip_prefix("pub(crate) "))
                .unwrap_or(l);
            if let Some(name) = l.strip_prefix("mod ").and_then(|r| r.strip_suffix(';')) {
                let mut child = me.clone();
                child.push(name.trim().to_string());
                used.insert(child);
            }
        }
        used.remove(&me);
        edges.insert(me, used);
    }
    edges
}

/// Every module that reaches back to one it uses: a cycle, as a path.
fn find_cycle(edges: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>) -> Option<Vec<Vec<String>>> {
    fn visit(
        m: &Vec<String>,
        edges: &BTreeMap<Vec<String>, BTreeSet<Vec<String>>>,
        state: &mut BTreeMap<Vec<String>, u8>,
        stack: &mut Vec<Vec<String>>,
    ) -> Option<Vec<Vec<String>>> {
        state.insert(m.clone(), 1);
        stack.push(m.clone());
        for n in edges.get(m).into_iter().flatten() {
            match state.get(n) {
                Some(1) => {
                    let start = stack.iter().position(|s| s == n).unwrap_or(0);
                    let mut cycle = stack[start..].to_vec();
                    cycle.push(n.clone());
                    return Some(cycle);
                }
                Some(_) => {}
                None => {
                    if let Some(c) = visit(n, edges, state, stack) {
                        return Some(c);
                    }
                }
            }
        }
        stack.pop();
        state.insert(m.clone(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for m in edges.keys() {
        if !state.contains_key(m)
            && let Some(c) = visit(m, edges, &mut state, &mut Vec::new())
        {
            return Some(c);
        }
    }
    None
}

fn show(m: &[String]) -> String {
    if m.is_empty() {
        "(crate root)".to_string()
    } else {
        m.join("::")
    }
}

#[test]
fn no_module_uses_a_module_that_uses_it_back() {
    let root = workspace_root();
    let mut modules = 0;
    for c in CRATES {
        let edges = edges_of(&root.join(c));
        assert!(edges.len() > 1, "{c}: no modules found");
        modules += edges.len();
        if let Some(cycle) = find_cycle(&edges) {
            let path: Vec<String> = cycle.iter().map(|m| show(m)).collect();
            panic!(
                "{c}: modules use each other in a cycle: {}",
                path.join(" -> ")
            );
        }
    }
    assert!(modules > 60, "only {modules} modules scanned");
}

#[test]
fn the_cycle_check_finds_a_cycle_when_there_is_one() {
    let m = |s: &str| vec![s.to_string()];
    let mut edges = BTreeMap::new();
    edges.insert(m("a"), BTreeSet::from([m("b")]));
    edges.insert(m("b"), BTreeSet::from([m("c")]));
    edges.insert(m("c"), BTreeSet::from([m("a")]));
    let cycle = find_cycle(&edges).expect("a -> b -> c -> a");
    assert_eq!(cycle.first(), cycle.last());
    edges.insert(m("c"), BTreeSet::new());
    assert!(find_cycle(&edges).is_none());
}

#[test]
fn the_contract_crate_depends_on_iceoryx2_nalgebra_serde_and_libc_only() {
    let manifest =
        std::fs::read_to_string(workspace_root().join("core/Cargo.toml")).expect("core/Cargo.toml");
    let table: toml::Table = toml::from_str(&manifest).expect("valid TOML");
    let deps: BTreeSet<&str> = table
        .get("dependencies")
        .and_then(|d| d.as_table())
        .expect("[dependencies]")
        .keys()
        .map(String::as_str)
        .collect();
    assert_eq!(
        deps,
        BTreeSet::from(["iceoryx2", "libc", "nalgebra", "serde"]),
        "se3-core is the contract alone; the runtime's dependencies belong to se3-node"
    );
}
