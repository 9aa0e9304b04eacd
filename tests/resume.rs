//! The job engine's promises on real processes: a SIGKILLed ingest resumes to output
//! identical to an uninterrupted run; a re-run with nothing new does nothing; a new shard is
//! processed alone; two workers (`--shard 0/2`, `--shard 1/2`) equal one.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use common::*;

const SHARDS: usize = 12;

fn synth(dir: &Path) {
    synth_rlds(dir, SHARDS, 3, 40, 7);
}

/// Relative path -> bytes of every Parquet file under the root.
fn tables(root: &Path) -> Vec<(String, Vec<u8>)> {
    parquet_files(root)
        .into_iter()
        .filter(|p| !p.to_string_lossy().contains("/_jobs/"))
        .map(|p| {
            (
                p.strip_prefix(root).unwrap().display().to_string(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect()
}

fn done_records(root: &Path) -> usize {
    let dir = root.join("_jobs/ingest/ds");
    std::fs::read_dir(dir)
        .map(|d| {
            d.flatten()
                .filter(|e| e.path().extension().is_some_and(|x| x == "json"))
                .count()
        })
        .unwrap_or(0)
}

fn ingest_args(root: &Path, data: &Path, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = [
        "ingest",
        "--root",
        root.to_str().unwrap(),
        "--dataset",
        "ds",
        "--format",
        "rlds",
        "--mapping",
        "droid",
        "--json",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    a.extend(extra.iter().map(|s| s.to_string()));
    a.push(data.display().to_string());
    a
}

fn reference(tmp: &Path, data: &Path) -> (PathBuf, Vec<(String, Vec<u8>)>) {
    let root = tmp.join("ref");
    let s = ingest_json(&root, "ds", &["--mapping", "droid"], &[data]);
    assert_eq!(s["units_run"], SHARDS);
    let t = tables(&root);
    assert_eq!(t.len(), 2 * SHARDS);
    (root, t)
}

#[test]
fn killed_ingest_resumes_to_identical_output_and_reruns_do_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let (_, want) = reference(tmp.path(), &data);

    let root = tmp.path().join("killed");
    let args = ingest_args(&root, &data, &["--threads", "1"]);
    kill_once(&args, Duration::from_secs(60), || done_records(&root) >= 2);
    let done_at_kill = done_records(&root);
    assert!(
        done_at_kill < SHARDS,
        "killed mid-way ({done_at_kill} of {SHARDS} done)"
    );
    // Whatever is visible is a complete Parquet file.
    for (rel, _) in tables(&root) {
        read_parquet(&root.join(&rel));
    }

    let out = run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["units_skipped"], done_at_kill);
    assert_eq!(s["units_run"], SHARDS - done_at_kill);
    assert_eq!(
        tables(&root),
        want,
        "resumed output is byte-identical to an uninterrupted run"
    );
    let leftovers: Vec<_> = flowret::store::local_files(&root)
        .into_iter()
        .filter(|p| p.file_name().unwrap().to_string_lossy().starts_with('.'))
        .collect();
    assert!(
        leftovers.is_empty(),
        "the killed worker's staged files were cleaned: {leftovers:?}"
    );

    let again = ingest_json(&root, "ds", &["--mapping", "droid"], &[&data]);
    assert_eq!(
        (again["units_run"].as_u64(), again["units_skipped"].as_u64()),
        (Some(0), Some(SHARDS as u64))
    );
    assert_eq!(tables(&root), want);

    // An output lost after its commit (a power cut without --fsync, a stray rm) is noticed:
    // its size no longer matches the ledger, so that unit alone runs again.
    let victim = root.join(&want[3].0);
    std::fs::write(&victim, b"").unwrap();
    let repaired = ingest_json(&root, "ds", &["--mapping", "droid", "--fsync"], &[&data]);
    assert_eq!(repaired["units_run"], 1);
    assert_eq!(tables(&root), want);

    let status = run_ok(&["status", "--root", root.to_str().unwrap(), "--json"]);
    let status: serde_json::Value = serde_json::from_slice(&status.stdout).unwrap();
    let ingest = &status["stages"][0];
    assert_eq!(
        (
            ingest["stage"].as_str(),
            ingest["done"].as_u64(),
            ingest["pending"].as_u64(),
            ingest["failed"].as_u64()
        ),
        (Some("ingest"), Some(SHARDS as u64), Some(0), Some(0))
    );
    assert_eq!(ingest["rows"], 3 * 40 * SHARDS);
}

#[test]
fn a_new_shard_is_processed_alone() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let (_, want) = reference(tmp.path(), &data);
    // A partial download: the last shard is not there yet.
    let last = data.join(format!(
        "synthetic_droid-train.tfrecord-{:05}-of-{SHARDS:05}",
        SHARDS - 1
    ));
    let held = tmp.path().join("held");
    std::fs::rename(&last, &held).unwrap();
    let root = tmp.path().join("inc");
    let first = ingest_json(&root, "ds", &["--mapping", "droid"], &[&data]);
    assert_eq!(first["units_run"], SHARDS - 1);
    assert_eq!(first["missing_shards"].as_array().unwrap().len(), 1);
    std::fs::rename(&held, &last).unwrap();
    let second = ingest_json(&root, "ds", &["--mapping", "droid"], &[&data]);
    assert_eq!(second["units_run"], 1);
    assert_eq!(second["units_skipped"], SHARDS - 1);
    let ran = second["ran"].as_array().unwrap();
    assert_eq!(
        ran[0].as_str().unwrap(),
        format!("ds/{}", last.file_name().unwrap().to_string_lossy())
    );
    assert_eq!(
        tables(&root),
        want,
        "incremental result equals a from-scratch run"
    );
}

#[test]
fn two_workers_equal_one() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth(&data);
    let (_, want) = reference(tmp.path(), &data);
    let root = tmp.path().join("two");
    let a = ingest_args(&root, &data, &["--shard", "0/2", "--threads", "1"]);
    let b = ingest_args(&root, &data, &["--threads", "1"]);
    let (sa, sb) = two_workers(&a, &b);
    assert_eq!(
        (sa["units_run"].as_u64(), sb["units_run"].as_u64()),
        (Some(SHARDS as u64 / 2), Some(SHARDS as u64 / 2))
    );
    assert_eq!(sb["shard"], "1/2");
    let ra: Vec<&str> = sa["ran"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert!(
        sb["ran"]
            .as_array()
            .unwrap()
            .iter()
            .all(|v| !ra.contains(&v.as_str().unwrap())),
        "disjoint units"
    );
    assert_eq!(tables(&root), want);
    assert_eq!(done_records(&root), SHARDS);
}
