//! Every stage run over a store that refuses, cuts short and delays a seeded share of its
//! requests (`FLOWRET_STORE_FAULTS`, `flowret::store::faults`) either finishes with tables,
//! models and manifests byte-identical to a clean run, or stops with an error naming the
//! request that failed, and the next run resumes to that identical output. After every run,
//! finished or stopped, each ledger record's outputs are on the root with the recorded sizes,
//! and no staged or partial file is left once the stage is done.
//!
//! `FLOWRET_FAULT_SEEDS=N` runs every stage from N fault seeds (2 by default).

mod common;

use std::path::Path;

use common::faults::{plan_for, units_failed, MAX_RUNS, PLANS};
use common::pipeline::{assert_same_outputs, demo_source, stage_args, ReferenceRun, STAGES};
use common::*;
use flowret::store::faults::FAULTS_ENV;

fn seeds() -> u64 {
    std::env::var("FLOWRET_FAULT_SEEDS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2)
}

/// Every ledger unit record's outputs exist with their recorded sizes.
fn assert_ledger_names_only_present_outputs(root: &Path, what: &str) {
    for p in flowret::store::local_files(&root.join("_jobs")) {
        let rel = p.strip_prefix(root).unwrap().to_string_lossy().to_string();
        let private = rel.split('/').skip(1).any(|seg| seg.starts_with('_'));
        if private || !rel.ends_with(".json") {
            continue;
        }
        let record: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap())
            .unwrap_or_else(|e| panic!("{what}: {rel} is not a whole record: {e}"));
        for o in record["outputs"].as_array().into_iter().flatten() {
            let path = o["path"].as_str().unwrap();
            let size = std::fs::metadata(root.join(path)).map(|m| m.len()).ok();
            assert_eq!(
                size,
                o["bytes"].as_u64(),
                "{what}: {rel} names {path} with {} bytes",
                o["bytes"]
            );
        }
    }
}

/// What the quarantine files of the root say (a failed unit's error lands there).
fn unit_errors(root: &Path) -> String {
    flowret::store::local_files(&root.join("_jobs"))
        .into_iter()
        .filter(|p| p.ends_with("errors.jsonl"))
        .map(|p| std::fs::read_to_string(p).unwrap_or_default())
        .collect()
}

#[test]
fn every_stage_over_a_failing_store_finishes_identical_or_stops_and_resumes_identical() {
    let tmp = tempfile::tempdir().unwrap();
    let src = demo_source(tmp.path());
    let reference = ReferenceRun::new(tmp.path(), &src);
    let log = tmp.path().join("faults.log");

    let mut lines = Vec::new();
    for (p, faults) in PLANS.iter().enumerate() {
        for (s, stage) in STAGES.iter().enumerate() {
            let (mut runs, mut stopped) = (0, 0);
            let _ = std::fs::remove_file(&log);
            for seed in 0..seeds() {
                let trial = tmp.path().join("trial");
                reference.trial_before(s, &trial);
                let mut args = stage_args(&trial, &src, stage);
                args.push("--json".into());
                let mut finished = false;
                for attempt in 0..MAX_RUNS {
                    let plan_seed = (p as u64) << 48 | (s as u64) << 32 | seed << 16 | attempt;
                    let plan = plan_for(faults, plan_seed, attempt);
                    let plan = format!("{plan},log={}", log.display());
                    let out = flowret()
                        .args(&args)
                        .env(FAULTS_ENV, &plan)
                        .output()
                        .unwrap();
                    runs += 1;
                    let stderr = String::from_utf8_lossy(&out.stderr);
                    let what = format!("{stage}, seed {seed}, run {attempt}");
                    assert!(!stderr.contains("panicked"), "{what}: {stderr}");
                    assert_ledger_names_only_present_outputs(&trial, &what);
                    let failed_units = serde_json::from_slice::<serde_json::Value>(&out.stdout)
                        .map(|v| units_failed(&v))
                        .unwrap_or(0);
                    if out.status.success() && failed_units == 0 {
                        finished = true;
                        break;
                    }
                    stopped += 1;
                    let said = format!("{stderr}{}", unit_errors(&trial));
                    assert!(
                        said.contains("injected fault: "),
                        "{what}: stopped without naming the failed request: {said}"
                    );
                }
                assert!(
                    finished,
                    "{stage}, seed {seed}: {MAX_RUNS} runs all stopped"
                );
                assert_same_outputs(
                    &trial,
                    &reference.after(s),
                    &format!("{stage}, seed {seed}"),
                );
            }
            let injected = std::fs::read_to_string(&log).unwrap_or_default();
            let count = |kind: &str| injected.lines().filter(|l| l.contains(kind)).count();
            lines.push(format!(
            "{faults}: {stage}: {runs} runs, {stopped} stopped and resumed; injected {} refused, {} cut, {} delayed",
            count(" Fail "),
            count(" Cut "),
            count(" Delay ")
        ));
        }
    }
    eprintln!(
        "faults over a local root, every stage identical at the end:\n{}",
        lines.join("\n")
    );
}
