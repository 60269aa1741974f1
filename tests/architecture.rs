//! The structure `docs/architecture.md` describes, as tests: which crate may link which, no
//! import cycle between the files of a crate, and no long function in the actor, the learner
//! and `train` without a reason written beside it. They read the sources, not a build.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The crates of the workspace (by folder) and the LatentDrive crates each depends on.
fn crate_graph() -> BTreeMap<String, BTreeSet<String>> {
    let workspace: toml::Table =
        toml::from_str(&std::fs::read_to_string(root().join("Cargo.toml")).unwrap()).unwrap();
    let members = workspace["workspace"]["members"].as_array().unwrap();
    let mut graph = BTreeMap::new();
    for member in members.iter().map(|m| m.as_str().unwrap()).chain(["."]) {
        let manifest: toml::Table = toml::from_str(
            &std::fs::read_to_string(root().join(member).join("Cargo.toml")).unwrap(),
        )
        .unwrap();
        let name = if member == "." { "latentdrive" } else { member };
        let deps = manifest
            .get("dependencies")
            .and_then(|d| d.as_table())
            .map(|d| {
                d.keys()
                    .filter_map(|k| k.strip_prefix("latentdrive-"))
                    .map(str::to_string)
                    .collect()
            })
            .unwrap_or_default();
        graph.insert(name.to_string(), deps);
    }
    graph
}

/// Every crate `name` links, directly or through others.
fn closure(graph: &BTreeMap<String, BTreeSet<String>>, name: &str) -> BTreeSet<String> {
    let mut seen = BTreeSet::new();
    let mut todo = vec![name.to_string()];
    while let Some(n) = todo.pop() {
        for d in &graph[&n] {
            if seen.insert(d.clone()) {
                todo.push(d.clone());
            }
        }
    }
    seen
}

#[test]
fn role_crates_meet_only_in_shared_crates() {
    let graph = crate_graph();
    let links = |c: &str| closure(&graph, c).into_iter().collect::<Vec<_>>();
    // What `cargo tree -p latentdrive-<crate>` shows of LatentDrive's own crates.
    assert_eq!(links("common"), Vec::<String>::new());
    assert_eq!(links("dataset"), ["common"]);
    assert_eq!(links("sim"), ["common"]);
    assert_eq!(links("perception"), ["common", "dataset", "sim"]);
    assert_eq!(links("policy"), ["common"]);
    assert_eq!(links("replay"), ["common"]);
    assert_eq!(links("learner"), ["common", "policy"]);
    assert_eq!(
        links("actor"),
        ["common", "dataset", "perception", "policy", "sim"]
    );
    // The fuzzer reaches the decoders without the simulator, the network or burn.
    assert_eq!(links("fuzz"), ["common", "dataset", "replay"]);
    // The Python package's native module: the simulator, the encoder and the policy network
    // (the reference for its PyTorch loader), no role.
    assert_eq!(
        links("python"),
        ["common", "dataset", "perception", "policy", "sim"]
    );
    // The binary wires them all.
    assert_eq!(
        links("latentdrive"),
        [
            "actor",
            "common",
            "dataset",
            "learner",
            "perception",
            "policy",
            "replay",
            "sim"
        ]
    );
}

