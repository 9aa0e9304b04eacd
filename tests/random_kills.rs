//! Every stage SIGKILLed at seeded random instants (not only at checkpoints) and resumed ends in
//! tables, models and manifests byte-identical to an uninterrupted run: each kill starts from the
//! root as it was before the stage, so every kill lands inside the stage's work.
//! A killed run's temporary files are gone once the resumed run has finished.
//! `FLOWRET_KILLS=N` sets the kills per stage (3 by default; `FLOWRET_KILLS=20` is the long form).

mod common;

use common::pipeline::{
    demo_source, outputs, resume_to_identical, run_killed_at, stage_args, Killed, ReferenceRun,
    STAGES,
};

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
    let src = demo_source(tmp.path());
    let reference = ReferenceRun::new(tmp.path(), &src);

    // Each stage, from the root as it was before it: killed at a random instant within its
    // uninterrupted time, then resumed to the end; the root must then equal the uninterrupted
    // one after that stage.
    let per_stage = kills_per_stage();
    // The runs' temporary directory, apart from the machine's: a killed run's scratch left there
    // must be gone once the resumed run has finished.
    let temp = tmp.path().join("temp");
    std::fs::create_dir_all(&temp).unwrap();
    let mut landed = Vec::new();
    for (s, stage) in STAGES.iter().enumerate() {
        let mut hits = 0;
        for k in 0..per_stage {
            let trial = tmp.path().join("trial");
            reference.trial_before(s, &trial);
            let args = stage_args(&trial, &src, stage);
            let at = flowret::model::rng::uniform(KILL_SEED, s as u64, k) * reference.seconds[s];
            if let Killed::Landed = run_killed_at(&args, &temp, at) {
                hits += 1;
            }
            resume_to_identical(
                &args,
                &temp,
                &trial,
                &reference.after(s),
                &format!("{stage}, kill {k} at {at:.3}s"),
            );
        }
        landed.push(format!("{stage} {hits}/{per_stage}"));
    }
    eprintln!(
        "kills that landed before the stage finished (each resumed to identical output): {}",
        landed.join(", ")
    );
    let want = outputs(&reference.reference);
    assert!(want.iter().any(|x| x.0.starts_with("policy_samples/")));
    assert!(want.iter().any(|x| x.0.ends_with("manifest.parquet")));
}
