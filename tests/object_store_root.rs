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

use common::faults::{plan_for, units_failed, MAX_RUNS, PLANS};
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

/// The credentials every command gets: recognisable, so a test can look for them in
/// everything flowret prints and writes (moto accepts any).
const ACCESS_KEY_ID: &str = "FLOWRETKEYID7Q2W9E4R";
const SECRET_ACCESS_KEY: &str = "flowret+SECRET/9x8c7v6b5n4m3l2k";

/// Every byte the commands run through [`flowret_s3`] printed, stdout and stderr.
static PRINTED: std::sync::Mutex<Vec<u8>> = std::sync::Mutex::new(Vec::new());

/// Every object of the bucket under `prefix`, hidden ones included, by key, with its bytes:
/// read with a client of the test's own, so no environment is shared with other tests.
fn bucket_objects(port: u16, prefix: &str) -> Vec<(String, Vec<u8>)> {
    use futures::TryStreamExt;
    use object_store::{ObjectStore, ObjectStoreExt};
    let store = object_store::aws::AmazonS3Builder::new()
        .with_endpoint(format!("http://127.0.0.1:{port}"))
        .with_allow_http(true)
        .with_bucket_name("flowret-ci")
        .with_region("us-east-1")
        .with_access_key_id(ACCESS_KEY_ID)
        .with_secret_access_key(SECRET_ACCESS_KEY)
        .build()
        .unwrap();
    flowret::store::runtime().block_on(async {
        let prefix = object_store::path::Path::from(prefix);
        let listed: Vec<_> = store.list(Some(&prefix)).try_collect().await.unwrap();
        let mut out = Vec::new();
        for meta in listed {
            let bytes = store
                .get(&meta.location)
                .await
                .unwrap()
                .bytes()
                .await
                .unwrap();
            out.push((meta.location.to_string(), bytes.to_vec()));
        }
        out
    })
}

fn flowret_s3(port: u16, args: &[&str]) -> std::process::Output {
    let mut cmd = flowret();
    let out = s3_env(&mut cmd, port).args(args).output().unwrap();
    let mut printed = PRINTED.lock().unwrap_or_else(|e| e.into_inner());
    printed.extend_from_slice(&out.stdout);
    printed.extend_from_slice(&out.stderr);
    out
}

/// Where `secret` (or its first half, as a cut-off print would show it) occurs in `bytes`.
fn leaks(bytes: &[u8], secret: &str) -> bool {
    let half = &secret.as_bytes()[..secret.len() / 2];
    bytes.windows(half.len()).any(|w| w == half)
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
        .env("AWS_ACCESS_KEY_ID", ACCESS_KEY_ID)
        .env("AWS_SECRET_ACCESS_KEY", SECRET_ACCESS_KEY)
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

/// Held by a test while it points this process's `AWS_*` variables at its own server, so two
/// tests' roots never read each other's.
static ENV_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Points this process's `AWS_*` variables (what `Root::open` reads) at the server on `port`.
fn point_env_at(port: u16) {
    for (k, v) in [
        ("AWS_ENDPOINT", format!("http://127.0.0.1:{port}")),
        ("AWS_ALLOW_HTTP", "true".into()),
        ("AWS_ACCESS_KEY_ID", ACCESS_KEY_ID.into()),
        ("AWS_SECRET_ACCESS_KEY", SECRET_ACCESS_KEY.into()),
        ("AWS_REGION", "us-east-1".into()),
    ] {
        std::env::set_var(k, v);
    }
}

/// Shards of the prior dataset `ds`: every sharded stage has one unit per shard (and one for
/// the one-shard target `tgt`).
const SHARDS: usize = 8;

/// A motion VAE small enough to train in a second: what these tests need is its model, not
/// its quality.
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
    "--checkpoint-every",
    "2",
    "--val-fraction",
    "0.5",
];

/// The steps of the pipeline, in order.
const PIPELINE: [&str; 7] = [
    "ingest-target",
    "ingest",
    "flow",
    "train-vae",
    "embed",
    "retrieve",
    "policy-samples",
];

