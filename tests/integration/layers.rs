//! The library's modules import one way: each may use only the modules below it in the
//! layer order drawn in ARCHITECTURE.md, so the module graph has no cycles. The order is read
//! from ARCHITECTURE.md itself (the line after `<!-- layers -->`), so the drawing and the
//! code cannot drift apart unnoticed.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// One `crate::` reference: the module it is in, the module it names, and where.
#[derive(Debug, Clone, PartialEq, Eq)]
struct Edge {
    from: String,
    to: String,
    file: PathBuf,
    line: usize,
}

/// Drops `//` comments (doc comments included) and string literals, which may mention paths
/// without importing them.
fn code_only(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars().peekable();
    let mut in_string = false;
    while let Some(c) = chars.next() {
        if in_string {
            match c {
                '\\' => {
                    chars.next();
                }
                '"' => in_string = false,
                _ => {}
            }
            continue;
        }
        match c {
            '"' => in_string = true,
            '/' if chars.peek() == Some(&'/') => break,
            _ => out.push(c),
        }
    }
    out
}

/// The top-level modules a line of code names through `crate::`: `crate::geo::MapPoint` names
/// `geo`, and `use crate::{camera::Pose, geo}` names `camera` and `geo`.
fn referenced_modules(code: &str) -> Vec<String> {
    let mut found = Vec::new();
    let mut rest = code;
    while let Some(at) = rest.find("crate::") {
        // `uavnav_crate::` or `some_crate::` are not this crate.
        let preceded = rest[..at].chars().last().is_some_and(|c| c.is_alphanumeric() || c == '_');
        rest = &rest[at + "crate::".len()..];
        if preceded {
            continue;
        }
        if let Some(group) = rest.strip_prefix('{') {
            // Top-level items of the group: the first identifier after `{` and after each
            // comma at depth zero.
            let mut depth = 0usize;
            let mut expect_item = true;
            let mut ident = String::new();
            for c in group.chars() {
                match c {
                    '{' => {
                        depth += 1;
                        expect_item = false;
                    }
                    '}' if depth == 0 => break,
                    '}' => depth -= 1,
                    ',' if depth == 0 => expect_item = true,
                    c if expect_item && (c.is_alphanumeric() || c == '_') => ident.push(c),
                    _ if expect_item && !ident.is_empty() => {
                        found.push(std::mem::take(&mut ident));
                        expect_item = false;
                    }
                    _ => {}
                }
            }
            if !ident.is_empty() {
                found.push(ident);
            }
        } else {
            let ident: String = rest.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            if !ident.is_empty() {
                found.push(ident);
            }
        }
    }
    found
}

