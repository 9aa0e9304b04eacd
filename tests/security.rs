//! Hostile names: dataset, run and policy names from the command line or a pipeline file that
//! try to leave the root (`../`), break out of a quoted SQL literal (`'`, `;`), hide from
//! readers (`.`, `_`), carry a NUL or run past a file name's length are refused with the value
//! and what is wrong with it, before anything is written: nothing lands beside the root or in
//! it. (Credentials are checked against everything a run prints and writes in
//! `tests/object_store_root.rs`.)

mod common;

use std::path::Path;

use common::*;

/// Names no stage may take, each with the reason the refusal gives (a part of it).
fn hostile() -> Vec<(String, &'static str)> {
    vec![
        ("../escape".into(), "starts with '.'"),
        ("a/../../escape".into(), "holds '/'"),
        ("x'; DROP TABLE frames; --".into(), "holds '\\''"),
        ("a;b".into(), "holds ';'"),
        ("a b".into(), "holds ' '"),
        ("..".into(), "starts with '.'"),
        ("_hidden".into(), "starts with '.' or '_'"),
        ("x".repeat(300), "is 300 bytes long; at most 128"),
    ]
}

/// Runs `args`, which must fail naming `value` and `reason`, with no panic.
fn refused(args: &[&str], value: &str, reason: &str) {
    let out = run(args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{args:?} succeeded");
    assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    assert!(
        stderr.contains(&format!("{value:?}")),
        "{args:?} names the value: {stderr}"
    );
    assert!(
        stderr.contains(reason),
        "{args:?} says {reason:?}: {stderr}"
    );
}

/// The entries of `dir`, by name.
fn entries(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

#[test]
fn hostile_names_are_refused_by_every_stage_before_anything_is_written() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    std::fs::create_dir(&root).unwrap();
    let r = root.to_str().unwrap();
    let droid = data_fixture("droid/1.0.0");
    let d = droid.to_str().unwrap();
    for (name, reason) in hostile() {
        let n = name.as_str();
        refused(
            &["ingest", "--root", r, "--dataset", n, "--format", "rlds", d],
            n,
            reason,
        );
        refused(
            &["retrieve", "--root", r, "--target", n, "--prior", "p"],
            n,
            reason,
        );
        refused(
            &["retrieve", "--root", r, "--target", "t", "--prior", n],
            n,
            reason,
        );
        refused(
            &[
                "retrieve", "--root", r, "--target", "t", "--prior", "p", "--run", n,
            ],
            n,
            reason,
        );
        refused(
            &["train-policy", "--root", r, "--manifest", "m", "--name", n],
            n,
            reason,
        );
        refused(&["eval-policy", "--root", r, "--policy", n], n, reason);
    }
    // A NUL cannot be passed as an argument, but a pipeline file can hold one.
    let pipeline = tmp.path().join("nul.toml");
    std::fs::write(
        &pipeline,
        format!("[[ingest]]\ndataset = \"a\\u0000b\"\nformat = \"rlds\"\npaths = [\"{d}\"]\n"),
    )
    .unwrap();
    refused(
        &["run", pipeline.to_str().unwrap(), "--root", r],
        "a\0b",
        "holds '\\0'",
    );
    // Nothing beside the root, nothing in it but what opening a root leaves.
    assert_eq!(entries(tmp.path()), ["nul.toml", "root"]);
    for table in ["frames", "episodes", "retrievals", "policies", "escape"] {
        assert!(!root.join(table).exists(), "{table} written");
    }
    assert!(!tmp.path().join("escape").exists());
}