/// The `.rs` files under `dir`, recursively.
fn rust_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap().flatten() {
        let path = entry.path();
        if path.is_dir() {
            out.extend(rust_files(&path));
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
    out.sort();
    out
}

/// A file's code before its unit tests.
fn code(path: &Path) -> String {
    let text = std::fs::read_to_string(path).unwrap();
    match text.find("#[cfg(test)]") {
        Some(at) => text[..at].to_string(),
        None => text,
    }
}

/// A file's code without its comment lines (doc links name modules without importing them).
fn code_without_comments(path: &Path) -> String {
    code(path)
        .lines()
        .filter(|l| !l.trim_start().starts_with("//"))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The crate's modules (one per file of `src/`, lib.rs and main.rs aside) and the modules each
/// names through `crate::` (a `use` or a path; macros, `crate::name!`, are not modules).
fn module_graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let files = rust_files(src);
    let module = |p: &Path| p.file_stem().unwrap().to_string_lossy().into_owned();
    let names: BTreeSet<String> = files
        .iter()
        .map(|p| module(p))
        .filter(|m| m != "lib" && m != "main" && m != "mod")
        .collect();
    let mut graph = BTreeMap::new();
    for file in &files {
        let from = module(file);
        if !names.contains(&from) {
            continue;
        }
        let text = code_without_comments(file);
        let mut to = BTreeSet::new();
        let mut rest = text.as_str();
        while let Some(at) = rest.find("crate::") {
            rest = &rest[at + "crate::".len()..];
            let ident: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            let is_macro = rest[ident.len()..].starts_with('!');
            // `use crate::{a, b}` names several.
            if ident.is_empty() && rest.starts_with('{') {
                let group = &rest[1..rest.find('}').unwrap_or(1)];
                to.extend(
                    group
                        .split(',')
                        .map(|s| s.trim().split("::").next().unwrap_or("").to_string()),
                );
            } else if !is_macro {
                to.insert(ident);
            }
        }
        to.retain(|m| names.contains(m) && *m != from);
        graph.insert(from, to);
    }
    graph
}

/// A cycle in `graph`, if it has one, as the modules along it.
fn find_cycle(graph: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        graph: &BTreeMap<String, BTreeSet<String>>,
        node: &str,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(at) = path.iter().position(|n| n == node) {
            let mut cycle = path[at..].to_vec();
            cycle.push(node.to_string());
            return Some(cycle);
        }
        if done.contains(node) {
            return None;
        }
        path.push(node.to_string());
        for next in graph.get(node).into_iter().flatten() {
            if let Some(c) = visit(graph, next, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(node.to_string());
        None
    }
    let mut done = BTreeSet::new();
    graph
        .keys()
        .find_map(|n| visit(graph, n, &mut Vec::new(), &mut done))
}

#[test]
fn no_file_imports_a_file_that_imports_it_back() {
    for dir in [
        "src",
        "common/src",
        "sim/src",
        "perception/src",
        "policy/src",
        "replay/src",
        "learner/src",
        "actor/src",
    ] {
        let graph = module_graph(&root().join(dir));
        assert!(!graph.is_empty(), "{dir}: no modules found");
        if let Some(cycle) = find_cycle(&graph) {
            panic!("{dir}: import cycle {}", cycle.join(" → "));
        }
    }
    // The ones this structure was made to break.
    let replay = module_graph(&root().join("replay/src"));
    assert!(
        !replay["table"].contains("persist"),
        "the table knows no files"
    );
    let bin = module_graph(&root().join("src"));
    assert!(!bin["experiment"].contains("commands"));
    assert!(bin["experiment"].contains("evaluate") && bin["commands"].contains("evaluate"));
}

#[test]
fn the_cycle_finder_finds_cycles() {
    let graph = |edges: &[(&str, &str)]| {
        let mut g: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (a, b) in edges {
            g.entry(a.to_string()).or_default().insert(b.to_string());
            g.entry(b.to_string()).or_default();
        }
        g
    };
    assert_eq!(find_cycle(&graph(&[("a", "b"), ("b", "c")])), None);
    assert_eq!(
        find_cycle(&graph(&[("a", "b"), ("b", "c"), ("c", "a")])),
        Some(vec!["a".into(), "b".into(), "c".into(), "a".into()])
    );
}

/// The functions of a file's code longer than `max` lines (signature to closing brace), unless
/// the comment lines right above say why (`// Long because …` or `/// Long because …`).
fn long_functions(path: &Path, max: usize) -> Vec<String> {
    let text = code(path);
    let lines: Vec<&str> = text.lines().collect();
    let mut out = Vec::new();
    for (i, line) in lines.iter().enumerate() {
        let trimmed = line.trim_start();
        let indent = &line[..line.len() - trimmed.len()];
        let is_fn = ["fn ", "pub fn ", "pub(crate) fn "]
            .iter()
            .any(|p| trimmed.starts_with(p));
        if !is_fn || trimmed.ends_with(';') {
            continue;
        }
        let close = format!("{indent}}}");
        let Some(end) = (i + 1..lines.len()).find(|&j| lines[j] == close) else {
            continue;
        };
        let reason = lines[..i]
            .iter()
            .rev()
            .take_while(|l| l.trim_start().starts_with("//") || l.trim_start().starts_with("#["))
            .any(|l| l.contains("Long because"));
        if end - i + 1 > max && !reason {
            out.push(format!(
                "{}:{} {} ({} lines)",
                path.display(),
                i + 1,
                trimmed,
                end - i + 1
            ));
        }
    }
    out
}

#[test]
fn the_actor_the_learner_and_train_have_no_long_functions() {
    let mut files = rust_files(&root().join("actor/src"));
    files.extend(rust_files(&root().join("learner/src")));
    files.push(root().join("src/train.rs"));
    files.push(root().join("src/roles.rs"));
    let long: Vec<String> = files.iter().flat_map(|f| long_functions(f, 80)).collect();
    assert!(
        long.is_empty(),
        "functions over 80 lines:\n{}",
        long.join("\n")
    );
}
