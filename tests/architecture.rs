//! `docs/architecture.md` against the tree, so that its picture cannot go
//! stale: its table of crates lists exactly the workspace's members and
//! their dependencies as `cargo metadata` reports them, every process
//! role's library entry it names exists, and no crate's modules import
//! each other in a cycle.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

const ROOT: &str = env!("CARGO_MANIFEST_DIR");

fn doc() -> String {
    std::fs::read_to_string(Path::new(ROOT).join("docs/architecture.md")).unwrap()
}

/// The rows of the markdown table under `heading`: its cells, trimmed,
/// backticks removed, the header and rule skipped.
fn table(doc: &str, heading: &str) -> Vec<Vec<String>> {
    let start = doc
        .find(heading)
        .unwrap_or_else(|| panic!("docs/architecture.md has no '{heading}'"));
    doc[start..]
        .lines()
        .skip_while(|l| !l.starts_with('|'))
        .take_while(|l| l.starts_with('|'))
        .skip(2)
        .map(|l| {
            l.trim_matches('|')
                .split('|')
                .map(|c| c.trim().replace('`', ""))
                .collect()
        })
        .collect()
}

/// Each workspace member's workspace dependencies (normal ones, not dev
/// or build), by `cargo metadata`.
fn members() -> BTreeMap<String, BTreeSet<String>> {
    let out = Command::new(env!("CARGO"))
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(ROOT)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let packages = meta["packages"].as_array().unwrap();
    let names: BTreeSet<String> = packages
        .iter()
        .map(|p| p["name"].as_str().unwrap().to_string())
        .collect();
    packages
        .iter()
        .map(|p| {
            let deps = p["dependencies"]
                .as_array()
                .unwrap()
                .iter()
                .filter(|d| d["kind"].is_null())
                .map(|d| d["name"].as_str().unwrap().to_string())
                .filter(|d| names.contains(d))
                .collect();
            (p["name"].as_str().unwrap().to_string(), deps)
        })
        .collect()
}

#[test]
fn the_crate_table_is_the_workspaces_dependency_graph() {
    let doc = doc();
    let rows = table(&doc, "## Crates");
    let written: BTreeMap<String, BTreeSet<String>> = rows
        .iter()
        .map(|r| {
            let deps = r[2]
                .split(',')
                .map(str::trim)
                .filter(|d| !d.is_empty() && *d != "—")
                .map(String::from)
                .collect();
            (r[0].clone(), deps)
        })
        .collect();
    let actual = members();
    assert_eq!(
        written.keys().collect::<Vec<_>>(),
        actual.keys().collect::<Vec<_>>(),
        "the table's crates are the workspace's members"
    );
    for (name, deps) in &actual {
        assert_eq!(&written[name], deps, "{name}'s dependencies");
    }
    // The coordinator reads jobs through the job crate, not the learner.
    assert!(!actual["coordinator"].contains("learner"));
}

/// The file holding module `path` (`crate::a::b`) of a crate.
fn module_file(krate: &str, path: &[&str]) -> PathBuf {
    let dir = match krate {
        "mqmt" => PathBuf::from(ROOT).join("src"),
        "mqmt_proto" => PathBuf::from(ROOT).join("proto/src"),
        other => PathBuf::from(ROOT).join(other).join("src"),
    };
    let rel = path.join("/");
    let flat = dir.join(format!("{rel}.rs"));
    if flat.exists() {
        flat
    } else {
        dir.join(rel).join("mod.rs")
    }
}

/// Whether module `module` of `krate` defines `pub fn func`, itself or in
/// the submodule it re-exports `func` from (`pub use sub::{func}`).
fn defines(krate: &str, module: &[&str], func: &str) -> bool {
    let text = std::fs::read_to_string(module_file(krate, module)).unwrap_or_default();
    let defined = ["pub fn", "pub async fn"]
        .iter()
        .any(|f| text.contains(&format!("{f} {func}(")) || text.contains(&format!("{f} {func}<")));
    if defined {
        return true;
    }
    reexports(&text).get(func).is_some_and(|sub| {
        let mut path = module.to_vec();
        path.push(sub);
        defines(krate, &path, func)
    })
}

#[test]
fn every_role_the_doc_names_has_its_library_entry() {
    let rows = table(&doc(), "## Process roles");
    assert!(rows.len() >= 5, "{rows:?}");
    for r in rows {
        let entry = &r[2];
        let parts: Vec<&str> = entry.split("::").collect();
        let (krate, module, func) = (parts[0], &parts[1..parts.len() - 1], parts[parts.len() - 1]);
        assert!(
            defines(krate, module, func),
            "{entry}: no pub fn {func} in {}",
            module_file(krate, module).display()
        );
        // The binary's subcommand of the role exists.
        let out = Command::new(env!("CARGO_BIN_EXE_mqmt"))
            .args([r[1].as_str(), "--help"])
            .output()
            .unwrap();
        assert!(out.status.success(), "mqmt {} --help", r[1]);
    }
}

