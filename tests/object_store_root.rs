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
    flowret()
        .args(args)
        .env("AWS_ENDPOINT", format!("http://127.0.0.1:{port}"))
        .env("AWS_ALLOW_HTTP", "true")
        .env("AWS_ACCESS_KEY_ID", "flowret-test")
        .env("AWS_SECRET_ACCESS_KEY", "flowret-test")
        .env("AWS_REGION", "us-east-1")
        .output()
        .unwrap()
}

fn ok(out: std::process::Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

#[test]
fn s3_root_ingests_queries_and_resumes() {
    let Some(exe) = moto() else { return };
    let port = TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let _server = Server(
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
