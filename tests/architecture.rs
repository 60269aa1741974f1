//! The structure `docs/architecture.md` describes, as tests: which crate may link which (as
//! the page's table says), no import cycle between the modules of a crate, and no long
//! function in any crate without a reason written beside it. They read the sources, not a
//! build.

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
    // docs/architecture.md's table says the same, row by row.
    let page = std::fs::read_to_string(root().join("docs/architecture.md")).unwrap();
    let mut rows = 0;
    for line in page.lines() {
        let cells: Vec<&str> = line.split('|').map(str::trim).collect();
        // `| `crate` | what | links |`: the first cell names a crate in backquotes.
        let (Some(name), Some(linked)) = (cells.get(1), cells.get(cells.len().saturating_sub(2)))
        else {
            continue;
        };
        let Some(name) = name.strip_prefix('`').and_then(|n| n.split('`').next()) else {
            continue;
        };
        if cells.len() != 5 || !graph.contains_key(name) || linked.starts_with("all but") {
            continue;
        }
        let mut said: Vec<String> = match *linked {
            "—" => vec![],
            l => l.split(',').map(|c| c.trim().to_string()).collect(),
        };
        said.sort();
        assert_eq!(said, links(name), "docs/architecture.md's row of `{name}`");
        rows += 1;
    }
    assert_eq!(rows, 10, "a row for every crate but the binary");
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

/// The crate's top-level modules (a file of `src/`, or a folder of them with its `mod.rs`, as
/// one; lib.rs and main.rs aside) and the modules each names through `crate::` (a `use` or a
/// path; macros, `crate::name!`, are not modules).
fn module_graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let files = rust_files(src);
    let module = |p: &Path| {
        let first = p.strip_prefix(src).unwrap().components().next().unwrap();
        let first = Path::new(first.as_os_str());
        first.file_stem().unwrap().to_string_lossy().into_owned()
    };
    let names: BTreeSet<String> = files
        .iter()
        .map(|p| module(p))
        .filter(|m| m != "lib" && m != "main")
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
        graph.entry(from).or_insert_with(BTreeSet::new).extend(to);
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

/// `text` with every comment, string and character literal blanked (spaces; line breaks
/// kept), so that the braces, `fn`s and `;`s left are code's. Lifetimes (`'a`) stay.
fn blank_literals_and_comments(text: &str) -> String {
    let c: Vec<char> = text.chars().collect();
    let mut out = String::with_capacity(text.len());
    let blank = |out: &mut String, from: &[char]| {
        out.extend(from.iter().map(|&ch| if ch == '\n' { '\n' } else { ' ' }))
    };
    let mut i = 0;
    while i < c.len() {
        let rest = &c[i..];
        let next = rest.get(1).copied();
        // The end (exclusive) of the literal or comment starting at `i`, if one does.
        let end = match rest[0] {
            '/' if next == Some('/') => {
                Some(i + rest.iter().position(|&x| x == '\n').unwrap_or(rest.len()))
            }
            '/' if next == Some('*') => {
                let (mut depth, mut j) = (0usize, i);
                loop {
                    if j + 1 >= c.len() {
                        break Some(c.len());
                    }
                    if c[j] == '/' && c[j + 1] == '*' {
                        depth += 1;
                        j += 2;
                    } else if c[j] == '*' && c[j + 1] == '/' {
                        depth -= 1;
                        j += 2;
                        if depth == 0 {
                            break Some(j);
                        }
                    } else {
                        j += 1;
                    }
                }
            }
            // r"…", r#"…"#, br"…" (and not an identifier ending in r or b).
            'r' | 'b' if i == 0 || !(c[i - 1].is_alphanumeric() || c[i - 1] == '_') => {
                let mut j = i + 1;
                if rest[0] == 'b' && c.get(j) == Some(&'r') {
                    j += 1;
                }
                let hashes = c[j..].iter().take_while(|&&x| x == '#').count();
                if c.get(j + hashes) == Some(&'"')
                    && (hashes > 0 || j > i + usize::from(rest[0] == 'b'))
                {
                    // Raw: no escapes, ends at `"` and as many `#`.
                    let mut k = j + hashes + 1;
                    while k < c.len()
                        && !(c[k] == '"'
                            && c[k + 1..]
                                .iter()
                                .take(hashes)
                                .filter(|&&x| x == '#')
                                .count()
                                == hashes)
                    {
                        k += 1;
                    }
                    Some((k + 1 + hashes).min(c.len()))
                } else if rest[0] == 'b' && next == Some('"') {
                    Some(quoted_end(&c, i + 1, '"'))
                } else if rest[0] == 'b' && next == Some('\'') {
                    Some(quoted_end(&c, i + 1, '\''))
                } else {
                    None
                }
            }
            '"' => Some(quoted_end(&c, i, '"')),
            // A character literal ('x', '\n', '\''), not a lifetime ('a).
            '\'' if next == Some('\\') || rest.get(2) == Some(&'\'') => {
                Some(quoted_end(&c, i, '\''))
            }
            _ => None,
        };
        match end {
            Some(end) => {
                blank(&mut out, &c[i..end]);
                i = end;
            }
            None => {
                out.push(c[i]);
                i += 1;
            }
        }
    }
    out
}

