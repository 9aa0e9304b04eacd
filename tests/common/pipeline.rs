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
    let ingest = |name: &str, dir: &str| ingest_args(root, name, &src.join(dir));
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

/// `flowret ingest` of the RLDS dataset folder `dir` into `root` as dataset `name`.
pub fn ingest_args(root: &Path, name: &str, dir: &Path) -> Vec<String> {
    let (r, d) = (root.to_str().unwrap(), dir.to_str().unwrap());
    [
        "ingest",
        "--root",
        r,
        "--dataset",
        name,
        "--format",
        "rlds",
        d,
    ]
    .map(String::from)
    .to_vec()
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
/// ingest), each stage's wall time and what it printed.
pub struct ReferenceRun {
    pub reference: PathBuf,
    pub before: Vec<PathBuf>,
    pub seconds: Vec<f64>,
    pub stdout: Vec<String>,
}

impl ReferenceRun {
    /// The small pipeline of [`STAGES`] over the demo source `src`.
    pub fn new(dir: &Path, src: &Path) -> Self {
        Self::of(dir, STAGES.len(), |root, s| {
            stage_args(root, src, STAGES[s])
        })
    }

    /// `stages` stages whose arguments on a root are `args(root, s)`, run in order.
    pub fn of(dir: &Path, stages: usize, args: impl Fn(&Path, usize) -> Vec<String>) -> Self {
        let reference = dir.join("reference");
        let (mut seconds, mut before, mut stdout) = (Vec::new(), Vec::new(), Vec::new());
        for s in 0..stages {
            let snapshot = dir.join(format!("before-{s}"));
            if reference.exists() {
                copy_root(&reference, &snapshot);
            }
            before.push(snapshot);
            let args = args(&reference, s);
            let t = std::time::Instant::now();
            let out = run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
            seconds.push(t.elapsed().as_secs_f64());
            stdout.push(String::from_utf8_lossy(&out.stdout).into_owned());
        }
        ReferenceRun {
            reference,
            before,
            seconds,
            stdout,
        }
    }

    /// The root as it was after stage `s`.
    pub fn after(&self, s: usize) -> PathBuf {
        if s + 1 < self.before.len() {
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

/// How a run killed at an instant ended.
pub enum Killed {
    /// It was still running and was SIGKILLed.
    Landed,
    /// It had finished before the instant, with this status.
    Finished(std::process::ExitStatus),
}

/// Runs flowret with `args` (`TMPDIR=temp`) and SIGKILLs it `at` seconds after its start,
/// unless it has finished by then.
pub fn run_killed_at(args: &[String], temp: &Path, at: f64) -> Killed {
    let mut child = super::flowret()
        .args(args)
        .env("TMPDIR", temp)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Polled, so that a run that finishes early is not waited for to the instant.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(at);
    loop {
        if let Some(status) = child.try_wait().unwrap() {
            return Killed::Finished(status);
        }
        let now = std::time::Instant::now();
        if now >= deadline {
            child.kill().unwrap(); // SIGKILL
            child.wait().unwrap();
            return Killed::Landed;
        }
        std::thread::sleep((deadline - now).min(KILL_POLL));
    }
}

/// How often a run to be killed is checked for having finished on its own.
const KILL_POLL: std::time::Duration = std::time::Duration::from_millis(5);

/// Resumes a killed stage (`args` run to the end, `TMPDIR=temp`), then asserts that nothing a
/// killed run left is in `temp` and that `trial` holds the outputs of `want`; `what` names the
/// trial in a failure.
pub fn resume_to_identical(args: &[String], temp: &Path, trial: &Path, want: &Path, what: &str) {
    let resumed = super::flowret()
        .args(args)
        .env("TMPDIR", temp)
        .output()
        .unwrap();
    assert!(
        resumed.status.success(),
        "{what}, resume: {}",
        String::from_utf8_lossy(&resumed.stderr)
    );
    let left: Vec<_> = std::fs::read_dir(temp)
        .unwrap()
        .filter_map(|e| e.ok()?.file_name().into_string().ok())
        .filter(|n| n.starts_with("flowret-"))
        .collect();
    assert!(left.is_empty(), "{what}: left in TMPDIR: {left:?}");
    assert_same_outputs(trial, want, what);
}