/// The arguments of one step of the pipeline, the same for every worker and root.
fn stage_args(root: &str, data: &str, tgt: &str, step: &str) -> Vec<String> {
    let ingest = |dataset, source| {
        vec![
            "ingest",
            "--root",
            root,
            "--dataset",
            dataset,
            "--format",
            "rlds",
            "--mapping",
            "droid",
            source,
        ]
    };
    let args: Vec<&str> = match step {
        "ingest" => ingest("ds", data),
        "ingest-target" => ingest("tgt", tgt),
        "flow" => vec!["flow", "--root", root, "--size", "64", "--k", "2"],
        "train-vae" => [&["train-vae", "--root", root][..], TINY_VAE].concat(),
        "embed" => vec!["embed", "--root", root],
        "retrieve" => vec![
            "retrieve",
            "--root",
            root,
            "--target",
            "tgt",
            "--prior",
            "ds",
            "--delta",
            "0.5",
            "--min-flow",
            "0",
            "--run",
            "m",
        ],
        "policy-samples" => vec![
            "policy-samples",
            "--root",
            root,
            "--manifest",
            "m",
            "--image-side",
            "32",
            "--flow-side",
            "16",
            "--chunk",
            "2",
        ],
        other => panic!("no step {other}"),
    };
    let mut args: Vec<String> = args.into_iter().map(String::from).collect();
    if matches!(step, "ingest" | "flow" | "embed" | "policy-samples") {
        args.extend(["--threads", "1"].map(String::from));
    }
    args.push("--json".into());
    args
}

