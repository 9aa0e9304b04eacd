//! The docs cannot rot: every relative link in `README.md` and `docs/` names a file that
//! exists, every `flowret` command in their shell blocks names a real subcommand with flags it
//! takes (checked against the binary's own `--help`), and no page narrates how the project was
//! developed.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

fn pages() -> Vec<PathBuf> {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut pages = vec![repo.join("README.md")];
    let mut docs: Vec<PathBuf> = std::fs::read_dir(repo.join("docs"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|e| e == "md"))
        .collect();
    docs.sort();
    pages.extend(docs);
    pages
}

/// `](target)` link targets of a Markdown page, outside code blocks.
fn links(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut in_code = false;
    for line in text.lines() {
        if line.trim_start().starts_with("```") {
            in_code = !in_code;
            continue;
        }
        if in_code {
            continue;
        }
        let mut rest = line;
        while let Some(i) = rest.find("](") {
            let after = &rest[i + 2..];
            let Some(j) = after.find(')') else { break };
            out.push(after[..j].to_string());
            rest = &after[j..];
        }
    }
    out
}

#[test]
fn every_relative_link_of_the_readme_and_docs_names_a_file_that_exists() {
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for link in links(&text) {
            if link.starts_with("http") || link.starts_with('#') || link.starts_with("mailto:") {
                continue;
            }
            let path = link.split('#').next().unwrap();
            let target = page.parent().unwrap().join(path);
            assert!(
                target.exists(),
                "{}: link {link} names {}, which does not exist",
                page.display(),
                target.display()
            );
        }
    }
}

/// Each `flowret ...` (or `cargo run -- ...`) command line of the pages' shell blocks, as
/// (subcommand path, flags).
fn commands(text: &str) -> Vec<(Vec<String>, Vec<String>)> {
    let mut out = Vec::new();
    let mut in_sh = false;
    for line in text.lines() {
        let t = line.trim_start();
        if t.starts_with("```") {
            in_sh = !in_sh && (t == "```sh" || t == "```bash");
            continue;
        }
        if !in_sh {
            continue;
        }
        let code = line.split(" # ").next().unwrap_or("");
        for part in code
            .split("&&")
            .flat_map(|p| p.split(';'))
            .flat_map(|p| p.split('|'))
        {
            let words: Vec<&str> = part.split_whitespace().collect();
            let start = match words.as_slice() {
                ["flowret", ..] => 1,
                ["cargo", "run", "--", ..] => 3,
                ["cargo", "run", "--release", "--", ..] => 4,
                _ => continue,
            };
            let mut sub = Vec::new();
            for w in &words[start..] {
                if w.starts_with('-') || !w.chars().all(|c| c.is_ascii_lowercase() || c == '-') {
                    break;
                }
                sub.push(w.to_string());
                // Only `bench` has subcommands of its own.
                if sub.len() == 2 || sub[0] != "bench" {
                    break;
                }
            }
            if sub.is_empty() {
                continue;
            }
            let flags = words[start..]
                .iter()
                .map(|w| w.trim_start_matches('['))
                .filter(|w| w.starts_with("--") && w.len() > 2)
                .map(|w| {
                    w.split(['=', ']', '|'])
                        .next()
                        .unwrap()
                        .trim_end_matches("...")
                        .to_string()
                })
                .collect();
            out.push((sub, flags));
        }
    }
    out
}

#[test]
fn every_flowret_command_in_the_docs_names_a_real_subcommand_and_its_flags() {
    let mut help: BTreeMap<Vec<String>, String> = BTreeMap::new();
    let mut checked = 0;
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        for (sub, flags) in commands(&text) {
            let usage = help.entry(sub.clone()).or_insert_with(|| {
                let mut args: Vec<&str> = sub.iter().map(String::as_str).collect();
                args.push("--help");
                let out = common::run(&args);
                assert!(
                    out.status.success(),
                    "{}: `flowret {}` is not a command: {}",
                    page.display(),
                    sub.join(" "),
                    String::from_utf8_lossy(&out.stderr)
                );
                String::from_utf8_lossy(&out.stdout).into_owned()
            });
            for flag in flags {
                assert!(
                    usage.contains(&format!("{flag} "))
                        || usage.contains(&format!("{flag}\n"))
                        || usage.contains(&format!("{flag},"))
                        || usage.contains(&format!("{flag}=")),
                    "{}: `flowret {}` has no flag {flag}",
                    page.display(),
                    sub.join(" ")
                );
                checked += 1;
            }
        }
    }
    assert!(
        checked > 50,
        "only {checked} flags found: the parser lost the commands"
    );
}

#[test]
fn no_page_narrates_how_the_project_was_developed() {
    const NARRATION: [&str; 8] = [
        "this build",
        "the build before",
        "this session",
        "the session before",
        "not re-run since",
        "issue #",
        "(issue ",
        " today",
    ];
    for page in pages() {
        let text = std::fs::read_to_string(&page).unwrap().to_lowercase();
        for phrase in NARRATION {
            assert!(
                !text.contains(phrase),
                "{}: \"{phrase}\" narrates the project's history (git holds it)",
                page.display()
            );
        }
    }
}