/// The end (exclusive) of the literal opened by `quote` at `open`, escapes skipped.
fn quoted_end(c: &[char], open: usize, quote: char) -> usize {
    let mut j = open + 1;
    while j < c.len() {
        match c[j] {
            '\\' => j += 2,
            x if x == quote => return j + 1,
            _ => j += 1,
        }
    }
    c.len()
}

/// Whether a (blanked) line starts a function: any visibility (`pub`, `pub(crate)`,
/// `pub(super)`, `pub(in …)`) and qualifiers (`const`, `async`, `unsafe`, `extern "…"`,
/// `default`) in front of `fn name`.
fn starts_fn(line: &str) -> bool {
    let mut rest = line.trim_start();
    loop {
        if let Some(r) = rest.strip_prefix("pub(") {
            match r.find(')') {
                Some(close) => rest = r[close + 1..].trim_start(),
                None => return false,
            }
            continue;
        }
        let word: String = rest
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_')
            .collect();
        match word.as_str() {
            "pub" | "const" | "async" | "unsafe" | "default" | "extern" => {
                rest = rest[word.len()..].trim_start();
                // `extern "C"`: the ABI's string is blanked.
            }
            "fn" => {
                let after = &rest[2..];
                return after.starts_with(char::is_whitespace)
                    && after
                        .trim_start()
                        .starts_with(|c: char| c.is_alphabetic() || c == '_');
            }
            _ => return false,
        }
    }
}

/// The functions of `text` longer than `max` lines (signature to closing brace, found by
/// matching braces outside comments and literals): (line, signature line, length), unless the
/// comment lines right above say why (`// Long because …` or `/// Long because …`).
fn long_functions_in(text: &str, max: usize) -> Vec<(usize, String, usize)> {
    let lines: Vec<&str> = text.lines().collect();
    let code = blank_literals_and_comments(text);
    let code_lines: Vec<&str> = code.lines().collect();
    // Where each line starts in `code` (the blanked text keeps every character's place).
    let mut starts = Vec::with_capacity(code_lines.len());
    let mut at = 0;
    for l in code.split('\n') {
        starts.push(at);
        at += l.len() + 1;
    }
    let line_of = |offset: usize| starts.partition_point(|&s| s <= offset) - 1;
    let bytes = code.as_bytes();
    let mut out = Vec::new();
    for (i, line) in code_lines.iter().enumerate() {
        if !starts_fn(line) {
            continue;
        }
        // The body's opening brace, outside the parameters' parentheses and brackets; a `;`
        // first is a declaration without a body.
        let (mut depth, mut j, mut open) = (0i32, starts[i], None);
        while j < bytes.len() {
            match bytes[j] {
                b'(' | b'[' => depth += 1,
                b')' | b']' => depth -= 1,
                b';' if depth == 0 => break,
                b'{' if depth == 0 => {
                    open = Some(j);
                    break;
                }
                _ => {}
            }
            j += 1;
        }
        let Some(open) = open else { continue };
        let mut braces = 0i32;
        let Some(close) = (open..bytes.len()).find(|&k| {
            match bytes[k] {
                b'{' => braces += 1,
                b'}' => braces -= 1,
                _ => {}
            }
            braces == 0
        }) else {
            continue;
        };
        let length = line_of(close) - i + 1;
        let reason = lines[..i]
            .iter()
            .rev()
            .take_while(|l| l.trim_start().starts_with("//") || l.trim_start().starts_with("#["))
            .any(|l| l.contains("Long because"));
        if length > max && !reason {
            out.push((i + 1, lines[i].trim().to_string(), length));
        }
    }
    out
}

