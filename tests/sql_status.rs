//! `flowret sql` over a root holding datasets of different layouts, and `flowret status`.

mod common;

use common::*;

#[test]
fn sql_spans_datasets_of_different_layouts() {
    let Some(bridge) = shared_fixture("bridge_dataset/1.0.0") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let r = root.to_str().unwrap();
    // A missing root is named, not made.
    let out = run(&["sql", "--root", r, "SELECT 1"]);
    assert!(!out.status.success() && !root.exists());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no such folder"));
    // Empty root: tables exist and are empty.
    std::fs::create_dir_all(&root).unwrap();
    let out = run_ok(&[
        "sql",
        "--root",
        r,
        "--format",
        "csv",
        "SELECT count(*) AS n FROM frames",
    ]);
    assert_eq!(String::from_utf8(out.stdout).unwrap(), "n\n0\n");

    ingest_json(&root, "bridge", &[], &[&bridge]);
    ingest_json(&root, "droid", &[], &[&data_fixture("droid/1.0.1")]);
    let q = |sql: &str| {
        String::from_utf8(run_ok(&["sql", "--root", r, "--format", "csv", sql]).stdout).unwrap()
    };
    assert_eq!(
        q("SELECT dataset, count(*) AS n FROM frames GROUP BY dataset ORDER BY dataset"),
        "dataset,n\nbridge,500\ndroid,9\n"
    );
    // Columns of one dataset read as NULL in the other; vectors of equal width keep their type.
    assert_eq!(
        q("SELECT dataset, count(\"steps/observation/joint_position\") AS j, count(image_0) AS i FROM frames GROUP BY dataset ORDER BY dataset"),
        "dataset,j,i\nbridge,0,500\ndroid,9,0\n"
    );
    assert_eq!(
        q("SELECT arrow_typeof(state) AS t FROM frames LIMIT 1"),
        "t\nFixedSizeList(7 x Float32)\n"
    );
    // Hive partition pruning and a join with episodes.
    assert_eq!(
        q("SELECT e.control_hz, count(*) AS n FROM frames f JOIN episodes e ON f.dataset = e.dataset AND f.episode_id = e.episode_id WHERE f.dataset = 'droid' GROUP BY e.control_hz"),
        "control_hz,n\n15.0,9\n"
    );
    let json = run_ok(&["sql", "--root", r, "--format", "json", "SELECT episode_id, step FROM frames WHERE dataset = 'droid' ORDER BY episode_id, step LIMIT 2"]);
    let v: serde_json::Value = serde_json::from_slice(&json.stdout).unwrap();
    assert_eq!(v[0]["step"], 0);
    assert_eq!(v[1]["step"], 1);
    assert_eq!(
        q("SELECT stage, count(*) AS units, sum(rows) AS rows FROM jobs GROUP BY stage"),
        "stage,units,rows\ningest,3,509\n"
    );
    assert_eq!(q("SELECT count(*) AS n FROM job_errors"), "n\n0\n");

    // The text table summarises image bytes; JSON keeps them.
    let table = run_ok(&[
        "sql",
        "--root",
        r,
        "SELECT image_0 FROM frames WHERE dataset = 'bridge' LIMIT 1",
    ]);
    let table = String::from_utf8(table.stdout).unwrap();
    assert!(
        table.contains(" bytes>, format: jpeg, height: 64, width: 64}"),
        "{table}"
    );

    let bad = run(&["sql", "--root", r, "SELECT nope FROM frames"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("nope"));

    let status = run_ok(&["status", "--root", r]);
    let text = String::from_utf8(status.stdout).unwrap();
    assert!(text.contains("ingest") && text.contains("509"), "{text}");
}

#[test]
fn a_canonical_column_one_dataset_lacks_reads_as_null() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let r = root.to_str().unwrap();
    ingest_json(&root, "droid", &[], &[&data_fixture("droid/1.0.1")]);
    // The same shards under the generic mapping have no `state` (DROID has no
    // observation/state field); the droid mapping composes one.
    ingest_json(
        &root,
        "generic",
        &["--mapping", "generic"],
        &[&data_fixture("droid/1.0.1")],
    );
    let out = run_ok(&["sql", "--root", r, "--format", "csv", "SELECT dataset, count(state) AS s, count(action) AS a FROM frames GROUP BY dataset ORDER BY dataset"]);
    assert_eq!(
        String::from_utf8(out.stdout).unwrap(),
        "dataset,s,a\ndroid,9,9\ngeneric,0,9\n"
    );
}

#[test]
fn a_file_url_root_works_like_a_path() {
    let tmp = tempfile::tempdir().unwrap();
    let url = format!("file://{}/root", tmp.path().display());
    let out = run_ok(&[
        "ingest",
        "--root",
        &url,
        "--dataset",
        "d",
        "--format",
        "rlds",
        "--json",
        data_fixture("droid/1.0.1").to_str().unwrap(),
    ]);
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["rows_written"], 9);
    assert!(tmp
        .path()
        .join("root/frames/dataset=d/part-droid_101-train.tfrecord-00000-of-00001.parquet")
        .exists());
    let q = run_ok(&[
        "sql",
        "--root",
        &url,
        "--format",
        "csv",
        "SELECT count(*) AS n FROM frames",
    ]);
    assert_eq!(String::from_utf8(q.stdout).unwrap(), "n\n9\n");
}

#[test]
fn sql_reads_statements_from_a_pipe_and_writes_parquet() {
    use std::io::Write;
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    ingest_json(&root, "droid", &[], &[&data_fixture("droid/1.0.1")]);
    let r = root.to_str().unwrap();
    // No query: the prompt; fed by a pipe it reads line by line, a statement ends with `;`
    // and may span lines; an error does not end the session.
    let mut child = flowret()
        .args(["sql", "--root", r, "--format", "csv"])
        .stdin(std::process::Stdio::piped())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    child
        .stdin
        .take()
        .unwrap()
        .write_all(b"SELECT count(*) AS n\n  FROM frames;\nSELECT nope FROM frames;\nSELECT 40 + 2 AS answer;\n\\q\nSELECT 'not run';\n")
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("n\n9\n"), "{stdout}");
    assert!(stdout.contains("answer\n42\n"), "{stdout}");
    assert!(!stdout.contains("not run"), "{stdout}");
    assert!(String::from_utf8_lossy(&out.stderr).contains("nope"));

    let file = tmp.path().join("steps.parquet");
    run_ok(&[
        "sql",
        "--root",
        r,
        "--format",
        "parquet",
        "--out",
        file.to_str().unwrap(),
        "SELECT episode_id, step, action FROM frames ORDER BY step",
    ]);
    let b = read_parquet(&file);
    assert_eq!(b.num_rows(), 9);
    assert_eq!(b.schema().field(2).name(), "action");
    let out = run(&["sql", "--root", r, "--format", "parquet", "SELECT 1"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--out"));
}
