//! `flowret export --format lerobot` on a small peg-world root with a FlowRetrieval manifest:
//! the real binary writes the dataset, and LeRobot's own `LeRobotDataset` loads it
//! (`FLOWRET_LEROBOT_PYTHON`, a Python with `lerobot` 0.4.4) and finds every frame equal to the
//! root's frames table; without lerobot, the layout LeRobot reads is checked with pyarrow
//! (`FLOWRET_PYTHON`) and the load reports SKIPPED.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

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
    run_ok(&[&["train-vae", "--root", r, "--steps", "6"][..], TINY_VAE].concat());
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

/// Every frame ingested back from the export equals the source frame it names (picture bytes,
/// state, action), and every source frame of the manifest's episodes runs is there once.
fn round_trip_equal(root: &Path, back: &Path) {
    use arrow::array::{Array, AsArray, StructArray};
    use std::collections::HashMap;
    type Row = (Vec<u8>, Vec<f32>, Vec<f32>);
    let rows = |b: &arrow::record_batch::RecordBatch, camera: &str, i: usize| -> Row {
        let pic = b
            .column_by_name(camera)
            .unwrap()
            .as_any()
            .downcast_ref::<StructArray>()
            .unwrap()
            .column_by_name("bytes")
            .unwrap()
            .as_binary::<i32>()
            .value(i)
            .to_vec();
        let v = |name: &str| -> Vec<f32> {
            b.column_by_name(name)
                .unwrap()
                .as_fixed_size_list()
                .value(i)
                .as_primitive::<arrow::datatypes::Float32Type>()
                .values()
                .to_vec()
        };
        (pic, v("state"), v("action"))
    };
    let mut source: HashMap<(String, String, String, i64), Row> = HashMap::new();
    for dataset in ["tgt", "pri"] {
        let b = read_table(root, "frames", dataset);
        let (split, ep, step) = (
            b.column_by_name("split")
                .unwrap()
                .as_string::<i32>()
                .clone(),
            b.column_by_name("episode_id")
                .unwrap()
                .as_string::<i32>()
                .clone(),
            b.column_by_name("step")
                .unwrap()
                .as_primitive::<arrow::datatypes::UInt32Type>()
                .clone(),
        );
        for i in 0..b.num_rows() {
            source.insert(
                (
                    dataset.to_string(),
                    split.value(i).to_string(),
                    ep.value(i).to_string(),
                    step.value(i) as i64,
                ),
                rows(&b, "image", i),
            );
        }
    }
    let b = read_table(back, "frames", "back");
    let text = |name: &str| b.column_by_name(name).unwrap().as_string::<i32>().clone();
    let (d, s, e) = (
        text("source.dataset"),
        text("source.split"),
        text("source.episode_id"),
    );
    let step = b
        .column_by_name("source.step")
        .unwrap()
        .as_primitive::<arrow::datatypes::Int64Type>()
        .clone();
    let mut seen = std::collections::HashSet::new();
    for i in 0..b.num_rows() {
        let key = (
            d.value(i).to_string(),
            s.value(i).to_string(),
            e.value(i).to_string(),
            step.value(i),
        );
        let want = source
            .get(&key)
            .unwrap_or_else(|| panic!("row {i}: {key:?} is not a source frame"));
        assert!(
            rows(&b, "observation.images.image", i) == *want,
            "row {i}: {key:?} differs from its source frame"
        );
        seen.insert((
            key,
            b.column_by_name("retrieval.role")
                .unwrap()
                .as_string::<i32>()
                .value(i)
                .to_string(),
        ));
    }
    assert_eq!(seen.len(), b.num_rows(), "no frame twice within a role");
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
    // A killed export's hidden folder (its process gone) is removed by the next export.
    let dead = tmp.path().join(".missing.partial-4000000000");
    std::fs::create_dir_all(dead.join("data")).unwrap();
    let _ = run(&[
        "export",
        "--root",
        r,
        "--run",
        "nope",
        "--out",
        missing.to_str().unwrap(),
    ]);
    assert!(!dead.exists(), "a dead export's partial folder is removed");
    let leftovers: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().contains(".partial-"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");

    // The round trip: the export ingested as a LeRobot source gives back the source's rows.
    let back = tmp.path().join("back");
    run_ok(&[
        "ingest",
        "--root",
        back.to_str().unwrap(),
        "--dataset",
        "back",
        "--format",
        "lerobot",
        o,
    ]);
    round_trip_equal(&root, &back);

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
                serde_json::json!({"pixels": 0, "action": 0, "state": 0, "flow": 0})
            );
        }
        None => eprintln!(
            "SKIPPED: LeRobotDataset load (set FLOWRET_LEROBOT_PYTHON to a Python with lerobot 0.4.4)"
        ),
    }
}
