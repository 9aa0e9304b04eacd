//! Every stage SIGKILLed at seeded random instants (not only at checkpoints) and resumed ends in
//! tables, models and manifests byte-identical to an uninterrupted run: each kill starts from the
//! root as it was before the stage, so every kill lands inside the stage's work. `FLOWRET_KILLS=N` sets the kills per stage (3 by
//! default; `FLOWRET_KILLS=20` is the long form).

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::*;

/// The stages in order, as a user runs them.
const STAGES: [&str; 7] = [
    "ingest-target",
    "ingest-prior",
    "flow",
    "train-vae",
    "embed",
    "retrieve",
    "policy-samples",
];

fn stage_args(root: &Path, src: &Path, stage: &str) -> Vec<String> {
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
fn outputs(root: &Path) -> Vec<(String, Vec<u8>)> {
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
fn samples_id_blind(rel: &str) -> String {
    match rel.strip_prefix("policy_samples/") {
        Some(rest) => format!(
            "policy_samples/<id>/{}",
            rest.split_once('/').map_or(rest, |(_, r)| r)
        ),
        None => rel.to_string(),
    }
}

fn kills_per_stage() -> u64 {
    std::env::var("FLOWRET_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(3)
}

/// Seed of the kill instants (the run is reproducible: the same instants every time).
const KILL_SEED: u64 = 0x6b69_6c6c;

#[test]
fn every_stage_killed_at_random_instants_resumes_to_the_uninterrupted_output() {
    let tmp = tempfile::tempdir().unwrap();
    let src: PathBuf = tmp.path().join("src");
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

    // The uninterrupted run, timing each stage and keeping the root as it was before each.
    let reference = tmp.path().join("reference");
    let mut seconds = Vec::new();
    let mut before = Vec::new();
    for (s, stage) in STAGES.iter().enumerate() {
        let snapshot = tmp.path().join(format!("before-{s}"));
        if reference.exists() {
            copy_root(&reference, &snapshot);
        }
        before.push(snapshot);
        let args = stage_args(&reference, &src, stage);
        let t = Instant::now();
        run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
        seconds.push(t.elapsed().as_secs_f64());
    }
    let after = |s: usize| -> PathBuf {
        if s + 1 < STAGES.len() {
            before[s + 1].clone()
        } else {
            reference.clone()
        }
    };

    // Each stage, from the root as it was before it: killed at a random instant within its
    // uninterrupted time, then resumed to the end; the root must then equal the uninterrupted
    // one after that stage.
    let per_stage = kills_per_stage();
    let mut landed = Vec::new();
    for (s, stage) in STAGES.iter().enumerate() {
        let want = outputs(&after(s));
        let mut hits = 0;
        for k in 0..per_stage {
            let trial = tmp.path().join("trial");
            if trial.exists() {
                std::fs::remove_dir_all(&trial).unwrap();
            }
            if before[s].exists() {
                copy_root(&before[s], &trial);
            }
            let args = stage_args(&trial, &src, stage);
            let at = flowret::model::rng::uniform(KILL_SEED, s as u64, k) * seconds[s];
            let mut child = flowret()
                .args(&args)
                .stdout(std::process::Stdio::null())
                .stderr(std::process::Stdio::null())
                .spawn()
                .unwrap();
            std::thread::sleep(Duration::from_secs_f64(at));
            if child.try_wait().unwrap().is_none() {
                child.kill().unwrap(); // SIGKILL
                hits += 1;
            }
            child.wait().unwrap();
            run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
            assert_eq!(
                every_file(&trial),
                every_file(&after(s)),
                "{stage}, kill {k}: no staged or partial file left beside the outputs"
            );
            let got = outputs(&trial);
            let names = |v: &[(String, Vec<u8>)]| v.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
            assert_eq!(
                names(&got),
                names(&want),
                "{stage}, kill {k}: the same files"
            );
            for ((name, a), (_, b)) in want.iter().zip(&got) {
                assert!(a == b, "{stage}, kill {k} at {at:.3}s: {name} differs");
            }
        }
        landed.push(format!("{stage} {hits}/{per_stage}"));
    }
    eprintln!(
        "kills that landed before the stage finished (each resumed to identical output): {}",
        landed.join(", ")
    );
    let want = outputs(&reference);
    assert!(want.iter().any(|x| x.0.starts_with("policy_samples/")));
    assert!(want.iter().any(|x| x.0.ends_with("manifest.parquet")));
}

/// Every file of the root outside the ledger, by relative path (samples id left out).
fn every_file(root: &Path) -> Vec<String> {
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
fn copy_root(from: &Path, to: &Path) {
    let status = std::process::Command::new("cp")
        .arg("-a")
        .arg(from)
        .arg(to)
        .status()
        .unwrap();
    assert!(status.success(), "cp -a {from:?} {to:?}");
}