/// `flowret status --json`'s entry for `stage` on the bucket root `root`.
fn stage_status(port: u16, root: &str, stage: &str) -> serde_json::Value {
    let status: serde_json::Value =
        serde_json::from_str(&ok(flowret_s3(port, &["status", "--root", root, "--json"]))).unwrap();
    status["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["stage"] == stage)
        .cloned()
        .unwrap_or_else(|| panic!("no {stage} in {status}"))
}

/// Runs one sharded stage as four workers that know only `JOB_COMPLETION_INDEX`/`COUNT`, a
/// twin of worker 1 beside them, worker 2 SIGKILLed once its first unit is recorded and then
/// restarted; checks that every unit has one record, done, naming outputs that exist.
fn four_workers_kill_and_twin(
    port: u16,
    bucket: &flowret::store::Root,
    stage: &str,
    args: &[String],
) {
    let ledger = format!("_jobs/{stage}");
    let of_shards = format!("-of-{SHARDS:05}");
    let mut workers: Vec<Option<Child>> = (0..4)
        .map(|i| Some(spawn_worker(port, args, i, 4)))
        .collect();
    let twin = spawn_worker(port, args, 1, 4);
    // Worker 2 owns units 2 and 6 of the prior: killed once its first is recorded, mid-way
    // through its second.
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let records = bucket.list(&ledger).unwrap();
        if records.iter().any(|r| r.rel.contains("-00002-of-")) {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "{stage}: worker 2 recorded no unit"
        );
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
    // While the killed worker is down, `status` names its index as started, not finished.
    let status = stage_status(port, &args[2], stage);
    let workers = &status["workers"][0];
    assert_eq!(workers["count"], 4, "{status}");
    assert_eq!(workers["running"], serde_json::json!([2]), "{status}");
    assert_eq!(workers["not_started"], serde_json::json!([]), "{status}");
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
    // The twin owns worker 1's units and accounts for both: run here, or found done by
    // worker 1 (skipped at planning, before starting, or its record kept).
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
    // One record per unit of the prior, each naming outputs that exist with their size.
    let records = objects(bucket, &ledger);
    let units: Vec<_> = records
        .iter()
        .filter(|(k, _)| k.ends_with(".json") && k.contains(&of_shards) && !k.contains("/_"))
        .collect();
    assert_eq!(
        units.len(),
        SHARDS,
        "{stage}: {:?}",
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
    // After the restart every index has finished.
    let status = stage_status(port, &args[2], stage);
    assert_eq!(
        status["workers"][0]["finished"],
        serde_json::json!([0, 1, 2, 3]),
        "{status}"
    );
    assert_eq!(status["pending"], 0, "{status}");
}

/// A table's rows as CSV, ordered by every column but the model: one root's rows against
/// another's, whatever their file names.
fn table_csv(port: u16, root: &str, sql: &str) -> String {
    let out = if root.starts_with("s3://") {
        flowret_s3(port, &["sql", "--root", root, "--format", "csv", sql])
    } else {
        run(&["sql", "--root", root, "--format", "csv", sql])
    };
    ok(out)
}

/// Every object under `prefix`, by its path with the first component under `prefix` (a
/// content id that names the root's own inputs' versions) dropped.
fn objects_without_id(
    root: &flowret::store::Root,
    prefix: &str,
) -> std::collections::BTreeMap<String, Vec<u8>> {
    objects(root, prefix)
        .into_iter()
        .map(|(k, v)| {
            let rest = k[prefix.len()..].trim_start_matches('/');
            let rest = rest.split_once('/').map_or(rest, |(_, r)| r);
            (rest.to_string(), v)
        })
        .collect()
}

/// The tables, models, manifest and policy samples of the bucket root `root` equal those of
/// the local root `l`, file for file, byte for byte.
fn assert_tables_equal(port: u16, l: &str, root: &str) {
    let bucket = flowret::store::Root::open(root).unwrap();
    let local_root = flowret::store::Root::open(l).unwrap();
    // (`models` holds the same weights under the same model id; its info names the training
    // inputs' versions, which differ between the two stores, so only the weights compare.)
    for table in ["frames", "episodes", "flows", "models", "embeddings"] {
        let want = objects(&local_root, table);
        let got = objects(&bucket, table);
        assert_eq!(
            got.keys().collect::<Vec<_>>(),
            want.keys().collect::<Vec<_>>(),
            "{table}: the same files"
        );
        for (k, v) in want
            .iter()
            .filter(|(k, _)| table != "models" || k.ends_with(".safetensors"))
        {
            assert!(got[k] == *v, "{table}: {k} differs from the local worker's");
        }
    }
    // The manifest and the policy samples row for row (their folders are named by a hash of
    // the inputs' versions, which differ between the two stores).
    let manifest = "SELECT role, dataset, split, episode_id, step, distance, rank FROM manifest ORDER BY role, dataset, split, episode_id, step";
    assert_eq!(
        table_csv(port, root, manifest),
        table_csv(port, &l, manifest)
    );
    let want = objects_without_id(&local_root, "policy_samples");
    let got = objects_without_id(&bucket, "policy_samples");
    assert!(!want.is_empty());
    assert_eq!(
        got.keys().collect::<Vec<_>>(),
        want.keys().collect::<Vec<_>>()
    );
    for (k, v) in &want {
        assert!(
            got[k] == *v,
            "policy_samples: {k} differs from the local worker's"
        );
    }
}

#[test]
fn four_workers_a_kill_and_a_twin_on_one_s3_root_equal_one_local_worker() {
    let Some(exe) = moto() else { return };
    let (_server, port) = start_moto(&exe);
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth_rlds(&data, SHARDS, 4, 40, 5);
    // One damaged record (a flipped byte in the first record's data, so its CRC fails) in
    // shard 3: its worker quarantines it and keeps the rest.
    let damaged = std::fs::read_dir(&data)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| {
            p.to_string_lossy()
                .ends_with(&format!("-00003-of-{SHARDS:05}"))
        })
        .unwrap();
    let mut bytes = std::fs::read(&damaged).unwrap();
    bytes[12 + 100] ^= 0x40;
    std::fs::write(&damaged, &bytes).unwrap();
    let tgt = tmp.path().join("tgt");
    synth_rlds(&tgt, 1, 2, 40, 9);
    let (data, tgt) = (
        data.to_str().unwrap().to_string(),
        tgt.to_str().unwrap().to_string(),
    );

    // The reference: one worker on a local root.
    let local = tmp.path().join("local");
    let l = local.to_str().unwrap().to_string();
    for step in PIPELINE {
        let args = stage_args(&l, &data, &tgt, step);
        run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    }

    // The test process reads the bucket with the same credentials the workers get.
    let _env = ENV_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    point_env_at(port);
    let root = "s3://flowret-ci/workers/root";
    let bucket = flowret::store::Root::open(root).unwrap();
    for step in PIPELINE {
        let args = stage_args(root, &data, &tgt, step);
        match step {
            // The sharded stages: four workers, a kill and a twin.
            "ingest" | "flow" | "embed" | "policy-samples" => {
                four_workers_kill_and_twin(port, &bucket, step, &args)
            }
            // One process each (a Kubernetes Job, not an Indexed Job).
            _ => {
                let a: Vec<&str> = args.iter().map(String::as_str).collect();
                ok(flowret_s3(port, &a));
            }
        }
    }

    // The tables equal the one local worker's, file for file, byte for byte.
    assert_tables_equal(port, &l, root);
    // The quarantined record is in the error log whichever worker found it, once.
    let errors = bucket.read("_jobs/ingest/errors.jsonl").unwrap().unwrap();
    assert_eq!(
        errors.to_vec(),
        std::fs::read(local.join("_jobs/ingest/errors.jsonl")).unwrap()
    );
    let lines: Vec<serde_json::Value> = std::str::from_utf8(&errors)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 1, "{lines:?}");
    assert_eq!(lines[0]["record"], 0, "{lines:?}");
    assert!(lines[0]["file"]
        .as_str()
        .unwrap()
        .ends_with(&format!("-00003-of-{SHARDS:05}")));
    let job_errors = table_csv(port, root, "SELECT stage, record FROM job_errors");
    assert_eq!(job_errors, "stage,record\ningest,0\n");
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
        &[&["train-vae", "--root", root, "--json"][..], TINY_VAE].concat(),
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

    // A copy of the DROID fixture with its second shard cut short: a unit that fails.
    let bad_rlds = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(&droid).unwrap().flatten() {
        let to = bad_rlds.path().join(e.file_name());
        std::fs::copy(e.path(), &to).unwrap();
        if to.to_string_lossy().ends_with("00001-of-00002") {
            let bytes = std::fs::read(&to).unwrap();
            std::fs::write(&to, &bytes[..bytes.len() / 2]).unwrap();
        }
    }
    // Credentials never appear in anything flowret prints or writes: the outputs above, the
    // errors of failing commands (a bad query, a bucket that does not exist, a refused name,
    // a unit that fails on bad input), and every object under the root, ledgers, quarantine
    // logs and summaries included.
    let failing: [&[&str]; 4] = [
        &["sql", "--root", root, "SELECT nope FROM frames"],
        &["status", "--root", "s3://no-such-bucket/root", "--json"],
        &[
            "retrieve", "--root", root, "--target", "tgt", "--prior", "../droid",
        ],
        &[
            "ingest",
            "--root",
            root,
            "--dataset",
            "broken",
            "--format",
            "rlds",
            "--json",
            bad_rlds.path().to_str().unwrap(),
        ],
    ];
    for args in failing {
        let out = flowret_s3(port, args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
    let printed = PRINTED.lock().unwrap_or_else(|e| e.into_inner()).clone();
    assert!(printed.len() > 1000, "the commands' output was captured");
    let written = bucket_objects(port, "datasets/root");
    assert!(
        written.iter().any(|(key, _)| key.contains("/_jobs/")),
        "ledgers listed"
    );
    for secret in [ACCESS_KEY_ID, SECRET_ACCESS_KEY] {
        assert!(!leaks(&printed, secret), "{secret} printed");
        for (key, bytes) in &written {
            assert!(!leaks(bytes, secret), "{secret} written to {key}");
        }
    }
}

#[test]
fn every_stage_on_an_s3_root_over_a_failing_store_ends_equal_to_a_clean_local_run() {
    let Some(exe) = moto() else { return };
    let (_server, port) = start_moto(&exe);
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    synth_rlds(&data, 4, 3, 30, 21);
    let tgt = tmp.path().join("tgt");
    synth_rlds(&tgt, 1, 2, 30, 22);
    let (data, tgt) = (data.to_str().unwrap(), tgt.to_str().unwrap());
    let local = tmp.path().join("local");
    let l = local.to_str().unwrap();
    for step in PIPELINE {
        let args = stage_args(l, data, tgt, step);
        run_ok(&args.iter().map(String::as_str).collect::<Vec<_>>());
    }

    let _env = ENV_LOCK.lock().unwrap_or_else(|e| e.into_inner());
    point_env_at(port);
    let log = tmp.path().join("faults.log");
    let mut lines = Vec::new();
    for (p, faults) in PLANS.iter().enumerate() {
        let root = &format!("s3://flowret-ci/faults/plan-{p}");
        let bucket = flowret::store::Root::open(root).unwrap();
        for (s, step) in PIPELINE.iter().enumerate() {
            let _ = std::fs::remove_file(&log);
            let args = stage_args(root, data, tgt, step);
            let a: Vec<&str> = args.iter().map(String::as_str).collect();
            let (mut runs, mut finished) = (0, false);
            for attempt in 0..MAX_RUNS {
                let plan = plan_for(
                    faults,
                    (p as u64) << 32 | (s as u64) << 16 | attempt,
                    attempt,
                );
                let plan = format!("{plan},log={}", log.display());
                let mut cmd = flowret();
                let out = s3_env(&mut cmd, port)
                    .env(flowret::store::faults::FAULTS_ENV, &plan)
                    .args(&a)
                    .output()
                    .unwrap();
                runs += 1;
                let stderr = String::from_utf8_lossy(&out.stderr).to_string();
                let what = format!("{faults}: {step}, run {attempt}");
                assert!(!stderr.contains("panicked"), "{what}: {stderr}");
                assert!(
                    !leaks(&out.stderr, SECRET_ACCESS_KEY),
                    "{what}: the secret printed"
                );
                // Every ledger record names outputs that are in the bucket with its sizes.
                let sizes: std::collections::HashMap<String, u64> = bucket
                    .list("")
                    .unwrap()
                    .into_iter()
                    .map(|o| (o.rel, o.size))
                    .collect();
                for rec in sizes.keys().filter(|k| {
                    k.starts_with("_jobs/") && k.ends_with(".json") && !k[6..].contains("/_")
                }) {
                    let v: serde_json::Value =
                        serde_json::from_slice(&bucket.read(rec).unwrap().unwrap()).unwrap();
                    for o in v["outputs"].as_array().into_iter().flatten() {
                        let path = o["path"].as_str().unwrap();
                        assert_eq!(
                            sizes.get(path).copied(),
                            o["bytes"].as_u64(),
                            "{what}: {rec} names {path}"
                        );
                    }
                }
                let failed = serde_json::from_slice::<serde_json::Value>(&out.stdout)
                    .map(|v| units_failed(&v))
                    .unwrap_or(0);
                if out.status.success() && failed == 0 {
                    finished = true;
                    break;
                }
                let errors = bucket
                    .read(&format!(
                        "_jobs/{}/errors.jsonl",
                        step.trim_end_matches("-target")
                    ))
                    .ok()
                    .flatten()
                    .map(|b| String::from_utf8_lossy(&b).to_string())
                    .unwrap_or_default();
                assert!(
                    format!("{stderr}{errors}").contains("injected fault: "),
                    "{what}: stopped without naming the failed request: {stderr}{errors}"
                );
            }
            assert!(finished, "{faults}: {step}: {MAX_RUNS} runs all stopped");
            let injected = std::fs::read_to_string(&log).unwrap_or_default();
            let count = |kind: &str| injected.lines().filter(|l| l.starts_with(kind)).count();
            lines.push(format!(
                "{faults}: {step}: {runs} runs; injected into {} gets, {} puts, {} lists, {} parts",
                count("get "),
                count("put "),
                count("list "),
                count("part ")
            ));
        }
        assert_tables_equal(port, l, root);
    }
    eprintln!(
        "faults over an s3:// root, every stage equal to the clean local run at the end:\n{}",
        lines.join("\n")
    );
}
