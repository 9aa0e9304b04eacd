//! An `s3://` dataset root, against a real S3-protocol server on loopback (moto's
//! `moto_server`, from PyPI): ingest commits through multipart uploads, `flowret sql` reads
//! through DataFusion's object-store registry, the flow stage reads frames from and writes
//! flows to the bucket, re-runs skip done units, `status` reads the
//! ledger. Skipped (with a SKIPPED line) where no `moto_server` is installed, unless
//! `FLOWRET_REQUIRE_MOTO=1` (as `.ci/run` sets it when it could install moto).

mod common;

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use common::*;

struct Server(Child);
impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn moto() -> Option<String> {
    let exe = std::env::var("FLOWRET_MOTO_SERVER").unwrap_or_else(|_| "moto_server".into());
    let found = Command::new(&exe)
        .arg("--help")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if found {
        return Some(exe);
    }
    if std::env::var("FLOWRET_REQUIRE_MOTO").as_deref() == Ok("1") {
        panic!("FLOWRET_REQUIRE_MOTO=1 but {exe} cannot be run");
    }
    eprintln!("SKIPPED: no moto_server (pip install 'moto[server]', or set FLOWRET_MOTO_SERVER)");
    None
}

/// Sends one bodiless HTTP request and returns the status line.
fn http(port: u16, method: &str, path: &str) -> std::io::Result<String> {
    let mut s = TcpStream::connect(("127.0.0.1", port))?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(s, "{method} {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n")?;
    let mut out = String::new();
    s.read_to_string(&mut out)?;
    Ok(out.lines().next().unwrap_or("").to_string())
}

fn flowret_s3(port: u16, args: &[&str]) -> std::process::Output {
    let mut cmd = flowret();
    s3_env(&mut cmd, port).args(args).output().unwrap()
}

