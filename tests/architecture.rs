//! The library's shape, checked from its sources: the command-line parser lives only in the
//! binary, no module imports a module that imports it back, and no stage imports another.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

fn src() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("src")
}

/// Every `.rs` file under `dir`, relative to `src/`.
fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            sources(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p.strip_prefix(src()).unwrap().to_path_buf());
        }
    }
}

/// The library's modules (path `a::b`) and their text without `#[cfg(test)]` blocks' tail
/// (unit tests may reach anywhere).
fn library_modules() -> BTreeMap<String, String> {
    let mut files = vec![];
    sources(&src(), &mut files);
    let mut out = BTreeMap::new();
    for f in files {
        let rel = f.to_string_lossy().replace('\\', "/");
        if rel == "main.rs" || rel.starts_with("cli/") {
            continue;
        }
        let mut parts: Vec<&str> = rel.trim_end_matches(".rs").split('/').collect();
        if matches!(parts.last(), Some(&"mod") | Some(&"lib")) {
            parts.pop();
        }
        let text = std::fs::read_to_string(src().join(&f)).unwrap();
        let text = text.split("#[cfg(test)]").next().unwrap_or("").to_string();
        out.insert(parts.join("::"), text);
    }
    out
}

/// The modules `text` names through `crate::...` paths, resolved to the longest known module.
fn imports(text: &str, modules: &BTreeSet<String>) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for (i, _) in text.match_indices("crate::") {
        let path: String = text[i + 7..]
            .chars()
            .take_while(|c| c.is_alphanumeric() || *c == '_' || *c == ':')
            .collect();
        let segs: Vec<&str> = path.split("::").filter(|s| !s.is_empty()).collect();
        for n in (1..=segs.len()).rev() {
            let m = segs[..n].join("::");
            if modules.contains(&m) {
                out.insert(m);
                break;
            }
        }
    }
    out
}

/// The module at `depth` path segments (`stages::retrieve` at 2 is itself; at 1, `stages`).
fn at_depth(m: &str, depth: usize) -> String {
    m.split("::").take(depth).collect::<Vec<_>>().join("::")
}

#[test]
fn clap_is_used_only_by_the_binary() {
    for (module, text) in library_modules() {
        assert!(
            !text.contains("clap::") && !text.contains("use clap"),
            "library module {module} uses clap: flags belong in src/cli/"
        );
    }
}

#[test]
fn no_module_imports_a_module_that_imports_it_back() {
    let modules = library_modules();
    let names: BTreeSet<String> = modules.keys().cloned().collect();
    for depth in [1, 2] {
        let mut graph: BTreeMap<String, BTreeSet<String>> = BTreeMap::new();
        for (m, text) in &modules {
            for t in imports(text, &names) {
                // A parent and its own children are one area.
                if t.starts_with(&format!("{m}::")) || m.starts_with(&format!("{t}::")) {
                    continue;
                }
                let (a, b) = (at_depth(m, depth), at_depth(&t, depth));
                if a != b {
                    graph.entry(a).or_default().insert(b);
                }
            }
        }
        // A cycle is a module that reaches itself.
        for start in graph.keys() {
            let mut seen = BTreeSet::new();
            let mut stack: Vec<(String, Vec<String>)> = vec![(start.clone(), vec![start.clone()])];
            while let Some((m, path)) = stack.pop() {
                for n in graph.get(&m).into_iter().flatten() {
                    if n == start {
                        panic!("import circle: {} -> {start}", path.join(" -> "));
                    }
                    if seen.insert(n.clone()) {
                        let mut p = path.clone();
                        p.push(n.clone());
                        stack.push((n.clone(), p));
                    }
                }
            }
        }
    }
}

#[test]
fn no_stage_imports_another_stage() {
    let modules = library_modules();
    let names: BTreeSet<String> = modules.keys().cloned().collect();
    let stage_of = |m: &str| {
        let s: Vec<&str> = m.split("::").collect();
        (s.len() >= 2 && s[0] == "stages").then(|| s[1].to_string())
    };
    let stages: BTreeSet<String> = names.iter().filter_map(|m| stage_of(m)).collect();
    assert!(stages.len() >= 6, "{stages:?}");
    for (m, text) in &modules {
        let Some(own) = stage_of(m) else { continue };
        for t in imports(text, &names) {
            if let Some(other) = stage_of(&t) {
                assert_eq!(other, own, "stage module {m} imports {t}, another stage");
            }
        }
    }
}
