//! `flowret export --format lerobot` on a small peg-world root with a FlowRetrieval manifest:
//! the real binary writes the dataset, and LeRobot's own `LeRobotDataset` loads it
//! (`FLOWRET_LEROBOT_PYTHON`, a Python with `lerobot` 0.4.4) and finds every frame equal to the
//! root's frames table; without lerobot, the layout LeRobot reads is checked with pyarrow
//! (`FLOWRET_PYTHON`) and the load reports SKIPPED.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

/// A motion VAE small enough to train in a second.
const TINY_VAE: &[&str] = &[
    "--steps",
    "6",
    "--batch",
    "4",
    "--channels",
    "4,8",
    "--latent",
    "4",
    "--pool",
    "2",
    "--val-fraction",
    "0.5",
];

/// Peg world (2 target, 2 useful, 2 adversarial demos at 64x64), ingested, with 32x32 flows at
/// k = 2, a tiny VAE's embeddings and a FlowRetrieval manifest (delta 0.3)
/// named `fr`.
fn flow_root(work: &Path) -> PathBuf {
    let src = work.join("src");
    run_ok(&[
        "demo-data",
        "--out",
        src.to_str().unwrap(),
        "--size",
        "64",
        "--target",
        "2",
        "--useful",
        "2",
        "--adversarial",
        "2",
        "--seed",
        "9",
    ]);
    let root = work.join("root");
    ingest_json(&root, "tgt", &[], &[&src.join("peg_world_target/1.0.0")]);
    ingest_json(&root, "pri", &[], &[&src.join("peg_world_prior/1.0.0")]);
    let r = root.to_str().unwrap();
    run_ok(&["flow", "--root", r, "--size", "32", "--k", "2"]);
    run_ok(&[&["train-vae", "--root", r][..], TINY_VAE].concat());
    run_ok(&["embed", "--root", r]);
    run_ok(&[
        "retrieve", "--root", r, "--target", "tgt", "--prior", "pri", "--method", "flow",
        "--delta", "0.3", "--run", "fr",
    ]);
    root
}

/// `FLOWRET_LEROBOT_PYTHON` when it imports lerobot; `None` (SKIPPED) otherwise, unless
/// `FLOWRET_REQUIRE_LEROBOT=1`.
fn lerobot_python() -> Option<String> {
    let py = std::env::var("FLOWRET_LEROBOT_PYTHON").ok()?;
    let ok = Command::new(&py)
        .args(["-c", "import lerobot.datasets.lerobot_dataset"])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if ok {
        return Some(py);
    }
    if std::env::var("FLOWRET_REQUIRE_LEROBOT").as_deref() == Ok("1") {
        panic!("FLOWRET_REQUIRE_LEROBOT=1 but {py} cannot import lerobot");
    }
    None
}

