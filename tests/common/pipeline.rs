//! The seven stages of a small peg-world pipeline as a user runs them, the uninterrupted run
//! kept as it was before each stage, and the comparisons the fault and kill tests make of a
//! trial root against it.

use std::path::{Path, PathBuf};

use super::{run_ok, TINY_VAE};

/// The stages in order, as a user runs them.
pub const STAGES: [&str; 7] = [
    "ingest-target",
    "ingest-prior",
    "flow",
    "train-vae",
    "embed",
    "retrieve",
    "policy-samples",
];

pub fn stage_args(root: &Path, src: &Path, stage: &str) -> Vec<String> {
    let r = root.to_str().unwrap();
    let ingest = |name: &str, dir: &str| -> Vec<String> {
        [
            "ingest",
            "--root",
            r,
            "--dataset",
            name,
            "--format",
            "rlds",
            src.join(dir).to_str().unwrap(),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect()
    };
    let v: Vec<&str> = match stage {
        "ingest-target" => return ingest("tgt", "peg_world_target/1.0.0"),
        "ingest-prior" => return ingest("pri", "peg_world_prior/1.0.0"),
        "flow" => vec!["flow", "--root", r, "--size", "32", "--k", "2"],
        "train-vae" => [
            &[
                "train-vae",
                "--root",
                r,
                "--steps",
                "8",
                "--checkpoint-every",
                "2",
            ][..],
            TINY_VAE,
        ]
        .concat(),
        "embed" => vec!["embed", "--root", r],
        "retrieve" => vec![
            "retrieve", "--root", r, "--target", "tgt", "--prior", "pri", "--delta", "0.4",
            "--run", "fr",
        ],
        "policy-samples" => vec![
            "policy-samples",
            "--root",
            r,
            "--manifest",
            "fr",
            "--image-side",
            "16",
            "--flow-side",
            "8",
        ],
        other => panic!("unknown stage {other}"),
    };
    v.iter().map(|s| s.to_string()).collect()
}

/// Relative path -> bytes of every table file and model file under the root (not the ledger,
/// and not `summary.json`, whose timings differ run to run).
pub fn outputs(root: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out: Vec<(String, Vec<u8>)> = flowret::store::local_files(root)
        .into_iter()
        .filter(|p| {
            let s = p.to_string_lossy();
            !s.contains("/_jobs/")
                && (s.ends_with(".parquet")
                    || s.ends_with(".safetensors")
                    || s.ends_with("/model.json"))
        })
        .map(|p| {
            let rel = p.strip_prefix(root).unwrap().display().to_string();
            let mut bytes = std::fs::read(&p).unwrap();
            if rel.ends_with("/model.json") {
                // `run_id` names the training run by its inputs' versions (modification times
                // on a local root); everything else the record says must be the same.
                let mut v: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                v.as_object_mut().unwrap().remove("run_id");
                bytes = v.to_string().into_bytes();
            }
            (samples_id_blind(&rel), bytes)
        })
        .collect();
    out.sort();
    out
}

/// `policy_samples/<id>/...` with the id left out: the id hashes the manifest file's version
/// (its modification time on a local root), which differs between two roots written at different
/// times; the samples' bytes must not.
pub fn samples_id_blind(rel: &str) -> String {
    match rel.strip_prefix("policy_samples/") {
        Some(rest) => format!(
            "policy_samples/<id>/{}",
            rest.split_once('/').map_or(rest, |(_, r)| r)
        ),
        None => rel.to_string(),
    }
}

/// Every file of the root outside the ledger, by relative path (samples id left out).
pub fn every_file(root: &Path) -> Vec<String> {
    let mut v: Vec<String> = flowret::store::local_files(root)
        .into_iter()
        .map(|p| samples_id_blind(&p.strip_prefix(root).unwrap().display().to_string()))
        .filter(|r| !r.starts_with("_jobs/"))
        .collect();
    v.sort();
    v
}

/// Copies a root with its files' modification times (they are the inputs' versions the ledger
/// records), so the copy resumes as the original would.
pub fn copy_root(from: &Path, to: &Path) {
    let status = std::process::Command::new("cp")
        .arg("-a")
        .arg(from)
        .arg(to)
        .status()
        .unwrap();
    assert!(status.success(), "cp -a {from:?} {to:?}");
}

/// The demo-data source the stages read, written into `dir/src`.
pub fn demo_source(dir: &Path) -> PathBuf {
    let src = dir.join("src");
    run_ok(&[
        "demo-data",
        "--out",
        src.to_str().unwrap(),
        "--size",
        "64",
        "--target",
        "2",
        "--useful",
        "3",
        "--adversarial",
        "3",
        "--seed",
        "11",
    ]);
    src
}

/// The uninterrupted run of every stage on `dir/reference`, with the root as it was before
/// each stage kept beside it (`dir/before-S`; the first is absent, as the root is before
/// ingest) and each stage's wall time.
pub struct ReferenceRun {
    pub reference: PathBuf,
    pub before: Vec<PathBuf>,
    pub seconds: Vec<f64>,
}

impl ReferenceRun {
    pub fn new(dir: &Path, src: &Path) -> Self {
        let reference = dir.join("reference");
        let mut seconds = Vec::new();
        let mut before = Vec::new();
        for (s, stage) in STAGES.iter().enumerate() {
            let snapshot = dir.join(format!("before-{s}"));
            if reference.exists() {
                copy_root(&reference, &snapshot);
            }
            before.push(snapshot);
            let args = stage_args(&reference, src, stage);
            let t = std::time::Instant::now();
            run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
            seconds.push(t.elapsed().as_secs_f64());
        }
        ReferenceRun {
            reference,
            before,
            seconds,
        }
    }

    /// The root as it was after stage `s`.
    pub fn after(&self, s: usize) -> PathBuf {
        if s + 1 < STAGES.len() {
            self.before[s + 1].clone()
        } else {
            self.reference.clone()
        }
    }

    /// A fresh copy of the root as it was before stage `s`, at `trial`.
    pub fn trial_before(&self, s: usize, trial: &Path) {
        if trial.exists() {
            std::fs::remove_dir_all(trial).unwrap();
        }
        if self.before[s].exists() {
            copy_root(&self.before[s], trial);
        }
    }
}

/// Asserts that `trial` holds the same files as `want` (outside the ledger) with the same
/// table, model and manifest bytes; `what` names the trial in a failure.
pub fn assert_same_outputs(trial: &Path, want: &Path, what: &str) {
    assert_eq!(
        every_file(trial),
        every_file(want),
        "{what}: no staged or partial file left beside the outputs"
    );
    let (got, want) = (outputs(trial), outputs(want));
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&got), names(&want), "{what}: the same files");
    for ((name, a), (_, b)) in want.iter().zip(&got) {
        assert!(a == b, "{what}: {name} differs");
    }
}