/// [`long_functions_in`] a file's code (before its unit tests), as `path:line signature (n lines)`.
fn long_functions(path: &Path, max: usize) -> Vec<String> {
    long_functions_in(&code(path), max)
        .into_iter()
        .map(|(line, signature, length)| {
            format!("{}:{line} {signature} ({length} lines)", path.display())
        })
        .collect()
}

/// Every crate's sources: `src/` of each workspace member and of the binary, without the
/// files of unit tests (`tests.rs`, or under a `tests/` folder), which are tests as the code
/// after a `#[cfg(test)]` is.
fn workspace_sources() -> Vec<PathBuf> {
    let workspace: toml::Table =
        toml::from_str(&std::fs::read_to_string(root().join("Cargo.toml")).unwrap()).unwrap();
    let members = workspace["workspace"]["members"].as_array().unwrap();
    let mut files = Vec::new();
    for member in members.iter().map(|m| m.as_str().unwrap()).chain(["."]) {
        let src = root().join(member).join("src");
        files.extend(rust_files(&src).into_iter().filter(|f| {
            let inside = f.strip_prefix(&src).unwrap();
            f.file_stem().is_none_or(|s| s != "tests")
                && !inside.components().any(|c| c.as_os_str() == "tests")
        }));
    }
    files
}

#[test]
fn no_crate_has_long_functions() {
    let files = workspace_sources();
    for dir in [
        "src",
        "common",
        "dataset",
        "sim",
        "perception",
        "policy",
        "actor",
        "replay",
        "learner",
        "fuzz",
        "python",
    ] {
        let crate_src = if dir == "src" {
            root().join("src")
        } else {
            root().join(dir).join("src")
        };
        assert!(
            files.iter().any(|f| f.starts_with(&crate_src)),
            "{dir}: no sources in scope"
        );
    }
    let long: Vec<String> = files.iter().flat_map(|f| long_functions(f, 80)).collect();
    assert!(
        long.is_empty(),
        "functions over 80 lines:\n{}",
        long.join("\n")
    );
}

#[test]
fn the_long_function_finder_finds_every_form() {
    // A function of `n` body lines (`n + 2` in all) under `signature`.
    let body = |signature: &str, n: usize| {
        let mut s = format!("{signature} {{\n");
        for k in 0..n {
            s.push_str(&format!("    let x{k} = {k};\n"));
        }
        s.push_str("}\n");
        s
    };
    let found = |text: &str| -> Vec<usize> {
        long_functions_in(text, 5)
            .into_iter()
            .map(|f| f.2)
            .collect()
    };
    for signature in [
        "fn plain()",
        "pub fn public()",
        "pub(crate) fn in_crate()",
        "pub(super) fn in_parent()",
        "pub(in crate::a) fn in_path()",
        "async fn waits()",
        "const fn constant() -> u8",
        "unsafe fn raw()",
        "pub(crate) async fn both()",
        "pub const unsafe fn three()",
        "pub unsafe extern \"C\" fn abi()",
        "    fn indented_method(&self)",
    ] {
        assert_eq!(found(&body(signature, 4)), [6], "{signature}");
        assert_eq!(
            found(&body(signature, 3)),
            Vec::<usize>::new(),
            "{signature}"
        );
    }
    // The closing brace indented otherwise than `fn` (a macro's body, hand formatting).
    assert_eq!(
        found("fn odd() {\n    a();\n    b();\n    c();\n    d();\n    }\n"),
        [6]
    );
    // Braces in strings, characters, raw strings and comments do not count; lifetimes are no
    // characters.
    let tricky = "fn tricky<'a>(x: &'a str) -> char {\n    let s = \"}}\";\n    let r = r#\"}\"#;\n    let c = '}';\n    // }\n    /* } { */\n    let e = '\\'';\n    c\n}\nfn after() {}\n";
    assert_eq!(found(tricky), [9]);
    // Signatures over several lines, `where` clauses, array types with `;`.
    let wide = "pub fn wide(\n    a: [u8; 4],\n) -> u8\nwhere\n    u8: Copy,\n{\n    a[0]\n}\n";
    assert_eq!(found(wide), [8]);
    // Declarations without a body, and `fn` in comments or strings, are no functions.
    let none = "trait T {\n    fn f(&self);\n}\n// fn g() {\nconst S: &str = \"\nfn h() {\n\n\n\n\n\n}\";\n";
    assert_eq!(found(none), Vec::<usize>::new());
    // A reason right above lets a long one be.
    let excused = format!("// Long because it is a table.\n{}", body("fn table()", 10));
    assert_eq!(found(&excused), Vec::<usize>::new());
}