fn check(py: &str, export: &Path, root: &Path, load: bool) -> serde_json::Value {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/oracles/lerobot_check.py");
    let mut cmd = Command::new(py);
    cmd.arg(&script).arg(export).arg(root);
    if load {
        cmd.arg("--load");
    }
    let out = cmd.output().expect("python runs");
    assert!(
        out.status.success(),
        "lerobot_check failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("lerobot_check prints JSON")
}

#[test]
fn a_flow_retrieval_exports_as_a_lerobot_dataset_that_lerobot_loads() {
    let tmp = tempfile::tempdir().unwrap();
    let root = flow_root(tmp.path());
    let r = root.to_str().unwrap();
    let out = tmp.path().join("lerobot");
    let o = out.to_str().unwrap();
    let report: serde_json::Value = serde_json::from_slice(
        &run_ok(&[
            "export",
            "--root",
            r,
            "--run",
            "fr",
            "--format",
            "lerobot",
            "--out",
            o,
            "--flow",
            "--flow-side",
            "8",
            "--json",
        ])
        .stdout,
    )
    .unwrap();

    // What the manifest holds, counted with SQL: every target and retrieved row is one frame.
    let manifest = sql_csv(
        &root,
        "SELECT role, count(*) AS n FROM manifest WHERE run = 'fr' GROUP BY role ORDER BY role",
    );
    let count = |role: &str| -> u64 {
        manifest
            .lines()
            .find_map(|l| l.strip_prefix(&format!("{role},")))
            .and_then(|n| n.parse().ok())
            .unwrap_or(0)
    };
    assert!(count("retrieved") > 0 && count("target") > 0, "{manifest}");
    assert_eq!(
        report["frames_by_role"]["target"],
        count("target"),
        "{report}"
    );
    assert_eq!(
        report["frames_by_role"]["retrieved"],
        count("retrieved"),
        "{report}"
    );
    let frames = report["frames"].as_u64().unwrap();
    let window = report["frames_by_role"]["window"].as_u64().unwrap_or(0);
    assert_eq!(frames, count("target") + count("retrieved") + window);
    assert_eq!(report["fps"], 10, "peg world's control rate");
    assert_eq!(report["flow_side"], 8);
    assert!(report["target_episodes"].as_u64().unwrap() >= 2, "{report}");

    let info: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("meta/info.json")).unwrap()).unwrap();
    assert_eq!(info["codebase_version"], "v3.0");
    assert_eq!(info["total_frames"], frames);
    assert_eq!(
        info["features"]["observation.images.image"]["shape"],
        serde_json::json!([64, 64, 3])
    );
    assert_eq!(
        info["features"]["observation.flow"]["shape"],
        serde_json::json!([8, 8, 2])
    );
    assert!(info["video_path"].is_null());

    // The same inputs give the same bytes.
    let again = tmp.path().join("again");
    run_ok(&[
        "export",
        "--root",
        r,
        "--run",
        "fr",
        "--out",
        again.to_str().unwrap(),
        "--flow",
        "--flow-side",
        "8",
    ]);
    for rel in [
        "data/chunk-000/file-000.parquet",
        "meta/episodes/chunk-000/file-000.parquet",
        "meta/tasks.parquet",
        "meta/stats.json",
        "meta/info.json",
    ] {
        assert_eq!(
            sha256(&std::fs::read(out.join(rel)).unwrap()),
            sha256(&std::fs::read(again.join(rel)).unwrap()),
            "{rel}"
        );
    }

    // An existing folder is refused and left as it was; a missing run names the runs there are;
    // a failed export leaves no folder behind.
    let exists = run(&["export", "--root", r, "--run", "fr", "--out", o]);
    assert!(!exists.status.success());
    assert!(String::from_utf8_lossy(&exists.stderr).contains("already exists"));
    let missing = tmp.path().join("missing");
    let no_run = run(&[
        "export",
        "--root",
        r,
        "--run",
        "nope",
        "--out",
        missing.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&no_run.stderr);
    assert!(!no_run.status.success() && err.contains("\"fr\""), "{err}");
    assert!(!missing.exists());
    let bad_side = run(&[
        "export",
        "--root",
        r,
        "--run",
        "fr",
        "--out",
        missing.to_str().unwrap(),
        "--flow",
        "--flow-side",
        "5",
    ]);
    let err = String::from_utf8_lossy(&bad_side.stderr);
    assert!(err.contains("do not pool evenly"), "{err}");
    assert!(!missing.exists());
    let leftovers: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".partial-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // The layout LeRobot reads, with pyarrow alone; then LeRobot itself where it is installed.
    if let Some(py) = python_with_readers() {
        let layout = check(&py, &out, &root, false);
        assert_eq!(layout["layout"]["frames"], frames, "{layout}");
    }
    match lerobot_python() {
        Some(py) => {
            let loaded = check(&py, &out, &root, true);
            let l = &loaded["lerobot"];
            assert_eq!(l["frames"], frames, "{loaded}");
            assert_eq!(l["episodes"], report["episodes"], "{loaded}");
            assert_eq!(l["picture_shape"], serde_json::json!([3, 64, 64]));
            assert_eq!(l["action_chunk_shape"], serde_json::json!([2, 7]));
            assert_eq!(
                l["mismatched"],
                serde_json::json!({"pixels": 0, "action": 0, "state": 0})
            );
        }
        None => eprintln!(
            "SKIPPED: LeRobotDataset load (set FLOWRET_LEROBOT_PYTHON to a Python with lerobot 0.4.4)"
        ),
    }
}