/// A crate's source files (tests modules cut off) by their top-level
/// module: `src/process/feeds.rs` is `process`'s.
fn sources(src: &Path) -> BTreeMap<String, String> {
    let mut by_module: BTreeMap<String, String> = BTreeMap::new();
    let mut stack = vec![src.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let rel = path.strip_prefix(src).unwrap();
            let top = rel
                .components()
                .next()
                .unwrap()
                .as_os_str()
                .to_string_lossy()
                .trim_end_matches(".rs")
                .to_string();
            let text = std::fs::read_to_string(&path).unwrap();
            let code: String = text
                .split("#[cfg(test)]")
                .next()
                .unwrap()
                .lines()
                .filter(|l| !l.trim_start().starts_with("//"))
                .map(|l| format!("{l}\n"))
                .collect();
            by_module.entry(top).or_default().push_str(&code);
        }
    }
    by_module
}

/// The names the crate root re-exports, and the module each comes from
/// (`pub use module::{A, B};`, `pub use module::A;`).
fn reexports(lib: &str) -> BTreeMap<String, String> {
    let mut names = BTreeMap::new();
    let mut rest = lib;
    while let Some(at) = rest.find("pub use ") {
        rest = &rest[at + "pub use ".len()..];
        let stmt = &rest[..rest.find(';').unwrap()];
        let Some((module, items)) = stmt.split_once("::") else {
            continue;
        };
        let items = items.trim_matches(|c| c == '{' || c == '}');
        for item in items.split(',') {
            let name = item.trim().rsplit("::").next().unwrap().trim();
            if !name.is_empty() {
                names.insert(name.to_string(), module.trim().to_string());
            }
        }
    }
    names
}

/// The crate's top-level modules each module uses through `crate::`.
fn module_graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let sources = sources(src);
    let roots: BTreeSet<String> = sources.keys().cloned().collect();
    let lib = sources.get("lib").cloned().unwrap_or_default();
    let names = reexports(&lib);
    let mut graph = BTreeMap::new();
    for (module, code) in &sources {
        if module == "lib" || module == "main" {
            continue;
        }
        let mut uses = BTreeSet::new();
        let mut rest = code.as_str();
        while let Some(at) = rest.find("crate::") {
            rest = &rest[at + "crate::".len()..];
            // `crate::{a, b::C}` or `crate::name`.
            let group = if rest.starts_with('{') {
                &rest[1..rest.find('}').unwrap()]
            } else {
                let end = rest
                    .find(|c: char| !(c.is_alphanumeric() || c == '_'))
                    .unwrap_or(rest.len());
                &rest[..end]
            };
            for item in group.split(',') {
                let first = item.trim().split("::").next().unwrap().trim();
                let target = if roots.contains(first) {
                    Some(first.to_string())
                } else {
                    names.get(first).cloned()
                };
                if let Some(t) = target.filter(|t| t != module) {
                    uses.insert(t);
                }
            }
        }
        graph.insert(module.clone(), uses);
    }
    graph
}

/// A cycle in `graph`, if there is one.
fn cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        n: &str,
        graph: &BTreeMap<String, BTreeSet<String>>,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(at) = path.iter().position(|p| p == n) {
            let mut c = path[at..].to_vec();
            c.push(n.to_string());
            return Some(c);
        }
        if done.contains(n) {
            return None;
        }
        path.push(n.to_string());
        for m in graph.get(n).into_iter().flatten() {
            if let Some(c) = visit(m, graph, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(n.to_string());
        None
    }
    let mut done = BTreeSet::new();
    graph
        .keys()
        .find_map(|n| visit(n, graph, &mut Vec::new(), &mut done))
}

#[test]
fn no_crate_has_an_import_cycle_among_its_modules() {
    let mut crates: Vec<PathBuf> = vec![PathBuf::from(ROOT).join("src")];
    for (name, _) in members() {
        let dir = match name.as_str() {
            "mqmt" => continue,
            "mqmt-proto" => "proto".to_string(),
            n => n.to_string(),
        };
        crates.push(PathBuf::from(ROOT).join(dir).join("src"));
    }
    for src in crates {
        let graph = module_graph(&src);
        assert!(
            cycle(&graph).is_none(),
            "{}: modules import each other in a cycle: {:?}",
            src.display(),
            cycle(&graph)
        );
    }
    // The check sees a cycle where there is one.
    let mut g = BTreeMap::new();
    g.insert("a".to_string(), BTreeSet::from(["b".to_string()]));
    g.insert("b".to_string(), BTreeSet::from(["a".to_string()]));
    assert_eq!(cycle(&g), Some(vec!["a".into(), "b".into(), "a".into()]));
}
