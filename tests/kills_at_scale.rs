//! The data stages of a peg-world pipeline of about N prior frames (`FLOWRET_KILLS_FRAMES`,
//! 3,000 by default; 100,000 is the long form), each SIGKILLed again and again at seeded random
//! instants and rerun after every kill, end in tables and manifests byte-identical to an
//! uninterrupted run.
//!
//! A stage's kills form chains: a chain starts from the root as it was before the stage, and
//! each run of it is killed at a random instant within [`KILL_WINDOW_WAVES`] times the time a
//! wave of units takes (the stage's uninterrupted time over its units per core), the next run
//! resuming what the killed one left, until a run finishes or the stage's kills are spent; the
//! chain's root is then compared with the uninterrupted one. About half the runs of a chain
//! finish a wave before their kill, so the kills land all through the stage's work, on roots
//! that already hold the units earlier killed runs finished, while a stage costs about twice
//! its uninterrupted time rather than one stage run per kill.
//!
//! `FLOWRET_KILLS=N` sets the kills per stage (3 by default). The long form, 20 kills per data
//! stage at 10^5 frames: `FLOWRET_KILLS=20 FLOWRET_KILLS_FRAMES=100000 cargo test --test
//! kills_at_scale -- --nocapture` (docs/scale.md).

mod common;

use std::path::Path;

use common::pipeline::{
    ingest_args, resume_to_identical, run_killed_at, Killed, ReferenceRun, STAGES,
};
use common::*;

/// The stages killed: those whose work grows with the frames. train-vae's work is its fixed
/// step budget whatever N is; `tests/random_kills.rs` kills it.
const KILLED: [&str; 6] = [
    "ingest-target",
    "ingest-prior",
    "flow",
    "embed",
    "retrieve",
    "policy-samples",
];

/// Prior frames per TFRecord shard: one ingest, flow, embed and sample unit each. Small units
/// (Bridge-V2's 1,024 shards hold ~2,200 frames each) let a chain of kills move through the
/// stage in short steps: 32 units at 10^5 frames.
const FRAMES_PER_SHARD: u64 = 3_125;
/// Fewest prior shards, so that even the short form's stages have units to resume between.
const MIN_SHARDS: u64 = 4;
/// Mean frames of a peg-world prior episode (as `flowret bench pipeline` measured it).
const FRAMES_PER_EPISODE: f64 = 34.3;
/// Target demos (the paper's ~10).
const TARGET_DEMOS: u64 = 10;
/// Each run of a chain is killed within this many times a wave of units' time: half the runs
/// finish a wave before their kill, so a chain moves through the stage.
const KILL_WINDOW_WAVES: f64 = 2.0;
/// Runs a stage may take per kill asked for. A stage of one unit lands about half its kills (a
/// run that finishes before its instant ends the chain): with 8 runs a kill, 3 kills land in
/// 24 runs but with a chance of 2 in 10^5.
const MAX_RUNS_PER_KILL: u64 = 8;
/// Steps of the (not killed) VAE training: the embeddings need a model, not a good one.
const VAE_STEPS: &str = "30";
/// Seed of the kill instants.
const KILL_SEED: u64 = 0x6b69_6c6c_7363;

fn env_u64(name: &str, default: u64) -> u64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// `units_total` of a stage's `--json` output, wherever the object holds it.
fn units_total(stdout: &str) -> Option<u64> {
    fn find(v: &serde_json::Value) -> Option<u64> {
        match v {
            serde_json::Value::Object(m) => m
                .get("units_total")
                .and_then(|u| u.as_u64())
                .or_else(|| m.values().find_map(find)),
            _ => None,
        }
    }
    find(&serde_json::from_str(stdout.trim()).ok()?)
}

/// A stage's command with `--json`, so its output names its units.
fn stage_args(root: &Path, src: &Path, stage: &str) -> Vec<String> {
    let mut v = command(root, src, stage);
    v.push("--json".to_string());
    v
}

