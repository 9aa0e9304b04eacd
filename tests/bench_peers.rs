//! `flowret bench` runs its peers from any directory: the peer scripts are compiled into the
//! binary (`scripts/peers/`), so a fresh clone, or no clone at all, has them. Each test runs
//! the real binary from an empty working directory beside the real peer (FAISS, OpenCV) and
//! checks that both sides measured the same thing.

mod common;

use std::process::Command;

use common::flowret;

/// `FLOWRET_PYTHON` (or `python3`) when it imports every module of `modules`; otherwise
/// `None` with a SKIPPED line, or a failure under `FLOWRET_REQUIRE_BENCH_PEERS=1` (as in CI).
fn python_with(modules: &str) -> Option<String> {
    let py = std::env::var("FLOWRET_PYTHON").unwrap_or_else(|_| "python3".into());
    let ok = Command::new(&py)
        .args(["-c", &format!("import {modules}")])
        .output()
        .map(|o| o.status.success())
        .unwrap_or(false);
    if ok {
        return Some(py);
    }
    if std::env::var("FLOWRET_REQUIRE_BENCH_PEERS").as_deref() == Ok("1") {
        panic!("FLOWRET_REQUIRE_BENCH_PEERS=1 but {py} cannot import {modules}");
    }
    eprintln!("SKIPPED: {py} cannot import {modules} (see scripts/peers/requirements.txt)");
    None
}

/// Runs flowret with `args` from `cwd` with `python` for the peers; it must succeed.
fn bench_in(
    cwd: &std::path::Path,
    python: &str,
    args: impl FnOnce(&mut Command) -> &mut Command,
) -> std::process::Output {
    let mut command = flowret();
    command.current_dir(cwd).env("FLOWRET_PYTHON", python);
    let out = args(&mut command).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

#[test]
fn bench_knn_runs_the_shipped_faiss_peer_from_an_empty_directory_on_the_same_vectors() {
    let Some(py) = python_with("faiss, numpy, pyarrow") else {
        return;
    };
    let cwd = tempfile::tempdir().unwrap();
    let data = cwd.path().join("vectors");
    let out = bench_in(cwd.path(), &py, |c| {
        c.args(["bench", "knn", "--n", "3000", "--m", "40", "--d", "16"])
            .args(["--threads", "1", "--repeat", "1", "--data"])
            .arg(&data)
    });
    let row: serde_json::Value =
        serde_json::from_str(String::from_utf8_lossy(&out.stdout).lines().next().unwrap()).unwrap();
    assert_eq!(row["n"], 3000);
    assert_eq!(row["m"], 40);
    let peer = &row["peer"];
    assert!(
        peer["framework"].as_str().unwrap().starts_with("faiss"),
        "{row}"
    );
    assert!(row["ratio"].as_f64().unwrap() > 0.0, "{row}");
    // FAISS's expansion against flowret's direct distances: float rounding apart.
    let diff = row["max_relative_difference"].as_f64().unwrap();
    assert!(diff < 1e-4, "distances differ by {diff}: {row}");
    let (ours, theirs) = (
        row["checksum"].as_f64().unwrap(),
        peer["checksum"].as_f64().unwrap(),
    );
    assert!(
        (ours - theirs).abs() <= 1e-4 * ours.abs(),
        "{ours} vs {theirs}"
    );
    // The random data was drawn by the peer and written as Parquet where it was told.
    assert!(data.join("n3000-m40-d16-seed0/prior.parquet").exists());
}

#[test]
fn bench_flow_runs_the_shipped_opencv_peer_from_an_empty_directory_on_the_same_pairs() {
    let Some(pairs) = common::shared_fixture("flow/flyingchairs") else {
        return;
    };
    let Some(py) = python_with("cv2, numpy") else {
        return;
    };
    let cwd = tempfile::tempdir().unwrap();
    let out = bench_in(cwd.path(), &py, |c| {
        c.args([
            "bench", "flow", "--sizes", "128x96", "--repeat", "1", "--json",
        ])
        .arg("--pairs")
        .arg(&pairs)
    });
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows = report["rows"].as_array().unwrap();
    let medium = rows
        .iter()
        .find(|r| r["estimator"] == "OpenCV DIS" && r["preset"] == "medium")
        .unwrap_or_else(|| panic!("no OpenCV medium row: {report}"));
    assert_eq!(
        (medium["width"].clone(), medium["height"].clone()),
        (128.into(), 96.into())
    );
    // The pairs' ground truth, resized as flowret resizes it: an error of a pixel or so at this
    // size (OpenCV 5.1 measures 1.22), nowhere near a mis-scaled truth's.
    let epe = medium["mean_epe"].as_f64().unwrap();
    assert!((0.5..2.5).contains(&epe), "OpenCV medium EPE {epe}");
    assert!(medium["pairs_per_s_1_thread"].as_f64().unwrap() > 0.0);
}

#[test]
fn the_shipped_peer_scripts_are_the_files_under_scripts_peers() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("scripts/peers");
    for peer in [
        flowret::bench::PeerScript::FaissKnn,
        flowret::bench::PeerScript::DisFlowEval,
        flowret::bench::PeerScript::FlaxVae,
        flowret::bench::PeerScript::FlowPcaBaseline,
    ] {
        let on_disk = std::fs::read_to_string(dir.join(peer.file_name())).unwrap();
        assert_eq!(peer.text(), on_disk, "{}", peer.file_name());
        let written = std::fs::read_to_string(peer.path().unwrap()).unwrap();
        assert_eq!(written, on_disk, "{}", peer.file_name());
    }
}