fn ok(out: std::process::Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Starts moto on a free loopback port with the bucket `flowret-ci`.
fn start_moto(exe: &str) -> (Server, u16) {
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let server = Server(
        Command::new(exe)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let deadline = Instant::now() + Duration::from_secs(30);
    while http(port, "GET", "/").is_err() {
        assert!(Instant::now() < deadline, "moto_server did not start");
        std::thread::sleep(Duration::from_millis(100));
    }
    assert!(
        http(port, "PUT", "/flowret-ci").unwrap().contains("200"),
        "bucket created"
    );
    (server, port)
}

fn s3_env(cmd: &mut Command, port: u16) -> &mut Command {
    cmd.env("AWS_ENDPOINT", format!("http://127.0.0.1:{port}"))
        .env("AWS_ALLOW_HTTP", "true")
        .env("AWS_ACCESS_KEY_ID", "flowret-test")
        .env("AWS_SECRET_ACCESS_KEY", "flowret-test")
        .env("AWS_REGION", "us-east-1")
}

/// A worker that knows only its Kubernetes Indexed Job environment.
fn spawn_worker(port: u16, args: &[String], index: usize, count: usize) -> Child {
    let mut cmd = flowret();
    s3_env(&mut cmd, port)
        .args(args)
        .env("JOB_COMPLETION_INDEX", index.to_string())
        .env("JOB_COMPLETION_COUNT", count.to_string())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    cmd.spawn().unwrap()
}

fn finish(child: Child, what: &str) -> serde_json::Value {
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "{what}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Every object under `prefix` of an object-store root, by path relative to the root, with
/// its bytes.
fn objects(
    root: &flowret::store::Root,
    prefix: &str,
) -> std::collections::BTreeMap<String, Vec<u8>> {
    root.list(prefix)
        .unwrap()
        .into_iter()
        .filter(|o| !o.rel.rsplit('/').next().unwrap_or("").starts_with('.'))
        .map(|o| (o.rel.clone(), root.read(&o.rel).unwrap().unwrap().to_vec()))
        .collect()
}

#[test]
fn four_workers_a_kill_and_a_twin_on_one_s3_root_equal_one_local_worker() {
    let Some(exe) = moto() else { return };
    let (_server, port) = start_moto(&exe);
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    const SHARDS: usize = 8;
    synth_rlds(&data, SHARDS, 4, 40, 5);
    let data = data.to_str().unwrap().to_string();

    // The reference: one worker on a local root.
    let local = tmp.path().join("local");
    let l = local.to_str().unwrap().to_string();
    run_ok(&[
        "ingest",
        "--root",
        &l,
        "--dataset",
        "ds",
        "--format",
        "rlds",
        "--mapping",
        "droid",
        &data,
    ]);
    run_ok(&["flow", "--root", &l, "--size", "64", "--k", "2"]);

    let root = "s3://flowret-ci/workers/root";
    let stages: Vec<(&str, Vec<String>)> = vec![
        (
            "ingest",
            [
                "ingest",
                "--root",
                root,
                "--dataset",
                "ds",
                "--format",
                "rlds",
                "--mapping",
                "droid",
                "--threads",
                "1",
                "--json",
                &data,
            ]
            .map(String::from)
            .to_vec(),
        ),
        (
            "flow",
            [
                "flow",
                "--root",
                root,
                "--size",
                "64",
                "--k",
                "2",
                "--threads",
                "1",
                "--json",
            ]
            .map(String::from)
            .to_vec(),
        ),
    ];
    // The test process reads the bucket with the same credentials the workers get.
    for (k, v) in [
        ("AWS_ENDPOINT", format!("http://127.0.0.1:{port}")),
        ("AWS_ALLOW_HTTP", "true".into()),
        ("AWS_ACCESS_KEY_ID", "flowret-test".into()),
        ("AWS_SECRET_ACCESS_KEY", "flowret-test".into()),
        ("AWS_REGION", "us-east-1".into()),
    ] {
        std::env::set_var(k, v);
    }
    let bucket = flowret::store::Root::open(root).unwrap();
    for (stage, args) in &stages {
        let ledger = format!("_jobs/{stage}/ds");
        // Four workers, and a twin of worker 1 (a restarted pod beside its predecessor).
        let mut workers: Vec<Option<Child>> = (0..4)
            .map(|i| Some(spawn_worker(port, args, i, 4)))
            .collect();
        let twin = spawn_worker(port, args, 1, 4);
        // Worker 2 owns units 2 and 6: killed once its first is recorded, mid-way through
        // its second.
        let deadline = Instant::now() + Duration::from_secs(120);
        loop {
            let records = bucket.list(&ledger).unwrap();
            if records.iter().any(|r| r.rel.contains("-00002-of-")) {
                break;
            }
            assert!(Instant::now() < deadline, "worker 2 recorded no unit");
            std::thread::sleep(Duration::from_millis(10));
        }
        let mut killed = workers[2].take().unwrap();
        killed.kill().unwrap(); // SIGKILL
        killed.wait().unwrap();
        let mut summaries = Vec::new();
        for (i, w) in workers.into_iter().enumerate() {
            if let Some(w) = w {
                summaries.push(finish(w, &format!("{stage} worker {i}")));
            }
        }
        let twin = finish(twin, &format!("{stage} twin of worker 1"));
        // Restarted as a Job controller would: it redoes only what it had not recorded.
        let restarted = finish(
            spawn_worker(port, args, 2, 4),
            &format!("{stage} worker 2 restarted"),
        );
        assert_eq!(restarted["units_owned"], 2, "{restarted}");
        for s in summaries.iter().chain([&twin, &restarted]) {
            assert_eq!(s["units_failed"], 0, "{s}");
            eprintln!(
                "{stage}: shard {} ran {} skipped {} done by others {}",
                s["shard"], s["units_run"], s["units_skipped"], s["units_done_by_others"]
            );
        }
        // The twin owns worker 1's two units and accounts for both: run here, or found done
        // by worker 1 (skipped at planning, before starting, or its record kept).
        let accounted = |s: &serde_json::Value| {
            s["units_run"].as_u64().unwrap()
                + s["units_skipped"].as_u64().unwrap()
                + s["units_done_by_others"].as_u64().unwrap()
        };
        assert_eq!(twin["units_owned"], 2, "{twin}");
        assert!(accounted(&twin) >= 2, "{twin}");
        // The restarted worker skipped what its killed predecessor had recorded.
        assert!(
            restarted["units_skipped"].as_u64().unwrap() >= 1,
            "{restarted}"
        );
        // One record per unit, each naming outputs that exist with their recorded size.
        let records = objects(&bucket, &format!("_jobs/{stage}"));
        let units: Vec<_> = records
            .iter()
            .filter(|(k, _)| k.starts_with(&ledger) && k.ends_with(".json"))
            .collect();
        assert_eq!(
            units.len(),
            SHARDS,
            "{:?}",
            records.keys().collect::<Vec<_>>()
        );
        for (k, v) in units {
            let rec: serde_json::Value = serde_json::from_slice(v).unwrap();
            assert_eq!(rec["status"], "done", "{k}");
            for o in rec["outputs"].as_array().unwrap() {
                let path = o["path"].as_str().unwrap();
                let bytes = bucket
                    .read(path)
                    .unwrap()
                    .unwrap_or_else(|| panic!("{k}: {path} missing"));
                assert_eq!(
                    bytes.len() as u64,
                    o["bytes"].as_u64().unwrap(),
                    "{k}: {path}"
                );
            }
        }
    }
    // The tables equal the one local worker's, file for file, byte for byte.
    let local_root = flowret::store::Root::open(&l).unwrap();
    for table in ["frames", "episodes", "flows"] {
        let want = objects(&local_root, table);
        let got = objects(&bucket, table);
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>(),
            "{table}: the same files"
        );
        for (k, v) in &want {
            assert!(got[k] == *v, "{table}: {k} differs from the local worker's");
        }
    }
}

#[test]
fn s3_root_ingests_queries_and_resumes() {
    let Some(exe) = moto() else { return };
    let (_server, port) = start_moto(&exe);

    let root = "s3://flowret-ci/datasets/root";
    let droid = data_fixture("droid/1.0.0");
    let ingest = || -> serde_json::Value {
        serde_json::from_str(&ok(flowret_s3(
            port,
            &[
                "ingest",
                "--root",
                root,
                "--dataset",
                "droid",
                "--format",
                "rlds",
                "--json",
                droid.to_str().unwrap(),
            ],
        )))
        .unwrap()
    };
    let s = ingest();
    assert_eq!(
        (s["units_run"].as_u64(), s["rows_written"].as_u64()),
        (Some(2), Some(18))
    );

    let csv = ok(flowret_s3(port, &["sql", "--root", root, "--format", "csv", "SELECT dataset, count(*) AS n, count(DISTINCT episode_id) AS e FROM frames GROUP BY dataset"]));
    assert_eq!(csv, "dataset,n,e\ndroid,18,4\n");
    let joined = ok(flowret_s3(port, &["sql", "--root", root, "--format", "csv", "SELECT count(*) AS n FROM frames f JOIN episodes e USING (dataset, episode_id) WHERE e.mapping = 'droid'"]));
    assert_eq!(joined, "n\n18\n");

    let again = ingest();
    assert_eq!(
        (again["units_run"].as_u64(), again["units_skipped"].as_u64()),
        (Some(0), Some(2))
    );

    // The flow stage reads frames from the bucket and commits flows to it; a re-run skips.
    let flow = || -> serde_json::Value {
        serde_json::from_str(&ok(flowret_s3(
            port,
            &["flow", "--root", root, "--size", "32", "--json"],
        )))
        .unwrap()
    };
    // A second dataset (DROID 1.0.1, 9 frames) to retrieve for, from the first one.
    let t = flowret_s3(
        port,
        &[
            "ingest",
            "--root",
            root,
            "--dataset",
            "tgt",
            "--format",
            "rlds",
            data_fixture("droid/1.0.1").to_str().unwrap(),
        ],
    );
    ok(t);
    let f = flow();
    assert_eq!(
        (f["units_run"].as_u64(), f["rows_written"].as_u64()),
        (Some(3), Some(27))
    );
    let csv = ok(flowret_s3(port, &["sql", "--root", root, "--format", "csv", "SELECT count(*) AS n, min(width) AS w FROM frames f JOIN flows fl USING (dataset, split, episode_id, step)"]));
    assert_eq!(csv, "n,w\n27,32\n");
    assert_eq!(flow()["units_skipped"], 3);

    // The motion VAE trains from the bucket's flows and writes its model there; embeddings
    // land beside them, one per flow row.
    let train: serde_json::Value = serde_json::from_str(&ok(flowret_s3(
        port,
        &[
            "train-vae",
            "--root",
            root,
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
            "--checkpoint-every",
            "2",
            "--val-fraction",
            "0.5",
            "--json",
        ],
    )))
    .unwrap();
    assert_eq!(train["run"]["units_run"], 1, "{train}");
    let embed: serde_json::Value =
        serde_json::from_str(&ok(flowret_s3(port, &["embed", "--root", root, "--json"]))).unwrap();
    assert_eq!(embed["rows_written"], 27, "{embed}");
    let csv = ok(flowret_s3(port, &["sql", "--root", root, "--format", "csv", "SELECT count(*) AS n FROM embeddings e JOIN flows f USING (dataset, split, episode_id, step)"]));
    assert_eq!(csv, "n\n27\n");

    // Retrieval reads the bucket's embeddings and frames and writes its manifest there.
    let r: serde_json::Value = serde_json::from_str(&ok(flowret_s3(
        port,
        &[
            "retrieve",
            "--root",
            root,
            "--target",
            "tgt",
            "--prior",
            "droid",
            "--delta",
            "0.5",
            "--min-flow",
            "0",
            "--json",
        ],
    )))
    .unwrap();
    assert_eq!(r["summary"]["retrieved"], 9, "{r}");
    let csv = ok(flowret_s3(
        port,
        &[
            "sql",
            "--root",
            root,
            "--format",
            "csv",
            "SELECT role, count(*) AS n FROM manifest GROUP BY role ORDER BY role",
        ],
    ));
    assert_eq!(csv, "role,n\nretrieved,9\ntarget,9\n");

    let status: serde_json::Value =
        serde_json::from_str(&ok(flowret_s3(port, &["status", "--root", root, "--json"]))).unwrap();
    let ingest = status["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == "ingest")
        .unwrap();
    assert_eq!(ingest["done"], 3);
    assert_eq!(ingest["rows"], 27);

    // Credentials never appear in what flowret prints.
    let bad = flowret_s3(port, &["sql", "--root", root, "SELECT nope FROM frames"]);
    assert!(!String::from_utf8_lossy(&bad.stderr).contains("flowret-test"));
}