fn command(root: &Path, src: &Path, stage: &str) -> Vec<String> {
    let r = root.to_str().unwrap();
    let v: Vec<String> = match stage {
        "ingest-target" | "ingest-prior" => {
            let (name, dir) = if stage == "ingest-target" {
                ("target", "peg_world_target/1.0.0")
            } else {
                ("prior", "peg_world_prior/1.0.0")
            };
            return ingest_args(root, name, &src.join(dir));
        }
        "flow" => ["flow", "--root", r, "--k", "2"].map(String::from).to_vec(),
        "train-vae" => [
            "train-vae",
            "--root",
            r,
            "--steps",
            VAE_STEPS,
            "--batch",
            "32",
            "--checkpoint-every",
            "10",
        ]
        .map(String::from)
        .to_vec(),
        "embed" => ["embed", "--root", r].map(String::from).to_vec(),
        "retrieve" => [
            "retrieve", "--root", r, "--target", "target", "--prior", "prior", "--delta", "0.35",
            "--method", "flow", "--run", "fr",
        ]
        .map(String::from)
        .to_vec(),
        "policy-samples" => ["policy-samples", "--root", r, "--manifest", "fr"]
            .map(String::from)
            .to_vec(),
        other => panic!("unknown stage {other}"),
    };
    v
}

#[test]
fn data_stages_killed_in_chains_resume_to_the_uninterrupted_output() {
    let frames = env_u64("FLOWRET_KILLS_FRAMES", 3_000);
    let per_stage = env_u64("FLOWRET_KILLS", 3);
    let tmp = tempfile::tempdir().unwrap();
    let src = tmp.path().join("src");
    let prior_demos = ((frames as f64 / FRAMES_PER_EPISODE).round() as u64).max(2);
    let shards = frames.div_ceil(FRAMES_PER_SHARD).max(MIN_SHARDS);
    run_ok(&[
        "demo-data",
        "--out",
        src.to_str().unwrap(),
        "--seed",
        "0",
        "--target",
        &TARGET_DEMOS.to_string(),
        "--useful",
        &(prior_demos / 2).to_string(),
        "--adversarial",
        &(prior_demos - prior_demos / 2).to_string(),
        "--prior-shards",
        &shards.to_string(),
    ]);
    let reference = ReferenceRun::of(tmp.path(), STAGES.len(), |root, s| {
        stage_args(root, &src, STAGES[s])
    });
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get() as u64);
    let temp = tmp.path().join("temp");
    std::fs::create_dir_all(&temp).unwrap();
    let trial = tmp.path().join("trial");
    let mut report = Vec::new();
    for (s, stage) in STAGES.iter().enumerate() {
        if !KILLED.contains(stage) {
            continue;
        }
        let args = stage_args(&trial, &src, stage);
        let units = units_total(&reference.stdout[s])
            .unwrap_or_else(|| panic!("{stage}: no units_total in {:?}", reference.stdout[s]));
        let waves = units.div_ceil(cores).max(1);
        let window = KILL_WINDOW_WAVES * reference.seconds[s] / waves as f64;
        let (mut landed, mut runs, mut chains) = (0u64, 0u64, 0u64);
        let max_runs = MAX_RUNS_PER_KILL * per_stage;
        while landed < per_stage && runs < max_runs {
            chains += 1;
            reference.trial_before(s, &trial);
            loop {
                if runs == max_runs {
                    break;
                }
                let at = flowret::model::rng::uniform(KILL_SEED, s as u64, runs) * window;
                runs += 1;
                match run_killed_at(&args, &temp, at) {
                    Killed::Landed => {
                        landed += 1;
                        if landed == per_stage {
                            break;
                        }
                    }
                    Killed::Finished(status) => {
                        assert!(
                            status.success(),
                            "{stage}: run {runs} of chain {chains} failed"
                        );
                        break;
                    }
                }
            }
            resume_to_identical(
                &args,
                &temp,
                &trial,
                &reference.after(s),
                &format!("{stage}, chain {chains} ({landed} kills so far)"),
            );
        }
        assert_eq!(landed, per_stage, "{stage}: kills landed in {runs} runs");
        report.push(format!(
            "{stage}: {landed}/{per_stage} kills landed in {runs} runs, {chains} chains; \
             {units} units, uninterrupted {:.1} s, kill window {window:.2} s",
            reference.seconds[s]
        ));
    }
    eprintln!(
        "{frames} frames requested, {shards} prior shards; every chain resumed to identical \
         output:\n  {}",
        report.join("\n  ")
    );
}