/// The top-level module a source file under `src/` belongs to (`src/geo.rs` -> `geo`,
/// `src/models/saved.rs` -> `models`); `None` for the crate roots.
fn module_of(src: &Path, file: &Path) -> Option<String> {
    let relative = file.strip_prefix(src).ok()?;
    let first = relative.components().next()?.as_os_str().to_string_lossy().into_owned();
    let name = first.strip_suffix(".rs").unwrap_or(&first).to_string();
    (name != "lib" && name != "main").then_some(name)
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    let mut entries: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
    entries.sort();
    for path in entries {
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// Every cross-module `crate::` reference in the library.
fn edges(src: &Path) -> Vec<Edge> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let mut edges = Vec::new();
    for file in files {
        let Some(from) = module_of(src, &file) else { continue };
        let text = std::fs::read_to_string(&file).unwrap();
        // A `use crate::{` group may span lines: join each statement's lines before parsing.
        let mut pending = String::new();
        let mut pending_line = 0;
        for (index, line) in text.lines().enumerate() {
            let code = code_only(line);
            if pending.is_empty() {
                pending_line = index + 1;
            }
            pending.push_str(&code);
            pending.push(' ');
            let open = pending.matches('{').count();
            let close = pending.matches('}').count();
            if pending.contains("crate::{") && open > close {
                continue;
            }
            for to in referenced_modules(&pending) {
                if to != from {
                    edges.push(Edge { from: from.clone(), to, file: file.clone(), line: pending_line });
                }
            }
            pending.clear();
        }
    }
    edges
}

/// The layer order of ARCHITECTURE.md, lowest first.
fn declared_layers(architecture: &str) -> Vec<String> {
    let mut lines = architecture.lines().skip_while(|l| l.trim() != "<!-- layers -->");
    lines.next().expect("ARCHITECTURE.md has a `<!-- layers -->` marker");
    let order = lines.find(|l| !l.trim().is_empty() && !l.trim_start().starts_with("```")).expect("a layer line");
    order.split("->").map(|m| m.trim().trim_matches('`').to_string()).collect()
}

/// The edges that go up (or to a module missing from `layers`).
fn upward(edges: &[Edge], layers: &[String]) -> Vec<String> {
    let rank: BTreeMap<&str, usize> = layers.iter().enumerate().map(|(i, m)| (m.as_str(), i)).collect();
    edges
        .iter()
        .filter_map(|e| match (rank.get(e.from.as_str()), rank.get(e.to.as_str())) {
            (Some(from), Some(to)) if to < from => None,
            (Some(_), Some(_)) => {
                Some(format!("{}:{}: `{}` imports `{}`, which is above it", e.file.display(), e.line, e.from, e.to))
            }
            _ => Some(format!(
                "{}:{}: `{}` -> `{}`: a module missing from ARCHITECTURE.md's layers",
                e.file.display(),
                e.line,
                e.from,
                e.to
            )),
        })
        .collect()
}

/// A cycle in the graph, if there is one (independent of any declared order).
fn find_cycle(edges: &[Edge]) -> Option<Vec<String>> {
    let mut graph: BTreeMap<&str, BTreeSet<&str>> = BTreeMap::new();
    for e in edges {
        graph.entry(&e.from).or_default().insert(&e.to);
    }
    fn visit<'a>(
        node: &'a str,
        graph: &BTreeMap<&'a str, BTreeSet<&'a str>>,
        path: &mut Vec<&'a str>,
        done: &mut BTreeSet<&'a str>,
    ) -> Option<Vec<String>> {
        if let Some(at) = path.iter().position(|n| *n == node) {
            let mut cycle: Vec<String> = path[at..].iter().map(|s| s.to_string()).collect();
            cycle.push(node.to_string());
            return Some(cycle);
        }
        if !done.insert(node) {
            return None;
        }
        path.push(node);
        for next in graph.get(node).into_iter().flatten() {
            if let Some(cycle) = visit(next, graph, path, done) {
                return Some(cycle);
            }
        }
        path.pop();
        None
    }
    let mut done = BTreeSet::new();
    graph.keys().find_map(|start| visit(start, &graph, &mut Vec::new(), &mut done))
}

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

#[test]
fn modules_import_only_the_layers_below_them() {
    let architecture = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let layers = declared_layers(&architecture);
    let edges = edges(&root().join("src"));
    assert!(edges.len() > 50, "the scan found only {} cross-module references", edges.len());
    let violations = upward(&edges, &layers);
    assert!(violations.is_empty(), "imports against ARCHITECTURE.md's layers:\n{}", violations.join("\n"));
    assert_eq!(find_cycle(&edges), None);
}

#[test]
fn every_library_module_has_a_layer() {
    let architecture = std::fs::read_to_string(root().join("ARCHITECTURE.md")).unwrap();
    let layers: BTreeSet<String> = declared_layers(&architecture).into_iter().collect();
    let lib = std::fs::read_to_string(root().join("src/lib.rs")).unwrap();
    let modules: BTreeSet<String> = lib
        .lines()
        .filter_map(|l| l.trim().strip_prefix("pub mod "))
        .map(|m| m.trim_end_matches(';').to_string())
        .collect();
    assert_eq!(modules, layers, "src/lib.rs's modules and ARCHITECTURE.md's layers differ");
}

#[test]
fn the_scan_sees_groups_paths_and_skips_comments_and_strings() {
    assert_eq!(
        referenced_modules("use crate::{camera::{Camera, Pose}, geo::MapPoint, seeding};"),
        ["camera", "geo", "seeding"]
    );
    assert_eq!(referenced_modules("let x = crate::sim::flight::wrap_deg(a) + crate::geo::f();"), ["sim", "geo"]);
    assert_eq!(referenced_modules("use other_crate::geo;"), Vec::<String>::new());
    assert_eq!(code_only("let a = 1; // see crate::sim"), "let a = 1; ");
    assert_eq!(code_only(r#"let s = "crate::sim \" crate::x"; crate::geo"#), "let s = ; crate::geo");
}

#[test]
fn an_upward_import_and_a_cycle_are_caught() {
    let layers: Vec<String> = ["geo", "camera", "sim"].map(String::from).to_vec();
    let edge = |from: &str, to: &str| Edge { from: from.into(), to: to.into(), file: "x.rs".into(), line: 1 };
    let fine = [edge("camera", "geo"), edge("sim", "camera")];
    assert!(upward(&fine, &layers).is_empty());
    assert_eq!(find_cycle(&fine), None);
    let bad = [edge("camera", "geo"), edge("geo", "sim"), edge("sim", "camera")];
    assert_eq!(upward(&bad, &layers).len(), 1);
    assert_eq!(find_cycle(&bad).map(|c| c.len()), Some(4));
}
